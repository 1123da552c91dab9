"""Lookup-table compensation (rust/src/lut.rs via magrs.lut); no torch needed."""

import numpy as np
import pytest

import magrs
from magrs import _core
from magrs.physics.datasets import fibonacci_sphere
from magrs.solve.lut import LookupTable, build_lut, lut_grid


def linear(p: np.ndarray) -> np.ndarray:
    return np.stack([0.5 + 0.01 * p[..., 0] - 0.02 * p[..., 2], -1 + 0.03 * p[..., 1], 0.2 * p[..., 0]], axis=-1)


def table(rig, fn, n_ori=20, **kw):
    xs, ys, zs = lut_grid(rig, 20.0)
    ori = fibonacci_sphere(n_ori)
    g = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), axis=-1)  # (nx, ny, nz, 3)
    d = np.repeat(fn(g)[:, :, :, None, :], n_ori, axis=3)
    return LookupTable(xs, ys, zs, ori, d, np.zeros_like(d), rig, **kw)


def test_trilinear_reproduces_a_linear_function_exactly(rig):
    t = table(rig, linear)
    rng = np.random.default_rng(0)
    q = np.hstack([rng.uniform([-80, -80, 60], [80, 80, 140], (200, 3)), fibonacci_sphere(200)])
    dp, ax, out = t.interpolate(q)
    np.testing.assert_allclose(dp, linear(q[:, :3]), atol=1e-12)
    np.testing.assert_allclose(ax, q[:, 3:], atol=1e-12)
    assert not out.any()


def test_outside_the_grid_is_clamped_and_flagged(rig):
    t = table(rig, linear)
    q = np.array([[95.0, 0.0, 100.0, 0, 0, 1], [0.0, 0.0, 30.0, 0, 0, 1], [10.0, 10.0, 100.0, 0, 0, 1]])
    dp, _, out = t.interpolate(q)
    assert out.tolist() == [True, True, False]
    np.testing.assert_allclose(dp[0], linear(np.array([80.0, 0.0, 100.0])), atol=1e-12)
    np.testing.assert_allclose(dp[1], linear(np.array([0.0, 0.0, 60.0])), atol=1e-12)
    p, out2 = t.apply(np.array([[np.nan, 0, 100, 0, 0, 1]]))
    assert np.isnan(p).all() and out2[0]


def test_slerp_endpoints_and_midpoint():
    a = np.array([[1.0, 0, 0], [0, 0, 1.0]])
    b = np.array([[0, 1.0, 0], [0, 0.6, 0.8]])
    np.testing.assert_allclose(_core.slerp(a, b, np.zeros(2)), a, atol=1e-15)
    np.testing.assert_allclose(_core.slerp(a, b, np.ones(2)), b, atol=1e-15)
    m = _core.slerp(a, b, np.full(2, 0.5))
    np.testing.assert_allclose(np.linalg.norm(m, axis=1), 1.0)
    ang = lambda x, y: np.arccos(np.clip(np.sum(x * y, 1), -1, 1))  # noqa: E731
    np.testing.assert_allclose(ang(a, m), ang(m, b), atol=1e-12)
    np.testing.assert_allclose(m[0], [2**-0.5, 2**-0.5, 0], atol=1e-15)


def test_corrections_invert_known_pose_pairs():
    t = np.array([[1.0, 2, 3, 0, 0, 1], [0, 0, 100, 0, 1, 0]])
    e = np.array([[0.5, 2, 4, 0, 0.1, 1], [1, 1, 99, 1, 0, 0]])
    dp, rv = _core.lut_corrections(t, e)
    np.testing.assert_allclose(dp, t[:, :3] - e[:, :3])
    np.testing.assert_allclose(np.linalg.norm(rv[1]), np.pi / 2)


def test_build_and_apply_recover_a_known_distortion(rig):
    """A uniform 20 uT field the dipole LM does not know biases its estimates;
    a table built from the distorted model removes the bias."""
    bg = np.array([12.0, -9.0, 14.0])

    def forward(p):
        return magrs.simulate(rig, p) + bg

    lut = build_lut(forward, rig, step_mm=20.0, n_orientations=60)
    rng = np.random.default_rng(3)
    n = 120
    ax = rng.normal(size=(n, 3)) + np.array([0.0, 0.0, 2.0])
    truth = np.hstack(
        [rng.uniform([-70, -70, 65], [70, 70, 135], (n, 3)), ax / np.linalg.norm(ax, axis=1, keepdims=True)]
    )
    est = magrs.localize(forward(truth), rig).pose
    pe0, oe0 = magrs.pose_errors(est, truth)
    corr, out = lut.apply(est)
    pe1, oe1 = magrs.pose_errors(corr, truth)
    assert pe0.mean() > 1.0
    assert pe1.mean() < 0.3 * pe0.mean() and oe1.mean() < 0.3 * oe0.mean()
    assert out.mean() < 0.1


def test_save_load_round_trip(tmp_path, rig):
    t = table(rig, linear, background_uT=np.ones((25, 3)), model="test")
    path = tmp_path / "lut.npz"
    t.save(path)
    u = LookupTable.load(path)
    assert u.rig == rig and u.model == "test" and u.shape == t.shape
    q = np.array([[3.0, -7.0, 99.0, 0.1, 0.2, 0.97]])
    np.testing.assert_array_equal(u.apply(q)[0], t.apply(q)[0])
    np.testing.assert_array_equal(u.background_uT, t.background_uT)


def test_bad_tables_and_files_raise_magrs_errors(tmp_path, rig):
    xs, ys, zs = lut_grid(rig)
    with pytest.raises(magrs.MagrsError, match="dpos_mm"):
        LookupTable(xs, ys, zs, fibonacci_sphere(4), np.zeros((2, 2, 2, 4, 3)), np.zeros((2, 2, 2, 4, 3)), rig)
    with pytest.raises(magrs.MagrsError, match="strictly increasing"):
        _core.LookupTable(np.array([0.0, 0.0]), ys, zs, np.eye(3)[:1], np.zeros((2 * 9 * 5, 3)), np.zeros((90, 3)))
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"nope")
    with pytest.raises(magrs.MagrsError, match="lookup table"):
        LookupTable.load(bad)


def test_localize_command_applies_the_table(tmp_path, rig):
    from conftest import run_magrs as run

    bg = np.array([10.0, 0.0, -12.0])
    lut = build_lut(lambda p: magrs.simulate(rig, p) + bg, rig, n_orientations=40)
    lut.background_uT = np.zeros((25, 3))
    lut.save(tmp_path / "lut.npz")
    truth = np.tile([10.0, -20.0, 100.0, 0.0, 0.6, 0.8], (20, 1))
    b = magrs.simulate(rig, truth, noise=True, seed=1) + bg
    magrs.write_recording(
        tmp_path / "r.h5", magrs.Recording(rig=rig, t=np.arange(20) / 50, B=b, pose=truth, source="simulated")
    )
    p = run("localize", str(tmp_path / "r.h5"), "--lut", str(tmp_path / "lut.npz"), "--out", str(tmp_path / "o.h5"))
    assert p.returncode == 0, p.stderr
    est = magrs.read_poses(tmp_path / "o.h5")
    pe, _ = magrs.pose_errors(est.pose, truth)
    assert pe.mean() < 0.5 and "lookup table" in p.stdout
