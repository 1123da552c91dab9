//! PIRNet lookup-table compensation (`crate::lut`), used by `magrs.lut`:
//! the `LookupTable` class, `lut_corrections` and `slerp` (eq. 13).

use nalgebra::Vector3;
use numpy::ndarray::{Array1, Array2, ArrayView2};
use numpy::{IntoPyArray, PyReadonlyArray2};
use pyo3::prelude::*;

use super::{guarded, pool, vectors2};
use crate::error::Error;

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
pub(super) struct PyLookupTable {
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
pub(super) fn lut_corrections<'py>(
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
pub(super) fn slerp<'py>(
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
        let s = crate::geometry::slerp(&a.normalize(), &b.normalize(), w);
        [s.x, s.y, s.z]
    }));
    Ok(out.into_pyarray(py))
}
