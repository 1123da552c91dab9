"""The effects catalogue: the physics a real rig adds to the nominal model.

Each class is one term of FORMAT.md section 3, with its parameters named and
in the units of their names. Terms compose in any subset; the Rust core
evaluates them (``rust/src/effects.rs`` documents the order in which they
act). Pass them to :func:`magrs.simulate` (``effects=[...]``)::

    fx = [magrs.effects.BackgroundField([18.0, -4.0, -42.0]),
          magrs.effects.SensorGain.random(rig, sigma=0.02, seed=1)]
    B = magrs.simulate(rig, poses, model="exact", effects=fx, noise=True)

Conventions:

* magnet frame: ``[e1, e2, u]`` with ``(e1, e2)`` a fixed smooth tangent basis
  of the axis ``u`` (``magrs_core::localize::tangent_basis``);
* ``array_pose``: ``x_array = R x_ref + t``, ``R`` from the rotation vector
  ``rotation_deg`` (degrees);
* response: ``reading = diag(gain) · matrix · B + offset + drift``;
* ``soft_iron_image.strength`` is ``(µr − 1)/(µr + 1)`` of the half-space.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any, ClassVar, Optional, Union

import numpy as np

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


class Effect:
    """Base of the catalogue terms: ``name`` plus typed ``params``."""

    name: ClassVar[str] = ""

    def params(self) -> dict[str, Any]:
        """Parameters as JSON-ready values (FORMAT.md section 3 names)."""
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

    per_sensor: ClassVar[tuple[str, ...]] = ()
    """Parameters with one entry per sensor."""


@dataclass
class BackgroundField(Effect):
    """Uniform ambient (geomagnetic) field, uT."""

    field_uT: ArrayLike
    name: ClassVar[str] = "background_field"


@dataclass
class FieldGradient(Effect):
    """Linear ambient gradient about the array origin, uT/mm (traceless, symmetric)."""

    gradient_uT_per_mm: ArrayLike
    name: ClassVar[str] = "field_gradient"

    @staticmethod
    def from_components(gxx: float, gyy: float, gxy: float, gxz: float, gyz: float) -> FieldGradient:
        """The five free components of a traceless symmetric gradient."""
        return FieldGradient([[gxx, gxy, gxz], [gxy, gyy, gyz], [gxz, gyz, -gxx - gyy]])


@dataclass
class SensorOffset(Effect):
    """Per-sensor hard-iron offsets, uT, (N, 3)."""

    offset_uT: ArrayLike
    name: ClassVar[str] = "sensor_offset"
    per_sensor: ClassVar[tuple[str, ...]] = ("offset_uT",)

    @staticmethod
    def random(rig: Rig, sigma_uT: float = 5.0, seed: Seed = None) -> SensorOffset:
        return SensorOffset(_rng(seed).normal(0.0, sigma_uT, size=(rig.n_sensors, 3)))


@dataclass
class SensorGain(Effect):
    """Per-sensor per-axis scale, (N, 3)."""

    gain: ArrayLike
    name: ClassVar[str] = "sensor_gain"
    per_sensor: ClassVar[tuple[str, ...]] = ("gain",)

    @staticmethod
    def random(rig: Rig, sigma: float = 0.03, seed: Seed = None) -> SensorGain:
        return SensorGain(1.0 + _rng(seed).normal(0.0, sigma, size=(rig.n_sensors, 3)))


@dataclass
class SensorMisalignment(Effect):
    """Per-sensor response matrix (rows: the real sensing axes), (N, 3, 3)."""

    matrix: ArrayLike
    name: ClassVar[str] = "sensor_misalignment"
    per_sensor: ClassVar[tuple[str, ...]] = ("matrix",)

    @staticmethod
    def random(rig: Rig, sigma_deg: float = 1.0, seed: Seed = None) -> SensorMisalignment:
        """Small random rotations of each sensor's axes."""
        rng = _rng(seed)
        mats = []
        for _ in range(rig.n_sensors):
            rv = np.radians(rng.normal(0.0, sigma_deg, size=3))
            mats.append(_rotation(rv))
        return SensorMisalignment(np.array(mats))


@dataclass
class SensorPosition(Effect):
    """Sensing points off their nominal positions, mm, (N, 3)."""

    delta_mm: ArrayLike
    name: ClassVar[str] = "sensor_position"
    per_sensor: ClassVar[tuple[str, ...]] = ("delta_mm",)

    @staticmethod
    def common_height(rig: Rig, dz_mm: float) -> SensorPosition:
        """All sensing points shifted by ``dz_mm`` in z (e.g. the die height in the package)."""
        d = np.zeros((rig.n_sensors, 3))
        d[:, 2] = dz_mm
        return SensorPosition(d)


@dataclass
class ArrayPose(Effect):
    """Array frame rotated/shifted against the reference-pose frame."""

    rotation_deg: ArrayLike
    translation_mm: ArrayLike
    name: ClassVar[str] = "array_pose"


@dataclass
class MomentScale(Effect):
    """Magnet strength relative to nominal."""

    scale: float
    name: ClassVar[str] = "moment_scale"


@dataclass
class FiniteMagnetSize(Effect):
    """The real magnet body (exact field) instead of a point dipole."""

    shape: str
    inner_radius_mm: float = 0.0
    outer_radius_mm: float = 0.0
    length_mm: float = 0.0
    model: str = "exact"
    name: ClassVar[str] = "finite_magnet_size"

    @staticmethod
    def of(rig: Rig) -> FiniteMagnetSize:
        m = rig.magnet
        if m.shape == "dipole":
            raise MagrsError("finite_magnet_size: the rig's magnet is a point dipole (no body)")
        return FiniteMagnetSize(
            m.shape, m.inner_radius_mm if m.shape == "ring" else 0.0, m.outer_radius_mm, m.length_mm
        )


@dataclass
class MagnetizationTilt(Effect):
    """Magnetisation rotated by ``tilt_deg`` about ``axis`` (magnet frame)."""

    tilt_deg: float
    axis: ArrayLike
    name: ClassVar[str] = "magnetization_tilt"


@dataclass
class MarkerOffset(Effect):
    """The reference pose is of a marker at ``offset_mm`` in the magnet frame."""

    offset_mm: ArrayLike
    name: ClassVar[str] = "marker_offset"


@dataclass
class SoftIronImage(Effect):
    """A permeable plane (steel table) at ``plane_z_mm`` under the array."""

    plane_z_mm: float
    strength: float
    name: ClassVar[str] = "soft_iron_image"


@dataclass
class Saturation(Effect):
    """Readings clipped at ``±range_uT`` (on ``sensors``; empty: all)."""

    range_uT: float
    sensors: Sequence[int] = ()
    name: ClassVar[str] = "saturation"

    def params(self) -> dict[str, Any]:
        return {"range_uT": float(self.range_uT), "sensors": [int(s) for s in self.sensors]}

    def confined_to(self) -> list[int]:
        return [int(s) for s in self.sensors]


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
    KINDS: ClassVar[tuple[str, ...]] = ("stuck", "dead", "sign_flip", "swap")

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


@dataclass
class TimeLag(Effect):
    """Readings lag the reference poses by ``lag_s``."""

    lag_s: float
    name: ClassVar[str] = "time_lag"


@dataclass
class OffsetDrift(Effect):
    """Offsets drifting with time (temperature), common to all sensors, uT/s."""

    rate_uT_per_s: ArrayLike
    t_ref_s: Optional[float] = None
    name: ClassVar[str] = "offset_drift"

    def params(self) -> dict[str, Any]:
        p: dict[str, Any] = {"rate_uT_per_s": _list(self.rate_uT_per_s)}
        if self.t_ref_s is not None:
            p["t_ref_s"] = float(self.t_ref_s)
        return p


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
    )
}
"""Every catalogue name (FORMAT.md section 3) and its class."""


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
    from .simulation import source_kwargs

    kw = source_kwargs(rig, model)
    for e in effects:
        if not isinstance(e, Effect):
            raise MagrsError(f"effects: expected magrs.effects.Effect instances, got {type(e).__name__}")
        e.check(rig.n_sensors)
    return {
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
    ``time_lag`` and ``offset_drift`` are only drawn when ``dynamic`` (they
    need motion or time to be seen).
    """
    rng = _rng(seed)
    pool = (
        list(names) if names is not None else [n for n in CATALOGUE if dynamic or n not in ("time_lag", "offset_drift")]
    )
    for n in pool:
        if n not in CATALOGUE:
            raise MagrsError(f"names: unknown effect {n!r}")
    k = int(n_effects) if n_effects is not None else int(rng.integers(1, 5))
    k = min(k, len(pool))
    chosen = [pool[i] for i in sorted(rng.choice(len(pool), size=k, replace=False))]
    return [draw_effect(name, rig, rng) for name in chosen]


def draw_effect(name: str, rig: Rig, seed: Seed = None) -> Effect:
    """One effect of the catalogue with random, plausible parameters."""
    rng = _rng(seed)
    n = rig.n_sensors
    sgn = rng.choice([-1.0, 1.0])
    if name == "background_field":
        return BackgroundField(rng.normal(0.0, 30.0, 3))
    if name == "field_gradient":
        return FieldGradient.from_components(*rng.normal(0.0, 0.05, 5))
    if name == "sensor_offset":
        return SensorOffset.random(rig, float(rng.uniform(2.0, 10.0)), rng)
    if name == "sensor_gain":
        return SensorGain.random(rig, float(rng.uniform(0.02, 0.06)), rng)
    if name == "sensor_misalignment":
        return SensorMisalignment.random(rig, float(rng.uniform(1.0, 3.0)), rng)
    if name == "sensor_position":
        d = rng.normal(0.0, 0.8, size=(n, 3))
        d[:, 2] += rng.uniform(-2.0, 2.0)
        return SensorPosition(d)
    if name == "array_pose":
        return ArrayPose(rng.normal(0.0, 1.5, 3), rng.normal(0.0, 2.0, 3))
    if name == "moment_scale":
        return MomentScale(float(1.0 + sgn * rng.uniform(0.04, 0.12)))
    if name == "finite_magnet_size":
        return FiniteMagnetSize.of(rig)
    if name == "magnetization_tilt":
        phi = rng.uniform(0, 2 * np.pi)
        return MagnetizationTilt(float(rng.uniform(2.0, 6.0)), [float(np.cos(phi)), float(np.sin(phi)), 0.0])
    if name == "marker_offset":
        return MarkerOffset(rng.normal(0.0, 2.0, 3) + np.array([0.0, 0.0, sgn * 3.0]))
    if name == "soft_iron_image":
        return SoftIronImage(float(rng.uniform(-15.0, -5.0)), float(rng.uniform(0.3, 0.8)))
    if name == "saturation":
        return Saturation(float(rng.uniform(0.35, 0.7) * rig.sensor.range_uT))
    if name == "faulty_sensor":
        kind = str(rng.choice(FaultySensor.KINDS))
        axis = int(rng.integers(0, 3))
        return FaultySensor(
            int(rng.integers(0, n)),
            axis,
            kind,
            value_uT=float(rng.normal(0.0, 50.0)) if kind == "stuck" else 0.0,
            with_axis=int((axis + rng.integers(1, 3)) % 3) if kind == "swap" else None,
        )
    if name == "time_lag":
        return TimeLag(float(rng.uniform(0.005, 0.03)))
    if name == "offset_drift":
        return OffsetDrift(rng.normal(0.0, 0.05, 3))
    raise MagrsError(f"effect: unknown name {name!r}")


__all__ = [
    "CATALOGUE",
    "ArrayPose",
    "BackgroundField",
    "Effect",
    "FaultySensor",
    "FieldGradient",
    "FiniteMagnetSize",
    "MagnetizationTilt",
    "MarkerOffset",
    "MomentScale",
    "OffsetDrift",
    "Saturation",
    "SensorGain",
    "SensorMisalignment",
    "SensorOffset",
    "SensorPosition",
    "SoftIronImage",
    "TimeLag",
    "draw_effect",
    "from_dict",
    "model_json",
    "model_spec",
    "random_effects",
]
