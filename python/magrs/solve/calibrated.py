"""Localisation with a calibrated forward model (model.json of ``magrs diagnose``).

:func:`localize_calibrated` solves each frame with the composed model in
Rust (a ``_core.ModelSolver`` kept per model spec, :func:`model_solver`) and returns the same :class:`Localization` as
:func:`magrs.localize`; :func:`refit_calibrated` re-fits the ambient field
and/or the magnet strength of a calibrated model on a batch of frames, every
frame's pose free (the joint Schur-complement LM of the diagnosis), for a rig
that was moved or a magnet that was swapped after the diagnosis.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import replace
from typing import Any, Optional

import numpy as np

from .. import _core
from .._validate import (
    MAX_THREADS,
    SOLVE_BYTES_PER_FRAME,
    check_memory,
    int_option,
    poses_array,
    readings_array,
    times_array,
)
from ..errors import MagrsError
from ..physics.model import CalibratedModel, EffectSpecDict
from .result import Localization
from .source import localize_source

REFIT_MAX_FRAMES = 1000
"""At most this many frames (evenly spaced) enter a joint re-fit."""


SOLVER_CACHE = 8
"""At most this many composed models are kept parsed (:func:`model_solver`)."""

_solvers: OrderedDict[tuple[str, int], _core.ModelSolver] = OrderedDict()
_solvers_lock = threading.Lock()


def model_solver(spec_json: str, max_iterations: int = 100) -> _core.ModelSolver:
    """The core's solver of a model spec (JSON), parsed and composed once: the last
    :data:`SOLVER_CACHE` specs are kept, so a model solved batch after batch (a chunked
    ``Tracker.localize``, a live batch loop) is not re-read per call."""
    key = (spec_json, max_iterations)
    with _solvers_lock:
        solver = _solvers.get(key)
        if solver is not None:
            _solvers.move_to_end(key)
            return solver
    solver = _core.ModelSolver(spec_json, max_iterations=max_iterations)
    with _solvers_lock:
        _solvers[key] = solver
        while len(_solvers) > SOLVER_CACHE:
            _solvers.popitem(last=False)
    return solver


def _times(t: Optional[Any], n_frames: int) -> np.ndarray:
    return np.zeros(n_frames) if t is None else times_array("t", t, n_frames)


def localize_calibrated(
    model: CalibratedModel,
    readings: Any,
    t: Optional[Any] = None,
    *,
    init: Optional[Any] = None,
    init_in_array_frame: bool = True,
    track: bool = False,
    max_iterations: int = 100,
    threads: Optional[int] = None,
) -> Localization:
    """Localise frames with a calibrated model.

    Parameters
    ----------
    model : CalibratedModel
    readings : array_like, shape (T, N, 3) or (N, 3)
        Raw readings, uT (the model holds the background and the sensor terms).
    t : array_like, shape (T,), optional
        Frame times, s (time-dependent terms: lag, drift); zeros by default.
    init : array_like, shape (6,) or (T, 6), optional
        Starting poses; by default the nominal localiser's (cold multi-start,
        or warm-started along the batch with ``track=True``).
    init_in_array_frame : bool
        ``init`` is in the array frame (the nominal localiser's) rather than
        the model's reference frame.
    track : bool
        Track with the model along the batch: each frame starts from the previous
        frame's solution; the first frame of each worker's chunk, and a frame whose
        warm solve fails (not converged, or an RMS residual above
        ``max(10 sigma, 3 x previous)``), start from the nominal localiser's cold
        solve of that frame (much cheaper than one nominal solve per frame).

    Returns
    -------
    Localization
        Poses in the reference frame when ``model.reference_frame``, else the array frame.
    """
    b, _ = readings_array("readings", readings, model.n_sensors)
    int_option("max_iterations", max_iterations, lo=1, hi=100_000)
    int_option("threads", threads, lo=1, hi=MAX_THREADS, optional=True)
    check_memory(f"readings ({b.shape[0]} frames)", b.shape[0] * SOLVE_BYTES_PER_FRAME)
    w = model.weights(b)
    tt = _times(t, b.shape[0])
    if init is None and track:
        return _track(model, b, w, tt, int(max_iterations), threads)
    if init is None:
        masked = np.where(w > 0, b, np.nan)
        x0 = localize_source(
            masked, model.rig, model=model.nominal, fit_background=True, track=track, threads=threads
        ).pose
        init_in_array_frame = True
    else:
        x0 = poses_array("init", init)
        if x0.shape[0] == 1 and b.shape[0] > 1:
            x0 = np.repeat(x0, b.shape[0], axis=0)
        if x0.shape[0] != b.shape[0]:
            raise MagrsError(f"init: expected shape (6,) or ({b.shape[0]}, 6), got {x0.shape}")
    bad = ~np.all(np.isfinite(x0), axis=1)
    x0 = np.where(bad[:, None], np.array([0.0, 0.0, 100.0, 0.0, 0.0, 1.0]), x0)
    out = model_solver(model.spec_json, int(max_iterations)).localize(
        _used_readings(b, w),
        w,
        np.ascontiguousarray(x0, dtype=np.float64),
        tt,
        init_in_array_frame=init_in_array_frame,
        threads=threads,
    )
    res = Localization.from_core(out)
    if bad.any():  # no usable start: no solution
        res.pose[bad] = np.nan
        res.converged[bad] = False
    return res


def _track(
    model: CalibratedModel, b: np.ndarray, w: np.ndarray, t: np.ndarray, max_iterations: int, threads: Optional[int]
) -> Localization:
    """Track with the model itself (``ModelSolver.track``): each frame from the previous
    frame's solution; the first frame (of each worker's chunk) and a frame whose warm
    solve fails start from the nominal localiser's cold solve of that frame."""
    rig, nominal = model.rig, model.nominal

    def fallback(k: int) -> Optional[np.ndarray]:
        masked = np.where(w[k : k + 1] > 0, b[k : k + 1], np.nan)
        pose = localize_source(masked, rig, model=nominal, fit_background=True, threads=1).pose[0]
        return pose if np.all(np.isfinite(pose)) else None

    sigma = float(np.min(rig.noise_uT_axes))
    out = model_solver(model.spec_json, max_iterations).track(
        _used_readings(b, w), w, t, fallback, restart_rms_uT=10.0 * sigma, threads=threads
    )
    res = Localization.from_core(out)
    res.converged &= np.all(np.isfinite(res.pose), axis=1)
    return res


def _used_readings(b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The readings for the core: 0 where the weight is 0 (those components never enter the cost)."""
    return np.where(w > 0, b, 0.0)


def _free_terms(model: CalibratedModel, background: bool, strength: bool) -> CalibratedModel:
    """``model`` with the background and moment-scale terms present (neutral when added)."""
    if background and model.effect("background_field") is None:
        bg: EffectSpecDict = {"name": "background_field", "params": {"field_uT": [0.0, 0.0, 0.0]}}
        model = model.with_effect(bg)
    if strength and model.effect("moment_scale") is None:
        ms: EffectSpecDict = {"name": "moment_scale", "params": {"scale": 1.0}}
        model = model.with_effect(ms)
    return model


def refit_calibrated(
    model: CalibratedModel,
    readings: Any,
    t: Optional[Any] = None,
    *,
    background: bool = True,
    strength: bool = False,
    max_frames: int = REFIT_MAX_FRAMES,
) -> CalibratedModel:
    """Re-fit the uniform background (``background_field``) and/or the magnet
    strength (``moment_scale``) of ``model`` on these frames, every frame's
    pose fitted jointly; the other terms stay as calibrated.

    Returns
    -------
    CalibratedModel
        A copy with the re-fitted terms (added at their neutral value first
        when the model had none).
    """
    if not (background or strength):
        return model
    b, _ = readings_array("readings", readings, model.n_sensors)
    tt = _times(t, b.shape[0])
    pick = np.unique(np.linspace(0, b.shape[0] - 1, min(max_frames, b.shape[0])).round().astype(int))
    b, tt = b[pick], tt[pick]
    usable = np.count_nonzero(model.weights(b), axis=(1, 2)) >= 9  # 5 pose unknowns + the re-fitted ones
    b, tt = b[usable], tt[usable]
    m = _free_terms(model, background, strength)
    start = localize_calibrated(m, b, tt)
    ok = np.all(np.isfinite(start.pose), axis=1)
    if ok.sum() < 2:
        raise MagrsError("readings: too few frames with a solution to re-fit the background/strength")
    paths, steps = _free_paths(m, background, strength)
    out = _core.calibrate(
        m.spec_json,
        paths,
        steps,
        np.ascontiguousarray(start.pose[ok]),
        tt[ok],
        np.nan_to_num(b[ok]),
        m.weights(b[ok]),
        fit_poses=True,
    )
    return _with_values(m, paths, np.asarray(out["theta"], dtype=float))


def _free_paths(m: CalibratedModel, background: bool, strength: bool) -> tuple[list[str], list[float]]:
    """JSON pointers (and finite-difference steps) of the re-fitted parameters."""
    paths: list[str] = []
    steps: list[float] = []
    for k, e in enumerate(m.spec["effects"]):
        if background and e["name"] == "background_field":
            paths += [f"/effects/{k}/params/field_uT/{a}" for a in range(3)]
            steps += [0.1, 0.1, 0.1]
        if strength and e["name"] == "moment_scale":
            paths.append(f"/effects/{k}/params/scale")
            steps.append(1e-3)
    return paths, steps


def _with_values(m: CalibratedModel, paths: list[str], theta: np.ndarray) -> CalibratedModel:
    """A copy of ``m`` with the parameters at ``paths`` set to ``theta``."""
    effects: list[EffectSpecDict] = [{"name": e["name"], "params": dict(e["params"])} for e in m.spec["effects"]]
    for path, value in zip(paths, theta):
        parts = path.split("/")  # "", "effects", k, "params", name[, component]
        params = effects[int(parts[2])]["params"]
        if len(parts) > 5:
            comp = int(parts[5])
            params[parts[4]] = [float(value) if a == comp else v for a, v in enumerate(params[parts[4]])]
        else:
            params[parts[4]] = float(value)
    return replace(m, spec={**m.spec, "effects": effects})
