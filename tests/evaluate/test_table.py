"""Table I (magrs.evaluate.table): every row is one magrs.Tracker; the demo's output folder (no torch needed)."""

import dataclasses

import numpy as np
import pytest

import magrs
from magrs.diagnose import diagnose
from magrs.evaluate.demo import new_demo_dir
from magrs.evaluate.table import (
    BASELINE,
    PHYSICS,
    PIRNET_LUT,
    evaluate,
    format_table,
    jsonable,
    methods,
    resolve_background,
)
from magrs.physics import effects as fx
from magrs.physics.datasets import measured_like
from magrs.solve.lut import build_lut


@pytest.fixture(scope="module")
def world():
    rig = magrs.Rig.default()
    m = measured_like(rig, [fx.BackgroundField([15.0, -5.0, 20.0]), fx.MomentScale(0.95)], seed=3, repeats=5, n_test=30)
    lut = build_lut(lambda p: magrs.simulate(rig, p, model="exact"), rig, n_orientations=40)
    lut.background_uT = np.nanmean(m.recording.background, axis=0)
    return m, lut, diagnose(m.recording).model


def test_evaluate_adds_the_calibrated_physics_row(world):
    """Table I with the calibrated physics of magrs diagnose beside the baseline and the table."""
    m, lut, physics = world
    res = evaluate(m.test, lut, None, physics=physics, speed_frames=50, log=lambda s: None)
    rows = {r["method"]: r for r in res["table"]}
    assert list(rows) == [BASELINE, PIRNET_LUT, PHYSICS]
    base, phys = rows[BASELINE], rows[PHYSICS]
    assert phys["pos_mm"] < 0.25 * base["pos_mm"]
    assert phys["err_over_crb"] < 2.0
    assert rows[PIRNET_LUT]["outside_table"] >= 0 and "pos_reduction" in rows[PHYSICS]
    s = res["speed"]
    assert s["frames"] == 50 and s["t_lm_s"].shape == (50,) and s["per_call_lm_lut_us"] > 0
    text = format_table(res)
    assert PHYSICS in text and "speed (warm start" in text
    assert "t_lm_s" not in jsonable(res)["speed"]


def test_every_row_is_one_tracker_with_its_pieces(world):
    m, lut, physics = world
    ms = methods(m.test.rig, lut, physics=physics)
    got = {x.name: (x.tracker.base, x.tracker.correction, x.family) for x in ms}
    assert got == {
        BASELINE: ("dipole", "none", "baseline"),
        PIRNET_LUT: ("dipole", "lut", "pirnet"),
        PHYSICS: ("calibrated", "none", "physics"),
    }
    assert all(x.tracker.threads == 1 for x in ms)
    # a physics table where the dipole one belongs is refused, naming the argument
    with pytest.raises(magrs.MagrsError, match=r"^lut: "):
        methods(m.test.rig, dataclasses.replace(lut, base_model="{}"))


def test_background_block_of_the_dipole_rows(world):
    m, lut, _ = world
    bg, word = resolve_background(m.recording, lut.background_uT)
    assert word == "recording's background block"
    np.testing.assert_allclose(bg, np.nanmean(m.recording.background, axis=0))
    assert m.test.background is None  # the test set: the table's stored block, else none
    bg2, word2 = resolve_background(m.test, None, lut.background_uT)
    assert word2 == "background stored with the model"
    np.testing.assert_array_equal(bg2, lut.background_uT)
    assert resolve_background(m.test) == (None, "none")
    with pytest.raises(magrs.MagrsError, match="background"):
        resolve_background(m.test, np.zeros(3))


def test_demo_default_output_is_a_fresh_folder(tmp_path):
    a, b = new_demo_dir(tmp_path), new_demo_dir(tmp_path)
    assert a != b and a.is_dir() and b.is_dir() and not any(a.iterdir())
    assert a.name.startswith("magrs-demo-") and a.parent == tmp_path
    from magrs.cli.main import build_parser

    args = build_parser().parse_args(["demo"])
    assert args.out_dir is None
