"""End-to-end speed benchmark of the localiser (``magrs bench``).

On one set of noisy frames along a smooth trajectory over the paper's
workspace, it times in one run: the Rust localiser cold (multi-start) and
warm-started (tracking), on one thread and on all cores, one frame per Python
call (what live tracking sees), and ``scipy.optimize.least_squares(method="lm")``
on the same dipole model, warm-started the same way, with the ratios.

Then the paths that give the accuracy, each beside the dipole measured in the
same run on the same frames (one thread, :class:`~magrs.pipeline.Tracker`
batches with the per-frame tests, as ``magrs localize`` runs them), with the
ratio: a calibrated model (warm tracking, cold), the exact ring (warm, cold),
PIRNet direct (when a trained ``.pt`` is given), ``Tracker.step`` (against one
raw ``_core.FrameSolver`` call and the batch per-frame cost), and the serial
packet-to-pose path (when the caller measures it: ``magrs bench --serial``).
"""

from __future__ import annotations

import os
import time
from typing import Any, Callable, Optional, cast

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
    *,
    model_frames: int = 500,
    exact_frames: int = 200,
    model: Any = None,
    pirnet: Any = None,
    serial: Optional[Callable[[], dict[str, float]]] = None,
) -> dict[str, Any]:
    """Run the benchmark; returns the figures (and prints the tables with ``echo``).

    ``model_frames`` / ``exact_frames``: frames of the model rows (the exact
    ring is ~100x the dipole: fewer frames); ``model``: the calibrated model
    (a CalibratedModel or model.json; default :func:`bench_model`);
    ``pirnet``: a trained PIRNet (``.pt``) for the PIRNet-direct row (else
    the row is skipped); ``serial()``: packet-to-pose latency statistics
    (``mean``, ``p99`` in us) of the live path, measured by the caller (the
    hardware layer sits beside this one)."""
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
    rows = _model_rows(rig, truth, min(model_frames, n_frames), min(exact_frames, n_frames), model, seed)
    rows += _step_rows(rig, truth, b, min(n_frames, 500), rows)
    if pirnet is not None:
        rows += _pirnet_rows(rig, truth[: min(model_frames, n_frames)], pirnet, seed)
    if serial is not None:
        rows += _serial_rows(serial(), rows)
    _print_rows(rows, say, pirnet is None)
    fig["rows"] = rows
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


# ----------------------------------------------------------------- the accurate paths
def bench_model(rig: Rig) -> tuple[Any, list[Any]]:
    """The calibrated model of the rows and its terms: those ``magrs diagnose`` fits on
    a real array (ambient field, per-sensor offsets and gains, strength scale)."""
    from ..physics import effects as fx
    from ..physics.model import CalibratedModel, ModelSpecDict

    n = rig.n_sensors
    rng = np.random.default_rng(7)
    terms = [
        fx.BackgroundField([18.0, -6.0, 41.0]),
        fx.SensorOffset(rng.normal(0.0, 3.0, (n, 3))),
        fx.SensorGain(1.0 + rng.normal(0.0, 0.01, (n, 3))),
        fx.MomentScale(0.97),
    ]
    spec = cast(ModelSpecDict, fx.model_spec(rig, "dipole", terms))
    return CalibratedModel(rig=rig, spec=spec, noise_uT=np.asarray(rig.sensor.noise_uT)), terms


def _per_frame_us(fn: Callable[[], Any], n: int, repeat: int = 3) -> float:
    return _timeit(fn, repeat)[0] / n * 1e6


def _row(name: str, us: float, dipole_us: float, target: str = "") -> dict[str, Any]:
    return {"name": name, "us": us, "dipole_us": dipole_us, "ratio": us / dipole_us, "target": target}


def _model_rows(rig: Rig, truth: np.ndarray, nm: int, ne: int, model: Any, seed: int) -> list[dict[str, Any]]:
    """Calibrated model and exact ring, warm and cold, each beside the dipole on the same frames."""
    from ..physics.model import as_calibrated

    m, terms = bench_model(rig)
    if model is not None:
        m, terms = as_calibrated(model), []  # its own terms: readings of the nominal rig then
    bc = simulate(rig, truth[:nm], effects=terms, noise=True, seed=seed + 2)
    b = simulate(rig, truth[:nm], noise=True, seed=seed + 1, model="exact")
    dip = Tracker(rig, threads=1)
    cal = Tracker(rig, model=m, threads=1)
    ex = Tracker(rig, source="exact", threads=1)
    d_warm = _per_frame_us(lambda: dip.localize(b, track=True), nm)
    d_cold = _per_frame_us(lambda: dip.localize(b), nm)
    de_warm = _per_frame_us(lambda: dip.localize(b[:ne], track=True), ne)
    de_cold = _per_frame_us(lambda: dip.localize(b[:ne]), ne)
    return [
        _row("dipole, warm tracking (Tracker batch, 1 thread)", d_warm, d_warm),
        _row("dipole, cold multi-start", d_cold, d_cold),
        _row(
            f"calibrated model ({m.describe()}), warm",
            _per_frame_us(lambda: cal.localize(bc, track=True), nm),
            d_warm,
            "<= 2x",
        ),
        _row("calibrated model, cold", _per_frame_us(lambda: cal.localize(bc), nm), d_cold, "<= 3x"),
        _row(
            f"exact ring, warm ({ne} frames)",
            _per_frame_us(lambda: ex.localize(b[:ne], track=True), ne, 1),
            de_warm,
            "<= 5x",
        ),
        _row(f"exact ring, cold ({ne} frames)", _per_frame_us(lambda: ex.localize(b[:ne]), ne, 1), de_cold),
    ]


def _step_rows(rig: Rig, truth: np.ndarray, b: np.ndarray, ns: int, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Tracker.step (dipole) against one raw FrameSolver call and the batch per-frame cost;
    the calibrated model's step against its batch."""
    tracker = Tracker(rig, init=truth[0])
    lean = tracker._lean
    assert lean is not None

    def steps(tr: Tracker, frames: np.ndarray) -> None:
        tr.reset()
        for f in frames:
            tr.step(f)

    def raw() -> None:
        prev, rms = truth[:1].copy(), float("nan")
        for f in b[:ns]:
            ans = lean.solver.solve(f, prev, lean.restart_uT(rms))
            prev, rms = ans[0][None], ans[1]

    t_step = _per_frame_us(lambda: steps(tracker, b[:ns]), ns)
    t_raw = _per_frame_us(raw, ns)
    batch = Tracker(rig, threads=1)
    t_batch = _per_frame_us(lambda: batch.localize(b[:ns], track=True), ns)
    m, terms = bench_model(rig)
    bc = simulate(rig, truth[:ns], effects=terms, noise=True, seed=5)
    cal = Tracker(rig, model=m, threads=1)
    c_step = _per_frame_us(lambda: steps(cal, bc), ns)
    c_batch = _per_frame_us(lambda: cal.localize(bc, track=True), ns)
    return [
        _row("Tracker.step, dipole (vs one raw _core.FrameSolver call)", t_step, t_raw, "<= 15 us"),
        _row("Tracker.step, dipole (vs the batch per-frame cost)", t_step, t_batch),
        _row("Tracker.step, calibrated (vs its batch per-frame cost)", c_step, c_batch, "<= 2x"),
    ]


def _pirnet_rows(rig: Rig, truth: np.ndarray, pirnet: Any, seed: int) -> list[dict[str, Any]]:
    """PIRNet direct (LM on the corrected model) beside the dipole on the same frames."""
    b = simulate(rig, truth, noise=True, seed=seed + 3, model="exact")
    n = len(b)
    dip = Tracker(rig, threads=1)
    d = _per_frame_us(lambda: dip.localize(b, track=True), n)
    from ..learn.pirnet import load_pirnet, localize_direct, require_torch

    torch = require_torch()
    model = pirnet if hasattr(pirnet, "delta_lm_t") else load_pirnet(pirnet)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)  # the target's figure: 2 threads
    try:
        tr = Tracker(rig, pirnet=model)
        p = _per_frame_us(lambda: tr.localize(b, track=True), n, 1)
        m = min(n, 500)  # the old solver: 49 network evaluations per frame
        start = Tracker(rig, threads=1).localize(b[:m], track=True).pose
        new = _per_frame_us(lambda: localize_direct(model, b[:m], start), m, 1)
        old = _per_frame_us(lambda: localize_direct(model, b[:m], start, method="lm"), m, 1)
    finally:
        torch.set_num_threads(threads)
    return [
        _row(f"PIRNet direct, warm, 2 threads ({1e6 / p:.0f} FPS)", p, d, ">= 3000 FPS on 2 threads"),
        _row(f"PIRNet direct solver alone, chord ({1e6 / new:.0f} FPS) vs old LM ({1e6 / old:.0f} FPS)", new, old),
    ]


def _serial_rows(stats: dict[str, float], rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The serial packet-to-pose latency beside Tracker.step of the same run: the default
    reader (sleeps until bytes come), then (where measured) the busy-polling one; the mean
    rows carry the CPU each reader used (``cpu_percent``, of one core)."""
    step = next(r["us"] for r in rows if r["name"].startswith("Tracker.step, dipole"))
    out = []
    for pre, what in (("", ""), ("busy_", ", busy poll")):
        if f"{pre}mean" not in stats:
            continue
        mean = "serial packet-to-pose (pty, 200 Hz), mean" if not pre else "serial packet-to-pose, busy poll, mean"
        out += [
            _row(f"{mean} (vs Tracker.step)", stats[f"{pre}mean"], step, "<= 200 us"),
            _row(f"serial packet-to-pose{what}, p99 (vs Tracker.step)", stats[f"{pre}p99"], step, "<= 500 us"),
        ]
        if f"{pre}cpu" in stats:
            out[-2]["cpu_percent"] = stats[f"{pre}cpu"]
    return out


def _print_rows(rows: list[dict[str, Any]], say: Callable[[str], None], no_pirnet: bool) -> None:
    say("")
    say("The accurate paths, each beside the dipole measured in the same run (us per frame, one thread):")
    say(f"| {'path':<62} | {'us/frame':>9} | {'reference':>9} | {'ratio':>6} | target |")
    say(f"|{'-' * 64}|{'-' * 11}|{'-' * 11}|{'-' * 8}|--------|")
    for r in rows:
        say(f"| {r['name']:<62} | {r['us']:9.1f} | {r['dipole_us']:9.1f} | {r['ratio']:5.2f}x | {r['target']} |")
    cpu = [f"{r['name'].split(', mean')[0]}: {r['cpu_percent']:.0f} %" for r in rows if "cpu_percent" in r]
    if cpu:
        say("CPU used while tracking (% of one core): " + "; ".join(cpu))
    if no_pirnet:
        say("PIRNet direct: skipped (no trained model given: magrs bench --pirnet MODEL.pt)")
