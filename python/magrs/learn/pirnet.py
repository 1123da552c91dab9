"""PIRNet: the physics-informed residual network of the seed paper (section II-B, Fig. 2).

PIRNet learns the residual ``ΔB`` that turns the point-dipole prediction
``B_sim`` of a pose into what the rig really reads: ``B_corr = B_sim + ΔB``.
Two architectures share everything but the spatial mixing
(``PIRNetConfig.arch``): ``"grid"``, the paper's CNN over the sensor image,
and ``"pointset"``, message passing over the sensor point set for arrays
that are not grids (:mod:`magrs.learn.pointset`); the default is the grid
when the rig has one (``rig.grid_shape``), else the point set.

Grid shapes (``R × C`` from ``rig.grid_shape``, any rectangular array; the
sensors are scattered into the image by ``rig.grid_index``, the sensor index
at each cell, so any sensor order works, and gathered back in the rig's order)::

    B_sim (B,3,R,C) ─ [B_sim/s_in, x, y] ─ stem conv ─ residual blocks ─────────── F_cnn (B,F,R,C) ─┐
    pose p (B,6) ──── physics-encoder MLP ─ broadcast + per-sensor embedding ── F_phy (B,F,R,C) ─┤
          gate g = σ(1×1 conv [F_cnn, F_phy]);  F = g·F_cnn + (1 − g)·F_phy ─ 1×1 conv head ─ ΔB (B,3,R,C)

Choices beyond the paper, with reasons: two coordinate channels (CoordConv)
and a learned per-sensor embedding added to ``F_phy`` let the shared
convolutions model sensor-specific errors (gain, misalignment, position);
inputs and outputs are normalised by scalars stored with the model.

Divergence (eq. 11's ``‖∇·ΔB‖²``): the array is planar, so ``∂ΔB_z/∂z``
cannot come from the readings. The network is evaluated on six copies of
the array shifted by ``±h`` along x, y and z (``h = 2 mm``; ``B_sim`` of the
shifted points from the dipole), and ``∇·ΔB = Σ_a [ΔB_a(s + h e_a) −
ΔB_a(s − h e_a)] / 2h`` at every sensor (:func:`divergence`). Central
differences over ``h`` are accurate to ~0.4 % for real field differences,
where differences over the 40 mm pitch are not (~40 %). Sensor-response
errors (gains, offsets) are not fields, so the constraint is soft (``λ``).

Axes: PIRNet works in the array axes (``B_sim``, ``ΔB`` and its divergence);
readings in the sensors' own axes (``rig.rotations``) are rotated into the
array axes when they enter training and predictions are rotated back where
they meet raw readings (:func:`localize_direct`, :meth:`PIRNet.corrected_field`);
see :mod:`magrs.learn.axes`.

Base model (what ``B_sim`` is): the point dipole (the paper's choice and the
default), or a calibrated forward model (``model.json`` of ``magrs
diagnose``, :class:`CalibratedBase`). With the calibrated base PIRNet learns
only what the calibrated physics leaves ("physics + PIRNet"). That base works
on **raw** readings: the calibrated model holds its own background terms
(``background_field``, ``sensor_offset``, ...), so nothing is subtracted
first, and its poses are in the model's reference frame. The shifted arrays
of the divergence term shift ``sensor_positions_mm`` of the spec.

torch is optional (``pip install 'magrs[ml]'``); this module imports it
lazily, so ``import magrs`` works without it.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Optional, Union

import numpy as np

from ..errors import FormatError, MagrsError
from ..io import atomic_output
from ..rig import Rig
from .axes import rotate_t
from .fields import dipole_jacobian_t, dipole_torch
from .pointset import JAC_LENGTH_MM, pointset_module, sensor_geometry

Tensor = Any
"""A ``torch.Tensor`` (torch is imported lazily, so annotations use this alias)."""

MODEL_FORMAT = "magrs-pirnet"
MODEL_VERSION = 2
"""Version written for a model with a calibrated base (it adds ``base_model``,
the ``model.json`` document as a JSON string). A dipole-base model is still
written as version 1, byte-compatible with older readers; both load. A
point-set model is written as version 3 (its config has the point-set
fields, which older readers do not know)."""
POINTSET_VERSION = 3
SUPPORTED_VERSIONS = (1, 2, 3)
ARCHS = ("grid", "pointset")


def require_torch() -> Any:
    """Import torch or raise a :class:`MagrsError` telling how to install it."""
    try:
        import torch
    except ImportError:
        raise MagrsError("PIRNet needs PyTorch: install magrs[ml] (pip install 'magrs[ml]')") from None
    return torch


@dataclass
class PIRNetConfig:
    """Architecture of a PIRNet.

    Attributes
    ----------
    rows, cols : int
        Sensor grid ``R × C`` (``rig.grid_shape``; grid architecture only, 0
        for a point-set model).
    features : int
        Feature channels ``F`` of both branches.
    blocks : int
        Residual blocks of the CNN branch (grid) or set blocks (point set).
    hidden : int
        Width of the physics-encoder MLP.
    coord_channels : bool
        Append normalised sensor x, y as input channels (CoordConv).
    div_step_mm : float
        Shift ``h`` of the arrays used for the divergence, mm.
    arch : str
        ``"grid"`` (the paper's CNN), ``"pointset"`` (:mod:`magrs.learn.pointset`)
        or ``"auto"``: the grid when the rig has one, else the point set (a
        model always stores the resolved name).
    neighbour_scale : float
        Point set: width ``ρ`` of the neighbourhood weights, in median
        nearest-neighbour distances.
    fourier : int
        Point set: frequencies of the sensor-position embedding.
    kernels : int
        Point set: learned kernels ``K`` of each point convolution (9: as
        many as a 3×3 stencil has offsets).
    """

    rows: int = 5
    cols: int = 5
    features: int = 32
    blocks: int = 3
    hidden: int = 64
    coord_channels: bool = True
    div_step_mm: float = 2.0
    arch: str = "auto"
    neighbour_scale: float = 1.5
    fourier: int = 4
    kernels: int = 9


GRID_CONFIG_KEYS = ("rows", "cols", "features", "blocks", "hidden", "coord_channels", "div_step_mm")
"""The config keys of a grid model file (as before the point-set variant: older readers load it)."""


def resolve_config(config: PIRNetConfig, rig: Rig) -> PIRNetConfig:
    """A copy of ``config`` with ``arch`` resolved for ``rig`` (``"auto"``: grid when
    the rig has one) and, for a point set, ``rows = cols = 0``; a
    :class:`MagrsError` for an unknown name, a grid on a rig without one or a
    grid of another shape."""
    arch = config.arch
    if arch == "auto":
        arch = "grid" if rig.grid_shape is not None else "pointset"
    if arch not in ARCHS:
        raise MagrsError(f"config.arch: expected 'grid', 'pointset' or 'auto', got {arch!r}")
    if arch == "pointset":
        return dataclasses.replace(config, arch=arch, rows=0, cols=0)
    rows, cols = grid_of(rig)
    if (rows, cols) != (config.rows, config.cols):
        raise MagrsError(f"config: grid {config.rows}x{config.cols} does not match the rig's {rows}x{cols}")
    return dataclasses.replace(config, arch=arch)


@dataclass
class Normalization:
    """Scalars and reference values that map physical units to network units
    (stored with the model).

    Attributes
    ----------
    b_scale_uT : float
        ``B_sim`` is divided by this (RMS of the simulated readings).
    delta_scale_uT : float
        The network's output times this is ``ΔB`` in uT.
    pos_center_mm, pos_scale_mm : list of float
        Pose position ``(p − center) / scale``.
    xy_center_mm, xy_scale_mm : list of float
        Sensor coordinates for the coordinate channels.
    """

    b_scale_uT: float = 100.0
    delta_scale_uT: float = 10.0
    pos_center_mm: tuple[float, float, float] = (0.0, 0.0, 100.0)
    pos_scale_mm: tuple[float, float, float] = (80.0, 80.0, 40.0)
    xy_center_mm: tuple[float, float] = (0.0, 0.0)
    xy_scale_mm: tuple[float, float] = (80.0, 80.0)

    @staticmethod
    def for_rig(rig: Rig, b_scale_uT: float, delta_scale_uT: float) -> Normalization:
        """Statistics from the rig's workspace and array and the given scales."""
        ws = rig.workspace
        assert ws is not None  # always set: declared, or the default from the positions
        lo, hi = ws.as_array()
        xy = rig.sensor_positions[:, :2]
        half = np.maximum((hi - lo) / 2.0, 1.0)
        xy_half = np.maximum((xy.max(0) - xy.min(0)) / 2.0, 1.0)
        return Normalization(
            b_scale_uT=float(b_scale_uT),
            delta_scale_uT=float(delta_scale_uT),
            pos_center_mm=tuple(float(v) for v in (lo + hi) / 2.0),  # type: ignore[arg-type]
            pos_scale_mm=tuple(float(v) for v in half),  # type: ignore[arg-type]
            xy_center_mm=tuple(float(v) for v in (xy.max(0) + xy.min(0)) / 2.0),  # type: ignore[arg-type]
            xy_scale_mm=tuple(float(v) for v in xy_half),  # type: ignore[arg-type]
        )


def grid_of(rig: Rig) -> tuple[int, int]:
    """``(rows, cols)`` of the rig's sensor grid, or a :class:`MagrsError`."""
    if rig.grid_shape is None:
        raise MagrsError(
            "rig.grid_shape: the grid PIRNet needs a rectangular sensor grid (rows, cols); this rig has none "
            "(use the point-set architecture, arch='pointset')"
        )
    return rig.grid_shape


def _modules() -> Any:
    """The torch modules (defined on first use so that torch stays optional)."""
    torch = require_torch()
    nn = torch.nn
    Module: Any = nn.Module

    class ResBlock(Module):
        """Two 3×3 convolutions with a skip: (B, F, R, C) -> (B, F, R, C)."""

        def __init__(self, f: int) -> None:
            super().__init__()
            self.c1 = nn.Conv2d(f, f, 3, padding=1)
            self.c2 = nn.Conv2d(f, f, 3, padding=1)
            self.act = nn.GELU()

        def forward(self, x: Tensor) -> Tensor:
            return self.act(x + self.c2(self.act(self.c1(x))))

    class CNNBranch(Module):
        """Residual CNN branch: (B, 3 [+2], R, C) -> F_cnn (B, F, R, C)."""

        def __init__(self, cfg: PIRNetConfig) -> None:
            super().__init__()
            cin = 3 + (2 if cfg.coord_channels else 0)
            self.stem = nn.Conv2d(cin, cfg.features, 3, padding=1)
            self.blocks = nn.Sequential(*[ResBlock(cfg.features) for _ in range(cfg.blocks)])

        def forward(self, x: Tensor) -> Tensor:
            return self.blocks(self.stem(x))

    class PhysicsEncoder(Module):
        """Pose MLP, broadcast over the array: (B, 6) -> F_phy (B, F, R, C)."""

        def __init__(self, cfg: PIRNetConfig) -> None:
            super().__init__()
            self.mlp = nn.Sequential(
                nn.Linear(6, cfg.hidden),
                nn.GELU(),
                nn.Linear(cfg.hidden, cfg.hidden),
                nn.GELU(),
                nn.Linear(cfg.hidden, cfg.features),
            )
            # per-sensor embedding: lets the broadcast pose features differ across the array
            self.embed = nn.Parameter(torch.zeros(cfg.features, cfg.rows, cfg.cols))

        def forward(self, p: Tensor) -> Tensor:
            v = self.mlp(p)  # (B, F)
            return v[:, :, None, None] + self.embed[None]  # (B, F, R, C)

    class GatedFusion(Module):
        """F = g·F_cnn + (1 − g)·F_phy with g = σ(1×1 conv [F_cnn, F_phy])."""

        def __init__(self, f: int) -> None:
            super().__init__()
            self.gate = nn.Conv2d(2 * f, f, 1)

        def forward(self, a: Tensor, b: Tensor) -> Tensor:
            g = torch.sigmoid(self.gate(torch.cat([a, b], dim=1)))  # (B, F, R, C)
            return g * a + (1.0 - g) * b

    class PIRNetModule(Module):
        """The network in normalised units: (b_in (B, 3, R, C), pose (B, 6)) -> ΔB (B, 3, R, C)."""

        def __init__(self, cfg: PIRNetConfig, coords: Tensor) -> None:
            super().__init__()
            self.cfg = cfg
            self.cnn = CNNBranch(cfg)
            self.phys = PhysicsEncoder(cfg)
            self.fuse = GatedFusion(cfg.features)
            self.head = nn.Conv2d(cfg.features, 3, 1)
            nn.init.zeros_(self.head.weight)  # start at ΔB = 0: the dipole prior
            nn.init.zeros_(self.head.bias)
            self.register_buffer("coords", coords)  # (2, R, C)

        def forward(self, b: Tensor, p: Tensor) -> Tensor:
            if self.cfg.coord_channels:
                b = torch.cat([b, self.coords[None].expand(b.shape[0], -1, -1, -1)], dim=1)
            f_cnn = self.cnn(b)  # (B, F, R, C)
            f_phy = self.phys(p)  # (B, F, R, C)
            return self.head(self.fuse(f_cnn, f_phy))  # (B, 3, R, C)

    return PIRNetModule


def divergence(shifted: Tensor, step_mm: float) -> Tensor:
    """Divergence of a vector field sampled on shifted copies of the array.

    Parameters
    ----------
    shifted : Tensor, shape (B, 6, 3, ...)
        The field (any units, e.g. uT) on the array shifted by ``+h x, −h x,
        +h y, −h y, +h z, −h z`` (in that order), components on axis 2.
    step_mm : float
        The shift ``h``, mm.

    Returns
    -------
    Tensor, shape (B, ...)
        ``∇·ΔB`` by central differences, units per mm.
    """
    return sum((shifted[:, 2 * a, a] - shifted[:, 2 * a + 1, a]) / (2.0 * step_mm) for a in range(3))  # type: ignore[return-value]


SHIFTS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64)
"""Directions of the six shifted arrays of :func:`divergence`."""


def _jsonable_model(model: Any) -> dict[str, Any]:
    from .._json import jsonable

    return dict(jsonable(model.to_dict()))


class CalibratedBase:
    """A calibrated forward model (``magrs diagnose``'s ``model.json``) as PIRNet's ``B_sim``.

    Parameters
    ----------
    model_doc : dict
        The loaded ``model.json`` (a :class:`magrs.CalibratedModel`, or its document):
        ``spec`` (the forward-model JSON spec), ``rig``, ``noise_uT``,
        ``masked_axes``, ``clip_uT``, ``reference_frame``.
    rig : Rig, optional
        The rig the PIRNet is bound to; its sensor count and nominal
        positions must match the model's, else a :class:`MagrsError`.

    Notes
    -----
    The field is that of **raw** readings (the model's background terms
    included) for poses in the model's reference frame (the frame of the
    recording's reference poses when ``reference_frame`` is true).
    """

    def __init__(self, model_doc: Any, rig: Optional[Rig] = None) -> None:
        from .. import _core
        from ..physics.model import CalibratedModel

        if isinstance(model_doc, CalibratedModel):
            self.model = model_doc
        elif not isinstance(model_doc, dict) or "spec" not in model_doc or "rig" not in model_doc:
            raise MagrsError("base model: expected a magrs-model document (model.json) with 'spec' and 'rig'")
        else:
            self.model = CalibratedModel.from_dict(
                {"format": "magrs-model", "version": 1, **model_doc}, where="base model"
            )
        self.doc: dict[str, Any] = json.loads(json.dumps(_jsonable_model(self.model)))  # a private, JSON-clean copy
        self.spec_json = json.dumps(self.doc["spec"])
        n = _core.check_model(self.spec_json)
        self.rig = Rig.from_dict(self.doc["rig"])
        if rig is not None:
            if n != rig.n_sensors or self.rig.n_sensors != rig.n_sensors:
                raise MagrsError(
                    f"base model: the calibrated model has {n} sensors, the rig has {rig.n_sensors} "
                    "(was model.json diagnosed on another rig?)"
                )
            if not np.allclose(self.rig.sensor_positions, rig.sensor_positions, atol=1e-6):
                raise MagrsError(
                    "base model: the calibrated model's nominal sensor positions differ from the rig's "
                    "(was model.json diagnosed on another rig?)"
                )
        self.n_sensors = n
        self._shifted: dict[float, list[str]] = {}

    @property
    def reference_frame(self) -> bool:
        """Poses are in the reference-pose frame (the model holds ``array_pose``/``marker_offset``)."""
        return bool(self.doc.get("reference_frame", False))

    def field(self, poses: Any, t: Any = None, *, spec_json: Optional[str] = None) -> np.ndarray:
        """Raw readings (P, N, 3) uT of the calibrated model at poses (P, 6) and times (P,) s (default 0)."""
        from .. import _core

        p = np.ascontiguousarray(np.asarray(poses, dtype=np.float64).reshape(-1, 6))
        tt = np.zeros(len(p)) if t is None else np.ascontiguousarray(np.asarray(t, dtype=np.float64).reshape(-1))
        if len(tt) != len(p):
            raise MagrsError(f"t: expected {len(p)} times, got {len(tt)}")
        return _core.simulate_model(self.spec_json if spec_json is None else spec_json, p, tt)

    def shifted_specs(self, step_mm: float) -> list[str]:
        """The spec with ``sensor_positions_mm`` shifted by ``h·d`` for the six
        directions of :data:`SHIFTS` (JSON strings, cached per ``h``)."""
        h = float(step_mm)
        if h not in self._shifted:
            pos = np.asarray(self.doc["spec"]["sensor_positions_mm"], dtype=np.float64)
            out = []
            for d in SHIFTS:
                spec = dict(self.doc["spec"])
                spec["sensor_positions_mm"] = (pos + d * h).tolist()
                out.append(json.dumps(spec))
            self._shifted[h] = out
        return self._shifted[h]

    def weights(self, readings: np.ndarray) -> np.ndarray:
        """LM weights (T, N, 3) 1/uT for raw readings, as :func:`magrs.solve.calibrated.localize_calibrated`
        sets them: ``1/σ`` per sensor, 0 at masked (faulty) axes, clipped and missing components."""
        b = np.asarray(readings, dtype=np.float64)
        sigma = np.asarray(self.doc.get("noise_uT", self.rig.sensor.noise_uT), dtype=float)
        return np.broadcast_to(1.0 / sigma, b.shape) * self.usable(b)  # sigma: scalar or (N, 3)

    def localize(
        self, readings: Any, init: Any, t: Any = None, *, init_in_array_frame: bool = False
    ) -> dict[str, np.ndarray]:
        """The calibrated-model LM (Rust ``localize_model``) on raw readings
        (T, N, 3) uT from starts ``init`` (T, 6), in the reference frame unless
        ``init_in_array_frame``; weights as :meth:`weights`. Returns the core's
        dict (``pose`` (T, 6) in the reference frame, ``converged``, ...)."""
        from .. import _core

        b = np.asarray(readings, dtype=np.float64).reshape(-1, self.n_sensors, 3)
        tt = np.zeros(len(b)) if t is None else np.asarray(t, dtype=np.float64).reshape(-1)
        return _core.localize_model(
            self.spec_json,
            np.ascontiguousarray(np.nan_to_num(b)),
            np.ascontiguousarray(self.weights(b)),
            np.ascontiguousarray(np.asarray(init, dtype=np.float64).reshape(-1, 6)),
            np.ascontiguousarray(tt),
            init_in_array_frame=init_in_array_frame,
        )

    def usable(self, readings: np.ndarray) -> np.ndarray:
        """Mask (T, N, 3) of components the calibrated model can be compared with:
        finite, below the clip level (or the sensor range) and not on a masked axis."""
        b = np.asarray(readings, dtype=np.float64)
        ok = np.isfinite(b)
        clip = self.doc.get("clip_uT")
        lim = (float(clip) - self.rig.sensor.lsb_uT * 0.51) if clip else self.rig.range_uT_axes
        ok &= np.abs(np.nan_to_num(b)) < lim
        for i, a in self.doc.get("masked_axes", []):
            ok[..., int(i), int(a)] = False
        return ok


class PIRNet:
    """A PIRNet bound to its rig and normalisation: physical units in and out.

    Parameters
    ----------
    config : PIRNetConfig
        Architecture (``arch`` ``"auto"`` is resolved for the rig; :attr:`config`
        holds the resolved copy).
    rig : Rig
        The rig (grid architecture: ``grid_shape`` must match ``config.rows ×
        config.cols``).
    norm : Normalization
    background_uT : ndarray, shape (N, 3), optional
        Mean magnet-removed readings of the training recording (subtracted
        from recordings that carry no background block of their own).
    state_dict : dict, optional
        Weights (from a saved model).
    info : dict, optional
        Free-form training record stored with the model.
    base : CalibratedBase or dict, optional
        What ``B_sim`` is: None for the point dipole (the default), else a
        calibrated model (a :class:`CalibratedBase` or the ``model.json``
        document); its rig must match ``rig``.
    """

    def __init__(
        self,
        config: PIRNetConfig,
        rig: Rig,
        norm: Normalization,
        *,
        background_uT: Optional[np.ndarray] = None,
        state_dict: Optional[dict[str, Any]] = None,
        info: Optional[dict[str, Any]] = None,
        base: Union[CalibratedBase, dict[str, Any], None] = None,
    ) -> None:
        torch = require_torch()
        self.config, self.rig, self.norm = resolve_config(config, rig), rig, norm
        self.background_uT = None if background_uT is None else np.asarray(background_uT, dtype=np.float64)
        self.info: dict[str, Any] = dict(info or {})
        self.base: Optional[CalibratedBase] = (
            base if isinstance(base, CalibratedBase) or base is None else CalibratedBase(base, rig)
        )
        if self.base is not None and self.base.n_sensors != rig.n_sensors:
            raise MagrsError(f"base model: {self.base.n_sensors} sensors, the rig has {rig.n_sensors}")
        rot = rig.rotations
        self._rot = None if rot is None else torch.tensor(rot, dtype=torch.float64)  # (N, 3, 3) sensor -> array
        if self.config.arch == "grid":
            cells = rig.grid_index
            assert cells is not None  # resolve_config checked the grid
            self._cells = torch.from_numpy(cells.ravel().copy())  # sensor index at each cell, row-major
            self._order = torch.from_numpy(np.argsort(cells.ravel()))  # cell of each sensor
            xy = (rig.sensor_positions[cells.ravel(), :2] - np.array(norm.xy_center_mm)) / np.array(norm.xy_scale_mm)
            coords = torch.tensor(xy.T.reshape(2, *cells.shape), dtype=torch.float32)
            self.net = _modules()(self.config, coords)
        else:
            geo = sensor_geometry(rig.sensor_positions, self.config.neighbour_scale, self.config.fourier)
            self.net = pointset_module()(self.config, geo)
        if state_dict is not None:
            self.net.load_state_dict(state_dict)
        self.net.eval()
        self._sensors = torch.tensor(rig.sensor_positions, dtype=torch.float32)
        self._sensors64 = torch.tensor(rig.sensor_positions, dtype=torch.float64)

    @property
    def arch(self) -> str:
        """``"grid"`` or ``"pointset"``."""
        return self.config.arch

    def _with(self, state_dict: dict[str, Any]) -> PIRNet:
        """Load ``state_dict`` (strict: every weight, each of its shape) and return self."""
        self.net.load_state_dict(state_dict)
        self.net.eval()
        return self

    # ------------------------------------------------------------ tensors
    def to_map(self, b: Tensor) -> Tensor:
        """(B, N, 3) sensor order -> (B, 3, R, C) map (grid: each cell holds the
        sensor ``rig.grid_index`` names) or (B, 3, N) (point set)."""
        if self.config.arch != "grid":
            return b.permute(0, 2, 1)
        g = b[:, self._cells]  # (B, R·C, 3) in cell order
        return g.reshape(b.shape[0], self.config.rows, self.config.cols, 3).permute(0, 3, 1, 2)

    def from_map(self, m: Tensor) -> Tensor:
        """(B, 3, R, C) map (or (B, 3, N)) -> (B, N, 3) in the rig's sensor order."""
        if self.config.arch != "grid":
            return m.permute(0, 2, 1)
        return m.permute(0, 2, 3, 1).reshape(m.shape[0], -1, 3)[:, self._order]

    def pose_in(self, poses: Tensor) -> Tensor:
        """Normalised pose (B, 6): position scaled to about [−1, 1], unit axis."""
        c = poses.new_tensor(self.norm.pos_center_mm)
        s = poses.new_tensor(self.norm.pos_scale_mm)
        u = poses[:, 3:] / poses[:, 3:].norm(dim=1, keepdim=True)
        return torch_cat([(poses[:, :3] - c) / s, u])

    def _net(self, b_in: Tensor, p_in: Tensor, extra: Optional[tuple[Tensor, Tensor]]) -> Tensor:
        """The network on normalised inputs: b_in (B, N, 3), p_in (B, 6) and, for the
        point set, ``extra`` = (rel (B, N, 3), jac (B, N, 3, 3)) of :meth:`_extra`
        -> normalised ΔB (B, N, 3)."""
        if extra is None:
            return self.from_map(self.net(self.to_map(b_in), p_in))
        return self.net(b_in, p_in, *extra)

    def _extra(self, poses: Tensor, sensors: Optional[Tensor] = None) -> Optional[tuple[Tensor, Tensor]]:
        """Point set: the sensors (N, 3) mm (default: the rig's) relative to the magnet
        centres over the workspace scale (B, N, 3), and the normalised dipole
        Jacobian at them (B, N, 3, 3), in the dtype of ``poses`` (B, 6); None for the grid."""
        if self.config.arch == "grid":
            return None
        s = (self._sensors64 if sensors is None else sensors).to(poses.dtype)
        rel = (s[None] - poses[:, None, :3]) / poses.new_tensor(self.norm.pos_scale_mm)
        jac = dipole_jacobian_t(s, poses, self.rig.magnet.strength_uT_mm3) * (JAC_LENGTH_MM / self.norm.b_scale_uT)
        return rel, jac

    def delta_t(self, b_sim: Tensor, poses: Tensor, sensors: Optional[Tensor] = None) -> Tensor:
        """``ΔB`` (B, N, 3) uT, array axes, from ``B_sim`` (B, N, 3) uT (array axes) and
        poses (B, 6), differentiable; ``sensors`` (N, 3) mm: shifted sensor positions
        (point set, divergence term)."""
        extra = self._extra(poses, sensors)
        return self._net(b_sim / self.norm.b_scale_uT, self.pose_in(poses), extra) * self.norm.delta_scale_uT

    def delta_lm_t(self, b_sim: Tensor, p: Tensor, u: Tensor) -> Tensor:
        """``ΔB`` (n, N, 3) uT float64 (array axes) for float64 ``B_sim`` (n, N, 3) at
        centres ``p`` (n, 3) mm and unit axes ``u`` (n, 3): the direct LM's forward
        model (normalised in float64, network in float32)."""
        pc = p.new_tensor(self.norm.pos_center_mm)
        ps = p.new_tensor(self.norm.pos_scale_mm)
        extra = self._extra(torch_cat([p, u]))
        extra = None if extra is None else (extra[0].float(), extra[1].float())
        p_in = torch_cat([(p - pc) / ps, u]).float()
        return self._net((b_sim / self.norm.b_scale_uT).float(), p_in, extra).double() * self.norm.delta_scale_uT

    def delta_shifted_t(self, poses: Tensor, step_mm: Optional[float] = None, t: Any = None) -> Tensor:
        """``ΔB`` on the six shifted arrays, (B, 6, 3, R, C) uT (point set: (B, 6, 3, N)),
        array axes (for :func:`divergence`).

        ``B_sim`` of the shifted arrays comes from the base: the dipole at the
        shifted sensors, or the calibrated model with its ``sensor_positions_mm``
        shifted (at times ``t`` (B,) s, default 0; raw readings rotated into the
        array axes)."""
        torch = require_torch()
        h = self.config.div_step_mm if step_mm is None else float(step_mm)
        outs = []
        if self.base is not None:
            pnp = poses.detach().double().numpy()
            tnp = None if t is None else np.asarray(t, dtype=np.float64).reshape(-1)
            for d, spec in zip(SHIFTS, self.base.shifted_specs(h)):
                b = torch.from_numpy(self.base.field(pnp, tnp, spec_json=spec)).to(poses.dtype)
                b = rotate_t(self._rot, b, to_sensor=False)
                s = self._sensors.to(poses.dtype) + poses.new_tensor(d * h)
                outs.append(self.to_map(self.delta_t(b, poses, s)))
            return torch.stack(outs, dim=1)
        for d in SHIFTS:
            s = self._sensors.to(poses.dtype) + poses.new_tensor(d * h)
            b = dipole_torch(s, poses, self.rig.magnet.strength_uT_mm3)
            outs.append(self.to_map(self.delta_t(b, poses, s)))
        return torch.stack(outs, dim=1)

    # -------------------------------------------------------------- numpy
    def delta(self, b_sim: Any, poses: Any, *, batch: int = 8192) -> np.ndarray:
        """``ΔB`` (P, N, 3) uT, array axes, for base fields ``b_sim`` (P, N, 3) uT in the
        array axes (:meth:`base_field` rotated by ``rig.to_array_axes``) at poses (P, 6)."""
        torch = require_torch()
        b = np.asarray(b_sim, dtype=np.float32).reshape(-1, self.rig.n_sensors, 3)
        p = np.asarray(poses, dtype=np.float32).reshape(-1, 6)
        if len(b) != len(p):
            raise MagrsError(f"b_sim and poses: {len(b)} and {len(p)} rows")
        out = np.empty(b.shape, dtype=np.float64)
        with torch.no_grad():
            for s in range(0, len(b), batch):
                out[s : s + batch] = self.delta_t(
                    torch.from_numpy(b[s : s + batch]), torch.from_numpy(p[s : s + batch])
                ).numpy()
        return out

    @property
    def base_name(self) -> str:
        """``"dipole"`` or ``"calibrated"`` (the base model ``B_sim`` comes from)."""
        return "dipole" if self.base is None else "calibrated"

    @property
    def subtracts_background(self) -> bool:
        """Readings go in background-subtracted (dipole base) or raw (calibrated
        base: the calibrated model holds its own background terms)."""
        return self.base is None

    def base_field(self, poses: Any, t: Any = None) -> np.ndarray:
        """``B_sim`` (P, N, 3) uT at poses (P, 6), in the sensors' own axes (as the
        rig reads): :func:`magrs.simulate` of the dipole, or the calibrated
        model's raw readings at times ``t`` (P,) s (default 0)."""
        p = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
        if self.base is not None:
            return self.base.field(p, t)
        from ..physics.simulation import simulate

        return simulate(self.rig, p)

    def corrected_field(self, poses: Any, t: Any = None) -> np.ndarray:
        """``B_corr = B_sim + ΔB`` (P, N, 3) uT at poses (P, 6): the learned
        forward model. Dipole base: before background, ``B_sim`` from
        :func:`magrs.simulate`. Calibrated base: raw readings (its background
        terms included), poses in its reference frame, times ``t`` (P,) s.
        In the sensors' own axes, like the readings (``ΔB`` is computed in the
        array axes and rotated back)."""
        p = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
        b = self.base_field(p, t)
        if self._rot is None:
            return b + self.delta(b, p)
        return b + self.rig.to_sensor_axes(self.delta(self.rig.to_array_axes(b), p))

    def n_parameters(self) -> int:
        """Number of trainable parameters."""
        return int(sum(p.numel() for p in self.net.parameters()))

    # --------------------------------------------------------------- file
    def save(self, path: Union[str, Path]) -> None:
        """``torch.save`` a plain dict: format, version, arch, config, rig, normalisation,
        weights and, for a calibrated base, ``base_model``. A grid model keeps the
        config keys older readers know (version 1 for the dipole base, 2 for a
        calibrated one); a point-set model is version 3."""
        torch = require_torch()
        extra: dict[str, Any] = {} if self.base is None else {"base_model": json.dumps(self.base.doc)}
        cfg = asdict(self.config)
        if self.config.arch == "grid":
            cfg = {k: cfg[k] for k in GRID_CONFIG_KEYS}
            version = 1 if self.base is None else MODEL_VERSION
        else:
            version = POINTSET_VERSION
        with atomic_output(path) as tmp:
            torch.save(self._file_doc(cfg, version, extra), str(tmp))

    def _file_doc(self, cfg: dict[str, Any], version: int, extra: dict[str, Any]) -> dict[str, Any]:
        """The dict :meth:`save` writes."""
        return {
            "format": MODEL_FORMAT,
            "version": version,
            "arch": self.config.arch,
            "config": cfg,
            "rig": self.rig.to_dict(),
            "normalization": asdict(self.norm),
            "background_uT": None if self.background_uT is None else self.background_uT.tolist(),
            "state_dict": self.net.state_dict(),
            "info": self.info,
            **extra,
        }


def torch_cat(parts: list[Any]) -> Any:
    """``torch.cat(parts, dim=1)``."""
    return require_torch().cat(parts, dim=1)


def load_pirnet(path: Union[str, Path]) -> PIRNet:
    """Load a model written by :meth:`PIRNet.save` (no training state needed).

    Opened with ``torch.load(weights_only=True)``; every item is checked
    (:mod:`magrs.learn.checkpoint`): a :class:`~magrs.errors.FormatError` naming
    the item for a wrong type, shape, range, NaN weight or unknown key."""
    from .checkpoint import CheckpointItems, one_line, read_checkpoint

    torch = require_torch()
    items = CheckpointItems(read_checkpoint(path, torch), path, torch)
    if not isinstance(items.get("format"), str) or items.get("format") != MODEL_FORMAT:
        raise FormatError(f"{path}: not a magrs PIRNet model (no format {MODEL_FORMAT!r})")
    version = items.get("version")
    if type(version) is not int or version not in SUPPORTED_VERSIONS:
        known = ", ".join(str(v) for v in SUPPORTED_VERSIONS)
        raise items.fail("version", f"version {version!r} is not supported ({known})")
    cfg = _checkpoint_config(items)
    norm = items.dataclass_of("normalization", Normalization, lambda k, v: _norm_value(items, k, v))
    try:
        rig = Rig.from_dict(items.require("rig"))
    except MagrsError as e:  # names rig.<key> itself
        if str(e).startswith("rig"):
            raise FormatError(one_line(f"{path}: PIRNet model item {e}")) from None
        raise items.fail("rig", str(e)) from None
    bg = items.array("background_uT", items.get("background_uT"), (rig.n_sensors, 3))
    base = items.get("base_model")
    if base is not None:
        if not isinstance(base, str):
            raise items.fail("base_model", f"expected a JSON string, got {type(base).__name__}")
        try:
            base = json.loads(base)
        except (json.JSONDecodeError, RecursionError) as e:
            raise items.fail("base_model", f"not valid JSON ({e})") from None
    info = items.get("info")
    if info is not None and not isinstance(info, dict):
        raise items.fail("info", f"expected a table, got {type(info).__name__}")
    return _checkpoint_model(items, cfg, rig, norm, bg, base, info)


def _checkpoint_config(items: Any) -> PIRNetConfig:
    """The architecture of a checkpoint (``arch`` from the file, else the config, else the grid)."""
    from .checkpoint import CONFIG_LIMITS

    def check(name: str, v: Any) -> Any:
        key = name.split(".", 1)[1]
        if key in CONFIG_LIMITS:
            return items.integer(name, v, *CONFIG_LIMITS[key])
        if key == "coord_channels":
            if not isinstance(v, bool):
                raise items.fail(name, f"must be true or false, got {v!r}"[:200])
            return v
        if key == "arch":
            if not isinstance(v, str) or v not in ARCHS:
                raise items.fail(name, f"must be one of {ARCHS}, got {v!r}"[:200])
            return v
        return items.number(name, v, positive=True)

    cfg = items.dataclass_of("config", PIRNetConfig, check)
    arch = items.get("arch", items.table("config").get("arch", "grid"))  # files before the point set: the grid
    if not isinstance(arch, str) or arch not in ARCHS:
        raise items.fail("arch", f"must be one of {ARCHS}, got {arch!r}"[:200])
    return dataclasses.replace(cfg, arch=arch)


def _norm_value(items: Any, name: str, v: Any) -> Any:
    key = name.split(".", 1)[1]
    if key in ("b_scale_uT", "delta_scale_uT"):
        return items.number(name, v, positive=True)
    return items.vector(name, v, 3 if key.startswith("pos") else 2, positive=key.endswith("scale_mm"))


def _checkpoint_model(
    items: Any, cfg: PIRNetConfig, rig: Rig, norm: Normalization, bg: Any, base: Any, info: Any
) -> PIRNet:
    """The :class:`PIRNet` of checked items; the weights must fit the architecture."""
    from .checkpoint import state_dict_error

    weights = items.weights()
    try:
        model = PIRNet(cfg, rig, norm, background_uT=bg, state_dict=None, info=info, base=base)._with(weights)
    except MagrsError as e:
        if isinstance(e, FormatError):
            raise
        raise items.fail("base_model" if base is not None and "base" in str(e) else "config", str(e)) from None
    except RuntimeError as e:
        raise items.fail("state_dict", f"does not fit the architecture ({state_dict_error(e)})") from None
    torch = require_torch()
    for k, t in model.net.state_dict().items():  # float64 weights beyond float32 overflow on loading
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise items.fail(f"state_dict[{k!r}]", "overflows the network's float32 weights")
    return model


def _tangent_basis_t(u: Tensor) -> tuple[Tensor, Tensor]:
    """Duff et al.'s orthonormal basis of the plane orthogonal to unit u (B, 3),
    the same as the Rust core's ``tangent_basis``."""
    torch = require_torch()
    x, y, z = u[:, 0], u[:, 1], u[:, 2]
    sign = torch.where(z >= 0, torch.ones_like(z), -torch.ones_like(z))
    a = -1.0 / (sign + z)
    b = x * y * a
    e1 = torch.stack([1.0 + sign * x * x * a, sign * b, -sign * x], dim=1)
    e2 = torch.stack([b, sign + y * y * a, -y], dim=1)
    return e1, e2


def _exp_map_t(u: Tensor, t: Tensor) -> Tensor:
    """Rotate unit u (B, 3) by the tangent vector t (B, 3)."""
    th = t.norm(dim=1, keepdim=True)
    small = th < 1e-12
    safe = th.clamp(min=1e-12)
    v = u * th.cos() + t * (th.sin() / safe)
    v = v.where(~small, u + t)
    return v / v.norm(dim=1, keepdim=True)


def _batched_lm(resid: Callable[[Tensor, Tensor], Tensor], p: Tensor, u: Tensor, iterations: int) -> tuple[Tensor, ...]:
    """A fixed number of LM iterations on every frame at once (the tangent-plane
    pose of the Rust LM, forward-difference Jacobians, per-frame Marquardt
    damping). ``resid(p, u)`` maps stacked copies of the (n, 3) centres and
    (n, 3) axes to weighted residuals (k·n, M). Returns ``p, u, r, cost, jtj``."""
    torch = require_torch()
    n = len(p)
    eps = (1e-2, 1e-2, 1e-2, 1e-4, 1e-4)
    eps_t = torch.tensor(eps, dtype=torch.float64)
    mu = torch.full((n,), 1e-3, dtype=torch.float64)
    r = resid(p, u)
    cost = (r * r).sum(1)
    jtj = torch.zeros((n, 5, 5), dtype=torch.float64)
    for _ in range(max(1, iterations)):
        e1, e2 = _tangent_basis_t(u)
        ps_, us_ = [], []
        for j in range(5):
            if j < 3:
                dp = torch.zeros_like(p)
                dp[:, j] = eps[j]
                ps_.append(p + dp)
                us_.append(u)
            else:
                ps_.append(p)
                us_.append(_exp_map_t(u, (e1 if j == 3 else e2) * eps[j]))
        rj = resid(torch.cat(ps_), torch.cat(us_)).reshape(5, n, -1)
        jac = ((rj - r[None]) / eps_t[:, None, None]).permute(1, 2, 0)  # (n, M, 5)
        jtj = jac.transpose(1, 2) @ jac  # (n, 5, 5)
        jtr = (jac.transpose(1, 2) @ r[:, :, None])[:, :, 0]
        diag = torch.diagonal(jtj, dim1=1, dim2=2).clamp(min=1e-12)
        delta = -torch.linalg.solve(jtj + torch.diag_embed(mu[:, None] * diag), jtr)
        pn = p + delta[:, :3]
        un = _exp_map_t(u, e1 * delta[:, 3:4] + e2 * delta[:, 4:5])
        rn = resid(pn, un)
        cn = (rn * rn).sum(1)
        ok = torch.isfinite(cn) & (cn < cost)
        p = torch.where(ok[:, None], pn, p)
        u = torch.where(ok[:, None], un, u)
        r = torch.where(ok[:, None], rn, r)
        cost = torch.where(ok, cn, cost)
        mu = torch.where(ok, (mu / 3.0).clamp(min=1e-9), (mu * 4.0).clamp(max=1e9))
    return p, u, r, cost, jtj


def localize_direct(
    model: PIRNet,
    readings: Any,
    init: Any,
    *,
    iterations: int = 8,
    sigma_uT: Optional[float] = None,
    batch: int = 4096,
    t: Any = None,
    method: str = "auto",
) -> dict[str, np.ndarray]:
    """The direct variant: Levenberg–Marquardt on the PIRNet-corrected forward
    model ``B_sim(pose) + ΔB(B_sim, pose)`` itself, batched over frames.

    ``method="chord"`` (the default for a dipole base, ``"auto"``):
    :func:`magrs.learn.direct.localize_direct_chord` — the dipole Jacobian
    analytic, the network's taken once per frame (shared by neighbouring
    frames) and kept, about one network evaluation per iteration; the same
    poses as ``"lm"`` within 1e-4 mm (tests), several times faster.
    ``method="lm"`` (the calibrated base's only one) is described next.

    Same parameterisation as the Rust localiser (centre + axis in its tangent
    plane, 5 unknowns); Jacobian by forward differences (0.01 mm, 1e-4 rad;
    base in float64, network in float32); per-frame Marquardt damping; missing (NaN) and saturated
    components are left out. With a calibrated base (``model.base``) ``B_sim``
    is the calibrated model (Rust ``simulate_model``, finite differences too),
    the residuals are weighted by its per-sensor ``1/σ`` and its masked axes
    and clipped components are left out.

    Parameters
    ----------
    model : PIRNet
    readings : array_like, shape (T, N, 3)
        Readings, uT, in the sensors' own axes (as the file stores them; the
        corrected model is rotated into them): background already subtracted
        (dipole base) or raw (calibrated base, whose model holds the background).
    init : array_like, shape (T, 6)
        Starting poses (e.g. the dipole LM's estimates; for a calibrated base
        the calibrated-model LM's, in its reference frame).
    iterations : int
        LM iterations (``"lm"``: fixed count, all frames together; ``"chord"``: at most).
    sigma_uT : float, optional
        Noise sigma for the covariance (default: the rig's; a calibrated base
        uses its own per-sensor noise).
    t : array_like, shape (T,), optional
        Frame times, s (calibrated base only: its time-dependent terms; default 0).
    method : {"auto", "chord", "lm"}
        The solver (above); ``"auto"``: ``"chord"`` for a dipole base, ``"lm"`` for a calibrated one.

    Returns
    -------
    dict
        ``pose`` (T, 6), ``residual_uT`` (T,), ``position_std_mm`` (T,) (the
        Cramér–Rao bound of the position from ``σ² (JᵀJ)⁻¹``).
    """
    torch = require_torch()
    b = np.asarray(readings, dtype=np.float64).reshape(-1, model.rig.n_sensors, 3)
    x0 = np.asarray(init, dtype=np.float64).reshape(-1, 6)
    if len(b) != len(x0):
        raise MagrsError(f"init: expected {len(b)} starting poses, got {len(x0)}")
    if method not in ("auto", "chord", "lm"):
        raise MagrsError(f"method: expected 'auto', 'chord' or 'lm', got {method!r}")
    if model.base is not None:
        if method == "chord":
            raise MagrsError("method: 'chord' needs a dipole-base PIRNet (a calibrated base: 'lm' or 'auto')")
        return _localize_direct_calibrated(model, b, x0, iterations=iterations, batch=batch, t=t)
    if method != "lm":
        from .direct import localize_direct_chord

        return localize_direct_chord(model, b, x0, iterations=iterations, sigma_uT=sigma_uT, batch=batch)
    sig = model.rig.sensor.noise_uT if sigma_uT is None else float(sigma_uT)
    model.net.eval()
    sensors = torch.tensor(model.rig.sensor_positions, dtype=torch.float64)
    k = model.rig.magnet.strength_uT_mm3
    r_max = torch.tensor(model.rig.range_uT_axes.reshape(-1))  # (N·3,) sensor axes
    out_pose = np.full_like(x0, np.nan)
    out_rms = np.full(len(b), np.nan)
    out_std = np.full(len(b), np.nan)

    def field(p: Tensor, u: Tensor) -> Tensor:
        bs = dipole_torch(sensors, torch.cat([p, u], dim=1), k)  # (n, N, 3) array axes
        b_corr = bs + model.delta_lm_t(bs, p, u)
        return rotate_t(model._rot, b_corr, to_sensor=True).reshape(len(p), -1)  # compared with raw readings

    with torch.no_grad():
        for s0 in range(0, len(b), batch):
            meas = torch.tensor(b[s0 : s0 + batch].reshape(-1, model.rig.n_sensors * 3))
            w = (torch.isfinite(meas) & (meas.abs() < r_max)).double()
            meas = torch.nan_to_num(meas)
            p = torch.tensor(x0[s0 : s0 + batch, :3])
            u = torch.tensor(x0[s0 : s0 + batch, 3:])
            u = u / u.norm(dim=1, keepdim=True)
            n = len(p)

            def resid(p: Tensor, u: Tensor, w: Tensor = w, meas: Tensor = meas) -> Tensor:
                return (field(p, u) - meas.repeat(len(p) // len(meas), 1)) * w.repeat(len(p) // len(w), 1)

            p, u, _r, cost, jtj = _batched_lm(resid, p, u, iterations)
            used = w.sum(1).clamp(min=1.0)
            cov = torch.linalg.pinv(jtj) * sig**2
            sl = slice(s0, s0 + n)
            out_pose[sl] = torch.cat([p, u], dim=1).numpy()
            out_rms[sl] = torch.sqrt(cost / used).numpy()
            out_std[sl] = torch.sqrt(torch.diagonal(cov[:, :3, :3], dim1=1, dim2=2).sum(1).clamp(min=0)).numpy()
    return {"pose": out_pose, "residual_uT": out_rms, "position_std_mm": out_std}


def _localize_direct_calibrated(
    model: PIRNet, b: np.ndarray, x0: np.ndarray, *, iterations: int, batch: int, t: Any
) -> dict[str, np.ndarray]:
    """:func:`localize_direct` for a calibrated base: whitened residuals
    ``w·(B_cal(pose, t) + ΔB − b)`` with the base's weights (1/σ, 0 where unusable)."""
    torch = require_torch()
    base = model.base
    assert base is not None
    tt = np.zeros(len(b)) if t is None else np.asarray(t, dtype=np.float64).reshape(-1)
    if len(tt) != len(b):
        raise MagrsError(f"t: expected {len(b)} frame times, got {len(tt)}")
    model.net.eval()
    w_all = base.weights(b)
    used_all = base.usable(b)
    out_pose = np.full_like(x0, np.nan)
    out_rms = np.full(len(b), np.nan)
    out_std = np.full(len(b), np.nan)

    def field(p: Tensor, u: Tensor, tc: np.ndarray) -> Tensor:
        reps = len(p) // len(tc)
        bs = torch.from_numpy(base.field(torch.cat([p, u], dim=1).numpy(), np.tile(tc, reps)))  # sensor axes
        d = model.delta_lm_t(rotate_t(model._rot, bs, to_sensor=False), p, u)  # array axes
        return (bs + rotate_t(model._rot, d, to_sensor=True)).reshape(len(p), -1)

    with torch.no_grad():
        for s0 in range(0, len(b), batch):
            sl0 = slice(s0, s0 + batch)
            meas = torch.tensor(np.nan_to_num(b[sl0]).reshape(len(b[sl0]), -1))
            w = torch.tensor(w_all[sl0].reshape(len(b[sl0]), -1))
            tc = tt[sl0]
            good = np.all(np.isfinite(x0[sl0]), axis=1)
            p = torch.tensor(np.where(good[:, None], x0[sl0], 0.0)[:, :3])
            u = torch.tensor(np.where(good[:, None], x0[sl0], [0.0, 0.0, 0.0, 0.0, 0.0, 1.0])[:, 3:])
            p = p + torch.tensor(np.where(good, 0.0, 100.0))[:, None] * torch.tensor([0.0, 0.0, 1.0])
            u = u / u.norm(dim=1, keepdim=True)
            n = len(p)

            def resid(p: Tensor, u: Tensor, w: Tensor = w, meas: Tensor = meas, tc: np.ndarray = tc) -> Tensor:
                k = len(p) // len(meas)
                return (field(p, u, tc) - meas.repeat(k, 1)) * w.repeat(k, 1)

            p, u, _r, _cost, jtj = _batched_lm(resid, p, u, iterations)
            mask = torch.tensor(used_all[sl0].reshape(n, -1).astype(np.float64))
            raw = (field(p, u, tc) - meas) * mask
            cov = torch.linalg.pinv(jtj)  # whitened residuals: the covariance is (JᵀJ)⁻¹
            sl = slice(s0, s0 + n)
            pose = torch.cat([p, u], dim=1).numpy()
            pose[~good] = np.nan
            out_pose[sl] = pose
            out_rms[sl] = torch.sqrt((raw * raw).sum(1) / mask.sum(1).clamp(min=1.0)).numpy()
            out_std[sl] = torch.sqrt(torch.diagonal(cov[:, :3, :3], dim1=1, dim2=2).sum(1).clamp(min=0)).numpy()
    out_rms[~np.all(np.isfinite(out_pose), axis=1)] = np.nan
    return {"pose": out_pose, "residual_uT": out_rms, "position_std_mm": out_std}


__all__ = [
    "ARCHS",
    "MODEL_FORMAT",
    "MODEL_VERSION",
    "POINTSET_VERSION",
    "SHIFTS",
    "SUPPORTED_VERSIONS",
    "CalibratedBase",
    "Normalization",
    "PIRNet",
    "PIRNetConfig",
    "dipole_torch",
    "divergence",
    "grid_of",
    "load_pirnet",
    "localize_direct",
    "require_torch",
    "resolve_config",
]
