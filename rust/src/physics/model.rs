//! The composed forward model: a [`ModelSpec`] (JSON: the rig's sensors, the
//! source, a list of effects `{"name": ..., "params": {...}}` of the
//! catalogue in [`super::terms`]) becomes a [`ForwardModel`], whose
//! [`ForwardModel::predict`] gives the readings of every sensor for every
//! reference pose and time.
//!
//! [`ForwardModel::new`] starts from the nominal model of the sensors and the
//! source ([`ModelBuilder`]) and lets every effect of the spec, in the spec's
//! order, validate and install itself ([`super::terms::Term`]); the model
//! holds one slot per kind of term, and evaluation applies the slots in this
//! fixed order, whatever the order of the spec:
//!
//! 1. `time_lag`: the reading at time `t` sees the pose at `t − lag_s`
//!    (interpolated along the frames: cubic Lagrange of the four frames about it, see
//!    [`crate::geometry::interpolate_pose`]);
//!    `sensor_time_skew`: reading `i` sees it at `t − lag_s + skew_s[i]`
//!    (each sensor of a sequentially read bus sampled at its own time). Both
//!    act along a sequence of frames ([`ForwardModel::predict`]); a single
//!    frame ([`ForwardModel::predict_frame`]) sees its own pose.
//! 2. `marker_offset`: the reference pose is of a marker at `offset_mm` in the
//!    magnet frame `R_mag` of FORMAT 1a, so the magnet centre is
//!    `p − R_mag offset`. `R_mag` is the frame's reference orientation where
//!    one is given (`orientations`, (T, 4) quaternions body -> reference, see
//!    [`ForwardModel::with_frame_orientations`]; kept aligned with the axis by
//!    [`crate::geometry::oriented_magnet_frame`]), else the shortest-arc frame
//!    [`crate::geometry::magnet_frame`] of the reference axis `u`.
//! 3. `array_pose`: the array frame against the reference frame,
//!    `x_array = R x_ref + t` with `R = exp([rotation_deg]ₓ)` (a rotation
//!    vector in degrees) and `t = translation_mm`; the body (axis and magnet
//!    frame) rotates with `R`: `R_body = R · R_mag` in array axes.
//! 4. Source at the true sensing points `s_i + delta_mm_i` (`sensor_position`):
//!    point dipole, or the exact/octupole field of the body
//!    (`finite_magnet_size`), strength times `moment_scale`, magnetisation
//!    `R_body Rot(axis, tilt_deg) e_z` (`magnetization_tilt`, `axis` in the
//!    magnet frame).
//! 5. `soft_iron_image`: a permeable half-space below the plane `z = plane_z_mm`
//!    adds the image magnet (Jackson's image pole `−κ q`,
//!    `κ = strength = (µr − 1)/(µr + 1)` ∈ [0, 1)): the body mirrored to
//!    `(x, y, 2 z_p − z)` with its magnetisation `m` imaged to
//!    `(−m_x, −m_y, m_z)` (for a body symmetric about its axis and midplane
//!    this is the body turned by π about the vertical, `diag(−1, −1, 1) R_body`)
//!    and strength `κ · k`. A vertical magnet's image is parallel to it (the
//!    normal field doubles at a steel surface, the tangential one cancels).
//!    `local_iron`: a small ferromagnetic object at `position_mm` with
//!    susceptibility-volume `χV = chi_volume_mm3` takes the induced moment
//!    `m = χV·1e-9·B/µ0` (A m², B in T), i.e. the dipole `k = χV/(4π) · B`
//!    (uT·mm³, B in uT), and adds its dipole field at every sensor. `B` is the
//!    field at the object: the magnet's (with its image) here, in the source
//!    part, and the ambient `background + gradient · x` in step 6 (the sum is
//!    FORMAT's formula; the object's own image is neglected).
//! 6. Environment: `background_field` plus `field_gradient · s_i`
//!    (traceless symmetric, uT/mm, about the array origin), plus the field of
//!    the `local_iron` moments induced by that ambient field.
//! 7. Response: `diag(gain_i) · matrix_i · Q_iᵀ · R_iᵀ · B` (`sensor_gain`,
//!    `sensor_misalignment`: the rows of `matrix_i` are the sensing axes;
//!    `R_i` the spec's `sensor_orientations`: every reading is in its
//!    sensor's own axes; `Q_i` a `sensor_orientation` term, the sensor
//!    mounted turned by `exp([rotation_deg]ₓ)` in its own axes, so that its
//!    actual orientation is `R_i Q_i`), plus `offset_uT_i` and `offset_drift`
//!    `rate_uT_per_s · (t − t_ref_s)`. Offsets, gains, misalignment, faults
//!    and saturation therefore live in sensor axes; the source, the image,
//!    the background and the gradient in array axes.
//! 8. `faulty_sensor`: one axis of one sensor `stuck` at `value_uT`, `dead`
//!    (reads 0), `sign_flip` (negated) or `swap` (exchanged with `with_axis`).
//! 9. `saturation`: readings clipped at `±range_uT` (on `sensors`, or all).
//!
//! Every continuous parameter enters smoothly, so the LM can fit it.
//!
//! **K magnets** (`more_magnets` in the spec, magnets 1..K-1; `source` is
//! magnet 0): every frame has K poses, consecutive (frame-major), and steps
//! 1-5 act on each magnet (its own body and strength, its image, its track
//! for the time lag and skew); their fields and the iron moments they induce
//! add, then steps 6-9 act once on the sum. The terms that describe one
//! magnet ([`MAGNET_DEPENDENT`]) and per-frame orientations are refused; the
//! single-frame functions ([`ForwardModel::source_frame`],
//! [`ForwardModel::predict_frame`]) place magnet 0 alone. K = 1 runs the
//! one-magnet code unchanged.

use std::sync::Arc;

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::fields::{dipole_field, Body, BodySource};
use super::terms::{invalid, Effect, FaultKind};
use crate::error::{Error, Result};
use crate::geometry::{interpolate_pose, magnet_frame, oriented_magnet_frame, PoseState};

/// Per-frame reference orientations of the magnet body (body -> reference
/// frame), `None` where unknown (the shortest-arc frame is used there).
pub type FrameOrientations = Arc<Vec<Option<UnitQuaternion<f64>>>>;

/// The source of a model spec.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SourceSpec {
    /// `"dipole"`, `"octupole"` or `"exact"`.
    pub model: String,
    /// Magnet shape: `"dipole"`, `"sphere"`, `"cylinder"`, `"ring"`.
    pub shape: String,
    #[serde(default)]
    pub inner_radius_mm: f64,
    #[serde(default)]
    pub outer_radius_mm: f64,
    #[serde(default)]
    pub length_mm: f64,
    /// Nominal dipole strength `k = µ0 m / 4π`, uT·mm³.
    pub strength_uT_mm3: f64,
}

/// A forward model as data (JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelSpec {
    /// Nominal sensor centres, mm.
    pub sensor_positions_mm: Vec<[f64; 3]>,
    /// Per-sensor orientation, unit quaternions `[w, x, y, z]` rotating a
    /// vector from the sensor's own axes into the array axes
    /// (`v_array = R_i v_sensor`, FORMAT 1a); empty: every sensor reads in
    /// the array axes.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub sensor_orientations: Vec<[f64; 4]>,
    /// The magnet (magnet 0 when there are several).
    pub source: SourceSpec,
    /// Further magnets present at once (magnets 1..K-1, each its own body
    /// and strength; empty: one magnet). With K magnets every frame has K
    /// poses, consecutive (frame-major: pose `k·K + j` is magnet `j` of frame
    /// `k`), and their fields add before the environment and the sensor
    /// response. The terms that describe one magnet
    /// ([`MAGNET_DEPENDENT`]) are refused with K > 1.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub more_magnets: Vec<SourceSpec>,
    /// Effects, in any order (they act in the documented order).
    #[serde(default)]
    pub effects: Vec<Effect>,
}

/// The catalogue terms that describe the magnet itself (its body, strength,
/// magnetisation or the point the reference system tracks on it): a model
/// of K > 1 magnets refuses them, since one set of parameters would not say
/// which magnet they belong to.
pub const MAGNET_DEPENDENT: [&str; 4] = [
    "moment_scale",
    "finite_magnet_size",
    "magnetization_tilt",
    "marker_offset",
];

/// A faulty sensor axis (see [`super::terms::FaultySensor`]).
#[derive(Debug, Clone, Copy)]
pub(super) struct Fault {
    pub(super) sensor: usize,
    pub(super) axis: usize,
    pub(super) kind: FaultKind,
    pub(super) value: f64,
    pub(super) with_axis: usize,
}

/// A composed, validated forward model.
#[derive(Debug, Clone)]
pub struct ForwardModel {
    pub(super) sensors: Vec<Vector3<f64>>,
    pub(super) body: Option<Body>,
    pub(super) strength: f64,
    /// Magnets 1..K-1 (body, strength uT·mm³); empty for one magnet.
    pub(super) more: Vec<(Option<Body>, f64)>,
    pub(super) magnetization: Vector3<f64>,
    pub(super) marker: Option<Vector3<f64>>,
    pub(super) array_rot: Matrix3<f64>,
    pub(super) array_shift: Vector3<f64>,
    pub(super) image: Option<(f64, f64)>,
    pub(super) background: Vector3<f64>,
    pub(super) gradient: Matrix3<f64>,
    pub(super) response: Vec<Matrix3<f64>>,
    pub(super) offsets: Vec<Vector3<f64>>,
    pub(super) drift: Option<(Vector3<f64>, Option<f64>)>,
    pub(super) faults: Vec<Fault>,
    pub(super) saturation: Vec<(f64, Vec<usize>)>,
    pub(super) lag: f64,
    pub(super) skew: Option<Vec<f64>>,
    /// `local_iron` objects: position (mm) and `χV / (4π)` (mm³).
    pub(super) iron: Vec<(Vector3<f64>, f64)>,
    /// Per sensor, the field of the iron moments induced by the ambient
    /// field (empty without `local_iron`).
    pub(super) iron_ambient: Vec<Vector3<f64>>,
    pub(super) frame_orientations: Option<FrameOrientations>,
}

/// The body of a magnet from its shape and geometry (`None`: a point dipole).
pub(super) fn body_from(shape: &str, a1: f64, a2: f64, l: f64, model: &str) -> Result<Option<Body>> {
    let ok = a1.is_finite() && a2.is_finite() && l.is_finite();
    match (model, shape) {
        ("dipole", _) | (_, "dipole") => Ok(None),
        ("exact", "sphere") if ok && a2 > 0.0 => Ok(Some(Body::Sphere { radius_mm: a2 })),
        ("exact", "ring" | "cylinder") | ("octupole", "ring" | "cylinder") => {
            let a1 = if shape == "cylinder" { 0.0 } else { a1 };
            if !(ok && a2 > 0.0 && l > 0.0 && a1 >= 0.0 && a1 < a2) {
                return Err(invalid(
                    "finite_magnet_size",
                    format!("invalid {shape} geometry: inner {a1} mm, outer {a2} mm, length {l} mm"),
                ));
            }
            Ok(Some(if model == "exact" {
                Body::Ring {
                    inner_radius_mm: a1,
                    outer_radius_mm: a2,
                    length_mm: l,
                }
            } else {
                Body::Octupole {
                    inner_radius_mm: a1,
                    outer_radius_mm: a2,
                    length_mm: l,
                }
            }))
        }
        _ => Err(invalid(
            "source",
            format!(
                "unsupported model/shape {model:?}/{shape:?} (dipole, octupole or exact; sphere, cylinder or ring)"
            ),
        )),
    }
}

/// A forward model under construction: the nominal model of a spec's
/// sensors and source, into which each effect installs itself
/// ([`super::terms::Term::install`]), then [`ModelBuilder::finish`]ed.
#[derive(Debug, Clone)]
pub struct ModelBuilder {
    /// The model so far (its response matrices are composed at the end).
    pub(super) model: ForwardModel,
    /// Per-sensor gains (`sensor_gain`), if any.
    pub(super) gains: Option<Vec<Vector3<f64>>>,
    /// Per-sensor response matrices (`sensor_misalignment`), if any.
    pub(super) misalignment: Option<Vec<Matrix3<f64>>>,
    /// Per-sensor orientations `R_i` (sensor -> array), if any.
    pub(super) orientations: Option<Vec<Matrix3<f64>>>,
    /// Per-sensor mounting turns `Q_i` (`sensor_orientation`), if any.
    pub(super) turns: Vec<Option<Matrix3<f64>>>,
}

/// Rotation matrices of the spec's `sensor_orientations` (`None` if empty):
/// one per sensor, each finite and unit within 1e-6 (then normalised).
pub fn orientation_matrices(q: &[[f64; 4]], n: usize) -> Result<Option<Vec<Matrix3<f64>>>> {
    if q.is_empty() {
        return Ok(None);
    }
    if q.len() != n {
        return Err(Error::Shape {
            arg: "sensor_orientations",
            expected: format!("{n} quaternions [w, x, y, z]"),
            got: format!("{} entries", q.len()),
        });
    }
    q.iter()
        .enumerate()
        .map(|(i, &[w, x, y, z])| {
            let quat = Quaternion::new(w, x, y, z);
            let norm = quat.norm();
            if !(norm.is_finite() && (norm - 1.0).abs() <= 1e-6) {
                return Err(invalid(
                    "sensor_orientations",
                    format!("sensor {i}: quaternion [w, x, y, z] must be finite and unit (|q| = 1 within 1e-6), got |q| = {norm}"),
                ));
            }
            Ok(*UnitQuaternion::from_quaternion(quat).to_rotation_matrix().matrix())
        })
        .collect::<Result<Vec<_>>>()
        .map(Some)
}

impl ModelBuilder {
    /// The nominal model of the spec's sensors and source (no effects).
    pub fn nominal(spec: &ModelSpec) -> Result<Self> {
        let n = spec.sensor_positions_mm.len();
        if n == 0 {
            return Err(Error::Empty {
                arg: "sensor_positions",
            });
        }
        for (i, s) in spec.sensor_positions_mm.iter().enumerate() {
            if s.iter().any(|v| !v.is_finite()) {
                return Err(Error::NonFinite {
                    arg: "sensor_positions",
                    what: "sensor positions",
                    index: i,
                });
            }
        }
        let src = &spec.source;
        if !(src.strength_uT_mm3.is_finite() && src.strength_uT_mm3 > 0.0) {
            return Err(invalid(
                "strength",
                format!("must be finite and > 0, got {}", src.strength_uT_mm3),
            ));
        }
        let more = spec
            .more_magnets
            .iter()
            .enumerate()
            .map(|(j, m)| {
                if !(m.strength_uT_mm3.is_finite() && m.strength_uT_mm3 > 0.0) {
                    return Err(invalid(
                        "more_magnets",
                        format!(
                            "magnet {}: strength must be finite and > 0, got {}",
                            j + 1,
                            m.strength_uT_mm3
                        ),
                    ));
                }
                let body = body_from(&m.shape, m.inner_radius_mm, m.outer_radius_mm, m.length_mm, &m.model)?;
                Ok((body, m.strength_uT_mm3))
            })
            .collect::<Result<Vec<_>>>()?;
        let model = ForwardModel {
            sensors: spec.sensor_positions_mm.iter().map(|s| Vector3::from(*s)).collect(),
            body: body_from(
                &src.shape,
                src.inner_radius_mm,
                src.outer_radius_mm,
                src.length_mm,
                &src.model,
            )?,
            strength: src.strength_uT_mm3,
            more,
            magnetization: Vector3::z(),
            marker: None,
            array_rot: Matrix3::identity(),
            array_shift: Vector3::zeros(),
            image: None,
            background: Vector3::zeros(),
            gradient: Matrix3::zeros(),
            response: vec![Matrix3::identity(); n],
            offsets: vec![Vector3::zeros(); n],
            drift: None,
            faults: Vec::new(),
            saturation: Vec::new(),
            lag: 0.0,
            skew: None,
            iron: Vec::new(),
            iron_ambient: Vec::new(),
            frame_orientations: None,
        };
        Ok(ModelBuilder {
            model,
            gains: None,
            misalignment: None,
            orientations: orientation_matrices(&spec.sensor_orientations, n)?,
            turns: vec![None; n],
        })
    }

    /// The composed model: response matrices `diag(gain_i) · matrix_i · Q_iᵀ
    /// · R_iᵀ`, and the field of the iron moments induced by the ambient field.
    pub fn finish(self) -> ForwardModel {
        let ModelBuilder {
            mut model,
            gains,
            misalignment,
            orientations,
            turns,
        } = self;
        for i in 0..model.sensors.len() {
            let a = misalignment.as_ref().map(|v| v[i]).unwrap_or_else(Matrix3::identity);
            let g = gains.as_ref().map(|v| v[i]).unwrap_or_else(|| Vector3::repeat(1.0));
            model.response[i] = Matrix3::from_diagonal(&g) * a;
            if let Some(q) = &turns[i] {
                model.response[i] *= q.transpose();
            }
            if let Some(r) = &orientations {
                model.response[i] *= r[i].transpose();
            }
        }
        if !model.iron.is_empty() {
            let ambient: Vec<Vector3<f64>> = model
                .iron
                .iter()
                .map(|(x, c)| (model.background + model.gradient * x) * *c)
                .collect();
            model.iron_ambient = model
                .sensors
                .iter()
                .map(|s| {
                    model
                        .iron
                        .iter()
                        .zip(&ambient)
                        .map(|((x, _), kv)| dipole_field(&(s - x), kv, 1.0))
                        .sum()
                })
                .collect();
        }
        model
    }
}

impl ForwardModel {
    /// Parse a JSON model spec.
    pub fn from_json(json: &str) -> Result<Self> {
        let spec: ModelSpec =
            serde_json::from_str(json).map_err(|e| invalid("model", format!("malformed model JSON: {e}")))?;
        Self::new(&spec)
    }

    /// Validate and compose a spec: the nominal model, then each effect
    /// validated and installed in turn (an effect may appear once, unless it
    /// is [`Term::REPEATABLE`](super::terms::Term::REPEATABLE)).
    pub fn new(spec: &ModelSpec) -> Result<Self> {
        let mut builder = ModelBuilder::nominal(spec)?;
        let n = spec.sensor_positions_mm.len();
        let mut seen = std::collections::HashSet::new();
        let k = 1 + spec.more_magnets.len();
        for e in &spec.effects {
            if !e.repeatable() && !seen.insert(e.name()) {
                return Err(invalid("effects", format!("{} appears more than once", e.name())));
            }
            if k > 1 && MAGNET_DEPENDENT.contains(&e.name()) {
                return Err(invalid(
                    "effects",
                    format!(
                        "{} describes one magnet; a model of {k} magnets (more_magnets) takes only the terms \
                         that do not depend on the magnet",
                        e.name()
                    ),
                ));
            }
            e.validate(n)?;
            e.install(&mut builder)?;
        }
        Ok(builder.finish())
    }

    /// Number of sensors.
    pub fn n_sensors(&self) -> usize {
        self.sensors.len()
    }

    /// Number of magnets K (poses per frame).
    pub fn n_magnets(&self) -> usize {
        1 + self.more.len()
    }

    /// Field of the magnet body `body` (`None`: a point dipole) turned by
    /// `rot` (body -> array axes) at `r` from its centre, strength `k`.
    fn body_field_of(&self, body: Option<Body>, r: &Vector3<f64>, rot: &Matrix3<f64>, k: f64) -> Vector3<f64> {
        match body {
            None => dipole_field(r, &(rot * self.magnetization), k),
            Some(body) => BodySource {
                body,
                magnetization: self.magnetization,
            }
            .field_rotated(r, rot, k),
        }
    }

    /// The magnet frame of a reference axis (FORMAT 1a): the reference
    /// orientation `r0` where given, else the shortest-arc frame.
    pub fn magnet_frame_of(u_ref: &Vector3<f64>, r0: Option<&UnitQuaternion<f64>>) -> Matrix3<f64> {
        match r0 {
            None => magnet_frame(u_ref),
            Some(q) => oriented_magnet_frame(u_ref, q.to_rotation_matrix().matrix()),
        }
    }

    /// Magnet centre and body rotation (body -> array axes; its third column
    /// is the axis) in the array frame for a reference pose with an optional
    /// reference orientation.
    pub fn array_frame_body(
        &self,
        p_ref: &Vector3<f64>,
        u_ref: &Vector3<f64>,
        r0: Option<&UnitQuaternion<f64>>,
    ) -> (Vector3<f64>, Matrix3<f64>) {
        let r_mag = Self::magnet_frame_of(u_ref, r0);
        let mut p = *p_ref;
        if let Some(off) = self.marker {
            p -= r_mag * off;
        }
        (self.array_rot * p + self.array_shift, self.array_rot * r_mag)
    }

    /// Magnet centre and axis in the array frame for a reference pose.
    pub fn array_frame_pose(&self, p_ref: &Vector3<f64>, u_ref: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
        let (p, rot) = self.array_frame_body(p_ref, u_ref, None);
        (p, rot.column(2).normalize())
    }

    /// Source part of one frame: the field of the magnet (and its soft-iron
    /// image) at the true sensing points, in array axes, before the
    /// environment and the sensor response.
    pub fn source_frame(&self, p_ref: &Vector3<f64>, u_ref: &Vector3<f64>, out: &mut [Vector3<f64>]) {
        self.source_frame_oriented(p_ref, u_ref, None, out)
    }

    /// [`ForwardModel::source_frame`] with the frame's reference orientation.
    pub fn source_frame_oriented(
        &self,
        p_ref: &Vector3<f64>,
        u_ref: &Vector3<f64>,
        r0: Option<&UnitQuaternion<f64>>,
        out: &mut [Vector3<f64>],
    ) {
        let (p, rot) = self.array_frame_body(p_ref, u_ref, r0);
        let moments = self.iron_moments(&p, &rot);
        for (i, o) in out.iter_mut().enumerate().take(self.sensors.len()) {
            *o = self.source_at(&p, &rot, &moments, i);
        }
    }

    /// Field of the magnet (and its soft-iron image) at point `x` for the
    /// magnet at `p` turned by `rot` (array frame).
    fn magnet_field_at(&self, x: &Vector3<f64>, p: &Vector3<f64>, rot: &Matrix3<f64>) -> Vector3<f64> {
        self.magnet_field_of(self.body, self.strength, x, p, rot)
    }

    /// [`Self::magnet_field_at`] of a magnet of body `body` and strength `k`.
    fn magnet_field_of(
        &self,
        body: Option<Body>,
        k: f64,
        x: &Vector3<f64>,
        p: &Vector3<f64>,
        rot: &Matrix3<f64>,
    ) -> Vector3<f64> {
        let mut b = self.body_field_of(body, &(x - p), rot, k);
        if let Some((zp, si)) = self.image {
            if si != 0.0 {
                let pi = Vector3::new(p.x, p.y, 2.0 * zp - p.z);
                let ri = Matrix3::from_diagonal(&Vector3::new(-1.0, -1.0, 1.0)) * rot;
                b += self.body_field_of(body, &(x - pi), &ri, si * k);
            }
        }
        b
    }

    /// K > 1: the summed field of every magnet (each with its image) at `x`,
    /// the magnets placed at `placed` (centre, body rotation; array frame).
    fn magnets_field_at(&self, x: &Vector3<f64>, placed: &[(Vector3<f64>, Matrix3<f64>)]) -> Vector3<f64> {
        let (p0, r0) = &placed[0];
        let mut b = self.magnet_field_at(x, p0, r0);
        for ((p, rot), (body, k)) in placed[1..].iter().zip(&self.more) {
            b += self.magnet_field_of(*body, *k, x, p, rot);
        }
        b
    }

    /// K > 1: the source part at sensor `i` of the magnets at `placed`, with
    /// the `local_iron` dipoles they induce together (`moments`).
    fn magnets_source_at(
        &self,
        placed: &[(Vector3<f64>, Matrix3<f64>)],
        moments: &[Vector3<f64>],
        i: usize,
    ) -> Vector3<f64> {
        let s = &self.sensors[i];
        let mut b = self.magnets_field_at(s, placed);
        for ((x, _), m) in self.iron.iter().zip(moments) {
            b += dipole_field(&(s - x), m, 1.0);
        }
        b
    }

    /// K > 1: the `local_iron` dipoles induced by the summed field of the magnets at `placed`.
    fn magnets_iron_moments(&self, placed: &[(Vector3<f64>, Matrix3<f64>)]) -> Vec<Vector3<f64>> {
        self.iron
            .iter()
            .map(|(x, c)| self.magnets_field_at(x, placed) * *c)
            .collect()
    }

    /// K > 1: each magnet's track (its pose in every frame) from frame-major poses (T·K).
    fn tracks(&self, poses: &[PoseState]) -> Vec<Vec<PoseState>> {
        let k = self.n_magnets();
        (0..k)
            .map(|j| poses.iter().skip(j).step_by(k).copied().collect())
            .collect()
    }

    /// K > 1: the magnets of frame `f` at time `t[f] + dt` (interpolated along
    /// their tracks when `dt != 0`), placed in the array frame.
    fn placed_magnets(
        &self,
        tracks: &[Vec<PoseState>],
        t: &[f64],
        f: usize,
        dt: f64,
    ) -> Vec<(Vector3<f64>, Matrix3<f64>)> {
        tracks
            .iter()
            .map(|tr| {
                let (p, u, r0) = self.pose_at(tr, t, f, dt);
                self.array_frame_body(&p, &u, r0.as_ref())
            })
            .collect()
    }

    /// K > 1: the source part at sensor `i` of frame `f` (time lag and the sensor's skew applied).
    fn magnets_source_sensor_of(&self, tracks: &[Vec<PoseState>], t: &[f64], f: usize, i: usize) -> Vector3<f64> {
        let dt = self.skew.as_ref().map(|v| v[i]).unwrap_or(0.0) - self.lag;
        let placed = self.placed_magnets(tracks, t, f, dt);
        self.magnets_source_at(&placed, &self.magnets_iron_moments(&placed), i)
    }

    /// K > 1: the source part (T·N) of every frame.
    fn magnets_source_fields(&self, poses: &[PoseState], t: &[f64]) -> Vec<Vector3<f64>> {
        let n = self.n_sensors();
        let tracks = self.tracks(poses);
        let mut out = vec![Vector3::zeros(); t.len() * n];
        out.par_chunks_mut(n).enumerate().for_each(|(f, o)| {
            if self.skew.is_some() {
                for (i, b) in o.iter_mut().enumerate() {
                    *b = self.magnets_source_sensor_of(&tracks, t, f, i);
                }
            } else {
                let placed = self.placed_magnets(&tracks, t, f, -self.lag);
                let moments = self.magnets_iron_moments(&placed);
                for (i, b) in o.iter_mut().enumerate() {
                    *b = self.magnets_source_at(&placed, &moments, i);
                }
            }
        });
        out
    }

    /// The `local_iron` dipoles (uT·mm³ vectors) induced by the magnet.
    fn iron_moments(&self, p: &Vector3<f64>, rot: &Matrix3<f64>) -> Vec<Vector3<f64>> {
        self.iron
            .iter()
            .map(|(x, c)| self.magnet_field_at(x, p, rot) * *c)
            .collect()
    }

    /// Source part at sensor `i` alone for the magnet at `p` turned by `rot`
    /// (array frame), with the iron dipoles it induces (`moments`).
    fn source_at(&self, p: &Vector3<f64>, rot: &Matrix3<f64>, moments: &[Vector3<f64>], i: usize) -> Vector3<f64> {
        let s = &self.sensors[i];
        let mut b = self.magnet_field_at(s, p, rot);
        for ((x, _), m) in self.iron.iter().zip(moments) {
            b += dipole_field(&(s - x), m, 1.0);
        }
        b
    }

    /// Source part at sensor `i` of frame `k` in a sequence (time lag and
    /// the sensor's time skew applied).
    fn source_sensor_of(&self, poses: &[PoseState], t: &[f64], k: usize, i: usize) -> Vector3<f64> {
        let dt = self.skew.as_ref().map(|v| v[i]).unwrap_or(0.0) - self.lag;
        let (p, u, r0) = self.pose_at(poses, t, k, dt);
        let (pa, rot) = self.array_frame_body(&p, &u, r0.as_ref());
        self.source_at(&pa, &rot, &self.iron_moments(&pa, &rot), i)
    }

    /// Attach per-frame reference orientations of the magnet body (T rows of
    /// unit quaternions `[w, x, y, z]`, body -> reference frame, FORMAT 1a
    /// `/frames/orientation`; a row with a NaN: unknown, the shortest-arc
    /// frame). Every later call with T frames uses row `k` for frame `k`.
    pub fn with_frame_orientations(mut self, q: &[[f64; 4]]) -> Result<Self> {
        self.frame_orientations = Some(Arc::new(parse_frame_orientations(q)?));
        Ok(self)
    }

    /// Share already parsed per-frame orientations (or drop them).
    pub fn set_frame_orientations(&mut self, o: Option<FrameOrientations>) {
        self.frame_orientations = o;
    }

    /// The reference orientation of frame `k`, if known.
    pub fn frame_orientation(&self, k: usize) -> Option<&UnitQuaternion<f64>> {
        self.frame_orientations
            .as_ref()
            .and_then(|v| v.get(k))
            .and_then(Option::as_ref)
    }

    /// The reference orientation at time `tq` along frames at times `t`
    /// (for `time_lag`): slerp between the bracketing frames when both are
    /// known, else the nearer frame's; clamped at the ends.
    fn orientation_at(&self, t: &[f64], tq: f64) -> Option<UnitQuaternion<f64>> {
        let v = self.frame_orientations.as_ref()?;
        let last = t.len().checked_sub(1)?;
        if tq <= t[0] {
            return v[0];
        }
        if tq >= t[last] {
            return v[last];
        }
        let j = t.partition_point(|&x| x <= tq).clamp(1, last);
        let dt = t[j] - t[j - 1];
        let w = if dt > 0.0 { (tq - t[j - 1]) / dt } else { 0.0 };
        match (v[j - 1], v[j]) {
            (Some(a), Some(b)) => a.try_slerp(&b, w, 1e-12).or(Some(if w < 0.5 { a } else { b })),
            (a, b) => {
                if w < 0.5 {
                    a
                } else {
                    b
                }
            }
        }
    }

    /// The pose and reference orientation at `t[k] + dt` along the frames
    /// (frame `k` itself for `dt = 0`).
    fn pose_at(
        &self,
        poses: &[PoseState],
        t: &[f64],
        k: usize,
        dt: f64,
    ) -> (Vector3<f64>, Vector3<f64>, Option<UnitQuaternion<f64>>) {
        if dt != 0.0 {
            let (p, u) = interpolate_pose(poses, t, t[k] + dt);
            (p, u, self.orientation_at(t, t[k] + dt))
        } else {
            (poses[k].position, poses[k].axis, self.frame_orientation(k).copied())
        }
    }

    /// Re-evaluate the source part of sensor `i` alone in `fields` (T·N, as
    /// from [`ForwardModel::source_fields`]); for parameters that move one
    /// sensor, a Jacobian column then costs T field evaluations, not T·N.
    pub fn update_source_sensor(
        &self,
        poses: &[PoseState],
        t: &[f64],
        i: usize,
        fields: &mut [Vector3<f64>],
    ) -> Result<()> {
        self.check_times(poses, t)?;
        let n = self.n_sensors();
        if i >= n || fields.len() != t.len() * n {
            return Err(invalid("fields", format!("sensor {i} of {n}, {} fields", fields.len())));
        }
        if self.more.is_empty() {
            fields.par_chunks_mut(n).enumerate().for_each(|(k, o)| {
                o[i] = self.source_sensor_of(poses, t, k, i);
            });
        } else {
            let tracks = self.tracks(poses);
            fields.par_chunks_mut(n).enumerate().for_each(|(f, o)| {
                o[i] = self.magnets_source_sensor_of(&tracks, t, f, i);
            });
        }
        if fields
            .iter()
            .skip(i)
            .step_by(n)
            .any(|b| b.iter().any(|v| !v.is_finite()))
        {
            let s = self.sensors[i];
            return Err(Error::InsideMagnet {
                point_mm: [s.x, s.y, s.z],
            });
        }
        Ok(())
    }

    /// Response part of one frame, in place: environment, sensor response,
    /// offsets and drift, faults, saturation (`t0`: the drift's reference time
    /// when the effect gives none).
    pub fn respond_frame(&self, t: f64, t0: f64, out: &mut [Vector3<f64>]) {
        let drift = self
            .drift
            .map(|(rate, tr)| rate * (t - tr.unwrap_or(t0)))
            .unwrap_or_else(Vector3::zeros);
        for (i, s) in self.sensors.iter().enumerate() {
            let mut b = out[i] + self.background + self.gradient * s;
            if let Some(f) = self.iron_ambient.get(i) {
                b += f;
            }
            out[i] = self.response[i] * b + self.offsets[i] + drift;
        }
        for f in &self.faults {
            let v = out[f.sensor];
            let r = &mut out[f.sensor];
            match f.kind {
                FaultKind::Stuck => r[f.axis] = f.value,
                FaultKind::Dead => r[f.axis] = 0.0,
                FaultKind::SignFlip => r[f.axis] = -v[f.axis],
                FaultKind::Swap => {
                    r[f.axis] = v[f.with_axis];
                    r[f.with_axis] = v[f.axis];
                }
            }
        }
        for (range, which) in &self.saturation {
            let clip = |b: &mut Vector3<f64>| b.apply(|x| *x = x.clamp(-range, *range));
            if which.is_empty() {
                out.iter_mut().for_each(clip);
            } else {
                which.iter().for_each(|&i| clip(&mut out[i]));
            }
        }
    }

    /// Readings of one frame for the reference pose `(p, u)` at time `t`
    /// (the shortest-arc magnet frame).
    pub fn predict_frame(&self, p_ref: &Vector3<f64>, u_ref: &Vector3<f64>, t: f64, t0: f64, out: &mut [Vector3<f64>]) {
        self.predict_frame_oriented(p_ref, u_ref, None, t, t0, out);
    }

    /// [`ForwardModel::predict_frame`] with the frame's reference
    /// orientation `r0` (e.g. [`ForwardModel::frame_orientation`]).
    pub fn predict_frame_oriented(
        &self,
        p_ref: &Vector3<f64>,
        u_ref: &Vector3<f64>,
        r0: Option<&UnitQuaternion<f64>>,
        t: f64,
        t0: f64,
        out: &mut [Vector3<f64>],
    ) {
        self.source_frame_oriented(p_ref, u_ref, r0, out);
        self.respond_frame(t, t0, out);
    }

    /// Whether a parameter of the effect named `name` acts on the source
    /// part (and so needs the magnet's field re-evaluated when it changes),
    /// see [`Effect::acts_on_source`].
    pub fn acts_on_source(name: &str) -> bool {
        Effect::acts_on_source(name)
    }

    /// The source part (T·N) for all frames, see [`ForwardModel::source_frame`];
    /// with K magnets `poses` holds T·K poses (frame-major) and the K fields add.
    pub fn source_fields(&self, poses: &[PoseState], t: &[f64]) -> Result<Vec<Vector3<f64>>> {
        self.check_times(poses, t)?;
        let n = self.n_sensors();
        let out = if self.more.is_empty() {
            self.single_source_fields(poses, t)
        } else {
            self.magnets_source_fields(poses, t)
        };
        if let Some(bad) = out.iter().position(|b| b.iter().any(|v| !v.is_finite())) {
            let s = self.sensors[bad % n];
            return Err(Error::InsideMagnet {
                point_mm: [s.x, s.y, s.z],
            });
        }
        Ok(out)
    }

    /// One magnet: the source part (T·N) of every frame.
    fn single_source_fields(&self, poses: &[PoseState], t: &[f64]) -> Vec<Vector3<f64>> {
        let n = self.n_sensors();
        let mut out = vec![Vector3::zeros(); poses.len() * n];
        out.par_chunks_mut(n).enumerate().for_each(|(k, o)| {
            if self.skew.is_some() {
                for (i, b) in o.iter_mut().enumerate() {
                    *b = self.source_sensor_of(poses, t, k, i);
                }
            } else {
                let (p, u, r0) = self.pose_at(poses, t, k, -self.lag);
                self.source_frame_oriented(&p, &u, r0.as_ref(), o);
            }
        });
        out
    }

    /// Apply the response part to source fields (T·N) at times `t`.
    pub fn respond(&self, fields: &[Vector3<f64>], t: &[f64]) -> Vec<Vector3<f64>> {
        let n = self.n_sensors();
        let t0 = t.first().copied().unwrap_or(0.0);
        let mut out = fields.to_vec();
        out.par_chunks_mut(n)
            .enumerate()
            .for_each(|(k, o)| self.respond_frame(t[k], t0, o));
        out
    }

    fn check_times(&self, poses: &[PoseState], t: &[f64]) -> Result<()> {
        let k = self.n_magnets();
        if poses.len() != t.len() * k {
            return Err(Error::Shape {
                arg: "t",
                expected: format!(
                    "({},) for {} poses of {k} magnets per frame",
                    poses.len() / k,
                    poses.len()
                ),
                got: format!("({},)", t.len()),
            });
        }
        if k > 1 && self.frame_orientations.is_some() {
            return Err(invalid(
                "orientations",
                format!("per-frame reference orientations of {k} magnets are not supported (none of the terms a model of several magnets takes needs them)"),
            ));
        }
        if let Some(i) = t.iter().position(|v| !v.is_finite()) {
            return Err(Error::NonFinite {
                arg: "t",
                what: "times",
                index: i,
            });
        }
        if (self.lag != 0.0 || self.skew.is_some()) && t.windows(2).any(|w| w[1] < w[0]) {
            return Err(invalid(
                "t",
                "time_lag and sensor_time_skew need frames in time order".into(),
            ));
        }
        if let Some(o) = &self.frame_orientations {
            if o.len() != poses.len() {
                return Err(Error::Shape {
                    arg: "orientations",
                    expected: format!("({}, 4)", poses.len()),
                    got: format!("({}, 4)", o.len()),
                });
            }
        }
        Ok(())
    }

    /// Readings (T·N, frame-major) for reference poses at times `t` (s).
    ///
    /// With a `time_lag`, the pose at `t − lag` is interpolated along the
    /// given frames (which must then be in time order) and clamped at the ends.
    pub fn predict(&self, poses: &[PoseState], t: &[f64]) -> Result<Vec<Vector3<f64>>> {
        let fields = self.source_fields(poses, t)?;
        Ok(self.respond(&fields, t))
    }

    /// Inverse of [`ForwardModel::array_frame_pose`]: the reference pose (of
    /// the marker, when there is a marker offset) of a magnet at `p`, `u` in
    /// the array frame.
    pub fn reference_pose(&self, p: &Vector3<f64>, u: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
        self.reference_pose_oriented(p, u, None)
    }

    /// [`ForwardModel::reference_pose`] with the frame's reference orientation.
    pub fn reference_pose_oriented(
        &self,
        p: &Vector3<f64>,
        u: &Vector3<f64>,
        r0: Option<&UnitQuaternion<f64>>,
    ) -> (Vector3<f64>, Vector3<f64>) {
        let rt = self.array_rot.transpose();
        let u_ref = (rt * u).normalize();
        let mut p_ref = rt * (p - self.array_shift);
        if let Some(off) = self.marker {
            p_ref += Self::magnet_frame_of(&u_ref, r0) * off;
        }
        (p_ref, u_ref)
    }
}

/// Parse per-frame reference orientations: rows of unit quaternions
/// `[w, x, y, z]` (finite, `|q|` within 1e-6 of 1, then normalised); a row
/// holding a NaN is unknown (`None`).
pub fn parse_frame_orientations(q: &[[f64; 4]]) -> Result<Vec<Option<UnitQuaternion<f64>>>> {
    q.iter()
        .enumerate()
        .map(|(k, &[w, x, y, z])| {
            if [w, x, y, z].iter().any(|v| v.is_nan()) {
                return Ok(None);
            }
            let quat = Quaternion::new(w, x, y, z);
            let norm = quat.norm();
            if !(norm.is_finite() && (norm - 1.0).abs() <= 1e-6) {
                return Err(invalid(
                    "orientations",
                    format!("frame {k}: quaternion [w, x, y, z] must be unit (|q| = 1 within 1e-6) or NaN, got |q| = {norm}"),
                ));
            }
            Ok(Some(UnitQuaternion::from_quaternion(quat)))
        })
        .collect()
}
