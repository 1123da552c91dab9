"""PIRNet: the physics-informed residual network of the seed paper (section II-B, Fig. 2).

PIRNet learns the residual ``ΔB`` that turns the point-dipole prediction
``B_sim`` of a pose into what the rig really reads: ``B_corr = B_sim + ΔB``.
Shapes (``R × C`` from ``rig.grid_shape``, any rectangular array)::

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

torch is optional (``pip install 'magrs[ml]'``); this module imports it
lazily, so ``import magrs`` works without it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np

from .errors import MagrsError
from .rig import Rig

Tensor = Any
"""A ``torch.Tensor`` (torch is imported lazily, so annotations use this alias)."""

MODEL_FORMAT = "magrs-pirnet"
MODEL_VERSION = 1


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
        Sensor grid ``R × C`` (``rig.grid_shape``), row-major, x fastest.
    features : int
        Feature channels ``F`` of both branches.
    blocks : int
        Residual blocks of the CNN branch.
    hidden : int
        Width of the physics-encoder MLP.
    coord_channels : bool
        Append normalised sensor x, y as input channels (CoordConv).
    div_step_mm : float
        Shift ``h`` of the arrays used for the divergence, mm.
    """

    rows: int = 5
    cols: int = 5
    features: int = 32
    blocks: int = 3
    hidden: int = 64
    coord_channels: bool = True
    div_step_mm: float = 2.0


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
        lo, hi = rig.workspace.as_array()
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
        raise MagrsError("rig.grid_shape: PIRNet needs a rectangular sensor grid (rows, cols); this rig has none")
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


def dipole_torch(sensors: Tensor, poses: Tensor, strength: float) -> Tensor:
    """Point-dipole field (B, N, 3) uT at sensors (N, 3) mm for poses (B, 6)
    (axis normalised here), strength in uT·mm³: the same model as
    :func:`magrs.simulate` with ``model="dipole"``, differentiable."""
    torch = require_torch()
    u = poses[:, None, 3:] / torch.linalg.norm(poses[:, 3:], dim=1)[:, None, None]
    r = sensors[None, :, :] - poses[:, None, :3]  # (B, N, 3)
    r2 = (r * r).sum(-1, keepdim=True)
    inv3 = r2.pow(-1.5)
    ur = (u * r).sum(-1, keepdim=True)
    return strength * (3.0 * ur * r * inv3 / r2 - u * inv3)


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


class PIRNet:
    """A PIRNet bound to its rig and normalisation: physical units in and out.

    Parameters
    ----------
    config : PIRNetConfig
    rig : Rig
        The rig (``grid_shape`` must match ``config.rows × config.cols``).
    norm : Normalization
    background_uT : ndarray, shape (N, 3), optional
        Mean magnet-removed readings of the training recording (subtracted
        from recordings that carry no background block of their own).
    state_dict : dict, optional
        Weights (from a saved model).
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
    ) -> None:
        torch = require_torch()
        rows, cols = grid_of(rig)
        if (rows, cols) != (config.rows, config.cols):
            raise MagrsError(f"config: grid {config.rows}x{config.cols} does not match the rig's {rows}x{cols}")
        self.config, self.rig, self.norm = config, rig, norm
        self.background_uT = None if background_uT is None else np.asarray(background_uT, dtype=np.float64)
        self.info: dict[str, Any] = dict(info or {})
        xy = (rig.sensor_positions[:, :2] - np.array(norm.xy_center_mm)) / np.array(norm.xy_scale_mm)
        coords = torch.tensor(xy.T.reshape(2, rows, cols), dtype=torch.float32)
        self.net = _modules()(config, coords)
        if state_dict is not None:
            self.net.load_state_dict(state_dict)
        self.net.eval()
        self._sensors = torch.tensor(rig.sensor_positions, dtype=torch.float32)

    # ------------------------------------------------------------ tensors
    def to_map(self, b: Tensor) -> Tensor:
        """(B, N, 3) sensor order -> (B, 3, R, C) map."""
        return b.reshape(b.shape[0], self.config.rows, self.config.cols, 3).permute(0, 3, 1, 2)

    def from_map(self, m: Tensor) -> Tensor:
        """(B, 3, R, C) map -> (B, N, 3) sensor order."""
        return m.permute(0, 2, 3, 1).reshape(m.shape[0], -1, 3)

    def pose_in(self, poses: Tensor) -> Tensor:
        """Normalised pose (B, 6): position scaled to about [−1, 1], unit axis."""
        c = poses.new_tensor(self.norm.pos_center_mm)
        s = poses.new_tensor(self.norm.pos_scale_mm)
        u = poses[:, 3:] / poses[:, 3:].norm(dim=1, keepdim=True)
        return torch_cat([(poses[:, :3] - c) / s, u])

    def delta_t(self, b_sim: Tensor, poses: Tensor) -> Tensor:
        """``ΔB`` (B, N, 3) uT from ``B_sim`` (B, N, 3) uT and poses (B, 6), differentiable."""
        out = self.net(self.to_map(b_sim / self.norm.b_scale_uT), self.pose_in(poses))
        return self.from_map(out) * self.norm.delta_scale_uT

    def delta_shifted_t(self, poses: Tensor, step_mm: Optional[float] = None) -> Tensor:
        """``ΔB`` on the six shifted arrays, (B, 6, 3, R, C) uT (for :func:`divergence`)."""
        torch = require_torch()
        h = self.config.div_step_mm if step_mm is None else float(step_mm)
        outs = []
        for d in SHIFTS:
            s = self._sensors.to(poses.dtype) + poses.new_tensor(d * h)
            b = dipole_torch(s, poses, self.rig.magnet.strength_uT_mm3)
            outs.append(self.to_map(self.delta_t(b, poses)))
        return torch.stack(outs, dim=1)

    # -------------------------------------------------------------- numpy
    def delta(self, b_sim: Any, poses: Any, *, batch: int = 8192) -> np.ndarray:
        """``ΔB`` (P, N, 3) uT for dipole readings ``b_sim`` (P, N, 3) uT at poses (P, 6)."""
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

    def corrected_field(self, poses: Any) -> np.ndarray:
        """``B_corr = B_sim + ΔB`` (P, N, 3) uT at poses (P, 6): the learned
        forward model (before background), ``B_sim`` from :func:`magrs.simulate`."""
        from .simulation import simulate

        p = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
        b = simulate(self.rig, p)
        return b + self.delta(b, p)

    def n_parameters(self) -> int:
        """Number of trainable parameters."""
        return int(sum(p.numel() for p in self.net.parameters()))

    # --------------------------------------------------------------- file
    def save(self, path: Union[str, Path]) -> None:
        """``torch.save`` a plain dict: format, version, config, rig, normalisation, weights."""
        torch = require_torch()
        torch.save(
            {
                "format": MODEL_FORMAT,
                "version": MODEL_VERSION,
                "config": asdict(self.config),
                "rig": self.rig.to_dict(),
                "normalization": asdict(self.norm),
                "background_uT": None if self.background_uT is None else self.background_uT.tolist(),
                "state_dict": self.net.state_dict(),
                "info": self.info,
            },
            str(path),
        )


def torch_cat(parts: list[Any]) -> Any:
    """``torch.cat(parts, dim=1)``."""
    return require_torch().cat(parts, dim=1)


def load_pirnet(path: Union[str, Path]) -> PIRNet:
    """Load a model written by :meth:`PIRNet.save` (no training state needed)."""
    torch = require_torch()
    try:
        d = torch.load(str(path), map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise MagrsError(f"{path}: no such PIRNet model file") from None
    except Exception as e:  # torch raises many kinds for a bad file
        raise MagrsError(f"{path}: not a readable PIRNet model ({type(e).__name__}: {e})") from None
    if not isinstance(d, dict) or d.get("format") != MODEL_FORMAT:
        raise MagrsError(f"{path}: not a magrs PIRNet model (no format {MODEL_FORMAT!r})")
    if d.get("version") != MODEL_VERSION:
        raise MagrsError(f"{path}: PIRNet model version {d.get('version')} is not supported ({MODEL_VERSION})")
    try:
        cfg = PIRNetConfig(**d["config"])
        nd = dict(d["normalization"])
        norm = Normalization(**{k: tuple(v) if isinstance(v, list) else v for k, v in nd.items()})  # type: ignore[arg-type]
        rig = Rig.from_dict(d["rig"])
        bg = d.get("background_uT")
        return PIRNet(
            cfg,
            rig,
            norm,
            background_uT=None if bg is None else np.asarray(bg),
            state_dict=d["state_dict"],
            info=d.get("info"),
        )
    except (KeyError, TypeError, RuntimeError) as e:
        raise MagrsError(f"{path}: malformed PIRNet model ({type(e).__name__}: {e})") from None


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


def localize_direct(
    model: PIRNet,
    readings: Any,
    init: Any,
    *,
    iterations: int = 8,
    sigma_uT: Optional[float] = None,
    batch: int = 4096,
) -> dict[str, np.ndarray]:
    """The direct variant: Levenberg–Marquardt on the PIRNet-corrected forward
    model ``B_sim(pose) + ΔB(B_sim, pose)`` itself, batched over frames in torch.

    Same parameterisation as the Rust localiser (centre + axis in its tangent
    plane, 5 unknowns); Jacobian by forward differences (0.01 mm, 1e-4 rad;
    dipole in float64, network in float32); per-frame Marquardt damping; missing (NaN) and saturated
    components are left out.

    Parameters
    ----------
    model : PIRNet
    readings : array_like, shape (T, N, 3)
        Readings, uT (background already subtracted).
    init : array_like, shape (T, 6)
        Starting poses (e.g. the dipole LM's estimates).
    iterations : int
        LM iterations (fixed count, all frames together).
    sigma_uT : float, optional
        Noise sigma for the covariance (default: the rig's).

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
    sig = model.rig.sensor.noise_uT if sigma_uT is None else float(sigma_uT)
    net = model.net.eval()
    sensors = torch.tensor(model.rig.sensor_positions, dtype=torch.float64)
    k = model.rig.magnet.strength_uT_mm3
    nb = model.norm.b_scale_uT
    ns = model.norm.delta_scale_uT
    pc = torch.tensor(model.norm.pos_center_mm, dtype=torch.float64)
    ps = torch.tensor(model.norm.pos_scale_mm, dtype=torch.float64)
    r_max = model.rig.sensor.range_uT
    out_pose = np.full_like(x0, np.nan)
    out_rms = np.full(len(b), np.nan)
    out_std = np.full(len(b), np.nan)

    def field(p: Tensor, u: Tensor) -> Tensor:
        pose = torch.cat([p, u], dim=1)
        bs = dipole_torch(sensors, pose, k)
        m = model.to_map(bs / nb).float()
        d = model.from_map(net(m, torch.cat([(p - pc) / ps, u], dim=1).float())).double() * ns
        return (bs + d).reshape(len(p), -1)

    with torch.no_grad():
        for s0 in range(0, len(b), batch):
            meas = torch.tensor(b[s0 : s0 + batch].reshape(-1, model.rig.n_sensors * 3))
            w = (torch.isfinite(meas) & (meas.abs() < r_max)).double()
            meas = torch.nan_to_num(meas)
            p = torch.tensor(x0[s0 : s0 + batch, :3])
            u = torch.tensor(x0[s0 : s0 + batch, 3:])
            u = u / u.norm(dim=1, keepdim=True)
            n = len(p)
            mu = torch.full((n,), 1e-3, dtype=torch.float64)

            def resid(p: Tensor, u: Tensor, w: Tensor = w, meas: Tensor = meas) -> Tensor:
                return (field(p, u) - meas.repeat(len(p) // len(meas), 1)) * w.repeat(len(p) // len(w), 1)

            r = resid(p, u)
            cost = (r * r).sum(1)
            jtj = torch.zeros((n, 5, 5), dtype=torch.float64)
            for _ in range(max(1, iterations)):
                e1, e2 = _tangent_basis_t(u)
                eps = (1e-2, 1e-2, 1e-2, 1e-4, 1e-4)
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
                jac = ((rj - r[None]) / torch.tensor(eps, dtype=torch.float64)[:, None, None]).permute(1, 2, 0)
                jtj = jac.transpose(1, 2) @ jac  # (n, 5, 5)
                jtr = (jac.transpose(1, 2) @ r[:, :, None])[:, :, 0]
                diag = torch.diagonal(jtj, dim1=1, dim2=2).clamp(min=1e-12)
                a = jtj + torch.diag_embed(mu[:, None] * diag)
                delta = -torch.linalg.solve(a, jtr)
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
            used = w.sum(1).clamp(min=1.0)
            cov = torch.linalg.pinv(jtj) * sig**2
            sl = slice(s0, s0 + n)
            out_pose[sl] = torch.cat([p, u], dim=1).numpy()
            out_rms[sl] = torch.sqrt(cost / used).numpy()
            out_std[sl] = torch.sqrt(torch.diagonal(cov[:, :3, :3], dim1=1, dim2=2).sum(1).clamp(min=0)).numpy()
    return {"pose": out_pose, "residual_uT": out_rms, "position_std_mm": out_std}


__all__ = [
    "MODEL_FORMAT",
    "MODEL_VERSION",
    "SHIFTS",
    "Normalization",
    "PIRNet",
    "PIRNetConfig",
    "dipole_torch",
    "divergence",
    "grid_of",
    "load_pirnet",
    "localize_direct",
    "require_torch",
]
