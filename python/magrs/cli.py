"""The ``magrs`` command line.

magrs localize REC.h5 --out POSES.h5 [--track] [--fit-background] ...
magrs bench [--frames N] [--scipy-frames M] [--json FILE]
magrs rig [--out RIG.toml]          # write the paper's default rig as TOML
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np

from .errors import MagrsError
from .io import read_recording, write_poses
from .localization import localize, pose_errors
from .rig import Rig


def _progress(total: int, desc: str):  # type: ignore[no-untyped-def]
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="frame", disable=None, file=sys.stderr, leave=False)


def cmd_localize(args: argparse.Namespace) -> int:
    rec = read_recording(args.recording)
    rig = Rig.load(args.rig) if args.rig else rec.rig
    if rig.n_sensors != rec.rig.n_sensors:
        raise MagrsError(f"--rig: {rig.n_sensors} sensors but the recording has {rec.rig.n_sensors}")
    t_total = rec.n_frames
    chunk = max(1, int(args.chunk))
    poses = np.full((t_total, 6), np.nan)
    resid = np.full(t_total, np.nan)
    conv = np.zeros(t_total, dtype=bool)
    cov = np.full((t_total, 6, 6), np.nan)
    prev: Optional[np.ndarray] = None
    t0 = time.perf_counter()
    skipped = 0
    with _progress(t_total, "localize") as bar:
        for s in range(0, t_total, chunk):
            e = min(t_total, s + chunk)
            b = rec.B[s:e]
            # frames with too few readings get NaN rows, never abort the file
            enough = (
                np.sum(np.isfinite(b) & (np.abs(np.nan_to_num(b)) < rig.sensor.range_uT), axis=(1, 2))
                >= 5 + 3 * args.fit_background + args.fit_strength
            )
            idx = np.flatnonzero(enough)
            skipped += int((~enough).sum())
            if idx.size:
                res = localize(
                    b[idx],
                    rig,
                    init=prev if args.track else None,
                    track=args.track,
                    fit_strength=args.fit_strength,
                    fit_background=args.fit_background,
                    threads=args.threads,
                )
                poses[s + idx] = res.pose
                resid[s + idx] = res.residual_uT
                conv[s + idx] = res.converged
                cov[s + idx] = res.covariance
                prev = res.pose[-1]
            bar.update(e - s)
    dt = time.perf_counter() - t0
    model = "dipole" + (" +background" if args.fit_background else "") + (" +strength" if args.fit_strength else "")
    write_poses(args.out, poses, resid, conv, covariance=cov, model=model)
    print(f"{args.recording}: {t_total} frames, {conv.sum()} converged, {skipped} without enough readings")
    print(
        f"  median residual {np.nanmedian(resid):.3f} uT, {dt / max(t_total, 1) * 1e6:.1f} us/frame "
        f"({'tracking' if args.track else 'multi-start'})"
    )
    if rec.pose is not None:
        known = ~np.any(np.isnan(rec.pose), axis=1) & ~np.any(np.isnan(poses), axis=1)
        if known.any():
            pe, oe = pose_errors(poses[known], rec.pose[known])
            print(
                f"  against the reference poses: mean position error {pe.mean():.3f} mm, "
                f"mean orientation error {oe.mean():.3f} deg ({known.sum()} frames)"
            )
    print(f"  wrote {args.out}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from .bench import run

    fig = run(n_frames=args.frames, scipy_frames=args.scipy_frames, seed=args.seed)
    if args.json:
        Path(args.json).write_text(json.dumps(fig, indent=2))
        print(f"wrote {args.json}")
    return 0


def cmd_rig(args: argparse.Namespace) -> int:
    rig = Rig.default()
    if args.out:
        rig.save(args.out)
        print(f"wrote {args.out}")
    else:
        import tomli_w

        sys.stdout.write(tomli_w.dumps(rig.to_dict()))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="magrs", description="Track a permanent magnet with a magnetometer array.")
    sub = p.add_subparsers(dest="command", required=True)

    lo = sub.add_parser("localize", help="estimate the magnet pose of every frame of a recording")
    lo.add_argument("recording", help="recording file (HDF5, FORMAT.md section 1)")
    lo.add_argument("--out", required=True, help="pose estimates to write (HDF5, FORMAT.md section 4)")
    lo.add_argument("--rig", help="rig TOML overriding the rig stored in the recording")
    lo.add_argument("--track", action="store_true", help="warm-start each frame from the previous one")
    lo.add_argument("--fit-strength", action="store_true", help="estimate the magnet strength per frame")
    lo.add_argument("--fit-background", action="store_true", help="estimate a uniform background field per frame")
    lo.add_argument("--threads", type=int, default=None, help="worker threads (default: all cores)")
    lo.add_argument("--chunk", type=int, default=4096, help="frames per batch (progress granularity)")
    lo.set_defaults(func=cmd_localize)

    be = sub.add_parser("bench", help="time the localiser against scipy on the same frames")
    be.add_argument("--frames", type=int, default=2000)
    be.add_argument("--scipy-frames", type=int, default=200)
    be.add_argument("--seed", type=int, default=0)
    be.add_argument("--json", help="also write the figures as JSON")
    be.set_defaults(func=cmd_bench)

    rg = sub.add_parser("rig", help="print or write the paper's default rig as TOML")
    rg.add_argument("--out", help="file to write")
    rg.set_defaults(func=cmd_rig)
    return p


def main(argv: Optional[list[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except MagrsError as e:
        print(f"magrs {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"magrs {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
