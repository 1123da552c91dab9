"""magrs: track a permanent magnet with a magnetometer array.

A Rust core (``magrs._core``: dipole field, hand-written Levenberg–Marquardt,
multi-start and tracking, batches in parallel) behind a typed Python API::

    import magrs
    rig = magrs.Rig.default()                      # the seed paper's 5x5 rig
    B = magrs.simulate(rig, poses, noise=True)     # (T, 25, 3) uT
    res = magrs.localize(B, rig, track=True)       # res.pose (T, 6), res.covariance ...

Units: mm, uT, s. Poses are (T, 6): centre x, y, z in mm and the unit axis of
the north pole. Every bad-input error is a :class:`MagrsError` (a ``ValueError``).
"""

from __future__ import annotations

import sys

from . import diagnose
from ._core import __version__
from .errors import FormatError, MagrsError
from .io import (
    PoseEstimates,
    Recording,
    RecordingWriter,
    read_poses,
    read_recording,
    write_poses,
    write_recording,
)
from .physics import datasets, effects, scenarios
from .physics.model import CalibratedModel
from .physics.simulation import MODELS, simulate
from .pipeline import StepResult, Tracker
from .rig import Magnet, Rig, SensorModel, Workspace
from .solve.localization import TERMINATIONS, Localization, localize, pose_errors

__all__ = [
    "MODELS",
    "TERMINATIONS",
    "CalibratedModel",
    "FormatError",
    "Localization",
    "Magnet",
    "MagrsError",
    "PoseEstimates",
    "Recording",
    "RecordingWriter",
    "Rig",
    "SensorModel",
    "StepResult",
    "Tracker",
    "Workspace",
    "__version__",
    "datasets",
    "diagnose",
    "effects",
    "localize",
    "pose_errors",
    "read_poses",
    "read_recording",
    "simulate",
    "write_poses",
    "write_recording",
]

# The documented module paths of earlier releases keep working (`import magrs.effects`).
for _name, _mod in (("effects", effects), ("datasets", datasets), ("scenarios", scenarios)):
    sys.modules.setdefault(f"magrs.{_name}", _mod)
