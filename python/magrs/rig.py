"""The rig: sensor array, sensor model, magnet and workspace.

Units: millimetres, microtesla, tesla for remanence. A rig loads from and
saves to TOML (:meth:`Rig.load`, :meth:`Rig.save`) and travels inside every
recording file (docs/formats.md section 1).

Sensor order of :meth:`Rig.default`: row-major over the 5x5 grid, x fastest,
``index = iy * 5 + ix`` with ``x = -80 + 40 ix`` and ``y = -80 + 40 iy`` (mm).

Real arrays (docs/formats.md section 1a): each sensor may read in its own
axes (``sensor_orientations``, a unit quaternion per sensor rotating sensor
axes into array axes), have its own per-axis range, LSB and noise, and the
array need not be a grid. Readings inside magrs are always in each sensor's
own axes, exactly as files store them; models rotate their array-axes field
into the sensor axes (``b_sensor = R_i^T b_array``).
"""

from __future__ import annotations

import math
import numbers
import os
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np
import tomli_w

from ._rigmath import default_workspace, infer_grid, quat_from_rotvec, quat_multiply, quat_to_matrix, quaternions_array
from .errors import MagrsError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

MU0 = 4e-7 * math.pi
"""Vacuum permeability, T·m/A."""

MAGNET_SHAPES = ("dipole", "sphere", "cylinder", "ring")
_MAGNET_NUMBERS = ("inner_radius_mm", "outer_radius_mm", "length_mm", "remanence_T", "moment_Am2")


@dataclass
class SensorModel:
    """A tri-axis magnetometer model.

    Attributes
    ----------
    name : str
        Part name, e.g. ``"QMC5883L"``.
    range_uT : float
        Full-scale range per axis; readings saturate at ``±range_uT``.
    lsb_uT : float
        Field per count (QMC5883L at ±8 G: 3000 LSB/G, i.e. 1/30 uT).
    noise_uT : float
        RMS noise per axis (one sigma).
    """

    name: str = "QMC5883L"
    range_uT: float = 800.0
    lsb_uT: float = 100.0 / 3000.0
    noise_uT: float = 0.3

    def validate(self) -> None:
        for key in ("range_uT", "lsb_uT", "noise_uT"):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise MagrsError(f"sensor.{key}: must be a finite number > 0, got {v!r}")


@dataclass
class Magnet:
    """The permanent magnet, axially magnetised.

    Attributes
    ----------
    shape : str
        ``"dipole"``, ``"sphere"``, ``"cylinder"`` or ``"ring"``.
    inner_radius_mm, outer_radius_mm, length_mm : float
        Geometry (``inner_radius_mm`` 0 for a cylinder; a sphere uses
        ``outer_radius_mm`` as its radius; a dipole has no body).
    remanence_T : float
        Remanence Br; with the volume it gives the moment ``m = Br V / mu0``.
    moment_Am2 : float or None
        Explicit dipole moment (A·m²), overriding the one from the geometry
        (required for ``shape = "dipole"``).
    """

    shape: str = "ring"
    inner_radius_mm: float = 5.0
    outer_radius_mm: float = 10.0
    length_mm: float = 10.0
    remanence_T: float = 1.35
    moment_Am2: Optional[float] = None

    def __post_init__(self) -> None:
        """Checked on construction (a :class:`MagrsError` naming the field); numbers stored as float."""
        self.validate()
        for key in _MAGNET_NUMBERS:
            v = getattr(self, key)
            if v is not None:
                setattr(self, key, float(v))

    def validate(self) -> None:
        """A :class:`MagrsError` naming the first bad field: the shape, a value that is not
        a finite number (strings, bools, NaN), a negative size, a moment or remanence <= 0,
        a ring without ``0 < inner_radius_mm < outer_radius_mm``."""
        if not isinstance(self.shape, str) or self.shape not in MAGNET_SHAPES:
            raise MagrsError(f"magnet.shape: must be one of {MAGNET_SHAPES}, got {self.shape!r}")
        for key in _MAGNET_NUMBERS:
            v = getattr(self, key)
            if v is None and key == "moment_Am2":
                continue
            if isinstance(v, bool) or not isinstance(v, numbers.Real):
                raise MagrsError(f"magnet.{key}: must be a number, got {v!r}")
            if not math.isfinite(v) and key != "moment_Am2":  # the moment: its own message below
                raise MagrsError(f"magnet.{key}: must be finite, got {v!r}")
            if key.endswith("_mm") and v < 0:
                raise MagrsError(f"magnet.{key}: a size must be >= 0 mm, got {v!r}")
        if self.moment_Am2 is not None and not (math.isfinite(self.moment_Am2) and self.moment_Am2 > 0):
            raise MagrsError(f"magnet.moment_Am2: must be a finite moment > 0 (A m^2), got {self.moment_Am2!r}")
        if self.shape == "dipole":
            if self.moment_Am2 is None or not (math.isfinite(self.moment_Am2) and self.moment_Am2 > 0):
                raise MagrsError("magnet.moment_Am2: a dipole magnet needs a finite moment > 0")
            return
        for key in ("outer_radius_mm", "remanence_T") + (("length_mm",) if self.shape != "sphere" else ()):
            v = getattr(self, key)
            if not (math.isfinite(v) and v > 0):
                raise MagrsError(f"magnet.{key}: must be finite and > 0, got {v!r}")
        if self.shape == "ring" and not (0 < self.inner_radius_mm < self.outer_radius_mm):
            raise MagrsError(
                "magnet.inner_radius_mm: a ring needs 0 < inner_radius_mm < outer_radius_mm, "
                f"got {self.inner_radius_mm} and {self.outer_radius_mm}"
            )

    @property
    def volume_mm3(self) -> float:
        """Magnetised volume, mm³ (0 for a point dipole)."""
        if self.shape == "dipole":
            return 0.0
        if self.shape == "sphere":
            return 4.0 / 3.0 * math.pi * self.outer_radius_mm**3
        a1 = self.inner_radius_mm if self.shape == "ring" else 0.0
        return math.pi * (self.outer_radius_mm**2 - a1**2) * self.length_mm

    @property
    def moment(self) -> float:
        """Dipole moment, A·m²."""
        if self.moment_Am2 is not None:
            return float(self.moment_Am2)
        return self.remanence_T / MU0 * self.volume_mm3 * 1e-9

    @property
    def strength_uT_mm3(self) -> float:
        """Dipole strength ``k = mu0 m / 4 pi`` in uT·mm³ (the paper's ``B_T``):
        the field is ``B = k (3 (u·r̂) r̂ − u) / r³`` with ``r`` in mm."""
        return 1e8 * self.moment

    def to_dict(self) -> dict[str, Any]:
        """The magnet as a TOML-ready table (``[magnet]`` or one ``[[magnets]]`` entry)."""
        d: dict[str, Any] = {
            "shape": self.shape,
            "inner_radius_mm": self.inner_radius_mm,
            "outer_radius_mm": self.outer_radius_mm,
            "length_mm": self.length_mm,
            "remanence_T": self.remanence_T,
        }
        if self.moment_Am2 is not None:
            d["moment_Am2"] = self.moment_Am2
        return d

    @classmethod
    def from_dict(cls, m: dict[str, Any]) -> Magnet:
        """A magnet from its TOML table (defaults: the paper's ring)."""
        return cls(
            shape=str(m.get("shape", "ring")),
            inner_radius_mm=float(m.get("inner_radius_mm", 5.0)),
            outer_radius_mm=float(m.get("outer_radius_mm", 10.0)),
            length_mm=float(m.get("length_mm", 10.0)),
            remanence_T=float(m.get("remanence_T", 1.35)),
            moment_Am2=None if m.get("moment_Am2") is None else float(m["moment_Am2"]),
        )


class _NominalMagnet(Magnet):
    """The default magnet of a :class:`Rig` built without one (told apart from a
    given magnet, so that ``Rig(positions, magnets=[m])`` takes ``m``)."""


def _magnet_list(magnets: Any, magnet: Magnet, nominal: bool) -> tuple[list[Magnet], Magnet]:
    """``(magnets, magnet)`` of a rig: one magnet unless ``magnets`` lists more.

    With one magnet ``magnet`` wins (``dataclasses.replace(rig, magnet=m)``
    keeps working) unless it is the untouched default; with K > 1 magnets
    ``magnet`` is ``magnets[0]``."""
    if magnets is None:
        return [magnet], magnet
    if isinstance(magnets, Magnet) or not isinstance(magnets, (list, tuple)):
        raise MagrsError(f"magnets: expected a list of magrs.Magnet, got {type(magnets).__name__}")
    items = list(magnets)
    if not items:
        return [magnet], magnet
    for k, m in enumerate(items):
        if not isinstance(m, Magnet):
            raise MagrsError(f"magnets[{k}]: expected a magrs.Magnet, got {type(m).__name__}")
        try:
            m.validate()
        except MagrsError as e:
            raise MagrsError(f"magnets[{k}]: {e}") from None
    if len(items) == 1 and not nominal:
        return [magnet], magnet
    return items, items[0]


@dataclass
class Workspace:
    """Axis-aligned box the magnet moves in (mm), used by multi-start."""

    min_mm: tuple[float, float, float] = (-80.0, -80.0, 60.0)
    max_mm: tuple[float, float, float] = (80.0, 80.0, 140.0)

    def as_array(self) -> np.ndarray:
        """(2, 3) array ``[min, max]`` in mm."""
        return np.array([self.min_mm, self.max_mm], dtype=np.float64)

    def validate(self) -> None:
        lo, hi = self.as_array()
        if lo.shape != (3,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo <= hi)):
            raise MagrsError(f"workspace: needs finite min_mm <= max_mm, got {self.min_mm}, {self.max_mm}")


def _grid_positions(nx: int, ny: int, pitch_mm: float) -> np.ndarray:
    xs = (np.arange(nx) - (nx - 1) / 2.0) * pitch_mm
    ys = (np.arange(ny) - (ny - 1) / 2.0) * pitch_mm
    gx, gy = np.meshgrid(xs, ys)  # (ny, nx), x fastest when flattened
    return np.column_stack([gx.ravel(), gy.ravel(), np.zeros(nx * ny)])


def _axes_spec(name: str, value: Any, n: int) -> Optional[np.ndarray]:
    """A per-axis spec given as a float, [3] (per axis) or [N][3] (per sensor and axis) -> (N, 3), or None."""
    if value is None:
        return None
    arr = np.asarray(value)
    if arr.dtype.kind not in "iuf":
        raise MagrsError(f"{name}: must be a number, [3] or [{n}][3] numbers, got {value!r}")
    arr = np.asarray(arr, dtype=np.float64)
    if arr.shape not in ((), (3,), (n, 3)):
        raise MagrsError(f"{name}: expected a float, [3] (per axis) or [{n}][3] (per sensor), got shape {arr.shape}")
    if not (np.all(np.isfinite(arr)) and np.all(arr > 0)):
        raise MagrsError(f"{name}: every value must be finite and > 0, got {arr.tolist()}")
    return np.ascontiguousarray(np.broadcast_to(arr, (n, 3)))


@dataclass
class Rig:
    """A magnetometer array with its magnet and workspace.

    Attributes
    ----------
    sensor_positions : ndarray, shape (N, 3)
        Nominal sensor centres, mm, array frame (sensors near z = 0).
    sensor : SensorModel
        The sensor model (for a rig with per-axis or per-sensor specs: a
        summary, with the smallest range and the largest LSB and noise).
    magnet : Magnet
    workspace : Workspace or None
        The box the magnet moves in; None: the documented default from the
        array's extent (:func:`magrs._rigmath.default_workspace`; the paper's
        box for the paper's array).
    grid_shape : tuple of int or None
        ``(rows, cols)`` when the sensors form a rectangular grid in row-major
        order (x fastest); None: inferred from the positions when they form a
        lattice in any order (see :attr:`grid_index`), else None.
    name : str
    sensor_orientations : ndarray, shape (N, 4), or None
        Unit quaternion (w, x, y, z) per sensor rotating its own axes into the
        array axes; None: every sensor reads in the array axes.
    sensor_range_uT, sensor_lsb_uT, sensor_noise_uT : array_like or None
        Per-axis (``[3]``, sensor axes) or per-sensor per-axis (``[N][3]``)
        range, LSB and noise; None: ``sensor``'s scalar.
    sensor_models : list of str or None
        One part name per sensor (several sensor models on one board).
    magnets : list of Magnet
        Every magnet in the workspace, each its own body (docs/multi.md); one
        magnet: ``[magnet]``. With K > 1, ``magnet`` is ``magnets[0]``; with
        one, ``magnet`` is the one to set (``dataclasses.replace(rig, magnet=m)``).
    """

    sensor_positions: np.ndarray
    sensor: SensorModel = field(default_factory=SensorModel)
    magnet: Magnet = field(default_factory=_NominalMagnet)
    # None at construction means the documented default; always a Workspace after __post_init__
    workspace: Workspace = None  # type: ignore[assignment]
    grid_shape: Optional[tuple[int, int]] = None
    name: str = "custom"
    sensor_orientations: Optional[np.ndarray] = None
    sensor_range_uT: Optional[Any] = None
    sensor_lsb_uT: Optional[Any] = None
    sensor_noise_uT: Optional[Any] = None
    sensor_models: Optional[list[str]] = None
    magnets: list[Magnet] = field(default_factory=list)
    grid_index: Optional[np.ndarray] = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        pos = np.asarray(self.sensor_positions)
        if pos.dtype.kind not in "iuf":
            raise MagrsError(f"sensor_positions: must be a real numeric array, got dtype {pos.dtype}")
        pos = np.ascontiguousarray(pos, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] != 3 or pos.shape[0] == 0:
            raise MagrsError(f"sensor_positions: expected shape (N, 3) with N >= 1, got {pos.shape}")
        bad = np.flatnonzero(~np.all(np.isfinite(pos), axis=1))
        if bad.size:
            raise MagrsError(f"sensor_positions: non-finite position for sensor {int(bad[0])}")
        self.sensor_positions = pos
        n = pos.shape[0]
        self._check_grid(n)
        if n > 1 and np.ptp(pos, axis=0).max() <= 1e-9 * max(1.0, float(np.abs(pos).max())):
            raise MagrsError(f"sensor_positions: all {n} sensors at one point, {pos[0].tolist()} mm (a degenerate rig)")
        if self.workspace is None:
            lo, hi = default_workspace(pos)
            self.workspace = Workspace(min_mm=lo, max_mm=hi)
        self.sensor.validate()
        nominal = type(self.magnet) is _NominalMagnet
        if nominal:
            self.magnet = Magnet(**{k: getattr(self.magnet, k) for k in Magnet.__dataclass_fields__})
        if not isinstance(self.magnet, Magnet):
            raise MagrsError(f"magnet: expected a magrs.Magnet, got {type(self.magnet).__name__}")
        self.magnet.validate()
        self.magnets, self.magnet = _magnet_list(self.magnets, self.magnet, nominal)
        self.workspace.validate()
        if self.sensor_orientations is not None:
            q = quaternions_array("sensor_orientations", self.sensor_orientations, n)
            self.sensor_orientations = None if np.allclose(q, [1.0, 0.0, 0.0, 0.0], atol=0.0) else q
        self.sensor_range_uT = _axes_spec("sensor range_uT", self.sensor_range_uT, n)
        self.sensor_lsb_uT = _axes_spec("sensor lsb_uT", self.sensor_lsb_uT, n)
        self.sensor_noise_uT = _axes_spec("sensor noise_uT", self.sensor_noise_uT, n)
        if self.sensor_models is not None:
            names = [str(v) for v in self.sensor_models]
            if len(names) != n:
                raise MagrsError(f"sensor_models: {len(names)} names for {n} sensors")
            self.sensor_models = None if len(set(names)) == 1 and names[0] == self.sensor.name else names

    def _check_grid(self, n: int) -> None:
        if self.grid_shape is not None:
            try:
                self.grid_shape = (int(self.grid_shape[0]), int(self.grid_shape[1]))
            except (TypeError, ValueError, IndexError, OverflowError):  # OverflowError: inf
                raise MagrsError(f"grid_shape: expected [rows, cols], got {self.grid_shape!r}") from None
            if self.grid_shape[0] * self.grid_shape[1] != n or min(self.grid_shape) < 1:
                raise MagrsError(f"grid_shape: {self.grid_shape} does not match {n} sensors")
            self.grid_index = np.arange(n, dtype=np.int64).reshape(self.grid_shape)
        else:
            self.grid_index = infer_grid(self.sensor_positions)
            if self.grid_index is not None:
                self.grid_shape = (int(self.grid_index.shape[0]), int(self.grid_index.shape[1]))

    @property
    def n_sensors(self) -> int:
        """Number of tri-axis sensors N."""
        return int(self.sensor_positions.shape[0])

    @property
    def n_magnets(self) -> int:
        """Number of magnets K (``len(magnets)``)."""
        return len(self.magnets)

    @property
    def grid_in_order(self) -> bool:
        """Whether the sensors are a grid in row-major order (``index = row * cols + col``)."""
        return self.grid_index is not None and bool(np.array_equal(self.grid_index.ravel(), np.arange(self.n_sensors)))

    # ------------------------------------------------------- per-sensor specs
    @property
    def rotations(self) -> Optional[np.ndarray]:
        """(N, 3, 3) rotations ``R_i`` (``v_array = R_i v_sensor``); None: all sensors read in the array axes."""
        if self.sensor_orientations is None:
            return None
        return quat_to_matrix(self.sensor_orientations)

    def to_array_axes(self, b_uT: np.ndarray) -> np.ndarray:
        """Readings (..., N, 3) in the sensors' own axes -> the array axes (``R_i b``)."""
        rot = self.rotations
        b = np.asarray(b_uT, dtype=np.float64)
        return b if rot is None else np.einsum("nij,...nj->...ni", rot, b)

    def to_sensor_axes(self, b_uT: np.ndarray) -> np.ndarray:
        """Fields (..., N, 3) in the array axes -> each sensor's own axes (``R_i^T b``)."""
        rot = self.rotations
        b = np.asarray(b_uT, dtype=np.float64)
        return b if rot is None else np.einsum("nji,...nj->...ni", rot, b)

    def _axes(self, per_axis: Optional[np.ndarray], scalar: float) -> np.ndarray:
        if per_axis is not None:
            return np.asarray(per_axis, dtype=np.float64)
        return np.full((self.n_sensors, 3), float(scalar))

    @property
    def range_uT_axes(self) -> np.ndarray:
        """(N, 3) full-scale range of each sensor axis (sensor axes), uT."""
        return self._axes(self.sensor_range_uT, self.sensor.range_uT)

    @property
    def lsb_uT_axes(self) -> np.ndarray:
        """(N, 3) field per count of each sensor axis, uT."""
        return self._axes(self.sensor_lsb_uT, self.sensor.lsb_uT)

    @property
    def noise_uT_axes(self) -> np.ndarray:
        """(N, 3) noise sigma of each sensor axis, uT."""
        return self._axes(self.sensor_noise_uT, self.sensor.noise_uT)

    @property
    def uniform_sensors(self) -> bool:
        """Whether every sensor axis shares ``sensor``'s range, LSB and noise."""
        return all(v is None for v in (self.sensor_range_uT, self.sensor_lsb_uT, self.sensor_noise_uT))

    @property
    def span_mm(self) -> float:
        """Largest extent of the array in x or y, mm."""
        xy = self.sensor_positions[:, :2]
        return float(np.max(xy.max(axis=0) - xy.min(axis=0)))

    @classmethod
    def default(cls) -> Rig:
        """The seed paper's rig: 25 QMC5883L on a 5x5 grid at 40 mm pitch
        (x, y in {-80..80} mm, z = 0) on a 180x180 mm board, ±800 uT, 3000
        LSB/G, 0.3 uT noise; an axially magnetised N45 ring, r_i 5 mm, r_o
        10 mm, L 10 mm, Br 1.35 T; workspace x, y in [-80, 80] mm, z in
        [60, 140] mm."""
        return cls(
            sensor_positions=_grid_positions(5, 5, 40.0),
            grid_shape=(5, 5),
            name="paper-5x5",
            workspace=Workspace(),
        )

    @classmethod
    def grid(cls, rows: int, cols: int, pitch_mm: float, **kwargs: Any) -> Rig:
        """A rectangular grid centred on the origin (row-major, x fastest)."""
        return cls(sensor_positions=_grid_positions(cols, rows, pitch_mm), grid_shape=(rows, cols), **kwargs)

    @classmethod
    def patch_4x4(cls) -> Rig:
        """A 4x4 flexible patch (docs/rigs.md): 12 x 6 mm pitch, bent around its
        y axis on a cylinder of radius 60 mm (convex: the edges bend away from
        the magnet), each sensor tilted with the surface and turned about its
        own normal by up to 30 deg (drawn once, seed 11); ±20 mT, 0.15 uT LSB,
        0.5 uT noise; an N45 cylinder 10 mm x 10 mm; workspace 20-70 mm above
        the patch."""
        return _patch_4x4(cls)

    @classmethod
    def mlx_board(cls) -> Rig:
        """A 10-sensor irregular board of MLX90393-like sensors (docs/rigs.md):
        positions drawn once (seed 7, at least 10 mm apart) over 60 x 60 mm at
        z = 0; x, y: 0.150 uT/LSB, ±4.9 mT; z: 0.242 uT/LSB, ±7.9 mT; 0.4 uT
        noise; a 3 A m² cylinder magnet (15 mm x 16 mm); workspace 40-150 mm above."""
        return _mlx_board(cls)

    @classmethod
    def named(cls, name: str) -> Rig:
        """A built-in rig by name: ``paper-5x5``, ``patch-4x4-bent`` or ``mlx-10``."""
        makers = {"paper-5x5": cls.default, "patch-4x4-bent": cls.patch_4x4, "mlx-10": cls.mlx_board}
        if name not in makers:
            raise MagrsError(f"rig: unknown built-in rig {name!r} (one of {', '.join(makers)})")
        return makers[name]()

    # ------------------------------------------------------------------ TOML
    def _spec_value(self, per_axis: Optional[np.ndarray], scalar: float) -> Any:
        if per_axis is None:
            return float(scalar)
        if np.all(per_axis == per_axis[0]):
            return per_axis[0].tolist()
        return per_axis.tolist()

    def to_dict(self) -> dict[str, Any]:
        """The rig as a TOML-ready dict (docs/formats.md section 6)."""
        assert self.workspace is not None
        d: dict[str, Any] = {
            "name": self.name,
            "sensor": {
                "model": self.sensor.name if self.sensor_models is None else list(self.sensor_models),
                "range_uT": self._spec_value(self.sensor_range_uT, self.sensor.range_uT),
                "lsb_uT": self._spec_value(self.sensor_lsb_uT, self.sensor.lsb_uT),
                "noise_uT": self._spec_value(self.sensor_noise_uT, self.sensor.noise_uT),
            },
            **self._magnets_table(),
            "workspace": {"min_mm": list(self.workspace.min_mm), "max_mm": list(self.workspace.max_mm)},
            "array": {"positions_mm": self.sensor_positions.tolist()},
        }
        if self.grid_shape is not None and self.grid_in_order:
            d["array"]["grid_shape"] = list(self.grid_shape)
        if self.sensor_orientations is not None:
            d["array"]["orientations"] = self.sensor_orientations.tolist()
        return d

    def _magnets_table(self) -> dict[str, Any]:
        """``{"magnet": table}`` for one magnet, ``{"magnets": [tables]}`` (TOML ``[[magnets]]``) for K > 1."""
        if self.n_magnets > 1:
            return {"magnets": [m.to_dict() for m in self.magnets]}
        return {"magnet": self.magnet.to_dict()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Rig:
        """A rig from a dict of the TOML layout (unknown keys are an error naming them)."""
        if not isinstance(d, dict):
            raise MagrsError(f"rig: expected a table, got {type(d).__name__}")
        try:
            _check_keys(d, "rig", _RIG_KEYS)
            s, m, w, a = (_table(d, k) for k in ("sensor", "magnet", "workspace", "array"))
            if "positions_mm" not in a:
                raise KeyError("array.positions_mm")
            sensor, per_axis, models = _sensor_from(s, len(a["positions_mm"]))
            magnets = _magnets_from(d.get("magnets"), "magnet" in d)
            magnet = Magnet.from_dict(m) if magnets is None else magnets[0]
            ws = None
            if w:
                base = Workspace()
                ws = Workspace(
                    min_mm=tuple(float(v) for v in w.get("min_mm", base.min_mm)),  # type: ignore[arg-type]
                    max_mm=tuple(float(v) for v in w.get("max_mm", base.max_mm)),  # type: ignore[arg-type]
                )
            grid = a.get("grid_shape")
            return cls(
                sensor_positions=np.asarray(a["positions_mm"], dtype=np.float64),
                sensor=sensor,
                magnet=magnet,
                workspace=ws,  # type: ignore[arg-type]  # None: the default from the array
                grid_shape=grid,
                name=str(d.get("name", "custom")),
                sensor_orientations=a.get("orientations"),
                sensor_models=models,
                magnets=magnets or [],
                **per_axis,
            )
        except KeyError as e:
            raise MagrsError(f"rig: missing key {e.args[0]!r}") from None
        except (TypeError, ValueError) as e:
            if isinstance(e, MagrsError):
                raise
            raise MagrsError(f"rig: malformed value ({e})") from None

    def save(self, path: Union[str, Path]) -> None:
        """Write the rig as TOML, atomically (a temporary file beside ``path``, renamed
        into place: an interrupted save leaves the old file)."""
        text = tomli_w.dumps(self.to_dict())
        out = Path(path)
        if out.is_dir():
            raise MagrsError(f"{path}: is a folder")
        try:
            fd, tmp = tempfile.mkstemp(dir=str(out.parent) or ".", prefix=f".{out.name}.", suffix=".tmp")
        except OSError as e:
            raise MagrsError(f"{path}: cannot write there ({e.strerror or e})") from None
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(text)
            os.replace(tmp, out)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    @classmethod
    def load(cls, path: Union[str, Path]) -> Rig:
        """Read a rig from TOML."""
        try:
            d = tomllib.loads(Path(path).read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as e:
            raise MagrsError(f"rig file {path}: not valid TOML ({e})") from None
        except (OSError, UnicodeDecodeError) as e:
            raise MagrsError(f"rig file {path}: cannot read it ({getattr(e, 'strerror', None) or e})") from None
        return cls.from_dict(d)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Rig):
            return NotImplemented
        assert self.workspace is not None and other.workspace is not None

        def same(a: Optional[np.ndarray], b: Optional[np.ndarray]) -> bool:
            return (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))

        return (
            np.array_equal(self.sensor_positions, other.sensor_positions)
            and self.sensor == other.sensor
            and self.magnet == other.magnet
            and tuple(self.workspace.min_mm) == tuple(other.workspace.min_mm)
            and tuple(self.workspace.max_mm) == tuple(other.workspace.max_mm)
            and self.grid_shape == other.grid_shape
            and same(self.grid_index, other.grid_index)
            and same(self.sensor_orientations, other.sensor_orientations)
            and same(self.sensor_range_uT, other.sensor_range_uT)
            and same(self.sensor_lsb_uT, other.sensor_lsb_uT)
            and same(self.sensor_noise_uT, other.sensor_noise_uT)
            and self.sensor_models == other.sensor_models
            and self.magnets == other.magnets
        )

    __hash__ = None  # type: ignore[assignment]


_RIG_KEYS = {"name", "sensor", "magnet", "magnets", "workspace", "array"}
_TABLE_KEYS = {
    "sensor": {"model", "range_uT", "lsb_uT", "noise_uT"},
    "magnet": {"shape", "inner_radius_mm", "outer_radius_mm", "length_mm", "remanence_T", "moment_Am2"},
    "workspace": {"min_mm", "max_mm"},
    "array": {"positions_mm", "grid_shape", "orientations"},
}


def _check_keys(d: dict[str, Any], where: str, allowed: set[str]) -> None:
    unknown = sorted(set(d) - allowed)
    if unknown:
        raise MagrsError(f"rig: unknown key {where}.{unknown[0]} (allowed: {', '.join(sorted(allowed))})")


def _magnets_from(tables: Any, with_magnet: bool) -> Optional[list[Magnet]]:
    """The ``[[magnets]]`` array of tables (K magnets), or None when absent."""
    if tables is None:
        return None
    if with_magnet:
        raise MagrsError("rig: give [magnet] (one magnet) or [[magnets]] (K magnets), not both")
    if not isinstance(tables, list) or not tables:
        raise MagrsError("rig: [[magnets]] must be a non-empty array of tables")
    out = []
    for k, t in enumerate(tables):
        if not isinstance(t, dict):
            raise MagrsError(f"rig: magnets[{k}] must be a table, got {type(t).__name__}")
        _check_keys(t, f"magnets[{k}]", _TABLE_KEYS["magnet"])
        try:
            out.append(Magnet.from_dict(t))
        except MagrsError as e:
            raise MagrsError(f"rig: magnets[{k}]: {e}") from None
    return out


def _table(d: dict[str, Any], key: str) -> dict[str, Any]:
    t = d.get(key, {})
    if not isinstance(t, dict):
        raise MagrsError(f"rig: [{key}] must be a table, got {type(t).__name__}")
    _check_keys(t, key, _TABLE_KEYS[key])
    return t


def _summary(value: Any, name: str, default: float, pick: Any) -> tuple[float, Any]:
    """A spec given as a scalar, [3] or [N][3]: (scalar summary, per-axis value or None)."""
    if value is None:
        return default, None
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value), None
    arr = np.asarray(value, dtype=np.float64)
    if arr.size == 0:
        raise MagrsError(f"rig: sensor.{name} is empty")
    return float(pick(arr)), value


def _sensor_from(s: dict[str, Any], n: int) -> tuple[SensorModel, dict[str, Any], Optional[list[str]]]:
    """The sensor table: summary SensorModel, per-axis specs (Rig kwargs) and per-sensor names."""
    rng, rng_ax = _summary(s.get("range_uT"), "range_uT", 800.0, np.min)
    lsb, lsb_ax = _summary(s.get("lsb_uT"), "lsb_uT", 100.0 / 3000.0, np.max)
    noise, noise_ax = _summary(s.get("noise_uT"), "noise_uT", 0.3, np.max)
    model = s.get("model", "QMC5883L")
    models = None
    if isinstance(model, list):
        models = [str(v) for v in model]
        model = models[0] if models else "QMC5883L"
    sensor = SensorModel(name=str(model), range_uT=rng, lsb_uT=lsb, noise_uT=noise)
    per_axis = {"sensor_range_uT": rng_ax, "sensor_lsb_uT": lsb_ax, "sensor_noise_uT": noise_ax}
    return sensor, per_axis, models


def _rotation_about(axis: np.ndarray, angle_rad: np.ndarray) -> np.ndarray:
    """Quaternions (n, 4) of rotations by ``angle_rad`` (n,) about the unit ``axis`` (3,)."""
    return quat_from_rotvec(np.outer(angle_rad, axis))


def _patch_4x4(cls: type[Rig]) -> Rig:
    radius, pitch_x, pitch_y = 60.0, 12.0, 6.0
    s = (np.arange(4) - 1.5) * pitch_x  # arc length along x, mm
    y = (np.arange(4) - 1.5) * pitch_y
    sg, yg = np.meshgrid(s, y)  # (rows along y, cols along x), x fastest
    theta = (sg / radius).ravel()
    pos = np.column_stack([radius * np.sin(theta), yg.ravel(), -radius * (1.0 - np.cos(theta))])
    turn = np.deg2rad(np.random.default_rng(11).uniform(-30.0, 30.0, 16))
    # sensor -> array: first the turn about the sensor's own normal (z), then the surface tilt about y
    q = quat_multiply(
        _rotation_about(np.array([0.0, 1.0, 0.0]), theta), _rotation_about(np.array([0.0, 0.0, 1.0]), turn)
    )
    return cls(
        sensor_positions=pos,
        sensor=SensorModel(name="patch-20mT", range_uT=20000.0, lsb_uT=0.15, noise_uT=0.5),
        magnet=Magnet(shape="cylinder", inner_radius_mm=0.0, outer_radius_mm=5.0, length_mm=10.0, remanence_T=1.35),
        workspace=Workspace(min_mm=(-25.0, -20.0, 20.0), max_mm=(25.0, 20.0, 70.0)),
        grid_shape=(4, 4),
        name="patch-4x4-bent",
        sensor_orientations=q,
    )


def _board_positions(n: int = 10, seed: int = 7, half_mm: float = 30.0, min_gap_mm: float = 10.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pts: list[np.ndarray] = []
    while len(pts) < n:
        p = rng.uniform(-half_mm, half_mm, 2)
        if all(np.linalg.norm(p - q) >= min_gap_mm for q in pts):
            pts.append(p)
    xy = np.array(pts)
    return np.column_stack([xy, np.zeros(n)])


def _mlx_board(cls: type[Rig]) -> Rig:
    radius, length = 7.5, 16.0
    volume_m3 = math.pi * radius**2 * length * 1e-9
    return cls(
        sensor_positions=_board_positions(),
        sensor=SensorModel(name="MLX90393", range_uT=4900.0, lsb_uT=0.242, noise_uT=0.4),
        magnet=Magnet(
            shape="cylinder",
            inner_radius_mm=0.0,
            outer_radius_mm=radius,
            length_mm=length,
            remanence_T=3.0 * MU0 / volume_m3,
        ),
        workspace=Workspace(min_mm=(-40.0, -40.0, 40.0), max_mm=(40.0, 40.0, 150.0)),
        name="mlx-10",
        sensor_range_uT=[4900.0, 4900.0, 7900.0],
        sensor_lsb_uT=[0.150, 0.150, 0.242],
        sensor_noise_uT=0.4,
    )
