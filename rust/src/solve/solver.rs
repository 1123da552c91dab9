//! A Levenberg–Marquardt solver that knows nothing of magnets.
//!
//! A [`Problem`] supplies the cost `Σ rᵢ²` and the normal equations `JᵀJ`,
//! `Jᵀr` of its residual vector at a state, and a retraction `x ⊞ δ` so that
//! states may live on a manifold (a unit axis updated in its tangent plane).
//! The residual vector may be any length; the parameter dimension `P` is a
//! const generic, so every matrix on the hot path is fixed-size and nothing
//! is allocated per iteration.
//!
//! Algorithm (Madsen, Nielsen & Tingleff, *Methods for non-linear least
//! squares problems*, 2004; Moré, *The Levenberg–Marquardt algorithm:
//! implementation and theory*, 1978):
//! * step `(JᵀJ + μ D) δ = −Jᵀr`, `D` the Marquardt/Moré scaling: the running
//!   maximum of `diag(JᵀJ)`, so the damping is invariant to parameter units;
//! * gain ratio `ρ = (F(x) − F(x ⊞ δ)) / (L(0) − L(δ))`; on success
//!   `μ ← μ · max(1/3, 1 − (2ρ − 1)³)`, `ν ← 2` (Nielsen), on failure
//!   `μ ← μ ν`, `ν ← 2ν`;
//! * a step whose cost is not finite is rejected like any failed step; it can
//!   never end in convergence;
//! * termination: relative cost reduction `≤ ftol` (or a predicted one `≤
//!   FINAL_STEP_FTOL · ftol` for a nearly undamped step, taken unevaluated:
//!   [`FINAL_STEP_FTOL`]), relative step `≤ xtol`,
//!   scaled gradient (cosine between `r` and the columns of `J`) `≤ gtol`, the
//!   iteration cap, or a stall when the damping overflows.

use nalgebra::allocator::Allocator;
use nalgebra::{Const, DefaultAllocator, Dim, OMatrix, OVector};

/// A nonlinear least-squares problem in `D` (tangent) parameters: a
/// compile-time size (`Const<P>`, no heap allocation on the hot path) or a
/// run-time one (`Dyn`, for calibration problems with many parameters).
pub trait Problem<D: Dim>
where
    DefaultAllocator: Allocator<D, D> + Allocator<D>,
{
    /// The state; may be a manifold point, updated only through [`Problem::retract`].
    type State: Clone;

    /// The parameter dimension.
    fn dim(&self) -> D;

    /// Sum of squared residuals at `x` (may be non-finite: the step is rejected).
    fn cost(&self, x: &Self::State) -> f64;

    /// Fill `jtj = JᵀJ` and `jtr = Jᵀr` at `x` and return the cost `Σ r²`.
    fn linearize(&self, x: &Self::State, jtj: &mut OMatrix<f64, D, D>, jtr: &mut OVector<f64, D>) -> f64;

    /// `x ⊞ δ`: the state reached by the tangent step `δ`.
    fn retract(&self, x: &Self::State, delta: &OVector<f64, D>) -> Self::State;

    /// Size of `x` for the relative step test (`‖δ‖ ≤ xtol (‖x‖ + xtol)`).
    fn state_norm(&self, x: &Self::State) -> f64;
}

/// Why the solver stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Termination {
    /// Relative cost reduction of an accepted step below `ftol`, or the
    /// predicted reduction of a nearly undamped step below it.
    CostTolerance,
    /// Relative step length below `xtol`.
    StepTolerance,
    /// Scaled gradient below `gtol` (includes an exactly zero residual).
    GradientTolerance,
    /// The iteration cap was reached.
    MaxIterations,
    /// No step could reduce the cost (damping overflowed).
    Stalled,
    /// The cost at the starting point was not finite.
    NonFiniteStart,
}

impl Termination {
    /// Whether this reason counts as convergence.
    pub fn converged(self) -> bool {
        matches!(
            self,
            Termination::CostTolerance | Termination::StepTolerance | Termination::GradientTolerance
        )
    }

    /// A stable lower-case name (used by the bindings and in files).
    pub fn as_str(self) -> &'static str {
        match self {
            Termination::CostTolerance => "cost_tolerance",
            Termination::StepTolerance => "step_tolerance",
            Termination::GradientTolerance => "gradient_tolerance",
            Termination::MaxIterations => "max_iterations",
            Termination::Stalled => "stalled",
            Termination::NonFiniteStart => "non_finite_start",
        }
    }

    /// All reasons, in the order of their numeric codes.
    pub const ALL: [Termination; 6] = [
        Termination::CostTolerance,
        Termination::StepTolerance,
        Termination::GradientTolerance,
        Termination::MaxIterations,
        Termination::Stalled,
        Termination::NonFiniteStart,
    ];

    /// Numeric code (index into [`Termination::ALL`]).
    pub fn code(self) -> u8 {
        Termination::ALL.iter().position(|&t| t == self).unwrap_or(0) as u8
    }
}

/// The last step is taken unevaluated when its predicted cost reduction is at
/// most `FINAL_STEP_FTOL · ftol` of the cost (and the damping is small). Near
/// the minimum Gauss–Newton converges linearly at a rate set by the residual,
/// so the error left after that step is far below the step itself: on noisy
/// tracked frames of three rigs (paper 5 × 5, 4 × 4 patch, MLX board) the poses
/// stay within 3e-7–9e-7 mm of a solve to `ftol = 1e-17` (as with the old stop
/// at `ftol` without the step) with 12–25 % fewer linearisations. The returned
/// cost is that of the returned state (one field pass, no Jacobian); `JᵀJ`
/// that of the state before the step.
pub const FINAL_STEP_FTOL: f64 = 1e4;

/// The most the final-step test takes of the cost, whatever `ftol`: a loose
/// `ftol` (1e-4, say) must not end the solve at its first lightly damped step
/// (found by review: 4.9 mm median error at `ftol = 1e-4` without this cap).
pub const FINAL_STEP_MAX: f64 = 1e-8;

/// Solver settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LmOptions {
    /// Iteration cap (each iteration solves one damped system).
    pub max_iterations: usize,
    /// Relative cost reduction tolerance.
    pub ftol: f64,
    /// Relative step tolerance.
    pub xtol: f64,
    /// Scaled-gradient tolerance.
    pub gtol: f64,
    /// Initial damping, relative to the scaling diagonal.
    pub initial_damping: f64,
}

impl Default for LmOptions {
    fn default() -> Self {
        LmOptions {
            max_iterations: 100,
            ftol: 1e-12,
            xtol: 1e-10,
            gtol: 1e-10,
            initial_damping: 1e-3,
        }
    }
}

/// What a solve returns.
#[derive(Debug, Clone)]
pub struct LmReport<S, D: Dim>
where
    DefaultAllocator: Allocator<D, D>,
{
    /// Final state.
    pub x: S,
    /// Final cost `Σ r²`.
    pub cost: f64,
    /// Iterations (damped systems solved).
    pub iterations: usize,
    /// Cost evaluations (including rejected steps).
    pub evaluations: usize,
    /// Why it stopped.
    pub termination: Termination,
    /// `JᵀJ` at the final state (for the covariance `σ² (JᵀJ)⁻¹`).
    pub jtj: OMatrix<f64, D, D>,
}

impl<S, D: Dim> LmReport<S, D>
where
    DefaultAllocator: Allocator<D, D>,
{
    /// Whether the solver met a convergence test.
    pub fn converged(&self) -> bool {
        self.termination.converged()
    }
}

/// Minimise the problem from `x0`.
pub fn solve<D: Dim, Pr: Problem<D>>(problem: &Pr, x0: Pr::State, opts: &LmOptions) -> LmReport<Pr::State, D>
where
    DefaultAllocator: Allocator<D, D> + Allocator<D>,
{
    let d = problem.dim();
    let p = d.value();
    let mut x = x0;
    let mut jtj = OMatrix::<f64, D, D>::zeros_generic(d, d);
    let mut jtr = OVector::<f64, D>::zeros_generic(d, Const::<1>);
    let mut cost = problem.linearize(&x, &mut jtj, &mut jtr);
    let mut evaluations = 1;
    let report = |x, cost, iterations, evaluations, termination, jtj| LmReport {
        x,
        cost,
        iterations,
        evaluations,
        termination,
        jtj,
    };
    if !cost.is_finite() || jtj.iter().any(|v| !v.is_finite()) || jtr.iter().any(|v| !v.is_finite()) {
        return report(x, cost, 0, evaluations, Termination::NonFiniteStart, jtj);
    }
    let mut scale = OVector::<f64, D>::zeros_generic(d, Const::<1>);
    update_scale(&mut scale, &jtj);
    let mut mu = opts.initial_damping;
    let mut nu = 2.0;
    let mut iterations = 0;
    loop {
        if gradient_small(&jtj, &jtr, cost, opts.gtol) {
            return report(x, cost, iterations, evaluations, Termination::GradientTolerance, jtj);
        }
        if iterations >= opts.max_iterations {
            return report(x, cost, iterations, evaluations, Termination::MaxIterations, jtj);
        }
        if mu > 1e32 {
            return report(x, cost, iterations, evaluations, Termination::Stalled, jtj);
        }
        iterations += 1;
        let mut a = jtj.clone();
        for j in 0..p {
            a[(j, j)] += mu * scale[j];
        }
        let Some(chol) = a.cholesky() else {
            mu *= nu;
            nu *= 2.0;
            continue;
        };
        let delta = -chol.solve(&jtr);
        let step = delta.norm();
        if !step.is_finite() {
            mu *= nu;
            nu *= 2.0;
            continue;
        }
        let xn = problem.retract(&x, &delta);
        let mut scaled = 0.0;
        for j in 0..p {
            scaled += scale[j] * delta[j] * delta[j];
        }
        // L(0) − L(δ) = δᵀ JᵀJ δ + 2 μ δᵀ D δ  (> 0 for a non-zero step)
        let gauss_newton = (&jtj * &delta).dot(&delta);
        let predicted = gauss_newton + 2.0 * mu * scaled;
        // A nearly undamped step that the linear model says cannot lower the cost by
        // more than `FINAL_STEP_FTOL · ftol` of it: the minimum is reached; the step
        // is taken with its cost but without its linearisation (its error is second
        // order in the step), unless it does not lower the cost.
        if predicted <= (FINAL_STEP_FTOL * opts.ftol).min(FINAL_STEP_MAX) * cost && 2.0 * mu * scaled <= gauss_newton {
            let cost_n = problem.cost(&xn);
            evaluations += 1;
            return if cost_n.is_finite() && cost_n <= cost {
                report(xn, cost_n, iterations, evaluations, Termination::CostTolerance, jtj)
            } else {
                report(x, cost, iterations, evaluations, Termination::CostTolerance, jtj)
            };
        }
        let mut jtj_n = OMatrix::<f64, D, D>::zeros_generic(d, d);
        let mut jtr_n = OVector::<f64, D>::zeros_generic(d, Const::<1>);
        let cost_n = problem.linearize(&xn, &mut jtj_n, &mut jtr_n);
        evaluations += 1;
        let finite = cost_n.is_finite() && jtj_n.iter().all(|v| v.is_finite()) && jtr_n.iter().all(|v| v.is_finite());
        let actual = cost - cost_n;
        if finite && actual > 0.0 && predicted > 0.0 {
            let rho = actual / predicted;
            let small_step = step <= opts.xtol * (problem.state_norm(&x) + opts.xtol);
            let small_cost = actual <= opts.ftol * cost;
            x = xn;
            cost = cost_n;
            jtj = jtj_n;
            jtr = jtr_n;
            update_scale(&mut scale, &jtj);
            mu *= (1.0 - (2.0 * rho - 1.0).powi(3)).max(1.0 / 3.0);
            nu = 2.0;
            if small_cost {
                return report(x, cost, iterations, evaluations, Termination::CostTolerance, jtj);
            }
            if small_step {
                return report(x, cost, iterations, evaluations, Termination::StepTolerance, jtj);
            }
        } else {
            // A rejected step: if even a tiny step cannot reduce a finite cost,
            // we are at the minimum to working precision.
            if finite && step <= opts.xtol * (problem.state_norm(&x) + opts.xtol) {
                return report(x, cost, iterations, evaluations, Termination::StepTolerance, jtj);
            }
            mu *= nu;
            nu *= 2.0;
        }
    }
}

fn update_scale<D: Dim>(scale: &mut OVector<f64, D>, jtj: &OMatrix<f64, D, D>)
where
    DefaultAllocator: Allocator<D, D> + Allocator<D>,
{
    for j in 0..scale.len() {
        let d = jtj[(j, j)];
        if d > scale[j] {
            scale[j] = d;
        }
        if scale[j] <= 0.0 {
            scale[j] = 1e-12;
        }
    }
}

/// MINPACK's gradient test: the largest cosine between the residual vector and
/// a column of the Jacobian, `|(Jᵀr)_j| / (‖J_j‖ ‖r‖)`.
fn gradient_small<D: Dim>(jtj: &OMatrix<f64, D, D>, jtr: &OVector<f64, D>, cost: f64, gtol: f64) -> bool
where
    DefaultAllocator: Allocator<D, D> + Allocator<D>,
{
    if cost == 0.0 {
        return true;
    }
    let rnorm = cost.sqrt();
    let mut worst: f64 = 0.0;
    for j in 0..jtr.len() {
        let cn = jtj[(j, j)].sqrt();
        if cn > 0.0 {
            worst = worst.max(jtr[j].abs() / (cn * rnorm));
        }
    }
    worst <= gtol
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{SMatrix, SVector};

    /// Rosenbrock as least squares: r = [10 (y − x²), 1 − x].
    struct Rosenbrock;
    impl Problem<Const<2>> for Rosenbrock {
        fn dim(&self) -> Const<2> {
            Const
        }
        type State = SVector<f64, 2>;
        fn cost(&self, x: &Self::State) -> f64 {
            let r0 = 10.0 * (x[1] - x[0] * x[0]);
            let r1 = 1.0 - x[0];
            r0 * r0 + r1 * r1
        }
        fn linearize(&self, x: &Self::State, jtj: &mut SMatrix<f64, 2, 2>, jtr: &mut SVector<f64, 2>) -> f64 {
            let r = SVector::<f64, 2>::new(10.0 * (x[1] - x[0] * x[0]), 1.0 - x[0]);
            let j = SMatrix::<f64, 2, 2>::new(-20.0 * x[0], 10.0, -1.0, 0.0);
            *jtj = j.transpose() * j;
            *jtr = j.transpose() * r;
            r.norm_squared()
        }
        fn retract(&self, x: &Self::State, d: &SVector<f64, 2>) -> Self::State {
            x + d
        }
        fn state_norm(&self, x: &Self::State) -> f64 {
            x.norm()
        }
    }

    #[test]
    fn rosenbrock_converges_to_minimum() {
        let rep = solve(&Rosenbrock, SVector::<f64, 2>::new(-1.2, 1.0), &LmOptions::default());
        assert!(rep.converged(), "{:?}", rep.termination);
        assert!((rep.x[0] - 1.0).abs() < 1e-8 && (rep.x[1] - 1.0).abs() < 1e-8);
        assert!(rep.iterations > 3 && rep.iterations < 100);
    }

    #[test]
    fn iteration_cap_is_reported() {
        let opts = LmOptions {
            max_iterations: 2,
            ..LmOptions::default()
        };
        let rep = solve(&Rosenbrock, SVector::<f64, 2>::new(-1.2, 1.0), &opts);
        assert_eq!(rep.termination, Termination::MaxIterations);
        assert_eq!(rep.iterations, 2);
        assert!(!rep.converged());
    }

    /// Residual r = x − 3 that turns NaN for x > 1: the solver must never
    /// step there and never report convergence across the wall.
    struct NanWall;
    impl Problem<Const<1>> for NanWall {
        fn dim(&self) -> Const<1> {
            Const
        }
        type State = f64;
        fn cost(&self, x: &f64) -> f64 {
            if *x > 1.0 {
                f64::NAN
            } else {
                (x - 3.0) * (x - 3.0)
            }
        }
        fn linearize(&self, x: &f64, jtj: &mut SMatrix<f64, 1, 1>, jtr: &mut SVector<f64, 1>) -> f64 {
            jtj[(0, 0)] = 1.0;
            jtr[0] = if *x > 1.0 { f64::NAN } else { x - 3.0 };
            self.cost(x)
        }
        fn retract(&self, x: &f64, d: &SVector<f64, 1>) -> f64 {
            x + d[0]
        }
        fn state_norm(&self, x: &f64) -> f64 {
            x.abs()
        }
    }

    #[test]
    fn non_finite_residuals_are_rejected_not_converged() {
        let rep = solve(&NanWall, 0.0, &LmOptions::default());
        assert!(rep.x <= 1.0, "stepped into the NaN region: {}", rep.x);
        assert!(rep.cost.is_finite());
        // It can only creep towards the wall; it must not claim the NaN side.
        let start = solve(&NanWall, 2.0, &LmOptions::default());
        assert_eq!(start.termination, Termination::NonFiniteStart);
        assert!(!start.converged());
    }

    /// A problem whose residual is NaN everywhere except the start.
    struct AllNan;
    impl Problem<Const<1>> for AllNan {
        fn dim(&self) -> Const<1> {
            Const
        }
        type State = f64;
        fn cost(&self, x: &f64) -> f64 {
            if *x == 0.0 {
                1.0
            } else {
                f64::NAN
            }
        }
        fn linearize(&self, x: &f64, jtj: &mut SMatrix<f64, 1, 1>, jtr: &mut SVector<f64, 1>) -> f64 {
            jtj[(0, 0)] = 1.0;
            jtr[0] = -1.0;
            self.cost(x)
        }
        fn retract(&self, x: &f64, d: &SVector<f64, 1>) -> f64 {
            x + d[0]
        }
        fn state_norm(&self, _x: &f64) -> f64 {
            1.0
        }
    }

    #[test]
    fn nan_everywhere_never_converges() {
        let rep = solve(&AllNan, 0.0, &LmOptions::default());
        assert!(!rep.converged(), "{:?}", rep.termination);
        assert_eq!(rep.x, 0.0);
        assert_eq!(rep.termination, Termination::Stalled);
    }

    #[test]
    fn zero_residual_is_gradient_convergence() {
        let rep = solve(&Rosenbrock, SVector::<f64, 2>::new(1.0, 1.0), &LmOptions::default());
        assert_eq!(rep.termination, Termination::GradientTolerance);
        assert_eq!(rep.iterations, 0);
    }

    /// A run-time-sized problem: fit y = Σ_j θ_j x^j (polynomial, 12 terms).
    struct Poly {
        xs: Vec<f64>,
        ys: Vec<f64>,
    }
    impl Problem<nalgebra::Dyn> for Poly {
        type State = nalgebra::DVector<f64>;
        fn dim(&self) -> nalgebra::Dyn {
            nalgebra::Dyn(12)
        }
        fn cost(&self, th: &Self::State) -> f64 {
            self.xs
                .iter()
                .zip(&self.ys)
                .map(|(x, y)| {
                    let m: f64 = (0..12).map(|j| th[j] * x.powi(j as i32)).sum();
                    (m - y).powi(2)
                })
                .sum()
        }
        fn linearize(
            &self,
            th: &Self::State,
            jtj: &mut nalgebra::DMatrix<f64>,
            jtr: &mut nalgebra::DVector<f64>,
        ) -> f64 {
            jtj.fill(0.0);
            jtr.fill(0.0);
            let mut c = 0.0;
            for (x, y) in self.xs.iter().zip(&self.ys) {
                let row = nalgebra::DVector::from_fn(12, |j, _| x.powi(j as i32));
                let r = row.dot(th) - y;
                c += r * r;
                jtj.ger(1.0, &row, &row, 1.0);
                jtr.axpy(r, &row, 1.0);
            }
            c
        }
        fn retract(&self, th: &Self::State, d: &nalgebra::DVector<f64>) -> Self::State {
            th + d
        }
        fn state_norm(&self, th: &Self::State) -> f64 {
            th.norm()
        }
    }

    #[test]
    fn dynamic_size_problems_use_the_same_solver() {
        let truth: Vec<f64> = (0..12).map(|j| ((j * 7) % 5) as f64 - 2.0).collect();
        let xs: Vec<f64> = (0..60).map(|i| -1.0 + i as f64 / 30.0).collect();
        let ys = xs
            .iter()
            .map(|x| (0..12).map(|j| truth[j] * x.powi(j as i32)).sum())
            .collect();
        let rep = solve(&Poly { xs, ys }, nalgebra::DVector::zeros(12), &LmOptions::default());
        assert!(rep.converged(), "{:?}", rep.termination);
        for j in 0..12 {
            assert!((rep.x[j] - truth[j]).abs() < 1e-6, "coefficient {j}: {}", rep.x[j]);
        }
        assert_eq!(rep.jtj.nrows(), 12);
    }

    #[test]
    fn termination_codes_round_trip() {
        for (i, t) in Termination::ALL.iter().enumerate() {
            assert_eq!(t.code() as usize, i);
            assert!(!t.as_str().is_empty());
        }
    }
}
