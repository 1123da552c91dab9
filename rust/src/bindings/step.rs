//! One tracked frame, as Python gets it: [`StepResult`] (the result type of
//! `magrs.Tracker.step`, built here so that the lean per-frame paths return
//! it without a Python constructor), the null-model test of a complete frame
//! that `FrameSolver` and `ModelSolver` share ([`NullTest`],
//! [`WholeFrameTests`]) and the track's bookkeeping of a solved, tested frame
//! ([`tracked`]: the result, the next frame's start and its restart RMS).

use nalgebra::Vector3;
use numpy::ndarray::{Array1, Array2, ArrayView2, Dimension};
use numpy::{
    IntoPyArray, PyArray, PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods,
};
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;
use pyo3::types::PyTuple;

use super::poses;
use crate::error::Error;
use crate::geometry::PoseState;
use crate::solve::localize::FrameResult;

/// One frame of `magrs.Tracker.step`.
///
/// `pose` (6,) centre x, y, z (mm) and unit north-pole axis, NaN when there
/// is no solution or no magnet; `residual_uT` the RMS of measured minus
/// modelled readings (of the base physics); `covariance` (6, 6) its
/// Cramér–Rao covariance; `converged` (the solver met its convergence test);
/// `fit_ok` (the residual passes the chi-square test against the noise
/// floor); `present` (a magnet is detected; `pose` and `covariance` are NaN
/// when not); `outside` (the solved centre lies outside the workspace box);
/// `covariance_joint` (6K, 6K), K > 1 magnets only (`pose` is then (K, 6),
/// `covariance` (K, 6, 6)), else None. Immutable.
#[pyclass(name = "StepResult", module = "magrs._core", frozen, get_all)]
pub(super) struct StepResult {
    pose: PyObject,
    residual_uT: f64,
    covariance: PyObject,
    converged: bool,
    fit_ok: bool,
    present: bool,
    outside: bool,
    covariance_joint: PyObject,
}

#[pymethods]
impl StepResult {
    #[new]
    #[pyo3(signature = (
        pose, residual_uT, covariance, converged, fit_ok = false, present = false, outside = false,
        covariance_joint = None
    ))]
    fn new(
        py: Python<'_>,
        pose: PyObject,
        residual_uT: f64,
        covariance: PyObject,
        converged: bool,
        fit_ok: bool,
        present: bool,
        outside: bool,
        covariance_joint: Option<PyObject>,
    ) -> Self {
        StepResult {
            pose,
            residual_uT,
            covariance,
            converged,
            fit_ok,
            present,
            outside,
            covariance_joint: covariance_joint.unwrap_or_else(|| py.None()),
        }
    }

    fn __repr__(&self, py: Python<'_>) -> PyResult<String> {
        let b = |v: bool| if v { "True" } else { "False" };
        Ok(format!(
            "StepResult(pose={}, residual_uT={}, covariance={}, converged={}, fit_ok={}, present={}, \
             outside={}, covariance_joint={})",
            self.pose.bind(py).repr()?,
            self.residual_uT.into_pyobject(py)?.repr()?,
            self.covariance.bind(py).repr()?,
            b(self.converged),
            b(self.fit_ok),
            b(self.present),
            b(self.outside),
            self.covariance_joint.bind(py).repr()?,
        ))
    }

    /// Pickling: the constructor and its arguments.
    fn __reduce__<'py>(slf: &Bound<'py, Self>) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyTuple>)> {
        let py = slf.py();
        let s = slf.get();
        let args = (
            s.pose.clone_ref(py),
            s.residual_uT,
            s.covariance.clone_ref(py),
            s.converged,
            s.fit_ok,
            s.present,
            s.outside,
            s.covariance_joint.clone_ref(py),
        )
            .into_pyobject(py)?;
        Ok((slf.get_type().into_any(), args))
    }
}

/// Columns of the null basis the core takes (the null model's background and
/// gradient have at most 3 + 5 unknowns); its rows are padded to this.
pub(super) const NULL_LANES: usize = 8;

/// The null chi-square `|w|² − |Uᵀw|²` of a complete frame (`w = (b − b₀) / σ`,
/// `U` the orthonormal basis of the null model's weighted design, `b₀` the
/// known background), in one pass over the readings.
#[derive(Debug, Clone, Default)]
pub(super) struct NullTest {
    /// `U_ij / σ_i` at `i · NULL_LANES + j` (rows padded with zeros), or empty.
    basis: Vec<f64>,
    /// `1 / σ` per component (3N,), sensor-major.
    pub(super) inv_sigma: Vec<f64>,
}

impl NullTest {
    /// From `null_basis` (3N, r ≤ [`NULL_LANES`]) and `null_inv_sigma` (3N,), both or neither.
    pub(super) fn new(
        n: usize,
        null_basis: Option<PyReadonlyArray2<'_, f64>>,
        null_inv_sigma: Option<PyReadonlyArray1<'_, f64>>,
    ) -> Result<Self, Error> {
        let (u, inv) = match (null_basis, null_inv_sigma) {
            (None, None) => return Ok(NullTest::default()),
            (Some(u), Some(inv)) => (u, inv),
            _ => {
                return Err(Error::Invalid {
                    arg: "null_basis",
                    message: "null_basis and null_inv_sigma go together".into(),
                })
            }
        };
        let (u, inv) = (u.as_array(), inv.as_array());
        if u.nrows() != 3 * n || inv.len() != 3 * n || u.ncols() > NULL_LANES {
            return Err(Error::Shape {
                arg: "null_basis",
                expected: format!("({}, r <= {NULL_LANES}) and null_inv_sigma ({},)", 3 * n, 3 * n),
                got: format!("{:?} and {:?}", u.shape(), inv.shape()),
            });
        }
        let mut basis = vec![0.0; 3 * n * NULL_LANES];
        for ((i, j), v) in u.indexed_iter() {
            basis[i * NULL_LANES + j] = v * inv[i];
        }
        Ok(NullTest {
            basis,
            inv_sigma: inv.iter().copied().collect(),
        })
    }

    /// Whether there is a basis (else [`NullTest::chi2`] is NaN).
    pub(super) fn is_empty(&self) -> bool {
        self.basis.is_empty()
    }

    /// The null chi-square of readings `b` less `known` (None: zero); NaN
    /// without a basis or with a non-finite component.
    pub(super) fn chi2(&self, readings: &[Vector3<f64>], known: Option<&[Vector3<f64>]>) -> f64 {
        if self.basis.is_empty() || readings.is_empty() {
            return f64::NAN;
        }
        // Uᵀw by rows: every weighted reading times its padded row of U / σ (8 lanes, vectorised)
        let mut proj = [0.0f64; NULL_LANES];
        let mut ww = [0.0f64; 3];
        let rows = self.basis.chunks_exact(3 * NULL_LANES);
        let inv = self.inv_sigma.chunks_exact(3);
        for (i, ((b, row), inv)) in readings.iter().zip(rows).zip(inv).enumerate() {
            let b = known.map_or(*b, |k| b - k[i]);
            for a in 0..3 {
                let w = b[a] * inv[a];
                ww[a] += w * w;
                let u = &row[a * NULL_LANES..(a + 1) * NULL_LANES];
                for j in 0..NULL_LANES {
                    proj[j] += b[a] * u[j];
                }
            }
        }
        let ww = ww[0] + ww[1] + ww[2];
        let pp: f64 = proj.iter().map(|p| p * p).sum();
        if ww.is_finite() {
            (ww - pp).max(0.0)
        } else {
            f64::NAN
        }
    }
}

/// The per-frame tests of `magrs.solve.detect.FrameTests` for a frame whose
/// every component is used (thresholds fixed once, as `assess_one` does).
#[derive(Debug, Clone, Copy)]
pub(super) struct WholeFrameTests {
    /// Unknowns of the magnet model (5 + strength + 3 background).
    n_unknowns: usize,
    /// Chi-square above which the fit fails.
    fit: f64,
    /// Null chi-square up to which the background alone explains the frame.
    reject: f64,
    /// Chi-square improvement a magnet must bring over the null.
    ratio: f64,
    /// The largest null chi-square a magnet out of range can cause.
    far_ceiling: f64,
    /// The workspace box `[lo, hi]` (mm).
    workspace: [[f64; 3]; 2],
    /// Centre (mm) and squared radius (mm²) of the detection range.
    centre: Vector3<f64>,
    radius2: f64,
}

/// `(fit_ok, present, outside)` of a frame.
pub(super) type Flags = (bool, bool, bool);

impl WholeFrameTests {
    /// `(fit_ok, present, outside)` of a solved frame.
    pub(super) fn assess(&self, chi2: f64, n_used: usize, chi2_null: f64, c: &Vector3<f64>) -> Flags {
        let fit_ok = n_used <= self.n_unknowns || chi2 <= self.fit;
        if chi2_null <= self.reject || (chi2_null - chi2 <= self.ratio && (fit_ok || chi2_null <= self.far_ceiling)) {
            return (fit_ok, false, false);
        }
        let [lo, hi] = self.workspace;
        let inside = (0..3).all(|k| lo[k] <= c[k] && c[k] <= hi[k]);
        if !inside && (c - self.centre).norm_squared() > self.radius2 {
            return (fit_ok, false, false);
        }
        (fit_ok, true, !inside)
    }
}

/// `tests=`: n_unknowns, fit, reject, ratio and far-ceiling thresholds,
/// workspace (lo, hi), range centre, range radius² (mm²).
pub(super) type TestsArg = (usize, f64, f64, f64, f64, [f64; 6], [f64; 3], f64);

pub(super) fn whole_frame_tests(t: TestsArg) -> Result<WholeFrameTests, Error> {
    let (n_unknowns, fit, reject, ratio, far_ceiling, w, c, radius2) = t;
    let finite = [reject, ratio, far_ceiling, radius2]
        .iter()
        .chain(&w)
        .chain(&c)
        .all(|v| v.is_finite());
    if !finite || fit.is_nan() {
        return Err(Error::Invalid {
            arg: "tests",
            message: "thresholds, box and range must be finite (the fit threshold may be +inf)".into(),
        });
    }
    Ok(WholeFrameTests {
        n_unknowns,
        fit,
        reject,
        ratio,
        far_ceiling,
        workspace: [[w[0], w[1], w[2]], [w[3], w[4], w[5]]],
        centre: Vector3::new(c[0], c[1], c[2]),
        radius2,
    })
}

/// A frame `frame_uT` (N, 3) as vectors: its shape checked (named as
/// `Tracker.step` names it), copied without a borrow of the array. A
/// misaligned array is a `TypeError` (the caller converts it and retries).
pub(super) fn frame_vectors(frame: &Bound<'_, PyArray2<f64>>, n: usize) -> PyResult<Vec<Vector3<f64>>> {
    let sh = frame.shape();
    if sh[0] != n || sh[1] != 3 {
        return Err(Error::Shape {
            arg: "frame_uT",
            expected: format!("({n}, 3)"),
            got: format!("({}, {})", sh[0], sh[1]),
        }
        .into());
    }
    let flat = c_order(frame).ok_or_else(|| PyTypeError::new_err("frame_uT: a misaligned array"))?;
    Ok(flat.chunks_exact(3).map(|c| Vector3::new(c[0], c[1], c[2])).collect())
}

/// The elements of an array in C (row-major) order, copied: straight from
/// memory when it is C-contiguous, else element by element (`to_vec` alone
/// would give a Fortran-ordered array in memory order). None: misaligned
/// (its elements cannot be read as `f64` references).
pub(super) fn c_order<D: Dimension>(a: &Bound<'_, PyArray<f64, D>>) -> Option<Vec<f64>> {
    if a.as_raw_array().as_ptr() as usize % std::mem::align_of::<f64>() != 0 {
        return None;
    }
    if a.is_c_contiguous() {
        if let Ok(v) = a.to_vec() {
            return Some(v);
        }
    }
    Some(a.to_owned_array().iter().copied().collect())
}

/// A start pose (6,) (without a borrow of the array) as the one-row pose list of the core.
pub(super) fn start_pose(p: &Bound<'_, PyArray1<f64>>, strength: f64) -> PyResult<Vec<PoseState>> {
    let v = c_order(p).ok_or_else(|| PyTypeError::new_err("prev: a misaligned array"))?;
    let row = ArrayView2::from_shape((1, v.len()), &v).map_err(|_| Error::Shape {
        arg: "prev",
        expected: "(6,)".into(),
        got: format!("({},)", v.len()),
    })?;
    Ok(poses("prev", &row, strength)?)
}

/// A tracked frame: its result, the next frame's start (None: the track
/// restarts) and the RMS its restart threshold is set from (NaN: none).
pub(super) type Tracked<'py> = (Py<StepResult>, Option<Bound<'py, PyArray1<f64>>>, f64);

/// The track's bookkeeping of a solved frame `fr` with its `flags` (what
/// `Tracker.step` did in Python): a solution with a magnet is the next
/// start; a frame without a magnet reports NaN and keeps its solve as the
/// start when `keep_absent` (a solver that restarts by multi-start when the
/// residual grows), else restarts the track; a non-finite solution restarts
/// it. None: a magnet outside the box of a `bounded` tracker (the caller's
/// bounded re-solve).
pub(super) fn tracked<'py>(
    py: Python<'py>,
    fr: &FrameResult,
    flags: Flags,
    bounded: bool,
    keep_absent: bool,
) -> PyResult<Option<Tracked<'py>>> {
    let s = &fr.state;
    let vals: Vec<f64> = s.position.iter().chain(s.axis.iter()).copied().collect();
    let finite = vals.iter().all(|v| v.is_finite());
    let (fit_ok, present, outside) = if finite { flags } else { (false, false, false) };
    if present && outside && bounded {
        return Ok(None);
    }
    let solved = Array1::from_vec(vals);
    let c6 = fr.covariance6();
    let cov = || Array2::from_shape_fn((6, 6), |(i, j)| c6[(i, j)]);
    let (pose, covariance, next, rms) = if !finite {
        (solved.into_pyarray(py), cov().into_pyarray(py), None, f64::NAN)
    } else if present {
        let next = solved.clone().into_pyarray(py);
        (solved.into_pyarray(py), cov().into_pyarray(py), Some(next), fr.rms)
    } else {
        let nan = Array1::from_elem(6, f64::NAN).into_pyarray(py);
        let nan_cov = Array2::from_elem((6, 6), f64::NAN).into_pyarray(py);
        let next = keep_absent.then(|| solved.into_pyarray(py));
        (nan, nan_cov, next, if keep_absent { fr.rms } else { f64::NAN })
    };
    let res = StepResult {
        pose: pose.into_any().unbind(),
        residual_uT: fr.rms,
        covariance: covariance.into_any().unbind(),
        converged: fr.converged(),
        fit_ok,
        present,
        outside: present && outside,
        covariance_joint: py.None(),
    };
    Ok(Some((Py::new(py, res)?, next, rms)))
}
