"""End-to-end speed benchmark of the localiser (``magrs bench``).

On one set of noisy frames along a smooth trajectory over the paper's
workspace, it times in one run: the Rust localiser cold (multi-start) and
warm-started (tracking), on one thread and on all cores, one frame per Python
call (what live tracking sees), and ``scipy.optimize.least_squares(method="lm")``
on the same dipole model, warm-started the same way, with the ratios.
"""

from __future__ import annotations

import os
import time
from typing import Any, Callable, Optional

import numpy as np

from .. import _core
from ..physics.simulation import simulate
from ..pipeline import Tracker
from ..rig import Rig
from ..solve.localization import localize, pose_errors


def trajectory(n_frames: int, rate_hz: float = 200.0, seed: int = 0) -> np.ndarray:
    """A smooth pseudo-random trajectory (T, 6) inside the paper's workspace:
    sums of slow sinusoids for the centre, a slowly precessing axis."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / rate_hz
    pos = np.empty((n_frames, 3))
    centre = np.array([0.0, 0.0, 100.0])
    amp = np.array([70.0, 70.0, 35.0])
    for a in range(3):
        f = rng.uniform(0.05, 0.3, size=3)
        ph = rng.uniform(0, 2 * np.pi, size=3)
        w = rng.dirichlet(np.ones(3))
        pos[:, a] = centre[a] + amp[a] * np.sum(w[:, None] * np.sin(2 * np.pi * f[:, None] * t + ph[:, None]), axis=0)
    th = 0.9 + 0.6 * np.sin(2 * np.pi * 0.13 * t)
    ph = 2 * np.pi * 0.21 * t
    ax = np.column_stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])
    return np.hstack([pos, ax])


def _dipole_residual(rig: Rig, b: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """Residual of the paper's eq. 8-10 in NumPy for scipy; x = (a, b, c, theta, phi)."""
    s = rig.sensor_positions
    k = rig.magnet.strength_uT_mm3
    ok = np.isfinite(b) & (np.abs(b) < rig.sensor.range_uT)
    meas = b[ok]

    def fun(x: np.ndarray) -> np.ndarray:
        th, ph = x[3], x[4]
        u = np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])
        r = s - x[:3]
        rn = np.linalg.norm(r, axis=1)
        model = k * (3.0 * (r @ u)[:, None] * r / rn[:, None] ** 5 - u / rn[:, None] ** 3)
        return model[ok] - meas

    return fun


def _to_angles(pose: np.ndarray) -> np.ndarray:
    u = pose[3:] / np.linalg.norm(pose[3:])
    return np.array([*pose[:3], np.arccos(np.clip(u[2], -1, 1)), np.arctan2(u[1], u[0])])


def _from_angles(x: np.ndarray) -> np.ndarray:
    th, ph = x[3], x[4]
    return np.array([*x[:3], np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])


def scipy_localize(readings: np.ndarray, rig: Rig, init: np.ndarray, *, track: bool = True) -> np.ndarray:
    """Reference localiser: ``scipy.optimize.least_squares(method="lm")``
    (MINPACK, finite-difference Jacobian) on the same dipole model, one frame
    at a time, warm-started from ``init`` then (``track``) from the previous
    solution. Returns poses (T, 6)."""
    from scipy.optimize import least_squares

    out = np.empty((readings.shape[0], 6))
    x0 = _to_angles(np.asarray(init, dtype=np.float64).reshape(-1, 6)[0])
    for i, b in enumerate(readings):
        sol = least_squares(_dipole_residual(rig, b), x0, method="lm", xtol=1e-10, ftol=1e-10)
        out[i] = _from_angles(sol.x)
        if track:
            x0 = sol.x
    return out


def _timeit(fn: Callable[[], Any], repeat: int = 3) -> tuple[float, Any]:
    best = float("inf")
    res = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        res = fn()
        best = min(best, time.perf_counter() - t0)
    return best, res


def run(
    n_frames: int = 2000,
    scipy_frames: int = 200,
    seed: int = 0,
    echo: Optional[Callable[[str], None]] = print,
) -> dict[str, Any]:
    """Run the benchmark; returns the figures (and prints the table with ``echo``)."""
    rig = Rig.default()
    truth = trajectory(n_frames, seed=seed)
    b = simulate(rig, truth, noise=True, seed=seed + 1)
    say = echo or (lambda s: None)
    say(
        f"magrs bench: {n_frames} noisy frames (sigma {rig.sensor.noise_uT} uT) on the paper's rig, "
        f"{_core.num_threads()} worker threads, {os.cpu_count()} CPUs"
    )
    fig = _measure(rig, b, truth, min(scipy_frames, n_frames))
    _print(fig, say)
    return fig


def _measure(rig: Rig, b: np.ndarray, truth: np.ndarray, ns: int) -> dict[str, Any]:
    """Every timing of the table on the same frames, and the accuracy figures."""
    n_frames = len(b)
    t_cold1, cold = _timeit(lambda: localize(b, rig, threads=1))
    t_warm1, warm = _timeit(lambda: localize(b, rig, track=True, init=truth[0], threads=1))
    t_coldn, _ = _timeit(lambda: localize(b, rig))
    t_warmn, _ = _timeit(lambda: localize(b, rig, track=True, init=truth[0]))
    n_single = min(n_frames, 500)

    def per_call() -> np.ndarray:
        prev = truth[0]
        out = np.empty((n_single, 6))
        for i in range(n_single):
            r = localize(b[i], rig, init=prev, threads=1)
            prev = out[i] = r.pose[0]
        return out

    def per_step() -> None:
        tracker = Tracker(rig, init=truth[0])
        for i in range(n_single):
            tracker.step(b[i])

    t_call, _ = _timeit(per_call)
    t_step, _ = _timeit(per_step)
    t_scipy, sp = _timeit(lambda: scipy_localize(b[:ns], rig, truth[0]), repeat=1)
    pe_cold, _ = pose_errors(cold.pose, truth)
    pe_warm, oe_warm = pose_errors(warm.pose, truth)
    diff_pos, diff_ori = pose_errors(sp, warm.pose[:ns])
    us = 1e6
    return {
        "frames": n_frames,
        "threads": _core.num_threads(),
        "cold_1thread_us": t_cold1 / n_frames * us,
        "warm_1thread_us": t_warm1 / n_frames * us,
        "cold_allcores_us": t_coldn / n_frames * us,
        "warm_allcores_us": t_warmn / n_frames * us,
        "cold_allcores_fps": n_frames / t_coldn,
        "warm_allcores_fps": n_frames / t_warmn,
        "warm_per_call_us": t_call / n_single * us,
        "tracker_step_us": t_step / n_single * us,
        "scipy_lm_us": t_scipy / ns * us,
        "scipy_frames": ns,
        "speedup_warm_vs_scipy": (t_scipy / ns) / (t_warm1 / n_frames),
        "speedup_cold_vs_scipy": (t_scipy / ns) / (t_cold1 / n_frames),
        "mean_iterations_warm": float(np.mean(warm.iterations)),
        "mean_iterations_cold": float(np.mean(cold.iterations)),
        "pos_err_mm_mean": float(np.mean(pe_warm)),
        "ori_err_deg_mean": float(np.mean(oe_warm)),
        "cold_pos_err_mm_mean": float(np.mean(pe_cold)),
        "crb_pos_mm_mean": float(np.mean(warm.position_std_mm)),
        "scipy_vs_magrs_pos_mm_max": float(np.max(diff_pos)),
        "scipy_vs_magrs_ori_deg_max": float(np.max(diff_ori)),
    }


def _print(fig: dict[str, Any], say: Callable[[str], None]) -> None:
    ncpu, ns = fig["threads"], fig["scipy_frames"]
    rows = [
        ("Rust LM, warm start (tracking), 1 thread", fig["warm_1thread_us"], "<= 20 us"),
        ("Rust LM, cold multi-start, 1 thread", fig["cold_1thread_us"], "<= 200 us"),
        (f"Rust LM, warm start, batch on {ncpu} threads", fig["warm_allcores_us"], ""),
        (f"Rust LM, cold multi-start, batch on {ncpu} threads", fig["cold_allcores_us"], ""),
        ("Rust LM, warm, one frame per Python call", fig["warm_per_call_us"], ""),
        ("magrs.Tracker.step, one frame per call", fig["tracker_step_us"], ""),
        (f"scipy least_squares(method='lm'), warm ({ns} frames)", fig["scipy_lm_us"], ""),
    ]
    say("")
    say(f"| {'localiser':<52} | {'us/frame':>9} | {'frames/s':>9} | target |")
    say(f"|{'-' * 54}|{'-' * 11}|{'-' * 11}|--------|")
    for name, v, target in rows:
        say(f"| {name:<52} | {v:9.1f} | {1e6 / v:9.0f} | {target} |")
    say("")
    say(
        f"warm start vs scipy: {fig['speedup_warm_vs_scipy']:.0f}x faster (target >= 100x); "
        f"cold multi-start vs scipy warm: {fig['speedup_cold_vs_scipy']:.1f}x"
    )
    say(f"mean iterations: warm {fig['mean_iterations_warm']:.1f}, cold (all starts) {fig['mean_iterations_cold']:.1f}")
    say(
        f"accuracy: mean position error {fig['pos_err_mm_mean']:.3f} mm "
        f"(Cramer-Rao bound {fig['crb_pos_mm_mean']:.3f} mm), "
        f"orientation {fig['ori_err_deg_mean']:.3f} deg; cold {fig['cold_pos_err_mm_mean']:.3f} mm"
    )
    say(
        f"scipy vs magrs on the same frames: max {fig['scipy_vs_magrs_pos_mm_max']:.2e} mm, "
        f"{fig['scipy_vs_magrs_ori_deg_max']:.2e} deg"
    )
