"""Input checks shared by the public functions: arrays are converted once to
C-contiguous float64, or refused with a :class:`MagrsError` naming the
argument."""

from __future__ import annotations

from typing import Any

import numpy as np

from .errors import MagrsError


def float_array(name: str, value: Any, *, finite: bool = False) -> np.ndarray:
    """``value`` as a C-contiguous float64 array (converted once)."""
    try:
        arr = np.asarray(value)
    except Exception as e:  # ragged lists and the like
        raise MagrsError(f"{name}: cannot be read as an array ({e})") from None
    if arr.dtype.kind not in "iuf" and arr.dtype != np.bool_:
        raise MagrsError(f"{name}: must hold real numbers, got dtype {arr.dtype}")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    if arr.size == 0:
        raise MagrsError(f"{name}: must not be empty (shape {arr.shape})")
    if finite and not np.all(np.isfinite(arr)):
        idx = np.argwhere(~np.isfinite(arr))[0]
        raise MagrsError(f"{name}: must be finite (non-finite value at index {tuple(int(i) for i in idx)})")
    return arr


def poses_array(name: str, value: Any) -> np.ndarray:
    """Poses as (T, 6) float64 with unit axes; a single (6,) pose becomes (1, 6)."""
    arr = float_array(name, value, finite=True)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 6:
        raise MagrsError(f"{name}: expected shape (T, 6) (x, y, z mm and unit axis), got {arr.shape}")
    norms = np.linalg.norm(arr[:, 3:], axis=1)
    if np.any(norms == 0):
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
    if np.any(np.isinf(arr)):
        raise MagrsError(f"{name}: infinite values (use NaN for a missing reading)")
    return arr, single
