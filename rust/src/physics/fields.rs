//! Field sources: the point dipole of the paper (eq. 1–6) with its analytic
//! derivatives, behind the [`Source`] trait that localisation uses, so that
//! other magnet models plug in without touching the solver; the magnet
//! bodies ([`Body`], [`BodySource`]: the exact or octupole field of
//! [`super::exact`], rotated into the pose) and the run-time choice between
//! them ([`AnySource::from_name`]).
//!
//! Conventions: `r = sensor − magnet centre` in mm, `u` the unit axis of the
//! north pole, `k` the dipole strength in uT·mm³ (paper's `B_T`), field in uT.

use nalgebra::{Matrix3, Vector3};

use crate::error::{Error, Result};
use crate::geometry::{skew, tangent_basis};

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
    /// The field (uT) at each of `points` of the magnet at `centre` with axis
    /// `u` and strength `k`, three values per point into `out`: [`Source::field`]
    /// at each offset, unless a model shares per-pose work between the points.
    #[inline]
    fn fields_at(&self, points: &[Vector3<f64>], centre: &Vector3<f64>, u: &Vector3<f64>, k: f64, out: &mut [f64]) {
        for (o, p) in out.chunks_exact_mut(3).zip(points) {
            o.copy_from_slice(self.field(&(p - centre), u, k).as_slice());
        }
    }
    /// Field and the columns of the pose Jacobian the solver uses, for the
    /// tangent basis `(e1, e2)` of the axis: `[dB/dp_x, dB/dp_y, dB/dp_z, dB/dt1,
    /// dB/dt2, dB/dk]`, with `p` the magnet centre (`dB/dp = −dB/dr`) and `t1`,
    /// `t2` the axis moved along `e1`, `e2` (`dB/du · e`). From [`Source::eval`]
    /// unless a model has a faster closed form.
    #[inline]
    fn pose_columns(
        &self,
        r: &Vector3<f64>,
        u: &Vector3<f64>,
        k: f64,
        e1: &Vector3<f64>,
        e2: &Vector3<f64>,
    ) -> (Vector3<f64>, [Vector3<f64>; 6]) {
        let e = self.eval(r, u, k);
        let cols = [
            -e.db_dr.column(0).into_owned(),
            -e.db_dr.column(1).into_owned(),
            -e.db_dr.column(2).into_owned(),
            e.db_du * e1,
            e.db_du * e2,
            e.db_dk,
        ];
        (e.b, cols)
    }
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
        let db_dr = (uvt * 3.0 + uvt.transpose() * 3.0 + Matrix3::identity() * (3.0 * ur) - rrt * (15.0 * ur * inv_r2))
            * (k * inv_r5);
        FieldEval {
            b,
            db_dr,
            db_du: g * k,
            db_dk,
        }
    }

    /// The columns without 3 × 3 matrices: with `G v = (3 r (r·v)/R² − v)/R³`,
    /// `B = k G u`, `dB/dt = k G e`, `dB/dk = G u`; `dB/dr` is symmetric, its
    /// column `j` is `k/R⁵ [3 r u_j + 3 u r_j + 3 (u·r) e_j − 15 (u·r) r r_j / R²]`.
    #[inline(always)]
    fn pose_columns(
        &self,
        r: &Vector3<f64>,
        u: &Vector3<f64>,
        k: f64,
        e1: &Vector3<f64>,
        e2: &Vector3<f64>,
    ) -> (Vector3<f64>, [Vector3<f64>; 6]) {
        let r2 = r.norm_squared();
        let inv_r2 = 1.0 / r2;
        let inv_r3 = inv_r2 * inv_r2.sqrt();
        let r3 = r * (3.0 * inv_r2);
        let g = |v: &Vector3<f64>| (r3 * r.dot(v) - v) * inv_r3;
        let gu = g(u);
        let ur = u.dot(r);
        let s = -3.0 * k * inv_r3 * inv_r2; // dB/dp = −dB/dr
        let su = u * s;
        let q = r * (-5.0 * ur * inv_r2 * s);
        let d = s * ur;
        let col = |j: usize| {
            let mut c = r * su[j] + su * r[j] + q * r[j];
            c[j] += d;
            c
        };
        (gu * k, [col(0), col(1), col(2), g(e1) * k, g(e2) * k, gu])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn central_diff<F: Fn(&Vector3<f64>) -> Vector3<f64>>(f: F, x: &Vector3<f64>, h: f64) -> Matrix3<f64> {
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

    /// A source whose `pose_columns` is the trait's default, built from `eval`.
    struct ViaEval<'a, S: Source>(&'a S);
    impl<S: Source> Source for ViaEval<'_, S> {
        fn field(&self, r: &Vector3<f64>, u: &Vector3<f64>, k: f64) -> Vector3<f64> {
            self.0.field(r, u, k)
        }
        fn eval(&self, r: &Vector3<f64>, u: &Vector3<f64>, k: f64) -> FieldEval {
            self.0.eval(r, u, k)
        }
    }

    /// `src.pose_columns` against the default columns from `src.eval` (and so against
    /// the central differences that check `eval` below) at each `(r, u)`, within `tol`.
    fn assert_columns_match_eval<S: Source>(src: &S, cases: &[([f64; 3], [f64; 3])], tol: f64, what: &str) {
        for (r, u) in cases {
            let r = Vector3::from(*r);
            let u = Vector3::from(*u).normalize();
            let (e1, e2) = tangent_basis(&u);
            let (b, c) = src.pose_columns(&r, &u, 2.53e8, &e1, &e2);
            let (b0, c0) = ViaEval(src).pose_columns(&r, &u, 2.53e8, &e1, &e2);
            assert!((b - b0).norm() <= 1e-12 * b0.norm(), "{what}");
            for j in 0..6 {
                assert!(
                    (c[j] - c0[j]).norm() <= tol * c0[j].norm().max(1e-300),
                    "{what} column {j}"
                );
            }
        }
    }

    #[test]
    fn dipole_pose_columns_match_eval() {
        let cases = [
            ([12.0, -30.0, -95.0], [0.3, 0.4, 0.866]),
            ([-0.5, 70.0, -20.0], [-0.9, 0.1, 0.2]),
            ([3.0, 2.0, 1.0], [0.0, 0.0, 1.0]),
        ];
        assert_columns_match_eval(&Dipole, &cases, 1e-12, "dipole");
    }

    #[test]
    fn body_pose_columns_match_eval() {
        let cases = [
            ([12.0, -30.0, -95.0], [0.3, 0.4, 0.866]),
            ([-0.5, 20.0, -8.0], [-0.9, 0.1, -0.2]),
            ([3.0, 2.0, 9.0], [0.0, 0.0, 1.0]),
        ];
        for model in ["exact", "octupole"] {
            let src = match AnySource::from_name(model, "ring", 2.0, 5.0, 3.0).unwrap() {
                AnySource::Body(b) => b,
                AnySource::Dipole(_) => unreachable!(),
            };
            assert_columns_match_eval(&src, &cases, 1e-10, model);
        }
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

/// The body of a magnet, in its body frame (axis = body z, centre at 0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Body {
    /// Uniformly magnetised sphere (exactly a dipole outside).
    Sphere {
        /// Radius, mm.
        radius_mm: f64,
    },
    /// Hollow (or, with `inner_radius_mm = 0`, solid) cylinder, exact field.
    Ring {
        /// Bore radius, mm (0: solid cylinder).
        inner_radius_mm: f64,
        /// Outer radius, mm.
        outer_radius_mm: f64,
        /// Length along the axis, mm.
        length_mm: f64,
    },
    /// Dipole plus the geometry-fixed octupole of an axially magnetised ring
    /// (`exact::octupole_field`); axial magnetisation only.
    Octupole {
        /// Bore radius, mm.
        inner_radius_mm: f64,
        /// Outer radius, mm.
        outer_radius_mm: f64,
        /// Length, mm.
        length_mm: f64,
    },
}

impl Body {
    /// Magnetised volume, mm³.
    pub fn volume_mm3(&self) -> f64 {
        match *self {
            Body::Sphere { radius_mm } => 4.0 / 3.0 * std::f64::consts::PI * radius_mm.powi(3),
            Body::Ring {
                inner_radius_mm,
                outer_radius_mm,
                length_mm,
            }
            | Body::Octupole {
                inner_radius_mm,
                outer_radius_mm,
                length_mm,
            } => super::exact::ring_volume_mm3(inner_radius_mm, outer_radius_mm, length_mm),
        }
    }
}

/// A magnet with a body: the exact (or octupole) field of the body, rotated
/// so that the body z axis is the pose axis `u`. Through [`Source`] the body
/// frame is `[e1, e2, u]` with `(e1, e2) = tangent_basis(u)` (only relevant
/// when the magnetisation is tilted against the body axis; the composed
/// model evaluates a tilted body in the FORMAT 1a magnet frame through
/// [`BodySource::field_rotated`]). The strength `k`
/// (uT·mm³) sets the polarisation `J = 4π k / V` (so that `k` is the dipole
/// strength of the body, as for [`Dipole`]).
///
/// Points inside the material give NaN fields (the solver treats them as
/// rejected steps; `simulate` turns them into an error).
///
/// Derivatives: `∂B/∂r` from the body-frame gradient rotated, `R G Rᵀ`; the
/// axis derivative from the rotation of the body, for a tangent direction
/// `e`: with `ω = u × e`, `dB = ω × B − G (ω × r)`, i.e.
/// `∂B/∂u = −[B]ₓ[u]ₓ + G [r]ₓ [u]ₓ` on the tangent plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodySource {
    /// The body.
    pub body: Body,
    /// Unit magnetisation direction in the body frame (`z` for axial).
    pub magnetization: Vector3<f64>,
}

impl BodySource {
    /// An axially magnetised body.
    pub fn axial(body: Body) -> Self {
        BodySource {
            body,
            magnetization: Vector3::z(),
        }
    }

    /// Field of the body turned by the full rotation `rot` (body axes ->
    /// array axes, `rot e_z` the pose axis) at `r` from its centre, uT, for
    /// strength `k` (NaN inside the material).
    pub fn field_rotated(&self, r: &Vector3<f64>, rot: &Matrix3<f64>, k: f64) -> Vector3<f64> {
        match self.body_eval(&(rot.transpose() * r), false) {
            Some((b, _)) => rot * b * k,
            None => Vector3::repeat(f64::NAN),
        }
    }

    /// [`BodySource::field_rotated`] with its gradient `∂B/∂r` (array axes),
    /// `None` inside the material: the exact ring/cylinder gradient is
    /// analytic ([`super::exact::ring_field_and_gradient`]), the sphere's the
    /// dipole's, the octupole model's a 4th-order central difference.
    pub fn field_gradient_rotated(
        &self,
        r: &Vector3<f64>,
        rot: &Matrix3<f64>,
        k: f64,
    ) -> Option<(Vector3<f64>, Matrix3<f64>)> {
        let (b, g) = self.body_eval(&(rot.transpose() * r), true)?;
        Some((rot * b * k, rot * g * rot.transpose() * k))
    }

    fn frame(u: &Vector3<f64>) -> Matrix3<f64> {
        let (e1, e2) = tangent_basis(u);
        Matrix3::from_columns(&[e1, e2, *u])
    }

    /// Field per unit strength in the body frame, and optionally its gradient.
    fn body_eval(&self, rb: &Vector3<f64>, with_grad: bool) -> Option<(Vector3<f64>, Matrix3<f64>)> {
        let j = self.magnetization * (4.0 * std::f64::consts::PI / self.body.volume_mm3());
        match self.body {
            Body::Sphere { radius_mm } => {
                if rb.norm() <= radius_mm {
                    return None;
                }
                let e = Dipole.eval(rb, &self.magnetization, 1.0);
                Some((e.b, e.db_dr))
            }
            Body::Ring {
                inner_radius_mm,
                outer_radius_mm,
                length_mm,
            } => {
                if with_grad {
                    super::exact::ring_field_and_gradient(*rb, inner_radius_mm, outer_radius_mm, length_mm, j).ok()
                } else {
                    super::exact::ring_field(*rb, inner_radius_mm, outer_radius_mm, length_mm, j)
                        .ok()
                        .map(|b| (b, Matrix3::zeros()))
                }
            }
            Body::Octupole {
                inner_radius_mm,
                outer_radius_mm,
                length_mm,
            } => {
                if rb.norm() <= outer_radius_mm.hypot(0.5 * length_mm) {
                    return None;
                }
                let f = |x: &Vector3<f64>| {
                    super::exact::octupole_field(*x, inner_radius_mm, outer_radius_mm, length_mm, j.z)
                };
                let b = f(rb);
                let g = if with_grad {
                    // 4th-order central differences, step 1e-3 of the distance
                    let h = 1e-3 * rb.norm();
                    let mut g = Matrix3::zeros();
                    for c in 0..3 {
                        let mut d = Vector3::zeros();
                        d[c] = h;
                        let col = (f(&(rb + d)) - f(&(rb - d))) * 8.0 - (f(&(rb + 2.0 * d)) - f(&(rb - 2.0 * d)));
                        g.set_column(c, &(col / (12.0 * h)));
                    }
                    (g + g.transpose()) * 0.5
                } else {
                    Matrix3::zeros()
                };
                Some((b, g))
            }
        }
    }
}

impl Source for BodySource {
    fn field(&self, r: &Vector3<f64>, u: &Vector3<f64>, k: f64) -> Vector3<f64> {
        self.field_rotated(r, &Self::frame(u), k)
    }

    /// The body frame and the polarisation once per pose; the exact ring's
    /// geometry checked once (`exact::ring_field_valid` at each point).
    fn fields_at(&self, points: &[Vector3<f64>], centre: &Vector3<f64>, u: &Vector3<f64>, k: f64, out: &mut [f64]) {
        let rot = Self::frame(u);
        let rt = rot.transpose();
        let lean = match self.body {
            Body::Ring {
                inner_radius_mm: a1,
                outer_radius_mm: a2,
                length_mm: l,
            } if super::exact::ring_geometry_ok(a1, a2, l) => Some((
                a1,
                a2,
                l,
                self.magnetization * (4.0 * std::f64::consts::PI / self.body.volume_mm3()),
            )),
            _ => None,
        };
        for (o, p) in out.chunks_exact_mut(3).zip(points) {
            let rb = rt * (p - centre);
            let b = match &lean {
                Some((a1, a2, l, j)) => super::exact::ring_field_valid(&rb, *a1, *a2, *l, j),
                None => self.body_eval(&rb, false).map(|(b, _)| b),
            };
            let b = b.map_or(Vector3::repeat(f64::NAN), |b| rot * b * k);
            o.copy_from_slice(b.as_slice());
        }
    }

    fn eval(&self, r: &Vector3<f64>, u: &Vector3<f64>, k: f64) -> FieldEval {
        let rot = Self::frame(u);
        match self.body_eval(&(rot.transpose() * r), true) {
            Some((b1, g1)) => {
                let unit = rot * b1;
                let b = unit * k;
                let g = rot * g1 * rot.transpose() * k;
                let ux = skew(u);
                FieldEval {
                    b,
                    db_dr: g,
                    db_du: -skew(&b) * ux + g * skew(r) * ux,
                    db_dk: unit,
                }
            }
            None => FieldEval {
                b: Vector3::repeat(f64::NAN),
                db_dr: Matrix3::repeat(f64::NAN),
                db_du: Matrix3::repeat(f64::NAN),
                db_dk: Vector3::repeat(f64::NAN),
            },
        }
    }

    /// The columns of [`Source::eval`] without its 3 × 3 axis derivative: with
    /// `R = [e1 e2 u]` (the body frame, from the solver's own tangent basis),
    /// `G = R G₁ Rᵀ k` and `w = u × e`, `dB/du · e = −B × w + G (r × w)`.
    #[inline]
    fn pose_columns(
        &self,
        r: &Vector3<f64>,
        u: &Vector3<f64>,
        k: f64,
        e1: &Vector3<f64>,
        e2: &Vector3<f64>,
    ) -> (Vector3<f64>, [Vector3<f64>; 6]) {
        let rot = Matrix3::from_columns(&[*e1, *e2, *u]);
        let Some((b1, g1)) = self.body_eval(&(rot.transpose() * r), true) else {
            return (Vector3::repeat(f64::NAN), [Vector3::repeat(f64::NAN); 6]);
        };
        let unit = rot * b1;
        let b = unit * k;
        let g = rot * (g1 * k) * rot.transpose();
        let dt = |e: &Vector3<f64>| {
            let w = u.cross(e);
            g * r.cross(&w) - b.cross(&w)
        };
        let cols = [
            -g.column(0).into_owned(),
            -g.column(1).into_owned(),
            -g.column(2).into_owned(),
            dt(e1),
            dt(e2),
            unit,
        ];
        (b, cols)
    }
}

/// Any source model, for run-time selection (the bindings).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum AnySource {
    /// Point dipole.
    Dipole(Dipole),
    /// A magnet body (exact or octupole).
    Body(BodySource),
}

impl AnySource {
    /// The source model from its name and the magnet geometry.
    pub fn from_name(
        model: &str,
        shape: &str,
        inner_radius_mm: f64,
        outer_radius_mm: f64,
        length_mm: f64,
    ) -> Result<AnySource> {
        let finite = [inner_radius_mm, outer_radius_mm, length_mm]
            .iter()
            .all(|v| v.is_finite());
        let bad = |what: &str| {
            Error::Invalid {
            arg: "magnet",
            message: format!(
                "invalid {what} geometry: inner radius {inner_radius_mm} mm, outer radius {outer_radius_mm} mm, length {length_mm} mm"
            ),
        }
        };
        match model {
            "dipole" => return Ok(AnySource::Dipole(Dipole)),
            "exact" | "octupole" => {}
            other => {
                return Err(Error::Invalid {
                    arg: "model",
                    message: format!("unknown model {other:?} (available: \"dipole\", \"octupole\", \"exact\")"),
                })
            }
        }
        let inner = if shape == "cylinder" { 0.0 } else { inner_radius_mm };
        let body = match shape {
            "dipole" if model == "exact" => return Ok(AnySource::Dipole(Dipole)),
            "sphere" if model == "exact" => {
                if !(finite && outer_radius_mm > 0.0) {
                    return Err(bad(shape));
                }
                Body::Sphere {
                    radius_mm: outer_radius_mm,
                }
            }
            "ring" | "cylinder" => {
                if !(finite && outer_radius_mm > 0.0 && length_mm > 0.0 && inner >= 0.0 && inner < outer_radius_mm) {
                    return Err(bad(shape));
                }
                if model == "exact" {
                    Body::Ring {
                        inner_radius_mm: inner,
                        outer_radius_mm,
                        length_mm,
                    }
                } else {
                    Body::Octupole {
                        inner_radius_mm: inner,
                        outer_radius_mm,
                        length_mm,
                    }
                }
            }
            other if model == "octupole" => {
                return Err(Error::Invalid {
                    arg: "model",
                    message: format!("the octupole model needs a ring or cylinder magnet, not {other:?}"),
                })
            }
            other => {
                return Err(Error::Invalid {
                    arg: "magnet.shape",
                    message: format!("unknown magnet shape {other:?} (dipole, sphere, cylinder, ring)"),
                })
            }
        };
        Ok(AnySource::Body(BodySource::axial(body)))
    }
}

#[cfg(test)]
mod body_tests {
    use super::*;

    fn ring() -> BodySource {
        BodySource::axial(Body::Ring {
            inner_radius_mm: 5.0,
            outer_radius_mm: 10.0,
            length_mm: 10.0,
        })
    }

    #[test]
    fn body_sources_tend_to_the_dipole_far_away() {
        let k = 2.5e8;
        let u = Vector3::new(0.2, -0.4, 0.9).normalize();
        for src in [
            ring(),
            BodySource::axial(Body::Sphere { radius_mm: 6.0 }),
            BodySource::axial(Body::Octupole {
                inner_radius_mm: 5.0,
                outer_radius_mm: 10.0,
                length_mm: 10.0,
            }),
        ] {
            let r = Vector3::new(300.0, -200.0, -900.0);
            let b = src.field(&r, &u, k);
            let d = dipole_field(&r, &u, k);
            assert!((b - d).norm() < 1e-4 * d.norm(), "{src:?}");
        }
        // the sphere is exactly a dipole outside
        let s = BodySource::axial(Body::Sphere { radius_mm: 6.0 });
        let r = Vector3::new(3.0, 4.0, -7.0);
        assert!((s.field(&r, &u, k) - dipole_field(&r, &u, k)).norm() < 1e-12 * dipole_field(&r, &u, k).norm());
    }

    #[test]
    fn fields_at_equals_the_field_point_by_point() {
        // the batch path (frame and polarisation once per pose, the ring's lean
        // per-point checks) against `field` at each offset, NaN in the material included
        let u = Vector3::new(0.3, -0.5, -0.81).normalize();
        let centre = Vector3::new(4.0, -7.0, 60.0);
        let mut pts: Vec<Vector3<f64>> = (0..40)
            .map(|i| {
                let f = i as f64;
                centre + Vector3::new((1.7 * f).sin(), (0.9 * f).cos(), (0.37 * f).sin()) * (2.0 + 3.0 * f)
            })
            .collect();
        pts.push(centre + u * 0.5 + tangent_basis(&u).0 * 7.0); // in the material: NaN
        pts.push(centre); // in the bore of a ring, in the material of a cylinder
        pts.push(Vector3::new(f64::NAN, 0.0, 0.0));
        let sources = [
            ring(),
            BodySource::axial(Body::Ring {
                inner_radius_mm: 0.0,
                outer_radius_mm: 4.0,
                length_mm: 12.0,
            }),
            BodySource::axial(Body::Sphere { radius_mm: 3.0 }),
            BodySource::axial(Body::Octupole {
                inner_radius_mm: 5.0,
                outer_radius_mm: 10.0,
                length_mm: 10.0,
            }),
        ];
        for src in sources {
            let mut out = vec![0.0; 3 * pts.len()];
            src.fields_at(&pts, &centre, &u, 2.5e8, &mut out);
            for (i, p) in pts.iter().enumerate() {
                let b = src.field(&(p - centre), &u, 2.5e8);
                for c in 0..3 {
                    let (x, y) = (out[3 * i + c], b[c]);
                    let same = (x.is_nan() && y.is_nan()) || (x - y).abs() <= 1e-13 * b.norm();
                    assert!(same, "{src:?} point {i}: {x} vs {y}");
                }
            }
            let bore = matches!(src.body, Body::Ring { inner_radius_mm, .. } if inner_radius_mm > 0.0);
            if bore {
                assert!(
                    out[3 * 40].is_nan() && out[3 * 41].is_finite(),
                    "{src:?}: the material, the bore"
                );
            } else {
                assert!(out[3 * 41].is_nan(), "{src:?}: the centre is in the material");
            }
        }
    }

    #[test]
    fn fields_at_is_bitwise_the_field_on_random_geometries_and_points() {
        // the batch path against `field` at each offset (what `field_batch` evaluated before):
        // rings, cylinders, spheres, the octupole model, an invalid ring (the checked path),
        // a tilted magnetisation; axes near ±z (the tangent basis flip); points in the
        // material, on and a hair off every surface, in the bore, far, tiny, non-finite
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(14);
        for case in 0..300 {
            let a2 = 10f64.powf(rng.gen_range(-1.0..2.0));
            let a1 = if case % 3 == 0 {
                0.0
            } else {
                a2 * rng.gen_range(0.0..0.95)
            };
            let l = a2 * 10f64.powf(rng.gen_range(-1.0..1.0));
            let body = match case % 5 {
                0 | 1 => Body::Ring {
                    inner_radius_mm: a1,
                    outer_radius_mm: a2,
                    length_mm: l,
                },
                2 => Body::Sphere { radius_mm: a2 },
                3 => Body::Octupole {
                    inner_radius_mm: a1,
                    outer_radius_mm: a2,
                    length_mm: l,
                },
                _ => Body::Ring {
                    inner_radius_mm: a2,
                    outer_radius_mm: a1,
                    length_mm: l,
                }, // invalid
            };
            let mut src = BodySource::axial(body);
            if case % 7 == 0 {
                src.magnetization = Vector3::new(0.1, -0.05, 0.99).normalize();
            }
            let u = match case % 4 {
                0 => Vector3::new(rng.gen_range(-1e-9..1e-9), rng.gen_range(-1e-9..1e-9), -1.0).normalize(),
                1 => -Vector3::z(),
                2 => Vector3::z(),
                _ => Vector3::new(
                    rng.gen_range(-1.0..1.0),
                    rng.gen_range(-1.0..1.0),
                    rng.gen_range(-1.0..1.0),
                )
                .normalize(),
            };
            let (e1, e2) = tangent_basis(&u);
            let centre = Vector3::new(
                rng.gen_range(-50.0..50.0),
                rng.gen_range(-50.0..50.0),
                rng.gen_range(0.0..80.0),
            );
            let at = |rho: f64, phi: f64, z: f64| centre + (e1 * phi.cos() + e2 * phi.sin()) * rho + u * z;
            let mut pts = Vec::new();
            for _ in 0..12 {
                let phi = rng.gen_range(0.0..std::f64::consts::TAU);
                let hair = 1.0 + rng.gen_range(-2e-9..2e-9);
                pts.extend([
                    at(
                        rng.gen_range(a1..a2.max(a1 + 1e-9)),
                        phi,
                        rng.gen_range(-0.5 * l..0.5 * l),
                    ), // material
                    at(a2 * hair, phi, rng.gen_range(-0.5 * l..0.5 * l)), // outer surface
                    at(a1 * hair, phi, rng.gen_range(-0.5 * l..0.5 * l)), // inner surface
                    at(rng.gen_range(0.0..a2), phi, 0.5 * l * hair),      // end faces
                    at(rng.gen_range(0.0..a2), phi, -0.5 * l * hair),
                    at(0.5 * a1, phi, rng.gen_range(-l..l)), // bore
                    at(rng.gen_range(0.0..3.0 * a2), phi, rng.gen_range(-3.0 * l..3.0 * l)),
                    centre + Vector3::new(1e6, -2e6, 3e5),
                    centre + Vector3::new(1e-300, 0.0, 0.0),
                ]);
            }
            pts.extend([
                centre,
                Vector3::new(f64::NAN, 0.0, 0.0),
                Vector3::new(0.0, f64::INFINITY, 0.0),
            ]);
            let k = rng.gen_range(-1e9..1e9);
            let mut out = vec![0.0; 3 * pts.len()];
            src.fields_at(&pts, &centre, &u, k, &mut out);
            for (i, p) in pts.iter().enumerate() {
                let b = src.field(&(p - centre), &u, k);
                for c in 0..3 {
                    let (x, y) = (out[3 * i + c], b[c]);
                    assert!(
                        x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan()),
                        "case {case} {src:?} u {u:?} point {i} {p:?}: {x} vs {y}"
                    );
                }
            }
        }
    }

    #[test]
    fn rotated_exact_field_matches_the_body_frame_on_the_axis() {
        // on the axis of a ring pointing along u, the field is along u with the closed form
        let u = Vector3::new(1.0, 2.0, 2.0) / 3.0;
        let k = 1.0e8;
        let src = ring();
        let d = 40.0;
        let b = src.field(&(u * d), &u, k);
        let j = 4.0 * std::f64::consts::PI * k / src.body.volume_mm3();
        let g = |z: f64, a: f64| z / (z * z + a * a).sqrt();
        let bz = j / 2.0 * ((g(d + 5.0, 10.0) - g(d - 5.0, 10.0)) - (g(d + 5.0, 5.0) - g(d - 5.0, 5.0)));
        assert!((b - u * bz).norm() < 1e-10 * bz.abs());
    }

    #[test]
    fn body_derivatives_match_finite_differences() {
        let k = 2.0e8;
        let u = Vector3::new(-0.3, 0.5, 0.81).normalize();
        let r = Vector3::new(25.0, -14.0, -38.0);
        for src in [
            ring(),
            BodySource::axial(Body::Octupole {
                inner_radius_mm: 5.0,
                outer_radius_mm: 10.0,
                length_mm: 10.0,
            }),
        ] {
            let e = src.eval(&r, &u, k);
            assert!((e.b - src.field(&r, &u, k)).norm() < 1e-12 * e.b.norm());
            for c in 0..3 {
                let mut d = Vector3::zeros();
                d[c] = 1e-4;
                let num = (src.field(&(r + d), &u, k) - src.field(&(r - d), &u, k)) / 2e-4;
                assert!(
                    (num - e.db_dr.column(c)).norm() < 1e-6 * e.db_dr.norm(),
                    "dB/dr col {c}"
                );
            }
            let (e1, e2) = tangent_basis(&u);
            for t in [e1, e2] {
                let h = 1e-6;
                let up = (u + t * h).normalize();
                let um = (u - t * h).normalize();
                let num = (src.field(&r, &up, k) - src.field(&r, &um, k)) / (2.0 * h);
                assert!(
                    (num - e.db_du * t).norm() < 1e-5 * (e.db_du * t).norm(),
                    "dB/du {:?}",
                    src.body
                );
            }
            assert!((e.db_dk * k - e.b).norm() < 1e-12 * e.b.norm());
        }
    }

    #[test]
    fn the_rotation_derivative_agrees_with_the_dipole_analytic_one() {
        // A sphere's field is the dipole; its rotation-based dB/du must equal the
        // dipole's analytic dB/du on the tangent plane.
        let s = BodySource::axial(Body::Sphere { radius_mm: 1.0 });
        let u = Vector3::new(0.6, 0.0, 0.8);
        let r = Vector3::new(10.0, 40.0, -70.0);
        let a = s.eval(&r, &u, 3e8);
        let b = Dipole.eval(&r, &u, 3e8);
        let (e1, e2) = tangent_basis(&u);
        for t in [e1, e2] {
            assert!((a.db_du * t - b.db_du * t).norm() < 1e-9 * (b.db_du * t).norm());
        }
    }

    #[test]
    fn inside_the_body_is_nan() {
        let b = ring().field(&Vector3::new(7.0, 0.0, 0.0), &Vector3::z(), 1e8);
        assert!(b.iter().all(|v| v.is_nan()));
        let bore = ring().field(&Vector3::new(1.0, 0.0, 0.0), &Vector3::z(), 1e8);
        assert!(bore.iter().all(|v| v.is_finite()));
    }
}
