"""Select the catalogue effects the data need, then simplify the selection.

Forward selection over the catalogue (:data:`magrs.effects.CATALOGUE`) with
the Rust LM (``magrs._core.calibrate``). Each round screens every candidate
by one Gauss–Newton step from the current model (its Jacobian by
``magrs._core.model_jacobian``; blind: with the poses profiled out), fits the
best one jointly with all accepted effects, and accepts it only if
ΔBIC = Δχ² − k ln M exceeds ``bic_min``, its parameters are plausible
(:meth:`~magrs.effects.Effect.implausible`), it improves held-out
configurations (K folds grouped by configuration, each refit by one
Gauss–Newton step from the full fit), and its improvement is not a partial
fit concentrated at a few sensors that stay inconsistent with noise. Faulty
axes are looked for again each round. Selection stops when χ²/dof reaches
``chi2_target`` or no candidate passes. Simplification then replaces costly
terms by cheaper equivalents (:attr:`~magrs.effects.Effect.simpler`) and
drops redundant ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

import numpy as np

from ..errors import MagrsError
from ..physics.effects import CATALOGUE, Effect, FaultySensor, Saturation
from ..rig import Rig
from .blind import resolve_poses
from .data import Data
from .locate import find_faults
from .model import Model, Term, copy_terms, new_term, set_uncertainties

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
    tried: set[str] = field(default_factory=set)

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

    def dof(self, n_par: int) -> int:
        """Degrees of freedom left after ``n_par`` parameters (and the nuisance unknowns)."""
        return max(self.n_res - n_par - self.n_nuis, 1)

    def reject(self, name: str, reason: str) -> None:
        self.rejected.append({"name": name, "reason": reason})
        self.tried.add(name)


@dataclass
class State:
    """The model as selected so far (updated in place by the steps)."""

    model: Model
    accepted: list[Term]
    chi2: float
    n_par: int = 0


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
        (reference or not effect.needs_reference)
        and (dynamic or not effect.needs_motion)
        and (time_span_s >= 1.0 or not effect.needs_time)
    )


def candidate_pool(rig: Rig, nominal: str, data: Data, blind: bool) -> list[type[Effect]]:
    """The catalogue effects forward selection screens, in catalogue order."""
    return [
        c
        for c in CATALOGUE.values()
        if is_candidate(c, rig, nominal, reference=not blind, dynamic=data.dynamic, time_span_s=data.time_span_s)
    ]


# ------------------------------------------------------------------ Gauss-Newton helpers
def gn_step(r: np.ndarray, j: np.ndarray) -> np.ndarray:
    """The (barely damped) Gauss-Newton step that minimises |r + J d|²."""
    p = j.shape[1]
    a = j.T @ j
    lam = 1e-9 * max(np.trace(a) / max(p, 1), 1e-300)
    return np.asarray(-np.linalg.solve(a + lam * np.eye(p), j.T @ r))


def gn_heldout(r: np.ndarray, j: np.ndarray, rows_group: np.ndarray, folds: list[np.ndarray]) -> float:
    """Held-out chi2 summed over folds, each fold refit by one Gauss-Newton step
    from the full-data solution on the other folds' rows."""
    total = 0.0
    for f in folds:
        te = np.isin(rows_group, f)
        tr = ~te
        res = r[te] + j[te] @ gn_step(r[tr], j[tr]) if j.shape[1] else r[te]
        total += float(res @ res)
    return total


# ------------------------------------------------------------------ discrete terms
def add_faults(ctx: Context, st: State, pred: np.ndarray, *, again: bool) -> None:
    """Accept the faulty axes of ``pred`` whose ΔBIC exceeds ``bic_min``
    (``again``: a later look, skipping axes already found)."""
    have = {(e.params["sensor"], e.params["axis"]) for e in st.accepted if e.effect is FaultySensor}
    for f in find_faults(st.model.data, pred):
        key = (f.params["sensor"], f.params["axis"])
        if again and key in have:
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
        evidence = {"clipped_readings": float(data.n_clipped)}
        st.accepted.append(Term(Saturation, {"range_uT": data.clip_uT, "sensors": []}, [], evidence=evidence))
        st.chi2 = st.model.chi2(st.accepted)  # the saturation term changes the baseline
    add_faults(ctx, st, nominal_pred, again=False)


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


def screen(ctx: Context, st: State, pool: list[type[Effect]]) -> list[_Screened]:
    """Every untried candidate scored by its screening ΔBIC, best first."""
    out = []
    for effect in pool:
        if effect.name in ctx.tried:
            continue
        term = _fresh(ctx, effect)
        trial = copy_terms(st.accepted) + [term]
        k = len(term.free)
        new_poses = None
        try:
            if k == 0:
                gain, new_poses = _screen_fixed(ctx, st, trial)
            else:
                # one Gauss-Newton step in the candidate's parameters (blind: poses profiled out)
                r, j = st.model.jacobian(trial, only=len(trial) - 1)
                res = r + j @ gn_step(r, j)
                gain = float(r @ r) - float(res @ res)
        except (MagrsError, np.linalg.LinAlgError) as err:
            ctx.say(f"  cannot screen {effect.name}: {err}")
            continue
        out.append(_Screened(gain - k * ctx.ln_m, trial, new_poses))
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


def _concentrated_at(ctx: Context, st: State, r_old: np.ndarray, r_new: np.ndarray) -> Optional[list[int]]:
    """The sensors of a partial fit: most of the improvement at a few sensors
    that stay inconsistent with noise (None: not such a fit)."""
    n = ctx.rig.n_sensors
    z_old, z_new = r_old.reshape(-1, n, 3), r_new.reshape(-1, n, 3)
    drop = (z_old**2).sum(axis=(0, 2)) - (z_new**2).sum(axis=(0, 2))
    dof_s = np.maximum((st.model.data.w > 0).sum(axis=(0, 2)), 1)
    after_s = (z_new**2).sum(axis=(0, 2)) / dof_s
    order = np.argsort(drop)[::-1]
    share = np.cumsum(drop[order]) / max(drop.sum(), 1e-300)
    top = order[: int(np.searchsorted(share, 0.7)) + 1]
    if len(top) <= max(3, n // 8) and np.any(after_s[top] > 3.0):
        return [int(i) for i in top]
    return None


def _why_not(ctx: Context, st: State, cand: _Screened, dbic: float, trial_model: Model) -> tuple[Optional[str], float]:
    """The reason a fitted candidate is rejected (None: accept) and its held-out chi2 drop."""
    if dbic < ctx.settings.bic_min:
        return f"not significant after the joint fit (dBIC {dbic:.1f})", 0.0
    why = cand.term.effect.implausible(cand.term.params)
    if why:
        return f"implausible parameters: {why}", 0.0
    # held-out configurations (grouped K-fold, one Gauss-Newton refit per fold)
    r_new, j_new = trial_model.jacobian(cand.trial)
    r_old, j_old = _old_residuals(ctx, st)
    ho_new = gn_heldout(r_new, j_new, ctx.rows_group, ctx.fold_ids)
    ho_old = gn_heldout(r_old, j_old, ctx.rows_group, ctx.fold_ids)
    if not ho_new < ho_old:
        return "does not improve held-out configurations", 0.0
    # a partial fit concentrated at a few sensors that stay inconsistent with noise is not an explanation
    top = _concentrated_at(ctx, st, r_old, r_new)
    if top is not None:
        return f"partial fit concentrated at sensors {top} that stay significant", 0.0
    return None, ho_old - ho_new


def try_accept(ctx: Context, st: State, cand: _Screened) -> bool:
    """Fit a screened candidate jointly with the accepted terms; accept it if it passes every test."""
    name, k = cand.term.name, len(cand.term.free)
    ctx.say(f"  fitting {name} (screening dBIC {cand.score:.0f})")
    trial_model = st.model.at_poses(cand.new_poses)
    try:
        c2, _theta, jtj, fitted_poses = trial_model.fit(cand.trial)
    except MagrsError as err:
        ctx.reject(name, f"fit failed: {err}")
        return False
    trial_model = trial_model.at_poses(fitted_poses)
    dbic = st.chi2 - c2 - k * ctx.ln_m
    why, ho_drop = _why_not(ctx, st, cand, dbic, trial_model)
    if why:
        ctx.reject(name, why)
        return False
    set_uncertainties(cand.trial, jtj)
    new = cand.term
    new.evidence = {
        "delta_bic": float(dbic),
        "rms_drop_uT": 0.0,
        "delta_chi2": float(st.chi2 - c2),
        "heldout_chi2_drop": float(ho_drop),
    }
    rms_before = rms_uT(st.model.data, st.model.predict(st.accepted))
    st.accepted, st.n_par, st.chi2, st.model = cand.trial, st.n_par + k, c2, trial_model
    new.evidence["rms_drop_uT"] = rms_before - rms_uT(st.model.data, st.model.predict(st.accepted))
    ctx.tried.add(name)
    ctx.say(f"  accepted {name}: dBIC {dbic:.0f}, chi2/dof now {st.chi2 / ctx.dof(st.n_par):.2f}")
    return True


def forward_selection(ctx: Context, st: State, pool: list[type[Effect]]) -> None:
    """Rounds of screen, fit and test until χ²/dof reaches the target or no candidate passes."""
    for rnd in range(ctx.settings.max_effects):
        if rnd:
            # a faulty axis hides behind a poor prediction: look again with the model as fitted so far
            add_faults(ctx, st, st.model.predict(st.accepted), again=True)
        if st.chi2 / ctx.dof(st.n_par) <= ctx.settings.chi2_target:
            break
        pool = [c for c in pool if c.name not in ctx.tried]
        ctx.say(f"round {rnd + 1}: chi2/dof {st.chi2 / ctx.dof(st.n_par):.2f}, screening {len(pool)} candidates")
        scores = screen(ctx, st, pool)
        ctx.say("  screening dBIC: " + ", ".join(f"{s.term.name} {s.score:.3g}" for s in scores[:6]))
        progress = False
        for cand in scores[:3]:
            if cand.score < ctx.settings.bic_min:
                break
            if try_accept(ctx, st, cand):
                progress = True
                break
        if not progress:
            break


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


def _best_alternative(
    ctx: Context, st: State, swaps: tuple[tuple[tuple[str, ...], str], ...]
) -> Optional[_Alternative]:
    """The (cheap, costly) swap (empty cheap: a drop) that lowers BIC the most, or None."""
    best = None
    names_now = [e.name for e in st.accepted]
    for cheap, costly in swaps:
        if costly not in names_now or any(c in names_now for c in cheap):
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
        k_old = next(len(e.free) for e in st.accepted if e.name == costly)
        k_new = sum(len(t.free) for t in new)
        bic_new = c2 + k_new * ctx.ln_m
        if bic_new < st.chi2 + k_old * ctx.ln_m and (best is None or bic_new < best.bic):
            best = _Alternative(bic_new, c2, trial, cheap, costly, k_old, k_new, poses, jtj)
    return best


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


def simplify(ctx: Context, st: State) -> None:
    """Replace costly terms by cheaper equivalents and drop redundant ones (up to three passes)."""
    # backward elimination too: a term accepted early can become redundant once a later one is in
    # (sensor positions mimic part of the finite size, or a moment scale when the poses are free)
    drops = tuple(((), e.name) for e in st.accepted if e.free)
    for _pass in range(3):
        alt = _best_alternative(ctx, st, SIMPLER + drops)
        if alt is None:
            break
        _apply_alternative(ctx, st, alt)
