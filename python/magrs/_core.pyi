# Hand-written stubs of the compiled core; checked against the module by
# `python -m mypy.stubtest magrs._core` in CI.
from collections.abc import Callable, Sequence
from typing import Any, Optional, Union, final

import numpy as np
import numpy.typing as npt

__all__ = [
    "BinaryStream",
    "FrameSolver",
    "LookupTable",
    "MagrsError",
    "ModelSolver",
    "StepResult",
    "__version__",
    "calibrate",
    "check_model",
    "cobs_decode",
    "counts_to_uT",
    "decode_packet",
    "field_batch",
    "localize",
    "localize_model",
    "localize_multi",
    "lut_corrections",
    "model_jacobian",
    "num_threads",
    "simulate_model",
    "slerp",
    "termination_names",
]
__version__: str

class MagrsError(ValueError): ...

def field_batch(
    sensor_positions: npt.NDArray[np.float64],
    poses: npt.NDArray[np.float64],
    *,
    strength: float,
    model: str = "dipole",
    shape: str = "ring",
    inner_radius_mm: float = 0.0,
    outer_radius_mm: float = 0.0,
    length_mm: float = 0.0,
) -> npt.NDArray[np.float64]:
    """Field (T, N, 3) uT at sensors (N, 3) mm for poses (T, 6); strength in uT·mm³."""

def localize(
    sensor_positions: npt.NDArray[np.float64],
    readings: npt.NDArray[np.float64],
    *,
    strength: float,
    model: str = "dipole",
    shape: str = "ring",
    inner_radius_mm: float = 0.0,
    outer_radius_mm: float = 0.0,
    length_mm: float = 0.0,
    init: Optional[npt.NDArray[np.float64]] = None,
    track: bool = False,
    fit_strength: bool = False,
    fit_background: bool = False,
    sigma_uT: Union[float, npt.NDArray[np.float64]] = ...,
    range_uT: Union[float, npt.NDArray[np.float64]] = ...,
    rotations: Optional[npt.NDArray[np.float64]] = None,
    workspace: Optional[npt.NDArray[np.float64]] = None,
    grid: tuple[int, int, int] = ...,
    n_starts: int = 3,
    max_iterations: int = 100,
    ftol: float = 1e-12,
    xtol: float = 1e-10,
    gtol: float = 1e-10,
    restart_rms_uT: float = 3.0,
    threads: Optional[int] = None,
) -> dict[str, npt.NDArray[np.generic]]:
    """Localise frames (T, N, 3); returns a dict of per-frame arrays.

    Readings are in each sensor's own axes. ``rotations`` (N, 3, 3): R_i takes a
    vector from sensor i's axes to the array axes (v_array = R_i v_sensor); the
    modelled reading is R_i^T (B_array(s_i) + background); None: all identity.
    ``sigma_uT``: a float (default 0.3) or (N, 3) per reading axis (sensor axes);
    per-axis sigmas weight each residual by sigma_ref / sigma_ia with sigma_ref the
    smallest sigma, so ``covariance`` stays the noise covariance (J^T Sigma^-1 J)^-1.
    ``range_uT``: a float (default inf) or (N, 3); a reading at or beyond its axis
    range is dropped. ``residual_uT`` is the plain RMS (uT) of measured minus
    modelled readings over the used components, ``cost`` the weighted sum of
    squares sum((sigma_ref / sigma) r)^2 and ``chi2`` = sum((r / sigma)^2)."""

def simulate_model(
    model_json: str,
    poses: npt.NDArray[np.float64],
    t: npt.NDArray[np.float64],
    *,
    orientations: Optional[npt.NDArray[np.float64]] = None,
) -> npt.NDArray[np.float64]:
    """Readings (T, N, 3) uT of a forward-model JSON spec for poses (T, 6) at times (T,) s.

    ``orientations`` (T, 4): per-frame reference orientation of the magnet body, unit
    quaternions (w, x, y, z) rotating body axes into the reference frame (FORMAT 1a
    ``/frames/orientation``); NaN rows (and None) use the shortest-arc magnet frame
    ``e1 = x - (u_x / (1 + u_z)) (z + u)``, ``e2 = y - (u_y / (1 + u_z)) (z + u)``. The
    magnet frame is where ``marker_offset`` and ``magnetization_tilt`` live; a given
    orientation is turned by the shortest arc onto the pose axis when they differ. The
    same keyword, with the same meaning, exists on ``calibrate``, ``model_jacobian`` and
    ``localize_model``.

    A spec of K > 1 magnets (``more_magnets``: magnets 1..K-1, ``source`` magnet 0) takes
    K poses per frame, ``poses`` (T*K, 6) frame-major, and sums their fields before the
    sensor-side terms; it refuses ``orientations`` and the magnet-dependent terms
    (moment_scale, finite_magnet_size, magnetization_tilt, marker_offset). ``calibrate``
    and ``model_jacobian`` take such a spec with the poses held fixed (``fit_poses`` and
    ``profile_poses`` refused); ``localize_model`` refuses it."""

def calibrate(
    model_json: str,
    paths: list[str],
    steps: list[float],
    poses: npt.NDArray[np.float64],
    t: npt.NDArray[np.float64],
    readings: npt.NDArray[np.float64],
    weights: npt.NDArray[np.float64],
    *,
    max_iterations: int = 50,
    fit_poses: bool = False,
    orientations: Optional[npt.NDArray[np.float64]] = None,
) -> dict[str, Any]:
    """Fit the parameters at `paths` (JSON pointers into the model spec); chi2 with weights 1/sigma.

    With ``fit_poses=True`` the poses (T, 6) are starting values fitted jointly with the
    parameters (Schur-complement LM); the result then has ``poses`` and ``jtj`` is the
    parameters' information with every pose free. ``orientations`` (T, 4): per-frame
    reference orientations of the magnet body, as for ``simulate_model``."""

def model_jacobian(
    model_json: str,
    paths: list[str],
    steps: list[float],
    poses: npt.NDArray[np.float64],
    t: npt.NDArray[np.float64],
    readings: npt.NDArray[np.float64],
    weights: npt.NDArray[np.float64],
    *,
    profile_poses: bool = False,
    orientations: Optional[npt.NDArray[np.float64]] = None,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Weighted residuals (M,) and the Jacobian (M, P) in the parameters at `paths`;
    with ``profile_poses=True`` each frame's pose directions are projected out.
    ``orientations`` (T, 4): as for ``simulate_model``."""

def localize_model(
    model_json: str,
    readings: npt.NDArray[np.float64],
    weights: npt.NDArray[np.float64],
    init: npt.NDArray[np.float64],
    t: npt.NDArray[np.float64],
    *,
    init_in_array_frame: bool = True,
    max_iterations: int = 100,
    orientations: Optional[npt.NDArray[np.float64]] = None,
) -> dict[str, npt.NDArray[np.generic]]:
    """Localise frames with a composed forward model (poses in its reference frame).

    ``orientations`` (T, 4): per-frame reference orientations of the magnet body, as for
    ``simulate_model`` (the magnet frame follows the solved axis by the shortest arc)."""

def check_model(model_json: str) -> int:
    """Validate a forward-model JSON spec; returns the number of sensors."""

def termination_names() -> list[str]: ...
def num_threads() -> int: ...

# ---- the binary serial protocol (rust/src/bindings/wire.rs) ----
def decode_packet(
    segment: bytes,
) -> Union[
    tuple[int, int, float, npt.NDArray[np.int16], npt.NDArray[np.uint8]],
    tuple[str, str],
]:
    """One COBS segment (without its ``0x00``): ``(seq, t_us, lsb_uT, counts (n, 3),
    status (n,))``, or ``(kind, message)`` with kind ``"framing"`` or ``"crc"``."""

def cobs_decode(segment: bytes) -> tuple[Optional[bytes], Optional[str]]:
    """``(decoded, None)`` or ``(None, why)``."""

def counts_to_uT(
    counts: Union[npt.NDArray[np.int16], npt.NDArray[np.float64]],
    status: npt.NDArray[np.uint8],
    lsb_uT: float,
    range_uT: Union[float, npt.NDArray[np.float64]],
    *,
    integer: bool,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_], int, int, int]:
    """Counts (n, 3) to uT by the rules of ``magrs.hardware.protocol.counts_to_uT``:
    ``(B (n, 3), saturated (n, 3), sensors skipped, not ready, saturated)``."""

@final
class BinaryStream:
    """The binary v1 stream decoder (bounded buffer, sync discards), converting each
    packet to uT in the same call when a range is given."""

    def __new__(cls, max_segment: int) -> BinaryStream: ...
    def feed(
        self, data: bytes, range_uT: Union[float, npt.NDArray[np.float64], None] = None
    ) -> tuple[list[tuple[Any, ...]], int, int, int]:
        """``(packets, sync_discards, crc_failures, framing_errors)``; each packet
        ``(seq, t_us, lsb_uT, counts, status)``, with a range also ``B, saturated,
        skipped, not_ready, saturated sensors``."""
    def resync(self) -> None: ...
    def __getnewargs__(self) -> tuple[int]: ...
    def __getstate__(self) -> tuple[bytes, bool, bool, bool]: ...
    def __setstate__(self, state: tuple[bytes, bool, bool, bool]) -> None: ...
    @property
    def locked(self) -> bool: ...
    @property
    def buffered(self) -> int: ...
    @property
    def max_segment(self) -> int: ...
    @max_segment.setter
    def max_segment(self, value: int) -> None: ...

# ---- one live frame per call (rust/src/bindings/frame.rs) ----
@final
class FrameSolver:
    """A source-model localiser for one frame per call; the arguments of ``localize``
    (but the frame, the start and the restart threshold) are fixed when it is built.
    ``null_basis`` (3N, r) with ``null_inv_sigma`` (3N,): the answer carries the null
    chi-square ``|w|² - |Uᵀw|²`` (``w = b / sigma``) of the frame. ``tests``: the frame
    tests of ``FrameTests.whole_frame_args`` (n_unknowns, fit, reject and ratio
    thresholds, far ceiling, workspace lo+hi (6,), range centre (3,), range radius² mm²)
    that ``step`` applies; ``null_design`` (3N, p), the null model's weighted design, and
    ``enough`` (min_components, range_uT) let it take frames with unused components too."""

    def __new__(
        cls,
        sensor_positions: npt.NDArray[np.float64],
        *,
        strength: float,
        model: str = "dipole",
        shape: str = "ring",
        inner_radius_mm: float = 0.0,
        outer_radius_mm: float = 0.0,
        length_mm: float = 0.0,
        fit_strength: bool = False,
        fit_background: bool = False,
        sigma_uT: Union[float, npt.NDArray[np.float64]] = ...,
        range_uT: Union[float, npt.NDArray[np.float64]] = ...,
        rotations: Optional[npt.NDArray[np.float64]] = None,
        workspace: Optional[npt.NDArray[np.float64]] = None,
        grid: tuple[int, int, int] = ...,
        n_starts: int = 3,
        max_iterations: int = 100,
        null_basis: Optional[npt.NDArray[np.float64]] = None,
        null_inv_sigma: Optional[npt.NDArray[np.float64]] = None,
        tests: Optional[tuple[int, float, float, float, float, Sequence[float], Sequence[float], float]] = None,
        null_design: Optional[npt.NDArray[np.float64]] = None,
        enough: Optional[tuple[int, float]] = None,
        restart_floor_uT: float = 3.0,
    ) -> FrameSolver: ...
    def solve(
        self, frame: npt.NDArray[np.float64], init: Optional[npt.NDArray[np.float64]], restart_rms_uT: float
    ) -> tuple[npt.NDArray[np.float64], float, npt.NDArray[np.float64], bool, float, int, float]:
        """Frame (N, 3) uT, start (1, 6) or None (multi-start): pose (6,), residual_uT,
        covariance (6, 6), converged, chi2, n_used, null chi-square (NaN without ``null_basis``)."""
    def step(
        self, frame: npt.NDArray[np.float64], prev: Optional[npt.NDArray[np.float64]], restart_rms_uT: float
    ) -> Optional[
        Union[
            tuple[npt.NDArray[np.float64], float, npt.NDArray[np.float64], bool, bool, bool, bool],
            tuple[npt.NDArray[np.float64], float, npt.NDArray[np.float64], bool, float, int, float, int],
            tuple[()],
        ]
    ]:
        """Track a frame (N, 3) uT from ``prev`` (6,) or None (multi-start) with the ``tests``.
        Every component finite and in range: pose (6,) as solved, residual_uT, covariance
        (6, 6), converged, fit_ok, present, outside. With ``null_design`` (3N, p) and
        ``enough`` (min_components, range_uT), any other frame: ``()`` with too few usable
        components, else pose, residual_uT, covariance, converged, chi2, n_used, null
        chi-square and null rank (the caller's thresholds). None: take the general path."""
    def track(
        self,
        frame_uT: npt.NDArray[np.float64],
        prev: Optional[npt.NDArray[np.float64]],
        prev_rms_uT: float,
        bounded: bool,
    ) -> Optional[
        Union[
            tuple[StepResult, Optional[npt.NDArray[np.float64]], float],
            tuple[npt.NDArray[np.float64], float, npt.NDArray[np.float64], bool, float, int, float, int],
            tuple[()],
        ]
    ]:
        """``step`` with the track's bookkeeping (``Tracker.step``): a float64 frame (N, 3) uT
        from ``prev`` (6,) or None, restarted above ``max(restart_floor_uT, 3 x prev_rms_uT)``.
        A complete frame: (StepResult, the next start (6,) or None, its RMS); any other answer
        as ``step`` gives it; None also for a magnet outside the box when ``bounded``. A
        misaligned frame is a TypeError (convert it)."""

@final
class ModelSolver:
    """A composed forward model (model.json) parsed and composed once, solved for many
    batches or single frames (what ``localize_model`` does per call, without re-reading
    the JSON). ``jacobian``: ``"analytic"`` (the model's pose Jacobian, default) or
    ``"finite_difference"`` (forward differences, the reference path)."""

    def __new__(
        cls,
        model_json: str,
        *,
        max_iterations: int = 100,
        jacobian: str = "analytic",
        null_basis: Optional[npt.NDArray[np.float64]] = None,
        null_inv_sigma: Optional[npt.NDArray[np.float64]] = None,
        tests: Optional[tuple[int, float, float, float, float, Sequence[float], Sequence[float], float]] = None,
        null_background_uT: Optional[npt.NDArray[np.float64]] = None,
        full_weights: Optional[npt.NDArray[np.float64]] = None,
        clip_at_uT: float = ...,
    ) -> ModelSolver: ...
    @property
    def n_sensors(self) -> int: ...
    def localize(
        self,
        readings: npt.NDArray[np.float64],
        weights: npt.NDArray[np.float64],
        init: npt.NDArray[np.float64],
        t: npt.NDArray[np.float64],
        *,
        init_in_array_frame: bool = True,
        orientations: Optional[npt.NDArray[np.float64]] = None,
        threads: Optional[int] = None,
    ) -> dict[str, npt.NDArray[np.generic]]:
        """``localize_model`` with this model: frames (T, N, 3) uT, weights (T, N, 3) 1/uT,
        starts (T, 6), times (T,) s; ``threads`` workers (None: every core)."""

    def track(
        self,
        readings: npt.NDArray[np.float64],
        weights: npt.NDArray[np.float64],
        t: npt.NDArray[np.float64],
        fallback: Callable[[int], Optional[npt.NDArray[np.float64]]],
        *,
        restart_rms_uT: float = 3.0,
        threads: Optional[int] = None,
    ) -> dict[str, npt.NDArray[np.generic]]:
        """Track frames (T, N, 3): each from the previous frame's solution; the first frame
        (of each worker's chunk) and a frame whose warm solve fails (not converged, or RMS
        above ``max(restart_rms_uT, 3 x previous)``) start from ``fallback(k)``, a pose (6,)
        in the array frame or None (no solution). The results dict of ``localize``."""

    def solve(
        self,
        frame: npt.NDArray[np.float64],
        weights: npt.NDArray[np.float64],
        init: npt.NDArray[np.float64],
        t_s: float = 0.0,
    ) -> tuple[npt.NDArray[np.float64], float, npt.NDArray[np.float64], bool, float, int, float]:
        """One frame (N, 3) uT with weights (N, 3) from ``init`` (6,) in the reference frame,
        on the calling thread: pose (6,), residual_uT, covariance (6, 6), converged, chi2
        (the weighted cost), n_used, NaN."""

    def step(
        self, frame_uT: npt.NDArray[np.float64], prev: npt.NDArray[np.float64], t_s: float, bounded: bool
    ) -> Optional[tuple[StepResult, Optional[npt.NDArray[np.float64]], float]]:
        """One warm frame (N, 3) uT at ``t_s`` from ``prev`` (6,) in the reference frame, with
        the full weights, tested in the core (the ``tests`` it was built with): (StepResult,
        the next start (6,) or None, its RMS). None: no tests, a component not below
        ``clip_at_uT``, or a magnet outside the box when ``bounded`` (the caller's path)."""

@final
class StepResult:
    """One frame of ``magrs.Tracker.step``: pose (6,) mm + unit axis (NaN without a
    solution or a magnet; (K, 6) for K magnets), residual_uT, covariance (6, 6) (or
    (K, 6, 6)), converged, fit_ok, present, outside, covariance_joint (6K, 6K) or None.
    Immutable."""

    def __new__(
        cls,
        pose: npt.NDArray[np.float64],
        residual_uT: float,
        covariance: npt.NDArray[np.float64],
        converged: bool,
        fit_ok: bool = False,
        present: bool = False,
        outside: bool = False,
        covariance_joint: Optional[npt.NDArray[np.float64]] = None,
    ) -> StepResult: ...
    @property
    def pose(self) -> npt.NDArray[np.float64]: ...
    @property
    def residual_uT(self) -> float: ...
    @property
    def covariance(self) -> npt.NDArray[np.float64]: ...
    @property
    def converged(self) -> bool: ...
    @property
    def fit_ok(self) -> bool: ...
    @property
    def present(self) -> bool: ...
    @property
    def outside(self) -> bool: ...
    @property
    def covariance_joint(self) -> Optional[npt.NDArray[np.float64]]: ...
    def __reduce__(self) -> tuple[type[StepResult], tuple[object, ...]]: ...

# ---- PIRNet lookup-table compensation (rust/src/lut.rs) ----
@final
class LookupTable:
    """Pose-correction table (see magrs.solve.lut): grid axes (mm), orientation slots
    (O, 3), node-major corrections (nx·ny·nz·O, 3) in mm and rad."""

    def __new__(
        cls,
        x_mm: npt.NDArray[np.float64],
        y_mm: npt.NDArray[np.float64],
        z_mm: npt.NDArray[np.float64],
        orientations: npt.NDArray[np.float64],
        dpos_mm: npt.NDArray[np.float64],
        rotvec_rad: npt.NDArray[np.float64],
        *,
        k_orient: int = 4,
        max_angle_rad: float = ...,
    ) -> LookupTable: ...
    @property
    def n_nodes(self) -> int: ...
    def apply(
        self, estimates: npt.NDArray[np.float64], *, iterations: int = 3, threads: Optional[int] = None
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
        """Corrected poses (T, 6) and outside flags (T,) for estimates (T, 6)."""
    def interpolate(
        self, queries: npt.NDArray[np.float64]
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
        """One step at queries (T, 6): position correction (T, 3), corrected axis (T, 3), flags (T,)."""

def lut_corrections(
    truth: npt.NDArray[np.float64], estimate: npt.NDArray[np.float64]
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """p_true − p_est (M, 3) mm and the est → true axis rotation vector (M, 3) rad."""

def slerp(
    a: npt.NDArray[np.float64], b: npt.NDArray[np.float64], t: npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    """Spherical linear interpolation (eq. 13) of unit vectors a, b (T, 3) at t (T,)."""

# ---- several magnets at once (rust/src/solve/multi.rs) ----
def localize_multi(
    sensor_positions: npt.NDArray[np.float64],
    readings: npt.NDArray[np.float64],
    *,
    strengths: Sequence[float],
    shapes: Sequence[str],
    inner_radius_mm: Sequence[float],
    outer_radius_mm: Sequence[float],
    length_mm: Sequence[float],
    groups: Optional[Sequence[int]] = None,
    model: str = "dipole",
    init: Optional[npt.NDArray[np.float64]] = None,
    track: bool = False,
    fit_strength: bool = False,
    fit_background: bool = False,
    sigma_uT: Union[float, npt.NDArray[np.float64]] = ...,
    range_uT: Union[float, npt.NDArray[np.float64]] = ...,
    rotations: Optional[npt.NDArray[np.float64]] = None,
    workspace: Optional[npt.NDArray[np.float64]] = None,
    grid: tuple[int, int, int] = ...,
    n_starts: int = 3,
    n_seeds: int = 3,
    max_iterations: int = 100,
    ftol: float = 1e-12,
    xtol: float = 1e-10,
    gtol: float = 1e-10,
    restart_rms_uT: float = 3.0,
    threads: Optional[int] = None,
) -> dict[str, npt.NDArray[np.generic]]:
    """Localise K magnets (one strength and body per magnet) in frames (T, N, 3).

    ``init`` (T0, K, 6): a start for the first frame (T0 = 1) or one per frame;
    ``groups`` (K,): interchangeable magnets share an id. Returns pose (T, K, 6),
    strength (T, K), covariance (T, K, 6, 6), covariance_joint (T, 6K, 6K) and the
    per-frame arrays of ``localize``."""
