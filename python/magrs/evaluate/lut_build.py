"""The lookup table of a trained PIRNet (``magrs build-lut``, the demo, the benchmarks)."""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from ..solve.lut import LookupTable, build_lut


def build_lut_for(
    model: Any, *, step_mm: float = 20.0, n_orientations: int = 144, progress: bool = False
) -> LookupTable:
    """The pose-correction table of a PIRNet.

    Parameters
    ----------
    model : PIRNet
        Dipole base: the table is built from the PIRNet-corrected dipole
        fields, localised by the dipole LM, and stores the model's background.
        Calibrated base: from the (calibrated + ΔB) raw fields at t = 0,
        localised by the calibrated-model LM started at the true node pose
        (reference frame); the table (``base_model`` set) corrects that LM's
        estimates.
    step_mm : float
        Grid step of the node positions, mm (the paper: 20).
    n_orientations : int
        Orientation slots (Fibonacci sphere; the paper: 144).
    progress : bool
        A progress bar on stderr.

    Returns
    -------
    LookupTable
    """
    if model.base is None:
        return build_lut(
            model.corrected_field,
            model.rig,
            step_mm=step_mm,
            n_orientations=n_orientations,
            model="PIRNet-corrected dipole",
            background_uT=model.background_uT,
            progress=progress,
        )
    base = model.base

    def localizer(b: np.ndarray, init: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        out = base.localize(b, init, init_in_array_frame=False)
        return np.asarray(out["pose"]), np.asarray(out["converged"], dtype=bool)

    return build_lut(
        model.corrected_field,
        model.rig,
        step_mm=step_mm,
        n_orientations=n_orientations,
        model="PIRNet-corrected calibrated physics",
        progress=progress,
        localizer=localizer,
        base_model=json.dumps(base.doc),
    )
