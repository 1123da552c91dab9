"""Physics and dataset speed: exact-field evaluations per second per core,
and the time to generate and write the paper's datasets.

    python benchmarks/physics_speed.py

Prints, in one run: sensor-field evaluations per second on one core
(subprocess with RAYON_NUM_THREADS=1) for the dipole, octupole and exact ring
models, the seconds to generate + write the 58,320-sample simulated set, and
to generate the 14,400-frame measured-like recording with its test set.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import magrs
from magrs import _core
from magrs.physics import datasets as ds
from magrs.physics.simulation import source_kwargs


def field_rates(n_frames: int = 40000) -> dict[str, float]:
    rig = magrs.Rig.default()
    poses = ds.test_poses(rig, n_frames, seed=0)
    out = {}
    for model in ("dipole", "octupole", "exact"):
        kw = source_kwargs(rig, model)
        _core.field_batch(rig.sensor_positions, poses[:100], **kw)
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            _core.field_batch(rig.sensor_positions, poses, **kw)
            best = min(best, time.perf_counter() - t0)
        out[model] = n_frames * rig.n_sensors / best
    return out


def main() -> None:
    if os.environ.get("_MAGRS_CHILD") == "1":
        for k, v in field_rates().items():
            print(f"{k} {v}")
        return
    env = dict(os.environ, RAYON_NUM_THREADS="1", _MAGRS_CHILD="1")
    one = subprocess.run([sys.executable, __file__], env=env, capture_output=True, text=True, check=True).stdout
    rates1 = {line.split()[0]: float(line.split()[1]) for line in one.splitlines()}
    rates_all = field_rates()
    print(f"sensor-field evaluations per second ({os.cpu_count()} CPUs):")
    print(
        "| model    | 1 core (M/s) | all cores (M/s) | target |\n|----------|--------------|-----------------|--------|"
    )
    for m in ("dipole", "octupole", "exact"):
        target = ">= 1 M/s per core" if m == "exact" else ""
        print(f"| {m:<8} | {rates1[m] / 1e6:12.2f} | {rates_all[m] / 1e6:15.2f} | {target} |")
    rig = magrs.Rig.default()
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        poses, b = ds.paper_simulated_set(rig)
        ds.write_simulated_set(Path(d) / "sim.h5", rig, poses, b)
        t_sim = time.perf_counter() - t0
        t0 = time.perf_counter()
        m = ds.measured_like(rig, magrs.effects.random_effects(rig, 1), seed=1)
        magrs.write_recording(Path(d) / "rec.h5", m.recording)
        magrs.write_recording(Path(d) / "test.h5", m.test)
        t_meas = time.perf_counter() - t0
    print(f"paper simulated set: {len(poses)} samples generated and written in {t_sim:.2f} s (target <= 10 s)")
    print(
        f"measured-like recording: {m.recording.n_frames} + {m.test.n_frames} frames (exact ring + effects) "
        f"generated and written in {t_meas:.2f} s"
    )


if __name__ == "__main__":
    main()
