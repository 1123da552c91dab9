"""Localisation: the magnet pose of each frame, by the Rust Levenberg–Marquardt.

``magrs.localize`` solves each frame (T, N, 3) for the magnet centre and its
unit north-pole axis; the strength comes from the rig's magnet (or is
estimated), a uniform background field is optionally estimated too.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

from . import _core
from ._validate import poses_array, readings_array
from .errors import MagrsError
from .rig import Rig
from .simulation import source_kwargs

TERMINATIONS: tuple[str, ...] = tuple(_core.termination_names())
"""Solver termination reasons, indexed by the codes in :attr:`Localization.termination_code`."""


@dataclass
class Localization:
    """Per-frame results of :func:`localize` (T frames).

    Attributes
    ----------
    pose : ndarray, shape (T, 6)
        Magnet centre x, y, z (mm) and unit north-pole axis.
    residual_uT : ndarray, shape (T,)
        RMS of measured minus modelled readings over the components used.
    converged : ndarray of bool, shape (T,)
        The solver met a convergence test (cost, step or gradient tolerance).
    iterations : ndarray of int, shape (T,)
        LM iterations, summed over all starts tried for the frame.
    covariance : ndarray, shape (T, 6, 6)
        Covariance of (x, y, z, mx, my, mz) at the solution, ``sigma² (JᵀJ)⁻¹``
        with the noise sigma of the rig (the Cramér–Rao bound of the frame).
        The axis is solved in its tangent plane (2 unknowns), so the 6x6
        matrix is ``B C5 Bᵀ`` with ``B`` the tangent basis: rank 5, no
        variance along the axis itself.
    covariance_tangent : ndarray, shape (T, 9, 9)
        The full covariance in the solver's coordinates ``[x, y, z, t1, t2,
        k?, bx?, by?, bz?]`` (unused rows and columns are zero).
    strength : ndarray, shape (T,)
        Dipole strength, uT·mm³ (fixed or estimated).
    background_uT : ndarray, shape (T, 3)
        Uniform background field (zero unless estimated).
    termination_code : ndarray of uint8, shape (T,)
    multistart : ndarray of bool, shape (T,)
        Whether the frame was solved by multi-start (cold or fallback).
    n_used : ndarray of int, shape (T,)
        Reading components used (missing and saturated ones are left out).
    """

    pose: np.ndarray
    residual_uT: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    covariance: np.ndarray
    covariance_tangent: np.ndarray
    strength: np.ndarray
    background_uT: np.ndarray
    termination_code: np.ndarray
    multistart: np.ndarray
    n_used: np.ndarray

    @property
    def termination(self) -> list[str]:
        """Termination reason of each frame, as names."""
        return [TERMINATIONS[int(c)] for c in self.termination_code]

    @property
    def position_std_mm(self) -> np.ndarray:
        """(T,) square root of the trace of the position covariance (mm): the
        Cramér–Rao bound of the position error of each frame."""
        return np.sqrt(np.trace(self.covariance[:, :3, :3], axis1=1, axis2=2))

    def __len__(self) -> int:
        return int(self.pose.shape[0])


def localize(
    readings: Any,
    rig: Rig,
    *,
    init: Optional[Any] = None,
    track: bool = False,
    model: str = "dipole",
    fit_strength: bool = False,
    fit_background: bool = False,
    sigma_uT: Optional[float] = None,
    drop_saturated: bool = True,
    n_starts: int = 3,
    grid: tuple[int, int, int] = (5, 5, 3),
    max_iterations: int = 100,
    restart_rms_uT: Optional[float] = None,
    threads: Optional[int] = None,
) -> Localization:
    """Estimate the magnet pose of every frame.

    Parameters
    ----------
    readings : array_like, shape (T, N, 3) or (N, 3)
        Field readings, uT. NaN marks a missing reading; components at or
        beyond ``±rig.sensor.range_uT`` are saturated and left out (unless
        ``drop_saturated=False``).
    rig : Rig
        Sensor positions, magnet (strength) and workspace (multi-start grid).
    init : array_like, shape (6,) or (T, 6), optional
        A starting pose for the first frame (with ``track=True``, or for a
        single frame), or one per frame. Without it: deterministic multi-start
        over the workspace (grid seeds, moment solved linearly, the best
        ``n_starts`` refined by LM).
    track : bool
        Warm-start each frame from the previous solution; a frame whose RMS
        residual exceeds ``max(restart_rms_uT, 3 × previous)`` or that fails
        to converge is retried with multi-start. Long batches are split into
        one contiguous chunk per thread (each chunk head after the first is
        solved cold).
    model : str
        Source model: ``"dipole"``, ``"octupole"`` or ``"exact"`` (the rig's
        magnet body; see :data:`magrs.MODELS`). The multi-start seeds always
        come from the dipole's linear solve; the LM then uses the model.
    fit_strength, fit_background : bool
        Estimate the strength (uT·mm³) and/or a uniform background field.
    sigma_uT : float, optional
        Noise sigma per component for the covariance (default: the rig's).
    n_starts, grid : int, (int, int, int)
        Multi-start settings.
    max_iterations : int
        LM iteration cap per start.
    restart_rms_uT : float, optional
        Tracking fallback threshold (default ``10 × sigma``).
    threads : int, optional
        Worker threads (default: all cores).

    Returns
    -------
    Localization
    """
    if not isinstance(rig, Rig):
        raise MagrsError(f"rig: expected a magrs.Rig, got {type(rig).__name__}")
    kw = source_kwargs(rig, model)
    b, _single = readings_array("readings", readings, rig.n_sensors)
    sigma = rig.sensor.noise_uT if sigma_uT is None else float(sigma_uT)
    init_arr = None if init is None else poses_array("init", init)
    if init_arr is not None and init_arr.shape[0] not in (1, b.shape[0]):
        raise MagrsError(f"init: expected shape (6,), (1, 6) or ({b.shape[0]}, 6), got {init_arr.shape}")
    if len(grid) != 3 or min(grid) < 1:
        raise MagrsError(f"grid: expected three sizes >= 1, got {grid!r}")
    if n_starts < 1:
        raise MagrsError(f"n_starts: must be >= 1, got {n_starts}")
    if max_iterations < 1:
        raise MagrsError(f"max_iterations: must be >= 1, got {max_iterations}")
    out = _core.localize(
        rig.sensor_positions,
        b,
        **kw,
        init=init_arr,
        track=track,
        fit_strength=fit_strength,
        fit_background=fit_background,
        sigma_uT=sigma,
        range_uT=rig.sensor.range_uT if drop_saturated else float("inf"),
        workspace=rig.workspace.as_array(),
        grid=(int(grid[0]), int(grid[1]), int(grid[2])),
        n_starts=int(n_starts),
        max_iterations=int(max_iterations),
        restart_rms_uT=10.0 * sigma if restart_rms_uT is None else float(restart_rms_uT),
        threads=threads,
    )
    return Localization(
        pose=out["pose"],
        residual_uT=out["residual_uT"],
        converged=out["converged"],
        iterations=out["iterations"],
        covariance=out["covariance"],
        covariance_tangent=out["covariance_tangent"],
        strength=out["strength"],
        background_uT=out["background_uT"],
        termination_code=out["termination"],
        multistart=out["multistart"],
        n_used=out["n_used"],
    )


def pose_errors(estimate: Any, truth: Any) -> tuple[np.ndarray, np.ndarray]:
    """Position error (mm) and orientation error (deg) per frame.

    The orientation error is the angle between the axes, i.e. the paper's
    ``2 asin(E_o / 2)`` with ``E_o = ‖m_e − m_t‖`` (eq. 14). NaN rows stay NaN.
    """
    e = np.asarray(estimate, dtype=np.float64).reshape(-1, 6)
    t = np.asarray(truth, dtype=np.float64).reshape(-1, 6)
    if e.shape != t.shape:
        raise MagrsError(f"estimate and truth: shapes differ, {e.shape} vs {t.shape}")
    pos = np.linalg.norm(e[:, :3] - t[:, :3], axis=1)
    ue = e[:, 3:] / np.linalg.norm(e[:, 3:], axis=1, keepdims=True)
    ut = t[:, 3:] / np.linalg.norm(t[:, 3:], axis=1, keepdims=True)
    eo = np.linalg.norm(ue - ut, axis=1)
    ang = np.degrees(2.0 * np.arcsin(np.clip(eo / 2.0, 0.0, 1.0)))
    return pos, ang
