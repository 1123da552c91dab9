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
    poses: np.ndarray  # (G, 6) reference pose per configuration, mm and unit axis; (G, K, 6) for K > 1 magnets
    t: np.ndarray  # (G,) mean time, s
    mean: np.ndarray  # (G, N, 3) configuration means, uT (NaN where masked)
    w: np.ndarray  # (G, N, 3) weights sqrt(n)/sigma, 1/uT, 0 where masked
    ss_within: np.ndarray  # (G, N, 3) sum of squared deviations of the readings from their mean, uT^2
    sigma: np.ndarray  # (N, 3) noise floor per reading, uT
    n_rep: np.ndarray  # (G,) frames per configuration
    noise_source: str
    clip_uT: Optional[float]
    n_clipped: int
    clipped_per_sensor: np.ndarray  # (N,) clipped readings of each sensor
    group_of_frame: np.ndarray  # (T,) configuration index of each frame
    dynamic: bool
    time_span_s: float
    #: (G, 4) reference orientation of the magnet body per configuration (FORMAT 1a
    #: ``/frames/orientation``: the magnet frame of marker_offset and magnetization_tilt),
    #: NaN rows where unknown; None: the shortest-arc frame of the axis everywhere.
    orientations: Optional[np.ndarray] = None
    #: (G,) the recording's configuration index of each configuration here (the
    #: values of ``group_of_frame``; kept configurations are a subset of the
    #: recording's, reordered by time). None: ``arange(G)``.
    group_ids: Optional[np.ndarray] = None
    #: True when the clipped readings are those at their own axis's rail
    #: (``rig.range_uT_axes``, which may differ per axis and sensor); then
    #: ``clip_uT`` is only the lowest rail reached, not a level of every axis.
    clip_at_rails: bool = False

    def subset(self, idx: np.ndarray) -> Data:
        """The configurations ``idx`` (every per-frame item unchanged)."""
        return dataclasses.replace(
            self,
            orientations=None if self.orientations is None else self.orientations[idx],
            group_ids=self.ids()[idx],
            poses=self.poses[idx],
            t=self.t[idx],
            mean=self.mean[idx],
            w=self.w[idx],
            ss_within=self.ss_within[idx],
            n_rep=self.n_rep[idx],
        )

    def ids(self) -> np.ndarray:
        """(G,) the recording's configuration index (``group_of_frame`` value) of each configuration."""
        return np.arange(len(self.poses)) if self.group_ids is None else self.group_ids

    @property
    def n_magnets(self) -> int:
        """Magnets K present at once (``poses`` is (G, K, 6) when K > 1)."""
        return 1 if self.poses.ndim == 2 else int(self.poses.shape[1])

    def nearest_magnet_view(self) -> Data:
        """The data with one pose per configuration, (G, 6): with K > 1
        magnets the lowest one (nearest the array, whose field dominates), for
        the bands and regions of the report that speak of one magnet."""
        if self.poses.ndim == 2:
            return self
        j = np.argmin(self.poses[:, :, 2], axis=1)
        return dataclasses.replace(self, poses=self.poses[np.arange(len(self.poses)), j])

    @property
    def n_residuals(self) -> int:
        """Readings with a weight (the residuals of a fit)."""
        return int((self.w > 0).sum())

    def count(self) -> np.ndarray:
        """Readings behind each configuration mean (G, N, 3), 0 where masked."""
        return np.where(self.w > 0, (self.w * self.sigma[None]) ** 2, 0.0)

    def rms_per_reading_uT(self, pred: np.ndarray) -> float:
        """RMS of ``reading - pred`` over every single weighted reading, uT
        (``pred`` (G, N, 3) the model per configuration): the spread of the
        repeats about their mean included, unlike :func:`.select.rms_uT` of the
        configuration means."""
        ok = self.w > 0
        n = self.count()
        d = np.where(ok, pred - np.nan_to_num(self.mean), 0.0)
        ss = float(np.sum(n * d * d) + np.sum(np.where(ok, self.ss_within, 0.0)))
        return float(np.sqrt(ss / max(float(n.sum()), 1.0)))


@dataclass
class _ConfigStats:
    """Per-configuration sums of the valid readings, (G, N, 3) each."""

    count: np.ndarray
    mean: np.ndarray
    var: np.ndarray
    any_clipped: np.ndarray
    n_frames: np.ndarray  # (G,)
    ss_within: np.ndarray  # sum of squared deviations from the mean, uT^2


def rail_mask(b: np.ndarray, rig: Rig) -> np.ndarray:
    """Readings ``b`` (T, N, 3), uT, at their own axis's rail (bool, same
    shape): ``|b| >= range - 0.51 LSB``, per sensor and axis
    (``rig.range_uT_axes``, ``rig.lsb_uT_axes``); False where not finite."""
    tol = np.maximum(rig.lsb_uT_axes, 1e-9) * 0.51
    with np.errstate(invalid="ignore"):
        return np.isfinite(b) & (np.abs(b) >= rig.range_uT_axes[None] - tol[None])


def clip_level(b: np.ndarray, rig: Rig, config: Optional[np.ndarray] = None) -> tuple[Optional[float], np.ndarray]:
    """The clip level of the readings ``b`` (T, N, 3), uT, and the mask of clipped readings.

    A reading is clipped where it reaches its axis's rail (``±range``, per
    axis where the rig gives per-axis ranges). A lower common clip level is
    accepted only when readings are pinned there: at least 10 readings at the
    largest magnitude and, with repeats (``config``: configuration of each
    frame), at least 3 (configuration, sensor, axis) cells with half or more
    of their repeats there (else at least 2 sensor axes): the few repeats of
    the strongest configuration that quantisation rounds to its largest value
    are not a clip. ``level`` is None when nothing is clipped.
    """
    finite = np.isfinite(b)
    ab = np.where(finite, np.abs(b), 0.0)
    rng = rig.range_uT_axes
    tol = np.maximum(rig.lsb_uT_axes, 1e-9) * 0.51
    rail = rail_mask(b, rig)
    if rail.any():
        return float(np.min(np.broadcast_to(rng, b.shape)[rail])), rail
    top = float(ab.max()) if ab.size else 0.0
    at_top = finite & (ab >= top - float(tol.max()))
    if top <= 0 or at_top.sum() < 10:
        return None, np.zeros(b.shape, dtype=bool)
    if config is not None and len(np.unique(config)) < len(config):
        _, inv = np.unique(config, return_inverse=True)
        g = int(inv.max()) + 1
        n_top, n_all = np.zeros((g,) + b.shape[1:]), np.zeros((g,) + b.shape[1:])
        np.add.at(n_top, inv, at_top.astype(float))
        np.add.at(n_all, inv, finite.astype(float))
        pinned = int(((n_all >= 2) & (2 * n_top >= n_all)).sum()) >= 3
    else:
        pinned = int(np.any(at_top, axis=0).sum()) >= 2
    return (top, at_top) if pinned else (None, np.zeros(b.shape, dtype=bool))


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
    return _ConfigStats(cnt, mean, var, any_clipped, np.bincount(inv, minlength=g), np.maximum(s2 - s1 * mean, 0.0))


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


#: Blocks of consecutive frames a subsampled trajectory is cut into, and the
#: frames at each end of a block left out of the fit (a lag or a time skew
#: interpolates the pose between neighbouring frames, which must be kept).
BLOCKS, BLOCK_EDGE = 20, 4


def _spread(keep: np.ndarray, max_groups: int, frames_only: bool) -> tuple[np.ndarray, np.ndarray]:
    """At most ``max_groups`` of the configurations ``keep``, evenly spread;
    for a trajectory (``frames_only``) as blocks of consecutive frames, with
    the positions (in the result) of the frames at each block's ends."""
    if not frames_only or max_groups < BLOCKS * 4 * BLOCK_EDGE:
        return keep[np.linspace(0, len(keep) - 1, max_groups).astype(int)], np.zeros(0, dtype=int)
    size = max_groups // BLOCKS
    starts = np.linspace(0, len(keep) - size, BLOCKS).astype(int)
    idx = (starts[:, None] + np.arange(size)[None]).ravel()
    at = np.arange(size)
    edge_in_block = np.flatnonzero((at < BLOCK_EDGE) | (at >= size - BLOCK_EDGE))
    return keep[idx], (np.arange(BLOCKS)[:, None] * size + edge_in_block[None]).ravel()


def prepare(rec: Recording, rig: Rig, max_groups: int, max_frames_moving: Optional[int] = None) -> Data:
    """Reduce ``rec`` to configuration means (at most ``max_groups``, evenly
    spread, in time order; of a moving recording at most ``max_frames_moving``
    frames, in blocks of consecutive frames) weighted by the noise floor."""
    b = rec.B
    if rec.pose is None:
        raise MagrsError("diagnose: the recording has no reference poses (/frames/pose); use blind=True")
    known = ~np.any(np.isnan(rec.pose.reshape(len(rec.pose), -1)), axis=1)  # every magnet's pose known
    ids = rec.config if rec.config is not None else np.arange(len(b))
    clip, clipped = clip_level(b, rig, rec.config)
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
    edges = np.zeros(0, dtype=int)
    positions = rec.pose[known][..., :3].reshape(int(known.sum()), -1)  # (T_known, 3K)
    step = np.linalg.norm(np.diff(positions, axis=0), axis=1) if known.sum() > 1 else np.zeros(1)
    dynamic = rec.config is None and float(np.median(step)) > 1e-3
    if dynamic and max_frames_moving is not None:
        max_groups = min(max_groups, int(max_frames_moving))
    if len(keep) > max_groups:
        keep, edges = _spread(keep, max_groups, frames_only=rec.config is None)
    order = keep[np.argsort(tg[keep], kind="stable")]
    if len(edges):  # the ends of each block of consecutive frames: no neighbour to interpolate a lag from
        w[order[np.isin(order, keep[edges])]] = 0.0
    return Data(
        rig=rig,
        poses=rec.pose[first][order],
        t=tg[order],
        mean=mean[order],
        w=w[order],
        ss_within=np.where(ok, np.nan_to_num(st.ss_within), 0.0)[order],
        sigma=sigma,
        n_rep=st.n_frames[order],
        noise_source=source,
        clip_uT=clip,
        n_clipped=int(clipped.sum()),
        clipped_per_sensor=clipped.sum(axis=(0, 2)).astype(np.int64),
        group_of_frame=inv,
        dynamic=dynamic,
        time_span_s=float(rec.t.max() - rec.t.min()) if len(rec.t) else 0.0,
        orientations=_orientations(rec, first[order]),
        group_ids=order,
        clip_at_rails=bool(clipped.any() and rail_mask(b, rig)[clipped].all()),
    )


def _orientations(rec: Recording, frames: np.ndarray) -> Optional[np.ndarray]:
    """The reference orientation (G, 4) of one magnet at the first frame of each configuration, or None."""
    q = rec.orientation
    if q is None or q.ndim != 2:
        return None  # K > 1 magnets: the core takes no per-frame orientation for a sum of magnets
    return np.ascontiguousarray(q[frames], dtype=np.float64)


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
