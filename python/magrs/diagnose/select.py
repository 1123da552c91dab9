"""Select the catalogue effects the data need, then simplify the selection.

A best-first beam search (:func:`search`) over models built from the
catalogue (:data:`magrs.effects.CATALOGUE`) with the Rust LM
(``magrs._core.calibrate``). It expands the unexpanded model of lowest BIC:
every candidate is screened by one Gauss–Newton step from the model (its
Jacobian by ``magrs._core.model_jacobian``; blind: with the poses profiled
out; from the best of a grid of starts where a parameter has no gradient at
its neutral value, :meth:`~magrs.effects.Effect.starts`), the best few are
fitted jointly with the model's terms, and each one that passes becomes a
child model: ΔBIC = Δχ² − k ln M above ``bic_min``, plausible parameters
(:meth:`~magrs.effects.Effect.implausible`), better held-out configurations
(K folds grouped by configuration, each refit by one Gauss–Newton step from
the full fit), and an improvement that is not a partial fit concentrated at a
few sensors that stay inconsistent with noise (:func:`concentration_limit`).
A significant candidate with nothing to fit (the magnet body the rig
declares) is fitted first, and the other candidates on the model with it
(:func:`_fixed_first`): fitted after terms with parameters, those would have
taken its residual.
Each child then makes backward moves (:func:`drop_redundant`: an earlier term
a later one explains better, or whose gain has become a partial fit, is
dropped) and looks for faulty axes again. The frontier keeps the
``Settings.beam`` unexpanded models of lowest BIC; the search stops when the
best reaches ``chi2_target``, when expansions stop bringing progress, or
after ``Settings.max_expansions``. Simplification then replaces costly
terms by cheaper equivalents (:attr:`~magrs.effects.Effect.simpler`) and
drops redundant ones, and :func:`validate_final` judges the selected model
as a whole.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

import numpy as np

from ..errors import MagrsError
from ..physics.effects import (
    CATALOGUE,
    Effect,
    FaultySensor,
    LocalIron,
    MagnetizationTilt,
    Saturation,
    SensorOrientation,
    SensorTimeSkew,
)
from ..rig import Rig
from .blind import resolve_poses
from .data import Data
from .locate import find_faults, find_turns
from .model import Model, Term, copy_terms, new_term, param_at, set_params, set_uncertainties
from .outcome import concentrated_sensors

SIMPLER: tuple[tuple[tuple[str, ...], str], ...] = tuple(
    (cheap, c.name) for c in CATALOGUE.values() for cheap in c.simpler
)
"""(cheap, costly) pairs from the catalogue: after selection the cheap effects
replace the costly one when they explain the data as well by BIC."""


@dataclass(frozen=True)
class Settings:
    """The selection settings of :func:`magrs.diagnose.diagnose`."""

    bic_min: float = 25.0
    chi2_target: float = 1.15
    max_effects: int = 8
    folds: int = 4
    holdout_fraction: float = 0.2
    max_groups: int = 2000
    #: Frames of a moving recording fitted at most (each frame is its own
    #: configuration, with no repeats to average; in blocks of consecutive frames).
    max_frames_moving: int = 1000
    beam: int = 3  # unexpanded models kept (the frontier)
    branch: int = 2  # children per expanded model
    fits_per_model: int = 3  # screened candidates fitted per expanded model
    fits_when_stuck: int = 6  # ... and at most, while none of them has passed
    max_expansions: int = 10  # models expanded at most
    #: Budget of the search for a recording that cannot reach the noise floor
    #: (an effect outside the catalogue): no new expansion, nor a further
    #: joint fit within one, starts once the search has run ``time_budget_s``
    #: seconds (wall clock) or made ``max_fits`` joint fits; the best model so
    #: far is then simplified and reported, with ``search.stopped`` saying why.
    time_budget_s: float = 120.0
    max_fits: int = 40
    #: Above this chi2/dof of the selected model every accepted term is tested again with its
    #: chi-square gain scaled by the misfit that stays (:mod:`.dispersion`).
    dispersion_min: float = 1.5


@dataclass
class Context:
    """What every selection step reads: the settings, the fixed counts of the
    fitted data, the held-out folds, and the log of rejected candidates."""

    rig: Rig
    nominal: str
    settings: Settings
    blind: bool
    say: Callable[[str], None]
    n_res: int  # weighted readings
    n_nuis: int  # nuisance unknowns: 5 pose unknowns per configuration when blind
    ln_m: float  # BIC penalty per parameter
    rows_group: np.ndarray  # (G*N*3,) configuration of each residual row
    fold_ids: list[np.ndarray]  # configurations of each held-out fold
    rejected: list[dict[str, Any]] = field(default_factory=list)
    rejected_in: dict[str, list[frozenset[str]]] = field(default_factory=dict)  # models each was rejected in
    #: The search's own account: expansions, joint fits, seconds, and why it stopped (the report's ``search``).
    search: dict[str, Any] = field(default_factory=lambda: {"expansions": 0, "fits": 0, "stopped": ""})
    t0: float = field(default_factory=time.perf_counter)

    @classmethod
    def of(
        cls, data: Data, rig: Rig, nominal: str, settings: Settings, blind: bool, say: Callable[[str], None]
    ) -> Context:
        n_res = data.n_residuals
        g = len(data.poses)
        folds = np.array_split(np.random.default_rng(1).permutation(g), settings.folds)
        return cls(
            rig=rig,
            nominal=nominal,
            settings=settings,
            blind=blind,
            say=say,
            n_res=n_res,
            n_nuis=5 * g if blind else 0,
            ln_m=math.log(max(n_res, 2)),
            rows_group=np.repeat(np.arange(g), rig.n_sensors * 3),
            fold_ids=[np.sort(f) for f in folds],
        )

    def elapsed(self) -> float:
        """Seconds since the selection started."""
        return time.perf_counter() - self.t0

    def over_budget(self) -> Optional[str]:
        """Why the search must stop now (:attr:`Settings.time_budget_s`,
        :attr:`Settings.max_fits`), or None while within its budget."""
        dt = time.perf_counter() - self.t0
        if dt > self.settings.time_budget_s:
            return f"time budget: {dt:.0f} s of {self.settings.time_budget_s:.0f} s spent"
        if self.search["fits"] >= self.settings.max_fits:
            return f"fit budget: {self.search['fits']} joint fits of {self.settings.max_fits}"
        return None

    def dof(self, n_par: int) -> int:
        """Degrees of freedom left after ``n_par`` parameters (and the nuisance unknowns)."""
        return max(self.n_res - n_par - self.n_nuis, 1)

    def reject(self, st: State, name: str, reason: str) -> None:
        """Log why ``name`` was not accepted into the model ``st`` (not tried
        again in it, nor in a model that holds no term ``st`` does not)."""
        self.rejected.append({"name": name, "reason": reason})
        self.say(f"  rejected {name}: {reason}")
        st.tried.add(name)
        self.rejected_in.setdefault(name, []).append(frozenset(_key(st)))

    def worth_fitting(self, name: str, st: State) -> bool:
        """Whether a candidate is worth a joint fit in ``st``: not rejected
        before in a model holding every term of ``st`` (with fewer terms in,
        it would fare no better; with more, it may)."""
        here = frozenset(_key(st))
        return not any(here <= before for before in self.rejected_in.get(name, []))


@dataclass
class State:
    """The model as selected so far (updated in place by the steps)."""

    model: Model
    accepted: list[Term]
    chi2: float
    n_par: int = 0
    #: Candidates rejected in this model (a model with other terms tries them again).
    tried: set[str] = field(default_factory=set)
    #: Weighted residuals and Jacobian of the fit that made this model (for backward moves).
    jac: Optional[tuple[np.ndarray, np.ndarray]] = None
    #: Held-out chi2 of this model and its weighted residuals (computed once, when first needed).
    heldout: Optional[tuple[float, np.ndarray]] = None


@dataclass
class _Screened:
    score: float  # screening dBIC
    trial: list[Term]  # the accepted terms plus the candidate (last)
    new_poses: Optional[np.ndarray]  # blind: re-solved poses for a new source model

    @property
    def term(self) -> Term:
        return self.trial[-1]


def rms_uT(data: Data, pred: np.ndarray) -> float:
    """RMS of ``pred - data.mean`` over the weighted readings, uT."""
    ok = data.w > 0
    return float(np.sqrt(np.mean((pred - data.mean)[ok] ** 2)))


def is_candidate(
    effect: type[Effect], rig: Rig, nominal: str, *, reference: bool, dynamic: bool, time_span_s: float
) -> bool:
    """Whether ``effect`` can be fitted here: a candidate for the rig and
    nominal source, with what it needs (reference poses, motion, >= 1 s)."""
    if effect.start_params(rig, nominal) is None:
        return False
    return (
        (reference or not effect.needs_reference or blind_observable(effect, rig))
        and (dynamic or not effect.needs_motion)
        and (time_span_s >= 1.0 or not effect.needs_time)
    )


def blind_observable(effect: type[Effect], rig: Rig) -> bool:
    """Whether a term that moves the magnet against the reference frame is
    still seen without reference poses: a magnetisation tilted against the
    body of a magnet that has one. Free poses absorb the tilt of a point
    dipole (only the moment's direction is seen) but not of a body: they turn
    the moment back onto the fitted axis and leave the body turned by the tilt
    against it, whose near field differs by some 0.1-1 uT at a 2-6 deg tilt
    (independent blind seeds 7, 8, 20: chi2/dof 10.3, 4.3, 1.6 left, taken up by
    false sensor terms). The tilt's azimuth is then in the magnet frame of
    the fitted axes (FORMAT 1a: the shortest-arc frame, no orientation given).
    A uniformly magnetised sphere's field is a dipole's outside it: its tilt
    is absorbed too. And a time skew between the sensors of a moving
    recording (:attr:`~magrs.effects.Effect.needs_motion` still applies): the
    poses absorb its common part (a lag of the whole frame) but not each
    sensor's own (blind seed 14, 3 ms per sensor over 10: chi2/dof 1380 and
    four false sensor terms without it, 50 with it, its steps fitted at 2.9 ms).
    Its fit is approximate: the blind joint step takes each frame's residual
    as depending on that frame's pose alone, while a skewed sensor sees the
    pose interpolated towards a neighbour."""
    if effect is SensorTimeSkew:
        return True
    return effect is MagnetizationTilt and rig.magnet.shape not in ("dipole", "sphere")


def candidate_pool(rig: Rig, nominal: str, data: Data, blind: bool) -> list[type[Effect]]:
    """The catalogue effects forward selection screens, in catalogue order."""
    return [
        c
        for c in CATALOGUE.values()
        if is_candidate(c, rig, nominal, reference=not blind, dynamic=data.dynamic, time_span_s=data.time_span_s)
    ]


# ------------------------------------------------------------------ Gauss-Newton helpers
def _gn_solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The (barely damped) Gauss-Newton step ``-(A + λI)⁻¹ b`` of the normal equations ``A = JᵀJ``, ``b = Jᵀr``."""
    p = a.shape[0]
    lam = 1e-9 * max(np.trace(a) / max(p, 1), 1e-300)
    return np.asarray(-np.linalg.solve(a + lam * np.eye(p), b))


def gn_step(r: np.ndarray, j: np.ndarray) -> np.ndarray:
    """The (barely damped) Gauss-Newton step that minimises |r + J d|²."""
    return _gn_solve(j.T @ j, j.T @ r)


def gn_heldout(r: np.ndarray, j: np.ndarray, rows_group: np.ndarray, folds: list[np.ndarray]) -> float:
    """Held-out chi2 summed over folds, each fold refit by one Gauss-Newton step
    from the full-data solution on the other folds' rows (the normal
    equations of all rows formed once, each fold's own rows taken out)."""
    if not j.shape[1]:
        return float(r @ r) if len(folds) else 0.0
    a, b = j.T @ j, j.T @ r
    total = 0.0
    for f in folds:
        te = np.isin(rows_group, f)
        jt, rt = j[te], r[te]
        res = rt + jt @ _gn_solve(a - jt.T @ jt, b - jt.T @ rt)
        total += float(res @ res)
    return total


# ------------------------------------------------------------------ discrete terms
def add_faults(ctx: Context, st: State, pred: np.ndarray, *, again: bool) -> None:
    """Accept the faulty axes of ``pred`` whose ΔBIC exceeds ``bic_min``
    (``again``: a later look, skipping axes already found)."""
    have = {(e.params["sensor"], e.params["axis"]) for e in st.accepted if e.effect is FaultySensor}
    turned = {e.params["sensor"] for e in st.accepted if e.effect is SensorOrientation}
    for f in find_faults(st.model.data, pred):
        key = (f.params["sensor"], f.params["axis"])
        if (again and key in have) or key[0] in turned:
            continue
        c2 = st.model.chi2(st.accepted + [f])
        if st.chi2 - c2 - ctx.ln_m > ctx.settings.bic_min:
            f.evidence = {"delta_bic": st.chi2 - c2 - ctx.ln_m, "rms_drop_uT": 0.0}
            st.accepted.append(f)
            st.chi2 = c2
            have.add(key)
            if again:
                ctx.say(f"  accepted faulty_sensor {f.params}")


def add_discrete_terms(ctx: Context, st: State, nominal_pred: np.ndarray) -> None:
    """Saturation (clipped readings, reported) and the faulty axes, before any fit."""
    data = st.model.data
    if data.clip_uT is not None and data.n_clipped:
        # reported only where readings reach the rail (or a common pinned level), with how many
        sensors = [int(i) for i in np.flatnonzero(data.clipped_per_sensor)]
        evidence = {"clipped_readings": float(data.n_clipped)}
        level = data.clip_uT
        if data.clip_at_rails:
            # each axis clips at its own rail (an MLX90393's z at 7900 uT, x and y at 4900 uT); the core's
            # term clips every axis at one level, so it takes the highest rail of its sensors: a lower one
            # would clip predictions of valid readings below their own rail (the readings at a rail are
            # left out of the fit by their weights, whatever the term predicts there)
            rails = data.rig.range_uT_axes[sensors]
            level = float(rails.max())
            if float(rails.min()) < level:
                evidence["lowest_rail_uT"] = float(rails.min())
        st.accepted.append(
            Term(Saturation, {"range_uT": level, "sensors": sensors}, [], evidence=evidence, sensors=sensors)
        )
        st.chi2 = st.model.chi2(st.accepted)  # the saturation term changes the baseline
    if add_turns(ctx, st, nominal_pred):
        nominal_pred = st.model.predict(st.accepted)
    add_faults(ctx, st, nominal_pred, again=False)


def add_turns(ctx: Context, st: State, pred: np.ndarray) -> bool:
    """Accept the turned sensors of ``pred`` (``sensor_orientation``, one
    rotation each, refined by a fit of its three angles) whose ΔBIC exceeds
    ``bic_min``, before the faulty axes: a sensor turned by 180 deg about its
    normal is one turn, not two inverted axes. Whether any was accepted."""
    found = False
    for turn in find_turns(st.model.data, pred):
        trial = copy_terms(st.accepted) + [turn]
        try:
            c2, _theta, _jtj, _poses = st.model.fit(trial)
        except MagrsError as err:
            ctx.say(f"  cannot fit sensor_orientation of sensor {turn.params['sensor']}: {err}")
            continue
        dbic = st.chi2 - c2 - len(turn.free) * ctx.ln_m
        if dbic > ctx.settings.bic_min:
            turn = trial[-1]
            turn.evidence = {"delta_bic": dbic, "rms_drop_uT": 0.0}
            st.accepted = trial
            st.chi2 = c2
            st.n_par += len(turn.free)
            found = True
            rv = np.round(turn.params["rotation_deg"], 1)
            ctx.say(f"  accepted sensor_orientation of sensor {turn.params['sensor']}: {rv} deg")
    return found


# ------------------------------------------------------------------ screening
def _screen_fixed(ctx: Context, st: State, trial: list[Term]) -> tuple[float, Optional[np.ndarray]]:
    """Screening gain of a term with nothing to fit (a new source model)."""
    model = st.model
    c2 = model.chi2(trial)
    new_poses = None
    if ctx.blind:
        # no reference poses: a new source model moves the poses too; re-solve them
        new_poses, c2 = resolve_poses(model, trial, c2)
    if model.paths(st.accepted)[0]:
        # the terms already fitted have absorbed part of what the new source model explains
        # (per-sensor offsets take the mean near-field error): one Gauss-Newton step in them
        r, j = model.at_poses(new_poses).jacobian(trial)
        res = r + j @ gn_step(r, j)
        c2 = min(c2, float(res @ res) + max(c2 - float(r @ r), 0.0))
    return st.chi2 - c2, new_poses


def _gn_screen(st: State, trial: list[Term]) -> tuple[float, np.ndarray]:
    """Screening gain of the last term of ``trial`` against the model so far:
    one Gauss-Newton step in its parameters from its start (blind: poses
    profiled out); the gain and the step."""
    r, j = st.model.jacobian(trial, only=len(trial) - 1)
    d = gn_step(r, j)
    res = r + j @ d
    # the start itself may already change the model (a grid start): count from the model so far
    return max(st.chi2 - float(res @ res), _joint_gain(st, r, j)), d


def _joint_gain(st: State, r: np.ndarray, j_new: np.ndarray) -> float:
    """Screening gain of new columns ``j_new`` with the accepted terms refit
    too (one Gauss-Newton step in all of them, from the Jacobian of the fit
    that made ``st``), less what that refit gains alone; -inf without that
    Jacobian. A term the accepted ones have absorbed in part is seen here
    and not by its own columns: a sensor position per sensor, with free poses,
    takes up most of a moment scale of -2.7 % (blind seed 5: 0.007 alone,
    628 with the terms refit; the joint fit gains 628)."""
    if st.jac is None:
        return -math.inf
    j_old = st.jac[1]
    if j_old.shape[0] != len(r) or not j_old.shape[1]:
        return -math.inf
    both = np.hstack([j_old, j_new])
    res = r + both @ gn_step(r, both)
    res_old = r + j_old @ gn_step(r, j_old)
    return float(res_old @ res_old) - float(res @ res)


def _stepped(st: State, trial: list[Term], d: np.ndarray) -> tuple[float, list[Term]]:
    """``trial`` with its last term moved by the Gauss-Newton step ``d`` and
    made plausible (:meth:`~magrs.effects.Effect.clamp`), when that lowers
    chi2, else ``trial``; with the chi2 it reaches, evaluated, not predicted."""
    c2_start = _start_chi2(st, trial)
    moved = copy_terms(trial)
    term = moved[-1]
    paths, _ = st.model.paths(moved, only=len(moved) - 1)
    set_params(moved, paths, np.array([param_at(term.params, p) for p in paths]) + d)
    term.params.update(term.effect.clamp({k: v for k, v in term.params.items() if not k.startswith("_")}))
    try:
        c2 = _start_chi2(st, moved)
    except MagrsError:
        return c2_start, trial
    return (c2, moved) if c2 < c2_start else (c2_start, trial)


def _start_chi2(st: State, trial: list[Term]) -> float:
    """chi2 of ``trial`` as screening compares it: at the model's poses, or
    (blind) with the poses re-solved for it (:func:`.blind.resolve_poses`, one
    localisation per configuration). At the fixed poses of the model so far a
    start or a step of a term the poses absorb in part (a 3 deg tilt turns the
    moment) looks far worse than no term, and the grid never ranks it; the
    first-order profiled residual is no better there (blind seed 8: a tilt
    step to its optimum, chi2 182,943 profiled, 7,222 re-solved, against
    48,620 without it)."""
    c2 = st.model.chi2(trial)
    if st.model.free_poses:
        _poses, c2 = resolve_poses(st.model, trial, c2)
    return c2


#: Starts screened at most per candidate when its grid is ranked by its amplitude (:attr:`Effect.amplitude`).
RANKED_STARTS = 4


def _ranked_starts(ctx: Context, st: State, effect: type[Effect]) -> list[dict[str, Any]]:
    """The starts of ``effect`` (:meth:`~magrs.effects.Effect.starts`); a long
    grid of a term with an :attr:`~magrs.effects.Effect.amplitude` is ranked by
    the chi2 drop of the closed-form least-squares amplitude alone at each
    start (the term is linear in it from zero: one prediction per start) and
    cut to the best :data:`RANKED_STARTS`."""
    starts = effect.starts(ctx.rig, ctx.nominal)
    key = effect.amplitude
    if key is None or len(starts) <= RANKED_STARTS:
        return starts
    r = st.model.wres(st.accepted).ravel()  # (pred - mean) w
    scored = []
    for start in starts:
        term = _fresh(ctx, effect)
        term.params.update(json.loads(json.dumps(start)))
        try:
            f = (st.model.wres(copy_terms(st.accepted) + [term]).ravel() - r) / float(start[key])
        except MagrsError:
            continue
        ff = float(f @ f)
        if ff > 0:
            # the least-squares amplitude -(r.f)/(f.f) made plausible, and the chi2 drop it gives
            start = effect.clamp(dict(start, **{key: -float(r @ f) / ff}))
            amp = float(start[key])
            scored.append((-(2.0 * amp * float(r @ f) + amp * amp * ff), start))
    scored.sort(key=lambda g: -g[0])
    return [start for _, start in scored[:RANKED_STARTS]]


def _screen_effect(ctx: Context, st: State, effect: type[Effect]) -> Optional[_Screened]:
    """The screening ΔBIC of one candidate from its best start, with the trial
    the joint fit starts from. A term with a grid of starts
    (:meth:`~magrs.effects.Effect.starts`: a parameter without gradient at its
    neutral value) is scored at each start by the chi2 it reaches after one
    Gauss-Newton step made plausible, evaluated (a step that the plausible
    range cannot reach must not rank the term first)."""
    starts: list[Optional[dict[str, Any]]] = [*_ranked_starts(ctx, st, effect)] or [None]
    best: Optional[tuple[float, list[Term]]] = None
    new_poses = None
    for start in starts:
        term = _fresh(ctx, effect)
        if start is not None:
            term.params.update(json.loads(json.dumps(start)))
        trial = copy_terms(st.accepted) + [term]
        try:
            if not term.free:
                gain, new_poses = _screen_fixed(ctx, st, trial)
            else:
                gain, d = _gn_screen(st, trial)
                if len(starts) > 1:
                    c2, trial = _stepped(st, trial, d)
                    gain = st.chi2 - c2
        except (MagrsError, np.linalg.LinAlgError) as err:
            ctx.say(f"  cannot screen {effect.name}: {err}")
            continue
        if best is None or gain > best[0]:
            best = (gain, trial)
    if best is None:
        return None
    gain, trial = best
    return _Screened(gain - len(trial[-1].free) * ctx.ln_m, trial, new_poses)


def screen(ctx: Context, st: State, pool: list[type[Effect]]) -> list[_Screened]:
    """Every untried candidate scored by its screening ΔBIC, best first."""
    out = []
    for effect in pool:
        sc = _screen_effect(ctx, st, effect)
        if sc is not None:
            out.append(sc)
    out.sort(key=lambda s: -s.score)
    return out


# ------------------------------------------------------------------ acceptance
def _old_residuals(ctx: Context, st: State) -> tuple[np.ndarray, np.ndarray]:
    """Weighted residuals and Jacobian of the model as accepted so far."""
    m, acc = st.model, st.accepted
    r_old, j_old = m.jacobian(acc) if m.paths(acc)[0] else (m.wres(acc).ravel(), np.zeros((ctx.n_res, 0)))
    r_old = r_old.ravel()
    if j_old.shape[0] != r_old.shape[0]:
        j_old = np.zeros((r_old.shape[0], 0))
    return r_old, j_old


def concentration_limit(effect: type[Effect], n_sensors: int) -> int:
    """The most sensors a partial fit of ``effect`` may be concentrated at to
    count as concentrated: about an eighth of the array (at least one
    sensor), relative to its size; 0 for an effect whose gain sits at a few
    sensors by nature (:attr:`~magrs.effects.Effect.concentrated_by_nature`:
    offsets), which the search never penalises for it."""
    if effect.concentrated_by_nature:
        return 0
    return max(1, round(n_sensors / 8))


def _concentrated_at(
    ctx: Context, st: State, r_old: np.ndarray, r_new: np.ndarray, effect: type[Effect], final: bool = False
) -> Optional[list[int]]:
    """The sensors of a partial fit: most (70 %) of the improvement at a few
    sensors (at most :func:`concentration_limit`) of which some stay
    inconsistent with noise (None: not such a fit). With ``final`` (the
    selected model, judged as a whole) a term concentrated by nature is a
    partial fit when its improvement sits at a few sensors (a fifth of the
    array, at least two) and every one of them stays inconsistent with noise
    (it took the mean of something no term explains there)."""
    limit = concentration_limit(effect, ctx.rig.n_sensors)
    if limit == 0 and not final:
        return None
    n = ctx.rig.n_sensors
    z_old, z_new = r_old.reshape(-1, n, 3), r_new.reshape(-1, n, 3)
    drop = (z_old**2).sum(axis=(0, 2)) - (z_new**2).sum(axis=(0, 2))
    dof_s = np.maximum((st.model.data.w > 0).sum(axis=(0, 2)), 1)
    after_s = (z_new**2).sum(axis=(0, 2)) / dof_s
    order = np.argsort(drop)[::-1]
    share = np.cumsum(drop[order]) / max(drop.sum(), 1e-300)
    top = order[: int(np.searchsorted(share, 0.7)) + 1]
    if limit == 0:
        # by nature at a few sensors: a partial fit only when those few stay significant, every one of them
        stays = len(top) <= max(2, round(n / 5)) and bool(np.all(after_s[top] > 3.0))
    else:
        stays = len(top) <= limit and bool(np.any(after_s[top] > 3.0))
    return [int(i) for i in top] if stays else None


def _why_not(
    ctx: Context, st: State, cand: _Screened, dbic: float, trial_model: Model
) -> tuple[Optional[str], float, Optional[tuple[np.ndarray, np.ndarray]]]:
    """The reason a fitted candidate is rejected (None: accept), its held-out
    chi2 drop, and the weighted residuals and Jacobian of the fitted trial."""
    if dbic < ctx.settings.bic_min:
        return f"not significant after the joint fit (dBIC {dbic:.1f})", 0.0, None
    for t in cand.trial[len(st.accepted) :]:
        why = t.effect.implausible(t.params)
        if why:
            return f"implausible parameters{'' if t is cand.term else ' of ' + t.name}: {why}", 0.0, None
    # held-out configurations (grouped K-fold, one Gauss-Newton refit per fold)
    r_new, j_new = trial_model.jacobian(cand.trial)
    ho_new = gn_heldout(r_new, j_new, ctx.rows_group, ctx.fold_ids)
    if st.heldout is None:
        r_old, j_old = _old_residuals(ctx, st)
        st.heldout = (gn_heldout(r_old, j_old, ctx.rows_group, ctx.fold_ids), r_old)
    ho_old, r_old = st.heldout
    if not ho_new < ho_old:
        return "does not improve held-out configurations", 0.0, None
    # a partial fit concentrated at a few sensors that stay inconsistent with noise is not an explanation
    top = _concentrated_at(ctx, st, r_old, r_new, cand.term.effect)
    if top is not None:
        return f"{CONCENTRATED} {top} that stay significant", 0.0, None
    return None, ho_old - ho_new, (r_new, j_new)


CONCENTRATED = "partial fit concentrated at sensors"


def _with_local_object(ctx: Context, st: State, cand: _Screened, fitted: State) -> Optional[State]:
    """A candidate rejected as a partial fit concentrated at a few sensors,
    tried again together with a small object near them (``local_iron``,
    started from the best of its grid against the residual the candidate
    leaves): something local there may be what made its fit partial. The
    model with both if the pair passes every test, else None."""
    if LocalIron.start_params(ctx.rig, ctx.nominal) is None or any(t.effect is LocalIron for t in fitted.accepted):
        return None
    iron = _screen_effect(ctx, fitted, LocalIron)
    if iron is None or iron.score < ctx.settings.bic_min:
        return None
    ctx.say(f"  ... {cand.term.name} again, with a local object near those sensors")
    return try_accept(ctx, st, _Screened(cand.score, iron.trial, cand.new_poses), pair=False)


def _reject(ctx: Context, st: State, cand: _Screened, why: str, pair: bool) -> None:
    """Log a rejection (the retry of a pair only says so: the candidate's own rejection follows)."""
    if pair:
        ctx.reject(st, cand.term.name, why)
    else:
        ctx.say(f"  ... not with it either: {why}")


def try_accept(
    ctx: Context, st: State, cand: _Screened, *, pair: bool = True, local_pair: bool = True
) -> Optional[State]:
    """Fit a screened candidate (the new terms of ``cand.trial``) jointly with
    the terms of ``st``; the model with it (a new state, ``st`` unchanged) if
    it passes every test, else None (``pair``: a partial fit concentrated at a
    few sensors is tried again with a local object there, :func:`_with_local_object`)."""
    new_terms = cand.trial[len(st.accepted) :]
    name, k = "+".join(t.name for t in new_terms), sum(len(t.free) for t in new_terms)
    ctx.say(f"  fitting {name} (screening dBIC {cand.score:.0f})")
    trial = copy_terms(cand.trial)
    cand = _Screened(cand.score, trial, cand.new_poses)
    trial_model = st.model.at_poses(cand.new_poses)
    ctx.search["fits"] += 1
    try:
        c2, _theta, jtj, fitted_poses = trial_model.fit(trial)
    except MagrsError as err:
        _reject(ctx, st, cand, f"fit failed: {err}", pair)
        return None
    trial_model = trial_model.at_poses(fitted_poses)
    dbic = st.chi2 - c2 - k * ctx.ln_m
    why, ho_drop, rj = _why_not(ctx, st, cand, dbic, trial_model)
    if why:
        if pair and local_pair and why.startswith(CONCENTRATED):
            child = _with_local_object(ctx, st, cand, State(trial_model, trial, c2, st.n_par + k))
            if child is not None:
                return child
        _reject(ctx, st, cand, why, pair)
        return None
    set_uncertainties(trial, jtj)
    child = State(trial_model, trial, c2, st.n_par + k, jac=rj)
    if rj is not None:
        child.heldout = (st.heldout[0] - ho_drop if st.heldout else np.nan, rj[0])
    drop = rms_uT(st.model.data, st.model.predict(st.accepted)) - rms_uT(
        child.model.data, child.model.predict(child.accepted)
    )
    for new in trial[len(st.accepted) :]:
        new.evidence = {
            "delta_bic": float(dbic),
            "rms_drop_uT": drop,
            "delta_chi2": float(st.chi2 - c2),
            "heldout_chi2_drop": float(ho_drop),
        }
    ctx.say(f"  accepted {name}: dBIC {dbic:.0f}, chi2/dof now {child.chi2 / ctx.dof(child.n_par):.2f}")
    return child


# ------------------------------------------------------------------ the search: a beam with backward moves
def bic(ctx: Context, st: State) -> float:
    """BIC of a model: χ² + k ln M."""
    return st.chi2 + st.n_par * ctx.ln_m


def _key(st: State) -> tuple[str, ...]:
    """What a model holds, whatever the order its terms came in."""
    names = [
        t.name + (f"/{t.params['sensor']}/{t.params['axis']}" if t.effect is FaultySensor else "") for t in st.accepted
    ]
    return tuple(sorted(names))


@dataclass
class _DropCheck:
    est_dbic: float  # estimated BIC change of dropping the term (negative: dropping pays)
    name: str
    partial_at: Optional[list[int]]  # the term's gain is a partial fit at these sensors (None: it is not)


def _drop_checks(ctx: Context, st: State, *, final: bool = False) -> list[_DropCheck]:
    """Each earlier continuous term of a model (every one when ``final``),
    dropped and the rest refit by one Gauss-Newton step (the Jacobian of the
    model's own fit): the estimated BIC change, and whether its gain is now a
    partial fit concentrated at sensors that stay significant."""
    if st.jac is None:
        return []
    r, j = st.jac
    a = j.T @ j
    out, col = [], 0
    for i, t in enumerate(st.accepted):
        k = len(t.free)
        cols = np.r_[0:col, col + k : j.shape[1]]
        col += k
        if not t.effect.candidate or (i == len(st.accepted) - 1 and not final):
            continue  # discrete terms stay; the term just added is what is being judged
        try:
            res = st.model.wres(st.accepted[:i] + st.accepted[i + 1 :]).ravel()
        except MagrsError:
            continue  # without it the model is not defined there (a sensor inside the magnet body): it stays
        if len(cols):
            jr = j[:, cols]
            res = res + jr @ _gn_solve(a[np.ix_(cols, cols)], jr.T @ res)
        c2 = float(res @ res)
        partial = _concentrated_at(ctx, st, res, r, t.effect, final=final)
        out.append(_DropCheck(c2 - st.chi2 - k * ctx.ln_m, t.name, partial))
    return sorted(out, key=lambda c: c.est_dbic)


def _drop(ctx: Context, st: State, name: str, why: str) -> State:
    """``st`` without the term ``name``, the rest refit (whatever BIC says)."""
    trial = [t for t in copy_terms(st.accepted) if t.name != name]
    try:
        c2, _theta, jtj, poses = st.model.fit(trial)
    except MagrsError as err:
        ctx.say(f"  cannot drop {name}: {err}")
        return st
    set_uncertainties(trial, jtj)
    k = next(len(t.free) for t in st.accepted if t.name == name)
    ctx.say(f"  dropped {name}: {why}")
    ctx.rejected.append({"name": name, "reason": why})
    return State(st.model.at_poses(poses), trial, c2, st.n_par - k)


def drop_redundant(ctx: Context, st: State, *, final: bool = False) -> State:
    """Backward moves: drop every earlier term that a later one has made
    redundant (dropping it, the others refit, lowers BIC; estimated by one
    Gauss-Newton step, then fitted to decide) or whose gain has become a
    partial fit concentrated at sensors that stay significant."""
    for c in _drop_checks(ctx, st, final=final):
        if c.partial_at is not None:
            st = _drop(ctx, st, c.name, f"partial fit concentrated at sensors {c.partial_at} that stay significant")
        elif c.est_dbic <= ctx.ln_m:
            alt = _best_alternative(ctx, st, (((), c.name),))
            if alt is not None:
                ctx.say(f"  backward move: {c.name} is explained better by the later terms")
                st = _copy_state(st)
                _apply_alternative(ctx, st, alt)
    return st


def validate_final(ctx: Context, st: State) -> State:
    """The selected model judged as a whole: a term whose gain is a partial fit
    at sensors that stay significant (offsets included) is dropped."""
    if not st.model.paths(st.accepted)[0]:
        return st
    st.jac = st.model.jacobian(st.accepted)
    return drop_redundant(ctx, st, final=True)


def _copy_state(st: State) -> State:
    return State(st.model, copy_terms(st.accepted), st.chi2, st.n_par)


def _child(ctx: Context, st: State, cand: _Screened, *, local_pair: bool = True) -> Optional[State]:
    """The model ``st`` with a screened candidate if it passes every test
    (:func:`try_accept`; ``local_pair``: a partial fit is tried again with a
    local object), with the terms it made redundant dropped and faulty axes
    looked for again; None if it does not pass."""
    child = try_accept(ctx, st, cand, local_pair=local_pair)
    if child is None:
        return None
    child = drop_redundant(ctx, child)
    # a faulty axis hides behind a poor prediction: look again with the model as fitted so far
    n_terms = len(child.accepted)
    add_faults(ctx, child, child.model.predict(child.accepted), again=True)
    if len(child.accepted) != n_terms:
        child.jac = None  # its residuals are those before the new faulty axes
    return child


def _rebased(base: State, cand: _Screened) -> _Screened:
    """A candidate screened against a parent model, its trial rebuilt on ``base`` (the parent plus more)."""
    return _Screened(cand.score, copy_terms(base.accepted) + copy_terms([cand.term]), None)


def _fixed_first(ctx: Context, st: State, scores: list[_Screened], kids: list[State]) -> tuple[State, set[str]]:
    """Fit the significant candidates with nothing to fit first (another
    source model: the body the rig declares, ``finite_magnet_size``); each
    one that passes is a child (in ``kids``) and the base the other
    candidates are fitted on. It costs no parameter, so it cannot lose by
    BIC to a sibling, yet fitted after terms with parameters it no longer
    fits: they have taken part of its residual (a marker offset of a few mm
    and a plate of the wrong depth mimic the near field of a ring magnet;
    independent seed 36), and with the magnet a point dipole the search
    needs two more expansions and far more parameters to reach the noise.
    The model the remaining candidates are fitted on is returned, with the
    names of the terms fitted here (the next step does not fit them again; a child
    that is more than the base plus the term is not a base: :func:`_adds_only`).
    Only a term never rejected before is fitted first, without the retry with
    a local object: the body of a magnet that stays near a few sensors is a
    partial fit there until the terms of the rest are in (independent seed 6),
    and a fit of it in every expansion would spend the budget."""
    done: set[str] = set()
    for cand in scores:
        if cand.term.free or cand.score < ctx.settings.bic_min or cand.term.name in ctx.rejected_in:
            continue  # once rejected anywhere, the term waits for its rank like any other
        if ctx.over_budget():
            break
        done.add(cand.term.name)
        child = _child(ctx, st, cand, local_pair=False)
        if child is None:
            continue
        kids.append(child)
        if _adds_only(st, child, cand.term.name):
            st = child
    return st, done


def _adds_only(st: State, child: State, name: str) -> bool:
    """Whether ``child`` is ``st`` plus the term ``name`` (and faulty axes):
    not a pair with a local object, nor with ``name`` or an earlier term
    dropped by the backward moves."""

    def terms(s: State) -> set[str]:
        return {k for k in _key(s) if not k.startswith(FaultySensor.name + "/")}

    return terms(child) == terms(st) | {name}


def _expand(ctx: Context, st: State, pool: list[type[Effect]]) -> list[State]:
    """The children of a model in the beam: the candidates with nothing to
    fit that pass (:func:`_fixed_first`), then each of the best screened
    candidates that passes every test (up to ``Settings.branch``), fitted on
    the model with the former, with the terms it made redundant dropped and
    faulty axes looked for again."""
    if sum(t.effect.candidate for t in st.accepted) >= ctx.settings.max_effects:
        return []
    cands = [c for c in pool if c.name not in st.tried and c.name not in {t.name for t in st.accepted}]
    ctx.say(f"  expanding [{', '.join(_key(st)) or 'nominal'}]: chi2/dof {st.chi2 / ctx.dof(st.n_par):.2f}")
    if st.jac is None and st.model.paths(st.accepted)[0]:
        st.jac = st.model.jacobian(st.accepted)  # for the joint screening gain (:func:`_joint_gain`)
    scores = screen(ctx, st, cands)
    ctx.say("  screening dBIC: " + ", ".join(f"{s.term.name} {s.score:.3g}" for s in scores[:20]))
    kids: list[State] = []
    base, done = _fixed_first(ctx, st, scores, kids)
    if kids and at_noise(ctx, kids[-1]):
        return kids
    n_fixed = len(kids)
    done |= {t.name for t in base.accepted}
    scores = [s for s in scores if s.term.name not in done]
    tie = -math.inf  # once a child is at the noise: the screening score a sibling must reach
    for n_fit, cand in enumerate(scores[: ctx.settings.fits_when_stuck]):
        if cand.score < max(ctx.settings.bic_min, tie) or len(kids) - n_fixed >= ctx.settings.branch:
            break
        if n_fit >= ctx.settings.fits_per_model and len(kids) > n_fixed:
            break  # further down the screening list only while no candidate has passed
        if not ctx.worth_fitting(cand.term.name, base):
            continue
        if ctx.over_budget():
            break
        child = _child(ctx, base, cand if base is st else _rebased(base, cand))
        if child is None:
            continue
        kids.append(child)
        if at_noise(ctx, child):
            # consistent with noise: a sibling only if it screened nearly as well or clearly (the first may be
            # a stand-in, blind seed 17: a common gain 1519 (its screening refits the accepted terms), the
            # steel part it stood in for 382 from its grid, which wins by BIC once fitted)
            tie = min(NEAR_TIE * cand.score, SIBLING_SCORE * ctx.settings.bic_min)
    return kids


#: A child at the noise still gets a sibling that screened at least this share of its own score,
#: or at least :data:`SIBLING_SCORE` times ``bic_min``.
NEAR_TIE = 0.5
SIBLING_SCORE = 10.0


def search(ctx: Context, st: State, pool: list[type[Effect]]) -> State:
    """Best-first beam search over models: expand the unexpanded model of
    lowest BIC (forward moves, each followed by backward moves), keep the
    ``Settings.beam`` unexpanded models of lowest BIC as the frontier, and
    stop when the best model reaches ``chi2_target``, the frontier is empty,
    the last ``beam`` expansions found nothing better, or after
    ``Settings.max_expansions``. When the first models are on the right path
    this is forward selection; when a path stalls, the next best model is
    taken up. Returns the model of lowest BIC."""
    best, frontier, seen = st, [st], {_key(st)}
    stale = 0
    ctx.search["stopped"] = f"expansion limit ({ctx.settings.max_expansions})"
    for n_exp in range(ctx.settings.max_expansions):
        stop = _stop_reason(ctx, best, frontier, stale)
        if stop:
            ctx.search["stopped"] = stop
            break
        ctx.search["expansions"] = n_exp + 1
        node = frontier.pop(0)
        ctx.say(
            f"expansion {n_exp + 1}: best chi2/dof {best.chi2 / ctx.dof(best.n_par):.2f}, frontier {len(frontier) + 1}"
        )
        stale += 1
        for kid in _expand(ctx, node, pool):
            if _key(kid) in seen:
                continue
            seen.add(_key(kid))
            frontier.append(kid)
            if bic(ctx, kid) < bic(ctx, best):
                # progress that counts: beyond bic_min and 0.5 % of the chi2 (a stalled path chasing partial fits)
                if bic(ctx, kid) < bic(ctx, best) - max(ctx.settings.bic_min, 0.005 * best.chi2):
                    stale = 0
                best = kid
        frontier = sorted(frontier, key=lambda s: bic(ctx, s))[: ctx.settings.beam]
    return best


def at_noise(ctx: Context, st: State) -> bool:
    """Whether a model is consistent with noise: chi2/dof at most
    ``chi2_target`` and no sensor beyond its noise band
    (:func:`.outcome.concentrated_sensors`, what the report's ``unexplained``
    flags). chi2/dof alone averages a small local residual away: a steel part
    120 mm off the array left sensor 9 of 25 at 2.2 times its noise at chi2/dof
    1.10 (blind seed 3), the search stopped there and the report called the
    rest unexplained."""
    if st.chi2 / ctx.dof(st.n_par) > ctx.settings.chi2_target:
        return False
    z = st.model.wres(st.accepted)
    return not bool(concentrated_sensors(st.model.data, z, st.n_par + ctx.n_nuis).any())


def _stop_reason(ctx: Context, best: State, frontier: list[State], stale: int) -> str:
    """Why the search stops before its next expansion ("" to go on)."""
    if at_noise(ctx, best):
        return "chi2_target reached"
    if not frontier:
        return "no model left to expand"
    if stale >= ctx.settings.beam:
        return f"no progress in the last {stale} expansions"
    budget = ctx.over_budget()
    if budget:
        ctx.say(f"  stopping the search: {budget}")
    return budget or ""


#: Expansions of the selected model at most once the search reached the noise (:func:`polish`).
POLISH_EXPANSIONS = 2


def polish(ctx: Context, st: State, pool: list[type[Effect]]) -> State:
    """Expand the selected model again once it reached ``chi2_target``: the
    search stops at the first model there, and a term that passes every test
    on it (ΔBIC above ``bic_min``, held-out, plausible) is still evidence.
    Without this a near-noise model keeps a stand-in or misses a small
    term: a common sensor gain taken up where a steel part 70 mm off the
    array was (blind seed 17, local_iron screened second, never fitted), a
    moment scale of -2.7 % left out at chi2/dof 1.06 (seed 5: dBIC +619 when
    fitted). Each child's backward moves then drop what the new term explains
    better. Up to :data:`POLISH_EXPANSIONS` rounds, each kept only when it
    lowers BIC by more than ``bic_min``; the search's budget applies."""
    for _round in range(POLISH_EXPANSIONS):
        if ctx.over_budget():
            break
        kids = _expand(ctx, st, pool)
        if not kids:
            break
        kid = min(kids, key=lambda s: bic(ctx, s))
        if bic(ctx, kid) >= bic(ctx, st) - ctx.settings.bic_min:
            break
        ctx.say(f"  polish: [{', '.join(_key(kid))}], chi2/dof {kid.chi2 / ctx.dof(kid.n_par):.3f}")
        st = kid
    return st


def forward_selection(ctx: Context, st: State, pool: list[type[Effect]]) -> State:
    """The selection (:func:`search`), then (once it reached ``chi2_target``)
    :func:`polish`; the selected model."""
    best = search(ctx, st, pool)
    if ctx.search["stopped"] == "chi2_target reached":
        best = polish(ctx, best, pool)
    return best


# ------------------------------------------------------------------ simplification
@dataclass
class _Alternative:
    bic: float
    chi2: float
    trial: list[Term]
    cheap: tuple[str, ...]
    costly: str
    k_old: int
    k_new: int
    poses: Optional[np.ndarray]
    jtj: np.ndarray


def _refittable(ctx: Context, effect: type[Effect]) -> bool:
    """Whether ``effect`` may stand in for another after selection (whatever the motion or time span)."""
    return is_candidate(effect, ctx.rig, ctx.nominal, reference=not ctx.blind, dynamic=True, time_span_s=math.inf)


def _fresh(ctx: Context, effect: type[Effect]) -> Term:
    term = new_term(effect, ctx.rig, ctx.nominal)
    if term is None:
        raise MagrsError(f"{effect.name}: not a candidate for this rig and nominal model")
    return term


#: Simplification tries no further swap once the diagnosis has run this many times its search budget.
SIMPLIFY_CAP = 1.5


def _best_alternative(
    ctx: Context, st: State, swaps: tuple[tuple[tuple[str, ...], str], ...]
) -> Optional[_Alternative]:
    """The (cheap, costly) swap (empty cheap: a drop) that lowers BIC the most, or None."""
    best = None
    names_now = [e.name for e in st.accepted]
    for cheap, costly in swaps:
        if costly not in names_now or any(c in names_now for c in cheap):
            continue
        if ctx.elapsed() > SIMPLIFY_CAP * ctx.settings.time_budget_s:
            ctx.say(f"  simplify: {costly} not tried, {ctx.elapsed():.0f} s spent")
            continue
        effects = [CATALOGUE[c] for c in cheap]
        if not all(_refittable(ctx, e) for e in effects):
            continue
        new = [_fresh(ctx, e) for e in effects]
        trial = [e for e in copy_terms(st.accepted) if e.name != costly] + new
        try:
            c2, _t, jtj, poses = st.model.fit(trial)
        except MagrsError:
            continue
        if _implausible_refit(ctx, trial, costly):
            continue
        k_old = next(len(e.free) for e in st.accepted if e.name == costly)
        k_new = sum(len(t.free) for t in new)
        bic_new = c2 + k_new * ctx.ln_m
        if bic_new < st.chi2 + k_old * ctx.ln_m and (best is None or bic_new < best.bic):
            best = _Alternative(bic_new, c2, trial, cheap, costly, k_old, k_new, poses, jtj)
    return best


def _implausible_refit(ctx: Context, trial: list[Term], costly: str) -> bool:
    """Whether a term of a refit without ``costly`` left its plausible range
    (a misalignment matrix turned 90 deg to stand in for a dropped
    ``sensor_orientation``): such a swap or drop is not taken."""
    for t in trial:
        why = t.effect.implausible({k: v for k, v in t.params.items() if not k.startswith("_")})
        if why:
            ctx.say(f"  not without {costly}: {t.name} would be implausible ({why})")
            return True
    return False


def _apply_alternative(ctx: Context, st: State, alt: _Alternative) -> None:
    set_uncertainties(alt.trial, alt.jtj)
    st.model = st.model.at_poses(alt.poses)
    old = next(e for e in st.accepted if e.name == alt.costly)
    if alt.cheap:
        ctx.say(f"  simplified: {alt.costly} -> {' + '.join(alt.cheap)}")
        dbic = old.evidence.get("delta_bic", 0.0) + (st.chi2 - alt.chi2) + (alt.k_old - alt.k_new) * ctx.ln_m
        for e in alt.trial[-len(alt.cheap) :]:
            e.evidence = dict(old.evidence, delta_bic=float(dbic))
        why = f"replaced by the simpler {' + '.join(alt.cheap)}, which explains the data as well"
    else:
        ctx.say(f"  dropped: {alt.costly}")
        why = (
            f"redundant once the other effects are fitted (dropping it changes BIC by "
            f"{(alt.chi2 - st.chi2) - alt.k_old * ctx.ln_m:.1f})"
        )
    ctx.rejected.append({"name": alt.costly, "reason": why})
    st.accepted = alt.trial
    st.n_par += alt.k_new - alt.k_old
    st.chi2 = alt.chi2


def _promising_drops(ctx: Context, st: State) -> tuple[tuple[tuple[str, ...], str], ...]:
    """The drops simplification fits: every term with free parameters whose
    drop, the rest refit by one Gauss-Newton step from the selected model
    (:func:`_drop_checks`), costs less than ``max(bic_min, 2 %)`` of its
    chi2 in BIC; a term far more needed than that is not refitted without
    (each such fit is a full joint fit of the model)."""
    names = [e.name for e in st.accepted if e.free]
    if not names:
        return ()
    st.jac = st.model.jacobian(st.accepted)
    est = {c.name: c.est_dbic for c in _drop_checks(ctx, st, final=True)}
    margin = max(ctx.settings.bic_min, 0.02 * st.chi2)
    keep = [n for n in names if est.get(n, -math.inf) < margin]
    if len(keep) < len(names):
        ctx.say(f"  simplify: drops not refitted (clearly needed): {sorted(set(names) - set(keep))}")
    return tuple(((), n) for n in keep)


def simplify(ctx: Context, st: State) -> None:
    """Replace costly terms by cheaper equivalents and drop redundant ones (up to three passes)."""
    # backward elimination too: a term accepted early can become redundant once a later one is in
    # (sensor positions mimic part of the finite size, or a moment scale when the poses are free)
    drops = _promising_drops(ctx, st)
    for _pass in range(3):
        if _pass and ctx.over_budget():
            ctx.say("  simplify: one pass only (the search's budget is spent)")
            break
        alt = _best_alternative(ctx, st, SIMPLER + drops)
        if alt is None:
            break
        _apply_alternative(ctx, st, alt)
