"""PIRNet + lookup-table pipeline: evaluation (the seed paper's Table I and
Fig. 4–9), the demo and the commands ``train``, ``build-lut``, ``evaluate``,
``demo`` and ``localize --pirnet/--lut``.

Preprocessing shared by every method (baseline included): the mean
magnet-removed reading (``/background/B`` of the recording, else the one the
PIRNet model / table stored from its training recording) is subtracted from
the readings, as any rig does before localising.

Methods compared:

* **baseline**: the Rust dipole LM (multi-start) on the readings;
* **PIRNet+LUT**: the same estimate corrected by the lookup table built from
  the PIRNet-corrected forward model (eq. 12–13);
* **direct**: LM on the PIRNet-corrected forward model itself
  (:func:`magrs.pirnet.localize_direct`), started from the dipole estimate;
* **calibrated physics**: LM on the calibrated forward model of ``magrs
  diagnose`` (raw readings: it models the background itself);
* **physics + PIRNet**: a PIRNet trained on the residual the calibrated
  physics leaves (its base is the calibrated model): LM on calibrated + ΔB
  started from the calibrated estimate (direct), and/or the calibrated
  estimate corrected by a table built from calibrated + ΔB fields localised
  by the calibrated-model LM. Raw readings: no background is subtracted
  for these rows (it is in the calibrated model, counted once).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np

from ..errors import MagrsError
from ..io import Recording, read_recording, write_poses, write_recording
from ..solve.localization import localize, pose_errors
from ..solve.lut import LookupTable, build_lut
from ..rig import Rig

Log = Callable[[str], None]

DEMO_EFFECTS = ("background_field", "sensor_offset", "sensor_gain", "sensor_misalignment", "sensor_position")
"""Pool the demo draws its concealed effects from (sensor imperfections + background)."""
DEMO_SEED = 3
"""Seed of the demo's concealed effects and recordings."""


def _err(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def subtract_background(rec: Recording, *fallbacks: Optional[np.ndarray]) -> tuple[np.ndarray, str]:
    """Readings minus the recording's mean background block, else the first
    available fallback; and a word on which was used."""
    from ..learn.train import background_of

    bg = background_of(rec)
    if bg is not None:
        return rec.B - bg, "recording's background block"
    for f in fallbacks:
        if f is not None:
            if np.shape(f) != (rec.rig.n_sensors, 3):
                raise MagrsError(f"background: expected shape ({rec.rig.n_sensors}, 3), got {np.shape(f)}")
            return rec.B - np.asarray(f), "background stored with the model"
    return rec.B.copy(), "none"


def physics_of(physics: Any, pirnet: Any, lut: Optional[LookupTable], rig: Rig) -> Any:
    """The calibrated model shared by ``physics``, a calibrated-base PIRNet and
    a physics table, checked against each other and ``rig`` (the pipeline's check)."""
    from ..pipeline import Tracker

    return Tracker(rig, model=physics, pirnet=pirnet, lut=lut).model


def _known(rec: Recording) -> np.ndarray:
    if rec.pose is None:
        raise MagrsError("recording: evaluation needs reference poses (/frames/pose)")
    return np.all(np.isfinite(rec.pose), axis=1)


# ---------------------------------------------------------------- evaluation
def evaluate(
    test: Recording,
    lut: LookupTable,
    model: Any = None,
    *,
    dynamic: Optional[Recording] = None,
    out_dir: Optional[Path] = None,
    speed_frames: int = 1000,
    physics: Optional[dict[str, Any]] = None,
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
    model : PIRNet, optional
        For the direct variant (needs torch); skipped when None.
    dynamic : Recording, optional
        A tracked trajectory with reference poses (the paper's 82.5 mm circle).
    out_dir : Path, optional
        Where the PNG figures and ``table1.json`` go.
    speed_frames : int
        Frames of the per-frame timing experiment.
    physics : dict, optional
        A calibrated model (``magrs diagnose``'s model.json, loaded): adds the
        row "calibrated physics", LM on the calibrated forward model of the
        raw readings (it models the background itself).
    physics_pirnet : PIRNet, optional
        A PIRNet with the calibrated base (``magrs train --model``): adds the
        row "physics + PIRNet (direct)", LM on calibrated + ΔB of the raw
        readings started from the calibrated estimate. Its base is the
        calibrated model when ``physics`` is None (it must match otherwise).
    physics_lut : LookupTable, optional
        A table built from a calibrated-base PIRNet (``base_model`` set):
        adds the row "physics + PIRNet + LUT", the calibrated estimates corrected.
    log : callable

    Returns
    -------
    dict
        ``table`` (rows with ``method``, ``family`` (baseline, pirnet,
        physics, physics+pirnet), ``pos_mm``, ``ori_deg``, ``fps``,
        ``crb_mm``, ``err_over_crb``), ``dynamic``, ``speed``, ``figures``.
    """
    rig = test.rig
    if model is not None and getattr(model, "base", None) is not None:
        raise MagrsError("model: this PIRNet has a calibrated base; pass it as physics_pirnet (--pirnet-physics)")
    if lut.base_model is not None:
        raise MagrsError("lut: this table is for physics + PIRNet; pass it as physics_lut (--lut-physics)")
    if physics_pirnet is not None and getattr(physics_pirnet, "base", None) is None:
        raise MagrsError("physics_pirnet: this PIRNet has the dipole base (train it with --model DIR/model.json)")
    if physics_lut is not None and physics_lut.base_model is None:
        raise MagrsError("physics_lut: this table is for the dipole LM (build it from a physics + PIRNet model)")
    physics = physics_of(physics, physics_pirnet, physics_lut, rig)
    bg_model = None if model is None else model.background_uT
    b, bg_used = subtract_background(test, lut.background_uT, bg_model)
    ok = _known(test)
    assert test.pose is not None
    b, truth = b[ok], test.pose[ok]
    log(f"test set: {len(truth)} frames with reference poses; background: {bg_used}")
    rows: list[dict[str, Any]] = []

    t0 = time.perf_counter()
    base = localize(b, rig, threads=1)
    t_base = time.perf_counter() - t0
    crb = base.position_std_mm
    pe_b, oe_b = pose_errors(base.pose, truth)
    rows.append(_row("LM on dipole model (baseline)", pe_b, oe_b, t_base, len(b), crb, "baseline"))

    t0 = time.perf_counter()
    corr, outside = lut.apply(base.pose, threads=1)
    t_lut = time.perf_counter() - t0
    pe_l, oe_l = pose_errors(corr, truth)
    rows.append(_row("PIRNet + LUT (ours)", pe_l, oe_l, t_base + t_lut, len(b), crb, "pirnet"))
    rows[-1]["outside_table"] = int(outside.sum())

    pe_d = oe_d = None
    direct: Optional[dict[str, np.ndarray]] = None
    if model is not None:
        from ..learn.pirnet import localize_direct

        t0 = time.perf_counter()
        direct = localize_direct(model, b, base.pose)
        t_dir = time.perf_counter() - t0
        pe_d, oe_d = pose_errors(direct["pose"], truth)
        rows.append(
            _row("LM on PIRNet model (direct)", pe_d, oe_d, t_base + t_dir, len(b), direct["position_std_mm"], "pirnet")
        )

    if physics is not None:
        rows += _physics_rows(test, ok, truth, base.pose, t_base, physics, physics_pirnet, physics_lut)
    result: dict[str, Any] = {"table": rows, "n_frames": len(b), "background": bg_used}
    b0 = rows[0]
    for r in rows[1:]:
        r["pos_reduction"] = 1.0 - r["pos_mm"] / b0["pos_mm"]
        r["ori_reduction"] = 1.0 - r["ori_deg"] / b0["ori_deg"]

    if dynamic is not None:
        result["dynamic"] = _dynamic(dynamic, lut, model, log, physics, physics_pirnet, physics_lut)
    seq = dynamic if dynamic is not None else test
    result["speed"] = _speed(seq, lut, speed_frames, bg_model if lut.background_uT is None else lut.background_uT)

    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        result["figures"] = _figures(
            out_dir, truth, base.pose, corr, pe_b, oe_b, pe_l, oe_l, pe_d, oe_d, result.get("dynamic"), result["speed"]
        )
        (out_dir / "table1.json").write_text(json.dumps(_jsonable(result), indent=2))
    return result


def _physics_rows(
    test: Recording,
    ok: np.ndarray,
    truth: np.ndarray,
    start: np.ndarray,
    t_base: float,
    physics: dict[str, Any],
    physics_pirnet: Any,
    physics_lut: Optional[LookupTable],
) -> list[dict[str, Any]]:
    """The calibrated-physics rows of Table I, on the raw readings (the calibrated
    model holds the background): physics only, physics + PIRNet (direct, LUT)."""
    from ..solve.calibrated import localize_calibrated

    raw, tt, n = test.B[ok], test.t[ok], int(ok.sum())
    rows = []
    t0 = time.perf_counter()
    cal = localize_calibrated(physics, raw, tt, init=start)
    t_cal = time.perf_counter() - t0
    pe_c, oe_c = pose_errors(cal.pose, truth)
    crb_c = cal.position_std_mm
    rows.append(_row("Calibrated physics (diagnose)", pe_c, oe_c, t_base + t_cal, n, crb_c, "physics"))
    if physics_pirnet is not None:
        from ..learn.pirnet import localize_direct

        t0 = time.perf_counter()
        d = localize_direct(physics_pirnet, raw, cal.pose, t=tt)
        t_pd = time.perf_counter() - t0
        pe, oe = pose_errors(d["pose"], truth)
        rows.append(
            _row("Physics + PIRNet (direct)", pe, oe, t_base + t_cal + t_pd, n, d["position_std_mm"], "physics+pirnet")
        )
    if physics_lut is not None:
        t0 = time.perf_counter()
        corr, outside = physics_lut.apply(cal.pose, threads=1)
        t_pl = time.perf_counter() - t0
        pe, oe = pose_errors(corr, truth)
        rows.append(_row("Physics + PIRNet + LUT", pe, oe, t_base + t_cal + t_pl, n, crb_c, "physics+pirnet"))
        rows[-1]["outside_table"] = int(outside.sum())
    return rows


def _row(
    name: str, pe: np.ndarray, oe: np.ndarray, seconds: float, n: int, crb: np.ndarray, family: str = ""
) -> dict[str, Any]:
    good = np.isfinite(pe) & np.isfinite(crb) & (crb > 0)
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


def _dynamic(
    rec: Recording,
    lut: LookupTable,
    model: Any,
    log: Log,
    physics: Optional[dict[str, Any]] = None,
    physics_pirnet: Any = None,
    physics_lut: Optional[LookupTable] = None,
) -> dict[str, Any]:
    """III-D: the trajectory tracked with warm start, baseline and compensated
    (and, given a calibrated model, the physics rows started from the tracked baseline)."""
    b, _ = subtract_background(rec, lut.background_uT, None if model is None else model.background_uT)
    ok = _known(rec)
    assert rec.pose is not None
    b, truth = b[ok], rec.pose[ok]
    tr = localize(b, rec.rig, track=True, threads=1)
    corr, _ = lut.apply(tr.pose, threads=1)
    out: dict[str, Any] = {"n_frames": len(b), "truth": truth, "baseline": tr.pose, "lut": corr}
    for name, p in (("baseline", tr.pose), ("lut", corr)):
        pe, oe = pose_errors(p, truth)
        out[f"{name}_pos_mean_mm"], out[f"{name}_pos_max_mm"] = float(np.nanmean(pe)), float(np.nanmax(pe))
        out[f"{name}_ori_mean_deg"], out[f"{name}_ori_max_deg"] = float(np.nanmean(oe)), float(np.nanmax(oe))
        out[f"{name}_pos_err"], out[f"{name}_ori_err"] = pe, oe
    if model is not None:
        from ..learn.pirnet import localize_direct

        d = localize_direct(model, b, tr.pose)["pose"]
        pe, oe = pose_errors(d, truth)
        out["direct_pos_mean_mm"], out["direct_pos_max_mm"] = float(np.nanmean(pe)), float(np.nanmax(pe))
        out["direct_ori_mean_deg"], out["direct_ori_max_deg"] = float(np.nanmean(oe)), float(np.nanmax(oe))
    if physics is not None:
        rows = _physics_rows(rec, ok, truth, tr.pose, 0.0, physics, physics_pirnet, physics_lut)
        out["physics_rows"] = [{k: v for k, v in r.items() if k != "fps"} for r in rows]
        for r in rows:
            log(
                f"dynamic, {r['method']}: mean {r['pos_mm']:.2f} mm / {r['ori_deg']:.2f} deg, "
                f"max {r['pos_max_mm']:.2f} mm"
            )
    log(
        f"dynamic ({len(b)} frames, tracked): baseline {out['baseline_pos_mean_mm']:.2f} mm / "
        f"{out['baseline_ori_mean_deg']:.2f} deg mean, PIRNet+LUT {out['lut_pos_mean_mm']:.2f} mm / "
        f"{out['lut_ori_mean_deg']:.2f} deg mean "
        f"({out['lut_pos_max_mm']:.2f} mm / {out['lut_ori_max_deg']:.2f} deg max)"
    )
    return out


def _speed(rec: Recording, lut: LookupTable, n: int, bg: Optional[np.ndarray]) -> dict[str, Any]:
    """Fig. 9: per-frame time of the warm-started LM alone and LM + LUT (one thread).

    Two measures: one Python call per frame (what a real-time loop does) and
    the core's time per frame in one tracked batch."""
    b = subtract_background(rec, bg)[0][:n]
    rig = rec.rig
    r0 = localize(b[0], rig, threads=1)
    first, prev, rms = r0.pose[0], r0.pose[0], float(r0.residual_uT[0])
    floor = 10.0 * rig.sensor.noise_uT
    t_lm = np.empty(len(b))
    t_lut = np.empty(len(b))
    for i in range(len(b)):
        t0 = time.perf_counter()
        # the tracking rule of magrs.localize(track=True): restart above max(10 sigma, 3 x previous RMS)
        r = localize(b[i], rig, init=prev, threads=1, restart_rms_uT=max(floor, 3.0 * rms))
        t1 = time.perf_counter()
        lut.apply(r.pose, threads=1)
        t2 = time.perf_counter()
        t_lm[i], t_lut[i] = t1 - t0, t2 - t1
        ok = bool(np.all(np.isfinite(r.pose[0])))
        prev = r.pose[0] if ok else first
        rms = float(r.residual_uT[0]) if ok else rms
    t0 = time.perf_counter()
    tr = localize(b, rig, track=True, threads=1)
    t1 = time.perf_counter()
    lut.apply(tr.pose, threads=1)
    t2 = time.perf_counter()
    return {
        "frames": len(b),
        "per_call_lm_us": float(1e6 * np.mean(t_lm)),
        "per_call_lm_lut_us": float(1e6 * np.mean(t_lm + t_lut)),
        "per_call_lut_us": float(1e6 * np.mean(t_lut)),
        "batch_lm_us": float(1e6 * (t1 - t0) / len(b)),
        "batch_lm_lut_us": float(1e6 * (t2 - t0) / len(b)),
        "t_lm_s": t_lm,
        "t_lm_lut_s": t_lm + t_lut,
    }


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items() if not isinstance(v, np.ndarray)}
    if isinstance(x, list):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x


def _figures(
    out: Path,
    truth: np.ndarray,
    base: np.ndarray,
    corr: np.ndarray,
    pe_b: np.ndarray,
    oe_b: np.ndarray,
    pe_l: np.ndarray,
    oe_l: np.ndarray,
    pe_d: Optional[np.ndarray],
    oe_d: Optional[np.ndarray],
    dyn: Optional[dict[str, Any]],
    speed: dict[str, Any],
) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []

    def scatter3d(path: Path, est: np.ndarray, title: str) -> None:
        fig = plt.figure(figsize=(6, 5))
        ax = fig.add_subplot(projection="3d")
        ax.scatter(*truth[:, :3].T, s=10, c="tab:blue", label="reference")
        ax.scatter(*est[:, :3].T, s=10, c="tab:red", marker="x", label="estimate")
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_zlabel("z (mm)")
        ax.set_title(title)
        ax.legend()
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        files.append(str(path))

    def errors(path: Path, pe: np.ndarray, oe: np.ndarray, title: str, extra: Optional[tuple[Any, Any]] = None) -> None:
        fig, axs = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
        axs[0].plot(pe, ".", ms=3, label=f"mean {np.nanmean(pe):.2f} mm")
        axs[1].plot(oe, ".", ms=3, label=f"mean {np.nanmean(oe):.2f} deg")
        if extra is not None and extra[0] is not None:
            axs[0].plot(extra[0], ".", ms=3, label=f"direct, mean {np.nanmean(extra[0]):.2f} mm")
            axs[1].plot(extra[1], ".", ms=3, label=f"direct, mean {np.nanmean(extra[1]):.2f} deg")
        axs[0].set_ylabel("position error (mm)")
        axs[1].set_ylabel("orientation error (deg)")
        axs[1].set_xlabel("test frame")
        axs[0].legend()
        axs[1].legend()
        axs[0].set_title(title)
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        files.append(str(path))

    scatter3d(out / "fig4_positions_baseline.png", base, "LM on the dipole model (baseline)")
    errors(out / "fig5_errors_baseline.png", pe_b, oe_b, "Errors of the baseline")
    scatter3d(out / "fig6_positions_pirnet_lut.png", corr, "PIRNet + lookup table")
    errors(out / "fig7_errors_pirnet_lut.png", pe_l, oe_l, "Errors after PIRNet + LUT compensation", (pe_d, oe_d))
    if dyn is not None:
        fig = plt.figure(figsize=(11, 4.5))
        ax = fig.add_subplot(1, 2, 1, projection="3d")
        ax.plot(*dyn["truth"][:, :3].T, c="tab:blue", label="reference")
        ax.plot(*dyn["lut"][:, :3].T, c="tab:red", lw=0.8, label="tracked (PIRNet + LUT)")
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_zlabel("z (mm)")
        ax.legend()
        ax.set_title("(a) circular track, r = 82.5 mm")
        a2 = fig.add_subplot(1, 2, 2)
        a2.plot(dyn["baseline_pos_err"], lw=0.8, label="baseline, mm")
        a2.plot(dyn["lut_pos_err"], lw=0.8, label="PIRNet + LUT, mm")
        a2.plot(dyn["lut_ori_err"], lw=0.8, label="PIRNet + LUT, deg")
        a2.set_xlabel("frame")
        a2.set_ylabel("tracking error")
        a2.set_title("(b) tracking error")
        a2.legend()
        fig.tight_layout()
        fig.savefig(out / "fig8_dynamic.png", dpi=110)
        plt.close(fig)
        files.append(str(out / "fig8_dynamic.png"))
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(1e6 * speed["t_lm_s"], lw=0.6, label=f"LM alone, mean {speed['per_call_lm_us']:.1f} us")
    ax.plot(1e6 * speed["t_lm_lut_s"], lw=0.6, label=f"LM + LUT, mean {speed['per_call_lm_lut_us']:.1f} us")
    ax.set_xlabel("frame")
    ax.set_ylabel("time per frame (us), one Python call each")
    ax.set_yscale("log")
    ax.legend()
    ax.set_title("Computation time (warm start, one thread)")
    fig.tight_layout()
    fig.savefig(out / "fig9_speed.png", dpi=110)
    plt.close(fig)
    files.append(str(out / "fig9_speed.png"))
    return files


def format_table(result: dict[str, Any]) -> str:
    """Table I as text."""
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


# ------------------------------------------------------------------ commands
def _sim_from_file(path: str) -> tuple[np.ndarray, np.ndarray]:
    rec = read_recording(path)
    if rec.pose is None:
        raise MagrsError(f"--sim {path}: the simulated set needs reference poses (/frames/pose)")
    return rec.pose, rec.B


def cmd_train(args: argparse.Namespace) -> int:
    from ..learn.train import TrainConfig, train_pirnet

    rec = read_recording(args.real)
    sim = _sim_from_file(args.sim) if args.sim else None
    base = None
    if args.model:
        from ..physics.model import CalibratedModel

        base = CalibratedModel.load(args.model)
        physics_of(base, None, None, rec.rig)  # a model.json of another rig: a clear error now
    elif args.no_pretrain:
        raise MagrsError("--no-pretrain: only with --model DIR/model.json (the calibrated base)")
    cfg = TrainConfig(
        seed=args.seed,
        max_seconds=args.seconds,
        lam=args.lam,
        threads=args.threads,
        pretrain_calibrated=not args.no_pretrain,
    )
    model, hist = train_pirnet(rec, sim, config=cfg, progress=not args.quiet, log=_err, base=base)
    model.save(args.out)
    alone = "dipole" if base is None else "calibrated physics"
    print(
        f"wrote {args.out}: {model.n_parameters()} parameters, base {model.base_name}, validation RMS "
        f"{hist.best_val_rms_uT:.3f} uT ({alone} alone {hist.baseline_val_rms_uT:.3f} uT), {hist.seconds:.0f} s"
    )
    return 0


def _build(model: Any, step_mm: float, n_orientations: int, progress: bool) -> LookupTable:
    """The table of a PIRNet. Dipole base: PIRNet-corrected dipole fields,
    dipole LM. Calibrated base: (calibrated + ΔB) raw fields at t = 0, the
    calibrated-model LM (started at the true node pose, reference frame); the
    table corrects that LM's estimates."""
    if model.base is None:
        return build_lut(
            model.corrected_field,
            model.rig,
            step_mm=step_mm,
            n_orientations=n_orientations,
            model="PIRNet-corrected dipole",
            background_uT=model.background_uT,
            progress=progress,
        )
    base = model.base

    def localizer(b: np.ndarray, init: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        out = base.localize(b, init, init_in_array_frame=False)
        return np.asarray(out["pose"]), np.asarray(out["converged"], dtype=bool)

    return build_lut(
        model.corrected_field,
        model.rig,
        step_mm=step_mm,
        n_orientations=n_orientations,
        model="PIRNet-corrected calibrated physics",
        progress=progress,
        localizer=localizer,
        base_model=json.dumps(base.doc),
    )


def cmd_build_lut(args: argparse.Namespace) -> int:
    from ..learn.pirnet import load_pirnet

    model = load_pirnet(args.pirnet)
    t0 = time.perf_counter()
    lut = _build(model, args.step_mm, args.orientations, True)
    lut.save(args.out)
    nx, ny, nz, no = lut.shape
    print(
        f"wrote {args.out}: {nx}x{ny}x{nz} positions x {no} orientations ({lut.model}) "
        f"in {time.perf_counter() - t0:.1f} s"
    )
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    test = read_recording(args.test)
    lut = LookupTable.load(args.lut)
    model = phys_model = None
    if args.pirnet or args.pirnet_physics:
        from ..learn.pirnet import load_pirnet, require_torch

        model = load_pirnet(args.pirnet) if args.pirnet else None
        phys_model = load_pirnet(args.pirnet_physics) if args.pirnet_physics else None
        require_torch().set_num_threads(1)
        if model is not None and model.base is not None:
            raise MagrsError(f"--pirnet {args.pirnet}: trained on a calibrated base; pass it as --pirnet-physics")
        if phys_model is not None and phys_model.base is None:
            raise MagrsError(
                f"--pirnet-physics {args.pirnet_physics}: trained on the dipole base "
                "(train it with magrs train --model DIR/model.json), or pass it as --pirnet"
            )
    if lut.base_model is not None:
        raise MagrsError(f"--lut {args.lut}: a physics + PIRNet table; pass it as --lut-physics")
    phys_lut = LookupTable.load(args.lut_physics) if args.lut_physics else None
    if phys_lut is not None and phys_lut.base_model is None:
        raise MagrsError(
            f"--lut-physics {args.lut_physics}: a table for the dipole LM (build it from a physics + PIRNet model)"
        )
    dyn = read_recording(args.dynamic) if args.dynamic else None
    physics = None
    if args.model:
        from ..physics.model import CalibratedModel

        physics = CalibratedModel.load(args.model)
    out = Path(args.out_dir)
    res = evaluate(
        test,
        lut,
        model,
        dynamic=dyn,
        out_dir=out,
        physics=physics,
        physics_pirnet=phys_model,
        physics_lut=phys_lut,
        log=_err,
    )
    print(format_table(res))
    print(f"figures and table1.json in {out}/")
    return 0


DEMO_PHYSICS_SHARE = 0.3
"""Share of the demo's training budget that goes to the physics + PIRNet network."""


def run_demo(
    out_dir: Path,
    *,
    seconds: float = 270.0,
    seed: int = DEMO_SEED,
    physics_share: float = DEMO_PHYSICS_SHARE,
    log: Log = print,
) -> dict[str, Any]:
    """The README's main job: a measured-like rig with concealed effects, the
    simulated set, training, the table, the diagnosis, physics + PIRNet and
    the evaluation (Table I with all three families, figures).

    ``seconds`` is the training budget of both networks together:
    ``1 − physics_share`` of it for the dipole-base PIRNet, ``physics_share``
    for the physics + PIRNet one (0 skips it)."""
    from ..physics import datasets as ds
    from ..physics.effects import random_effects
    from ..learn.pirnet import require_torch
    from ..learn.train import TrainConfig, train_pirnet

    torch = require_torch()
    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rig = Rig.default()
    effects = random_effects(rig, seed, names=list(DEMO_EFFECTS))
    if not 0.0 <= physics_share < 1.0:
        raise MagrsError(f"physics_share: must be in [0, 1), got {physics_share}")
    t_dip, t_phys = seconds * (1.0 - physics_share), seconds * physics_share
    log(f"[1/6] measured-like rig: exact ring magnet + {len(effects)} concealed effects (seed {seed})")
    m = ds.measured_like(rig, effects, seed=seed)
    write_recording(out_dir / "measured.h5", m.recording)
    write_recording(out_dir / "test.h5", m.test)
    dyn = ds.dynamic_recording(
        rig, ds.circle_trajectory(500, radius_mm=82.5, z_mm=100.0), 50.0, effects, seed=seed + 100, source="measured"
    )
    dyn.background = m.recording.background
    write_recording(out_dir / "dynamic.h5", dyn)
    ds.write_truth(out_dir / "truth.json", m.truth)
    log(
        f"      {m.recording.n_frames} frames ({len(np.unique(np.asarray(m.recording.config)))} configurations), "
        f"{m.test.n_frames} test frames, {dyn.n_frames}-frame circle; effects in truth.json"
    )
    log("[2/6] simulated set (paper grid, dipole, noisy)")
    sim = ds.paper_simulated_set(rig, seed=seed)
    log(f"      {len(sim[0])} samples")
    log(f"[3/6] training PIRNet on the dipole (pretrain + fine-tune, budget {t_dip:.0f} s, 1 thread), its table")
    model, hist = train_pirnet(m.recording, sim, config=TrainConfig(seed=0, max_seconds=t_dip), log=log)
    model.save(out_dir / "pirnet.pt")
    t0 = time.perf_counter()
    lut = _build(model, 20.0, 144, True)
    lut.save(out_dir / "lut.npz")
    log(
        f"      lookup table (20 mm grid x 144 orientations): {int(np.prod(lut.shape))} nodes in "
        f"{time.perf_counter() - t0:.1f} s"
    )
    log("[4/6] diagnosing the measured recording (magrs diagnose)")
    from ..diagnose.core import diagnose

    t0 = time.perf_counter()
    diag = diagnose(m.recording)
    diag.write(out_dir / "diagnosis")
    log(
        f"      found {', '.join(e['name'] for e in diag.effects)} in {time.perf_counter() - t0:.1f} s "
        f"(chi2/dof {diag.before['chi2_per_dof']:.0f} -> {diag.after['chi2_per_dof']:.2f}); report in diagnosis/"
    )
    phys_model = phys_lut = None
    hist_p = None
    if t_phys > 0:
        log(f"[5/6] training physics + PIRNet on the calibrated model's residual (budget {t_phys:.0f} s), its table")
        phys_model, hist_p = train_pirnet(
            m.recording, None, config=TrainConfig(seed=0, max_seconds=t_phys), log=log, base=diag.model
        )
        phys_model.save(out_dir / "pirnet_physics.pt")
        t0 = time.perf_counter()
        phys_lut = _build(phys_model, 20.0, 144, True)
        phys_lut.save(out_dir / "lut_physics.npz")
        log(f"      physics lookup table: {int(np.prod(phys_lut.shape))} nodes in {time.perf_counter() - t0:.1f} s")
    else:
        log("[5/6] physics + PIRNet skipped (physics_share 0)")
    log("[6/6] evaluating (Table I, dynamic circle, speed)")
    torch.set_num_threads(1)
    res = evaluate(
        m.test,
        lut,
        model,
        dynamic=dyn,
        out_dir=out_dir,
        physics=diag.model,
        physics_pirnet=phys_model,
        physics_lut=phys_lut,
        log=log,
    )
    res["diagnosis"] = {"effects": [e["name"] for e in diag.effects], "after": diag.after}
    res["train"] = {
        "seconds": hist.seconds,
        "val_rms_uT": hist.best_val_rms_uT,
        "dipole_val_rms_uT": hist.baseline_val_rms_uT,
    }
    if hist_p is not None:
        res["train_physics"] = {
            "seconds": hist_p.seconds,
            "val_rms_uT": hist_p.best_val_rms_uT,
            "calibrated_val_rms_uT": hist_p.baseline_val_rms_uT,
        }
    res["demo_seconds"] = time.perf_counter() - t_start
    (out_dir / "table1.json").write_text(json.dumps(_jsonable(res), indent=2))
    return res


def cmd_demo(args: argparse.Namespace) -> int:
    out = Path(args.out_dir)
    res = run_demo(out, seconds=args.seconds, physics_share=args.physics_share, log=_err)
    print()
    print("TABLE I (measured-like test set, 147 poses x 5 frames)")
    print(format_table(res))
    print(
        f"demo finished in {res['demo_seconds']:.0f} s; figures (fig4-fig9 PNG), table1.json, model and table in {out}/"
    )
    return 0


def add_pirnet_commands(sub: Any) -> None:
    """Add ``train``, ``build-lut``, ``evaluate``, ``demo`` and the
    ``--pirnet/--lut`` options of ``localize`` to the CLI's subparsers."""
    tr = sub.add_parser("train", help="train PIRNet: pretrain on the simulated set, fine-tune on a measured recording")
    tr.add_argument("--real", required=True, help="measured recording with reference poses (and /frames/config)")
    tr.add_argument("--out", required=True, help="model file to write (.pt)")
    tr.add_argument("--sim", help="simulated set (recording with poses); default: generated for the rig")
    tr.add_argument(
        "--model",
        help="calibrated model of magrs diagnose (DIR/model.json) as the base: physics + PIRNet learns its residual "
        "(raw readings; pretraining on data simulated from the calibrated model)",
    )
    tr.add_argument(
        "--no-pretrain",
        action="store_true",
        help="with --model: skip the pretraining and fine-tune for the whole budget",
    )
    tr.add_argument("--seconds", type=float, default=270.0, help="training time budget (s)")
    tr.add_argument("--lam", type=float, default=0.02, help="weight of the divergence term (lambda of eq. 11)")
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    tr.add_argument("--quiet", action="store_true", help="no progress bars")
    tr.set_defaults(func=cmd_train)

    bl = sub.add_parser("build-lut", help="build the pose-correction lookup table from a PIRNet model")
    bl.add_argument(
        "--pirnet",
        required=True,
        help="model file (.pt); one trained with --model gives a physics + PIRNet table (calibrated-model LM)",
    )
    bl.add_argument("--out", required=True, help="table to write (.npz)")
    bl.add_argument("--step-mm", type=float, default=20.0, help="grid step (mm)")
    bl.add_argument("--orientations", type=int, default=144, help="orientation slots (Fibonacci sphere)")
    bl.set_defaults(func=cmd_build_lut)

    ev = sub.add_parser(
        "evaluate", help="Table I: baseline vs PIRNet (LUT, direct) vs calibrated physics vs physics + PIRNet"
    )
    ev.add_argument("test", help="test recording with reference poses")
    ev.add_argument("--lut", required=True, help="lookup table (.npz) of a dipole-base PIRNet")
    ev.add_argument("--pirnet", help="dipole-base model (.pt) for the direct variant")
    ev.add_argument("--dynamic", help="tracked trajectory recording with reference poses (III-D)")
    ev.add_argument("--out-dir", default="magrs-evaluate", help="where figures and table1.json go")
    ev.add_argument("--model", help="also the calibrated physics of magrs diagnose (DIR/model.json)")
    ev.add_argument(
        "--pirnet-physics",
        help="physics + PIRNet model (.pt, magrs train --model): LM on calibrated + its correction "
        "(its base is the calibrated model when --model is not given)",
    )
    ev.add_argument("--lut-physics", help="physics + PIRNet lookup table (.npz, build-lut of a --pirnet-physics model)")
    ev.set_defaults(func=cmd_evaluate)

    de = sub.add_parser("demo", help="the whole method end to end on a simulated measured-like rig")
    de.add_argument("--out-dir", default="magrs-demo", help="where recordings, model, table and figures go")
    de.add_argument("--seconds", type=float, default=270.0, help="training time budget of both networks (s)")
    de.add_argument(
        "--physics-share",
        type=float,
        default=DEMO_PHYSICS_SHARE,
        help="share of --seconds for the physics + PIRNet network (0: skip it)",
    )
    de.set_defaults(func=cmd_demo)

    lo = sub.choices.get("localize")
    if lo is not None:
        lo.add_argument("--pirnet", help="PIRNet model (.pt): LM on the corrected model unless --lut is given")
        lo.add_argument("--lut", help="lookup table (.npz): correct the dipole estimates")
