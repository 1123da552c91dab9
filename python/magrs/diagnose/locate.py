"""Locate the mismatch: where in the array and the workspace the residual
lives, how it falls off with distance, and which axes are faulty.

Residuals (measured − model) are judged in noise sigmas per sensor and axis
(a map of the array), by distance band, height band, orientation and time;
the exponent of the fall-off of |residual| with distance says what kind of
physics is missing (r⁰: ambient field or offsets; r⁻³: strength or gain;
r⁻⁵ and steeper: finite magnet size). Dead, stuck, sign-inverted and swapped
axes show in their correlation with the nominal prediction.
"""

from __future__ import annotations

from typing import Any, Optional

import numpy as np

from .._rigmath import rotation_angle_deg, rotvec_deg_from_matrix
from ..physics.effects import FaultySensor, SensorOrientation
from .data import Data
from .model import Term


def _rms(z: np.ndarray) -> float:
    return float(np.sqrt(np.mean(z**2)))


def _falloff(dist: np.ndarray, mag: np.ndarray, signif: np.ndarray) -> tuple[float, str]:
    """The exponent of |residual| against distance over the significant residuals, and its reading."""
    exponent = float("nan")
    if signif.sum() > 20:
        exponent = float(np.polyfit(np.log(dist[signif]), np.log(mag[signif]), 1)[0])
    if not np.isfinite(exponent):
        return exponent, "no significant residual"
    if exponent > -1.5:
        return exponent, "about r^0: an ambient field or sensor offsets"
    if exponent > -4.0:
        return exponent, "about r^-3: the magnet strength or sensor gains"
    return exponent, "r^-5 or steeper: the near field of the magnet body (finite size)"


def _bands(data: Data, z: np.ndarray, dist: np.ndarray) -> dict[str, list[dict[str, Any]]]:
    """RMS residual (noise sigmas) by distance quartile, 20 mm height band, tilt and time."""
    edges = np.percentile(dist, [0, 25, 50, 75, 100])
    distance = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (dist >= lo) & (dist <= hi)
        distance.append({"from_mm": float(lo), "to_mm": float(hi), "rms_sigma": _rms(z.transpose(2, 0, 1)[:, m])})
    heights = []
    zs = data.poses[:, 2]
    for lo in np.arange(np.floor(zs.min() / 20) * 20, zs.max() + 1e-9, 20.0):
        m = (zs >= lo) & (zs < lo + 20)
        if m.any():
            heights.append({"z_from_mm": float(lo), "z_to_mm": float(lo + 20), "rms_sigma": _rms(z[m])})
    tilt = np.degrees(np.arccos(np.clip(np.abs(data.poses[:, 5]), 0, 1)))
    orient = []
    for lo in (0, 20, 40, 60, 90):
        m = (tilt >= lo) & (tilt < lo + 20 if lo < 60 else tilt <= 90)
        if m.any():
            orient.append({"tilt_from_deg": lo, "rms_sigma": _rms(z[m])})
    chunks = np.array_split(np.arange(len(z)), min(10, len(z)))
    over_time = [{"t_s": float(data.t[c].mean()), "rms_sigma": _rms(z[c])} for c in chunks if len(c)]
    return {"distance_bands": distance, "height_bands": heights, "orientation_bands": orient, "over_time": over_time}


def locate(data: Data, pred: np.ndarray) -> dict[str, Any]:
    """Where the residual of ``pred`` (G, N, 3), uT, lives. Keys starting with
    ``_`` (distances, magnitudes, significance per configuration and sensor)
    are for the figures, not the report."""
    rig = data.rig
    r = data.mean - pred  # (G, N, 3)
    ok = data.w > 0
    z = np.where(ok, r * data.w, 0.0)
    map_sigma = np.sqrt((z * z).sum(axis=0) / np.maximum(ok.sum(axis=0), 1))  # (N, 3)
    dist = np.linalg.norm(data.poses[:, None, :3] - rig.sensor_positions[None], axis=2)  # (G, N)
    mag = np.sqrt(np.nansum(np.where(ok, r, 0.0) ** 2, axis=2))
    inv_w2 = np.divide(1.0, data.w**2, out=np.zeros_like(data.w), where=data.w > 0)
    signif = (mag > 5 * np.sqrt(inv_w2.sum(axis=2))) & ok.all(axis=2)
    exponent, falloff = _falloff(dist, mag, signif)
    worst = np.argsort(map_sigma.max(axis=1))[::-1][:5]
    words = (
        f"the residual is {np.sqrt(np.mean(z[ok] ** 2)):.1f} noise sigmas RMS; it falls off {falloff}"
        + (f" (exponent {exponent:.1f})" if np.isfinite(exponent) else "")
        + "; largest at sensors "
        + ", ".join(f"{int(i)} ({map_sigma[i].max():.0f} sigma)" for i in worst)
    )
    return {
        "map_sigma": map_sigma.tolist(),
        "falloff_exponent": exponent,
        "falloff": falloff,
        **_bands(data, z, dist),
        "clipped_readings": data.n_clipped,
        "summary": words,
        "_dist": dist,
        "_mag": mag,
        "_signif": signif,
    }


def _fault(sensor: int, params: dict[str, Any]) -> Term:
    return Term(FaultySensor, {"sensor": sensor, **params}, [], sensors=[sensor])


def _axis_faults(data: Data, pred: np.ndarray, i: int, a: int, swapped: set[tuple[int, int]]) -> list[Term]:
    """The fault candidates of axis ``a`` of sensor ``i`` (``swapped``: pairs already taken)."""
    ok = data.w[:, i, a] > 0
    if ok.sum() < 10:
        return []
    x, y = data.mean[ok, i, a], pred[ok, i, a]
    s_mean = 1.0 / np.median(data.w[ok, i, a])
    sy = float(np.std(y))
    if sy < 20 * s_mean:
        return []
    sx = float(np.std(x))
    c = float(np.corrcoef(x, y)[0, 1]) if sx > 0 else 0.0
    if sx < 0.05 * sy:
        v = float(np.mean(x))
        stuck = abs(v) >= 3 * data.sigma[i, a]
        return [_fault(i, {"axis": a, "kind": "stuck", "value_uT": v} if stuck else {"axis": a, "kind": "dead"})]
    if c < -0.8:
        return [_fault(i, {"axis": a, "kind": "sign_flip"})]
    out: list[Term] = []
    if c < 0.8:
        for b in range(3):
            pair = (i, min(a, b) * 3 + max(a, b))
            if b == a or pair in swapped:
                continue
            yb = pred[ok, i, b]
            # a candidate only: the chi2 test decides (blind poses can blur the correlation)
            if np.std(yb) > 0 and np.corrcoef(x, yb)[0, 1] > max(0.6, c + 0.25):
                swapped.add(pair)
                out.append(_fault(i, {"axis": a, "kind": "swap", "with_axis": b}))
    return out


def find_faults(data: Data, pred: np.ndarray) -> list[Term]:
    """Dead, stuck, sign-flipped and swapped axes, by their correlation with
    the prediction ``pred`` (G, N, 3) across configurations."""
    swapped: set[tuple[int, int]] = set()
    return [f for i in range(data.rig.n_sensors) for a in range(3) for f in _axis_faults(data, pred, i, a, swapped)]


#: A turn smaller than this is a misalignment (``sensor_misalignment``), not a turned sensor, deg.
MIN_TURN_DEG = 20.0


def _procrustes(p: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, bool]:
    """The orthogonal ``M`` minimising sum |x_k - M p_k|^2 over O(3) ((K, 3)
    centred rows), and whether it is proper (det +1, a rotation)."""
    u, _, vt = np.linalg.svd(p.T @ x)
    m = vt.T @ u.T
    return m, bool(np.linalg.det(m) > 0)


def _turn_of_sensor(data: Data, pred: np.ndarray, i: int) -> Optional[Term]:
    """A ``sensor_orientation`` start for sensor ``i`` when the readings are
    the prediction turned: the best orthogonal map between the centred
    prediction and readings (offsets and a background drop out) is a proper
    rotation of at least :data:`MIN_TURN_DEG` that explains most (75 %) of the
    centred residual. An improper optimum (one axis inverted, two swapped)
    is left to :func:`find_faults`."""
    ok = np.all(data.w[:, i, :] > 0, axis=1)
    if ok.sum() < 10:
        return None
    x, p = data.mean[ok, i, :], pred[ok, i, :]
    s_mean = 1.0 / float(np.median(data.w[ok, i, :]))
    if float(np.std(p, axis=0).max()) < 20 * s_mean:
        return None
    xc, pc = x - x.mean(axis=0), p - p.mean(axis=0)
    m, proper = _procrustes(pc, xc)
    angle = rotation_angle_deg(m)
    before, after = float(((xc - pc) ** 2).sum()), float(((xc - pc @ m.T) ** 2).sum())
    if not proper or angle < MIN_TURN_DEG or after > 0.25 * before:
        return None
    q = m.T  # reading = Q^T (prediction in the sensor's nominal axes)
    rv = rotvec_deg_from_matrix(q)
    return Term(SensorOrientation, {"sensor": i, "rotation_deg": rv}, SensorOrientation.free(data.rig), sensors=[i])


def find_turns(data: Data, pred: np.ndarray) -> list[Term]:
    """Sensors mounted turned by a proper rotation (``sensor_orientation``
    starts; the diagnosis fits and keeps each one only by its evidence)."""
    out = [_turn_of_sensor(data, pred, i) for i in range(data.rig.n_sensors)]
    return [t for t in out if t is not None]
