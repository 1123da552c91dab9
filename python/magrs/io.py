"""Files: the recording (docs/formats.md section 1) and pose estimates (section 4).

Both are HDF5. Readers validate everything the format asks for and raise a
:class:`~magrs.errors.FormatError` (a ``ValueError``) naming the missing or
malformed item. :class:`RecordingWriter` appends frames to chunked,
compressed, resizable datasets and flushes as it goes, so a recording stays
valid (holding every frame appended) when the writer is interrupted.

Extensions beyond v1 (optional, ignored by v1 readers): ``/array`` attrs
``noise_uT`` and ``grid_shape``; ``/workspace`` attrs ``min_mm``, ``max_mm``;
``/magnet`` attr ``moment_Am2`` (a point-dipole magnet's moment).

Items for real rigs (docs/formats.md section 1a): ``/array/orientations``
(each sensor reads in its own axes), per-axis / per-sensor ``range_uT`` and
``lsb_uT``, per-sensor ``sensor_model``, ``/array/noise_uT`` (N, 3),
``/frames/orientation`` (T, 4) and ``/calibration`` (applied once, on
reading: :attr:`Recording.B` holds the calibrated readings, the file keeps
the raw ones). A file with orientations or a calibration is version 2.
"""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Optional, TypeVar, Union

import h5py
import numpy as np

from . import _validate
from ._rigmath import quat_to_matrix, quaternions_array
from .errors import FormatError, MagrsError
from .rig import Magnet, Rig, SensorModel, Workspace

PathLike = Union[str, Path]

RECORDING_FORMAT = "magrs-recording"
POSES_FORMAT = "magrs-poses"
VERSION = 1
"""Version of files without the real-rig items of section 1a (and of pose files)."""
VERSION_RIG = 2
"""Version of a recording holding ``/array/orientations`` or ``/calibration`` (docs/formats.md 1a)."""
VERSIONS_READ = (1, 2)
AXIS_TOL_DEG = 0.1
"""``/frames/orientation`` must rotate e_z onto the pose axis within this angle."""


@dataclass(frozen=True)
class Calibration:
    """A per-sensor calibration made by another tool (docs/formats.md section 1a).

    ``corrected = matrix @ (raw - offset_uT)``, in each sensor's own axes.

    Attributes
    ----------
    offset_uT : ndarray, shape (N, 3)
    matrix : ndarray, shape (N, 3, 3)
    """

    offset_uT: np.ndarray
    matrix: np.ndarray

    def __post_init__(self) -> None:
        off = np.asarray(self.offset_uT)
        mat = np.asarray(self.matrix)
        if off.dtype.kind not in "iuf" or mat.dtype.kind not in "iuf":
            raise MagrsError("calibration: offset_uT and matrix must be real numbers")
        off = np.ascontiguousarray(off, dtype=np.float64)
        mat = np.ascontiguousarray(mat, dtype=np.float64)
        if off.ndim != 2 or off.shape[1] != 3:
            raise MagrsError(f"calibration: offset_uT has shape {off.shape}, expected (N, 3)")
        if mat.shape != (off.shape[0], 3, 3):
            raise MagrsError(f"calibration: matrix has shape {mat.shape}, expected ({off.shape[0]}, 3, 3)")
        for name, arr in (("offset_uT", off), ("matrix", mat)):
            bad = np.flatnonzero(~np.all(np.isfinite(arr.reshape(arr.shape[0], -1)), axis=1))
            if bad.size:
                raise MagrsError(f"calibration: {name} of sensor {int(bad[0])} is not finite")
        cond = np.linalg.cond(mat)
        bad = np.flatnonzero(~(cond < 1e8))
        if bad.size:
            i = int(bad[0])
            raise MagrsError(f"calibration: matrix of sensor {i} is singular (condition number {cond[i]:.3g})")
        object.__setattr__(self, "offset_uT", off)
        object.__setattr__(self, "matrix", mat)

    @property
    def n_sensors(self) -> int:
        return int(self.offset_uT.shape[0])

    def apply(self, raw_uT: np.ndarray) -> np.ndarray:
        """Calibrated readings (..., N, 3) of raw readings (..., N, 3)."""
        return np.einsum("nij,...nj->...ni", self.matrix, np.asarray(raw_uT, dtype=np.float64) - self.offset_uT)

    def invert(self, corrected_uT: np.ndarray) -> np.ndarray:
        """Raw readings (..., N, 3) of calibrated readings (the inverse of :meth:`apply`)."""
        inv = np.linalg.inv(self.matrix)
        return np.einsum("nij,...nj->...ni", inv, np.asarray(corrected_uT, dtype=np.float64)) + self.offset_uT


@dataclass
class Recording:
    """A recording in memory (T frames, N sensors).

    Attributes
    ----------
    rig : Rig
    t : ndarray, shape (T,)
        Frame times, s.
    B : ndarray, shape (T, N, 3)
        Readings, uT, NaN where missing.
    pose : ndarray, shape (T, 6), optional
        Reference poses (NaN rows where unknown).
    config : ndarray of int64, shape (T,), optional
        Static configuration id of each frame.
    background : ndarray, shape (K, N, 3), optional
        Readings with the magnet removed.
    source : str
        ``"simulated"`` or ``"measured"``.
    description : str
    calibration : Calibration, optional
        A per-sensor calibration of another tool. When given, ``B`` and
        ``background`` hold the calibrated readings (applied once, when the
        file was read); the file keeps the raw ones.
    orientation : ndarray, shape (T, 4), or (T, K, 4) with K magnets, optional
        Full reference orientation of the magnet body per frame (unit
        quaternion w, x, y, z; NaN rows where unknown), docs/formats.md 1a.
    unreadable_frames : int
        Frames of the file left out when it was read: the last ones, which
        an interrupted writer left unwritten or damaged (0 for a whole file).
    """

    rig: Rig
    t: np.ndarray
    B: np.ndarray
    pose: Optional[np.ndarray] = None
    config: Optional[np.ndarray] = None
    background: Optional[np.ndarray] = None
    source: str = "simulated"
    description: str = ""
    calibration: Optional[Calibration] = None
    orientation: Optional[np.ndarray] = None
    unreadable_frames: int = 0

    @property
    def n_frames(self) -> int:
        return int(self.B.shape[0])

    @property
    def raw_B(self) -> np.ndarray:
        """(T, N, 3) readings as the sensors gave them (before the calibration, if any)."""
        return self.B if self.calibration is None else self.calibration.invert(self.B)

    @property
    def saturated(self) -> np.ndarray:
        """(T, N, 3) bool: raw readings at or beyond the range of their sensor axis."""
        return np.abs(np.nan_to_num(self.raw_B, nan=0.0)) >= self.rig.range_uT_axes

    def background_mean_uT(self) -> Optional[np.ndarray]:
        """Mean magnet-removed reading (N, 3) uT of ``/background/B``, or None (absent or not finite)."""
        if self.background is None or len(self.background) == 0:
            return None
        bg = np.nanmean(self.background, axis=0)
        return None if not np.all(np.isfinite(bg)) else bg

    def __post_init__(self) -> None:
        self.t = _real("t", self.t)
        self.B = _real("B", self.B)
        self.pose = None if self.pose is None else _real("pose", self.pose)
        self.background = None if self.background is None else _real("background", self.background)
        if self.config is not None:
            self.config = _integral(_real("config", self.config), "config", "recording")
        _check_frames(self.rig.n_sensors, self.t, self.B, self.pose, self.config, self.background, "recording")
        if self.source not in ("simulated", "measured"):
            raise FormatError(f"source: must be 'simulated' or 'measured', got {self.source!r}")
        if self.calibration is not None and self.calibration.n_sensors != self.rig.n_sensors:
            raise FormatError(
                f"calibration: for {self.calibration.n_sensors} sensors, the rig has {self.rig.n_sensors}"
            )
        _check_magnets(self.rig, self.pose, self.orientation, "recording")
        if self.orientation is not None:
            self.orientation = _check_orientation(self.orientation, self.pose, "recording")

    @property
    def version(self) -> int:
        """The file version this recording is written with (2 with section 1a's version-2 items)."""
        needs_2 = self.rig.sensor_orientations is not None or self.calibration is not None or self.rig.n_magnets > 1
        return VERSION_RIG if needs_2 else VERSION


def _check_magnets(rig: Rig, pose: Optional[np.ndarray], orientation: Any, where: str) -> None:
    """K-magnet reference poses (T, K, 6) need a rig of K magnets (``/magnets/<k>``, docs/formats.md 1a)."""
    if pose is None:
        return
    k = 1 if pose.ndim == 2 else pose.shape[1]
    if k != rig.n_magnets or (pose.ndim == 3 and k == 1):
        want = "(T, 6)" if rig.n_magnets == 1 else f"(T, {rig.n_magnets}, 6)"
        raise FormatError(
            f"{where}: /frames/pose has shape {pose.shape}; the rig has {rig.n_magnets} magnet(s): {want}"
        )


def _real(name: str, value: Any) -> np.ndarray:
    """An array of a :class:`Recording` as float64 (a masked array's masked entries NaN: no value)."""
    arr = np.asarray(value)
    if arr.dtype.kind not in "iufb":
        raise FormatError(f"recording: {name} must hold real numbers, got dtype {arr.dtype}")
    return _validate.unmasked(value, arr)


def _check_orientation(q: Any, pose: Optional[np.ndarray], where: str, k: int = 1) -> np.ndarray:
    """Validate ``/frames/orientation`` (T, 4), or (T, K, 4) beside (T, K, 6) poses, against
    ``/frames/pose`` (docs/formats.md 1a)."""
    arr = np.asarray(q, dtype=np.float64)
    if pose is None:
        raise FormatError(f"{where}: /frames/orientation needs /frames/pose")
    if arr.shape != (*pose.shape[:-1], 4):
        want = ", ".join(str(n) for n in (*pose.shape[:-1], 4))
        raise FormatError(f"{where}: /frames/orientation has shape {arr.shape}, expected ({want}) like /frames/pose")
    if pose.ndim == 3:  # K magnets: one row per frame and magnet (row i = frame i // K, magnet i % K)
        return _check_orientation(arr.reshape(-1, 4), pose.reshape(-1, 6), where, pose.shape[1]).reshape(arr.shape)
    known = ~np.any(np.isnan(arr), axis=1)
    try:
        unit = quaternions_array("/frames/orientation", arr[known], int(known.sum()))
    except MagrsError as e:
        raise FormatError(f"{where}: {e}") from None
    axis = quat_to_matrix(unit)[:, :, 2]
    both = np.all(np.isfinite(pose[known, 3:]), axis=1)
    cos = np.einsum(
        "ij,ij->i", axis[both], pose[known][both, 3:] / np.linalg.norm(pose[known][both, 3:], axis=1)[:, None]
    )
    ang = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    if ang.size and ang.max() > AXIS_TOL_DEG:
        i = int(np.flatnonzero(known)[np.flatnonzero(both)[np.argmax(ang)]])
        row = f"row {i}" if k == 1 else f"frame {i // k} magnet {i % k}"
        raise FormatError(
            f"{where}: /frames/orientation {row} turns e_z {ang.max():.3g} deg away from the pose axis "
            f"(at most {AXIS_TOL_DEG} deg)"
        )
    out = np.full_like(arr, np.nan)
    out[known] = unit
    return out


def _check_frames(
    n: int,
    t: np.ndarray,
    b: np.ndarray,
    pose: Optional[np.ndarray],
    config: Optional[np.ndarray],
    background: Optional[np.ndarray],
    where: str,
) -> None:
    if b.ndim != 3 or b.shape[1:] != (n, 3):
        raise FormatError(f"{where}: /frames/B has shape {b.shape}, expected (T, {n}, 3) for {n} sensors")
    nt = b.shape[0]
    if t.shape != (nt,):
        raise FormatError(f"{where}: /frames/t has shape {t.shape}, expected ({nt},) like /frames/B")
    if not np.all(np.isfinite(t)):
        raise FormatError(f"{where}: /frames/t holds non-finite times")
    if np.any(np.isinf(b)):
        raise FormatError(f"{where}: /frames/B holds infinite readings (NaN means no reading)")
    if pose is not None:
        if pose.shape != (nt, 6) and not (pose.ndim == 3 and pose.shape[0] == nt and pose.shape[2] == 6):
            raise FormatError(f"{where}: /frames/pose has shape {pose.shape}, expected ({nt}, 6) or ({nt}, K, 6)")
        pose = pose.reshape(-1, 6)  # K magnets: one row per magnet and frame
        known = ~np.any(np.isnan(pose), axis=1)
        if np.any(np.isinf(pose)):
            raise FormatError(f"{where}: /frames/pose holds infinite values")
        norms = np.linalg.norm(pose[known, 3:], axis=1)
        if norms.size and np.any(np.abs(norms - 1.0) > 1e-3):
            i = int(np.flatnonzero(known)[np.argmax(np.abs(norms - 1.0))])
            raise FormatError(
                f"{where}: /frames/pose row {i} has an axis of norm {norms.max():.4g}, expected a unit vector"
            )
    if config is not None and config.shape != (nt,):
        raise FormatError(f"{where}: /frames/config has shape {config.shape}, expected ({nt},)")
    if background is not None and (background.ndim != 3 or background.shape[1:] != (n, 3)):
        raise FormatError(f"{where}: /background/B has shape {background.shape}, expected (K, {n}, 3)")
    if background is not None and np.any(np.isinf(background)):
        raise FormatError(f"{where}: /background/B holds infinite readings (NaN means no reading)")


# --------------------------------------------------------------------- rig I/O
def _spec_attr(per_axis: Optional[np.ndarray], scalar: float) -> Any:
    """An ``/array`` spec attribute: a float, [3] (per axis) or [N][3] (per sensor)."""
    if per_axis is None:
        return float(scalar)
    if np.all(per_axis == per_axis[0]):
        return np.asarray(per_axis[0], dtype=np.float64)
    return np.asarray(per_axis, dtype=np.float64)


def _write_rig(f: h5py.File, rig: Rig) -> None:
    arr = f.require_group("array")
    if "positions" not in arr:
        arr.create_dataset("positions", data=rig.sensor_positions)
    arr.attrs["sensor_model"] = rig.sensor.name if rig.sensor_models is None else np.array(rig.sensor_models, dtype="S")
    arr.attrs["range_uT"] = _spec_attr(rig.sensor_range_uT, rig.sensor.range_uT)
    arr.attrs["lsb_uT"] = _spec_attr(rig.sensor_lsb_uT, rig.sensor.lsb_uT)
    arr.attrs["noise_uT"] = float(rig.sensor.noise_uT)
    if rig.sensor_noise_uT is not None and "noise_uT" not in arr:
        arr.create_dataset("noise_uT", data=rig.sensor_noise_uT)
    if rig.sensor_orientations is not None and "orientations" not in arr:
        arr.create_dataset("orientations", data=rig.sensor_orientations)
    if rig.grid_shape is not None and rig.grid_in_order:
        arr.attrs["grid_shape"] = np.asarray(rig.grid_shape, dtype=np.int64)
    if rig.n_magnets > 1:
        for k, mk in enumerate(rig.magnets):
            _write_magnet(f.require_group(f"magnets/{k}"), mk)
    else:
        _write_magnet(f.require_group("magnet"), rig.magnet)
    ws = f.require_group("workspace")
    assert rig.workspace is not None
    ws.attrs["min_mm"] = np.asarray(rig.workspace.min_mm, dtype=np.float64)
    ws.attrs["max_mm"] = np.asarray(rig.workspace.max_mm, dtype=np.float64)


def _write_magnet(mag: h5py.Group, m: Magnet) -> None:
    """A magnet's attributes (``/magnet`` or ``/magnets/<k>``)."""
    mag.attrs["shape"] = m.shape
    mag.attrs["inner_radius_mm"] = float(m.inner_radius_mm if m.shape == "ring" else 0.0)
    mag.attrs["outer_radius_mm"] = float(m.outer_radius_mm)
    mag.attrs["length_mm"] = float(m.length_mm)
    mag.attrs["remanence_T"] = float(m.remanence_T)
    if m.moment_Am2 is not None:
        mag.attrs["moment_Am2"] = float(m.moment_Am2)


def _write_calibration(f: h5py.File, cal: Calibration) -> None:
    g = f.require_group("calibration")
    g.attrs["offset_uT"] = cal.offset_uT
    g.attrs["matrix"] = cal.matrix


def _attr(node: Any, key: str, where: str, kind: type = float) -> Any:
    if key not in node.attrs:
        raise FormatError(f"{where}: missing attribute {node.name} attrs {key!r}")
    try:
        v = node.attrs[key]
        if isinstance(v, bytes):
            v = v.decode()
        if kind is float:
            if isinstance(v, str) or np.asarray(v).dtype.kind not in "iuf" or np.ndim(v) != 0:
                raise ValueError(f"expected one number, got {v!r}")
            out = float(v)
            if not math.isfinite(out):
                raise ValueError("not finite")
            return out
        if kind is str:
            if not isinstance(v, str):
                raise ValueError(f"not a string ({type(v).__name__})")
            return v
        return kind(v)
    except (TypeError, ValueError, OSError) as e:
        raise FormatError(f"{where}: attribute {node.name} attrs {key!r} is malformed ({e})") from None


def _text(v: Any) -> Any:
    """An attribute as text when it is bytes (undecodable bytes replaced, never an error)."""
    return v.decode("utf-8", errors="replace") if isinstance(v, bytes) else v


def _spec_read(arr: Any, key: str, n: int, where: str, pick: Any) -> tuple[float, Optional[np.ndarray]]:
    """An ``/array`` spec attribute (float, [3] or [N][3]) -> (scalar summary, per-axis (N, 3) or None)."""
    if key not in arr.attrs:
        raise FormatError(f"{where}: missing attribute /array attrs {key!r}")
    v = np.asarray(arr.attrs[key])
    if v.dtype.kind not in "iuf" or v.shape not in ((), (1,), (3,), (n, 3)):
        raise FormatError(f"{where}: /array attrs {key!r} must be a float, [3] or [{n}][3], got {arr.attrs[key]!r}")
    v = v.astype(np.float64)
    if not (np.all(np.isfinite(v)) and np.all(v > 0)):
        raise FormatError(f"{where}: /array attrs {key!r} must be finite and > 0, got {v.tolist()}")
    if v.shape in ((), (1,)):
        return float(v.reshape(-1)[0]), None
    return float(pick(v)), np.broadcast_to(v, (n, 3)).copy()


def _names_read(arr: Any, n: int, where: str) -> tuple[str, Optional[list[str]]]:
    if "sensor_model" not in arr.attrs:
        raise FormatError(f"{where}: missing attribute /array attrs 'sensor_model'")
    v = arr.attrs["sensor_model"]
    if isinstance(v, (str, bytes)):
        return v.decode(errors="replace") if isinstance(v, bytes) else v, None
    names = [x.decode(errors="replace") if isinstance(x, bytes) else str(x) for x in np.asarray(v).reshape(-1)]
    if len(names) != n:
        raise FormatError(f"{where}: /array attrs 'sensor_model' has {len(names)} names for {n} sensors")
    return names[0], names


def _array_dataset(arr: Any, key: str, shape: tuple[int, ...], where: str) -> Optional[np.ndarray]:
    if key not in arr:
        return None
    d = arr[key]
    if not isinstance(d, h5py.Dataset) or d.shape != shape or d.dtype.kind not in "iuf":
        raise FormatError(f"{where}: /array/{key} must be a numeric dataset of shape {shape}")
    out = np.asarray(_read_small(d, where), dtype=np.float64)
    if not np.all(np.isfinite(out)):
        raise FormatError(f"{where}: /array/{key} holds non-finite values")
    return out


def _read_small(d: h5py.Dataset, where: str) -> np.ndarray:
    """A small dataset read whole (an unreadable one named)."""
    try:
        return np.asarray(d[...])
    except (OSError, TypeError, ValueError) as e:
        raise FormatError(f"{where}: {d.name} cannot be read ({e})") from None


def _read_sensor(arr: Any, n: int, where: str) -> tuple[SensorModel, dict[str, Any]]:
    name, names = _names_read(arr, n, where)
    rng, rng_ax = _spec_read(arr, "range_uT", n, where, np.min)
    lsb, lsb_ax = _spec_read(arr, "lsb_uT", n, where, np.max)
    noise = _attr(arr, "noise_uT", where) if "noise_uT" in arr.attrs else 0.3
    noise_ax = _array_dataset(arr, "noise_uT", (n, 3), where)
    if noise_ax is not None:
        noise = float(np.max(noise_ax))
    sensor = SensorModel(name=name, range_uT=rng, lsb_uT=lsb, noise_uT=noise)
    extra = {
        "sensor_range_uT": rng_ax,
        "sensor_lsb_uT": lsb_ax,
        "sensor_noise_uT": noise_ax,
        "sensor_models": names,
        "sensor_orientations": _array_dataset(arr, "orientations", (n, 4), where),
    }
    return sensor, extra


def _read_magnets(f: h5py.File, where: str) -> list[Magnet]:
    """``/magnets/<k>`` (k = 0..K-1) when present, else the one ``/magnet``."""
    if "magnets" not in f:
        return [_read_magnet(f, where)]
    g = f["magnets"]
    if not isinstance(g, h5py.Group) or len(g) == 0:
        raise FormatError(f"{where}: /magnets must be a group of groups 0..K-1")
    names = sorted(g.keys(), key=lambda v: (len(v), v))
    if names != [str(k) for k in range(len(names))]:
        raise FormatError(f"{where}: /magnets holds {names}, expected groups named 0..{len(names) - 1}")
    return [_read_magnet(f, where, f"magnets/{k}") for k in names]


def _read_magnet(f: h5py.File, where: str, path: str = "magnet") -> Magnet:
    if path not in f:
        raise FormatError(f"{where}: missing group /{path}")
    mg = f[path]
    shape = _attr(mg, "shape", where, str)
    if shape not in ("dipole", "sphere", "cylinder", "ring"):
        raise FormatError(f"{where}: /{path} attrs 'shape' is {shape!r}, expected dipole, sphere, cylinder or ring")
    return Magnet(
        shape=shape,
        inner_radius_mm=_attr(mg, "inner_radius_mm", where),
        outer_radius_mm=_attr(mg, "outer_radius_mm", where),
        length_mm=_attr(mg, "length_mm", where),
        remanence_T=_attr(mg, "remanence_T", where),
        moment_Am2=_attr(mg, "moment_Am2", where) if "moment_Am2" in mg.attrs else None,
    )


def _read_workspace(f: h5py.File, where: str) -> Optional[Workspace]:
    if "workspace" not in f:
        return None
    w = f["workspace"].attrs
    base = Workspace()
    try:
        lo_v, hi_v = (np.asarray(w.get(k, d)) for k, d in (("min_mm", base.min_mm), ("max_mm", base.max_mm)))
        if lo_v.dtype.kind not in "iuf" or hi_v.dtype.kind not in "iuf":
            raise ValueError("not numbers")
        lo = lo_v.astype(np.float64).reshape(3)
        hi = hi_v.astype(np.float64).reshape(3)
    except (TypeError, ValueError, OSError):
        raise FormatError(f"{where}: /workspace attrs min_mm and max_mm must be 3 numbers each") from None
    return Workspace(min_mm=tuple(lo.tolist()), max_mm=tuple(hi.tolist()))  # type: ignore[arg-type]


def _read_rig(f: h5py.File, where: str) -> Rig:
    if "array" not in f or not isinstance(f["array"], h5py.Group) or "positions" not in f["array"]:
        raise FormatError(f"{where}: missing dataset /array/positions")
    pos = _dataset(f, "array/positions", where, "iuf")
    assert pos is not None
    if pos.ndim != 2 or pos.shape[1] != 3 or not 1 <= pos.shape[0] <= 65535:
        raise FormatError(f"{where}: /array/positions has shape {pos.shape}, expected (N, 3)")
    positions = np.asarray(_read_small(pos, where), dtype=np.float64)
    if not np.all(np.isfinite(positions)):
        i = int(np.flatnonzero(~np.all(np.isfinite(positions), axis=1))[0])
        raise FormatError(f"{where}: /array/positions holds a non-finite position (sensor {i})")
    arr = f["array"]
    n = positions.shape[0]
    sensor, extra = _read_sensor(arr, n, where)
    grid = arr.attrs.get("grid_shape")
    if grid is not None:
        g = np.asarray(grid)
        if g.shape != (2,) or g.dtype.kind not in "iu":
            raise FormatError(f"{where}: /array attrs 'grid_shape' must be two integers [rows, cols], got {grid!r}")
        grid = (int(g[0]), int(g[1]))
    magnets = _read_magnets(f, where)
    try:
        return Rig(
            sensor_positions=positions,
            sensor=sensor,
            magnet=magnets[0],
            magnets=magnets,
            workspace=_read_workspace(f, where),  # type: ignore[arg-type]  # None: the default from the array
            grid_shape=grid,
            name=str(_text(f.attrs.get("rig_name", "from-file"))),
            **extra,
        )
    except FormatError:
        raise
    except ValueError as e:
        raise FormatError(f"{where}: invalid rig ({e})") from None


def _read_calibration(f: h5py.File, n: int, where: str) -> Optional[Calibration]:
    if "calibration" not in f:
        return None
    a = f["calibration"].attrs
    for key in ("offset_uT", "matrix"):
        if key not in a:
            raise FormatError(f"{where}: missing attribute /calibration attrs {key!r}")
    try:
        cal = Calibration(offset_uT=np.asarray(a["offset_uT"]), matrix=np.asarray(a["matrix"]))
    except MagrsError as e:
        raise FormatError(f"{where}: /{e}") from None
    if cal.n_sensors != n:
        raise FormatError(f"{where}: /calibration is for {cal.n_sensors} sensors, the array has {n}")
    return cal


def _check_header(f: h5py.File, fmt: str, where: str, versions: tuple[int, ...] = (VERSION,)) -> int:
    got = _text(f.attrs.get("format"))
    if got is None:
        raise FormatError(f"{where}: missing root attribute 'format' (expected {fmt!r})")
    if got != fmt:
        raise FormatError(f"{where}: root attribute 'format' is {got!r}, expected {fmt!r}")
    ver = f.attrs.get("version")
    if ver is None:
        raise FormatError(f"{where}: missing root attribute 'version'")
    try:
        kind = np.asarray(ver).dtype.kind
        if kind not in "iuf" or np.ndim(ver) != 0:
            raise ValueError("not a number")
        v = int(ver)
        if kind == "f" and float(ver) != v:
            raise ValueError("not an integer")
    except (TypeError, ValueError, OverflowError):
        raise FormatError(f"{where}: root attribute 'version' is {ver!r}, expected an integer") from None
    if v not in versions:
        known = " or ".join(str(x) for x in versions)
        raise FormatError(f"{where}: unsupported version {v} (this magrs reads version {known})")
    return v


def _open(path: PathLike, mode: str, where: str) -> h5py.File:
    try:
        return h5py.File(path, mode)
    except FileNotFoundError:
        raise FormatError(f"{where}: no such file") from None
    except OSError as e:
        if mode == "r" and "already open for write" in str(e):  # a SWMR writer was killed: the flags stay set
            with contextlib.suppress(OSError):
                return h5py.File(path, "r", swmr=True)
        raise FormatError(f"{where}: not a readable HDF5 file ({e})") from None


_T = TypeVar("_T")


def _read_file(path: PathLike, read: Callable[[h5py.File, str], _T]) -> _T:
    """Open ``path`` and ``read`` it; an unexpected h5py/numpy failure becomes a FormatError naming the file."""
    where = str(path)
    with _open(path, "r", where) as f:
        try:
            return read(f, where)
        except MagrsError:
            raise
        except (OSError, KeyError, TypeError, ValueError, AttributeError, IndexError, RuntimeError) as e:
            raise FormatError(f"{where}: cannot be read ({type(e).__name__}: {e})") from None


# ----------------------------------------------------------------- recordings
SALVAGE_FRAMES = 4096
"""At most this many trailing frames of a recording may be unwritten or
unreadable (a writer killed mid-write): the reader drops them with a
:class:`RecoveryWarning`; more, or damage elsewhere, is a :class:`FormatError`."""


class RecoveryWarning(UserWarning):
    """A recording was read without its last frames (a writer killed mid-write left them unwritten or damaged)."""


_FRAME_ITEMS: dict[str, tuple[tuple[int, ...], str]] = {
    "t": ((), "iuf"),
    "B": ((-1, 3), "iuf"),
    "pose": ((6,), "iuf"),
    "config": ((), "iuf"),
    "orientation": ((4,), "iuf"),
}
"""The per-frame datasets of ``/frames``: shape after the frame axis (-1: the sensor count), dtype kinds."""


def _dataset(f: h5py.File, name: str, where: str, kinds: str) -> Optional[h5py.Dataset]:
    """The dataset ``/name`` (None when absent), refused with its name when it is a group or holds no numbers."""
    try:
        if name not in f:
            return None
        d = f[name]
    except (KeyError, OSError, TypeError, ValueError) as e:
        raise FormatError(f"{where}: /{name} cannot be opened ({e})") from None
    if not isinstance(d, h5py.Dataset):
        raise FormatError(f"{where}: /{name} is a {type(d).__name__.lower()}, expected a dataset")
    if d.dtype.kind not in kinds:
        raise FormatError(f"{where}: /{name} has dtype {d.dtype}, expected real numbers")
    return d


def _frame_datasets(f: h5py.File, n: int, where: str) -> dict[str, h5py.Dataset]:
    """The ``/frames`` datasets present, their types and shapes (T, ...) checked before anything is read."""
    ds: dict[str, h5py.Dataset] = {}
    for key, (_tail, kinds) in _FRAME_ITEMS.items():
        d = _dataset(f, f"frames/{key}", where, kinds)
        if d is None and key in ("t", "B"):
            raise FormatError(f"{where}: missing dataset /frames/{key}")
        if d is not None:
            ds[key] = d
    b = ds["B"]
    if b.ndim != 3 or b.shape[1:] != (n, 3):
        raise FormatError(f"{where}: /frames/B has shape {b.shape}, expected (T, {n}, 3) for {n} sensors")
    nt = b.shape[0]
    for key, d in ds.items():
        want = (nt, *(n if v < 0 else v for v in _FRAME_ITEMS[key][0]))
        if key in ("pose", "orientation") and d.ndim == 3 and d.shape[0] == nt and d.shape[2] == want[-1]:
            continue  # K magnets (T, K, 6) and (T, K, 4): K checked against /magnets with the rig
        if d.shape != want:
            raise FormatError(f"{where}: /frames/{key} has shape {d.shape}, expected {want} like /frames/B")
    return ds


def _written_rows(d: h5py.Dataset) -> int:
    """Leading rows of ``d`` backed by storage: rows past the last chunk written (or an
    unallocated contiguous dataset) hold only the fill value and were never written."""
    if d.shape[0] == 0 or d.is_virtual:
        return int(d.shape[0])
    layout = d.id.get_create_plist().get_layout()
    if layout == h5py.h5d.CONTIGUOUS:
        return int(d.shape[0]) if d.id.get_storage_size() >= d.id.get_type().get_size() * d.size else 0
    if layout != h5py.h5d.CHUNKED:
        return int(d.shape[0])
    rows = int(d.chunks[0])
    slabs: set[int] = set()
    try:
        d.id.chunk_iter(lambda info: slabs.add(int(info.chunk_offset[0]) // rows))
    except AttributeError:  # pragma: no cover - HDF5 < 1.12.3
        for i in range(d.id.get_num_chunks()):
            slabs.add(int(d.id.get_chunk_info(i).chunk_offset[0]) // rows)
    k = 0
    while k in slabs:
        k += 1
    return min(int(d.shape[0]), k * rows)


def _read_rows(d: h5py.Dataset, rows: int, dtype: Any) -> tuple[np.ndarray, int]:
    """The first ``rows`` rows of ``d`` as ``dtype``, read in slabs of whole chunks; returns
    the array and how many leading rows could be read (fewer when a chunk is damaged)."""
    out = np.empty((rows, *d.shape[1:]), dtype=dtype)
    chunk = int(d.chunks[0]) if d.chunks else max(rows, 1)
    row_bytes = max(1, out[:1].nbytes)
    step = max(chunk, (1 << 24) // row_bytes // chunk * chunk)  # about 16 MiB a read
    for i in range(0, rows, step):
        j = min(rows, i + step)
        try:
            out[i:j] = d[i:j]
        except (OSError, ValueError, TypeError):
            for k in range(i, j, chunk):  # find the first chunk that cannot be read
                try:
                    out[k : min(j, k + chunk)] = d[k : min(j, k + chunk)]
                except (OSError, ValueError, TypeError):
                    return out, k
    return out, rows


def _read_frames(f: h5py.File, n: int, where: str) -> tuple[dict[str, np.ndarray], int]:
    """The per-frame arrays (float64; config int64) and how many trailing frames were dropped.

    Frames past what every dataset holds (never written, a damaged last chunk,
    a fill-value NaN time at the end) are dropped with a :class:`RecoveryWarning`
    when at most :data:`SALVAGE_FRAMES`; otherwise the file is refused.
    """
    ds = _frame_datasets(f, n, where)
    nt = int(ds["B"].shape[0])
    stored = min(_written_rows(d) for d in ds.values())
    if nt - stored > SALVAGE_FRAMES:
        raise FormatError(f"{where}: /frames declares {nt} frames but the file holds data for {stored} only")
    _validate.check_memory(f"{where}: /frames ({stored} frames)", 8 * stored * (3 * n + 12))
    arrays: dict[str, np.ndarray] = {}
    good, bad_item = stored, ""
    for key, d in ds.items():
        a, ok = _read_rows(d, stored, np.int64 if key == "config" and d.dtype.kind in "iu" else np.float64)
        arrays[key] = a
        if ok < good:
            good, bad_item = ok, key
    known = np.flatnonzero(~np.isnan(arrays["t"][:good]))
    good = int(known[-1]) + 1 if known.size else 0  # trailing NaN times: rows grown but never written
    if nt - good > SALVAGE_FRAMES:
        raise FormatError(f"{where}: /frames/{bad_item or 't'} cannot be read from frame {good} on (a damaged chunk)")
    if good < nt:
        warnings.warn(
            f"{where}: recovered {good} of {nt} frames; the last {nt - good} were not written or are unreadable "
            "(the writer was interrupted)",
            RecoveryWarning,
            stacklevel=3,
        )
    if "config" in arrays and arrays["config"].dtype != np.int64:
        arrays["config"] = _integral(arrays["config"][:good], "/frames/config", where)
    return {k: a[:good] for k, a in arrays.items()}, nt - good


def _integral(a: np.ndarray, name: str, where: str) -> np.ndarray:
    if not (np.all(np.isfinite(a)) and np.all(a == np.round(a)) and np.all(np.abs(a) < 2**62)):
        raise FormatError(f"{where}: {name} must hold integers")
    return a.astype(np.int64)


def _read_background(f: h5py.File, n: int, where: str) -> Optional[np.ndarray]:
    d = _dataset(f, "background/B", where, "iuf")
    if d is None:
        return None
    if d.ndim != 3 or d.shape[1:] != (n, 3):
        raise FormatError(f"{where}: /background/B has shape {d.shape}, expected (K, {n}, 3)")
    _validate.check_memory(f"{where}: /background/B", 8 * d.size)
    bg, ok = _read_rows(d, int(d.shape[0]), np.float64)
    if ok < d.shape[0]:
        raise FormatError(f"{where}: /background/B cannot be read from row {ok} on (a damaged chunk)")
    return bg


def read_recording(path: PathLike) -> Recording:
    """Read and validate a recording (docs/formats.md section 1).

    Every problem is a :class:`FormatError` naming the item. Sizes are checked
    against the file's storage and this machine's memory before anything is
    read. A file whose writer was killed mid-write reads back: its last frames,
    when unwritten or in a damaged chunk (at most :data:`SALVAGE_FRAMES`), are
    dropped with a :class:`RecoveryWarning`, and
    :attr:`Recording.unreadable_frames` says how many.
    """
    return _read_file(path, _read_recording)


def _read_recording(f: h5py.File, where: str) -> Recording:
    _check_header(f, RECORDING_FORMAT, where, VERSIONS_READ)
    source = _text(f.attrs.get("source"))
    if source not in ("simulated", "measured"):
        raise FormatError(f"{where}: root attribute 'source' is {source!r}, expected 'simulated' or 'measured'")
    rig = _read_rig(f, where)
    fr, lost = _read_frames(f, rig.n_sensors, where)
    t, b, pose = fr["t"], fr["B"], fr.get("pose")
    bg = _read_background(f, rig.n_sensors, where)
    desc = _text(f.attrs.get("description", ""))
    _check_frames(rig.n_sensors, t, b, pose, fr.get("config"), bg, where)
    orientation = None
    if "orientation" in fr:
        orientation = _check_orientation(fr["orientation"], pose, where)
    cal = _read_calibration(f, rig.n_sensors, where)
    if cal is not None:
        b = cal.apply(b)
        bg = None if bg is None else cal.apply(bg)
    return Recording(
        rig=rig,
        t=t,
        B=b,
        pose=pose,
        config=fr.get("config"),
        background=bg,
        source=source,
        description=str(desc),
        calibration=cal,
        orientation=orientation,
        unreadable_frames=lost,
    )


def write_recording(path: PathLike, rec: Recording) -> None:
    """Write a whole recording (docs/formats.md section 1), compressed and
    atomically: a temporary file renamed into place, so an interrupted write
    never leaves a half file where ``path`` (or an older file there) was."""
    with RecordingWriter(
        path,
        rec.rig,
        compress=True,
        atomic=True,
        source=rec.source,
        description=rec.description,
        with_pose=rec.pose is not None,
        with_config=rec.config is not None,
        with_orientation=rec.orientation is not None,
        calibration=rec.calibration,
    ) as w:
        w.append(rec.t, rec.raw_B, pose=rec.pose, config=rec.config, orientation=rec.orientation)
        if rec.background is not None:
            bg = rec.background if rec.calibration is None else rec.calibration.invert(rec.background)
            w.write_background(bg)


class RecordingWriter:
    """Append frames to a recording file as they arrive.

    Datasets are chunked and resizable along T, flushed after every
    :meth:`append` (or every ``flush_every`` frames). By default they are
    uncompressed with NaN fill values, so a writer killed at any moment (even
    SIGKILL, mid-write) leaves a file that any HDF5 tool opens, holding every
    frame flushed: a torn write can only leave the frames being written
    unwritten (NaN times at the end, dropped by :func:`read_recording`).
    ``compress=True`` (gzip) suits whole files written at once; a compressed
    chunk torn by a kill is unreadable (:func:`read_recording` then drops the
    frames of that last chunk, with a warning). ``atomic=True`` writes a
    temporary file beside ``path`` and renames it into place on :meth:`close`
    (an interrupted or failed writer leaves ``path`` as it was).

    Readings are appended as the sensors gave them (raw, in each sensor's
    own axes); a ``calibration`` is stored as ``/calibration`` and applied by
    readers. A rig with sensor orientations or a calibration makes the file
    version 2 (docs/formats.md section 1a).

    Examples
    --------
    >>> with RecordingWriter("rec.h5", Rig.default(), source="measured") as w:  # doctest: +SKIP
    ...     w.append(t, B)  # t: (k,), B: (k, N, 3)
    """

    def __init__(
        self,
        path: PathLike,
        rig: Rig,
        *,
        source: str = "measured",
        description: str = "",
        with_pose: bool = False,
        with_config: bool = False,
        chunk_frames: int = 256,
        flush_every: int = 1,
        with_orientation: bool = False,
        calibration: Optional[Calibration] = None,
        compress: bool = False,
        atomic: bool = False,
    ) -> None:
        if source not in ("simulated", "measured"):
            raise FormatError(f"source: must be 'simulated' or 'measured', got {source!r}")
        if calibration is not None and calibration.n_sensors != rig.n_sensors:
            raise FormatError(f"calibration: for {calibration.n_sensors} sensors, the rig has {rig.n_sensors}")
        if with_orientation and not with_pose:
            raise FormatError("with_orientation: reference orientations need reference poses (with_pose=True)")
        for key, text in (("description", description), ("rig name", rig.name)):
            if not isinstance(text, str) or "\x00" in text or not _encodes(text):
                raise FormatError(f"{key}: must be UTF-8 text without NUL characters, got {text!r}")
        self.rig = rig
        self.n = rig.n_sensors
        self.count = 0
        self._since_flush = 0
        self._flush_every = max(1, int(flush_every))
        self.path = Path(path)
        self._tmp: Optional[Path] = _temporary_beside(self.path) if atomic else None
        try:
            self._f: Optional[h5py.File] = h5py.File(self._tmp or self.path, "w")
        except OSError as e:
            self._discard()
            raise MagrsError(f"{path}: cannot create the recording ({e})") from None
        f = self._f
        f.attrs["format"] = RECORDING_FORMAT
        needs_2 = rig.sensor_orientations is not None or calibration is not None or rig.n_magnets > 1
        self._pose_tail: tuple[int, ...] = (6,) if rig.n_magnets == 1 else (rig.n_magnets, 6)
        f.attrs["version"] = VERSION_RIG if needs_2 else VERSION
        f.attrs["source"] = source
        f.attrs["description"] = description
        f.attrs["rig_name"] = rig.name
        _write_rig(f, rig)
        if calibration is not None:
            _write_calibration(f, calibration)
        self._create_frames(f.create_group("frames"), max(1, int(chunk_frames)), compress,
                            with_pose, with_config, with_orientation)  # fmt: skip
        f.flush()

    def _create_frames(
        self, fr: h5py.Group, c: int, compress: bool, with_pose: bool, with_config: bool, with_orientation: bool
    ) -> None:
        kw: dict[str, Any] = {"compression": "gzip", "compression_opts": 4, "shuffle": True} if compress else {}

        def grow(name: str, tail: tuple[int, ...], dtype: str, fill: Any) -> h5py.Dataset:
            return fr.create_dataset(name, shape=(0, *tail), maxshape=(None, *tail), chunks=(c, *tail), dtype=dtype,
                                     fillvalue=fill, **kw)  # fmt: skip

        self._t = grow("t", (), "f8", np.nan)
        self._b = grow("B", (self.n, 3), "f8", np.nan)
        self._pose = grow("pose", self._pose_tail, "f8", np.nan) if with_pose else None
        self._config = grow("config", (), "i8", -1) if with_config else None
        self._orientation = grow("orientation", (*self._pose_tail[:-1], 4), "f8", np.nan) if with_orientation else None

    def append(self, t: Any, B: Any, *, pose: Any = None, config: Any = None, orientation: Any = None) -> None:
        """Append k frames: ``t`` (k,) s, ``B`` (k, N, 3) uT (or one frame: scalar t, (N, 3) B);
        optional ``pose`` (k, 6), ``config`` (k,), ``orientation`` (k, 4); K magnets: (k, K, 6), (k, K, 4)."""
        if self._f is None:
            raise FormatError(f"{self.path}: writer is closed")
        tt = np.atleast_1d(np.asarray(t, dtype=np.float64))
        bb = np.asarray(B, dtype=np.float64)
        if bb.ndim == 2:
            bb = bb[None]
        k = tt.shape[0]
        if bb.shape != (k, self.n, 3):
            raise FormatError(f"B: expected shape ({k}, {self.n}, 3), got {bb.shape}")
        if not np.all(np.isfinite(tt)):
            raise FormatError("t: frame times must be finite")
        if np.any(np.isinf(bb)):
            raise FormatError("B: infinite readings (use NaN for no reading)")
        n0 = self.count
        if self._pose is not None:
            tail = self._pose_tail
            pp = np.full((k, *tail), np.nan) if pose is None else np.asarray(pose, dtype=np.float64).reshape(k, *tail)
            self._pose.resize(n0 + k, axis=0)
            self._pose[n0:] = pp
        elif pose is not None:
            raise FormatError("pose: this writer was opened without reference poses (with_pose=False)")
        if self._config is not None:
            cc = np.full(k, -1, dtype=np.int64) if config is None else np.asarray(config, dtype=np.int64).reshape(k)
            self._config.resize(n0 + k, axis=0)
            self._config[n0:] = cc
        elif config is not None:
            raise FormatError("config: this writer was opened without configuration ids (with_config=False)")
        if self._orientation is not None:
            o_tail = (*self._pose_tail[:-1], 4)
            oo = np.full((k, *o_tail), np.nan) if orientation is None else np.asarray(orientation, dtype=np.float64)
            oo = _check_orientation(oo.reshape(k, *o_tail), pp, "orientation")
            self._orientation.resize(n0 + k, axis=0)
            self._orientation[n0:] = oo
        elif orientation is not None:
            raise FormatError("orientation: this writer was opened without orientations (with_orientation=False)")
        self._b.resize(n0 + k, axis=0)
        self._b[n0:] = bb
        # t last: a reader sizes the recording by the datasets, which agree once t is written
        self._t.resize(n0 + k, axis=0)
        self._t[n0:] = tt
        self.count = n0 + k
        self._since_flush += k
        if self._since_flush >= self._flush_every:
            self.flush()

    def write_background(self, background: Any) -> None:
        """Write ``/background/B`` (K, N, 3): readings with the magnet removed."""
        if self._f is None:
            raise FormatError(f"{self.path}: writer is closed")
        bg = np.asarray(background, dtype=np.float64)
        if bg.ndim != 3 or bg.shape[1:] != (self.n, 3):
            raise FormatError(f"background: expected shape (K, {self.n}, 3), got {bg.shape}")
        g = self._f.require_group("background")
        if "B" in g:
            del g["B"]
        g.create_dataset("B", data=bg, compression="gzip")
        self.flush()

    def flush(self) -> None:
        if self._f is not None:
            self._f.flush()
            self._since_flush = 0

    def close(self) -> None:
        """Flush and close the file (an ``atomic`` writer renames it into place now)."""
        if self._f is not None:
            self._f.flush()
            self._f.close()
            self._f = None
            if self._tmp is not None:
                try:
                    os.replace(self._tmp, self.path)
                except OSError as e:
                    self._discard()
                    raise MagrsError(f"{self.path}: cannot write the recording ({e})") from None
                self._tmp = None

    def abort(self) -> None:
        """Close without keeping the file of an ``atomic`` writer (``path`` stays as it was)."""
        if self._f is not None:
            with contextlib.suppress(Exception):
                self._f.close()
            self._f = None
        self._discard()

    def _discard(self) -> None:
        if self._tmp is not None:
            self._tmp.unlink(missing_ok=True)
            self._tmp = None

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        if exc_type is not None and self._tmp is not None:
            self.abort()
        else:
            self.close()


def _encodes(text: str) -> bool:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def _temporary_beside(path: Path) -> Path:
    """A new empty file in the folder of ``path`` (for a write renamed into place), or a MagrsError."""
    folder = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise MagrsError(f"{path}: is a folder")
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as e:
        raise MagrsError(f"{path}: cannot write there ({e.strerror or e})") from None
    os.close(fd)
    return Path(tmp)


@contextlib.contextmanager
def atomic_output(path: PathLike) -> Iterator[Path]:
    """Write a file atomically: yields a temporary path beside ``path``; renamed onto
    ``path`` when the block ends normally, deleted when it raises (``path`` unchanged).

    Examples
    --------
    >>> with atomic_output("out.json") as tmp:  # doctest: +SKIP
    ...     tmp.write_text(text)
    """
    out = Path(path)
    tmp = _temporary_beside(out)
    try:
        yield tmp
        os.replace(tmp, out)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise MagrsError(f"{path}: cannot write it ({e.strerror or e})") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


# --------------------------------------------------------------------- poses
@dataclass
class PoseEstimates:
    """Pose estimates in memory (docs/formats.md section 4).

    ``converged`` (T,) only says the solver stopped on its convergence test;
    ``fit_ok`` says whether the fit explains the readings.

    The optional items are None when the file has none: ``strength`` (T,)
    relative to nominal and ``background_uT`` (T, 3) when fitted, ``present``
    (T,) bool (a magnet detected; pose rows NaN where False) and ``fit_ok``
    (T,) bool (the residual passes the chi-square test against the noise floor).
    """

    pose: np.ndarray
    residual_uT: np.ndarray
    converged: np.ndarray
    covariance: Optional[np.ndarray] = None
    model: str = ""
    strength: Optional[np.ndarray] = None
    background_uT: Optional[np.ndarray] = None
    present: Optional[np.ndarray] = None
    fit_ok: Optional[np.ndarray] = None
    covariance_joint: Optional[np.ndarray] = None

    @property
    def n_magnets(self) -> int:
        """K: 1 for (T, 6) poses, else ``pose.shape[1]`` (docs/formats.md section 4)."""
        return 1 if self.pose.ndim == 2 else int(self.pose.shape[1])


_POSE_ITEMS = {"strength": (float, ()), "background_uT": (float, (3,)), "present": (bool, ()), "fit_ok": (bool, ())}
"""The optional per-frame items of a poses file: (type, shape after the frame axis)."""


def _pose_item(name: str, value: Any, t: int, where: str = "", k: int = 1) -> np.ndarray:
    """An optional poses-file item, its type and shape (T, ...) checked (``present``'s NaN rows: the caller)."""
    kind, tail = _POSE_ITEMS[name]
    tail = (k,) if name == "strength" and k > 1 else tail
    head = f"{where}: /estimates/{name}" if where else name
    arr = np.asarray(value)
    if arr.shape != (t, *tail):
        raise FormatError(f"{head}: has shape {arr.shape}, expected {(t, *tail)}")
    if kind is bool:
        if arr.dtype != np.bool_ and not (arr.dtype.kind in "iu" and np.isin(arr, (0, 1)).all()):
            raise FormatError(f"{head}: expected booleans, got dtype {arr.dtype}")
        return arr.astype(bool)
    if arr.dtype.kind not in "iuf":
        raise FormatError(f"{head}: expected numbers, got dtype {arr.dtype}")
    return arr.astype(np.float64)


def _check_present(present: np.ndarray, pose: np.ndarray, head: str) -> None:
    bad = np.flatnonzero(~present & np.any(np.isfinite(pose.reshape(pose.shape[0], -1)), axis=1))
    if bad.size:
        raise FormatError(f"{head}: frame {int(bad[0])} is absent (False) but has a pose (its row must be NaN)")


def write_poses(
    path: PathLike,
    pose: Any,
    residual_uT: Any,
    converged: Any,
    *,
    covariance: Any = None,
    model: str = "dipole",
    frame: Optional[str] = None,
    strength: Any = None,
    background_uT: Any = None,
    present: Any = None,
    fit_ok: Any = None,
    covariance_joint: Any = None,
) -> None:
    """Write pose estimates (docs/formats.md section 4); NaN rows where no solution.

    K magnets: ``pose`` (T, K, 6), ``covariance`` (T, K, 6, 6), ``strength``
    (T, K) and ``covariance_joint`` (T, 6K, 6K), the joint bound.

    ``strength`` (T,): the fitted dipole strength relative to nominal,
    ``background_uT`` (T, 3): the fitted uniform background (write them only
    when fitted); ``present`` (T,) bool: a magnet detected (pose rows must be
    NaN where False); ``fit_ok`` (T,) bool: the chi-square test passed.
    """
    p = np.asarray(pose, dtype=np.float64)
    t = p.shape[0] if p.ndim in (2, 3) else -1
    if not ((p.ndim == 2 and p.shape[1] == 6) or (p.ndim == 3 and p.shape[1] > 1 and p.shape[2] == 6)):
        raise FormatError(f"pose: expected shape (T, 6) or (T, K, 6) with K > 1, got {p.shape}")
    nk = 1 if p.ndim == 2 else p.shape[1]
    r = np.asarray(residual_uT, dtype=np.float64)
    c = np.asarray(converged, dtype=bool)
    if r.shape != (t,) or c.shape != (t,):
        raise FormatError(f"residual_uT and converged: expected shape ({t},), got {r.shape} and {c.shape}")
    given = {"strength": strength, "background_uT": background_uT, "present": present, "fit_ok": fit_ok}
    items = {k: _pose_item(k, v, t, k=nk) for k, v in given.items() if v is not None}
    if "present" in items:
        _check_present(items["present"], p, "present")
    if frame is not None and frame not in ("reference", "array"):
        raise FormatError(f"frame: expected 'reference' or 'array', got {frame!r}")
    with atomic_output(path) as tmp, h5py.File(tmp, "w") as f:
        f.attrs["format"] = POSES_FORMAT
        f.attrs["version"] = VERSION
        f.attrs["model"] = model
        if frame is not None:
            f.attrs["frame"] = frame
        g = f.create_group("estimates")
        g.create_dataset("pose", data=p)
        g.create_dataset("residual_uT", data=r)
        g.create_dataset("converged", data=c)
        if covariance is not None:
            cov = np.asarray(covariance, dtype=np.float64)
            want: tuple[int, ...] = (t, 6, 6) if nk == 1 else (t, nk, 6, 6)
            if cov.shape != want:
                raise FormatError(f"covariance: expected shape {want}, got {cov.shape}")
            g.create_dataset("covariance", data=cov)
        if covariance_joint is not None:
            cj = np.asarray(covariance_joint, dtype=np.float64)
            if nk == 1 or cj.shape != (t, 6 * nk, 6 * nk):
                want_j = (t, 6 * nk, 6 * nk)
                raise FormatError(f"covariance_joint: expected shape {want_j} with K > 1, got {cj.shape}")
            g.create_dataset("covariance_joint", data=cj)
        for k, v in items.items():
            g.create_dataset(k, data=v)


class PosesWriter:
    """Append pose estimates to a poses file as they come (``magrs track --out``; docs/formats.md section 4).

    The datasets are chunked and resizable along T (NaN fill), flushed by
    :meth:`flush` (the caller's pace) and on :meth:`close`: a tracker stopped
    by Ctrl-C, a lost port or an error still closes a valid file of every
    pose appended. K > 1 magnets: ``pose`` (K, 6) per frame, ``covariance``
    (K, 6, 6) and ``covariance_joint`` (6K, 6K). The root attribute
    ``appended`` marks such a file: :func:`read_poses` then reads the rows
    that every dataset holds (a writer killed mid-write, even by SIGKILL, can
    leave the last rows of some unwritten; they are dropped with a
    :class:`RecoveryWarning`).

    Parameters
    ----------
    path : path
    n_magnets : int
        K (1: the one-magnet shapes).
    model, frame : str
        The file's ``model`` and ``frame`` attributes.
    covariance, fit_ok : bool
        Write ``/estimates/covariance`` (and, K > 1, ``covariance_joint``) / ``/estimates/fit_ok``.
    """

    def __init__(self, path: PathLike, n_magnets: int = 1, *, model: str = "dipole", frame: str = "array",
                 covariance: bool = False, fit_ok: bool = False, chunk_frames: int = 256) -> None:  # fmt: skip
        if frame not in ("reference", "array"):
            raise FormatError(f"frame: expected 'reference' or 'array', got {frame!r}")
        self.path = Path(path)
        self.k = int(n_magnets)
        self.count = 0
        tail: tuple[int, ...] = (6,) if self.k == 1 else (self.k, 6)
        try:
            self._f: Optional[h5py.File] = h5py.File(self.path, "w")
        except OSError as e:
            raise MagrsError(f"{path}: cannot create the poses file ({e})") from None
        self._f.attrs.update({"format": POSES_FORMAT, "version": VERSION, "model": model, "frame": frame,
                              "appended": True})  # fmt: skip
        g = self._f.create_group("estimates")
        c = max(1, int(chunk_frames))

        def grow(name: str, shape: tuple[int, ...], dtype: str, fill: Any) -> h5py.Dataset:
            return g.create_dataset(name, shape=(0, *shape), maxshape=(None, *shape), chunks=(c, *shape),
                                    dtype=dtype, fillvalue=fill)  # fmt: skip

        self._items = {"pose": grow("pose", tail, "f8", np.nan)}
        if covariance:
            self._items["covariance"] = grow("covariance", (*tail[:-1], 6, 6), "f8", np.nan)
            if self.k > 1:
                self._items["covariance_joint"] = grow("covariance_joint", (6 * self.k, 6 * self.k), "f8", np.nan)
        if fit_ok:
            self._items["fit_ok"] = grow("fit_ok", (), "?", False)
        self._items["converged"] = grow("converged", (), "?", False)
        self._items["residual_uT"] = grow("residual_uT", (), "f8", np.nan)
        self._f.flush()

    def append(self, pose: Any, residual_uT: Any, converged: Any, **items: Any) -> None:
        """Append k frames: ``pose`` (k, 6) or (k, K, 6), ``residual_uT`` and ``converged`` (k,), and each
        item the writer was opened with (``covariance``, ``covariance_joint``, ``fit_ok``), else a FormatError."""
        if self._f is None:
            raise FormatError(f"{self.path}: writer is closed")
        vals = {"pose": pose, "residual_uT": residual_uT, "converged": converged, **items}
        if set(vals) != set(self._items):
            raise FormatError(f"{self.path}: expected the items {sorted(self._items)}, got {sorted(vals)}")
        n = np.asarray(residual_uT).reshape(-1).shape[0]
        arrs = {}
        for name, d in self._items.items():
            a = np.asarray(vals[name], dtype=d.dtype)
            if a.size != n * int(np.prod(d.shape[1:], dtype=np.int64)):
                raise FormatError(f"{name}: expected {n} frames of shape {d.shape[1:]}, got shape {a.shape}")
            arrs[name] = a.reshape(n, *d.shape[1:])
        n0 = self.count
        for name, d in self._items.items():  # residual_uT last: a torn write leaves it the shortest
            d.resize(n0 + n, axis=0)
            d[n0:] = arrs[name]
        self.count = n0 + n

    def flush(self) -> None:
        if self._f is not None:
            self._f.flush()

    def close(self) -> None:
        """Flush and close the file."""
        if self._f is not None:
            self._f.flush()
            self._f.close()
            self._f = None

    def __enter__(self) -> PosesWriter:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def read_poses(path: PathLike) -> PoseEstimates:
    """Read and validate pose estimates (docs/formats.md section 4); every problem a FormatError naming the item."""
    return _read_file(path, _read_poses)


def _read_item(f: h5py.File, name: str, where: str, kinds: str = "iuf") -> Optional[np.ndarray]:
    """A whole dataset (None when absent), its type checked and its size against the memory first."""
    d = _dataset(f, name, where, kinds)
    if d is None:
        return None
    _validate.check_memory(f"{where}: /{name}", 8 * d.size)
    arr = _read_small(d, where)
    rows = _appended_rows(f)
    return arr if rows is None or arr.ndim == 0 else arr[:rows]


def _appended_rows(f: h5py.File) -> Optional[int]:
    """A poses file of :class:`PosesWriter` (root attribute ``appended``): the rows that every
    ``/estimates`` dataset holds (a writer killed mid-write can leave the last rows of some
    unwritten); None for a file written whole (its shapes must agree)."""
    g = f.get("estimates")
    if not f.attrs.get("appended", False) or not isinstance(g, h5py.Group):
        return None
    n = [d.shape[0] for d in g.values() if isinstance(d, h5py.Dataset) and d.ndim >= 1]
    return min(n) if n else None


def _read_poses(f: h5py.File, where: str) -> PoseEstimates:
    _check_header(f, POSES_FORMAT, where)
    rows = _appended_rows(f)
    longest = rows if rows is None else max(d.shape[0] for d in f["estimates"].values() if getattr(d, "ndim", 0) >= 1)
    if rows is not None and longest is not None and longest > rows:
        warnings.warn(RecoveryWarning(f"{where}: read without its last {longest - rows} rows (a live writer "
                                      "stopped mid-write left them unwritten)"), stacklevel=3)  # fmt: skip
    for name in ("estimates/pose", "estimates/residual_uT", "estimates/converged"):
        if name not in f:
            raise FormatError(f"{where}: missing dataset /{name}")
    p = np.asarray(_read_item(f, "estimates/pose", where), dtype=np.float64)
    if not ((p.ndim == 2 and p.shape[1] == 6) or (p.ndim == 3 and p.shape[1] > 1 and p.shape[2] == 6)):
        raise FormatError(f"{where}: /estimates/pose has shape {p.shape}, expected (T, 6) or (T, K, 6)")
    t = p.shape[0]
    nk = 1 if p.ndim == 2 else p.shape[1]
    r = np.asarray(_read_item(f, "estimates/residual_uT", where), dtype=np.float64)
    c = np.asarray(_read_item(f, "estimates/converged", where, "biu"), dtype=bool)
    if r.shape != (t,):
        raise FormatError(f"{where}: /estimates/residual_uT has shape {r.shape}, expected ({t},)")
    if c.shape != (t,):
        raise FormatError(f"{where}: /estimates/converged has shape {c.shape}, expected ({t},)")
    cov = None
    if "estimates/covariance" in f:
        cov = np.asarray(_read_item(f, "estimates/covariance", where), dtype=np.float64)
        want: tuple[int, ...] = (t, 6, 6) if nk == 1 else (t, nk, 6, 6)
        if cov.shape != want:
            raise FormatError(f"{where}: /estimates/covariance has shape {cov.shape}, expected {want}")
    cj = None
    if "estimates/covariance_joint" in f:
        cj = np.asarray(_read_item(f, "estimates/covariance_joint", where), dtype=np.float64)
        if nk == 1 or cj.shape != (t, 6 * nk, 6 * nk):
            raise FormatError(
                f"{where}: /estimates/covariance_joint has shape {cj.shape}, expected ({t}, {6 * nk}, {6 * nk})"
            )
    model = _text(f.attrs.get("model", ""))
    items = {k: _pose_item(k, _read_item(f, f"estimates/{k}", where, "biuf"), t, where, nk)
             for k in _POSE_ITEMS if f"estimates/{k}" in f}  # fmt: skip
    if "present" in items:
        _check_present(items["present"], p, f"{where}: /estimates/present")
    return PoseEstimates(
        pose=p,
        residual_uT=r,
        converged=c,
        covariance=cov,
        model=str(model),
        strength=items.get("strength"),
        background_uT=items.get("background_uT"),
        present=items.get("present"),
        fit_ok=items.get("fit_ok"),
        covariance_joint=cj,
    )
