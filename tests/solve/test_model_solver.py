"""The calibrated localiser's kept solver (``_core.ModelSolver``): its analytic pose
Jacobian against the finite-difference path on noiseless frames of every catalogue
term (the same poses within 1e-6 mm), and the same answers as ``localize_model``
(batch) and as its own batch call (one frame)."""

import json

import numpy as np
import pytest

import magrs
from magrs import _core
from magrs.evaluate.bench import bench_model, trajectory
from magrs.physics.effects import CATALOGUE, FiniteMagnetSize, draw_effect, model_json
from magrs.solve.calibrated import localize_calibrated, model_solver
from magrs.solve.source import localize_source

RIG = magrs.Rig.default()
TIME_TERMS = ("time_lag", "sensor_time_skew", "offset_drift")


def _frames(spec: str, n: int = 12) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    truth = trajectory(n, seed=3)
    t = np.arange(n) / 200.0
    return truth, t, _core.simulate_model(spec, truth, t)


def _start(truth: np.ndarray) -> np.ndarray:
    """Starts 1-2 mm and a few degrees off the truth."""
    x0 = truth.copy()
    x0[:, :3] += [1.5, -1.0, 2.0]
    x0[:, 3:] += [0.04, -0.03, 0.02]
    x0[:, 3:] /= np.linalg.norm(x0[:, 3:], axis=1, keepdims=True)
    return x0


@pytest.mark.parametrize("name", sorted(CATALOGUE))
def test_analytic_and_finite_difference_jacobians_give_the_same_poses(name: str) -> None:
    effects = [draw_effect(name, RIG, seed=11)]
    if name == "local_iron":  # near enough to matter, outside the magnet's path
        effects = [CATALOGUE[name](position_mm=[30.0, -20.0, 25.0], chi_volume_mm3=3000.0)]  # type: ignore[call-arg]
    spec = model_json(RIG, "dipole", effects)
    truth, t, b = _frames(spec)
    w = np.full(b.shape, 1.0 / RIG.sensor.noise_uT)
    x0 = _start(truth)
    out = {}
    for jac in ("analytic", "finite_difference"):
        s = _core.ModelSolver(spec, jacobian=jac)
        out[jac] = s.localize(b, w, x0, t, init_in_array_frame=False, threads=1)
        assert out[jac]["converged"].all(), (name, jac, out[jac]["termination"])
    a, f = out["analytic"]["pose"], out["finite_difference"]["pose"]
    assert np.abs(a[:, :3] - f[:, :3]).max() <= 1e-6, name
    assert np.abs(a[:, 3:] - f[:, 3:]).max() <= 1e-8, name
    if name not in TIME_TERMS:  # a single frame sees its own pose: lag and skew are not in it
        assert np.abs(a[:, :3] - truth[:, :3]).max() <= 1e-6, name
    # the exact derivatives converge at least as fast
    assert out["analytic"]["iterations"].sum() <= out["finite_difference"]["iterations"].sum() + len(b), name


def test_exact_ring_body_analytic_and_finite_difference_agree() -> None:
    m = RIG.magnet
    body = FiniteMagnetSize("ring", m.inner_radius_mm, m.outer_radius_mm, m.length_mm)  # type: ignore[arg-type]
    spec = model_json(RIG, "dipole", [body, *bench_model(RIG)[1]])
    truth, t, b = _frames(spec, 6)
    w = np.full(b.shape, 1.0 / RIG.sensor.noise_uT)
    x0 = _start(truth)
    a = _core.ModelSolver(spec).localize(b, w, x0, t, init_in_array_frame=False)["pose"]
    f = _core.ModelSolver(spec, jacobian="finite_difference").localize(b, w, x0, t, init_in_array_frame=False)["pose"]
    assert np.abs(a[:, :3] - f[:, :3]).max() <= 1e-6
    assert np.abs(a[:, :3] - truth[:, :3]).max() <= 1e-6


def test_kept_solver_answers_as_localize_model() -> None:
    model, terms = bench_model(RIG)
    truth, t, _ = _frames(model.spec_json, 20)
    b = magrs.simulate(RIG, truth, effects=terms, noise=True, seed=5)
    w = model.weights(b)
    x0 = _start(truth)
    d0 = _core.localize_model(model.spec_json, b, w, x0, t)
    d1 = model_solver(model.spec_json).localize(b, w, x0, t, threads=2)
    assert set(d0) == set(d1)
    for k in d0:
        np.testing.assert_allclose(d1[k], d0[k], rtol=1e-12, atol=1e-12, err_msg=k)
    assert model_solver(model.spec_json) is model_solver(model.spec_json)  # parsed once
    # one frame on the calling thread: the batch's answer for that frame
    s = _core.ModelSolver(model.spec_json)
    ref = s.localize(b[3:4], w[3:4], d0["pose"][3:4], t[3:4], init_in_array_frame=False)
    pose, rms, cov, converged, chi2, n_used, null = s.solve(b[3], w[3], d0["pose"][3], float(t[3]))
    np.testing.assert_allclose(pose, ref["pose"][0], atol=1e-12)
    np.testing.assert_allclose(cov, ref["covariance"][0], rtol=1e-9, atol=1e-18)
    assert (rms, converged, chi2, n_used) == (
        pytest.approx(float(ref["residual_uT"][0])),
        bool(ref["converged"][0]),
        pytest.approx(float(ref["chi2"][0])),
        int(ref["n_used"][0]),
    )
    assert null != null  # NaN: no background-only test here
    # and the calibrated localiser's poses are the model's on these frames
    loc = localize_calibrated(model, b, t, init=x0, init_in_array_frame=False, threads=1)
    np.testing.assert_allclose(loc.pose, d0["pose"], atol=1e-9)


def test_bad_arguments_are_named() -> None:
    spec = bench_model(RIG)[0].spec_json
    with pytest.raises(magrs.MagrsError, match="jacobian"):
        _core.ModelSolver(spec, jacobian="numeric")
    with pytest.raises(magrs.MagrsError, match="max_iterations"):
        _core.ModelSolver(spec, max_iterations=0)
    two = json.loads(spec)
    two["more_magnets"] = [two["source"]]
    with pytest.raises(magrs.MagrsError, match="2 magnets"):
        _core.ModelSolver(json.dumps(two))
    s = _core.ModelSolver(spec)
    assert s.n_sensors == RIG.n_sensors
    with pytest.raises(magrs.MagrsError, match="frame"):
        s.solve(np.zeros((3, 3)), np.ones((3, 3)), np.array([0.0, 0, 100, 0, 0, 1]))
    with pytest.raises(magrs.MagrsError, match="init"):
        s.solve(np.zeros((25, 3)), np.ones((25, 3)), np.array([0.0, 0, 100, 0, 0]))
    with pytest.raises(magrs.MagrsError, match="threads"):
        s.localize(np.zeros((2, 25, 3)), np.ones((2, 25, 3)), np.tile([0.0, 0, 100, 0, 0, 1], (2, 1)), np.zeros(2),
                   threads=0)  # fmt: skip


def test_model_track_gives_the_poses_of_the_nominal_started_solve() -> None:
    """Tracking with the model (each frame from the previous solution) against every
    frame started from the nominal localiser's track: the same minima; a jump in the
    trajectory falls back to the nominal cold solve of that frame."""
    model, terms = bench_model(RIG)
    truth = trajectory(300, seed=4)
    truth[150:, :3] += [40.0, -30.0, 10.0]  # a jump
    t = np.arange(len(truth)) / 200.0
    b = magrs.simulate(RIG, truth, effects=terms, noise=True, seed=6)
    b[100, :5] += 200.0  # a frame no pose explains: its warm solve fails (RMS far above 3 uT)
    w = model.weights(b)
    calls: list[int] = []
    nominal = localize_source(np.where(w > 0, b, np.nan), RIG, fit_background=True, track=True, threads=1).pose

    def fallback(k: int) -> np.ndarray:
        calls.append(k)
        return nominal[k]

    solver = model_solver(model.spec_json)
    d = solver.track(b, w, t, fallback, restart_rms_uT=3.0, threads=1)
    ref = solver.localize(b, w, nominal, t, threads=1)
    assert calls[:2] == [0, 100] and len(calls) <= 4, calls
    ok = np.arange(len(truth)) != 100
    assert d["converged"][ok].all()
    np.testing.assert_allclose(d["pose"][ok], ref["pose"][ok], atol=1e-5)
    assert d["multistart"][100] and not d["multistart"][1:100].any()
    assert d["iterations"][100] > ref["iterations"][100]  # both solves counted
    # two workers: a fallback at each chunk head, the same poses
    heads: list[int] = []
    d2 = solver.track(b, w, t, lambda k: heads.append(k) or nominal[k], threads=2)
    assert heads[:1] == [0] and 100 in heads and len(heads) >= 3, heads  # frame 0, 100 and a chunk head
    np.testing.assert_allclose(d2["pose"][ok], ref["pose"][ok], atol=1e-5)
    # the calibrated localiser's track is this one (its fallback: the nominal cold solve)
    loc = localize_calibrated(model, b, t, track=True, threads=1)
    np.testing.assert_allclose(loc.pose[ok], ref["pose"][ok], atol=1e-5)


def test_model_track_without_a_start_and_a_failing_fallback() -> None:
    model, terms = bench_model(RIG)
    truth = trajectory(20, seed=4)
    t = np.arange(len(truth)) / 200.0
    b = magrs.simulate(RIG, truth, effects=terms, noise=True, seed=6)
    w = model.weights(b)
    solver = model_solver(model.spec_json)
    d = solver.track(b, w, t, lambda k: None)  # no start at all: no solution, no crash
    assert np.isnan(d["pose"]).all() and not d["converged"].any()
    with pytest.raises(ZeroDivisionError):
        solver.track(b, w, t, lambda k: 1 / 0)
    with pytest.raises(magrs.MagrsError, match="fallback"):
        solver.track(b, w, t, "not callable")
