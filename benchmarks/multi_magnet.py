"""Several magnets at once (issue 15) against magpylib as the oracle.

magpylib shares no code with magrs: its point dipoles (``magpylib.misc.Dipole``,
SI units) are built from the rig's magnets (moment ``rig.magnets[j].moment``),
their fields summed by magpylib, converted T -> uT, noise sigma 0.3 uT added
and the readings clipped at the sensors' range (as real sensors saturate; the
solver drops saturated components). The paper's rig (``magrs.Rig.default()``).

Figures (all printed, with their targets):

* two magnets, centres >= 40 mm apart anywhere in the workspace, cold solves
  from no prior: median position error vs the median joint Cramér–Rao bound
  (<= 1.2x) and the share of frames with both magnets within 2 mm (>= 95 %);
* three magnets: the share within 3 mm (>= 90 %);
* tracking two magnets on crossing paths for 10 s at 200 Hz: identity swaps
  (0), mean error vs mean bound (<= 1.2x), warm cost per frame vs one magnet
  tracked on the same frames (<= 4x; CPU time of this thread, the two runs
  interleaved three times and the fastest of each kept: a shared machine's
  other jobs only ever slow a run down);
* cold solve of two magnets per frame on one core (<= 2 ms).

The bound of a frame is the joint Cramér–Rao bound at the true poses
(``sqrt(trace)`` of each magnet's position block, from a solve started at
the truth on the noiseless readings). Errors of cold solves are taken after
the best permutation (identical magnets have no labels).

Run: ``python3 benchmarks/multi_magnet.py [--frames 400] [--seed 0]``.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

import magrs
from magrs.solve.multi import identity_swaps, matched_errors

SIGMA_UT = 0.3


def magpylib_readings(rig: magrs.Rig, poses: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Summed fields (T, N, 3) uT of K point dipoles (T, K, 6) by magpylib, plus noise, clipped at the range."""
    import magpylib

    obs = rig.sensor_positions * 1e-3
    total = np.zeros((poses.shape[0], rig.n_sensors, 3))
    mags = rig.magnets if len(rig.magnets) == poses.shape[1] else [rig.magnet] * poses.shape[1]
    for j, m in enumerate(mags):
        axis = poses[:, j, 3:] / np.linalg.norm(poses[:, j, 3:], axis=1, keepdims=True)
        for t in range(poses.shape[0]):
            src = magpylib.misc.Dipole(position=poses[t, j, :3] * 1e-3, moment=axis[t] * m.moment)
            total[t] += np.asarray(src.getB(obs)) * 1e6
    b = total + rng.normal(0.0, SIGMA_UT, total.shape)
    return np.clip(b, -rig.range_uT_axes, rig.range_uT_axes)


def draw(rig: magrs.Rig, n: int, k: int, rng: np.random.Generator, sep_mm: float = 40.0) -> np.ndarray:
    lo, hi = rig.workspace.as_array()
    out = np.zeros((n, k, 6))
    for t in range(n):
        while True:
            c = rng.uniform(lo, hi, size=(k, 3))
            if all(np.linalg.norm(c[i] - c[j]) >= sep_mm for i in range(k) for j in range(i)):
                break
        u = rng.normal(size=(k, 3))
        out[t, :, :3], out[t, :, 3:] = c, u / np.linalg.norm(u, axis=1, keepdims=True)
    return out


def bound_at_truth(rig: magrs.Rig, truth: np.ndarray) -> np.ndarray:
    """(T, K) joint Cramér–Rao bound of each magnet's position at the true poses, mm."""
    clean = np.clip(magrs.simulate(rig, truth), -rig.range_uT_axes, rig.range_uT_axes)
    res = magrs.localize(clean, rig, n_magnets=truth.shape[1], init=truth)
    return res.position_std_mm


def cold(rig: magrs.Rig, k: int, n: int, rng: np.random.Generator) -> dict[str, float]:
    truth = draw(rig, n, k, rng)
    b = magpylib_readings(rig, truth, rng)
    t0 = time.perf_counter()
    res = magrs.localize(b, rig, n_magnets=k, threads=1)
    dt = (time.perf_counter() - t0) / n
    pos, _ = matched_errors(res.pose, truth)
    worst = np.nanmax(pos, axis=1)
    crb = bound_at_truth(rig, truth)
    return {
        "median_err_mm": float(np.nanmedian(pos)),
        "median_crb_mm": float(np.median(crb)),
        "ratio": float(np.nanmedian(pos) / np.median(crb)),
        "within_2mm": float(np.mean(worst <= 2.0)),
        "within_3mm": float(np.mean(worst <= 3.0)),
        "fit_ok": float(np.mean(res.fit_ok)),
        "ms_per_frame": 1e3 * dt,
    }


def crossing(n: int, rate_hz: float) -> np.ndarray:
    """Two magnets on crossing paths (x, y) one above the other, axes turning, 10 s."""
    t = np.arange(n) / rate_hz
    s = 0.5 - 0.5 * np.cos(2 * np.pi * t / t[-1])  # there and back: two crossings
    a = np.column_stack([-60 + 120 * s, -50 + 100 * s, 85 + 0 * s])
    b = np.column_stack([60 - 120 * s, -50 + 100 * s, 125 + 0 * s])
    ua = np.column_stack([np.sin(0.6 * t), 0.3 * np.cos(0.4 * t), np.ones(n)])
    ub = np.column_stack([0.4 * np.cos(0.5 * t), np.sin(0.3 * t), np.ones(n)])
    poses = np.stack([np.hstack([a, ua]), np.hstack([b, ub])], axis=1)
    poses[..., 3:] /= np.linalg.norm(poses[..., 3:], axis=-1, keepdims=True)
    return poses


def tracking(
    rig: magrs.Rig, rng: np.random.Generator, rate_hz: float = 200.0, seconds: float = 10.0, repeat: int = 3
) -> dict[str, float]:
    n = round(rate_hz * seconds)
    truth = crossing(n, rate_hz)
    b = magpylib_readings(rig, truth, rng)
    one_b = magpylib_readings(rig, truth[:, :1], rng)
    warm2 = warm1 = math.inf
    for _ in range(repeat):  # interleaved, the fastest of each: the least disturbed by other jobs
        t0 = time.thread_time()
        res = magrs.localize(b, rig, n_magnets=2, init=truth[0], track=True, threads=1)
        warm2 = min(warm2, (time.thread_time() - t0) / n)
        t0 = time.thread_time()
        one = magrs.localize(one_b, rig, init=truth[0, 0], track=True, threads=1)
        warm1 = min(warm1, (time.thread_time() - t0) / n)
    err = np.linalg.norm(res.pose[..., :3] - truth[..., :3], axis=-1)  # identities as given by init
    crb = bound_at_truth(rig, truth)
    pe1, _ = magrs.pose_errors(one.pose, truth[:, 0])
    return {
        "frames": float(n),
        "swaps": float(identity_swaps(res.pose, truth)),
        "mean_err_mm": float(np.mean(err)),
        "mean_crb_mm": float(np.mean(crb)),
        "ratio": float(np.mean(err) / np.mean(crb)),
        "min_separation_mm": float(np.min(np.linalg.norm(truth[:, 0, :3] - truth[:, 1, :3], axis=1))),
        "warm_us_2": 1e6 * warm2,
        "warm_us_1": 1e6 * warm1,
        "warm_ratio": warm2 / warm1,
        "one_magnet_mean_err_mm": float(np.mean(pe1)),
        "multistart_frames": float(np.sum(res.multistart)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=400, help="cold frames per case")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    rig = magrs.Rig.default()
    misses = []

    def check(name: str, value: float, target: float, lower_is_better: bool = True) -> None:
        ok = value <= target if lower_is_better else value >= target
        print(
            f"    {name}: {value:.4g} (target {'<=' if lower_is_better else '>='} {target:g})",
            "ok" if ok else "MISSED",
        )
        if not ok:
            misses.append(name)

    print(f"magrs {magrs.__version__}, rig {rig.name}, sigma {SIGMA_UT} uT, oracle magpylib (dipoles)")
    two = cold(rig, 2, args.frames, rng)
    print(f"two magnets, cold ({args.frames} frames): " + ", ".join(f"{k} {v:.4g}" for k, v in two.items()))
    check("two: median error / median CRB", two["ratio"], 1.2)
    check("two: share within 2 mm", two["within_2mm"], 0.95, lower_is_better=False)
    check("two: cold ms per frame (one core)", two["ms_per_frame"], 2.0)
    three = cold(rig, 3, args.frames, rng)
    print(f"three magnets, cold ({args.frames} frames): " + ", ".join(f"{k} {v:.4g}" for k, v in three.items()))
    check("three: share within 3 mm", three["within_3mm"], 0.90, lower_is_better=False)
    tr = tracking(rig, rng)
    print("tracking two on crossing paths (10 s at 200 Hz): " + ", ".join(f"{k} {v:.4g}" for k, v in tr.items()))
    check("tracking: identity swaps", tr["swaps"], 0.0)
    check("tracking: mean error / mean CRB", tr["ratio"], 1.2)
    check("tracking: warm cost two / one magnet", tr["warm_ratio"], 4.0)
    print("all targets met" if not misses else f"missed: {', '.join(misses)}")


if __name__ == "__main__":
    main()
