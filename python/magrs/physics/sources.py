"""The nominal source models of the rig's magnet, as the Rust core takes them."""

from __future__ import annotations

from typing import Any

from ..errors import MagrsError
from ..rig import Rig

MODELS = ("dipole", "octupole", "exact")
"""Source models available to :func:`simulate` and :func:`magrs.localize`:

* ``"dipole"``: the point dipole of the paper (eq. 1-6), strength from the magnet;
* ``"octupole"``: dipole plus the octupole fixed by the ring/cylinder geometry,
  ``q = [L² − 3(a1² + a2²)]/4`` (a cheap near-field model, no free parameter);
* ``"exact"``: the exact field of the rig's magnet body (ring or cylinder:
  Derby & Olbert / Caciagli closed forms; sphere: exactly a dipole outside).
"""


def source_kwargs(rig: Rig, model: str) -> dict[str, Any]:
    """Keyword arguments describing the rig's magnet for the core's field
    and localisation functions."""
    if model not in MODELS:
        raise MagrsError(f"model: unknown model {model!r} (available: {', '.join(MODELS)})")
    m = rig.magnet
    return {
        "strength": m.strength_uT_mm3,
        "model": model,
        "shape": m.shape,
        "inner_radius_mm": float(m.inner_radius_mm if m.shape == "ring" else 0.0),
        "outer_radius_mm": float(m.outer_radius_mm),
        "length_mm": float(m.length_mm),
    }
