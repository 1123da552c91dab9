"""The diagnosis, proven on recordings whose effects are concealed: each
scenario is written to an HDF5 file and the diagnosis sees only the file."""

import dataclasses
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

import magrs
from magrs.diagnose import diagnose
from magrs.physics import effects as fx
from magrs.physics.datasets import measured_like
from magrs.physics.scenarios import make_scenario, param_errors, score
from magrs.solve.calibrated import localize_calibrated


def through_file(tmp_path, rec):
    path = tmp_path / "rec.h5"
    magrs.write_recording(path, rec)
    return magrs.read_recording(path)


@pytest.mark.parametrize("seed", [0, 2, 3, 7])
def test_concealed_scenarios_are_found_without_false_claims(tmp_path, seed):
    sc = make_scenario(seed, repeats=20)
    rep = diagnose(through_file(tmp_path, sc.data.recording)).to_json()
    s = score(sc, rep)
    assert s["fn"] == 0, f"{sc.kind}: missed {s['fn_names']} (found {[e['name'] for e in rep['effects']]})"
    assert s["fp"] == 0, f"{sc.kind}: claimed absent {s['fp_names']}"
    assert rep["after"]["chi2_per_dof"] <= 1.3
    assert not rep["unexplained"]["significant"]
    loc = rep["localization"]
    assert loc["after"]["pos_mm"] < loc["before"]["pos_mm"]
    assert loc["after"]["pos_mm"] <= 2.0 * loc["crb_pos_mm"]


def test_parameters_of_chosen_effects_within_tolerance(tmp_path):
    rig = magrs.Rig.default()
    rng = np.random.default_rng(4)
    effects = [
        fx.BackgroundField([22.0, -6.0, -38.0]),
        fx.MomentScale(0.94),
        fx.ArrayPose([1.0, -0.6, 2.0], [1.5, -2.0, 0.8]),
        fx.SensorOffset(rng.normal(0, 4.0, (25, 3))),
    ]
    m = measured_like(rig, effects, seed=11, repeats=20)
    d = diagnose(through_file(tmp_path, m.recording))
    rep = d.to_json()
    names = {e["name"] for e in rep["effects"]}
    assert {"moment_scale", "array_pose", "finite_magnet_size", "sensor_offset"} <= names
    fitted = {e["name"]: e["params"] for e in rep["effects"]}
    assert abs(fitted["moment_scale"]["scale"] - 0.94) < 0.002
    assert np.linalg.norm(np.subtract(fitted["array_pose"]["rotation_deg"], [1.0, -0.6, 2.0])) < 0.05
    assert np.linalg.norm(np.subtract(fitted["array_pose"]["translation_mm"], [1.5, -2.0, 0.8])) < 0.1
    # the background and the offsets are one term here (a common offset is a uniform field): confounded
    assert ["background_field", "sensor_offset"] in rep["confounded"]
    total = np.asarray(effects[3].offset_uT) + np.array([22.0, -6.0, -38.0])
    got = np.asarray(fitted["sensor_offset"]["offset_uT"]) + np.asarray(
        fitted.get("background_field", {"field_uT": [0, 0, 0]})["field_uT"]
    )
    assert np.median(np.abs(got - total)) < 0.1
    assert rep["after"]["chi2_per_dof"] <= 1.3
    # the calibrated model localises in the reference frame
    loc = rep["localization"]
    assert loc["before"]["pos_mm"] > 2.0 and loc["after"]["pos_mm"] < 0.3
    assert d.model.reference_frame is True


def test_an_effect_outside_the_catalogue_is_unexplained_not_forced(tmp_path):
    sc = make_scenario(4, repeats=20)  # cubic non-linearity of two sensors
    rep = diagnose(through_file(tmp_path, sc.data.recording)).to_json()
    s = score(sc, rep)
    assert s["fp"] == 0, f"forced a catalogue name onto it: {s['fp_names']}"
    un = rep["unexplained"]
    assert un["significant"]
    assert set(un["sensors"]) & set(sc.outside["sensors"])
    assert set(un["sensors"]) <= set(sc.outside["sensors"]) | set(range(25))
    assert un["rms_uT"] > 0.1 and "no catalogue effect explains it" in un["description"]


def test_report_json_is_format_section_3(tmp_path):
    sc = make_scenario(3, repeats=10)
    d = diagnose(through_file(tmp_path, sc.data.recording))
    paths = d.write(tmp_path / "out")
    rep = json.loads(paths["report"].read_text())
    assert rep["format"] == "magrs-diagnosis" and rep["version"] == 1
    for k in ("noise_floor_uT", "before", "after", "effects", "confounded", "unexplained", "localization"):
        assert k in rep
    assert set(rep["before"]) >= {"rms_uT", "chi2_per_dof"}
    assert set(rep["unexplained"]) >= {"significant", "rms_uT", "sensors", "description"}
    for e in rep["effects"]:
        assert e["name"] in fx.CATALOGUE
        assert set(e) >= {"name", "params", "evidence", "sensors"}
        assert "delta_bic" in e["evidence"] or "clipped_readings" in e["evidence"]
    fault = [e for e in rep["effects"] if e["name"] == "faulty_sensor"]
    truth = next(e for e in sc.effects if e.name == "faulty_sensor")
    assert fault and fault[0]["params"]["sensor"] == truth.sensor and fault[0]["params"]["axis"] == truth.axis
    assert fault[0]["params"]["kind"] == truth.kind and fault[0]["sensors"] == [truth.sensor]
    assert 0.25 < rep["noise_floor_uT"] < 0.35
    html = paths["html"].read_text()
    assert "<img" in html and "http" not in html.replace("http-equiv", "")  # figures embedded, opens offline
    model = json.loads(paths["model"].read_text())
    assert model["format"] == "magrs-model"
    assert param_errors(sc, rep) is not None


def test_blind_mode_without_reference_poses(tmp_path):
    rig = magrs.Rig.default()
    m = measured_like(rig, [fx.BackgroundField([25.0, -8.0, 31.0])], seed=5, n_configs=96, repeats=5)
    rec = m.recording
    rec.pose = None
    d = diagnose(through_file(tmp_path, rec), blind=True)
    names = {e["name"] for e in d.effects}
    assert names & {"background_field", "sensor_offset"}
    bg = next((e["params"]["field_uT"] for e in d.effects if e["name"] == "background_field"), None)
    if bg is not None:
        assert np.linalg.norm(np.subtract(bg, [25.0, -8.0, 31.0])) < 1.0
    assert not names & {"array_pose", "marker_offset", "magnetization_tilt"}  # not testable blind
    # the exact ring's finite size moves the poses too: found by re-solving them
    assert "finite_magnet_size" in names
    assert d.mode.startswith("blind")
    # poses and effects fitted jointly: the residual is consistent with noise (5 pose unknowns per configuration
    # are counted in the degrees of freedom)
    assert d.after["chi2_per_dof"] < 1.3 < 2.0 < d.before["chi2_per_dof"]
    assert any("array frame" in g for g in d.gauge)  # what blind data cannot fix is said
    assert d.to_json()["gauge"] == d.gauge
    # without reference poses the diagnosis goes blind by itself
    assert diagnose(rec).mode.startswith("blind")


def test_blind_mode_finds_a_moment_scale_the_poses_could_absorb(tmp_path):
    # a weaker magnet looks like a farther one: with the poses held at the nominal localiser's answer the scale
    # is partly absorbed; the joint solve separates them and calibrates the test set without reference poses
    rig = magrs.Rig.default()
    truth = [fx.MomentScale(0.93), fx.SensorOffset(np.random.default_rng(3).normal(0, 2.0, (rig.n_sensors, 3)))]
    m = measured_like(rig, truth, seed=8, n_configs=96, repeats=5)
    rec = m.recording
    rec.pose = None
    d = diagnose(through_file(tmp_path, rec), blind=True)
    found = {e["name"]: e for e in d.effects}
    assert "moment_scale" in found, d.rejected
    assert abs(found["moment_scale"]["params"]["scale"] - 0.93) < 3e-3
    assert found["moment_scale"]["uncertainty"]["scale"] < 3e-3  # marginal: poses free
    assert d.after["chi2_per_dof"] < 1.3
    # the blind-calibrated model localises unseen frames near the Cramer-Rao bound; the nominal one does not
    test = m.test
    before = magrs.localize(test.B, rig)
    after = localize_calibrated(d.model, test.B, test.t, init=before.pose)
    e0 = magrs.pose_errors(before.pose, test.pose)[0].mean()
    e1 = magrs.pose_errors(after.pose, test.pose)[0].mean()
    crb = after.position_std_mm.mean()
    assert e1 < 2.0 * crb < e0, (e0, e1, crb)


def test_blind_mode_on_a_trajectory_names_the_moment_scale_not_a_scaled_layout(tmp_path):
    # blind, a weaker magnet equals a layout scaled by s^(-1/3) with the poses scaled too: the 75 sensor
    # displacements can fit it exactly; the one-parameter moment scale must be what is reported (on longer
    # trajectories the greedy search takes the displacements first and the simplification hands them back)
    rig = magrs.Rig.default()
    from magrs.physics.datasets import dynamic_recording, random_walk

    truth = [fx.BackgroundField([20.0, -6.0, 33.0]), fx.MomentScale(0.95)]
    rec = dynamic_recording(rig, random_walk(rig, 400, 50.0, seed=2), 50.0, truth, seed=3)
    rec.pose = None
    d = diagnose(through_file(tmp_path, rec))
    found = {e["name"]: e["params"] for e in d.effects}
    assert d.mode.startswith("blind")
    assert "sensor_position" not in found, d.rejected
    assert abs(found["moment_scale"]["scale"] - 0.95) < 2e-3
    assert np.linalg.norm(np.subtract(found["background_field"]["field_uT"], [20.0, -6.0, 33.0])) < 0.5
    assert d.after["chi2_per_dof"] < 1.3


def test_cli_diagnose_then_localize_with_the_calibrated_model(tmp_path):
    exe = shutil.which("magrs")
    cmd = [exe] if exe else [sys.executable, "-m", "magrs.cli"]
    rec, test = tmp_path / "rec.h5", tmp_path / "test.h5"
    p = subprocess.run(
        cmd
        + [
            "simulate",
            "measured",
            "--out",
            str(rec),
            "--test-out",
            str(test),
            "--conceal-random",
            "3",
            "--repeats",
            "10",
            "--test-poses",
            "40",
        ],
        capture_output=True,
        text=True,
    )
    assert p.returncode == 0, p.stderr
    out = tmp_path / "diag"
    p = subprocess.run(cmd + ["diagnose", str(rec), "--out", str(out), "--quiet"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert "found" in p.stdout and (out / "report.html").exists()
    p1 = subprocess.run(cmd + ["localize", str(test), "--out", str(tmp_path / "a.h5")], capture_output=True, text=True)
    p2 = subprocess.run(
        cmd + ["localize", str(test), "--model", str(out / "model.json"), "--out", str(tmp_path / "b.h5")],
        capture_output=True,
        text=True,
    )
    assert p2.returncode == 0, p2.stderr
    truth = magrs.read_recording(test).pose
    before = magrs.pose_errors(magrs.read_poses(tmp_path / "a.h5").pose, truth)[0].mean()
    after = magrs.pose_errors(magrs.read_poses(tmp_path / "b.h5").pose, truth)[0].mean()
    assert p1.returncode == 0 and after < 0.5 * before
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    p = subprocess.run(
        cmd + ["localize", str(test), "--model", str(bad), "--out", str(tmp_path / "c.h5")],
        capture_output=True,
        text=True,
    )
    assert p.returncode == 2 and "not a magrs model file" in p.stderr


def test_the_candidates_are_the_catalogue_minus_what_the_data_cannot_show(tmp_path):
    from magrs.diagnose.data import prepare
    from magrs.diagnose.select import candidate_pool

    rig = magrs.Rig.default()
    m = measured_like(rig, [], seed=2, n_configs=24, repeats=3)
    data = prepare(m.recording, rig, 2000)
    fitted = {n for n, c in fx.CATALOGUE.items() if c.candidate}
    static = {c.name for c in candidate_pool(rig, "dipole", data, blind=False)}
    assert not data.dynamic and data.time_span_s >= 1.0
    assert static == fitted - {"time_lag", "sensor_time_skew"}  # static configurations: no lag, no skew shows
    short = dataclasses.replace(data, time_span_s=0.5)
    assert {c.name for c in candidate_pool(rig, "dipole", short, blind=False)} == static - {"offset_drift"}
    blind = {c.name for c in candidate_pool(rig, "dipole", data, blind=True)}
    # blind: the poses absorb the frame effects; a tilt against a body stays in its near field
    assert rig.magnet.shape in ("ring", "cylinder")
    assert blind == static - {"array_pose", "marker_offset"}
    for shape in ("sphere", "dipole"):
        kw = {"moment_Am2": 1.0} if shape == "dipole" else {}
        point = dataclasses.replace(rig, magnet=magrs.Magnet(shape=shape, outer_radius_mm=5.0, **kw))
        pool = {c.name for c in candidate_pool(point, "dipole", data, blind=True)}
        assert "magnetization_tilt" not in pool and "array_pose" not in pool, shape
    moving = {c.name for c in candidate_pool(rig, "dipole", dataclasses.replace(data, dynamic=True), blind=False)}
    assert moving == fitted
    assert "finite_magnet_size" not in {c.name for c in candidate_pool(rig, "exact", data, blind=False)}
