import os
import shutil
import subprocess
import sys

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


def run_magrs(*args: str) -> subprocess.CompletedProcess:
    """The ``magrs`` command line in a subprocess (the installed script, else ``python -m magrs.cli``)."""
    exe = shutil.which("magrs")
    cmd = [exe, *args] if exe else [sys.executable, "-m", "magrs.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True)
