"""Diagnosis: locate the mismatch between a recording and the nominal model,
name the physics that was left out, model it, show the fit improve, and say
honestly what stays unexplained.

    report = magrs.diagnose.diagnose(magrs.read_recording("rec.h5"))
    report.write("out/")      # report.json (FORMAT.md section 3), report.html, model.json

Method (everything judged against the measured noise floor):

1. **Noise floor** per sensor and axis: the pooled standard deviation of the
   repeats of each static configuration (``/frames/config``), else of the
   background block, else the rig's nominal noise (flagged as assumed).
2. **Reduction**: repeats are averaged per configuration (sufficient for a
   static model with Gaussian noise); a configuration mean has sigma
   ``σ/√n``. Clipped readings (at ``±range_uT``, or at a lower common clip
   level found in the data) and missing ones are left out and reported.
3. **Locate**: residuals (measured − nominal) in noise sigmas per sensor and
   axis (a map of the array), by height band, distance band, orientation and
   time; the exponent of the fall-off of |residual| with distance (r⁰:
   ambient field or offsets; r⁻³: strength or gain; r⁻⁵ and steeper: finite
   magnet size); sign-inverted, dead, stuck and swapped axes by correlation
   with the nominal prediction.
4. **Explain**: forward selection over the catalogue with the Rust LM
   (``magrs._core.calibrate``), the reference poses held fixed. Each round
   screens every candidate by one Gauss–Newton step from the current model
   (its Jacobian by ``magrs._core.model_jacobian``), fits the best one jointly
   with all accepted effects, and accepts it only if ΔBIC = Δχ² − k ln M
   exceeds ``bic_min``, it improves held-out configurations (K folds grouped
   by configuration, each refit by one Gauss–Newton step from the full fit),
   its parameters are physically plausible, and its improvement is not a
   partial fit concentrated at a few sensors that stay inconsistent with
   noise. Faulty axes are looked for again each round. Selection stops when
   χ²/dof reaches ``chi2_target`` or no candidate passes; a final pass
   replaces costly terms by cheaper equivalents and drops redundant ones.
   Structurally confounded pairs (a uniform background vs a common sensor
   offset, a common gain vs the moment, a common sensor shift vs the array
   translation) are reported as ``confounded``.

   **Blind** (no reference poses): every configuration's pose is an unknown
   fitted jointly with the parameters (``calibrate(..., fit_poses=True)``: LM
   with the 5x5 pose blocks eliminated by a Schur complement), candidates are
   screened with the poses profiled out of their Jacobian
   (``model_jacobian(..., profile_poses=True)``), χ²/dof counts the pose
   unknowns, and the report's ``gauge`` says what the data cannot fix.
5. **Unexplained**: sensors whose residual stays significant (per-sensor
   χ²/dof beyond a 5σ band) are reported with where in the workspace the
   residual lives and how large it is; no catalogue name is forced onto it.
6. **Improvement**: RMS and χ²/dof before and after; held-out localisation
   error before (nominal dipole) and after (calibrated model, in the
   reference frame) on configurations left out of the fit.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional, Union

import numpy as np

from .. import _core
from ..errors import MagrsError
from ..io import Recording
from ..physics.model import CalibratedModel
from ..solve.calibrated import localize_calibrated
from ..solve.localization import localize, pose_errors
from ..rig import Rig

PathLike = Union[str, Path]

CONFOUNDED_PAIRS = (
    ("background_field", "sensor_offset"),
    ("field_gradient", "sensor_offset"),
    ("sensor_gain", "moment_scale"),
    ("sensor_position", "array_pose"),
)
"""Pairs of catalogue effects the data cannot tell apart (in part)."""

SIMPLER = (
    (("background_field",), "sensor_offset"),
    (("field_gradient",), "sensor_offset"),
    (("background_field", "field_gradient"), "sensor_offset"),
    (("moment_scale",), "sensor_gain"),
    # blind: scaling the whole layout (sensors and poses) by s is a moment scale of s^-3
    (("moment_scale",), "sensor_position"),
)
"""(cheap, costly): after selection the cheap effect replaces the costly one
when it explains the data as well by BIC (a background seen through sensor
gains looks like per-sensor offsets to a greedy search)."""


# ------------------------------------------------------------------ candidates
@dataclass
class Candidate:
    """A catalogue effect as a fittable term: its neutral parameters in the
    fitting representation and its free parameters (JSON pointer suffix, step)."""

    name: str
    params: dict[str, Any]
    free: list[tuple[str, float]]
    needs_reference: bool = False
    needs_time: bool = False
    needs_motion: bool = False


def candidates(rig: Rig, *, reference: bool, dynamic: bool, time_span_s: float) -> list[Candidate]:
    n = rig.n_sensors
    out = [
        Candidate("background_field", {"field_uT": [0.0, 0.0, 0.0]}, [(f"field_uT/{a}", 1e-2) for a in range(3)]),
        Candidate(
            "field_gradient",
            {"components_uT_per_mm": [0.0] * 5},
            [(f"components_uT_per_mm/{a}", 1e-4) for a in range(5)],
        ),
        Candidate(
            "sensor_offset",
            {"offset_uT": np.zeros((n, 3)).tolist()},
            [(f"offset_uT/{i}/{a}", 1e-2) for i in range(n) for a in range(3)],
        ),
        Candidate(
            "sensor_gain",
            {"gain": np.ones((n, 3)).tolist()},
            [(f"gain/{i}/{a}", 1e-5) for i in range(n) for a in range(3)],
        ),
        Candidate(
            "sensor_misalignment",
            {"rotation_deg": np.zeros((n, 3)).tolist()},
            [(f"rotation_deg/{i}/{a}", 1e-3) for i in range(n) for a in range(3)],
        ),
        Candidate(
            "sensor_position",
            {"delta_mm": np.zeros((n, 3)).tolist()},
            [(f"delta_mm/{i}/{a}", 1e-3) for i in range(n) for a in range(3)],
        ),
        Candidate("moment_scale", {"scale": 1.0}, [("scale", 1e-6)]),
        Candidate(
            "soft_iron_image",
            {"plane_z_mm": -10.0, "strength": 0.02},
            [("plane_z_mm", 1e-3), ("strength", 1e-5)],
        ),
        Candidate(
            "array_pose",
            {"rotation_deg": [0.0] * 3, "translation_mm": [0.0] * 3},
            [(f"rotation_deg/{a}", 1e-3) for a in range(3)] + [(f"translation_mm/{a}", 1e-3) for a in range(3)],
            needs_reference=True,
        ),
        Candidate(
            "magnetization_tilt",
            {"rotation_deg": [0.0, 0.0, 0.0]},
            [(f"rotation_deg/{a}", 1e-3) for a in range(2)],
            needs_reference=True,
        ),
        Candidate("marker_offset", {"offset_mm": [0.0] * 3}, [(f"offset_mm/{a}", 1e-3) for a in range(3)], True),
        Candidate(
            "offset_drift",
            {"rate_uT_per_s": [0.0] * 3},
            [(f"rate_uT_per_s/{a}", 1e-4) for a in range(3)],
            needs_time=True,
        ),
        Candidate("time_lag", {"lag_s": 0.0}, [("lag_s", 1e-5)], needs_reference=True, needs_motion=True),
    ]
    m = rig.magnet
    if m.shape != "dipole":
        out.append(
            Candidate(
                "finite_magnet_size",
                {
                    "shape": m.shape,
                    "inner_radius_mm": m.inner_radius_mm if m.shape == "ring" else 0.0,
                    "outer_radius_mm": m.outer_radius_mm,
                    "length_mm": m.length_mm,
                    "model": "exact",
                },
                [],
            )
        )
    keep = []
    for c in out:
        if c.needs_reference and not reference:
            continue
        if c.needs_motion and not dynamic:
            continue
        if c.needs_time and time_span_s < 1.0:
            continue
        keep.append(c)
    return keep


def _rotation(rv_deg: Any) -> np.ndarray:
    """Rotation matrix of a rotation vector in degrees."""
    from ..physics.effects import _rotation as rotation_rad

    return rotation_rad(np.radians(np.asarray(rv_deg, dtype=float)))


def report_params(name: str, p: dict[str, Any]) -> dict[str, Any]:
    """Fitting representation -> FORMAT.md section 3 parameters."""
    if name == "field_gradient" and "components_uT_per_mm" in p:
        xx, yy, xy, xz, yz = p["components_uT_per_mm"]
        return {"gradient_uT_per_mm": [[xx, xy, xz], [xy, yy, yz], [xz, yz, -xx - yy]]}
    if name == "sensor_misalignment" and "rotation_deg" in p:
        return {"matrix": [_rotation(rv).tolist() for rv in p["rotation_deg"]]}
    if name == "magnetization_tilt" and "rotation_deg" in p:
        rv = np.asarray(p["rotation_deg"], dtype=float)
        t = float(np.linalg.norm(rv))
        return {"tilt_deg": t, "axis": (rv / t).tolist() if t > 0 else [1.0, 0.0, 0.0]}
    return dict(p)


def plausibility(name: str, p: dict[str, Any], rig: Rig) -> Optional[str]:
    """A reason why fitted parameters are not physical, or None."""
    a = {k: np.asarray(v, dtype=float) for k, v in p.items() if k not in ("shape", "model", "kind")}
    checks: dict[str, Callable[[], Optional[str]]] = {
        "background_field": lambda: "larger than 1000 uT" if np.linalg.norm(a["field_uT"]) > 1000 else None,
        "sensor_gain": lambda: "gain outside [0.5, 2]" if np.any((a["gain"] < 0.5) | (a["gain"] > 2.0)) else None,
        "moment_scale": lambda: "scale outside [0.5, 2]" if not 0.5 <= float(a["scale"]) <= 2.0 else None,
        "sensor_misalignment": lambda: (
            "axis rotation above 15 deg" if np.any(np.linalg.norm(a["rotation_deg"], axis=1) > 15) else None
        ),
        "sensor_position": lambda: (
            "sensor moved by more than 10 mm" if np.any(np.linalg.norm(a["delta_mm"], axis=1) > 10) else None
        ),
        "array_pose": lambda: (
            "rotation above 15 deg or shift above 30 mm"
            if np.linalg.norm(a["rotation_deg"]) > 15 or np.linalg.norm(a["translation_mm"]) > 30
            else None
        ),
        "magnetization_tilt": lambda: "tilt above 20 deg" if np.linalg.norm(a["rotation_deg"]) > 20 else None,
        "marker_offset": lambda: "offset above 30 mm" if np.linalg.norm(a["offset_mm"]) > 30 else None,
        "soft_iron_image": lambda: (
            "image strength outside [0, 1) or plane above the array"
            if not (0 <= float(a["strength"]) < 1 and float(a["plane_z_mm"]) < 0)
            else None
        ),
        "time_lag": lambda: "lag above 1 s" if abs(float(a["lag_s"])) > 1.0 else None,
    }
    f = checks.get(name)
    return f() if f else None


# ------------------------------------------------------------------ data
@dataclass
class _Data:
    rig: Rig
    poses: np.ndarray  # (G, 6) reference pose per group
    t: np.ndarray  # (G,) mean time
    mean: np.ndarray  # (G, N, 3) group means (NaN where masked)
    w: np.ndarray  # (G, N, 3) weights sqrt(n)/sigma, 0 where masked
    sigma: np.ndarray  # (N, 3) noise floor per reading
    n_rep: np.ndarray  # (G,)
    noise_source: str
    clip_uT: Optional[float]
    n_clipped: int
    group_of_frame: np.ndarray  # (T,) group index of each frame
    dynamic: bool
    time_span_s: float


def _clip_level(b: np.ndarray, rig: Rig) -> tuple[Optional[float], np.ndarray]:
    """The clip level of the readings and the mask of clipped readings."""
    finite = np.isfinite(b)
    ab = np.where(finite, np.abs(b), 0.0)
    rng = rig.sensor.range_uT
    top = float(ab.max()) if ab.size else 0.0
    tol = max(rig.sensor.lsb_uT, 1e-9) * 0.51
    level = None
    if top >= rng * (1 - 1e-9):
        level = rng
    elif top > 0:
        at_top = ab >= top - tol
        if at_top.sum() >= 10:  # many readings pinned at one level: a clip
            level = top
    if level is None:
        return None, np.zeros(b.shape, dtype=bool)
    return level, ab >= level - tol


def _prepare(rec: Recording, rig: Rig, max_groups: int) -> _Data:
    b = rec.B
    if rec.pose is None:
        raise MagrsError("diagnose: the recording has no reference poses (/frames/pose); use blind=True")
    known = ~np.any(np.isnan(rec.pose), axis=1)
    clip, clipped = _clip_level(b, rig)
    if rec.config is not None:
        ids, inv = np.unique(rec.config, return_inverse=True)
    else:
        ids, inv = np.arange(len(b)), np.arange(len(b))
    g = len(ids)
    n = rig.n_sensors
    valid = np.isfinite(b) & ~clipped & known[:, None, None]
    bz = np.where(valid, b, 0.0)
    cnt = np.zeros((g, n, 3))
    s1 = np.zeros((g, n, 3))
    s2 = np.zeros((g, n, 3))
    np.add.at(cnt, inv, valid.astype(float))
    np.add.at(s1, inv, bz)
    np.add.at(s2, inv, bz * bz)
    any_clipped = np.zeros((g, n, 3), dtype=bool)
    np.logical_or.at(any_clipped, inv, clipped)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = s1 / cnt
        var = (s2 - cnt * mean**2) / (cnt - 1)
    rep = np.bincount(inv, minlength=g)
    pooled_ok = (cnt >= 2) & ~any_clipped
    if pooled_ok.sum(axis=0).min() >= 3:
        dof = np.where(pooled_ok, cnt - 1, 0).sum(axis=0)
        sigma = np.sqrt(np.where(pooled_ok, var * (cnt - 1), 0).sum(axis=0) / np.maximum(dof, 1))
        source = "repeats of static configurations"
    elif rec.background is not None and len(rec.background) >= 3:
        sigma = np.nanstd(rec.background, axis=0, ddof=1)
        source = "background block"
    else:
        sigma = np.full((n, 3), rig.sensor.noise_uT)
        source = "assumed (the rig's nominal noise)"
    floor = max(rig.sensor.lsb_uT / math.sqrt(12.0), 1e-6)
    sigma = np.where(np.isfinite(sigma), np.maximum(sigma, floor), rig.sensor.noise_uT)
    ok = (cnt > 0) & ~any_clipped
    w = np.where(ok, np.sqrt(cnt) / sigma[None], 0.0)
    mean = np.where(ok, mean, np.nan)
    first = np.zeros(g, dtype=int)
    first[inv[::-1]] = np.arange(len(inv))[::-1]
    poses = rec.pose[first]
    tg = np.bincount(inv, weights=rec.t, minlength=g) / np.maximum(rep, 1)
    keep = np.flatnonzero(known[first])
    if len(keep) > max_groups:
        keep = keep[np.linspace(0, len(keep) - 1, max_groups).astype(int)]
    order = keep[np.argsort(tg[keep], kind="stable")]
    step = np.linalg.norm(np.diff(rec.pose[known][:, :3], axis=0), axis=1) if known.sum() > 1 else np.zeros(1)
    dynamic = rec.config is None and float(np.median(step)) > 1e-3
    return _Data(
        rig=rig,
        poses=poses[order],
        t=tg[order],
        mean=mean[order],
        w=w[order],
        sigma=sigma,
        n_rep=rep[order],
        noise_source=source,
        clip_uT=clip,
        n_clipped=int(clipped.sum()),
        group_of_frame=inv,
        dynamic=dynamic,
        time_span_s=float(rec.t.max() - rec.t.min()) if len(rec.t) else 0.0,
    )


# ------------------------------------------------------------------ model state
@dataclass
class _Effect:
    name: str
    params: dict[str, Any]
    free: list[tuple[str, float]]
    evidence: dict[str, float] = field(default_factory=dict)
    sensors: list[int] = field(default_factory=list)
    fixed: bool = False  # discrete terms (faults, saturation) have no free parameters


class _Model:
    def __init__(self, rig: Rig, nominal: str, data: _Data) -> None:
        self.rig = rig
        self.nominal = nominal
        self.data = data
        self.effects: list[_Effect] = []
        # blind mode: the poses are unknowns too (fitted jointly, profiled out of screening Jacobians)
        self.free_poses = False

    def spec(self, effects: Optional[list[_Effect]] = None) -> dict[str, Any]:
        from ..physics.effects import model_spec

        d = model_spec(self.rig, self.nominal, [])
        d["effects"] = [
            {"name": e.name, "params": {k: v for k, v in e.params.items() if not k.startswith("_")}}
            for e in (self.effects if effects is None else effects)
        ]
        return d

    def paths(self, effects: list[_Effect], only: Optional[int] = None) -> tuple[list[str], list[float]]:
        p, s = [], []
        for k, e in enumerate(effects):
            if only is not None and k != only:
                continue
            for sub, step in e.free:
                p.append(f"/effects/{k}/params/{sub}")
                s.append(step)
        return p, s

    def _args(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        d = self.data
        return d.poses, d.t, np.nan_to_num(d.mean), d.w

    def predict(self, effects: Optional[list[_Effect]] = None) -> np.ndarray:
        return _core.simulate_model(json.dumps(self.spec(effects)), self.data.poses, self.data.t)

    def chi2(self, effects: Optional[list[_Effect]] = None, rows: Optional[np.ndarray] = None) -> float:
        r = self.wres(effects)
        if rows is not None:
            r = r[rows]
        return float(np.sum(r * r))

    def wres(self, effects: Optional[list[_Effect]] = None) -> np.ndarray:
        pred = self.predict(effects)
        return np.where(self.data.w > 0, (pred - np.nan_to_num(self.data.mean)) * self.data.w, 0.0)

    def jacobian(self, effects: list[_Effect], only: Optional[int] = None) -> tuple[np.ndarray, np.ndarray]:
        """Weighted residuals and Jacobian; in blind mode with the poses profiled out."""
        paths, steps = self.paths(effects, only)
        return _core.model_jacobian(
            json.dumps(self.spec(effects)), paths, steps, *self._args(), profile_poses=self.free_poses
        )

    def fit(
        self, effects: list[_Effect], max_iterations: int = 30
    ) -> tuple[float, np.ndarray, np.ndarray, Optional[np.ndarray]]:
        """Joint fit of all free parameters (and, in blind mode, of every
        configuration's pose); updates ``effects`` in place. Returns chi2, the
        parameter vector, the information matrix (JᵀJ, or its Schur complement
        in blind mode) and the fitted poses (None unless blind)."""
        paths, steps = self.paths(effects)
        spec = self.spec(effects)
        if not paths:
            return self.chi2(effects), np.zeros(0), np.zeros((0, 0)), None
        out = _core.calibrate(
            json.dumps(spec),
            paths,
            steps,
            *self._args(),
            max_iterations=max_iterations,
            fit_poses=self.free_poses,
        )
        theta = np.asarray(out["theta"])
        _set_params(effects, paths, theta)
        return float(out["chi2"]), theta, np.asarray(out["jtj"]), out.get("poses")

    def at_poses(self, poses: Optional[np.ndarray]) -> _Model:
        """The same model over the same data at other poses (None: unchanged)."""
        if poses is None:
            return self
        m = _Model(self.rig, self.nominal, dataclasses.replace(self.data, poses=np.asarray(poses)))
        m.free_poses = self.free_poses
        return m


def _set_params(effects: list[_Effect], paths: list[str], theta: np.ndarray) -> None:
    for p, x in zip(paths, theta):
        parts = p.strip("/").split("/")
        k = int(parts[1])
        node: Any = effects[k].params
        keys = parts[3:]
        for key in keys[:-1]:
            node = node[int(key)] if isinstance(node, list) else node[key]
        last = keys[-1]
        if isinstance(node, list):
            node[int(last)] = float(x)
        else:
            node[last] = float(x)


def _set_uncertainties(effects: list[_Effect], jtj: np.ndarray) -> None:
    """1-sigma uncertainties of every free parameter from the information
    matrix of a joint fit (pseudo-inverse: confounded directions come out large)."""
    k = sum(len(e.free) for e in effects)
    sd = np.full(k, np.nan)
    if jtj.shape == (k, k) and k:
        try:
            sd = np.sqrt(np.clip(np.diag(np.linalg.pinv(jtj)), 0, None))
        except np.linalg.LinAlgError:
            pass
    i = 0
    for e in effects:
        if e.free:
            e.params["_uncertainty"] = sd[i : i + len(e.free)].tolist()
            i += len(e.free)


def _copy_effects(effects: list[_Effect]) -> list[_Effect]:
    return [
        _Effect(e.name, json.loads(json.dumps(e.params)), list(e.free), dict(e.evidence), list(e.sensors), e.fixed)
        for e in effects
    ]


# ------------------------------------------------------------------ locate
def _locate(data: _Data, pred: np.ndarray) -> dict[str, Any]:
    rig = data.rig
    r = data.mean - pred  # (G, N, 3)
    ok = data.w > 0
    z = np.where(ok, r * data.w, 0.0)
    cnt = np.maximum(ok.sum(axis=0), 1)
    map_sigma = np.sqrt((z * z).sum(axis=0) / cnt)  # (N, 3)
    rel = data.poses[:, None, :3] - rig.sensor_positions[None]
    dist = np.linalg.norm(rel, axis=2)  # (G, N)
    mag = np.sqrt(np.nansum(np.where(ok, r, 0.0) ** 2, axis=2))
    inv_w2 = np.divide(1.0, data.w**2, out=np.zeros_like(data.w), where=data.w > 0)
    sig = np.sqrt(inv_w2.sum(axis=2))
    signif = (mag > 5 * sig) & ok.all(axis=2)
    exponent = float("nan")
    if signif.sum() > 20:
        x, y = np.log(dist[signif]), np.log(mag[signif])
        exponent = float(np.polyfit(x, y, 1)[0])
    if not np.isfinite(exponent):
        falloff = "no significant residual"
    elif exponent > -1.5:
        falloff = "about r^0: an ambient field or sensor offsets"
    elif exponent > -4.0:
        falloff = "about r^-3: the magnet strength or sensor gains"
    else:
        falloff = "r^-5 or steeper: the near field of the magnet body (finite size)"
    edges = np.percentile(dist, [0, 25, 50, 75, 100])
    bands = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (dist >= lo) & (dist <= hi)
        zz = z.transpose(2, 0, 1)[:, m]
        bands.append({"from_mm": float(lo), "to_mm": float(hi), "rms_sigma": float(np.sqrt(np.mean(zz**2)))})
    heights = []
    zs = data.poses[:, 2]
    for lo in np.arange(np.floor(zs.min() / 20) * 20, zs.max() + 1e-9, 20.0):
        m = (zs >= lo) & (zs < lo + 20)
        if m.any():
            heights.append(
                {"z_from_mm": float(lo), "z_to_mm": float(lo + 20), "rms_sigma": float(np.sqrt(np.mean(z[m] ** 2)))}
            )
    tilt = np.degrees(np.arccos(np.clip(np.abs(data.poses[:, 5]), 0, 1)))
    orient = []
    for lo in (0, 20, 40, 60, 90):
        m = (tilt >= lo) & (tilt < lo + 20 if lo < 60 else tilt <= 90)
        if m.any():
            orient.append({"tilt_from_deg": lo, "rms_sigma": float(np.sqrt(np.mean(z[m] ** 2)))})
    chunks = np.array_split(np.arange(len(z)), min(10, len(z)))
    over_time = [
        {"t_s": float(data.t[c].mean()), "rms_sigma": float(np.sqrt(np.mean(z[c] ** 2)))} for c in chunks if len(c)
    ]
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
        "distance_bands": bands,
        "height_bands": heights,
        "orientation_bands": orient,
        "over_time": over_time,
        "clipped_readings": data.n_clipped,
        "summary": words,
        "_dist": dist,
        "_mag": mag,
        "_signif": signif,
    }


def _faults(data: _Data, pred: np.ndarray) -> list[_Effect]:
    """Dead, stuck, sign-flipped and swapped axes, by their correlation with
    the nominal prediction across configurations."""
    out: list[_Effect] = []
    n = data.rig.n_sensors
    swapped: set[tuple[int, int]] = set()
    for i in range(n):
        for a in range(3):
            ok = data.w[:, i, a] > 0
            if ok.sum() < 10:
                continue
            x = data.mean[ok, i, a]
            y = pred[ok, i, a]
            s_mean = 1.0 / np.median(data.w[ok, i, a])
            sy = float(np.std(y))
            if sy < 20 * s_mean:
                continue
            sx = float(np.std(x))
            c = float(np.corrcoef(x, y)[0, 1]) if sx > 0 else 0.0
            if sx < 0.05 * sy:
                v = float(np.mean(x))
                kind = "dead" if abs(v) < 3 * data.sigma[i, a] else "stuck"
                p: dict[str, Any] = {"sensor": i, "axis": a, "kind": kind}
                if kind == "stuck":
                    p["value_uT"] = v
                out.append(_Effect("faulty_sensor", p, [], sensors=[i], fixed=True))
            elif c < -0.8:
                out.append(
                    _Effect("faulty_sensor", {"sensor": i, "axis": a, "kind": "sign_flip"}, [], sensors=[i], fixed=True)
                )
            elif c < 0.8:
                for b in range(3):
                    if b == a or (i, min(a, b) * 3 + max(a, b)) in swapped:
                        continue
                    yb = pred[ok, i, b]
                    # a candidate only: the chi2 test decides (blind poses can blur the correlation)
                    if np.std(yb) > 0 and np.corrcoef(x, yb)[0, 1] > max(0.6, c + 0.25):
                        swapped.add((i, min(a, b) * 3 + max(a, b)))
                        out.append(
                            _Effect(
                                "faulty_sensor",
                                {"sensor": i, "axis": a, "kind": "swap", "with_axis": b},
                                [],
                                sensors=[i],
                                fixed=True,
                            )
                        )
    return out


# ------------------------------------------------------------------ report
@dataclass
class Diagnosis:
    """The outcome of :func:`diagnose`; :meth:`to_json` is FORMAT.md section 3."""

    noise_floor_uT: float
    before: dict[str, float]
    after: dict[str, float]
    effects: list[dict[str, Any]]
    confounded: list[list[str]]
    unexplained: dict[str, Any]
    localization: Optional[dict[str, Any]]
    locate: dict[str, Any]
    rejected: list[dict[str, Any]]
    model: CalibratedModel
    mode: str
    noise_source: str
    figures: dict[str, Any] = field(default_factory=dict, repr=False)
    #: What the data cannot fix (blind mode): directions along which the poses absorb a parameter.
    gauge: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "format": "magrs-diagnosis",
            "version": 1,
            "noise_floor_uT": self.noise_floor_uT,
            "before": self.before,
            "after": self.after,
            "effects": self.effects,
            "confounded": self.confounded,
            "unexplained": self.unexplained,
        }
        if self.localization is not None:
            d["localization"] = self.localization
        # extensions (optional, v1 readers ignore them)
        d["mode"] = self.mode
        d["noise_source"] = self.noise_source
        d["locate"] = {k: v for k, v in self.locate.items() if not k.startswith("_")}
        d["rejected"] = self.rejected
        if self.gauge:
            d["gauge"] = self.gauge
        return d

    def write(self, out_dir: PathLike) -> dict[str, Path]:
        """Write ``report.json``, ``model.json`` and ``report.html`` into ``out_dir``."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        paths = {"report": out / "report.json", "model": out / "model.json", "html": out / "report.html"}
        paths["report"].write_text(json.dumps(_jsonable(self.to_json()), indent=2))
        self.model.save(paths["model"])
        from .report import html_report

        paths["html"].write_text(html_report(self))
        return paths


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


# ------------------------------------------------------------------ selection
def _gn_step(r: np.ndarray, j: np.ndarray) -> np.ndarray:
    """The (barely damped) Gauss-Newton step that minimises |r + J d|²."""
    p = j.shape[1]
    a = j.T @ j
    lam = 1e-9 * max(np.trace(a) / max(p, 1), 1e-300)
    return np.asarray(-np.linalg.solve(a + lam * np.eye(p), j.T @ r))


def _gn_heldout(r: np.ndarray, j: np.ndarray, rows_group: np.ndarray, folds: list[np.ndarray]) -> float:
    """Held-out chi2 summed over folds, each fold refit by one Gauss-Newton step
    from the full-data solution on the other folds' rows."""
    total = 0.0
    p = j.shape[1]
    for f in folds:
        te = np.isin(rows_group, f)
        tr = ~te
        if p:
            res = r[te] + j[te] @ _gn_step(r[tr], j[tr])
        else:
            res = r[te]
        total += float(res @ res)
    return total


def diagnose(
    rec: Recording,
    *,
    rig: Optional[Rig] = None,
    nominal: str = "dipole",
    sim: Optional[np.ndarray] = None,
    blind: bool = False,
    bic_min: float = 25.0,
    chi2_target: float = 1.15,
    max_effects: int = 8,
    folds: int = 4,
    holdout_fraction: float = 0.2,
    max_groups: int = 2000,
    progress: Optional[Callable[[str], None]] = None,
    _blind_pass: bool = False,
) -> Diagnosis:
    """Diagnose a recording against the nominal model (see the module docs).

    Parameters
    ----------
    rec : Recording
        With reference poses (``/frames/pose``), or ``blind=True``.
    rig : Rig, optional
        Nominal rig (default: the one in the recording).
    nominal : str
        Nominal source model the user simulates with (``"dipole"``).
    sim : ndarray (T, N, 3), optional
        The user's own simulated readings at the recording's poses; used for
        the "before" figures and the localisation of the mismatch.
    blind : bool
        No reference poses: poses are first estimated by the nominal
        localiser (with a background) and then held fixed; frame effects
        (array pose, marker offset, tilt, time lag) are then not testable.
    bic_min, chi2_target, max_effects, folds : selection settings.
    max_groups : int
        Configurations (or frames of a dynamic recording) used at most,
        evenly spread; blind mode uses at most ``BLIND_MAX_GROUPS``.
    holdout_fraction : float
        Share of configurations kept out of the fit to measure localisation
        before and after.
    """
    say = progress or (lambda s: None)
    rig = rig or rec.rig
    if rig.n_sensors != rec.rig.n_sensors:
        raise MagrsError(f"rig: {rig.n_sensors} sensors but the recording has {rec.rig.n_sensors}")
    mode = "supervised (reference poses held fixed)"
    if (blind or rec.pose is None) and not _blind_pass:
        return _diagnose_blind(
            rec,
            rig,
            nominal=nominal,
            sim=sim,
            bic_min=bic_min,
            chi2_target=chi2_target,
            max_effects=max_effects,
            folds=folds,
            max_groups=max_groups,
            say=say,
        )
    if _blind_pass:
        mode = "blind (no reference poses: every configuration's pose fitted jointly with the effects)"
        blind = True
    data_all = _prepare(rec, rig, max_groups)
    g_all = len(data_all.poses)
    rng = np.random.default_rng(0)
    perm = rng.permutation(g_all)
    n_hold = round(holdout_fraction * g_all) if g_all >= 20 and not blind else 0
    hold, fit_idx = np.sort(perm[:n_hold]), np.sort(perm[n_hold:])

    def subset(d: _Data, idx: np.ndarray) -> _Data:
        return _Data(
            d.rig,
            d.poses[idx],
            d.t[idx],
            d.mean[idx],
            d.w[idx],
            d.sigma,
            d.n_rep[idx],
            d.noise_source,
            d.clip_uT,
            d.n_clipped,
            d.group_of_frame,
            d.dynamic,
            d.time_span_s,
        )

    data = subset(data_all, fit_idx)
    model = _Model(rig, nominal, data)
    model.free_poses = blind
    if blind:
        # the starting poses came with a per-configuration background: refine them for the nominal model
        # alone, so that "before" is the nominal model at its best poses and no effect is credited for it
        refined = _core.localize_model(
            json.dumps(model.spec([])), np.nan_to_num(data.mean), data.w, data.poses, data.t, init_in_array_frame=False
        )["pose"]
        if model.at_poses(refined).chi2([]) < model.chi2([]):
            model = model.at_poses(refined)
            data = model.data
    n_res = int((data.w > 0).sum())
    # blind: 5 pose unknowns per configuration are fitted too and use up degrees of freedom
    n_nuis = 5 * len(data.poses) if blind else 0

    def dof(n_par: int) -> int:
        return max(n_res - n_par - n_nuis, 1)

    ln_m = math.log(max(n_res, 2))
    nominal_pred = model.predict([])
    if sim is not None:
        s = np.asarray(sim, dtype=float)
        if s.shape != rec.B.shape:
            raise MagrsError(f"sim: expected shape {rec.B.shape} like the recording, got {s.shape}")
        gs = np.zeros((g_all, rig.n_sensors, 3))
        np.add.at(gs, data_all.group_of_frame, s)
        gs /= np.maximum(np.bincount(data_all.group_of_frame, minlength=g_all), 1)[:, None, None]
        before_pred = gs[fit_idx]
    else:
        before_pred = nominal_pred
    say("locating the mismatch")
    loc = _locate(data, before_pred)
    chi2_0 = float(np.sum(np.where(data.w > 0, ((nominal_pred - np.nan_to_num(data.mean)) * data.w) ** 2, 0.0)))

    def stats(chi2: float, n_par: int, pred: np.ndarray) -> dict[str, float]:
        ok = data.w > 0
        rms = float(np.sqrt(np.mean((pred - data.mean)[ok] ** 2)))
        return {"rms_uT": rms, "chi2_per_dof": chi2 / dof(n_par)}

    before = stats(chi2_0, 0, nominal_pred)
    rejected: list[dict[str, Any]] = []
    accepted: list[_Effect] = []
    # discrete terms first: saturation (reported) and faulty axes
    if data.clip_uT is not None and data.n_clipped:
        accepted.append(
            _Effect(
                "saturation",
                {"range_uT": data.clip_uT, "sensors": []},
                [],
                fixed=True,
                evidence={"clipped_readings": float(data.n_clipped)},
            )
        )
    chi2_cur = model.chi2(accepted) if accepted else chi2_0  # the saturation term changes the baseline
    for f in _faults(data, nominal_pred):
        c2 = model.chi2(accepted + [f])
        gain = chi2_cur - c2
        if gain - ln_m > bic_min:
            f.evidence = {"delta_bic": gain - ln_m, "rms_drop_uT": 0.0}
            accepted.append(f)
            chi2_cur = c2
    n_par = 0
    rows_group = np.repeat(np.arange(len(data.poses)), rig.n_sensors * 3)
    fold_ids = [np.sort(f) for f in np.array_split(np.random.default_rng(1).permutation(len(data.poses)), folds)]
    pool = candidates(rig, reference=not blind, dynamic=data.dynamic, time_span_s=data.time_span_s)
    if nominal != "dipole":
        pool = [c for c in pool if c.name != "finite_magnet_size"]
    tried: set[str] = set()
    for _round in range(max_effects):
        if _round:
            # a faulty axis hides behind a poor prediction: look again with the model as fitted so far
            have = {(e.params["sensor"], e.params["axis"]) for e in accepted if e.name == "faulty_sensor"}
            for f in _faults(data, model.predict(accepted)):
                if (f.params["sensor"], f.params["axis"]) in have:
                    continue
                c2 = model.chi2(accepted + [f])
                if chi2_cur - c2 - ln_m > bic_min:
                    f.evidence = {"delta_bic": chi2_cur - c2 - ln_m, "rms_drop_uT": 0.0}
                    accepted.append(f)
                    chi2_cur = c2
                    have.add((f.params["sensor"], f.params["axis"]))
                    say(f"  accepted faulty_sensor {f.params}")
        if chi2_cur / dof(n_par) <= chi2_target:
            break
        say(f"round {_round + 1}: chi2/dof {chi2_cur / dof(n_par):.2f}, screening {len(pool)} candidates")
        scores = []
        for c in pool:
            if c.name in tried:
                continue
            trial = _copy_effects(accepted) + [_Effect(c.name, json.loads(json.dumps(c.params)), list(c.free))]
            k = len(c.free)
            new_poses = None
            try:
                if k == 0:
                    c2 = model.chi2(trial)
                    if blind:
                        # no reference poses: a new source model moves the poses too; re-solve them
                        new_poses = _core.localize_model(
                            json.dumps(model.spec(trial)),
                            np.nan_to_num(data.mean),
                            data.w,
                            data.poses,
                            data.t,
                            init_in_array_frame=False,
                        )["pose"]
                        c2_moved = model.at_poses(new_poses).chi2(trial)
                        if c2_moved < c2:
                            c2 = c2_moved
                        else:
                            new_poses = None
                    if model.paths(accepted)[0]:
                        # the terms already fitted have absorbed part of what the new source model explains
                        # (per-sensor offsets take the mean near-field error): one Gauss-Newton step in them
                        r, j = model.at_poses(new_poses).jacobian(trial)
                        res = r + j @ _gn_step(r, j)
                        c2 = min(c2, float(res @ res) + max(c2 - float(r @ r), 0.0))
                    gain = chi2_cur - c2
                else:
                    # one Gauss-Newton step in the candidate's parameters (blind: poses profiled out)
                    r, j = model.jacobian(trial, only=len(trial) - 1)
                    res = r + j @ _gn_step(r, j)
                    gain = float(r @ r) - float(res @ res)
            except (MagrsError, np.linalg.LinAlgError) as err:
                say(f"  cannot screen {c.name}: {err}")
                continue
            scores.append((gain - k * ln_m, c, trial, new_poses))
        scores.sort(key=lambda s: -s[0])
        say("  screening dBIC: " + ", ".join(f"{c.name} {sc:.3g}" for sc, c, _t, _p in scores[:6]))
        progress_made = False
        for score, c, trial, new_poses in scores[:3]:
            if score < bic_min:
                break
            say(f"  fitting {c.name} (screening dBIC {score:.0f})")
            trial_model = model.at_poses(new_poses)
            try:
                c2, _theta, jtj, fitted_poses = trial_model.fit(trial)
            except MagrsError as err:
                rejected.append({"name": c.name, "reason": f"fit failed: {err}"})
                tried.add(c.name)
                continue
            trial_model = trial_model.at_poses(fitted_poses)
            k = len(c.free)
            dbic = chi2_cur - c2 - k * ln_m
            new = trial[-1]
            why = plausibility(c.name, new.params, rig)
            if dbic < bic_min:
                rejected.append({"name": c.name, "reason": f"not significant after the joint fit (dBIC {dbic:.1f})"})
                tried.add(c.name)
                continue
            if why:
                rejected.append({"name": c.name, "reason": f"implausible parameters: {why}"})
                tried.add(c.name)
                continue
            # held-out configurations (grouped K-fold, one Gauss-Newton refit per fold)
            r_new, j_new = trial_model.jacobian(trial)
            r_old, j_old = (
                model.jacobian(accepted)
                if model.paths(accepted)[0]
                else (model.wres(accepted).ravel(), np.zeros((n_res, 0)))
            )
            r_old = r_old.ravel()
            if j_old.shape[0] != r_old.shape[0]:
                j_old = np.zeros((r_old.shape[0], 0))
            ho_new = _gn_heldout(r_new, j_new, rows_group, fold_ids)
            ho_old = _gn_heldout(r_old, j_old, rows_group, fold_ids)
            if not ho_new < ho_old:
                rejected.append({"name": c.name, "reason": "does not improve held-out configurations"})
                tried.add(c.name)
                continue
            # a partial fit concentrated at a few sensors that stay inconsistent with noise is not an explanation
            z_old = r_old.reshape(-1, rig.n_sensors, 3)
            z_new = r_new.reshape(-1, rig.n_sensors, 3)
            drop = (z_old**2).sum(axis=(0, 2)) - (z_new**2).sum(axis=(0, 2))
            dof_s = np.maximum((data.w > 0).sum(axis=(0, 2)), 1)
            after_s = (z_new**2).sum(axis=(0, 2)) / dof_s
            order = np.argsort(drop)[::-1]
            share = np.cumsum(drop[order]) / max(drop.sum(), 1e-300)
            top = order[: int(np.searchsorted(share, 0.7)) + 1]
            concentrated = len(top) <= max(3, rig.n_sensors // 8)
            if concentrated and np.any(after_s[top] > 3.0):
                rejected.append(
                    {
                        "name": c.name,
                        "reason": f"partial fit concentrated at sensors {top.tolist()} that stay significant",
                    }
                )
                tried.add(c.name)
                continue
            _set_uncertainties(trial, jtj)
            new.evidence = {
                "delta_bic": float(dbic),
                "rms_drop_uT": 0.0,
                "delta_chi2": float(chi2_cur - c2),
                "heldout_chi2_drop": float(ho_old - ho_new),
            }
            rms_before = stats(chi2_cur, n_par, model.predict(accepted))["rms_uT"]
            accepted[:] = trial
            n_par += k
            chi2_cur = c2
            model = trial_model
            data = model.data
            new.evidence["rms_drop_uT"] = rms_before - stats(chi2_cur, n_par, model.predict(accepted))["rms_uT"]
            tried.add(c.name)
            progress_made = True
            say(f"  accepted {c.name}: dBIC {dbic:.0f}, chi2/dof now {chi2_cur / dof(n_par):.2f}")
            break
        if not progress_made:
            break
        pool = [c for c in pool if c.name not in tried]
    # simplification: a cheaper effect that explains the data as well replaces its costly confounder
    pool_all = {x.name: x for x in candidates(rig, reference=not blind, dynamic=True, time_span_s=1e9)}
    # also try dropping each effect (backward elimination): a term accepted early can become redundant once a
    # later one is in (sensor positions mimic part of the finite size, or a moment scale when the poses are free)
    drops = tuple(((), e.name) for e in accepted if e.free)
    for _pass in range(3):
        best_alt = None
        for cheap, costly in SIMPLER + drops:
            names_now = [e.name for e in accepted]
            if costly not in names_now or any(c in names_now for c in cheap) or not all(c in pool_all for c in cheap):
                continue
            trial = [e for e in _copy_effects(accepted) if e.name != costly]
            for cname in cheap:
                cc = pool_all[cname]
                trial.append(_Effect(cc.name, json.loads(json.dumps(cc.params)), list(cc.free)))
            try:
                c2, _t, alt_jtj, alt_poses = model.fit(trial)
            except MagrsError:
                continue
            k_old = next(len(e.free) for e in accepted if e.name == costly)
            k_new = sum(len(pool_all[c].free) for c in cheap)
            bic_new = c2 + k_new * ln_m
            if bic_new < chi2_cur + k_old * ln_m and (best_alt is None or bic_new < best_alt[0]):
                best_alt = (bic_new, c2, trial, cheap, costly, k_old, k_new, alt_poses, alt_jtj)
        if best_alt is not None:
            _bic, c2, trial, cheap, costly, k_old, k_new, alt_poses, alt_jtj = best_alt
            _set_uncertainties(trial, alt_jtj)
            model = model.at_poses(alt_poses)
            data = model.data
            old = next(e for e in accepted if e.name == costly)
            if cheap:
                say(f"  simplified: {costly} -> {' + '.join(cheap)}")
                for e in trial[-len(cheap) :]:
                    e.evidence = dict(
                        old.evidence,
                        delta_bic=float(old.evidence.get("delta_bic", 0.0) + (chi2_cur - c2) + (k_old - k_new) * ln_m),
                    )
                why = f"replaced by the simpler {' + '.join(cheap)}, which explains the data as well"
            else:
                say(f"  dropped: {costly}")
                why = (
                    f"redundant once the other effects are fitted (dropping it changes BIC by "
                    f"{(c2 - chi2_cur) - k_old * ln_m:.1f})"
                )
            rejected.append({"name": costly, "reason": why})
            accepted[:] = trial
            n_par += k_new - k_old
            chi2_cur = c2
        else:
            break
    final_pred = model.predict(accepted)
    after = stats(chi2_cur, n_par, final_pred)
    # confounded pairs touching an accepted effect
    names = {e.name for e in accepted}
    confounded = [list(p) for p in CONFOUNDED_PAIRS if p[0] in names or p[1] in names]
    # unexplained structure
    z = np.where(data.w > 0, (final_pred - np.nan_to_num(data.mean)) * data.w, 0.0)
    dof_s = np.maximum((data.w > 0).sum(axis=(0, 2)), 1)
    # a sensor's expected chi2/dof under noise alone, after fitting n_par + n_nuis unknowns
    chi_s = (z**2).sum(axis=(0, 2)) / dof_s / max(1.0 - (n_par + n_nuis) / max(n_res, 1), 0.05)
    band = 1.0 + 5.0 * np.sqrt(2.0 / dof_s)
    flagged = np.flatnonzero(chi_s > np.maximum(band, 1.5))
    overall = after["chi2_per_dof"]
    significant = bool(overall > max(chi2_target, 1.3) or len(flagged) > 0)
    unexplained: dict[str, Any] = {"significant": significant, "rms_uT": 0.0, "sensors": [], "description": ""}
    if significant:
        sel = flagged if len(flagged) else np.arange(rig.n_sensors)
        res_uT = (final_pred - data.mean)[:, sel]
        unexplained["rms_uT"] = float(np.sqrt(np.nanmean(res_uT**2)))
        unexplained["sensors"] = [int(i) for i in flagged]
        per_group = np.nansum(z[:, sel] ** 2, axis=(1, 2))
        top_g = np.argsort(per_group)[::-1][: max(1, len(per_group) // 10)]
        where = data.poses[top_g, :3].mean(axis=0)
        spread = data.poses[top_g, :3].std(axis=0)
        sens = f"at sensors {unexplained['sensors']}" if len(flagged) else "spread over the whole array"
        unexplained["description"] = (
            f"significant residual structure {sens} (chi2/dof {overall:.2f} after the catalogue effects; "
            f"{unexplained['rms_uT']:.2f} uT RMS there), largest when the magnet is near "
            f"({where[0]:.0f}, {where[1]:.0f}, {where[2]:.0f}) mm (spread {np.linalg.norm(spread):.0f} mm); "
            "no catalogue effect explains it"
        )
        unexplained["region_mm"] = {"centre": where.tolist(), "spread": spread.tolist()}
        unexplained["sensor_chi2_per_dof"] = {int(i): float(chi_s[i]) for i in flagged}
    effects_out = []
    for e in accepted:
        p = {k: v for k, v in e.params.items() if not k.startswith("_")}
        entry: dict[str, Any] = {
            "name": e.name,
            "params": report_params(e.name, p),
            "evidence": e.evidence or {"delta_bic": 0.0, "rms_drop_uT": 0.0},
            "sensors": e.sensors,
        }
        if "_uncertainty" in e.params and e.free:
            entry["uncertainty"] = {sub: u for (sub, _), u in zip(e.free, e.params["_uncertainty"])}
            if len(e.free) > 12:  # per-sensor terms: summarise
                u = np.asarray(e.params["_uncertainty"], dtype=float)
                entry["uncertainty"] = {"median": float(np.nanmedian(u)), "max": float(np.nanmax(u))}
        effects_out.append(entry)
    # the calibrated model
    spec = model.spec(
        [_Effect(e.name, {k: v for k, v in e.params.items() if not k.startswith("_")}, []) for e in accepted]
    )
    mask = [[int(e.params["sensor"]), int(e.params["axis"])] for e in accepted if e.name == "faulty_sensor"]
    mask += [
        [int(e.params["sensor"]), int(e.params["with_axis"])]
        for e in accepted
        if e.name == "faulty_sensor" and e.params.get("kind") == "swap"
    ]
    model_doc = CalibratedModel(
        rig=rig,
        spec=spec,  # type: ignore[arg-type]
        noise_uT=data.sigma,
        masked_axes=tuple((int(i), int(a)) for i, a in mask),
        clip_uT=data.clip_uT,
        reference_frame=any(e.name in ("array_pose", "marker_offset") for e in accepted),
        nominal=nominal,
    )
    localization = None
    if n_hold:
        say("held-out localisation before and after")
        localization = _heldout_localization(rec, rig, nominal, data_all, hold, model_doc)
    noise_floor = float(np.median(data.sigma))
    gauge: list[str] = []
    if blind:
        gauge.append(
            "without reference poses the array's placement in the world is not observable: poses come out in the "
            "array frame, and a frame effect (array pose, marker offset, magnetisation tilt) is absorbed by them"
        )
        if "sensor_position" in names:
            shift = np.mean(np.asarray(next(e for e in accepted if e.name == "sensor_position").params["delta_mm"]), 0)
            gauge.append(
                "a common displacement of every sensor equals a translation of every pose: the fitted sensor "
                f"displacements carry a mean of ({shift[0]:.2f}, {shift[1]:.2f}, {shift[2]:.2f}) mm that the data "
                "cannot confirm; positions are known up to that common shift (and a uniform scaling of the "
                "layout is a moment scale)"
            )
        if "moment_scale" in names or "sensor_gain" in names:
            gauge.append(
                "magnet strength and distance trade off in part (a weaker magnet looks farther away): the marginal "
                "uncertainties given count that"
            )
    return Diagnosis(
        noise_floor_uT=noise_floor,
        before=before,
        after=after,
        effects=effects_out,
        confounded=confounded,
        unexplained=unexplained,
        localization=localization,
        locate=loc,
        rejected=rejected,
        model=model_doc,
        mode=mode,
        noise_source=data.noise_source,
        gauge=gauge,
        figures={
            "before_z": loc,
            "after_map": np.sqrt((z * z).sum(axis=0) / np.maximum((data.w > 0).sum(axis=0), 1)),
            "data": data,
            "nominal_pred": nominal_pred,
            "final_pred": final_pred,
        },
    )


def _group_means(rec: Recording) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-configuration mean readings, mean times and the group of each frame."""
    ids = rec.config if rec.config is not None else np.arange(rec.n_frames)
    _, inv = np.unique(ids, return_inverse=True)
    g = int(inv.max()) + 1
    ok = np.isfinite(rec.B)
    s = np.zeros((g,) + rec.B.shape[1:])
    c = np.zeros_like(s)
    np.add.at(s, inv, np.where(ok, rec.B, 0.0))
    np.add.at(c, inv, ok.astype(float))
    with np.errstate(invalid="ignore"):
        mean = s / c
    t = np.bincount(inv, weights=rec.t, minlength=g) / np.bincount(inv, minlength=g)
    return mean, t, inv


BLIND_MAX_GROUPS = 1000
"""Configurations (or frames of a dynamic recording) a blind diagnosis uses at most."""


def _diagnose_blind(rec: Recording, rig: Rig, *, say: Callable[[str], None], **kw: Any) -> Diagnosis:
    """Blind mode: no reference poses. Every configuration's pose is an
    unknown, fitted jointly with the effects' parameters: the poses start
    from the nominal localiser (with a background), candidate effects are
    screened with the poses profiled out of their Jacobian, and each fit is a
    joint Levenberg-Marquardt over parameters and poses whose steps eliminate
    the 5x5 pose blocks (Schur complement, ``_core.calibrate(...,
    fit_poses=True)``); chi2/dof counts the 5 pose unknowns per configuration.
    Frame effects (array pose, marker offset, magnetisation tilt, time lag)
    are what the poses absorb and are not tested."""
    # every configuration adds 5 unknowns to each joint step: a dynamic recording (one group per frame)
    # is subsampled to at most BLIND_MAX_GROUPS evenly spread frames
    kw["max_groups"] = min(int(kw.get("max_groups", BLIND_MAX_GROUPS)), BLIND_MAX_GROUPS)
    mean, _t, inv = _group_means(rec)
    say("blind mode: starting poses from the nominal localiser")
    poses = localize(mean, rig, model=kw.get("nominal", "dipole"), fit_background=True).pose
    cur = Recording(
        rig=rec.rig,
        t=rec.t,
        B=rec.B,
        pose=poses[inv],
        config=rec.config,
        background=rec.background,
        source=rec.source,
        description=rec.description,
    )
    return diagnose(cur, rig=rig, holdout_fraction=0.0, _blind_pass=True, progress=say, **kw)


def _heldout_localization(
    rec: Recording,
    rig: Rig,
    nominal: str,
    data: _Data,
    hold: np.ndarray,
    model_doc: CalibratedModel,
    per_config: int = 3,
) -> dict[str, Any]:
    frames = np.flatnonzero(np.isin(data.group_of_frame, hold))
    # a few repeats of each held-out configuration
    _, first = np.unique(data.group_of_frame[frames], return_index=True)
    pick = np.concatenate([frames[first + k] for k in range(per_config) if np.all(first + k < len(frames))])
    pick = pick[np.isin(data.group_of_frame[pick], hold)]
    b = rec.B[pick]
    if rec.pose is None:
        raise MagrsError("held-out localisation needs reference poses")
    truth = rec.pose[pick]
    res_b = localize(b, rig, model=nominal)
    pe0, oe0 = pose_errors(res_b.pose, truth)
    res_a = localize_calibrated(model_doc, b, rec.t[pick], init=res_b.pose)
    pe1, oe1 = pose_errors(res_a.pose, truth)
    crb = res_a.position_std_mm
    return {
        "before": {"pos_mm": float(np.mean(pe0)), "ori_deg": float(np.mean(oe0))},
        "after": {"pos_mm": float(np.mean(pe1)), "ori_deg": float(np.mean(oe1))},
        "crb_pos_mm": float(np.mean(crb)),
        "n_frames": len(pick),
        "n_configs": len(hold),
    }
