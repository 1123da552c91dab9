"""Benchmark: the PIRNet direct variant, the fast chord solver against the old forward-difference
LM, in one run (issue 14; target >= 3,000 FPS on 2 threads, same accuracy).

python benchmarks/pirnet_direct_speed.py [--pirnet MODEL.pt] [--frames 2000] [--old-frames 300]
                                         [--threads 1,2] [--json out.json]

Frames: a noisy trajectory (0.4 mm between frames, as tracking at a few hundred Hz)
and the same poses shuffled (no neighbours to share the network Jacobian with), read from
the corrected model itself plus the rig's noise, started from the dipole LM's estimates.
Without ``--pirnet`` the network is the default architecture (grid CNN, 32 features, 3
blocks) with random weights and a non-zero head (ΔB ~ 1 uT RMS): the cost of a network
evaluation does not depend on what it learned. For each torch thread count it prints the
frames per second of both solvers on the same frames, the network evaluations per frame,
the mean position error of the dipole start, the old and the new solver against the
truth, and the largest distance between the old and the new poses.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "python"))

import magrs  # noqa: E402
from magrs.learn.pirnet import Normalization, PIRNet, PIRNetConfig, load_pirnet, localize_direct  # noqa: E402


def synthetic_model(rig: magrs.Rig, seed: int = 0) -> PIRNet:
    """The default architecture with random weights and a non-zero head."""
    import torch

    torch.manual_seed(seed)
    m = PIRNet(PIRNetConfig(), rig, Normalization.for_rig(rig, 100.0, 10.0))
    with torch.no_grad():
        m.net.head.weight.normal_(0.0, 0.05)
        m.net.head.bias.normal_(0.0, 0.05)
    return m


def trajectory(n: int) -> np.ndarray:
    t = np.linspace(0.0, 0.01 * n, n)
    ax = np.column_stack([0.3 * np.sin(t), 0.5 + 0.1 * np.cos(2 * t), np.full(n, 0.8)])
    pos = np.column_stack([40 * np.cos(t), 30 * np.sin(t), 100 + 10 * np.sin(3 * t)])
    return np.hstack([pos, ax / np.linalg.norm(ax, axis=1, keepdims=True)])


def _best(fn, repeat: int = 2) -> tuple[float, dict]:
    best, out = float("inf"), {}
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def measure(model: PIRNet, truth: np.ndarray, b: np.ndarray, n_old: int) -> dict:
    """Both solvers on the first ``n_old`` frames, the new one on all; FPS, evaluations, errors."""
    rig = model.rig
    start = magrs.localize(b, rig).pose
    localize_direct(model, b[:50], start[:50])  # warm-up
    t_new, new = _best(lambda: localize_direct(model, b, start))
    t_new_same, new_same = _best(lambda: localize_direct(model, b[:n_old], start[:n_old]))
    t_old, old = _best(lambda: localize_direct(model, b[:n_old], start[:n_old], method="lm"), 1)

    def err(p: np.ndarray, n: int) -> float:
        return float(np.linalg.norm(p[:n, :3] - truth[:n, :3], axis=1).mean())

    return {
        "fps_new": len(b) / t_new,
        "fps_new_same_frames": n_old / t_new_same,
        "fps_old": n_old / t_old,
        "speedup_same_frames": t_old / t_new_same,
        "network_evaluations_per_frame_new": new["network_evaluations"] / len(b),
        "network_evaluations_per_frame_old": 1 + 8 * 6,
        "error_mm_start": err(start, n_old),
        "error_mm_old": err(old["pose"], n_old),
        "error_mm_new": err(new_same["pose"], n_old),
        "max_old_new_mm": float(np.linalg.norm(old["pose"][:, :3] - new_same["pose"][:, :3], axis=1).max()),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pirnet", help="a trained dipole-base PIRNet (.pt); default: the synthetic network")
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--old-frames", type=int, default=300, help="frames for the old solver (49 evaluations each)")
    ap.add_argument("--threads", default="1,2", help="torch thread counts, comma-separated")
    ap.add_argument("--json", help="also write the figures here")
    args = ap.parse_args()
    import torch

    rig = magrs.Rig.default()
    model = load_pirnet(args.pirnet) if args.pirnet else synthetic_model(rig)
    rig = model.rig
    truth = trajectory(args.frames)
    noise = np.random.default_rng(1).normal(0.0, rig.sensor.noise_uT, (args.frames, rig.n_sensors, 3))
    b = model.corrected_field(truth) + noise
    order = np.random.default_rng(2).permutation(args.frames)
    n_old = min(args.old_frames, args.frames)
    out: dict = {"frames": args.frames, "old_frames": n_old, "model": args.pirnet or "synthetic", "rows": []}
    print(f"PIRNet direct: {model.arch} network, {model.n_parameters()} parameters, {args.frames} frames")
    head = "| frames     | thr | new FPS | old FPS | x same | evals/frame | err start / old / new mm | max|old-new| |"
    print(head)
    for k in (int(v) for v in args.threads.split(",")):
        torch.set_num_threads(k)
        for name, tt, bb in (("trajectory", truth, b), ("shuffled", truth[order], b[order])):
            r = {"set": name, "threads": k, **measure(model, tt, bb, n_old)}
            out["rows"].append(r)
            print(
                f"| {name:<10} | {k:3d} | {r['fps_new']:7.0f} | {r['fps_old']:7.0f} |"
                f" {r['speedup_same_frames']:5.1f}x | {r['network_evaluations_per_frame_new']:5.2f} (49) |"
                f" {r['error_mm_start']:.4f} / "
                f"{r['error_mm_old']:.5f} / {r['error_mm_new']:.5f} | {r['max_old_new_mm']:.1e} |"
            )
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
