"""Selection rules found on the independent benchmark's blind seeds: a
magnetisation tilted against a magnet body is seen without reference poses
(and its starts are judged with the poses re-solved); a model at chi2_target
with one sensor beyond its noise band is not at the noise; a term the
accepted ones absorbed in part is screened with them refit."""

import dataclasses

import numpy as np

import magrs
from magrs.diagnose import diagnose
from magrs.diagnose import select as sel
from magrs.diagnose.data import prepare
from magrs.diagnose.model import Model, copy_terms, new_term
from magrs.physics import effects as fx
from magrs.physics.datasets import measured_like

from .test_moving import RATE_HZ, smooth_path

SENSOR_TERMS = {"sensor_gain", "sensor_misalignment", "sensor_offset", "sensor_position", "background_field"}


def _blind(rec):
    return dataclasses.replace(rec, pose=None)


def test_blind_a_tilt_against_the_magnet_body_is_found_and_no_sensor_term_stands_in():
    # blind seed 8 (mlx board, 3.4 deg): without the tilt four false sensor terms took part of it, chi2/dof 4.3
    rig = magrs.Rig.mlx_board()
    m = measured_like(rig, [fx.MagnetizationTilt(3.4, [-0.716, 0.698, 0.0])], seed=8, n_configs=144, repeats=10)
    d = diagnose(_blind(m.recording), blind=True)
    names = {e["name"] for e in d.effects}
    assert "magnetization_tilt" in names and "finite_magnet_size" in names
    assert not names & SENSOR_TERMS, names
    assert d.after["chi2_per_dof"] < 1.15 and not d.unexplained["significant"]
    tilt = next(e for e in d.effects if e["name"] == "magnetization_tilt")["params"]
    assert abs(tilt["tilt_deg"] - 3.4) < 0.4


def test_blind_grid_starts_are_judged_with_the_poses_re_solved():
    # at the poses of the model so far a 3 deg tilt start turns the moment and looks far worse than none
    rig = magrs.Rig.mlx_board()
    m = measured_like(rig, [fx.MagnetizationTilt(3.4, [-0.716, 0.698, 0.0])], seed=8, n_configs=96, repeats=10)
    from magrs.diagnose import blind

    rec = blind.start_poses(_blind(m.recording), rig, "dipole", lambda s: None)
    model = Model(rig, "dipole", prepare(rec, rig, 1000), free_poses=True)
    body = new_term(fx.FiniteMagnetSize, rig, "dipole")
    poses, c2_body = blind.resolve_poses(model, [body], model.chi2([body]))
    model = model.at_poses(poses)
    st = sel.State(model, [body], c2_body)
    tilt = new_term(fx.MagnetizationTilt, rig, "dipole")
    tilt.params["rotation_deg"] = [-2.4, 2.4, 0.0]  # near the truth
    at_fixed = model.chi2([body, tilt])
    judged = sel._start_chi2(st, copy_terms([body, tilt]))
    assert at_fixed > c2_body  # the start looks worse at the old poses ...
    assert judged < 0.3 * c2_body  # ... and explains most of the misfit with the poses re-solved


def test_a_model_at_chi2_target_with_one_sensor_beyond_its_noise_is_not_at_the_noise():
    # blind seed 3: a steel part 120 mm off the array left one of 25 sensors beyond its noise at chi2/dof 1.10
    rig = magrs.Rig.default()
    off = np.zeros((rig.n_sensors, 3))
    off[9] = [0.16, -0.16, 0.16]  # uT: about 2 sigma of a configuration mean at one sensor
    m = measured_like(rig, [fx.SensorOffset(off)], seed=4, n_configs=144, repeats=10, n_test=10)
    d = diagnose(m.recording)
    names = {e["name"] for e in d.effects}
    assert "sensor_offset" in names
    assert not d.unexplained["significant"]
    # the rule itself: the model with the body alone is under chi2_target, yet not at the noise
    data = prepare(m.recording, rig, 2000)
    settings = sel.Settings()
    ctx = sel.Context.of(data, rig, "dipole", settings, False, lambda s: None)
    body = new_term(fx.FiniteMagnetSize, rig, "dipole")
    model = Model(rig, "dipole", data)
    st = sel.State(model, [body], model.chi2([body]))
    assert st.chi2 / ctx.dof(0) <= settings.chi2_target
    assert not sel.at_noise(ctx, st)


def test_blind_screening_refits_the_accepted_terms_a_candidate_was_absorbed_by():
    # blind seed 5: sensor positions (with free poses) took up a moment scale of -2.7 %: screened alone
    # it gained nothing, fitted jointly 628
    rig = magrs.Rig.mlx_board()
    pos = fx.SensorPosition(np.random.default_rng(5).normal(0.0, 0.6, size=(rig.n_sensors, 3)))
    truth = [fx.MomentScale(0.972), pos]
    m = measured_like(rig, truth, seed=5, n_configs=144, repeats=30)
    from magrs.diagnose import blind

    rec = blind.start_poses(_blind(m.recording), rig, "dipole", lambda s: None)
    model = Model(rig, "dipole", prepare(rec, rig, 1000), free_poses=True)
    terms = [new_term(fx.FiniteMagnetSize, rig, "dipole"), new_term(fx.SensorPosition, rig, "dipole")]
    c2, _theta, _jtj, poses = model.fit(terms)
    model = model.at_poses(poses)
    st = sel.State(model, terms, c2, jac=model.jacobian(terms))
    trial = copy_terms(terms) + [new_term(fx.MomentScale, rig, "dipole")]
    r, j = model.jacobian(trial, only=len(trial) - 1)
    alone = st.chi2 - float(np.sum((r + j @ sel.gn_step(r, j)) ** 2))
    screened, _d = sel._gn_screen(st, copy_terms(trial))
    fitted = st.chi2 - model.fit(trial)[0]
    assert fitted > 200.0  # the data hold it
    assert alone < 0.1 * fitted  # its own column does not see it
    assert screened > 0.5 * fitted  # with the accepted terms refit, screening does


def test_blind_a_time_skew_between_the_sensors_of_a_moving_recording_is_found():
    # blind seed 14: a bus read over 27 ms (3 ms per sensor) left chi2/dof 1380 and four false sensor terms
    rig = magrs.Rig.mlx_board()
    t = np.arange(1200) / RATE_HZ
    skew_s = np.arange(rig.n_sensors) * 0.003
    b = np.empty((len(t), rig.n_sensors, 3))
    for i, dt in enumerate(skew_s):  # each sensor sees the magnet where it is at its own instant
        b[:, i] = magrs.simulate(rig, smooth_path(rig, t + dt), noise=True, seed=i)[:, i]
    d = diagnose(magrs.Recording(rig=rig, t=t, B=b, source="simulated"), blind=True)
    names = {e["name"] for e in d.effects}
    assert "sensor_time_skew" in names, names
    got = np.asarray(next(e for e in d.effects if e["name"] == "sensor_time_skew")["params"]["skew_s"])
    # only the differences are seen blind (a common skew is a lag the poses absorb)
    np.testing.assert_allclose(got - got.mean(), skew_s - skew_s.mean(), atol=0.001)
    assert d.after["chi2_per_dof"] < 0.05 * d.before["chi2_per_dof"]
    assert any("sensor_time_skew" in g for g in d.gauge)
