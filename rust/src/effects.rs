//! The effects catalogue: every physics term a real rig adds to the nominal
//! model (FORMAT.md section 3), with typed parameters in the units of their
//! names, and the forward model that composes them.
//!
//! A [`ModelSpec`] (JSON: the rig's sensors, the source, a list of effects
//! `{"name": ..., "params": {...}}`) becomes a [`ForwardModel`], whose
//! [`ForwardModel::predict`] gives the readings of every sensor for every
//! reference pose and time. The terms act in this order:
//!
//! 1. `time_lag`: the reading at time `t` sees the pose at `t − lag_s`
//!    (interpolated along the frames: linear in position, slerp on the axis).
//! 2. `marker_offset`: the reference pose is of a marker at `offset_mm` in the
//!    magnet frame `[e1, e2, u]` (`(e1, e2)` = `localize::tangent_basis(u)`),
//!    so the magnet centre is `p − R_mag offset`.
//! 3. `array_pose`: the array frame against the reference frame,
//!    `x_array = R x_ref + t` with `R = exp([rotation_deg]ₓ)` (a rotation
//!    vector in degrees) and `t = translation_mm`; the axis rotates with `R`.
//! 4. Source at the true sensing points `s_i + delta_mm_i` (`sensor_position`):
//!    point dipole, or the exact/octupole field of the body
//!    (`finite_magnet_size`), strength times `moment_scale`, magnetisation
//!    rotated by `tilt_deg` about `axis` (magnet frame) for `magnetization_tilt`.
//! 5. `soft_iron_image`: a permeable half-space below the plane `z = plane_z_mm`
//!    adds the image magnet: mirrored position `(x, y, 2 z_p − z)`, mirrored
//!    axis `(u_x, u_y, −u_z)` and strength `strength · k`
//!    (`strength = (µr − 1)/(µr + 1)` ∈ [0, 1)).
//! 6. Environment: `background_field` plus `field_gradient · s_i`
//!    (traceless symmetric, uT/mm, about the array origin).
//! 7. Response: `diag(gain_i) · matrix_i · B` (`sensor_gain`,
//!    `sensor_misalignment`: the rows of `matrix_i` are the sensing axes),
//!    plus `offset_uT_i` and `offset_drift` `rate_uT_per_s · (t − t_ref_s)`.
//! 8. `faulty_sensor`: one axis of one sensor `stuck` at `value_uT`, `dead`
//!    (reads 0), `sign_flip` (negated) or `swap` (exchanged with `with_axis`).
//! 9. `saturation`: readings clipped at `±range_uT` (on `sensors`, or all).
//!
//! Every continuous parameter enters smoothly, so the LM can fit it.

use nalgebra::{Matrix3, Rotation3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::fields::{dipole_field, Body, BodySource, Source};
use crate::localize::{tangent_basis, PoseState};

/// How a faulty sensor axis misbehaves.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FaultKind {
    /// Frozen at `value_uT`.
    Stuck,
    /// Reads zero.
    Dead,
    /// Reads the negated field.
    #[serde(alias = "sign_flipped", alias = "flipped")]
    SignFlip,
    /// Exchanged with `with_axis`.
    #[serde(alias = "swapped")]
    Swap,
}

/// One term of the catalogue with its parameters (FORMAT.md section 3 names).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "name", content = "params", rename_all = "snake_case")]
pub enum Effect {
    /// Uniform ambient field, uT.
    BackgroundField { field_uT: [f64; 3] },
    /// Linear ambient gradient about the array origin (traceless, symmetric),
    /// uT/mm; alternatively (for fitting) its five free components
    /// `[gxx, gyy, gxy, gxz, gyz]`, which then take precedence.
    FieldGradient {
        #[serde(default)]
        gradient_uT_per_mm: [[f64; 3]; 3],
        #[serde(default, skip_serializing_if = "Option::is_none")]
        components_uT_per_mm: Option<[f64; 5]>,
    },
    /// Per-sensor hard-iron offsets, uT.
    SensorOffset { offset_uT: Vec<[f64; 3]> },
    /// Per-sensor per-axis scale.
    SensorGain { gain: Vec<[f64; 3]> },
    /// Per-sensor response matrix (rows: sensing axes); alternatively (for
    /// fitting) a small rotation per sensor as a rotation vector in degrees,
    /// which then takes precedence.
    SensorMisalignment {
        #[serde(default)]
        matrix: Vec<[[f64; 3]; 3]>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        rotation_deg: Option<Vec<[f64; 3]>>,
    },
    /// Sensing points off their nominal positions, mm.
    SensorPosition { delta_mm: Vec<[f64; 3]> },
    /// Array frame against the reference frame.
    ArrayPose {
        rotation_deg: [f64; 3],
        translation_mm: [f64; 3],
    },
    /// Magnet strength relative to nominal.
    MomentScale { scale: f64 },
    /// The real magnet body instead of a point dipole.
    FiniteMagnetSize {
        shape: String,
        #[serde(default)]
        inner_radius_mm: f64,
        outer_radius_mm: f64,
        #[serde(default)]
        length_mm: f64,
        /// `"exact"` (default) or `"octupole"`.
        #[serde(default = "default_exact")]
        model: String,
    },
    /// Magnetisation rotated by `tilt_deg` about `axis` (magnet frame);
    /// alternatively (smooth at zero tilt, for fitting) by the rotation
    /// vector `rotation_deg`, which then takes precedence.
    MagnetizationTilt {
        #[serde(default)]
        tilt_deg: f64,
        #[serde(default = "x_axis")]
        axis: [f64; 3],
        #[serde(default, skip_serializing_if = "Option::is_none")]
        rotation_deg: Option<[f64; 3]>,
    },
    /// Reference pose is of a point at `offset_mm` in the magnet frame.
    MarkerOffset { offset_mm: [f64; 3] },
    /// Permeable plane under the array.
    SoftIronImage { plane_z_mm: f64, strength: f64 },
    /// Readings clipped at `±range_uT` on `sensors` (empty: all).
    Saturation {
        range_uT: f64,
        #[serde(default)]
        sensors: Vec<usize>,
    },
    /// One axis of one sensor misbehaving.
    FaultySensor {
        sensor: usize,
        axis: usize,
        kind: FaultKind,
        #[serde(default)]
        value_uT: f64,
        #[serde(default)]
        with_axis: Option<usize>,
    },
    /// Readings lag the reference poses by `lag_s`.
    TimeLag { lag_s: f64 },
    /// Common offset drift, uT/s, from `t_ref_s` (default: the first frame).
    OffsetDrift {
        rate_uT_per_s: [f64; 3],
        #[serde(default)]
        t_ref_s: Option<f64>,
    },
}

fn x_axis() -> [f64; 3] {
    [1.0, 0.0, 0.0]
}

fn default_exact() -> String {
    "exact".into()
}

impl Effect {
    /// The catalogue name.
    pub fn name(&self) -> &'static str {
        match self {
            Effect::BackgroundField { .. } => "background_field",
            Effect::FieldGradient { .. } => "field_gradient",
            Effect::SensorOffset { .. } => "sensor_offset",
            Effect::SensorGain { .. } => "sensor_gain",
            Effect::SensorMisalignment { .. } => "sensor_misalignment",
            Effect::SensorPosition { .. } => "sensor_position",
            Effect::ArrayPose { .. } => "array_pose",
            Effect::MomentScale { .. } => "moment_scale",
            Effect::FiniteMagnetSize { .. } => "finite_magnet_size",
            Effect::MagnetizationTilt { .. } => "magnetization_tilt",
            Effect::MarkerOffset { .. } => "marker_offset",
            Effect::SoftIronImage { .. } => "soft_iron_image",
            Effect::Saturation { .. } => "saturation",
            Effect::FaultySensor { .. } => "faulty_sensor",
            Effect::TimeLag { .. } => "time_lag",
            Effect::OffsetDrift { .. } => "offset_drift",
        }
    }
}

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
    /// The magnet.
    pub source: SourceSpec,
    /// Effects, in any order (they act in the documented order).
    #[serde(default)]
    pub effects: Vec<Effect>,
}

#[derive(Debug, Clone, Copy)]
struct Fault {
    sensor: usize,
    axis: usize,
    kind: FaultKind,
    value: f64,
    with_axis: usize,
}

/// A composed, validated forward model.
#[derive(Debug, Clone)]
pub struct ForwardModel {
    sensors: Vec<Vector3<f64>>,
    body: Option<Body>,
    strength: f64,
    magnetization: Vector3<f64>,
    marker: Option<Vector3<f64>>,
    array_rot: Matrix3<f64>,
    array_shift: Vector3<f64>,
    image: Option<(f64, f64)>,
    background: Vector3<f64>,
    gradient: Matrix3<f64>,
    response: Vec<Matrix3<f64>>,
    offsets: Vec<Vector3<f64>>,
    drift: Option<(Vector3<f64>, Option<f64>)>,
    faults: Vec<Fault>,
    saturation: Vec<(f64, Vec<usize>)>,
    lag: f64,
}

fn invalid(arg: &'static str, message: String) -> Error {
    Error::Invalid { arg, message }
}

fn finite(arg: &'static str, vals: &[f64]) -> Result<()> {
    match vals.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(Error::NonFinite {
            arg,
            what: "parameters",
            index,
        }),
        None => Ok(()),
    }
}

fn per_sensor<T>(name: &'static str, v: &[T], n: usize) -> Result<()> {
    if v.len() != n {
        return Err(Error::Shape {
            arg: name,
            expected: format!("{n} sensors"),
            got: format!("{} entries", v.len()),
        });
    }
    Ok(())
}

/// Rotation matrix of a rotation vector given in degrees.
pub fn rotation_from_deg(rv: &[f64; 3]) -> Matrix3<f64> {
    let v = Vector3::new(rv[0], rv[1], rv[2]).map(f64::to_radians);
    *Rotation3::new(v).matrix()
}

fn body_from(shape: &str, a1: f64, a2: f64, l: f64, model: &str) -> Result<Option<Body>> {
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

impl ForwardModel {
    /// Parse a JSON model spec.
    pub fn from_json(json: &str) -> Result<Self> {
        let spec: ModelSpec =
            serde_json::from_str(json).map_err(|e| invalid("model", format!("malformed model JSON: {e}")))?;
        Self::new(&spec)
    }

    /// Validate and compose a spec.
    pub fn new(spec: &ModelSpec) -> Result<Self> {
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
        let mut m = ForwardModel {
            sensors: spec.sensor_positions_mm.iter().map(|s| Vector3::from(*s)).collect(),
            body: body_from(
                &src.shape,
                src.inner_radius_mm,
                src.outer_radius_mm,
                src.length_mm,
                &src.model,
            )?,
            strength: src.strength_uT_mm3,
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
        };
        let mut seen = std::collections::HashSet::new();
        let mut gains: Option<Vec<Vector3<f64>>> = None;
        let mut misalign: Option<Vec<Matrix3<f64>>> = None;
        for e in &spec.effects {
            let repeatable = matches!(e, Effect::FaultySensor { .. } | Effect::Saturation { .. });
            if !repeatable && !seen.insert(e.name()) {
                return Err(invalid("effects", format!("{} appears more than once", e.name())));
            }
            match e {
                Effect::BackgroundField { field_uT } => {
                    finite("background_field", field_uT)?;
                    m.background = Vector3::from(*field_uT);
                }
                Effect::FieldGradient {
                    gradient_uT_per_mm: g,
                    components_uT_per_mm,
                } => {
                    let gm = match components_uT_per_mm {
                        Some([xx, yy, xy, xz, yz]) => Matrix3::new(*xx, *xy, *xz, *xy, *yy, *yz, *xz, *yz, -xx - yy),
                        None => Matrix3::from_fn(|i, j| g[i][j]),
                    };
                    finite("field_gradient", gm.as_slice())?;
                    let scale = gm.norm().max(1e-300);
                    if (gm - gm.transpose()).norm() > 1e-9 * scale || gm.trace().abs() > 1e-9 * scale {
                        return Err(invalid(
                            "field_gradient",
                            "gradient_uT_per_mm must be symmetric and traceless (curl B = 0, div B = 0)".into(),
                        ));
                    }
                    m.gradient = gm;
                }
                Effect::SensorOffset { offset_uT } => {
                    per_sensor("sensor_offset", offset_uT, n)?;
                    finite("sensor_offset", offset_uT.as_flattened())?;
                    m.offsets = offset_uT.iter().map(|o| Vector3::from(*o)).collect();
                }
                Effect::SensorGain { gain } => {
                    per_sensor("sensor_gain", gain, n)?;
                    finite("sensor_gain", gain.as_flattened())?;
                    gains = Some(gain.iter().map(|g| Vector3::from(*g)).collect());
                }
                Effect::SensorMisalignment { matrix, rotation_deg } => {
                    let ms: Vec<Matrix3<f64>> = match rotation_deg {
                        Some(rv) => {
                            per_sensor("sensor_misalignment", rv, n)?;
                            finite("sensor_misalignment", rv.as_flattened())?;
                            rv.iter().map(rotation_from_deg).collect()
                        }
                        None => {
                            per_sensor("sensor_misalignment", matrix, n)?;
                            matrix.iter().map(|a| Matrix3::from_fn(|i, j| a[i][j])).collect()
                        }
                    };
                    for mm in &ms {
                        finite("sensor_misalignment", mm.as_slice())?;
                    }
                    misalign = Some(ms);
                }
                Effect::SensorPosition { delta_mm } => {
                    per_sensor("sensor_position", delta_mm, n)?;
                    finite("sensor_position", delta_mm.as_flattened())?;
                    for (s, d) in m.sensors.iter_mut().zip(delta_mm) {
                        *s += Vector3::from(*d);
                    }
                }
                Effect::ArrayPose {
                    rotation_deg,
                    translation_mm,
                } => {
                    finite("array_pose", rotation_deg)?;
                    finite("array_pose", translation_mm)?;
                    m.array_rot = rotation_from_deg(rotation_deg);
                    m.array_shift = Vector3::from(*translation_mm);
                }
                Effect::MomentScale { scale } => {
                    if !(scale.is_finite() && *scale > 0.0) {
                        return Err(invalid(
                            "moment_scale",
                            format!("scale must be finite and > 0, got {scale}"),
                        ));
                    }
                    m.strength *= scale;
                }
                Effect::FiniteMagnetSize {
                    shape,
                    inner_radius_mm,
                    outer_radius_mm,
                    length_mm,
                    model,
                } => {
                    m.body = body_from(shape, *inner_radius_mm, *outer_radius_mm, *length_mm, model)?;
                    if m.body.is_none() {
                        return Err(invalid(
                            "finite_magnet_size",
                            "needs a sphere, cylinder or ring body".into(),
                        ));
                    }
                }
                Effect::MagnetizationTilt {
                    rotation_deg: Some(rv), ..
                } => {
                    finite("magnetization_tilt", rv)?;
                    m.magnetization = rotation_from_deg(rv) * Vector3::z();
                }
                Effect::MagnetizationTilt { tilt_deg, axis, .. } => {
                    finite("magnetization_tilt", &[*tilt_deg])?;
                    finite("magnetization_tilt", axis)?;
                    let a = Vector3::from(*axis);
                    if a.norm() == 0.0 {
                        return Err(invalid("magnetization_tilt", "axis must be non-zero".into()));
                    }
                    let rot = Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(a), tilt_deg.to_radians());
                    m.magnetization = rot * Vector3::z();
                }
                Effect::MarkerOffset { offset_mm } => {
                    finite("marker_offset", offset_mm)?;
                    m.marker = Some(Vector3::from(*offset_mm));
                }
                Effect::SoftIronImage { plane_z_mm, strength } => {
                    finite("soft_iron_image", &[*plane_z_mm, *strength])?;
                    if !(0.0..1.0).contains(strength) {
                        return Err(invalid(
                            "soft_iron_image",
                            format!("strength (µr−1)/(µr+1) must be in [0, 1), got {strength}"),
                        ));
                    }
                    m.image = Some((*plane_z_mm, *strength));
                }
                Effect::Saturation { range_uT, sensors } => {
                    if !(range_uT.is_finite() && *range_uT > 0.0) {
                        return Err(invalid(
                            "saturation",
                            format!("range_uT must be finite and > 0, got {range_uT}"),
                        ));
                    }
                    if let Some(&bad) = sensors.iter().find(|&&s| s >= n) {
                        return Err(invalid("saturation", format!("sensor {bad} out of range (N = {n})")));
                    }
                    m.saturation.push((*range_uT, sensors.clone()));
                }
                Effect::FaultySensor {
                    sensor,
                    axis,
                    kind,
                    value_uT,
                    with_axis,
                } => {
                    if *sensor >= n || *axis > 2 {
                        return Err(invalid(
                            "faulty_sensor",
                            format!("sensor {sensor} / axis {axis} out of range (N = {n}, axes 0..2)"),
                        ));
                    }
                    let w = match (kind, with_axis) {
                        (FaultKind::Swap, Some(w)) if *w <= 2 && w != axis => *w,
                        (FaultKind::Swap, _) => {
                            return Err(invalid(
                                "faulty_sensor",
                                "a swap needs with_axis in 0..2, other than axis".into(),
                            ))
                        }
                        _ => *axis,
                    };
                    finite("faulty_sensor", &[*value_uT])?;
                    m.faults.push(Fault {
                        sensor: *sensor,
                        axis: *axis,
                        kind: *kind,
                        value: *value_uT,
                        with_axis: w,
                    });
                }
                Effect::TimeLag { lag_s } => {
                    finite("time_lag", &[*lag_s])?;
                    m.lag = *lag_s;
                }
                Effect::OffsetDrift { rate_uT_per_s, t_ref_s } => {
                    finite("offset_drift", rate_uT_per_s)?;
                    m.drift = Some((Vector3::from(*rate_uT_per_s), *t_ref_s));
                }
            }
        }
        for i in 0..n {
            let a = misalign.as_ref().map(|v| v[i]).unwrap_or_else(Matrix3::identity);
            let g = gains.as_ref().map(|v| v[i]).unwrap_or_else(|| Vector3::repeat(1.0));
            m.response[i] = Matrix3::from_diagonal(&g) * a;
        }
        Ok(m)
    }

    /// Number of sensors.
    pub fn n_sensors(&self) -> usize {
        self.sensors.len()
    }

    fn source_field(&self, r: &Vector3<f64>, u: &Vector3<f64>, k: f64) -> Vector3<f64> {
        match self.body {
            None => {
                let (e1, e2) = tangent_basis(u);
                let dir = Matrix3::from_columns(&[e1, e2, *u]) * self.magnetization;
                dipole_field(r, &dir, k)
            }
            Some(body) => BodySource {
                body,
                magnetization: self.magnetization,
            }
            .field(r, u, k),
        }
    }

    /// Magnet centre and axis in the array frame for a reference pose.
    pub fn array_frame_pose(&self, p_ref: &Vector3<f64>, u_ref: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
        let mut p = *p_ref;
        if let Some(off) = self.marker {
            let (e1, e2) = tangent_basis(u_ref);
            p -= Matrix3::from_columns(&[e1, e2, *u_ref]) * off;
        }
        (
            self.array_rot * p + self.array_shift,
            (self.array_rot * u_ref).normalize(),
        )
    }

    /// Source part of one frame: the field of the magnet (and its soft-iron
    /// image) at the true sensing points, in array axes, before the
    /// environment and the sensor response.
    pub fn source_frame(&self, p_ref: &Vector3<f64>, u_ref: &Vector3<f64>, out: &mut [Vector3<f64>]) {
        for (i, o) in out.iter_mut().enumerate().take(self.sensors.len()) {
            *o = self.source_sensor(p_ref, u_ref, i);
        }
    }

    /// Source part at sensor `i` alone (see [`ForwardModel::source_frame`]).
    fn source_sensor(&self, p_ref: &Vector3<f64>, u_ref: &Vector3<f64>, i: usize) -> Vector3<f64> {
        let (p, u) = self.array_frame_pose(p_ref, u_ref);
        let k = self.strength;
        let s = &self.sensors[i];
        let mut b = self.source_field(&(s - p), &u, k);
        if let Some((zp, si)) = self.image {
            if si != 0.0 {
                let pi = Vector3::new(p.x, p.y, 2.0 * zp - p.z);
                let ui = Vector3::new(u.x, u.y, -u.z);
                b += self.source_field(&(s - pi), &ui, si * k);
            }
        }
        b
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
        if i >= n || fields.len() != poses.len() * n {
            return Err(invalid("fields", format!("sensor {i} of {n}, {} fields", fields.len())));
        }
        fields.par_chunks_mut(n).enumerate().for_each(|(k, o)| {
            let (p, u) = if self.lag != 0.0 {
                interpolate_pose(poses, t, t[k] - self.lag)
            } else {
                (poses[k].position, poses[k].axis)
            };
            o[i] = self.source_sensor(&p, &u, i);
        });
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
            let b = out[i] + self.background + self.gradient * s;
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

    /// Readings of one frame for the reference pose `(p, u)` at time `t`.
    pub fn predict_frame(&self, p_ref: &Vector3<f64>, u_ref: &Vector3<f64>, t: f64, t0: f64, out: &mut [Vector3<f64>]) {
        self.source_frame(p_ref, u_ref, out);
        self.respond_frame(t, t0, out);
    }

    /// Whether a parameter of this effect acts on the source part (and so
    /// needs the magnet's field re-evaluated when it changes).
    pub fn acts_on_source(name: &str) -> bool {
        !matches!(
            name,
            "background_field"
                | "field_gradient"
                | "sensor_offset"
                | "sensor_gain"
                | "sensor_misalignment"
                | "offset_drift"
                | "faulty_sensor"
                | "saturation"
        )
    }

    /// The source part (T·N) for all frames, see [`ForwardModel::source_frame`].
    pub fn source_fields(&self, poses: &[PoseState], t: &[f64]) -> Result<Vec<Vector3<f64>>> {
        self.check_times(poses, t)?;
        let n = self.n_sensors();
        let mut out = vec![Vector3::zeros(); poses.len() * n];
        out.par_chunks_mut(n).enumerate().for_each(|(k, o)| {
            let (p, u) = if self.lag != 0.0 {
                interpolate_pose(poses, t, t[k] - self.lag)
            } else {
                (poses[k].position, poses[k].axis)
            };
            self.source_frame(&p, &u, o);
        });
        if let Some(bad) = out.iter().position(|b| b.iter().any(|v| !v.is_finite())) {
            let s = self.sensors[bad % n];
            return Err(Error::InsideMagnet {
                point_mm: [s.x, s.y, s.z],
            });
        }
        Ok(out)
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
        if poses.len() != t.len() {
            return Err(Error::Shape {
                arg: "t",
                expected: format!("({},)", poses.len()),
                got: format!("({},)", t.len()),
            });
        }
        if let Some(i) = t.iter().position(|v| !v.is_finite()) {
            return Err(Error::NonFinite {
                arg: "t",
                what: "times",
                index: i,
            });
        }
        if self.lag != 0.0 && t.windows(2).any(|w| w[1] < w[0]) {
            return Err(invalid("t", "time_lag needs frames in time order".into()));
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
}

/// Pose at time `tq` along the frames: linear in position, slerp on the axis.
fn interpolate_pose(poses: &[PoseState], t: &[f64], tq: f64) -> (Vector3<f64>, Vector3<f64>) {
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
    (a.position * (1.0 - w) + b.position * w, slerp(&a.axis, &b.axis, w))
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

impl ForwardModel {
    /// Inverse of [`ForwardModel::array_frame_pose`]: the reference pose (of
    /// the marker, when there is a marker offset) of a magnet at `p`, `u` in
    /// the array frame.
    pub fn reference_pose(&self, p: &Vector3<f64>, u: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
        let rt = self.array_rot.transpose();
        let u_ref = (rt * u).normalize();
        let mut p_ref = rt * (p - self.array_shift);
        if let Some(off) = self.marker {
            let (e1, e2) = tangent_basis(&u_ref);
            p_ref += Matrix3::from_columns(&[e1, e2, u_ref]) * off;
        }
        (p_ref, u_ref)
    }
}
