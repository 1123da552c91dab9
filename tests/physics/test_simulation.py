import numpy as np
import pytest

import magrs
from conftest import random_poses


def dipole_eq_4_6(sensors, pose, k):
    """The paper's eq. 4-6 written out component by component (independent oracle)."""
    a, b, c, m, n, p = pose
    out = np.empty((len(sensors), 3))
    for i, (x, y, z) in enumerate(sensors):
        dx, dy, dz = x - a, y - b, z - c
        r = np.sqrt(dx * dx + dy * dy + dz * dz)
        dot = m * dx + n * dy + p * dz
        out[i] = [
            k * (3 * dot * dx / r**5 - m / r**3),
            k * (3 * dot * dy / r**5 - n / r**3),
            k * (3 * dot * dz / r**5 - p / r**3),
        ]
    return out


def test_matches_the_papers_equations(rig):
    poses = random_poses(20, 1, rig)
    b = magrs.simulate(rig, poses)
    assert b.shape == (20, 25, 3) and b.dtype == np.float64
    k = rig.magnet.strength_uT_mm3
    for t in range(20):
        np.testing.assert_allclose(b[t], dipole_eq_4_6(rig.sensor_positions, poses[t], k), rtol=1e-12, atol=1e-12)


def test_on_axis_and_equatorial_limits(rig):
    k = rig.magnet.strength_uT_mm3
    # magnet 100 mm above sensor 12 (the centre), axis up: on-axis 2k/r^3 (pointing at -z side: r = -z)
    b = magrs.simulate(rig, [0, 0, 100, 0, 0, 1])[0, 12]
    np.testing.assert_allclose(b, [0, 0, 2 * k / 100**3], rtol=1e-12, atol=1e-9)
    b = magrs.simulate(rig, [0, 0, 100, 1, 0, 0])[0, 12]
    np.testing.assert_allclose(b, [-k / 100**3, 0, 0], rtol=1e-12, atol=1e-9)


def test_axis_is_normalised_and_field_is_linear_in_moment(rig):
    p = np.array([10.0, -5, 90, 0, 0, 2.0])
    np.testing.assert_allclose(magrs.simulate(rig, p), magrs.simulate(rig, [10, -5, 90, 0, 0, 1]))
    rig2 = magrs.Rig.default()
    rig2.magnet.remanence_T = 2 * rig.magnet.remanence_T
    np.testing.assert_allclose(magrs.simulate(rig2, p), 2 * magrs.simulate(rig, p), rtol=1e-13)


def test_noise_has_the_rigs_sigma_and_is_seeded(rig):
    poses = np.tile([0, 0, 100, 0, 0, 1.0], (400, 1))
    clean = magrs.simulate(rig, poses)
    noisy = magrs.simulate(rig, poses, noise=True, seed=3)
    d = noisy - clean
    assert abs(d.std() - 0.3) < 0.01
    assert abs(d.mean()) < 0.01
    np.testing.assert_array_equal(noisy, magrs.simulate(rig, poses, noise=True, seed=3))
    assert abs((magrs.simulate(rig, poses, noise=1.5, seed=1) - clean).std() - 1.5) < 0.05


def test_bad_input(rig):
    with pytest.raises(magrs.MagrsError, match="poses"):
        magrs.simulate(rig, np.zeros((3, 5)))
    with pytest.raises(magrs.MagrsError, match=r"poses.*finite"):
        magrs.simulate(rig, [np.nan, 0, 100, 0, 0, 1])
    with pytest.raises(magrs.MagrsError, match="axis"):
        magrs.simulate(rig, [0, 0, 100, 0, 0, 0])
    with pytest.raises(magrs.MagrsError, match="model"):
        magrs.simulate(rig, [0, 0, 100, 0, 0, 1], model="quadrupole")
    with pytest.raises(magrs.MagrsError, match="empty"):
        magrs.simulate(rig, np.zeros((0, 6)))
    with pytest.raises(magrs.MagrsError, match="rig"):
        magrs.simulate("rig", [0, 0, 100, 0, 0, 1])
    with pytest.raises(ValueError, match="noise"):
        magrs.simulate(rig, [0, 0, 100, 0, 0, 1], noise=-1.0)


def test_exact_and_octupole_models_tend_to_the_dipole_far_away():
    rig = magrs.Rig.grid(3, 3, 400.0)
    rig.workspace = magrs.Workspace((-100, -100, 300), (100, 100, 900))
    pose = np.array([10.0, -20.0, 600.0, 0.3, 0.1, 0.95])
    d, o, e = (magrs.simulate(rig, pose, model=m) for m in ("dipole", "octupole", "exact"))
    scale = np.max(np.abs(d))
    # finite size: relative error ~ |q| / r^2 ~ 69 mm^2 / (600 mm)^2 for the ring
    assert 1e-5 < np.max(np.abs(e - d)) / scale < 1e-3
    # the octupole term removes it to the next order (r^-4)
    assert np.max(np.abs(e - o)) / scale < 1e-7


def test_exact_model_near_field_differs_from_the_dipole_and_octupole_closes_most_of_the_gap(rig):
    pose = np.array([0.0, 0.0, 30.0, 0.0, 0.0, 1.0])
    d, o, e = (magrs.simulate(rig, pose, model=m) for m in ("dipole", "octupole", "exact"))
    err_d = np.abs(d - e).max()
    err_o = np.abs(o - e).max()
    assert err_d > 1.0  # uT: finite size matters at 30 mm
    assert err_o < 0.2 * err_d


def test_sensor_inside_the_magnet_is_an_error(rig):
    with pytest.raises(magrs.MagrsError, match="inside the magnet"):
        magrs.simulate(rig, [-73.0, -80.0, 2.0, 0, 0, 1], model="exact")


def test_exact_sphere_is_a_dipole(rig):
    r2 = magrs.Rig.default()
    r2.magnet = magrs.Magnet(shape="sphere", outer_radius_mm=5.0, remanence_T=1.3)
    pose = [10.0, 5.0, 70.0, 0.0, 0.6, 0.8]
    np.testing.assert_allclose(magrs.simulate(r2, pose, model="exact"), magrs.simulate(r2, pose), rtol=1e-12)
