//! Python bindings (`magrs._core`), compiled only with the `python` feature.
//!
//! Thin wrappers: arrays in as `PyReadonlyArray` views (any strides), checked
//! for shape, handed to the pure kernels with the GIL released, results back
//! as new NumPy arrays. Every core error becomes `magrs.MagrsError` (a
//! `ValueError`); a panic inside the core is caught and reported the same
//! way, never as `PanicException`.

use std::collections::HashMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::{Arc, Mutex, OnceLock};

use nalgebra::Vector3;
use numpy::ndarray::{Array1, Array2, Array3, ArrayView2, ArrayView3};
use numpy::{IntoPyArray, PyReadonlyArray2, PyReadonlyArray3};
use pyo3::create_exception;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::calibrate::{CalibrationData, CalibrationProblem};
use crate::effects::ForwardModel;
use crate::error::Error;
use crate::fields::{AnySource, Body, BodySource, Dipole, Source};
use crate::localize::{localize_batch, localize_with_model, Batch, FrameResult, LocalizeOptions, PoseState, Unknowns};
use crate::solver::{LmOptions, Termination};

create_exception!(
    _core,
    MagrsError,
    PyValueError,
    "Invalid input or a failure of the magrs core (a ValueError)."
);

impl From<Error> for PyErr {
    fn from(e: Error) -> PyErr {
        MagrsError::new_err(e.to_string())
    }
}

/// Run `f`, turning a panic into a `MagrsError`.
fn guarded<T>(what: &str, f: impl FnOnce() -> Result<T, Error>) -> PyResult<T> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r.map_err(PyErr::from),
        Err(_) => Err(MagrsError::new_err(format!("internal error in {what} (please report)"))),
    }
}

fn vectors2(arg: &'static str, a: &ArrayView2<f64>) -> Result<Vec<Vector3<f64>>, Error> {
    if a.ncols() != 3 {
        return Err(Error::Shape {
            arg,
            expected: "(N, 3)".into(),
            got: format!("{:?}", a.shape()),
        });
    }
    Ok(a.rows().into_iter().map(|r| Vector3::new(r[0], r[1], r[2])).collect())
}

fn vectors3(arg: &'static str, a: &ArrayView3<f64>, n: usize) -> Result<Vec<Vector3<f64>>, Error> {
    let sh = a.shape();
    if sh[1] != n || sh[2] != 3 {
        return Err(Error::Shape {
            arg,
            expected: format!("(T, {n}, 3)"),
            got: format!("{sh:?}"),
        });
    }
    let mut out = Vec::with_capacity(sh[0] * n);
    for t in 0..sh[0] {
        for i in 0..n {
            out.push(Vector3::new(a[[t, i, 0]], a[[t, i, 1]], a[[t, i, 2]]));
        }
    }
    Ok(out)
}

fn poses(arg: &'static str, a: &ArrayView2<f64>, strength: f64) -> Result<Vec<PoseState>, Error> {
    if a.ncols() != 6 {
        return Err(Error::Shape {
            arg,
            expected: "(T, 6)".into(),
            got: format!("{:?}", a.shape()),
        });
    }
    a.rows()
        .into_iter()
        .enumerate()
        .map(|(i, r)| {
            let axis = Vector3::new(r[3], r[4], r[5]);
            let n = axis.norm();
            if r.iter().any(|v| !v.is_finite()) || n == 0.0 {
                return Err(Error::NonFinite {
                    arg,
                    what: "poses (with a non-zero axis)",
                    index: i,
                });
            }
            Ok(PoseState {
                position: Vector3::new(r[0], r[1], r[2]),
                axis: axis / n,
                strength,
                background: Vector3::zeros(),
            })
        })
        .collect()
}

/// A thread pool of `k` workers, built once per size and kept (building one
/// costs about a millisecond, far more than a warm-started frame).
fn pool(k: usize) -> Result<Arc<rayon::ThreadPool>, Error> {
    static POOLS: OnceLock<Mutex<HashMap<usize, Arc<rayon::ThreadPool>>>> = OnceLock::new();
    let mut pools = POOLS
        .get_or_init(Default::default)
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    if let Some(p) = pools.get(&k) {
        return Ok(p.clone());
    }
    let p = Arc::new(
        rayon::ThreadPoolBuilder::new()
            .num_threads(k)
            .build()
            .map_err(|e| Error::Invalid {
                arg: "threads",
                message: e.to_string(),
            })?,
    );
    pools.insert(k, p.clone());
    Ok(p)
}

/// The source model from its name and the magnet geometry.
fn parse_source(
    model: &str,
    shape: &str,
    inner_radius_mm: f64,
    outer_radius_mm: f64,
    length_mm: f64,
) -> Result<AnySource, Error> {
    let finite = [inner_radius_mm, outer_radius_mm, length_mm]
        .iter()
        .all(|v| v.is_finite());
    let bad = |what: &str| {
        Error::Invalid {
        arg: "magnet",
        message: format!(
            "invalid {what} geometry: inner radius {inner_radius_mm} mm, outer radius {outer_radius_mm} mm, length {length_mm} mm"
        ),
    }
    };
    match model {
        "dipole" => return Ok(AnySource::Dipole(Dipole)),
        "exact" | "octupole" => {}
        other => {
            return Err(Error::Invalid {
                arg: "model",
                message: format!("unknown model {other:?} (available: \"dipole\", \"octupole\", \"exact\")"),
            })
        }
    }
    let inner = if shape == "cylinder" { 0.0 } else { inner_radius_mm };
    let body = match shape {
        "dipole" if model == "exact" => return Ok(AnySource::Dipole(Dipole)),
        "sphere" if model == "exact" => {
            if !(finite && outer_radius_mm > 0.0) {
                return Err(bad(shape));
            }
            Body::Sphere {
                radius_mm: outer_radius_mm,
            }
        }
        "ring" | "cylinder" => {
            if !(finite && outer_radius_mm > 0.0 && length_mm > 0.0 && inner >= 0.0 && inner < outer_radius_mm) {
                return Err(bad(shape));
            }
            if model == "exact" {
                Body::Ring {
                    inner_radius_mm: inner,
                    outer_radius_mm,
                    length_mm,
                }
            } else {
                Body::Octupole {
                    inner_radius_mm: inner,
                    outer_radius_mm,
                    length_mm,
                }
            }
        }
        other if model == "octupole" => {
            return Err(Error::Invalid {
                arg: "model",
                message: format!("the octupole model needs a ring or cylinder magnet, not {other:?}"),
            })
        }
        other => {
            return Err(Error::Invalid {
                arg: "magnet.shape",
                message: format!("unknown magnet shape {other:?} (dipole, sphere, cylinder, ring)"),
            })
        }
    };
    Ok(AnySource::Body(BodySource::axial(body)))
}

fn fields_of<S: Source>(source: &S, s: &[Vector3<f64>], p: &[PoseState]) -> Result<Vec<f64>, Error> {
    use rayon::prelude::*;
    let n = s.len();
    let mut out = vec![0.0; p.len() * n * 3];
    out.par_chunks_mut(n * 3).zip(p.par_iter()).for_each(|(o, ps)| {
        for (i, sp) in s.iter().enumerate() {
            let b = source.field(&(sp - ps.position), &ps.axis, ps.strength);
            o[3 * i..3 * i + 3].copy_from_slice(b.as_slice());
        }
    });
    if let Some(bad) = out.iter().position(|v| !v.is_finite()) {
        let i = (bad / 3) % n;
        return Err(Error::InsideMagnet {
            point_mm: [s[i].x, s[i].y, s[i].z],
        });
    }
    Ok(out)
}

/// Field of the magnet at every sensor for every pose (T, N, 3), uT.
#[pyfunction]
#[pyo3(signature = (
    sensor_positions, poses, *, strength, model = "dipole", shape = "ring",
    inner_radius_mm = 0.0, outer_radius_mm = 0.0, length_mm = 0.0
))]
fn field_batch<'py>(
    py: Python<'py>,
    sensor_positions: PyReadonlyArray2<'py, f64>,
    poses: PyReadonlyArray2<'py, f64>,
    strength: f64,
    model: &str,
    shape: &str,
    inner_radius_mm: f64,
    outer_radius_mm: f64,
    length_mm: f64,
) -> PyResult<Bound<'py, numpy::PyArray3<f64>>> {
    let s = vectors2("sensor_positions", &sensor_positions.as_array())?;
    let p = self::poses("poses", &poses.as_array(), strength)?;
    if !strength.is_finite() {
        return Err(Error::Invalid {
            arg: "strength",
            message: format!("must be finite, got {strength}"),
        }
        .into());
    }
    let source = parse_source(model, shape, inner_radius_mm, outer_radius_mm, length_mm)?;
    let (n, t) = (s.len(), p.len());
    let out = py.allow_threads(|| {
        guarded("field_batch", || match &source {
            AnySource::Dipole(d) => fields_of(d, &s, &p),
            AnySource::Body(b) => fields_of(b, &s, &p),
        })
    })?;
    let arr = Array3::from_shape_vec((t, n, 3), out).map_err(|e| MagrsError::new_err(e.to_string()))?;
    Ok(arr.into_pyarray(py))
}

/// Readings (T, N, 3) of a composed forward model (JSON spec, see
/// `magrs.effects`) for reference poses (T, 6) at times (T,) s.
#[pyfunction]
#[pyo3(signature = (model_json, poses, t))]
fn simulate_model<'py>(
    py: Python<'py>,
    model_json: &str,
    poses: PyReadonlyArray2<'py, f64>,
    t: numpy::PyReadonlyArray1<'py, f64>,
) -> PyResult<Bound<'py, numpy::PyArray3<f64>>> {
    let model = ForwardModel::from_json(model_json)?;
    let p = self::poses("poses", &poses.as_array(), 1.0)?;
    let t: Vec<f64> = t.as_array().iter().copied().collect();
    let n = model.n_sensors();
    let out = py.allow_threads(|| guarded("simulate_model", || model.predict(&p, &t)))?;
    let flat: Vec<f64> = out.iter().flat_map(|b| [b.x, b.y, b.z]).collect();
    let arr = Array3::from_shape_vec((p.len(), n, 3), flat).map_err(|e| MagrsError::new_err(e.to_string()))?;
    Ok(arr.into_pyarray(py))
}

fn calibration_data(
    poses: &PyReadonlyArray2<'_, f64>,
    t: &numpy::PyReadonlyArray1<'_, f64>,
    readings: &PyReadonlyArray3<'_, f64>,
    weights: &PyReadonlyArray3<'_, f64>,
) -> Result<CalibrationData, Error> {
    let p = self::poses("poses", &poses.as_array(), 1.0)?;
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
    })
}

/// Fit the model parameters at `paths` (JSON pointers) to readings (T, N, 3)
/// with weights 1/sigma (T, N, 3) at reference poses (T, 6) and times (T,);
/// with `fit_poses=True` the poses are starts and are fitted jointly (blind
/// calibration, Schur-complement LM), returned as `poses`, and `jtj` is the
/// parameters' information with every pose free.
#[pyfunction]
#[pyo3(signature = (model_json, paths, steps, poses, t, readings, weights, *, max_iterations = 50, fit_poses = false))]
fn calibrate<'py>(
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
) -> PyResult<Bound<'py, PyDict>> {
    let data = calibration_data(&poses, &t, &readings, &weights)?;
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
                let r = crate::calibrate::calibrate_joint(&pb, &opts)?;
                Ok((
                    r.theta,
                    r.chi2,
                    r.iterations,
                    r.termination,
                    r.information,
                    Some(r.poses),
                ))
            } else {
                let r = crate::calibrate::calibrate(&pb, &opts);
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
#[pyfunction]
#[pyo3(signature = (model_json, paths, steps, poses, t, readings, weights, *, profile_poses = false))]
fn model_jacobian<'py>(
    py: Python<'py>,
    model_json: &str,
    paths: Vec<String>,
    steps: Vec<f64>,
    poses: PyReadonlyArray2<'py, f64>,
    t: numpy::PyReadonlyArray1<'py, f64>,
    readings: PyReadonlyArray3<'py, f64>,
    weights: PyReadonlyArray3<'py, f64>,
    profile_poses: bool,
) -> PyResult<ResidualsAndJacobian<'py>> {
    let data = calibration_data(&poses, &t, &readings, &weights)?;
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
/// returned in the reference frame.
#[pyfunction]
#[pyo3(signature = (model_json, readings, weights, init, t, *, init_in_array_frame = true, max_iterations = 100))]
fn localize_model<'py>(
    py: Python<'py>,
    model_json: &str,
    readings: PyReadonlyArray3<'py, f64>,
    weights: PyReadonlyArray3<'py, f64>,
    init: PyReadonlyArray2<'py, f64>,
    t: numpy::PyReadonlyArray1<'py, f64>,
    init_in_array_frame: bool,
    max_iterations: usize,
) -> PyResult<Bound<'py, PyDict>> {
    let model = ForwardModel::from_json(model_json)?;
    let n = model.n_sensors();
    let r = vectors3("readings", &readings.as_array(), n)?;
    let w = vectors3("weights", &weights.as_array(), n)?;
    let mut x0 = poses("init", &init.as_array(), 1.0)?;
    if init_in_array_frame {
        for s in x0.iter_mut() {
            let (p, u) = model.reference_pose(&s.position, &s.axis);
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
fn check_model(model_json: &str) -> PyResult<usize> {
    Ok(ForwardModel::from_json(model_json)?.n_sensors())
}

/// Names of the solver's termination reasons, indexed by their codes.
#[pyfunction]
fn termination_names() -> Vec<&'static str> {
    Termination::ALL.iter().map(|t| t.as_str()).collect()
}

/// Localise a batch of frames (see `magrs.localize` for the documentation).
#[pyfunction]
#[pyo3(signature = (
    sensor_positions, readings, *, strength, model = "dipole", shape = "ring",
    inner_radius_mm = 0.0, outer_radius_mm = 0.0, length_mm = 0.0, init = None, track = false,
    fit_strength = false, fit_background = false, sigma_uT = 0.3, range_uT = f64::INFINITY,
    workspace = None, grid = (5, 5, 3), n_starts = 3, max_iterations = 100,
    ftol = 1e-12, xtol = 1e-10, gtol = 1e-10, restart_rms_uT = 3.0, threads = None
))]
fn localize<'py>(
    py: Python<'py>,
    sensor_positions: PyReadonlyArray2<'py, f64>,
    readings: PyReadonlyArray3<'py, f64>,
    strength: f64,
    model: &str,
    shape: &str,
    inner_radius_mm: f64,
    outer_radius_mm: f64,
    length_mm: f64,
    init: Option<PyReadonlyArray2<'py, f64>>,
    track: bool,
    fit_strength: bool,
    fit_background: bool,
    sigma_uT: f64,
    range_uT: f64,
    workspace: Option<PyReadonlyArray2<'py, f64>>,
    grid: (usize, usize, usize),
    n_starts: usize,
    max_iterations: usize,
    ftol: f64,
    xtol: f64,
    gtol: f64,
    restart_rms_uT: f64,
    threads: Option<usize>,
) -> PyResult<Bound<'py, PyDict>> {
    let source = parse_source(model, shape, inner_radius_mm, outer_radius_mm, length_mm)?;
    let s = vectors2("sensor_positions", &sensor_positions.as_array())?;
    let r = vectors3("readings", &readings.as_array(), s.len())?;
    let init = init.map(|a| poses("init", &a.as_array(), strength)).transpose()?;
    let mut opts = LocalizeOptions {
        unknowns: Unknowns {
            strength: fit_strength,
            background: fit_background,
        },
        strength,
        grid: [grid.0, grid.1, grid.2],
        n_starts,
        lm: LmOptions {
            max_iterations,
            ftol,
            xtol,
            gtol,
            ..LmOptions::default()
        },
        sigma: sigma_uT,
        range: range_uT,
        restart_rms: restart_rms_uT,
        ..LocalizeOptions::default()
    };
    if let Some(w) = workspace {
        let w = w.as_array();
        if w.shape() != [2, 3] {
            return Err(Error::Shape {
                arg: "workspace",
                expected: "(2, 3)".into(),
                got: format!("{:?}", w.shape()),
            }
            .into());
        }
        opts.workspace = [[w[[0, 0]], w[[0, 1]], w[[0, 2]]], [w[[1, 0]], w[[1, 1]], w[[1, 2]]]];
    }
    let res = py.allow_threads(|| {
        guarded("localize", || {
            let batch = Batch {
                sensors: &s,
                readings: &r,
            };
            let run = |parallel| match &source {
                AnySource::Dipole(d) => localize_batch(d, &batch, init.as_deref(), track, parallel, &opts),
                AnySource::Body(b) => localize_batch(b, &batch, init.as_deref(), track, parallel, &opts),
            };
            match threads {
                Some(0) => Err(Error::Invalid {
                    arg: "threads",
                    message: "must be >= 1 (or None for all cores)".into(),
                }),
                _ if batch.n_frames() == 1 => run(false),
                Some(1) => run(false),
                None => run(true),
                Some(k) => pool(k)?.install(|| run(true)),
            }
        })
    })?;
    results_dict(py, &res)
}

/// Per-frame results as a dict of NumPy arrays (the keys `magrs.Localization` reads).
fn results_dict<'py>(py: Python<'py>, res: &[FrameResult]) -> PyResult<Bound<'py, PyDict>> {
    let t = res.len();
    let mut pose = Array2::<f64>::zeros((t, 6));
    let mut bg = Array2::<f64>::zeros((t, 3));
    let mut cov = Array3::<f64>::zeros((t, 6, 6));
    let mut cov_full = Array3::<f64>::zeros((t, 9, 9));
    for (k, fr) in res.iter().enumerate() {
        for a in 0..3 {
            pose[[k, a]] = fr.state.position[a];
            pose[[k, 3 + a]] = fr.state.axis[a];
            bg[[k, a]] = fr.state.background[a];
        }
        let c6 = fr.covariance6();
        for i in 0..6 {
            for j in 0..6 {
                cov[[k, i, j]] = c6[(i, j)];
            }
        }
        for i in 0..9 {
            for j in 0..9 {
                cov_full[[k, i, j]] = fr.covariance[(i, j)];
            }
        }
    }
    let col = |f: &dyn Fn(&FrameResult) -> f64| Array1::from_iter(res.iter().map(f));
    let d = PyDict::new(py);
    d.set_item("pose", pose.into_pyarray(py))?;
    d.set_item("strength", col(&|f| f.state.strength).into_pyarray(py))?;
    d.set_item("background_uT", bg.into_pyarray(py))?;
    d.set_item("residual_uT", col(&|f| f.rms).into_pyarray(py))?;
    d.set_item("cost", col(&|f| f.cost).into_pyarray(py))?;
    d.set_item(
        "converged",
        Array1::from_iter(res.iter().map(|f| f.converged())).into_pyarray(py),
    )?;
    d.set_item(
        "iterations",
        Array1::from_iter(res.iter().map(|f| f.iterations as i64)).into_pyarray(py),
    )?;
    d.set_item(
        "termination",
        Array1::from_iter(res.iter().map(|f| f.termination.code())).into_pyarray(py),
    )?;
    d.set_item(
        "multistart",
        Array1::from_iter(res.iter().map(|f| f.multistart)).into_pyarray(py),
    )?;
    d.set_item(
        "n_used",
        Array1::from_iter(res.iter().map(|f| f.n_used as i64)).into_pyarray(py),
    )?;
    d.set_item("covariance", cov.into_pyarray(py))?;
    d.set_item("covariance_tangent", cov_full.into_pyarray(py))?;
    Ok(d)
}

/// Number of worker threads of the batch functions.
#[pyfunction]
fn num_threads() -> usize {
    rayon::current_num_threads()
}

/// The compiled core of magrs.
#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("MagrsError", m.py().get_type::<MagrsError>())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_function(wrap_pyfunction!(field_batch, m)?)?;
    m.add_function(wrap_pyfunction!(localize, m)?)?;
    m.add_function(wrap_pyfunction!(termination_names, m)?)?;
    m.add_function(wrap_pyfunction!(simulate_model, m)?)?;
    m.add_function(wrap_pyfunction!(check_model, m)?)?;
    m.add_function(wrap_pyfunction!(calibrate, m)?)?;
    m.add_function(wrap_pyfunction!(model_jacobian, m)?)?;
    m.add_function(wrap_pyfunction!(localize_model, m)?)?;
    m.add_function(wrap_pyfunction!(num_threads, m)?)?;
    m.add_class::<PyLookupTable>()?; // lut
    m.add_function(wrap_pyfunction!(lut_corrections, m)?)?; // lut
    m.add_function(wrap_pyfunction!(slerp, m)?)?; // lut
    Ok(())
}

// ===========================================================================
// PIRNet lookup-table compensation (rust/src/lut.rs), used by magrs.lut.
// Registered in `_core` above by the three lines marked "lut".
// ===========================================================================

type PoseVecs = Vec<crate::lut::PosAxis>;
type Arr2<'py> = Bound<'py, numpy::PyArray2<f64>>;
type Flags<'py> = Bound<'py, numpy::PyArray1<bool>>;

fn pose_pairs(arg: &'static str, a: &ArrayView2<f64>) -> Result<PoseVecs, Error> {
    if a.ncols() != 6 {
        return Err(Error::Shape {
            arg,
            expected: "(T, 6)".into(),
            got: format!("{:?}", a.shape()),
        });
    }
    Ok(a.rows()
        .into_iter()
        .map(|r| (Vector3::new(r[0], r[1], r[2]), Vector3::new(r[3], r[4], r[5])))
        .collect())
}

fn vec_rows(v: impl ExactSizeIterator<Item = [f64; 3]>) -> Array2<f64> {
    let n = v.len();
    let flat: Vec<f64> = v.flat_map(|r| r.into_iter()).collect();
    Array2::from_shape_vec((n, 3), flat).unwrap_or_else(|_| Array2::zeros((n, 3)))
}

/// A pose-correction lookup table held by the core (see `magrs.lut`).
#[pyclass(name = "LookupTable", module = "magrs._core", frozen)]
struct PyLookupTable {
    inner: crate::lut::LookupTable,
}

#[pymethods]
impl PyLookupTable {
    /// Table from its grid axes (mm), orientation slots (O, 3) and node-major
    /// corrections (nx·ny·nz·O, 3): position (mm) and rotation vector (rad).
    #[new]
    #[pyo3(signature = (x_mm, y_mm, z_mm, orientations, dpos_mm, rotvec_rad, *, k_orient = 4, max_angle_rad = f64::INFINITY))]
    fn new(
        x_mm: numpy::PyReadonlyArray1<'_, f64>,
        y_mm: numpy::PyReadonlyArray1<'_, f64>,
        z_mm: numpy::PyReadonlyArray1<'_, f64>,
        orientations: PyReadonlyArray2<'_, f64>,
        dpos_mm: PyReadonlyArray2<'_, f64>,
        rotvec_rad: PyReadonlyArray2<'_, f64>,
        k_orient: usize,
        max_angle_rad: f64,
    ) -> PyResult<Self> {
        let ax = |a: numpy::PyReadonlyArray1<'_, f64>| a.as_array().to_vec();
        let inner = crate::lut::LookupTable::new(
            [ax(x_mm), ax(y_mm), ax(z_mm)],
            vectors2("orientations", &orientations.as_array())?,
            vectors2("dpos_mm", &dpos_mm.as_array())?,
            vectors2("rotvec_rad", &rotvec_rad.as_array())?,
            k_orient,
            max_angle_rad,
        )?;
        Ok(PyLookupTable { inner })
    }

    /// Number of nodes (grid positions × orientation slots).
    #[getter]
    fn n_nodes(&self) -> usize {
        self.inner.n_nodes()
    }

    /// Corrected poses (T, 6) and the outside-the-table flags (T,) for
    /// estimates (T, 6), by `iterations` fixed-point steps.
    #[pyo3(signature = (estimates, *, iterations = 3, threads = None))]
    fn apply<'py>(
        &self,
        py: Python<'py>,
        estimates: PyReadonlyArray2<'py, f64>,
        iterations: usize,
        threads: Option<usize>,
    ) -> PyResult<(Arr2<'py>, Flags<'py>)> {
        let e = pose_pairs("estimates", &estimates.as_array())?;
        let res = py.allow_threads(|| {
            guarded("LookupTable.apply", || {
                let parallel = e.len() >= 256;
                match threads {
                    Some(0) => Err(Error::Invalid {
                        arg: "threads",
                        message: "must be >= 1 (or None for all cores)".into(),
                    }),
                    Some(1) => Ok(self.inner.apply_batch(&e, iterations, false)),
                    None => Ok(self.inner.apply_batch(&e, iterations, parallel)),
                    Some(k) => Ok(pool(k)?.install(|| self.inner.apply_batch(&e, iterations, parallel))),
                }
            })
        })?;
        let mut out = Array2::<f64>::zeros((res.len(), 6));
        for (k, a) in res.iter().enumerate() {
            for i in 0..3 {
                out[[k, i]] = a.position[i];
                out[[k, 3 + i]] = a.axis[i];
            }
        }
        let flags = Array1::from_iter(res.iter().map(|a| a.outside));
        Ok((out.into_pyarray(py), flags.into_pyarray(py)))
    }

    /// One interpolation step at queries (T, 6): position correction (T, 3)
    /// mm, corrected axis (T, 3) and outside flags (T,).
    fn interpolate<'py>(
        &self,
        py: Python<'py>,
        queries: PyReadonlyArray2<'py, f64>,
    ) -> PyResult<(Arr2<'py>, Arr2<'py>, Flags<'py>)> {
        let q = pose_pairs("queries", &queries.as_array())?;
        let res = py.allow_threads(|| guarded("LookupTable.interpolate", || Ok(self.inner.interpolate_batch(&q))))?;
        let dp = vec_rows(res.iter().map(|r| [r.0.x, r.0.y, r.0.z]));
        let ax = vec_rows(res.iter().map(|r| [r.1.x, r.1.y, r.1.z]));
        let fl = Array1::from_iter(res.iter().map(|r| r.2));
        Ok((dp.into_pyarray(py), ax.into_pyarray(py), fl.into_pyarray(py)))
    }
}

/// Corrections for pose pairs (M, 6): `p_true − p_est` (M, 3) mm and the
/// rotation vector (M, 3) rad of the minimal rotation est → true axis.
#[pyfunction]
fn lut_corrections<'py>(
    py: Python<'py>,
    truth: PyReadonlyArray2<'py, f64>,
    estimate: PyReadonlyArray2<'py, f64>,
) -> PyResult<(Arr2<'py>, Arr2<'py>)> {
    let t = pose_pairs("truth", &truth.as_array())?;
    let e = pose_pairs("estimate", &estimate.as_array())?;
    if t.len() != e.len() {
        return Err(Error::Shape {
            arg: "estimate",
            expected: format!("({}, 6)", t.len()),
            got: format!("({}, 6)", e.len()),
        }
        .into());
    }
    let c = py.allow_threads(|| crate::lut::corrections(&t, &e));
    let dp = vec_rows(c.iter().map(|r| [r.0.x, r.0.y, r.0.z]));
    let rv = vec_rows(c.iter().map(|r| [r.1.x, r.1.y, r.1.z]));
    Ok((dp.into_pyarray(py), rv.into_pyarray(py)))
}

/// Spherical linear interpolation (eq. 13) of unit vectors a, b (T, 3) at t (T,).
#[pyfunction]
fn slerp<'py>(
    py: Python<'py>,
    a: PyReadonlyArray2<'py, f64>,
    b: PyReadonlyArray2<'py, f64>,
    t: numpy::PyReadonlyArray1<'py, f64>,
) -> PyResult<Bound<'py, numpy::PyArray2<f64>>> {
    let a = vectors2("a", &a.as_array())?;
    let b = vectors2("b", &b.as_array())?;
    let t = t.as_array();
    if b.len() != a.len() || t.len() != a.len() {
        return Err(Error::Shape {
            arg: "b, t",
            expected: format!("({}, 3) and ({},)", a.len(), a.len()),
            got: format!("({}, 3) and ({},)", b.len(), t.len()),
        }
        .into());
    }
    let out = vec_rows(a.iter().zip(&b).zip(t.iter()).map(|((a, b), &w)| {
        let s = crate::effects::slerp(&a.normalize(), &b.normalize(), w);
        [s.x, s.y, s.z]
    }));
    Ok(out.into_pyarray(py))
}
