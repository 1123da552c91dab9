"""The ``magrs`` command line.

magrs localize REC.h5 --out POSES.h5 [--track] [--fit-background] ...
magrs bench [--frames N] [--scipy-frames M] [--serial SECONDS] [--pirnet PT] [--json FILE]
magrs rig [NAME | --from FILE] [--out RIG.toml] [--summary]   # a rig as TOML
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Optional

import numpy as np

from .. import __version__
from ..errors import MagrsError
from ..io import atomic_output, read_recording, write_poses
from ..rig import Rig
from ..solve.localization import pose_errors
from .csv_import import add_import_csv_command
from .hardware import add_serial_commands
from .ml import add_pirnet_commands
from .outputs import check_output, check_output_folder, write_json
from .pipeline_flags import build_tracker, flag_errors


def report_against_reference(reference: Optional[np.ndarray], poses: np.ndarray) -> None:
    """Print the mean errors of ``poses`` against a recording's reference poses (where both are known)."""
    if reference is None:
        return
    known = np.all(np.isfinite(reference), axis=1) & np.all(np.isfinite(poses), axis=1)
    if known.any():
        pe, oe = pose_errors(poses[known], reference[known])
        print(
            f"  against the reference poses: mean position error {pe.mean():.3f} mm, "
            f"mean orientation error {oe.mean():.3f} deg ({known.sum()} frames)"
        )


def _progress(total: int, desc: str):  # type: ignore[no-untyped-def]
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="frame", disable=None, file=sys.stderr, leave=False)


def fitted_items(tracker: Any, res: Any) -> dict[str, np.ndarray]:
    """The fitted strength (relative to nominal) and background of the poses file (FORMAT section 4), as fitted."""
    items: dict[str, np.ndarray] = {}
    n = len(res)
    if tracker.model is not None:  # re-fitted once over the batch: the same value on every frame
        ms, bf = tracker.model.effect("moment_scale"), tracker.model.effect("background_field")
        if tracker.fit_strength and ms is not None:
            items["strength"] = np.full(n, float(ms["params"]["scale"]))
        if tracker.fit_background and bf is not None:
            items["background_uT"] = np.tile(np.asarray(bf["params"]["field_uT"], dtype=np.float64), (n, 1))
        return items
    if tracker.fit_strength:
        items["strength"] = res.strength / tracker.rig.magnet.strength_uT_mm3
    if tracker.fit_background:
        items["background_uT"] = res.background_uT
    return items


def cmd_localize(args: argparse.Namespace) -> int:
    inputs = (args.recording, args.rig, args.model, getattr(args, "lut", None), getattr(args, "pirnet", None))
    check_output(args.out, *inputs)
    rec = read_recording(args.recording)
    rig = Rig.load(args.rig) if args.rig else rec.rig
    if rig.n_sensors != rec.rig.n_sensors:
        raise MagrsError(f"--rig: {rig.n_sensors} sensors but the recording has {rec.rig.n_sensors}")
    if getattr(args, "magnets", 1) != 1:
        return _localize_multi(args, rec, rig)
    if rig.n_magnets > 1 or (rec.pose is not None and rec.pose.ndim == 3):
        k = rec.pose.shape[1] if rec.pose is not None and rec.pose.ndim == 3 else rig.n_magnets
        raise MagrsError(f"--magnets: the recording holds {k} magnets; give --magnets {k} (or auto; docs/multi.md)")
    tracker = build_tracker(rig, args)
    bg = None if tracker.raw_readings else rec.background_mean_uT()
    null_bg = rec.background_mean_uT() if tracker.raw_readings and tracker.model is None else None
    t0 = time.perf_counter()
    with _progress(rec.n_frames, "localize") as bar:
        try:
            res = tracker.localize(rec.B, rec.t if tracker.model is not None else None, track=args.track,
                                   background_uT=bg, chunk=args.chunk, progress=bar.update,
                                   null_background_uT=null_bg)  # fmt: skip
        except MagrsError as e:
            raise flag_errors(e) from None
    dt = time.perf_counter() - t0
    write_poses(
        args.out,
        res.pose,
        res.residual_uT,
        res.converged,
        covariance=res.covariance,
        model=tracker.label,
        frame=tracker.frame,
        present=res.present,
        fit_ok=res.fit_ok,
        **fitted_items(tracker, res),
    )
    n, solved = rec.n_frames, int(np.isfinite(res.chi2).sum()) if res.chi2 is not None else 0
    readings = "raw readings" if tracker.raw_readings else "background: " + (
        "recording's block" if bg is not None else "stored with the model" if tracker.stored_background() is not None
        else "none")  # fmt: skip
    print(f"{args.recording}: {n} frames ({tracker.label}; {readings}; poses in the {tracker.frame} frame)")
    print(f"  {int(res.converged.sum())} converged, {n - solved} without a solution", end="")
    print(f", {tracker.outside_table} outside the table" if tracker.correction == "lut" else "")
    print(summary_line(res, solved, tracker.bounded))
    print(f"  median residual {np.nanmedian(res.residual_uT) if solved else float('nan'):.3f} uT, "
          f"{dt / max(n, 1) * 1e6:.1f} us/frame ({'tracking' if args.track else 'multi-start'})")  # fmt: skip
    report_against_reference(rec.pose, res.pose)
    print(f"  wrote {args.out}")
    return 0


def _localize_multi(args: argparse.Namespace, rec: Any, rig: Rig) -> int:
    """``magrs localize --magnets K``: K magnets per frame (docs/multi.md)."""
    from ..solve.multi import localize_multi

    tracker = build_tracker(rig, args)
    t0 = time.perf_counter()
    res: Any
    if args.magnets == "auto":
        res = localize_multi(rec.B, rig, "auto", track=args.track, model=tracker.source,
                             fit_strength=tracker.fit_strength, fit_background=tracker.fit_background,
                             threads=tracker.threads)  # fmt: skip
    else:
        res = tracker.localize(rec.B, track=args.track)
    dt = time.perf_counter() - t0
    k = res.n_magnets
    nominal = np.array([m.strength_uT_mm3 for m in (rig.magnets if len(rig.magnets) == k else [rig.magnet] * k)])
    write_poses(args.out, res.pose, res.residual_uT, res.converged, covariance=res.covariance,
                covariance_joint=res.covariance_joint if k > 1 else None, model=tracker.label + f" x{k} magnets",
                frame="array", fit_ok=res.fit_ok,
                strength=res.strength / nominal if res.fitted_strength and k > 1 else None)  # fmt: skip
    n = rec.n_frames
    est = " (estimated from the data)" if res.n_magnets_estimated else ""
    print(f"{args.recording}: {n} frames, {k} magnets{est} ({tracker.label}; poses in the array frame)")
    not_ok = n - int(res.fit_ok.sum())
    print(f"  {int(res.converged.sum())} converged, {not_ok} not ok (residual above the noise floor)")
    print(f"  median residual {np.nanmedian(res.residual_uT):.3f} uT, {dt / max(n, 1) * 1e6:.1f} us/frame "
          f"({'tracking' if args.track else 'multi-start'})")  # fmt: skip
    if rec.pose is not None and rec.pose.shape[1:] == res.pose.shape[1:]:
        from ..solve.multi import matched_errors

        pe, oe = matched_errors(res.pose, rec.pose)
        print(f"  against the reference poses (best permutation): mean position error {np.nanmean(pe):.3f} mm, "
              f"mean orientation error {np.nanmean(oe):.3f} deg")  # fmt: skip
    print(f"  wrote {args.out}")
    return 0


def summary_line(res: Any, solved: int, bounded: bool) -> str:
    """The per-frame answers of ``magrs localize`` in one line: absent, not ok, outside."""
    absent = solved - int(np.count_nonzero(res.present))
    return (
        f"  {absent} absent (no magnet detected), {solved - int(np.count_nonzero(res.fit_ok))} not ok "
        f"(residual above the noise floor), {int(np.count_nonzero(res.outside))} outside the workspace"
        + (" (kept on its box: --bounded)" if bounded else "")
    )


def cmd_diagnose(args: argparse.Namespace) -> int:
    from ..diagnose.core import diagnose

    check_output_folder(args.out, ("report.json", "report.html", "model.json"), args.recording, args.rig, args.sim)
    rec = read_recording(args.recording)
    rig = Rig.load(args.rig) if args.rig else None
    sim = read_recording(args.sim).B if args.sim else None
    t0 = time.perf_counter()
    d = diagnose(
        rec,
        rig=rig,
        sim=sim,
        blind=args.blind,
        nominal=args.nominal,
        progress=(lambda s: print(s, file=sys.stderr)) if not args.quiet else None,
    )
    paths = write_diagnosis(d, args.out)
    print(f"{args.recording}: diagnosed in {time.perf_counter() - t0:.1f} s ({d.mode})")
    print(f"  noise floor {d.noise_floor_uT:.3f} uT ({d.noise_source})")
    print(f"  where: {d.locate['summary']}")
    print(
        f"  fit: RMS per reading {d.before['rms_uT']:.3f} -> {d.after['rms_uT']:.3f} uT "
        f"(of the configuration means {d.before.get('rms_uT_config_means', 0):.3f} -> "
        f"{d.after.get('rms_uT_config_means', 0):.3f} uT), "
        f"chi2/dof {d.before['chi2_per_dof']:.1f} -> {d.after['chi2_per_dof']:.2f}"
    )
    for e in d.effects:
        where = f" (sensors {e['sensors']})" if e["sensors"] else ""
        ev = e["evidence"]
        why = (
            f"{ev['clipped_readings']:.0f} readings at the rail"
            if "clipped_readings" in ev
            else f"dBIC {ev.get('delta_bic', 0):.0f}"
        )
        print(f"  found {e['name']}{where}: {why}")
    for p in d.confounded:
        print(f"  confounded: {' vs '.join(p)} (the data cannot tell them apart)")
    for g in d.gauge:
        print(f"  not observable: {g}")
    if d.unexplained["significant"]:
        print(f"  unexplained: {d.unexplained['description']}")
    if d.localization:
        lo = d.localization
        print(
            f"  held-out localisation: {lo['before']['pos_mm']:.3f} -> {lo['after']['pos_mm']:.3f} mm, "
            f"{lo['before']['ori_deg']:.3f} -> {lo['after']['ori_deg']:.3f} deg (CRB {lo['crb_pos_mm']:.3f} mm)"
        )
    print(f"  wrote {paths['report']}, {paths['html']}, {paths['model']}")
    return 0


def write_diagnosis(d: Any, out: str) -> dict[str, Path]:
    """Write a diagnosis as a whole: every file into a temporary folder beside ``out``
    first, then each renamed into ``out`` (a run killed before leaves the old report as it was)."""
    folder = Path(out)
    tmp = Path(tempfile.mkdtemp(dir=folder.resolve().parent, prefix=f".{folder.name}.partial-"))
    try:
        written = d.write(tmp)
        folder.mkdir(exist_ok=True)
        paths = {k: folder / v.name for k, v in written.items()}
        for k, v in written.items():
            os.replace(v, paths[k])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return paths


def cmd_bench(args: argparse.Namespace) -> int:
    from ..evaluate.bench import run

    if args.json:
        check_output(args.json, flag="--json")
    serial = None
    if args.serial:
        from .bench_serial import serial_row

        serial = serial_row(args.serial)
    fig = run(
        n_frames=args.frames,
        scipy_frames=args.scipy_frames,
        seed=args.seed,
        model_frames=args.model_frames,
        exact_frames=args.exact_frames,
        model=args.model,
        pirnet=args.pirnet,
        serial=serial,
    )
    if args.json:
        write_json(args.json, fig)
        print(f"wrote {args.json}")
    return 0


def rig_summary(rig: Rig) -> str:
    """A few lines a user reads to check a rig: sensors, layout, axes, specs, magnet, workspace."""
    assert rig.workspace is not None
    layout = f"grid {rig.grid_shape[0]}x{rig.grid_shape[1]}" if rig.grid_shape else "not a grid (point set)"
    if rig.grid_shape and not rig.grid_in_order:
        layout += " (inferred; sensors in another order)"
    turned = "array axes" if rig.rotations is None else "own axes (per-sensor orientations)"
    spec = (
        f"range {np.unique(rig.range_uT_axes).tolist()} uT, LSB {np.unique(rig.lsb_uT_axes).tolist()} uT, "
        f"noise {np.unique(rig.noise_uT_axes).tolist()} uT"
    )
    m = rig.magnet
    return "\n".join(
        [
            f"rig {rig.name}: {rig.n_sensors} sensors, {layout}, span {rig.span_mm:.1f} mm",
            f"  readings in {turned}; {spec}",
            f"  magnet {m.shape}, moment {m.moment:.4g} A m^2",
            f"  workspace {list(rig.workspace.min_mm)} .. {list(rig.workspace.max_mm)} mm",
        ]
    )


def cmd_rig(args: argparse.Namespace) -> int:
    if args.out:
        check_output(args.out, args.source)
    if args.source:
        path = Path(args.source)
        rig = read_recording(path).rig if path.suffix.lower() in (".h5", ".hdf5") else Rig.load(path)
    else:
        rig = Rig.named(args.name)
    if args.summary:
        print(rig_summary(rig), file=sys.stderr if not args.out else sys.stdout)
    if args.out:
        import tomli_w

        with atomic_output(args.out) as tmp:
            tmp.write_text(tomli_w.dumps(rig.to_dict()))
        print(f"wrote {args.out}")
    else:
        import tomli_w

        sys.stdout.write(tomli_w.dumps(rig.to_dict()))
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    from ..io import write_recording
    from ..physics import datasets as ds
    from ..physics.effects import random_effects

    effects_file = args.effects[1:] if args.effects and args.effects.startswith("@") else None
    for flag in ("out", "truth", "test_out"):
        if getattr(args, flag):
            check_output(getattr(args, flag), args.rig, effects_file, flag="--" + flag.replace("_", "-"))
    if len({Path(p).resolve() for p in (args.out, args.truth, args.test_out) if p}) < sum(
        1 for p in (args.out, args.truth, args.test_out) if p
    ):
        raise MagrsError("--out, --truth and --test-out: must be three different files")
    rig = Rig.load(args.rig) if args.rig else Rig.default()
    t0 = time.perf_counter()
    if args.dataset == "paper-sim":
        poses, b = ds.paper_simulated_set(rig, noise=not args.no_noise, seed=args.seed)
        ds.write_simulated_set(args.out, rig, poses, b, progress=True)
        print(
            f"wrote {args.out}: {len(poses)} simulated samples (dipole{'' if args.no_noise else ', noisy'}) "
            f"in {time.perf_counter() - t0:.1f} s"
        )
        return 0
    if args.conceal_random is not None:
        if args.effects:
            raise MagrsError("--effects and --conceal-random exclude each other")
        effects = random_effects(rig, args.conceal_random, dynamic=args.dataset == "trajectory")
        seed = args.conceal_random
    else:
        effects = ds.parse_effects(args.effects, rig, args.seed)
        seed = args.seed
    if args.dataset == "measured":
        m = ds.measured_like(
            rig,
            effects,
            seed=seed,
            n_configs=args.configs,
            repeats=args.repeats,
            n_test=args.test_poses,
            model=args.model,
        )
        write_recording(args.out, m.recording)
        print(f"wrote {args.out}: {m.recording.n_frames} frames ({args.configs} configurations x {args.repeats})")
        if args.test_out:
            write_recording(args.test_out, m.test)
            print(f"wrote {args.test_out}: {m.test.n_frames} test frames ({args.test_poses} poses)")
        truth = m.truth
    else:
        n = round(args.seconds * args.rate)
        if n < 2:
            raise MagrsError("--seconds x --rate must give at least 2 frames")
        if args.kind == "circle":
            poses = ds.circle_trajectory(n, revolutions=args.revolutions)
        else:
            poses = ds.random_walk(rig, n, args.rate, seed=seed)
        rec = ds.dynamic_recording(rig, poses, args.rate, effects, model=args.model, seed=seed)
        write_recording(args.out, rec)
        print(f"wrote {args.out}: {n} frames of a {args.kind} trajectory at {args.rate:g} Hz")
        truth = {
            "format": ds.TRUTH_FORMAT,
            "version": 1,
            "seed": seed,
            "model": args.model,
            "effects": [e.to_dict() for e in effects],
            "noise_uT": rig.sensor.noise_uT,
        }
    if args.truth:
        ds.write_truth(args.truth, truth)
        print(f"wrote {args.truth} (the effects the recording holds)")
    elif args.conceal_random is None and effects:
        print("effects: " + ", ".join(e.name for e in effects))
    return 0


def _simulate_any(args: argparse.Namespace) -> int:
    """``magrs simulate``: K > 1 magnets (``--magnets``) or the one-magnet datasets."""
    if args.magnets == 1:
        return cmd_simulate(args)
    check_output(args.out, args.rig)
    return _simulate_multi(args, Rig.load(args.rig) if args.rig else Rig.default())


def _simulate_multi(args: argparse.Namespace, rig: Rig) -> int:
    """``magrs simulate trajectory --magnets K``: K magnets on circles at different heights and phases."""
    import dataclasses

    from ..io import Recording, write_recording
    from ..physics import datasets as ds

    k = int(args.magnets)
    if args.dataset != "trajectory" or args.kind != "circle" or args.effects or args.conceal_random is not None:
        raise MagrsError("--magnets: K > 1 magnets simulate a circle trajectory without --effects")
    n = round(args.seconds * args.rate)
    if n < 2:
        raise MagrsError("--seconds x --rate must give at least 2 frames")
    base = ds.circle_trajectory(n, revolutions=args.revolutions)
    assert rig.workspace is not None
    lo, hi = rig.workspace.as_array()
    poses = np.repeat(base[:, None], k, axis=1)
    for j in range(k):
        shift = round(j * n / k)
        poses[:, j] = np.roll(base, shift, axis=0)
        poses[:, j, 2] = lo[2] + (hi[2] - lo[2]) * (j + 0.5) / k
    mrig = rig if len(rig.magnets) == k else dataclasses.replace(rig, magnets=[rig.magnet] * k)
    from ..physics.simulation import simulate

    b = simulate(mrig, poses, args.model, noise=not args.no_noise, seed=args.seed, clip=True)
    write_recording(args.out, Recording(rig=mrig, t=np.arange(n) / args.rate, B=b, pose=poses))
    print(f"wrote {args.out}: {n} frames of {k} magnets on circles at {args.rate:g} Hz")
    return 0


def _add_localize(sub: Any) -> None:
    lo = sub.add_parser("localize", help="estimate the magnet pose of every frame of a recording")
    lo.add_argument("recording", help="recording file (HDF5, FORMAT.md section 1)")
    lo.add_argument("--out", required=True, help="pose estimates to write (HDF5, FORMAT.md section 4)")
    lo.add_argument("--rig", help="rig TOML overriding the rig stored in the recording")
    lo.add_argument(
        "--model",
        default="dipole",
        help="source model: dipole (default), octupole, exact (the recording's magnet body), "
        "or a calibrated model.json written by magrs diagnose",
    )
    lo.add_argument("--track", action="store_true", help="warm-start each frame from the previous one")
    lo.add_argument("--fit-strength", action="store_true", help="estimate the magnet strength per frame")
    lo.add_argument("--fit-background", action="store_true", help="estimate a uniform background field per frame")
    lo.add_argument("--threads", type=int, default=None, help="worker threads (default: all cores)")
    lo.add_argument("--chunk", type=int, default=4096, help="frames per batch (progress granularity)")
    lo.add_argument(
        "--bounded", action="store_true", help="keep every pose inside the workspace box (else flagged outside)"
    )
    lo.add_argument("--magnets", type=_magnets_arg, default=1, metavar="K",
                    help="K magnets at once (default 1), or 'auto': K from the data (docs/multi.md)")  # fmt: skip
    lo.set_defaults(func=cmd_localize)


def _magnets_arg(value: str) -> Any:
    """``--magnets``: an integer K >= 1 or ``auto``."""
    if value == "auto":
        return value
    try:
        k = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer K >= 1 or 'auto', got {value!r}") from None
    if k < 1:
        raise argparse.ArgumentTypeError(f"expected K >= 1, got {k}")
    return k


def _add_bench(sub: Any) -> None:
    be = sub.add_parser("bench", help="time the localiser against scipy on the same frames")
    be.add_argument("--frames", type=int, default=2000)
    be.add_argument("--scipy-frames", type=int, default=200)
    be.add_argument("--seed", type=int, default=0)
    be.add_argument("--model-frames", type=int, default=500, help="frames of the calibrated-model rows")
    be.add_argument("--exact-frames", type=int, default=200, help="frames of the exact-ring rows")
    be.add_argument("--model", help="calibrated model.json for its rows (default: a built-in one)")
    be.add_argument("--pirnet", help="trained PIRNet (.pt) for the PIRNet-direct row (else skipped)")
    serial_help = "also time the serial packet-to-pose path for SECONDS (emulator, pseudo-terminal)"
    be.add_argument("--serial", type=float, default=0.0, metavar="SECONDS", help=serial_help)
    be.add_argument("--json", help="also write the figures as JSON")
    be.set_defaults(func=cmd_bench)


def _add_simulate(sub: Any) -> None:
    si = sub.add_parser(
        "simulate",
        help="generate datasets: the paper's simulated set, measured-like recordings, trajectories",
        description="paper-sim: the 58,320-sample dipole set; measured: 288 configurations x 50 repeats of the "
        "exact magnet plus effects, with a 147-pose test set; trajectory: a circle or random walk.",
    )
    si.add_argument("dataset", choices=["paper-sim", "measured", "trajectory"])
    si.add_argument("--out", required=True, help="recording to write (HDF5)")
    si.add_argument("--rig", help="rig TOML (default: the paper's rig)")
    si.add_argument("--seed", type=int, default=0)
    si.add_argument("--no-noise", action="store_true", help="paper-sim: no synthetic noise")
    si.add_argument(
        "--model",
        default="exact",
        choices=["dipole", "octupole", "exact"],
        help="source model of measured/trajectory data (default: exact)",
    )
    si.add_argument("--effects", help="comma-separated catalogue names (parameters drawn from --seed), or @FILE.json")
    si.add_argument(
        "--conceal-random",
        type=int,
        metavar="SEED",
        help="a random set of effects drawn from SEED; the recording does not say which",
    )
    si.add_argument("--truth", help="write the effects held by the recording here (JSON)")
    si.add_argument("--test-out", help="measured: also write the 147-pose test set here")
    si.add_argument("--configs", type=int, default=288)
    si.add_argument("--repeats", type=int, default=50)
    si.add_argument("--test-poses", type=int, default=147)
    si.add_argument("--kind", default="circle", choices=["circle", "random-walk"], help="trajectory kind")
    si.add_argument("--rate", type=float, default=100.0, help="trajectory frame rate, Hz")
    si.add_argument("--seconds", type=float, default=10.0, help="trajectory duration, s")
    si.add_argument("--revolutions", type=float, default=1.0, help="circle: turns over the duration")
    si.add_argument("--magnets", type=int, default=1, metavar="K", help="trajectory: K magnets (default 1)")
    si.set_defaults(func=_simulate_any)


def _add_diagnose(sub: Any) -> None:
    dg = sub.add_parser(
        "diagnose",
        help="locate the sim-vs-real mismatch, name the physics left out, model it, show the fit improve",
    )
    dg.add_argument("recording", help="recording (HDF5), with reference poses unless --blind")
    dg.add_argument("--out", required=True, help="output folder: report.json, report.html, model.json")
    dg.add_argument("--rig", help="nominal rig TOML (default: the rig stored in the recording)")
    dg.add_argument("--sim", help="your own simulated readings at the same poses (a recording file)")
    dg.add_argument("--nominal", default="dipole", choices=["dipole", "octupole", "exact"], help="nominal source model")
    dg.add_argument("--blind", action="store_true", help="no reference poses: estimate them with the nominal model")
    dg.add_argument("--quiet", action="store_true", help="no progress messages")
    dg.set_defaults(func=cmd_diagnose)


def _add_rig(sub: Any) -> None:
    rg = sub.add_parser("rig", help="print or write a rig as TOML (default: the paper's)")
    rg.add_argument(
        "name", nargs="?", default="paper-5x5", help="built-in rig: paper-5x5 (default), patch-4x4-bent or mlx-10"
    )
    rg.add_argument("--from", dest="source", metavar="FILE", help="the rig of a recording (.h5) or a rig TOML")
    rg.add_argument("--summary", action="store_true", help="also print a short human summary")
    rg.add_argument("--out", help="file to write")
    rg.set_defaults(func=cmd_rig)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="magrs", description="Track a permanent magnet with a magnetometer array.")
    p.add_argument("--version", action="version", version=f"magrs {__version__}", help="print the version and exit")
    sub = p.add_subparsers(dest="command", required=True)

    _add_localize(sub)
    _add_bench(sub)
    _add_simulate(sub)
    add_import_csv_command(sub)
    _add_diagnose(sub)
    _add_rig(sub)
    add_serial_commands(sub)
    add_pirnet_commands(sub)
    return p


def main(argv: Optional[list[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except MagrsError as e:
        print(f"magrs {args.command}: error: {_one_line(str(e))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"magrs {args.command}: interrupted", file=sys.stderr)
        return 130
    except MemoryError:
        print(f"magrs {args.command}: error: out of memory (give a smaller input or fewer frames)", file=sys.stderr)
        return 2
    except OSError as e:  # a file or device the command could not use
        where = f" {e.filename}" if getattr(e, "filename", None) else ""
        print(f"magrs {args.command}: error:{where} {e.strerror or e}", file=sys.stderr)
        return 2
    except Exception as e:
        if os.environ.get("MAGRS_TRACEBACK"):
            raise
        print(f"magrs {args.command}: internal error: {type(e).__name__}: {_one_line(str(e))} "
              "(please report it; MAGRS_TRACEBACK=1 shows where)", file=sys.stderr)  # fmt: skip
        return 1


def _one_line(msg: str) -> str:
    return " ".join(msg.split())


if __name__ == "__main__":  # pragma: no cover  (python -m magrs.cli runs cli/__main__.py)
    sys.exit(main())
