"""Diagnosis: locate the mismatch between a recording and the nominal model,
name the physics that was left out, model it, show the fit improve, and say
honestly what stays unexplained.

    report = magrs.diagnose.diagnose(magrs.read_recording("rec.h5"))
    report.write("out/")      # report.json (docs/formats.md section 3), report.html, model.json

:func:`diagnose` runs named steps, everything judged against the measured
noise floor:

1. **Noise floor** and reduction to configuration means (:mod:`.data`).
2. **Locate** the residual of the nominal model in the array and the
   workspace; faulty axes (:mod:`.locate`).
3. **Select** catalogue effects (:data:`magrs.effects.CATALOGUE`) by a beam
   search with backward moves, held-out and plausibility tests, then
   **simplify** (:mod:`.select`).
4. **Report**: the unexplained residual, the effects, the calibrated model
   and the held-out localisation before and after (:mod:`.outcome`);
   report.html (:mod:`.report`).

**Blind** (no reference poses, :mod:`.blind`): every configuration's pose is
an unknown fitted jointly with the parameters; frame effects are not tested.

**K magnets** (reference poses (T, K, 6), ``/magnets/<k>``): the core sums the
K fields before the sensor-side terms, and the selection tries only the
catalogue terms that do not depend on the magnet; the magnet-dependent ones
(:attr:`magrs.effects.Effect.magnet_dependent`: moment scale, finite size,
magnetisation tilt, marker offset) are not tried and the report says so
(``not_tried``). Blind diagnosis and the held-out localisation need one magnet.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional, Union

import numpy as np

from .._json import jsonable
from ..errors import MagrsError
from ..io import Recording
from ..physics.effects import CATALOGUE
from ..physics.model import CalibratedModel
from ..rig import Rig
from . import blind as _blind
from ._blas import one_blas_thread
from .data import Data, prepare
from .dispersion import immaterial_claims, retest_claims
from .locate import locate
from .model import Model
from .outcome import calibrated_model, confounded, effect_entries, heldout_localization, unexplained, weighted_residuals
from .report import html_report
from .select import (
    Context,
    Settings,
    State,
    add_discrete_terms,
    candidate_pool,
    forward_selection,
    rms_uT,
    simplify,
    validate_final,
)

PathLike = Union[str, Path]

SUPERVISED = "supervised (reference poses held fixed)"


@dataclass
class Diagnosis:
    """The outcome of :func:`diagnose`; :meth:`to_json` is docs/formats.md section 3."""

    noise_floor_uT: float
    before: dict[str, float]
    after: dict[str, float]
    effects: list[dict[str, Any]]
    confounded: list[list[str]]
    unexplained: dict[str, Any]
    localization: Optional[dict[str, Any]]
    locate: dict[str, Any]
    rejected: list[dict[str, Any]]
    model: CalibratedModel
    mode: str
    noise_source: str
    figures: dict[str, Any] = field(default_factory=dict, repr=False)
    #: What the data cannot fix (blind mode): directions along which the poses absorb a parameter.
    gauge: list[str] = field(default_factory=list)
    #: Magnets present at once (K); with K > 1 the report lists what was not tried and why.
    n_magnets: int = 1
    #: Catalogue terms the diagnosis did not try (``{"name", "reason"}``): the magnet-dependent ones with K > 1.
    not_tried: list[dict[str, str]] = field(default_factory=list)
    #: The selection search's account (``expansions``, ``fits``, ``seconds``, ``stopped``: why it
    #: stopped, e.g. its time or fit budget, :attr:`.select.Settings.time_budget_s`).
    search: dict[str, Any] = field(default_factory=dict)
    #: Accepted terms not claimed (``{"name", "params", "evidence", "reason"}``): with a significant misfit
    #: left, their gain scaled by it does not pass (:mod:`.dispersion`); they stay in the calibrated model.
    not_claimed: list[dict[str, Any]] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "format": "magrs-diagnosis",
            "version": 1,
            "noise_floor_uT": self.noise_floor_uT,
            "before": self.before,
            "after": self.after,
            "effects": self.effects,
            "confounded": self.confounded,
            "unexplained": self.unexplained,
        }
        if self.localization is not None:
            d["localization"] = self.localization
        # extensions (optional, v1 readers ignore them)
        d["mode"] = self.mode
        d["noise_source"] = self.noise_source
        d["locate"] = {k: v for k, v in self.locate.items() if not k.startswith("_")}
        d["rejected"] = self.rejected
        if self.search:
            d["search"] = self.search
        if self.not_claimed:
            d["not_claimed"] = self.not_claimed
        if self.gauge:
            d["gauge"] = self.gauge
        if self.n_magnets > 1:
            d["n_magnets"] = self.n_magnets
            d["not_tried"] = self.not_tried
        return d

    def write(self, out_dir: PathLike) -> dict[str, Path]:
        """Write ``report.json``, ``model.json`` and ``report.html`` into ``out_dir``."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        paths = {"report": out / "report.json", "model": out / "model.json", "html": out / "report.html"}
        paths["report"].write_text(json.dumps(jsonable(self.to_json()), indent=2))
        self.model.save(paths["model"])
        paths["html"].write_text(html_report(self))
        return paths


def diagnose(
    rec: Recording,
    *,
    rig: Optional[Rig] = None,
    nominal: str = "dipole",
    sim: Optional[np.ndarray] = None,
    blind: bool = False,
    bic_min: float = 25.0,
    chi2_target: float = 1.15,
    max_effects: int = 8,
    folds: int = 4,
    holdout_fraction: float = 0.2,
    max_groups: int = 2000,
    progress: Optional[Callable[[str], None]] = None,
    time_budget_s: float = Settings.time_budget_s,
    max_fits: int = Settings.max_fits,
    max_frames_moving: int = Settings.max_frames_moving,
) -> Diagnosis:
    """Diagnose a recording against the nominal model (see the module docs).

    Parameters
    ----------
    rec : Recording
        With reference poses (``/frames/pose``), or ``blind=True``. K magnets
        at once (poses (T, K, 6)): only the terms that do not depend on the
        magnet are tried (see the module docs); not blind.
    rig : Rig, optional
        Nominal rig (default: the one in the recording).
    nominal : str
        Nominal source model the user simulates with (``"dipole"``).
    sim : ndarray (T, N, 3), optional
        The user's own simulated readings at the recording's poses, uT; used
        for the localisation of the mismatch.
    blind : bool
        No reference poses (also when ``rec`` has none): every
        configuration's pose is fitted jointly with the effects, starting
        from the nominal localiser (with a background); frame effects (array
        pose, marker offset, tilt, time lag) are then not testable.
    bic_min, chi2_target, max_effects, folds : selection settings (:class:`.select.Settings`).
    max_groups : int
        Configurations (or frames of a dynamic recording) used at most,
        evenly spread; blind mode uses at most ``BLIND_MAX_GROUPS``.
    max_frames_moving : int
        Frames of a moving recording used at most (in blocks of consecutive frames).
    holdout_fraction : float
        Share of configurations kept out of the fit to measure localisation
        before and after (not in blind mode).
    progress : callable, optional
        Called with one line of text per step.
    time_budget_s, max_fits : the search's budget (:class:`.select.Settings`): once spent, the best
        model so far is simplified and reported (``search.stopped`` in report.json says so).
    """
    say = progress or (lambda s: None)
    rig = rig or rec.rig
    if rig.n_sensors != rec.rig.n_sensors:
        raise MagrsError(f"rig: {rig.n_sensors} sensors but the recording has {rec.rig.n_sensors}")
    _check_diagnosable(rec, blind)
    budget: dict[str, Any] = {
        "time_budget_s": float(time_budget_s),
        "max_fits": int(max_fits),
        "max_frames_moving": int(max_frames_moving),
    }
    settings = Settings(bic_min, chi2_target, max_effects, folds, holdout_fraction, max_groups, **budget)
    if blind or rec.pose is None:
        rec = _blind.start_poses(rec, rig, nominal, say)
        settings = Settings(
            bic_min, chi2_target, max_effects, folds, 0.0, min(int(max_groups), _blind.BLIND_MAX_GROUPS), **budget
        )
        with one_blas_thread():
            return _diagnose(rec, rig, nominal, sim, settings, blind=True, say=say)
    with one_blas_thread():
        return _diagnose(rec, rig, nominal, sim, settings, blind=False, say=say)


def _check_diagnosable(rec: Recording, blind: bool) -> None:
    """Refuse, naming the item, a recording with nothing to diagnose: no frames,
    no readings, no known pose; K magnets without reference poses (blind)."""
    k = n_magnets_of(rec)
    if k > 1 and (blind or rec.pose is None):
        raise MagrsError(
            f"recording: {k} magnets (/magnets/<k>) and no reference poses (/frames/pose (T, K, 6)) or blind=True; "
            "a diagnosis of several magnets needs their reference poses (docs/multi.md)"
        )
    if rec.n_frames == 0:
        raise MagrsError("recording: /frames holds no frames, nothing to diagnose")
    if not np.isfinite(rec.B).any():
        raise MagrsError("recording: /frames/B holds no finite reading, nothing to diagnose")
    if not blind and rec.pose is not None and not np.isfinite(rec.pose.reshape(len(rec.pose), -1)).all(axis=1).any():
        raise MagrsError("recording: /frames/pose has no known reference pose (every row NaN); diagnose it blind")


def n_magnets_of(rec: Recording) -> int:
    """Magnets K of a recording: its reference poses' (T, K, 6), else its rig's magnets."""
    if rec.pose is not None and rec.pose.ndim == 3:
        return int(rec.pose.shape[1])
    return int(rec.rig.n_magnets)


#: Why a magnet-dependent term is not tried with K > 1 magnets (the report's ``not_tried``).
NOT_TRIED_K = (
    "describes one magnet (its body, strength, magnetisation or the tracked point on it); "
    "with {k} magnets one set of parameters would not say which magnet it belongs to, so it is not tried "
    "(the fields of the {k} magnets are summed with their nominal bodies)"
)


def magnet_terms_not_tried(k: int) -> list[dict[str, str]]:
    """The catalogue terms a diagnosis of ``k`` > 1 magnets does not try, with the reason (empty for one magnet)."""
    if k <= 1:
        return []
    return [{"name": n, "reason": NOT_TRIED_K.format(k=k)} for n, c in CATALOGUE.items() if c.magnet_dependent]


def fit_figures(data: Data, pred: np.ndarray, chi2_per_dof: float) -> dict[str, float]:
    """The ``before``/``after`` figures of a prediction ``pred`` (G, N, 3):
    ``rms_uT`` is per reading (every repeat, comparable with the noise
    floor), ``rms_uT_config_means`` of the configuration means (each the
    mean of ``repeats_per_config`` readings, so its noise is the floor over
    the square root of that), and χ²/dof."""
    return {
        "rms_uT": data.rms_per_reading_uT(pred),
        "rms_uT_config_means": rms_uT(data, pred),
        "repeats_per_config": float(np.median(data.n_rep)) if len(data.n_rep) else 0.0,
        "chi2_per_dof": float(chi2_per_dof),
    }


def _split(n_groups: int, holdout_fraction: float, blind: bool) -> tuple[np.ndarray, np.ndarray]:
    """Held-out and fitted configuration indices."""
    perm = np.random.default_rng(0).permutation(n_groups)
    n_hold = round(holdout_fraction * n_groups) if n_groups >= 20 and not blind else 0
    return np.sort(perm[:n_hold]), np.sort(perm[n_hold:])


def _fitted(data_all: Data, hold: np.ndarray, fit_idx: np.ndarray) -> np.ndarray:
    """The configurations the fit's data hold: of a trajectory every frame (the held-out ones with
    weight 0, :func:`_fit_data`), else the fitted ones."""
    return np.arange(len(data_all.poses)) if data_all.dynamic and len(hold) else fit_idx


def _fit_data(data_all: Data, hold: np.ndarray, fit_idx: np.ndarray) -> Data:
    """The data of the fit: the configurations ``fit_idx``; of a trajectory the held-out frames stay in
    with weight 0, since a lag or a time skew interpolates each frame's pose between its neighbours
    (taking them out would leave gaps the interpolation spans)."""
    data = data_all.subset(fit_idx)
    if data_all.dynamic and len(hold):
        w = data.w.copy()
        w[hold] = 0.0
        data = dataclasses.replace(data, w=w)
    return data


def _before_prediction(
    sim: Optional[np.ndarray], rec: Recording, data_all: Data, fit_idx: np.ndarray, nominal_pred: np.ndarray
) -> np.ndarray:
    """The user's simulation averaged per fitted configuration (G, N, 3), else the nominal prediction."""
    if sim is None:
        return nominal_pred
    s = np.asarray(sim, dtype=float)
    if s.shape != rec.B.shape:
        raise MagrsError(f"sim: expected shape {rec.B.shape} like the recording, got {s.shape}")
    # the recording's configurations (a dynamic recording: every frame) of which data_all keeps a subset
    g_rec = int(data_all.group_of_frame.max()) + 1
    gs = np.zeros((g_rec, data_all.rig.n_sensors, 3))
    np.add.at(gs, data_all.group_of_frame, s)
    gs /= np.maximum(np.bincount(data_all.group_of_frame, minlength=g_rec), 1)[:, None, None]
    return gs[data_all.ids()[fit_idx]]


def _diagnose(
    rec: Recording,
    rig: Rig,
    nominal: str,
    sim: Optional[np.ndarray],
    settings: Settings,
    *,
    blind: bool,
    say: Callable[[str], None],
) -> Diagnosis:
    """The steps: noise floor and reduction, locate, select, simplify, report."""
    data_all = prepare(rec, rig, settings.max_groups, settings.max_frames_moving)
    # K magnets: no held-out localisation (one magnet only), every configuration is fitted
    hold, fit_idx = _split(len(data_all.poses), settings.holdout_fraction, blind or data_all.n_magnets > 1)
    fit_idx = _fitted(data_all, hold, fit_idx)
    model = Model(rig, nominal, _fit_data(data_all, hold, fit_idx), free_poses=blind)
    if blind:
        model = _blind.refine_nominal_poses(model)
    ctx = Context.of(model.data, rig, nominal, settings, blind, say)
    nominal_pred = model.predict([])
    before_pred = _before_prediction(sim, rec, data_all, fit_idx, nominal_pred)
    say("locating the mismatch")
    loc = locate(model.data.nearest_magnet_view(), before_pred)
    chi2_0 = float(np.sum(weighted_residuals(model.data, nominal_pred) ** 2))
    before = fit_figures(model.data, nominal_pred, chi2_0 / ctx.dof(0))
    st = State(model, [], chi2_0)
    add_discrete_terms(ctx, st, nominal_pred)
    k = model.data.n_magnets
    pool = [c for c in candidate_pool(rig, nominal, model.data, blind) if k == 1 or not c.magnet_dependent]
    for skip in magnet_terms_not_tried(k):
        say(f"  not tried ({k} magnets): {skip['name']}")
    st = forward_selection(ctx, st, pool)
    ctx.search["seconds"] = round(time.perf_counter() - ctx.t0, 3)
    simplify(ctx, st)
    st = validate_final(ctx, st)
    not_claimed = retest_claims(ctx, st)
    for entry in immaterial_claims(st, {e["name"] for e in not_claimed}):
        say(f"  not claimed: {entry['name']} ({entry['reason']})")
        not_claimed.append(entry)
    return _report(ctx, st, rec, data_all, hold, loc, before, nominal_pred, not_claimed)


def _report(
    ctx: Context,
    st: State,
    rec: Recording,
    data_all: Data,
    hold: np.ndarray,
    loc: dict[str, Any],
    before: dict[str, float],
    nominal_pred: np.ndarray,
    not_claimed: list[dict[str, Any]],
) -> Diagnosis:
    """The report step: the fit after, what stays unexplained, the calibrated model (every accepted
    term), held-out localisation; the effects claimed are the accepted terms less ``not_claimed``."""
    data = st.model.data
    final_pred = st.model.predict(st.accepted)
    after = fit_figures(data, final_pred, st.chi2 / ctx.dof(st.n_par))
    model_doc = calibrated_model(st.model, st.accepted)
    localization = None
    if len(hold):
        ctx.say("held-out localisation before and after")
        localization = heldout_localization(rec, ctx.rig, ctx.nominal, data_all, hold, model_doc)
    z = weighted_residuals(data, final_pred)
    n_unknowns = st.n_par + ctx.n_nuis
    out = {e["name"] for e in not_claimed}
    claimed = [t for t in st.accepted if t.name not in out]
    return Diagnosis(
        noise_floor_uT=float(np.median(data.sigma)),
        before=before,
        after=after,
        effects=effect_entries(claimed),
        confounded=[
            pair
            for pair in confounded({e.name for e in claimed})
            if data.n_magnets == 1 or not any(CATALOGUE[n].magnet_dependent for n in pair)
        ],
        unexplained=unexplained(
            data.nearest_magnet_view(), final_pred, after["chi2_per_dof"], n_unknowns, ctx.settings.chi2_target
        ),
        localization=localization,
        locate=loc,
        rejected=ctx.rejected,
        model=model_doc,
        mode=_blind.MODE if ctx.blind else SUPERVISED,
        noise_source=data.noise_source,
        gauge=_blind.gauge_notes(st.accepted) if ctx.blind else [],
        n_magnets=data.n_magnets,
        not_tried=magnet_terms_not_tried(data.n_magnets),
        search=dict(ctx.search),
        not_claimed=not_claimed,
        figures={
            "before_z": loc,
            "after_map": np.sqrt((z * z).sum(axis=0) / np.maximum((data.w > 0).sum(axis=0), 1)),
            "data": data,
            "nominal_pred": nominal_pred,
            "final_pred": final_pred,
        },
    )
