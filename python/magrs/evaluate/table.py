"""Table I of the seed paper, the dynamic experiment (III-D) and the speed
experiment (Fig. 9), each method run as one :class:`magrs.Tracker`.

The method of every row is chosen by the pipeline (:mod:`magrs.pipeline`):
this module only builds a :class:`~magrs.pipeline.Tracker` from the pieces of
that row, feeds it the test frames and times the whole call (base solve and
correction together).

Rows (``family`` in brackets):

* **LM on dipole model (baseline)** (baseline): ``Tracker(rig)``, the dipole
  LM (multi-start) on the readings;
* **PIRNet + LUT (ours)** (pirnet): ``Tracker(rig, lut=lut)``, the same
  estimate corrected by the table built from the PIRNet-corrected model
  (eq. 12-13);
* **LM on PIRNet model (direct)** (pirnet): ``Tracker(rig, pirnet=model)``, LM
  on the PIRNet-corrected forward model started from the dipole estimate;
* **Calibrated physics (diagnose)** (physics): ``Tracker(rig, model=physics)``,
  LM on the calibrated forward model of ``magrs diagnose``;
* **Physics + PIRNet (direct)** / **Physics + PIRNet + LUT**
  (physics+pirnet): the calibrated model with a calibrated-base PIRNet, LM on
  calibrated + ΔB, or the calibrated estimate corrected by its table.

Preprocessing shared by the dipole-based rows (baseline included): the mean
magnet-removed reading (``/background/B`` of the recording, else the one the
table / PIRNet stored from its training recording) is subtracted from the
readings, as any rig does before localising. The calibrated rows take the
raw readings (the calibrated model holds the background, counted once).
"""

from __future__ import annotations

import copy
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np

from ..errors import MagrsError
from ..io import Recording
from ..pipeline import Tracker
from ..solve.lut import LookupTable
from ..solve.result import Localization, pose_errors

Log = Callable[[str], None]

BASELINE = "LM on dipole model (baseline)"
PIRNET_LUT = "PIRNet + LUT (ours)"
PIRNET_DIRECT = "LM on PIRNet model (direct)"
PHYSICS = "Calibrated physics (diagnose)"
PHYSICS_DIRECT = "Physics + PIRNet (direct)"
PHYSICS_LUT = "Physics + PIRNet + LUT"


@dataclass(frozen=True)
class Method:
    """One row of Table I: its name, family, and the tracker that runs it.

    ``key`` names the row in the dynamic experiment's flat keys (``baseline``,
    ``lut``, ``direct``) or is None for the physics rows (listed as rows)."""

    name: str
    family: str
    tracker: Tracker
    key: Optional[str] = None


def resolve_background(rec: Recording, *fallbacks: Optional[np.ndarray]) -> tuple[Optional[np.ndarray], str]:
    """The background block (N, 3) uT of the dipole-based rows and a word on where it came from.

    The recording's mean magnet-removed reading, else the first fallback that
    is not None (the table's or the PIRNet's stored background), else None.
    """
    bg = rec.background_mean_uT()
    if bg is not None:
        return np.asarray(bg, dtype=np.float64), "recording's background block"
    for f in fallbacks:
        if f is not None:
            if np.shape(f) != (rec.rig.n_sensors, 3):
                raise MagrsError(f"background: expected shape ({rec.rig.n_sensors}, 3), got {np.shape(f)}")
            return np.asarray(f, dtype=np.float64), "background stored with the model"
    return None, "none"


def _known(rec: Recording) -> np.ndarray:
    if rec.pose is None:
        raise MagrsError("recording: evaluation needs reference poses (/frames/pose)")
    return np.all(np.isfinite(rec.pose), axis=1)


def _check_pieces(model: Any, lut: LookupTable, physics_pirnet: Any, physics_lut: Optional[LookupTable]) -> None:
    """Each piece in its slot: dipole-base PIRNet and table, calibrated-base ones."""
    if model is not None and getattr(model, "base", None) is not None:
        raise MagrsError("model: this PIRNet has a calibrated base; pass it as physics_pirnet (--pirnet-physics)")
    if lut.base_model is not None:
        raise MagrsError("lut: this table is for physics + PIRNet; pass it as physics_lut (--lut-physics)")
    if physics_pirnet is not None and getattr(physics_pirnet, "base", None) is None:
        raise MagrsError("physics_pirnet: this PIRNet has the dipole base (train it with --model DIR/model.json)")
    if physics_lut is not None and physics_lut.base_model is None:
        raise MagrsError("physics_lut: this table is for the dipole LM (build it from a physics + PIRNet model)")


def methods(
    rig: Any,
    lut: LookupTable,
    model: Any = None,
    physics: Any = None,
    physics_pirnet: Any = None,
    physics_lut: Optional[LookupTable] = None,
) -> list[Method]:
    """The rows of Table I that these pieces allow, each as one single-threaded :class:`Tracker`.

    ``physics`` may be None when a calibrated-base PIRNet or table brings its
    own calibrated model (the pipeline checks that all of them match).
    """
    _check_pieces(model, lut, physics_pirnet, physics_lut)
    out = [
        Method(BASELINE, "baseline", Tracker(rig, threads=1), "baseline"),
        Method(PIRNET_LUT, "pirnet", Tracker(rig, lut=lut, threads=1), "lut"),
    ]
    if model is not None:
        out.append(Method(PIRNET_DIRECT, "pirnet", Tracker(rig, pirnet=model, threads=1), "direct"))
    if physics is None and physics_pirnet is None and physics_lut is None:
        return out
    base = Tracker(rig, model=physics, pirnet=physics_pirnet, lut=physics_lut, threads=1).model
    out.append(Method(PHYSICS, "physics", Tracker(rig, model=base, threads=1)))
    if physics_pirnet is not None:
        out.append(Method(PHYSICS_DIRECT, "physics+pirnet", Tracker(rig, model=base, pirnet=physics_pirnet, threads=1)))
    if physics_lut is not None:
        out.append(Method(PHYSICS_LUT, "physics+pirnet", Tracker(rig, model=base, lut=physics_lut, threads=1)))
    return out


def run_method(
    tracker: Tracker, rec: Recording, frames: np.ndarray, bg: Optional[np.ndarray], *, track: bool = False
) -> tuple[Localization, float]:
    """One tracker on ``rec``'s frames ``frames`` (bool mask (T,)), timed as a whole (s).

    The dipole base alone gets the readings minus ``bg``; a dipole-base
    correction gets ``bg`` as its ``background_uT`` (the same subtraction, by
    the pipeline); a calibrated base gets the raw readings.
    """
    b, t = rec.B[frames], rec.t[frames]
    n = rec.rig.n_sensors
    block = np.zeros((n, 3)) if bg is None else bg
    t0 = time.perf_counter()
    if tracker.model is not None:
        res = tracker.localize(b, t, track=track)
    elif tracker.raw_readings:
        res = tracker.localize(b - block, t, track=track)
    else:
        res = tracker.localize(b, t, track=track, background_uT=block)
    return res, time.perf_counter() - t0


def _row(name: str, family: str, pe: np.ndarray, oe: np.ndarray, seconds: float, crb: np.ndarray) -> dict[str, Any]:
    good = np.isfinite(pe) & np.isfinite(crb) & (crb > 0)
    n = len(pe)
    return {
        "method": name,
        "family": family,
        "pos_mm": float(np.nanmean(pe)),
        "ori_deg": float(np.nanmean(oe)),
        "pos_max_mm": float(np.nanmax(pe)),
        "fps": float(n / max(seconds, 1e-12)),
        "ms_per_frame": float(1e3 * seconds / max(n, 1)),
        "crb_mm": float(np.nanmean(crb)),
        "err_over_crb": float(np.median(pe[good] / crb[good])) if good.any() else float("nan"),
        "failed": int((~np.isfinite(pe)).sum()),
    }


def table_rows(
    rec: Recording, ms: list[Method], bg: Optional[np.ndarray], *, track: bool = False
) -> tuple[list[dict[str, Any]], dict[str, np.ndarray]]:
    """Every method on the frames of ``rec`` with reference poses: the rows, and each method's poses by name."""
    ok = _known(rec)
    assert rec.pose is not None
    truth = rec.pose[ok]
    rows, poses = [], {}
    for m in ms:
        res, seconds = run_method(m.tracker, rec, ok, bg, track=track)
        pe, oe = pose_errors(res.pose, truth)
        rows.append(_row(m.name, m.family, pe, oe, seconds, res.position_std_mm))
        if m.tracker.correction == "lut":
            rows[-1]["outside_table"] = int(m.tracker.outside_table)
        poses[m.name] = res.pose
    return rows, poses


def evaluate(
    test: Recording,
    lut: LookupTable,
    model: Any = None,
    *,
    dynamic: Optional[Recording] = None,
    out_dir: Optional[Path] = None,
    speed_frames: int = 1000,
    physics: Any = None,
    physics_pirnet: Any = None,
    physics_lut: Optional[LookupTable] = None,
    log: Log = print,
) -> dict[str, Any]:
    """Table I on a test recording with reference poses, plus the dynamic
    (III-D) and speed (Fig. 9) experiments and the figures.

    Parameters
    ----------
    test : Recording
        Frames with reference poses (the paper's 147-pose test set).
    lut : LookupTable
        The table of a dipole-base PIRNet.
    model : PIRNet, optional
        For the direct variant (needs torch); skipped when None.
    dynamic : Recording, optional
        A tracked trajectory with reference poses (the paper's 82.5 mm circle).
    out_dir : Path, optional
        Where the PNG figures and ``table1.json`` go.
    speed_frames : int
        Frames of the per-frame timing experiment.
    physics : CalibratedModel, optional
        A calibrated model (``magrs diagnose``'s model.json): adds the row
        "calibrated physics".
    physics_pirnet : PIRNet, optional
        A PIRNet with the calibrated base (``magrs train --model``): adds the
        row "physics + PIRNet (direct)". Its base is the calibrated model when
        ``physics`` is None (it must match otherwise).
    physics_lut : LookupTable, optional
        A table built from a calibrated-base PIRNet (``base_model`` set): adds
        the row "physics + PIRNet + LUT".
    log : callable

    Returns
    -------
    dict
        ``table`` (rows with ``method``, ``family`` (baseline, pirnet,
        physics, physics+pirnet), ``pos_mm``, ``ori_deg``, ``pos_max_mm``,
        ``fps``, ``crb_mm``, ``err_over_crb``, ``pos_reduction``,
        ``ori_reduction``), ``n_frames``, ``background``, ``dynamic``,
        ``speed``, ``figures``.
    """
    ms = methods(test.rig, lut, model, physics, physics_pirnet, physics_lut)
    bg, bg_used = resolve_background(test, lut.background_uT, _bg_of(model))
    n = int(_known(test).sum())
    log(f"test set: {n} frames with reference poses; background: {bg_used}")
    rows, poses = table_rows(test, ms, bg)
    for r in rows[1:]:
        r["pos_reduction"] = 1.0 - r["pos_mm"] / rows[0]["pos_mm"]
        r["ori_reduction"] = 1.0 - r["ori_deg"] / rows[0]["ori_deg"]
    result: dict[str, Any] = {"table": rows, "n_frames": n, "background": bg_used}
    if dynamic is not None:
        dbg, _ = resolve_background(dynamic, lut.background_uT, _bg_of(model))
        result["dynamic"] = dynamic_rows(dynamic, ms, dbg, log)
    seq = dynamic if dynamic is not None else test
    result["speed"] = speed(seq, lut, speed_frames, resolve_background(seq, lut.background_uT, _bg_of(model))[0])
    if out_dir is not None:
        from .figures import FigureData, write_figures

        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        assert test.pose is not None
        truth = test.pose[_known(test)]
        data = FigureData(truth, poses[BASELINE], poses[PIRNET_LUT], result["speed"], poses.get(PIRNET_DIRECT),
                          result.get("dynamic"))  # fmt: skip
        result["figures"] = write_figures(out_dir, data)
        from ..io import atomic_output

        with atomic_output(out_dir / "table1.json") as tmp:
            tmp.write_text(json.dumps(jsonable(result), indent=2))
    return result


def _bg_of(model: Any) -> Optional[np.ndarray]:
    return None if model is None else model.background_uT


def _summary(poses: np.ndarray, truth: np.ndarray, key: str, out: dict[str, Any]) -> None:
    pe, oe = pose_errors(poses, truth)
    out[f"{key}_pos_mean_mm"], out[f"{key}_pos_max_mm"] = float(np.nanmean(pe)), float(np.nanmax(pe))
    out[f"{key}_ori_mean_deg"], out[f"{key}_ori_max_deg"] = float(np.nanmean(oe)), float(np.nanmax(oe))
    out[f"{key}_pos_err"], out[f"{key}_ori_err"] = pe, oe


def dynamic_rows(rec: Recording, ms: list[Method], bg: Optional[np.ndarray], log: Log = print) -> dict[str, Any]:
    """III-D: the trajectory tracked (warm start along the frames) by every method.

    Returns the flat keys of the dipole-based methods (``baseline_pos_mean_mm``,
    ``lut_ori_max_deg``, ``direct_...``, their per-frame errors and poses) and
    ``physics_rows``: the calibrated rows as Table I rows (without ``fps``).
    """
    ok = _known(rec)
    assert rec.pose is not None
    truth = rec.pose[ok]
    rows, poses = table_rows(rec, ms, bg, track=True)
    out: dict[str, Any] = {"n_frames": int(ok.sum()), "truth": truth}
    physics_rows = []
    for m, r in zip(ms, rows):
        if m.key is None:
            physics_rows.append({k: v for k, v in r.items() if k not in ("fps", "ms_per_frame")})
            log(f"dynamic, {r['method']}: mean {r['pos_mm']:.2f} mm / {r['ori_deg']:.2f} deg, "
                f"max {r['pos_max_mm']:.2f} mm")  # fmt: skip
        else:
            out[m.key] = poses[m.name]
            _summary(poses[m.name], truth, m.key, out)
    if physics_rows:
        out["physics_rows"] = physics_rows
    log(
        f"dynamic ({out['n_frames']} frames, tracked): baseline {out['baseline_pos_mean_mm']:.2f} mm / "
        f"{out['baseline_ori_mean_deg']:.2f} deg mean, PIRNet+LUT {out['lut_pos_mean_mm']:.2f} mm / "
        f"{out['lut_ori_mean_deg']:.2f} deg mean "
        f"({out['lut_pos_max_mm']:.2f} mm / {out['lut_ori_max_deg']:.2f} deg max)"
    )
    return out


def _per_frame(tracker: Tracker, b: np.ndarray) -> np.ndarray:
    """Seconds of each :meth:`Tracker.step` call over the frames ``b`` (T, N, 3), one live loop."""
    tracker.reset()
    out = np.empty(len(b))
    for i in range(len(b)):
        t0 = time.perf_counter()
        tracker.step(b[i])
        out[i] = time.perf_counter() - t0
    return out


def speed(rec: Recording, lut: LookupTable, n: int, bg: Optional[np.ndarray]) -> dict[str, Any]:
    """Fig. 9: per-frame time of the warm-started LM alone and LM + LUT (one thread).

    Two measures: one :meth:`Tracker.step` per frame (what a real-time loop
    does) and the core's time per frame in one tracked batch
    (:meth:`Tracker.localize` with ``track=True``). The readings are the
    first ``n`` frames minus ``bg`` (N, 3) uT (zeros when None).
    """
    block = np.zeros((rec.rig.n_sensors, 3)) if bg is None else np.asarray(bg, dtype=np.float64)
    raw = rec.B[:n]
    table = copy.copy(lut)
    table.background_uT = block  # the live tracker subtracts the stored background: make it this one
    plain, corrected = Tracker(rec.rig, threads=1), Tracker(rec.rig, lut=table, threads=1)
    t_lm = _per_frame(plain, raw - block)
    t_lm_lut = _per_frame(corrected, raw)
    t0 = time.perf_counter()
    plain.localize(raw - block, track=True)
    t1 = time.perf_counter()
    corrected.localize(raw, track=True, background_uT=block)
    t2 = time.perf_counter()
    m = max(len(raw), 1)
    return {
        "frames": len(raw),
        "per_call_lm_us": float(1e6 * np.mean(t_lm)),
        "per_call_lm_lut_us": float(1e6 * np.mean(t_lm_lut)),
        "per_call_lut_us": float(1e6 * (np.mean(t_lm_lut) - np.mean(t_lm))),
        "batch_lm_us": float(1e6 * (t1 - t0) / m),
        "batch_lm_lut_us": float(1e6 * (t2 - t1) / m),
        "t_lm_s": t_lm,
        "t_lm_lut_s": t_lm_lut,
    }


def jsonable(x: Any) -> Any:
    """``x`` with its arrays left out and NumPy scalars as Python numbers (for ``table1.json``)."""
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items() if not isinstance(v, np.ndarray)}
    if isinstance(x, list):
        return [jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x


def format_table(result: dict[str, Any]) -> str:
    """Table I as text (with the speed and dynamic lines when present)."""
    lines = [
        f"{'Method':<32} {'Pos. err (mm)':>13} {'Orient. err (deg)':>17} {'Speed (FPS)':>12} "
        f"{'CRB (mm)':>9} {'err/CRB':>8}",
        "-" * 96,
    ]
    for r in result["table"]:
        lines.append(
            f"{r['method']:<32} {r['pos_mm']:>13.3f} {r['ori_deg']:>17.3f} {r['fps']:>12.0f} "
            f"{r['crb_mm']:>9.3f} {r['err_over_crb']:>8.1f}"
        )
    for r in result["table"][1:]:
        lines.append(
            f"  {r['method']}: position error {-100 * r['pos_reduction']:+.1f} %, "
            f"orientation error {-100 * r['ori_reduction']:+.1f} % vs the baseline"
        )
    s = result.get("speed")
    if s:
        lines.append(
            f"speed (warm start, 1 thread, {s['frames']} frames): LM {s['per_call_lm_us']:.1f} us, "
            f"LM+LUT {s['per_call_lm_lut_us']:.1f} us per frame with one Python call each; "
            f"in one batch LM {s['batch_lm_us']:.1f} us, LM+LUT {s['batch_lm_lut_us']:.1f} us"
        )
    d = result.get("dynamic")
    if d:
        lines.append(
            f"dynamic circle ({d['n_frames']} frames): PIRNet+LUT mean {d['lut_pos_mean_mm']:.2f} mm / "
            f"{d['lut_ori_mean_deg']:.2f} deg, max {d['lut_pos_max_mm']:.2f} mm / {d['lut_ori_max_deg']:.2f} deg "
            f"(baseline mean {d['baseline_pos_mean_mm']:.2f} mm / {d['baseline_ori_mean_deg']:.2f} deg)"
        )
        for r in d.get("physics_rows", []):
            lines.append(
                f"dynamic circle, {r['method']}: mean {r['pos_mm']:.2f} mm / {r['ori_deg']:.2f} deg, "
                f"max {r['pos_max_mm']:.2f} mm"
            )
    return "\n".join(lines)
