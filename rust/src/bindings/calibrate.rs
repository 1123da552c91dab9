//! The composed forward model's solves: `calibrate` (its parameters over many
//! frames), `model_jacobian` (residuals and Jacobian in its parameters),
//! `localize_model` (poses with the model) and `check_model` (validation).

use numpy::ndarray::{Array1, Array2};
use numpy::{IntoPyArray, PyReadonlyArray2, PyReadonlyArray3};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use super::localize::results_dict;
use super::{guarded, poses, vectors3};
use crate::error::Error;
use crate::physics::model::ForwardModel;
use crate::solve::calibrate::{CalibrationData, CalibrationProblem};
use crate::solve::localize::localize_with_model;
use crate::solve::solver::LmOptions;

fn calibration_data(
    poses: &PyReadonlyArray2<'_, f64>,
    t: &numpy::PyReadonlyArray1<'_, f64>,
    readings: &PyReadonlyArray3<'_, f64>,
    weights: &PyReadonlyArray3<'_, f64>,
    orientations: Option<PyReadonlyArray2<'_, f64>>,
    n_magnets: usize,
) -> Result<CalibrationData, Error> {
    let p = super::poses("poses", &poses.as_array(), 1.0)?;
    let orientations = super::frame_orientations(orientations, p.len() / n_magnets.max(1))?;
    let r = readings.as_array();
    let n = r.shape()[1];
    let measured = vectors3("readings", &r, n)?;
    let w = vectors3("weights", &weights.as_array(), n)?;
    if w.len() != measured.len() {
        return Err(Error::Shape {
            arg: "weights",
            expected: format!("{:?}", r.shape()),
            got: format!("{:?}", weights.as_array().shape()),
        });
    }
    Ok(CalibrationData {
        poses: p,
        t: t.as_array().iter().copied().collect(),
        measured,
        weights: w,
        orientations,
    })
}

/// The number of magnets K of a model spec, refusing `what` (a solve that
/// fits or profiles the poses) when K > 1.
fn magnets_of(model_json: &str, what: Option<&str>) -> Result<usize, Error> {
    let k = ForwardModel::from_json(model_json)?.n_magnets();
    match what {
        Some(w) if k > 1 => Err(Error::Invalid {
            arg: "model",
            message: format!("{w} with {k} magnets (more_magnets) is not supported: the reference poses of several magnets are held fixed"),
        }),
        _ => Ok(k),
    }
}

/// Fit the model parameters at `paths` (JSON pointers) to readings (T, N, 3)
/// with weights 1/sigma (T, N, 3) at reference poses (T, 6) and times (T,);
/// with `fit_poses=True` the poses are starts and are fitted jointly (blind
/// calibration, Schur-complement LM), returned as `poses`, and `jtj` is the
/// parameters' information with every pose free. `orientations` (T, 4):
/// per-frame reference orientations of the magnet body (FORMAT 1a). A model
/// of K magnets (`more_magnets`) takes K poses per frame, (T·K, 6)
/// frame-major, held fixed (`fit_poses` refused).
#[pyfunction]
#[pyo3(signature = (model_json, paths, steps, poses, t, readings, weights, *, max_iterations = 50, fit_poses = false, orientations = None))]
pub(super) fn calibrate<'py>(
    py: Python<'py>,
    model_json: &str,
    paths: Vec<String>,
    steps: Vec<f64>,
    poses: PyReadonlyArray2<'py, f64>,
    t: numpy::PyReadonlyArray1<'py, f64>,
    readings: PyReadonlyArray3<'py, f64>,
    weights: PyReadonlyArray3<'py, f64>,
    max_iterations: usize,
    fit_poses: bool,
    orientations: Option<PyReadonlyArray2<'py, f64>>,
) -> PyResult<Bound<'py, PyDict>> {
    let k = magnets_of(model_json, fit_poses.then_some("fit_poses"))?;
    let data = calibration_data(&poses, &t, &readings, &weights, orientations, k)?;
    let res = py.allow_threads(|| {
        guarded("calibrate", || {
            let pb = CalibrationProblem::new(model_json, paths, steps, &data)?;
            let opts = LmOptions {
                max_iterations,
                ftol: 1e-10,
                xtol: 1e-10,
                gtol: 1e-10,
                ..LmOptions::default()
            };
            if fit_poses {
                let r = crate::solve::calibrate::calibrate_joint(&pb, &opts)?;
                Ok((
                    r.theta,
                    r.chi2,
                    r.iterations,
                    r.termination,
                    r.information,
                    Some(r.poses),
                ))
            } else {
                let r = crate::solve::calibrate::calibrate(&pb, &opts);
                Ok((r.theta, r.chi2, r.iterations, r.termination, r.jtj, None))
            }
        })
    })?;
    let (theta, chi2, iterations, termination, jtj, fitted) = res;
    let d = PyDict::new(py);
    let p = theta.len();
    d.set_item("theta", Array1::from_iter(theta.iter().copied()).into_pyarray(py))?;
    d.set_item("chi2", chi2)?;
    d.set_item("iterations", iterations)?;
    d.set_item("termination", termination.as_str())?;
    d.set_item("converged", termination.converged())?;
    let jtj = Array2::from_shape_fn((p, p), |(i, j)| jtj[(i, j)]);
    d.set_item("jtj", jtj.into_pyarray(py))?;
    if let Some(ps) = fitted {
        let a = Array2::from_shape_fn(
            (ps.len(), 6),
            |(k, c)| {
                if c < 3 {
                    ps[k].position[c]
                } else {
                    ps[k].axis[c - 3]
                }
            },
        );
        d.set_item("poses", a.into_pyarray(py))?;
    }
    Ok(d)
}

/// Residuals (M,) and Jacobian (M, P) as NumPy arrays.
type ResidualsAndJacobian<'py> = (Bound<'py, numpy::PyArray1<f64>>, Bound<'py, numpy::PyArray2<f64>>);

/// Weighted residuals (M,) and their Jacobian (M, P) in the parameters at
/// `paths`; with `profile_poses=True` each frame's pose directions are
/// projected out (what the parameters explain when the poses are free).
/// `orientations` (T, 4): per-frame reference orientations (FORMAT 1a).
/// K magnets (`more_magnets`): poses (T·K, 6) frame-major, `profile_poses` refused.
#[pyfunction]
#[pyo3(signature = (model_json, paths, steps, poses, t, readings, weights, *, profile_poses = false, orientations = None))]
pub(super) fn model_jacobian<'py>(
    py: Python<'py>,
    model_json: &str,
    paths: Vec<String>,
    steps: Vec<f64>,
    poses: PyReadonlyArray2<'py, f64>,
    t: numpy::PyReadonlyArray1<'py, f64>,
    readings: PyReadonlyArray3<'py, f64>,
    weights: PyReadonlyArray3<'py, f64>,
    profile_poses: bool,
    orientations: Option<PyReadonlyArray2<'py, f64>>,
) -> PyResult<ResidualsAndJacobian<'py>> {
    let k = magnets_of(model_json, profile_poses.then_some("profile_poses"))?;
    let data = calibration_data(&poses, &t, &readings, &weights, orientations, k)?;
    let (r, j) = py.allow_threads(|| {
        guarded("model_jacobian", || {
            let pb = CalibrationProblem::new(model_json, paths, steps, &data)?;
            if profile_poses {
                pb.profiled_jacobian(&pb.initial())
            } else {
                pb.jacobian(&pb.initial())
            }
        })
    })?;
    let (m, p) = j.shape();
    let ja = Array2::from_shape_fn((m, p), |(a, b)| j[(a, b)]);
    Ok((
        Array1::from_iter(r.iter().copied()).into_pyarray(py),
        ja.into_pyarray(py),
    ))
}

/// Localise frames (T, N, 3) with a composed forward model, from starts
/// `init` (T, 6) given in the array frame (e.g. a dipole solution) or, with
/// `init_in_array_frame=False`, in the model's reference frame. Poses are
/// returned in the reference frame. `orientations` (T, 4): per-frame
/// reference orientations of the magnet body (FORMAT 1a, NaN rows unknown),
/// the magnet frame of body-fixed terms.
#[pyfunction]
#[pyo3(signature = (model_json, readings, weights, init, t, *, init_in_array_frame = true, max_iterations = 100, orientations = None))]
pub(super) fn localize_model<'py>(
    py: Python<'py>,
    model_json: &str,
    readings: PyReadonlyArray3<'py, f64>,
    weights: PyReadonlyArray3<'py, f64>,
    init: PyReadonlyArray2<'py, f64>,
    t: numpy::PyReadonlyArray1<'py, f64>,
    init_in_array_frame: bool,
    max_iterations: usize,
    orientations: Option<PyReadonlyArray2<'py, f64>>,
) -> PyResult<Bound<'py, PyDict>> {
    let mut model = ForwardModel::from_json(model_json)?;
    if model.n_magnets() > 1 {
        return Err(Error::Invalid {
            arg: "model",
            message: format!(
                "localize_model solves one magnet; this model has {} (more_magnets): use magrs.localize(n_magnets=K)",
                model.n_magnets()
            ),
        }
        .into());
    }
    let n = model.n_sensors();
    let r = vectors3("readings", &readings.as_array(), n)?;
    let w = vectors3("weights", &weights.as_array(), n)?;
    let mut x0 = poses("init", &init.as_array(), 1.0)?;
    model.set_frame_orientations(super::frame_orientations(orientations, x0.len())?);
    if init_in_array_frame {
        for (k, s) in x0.iter_mut().enumerate() {
            let (p, u) = model.reference_pose_oriented(&s.position, &s.axis, model.frame_orientation(k));
            s.position = p;
            s.axis = u;
        }
    }
    let t: Vec<f64> = t.as_array().iter().copied().collect();
    let lm = LmOptions {
        max_iterations,
        ..LmOptions::default()
    };
    let res = py.allow_threads(|| guarded("localize_model", || localize_with_model(&model, &r, &w, &x0, &t, &lm)))?;
    let d = results_dict(py, &res)?;
    d.set_item("chi2", d.get_item("cost")?)?;
    Ok(d)
}

/// Validate a forward-model JSON spec; raises `MagrsError` naming the problem.
#[pyfunction]
pub(super) fn check_model(model_json: &str) -> PyResult<usize> {
    Ok(ForwardModel::from_json(model_json)?.n_sensors())
}
