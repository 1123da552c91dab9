//! Calibration: fit forward-model parameters over many frames with the
//! generic LM (`Dyn` dimension), the poses held at their reference values.
//!
//! The free parameters are named by JSON pointers into the model spec (for
//! example `/effects/2/params/gain/7/1`, or `/source/strength_uT_mm3`), so
//! any numeric parameter of any catalogue term can be freed. The Jacobian is
//! a forward difference per parameter with a given step, evaluated in
//! parallel; parameters that do not act on the source (background, gradient,
//! offsets, gains, misalignment, drift) reuse the cached source field, so a
//! column costs a matrix-vector product per sensor rather than a magnet-field
//! evaluation.
//!
//! Residuals are weighted: `w ∘ (model − measured)` with `w = 1/σ` of each
//! reading (0 for missing, saturated or masked readings), so the cost is χ².

use nalgebra::{Const, DMatrix, DVector, Dyn, OMatrix, SMatrix, SVector, Vector3};
use rayon::prelude::*;
use serde_json::Value;

use super::localize::pose_jacobian;
use super::solver::{solve, LmOptions, Problem, Termination};
use crate::error::{Error, Result};
use crate::geometry::{retract_pose, PoseState};
use crate::physics::model::{ForwardModel, FrameOrientations, ModelSpec};

/// Data of a calibration: frames (or configuration means) with reference poses.
#[derive(Clone)]
pub struct CalibrationData {
    /// Reference poses, one per frame.
    pub poses: Vec<PoseState>,
    /// Frame times, s.
    pub t: Vec<f64>,
    /// Measured readings (T·N), uT.
    pub measured: Vec<Vector3<f64>>,
    /// Weights `1/σ` per component (0: not used).
    pub weights: Vec<Vector3<f64>>,
    /// Per-frame reference orientations of the magnet body (FORMAT 1a), if
    /// any: the magnet frame of the body-fixed terms.
    pub orientations: Option<FrameOrientations>,
}

/// The calibration problem: spec, free parameters, data.
pub struct CalibrationProblem<'a> {
    base: Value,
    paths: Vec<String>,
    steps: Vec<f64>,
    on_source: Vec<bool>,
    /// The one sensor a source parameter moves (`sensor_position` deltas).
    one_sensor: Vec<Option<usize>>,
    data: &'a CalibrationData,
}

/// The sensor whose source field alone a parameter changes: the entries
/// `/effects/k/params/delta_mm/i/a` of a `sensor_position` term.
fn single_sensor_of(base: &Value, path: &str) -> Option<usize> {
    let parts: Vec<&str> = path.trim_start_matches('/').split('/').collect();
    if parts.len() == 6 && parts[0] == "effects" && parts[2] == "params" && parts[3] == "delta_mm" {
        let name = base.pointer(&format!("/effects/{}/name", parts[1]))?.as_str()?;
        if name == "sensor_position" {
            return parts[4].parse().ok();
        }
    }
    None
}

fn effect_name_of(base: &Value, path: &str) -> Option<String> {
    let mut parts = path.trim_start_matches('/').split('/');
    if parts.next()? != "effects" {
        return Some("source".into());
    }
    let idx: usize = parts.next()?.parse().ok()?;
    base.pointer(&format!("/effects/{idx}/name"))?
        .as_str()
        .map(str::to_owned)
}

impl<'a> CalibrationProblem<'a> {
    /// A problem over the JSON `spec`, freeing the numeric values at `paths`
    /// (finite-difference steps `steps`, in the parameters' units).
    pub fn new(spec: &str, paths: Vec<String>, steps: Vec<f64>, data: &'a CalibrationData) -> Result<Self> {
        let base: Value = serde_json::from_str(spec).map_err(|e| Error::Invalid {
            arg: "model",
            message: format!("malformed model JSON: {e}"),
        })?;
        if paths.len() != steps.len() {
            return Err(Error::Shape {
                arg: "steps",
                expected: format!("({},)", paths.len()),
                got: format!("({},)", steps.len()),
            });
        }
        let mut on_source = Vec::with_capacity(paths.len());
        let one_sensor = paths.iter().map(|p| single_sensor_of(&base, p)).collect();
        for (p, h) in paths.iter().zip(&steps) {
            match base.pointer(p) {
                Some(Value::Number(_)) => {}
                _ => {
                    return Err(Error::Invalid {
                        arg: "paths",
                        message: format!("{p} is not a numeric parameter of the model"),
                    })
                }
            }
            if !(h.is_finite() && *h != 0.0) {
                return Err(Error::Invalid {
                    arg: "steps",
                    message: format!("step for {p} must be finite and non-zero"),
                });
            }
            let name = effect_name_of(&base, p).unwrap_or_default();
            on_source.push(name == "source" || ForwardModel::acts_on_source(&name));
        }
        let n = base
            .pointer("/sensor_positions_mm")
            .and_then(Value::as_array)
            .map(Vec::len)
            .unwrap_or(0);
        // K magnets (`more_magnets` in the spec): K poses per frame, frame-major
        let k = 1 + base
            .pointer("/more_magnets")
            .and_then(Value::as_array)
            .map(Vec::len)
            .unwrap_or(0);
        let t = data.t.len();
        if data.poses.len() != t * k || data.measured.len() != t * n || data.weights.len() != t * n {
            return Err(Error::Shape {
                arg: "readings",
                expected: format!("{t} frames x {n} sensors"),
                got: format!(
                    "{} readings, {} weights, {} times",
                    data.measured.len(),
                    data.weights.len(),
                    data.t.len()
                ),
            });
        }
        Ok(CalibrationProblem {
            base,
            paths,
            steps,
            on_source,
            one_sensor,
            data,
        })
    }

    /// Initial parameter vector (the values in the spec).
    pub fn initial(&self) -> DVector<f64> {
        DVector::from_iterator(
            self.paths.len(),
            self.paths
                .iter()
                .map(|p| self.base.pointer(p).and_then(Value::as_f64).unwrap_or(0.0)),
        )
    }

    /// The spec with parameters `theta`.
    pub fn spec(&self, theta: &DVector<f64>) -> Value {
        let mut v = self.base.clone();
        for (p, x) in self.paths.iter().zip(theta.iter()) {
            if let Some(slot) = v.pointer_mut(p) {
                *slot = Value::from(*x);
            }
        }
        v
    }

    fn model(&self, theta: &DVector<f64>) -> Result<ForwardModel> {
        let spec: ModelSpec = serde_json::from_value(self.spec(theta)).map_err(|e| Error::Invalid {
            arg: "model",
            message: format!("malformed model: {e}"),
        })?;
        let mut m = ForwardModel::new(&spec)?;
        m.set_frame_orientations(self.data.orientations.clone());
        Ok(m)
    }

    /// Weighted residuals `w ∘ (model − measured)` (T·N·3), NaN-free where `w = 0`.
    pub fn residuals_of(&self, pred: &[Vector3<f64>]) -> Vec<f64> {
        let mut r = Vec::with_capacity(pred.len() * 3);
        for ((p, m), w) in pred.iter().zip(&self.data.measured).zip(&self.data.weights) {
            for a in 0..3 {
                r.push(if w[a] != 0.0 { (p[a] - m[a]) * w[a] } else { 0.0 });
            }
        }
        r
    }

    /// Weighted residuals and the Jacobian (rows: residuals, columns: parameters).
    pub fn jacobian(&self, theta: &DVector<f64>) -> Result<(DVector<f64>, DMatrix<f64>)> {
        self.jacobian_at(theta, &self.data.poses)
    }

    /// [`Self::jacobian`] at other poses than the data's (same count).
    fn jacobian_at(&self, theta: &DVector<f64>, poses: &[PoseState]) -> Result<(DVector<f64>, DMatrix<f64>)> {
        let m0 = self.model(theta)?;
        let fields = m0.source_fields(poses, &self.data.t)?;
        let pred0 = m0.respond(&fields, &self.data.t);
        let r0 = self.residuals_of(&pred0);
        let cols: Vec<Result<Vec<f64>>> = (0..self.paths.len())
            .into_par_iter()
            .map(|j| {
                let mut th = theta.clone();
                th[j] += self.steps[j];
                let mj = self.model(&th)?;
                let pred = if let Some(i) = self.one_sensor[j] {
                    let mut f = fields.clone();
                    mj.update_source_sensor(poses, &self.data.t, i, &mut f)?;
                    mj.respond(&f, &self.data.t)
                } else if self.on_source[j] {
                    mj.predict(poses, &self.data.t)?
                } else {
                    mj.respond(&fields, &self.data.t)
                };
                let rj = self.residuals_of(&pred);
                Ok(rj.iter().zip(&r0).map(|(a, b)| (a - b) / self.steps[j]).collect())
            })
            .collect();
        let mut jac = DMatrix::zeros(r0.len(), self.paths.len());
        for (j, c) in cols.into_iter().enumerate() {
            jac.set_column(j, &DVector::from_vec(c?));
        }
        Ok((DVector::from_vec(r0), jac))
    }
}

impl CalibrationProblem<'_> {
    /// χ² at `theta` and `poses` (NaN when the model cannot be evaluated).
    fn cost_at(&self, theta: &DVector<f64>, poses: &[PoseState]) -> f64 {
        match self.model(theta).and_then(|m| m.predict(poses, &self.data.t)) {
            Ok(pred) => self.residuals_of(&pred).iter().map(|r| r * r).sum(),
            Err(_) => f64::NAN,
        }
    }
}

impl Problem<Dyn> for CalibrationProblem<'_> {
    type State = DVector<f64>;

    fn dim(&self) -> Dyn {
        Dyn(self.paths.len())
    }

    fn cost(&self, theta: &DVector<f64>) -> f64 {
        self.cost_at(theta, &self.data.poses)
    }

    fn linearize(&self, theta: &DVector<f64>, jtj: &mut DMatrix<f64>, jtr: &mut DVector<f64>) -> f64 {
        match self.jacobian(theta) {
            Ok((r, j)) => {
                let jt = j.transpose(); // a blocked GEMM: ~10x faster than tr_mul at this size
                *jtj = &jt * &j;
                *jtr = &jt * &r;
                r.norm_squared()
            }
            Err(_) => {
                jtj.fill(f64::NAN);
                jtr.fill(f64::NAN);
                f64::NAN
            }
        }
    }

    fn retract(&self, theta: &DVector<f64>, d: &DVector<f64>) -> DVector<f64> {
        theta + d
    }

    fn state_norm(&self, theta: &DVector<f64>) -> f64 {
        theta.norm() + 1.0
    }
}

/// Result of a calibration.
pub struct CalibrationResult {
    /// Fitted parameters.
    pub theta: DVector<f64>,
    /// Final χ².
    pub chi2: f64,
    /// LM iterations.
    pub iterations: usize,
    /// Termination reason.
    pub termination: Termination,
    /// `JᵀJ` at the solution (the inverse is the parameter covariance).
    pub jtj: DMatrix<f64>,
}

/// Fit the free parameters.
pub fn calibrate(problem: &CalibrationProblem, opts: &LmOptions) -> CalibrationResult {
    let rep = solve(problem, problem.initial(), opts);
    CalibrationResult {
        theta: rep.x,
        chi2: rep.cost,
        iterations: rep.iterations,
        termination: rep.termination,
        jtj: rep.jtj,
    }
}

// ------------------------------------------------------------ poses free too

/// Weighted pose Jacobian of one frame: 3N rows; columns: position (mm) and
/// the axis's tangent rotation (rad), as in [`retract_pose`].
type PoseJacobian = OMatrix<f64, Dyn, Const<5>>;
type Mat5 = SMatrix<f64, 5, 5>;
type Vec5 = SVector<f64, 5>;

/// `(V + diag(extra))⁻¹` of a 5x5 normal matrix, robust to a frame without
/// usable readings (zero matrix: zero inverse) or a rank-deficient one.
fn damped_inverse(v: &Mat5, extra: &Vec5) -> Mat5 {
    let tr = v.trace();
    if tr.is_nan() || tr <= 0.0 || tr.is_infinite() {
        return Mat5::zeros();
    }
    let mut a = *v;
    for i in 0..5 {
        a[(i, i)] += extra[i] + 1e-13 * tr;
    }
    match a.cholesky() {
        Some(c) => c.inverse(),
        None => a.pseudo_inverse(1e-14 * tr).unwrap_or_else(|_| Mat5::zeros()),
    }
}

/// The joint normal equations, split into the shared block (parameters) and
/// one 5x5 block per frame (its pose).
struct JointLinearization {
    jt: DMatrix<f64>,
    jp: Vec<PoseJacobian>,
    /// `Jθᵀ Jθ` and `Jθᵀ r`.
    u: DMatrix<f64>,
    et: DVector<f64>,
    /// Per frame: `Jθ,gᵀ Jp,g` (P x 5), `Jp,gᵀ Jp,g`, `Jp,gᵀ r_g`.
    w: Vec<OMatrix<f64, Dyn, Const<5>>>,
    v: Vec<Mat5>,
    ep: Vec<Vec5>,
}

impl CalibrationProblem<'_> {
    fn n_sensors(&self) -> usize {
        self.data.measured.len() / self.data.poses.len().max(1)
    }

    /// Weighted pose Jacobians of every frame ([`pose_jacobian`]).
    fn pose_jacobians(&self, m: &ForwardModel, poses: &[PoseState]) -> Vec<PoseJacobian> {
        let n = self.n_sensors();
        let t0 = self.data.t.first().copied().unwrap_or(0.0);
        poses
            .par_iter()
            .enumerate()
            .map(|(k, x)| {
                let w = &self.data.weights[k * n..(k + 1) * n];
                let mut at = vec![Vector3::zeros(); n];
                let r0 = m.frame_orientation(k);
                m.predict_frame_oriented(&x.position, &x.axis, r0, self.data.t[k], t0, &mut at);
                let rows = pose_jacobian(m, x, r0, self.data.t[k], t0, w, &at);
                PoseJacobian::from_fn(3 * n, |r, c| rows[r][c])
            })
            .collect()
    }

    /// Weighted residuals and Jacobian with the poses profiled out: in each
    /// frame the part along that frame's pose Jacobian is projected away, so
    /// `|r̃ + J̃ δ|²` is, to first order, the χ² after the step `δ` with every
    /// pose re-optimised. With the poses at their optimum for `theta`,
    /// `r̃ = r`. This is what a candidate effect can explain when no
    /// reference poses pin the magnet down.
    pub fn profiled_jacobian(&self, theta: &DVector<f64>) -> Result<(DVector<f64>, DMatrix<f64>)> {
        let (mut r, mut j) = self.jacobian(theta)?;
        let m = self.model(theta)?;
        let jp = self.pose_jacobians(&m, &self.data.poses);
        let rows = 3 * self.n_sensors();
        let k = j.ncols();
        let blocks: Vec<DMatrix<f64>> = jp
            .par_iter()
            .enumerate()
            .map(|(g, a)| {
                let mut x = DMatrix::zeros(rows, k + 1);
                x.column_mut(0).copy_from(&r.rows(g * rows, rows));
                x.columns_mut(1, k).copy_from(&j.rows(g * rows, rows));
                let vinv = damped_inverse(&a.tr_mul(a), &Vec5::zeros());
                let y = vinv * a.tr_mul(&x);
                x -= a * y;
                x
            })
            .collect();
        for (g, x) in blocks.into_iter().enumerate() {
            r.rows_mut(g * rows, rows).copy_from(&x.column(0));
            j.rows_mut(g * rows, rows).copy_from(&x.columns(1, k));
        }
        Ok((r, j))
    }

    fn linearize_joint(&self, theta: &DVector<f64>, poses: &[PoseState]) -> Result<JointLinearization> {
        let (r, jt) = self.jacobian_at(theta, poses)?;
        let m = self.model(theta)?;
        let jp = self.pose_jacobians(&m, poses);
        let rows = 3 * self.n_sensors();
        let jtt = jt.transpose(); // a blocked GEMM: ~10x faster than tr_mul at this size
        let u = &jtt * &jt;
        let et = &jtt * &r;
        let per: Vec<_> = jp
            .par_iter()
            .enumerate()
            .map(|(g, a)| {
                let jb = jt.rows(g * rows, rows);
                let rb = r.rows(g * rows, rows);
                (jb.tr_mul(a), a.tr_mul(a), a.tr_mul(&rb))
            })
            .collect();
        let mut w = Vec::with_capacity(per.len());
        let mut v = Vec::with_capacity(per.len());
        let mut ep = Vec::with_capacity(per.len());
        for (a, b, c) in per {
            w.push(a);
            v.push(b);
            ep.push(c);
        }
        Ok(JointLinearization {
            jt,
            jp,
            u,
            et,
            w,
            v,
            ep,
        })
    }
}

/// Reduced (Schur-complement) system of the damped joint normal equations:
/// `S = U + μ·diag(su) − Σ_g W_g (V_g + μ·diag(sv_g))⁻¹ W_gᵀ`,
/// `b = −eθ + Σ_g W_g (V_g + μ·diag(sv_g))⁻¹ e_g`, and the inverses.
fn reduce(
    lin: &JointLinearization,
    mu: f64,
    su: &DVector<f64>,
    sv: &[Vec5],
) -> (DMatrix<f64>, DVector<f64>, Vec<Mat5>) {
    let k = lin.u.nrows();
    let vinv: Vec<Mat5> = lin
        .v
        .par_iter()
        .zip(sv)
        .map(|(v, s)| damped_inverse(v, &(s * mu)))
        .collect();
    let (sum_s, sum_b) = (0..lin.v.len())
        .into_par_iter()
        .fold(
            || (DMatrix::zeros(k, k), DVector::zeros(k)),
            |(mut s, mut b), g| {
                let wv = &lin.w[g] * vinv[g];
                s += &wv * lin.w[g].transpose();
                b += &wv * lin.ep[g];
                (s, b)
            },
        )
        .reduce(
            || (DMatrix::zeros(k, k), DVector::zeros(k)),
            |a, b| (a.0 + b.0, a.1 + b.1),
        );
    let mut s = &lin.u - sum_s;
    for i in 0..k {
        s[(i, i)] += mu * su[i];
    }
    (s, sum_b - &lin.et, vinv)
}

/// Result of a joint calibration, the poses estimated too.
pub struct JointResult {
    /// Fitted parameters.
    pub theta: DVector<f64>,
    /// Fitted poses, one per frame.
    pub poses: Vec<PoseState>,
    /// Final χ².
    pub chi2: f64,
    /// LM iterations.
    pub iterations: usize,
    /// Termination reason.
    pub termination: Termination,
    /// Information on the parameters with every pose free: the Schur
    /// complement of the poses in `JᵀJ` at the solution (its inverse is the
    /// parameters' marginal covariance).
    pub information: DMatrix<f64>,
}

/// The damped step of the joint LM: the parameters' step from the reduced
/// (Schur) system, each pose's step by back-substitution, and the linear
/// model's cost reduction `−2 δ·e − |J δ|²`; `None` when the reduced system
/// cannot be solved or gives a non-finite step.
fn joint_step(
    lin: &JointLinearization,
    mu: f64,
    su: &DVector<f64>,
    sv: &[Vec5],
    rows: usize,
) -> Option<(DVector<f64>, Vec<Vec5>, f64)> {
    let (s, b, vinv) = reduce(lin, mu, su, sv);
    let dtheta = if su.is_empty() {
        Some(DVector::zeros(0))
    } else {
        s.cholesky().map(|c| c.solve(&b))
    };
    let dtheta = dtheta.filter(|d| d.iter().all(|x| x.is_finite()))?;
    let dposes: Vec<Vec5> = (0..sv.len())
        .map(|g| vinv[g] * (-lin.ep[g] - lin.w[g].tr_mul(&dtheta)))
        .collect();
    let mut jd = &lin.jt * &dtheta;
    for (g, (a, d)) in lin.jp.iter().zip(&dposes).enumerate() {
        let mut blk = jd.rows_mut(g * rows, rows);
        blk += a * d;
    }
    let lin_gain: f64 = dtheta.dot(&lin.et) + lin.ep.iter().zip(&dposes).map(|(e, d)| e.dot(d)).sum::<f64>();
    Some((dtheta, dposes, -2.0 * lin_gain - jd.norm_squared()))
}

/// Fit the free parameters and every frame's pose jointly (blind
/// calibration: no reference poses). Levenberg-Marquardt on the full problem
/// (P + 5T unknowns) with Moré scaling and Nielsen damping, each step solved
/// by eliminating the 5x5 pose blocks (Schur complement), so a step costs
/// O(T·P²) rather than O((P + 5T)³). The poses start at the data's poses
/// (for example those of a nominal localiser).
pub fn calibrate_joint(problem: &CalibrationProblem, opts: &LmOptions) -> Result<JointResult> {
    let mut theta = problem.initial();
    let mut poses = problem.data.poses.clone();
    let mut cost = problem.cost_at(&theta, &poses);
    if !cost.is_finite() {
        return Err(Error::Invalid {
            arg: "model",
            message: "the model cannot be evaluated at the starting parameters and poses".into(),
        });
    }
    let k = theta.len();
    let rows = 3 * problem.n_sensors();
    let mut su = DVector::<f64>::zeros(k);
    let mut sv = vec![Vec5::zeros(); poses.len()];
    let mut mu = opts.initial_damping;
    let mut nu = 2.0;
    let mut lin = problem.linearize_joint(&theta, &poses)?;
    let mut termination = Termination::MaxIterations;
    let mut iterations = 0;
    'outer: while iterations < opts.max_iterations {
        iterations += 1;
        for i in 0..k {
            su[i] = su[i].max(lin.u[(i, i)]).max(1e-300);
        }
        for (s, v) in sv.iter_mut().zip(&lin.v) {
            for i in 0..5 {
                s[i] = s[i].max(v[(i, i)]).max(1e-300);
            }
        }
        let gmax = lin
            .et
            .iter()
            .chain(lin.ep.iter().flat_map(|e| e.iter()))
            .fold(0.0f64, |m, x| m.max(x.abs()));
        if gmax <= opts.gtol * cost.max(1e-300) {
            termination = Termination::GradientTolerance;
            break;
        }
        loop {
            if let Some((dtheta, dposes, predicted)) = joint_step(&lin, mu, &su, &sv, rows) {
                let th_new = &theta + &dtheta;
                let poses_new: Vec<PoseState> = poses.iter().zip(&dposes).map(|(x, d)| retract_pose(x, d)).collect();
                let c_new = problem.cost_at(&th_new, &poses_new);
                let actual = cost - c_new;
                // a lower cost where the Jacobian cannot be evaluated (a finite-difference step
                // that puts a sensor inside the magnet or its image) is rejected like a higher one
                let relinearized = if c_new.is_finite() && actual > 0.0 {
                    problem.linearize_joint(&th_new, &poses_new).ok()
                } else {
                    None
                };
                if let Some(l) = relinearized {
                    lin = l;
                    let rho = if predicted > 0.0 { actual / predicted } else { 0.0 };
                    mu *= (1.0 - (2.0 * rho - 1.0).powi(3)).max(1.0 / 3.0);
                    nu = 2.0;
                    let small_theta = dtheta.norm() <= opts.xtol * (theta.norm() + 1.0);
                    let small_poses = poses
                        .iter()
                        .zip(&dposes)
                        .all(|(x, d)| d.norm() <= opts.xtol * (x.position.norm() + 1.0));
                    let old = cost;
                    theta = th_new;
                    poses = poses_new;
                    cost = c_new;
                    if actual <= opts.ftol * old {
                        termination = Termination::CostTolerance;
                        break 'outer;
                    }
                    if small_theta && small_poses {
                        termination = Termination::StepTolerance;
                        break 'outer;
                    }
                    break;
                }
            }
            mu *= nu;
            nu *= 2.0;
            if !mu.is_finite() || mu > 1e32 {
                termination = Termination::Stalled;
                break 'outer;
            }
        }
    }
    let (information, _, _) = reduce(&lin, 0.0, &su, &sv);
    Ok(JointResult {
        theta,
        poses,
        chi2: cost,
        iterations,
        termination,
        information,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn recovers_background_gain_and_moment_from_reference_poses() {
        let sensors = grid_sensors();
        let truth = json!({
            "sensor_positions_mm": sensors,
            "source": {"model": "dipole", "shape": "ring", "strength_uT_mm3": 2.53e8},
            "effects": [
                {"name": "background_field", "params": {"field_uT": [18.0, -4.0, -42.0]}},
                {"name": "moment_scale", "params": {"scale": 0.94}},
                {"name": "sensor_gain", "params": {"gain": (0..25).map(|i| if i == 0 { [1.0, 1.0, 1.0] } else { [1.0 + 0.01 * (i % 7) as f64, 0.98, 1.03] }).collect::<Vec<_>>()}},
            ]
        });
        let m = ForwardModel::from_json(&truth.to_string()).unwrap();
        let poses = some_poses(60);
        let t = vec![0.0; poses.len()];
        let measured = m.predict(&poses, &t).unwrap();
        let data = CalibrationData {
            weights: vec![Vector3::repeat(1.0 / 0.3); measured.len()],
            poses,
            t,
            measured,
            orientations: None,
        };
        // start from nominal: zero background, scale 1, unit gains
        let mut start = truth.clone();
        start["effects"][0]["params"]["field_uT"] = json!([0.0, 0.0, 0.0]);
        start["effects"][1]["params"]["scale"] = json!(1.0);
        start["effects"][2]["params"]["gain"] = json!(vec![[1.0, 1.0, 1.0]; 25]);
        let mut paths = vec![];
        let mut steps = vec![];
        for a in 0..3 {
            paths.push(format!("/effects/0/params/field_uT/{a}"));
            steps.push(1e-3);
        }
        paths.push("/effects/1/params/scale".into());
        steps.push(1e-6);
        // gains of sensors 1..25 (sensor 0 fixed: the common gain is the moment scale)
        for i in 1..25 {
            for a in 0..3 {
                paths.push(format!("/effects/2/params/gain/{i}/{a}"));
                steps.push(1e-6);
            }
        }
        let pb = CalibrationProblem::new(&start.to_string(), paths, steps, &data).unwrap();
        let res = calibrate(&pb, &LmOptions::default());
        assert!(res.termination.converged(), "{:?}", res.termination);
        assert!(res.chi2 < 1e-6, "chi2 {}", res.chi2);
        assert!((res.theta[3] - 0.94).abs() < 1e-6, "scale {}", res.theta[3]);
        assert!((res.theta[4 + 3 * 4 + 1] - 0.98).abs() < 1e-6, "gain of sensor 5, y");
        assert!((res.theta[2] + 42.0).abs() < 1e-3);
    }

    #[test]
    fn bad_paths_are_clear_errors() {
        let spec = json!({"sensor_positions_mm": [[0.0, 0.0, 0.0]], "source": {"model": "dipole", "shape": "ring", "strength_uT_mm3": 1e8}, "effects": []});
        let data = CalibrationData {
            poses: vec![],
            t: vec![],
            measured: vec![],
            weights: vec![],
            orientations: None,
        };
        let err = CalibrationProblem::new(&spec.to_string(), vec!["/effects/0/params/x".into()], vec![1.0], &data)
            .err()
            .unwrap();
        assert!(err.to_string().contains("not a numeric parameter"), "{err}");
    }

    fn grid_sensors() -> Vec<[f64; 3]> {
        (0..25)
            .map(|i| [-80.0 + 40.0 * (i % 5) as f64, -80.0 + 40.0 * (i / 5) as f64, 0.0])
            .collect()
    }

    fn some_poses(n: usize) -> Vec<PoseState> {
        (0..n)
            .map(|k| PoseState {
                position: Vector3::new(
                    -70.0 + 2.3 * k as f64,
                    50.0 - 1.7 * k as f64,
                    60.0 + (k % 9) as f64 * 9.0,
                ),
                axis: Vector3::new((k as f64).sin(), (k as f64).cos(), 1.5).normalize(),
                strength: 2.53e8,
                background: Vector3::zeros(),
            })
            .collect()
    }

    #[test]
    fn joint_fit_recovers_parameters_and_poses_without_reference_poses() {
        let truth = json!({
            "sensor_positions_mm": grid_sensors(),
            "source": {"model": "dipole", "shape": "ring", "strength_uT_mm3": 2.53e8},
            "effects": [
                {"name": "background_field", "params": {"field_uT": [18.0, -4.0, -42.0]}},
                {"name": "moment_scale", "params": {"scale": 0.94}},
            ]
        });
        let m = ForwardModel::from_json(&truth.to_string()).unwrap();
        let true_poses = some_poses(40);
        let t = vec![0.0; true_poses.len()];
        let measured = m.predict(&true_poses, &t).unwrap();
        // starts: every pose off by a few mm and degrees
        let start_poses: Vec<PoseState> = true_poses
            .iter()
            .enumerate()
            .map(|(k, x)| {
                let d = Vec5::new(
                    2.0 * (k as f64).cos(),
                    -1.5,
                    3.0 * (0.3 * k as f64).sin(),
                    0.03,
                    -0.02 * (k % 3) as f64,
                );
                retract_pose(x, &d)
            })
            .collect();
        let data = CalibrationData {
            weights: vec![Vector3::repeat(1.0 / 0.3); measured.len()],
            poses: start_poses,
            t,
            measured,
            orientations: None,
        };
        let mut start = truth.clone();
        start["effects"][0]["params"]["field_uT"] = json!([0.0, 0.0, 0.0]);
        start["effects"][1]["params"]["scale"] = json!(1.0);
        let paths: Vec<String> = (0..3)
            .map(|a| format!("/effects/0/params/field_uT/{a}"))
            .chain(["/effects/1/params/scale".to_string()])
            .collect();
        let steps = vec![1e-3, 1e-3, 1e-3, 1e-6];
        let pb = CalibrationProblem::new(&start.to_string(), paths, steps, &data).unwrap();
        // with the poses held at the wrong starts the parameters come out wrong
        let fixed = calibrate(&pb, &LmOptions::default());
        assert!(fixed.chi2 > 1e3, "fixed-pose chi2 {}", fixed.chi2);
        let res = calibrate_joint(&pb, &LmOptions::default()).unwrap();
        assert!(res.termination.converged(), "{:?}", res.termination);
        assert!(res.chi2 < 1e-6, "chi2 {}", res.chi2);
        assert!((res.theta[3] - 0.94).abs() < 1e-6, "scale {}", res.theta[3]);
        assert!((res.theta[2] + 42.0).abs() < 1e-4, "bz {}", res.theta[2]);
        for (a, b) in res.poses.iter().zip(&true_poses) {
            assert!((a.position - b.position).norm() < 1e-5);
            assert!(a.axis.dot(&b.axis) > 1.0 - 1e-10);
        }
        // the marginal information is the Schur complement: smaller than JᵀJ
        // with the poses fixed, and positive definite here
        let at_truth = CalibrationData {
            poses: res.poses.clone(),
            ..data.clone()
        };
        let pb_truth =
            CalibrationProblem::new(&start.to_string(), pb.paths.clone(), pb.steps.clone(), &at_truth).unwrap();
        let (_, j) = pb_truth.jacobian(&res.theta).unwrap();
        let full = j.tr_mul(&j);
        assert!(res.information[(3, 3)] < full[(3, 3)]);
        assert!(res.information[(3, 3)] > 0.0);
        assert!(res.information.clone().cholesky().is_some());
    }

    #[test]
    fn profiled_jacobian_removes_what_the_poses_can_absorb() {
        // the array's translation against the reference frame is exactly a
        // common shift of every pose: with the poses free it explains nothing
        let spec = json!({
            "sensor_positions_mm": grid_sensors(),
            "source": {"model": "dipole", "shape": "ring", "strength_uT_mm3": 2.53e8},
            "effects": [
                {"name": "array_pose", "params": {"rotation_deg": [0.0, 0.0, 0.0], "translation_mm": [0.0, 0.0, 0.0]}},
                {"name": "background_field", "params": {"field_uT": [0.0, 0.0, 0.0]}},
            ]
        });
        let m = ForwardModel::from_json(&spec.to_string()).unwrap();
        let poses = some_poses(12);
        let t = vec![0.0; poses.len()];
        let mut measured = m.predict(&poses, &t).unwrap();
        for (i, b) in measured.iter_mut().enumerate() {
            b.x += 0.5 * ((i % 7) as f64 - 3.0);
        }
        let data = CalibrationData {
            weights: vec![Vector3::repeat(1.0 / 0.3); measured.len()],
            poses,
            t,
            measured,
            orientations: None,
        };
        let paths = vec![
            "/effects/0/params/translation_mm/0".to_string(),
            "/effects/1/params/field_uT/0".to_string(),
        ];
        let pb = CalibrationProblem::new(&spec.to_string(), paths, vec![1e-3, 1e-3], &data).unwrap();
        let (r, j) = pb.jacobian(&pb.initial()).unwrap();
        let (rp, jp) = pb.profiled_jacobian(&pb.initial()).unwrap();
        assert!(
            jp.column(0).norm() < 1e-4 * j.column(0).norm(),
            "{} vs {}",
            jp.column(0).norm(),
            j.column(0).norm()
        );
        // a uniform background is not a pose change: most of it survives
        assert!(jp.column(1).norm() > 0.5 * j.column(1).norm());
        // projections only remove: the profiled residual is never larger
        assert!(rp.norm() <= r.norm() + 1e-12);
    }

    #[test]
    fn single_sensor_columns_equal_full_re_evaluation() {
        // sensor_position columns re-evaluate one sensor only; they must equal
        // a forward difference of the whole model (image term and gradient on)
        let spec = json!({
            "sensor_positions_mm": grid_sensors(),
            "source": {"model": "exact", "shape": "ring", "strength_uT_mm3": 2.53e8,
                       "inner_radius_mm": 2.0, "outer_radius_mm": 5.0, "length_mm": 6.0},
            "effects": [
                {"name": "sensor_position", "params": {"delta_mm": vec![[0.1, -0.2, 0.05]; 25]}},
                {"name": "soft_iron_image", "params": {"plane_z_mm": -12.0, "strength": 0.03}},
                {"name": "field_gradient", "params": {"components_uT_per_mm": [0.01, -0.02, 0.003, 0.0, 0.01]}},
            ]
        });
        let m = ForwardModel::from_json(&spec.to_string()).unwrap();
        let poses = some_poses(9);
        let t = vec![0.0; poses.len()];
        let measured = m.predict(&poses, &t).unwrap();
        let data = CalibrationData {
            weights: vec![Vector3::repeat(2.0); measured.len()],
            poses: poses.clone(),
            t: t.clone(),
            measured,
            orientations: None,
        };
        let paths = vec![
            "/effects/0/params/delta_mm/7/2".to_string(),
            "/effects/0/params/delta_mm/13/0".to_string(),
        ];
        let h = 1e-3;
        let pb = CalibrationProblem::new(&spec.to_string(), paths.clone(), vec![h, h], &data).unwrap();
        assert_eq!(pb.one_sensor, vec![Some(7), Some(13)]);
        let (_, j) = pb.jacobian(&pb.initial()).unwrap();
        for (c, p) in paths.iter().enumerate() {
            let mut moved = spec.clone();
            let v = moved.pointer(p).unwrap().as_f64().unwrap();
            *moved.pointer_mut(p).unwrap() = json!(v + h);
            let pred = ForwardModel::from_json(&moved.to_string())
                .unwrap()
                .predict(&poses, &t)
                .unwrap();
            let base = m.predict(&poses, &t).unwrap();
            let mut worst = 0.0f64;
            for (k, (a, b)) in pred.iter().zip(&base).enumerate() {
                for ax in 0..3 {
                    let want = 2.0 * (a[ax] - b[ax]) / h;
                    worst = worst.max((j[(3 * k + ax, c)] - want).abs());
                }
            }
            assert!(worst < 1e-9 * j.column(c).amax().max(1.0), "column {c}: {worst}");
            assert!(j.column(c).amax() > 1e-3, "column {c} is not empty");
        }
    }
}
