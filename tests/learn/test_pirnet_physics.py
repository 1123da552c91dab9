"""Physics + PIRNet: a PIRNet whose base ``B_sim`` is the calibrated model of
magrs diagnose (model.json) and that learns the residual it leaves."""

import json

import numpy as np
import pytest

import magrs
from magrs import _core
from magrs.physics import datasets as ds
from magrs.physics import effects as fx

torch = pytest.importorskip("torch")

from magrs.cli import main  # noqa: E402
from magrs.diagnose import diagnose  # noqa: E402
from magrs.evaluate.lut_build import build_lut_for  # noqa: E402
from magrs.learn.pirnet import (  # noqa: E402
    SHIFTS,
    CalibratedBase,
    Normalization,
    PIRNet,
    PIRNetConfig,
    load_pirnet,
    localize_direct,
)
from magrs.learn.train import TrainConfig, pairs_from_recording, train_pirnet  # noqa: E402
from magrs.solve.calibrated import localize_calibrated  # noqa: E402

torch.set_num_threads(1)

BG = np.array([25.0, -10.0, 35.0])
# outside the catalogue (the steel screw of earlier versions is the catalogue's local_iron now): every
# sensor's response compresses towards the rail, b - c b^3 / b_ref^2 (a chip's non-linearity, the same at
# each sensor): what the calibrated model cannot hold, a function of the field that PIRNet can learn
NONLINEAR = {"coeff": 0.08, "b_ref_uT": 800.0}
SMALL = PIRNetConfig(features=16, blocks=2, hidden=32)


def _poses(n, seed, rig):
    rng = np.random.default_rng(seed)
    ax = rng.normal(size=(n, 3))
    return np.hstack([rng.uniform(*rig.workspace.as_array(), (n, 3)), ax / np.linalg.norm(ax, axis=1, keepdims=True)])


def _readings(rig, rec, eff, rng):
    """The recording's readings again, the non-linear response acting before noise, quantisation and the rail."""
    clean = magrs.simulate(rig, rec.pose, model="dipole", effects=eff, t=rec.t)
    b = clean - NONLINEAR["coeff"] * clean**3 / NONLINEAR["b_ref_uT"] ** 2
    b = b + rng.normal(0.0, rig.sensor.noise_uT, clean.shape)
    lsb, r = rig.sensor.lsb_uT, rig.sensor.range_uT
    return np.clip(np.round(b / lsb) * lsb, -r, r)


@pytest.fixture(scope="module")
def world():
    """A measured-like recording (dipole magnet, a background, gains) plus
    a non-linear sensor response (outside the catalogue), its diagnosis, and a small
    physics + PIRNet trained on the calibrated model's residual."""
    rig = magrs.Rig.default()
    eff = [fx.BackgroundField(BG.tolist()), fx.SensorGain.random(rig, 0.03, seed=2)]
    m = ds.measured_like(rig, eff, seed=1, n_configs=60, repeats=4, n_test=20, test_repeats=1, model="dipole")
    rng = np.random.default_rng(5)
    for rec in (m.recording, m.test):
        rec.B = _readings(rig, rec, eff, rng)
    diag = diagnose(m.recording)
    # bounded by epochs, not by the clock (a loaded machine trained too few epochs in 8 s): 30 epochs
    # take about 20 s on the loaded 2-core machine; the wall-clock cap only guards against a hang
    cfg = TrainConfig(
        finetune_epochs=80, batch_size=32, lr_finetune=3e-3, max_seconds=300, patience=80, pretrain_calibrated=False
    )
    model, hist = train_pirnet(m.recording, None, model_config=SMALL, config=cfg, progress=False,
                               log=lambda s: None, base=diag.model)  # fmt: skip
    return m, diag, model, hist


def test_zero_head_reproduces_the_calibrated_model_exactly(world):
    m, diag, _, _ = world
    rig = m.recording.rig
    net = PIRNet(SMALL, rig, Normalization.for_rig(rig, 100.0, 5.0), base=diag.model)  # head starts at zero
    p, t = _poses(12, 3, rig), np.linspace(0.0, 5.0, 12)
    want = _core.simulate_model(json.dumps(diag.model.spec), p, t)
    np.testing.assert_array_equal(net.corrected_field(p, t), want)
    np.testing.assert_array_equal(net.base_field(p, t), want)
    assert net.base_name == "calibrated" and not net.subtracts_background
    # the dipole default is untouched: B_sim = magrs.simulate
    dip = PIRNet(SMALL, rig, Normalization.for_rig(rig, 100.0, 5.0))
    np.testing.assert_array_equal(dip.corrected_field(p), magrs.simulate(rig, p))
    assert float(net.delta_shifted_t(torch.tensor(p, dtype=torch.float32)).detach().abs().max()) == 0.0


def test_shifted_arrays_shift_the_calibrated_sensors():
    """A calibrated model of a dipole + uniform background: its shifted specs
    give the dipole at the shifted sensors plus the same background."""
    rig = magrs.Rig.default()
    spec = fx.model_spec(rig, "dipole", [fx.BackgroundField(BG.tolist())])
    doc = {"spec": spec, "rig": rig.to_dict(), "reference_frame": False}
    base = CalibratedBase(doc, rig)
    p = _poses(7, 4, rig)
    for d, s in zip(SHIFTS, base.shifted_specs(2.0)):
        moved = magrs.Rig(rig.sensor_positions + 2.0 * d, magnet=rig.magnet)
        np.testing.assert_allclose(base.field(p, spec_json=s), magrs.simulate(moved, p) + BG, rtol=1e-12, atol=1e-9)
    assert json.loads(base.shifted_specs(2.0)[0])["sensor_positions_mm"][0][0] == rig.sensor_positions[0, 0] + 2.0


def test_background_is_counted_once(world):
    m, diag, _, _ = world
    base = CalibratedBase(diag.model, m.recording.rig)
    ps = pairs_from_recording(m.recording, None, base)
    known = np.all(np.isfinite(m.recording.pose), axis=1)
    # B_real is the raw reading; the calibrated model holds the background
    np.testing.assert_array_equal(ps.b_real, np.nan_to_num(m.recording.B[known]))
    res = (ps.b_real - ps.b_sim)[ps.mask]
    assert abs(res.mean()) < 1.0 and np.sqrt(np.mean(res**2)) < 5.0 < np.linalg.norm(BG)
    # the background the calibrated model found: the base field far from the magnet
    far = base.field(np.array([[0.0, 0.0, 1e6, 0.0, 0.0, 1.0]]))[0]
    assert np.abs(far.mean(axis=0) - BG).max() < 2.0
    with pytest.raises(magrs.MagrsError, match="count it twice"):
        pairs_from_recording(m.recording, np.zeros((25, 3)), base)


def test_training_on_the_residual_beats_physics_only(world):
    _, _, model, hist = world
    # a non-linear response left by the calibrated model (about 2.5 uT RMS on held-out configurations, noise
    # 0.3 uT): the small network, 80 epochs on 48 configurations, takes about a tenth of it (0.90 measured);
    # the direct LM on the corrected model then beats the calibrated LM by more (test below)
    assert hist.best_val_rms_uT < 0.95 * hist.baseline_val_rms_uT, (hist.best_val_rms_uT, hist.baseline_val_rms_uT)
    assert "pretrain" not in hist.phase and model.info["base"] == "calibrated"


def test_pretraining_on_the_calibrated_model_runs_first(world):
    """The default: pretrain on readings simulated from the calibrated model
    (ΔB ≈ 0 there), then fine-tune; that set is the calibrated field plus noise."""
    from magrs.learn.train import calibrated_simulated_set

    m, diag, _, _ = world
    base = CalibratedBase(diag.model, m.recording.rig)
    grid = ds.paper_grid(m.recording.rig)[::60]
    sim_b = calibrated_simulated_set(base, grid, seed=1)
    dev = (sim_b - base.field(grid))[np.abs(sim_b) < m.recording.rig.sensor.range_uT]
    assert 0.1 < np.std(dev) < 1.0  # the model's noise, nothing else
    cfg = TrainConfig(pretrain_epochs=1, finetune_epochs=2, batch_size=64, max_seconds=6)
    _, hist = train_pirnet(m.recording, (grid, sim_b), model_config=SMALL, config=cfg, progress=False,
                           log=lambda s: None, base=diag.model)  # fmt: skip
    assert hist.phase[0] == "pretrain" and "finetune" in hist.phase


def test_direct_variant_beats_the_calibrated_lm(world):
    m, diag, model, _ = world
    cal = localize_calibrated(diag.model, m.test.B, m.test.t)
    d = localize_direct(model, m.test.B, cal.pose, t=m.test.t)
    pe0, _ = magrs.pose_errors(cal.pose, m.test.pose)
    pe1, _ = magrs.pose_errors(d["pose"], m.test.pose)
    assert np.all(np.isfinite(d["pose"])) and pe1.mean() < 0.8 * pe0.mean(), (pe1.mean(), pe0.mean())
    assert np.all(d["position_std_mm"] > 0) and np.all(d["residual_uT"] < 50.0)


def test_round_trip_keeps_the_base_and_old_files_load(world, tmp_path):
    _m, diag, model, _ = world
    model.save(tmp_path / "p.pt")
    raw = torch.load(str(tmp_path / "p.pt"), weights_only=True)
    assert raw["version"] == 2 and json.loads(raw["base_model"])["spec"] == diag.model.spec
    back = load_pirnet(tmp_path / "p.pt")
    assert back.base is not None and back.base.doc["spec"] == diag.model.spec
    p, t = _poses(9, 5, model.rig), np.arange(9.0)
    np.testing.assert_array_equal(back.corrected_field(p, t), model.corrected_field(p, t))
    # a dipole-base model is written as version 1, without a base: what older magrs wrote and reads
    rig = model.rig
    dip = PIRNet(SMALL, rig, Normalization.for_rig(rig, 100.0, 5.0), background_uT=np.ones((25, 3)))
    dip.save(tmp_path / "d.pt")
    d = torch.load(str(tmp_path / "d.pt"), weights_only=True)
    assert d["version"] == 1 and "base_model" not in d
    old = load_pirnet(tmp_path / "d.pt")
    assert old.base is None and old.base_name == "dipole"
    np.testing.assert_array_equal(old.corrected_field(p), magrs.simulate(rig, p))
    d["version"] = 99
    torch.save(d, str(tmp_path / "v99.pt"))
    with pytest.raises(magrs.MagrsError, match="version 99 is not supported"):
        load_pirnet(tmp_path / "v99.pt")


def test_a_model_of_another_rig_is_a_clear_error(world):
    _, diag, _, _ = world
    other = magrs.Rig.grid(3, 4, 30.0)
    with pytest.raises(magrs.MagrsError, match="another rig"):
        PIRNet(PIRNetConfig(rows=3, cols=4), other, Normalization.for_rig(other, 100.0, 5.0), base=diag.model)


def test_evaluate_and_localize_commands_with_physics_plus_pirnet(world, tmp_path, capsys):
    m, diag, model, _ = world
    rig = m.recording.rig
    magrs.write_recording(tmp_path / "test.h5", m.test)
    diag.write(tmp_path / "diag")
    model.save(tmp_path / "phys.pt")
    plut = build_lut_for(model, step_mm=40.0, n_orientations=24)
    assert plut.base_model is not None and "calibrated" in plut.model
    plut.save(tmp_path / "lut_phys.npz")
    from magrs.solve.lut import build_lut

    dlut = build_lut(lambda p: magrs.simulate(rig, p), rig, step_mm=40.0, n_orientations=24)
    dlut.background_uT = np.nanmean(m.recording.background, axis=0)
    dlut.save(tmp_path / "lut.npz")
    out = tmp_path / "ev"
    argv = ["evaluate", str(tmp_path / "test.h5"), "--lut", str(tmp_path / "lut.npz"), "--out-dir", str(out)]
    argv += ["--model", str(tmp_path / "diag" / "model.json"), "--pirnet-physics", str(tmp_path / "phys.pt")]
    import matplotlib

    matplotlib.use("Agg")
    # the test set doubles as a tracked sequence (III-D): the physics rows follow the tracked baseline
    argv_dyn = ["--lut-physics", str(tmp_path / "lut_phys.npz"), "--dynamic", str(tmp_path / "test.h5")]
    assert main([*argv, *argv_dyn]) == 0
    text = capsys.readouterr().out
    table1 = json.loads((out / "table1.json").read_text())
    rows = {r["method"]: r for r in table1["table"]}
    dyn = {r["method"]: r for r in table1["dynamic"]["physics_rows"]}
    assert set(dyn) == {"Calibrated physics (diagnose)", "Physics + PIRNet (direct)", "Physics + PIRNet + LUT"}
    assert dyn["Physics + PIRNet (direct)"]["pos_mm"] < table1["dynamic"]["baseline_pos_mean_mm"]
    assert "dynamic circle, Physics + PIRNet (direct)" in text
    for name in ("Calibrated physics (diagnose)", "Physics + PIRNet (direct)", "Physics + PIRNet + LUT"):
        assert name in rows and name in text
    assert rows["Physics + PIRNet (direct)"]["family"] == "physics+pirnet"
    assert rows["Physics + PIRNet (direct)"]["pos_mm"] < rows["Calibrated physics (diagnose)"]["pos_mm"]
    # a physics model passed where a dipole-base one belongs is a clear error
    assert main(["evaluate", str(tmp_path / "test.h5"), "--lut", str(tmp_path / "lut.npz"),
                 "--pirnet", str(tmp_path / "phys.pt"), "--out-dir", str(out)]) == 2  # fmt: skip
    assert "--pirnet-physics" in capsys.readouterr().err
    # magrs localize --pirnet with a calibrated base: raw readings, calibrated LM, then calibrated + ΔB
    assert main(["localize", str(tmp_path / "test.h5"), "--pirnet", str(tmp_path / "phys.pt"),
                 "--out", str(tmp_path / "o.h5")]) == 0  # fmt: skip
    text = capsys.readouterr().out
    assert "calibrated (" in text and "+ PIRNet (direct LM)" in text and "raw readings" in text, text
    est = magrs.read_poses(tmp_path / "o.h5")
    pe, _ = magrs.pose_errors(est.pose, m.test.pose)
    assert pe.mean() < 0.9 * rows["Calibrated physics (diagnose)"]["pos_mm"] + 0.05
