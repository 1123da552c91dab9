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

use nalgebra::{DMatrix, DVector, Dyn, Vector3};
use rayon::prelude::*;
use serde_json::Value;

use crate::effects::{ForwardModel, ModelSpec};
use crate::error::{Error, Result};
use crate::localize::PoseState;
use crate::solver::{solve, LmOptions, Problem, Termination};

/// Data of a calibration: frames (or configuration means) with reference poses.
pub struct CalibrationData {
    /// Reference poses, one per frame.
    pub poses: Vec<PoseState>,
    /// Frame times, s.
    pub t: Vec<f64>,
    /// Measured readings (T·N), uT.
    pub measured: Vec<Vector3<f64>>,
    /// Weights `1/σ` per component (0: not used).
    pub weights: Vec<Vector3<f64>>,
}

/// The calibration problem: spec, free parameters, data.
pub struct CalibrationProblem<'a> {
    base: Value,
    paths: Vec<String>,
    steps: Vec<f64>,
    on_source: Vec<bool>,
    data: &'a CalibrationData,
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
        let t = data.poses.len();
        if data.t.len() != t || data.measured.len() != t * n || data.weights.len() != t * n {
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
        ForwardModel::new(&spec)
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
        let m0 = self.model(theta)?;
        let fields = m0.source_fields(&self.data.poses, &self.data.t)?;
        let pred0 = m0.respond(&fields, &self.data.t);
        let r0 = self.residuals_of(&pred0);
        let cols: Vec<Result<Vec<f64>>> = (0..self.paths.len())
            .into_par_iter()
            .map(|j| {
                let mut th = theta.clone();
                th[j] += self.steps[j];
                let mj = self.model(&th)?;
                let pred = if self.on_source[j] {
                    mj.predict(&self.data.poses, &self.data.t)?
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

impl Problem<Dyn> for CalibrationProblem<'_> {
    type State = DVector<f64>;

    fn dim(&self) -> Dyn {
        Dyn(self.paths.len())
    }

    fn cost(&self, theta: &DVector<f64>) -> f64 {
        match self
            .model(theta)
            .and_then(|m| m.predict(&self.data.poses, &self.data.t))
        {
            Ok(pred) => self.residuals_of(&pred).iter().map(|r| r * r).sum(),
            Err(_) => f64::NAN,
        }
    }

    fn linearize(&self, theta: &DVector<f64>, jtj: &mut DMatrix<f64>, jtr: &mut DVector<f64>) -> f64 {
        match self.jacobian(theta) {
            Ok((r, j)) => {
                *jtj = j.tr_mul(&j);
                *jtr = j.tr_mul(&r);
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

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn recovers_background_gain_and_moment_from_reference_poses() {
        let sensors: Vec<[f64; 3]> = (0..25)
            .map(|i| [-80.0 + 40.0 * (i % 5) as f64, -80.0 + 40.0 * (i / 5) as f64, 0.0])
            .collect();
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
        let poses: Vec<PoseState> = (0..60)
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
            .collect();
        let t = vec![0.0; poses.len()];
        let measured = m.predict(&poses, &t).unwrap();
        let data = CalibrationData {
            weights: vec![Vector3::repeat(1.0 / 0.3); measured.len()],
            poses,
            t,
            measured,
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
        };
        let err = CalibrationProblem::new(&spec.to_string(), vec!["/effects/0/params/x".into()], vec![1.0], &data)
            .err()
            .unwrap();
        assert!(err.to_string().contains("not a numeric parameter"), "{err}");
    }
}
