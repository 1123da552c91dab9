"""Claims judged against the misfit that stays: a quasi-likelihood re-test.

Selection (:mod:`.select`) weighs every reading at its measured noise sigma.
When the selected model still leaves a significant misfit (an effect
outside the catalogue: a non-linear response, cross-talk, iron moving with
the magnet), the residual is hundreds of sigma, and a term that soaks up a
small part of it gains a chi-square far beyond its BIC penalty without
being the physics that was left out. Once the search has ended with
χ²/dof above :attr:`.select.Settings.dispersion_min`, every accepted term
with free parameters is tested again with the misfit taken as the noise
scale (quasi-likelihood, as QAIC does):

1. **The readings the model explains.** The sensors whose χ²/dof stays
   beyond the band of :func:`.outcome.unexplained` (1 + 5 √(2/dof), at
   least 1.5) hold the unexplained residual. When they are at most half the
   array their readings are left out of the re-test (weight
   :data:`LEFT_OUT_WEIGHT` of their own) and the selected model refitted on
   the rest: a term's gain there is part of a misfit no term explains, and
   the shared parameters are no longer pulled by it. φ = max(1, χ²/dof of
   that refit) is the dispersion left on the readings kept (all of them when
   the misfit is spread over more than half the array), fixed from here on.
2. **Backward elimination.** A term is kept as a claim while
   Δχ²/φ − k ln M > ``bic_min``, Δχ² the rise of the reweighted χ² when it
   is dropped and the rest refitted (estimated by one Gauss–Newton step,
   confirmed by a fit before a term is moved out); the weakest failing term
   is moved out first and the others judged again without it (two terms
   sharing one residual are not both moved out for each other).

The terms moved out stay in the calibrated model (model.json: they do lower
the misfit of the readings) but are not claimed: report.json lists them in
``not_claimed`` (``{"name", "params", "evidence", "reason"}``), not in
``effects``. Terms with nothing to fit (the magnet body), the discrete
ones (saturation, faulty axes) and turned sensors are not re-tested. With
χ²/dof ≤ ``dispersion_min`` nothing changes.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from ..errors import MagrsError
from ..physics.effects import FaultySensor, Saturation, SensorOrientation
from .model import Model, Term, copy_terms
from .outcome import concentrated_sensors
from .select import Context, State, _gn_solve

#: Why a term moved out by the re-test is not claimed (report.json ``not_claimed``).
NOT_CLAIMED = (
    "not claimed: may be absorbing the unexplained residual (its chi-square gain, scaled by the misfit that "
    "stays, does not pass: quasi-likelihood dBIC {qbic:.1f} with dispersion {phi:.3g}); kept in the calibrated model"
)

#: Terms the re-test leaves alone: discrete (located by their own tests) or turned sensors.
EXEMPT = (FaultySensor, Saturation, SensorOrientation)


#: Weight (relative) of the readings of the sensors left out of the re-test: small enough that their
#: misfit counts for nothing, not zero, so that per-sensor parameters there keep a defined fit.
LEFT_OUT_WEIGHT = 1e-3


def _tested(t: Term) -> bool:
    return bool(t.free) and t.effect.candidate and not issubclass(t.effect, EXEMPT)


def _drop_estimates(model: Model, terms: list[Term], claimed: set[str]) -> dict[str, float]:
    """Δχ² of dropping each claimed term of ``terms`` (the rest refit by one
    Gauss–Newton step from the fit of ``terms``) over ``model``'s data."""
    r, j = model.jacobian(terms)
    a = j.T @ j
    out, col = {}, 0
    c2 = float(r @ r)
    for i, t in enumerate(terms):
        k = len(t.free)
        cols = np.r_[0:col, col + k : j.shape[1]]
        col += k
        if t.name not in claimed:
            continue
        res = model.wres(terms[:i] + terms[i + 1 :]).ravel()
        if len(cols):
            jr = j[:, cols]
            res = res + jr @ _gn_solve(a[np.ix_(cols, cols)], jr.T @ res)
        out[t.name] = float(res @ res) - c2
    return out


def retest_claims(ctx: Context, st: State) -> list[dict[str, Any]]:
    """The accepted terms that do not pass the quasi-likelihood re-test (see
    the module docs), as report.json ``not_claimed`` entries, weakest first;
    empty when the selected model fits to ``dispersion_min``. ``st`` is not
    changed; every re-tested term gets ``quasi_delta_bic`` in its evidence,
    and the report's ``search`` the seconds the re-test took (``retest_seconds``)."""
    phi0 = st.chi2 / ctx.dof(st.n_par)
    claimed = {t.name for t in st.accepted if _tested(t)}
    if phi0 <= ctx.settings.dispersion_min or not claimed:
        return []
    t0 = time.perf_counter()
    out = _retest(ctx, st, phi0, claimed)
    ctx.search["retest_seconds"] = round(time.perf_counter() - t0, 3)
    return out


def _retest(ctx: Context, st: State, phi0: float, claimed: set[str]) -> list[dict[str, Any]]:
    """The re-test of the ``claimed`` terms of ``st`` (χ²/dof ``phi0``): readings kept, refit, elimination."""
    data = st.model.data
    out = concentrated_sensors(data, st.model.wres(st.accepted), st.n_par + ctx.n_nuis)
    if out.sum() > data.rig.n_sensors / 2:
        out[:] = False  # spread over the array: every reading, the misfit as the dispersion
    terms = copy_terms(st.accepted)
    rw, c2 = st.model, st.chi2
    if out.any():
        w = np.where(out[None, :, None], LEFT_OUT_WEIGHT * data.w, data.w)
        rw = Model(st.model.rig, st.model.nominal, dataclasses.replace(data, w=w), free_poses=st.model.free_poses)
        try:
            c2, _theta, _jtj, poses = rw.fit(terms)
        except MagrsError as err:
            ctx.say(f"  dispersion re-test not made: {err}")
            return []
        rw = rw.at_poses(poses)
    kept = int((data.w[:, ~out] > 0).sum())
    phi = max(1.0, c2 / max(kept - st.n_par - ctx.n_nuis, 1))
    left = [int(i) for i in np.flatnonzero(out)]
    ctx.say(f"  dispersion re-test: chi2/dof {phi0:.3g}; sensors {left} left out; dispersion {phi:.3g}")
    return _eliminate(ctx, st, rw, terms, c2, phi, claimed)


def _eliminate(
    ctx: Context, st: State, rw: Model, terms: list[Term], c2: float, phi: float, claimed: set[str]
) -> list[dict[str, Any]]:
    """Backward elimination of the claimed terms under dispersion ``phi`` (the module docs, step 2)."""
    out: list[dict[str, Any]] = []
    k_of = {t.name: len(t.free) for t in terms}
    passed: dict[str, float] = {}
    while claimed - set(passed):
        est = _drop_estimates(rw, terms, claimed - set(passed))
        qbic = {n: d / phi - k_of[n] * ctx.ln_m for n, d in est.items()}
        for n, q in qbic.items():
            if q >= 2.0 * ctx.settings.bic_min:
                passed[n] = q  # clearly needed by the estimate: no fit
        failing = sorted((q, n) for n, q in qbic.items() if n not in passed)
        if not failing:
            break
        name = failing[0][1]
        trial = [t for t in copy_terms(terms) if t.name != name]
        try:
            c2_without, _theta, _jtj, poses = rw.fit(trial)
        except MagrsError:
            passed[name] = failing[0][0]
            continue
        q = (c2_without - c2) / phi - k_of[name] * ctx.ln_m
        if q > ctx.settings.bic_min:
            passed[name] = q
            continue
        out.append(_entry(st, name, q, phi, c2_without - c2))
        ctx.say(f"  not claimed: {name} (quasi-likelihood dBIC {q:.1f}, dispersion {phi:.3g})")
        claimed.discard(name)
        terms, c2, rw = trial, c2_without, rw.at_poses(poses)
    for t in st.accepted:
        if t.name in passed:
            t.evidence["quasi_delta_bic"] = float(passed[t.name])
            t.evidence["dispersion"] = float(phi)
    return out


def _entry(st: State, name: str, qbic: float, phi: float, dchi2: float) -> dict[str, Any]:
    """A ``not_claimed`` entry: the term as fitted in the selected model, the re-test's figures."""
    t = next(t for t in st.accepted if t.name == name)
    params = t.effect.report({k: v for k, v in t.params.items() if not k.startswith("_")})
    evidence = dict(t.evidence, quasi_delta_bic=float(qbic), dispersion=float(phi), reweighted_delta_chi2=float(dchi2))
    return {"name": name, "params": params, "evidence": evidence, "reason": NOT_CLAIMED.format(qbic=qbic, phi=phi)}
