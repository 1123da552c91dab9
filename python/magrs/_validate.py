"""Input checks shared by the public functions: arrays are converted once to
C-contiguous float64, or refused with a :class:`MagrsError` naming the
argument."""

from __future__ import annotations

import math
import os
from typing import Any, Optional

import numpy as np

from .errors import MagrsError


def float_array(name: str, value: Any, *, finite: bool = False) -> np.ndarray:
    """``value`` as a C-contiguous float64 array (converted once)."""
    if type(value) is np.ndarray and value.dtype == np.float64 and value.flags.c_contiguous:
        arr = value  # the common case: no conversion, no copy
    else:
        try:
            arr = np.asarray(value)
        except Exception as e:  # ragged lists and the like
            raise MagrsError(f"{name}: cannot be read as an array ({e})") from None
        if arr.dtype.kind not in "iuf" and arr.dtype != np.bool_:
            raise MagrsError(f"{name}: must hold real numbers, got dtype {arr.dtype}")
        arr = np.ascontiguousarray(arr, dtype=np.float64)
    if arr.size == 0:
        raise MagrsError(f"{name}: must not be empty (shape {arr.shape})")
    if finite and not np.isfinite(arr).all():
        idx = np.argwhere(~np.isfinite(arr))[0]
        raise MagrsError(f"{name}: must be finite (non-finite value at index {tuple(int(i) for i in idx)})")
    return arr


def _one_pose(name: str, vals: list[float]) -> np.ndarray:
    """The single-pose fast path of :func:`poses_array` (live tracking calls it per frame)."""
    if not all(math.isfinite(v) for v in vals):
        i = next(k for k, v in enumerate(vals) if not math.isfinite(v))
        raise MagrsError(f"{name}: must be finite (non-finite value at index {(0, i)})")
    n = math.sqrt(vals[3] * vals[3] + vals[4] * vals[4] + vals[5] * vals[5])
    if n == 0.0:
        raise MagrsError(f"{name}: the axis of pose 0 is zero")
    return np.array([[vals[0], vals[1], vals[2], vals[3] / n, vals[4] / n, vals[5] / n]])


def poses_array(name: str, value: Any) -> np.ndarray:
    """Poses as (T, 6) float64 with unit axes; a single (6,) pose becomes (1, 6)."""
    if type(value) is np.ndarray and value.shape in ((6,), (1, 6)) and value.dtype.kind in "iuf":
        return _one_pose(name, value.ravel().tolist())
    arr = float_array(name, value, finite=True)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 6:
        raise MagrsError(f"{name}: expected shape (T, 6) (x, y, z mm and unit axis), got {arr.shape}")
    ax = arr[:, 3:]
    norms = np.sqrt(np.einsum("ij,ij->i", ax, ax))
    if not norms.all():
        raise MagrsError(f"{name}: the axis of pose {int(np.flatnonzero(norms == 0)[0])} is zero")
    out = arr.copy()
    out[:, 3:] /= norms[:, None]
    return out


def readings_array(name: str, value: Any, n_sensors: int) -> tuple[np.ndarray, bool]:
    """Readings as (T, N, 3) float64; (N, 3) is one frame. Returns the array and
    whether a single frame was given."""
    arr = float_array(name, value)
    single = arr.ndim == 2
    if single:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (n_sensors, 3):
        raise MagrsError(f"{name}: expected shape (T, {n_sensors}, 3) or ({n_sensors}, 3), got {np.shape(value)}")
    if np.isinf(arr).any():
        raise MagrsError(f"{name}: infinite values (use NaN for a missing reading)")
    return arr, single


MAX_THREADS = 4 * (os.cpu_count() or 1)
"""At most this many worker threads (``threads=``): four per CPU."""


def int_option(name: str, value: Any, *, lo: int, hi: Optional[int], optional: bool = False) -> Any:
    """An integer option within [lo, hi] (None allowed when ``optional``), else a MagrsError naming it."""
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise MagrsError(f"{name}: expected an integer, got {value!r}")
    if value < lo or (hi is not None and value > hi):
        raise MagrsError(f"{name}: must be in [{lo}, {hi if hi is not None else 'inf'}], got {value}")
    return int(value)


def times_array(name: str, t: Any, n_frames: int) -> np.ndarray:
    """Frame times (T,) s as C-contiguous float64: one finite time per frame, else a MagrsError naming ``name``."""
    try:
        tt = np.ascontiguousarray(t, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise MagrsError(f"{name}: expected {n_frames} times in s, got {type(t).__name__}") from None
    if tt.shape[0] != n_frames or not np.all(np.isfinite(tt)):
        raise MagrsError(f"{name}: expected {n_frames} finite times (one per frame), got shape {tt.shape}")
    return tt
