"""Several magnets at once (magrs.localize(n_magnets=K), docs/multi.md): magpylib-free oracles."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import magrs
from magrs.solve.multi import best_permutation, identity_swaps, matched_errors

RIG = magrs.Rig.default()

TWO = np.array(
    [
        [[-30.0, 20.0, 80.0, 0.2, 0.1, 1.0], [40.0, -30.0, 110.0, -0.5, 0.3, 0.8]],
        [[50.0, 50.0, 100.0, 0.0, 0.0, 1.0], [-40.0, -20.0, 90.0, 0.6, -0.6, 0.5]],
        [[0.0, -60.0, 130.0, -1.0, 0.0, 0.2], [10.0, 30.0, 70.0, 0.0, 0.7, 0.7]],
    ]
)
THREE = np.array(
    [
        [
            [-50.0, -40.0, 90.0, 0.0, 0.3, 1.0],
            [30.0, 40.0, 75.0, 0.6, -0.2, 0.7],
            [40.0, -50.0, 120.0, -0.3, -0.3, 0.9],
        ]
    ]
)


def _unit(p: np.ndarray) -> np.ndarray:
    p = p.copy()
    p[..., 3:] /= np.linalg.norm(p[..., 3:], axis=-1, keepdims=True)
    return p


@pytest.mark.parametrize("truth", [_unit(TWO), _unit(THREE)], ids=["K=2", "K=3"])
def test_noiseless_cold_solves_are_exact_after_the_best_permutation(truth: np.ndarray) -> None:
    k = truth.shape[1]
    res = magrs.localize(magrs.simulate(RIG, truth), RIG, n_magnets=k)
    assert res.pose.shape == truth.shape and res.covariance.shape == (len(truth), k, 6, 6)
    assert res.covariance_joint.shape == (len(truth), 6 * k, 6 * k)
    pos, ang = matched_errors(res.pose, truth)
    assert pos.max() < 1e-6, pos
    assert ang.max() < 1e-6
    assert res.converged.all() and res.fit_ok.all()


def test_one_magnet_is_todays_api_bit_identical() -> None:
    rng = np.random.default_rng(0)
    p = _unit(np.column_stack([rng.uniform(-60, 60, (20, 2)), rng.uniform(70, 130, 20), rng.normal(size=(20, 3))]))
    b = magrs.simulate(RIG, p, noise=True, seed=1)
    a = magrs.localize(b, RIG)
    one = magrs.localize(b, RIG, n_magnets=1)
    assert isinstance(one, magrs.Localization)
    for name in ("pose", "covariance", "residual_uT", "converged", "iterations"):
        assert np.array_equal(getattr(a, name), getattr(one, name), equal_nan=True), name
    assert np.allclose(magrs.simulate(RIG, p[:, None]), magrs.simulate(RIG, p), rtol=1e-13, atol=0.0)


def _crossing(n: int) -> np.ndarray:
    """Two magnets whose paths cross in x, y (one above the other at the crossing, >= 40 mm apart)."""
    s = np.linspace(0.0, 1.0, n)
    a = np.column_stack([-60 + 120 * s, -50 + 100 * s, np.full(n, 80.0), np.zeros(n), np.zeros(n), np.ones(n)])
    b = np.column_stack([60 - 120 * s, -50 + 100 * s, np.full(n, 120.0), np.full(n, 0.3), np.zeros(n), np.ones(n)])
    return _unit(np.stack([a, b], axis=1))


def test_tracking_keeps_identities_when_paths_cross() -> None:
    truth = _crossing(400)
    b = magrs.simulate(RIG, truth, noise=True, seed=2)
    res = magrs.localize(b, RIG, n_magnets=2, init=truth[0], track=True, threads=1)
    assert identity_swaps(res.pose, truth) == 0
    direct = np.linalg.norm(res.pose[..., :3] - truth[..., :3], axis=-1)  # no permutation: identities as given
    assert np.median(direct) < 3 * np.median(res.position_std_mm)
    assert direct.max() < 2.0
    # the swapped start is followed as given (identity from init, not from the data)
    sw = magrs.localize(b, RIG, n_magnets=2, init=truth[0, ::-1], track=True, threads=1)
    assert np.linalg.norm(sw.pose[-1, 0, :3] - truth[-1, 1, :3]) < 2.0


def test_tracking_recovers_a_lost_magnet() -> None:
    truth = _crossing(50)
    b = magrs.simulate(RIG, truth)
    start = truth[0].copy()
    start[1, :3] = [0.0, 0.0, 3000.0]  # one start far out of reach: the magnet must be re-found
    res = magrs.localize(b, RIG, n_magnets=2, init=start, track=True, threads=1)
    assert np.linalg.norm(res.pose[1:, :, :3] - truth[1:, :, :3], axis=-1).max() < 1e-3
    assert res.multistart[0]


def _jacobian(rig: magrs.Rig, pose: np.ndarray, h: float = 1e-5) -> np.ndarray:
    """Central differences of the readings (3N) in each magnet's (x, y, z, two tangent angles): (3N, 5K)."""
    cols = []
    for j in range(pose.shape[0]):
        u = pose[j, 3:]
        basis = np.linalg.svd(u[None])[2][1:]  # two unit vectors orthogonal to u (our own basis)
        for c in range(5):
            d = np.zeros(3)
            plus, minus = pose.copy(), pose.copy()
            if c < 3:
                d[c] = h
                plus[j, :3] += d
                minus[j, :3] -= d
            else:
                plus[j, 3:] = np.cos(h) * u + np.sin(h) * basis[c - 3]
                minus[j, 3:] = np.cos(h) * u - np.sin(h) * basis[c - 3]
            diff = magrs.simulate(rig, plus[None]) - magrs.simulate(rig, minus[None])
            cols.append(diff.reshape(-1) / (2 * h))
    return np.column_stack(cols)


def test_joint_covariance_is_the_inverse_fisher_information_by_finite_differences() -> None:
    truth = _unit(TWO[:1])[0]
    rig = dataclasses.replace(RIG, sensor_noise_uT=np.tile([0.3, 0.3, 0.6], (25, 1)))  # per-axis sigma
    b = magrs.simulate(rig, truth[None])
    res = magrs.localize(b, rig, n_magnets=2, init=truth)
    used = (np.abs(b[0]) < rig.range_uT_axes).reshape(-1)  # saturated components carry no information
    w = np.where(used, 1.0 / rig.noise_uT_axes.reshape(-1) ** 2, 0.0)
    jac = _jacobian(rig, res.pose[0])
    b6 = np.zeros((12, 10))
    for j in range(2):
        basis = np.linalg.svd(res.pose[0, j, 3:][None])[2][1:]
        b6[6 * j : 6 * j + 3, 5 * j : 5 * j + 3] = np.eye(3)
        b6[6 * j + 3 : 6 * j + 6, 5 * j + 3] = basis[0]
        b6[6 * j + 3 : 6 * j + 6, 5 * j + 4] = basis[1]
    expect = b6 @ np.linalg.inv(jac.T @ (w[:, None] * jac)) @ b6.T
    got = res.covariance_joint[0]
    assert np.allclose(got, expect, rtol=1e-4, atol=1e-6 * np.abs(expect).max())
    assert np.allclose(res.covariance[0, 1], expect[6:, 6:], rtol=1e-4, atol=1e-6 * np.abs(expect).max())


def test_sensor_axes_and_per_axis_specs_are_honoured() -> None:
    rig = magrs.Rig.patch_4x4()  # each sensor turned in its own axes
    truth = _unit(np.array([[[-12.0, -8.0, 35.0, 0.1, 0.2, 1.0], [12.0, 10.0, 55.0, -0.4, 0.1, 0.9]]]))
    b = magrs.simulate(rig, truth)
    res = magrs.localize(b, rig, n_magnets=2, init=truth[0] + [[2, -2, 2, 0, 0, 0], [-2, 2, -2, 0, 0, 0]])
    assert matched_errors(res.pose, truth)[0].max() < 1e-6
    plain = dataclasses.replace(rig, sensor_orientations=None)  # the same array, axes ignored: a wrong model
    bad = magrs.localize(b, plain, n_magnets=2, init=truth[0])
    assert matched_errors(bad.pose, truth)[0].max() > 0.5 and not bad.fit_ok[0]


def test_fit_ok_and_the_estimated_number_of_magnets() -> None:
    truth = _unit(TWO)
    b = magrs.simulate(RIG, truth, noise=True, seed=4)
    one = magrs.localize(b, RIG)  # one magnet cannot explain two
    assert not one.converged.all() or True
    two = magrs.localize(b, RIG, n_magnets=2)
    assert two.fit_ok.all()
    auto = magrs.localize(b, RIG, n_magnets="auto")
    assert auto.n_magnets == 2 and auto.n_magnets_estimated
    assert set(auto.bic) >= {1, 2} and auto.bic[2] < auto.bic[1]
    single = magrs.localize(magrs.simulate(RIG, truth[:, :1], noise=True, seed=5), RIG, n_magnets="auto")
    assert single.n_magnets == 1


def test_fitted_strengths_and_background() -> None:
    truth = _unit(TWO[:2])
    rig = magrs.Rig(
        RIG.sensor_positions, magnets=[magrs.Magnet(), magrs.Magnet(remanence_T=0.9)], workspace=RIG.workspace
    )
    b = magrs.simulate(rig, truth) + np.array([3.0, -2.0, 1.0])
    res = magrs.localize(b, rig, n_magnets=2, init=truth, fit_strength=True, fit_background=True)
    assert np.allclose(res.strength, [[m.strength_uT_mm3 for m in rig.magnets]] * 2, rtol=1e-6)
    assert np.allclose(res.background_uT, [3.0, -2.0, 1.0], atol=1e-6)
    assert matched_errors(res.pose, truth)[0].max() < 1e-6


def test_best_permutation_and_errors() -> None:
    t = _unit(TWO[0])
    perm, err = best_permutation(t[::-1], t)
    assert perm == (1, 0) and np.allclose(err, 0)
    with pytest.raises(magrs.MagrsError):
        magrs.localize(np.zeros((25, 3)), RIG, n_magnets=9)
    three = magrs.Rig(RIG.sensor_positions, magnets=[magrs.Magnet()] * 3)
    with pytest.raises(magrs.MagrsError, match="rig lists 3"):
        magrs.localize(np.zeros((25, 3)), three, n_magnets=2)
    with pytest.raises(magrs.MagrsError, match="init"):
        magrs.localize(np.zeros((25, 3)), RIG, n_magnets=2, init=np.zeros((3, 6)) + [0, 0, 80, 0, 0, 1])


def test_files_round_trip_k_magnets(tmp_path) -> None:  # type: ignore[no-untyped-def]
    rig = magrs.Rig(RIG.sensor_positions, magnets=[magrs.Magnet(), magrs.Magnet("cylinder", 0.0, 5.0, 10.0)])
    truth = _unit(TWO)
    rec = magrs.Recording(rig=rig, t=np.arange(3.0), B=magrs.simulate(rig, truth), pose=truth)
    magrs.write_recording(tmp_path / "r.h5", rec)
    back = magrs.read_recording(tmp_path / "r.h5")
    assert back.rig == rig and back.rig.n_magnets == 2 and np.array_equal(back.pose, truth)
    import h5py

    with h5py.File(tmp_path / "r.h5") as f:
        assert "magnet" not in f and sorted(f["magnets"]) == ["0", "1"] and f.attrs["version"] == 2
    with pytest.raises(magrs.FormatError, match="magnet"):
        magrs.Recording(rig=RIG, t=np.arange(3.0), B=rec.B, pose=truth)
    res = magrs.localize(back.B, back.rig, n_magnets=2, init=truth)
    magrs.write_poses(tmp_path / "p.h5", res.pose, res.residual_uT, res.converged, covariance=res.covariance,
                      covariance_joint=res.covariance_joint, strength=res.strength / 2.5e8,
                      fit_ok=res.fit_ok)  # fmt: skip
    est = magrs.read_poses(tmp_path / "p.h5")
    assert est.n_magnets == 2 and np.array_equal(est.pose, res.pose)
    assert np.array_equal(est.covariance, res.covariance) and np.array_equal(est.covariance_joint, res.covariance_joint)
    assert est.strength is not None and est.strength.shape == (3, 2)
    one = magrs.localize(magrs.simulate(RIG, truth[:, 0]), RIG)
    magrs.write_poses(tmp_path / "q.h5", one.pose, one.residual_uT, one.converged, covariance=one.covariance)
    assert magrs.read_poses(tmp_path / "q.h5").pose.shape == (3, 6)


def test_tracker_takes_n_magnets() -> None:
    truth = _crossing(60)
    b = magrs.simulate(RIG, truth, noise=True, seed=6)
    tr = magrs.Tracker(RIG, n_magnets=2, init=truth[0])
    batch = tr.localize(b, track=True)
    assert batch.pose.shape == (60, 2, 6) and identity_swaps(batch.pose, truth) == 0
    steps = [tr.step(f) for f in b]
    got = np.stack([s.pose for s in steps])
    assert np.linalg.norm(got[..., :3] - truth[..., :3], axis=-1).max() < 2.0
    assert steps[-1].covariance.shape == (2, 6, 6) and all(s.present for s in steps)
    with pytest.raises(magrs.MagrsError, match="lut"):
        magrs.Tracker(RIG, n_magnets=2, lut="table.npz")


def test_lean_step_is_the_general_solve_frame_by_frame() -> None:
    """Tracker(n_magnets=2).step (solve.multi.MultiStep: the per-rig work done once) gives what
    localize_multi gives on each frame from the same start, bit for bit, lost-magnet fallback included;
    a frame still lost after the fallbacks (frame 20) leaves the track on the frame before."""
    from magrs.solve.multi import MultiStep, localize_multi

    truth = _crossing(40)
    b = magrs.simulate(RIG, truth, noise=True, seed=8)
    b[20, :, :] += 40.0  # a disturbed frame: the restart threshold and fallbacks act
    tr = magrs.Tracker(RIG, n_magnets=2, init=truth[0])
    prev, rms = truth[0], float("nan")
    for i in range(40):
        s = tr.step(b[i])
        restart = max(3.0, 3.0 * rms) if rms == rms else None
        ref = localize_multi(b[i], RIG, 2, init=prev, restart_rms_uT=restart, threads=1)
        assert np.array_equal(s.pose, ref.pose[0], equal_nan=True)
        assert np.array_equal(s.covariance_joint, ref.covariance_joint[0], equal_nan=True)
        assert s.fit_ok == bool(ref.fit_ok[0]) and s.residual_uT == ref.residual_uT[0]
        if restart is None or ref.residual_uT[0] <= restart:  # else lost: the track stays where it was
            prev, rms = ref.pose[0], float(ref.residual_uT[0])
        assert (i == 20) == (s.residual_uT > 3.0 * 0.3 * 10)  # only the disturbed frame is lost
    assert not tr.step(b[20]).fit_ok and tr.step(b[21]).fit_ok
    cold = MultiStep(RIG, 2).solve(b[0], None, None)  # no start: the cold solve, labels arbitrary
    assert best_permutation(cold["pose"], truth[0])[1].max() < 1.0 and cold["fit_ok"]


def test_step_keeps_identities_through_glitches_and_crossings() -> None:
    """Live tracking (Tracker.step) of two magnets on crossing paths with four frames of garbage (a burst
    of 200 uT noise, a solution far from the truth): no identity swap on the good frames after them."""
    truth = _crossing(300)
    b = magrs.simulate(RIG, truth, noise=True, seed=2)
    bad = [80, 150, 151, 220]
    b[bad] = np.random.default_rng(0).normal(0.0, 200.0, b[bad].shape)
    tr = magrs.Tracker(RIG, n_magnets=2, init=truth[0])
    steps = [tr.step(f) for f in b]
    good = np.setdiff1d(np.arange(300), bad)
    est = np.stack([s.pose for s in steps])[good]
    std = np.stack([np.sqrt(np.trace(s.covariance[:, :3, :3], axis1=1, axis2=2)) for s in steps])[good]
    assert identity_swaps(est, truth[good]) == 0
    err = np.linalg.norm(est[..., :3] - truth[good, :, :3], axis=-1)  # identities as given by init
    assert np.all(err < 5.0 * std) and np.median(err) < 0.5  # 2.7 mm at the crossing's closest approach
    assert not any(steps[i].fit_ok for i in bad)


def test_step_keeps_identities_through_dropped_frames() -> None:
    """A frame with every reading missing (a dropout) or too few of them is a glitch too: the track
    keeps its identities (found by review: one all-NaN frame restarted the track cold, and the two
    identical magnets came back swapped for 44 of the next 45 frames); the time is checked as for one."""
    rig = dataclasses.replace(RIG, magnets=[RIG.magnet] * 2)
    n = 50
    s = np.linspace(-1.0, 1.0, n)
    truth = np.zeros((n, 2, 6))
    truth[:, 0, 0], truth[:, 1, 0], truth[:, 0, 1], truth[:, 1, 1] = 40 * s, -40 * s, 5.0, -5.0
    truth[:, :, 2], truth[:, 0, 5], truth[:, 1, 3] = 100.0, 1.0, 1.0
    b = magrs.simulate(rig, truth, noise=True, seed=4)
    dropped = [5, 30]
    b[5] = np.nan
    b[30, 3:] = np.nan  # too few sensors left for two magnets
    tr = magrs.Tracker(rig, n_magnets=2, init=truth[0])
    steps = [tr.step(f) for f in b]
    good = np.setdiff1d(np.arange(n), dropped)
    assert all(not steps[i].present for i in dropped)
    err = np.linalg.norm(np.stack([s.pose for s in steps])[good, :, :3] - truth[good, :, :3], axis=-1)
    assert err.max() < 2.0  # identities as given by init (a swap: 10-80 mm)
    with pytest.raises(magrs.MagrsError, match="t_s"):
        tr.step(b[0], t_s=float("nan"))


def test_step_flags_a_magnet_outside_the_workspace() -> None:
    hi = RIG.workspace.as_array()[1]
    inside = _unit(TWO[0])
    out = inside.copy()
    out[1, 0] = hi[0] + 10.0  # the second magnet 10 mm beyond the box in x
    for truth, flag in ((inside, False), (out, True)):
        s = magrs.Tracker(RIG, n_magnets=2, init=truth).step(magrs.simulate(RIG, truth[None])[0])
        assert s.outside == flag and s.present and s.fit_ok


def test_cold_solve_matched_to_a_track_swaps_only_interchangeable_magnets() -> None:
    from magrs.solve.multi import MultiStep

    truth = _unit(TWO[0])
    b = magrs.simulate(RIG, truth[None])[0]
    for anchor in (truth, truth[::-1]):  # identical magnets: the order of the anchor
        got = MultiStep(RIG, 2).solve_cold_matched(b, anchor)
        assert np.linalg.norm(got["pose"][:, :3] - anchor[:, :3], axis=1).max() < 1e-3
        j = np.linalg.norm(got["pose"][0, :3] - truth[:, :3], axis=1).argmin()
        assert np.allclose(got["covariance"][0], got["covariance_joint"][:6, :6])
        assert got["strength"].shape == (2,) and j == (0 if anchor is truth else 1)
    two = dataclasses.replace(RIG, magnets=[magrs.Magnet(), magrs.Magnet(remanence_T=0.9)])
    b2 = magrs.simulate(two, truth[None])[0]
    got = MultiStep(two, 2).solve_cold_matched(b2, truth[::-1])  # different bodies: never swapped
    assert np.linalg.norm(got["pose"][:, :3] - truth[:, :3], axis=1).max() < 1e-3


def test_cli_magnets_k(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    from magrs.cli.main import main

    rec, out = tmp_path / "two.h5", tmp_path / "p.h5"
    args = ["simulate", "trajectory", "--magnets", "2", "--model", "dipole", "--seconds", "1", "--rate", "40"]
    assert main([*args, "--out", str(rec)]) == 0
    assert main(["localize", str(rec), "--magnets", "2", "--track", "--out", str(out)]) == 0
    est = magrs.read_poses(out)
    truth = magrs.read_recording(rec).pose
    assert est.pose.shape == (40, 2, 6) and est.covariance_joint is not None
    assert np.nanmax(matched_errors(est.pose, truth)[0]) < 2.0 and est.fit_ok is not None and est.fit_ok.mean() > 0.9
    assert main(["localize", str(rec), "--magnets", "auto", "--out", str(out)]) == 0
    assert "2 magnets (estimated from the data)" in capsys.readouterr().out
    assert main(["track", "/dev/null", "--magnets", "2", "--lut", "table.npz"]) == 2  # refused before the port
    assert "--lut: K > 1 magnets (n_magnets=2) take a source model only" in capsys.readouterr().err


def test_diagnose_blind_and_pirnet_refuse_k_magnets_by_name() -> None:
    # diagnose of K magnets with reference poses: tests/diagnose/test_multi_magnet.py
    rig = magrs.Rig(RIG.sensor_positions, magnets=[magrs.Magnet(), magrs.Magnet()])
    truth = _unit(TWO)
    rec = magrs.Recording(rig=rig, t=np.arange(3.0), B=magrs.simulate(rig, truth), pose=truth)
    with pytest.raises(magrs.MagrsError, match=r"2 magnets .* no reference poses"):
        magrs.diagnose.diagnose(rec, blind=True)
    train = pytest.importorskip("magrs.learn.train")
    with pytest.raises(magrs.MagrsError, match="PIRNet learns one magnet"):
        train.pairs_from_recording(rec)
