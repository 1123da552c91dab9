"""The fast PIRNet direct solver (issue 14): the analytic dipole Jacobian against central
differences of the core's field (an independent implementation), and the same poses as the
old forward-difference LM on noiseless and noisy frames, grid and point-set networks,
rotated sensors, missing and saturated components; network evaluations counted (no timing)."""

import dataclasses

import numpy as np
import pytest

import magrs

torch = pytest.importorskip("torch")

from magrs.learn.direct import dipole_with_jacobian, exp_map, localize_direct_chord, tangent_basis  # noqa: E402
from magrs.learn.pirnet import (  # noqa: E402
    Normalization,
    PIRNet,
    PIRNetConfig,
    _exp_map_t,
    _tangent_basis_t,
    localize_direct,
)

torch.set_num_threads(1)


def _model(rig, arch="grid", seed=0):
    """A network with a non-zero head (ΔB of about 1 uT RMS): the solvers see a real correction."""
    torch.manual_seed(seed)
    cfg = PIRNetConfig(arch=arch, features=8, blocks=1, hidden=16)
    m = PIRNet(cfg, rig, Normalization.for_rig(rig, 100.0, 10.0))
    with torch.no_grad():
        heads = [m.net.head] + ([m.net.response] if arch == "pointset" else [])
        for head in heads:
            head.weight.normal_(0.0, 0.1 if arch == "grid" else 0.02)
            head.bias.normal_(0.0, 0.05 if arch == "grid" else 0.02)
    return m


def _trajectory(n, z_mm=100.0):
    t = np.linspace(0.0, 0.01 * n, n)  # about 0.4 mm between frames (tracking at a few hundred Hz)
    ax = np.column_stack([0.3 * np.sin(t), 0.5 + 0.1 * np.cos(2 * t), np.full(n, 0.8)])
    pos = np.column_stack([40 * np.cos(t), 30 * np.sin(t), z_mm + 10 * np.sin(3 * t)])
    return np.hstack([pos, ax / np.linalg.norm(ax, axis=1, keepdims=True)])


def _rotated(rig, seed=3):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(rig.n_sensors, 4))
    return dataclasses.replace(rig, sensor_orientations=q / np.linalg.norm(q, axis=1, keepdims=True))


def test_analytic_dipole_jacobian_matches_central_differences_of_the_core():
    rig = magrs.Rig.default()
    pose = np.array([[7.0, -12.0, 85.0, 0.3, -0.2, 0.93]])
    pose[0, 3:] /= np.linalg.norm(pose[0, 3:])
    b, db_dp, db_du = dipole_with_jacobian(rig.sensor_positions, pose[:, :3], pose[:, 3:], rig.magnet.strength_uT_mm3)
    np.testing.assert_allclose(b, magrs.simulate(rig, pose, model="dipole"), rtol=1e-12, atol=1e-9)
    h = 1e-4
    for c in range(3):
        e = np.zeros(6)
        e[c] = h
        fd = (magrs.simulate(rig, pose + e, model="dipole") - magrs.simulate(rig, pose - e, model="dipole")) / (2 * h)
        np.testing.assert_allclose(db_dp[..., c], fd, rtol=1e-6, atol=1e-7)
    # B is linear in the unit axis: the derivative along a tangent e is ∂B/∂u · e
    for e in tangent_basis(pose[:, 3:])[0]:
        plus = np.hstack([pose[:, :3], exp_map(pose[:, 3:], e[None] * h)])
        minus = np.hstack([pose[:, :3], exp_map(pose[:, 3:], -e[None] * h)])
        fd = (magrs.simulate(rig, plus, model="dipole") - magrs.simulate(rig, minus, model="dipole")) / (2 * h)
        np.testing.assert_allclose(np.einsum("nsac,c->nsa", db_du, e), fd, rtol=1e-6, atol=1e-7)


def test_numpy_tangent_basis_and_exp_map_are_the_torch_ones():
    rng = np.random.default_rng(1)
    u = rng.normal(size=(50, 3))
    u[:5, 2] = -np.abs(u[:5, 2])
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    t = rng.normal(size=(50, 3)) * 0.1
    e1, e2 = _tangent_basis_t(torch.from_numpy(u))
    np.testing.assert_allclose(tangent_basis(u), np.stack([e1.numpy(), e2.numpy()], axis=1), atol=1e-15)
    np.testing.assert_allclose(exp_map(u, t), _exp_map_t(torch.from_numpy(u), torch.from_numpy(t)).numpy(), atol=1e-15)


CASES = [("grid", False), ("grid", True), ("pointset", False)]


@pytest.mark.parametrize(("arch", "rotated"), CASES, ids=[f"{a}{'-rotated' if r else ''}" for a, r in CASES])
def test_noiseless_frames_of_the_corrected_model_give_the_truth_with_both_solvers(arch, rotated):
    rig = _rotated(magrs.Rig.default()) if rotated else magrs.Rig.default()
    model = _model(rig, arch)
    truth = _trajectory(120)
    b = model.corrected_field(truth)
    correction = b - magrs.simulate(rig, truth, model="dipole")
    assert np.sqrt(np.mean(correction**2)) > 0.3  # a correction worth solving for
    start = magrs.localize(b, rig).pose
    old = localize_direct(model, b, start, method="lm")
    new = localize_direct(model, b, start)
    e_old = np.linalg.norm(old["pose"][:, :3] - truth[:, :3], axis=1)
    e_new = np.linalg.norm(new["pose"][:, :3] - truth[:, :3], axis=1)
    e_start = np.linalg.norm(start[:, :3] - truth[:, :3], axis=1)
    assert e_start.mean() > 0.05  # the dipole start is off
    assert e_old.max() < 1e-5 and e_new.max() < 1e-4, (e_old.max(), e_new.max())  # default tol: 0.01 mm steps
    tight = localize_direct_chord(model, b, start, tol_mm=1e-4)  # every step checked down to 1e-4 mm
    e_tight = np.linalg.norm(tight["pose"][:, :3] - truth[:, :3], axis=1)
    assert e_tight.max() < 1e-6, e_tight.max()
    np.testing.assert_allclose(tight["pose"][:, 3:], truth[:, 3:], atol=1e-8)
    assert new["network_evaluations"] < 5 * len(b)  # the old solver: 49 per frame


def test_noisy_frames_give_the_old_solvers_poses_and_accuracy():
    rig = magrs.Rig.default()
    model = _model(rig, seed=2)
    truth = _trajectory(300)
    b = model.corrected_field(truth) + np.random.default_rng(4).normal(0.0, rig.sensor.noise_uT, (300, 25, 3))
    start = magrs.localize(b, rig).pose
    old = localize_direct(model, b, start, method="lm")
    new = localize_direct_chord(model, b, start)
    d = np.linalg.norm(old["pose"][:, :3] - new["pose"][:, :3], axis=1)
    e_old = np.linalg.norm(old["pose"][:, :3] - truth[:, :3], axis=1)
    e_new = np.linalg.norm(new["pose"][:, :3] - truth[:, :3], axis=1)
    assert d.max() < 1e-3 and d.max() < 0.05 * e_old.mean(), (d.max(), e_old.mean())
    assert abs(e_new.mean() - e_old.mean()) < 1e-3 * e_old.mean()
    np.testing.assert_allclose(new["residual_uT"], old["residual_uT"], rtol=1e-4)
    np.testing.assert_allclose(new["position_std_mm"], old["position_std_mm"], rtol=1e-2)


def test_missing_and_saturated_components_are_left_out_as_before():
    rig = magrs.Rig.default()
    model = _model(rig, seed=5)
    truth = _trajectory(60, z_mm=60.0)
    b = model.corrected_field(truth)
    b[::3, 4, 1] = np.nan
    assert np.any(np.abs(b) >= rig.sensor.range_uT)  # some components saturated
    b = np.clip(b, -rig.sensor.range_uT, rig.sensor.range_uT)
    start = magrs.localize(b, rig).pose
    old = localize_direct(model, b, start, method="lm")
    new = localize_direct(model, b, start)
    assert np.all(np.isfinite(new["pose"]))
    np.testing.assert_allclose(new["pose"][:, :3], old["pose"][:, :3], atol=1e-4)


def test_scattered_frames_take_their_own_network_jacobian():
    rig = magrs.Rig.default()
    model = _model(rig, seed=6)
    rng = np.random.default_rng(7)
    truth = _trajectory(200)[rng.permutation(200)]  # neighbours in the batch are far apart
    b = model.corrected_field(truth)
    new = localize_direct_chord(model, b, magrs.localize(b, rig).pose)
    assert np.linalg.norm(new["pose"][:, :3] - truth[:, :3], axis=1).max() < 1e-4
    assert new["network_evaluations"] >= 6 * len(b)  # the Jacobian per frame, shared by none


def test_the_pipeline_uses_the_fast_solver_and_the_method_is_checked():
    rig = magrs.Rig.default()
    model = _model(rig, seed=8)
    truth = _trajectory(40)
    b = model.corrected_field(truth)
    got = magrs.Tracker(rig, pirnet=model).localize(b)
    want = localize_direct(model, b, magrs.localize(b, rig).pose)
    np.testing.assert_allclose(got.pose, want["pose"], atol=1e-9)
    with pytest.raises(magrs.MagrsError, match="method"):
        localize_direct(model, b, truth, method="newton")


def test_worker_threads_give_the_same_poses():
    rig = magrs.Rig.default()
    model = _model(rig, seed=9)
    truth = _trajectory(600)
    b = model.corrected_field(truth) + np.random.default_rng(10).normal(0.0, rig.sensor.noise_uT, (600, 25, 3))
    start = magrs.localize(b, rig).pose
    one = localize_direct_chord(model, b, start)
    torch.set_num_threads(2)
    try:
        two = localize_direct_chord(model, b, start)  # two slices, one worker thread each
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(1)
    np.testing.assert_allclose(two["pose"][:, :3], one["pose"][:, :3], atol=1e-4)
    np.testing.assert_allclose(two["residual_uT"], one["residual_uT"], rtol=1e-4)
    assert abs(two["network_evaluations"] - one["network_evaluations"]) <= 12  # a sharing group cut at the slice
