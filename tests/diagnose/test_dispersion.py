"""Claims judged against the misfit that stays (issue 12): with an effect
outside the catalogue (a compressive, non-linear response at two sensors of a
10-sensor board, added by hand to readings of magrs's own simulator) a term
that only soaks up part of the misfit is not claimed, while the true terms
stay claimed."""

import dataclasses
import json

import numpy as np

import magrs
from magrs.diagnose import diagnose
from magrs.diagnose.dispersion import concentrated_sensors, dominant_sensors
from magrs.physics import effects as fx
from magrs.physics.datasets import measured_like

from .test_concentration import ten_sensor_board

#: The sensors given a non-linear response, and its size (compression c (b / range)^2, as in the
#: independent benchmark's ``nonlinear_response``).
BENT = (2, 7)
C = 0.1


def test_a_term_soaking_up_an_outside_misfit_is_not_claimed(tmp_path):
    rig = ten_sensor_board()
    gain = fx.SensorGain.random(rig, 0.05, seed=2)
    # the exact magnet body (finite size) and real gains, then a response outside the catalogue at two sensors
    m = measured_like(rig, [gain], seed=6, n_configs=150, repeats=8)
    b = m.recording.B.copy()
    for i in BENT:
        b[:, i] = b[:, i] * (1.0 - C * (b[:, i] / rig.sensor.range_uT) ** 2)
    d = diagnose(dataclasses.replace(m.recording, B=b))

    claimed = {e["name"]: e for e in d.effects}
    out = {e["name"]: e for e in d.not_claimed}
    # the true terms stay claimed, and what the re-test found for them is in their evidence
    assert {"finite_magnet_size", "sensor_gain"} <= set(claimed), (claimed.keys(), out.keys())
    good = [i for i in range(rig.n_sensors) if i not in BENT]
    got = np.asarray(claimed["sensor_gain"]["params"]["gain"])
    assert np.abs(got[good] - gain.gain[good]).max() < 0.01
    # sensor positions soak up part of the compression (and pass plain BIC by far): not claimed
    assert "sensor_position" not in claimed and "sensor_position" in out
    assert claimed["sensor_gain"]["evidence"]["quasi_delta_bic"] > 25.0
    assert "may be absorbing the unexplained residual" in out["sensor_position"]["reason"]
    ev = out["sensor_position"]["evidence"]
    assert ev["quasi_delta_bic"] <= 25.0 < ev["delta_bic"]
    assert not any("sensor_position" in pair for pair in d.confounded)
    # the model stays wrong and says where; the calibrated model keeps every accepted term
    assert d.after["chi2_per_dof"] > 1.5 and d.unexplained["significant"]
    assert set(BENT) <= set(d.unexplained["sensors"])
    assert "sensor_position" in {e["name"] for e in d.model.spec["effects"]}
    paths = d.write(tmp_path)
    rep = json.loads(paths["report"].read_text())
    assert [e["name"] for e in rep["not_claimed"]] == [e["name"] for e in d.not_claimed]
    assert "sensor_position" not in {e["name"] for e in rep["effects"]}
    assert "Not claimed: may be absorbing the unexplained residual" in paths["html"].read_text()


def test_the_concentrated_sensors_are_those_beyond_the_noise_band():
    rig = ten_sensor_board()
    rng = np.random.default_rng(3)
    w = np.ones((200, rig.n_sensors, 3))
    data = type("D", (), {"w": w, "n_residuals": w.size})()
    z = rng.normal(size=w.shape)
    z[:, 4] *= 3.0  # chi2/dof 9 at sensor 4
    z[:, 6] *= 1.1  # 1.21: inside the band (1 + 5 sqrt(2/600) = 1.29)
    assert np.flatnonzero(concentrated_sensors(data, z, 0)).tolist() == [4]  # type: ignore[arg-type]


def test_the_sensors_holding_the_misfit_stand_out_by_orders_of_magnitude():
    rig = ten_sensor_board()
    rng = np.random.default_rng(4)
    w = np.ones((200, rig.n_sensors, 3))
    data = type("D", (), {"w": w, "rig": rig})()
    base = rng.normal(size=w.shape) * 9.0  # every sensor beyond the noise band (chi2/dof ~ 81) ...
    z = base.copy()
    z[:, [3, 8]] *= 12.0  # ... and two hold a hundred times more
    assert np.flatnonzero(dominant_sensors(data, z)).tolist() == [3, 8]  # type: ignore[arg-type]
    z = base.copy()
    z[:, :6] *= 12.0  # six of ten: the misfit is spread over the array, none is left out
    assert not dominant_sensors(data, z).any()  # type: ignore[arg-type]


def test_a_gain_far_below_any_real_sensor_tolerance_is_not_claimed(tmp_path):
    # per-axis gains of 1 +- 0.02 % (RMS): with readings of hundreds to thousands of uT and 20 repeats the fit
    # finds them at many sigma, but no real sensor is calibrated that well: a gain that small takes up a small
    # misfit that scales with the field; kept in the calibrated model, not claimed
    rig = magrs.Rig.default()
    tiny = fx.SensorGain(1.0 + np.random.default_rng(8).normal(0.0, 2e-4, (rig.n_sensors, 3)))
    real = fx.SensorGain.random(rig, 0.02, seed=9)
    for gain, claimed_as in ((tiny, False), (real, True)):
        m = measured_like(rig, [gain], seed=10, n_configs=120, repeats=20)
        d = diagnose(m.recording)
        claimed = {e["name"] for e in d.effects}
        out = {e["name"]: e for e in d.not_claimed}
        assert ("sensor_gain" in claimed) is claimed_as, (claimed, out.keys())
        assert "sensor_gain" in {e["name"] for e in d.model.spec["effects"]}  # in the model either way
        if not claimed_as:
            assert "immaterial (RMS gain deviation" in out["sensor_gain"]["reason"]
            assert d.after["chi2_per_dof"] < 1.3 and not d.unexplained["significant"]
