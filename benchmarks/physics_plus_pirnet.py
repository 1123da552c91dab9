"""Physics only vs PIRNet only vs physics + PIRNet, side by side in one run.

A measured-like recording of the default rig whose truth holds the demo's
catalogue effects (background, offsets, gains, misalignment, sensor
positions: ``random_effects(rig, 3, names=DEMO_EFFECTS)``) **plus** an
effect outside the catalogue (:mod:`magrs.scenarios`: by default the induced
dipole of a steel screw near the array). ``magrs diagnose`` calibrates what
the catalogue can explain, so physics only leaves the outside effect as a
residual, which a PIRNet trained on that residual can learn.

Steps, each timed: the data, the diagnosis, a dipole-base PIRNet
(pretrain + fine-tune) and its table, a calibrated-base PIRNet (fine-tune on
the calibrated model's residual) and its table, then Table I on the held-out
test set: position / orientation errors, their reduction against the
baseline, the median error over the per-frame Cramér–Rao bound and the
speed. ``--compare-pretrain`` also trains the physics + PIRNet network
without its pretraining on data simulated from the calibrated model (same
budget), to measure whether that phase helps.

Run::

    PYTHONPATH=python python3 benchmarks/physics_plus_pirnet.py [--seconds 160] [--outside induced_dipole]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

import magrs
from magrs.diagnose import diagnose
from magrs.evaluate.demo import DEMO_EFFECTS, DEMO_SEED
from magrs.evaluate.lut_build import build_lut_for
from magrs.evaluate.table import evaluate, format_table, jsonable
from magrs.learn.train import TrainConfig, train_pirnet
from magrs.physics import datasets as ds
from magrs.physics.effects import random_effects
from magrs.physics.scenarios import OUTSIDE, _outside, apply_outside


def make_data(seed: int, outside_kind: str, n_configs: int, repeats: int) -> tuple[Any, dict[str, Any], list[Any]]:
    """The measured-like data (recording + test set) with catalogue effects and one outside effect."""
    rig = magrs.Rig.default()
    effects = random_effects(rig, seed, names=list(DEMO_EFFECTS))
    m = ds.measured_like(rig, effects, seed=seed, n_configs=n_configs, repeats=repeats)
    outside = _outside(outside_kind, rig, np.random.default_rng(10_000 + seed))
    lsb, r = rig.sensor.lsb_uT, rig.sensor.range_uT
    for rec in (m.recording, m.test):
        assert rec.pose is not None
        clean = magrs.simulate(rig, rec.pose, model="exact", effects=effects, t=rec.t)
        rec.B = np.clip(np.round((rec.B + apply_outside(outside, rig, rec.pose, clean)) / lsb) * lsb, -r, r)
    return m, outside, effects


def compare_pretrain(m: Any, diag: Any, lut: Any, h_phys: Any, t_phys: float, quiet: dict[str, Any]) -> dict[str, Any]:
    """Physics + PIRNet trained again without its pretraining (same budget): validation RMS and direct errors."""
    log = quiet["log"]
    t0 = time.perf_counter()
    phys2, h2 = train_pirnet(
        m.recording,
        None,
        config=TrainConfig(seed=0, max_seconds=t_phys, pretrain_calibrated=False),
        base=diag.model,
        **quiet,
    )
    t_p2 = time.perf_counter() - t0
    r2 = evaluate(m.test, lut, None, physics=diag.model, physics_pirnet=phys2, speed_frames=10, log=log)
    row = next(r for r in r2["table"] if r["method"] == "Physics + PIRNet (direct)")
    return {
        "with": {"val_rms_uT": h_phys.best_val_rms_uT, "seconds": h_phys.seconds},
        "without": {
            "val_rms_uT": h2.best_val_rms_uT,
            "seconds": t_p2,
            "direct_pos_mm": row["pos_mm"],
            "direct_ori_deg": row["ori_deg"],
        },
    }


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The benchmark's options."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=160.0, help="training budget of both networks together (s)")
    ap.add_argument("--physics-share", type=float, default=0.5, help="share of --seconds for physics + PIRNet")
    ap.add_argument("--outside", default="induced_dipole", choices=OUTSIDE, help="the effect outside the catalogue")
    ap.add_argument("--seed", type=int, default=DEMO_SEED, help="seed of the catalogue effects and the data")
    ap.add_argument("--configs", type=int, default=288, help="static configurations of the recording")
    ap.add_argument("--repeats", type=int, default=50, help="frames per configuration")
    ap.add_argument("--orientations", type=int, default=144, help="orientation slots of both tables")
    ap.add_argument(
        "--compare-pretrain", action="store_true", help="also train physics + PIRNet without its pretraining"
    )
    ap.add_argument("--out-dir", default="bench-physics-pirnet", help="models, tables, table1.json")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)

    import torch

    torch.set_num_threads(1)
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    times: dict[str, float] = {}
    quiet: dict[str, Any] = dict(progress=False, log=lambda s: print(s, file=sys.stderr))
    log = quiet["log"]

    t0 = time.perf_counter()
    m, outside, effects = make_data(args.seed, args.outside, args.configs, args.repeats)
    times["data_s"] = time.perf_counter() - t0
    print(
        f"data: {m.recording.n_frames} frames, {m.test.n_frames} test frames; catalogue effects "
        f"{[e.name for e in effects]}; outside the catalogue: {outside}"
    )

    t0 = time.perf_counter()
    diag = diagnose(m.recording)
    times["diagnose_s"] = time.perf_counter() - t0
    diag.write(out / "diagnosis")
    print(
        f"diagnose ({times['diagnose_s']:.1f} s): {[e['name'] for e in diag.effects]}; "
        f"unexplained: {diag.unexplained.get('significant')} at sensors {diag.unexplained.get('sensors')}"
    )

    t_dip = args.seconds * (1.0 - args.physics_share)
    t_phys = args.seconds * args.physics_share
    sim = ds.paper_simulated_set(m.recording.rig, seed=args.seed)

    def train_and_table(name: str, sim: Any, seconds: float, base: Any) -> tuple[Any, Any, Any]:
        """Train one network, build its table, save both, time both."""
        t0 = time.perf_counter()
        net, hist = train_pirnet(m.recording, sim, config=TrainConfig(seed=0, max_seconds=seconds), base=base, **quiet)
        times[f"train_{name}_s"] = time.perf_counter() - t0
        net.save(out / ("pirnet.pt" if base is None else "pirnet_physics.pt"))
        t0 = time.perf_counter()
        table = build_lut_for(net, step_mm=20.0, n_orientations=args.orientations)
        times[f"lut_{name}_s"] = time.perf_counter() - t0
        table.save(out / ("lut.npz" if base is None else "lut_physics.npz"))
        return net, hist, table

    dip, h_dip, lut = train_and_table("dipole", sim, t_dip, None)
    phys, h_phys, plut = train_and_table("physics", None, t_phys, diag.model)

    t0 = time.perf_counter()
    res = evaluate(
        m.test, lut, dip, physics=diag.model, physics_pirnet=phys, physics_lut=plut, speed_frames=200, log=log
    )
    times["evaluate_s"] = time.perf_counter() - t0
    val = {
        "dipole_only_uT": h_dip.baseline_val_rms_uT,
        "pirnet_uT": h_dip.best_val_rms_uT,
        "physics_only_uT": h_phys.baseline_val_rms_uT,
        "physics_pirnet_uT": h_phys.best_val_rms_uT,
        "noise_floor_uT": diag.noise_floor_uT,
    }
    res["validation_rms"] = val
    res["timings"] = times
    res["outside"] = outside
    if args.compare_pretrain:
        res["pretrain_comparison"] = compare_pretrain(m, diag, lut, h_phys, t_phys, quiet)
    print()
    print(f"TABLE I, {args.outside} outside the catalogue ({res['n_frames']} test frames)")
    print(format_table(res))
    print(
        "validation RMS (uT): dipole only {dipole_only_uT:.3f}, PIRNet {pirnet_uT:.3f}, physics only "
        "{physics_only_uT:.3f}, physics + PIRNet {physics_pirnet_uT:.3f} (noise floor {noise_floor_uT:.3f})".format(
            **val
        )
    )
    print("timings (s): " + ", ".join(f"{k} {v:.1f}" for k, v in times.items()))
    if "pretrain_comparison" in res:
        c = res["pretrain_comparison"]
        print(
            f"physics + PIRNet pretraining: with {c['with']['val_rms_uT']:.3f} uT, without "
            f"{c['without']['val_rms_uT']:.3f} uT validation RMS (direct {c['without']['direct_pos_mm']:.3f} mm / "
            f"{c['without']['direct_ori_deg']:.3f} deg without pretraining)"
        )
    (out / "table1.json").write_text(json.dumps(jsonable(res), indent=2))
    print(f"wrote {out}/table1.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
