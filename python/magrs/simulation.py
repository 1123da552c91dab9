"""Forward simulation: what each sensor reads for given magnet poses."""

from __future__ import annotations

from typing import Optional, Union

import numpy as np

from . import _core
from ._validate import poses_array
from .errors import MagrsError
from .rig import Rig

MODELS = ("dipole",)
"""Source models available to :func:`simulate` and :func:`magrs.localize`."""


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
        Source model; ``"dipole"`` (the paper's eq. 1–6).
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
    if model not in MODELS:
        raise MagrsError(f"model: unknown model {model!r} (available: {', '.join(MODELS)})")
    p = poses_array("poses", poses)
    b = _core.dipole_field_batch(rig.sensor_positions, p, strength=rig.magnet.strength_uT_mm3)
    sigma = rig.sensor.noise_uT if noise is True else float(noise)
    if sigma < 0 or not np.isfinite(sigma):
        raise MagrsError(f"noise: sigma must be finite and >= 0, got {noise!r}")
    if sigma > 0:
        gen = rng if rng is not None else np.random.default_rng(seed)
        b = b + gen.normal(0.0, sigma, size=b.shape)
    return b
