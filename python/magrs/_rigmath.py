"""Geometry of rigs: sensor-orientation quaternions, lattice inference and the
default workspace (docs/formats.md section 1a).

Quaternions are ``(w, x, y, z)``, unit, and rotate a vector from a sensor's
own axes into the array axes: ``v_array = R(q) v_sensor``.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

from .errors import MagrsError

QUAT_TOL = 1e-5
"""A quaternion whose norm differs from 1 by more than this is refused (not renormalised)."""


def quaternions_array(name: str, q: object, n: int) -> np.ndarray:
    """Validate ``n`` unit quaternions (w, x, y, z) and return them as float64 (n, 4), renormalised.

    Raises
    ------
    MagrsError
        Naming ``name`` and the first offending sensor: wrong shape, non-finite
        entries, or a norm off 1 by more than :data:`QUAT_TOL`.
    """
    arr = np.asarray(q)
    if arr.dtype.kind not in "iuf":
        raise MagrsError(f"{name}: must be a real numeric array, got dtype {arr.dtype}")
    arr = np.array(arr, dtype=np.float64)
    if arr.shape != (n, 4):
        raise MagrsError(f"{name}: expected shape ({n}, 4) (one quaternion w, x, y, z per sensor), got {arr.shape}")
    bad = np.flatnonzero(~np.all(np.isfinite(arr), axis=1))
    if bad.size:
        raise MagrsError(f"{name}: sensor {int(bad[0])} has a non-finite quaternion {arr[bad[0]].tolist()}")
    norms = np.linalg.norm(arr, axis=1)
    off = np.flatnonzero(np.abs(norms - 1.0) > QUAT_TOL)
    if off.size:
        i = int(off[0])
        raise MagrsError(f"{name}: sensor {i} has a quaternion of norm {norms[i]:.6g}, expected a unit quaternion")
    return arr / norms[:, None]


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4) (w, x, y, z)."""
    w, x, y, z = np.moveaxis(np.asarray(q, dtype=np.float64), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def quat_from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) of rotation vectors (..., 3) (radians, axis * angle)."""
    v = np.asarray(rotvec, dtype=np.float64)
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    half = 0.5 * angle
    scale = np.where(angle > 1e-12, np.sin(half) / np.where(angle > 1e-12, angle, 1.0), 0.5)
    return np.concatenate([np.cos(half), v * scale], axis=-1)


def rotation_angle_deg(m: np.ndarray) -> float:
    """Angle (degrees) of the rotation matrix ``m`` (3, 3)."""
    return math.degrees(math.acos(float(np.clip((np.trace(m) - 1.0) / 2.0, -1.0, 1.0))))


def rotvec_deg_from_matrix(q: np.ndarray) -> list[float]:
    """Rotation vector (degrees, axis * angle) of the rotation matrix ``q`` (3, 3); at 180
    deg the axis comes from the symmetric part ``q = 2 a a^T - I``."""
    th = math.radians(rotation_angle_deg(q))
    if th < 1e-9:
        return [0.0, 0.0, 0.0]
    if math.pi - th < 1e-6:
        a = np.sqrt(np.clip((np.diag(q) + 1.0) / 2.0, 0.0, None))
        k = int(np.argmax(a))
        a = (q[k] + np.eye(3)[k]) / (2.0 * a[k])
        return (math.degrees(th) * a / np.linalg.norm(a)).tolist()
    w = np.array([q[2, 1] - q[1, 2], q[0, 2] - q[2, 0], q[1, 0] - q[0, 1]]) / (2.0 * math.sin(th))
    return (math.degrees(th) * w).tolist()


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a b`` of quaternions (..., 4): rotate by ``b`` first, then by ``a``."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def _levels(coord: np.ndarray, tol: float) -> Optional[np.ndarray]:
    """Cluster 1-D coordinates into levels (gaps > ``tol`` split them); the level index of each point.

    None when the levels are not evenly spaced within ``tol``.
    """
    order = np.argsort(coord, kind="stable")
    sorted_c = coord[order]
    breaks = np.flatnonzero(np.diff(sorted_c) > tol)
    level_sorted = np.zeros(coord.size, dtype=np.int64)
    for b in breaks:
        level_sorted[b + 1 :] += 1
    labels = np.empty(coord.size, dtype=np.int64)
    labels[order] = level_sorted
    n_levels = int(level_sorted[-1]) + 1 if coord.size else 0
    if n_levels >= 3:
        centres = np.array([coord[labels == k].mean() for k in range(n_levels)])
        steps = np.diff(centres)
        if np.max(np.abs(steps - steps.mean())) > tol:
            return None
    return labels


def infer_grid(positions_mm: np.ndarray, *, jitter: float = 0.15) -> Optional[np.ndarray]:
    """The grid index map of sensor positions that form an axis-aligned lattice, else None.

    The lattice may have any pitch (its own along x and y), any sensor order
    and small jitter (up to ``jitter`` times the smaller pitch, in any
    coordinate, including z: a gently bent patch still counts). Rows run
    along +y, columns along +x (x fastest, as ``grid_shape`` in
    docs/formats.md).

    Parameters
    ----------
    positions_mm : ndarray, shape (N, 3)
        Sensor centres, mm.

    Returns
    -------
    ndarray of int64, shape (rows, cols), or None
        ``index[row, col]`` is the sensor at that cell (sensors are never
        renumbered); None when the positions are not a rows x cols = N lattice
        with rows, cols >= 2.
    """
    pos = np.asarray(positions_mm, dtype=np.float64)
    n = pos.shape[0]
    if n < 4:
        return None
    d = np.linalg.norm(pos[:, None, :2] - pos[None, :, :2], axis=-1)
    np.fill_diagonal(d, np.inf)
    nearest = float(np.min(d))
    if not nearest > 0:
        return None
    tol = jitter * nearest
    cols_of = _levels(pos[:, 0], tol)
    rows_of = _levels(pos[:, 1], tol)
    if cols_of is None or rows_of is None:
        return None
    rows, cols = int(rows_of.max()) + 1, int(cols_of.max()) + 1
    if rows < 2 or cols < 2 or rows * cols != n:
        return None
    index = np.full((rows, cols), -1, dtype=np.int64)
    index[rows_of, cols_of] = np.arange(n)
    if np.any(index < 0):
        return None
    return index


MIN_SPAN_MM = 20.0
"""Smallest array span used by :func:`default_workspace` (a single sensor or a tiny array)."""


def default_workspace(positions_mm: np.ndarray) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """The documented default workspace of an array (docs/formats.md section 1a).

    With the array's x, y bounding box ``[x0, x1] x [y0, y1]``, its span
    ``S = max(x1 - x0, y1 - y0, 20 mm)`` and its top ``z_top`` (highest
    sensor): x in ``[x0, x1]``, y in ``[y0, y1]`` (each widened to at least
    ``S/2`` about its centre), z in ``[z_top + 0.375 S, z_top + 0.875 S]``.
    For the paper's 5x5 board (x, y in [-80, 80] mm) this is its box:
    z in [60, 140] mm.
    """
    pos = np.asarray(positions_mm, dtype=np.float64)
    lo, hi = pos[:, :2].min(axis=0), pos[:, :2].max(axis=0)
    span = max(float(np.max(hi - lo)), MIN_SPAN_MM)
    centre = 0.5 * (lo + hi)
    half = np.maximum(0.5 * (hi - lo), 0.25 * span)
    lo, hi = centre - half, centre + half
    z_top = float(pos[:, 2].max())
    return (
        (float(lo[0]), float(lo[1]), z_top + 0.375 * span),
        (float(hi[0]), float(hi[1]), z_top + 0.875 * span),
    )
