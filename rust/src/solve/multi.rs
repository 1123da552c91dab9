//! Localisation of K magnets at once from one frame of an array.
//!
//! The fields add: the modelled reading of sensor `i` is
//! `R_iᵀ (Σ_j B_j(s_i − p_j; u_j, k_j) + b0)`. The unknowns are stacked,
//! magnet after magnet: `[p_0 (3), t_0 (2), p_1, t_1, …, k_0…k_{K−1}?, b0?]`
//! (the axes updated in their tangent planes, the strengths when fitted, one
//! shared uniform background when fitted); the generic LM of
//! [`super::solver`] solves them with a run-time dimension and the analytic
//! Jacobians of each magnet's [`Source`].
//!
//! * **Cold start without K nested grids**: the single-magnet multi-start
//!   ([`grid_seeds`], strength free) finds the strongest magnet; its field is
//!   subtracted and the next one is found on the residual, and so on; the K
//!   poses then start the joint LM. This chain is repeated from the best few
//!   seeds of the first magnet (`n_seeds`), stopping at the first joint
//!   solution at the noise floor; the best by cost is kept.
//! * **Tracking** warm-starts the joint LM from the previous frame, so the
//!   identities given by the start are kept (no swap when two magnets cross).
//!   A frame whose residual is abnormal re-finds one magnet at a time on the
//!   residual of the others (a multi-start per magnet), then, if still lost,
//!   solves cold and matches the identities to the previous frame (the
//!   permutation of interchangeable magnets nearest to it).
//! * Identical magnets have no labels in a cold solve: their order is
//!   arbitrary (compare by the best permutation). Magnets of different
//!   nominal strengths are assigned by their fitted strengths.
//!
//! Sensor axes, per-axis sigmas and ranges act exactly as in
//! [`super::localize`] (the same [`Frame`] weights and rotations).

use nalgebra::{Const, DMatrix, DVector, Dyn, SMatrix, SVector, Vector3};
use rayon::prelude::*;

use super::localize::{
    frame_weights_axes, grid_seeds, localize_from, validate, weighted_residual, workspace_grid, Batch, Frame,
    LocalizeOptions, Unknowns,
};
use super::solver::{solve, LmReport, Problem, Termination};
use crate::error::{Error, Result};
use crate::geometry::{exp_map, tangent_basis, PoseState};
use crate::physics::fields::{dipole_matrix, Dipole, Source};

/// Initial LM damping of a warm-started (tracked) frame.
pub const WARM_DAMPING: f64 = 1e-5;

/// The most magnets one solve takes (permutation matching is exhaustive).
pub const MAX_MAGNETS: usize = 8;

/// Settings of a K-magnet localisation run.
#[derive(Debug, Clone, PartialEq)]
pub struct MultiOptions {
    /// The single-magnet settings: `unknowns.strength` fits one strength per
    /// magnet, `unknowns.background` one shared background; workspace, grid,
    /// `n_starts`, LM, sigma, range and `restart_rms` as for one magnet
    /// (`strength` is unused: see `strengths`).
    pub base: LocalizeOptions,
    /// Nominal (or starting) strength of each magnet, uT·mm³ (length K).
    pub strengths: Vec<f64>,
    /// Interchangeable magnets share a group id (length K): identity matching
    /// only permutes within a group.
    pub groups: Vec<usize>,
    /// Cold solves: seeds of the first magnet tried as chain heads.
    pub n_seeds: usize,
}

impl MultiOptions {
    /// Options for `strengths.len()` magnets, all interchangeable.
    pub fn new(base: LocalizeOptions, strengths: Vec<f64>) -> Self {
        let k = strengths.len();
        MultiOptions {
            base,
            strengths,
            groups: vec![0; k],
            n_seeds: 3,
        }
    }

    /// Number of magnets K.
    pub fn k(&self) -> usize {
        self.strengths.len()
    }

    /// Tangent dimension: `5K (+K strengths) (+3 background)`.
    pub fn dim(&self) -> usize {
        dim(self.k(), self.base.unknowns)
    }
}

fn dim(k: usize, u: Unknowns) -> usize {
    5 * k + k * u.strength as usize + 3 * u.background as usize
}

/// The state of K magnets: each pose and strength (`PoseState::background`
/// unused), and the shared background.
#[derive(Debug, Clone, PartialEq)]
pub struct MultiState {
    /// One state per magnet.
    pub magnets: Vec<PoseState>,
    /// Uniform background field, uT.
    pub background: Vector3<f64>,
}

/// Result for one frame.
#[derive(Debug, Clone)]
pub struct MultiResult {
    /// Estimated state.
    pub state: MultiState,
    /// Final cost `Σ r²` (weighted residuals, uT²).
    pub cost: f64,
    /// RMS residual over the used components, uT (unweighted).
    pub rms: f64,
    /// LM iterations summed over every solve run for this frame.
    pub iterations: usize,
    /// Termination of the chosen joint solve.
    pub termination: Termination,
    /// Number of components used.
    pub n_used: usize,
    /// Whether a multi-start (cold or fallback) was run.
    pub multistart: bool,
    /// Covariance in the tangent coordinates (dimension [`MultiOptions::dim`]).
    pub covariance: DMatrix<f64>,
}

impl MultiResult {
    /// Whether the joint solve converged.
    pub fn converged(&self) -> bool {
        self.termination.converged()
    }

    /// The joint covariance of `(x, y, z, mx, my, mz)` of every magnet,
    /// `6K × 6K`: the tangent covariance mapped through each axis's basis
    /// (`B C Bᵀ`, strengths and background marginalised).
    pub fn covariance6(&self) -> DMatrix<f64> {
        let k = self.state.magnets.len();
        let d = self.covariance.nrows();
        let mut b = DMatrix::<f64>::zeros(6 * k, d);
        for (j, m) in self.state.magnets.iter().enumerate() {
            let (e1, e2) = tangent_basis(&m.axis);
            for a in 0..3 {
                b[(6 * j + a, 5 * j + a)] = 1.0;
                b[(6 * j + 3 + a, 5 * j + 3)] = e1[a];
                b[(6 * j + 3 + a, 5 * j + 4)] = e2[a];
            }
        }
        &b * &self.covariance * b.transpose()
    }

    fn rank(&self) -> (u8, f64) {
        let c = if self.cost.is_finite() {
            self.cost
        } else {
            f64::INFINITY
        };
        ((!self.cost.is_finite()) as u8, c)
    }
}

/// The joint problem of one frame for K sources.
pub struct MultiProblem<'a> {
    sources: &'a [&'a dyn Source],
    frame: &'a Frame<'a>,
    unknowns: Unknowns,
}

impl<'a> MultiProblem<'a> {
    /// A new joint problem (one source per magnet).
    pub fn new(sources: &'a [&'a dyn Source], frame: &'a Frame<'a>, unknowns: Unknowns) -> Self {
        MultiProblem {
            sources,
            frame,
            unknowns,
        }
    }

    /// Modelled field of sensor `i` in its own axes.
    fn model(&self, x: &MultiState, i: usize) -> Vector3<f64> {
        model_reading(self.sources, self.frame, x, i)
    }

    /// Modelled field of sensor `i` in its own axes (returned) and its unweighted
    /// 3 × n Jacobian block by columns (`jb`, length n), for the tangent bases of
    /// the magnets' axes.
    fn sensor_block(
        &self,
        x: &MultiState,
        i: usize,
        bases: &[(Vector3<f64>, Vector3<f64>)],
        jb: &mut [Vector3<f64>],
    ) -> Vector3<f64> {
        let f = self.frame;
        let k = self.sources.len();
        let ik = 5 * k;
        let ib = ik + k * self.unknowns.strength as usize;
        let mut bm = x.background;
        for (j, (src, m)) in self.sources.iter().zip(&x.magnets).enumerate() {
            let (e1, e2) = &bases[j];
            let (b, pc) = src.pose_columns(&(f.sensors[i] - m.position), &m.axis, m.strength, e1, e2);
            bm += b;
            jb[5 * j..5 * j + 5].copy_from_slice(&pc[..5]);
            if self.unknowns.strength {
                jb[ik + j] = pc[5];
            }
        }
        if self.unknowns.background {
            for a in 0..3 {
                jb[ib + a] = Vector3::ith(a, 1.0);
            }
        }
        if let Some(rt) = f.to_sensor {
            bm = rt[i] * bm;
            for col in jb.iter_mut() {
                *col = rt[i] * *col;
            }
        }
        bm
    }
}

/// `upper += Bᵀ B` (upper triangle of an n × n row-major buffer) and `g += Bᵀ r`
/// for one sensor's weighted 3 × n Jacobian block `B`, given by its rows, and
/// its weighted residual (the rows contiguous, so the inner loop can be packed);
/// `N` the length n when known at compile time, else 0.
#[inline]
fn add_rows3<const N: usize>(upper: &mut [f64], g: &mut [f64], [rx, ry, rz]: [&mut [f64]; 3], r: &Vector3<f64>) {
    let n = if N > 0 { N } else { rx.len() };
    for p in 0..n {
        let (a, b, c) = (rx[p], ry[p], rz[p]);
        g[p] += a * r.x + b * r.y + c * r.z;
        let dst = &mut upper[p * n + p..p * n + n];
        let m = dst.len();
        let (xs, ys, zs) = (&rx[p..p + m], &ry[p..p + m], &rz[p..p + m]);
        for q in 0..m {
            dst[q] += a * xs[q] + b * ys[q] + c * zs[q];
        }
    }
}

fn model_reading(sources: &[&dyn Source], frame: &Frame, x: &MultiState, i: usize) -> Vector3<f64> {
    let s = frame.sensors[i];
    let mut b = x.background;
    for (src, m) in sources.iter().zip(&x.magnets) {
        b += src.field(&(s - m.position), &m.axis, m.strength);
    }
    match frame.to_sensor {
        None => b,
        Some(rt) => rt[i] * b,
    }
}

/// Largest joint dimension: `5 K + K + 3` for [`MAX_MAGNETS`].
const MAX_DIM: usize = 6 * MAX_MAGNETS + 3;

impl MultiProblem<'_> {
    fn n_dim(&self) -> usize {
        dim(self.sources.len(), self.unknowns)
    }

    fn cost_of(&self, x: &MultiState) -> f64 {
        let f = self.frame;
        (0..f.sensors.len())
            .filter(|&i| f.weights[i].iter().any(|&w| w != 0.0))
            .map(|i| weighted_residual(&self.model(x, i), &f.readings[i], &f.weights[i]).norm_squared())
            .sum()
    }

    /// `JᵀJ` into `jtj` (n × n, column-major, zeroed here) and `Jᵀr` into `jtr`
    /// (n); returns the cost. Scratch on the stack (no allocation). `N` is the
    /// dimension when known at compile time (its loops then unrolled), else 0.
    fn accumulate<const N: usize>(&self, x: &MultiState, jtj: &mut [f64], jtr: &mut [f64]) -> f64 {
        let f = self.frame;
        let n = if N > 0 { N } else { self.n_dim() };
        debug_assert!(n <= MAX_DIM && jtj.len() == n * n && jtr.len() == n);
        let mut bases = [(Vector3::zeros(), Vector3::zeros()); MAX_MAGNETS];
        for (b, m) in bases.iter_mut().zip(&x.magnets) {
            *b = tangent_basis(&m.axis);
        }
        // the 3 × n Jacobian block of one sensor by columns, then its three weighted rows
        let mut jb = [Vector3::<f64>::zeros(); MAX_DIM];
        let jb = &mut jb[..n];
        let mut rows = [0.0; 3 * MAX_DIM];
        jtj.fill(0.0);
        jtr.fill(0.0);
        let mut c = 0.0;
        for i in 0..f.sensors.len() {
            let w = &f.weights[i];
            if w.iter().all(|&v| v == 0.0) {
                continue;
            }
            let bm = self.sensor_block(x, i, &bases, jb);
            let (rx, rest) = rows[..3 * n].split_at_mut(n);
            let (ry, rz) = rest.split_at_mut(n);
            for (((col, vx), vy), vz) in jb.iter().zip(rx.iter_mut()).zip(ry.iter_mut()).zip(rz.iter_mut()) {
                (*vx, *vy, *vz) = (col.x * w.x, col.y * w.y, col.z * w.z);
            }
            let r = weighted_residual(&bm, &f.readings[i], w);
            c += r.norm_squared();
            // row-major upper triangle = column-major lower triangle
            add_rows3::<N>(jtj, jtr, [rx, ry, rz], &r);
        }
        for p in 0..n {
            for q in p + 1..n {
                jtj[q * n + p] = jtj[p * n + q]; // (p, q) from (q, p)
            }
        }
        c
    }

    fn retract_by(&self, x: &MultiState, d: &[f64]) -> MultiState {
        let k = self.sources.len();
        let ik = 5 * k;
        let mut y = x.clone();
        for (j, m) in y.magnets.iter_mut().enumerate() {
            let (e1, e2) = tangent_basis(&m.axis);
            m.position += Vector3::new(d[5 * j], d[5 * j + 1], d[5 * j + 2]);
            m.axis = exp_map(&m.axis, &(e1 * d[5 * j + 3] + e2 * d[5 * j + 4]));
            if self.unknowns.strength {
                m.strength += d[ik + j];
            }
        }
        if self.unknowns.background {
            let ib = ik + k * self.unknowns.strength as usize;
            y.background += Vector3::new(d[ib], d[ib + 1], d[ib + 2]);
        }
        y
    }

    fn norm_of(&self, x: &MultiState) -> f64 {
        x.magnets.iter().map(|m| m.position.norm_squared()).sum::<f64>().sqrt() + 1.0
    }
}

impl Problem<Dyn> for MultiProblem<'_> {
    type State = MultiState;

    fn dim(&self) -> Dyn {
        Dyn(self.n_dim())
    }

    fn cost(&self, x: &MultiState) -> f64 {
        self.cost_of(x)
    }

    fn linearize(&self, x: &MultiState, jtj: &mut DMatrix<f64>, jtr: &mut DVector<f64>) -> f64 {
        self.accumulate::<0>(x, jtj.as_mut_slice(), jtr.as_mut_slice())
    }

    fn retract(&self, x: &MultiState, d: &DVector<f64>) -> MultiState {
        self.retract_by(x, d.as_slice())
    }

    fn state_norm(&self, x: &MultiState) -> f64 {
        self.norm_of(x)
    }
}

/// The same problem with a compile-time dimension (`P` = its joint dimension:
/// stack matrices in the LM, the common sizes of two and three magnets).
impl<const P: usize> Problem<Const<P>> for MultiProblem<'_> {
    type State = MultiState;

    fn dim(&self) -> Const<P> {
        debug_assert_eq!(P, self.n_dim());
        Const
    }

    fn cost(&self, x: &MultiState) -> f64 {
        self.cost_of(x)
    }

    fn linearize(&self, x: &MultiState, jtj: &mut SMatrix<f64, P, P>, jtr: &mut SVector<f64, P>) -> f64 {
        self.accumulate::<P>(x, jtj.as_mut_slice(), jtr.as_mut_slice())
    }

    fn retract(&self, x: &MultiState, d: &SVector<f64, P>) -> MultiState {
        self.retract_by(x, d.as_slice())
    }

    fn state_norm(&self, x: &MultiState) -> f64 {
        self.norm_of(x)
    }
}

/// Unweighted sum of squares over the used components at `x`, uT².
fn plain_ss(sources: &[&dyn Source], frame: &Frame, x: &MultiState) -> f64 {
    (0..frame.sensors.len())
        .filter(|&i| frame.weights[i].iter().any(|&w| w != 0.0))
        .map(|i| {
            let w = frame.weights[i].map(|v| (v != 0.0) as u8 as f64);
            weighted_residual(&model_reading(sources, frame, x, i), &frame.readings[i], &w).norm_squared()
        })
        .sum()
}

/// A negative fitted strength is the same magnet with its axis flipped.
fn canonical(mut x: MultiState) -> MultiState {
    for m in x.magnets.iter_mut() {
        if m.strength < 0.0 {
            m.strength = -m.strength;
            m.axis = -m.axis;
        }
    }
    x
}

/// The joint LM from `x0`, with covariance and RMS.
pub fn solve_joint(
    sources: &[&dyn Source],
    frame: &Frame,
    x0: MultiState,
    opts: &MultiOptions,
    used: usize,
) -> MultiResult {
    let pb = MultiProblem::new(sources, frame, opts.base.unknowns);
    let d = opts.dim();
    let rep = match d {
        10 => fixed::<10>(&pb, x0, opts),
        12 => fixed::<12>(&pb, x0, opts),
        13 => fixed::<13>(&pb, x0, opts),
        15 => fixed::<15>(&pb, x0, opts),
        _ => solve::<Dyn, _>(&pb, x0, &opts.base.lm),
    };
    let sigma2 = opts.base.sigma * opts.base.sigma;
    // JᵀJ is symmetric positive definite where the pose is determined (Cholesky,
    // half the work of an LU inverse); else the LU inverse, or NaN
    let covariance = match rep
        .jtj
        .clone()
        .cholesky()
        .map(|c| c.inverse())
        .or_else(|| rep.jtj.clone().try_inverse())
    {
        Some(inv) => inv * sigma2,
        None => DMatrix::repeat(d, d, f64::NAN),
    };
    let mut rms = (rep.cost / used.max(1) as f64).sqrt();
    if frame.weighted && rep.cost.is_finite() {
        rms = (plain_ss(sources, frame, &rep.x) / used.max(1) as f64).sqrt();
    }
    MultiResult {
        state: canonical(rep.x),
        cost: rep.cost,
        rms,
        iterations: rep.iterations,
        termination: rep.termination,
        n_used: used,
        multistart: false,
        covariance,
    }
}

/// The LM at a compile-time dimension, its report with a run-time one.
fn fixed<const P: usize>(pb: &MultiProblem, x0: MultiState, opts: &MultiOptions) -> LmReport<MultiState, Dyn> {
    let r = solve::<Const<P>, _>(pb, x0, &opts.base.lm);
    LmReport {
        x: r.x,
        cost: r.cost,
        iterations: r.iterations,
        evaluations: r.evaluations,
        termination: r.termination,
        jtj: DMatrix::from_column_slice(P, P, r.jtj.as_slice()),
    }
}

/// Scratch buffers of one worker.
#[derive(Default)]
pub struct Scratch {
    heads: Vec<(f64, PoseState)>,
    grid: Vec<Vector3<f64>>,
    grid_g: Vec<nalgebra::Matrix3<f64>>,
    grid_g_for: (usize, usize),
    fixed: Vec<Vector3<f64>>,
    bb: Vec<Vector3<f64>>,
}

/// The single-magnet settings of a chain head: dipole, strength free.
fn single_options(opts: &MultiOptions) -> LocalizeOptions {
    let mut s = opts.base;
    s.unknowns.strength = true;
    s.strength = opts.strengths.iter().sum::<f64>() / opts.k().max(1) as f64;
    s
}

/// Solve `A x = b` for a symmetric positive definite `A` (`m × m`, row-major,
/// overwritten by its Cholesky factor); `b` becomes `x`. `false` when `A` is
/// not positive definite.
fn cholesky_solve(a: &mut [f64], b: &mut [f64], m: usize) -> bool {
    for j in 0..m {
        let mut d = a[j * m + j];
        for p in 0..j {
            d -= a[j * m + p] * a[j * m + p];
        }
        if !(d > 0.0 && d.is_finite()) {
            return false;
        }
        let d = d.sqrt();
        a[j * m + j] = d;
        for i in j + 1..m {
            let mut v = a[i * m + j];
            for p in 0..j {
                v -= a[i * m + p] * a[j * m + p];
            }
            a[i * m + j] = v / d;
        }
    }
    for i in 0..m {
        let mut v = b[i];
        for p in 0..i {
            v -= a[i * m + p] * b[p];
        }
        b[i] = v / a[i * m + i];
    }
    for i in (0..m).rev() {
        let mut v = b[i];
        for p in i + 1..m {
            v -= a[p * m + i] * b[p];
        }
        b[i] = v / a[i * m + i];
    }
    true
}

/// The grid's dipole matrices `R_iᵀ G(s_i − c)` (grid point-major), computed
/// once per worker and batch (they depend on the array and the grid only).
fn grid_matrices(frame: &Frame, sc: &mut Scratch) {
    let n = frame.sensors.len();
    if sc.grid_g.len() == sc.grid.len() * n && sc.grid_g_for == (n, sc.grid.len()) {
        return;
    }
    sc.grid_g.clear();
    for c in &sc.grid {
        for i in 0..n {
            let m = dipole_matrix(&(frame.sensors[i] - c));
            sc.grid_g.push(match frame.to_sensor {
                None => m,
                Some(rt) => rt[i] * m,
            });
        }
    }
    sc.grid_g_for = (n, sc.grid.len());
}

/// Place magnet `j` given the centres of the others (`centres`, `active`
/// entries, entry `j` overwritten): the grid point whose linear fit of every
/// moment (and the background) leaves the least residual,
/// `min Σ ‖W (Σ_j R_iᵀ G(s_i − c_j) m_j + R_iᵀ b0 − B_i)‖²`. Returns that
/// residual and the state of the fit (axes and strengths from the moments).
fn place(
    frame: &Frame,
    centres: &mut [Vector3<f64>],
    j: usize,
    active: usize,
    opts: &MultiOptions,
    sc: &mut Scratch,
) -> Option<(f64, MultiState)> {
    let fit_bg = opts.base.unknowns.background;
    let n = frame.sensors.len();
    grid_matrices(frame, sc);
    // Fixed columns (the other magnets' moments, the background), weighted.
    let m0 = 3 * (active - 1) + 3 * fit_bg as usize;
    let m = m0 + 3;
    sc.fixed.clear();
    sc.bb.clear();
    let mut btb = 0.0;
    for i in 0..n {
        let w = frame.weights[i];
        for (o, c) in centres.iter().enumerate().take(active) {
            if o == j {
                continue;
            }
            let g = match frame.to_sensor {
                None => dipole_matrix(&(frame.sensors[i] - c)),
                Some(rt) => rt[i] * dipole_matrix(&(frame.sensors[i] - c)),
            };
            for a in 0..3 {
                sc.fixed.push(g.column(a).component_mul(&w));
            }
        }
        if fit_bg {
            for a in 0..3 {
                let e = Vector3::ith(a, 1.0);
                let e = match frame.to_sensor {
                    None => e,
                    Some(rt) => rt[i] * e,
                };
                sc.fixed.push(e.component_mul(&w));
            }
        }
        let bb = -weighted_residual(&Vector3::zeros(), &frame.readings[i], &w);
        btb += bb.norm_squared();
        sc.bb.push(bb);
    }
    let mut f = vec![0.0; m0 * m0];
    let mut fb = vec![0.0; m0];
    for i in 0..n {
        let cols = &sc.fixed[i * m0..(i + 1) * m0];
        for p in 0..m0 {
            fb[p] += cols[p].dot(&sc.bb[i]);
            for q in 0..m0 {
                f[p * m0 + q] += cols[p].dot(&cols[q]);
            }
        }
    }
    let mut a = vec![0.0; m * m];
    let mut x = vec![0.0; m];
    let mut best: Option<(f64, usize, Vec<f64>)> = None;
    for gi in 0..sc.grid.len() {
        for p in 0..m0 {
            a[p * m..p * m + m0].copy_from_slice(&f[p * m0..(p + 1) * m0]);
            x[p] = fb[p];
        }
        for v in a[m0 * m..].iter_mut() {
            *v = 0.0;
        }
        for p in 0..m0 {
            for c in 0..3 {
                a[p * m + m0 + c] = 0.0;
            }
        }
        for c in 0..3 {
            x[m0 + c] = 0.0;
        }
        for i in 0..n {
            let w = frame.weights[i];
            let g = &sc.grid_g[gi * n + i];
            let gc = [
                g.column(0).component_mul(&w),
                g.column(1).component_mul(&w),
                g.column(2).component_mul(&w),
            ];
            let cols = &sc.fixed[i * m0..(i + 1) * m0];
            for c in 0..3 {
                x[m0 + c] += gc[c].dot(&sc.bb[i]);
                for d in c..3 {
                    a[(m0 + c) * m + m0 + d] += gc[c].dot(&gc[d]);
                }
                for p in 0..m0 {
                    a[p * m + m0 + c] += cols[p].dot(&gc[c]);
                }
            }
        }
        for p in 0..m {
            for q in 0..p {
                a[p * m + q] = a[q * m + p];
            }
        }
        let atb: Vec<f64> = x.clone();
        if !cholesky_solve(&mut a, &mut x, m) {
            continue;
        }
        let res = btb - x.iter().zip(&atb).map(|(u, v)| u * v).sum::<f64>();
        if res.is_finite() && best.as_ref().map_or(true, |b| res < b.0) {
            best = Some((res, gi, x.clone()));
        }
    }
    let (res, gi, sol) = best?;
    centres[j] = sc.grid[gi];
    // Unknown order of `sol`: the others (in order, skipping j), background, then j.
    let mut moments = vec![Vector3::zeros(); active];
    let mut p = 0;
    for (o, mo) in moments.iter_mut().enumerate() {
        if o != j {
            *mo = Vector3::new(sol[p], sol[p + 1], sol[p + 2]);
            p += 3;
        }
    }
    moments[j] = Vector3::new(sol[m0], sol[m0 + 1], sol[m0 + 2]);
    let magnets = (0..active)
        .map(|i| PoseState {
            position: centres[i],
            axis: moments[i].normalize(),
            strength: moments[i].norm(),
            background: Vector3::zeros(),
        })
        .collect();
    let background = if fit_bg {
        Vector3::new(sol[p], sol[p + 1], sol[p + 2])
    } else {
        Vector3::zeros()
    };
    Some((res, MultiState { magnets, background }))
}

/// The start of the joint solve from linearly fitted moments: magnets of
/// different nominal strengths get the found ones in order of fitted
/// strength; strengths nominal unless fitted.
fn assign(found: MultiState, opts: &MultiOptions) -> MultiState {
    let k = opts.k();
    let mut order: Vec<usize> = (0..k).collect();
    let equal = opts
        .strengths
        .iter()
        .all(|s| (s - opts.strengths[0]).abs() <= 1e-9 * opts.strengths[0].abs());
    if !equal {
        let mut by_found: Vec<usize> = (0..k).collect();
        by_found.sort_by(|&a, &b| found.magnets[b].strength.total_cmp(&found.magnets[a].strength));
        let mut by_nominal: Vec<usize> = (0..k).collect();
        by_nominal.sort_by(|&a, &b| opts.strengths[b].total_cmp(&opts.strengths[a]));
        for (rank, &j) in by_nominal.iter().enumerate() {
            order[j] = by_found[rank];
        }
    }
    let magnets = (0..k)
        .map(|j| {
            let mut f = found.magnets[order[j]];
            if !(opts.base.unknowns.strength && f.strength.is_finite() && f.strength > 0.0) {
                f.strength = opts.strengths[j];
            }
            f
        })
        .collect();
    MultiState {
        magnets,
        background: found.background,
    }
}

/// Whether a result explains the frame to the noise floor.
fn at_floor(r: &MultiResult, opts: &MultiOptions) -> bool {
    r.converged() && r.rms <= opts.base.restart_rms
}

/// Re-place each magnet in turn on the grid, the others' centres kept, and
/// re-solve jointly; the best result (by cost) of `x` and these.
fn refind(
    sources: &[&dyn Source],
    frame: &Frame,
    x: MultiResult,
    limit: f64,
    opts: &MultiOptions,
    used: usize,
    sc: &mut Scratch,
) -> MultiResult {
    let k = opts.k();
    let mut best = x;
    let mut total_it = best.iterations;
    for j in 0..k {
        let mut centres: Vec<Vector3<f64>> = best.state.magnets.iter().map(|m| m.position).collect();
        let Some((_, found)) = place(frame, &mut centres, j, k, opts, sc) else {
            continue;
        };
        let mut start = best.state.clone();
        start.magnets[j] = found.magnets[j];
        if !opts.base.unknowns.strength {
            start.magnets[j].strength = opts.strengths[j];
        }
        let r = solve_joint(sources, frame, start, opts, used);
        total_it += r.iterations;
        let good = r.converged() && r.rms <= limit;
        if r.rank() < best.rank() {
            best = r;
        }
        if good {
            break;
        }
    }
    best.iterations = total_it;
    best
}

/// Solve one frame with no prior (see the module documentation).
pub fn localize_multi_cold(
    sources: &[&dyn Source],
    frame: &Frame,
    opts: &MultiOptions,
    used: usize,
    sc: &mut Scratch,
) -> MultiResult {
    let k = opts.k();
    let mut single = single_options(opts);
    single.n_starts = opts.n_seeds.max(1);
    grid_seeds(frame, &single, &mut sc.heads);
    workspace_grid(&opts.base, &mut sc.grid);
    let heads = std::mem::take(&mut sc.heads);
    let mut total_it = 0;
    // Chains: each head (a grid point of the first magnet) places the others
    // one at a time on the grid, every moment (and the background) re-fitted
    // linearly; ranked by the linear residual.
    let mut chains: Vec<(f64, MultiState)> = Vec::with_capacity(heads.len() + 1);
    if k == 1 {
        for &(_, s0) in heads.iter() {
            let r = localize_from(&Dipole, frame, s0, &single, used);
            total_it += r.iterations;
            chains.push((r.cost, single_state(&r.state)));
        }
    } else {
        let mut starts: Vec<Vector3<f64>> = heads.iter().map(|h| h.1.position).collect();
        if let Some(&(_, s0)) = heads.first() {
            let r = localize_from(&Dipole, frame, s0, &single, used);
            total_it += r.iterations;
            if r.state.position.iter().all(|v| v.is_finite()) {
                // The quick path: the chain from the single-magnet solution,
                // kept when it explains the frame to within 3 sigma RMS.
                if let Some(mut quick) = chain(sources, frame, r.state.position, opts, used, sc) {
                    total_it += quick.iterations;
                    if quick.converged() && quick.rms <= opts.base.restart_rms.min(3.0 * opts.base.sigma) {
                        sc.heads = heads;
                        quick.iterations = total_it;
                        quick.multistart = true;
                        return quick;
                    }
                }
                starts.push(r.state.position);
            }
        }
        for p1 in starts {
            let mut centres = vec![p1; k];
            let mut found = None;
            for j in 1..k {
                found = place(frame, &mut centres, j, j + 1, opts, sc);
                if found.is_none() {
                    break;
                }
            }
            if let Some(f) = found {
                chains.push(f);
            }
        }
    }
    chains.sort_by(|a, b| a.0.total_cmp(&b.0));
    chains.truncate(opts.n_seeds.max(1));
    let mut best: Option<MultiResult> = None;
    for (_, found) in chains {
        let mut joint = solve_joint(sources, frame, assign(found, opts), opts, used);
        if !at_floor(&joint, opts) && k > 1 {
            joint = refind(sources, frame, joint, opts.base.restart_rms, opts, used, sc);
        }
        total_it += joint.iterations;
        let done = at_floor(&joint, opts);
        if best.as_ref().map_or(true, |b| joint.rank() < b.rank()) {
            best = Some(joint);
        }
        if done {
            break;
        }
    }
    sc.heads = heads;
    let mut out = best.unwrap_or_else(|| nan_result(opts, used));
    out.iterations = total_it;
    out.multistart = true;
    out
}

/// One chain from a first centre `p1`: the others placed in turn, then the joint solve.
fn chain(
    sources: &[&dyn Source],
    frame: &Frame,
    p1: Vector3<f64>,
    opts: &MultiOptions,
    used: usize,
    sc: &mut Scratch,
) -> Option<MultiResult> {
    let k = opts.k();
    let mut centres = vec![p1; k];
    let mut found = None;
    for j in 1..k {
        found = Some(place(frame, &mut centres, j, j + 1, opts, sc)?);
    }
    let (_, found) = found?;
    Some(solve_joint(sources, frame, assign(found, opts), opts, used))
}

fn single_state(s: &PoseState) -> MultiState {
    MultiState {
        magnets: vec![PoseState {
            background: Vector3::zeros(),
            ..*s
        }],
        background: s.background,
    }
}

fn nan_result(opts: &MultiOptions, used: usize) -> MultiResult {
    let nan3 = Vector3::repeat(f64::NAN);
    let d = opts.dim();
    MultiResult {
        state: MultiState {
            magnets: vec![
                PoseState {
                    position: nan3,
                    axis: nan3,
                    strength: f64::NAN,
                    background: Vector3::zeros(),
                };
                opts.k()
            ],
            background: nan3,
        },
        cost: f64::NAN,
        rms: f64::NAN,
        iterations: 0,
        termination: Termination::NonFiniteStart,
        n_used: used,
        multistart: true,
        covariance: DMatrix::repeat(d, d, f64::NAN),
    }
}

/// Every permutation of `0..k` that maps each magnet to one of its group.
fn group_permutations(groups: &[usize]) -> Vec<Vec<usize>> {
    fn rec(groups: &[usize], cur: &mut Vec<usize>, used: &mut Vec<bool>, out: &mut Vec<Vec<usize>>) {
        let j = cur.len();
        if j == groups.len() {
            out.push(cur.clone());
            return;
        }
        for i in 0..groups.len() {
            if !used[i] && groups[i] == groups[j] {
                used[i] = true;
                cur.push(i);
                rec(groups, cur, used, out);
                cur.pop();
                used[i] = false;
            }
        }
    }
    let mut out = Vec::new();
    rec(groups, &mut Vec::new(), &mut vec![false; groups.len()], &mut out);
    out
}

/// Reorder a result so that its magnet `j` is the old magnet `perm[j]`
/// (states and covariance).
pub fn permute(r: &mut MultiResult, perm: &[usize], unknowns: Unknowns) {
    let k = perm.len();
    if perm.iter().enumerate().all(|(j, &p)| j == p) {
        return;
    }
    let old = r.state.magnets.clone();
    for (j, &p) in perm.iter().enumerate() {
        r.state.magnets[j] = old[p];
    }
    let d = r.covariance.nrows();
    let mut index: Vec<usize> = (0..d).collect();
    for (j, &p) in perm.iter().enumerate() {
        for c in 0..5 {
            index[5 * j + c] = 5 * p + c;
        }
        if unknowns.strength {
            index[5 * k + j] = 5 * k + p;
        }
    }
    let c = r.covariance.clone();
    r.covariance = DMatrix::from_fn(d, d, |a, b| c[(index[a], index[b])]);
}

/// The permutation (within groups) of `cur`'s magnets nearest to `prev`'s
/// (sum of centre distances).
pub fn nearest_permutation(prev: &MultiState, cur: &MultiState, groups: &[usize]) -> Vec<usize> {
    let mut best = ((0..groups.len()).collect::<Vec<_>>(), f64::INFINITY);
    for perm in group_permutations(groups) {
        let d: f64 = perm
            .iter()
            .enumerate()
            .map(|(j, &p)| (cur.magnets[p].position - prev.magnets[j].position).norm())
            .sum();
        if d < best.1 {
            best = (perm, d);
        }
    }
    best.0
}

/// Warm start from `x0` (the previous frame or a given start); an abnormal
/// result (failed, or residual above `max(restart_rms, 3 × prev_rms)`)
/// re-finds one magnet at a time on the residual of the others, then, if
/// still lost, solves cold with the identities matched to `x0`.
pub fn localize_multi_warm(
    sources: &[&dyn Source],
    frame: &Frame,
    x0: &MultiState,
    prev_rms: Option<f64>,
    opts: &MultiOptions,
    used: usize,
    scratch: &mut Scratch,
) -> MultiResult {
    let mut start = x0.clone();
    if !opts.base.unknowns.strength {
        for (m, s) in start.magnets.iter_mut().zip(&opts.strengths) {
            m.strength = *s;
        }
    }
    if !opts.base.unknowns.background {
        start.background = Vector3::zeros();
    }
    // A warm start is near the minimum: little damping to start with (the coupled
    // K-magnet problem converges in 3.1 instead of 4.0 linearisations on average
    // with 1e-5 instead of 1e-3 on the crossing tracks of benchmarks/multi_magnet.py;
    // a failed step raises it as usual).
    let mut warm_opts = opts.clone();
    warm_opts.base.lm.initial_damping = opts.base.lm.initial_damping.min(WARM_DAMPING);
    let warm = solve_joint(sources, frame, start.clone(), &warm_opts, used);
    let limit = opts.base.restart_rms.max(3.0 * prev_rms.unwrap_or(0.0));
    if warm.converged() && warm.rms <= limit {
        return warm;
    }
    workspace_grid(&opts.base, &mut scratch.grid);
    let mut best = refind(sources, frame, warm, limit, opts, used, scratch);
    let mut total_it = best.iterations;
    if best.converged() && best.rms <= limit {
        best.multistart = true;
        return best;
    }
    let mut cold = localize_multi_cold(sources, frame, opts, used, scratch);
    total_it += cold.iterations;
    if cold.rank() < best.rank() {
        let perm = nearest_permutation(x0, &cold.state, &opts.groups);
        permute(&mut cold, &perm, opts.base.unknowns);
        best = cold;
    }
    best.iterations = total_it;
    best.multistart = true;
    best
}

/// Check the K-magnet options against the sources.
fn validate_multi(sources: &[&dyn Source], opts: &MultiOptions) -> Result<()> {
    let k = opts.k();
    if k == 0 || k > MAX_MAGNETS {
        return Err(Error::Invalid {
            arg: "n_magnets",
            message: format!("must be in 1..={MAX_MAGNETS}, got {k}"),
        });
    }
    if sources.len() != k || opts.groups.len() != k {
        return Err(Error::Shape {
            arg: "magnets",
            expected: format!("{k} sources and {k} groups"),
            got: format!("{} sources, {} groups", sources.len(), opts.groups.len()),
        });
    }
    if let Some(j) = opts.strengths.iter().position(|s| !(s.is_finite() && *s > 0.0)) {
        return Err(Error::Invalid {
            arg: "strength",
            message: format!("magnet {j}: must be finite and > 0, got {}", opts.strengths[j]),
        });
    }
    if opts.n_seeds == 0 {
        return Err(Error::Invalid {
            arg: "n_seeds",
            message: "must be >= 1".into(),
        });
    }
    Ok(())
}

/// Localise K magnets in a batch of frames.
///
/// * `sources`: one field model per magnet (K);
/// * `init`: one start (the first frame, then tracking with `track`) or one
///   per frame (`t` starts: independent warm starts); `None`: cold solves;
/// * `track`: warm-start each frame from the previous solution (identities
///   kept). Long tracked batches are split into one chunk per thread; each
///   chunk after the first starts cold and takes the identities of the end
///   of the chunk before (nearest permutation).
///
/// `parallel = false` solves every frame on the calling thread.
pub fn localize_multi_batch(
    sources: &[&dyn Source],
    batch: &Batch,
    init: Option<&[MultiState]>,
    track: bool,
    parallel: bool,
    opts: &MultiOptions,
) -> Result<Vec<MultiResult>> {
    validate_multi(sources, opts)?;
    let mut local = opts.clone();
    local.base.strength = opts.strengths[0];
    validate(batch, &local.base)?;
    local.base.sigma = batch.axes.sigma_ref(opts.base.sigma);
    let opts = &local;
    let n = batch.sensors.len();
    let t = batch.n_frames();
    let d = opts.dim();
    let mut w = vec![Vector3::zeros(); n];
    for k in 0..t {
        let used = frame_weights_axes(
            &batch.readings[k * n..(k + 1) * n],
            opts.base.range,
            &batch.axes,
            &mut w,
        );
        if used < d {
            return Err(Error::TooFewReadings {
                frame: k,
                finite: used,
                unknowns: d,
            });
        }
    }
    if let Some(i) = init {
        if !(i.len() == 1 || i.len() == t) {
            return Err(Error::Shape {
                arg: "init",
                expected: format!("({}, 6) or ({t}, {}, 6)", opts.k(), opts.k()),
                got: format!("{} frames of starts", i.len()),
            });
        }
        if let Some(s) = i.iter().find(|s| s.magnets.len() != opts.k()) {
            return Err(Error::Shape {
                arg: "init",
                expected: format!("{} magnets per start", opts.k()),
                got: format!("{}", s.magnets.len()),
            });
        }
    }
    let to_sensor: Option<Vec<_>> = batch
        .axes
        .rotations
        .map(|rot| rot.iter().map(|r| r.transpose()).collect());
    let solve_frame = |k: usize, prev: Option<(&MultiState, f64)>, sc: &mut Scratch, w: &mut Vec<Vector3<f64>>| {
        let readings = &batch.readings[k * n..(k + 1) * n];
        w.resize(n, Vector3::zeros());
        let used = frame_weights_axes(readings, opts.base.range, &batch.axes, w);
        let frame = Frame {
            sensors: batch.sensors,
            readings,
            weights: w,
            to_sensor: to_sensor.as_deref(),
            weighted: batch.axes.sigma_uT.is_some(),
        };
        let start = match (init, prev) {
            (Some(i), _) if i.len() == t => Some((&i[k], None)),
            (_, Some((p, rms))) => Some((p, Some(rms))),
            (Some(i), None) if k == 0 => Some((&i[0], None)),
            _ => None,
        };
        match start {
            None => localize_multi_cold(sources, &frame, opts, used, sc),
            Some((x0, prev_rms)) => localize_multi_warm(sources, &frame, x0, prev_rms, opts, used, sc),
        }
    };
    let run_chunk = |range: std::ops::Range<usize>| -> Vec<MultiResult> {
        let mut sc = Scratch::default();
        let mut w = Vec::with_capacity(n);
        let mut out: Vec<MultiResult> = Vec::with_capacity(range.len());
        for k in range {
            let prev = out
                .last()
                .filter(|r| track && r.cost.is_finite())
                .map(|r| (&r.state, r.rms));
            let r = solve_frame(k, prev, &mut sc, &mut w);
            out.push(r);
        }
        out
    };
    let per_frame = init.is_some_and(|i| i.len() == t);
    if track && !per_frame {
        let chunk = if parallel {
            t.div_ceil(rayon::current_num_threads().max(1)).max(256)
        } else {
            t.max(1)
        };
        let chunks: Vec<_> = (0..t).step_by(chunk).map(|s| s..(s + chunk).min(t)).collect();
        let parts: Vec<Vec<MultiResult>> = if parallel {
            chunks.into_par_iter().map(run_chunk).collect()
        } else {
            chunks.into_iter().map(run_chunk).collect()
        };
        return Ok(relabel_chunks(parts, opts));
    }
    let one = |st: &mut (Scratch, Vec<Vector3<f64>>), k: usize| solve_frame(k, None, &mut st.0, &mut st.1);
    if parallel {
        Ok((0..t)
            .into_par_iter()
            .map_init(|| (Scratch::default(), Vec::with_capacity(n)), one)
            .collect())
    } else {
        let mut st = (Scratch::default(), Vec::with_capacity(n));
        Ok((0..t).map(|k| one(&mut st, k)).collect())
    }
}

/// Join tracked chunks: each chunk after the first takes the identities of
/// the last solved frame before it (nearest permutation within groups).
fn relabel_chunks(parts: Vec<Vec<MultiResult>>, opts: &MultiOptions) -> Vec<MultiResult> {
    let mut out: Vec<MultiResult> = Vec::with_capacity(parts.iter().map(Vec::len).sum());
    for mut part in parts {
        let anchor = out.iter().rev().find(|r| r.cost.is_finite()).map(|r| r.state.clone());
        if let (Some(prev), Some(head)) = (anchor, part.first()) {
            let perm = nearest_permutation(&prev, &head.state, &opts.groups);
            for r in part.iter_mut() {
                permute(r, &perm, opts.base.unknowns);
            }
        }
        out.extend(part);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::physics::fields::dipole_field;

    fn grid() -> Vec<Vector3<f64>> {
        let mut s = Vec::new();
        for iy in 0..5 {
            for ix in 0..5 {
                s.push(Vector3::new(-80.0 + 40.0 * ix as f64, -80.0 + 40.0 * iy as f64, 0.0));
            }
        }
        s
    }

    fn magnet(p: [f64; 3], u: [f64; 3], k: f64) -> PoseState {
        PoseState {
            position: Vector3::from(p),
            axis: Vector3::from(u).normalize(),
            strength: k,
            background: Vector3::zeros(),
        }
    }

    fn readings(s: &[Vector3<f64>], ms: &[PoseState]) -> Vec<Vector3<f64>> {
        s.iter()
            .map(|si| {
                ms.iter()
                    .map(|m| dipole_field(&(si - m.position), &m.axis, m.strength))
                    .sum()
            })
            .collect()
    }

    fn best_error(truth: &[PoseState], est: &MultiState) -> f64 {
        group_permutations(&vec![0; truth.len()])
            .iter()
            .map(|p| {
                p.iter()
                    .enumerate()
                    .map(|(j, &q)| (truth[j].position - est.magnets[q].position).norm())
                    .fold(0.0, f64::max)
            })
            .fold(f64::INFINITY, f64::min)
    }

    #[test]
    fn two_and_three_magnets_noiseless_cold() {
        let s = grid();
        let k = 2.53e8;
        let cases = [
            vec![
                magnet([-30.0, 20.0, 80.0], [0.2, 0.1, 1.0], k),
                magnet([40.0, -30.0, 110.0], [-0.5, 0.3, 0.8], k),
            ],
            vec![
                magnet([-50.0, -40.0, 90.0], [0.0, 0.3, 1.0], k),
                magnet([30.0, 40.0, 75.0], [0.6, -0.2, 0.7], k),
                magnet([40.0, -50.0, 120.0], [-0.3, -0.3, 0.9], k),
            ],
        ];
        for truth in cases {
            let b = readings(&s, &truth);
            let opts = MultiOptions::new(LocalizeOptions::default(), vec![k; truth.len()]);
            let batch = Batch::new(&s, &b);
            let d: &dyn Source = &Dipole;
            let srcs = vec![d; truth.len()];
            let r = localize_multi_batch(&srcs, &batch, None, false, false, &opts).unwrap();
            assert!(r[0].converged(), "{:?}", r[0].termination);
            let e = best_error(&truth, &r[0].state);
            assert!(e < 1e-6, "K = {}: error {e} mm", truth.len());
            let c6 = r[0].covariance6();
            assert_eq!(c6.nrows(), 6 * truth.len());
            assert!(c6[(0, 0)] > 0.0 && c6[(0, 0)].is_finite());
        }
    }

    #[test]
    fn fixed_dimension_solve_equals_the_run_time_one() {
        // the LM at Const<P> (the sizes solve_joint specialises) and at Dyn: same
        // iterations, states and JᵀJ, for K = 2 with and without strengths and background
        let s = grid();
        let k = 2.53e8;
        let truth = vec![
            magnet([-30.0, 20.0, 80.0], [0.2, 0.1, 1.0], k),
            magnet([40.0, -30.0, 110.0], [-0.5, 0.3, 0.8], k),
        ];
        let mut b = readings(&s, &truth);
        for (i, v) in b.iter_mut().enumerate() {
            *v += Vector3::new(0.3, -0.2, 0.1) * ((i % 5) as f64 - 2.0); // a residual
        }
        let mut start = MultiState {
            magnets: truth.clone(),
            background: Vector3::zeros(),
        };
        start.magnets[0].position += Vector3::new(1.0, -0.5, 0.8);
        start.magnets[1].axis = (start.magnets[1].axis + Vector3::new(0.05, 0.0, -0.02)).normalize();
        let mut w = vec![Vector3::zeros(); s.len()];
        frame_weights_axes(
            &b,
            f64::INFINITY,
            &crate::solve::localize::SensorAxes::default(),
            &mut w,
        );
        let frame = Frame::new(&s, &b, &w);
        for (strength, background) in [(false, false), (true, false), (false, true), (true, true)] {
            let base = LocalizeOptions {
                unknowns: Unknowns { strength, background },
                ..LocalizeOptions::default()
            };
            let opts = MultiOptions::new(base, vec![k; 2]);
            let pb = MultiProblem::new(&[&Dipole, &Dipole], &frame, base.unknowns);
            let dynamic = solve::<Dyn, _>(&pb, start.clone(), &base.lm);
            let fixed = match opts.dim() {
                10 => fixed::<10>(&pb, start.clone(), &opts),
                12 => fixed::<12>(&pb, start.clone(), &opts),
                13 => fixed::<13>(&pb, start.clone(), &opts),
                15 => fixed::<15>(&pb, start.clone(), &opts),
                d => panic!("dimension {d} not specialised"),
            };
            assert_eq!(dynamic.iterations, fixed.iterations);
            assert_eq!(dynamic.termination, fixed.termination);
            for (a, c) in dynamic.x.magnets.iter().zip(&fixed.x.magnets) {
                assert!((a.position - c.position).norm() < 1e-12 && (a.axis - c.axis).norm() < 1e-12);
            }
            let scale = dynamic.jtj.amax();
            assert!((dynamic.jtj - fixed.jtj).amax() <= 1e-12 * scale);
        }
    }

    #[test]
    fn permutation_moves_the_covariance_blocks() {
        let s = grid();
        let k = 2.53e8;
        let truth = [
            magnet([-30.0, 0.0, 80.0], [0.0, 0.0, 1.0], k),
            magnet([40.0, 0.0, 120.0], [0.0, 0.0, 1.0], k),
        ];
        let b = readings(&s, &truth);
        let mut opts = MultiOptions::new(LocalizeOptions::default(), vec![k; 2]);
        opts.base.unknowns.strength = true;
        let w = vec![Vector3::repeat(1.0); s.len()];
        let f = Frame::new(&s, &b, &w);
        let d: &dyn Source = &Dipole;
        let srcs = vec![d; 2];
        let x0 = MultiState {
            magnets: truth.to_vec(),
            background: Vector3::zeros(),
        };
        let r = solve_joint(&srcs, &f, x0, &opts, 75);
        let mut q = r.clone();
        permute(&mut q, &[1, 0], opts.base.unknowns);
        assert_eq!(q.state.magnets[0], r.state.magnets[1]);
        assert_eq!(q.covariance[(0, 0)], r.covariance[(5, 5)]);
        assert_eq!(q.covariance[(10, 11)], r.covariance[(11, 10)]);
        assert_eq!(q.covariance[(10, 10)], r.covariance[(11, 11)]);
        assert_eq!(nearest_permutation(&r.state, &q.state, &[0, 0]), vec![1, 0]);
        assert_eq!(nearest_permutation(&r.state, &q.state, &[0, 1]), vec![0, 1]);
    }

    /// Success rate and time of cold solves on random separated magnets
    /// (a development probe: `cargo test --release -- --ignored probe --nocapture`).
    #[test]
    #[ignore]
    fn probe_cold_success() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let s = grid();
        let k = 2.53e8;
        for kk in [2usize, 3] {
            let mut ok = 0;
            let n = 300;
            let mut its = 0;
            let t0 = std::time::Instant::now();
            for _ in 0..n {
                let truth: Vec<PoseState> = loop {
                    let ms: Vec<PoseState> = (0..kk)
                        .map(|_| {
                            let p = [
                                rng.gen_range(-80.0..80.0),
                                rng.gen_range(-80.0..80.0),
                                rng.gen_range(60.0..140.0),
                            ];
                            let u = [
                                rng.gen_range(-1.0..1.0),
                                rng.gen_range(-1.0..1.0),
                                rng.gen_range(-1.0..1.0),
                            ];
                            magnet(p, u, k)
                        })
                        .collect();
                    let sep = (0..kk)
                        .flat_map(|a| (0..a).map(move |b| (a, b)))
                        .all(|(a, b)| (ms[a].position - ms[b].position).norm() >= 40.0);
                    if sep {
                        break ms;
                    }
                };
                let b = readings(&s, &truth);
                let opts = MultiOptions::new(LocalizeOptions::default(), vec![k; kk]);
                let batch = Batch::new(&s, &b);
                let d: &dyn Source = &Dipole;
                let srcs = vec![d; kk];
                let r = localize_multi_batch(&srcs, &batch, None, false, false, &opts).unwrap();
                its += r[0].iterations;
                if best_error(&truth, &r[0].state) < 1e-3 {
                    ok += 1;
                }
            }
            let dt = t0.elapsed().as_secs_f64() / n as f64;
            println!(
                "K = {kk}: {ok}/{n} solved, {:.3} ms/frame, {} iterations/frame",
                dt * 1e3,
                its / n
            );
        }
    }
}
