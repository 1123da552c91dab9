import json

import numpy as np
import pytest

import magrs
from conftest import random_poses
from magrs.physics import effects as fx


def test_every_catalogue_name_of_the_format_is_a_term():
    names = {
        "background_field", "field_gradient", "sensor_offset", "sensor_gain", "sensor_misalignment",
        "sensor_position", "array_pose", "moment_scale", "finite_magnet_size", "magnetization_tilt",
        "marker_offset", "soft_iron_image", "saturation", "faulty_sensor", "time_lag", "offset_drift",
        "sensor_orientation", "local_iron", "sensor_time_skew",
    }  # fmt: skip
    assert set(fx.CATALOGUE) == names


@pytest.mark.parametrize("name", sorted(fx.CATALOGUE))
def test_each_drawn_effect_round_trips_and_changes_the_readings(rig, name):
    e = fx.draw_effect(name, rig, seed=3)
    back = fx.from_dict(json.loads(json.dumps(e.to_dict())))
    assert back.to_dict() == e.to_dict()
    poses = random_poses(40, 1, rig)
    poses[:, 2] = np.linspace(60, 80, 40)  # near field, so saturation and finite size show
    t = np.arange(40) / 50.0
    poses[:, 0] = np.linspace(-60, 60, 40)  # moving, so a time lag shows
    base = magrs.simulate(rig, poses, t=t)
    b = magrs.simulate(rig, poses, effects=[e], t=t)
    assert b.shape == base.shape
    assert np.max(np.abs(b - base)) > 0.05, f"{name} left the readings unchanged"


def test_effects_compose_and_match_their_closed_forms(rig):
    poses = random_poses(10, 2, rig)
    base = magrs.simulate(rig, poses)
    bg = fx.BackgroundField([18.0, -4.0, -42.0])
    gain = fx.SensorGain(np.full((25, 3), 1.1))
    b = magrs.simulate(rig, poses, effects=[bg, gain])
    # response acts on the total field: gain (source + background)
    np.testing.assert_allclose(b, 1.1 * (base + np.array([18.0, -4.0, -42.0])), rtol=1e-12, atol=1e-9)
    sat = fx.Saturation(100.0, sensors=[0, 1])
    b = magrs.simulate(rig, poses, effects=[sat])
    assert np.abs(b[:, :2]).max() <= 100.0
    np.testing.assert_array_equal(b[:, 2:], base[:, 2:])


def test_exact_model_equals_finite_size_effect_on_the_dipole(rig):
    poses = random_poses(5, 4, rig)
    a = magrs.simulate(rig, poses, model="exact")
    b = magrs.simulate(rig, poses, effects=[fx.FiniteMagnetSize.of(rig)])
    np.testing.assert_allclose(a, b, rtol=1e-12)


def test_random_effects_are_reproducible_and_respect_the_pool(rig):
    a = [e.to_dict() for e in fx.random_effects(rig, 11)]
    b = [e.to_dict() for e in fx.random_effects(rig, 11)]
    assert a == b and 1 <= len(a) <= 4
    c = fx.random_effects(rig, 5, names=["sensor_gain", "background_field"], n_effects=2)
    assert {e.name for e in c} == {"sensor_gain", "background_field"}
    static = {e.name for s in range(40) for e in fx.random_effects(rig, s)}
    assert not static & {"time_lag", "offset_drift"}


def test_noise_model_options(rig):
    poses = np.tile([0.0, 0.0, 100.0, 0, 0, 1], (2000, 1))
    clean = magrs.simulate(rig, poses)
    sig = np.linspace(0.1, 2.0, 25)
    d = magrs.simulate(rig, poses, noise=sig, seed=1) - clean
    np.testing.assert_allclose(d.std(axis=(0, 2)), sig, rtol=0.05)
    q = magrs.simulate(rig, poses[:3], noise=True, quantize=True, seed=2)
    counts = q / rig.sensor.lsb_uT
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)
    near = magrs.simulate(rig, [0.0, 0.0, 60.0, 0, 0, 1], clip=True)
    assert np.abs(near).max() == rig.sensor.range_uT


def test_bad_effects_are_clear_errors(rig):
    pose = [0.0, 0.0, 100.0, 0, 0, 1]
    with pytest.raises(magrs.MagrsError, match=r"sensor_gain\.gain: expected 25 sensors"):
        magrs.simulate(rig, pose, effects=[fx.SensorGain(np.ones((3, 3)))])
    with pytest.raises(magrs.MagrsError, match="traceless"):
        magrs.simulate(rig, pose, effects=[fx.FieldGradient(np.eye(3))])
    with pytest.raises(magrs.MagrsError, match="t: frame times are needed by time_lag"):
        magrs.simulate(rig, pose, effects=[fx.TimeLag(0.01)])
    with pytest.raises(magrs.MagrsError, match="unknown name"):
        fx.from_dict({"name": "flux_capacitor", "params": {}})
    with pytest.raises(magrs.MagrsError, match="kind"):
        magrs.simulate(rig, pose, effects=[fx.FaultySensor(1, 0, "melted")])
    with pytest.raises(magrs.MagrsError, match="more than once"):
        magrs.simulate(rig, pose, effects=[fx.MomentScale(1.1), fx.MomentScale(0.9)])


CANDIDATES = sorted(n for n, c in fx.CATALOGUE.items() if c.start_params(magrs.Rig.default()) is not None)


def test_the_catalogue_says_which_effects_the_diagnosis_fits(rig):
    # discrete terms have detectors of their own; everything else is a candidate (finite size: the ring has a body)
    assert set(fx.CATALOGUE) - set(CANDIDATES) == {"saturation", "faulty_sensor", "sensor_orientation"}
    assert fx.FiniteMagnetSize.start_params(rig, nominal="exact") is None  # nothing left out by an exact nominal
    assert {n for n, c in fx.CATALOGUE.items() if c.needs_reference} == {
        "array_pose",
        "marker_offset",
        "magnetization_tilt",
        "time_lag",
        "sensor_time_skew",
    }
    assert {n for n, c in fx.CATALOGUE.items() if c.dynamic_only()} == {"time_lag", "offset_drift", "sensor_time_skew"}
    for name, c in fx.CATALOGUE.items():
        for other in c.confounded_with + tuple(n for cheap in c.simpler for n in cheap):
            assert other in fx.CATALOGUE and other != name


@pytest.mark.parametrize("name", CANDIDATES)
def test_each_candidate_starts_neutral_with_its_free_parameters_in_its_params(rig, name):
    import magrs._core as core

    cls = fx.CATALOGUE[name]
    start = cls.start_params(rig)
    free = cls.free(rig)
    assert len(free) == sum(len(p.paths(rig.n_sensors)) for p in cls.fit)
    for path, step in free:
        node = start
        for key in path.split("/"):
            node = node[int(key)] if isinstance(node, list) else node[key]
        assert isinstance(node, float) and step > 0
    poses = random_poses(20, 7, rig)
    t = np.arange(20) / 50.0
    spec = fx.model_spec(rig)
    nominal = core.simulate_model(json.dumps(spec), poses, t)
    spec["effects"] = [{"name": name, "params": start}]
    b = core.simulate_model(json.dumps(spec), poses, t)
    if name in ("finite_magnet_size", "soft_iron_image"):  # the body itself; a weak plane (zero has no slope)
        assert 0 < np.max(np.abs(b - nominal)) < 0.2 * np.max(np.abs(nominal))
    else:
        np.testing.assert_allclose(b, nominal, rtol=1e-12, atol=1e-9)
    assert cls.implausible(start) is None
    json.dumps(cls.report(start))


def test_fitted_parameters_are_reported_and_judged_by_their_class(rig):
    n = rig.n_sensors
    m = fx.SensorMisalignment.report({"rotation_deg": [[0.0, 0.0, 90.0]] * n})["matrix"]
    np.testing.assert_allclose(m[0], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    g = np.asarray(fx.FieldGradient.report({"components_uT_per_mm": [0.1, 0.2, 0.3, 0.4, 0.5]})["gradient_uT_per_mm"])
    assert np.trace(g) == pytest.approx(0.0) and np.allclose(g, g.T)
    tilt = fx.MagnetizationTilt.report({"rotation_deg": [3.0, 4.0, 0.0]})
    assert tilt["tilt_deg"] == pytest.approx(5.0) and np.allclose(tilt["axis"], [0.6, 0.8, 0.0])
    assert fx.BackgroundField.implausible({"field_uT": [2000.0, 0.0, 0.0]})
    assert fx.SensorGain.implausible({"gain": [[1.0, 1.0, 3.0]] * n})
    assert fx.SoftIronImage.implausible({"plane_z_mm": 5.0, "strength": 0.5})
    assert fx.TimeLag.implausible({"lag_s": 0.01}) is None
    swap = {"sensor": 4, "axis": 0, "kind": "swap", "with_axis": 2}
    assert fx.FaultySensor.masked_axes(swap) == [(4, 0), (4, 2)]
    assert fx.SensorGain.param_errors({"gain": [[1.01] * 3] * n}, {"gain": [[1.0] * 3] * n})["sensor_gain"] == (
        pytest.approx(0.01)
    )
