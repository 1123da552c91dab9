//! Localisation of one magnet from one frame of an array: the pose problem
//! (a [`Problem`] for the generic LM), deterministic multi-start, warm-started
//! tracking with fallback, per-frame covariance and parallel batches.
//!
//! Parameterisation (no singularities): magnet centre `p` (mm, 3 unknowns)
//! and the unit axis `u` updated in its tangent plane through the exponential
//! map (2 unknowns), optionally the strength `k` (uT·mm³) and a uniform
//! background field `b0` (uT, 3 unknowns). The tangent dimension is therefore
//! 5, 6, 8 or 9 and is a const generic of the solver.
//!
//! Sensors in their own axes ([`SensorAxes`]): sensor `i` reads in axes
//! rotated by `R_i` against the array (`v_array = R_i v_sensor`), so the
//! modelled reading is `R_iᵀ (B_array(s_i) + b0)`; the Jacobian rows and the
//! linear multi-start seeds are rotated the same way. Per-axis noise sigmas
//! `σ_ia` become weights `σ_ref / σ_ia` with `σ_ref = min σ` (so the
//! covariance `(JᵀWJ)⁻¹ σ_ref²` is the noise covariance), per-axis ranges drop
//! the readings at or beyond them. Without them (all `None`) every weight is
//! 1 and no rotation is applied: results are bit-identical to the plain case.

use std::cell::RefCell;

use nalgebra::{Const, Matrix3, SMatrix, SVector, UnitQuaternion, Vector3};
use rayon::prelude::*;

use super::solver::{solve, LmOptions, Problem, Termination};
use crate::error::{Error, Result};
use crate::geometry::{exp_map, retract_pose, tangent_basis, PoseState};
use crate::physics::fields::{dipole_matrix, Source};
use crate::physics::jacobian::SensorJacobian;
use crate::physics::model::ForwardModel;

/// What is estimated besides the pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Unknowns {
    /// Estimate the dipole strength (else fixed at its given value).
    pub strength: bool,
    /// Estimate a uniform background field (else fixed at its given value).
    pub background: bool,
}

impl Unknowns {
    /// Tangent dimension: 5 pose unknowns plus the optional ones.
    pub fn dim(self) -> usize {
        5 + self.strength as usize + 3 * self.background as usize
    }
}

/// One frame: sensor positions, readings and a per-component weight (0 for a
/// missing or saturated component, `σ_ref / σ_ia` otherwise: 1 for a common
/// sigma).
pub struct Frame<'a> {
    /// Sensor centres, mm.
    pub sensors: &'a [Vector3<f64>],
    /// Readings, uT (NaN where missing), in each sensor's own axes.
    pub readings: &'a [Vector3<f64>],
    /// Component weights.
    pub weights: &'a [Vector3<f64>],
    /// `R_iᵀ` per sensor (array axes -> sensor axes); `None`: every sensor
    /// reads in the array axes.
    pub to_sensor: Option<&'a [Matrix3<f64>]>,
    /// Whether the weights differ from 1 (per-axis sigmas): the reported RMS
    /// is then recomputed unweighted at the solution.
    pub weighted: bool,
}

impl<'a> Frame<'a> {
    /// A frame of sensors reading in the array axes with the given weights
    /// (taken as 0/1 weights: the RMS is `√(cost / used)`).
    pub fn new(sensors: &'a [Vector3<f64>], readings: &'a [Vector3<f64>], weights: &'a [Vector3<f64>]) -> Self {
        Frame {
            sensors,
            readings,
            weights,
            to_sensor: None,
            weighted: false,
        }
    }

    /// The modelled reading of sensor `i` for an array-axes field `b`.
    #[inline]
    fn in_sensor_axes(&self, i: usize, b: Vector3<f64>) -> Vector3<f64> {
        match self.to_sensor {
            None => b,
            Some(rt) => rt[i] * b,
        }
    }
}

/// Per-sensor specifications of a batch beyond the positions, each optional
/// (`None`: identity rotations, the scalar `sigma` and `range` of
/// [`LocalizeOptions`]). Slices have one entry per sensor.
#[derive(Debug, Clone, Copy, Default)]
pub struct SensorAxes<'a> {
    /// `R_i`: rotation from sensor `i`'s own axes to the array axes
    /// (`v_array = R_i v_sensor`); readings are in sensor axes.
    pub rotations: Option<&'a [Matrix3<f64>]>,
    /// Noise sigma per reading axis (sensor axes), uT, finite and > 0.
    pub sigma_uT: Option<&'a [Vector3<f64>]>,
    /// Range per reading axis (sensor axes), uT, > 0 (may be `inf`): a
    /// reading at or beyond it is dropped.
    pub range_uT: Option<&'a [Vector3<f64>]>,
}

impl SensorAxes<'_> {
    /// The smallest sigma (the reference of the weights), or `sigma` when
    /// there are no per-axis sigmas.
    pub fn sigma_ref(&self, sigma: f64) -> f64 {
        match self.sigma_uT {
            None => sigma,
            Some(s) => s.iter().flat_map(|v| v.iter().copied()).fold(f64::INFINITY, f64::min),
        }
    }

    /// Whether component `a` of reading `b` of sensor `i` is usable: finite
    /// and below its range.
    #[inline]
    pub fn usable(&self, range: f64, i: usize, a: usize, b: f64) -> bool {
        let r = match self.range_uT {
            None => range,
            Some(rr) => rr[i][a],
        };
        b.is_finite() && b.abs() < r
    }
}

/// `w ∘ (model − measured)`, exactly 0 where the weight is 0 (so a NaN
/// reading of a missing sensor never leaks into the cost).
#[inline]
pub fn weighted_residual(model: &Vector3<f64>, measured: &Vector3<f64>, w: &Vector3<f64>) -> Vector3<f64> {
    Vector3::from_fn(|a, _| {
        if w[a] != 0.0 {
            (model[a] - measured[a]) * w[a]
        } else {
            0.0
        }
    })
}

/// The pose problem of one frame for a source model.
pub struct PoseProblem<'a, S: Source> {
    source: &'a S,
    frame: &'a Frame<'a>,
    unknowns: Unknowns,
}

impl<'a, S: Source> PoseProblem<'a, S> {
    /// A new pose problem.
    pub fn new(source: &'a S, frame: &'a Frame<'a>, unknowns: Unknowns) -> Self {
        PoseProblem {
            source,
            frame,
            unknowns,
        }
    }
}

impl<S: Source, const P: usize> Problem<Const<P>> for PoseProblem<'_, S> {
    type State = PoseState;

    fn dim(&self) -> Const<P> {
        Const
    }

    fn cost(&self, x: &PoseState) -> f64 {
        let f = self.frame;
        let mut c = 0.0;
        for i in 0..f.sensors.len() {
            let b = self.source.field(&(f.sensors[i] - x.position), &x.axis, x.strength) + x.background;
            let b = f.in_sensor_axes(i, b);
            c += weighted_residual(&b, &f.readings[i], &f.weights[i]).norm_squared();
        }
        c
    }

    fn linearize(&self, x: &PoseState, jtj: &mut SMatrix<f64, P, P>, jtr: &mut SVector<f64, P>) -> f64 {
        debug_assert_eq!(P, self.unknowns.dim());
        let f = self.frame;
        let (e1, e2) = tangent_basis(&x.axis);
        let ik = 5;
        let ib = 5 + self.unknowns.strength as usize;
        jtj.fill(0.0);
        jtr.fill(0.0);
        let mut c = 0.0;
        // the weighted 3 × P Jacobian block of one sensor, by columns
        let mut cols = [Vector3::<f64>::zeros(); P];
        for i in 0..f.sensors.len() {
            let w = &f.weights[i];
            if w.x == 0.0 && w.y == 0.0 && w.z == 0.0 {
                continue;
            }
            let (b, pc) = self
                .source
                .pose_columns(&(f.sensors[i] - x.position), &x.axis, x.strength, &e1, &e2);
            let mut bm = b + x.background;
            cols[..5].copy_from_slice(&pc[..5]);
            if self.unknowns.strength {
                cols[ik] = pc[5];
            }
            if self.unknowns.background {
                for j in 0..3 {
                    cols[ib + j] = Vector3::ith(j, 1.0);
                }
            }
            if let Some(rt) = f.to_sensor {
                // Sensor axes: every array-axes block rotated by R_iᵀ.
                let rt = rt[i];
                bm = rt * bm;
                for col in cols.iter_mut() {
                    *col = rt * *col;
                }
            }
            let r = if w.x == 1.0 && w.y == 1.0 && w.z == 1.0 {
                bm - f.readings[i] // unit weights (equal sigmas, nothing left out): nothing to scale
            } else {
                for col in cols.iter_mut() {
                    *col = col.component_mul(w);
                }
                weighted_residual(&bm, &f.readings[i], w)
            };
            c += r.norm_squared();
            add_block(jtj, jtr, &cols, &r);
        }
        mirror_upper(jtj);
        c
    }

    fn retract(&self, x: &PoseState, d: &SVector<f64, P>) -> PoseState {
        let (e1, e2) = tangent_basis(&x.axis);
        let mut y = *x;
        y.position += Vector3::new(d[0], d[1], d[2]);
        y.axis = exp_map(&x.axis, &(e1 * d[3] + e2 * d[4]));
        if self.unknowns.strength {
            y.strength += d[5];
        }
        if self.unknowns.background {
            let ib = 5 + self.unknowns.strength as usize;
            y.background += Vector3::new(d[ib], d[ib + 1], d[ib + 2]);
        }
        y
    }

    fn state_norm(&self, x: &PoseState) -> f64 {
        // Position in mm and the axis (unit) dominate; strength and background
        // are scaled into comparable magnitudes for the step test only.
        x.position.norm() + 1.0
    }
}

/// Settings of a localisation run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalizeOptions {
    /// What is estimated besides the pose.
    pub unknowns: Unknowns,
    /// Strength to use (fixed, or the starting value when estimated), uT·mm³.
    pub strength: f64,
    /// Workspace box (min corner, max corner), mm, for the multi-start grid.
    pub workspace: [[f64; 3]; 2],
    /// Multi-start grid size along x, y, z.
    pub grid: [usize; 3],
    /// Number of best grid seeds refined by the LM.
    pub n_starts: usize,
    /// Solver settings.
    pub lm: LmOptions,
    /// Noise standard deviation per component (uT), for the covariance (with
    /// per-axis sigmas, [`SensorAxes::sigma_ref`] takes its place).
    pub sigma: f64,
    /// Readings with `|B| >= range` are treated as saturated (dropped); `inf` keeps all.
    pub range: f64,
    /// Multi-start stops at the first converged start with an RMS residual
    /// at most this (uT). Tracking: a warm-started frame whose RMS residual exceeds
    /// `max(restart_rms, 3 × previous RMS)` (or which failed) is retried with multi-start.
    pub restart_rms: f64,
}

impl Default for LocalizeOptions {
    fn default() -> Self {
        LocalizeOptions {
            unknowns: Unknowns::default(),
            strength: 2.53e8,
            workspace: [[-80.0, -80.0, 60.0], [80.0, 80.0, 140.0]],
            grid: [5, 5, 3],
            n_starts: 3,
            lm: LmOptions::default(),
            sigma: 0.3,
            range: f64::INFINITY,
            restart_rms: 3.0,
        }
    }
}

/// Result for one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameResult {
    /// Estimated state.
    pub state: PoseState,
    /// Final cost, `Σ r²` (uT²).
    pub cost: f64,
    /// RMS residual over the used components, uT.
    pub rms: f64,
    /// LM iterations summed over all starts run for this frame.
    pub iterations: usize,
    /// Termination of the chosen start.
    pub termination: Termination,
    /// Number of components used.
    pub n_used: usize,
    /// Whether multi-start was run for this frame.
    pub multistart: bool,
    /// Covariance in the tangent coordinates `[p (3), t (2), k?, b0 (3)?]`,
    /// padded to 9×9 (unused rows/columns are zero).
    pub covariance: SMatrix<f64, 9, 9>,
}

impl FrameResult {
    /// Whether the solver converged.
    pub fn converged(&self) -> bool {
        self.termination.converged()
    }

    /// Covariance of `(x, y, z, mx, my, mz)`: the tangent covariance of the
    /// axis mapped through its basis, `C6 = B C5 Bᵀ` (rank 5: no variance
    /// along the axis itself).
    pub fn covariance6(&self) -> SMatrix<f64, 6, 6> {
        let (e1, e2) = tangent_basis(&self.state.axis);
        let mut b = SMatrix::<f64, 6, 5>::zeros();
        for i in 0..3 {
            b[(i, i)] = 1.0;
            b[(3 + i, 3)] = e1[i];
            b[(3 + i, 4)] = e2[i];
        }
        let c5: SMatrix<f64, 5, 5> = self.covariance.fixed_view::<5, 5>(0, 0).into_owned();
        b * c5 * b.transpose()
    }
}

/// Validate and build the weights of a frame: NaN/inf readings and saturated
/// components get weight 0.
pub fn frame_weights(readings: &[Vector3<f64>], range: f64, weights: &mut [Vector3<f64>]) -> usize {
    frame_weights_axes(readings, range, &SensorAxes::default(), weights)
}

/// [`frame_weights`] with per-sensor specs: a component at or beyond its
/// axis range (or `range` without per-axis ranges) gets weight 0, a usable
/// one `σ_ref / σ_ia` with per-axis sigmas (else 1). Returns the number of
/// usable components.
pub fn frame_weights_axes(
    readings: &[Vector3<f64>],
    range: f64,
    axes: &SensorAxes,
    weights: &mut [Vector3<f64>],
) -> usize {
    let mut used = 0;
    let sigma_ref = axes.sigma_ref(1.0);
    for (i, (w, b)) in weights.iter_mut().zip(readings).enumerate() {
        for a in 0..3 {
            let ok = axes.usable(range, i, a, b[a]);
            w[a] = match (ok, axes.sigma_uT) {
                (false, _) => 0.0,
                (true, None) => 1.0,
                (true, Some(s)) => sigma_ref / s[i][a],
            };
            used += ok as usize;
        }
    }
    used
}

/// Unweighted sum of squared residuals over the used components (weight
/// not 0) of a frame at state `x`, uT².
fn plain_ss<S: Source>(source: &S, frame: &Frame, x: &PoseState) -> f64 {
    let mut ss = 0.0;
    for i in 0..frame.sensors.len() {
        let w = frame.weights[i];
        if w.iter().all(|&v| v == 0.0) {
            continue;
        }
        let b = source.field(&(frame.sensors[i] - x.position), &x.axis, x.strength) + x.background;
        let b = frame.in_sensor_axes(i, b);
        ss += weighted_residual(&b, &frame.readings[i], &w.map(|v| (v != 0.0) as u8 as f64)).norm_squared();
    }
    ss
}

/// `JᵀJ += row rowᵀ` (upper triangle only) and `Jᵀr += row r` for one
/// weighted Jacobian row and its residual.
#[inline]
fn add_row<const P: usize>(jtj: &mut SMatrix<f64, P, P>, jtr: &mut SVector<f64, P>, row: &SVector<f64, P>, r: f64) {
    for i in 0..P {
        let ri = row[i];
        for j in i..P {
            jtj[(i, j)] += ri * row[j];
        }
        jtr[i] += ri * r;
    }
}

/// `JᵀJ += Bᵀ B` (upper triangle only) and `Jᵀr += Bᵀ r` for one sensor's
/// weighted 3 × P Jacobian block `B` (by columns) and its weighted residual.
#[inline]
fn add_block<const P: usize>(
    jtj: &mut SMatrix<f64, P, P>,
    jtr: &mut SVector<f64, P>,
    cols: &[Vector3<f64>; P],
    r: &Vector3<f64>,
) {
    for p in 0..P {
        let cp = &cols[p];
        jtr[p] += cp.dot(r);
        for q in p..P {
            let cq = &cols[q];
            jtj[(p, q)] += cp.x * cq.x + cp.y * cq.y + cp.z * cq.z;
        }
    }
}

/// Copy the upper triangle of a matrix accumulated by [`add_row`] or [`add_block`] onto its lower one.
#[inline]
fn mirror_upper<const P: usize>(jtj: &mut SMatrix<f64, P, P>) {
    for i in 0..P {
        for j in 0..i {
            jtj[(i, j)] = jtj[(j, i)];
        }
    }
}

fn run_lm<S: Source>(
    source: &S,
    frame: &Frame,
    x0: PoseState,
    opts: &LocalizeOptions,
) -> (PoseState, f64, usize, Termination, SMatrix<f64, 9, 9>) {
    macro_rules! go {
        ($p:literal) => {{
            let pb = PoseProblem::new(source, frame, opts.unknowns);
            let rep = solve::<Const<$p>, _>(&pb, x0, &opts.lm);
            let mut cov = SMatrix::<f64, 9, 9>::zeros();
            let inv = rep.jtj.try_inverse();
            if let Some(inv) = inv {
                cov.fixed_view_mut::<$p, $p>(0, 0)
                    .copy_from(&(inv * (opts.sigma * opts.sigma)));
            } else {
                cov.fill(f64::NAN);
            }
            (rep.x, rep.cost, rep.iterations, rep.termination, cov)
        }};
    }
    match (opts.unknowns.strength, opts.unknowns.background) {
        (false, false) => go!(5),
        (true, false) => go!(6),
        (false, true) => go!(8),
        (true, true) => go!(9),
    }
}

/// Normalise a solved state: a negative estimated strength is the same magnet
/// with the axis flipped.
fn canonical(mut s: PoseState) -> PoseState {
    if s.strength < 0.0 {
        s.strength = -s.strength;
        s.axis = -s.axis;
    }
    s
}

/// The multi-start grid over the workspace (x slowest, z fastest; a single
/// point along an axis sits at the middle of the box), into `out`.
pub fn workspace_grid(opts: &LocalizeOptions, out: &mut Vec<Vector3<f64>>) {
    out.clear();
    let [lo, hi] = opts.workspace;
    let lin = |i: usize, n: usize, a: f64, b: f64| {
        if n <= 1 {
            0.5 * (a + b)
        } else {
            a + (b - a) * i as f64 / (n - 1) as f64
        }
    };
    for ix in 0..opts.grid[0] {
        for iy in 0..opts.grid[1] {
            for iz in 0..opts.grid[2] {
                out.push(Vector3::new(
                    lin(ix, opts.grid[0], lo[0], hi[0]),
                    lin(iy, opts.grid[1], lo[1], hi[1]),
                    lin(iz, opts.grid[2], lo[2], hi[2]),
                ));
            }
        }
    }
}

/// Seeds for multi-start: at each grid point over the workspace, the moment
/// vector (and background, if estimated) that best explains the frame is
/// linear and solved in closed form; the `n` grid points with the lowest
/// linear residual become seeds.
pub fn grid_seeds(frame: &Frame, opts: &LocalizeOptions, out: &mut Vec<(f64, PoseState)>) {
    out.clear();
    let mut points = Vec::new();
    workspace_grid(opts, &mut points);
    out.extend(points.iter().filter_map(|c| linear_seed(frame, c, opts)));
    out.sort_by(|a, b| a.0.total_cmp(&b.0));
    out.truncate(opts.n_starts.max(1));
}

/// Linear least squares for the moment `m` (and background `b0`) at a fixed
/// position `c`: minimise `Σ ‖W (G(sᵢ − c) m + b0 − Bᵢ)‖²`.
fn linear_seed(frame: &Frame, c: &Vector3<f64>, opts: &LocalizeOptions) -> Option<(f64, PoseState)> {
    let fit_bg = opts.unknowns.background;
    let mut btb = 0.0;
    let (sol, atb) = if fit_bg {
        let mut ata = SMatrix::<f64, 6, 6>::zeros();
        let mut atb = SVector::<f64, 6>::zeros();
        let mut rows: SMatrix<f64, 3, 6> = SMatrix::zeros();
        for i in 0..frame.sensors.len() {
            let w = frame.weights[i];
            if w.iter().all(|&v| v == 0.0) {
                continue;
            }
            let g: Matrix3<f64> = dipole_matrix(&(frame.sensors[i] - c));
            let rot = frame.to_sensor.map(|rt| rt[i]);
            let g = match rot {
                None => g,
                Some(rt) => rt * g,
            };
            let bb = -weighted_residual(&Vector3::zeros(), &frame.readings[i], &w);
            for a in 0..3 {
                for j in 0..3 {
                    rows[(a, j)] = g[(a, j)] * w[a];
                    rows[(a, 3 + j)] = match rot {
                        None => {
                            if a == j {
                                w[a]
                            } else {
                                0.0
                            }
                        }
                        Some(rt) => rt[(a, j)] * w[a],
                    };
                }
            }
            ata += rows.transpose() * rows;
            atb += rows.transpose() * bb;
            btb += bb.norm_squared();
        }
        (ata.cholesky()?.solve(&atb), atb)
    } else {
        // 3 unknowns: accumulate (W G)ᵀ (W G) directly (G = R_iᵀ G_array in
        // sensor axes).
        let mut ata = Matrix3::<f64>::zeros();
        let mut atb = Vector3::<f64>::zeros();
        for i in 0..frame.sensors.len() {
            let w = frame.weights[i];
            if w.iter().all(|&v| v == 0.0) {
                continue;
            }
            let g: Matrix3<f64> = dipole_matrix(&(frame.sensors[i] - c));
            let g = match frame.to_sensor {
                None => g,
                Some(rt) => rt[i] * g,
            };
            let bb = -weighted_residual(&Vector3::zeros(), &frame.readings[i], &w);
            let wg = Matrix3::from_fn(|a, j| g[(a, j)] * w[a]);
            ata += wg.transpose() * wg;
            atb += wg.transpose() * bb;
            btb += bb.norm_squared();
        }
        let m = ata.cholesky()?.solve(&atb);
        (
            SVector::<f64, 6>::new(m[0], m[1], m[2], 0.0, 0.0, 0.0),
            SVector::<f64, 6>::new(atb[0], atb[1], atb[2], 0.0, 0.0, 0.0),
        )
    };
    // residual = bᵀb − 2 xᵀAᵀb + xᵀAᵀA x = bᵀb − xᵀAᵀb at the optimum
    let res = btb - sol.dot(&atb);
    let m = Vector3::new(sol[0], sol[1], sol[2]);
    let mn = m.norm();
    if !(mn.is_finite() && mn > 0.0) {
        return None;
    }
    let strength = if opts.unknowns.strength { mn } else { opts.strength };
    Some((
        res,
        PoseState {
            position: *c,
            axis: m / mn,
            strength,
            background: if fit_bg {
                Vector3::new(sol[3], sol[4], sol[5])
            } else {
                Vector3::zeros()
            },
        },
    ))
}

fn finish(
    frame_used: usize,
    state: PoseState,
    cost: f64,
    iterations: usize,
    termination: Termination,
    cov: SMatrix<f64, 9, 9>,
    multistart: bool,
) -> FrameResult {
    FrameResult {
        state: canonical(state),
        cost,
        rms: (cost / frame_used.max(1) as f64).sqrt(),
        iterations,
        termination,
        n_used: frame_used,
        multistart,
        covariance: cov,
    }
}

/// Solve one frame from a given start (warm start).
pub fn localize_from<S: Source>(
    source: &S,
    frame: &Frame,
    x0: PoseState,
    opts: &LocalizeOptions,
    used: usize,
) -> FrameResult {
    let (x, cost, it, term, cov) = run_lm(source, frame, x0, opts);
    let mut r = finish(used, x, cost, it, term, cov, false);
    if frame.weighted && cost.is_finite() {
        r.rms = (plain_ss(source, frame, &x) / used.max(1) as f64).sqrt();
    }
    r
}

/// Solve one frame with no prior: deterministic multi-start.
pub fn localize_cold<S: Source>(
    source: &S,
    frame: &Frame,
    opts: &LocalizeOptions,
    used: usize,
    seeds: &mut Vec<(f64, PoseState)>,
) -> FrameResult {
    grid_seeds(frame, opts, seeds);
    let mut best: Option<FrameResult> = None;
    let mut total_it = 0;
    for &(_, s0) in seeds.iter() {
        let r = localize_from(source, frame, s0, opts, used);
        total_it += r.iterations;
        let better = match &best {
            None => true,
            Some(b) => rank(&r) < rank(b),
        };
        if better {
            best = Some(r);
        }
        // A converged start that explains the frame to the expected residual
        // level ends the search (deterministic: seeds are tried in order).
        if r.converged() && r.rms <= opts.restart_rms {
            break;
        }
    }
    let mut out = best.unwrap_or_else(|| nan_result(used));
    out.iterations = total_it;
    out.multistart = true;
    out
}

/// Order candidates: converged and finite first, then by cost.
fn rank(r: &FrameResult) -> (u8, f64) {
    let c = if r.cost.is_finite() { r.cost } else { f64::INFINITY };
    ((!r.cost.is_finite()) as u8, c)
}

fn nan_result(used: usize) -> FrameResult {
    let nan3 = Vector3::repeat(f64::NAN);
    FrameResult {
        state: PoseState {
            position: nan3,
            axis: nan3,
            strength: f64::NAN,
            background: nan3,
        },
        cost: f64::NAN,
        rms: f64::NAN,
        iterations: 0,
        termination: Termination::NonFiniteStart,
        n_used: used,
        multistart: true,
        covariance: SMatrix::repeat(f64::NAN),
    }
}

/// Inputs of a batch: `n` sensors, `t` frames.
pub struct Batch<'a> {
    /// Sensor centres, mm, length `n`.
    pub sensors: &'a [Vector3<f64>],
    /// Readings, uT, frame-major, length `t·n`, in each sensor's own axes.
    pub readings: &'a [Vector3<f64>],
    /// Per-sensor orientations, sigmas and ranges (default: none).
    pub axes: SensorAxes<'a>,
}

impl<'a> Batch<'a> {
    /// A batch of sensors reading in the array axes, with the scalar sigma
    /// and range of the options.
    pub fn new(sensors: &'a [Vector3<f64>], readings: &'a [Vector3<f64>]) -> Self {
        Batch {
            sensors,
            readings,
            axes: SensorAxes::default(),
        }
    }

    /// Number of frames.
    pub fn n_frames(&self) -> usize {
        self.readings.len() / self.sensors.len().max(1)
    }
}

/// Check a batch before solving: finite positions, enough finite readings.
pub fn validate(batch: &Batch, opts: &LocalizeOptions) -> Result<()> {
    let n = batch.sensors.len();
    if n == 0 {
        return Err(Error::Empty {
            arg: "sensor_positions",
        });
    }
    if batch.readings.is_empty() {
        return Err(Error::Empty { arg: "readings" });
    }
    if batch.readings.len() % n != 0 {
        return Err(Error::Shape {
            arg: "readings",
            expected: format!("(T, {n}, 3)"),
            got: format!("{} vectors", batch.readings.len()),
        });
    }
    for (i, s) in batch.sensors.iter().enumerate() {
        if s.iter().any(|v| !v.is_finite()) {
            return Err(Error::NonFinite {
                arg: "sensor_positions",
                what: "sensor positions",
                index: i,
            });
        }
    }
    validate_axes(&batch.axes, n)?;
    if !(opts.strength.is_finite() && opts.strength > 0.0) {
        return Err(Error::Invalid {
            arg: "strength",
            message: format!("must be finite and > 0, got {}", opts.strength),
        });
    }
    let sigma = batch.axes.sigma_ref(opts.sigma);
    if !(sigma.is_finite() && sigma > 0.0) {
        return Err(Error::Invalid {
            arg: "sigma_uT",
            message: format!("must be finite and > 0, got {sigma}"),
        });
    }
    let [lo, hi] = opts.workspace;
    if (0..3).any(|a| !(lo[a].is_finite() && hi[a].is_finite() && lo[a] <= hi[a])) {
        return Err(Error::Invalid {
            arg: "workspace",
            message: "needs finite min <= max on every axis".into(),
        });
    }
    if opts.grid.contains(&0) {
        return Err(Error::Invalid {
            arg: "grid",
            message: "every grid size must be >= 1".into(),
        });
    }
    let unknowns = opts.unknowns.dim();
    for (t, fr) in batch.readings.chunks(n).enumerate() {
        let finite = fr
            .iter()
            .enumerate()
            .map(|(i, b)| (0..3).filter(|&a| batch.axes.usable(opts.range, i, a, b[a])).count())
            .sum::<usize>();
        if finite < unknowns {
            return Err(Error::TooFewReadings {
                frame: t,
                finite,
                unknowns,
            });
        }
    }
    Ok(())
}

fn per_sensor_len<T>(arg: &'static str, v: &[T], n: usize) -> Result<()> {
    if v.len() != n {
        return Err(Error::Shape {
            arg,
            expected: format!("({n}, 3)"),
            got: format!("{} sensors", v.len()),
        });
    }
    Ok(())
}

/// Check the per-sensor specs: one per sensor; rotations finite and proper
/// orthonormal (within 1e-6); sigmas finite and > 0; ranges > 0 (`inf` allowed).
pub fn validate_axes(axes: &SensorAxes, n: usize) -> Result<()> {
    if let Some(rot) = axes.rotations {
        if rot.len() != n {
            return Err(Error::Shape {
                arg: "rotations",
                expected: format!("({n}, 3, 3)"),
                got: format!("{} matrices", rot.len()),
            });
        }
        for (i, r) in rot.iter().enumerate() {
            if r.iter().any(|v| !v.is_finite()) {
                return Err(Error::NonFinite {
                    arg: "rotations",
                    what: "rotation matrices",
                    index: i,
                });
            }
            let err = (r.transpose() * r - Matrix3::identity()).abs().max();
            if err > 1e-6 || r.determinant() <= 0.0 {
                return Err(Error::Invalid {
                    arg: "rotations",
                    message: format!(
                        "sensor {i}: not a proper rotation (|RᵀR − I| = {err:.2e}, det = {:.6})",
                        r.determinant()
                    ),
                });
            }
        }
    }
    if let Some(sig) = axes.sigma_uT {
        per_sensor_len("sigma_uT", sig, n)?;
        for (i, v) in sig.iter().enumerate() {
            if v.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
                return Err(Error::Invalid {
                    arg: "sigma_uT",
                    message: format!("sensor {i}: every sigma must be finite and > 0, got {:?}", v.as_slice()),
                });
            }
        }
    }
    if let Some(rng) = axes.range_uT {
        per_sensor_len("range_uT", rng, n)?;
        for (i, v) in rng.iter().enumerate() {
            if v.iter().any(|r| r.is_nan() || *r <= 0.0) {
                return Err(Error::Invalid {
                    arg: "range_uT",
                    message: format!(
                        "sensor {i}: every range must be > 0 (inf: none), got {:?}",
                        v.as_slice()
                    ),
                });
            }
        }
    }
    Ok(())
}

/// Warm start from `x0` (the previous frame's solution, with its RMS
/// residual `prev_rms`, or a given start), falling back to the multi-start
/// when the solve fails or its residual is abnormal (above
/// `max(restart_rms, 3 × prev_rms)`); the better of the two by [`rank`].
fn localize_warm<S: Source>(
    source: &S,
    frame: &Frame,
    mut x0: PoseState,
    prev_rms: Option<f64>,
    opts: &LocalizeOptions,
    used: usize,
    seeds: &mut Vec<(f64, PoseState)>,
) -> FrameResult {
    if !opts.unknowns.strength {
        x0.strength = opts.strength;
    }
    let warm = localize_from(source, frame, x0, opts, used);
    let limit = opts.restart_rms.max(3.0 * prev_rms.unwrap_or(0.0));
    if warm.converged() && warm.rms <= limit {
        return warm;
    }
    let mut cold = localize_cold(source, frame, opts, used, seeds);
    cold.iterations += warm.iterations;
    if rank(&warm) < rank(&cold) {
        let mut w = warm;
        w.iterations = cold.iterations;
        w.multistart = true;
        w
    } else {
        cold
    }
}

/// Localise a batch of frames.
///
/// * `init`: a start for the first frame (tracking) or for every frame
///   (`init.len() == t`, independent warm starts); `None`: multi-start.
/// * `track`: warm-start each frame from the previous solution, falling back
///   to multi-start when the residual is abnormal. Long tracked batches are
///   split into as many contiguous chunks as there are threads; each chunk
///   head after the first starts with multi-start.
///
/// `parallel = false` solves every frame on the calling thread (no pool
/// hand-off: the lowest latency for one frame per call).
pub fn localize_batch<S: Source>(
    source: &S,
    batch: &Batch,
    init: Option<&[PoseState]>,
    track: bool,
    parallel: bool,
    opts: &LocalizeOptions,
) -> Result<Vec<FrameResult>> {
    validate(batch, opts)?;
    let n = batch.sensors.len();
    let t = batch.n_frames();
    let to_sensor: Option<Vec<Matrix3<f64>>> = batch
        .axes
        .rotations
        .map(|rot| rot.iter().map(|r| r.transpose()).collect());
    let mut local = *opts;
    local.sigma = batch.axes.sigma_ref(opts.sigma);
    let opts = &local;
    if let Some(i) = init {
        if !(i.len() == 1 || i.len() == t) {
            return Err(Error::Shape {
                arg: "init",
                expected: format!("(6,) or ({t}, 6)"),
                got: format!("{} poses", i.len()),
            });
        }
    }
    let solve_frame = |k: usize,
                       prev: Option<(PoseState, f64)>,
                       seeds: &mut Vec<(f64, PoseState)>,
                       weights: &mut Vec<Vector3<f64>>|
     -> FrameResult {
        let readings = &batch.readings[k * n..(k + 1) * n];
        weights.resize(n, Vector3::zeros());
        let used = frame_weights_axes(readings, opts.range, &batch.axes, weights);
        let frame = Frame {
            sensors: batch.sensors,
            readings,
            weights,
            to_sensor: to_sensor.as_deref(),
            weighted: batch.axes.sigma_uT.is_some(),
        };
        let start = match (init, prev) {
            (Some(i), _) if i.len() == t => Some((i[k], None)),
            (_, Some((p, rms))) => Some((p, Some(rms))),
            (Some(i), None) if k == 0 => Some((i[0], None)),
            _ => None,
        };
        match start {
            None => localize_cold(source, &frame, opts, used, seeds),
            Some((x0, prev_rms)) => localize_warm(source, &frame, x0, prev_rms, opts, used, seeds),
        }
    };
    let run_chunk = |range: std::ops::Range<usize>| -> Vec<FrameResult> {
        let mut seeds = Vec::with_capacity(64);
        let mut weights = Vec::with_capacity(n);
        let mut out = Vec::with_capacity(range.len());
        let mut prev: Option<(PoseState, f64)> = None;
        for k in range {
            let r = solve_frame(k, if track { prev } else { None }, &mut seeds, &mut weights);
            prev = if r.cost.is_finite() {
                Some((r.state, r.rms))
            } else {
                None
            };
            out.push(r);
        }
        out
    };
    if !parallel {
        if track {
            return Ok(run_chunk(0..t));
        }
        let mut seeds = Vec::with_capacity(64);
        let mut weights = Vec::with_capacity(n);
        return Ok((0..t).map(|k| solve_frame(k, None, &mut seeds, &mut weights)).collect());
    }
    if track && init.map(|i| i.len() != t).unwrap_or(true) {
        let threads = rayon::current_num_threads().max(1);
        let chunk = t.div_ceil(threads).max(256);
        let chunks: Vec<_> = (0..t).step_by(chunk).map(|s| s..(s + chunk).min(t)).collect();
        let parts: Vec<Vec<FrameResult>> = chunks.into_par_iter().map(run_chunk).collect();
        Ok(parts.into_iter().flatten().collect())
    } else {
        Ok((0..t)
            .into_par_iter()
            .map_init(
                || (Vec::with_capacity(64), Vec::with_capacity(n)),
                |(seeds, weights), k| solve_frame(k, None, seeds, weights),
            )
            .collect())
    }
}

/// How the pose problem of a composed model gets its Jacobian.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ModelJacobian {
    /// The analytic Jacobian of the composed model
    /// ([`ForwardModel::predict_frame_jacobian`]): one pass over the sensors.
    #[default]
    Analytic,
    /// Forward differences in the 5 tangent coordinates ([`pose_jacobian`]):
    /// five more model evaluations per linearisation (the reference path).
    FiniteDifference,
}

/// Per-problem scratch buffers (one frame's readings, Jacobians, residuals).
#[derive(Default)]
struct Scratch {
    buf: Vec<Vector3<f64>>,
    jac: Vec<SensorJacobian>,
}

/// The pose problem of one frame for a composed forward model (a calibrated
/// rig, [`ForwardModel`]): the pose is in the model's reference frame
/// (array pose and marker offset applied by the model). The Jacobian is the
/// model's analytic one ([`ModelJacobian::Analytic`], the default) or a
/// forward difference in the 5 tangent coordinates (steps 1e-4 mm and
/// 1e-6 rad), each column one frame prediction.
pub struct ModelPoseProblem<'a> {
    model: &'a ForwardModel,
    readings: &'a [Vector3<f64>],
    weights: &'a [Vector3<f64>],
    t: f64,
    t0: f64,
    r0: Option<UnitQuaternion<f64>>,
    jacobian: ModelJacobian,
    scratch: RefCell<Scratch>,
}

impl<'a> ModelPoseProblem<'a> {
    /// A frame with weights (`1/σ`, 0 for unused components) at time `t`
    /// (`t0`: the drift's default reference time).
    pub fn new(
        model: &'a ForwardModel,
        readings: &'a [Vector3<f64>],
        weights: &'a [Vector3<f64>],
        t: f64,
        t0: f64,
    ) -> Self {
        let n = readings.len();
        ModelPoseProblem {
            model,
            readings,
            weights,
            t,
            t0,
            r0: None,
            jacobian: ModelJacobian::default(),
            scratch: RefCell::new(Scratch {
                buf: vec![Vector3::zeros(); n],
                jac: Vec::new(),
            }),
        }
    }

    /// The frame's reference orientation of the magnet body (FORMAT 1a), for
    /// the magnet frame of body-fixed terms.
    pub fn oriented(mut self, r0: Option<UnitQuaternion<f64>>) -> Self {
        self.r0 = r0;
        self
    }

    /// Choose how the Jacobian is computed.
    pub fn with_jacobian(mut self, jacobian: ModelJacobian) -> Self {
        self.jacobian = jacobian;
        self
    }

    /// The weighted sum of squares of the readings in `buf` against the frame.
    fn ss(&self, buf: &[Vector3<f64>]) -> f64 {
        buf.iter()
            .zip(self.readings)
            .zip(self.weights)
            .map(|((b, r), w)| weighted_residual(b, r, w).norm_squared())
            .sum()
    }

    /// Normal equations of the finite-difference Jacobian; `buf` holds the
    /// readings at `x`.
    fn normal_fd(&self, x: &PoseState, buf: &[Vector3<f64>], jtj: &mut SMatrix<f64, 5, 5>, jtr: &mut SVector<f64, 5>) {
        let jac = pose_jacobian(self.model, x, self.r0.as_ref(), self.t, self.t0, self.weights, buf);
        for (i, (b, w)) in buf.iter().zip(self.weights).enumerate() {
            let r = weighted_residual(b, &self.readings[i], w);
            for a in 0..3 {
                let row = &jac[3 * i + a];
                *jtj += row * row.transpose();
                *jtr += row * r[a];
            }
        }
    }
}
/// Forward-difference Jacobian of one frame's weighted readings in the 5
/// tangent pose coordinates of [`retract_pose`]: row `3i + a` is
/// `w[i][a] · ∂B[i][a]/∂x` (0 where the weight is 0); `at` holds the model's
/// readings at `x`. Five model evaluations (the exact-body fields dominate the
/// cost); the relative error is about h/r, 1e-6. `r0`: the frame's reference
/// orientation of the magnet body, if known.
pub fn pose_jacobian(
    model: &ForwardModel,
    x: &PoseState,
    r0: Option<&UnitQuaternion<f64>>,
    t: f64,
    t0: f64,
    weights: &[Vector3<f64>],
    at: &[Vector3<f64>],
) -> Vec<SVector<f64, 5>> {
    let n = at.len();
    let mut buf = vec![Vector3::zeros(); n];
    let mut jac = vec![SVector::<f64, 5>::zeros(); 3 * n];
    for j in 0..5 {
        let h = if j < 3 { 1e-4 } else { 1e-6 };
        let mut d = SVector::<f64, 5>::zeros();
        d[j] = h;
        let xp = retract_pose(x, &d);
        model.predict_frame_oriented(&xp.position, &xp.axis, r0, t, t0, &mut buf);
        for i in 0..n {
            for a in 0..3 {
                if weights[i][a] != 0.0 {
                    jac[3 * i + a][j] = (buf[i][a] - at[i][a]) * weights[i][a] / h;
                }
            }
        }
    }
    jac
}

impl Problem<Const<5>> for ModelPoseProblem<'_> {
    type State = PoseState;

    fn dim(&self) -> Const<5> {
        Const
    }

    fn cost(&self, x: &PoseState) -> f64 {
        let mut s = self.scratch.borrow_mut();
        let buf = &mut s.buf;
        self.model
            .predict_frame_oriented(&x.position, &x.axis, self.r0.as_ref(), self.t, self.t0, buf);
        self.ss(buf)
    }

    fn linearize(&self, x: &PoseState, jtj: &mut SMatrix<f64, 5, 5>, jtr: &mut SVector<f64, 5>) -> f64 {
        let mut s = self.scratch.borrow_mut();
        let Scratch { buf, jac } = &mut *s;
        jtj.fill(0.0);
        jtr.fill(0.0);
        let r0 = self.r0.as_ref();
        if self.jacobian == ModelJacobian::FiniteDifference {
            self.model
                .predict_frame_oriented(&x.position, &x.axis, r0, self.t, self.t0, buf);
            self.normal_fd(x, buf, jtj, jtr);
            return self.ss(buf);
        }
        jac.resize(buf.len(), SensorJacobian::zeros());
        self.model
            .predict_frame_jacobian(&x.position, &x.axis, r0, self.t, self.t0, buf, jac);
        let mut c = 0.0;
        for (i, (b, w)) in buf.iter().zip(self.weights).enumerate() {
            if w.iter().all(|&v| v == 0.0) {
                continue;
            }
            let r = weighted_residual(b, &self.readings[i], w);
            c += r.norm_squared();
            // weighted rows: w_a · J[a, :] (rows of weight 0 left out)
            let j = &jac[i];
            for a in 0..3 {
                let wa = w[a];
                if wa == 0.0 {
                    continue;
                }
                let row = SVector::<f64, 5>::from_fn(|k, _| j[(a, k)] * wa);
                add_row(jtj, jtr, &row, r[a]);
            }
        }
        mirror_upper(jtj);
        c
    }

    fn retract(&self, x: &PoseState, d: &SVector<f64, 5>) -> PoseState {
        retract_pose(x, d)
    }

    fn state_norm(&self, x: &PoseState) -> f64 {
        x.position.norm() + 1.0
    }
}

/// Settings of [`localize_with_model_opts`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelLocalizeOptions {
    /// Solver settings.
    pub lm: LmOptions,
    /// How the Jacobian is computed.
    pub jacobian: ModelJacobian,
    /// Frames in parallel (on the current rayon pool), else one after the other.
    pub parallel: bool,
}

impl Default for ModelLocalizeOptions {
    fn default() -> Self {
        ModelLocalizeOptions {
            lm: LmOptions::default(),
            jacobian: ModelJacobian::Analytic,
            parallel: true,
        }
    }
}

/// Localise frames with a composed forward model from given starts (one per
/// frame), in parallel. `weights` are `1/σ` per component (0: unused);
/// returns per frame the solution, the weighted χ², the unweighted RMS
/// residual (uT) over the used components, iterations, termination and the
/// 5x5 tangent covariance `(JᵀJ)⁻¹`.
pub fn localize_with_model(
    model: &ForwardModel,
    readings: &[Vector3<f64>],
    weights: &[Vector3<f64>],
    init: &[PoseState],
    t: &[f64],
    lm: &LmOptions,
) -> Result<Vec<FrameResult>> {
    let opts = ModelLocalizeOptions {
        lm: *lm,
        ..ModelLocalizeOptions::default()
    };
    localize_with_model_opts(model, readings, weights, init, t, &opts)
}

/// [`localize_with_model`] with the Jacobian chosen (the analytic and the
/// finite-difference paths give the same poses within the solver's
/// tolerance).
pub fn localize_with_model_jacobian(
    model: &ForwardModel,
    readings: &[Vector3<f64>],
    weights: &[Vector3<f64>],
    init: &[PoseState],
    t: &[f64],
    lm: &LmOptions,
    jacobian: ModelJacobian,
) -> Result<Vec<FrameResult>> {
    let opts = ModelLocalizeOptions {
        lm: *lm,
        jacobian,
        parallel: true,
    };
    localize_with_model_opts(model, readings, weights, init, t, &opts)
}

/// [`localize_with_model`] with every setting.
pub fn localize_with_model_opts(
    model: &ForwardModel,
    readings: &[Vector3<f64>],
    weights: &[Vector3<f64>],
    init: &[PoseState],
    t: &[f64],
    opts: &ModelLocalizeOptions,
) -> Result<Vec<FrameResult>> {
    let n = model.n_sensors();
    if readings.len() != init.len() * n || weights.len() != readings.len() || t.len() != init.len() {
        return Err(Error::Shape {
            arg: "readings",
            expected: format!(
                "({}, {n}, 3) with weights of the same shape and ({},) times",
                init.len(),
                init.len()
            ),
            got: format!(
                "{} readings, {} weights, {} times",
                readings.len(),
                weights.len(),
                t.len()
            ),
        });
    }
    let t0 = t.first().copied().unwrap_or(0.0);
    let frame = |k: usize| {
        let rd = &readings[k * n..(k + 1) * n];
        let w = &weights[k * n..(k + 1) * n];
        solve_model_frame(model, rd, w, &init[k], t[k], t0, k, opts)
    };
    Ok(if opts.parallel {
        (0..init.len()).into_par_iter().map(frame).collect()
    } else {
        (0..init.len()).map(frame).collect()
    })
}

/// One frame `k` of [`localize_with_model_opts`].
#[allow(clippy::too_many_arguments)]
fn solve_model_frame(
    model: &ForwardModel,
    rd: &[Vector3<f64>],
    w: &[Vector3<f64>],
    init: &PoseState,
    t: f64,
    t0: f64,
    k: usize,
    opts: &ModelLocalizeOptions,
) -> FrameResult {
    let r0 = model.frame_orientation(k).copied();
    let pb = ModelPoseProblem::new(model, rd, w, t, t0)
        .oriented(r0)
        .with_jacobian(opts.jacobian);
    let rep = solve::<Const<5>, _>(&pb, *init, &opts.lm);
    let mut cov = SMatrix::<f64, 9, 9>::zeros();
    match rep.jtj.try_inverse() {
        Some(inv) => cov.fixed_view_mut::<5, 5>(0, 0).copy_from(&inv),
        None => cov.fill(f64::NAN),
    }
    let mut s = pb.scratch.borrow_mut();
    let buf = &mut s.buf;
    model.predict_frame_oriented(&rep.x.position, &rep.x.axis, r0.as_ref(), t, t0, buf);
    let mut ss = 0.0;
    let mut used = 0;
    for i in 0..rd.len() {
        for a in 0..3 {
            if w[i][a] != 0.0 {
                ss += (buf[i][a] - rd[i][a]).powi(2);
                used += 1;
            }
        }
    }
    FrameResult {
        state: rep.x,
        cost: rep.cost,
        rms: (ss / used.max(1) as f64).sqrt(),
        iterations: rep.iterations,
        termination: rep.termination,
        n_used: used,
        multistart: false,
        covariance: cov,
    }
}

/// Track frames with a composed forward model: frame `k` starts from the
/// solution of frame `k − 1` (reference frame); a frame whose warm solve
/// fails (not converged, or an RMS residual above `max(restart_rms, 3 ×
/// previous RMS)`) is solved again from `fallback(k)` and keeps the better of
/// the two (lower cost), as the source tracker does with its multi-start.
/// `fallback(k)`: a start for frame `k` in the reference frame (e.g. the
/// nominal localiser's cold solve), `None` when there is none (the frame then
/// has no solution, NaN, and the next frame asks again). In parallel
/// (`opts.parallel`), the frames are split into one contiguous chunk per
/// worker, each chunk's first frame started from `fallback`.
pub fn track_with_model<F>(
    model: &ForwardModel,
    readings: &[Vector3<f64>],
    weights: &[Vector3<f64>],
    t: &[f64],
    opts: &ModelLocalizeOptions,
    restart_rms: f64,
    fallback: F,
) -> Result<Vec<FrameResult>>
where
    F: Fn(usize) -> Option<PoseState> + Sync,
{
    let n = model.n_sensors();
    let n_frames = t.len();
    if readings.len() != n_frames * n || weights.len() != readings.len() {
        return Err(Error::Shape {
            arg: "readings",
            expected: format!("({n_frames}, {n}, 3) with weights of the same shape"),
            got: format!("{} readings, {} weights", readings.len(), weights.len()),
        });
    }
    let t0 = t.first().copied().unwrap_or(0.0);
    let chunks = if opts.parallel {
        rayon::current_num_threads().clamp(1, n_frames.max(1))
    } else {
        1
    };
    let size = n_frames.div_ceil(chunks).max(1);
    let run = |c: usize| -> Vec<FrameResult> {
        let mut out = Vec::with_capacity(size);
        let mut prev: Option<(PoseState, f64)> = None;
        for k in c * size..((c + 1) * size).min(n_frames) {
            let rd = &readings[k * n..(k + 1) * n];
            let w = &weights[k * n..(k + 1) * n];
            let solve_from = |x: &PoseState| solve_model_frame(model, rd, w, x, t[k], t0, k, opts);
            let warm = prev.map(|(x, rms)| (solve_from(&x), restart_rms.max(3.0 * rms)));
            let res = match warm {
                Some((r, limit)) if r.converged() && r.rms <= limit => r,
                warm => match fallback(k) {
                    Some(x0) => {
                        let mut cold = solve_from(&x0);
                        cold.multistart = true;
                        match warm {
                            Some((r, _)) if rank(&r) < rank(&cold) => FrameResult {
                                iterations: r.iterations + cold.iterations,
                                multistart: true,
                                ..r
                            },
                            Some((r, _)) => FrameResult {
                                iterations: r.iterations + cold.iterations,
                                ..cold
                            },
                            None => cold,
                        }
                    }
                    None => nan_result(w.iter().map(|v| v.iter().filter(|&&x| x != 0.0).count()).sum()),
                },
            };
            let ok = res
                .state
                .position
                .iter()
                .chain(res.state.axis.iter())
                .all(|v| v.is_finite());
            prev = ok.then_some((res.state, res.rms));
            out.push(res);
        }
        out
    };
    Ok(if chunks > 1 {
        (0..chunks).into_par_iter().flat_map_iter(run).collect()
    } else {
        run(0)
    })
}
