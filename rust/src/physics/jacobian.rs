//! The analytic pose Jacobian of the composed forward model: the readings of
//! one frame ([`ForwardModel::predict_frame_oriented`]) and their derivatives
//! in the 5 tangent pose coordinates of [`crate::geometry::retract_pose`]
//! (`dx, dy, dz` in mm of the reference position, then the axis turned by
//! `e1 d3 + e2 d4` rad, `e1, e2` of [`crate::geometry::tangent_basis`]),
//! evaluated together in one pass ([`ForwardModel::predict_frame_jacobian`]).
//!
//! The source Jacobian is pushed through every term, in the model's order:
//!
//! * the magnet frame `R_mag(u)` (shortest-arc, or the reference orientation
//!   turned by the shortest arc): its derivative in closed form, as an angular
//!   velocity `ω` (`dR = [ω]ₓ R`) per axis coordinate;
//! * `marker_offset`: the centre `p − R_mag off` moves by `−[ω]ₓ R_mag off`;
//! * `array_pose`: positions and angular velocities rotated by `R`;
//! * the source at the sensing points (`sensor_position` moves the points,
//!   which are constants of the pose): the point dipole's analytic gradient
//!   and moment derivative (with `moment_scale` and `magnetization_tilt` in
//!   the moment), or a body's field gradient `G` (exact ring/cylinder:
//!   analytic, [`super::exact::ring_field_and_gradient`]; sphere: the
//!   dipole's; **octupole model: a 4th-order central difference of the field,
//!   the one term whose derivative is not analytic**) with the rotation
//!   derivative `∂B/∂ω = −[B]ₓ + G [r]ₓ` (a body turned about `ω`);
//! * `soft_iron_image`: the image body mirrored (`p_z → 2 z_p − p_z`) and
//!   turned by `diag(−1, −1, 1)`, so its centre moves by the mirrored step and
//!   its angular velocity is `diag(−1, −1, 1) ω`;
//! * `local_iron`: each object's induced moment is `χV/(4π)` times the
//!   magnet's field (with its image) at the object, so its derivative is that
//!   field's Jacobian, seen at every sensor through the dipole matrix;
//! * environment (`background_field`, `field_gradient`, the iron moments of the
//!   ambient field), offsets and `offset_drift` do not depend on the pose;
//! * response (`sensor_gain`, `sensor_misalignment`, `sensor_orientation`,
//!   the sensor orientations): the composed matrix multiplies the Jacobian;
//! * `faulty_sensor`: a stuck or dead axis has a zero row, a flipped one the
//!   negated row, a swap exchanges rows; `saturation`: a clipped component
//!   has a zero row.
//!
//! One magnet: a model of K > 1 magnets (`more_magnets`) is predicted per
//! frame for its first magnet only here, as by
//! [`ForwardModel::predict_frame_oriented`].
//!
//! `time_lag` and `sensor_time_skew` act along a sequence of frames; a single
//! frame sees its own pose ([`ForwardModel::predict_frame`]), so in the
//! per-frame pose problem they contribute nothing to the Jacobian (their
//! effect on a sequence is the calibration's business, which moves the poses
//! themselves).

use nalgebra::{Matrix3, SMatrix, UnitQuaternion, Vector3};

use super::fields::{dipole_matrix, BodySource, Dipole, Source};
use super::model::ForwardModel;
use super::terms::FaultKind;
use crate::geometry::{skew, tangent_basis};

/// The Jacobian of one sensor's reading: rows the reading axes, columns the
/// 5 tangent pose coordinates (uT/mm for the first three, uT/rad after).
pub type SensorJacobian = SMatrix<f64, 3, 5>;

/// Derivative of [`crate::geometry::magnet_frame`] at `u` along `d` (its
/// columns' closed form differentiated; zero on the antipodal branch, where
/// the frame is a constant).
fn magnet_frame_derivative(u: &Vector3<f64>, d: &Vector3<f64>) -> Matrix3<f64> {
    let den = 1.0 + u.z;
    if den < 1e-12 {
        return Matrix3::zeros();
    }
    let zu = Vector3::new(u.x, u.y, den);
    let (ax, ay) = (u.x / den, u.y / den);
    let dax = d.x / den - u.x * d.z / (den * den);
    let day = d.y / den - u.y * d.z / (den * den);
    let de1 = -(d * ax) - zu * dax;
    let de2 = -(d * ay) - zu * day;
    Matrix3::from_columns(&[de1, de2, *d])
}

/// Derivative of [`crate::geometry::shortest_arc`]`(a, b)` in `b` along `d`
/// (`I + K + K²/(1 + c)` differentiated; zero on the antipodal branch).
fn shortest_arc_derivative(a: &Vector3<f64>, b: &Vector3<f64>, d: &Vector3<f64>) -> Matrix3<f64> {
    let c1 = 1.0 + a.dot(b);
    if c1 < 1e-12 {
        return Matrix3::zeros();
    }
    let k = skew(&a.cross(b));
    let dk = skew(&a.cross(d));
    dk + (dk * k + k * dk) / c1 - k * k * (a.dot(d) / (c1 * c1))
}

/// The angular velocity `ω` of a rotation's derivative (`dR = [ω]ₓ R`).
fn angular_velocity(r: &Matrix3<f64>, dr: &Matrix3<f64>) -> Vector3<f64> {
    let w = dr * r.transpose();
    Vector3::new(w[(2, 1)] - w[(1, 2)], w[(0, 2)] - w[(2, 0)], w[(1, 0)] - w[(0, 1)]) * 0.5
}

/// The magnet in the array frame and its derivatives in the tangent pose
/// coordinates: centre `pa`, rotation `rot` (body -> array), the centre's
/// velocity per coordinate and the angular velocity per axis coordinate.
struct MovingMagnet {
    pa: Vector3<f64>,
    rot: Matrix3<f64>,
    dpa: [Vector3<f64>; 5],
    wa: [Vector3<f64>; 2],
}

/// A field value with its gradient `G = ∂B/∂r` and rotation derivative `Ω = ∂B/∂ω`.
struct FieldTerms {
    b: Vector3<f64>,
    g: Matrix3<f64>,
    om: Matrix3<f64>,
}

impl ForwardModel {
    /// The magnet's array-frame pose and its tangent derivatives.
    fn moving_magnet(
        &self,
        p_ref: &Vector3<f64>,
        u_ref: &Vector3<f64>,
        r0: Option<&UnitQuaternion<f64>>,
    ) -> MovingMagnet {
        let r_mag = Self::magnet_frame_of(u_ref, r0);
        let (e1, e2) = tangent_basis(u_ref);
        let dr = match r0 {
            None => [magnet_frame_derivative(u_ref, &e1), magnet_frame_derivative(u_ref, &e2)],
            Some(q) => {
                let r0m = *q.to_rotation_matrix().matrix();
                let a = r0m.column(2).into_owned();
                [
                    shortest_arc_derivative(&a, u_ref, &e1) * r0m,
                    shortest_arc_derivative(&a, u_ref, &e2) * r0m,
                ]
            }
        };
        let (pa, rot) = self.array_frame_body(p_ref, u_ref, r0);
        let a = &self.array_rot;
        let mut dpa = [Vector3::zeros(); 5];
        for (c, d) in dpa.iter_mut().enumerate().take(3) {
            *d = a.column(c).into_owned();
        }
        if let Some(off) = self.marker {
            dpa[3] = -(a * (dr[0] * off));
            dpa[4] = -(a * (dr[1] * off));
        }
        let wa = [
            a * angular_velocity(&r_mag, &dr[0]),
            a * angular_velocity(&r_mag, &dr[1]),
        ];
        MovingMagnet { pa, rot, dpa, wa }
    }

    /// The body's field at `r` from its centre (turned by `rot`, strength
    /// `k`) with its gradient and rotation derivative (NaN inside the material).
    fn body_terms(&self, r: &Vector3<f64>, rot: &Matrix3<f64>, k: f64) -> FieldTerms {
        match self.body {
            None => {
                let m = rot * self.magnetization;
                let e = Dipole.eval(r, &m, k);
                FieldTerms {
                    b: e.b,
                    g: e.db_dr,
                    om: -e.db_du * skew(&m),
                }
            }
            Some(body) => {
                let src = BodySource {
                    body,
                    magnetization: self.magnetization,
                };
                match src.field_gradient_rotated(r, rot, k) {
                    Some((b, g)) => FieldTerms {
                        b,
                        g,
                        om: g * skew(r) - skew(&b),
                    },
                    None => FieldTerms {
                        b: Vector3::repeat(f64::NAN),
                        g: Matrix3::repeat(f64::NAN),
                        om: Matrix3::repeat(f64::NAN),
                    },
                }
            }
        }
    }

    /// Add `−G dp + Ω ω` per coordinate to `jac` for a body whose centre
    /// moves by `dp` and turns by `w` (axis coordinates).
    fn add_moving(jac: &mut SensorJacobian, f: &FieldTerms, dp: &[Vector3<f64>; 5], w: &[Vector3<f64>; 2]) {
        for c in 0..5 {
            let mut col = -(f.g * dp[c]);
            if c >= 3 {
                col += f.om * w[c - 3];
            }
            jac.set_column(c, &(jac.column(c) + col));
        }
    }

    /// The magnet's field (with its soft-iron image) at `x` and its Jacobian.
    fn magnet_field_jacobian(&self, x: &Vector3<f64>, mm: &MovingMagnet) -> (Vector3<f64>, SensorJacobian) {
        let k = self.strength;
        let f = self.body_terms(&(x - mm.pa), &mm.rot, k);
        let mut jac = SensorJacobian::zeros();
        Self::add_moving(&mut jac, &f, &mm.dpa, &mm.wa);
        let mut b = f.b;
        if let Some((zp, si)) = self.image {
            if si != 0.0 {
                let flip = Matrix3::from_diagonal(&Vector3::new(-1.0, -1.0, 1.0));
                let pi = Vector3::new(mm.pa.x, mm.pa.y, 2.0 * zp - mm.pa.z);
                let fi = self.body_terms(&(x - pi), &(flip * mm.rot), si * k);
                let dpi = mm.dpa.map(|d| Vector3::new(d.x, d.y, -d.z));
                let wi = mm.wa.map(|w| flip * w);
                Self::add_moving(&mut jac, &fi, &dpi, &wi);
                b += fi.b;
            }
        }
        (b, jac)
    }

    /// Readings of one frame (as [`ForwardModel::predict_frame_oriented`])
    /// and, per sensor, their Jacobian in the 5 tangent pose coordinates of
    /// [`crate::geometry::retract_pose`] (see the module documentation for
    /// how each term enters). `out` and `jac` hold one entry per sensor.
    #[allow(clippy::too_many_arguments)]
    pub fn predict_frame_jacobian(
        &self,
        p_ref: &Vector3<f64>,
        u_ref: &Vector3<f64>,
        r0: Option<&UnitQuaternion<f64>>,
        t: f64,
        t0: f64,
        out: &mut [Vector3<f64>],
        jac: &mut [SensorJacobian],
    ) {
        let mm = self.moving_magnet(p_ref, u_ref, r0);
        let iron: Vec<(Vector3<f64>, SensorJacobian)> = self
            .iron
            .iter()
            .map(|(x, c)| {
                let (b, j) = self.magnet_field_jacobian(x, &mm);
                (b * *c, j * *c)
            })
            .collect();
        for (i, s) in self.sensors.iter().enumerate() {
            let (mut b, mut j) = self.magnet_field_jacobian(s, &mm);
            for ((x, _), (m, dm)) in self.iron.iter().zip(&iron) {
                let d = dipole_matrix(&(s - x));
                b += d * m;
                j += d * dm;
            }
            out[i] = b;
            jac[i] = self.response[i] * j;
        }
        self.respond_frame(t, t0, out);
        for f in &self.faults {
            let j = &mut jac[f.sensor];
            match f.kind {
                FaultKind::Stuck | FaultKind::Dead => j.row_mut(f.axis).fill(0.0),
                FaultKind::SignFlip => j.row_mut(f.axis).neg_mut(),
                FaultKind::Swap => j.swap_rows(f.axis, f.with_axis),
            }
        }
        for (range, which) in &self.saturation {
            let mut clip = |i: usize| {
                for a in 0..3 {
                    if out[i][a].abs() >= *range {
                        jac[i].row_mut(a).fill(0.0);
                    }
                }
            };
            if which.is_empty() {
                (0..self.sensors.len()).for_each(&mut clip);
            } else {
                which.iter().for_each(|&i| clip(i));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{exp_map, magnet_frame, shortest_arc};

    fn axes() -> Vec<Vector3<f64>> {
        [
            [0.3, 0.2, 0.9],
            [1.0, 0.0, 0.0],
            [0.1, -0.6, -0.8],
            [0.0, 0.0, 1.0],
            [-0.5, 0.5, -0.2],
        ]
        .iter()
        .map(|v| Vector3::from(*v).normalize())
        .collect()
    }

    /// Central difference of `f(exp_map(u, h e))` in `h`.
    fn central(f: impl Fn(&Vector3<f64>) -> Matrix3<f64>, u: &Vector3<f64>, e: &Vector3<f64>) -> Matrix3<f64> {
        let h = 1e-6;
        (f(&exp_map(u, &(e * h))) - f(&exp_map(u, &(e * -h)))) / (2.0 * h)
    }

    #[test]
    fn frame_derivatives_match_central_differences() {
        let r0 = *UnitQuaternion::from_scaled_axis(Vector3::new(0.4, -0.2, 0.9))
            .to_rotation_matrix()
            .matrix();
        let a = r0.column(2).into_owned();
        for u in axes() {
            let (e1, e2) = tangent_basis(&u);
            for e in [e1, e2] {
                let d = magnet_frame_derivative(&u, &e);
                let fd = central(magnet_frame, &u, &e);
                assert!((d - fd).amax() < 1e-8, "magnet frame at {u}: {d} vs {fd}");
                let d = shortest_arc_derivative(&a, &u, &e);
                let fd = central(|v| shortest_arc(&a, v), &u, &e);
                assert!((d - fd).amax() < 1e-8, "shortest arc at {u}: {d} vs {fd}");
                // a rotation's derivative is [ω]ₓ R: ω recovers it whole
                let r = magnet_frame(&u);
                let dr = magnet_frame_derivative(&u, &e);
                let w = angular_velocity(&r, &dr);
                assert!((skew(&w) * r - dr).amax() < 1e-12, "ω at {u}");
            }
        }
    }

    #[test]
    fn body_rotation_derivative_matches_a_turned_body() {
        // ∂B/∂ω of a body turned about ω, for the dipole and for the exact ring
        let ring = ForwardModel::from_json(
            r#"{"sensor_positions_mm": [[0.0, 0.0, 0.0]], "source": {"model": "exact", "shape": "ring",
                "inner_radius_mm": 3.0, "outer_radius_mm": 8.0, "length_mm": 6.0, "strength_uT_mm3": 2.5e8}}"#,
        )
        .unwrap();
        let dipole = ForwardModel::from_json(
            r#"{"sensor_positions_mm": [[0.0, 0.0, 0.0]], "source": {"model": "dipole", "shape": "ring",
                "strength_uT_mm3": 2.5e8}}"#,
        )
        .unwrap();
        let rot = magnet_frame(&Vector3::new(0.3, -0.4, 0.8).normalize());
        let r = Vector3::new(20.0, -35.0, -60.0);
        for m in [&ring, &dipole] {
            let f = m.body_terms(&r, &rot, 2.5e8);
            for c in 0..3 {
                let mut w = Vector3::zeros();
                w[c] = 1e-6;
                let turn = |s: f64| {
                    let q = *UnitQuaternion::from_scaled_axis(w * s).to_rotation_matrix().matrix();
                    m.body_terms(&r, &(q * rot), 2.5e8).b
                };
                let fd = (turn(1.0) - turn(-1.0)) / 2e-6;
                let got = f.om.column(c).into_owned();
                assert!((got - fd).amax() < 1e-6 * f.b.amax(), "{got} vs {fd}");
            }
        }
    }
}
