import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import magrs
from conftest import random_poses
from magrs.evaluate.bench import scipy_localize, trajectory

RIG = magrs.Rig.default()


def axis_strategy():
    return (
        st.tuples(*[st.floats(-1, 1, allow_subnormal=False) for _ in range(3)])
        .filter(lambda v: 0.2 < np.linalg.norm(v) <= 1.0)
        .map(lambda v: np.array(v) / np.linalg.norm(v))
    )


@given(
    x=st.floats(-80, 80, allow_subnormal=False),
    y=st.floats(-80, 80, allow_subnormal=False),
    z=st.floats(60, 140),
    axis=axis_strategy(),
)
def test_recovers_any_pose_in_the_workspace_from_noiseless_readings(x, y, z, axis):
    truth = np.array([x, y, z, *axis])
    b = magrs.simulate(RIG, truth)
    res = magrs.localize(b, RIG)
    assert res.converged[0], res.termination
    pe, oe = magrs.pose_errors(res.pose, truth)
    assert pe[0] < 1e-6
    assert oe[0] < 1e-6
    assert res.residual_uT[0] < 1e-6


def test_result_fields_and_shapes(rig):
    poses = random_poses(7, 2, rig)
    res = magrs.localize(magrs.simulate(rig, poses, noise=True, seed=0), rig)
    assert len(res) == 7
    assert res.pose.shape == (7, 6)
    assert res.residual_uT.shape == (7,) and res.converged.dtype == np.bool_
    assert res.iterations.shape == (7,) and np.all(res.iterations > 0)
    assert res.covariance.shape == (7, 6, 6)
    assert set(res.termination) <= set(magrs.TERMINATIONS)
    np.testing.assert_allclose(np.linalg.norm(res.pose[:, 3:], axis=1), 1.0, atol=1e-12)
    # residual near the noise level when the model is right
    assert 0.2 < np.mean(res.residual_uT) < 0.4


def test_agrees_with_scipy_least_squares_lm_on_noisy_frames(rig):
    poses = random_poses(25, 5, rig)
    b = magrs.simulate(rig, poses, noise=True, seed=6)
    ours = magrs.localize(b, rig, init=poses)
    ref = np.vstack([scipy_localize(b[i : i + 1], rig, poses[i]) for i in range(len(poses))])
    pe, oe = magrs.pose_errors(ours.pose, ref)
    assert pe.max() < 1e-5, pe.max()
    assert oe.max() < 1e-5, oe.max()
    # and both are within a few Cramer-Rao sigmas of the truth
    err, _ = magrs.pose_errors(ours.pose, poses)
    assert np.all(err < 6 * ours.position_std_mm)


def test_covariance_matches_monte_carlo_scatter(rig):
    """The reported covariance is the Cramer-Rao bound: the empirical scatter of
    estimates over noise draws must match it."""
    truth = np.array([20.0, -30.0, 110.0, 0.3, 0.2, 0.93])
    truth[3:] /= np.linalg.norm(truth[3:])
    n = 600
    b = magrs.simulate(rig, np.tile(truth, (n, 1)), noise=True, seed=42)
    res = magrs.localize(b, rig, init=truth)
    emp = np.cov(res.pose[:, :3].T)
    pred = res.covariance[:, :3, :3].mean(axis=0)
    ratio = np.diag(emp) / np.diag(pred)
    assert np.all((ratio > 0.8) & (ratio < 1.25)), ratio
    # orientation: scatter of the axis vs the rank-5 6x6 block
    emp_u = np.cov(res.pose[:, 3:].T)
    pred_u = res.covariance[:, 3:, 3:].mean(axis=0)
    assert np.trace(emp_u) / np.trace(pred_u) == pytest.approx(1.0, abs=0.2)
    # no variance along the axis itself
    u0 = res.pose[0, 3:]
    c0 = res.covariance[0, 3:, 3:]
    assert abs(u0 @ c0 @ u0) < 1e-9 * np.trace(c0)


def test_tracking_follows_a_trajectory_with_few_iterations(rig):
    truth = trajectory(400, seed=3)
    b = magrs.simulate(rig, truth)
    res = magrs.localize(b, rig, init=truth[0], track=True)
    pe, oe = magrs.pose_errors(res.pose, truth)
    assert pe.max() < 1e-6 and oe.max() < 1e-6
    assert res.iterations.mean() < 8
    assert res.multistart.mean() < 0.05
    cold = magrs.localize(b, rig)
    assert cold.iterations.mean() > res.iterations.mean()


def test_tracking_recovers_from_a_jump(rig):
    truth = trajectory(50, seed=4)
    truth[25] = [-70, 70, 62, 0, 0, -1]
    b = magrs.simulate(rig, truth, noise=True, seed=1)
    res = magrs.localize(b, rig, init=truth[0], track=True)
    pe, _ = magrs.pose_errors(res.pose, truth)
    assert np.all(pe < 1.0), pe.max()


def test_missing_sensors_are_solved_around(rig):
    truth = np.array([15.0, 25.0, 95.0, 0.0, 0.6, 0.8])
    b = magrs.simulate(rig, truth)
    b[0, [0, 6, 12, 18]] = np.nan
    b[0, 3, 1] = np.nan
    res = magrs.localize(b, rig)
    assert res.n_used[0] == 75 - 13
    assert magrs.pose_errors(res.pose, truth)[0][0] < 1e-6


def test_saturated_readings_are_left_out(rig):
    truth = np.array([0.0, 0.0, 60.0, 0.0, 0.0, 1.0])
    b = np.clip(magrs.simulate(rig, truth), -800, 800)
    n_sat = int(np.sum(np.abs(b) >= 800))
    assert n_sat > 0
    res = magrs.localize(b, rig)
    assert res.n_used[0] == 75 - n_sat
    assert magrs.pose_errors(res.pose, truth)[0][0] < 1e-6
    # keeping clipped readings biases the fit
    biased = magrs.localize(b, rig, drop_saturated=False)
    assert magrs.pose_errors(biased.pose, truth)[0][0] > 1e-3


def test_strength_and_background_estimation(rig):
    truth = random_poses(20, 9, rig)
    rig2 = magrs.Rig.default()
    rig2.magnet.remanence_T = 1.2
    b = magrs.simulate(rig2, truth) + np.array([18.0, -4.0, -42.0])
    res = magrs.localize(b, rig, fit_strength=True, fit_background=True)
    assert magrs.pose_errors(res.pose, truth)[0].max() < 1e-5
    np.testing.assert_allclose(res.strength, rig2.magnet.strength_uT_mm3, rtol=1e-7)
    np.testing.assert_allclose(res.background_uT, np.tile([18.0, -4.0, -42.0], (20, 1)), atol=1e-5)
    # without the background the fit is biased
    plain = magrs.localize(b, rig)
    assert magrs.pose_errors(plain.pose, truth)[0].mean() > 1.0


def test_layouts_and_dtypes_are_converted(rig):
    truth = random_poses(5, 3, rig)
    b = magrs.simulate(rig, truth)
    ref = magrs.localize(b, rig).pose
    fortran = np.asfortranarray(b)
    assert not fortran.flags.c_contiguous
    np.testing.assert_allclose(magrs.localize(fortran, rig).pose, ref, atol=1e-9)
    strided = np.zeros((5, 25, 6))
    strided[:, :, ::2] = b
    np.testing.assert_allclose(magrs.localize(strided[:, :, ::2], rig).pose, ref, atol=1e-9)
    f32 = magrs.localize(b.astype(np.float32), rig).pose
    assert magrs.pose_errors(f32, truth)[0].max() < 1e-2
    one = magrs.localize(b[2], rig)  # a single (N, 3) frame
    assert one.pose.shape == (1, 6)


@pytest.mark.parametrize(
    ("readings", "kwargs", "match"),
    [
        (np.zeros((2, 24, 3)), {}, r"readings: expected shape \(T, 25, 3\)"),
        (np.zeros((0, 25, 3)), {}, "readings: must not be empty"),
        (np.zeros((1, 25, 3), dtype=complex), {}, "readings: must hold real numbers"),
        (np.array([["a"] * 3] * 25), {}, "readings: must hold real numbers"),
        (np.full((1, 25, 3), np.inf), {}, "readings: infinite"),
        (np.full((2, 25, 3), np.nan), {}, "frame 0 has 0 finite readings, fewer than the 5 unknowns"),
        (np.ones((1, 25, 3)), {"init": np.zeros(5)}, "init: expected shape"),
        (np.ones((1, 25, 3)), {"init": [0, 0, 100, 0, 0, np.nan]}, "init: must be finite"),
        (np.ones((3, 25, 3)), {"init": np.tile([0, 0, 100, 0, 0, 1.0], (2, 1))}, "init: expected shape"),
        (np.ones((1, 25, 3)), {"model": "magic"}, "model: unknown model"),
        (np.ones((1, 25, 3)), {"n_starts": 0}, "n_starts"),
        (np.ones((1, 25, 3)), {"threads": 0}, "threads"),
        (np.ones((1, 25, 3)), {"sigma_uT": -1.0}, "sigma_uT"),
    ],
)
def test_bad_input_raises_a_value_error_naming_the_argument(rig, readings, kwargs, match):
    with pytest.raises(magrs.MagrsError, match=match) as info:
        magrs.localize(readings, rig, **kwargs)
    assert isinstance(info.value, ValueError)


def test_too_few_readings_in_a_later_frame(rig):
    b = magrs.simulate(rig, random_poses(3, 0, rig))
    b[2, :, :] = np.nan
    b[2, 0, :] = 1.0  # 3 finite components < 5 unknowns
    with pytest.raises(magrs.MagrsError, match="frame 2 has 3 finite readings"):
        magrs.localize(b, rig)


def test_core_errors_are_magrs_errors_not_panics(rig):
    from magrs import _core

    bad = rig.sensor_positions.copy()
    bad[3, 2] = np.nan
    with pytest.raises(magrs.MagrsError, match="sensor_positions"):
        _core.localize(bad, np.ones((1, 25, 3)), strength=1e8)
    with pytest.raises(magrs.MagrsError, match="readings"):
        _core.localize(rig.sensor_positions, np.ones((1, 24, 3)), strength=1e8)
    with pytest.raises(magrs.MagrsError, match="strength"):
        _core.localize(rig.sensor_positions, np.ones((1, 25, 3)), strength=-1.0)
    with pytest.raises(magrs.MagrsError, match="workspace"):
        _core.localize(rig.sensor_positions, np.ones((1, 25, 3)), strength=1e8, workspace=np.zeros((3, 3)))
    with pytest.raises(magrs.MagrsError, match="poses"):
        _core.field_batch(rig.sensor_positions, np.zeros((1, 6)), strength=1.0)
    # extreme values: never a PanicException
    huge = np.full((1, 25, 3), 1e300)
    huge[0, ::2] *= -1
    out = _core.localize(rig.sensor_positions, huge, strength=1e8, max_iterations=20)
    assert out["pose"].shape == (1, 6)


def test_pose_errors_use_the_papers_definition():
    est = np.array([[1.0, 2.0, 2.0, 0.0, 0.0, 1.0]])
    tru = np.array([[0.0, 0.0, 0.0, 0.0, np.sin(0.1), np.cos(0.1)]])
    pe, oe = magrs.pose_errors(est, tru)
    assert pe[0] == pytest.approx(3.0)
    assert oe[0] == pytest.approx(np.degrees(0.1))


@pytest.mark.parametrize("model", ["exact", "octupole"])
def test_localize_with_body_models_recovers_their_own_fields(rig, model):
    truth = random_poses(8, 21, rig)
    b = magrs.simulate(rig, truth, model=model)
    res = magrs.localize(b, rig, model=model)
    pe, oe = magrs.pose_errors(res.pose, truth)
    assert res.converged.all()
    assert pe.max() < 1e-5 and oe.max() < 1e-5
    # the dipole model on exact readings is biased (the finite-size effect)
    if model == "exact":
        near = truth.copy()
        near[:, 2] = 62.0
        bd = magrs.simulate(rig, near, model="exact")
        dip = magrs.localize(bd, rig)
        assert (
            magrs.pose_errors(dip.pose, near)[0].mean()
            > 10 * magrs.pose_errors(magrs.localize(bd, rig, model="exact").pose, near)[0].mean()
        )


def test_a_loose_ftol_does_not_end_the_solve_at_its_first_step():
    """The LM's unevaluated final step is capped at 1e-8 of the cost whatever ``ftol`` is (found by
    review: with ``ftol=1e-4`` every frame stopped after one lightly damped step, 4.9 mm median
    error, reported converged); with ``ftol=1e-4`` the poses stay near the default solve's."""
    from magrs import _core
    from magrs.solve import source as src

    rig = magrs.Rig.default()
    rng = np.random.default_rng(1)
    ws = rig.workspace
    p = rng.uniform(ws.min_mm, ws.max_mm, (40, 3))
    u = rng.normal(size=(40, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    b = magrs.simulate(rig, np.hstack([p, u]), noise=True, seed=2)
    _, sigma, rng_uT = src.noise_and_range(rig, None, True)
    kw = dict(src.source_kwargs(rig, "dipole"), sigma_uT=sigma, range_uT=rng_uT, rotations=rig.rotations,
              workspace=ws.as_array())  # fmt: skip
    tight = _core.localize(rig.sensor_positions, b, **kw)
    loose = _core.localize(rig.sensor_positions, b, **kw, ftol=1e-4)
    d = np.linalg.norm(loose["pose"][:, :3] - tight["pose"][:, :3], axis=1)
    err = np.linalg.norm(tight["pose"][:, :3] - p, axis=1)
    assert np.median(d) < 0.1 * np.median(err) and d.max() < 0.5
