"""Diagnosis benchmark on recordings built independently of magrs's physics.

    python benchmarks/diagnose_independent.py [--quick | --scenarios 200] [--jobs 2] [--blind] [--json out.json]

The scenario generator here shares no code with ``magrs.diagnose`` or magrs's
forward model (``magrs.physics``, the Rust core): the magnet's field is
magpylib's exact solid cylinder (a ring is the outer minus the inner
cylinder, any magnetisation direction), a point dipole is this file's own
formula, and every effect (ambient field and gradient, a steel plate by the
image method, an induced dipole of nearby iron, frames, sensor response,
faults, timing, noise, quantisation, clipping) is this file's own numpy code.
magrs is used only to describe the rigs (``magrs.Rig.default()``,
``patch_4x4()``, ``mlx_board()``: positions, declared sensor orientations,
per-axis specs, magnet, workspace), to write each recording
(``magrs.io.write_recording``, readings in each sensor's own axes) and to
diagnose the file it reads back.

Scenarios: 1-6 effects each over wide ranges (background 20-65 uT any
direction, gradients, offsets up to 100 uT, gains +-10 %, misalignment up
to 5 deg, turned sensors, position errors up to 2 mm, plate depth 5-80 mm and
strength 0.1-0.9, local iron 20-150 mm from the nearest sensor (held only
when the field the magnet induces in it reaches chi-square OBSERVABLE_CHI2 =
100 over the recording; weaker iron is listed as ``weak`` in the row, not
expected, and a claim of it is not scored), tilt up to 5
deg in the FORMAT 1a magnet frame, marker offsets up to 10 mm, moment scale
0.85-1.15, lag up to 20 ms, drift, time skew); time-dependent effects only in
moving (trajectory) recordings; effects whose catalogue term magrs does not
have yet are not drawn (the run says which). About one scenario in five adds
an effect outside the catalogue (a non-linear sensor response, cross-talk
between neighbouring sensors, iron moving with the magnet), which must end
as ``unexplained``.

Printed: per-effect precision and recall, the confusion between effects,
the ``unexplained`` verdict, chi2/dof after (median, p95, catalogue-only
scenarios), held-out localisation error / Cramer-Rao bound (median, p95),
time per 14,400 frames; with ``--blind`` the poses are removed (effects that
only move the magnet against the reference frame leave the truth).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import tempfile
import time
from collections import Counter, defaultdict
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np

import magrs
from magrs.diagnose import diagnose
from magrs.io import Recording, read_recording, write_recording

MU0 = 4e-7 * math.pi
FRAMES = 14_400
OUTSIDE = ("nonlinear_response", "crosstalk", "iron_moving_with_magnet")
#: Effects that only move the magnet against the reference frame: blind data cannot see them.
FRAME_EFFECTS = {"array_pose", "marker_offset", "magnetization_tilt", "time_lag"}
TIME_EFFECTS = ("time_lag", "offset_drift", "sensor_time_skew")
#: A local iron object counts as held only when the part of its field that the magnet induces
#: carries at least this chi-square over the recording (noise-free signal / sigma, summed over all
#: readings): an induced dipole falls as r^-6 and one 150 mm away is often below the noise. 100 is
#: about twice the BIC penalty of the term's 4 parameters (4 ln n, n ~ 1e4-1e6 readings).
OBSERVABLE_CHI2 = 100.0


# ---------------------------------------------------------------- rotations (own)
def rotvec(rv: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3), radians (Rodrigues)."""
    rv = np.asarray(rv, dtype=float)
    th = np.linalg.norm(rv, axis=-1)[..., None, None]
    k = rv / np.maximum(th[..., 0], 1e-300)
    kx = np.zeros(rv.shape[:-1] + (3, 3))
    kx[..., 0, 1], kx[..., 0, 2], kx[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    kx = kx - np.swapaxes(kx, -1, -2)
    return np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx


def quat_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4) (w, x, y, z)."""
    w, x, y, z = np.moveaxis(np.asarray(q, dtype=float), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def magnet_frame(u: np.ndarray) -> np.ndarray:
    """FORMAT 1a magnet frame (..., 3, 3), columns e1, e2, u: the shortest-arc
    rotation taking z to the axis ``u`` applied to x and y."""
    u = np.asarray(u, dtype=float)
    ux, uy, uz = u[..., 0], u[..., 1], u[..., 2]
    zpu = u + np.array([0.0, 0.0, 1.0])
    e1 = np.array([1.0, 0.0, 0.0]) - (ux / (1 + uz))[..., None] * zpu
    e2 = np.array([0.0, 1.0, 0.0]) - (uy / (1 + uz))[..., None] * zpu
    return np.stack([e1, e2, u], axis=-1)


def any_frame(u: np.ndarray) -> np.ndarray:
    """Some proper frame (..., 3, 3) whose third column is ``u`` (any u, for axisymmetric bodies)."""
    u = np.asarray(u, dtype=float)
    helper = np.where(np.abs(u[..., :1]) < 0.9, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    e1 = np.cross(helper, u)
    e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
    return np.stack([e1, np.cross(u, e1), u], axis=-1)


# ---------------------------------------------------------------- fields (own, plus magpylib's exact cylinder)
def dipole_uT(obs_mm: np.ndarray, at_mm: np.ndarray, m_Am2: np.ndarray) -> np.ndarray:
    """Point-dipole field (..., 3), uT, of moments ``m_Am2`` (..., 3) at ``at_mm``."""
    r = obs_mm - at_mm
    rn = np.linalg.norm(r, axis=-1, keepdims=True)
    mr = np.sum(m_Am2 * r, axis=-1, keepdims=True)
    return 1e8 * (3 * mr * r / rn**5 - m_Am2 / rn**3)  # mu0/4pi * 1e6 uT/T / (1e-3 m/mm)^3


def body_uT(magnet: Any, obs_mm: np.ndarray, centre_mm: np.ndarray, axis: np.ndarray, mvec: np.ndarray) -> np.ndarray:
    """Exact field (P, 3), uT, of the rig's magnet body with its symmetry axis
    ``axis`` (P, 3) at ``centre_mm`` (P, 3), magnetised along ``mvec`` (P, 3;
    length = moment relative to nominal), at ``obs_mm`` (P, 3)."""
    if magnet.shape == "dipole":
        return dipole_uT(obs_mm, centre_mm, magnet.moment_Am2 * mvec)
    from magpylib.func import cylinder_field

    frame = any_frame(axis)
    rel = np.einsum("pji,pj->pi", frame, obs_mm - centre_mm) * 1e-3
    pol = np.einsum("pji,pj->pi", frame, mvec) * magnet.remanence_T
    b = cylinder_field("B", rel, (2e-3 * magnet.outer_radius_mm, 1e-3 * magnet.length_mm), pol)
    if magnet.shape == "ring":
        b = b - cylinder_field("B", rel, (2e-3 * magnet.inner_radius_mm, 1e-3 * magnet.length_mm), pol)
    return 1e6 * np.einsum("pij,pj->pi", frame, np.asarray(b).reshape(-1, 3))


def moment_Am2(magnet: Any) -> float:
    if magnet.shape == "dipole":
        return float(magnet.moment_Am2)
    a_i = magnet.inner_radius_mm if magnet.shape == "ring" else 0.0
    volume_m3 = math.pi * (magnet.outer_radius_mm**2 - a_i**2) * magnet.length_mm * 1e-9
    return magnet.remanence_T / MU0 * volume_m3


# ---------------------------------------------------------------- scenario
@dataclass
class Scenario:
    seed: int
    rig: Any
    dynamic: bool
    effects: dict[str, dict[str, Any]]
    outside: Optional[dict[str, Any]] = None
    truth: set[str] = field(default_factory=set)
    rate_hz: float = 50.0
    #: held effects too weak to observe: name -> chi-square of their signal (not in the truth; a claim is no error)
    weak: dict[str, float] = field(default_factory=dict)


def _unit(rng: np.random.Generator, n: Optional[int] = None) -> np.ndarray:
    v = rng.normal(size=(3,) if n is None else (n, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _draw_local_iron(rig: Any, rng: np.random.Generator) -> dict[str, Any]:
    pos = rig.sensor_positions
    centre = pos.mean(axis=0)
    while True:
        d = _unit(rng)
        d[2] = -abs(d[2]) * 0.7  # beside or below the array, not in the workspace
        q = centre + d * rng.uniform(20.0, 200.0)
        near = float(np.min(np.linalg.norm(pos - q, axis=1)))
        if 20.0 <= near <= 150.0:
            return {"position_mm": q, "chi_volume_mm3": float(rng.uniform(200.0, 4000.0))}


def _gradient(rig: Any, rng: np.random.Generator, rate: float) -> dict[str, Any]:
    xx, yy, xy, xz, yz = rng.normal(0.0, rng.uniform(0.02, 0.15), 5)
    return {"g": np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, -xx - yy]])}


def _offsets(rig: Any, rng: np.random.Generator, rate: float) -> dict[str, Any]:
    n = rig.n_sensors
    if rng.random() < 0.5:
        off = rng.normal(0.0, rng.uniform(2.0, 25.0), (n, 3))
    else:  # hard iron at a few sensors
        off = rng.normal(0.0, 1.0, (n, 3))
        hot = rng.choice(n, int(rng.integers(1, 4)), replace=False)
        off[hot] = _unit(rng, len(hot)) * rng.uniform(30.0, 100.0, (len(hot), 1))
    return {"offset_uT": np.clip(off, -100.0, 100.0)}


def _turned(rig: Any, rng: np.random.Generator, rate: float) -> dict[str, Any]:
    which = rng.choice(rig.n_sensors, int(rng.integers(1, 3)), replace=False)
    turns = np.array([[0.0, 0.0, np.radians(rng.choice([90.0, 180.0, -90.0]))] for _ in which])
    return {"sensors": which, "R": rotvec(turns)}


def _positions(rig: Any, rng: np.random.Generator, rate: float) -> dict[str, Any]:
    d = np.clip(rng.normal(0.0, 0.6, (rig.n_sensors, 3)), -1.2, 1.2)
    d[:, 2] += rng.uniform(-0.8, 0.8)
    return {"delta_mm": d}


def _tilt(rig: Any, rng: np.random.Generator, rate: float) -> dict[str, Any]:
    phi = rng.uniform(0, 2 * np.pi)
    return {"tilt_rad": np.radians(rng.uniform(0.5, 5.0)), "axis": np.array([np.cos(phi), np.sin(phi), 0.0])}


def _plate(rig: Any, rng: np.random.Generator, rate: float) -> dict[str, Any]:
    z0 = float(rig.sensor_positions[:, 2].min())
    return {"plane_z_mm": z0 - rng.uniform(5.0, 80.0), "strength": float(rng.uniform(0.1, 0.9))}


def _fault(rig: Any, rng: np.random.Generator, rate: float) -> dict[str, Any]:
    kind = str(rng.choice(["stuck", "dead", "sign_flip", "swap"]))
    a = int(rng.integers(0, 3))
    return {
        "sensor": int(rng.integers(0, rig.n_sensors)),
        "axis": a,
        "kind": kind,
        "value_uT": float(rng.normal(0, 50)),
        "with_axis": (a + int(rng.integers(1, 3))) % 3,
    }


DRAW: dict[str, Callable[[Any, np.random.Generator, float], dict[str, Any]]] = {
    "background_field": lambda rig, rng, rate: {"field_uT": _unit(rng) * rng.uniform(20.0, 65.0)},
    "field_gradient": _gradient,
    "sensor_offset": _offsets,
    "sensor_gain": lambda rig, rng, rate: {"gain": 1.0 + rng.uniform(-0.1, 0.1, (rig.n_sensors, 3))},
    "sensor_misalignment": lambda rig, rng, rate: {
        "R": rotvec(_unit(rng, rig.n_sensors) * np.radians(rng.uniform(0.5, 5.0, (rig.n_sensors, 1))))
    },
    "sensor_orientation": _turned,
    "sensor_position": _positions,
    "array_pose": lambda rig, rng, rate: {
        "R": rotvec(_unit(rng) * np.radians(rng.uniform(0.5, 3.0))),
        "t": _unit(rng) * rng.uniform(0.5, 5.0),
    },
    "moment_scale": lambda rig, rng, rate: {"scale": float(1.0 + rng.choice([-1, 1]) * rng.uniform(0.01, 0.15))},
    "magnetization_tilt": _tilt,
    "marker_offset": lambda rig, rng, rate: {"offset_mm": _unit(rng) * rng.uniform(1.0, 10.0)},
    "soft_iron_image": _plate,
    "local_iron": lambda rig, rng, rate: _draw_local_iron(rig, rng),
    "faulty_sensor": _fault,
    "time_lag": lambda rig, rng, rate: {"lag_s": float(rng.uniform(0.003, 0.020))},
    "offset_drift": lambda rig, rng, rate: {"rate_uT_per_s": rng.normal(0.0, rng.uniform(0.01, 0.05), 3)},
    "sensor_time_skew": lambda rig, rng, rate: {
        "skew_s": np.arange(rig.n_sensors) / rig.n_sensors / rate * rng.uniform(0.5, 1.0)
    },
}
"""Parameters of each effect over the issue's wide ranges."""


def _draw_outside(kind: str, rig: Any, rng: np.random.Generator) -> dict[str, Any]:
    n = rig.n_sensors
    if kind == "nonlinear_response":  # compression towards the rail at a few sensors
        return {"kind": kind, "sensors": sorted(rng.choice(n, 2, replace=False).tolist()), "c": rng.uniform(0.05, 0.15)}
    if kind == "crosstalk":
        i = int(rng.integers(0, n))
        d = np.linalg.norm(rig.sensor_positions - rig.sensor_positions[i], axis=1)
        d[i] = np.inf
        return {"kind": kind, "sensors": [i], "from": int(np.argmin(d)), "fraction": rng.uniform(0.02, 0.06)}
    # a steel holder fixed to the magnet, beside it: a second dipole moving and turning with it
    side = np.array([np.cos(a := rng.uniform(0, 2 * np.pi)), np.sin(a), 0.0])
    return {
        "kind": kind,
        "sensors": [],
        "offset_mm": side * rng.uniform(15.0, 25.0),
        "fraction": rng.uniform(0.05, 0.15),
    }


def catalogue_pool(dynamic: bool) -> tuple[list[str], list[str]]:
    """The effects drawn (those magrs's catalogue has) and those left out (not in it yet)."""
    want = [
        "background_field",
        "field_gradient",
        "sensor_offset",
        "sensor_gain",
        "sensor_misalignment",
        "sensor_orientation",
        "sensor_position",
        "array_pose",
        "moment_scale",
        "magnetization_tilt",
        "marker_offset",
        "soft_iron_image",
        "local_iron",
        "faulty_sensor",
    ] + (list(TIME_EFFECTS) if dynamic else [])
    have = set(magrs.effects.CATALOGUE)
    return [w for w in want if w in have], [w for w in want if w not in have]


def make_scenario(seed: int) -> Scenario:
    rng = np.random.default_rng(90_000 + seed)
    rig = [magrs.Rig.default, magrs.Rig.patch_4x4, magrs.Rig.mlx_board][seed % 3]()
    dynamic = bool(rng.random() < 0.35)
    rate = 17.0 if rig.name == "mlx-10" else 50.0
    pool, _ = catalogue_pool(dynamic)
    outside = _draw_outside(OUTSIDE[int(rng.integers(0, 3))], rig, rng) if rng.random() < 0.2 else None
    k = int(rng.integers(0, 4)) if outside else int(rng.integers(1, 7))
    names = [str(x) for x in rng.choice(pool, min(k, len(pool)), replace=False)]
    if dynamic and not outside and not any(x in TIME_EFFECTS for x in names) and rng.random() < 0.7:
        names[-1] = str(rng.choice([t for t in TIME_EFFECTS if t in pool]))  # moving: mostly a time effect
    sc = Scenario(seed, rig, dynamic, {x: DRAW[x](rig, rng, rate) for x in names}, outside, rate_hz=rate)
    sc.truth = set(names) | ({"finite_magnet_size"} if rig.magnet.shape != "dipole" else set())
    return sc


# ---------------------------------------------------------------- poses
def static_poses(rig: Any, rng: np.random.Generator, g: int = 288) -> np.ndarray:
    lo, hi = rig.workspace.as_array()
    pos = rng.uniform(lo + [5, 5, 0], hi - [5, 5, 0], (g, 3))
    return np.hstack([pos, _axes(rng, g)])


def _axes(rng: np.random.Generator, n: int, max_tilt_deg: float = 60.0) -> np.ndarray:
    z = rng.uniform(np.cos(np.radians(max_tilt_deg)), 1.0, n)
    phi = rng.uniform(0, 2 * np.pi, n)
    return np.column_stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z])


def trajectory(rig: Any, rng: np.random.Generator) -> Callable[[np.ndarray], np.ndarray]:
    """A smooth trajectory: poses (..., 6) at any times (s), sums of sines inside the workspace."""
    lo, hi = rig.workspace.as_array()
    c, a = (lo + hi) / 2, (hi - lo) / 2 * 0.9
    w = rng.uniform(0.15, 0.6, (3, 2)) * 2 * np.pi
    ph = rng.uniform(0, 2 * np.pi, (3, 2))
    wt, pt = rng.uniform(0.1, 0.3, 2) * 2 * np.pi, rng.uniform(0, 2 * np.pi, 2)

    def at(t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)[..., None]
        pos = c + a * 0.5 * (np.sin(w[:, 0] * t + ph[:, 0]) + np.sin(w[:, 1] * t + ph[:, 1]))
        tilt = np.radians(30.0) * (1 + np.sin(wt[0] * t[..., 0] + pt[0]))
        az = wt[1] * t[..., 0] * 3 + pt[1]
        u = np.stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)], -1)
        return np.concatenate([pos, u], axis=-1)

    return at


# ---------------------------------------------------------------- the physics of a scenario (own)
def _magnet_terms(sc: Scenario, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre (P, 3), body axis (P, 3) and magnetisation (P, 3; relative moment) in
    array axes of the magnet whose reference (marker) poses are ``ref`` (P, 6)."""
    fx = sc.effects
    p, u = ref[:, :3], ref[:, 3:] / np.linalg.norm(ref[:, 3:], axis=1, keepdims=True)
    frame = magnet_frame(u)  # FORMAT 1a: no /frames/orientation is written, axes stay above the horizon
    centre = p - np.einsum("pij,j->pi", frame, fx["marker_offset"]["offset_mm"]) if "marker_offset" in fx else p
    if "array_pose" in fx:
        ra, ta = fx["array_pose"]["R"], fx["array_pose"]["t"]
        centre, frame = centre @ ra.T + ta, ra @ frame
    mdir = np.array([0.0, 0.0, 1.0])
    if "magnetization_tilt" in fx:
        th, ax = fx["magnetization_tilt"]["tilt_rad"], fx["magnetization_tilt"]["axis"]
        mdir = np.cos(th) * mdir + np.sin(th) * np.cross(ax, mdir)
    scale = fx.get("moment_scale", {}).get("scale", 1.0)
    return centre, frame[:, :, 2], np.einsum("pij,j->pi", frame, mdir) * scale


def _ambient(sc: Scenario, at_mm: np.ndarray) -> np.ndarray:
    fx = sc.effects
    b = np.zeros_like(at_mm)
    if "background_field" in fx:
        b = b + fx["background_field"]["field_uT"]
    if "field_gradient" in fx:
        b = b + at_mm @ fx["field_gradient"]["g"].T
    return b


def _true_positions(sc: Scenario) -> np.ndarray:
    """(N, 3) mm: where the sensors really are (the nominal positions plus ``sensor_position``)."""
    return sc.rig.sensor_positions + sc.effects.get("sensor_position", {}).get("delta_mm", 0.0)


def _induced_uT(sc: Scenario, obs_mm: np.ndarray, b_at_iron_uT: np.ndarray) -> np.ndarray:
    """(P, 3) uT at ``obs_mm`` of the local iron's dipole induced by the field (P, 3) at it."""
    li = sc.effects["local_iron"]
    m = li["chi_volume_mm3"] * 1e-9 * b_at_iron_uT * 1e-6 / MU0
    return dipole_uT(obs_mm, np.asarray(li["position_mm"], dtype=float), m)


def array_field(sc: Scenario, ref: Optional[np.ndarray], n_frames: int) -> np.ndarray:
    """True field (T, N, 3), uT, array axes, at the true sensing points; ``ref``
    (T, N, 6): the reference pose each sensor sees, None: the magnet removed."""
    rig, fx = sc.rig, sc.effects
    n = rig.n_sensors
    s_nom = rig.sensor_positions
    obs = np.broadcast_to(_true_positions(sc), (n_frames, n, 3)).reshape(-1, 3)
    b = np.broadcast_to(_ambient(sc, s_nom), (n_frames, n, 3)).reshape(-1, 3).copy()
    if ref is not None:
        centre, axis, mvec = _magnet_terms(sc, ref.reshape(-1, 6))
        b += body_uT(rig.magnet, obs, centre, axis, mvec)
        if "soft_iron_image" in fx:
            # image in a permeable half-space (Jackson: image pole -kappa q at the mirrored point): the body
            # mirrored, its moment (-mx, -my, mz) kappa, so that the field's tangential part vanishes at mu -> inf
            zp, k = fx["soft_iron_image"]["plane_z_mm"], fx["soft_iron_image"]["strength"]
            flip = np.array([1.0, 1.0, -1.0])
            img = centre * flip + np.array([0.0, 0.0, 2 * zp])
            b += body_uT(rig.magnet, obs, img, axis * flip, -mvec * flip * k)
        if sc.outside and sc.outside["kind"] == "iron_moving_with_magnet":
            at = centre + np.einsum("pij,j->pi", magnet_frame(axis), sc.outside["offset_mm"])
            b += dipole_uT(obs, at, -sc.outside["fraction"] * moment_Am2(rig.magnet) * mvec)
    if "local_iron" in fx:
        q = np.asarray(fx["local_iron"]["position_mm"], dtype=float)
        bq = np.broadcast_to(_ambient(sc, q[None])[0], (n_frames * n, 3)).copy()
        if ref is not None:
            centre, axis, mvec = _magnet_terms(sc, ref.reshape(-1, 6))
            bq += body_uT(rig.magnet, np.broadcast_to(q, centre.shape), centre, axis, mvec)
        b += _induced_uT(sc, obs, bq)
    return b.reshape(n_frames, n, 3)


def iron_signal_chi2(sc: Scenario, ref: np.ndarray, n_frames: int, repeats: int) -> float:
    """Chi-square of the field the magnet induces in the local iron, over the
    recording (``ref`` (T, N, 6) as for :func:`array_field`; each of its frames
    stands for ``repeats`` readings); the ambient-driven part is static and not counted."""
    rig, li = sc.rig, sc.effects["local_iron"]
    q = np.asarray(li["position_mm"], dtype=float)
    centre, axis, mvec = _magnet_terms(sc, ref.reshape(-1, 6))
    bq = body_uT(rig.magnet, np.broadcast_to(q, centre.shape), centre, axis, mvec)
    obs = np.broadcast_to(_true_positions(sc), (n_frames, rig.n_sensors, 3)).reshape(-1, 3)
    b = _induced_uT(sc, obs, bq).reshape(n_frames, rig.n_sensors, 3)
    return float((b**2 / rig.noise_uT_axes**2).sum()) * repeats


def _mark_weak(sc: Scenario, ref: np.ndarray, n_frames: int, repeats: int) -> None:
    """Move held effects too weak to observe from the truth to ``sc.weak``."""
    if "local_iron" in sc.effects:
        chi2 = iron_signal_chi2(sc, ref, n_frames, repeats)
        if chi2 < OBSERVABLE_CHI2:
            sc.weak["local_iron"] = chi2
            sc.truth.discard("local_iron")


def response(sc: Scenario, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Readings (T, N, 3) in each sensor's own axes, noise-free, of the array-axes field ``b``."""
    rig, fx = sc.rig, sc.effects
    n = rig.n_sensors
    rn = (
        np.broadcast_to(np.eye(3), (n, 3, 3))
        if rig.sensor_orientations is None
        else quat_matrix(rig.sensor_orientations)
    )
    rn = rn.copy()
    if "sensor_orientation" in fx:  # turned against the declared orientation (about its own axes)
        for i, r in zip(fx["sensor_orientation"]["sensors"], fx["sensor_orientation"]["R"]):
            rn[i] = rn[i] @ r
    out = np.einsum("nji,tnj->tni", rn, b)
    if "sensor_misalignment" in fx:
        out = np.einsum("nij,tnj->tni", fx["sensor_misalignment"]["R"], out)
    if "sensor_gain" in fx:
        out = out * fx["sensor_gain"]["gain"]
    o = sc.outside
    if o and o["kind"] == "nonlinear_response":
        rng_ax = rig.range_uT_axes
        for i in o["sensors"]:
            out[:, i] = out[:, i] * (1 - o["c"] * (out[:, i] / rng_ax[i]) ** 2)
    if o and o["kind"] == "crosstalk":
        for i in o["sensors"]:
            out[:, i] = out[:, i] + o["fraction"] * out[:, o["from"]]
    if "sensor_offset" in fx:
        out = out + fx["sensor_offset"]["offset_uT"]
    if "offset_drift" in fx:
        out = out + (t - t[0])[:, None, None] * fx["offset_drift"]["rate_uT_per_s"]
    return out


def measure(sc: Scenario, clean: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Noise, faults, quantisation and the rail."""
    rig, fx = sc.rig, sc.effects
    b = clean.copy()
    f = fx.get("faulty_sensor")
    if f and f["kind"] == "sign_flip":
        b[:, f["sensor"], f["axis"]] *= -1
    if f and f["kind"] == "swap":
        i, a, w = f["sensor"], f["axis"], f["with_axis"]
        b[:, i, [a, w]] = b[:, i, [w, a]]
    b = b + rng.normal(size=b.shape) * rig.noise_uT_axes
    if f and f["kind"] in ("stuck", "dead"):
        b[:, f["sensor"], f["axis"]] = f["value_uT"] if f["kind"] == "stuck" else 0.0
    lsb, r = rig.lsb_uT_axes, rig.range_uT_axes
    return np.clip(np.round(b / lsb) * lsb, -r, r)


def _sensor_times(sc: Scenario, t: np.ndarray) -> np.ndarray:
    """(T, N) time at which each sensor sees the magnet."""
    fx = sc.effects
    ts = np.repeat(t[:, None], sc.rig.n_sensors, axis=1)
    if "time_lag" in fx:
        ts = ts - fx["time_lag"]["lag_s"]
    if "sensor_time_skew" in fx:
        ts = ts + fx["sensor_time_skew"]["skew_s"]
    return ts


def recording(sc: Scenario, blind: bool) -> Recording:
    """The scenario's recording: 14,400 frames (288 configurations x 50 repeats, or a trajectory)."""
    rng = np.random.default_rng(sc.seed)
    rig, n = sc.rig, sc.rig.n_sensors
    t = np.arange(FRAMES) / sc.rate_hz
    if sc.dynamic:
        traj = trajectory(rig, rng)
        pose = traj(t)
        ref_t = traj(_sensor_times(sc, t))
        clean = response(sc, array_field(sc, ref_t, FRAMES), t)
        _mark_weak(sc, ref_t, FRAMES, 1)
        config = None
    else:
        configs = static_poses(rig, rng)
        g = len(configs)
        ref = np.broadcast_to(configs[:, None], (g, n, 6))
        clean = np.repeat(response(sc, array_field(sc, ref, g), t[::50]), 50, axis=0)
        _mark_weak(sc, ref, g, 50)
        if "offset_drift" in sc.effects:  # not drawn for static recordings
            raise AssertionError("drift in a static recording")
        pose, config = np.repeat(configs, 50, axis=0), np.repeat(np.arange(g, dtype=np.int64), 50)
    b = measure(sc, clean, rng)
    t_bg = t[-1] + (1 + np.arange(100)) / sc.rate_hz
    bg = measure(sc, response(sc, array_field(sc, None, 100), t_bg), rng)
    rail = np.abs(b) >= rig.range_uT_axes - 0.5 * rig.lsb_uT_axes
    if rail.any():
        sc.truth.add("saturation")
    return Recording(
        rig=rig,
        t=t,
        B=b,
        pose=None if blind else pose,
        config=config,
        background=bg,
        source="measured",
        description="independent benchmark scenario",
    )


# ---------------------------------------------------------------- scoring
def _partner_in(pairs: list[set[str]], name: str, pool: set[str]) -> bool:
    return any(name in p and (p - {name}) & pool for p in pairs)


def score(sc: Scenario, rep: dict[str, Any], blind: bool) -> dict[str, Any]:
    """True/false claims per effect: a claimed effect is right when the
    recording holds it, or when it is reported confounded with a held effect
    not itself claimed; a held effect is found when claimed or reported
    through such a partner. Blind: the frame effects leave the truth."""
    truth = sc.truth - (FRAME_EFFECTS if blind else set())
    claimed = {e["name"] for e in rep["effects"]}
    pairs = [set(p) for p in rep.get("confounded", [])]
    # an effect held but too weak to observe (sc.weak) is not expected, and a claim of it counts neither way
    scored = claimed - set(sc.weak)
    # blind: a frame effect held is not expected (the poses may absorb it), but a claim of it is right (a
    # magnetisation tilted against a magnet body stays visible in the body's near field)
    held = sc.truth
    tp = {c for c in scored if c in held or _partner_in(pairs, c, truth - claimed)}
    # a reported confounded group counts for whichever member is true: a held effect confounded with a
    # claimed one is found (offsets and a gradient both held: static readings cannot tell them apart)
    found = {t for t in truth if t in claimed or _partner_in(pairs, t, claimed)}
    un = rep["unexplained"]
    if sc.outside is None:
        un_ok = not un["significant"]
    else:
        want = set(sc.outside["sensors"])
        un_ok = bool(un["significant"]) and (not want or bool(want & set(un["sensors"])) or not un["sensors"])
    return {
        "truth": sorted(truth),
        "claimed": sorted(claimed),
        "tp": sorted(tp),
        "fp": sorted(scored - tp),
        "fn": sorted(truth - found),
        "weak": dict(sc.weak),
        "unexplained_ok": un_ok,
    }


def run_one(args: tuple[int, bool, str]) -> dict[str, Any]:
    """Generate scenario ``seed``, write it, diagnose the file, score it."""
    seed, blind, tmp = args
    sc = make_scenario(seed)
    rec = recording(sc, blind)
    path = Path(tmp) / f"rec{seed}.h5"
    write_recording(path, rec)
    t0 = time.perf_counter()
    rep = diagnose(read_recording(path)).to_json()
    dt = time.perf_counter() - t0
    path.unlink()
    loc = rep.get("localization") or {}
    ratio = loc["after"]["pos_mm"] / loc["crb_pos_mm"] if loc.get("crb_pos_mm") else None
    return {
        "seed": seed,
        "rig": sc.rig.name,
        "dynamic": sc.dynamic,
        "outside": sc.outside["kind"] if sc.outside else None,
        **score(sc, rep, blind),
        "chi2_before": rep["before"]["chi2_per_dof"],
        "chi2_after": rep["after"]["chi2_per_dof"],
        "loc_before_mm": loc.get("before", {}).get("pos_mm"),
        "loc_after_mm": loc.get("after", {}).get("pos_mm"),
        "crb_mm": loc.get("crb_pos_mm"),
        "loc_ratio": ratio,
        "seconds_per_14400": dt * FRAMES / rec.n_frames,
    }


def _prf(tp: int, fp: int, fn: int) -> tuple[float, float, float]:
    p = tp / max(tp + fp, 1)
    r = tp / max(tp + fn, 1)
    return p, r, 2 * p * r / max(p + r, 1e-12)


def _q(v: list[float], q: float) -> float:
    return float(np.percentile(v, q)) if v else float("nan")


def summary(rows: list[dict[str, Any]], blind: bool) -> dict[str, Any]:
    """Print the figures of the issue's Proof section; return them."""
    per: dict[str, Counter] = defaultdict(Counter)
    confusion: Counter = Counter()
    for r in rows:
        for n in r["tp"]:
            per[n]["tp"] += 1
        for n in r["fp"]:
            per[n]["fp"] += 1
        for n in r["fn"]:
            per[n]["fn"] += 1
        for miss in r["fn"] or ["(none missed)"]:
            for claim in r["fp"]:
                confusion[(miss, claim)] += 1
        if r["fn"] and not r["fp"]:
            for miss in r["fn"]:
                confusion[(miss, "(nothing claimed instead)")] += 1
    tot = Counter()
    print(
        f"\n{'effect':<22} {'true':>5} {'claimed':>7} {'tp':>4} {'fp':>4} {'fn':>4} "
        f"{'precision':>9} {'recall':>7} {'F1':>6}"
    )
    for n in sorted(per):
        c = per[n]
        tot.update(c)
        p, rc, f1 = _prf(c["tp"], c["fp"], c["fn"])
        print(
            f"{n:<22} {c['tp'] + c['fn']:>5} {c['tp'] + c['fp']:>7} {c['tp']:>4} {c['fp']:>4} {c['fn']:>4} "
            f"{p:>9.3f} {rc:>7.3f} {f1:>6.3f}"
        )
    p, rc, f1 = _prf(tot["tp"], tot["fp"], tot["fn"])
    print(
        f"{'overall':<22} {'':>5} {'':>7} {tot['tp']:>4} {tot['fp']:>4} {tot['fn']:>4} {p:>9.3f} {rc:>7.3f} {f1:>6.3f}"
    )
    print("\nconfusion (true effect missed -> effect claimed instead, scenarios):")
    for (miss, claim), k in confusion.most_common(15):
        print(f"  {miss:<26} -> {claim:<26} {k}")
    inside = [r for r in rows if r["outside"] is None]
    out = [r for r in rows if r["outside"] is not None]
    chi = [r["chi2_after"] for r in inside]
    ratio = [r["loc_ratio"] for r in inside if r["loc_ratio"] is not None]
    secs = [r["seconds_per_14400"] for r in rows]
    un_ok = sum(r["unexplained_ok"] for r in rows)
    print(f"\nscenarios: {len(rows)} ({len(inside)} catalogue-only, {len(out)} with an effect outside the catalogue)")
    print(
        f"overall F1 {f1:.3f} (target >= {'0.9 blind' if blind else '0.95'}); worst effect F1 "
        f"{min((_prf(c['tp'], c['fp'], c['fn'])[2] for c in per.values()), default=float('nan')):.3f} (target >= 0.9)"
    )
    print(
        f"unexplained verdict right: {un_ok}/{len(rows)} = {un_ok / max(len(rows), 1):.3f} (target >= 0.95); "
        f"outside-catalogue scenarios flagged: {sum(r['unexplained_ok'] for r in out)}/{len(out)}"
    )
    print(
        f"chi2/dof after, catalogue-only: median {_q(chi, 50):.3f} (target <= {'1.3' if blind else '1.1'}), "
        f"p95 {_q(chi, 95):.3f} (target <= 1.5)"
    )
    if not blind:
        print(
            f"held-out localisation error / CRB, catalogue-only: median {_q(ratio, 50):.2f} (target <= 1.3), "
            f"p95 {_q(ratio, 95):.2f} (target <= 2) over {len(ratio)} scenarios"
        )
    print(
        f"time per 14,400 frames: median {_q(secs, 50):.1f} s, p95 {_q(secs, 95):.1f} s, max {max(secs):.1f} s "
        f"(target: median <= 30 s)"
    )
    by_rig = defaultdict(list)
    for r in rows:
        by_rig[r["rig"]].append(r)
    for rig, rr in sorted(by_rig.items()):
        c = Counter()
        for r in rr:
            c.update(tp=len(r["tp"]), fp=len(r["fp"]), fn=len(r["fn"]))
        ch = [r["chi2_after"] for r in rr if r["outside"] is None]
        print(
            f"  {rig:<16} {len(rr):>3} scenarios: F1 {_prf(c['tp'], c['fp'], c['fn'])[2]:.3f}, "
            f"chi2/dof after median {_q(ch, 50):.3f}"
        )
    return {
        "precision": p,
        "recall": rc,
        "f1": f1,
        "per_effect": {k: dict(v) for k, v in per.items()},
        "chi2_after_median": _q(chi, 50),
        "chi2_after_p95": _q(chi, 95),
        "loc_ratio_median": _q(ratio, 50),
        "loc_ratio_p95": _q(ratio, 95),
        "seconds_median": _q(secs, 50),
        "unexplained_ok": un_ok,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", type=int, default=210)
    ap.add_argument("--quick", action="store_true", help="20 scenarios")
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--blind", action="store_true", help="no reference poses in the files")
    ap.add_argument("--json", help="write the rows and figures here")
    ap.add_argument("--rows", help="append each scenario's row here as a JSON line when it completes")
    ap.add_argument("--summarize", help="print the figures of the rows in this JSON-lines file and stop")
    a = ap.parse_args()
    if a.summarize:
        rows = [json.loads(line) for line in Path(a.summarize).read_text().splitlines() if line.strip()]
        summary(rows, a.blind)
        return
    n = 20 if a.quick else a.scenarios
    _, missing = catalogue_pool(True)
    if missing:
        print(f"not drawn (no catalogue term in magrs yet): {', '.join(missing)}")
    seeds = list(range(a.first_seed, a.first_seed + n))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        jobs = [(s, a.blind, tmp) for s in seeds]
        if a.jobs > 1:
            os.environ.setdefault("RAYON_NUM_THREADS", "1")
            with ProcessPoolExecutor(a.jobs) as ex:
                it = ex.map(run_one, jobs)
                rows = _collect(it, a.rows)
        else:
            rows = _collect(map(run_one, jobs), a.rows)
    figures = summary(rows, a.blind)
    if a.json:
        Path(a.json).write_text(json.dumps({"rows": rows, "figures": figures}, indent=1, default=float))


def _collect(it: Any, stream: Optional[str] = None) -> list[dict[str, Any]]:
    rows = []
    for r in it:
        rows.append(r)
        if stream:  # one JSON line per scenario as it completes (a long run can be summarised part-way)
            with open(stream, "a") as f:
                f.write(json.dumps(r, default=float) + "\n")
        print(
            f"seed {r['seed']:3d} {r['rig']:<15} {'moving' if r['dynamic'] else 'static'} "
            f"{(r['outside'] or ''):<24} chi2/dof {r['chi2_before']:11.1f} -> {r['chi2_after']:8.2f} "
            f"fp {','.join(r['fp']) or '-'} fn {','.join(r['fn']) or '-'} unexpl ok {r['unexplained_ok']} "
            f"loc/CRB {r['loc_ratio'] if r['loc_ratio'] is None else round(r['loc_ratio'], 2)} "
            f"{r['seconds_per_14400']:.1f} s",
            flush=True,
        )
    return rows


if __name__ == "__main__":
    main()
