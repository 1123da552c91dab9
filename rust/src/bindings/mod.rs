//! Python bindings (`magrs._core`), compiled only with the `python` feature:
//! the only module of the crate that touches pyo3 and numpy, above every
//! other layer.
//!
//! This file holds the module init, the error mapping, the shared array
//! conversions and the thread pools; the functions live one file per domain:
//! [`fields`] (`field_batch`, `simulate_model`), [`localize`] (`localize`,
//! `termination_names`), [`frame`] (`FrameSolver`: one live frame per call; `ModelSolver`: a composed model kept parsed), [`calibrate`] (`calibrate`, `model_jacobian`,
//! `localize_model`, `check_model`), [`multi`] (`localize_multi`), [`lut`] (`LookupTable`,
//! `lut_corrections`, `slerp`) and [`wire`] (`decode_packet`, `cobs_decode`, `counts_to_uT`).
//!
//! Thin wrappers: arrays in as `PyReadonlyArray` views (any strides), checked
//! for shape, handed to the pure kernels with the GIL released, results back
//! as new NumPy arrays. Every core error becomes `magrs.MagrsError` (a
//! `ValueError`); a panic inside the core is caught and reported the same
//! way, never as `PanicException`.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::{Arc, Mutex};

use nalgebra::Vector3;
use numpy::ndarray::{ArrayView2, ArrayView3};
use pyo3::create_exception;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::error::Error;
use crate::geometry::PoseState;

mod calibrate;
mod fields;
mod frame;
mod localize;
mod lut;
mod multi;
mod step;
mod wire;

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
pub(super) fn guarded<T>(what: &str, f: impl FnOnce() -> Result<T, Error>) -> PyResult<T> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r.map_err(PyErr::from),
        Err(_) => Err(MagrsError::new_err(format!("internal error in {what} (please report)"))),
    }
}

pub(super) fn vectors2(arg: &'static str, a: &ArrayView2<f64>) -> Result<Vec<Vector3<f64>>, Error> {
    if a.ncols() != 3 {
        return Err(Error::Shape {
            arg,
            expected: "(N, 3)".into(),
            got: format!("{:?}", a.shape()),
        });
    }
    Ok(a.rows().into_iter().map(|r| Vector3::new(r[0], r[1], r[2])).collect())
}

pub(super) fn vectors3(arg: &'static str, a: &ArrayView3<f64>, n: usize) -> Result<Vec<Vector3<f64>>, Error> {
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

pub(super) fn poses(arg: &'static str, a: &ArrayView2<f64>, strength: f64) -> Result<Vec<PoseState>, Error> {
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

/// Per-frame reference orientations (T, 4) `[w, x, y, z]` of the magnet body
/// (FORMAT 1a; NaN rows: unknown), checked against `t` frames.
pub(super) fn frame_orientations(
    a: Option<numpy::PyReadonlyArray2<'_, f64>>,
    t: usize,
) -> Result<Option<crate::physics::model::FrameOrientations>, Error> {
    let Some(a) = a else { return Ok(None) };
    let v = a.as_array();
    if v.shape() != [t, 4] {
        return Err(Error::Shape {
            arg: "orientations",
            expected: format!("({t}, 4)"),
            got: format!("{:?}", v.shape()),
        });
    }
    let rows: Vec<[f64; 4]> = v.rows().into_iter().map(|r| [r[0], r[1], r[2], r[3]]).collect();
    Ok(Some(Arc::new(crate::physics::model::parse_frame_orientations(&rows)?)))
}

/// The thread pool of `k` workers: one shared pool for the process, the one of
/// the most recent size, kept between calls (building one costs about a
/// millisecond, far more than a warm-started frame). A call with another size
/// replaces it; the old pool's workers exit once the calls still running on it
/// end, so a process that tried many sizes holds one pool, not one per size.
/// At most `max(1024, 4 x the cores)` workers (the Python layer allows 4 x the CPU count).
pub(super) fn pool(k: usize) -> Result<Arc<rayon::ThreadPool>, Error> {
    static POOL: Mutex<Option<(usize, Arc<rayon::ThreadPool>)>> = Mutex::new(None);
    let cap = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .saturating_mul(4)
        .max(1024);
    if k > cap {
        return Err(Error::Invalid {
            arg: "threads",
            message: format!("must be <= {cap}, got {k}"),
        });
    }
    let mut kept = POOL.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    if let Some((size, p)) = kept.as_ref() {
        if *size == k {
            return Ok(p.clone());
        }
    }
    *kept = None; // drop the old pool before building the new one
    let p = Arc::new(
        rayon::ThreadPoolBuilder::new()
            .num_threads(k)
            .build()
            .map_err(|e| Error::Invalid {
                arg: "threads",
                message: e.to_string(),
            })?,
    );
    *kept = Some((k, p.clone()));
    Ok(p)
}

/// Run a batch job: serially for one frame or `threads = Some(1)`, on the
/// global pool for `None`, else on the kept pool of that size (`run(parallel)`).
pub(super) fn run_batch<T: Send>(
    threads: Option<usize>,
    n_frames: usize,
    run: impl Fn(bool) -> Result<T, Error> + Send + Sync,
) -> Result<T, Error> {
    match threads {
        Some(0) => Err(Error::Invalid {
            arg: "threads",
            message: "must be >= 1 (or None for all cores)".into(),
        }),
        _ if n_frames == 1 => run(false),
        Some(1) => run(false),
        None => run(true),
        Some(k) => pool(k)?.install(|| run(true)),
    }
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
    m.add_function(wrap_pyfunction!(fields::field_batch, m)?)?;
    m.add_function(wrap_pyfunction!(localize::localize, m)?)?;
    m.add_function(wrap_pyfunction!(localize::termination_names, m)?)?;
    m.add_function(wrap_pyfunction!(wire::decode_packet, m)?)?;
    m.add_function(wrap_pyfunction!(wire::cobs_decode, m)?)?;
    m.add_function(wrap_pyfunction!(wire::counts_to_uT, m)?)?;
    m.add_class::<wire::BinaryStream>()?;
    m.add_class::<frame::FrameSolver>()?;
    m.add_class::<frame::ModelSolver>()?;
    m.add_class::<step::StepResult>()?;
    m.add_function(wrap_pyfunction!(multi::localize_multi, m)?)?;
    m.add_function(wrap_pyfunction!(fields::simulate_model, m)?)?;
    m.add_function(wrap_pyfunction!(calibrate::check_model, m)?)?;
    m.add_function(wrap_pyfunction!(calibrate::calibrate, m)?)?;
    m.add_function(wrap_pyfunction!(calibrate::model_jacobian, m)?)?;
    m.add_function(wrap_pyfunction!(calibrate::localize_model, m)?)?;
    m.add_function(wrap_pyfunction!(num_threads, m)?)?;
    m.add_class::<lut::PyLookupTable>()?;
    m.add_function(wrap_pyfunction!(lut::lut_corrections, m)?)?;
    m.add_function(wrap_pyfunction!(lut::slerp, m)?)?;
    Ok(())
}
