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

A claim must also be **material**: a term whose fitted size stays below
the floor of :data:`MATERIAL` (sensor gains within 0.1 % RMS of 1, below any
real sensor's sensitivity tolerance) is moved out whatever the misfit
(:func:`immaterial_claims`). With readings of thousands of uT and 50 repeats,
such a gain is many sigma "significant", yet it is no sensor that reads a
few per cent more or less: it takes up a small misfit that scales with the
field (a local object or an array pose the model holds slightly wrong, part
of an effect outside the catalogue), often left from a larger gain accepted
early that the later terms made small.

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
from typing import Any, Callable

import numpy as np

from ..errors import MagrsError
from ..physics.effects import FaultySensor, Saturation, SensorOrientation
from .data import Data
from .model import Model, Term, copy_terms
from .outcome import concentrated_sensors
from .select import Context, State, _gn_solve

#: Why a term moved out by the re-test is not claimed (report.json ``not_claimed``).
NOT_CLAIMED = (
    "not claimed: may be absorbing the unexplained residual (its chi-square gain, scaled by the misfit that "
    "stays, does not pass: quasi-likelihood dBIC {qbic:.1f} with dispersion {phi:.3g}); kept in the calibrated model"
)

#: Why an immaterial term is not claimed (report.json ``not_claimed``).
IMMATERIAL = (
    "not claimed: immaterial ({size}, below the floor {floor:g} of a real {name}); it takes up a small misfit "
    "that scales with the field; kept in the calibrated model"
)


def _gain_rms(params: dict[str, Any]) -> float:
    """RMS deviation of the per-axis gains from 1 (relative)."""
    return float(np.sqrt(np.mean((np.asarray(params["gain"], dtype=float) - 1.0) ** 2)))


#: The smallest fitted size of a claim (name -> (size of the fitted parameters, floor, what the size is)):
#: real sensor axes differ in sensitivity by 0.5-10 % (datasheet tolerances; the benchmarks draw 2-10 %).
MATERIAL: dict[str, tuple[Callable[[dict[str, Any]], float], float, str]] = {
    "sensor_gain": (_gain_rms, 1e-3, "RMS gain deviation"),
}

#: A sensor holds the misfit when its χ²/dof is this many times the median sensor's: the sensors left
#: out of the re-test when the misfit, beyond the noise band at more than half the array, sits at a few.
DOMINANT = 10.0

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
    z = st.model.wres(st.accepted)
    out = concentrated_sensors(data, z, st.n_par + ctx.n_nuis)
    if out.sum() > data.rig.n_sensors / 2:
        out = dominant_sensors(data, z)  # beyond the band everywhere: the few that hold most of it, if any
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


def dominant_sensors(data: Data, z: np.ndarray) -> np.ndarray:
    """The sensors (N,) bool whose χ²/dof is :data:`DOMINANT` times the median
    sensor's, when they are at most half the array (else none: the misfit is
    spread over it). ``z`` (G, N, 3): weighted residuals, noise sigmas.

    An effect outside the catalogue at two sensors of ten (a non-linear
    response) pulls the shared parameters until every sensor is beyond the
    noise band; the sensors that hold it still stand out by orders of magnitude.
    """
    dof_s = np.maximum((data.w > 0).sum(axis=(0, 2)), 1)
    chi_s = (z**2).sum(axis=(0, 2)) / dof_s
    top = chi_s > DOMINANT * max(float(np.median(chi_s)), 1.0)
    return top if top.sum() <= data.rig.n_sensors / 2 else np.zeros_like(top)


def immaterial_claims(st: State, already: set[str]) -> list[dict[str, Any]]:
    """The accepted terms (not in ``already``) whose fitted size stays below
    the floor of :data:`MATERIAL`, as report.json ``not_claimed`` entries."""
    out = []
    for t in st.accepted:
        if t.name in already or t.name not in MATERIAL:
            continue
        size_of, floor, what = MATERIAL[t.name]
        params = {k: v for k, v in t.params.items() if not k.startswith("_")}
        size = size_of(params)
        if size < floor:
            reason = IMMATERIAL.format(size=f"{what} {size:.3g}", floor=floor, name=t.name)
            out.append(
                {"name": t.name, "params": t.effect.report(params), "evidence": dict(t.evidence), "reason": reason}
            )
    return out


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
