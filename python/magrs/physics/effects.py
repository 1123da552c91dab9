"""The effects catalogue: the physics a real rig adds to the nominal model.

Each class is one term of docs/formats.md section 3, with its parameters
named and in the units of their names, and it is the one place that says
what the term is: besides its parameters it carries how the diagnosis fits it
(:attr:`Effect.fit`: the free parameters with their units, neutral values
and finite-difference steps, per sensor where relevant), what it needs to be
seen (reference poses, time, motion), its plausibility limits, how it is
reported, which effects it is confounded with or can be replaced by, and how
a plausible random instance is drawn. :data:`CATALOGUE` is the registry
built from these classes; adding an effect is one class here (plus its Rust
term). Terms compose in any subset; the Rust core evaluates them (``rust/src``
documents the order in which they act). Pass them to :func:`magrs.simulate`
(``effects=[...]``)::

    fx = [magrs.effects.BackgroundField([18.0, -4.0, -42.0]),
          magrs.effects.SensorGain.random(rig, sigma=0.02, seed=1)]
    B = magrs.simulate(rig, poses, model="exact", effects=fx, noise=True)

Conventions:

* magnet frame (FORMAT 1a; ``marker_offset``, ``magnetization_tilt``): the
  frame's reference orientation (``/frames/orientation``) where given, else the
  shortest-arc frame ``[e1, e2, u]`` of the reference axis ``u``,
  ``e1 = x − (u_x/(1+u_z))(z+u)``, ``e2 = y − (u_y/(1+u_z))(z+u)``
  (``magrs_core::geometry::magnet_frame``);
* ``array_pose``: ``x_array = R x_ref + t``, ``R`` from the rotation vector
  ``rotation_deg`` (degrees); the magnet frame turns with it;
* response: ``reading = diag(gain) · matrix · R_iᵀ B + offset + drift`` (``R_i``
  the sensor's orientation: readings in the sensor's own axes);
* ``soft_iron_image.strength`` is ``κ = (µr − 1)/(µr + 1)`` of the half-space;
  the image of a moment ``m`` is ``κ (−m_x, −m_y, m_z)`` at the mirrored centre.

The fitting representation (:attr:`Effect.fit`) is what the core takes for a
fit and may differ from the reported one: ``field_gradient`` is fitted by its
five free components, ``sensor_misalignment`` by a rotation vector per sensor
and ``magnetization_tilt`` by a rotation vector; :meth:`Effect.report` turns
fitted parameters into the section 3 ones.
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any, ClassVar, Optional, Union

import numpy as np

from .._rigmath import rotation_angle_deg
from ..errors import MagrsError
from ..rig import Rig

Seed = Union[int, np.random.Generator, None]
ArrayLike = Union[Sequence[Any], np.ndarray]
"""A vector, (N, 3) or (N, 3, 3) array, as nested lists or a NumPy array."""


def _rng(seed: Seed) -> np.random.Generator:
    return seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)


def _list(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (list, tuple)):
        return [_list(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


def _norm(v: Any, axis: Optional[int] = None) -> Any:
    return np.linalg.norm(np.asarray(v, dtype=float), axis=axis)


@dataclass(frozen=True)
class Param:
    """One block of an effect's fitted parameters, in the fitting representation.

    Attributes
    ----------
    key : str
        The key in the effect's ``params`` (JSON pointer ``/effects/k/params/key/...``).
    unit : str
        Unit of every element (``"1"``: dimensionless).
    neutral : float
        Value of every element at which the fit starts (the effect then leaves
        the model unchanged, except where noted by the effect).
    step : float
        Forward-difference step of the Jacobian, in ``unit``.
    shape : tuple of int
        Shape of the block (``()``: a scalar), per sensor when ``per_sensor``.
    per_sensor : bool
        One block per sensor: the value has shape ``(N,) + shape``.
    free : tuple of int, optional
        Indices of the last axis that are fitted (default: all).
    """

    key: str
    unit: str
    neutral: float
    step: float
    shape: tuple[int, ...] = ()
    per_sensor: bool = False
    free: Optional[tuple[int, ...]] = None

    def value(self, n_sensors: int) -> Any:
        """The neutral value as JSON-ready nested lists (a float for a scalar)."""
        shape = ((n_sensors,) if self.per_sensor else ()) + self.shape
        return float(self.neutral) if not shape else np.full(shape, float(self.neutral)).tolist()

    def paths(self, n_sensors: int) -> list[tuple[str, float]]:
        """``(pointer suffix, step)`` of every free element, sensor-major."""
        dims: list[Sequence[int]] = [range(n_sensors)] if self.per_sensor else []
        dims += [range(d) for d in self.shape[:-1]]
        if self.shape:
            dims.append(self.free if self.free is not None else range(self.shape[-1]))
        return [("/".join([self.key, *map(str, idx)]), self.step) for idx in itertools.product(*dims)]


_STRENGTH_DISTANCE_NOTE = (
    "magnet strength and distance trade off in part (a weaker magnet looks farther away): the marginal "
    "uncertainties given count that"
)


class Effect:
    """Base of the catalogue terms: ``name`` plus typed ``params``, and the
    class-level description of the term the diagnosis works from."""

    name: ClassVar[str] = ""
    left_out: ClassVar[str] = ""
    """What physics the nominal model left out, in plain language (the report's
    "what physics was left out"; :meth:`what_was_left_out`)."""
    per_sensor: ClassVar[tuple[str, ...]] = ()
    """Parameters (dataclass fields) with one entry per sensor."""
    fit: ClassVar[tuple[Param, ...]] = ()
    """Free parameters of a fit, in the fitting representation (empty: nothing to fit)."""
    candidate: ClassVar[bool] = True
    """Screened by the diagnosis's selection (False: found by a detector of its own, e.g. clipping)."""
    needs_reference: ClassVar[bool] = False
    """Only seen against reference poses (it moves the magnet against their frame)."""
    needs_time: ClassVar[bool] = False
    """Only seen over a recording at least a second long."""
    needs_motion: ClassVar[bool] = False
    """Only seen in a moving (dynamic) recording."""
    sets_reference_frame: ClassVar[bool] = False
    """A calibrated model holding it localises in the frame of the reference poses."""
    magnet_dependent: ClassVar[bool] = False
    """It describes the magnet itself (body, strength, magnetisation, the tracked
    point on it): a model of K > 1 magnets refuses it (the core's
    ``MAGNET_DEPENDENT``), and the diagnosis of a K-magnet recording does not try it."""
    concentrated_by_nature: ClassVar[bool] = False
    """Its improvement may sit at a few sensors by its nature (per-sensor offsets,
    a small object near some sensors): the diagnosis accepts such a term without
    the concentration penalty it gives a global term whose gain is a partial fit
    at a few sensors (:func:`magrs.diagnose.select.concentration_limit`)."""
    confounded_with: ClassVar[tuple[str, ...]] = ()
    """Catalogue effects the data cannot tell apart from this one (in part)."""
    simpler: ClassVar[tuple[tuple[str, ...], ...]] = ()
    """Cheaper sets of effects that may explain the data as well as this costly one
    (after selection they replace it when they do by BIC)."""
    amplitude: ClassVar[Optional[str]] = None
    """A scalar parameter the term is linear in from zero (its size; chi V of
    ``local_iron``, the plane strength of ``soft_iron_image``): the diagnosis
    ranks a long grid of :meth:`starts` by the closed-form fit of this
    parameter alone and screens only the best few."""
    in_default_draw: ClassVar[bool] = True
    """Drawn by :func:`random_effects` when no ``names`` are given (the terms
    added with the real-array catalogue of FORMAT section 3 are drawn only by
    name, so that the seeded draws of earlier releases repeat)."""

    @classmethod
    def what_was_left_out(cls) -> str:
        """:attr:`left_out`, else the first line of the class docstring."""
        if cls.left_out:
            return cls.left_out
        return (cls.__doc__ or cls.name).strip().splitlines()[0]

    # ---------------------------------------------------------- instances
    def params(self) -> dict[str, Any]:
        """Parameters as JSON-ready values (docs/formats.md section 3 names)."""
        return {f.name: _list(getattr(self, f.name)) for f in fields(self)}  # type: ignore[arg-type]

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "params": self.params()}

    def confined_to(self) -> list[int]:
        """Sensor indices the effect is confined to (empty: all)."""
        return []

    def check(self, n_sensors: int) -> None:
        """Raise :class:`MagrsError` if the parameters do not fit N sensors."""
        for key in self.per_sensor:
            v = np.asarray(getattr(self, key), dtype=np.float64)
            if v.ndim < 2 or len(v) != n_sensors:
                raise MagrsError(f"{self.name}.{key}: expected {n_sensors} sensors, got shape {v.shape}")

    # ---------------------------------------------------------- the term, for the diagnosis
    @classmethod
    def dynamic_only(cls) -> bool:
        """Seen only with time or motion (not drawn for static recordings)."""
        return cls.needs_time or cls.needs_motion

    @classmethod
    def start_params(cls, rig: Rig, nominal: str = "dipole") -> Optional[dict[str, Any]]:
        """Parameters (fitting representation) a fit starts from: the neutral
        value of every :attr:`fit` block; None when the effect is not a
        candidate for ``rig`` and the ``nominal`` source model."""
        if not cls.candidate:
            return None
        return {p.key: p.value(rig.n_sensors) for p in cls.fit}

    @classmethod
    def starts(cls, rig: Rig, nominal: str = "dipole") -> list[dict[str, Any]]:
        """Starting parameter sets (fitting representation) the diagnosis tries
        before a fit: :meth:`start_params` alone, unless the term has a
        parameter whose gradient vanishes at its neutral value (the depth of a
        plane of zero strength, the lag of a still magnet); such a term gives a
        grid, and the diagnosis starts from the set that one Gauss–Newton step
        improves most. Empty when the effect is not a candidate."""
        p = cls.start_params(rig, nominal)
        return [] if p is None else [p]

    @classmethod
    def clamp(cls, params: dict[str, Any]) -> dict[str, Any]:
        """Parameters (fitting representation) moved into the plausible range
        where a trial step left it (the diagnosis's grid starts); unchanged by default."""
        return params

    @classmethod
    def free(cls, rig: Rig) -> list[tuple[str, float]]:
        """``(JSON pointer suffix under params, finite-difference step)`` of every free parameter."""
        return [path for p in cls.fit for path in p.paths(rig.n_sensors)]

    @classmethod
    def implausible(cls, params: dict[str, Any]) -> Optional[str]:
        """Why fitted parameters (fitting representation) are not physical, or None."""
        return None

    @classmethod
    def report(cls, params: dict[str, Any]) -> dict[str, Any]:
        """Fitted parameters (fitting representation) as docs/formats.md section 3 parameters."""
        return dict(params)

    @classmethod
    def masked_axes(cls, params: dict[str, Any]) -> list[tuple[int, int]]:
        """``(sensor, axis)`` pairs a calibrated model holding the term leaves out of every fit."""
        return []

    @classmethod
    def blind_note(cls, params: dict[str, Any]) -> Optional[str]:
        """What blind data (no reference poses) cannot fix about the fitted term, or None."""
        return None

    @classmethod
    def param_errors(cls, fitted: dict[str, Any], truth: dict[str, Any]) -> dict[str, float]:
        """Errors of reported parameters ``fitted`` against ``truth`` (both
        section 3), keyed ``name[_what]_unit`` (empty: not scored)."""
        return {}

    @classmethod
    def draw(cls, rig: Rig, rng: np.random.Generator, sign: float) -> Effect:
        """A random instance with physically plausible sizes (see :func:`draw_effect`)."""
        raise NotImplementedError(cls.name)


@dataclass
class BackgroundField(Effect):
    """Uniform ambient (geomagnetic) field, uT."""

    field_uT: ArrayLike
    name: ClassVar[str] = "background_field"
    left_out: ClassVar[str] = (
        "the simulation had no ambient field: the Earth's field and the steady fields of the room add the "
        "same vector to every sensor"
    )
    fit: ClassVar[tuple[Param, ...]] = (Param("field_uT", "uT", 0.0, 1e-2, (3,)),)
    confounded_with: ClassVar[tuple[str, ...]] = ("sensor_offset",)

    @classmethod
    def implausible(cls, params: dict[str, Any]) -> Optional[str]:
        return "larger than 1000 uT" if _norm(params["field_uT"]) > 1000 else None

    @classmethod
    def param_errors(cls, fitted: dict[str, Any], truth: dict[str, Any]) -> dict[str, float]:
        return {cls.name + "_uT": float(_norm(np.subtract(fitted["field_uT"], truth["field_uT"])))}

    @classmethod
    def draw(cls, rig: Rig, rng: np.random.Generator, sign: float) -> Effect:
        return BackgroundField(rng.normal(0.0, 30.0, 3))


@dataclass
class FieldGradient(Effect):
    """Linear ambient gradient about the array origin, uT/mm (traceless, symmetric)."""

    gradient_uT_per_mm: ArrayLike
    name: ClassVar[str] = "field_gradient"
    left_out: ClassVar[str] = (
        "the ambient field was taken as uniform, but it changes across the array (a nearby steel structure or"
        " cable), by a fixed amount per millimetre"
    )
    # fitted by its five free components (xx, yy, xy, xz, yz)
    fit: ClassVar[tuple[Param, ...]] = (Param("components_uT_per_mm", "uT/mm", 0.0, 1e-4, (5,)),)
    confounded_with: ClassVar[tuple[str, ...]] = ("sensor_offset",)

    @staticmethod
    def from_components(gxx: float, gyy: float, gxy: float, gxz: float, gyz: float) -> FieldGradient:
        """The five free components of a traceless symmetric gradient."""
        return FieldGradient([[gxx, gxy, gxz], [gxy, gyy, gyz], [gxz, gyz, -gxx - gyy]])

    @classmethod
    def report(cls, params: dict[str, Any]) -> dict[str, Any]:
        if "components_uT_per_mm" not in params:
            return dict(params)
        xx, yy, xy, xz, yz = params["components_uT_per_mm"]
        return {"gradient_uT_per_mm": [[xx, xy, xz], [xy, yy, yz], [xz, yz, -xx - yy]]}

    @classmethod
    def param_errors(cls, fitted: dict[str, Any], truth: dict[str, Any]) -> dict[str, float]:
        d = np.abs(np.subtract(fitted["gradient_uT_per_mm"], truth["gradient_uT_per_mm"]))
        return {cls.name + "_uT_per_mm": float(d.max())}

    @classmethod
    def draw(cls, rig: Rig, rng: np.random.Generator, sign: float) -> Effect:
        return FieldGradient.from_components(*rng.normal(0.0, 0.05, 5))


@dataclass
class SensorOffset(Effect):
    """Per-sensor hard-iron offsets, uT, (N, 3)."""

    offset_uT: ArrayLike
    name: ClassVar[str] = "sensor_offset"
    left_out: ClassVar[str] = (
        "each sensor's own constant offset (hard iron on the board or in the package) was not subtracted"
    )
    per_sensor: ClassVar[tuple[str, ...]] = ("offset_uT",)
    fit: ClassVar[tuple[Param, ...]] = (Param("offset_uT", "uT", 0.0, 1e-2, (3,), per_sensor=True),)
    # hard iron sits at some sensors and not at others: offsets at three sensors are a whole explanation
    concentrated_by_nature: ClassVar[bool] = True
    # a background seen through sensor gains looks like per-sensor offsets to a greedy search
    simpler: ClassVar[tuple[tuple[str, ...], ...]] = (
        ("background_field",),
        ("field_gradient",),
        ("background_field", "field_gradient"),
    )

    @staticmethod
    def random(rig: Rig, sigma_uT: float = 5.0, seed: Seed = None) -> SensorOffset:
        return SensorOffset(_rng(seed).normal(0.0, sigma_uT, size=(rig.n_sensors, 3)))

    @classmethod
    def param_errors(cls, fitted: dict[str, Any], truth: dict[str, Any]) -> dict[str, float]:
        return {cls.name + "_uT": float(np.median(np.abs(np.subtract(fitted["offset_uT"], truth["offset_uT"]))))}

    @classmethod
    def draw(cls, rig: Rig, rng: np.random.Generator, sign: float) -> Effect:
        return SensorOffset.random(rig, float(rng.uniform(2.0, 10.0)), rng)


@dataclass
class SensorGain(Effect):
    """Per-sensor per-axis scale, (N, 3)."""

    gain: ArrayLike
    name: ClassVar[str] = "sensor_gain"
    left_out: ClassVar[str] = (
        "each sensor axis was taken to read exactly 1 uT per uT; the real axes read a few per cent more or less"
    )
    per_sensor: ClassVar[tuple[str, ...]] = ("gain",)
    fit: ClassVar[tuple[Param, ...]] = (Param("gain", "1", 1.0, 1e-5, (3,), per_sensor=True),)
    confounded_with: ClassVar[tuple[str, ...]] = ("moment_scale",)
    simpler: ClassVar[tuple[tuple[str, ...], ...]] = (("moment_scale",),)

    @staticmethod
    def random(rig: Rig, sigma: float = 0.03, seed: Seed = None) -> SensorGain:
        return SensorGain(1.0 + _rng(seed).normal(0.0, sigma, size=(rig.n_sensors, 3)))

    @classmethod
    def implausible(cls, params: dict[str, Any]) -> Optional[str]:
        g = np.asarray(params["gain"], dtype=float)
        return "gain outside [0.5, 2]" if np.any((g < 0.5) | (g > 2.0)) else None

    @classmethod
    def blind_note(cls, params: dict[str, Any]) -> Optional[str]:
        return _STRENGTH_DISTANCE_NOTE

    @classmethod
    def param_errors(cls, fitted: dict[str, Any], truth: dict[str, Any]) -> dict[str, float]:
        return {cls.name: float(np.median(np.abs(np.subtract(fitted["gain"], truth["gain"]))))}

    @classmethod
    def draw(cls, rig: Rig, rng: np.random.Generator, sign: float) -> Effect:
        return SensorGain.random(rig, float(rng.uniform(0.02, 0.06)), rng)


@dataclass
class SensorMisalignment(Effect):
    """Per-sensor response matrix (rows: the real sensing axes), (N, 3, 3)."""

    matrix: ArrayLike
    name: ClassVar[str] = "sensor_misalignment"
    left_out: ClassVar[str] = (
        "each sensor's axes were taken as the array axes; the real chips sit slightly rotated on the board"
    )
    per_sensor: ClassVar[tuple[str, ...]] = ("matrix",)
    # fitted as a rotation vector of each sensor's axes, degrees
    fit: ClassVar[tuple[Param, ...]] = (Param("rotation_deg", "deg", 0.0, 1e-3, (3,), per_sensor=True),)
    # every sensor turned alike: on a small array that is the array frame turned against the reference frame
    simpler: ClassVar[tuple[tuple[str, ...], ...]] = (("array_pose",),)

    @staticmethod
    def random(rig: Rig, sigma_deg: float = 1.0, seed: Seed = None) -> SensorMisalignment:
        """Small random rotations of each sensor's axes."""
        rng = _rng(seed)
        mats = []
        for _ in range(rig.n_sensors):
            rv = np.radians(rng.normal(0.0, sigma_deg, size=3))
            mats.append(_rotation(rv))
        return SensorMisalignment(np.array(mats))

    @classmethod
    def implausible(cls, params: dict[str, Any]) -> Optional[str]:
        return "axis rotation above 15 deg" if np.any(_norm(params["rotation_deg"], axis=1) > 15) else None

    @classmethod
    def report(cls, params: dict[str, Any]) -> dict[str, Any]:
        if "rotation_deg" not in params:
            return dict(params)
        return {
            "matrix": [_rotation(np.radians(np.asarray(rv, dtype=float))).tolist() for rv in params["rotation_deg"]]
        }

    @classmethod
    def param_errors(cls, fitted: dict[str, Any], truth: dict[str, Any]) -> dict[str, float]:
        return {cls.name: float(np.median(np.abs(np.subtract(fitted["matrix"], truth["matrix"]))))}

    @classmethod
    def draw(cls, rig: Rig, rng: np.random.Generator, sign: float) -> Effect:
        return SensorMisalignment.random(rig, float(rng.uniform(1.0, 3.0)), rng)


@dataclass
class SensorPosition(Effect):
    """Sensing points off their nominal positions, mm, (N, 3)."""

    delta_mm: ArrayLike
    name: ClassVar[str] = "sensor_position"
    left_out: ClassVar[str] = (
        "the sensing points were taken at their nominal places; the real ones sit off them (placement error, "
        "die height in the package)"
    )
    per_sensor: ClassVar[tuple[str, ...]] = ("delta_mm",)
    fit: ClassVar[tuple[Param, ...]] = (Param("delta_mm", "mm", 0.0, 1e-3, (3,), per_sensor=True),)
    confounded_with: ClassVar[tuple[str, ...]] = ("array_pose",)
    # blind: scaling the whole layout (sensors and poses) by s is a moment scale of s^-3
    simpler: ClassVar[tuple[tuple[str, ...], ...]] = (("moment_scale",),)

    @staticmethod
    def common_height(rig: Rig, dz_mm: float) -> SensorPosition:
        """All sensing points shifted by ``dz_mm`` in z (e.g. the die height in the package)."""
        d = np.zeros((rig.n_sensors, 3))
        d[:, 2] = dz_mm
        return SensorPosition(d)

    @classmethod
    def implausible(cls, params: dict[str, Any]) -> Optional[str]:
        return "sensor moved by more than 10 mm" if np.any(_norm(params["delta_mm"], axis=1) > 10) else None

    @classmethod
    def blind_note(cls, params: dict[str, Any]) -> Optional[str]:
        shift = np.mean(np.asarray(params["delta_mm"], dtype=float), 0)
        return (
            "a common displacement of every sensor equals a translation of every pose: the fitted sensor "
            f"displacements carry a mean of ({shift[0]:.2f}, {shift[1]:.2f}, {shift[2]:.2f}) mm that the data "
            "cannot confirm; positions are known up to that common shift (and a uniform scaling of the "
            "layout is a moment scale)"
        )

    @classmethod
    def param_errors(cls, fitted: dict[str, Any], truth: dict[str, Any]) -> dict[str, float]:
        d = _norm(np.subtract(fitted["delta_mm"], truth["delta_mm"]), axis=1)
        return {cls.name + "_mm": float(np.median(d))}

    @classmethod
    def draw(cls, rig: Rig, rng: np.random.Generator, sign: float) -> Effect:
        d = rng.normal(0.0, 0.8, size=(rig.n_sensors, 3))
        d[:, 2] += rng.uniform(-2.0, 2.0)
        return SensorPosition(d)


@dataclass
class ArrayPose(Effect):
    """Array frame rotated/shifted against the reference-pose frame."""

    rotation_deg: ArrayLike
    translation_mm: ArrayLike
    name: ClassVar[str] = "array_pose"
    left_out: ClassVar[str] = (
        "the array was taken to sit exactly in the frame of the reference poses; it is rotated or shifted against it"
    )
    fit: ClassVar[tuple[Param, ...]] = (
        Param("rotation_deg", "deg", 0.0, 1e-3, (3,)),
        Param("translation_mm", "mm", 0.0, 1e-3, (3,)),
    )
    needs_reference: ClassVar[bool] = True
    sets_reference_frame: ClassVar[bool] = True

    @classmethod
    def implausible(cls, params: dict[str, Any]) -> Optional[str]:
        if _norm(params["rotation_deg"]) > 15 or _norm(params["translation_mm"]) > 30:
            return "rotation above 15 deg or shift above 30 mm"
        return None

    @classmethod
    def param_errors(cls, fitted: dict[str, Any], truth: dict[str, Any]) -> dict[str, float]:
        return {
            cls.name + "_rot_deg": float(_norm(np.subtract(fitted["rotation_deg"], truth["rotation_deg"]))),
            cls.name + "_shift_mm": float(_norm(np.subtract(fitted["translation_mm"], truth["translation_mm"]))),
        }

    @classmethod
    def draw(cls, rig: Rig, rng: np.random.Generator, sign: float) -> Effect:
        return ArrayPose(rng.normal(0.0, 1.5, 3), rng.normal(0.0, 2.0, 3))


@dataclass
class MomentScale(Effect):
    """Magnet strength relative to nominal."""

    scale: float
    name: ClassVar[str] = "moment_scale"
    left_out: ClassVar[str] = (
        "the magnet was taken at its nominal strength; the real one is stronger or weaker (remanence, size "
        "tolerance, temperature)"
    )
    fit: ClassVar[tuple[Param, ...]] = (Param("scale", "1", 1.0, 1e-6),)
    magnet_dependent: ClassVar[bool] = True

    @classmethod
    def implausible(cls, params: dict[str, Any]) -> Optional[str]:
        return "scale outside [0.5, 2]" if not 0.5 <= float(params["scale"]) <= 2.0 else None

    @classmethod
    def blind_note(cls, params: dict[str, Any]) -> Optional[str]:
        return _STRENGTH_DISTANCE_NOTE

    @classmethod
    def param_errors(cls, fitted: dict[str, Any], truth: dict[str, Any]) -> dict[str, float]:
        return {cls.name: abs(fitted["scale"] - truth["scale"])}

    @classmethod
    def draw(cls, rig: Rig, rng: np.random.Generator, sign: float) -> Effect:
        return MomentScale(float(1.0 + sign * rng.uniform(0.04, 0.12)))


@dataclass
class FiniteMagnetSize(Effect):
    """The real magnet body (exact field) instead of a point dipole."""

    shape: str
    inner_radius_mm: float = 0.0
    outer_radius_mm: float = 0.0
    length_mm: float = 0.0
    model: str = "exact"
    name: ClassVar[str] = "finite_magnet_size"
    left_out: ClassVar[str] = (
        "the magnet was modelled as a point dipole; near the array the field of its real body differs"
    )
    magnet_dependent: ClassVar[bool] = True

    @staticmethod
    def of(rig: Rig) -> FiniteMagnetSize:
        m = rig.magnet
        if m.shape == "dipole":
            raise MagrsError("finite_magnet_size: the rig's magnet is a point dipole (no body)")
        return FiniteMagnetSize(
            m.shape, m.inner_radius_mm if m.shape == "ring" else 0.0, m.outer_radius_mm, m.length_mm
        )

    @classmethod
    def start_params(cls, rig: Rig, nominal: str = "dipole") -> Optional[dict[str, Any]]:
        """The rig's magnet body (nothing to fit); a candidate only when the
        magnet has a body and the nominal source is a point dipole."""
        if rig.magnet.shape == "dipole" or nominal != "dipole":
            return None
        return FiniteMagnetSize.of(rig).params()

    @classmethod
    def draw(cls, rig: Rig, rng: np.random.Generator, sign: float) -> Effect:
        return FiniteMagnetSize.of(rig)


@dataclass
class MagnetizationTilt(Effect):
    """Magnetisation rotated by ``tilt_deg`` about ``axis`` (magnet frame)."""

    tilt_deg: float
    axis: ArrayLike
    name: ClassVar[str] = "magnetization_tilt"
    left_out: ClassVar[str] = (
        "the magnet was taken as magnetised along its body axis; its magnetisation is tilted against it"
    )
    # fitted as a rotation vector in the magnet frame [e1, e2, u]; a turn about u changes nothing
    fit: ClassVar[tuple[Param, ...]] = (Param("rotation_deg", "deg", 0.0, 1e-3, (3,), free=(0, 1)),)
    magnet_dependent: ClassVar[bool] = True
    needs_reference: ClassVar[bool] = True

    @classmethod
    def starts(cls, rig: Rig, nominal: str = "dipole") -> list[dict[str, Any]]:
        """No tilt, and 3 deg of tilt about four axes 90 deg apart (the axis of a
        tilt is undefined at zero tilt)."""
        if cls.start_params(rig, nominal) is None:
            return []
        ring = [[3.0 * math.cos(a), 3.0 * math.sin(a), 0.0] for a in np.arange(4) * (math.pi / 2)]
        return [{"rotation_deg": [0.0, 0.0, 0.0]}] + [{"rotation_deg": rv} for rv in ring]

    @classmethod
    def clamp(cls, params: dict[str, Any]) -> dict[str, Any]:
        rv = np.asarray(params["rotation_deg"], dtype=float)
        n = float(np.linalg.norm(rv))
        return dict(params, rotation_deg=(rv * min(1.0, 20.0 / n) if n > 0 else rv).tolist())

    @classmethod
    def implausible(cls, params: dict[str, Any]) -> Optional[str]:
        return "tilt above 20 deg" if _norm(params["rotation_deg"]) > 20 else None

    @classmethod
    def report(cls, params: dict[str, Any]) -> dict[str, Any]:
        if "rotation_deg" not in params:
            return dict(params)
        rv = np.asarray(params["rotation_deg"], dtype=float)
        t = float(np.linalg.norm(rv))
        return {"tilt_deg": t, "axis": (rv / t).tolist() if t > 0 else [1.0, 0.0, 0.0]}

    @classmethod
    def param_errors(cls, fitted: dict[str, Any], truth: dict[str, Any]) -> dict[str, float]:
        return {cls.name + "_deg": abs(fitted["tilt_deg"] - truth["tilt_deg"])}

    @classmethod
    def draw(cls, rig: Rig, rng: np.random.Generator, sign: float) -> Effect:
        phi = rng.uniform(0, 2 * np.pi)
        return MagnetizationTilt(float(rng.uniform(2.0, 6.0)), [float(np.cos(phi)), float(np.sin(phi)), 0.0])


@dataclass
class MarkerOffset(Effect):
    """The reference pose is of a marker at ``offset_mm`` in the magnet frame."""

    offset_mm: ArrayLike
    name: ClassVar[str] = "marker_offset"
    left_out: ClassVar[str] = (
        "the reference poses were taken as those of the magnet centre; they are of a marker (tracker, "
        "gripper) offset from it"
    )
    fit: ClassVar[tuple[Param, ...]] = (Param("offset_mm", "mm", 0.0, 1e-3, (3,)),)
    magnet_dependent: ClassVar[bool] = True
    needs_reference: ClassVar[bool] = True
    sets_reference_frame: ClassVar[bool] = True

    @classmethod
    def implausible(cls, params: dict[str, Any]) -> Optional[str]:
        return "offset above 30 mm" if _norm(params["offset_mm"]) > 30 else None

    @classmethod
    def param_errors(cls, fitted: dict[str, Any], truth: dict[str, Any]) -> dict[str, float]:
        return {cls.name + "_mm": float(_norm(np.subtract(fitted["offset_mm"], truth["offset_mm"])))}

    @classmethod
    def draw(cls, rig: Rig, rng: np.random.Generator, sign: float) -> Effect:
        return MarkerOffset(rng.normal(0.0, 2.0, 3) + np.array([0.0, 0.0, sign * 3.0]))


@dataclass
class SoftIronImage(Effect):
    """A permeable plane (steel table) at ``plane_z_mm`` under the array."""

    plane_z_mm: float
    strength: float
    name: ClassVar[str] = "soft_iron_image"
    left_out: ClassVar[str] = (
        "the surroundings were taken as empty; a permeable plane (a steel table or plate) under the array "
        "mirrors the magnet and adds its image's field"
    )
    # the fit starts from a weak plane 10 mm under the array (at zero strength the plane height has no effect)
    fit: ClassVar[tuple[Param, ...]] = (
        Param("plane_z_mm", "mm", -10.0, 1e-3),
        Param("strength", "1", 0.02, 1e-5),
    )

    #: Plane depths of the starting grid, mm below the array (the plate's depth
    #: has no gradient at zero strength and a weak one far from the truth).
    START_DEPTHS_MM: ClassVar[tuple[float, ...]] = (3, 5, 7, 10, 14, 19, 25, 32, 40, 50, 62, 76, 92, 110, 135)

    @classmethod
    def starts(cls, rig: Rig, nominal: str = "dipole") -> list[dict[str, Any]]:
        """A grid of plane depths below the lowest sensor, each with a weak plane."""
        if cls.start_params(rig, nominal) is None:
            return []
        z0 = float(rig.sensor_positions[:, 2].min())
        return [{"plane_z_mm": z0 - d, "strength": 0.05} for d in cls.START_DEPTHS_MM]

    @classmethod
    def clamp(cls, params: dict[str, Any]) -> dict[str, Any]:
        """Strength into [0, 0.95], the plane at least 1 mm below the array origin."""
        return dict(
            params,
            strength=float(np.clip(params["strength"], 0.0, 0.95)),
            plane_z_mm=min(float(params["plane_z_mm"]), -1.0),
        )

    @classmethod
    def implausible(cls, params: dict[str, Any]) -> Optional[str]:
        if not (0 <= float(params["strength"]) < 1 and float(params["plane_z_mm"]) < 0):
            return "image strength outside [0, 1) or plane above the array"
        return None

    @classmethod
    def param_errors(cls, fitted: dict[str, Any], truth: dict[str, Any]) -> dict[str, float]:
        return {cls.name + "_strength": abs(fitted["strength"] - truth["strength"])}

    @classmethod
    def draw(cls, rig: Rig, rng: np.random.Generator, sign: float) -> Effect:
        return SoftIronImage(float(rng.uniform(-15.0, -5.0)), float(rng.uniform(0.3, 0.8)))


@dataclass
class Saturation(Effect):
    """Readings clipped at ``±range_uT`` (on ``sensors``; empty: all)."""

    range_uT: float
    sensors: Sequence[int] = ()
    name: ClassVar[str] = "saturation"
    left_out: ClassVar[str] = (
        "the sensors were taken to read any field; real readings stop at the sensor's range (the rail)"
    )
    candidate: ClassVar[bool] = False  # found from the clip level of the readings

    def params(self) -> dict[str, Any]:
        return {"range_uT": float(self.range_uT), "sensors": [int(s) for s in self.sensors]}

    def confined_to(self) -> list[int]:
        return [int(s) for s in self.sensors]

    @classmethod
    def draw(cls, rig: Rig, rng: np.random.Generator, sign: float) -> Effect:
        return Saturation(float(rng.uniform(0.35, 0.7) * rig.sensor.range_uT))


@dataclass
class FaultySensor(Effect):
    """One axis of one sensor ``stuck`` (at ``value_uT``), ``dead``, ``sign_flip``
    or ``swap`` (exchanged with ``with_axis``)."""

    sensor: int
    axis: int
    kind: str
    value_uT: float = 0.0
    with_axis: Optional[int] = None
    name: ClassVar[str] = "faulty_sensor"
    left_out: ClassVar[str] = (
        "every sensor axis was taken to work; one reads stuck, dead, inverted or swapped with another axis"
    )
    KINDS: ClassVar[tuple[str, ...]] = ("stuck", "dead", "sign_flip", "swap")
    candidate: ClassVar[bool] = False  # found by correlating each axis with the nominal prediction

    def params(self) -> dict[str, Any]:
        p: dict[str, Any] = {"sensor": int(self.sensor), "axis": int(self.axis), "kind": self.kind}
        if self.kind == "stuck":
            p["value_uT"] = float(self.value_uT)
        if self.kind == "swap":
            p["with_axis"] = None if self.with_axis is None else int(self.with_axis)
        return p

    def confined_to(self) -> list[int]:
        return [int(self.sensor)]

    def check(self, n_sensors: int) -> None:
        if self.kind not in self.KINDS:
            raise MagrsError(f"faulty_sensor.kind: must be one of {self.KINDS}, got {self.kind!r}")
        if not 0 <= int(self.sensor) < n_sensors:
            raise MagrsError(f"faulty_sensor.sensor: {self.sensor} out of range for {n_sensors} sensors")

    @classmethod
    def masked_axes(cls, params: dict[str, Any]) -> list[tuple[int, int]]:
        """The faulty axis (and, for a swap, the axis it is exchanged with)."""
        out = [(int(params["sensor"]), int(params["axis"]))]
        if params.get("kind") == "swap":
            out.append((int(params["sensor"]), int(params["with_axis"])))
        return out

    @classmethod
    def draw(cls, rig: Rig, rng: np.random.Generator, sign: float) -> Effect:
        kind = str(rng.choice(FaultySensor.KINDS))
        axis = int(rng.integers(0, 3))
        return FaultySensor(
            int(rng.integers(0, rig.n_sensors)),
            axis,
            kind,
            value_uT=float(rng.normal(0.0, 50.0)) if kind == "stuck" else 0.0,
            with_axis=int((axis + rng.integers(1, 3)) % 3) if kind == "swap" else None,
        )


@dataclass
class TimeLag(Effect):
    """Readings lag the reference poses by ``lag_s``."""

    lag_s: float
    name: ClassVar[str] = "time_lag"
    left_out: ClassVar[str] = "readings and reference poses were taken as simultaneous; one stream lags the other"
    fit: ClassVar[tuple[Param, ...]] = (Param("lag_s", "s", 0.0, 1e-5),)
    needs_reference: ClassVar[bool] = True
    needs_motion: ClassVar[bool] = True

    #: Lags of the starting grid, s (a lag acts through the motion; beyond a
    #: few frames its effect is far from linear).
    START_LAGS_S: ClassVar[tuple[float, ...]] = tuple(round(0.005 * k, 3) for k in range(-12, 13))

    @classmethod
    def starts(cls, rig: Rig, nominal: str = "dipole") -> list[dict[str, Any]]:
        """A grid of lags from -60 to 60 ms."""
        return [] if cls.start_params(rig, nominal) is None else [{"lag_s": x} for x in cls.START_LAGS_S]

    @classmethod
    def clamp(cls, params: dict[str, Any]) -> dict[str, Any]:
        return dict(params, lag_s=float(np.clip(params["lag_s"], -1.0, 1.0)))

    @classmethod
    def implausible(cls, params: dict[str, Any]) -> Optional[str]:
        return "lag above 1 s" if abs(float(params["lag_s"])) > 1.0 else None

    @classmethod
    def draw(cls, rig: Rig, rng: np.random.Generator, sign: float) -> Effect:
        return TimeLag(float(rng.uniform(0.005, 0.03)))


@dataclass
class OffsetDrift(Effect):
    """Offsets drifting with time (temperature), common to all sensors, uT/s."""

    rate_uT_per_s: ArrayLike
    t_ref_s: Optional[float] = None
    name: ClassVar[str] = "offset_drift"
    left_out: ClassVar[str] = "the offsets were taken as constant; they drift with time (warming up)"
    fit: ClassVar[tuple[Param, ...]] = (Param("rate_uT_per_s", "uT/s", 0.0, 1e-4, (3,)),)
    needs_time: ClassVar[bool] = True

    def params(self) -> dict[str, Any]:
        p: dict[str, Any] = {"rate_uT_per_s": _list(self.rate_uT_per_s)}
        if self.t_ref_s is not None:
            p["t_ref_s"] = float(self.t_ref_s)
        return p

    @classmethod
    def draw(cls, rig: Rig, rng: np.random.Generator, sign: float) -> Effect:
        return OffsetDrift(rng.normal(0.0, 0.05, 3))


@dataclass
class SensorOrientation(Effect):
    """One sensor mounted turned by a proper rotation (rotation vector ``rotation_deg``, degrees, in its own axes)."""

    sensor: int
    rotation_deg: ArrayLike
    name: ClassVar[str] = "sensor_orientation"
    left_out: ClassVar[str] = (
        "every sensor was taken to sit the way the rig file says; one is mounted turned (by 90 or 180 deg, as on "
        "hand-assembled boards and flexible patches), so its axes read other components of the field"
    )
    fit: ClassVar[tuple[Param, ...]] = (Param("rotation_deg", "deg", 0.0, 1e-3, (3,)),)
    candidate: ClassVar[bool] = False  # found by an orthogonal Procrustes fit per sensor (diagnose.locate.find_turns)
    concentrated_by_nature: ClassVar[bool] = True
    in_default_draw: ClassVar[bool] = False

    def params(self) -> dict[str, Any]:
        return {"sensor": int(self.sensor), "rotation_deg": [float(v) for v in np.asarray(self.rotation_deg)]}

    def confined_to(self) -> list[int]:
        return [int(self.sensor)]

    def check(self, n_sensors: int) -> None:
        if not 0 <= int(self.sensor) < n_sensors:
            raise MagrsError(f"sensor_orientation.sensor: {self.sensor} out of range (N = {n_sensors})")
        if np.shape(self.rotation_deg) != (3,):
            raise MagrsError(
                f"sensor_orientation.rotation_deg: expected 3 values, got shape {np.shape(self.rotation_deg)}"
            )

    @classmethod
    def param_errors(cls, fitted: dict[str, Any], truth: dict[str, Any]) -> dict[str, float]:
        a = _rotation(np.radians(np.asarray(fitted["rotation_deg"], dtype=float)))
        b = _rotation(np.radians(np.asarray(truth["rotation_deg"], dtype=float)))
        return {cls.name + "_deg": rotation_angle_deg(a.T @ b)}

    @classmethod
    def draw(cls, rig: Rig, rng: np.random.Generator, sign: float) -> Effect:
        """A sensor turned 90, 180 or 270 deg about its normal, or 180 deg about an in-plane axis (upside down)."""
        sensor = int(rng.integers(rig.n_sensors))
        k = int(rng.integers(4))
        rv = [0.0, 0.0, 90.0 * (k + 1) if k < 3 else 0.0]
        if k == 3:
            phi = float(rng.uniform(0, 2 * np.pi))
            rv = [180.0 * math.cos(phi), 180.0 * math.sin(phi), 0.0]
        if rv[2] == 270.0:
            rv[2] = -90.0  # the same turn, the shorter rotation vector
        return SensorOrientation(sensor, rv)


@dataclass
class LocalIron(Effect):
    """A small ferromagnetic object (screw, motor, robot flange) at ``position_mm`` near the array."""

    position_mm: ArrayLike
    chi_volume_mm3: float
    name: ClassVar[str] = "local_iron"
    left_out: ClassVar[str] = (
        "the surroundings were taken as empty; a small piece of iron near the array (a screw, a motor, a robot "
        "flange) is magnetised by the magnet and the ambient field and adds its own dipole field"
    )
    fit: ClassVar[tuple[Param, ...]] = (
        Param("position_mm", "mm", 0.0, 1e-3, (3,)),
        Param("chi_volume_mm3", "mm3", 0.0, 1e-2),
    )
    concentrated_by_nature: ClassVar[bool] = True  # a small object near a few sensors
    amplitude: ClassVar[Optional[str]] = "chi_volume_mm3"
    in_default_draw: ClassVar[bool] = False

    #: Heights of the starting points above and below every sensor, mm.
    START_HEIGHTS_MM: ClassVar[tuple[float, ...]] = (-30.0, -12.0, 12.0, 30.0)
    #: chi V of a start, mm3 (nonzero: at zero the object's position has no gradient).
    START_CHI_MM3: ClassVar[float] = 300.0

    @classmethod
    def starts(cls, rig: Rig, nominal: str = "dipole") -> list[dict[str, Any]]:
        """Points above and below every sensor and the array's centre (the
        object's position has no gradient at zero chi V; the diagnosis ranks
        these by the closed-form fit of chi V alone, :attr:`Effect.amplitude`)."""
        if cls.start_params(rig, nominal) is None:
            return []
        c = rig.sensor_positions.mean(axis=0)
        out = [cls._start(c + [0.0, 0.0, h]) for h in (-60.0, 60.0)]
        for p in rig.sensor_positions:
            out += [cls._start(p + [0.0, 0.0, h]) for h in cls.START_HEIGHTS_MM]
        return out

    @classmethod
    def start_params(cls, rig: Rig, nominal: str = "dipole") -> Optional[dict[str, Any]]:
        """No object (chi V 0), placed 60 mm under the array's centre (never at a sensor)."""
        c = rig.sensor_positions.mean(axis=0)
        return {"position_mm": [float(c[0]), float(c[1]), float(c[2] - 60.0)], "chi_volume_mm3": 0.0}

    @classmethod
    def _start(cls, p: np.ndarray) -> dict[str, Any]:
        return {"position_mm": [float(v) for v in p], "chi_volume_mm3": cls.START_CHI_MM3}

    @classmethod
    def clamp(cls, params: dict[str, Any]) -> dict[str, Any]:
        return dict(params, chi_volume_mm3=float(np.clip(params["chi_volume_mm3"], 0.0, 1e6)))

    @classmethod
    def implausible(cls, params: dict[str, Any]) -> Optional[str]:
        chi = float(params["chi_volume_mm3"])
        if not 0.0 <= chi <= 1e6:
            return "susceptibility-volume outside [0, 1e6] mm3 (not a ferromagnetic object of plausible size)"
        return None

    @classmethod
    def param_errors(cls, fitted: dict[str, Any], truth: dict[str, Any]) -> dict[str, float]:
        return {cls.name + "_mm": float(_norm(np.subtract(fitted["position_mm"], truth["position_mm"])))}

    @classmethod
    def draw(cls, rig: Rig, rng: np.random.Generator, sign: float) -> Effect:
        """An object 20 to 150 mm from the nearest sensor, above or below the array, chi V 500-20,000 mm3."""
        pos = rig.sensor_positions
        for _ in range(1000):
            d = rng.normal(size=3)
            p = pos[int(rng.integers(len(pos)))] + d / np.linalg.norm(d) * rng.uniform(20.0, 150.0)
            if 20.0 <= float(np.linalg.norm(pos - p, axis=1).min()) <= 150.0:
                break
        return LocalIron([float(v) for v in p], float(np.exp(rng.uniform(np.log(500.0), np.log(20000.0)))))


@dataclass
class SensorTimeSkew(Effect):
    """Each sensor sampled at its own time within a frame (a sequentially read bus), ``skew_s`` per sensor."""

    skew_s: ArrayLike
    name: ClassVar[str] = "sensor_time_skew"
    left_out: ClassVar[str] = (
        "all sensors of a frame were taken as read at the same instant; a sequentially read bus samples each at "
        "its own time, so a moving magnet is seen at a slightly different place by each"
    )
    fit: ClassVar[tuple[Param, ...]] = (Param("skew_s", "s", 0.0, 1e-5, per_sensor=True),)
    needs_reference: ClassVar[bool] = True
    needs_motion: ClassVar[bool] = True
    # a skew common to every sensor is a lag of the whole frame
    confounded_with: ClassVar[tuple[str, ...]] = ("time_lag",)
    simpler: ClassVar[tuple[tuple[str, ...], ...]] = (("time_lag",),)
    in_default_draw: ClassVar[bool] = False

    def check(self, n_sensors: int) -> None:
        if np.shape(self.skew_s) != (n_sensors,):
            raise MagrsError(f"sensor_time_skew.skew_s: expected {n_sensors} values, got shape {np.shape(self.skew_s)}")

    @classmethod
    def implausible(cls, params: dict[str, Any]) -> Optional[str]:
        return "skew above 0.1 s" if float(np.max(np.abs(params["skew_s"]))) > 0.1 else None

    @classmethod
    def param_errors(cls, fitted: dict[str, Any], truth: dict[str, Any]) -> dict[str, float]:
        d = np.subtract(fitted["skew_s"], truth["skew_s"])
        return {cls.name + "_ms": float(np.median(np.abs(d - d.mean())) * 1e3)}

    @classmethod
    def draw(cls, rig: Rig, rng: np.random.Generator, sign: float) -> Effect:
        """Sensors read one after another over a frame time of 5 to 20 ms."""
        frame_s = float(rng.uniform(0.005, 0.02))
        return SensorTimeSkew((np.arange(rig.n_sensors) * frame_s / rig.n_sensors).tolist())


CATALOGUE: dict[str, type[Effect]] = {
    c.name: c
    for c in (
        BackgroundField,
        FieldGradient,
        SensorOffset,
        SensorGain,
        SensorMisalignment,
        SensorPosition,
        ArrayPose,
        MomentScale,
        FiniteMagnetSize,
        MagnetizationTilt,
        MarkerOffset,
        SoftIronImage,
        Saturation,
        FaultySensor,
        TimeLag,
        OffsetDrift,
        SensorOrientation,
        LocalIron,
        SensorTimeSkew,
    )
}
"""Every catalogue name (docs/formats.md section 3) and its class: the registry
the simulation, the scenarios and the diagnosis all iterate over."""


def from_dict(d: dict[str, Any]) -> Effect:
    """An effect from ``{"name": ..., "params": {...}}``."""
    try:
        cls = CATALOGUE[d["name"]]
    except KeyError:
        raise MagrsError(f"effect: unknown name {d.get('name')!r} (catalogue: {', '.join(CATALOGUE)})") from None
    params = dict(d.get("params", {}))
    try:
        return cls(**params)
    except TypeError as e:
        raise MagrsError(f"{d['name']}: bad parameters ({e})") from None


def _rotation(rv: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(rv))
    if th == 0.0:
        return np.eye(3)
    k = rv / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx


def model_spec(rig: Rig, model: str = "dipole", effects: Sequence[Effect] = ()) -> dict[str, Any]:
    """The JSON-ready forward-model spec the Rust core composes."""
    from .sources import source_kwargs

    kw = source_kwargs(rig, model)
    for e in effects:
        if not isinstance(e, Effect):
            raise MagrsError(f"effects: expected magrs.effects.Effect instances, got {type(e).__name__}")
        e.check(rig.n_sensors)
    spec: dict[str, Any] = {
        "sensor_positions_mm": rig.sensor_positions.tolist(),
        "source": {
            "model": kw["model"],
            "shape": kw["shape"],
            "inner_radius_mm": kw["inner_radius_mm"],
            "outer_radius_mm": kw["outer_radius_mm"],
            "length_mm": kw["length_mm"],
            "strength_uT_mm3": kw["strength"],
        },
        "effects": [e.to_dict() for e in effects],
    }
    orientations = rig.sensor_orientations
    if orientations is not None:
        # (N, 4) unit quaternions (w, x, y, z), sensor -> array axes: the core
        # then predicts every reading in its sensor's own axes
        spec["sensor_orientations"] = np.asarray(orientations, dtype=np.float64).tolist()
    return spec


def model_json(rig: Rig, model: str = "dipole", effects: Sequence[Effect] = ()) -> str:
    """:func:`model_spec` as a JSON string, validated by the core."""
    from .. import _core

    s = json.dumps(model_spec(rig, model, effects))
    _core.check_model(s)
    return s


def random_effects(
    rig: Rig,
    seed: Seed = None,
    *,
    names: Optional[Sequence[str]] = None,
    n_effects: Optional[int] = None,
    dynamic: bool = False,
) -> list[Effect]:
    """A random subset of catalogue effects with random, physically plausible
    sizes, drawn from ``seed`` (for concealed scenarios).

    ``names`` restricts the pool; ``n_effects`` fixes how many (default 1-4).
    Effects that need motion or time to be seen (:meth:`Effect.dynamic_only`:
    ``time_lag``, ``offset_drift``) are only drawn when ``dynamic``.
    """
    rng = _rng(seed)
    pool = (
        list(names)
        if names is not None
        else [n for n, c in CATALOGUE.items() if c.in_default_draw and (dynamic or not c.dynamic_only())]
    )
    for n in pool:
        if n not in CATALOGUE:
            raise MagrsError(f"names: unknown effect {n!r}")
    k = int(n_effects) if n_effects is not None else int(rng.integers(1, 5))
    k = min(k, len(pool))
    chosen = [pool[i] for i in sorted(rng.choice(len(pool), size=k, replace=False))]
    return [draw_effect(name, rig, rng) for name in chosen]


def draw_effect(name: str, rig: Rig, seed: Seed = None) -> Effect:
    """One effect of the catalogue with random, plausible parameters (:meth:`Effect.draw`)."""
    rng = _rng(seed)
    sign = float(rng.choice([-1.0, 1.0]))  # drawn for every effect: the draws of earlier releases repeat
    cls = CATALOGUE.get(name)
    if cls is None:
        raise MagrsError(f"effect: unknown name {name!r}")
    return cls.draw(rig, rng, sign)


__all__ = [
    "CATALOGUE",
    "ArrayPose",
    "BackgroundField",
    "Effect",
    "FaultySensor",
    "FieldGradient",
    "FiniteMagnetSize",
    "LocalIron",
    "MagnetizationTilt",
    "MarkerOffset",
    "MomentScale",
    "OffsetDrift",
    "Param",
    "Saturation",
    "SensorGain",
    "SensorMisalignment",
    "SensorOffset",
    "SensorOrientation",
    "SensorPosition",
    "SensorTimeSkew",
    "SoftIronImage",
    "TimeLag",
    "draw_effect",
    "from_dict",
    "model_json",
    "model_spec",
    "random_effects",
]
