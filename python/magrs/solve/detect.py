"""Honest per-frame answers: is a magnet there, is the fit good, is it in the workspace.

Three tests on every solved frame (:class:`FrameTests`, used by
:class:`magrs.Tracker`; docs/pipeline.md, "Per-frame answers"):

* **fit_ok**, a chi-square test of the residual against the noise floor:
  ``chi2 = sum (r / sigma)^2`` over the reading components used, with
  ``dof = n_used - unknowns`` (5 pose unknowns, +1 with a fitted strength,
  +3 with a fitted background); the frame passes when
  ``chi2 <= chi2.isf(FIT_SIGNIFICANCE, dof)`` (p = 1e-3: a clean frame fails
  one time in a thousand). A frame with ``dof <= 0`` passes trivially.
* **present**, a test against the background-only hypothesis
  (:class:`NullModel`): the readings are the known background (the
  recording's magnet-removed mean, the background already subtracted, or a
  calibrated model's own prediction without the magnet) plus a uniform field
  and a linear, curl- and divergence-free gradient fitted in closed form (8
  unknowns; 3, no gradient, on arrays of fewer than 6 sensors). A distant
  magnet looks exactly like this: its field over the array is a uniform part
  plus a gradient, the curvature falling as ``(span / r)^2``. A frame is
  present when all of

  1. the null is rejected at the noise floor: ``chi2_null >
     chi2.isf(DETECT_SIGNIFICANCE, n_used - null unknowns)``;
  2. the magnet model is significantly better (likelihood ratio):
     ``LR = chi2_null - chi2 > chi2.isf(DETECT_SIGNIFICANCE, max(1,
     unknowns - null unknowns))`` (where the magnet model did not see the
     known background, the ratio uses a null as ignorant of it: uniform +
     gradient on the readings as given) -- or, when the magnet model does not fit
     either (``fit_ok`` False), the null's misfit exceeds what the rig's
     magnet can cause from anywhere at the edge of the detection range
     (``far_ceiling``, computed once per rig: something near is there that
     the model does not explain; the pose is then not to be trusted);
  3. the solved centre lies in the detection range (:func:`detection_range`):
     within ``RANGE_MAX_SPANS`` (3) spans of the array's centre (span: the
     array's largest extent in x or y, ``rig.span_mm``), or inside the
     workspace box. A solution farther out is a distant magnet (or none)
     that the readings cannot place.

  Pose rows are NaN where absent. Without a background reference (no
  magnet-removed block, no calibrated model), per-sensor offsets well above
  the noise look like something near (present, fit_ok False).
* **outside**: the solved centre of a present frame lies outside the rig's
  workspace box (flagged; :func:`bounded_solve` keeps it inside on request).

``converged`` stays what it always was: the solver stopped on a
convergence test. It says nothing about the fit being good (``fit_ok``) or a
magnet being there (``present``).
"""

from __future__ import annotations

import math
from typing import Any, Callable, Optional

import numpy as np

from ..rig import Rig

FIT_SIGNIFICANCE = 1e-3
"""Significance of the chi-square test of ``fit_ok`` (false alarms on clean frames)."""
DETECT_SIGNIFICANCE = 1e-6
"""Significance of the likelihood-ratio test of ``present`` (magnet-free frames called present)."""
RANGE_MAX_SPANS = 3.0
"""The detection range: within this many array spans of the array's centre (or in the workspace box)."""
GRADIENT_MIN_SENSORS = 6
"""Arrays with fewer sensors fit no gradient in the null model (a uniform field only)."""
PARTIAL_CACHE = 64
"""The null model keeps the residual maps of this many patterns of used components (the recent ones)."""
COMPLEMENT_MAX_ROWS = 600
"""Up to this many reading components (3N) the null model keeps its residual map (3N - k, 3N):
a complete frame's null chi-square in one matrix-vector product (the live path)."""

_TRACELESS = np.array(
    [
        [[1, 0, 0], [0, 0, 0], [0, 0, -1]],
        [[0, 0, 0], [0, 1, 0], [0, 0, -1]],
        [[0, 1, 0], [1, 0, 0], [0, 0, 0]],
        [[0, 0, 1], [0, 0, 0], [1, 0, 0]],
        [[0, 0, 0], [0, 0, 1], [0, 1, 0]],
    ],
    dtype=np.float64,
)
"""Basis of the symmetric traceless 3x3 matrices: the gradients of a source-free field."""


# ----------------------------------------------------------------- chi-square
def chi2_sf(x: float, dof: int) -> float:
    """Survival function ``P(X > x)`` of a chi-square variable with ``dof`` degrees of freedom (exact)."""
    if dof < 1:
        raise ValueError(f"dof: must be >= 1, got {dof}")
    if x <= 0.0:
        return 1.0
    h = 0.5 * x
    lh = math.log(h)
    if dof % 2 == 0:
        logs = [-h + j * lh - math.lgamma(j + 1.0) for j in range(dof // 2)]
        base = 0.0
    else:
        logs = [-h + (j + 0.5) * lh - math.lgamma(j + 1.5) for j in range((dof - 1) // 2)]
        base = math.erfc(math.sqrt(h))
    if not logs:
        return base
    top = max(logs)
    return min(1.0, base + math.exp(top) * sum(math.exp(v - top) for v in logs))


def chi2_isf(p: float, dof: int) -> float:
    """The ``x`` with ``P(X > x) = p`` for a chi-square ``X`` with ``dof`` degrees of freedom (bisection)."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"p: must be in (0, 1), got {p}")
    lo, hi = 0.0, float(dof) + 10.0 * math.sqrt(2.0 * dof) + 10.0 * math.log(1.0 / p) + 10.0
    while chi2_sf(hi, dof) > p:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if chi2_sf(mid, dof) > p:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-10 * hi:
            break
    return 0.5 * (lo + hi)


class Thresholds:
    """``chi2_isf(p, dof)`` per dof, computed once per dof on first use and
    kept (the table grows to the largest dof asked; dof <= 0: +inf)."""

    def __init__(self, p: float, n_max: int) -> None:
        self.p = p
        self.table = np.full(max(n_max, 1) + 1, np.nan)
        self.table[0] = np.inf

    def _grow(self, n: int) -> None:
        if n >= self.table.size:
            self.table = np.concatenate([self.table, np.full(n + 1 - self.table.size, np.nan)])

    def __call__(self, dof: np.ndarray) -> np.ndarray:
        d = np.maximum(np.asarray(dof, dtype=np.int64), 0)
        if d.size:
            self._grow(int(d.max()))
        for k in np.unique(d[np.isnan(self.table[d])]):
            self.table[k] = chi2_isf(self.p, int(k))
        return self.table[d]

    def one(self, dof: int) -> float:
        d = max(dof, 0)
        self._grow(d)
        v = self.table[d]
        if v != v:  # NaN: not computed yet
            v = self.table[d] = chi2_isf(self.p, d)
        return float(v)


# ----------------------------------------------------------------- geometry
def detection_range(rig: Rig) -> tuple[np.ndarray, np.ndarray, float]:
    """The detection range: ``(box (2, 3) mm, array centre (3,) mm, radius mm)``.

    A solved centre counts as "in range" when it lies within ``radius``
    (``RANGE_MAX_SPANS`` spans) of the array's centre or in the box (the rig's workspace).
    """
    return rig.workspace.as_array(), rig.sensor_positions.mean(axis=0), RANGE_MAX_SPANS * rig.span_mm


def in_box(centre_mm: np.ndarray, box: np.ndarray) -> np.ndarray:
    """(T,) bool: centres (T, 3) inside the box (2, 3); False for NaN."""
    return np.all((centre_mm >= box[0]) & (centre_mm <= box[1]), axis=-1)


# ----------------------------------------------------------------- null model
class NullModel:
    """The background-only hypothesis: known background + uniform field (+ gradient).

    Parameters
    ----------
    rig : Rig
        Sensor positions (and orientations, when the rig has them).
    sigma_uT : ndarray, shape (N, 3)
        Noise sigma per reading component (sensor axes).
    gradient : bool, optional
        Fit a linear, source-free gradient too (5 more unknowns); default:
        on arrays of at least ``GRADIENT_MIN_SENSORS`` sensors.
    """

    def __init__(self, rig: Rig, sigma_uT: np.ndarray, gradient: Optional[bool] = None) -> None:
        n = rig.n_sensors
        self.gradient = n >= GRADIENT_MIN_SENSORS if gradient is None else bool(gradient)
        p = rig.sensor_positions - rig.sensor_positions.mean(axis=0)
        cols = [np.broadcast_to(np.eye(3), (n, 3, 3))]  # field in array axes per unknown: (N, 3 axes, unknowns)
        if self.gradient:
            cols.append(np.einsum("kab,nb->nak", _TRACELESS, p))
        a = np.concatenate(cols, axis=2)
        rot = rig.rotations
        if rot is not None:  # sensor axes: b_i = R_i^T b_array
            a = np.einsum("nba,nbk->nak", rot, a)
        self.inv_sigma = (1.0 / np.asarray(sigma_uT, dtype=np.float64)).reshape(-1)
        self.design = a.reshape(3 * n, -1) * self.inv_sigma[:, None]  # weighted, (3N, P)
        u, s, _ = np.linalg.svd(self.design, full_matrices=3 * n <= COMPLEMENT_MAX_ROWS)
        rank = int(np.count_nonzero(s > s[0] * 1e-10))
        self.basis = np.ascontiguousarray(u[:, :rank])  # of the weighted design, all used
        self.n_unknowns = rank
        # chi2 of a complete frame b (3N,) in one product: |C b|^2, C = Q^T diag(1/sigma), Q the
        # orthonormal complement of the basis (None on large arrays: the projection instead)
        self._partial_maps: dict[bytes, tuple[Optional[np.ndarray], int]] = {}  # per pattern of used rows
        self.residual_map: Optional[np.ndarray] = None
        if u.shape[1] == 3 * n:
            self.residual_map = np.ascontiguousarray(u[:, rank:].T * self.inv_sigma[None, :])

    def chi2(self, residual_uT: np.ndarray, used: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Chi-square of the best null fit and its number of unknowns, per frame.

        ``residual_uT`` (T, N, 3): readings minus the known background;
        ``used`` (T, N, 3) bool: components that count.
        """
        t = residual_uT.shape[0]
        w = np.where(used, residual_uT, 0.0).reshape(t, -1) * self.inv_sigma
        full = used.reshape(t, -1).all(axis=1)
        proj = w @ self.basis
        chi2 = np.einsum("ij,ij->i", w, w) - np.einsum("ij,ij->i", proj, proj)
        k = np.full(t, self.n_unknowns)
        for i in np.flatnonzero(~full):
            chi2[i], k[i] = self._partial(w[i], used[i].reshape(-1))
        return np.maximum(chi2, 0.0), k

    def chi2_one(self, residual_uT: np.ndarray, used: np.ndarray, complete: bool) -> tuple[float, int]:
        """:meth:`chi2` of one frame (N, 3) (the live path: no per-frame allocations beyond a few vectors)."""
        if not complete:
            w = np.where(used, residual_uT, 0.0).reshape(-1) * self.inv_sigma
            return self._partial(w, used.reshape(-1))
        return self.chi2_complete(residual_uT), self.n_unknowns

    def chi2_complete(self, residual_uT: np.ndarray) -> float:
        """The null chi-square of one frame (N, 3) whose every component is used."""
        if self.residual_map is not None:
            r = self.residual_map @ residual_uT.reshape(-1)
            return float(r @ r)
        w = residual_uT.reshape(-1) * self.inv_sigma
        proj = w @ self.basis
        return max(float(w @ w - proj @ proj), 0.0)

    def _partial(self, w: np.ndarray, rows: np.ndarray) -> tuple[float, int]:
        """Chi-square and rank of the least-squares null fit to the weighted readings ``w``
        (3N,) on ``rows`` (3N,) bool (rank: singular values above 1e-10 of the largest)."""
        key = rows.tobytes()
        found = self._partial_maps.get(key)
        if found is None:
            found = self._partial_map(rows)
            if len(self._partial_maps) >= PARTIAL_CACHE:  # the patterns of a track repeat: keep the recent ones
                self._partial_maps.pop(next(iter(self._partial_maps)))
            self._partial_maps[key] = found
        comp, rank = found
        if comp is None:
            return 0.0, 0
        r = comp @ w[rows]
        return float(r @ r), rank

    def _partial_map(self, rows: np.ndarray) -> tuple[Optional[np.ndarray], int]:
        """The orthonormal complement (rows_used - rank, rows_used) of the design restricted to ``rows``."""
        a = self.design[rows]
        if a.shape[0] == 0:
            return None, 0
        if a.shape[0] > COMPLEMENT_MAX_ROWS:  # large arrays: the projection residual of the least-squares fit
            q, s, _ = np.linalg.svd(a, full_matrices=False)
            rank = int(np.count_nonzero(s > s[0] * 1e-10)) if s[0] > 0 else 0
            return np.eye(a.shape[0]) - q[:, :rank] @ q[:, :rank].T, rank
        u, s, _ = np.linalg.svd(a, full_matrices=True)
        rank = int(np.count_nonzero(s > s[0] * 1e-10)) if s.size and s[0] > 0 else 0
        return np.ascontiguousarray(u[:, rank:].T), rank


# ----------------------------------------------------------------- the tests
class FrameTests:
    """The three per-frame tests of one pipeline (see the module docstring).

    Parameters
    ----------
    rig : Rig
    sigma_uT : ndarray, shape (N, 3)
        Noise sigma per reading component, uT (sensor axes).
    n_unknowns : int
        Unknowns of the magnet model per frame (5 + fitted strength + 3 x fitted background).
    weighted_cost : bool
        The solver's cost is already ``sum (r / sigma)^2`` (calibrated model)
        rather than ``sum r^2`` in uT² (source models).
    """

    def __init__(self, rig: Rig, sigma_uT: np.ndarray, n_unknowns: int, weighted_cost: bool) -> None:
        self.sigma2 = np.asarray(sigma_uT, dtype=np.float64) ** 2
        self.uniform_sigma2 = float(self.sigma2.flat[0]) if np.all(self.sigma2 == self.sigma2.flat[0]) else None
        self.null = NullModel(rig, sigma_uT)
        self.n_unknowns = int(n_unknowns)
        self.weighted_cost = bool(weighted_cost)
        n3 = 3 * rig.n_sensors
        self.fit_threshold = Thresholds(FIT_SIGNIFICANCE, n3)
        self.detect_threshold = Thresholds(DETECT_SIGNIFICANCE, n3)
        self.range_box, self.range_centre, self.range_radius = detection_range(rig)
        self.workspace = rig.workspace.as_array()
        self.far_ceiling = self._far_ceiling(rig)
        k0 = self.null.n_unknowns
        self._geometry = (*self.workspace.ravel().tolist(), *self.range_centre.tolist(), self.range_radius**2)
        self._full_thresholds = (
            self.fit_threshold.one(n3 - self.n_unknowns) if n3 > self.n_unknowns else math.inf,
            self.detect_threshold.one(n3 - k0),
            self.detect_threshold.one(max(1, self.n_unknowns - k0)),
        )

    def whole_frame_args(self) -> tuple:
        """The tests of a frame whose every component is used, for the core's
        ``FrameSolver(tests=...)``: (n_unknowns, fit, reject and ratio thresholds,
        far ceiling, workspace (lo, hi) flat, range centre (3,), range radius² mm²)."""
        x0, y0, z0, x1, y1, z1, cx, cy, cz, r2 = self._geometry
        return (self.n_unknowns, *self._full_thresholds, self.far_ceiling, (x0, y0, z0, x1, y1, z1), (cx, cy, cz), r2)

    def _far_ceiling(self, rig: Rig) -> float:
        """The largest null chi-square a magnet at the edge of the detection range can cause (noise included):
        the rig's magnet (a dipole of its strength) at ``RANGE_MAX_SPANS`` spans in 256 directions x 8 axes."""
        from .. import _core

        rng = np.random.default_rng(0)
        d = rng.normal(size=(256, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        ax = rng.normal(size=(8, 3))
        ax /= np.linalg.norm(ax, axis=1, keepdims=True)
        centre = self.range_centre + self.range_radius * np.repeat(d, 8, axis=0)
        poses = np.hstack([centre, np.tile(ax, (256, 1))])
        f = _core.field_batch(rig.sensor_positions, poses, strength=rig.magnet.strength_uT_mm3)
        f = rig.to_sensor_axes(f)
        chi2, _ = self.null.chi2(f, np.ones(f.shape, dtype=bool))
        return float(chi2.max()) + self.detect_threshold.one(3 * rig.n_sensors - self.null.n_unknowns)

    def chi2(self, res: Any, used: np.ndarray) -> np.ndarray:
        """(T,) chi-square of the magnet model of a :class:`~magrs.solve.result.Localization`.

        A calibrated model's cost is the chi-square; a source model's is the
        core's ``chi2`` where it reports one, else its cost ``sum r^2`` over
        the mean sigma² of the used components (T, N, 3) (exact for one sigma).
        """
        if self.weighted_cost:
            return np.asarray(res.cost, dtype=np.float64)
        if res.chi2 is not None:
            return np.asarray(res.chi2, dtype=np.float64)
        if self.uniform_sigma2 is not None:
            return res.cost / self.uniform_sigma2
        n = np.maximum(np.count_nonzero(used, axis=(1, 2)), 1)
        return res.cost * n / np.maximum(np.sum(np.where(used, self.sigma2, 0.0), axis=(1, 2)), 1e-300)

    def chi2_first(self, res: Any, used: Optional[np.ndarray]) -> float:
        """The chi-square of the first frame of ``res`` (the live path); ``used`` (N, 3), None when all are."""
        if self.weighted_cost:
            return float(res.cost[0])
        if res.chi2 is not None:
            return float(res.chi2[0])
        if self.uniform_sigma2 is not None:
            return float(res.cost[0]) / self.uniform_sigma2
        s2 = self.sigma2 if used is None else self.sigma2[used]
        return float(res.cost[0]) * s2.size / max(float(np.sum(s2)), 1e-300)

    def in_range(self, centre_mm: np.ndarray) -> np.ndarray:
        """(T,) bool: solved centres (T, 3) inside the detection range."""
        d = centre_mm - self.range_centre
        return in_box(centre_mm, self.range_box) | (np.einsum("ij,ij->i", d, d) <= self.range_radius**2)

    def assess(
        self,
        res: Any,
        residual0_uT: np.ndarray,
        used: np.ndarray,
        solved: np.ndarray,
        readings_uT: Optional[np.ndarray] = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """fit_ok, present, outside (T,) of a batch; sets ``res.chi2`` and ``res.chi2_null``.

        ``res``: the :class:`~magrs.solve.result.Localization` (its ``cost``,
        ``n_used`` and final ``pose``); ``residual0_uT`` (T, N, 3): readings
        minus the known background; ``used``: components that count;
        ``solved``: frames with a solution. ``readings_uT``: the readings as
        the magnet model saw them when it did not know that background (a
        source model on raw readings with the recording's magnet-removed
        mean): the likelihood ratio then compares it with a null as ignorant
        (uniform + gradient on these readings), so that what neither knows
        (sensor offsets, say) cancels; rejection uses the known background.
        """
        chi2 = np.where(solved, self.chi2(res, used), np.nan)
        dof = res.n_used - self.n_unknowns
        fit_ok = solved & ((dof <= 0) | (chi2 <= self.fit_threshold(dof)))
        chi2_null, k0 = self.null.chi2(residual0_uT, used)
        chi2_null = np.where(solved, chi2_null, np.nan)
        n_comp = np.count_nonzero(used, axis=(1, 2))
        rejected = chi2_null > self.detect_threshold(n_comp - k0)  # the background alone does not do
        chi2_lr = chi2_null if readings_uT is None else self.null.chi2(readings_uT, used)[0]
        better = chi2_lr - chi2 > self.detect_threshold(np.maximum(1, self.n_unknowns - k0))
        centre = res.pose[:, :3]
        unexplained = ~fit_ok & (chi2_null > self.far_ceiling)  # more than a magnet out of range could cause
        present = solved & rejected & (better | unexplained) & self.in_range(centre)
        outside = present & ~in_box(centre, self.workspace)
        res.chi2, res.chi2_null = chi2, chi2_null
        return fit_ok, present, outside

    def assess_one(
        self,
        chi2: float,
        n_used: int,
        residual0_uT: np.ndarray,
        used: Optional[np.ndarray],
        centre_mm: np.ndarray,
        chi2_null: Optional[float] = None,
    ) -> tuple[bool, bool, bool]:
        """fit_ok, present, outside of one solved frame (the live path); ``chi2`` of the magnet model,
        ``used`` (N, 3) the components used, None when all are (the common case: thresholds fixed once);
        ``chi2_null``: the null chi-square of the complete frame when already known
        (``|residual_map @ residual0|²``, computed by the core)."""
        if used is None:
            fit_thr, rej_thr, lr_thr = self._full_thresholds
            if chi2_null is None:
                chi2_null = self.null.chi2_complete(residual0_uT)
        else:
            chi2_null, k0 = self.null.chi2_one(residual0_uT, used, False)
            fit_thr = self.fit_threshold.one(n_used - self.n_unknowns)
            rej_thr = self.detect_threshold.one(int(used.sum()) - k0)
            lr_thr = self.detect_threshold.one(max(1, self.n_unknowns - k0))
        fit_ok = n_used <= self.n_unknowns or chi2 <= fit_thr
        return self._decide(fit_ok, chi2, chi2_null, rej_thr, lr_thr, centre_mm)

    def assess_partial(
        self, chi2: float, n_used: int, chi2_null: float, k0: int, centre_mm: np.ndarray
    ) -> tuple[bool, bool, bool]:
        """:meth:`assess_one` of a frame with unused components whose null chi-square ``chi2_null``
        and null rank ``k0`` over its ``n_used`` used components are known (the core's ``step``)."""
        fit_ok = n_used <= self.n_unknowns or chi2 <= self.fit_threshold.one(n_used - self.n_unknowns)
        rej_thr = self.detect_threshold.one(n_used - k0)
        lr_thr = self.detect_threshold.one(max(1, self.n_unknowns - k0))
        return self._decide(fit_ok, chi2, chi2_null, rej_thr, lr_thr, centre_mm)

    def _decide(
        self, fit_ok: bool, chi2: float, chi2_null: float, rej_thr: float, lr_thr: float, centre_mm: np.ndarray
    ) -> tuple[bool, bool, bool]:
        """fit_ok, present, outside from the chi-squares, their thresholds and the solved centre."""
        if chi2_null <= rej_thr:  # the background alone explains the readings
            return fit_ok, False, False
        if chi2_null - chi2 <= lr_thr and (fit_ok or chi2_null <= self.far_ceiling):
            return fit_ok, False, False
        x, y, z = centre_mm[:3].tolist()
        x0, y0, z0, x1, y1, z1, cx, cy, cz, r2 = self._geometry
        inside = x0 <= x <= x1 and y0 <= y <= y1 and z0 <= z <= z1
        if not inside and (x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2 > r2:
            return fit_ok, False, False
        return fit_ok, True, not inside


# ----------------------------------------------------------------- bounded solve
def bounded_solve(
    predict: Callable[[np.ndarray], np.ndarray],
    readings_uT: np.ndarray,
    weights: np.ndarray,
    start: np.ndarray,
    box: np.ndarray,
    max_iterations: int = 60,
) -> tuple[np.ndarray, float, bool]:
    """Least squares with the magnet centre kept inside ``box`` (projected Levenberg–Marquardt).

    Parameters
    ----------
    predict : callable
        ``predict(theta)`` -> readings (N, 3) uT for the parameters ``theta =
        [x, y, z (mm), polar, azimuth (rad), extra...]`` (extra: strength
        scale, background; whatever the caller's model takes).
    readings_uT : ndarray, shape (N, 3)
    weights : ndarray, shape (N, 3)
        ``1/sigma`` per component, 0 where unused.
    start : ndarray
        Starting parameters; its centre is first clamped into the box.
    box : ndarray, shape (2, 3)
        ``[min, max]`` of the centre, mm.

    Returns
    -------
    theta, cost, converged
        The solution (centre in the box), its cost ``sum (w r)^2`` and whether
        the relative cost reduction fell below 1e-10 before the iteration cap.
    """
    used = weights.reshape(-1) != 0.0
    w = weights.reshape(-1)[used]
    y = np.nan_to_num(readings_uT).reshape(-1)[used]

    def resid(th: np.ndarray) -> np.ndarray:
        return (predict(th).reshape(-1)[used] - y) * w

    th = np.array(start, dtype=np.float64)
    th[:3] = np.clip(th[:3], box[0], box[1])
    r = resid(th)
    cost, lam, converged = float(r @ r), 1e-3, False
    steps = np.where(np.arange(th.size) < 3, 1e-4, 1e-6)
    for _ in range(max_iterations):
        jac = np.empty((r.size, th.size))
        for k in range(th.size):
            e = th.copy()
            e[k] += steps[k]
            jac[:, k] = (resid(e) - r) / steps[k]
        jtj, jtr = jac.T @ jac, jac.T @ r
        free = np.ones(th.size, dtype=bool)  # active set: a centre coordinate on the bound that descent pushes out
        free[:3] = ~(((th[:3] <= box[0]) & (jtr[:3] > 0)) | ((th[:3] >= box[1]) & (jtr[:3] < 0)))
        a, g = jtj[np.ix_(free, free)], jtr[free]
        while lam < 1e12:
            trial = th.copy()
            trial[free] -= np.linalg.solve(a + lam * np.diag(np.diag(a) + 1e-12), g)
            trial[:3] = np.clip(trial[:3], box[0], box[1])
            rt = resid(trial)
            ct = float(rt @ rt)
            if ct < cost:
                break
            lam *= 10.0
        else:
            converged = True  # no step reduces the cost: a (bound-constrained) minimum
            break
        reduction = (cost - ct) / max(cost, 1e-300)
        th, r, cost, lam = trial, rt, ct, max(lam / 10.0, 1e-12)
        if reduction < 1e-10:
            converged = True
            break
    return th, cost, converged


def axis_angles(axis: np.ndarray) -> tuple[float, float]:
    """Polar and azimuth angles (rad) of a unit axis (3,)."""
    return math.acos(max(-1.0, min(1.0, float(axis[2])))), math.atan2(float(axis[1]), float(axis[0]))


def angles_axis(polar: float, azimuth: float) -> np.ndarray:
    """The unit axis (3,) of polar and azimuth angles (rad)."""
    s = math.sin(polar)
    return np.array([s * math.cos(azimuth), s * math.sin(azimuth), math.cos(polar)])
