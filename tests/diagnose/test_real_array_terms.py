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


def _quat_mul(a, b):
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        -1,
    )


def _quat_matrix(q):
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def test_a_marker_offset_is_found_in_the_body_frame_the_recording_gives(tmp_path):
    """FORMAT 1a: with /frames/orientation the magnet frame of marker_offset is
    the recorded body orientation (here turned about the axis by a random
    angle per configuration, which the shortest-arc frame cannot know)."""
    rig = magrs.Rig.default()
    m = measured_like(rig, [], seed=8, n_configs=100, repeats=6, n_test=5)
    rec = m.recording
    rng = np.random.default_rng(1)
    g = int(rec.config.max()) + 1
    u = rec.pose[:, 3:]
    q_arc = np.column_stack([1 + u[:, 2], -u[:, 1], u[:, 0], np.zeros(len(u))])  # z -> u, shortest arc
    q_arc /= np.linalg.norm(q_arc, axis=1, keepdims=True)
    phi = rng.uniform(-np.pi, np.pi, g)[rec.config]
    q_spin = np.column_stack([np.cos(phi / 2), 0 * phi, 0 * phi, np.sin(phi / 2)])  # about the body's own axis
    q = _quat_mul(q_arc, q_spin)
    offset_body = np.array([6.0, -3.0, 2.0])
    centre = rec.pose[:, :3] - np.einsum("tij,j->ti", np.array([_quat_matrix(x) for x in q]), offset_body)
    rec.B = magrs.simulate(rig, np.hstack([centre, u]), noise=True, quantize=True, clip=True, seed=4)
    rec.orientation = q
    path = tmp_path / "rec.h5"
    magrs.write_recording(path, rec)
    back = magrs.read_recording(path)
    assert back.orientation is not None
    d = diagnose(back)
    found = {e["name"]: e["params"] for e in d.effects}
    assert "marker_offset" in found, (d.effects, d.rejected)
    assert np.linalg.norm(np.subtract(found["marker_offset"]["offset_mm"], offset_body)) < 0.3, found
    assert d.after["chi2_per_dof"] < 1.5
