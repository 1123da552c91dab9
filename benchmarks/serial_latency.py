"""Packet-to-pose latency of live tracking through a pseudo-terminal, one and K magnets.

Runs ``magrs emulate`` (a separate process, like a real microcontroller) at
``--rate`` Hz on the paper's circle into a new pseudo-terminal, tracks it
in this process with :func:`magrs.hardware.live.track` (the pipeline: warm-started LM, first
frame cold) and prints the latency distribution, measured from the read that
completed each packet (its ``0x00`` delimiter) to the pose, and the frames lost.
``--magnets 1,2`` (the default) runs one row per K in the same run: K magnets
(``magrs emulate --magnets K``: circles a phase 2 pi / K apart at the workspace's
height slices) tracked with ``n_magnets=K`` (identities kept), with the mean
position error against the emulator's truth after the first frame's permutation; ``step us``
is the median cost of ``Tracker(n_magnets=K).step`` alone on the same circle's frames (no port).

    python benchmarks/serial_latency.py [--seconds 20] [--rate 200] [--protocol binary] [--magnets 1,2]
                                        [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import subprocess
import sys
import time
from typing import Any

import numpy as np

import magrs
from magrs.hardware import latency_stats, track
from magrs.hardware.emulator import trajectory_poses
from magrs.solve.multi import best_permutation, identity_swaps


def run(k: int, args: argparse.Namespace) -> dict[str, Any]:
    """One row: ``magrs emulate --magnets k`` tracked for ``--seconds`` with ``n_magnets=k``."""
    n = round(args.seconds * args.rate)
    exe = shutil.which("magrs")
    cmd = [exe] if exe else [sys.executable, "-m", "magrs.cli"]
    cmd += ["emulate", "--rate", str(args.rate), "--frames", str(n + round(args.rate)), "--protocol", args.protocol]
    cmd += ["--trajectory", args.trajectory, "--magnets", str(k)]
    rig = magrs.Rig.default()
    seqs: list[int] = []
    poses: list[np.ndarray] = []
    keep = lambda tp, _f: (seqs.append(tp.seq), poses.append(tp.pose))  # noqa: E731
    emu = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert emu.stdout is not None
        line = emu.stdout.readline()
        if not line.startswith("PORT "):
            raise SystemExit(f"emulator failed: {line}{emu.stderr.read() if emu.stderr else ''}")
        res = track(line.split()[1], rig, n_magnets=k, frames=n, protocol=args.protocol, on_pose=keep)
    finally:
        emu.terminate()
        emu.wait(timeout=10)
    row: dict[str, Any] = {"magnets": k, "frames": res.frames, "latency_us": latency_stats(res.latency_us),
                           "over_1ms": int(np.sum(res.latency_us > 1000)), "lost_frames": res.counters.lost_frames,
                           "counters": res.counters.as_dict()}  # fmt: skip
    if args.trajectory in ("circle", "static") and poses:
        est = np.array(poses).reshape(len(poses), k, 6)
        ref = trajectory_poses(rig, args.trajectory, np.array(seqs) / args.rate, k).reshape(len(poses), k, 6)
        perm, _ = best_permutation(est[0], ref[0])
        ref = ref[:, list(perm)]
        row["pos_err_mm_mean"] = float(np.nanmean(np.linalg.norm(est[..., :3] - ref[..., :3], axis=-1)))
        row["identity_swaps"] = identity_swaps(est, ref)
    return row


def step_us(k: int, n: int = 400) -> float:
    """Median cost (us) of ``Tracker(n_magnets=k).step`` alone on ``n`` noisy frames of the emulator's
    circle (no port, no display): what the tracker adds to each frame's latency."""
    rig = magrs.Rig.default()
    truth = trajectory_poses(rig, "circle", np.arange(n) / 200.0, k)
    frames = magrs.simulate(rig, truth, noise=True, seed=0, clip=True)
    tr = magrs.Tracker(rig, n_magnets=k)
    cost = []
    for b in frames:
        t0 = time.perf_counter()
        tr.step(b)
        cost.append(time.perf_counter() - t0)
    return float(np.median(cost[1:]) * 1e6)  # the first frame is a cold solve


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=200.0)
    ap.add_argument("--protocol", choices=("binary", "text"), default="binary")
    ap.add_argument("--trajectory", default="circle")
    ap.add_argument("--magnets", default="1,2", help="comma-separated K of the rows (default 1,2)")
    ap.add_argument("--json", help="also write the figures as JSON")
    args = ap.parse_args()
    rows = [run(int(k), args) for k in args.magnets.split(",")]
    for r in rows:
        r["step_us_median"] = step_us(r["magnets"])
    print(f"magrs {magrs.__version__}, Python {platform.python_version()}, {platform.machine()}")
    print(f"{args.rate:g} Hz ({args.protocol}, {args.trajectory}) over ~{args.seconds:g} s per row; "
          "packet-to-pose latency (us):")  # fmt: skip
    print(f"  {'K':>2} {'frames':>7} {'mean':>8} {'p50':>8} {'p99':>8} {'max':>8} {'>1ms':>6} {'lost':>5} "
          f"{'err mm':>7} {'swaps':>5} {'step us':>8}")  # fmt: skip
    for r in rows:
        lat = r["latency_us"]
        err = f"{r['pos_err_mm_mean']:7.3f} {r['identity_swaps']:5d}" if "pos_err_mm_mean" in r else " " * 13
        err += f" {r['step_us_median']:8.1f}"
        print(f"  {r['magnets']:2d} {r['frames']:7d} {lat['mean']:8.1f} {lat['p50']:8.1f} {lat['p99']:8.1f} "
              f"{lat['max']:8.1f} {r['over_1ms']:6d} {r['lost_frames']:5d} {err}")  # fmt: skip
    if args.json:
        fig = {"rate_hz": args.rate, "protocol": args.protocol, "trajectory": args.trajectory, "rows": rows}
        with open(args.json, "w") as f:
            json.dump(fig, f, indent=2)
        print(f"wrote {args.json}")
    return 0 if all(r["lost_frames"] == 0 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
