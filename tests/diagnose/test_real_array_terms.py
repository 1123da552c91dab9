"""Effects of real arrays in the diagnosis: a sensor turned by 90 or 180 deg
is one sensor_orientation (not several faulty axes); a steel screw near the
array is a local_iron at its place, started from the best of a grid (its
position has no gradient at zero susceptibility)."""

import numpy as np
import pytest

import magrs
from magrs.diagnose import diagnose
from magrs.diagnose.locate import find_turns
from magrs.physics import effects as fx
from magrs.physics.datasets import measured_like


def _rodrigues(rv_deg):
    th = np.radians(float(np.linalg.norm(rv_deg)))
    if th == 0:
        return np.eye(3)
    k = np.asarray(rv_deg, dtype=float) / np.linalg.norm(rv_deg)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx


def _angle_deg(a_deg, b_deg):
    c = (np.trace(_rodrigues(a_deg).T @ _rodrigues(b_deg)) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


@pytest.fixture(scope="module")
def turned(tmp_path_factory):
    rig = magrs.Rig.default()
    truth = [
        fx.BackgroundField([20.0, -12.0, 38.0]),
        fx.SensorOrientation(7, [0.0, 0.0, 180.0]),
        fx.SensorOrientation(13, [0.0, 0.0, 90.0]),
    ]
    m = measured_like(rig, truth, seed=3, n_configs=100, repeats=8, n_test=10)
    path = tmp_path_factory.mktemp("turned") / "rec.h5"
    magrs.write_recording(path, m.recording)
    return truth, diagnose(magrs.read_recording(path))


def test_turned_sensors_are_one_rotation_each_not_faulty_axes(turned):
    truth, d = turned
    names = [e["name"] for e in d.effects]
    assert "faulty_sensor" not in names, d.effects
    turns = {e["params"]["sensor"]: e["params"]["rotation_deg"] for e in d.effects if e["name"] == "sensor_orientation"}
    assert set(turns) == {7, 13}, d.effects
    for t in truth[1:]:
        assert _angle_deg(turns[t.sensor], t.rotation_deg) < 1.0, (t.sensor, turns[t.sensor])
    assert d.after["chi2_per_dof"] < 1.5


def test_an_inverted_axis_is_not_a_turn():
    """A single sign flip is an improper map: no rotation is proposed for it."""
    rig = magrs.Rig.default()
    m = measured_like(rig, [fx.FaultySensor(4, 1, "sign_flip")], seed=2, n_configs=60, repeats=4, n_test=5)
    from magrs.diagnose.data import prepare
    from magrs.diagnose.model import Model

    data = prepare(m.recording, rig, 2000)
    pred = Model(rig, "dipole", data).predict([])
    assert find_turns(data, pred) == []
    m2 = measured_like(rig, [fx.SensorOrientation(4, [180.0, 0.0, 0.0])], seed=2, n_configs=60, repeats=4, n_test=5)
    data2 = prepare(m2.recording, rig, 2000)
    (t,) = find_turns(data2, Model(rig, "dipole", data2).predict([]))
    assert t.params["sensor"] == 4 and _angle_deg(t.params["rotation_deg"], [180.0, 0.0, 0.0]) < 3.0


def test_a_screw_near_the_array_is_local_iron_at_its_place(tmp_path):
    rig = magrs.Rig.default()
    screw = fx.LocalIron([-35.0, 42.0, 15.0], 4 * np.pi * 6.0**3)
    truth = [fx.BackgroundField([25.0, -10.0, 35.0]), screw]
    m = measured_like(rig, truth, seed=5, n_configs=100, repeats=8, n_test=10)
    path = tmp_path / "rec.h5"
    magrs.write_recording(path, m.recording)
    d = diagnose(magrs.read_recording(path))
    found = {e["name"]: e["params"] for e in d.effects}
    assert "local_iron" in found, (d.effects, d.rejected)
    assert np.linalg.norm(np.subtract(found["local_iron"]["position_mm"], screw.position_mm)) < 3.0, found
    assert abs(found["local_iron"]["chi_volume_mm3"] / screw.chi_volume_mm3 - 1) < 0.15, found
    assert "sensor_gain" not in found and d.after["chi2_per_dof"] < 1.5
    assert "small piece of iron" in fx.LocalIron.what_was_left_out()
