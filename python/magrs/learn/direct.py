"""The PIRNet direct variant, fast (issue 14): Levenberg–Marquardt on the corrected
model ``B(x) = B_dip(x) + ΔB(B_dip(x), x)`` with the network evaluated about
once per iteration.

The old solver (:func:`magrs.learn.pirnet.localize_direct` with ``method="lm"``)
takes the whole Jacobian by forward differences: 5 perturbed network
evaluations per iteration plus the trial, 49 per frame for 8 iterations. The
network is what costs (a few MFLOP per evaluation; the dipole is a few hundred
flops), so this solver spends it only where it matters:

* the dipole part of the Jacobian is **analytic** (``∂B/∂p``, ``∂B/∂u``; float64,
  numpy: faster than torch for these small element-wise terms);
* the network part ``∂ΔB/∂x`` is taken by the same forward differences as
  before (0.01 mm, 1e-4 rad; the base and 5 perturbed poses in one batched
  network call) at a frame's starting pose, and **kept** (a chord method):
  ``ΔB`` changes over tens of millimetres, the start (the dipole LM's estimate)
  is within a few. Neighbouring frames of a batch whose starts lie within
  :data:`SHARE_MM` of a frame that has one **share** it (a trajectory, or the
  repeated frames of a static pose, pays it once per group);
* every iteration evaluates the **exact** residual at the trial poses (one
  network call), so the accepted poses minimise the corrected model's own
  cost; the kept network Jacobian only steers. The fixed point differs from a
  fresh Jacobian's by ``(∂ΔB_kept − ∂ΔB(x*))ᵀ r*``: second order, zero on
  noiseless frames and far below the noise otherwise (tests compare both paths);
* with ``n`` torch threads the frames are cut into ``n`` slices solved on ``n``
  worker threads, one torch thread each (torch's own threads split each small
  convolution, which scales worse);
* a frame stops once its step is below ``tol_mm`` (angles ``tol_mm / 100``
  rad): that last step is applied without another network call. A frame that
  moved more than :data:`RELINEARIZE_MM` from where its network Jacobian was
  taken gets a fresh one.

About 3-4 network evaluations per frame on a trajectory (6 + 2-3 alone) instead
of 49 (``benchmarks/pirnet_direct_speed.py`` prints both). Why not
``torch.func.jacfwd``: forward mode through the network costs as much as the 5
perturbed evaluations (every convolution carries 5 tangents), so an exact
network Jacobian at every iteration would still cost ~6 evaluations per
iteration; keeping and sharing it removes those from all but the first.
"""

from __future__ import annotations

from typing import Any, Optional

import numpy as np

from ..errors import MagrsError

EPS = np.array([1e-2, 1e-2, 1e-2, 1e-4, 1e-4])
"""Forward-difference steps of the network Jacobian: 0.01 mm, 1e-4 rad (as the old solver)."""
SHARE_MM = 2.0
"""A frame whose start lies within this (mm, and this / 100 rad) of a frame with a
network Jacobian takes that one instead of its own."""
RELINEARIZE_MM = 3.0
"""A frame that moved more than this (mm, or this / 100 rad) from where its
network Jacobian was taken gets a fresh one."""
MIN_FRAMES_PER_WORKER = 256
"""With several torch threads, the frames are split into slices of at least this many,
one worker thread each (one torch thread per worker)."""
_EYE_IDX = np.arange(3)


def dipole_with_jacobian(
    sensors: np.ndarray, p: np.ndarray, u: np.ndarray, k: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Point-dipole field and its analytic pose derivatives (float64).

    Parameters
    ----------
    sensors : ndarray, shape (N, 3)
        Sensor positions, mm.
    p : ndarray, shape (n, 3)
        Magnet centres, mm.
    u : ndarray, shape (n, 3)
        Unit axes.
    k : float
        Strength, uT·mm³.

    Returns
    -------
    b : ndarray, shape (n, N, 3)
        ``k (3 (u·r) r / r⁵ − u / r³)``, uT (array axes), ``r = s − p``.
    db_dp : ndarray, shape (n, N, 3, 3)
        ``[..., a, c] = ∂B_a/∂p_c``, uT/mm:
        ``−3k/r⁵ (r_a u_c + u_a r_c + (u·r) δ_ac − 5 (u·r) r_a r_c / r²)``.
    db_du : ndarray, shape (n, N, 3, 3)
        ``[..., a, c] = ∂B_a/∂u_c = k (3 r_a r_c / r⁵ − δ_ac / r³)`` (B is linear in u), uT.
    """
    r = sensors[None] - p[:, None]  # (n, N, 3)
    inv2 = 1.0 / np.einsum("nsi,nsi->ns", r, r)[..., None]
    inv3 = inv2 * np.sqrt(inv2)
    k5 = k * inv3 * inv2
    ur = np.einsum("nsi,ni->ns", r, u)[..., None]
    rk = r * k5
    b = 3.0 * ur * rk - k * u[:, None] * inv3
    db_du = 3.0 * r[..., :, None] * rk[..., None, :]
    db_du[..., _EYE_IDX, _EYE_IDX] -= k * inv3
    g = -5.0 * ur * inv2 * rk
    db_dp = rk[..., :, None] * u[:, None, None, :] + u[:, None, :, None] * rk[..., None, :]
    db_dp += g[..., :, None] * r[..., None, :]
    db_dp[..., _EYE_IDX, _EYE_IDX] += ur * k5
    db_dp *= -3.0
    return b, db_dp, db_du


def tangent_basis(u: np.ndarray) -> np.ndarray:
    """Duff et al.'s orthonormal basis (n, 2, 3) of the plane orthogonal to unit u (n, 3)
    (the Rust core's ``tangent_basis``, as :func:`magrs.learn.pirnet._tangent_basis_t`)."""
    x, y, z = u[:, 0], u[:, 1], u[:, 2]
    sign = np.where(z >= 0, 1.0, -1.0)
    a = -1.0 / (sign + z)
    b = x * y * a
    e1 = np.stack([1.0 + sign * x * x * a, sign * b, -sign * x], axis=1)
    e2 = np.stack([b, sign + y * y * a, -y], axis=1)
    return np.stack([e1, e2], axis=1)


def exp_map(u: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Unit u (n, 3) rotated by the tangent vector t (n, 3) (as ``_exp_map_t``)."""
    th = np.linalg.norm(t, axis=1, keepdims=True)
    safe = np.maximum(th, 1e-12)
    v = np.where(th < 1e-12, u + t, u * np.cos(th) + t * (np.sin(th) / safe))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


class _Model:
    """The corrected forward model of one PIRNet, in numpy (the network through torch)."""

    def __init__(self, model: Any) -> None:
        import torch

        self.torch, self.model = torch, model
        self.sensors = np.ascontiguousarray(model.rig.sensor_positions, dtype=np.float64)
        self.k = model.rig.magnet.strength_uT_mm3
        self.rot = None if model._rot is None else model._rot.numpy()  # (N, 3, 3) sensor -> array
        self.rot_t = None if self.rot is None else np.ascontiguousarray(self.rot.transpose(0, 2, 1))
        self.n_evals = 0

    def field(self, p: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``B_dip`` (n, N, 3) uT, array axes (as :func:`dipole_with_jacobian`, no derivatives)."""
        r = self.sensors[None] - p[:, None]
        inv2 = 1.0 / np.einsum("nsi,nsi->ns", r, r)[..., None]
        inv3 = inv2 * np.sqrt(inv2)
        ur = np.einsum("nsi,ni->ns", r, u)[..., None]
        return self.k * inv3 * (3.0 * ur * inv2 * r - u[:, None])

    def delta(self, p: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(B_dip, ΔB)`` (n, N, 3) array axes at poses: one network call."""
        bs = self.field(p, u)
        t = self.torch.from_numpy
        self.n_evals += len(p)
        d = self.model.delta_lm_t(t(np.ascontiguousarray(bs)), t(np.ascontiguousarray(p)), t(np.ascontiguousarray(u)))
        return bs, d.numpy()

    def to_sensor(self, b: np.ndarray) -> np.ndarray:
        """(n, N, 3[, C]) from array into sensor axes (``Rᵢᵀ`` per sensor)."""
        if self.rot is None:
            return b
        if b.ndim == 3:
            return np.einsum("sji,nsj->nsi", self.rot, b)
        return self.rot_t @ b  # (N, 3, 3) @ (n, N, 3, C)

    def network_jacobian(self, p: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``ΔB`` at the poses, its forward-difference derivative (m, N, 3, 5) in their
        tangent coordinates (array axes) and that basis (m, 2, 3): the base and 5
        perturbed poses in one network call."""
        m = len(p)
        basis = tangent_basis(u)
        ps, us = [p], [u]
        for j in range(5):
            if j < 3:
                dp = np.zeros_like(p)
                dp[:, j] = EPS[j]
                ps.append(p + dp)
                us.append(u)
            else:
                ps.append(p)
                us.append(exp_map(u, basis[:, j - 3] * EPS[j]))
        _, d = self.delta(np.concatenate(ps), np.concatenate(us))
        d = d.reshape(6, m, *d.shape[1:])
        jd = np.moveaxis((d[1:] - d[:1]) / EPS[:, None, None, None], 0, -1)  # (m, N, 3, 5)
        return d[0], jd, basis


def _share_groups(x0: np.ndarray) -> np.ndarray:
    """For each frame, the frame whose network Jacobian it uses (itself, or an earlier
    one whose start lies within :data:`SHARE_MM` mm and ``SHARE_MM / 100`` rad)."""
    owner = np.arange(len(x0))
    if len(x0) < 2:
        return owner
    near = np.ones(len(x0), dtype=bool)  # consecutive frames close to each other: chains to follow
    near[1:] = (np.linalg.norm(np.diff(x0[:, :3], axis=0), axis=1) < SHARE_MM) & (
        np.linalg.norm(np.diff(x0[:, 3:], axis=0), axis=1) < SHARE_MM * 1e-2
    )
    a = 0
    for i in range(1, len(x0)):
        if not near[i]:
            a = i
            continue
        far_p = np.linalg.norm(x0[i, :3] - x0[a, :3]) >= SHARE_MM
        if far_p or np.linalg.norm(x0[i, 3:] - x0[a, 3:]) >= SHARE_MM * 1e-2:
            a = i
        owner[i] = a
    return owner


class _State:
    """Per-frame solver state of one batch."""

    def __init__(self, fm: _Model, meas: np.ndarray, w: np.ndarray, x0: np.ndarray) -> None:
        n, n_s = len(x0), fm.sensors.shape[0]
        self.meas, self.w = meas, w
        self.p = x0[:, :3].copy()
        self.u = x0[:, 3:] / np.linalg.norm(x0[:, 3:], axis=1, keepdims=True)
        owner = _share_groups(np.hstack([self.p, self.u]))
        own = np.flatnonzero(owner == np.arange(n))
        self.d = np.empty((n, n_s, 3))
        self.jd = np.empty((n, n_s, 3, 5))
        self.basis0 = np.empty((n, 2, 3))
        self.d[own], self.jd[own], self.basis0[own] = fm.network_jacobian(self.p[own], self.u[own])
        rest = np.flatnonzero(owner != np.arange(n))
        if len(rest):
            _, self.d[rest] = fm.delta(self.p[rest], self.u[rest])
            self.jd[rest], self.basis0[rest] = self.jd[owner[rest]], self.basis0[owner[rest]]
        self.lin_p, self.lin_u = self.p[owner].copy(), self.u[owner].copy()
        self.r = self.residual(fm, fm.field(self.p, self.u), self.d, np.arange(n))
        self.cost = np.einsum("nm,nm->n", self.r, self.r)
        self.mu = np.full(n, 1e-3)
        self.active = np.ones(n, dtype=bool)
        self.jtj = np.zeros((n, 5, 5))

    def residual(self, fm: _Model, bs: np.ndarray, d: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """Weighted residuals (m, N·3) in sensor axes of frames ``idx``."""
        return (fm.to_sensor(bs + d).reshape(len(bs), -1) - self.meas[idx]) * self.w[idx]


def _jacobian(fm: _Model, st: _State, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The whitened Jacobian (m, N·3, 5) of frames ``idx`` in their own tangent
    coordinates (the dipole part analytic, the kept network part mapped from the
    tangent plane where it was taken) and that tangent basis (m, 2, 3)."""
    p, u = st.p[idx], st.u[idx]
    _, db_dp, db_du = dipole_with_jacobian(fm.sensors, p, u, fm.k)
    basis = tangent_basis(u)
    t = np.einsum("mic,mkc->mik", st.basis0[idx], basis)  # kept tangent coords per own tangent step
    jd = st.jd[idx]
    j: np.ndarray = np.empty((*db_dp.shape[:-1], 5))
    j[..., :3] = db_dp + jd[..., :3]
    j[..., 3:] = db_du @ basis.transpose(0, 2, 1)[:, None] + jd[..., 3:] @ t[:, None]  # matmul: faster than einsum
    js = fm.to_sensor(j).reshape(len(idx), -1, 5)
    return js * st.w[idx][:, :, None], basis


def _iterate(fm: _Model, st: _State, tol_mm: float) -> None:
    """One LM iteration on the active frames: the step with the kept network Jacobian;
    a step below the tolerance is applied and the frame stops, else the exact
    residual at the trial poses (one network call) decides acceptance."""
    idx = np.flatnonzero(st.active)
    jac, basis = _jacobian(fm, st, idx)
    jac_t = jac.transpose(0, 2, 1)
    jtj = jac_t @ jac
    jtr = (jac_t @ st.r[idx][:, :, None])[:, :, 0]
    st.jtj[idx] = jtj
    diag = np.maximum(np.diagonal(jtj, axis1=1, axis2=2), 1e-12)
    damped = jtj + st.mu[idx][:, None, None] * (diag[:, :, None] * np.eye(5))
    delta = -np.linalg.solve(damped, jtr[:, :, None])[:, :, 0]
    pn = st.p[idx] + delta[:, :3]
    un = exp_map(st.u[idx], np.einsum("mk,mkc->mc", delta[:, 3:], basis))
    small = (np.linalg.norm(delta[:, :3], axis=1) < tol_mm) & (np.linalg.norm(delta[:, 3:], axis=1) < tol_mm * 1e-2)
    small &= st.mu[idx] <= 1e-2  # a Gauss-Newton step, not one shrunk by damping
    done = idx[small]
    st.p[done], st.u[done] = pn[small], un[small]
    st.r[done] += (jac[small] @ delta[small][:, :, None])[:, :, 0]  # the residual the step predicts
    st.cost[done] = np.einsum("nm,nm->n", st.r[done], st.r[done])
    st.active[done] = False
    go, trial = idx[~small], ~small
    if len(go) == 0:
        return
    bs, dn = fm.delta(pn[trial], un[trial])
    rn = st.residual(fm, bs, dn, go)
    cn = np.einsum("nm,nm->n", rn, rn)
    ok = np.isfinite(cn) & (cn < st.cost[go])
    acc = go[ok]
    st.p[acc], st.u[acc], st.r[acc], st.d[acc], st.cost[acc] = pn[trial][ok], un[trial][ok], rn[ok], dn[ok], cn[ok]
    st.mu[go] = np.where(ok, np.maximum(st.mu[go] / 3.0, 1e-9), np.minimum(st.mu[go] * 4.0, 1e9))
    st.active[go] &= st.mu[go] < 1e9
    _relinearize(fm, st, acc)


def _relinearize(fm: _Model, st: _State, idx: np.ndarray) -> None:
    """A fresh network Jacobian for the frames ``idx`` that moved far from where theirs was taken."""
    far = (np.linalg.norm(st.p[idx] - st.lin_p[idx], axis=1) > RELINEARIZE_MM) | (
        np.linalg.norm(st.u[idx] - st.lin_u[idx], axis=1) > RELINEARIZE_MM * 1e-2
    )
    idx = idx[far & st.active[idx]]
    if len(idx):
        st.d[idx], st.jd[idx], st.basis0[idx] = fm.network_jacobian(st.p[idx], st.u[idx])
        st.lin_p[idx], st.lin_u[idx] = st.p[idx], st.u[idx]


def localize_direct_chord(
    model: Any,
    b: np.ndarray,
    x0: np.ndarray,
    *,
    iterations: int = 8,
    sigma_uT: Optional[float] = None,
    batch: int = 4096,
    tol_mm: float = 1e-2,
) -> dict[str, Any]:
    """The direct variant (dipole base) with the kept, shared network Jacobian (see the module).

    Parameters
    ----------
    model : PIRNet
        A dipole-base model.
    b : ndarray, shape (T, N, 3)
        Background-subtracted readings, uT, sensor axes.
    x0 : ndarray, shape (T, 6)
        Starting poses (the dipole LM's estimates).
    iterations : int
        At most this many LM iterations per frame (each at most one network evaluation).
    sigma_uT : float, optional
        Noise sigma for the covariance (default: the rig's).
    batch : int
        Frames per batch.
    tol_mm : float
        A frame stops when its step is below this (mm; angles: this / 100 rad).

    Returns
    -------
    dict
        ``pose`` (T, 6), ``residual_uT`` (T,), ``position_std_mm`` (T,) as
        :func:`magrs.learn.pirnet.localize_direct`, and ``network_evaluations``
        (network rows evaluated, all frames together).
    """
    import torch

    if model.base is not None:
        raise MagrsError("localize_direct_chord: needs a dipole-base PIRNet (a calibrated base: method='lm')")
    sig = model.rig.sensor.noise_uT if sigma_uT is None else float(sigma_uT)
    model.net.eval()
    out = {
        "pose": np.full_like(x0, np.nan),
        "residual_uT": np.full(len(b), np.nan),
        "position_std_mm": np.full(len(b), np.nan),
    }
    workers = min(torch.get_num_threads(), len(b) // MIN_FRAMES_PER_WORKER)
    if workers < 2:
        fm = _Model(model)
        _solve_range(fm, b, x0, out, 0, len(b), batch=batch, iterations=iterations, tol_mm=tol_mm, sigma_uT=sig)
        return {**out, "network_evaluations": fm.n_evals}
    # torch's own threads split each small convolution; whole slices of frames on worker
    # threads with one torch thread each scale better (torch and numpy release the GIL)
    from concurrent.futures import ThreadPoolExecutor

    edges = np.linspace(0, len(b), workers + 1).astype(int)
    models = [_Model(model) for _ in range(workers)]
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with ThreadPoolExecutor(workers) as ex:
            jobs = [
                ex.submit(
                    _solve_range,
                    fm,
                    b,
                    x0,
                    out,
                    int(lo),
                    int(hi),
                    batch=batch,
                    iterations=iterations,
                    tol_mm=tol_mm,
                    sigma_uT=sig,
                )
                for fm, lo, hi in zip(models, edges[:-1], edges[1:])
            ]
            for j in jobs:
                j.result()
    finally:
        torch.set_num_threads(before)
    return {**out, "network_evaluations": sum(fm.n_evals for fm in models)}


def _solve_range(
    fm: _Model,
    b: np.ndarray,
    x0: np.ndarray,
    out: dict[str, np.ndarray],
    lo: int,
    hi: int,
    *,
    batch: int,
    iterations: int,
    tol_mm: float,
    sigma_uT: float,
) -> None:
    """Frames ``lo:hi`` of :func:`localize_direct_chord`, written into ``out`` in place."""
    import torch

    r_max = fm.model.rig.range_uT_axes.reshape(-1)
    with torch.no_grad():
        for s0 in range(lo, hi, batch):
            s1 = min(hi, s0 + batch)
            meas = b[s0:s1].reshape(-1, r_max.size)
            w = (np.isfinite(meas) & (np.abs(meas) < r_max)).astype(np.float64)
            st = _State(fm, np.nan_to_num(meas), w, x0[s0:s1])
            for _ in range(max(1, iterations)):
                if not st.active.any():
                    break
                _iterate(fm, st, tol_mm)
            cov = np.linalg.pinv(st.jtj) * sigma_uT**2
            out["pose"][s0:s1] = np.hstack([st.p, st.u])
            out["residual_uT"][s0:s1] = np.sqrt(st.cost / np.maximum(w.sum(1), 1.0))
            out["position_std_mm"][s0:s1] = np.sqrt(np.maximum(np.trace(cov[:, :3, :3], axis1=1, axis2=2), 0.0))


__all__ = [
    "EPS",
    "RELINEARIZE_MM",
    "SHARE_MM",
    "dipole_with_jacobian",
    "exp_map",
    "localize_direct_chord",
    "tangent_basis",
]
