"""The model a diagnosis fits: the nominal source plus fitted catalogue terms,
evaluated and fitted by the Rust core over the reduced data."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np

from .. import _core
from ..physics.effects import Effect, model_spec
from ..physics.simulation import rig_magnets
from ..rig import Magnet, Rig
from .data import Data


@dataclass
class Term:
    """One catalogue effect in a fit: its class, its parameters in the fitting
    representation (:attr:`magrs.effects.Effect.fit`), its free parameters
    ``(JSON pointer suffix, step)`` and the evidence for it. Keys of
    ``params`` starting with ``_`` are bookkeeping (``_uncertainty``), never
    handed to the core."""

    effect: type[Effect]
    params: dict[str, Any]
    free: list[tuple[str, float]]
    evidence: dict[str, float] = field(default_factory=dict)
    sensors: list[int] = field(default_factory=list)

    @property
    def name(self) -> str:
        return self.effect.name

    def spec(self) -> dict[str, Any]:
        """``{"name", "params"}`` as the core takes it."""
        return {"name": self.name, "params": {k: v for k, v in self.params.items() if not k.startswith("_")}}

    def copy(self) -> Term:
        return Term(
            self.effect, json.loads(json.dumps(self.params)), list(self.free), dict(self.evidence), list(self.sensors)
        )


def new_term(effect: type[Effect], rig: Rig, nominal: str) -> Optional[Term]:
    """The effect at its starting parameters, or None when it is not a candidate here."""
    params = effect.start_params(rig, nominal)
    return None if params is None else Term(effect, params, effect.free(rig))


def copy_terms(terms: list[Term]) -> list[Term]:
    return [t.copy() for t in terms]


def source_spec(magnet: Magnet, nominal: str) -> dict[str, Any]:
    """The core's source spec of one magnet with the ``nominal`` source model."""
    return {
        "model": nominal,
        "shape": magnet.shape,
        "inner_radius_mm": float(magnet.inner_radius_mm if magnet.shape == "ring" else 0.0),
        "outer_radius_mm": float(magnet.outer_radius_mm),
        "length_mm": float(magnet.length_mm),
        "strength_uT_mm3": float(magnet.strength_uT_mm3),
    }


class Model:
    """The nominal source (``nominal``) plus terms, over ``data``. With
    ``free_poses`` (blind mode) every configuration's pose is an unknown too:
    fitted jointly and profiled out of screening Jacobians.

    With K > 1 magnets (``data.poses`` (G, K, 6)) the spec lists magnets
    1..K-1 in ``more_magnets`` (each its body, ``rig.magnets``), the core sums
    their fields before the sensor-side terms, and the poses go to the core
    as (G·K, 6), frame-major."""

    def __init__(self, rig: Rig, nominal: str, data: Data, free_poses: bool = False) -> None:
        self.rig = rig
        self.nominal = nominal
        self.data = data
        self.free_poses = free_poses

    def spec(self, terms: list[Term]) -> dict[str, Any]:
        """The forward-model spec (``ModelSpecDict``) of the source plus ``terms``."""
        d = model_spec(self.rig, self.nominal, [])
        k = self.data.n_magnets
        if k > 1:
            mags = rig_magnets(self.rig, k)
            d["source"] = source_spec(mags[0], self.nominal)
            d["more_magnets"] = [source_spec(m, self.nominal) for m in mags[1:]]
        d["effects"] = [t.spec() for t in terms]
        return d

    @property
    def core_poses(self) -> np.ndarray:
        """The poses as the core takes them: (G, 6), or (G·K, 6) frame-major for K magnets."""
        p = self.data.poses
        return p if p.ndim == 2 else np.ascontiguousarray(p.reshape(-1, 6))

    def paths(self, terms: list[Term], only: Optional[int] = None) -> tuple[list[str], list[float]]:
        """JSON pointers and steps of the free parameters (of term ``only``, or all)."""
        p, s = [], []
        for k, e in enumerate(terms):
            if only is not None and k != only:
                continue
            for sub, step in e.free:
                p.append(f"/effects/{k}/params/{sub}")
                s.append(step)
        return p, s

    def _args(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        d = self.data
        return self.core_poses, d.t, np.nan_to_num(d.mean), d.w

    def predict(self, terms: list[Term]) -> np.ndarray:
        """Predicted readings (G, N, 3), uT."""
        return _core.simulate_model(
            json.dumps(self.spec(terms)), self.core_poses, self.data.t, orientations=self.data.orientations
        )

    def wres(self, terms: list[Term]) -> np.ndarray:
        """Weighted residuals (G, N, 3), noise sigmas (0 where masked)."""
        pred = self.predict(terms)
        return np.where(self.data.w > 0, (pred - np.nan_to_num(self.data.mean)) * self.data.w, 0.0)

    def chi2(self, terms: list[Term]) -> float:
        r = self.wres(terms)
        return float(np.sum(r * r))

    def jacobian(self, terms: list[Term], only: Optional[int] = None) -> tuple[np.ndarray, np.ndarray]:
        """Weighted residuals (M,) and Jacobian (M, k); in blind mode with the poses profiled out."""
        paths, steps = self.paths(terms, only)
        return _core.model_jacobian(
            json.dumps(self.spec(terms)),
            paths,
            steps,
            *self._args(),
            profile_poses=self.free_poses,
            orientations=self.data.orientations,
        )

    def fit(
        self, terms: list[Term], max_iterations: int = 30
    ) -> tuple[float, np.ndarray, np.ndarray, Optional[np.ndarray]]:
        """Joint fit of all free parameters (and, in blind mode, of every
        configuration's pose); updates ``terms`` in place. Returns chi2, the
        parameter vector, the information matrix (JᵀJ, or its Schur complement
        in blind mode) and the fitted poses (None unless blind)."""
        paths, steps = self.paths(terms)
        if not paths:
            return self.chi2(terms), np.zeros(0), np.zeros((0, 0)), None
        out = _core.calibrate(
            json.dumps(self.spec(terms)),
            paths,
            steps,
            *self._args(),
            max_iterations=max_iterations,
            fit_poses=self.free_poses,
            orientations=self.data.orientations,
        )
        theta = np.asarray(out["theta"])
        set_params(terms, paths, theta)
        return float(out["chi2"]), theta, np.asarray(out["jtj"]), out.get("poses")

    def at_poses(self, poses: Optional[np.ndarray]) -> Model:
        """The same model over the same data at other poses (None: unchanged)."""
        if poses is None:
            return self
        return Model(self.rig, self.nominal, dataclasses.replace(self.data, poses=np.asarray(poses)), self.free_poses)


def param_at(params: dict[str, Any], path: str) -> float:
    """The value of ``params`` at a model pointer ``/effects/k/params/...``."""
    node: Any = params
    for key in path.strip("/").split("/")[3:]:
        node = node[int(key)] if isinstance(node, list) else node[key]
    return float(node)


def set_params(terms: list[Term], paths: list[str], theta: np.ndarray) -> None:
    for p, x in zip(paths, theta):
        parts = p.strip("/").split("/")
        node: Any = terms[int(parts[1])].params
        keys = parts[3:]
        for key in keys[:-1]:
            node = node[int(key)] if isinstance(node, list) else node[key]
        last = keys[-1]
        if isinstance(node, list):
            node[int(last)] = float(x)
        else:
            node[last] = float(x)


def set_uncertainties(terms: list[Term], jtj: np.ndarray) -> None:
    """1-sigma uncertainties of every free parameter from the information
    matrix of a joint fit (pseudo-inverse: confounded directions come out large)."""
    k = sum(len(e.free) for e in terms)
    sd = np.full(k, np.nan)
    if jtj.shape == (k, k) and k:
        try:
            sd = np.sqrt(np.clip(np.diag(np.linalg.pinv(jtj)), 0, None))
        except np.linalg.LinAlgError:
            pass
    i = 0
    for e in terms:
        if e.free:
            e.params["_uncertainty"] = sd[i : i + len(e.free)].tolist()
            i += len(e.free)
