"""The data a diagnosis fits: a recording reduced to per-configuration means,
with the measured noise floor as weights.

Repeats are averaged per configuration (sufficient for a static model with
Gaussian noise); a configuration mean has sigma ``σ/√n``. Clipped readings
(at ``±range_uT``, or at a lower common clip level found in the data) and
missing ones are left out (weight 0) and counted.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..errors import MagrsError
from ..io import Recording
from ..rig import Rig


@dataclass
class Data:
    """Configuration means and their weights (G configurations, N sensors)."""

    rig: Rig
    poses: np.ndarray  # (G, 6) reference pose per configuration, mm and unit axis
    t: np.ndarray  # (G,) mean time, s
    mean: np.ndarray  # (G, N, 3) configuration means, uT (NaN where masked)
    w: np.ndarray  # (G, N, 3) weights sqrt(n)/sigma, 1/uT, 0 where masked
    sigma: np.ndarray  # (N, 3) noise floor per reading, uT
    n_rep: np.ndarray  # (G,) frames per configuration
    noise_source: str
    clip_uT: Optional[float]
    n_clipped: int
    group_of_frame: np.ndarray  # (T,) configuration index of each frame
    dynamic: bool
    time_span_s: float

    def subset(self, idx: np.ndarray) -> Data:
        """The configurations ``idx`` (every per-frame item unchanged)."""
        return dataclasses.replace(
            self, poses=self.poses[idx], t=self.t[idx], mean=self.mean[idx], w=self.w[idx], n_rep=self.n_rep[idx]
        )

    @property
    def n_residuals(self) -> int:
        """Readings with a weight (the residuals of a fit)."""
        return int((self.w > 0).sum())


@dataclass
class _ConfigStats:
    """Per-configuration sums of the valid readings, (G, N, 3) each."""

    count: np.ndarray
    mean: np.ndarray
    var: np.ndarray
    any_clipped: np.ndarray
    n_frames: np.ndarray  # (G,)


def clip_level(b: np.ndarray, rig: Rig) -> tuple[Optional[float], np.ndarray]:
    """The clip level of the readings ``b`` (T, N, 3), uT, and the mask of clipped readings."""
    finite = np.isfinite(b)
    ab = np.where(finite, np.abs(b), 0.0)
    rng = rig.sensor.range_uT
    top = float(ab.max()) if ab.size else 0.0
    tol = max(rig.sensor.lsb_uT, 1e-9) * 0.51
    level = None
    if top >= rng * (1 - 1e-9):
        level = rng
    elif top > 0:
        at_top = ab >= top - tol
        if at_top.sum() >= 10:  # many readings pinned at one level: a clip
            level = top
    if level is None:
        return None, np.zeros(b.shape, dtype=bool)
    return level, ab >= level - tol


def _config_stats(b: np.ndarray, valid: np.ndarray, clipped: np.ndarray, inv: np.ndarray, g: int) -> _ConfigStats:
    shape = (g,) + b.shape[1:]
    bz = np.where(valid, b, 0.0)
    cnt, s1, s2 = np.zeros(shape), np.zeros(shape), np.zeros(shape)
    np.add.at(cnt, inv, valid.astype(float))
    np.add.at(s1, inv, bz)
    np.add.at(s2, inv, bz * bz)
    any_clipped = np.zeros(shape, dtype=bool)
    np.logical_or.at(any_clipped, inv, clipped)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = s1 / cnt
        var = (s2 - cnt * mean**2) / (cnt - 1)
    return _ConfigStats(cnt, mean, var, any_clipped, np.bincount(inv, minlength=g))


def noise_floor(rec: Recording, rig: Rig, stats: _ConfigStats) -> tuple[np.ndarray, str]:
    """Noise sigma per sensor and axis (N, 3), uT, and where it came from.

    The pooled standard deviation of the repeats of each static
    configuration, else of the background block, else the rig's nominal
    noise (flagged as assumed); never below the quantisation noise.
    """
    cnt, var = stats.count, stats.var
    pooled_ok = (cnt >= 2) & ~stats.any_clipped
    if pooled_ok.sum(axis=0).min() >= 3:
        dof = np.where(pooled_ok, cnt - 1, 0).sum(axis=0)
        sigma = np.sqrt(np.where(pooled_ok, var * (cnt - 1), 0).sum(axis=0) / np.maximum(dof, 1))
        source = "repeats of static configurations"
    elif rec.background is not None and len(rec.background) >= 3:
        sigma = np.nanstd(rec.background, axis=0, ddof=1)
        source = "background block"
    else:
        sigma = np.full((rig.n_sensors, 3), rig.sensor.noise_uT)
        source = "assumed (the rig's nominal noise)"
    floor = max(rig.sensor.lsb_uT / math.sqrt(12.0), 1e-6)
    return np.where(np.isfinite(sigma), np.maximum(sigma, floor), rig.sensor.noise_uT), source


def prepare(rec: Recording, rig: Rig, max_groups: int) -> Data:
    """Reduce ``rec`` to configuration means (at most ``max_groups``, evenly
    spread, in time order) weighted by the noise floor."""
    b = rec.B
    if rec.pose is None:
        raise MagrsError("diagnose: the recording has no reference poses (/frames/pose); use blind=True")
    known = ~np.any(np.isnan(rec.pose), axis=1)
    clip, clipped = clip_level(b, rig)
    ids = rec.config if rec.config is not None else np.arange(len(b))
    _, inv = np.unique(ids, return_inverse=True)
    g = int(inv.max()) + 1 if len(inv) else 0
    valid = np.isfinite(b) & ~clipped & known[:, None, None]
    st = _config_stats(b, valid, clipped, inv, g)
    sigma, source = noise_floor(rec, rig, st)
    ok = (st.count > 0) & ~st.any_clipped
    w = np.where(ok, np.sqrt(st.count) / sigma[None], 0.0)
    mean = np.where(ok, st.mean, np.nan)
    first = np.zeros(g, dtype=int)
    first[inv[::-1]] = np.arange(len(inv))[::-1]
    tg = np.bincount(inv, weights=rec.t, minlength=g) / np.maximum(st.n_frames, 1)
    keep = np.flatnonzero(known[first])
    if len(keep) > max_groups:
        keep = keep[np.linspace(0, len(keep) - 1, max_groups).astype(int)]
    order = keep[np.argsort(tg[keep], kind="stable")]
    step = np.linalg.norm(np.diff(rec.pose[known][:, :3], axis=0), axis=1) if known.sum() > 1 else np.zeros(1)
    return Data(
        rig=rig,
        poses=rec.pose[first][order],
        t=tg[order],
        mean=mean[order],
        w=w[order],
        sigma=sigma,
        n_rep=st.n_frames[order],
        noise_source=source,
        clip_uT=clip,
        n_clipped=int(clipped.sum()),
        group_of_frame=inv,
        dynamic=rec.config is None and float(np.median(step)) > 1e-3,
        time_span_s=float(rec.t.max() - rec.t.min()) if len(rec.t) else 0.0,
    )


def group_means(rec: Recording) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-configuration mean readings (G, N, 3), mean times (G,) and the configuration of each frame (T,)."""
    ids = rec.config if rec.config is not None else np.arange(rec.n_frames)
    _, inv = np.unique(ids, return_inverse=True)
    g = int(inv.max()) + 1
    ok = np.isfinite(rec.B)
    s = np.zeros((g,) + rec.B.shape[1:])
    c = np.zeros_like(s)
    np.add.at(s, inv, np.where(ok, rec.B, 0.0))
    np.add.at(c, inv, ok.astype(float))
    with np.errstate(invalid="ignore"):
        mean = s / c
    t = np.bincount(inv, weights=rec.t, minlength=g) / np.bincount(inv, minlength=g)
    return mean, t, inv
