"""Diagnosis of a recording of K = 2 magnets with reference poses (T, K, 6)
(issue 15): the oracle is magpylib (it shares no code with magrs), which sums
the two dipole fields; the sensor-side effects are applied here with NumPy."""

import dataclasses
import json

import numpy as np
import pytest

import magrs
from magrs import _core
from magrs.diagnose import diagnose
from magrs.diagnose.data import prepare
from magrs.diagnose.model import Model, Term
from magrs.errors import MagrsError
from magrs.physics.effects import CATALOGUE

magpylib = pytest.importorskip("magpylib")

SIGMA_UT = 0.3
MAGNET_TERMS = {"moment_scale", "finite_magnet_size", "magnetization_tilt", "marker_offset"}


def two_magnet_rig() -> magrs.Rig:
    """The paper's array with two different magnets: its ring and a smaller cylinder."""
    rig = magrs.Rig.default()
    small = magrs.Magnet(shape="cylinder", inner_radius_mm=0.0, outer_radius_mm=6.0, length_mm=8.0, remanence_T=1.3)
    return dataclasses.replace(rig, magnets=[rig.magnet, small])


def magpylib_fields(rig: magrs.Rig, poses: np.ndarray, image: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """The summed field (T, N, 3) uT of the rig's magnets as magpylib point
    dipoles at poses (T, K, 6); ``image = (plane_z_mm, kappa)``: each magnet's
    image below a permeable plane too (Jackson's image pole: mirrored to
    ``2 z_p - z``, moment ``kappa (-mx, -my, mz)``)."""
    obs = rig.sensor_positions * 1e-3
    total = np.zeros((poses.shape[0], rig.n_sensors, 3))
    zp, kappa = image
    for j, m in enumerate(rig.magnets):
        for t in range(poses.shape[0]):
            axis = poses[t, j, 3:] / np.linalg.norm(poses[t, j, 3:])
            dip = magpylib.misc.Dipole(position=poses[t, j, :3] * 1e-3, moment=axis * m.moment)
            total[t] += np.asarray(dip.getB(obs)) * 1e6
            if kappa:
                at = poses[t, j, :3] * [1.0, 1.0, -1.0] + [0.0, 0.0, 2.0 * zp]
                img = magpylib.misc.Dipole(position=at * 1e-3, moment=kappa * m.moment * axis * [-1.0, -1.0, 1.0])
                total[t] += np.asarray(img.getB(obs)) * 1e6
    return total


def draw_poses(rig: magrs.Rig, g: int, rng: np.random.Generator) -> np.ndarray:
    """(g, 2, 6) static configurations of two magnets >= 50 mm apart, 60-140 mm above the array."""
    out = np.zeros((g, 2, 6))
    for c in range(g):
        while True:
            p = np.column_stack([rng.uniform(-70, 70, 2), rng.uniform(-70, 70, 2), rng.uniform(60, 140, 2)])
            if np.linalg.norm(p[0] - p[1]) >= 50:
                break
        u = rng.normal(size=(2, 3))
        u[:, 2] = np.abs(u[:, 2]) + 0.5
        out[c, :, :3] = p
        out[c, :, 3:] = u / np.linalg.norm(u, axis=1, keepdims=True)
    return out


@pytest.fixture(scope="module")
def recording():
    """40 static configurations of two magnets, 15 repeats each, with a
    background, per-sensor offsets and per-axis gains (in sensor axes)."""
    rig = two_magnet_rig()
    rng = np.random.default_rng(15)
    g, rep = 40, 15
    poses = draw_poses(rig, g, rng)
    truth = {
        "background_uT": np.array([21.0, -7.0, -39.0]),
        "offset_uT": rng.normal(0.0, 3.0, (rig.n_sensors, 3)),
        "gain": 1.0 + rng.normal(0.0, 0.02, (rig.n_sensors, 3)),
    }
    clean = truth["gain"][None] * (magpylib_fields(rig, poses) + truth["background_uT"]) + truth["offset_uT"][None]
    config = np.repeat(np.arange(g), rep)
    b = clean[config] + rng.normal(0.0, SIGMA_UT, (g * rep, rig.n_sensors, 3))
    b = np.clip(b, -rig.range_uT_axes, rig.range_uT_axes)  # the sensors' rails
    rec = magrs.Recording(rig=rig, t=np.arange(g * rep) * 0.01, B=b, pose=poses[config], config=config.astype(np.int64))
    return rec, truth


def through_file(tmp_path, rec):
    path = tmp_path / "rec.h5"
    magrs.write_recording(path, rec)
    return magrs.read_recording(path)


def test_nominal_model_of_two_magnets_is_magpylibs_sum(recording):
    rec, _ = recording
    data = prepare(rec, rec.rig, max_groups=2000)
    assert data.n_magnets == 2 and data.poses.shape == (40, 2, 6)
    pred = Model(rec.rig, "dipole", data).predict([])
    oracle = magpylib_fields(rec.rig, data.poses)
    assert np.max(np.abs(pred - oracle)) <= 1e-6 * np.max(np.abs(oracle))
    # and not one magnet's field: the second magnet contributes
    one = magpylib_fields(dataclasses.replace(rec.rig, magnets=[rec.rig.magnet]), data.poses[:, :1])
    assert np.max(np.abs(pred - one)) > 10.0
    # a steel plane under the array: each magnet has its image, and the images add
    plate = Term(CATALOGUE["soft_iron_image"], {"plane_z_mm": -15.0, "strength": 0.6}, [])
    pred = Model(rec.rig, "dipole", data).predict([plate])
    oracle = magpylib_fields(rec.rig, data.poses, image=(-15.0, 0.6))
    assert np.max(np.abs(pred - oracle)) <= 1e-6 * np.max(np.abs(oracle))


def test_two_magnets_background_offsets_gains_found(tmp_path, recording):
    rec, truth = recording
    d = diagnose(through_file(tmp_path, rec))
    rep = d.to_json()
    names = {e["name"] for e in rep["effects"]}
    assert "sensor_gain" in names, names
    assert "saturation" in names  # readings at the rails near the magnets
    assert names & {"sensor_offset", "background_field"}, names
    assert not names & MAGNET_TERMS, names
    assert rep["before"]["chi2_per_dof"] > 100
    assert rep["after"]["chi2_per_dof"] <= 1.3, rep["after"]
    assert not rep["unexplained"]["significant"], rep["unexplained"]
    # the magnet-dependent terms were not tried (not fitted and rejected), and the report says so
    assert rep["n_magnets"] == 2
    assert {r["name"] for r in rep["not_tried"]} == MAGNET_TERMS
    assert not {r["name"] for r in rep["rejected"]} & MAGNET_TERMS
    assert not {n for pair in rep["confounded"] for n in pair} & MAGNET_TERMS
    assert all("2 magnets" in r["reason"] for r in rep["not_tried"])
    paths = d.write(tmp_path / "out")
    html = paths["html"].read_text()
    assert "2 magnets at once" in html and "moment_scale" in html
    # gains against the truth: the fitted per-axis gains within 0.5 % (0.02 spread drawn)
    fitted = {e["name"]: e["params"] for e in rep["effects"]}
    gain = np.asarray(fitted["sensor_gain"]["gain"])
    assert np.max(np.abs(gain - truth["gain"])) < 5e-3
    # offsets and background are confounded (a uniform field through the gains is an offset):
    # the sensor-side constant the model holds is the truth's gain * background + offset
    const_true = truth["gain"] * truth["background_uT"] + truth["offset_uT"]
    const_fit = np.zeros_like(const_true)
    if "sensor_offset" in fitted:
        const_fit += np.asarray(fitted["sensor_offset"]["offset_uT"])
    if "background_field" in fitted:
        const_fit += gain * np.asarray(fitted["background_field"]["field_uT"])
    assert np.max(np.abs(const_fit - const_true)) < 0.3
    # the calibrated model written holds both magnets
    assert d.model.spec["more_magnets"][0]["shape"] == "cylinder"


def test_two_magnets_without_reference_poses_are_refused(recording):
    rec, _ = recording
    with pytest.raises(MagrsError, match="2 magnets"):
        diagnose(rec, blind=True)


def test_the_core_refuses_exactly_the_magnet_dependent_terms():
    rig = two_magnet_rig()
    base = Model(rig, "dipole", prepare(_tiny_recording(rig), rig, 100)).spec([])
    for name, cls in CATALOGUE.items():
        d = dict(base, effects=[{"name": name, "params": _params_of(name, rig)}])
        if cls.magnet_dependent:
            with pytest.raises(MagrsError, match=name):
                _core.check_model(json.dumps(d))
        else:
            _core.check_model(json.dumps(d))
    assert {n for n, c in CATALOGUE.items() if c.magnet_dependent} == MAGNET_TERMS


def _tiny_recording(rig):
    poses = draw_poses(rig, 3, np.random.default_rng(0))
    return magrs.Recording(rig=rig, t=np.arange(3.0), B=magpylib_fields(rig, poses), pose=poses)


def _params_of(name, rig):
    """Valid parameters of every catalogue term for the rig (the effect's own neutral start, else a drawn one)."""
    e = magrs.effects.draw_effect(name, rig, seed=1)
    return e.to_dict()["params"]


def test_two_magnets_over_a_steel_plane_image_found(tmp_path):
    """The terms acting on the source add over the magnets: a permeable plane
    images each of the two magnets, and the diagnosis finds its depth and strength."""
    rig = two_magnet_rig()
    rng = np.random.default_rng(3)
    g, rep = 40, 15
    poses = draw_poses(rig, g, rng)
    clean = magpylib_fields(rig, poses, image=(-12.0, 0.5)) + np.array([15.0, 5.0, -40.0])
    config = np.repeat(np.arange(g), rep)
    b = np.clip(clean[config] + rng.normal(0.0, SIGMA_UT, (g * rep, rig.n_sensors, 3)), -800.0, 800.0)
    rec = magrs.Recording(rig=rig, t=np.arange(g * rep) * 0.01, B=b, pose=poses[config], config=config)
    rep_ = diagnose(through_file(tmp_path, rec)).to_json()
    fitted = {e["name"]: e["params"] for e in rep_["effects"]}
    assert "soft_iron_image" in fitted and "background_field" in fitted, list(fitted)
    assert abs(fitted["soft_iron_image"]["plane_z_mm"] + 12.0) < 0.2
    assert abs(fitted["soft_iron_image"]["strength"] - 0.5) < 0.01
    assert np.max(np.abs(np.subtract(fitted["background_field"]["field_uT"], [15.0, 5.0, -40.0]))) < 0.1
    assert rep_["after"]["chi2_per_dof"] <= 1.3 and not rep_["unexplained"]["significant"]


def _moving_pair(tt: np.ndarray) -> np.ndarray:
    """(T, 2, 6) poses of two magnets on their own paths at times ``tt`` (s)."""
    w = 2 * np.pi * 0.25
    p = np.zeros((len(tt), 2, 6))
    p[:, 0, :3] = np.column_stack([50 * np.cos(w * tt), 50 * np.sin(w * tt), 100 + 20 * np.sin(0.7 * w * tt)])
    p[:, 1, :3] = np.column_stack(
        [-40 * np.cos(1.3 * w * tt + 1), 45 * np.sin(1.3 * w * tt + 1), np.full_like(tt, 120.0)]
    )
    a = [
        np.column_stack([0.4 * np.cos(w * tt), 0.3 * np.sin(w * tt), np.ones_like(tt)]),
        np.column_stack([np.sin(w * tt), np.full_like(tt, 0.2), np.full_like(tt, 0.6)]),
    ]
    for j in range(2):
        p[:, j, 3:] = a[j] / np.linalg.norm(a[j], axis=1, keepdims=True)
    return p


def test_two_moving_magnets_time_lag_found():
    """A lag between the readings and the reference poses of two moving
    magnets: each magnet's pose is interpolated along its own track."""
    rig = two_magnet_rig()
    t = np.arange(1200) / 100.0
    lag_s = 0.02
    clean = magpylib_fields(rig, _moving_pair(t - lag_s)) + np.array([10.0, -20.0, -35.0])
    b = clean + np.random.default_rng(5).normal(0.0, SIGMA_UT, clean.shape)
    rec = magrs.Recording(rig=rig, t=t, B=b, pose=_moving_pair(t))
    rep = diagnose(rec, max_groups=400).to_json()
    fitted = {e["name"]: e["params"] for e in rep["effects"]}
    assert "time_lag" in fitted, list(fitted)
    assert abs(fitted["time_lag"]["lag_s"] - lag_s) < 5e-4
    assert rep["after"]["chi2_per_dof"] <= 1.3 and not rep["unexplained"]["significant"]


def test_two_magnets_faulty_axis_found():
    """The discrete detectors run on the summed nominal field: a sign-flipped axis is found by name."""
    rig = two_magnet_rig()
    rng = np.random.default_rng(8)
    g, rep = 40, 15
    poses = draw_poses(rig, g, rng)
    clean = magpylib_fields(rig, poses) + np.array([12.0, -3.0, -45.0])
    clean[:, 7, 1] *= -1.0
    config = np.repeat(np.arange(g), rep)
    b = np.clip(clean[config] + rng.normal(0.0, SIGMA_UT, (g * rep, rig.n_sensors, 3)), -800.0, 800.0)
    rec = magrs.Recording(rig=rig, t=np.arange(g * rep) * 0.01, B=b, pose=poses[config], config=config)
    rep_ = diagnose(rec).to_json()
    faults = [e for e in rep_["effects"] if e["name"] == "faulty_sensor"]
    assert [(f["params"]["sensor"], f["params"]["axis"], f["params"]["kind"]) for f in faults] == [(7, 1, "sign_flip")]
    assert rep_["after"]["chi2_per_dof"] <= 1.3 and not rep_["unexplained"]["significant"]
