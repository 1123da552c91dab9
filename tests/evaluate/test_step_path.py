"""The lean per-frame path of Tracker.step (magrs.solve.frame): the same answers as the batch
and as the general path, frame by frame, with the per-rig work done once."""

import numpy as np
import pytest

import magrs
from magrs.evaluate.bench import trajectory
from magrs.physics import effects as fx


def _answers(steps):
    return (
        np.array([s.pose for s in steps]),
        np.array([(s.present, s.fit_ok, s.outside, s.converged) for s in steps]),
        np.array([s.residual_uT for s in steps]),
    )


def _frames(rig, n, seed):
    """A smooth track (the near end saturates some components), two missing-sensor frames, one empty."""
    truth = trajectory(n, seed=seed)
    if rig.name != "paper-5x5":  # the small boards: keep the track over the array
        truth[:, :3] = rig.sensor_positions.mean(axis=0) + (truth[:, :3] - [0.0, 0.0, 100.0]) * [0.3, 0.3, 0.6]
        truth[:, 2] = np.abs(truth[:, 2]) + 25.0
    b = magrs.simulate(rig, truth, noise=True, seed=seed + 1)
    b[5, :3] = np.nan  # some sensors missing
    b[9] = np.nan  # nothing: no solution, the track restarts
    return b


@pytest.mark.parametrize("name", ["paper-5x5", "patch-4x4-bent", "mlx-10"])
def test_step_equals_the_general_path_and_the_batch(name):
    """Lean step == the general (pre-lean) path exactly, and == the batch track (same poses,
    present, fit_ok, outside) on rigs with rotated sensors and per-axis specs."""
    rig = magrs.Rig.named(name)
    b = _frames(rig, 60, 3)
    lean = magrs.Tracker(rig)
    general = magrs.Tracker(rig)
    general._lean = None  # the path every frame took before the lean one
    assert lean._lean is not None
    core = lean._lean.solver
    assert len(core.step(b[5], None, 3.0)) == 8  # missing sensors: solved in the core, tested here
    assert core.step(b[9], None, 3.0) == ()  # nothing to solve
    pl, fl, rl = _answers([lean.step(f) for f in b])
    pg, fg, rg = _answers([general.step(f) for f in b])
    np.testing.assert_array_equal(fl, fg)
    np.testing.assert_allclose(pl, pg, atol=1e-12, equal_nan=True)
    np.testing.assert_allclose(rl, rg, rtol=1e-12, equal_nan=True)
    batch = magrs.Tracker(rig).localize(b, track=True)
    np.testing.assert_array_equal(fl[:, :3], np.column_stack([batch.present, batch.fit_ok, batch.outside]))
    np.testing.assert_allclose(pl, batch.pose, atol=1e-6, equal_nan=True)
    assert np.isnan(pl[9]).all() and fl[:, 0].sum() >= len(b) - 2


def test_step_with_a_calibrated_model_equals_the_batch():
    rig = magrs.Rig.default()
    terms = [fx.BackgroundField([20.0, -8.0, 35.0]), fx.SensorOffset(np.arange(75.0).reshape(25, 3) * 0.1)]
    model = magrs.CalibratedModel(rig=rig, spec=fx.model_spec(rig, "dipole", terms), noise_uT=np.full((25, 3), 0.3))
    truth = trajectory(40, seed=5)
    b = magrs.simulate(rig, truth, effects=terms, noise=True, seed=6)
    b[7, 2] = np.nan
    b[11, 4, 0] = rig.range_uT_axes[4, 0]  # on the rail: left out by the model's weights
    b[12, 6, 1] = -rig.range_uT_axes[6, 1] + 0.4 * rig.sensor.lsb_uT  # within 0.51 LSB of it: left out too
    tracker = magrs.Tracker(rig, model=model)
    general = magrs.Tracker(rig, model=model)
    general._calibrated_step = lambda: None  # the general path only
    pl, fl, _ = _answers([tracker.step(f) for f in b])
    pg, fg, _ = _answers([general.step(f) for f in b])
    np.testing.assert_array_equal(fl, fg)
    np.testing.assert_allclose(pl, pg, atol=1e-10, equal_nan=True)
    batch = magrs.Tracker(rig, model=model).localize(b)
    np.testing.assert_array_equal(fl[:, :3], np.column_stack([batch.present, batch.fit_ok, batch.outside]))
    np.testing.assert_allclose(pl, batch.pose, atol=1e-6)
    assert fl[:, 0].all() and magrs.pose_errors(pl, truth)[0].max() < 0.5


def test_step_checks_what_changes_per_frame():
    rig = magrs.Rig.default()
    tracker = magrs.Tracker(rig)
    f = magrs.simulate(rig, trajectory(1))[0]
    assert tracker.step(f).present
    bad = f.copy()
    bad[3, 1] = np.inf
    with pytest.raises(magrs.MagrsError, match="frame_uT: infinite"):
        tracker.step(bad)
    with pytest.raises(magrs.MagrsError, match="frame_uT: expected shape"):
        tracker.step(f[:-1])
    with pytest.raises(magrs.MagrsError, match="t_s"):
        tracker.step(f, float("nan"))
    assert tracker.step(f.tolist(), 0.5).present  # lists and a time are taken
    few = np.full((25, 3), np.nan)
    few[0] = f[0]
    assert np.isnan(tracker.step(few).pose).all()  # 3 components: no solution
    model = magrs.CalibratedModel(rig=rig, spec=fx.model_spec(rig, "dipole", []), noise_uT=0.3)
    calibrated = magrs.Tracker(rig, model=model)
    calibrated.step(f)
    with pytest.raises(magrs.MagrsError, match="frame_uT: infinite"):
        calibrated.step(bad)


def test_the_per_rig_work_is_done_once():
    """The options the core gets come from the Tracker's copy, made when it was built."""
    rig = magrs.Rig.patch_4x4()
    tracker = magrs.Tracker(rig)
    kw = tracker._lean.kwargs
    assert kw["rotations"] is not None and kw["rotations"].shape == (16, 3, 3)
    np.testing.assert_array_equal(kw["rotations"], rig.rotations)
    np.testing.assert_array_equal(tracker._lean.range_axes_uT, rig.range_uT_axes)
    first = kw["rotations"]
    tracker.step(magrs.simulate(rig, trajectory(1) * [0.3, 0.3, 0.4, 1, 1, 1])[0])
    assert tracker._lean.kwargs["rotations"] is first


@pytest.mark.parametrize("options", [{}, {"bounded": True}, {"fit_background": True}])
def test_one_core_call_per_frame_equals_the_general_path_for_absent_and_outside_magnets(options):
    """The complete-frame path (solved and tested in one core call) gives what the general path
    gives on frames where the magnet is inside, outside the workspace, or absent."""
    rig = magrs.Rig.default()
    inside = trajectory(12, seed=4)
    outside = inside.copy()
    outside[:, 2] = 150.0 + np.linspace(0.0, 40.0, 12)  # above the workspace (z <= 140 mm), in range
    far = inside.copy()
    far[:, 2] = 5000.0  # no magnet to speak of
    truth = np.concatenate([inside, outside, far, inside])
    b = magrs.simulate(rig, truth, noise=True, seed=9) + np.array([20.0, -5.0, 40.0])  # an ambient field
    fast = magrs.Tracker(rig, **options)
    general = magrs.Tracker(rig, **options)
    general._lean = None
    calls = [fast._lean.solver.step(f, None, 3.0) for f in b[:3]]
    assert all(c is not None for c in calls)  # complete frames take the one-call path
    pf, ff, rf = _answers([fast.step(f) for f in b])
    pg, fg, rg = _answers([general.step(f) for f in b])
    np.testing.assert_array_equal(ff, fg)
    np.testing.assert_allclose(pf, pg, atol=1e-12, equal_nan=True)
    np.testing.assert_allclose(rf, rg, rtol=1e-12, equal_nan=True)
    present, fit_ok, outside_flag = ff[:, 0], ff[:, 1], ff[:, 2]
    assert present[:24].all() and not present[24:36].any() and present[36:].all()
    assert outside_flag[12:24].all() and not outside_flag[:12].any() and not outside_flag[24:].any()
    assert fit_ok.all() == ("fit_background" in options)  # the ambient field fails the fit unless fitted


@pytest.mark.parametrize("name", ["paper-5x5", "patch-4x4-bent", "mlx-10"])
def test_the_cores_null_fit_of_a_partial_frame_equals_the_detection_modules(name):
    """The core's null chi-square and rank over the used components of a frame (normal equations)
    equal magrs.solve.detect's (an SVD of the used rows), on frames with random components missing."""
    rig = magrs.Rig.named(name)
    rng = np.random.default_rng(5)
    b = _frames(rig, 30, 7) + rng.normal(0.0, 30.0, 3)  # an ambient field the null model takes up
    tr = magrs.Tracker(rig)
    core, null = tr._lean.solver, tr._tests.null
    checked = 0
    for f in b:
        f = f.copy()
        f[rng.random(f.shape) < 0.15] = np.nan
        out = core.step(f, None, 3.0)
        if out is None or len(out) != 8:  # too few components left, or a rank the core cannot tell
            continue
        used = np.isfinite(f) & (np.abs(f) < np.asarray(rig.range_uT_axes))
        chi2_null, k0 = null.chi2_one(f, used, False)
        assert out[7] == k0 and out[5] == used.sum()
        assert out[6] == pytest.approx(chi2_null, rel=1e-7, abs=1e-6)
        checked += 1
    assert checked >= 20


def test_the_one_call_path_on_saturation_patterns_of_a_magnet_close_above_the_array():
    """Symmetric saturation patterns (a magnet 5-60 mm above the middle of the paper's board): the
    core's null fit of the used components equals detect's SVD, and the flags equal the general
    path's (a normal-equations eigen-decomposition once gave a null chi-square of 0 here: "absent")."""
    rig = magrs.Rig.default()
    rng = np.random.default_rng(11)
    n = 120
    poses = np.column_stack([rng.uniform(-10, 10, (n, 2)), rng.uniform(5.0, 60.0, n), rng.normal(0, 0.3, (n, 2)),
                             np.ones(n)])  # fmt: skip
    poses[:, 3:] /= np.linalg.norm(poses[:, 3:], axis=1, keepdims=True)
    b = magrs.simulate(rig, poses, noise=True, seed=1, clip=True)
    fast, general = magrs.Tracker(rig), magrs.Tracker(rig)
    general._lean = None
    core, null = fast._lean.solver, fast._tests.null
    partial = 0
    for f in b:
        out = core.step(f, None, 3.0)
        if out is not None and len(out) == 8:
            used = np.isfinite(f) & (np.abs(f) < np.asarray(rig.range_uT_axes))
            chi2_null, k0 = null.chi2_one(f, used, False)
            assert out[7] == k0 and out[6] == pytest.approx(chi2_null, rel=1e-7, abs=1e-6)
            partial += 1
        s_fast, s_gen = fast.step(f), general.step(f)
        fast.reset()
        general.reset()
        assert (s_fast.present, s_fast.fit_ok, s_fast.outside) == (s_gen.present, s_gen.fit_ok, s_gen.outside)
    assert partial >= 60


@pytest.mark.parametrize("bounded", [False, True])
def test_a_calibrated_frame_tested_in_the_core_equals_the_python_tests(bounded):
    """A complete warm frame of a calibrated model solved and tested in one core call
    (``ModelSolver.step``) gives the flags, poses and track of the Python tests, for a magnet
    inside, outside the workspace and absent (the model's own background subtracted)."""
    rig = magrs.Rig.default()
    terms = [fx.BackgroundField([20.0, -8.0, 35.0]), fx.SensorOffset(np.arange(75.0).reshape(25, 3) * 0.1),
             fx.SensorGain(np.linspace(0.95, 1.05, 75).reshape(25, 3))]  # fmt: skip
    model = magrs.CalibratedModel(rig=rig, spec=fx.model_spec(rig, "dipole", terms), noise_uT=np.full((25, 3), 0.3))
    inside = trajectory(10, seed=4)
    outside = inside.copy()
    outside[:, 2] = 150.0 + np.linspace(0.0, 40.0, 10)  # above the workspace (z <= 140 mm), in range
    far = inside.copy()
    far[:, 2] = 5000.0
    truth = np.concatenate([inside, outside, far, inside])
    b = magrs.simulate(rig, truth, effects=terms, noise=True, seed=9)
    fast = magrs.Tracker(rig, model=model, bounded=bounded, init=truth[0])
    slow = magrs.Tracker(rig, model=model, bounded=bounded, init=truth[0])
    assert fast._calibrated_step().fast
    slow._calibrated_step().fast = False  # the Python tests of every frame
    cal = fast._calibrated_step()
    assert len(cal.solver.step(b[0], truth[0], 0.0, bounded)) == 3  # one core call
    pf, ff, rf = _answers([fast.step(f) for f in b])
    ps, fs, rs = _answers([slow.step(f) for f in b])
    np.testing.assert_array_equal(ff, fs)
    np.testing.assert_allclose(pf, ps, atol=1e-10, equal_nan=True)
    np.testing.assert_allclose(rf, rs, rtol=1e-10, equal_nan=True)
    present, outside_flag = ff[:, 0], ff[:, 2]
    assert present[:20].all() and not present[20:30].any() and present[30:].all()
    assert outside_flag[10:20].all() and not outside_flag[:10].any()
    if bounded:  # kept on the box by the bounded re-solve
        assert (pf[10:20, 2] <= rig.workspace.as_array()[1, 2] + 1e-9).all()


def test_a_model_with_time_terms_or_masked_axes_is_tested_in_python():
    """The core's one-call test assumes a background fixed in time and every component used."""
    rig = magrs.Rig.default()
    drift = magrs.CalibratedModel(rig=rig, spec=fx.model_spec(rig, "dipole", [fx.OffsetDrift([0.01, 0.0, -0.01])]),
                                  noise_uT=0.3)  # fmt: skip
    assert not magrs.Tracker(rig, model=drift)._calibrated_step().fast
    faulty = magrs.CalibratedModel(rig=rig, spec=fx.model_spec(rig, "dipole", [fx.FaultySensor(3, 1, "dead")]),
                                   noise_uT=0.3, masked_axes=[(3, 1)])  # fmt: skip
    tr = magrs.Tracker(rig, model=faulty, init=trajectory(1)[0])
    assert not tr._calibrated_step().fast
    f = magrs.simulate(rig, trajectory(1), effects=[])[0]
    assert tr.step(f).present


def test_step_result_is_immutable_pickles_and_reads_back():
    import pickle

    rig = magrs.Rig.default()
    res = magrs.Tracker(rig).step(magrs.simulate(rig, trajectory(1))[0])
    assert type(res) is magrs.StepResult is magrs._core.StepResult
    assert res.present and res.fit_ok and res.pose.shape == (6,) and res.covariance.shape == (6, 6)
    with pytest.raises(AttributeError):
        res.pose = np.zeros(6)
    back = pickle.loads(pickle.dumps(res))
    np.testing.assert_array_equal(back.pose, res.pose)
    assert (back.residual_uT, back.present, back.outside, back.covariance_joint) == (res.residual_uT, True, False, None)
    assert repr(res).startswith("StepResult(pose=array([") and "present=True" in repr(res)
    own = magrs.StepResult(np.zeros(6), 0.5, np.eye(6), np.bool_(True))  # numpy bools are taken
    assert own.converged is True and own.fit_ok is False and own.covariance_joint is None
    res.pose[0] += 1.0  # the caller's copy: the track's own start is another array
    assert magrs.Tracker(rig)._prev is None


def _misaligned(f):
    """The same values in a float64 array one byte off its alignment."""
    buf = np.zeros(f.size * 8 + 1, dtype=np.uint8)
    out = np.frombuffer(buf.data, dtype=np.float64, count=f.size, offset=1).reshape(f.shape)
    out[...] = f
    assert not out.flags.aligned
    return out


@pytest.mark.parametrize("calibrated", [False, True])
def test_the_one_call_paths_read_any_memory_layout(calibrated):
    """A Fortran-ordered, strided or misaligned frame gives the C-ordered frame's answer
    (the core once read Fortran order in memory order: a wrong pose, reported present)."""
    rig = magrs.Rig.default()
    model = None
    if calibrated:
        model = magrs.CalibratedModel(rig=rig, spec=fx.model_spec(rig, "dipole", [fx.BackgroundField([5, 0, 30])]),
                                      noise_uT=0.3)  # fmt: skip
    truth = trajectory(6, seed=2)
    b = magrs.simulate(rig, truth, effects=[] if model is None else [fx.BackgroundField([5, 0, 30])], seed=3)
    layouts = {
        "fortran": lambda f: np.asfortranarray(f),
        "transposed": lambda f: np.ascontiguousarray(f.T).T,
        "strided": lambda f: np.repeat(f, 2, axis=0)[::2],
        "misaligned": _misaligned,
    }
    ref = magrs.Tracker(rig, model=model, init=truth[0])
    want = [ref.step(f).pose for f in b]
    for name, lay in layouts.items():
        tr = magrs.Tracker(rig, model=model, init=truth[0])
        got = [tr.step(lay(f)).pose for f in b]
        np.testing.assert_allclose(got, want, atol=1e-12, err_msg=name)
    assert magrs.pose_errors(np.array(want), truth)[0].max() < 0.5


@pytest.mark.parametrize("calibrated", [False, True])
def test_bounded_set_after_the_tracker_was_built_is_seen(calibrated):
    rig = magrs.Rig.default()
    model = None
    if calibrated:
        model = magrs.CalibratedModel(rig=rig, spec=fx.model_spec(rig, "dipole", []), noise_uT=0.3)
    above = trajectory(3, seed=4)
    above[:, 2] = 165.0  # above the box (z <= 140 mm)
    b = magrs.simulate(rig, above, seed=5)
    tr = magrs.Tracker(rig, model=model, init=above[0])
    assert tr.step(b[0]).pose[2] == pytest.approx(165.0, abs=1.0)
    tr.bounded = True
    s = tr.step(b[1])
    assert s.outside and s.pose[2] <= rig.workspace.as_array()[1, 2] + 1e-9
