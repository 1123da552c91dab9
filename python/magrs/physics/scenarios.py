"""Concealed-effect scenarios for proving the diagnosis (tests and the
benchmark): a measured-like recording holding effects the diagnosis is not
told about, and a truth to score it against.

The hard cases come in a fixed cycle over the seed (``seed % 10``):
0 the exact ring and nothing else (only finite size is missing); 1 several
catalogue effects at once; 2 a saturated near field (clipping below the
nominal range); 3 one faulty sensor axis; 4 and 6 an effect outside the
catalogue (4 a cubic non-linearity of two sensors, 6 cross-talk between two
neighbouring sensors), which must come out as ``unexplained`` at the right
sensors; 5 a steel screw near the array (outside the catalogue in earlier
releases, now its ``local_iron``; ``induced_dipole`` of :func:`apply_outside`
is the same physics by an independent formula); 7-9 a random set of 1-4
catalogue effects. An outside effect acts on the field before noise,
quantisation and clipping.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

from ..rig import Rig
from . import effects as fx
from .datasets import MeasuredLike, measured_like
from .simulation import simulate

OUTSIDE = ("sensor_nonlinearity", "induced_dipole", "crosstalk")
"""Effects outside the catalogue, used to test honest leftovers."""


@dataclass
class Scenario:
    seed: int
    kind: str
    effects: list[fx.Effect]
    outside: Optional[dict[str, Any]]
    data: MeasuredLike

    @property
    def truth_names(self) -> set[str]:
        """Catalogue names the recording holds (finite size always: the exact
        ring; saturation when readings are clipped)."""
        names = {e.name for e in self.effects} | {"finite_magnet_size"}
        rec = self.data.recording
        if np.nanmax(np.abs(rec.B)) >= rec.rig.sensor.range_uT - 1e-9:
            names.add("saturation")
        return names


def _outside(kind: str, rig: Rig, rng: np.random.Generator) -> dict[str, Any]:
    pos = rig.sensor_positions
    if kind == "sensor_nonlinearity":
        s = sorted(rng.choice(rig.n_sensors, 2, replace=False).tolist())
        return {"kind": kind, "sensors": s, "coeff": 0.06, "b_ref_uT": 1000.0}
    if kind == "induced_dipole":
        i = int(rng.integers(0, rig.n_sensors))
        centre = pos[i] + np.array([rng.uniform(-8, 8), rng.uniform(-8, 8), rng.uniform(12, 18)])
        near = np.flatnonzero(np.linalg.norm(pos - centre, axis=1) < 45.0).tolist()
        return {"kind": kind, "centre_mm": centre.tolist(), "radius_mm": 6.0, "sensors": near}
    if kind == "crosstalk":
        i = int(rng.integers(0, rig.n_sensors))
        d = np.linalg.norm(pos - pos[i], axis=1)
        d[i] = np.inf
        j = int(np.argmin(d))
        return {"kind": kind, "sensors": [i], "from_sensor": j, "fraction": 0.04}
    raise ValueError(kind)


def _screw(rig: Rig, rng: np.random.Generator) -> fx.LocalIron:
    """A steel screw (a highly permeable sphere of radius 6 mm: chi V = 4 pi a^3) 12-18 mm above a sensor."""
    o = _outside("induced_dipole", rig, rng)
    return fx.LocalIron(o["centre_mm"], 4.0 * np.pi * o["radius_mm"] ** 3)


def apply_outside(o: dict[str, Any], rig: Rig, poses: np.ndarray, clean: np.ndarray) -> np.ndarray:
    """The extra readings (T, N, 3) an outside-catalogue effect adds."""
    extra = np.zeros_like(clean)
    if o["kind"] == "sensor_nonlinearity":
        for s in o["sensors"]:
            b = clean[:, s]
            extra[:, s] = o["coeff"] * b**3 / o["b_ref_uT"] ** 2
    elif o["kind"] == "induced_dipole":
        c = np.asarray(o["centre_mm"])
        # the screw magnetised by the magnet's field at its centre: a highly
        # permeable sphere of radius a carries the dipole k = a^3 B0
        probe = Rig(sensor_positions=c[None], magnet=rig.magnet)
        b0 = simulate(probe, poses, model="exact")[:, 0]  # (T, 3)
        k = o["radius_mm"] ** 3 * np.linalg.norm(b0, axis=1)
        u = b0 / np.linalg.norm(b0, axis=1, keepdims=True)
        r = rig.sensor_positions[None] - c[None, None]
        rn = np.linalg.norm(r, axis=2, keepdims=True)
        ur = np.sum(u[:, None] * r, axis=2, keepdims=True)
        extra = k[:, None, None] * (3 * ur * r / rn**5 - u[:, None] / rn**3)
    elif o["kind"] == "crosstalk":
        for s in o["sensors"]:
            extra[:, s] = o["fraction"] * clean[:, o["from_sensor"]]
    return extra


def make_scenario(seed: int, rig: Optional[Rig] = None, *, n_configs: int = 288, repeats: int = 50) -> Scenario:
    """The scenario of ``seed`` (see the module docs for the cycle of kinds)."""
    rig = rig or Rig.default()
    rng = np.random.default_rng(10_000 + seed)
    kind_id = seed % 10
    outside = None
    if kind_id == 0:
        kind, effects = "exact ring only", []
    elif kind_id == 1:
        kind, effects = "several effects", fx.random_effects(rig, rng, n_effects=int(rng.integers(3, 5)))
    elif kind_id == 2:
        kind = "saturated near field"
        effects = [fx.Saturation(float(rng.uniform(300, 500)))] + fx.random_effects(rig, rng, n_effects=1)
    elif kind_id == 3:
        kind = "faulty sensor axis"
        effects = [fx.draw_effect("faulty_sensor", rig, rng)]
        if rng.random() < 0.5:
            effects += fx.random_effects(
                rig, rng, n_effects=1, names=["background_field", "sensor_offset", "moment_scale"]
            )
    elif kind_id == 5:
        # a steel screw near the array: outside the catalogue until FORMAT section 3 took in local_iron
        kind = "a steel screw near the array (local_iron)"
        effects = fx.random_effects(rig, rng, n_effects=1, names=["background_field", "moment_scale", "sensor_gain"])
        effects.append(_screw(rig, rng))
    elif kind_id in (4, 6):
        okind = OUTSIDE[kind_id - 4]
        kind = f"outside the catalogue: {okind}"
        effects = fx.random_effects(rig, rng, n_effects=1, names=["background_field", "moment_scale", "sensor_gain"])
        outside = _outside(okind, rig, rng)
    else:
        kind, effects = "random catalogue effects", fx.random_effects(rig, rng)
    # a faulty sensor drawn at random may land on a clipped sensor; keep scenarios well posed
    data = measured_like(rig, effects, seed=seed, n_configs=n_configs, repeats=repeats)
    if outside is not None:
        for rec in (data.recording, data.test):
            assert rec.pose is not None  # measured_like always writes reference poses
            # the outside effect acts on the field the sensor sees, before noise, quantisation and the rail
            clean = simulate(rig, rec.pose, model="exact", effects=effects, t=rec.t)
            b = clean + apply_outside(outside, rig, rec.pose, clean)
            b = b + rng.normal(0.0, 1.0, b.shape) * rig.noise_uT_axes
            lsb, r = rig.sensor.lsb_uT, rig.sensor.range_uT
            rec.B = np.clip(np.round(b / lsb) * lsb, -r, r)
        data.truth["outside"] = outside
    return Scenario(seed, kind, effects, outside, data)


#: Effects that only move the magnet against the reference frame
#: (:attr:`magrs.effects.Effect.needs_reference`): without reference poses
#: (blind mode) the fitted poses absorb them exactly, so they leave no trace in
#: the readings and are not part of a blind truth.
BLIND_UNIDENTIFIABLE = frozenset(name for name, c in fx.CATALOGUE.items() if c.needs_reference)


def _partner_in(pairs: list[set[str]], name: str, pool: set[str]) -> bool:
    """Whether ``name`` is reported confounded with an effect of ``pool``."""
    return any(name in p and (p - {name}) & pool for p in pairs)


def score(sc: Scenario, report: dict[str, Any], *, blind: bool = False) -> dict[str, Any]:
    """Precision/recall ingredients of a diagnosis report against the truth.

    A claimed effect is a true positive when the recording holds it, or when
    it is reported confounded with a held effect that was not itself
    claimed; a held effect is found when claimed or reported through such a
    confounded partner. Outside-catalogue scenarios also need ``unexplained``
    to be significant at (at least one of) the right sensors. With ``blind``
    the effects in :data:`BLIND_UNIDENTIFIABLE` are left out of the truth.
    """
    truth = sc.truth_names - (BLIND_UNIDENTIFIABLE if blind else frozenset())
    claimed = {e["name"] for e in report["effects"]}
    pairs = [set(p) for p in report.get("confounded", [])]
    tp = {c for c in claimed if c in truth or _partner_in(pairs, c, truth - claimed)}
    fp = claimed - tp
    found = {t for t in truth if t in claimed or _partner_in(pairs, t, claimed - truth)}
    fn = truth - found
    out: dict[str, Any] = {"tp": len(tp), "fp": len(fp), "fn": len(fn), "fp_names": sorted(fp), "fn_names": sorted(fn)}
    if sc.outside is not None:
        un = report["unexplained"]
        want = set(sc.outside["sensors"])
        out["unexplained_ok"] = bool(un["significant"]) and bool(want & set(un["sensors"]))
    else:
        out["unexplained_ok"] = not report["unexplained"]["significant"]
    return out


def param_errors(sc: Scenario, report: dict[str, Any]) -> dict[str, float]:
    """Errors of the fitted parameters of effects found, in the units of their
    names (:meth:`magrs.effects.Effect.param_errors`)."""
    fitted = {e["name"]: e["params"] for e in report["effects"]}
    errs: dict[str, float] = {}
    for e in sc.effects:
        f = fitted.get(e.name)
        if f is not None:
            errs.update(type(e).param_errors(f, e.params()))
    return errs
