//! The analytic pose Jacobian of the composed forward model
//! ([`ForwardModel::predict_frame_jacobian`]) against central differences of
//! the model's own prediction, for every term of the effects catalogue (and
//! the spec's sensor orientations, a frame's reference orientation, every
//! magnet body), and the analytic and finite-difference solver paths against
//! each other on noiseless frames.

use std::collections::BTreeSet;

use magrs_core::geometry::{retract_pose, PoseState};
use magrs_core::physics::jacobian::SensorJacobian;
use magrs_core::physics::model::ForwardModel;
use magrs_core::physics::Effect;
use magrs_core::solve::localize::{localize_with_model_jacobian, ModelJacobian};
use magrs_core::solve::solver::LmOptions;
use nalgebra::{SVector, UnitQuaternion, Vector3};
use serde_json::{json, Value};

const K: f64 = 2.53e8;
const N: usize = 25;

fn sensors() -> Vec<[f64; 3]> {
    let mut s = Vec::new();
    for iy in 0..5 {
        for ix in 0..5 {
            s.push([-60.0 + 30.0 * ix as f64, -60.0 + 30.0 * iy as f64, 0.0]);
        }
    }
    s
}

/// A deterministic "random" value in [-1, 1] (no RNG crate needed).
fn wobble(i: usize, salt: f64) -> f64 {
    ((i as f64 + 1.0) * 12.9898 + salt * 78.233).sin()
}

fn per_sensor(salt: f64, scale: f64, offset: f64) -> Vec<[f64; 3]> {
    (0..N)
        .map(|i| {
            [
                offset + scale * wobble(3 * i, salt),
                offset + scale * wobble(3 * i + 1, salt),
                offset + scale * wobble(3 * i + 2, salt),
            ]
        })
        .collect()
}

fn spec(source: Value, effects: Value, orientations: bool) -> Value {
    let mut s = json!({
        "sensor_positions_mm": sensors(),
        "source": source,
        "effects": effects,
    });
    if orientations {
        let q: Vec<[f64; 4]> = (0..N)
            .map(|i| {
                let r = UnitQuaternion::from_scaled_axis(Vector3::new(
                    0.3 * wobble(i, 1.0),
                    0.3 * wobble(i, 2.0),
                    1.5 * wobble(i, 3.0),
                ));
                [r.w, r.i, r.j, r.k]
            })
            .collect();
        s["sensor_orientations"] = json!(q);
    }
    s
}

fn dipole() -> Value {
    json!({"model": "dipole", "shape": "ring", "inner_radius_mm": 3.0, "outer_radius_mm": 8.0,
           "length_mm": 6.0, "strength_uT_mm3": K})
}

fn body(model: &str, shape: &str) -> Value {
    json!({"name": "finite_magnet_size", "params": {"shape": shape, "inner_radius_mm": 3.0,
           "outer_radius_mm": 8.0, "length_mm": 6.0, "model": model}})
}

/// One case per term of the catalogue (some in several forms), and the
/// whole set at once.
fn cases() -> Vec<(String, Value)> {
    let e = |name: &str, params: Value| json!({"name": name, "params": params});
    let mut c = vec![
        (
            "background_field",
            e("background_field", json!({"field_uT": [18.0, -6.0, 41.0]})),
        ),
        (
            "field_gradient",
            e(
                "field_gradient",
                json!({"components_uT_per_mm": [0.02, -0.01, 0.005, 0.01, -0.02]}),
            ),
        ),
        (
            "sensor_offset",
            e("sensor_offset", json!({"offset_uT": per_sensor(1.0, 3.0, 0.0)})),
        ),
        (
            "sensor_gain",
            e("sensor_gain", json!({"gain": per_sensor(2.0, 0.03, 1.0)})),
        ),
        (
            "sensor_misalignment",
            e(
                "sensor_misalignment",
                json!({"rotation_deg": per_sensor(3.0, 2.0, 0.0)}),
            ),
        ),
        (
            "sensor_position",
            e("sensor_position", json!({"delta_mm": per_sensor(4.0, 0.5, 0.0)})),
        ),
        (
            "array_pose",
            e(
                "array_pose",
                json!({"rotation_deg": [2.0, -3.0, 10.0], "translation_mm": [1.5, -2.0, 0.7]}),
            ),
        ),
        ("moment_scale", e("moment_scale", json!({"scale": 0.97}))),
        ("finite_magnet_size", body("exact", "ring")),
        (
            "magnetization_tilt",
            e("magnetization_tilt", json!({"tilt_deg": 4.0, "axis": [0.3, 1.0, 0.0]})),
        ),
        (
            "marker_offset",
            e("marker_offset", json!({"offset_mm": [1.0, -2.0, 5.0]})),
        ),
        (
            "soft_iron_image",
            e("soft_iron_image", json!({"plane_z_mm": -6.0, "strength": 0.6})),
        ),
        // every component of sensors 3 and 7 clipped (their fields are far larger)
        (
            "saturation",
            e("saturation", json!({"range_uT": 1.0, "sensors": [3, 7]})),
        ),
        (
            "faulty_sensor",
            e(
                "faulty_sensor",
                json!({"sensor": 2, "axis": 1, "kind": "stuck", "value_uT": 5.0}),
            ),
        ),
        ("time_lag", e("time_lag", json!({"lag_s": 0.02}))),
        (
            "offset_drift",
            e("offset_drift", json!({"rate_uT_per_s": [0.1, -0.2, 0.3]})),
        ),
        (
            "sensor_orientation",
            e(
                "sensor_orientation",
                json!({"sensor": 4, "rotation_deg": [3.0, -5.0, 20.0]}),
            ),
        ),
        (
            "local_iron",
            e(
                "local_iron",
                json!({"position_mm": [20.0, 35.0, 15.0], "chi_volume_mm3": 800.0}),
            ),
        ),
        (
            "sensor_time_skew",
            e("sensor_time_skew", json!({"skew_s": vec![0.001; N]})),
        ),
    ]
    .into_iter()
    .map(|(n, v)| (n.to_string(), json!([v])))
    .collect::<Vec<_>>();
    let more = [
        ("cylinder (exact)", json!([body("exact", "cylinder")])),
        ("sphere (exact)", json!([body("exact", "sphere")])),
        ("ring (octupole)", json!([body("octupole", "ring")])),
        (
            "misalignment matrix",
            json!([e(
                "sensor_misalignment",
                json!({"matrix": vec![[[1.01, 0.02, -0.01], [0.0, 0.98, 0.03], [0.01, -0.02, 1.0]]; N]})
            )]),
        ),
        (
            "tilt rotation vector",
            json!([e("magnetization_tilt", json!({"rotation_deg": [2.0, -3.0, 1.0]}))]),
        ),
        (
            "faults dead, sign flip, swap",
            json!([
                e("faulty_sensor", json!({"sensor": 5, "axis": 0, "kind": "dead"})),
                e("faulty_sensor", json!({"sensor": 6, "axis": 2, "kind": "sign_flip"})),
                e(
                    "faulty_sensor",
                    json!({"sensor": 8, "axis": 0, "kind": "swap", "with_axis": 2})
                ),
            ]),
        ),
        (
            "image of a ring body with iron and a marker",
            json!([
                body("exact", "ring"),
                e("soft_iron_image", json!({"plane_z_mm": -6.0, "strength": 0.5})),
                e(
                    "local_iron",
                    json!({"position_mm": [-25.0, 10.0, 20.0], "chi_volume_mm3": 500.0})
                ),
                e("marker_offset", json!({"offset_mm": [0.5, 1.0, -4.0]})),
                e("magnetization_tilt", json!({"rotation_deg": [1.0, 2.0, 0.0]})),
            ]),
        ),
    ];
    c.extend(more.into_iter().map(|(n, v)| (n.to_string(), v)));
    let all: Vec<Value> = c
        .iter()
        .filter(|(n, _)| Effect::NAMES.contains(&n.as_str()) && n != "finite_magnet_size" && n != "saturation")
        .map(|(_, v)| v[0].clone())
        .chain([body("exact", "ring")])
        .collect();
    c.push(("every term".into(), Value::Array(all)));
    c
}

fn pose(x: f64, y: f64, z: f64, u: [f64; 3]) -> PoseState {
    PoseState {
        position: Vector3::new(x, y, z),
        axis: Vector3::from(u).normalize(),
        strength: K,
        background: Vector3::zeros(),
    }
}

fn poses() -> Vec<PoseState> {
    vec![
        pose(10.0, -20.0, 70.0, [0.3, 0.2, 0.9]),
        pose(-30.0, 25.0, 55.0, [1.0, 0.0, 0.0]),
        pose(5.0, 3.0, 90.0, [0.1, -0.6, -0.8]),
    ]
}

fn reference_orientation(x: &PoseState) -> UnitQuaternion<f64> {
    // a body orientation whose axis is near (not at) the pose's axis: the
    // shortest arc from it to the axis is then exercised
    let tilt = UnitQuaternion::from_scaled_axis(Vector3::new(0.02, -0.03, 0.7));
    let to_axis = UnitQuaternion::rotation_between(&Vector3::z(), &x.axis).unwrap_or_else(UnitQuaternion::identity);
    to_axis * tilt
}

/// Central differences of the model's readings in the 5 tangent coordinates.
fn central(m: &ForwardModel, x: &PoseState, r0: Option<&UnitQuaternion<f64>>) -> Vec<SensorJacobian> {
    let n = m.n_sensors();
    let mut jac = vec![SensorJacobian::zeros(); n];
    let (mut bp, mut bm) = (vec![Vector3::zeros(); n], vec![Vector3::zeros(); n]);
    for c in 0..5 {
        let h = if c < 3 { 1e-3 } else { 1e-5 };
        let mut d = SVector::<f64, 5>::zeros();
        d[c] = h;
        let xp = retract_pose(x, &d);
        let xm = retract_pose(x, &(-d));
        m.predict_frame_oriented(&xp.position, &xp.axis, r0, 0.3, 0.0, &mut bp);
        m.predict_frame_oriented(&xm.position, &xm.axis, r0, 0.3, 0.0, &mut bm);
        for i in 0..n {
            jac[i].set_column(c, &((bp[i] - bm[i]) / (2.0 * h)));
        }
    }
    jac
}

fn check(name: &str, m: &ForwardModel, x: &PoseState, r0: Option<&UnitQuaternion<f64>>) {
    let n = m.n_sensors();
    let (mut out, mut jac) = (vec![Vector3::zeros(); n], vec![SensorJacobian::zeros(); n]);
    m.predict_frame_jacobian(&x.position, &x.axis, r0, 0.3, 0.0, &mut out, &mut jac);
    let mut want = vec![Vector3::zeros(); n];
    m.predict_frame_oriented(&x.position, &x.axis, r0, 0.3, 0.0, &mut want);
    let fd = central(m, x, r0);
    let scale = jac.iter().map(|j| j.amax()).fold(0.0, f64::max);
    assert!(scale > 1.0, "{name}: a Jacobian of size {scale}");
    for i in 0..n {
        let db = (out[i] - want[i]).amax();
        assert!(
            db <= 1e-9 * want[i].amax().max(1.0),
            "{name}: sensor {i} reads {} vs {}",
            out[i],
            want[i]
        );
        for c in 0..5 {
            // position columns (uT/mm) and rotation columns (uT/rad) each to
            // their own scale: relative 1e-6 of the frame's largest entry
            let col_scale = jac.iter().map(|j| j.column(c).amax()).fold(0.0, f64::max);
            for a in 0..3 {
                let (got, exp) = (jac[i][(a, c)], fd[i][(a, c)]);
                assert!(
                    (got - exp).abs() <= 1e-6 * col_scale + 1e-9,
                    "{name}: sensor {i} axis {a} coordinate {c}: analytic {got}, central difference {exp} (scale {col_scale})"
                );
            }
        }
    }
}

#[test]
fn analytic_pose_jacobian_matches_central_differences_for_every_term() {
    let mut covered = BTreeSet::new();
    for (name, effects) in cases() {
        for e in effects.as_array().unwrap() {
            covered.insert(e["name"].as_str().unwrap().to_string());
        }
        for orient in [false, true] {
            let m = ForwardModel::from_json(&spec(dipole(), effects.clone(), orient).to_string())
                .unwrap_or_else(|e| panic!("{name}: {e}"));
            for x in poses() {
                check(&name, &m, &x, None);
                let r0 = reference_orientation(&x);
                check(&format!("{name} (reference orientation)"), &m, &x, Some(&r0));
            }
        }
    }
    let names: BTreeSet<String> = Effect::NAMES.iter().map(|s| s.to_string()).collect();
    assert_eq!(covered, names, "every catalogue term has a case");
}

#[test]
fn saturation_zeroes_exactly_the_clipped_rows() {
    let effects = json!([{"name": "saturation", "params": {"range_uT": 1.0, "sensors": [3, 7]}}]);
    let m = ForwardModel::from_json(&spec(dipole(), effects, false).to_string()).unwrap();
    let x = poses()[0];
    let (mut out, mut jac) = (vec![Vector3::zeros(); N], vec![SensorJacobian::zeros(); N]);
    m.predict_frame_jacobian(&x.position, &x.axis, None, 0.0, 0.0, &mut out, &mut jac);
    for i in 0..N {
        let clipped = i == 3 || i == 7;
        assert_eq!(jac[i].amax() == 0.0, clipped, "sensor {i}");
        assert_eq!(out[i].amax() == 1.0, clipped, "sensor {i}");
    }
}

/// Noiseless frames of a model with many terms, solved from a perturbed start
/// with the analytic and the finite-difference Jacobian: the same poses.
fn same_poses(source: Value, effects: Value) {
    let m = ForwardModel::from_json(&spec(source, effects, true).to_string()).unwrap();
    let truth = poses();
    let t = vec![0.0, 0.005, 0.01];
    let b = m.predict(&truth, &t).unwrap();
    let w = vec![Vector3::repeat(1.0 / 0.3); b.len()];
    let init: Vec<PoseState> = truth
        .iter()
        .map(|x| {
            let mut y = *x;
            y.position += Vector3::new(1.5, -2.0, 1.0);
            y.axis = (y.axis + Vector3::new(0.05, -0.04, 0.02)).normalize();
            y
        })
        .collect();
    let lm = LmOptions::default();
    let a = localize_with_model_jacobian(&m, &b, &w, &init, &t, &lm, ModelJacobian::Analytic).unwrap();
    let f = localize_with_model_jacobian(&m, &b, &w, &init, &t, &lm, ModelJacobian::FiniteDifference).unwrap();
    for k in 0..truth.len() {
        assert!(
            a[k].converged() && f[k].converged(),
            "frame {k}: {:?} {:?}",
            a[k].termination,
            f[k].termination
        );
        let dp = (a[k].state.position - f[k].state.position).norm();
        let du = (a[k].state.axis - f[k].state.axis).norm();
        assert!(
            dp <= 1e-6,
            "frame {k}: analytic and finite-difference poses {dp} mm apart"
        );
        assert!(du <= 1e-8, "frame {k}: axes {du} apart");
        assert!(
            (a[k].state.position - truth[k].position).norm() <= 1e-6,
            "frame {k}: off the truth"
        );
        assert!(
            a[k].iterations <= f[k].iterations + 2,
            "frame {k}: {} vs {} iterations",
            a[k].iterations,
            f[k].iterations
        );
    }
}

#[test]
fn analytic_and_finite_difference_solvers_agree_on_noiseless_frames() {
    let e = |name: &str, params: Value| json!({"name": name, "params": params});
    let calibrated = json!([
        e("background_field", json!({"field_uT": [18.0, -6.0, 41.0]})),
        e("sensor_offset", json!({"offset_uT": per_sensor(1.0, 3.0, 0.0)})),
        e("sensor_gain", json!({"gain": per_sensor(2.0, 0.03, 1.0)})),
        e("moment_scale", json!({"scale": 0.97})),
        e(
            "array_pose",
            json!({"rotation_deg": [2.0, -3.0, 10.0], "translation_mm": [1.5, -2.0, 0.7]})
        ),
        e("marker_offset", json!({"offset_mm": [1.0, -2.0, 5.0]})),
        e("soft_iron_image", json!({"plane_z_mm": -6.0, "strength": 0.4})),
        e("magnetization_tilt", json!({"tilt_deg": 3.0, "axis": [1.0, 0.0, 0.0]})),
    ]);
    same_poses(dipole(), calibrated.clone());
    let mut ring = calibrated.as_array().unwrap().clone();
    ring.push(body("exact", "ring"));
    same_poses(dipole(), Value::Array(ring));
}
