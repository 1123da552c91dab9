//! Geometry, the bottom layer: the magnet state and the small rotation tools
//! every layer above shares. It depends on nothing but nalgebra.
//!
//! * [`PoseState`]: magnet centre, unit axis, strength and background.
//! * The sphere of axes: the smooth [`tangent_basis`] of a unit vector, the
//!   exponential map [`exp_map`], the pose retraction [`retract_pose`] used by
//!   every solver, and [`slerp`] (the paper's eq. 13).
//! * Rotations: [`rotation_from_deg`] (a rotation vector in degrees),
//!   [`rotate`] (Rodrigues), [`minimal_rotation`] between two axes, [`skew`],
//!   [`shortest_arc`] (its matrix).
//! * The magnet frame of FORMAT 1a (where body-fixed quantities such as the
//!   marker offset and the magnetisation tilt live): [`magnet_frame`] (the
//!   shortest-arc frame of the axis) and [`oriented_magnet_frame`] (a given
//!   reference orientation, kept aligned with the axis). The
//!   [`tangent_basis`] stays the solvers' internal parameterisation only.
//! * [`interpolate_pose`]: a pose at any time along a sequence of frames.

use nalgebra::{Matrix3, Rotation3, SVector, Vector3};

/// A magnet state: pose plus the nuisance parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseState {
    /// Magnet centre, mm.
    pub position: Vector3<f64>,
    /// Unit north-pole axis.
    pub axis: Vector3<f64>,
    /// Dipole strength, uT·mm³.
    pub strength: f64,
    /// Uniform background field, uT.
    pub background: Vector3<f64>,
}

/// An orthonormal basis `(e1, e2)` of the plane orthogonal to the unit `u`
/// (Duff et al., "Building an orthonormal basis, revisited", 2017): smooth
/// and defined for every `u`, so the tangent update has no singularity.
#[inline]
pub fn tangent_basis(u: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let sign = 1.0f64.copysign(u.z);
    let a = -1.0 / (sign + u.z);
    let b = u.x * u.y * a;
    (
        Vector3::new(1.0 + sign * u.x * u.x * a, sign * b, -sign * u.x),
        Vector3::new(b, sign + u.y * u.y * a, -u.y),
    )
}

/// Rotation matrix of the shortest arc taking unit `a` onto unit `b`:
/// `I + [v]ₓ + [v]ₓ² / (1 + c)` with `v = a × b`, `c = a · b`. For
/// antipodal vectors (`1 + c < 1e-12`) the rotation by π about
/// `tangent_basis(a).0`.
pub fn shortest_arc(a: &Vector3<f64>, b: &Vector3<f64>) -> Matrix3<f64> {
    let c = a.dot(b);
    if 1.0 + c < 1e-12 {
        let (e, _) = tangent_basis(a);
        return 2.0 * e * e.transpose() - Matrix3::identity();
    }
    let k = skew(&a.cross(b));
    Matrix3::identity() + k + k * k / (1.0 + c)
}

/// The magnet frame of FORMAT 1a for a unit north-pole axis `u` given in a
/// frame with axes `x, y, z`: the shortest-arc rotation taking `z` to `u`
/// applied to `x` and `y`, as the columns `[e1, e2, u]` with
///
/// `e1 = x − (u_x / (1 + u_z)) (z + u)`, `e2 = y − (u_y / (1 + u_z)) (z + u)`.
///
/// It rotates magnet-body axes into that frame (`v = R v_body`). Singular at
/// `u = −z` (and turning fast near it): there (`1 + u_z < 1e-12`) the
/// rotation by π about `x`, `[x, −y, −z]`.
pub fn magnet_frame(u: &Vector3<f64>) -> Matrix3<f64> {
    let d = 1.0 + u.z;
    if d < 1e-12 {
        return Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0);
    }
    let zu = Vector3::new(u.x, u.y, 1.0 + u.z);
    let e1 = Vector3::x() - zu * (u.x / d);
    let e2 = Vector3::y() - zu * (u.y / d);
    Matrix3::from_columns(&[e1, e2, *u])
}

/// The magnet frame for axis `u` when a full reference orientation `r0`
/// (body -> frame, FORMAT 1a `/frames/orientation`) is known: `r0` itself
/// when `u = r0 e_z`, else `r0` turned by the shortest arc from `r0 e_z` to
/// `u` (so that the frame follows the axis while a solver moves it, and the
/// twist about the axis is the reference's).
pub fn oriented_magnet_frame(u: &Vector3<f64>, r0: &Matrix3<f64>) -> Matrix3<f64> {
    let a = r0.column(2).into_owned();
    if a == *u {
        return *r0;
    }
    shortest_arc(&a, u) * r0
}

/// Exponential map on the sphere: rotate `u` by the tangent vector `t`.
#[inline]
pub fn exp_map(u: &Vector3<f64>, t: &Vector3<f64>) -> Vector3<f64> {
    let th = t.norm();
    if th < 1e-12 {
        return (u + t).normalize();
    }
    (u * th.cos() + t * (th.sin() / th)).normalize()
}

/// Move a pose by a tangent step `d` = (dx, dy, dz in mm, axis rotation in
/// the tangent basis of [`tangent_basis`], rad); strength and background kept.
pub fn retract_pose(x: &PoseState, d: &SVector<f64, 5>) -> PoseState {
    let (e1, e2) = tangent_basis(&x.axis);
    let mut y = *x;
    y.position += Vector3::new(d[0], d[1], d[2]);
    y.axis = exp_map(&x.axis, &(e1 * d[3] + e2 * d[4]));
    y
}

/// Rotation matrix of a rotation vector given in degrees.
pub fn rotation_from_deg(rv: &[f64; 3]) -> Matrix3<f64> {
    let v = Vector3::new(rv[0], rv[1], rv[2]).map(f64::to_radians);
    *Rotation3::new(v).matrix()
}

/// The cross-product matrix `[v]ₓ` (`[v]ₓ w = v × w`).
#[inline]
pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Rotation vector (rad) of the minimal rotation taking unit `a` onto unit `b`.
pub fn minimal_rotation(a: &Vector3<f64>, b: &Vector3<f64>) -> Vector3<f64> {
    let c = a.cross(b);
    let s = c.norm();
    let d = a.dot(b).clamp(-1.0, 1.0);
    let th = s.atan2(d);
    if s < 1e-15 {
        if d > 0.0 {
            return Vector3::zeros();
        }
        // antipodal: any perpendicular axis
        let (e1, _) = tangent_basis(a);
        return e1 * std::f64::consts::PI;
    }
    c * (th / s)
}

/// Rotate `v` by the rotation vector `w` (Rodrigues).
pub fn rotate(w: &Vector3<f64>, v: &Vector3<f64>) -> Vector3<f64> {
    let th = w.norm();
    if th < 1e-15 {
        return *v + w.cross(v);
    }
    let k = w / th;
    let (s, c) = th.sin_cos();
    v * c + k.cross(v) * s + k * (k.dot(v) * (1.0 - c))
}

/// Spherical linear interpolation of unit vectors (the paper's eq. 13).
pub fn slerp(a: &Vector3<f64>, b: &Vector3<f64>, w: f64) -> Vector3<f64> {
    let c = a.dot(b).clamp(-1.0, 1.0);
    let th = c.acos();
    if th < 1e-9 {
        return (a * (1.0 - w) + b * w).normalize();
    }
    let s = th.sin();
    if s < 1e-12 {
        // antipodal: any great circle; pick one through a perpendicular
        let (e1, _) = tangent_basis(a);
        return (a * (w * std::f64::consts::PI).cos() + e1 * (w * std::f64::consts::PI).sin()).normalize();
    }
    (a * (((1.0 - w) * th).sin() / s) + b * ((w * th).sin() / s)).normalize()
}

/// Pose (centre, axis) at time `tq` along frames `poses` at increasing times
/// `t` (same length, not empty), clamped to the first and last frame outside
/// `[t₀, t_last]`. Between the bracketing frames `j−1, j` the pose is the
/// cubic Lagrange interpolant of the four frames `j−2..=j+1` (position; the
/// axis componentwise, renormalised), or the quadratic one of three where a
/// neighbour is missing or further than twice the bracketing interval (a gap
/// between blocks of frames); linear in position and slerp on the axis where
/// neither neighbour is usable, or where the axes of the stencil are more
/// than 90° apart. A lag of a fraction of a frame on a smooth trajectory is
/// then interpolated to O(h⁴) (linear: O(h²), which at 17 Hz left a
/// systematic error many times the noise).
pub fn interpolate_pose(poses: &[PoseState], t: &[f64], tq: f64) -> (Vector3<f64>, Vector3<f64>) {
    let last = poses.len() - 1;
    if tq <= t[0] {
        return (poses[0].position, poses[0].axis);
    }
    if tq >= t[last] {
        return (poses[last].position, poses[last].axis);
    }
    let j = t.partition_point(|&x| x <= tq).clamp(1, last);
    let (a, b) = (&poses[j - 1], &poses[j]);
    let dt = t[j] - t[j - 1];
    let w = if dt > 0.0 { (tq - t[j - 1]) / dt } else { 0.0 };
    let linear = (a.position * (1.0 - w) + b.position * w, slerp(&a.axis, &b.axis, w));
    if dt <= 0.0 {
        return linear;
    }
    let near = |k: usize, other: usize| {
        let h = (t[k] - t[other]).abs();
        h > 0.0 && h <= 2.0 * dt && poses[k].axis.dot(&poses[other].axis) > 0.0
    };
    let lo = if j >= 2 && near(j - 2, j - 1) { j - 2 } else { j - 1 };
    let hi = if j < last && near(j + 1, j) { j + 1 } else { j };
    if hi - lo < 2 || a.axis.dot(&b.axis) <= 0.0 {
        return linear;
    }
    let mut p = Vector3::zeros();
    let mut u = Vector3::zeros();
    for k in lo..=hi {
        let mut c = 1.0;
        for m in lo..=hi {
            if m != k {
                c *= (tq - t[m]) / (t[k] - t[m]);
            }
        }
        p += poses[k].position * c;
        u += poses[k].axis * c;
    }
    let n = u.norm();
    if n.is_nan() || n <= 0.5 || !p.iter().all(|v| v.is_finite()) {
        return linear;
    }
    (p, u / n)
}

#[cfg(test)]
mod interpolation_tests {
    use super::*;

    fn state(p: Vector3<f64>, u: Vector3<f64>) -> PoseState {
        PoseState {
            position: p,
            axis: u.normalize(),
            strength: 1.0,
            background: Vector3::zeros(),
        }
    }

    #[test]
    fn a_cubic_path_is_interpolated_exactly_between_frames() {
        // position cubic in time: the four-frame Lagrange interpolant is exact inside,
        // the three-frame one at the ends exact for its quadratic part
        let path = |t: f64| Vector3::new(t * t * t, 2.0 * t * t - t, 5.0);
        let t: Vec<f64> = (0..12).map(|k| k as f64 / 17.0).collect();
        let poses: Vec<_> = t.iter().map(|&x| state(path(x), Vector3::new(0.1, 0.2, 1.0))).collect();
        for k in 1..10 {
            let tq = t[k] + 0.37 / 17.0;
            let (p, u) = interpolate_pose(&poses, &t, tq);
            assert!((p - path(tq)).norm() < 1e-12, "frame {k}: {}", (p - path(tq)).norm());
            assert!((u - Vector3::new(0.1, 0.2, 1.0).normalize()).norm() < 1e-12);
        }
        // the linear interpolant is off by the curvature over a frame
        let tq = t[5] + 0.5 / 17.0;
        let lin = poses[5].position * 0.5 + poses[6].position * 0.5;
        assert!((lin - path(tq)).norm() > 1e-3);
    }

    #[test]
    fn a_precessing_axis_is_interpolated_far_better_than_by_slerp() {
        let axis = |t: f64| Vector3::new(0.5 * (5.0 * t).cos(), 0.5 * (5.0 * t).sin(), 0.8).normalize();
        let t: Vec<f64> = (0..12).map(|k| k as f64 / 17.0).collect();
        let poses: Vec<_> = t.iter().map(|&x| state(Vector3::zeros(), axis(x))).collect();
        let tq = t[5] + 0.5 / 17.0;
        let (_, u) = interpolate_pose(&poses, &t, tq);
        let s = slerp(&poses[5].axis, &poses[6].axis, 0.5);
        let (e_cubic, e_slerp) = ((u - axis(tq)).norm(), (s - axis(tq)).norm());
        assert!(e_cubic < 0.02 * e_slerp, "cubic {e_cubic}, slerp {e_slerp}");
        assert!((u.norm() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn a_gap_between_blocks_of_frames_is_not_spanned() {
        // frames 0..4, then a block starting 10 s later: the frames across the gap are not in the stencil
        let mut t: Vec<f64> = (0..5).map(|k| k as f64 * 0.02).collect();
        t.extend((0..5).map(|k| 10.0 + k as f64 * 0.02));
        let poses: Vec<_> = t
            .iter()
            .map(|&x| state(Vector3::new(if x < 5.0 { x } else { 1000.0 }, 0.0, 0.0), Vector3::z()))
            .collect();
        let (p, _) = interpolate_pose(&poses, &t, 0.07); // between frames 3 and 4, next to the gap
        assert!((p.x - 0.07).abs() < 1e-12);
    }
}
