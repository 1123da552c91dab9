"""Forward simulation: what each sensor reads for given magnet poses."""

from __future__ import annotations

from typing import Any, Optional, Union

import numpy as np

from . import _core
from ._validate import poses_array
from .errors import MagrsError
from .rig import Rig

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


def simulate(
    rig: Rig,
    poses: np.ndarray,
    model: str = "dipole",
    *,
    noise: Union[bool, float] = False,
    seed: Optional[int] = None,
    rng: Optional[np.random.Generator] = None,
) -> np.ndarray:
    """Readings of the rig's sensors for each pose.

    Parameters
    ----------
    rig : Rig
        Sensor positions and the magnet (its moment sets the dipole strength).
    poses : array_like, shape (T, 6) or (6,)
        Magnet centre x, y, z (mm) and north-pole axis (normalised here).
    model : str
        Source model: ``"dipole"`` (the paper's eq. 1–6), ``"octupole"`` or
        ``"exact"`` (see :data:`MODELS`). A sensor inside the magnet body is
        an error.
    noise : bool or float
        ``False``: noise-free. ``True``: Gaussian noise of the rig's
        ``sensor.noise_uT`` per axis. A float: that sigma in uT.
    seed, rng : optional
        Random source for the noise.

    Returns
    -------
    ndarray, shape (T, N, 3)
        Field at each sensor, uT, in the array axes.
    """
    if not isinstance(rig, Rig):
        raise MagrsError(f"rig: expected a magrs.Rig, got {type(rig).__name__}")
    kw = source_kwargs(rig, model)
    p = poses_array("poses", poses)
    b = _core.field_batch(rig.sensor_positions, p, **kw)
    sigma = rig.sensor.noise_uT if noise is True else float(noise)
    if sigma < 0 or not np.isfinite(sigma):
        raise MagrsError(f"noise: sigma must be finite and >= 0, got {noise!r}")
    if sigma > 0:
        gen = rng if rng is not None else np.random.default_rng(seed)
        b = b + gen.normal(0.0, sigma, size=b.shape)
    return b
