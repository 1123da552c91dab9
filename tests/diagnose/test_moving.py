"""The diagnosis of moving (trajectory) recordings: the subsampled frames keep
the recording's frame index, the held-out localisation compares the
calibrated model where the readings saw the magnet, and the search keeps to
its budget."""

import dataclasses

import numpy as np

import magrs
from magrs.diagnose import diagnose
from magrs.diagnose.data import prepare
from magrs.diagnose.model import Model, Term, new_term
from magrs.diagnose.outcome import calibrated_model, heldout_localization, pose_at_times, time_shift_s
from magrs.physics import effects as fx
from magrs.physics.datasets import measured_like
from magrs.physics.effects import model_spec

RATE_HZ = 50.0


def smooth_path(rig, t):
    """A smooth trajectory (T, 6) inside the workspace: sums of sines, the axis precessing."""
    lo, hi = rig.workspace.as_array()
    c, a = (lo + hi) / 2, (hi - lo) / 2 * 0.4
    tt = np.asarray(t, dtype=float)[:, None]
    pos = c + a * np.sin(np.array([1.9, 2.7, 1.3]) * tt + np.array([0.3, 1.1, 2.0]))
    tilt, az = 0.5 + 0.2 * np.sin(0.9 * tt[:, 0]), 2.1 * tt[:, 0]
    u = np.stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)], -1)
    return np.concatenate([pos, u], axis=-1)


def lagged_recording(rig, n_frames, lag_s, seed=0):
    """Readings of the nominal dipole at the pose ``lag_s`` before each frame's reference pose (exact, not
    interpolated), with the rig's noise."""
    t = np.arange(n_frames) / RATE_HZ
    b = magrs.simulate(rig, smooth_path(rig, t - lag_s), noise=True, seed=seed)
    return magrs.Recording(rig=rig, t=t, B=b, pose=smooth_path(rig, t), source="simulated")


def test_subsampled_frames_keep_the_recordings_frame_index():
    rig = magrs.Rig.default()
    rec = lagged_recording(rig, 3000, 0.0)
    data = prepare(rec, rig, max_groups=800)
    assert len(data.poses) == 800
    ids = data.ids()
    # each kept configuration is one frame of the recording: its pose, time and readings
    np.testing.assert_array_equal(data.poses, rec.pose[ids])
    np.testing.assert_allclose(data.t, rec.t[ids])
    assert ids.max() > 2000  # frames from the whole recording, not only its first 800
    sub = data.subset(np.arange(10, 20))
    np.testing.assert_array_equal(sub.ids(), ids[10:20])


def test_pose_at_times_interpolates_the_reference_stream():
    rig = magrs.Rig.default()
    rec = lagged_recording(rig, 400, 0.0)
    frames = np.arange(20, 380, 7)
    got = pose_at_times(rec, frames, -0.0123)
    want = smooth_path(rig, rec.t[frames] - 0.0123)
    assert np.max(np.abs(got[:, :3] - want[:, :3])) < 1e-3  # mm; a linear interpolation is off by ~0.05 mm
    np.testing.assert_array_equal(pose_at_times(rec, frames, 0.0), rec.pose[frames])


def test_heldout_localisation_of_a_lagged_trajectory_is_compared_where_the_readings_saw_the_magnet():
    rig = magrs.Rig.default()
    lag_s = 0.03
    rec = lagged_recording(rig, 1500, lag_s, seed=3)
    data = prepare(rec, rig, max_groups=600)
    lag = new_term(fx.TimeLag, rig, "dipole")
    lag.params["lag_s"] = lag_s
    doc = calibrated_model(Model(rig, "dipole", data), [lag])
    assert time_shift_s(doc) == -lag_s
    hold = np.arange(0, 600, 5)
    loc = heldout_localization(rec, rig, "dipole", data, hold, doc)
    assert loc["compared_at_s"] == -lag_s
    assert loc["n_frames"] == len(hold)
    # the magnet moves ~2 mm in 30 ms: against the frame's own reference pose the error is ~20x the bound
    assert loc["before"]["pos_mm"] > 5.0 * loc["crb_pos_mm"]
    assert loc["after"]["pos_mm"] < 1.6 * loc["crb_pos_mm"]


def test_the_search_keeps_to_its_fit_budget_and_says_so():
    rig = magrs.Rig.default()
    rec = lagged_recording(rig, 600, 0.0, seed=4)
    # an effect outside the catalogue the search cannot explain: a quadratic response of every sensor
    rec.B[:] = rec.B * (1.0 + 2e-4 * np.abs(rec.B))
    rep = diagnose(rec, max_fits=2, max_groups=300).to_json()
    search = rep["search"]
    assert search["fits"] <= 2
    assert search["stopped"].startswith("fit budget")
    assert rep["unexplained"]["significant"]
    assert model_spec(rig, "dipole", [])  # the nominal spec still builds (the rig is untouched)


def test_the_held_out_frames_of_a_trajectory_stay_in_the_fit_as_neighbours_with_weight_zero():
    from magrs.diagnose.core import _fit_data, _fitted, _split

    rig = magrs.Rig.default()
    data = prepare(lagged_recording(rig, 500, 0.0), rig, max_groups=2000)
    assert data.dynamic
    hold, fit_idx = _split(len(data.poses), 0.2, blind=False)
    idx = _fitted(data, hold, fit_idx)
    fit = _fit_data(data, hold, idx)
    assert len(fit.poses) == len(data.poses)  # no gap in the sequence of frames a lag interpolates along
    assert np.all(fit.w[hold] == 0) and np.all(fit.w[fit_idx] == data.w[fit_idx])
    static = dataclasses.replace(data, dynamic=False)
    assert len(_fit_data(static, hold, _fitted(static, hold, fit_idx)).poses) == len(fit_idx)


def test_a_turned_sensor_is_not_dropped_for_a_misalignment_turned_as_far():
    """Simplification does not take a drop whose refit leaves a term implausible: without the 90 deg
    ``sensor_orientation`` a per-sensor misalignment refits to the same turn (fits as well, costs 3
    parameters less), which is not a misalignment."""
    from magrs.diagnose.select import Context, Settings, State, simplify

    rig = magrs.Rig.default()
    turn = fx.SensorOrientation(2, [0.0, 0.0, 90.0])
    ml = measured_like(rig, [turn], n_configs=120, repeats=5, seed=2, model="dipole")
    data = prepare(ml.recording, rig, 2000)
    model = Model(rig, "dipole", data)
    ori = Term(fx.SensorOrientation, {"sensor": 2, "rotation_deg": [0.0, 0.0, 90.0]}, fx.SensorOrientation.free(rig))
    mis = new_term(fx.SensorMisalignment, rig, "dipole")
    terms = [ori, mis]
    c2, *_ = model.fit(terms)
    st = State(model, terms, c2, n_par=len(ori.free) + len(mis.free))
    ctx = Context.of(data, rig, "dipole", Settings(), False, lambda s: None)
    simplify(ctx, st)
    names = [t.name for t in st.accepted]
    assert "sensor_orientation" in names
    for t in st.accepted:
        assert not t.effect.implausible(t.params), t.name


def test_heldout_localisation_with_a_time_skew_moves_each_sensor_to_one_instant():
    """With a sequentially read bus each sensor saw the moving magnet at its own instant: a single
    frame's localisation sees a smeared magnet; the readings moved to one instant by the velocity of
    the neighbouring frames localise it within the bound."""
    rig = magrs.Rig.default()
    n, lag_s = rig.n_sensors, 0.004
    skew = np.arange(n) * 0.03 / n
    t = np.arange(1500) / RATE_HZ
    b = np.empty((len(t), n, 3))
    for i in range(n):  # sensor i sees the magnet at t - lag + skew_i (exact, not interpolated)
        b[:, i] = magrs.simulate(rig, smooth_path(rig, t - lag_s + skew[i]))[:, i]
    b += np.random.default_rng(5).normal(size=b.shape) * rig.noise_uT_axes
    rec = magrs.Recording(rig=rig, t=t, B=b, pose=smooth_path(rig, t), source="simulated")
    data = prepare(rec, rig, max_groups=600)
    lag, sk = new_term(fx.TimeLag, rig, "dipole"), new_term(fx.SensorTimeSkew, rig, "dipole")
    lag.params["lag_s"], sk.params["skew_s"] = lag_s, skew.tolist()
    doc = calibrated_model(Model(rig, "dipole", data), [lag, sk])
    loc = heldout_localization(rec, rig, "dipole", data, np.arange(0, 600, 5), doc)
    assert abs(loc["compared_at_s"] - (skew.mean() - lag_s)) < 1e-12
    assert loc["after_single_frame"]["pos_mm"] > 3.0 * loc["crb_pos_mm"]
    assert loc["after"]["pos_mm"] < 1.6 * loc["crb_pos_mm"]


def test_a_spent_time_budget_stops_search_and_simplification_and_still_reports():
    rig = magrs.Rig.default()
    rec = lagged_recording(rig, 400, 0.02, seed=6)
    rep = diagnose(rec, time_budget_s=0.0, max_groups=300).to_json()
    assert rep["search"]["stopped"].startswith("time budget")
    assert rep["search"]["expansions"] == 0 and rep["search"]["fits"] == 0
    assert rep["effects"] == [] and rep["unexplained"]["significant"]  # the lag is left unexplained, and said so
