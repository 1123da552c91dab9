//! `FrameSolver`: one live frame per call with a source model (the lean
//! path of `magrs.Tracker.step`). Everything but the frame, the start and
//! the restart threshold is parsed and checked once, when the solver is
//! built; a call returns a tuple (no dict, two small arrays).
//! `ModelSolver`: the same for a composed forward model (model.json), for
//! batches (`localize`, the dict of `localize_model`) and single frames
//! (`solve`, the tuple).

use std::sync::Mutex;

use nalgebra::{DMatrix, DVector, Matrix3, Vector3};
use numpy::ndarray::{Array1, Array2};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use super::localize::{results_dict, rotation_matrices, workspace_box, ScalarOrAxes};
use super::step::{
    frame_vectors, start_pose, tracked, whole_frame_tests, Flags, NullTest, TestsArg, Tracked, WholeFrameTests,
};
use super::{guarded, poses, run_batch, vectors2, vectors3};
use crate::error::Error;
use crate::geometry::PoseState;
use crate::physics::fields::AnySource;
use crate::physics::model::ForwardModel;
use crate::solve::localize::{
    localize_batch, localize_with_model_opts, track_with_model, Batch, FrameResult, LocalizeOptions, ModelJacobian,
    ModelLocalizeOptions, SensorAxes, Unknowns,
};
use crate::solve::solver::LmOptions;

/// One frame's answer: pose (6,), RMS residual (uT), covariance (6, 6),
/// converged, chi-square, components used, null chi-square of the frame.
type FrameAnswer<'py> = (
    Bound<'py, PyArray1<f64>>,
    f64,
    Bound<'py, PyArray2<f64>>,
    bool,
    f64,
    usize,
    f64,
);

/// One tracked frame's answer: pose (6,) as solved, RMS residual (uT),
/// covariance (6, 6), converged, fit_ok, present, outside.
type StepAnswer<'py> = (
    Bound<'py, PyArray1<f64>>,
    f64,
    Bound<'py, PyArray2<f64>>,
    bool,
    bool,
    bool,
    bool,
);

/// A frame with missing or saturated components: pose (6,) as solved, RMS
/// residual (uT), covariance (6, 6), converged, chi-square, components used,
/// null chi-square of the used components and the null fit's rank (the
/// thresholds for these degrees of freedom are the caller's).
type PartialAnswer<'py> = (
    Bound<'py, PyArray1<f64>>,
    f64,
    Bound<'py, PyArray2<f64>>,
    bool,
    f64,
    usize,
    f64,
    usize,
);

/// What `FrameSolver.step` did with a frame.
#[derive(IntoPyObject)]
enum Stepped<'py> {
    /// Solved and tested (a 7-tuple).
    Decided(StepAnswer<'py>),
    /// Solved, tests left to the caller (an 8-tuple).
    Partial(PartialAnswer<'py>),
    /// Too few usable components (an empty tuple).
    NotEnough(()),
}

/// A source-model localiser for one frame per call (see `magrs._core.localize`
/// for the arguments; they are fixed when it is built).
#[pyclass(name = "FrameSolver", module = "magrs._core", frozen)]
pub(super) struct FrameSolver {
    source: AnySource,
    sensors: Vec<Vector3<f64>>,
    rotations: Option<Vec<Matrix3<f64>>>,
    sigma_axes: Option<Vec<Vector3<f64>>>,
    range_axes: Option<Vec<Vector3<f64>>>,
    opts: LocalizeOptions,
    /// `sigma_ref²`: the chi-square is `cost / sigma_ref²`.
    sigma_ref2: f64,
    /// The null chi-square of a complete frame (empty: NaN).
    null: NullTest,
    /// The tests of `step` (None: `step` declines every frame).
    tests: Option<WholeFrameTests>,
    /// `track`: the restart threshold's floor (uT).
    restart_floor_uT: f64,
    /// The null model's weighted design (3N, p) row-major, or empty: with it
    /// `step` solves frames with unused components too.
    null_design: Vec<f64>,
    /// `(min_components, range_uT)`: a frame needs that many components
    /// below that range (the sensor's) to be solved.
    enough: Option<(usize, f64)>,
}

#[pymethods]
impl FrameSolver {
    #[new]
    #[pyo3(signature = (
        sensor_positions, *, strength, model = "dipole", shape = "ring",
        inner_radius_mm = 0.0, outer_radius_mm = 0.0, length_mm = 0.0,
        fit_strength = false, fit_background = false, sigma_uT = ScalarOrAxes::Scalar(0.3),
        range_uT = ScalarOrAxes::Scalar(f64::INFINITY), rotations = None,
        workspace = None, grid = (5, 5, 3), n_starts = 3, max_iterations = 100, null_basis = None,
        null_inv_sigma = None, tests = None, null_design = None, enough = None,
        restart_floor_uT = 3.0
    ))]
    fn new(
        sensor_positions: PyReadonlyArray2<'_, f64>,
        strength: f64,
        model: &str,
        shape: &str,
        inner_radius_mm: f64,
        outer_radius_mm: f64,
        length_mm: f64,
        fit_strength: bool,
        fit_background: bool,
        sigma_uT: ScalarOrAxes<'_>,
        range_uT: ScalarOrAxes<'_>,
        rotations: Option<PyReadonlyArray3<'_, f64>>,
        workspace: Option<PyReadonlyArray2<'_, f64>>,
        grid: (usize, usize, usize),
        n_starts: usize,
        max_iterations: usize,
        null_basis: Option<PyReadonlyArray2<'_, f64>>,
        null_inv_sigma: Option<PyReadonlyArray1<'_, f64>>,
        tests: Option<TestsArg>,
        null_design: Option<PyReadonlyArray2<'_, f64>>,
        enough: Option<(usize, f64)>,
        restart_floor_uT: f64,
    ) -> PyResult<Self> {
        let source = AnySource::from_name(model, shape, inner_radius_mm, outer_radius_mm, length_mm)?;
        let sensors = vectors2("sensor_positions", &sensor_positions.as_array())?;
        let n = sensors.len();
        let (sigma, sigma_axes) = sigma_uT.split("sigma_uT", n, 0.3)?;
        let (range, range_axes) = range_uT.split("range_uT", n, f64::INFINITY)?;
        let rotations = rotations.map(|a| rotation_matrices(&a, n)).transpose()?;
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
                ..LmOptions::default()
            },
            sigma,
            range,
            ..LocalizeOptions::default()
        };
        if let Some(w) = workspace {
            opts.workspace = workspace_box(&w)?;
        }
        let sigma_ref = SensorAxes {
            sigma_uT: sigma_axes.as_deref(),
            ..SensorAxes::default()
        }
        .sigma_ref(sigma);
        let mut solver = FrameSolver {
            source,
            sensors,
            rotations,
            sigma_axes,
            range_axes,
            opts,
            sigma_ref2: sigma_ref * sigma_ref,
            null: NullTest::new(n, null_basis, null_inv_sigma)?,
            tests: tests.map(whole_frame_tests).transpose()?,
            restart_floor_uT,
            null_design: Vec::new(),
            enough,
        };
        if let Some(d) = null_design {
            let d = d.as_array();
            if d.nrows() != 3 * n || d.ncols() == 0 {
                return Err(Error::Shape {
                    arg: "null_design",
                    expected: format!("({}, p)", 3 * n),
                    got: format!("{:?}", d.shape()),
                }
                .into());
            }
            solver.null_design = d.iter().copied().collect();
        }
        // everything but the frame checked now (a frame of zeros: enough readings)
        let zeros = vec![Vector3::zeros(); n];
        crate::solve::localize::validate(&solver.batch(&zeros), &solver.opts)?;
        Ok(solver)
    }

    /// Solve one frame (N, 3) uT (sensor axes), warm-started from `init`
    /// (1, 6) (else multi-start); a warm solve whose RMS exceeds
    /// `restart_rms_uT` (or that fails) is retried by multi-start. Returns
    /// `(pose (6,), residual_uT, covariance (6, 6), converged, chi2, n_used,
    /// null_chi2)` with `null_chi2 = |w|² − |Uᵀw|²` of the frame (`null_basis` U, the
    /// background-only chi-square of `magrs.solve.detect`; NaN without a basis,
    /// not finite when a component is not).
    #[pyo3(signature = (frame, init, restart_rms_uT))]
    fn solve<'py>(
        &self,
        py: Python<'py>,
        frame: PyReadonlyArray2<'py, f64>,
        init: Option<PyReadonlyArray2<'py, f64>>,
        restart_rms_uT: f64,
    ) -> PyResult<FrameAnswer<'py>> {
        let readings = self.readings(&frame)?;
        let init = init
            .map(|a| poses("init", &a.as_array(), self.opts.strength))
            .transpose()?;
        let fr = self.solve_one(py, &readings, init.as_deref(), restart_rms_uT)?;
        let (pose, cov) = pose_and_covariance(py, &fr);
        Ok((
            pose,
            fr.rms,
            cov,
            fr.converged(),
            fr.cost / self.sigma_ref2,
            fr.n_used,
            self.null.chi2(&readings, None),
        ))
    }

    /// Track one frame (N, 3) uT (sensor axes) from `prev` (6,) (else
    /// multi-start) with the frame tests of `tests=` (see `solve` for
    /// `restart_rms_uT`). A frame whose every component is finite and in
    /// range: `(pose (6,) as solved, residual_uT, covariance (6, 6),
    /// converged, fit_ok, present, outside)`. With `null_design` and
    /// `enough`, any other frame: `()` when it has too few usable components,
    /// else `(pose, residual_uT, covariance, converged, chi2, n_used,
    /// null_chi2, null_rank)` (the thresholds of these degrees of freedom
    /// are the caller's). None: the caller takes the general path (no
    /// `tests`, an infinite value, a rank-deficient null fit).
    #[pyo3(signature = (frame, prev, restart_rms_uT))]
    fn step<'py>(
        &self,
        py: Python<'py>,
        frame: PyReadonlyArray2<'py, f64>,
        prev: Option<Bound<'py, PyArray1<f64>>>,
        restart_rms_uT: f64,
    ) -> PyResult<Option<Stepped<'py>>> {
        let readings = self.readings(&frame)?;
        let init = prev.map(|p| start_pose(&p, self.opts.strength)).transpose()?;
        let out = self.outcome(py, &readings, init.as_deref(), restart_rms_uT)?;
        Ok(out.map(|o| o.into_stepped(py, self.sigma_ref2)))
    }

    /// `step` with the track's bookkeeping, for `Tracker.step`: frame
    /// `frame_uT` (N, 3) from `prev` (6,) or None, the restart threshold
    /// `max(restart_floor_uT, 3 × prev_rms_uT)` (the floor when NaN). A
    /// complete frame: `(StepResult, next start (6,) or None, its RMS)` (the
    /// result's pose and covariance NaN without a magnet; None as the start
    /// when the track restarts). Any other answer of `step` as `step` gives
    /// it, and None also for a magnet outside the box when `bounded` (the
    /// caller's bounded re-solve).
    #[pyo3(signature = (frame_uT, prev, prev_rms_uT, bounded))]
    fn track<'py>(
        &self,
        py: Python<'py>,
        frame_uT: Bound<'py, PyArray2<f64>>,
        prev: Option<Bound<'py, PyArray1<f64>>>,
        prev_rms_uT: f64,
        bounded: bool,
    ) -> PyResult<Option<TrackOut<'py>>> {
        let readings = frame_vectors(&frame_uT, self.sensors.len())?;
        let init = prev.map(|p| start_pose(&p, self.opts.strength)).transpose()?;
        let floor = self.restart_floor_uT;
        let restart = if prev_rms_uT.is_nan() || 3.0 * prev_rms_uT < floor {
            floor
        } else {
            3.0 * prev_rms_uT
        };
        let Some(out) = self.outcome(py, &readings, init.as_deref(), restart)? else {
            return Ok(None);
        };
        Ok(match out {
            Outcome::Decided(fr, flags) => tracked(py, &fr, flags, bounded, true)?.map(TrackOut::Done),
            other => Some(TrackOut::Stepped(other.into_stepped(py, self.sigma_ref2))),
        })
    }
}

/// What the core did with a tracked frame (before it becomes Python objects).
enum Outcome {
    /// Solved and tested: `(fit_ok, present, outside)`.
    Decided(FrameResult, Flags),
    /// Solved with unused components: the null chi-square and rank of the used ones.
    Partial(FrameResult, f64, usize),
    /// Too few usable components.
    NotEnough,
}

impl Outcome {
    /// The answer of `FrameSolver.step` (`sigma_ref2`: the chi-square is `cost / sigma_ref2`).
    fn into_stepped(self, py: Python<'_>, sigma_ref2: f64) -> Stepped<'_> {
        match self {
            Outcome::Decided(fr, (fit_ok, present, outside)) => {
                let (pose, cov) = pose_and_covariance(py, &fr);
                Stepped::Decided((pose, fr.rms, cov, fr.converged(), fit_ok, present, outside))
            }
            Outcome::Partial(fr, null, rank) => {
                let (pose, cov) = pose_and_covariance(py, &fr);
                let chi2 = fr.cost / sigma_ref2;
                Stepped::Partial((pose, fr.rms, cov, fr.converged(), chi2, fr.n_used, null, rank))
            }
            Outcome::NotEnough => Stepped::NotEnough(()),
        }
    }
}

/// `FrameSolver.track`'s answer.
#[derive(IntoPyObject)]
enum TrackOut<'py> {
    /// A complete frame, solved, tested and booked (a 3-tuple).
    Done(Tracked<'py>),
    /// What `step` returns for any other frame.
    Stepped(Stepped<'py>),
}

impl FrameSolver {
    /// A frame solved from `init` (else multi-start) and tested (see
    /// `step`); None: the general path's (no tests, an infinite value, a
    /// null fit whose rank cannot be told).
    fn outcome(
        &self,
        py: Python<'_>,
        readings: &[Vector3<f64>],
        init: Option<&[PoseState]>,
        restart_rms_uT: f64,
    ) -> PyResult<Option<Outcome>> {
        let Some(tests) = self.tests else {
            return Ok(None);
        };
        let axes = self.batch(readings).axes;
        let usable = |i: usize, a: usize, v: f64| axes.usable(self.opts.range, i, a, v);
        // one pass: every component usable? any infinite? how many within `enough`'s range?
        let (mut all_usable, mut infinite, mut n_in) = (true, false, 0usize);
        let enough_range = self.enough.map_or(f64::INFINITY, |(_, r)| r);
        for (i, b) in readings.iter().enumerate() {
            for a in 0..3 {
                let v = b[a];
                all_usable &= usable(i, a, v);
                infinite |= v.is_infinite();
                n_in += (v.abs() < enough_range) as usize;
            }
        }
        if let Some((min_components, _)) = self.enough {
            if infinite {
                return Ok(None); // the general path says what is wrong
            }
            if n_in < min_components {
                return Ok(Some(Outcome::NotEnough));
            }
        }
        let mut partial_null = None;
        if !all_usable {
            if self.enough.is_none() || self.null_design.is_empty() {
                return Ok(None);
            }
            let used: Vec<bool> = (0..3 * readings.len())
                .map(|k| usable(k / 3, k % 3, readings[k / 3][k % 3]))
                .collect();
            partial_null = match self.partial_null(readings, &used) {
                None => return Ok(None),
                some => some,
            };
        }
        let fr = self.solve_one(py, readings, init, restart_rms_uT)?;
        if let Some((null, rank)) = partial_null {
            return Ok(Some(Outcome::Partial(fr, null, rank)));
        }
        let c = fr.state.position;
        if !(c.iter().chain(fr.state.axis.iter()).all(|v| v.is_finite())) {
            return Ok(Some(Outcome::Decided(fr, (false, false, false))));
        }
        let flags = tests.assess(fr.cost / self.sigma_ref2, fr.n_used, self.null.chi2(readings, None), &c);
        Ok(Some(Outcome::Decided(fr, flags)))
    }
}

/// The pose (6,) and covariance (6, 6) of a solved frame as numpy arrays.
fn pose_and_covariance<'py>(
    py: Python<'py>,
    fr: &FrameResult,
) -> (Bound<'py, PyArray1<f64>>, Bound<'py, PyArray2<f64>>) {
    let s = &fr.state;
    let pose = Array1::from_iter(s.position.iter().chain(s.axis.iter()).copied());
    let c6 = fr.covariance6();
    let cov = Array2::from_shape_fn((6, 6), |(i, j)| c6[(i, j)]);
    (pose.into_pyarray(py), cov.into_pyarray(py))
}

impl FrameSolver {
    /// The frame (N, 3) as vectors, its shape checked.
    fn readings(&self, frame: &PyReadonlyArray2<'_, f64>) -> Result<Vec<Vector3<f64>>, Error> {
        let readings = vectors2("frame", &frame.as_array())?;
        if readings.len() != self.sensors.len() {
            return Err(Error::Shape {
                arg: "frame",
                expected: format!("({}, 3)", self.sensors.len()),
                got: format!("{:?}", frame.as_array().shape()),
            });
        }
        Ok(readings)
    }

    /// One frame solved from `init` (else multi-start), the GIL released.
    fn solve_one(
        &self,
        py: Python<'_>,
        readings: &[Vector3<f64>],
        init: Option<&[PoseState]>,
        restart_rms_uT: f64,
    ) -> PyResult<FrameResult> {
        let mut opts = self.opts;
        opts.restart_rms = restart_rms_uT;
        let mut res = py.allow_threads(|| {
            guarded("FrameSolver.solve", || {
                let batch = self.batch(readings);
                match &self.source {
                    AnySource::Dipole(d) => localize_batch(d, &batch, init, false, false, &opts),
                    AnySource::Body(b) => localize_batch(b, &batch, init, false, false, &opts),
                }
            })
        })?;
        Ok(res.swap_remove(0))
    }

    /// The null chi-square and rank of the least-squares null fit to the
    /// used components (`usable`, 3N) of a frame: `|w|² − |U_rᵀw|²` with
    /// `w = b / σ` and `U_r` the left singular vectors of the used rows of the
    /// weighted design whose singular values exceed `1e-10` of the largest
    /// (as `magrs.solve.detect` does, by an SVD of those rows). None when a
    /// singular value is too close to that cut to tell.
    fn partial_null(&self, readings: &[Vector3<f64>], usable: &[bool]) -> Option<(f64, usize)> {
        let m = 3 * readings.len();
        let p = self.null_design.len() / m;
        let rows: Vec<usize> = (0..m).filter(|&k| usable[k]).collect();
        if rows.is_empty() {
            return Some((0.0, 0));
        }
        let comps: Vec<f64> = readings.iter().flat_map(|v| v.iter().copied()).collect();
        let a = DMatrix::<f64>::from_fn(rows.len(), p, |r, j| self.null_design[rows[r] * p + j]);
        let w = DVector::<f64>::from_iterator(rows.len(), rows.iter().map(|&k| comps[k] * self.null.inv_sigma[k]));
        let ww = w.norm_squared();
        let svd = a.svd(true, false);
        let u = svd.u?;
        let top = svd.singular_values.max();
        if top.is_nan() || top <= 0.0 {
            return Some((ww, 0));
        }
        let mut chi2 = ww;
        let mut rank = 0;
        for (i, &sv) in svd.singular_values.iter().enumerate() {
            let ratio = sv / top;
            if ratio > 1e-12 && ratio < 1e-8 {
                return None;
            }
            if ratio > 1e-10 {
                rank += 1;
                let c = u.column(i).dot(&w);
                chi2 -= c * c;
            }
        }
        Some((chi2.max(0.0), rank))
    }

    fn batch<'a>(&'a self, readings: &'a [Vector3<f64>]) -> Batch<'a> {
        Batch {
            sensors: &self.sensors,
            readings,
            axes: SensorAxes {
                rotations: self.rotations.as_deref(),
                sigma_uT: self.sigma_axes.as_deref(),
                range_uT: self.range_axes.as_deref(),
            },
        }
    }
}

/// A composed forward model (model.json) parsed, validated and composed
/// once (sensor points, response matrices, faults and clipping levels), then
/// solved for as many batches or single frames as the caller likes: what
/// `localize_model` does per call, without re-reading the JSON.
#[pyclass(name = "ModelSolver", module = "magrs._core", frozen)]
pub(super) struct ModelSolver {
    model: ForwardModel,
    opts: ModelLocalizeOptions,
    /// What `step` needs (None: `step` declines every frame).
    track: Option<ModelTrack>,
}

/// `ModelSolver.step`'s fixed part: the tests of a complete frame, the null
/// chi-square of the readings less the model's known background, the
/// weights of a frame whose every component is below `clip_at_uT`.
struct ModelTrack {
    null: NullTest,
    tests: WholeFrameTests,
    background: Vec<Vector3<f64>>,
    weights: Vec<Vector3<f64>>,
    clip_at_uT: f64,
}

/// The Jacobian of a name (`"analytic"` or `"finite_difference"`).
fn jacobian_of(name: &str) -> Result<ModelJacobian, Error> {
    match name {
        "analytic" => Ok(ModelJacobian::Analytic),
        "finite_difference" => Ok(ModelJacobian::FiniteDifference),
        other => Err(Error::Invalid {
            arg: "jacobian",
            message: format!("expected \"analytic\" or \"finite_difference\", got {other:?}"),
        }),
    }
}

#[pymethods]
impl ModelSolver {
    #[new]
    #[pyo3(signature = (
        model_json, *, max_iterations = 100, jacobian = "analytic", null_basis = None, null_inv_sigma = None,
        tests = None, null_background_uT = None, full_weights = None, clip_at_uT = f64::NEG_INFINITY
    ))]
    fn new(
        model_json: &str,
        max_iterations: usize,
        jacobian: &str,
        null_basis: Option<PyReadonlyArray2<'_, f64>>,
        null_inv_sigma: Option<PyReadonlyArray1<'_, f64>>,
        tests: Option<TestsArg>,
        null_background_uT: Option<PyReadonlyArray2<'_, f64>>,
        full_weights: Option<PyReadonlyArray2<'_, f64>>,
        clip_at_uT: f64,
    ) -> PyResult<Self> {
        let model = ForwardModel::from_json(model_json)?;
        if model.n_magnets() > 1 {
            return Err(Error::Invalid {
                arg: "model_json",
                message: format!(
                    "a model of {} magnets (more_magnets): the calibrated localiser solves one magnet's pose",
                    model.n_magnets()
                ),
            }
            .into());
        }
        if max_iterations == 0 {
            return Err(Error::Invalid {
                arg: "max_iterations",
                message: "must be >= 1".into(),
            }
            .into());
        }
        let opts = ModelLocalizeOptions {
            lm: LmOptions {
                max_iterations,
                ..LmOptions::default()
            },
            jacobian: jacobian_of(jacobian)?,
            parallel: true,
        };
        let n = model.n_sensors();
        let null = NullTest::new(n, null_basis, null_inv_sigma)?;
        let track = match (tests, null_background_uT, full_weights) {
            (None, None, None) => None,
            (Some(t), Some(bg), Some(w)) if !null.is_empty() => Some(ModelTrack {
                null,
                tests: whole_frame_tests(t)?,
                background: sensor_vectors("null_background_uT", &bg, n)?,
                weights: sensor_vectors("full_weights", &w, n)?,
                clip_at_uT,
            }),
            _ => {
                return Err(Error::Invalid {
                    arg: "tests",
                    message: "tests, null_basis, null_inv_sigma, null_background_uT and full_weights go together"
                        .into(),
                }
                .into())
            }
        };
        Ok(ModelSolver { model, opts, track })
    }

    /// Number of sensors of the model.
    #[getter]
    fn n_sensors(&self) -> usize {
        self.model.n_sensors()
    }

    /// `localize_model` with this model: frames (T, N, 3) with weights
    /// (T, N, 3), starts (T, 6) in the array frame (or, with
    /// `init_in_array_frame=False`, the reference frame), times (T,);
    /// `orientations` (T, 4) per-frame body orientations; `threads` as for
    /// `localize` (None: every core). Returns the results dict of
    /// `localize_model`.
    #[pyo3(signature = (readings, weights, init, t, *, init_in_array_frame = true, orientations = None, threads = None))]
    #[allow(clippy::too_many_arguments)]
    fn localize<'py>(
        &self,
        py: Python<'py>,
        readings: PyReadonlyArray3<'py, f64>,
        weights: PyReadonlyArray3<'py, f64>,
        init: PyReadonlyArray2<'py, f64>,
        t: PyReadonlyArray1<'py, f64>,
        init_in_array_frame: bool,
        orientations: Option<PyReadonlyArray2<'py, f64>>,
        threads: Option<usize>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let n = self.model.n_sensors();
        let r = vectors3("readings", &readings.as_array(), n)?;
        let w = vectors3("weights", &weights.as_array(), n)?;
        let mut x0 = poses("init", &init.as_array(), 1.0)?;
        let t: Vec<f64> = t.as_array().iter().copied().collect();
        let oriented = super::frame_orientations(orientations, x0.len())?;
        let with_orientations;
        // the kept model has no per-frame orientations; a copy gets them
        let model = match oriented {
            None => &self.model,
            o => {
                let mut m = self.model.clone();
                m.set_frame_orientations(o);
                with_orientations = m;
                &with_orientations
            }
        };
        if init_in_array_frame {
            for (k, s) in x0.iter_mut().enumerate() {
                let (p, u) = model.reference_pose_oriented(&s.position, &s.axis, model.frame_orientation(k));
                s.position = p;
                s.axis = u;
            }
        }
        let res = py.allow_threads(|| {
            guarded("ModelSolver.localize", || {
                run_batch(threads, x0.len(), |parallel| {
                    let opts = ModelLocalizeOptions { parallel, ..self.opts };
                    localize_with_model_opts(model, &r, &w, &x0, &t, &opts)
                })
            })
        })?;
        let d = results_dict(py, &res)?;
        d.set_item("chi2", d.get_item("cost")?)?;
        Ok(d)
    }

    /// Track frames (T, N, 3) with weights (T, N, 3) at times (T,): each
    /// frame starts from the previous frame's solution; a frame whose warm
    /// solve fails (not converged, or an RMS above `max(restart_rms_uT, 3 ×
    /// the previous RMS)`), the first frame and the first of each worker's
    /// chunk start from `fallback(k)`: a pose (6,) in the array frame (the
    /// nominal localiser's solve of frame `k`), or None (the frame then has no
    /// solution). Returns the results dict of `localize`.
    #[pyo3(signature = (readings, weights, t, fallback, *, restart_rms_uT = 3.0, threads = None))]
    #[allow(clippy::too_many_arguments)]
    fn track<'py>(
        &self,
        py: Python<'py>,
        readings: PyReadonlyArray3<'py, f64>,
        weights: PyReadonlyArray3<'py, f64>,
        t: PyReadonlyArray1<'py, f64>,
        fallback: PyObject,
        restart_rms_uT: f64,
        threads: Option<usize>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let n = self.model.n_sensors();
        let r = vectors3("readings", &readings.as_array(), n)?;
        let w = vectors3("weights", &weights.as_array(), n)?;
        let t: Vec<f64> = t.as_array().iter().copied().collect();
        if !fallback.bind(py).is_callable() {
            return Err(Error::Invalid {
                arg: "fallback",
                message: "expected a callable k -> pose (6,) or None".into(),
            }
            .into());
        }
        let failure: Mutex<Option<PyErr>> = Mutex::new(None);
        let model = &self.model;
        let start = |k: usize| -> Option<PoseState> {
            let got = Python::with_gil(|py| -> PyResult<Option<Vec<f64>>> {
                let v = fallback.call1(py, (k,))?;
                if v.is_none(py) {
                    return Ok(None);
                }
                Ok(Some(v.extract::<Vec<f64>>(py)?))
            });
            match got {
                Ok(Some(v)) if v.len() == 6 && v.iter().all(|x| x.is_finite()) => {
                    let u = Vector3::new(v[3], v[4], v[5]);
                    if u.norm() == 0.0 {
                        return None;
                    }
                    let (p, u) = model.reference_pose_oriented(&Vector3::new(v[0], v[1], v[2]), &u.normalize(), None);
                    Some(PoseState {
                        position: p,
                        axis: u,
                        strength: 1.0,
                        background: Vector3::zeros(),
                    })
                }
                Ok(_) => None,
                Err(e) => {
                    let mut f = failure.lock().unwrap_or_else(|p| p.into_inner());
                    f.get_or_insert(e);
                    None
                }
            }
        };
        let res = py.allow_threads(|| {
            guarded("ModelSolver.track", || {
                run_batch(threads, t.len(), |parallel| {
                    let opts = ModelLocalizeOptions { parallel, ..self.opts };
                    track_with_model(model, &r, &w, &t, &opts, restart_rms_uT, start)
                })
            })
        })?;
        if let Some(e) = failure.into_inner().unwrap_or_else(|p| p.into_inner()) {
            return Err(e);
        }
        let d = results_dict(py, &res)?;
        d.set_item("chi2", d.get_item("cost")?)?;
        Ok(d)
    }

    /// One frame (N, 3) with weights (N, 3) at time `t_s`, from `init` (6,)
    /// in the model's reference frame, on the calling thread. Returns
    /// `(pose (6,), residual_uT, covariance (6, 6), converged, chi2, n_used,
    /// nan)` (the answer tuple of `FrameSolver.solve`; chi2 the weighted cost).
    #[pyo3(signature = (frame, weights, init, t_s = 0.0))]
    fn solve<'py>(
        &self,
        py: Python<'py>,
        frame: PyReadonlyArray2<'py, f64>,
        weights: PyReadonlyArray2<'py, f64>,
        init: PyReadonlyArray1<'py, f64>,
        t_s: f64,
    ) -> PyResult<FrameAnswer<'py>> {
        let n = self.model.n_sensors();
        let r = vectors2("frame", &frame.as_array())?;
        let w = vectors2("weights", &weights.as_array())?;
        for (arg, v) in [("frame", &r), ("weights", &w)] {
            if v.len() != n {
                return Err(Error::Shape {
                    arg,
                    expected: format!("({n}, 3)"),
                    got: format!("({}, 3)", v.len()),
                }
                .into());
            }
        }
        let i = init.as_array();
        let x0 = poses(
            "init",
            &i.view()
                .into_shape_with_order((1, i.len()))
                .map_err(|_| shape_err(i.len()))?,
            1.0,
        )?;
        let opts = ModelLocalizeOptions {
            parallel: false,
            ..self.opts
        };
        let res = py.allow_threads(|| {
            guarded("ModelSolver.solve", || {
                localize_with_model_opts(&self.model, &r, &w, &x0, &[t_s], &opts)
            })
        })?;
        let fr = &res[0];
        let c6 = fr.covariance6();
        Ok((
            pose_array(fr).into_pyarray(py),
            fr.rms,
            Array2::from_shape_fn((6, 6), |(i, j)| c6[(i, j)]).into_pyarray(py),
            fr.converged(),
            fr.cost,
            fr.n_used,
            f64::NAN,
        ))
    }

    /// One warm frame `frame_uT` (N, 3) at time `t_s` from `prev` (6,) in the
    /// model's reference frame, solved with the full weights and tested in
    /// the core (the `tests` given when it was built): `(StepResult, next
    /// start (6,) or None, its RMS)` as `FrameSolver.track` gives them, but
    /// a frame without a magnet restarts the track (the next frame is solved
    /// cold: a warm solve here has no multi-start to fall back on). None
    /// (the caller's general path): no tests, a component not below
    /// `clip_at_uT` (or not finite), or a magnet outside the box when
    /// `bounded`.
    #[pyo3(signature = (frame_uT, prev, t_s, bounded))]
    fn step<'py>(
        &self,
        py: Python<'py>,
        frame_uT: Bound<'py, PyArray2<f64>>,
        prev: Bound<'py, PyArray1<f64>>,
        t_s: f64,
        bounded: bool,
    ) -> PyResult<Option<Tracked<'py>>> {
        let Some(tk) = &self.track else {
            return Ok(None);
        };
        let r = frame_vectors(&frame_uT, self.model.n_sensors())?;
        if !r.iter().all(|b| b.iter().all(|v| v.abs() < tk.clip_at_uT)) {
            return Ok(None);
        }
        let x0 = start_pose(&prev, 1.0)?;
        let opts = ModelLocalizeOptions {
            parallel: false,
            ..self.opts
        };
        let res = py.allow_threads(|| {
            guarded("ModelSolver.step", || {
                localize_with_model_opts(&self.model, &r, &tk.weights, &x0, &[t_s], &opts)
            })
        })?;
        let fr = &res[0];
        let c = fr.state.position;
        let flags = if c.iter().chain(fr.state.axis.iter()).all(|v| v.is_finite()) {
            tk.tests
                .assess(fr.cost, fr.n_used, tk.null.chi2(&r, Some(&tk.background)), &c)
        } else {
            (false, false, false)
        };
        tracked(py, fr, flags, bounded, false)
    }
}

/// An (N, 3) array of per-sensor vectors, its shape checked.
fn sensor_vectors(arg: &'static str, a: &PyReadonlyArray2<'_, f64>, n: usize) -> Result<Vec<Vector3<f64>>, Error> {
    let v = vectors2(arg, &a.as_array())?;
    if v.len() != n {
        return Err(Error::Shape {
            arg,
            expected: format!("({n}, 3)"),
            got: format!("{:?}", a.as_array().shape()),
        });
    }
    Ok(v)
}

fn shape_err(len: usize) -> Error {
    Error::Shape {
        arg: "init",
        expected: "(6,)".into(),
        got: format!("({len},)"),
    }
}

/// The (6,) pose of a frame result (position, axis).
fn pose_array(fr: &FrameResult) -> Array1<f64> {
    Array1::from_iter((0..6).map(|k| {
        if k < 3 {
            fr.state.position[k]
        } else {
            fr.state.axis[k - 3]
        }
    }))
}
