//! Exact fields of uniformly polarised cylinders, rings (hollow cylinders)
//! and spheres, plus the dipole + octupole model of an axial ring.
//!
//! # Units and frame
//! Lengths in mm, fields in µT. The magnetisation enters as the polarisation
//! `J = µ0 M` in µT (remanence 1.35 T → `1.35e6`). Every function works in the
//! magnet's **body frame**: cylinder axis = z, centre at the origin, the body
//! spans `z ∈ [-L/2, L/2]`, `ρ ∈ [a1, a2]` (`a1 = 0` for a solid cylinder).
//! A point inside or on the surface of the material gives
//! [`Error::InsideMagnet`] (relative tolerance [`SURFACE_RTOL`] on each
//! dimension); points in the bore of a ring are fine.
//!
//! # Formulation
//! For uniform polarisation `J`, outside the body (and, as `µ0 H`, inside)
//!
//! `B = (1/4π) ∇∇Φ · J`,  `Φ(r) = ∫_V dV'/|r − r'|`
//!
//! (the Newtonian potential of the body with unit density; for a dipole
//! `Φ ≈ V/r` gives `B = k (3 (u·r̂) r̂ − u)/r³`, `k = J V / 4π`). For an
//! axisymmetric body the Hessian `∇∇Φ/4π` is fixed by three functions of
//! `(ρ, z)` (per unit `J`):
//!
//! * `A = Φ_zz/4π`  = µ0 H_z of axial polarisation (Derby & Olbert's `B_z`
//!   minus `J` inside),
//! * `Bρ = Φ_ρz/4π` = radial field of axial polarisation,
//! * `C = Φ_ρ/(4π ρ)` (regular on the axis),
//!
//! and `T = (Φ_ρρ − Φ_ρ/ρ)/4π = −[inside] − A − 2C` (Poisson). With the unit
//! radial vector `ρ̂` the tensor is `N_zz = A`, `N_iz = N_zi = ρ̂_i Bρ`,
//! `N_ij = δ_ij C + ρ̂_i ρ̂_j T` (i, j ∈ {x, y}) and `B = N J`. A ring is
//! `N(a2) − N(a1)`.
//!
//! With `ζ± = z ± L/2`, `A± = √(ζ±² + (a+ρ)²)`,
//! `kc±² = (ζ±² + (a−ρ)²)/A±²`, `γ = (a−ρ)/(a+ρ)` and Bulirsch's
//! `cel(kc, p, c, s) = ∫_0^{π/2} (c cos²φ + s sin²φ) / ((cos²φ + p sin²φ)
//! √(cos²φ + kc² sin²φ)) dφ`:
//!
//! * `Bρ = (a/π) Σ± ± cel(kc±, 1, 1, −1)/A±`  (Derby & Olbert 2010, eq. 16)
//! * `B_z = (a/(π (a+ρ))) Σ± ± ζ± cel(kc±, γ², 1, γ)/A±` (eq. 17)
//! * `C = −(a/(π ρ)) Σ± ± (ζ±/A±) [cel(kc±, 1, 0, 1) − cel(kc±, γ², 0, γ²)]`.
//!
//! The last one is the diametral (transverse) part, equivalent to Caciagli et
//! al. (2018): it follows from `∂_x Φ = −∮ n_x'/|r − r'| dA'` over the mantle,
//! the z' integral done in closed form and one integration by parts in φ'.
//! Note the transverse polarisation needs no new function for `B_z`
//! (`N_zx = N_xz`, the Hessian is symmetric) and only `C` for the rest.
//! All four `cel` values share one modulus; they are computed in one fused
//! Bulirsch iteration (stopping tolerance [`CEL_TOL`], quadratic convergence,
//! i.e. ~1e−16 relative), with `kc − 1 = −k²/(1+kc)` fed in exactly so that
//! `cel(kc, 1, 1, −1) = O(k²)` keeps its relative accuracy near the axis.
//!
//! Numerically delicate regions:
//! * **Near the axis** (`ρ < 0.1 a`) the transverse difference has a
//!   `1/ρ` cancellation; there the axis expansion of the harmonic function is
//!   used, `Φ = Σ (−1)ⁿ (ρ/2)^{2n}/(n!)² f^{(2n)}(z)` (plus `−πρ²` inside), with
//!   `f'' = 2π Σ± ± g(ζ±) − 4π[inside]`, `g(ζ) = ζ/√(ζ² + a²)` and
//!   `g^{(j)} = (−1)^{j−1}(j−1)! a² P_j'(c)/(ζ² + a²)^{(j+2)/2}`,
//!   `c = ζ/√(ζ² + a²)`, through `ρ^18` (truncation ≲ 1e−17).
//! * **Far away** (`r > 6 √(a2² + (L/2)²)`) the ± differences cancel; there
//!   the exact multipole series of `Φ` is used, `Φ = Σ_{l even} I_l P_l(cos θ)
//!   / r^{l+1}`, `I_l = ∫_V r'^l P_l(cos θ') dV'` (closed form for a ring),
//!   through `l = 24` at most, truncated by distance where the size bound of
//!   the remaining terms falls below 1e−17 of the leading one (13 orders at
//!   the switch radius, ≤ 8 at 20 r_src); the per-geometry moments and
//!   coefficients are cached per thread and the Legendre recursion runs with
//!   precomputed coefficients (one division per point), with the Hessian of the irregular
//!   solid harmonics `F_l = P_l(c)/r^{l+1}`:
//!   `∂_zz F_l = (l+1)(l+2) P_{l+2}/r^{l+3}`,
//!   `∂_iz F_l = x_i (l+1) P'_{l+2}/r^{l+4}`,
//!   `∂_ij F_l = −δ_ij P'_{l+1}/r^{l+3} + x_i x_j P''_{l+2}/r^{l+5}`.
//!
//! # Octupole model ([`octupole_field`])
//! Keeping `l = 0, 2` of the series for axial `J`:
//! `I_0 = V`, `I_2 = V q/3` with `q = [L² − 3(a1² + a2²)]/4`, and
//!
//! `B = k (3 (u·r̂) r̂ − u)/r³ − k q ∇[P_3(cos θ)/r⁴]`,  `k = J V/4π`, `u = ẑ`,
//!
//! i.e. the l = 3 zonal term is `B_oct = k q (x P_4'(c)/r⁶, y P_4'(c)/r⁶,
//! 4 P_4(c)/r⁵)`, `c = z/r`. On the axis `B_z = 2k/|z|³ + 4 k q/|z|⁵ + O(z⁻⁷)`,
//! matching the expansion of the exact on-axis field
//! `J/2 [g(z + L/2) − g(z − L/2)]`. `q = 0` for a solid cylinder with
//! `L/D = √3/2 ≈ 0.866`.
//!
//! # Gradient
//! [`ring_field_and_gradient`] is analytic: one pass of the response
//! computation in forward-mode dual numbers in `z` ([`Dz`]: through the
//! Bulirsch iteration, the axis series and the multipole series) gives
//! `(A, Bρ, C, T)` and their `z`-derivatives; the `ρ`-derivatives follow from
//! the field being `−∇` of harmonic potentials, the axial one `φ(ρ, z)` and
//! the transverse one `g(ρ, z) cos ϕ` (`C = −g/ρ`, `C + T = −g_ρ`, `Bρ = −g_z`):
//! `∂ρA = ∂zBρ`, `∂ρBρ = −∂zA − Bρ/ρ`, `∂ρC = T/ρ`, `∂ρT = −2T/ρ − ∂zBρ`;
//! the angular part by the chain rule through `(x/ρ, y/ρ)`. Within `1e−12 a2`
//! of the axis (the `1/ρ` terms) it falls back to the fourth-order central difference
//! `[8(B(x+h) − B(x−h)) − (B(x+2h) − B(x−2h))]/(12h)` with
//! `h = GRAD_STEP · d`, `d` the distance to the ring's cross-section (the
//! length scale of the field's variation), `GRAD_STEP = 1e−3`: truncation
//! `~(h/d)⁴ ≈ 1e−12`, round-off `~1e−14 · d/h ≈ 1e−11`, both relative to `|∇B|`.
//! The result is projected onto symmetric traceless matrices (the exact
//! gradient is, `∇·B = 0`, `∇×B = 0`), which can only reduce the error.
//!
//! # References
//! * N. Derby, S. Olbert, "Cylindrical magnets and ideal solenoids",
//!   Am. J. Phys. 78, 229 (2010) — `cel` algorithm and axial field.
//! * A. Caciagli et al., "Exact expression for the magnetic field of a finite
//!   cylinder with arbitrary uniform magnetization", JMMM 456, 423 (2018).
//! * R. Bulirsch, "Numerical calculation of elliptic integrals and elliptic
//!   functions III", Numer. Math. 13, 305 (1969).

use crate::error::{Error, Result};
use nalgebra::{Matrix3, Vector3};
use std::f64::consts::{FRAC_PI_2, PI};
use std::ops::{Add, Div, Mul, Neg, Sub};

/// Stopping tolerance of the Bulirsch iteration. Convergence is quadratic,
/// so the relative error of `cel` after stopping is about `CEL_TOL²`.
pub const CEL_TOL: f64 = 1e-8;
/// Relative tolerance of the inside/on-surface test (per dimension).
pub const SURFACE_RTOL: f64 = 1e-12;
/// Below `ρ < AXIS_SERIES * a` the axis expansion replaces the closed form.
const AXIS_SERIES: f64 = 0.1;
/// Beyond `r > FAR_RATIO * √(a2² + (L/2)²)` the multipole series is used.
const FAR_RATIO: f64 = 6.0;
/// Highest (even) multipole order of the Newtonian potential kept far away.
const LMAX: usize = 24;
/// Relative step of the finite-difference gradient (see module docs).
pub const GRAD_STEP: f64 = 1e-3;

/// Bulirsch's generalised complete elliptic integral
/// `cel(kc, p, c, s) = ∫_0^{π/2} (c cos²φ + s sin²φ) / ((cos²φ + p sin²φ)
/// √(cos²φ + kc² sin²φ)) dφ` (Cauchy principal value for `p < 0`).
///
/// Algorithm of Derby & Olbert (2010) with stopping tolerance [`CEL_TOL`]
/// (relative error ~1e−16). `K(k) = cel(kc, 1, 1, 1)`, `E(k) = cel(kc, 1, 1,
/// kc²)`, `Π(n, k) = cel(kc, 1 − n, 1, 1)`, `kc = √(1 − k²)`. Returns NaN for
/// `kc = 0` (logarithmically divergent in general).
pub fn cel(kc: f64, p: f64, c: f64, s: f64) -> f64 {
    if kc == 0.0 {
        return f64::NAN;
    }
    let mut k = kc.abs();
    let mut pp;
    let mut cc = c;
    let mut ss;
    let mut em = 1.0;
    if p > 0.0 {
        pp = p.sqrt();
        ss = s / pp;
    } else {
        let mut f = kc * kc;
        let mut q = 1.0 - f;
        let g = 1.0 - p;
        f -= p;
        q *= s - c * p;
        pp = (f / g).sqrt();
        cc = (c - s) / g;
        ss = -q / (g * g * pp) + cc * pp;
    }
    let mut f = cc;
    cc += ss / pp;
    let mut g = k / pp;
    ss = 2.0 * (ss + f * g);
    pp += g;
    g = em;
    em += k;
    let mut kk = k;
    let mut iter = 0;
    while (g - k).abs() > g * CEL_TOL && iter < 64 {
        k = 2.0 * kk.sqrt();
        kk = k * em;
        f = cc;
        cc += ss / pp;
        g = kk / pp;
        ss = 2.0 * (ss + f * g);
        pp += g;
        g = em;
        em += k;
        iter += 1;
    }
    FRAC_PI_2 * (ss + cc * em) / (em * (em + pp))
}

/// A real number of the response computation: `f64`, or [`Dz`] (a value and
/// its derivative along the axial coordinate `z`, forward mode). The `f64`
/// path performs exactly the operations of the plain code (bit-identical).
trait Zr:
    Copy
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + Add<f64, Output = Self>
    + Sub<f64, Output = Self>
    + Mul<f64, Output = Self>
    + Div<f64, Output = Self>
{
    /// A constant.
    fn c(x: f64) -> Self;
    /// The value.
    fn v(self) -> f64;
    fn sqrt(self) -> Self;
    /// `rho.hypot(self)`.
    fn hypot_of(self, rho: f64) -> Self;
}

/// `x.hypot(y)` as `√(x² + y²)` where the squares neither overflow nor
/// underflow (≤ 1 ulp more error than libm's `hypot`, no call), else `hypot`.
#[inline]
fn fast_hypot(x: f64, y: f64) -> f64 {
    let s = x * x + y * y;
    if s.is_finite() && s >= 1e-290 {
        s.sqrt()
    } else {
        x.hypot(y)
    }
}

impl Zr for f64 {
    #[inline]
    fn c(x: f64) -> f64 {
        x
    }
    #[inline]
    fn v(self) -> f64 {
        self
    }
    #[inline]
    fn sqrt(self) -> f64 {
        f64::sqrt(self)
    }

    #[inline]
    fn hypot_of(self, rho: f64) -> f64 {
        fast_hypot(rho, self)
    }
}

/// Forward-mode dual number in `z`: value `v`, derivative `d = ∂/∂z`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Dz {
    v: f64,
    d: f64,
}

impl Add for Dz {
    type Output = Dz;
    #[inline]
    fn add(self, o: Dz) -> Dz {
        Dz {
            v: self.v + o.v,
            d: self.d + o.d,
        }
    }
}
impl Sub for Dz {
    type Output = Dz;
    #[inline]
    fn sub(self, o: Dz) -> Dz {
        Dz {
            v: self.v - o.v,
            d: self.d - o.d,
        }
    }
}
impl Mul for Dz {
    type Output = Dz;
    #[inline]
    fn mul(self, o: Dz) -> Dz {
        Dz {
            v: self.v * o.v,
            d: self.d * o.v + self.v * o.d,
        }
    }
}
impl Div for Dz {
    type Output = Dz;
    #[inline]
    fn div(self, o: Dz) -> Dz {
        let q = self.v / o.v;
        Dz {
            v: q,
            d: (self.d - q * o.d) / o.v,
        }
    }
}
impl Neg for Dz {
    type Output = Dz;
    #[inline]
    fn neg(self) -> Dz {
        Dz { v: -self.v, d: -self.d }
    }
}
impl Add<f64> for Dz {
    type Output = Dz;
    #[inline]
    fn add(self, o: f64) -> Dz {
        Dz {
            v: self.v + o,
            d: self.d,
        }
    }
}
impl Sub<f64> for Dz {
    type Output = Dz;
    #[inline]
    fn sub(self, o: f64) -> Dz {
        Dz {
            v: self.v - o,
            d: self.d,
        }
    }
}
impl Mul<f64> for Dz {
    type Output = Dz;
    #[inline]
    fn mul(self, o: f64) -> Dz {
        Dz {
            v: self.v * o,
            d: self.d * o,
        }
    }
}
impl Div<f64> for Dz {
    type Output = Dz;
    #[inline]
    fn div(self, o: f64) -> Dz {
        Dz {
            v: self.v / o,
            d: self.d / o,
        }
    }
}

impl Zr for Dz {
    #[inline]
    fn c(x: f64) -> Dz {
        Dz { v: x, d: 0.0 }
    }
    #[inline]
    fn v(self) -> f64 {
        self.v
    }
    #[inline]
    fn sqrt(self) -> Dz {
        let s = self.v.sqrt();
        Dz {
            v: s,
            d: self.d / (2.0 * s),
        }
    }

    #[inline]
    fn hypot_of(self, rho: f64) -> Dz {
        let h = fast_hypot(rho, self.v);
        Dz {
            v: h,
            d: self.d * (self.v / h),
        }
    }
}

/// The four `cel` values of one modulus used by the cylinder field, in one
/// fused Bulirsch iteration: `[cel(kc,1,1,−1), cel(kc,1,0,1),
/// cel(kc,γ²,1,γ), cel(kc,γ²,0,γ²)]`. `kcm1 = kc − 1`, computed accurately by
/// the caller; `0 < kc ≤ 1`. Generic in `kc` (its `z`-derivative flows
/// through the iteration; the stopping test is on the values).
#[inline]
fn cel_fused<T: Zr>(kc: T, kcm1: T, gamma: f64) -> [T; 4] {
    // p = 1 group, after the first Bulirsch step (pp = 1 initially):
    // (c, s) = (1, −1): cc = 0, ss = 2 (s + c kc) = 2 (kc − 1);
    // (c, s) = (0, 1):  cc = 1, ss = 2.
    let mut pp1 = kc + 1.0;
    let (mut cc1, mut ss1) = (T::c(0.0), kcm1 * 2.0);
    let (mut cc2, mut ss2) = (T::c(1.0), T::c(2.0));
    // p = γ² group.
    let (mut pp2, mut cc3, mut ss3, mut cc4, mut ss4);
    if gamma != 0.0 {
        let pp = gamma.abs();
        let s3 = gamma.signum(); // s/√p for (c, s) = (1, γ)
        let g = kc / pp;
        cc3 = T::c(1.0 + s3 / pp);
        ss3 = (g + s3) * 2.0;
        // (c, s) = (0, γ²): s/√p = |γ|
        cc4 = T::c(1.0);
        ss4 = T::c(2.0 * pp);
        pp2 = g + pp;
    } else {
        // p = 0 branch of Bulirsch: pp = kc, (1, 0) -> cc = 1, ss = kc;
        // (0, 0) -> all zero. First step with g = kc/pp = 1.
        cc3 = T::c(2.0);
        ss3 = (kc + 1.0) * 2.0;
        cc4 = T::c(0.0);
        ss4 = T::c(0.0);
        pp2 = kc + 1.0;
    }
    let mut g = T::c(1.0);
    let mut em = kc + 1.0;
    let mut k = kc;
    let mut kk = kc;
    let mut iter = 0;
    while (g.v() - k.v()).abs() > g.v() * CEL_TOL && iter < 64 {
        k = kk.sqrt() * 2.0;
        kk = k * em;
        let g1 = kk / pp1;
        let f = cc1;
        cc1 = cc1 + ss1 / pp1;
        ss1 = (ss1 + f * g1) * 2.0;
        let f = cc2;
        cc2 = cc2 + ss2 / pp1;
        ss2 = (ss2 + f * g1) * 2.0;
        pp1 = pp1 + g1;
        let g2 = kk / pp2;
        let f = cc3;
        cc3 = cc3 + ss3 / pp2;
        ss3 = (ss3 + f * g2) * 2.0;
        let f = cc4;
        cc4 = cc4 + ss4 / pp2;
        ss4 = (ss4 + f * g2) * 2.0;
        pp2 = pp2 + g2;
        g = em;
        em = em + k;
        iter += 1;
    }
    let h = T::c(FRAC_PI_2) / em;
    let h1 = h / (em + pp1);
    let h2 = h / (em + pp2);
    [
        h1 * (ss1 + cc1 * em),
        h1 * (ss2 + cc2 * em),
        h2 * (ss3 + cc3 * em),
        h2 * (ss4 + cc4 * em),
    ]
}

/// The axisymmetric response functions `(A, Bρ, C, T)` per unit polarisation
/// (see module docs); `B = N J` with `N` built by [`Resp::apply`].
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Resp<T = f64> {
    a: T,
    br: T,
    c: T,
    t: T,
}

impl<T: Zr> Resp<T> {
    #[inline]
    fn sub(self, o: Resp<T>) -> Resp<T> {
        Resp {
            a: self.a - o.a,
            br: self.br - o.br,
            c: self.c - o.c,
            t: self.t - o.t,
        }
    }
}

impl Resp<f64> {
    /// `N J` at a point with transverse coordinates `(x, y)`, `ρ = |(x, y)|`.
    #[inline]
    fn apply(self, x: f64, y: f64, rho: f64, j: &Vector3<f64>) -> Vector3<f64> {
        let (ux, uy) = if rho > 0.0 {
            let inv = 1.0 / rho;
            (x * inv, y * inv)
        } else {
            (1.0, 0.0) // Bρ = T = 0 on the axis
        };
        let jr = j.x * ux + j.y * uy;
        Vector3::new(
            self.c * j.x + (self.t * jr + self.br * j.z) * ux,
            self.c * j.y + (self.t * jr + self.br * j.z) * uy,
            self.br * jr + self.a * j.z,
        )
    }
}

impl Resp<Dz> {
    /// The values (the plain response).
    #[inline]
    fn value(self) -> Resp<f64> {
        Resp {
            a: self.a.v,
            br: self.br.v,
            c: self.c.v,
            t: self.t.v,
        }
    }
}

/// Solid cylinder (radius `a`, half-length `b`), closed form.
#[inline]
fn cyl_direct<T: Zr>(a: f64, b: f64, rho: f64, z: T, ins: f64) -> Resp<T> {
    let ap = a + rho;
    let am = a - rho;
    let gamma = am / ap;
    let mut s_br = T::c(0.0);
    let mut s_bz = T::c(0.0);
    let mut s_c = T::c(0.0);
    for (zeta, sign) in [(z + b, 1.0), (z - b, -1.0)] {
        let z2 = zeta * zeta;
        let den2 = z2 + ap * ap;
        let kc = ((z2 + am * am) / den2).sqrt();
        let k2 = T::c(4.0 * a * rho) / den2;
        let kcm1 = -k2 / (kc + 1.0);
        let inv_a = T::c(1.0) / den2.sqrt();
        let [x1, x2, x3, x4] = cel_fused(kc, kcm1, gamma);
        let zi = zeta * inv_a;
        s_br = s_br + inv_a * sign * x1;
        s_bz = s_bz + zi * sign * x3;
        s_c = s_c + zi * sign * (x2 - x4);
    }
    let br = s_br * a / PI;
    let a_ = s_bz * (a / ap) / PI - ins;
    let c = s_c * (-a / (PI * rho));
    Resp {
        a: a_,
        br,
        c,
        t: -a_ - ins - c * 2.0,
    }
}

/// Order of the axis expansion: terms through `ρ^(2·AXIS_TERMS)`.
const AXIS_TERMS: usize = 9;

/// Solid cylinder near its axis (`ρ < AXIS_SERIES · a`): expansion of the
/// harmonic function in `ρ` through `ρ^18` (truncation ≲ 1e−18 there), using
/// `g^{(j)}(ζ) = (−1)^{j−1} (j−1)! a² P_j'(c)/w^{(j+2)/2}`, `w = ζ² + a²`,
/// `c = ζ/√w` (the z-derivatives of `1/r` are Legendre polynomials).
#[inline]
fn cyl_series<T: Zr>(a: f64, b: f64, rho: f64, z: T, ins: f64) -> Resp<T> {
    const J: usize = 2 * AXIS_TERMS;
    let a2 = a * a;
    // h[j] = Σ± ± ρ^j g^{(j)}(ζ±), j ≥ 1; s0 = Σ± ± g(ζ±)
    let mut h = [T::c(0.0); J + 1];
    let mut s0 = T::c(0.0);
    for (zeta, sign) in [(z + b, 1.0), (z - b, -1.0)] {
        let w = zeta * zeta + a2;
        let r = w.sqrt();
        let c = zeta / r;
        let x = T::c(rho) / r;
        s0 = s0 + c * sign;
        // Legendre recursion
        let (mut p0, mut p1, mut dp1) = (T::c(1.0), c, T::c(1.0));
        let mut fac = T::c(sign * a2) / w * x; // sign · a²/r² · (j−1)! (−1)^{j−1} x^j, j = 1
        h[1] = h[1] + fac * dp1;
        for j in 1..J {
            let jf = j as f64;
            let p2 = (c * (2.0 * jf + 1.0) * p1 - p0 * jf) / (jf + 1.0);
            let dp2 = p1 * (jf + 1.0) + c * dp1;
            p0 = p1;
            p1 = p2;
            dp1 = dp2;
            fac = fac * (x * -jf);
            h[j + 1] = h[j + 1] + fac * dp1;
        }
    }
    // α_n = (−1)^n/(2·4^n (n!)²), γ_n = (−1)^n n/(4^n (n!)²), τ_n = −α_n − 2γ_{n+1}
    let mut a_ = s0 * 0.5 - ins;
    let mut c_ = s0 * -0.25;
    let mut br = T::c(0.0);
    let mut t = T::c(0.0);
    let mut alpha = 0.5;
    let mut gam = -0.25; // γ_1
    for n in 1..=AXIS_TERMS {
        let nf = n as f64;
        alpha *= -1.0 / (4.0 * nf * nf);
        let gam_next = -gam / (4.0 * (nf + 1.0) * nf);
        a_ = a_ + h[2 * n] * alpha;
        br = br + h[2 * n - 1] * gam;
        c_ = c_ + h[2 * n] * gam_next;
        t = t + h[2 * n] * (-alpha - 2.0 * gam_next);
        gam = gam_next;
    }
    Resp { a: a_, br, c: c_, t }
}

/// Solid cylinder response, valid everywhere except on its edges (inside it
/// is `µ0 H`, i.e. `B − J`).
#[inline]
fn cyl_resp<T: Zr>(a: f64, b: f64, rho: f64, z: T) -> Resp<T> {
    let ins = if rho < a && z.v().abs() < b { 1.0 } else { 0.0 };
    if rho < AXIS_SERIES * a {
        cyl_series(a, b, rho, z, ins)
    } else {
        cyl_direct(a, b, rho, z, ins)
    }
}

/// Number of even multipole orders kept at most (`l = 0, 2, .., LMAX`).
const NMOM: usize = LMAX / 2 + 1;

/// Relative size below which a multipole term (and the tail after it) is
/// dropped: about 1/10 of the f64 rounding unit.
const TERM_TOL: f64 = 1e-17;

/// Per-geometry constants of the multipole series (computed once per
/// geometry and thread, the last one kept).
#[derive(Clone, Copy, Debug)]
struct RingConsts {
    /// `[a1, a2, b]` these are for.
    key: [f64; 3],
    /// `√(a2² + b²)`, mm.
    rsrc: f64,
    /// `V/(4π)`, mm³.
    kvol: f64,
    /// `m_l (l+1)(l+2)`, the coefficient of `P_{l+2}` in `A`.
    ma: [f64; NMOM],
    /// `m_l (l+1)`, the coefficient of `P'_{l+2}` in `Bρ/ρ̂`.
    mb: [f64; NMOM],
    /// `m_l`, the coefficient of `−P'_{l+1}` in `C`.
    mc: [f64; NMOM],
    /// `max_{l' ≥ l} |m_l'| · (l + 2)²`: the series stops before the first
    /// `l ≥ 2` with `t^l · tail < TERM_TOL` (`t = r_src/r ≤ 1/6`, so the
    /// terms after it, `|m_l'| t^l' (l'+2)²`, fall by ≥ 1.8x per order).
    tail: [f64; NMOM],
}

const NAN_CONSTS: RingConsts = RingConsts {
    key: [f64::NAN; 3],
    rsrc: f64::NAN,
    kvol: f64::NAN,
    ma: [0.0; NMOM],
    mb: [0.0; NMOM],
    mc: [0.0; NMOM],
    tail: [0.0; NMOM],
};

impl RingConsts {
    fn new(a1: f64, a2: f64, b: f64) -> RingConsts {
        let m = ring_moments_uncached(a1, a2, b);
        let mut c = RingConsts {
            key: [a1, a2, b],
            rsrc: (a2 * a2 + b * b).sqrt(),
            kvol: (a2 - a1) * (a2 + a1) * 2.0 * b / 4.0,
            ..NAN_CONSTS
        };
        let mut mx: f64 = 0.0;
        for i in (0..NMOM).rev() {
            let lf = (2 * i) as f64;
            c.ma[i] = m[i] * (lf + 1.0) * (lf + 2.0);
            c.mb[i] = m[i] * (lf + 1.0);
            c.mc[i] = m[i];
            mx = mx.max(m[i].abs());
            c.tail[i] = mx * (lf + 2.0) * (lf + 2.0);
        }
        c
    }
}

/// Runs `f` with the constants of geometry `(a1, a2, b)` (thread-local cache
/// of the last geometry).
#[inline]
fn with_ring_consts<R>(a1: f64, a2: f64, b: f64, f: impl FnOnce(&RingConsts) -> R) -> R {
    thread_local! {
        static LAST: std::cell::RefCell<RingConsts> = const { std::cell::RefCell::new(NAN_CONSTS) };
    }
    LAST.with(|cell| {
        if cell.borrow().key != [a1, a2, b] {
            *cell.borrow_mut() = RingConsts::new(a1, a2, b);
        }
        f(&cell.borrow())
    })
}

/// `(2n+1)/(n+1)` and `n/(n+1)`, the Legendre recursion's coefficients
/// (no division per step).
const LEG_A: [f64; LMAX + 3] = leg_coef(true);
const LEG_B: [f64; LMAX + 3] = leg_coef(false);

const fn leg_coef(a: bool) -> [f64; LMAX + 3] {
    let mut out = [0.0; LMAX + 3];
    let mut n = 0;
    while n < LMAX + 3 {
        let nf = n as f64;
        out[n] = if a {
            (2.0 * nf + 1.0) / (nf + 1.0)
        } else {
            nf / (nf + 1.0)
        };
        n += 1;
    }
    out
}

fn ring_moments_uncached(a1: f64, a2: f64, b: f64) -> [f64; NMOM] {
    let rsrc = (a2 * a2 + b * b).sqrt();
    let beta = b / rsrc;
    let u = (a2 / rsrc) * (a2 / rsrc);
    let v = (a1 / rsrc) * (a1 / rsrc);
    // e_j = (u^{j+1} − v^{j+1})/(u − v), j = 0..LMAX/2
    let mut e = [0.0; LMAX / 2 + 1];
    e[0] = 1.0;
    let mut vj = 1.0;
    for j in 1..=LMAX / 2 {
        vj *= v;
        e[j] = u * e[j - 1] + vj;
    }
    let b2 = beta * beta;
    let mut out = [0.0; LMAX / 2 + 1];
    let mut bl = 1.0; // beta^l
    for l in (0..=LMAX).step_by(2) {
        // m_l = Σ_k c_{l,k} β^{l−2k}/(l−2k+1) · e_k/(k+1)
        let mut m = 0.0;
        let mut coef = 1.0;
        let mut bpow = bl;
        for k in 0..=l / 2 {
            let n = (l - 2 * k) as f64;
            m += coef * bpow / (n + 1.0) * e[k] / (k as f64 + 1.0);
            if 2 * k + 2 <= l {
                let kf = (k + 1) as f64;
                coef *= -(n * (n - 1.0)) / (4.0 * kf * kf);
                bpow /= b2;
            }
        }
        out[l / 2] = m;
        bl *= b2;
    }
    out
}

/// Multipole series of the ring (valid for `r` well outside the enclosing
/// sphere; used for `r > FAR_RATIO · r_src`), truncated by distance: the
/// orders whose size bound `|m_l| t^l (l + 2)²` (tail maximum of the actual
/// moments) stays above `TERM_TOL` of the leading one (13 at the series'
/// inner edge, fewer further out). One pass of the Legendre recursion with
/// precomputed coefficients; one division.
#[inline]
fn ring_multipole<T: Zr>(a1: f64, a2: f64, b: f64, rho: f64, z: T) -> Resp<T> {
    with_ring_consts(a1, a2, b, |k| ring_multipole_with(k, rho, z))
}

#[inline]
fn ring_multipole_with<T: Zr>(k: &RingConsts, rho: f64, z: T) -> Resp<T> {
    let r = z.hypot_of(rho);
    let inv_r = T::c(1.0) / r;
    let c = z * inv_r;
    let t = inv_r * k.rsrc;
    let t2 = t * t;
    // P_{2i}, P_{2i+1}, P'_{2i+1} at the start of step i
    let (mut p0, mut p1, mut dp1) = (T::c(1.0), c, T::c(1.0));
    let (mut sa, mut sb, mut sc) = (T::c(0.0), T::c(0.0), T::c(0.0));
    let mut tl = T::c(1.0); // t^l
    for i in 0..NMOM {
        if i > 0 && tl.v() * k.tail[i] < TERM_TOL {
            break;
        }
        let n = 2 * i + 1;
        // P_{l+2}, P'_{l+2}; the products grouped so that the recursion's
        // dependency chain is one multiply and one subtract per order
        let p2 = (c * LEG_A[n]) * p1 - p0 * LEG_B[n];
        let dp2 = c * dp1 + p1 * (n as f64 + 1.0);
        sa = sa + p2 * (tl * k.ma[i]);
        sb = sb + dp2 * (tl * k.mb[i]);
        sc = sc - dp1 * (tl * k.mc[i]);
        // P_{l+3}, P'_{l+3}
        let p3 = (c * LEG_A[n + 1]) * p2 - p1 * LEG_B[n + 1];
        dp1 = c * dp2 + p2 * (n as f64 + 2.0);
        p0 = p2;
        p1 = p3;
        tl = tl * t2;
    }
    let pref = inv_r * inv_r * inv_r * k.kvol;
    let a_ = pref * sa;
    let c_ = pref * sc;
    Resp {
        a: a_,
        br: pref * inv_r * rho * sb,
        c: c_,
        t: -a_ - c_ * 2.0,
    }
}

/// The full multipole series (all orders through `LMAX`, the original
/// division-based recursion): the reference of the fast path in the tests.
/// Multipole series of the ring (valid for `r` well outside the enclosing
/// sphere; used for `r > FAR_RATIO · r_src`).
#[cfg(test)]
fn ring_multipole_full<T: Zr>(a1: f64, a2: f64, b: f64, rho: f64, z: T) -> Resp<T> {
    let rsrc = (a2 * a2 + b * b).sqrt();
    let r = z.hypot_of(rho);
    let c = z / r;
    let s = T::c(rho) / r;
    let t = T::c(rsrc) / r;
    let moments = ring_moments_uncached(a1, a2, b);
    let kept = moments.len();
    let moments = &moments[..kept];
    // Legendre P_n, P'_n, n = 0..2 kept (at most LMAX + 2)
    let mut p = [T::c(0.0); LMAX + 3];
    let mut dp = [T::c(0.0); LMAX + 3];
    p[0] = T::c(1.0);
    p[1] = c;
    dp[1] = T::c(1.0);
    for n in 1..2 * kept {
        let nf = n as f64;
        p[n + 1] = (c * (2.0 * nf + 1.0) * p[n] - p[n - 1] * nf) / (nf + 1.0);
        dp[n + 1] = p[n] * (nf + 1.0) + c * dp[n];
    }
    let (mut sa, mut sb, mut sc) = (T::c(0.0), T::c(0.0), T::c(0.0));
    let mut tl = T::c(1.0); // t^l
    for (i, &m) in moments.iter().enumerate() {
        let l = 2 * i;
        let lf = l as f64;
        let w = tl * m;
        sa = sa + w * (lf + 1.0) * (lf + 2.0) * p[l + 2];
        sb = sb + w * (lf + 1.0) * dp[l + 2];
        sc = sc - w * dp[l + 1];
        tl = tl * (t * t);
    }
    let vol = PI * (a2 - a1) * (a2 + a1) * 2.0 * b;
    let pref = T::c(vol / (4.0 * PI)) / (r * r * r);
    let a_ = pref * sa;
    let c_ = pref * sc;
    Resp {
        a: a_,
        br: pref * s * sb,
        c: c_,
        t: -a_ - c_ * 2.0,
    }
}

/// Ring response (outer minus inner cylinder), no checks.
#[inline]
fn ring_resp<T: Zr>(a1: f64, a2: f64, b: f64, rho: f64, z: T) -> Resp<T> {
    let r2 = z * z + rho * rho;
    let far2 = FAR_RATIO * FAR_RATIO * (a2 * a2 + b * b);
    if r2.v() > far2 || !r2.v().is_finite() {
        return ring_multipole(a1, a2, b, rho, z);
    }
    let outer = cyl_resp(a2, b, rho, z);
    if a1 > 0.0 {
        outer.sub(cyl_resp(a1, b, rho, z))
    } else {
        outer
    }
}

#[inline]
fn rho_of(x: f64, y: f64) -> f64 {
    let r2 = x * x + y * y;
    if r2.is_finite() {
        r2.sqrt()
    } else {
        x.hypot(y)
    }
}

/// Ring field without any checks (outer-minus-inner, `µ0 H` convention
/// inside material, i.e. correct `B` everywhere outside material).
#[inline]
fn ring_field_unchecked(r: &Vector3<f64>, a1: f64, a2: f64, b: f64, j: &Vector3<f64>) -> Vector3<f64> {
    let rho = rho_of(r.x, r.y);
    ring_resp(a1, a2, b, rho, r.z).apply(r.x, r.y, rho, j)
}

fn check_vec(v: &Vector3<f64>, arg: &'static str, what: &'static str) -> Result<()> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(index) => Err(Error::NonFinite { arg, what, index }),
        None => Ok(()),
    }
}

fn check_ring(a1: f64, a2: f64, length: f64) -> Result<()> {
    if !(a2.is_finite() && a2 > 0.0) {
        return Err(Error::Invalid {
            arg: "outer_radius_mm",
            message: format!("must be finite and > 0, got {a2}"),
        });
    }
    if !(a1.is_finite() && a1 >= 0.0 && a1 < a2) {
        return Err(Error::Invalid {
            arg: "inner_radius_mm",
            message: format!("must be finite, >= 0 and < outer radius {a2}, got {a1}"),
        });
    }
    if !(length.is_finite() && length > 0.0) {
        return Err(Error::Invalid {
            arg: "length_mm",
            message: format!("must be finite and > 0, got {length}"),
        });
    }
    Ok(())
}

/// Whether `(ρ, z)` is in the material of the ring or on its surface.
#[inline]
fn in_material(a1: f64, a2: f64, b: f64, rho: f64, z: f64) -> bool {
    z.abs() <= b * (1.0 + SURFACE_RTOL) && rho <= a2 * (1.0 + SURFACE_RTOL) && rho >= a1 * (1.0 - SURFACE_RTOL)
}

/// The argument checks; `ρ` of the point.
#[inline]
fn checked(r: &Vector3<f64>, a1: f64, a2: f64, length: f64, j: &Vector3<f64>) -> Result<f64> {
    check_ring(a1, a2, length)?;
    check_vec(r, "r_mm", "position")?;
    check_vec(j, "polarization_uT", "polarization")?;
    let rho = rho_of(r.x, r.y);
    if in_material(a1, a2, 0.5 * length, rho, r.z) {
        return Err(Error::InsideMagnet {
            point_mm: [r.x, r.y, r.z],
        });
    }
    Ok(rho)
}

/// Field (µT) of a uniformly polarised solid cylinder (axis z, centred at the
/// origin), arbitrary polarisation `J` (µT). Axial part: Derby & Olbert,
/// Am. J. Phys. 78, 229 (2010); transverse part: Caciagli et al., JMMM 456,
/// 423 (2018) (in the form given in the module docs).
///
/// Errors: `InsideMagnet` inside or on the surface; `Invalid` / `NonFinite`
/// for bad arguments.
pub fn cylinder_field(
    r_mm: Vector3<f64>,
    radius_mm: f64,
    length_mm: f64,
    polarization_uT: Vector3<f64>,
) -> Result<Vector3<f64>> {
    ring_field(r_mm, 0.0, radius_mm, length_mm, polarization_uT)
}

/// Field (µT) of a uniformly polarised ring = outer cylinder minus inner
/// cylinder (`inner_radius_mm = 0` gives the solid cylinder). Points in the
/// material or on its surface give `InsideMagnet`; bore points are fine.
pub fn ring_field(
    r_mm: Vector3<f64>,
    inner_radius_mm: f64,
    outer_radius_mm: f64,
    length_mm: f64,
    polarization_uT: Vector3<f64>,
) -> Result<Vector3<f64>> {
    let (a1, a2, b) = (inner_radius_mm, outer_radius_mm, 0.5 * length_mm);
    let rho = checked(&r_mm, a1, a2, length_mm, &polarization_uT)?;
    Ok(ring_resp(a1, a2, b, rho, r_mm.z).apply(r_mm.x, r_mm.y, rho, &polarization_uT))
}

/// Whether `(inner_radius_mm, outer_radius_mm, length_mm)` is a ring (or,
/// with a zero bore, a cylinder) that [`ring_field`] accepts.
pub fn ring_geometry_ok(inner_radius_mm: f64, outer_radius_mm: f64, length_mm: f64) -> bool {
    check_ring(inner_radius_mm, outer_radius_mm, length_mm).is_ok()
}

/// [`ring_field`] for a geometry known to be valid ([`ring_geometry_ok`]) and a
/// finite polarisation: the per-point checks only (a non-finite point, or one in
/// the material or on its surface, gives `None`), for batches of points.
#[inline]
pub fn ring_field_valid(
    r_mm: &Vector3<f64>,
    inner_radius_mm: f64,
    outer_radius_mm: f64,
    length_mm: f64,
    polarization_uT: &Vector3<f64>,
) -> Option<Vector3<f64>> {
    debug_assert!(ring_geometry_ok(inner_radius_mm, outer_radius_mm, length_mm));
    if !(r_mm.x.is_finite() && r_mm.y.is_finite() && r_mm.z.is_finite()) {
        return None;
    }
    let (a1, a2, b) = (inner_radius_mm, outer_radius_mm, 0.5 * length_mm);
    let rho = rho_of(r_mm.x, r_mm.y);
    if in_material(a1, a2, b, rho, r_mm.z) {
        return None;
    }
    Some(ring_resp(a1, a2, b, rho, r_mm.z).apply(r_mm.x, r_mm.y, rho, polarization_uT))
}

/// Raw fourth-order central-difference gradient `G[i][j] = ∂B_i/∂r_j`
/// (not projected), with the step of the module docs.
fn raw_gradient(r: &Vector3<f64>, a1: f64, a2: f64, b: f64, j: &Vector3<f64>) -> Matrix3<f64> {
    let rho = rho_of(r.x, r.y);
    let dr = (a1 - rho).max(rho - a2).max(0.0);
    let dz = (r.z.abs() - b).max(0.0);
    let d = dr.hypot(dz);
    let h = GRAD_STEP * d;
    let mut g = Matrix3::zeros();
    for col in 0..3 {
        let mut e = Vector3::zeros();
        e[col] = h;
        let f = |s: f64| ring_field_unchecked(&(r + e * s), a1, a2, b, j);
        let d1 = f(1.0) - f(-1.0);
        let d2 = f(2.0) - f(-2.0);
        g.set_column(col, &((d1 * 8.0 - d2) / (12.0 * h)));
    }
    g
}

/// Field and gradient from one forward-mode pass in `z` ([`Dz`]): the
/// response functions and their `z`-derivatives, the `ρ`-derivatives from
/// the potential (module docs, "Gradient"). `None` within `1e−12 a2` of the
/// axis (the `1/ρ` terms) and where it is not finite (`r³` overflowing): the
/// finite difference is used there.
fn analytic_field_and_gradient(
    r: &Vector3<f64>,
    a1: f64,
    a2: f64,
    b: f64,
    j: &Vector3<f64>,
) -> Option<(Vector3<f64>, Matrix3<f64>)> {
    let rho = rho_of(r.x, r.y);
    if !(rho > 1e-12 * a2 && rho.is_finite() && r.z.is_finite()) {
        return None;
    }
    let q = ring_resp(a1, a2, b, rho, Dz { v: r.z, d: 1.0 });
    let field = q.value().apply(r.x, r.y, rho, j);
    let (bv, tv) = (q.br.v, q.t.v);
    let (az, bz, cz, tz) = (q.a.d, q.br.d, q.c.d, q.t.d);
    let inv = 1.0 / rho;
    // ∂/∂ρ: axial potential (Bρ, A) = −∇φ, transverse ψ = g(ρ, z) cos ϕ with
    // C = −g/ρ, C + T = −g_ρ, Bρ = −g_z; both harmonic
    let a_r = bz;
    let b_r = -az - bv * inv;
    let c_r = tv * inv;
    let t_r = -2.0 * tv * inv - bz;
    let (ux, uy) = (r.x * inv, r.y * inv);
    let drho = [ux, uy, 0.0];
    let dux = [uy * uy * inv, -ux * uy * inv, 0.0];
    let duy = [-ux * uy * inv, ux * ux * inv, 0.0];
    let jr = j.x * ux + j.y * uy;
    let p = tv * jr + bv * j.z;
    let mut g = Matrix3::zeros();
    for k in 0..3 {
        let d = |fr: f64, fz: f64| if k == 2 { fz } else { fr * drho[k] };
        let (ak, bk, ck, tk) = (d(a_r, az), d(b_r, bz), d(c_r, cz), d(t_r, tz));
        let djr = j.x * dux[k] + j.y * duy[k];
        let dp = tk * jr + tv * djr + bk * j.z;
        g[(0, k)] = ck * j.x + dp * ux + p * dux[k];
        g[(1, k)] = ck * j.y + dp * uy + p * duy[k];
        g[(2, k)] = bk * jr + bv * djr + ak * j.z;
    }
    // at extreme distances (r³ overflowing) the derivative's 0·∞ is NaN: the difference then
    g.iter().all(|v| v.is_finite()).then_some((field, g))
}

/// Field (µT) and its gradient `G[i][j] = ∂B_i/∂r_j` (µT/mm) of a ring (see
/// [`ring_field`]). The gradient is analytic (module docs, "Gradient": one
/// forward-mode pass in `z`, about the cost of two field evaluations), the
/// fourth-order central difference within `1e−12 a2` of the axis; projected
/// onto symmetric traceless matrices.
pub fn ring_field_and_gradient(
    r_mm: Vector3<f64>,
    inner_radius_mm: f64,
    outer_radius_mm: f64,
    length_mm: f64,
    polarization_uT: Vector3<f64>,
) -> Result<(Vector3<f64>, Matrix3<f64>)> {
    checked(&r_mm, inner_radius_mm, outer_radius_mm, length_mm, &polarization_uT)?;
    let (a1, a2, b) = (inner_radius_mm, outer_radius_mm, 0.5 * length_mm);
    let (field, g) = match analytic_field_and_gradient(&r_mm, a1, a2, b, &polarization_uT) {
        Some(fg) => fg,
        None => (
            ring_field_unchecked(&r_mm, a1, a2, b, &polarization_uT),
            raw_gradient(&r_mm, a1, a2, b, &polarization_uT),
        ),
    };
    let mut g = (g + g.transpose()) * 0.5;
    let tr = g.trace() / 3.0;
    for i in 0..3 {
        g[(i, i)] -= tr;
    }
    Ok((field, g))
}

/// Field (µT) of a uniformly polarised sphere of radius `radius_mm` centred
/// at the origin: outside exactly the dipole `k (3 (k̂·r̂) r̂ − k̂)/r³` with
/// `k = J V/(4π) = J R³/3`. Inside or on the surface: `InsideMagnet`.
pub fn sphere_field(r_mm: Vector3<f64>, radius_mm: f64, polarization_uT: Vector3<f64>) -> Result<Vector3<f64>> {
    if !(radius_mm.is_finite() && radius_mm > 0.0) {
        return Err(Error::Invalid {
            arg: "radius_mm",
            message: format!("must be finite and > 0, got {radius_mm}"),
        });
    }
    check_vec(&r_mm, "r_mm", "position")?;
    check_vec(&polarization_uT, "polarization_uT", "polarization")?;
    let r = r_mm.norm();
    if r <= radius_mm * (1.0 + SURFACE_RTOL) {
        return Err(Error::InsideMagnet {
            point_mm: [r_mm.x, r_mm.y, r_mm.z],
        });
    }
    let k = polarization_uT * (radius_mm * radius_mm * radius_mm / 3.0);
    let n = r_mm / r;
    Ok((n * (3.0 * k.dot(&n)) - k) / (r * r * r))
}

/// Dipole + octupole model of an axially polarised ring / cylinder (axis z):
/// `B = k (3 (ẑ·r̂) r̂ − ẑ)/r³ + k q (x P4'(c)/r⁶, y P4'(c)/r⁶, 4 P4(c)/r⁵)`,
/// i.e. `−k q ∇[P3(cos θ)/r⁴]` for the l = 3 zonal term, with
/// `k = J V/(4π)` (µT·mm³), `q = [L² − 3(a1² + a2²)]/4` (mm²), `c = z/r`,
/// `P4 = (35c⁴ − 30c² + 3)/8`, `P4' = (35c³ − 15c)/2`. On the axis
/// `B_z = 2k/|z|³ + 4kq/|z|⁵`. `polarization_uT` is the scalar axial `J`.
/// Non-finite at the origin.
pub fn octupole_field(
    r_mm: Vector3<f64>,
    inner_radius_mm: f64,
    outer_radius_mm: f64,
    length_mm: f64,
    polarization_uT: f64,
) -> Vector3<f64> {
    let (a1, a2, l) = (inner_radius_mm, outer_radius_mm, length_mm);
    let k = polarization_uT * ring_volume_mm3(a1, a2, l) / (4.0 * PI);
    let q = (l * l - 3.0 * (a1 * a1 + a2 * a2)) / 4.0;
    let r = r_mm.norm();
    let n = r_mm / r;
    let c = n.z;
    let r3 = r * r * r;
    let dip = (n * (3.0 * c) - Vector3::z()) * (k / r3);
    let c2 = c * c;
    let p4 = (35.0 * c2 * c2 - 30.0 * c2 + 3.0) / 8.0;
    let dp4 = (35.0 * c2 * c - 15.0 * c) / 2.0;
    let kq = k * q / (r3 * r * r);
    let oct = Vector3::new(n.x * dp4, n.y * dp4, 4.0 * p4) * kq;
    dip + oct
}

/// Ring volume `π (a2² − a1²) L` in mm³.
pub fn ring_volume_mm3(inner_radius_mm: f64, outer_radius_mm: f64, length_mm: f64) -> f64 {
    PI * (outer_radius_mm - inner_radius_mm) * (outer_radius_mm + inner_radius_mm) * length_mm
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn rel(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
        (a - b).norm() / b.norm()
    }

    fn dipole(r: &Vector3<f64>, k: &Vector3<f64>) -> Vector3<f64> {
        let rn = r.norm();
        let n = r / rn;
        (n * (3.0 * k.dot(&n)) - k) / (rn * rn * rn)
    }

    /// Geometries (a1, a2, L): solid and rings, squat and long.
    const GEOMS: [(f64, f64, f64); 5] = [
        (0.0, 4.0, 10.0),
        (0.0, 5.0, 2.0),
        (2.0, 5.0, 3.0),
        (1.0, 3.0, 12.0),
        (0.0, 1.5, 1.5),
    ];

    /// Stable `g(z + b) − g(z − b)`, `g(ζ) = ζ/√(ζ² + a²)`.
    fn on_axis_diff(a: f64, b: f64, z: f64) -> f64 {
        let (z1, z2) = (z + b, z - b);
        let (s1, s2) = ((z1 * z1 + a * a).sqrt(), (z2 * z2 + a * a).sqrt());
        if z1 * z2 > 0.0 {
            4.0 * a * a * b * z / (s1 * s2 * (z1 * s2 + z2 * s1))
        } else {
            z1 / s1 - z2 / s2
        }
    }

    // ---------- cel ----------

    fn agm_k_e(k: f64) -> (f64, f64) {
        // K, E by the arithmetic-geometric mean (independent of Bulirsch).
        let (mut a, mut g) = (1.0f64, (1.0 - k * k).sqrt());
        let mut c = k;
        let mut sum = 0.5 * c * c;
        let mut pow = 0.5;
        for _ in 0..40 {
            let an = 0.5 * (a + g);
            c = 0.5 * (a - g);
            g = (a * g).sqrt();
            a = an;
            pow *= 2.0;
            sum += pow * c * c;
        }
        let kk = PI / (2.0 * a);
        (kk, kk * (1.0 - sum))
    }

    #[test]
    fn cel_matches_agm_and_quadrature() {
        for &k in &[0.0, 0.1, 0.5, 0.9, 0.99, 0.999999] {
            let kc = (1.0f64 - k * k).sqrt();
            let (kk, ee) = agm_k_e(k);
            assert!((cel(kc, 1.0, 1.0, 1.0) - kk).abs() < 1e-14 * kk, "K({k})");
            assert!((cel(kc, 1.0, 1.0, kc * kc) - ee).abs() < 1e-14 * ee, "E({k})");
        }
        // Π-type and general (c, s) against Gauss–Legendre on [0, π/2].
        let (x, w) = gauss_legendre(64);
        for &(kc, p, c, s) in &[
            (0.3, 0.2, 1.0, -0.5),
            (0.7, 2.5, 0.3, 1.0),
            (0.5, 0.04, 1.0, 0.2),
            (0.9, 1.0, 1.0, -1.0),
        ] {
            let mut q = 0.0;
            for i in 0..x.len() {
                // 4 panels
                for pnl in 0..4 {
                    let lo = pnl as f64 * PI / 8.0;
                    let phi = lo + (x[i] + 1.0) * PI / 16.0;
                    let (sn, cs) = phi.sin_cos();
                    let (s2, c2) = (sn * sn, cs * cs);
                    q += w[i] * PI / 16.0 * (c * c2 + s * s2) / ((c2 + p * s2) * (c2 + kc * kc * s2).sqrt());
                }
            }
            let v = cel(kc, p, c, s);
            assert!((v - q).abs() < 1e-13 * q.abs().max(1e-3), "{v} vs {q}");
        }
        // fused version equals the scalar one
        for &(kc, g) in &[(0.3, 0.5), (0.01, -0.7), (0.999, 0.99), (0.6, 0.0)] {
            let f = cel_fused(kc, kc - 1.0, g);
            let e = [
                cel(kc, 1.0, 1.0, -1.0),
                cel(kc, 1.0, 0.0, 1.0),
                cel(kc, g * g, 1.0, g),
                cel(kc, g * g, 0.0, g * g),
            ];
            for i in 0..4 {
                assert!((f[i] - e[i]).abs() < 1e-14 * e[i].abs().max(1.0), "{i}");
            }
        }
        assert!(cel(0.0, 1.0, 1.0, 1.0).is_nan());
    }

    // ---------- 1. on-axis closed form ----------

    #[test]
    fn on_axis_closed_form() {
        let jz = 1.35e6;
        for &(a1, a2, l) in &GEOMS {
            let b = 0.5 * l;
            let mut zs: Vec<f64> = vec![
                b * (1.0 + 1e-9),
                b + 1e-3,
                b + 0.1,
                b + 1.0,
                2.0 * b + a2,
                10.0 * (a2 + b),
                1000.0 * a2,
                1e5 * a2,
            ];
            if a1 > 0.0 {
                zs.extend([0.0, 0.3 * b, b * (1.0 - 1e-9), b]); // bore
            }
            for &z0 in &zs {
                for z in [z0, -z0] {
                    let exact =
                        0.5 * jz * (on_axis_diff(a2, b, z) - if a1 > 0.0 { on_axis_diff(a1, b, z) } else { 0.0 });
                    let bf = ring_field(Vector3::new(0.0, 0.0, z), a1, a2, l, Vector3::z() * jz).unwrap();
                    assert!(
                        (bf.z - exact).abs() <= 1e-12 * exact.abs(),
                        "geom {:?} z {z}: {} vs {exact}",
                        (a1, a2, l),
                        bf.z
                    );
                    assert!(bf.x == 0.0 && bf.y == 0.0);
                    // transverse J on the axis: B = C J with C = −(1/4) Σ ± g
                    let bt = ring_field(Vector3::new(0.0, 0.0, z), a1, a2, l, Vector3::x() * jz).unwrap();
                    let ex_t = -0.5 * exact;
                    assert!((bt.x - ex_t).abs() <= 1e-12 * ex_t.abs(), "transverse z {z}");
                    assert!(bt.y.abs() <= 1e-12 * ex_t.abs() && bt.z.abs() <= 1e-12 * ex_t.abs());
                }
            }
        }
    }

    // ---------- 2. far field → dipole with relative error ∝ r⁻² ----------

    #[test]
    fn far_field_tends_to_dipole() {
        let dirs = [
            Vector3::new(0.3, 0.2, 1.0),
            Vector3::new(1.0, -0.4, 0.1),
            Vector3::new(-0.5, 0.8, -0.6),
            Vector3::new(0.0, 0.0, 1.0),
            Vector3::new(1.0, 0.0, 0.0),
        ];
        let pols = [
            Vector3::new(0.0, 0.0, 1.2e6),
            Vector3::new(1.2e6, 0.0, 0.0),
            Vector3::new(0.0, 0.9e6, 0.0),
        ];
        for &(a1, a2, l) in &GEOMS[..4] {
            let v = ring_volume_mm3(a1, a2, l);
            let size = (a2 * a2 + 0.25 * l * l).sqrt();
            for d in &dirs {
                let n = d.normalize();
                for jv in &pols {
                    let k = jv * (v / (4.0 * PI));
                    let err = |r: f64| {
                        let p = n * r;
                        rel(&ring_field(p, a1, a2, l, *jv).unwrap(), &dipole(&p, &k))
                    };
                    let (e1, e2) = (err(10.0 * size), err(40.0 * size));
                    let ratio = e1 / e2;
                    assert!(ratio > 14.0 && ratio < 18.5, "{:?} {d:?} {jv:?}: {ratio}", (a1, a2, l));
                    // at r = 1000 R the error still follows r⁻² (no cancellation)
                    let (e3, e4) = (err(250.0 * a2), err(1000.0 * a2));
                    let ratio = e3 / e4;
                    assert!((ratio - 16.0).abs() < 0.05, "1000R: {ratio}");
                    assert!(e4 < 1e-5);
                }
            }
        }
    }

    // ---------- closed form vs multipole series at the switch ----------

    #[test]
    fn direct_matches_multipole_near_switch() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for &(a1, a2, l) in &GEOMS {
            let b = 0.5 * l;
            let rs = (a2 * a2 + b * b).sqrt();
            for _ in 0..50 {
                let n = Vector3::new(
                    rng.gen_range(-1.0..1.0),
                    rng.gen_range(-1.0..1.0),
                    rng.gen_range(-1.0..1.0),
                )
                .normalize();
                let r = rs * rng.gen_range(5.0..9.0);
                let p = n * r;
                let rho = p.x.hypot(p.y);
                let mut d = cyl_resp(a2, b, rho, p.z);
                if a1 > 0.0 {
                    d = d.sub(cyl_resp(a1, b, rho, p.z));
                }
                let m = ring_multipole(a1, a2, b, rho, p.z);
                let scale = d.a.abs().max(d.c.abs()).max(d.br.abs());
                for (x, y) in [(d.a, m.a), (d.br, m.br), (d.c, m.c), (d.t, m.t)] {
                    assert!((x - y).abs() < 1e-11 * scale, "{x} vs {y} at r/rs {}", r / rs);
                }
            }
        }
    }

    #[test]
    fn axis_series_matches_closed_form_at_switch() {
        for &(a, b) in &[(4.0, 5.0), (5.0, 1.0), (1.0, 6.0), (3.0, 0.05)] {
            let rho = AXIS_SERIES * a;
            for &z in &[
                0.0,
                0.5 * b,
                0.999 * b,
                b,
                1.001 * b,
                b + 0.1 * a,
                2.0 * b + 3.0 * a,
                -(b + a),
            ] {
                let ins = if z.abs() < b { 1.0 } else { 0.0 };
                let s = cyl_series(a, b, rho, z, ins);
                let d = cyl_direct(a, b, rho, z, ins);
                let scale = s.a.abs().max(s.c.abs());
                assert!((s.a - d.a).abs() < 5e-13 * scale, "A {:?} {:?}", s, d);
                assert!((s.c - d.c).abs() < 1e-12 * scale, "C {:?} {:?}", s, d);
                assert!((s.t - d.t).abs() < 2e-12 * scale, "T {:?} {:?}", s, d);

                assert!(
                    (s.br - d.br).abs() < 1e-12 * s.br.abs().max(1e-3 * scale),
                    "Br {:?} {:?}",
                    s,
                    d
                );
            }
        }
    }

    // ---------- 3. div B = 0, curl B = 0 ----------

    fn random_outside(rng: &mut ChaCha8Rng, a1: f64, a2: f64, l: f64, margin: f64) -> Vector3<f64> {
        let b = 0.5 * l;
        loop {
            let ext = 2.0 * (a2 + b);
            let p = Vector3::new(
                rng.gen_range(-ext..ext),
                rng.gen_range(-ext..ext),
                rng.gen_range(-ext..ext),
            );
            let rho = p.x.hypot(p.y);
            let dr = (a1 - rho).max(rho - a2).max(0.0);
            let dz = (p.z.abs() - b).max(0.0);
            if dr.hypot(dz) > margin {
                return p;
            }
        }
    }

    #[test]
    fn divergence_and_curl_vanish() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let pols = [
            Vector3::new(0.0, 0.0, 1e6),
            Vector3::new(1e6, 0.0, 0.0),
            Vector3::new(0.4e6, -0.7e6, 0.5e6),
        ];
        for &(a1, a2, l) in &GEOMS {
            for _ in 0..40 {
                let p = random_outside(&mut rng, a1, a2, l, 0.01 * a2);
                for jv in &pols {
                    // 4th-order central differences, step 1e-3 × distance
                    let rho = p.x.hypot(p.y);
                    let b = 0.5 * l;
                    let d = (a1 - rho).max(rho - a2).max(0.0).hypot((p.z.abs() - b).max(0.0));
                    let h = 1e-3 * d;
                    let mut g = Matrix3::zeros();
                    for c in 0..3 {
                        let mut e = Vector3::zeros();
                        e[c] = h;
                        let f = |s: f64| ring_field(p + e * s, a1, a2, l, *jv).unwrap();
                        let d = (f(1.0) - f(-1.0)) * 8.0 - (f(2.0) - f(-2.0));
                        g.set_column(c, &(d / (12.0 * h)));
                    }
                    let scale = g.norm();
                    assert!(g.trace().abs() < 1e-8 * scale, "div at {p:?}: {}", g.trace() / scale);
                    let asym = (g - g.transpose()).norm();
                    assert!(asym < 1e-8 * scale, "curl at {p:?}: {}", asym / scale);
                }
            }
        }
    }

    // ---------- 4. symmetries and linearity ----------

    #[test]
    fn symmetries_and_linearity() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for &(a1, a2, l) in &GEOMS {
            for _ in 0..30 {
                let p = random_outside(&mut rng, a1, a2, l, 1e-3);
                let pm = Vector3::new(p.x, p.y, -p.z);
                let f = |r: Vector3<f64>, j: Vector3<f64>| ring_field(r, a1, a2, l, j).unwrap();
                // axial J: B_z even, B_x, B_y odd under z → −z
                let jz = Vector3::z() * 1e6;
                let (b1, b2) = (f(p, jz), f(pm, jz));
                let s = b1.norm();
                assert!((b1.z - b2.z).abs() < 1e-13 * s);
                assert!((b1.x + b2.x).abs() < 1e-13 * s && (b1.y + b2.y).abs() < 1e-13 * s);
                // transverse J: B_x, B_y even, B_z odd
                let jx = Vector3::x() * 1e6;
                let (b1, b2) = (f(p, jx), f(pm, jx));
                let s = b1.norm();
                assert!((b1.x - b2.x).abs() < 1e-13 * s && (b1.y - b2.y).abs() < 1e-13 * s);
                assert!((b1.z + b2.z).abs() < 1e-13 * s);
                // rotation about z rotates the field
                let ang = rng.gen_range(0.0..2.0 * PI);
                let rot = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), ang);
                let jt = Vector3::new(0.8e6, -0.3e6, 0.2e6);
                let br = f(rot * p, rot * jt);
                let expect = rot * f(p, jt);
                assert!(rel(&br, &expect) < 1e-12, "rotation {}", rel(&br, &expect));
                // linearity
                let j1 = Vector3::new(0.3e6, 0.1e6, -0.5e6);
                let j2 = Vector3::new(-0.2e6, 0.7e6, 0.4e6);
                let lin = f(p, j1 * 2.0 + j2 * -3.0);
                let sum = f(p, j1) * 2.0 + f(p, j2) * -3.0;
                assert!(rel(&lin, &sum) < 1e-13);
            }
        }
    }

    // ---------- 5. brute-force surface-charge quadrature ----------

    fn gauss_legendre(n: usize) -> (Vec<f64>, Vec<f64>) {
        let mut x = vec![0.0; n];
        let mut w = vec![0.0; n];
        for i in 0..n {
            let mut t = (PI * (i as f64 + 0.75) / (n as f64 + 0.5)).cos();
            for _ in 0..100 {
                let (mut p0, mut p1) = (1.0, t);
                for k in 2..=n {
                    let kf = k as f64;
                    let p2 = ((2.0 * kf - 1.0) * t * p1 - (kf - 1.0) * p0) / kf;
                    p0 = p1;
                    p1 = p2;
                }
                let dp = n as f64 * (t * p1 - p0) / (t * t - 1.0);
                let dt = p1 / dp;
                t -= dt;
                if dt.abs() < 1e-16 {
                    let (mut p0, mut p1) = (1.0, t);
                    for k in 2..=n {
                        let kf = k as f64;
                        let p2 = ((2.0 * kf - 1.0) * t * p1 - (kf - 1.0) * p0) / kf;
                        p0 = p1;
                        p1 = p2;
                    }
                    let dp = n as f64 * (t * p1 - p0) / (t * t - 1.0);
                    w[i] = 2.0 / ((1.0 - t * t) * dp * dp);
                    break;
                }
            }
            x[i] = t;
        }
        (x, w)
    }

    /// B = (1/4π) ∮ σ (r − r')/|r − r'|³ dA', σ = J·n: composite Gauss–Legendre
    /// in ρ' and z', trapezoid (spectral for periodic integrands) in φ'.
    fn brute_force(r: &Vector3<f64>, a1: f64, a2: f64, l: f64, j: &Vector3<f64>) -> Vector3<f64> {
        let b = 0.5 * l;
        let (gx, gw) = gauss_legendre(20);
        let nphi = 720;
        let panels = 12;
        let kernel = |src: Vector3<f64>| {
            let d = r - src;
            let n = d.norm();
            d / (n * n * n)
        };
        let mut acc = Vector3::zeros();
        let dphi = 2.0 * PI / nphi as f64;
        let trig: Vec<(f64, f64)> = (0..nphi).map(|i| (i as f64 * dphi).sin_cos()).collect();
        let nodes = |lo: f64, hi: f64| {
            let mut v = Vec::new();
            let h = (hi - lo) / panels as f64;
            for p in 0..panels {
                for i in 0..gx.len() {
                    v.push((lo + h * (p as f64 + 0.5 * (gx[i] + 1.0)), 0.5 * h * gw[i]));
                }
            }
            v
        };
        // faces z = ±b, σ = ±J_z
        if j.z != 0.0 {
            for (rp, wr) in nodes(a1, a2) {
                for &(sn, cs) in &trig {
                    let w = wr * rp * dphi;
                    acc += (kernel(Vector3::new(rp * cs, rp * sn, b)) - kernel(Vector3::new(rp * cs, rp * sn, -b)))
                        * (j.z * w);
                }
            }
        }
        // mantles, σ = ±(J_x cos φ + J_y sin φ)
        for (rad, sign) in [(a2, 1.0), (a1, -1.0)] {
            if rad == 0.0 {
                continue;
            }
            for (zp, wz) in nodes(-b, b) {
                for &(sn, cs) in &trig {
                    let sigma = sign * (j.x * cs + j.y * sn);
                    acc += kernel(Vector3::new(rad * cs, rad * sn, zp)) * (sigma * wz * rad * dphi);
                }
            }
        }
        acc / (4.0 * PI)
    }

    #[test]
    fn matches_brute_force_surface_charges() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let pols = [
            Vector3::new(0.0, 0.0, 1e6),
            Vector3::new(1e6, 0.0, 0.0),
            Vector3::new(0.3e6, -0.6e6, 0.7e6),
        ];
        for &(a1, a2, l) in &GEOMS[..4] {
            let mut pts: Vec<Vector3<f64>> = (0..8)
                .map(|_| random_outside(&mut rng, a1, a2, l, 0.35 * a2.min(0.5 * l)))
                .collect();
            pts.push(Vector3::new(0.0, 0.0, 0.5 * l + 0.5 * a2)); // on the axis
            pts.push(Vector3::new(1e-4 * a2, 0.0, -0.5 * l - 0.5 * a2)); // near the axis
            if a1 > 0.0 {
                pts.push(Vector3::new(0.0, 0.0, 0.0)); // bore centre
                pts.push(Vector3::new(0.3 * a1, -0.2 * a1, 0.3 * l)); // bore
            }
            for p in &pts {
                for jv in &pols {
                    let exact = ring_field(*p, a1, a2, l, *jv).unwrap();
                    let bf = brute_force(p, a1, a2, l, jv);
                    let e = rel(&exact, &bf);
                    assert!(e < 1e-6, "{:?} at {p:?}, J {jv:?}: rel err {e}", (a1, a2, l));
                }
            }
        }
    }

    // ---------- 6. octupole model ----------

    #[test]
    fn octupole_model() {
        // q = 0 at L/D = √3/2 → the octupole field is the pure dipole
        let a = 2.0;
        let l = 3.0f64.sqrt() * a;
        let p = Vector3::new(3.0, -4.0, 20.0);
        let k = 1e6 * ring_volume_mm3(0.0, a, l) / (4.0 * PI);
        let o = octupole_field(p, 0.0, a, l, 1e6);
        assert!(rel(&o, &dipole(&p, &(Vector3::z() * k))) < 1e-15);
        // with q = 0 the exact dipole error falls as r⁻⁴ along the axis
        let dip_err = |z: f64| {
            let pz = Vector3::new(0.0, 0.0, z);
            let e = ring_field(pz, 0.0, a, l, Vector3::z() * 1e6).unwrap();
            rel(&e, &dipole(&pz, &(Vector3::z() * k)))
        };
        let ratio = dip_err(20.0 * a) / dip_err(40.0 * a);
        assert!((ratio - 16.0).abs() < 0.5, "q = 0 ratio {ratio}");

        for &(a1, a2, l) in &GEOMS[..4] {
            let kk = 1e6 * ring_volume_mm3(a1, a2, l) / (4.0 * PI);
            let size = (a2 * a2 + 0.25 * l * l).sqrt();
            for d in [
                Vector3::z(),
                -Vector3::z(),
                Vector3::new(0.4, 0.3, 1.0),
                Vector3::new(1.0, 0.5, -0.2),
            ] {
                let n = d.normalize();
                let errs = |r: f64| {
                    let p = n * r;
                    let e = ring_field(p, a1, a2, l, Vector3::z() * 1e6).unwrap();
                    let o = octupole_field(p, a1, a2, l, 1e6);
                    (rel(&o, &e), rel(&dipole(&p, &(Vector3::z() * kk)), &e))
                };
                let (o1, d1) = errs(8.0 * size);
                let (o2, d2) = errs(16.0 * size);
                let (ro, rd) = (o1 / o2, d1 / d2);
                assert!(ro > 13.0 && ro < 20.0, "{:?} {d:?}: oct ratio {ro}", (a1, a2, l));
                assert!(rd > 3.0 && rd < 5.0, "dip ratio {rd}");
                assert!(o1 < d1);
            }
            // on-axis B_z = 2k/z³ + 4kq/z⁵ exactly as the two leading terms
            let q = (l * l - 3.0 * (a1 * a1 + a2 * a2)) / 4.0;
            let z = 50.0 * size;
            let oz = octupole_field(Vector3::new(0.0, 0.0, z), a1, a2, l, 1e6).z;
            let ex = 2.0 * kk / z.powi(3) + 4.0 * kk * q / z.powi(5);
            assert!((oz - ex).abs() < 1e-14 * ex);
        }
    }

    // ---------- 7. inside / bore ----------

    #[test]
    fn inside_points_rejected_bore_allowed() {
        let j = Vector3::new(0.2e6, 0.1e6, 1e6);
        let inside = |r: Result<Vector3<f64>>| matches!(r, Err(Error::InsideMagnet { .. }));
        // solid cylinder a = 3, L = 4
        for p in [
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(2.9, 0.0, 1.9),
            Vector3::new(3.0, 0.0, 0.0),  // mantle
            Vector3::new(0.0, 0.0, 2.0),  // face
            Vector3::new(0.0, 3.0, -2.0), // edge
            Vector3::new(1.0, 1.0, 2.0 * (1.0 + 1e-14)),
        ] {
            assert!(inside(cylinder_field(p, 3.0, 4.0, j)), "{p:?}");
        }
        assert!(cylinder_field(Vector3::new(0.0, 0.0, 2.0 * (1.0 + 1e-9)), 3.0, 4.0, j).is_ok());
        // ring a1 = 1, a2 = 3, L = 4
        for p in [
            Vector3::new(2.0, 0.0, 0.0),
            Vector3::new(0.0, -1.0, 0.5), // inner wall
            Vector3::new(1.0, 0.0, 2.0),  // inner edge
            Vector3::new(0.0, 2.5, -1.99),
        ] {
            assert!(inside(ring_field(p, 1.0, 3.0, 4.0, j)), "{p:?}");
            assert!(matches!(
                ring_field_and_gradient(p, 1.0, 3.0, 4.0, j),
                Err(Error::InsideMagnet { .. })
            ));
        }
        for p in [
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(0.5, 0.3, 1.0),
            Vector3::new(0.0, 0.0, 2.0), // bore opening plane
            Vector3::new(0.7, 0.0, -2.0),
            Vector3::new(1.0 - 1e-9, 0.0, 0.0),
        ] {
            let b = ring_field(p, 1.0, 3.0, 4.0, j).unwrap();
            assert!(b.iter().all(|x| x.is_finite()), "{p:?}");
            let (_, g) = ring_field_and_gradient(p, 1.0, 3.0, 4.0, j).unwrap();
            assert!(g.iter().all(|x| x.is_finite()));
        }
        // sphere
        assert!(inside(sphere_field(Vector3::new(0.0, 1.0, 0.0), 1.0, j)));
        let p = Vector3::new(0.5, 1.0, -2.0);
        let s = sphere_field(p, 1.0, j).unwrap();
        assert!(rel(&s, &dipole(&p, &(j / 3.0))) < 1e-15);
        // argument checks
        assert!(matches!(ring_field(p, 3.0, 2.0, 1.0, j), Err(Error::Invalid { .. })));
        assert!(matches!(
            cylinder_field(Vector3::new(f64::NAN, 0.0, 0.0), 1.0, 1.0, j),
            Err(Error::NonFinite { .. })
        ));
    }

    #[test]
    fn finite_everywhere_outside() {
        let j = Vector3::new(0.5e6, -0.4e6, 1e6);
        let (a1, a2, l) = (1.0, 3.0, 4.0);
        let b = 0.5 * l;
        let eps = [0.0, 1e-11, 1e-9, 1e-6, 1e-3, 0.1];
        let mut n = 0;
        for &e in &eps {
            for &(rho, z) in &[
                (a2 * (1.0 + 2e-12 + e), 0.0),
                (a2 * (1.0 + 2e-12 + e), b),
                (a2, b * (1.0 + 2e-12 + e)),
                (a1 * (1.0 - 2e-12 - e), b),
                (a1 * (1.0 - 2e-12 - e), 0.0),
                (a1, b * (1.0 + 2e-12 + e)),
                (0.0, b * (1.0 + 2e-12 + e)),
                (e, b),
                (e, 0.0),
                (e * a2, 1e3 * a2),
                (1e6 * a2, e),
                (e, 1e150),
                (1e200, 1e200),
            ] {
                for phi in [0.0, 1.0, 2.5] {
                    let p = Vector3::new(rho * f64::cos(phi), rho * f64::sin(phi), z);
                    for (i1, i2) in [(a1, a2), (0.0, a2)] {
                        if in_material(i1, i2, b, rho, z) {
                            continue;
                        }
                        let f = ring_field(p, i1, i2, l, j).unwrap();
                        assert!(f.iter().all(|x| x.is_finite()), "{p:?}");
                        let (_, g) = ring_field_and_gradient(p, i1, i2, l, j).unwrap();
                        assert!(g.iter().all(|x| x.is_finite()), "{p:?}");
                        n += 1;
                    }
                }
            }
        }
        assert!(n > 300);
    }

    // ---------- 8. gradient ----------

    #[test]
    fn gradient_accurate_symmetric_traceless() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let pols = [
            Vector3::new(0.0, 0.0, 1e6),
            Vector3::new(0.0, 1e6, 0.0),
            Vector3::new(0.6e6, 0.2e6, -0.5e6),
        ];
        for &(a1, a2, l) in &GEOMS {
            let b = 0.5 * l;
            let mut pts: Vec<Vector3<f64>> = (0..25)
                .map(|_| random_outside(&mut rng, a1, a2, l, 0.02 * a2))
                .collect();
            pts.push(Vector3::new(0.0, 0.0, b + 0.3 * a2));
            pts.push(Vector3::new(2e-3 * a2, 1e-3 * a2, -b - 0.3 * a2));
            pts.push(Vector3::new(50.0 * a2, 3.0, 7.0)); // multipole region
            if a1 > 0.0 {
                pts.push(Vector3::new(0.2 * a1, 0.0, 0.1 * b));
            }
            for p in &pts {
                for jv in &pols {
                    let (f, g) = ring_field_and_gradient(*p, a1, a2, l, *jv).unwrap();
                    assert_eq!(f, ring_field(*p, a1, a2, l, *jv).unwrap());
                    // independent 6th-order central difference, larger step
                    let rho = p.x.hypot(p.y);
                    let d = (a1 - rho).max(rho - a2).max(0.0).hypot((p.z.abs() - b).max(0.0));
                    let h = 5e-3 * d;
                    let mut refg = Matrix3::zeros();
                    for c in 0..3 {
                        let mut e = Vector3::zeros();
                        e[c] = h;
                        let fb = |s: f64| ring_field(p + e * s, a1, a2, l, *jv).unwrap();
                        let col = ((fb(1.0) - fb(-1.0)) * 45.0 - (fb(2.0) - fb(-2.0)) * 9.0 + (fb(3.0) - fb(-3.0)))
                            / (60.0 * h);
                        refg.set_column(c, &col);
                    }
                    let err = (g - refg).norm() / refg.norm();
                    assert!(err < 1e-7, "{:?} at {p:?}: {err}", (a1, a2, l));
                    assert!((g - g.transpose()).norm() == 0.0 && g.trace().abs() < 1e-14 * g.norm());
                    // the raw (unprojected) difference is already symmetric, traceless
                    let raw = raw_gradient(p, a1, a2, b, jv);
                    let s = raw.norm();
                    assert!((raw - raw.transpose()).norm() < 1e-8 * s);
                    assert!(raw.trace().abs() < 1e-8 * s);
                }
            }
        }
        // far away the gradient matches the dipole's analytic gradient
        let (a1, a2, l) = (1.0, 2.0, 3.0);
        let jv = Vector3::new(0.3e6, 0.0, 1e6);
        let k = jv * (ring_volume_mm3(a1, a2, l) / (4.0 * PI));
        let p = Vector3::new(3e3, -1e3, 2e3);
        let (_, g) = ring_field_and_gradient(p, a1, a2, l, jv).unwrap();
        let r = p.norm();
        let n = p / r;
        let kn = k.dot(&n);
        // ∂_j [3 (k·r) r_i / r⁵ − k_i / r³]
        let mut gd = Matrix3::zeros();
        for i in 0..3 {
            for jj in 0..3 {
                let dij = if i == jj { 1.0 } else { 0.0 };
                gd[(i, jj)] = 3.0 / r.powi(4) * (k[jj] * n[i] + kn * dij + k[i] * n[jj] - 5.0 * kn * n[i] * n[jj]);
            }
        }
        assert!((g - gd).norm() / gd.norm() < 1e-5);
    }

    #[test]
    fn analytic_gradient_matches_central_differences_in_every_region() {
        // the closed form (forward mode in z + the potential's relations) against an independent
        // 6th-order central difference of the field, and against the old 4th-order one; on the
        // axis-series, closed-form and multipole branches, in the bore, near every surface
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let pols = [
            Vector3::new(0.0, 0.0, 1e6),
            Vector3::new(1e6, 0.0, 0.0),
            Vector3::new(0.3e6, -0.7e6, 0.4e6),
        ];
        let mut used = 0;
        for &(a1, a2, l) in &GEOMS {
            let b = 0.5 * l;
            let mut pts: Vec<Vector3<f64>> = (0..40)
                .map(|_| random_outside(&mut rng, a1, a2, l, 0.05 * a2))
                .collect();
            pts.push(Vector3::new(1e-6 * a2, 0.0, b + 0.5 * a2)); // axis series, next to the axis
            pts.push(Vector3::new(0.05 * a2, 0.03 * a2, -b - 0.2 * a2)); // axis series
            pts.push(Vector3::new(a2 * 1.05, 0.0, 0.0)); // next to the outer wall
            pts.push(Vector3::new(0.0, a2 * 0.7, b * 1.05)); // next to the end face
            pts.push(Vector3::new(8.0 * a2, -5.0 * a2, 9.0 * b + 3.0)); // multipole
            if a1 > 0.0 {
                pts.push(Vector3::new(0.5 * a1, 0.2 * a1, 0.3 * b)); // in the bore
            }
            for p in &pts {
                for jv in &pols {
                    let (f, g_raw) = analytic_field_and_gradient(p, a1, a2, b, jv).expect("analytic path");
                    used += 1;
                    assert_eq!(f, ring_field(*p, a1, a2, l, *jv).unwrap(), "{p:?}");
                    let rho = p.x.hypot(p.y);
                    let d = (a1 - rho).max(rho - a2).max(0.0).hypot((p.z.abs() - b).max(0.0));
                    let h = 4e-3 * d;
                    let mut refg = Matrix3::zeros();
                    for c in 0..3 {
                        let mut e = Vector3::zeros();
                        e[c] = h;
                        let fb = |s: f64| ring_field(p + e * s, a1, a2, l, *jv).unwrap();
                        let col = ((fb(1.0) - fb(-1.0)) * 45.0 - (fb(2.0) - fb(-2.0)) * 9.0 + (fb(3.0) - fb(-3.0)))
                            / (60.0 * h);
                        refg.set_column(c, &col);
                    }
                    let err = (g_raw - refg).norm() / refg.norm();
                    assert!(err < 1e-7, "{:?} at {p:?} J {jv:?}: {err:e}", (a1, a2, l));
                    // unprojected, already symmetric and traceless to rounding
                    let s = g_raw.norm();
                    assert!((g_raw - g_raw.transpose()).norm() < 1e-10 * s, "{p:?}");
                    assert!(g_raw.trace().abs() < 1e-10 * s, "{p:?}");
                    let fd = raw_gradient(p, a1, a2, b, jv);
                    assert!((g_raw - fd).norm() < 1e-7 * s, "{p:?}");
                }
            }
        }
        assert!(used > 600);
        // on the axis itself the difference is used, and agrees with the limit next to it
        let (a1, a2, l) = (2.0, 5.0, 3.0);
        let jv = Vector3::new(0.2e6, 0.5e6, 1e6);
        let on = Vector3::new(0.0, 0.0, 4.0);
        assert!(analytic_field_and_gradient(&on, a1, a2, 0.5 * l, &jv).is_none());
        let (_, g0) = ring_field_and_gradient(on, a1, a2, l, jv).unwrap();
        let (_, g1) = ring_field_and_gradient(Vector3::new(1e-7, 0.0, 4.0), a1, a2, l, jv).unwrap();
        assert!((g0 - g1).norm() < 1e-6 * g0.norm());
    }

    // ---------- speed ----------

    #[test]
    #[ignore]
    fn timing_ring_field() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let (a1, a2, l) = (2.0, 5.0, 4.0);
        let pts: Vec<Vector3<f64>> = (0..10_000).map(|_| random_outside(&mut rng, a1, a2, l, 0.1)).collect();
        let j = Vector3::new(0.1e6, 0.2e6, 1.2e6);
        for (name, a1) in [("ring", a1), ("cylinder", 0.0)] {
            let mut acc = 0.0;
            let t0 = std::time::Instant::now();
            let reps = 50;
            for _ in 0..reps {
                for p in &pts {
                    if let Ok(b) = ring_field(*p, a1, a2, l, j) {
                        acc += b.x;
                    }
                }
            }
            let dt = t0.elapsed().as_secs_f64();
            let n = (reps * pts.len()) as f64;
            println!(
                "{name}: {:.3} M evals/s ({:.1} ns/eval) [{acc:e}]",
                n / dt / 1e6,
                dt / n * 1e9
            );
        }
    }

    /// The truncated far-field series (the fast path) against the full
    /// series through `LMAX` (the original division-based recursion, all
    /// orders): the field for a tilted `J` and its `z`-derivatives agree
    /// within 1e−10 relative over distances from just inside the switch
    /// radius to 10⁴ r_src and polar angles including the axis and the
    /// equator, for every test geometry and the paper rig's ring; and
    /// `ring_resp` switches to the series exactly beyond the switch radius.
    #[test]
    fn fast_far_series_matches_full_series() {
        let j = Vector3::new(0.3, -0.4, 1.0);
        let mut geoms = GEOMS.to_vec();
        geoms.push((5.0, 10.0, 10.0));
        let mut worst: f64 = 0.0;
        for &(a1, a2, l) in &geoms {
            let b = 0.5 * l;
            let rs = (a2 * a2 + b * b).sqrt();
            let mut ratios = vec![FAR_RATIO * (1.0 - 1e-9), FAR_RATIO, FAR_RATIO * (1.0 + 1e-12)];
            ratios.extend((0..=60).map(|i| FAR_RATIO * 10f64.powf(i as f64 / 20.0)));
            for &q in &ratios {
                for it in 0..=36 {
                    let th = PI * it as f64 / 36.0;
                    for phi in [0.0, 0.7, 2.5] {
                        let r = q * rs;
                        let (rho, z) = (r * th.sin().abs(), r * th.cos());
                        let (x, y) = (rho * f64::cos(phi), rho * f64::sin(phi));
                        let fast = ring_multipole(a1, a2, b, rho, z).apply(x, y, rho, &j);
                        let full = ring_multipole_full(a1, a2, b, rho, z).apply(x, y, rho, &j);
                        let e = rel(&fast, &full);
                        worst = worst.max(e);
                        assert!(e < 1e-10, "field {e:e} at r/rs {q} θ {th} ({a1}, {a2}, {l})");
                        let zd = Dz { v: z, d: 1.0 };
                        let (fd, gd) = (
                            ring_multipole(a1, a2, b, rho, zd),
                            ring_multipole_full(a1, a2, b, rho, zd),
                        );
                        let dv = |q: Resp<Dz>| Vector3::new(q.a.d, q.br.d, q.c.d);
                        let scale = dv(gd).norm().max(Vector3::new(gd.a.v, gd.br.v, gd.c.v).norm() / r);
                        let ed = (dv(fd) - dv(gd)).norm() / scale;
                        assert!(ed < 1e-10, "z-derivative {ed:e} at r/rs {q} θ {th} ({a1}, {a2}, {l})");
                        // the dispatch: the series exactly outside the switch radius
                        let via = ring_resp(a1, a2, b, rho, z).apply(x, y, rho, &j);
                        if z * z + rho * rho > FAR_RATIO * FAR_RATIO * (a2 * a2 + b * b) {
                            assert_eq!(via, fast);
                        }
                    }
                }
            }
        }
        println!("worst relative difference fast vs full series: {worst:e}");
    }

    /// Seconds since `wall` (the timings take the best of many short runs,
    /// which a loaded machine leaves about uninterrupted).
    fn thread_cpu_s(wall: std::time::Instant) -> f64 {
        wall.elapsed().as_secs_f64()
    }

    /// Best-of-40 time per sensor evaluation of the paper rig's batch path (5 x 5
    /// array at 40 mm pitch, 5/10/10 mm ring at 76-225 mm: the far series)
    /// and of the far series alone; run with
    /// `cargo test --release --lib timing_far_series -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn timing_far_series() {
        use crate::physics::fields::{Body, BodySource, Source};
        let wall = std::time::Instant::now();
        let sensors: Vec<Vector3<f64>> = (0..25)
            .map(|i| Vector3::new(-80.0 + 40.0 * (i % 5) as f64, -80.0 + 40.0 * (i / 5) as f64, 0.0))
            .collect();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let poses: Vec<(Vector3<f64>, Vector3<f64>)> = (0..800)
            .map(|_| {
                let p = Vector3::new(
                    rng.gen_range(-60.0..60.0),
                    rng.gen_range(-60.0..60.0),
                    rng.gen_range(70.0..130.0),
                );
                let u = Vector3::new(rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), 1.5).normalize();
                (p, u)
            })
            .collect();
        let src = BodySource::axial(Body::Ring {
            inner_radius_mm: 5.0,
            outer_radius_mm: 10.0,
            length_mm: 10.0,
        });
        let mut best = [f64::INFINITY; 2];
        let mut acc = 0.0;
        for _ in 0..40 {
            let t0 = thread_cpu_s(wall);
            for (p, u) in &poses {
                for s in &sensors {
                    acc += src.field(std::hint::black_box(&(s - p)), u, 2.5e8).x;
                }
            }
            best[0] = best[0].min(thread_cpu_s(wall) - t0);
            let t0 = thread_cpu_s(wall);
            for (p, _) in &poses {
                for s in &sensors {
                    let d = s - p;
                    let rho = d.x.hypot(d.y);
                    acc += ring_multipole(5.0, 10.0, 5.0, std::hint::black_box(rho), d.z).a;
                }
            }
            best[1] = best[1].min(thread_cpu_s(wall) - t0);
        }
        let n = (poses.len() * sensors.len()) as f64;
        println!(
            "batch path {:.1} ns/eval ({:.2} M/s), far series alone {:.1} ns [{acc:e}]",
            best[0] / n * 1e9,
            n / best[0] / 1e6,
            best[1] / n * 1e9
        );
    }
}
