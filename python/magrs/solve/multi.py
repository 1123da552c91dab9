"""Several magnets at once: ``magrs.localize(B, rig, n_magnets=K)`` (docs/multi.md).

The fields add; the Rust core (``_core.localize_multi``) solves the stacked
``5K`` pose unknowns (+K strengths, +3 background) by the generic LM with the
analytic dipole Jacobians. A cold solve finds one magnet with the
single-magnet multi-start, subtracts its field, finds the next on the
residual, then refines all jointly (from the best few seeds of the first);
tracking warm-starts from the previous frame and keeps the identities given
by ``init`` (no swap when two magnets cross), re-finding a lost magnet by a
multi-start of its own on the residual of the others.

Identical magnets have no labels in a cold solve: compare results by the
best permutation (:func:`best_permutation`, :func:`matched_errors`).
``n_magnets="auto"`` estimates K from the data (magnets are added while the
residual is above the noise floor and the BIC improves; reported in
:attr:`MultiLocalization.n_magnets_estimated` and ``.bic``).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass, field
from typing import Any, Optional, Union

import numpy as np

from .. import _core
from .._validate import (
    SOLVE_BYTES_PER_FRAME,
    check_memory,
    int_option,
    readings_array,
)
from ..errors import MagrsError
from ..physics.simulation import multi_poses_array, rig_magnets
from ..physics.sources import MODELS
from ..rig import Magnet, Rig
from .detect import FIT_SIGNIFICANCE, Thresholds
from .result import TERMINATIONS
from .source import batch_options, noise_and_range

MAX_MAGNETS = 8
"""The most magnets one solve takes."""
AUTO_MAX_MAGNETS = 4
"""``n_magnets="auto"`` tries K = 1 .. this."""


@dataclass
class MultiLocalization:
    """Per-frame results of :func:`localize_multi` (T frames, K magnets).

    Attributes
    ----------
    pose : ndarray, shape (T, K, 6)
        Each magnet's centre x, y, z (mm) and unit north-pole axis, in the
        order of ``rig.magnets`` (identical magnets of a cold solve: any order).
    residual_uT : ndarray, shape (T,)
        RMS of measured minus modelled readings (all K fields summed).
    converged : ndarray of bool, shape (T,)
    fit_ok : ndarray of bool, shape (T,)
        The chi-square of the residual passes the test against the noise
        floor (p = 1e-3, dof = components used minus unknowns), as for one magnet.
    covariance : ndarray, shape (T, K, 6, 6)
        Each magnet's block of the joint bound (marginal: the other magnets,
        strengths and background unknown).
    covariance_joint : ndarray, shape (T, 6K, 6K)
        The joint Cramér–Rao bound of every magnet's (x, y, z, mx, my, mz):
        its off-diagonal blocks show when two magnets are too close to be told apart.
    strength : ndarray, shape (T, K)
        Dipole strengths, uT·mm³ (fitted, or the nominal ones).
    background_uT : ndarray, shape (T, 3)
    iterations, termination_code, multistart, n_used, cost, chi2 : ndarray, shape (T,)
        As for one magnet (:class:`~magrs.solve.result.Localization`).
    n_magnets : int
        K.
    n_magnets_estimated : bool
        K was estimated from the data (``n_magnets="auto"``).
    bic : dict of int to float
        ``n_magnets="auto"``: the BIC of every K tried (empty otherwise).
    fitted_strength : bool
        The strengths were fitted.
    """

    pose: np.ndarray
    residual_uT: np.ndarray
    converged: np.ndarray
    fit_ok: np.ndarray
    covariance: np.ndarray
    covariance_joint: np.ndarray
    strength: np.ndarray
    background_uT: np.ndarray
    iterations: np.ndarray
    termination_code: np.ndarray
    multistart: np.ndarray
    n_used: np.ndarray
    cost: np.ndarray
    chi2: np.ndarray
    n_magnets: int
    n_magnets_estimated: bool = False
    bic: dict[int, float] = field(default_factory=dict)
    fitted_strength: bool = False

    @property
    def termination(self) -> list[str]:
        """Termination reason of each frame, as names."""
        return [TERMINATIONS[int(c)] for c in self.termination_code]

    @property
    def position_std_mm(self) -> np.ndarray:
        """(T, K) square root of the trace of each magnet's position covariance, mm
        (the joint Cramér–Rao bound of its position error)."""
        return np.sqrt(np.trace(self.covariance[:, :, :3, :3], axis1=2, axis2=3))

    def __len__(self) -> int:
        return int(self.pose.shape[0])


def magnet_kwargs(magnets: list[Magnet], model: str) -> dict[str, Any]:
    """The core's description of K magnets: strengths, bodies and interchangeable groups."""
    if model not in MODELS:
        raise MagrsError(f"model: unknown model {model!r} (available: {', '.join(MODELS)})")
    groups = [next(i for i, o in enumerate(magnets) if o == m) for m in magnets]
    return {
        "strengths": [m.strength_uT_mm3 for m in magnets],
        "shapes": [m.shape for m in magnets],
        "inner_radius_mm": [float(m.inner_radius_mm if m.shape == "ring" else 0.0) for m in magnets],
        "outer_radius_mm": [float(m.outer_radius_mm) for m in magnets],
        "length_mm": [float(m.length_mm) for m in magnets],
        "groups": groups,
        "model": model,
    }


def localize_multi(
    readings: Any,
    rig: Rig,
    n_magnets: Union[int, str],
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
    n_seeds: int = 3,
    max_iterations: int = 100,
    restart_rms_uT: Optional[float] = None,
    threads: Optional[int] = None,
) -> MultiLocalization:
    """Estimate the poses of K magnets in every frame.

    Parameters
    ----------
    readings : array_like, shape (T, N, 3) or (N, 3)
        Field readings, uT, in each sensor's own axes (``rig.rotations``,
        per-axis noise and range as for one magnet).
    rig : Rig
        Sensors and magnets: ``rig.magnets`` lists K bodies, or a one-magnet
        rig's magnet is taken K times (identical magnets).
    n_magnets : int or "auto"
        K (1 ..= 8), or ``"auto"``: K estimated from the data (1 ..= 4, see the module).
    init : array_like, shape (K, 6) or (T, K, 6), optional
        A start for the first frame (with ``track=True``: the identities of
        the track), or one per frame. Without it: cold solves.
    track : bool
        Warm-start each frame from the previous one (identities kept).
    model : str
        Source model of every magnet: ``"dipole"``, ``"octupole"`` or ``"exact"``.
    fit_strength, fit_background : bool
        Fit each magnet's strength / one uniform background field.
    sigma_uT : float, optional
        Noise sigma (default: the rig's per-axis sigmas).
    n_starts, grid, n_seeds : int, (int, int, int), int
        The single-magnet multi-start of each step of a cold solve, and the
        number of first-magnet seeds tried as chain heads.
    max_iterations, restart_rms_uT, threads
        As for one magnet (the tracking fallback threshold defaults to ``10 sigma``).

    Returns
    -------
    MultiLocalization
    """
    if not isinstance(rig, Rig):
        raise MagrsError(f"rig: expected a magrs.Rig, got {type(rig).__name__}")
    b, _ = readings_array("readings", readings, rig.n_sensors)
    opts = dict(
        init=init, track=track, model=model, fit_strength=fit_strength, fit_background=fit_background,
        sigma_uT=sigma_uT, drop_saturated=drop_saturated, n_starts=n_starts, grid=grid, n_seeds=n_seeds,
        max_iterations=max_iterations, restart_rms_uT=restart_rms_uT, threads=threads,
    )  # fmt: skip
    if isinstance(n_magnets, str):
        if n_magnets != "auto":
            raise MagrsError(f"n_magnets: expected an integer K >= 1 or 'auto', got {n_magnets!r}")
        if init is not None:
            raise MagrsError("init: with n_magnets='auto' K is not known in advance; give n_magnets=K")
        return _auto(b, rig, opts)
    k = int_option("n_magnets", n_magnets, lo=1, hi=MAX_MAGNETS)
    return _solve(b, rig, k, opts)


def _solve(b: np.ndarray, rig: Rig, k: int, o: dict[str, Any]) -> MultiLocalization:
    mk = magnet_kwargs(rig_magnets(rig, k), o["model"])
    sigma, sigma_arg, range_arg = noise_and_range(rig, o["sigma_uT"], o["drop_saturated"])
    init = None if o["init"] is None else multi_poses_array("init", o["init"], k)
    if init is not None and init.shape[0] not in (1, b.shape[0]):
        raise MagrsError(f"init: expected shape ({k}, 6) or ({b.shape[0]}, {k}, 6), got {init.shape}")
    grid, n_starts = batch_options(o["grid"], o["n_starts"], o["max_iterations"], o["threads"])
    int_option("n_seeds", o["n_seeds"], lo=1, hi=1000)
    check_memory(f"readings ({b.shape[0]} frames)", b.shape[0] * SOLVE_BYTES_PER_FRAME * k * k)
    rr = o["restart_rms_uT"]
    out = _core.localize_multi(
        rig.sensor_positions,
        b,
        **mk,
        init=init,
        track=bool(o["track"]),
        fit_strength=bool(o["fit_strength"]),
        fit_background=bool(o["fit_background"]),
        sigma_uT=sigma_arg,
        range_uT=range_arg,
        rotations=rig.rotations,
        workspace=rig.workspace.as_array() if rig.workspace is not None else None,
        grid=grid,
        n_starts=n_starts,
        n_seeds=int(o["n_seeds"]),
        max_iterations=int(o["max_iterations"]),
        restart_rms_uT=10.0 * sigma if rr is None else float(rr),
        threads=o["threads"],
    )
    unknowns = 5 * k + k * bool(o["fit_strength"]) + 3 * bool(o["fit_background"])
    return MultiLocalization(
        pose=out["pose"],
        residual_uT=out["residual_uT"],
        converged=out["converged"],
        fit_ok=_fit_ok(out["chi2"], out["n_used"], unknowns),
        covariance=out["covariance"],
        covariance_joint=out["covariance_joint"],
        strength=out["strength"],
        background_uT=out["background_uT"],
        iterations=out["iterations"],
        termination_code=out["termination"],
        multistart=out["multistart"],
        n_used=out["n_used"],
        cost=out["cost"],
        chi2=out["chi2"],
        n_magnets=k,
        fitted_strength=bool(o["fit_strength"]),
    )


_FIT_THRESHOLD = Thresholds(FIT_SIGNIFICANCE, 0)


def _fit_ok(chi2: np.ndarray, n_used: np.ndarray, unknowns: int) -> np.ndarray:
    """(T,) chi-square test against the noise floor (p = FIT_SIGNIFICANCE; dof <= 0 passes)."""
    dof = np.asarray(n_used, dtype=np.int64) - unknowns
    return (chi2 <= _FIT_THRESHOLD(dof)) & np.isfinite(chi2)


def _auto(b: np.ndarray, rig: Rig, o: dict[str, Any]) -> MultiLocalization:
    """K from the data: add magnets while the residual is above the noise floor and the BIC falls."""
    bic: dict[int, float] = {}
    best: Optional[MultiLocalization] = None
    top = min(AUTO_MAX_MAGNETS, len(rig.magnets) if len(rig.magnets) > 1 else AUTO_MAX_MAGNETS)
    for k in range(1, top + 1):
        if 3 * rig.n_sensors <= 5 * k + 3:
            break
        sub = rig if len(rig.magnets) in (1, k) else dataclasses.replace(rig, magnets=rig.magnets[:k])
        res = _solve(b, sub, k, o)
        unknowns = 5 * k + k * bool(o["fit_strength"]) + 3 * bool(o["fit_background"])
        n = np.maximum(res.n_used, 1)
        bic[k] = float(np.sum(np.where(np.isfinite(res.chi2), res.chi2, 1e300) + unknowns * np.log(n)))
        if best is not None and bic[k] >= bic[best.n_magnets]:
            break
        best = res
        if np.mean(res.fit_ok) >= 0.5:  # at the noise floor: no further magnet to find
            break
    assert best is not None
    best.n_magnets_estimated = True
    best.bic = bic
    return best


def best_permutation(estimate: Any, truth: Any) -> tuple[tuple[int, ...], np.ndarray]:
    """The order of the estimated magnets nearest to the true ones (one frame).

    ``estimate``, ``truth`` (K, 6); returns ``perm`` (estimate[perm[j]] is
    truth[j]'s match, minimising the summed centre distance) and the K
    position errors (mm) in that order.
    """
    e = np.asarray(estimate, dtype=np.float64)
    t = np.asarray(truth, dtype=np.float64)
    if e.shape != t.shape or e.ndim != 2 or e.shape[1] != 6:
        raise MagrsError(f"estimate and truth: expected two (K, 6) arrays, got {e.shape} and {t.shape}")
    d = np.linalg.norm(e[None, :, :3] - t[:, None, :3], axis=2)  # d[j, i]: truth j vs estimate i
    best: tuple[float, tuple[int, ...]] = (math.inf, tuple(range(len(t))))
    for perm in itertools.permutations(range(len(t))):
        s = float(sum(d[j, p] for j, p in enumerate(perm)))
        if s < best[0]:
            best = (s, perm)
    perm = best[1]
    return perm, np.array([d[j, p] for j, p in enumerate(perm)])


def matched_errors(estimate: Any, truth: Any) -> tuple[np.ndarray, np.ndarray]:
    """Position (mm) and orientation (deg) errors (T, K) of every magnet after
    the best permutation of each frame (identical magnets have no labels)."""
    e = np.asarray(estimate, dtype=np.float64)
    t = np.asarray(truth, dtype=np.float64)
    if e.shape != t.shape or e.ndim != 3:
        raise MagrsError(f"estimate and truth: expected two (T, K, 6) arrays, got {e.shape} and {t.shape}")
    pos = np.full(e.shape[:2], np.nan)
    ang = np.full(e.shape[:2], np.nan)
    for i in range(e.shape[0]):
        if not np.all(np.isfinite(e[i])):
            continue
        perm, pos[i] = best_permutation(e[i], t[i])
        ue = e[i, list(perm), 3:]
        ue = ue / np.linalg.norm(ue, axis=1, keepdims=True)
        ut = t[i, :, 3:] / np.linalg.norm(t[i, :, 3:], axis=1, keepdims=True)
        ang[i] = np.degrees(2.0 * np.arcsin(np.clip(np.linalg.norm(ue - ut, axis=1) / 2.0, 0.0, 1.0)))
    return pos, ang


def identity_swaps(estimate: Any, truth: Any) -> int:
    """Frames of a track where the estimate's labels stop being the truth's
    own (the best permutation is not the identity), counted at each change."""
    e = np.asarray(estimate, dtype=np.float64)
    t = np.asarray(truth, dtype=np.float64)
    swaps, last = 0, tuple(range(e.shape[1]))
    for i in range(e.shape[0]):
        if not np.all(np.isfinite(e[i])):
            continue
        perm, _ = best_permutation(e[i], t[i])
        if perm != last:
            swaps += 1
            last = perm
    return swaps


class MultiStep:
    """The lean per-frame solve of K magnets (:meth:`magrs.Tracker.step`, ``magrs track --magnets K``).

    The per-rig work of :func:`localize_multi` (the magnets' description,
    noise, range, rotations, workspace, multi-start options, the chi-square
    thresholds) is done once here; :meth:`solve` calls the core on one frame.
    A rig changed afterwards is not seen.

    Parameters
    ----------
    rig : Rig
    k : int
        K magnets (``rig.magnets`` when it lists K, else K copies of ``rig.magnet``).
    model : str
        Source model of every magnet.
    fit_strength, fit_background : bool
    """

    def __init__(self, rig: Rig, k: int, model: str = "dipole", *, fit_strength: bool = False,
                 fit_background: bool = False) -> None:  # fmt: skip
        self.k = int_option("n_magnets", k, lo=1, hi=MAX_MAGNETS)
        self.n_sensors = rig.n_sensors
        self.sigma_uT, sigma_arg, range_arg = noise_and_range(rig, None, True)
        grid, n_starts = batch_options((5, 5, 3), 3, 100, 1)
        self._positions = rig.sensor_positions
        self._kw: dict[str, Any] = dict(
            **magnet_kwargs(rig_magnets(rig, self.k), model), track=False, fit_strength=bool(fit_strength),
            fit_background=bool(fit_background), sigma_uT=sigma_arg, range_uT=range_arg, rotations=rig.rotations,
            workspace=rig.workspace.as_array() if rig.workspace is not None else None, grid=grid,
            n_starts=n_starts, n_seeds=3, max_iterations=100, threads=1,
        )  # fmt: skip
        self.unknowns = 5 * self.k + self.k * bool(fit_strength) + 3 * bool(fit_background)

    def solve(
        self, frame_uT: np.ndarray, prev: Optional[np.ndarray], restart_rms_uT: Optional[float]
    ) -> dict[str, Any]:
        """One frame (N, 3) uT (NaN: no reading), warm-started from ``prev`` (K, 6) (None: cold).

        Returns the core's arrays of this frame (``pose`` (K, 6), ``covariance``
        (K, 6, 6), ``covariance_joint`` (6K, 6K), ``strength`` (K,), scalars
        ``residual_uT``, ``converged``, ``chi2``, ``n_used``) and ``fit_ok``.
        """
        b = np.ascontiguousarray(frame_uT, dtype=np.float64).reshape(1, self.n_sensors, 3)
        init = None if prev is None else np.ascontiguousarray(prev, dtype=np.float64).reshape(1, self.k, 6)
        rr = 10.0 * self.sigma_uT if restart_rms_uT is None else float(restart_rms_uT)
        out = _core.localize_multi(self._positions, b, init=init, restart_rms_uT=rr, **self._kw)
        res = {name: v[0] for name, v in out.items()}
        chi2, dof = float(res["chi2"]), int(res["n_used"]) - self.unknowns
        res["fit_ok"] = math.isfinite(chi2) and (dof <= 0 or chi2 <= _FIT_THRESHOLD.one(dof))
        return res

    def solve_cold_matched(self, frame_uT: np.ndarray, anchor: np.ndarray) -> dict[str, Any]:
        """A cold solve of one frame, its interchangeable magnets put in the order nearest to
        ``anchor`` (K, 6) (the last poses of a track: identities kept across a lost stretch)."""
        res = self.solve(frame_uT, None, None)
        perm = self._nearest_order(res["pose"], np.asarray(anchor, dtype=np.float64))
        if perm != list(range(self.k)):
            idx = [6 * j + c for j in perm for c in range(6)]
            res["pose"], res["covariance"] = res["pose"][perm], res["covariance"][perm]
            res["covariance_joint"] = res["covariance_joint"][np.ix_(idx, idx)]
            res["strength"] = res["strength"][perm]
        return res

    def _nearest_order(self, pose: np.ndarray, anchor: np.ndarray) -> list[int]:
        """The order of ``pose``'s magnets (swapping only interchangeable ones) nearest to ``anchor``."""
        groups = self._kw["groups"]
        best: tuple[float, list[int]] = (math.inf, list(range(self.k)))
        for perm in itertools.permutations(range(self.k)):
            if any(groups[p] != groups[j] for j, p in enumerate(perm)):
                continue
            d = float(sum(np.linalg.norm(pose[p, :3] - anchor[j, :3]) for j, p in enumerate(perm)))
            if d < best[0]:
                best = (d, list(perm))
        return best[1]
