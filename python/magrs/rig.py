"""The rig: sensor array, sensor model, magnet and workspace.

Units: millimetres, microtesla, tesla for remanence. A rig loads from and
saves to TOML (:meth:`Rig.load`, :meth:`Rig.save`) and travels inside every
recording file (docs/formats.md section 1).

Sensor order of :meth:`Rig.default`: row-major over the 5x5 grid, x fastest,
``index = iy * 5 + ix`` with ``x = -80 + 40 ix`` and ``y = -80 + 40 iy`` (mm).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np
import tomli_w

from .errors import MagrsError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

MU0 = 4e-7 * math.pi
"""Vacuum permeability, T·m/A."""

MAGNET_SHAPES = ("dipole", "sphere", "cylinder", "ring")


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

    def validate(self) -> None:
        if self.shape not in MAGNET_SHAPES:
            raise MagrsError(f"magnet.shape: must be one of {MAGNET_SHAPES}, got {self.shape!r}")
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


@dataclass
class Rig:
    """A magnetometer array with its magnet and workspace.

    Attributes
    ----------
    sensor_positions : ndarray, shape (N, 3)
        Nominal sensor centres, mm, array frame (sensors near z = 0).
    sensor : SensorModel
    magnet : Magnet
    workspace : Workspace
    grid_shape : tuple of int or None
        ``(rows, cols)`` when the sensors form a rectangular grid in row-major
        order (x fastest); PIRNet needs it. ``None`` for irregular arrays.
    name : str
    """

    sensor_positions: np.ndarray
    sensor: SensorModel = field(default_factory=SensorModel)
    magnet: Magnet = field(default_factory=Magnet)
    workspace: Workspace = field(default_factory=Workspace)
    grid_shape: Optional[tuple[int, int]] = None
    name: str = "custom"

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
        if self.grid_shape is not None:
            self.grid_shape = (int(self.grid_shape[0]), int(self.grid_shape[1]))
            if self.grid_shape[0] * self.grid_shape[1] != pos.shape[0]:
                raise MagrsError(f"grid_shape: {self.grid_shape} does not match {pos.shape[0]} sensors")
        self.sensor.validate()
        self.magnet.validate()
        self.workspace.validate()

    @property
    def n_sensors(self) -> int:
        """Number of tri-axis sensors N."""
        return int(self.sensor_positions.shape[0])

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
        )

    @classmethod
    def grid(cls, rows: int, cols: int, pitch_mm: float, **kwargs: Any) -> Rig:
        """A rectangular grid centred on the origin (row-major, x fastest)."""
        return cls(sensor_positions=_grid_positions(cols, rows, pitch_mm), grid_shape=(rows, cols), **kwargs)

    # ------------------------------------------------------------------ TOML
    def to_dict(self) -> dict[str, Any]:
        magnet = {
            "shape": self.magnet.shape,
            "inner_radius_mm": self.magnet.inner_radius_mm,
            "outer_radius_mm": self.magnet.outer_radius_mm,
            "length_mm": self.magnet.length_mm,
            "remanence_T": self.magnet.remanence_T,
        }
        if self.magnet.moment_Am2 is not None:
            magnet["moment_Am2"] = self.magnet.moment_Am2
        d: dict[str, Any] = {
            "name": self.name,
            "sensor": {
                "model": self.sensor.name,
                "range_uT": self.sensor.range_uT,
                "lsb_uT": self.sensor.lsb_uT,
                "noise_uT": self.sensor.noise_uT,
            },
            "magnet": magnet,
            "workspace": {"min_mm": list(self.workspace.min_mm), "max_mm": list(self.workspace.max_mm)},
            "array": {"positions_mm": self.sensor_positions.tolist()},
        }
        if self.grid_shape is not None:
            d["array"]["grid_shape"] = list(self.grid_shape)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Rig:
        try:
            s = d.get("sensor", {})
            m = d.get("magnet", {})
            w = d.get("workspace", {})
            a = d["array"]
            sensor = SensorModel(
                name=str(s.get("model", "QMC5883L")),
                range_uT=float(s.get("range_uT", 800.0)),
                lsb_uT=float(s.get("lsb_uT", 100.0 / 3000.0)),
                noise_uT=float(s.get("noise_uT", 0.3)),
            )
            magnet = Magnet(
                shape=str(m.get("shape", "ring")),
                inner_radius_mm=float(m.get("inner_radius_mm", 5.0)),
                outer_radius_mm=float(m.get("outer_radius_mm", 10.0)),
                length_mm=float(m.get("length_mm", 10.0)),
                remanence_T=float(m.get("remanence_T", 1.35)),
                moment_Am2=None if m.get("moment_Am2") is None else float(m["moment_Am2"]),
            )
            ws = Workspace(
                min_mm=tuple(float(v) for v in w.get("min_mm", (-80.0, -80.0, 60.0))),  # type: ignore[arg-type]
                max_mm=tuple(float(v) for v in w.get("max_mm", (80.0, 80.0, 140.0))),  # type: ignore[arg-type]
            )
            grid = a.get("grid_shape")
            return cls(
                sensor_positions=np.asarray(a["positions_mm"], dtype=np.float64),
                sensor=sensor,
                magnet=magnet,
                workspace=ws,
                grid_shape=None if grid is None else (int(grid[0]), int(grid[1])),
                name=str(d.get("name", "custom")),
            )
        except KeyError as e:
            raise MagrsError(f"rig: missing key {e.args[0]!r}") from None
        except (TypeError, ValueError) as e:
            if isinstance(e, MagrsError):
                raise
            raise MagrsError(f"rig: malformed value ({e})") from None

    def save(self, path: Union[str, Path]) -> None:
        """Write the rig as TOML."""
        Path(path).write_text(tomli_w.dumps(self.to_dict()))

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
        return (
            np.array_equal(self.sensor_positions, other.sensor_positions)
            and self.sensor == other.sensor
            and self.magnet == other.magnet
            and tuple(self.workspace.min_mm) == tuple(other.workspace.min_mm)
            and tuple(self.workspace.max_mm) == tuple(other.workspace.max_mm)
            and self.grid_shape == other.grid_shape
        )

    __hash__ = None  # type: ignore[assignment]
