"""Lookup-table compensation of pose estimates (the seed paper's section II-D).

The table is built on the paper's 20 mm grid of *true* magnet positions over
the workspace times a set of *true* axes (orientation slots, a Fibonacci
sphere): a forward model one trusts (PIRNet-corrected fields, or any
callable) gives the readings at every node, the plain dipole LM localises
them, and the node stores what that estimate must be corrected to:
``dpos = p_true − p_est`` (mm) and the rotation vector (rad) of the minimal
rotation from the estimated onto the true axis.

Applying it (in Rust, batched, GIL released: :class:`magrs._core.LookupTable`)
solves ``q = e ⊕ c(q)`` for the true pose ``q`` of an estimate ``e`` with a
few fixed-point steps, ``c`` interpolated by distance-weighted trilinear
interpolation over the 8 neighbouring grid nodes (eq. 12) for the position,
and slerp of the corrected axes (eq. 13) for the orientation, blended over
the nearest orientation slots. Queries outside the grid are clamped and
flagged.

File (``.npz``, :meth:`LookupTable.save`): ``format`` = ``"magrs-lut"``,
``version`` = 1, grid axes ``x_mm`` (nx,), ``y_mm`` (ny,), ``z_mm`` (nz,),
``orientations`` (O, 3), ``dpos_mm`` and ``rotvec_rad`` (nx, ny, nz, O, 3),
``estimates`` (nx, ny, nz, O, 6), ``rig`` (the rig as JSON), ``model``
(free text), ``k_orient``, ``max_angle_rad``; optional ``background_uT``
(N, 3) and ``base_model`` (the calibrated ``model.json`` as a JSON string,
for a physics + PIRNet table: it is applied to that model's LM estimates,
in its reference frame, on raw readings).

A table for physics + PIRNet is built with ``localizer=`` the calibrated-model
LM (:func:`magrs.solve.calibrated.localize_calibrated`) instead of the dipole LM.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np

from .. import _core
from ..errors import FormatError, MagrsError
from ..io import atomic_output
from ..physics.datasets import fibonacci_sphere
from ..rig import Rig
from .localization import localize

LUT_FORMAT = "magrs-lut"
LUT_VERSION = 1

Forward = Callable[[np.ndarray], np.ndarray]
"""A forward model: poses (P, 6) -> readings (P, N, 3) uT."""
Localizer = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
"""A localiser: (readings (P, N, 3) uT, starting poses (P, 6)) -> (poses (P, 6), converged (P,))."""


def _coverage_angle(orientations: np.ndarray) -> float:
    """1.5 × the largest nearest-neighbour angle between orientation slots (rad)."""
    if len(orientations) < 2:
        return float(np.pi)
    d = np.clip(orientations @ orientations.T, -1.0, 1.0)
    np.fill_diagonal(d, -1.0)
    return float(1.5 * np.arccos(d.max(axis=1)).max())


@dataclass
class LookupTable:
    """Pose-correction table (see the module documentation).

    Attributes
    ----------
    x_mm, y_mm, z_mm : ndarray
        Grid axes of the true positions, mm (strictly increasing).
    orientations : ndarray, shape (O, 3)
        Orientation slots (true unit axes).
    dpos_mm : ndarray, shape (nx, ny, nz, O, 3)
        ``p_true − p_est`` at each node, mm.
    rotvec_rad : ndarray, shape (nx, ny, nz, O, 3)
        Rotation vector of the minimal rotation from the estimated onto the true axis, rad.
    rig : Rig
        The rig the table belongs to.
    estimates : ndarray, shape (nx, ny, nz, O, 6), optional
        The dipole-LM estimates at the nodes (kept for inspection).
    k_orient : int
        Orientation slots blended per query.
    max_angle_rad : float
        A query whose nearest slot is further than this is flagged.
    model : str
        What produced the node readings (free text).
    background_uT : ndarray, shape (N, 3), optional
        Magnet-removed readings to subtract from recordings without a
        background block of their own (from the PIRNet model's training recording).
    base_model : str, optional
        For a physics + PIRNet table: the calibrated model (``model.json`` as
        JSON) whose LM estimates the table corrects; None for the dipole LM.
    """

    x_mm: np.ndarray
    y_mm: np.ndarray
    z_mm: np.ndarray
    orientations: np.ndarray
    dpos_mm: np.ndarray
    rotvec_rad: np.ndarray
    rig: Rig
    estimates: Optional[np.ndarray] = None
    k_orient: int = 4
    max_angle_rad: float = float("inf")
    model: str = ""
    background_uT: Optional[np.ndarray] = None
    base_model: Optional[str] = None
    _core_table: Any = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.x_mm, self.y_mm, self.z_mm = (
            np.ascontiguousarray(a, dtype=np.float64) for a in (self.x_mm, self.y_mm, self.z_mm)
        )
        self.orientations = np.ascontiguousarray(self.orientations, dtype=np.float64)
        shape = (len(self.x_mm), len(self.y_mm), len(self.z_mm), len(self.orientations), 3)
        for name in ("dpos_mm", "rotvec_rad"):
            a = np.ascontiguousarray(getattr(self, name), dtype=np.float64)
            if a.shape != shape:
                raise MagrsError(f"{name}: expected shape {shape}, got {a.shape}")
            setattr(self, name, a)
        self._core_table = _core.LookupTable(
            self.x_mm,
            self.y_mm,
            self.z_mm,
            self.orientations,
            self.dpos_mm.reshape(-1, 3),
            self.rotvec_rad.reshape(-1, 3),
            k_orient=int(self.k_orient),
            max_angle_rad=float(self.max_angle_rad),
        )

    @property
    def shape(self) -> tuple[int, int, int, int]:
        """``(nx, ny, nz, O)``."""
        return (len(self.x_mm), len(self.y_mm), len(self.z_mm), len(self.orientations))

    def apply(
        self, estimates: Any, *, iterations: int = 3, threads: Optional[int] = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Correct pose estimates.

        Parameters
        ----------
        estimates : array_like, shape (T, 6) or (6,)
            Dipole-LM estimates: centre (mm) and unit axis. NaN rows stay NaN.
        iterations : int
            Fixed-point steps of ``q = e ⊕ c(q)`` (1: the correction at the estimate itself).
        threads : int, optional
            Worker threads (default: all cores for batches of 256 frames or more).

        Returns
        -------
        poses : ndarray, shape (T, 6)
            Corrected poses (mm, unit axis).
        outside : ndarray of bool, shape (T,)
            The query was clamped onto the grid (or beyond the orientation coverage).
        """
        e = np.ascontiguousarray(np.asarray(estimates, dtype=np.float64).reshape(-1, 6))
        if iterations < 1:
            raise MagrsError(f"iterations: must be >= 1, got {iterations}")
        out, flags = self._core_table.apply(e, iterations=int(iterations), threads=threads)
        return out, flags

    def interpolate(self, queries: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One interpolation step at (true-pose) queries (T, 6): the position
        correction (T, 3) mm, the query axis corrected (T, 3), outside flags (T,)."""
        q = np.ascontiguousarray(np.asarray(queries, dtype=np.float64).reshape(-1, 6))
        dp, ax, fl = self._core_table.interpolate(q)
        return dp, ax, fl

    # ------------------------------------------------------------------ file
    def save(self, path: Union[str, Path]) -> None:
        """Write the table as ``.npz`` (see the module documentation), atomically
        (a temporary file beside ``path`` renamed into place)."""
        extra: dict[str, Any] = {} if self.estimates is None else {"estimates": self.estimates}
        if self.background_uT is not None:
            extra["background_uT"] = np.asarray(self.background_uT, dtype=np.float64)
        if self.base_model is not None:
            extra["base_model"] = np.array(self.base_model)
        with atomic_output(path) as tmp, open(tmp, "wb") as f:
            np.savez_compressed(
                f,
                format=np.array(LUT_FORMAT),
                version=np.array(LUT_VERSION),
                x_mm=self.x_mm,
                y_mm=self.y_mm,
                z_mm=self.z_mm,
                orientations=self.orientations,
                dpos_mm=self.dpos_mm,
                rotvec_rad=self.rotvec_rad,
                rig=np.array(json.dumps(self.rig.to_dict())),
                model=np.array(self.model),
                k_orient=np.array(self.k_orient),
                max_angle_rad=np.array(self.max_angle_rad),
                **extra,
            )

    @classmethod
    def load(cls, path: Union[str, Path]) -> LookupTable:
        """Read a table written by :meth:`save`, every item checked (a
        :class:`~magrs.errors.FormatError` naming the item otherwise)."""
        try:
            z = np.load(path, allow_pickle=False)
        except FileNotFoundError:
            raise FormatError(f"{path}: no such lookup table file") from None
        except Exception as e:  # OSError, ValueError, zip errors: not a readable .npz
            why = " ".join(str(e).split())[:200]
            raise FormatError(f"{path}: not a readable lookup table ({type(e).__name__}: {why})") from None
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise FormatError(f"{path}: not a lookup table (a single .npy array; a table is the .npz of build-lut)")
        with z:
            return cls(**_lut_items(_NpzItems(z, path)))


class _NpzItems:
    """Typed, checked reads of the items of an opened ``.npz`` (each error names the item)."""

    def __init__(self, z: Any, path: Union[str, Path]) -> None:
        self.z, self.path = z, path

    def fail(self, name: str, why: str) -> FormatError:
        flat = " ".join(f"{self.path}: lookup table item {name}: {why}".split())  # one line
        return FormatError(flat if len(flat) <= 400 else flat[:397] + "...")

    def has(self, name: str) -> bool:
        return name in self.z.files

    def raw(self, name: str) -> np.ndarray:
        if not self.has(name):
            raise FormatError(f"{self.path}: lookup table lacks {name}")
        try:
            return np.asarray(self.z[name])
        except Exception as e:  # object arrays (allow_pickle=False), corrupt members
            raise self.fail(name, f"unreadable ({type(e).__name__}: {e})") from None

    def text(self, name: str) -> str:
        a = self.raw(name)
        if a.ndim != 0 or a.dtype.kind != "U":
            raise self.fail(name, f"expected a text scalar, got dtype {a.dtype} shape {a.shape}")
        return str(a)

    def number(self, name: str, *, integer: bool = False) -> float:
        a = self.raw(name)
        kinds = "iu" if integer else "iuf"
        if a.ndim != 0 or a.dtype.kind not in kinds or a.dtype == np.bool_:
            what = "an integer" if integer else "a number"
            raise self.fail(name, f"expected {what} scalar, got dtype {a.dtype} shape {a.shape}")
        return int(a) if integer else float(a)

    def array(self, name: str, shape: tuple[Optional[int], ...], *, finite: bool = True) -> np.ndarray:
        a = self.raw(name)
        if a.dtype.kind not in "iuf" or a.dtype == np.bool_:
            raise self.fail(name, f"must hold real numbers, got dtype {a.dtype}")
        if a.ndim != len(shape) or any(w is not None and w != g for w, g in zip(shape, a.shape)):
            want = "(" + ", ".join("*" if w is None else str(w) for w in shape) + ")"
            raise self.fail(name, f"expected shape {want}, got {a.shape}")
        a = a.astype(np.float64)
        if finite and not np.isfinite(a).all():
            raise self.fail(name, "must be finite")
        return a


def _lut_rig(items: _NpzItems) -> Rig:
    text = items.text("rig")
    try:
        doc = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as e:
        raise items.fail("rig", f"not valid JSON ({e})") from None
    try:
        return Rig.from_dict(doc)
    except MagrsError as e:  # names rig.<key> itself
        if str(e).startswith("rig"):
            raise items.fail(str(e).split(":", 1)[0], str(e).split(":", 1)[-1].strip()) from None
        raise items.fail("rig", str(e)) from None
    except (TypeError, KeyError, AttributeError, IndexError, OverflowError, RecursionError) as e:
        raise items.fail("rig", f"malformed ({type(e).__name__}: {e})") from None


def _lut_items(items: _NpzItems) -> dict[str, Any]:
    """The keyword arguments of :class:`LookupTable` from a ``.npz``, each item checked."""
    if not items.has("format") or items.text("format") != LUT_FORMAT:
        raise FormatError(f"{items.path}: not a magrs lookup table (no format {LUT_FORMAT!r})")
    version = items.number("version", integer=True)
    if version != LUT_VERSION:
        raise items.fail("version", f"{version} is not supported ({LUT_VERSION})")
    axes = {}
    for name in ("x_mm", "y_mm", "z_mm"):
        a = items.array(name, (None,))
        if len(a) == 0 or np.any(np.diff(a) <= 0):
            raise items.fail(name, "must be a non-empty, strictly increasing grid axis (mm)")
        axes[name] = a
    ori = items.array("orientations", (None, 3))
    if len(ori) == 0 or np.any(np.linalg.norm(ori, axis=1) < 1e-9):
        raise items.fail("orientations", "must hold at least one non-zero axis")
    shape = (len(axes["x_mm"]), len(axes["y_mm"]), len(axes["z_mm"]), len(ori))
    rig = _lut_rig(items)
    out: dict[str, Any] = {
        **axes,
        "orientations": ori,
        "dpos_mm": items.array("dpos_mm", (*shape, 3)),
        "rotvec_rad": items.array("rotvec_rad", (*shape, 3)),
        "rig": rig,
        "estimates": items.array("estimates", (*shape, 6), finite=False) if items.has("estimates") else None,
        "model": items.text("model") if items.has("model") else "",
        "background_uT": items.array("background_uT", (rig.n_sensors, 3)) if items.has("background_uT") else None,
        "base_model": items.text("base_model") if items.has("base_model") else None,
    }
    k = items.number("k_orient", integer=True) if items.has("k_orient") else 4
    if not 1 <= k <= 2**31:
        raise items.fail("k_orient", f"must be an integer >= 1 (orientation slots blended), got {k}")
    angle = items.number("max_angle_rad") if items.has("max_angle_rad") else float("inf")
    if not angle > 0:
        raise items.fail("max_angle_rad", f"must be > 0 (inf: no limit), got {angle}")
    if out["base_model"] is not None:
        try:
            json.loads(out["base_model"])
        except (json.JSONDecodeError, RecursionError) as e:
            raise items.fail("base_model", f"not valid JSON ({e})") from None
    return {**out, "k_orient": int(k), "max_angle_rad": angle}


def lut_grid(rig: Rig, step_mm: float = 20.0, margin_mm: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Grid axes (mm) over the rig's workspace at ``step_mm`` (the paper's 20 mm),
    widened by ``margin_mm`` on every side."""
    if not step_mm > 0:
        raise MagrsError(f"step_mm: must be > 0, got {step_mm}")
    if not margin_mm >= 0:
        raise MagrsError(f"margin_mm: must be >= 0, got {margin_mm}")
    lo, hi = rig.workspace.as_array()
    lo, hi = lo - margin_mm, hi + margin_mm
    axes = []
    for a in range(3):
        n = max(1, round((hi[a] - lo[a]) / step_mm) + 1)
        axes.append(np.linspace(lo[a], hi[a], n) if n > 1 else np.array([0.5 * (lo[a] + hi[a])]))
    return axes[0], axes[1], axes[2]


def build_lut(
    forward: Forward,
    rig: Rig,
    *,
    step_mm: float = 20.0,
    margin_mm: float = 0.0,
    n_orientations: int = 144,
    orientations: Optional[np.ndarray] = None,
    k_orient: int = 4,
    clip: bool = True,
    model: str = "",
    background_uT: Optional[np.ndarray] = None,
    chunk: int = 16384,
    progress: bool = False,
    localizer: Optional[Localizer] = None,
    base_model: Optional[str] = None,
) -> LookupTable:
    """Build a correction table from a forward model.

    Parameters
    ----------
    forward : callable
        Readings (P, N, 3) uT of the model one trusts for poses (P, 6)
        (e.g. :meth:`magrs.learn.pirnet.PIRNet.corrected_field`).
    rig : Rig
        Sensor positions, magnet (the dipole LM's strength) and workspace (the grid).
    step_mm : float
        Grid step (the paper's 20 mm).
    margin_mm : float
        Widen the grid beyond the workspace by this much on every side, so
        that estimates just outside it are still interpolated, not clamped.
    n_orientations : int
        Orientation slots on a Fibonacci sphere (ignored when ``orientations`` is given).
    orientations : ndarray, shape (O, 3), optional
        Explicit orientation slots.
    k_orient : int
        Slots blended per query.
    clip : bool
        Clip the node readings at the sensor range, so saturated components
        are left out of the LM exactly as with measured frames.
    model : str
        Description stored with the table.
    background_uT : ndarray, shape (N, 3), optional
        Stored with the table (see :class:`LookupTable`).
    chunk : int
        Nodes per forward/localize call.
    progress : bool
        Show a tqdm progress bar.
    localizer : callable, optional
        ``(readings (P, N, 3), init (P, 6)) -> (poses (P, 6), converged (P,))``:
        the localiser whose estimates the table corrects (default: the Rust
        dipole LM started at the true pose). With a localiser, components at
        or beyond the sensor range are set to NaN (left out) when ``clip``.
    base_model : str, optional
        Stored with the table (see :class:`LookupTable`).

    Returns
    -------
    LookupTable
    """
    from tqdm import tqdm

    xs, ys, zs = lut_grid(rig, step_mm, margin_mm)
    ori = fibonacci_sphere(int(n_orientations)) if orientations is None else np.asarray(orientations, dtype=np.float64)
    if ori.ndim != 2 or ori.shape[1] != 3 or len(ori) == 0:
        raise MagrsError(f"orientations: expected shape (O, 3) with O >= 1, got {ori.shape}")
    ori = ori / np.linalg.norm(ori, axis=1, keepdims=True)
    gx, gy, gz = np.meshgrid(xs, ys, zs, indexing="ij")
    pos = np.column_stack([gx.ravel(), gy.ravel(), gz.ravel()])
    truth = np.hstack([np.repeat(pos, len(ori), axis=0), np.tile(ori, (len(pos), 1))])
    est = np.full_like(truth, np.nan)
    r = rig.sensor.range_uT
    for s in tqdm(
        range(0, len(truth), chunk), desc="build-lut", unit="chunk", disable=None if progress else True, leave=False
    ):
        e = min(len(truth), s + chunk)
        b = np.asarray(forward(truth[s:e]), dtype=np.float64)
        if b.shape != (e - s, rig.n_sensors, 3):
            raise MagrsError(f"forward: expected readings of shape {(e - s, rig.n_sensors, 3)}, got {b.shape}")
        if localizer is not None:
            if clip:
                b = np.where(np.abs(b) >= r, np.nan, b)
            pose, conv = localizer(b, truth[s:e])
            ok = np.asarray(conv, dtype=bool) & np.all(np.isfinite(pose), axis=1)
            est[s:e][ok] = np.asarray(pose)[ok]
            continue
        if clip:
            b = np.clip(b, -r, r)
        res = localize(b, rig, init=truth[s:e], restart_rms_uT=1e9)
        ok = res.converged & np.all(np.isfinite(res.pose), axis=1)
        est[s:e][ok] = res.pose[ok]
    bad = ~np.all(np.isfinite(est), axis=1)
    est_f = np.where(bad[:, None], truth, est)  # failed nodes: no correction
    dpos, rot = _core.lut_corrections(truth, est_f)
    shape = (len(xs), len(ys), len(zs), len(ori))
    return LookupTable(
        x_mm=xs,
        y_mm=ys,
        z_mm=zs,
        orientations=ori,
        dpos_mm=dpos.reshape(*shape, 3),
        rotvec_rad=rot.reshape(*shape, 3),
        rig=rig,
        estimates=est.reshape(*shape, 6),
        k_orient=k_orient,
        max_angle_rad=_coverage_angle(ori),
        model=model + (f" ({int(bad.sum())} nodes without a converged estimate)" if bad.any() else ""),
        background_uT=background_uT,
        base_model=base_model,
    )
