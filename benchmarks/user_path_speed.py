"""The user's path: ``magrs localize REC --track`` (and without ``--track``: cold) per model,
each against the dipole in the same run (issue 14's ratios).

Each command runs as its own process on a long recording and on a 100-frame one, timed
by its CPU time (user + sys, so that a loaded machine distorts it less; ``--wall``: wall time);
the per-frame cost is ``(t_long - t_short) / (frames_long - frames_short)``, so
process start-up (imports, reading the file, building the Tracker) cancels. The
models: the dipole, a calibrated model.json (the terms ``magrs diagnose`` fits:
:func:`magrs.evaluate.bench.bench_model`) and ``--model exact`` (fewer frames:
about 100x the dipole). One worker thread (``--threads 1``) unless ``--threads``.
Beside each row: the Rust-only per-frame figure (the core's batch call alone, in
this process, on the same frames).

Then the calibrated model's LM stage alone with the analytic and the finite-difference
pose Jacobian, and the exact ring field's evaluations per second on one core.

    python benchmarks/user_path_speed.py [--frames 20000] [--exact-frames 2000] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

import magrs
from magrs import _core
from magrs.evaluate.bench import bench_model, trajectory
from magrs.physics.sources import source_kwargs
from magrs.solve.source import axes_or_float

SHORT = 100


def _recording(path: Path, rig: magrs.Rig, n: int, effects: list[Any], model: str) -> np.ndarray:
    truth = trajectory(n, seed=1)
    b = magrs.simulate(rig, truth, model=model, effects=effects or None, noise=True, seed=2)
    magrs.io.write_recording(path, magrs.io.Recording(rig=rig, t=np.arange(n) / 200.0, B=b, pose=truth))
    return b


_ENV = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
"""The commands' environment: one BLAS thread (idle BLAS workers spin, which CPU time would count)."""


def _children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _run(cmd: list[str], repeat: int, cpu: bool) -> float:
    """Best of ``repeat`` runs: the command's CPU time (user + sys; with ``cpu``) or wall time, s."""
    best = float("inf")
    for _ in range(repeat):
        c0, t0 = _children_cpu_s(), time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=_ENV)
        best = min(best, _children_cpu_s() - c0 if cpu else time.perf_counter() - t0)
    return best


def _clock(cpu: bool) -> float:
    return time.process_time() if cpu else time.perf_counter()


def _rust_only_us(rig: magrs.Rig, b: np.ndarray, model: Any, track: bool, cpu: bool) -> float:
    """The core's batch call alone on these frames (one thread), us per frame."""
    kw = {
        "sigma_uT": axes_or_float(rig.noise_uT_axes),
        "range_uT": axes_or_float(rig.range_uT_axes),
        "rotations": rig.rotations,
        "workspace": rig.workspace.as_array(),
        "threads": 1,
    }
    t0 = _clock(cpu)
    if isinstance(model, str):
        _core.localize(rig.sensor_positions, b, **source_kwargs(rig, model), track=track, **kw)
    else:  # the calibrated model from the nominal poses (what its Tracker does)
        w = model.weights(b)
        nominal = _core.localize(rig.sensor_positions, b, **source_kwargs(rig, "dipole"), track=track,
                                 fit_background=True, **kw)  # fmt: skip
        x0 = np.where(np.isfinite(nominal["pose"]), nominal["pose"], [0.0, 0.0, 100.0, 0.0, 0.0, 1.0])
        _core.ModelSolver(model.spec_json).localize(np.nan_to_num(b), w, x0, np.zeros(len(b)), threads=1)
    return (_clock(cpu) - t0) / len(b) * 1e6


def _rust_only_model_us(rig: magrs.Rig, b: np.ndarray, model: Any, track: bool, cpu: bool) -> float:
    """The calibrated model's core calls alone (one thread), us per frame: tracking with
    the model (``ModelSolver.track``, the nominal cold solve of a frame as its fallback),
    or cold: the nominal multi-start of every frame, then the model's LM from it."""
    if not track:
        return _rust_only_us(rig, b, model, False, cpu)
    kw = {"sigma_uT": axes_or_float(rig.noise_uT_axes), "range_uT": axes_or_float(rig.range_uT_axes),
          "rotations": rig.rotations, "workspace": rig.workspace.as_array(), "threads": 1}  # fmt: skip
    src = source_kwargs(rig, "dipole")
    w = model.weights(b)

    def fallback(k: int) -> Any:
        pose = _core.localize(rig.sensor_positions, b[k : k + 1], **src, fit_background=True, **kw)["pose"][0]
        return pose if np.all(np.isfinite(pose)) else None

    t0 = _clock(cpu)
    _core.ModelSolver(model.spec_json).track(np.nan_to_num(b), w, np.zeros(len(b)), fallback, threads=1)
    return (_clock(cpu) - t0) / len(b) * 1e6


def _model_stage_us(rig: magrs.Rig, b: np.ndarray, model: Any, cpu: bool) -> dict[str, float]:
    """The calibrated model's LM alone (from the nominal warm poses, one thread), us per
    frame, with the analytic and with the finite-difference pose Jacobian."""
    kw = {"sigma_uT": axes_or_float(rig.noise_uT_axes), "range_uT": axes_or_float(rig.range_uT_axes),
          "rotations": rig.rotations, "workspace": rig.workspace.as_array(), "threads": 1}  # fmt: skip
    nominal = _core.localize(rig.sensor_positions, b, **source_kwargs(rig, "dipole"), track=True,
                             fit_background=True, **kw)  # fmt: skip
    x0 = np.where(np.isfinite(nominal["pose"]), nominal["pose"], [0.0, 0.0, 100.0, 0.0, 0.0, 1.0])
    w, zt, out = model.weights(b), np.zeros(len(b)), {}
    for jac in ("analytic", "finite_difference"):
        solver = _core.ModelSolver(model.spec_json, jacobian=jac)
        t0 = _clock(cpu)
        d = solver.localize(np.nan_to_num(b), w, x0, zt, threads=1)
        out[jac] = (_clock(cpu) - t0) / len(b) * 1e6
        out[jac + "_iterations"] = float(np.mean(d["iterations"]))
    return out


_FIELD_RATE = """
import time
import magrs
from magrs import _core
from magrs.evaluate.bench import trajectory
from magrs.physics.sources import source_kwargs
rig = magrs.Rig.default()
p = trajectory(4000, seed=1)
kw = source_kwargs(rig, "exact")
_core.field_batch(rig.sensor_positions, p[:10], **kw)
best = float("inf")
for _ in range(3):
    t0 = time.process_time()
    _core.field_batch(rig.sensor_positions, p, **kw)
    best = min(best, time.process_time() - t0)
print(len(p) * rig.n_sensors / best)
"""


def _exact_field_rate() -> float:
    """Exact ring field evaluations per second on one core (``field_batch``, the batch path)."""
    env = {**_ENV, "RAYON_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", _FIELD_RATE], env=env, check=True, capture_output=True, text=True)
    return float(out.stdout.strip())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=20000)
    ap.add_argument("--exact-frames", type=int, default=2000)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=1, help="best of this many runs per command")
    ap.add_argument("--json", help="also write the figures as JSON")
    ap.add_argument("--wall", action="store_true", help="wall-clock times (default: CPU time, user + sys)")
    a = ap.parse_args()
    rig = magrs.Rig.default()
    exe = shutil.which("magrs")
    base = [exe] if exe else [sys.executable, "-m", "magrs.cli"]
    tmp = Path(tempfile.mkdtemp(prefix="magrs-userpath-"))
    rows: list[dict[str, Any]] = []
    try:
        model, terms = bench_model(rig)
        mpath = tmp / "model.json"
        model.save(mpath)
        cases = [("dipole", [], [], a.frames), ("calibrated model.json", terms, ["--model", str(mpath)], a.frames),
                 ("exact ring", [], ["--model", "exact"], a.exact_frames)]  # fmt: skip
        for name, eff, flags, n in cases:
            long_b = _recording(tmp / f"{n}.{len(eff)}.h5", rig, n, eff, "exact")
            _recording(tmp / f"short.{len(eff)}.h5", rig, SHORT, eff, "exact")
            rust_model = model if eff else ("exact" if "exact" in flags else "dipole")
            for track in (True, False):
                per = []
                for rec in (tmp / f"{n}.{len(eff)}.h5", tmp / f"short.{len(eff)}.h5"):
                    cmd = [*base, "localize", str(rec), "--out", str(tmp / "p.h5"), "--threads", str(a.threads)]
                    per.append(_run(cmd + flags + (["--track"] if track else []), a.repeat, not a.wall))
                us = (per[0] - per[1]) / (n - SHORT) * 1e6
                rust_of = _rust_only_us if isinstance(rust_model, str) else _rust_only_model_us
                rust = rust_of(rig, long_b[: min(n, 2000)], rust_model, track, not a.wall)
                rows.append({"model": name, "track": track, "frames": n, "us": us, "rust_us": rust,
                             "startup_s": per[1]})  # fmt: skip
        stage = _model_stage_us(rig, _recording(tmp / "stage.h5", rig, 2000, terms, "exact"), model, not a.wall)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    rate = _exact_field_rate()
    _print(rows, a, os.getloadavg())
    an, fd = "analytic", "finite_difference"
    print(f"calibrated model LM alone (2000 warm frames, Rust, 1 thread): analytic Jacobian "
          f"{stage[an]:.1f} us/frame ({stage[an + '_iterations']:.2f} iterations), finite differences "
          f"{stage[fd]:.1f} us/frame ({stage[fd + '_iterations']:.2f} iterations)")  # fmt: skip
    print(f"exact ring field, batch path, one core: {rate / 1e6:.2f} M sensor evaluations/s (target >= 5)")
    if a.json:
        figures = {"rows": rows, "model_stage_us": stage, "exact_field_per_s": rate}
        Path(a.json).write_text(json.dumps(figures, indent=2))
    return 0


def _print(rows: list[dict[str, Any]], a: argparse.Namespace, load: tuple[float, float, float]) -> None:
    clock = "wall-clock" if a.wall else "CPU (user + sys)"
    print(f"magrs {magrs.__version__}: magrs localize per frame, start-up subtracted ({SHORT}-frame recording), "
          f"--threads {a.threads}, {clock} time; load average {load[0]:.1f} on {os.cpu_count()} CPUs")  # fmt: skip
    print(f"| {'model':<22} | {'path':<5} | {'frames':>6} | {'us/frame':>9} | {'vs dipole':>9} | {'Rust only':>9} |")
    print(f"|{'-' * 24}|{'-' * 7}|{'-' * 8}|{'-' * 11}|{'-' * 11}|{'-' * 11}|")
    dip = {r["track"]: r["us"] for r in rows if r["model"] == "dipole"}
    for r in rows:
        path = "warm" if r["track"] else "cold"
        ratio = r["us"] / dip[r["track"]]
        print(f"| {r['model']:<22} | {path:<5} | {r['frames']:>6} | {r['us']:9.1f} | {ratio:8.2f}x | "
              f"{r['rust_us']:9.1f} |")  # fmt: skip
    print("targets (issue 14): calibrated warm <= 2x, cold <= 3x; exact ring warm <= 5x")


if __name__ == "__main__":
    sys.exit(main())
