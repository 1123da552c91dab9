//! `field_batch` (the field of a source model at every sensor for every pose)
//! and `simulate_model` (the readings of a composed forward model).

use nalgebra::Vector3;
use numpy::ndarray::Array3;
use numpy::{IntoPyArray, PyReadonlyArray2};
use pyo3::prelude::*;

use super::{guarded, vectors2, MagrsError};
use crate::error::Error;
use crate::geometry::PoseState;
use crate::physics::fields::{AnySource, Source};
use crate::physics::model::ForwardModel;

fn fields_of<S: Source>(source: &S, s: &[Vector3<f64>], p: &[PoseState]) -> Result<Vec<f64>, Error> {
    use rayon::prelude::*;
    let n = s.len();
    let mut out = vec![0.0; p.len() * n * 3];
    out.par_chunks_mut(n * 3)
        .zip(p.par_iter())
        .for_each(|(o, ps)| source.fields_at(s, &ps.position, &ps.axis, ps.strength, o));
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
pub(super) fn field_batch<'py>(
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
    let p = super::poses("poses", &poses.as_array(), strength)?;
    if !strength.is_finite() {
        return Err(Error::Invalid {
            arg: "strength",
            message: format!("must be finite, got {strength}"),
        }
        .into());
    }
    let source = AnySource::from_name(model, shape, inner_radius_mm, outer_radius_mm, length_mm)?;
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
/// `magrs.effects`) for reference poses (T, 6) at times (T,) s; optional
/// per-frame reference orientations (T, 4) of the magnet body (FORMAT 1a,
/// NaN rows: the shortest-arc frame). A model of K magnets (`more_magnets`)
/// takes K poses per frame, (T·K, 6) frame-major, and sums their fields.
#[pyfunction]
#[pyo3(signature = (model_json, poses, t, *, orientations = None))]
pub(super) fn simulate_model<'py>(
    py: Python<'py>,
    model_json: &str,
    poses: PyReadonlyArray2<'py, f64>,
    t: numpy::PyReadonlyArray1<'py, f64>,
    orientations: Option<PyReadonlyArray2<'py, f64>>,
) -> PyResult<Bound<'py, numpy::PyArray3<f64>>> {
    let mut model = ForwardModel::from_json(model_json)?;
    let p = super::poses("poses", &poses.as_array(), 1.0)?;
    model.set_frame_orientations(super::frame_orientations(orientations, p.len() / model.n_magnets())?);
    let t: Vec<f64> = t.as_array().iter().copied().collect();
    let n = model.n_sensors();
    let out = py.allow_threads(|| guarded("simulate_model", || model.predict(&p, &t)))?;
    let flat: Vec<f64> = out.iter().flat_map(|b| [b.x, b.y, b.z]).collect();
    let arr = Array3::from_shape_vec((out.len() / n, n, 3), flat).map_err(|e| MagrsError::new_err(e.to_string()))?;
    Ok(arr.into_pyarray(py))
}
