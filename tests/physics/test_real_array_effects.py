"""The Python catalogue classes of the real-array terms (LocalIron,
SensorOrientation, SensorTimeSkew) through magrs.simulate, each against an
independent closed form written here in numpy; their draws and checks."""

import math

import numpy as np
import pytest

import magrs
from magrs.physics import effects as fx


def _rodrigues(rv_deg):
    th = math.radians(float(np.linalg.norm(rv_deg)))
    if th == 0:
        return np.eye(3)
    k = np.asarray(rv_deg, dtype=float) / np.linalg.norm(rv_deg)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * kx + (1 - math.cos(th)) * kx @ kx


def _dipole_uT(k_uT_mm3, r_mm):
    """Field (..., 3) uT of the dipole k (uT mm^3, = mu0 m / 4 pi) at offsets r (..., 3) mm."""
    d = np.linalg.norm(r_mm, axis=-1, keepdims=True)
    u = r_mm / d
    return (3 * np.sum(k_uT_mm3 * u, axis=-1, keepdims=True) * u - k_uT_mm3) / d**3


@pytest.fixture(scope="module")
def rig():
    return magrs.Rig.default()


@pytest.fixture(scope="module")
def poses(rig):
    rng = np.random.default_rng(3)
    ax = rng.normal(size=(40, 3))
    return np.hstack([rng.uniform(*rig.workspace.as_array(), (40, 3)), ax / np.linalg.norm(ax, axis=1, keepdims=True)])


def test_local_iron_is_the_dipole_of_the_moment_the_field_induces(rig, poses):
    pos, chi = np.array([-35.0, 40.0, 14.0]), 2714.0
    bg = np.array([20.0, -5.0, 40.0])
    got = magrs.simulate(rig, poses, effects=[fx.BackgroundField(bg.tolist()), fx.LocalIron(pos.tolist(), chi)])
    plain = magrs.simulate(rig, poses, effects=[fx.BackgroundField(bg.tolist())])
    # FORMAT: m = chi V 1e-9 B / mu0 (A m^2, B in T), i.e. k = mu0 m / 4 pi = chi V B / 4 pi in uT mm^3
    probe = magrs.Rig(pos[None], magnet=rig.magnet)
    b_at = magrs.simulate(probe, poses)[:, 0] + bg  # the magnet's field plus the ambient one at the object
    k = chi / (4 * np.pi) * b_at  # (T, 3)
    want = _dipole_uT(k[:, None, :], rig.sensor_positions[None] - pos)
    np.testing.assert_allclose(got - plain, want, rtol=1e-9, atol=1e-9)
    assert np.abs(want).max() > 10.0  # a screw 15 mm from a sensor matters


def test_a_turned_sensor_reads_the_field_in_its_turned_axes(rig, poses):
    rv = [0.0, 0.0, 90.0]
    got = magrs.simulate(rig, poses, effects=[fx.SensorOrientation(7, rv)])
    plain = magrs.simulate(rig, poses)
    q = _rodrigues(rv)
    np.testing.assert_allclose(got[:, 7], plain[:, 7] @ q, rtol=1e-12, atol=1e-9)  # Q^T b, row-wise
    np.testing.assert_array_equal(np.delete(got, 7, axis=1), np.delete(plain, 7, axis=1))
    # 90 deg about z: the sensor's x axis points along the array's y
    np.testing.assert_allclose(got[:, 7, 0], plain[:, 7, 1], atol=1e-9)


def test_time_skew_samples_each_sensor_at_its_own_instant(rig):
    t = np.arange(50) * 0.01
    v = np.array([300.0, -150.0, 100.0])  # mm/s, a straight line at constant speed (interpolation is exact)
    p0 = np.array([-40.0, 20.0, 80.0])
    axis = np.array([0.0, 0.6, 0.8])
    poses = np.hstack([p0 + t[:, None] * v, np.tile(axis, (len(t), 1))])
    skew = np.arange(rig.n_sensors) * 0.4e-3
    got = magrs.simulate(rig, poses, effects=[fx.SensorTimeSkew(skew.tolist())], t=t)
    for i in (0, 12, 24):
        ti = t[5:-5] + skew[i]
        at = np.hstack([p0 + ti[:, None] * v, np.tile(axis, (len(ti), 1))])
        np.testing.assert_allclose(got[5:-5, i], magrs.simulate(rig, at)[:, i], rtol=1e-9, atol=1e-7)
    assert np.abs(got[5:-5, 24] - magrs.simulate(rig, poses)[5:-5, 24]).max() > 1.0


def test_draws_and_parameter_checks(rig):
    e = fx.draw_effect("local_iron", rig, seed=4)
    d = np.linalg.norm(rig.sensor_positions - np.asarray(e.position_mm), axis=1).min()
    assert 20.0 <= d <= 150.0 and 500.0 <= e.chi_volume_mm3 <= 20000.0
    turn = fx.draw_effect("sensor_orientation", rig, seed=5)
    assert abs(np.linalg.norm(turn.rotation_deg) - 90.0) < 1e-9 or abs(np.linalg.norm(turn.rotation_deg) - 180.0) < 1e-9
    with pytest.raises(magrs.MagrsError, match=r"sensor_orientation\.sensor"):
        magrs.simulate(rig, np.zeros((1, 6)) + [0, 0, 80, 0, 0, 1], effects=[fx.SensorOrientation(25, [0, 0, 90.0])])
    with pytest.raises(magrs.MagrsError, match=r"sensor_time_skew\.skew_s"):
        magrs.simulate(rig, np.zeros((1, 6)) + [0, 0, 80, 0, 0, 1], effects=[fx.SensorTimeSkew([0.0] * 3)])
    # the seeded draws of earlier releases repeat: the new terms are drawn only by name
    names = {e.name for s in range(40) for e in fx.random_effects(rig, s, dynamic=True)}
    assert not names & {"local_iron", "sensor_orientation", "sensor_time_skew"}
