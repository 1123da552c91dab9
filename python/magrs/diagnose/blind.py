"""Blind diagnosis: no reference poses.

Every configuration's pose is an unknown, fitted jointly with the effects'
parameters: the poses start from the nominal localiser (with a background),
candidate effects are screened with the poses profiled out of their Jacobian
(``model_jacobian(..., profile_poses=True)``), and each fit is a joint
Levenberg-Marquardt over parameters and poses whose steps eliminate the 5x5
pose blocks (Schur complement, ``_core.calibrate(..., fit_poses=True)``);
χ²/dof counts the 5 pose unknowns per configuration. Effects that only move
the magnet against the reference frame
(:attr:`~magrs.effects.Effect.needs_reference`: array pose, marker offset,
time lag) are what the poses absorb and are not tested; a magnetisation
tilted against a magnet body (its near field shows it) and the skews between
the sensors of a moving recording are (:func:`.select.blind_observable`);
the report's ``gauge`` says what the data cannot fix.
"""

from __future__ import annotations

import json
from typing import Callable, Optional

import numpy as np

from .. import _core
from ..io import Recording
from ..rig import Rig
from ..solve.localization import localize
from .data import group_means
from .model import Model, Term

BLIND_MAX_GROUPS = 1000
"""Configurations (or frames of a dynamic recording) a blind diagnosis uses at
most: every configuration adds 5 unknowns to each joint step."""

MODE = "blind (no reference poses: every configuration's pose fitted jointly with the effects)"

FRAME_GAUGE = (
    "without reference poses the array's placement in the world is not observable: poses come out in the "
    "array frame, and a frame effect (array pose, marker offset, magnetisation tilt) is absorbed by them"
)


def start_poses(rec: Recording, rig: Rig, nominal: str, say: Callable[[str], None]) -> Recording:
    """``rec`` with every frame's pose set to the nominal localiser's estimate
    for its configuration (fitted with a background)."""
    mean, _t, inv = group_means(rec)
    say("blind mode: starting poses from the nominal localiser")
    poses = localize(mean, rig, model=nominal, fit_background=True).pose
    return Recording(
        rig=rec.rig,
        t=rec.t,
        B=rec.B,
        pose=poses[inv],
        config=rec.config,
        background=rec.background,
        source=rec.source,
        description=rec.description,
    )


def _solve_poses(model: Model, terms: list[Term]) -> np.ndarray:
    d = model.data
    spec = json.dumps(model.spec(terms))
    return _core.localize_model(
        spec, np.nan_to_num(d.mean), d.w, d.poses, d.t, init_in_array_frame=False, orientations=d.orientations
    )["pose"]


def refine_nominal_poses(model: Model) -> Model:
    """The starting poses came with a per-configuration background: refine them
    for the nominal model alone, so that "before" is the nominal model at its
    best poses and no effect is credited for it."""
    refined = model.at_poses(_solve_poses(model, []))
    return refined if refined.chi2([]) < model.chi2([]) else model


def resolve_poses(model: Model, terms: list[Term], chi2: float) -> tuple[Optional[np.ndarray], float]:
    """Re-solve the poses for ``terms`` (a new source model moves them): the
    poses and chi2 when that lowers ``chi2``, else ``(None, chi2)``."""
    poses = _solve_poses(model, terms)
    moved = model.at_poses(poses).chi2(terms)
    return (poses, moved) if moved < chi2 else (None, chi2)


TILT_GAUGE = (
    "magnetization_tilt without reference poses: seen only through the magnet body's near field (the poses "
    "turn the moment onto the fitted axes); its axis is in the magnet frame of the fitted axes (the "
    "shortest-arc frame, FORMAT 1a)"
)
"""The note of a tilt fitted blind (:func:`.select.blind_observable`)."""

SKEW_GAUGE = (
    "sensor_time_skew without reference poses: only the differences between the sensors' skews are seen (a skew "
    "common to every sensor is a lag of the whole frame, which the poses absorb); its fit takes each frame's "
    "residual as depending on that frame's pose alone, so it is approximate"
)
"""The note of a time skew fitted blind."""

_BLIND_NOTES = {"magnetization_tilt": TILT_GAUGE, "sensor_time_skew": SKEW_GAUGE}


def gauge_notes(accepted: list[Term]) -> list[str]:
    """What blind data cannot fix: the frame, then each accepted term's note
    (:meth:`~magrs.effects.Effect.blind_note`; a tilt's, :data:`TILT_GAUGE`), each said once."""
    notes = [FRAME_GAUGE]
    for t in accepted:
        note = _BLIND_NOTES.get(t.name) or t.effect.blind_note(t.params)
        if note and note not in notes:
            notes.append(note)
    return notes
