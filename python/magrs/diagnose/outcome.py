"""The report step: what the selected model says, and what stays unexplained.

* **Unexplained**: sensors whose residual stays significant (per-sensor
  χ²/dof beyond a 5σ band) are reported with where in the workspace the
  residual lives and how large it is; no catalogue name is forced onto it.
* **Effects**: each accepted term with its section 3 parameters
  (:meth:`~magrs.effects.Effect.report`), evidence and uncertainties;
  structurally confounded pairs (:attr:`~magrs.effects.Effect.confounded_with`).
* **Calibrated model**: the :class:`~magrs.physics.model.CalibratedModel`
  (model.json) of the accepted terms.
* **Improvement**: held-out localisation error before (nominal model) and
  after (calibrated model, in the reference frame) on configurations left
  out of the fit.
"""

from __future__ import annotations

import json
from typing import Any, Optional

import numpy as np

from .. import _core
from ..errors import MagrsError
from ..io import Recording
from ..physics.effects import CATALOGUE
from ..physics.model import CalibratedModel
from ..rig import Rig
from ..solve.calibrated import localize_calibrated
from ..solve.localization import localize, pose_errors
from .data import Data
from .model import Model, Term


def weighted_residuals(data: Data, pred: np.ndarray) -> np.ndarray:
    """``(pred - mean) * w`` (G, N, 3), noise sigmas, 0 where masked."""
    return np.where(data.w > 0, (pred - np.nan_to_num(data.mean)) * data.w, 0.0)


def confounded(names: set[str]) -> list[list[str]]:
    """The confounded pairs of the catalogue touching an effect in ``names``."""
    return [
        [c.name, other] for c in CATALOGUE.values() for other in c.confounded_with if c.name in names or other in names
    ]


def concentrated_sensors(data: Data, z: np.ndarray, n_unknowns: int) -> np.ndarray:
    """The sensors (N,) bool whose χ²/dof stays beyond the noise band
    ``max(1 + 5 sqrt(2 / dof), 1.5)`` (where an unexplained residual lives).

    Parameters
    ----------
    data : Data
        The fitted data (weights (G, N, 3)).
    z : ndarray (G, N, 3)
        Weighted residuals of the selected model, noise sigmas.
    n_unknowns : int
        Fitted unknowns (parameters and blind poses), for the dof correction.
    """
    chi_s, band = _sensor_chi2(data, z, n_unknowns)
    return np.asarray(chi_s > band)


def _sensor_chi2(data: Data, z: np.ndarray, n_unknowns: int) -> tuple[np.ndarray, np.ndarray]:
    """Each sensor's χ²/dof (N,) (dof-corrected for ``n_unknowns``) and its noise band (N,)."""
    dof_s = np.maximum((data.w > 0).sum(axis=(0, 2)), 1)
    # a sensor's expected chi2/dof under noise alone, after fitting n_unknowns
    chi_s = (z**2).sum(axis=(0, 2)) / dof_s / max(1.0 - n_unknowns / max(data.n_residuals, 1), 0.05)
    return chi_s, np.maximum(1.0 + 5.0 * np.sqrt(2.0 / dof_s), 1.5)


def unexplained(
    data: Data, final_pred: np.ndarray, chi2_per_dof: float, n_unknowns: int, chi2_target: float
) -> dict[str, Any]:
    """The residual structure no accepted term explains (section 3 ``unexplained``).

    ``n_unknowns`` counts every fitted unknown (parameters and blind poses).
    """
    z = weighted_residuals(data, final_pred)
    chi_s, band = _sensor_chi2(data, z, n_unknowns)
    flagged = np.flatnonzero(chi_s > band)
    significant = bool(chi2_per_dof > max(chi2_target, 1.3) or len(flagged) > 0)
    out: dict[str, Any] = {"significant": significant, "rms_uT": 0.0, "sensors": [], "description": ""}
    if not significant:
        return out
    sel = flagged if len(flagged) else np.arange(data.rig.n_sensors)
    res_uT = (final_pred - data.mean)[:, sel]
    out["rms_uT"] = float(np.sqrt(np.nanmean(res_uT**2)))
    out["sensors"] = [int(i) for i in flagged]
    per_group = np.nansum(z[:, sel] ** 2, axis=(1, 2))
    top_g = np.argsort(per_group)[::-1][: max(1, len(per_group) // 10)]
    where = data.poses[top_g, :3].mean(axis=0)
    spread = data.poses[top_g, :3].std(axis=0)
    sens = f"at sensors {out['sensors']}" if len(flagged) else "spread over the whole array"
    out["description"] = (
        f"significant residual structure {sens} (chi2/dof {chi2_per_dof:.2f} after the catalogue effects; "
        f"{out['rms_uT']:.2f} uT RMS there), largest when the magnet is near "
        f"({where[0]:.0f}, {where[1]:.0f}, {where[2]:.0f}) mm (spread {np.linalg.norm(spread):.0f} mm); "
        "no catalogue effect explains it"
    )
    out["region_mm"] = {"centre": where.tolist(), "spread": spread.tolist()}
    out["sensor_chi2_per_dof"] = {int(i): float(chi_s[i]) for i in flagged}
    return out


def effect_entries(accepted: list[Term]) -> list[dict[str, Any]]:
    """The section 3 ``effects`` entries of the accepted terms."""
    out = []
    for e in accepted:
        p = {k: v for k, v in e.params.items() if not k.startswith("_")}
        entry: dict[str, Any] = {
            "name": e.name,
            "params": e.effect.report(p),
            "evidence": e.evidence or {"delta_bic": 0.0, "rms_drop_uT": 0.0},
            "sensors": e.sensors,
        }
        if "_uncertainty" in e.params and e.free:
            entry["uncertainty"] = {sub: u for (sub, _), u in zip(e.free, e.params["_uncertainty"])}
            if len(e.free) > 12:  # per-sensor terms: summarise
                u = np.asarray(e.params["_uncertainty"], dtype=float)
                entry["uncertainty"] = {"median": float(np.nanmedian(u)), "max": float(np.nanmax(u))}
        out.append(entry)
    return out


def calibrated_model(model: Model, accepted: list[Term]) -> CalibratedModel:
    """The model.json of the nominal source plus the accepted terms."""
    masked = [axis for e in accepted for axis in e.effect.masked_axes(e.params)]
    return CalibratedModel(
        rig=model.rig,
        spec=model.spec(accepted),  # type: ignore[arg-type]
        noise_uT=model.data.sigma,
        masked_axes=tuple((int(i), int(a)) for i, a in masked),
        # readings at their own axis's rail are left out by the rig's per-axis ranges; a number here
        # would clip every axis at the lowest rail reached
        clip_uT=None if model.data.clip_at_rails else model.data.clip_uT,
        reference_frame=any(e.effect.sets_reference_frame for e in accepted),
        nominal=model.nominal,
    )


def time_shift_s(model_doc: CalibratedModel) -> float:
    """When the readings of a frame saw the magnet, relative to the frame's
    reference pose, s, by the calibrated model's time terms: ``−lag_s``
    (``time_lag``) plus the mean ``skew_s`` (``sensor_time_skew``); 0 without them."""
    shift = 0.0
    for e in model_doc.spec.get("effects", []):
        if e["name"] == "time_lag":
            shift -= float(e["params"]["lag_s"])
        elif e["name"] == "sensor_time_skew":
            shift += float(np.mean(e["params"]["skew_s"]))
    return shift


def pose_at_times(rec: Recording, frames: np.ndarray, dt_s: float) -> np.ndarray:
    """Reference poses (F, 6) at ``t[frames] + dt_s`` along the recording's
    frames: the cubic Lagrange interpolant of the four frames around each
    time (position; the axis componentwise, renormalised), clamped at the
    ends; ``rec.pose[frames]`` for ``dt_s`` = 0 or a static recording."""
    if rec.pose is None:
        raise MagrsError("held-out localisation needs reference poses")
    pose = np.asarray(rec.pose, dtype=float).reshape(len(rec.pose), -1)
    if dt_s == 0.0 or rec.config is not None or len(rec.t) < 4:
        return pose[frames]
    t = np.asarray(rec.t, dtype=float)
    tq = np.clip(t[frames] + dt_s, t[0], t[-1])
    j = np.clip(np.searchsorted(t, tq, side="right"), 2, len(t) - 2)  # t[j-1] <= tq < t[j]
    stencil = j[:, None] + np.arange(-2, 2)[None]  # (F, 4)
    ts = t[stencil]
    c = np.ones_like(ts)
    for k in range(4):
        for m in range(4):
            if m != k:
                c[:, k] *= (tq - ts[:, m]) / (ts[:, k] - ts[:, m])
    out = np.einsum("fk,fkd->fd", c, pose[stencil])
    out[:, 3:] /= np.linalg.norm(out[:, 3:], axis=1, keepdims=True)
    return out


#: The time terms of a calibrated model (a single frame sees its own pose: they act along frames).
TIME_TERMS = ("time_lag", "sensor_time_skew")


def _sensor_dt_s(model_doc: CalibratedModel) -> Optional[np.ndarray]:
    """(N,) when each sensor saw the magnet relative to the frame, s (``−lag + skew_i``), or None
    without a ``sensor_time_skew`` (all sensors at one instant: nothing to move)."""
    effects = {e["name"]: e["params"] for e in model_doc.spec.get("effects", [])}
    if "sensor_time_skew" not in effects:
        return None
    lag = float(effects.get("time_lag", {}).get("lag_s", 0.0))
    return np.asarray(effects["sensor_time_skew"]["skew_s"], dtype=float) - lag


def _to_common_instant(
    model_doc: CalibratedModel, rec: Recording, pick: np.ndarray, first: Any, dt_s: np.ndarray
) -> np.ndarray:
    """Readings (F, N, 3) of the frames ``pick`` moved to the common instant ``t + mean(dt_s)``: sensor
    ``i`` saw the magnet at ``t + dt_s[i]``; the pose velocity from the calibrated localisation of the
    neighbouring frames, and the change of the model's field along it (central differences of the
    calibrated model without its time terms) times ``dt_s[i] − mean(dt_s)``, taken off."""
    ref = bool(model_doc.reference_frame)
    lo, hi = np.maximum(pick - 1, 0), np.minimum(pick + 1, len(rec.t) - 1)
    init = first.pose
    p_lo = localize_calibrated(model_doc, rec.B[lo], rec.t[lo], init=init, init_in_array_frame=not ref).pose
    p_hi = localize_calibrated(model_doc, rec.B[hi], rec.t[hi], init=init, init_in_array_frame=not ref).pose
    span = np.maximum(rec.t[hi] - rec.t[lo], 1e-12)[:, None]
    v = (p_hi - p_lo) / span  # (F, 6) per second
    spec: dict[str, Any] = dict(model_doc.spec)
    spec["effects"] = [e for e in model_doc.spec.get("effects", []) if e["name"] not in TIME_TERMS]
    h = 0.005  # s

    def at(pose: np.ndarray) -> np.ndarray:
        q = pose.copy()
        q[:, 3:] /= np.linalg.norm(q[:, 3:], axis=1, keepdims=True)
        return np.asarray(_core.simulate_model(json.dumps(spec), np.ascontiguousarray(q), rec.t[pick]))

    ok = np.all(np.isfinite(init), axis=1) & np.all(np.isfinite(v), axis=1)
    base = np.where(ok[:, None], init, 0.0) + np.where(ok[:, None], 0.0, np.r_[0.0, 0.0, 100.0, 0.0, 0.0, 1.0])
    vv = np.where(ok[:, None], v, 0.0)
    rate = (at(base + h * vv) - at(base - h * vv)) / (2 * h)  # (F, N, 3) per second
    moved = rec.B[pick] - rate * (dt_s - dt_s.mean())[None, :, None]
    return np.where(ok[:, None, None], moved, rec.B[pick])


def heldout_localization(
    rec: Recording,
    rig: Rig,
    nominal: str,
    data: Data,
    hold: np.ndarray,
    model_doc: CalibratedModel,
    per_config: int = 3,
) -> dict[str, Any]:
    """Mean localisation errors before (``nominal``) and after (``model_doc``)
    on a few repeats of each held-out configuration ``hold`` (indices into
    ``data``), and the mean Cramér–Rao bound of the calibrated model.

    A single-frame localiser finds the magnet where the readings saw it: with
    a fitted lag or time skew that is the reference pose at ``t`` plus
    :func:`time_shift_s` (``compared_at_s``), interpolated along the frames,
    against which the calibrated localisation is compared (the nominal one
    at ``t``, as it assumes). With a ``sensor_time_skew`` each sensor saw the
    moving magnet at its own instant, which one frame's pose cannot explain:
    the readings are first moved to one instant (:func:`_to_common_instant`,
    the velocity from the neighbouring frames), and the single-frame error
    is kept as ``after_single_frame``. Frames without a finite error or bound
    are left out of the means (``n_frames`` counts those in them)."""
    ids = data.ids()[hold]
    frames = np.flatnonzero(np.isin(data.group_of_frame, ids))
    _, first = np.unique(data.group_of_frame[frames], return_index=True)
    pick = np.concatenate([frames[first + k] for k in range(per_config) if np.all(first + k < len(frames))])
    pick = pick[np.isin(data.group_of_frame[pick], ids)]
    b = rec.B[pick]
    truth = pose_at_times(rec, pick, 0.0)
    res_b = localize(b, rig, model=nominal)
    pe0, oe0 = pose_errors(res_b.pose, truth)
    res_a = localize_calibrated(model_doc, b, rec.t[pick], init=res_b.pose)
    shift = time_shift_s(model_doc)
    truth_a = pose_at_times(rec, pick, shift)
    single = None
    dt_s = _sensor_dt_s(model_doc) if rec.config is None else None
    if dt_s is not None and len(pick):
        # each sensor saw the moving magnet at its own instant: a single frame's readings, moved to one instant
        single = pose_errors(res_a.pose, truth_a)
        moved = _to_common_instant(model_doc, rec, pick, res_a, dt_s)
        ref = not bool(model_doc.reference_frame)
        res_a = localize_calibrated(model_doc, moved, rec.t[pick], init=res_a.pose, init_in_array_frame=ref)
    pe1, oe1 = pose_errors(res_a.pose, truth_a)
    crb = res_a.position_std_mm
    ok = np.isfinite(pe0) & np.isfinite(pe1) & np.isfinite(crb)
    if not ok.any():
        nan = float("nan")
        return {
            "before": {"pos_mm": nan, "ori_deg": nan},
            "after": {"pos_mm": nan, "ori_deg": nan},
            "crb_pos_mm": nan,
            "n_frames": 0,
            "n_configs": len(hold),
            "compared_at_s": shift,
        }
    return {
        "before": {"pos_mm": float(np.mean(pe0[ok])), "ori_deg": float(np.mean(oe0[ok]))},
        "after": {"pos_mm": float(np.mean(pe1[ok])), "ori_deg": float(np.mean(oe1[ok]))},
        "crb_pos_mm": float(np.mean(crb[ok])),
        "n_frames": int(ok.sum()),
        "n_configs": len(hold),
        "compared_at_s": shift,
        **({} if single is None else {"after_single_frame": {"pos_mm": float(np.mean(single[0][ok]))}}),
    }
