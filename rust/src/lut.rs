//! Lookup-table compensation of pose estimates (the seed paper's section
//! II-D, eq. 12–13).
//!
//! A table is built (in Python) on a regular grid of *true* magnet positions
//! (the paper's 20 mm grid over the workspace) times a set of *true* axes
//! ("orientation slots", e.g. a Fibonacci sphere): at every node the forward
//! model one trusts (PIRNet-corrected fields) is localised with the plain
//! dipole LM, and the node stores what the estimate must be corrected to:
//!
//! * `dpos = p_true − p_est` (mm),
//! * `rotvec`: the rotation vector (rad) of the minimal rotation taking the
//!   estimated axis onto the true axis.
//!
//! Applying the table to an estimate `(p_e, u_e)` solves `q = e ⊕ c(q)` for
//! the true pose `q` by a few fixed-point steps (`q₀ = e`; the corrections
//! vary slowly, so two or three steps converge), where `c(q)` is
//!
//! * position: the trilinear interpolation of eq. 12 over the 8 grid nodes
//!   around `q` (weights `Π (1 − |Δ|/h)` per axis, normalised, so a linear
//!   field is reproduced exactly), blended over the `k` orientation slots
//!   nearest to the axis of `q` with inverse-square-angle weights;
//! * orientation: each of those nodes' rotations applied to `u_e` gives a
//!   candidate corrected axis; the candidates are combined on the sphere
//!   by nested slerp (eq. 13), along x, then y, then z, then across slots.
//!
//! A query outside the grid is clamped onto it and flagged; so is one whose
//! nearest orientation slot is further than `max_angle` (a table that does
//! not cover that part of the sphere). Non-finite queries give NaN rows.

use nalgebra::Vector3;
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::geometry::{minimal_rotation, rotate, slerp};

/// A position (mm) and a unit axis.
pub type PosAxis = (Vector3<f64>, Vector3<f64>);

/// Corrections `(p_true − p_est, minimal rotation est → true)` for pairs of poses.
pub fn corrections(truth: &[PosAxis], estimate: &[PosAxis]) -> Vec<PosAxis> {
    truth
        .iter()
        .zip(estimate)
        .map(|((pt, ut), (pe, ue))| (pt - pe, minimal_rotation(&ue.normalize(), &ut.normalize())))
        .collect()
}

/// Interpolation cell along one axis: lower index, weight of the upper node,
/// and whether the coordinate was clamped.
fn cell(axis: &[f64], q: f64) -> (usize, f64, bool) {
    let n = axis.len();
    if n == 1 {
        return (0, 0.0, q != axis[0]);
    }
    let (lo, hi) = (axis[0], axis[n - 1]);
    let outside = !(lo..=hi).contains(&q);
    let qc = q.clamp(lo, hi);
    // first index with axis[i] > qc, minus one, kept inside [0, n-2]
    let i = axis.partition_point(|&a| a <= qc).saturating_sub(1).min(n - 2);
    let h = axis[i + 1] - axis[i];
    let t = ((qc - axis[i]) / h).clamp(0.0, 1.0);
    (i, t, outside)
}

/// A lookup table of pose corrections (see the module documentation).
#[derive(Debug, Clone)]
pub struct LookupTable {
    axes: [Vec<f64>; 3],
    orientations: Vec<Vector3<f64>>,
    /// Node-major `[((ix·ny + iy)·nz + iz)·O + o]`.
    dpos: Vec<Vector3<f64>>,
    rotvec: Vec<Vector3<f64>>,
    k_orient: usize,
    max_angle: f64,
}

/// Result of one table query.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Applied {
    /// Corrected position, mm.
    pub position: Vector3<f64>,
    /// Corrected unit axis.
    pub axis: Vector3<f64>,
    /// The query was clamped onto the grid or lay beyond the orientation coverage.
    pub outside: bool,
}

impl LookupTable {
    /// A table from its grid axes (mm, strictly increasing), orientation
    /// slots (unit vectors) and per-node corrections (node-major, `O` fastest).
    pub fn new(
        axes: [Vec<f64>; 3],
        orientations: Vec<Vector3<f64>>,
        dpos: Vec<Vector3<f64>>,
        rotvec: Vec<Vector3<f64>>,
        k_orient: usize,
        max_angle: f64,
    ) -> Result<Self> {
        const NAMES: [&str; 3] = ["x_mm", "y_mm", "z_mm"];
        for (a, ax) in axes.iter().enumerate() {
            if ax.is_empty() {
                return Err(Error::Empty { arg: NAMES[a] });
            }
            if ax.iter().any(|v| !v.is_finite()) || ax.windows(2).any(|w| w[1] <= w[0]) {
                return Err(Error::Invalid {
                    arg: NAMES[a],
                    message: "grid axis must be finite and strictly increasing".into(),
                });
            }
        }
        if orientations.is_empty() {
            return Err(Error::Empty { arg: "orientations" });
        }
        let orientations: Vec<Vector3<f64>> = orientations
            .iter()
            .enumerate()
            .map(|(i, u)| {
                let n = u.norm();
                if !(n.is_finite() && n > 0.0) {
                    Err(Error::NonFinite {
                        arg: "orientations",
                        what: "orientation slots (non-zero unit vectors)",
                        index: i,
                    })
                } else {
                    Ok(u / n)
                }
            })
            .collect::<Result<_>>()?;
        let nodes = axes[0].len() * axes[1].len() * axes[2].len() * orientations.len();
        for (arg, v) in [("dpos_mm", &dpos), ("rotvec_rad", &rotvec)] {
            if v.len() != nodes {
                return Err(Error::Shape {
                    arg,
                    expected: format!(
                        "({}, {}, {}, {}, 3)",
                        axes[0].len(),
                        axes[1].len(),
                        axes[2].len(),
                        orientations.len()
                    ),
                    got: format!("{} vectors", v.len()),
                });
            }
            if let Some(i) = v.iter().position(|c| c.iter().any(|x| !x.is_finite())) {
                return Err(Error::NonFinite {
                    arg,
                    what: "corrections",
                    index: i,
                });
            }
        }
        if k_orient == 0 {
            return Err(Error::Invalid {
                arg: "k_orient",
                message: "must be >= 1".into(),
            });
        }
        if max_angle.is_nan() || max_angle <= 0.0 {
            return Err(Error::Invalid {
                arg: "max_angle_rad",
                message: format!("must be > 0, got {max_angle}"),
            });
        }
        Ok(LookupTable {
            k_orient: k_orient.min(orientations.len()),
            axes,
            orientations,
            dpos,
            rotvec,
            max_angle,
        })
    }

    /// Number of nodes (positions × orientation slots).
    pub fn n_nodes(&self) -> usize {
        self.dpos.len()
    }

    fn index(&self, ix: usize, iy: usize, iz: usize, o: usize) -> usize {
        ((ix * self.axes[1].len() + iy) * self.axes[2].len() + iz) * self.orientations.len() + o
    }

    /// The `k` slots nearest to `u` with normalised weights (into `out`);
    /// returns the angle to the nearest slot (rad).
    fn slots(&self, u: &Vector3<f64>, out: &mut Vec<(usize, f64)>) -> f64 {
        out.clear();
        // keep the k largest dot products (k is small: insertion into a short list)
        let k = self.k_orient;
        for (o, s) in self.orientations.iter().enumerate() {
            let d = s.dot(u);
            if out.len() < k {
                out.push((o, d));
                out.sort_by(|a, b| b.1.total_cmp(&a.1));
            } else if d > out[k - 1].1 {
                out[k - 1] = (o, d);
                out.sort_by(|a, b| b.1.total_cmp(&a.1));
            }
        }
        let nearest = out[0].1.clamp(-1.0, 1.0).acos();
        if nearest < 1e-9 {
            out.truncate(1);
            out[0].1 = 1.0;
            return nearest;
        }
        let mut total = 0.0;
        for s in out.iter_mut() {
            let th = s.1.clamp(-1.0, 1.0).acos();
            s.1 = 1.0 / (th * th);
            total += s.1;
        }
        for s in out.iter_mut() {
            s.1 /= total;
        }
        nearest
    }

    /// The interpolated correction at a (true-pose) query `(p, u)`, applied
    /// to the estimated axis `u_est`: returns `(dpos, corrected axis, outside)`.
    pub fn correction(
        &self,
        p: &Vector3<f64>,
        u: &Vector3<f64>,
        u_est: &Vector3<f64>,
        slots: &mut Vec<(usize, f64)>,
    ) -> (Vector3<f64>, Vector3<f64>, bool) {
        let (ix, tx, ox) = cell(&self.axes[0], p.x);
        let (iy, ty, oy) = cell(&self.axes[1], p.y);
        let (iz, tz, oz) = cell(&self.axes[2], p.z);
        let nearest = self.slots(&u.normalize(), slots);
        let outside = ox || oy || oz || nearest > self.max_angle;
        let n = [self.axes[0].len() > 1, self.axes[1].len() > 1, self.axes[2].len() > 1];
        let mut dp = Vector3::zeros();
        let mut axis: Option<Vector3<f64>> = None;
        let mut acc_w = 0.0;
        for &(o, ws) in slots.iter() {
            // corner values, c[i][j][k]
            let mut pos = [[[Vector3::zeros(); 2]; 2]; 2];
            let mut ax = [[[Vector3::zeros(); 2]; 2]; 2];
            for i in 0..2 {
                for j in 0..2 {
                    for k in 0..2 {
                        let id = self.index(
                            ix + (i & n[0] as usize),
                            iy + (j & n[1] as usize),
                            iz + (k & n[2] as usize),
                            o,
                        );
                        pos[i][j][k] = self.dpos[id];
                        ax[i][j][k] = rotate(&self.rotvec[id], u_est);
                    }
                }
            }
            // eq. 12: trilinear weights (products of 1 − relative distance)
            let mut d = Vector3::zeros();
            for i in 0..2 {
                let wi = if i == 1 { tx } else { 1.0 - tx };
                for j in 0..2 {
                    let wj = if j == 1 { ty } else { 1.0 - ty };
                    for k in 0..2 {
                        let wk = if k == 1 { tz } else { 1.0 - tz };
                        d += pos[i][j][k] * (wi * wj * wk);
                    }
                }
            }
            dp += d * ws;
            // eq. 13: nested slerp along x, y, z
            let mut yz = [[Vector3::zeros(); 2]; 2];
            for j in 0..2 {
                for k in 0..2 {
                    yz[j][k] = slerp(&ax[0][j][k], &ax[1][j][k], tx);
                }
            }
            let z0 = slerp(&yz[0][0], &yz[1][0], ty);
            let z1 = slerp(&yz[0][1], &yz[1][1], ty);
            let a = slerp(&z0, &z1, tz);
            // across slots: running weighted slerp
            acc_w += ws;
            axis = Some(match axis {
                None => a,
                Some(prev) => slerp(&prev, &a, ws / acc_w),
            });
        }
        (dp, axis.unwrap_or(*u_est), outside)
    }

    /// Correct one estimate `(p_est, u_est)` with `iterations` fixed-point
    /// steps of `q = e ⊕ c(q)`.
    pub fn apply(
        &self,
        p_est: &Vector3<f64>,
        u_est: &Vector3<f64>,
        iterations: usize,
        slots: &mut Vec<(usize, f64)>,
    ) -> Applied {
        let nan = Vector3::repeat(f64::NAN);
        if p_est.iter().chain(u_est.iter()).any(|v| !v.is_finite()) || u_est.norm() == 0.0 {
            return Applied {
                position: nan,
                axis: nan,
                outside: true,
            };
        }
        let ue = u_est.normalize();
        let (mut p, mut u) = (*p_est, ue);
        let mut outside = false;
        for _ in 0..iterations.max(1) {
            let (dp, a, out) = self.correction(&p, &u, &ue, slots);
            p = p_est + dp;
            u = a;
            outside = out;
        }
        Applied {
            position: p,
            axis: u,
            outside,
        }
    }

    /// Correct a batch of estimates; parallel over frames when `parallel`.
    pub fn apply_batch(&self, estimates: &[PosAxis], iterations: usize, parallel: bool) -> Vec<Applied> {
        if parallel {
            estimates
                .par_iter()
                .map_init(
                    || Vec::with_capacity(self.k_orient),
                    |s, (p, u)| self.apply(p, u, iterations, s),
                )
                .collect()
        } else {
            let mut s = Vec::with_capacity(self.k_orient);
            estimates
                .iter()
                .map(|(p, u)| self.apply(p, u, iterations, &mut s))
                .collect()
        }
    }

    /// The raw interpolated position correction and corrected axis at
    /// queries (one step, no fixed point): for inspection and tests.
    pub fn interpolate_batch(&self, queries: &[PosAxis]) -> Vec<(Vector3<f64>, Vector3<f64>, bool)> {
        let mut s = Vec::with_capacity(self.k_orient);
        queries
            .iter()
            .map(|(p, u)| {
                if p.iter().chain(u.iter()).any(|v| !v.is_finite()) || u.norm() == 0.0 {
                    let nan = Vector3::repeat(f64::NAN);
                    return (nan, nan, true);
                }
                let un = u.normalize();
                self.correction(p, &un, &un, &mut s)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fib(n: usize) -> Vec<Vector3<f64>> {
        (0..n)
            .map(|i| {
                let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let r = (1.0 - z * z).sqrt();
                let phi = std::f64::consts::PI * (1.0 + 5f64.sqrt()) * (i as f64 + 0.5);
                Vector3::new(r * phi.cos(), r * phi.sin(), z)
            })
            .collect()
    }

    fn axes() -> [Vec<f64>; 3] {
        [
            (0..9).map(|i| -80.0 + 20.0 * i as f64).collect(),
            (0..9).map(|i| -80.0 + 20.0 * i as f64).collect(),
            (0..5).map(|i| 60.0 + 20.0 * i as f64).collect(),
        ]
    }

    fn linear(p: &Vector3<f64>) -> Vector3<f64> {
        Vector3::new(
            0.5 + 0.01 * p.x - 0.02 * p.z,
            -1.0 + 0.03 * p.y,
            0.2 * p.x + 0.1 * p.y - 0.05 * p.z,
        )
    }

    fn table_of(f: impl Fn(&Vector3<f64>, &Vector3<f64>) -> PosAxis, k: usize) -> LookupTable {
        let ax = axes();
        let ori = fib(144);
        let mut dpos = Vec::new();
        let mut rot = Vec::new();
        for &x in &ax[0] {
            for &y in &ax[1] {
                for &z in &ax[2] {
                    for u in &ori {
                        let (d, r) = f(&Vector3::new(x, y, z), u);
                        dpos.push(d);
                        rot.push(r);
                    }
                }
            }
        }
        LookupTable::new(ax, ori, dpos, rot, k, f64::INFINITY).unwrap()
    }

    #[test]
    fn minimal_rotation_maps_a_onto_b() {
        let a = Vector3::new(0.3, -0.2, 0.9).normalize();
        for b in [
            Vector3::new(-0.5, 0.1, 0.4).normalize(),
            a,
            -a,
            Vector3::new(0.31, -0.2, 0.9).normalize(),
        ] {
            let w = minimal_rotation(&a, &b);
            assert!((rotate(&w, &a) - b).norm() < 1e-12, "{b:?}");
            assert!(w.dot(&a).abs() < 1e-12);
        }
    }

    #[test]
    fn trilinear_reproduces_a_linear_field_exactly() {
        let t = table_of(|p, _| (linear(p), Vector3::zeros()), 4);
        let q = [
            (Vector3::new(-13.7, 41.2, 77.7), Vector3::new(0.2, 0.1, 0.9).normalize()),
            (Vector3::new(80.0, -80.0, 140.0), Vector3::z()),
            (Vector3::new(0.0, 0.0, 100.0), -Vector3::x()),
        ];
        for (r, (p, u)) in t.interpolate_batch(&q).iter().zip(&q) {
            assert!((r.0 - linear(p)).norm() < 1e-12);
            assert!((r.1 - u).norm() < 1e-12);
            assert!(!r.2);
        }
    }

    #[test]
    fn outside_queries_are_clamped_and_flagged() {
        let t = table_of(|p, _| (linear(p), Vector3::zeros()), 4);
        let q = [(Vector3::new(95.0, 10.0, 150.0), Vector3::z())];
        let r = t.interpolate_batch(&q)[0];
        assert!(r.2);
        assert!((r.0 - linear(&Vector3::new(80.0, 10.0, 140.0))).norm() < 1e-12);
        let nan = t.interpolate_batch(&[(Vector3::new(f64::NAN, 0.0, 100.0), Vector3::z())])[0];
        assert!(nan.0.x.is_nan() && nan.2);
    }

    #[test]
    fn orientation_correction_is_applied_by_slerp() {
        // a constant rotation of 3 degrees about x at every node
        let w = Vector3::new(3f64.to_radians(), 0.0, 0.0);
        let t = table_of(|_, _| (Vector3::zeros(), w), 3);
        let ue = Vector3::new(0.1, -0.3, 0.95).normalize();
        let a = t.apply(&Vector3::new(5.0, 5.0, 90.0), &ue, 3, &mut Vec::new());
        assert!((a.axis - rotate(&w, &ue)).norm() < 1e-12);
        assert!(!a.outside);
    }

    #[test]
    fn fixed_point_inverts_a_smooth_bias() {
        // estimates are biased by b(q) = 0.02 q + 1 mm; the table stores −b(q)
        let bias = |p: &Vector3<f64>| p * 0.02 + Vector3::repeat(1.0);
        let t = table_of(|p, _| (-bias(p), Vector3::zeros()), 4);
        let q = Vector3::new(12.0, -33.0, 101.0);
        let e = q + bias(&q);
        let a = t.apply(&e, &Vector3::z(), 6, &mut Vec::new());
        assert!((a.position - q).norm() < 1e-6, "{:?}", a.position - q);
        let one = t.apply(&e, &Vector3::z(), 1, &mut Vec::new());
        assert!((one.position - q).norm() > 1e-3);
    }

    #[test]
    fn slerp_endpoints_and_midpoint() {
        let a = Vector3::x();
        let b = Vector3::y();
        assert!((slerp(&a, &b, 0.0) - a).norm() < 1e-15);
        assert!((slerp(&a, &b, 1.0) - b).norm() < 1e-15);
        let m = slerp(&a, &b, 0.5);
        assert!((m - Vector3::new(1.0, 1.0, 0.0).normalize()).norm() < 1e-15);
    }

    #[test]
    fn bad_tables_are_rejected() {
        let ax = axes();
        let e = LookupTable::new(ax.clone(), fib(4), vec![], vec![], 2, 1.0).unwrap_err();
        assert!(matches!(e, Error::Shape { arg: "dpos_mm", .. }));
        let mut bad = ax;
        bad[2] = vec![60.0, 60.0];
        let e = LookupTable::new(bad, fib(1), vec![], vec![], 1, 1.0).unwrap_err();
        assert!(matches!(e, Error::Invalid { arg: "z_mm", .. }));
    }
}
