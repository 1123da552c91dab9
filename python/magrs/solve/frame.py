"""The lean per-frame path of :meth:`magrs.Tracker.step`: one live frame per call.

Everything that depends only on the rig (or on the calibrated model) is
computed once, when the :class:`SourceStep` / :class:`CalibratedStep` is
built: the core's keyword arguments (source, sensor rotations, per-axis
sigmas and ranges, workspace, multi-start settings), the weights of a
calibrated model, the saturation thresholds. Per frame only what changes is
checked: the shape (N, 3), and, with one absolute-value pass over the frame,
that every component is finite and inside its range (the common case); a
frame that is not then gets the full checks (no infinity, enough usable
components). The core's per-frame results are read straight from its result
tuple (:data:`Answer`) of ``_core.FrameSolver`` (no dict, no
:class:`~magrs.solve.result.Localization` for a source model).

A rig or model changed after the Tracker was built is not seen (rigs are
mutable dataclasses: build a new Tracker).
"""

from __future__ import annotations

import math
from typing import Any, Optional

import numpy as np

from .. import _core
from ..errors import MagrsError
from ..physics.model import CalibratedModel
from ..physics.sources import source_kwargs
from ..rig import Rig
from .detect import FrameTests
from .result import Localization
from .source import axes_or_float

Answer = tuple[np.ndarray, float, np.ndarray, bool, float, int, float]
"""One frame's answer: pose (6,), RMS residual (uT), covariance (6, 6), converged,
chi-square of the magnet model, reading components used, chi-square of the
background-only model of a complete frame (NaN where not computed)."""


def frame_array(frame_uT: Any, n_sensors: int) -> np.ndarray:
    """One frame as float64 (N, 3) (no copy when it already is one), else a MagrsError."""
    try:
        b = np.asarray(frame_uT, dtype=np.float64)
    except (TypeError, ValueError):
        raise MagrsError("frame_uT, t_s: expected an (N, 3) array of uT and a time in s") from None
    if not b.flags.aligned:  # the core reads aligned float64 only
        b = b.copy()
    if b.shape != (n_sensors, 3):
        raise MagrsError(f"frame_uT: expected shape ({n_sensors}, 3), got {b.shape}")
    return b


class SourceStep:
    """One frame with a nominal source model (dipole, octupole, exact), no correction.

    Parameters
    ----------
    rig : Rig
    model : str
        Source model name (:data:`magrs.MODELS`).
    fit_strength, fit_background : bool
    min_components : int
        A frame with fewer usable components (finite, ``|b| < rig.sensor.range_uT``,
        as :meth:`magrs.Tracker.localize` counts them) gets no solution.
    tests : FrameTests, optional
        The pipeline's frame tests (:class:`magrs.solve.detect.FrameTests`): the
        core then returns the null chi-square of a complete frame, and
        ``solver.track`` tracks a complete frame with the tests in one call
        (the :class:`~magrs.pipeline.StepResult`, the next start and its RMS).

    Attributes
    ----------
    range_axes_uT : ndarray, shape (N, 3)
        Per-axis ranges: the components the solver uses are ``|b| < range``.
    """

    def __init__(
        self,
        rig: Rig,
        model: str,
        *,
        fit_strength: bool,
        fit_background: bool,
        min_components: int,
        tests: Optional[FrameTests] = None,
    ) -> None:
        n = rig.n_sensors
        self.n_sensors = n
        self.positions = np.ascontiguousarray(rig.sensor_positions, dtype=np.float64)
        rng = np.broadcast_to(np.asarray(rig.range_uT_axes, dtype=np.float64), (n, 3))
        self.range_axes_uT = np.ascontiguousarray(rng)
        self.range_uT = float(rig.sensor.range_uT)  # the Tracker's "enough" count uses the sensor's range
        self.all_in_range_uT = min(self.range_uT, float(rng.min()))  # below this: every component usable
        self.min_components = int(min_components)
        self.n_components = 3 * n
        # a frame the core takes whole is in the sensor's range too: it has enough components
        self.whole_is_enough = float(rng.max()) <= self.range_uT and self.min_components <= 3 * n
        sigma = float(rig.sensor.noise_uT)
        self.restart_floor_uT = 10.0 * sigma
        self.kwargs = {
            **source_kwargs(rig, model),
            "fit_strength": bool(fit_strength),
            "fit_background": bool(fit_background),
            "sigma_uT": axes_or_float(rig.noise_uT_axes),
            "range_uT": axes_or_float(self.range_axes_uT),
            "rotations": rig.rotations,
            "workspace": rig.workspace.as_array(),
            "grid": (5, 5, 3),
            "n_starts": 3,
            "max_iterations": 100,
        }
        null: dict[str, Any] = {}
        if tests is not None:
            null = {"null_basis": tests.null.basis, "null_inv_sigma": tests.null.inv_sigma}
            # a frame is then tracked in one call (the thresholds of a partial frame's dof here)
            null["tests"] = tests.whole_frame_args()
            null["null_design"] = tests.null.design
            null["enough"] = (self.min_components, self.range_uT)
        self.solver = _core.FrameSolver(self.positions, **self.kwargs, **null, restart_floor_uT=self.restart_floor_uT)
        self._abs = np.empty((n, 3))

    def check(self, b: np.ndarray) -> tuple[bool, Optional[np.ndarray]]:
        """Whether frame ``b`` (N, 3) has enough usable components, and the
        components the solver will use (N, 3) bool, None when all of them.

        Raises
        ------
        MagrsError
            An infinite value (NaN marks a missing reading).
        """
        a = np.abs(b, out=self._abs)
        if a.max() < self.all_in_range_uT:  # False for NaN: the full checks below
            return True, None
        if np.isinf(a).any():
            raise MagrsError("frame_uT: infinite values (use NaN for a missing reading)")
        enough = int(np.count_nonzero(a < self.range_uT)) >= self.min_components
        return enough, a < self.range_axes_uT

    def restart_uT(self, prev_rms_uT: float) -> float:
        """The restart threshold ``max(10 sigma, 3 x prev_rms)`` (``10 sigma`` without a previous frame: NaN)."""
        floor = self.restart_floor_uT
        return floor if prev_rms_uT != prev_rms_uT else max(floor, 3.0 * prev_rms_uT)

    def solve_checked(
        self, b: np.ndarray, prev: Optional[np.ndarray], prev_rms_uT: float
    ) -> tuple[Optional[Answer], Optional[np.ndarray]]:
        """:meth:`solve` after :meth:`check`: the answer (None when the frame has
        too few usable components) and the components used (None: all).

        The core counts the components it uses; when that is all of them
        (every component finite and in its range) no check was needed, so the
        core runs first and the checks only on the frames it did not take whole.
        """
        a = None
        if self.whole_is_enough:
            try:
                a = self.solve(b, prev, prev_rms_uT)
            except MagrsError:
                if self.check(b)[0]:  # raises on an infinite value
                    raise
                return None, None
            if a[5] == self.n_components:
                return a, None
        enough, used = self.check(b)
        if not enough:
            return None, None
        return (self.solve(b, prev, prev_rms_uT) if a is None else a), used

    def solve(self, b: np.ndarray, prev: Optional[np.ndarray], prev_rms_uT: float) -> Answer:
        """The :data:`Answer` for frame ``b`` (N, 3), warm-started from ``prev``
        (1, 6) (else cold); ``prev_rms_uT`` (NaN: none) sets the restart threshold."""
        return self.solver.solve(b, prev, self.restart_uT(prev_rms_uT))

    def localization(self, b: np.ndarray, prev: Optional[np.ndarray], prev_rms_uT: float) -> Localization:
        """The same solve as a :class:`Localization` of one frame (for the rare bounded re-solve)."""
        kw = {**self.kwargs, "init": prev, "restart_rms_uT": self.restart_uT(prev_rms_uT), "threads": 1}
        return Localization.from_core(_core.localize(self.positions, b[None], **kw))


class CalibratedStep:
    """One warm frame with a calibrated model (no correction).

    Parameters
    ----------
    model : CalibratedModel
        Read once: its spec (as the core's JSON), weights, clipping and masked axes.
    min_components : int
    tests : FrameTests, optional
        The pipeline's frame tests; with ``background_uT`` (N, 3), the model's readings
        without the magnet, ``solver.step`` then solves and tests a warm frame whose
        every component has its full weight in one core call (a model without time
        terms and without masked components: ``fast``).
    """

    def __init__(
        self,
        model: CalibratedModel,
        min_components: int,
        tests: Optional[FrameTests] = None,
        background_uT: Optional[np.ndarray] = None,
    ) -> None:
        self.model = model
        self.spec_json = model.spec_json
        self.min_components = int(min_components)
        w = model.weights(np.zeros((1, model.n_sensors, 3)))[0]
        w.setflags(write=False)
        self.weights_full = w  # every component finite and unclipped
        self.n_full = int(np.count_nonzero(w))
        self.clip_at_uT = self._all_weighted_below(model, w)  # below this nothing is left out
        self.zero_t = np.zeros(1)
        self.time_terms = any(e in ("offset_drift", "time_lag") for e in model.effect_names)
        self.fast = (
            tests is not None and background_uT is not None and not self.time_terms
            and self.n_full == w.size >= self.min_components and self.clip_at_uT > 0.0
        )  # fmt: skip
        track: dict[str, Any] = {}
        if self.fast:
            assert tests is not None and background_uT is not None
            track = {"null_basis": tests.null.basis, "null_inv_sigma": tests.null.inv_sigma,
                     "tests": tests.whole_frame_args(), "full_weights": np.ascontiguousarray(w),
                     "null_background_uT": np.ascontiguousarray(background_uT, dtype=np.float64),
                     "clip_at_uT": self.clip_at_uT}  # fmt: skip
        self.solver = _core.ModelSolver(self.spec_json, max_iterations=100, **track)  # parsed and composed once

    @staticmethod
    def _all_weighted_below(model: CalibratedModel, w_full: np.ndarray) -> float:
        """A bound below which every finite component keeps its full weight: the clipping
        levels of ``model.weights`` (``clip_uT`` and each axis' rail, less 0.51 LSB of the
        axis), checked against ``model.weights`` itself on frames just below the bound (when
        that fails, -inf: ``model.weights`` on every frame)."""
        rig = model.rig
        lsb = np.asarray(rig.lsb_uT_axes, dtype=np.float64)
        rails = np.asarray(rig.range_uT_axes, dtype=np.float64) - lsb * 0.51
        if model.clip_uT:
            rails = np.minimum(rails, model.clip_uT - lsb * 0.51)
        bound = float(np.min(rails))
        if not bound > 0.0:
            return -math.inf
        probe = np.full((2, model.n_sensors, 3), np.nextafter(bound, 0.0) if math.isfinite(bound) else 1e300)
        probe[1] *= -1.0
        same = np.array_equal(model.weights(probe), np.broadcast_to(w_full, probe.shape))
        return bound if same else -math.inf

    def weights(self, b: np.ndarray) -> np.ndarray:
        """(N, 3) LM weights of frame ``b`` (as ``model.weights``; the cached array when nothing is left out).

        Raises
        ------
        MagrsError
            An infinite value (NaN marks a missing reading).
        """
        a = np.abs(b)
        if a.max() < self.clip_at_uT:  # False for NaN
            return self.weights_full
        if np.isinf(a).any():
            raise MagrsError("frame_uT: infinite values (use NaN for a missing reading)")
        return self.model.weights(b[None])[0]

    def answer(self, b: np.ndarray, w: np.ndarray, prev: np.ndarray, t: Optional[np.ndarray]) -> Answer:
        """:meth:`solve` as the :data:`Answer` tuple (``ModelSolver.solve``: no dict, no Localization);
        ``prev`` (6,)."""
        bb = b if w is self.weights_full else np.where(np.isnan(b), 0.0, b)
        return self.solver.solve(bb, w, prev, 0.0 if t is None else float(t[0]))

    def solve(self, b: np.ndarray, w: np.ndarray, prev: np.ndarray, t: Optional[np.ndarray]) -> Localization:
        """One frame ``b`` (N, 3) with weights ``w``, warm-started from ``prev`` (1, 6) in the model's frame."""
        # with the full weights every component is finite (nothing to zero); else NaN -> 0 (weight 0)
        bb = b if w is self.weights_full else np.where(np.isnan(b), 0.0, b)
        d = self.solver.localize(
            bb[None],
            w[None],
            prev,
            self.zero_t if t is None else t,
            init_in_array_frame=False,
            threads=1,
        )
        return Localization.from_core(d)
