//! Field sources: the point dipole of the paper (eq. 1–6) with its analytic
//! derivatives, behind the [`Source`] trait that localisation uses, so that
//! other magnet models plug in without touching the solver.
//!
//! Conventions: `r = sensor − magnet centre` in mm, `u` the unit axis of the
//! north pole, `k` the dipole strength in uT·mm³ (paper's `B_T`), field in uT.

use nalgebra::{Matrix3, Vector3};

/// Field of a magnet and its derivatives at one point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FieldEval {
    /// Field, uT.
    pub b: Vector3<f64>,
    /// `dB_i/dr_j` (uT/mm), `r` = sensor − magnet centre.
    pub db_dr: Matrix3<f64>,
    /// `dB_i/du_j` (uT) for the axis `u` taken as a free 3-vector.
    pub db_du: Matrix3<f64>,
    /// `dB/dk` (1/mm³).
    pub db_dk: Vector3<f64>,
}

/// A magnet model: field at offset `r` for axis `u` and strength `k`.
pub trait Source: Sync {
    /// Field only (uT).
    fn field(&self, r: &Vector3<f64>, u: &Vector3<f64>, k: f64) -> Vector3<f64>;
    /// Field and derivatives.
    fn eval(&self, r: &Vector3<f64>, u: &Vector3<f64>, k: f64) -> FieldEval;
}

/// The point dipole, `B = k (3 (u·r) r / R⁵ − u / R³)`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Dipole;

/// Dipole field (uT) at offset `r` (mm) of a dipole `k·u` (uT·mm³).
#[inline]
pub fn dipole_field(r: &Vector3<f64>, u: &Vector3<f64>, k: f64) -> Vector3<f64> {
    let r2 = r.norm_squared();
    let inv_r = 1.0 / r2.sqrt();
    let inv_r3 = inv_r / r2;
    let inv_r5 = inv_r3 / r2;
    let ur = u.dot(r);
    (r * (3.0 * ur * inv_r5) - u * inv_r3) * k
}

/// Dipole field matrix: `B = G(r) · (k u)`, with `G = (3 r rᵀ / R² − I) / R³`.
/// Linear in the moment vector, which the multi-start initialisation uses.
#[inline]
pub fn dipole_matrix(r: &Vector3<f64>) -> Matrix3<f64> {
    let r2 = r.norm_squared();
    let inv_r3 = 1.0 / (r2 * r2.sqrt());
    (r * r.transpose() * (3.0 / r2) - Matrix3::identity()) * inv_r3
}

impl Source for Dipole {
    #[inline]
    fn field(&self, r: &Vector3<f64>, u: &Vector3<f64>, k: f64) -> Vector3<f64> {
        dipole_field(r, u, k)
    }

    #[inline]
    fn eval(&self, r: &Vector3<f64>, u: &Vector3<f64>, k: f64) -> FieldEval {
        let r2 = r.norm_squared();
        let inv_r2 = 1.0 / r2;
        let inv_r3 = inv_r2 * inv_r2.sqrt();
        let inv_r5 = inv_r3 * inv_r2;
        let ur = u.dot(r);
        let rrt = r * r.transpose();
        // dB/du = k G(r)
        let g = (rrt * (3.0 * inv_r2) - Matrix3::identity()) * inv_r3;
        let db_dk = g * u;
        let b = db_dk * k;
        // dB/dr = k/R⁵ [3 r uᵀ + 3 (u·r) I + 3 u rᵀ − 15 (u·r) r rᵀ / R²]
        let uvt = r * u.transpose();
        let db_dr = (uvt * 3.0 + uvt.transpose() * 3.0 + Matrix3::identity() * (3.0 * ur)
            - rrt * (15.0 * ur * inv_r2))
            * (k * inv_r5);
        FieldEval {
            b,
            db_dr,
            db_du: g * k,
            db_dk,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn central_diff<F: Fn(&Vector3<f64>) -> Vector3<f64>>(
        f: F,
        x: &Vector3<f64>,
        h: f64,
    ) -> Matrix3<f64> {
        let mut m = Matrix3::zeros();
        for j in 0..3 {
            let mut xp = *x;
            let mut xm = *x;
            xp[j] += h;
            xm[j] -= h;
            m.set_column(j, &((f(&xp) - f(&xm)) / (2.0 * h)));
        }
        m
    }

    #[test]
    fn on_axis_and_equatorial_limits() {
        let k = 2.5e8;
        let u = Vector3::new(0.0, 0.0, 1.0);
        for &d in &[30.0, 60.0, 140.0] {
            let on = dipole_field(&Vector3::new(0.0, 0.0, d), &u, k);
            assert!((on.z - 2.0 * k / (d * d * d)).abs() < 1e-12 * on.z.abs());
            assert!(on.x.abs() < 1e-12 && on.y.abs() < 1e-12);
            let eq = dipole_field(&Vector3::new(d, 0.0, 0.0), &u, k);
            assert!((eq.z + k / (d * d * d)).abs() < 1e-12 * eq.z.abs());
        }
    }

    #[test]
    fn analytic_jacobians_match_finite_differences() {
        let src = Dipole;
        let k = 1.7e8;
        let pts = [
            Vector3::new(13.0, -40.0, -77.0),
            Vector3::new(-80.0, 5.0, -60.0),
            Vector3::new(0.5, 0.1, -140.0),
        ];
        let u = Vector3::new(0.3, -0.5, 0.8).normalize();
        for r in &pts {
            let e = src.eval(r, &u, k);
            assert!((e.b - dipole_field(r, &u, k)).norm() < 1e-9 * e.b.norm());
            let num_r = central_diff(|x| dipole_field(x, &u, k), r, 1e-4);
            assert!((num_r - e.db_dr).norm() < 1e-6 * e.db_dr.norm(), "dB/dr");
            let num_u = central_diff(|x| dipole_field(r, x, k), &u, 1e-6);
            assert!((num_u - e.db_du).norm() < 1e-6 * e.db_du.norm(), "dB/du");
            let h = 1e2;
            let num_k = (dipole_field(r, &u, k + h) - dipole_field(r, &u, k - h)) / (2.0 * h);
            assert!((num_k - e.db_dk).norm() < 1e-8 * e.db_dk.norm(), "dB/dk");
            // curl-free and divergence-free: dB/dr symmetric and traceless
            assert!((e.db_dr - e.db_dr.transpose()).norm() < 1e-12 * e.db_dr.norm());
            assert!(e.db_dr.trace().abs() < 1e-12 * e.db_dr.norm());
        }
    }

    #[test]
    fn dipole_matrix_is_linear_form() {
        let r = Vector3::new(10.0, -20.0, -90.0);
        let u = Vector3::new(0.0, 0.6, 0.8);
        let k = 3.0e8;
        let b = dipole_matrix(&r) * (u * k);
        assert!((b - dipole_field(&r, &u, k)).norm() < 1e-10 * b.norm());
    }
}
