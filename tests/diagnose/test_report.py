"""Reports that say what they mean: saturation only where readings reach the
rail (with how many), RMS per reading next to the RMS of configuration means,
and what physics each effect stands for, in words."""

import dataclasses

import numpy as np

import magrs
from magrs.diagnose import diagnose
from magrs.diagnose.data import clip_level
from magrs.physics import effects as fx
from magrs.physics.datasets import measured_like


def _readings(seed=0, g=12, repeats=50, n=4):
    rng = np.random.default_rng(seed)
    true = rng.uniform(-300, 300, (g, n, 3))
    b = np.repeat(true, repeats, axis=0) + rng.normal(0, 0.3, (g * repeats, n, 3))
    return b, np.repeat(np.arange(g), repeats)


def test_quantised_repeats_of_the_strongest_configuration_are_not_a_clip():
    rig = magrs.Rig.grid(2, 2, 40.0)
    b, config = _readings()
    # the strongest configuration: all 50 repeats of one axis quantised to one value, the largest of the recording
    b[config == 3, 1, 2] = 700.0
    level, mask = clip_level(b, rig, config)
    assert level is None and not mask.any()


def test_a_common_clip_below_the_range_and_the_rail_are_found_and_counted():
    rig = magrs.Rig.grid(2, 2, 40.0)
    b, config = _readings(1)
    clipped = np.clip(b, -250.0, 250.0)
    level, mask = clip_level(clipped, rig, config)
    assert level == 250.0 and mask.sum() == int((np.abs(b) >= 250.0 - 0.51 * rig.sensor.lsb_uT).sum()) > 0
    rail = b.copy()
    rail[:7, 2, 0] = rig.sensor.range_uT  # seven readings at the rail of sensor 2
    level, mask = clip_level(rail, rig, config)
    assert level == rig.sensor.range_uT and mask.sum() == 7 and set(np.flatnonzero(mask.any(axis=(0, 2)))) == {2}


def test_saturation_is_reported_with_its_clipped_readings_and_rms_per_reading(tmp_path):
    rig = dataclasses.replace(magrs.Rig.default(), sensor=magrs.rig.SensorModel(range_uT=500.0))
    m = measured_like(rig, [fx.BackgroundField([20.0, -5.0, -40.0])], seed=3, n_configs=96, repeats=10)
    rec = m.recording
    n_rail = int((np.abs(rec.B) >= 500.0 - 1e-9).sum())
    assert n_rail > 0
    path = tmp_path / "rec.h5"
    magrs.write_recording(path, rec)
    d = diagnose(magrs.read_recording(path))
    sat = [e for e in d.effects if e["name"] == "saturation"]
    assert len(sat) == 1 and sat[0]["evidence"]["clipped_readings"] == n_rail
    assert set(sat[0]["sensors"]) == set(np.flatnonzero((np.abs(rec.B) >= 500.0 - 1e-9).any(axis=(0, 2))))
    # RMS per reading is at the noise floor; the RMS of configuration means is sqrt(10) below it, and said so
    assert abs(d.after["rms_uT"] / d.noise_floor_uT - 1.0) < 0.1
    assert abs(d.after["rms_uT_config_means"] * np.sqrt(10) / d.noise_floor_uT - 1.0) < 0.15
    assert d.after["repeats_per_config"] == 10
    page = d.write(tmp_path / "out")["html"].read_text()
    assert "RMS per reading" in page and "RMS of the configuration means" in page
    assert f"{n_rail} readings at" in page
    assert "what physics was left out" in page
    for e in d.effects:
        assert fx.CATALOGUE[e["name"]].what_was_left_out().replace("'", "&#x27;") in page


def test_no_saturation_without_a_clipped_reading(tmp_path):
    # coarse quantisation (LSB half the noise): the strongest configuration's repeats share a few values
    rig = dataclasses.replace(
        magrs.Rig.default(), sensor=magrs.rig.SensorModel(range_uT=4900.0, lsb_uT=0.15, noise_uT=0.3)
    )
    m = measured_like(rig, [fx.BackgroundField([20.0, -5.0, -40.0])], seed=4, n_configs=96, repeats=10)
    d = diagnose(m.recording)
    assert "saturation" not in {e["name"] for e in d.effects}
    assert d.locate["clipped_readings"] == 0


def test_every_catalogue_effect_says_what_physics_was_left_out():
    for name, cls in fx.CATALOGUE.items():
        words = cls.what_was_left_out()
        assert len(words) > 20 and name not in words, name


def test_per_axis_rails_clip_each_axis_at_its_own_rail(tmp_path):
    # x and y rail at 3000 uT, z at 7900 uT (an MLX90393-like board whose z range exceeds x and y): z readings
    # between the two rails are valid and must not be predicted clipped at the lower rail (that left ~1e6
    # chi2/dof and ~90 uT RMS at every sensor of the MLX board)
    rig = dataclasses.replace(magrs.Rig.mlx_board(), sensor_range_uT=[3000.0, 3000.0, 7900.0])
    rec = measured_like(rig, [], seed=1, n_configs=96, repeats=10).recording
    rails = rig.range_uT_axes
    at_rail = np.abs(rec.B) >= rails - 0.51 * rig.lsb_uT_axes
    between = (np.abs(rec.B[..., 2]) > 3000.0) & ~at_rail[..., 2]
    assert at_rail[..., :2].sum() > 0 and between.sum() > 100  # x/y readings at their rail, z readings above it
    path = tmp_path / "rec.h5"
    magrs.write_recording(path, rec)
    d = diagnose(magrs.read_recording(path))
    sat = [e for e in d.effects if e["name"] == "saturation"]
    assert len(sat) == 1 and sat[0]["evidence"]["clipped_readings"] == int(at_rail.sum())
    assert d.after["chi2_per_dof"] < 1.3 and not d.unexplained["significant"]
    # the calibrated model leaves out each axis at its own rail, not every axis at the lowest one
    w = d.model.weights(rec.B)
    assert np.all(w[at_rail] == 0) and np.all(w[..., 2][between] > 0)
    page = d.write(tmp_path / "out")["html"].read_text()
    assert f"{int(at_rail.sum())} readings at &plusmn;3000 to 7900 uT" in page
