//! Criterion benches of the core: dipole field, one warm-started LM solve,
//! a cold multi-start solve, and one warm solve with a calibrated model
//! (background, offsets, gains, strength scale: the terms `magrs diagnose`
//! fits) with the analytic and with the finite-difference pose Jacobian, and
//! the composed model's frame prediction with and without its Jacobian. Run
//! with `cargo bench -p magrs-core --bench core`.

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use magrs_core::geometry::PoseState;
use magrs_core::physics::fields::{dipole_field, Dipole};
use magrs_core::physics::jacobian::SensorJacobian;
use magrs_core::physics::model::ForwardModel;
use magrs_core::solve::localize::PoseProblem;
use magrs_core::solve::localize::{
    frame_weights, localize_cold, localize_from, localize_with_model_opts, Frame, LocalizeOptions, ModelJacobian,
    ModelLocalizeOptions,
};
use magrs_core::solve::solver::Problem;
use nalgebra::{Const, SMatrix, SVector, Vector3};
use serde_json::json;

fn rig() -> Vec<Vector3<f64>> {
    let mut s = Vec::new();
    for iy in 0..5 {
        for ix in 0..5 {
            s.push(Vector3::new(-80.0 + 40.0 * ix as f64, -80.0 + 40.0 * iy as f64, 0.0));
        }
    }
    s
}

fn benches(c: &mut Criterion) {
    let sensors = rig();
    let opts = LocalizeOptions::default();
    let truth = PoseState {
        position: Vector3::new(12.0, -23.0, 95.0),
        axis: Vector3::new(0.3, 0.4, 0.866).normalize(),
        strength: opts.strength,
        background: Vector3::zeros(),
    };
    let readings: Vec<_> = sensors
        .iter()
        .map(|s| dipole_field(&(s - truth.position), &truth.axis, truth.strength))
        .collect();
    let mut weights = vec![Vector3::zeros(); sensors.len()];
    let used = frame_weights(&readings, f64::INFINITY, &mut weights);
    let frame = Frame::new(&sensors, &readings, &weights);
    c.bench_function("dipole_field_25_sensors", |b| {
        b.iter(|| {
            let mut acc = Vector3::zeros();
            for s in &sensors {
                acc += dipole_field(black_box(&(s - truth.position)), &truth.axis, truth.strength);
            }
            acc
        })
    });
    let mut start = truth;
    start.position += Vector3::new(1.5, -1.0, 2.0);
    start.axis = (start.axis + Vector3::new(0.03, -0.02, 0.0)).normalize();
    let problem = PoseProblem::new(&Dipole, &frame, opts.unknowns);
    c.bench_function("linearize_25_sensors", |b| {
        b.iter(|| {
            let mut jtj = SMatrix::<f64, 5, 5>::zeros();
            let mut jtr = SVector::<f64, 5>::zeros();
            Problem::<Const<5>>::linearize(&problem, black_box(&start), &mut jtj, &mut jtr)
        })
    });
    c.bench_function("lm_warm_start", |b| {
        b.iter(|| localize_from(&Dipole, &frame, black_box(start), &opts, used))
    });
    let mut seeds = Vec::new();
    c.bench_function("lm_cold_multistart", |b| {
        b.iter(|| localize_cold(&Dipole, black_box(&frame), &opts, used, &mut seeds))
    });
}

/// The calibrated model of the bench: the paper's rig, a background,
/// per-sensor offsets and gains, a strength scale.
fn calibrated(sensors: &[Vector3<f64>]) -> ForwardModel {
    let n = sensors.len();
    let w = |i: usize, s: f64| ((i as f64 + 1.0) * 12.9898 + s * 78.233).sin();
    let offsets: Vec<[f64; 3]> = (0..n)
        .map(|i| [3.0 * w(i, 1.0), 3.0 * w(i, 2.0), 3.0 * w(i, 3.0)])
        .collect();
    let gains: Vec<[f64; 3]> = (0..n)
        .map(|i| [1.0 + 0.01 * w(i, 4.0), 1.0 + 0.01 * w(i, 5.0), 1.0 + 0.01 * w(i, 6.0)])
        .collect();
    let spec = json!({
        "sensor_positions_mm": sensors.iter().map(|s| [s.x, s.y, s.z]).collect::<Vec<_>>(),
        "source": {"model": "dipole", "shape": "ring", "strength_uT_mm3": 2.53e8},
        "effects": [
            {"name": "background_field", "params": {"field_uT": [18.0, -6.0, 41.0]}},
            {"name": "sensor_offset", "params": {"offset_uT": offsets}},
            {"name": "sensor_gain", "params": {"gain": gains}},
            {"name": "moment_scale", "params": {"scale": 0.97}},
        ],
    });
    ForwardModel::from_json(&spec.to_string()).expect("bench model")
}

fn model_benches(c: &mut Criterion) {
    let sensors = rig();
    let model = calibrated(&sensors);
    let truth = PoseState {
        position: Vector3::new(12.0, -23.0, 95.0),
        axis: Vector3::new(0.3, 0.4, 0.866).normalize(),
        strength: 1.0,
        background: Vector3::zeros(),
    };
    let b = model.predict(&[truth], &[0.0]).expect("prediction");
    let w = vec![Vector3::repeat(1.0 / 0.3); b.len()];
    let mut start = truth;
    start.position += Vector3::new(1.5, -1.0, 2.0);
    start.axis = (start.axis + Vector3::new(0.03, -0.02, 0.0)).normalize();
    let (mut out, mut jac) = (vec![Vector3::zeros(); 25], vec![SensorJacobian::zeros(); 25]);
    c.bench_function("model_predict_frame", |bn| {
        bn.iter(|| model.predict_frame(black_box(&truth.position), &truth.axis, 0.0, 0.0, &mut out))
    });
    c.bench_function("model_predict_frame_jacobian", |bn| {
        bn.iter(|| {
            model.predict_frame_jacobian(
                black_box(&truth.position),
                &truth.axis,
                None,
                0.0,
                0.0,
                &mut out,
                &mut jac,
            )
        })
    });
    for (name, jacobian) in [
        ("model_lm_warm_analytic", ModelJacobian::Analytic),
        ("model_lm_warm_finite_difference", ModelJacobian::FiniteDifference),
    ] {
        let opts = ModelLocalizeOptions {
            jacobian,
            parallel: false,
            ..ModelLocalizeOptions::default()
        };
        c.bench_function(name, |bn| {
            bn.iter(|| localize_with_model_opts(&model, &b, &w, &[black_box(start)], &[0.0], &opts))
        });
    }
}

criterion_group!(core, benches, model_benches);
criterion_main!(core);
