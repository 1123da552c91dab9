"""``magrs demo``: the whole method end to end on a simulated measured-like rig.

Steps (:func:`run_demo`): the data (a measured-like recording with concealed
effects, its test set and a tracked circle), the simulated set, a dipole-base
PIRNet and its table, the diagnosis (``magrs diagnose``), a physics + PIRNet
network on the calibrated model's residual and its table, then Table I
(:func:`magrs.evaluate.table.evaluate`) with all three families, the
dynamic and speed experiments and the figures.
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np

from ..errors import MagrsError
from ..io import Recording, write_recording
from ..rig import Rig
from .lut_build import build_lut_for
from .table import evaluate, jsonable

Log = Callable[[str], None]

DEMO_EFFECTS = ("background_field", "sensor_offset", "sensor_gain", "sensor_misalignment", "sensor_position")
"""Pool the demo draws its concealed effects from (sensor imperfections + background)."""
DEMO_SEED = 3
"""Seed of the demo's concealed effects and recordings."""
DEMO_PHYSICS_SHARE = 0.3
"""Share of the demo's training budget that goes to the physics + PIRNet network."""
DEMO_LUT_STEP_MM = 20.0
"""Grid step of the demo's tables (mm)."""
DEMO_LUT_ORIENTATIONS = 144
"""Orientation slots of the demo's tables."""


def new_demo_dir(parent: Optional[Path] = None) -> Path:
    """A fresh, empty directory ``magrs-demo-XXXXXXXX`` for a demo run (in the system's temp folder by default)."""
    return Path(tempfile.mkdtemp(prefix="magrs-demo-", dir=None if parent is None else str(parent)))


@dataclass
class DemoData:
    """The demo's recordings: the measured-like training recording, its test
    set, the tracked circle and the concealed truth (a ``MeasuredLike``)."""

    measured: Any
    dynamic: Recording

    @property
    def recording(self) -> Recording:
        return self.measured.recording

    @property
    def test(self) -> Recording:
        return self.measured.test


@dataclass
class Trained:
    """One trained network, its table and its training history."""

    model: Any
    lut: Any
    history: Any


def make_data(out_dir: Path, rig: Rig, seed: int, log: Log) -> DemoData:
    """Step 1: the measured-like recording (exact ring + concealed effects), its test set and the circle, saved."""
    from ..physics import datasets as ds
    from ..physics.effects import random_effects

    effects = random_effects(rig, seed, names=list(DEMO_EFFECTS))
    log(f"[1/6] measured-like rig: exact ring magnet + {len(effects)} concealed effects (seed {seed})")
    m = ds.measured_like(rig, effects, seed=seed)
    write_recording(out_dir / "measured.h5", m.recording)
    write_recording(out_dir / "test.h5", m.test)
    circle = ds.circle_trajectory(500, radius_mm=82.5, z_mm=100.0)
    dyn = ds.dynamic_recording(rig, circle, 50.0, effects, seed=seed + 100, source="measured")
    dyn.background = m.recording.background
    write_recording(out_dir / "dynamic.h5", dyn)
    ds.write_truth(out_dir / "truth.json", m.truth)
    log(
        f"      {m.recording.n_frames} frames ({len(np.unique(np.asarray(m.recording.config)))} configurations), "
        f"{m.test.n_frames} test frames, {dyn.n_frames}-frame circle; effects in truth.json"
    )
    return DemoData(m, dyn)


def train_with_table(data: DemoData, sim: Any, seconds: float, out_dir: Path, log: Log, base: Any = None) -> Trained:
    """Train one PIRNet (dipole base, or ``base`` = the calibrated model), build its table, save both."""
    from ..learn.train import TrainConfig, train_pirnet

    model, hist = train_pirnet(data.recording, sim, config=TrainConfig(seed=0, max_seconds=seconds), log=log, base=base)
    suffix = "" if base is None else "_physics"
    model.save(out_dir / f"pirnet{suffix}.pt")
    t0 = time.perf_counter()
    lut = build_lut_for(model, step_mm=DEMO_LUT_STEP_MM, n_orientations=DEMO_LUT_ORIENTATIONS, progress=True)
    lut.save(out_dir / f"lut{suffix}.npz")
    log(
        f"      lookup table ({DEMO_LUT_STEP_MM:.0f} mm grid x {DEMO_LUT_ORIENTATIONS} orientations): "
        f"{int(np.prod(lut.shape))} nodes in {time.perf_counter() - t0:.1f} s"
    )
    return Trained(model, lut, hist)


def diagnose_recording(data: DemoData, out_dir: Path, log: Log) -> Any:
    """Step 4: ``magrs diagnose`` on the measured recording, its report written to ``out_dir/diagnosis``."""
    from ..diagnose.core import diagnose

    log("[4/6] diagnosing the measured recording (magrs diagnose)")
    t0 = time.perf_counter()
    diag = diagnose(data.recording)
    diag.write(out_dir / "diagnosis")
    log(
        f"      found {', '.join(e['name'] for e in diag.effects)} in {time.perf_counter() - t0:.1f} s "
        f"(chi2/dof {diag.before['chi2_per_dof']:.0f} -> {diag.after['chi2_per_dof']:.2f}); report in diagnosis/"
    )
    return diag


def demo_summary(res: dict[str, Any], diag: Any, dipole: Trained, physics: Optional[Trained]) -> None:
    """Add the diagnosis and the training histories to the evaluation's result (in place)."""
    res["diagnosis"] = {"effects": [e["name"] for e in diag.effects], "after": diag.after}
    h = dipole.history
    res["train"] = {"seconds": h.seconds, "val_rms_uT": h.best_val_rms_uT, "dipole_val_rms_uT": h.baseline_val_rms_uT}
    if physics is not None:
        hp = physics.history
        res["train_physics"] = {
            "seconds": hp.seconds,
            "val_rms_uT": hp.best_val_rms_uT,
            "calibrated_val_rms_uT": hp.baseline_val_rms_uT,
        }


def run_demo(
    out_dir: Path,
    *,
    seconds: float = 270.0,
    seed: int = DEMO_SEED,
    physics_share: float = DEMO_PHYSICS_SHARE,
    log: Log = print,
) -> dict[str, Any]:
    """The README's main job, written into ``out_dir`` (created if needed).

    ``seconds`` is the training budget of both networks together:
    ``1 − physics_share`` of it for the dipole-base PIRNet, ``physics_share``
    for the physics + PIRNet one (0 skips it).

    Returns
    -------
    dict
        The result of :func:`~magrs.evaluate.table.evaluate` plus
        ``diagnosis``, ``train``, ``train_physics`` and ``demo_seconds``;
        also written to ``out_dir/table1.json``.
    """
    from ..learn.pirnet import require_torch
    from ..physics import datasets as ds

    if not 0.0 <= physics_share < 1.0:
        raise MagrsError(f"physics_share: must be in [0, 1), got {physics_share}")
    torch = require_torch()
    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t_dip, t_phys = seconds * (1.0 - physics_share), seconds * physics_share
    data = make_data(out_dir, Rig.default(), seed, log)
    log("[2/6] simulated set (paper grid, dipole, noisy)")
    sim = ds.paper_simulated_set(data.recording.rig, seed=seed)
    log(f"      {len(sim[0])} samples")
    log(f"[3/6] training PIRNet on the dipole (pretrain + fine-tune, budget {t_dip:.0f} s, 1 thread), its table")
    dipole = train_with_table(data, sim, t_dip, out_dir, log)
    diag = diagnose_recording(data, out_dir, log)
    physics = None
    if t_phys > 0:
        log(f"[5/6] training physics + PIRNet on the calibrated model's residual (budget {t_phys:.0f} s), its table")
        physics = train_with_table(data, None, t_phys, out_dir, log, base=diag.model)
    else:
        log("[5/6] physics + PIRNet skipped (physics_share 0)")
    log("[6/6] evaluating (Table I, dynamic circle, speed)")
    torch.set_num_threads(1)
    res = evaluate(data.test, dipole.lut, dipole.model, dynamic=data.dynamic, out_dir=out_dir, physics=diag.model,
                   physics_pirnet=None if physics is None else physics.model,
                   physics_lut=None if physics is None else physics.lut, log=log)  # fmt: skip
    demo_summary(res, diag, dipole, physics)
    res["demo_seconds"] = time.perf_counter() - t_start
    (out_dir / "table1.json").write_text(json.dumps(jsonable(res), indent=2))
    return res
