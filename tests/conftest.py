import os

import numpy as np
import pytest
from hypothesis import HealthCheck, settings

import magrs

settings.register_profile(
    "magrs",
    deadline=None,
    max_examples=int(os.environ.get("MAGRS_HYPOTHESIS_EXAMPLES", "60")),
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("magrs")


@pytest.fixture
def rig() -> magrs.Rig:
    return magrs.Rig.default()


def random_poses(n: int, seed: int, rig: magrs.Rig) -> np.ndarray:
    """Uniform positions over the rig's workspace, isotropic axes."""
    rng = np.random.default_rng(seed)
    lo, hi = rig.workspace.as_array()
    pos = rng.uniform(lo, hi, size=(n, 3))
    ax = rng.normal(size=(n, 3))
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    return np.hstack([pos, ax])
