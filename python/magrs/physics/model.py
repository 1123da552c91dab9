"""The calibrated forward model (``model.json``): a rig plus the fitted terms.

``magrs diagnose`` writes it; ``magrs localize --model DIR/model.json``,
``magrs.Tracker(rig, model=...)``, PIRNet's calibrated base and the physics
lookup table read it. :class:`CalibratedModel` is the one typed form of that
document everywhere in magrs; the schema (version 1) is in docs/formats.md,
section "Calibrated model".

The forward-model spec handed to the Rust core is typed by
:class:`ModelSpecDict` (as pydantic-core types its schemas with TypedDicts);
the core validates it again (``_core.check_model``).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Optional, TypedDict, Union

import numpy as np

from .. import _core
from .._json import jsonable
from ..errors import MagrsError
from ..rig import Rig
from .sources import MODELS

PathLike = Union[str, "os.PathLike[str]"]

MODEL_FORMAT = "magrs-model"
MODEL_VERSION = 1


class SourceSpecDict(TypedDict):
    """The magnet of a forward-model spec (``rust/src`` ``SourceSpec``)."""

    model: str  # "dipole", "octupole" or "exact"
    shape: str  # "dipole", "sphere", "cylinder", "ring"
    inner_radius_mm: float
    outer_radius_mm: float
    length_mm: float
    strength_uT_mm3: float  # k = mu0 m / 4 pi


class EffectSpecDict(TypedDict):
    """One catalogue term: ``name`` plus its parameters (docs/formats.md section 3)."""

    name: str
    params: dict[str, Any]


class _ModelSpecOptional(TypedDict, total=False):
    """The optional keys of :class:`ModelSpecDict`."""

    # (N, 4) unit quaternions (w, x, y, z), sensor axes -> array axes (FORMAT 1a);
    # absent: every sensor reads in the array axes
    sensor_orientations: list[list[float]]


class ModelSpecDict(_ModelSpecOptional):
    """A forward model as data, exactly what ``_core`` composes."""

    sensor_positions_mm: list[list[float]]  # (N, 3) mm
    source: SourceSpecDict
    effects: list[EffectSpecDict]


@dataclass(frozen=True, eq=False)
class CalibratedModel:
    """A rig plus the forward-model terms fitted by ``magrs diagnose``.

    Attributes
    ----------
    rig : Rig
        The nominal rig the model was fitted for (sensor count, spec, magnet).
    spec : ModelSpecDict
        The composed forward model (source + effects) the Rust core evaluates.
    noise_uT : ndarray, shape (N, 3)
        Noise sigma per sensor and axis (the weights of the LM).
    masked_axes : tuple of (sensor, axis)
        Axes left out of every fit (faulty sensors).
    clip_uT : float or None
        Readings at or beyond this magnitude are clipped (left out).
    reference_frame : bool
        True when the model knows the frame of the reference poses (array
        pose, marker offset): poses then come out in that frame.
    nominal : str
        Source model of the nominal localiser used for cold starts.
    extra : dict
        Items of the file magrs does not interpret (kept on save).
    """

    rig: Rig
    spec: ModelSpecDict
    noise_uT: np.ndarray
    masked_axes: tuple[tuple[int, int], ...] = ()
    clip_uT: Optional[float] = None
    reference_frame: bool = False
    nominal: str = "dipole"
    extra: dict[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        n = self.rig.n_sensors
        positions = self.spec.get("sensor_positions_mm") if isinstance(self.spec, dict) else None
        if not isinstance(positions, list) or len(positions) != n:
            got = len(positions) if isinstance(positions, list) else type(positions).__name__
            raise MagrsError(f"model: spec/sensor_positions_mm has {got} sensors but the rig has {n}")
        effects = self.spec.get("effects", [])
        if not isinstance(effects, list) or any(not isinstance(e, dict) or "name" not in e for e in effects):
            raise MagrsError("model: spec/effects must be a list of {name, params} objects")
        for k, e in enumerate(effects):
            if not isinstance(e.get("params", {}), dict):
                raise MagrsError(f"model: spec/effects[{k}] ({e['name']}): params must be an object")
        bad = _non_finite(self.spec, "spec")
        if bad:
            raise MagrsError(f"model: {bad} is not a finite number")
        if self.nominal not in MODELS:
            raise MagrsError(f"model: nominal must be one of {', '.join(MODELS)}, got {self.nominal!r}")
        object.__setattr__(self, "spec", {**self.spec, "effects": effects})
        try:
            sigma = np.broadcast_to(np.asarray(self.noise_uT, dtype=np.float64), (n, 3)).copy()
        except ValueError:
            raise MagrsError(f"model: noise_uT must be one sigma or ({n}, 3) sigmas, uT") from None
        if not np.all(np.isfinite(sigma)) or np.any(sigma <= 0):
            raise MagrsError("model: noise_uT must be finite and > 0 for every sensor axis")
        sigma.setflags(write=False)
        object.__setattr__(self, "noise_uT", sigma)
        for i, a in self.masked_axes:
            if not (0 <= int(i) < n and 0 <= int(a) < 3):
                raise MagrsError(f"model: masked_axes entry [{i}, {a}] is out of range ({n} sensors, 3 axes)")
        if self.clip_uT is not None and not (math.isfinite(self.clip_uT) and self.clip_uT > 0):
            raise MagrsError(f"model: clip_uT must be a finite positive number or null, got {self.clip_uT}")
        _core.check_model(self.spec_json)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CalibratedModel):
            return NotImplemented
        return _canonical(self.to_dict()) == _canonical(other.to_dict())

    __hash__ = None  # type: ignore[assignment]

    # ------------------------------------------------------------ views
    @property
    def spec_json(self) -> str:
        """The spec as the JSON string the Rust core takes."""
        return json.dumps(self.spec)

    @property
    def n_sensors(self) -> int:
        return self.rig.n_sensors

    @property
    def effect_names(self) -> list[str]:
        return [str(e["name"]) for e in self.spec["effects"]]

    def describe(self) -> str:
        """One line: the terms of the model (``nominal`` when none)."""
        return ", ".join(self.effect_names) or "nominal"

    def with_effect(self, effect: EffectSpecDict) -> CalibratedModel:
        """A copy with ``effect`` replacing the term of the same name (or added)."""
        effects = [e for e in self.spec["effects"] if e["name"] != effect["name"]] + [effect]
        spec: ModelSpecDict = {**self.spec, "effects": effects}
        return replace(self, spec=spec)

    def effect(self, name: str) -> Optional[EffectSpecDict]:
        """The term called ``name``, or None."""
        return next((e for e in self.spec["effects"] if e["name"] == name), None)

    def weights(self, readings: np.ndarray) -> np.ndarray:
        """Per-component LM weights ``1/sigma`` for ``readings`` (T, N, 3):
        zero where masked, clipped (at the model's ``clip_uT`` or at the rail of
        each sensor axis, ``rig.range_uT_axes``) or not finite."""
        base, limit_uT = self._weight_parts(readings.shape[-2:])
        # a component is used where |b| is below its limit: False for NaN and inf too
        return np.where(np.abs(readings) < limit_uT, base, 0.0)

    def _weight_parts(self, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
        """``1/sigma`` with the masked axes at 0, and the clipping limit (N, 3) of :meth:`weights`."""
        base = np.broadcast_to(1.0 / np.asarray(self.noise_uT, dtype=np.float64), shape).copy()
        for i, a in self.masked_axes:
            base[i, a] = 0.0
        lsb = np.broadcast_to(np.asarray(self.rig.lsb_uT_axes, dtype=np.float64), shape)
        limit = np.broadcast_to(np.asarray(self.rig.range_uT_axes, dtype=np.float64), shape) - lsb * 0.51
        if self.clip_uT:
            limit = np.minimum(limit, self.clip_uT - lsb * 0.51)
        return base, limit

    # ------------------------------------------------------------ files
    def to_dict(self) -> dict[str, Any]:
        """The model.json document (docs/formats.md, "Calibrated model")."""
        return {
            **self.extra,
            "format": MODEL_FORMAT,
            "version": MODEL_VERSION,
            "nominal": self.nominal,
            "rig": self.rig.to_dict(),
            "spec": self.spec,
            "reference_frame": bool(self.reference_frame),
            "noise_uT": self.noise_uT.tolist(),
            "masked_axes": [[int(i), int(a)] for i, a in self.masked_axes],
            "clip_uT": self.clip_uT,
        }

    @classmethod
    def from_dict(cls, d: Any, *, where: str = "model") -> CalibratedModel:
        """Validate a model.json document; every problem names the item."""
        if not isinstance(d, dict):
            raise MagrsError(f"{where}: expected a JSON object, got {type(d).__name__}")
        if d.get("format") != MODEL_FORMAT or d.get("version") != MODEL_VERSION:
            raise MagrsError(f"{where}: not a magrs model file (format {MODEL_FORMAT}, version {MODEL_VERSION})")
        for key in ("rig", "spec"):
            if not isinstance(d.get(key), dict):
                raise MagrsError(f"{where}: missing or malformed item {key!r} (expected an object)")
        try:
            rig = Rig.from_dict(d["rig"])
        except MagrsError as e:
            raise MagrsError(f"{where}: {e}") from None
        masked = d.get("masked_axes", [])
        if not isinstance(masked, list) or any(
            not isinstance(m, list) or len(m) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) for v in m)
            for m in masked
        ):
            raise MagrsError(f"{where}: masked_axes must be a list of [sensor, axis] integer pairs")
        clip = d.get("clip_uT")
        if isinstance(clip, bool) or not isinstance(d.get("reference_frame", False), bool):
            raise MagrsError(f"{where}: reference_frame must be true or false and clip_uT a number or null")
        try:
            noise = np.asarray(d.get("noise_uT", rig.sensor.noise_uT), dtype=np.float64)
            clip_f = None if clip is None else float(clip)
        except (TypeError, ValueError):
            raise MagrsError(f"{where}: noise_uT and clip_uT must be numbers") from None
        known = {"format", "version", "nominal", "rig", "spec", "reference_frame", "noise_uT", "masked_axes", "clip_uT"}
        try:
            return cls(
                rig=rig,
                spec=d["spec"],  # type: ignore[arg-type]
                noise_uT=noise,
                masked_axes=tuple((int(i), int(a)) for i, a in masked),
                clip_uT=clip_f,
                reference_frame=bool(d.get("reference_frame", False)),
                nominal=d.get("nominal", "dipole"),
                extra={k: v for k, v in d.items() if k not in known},
            )
        except MagrsError as e:
            msg = str(e)
            raise MagrsError(f"{where}: {msg[len('model: ') :] if msg.startswith('model: ') else msg}") from None

    @classmethod
    def load(cls, path: PathLike) -> CalibratedModel:
        """Read ``model.json`` (written by ``magrs diagnose`` or :meth:`save`)."""
        try:
            d = json.loads(Path(path).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
            raise MagrsError(f"{path}: cannot read the model ({e})") from None
        return cls.from_dict(d, where=str(path))

    def save(self, path: PathLike) -> Path:
        """Write model.json atomically (a temporary file renamed into place)."""
        out = Path(path)
        text = json.dumps(jsonable(self.to_dict()), indent=2)
        if out.is_dir() or not out.parent.is_dir():
            raise MagrsError(f"{path}: cannot write the model (a folder, or its folder does not exist)")
        fd, tmp = tempfile.mkstemp(dir=out.parent if str(out.parent) else ".", prefix=f".{out.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(text)
            os.replace(tmp, out)
        except OSError as e:
            Path(tmp).unlink(missing_ok=True)
            raise MagrsError(f"{path}: cannot write the model ({e.strerror or e})") from None
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return out


def as_calibrated(model: Any, *, where: str = "model") -> CalibratedModel:
    """A :class:`CalibratedModel` from an instance, a model.json path or a loaded document."""
    if isinstance(model, CalibratedModel):
        return model
    if isinstance(model, dict):
        return CalibratedModel.from_dict(model, where=where)
    if isinstance(model, (str, os.PathLike)):
        try:
            return CalibratedModel.load(model)
        except MagrsError as e:
            raise MagrsError(f"{where}: {e}") from None
    raise MagrsError(
        f"{where}: expected a CalibratedModel, a model.json path or its document, got {type(model).__name__}"
    )


def _non_finite(value: Any, path: str, depth: int = 0) -> Optional[str]:
    """The path (``spec/source/strength_uT_mm3``) of the first non-finite number in a JSON-like value, or None."""
    if isinstance(value, float):
        return None if math.isfinite(value) else path
    if depth > 64:
        return f"{path} (nested too deep)"
    if isinstance(value, dict):
        items: Any = value.items()
    elif isinstance(value, list):
        items = ((f"[{i}]", v) for i, v in enumerate(value))
    else:
        return None
    for k, v in items:
        sub = f"{path}{k}" if str(k).startswith("[") else f"{path}/{k}"
        found = _non_finite(v, sub, depth + 1)
        if found:
            return found
    return None


def _canonical(d: dict[str, Any]) -> str:
    return json.dumps(jsonable(d), sort_keys=True)
