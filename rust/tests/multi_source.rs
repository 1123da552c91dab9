//! A forward model of K magnets (`more_magnets`): its source part is the sum
//! of the K single-magnet models' source parts (with the terms that act per
//! source: soft-iron image, local iron, sensor positions, array pose, time
//! lag and skew), and the sensor-response terms act once on the sum.

use magrs_core::geometry::PoseState;
use magrs_core::physics::model::{ForwardModel, MAGNET_DEPENDENT};
use magrs_core::solve::calibrate::{calibrate, CalibrationData, CalibrationProblem};
use magrs_core::solve::solver::LmOptions;
use nalgebra::Vector3;
use serde_json::{json, Value};

const K0: f64 = 2.53e8;
const K1: f64 = 1.4e8;

fn sensors() -> Vec<[f64; 3]> {
    let mut s = Vec::new();
    for iy in 0..5 {
        for ix in 0..5 {
            s.push([-80.0 + 40.0 * ix as f64, -80.0 + 40.0 * iy as f64, 0.0]);
        }
    }
    s
}

fn ring(model: &str, k: f64) -> Value {
    json!({"model": model, "shape": "ring", "inner_radius_mm": 5.0, "outer_radius_mm": 10.0,
           "length_mm": 10.0, "strength_uT_mm3": k})
}

/// A spec of magnet sources `sources` (the first is `source`) and `effects`.
fn spec(sources: &[Value], effects: &Value) -> Value {
    let mut s = json!({"sensor_positions_mm": sensors(), "source": sources[0], "effects": effects});
    if sources.len() > 1 {
        s["more_magnets"] = Value::from(sources[1..].to_vec());
    }
    s
}

fn model(sources: &[Value], effects: &Value) -> ForwardModel {
    ForwardModel::from_json(&spec(sources, effects).to_string()).unwrap()
}

fn pose(x: f64, y: f64, z: f64, u: [f64; 3]) -> PoseState {
    PoseState {
        position: Vector3::new(x, y, z),
        axis: Vector3::from(u).normalize(),
        strength: 1.0,
        background: Vector3::zeros(),
    }
}

/// Two magnets moving along their own paths, T frames (frame-major T·2 poses).
fn two_tracks(t_frames: usize) -> (Vec<PoseState>, Vec<PoseState>, Vec<f64>) {
    let mut a = Vec::new();
    let mut b = Vec::new();
    for k in 0..t_frames {
        let s = k as f64;
        a.push(pose(-40.0 + 3.0 * s, 20.0, 80.0 + s, [0.2 + 0.05 * s, 0.1, 1.0]));
        b.push(pose(50.0, -30.0 + 2.0 * s, 110.0, [1.0, 0.3 * s, 0.4]));
    }
    let t = (0..t_frames).map(|k| 0.01 * k as f64).collect();
    (a, b, t)
}

fn interleave(tracks: &[&[PoseState]]) -> Vec<PoseState> {
    let t = tracks[0].len();
    (0..t).flat_map(|k| tracks.iter().map(move |tr| tr[k])).collect()
}

fn max_diff(a: &[Vector3<f64>], b: &[Vector3<f64>]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).amax()).fold(0.0, f64::max)
}

fn max_abs(a: &[Vector3<f64>]) -> f64 {
    a.iter().map(|x| x.amax()).fold(0.0, f64::max)
}

/// The terms acting on the source part that a K-magnet model takes.
fn source_terms() -> Value {
    let delta: Vec<[f64; 3]> = (0..25)
        .map(|i| [0.1 * (i % 3) as f64, -0.2, 0.05 * (i % 5) as f64])
        .collect();
    let skew: Vec<f64> = (0..25).map(|i| 1e-4 * i as f64).collect();
    json!([
        {"name": "soft_iron_image", "params": {"plane_z_mm": -12.0, "strength": 0.4}},
        {"name": "local_iron", "params": {"position_mm": [30.0, -60.0, -8.0], "chi_volume_mm3": 400.0}},
        {"name": "sensor_position", "params": {"delta_mm": delta}},
        {"name": "array_pose", "params": {"rotation_deg": [1.0, -2.0, 3.0], "translation_mm": [2.0, -1.0, 0.5]}},
        {"name": "time_lag", "params": {"lag_s": 0.013}},
        {"name": "sensor_time_skew", "params": {"skew_s": skew}},
    ])
}

#[test]
fn source_part_of_two_magnets_is_the_sum_of_each_alone() {
    let (a, b, t) = two_tracks(8);
    let both = interleave(&[&a, &b]);
    for effects in [json!([]), source_terms()] {
        for m1 in ["dipole", "exact"] {
            let mk = model(&[ring("dipole", K0), ring(m1, K1)], &effects);
            assert_eq!(mk.n_magnets(), 2);
            let sum = mk.source_fields(&both, &t).unwrap();
            let f0 = model(&[ring("dipole", K0)], &effects).source_fields(&a, &t).unwrap();
            let f1 = model(&[ring(m1, K1)], &effects).source_fields(&b, &t).unwrap();
            let expect: Vec<Vector3<f64>> = f0.iter().zip(&f1).map(|(x, y)| x + y).collect();
            let scale = max_abs(&expect);
            assert!(scale > 1.0, "fields too small to test: {scale}");
            let d = max_diff(&sum, &expect);
            assert!(d <= 1e-12 * scale, "{m1} {effects}: sum differs by {d} (scale {scale})");
            // the magnet-1 field is really there: the sum is not magnet 0 alone
            assert!(max_diff(&sum, &f0) > 1e-3 * scale);
        }
    }
}

#[test]
fn response_acts_once_on_the_summed_field() {
    let (a, b, t) = two_tracks(5);
    let both = interleave(&[&a, &b]);
    let gains: Vec<[f64; 3]> = (0..25).map(|i| [1.0 + 0.01 * (i % 4) as f64, 0.97, 1.02]).collect();
    let offsets: Vec<[f64; 3]> = (0..25).map(|i| [0.5 * (i % 3) as f64, -1.0, 2.0]).collect();
    let response = json!([
        {"name": "sensor_gain", "params": {"gain": gains}},
        {"name": "sensor_orientation", "params": {"sensor": 7, "rotation_deg": [0.0, 0.0, 90.0]}},
    ]);
    let mut env = response.as_array().unwrap().clone();
    env.push(json!({"name": "background_field", "params": {"field_uT": [18.0, -4.0, -42.0]}}));
    env.push(json!({"name": "field_gradient", "params": {"components_uT_per_mm": [0.01, -0.02, 0.005, 0.0, 0.003]}}));
    env.push(json!({"name": "sensor_offset", "params": {"offset_uT": offsets}}));
    let env = Value::from(env);
    let pk = model(&[ring("dipole", K0), ring("dipole", K1)], &env)
        .predict(&both, &t)
        .unwrap();
    // magnet 0 with the environment and the response, plus magnet 1 through the response alone
    let p0 = model(&[ring("dipole", K0)], &env).predict(&a, &t).unwrap();
    let p1 = model(&[ring("dipole", K1)], &response).predict(&b, &t).unwrap();
    let expect: Vec<Vector3<f64>> = p0.iter().zip(&p1).map(|(x, y)| x + y).collect();
    let d = max_diff(&pk, &expect);
    assert!(d <= 1e-12 * max_abs(&expect), "differs by {d}");
}

#[test]
fn one_sensor_update_matches_the_full_evaluation() {
    let (a, b, t) = two_tracks(6);
    let both = interleave(&[&a, &b]);
    let mk = model(&[ring("dipole", K0), ring("dipole", K1)], &source_terms());
    let full = mk.source_fields(&both, &t).unwrap();
    let mut fields = vec![Vector3::zeros(); full.len()];
    for i in 0..25 {
        mk.update_source_sensor(&both, &t, i, &mut fields).unwrap();
    }
    assert_eq!(max_diff(&fields, &full), 0.0);
}

#[test]
fn magnet_dependent_terms_and_pose_shapes_are_refused() {
    for name in MAGNET_DEPENDENT {
        let params = match name {
            "moment_scale" => json!({"scale": 1.1}),
            "finite_magnet_size" => {
                json!({"shape": "ring", "inner_radius_mm": 5.0, "outer_radius_mm": 10.0, "length_mm": 10.0})
            }
            "magnetization_tilt" => json!({"tilt_deg": 1.0, "axis": [1.0, 0.0, 0.0]}),
            _ => json!({"offset_mm": [0.0, 0.0, 3.0]}),
        };
        let effects = json!([{ "name": name, "params": params }]);
        let err = ForwardModel::from_json(&spec(&[ring("dipole", K0), ring("dipole", K1)], &effects).to_string())
            .unwrap_err()
            .to_string();
        assert!(err.contains(name) && err.contains("2 magnets"), "{name}: {err}");
    }
    let mk = model(&[ring("dipole", K0), ring("dipole", K1)], &json!([]));
    let (a, _, t) = two_tracks(4);
    let err = mk.predict(&a, &t).unwrap_err().to_string();
    assert!(err.contains('t'), "{err}");
    let bad = json!({"model": "dipole", "shape": "ring", "strength_uT_mm3": -1.0});
    let err = ForwardModel::from_json(&spec(&[ring("dipole", K0), bad], &json!([])).to_string())
        .unwrap_err()
        .to_string();
    assert!(err.contains("more_magnets") && err.contains("magnet 1"), "{err}");
}

#[test]
fn one_magnet_spec_is_unchanged() {
    let (a, _, t) = two_tracks(5);
    let s = spec(&[ring("exact", K0)], &source_terms());
    let mut with_empty = s.clone();
    with_empty["more_magnets"] = json!([]);
    let p = ForwardModel::from_json(&s.to_string())
        .unwrap()
        .predict(&a, &t)
        .unwrap();
    let q = ForwardModel::from_json(&with_empty.to_string())
        .unwrap()
        .predict(&a, &t)
        .unwrap();
    assert_eq!(p, q);
    let parsed: magrs_core::physics::model::ModelSpec = serde_json::from_value(s).unwrap();
    assert!(!serde_json::to_string(&parsed).unwrap().contains("more_magnets"));
}

#[test]
fn calibrate_recovers_background_and_gains_with_two_magnets() {
    let gains: Vec<[f64; 3]> = (0..25).map(|i| [1.0 + 0.01 * (i % 5) as f64, 0.98, 1.02]).collect();
    let truth = spec(
        &[ring("dipole", K0), ring("dipole", K1)],
        &json!([
            {"name": "background_field", "params": {"field_uT": [18.0, -4.0, -42.0]}},
            {"name": "sensor_gain", "params": {"gain": gains}},
        ]),
    );
    let m = ForwardModel::from_json(&truth.to_string()).unwrap();
    let (a, b, t) = two_tracks(30);
    let both = interleave(&[&a, &b]);
    let measured = m.predict(&both, &t).unwrap();
    let data = CalibrationData {
        weights: vec![Vector3::repeat(1.0 / 0.3); measured.len()],
        poses: both,
        t,
        measured,
        orientations: None,
    };
    let mut start = truth.clone();
    start["effects"][0]["params"]["field_uT"] = json!([0.0, 0.0, 0.0]);
    start["effects"][1]["params"]["gain"] = json!(vec![[1.0, 1.0, 1.0]; 25]);
    let mut paths: Vec<String> = (0..3).map(|a| format!("/effects/0/params/field_uT/{a}")).collect();
    for i in 0..25 {
        for a in 0..3 {
            paths.push(format!("/effects/1/params/gain/{i}/{a}"));
        }
    }
    let steps = paths
        .iter()
        .map(|p| if p.contains("gain") { 1e-6 } else { 1e-3 })
        .collect();
    let pb = CalibrationProblem::new(&start.to_string(), paths, steps, &data).unwrap();
    let res = calibrate(&pb, &LmOptions::default());
    assert!(res.chi2 < 1e-6, "chi2 {}", res.chi2);
    for (a, want) in [18.0, -4.0, -42.0].iter().enumerate() {
        assert!((res.theta[a] - want).abs() < 1e-4, "background {a}: {}", res.theta[a]);
    }
    assert!(
        (res.theta[3 + 3 * 4] - 1.04).abs() < 1e-6,
        "gain 4 x: {}",
        res.theta[15]
    );
}
