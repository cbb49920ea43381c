"""Beliefs of a nonlinear robot: iLQR steering, time-varying LQR about it, EKF or UKF covariances.

An edge from a parent's terminal mean ``z̄₀`` to a target position ``p_s`` is planned in three
steps, all in compiled kernels (numba, when installed) over one edge at a time:

1. **Nominal**: iterative LQR (Gauss–Newton DDP, Li & Todorov 2004) on the scenario's LQR cost
   ``Σ_{t<T} e_tᵀQe_t + u_tᵀRu_t + e_TᵀQ_T e_T`` with ``e = x − x_s`` (``x_s``: the target
   position, zero speed, heading toward the target; heading errors wrapped), from a rollout of a
   turn-toward-the-target law, with line search and Levenberg–Marquardt regularisation. The
   nominal keeps within :data:`NOMINAL_LIMIT_SHARE` of the input limits (the rest is room for
   the feedback), honoured by clamping in the forward pass; an input that sits on that limit and
   that the step would push further is taken out of the step (the clamped directions of Tassa,
   Mansard & Todorov's control-limited DDP, 2014). It stops at a relative cost decrease below
   :data:`ILQR_RTOL` (within ~1 % of the converged cost, tested). The same cost as the linear
   planner, solved by the method that is exact for it in one step when the robot is linear (then
   the nominal is the linear planner's mean path).
2. **Policy**: the LQR gains ``K_t`` about the final nominal (unregularised, every input) — the
   time-varying LQR: ``u_t = sat(ū_t + K_t (ẑ_t − z̄_t))``, saturated at the full limits.
3. **Beliefs**: the closed loop of true state and estimate linearised about the nominal, with the
   EKF's Jacobians (``estimator = "ekf"``) or the UKF's statistical linearisation
   (``estimator = "ukf"``: predicted and filtered covariances and gain by the unscented transform
   as filterpy computes them, the joint covariance of true state and estimate with the regression
   matrices of the same sigma points). Means are the nominal (to first order the closed loop's
   mean). Saturation of the feedback is outside the linearisation: the Monte Carlo reports the
   moment error it causes.

Covariances now depend on the edge, so every edge appends its ``T`` rows to the store; rows of
edges that were not kept are dropped at the end of each iteration (:meth:`compact`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from ofdr.belief.closed_loop import closed_loop_blocks
from ofdr.belief.edge_kernels import register as register_edge_kernel
from ofdr.belief.kalman import kalman_update
from ofdr.belief.linear import stationary_root
from ofdr.belief.propagator import BeliefStore, EdgeBeliefs
from ofdr.errors import ScenarioError
from ofdr.problem.model import StateModel
from ofdr.problem.robots import (
    LINEAR,
    NonlinearRobot,
    robot_jacobians,
    robot_measure,
    robot_measure_jacobian,
    robot_step,
    wrap_angle,
)
from ofdr.problem.scenario import RobotModel, Scenario
from ofdr.risk._jit import HAVE_NUMBA, njit

ESTIMATORS = ("ekf", "ukf")
#: The nominal inputs stay within this share of the input limits: the rest is the feedback's
#: room, so that the policy rarely saturates about the nominal and the linearised beliefs hold.
NOMINAL_LIMIT_SHARE = 0.6
#: iLQR iterations per edge at most, and the relative cost decrease at which it stops.
ILQR_MAX_ITER = 12
ILQR_RTOL = 1e-3
#: Merwe scaled sigma points of the UKF (filterpy's ``MerweScaledSigmaPoints``): alpha, beta, kappa.
UKF_ALPHA, UKF_BETA, UKF_KAPPA = 1.0, 2.0, 0.0


# ---------------------------------------------------------------- Z-space model (robot + obstacles)
@njit
def env_step(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, n: int, z: np.ndarray, u: np.ndarray,
             out: np.ndarray) -> None:
    """``out = F(z, u)``: the robot by its model, the obstacle block linearly (``A[n:, n:]``)."""
    nz = z.shape[0]
    if code == LINEAR:
        robot_step(code, fp, A, B, z, u, out)
        return
    robot_step(code, fp, A, B, z[:n], u, out[:n])
    for i in range(n, nz):
        acc = 0.0
        for j in range(n, nz):
            acc += A[i, j] * z[j]
        out[i] = acc


@njit
def env_jacobians(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, n: int, z: np.ndarray,
                  u: np.ndarray, Az: np.ndarray, Bz: np.ndarray) -> None:
    """``Az = ∂F/∂z`` (nz, nz), ``Bz = ∂F/∂u`` (nz, m)."""
    Az[:, :] = A
    Bz[:, :] = B
    if code != LINEAR:
        robot_jacobians(code, fp, A, B, z[:n], u, Az[:n, :n], Bz[:n, :])


@njit
def env_measure(code: int, ip: np.ndarray, C: np.ndarray, landmarks: np.ndarray, n: int, pr: int,
                z: np.ndarray, out: np.ndarray) -> None:
    """``out = h(z)``: the robot's ``pr`` sensor rows by its model, obstacle rows ``C[pr:] z``."""
    if code == LINEAR:
        robot_measure(code, ip, C, landmarks, z, out)
        return
    robot_measure(code, ip, C, landmarks, z[:n], out[:pr])
    for i in range(pr, C.shape[0]):
        acc = 0.0
        for j in range(z.shape[0]):
            acc += C[i, j] * z[j]
        out[i] = acc


@njit
def env_measure_jacobian(code: int, ip: np.ndarray, C: np.ndarray, landmarks: np.ndarray, n: int, pr: int,
                         z: np.ndarray, out: np.ndarray) -> None:
    """``out = ∂h/∂z`` (p, nz)."""
    out[:, :] = C
    if code != LINEAR:
        out[:pr, :] = 0.0
        robot_measure_jacobian(code, ip, C, landmarks, z[:n], out[:pr, :n])


# ---------------------------------------------------------------- steering: iLQR + TV-LQR
@njit
def _clip(a: float, lo: float, hi: float) -> float:
    return lo if a < lo else (hi if a > hi else a)


@njit
def mm_into(A: np.ndarray, B: np.ndarray, out: np.ndarray) -> None:
    """``out = A @ B`` in plain loops: for the few-by-few matrices here a BLAS call costs more than
    the arithmetic."""
    n, k = A.shape
    m = B.shape[1]
    for i in range(n):
        for j in range(m):
            out[i, j] = 0.0
    for i in range(n):
        for l in range(k):
            a = A[i, l]
            if a != 0.0:
                for j in range(m):
                    out[i, j] += a * B[l, j]


@njit
def mmt_into(A: np.ndarray, B: np.ndarray, out: np.ndarray) -> None:
    """``out = A @ B.T`` in plain loops."""
    n, k = A.shape
    m = B.shape[0]
    for i in range(n):
        for j in range(m):
            acc = 0.0
            for l in range(k):
                acc += A[i, l] * B[j, l]
            out[i, j] = acc


@njit
def mm(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A @ B`` (:func:`mm_into` into a new array)."""
    out = np.empty((A.shape[0], B.shape[1]))
    mm_into(A, B, out)
    return out


@njit
def mmt(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A @ B.T`` (:func:`mmt_into` into a new array)."""
    out = np.empty((A.shape[0], B.shape[0]))
    mmt_into(A, B, out)
    return out


@njit
def _chol_inplace(M: np.ndarray, Lc: np.ndarray) -> bool:
    """Cholesky factor of ``M`` into ``Lc`` (lower); False unless ``M`` is positive definite."""
    n = M.shape[0]
    for j in range(n):
        d = M[j, j]
        for k in range(j):
            d -= Lc[j, k] * Lc[j, k]
        if not d > 0.0:
            return False
        Lc[j, j] = math.sqrt(d)
        for i in range(j + 1, n):
            acc = M[i, j]
            for k in range(j):
                acc -= Lc[i, k] * Lc[j, k]
            Lc[i, j] = acc / Lc[j, j]
    return True


@njit
def _chol_apply(Lc: np.ndarray, x: np.ndarray) -> None:
    """``x ← (Lc Lcᵀ)⁻¹ x`` in place (one right-hand side)."""
    n = Lc.shape[0]
    for i in range(n):
        acc = x[i]
        for k in range(i):
            acc -= Lc[i, k] * x[k]
        x[i] = acc / Lc[i, i]
    for i in range(n - 1, -1, -1):
        acc = x[i]
        for k in range(i + 1, n):
            acc -= Lc[k, i] * x[k]
        x[i] = acc / Lc[i, i]


@njit
def chol_solve(M: np.ndarray, Rhs: np.ndarray) -> tuple[bool, np.ndarray]:
    """``M⁻¹ Rhs`` by Cholesky in plain loops; ``(ok, X)`` with ``ok`` False unless ``M`` is
    positive definite."""
    n = M.shape[0]
    Lc = np.zeros((n, n))
    X = Rhs.copy()
    if not _chol_inplace(M, Lc):
        return False, X
    col = np.empty(n)
    for c in range(X.shape[1]):
        for i in range(n):
            col[i] = X[i, c]
        _chol_apply(Lc, col)
        for i in range(n):
            X[i, c] = col[i]
    return True, X


@njit
def _quad_err(x: np.ndarray, xs: np.ndarray, M: np.ndarray, ang: int) -> float:
    """``eᵀ M e`` with ``e = x − xs`` (the heading difference wrapped)."""
    n = x.shape[0]
    c = 0.0
    # The heading difference is wrapped once (the same numbers as wrapping it at every use).
    ea = wrap_angle(x[ang] - xs[ang]) if ang >= 0 else 0.0
    for i in range(n):
        ei = ea if i == ang else x[i] - xs[i]
        for j in range(n):
            ej = ea if j == ang else x[j] - xs[j]
            c += ei * M[i, j] * ej
    return c


@njit
def _rollout(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, x0: np.ndarray, Xref: np.ndarray,
             Uref: np.ndarray, kff: np.ndarray, Kfb: np.ndarray, alpha: float, ulo: np.ndarray,
             uhi: np.ndarray, ang: int, X: np.ndarray, U: np.ndarray) -> None:
    """Forward pass: ``u_t = clip(ū_t + α k_t + K_t (x_t − x̄_t))``; returns nothing (X, U written)."""
    T, m = U.shape
    n = x0.shape[0]
    X[0] = x0
    for t in range(T):
        # The heading difference wrapped once per step (the same numbers as per input).
        da = wrap_angle(X[t, ang] - Xref[t, ang]) if ang >= 0 else 0.0
        for i in range(m):
            v = Uref[t, i] + alpha * kff[t, i]
            for j in range(n):
                d = da if j == ang else X[t, j] - Xref[t, j]
                v += Kfb[t, i, j] * d
            U[t, i] = _clip(v, ulo[i], uhi[i])
        robot_step(code, fp, A, B, X[t], U[t], X[t + 1])


@njit
def _total_cost(X: np.ndarray, U: np.ndarray, xs: np.ndarray, Q: np.ndarray, R: np.ndarray, QT: np.ndarray,
                ang: int) -> float:
    T, m = U.shape
    c = 0.0
    for t in range(T):
        c += _quad_err(X[t], xs, Q, ang)
        for i in range(m):
            for j in range(m):
                c += U[t, i] * R[i, j] * U[t, j]
    return c + _quad_err(X[T], xs, QT, ang)


class BackwardWork(NamedTuple):
    """Scratch of :func:`_backward` (allocated once per edge: the pass runs up to 14 times)."""

    Ax: np.ndarray
    Bu: np.ndarray
    e: np.ndarray
    Vx: np.ndarray
    Vxx: np.ndarray
    Qx: np.ndarray
    Qu: np.ndarray
    VA: np.ndarray
    VB: np.ndarray
    Qxx: np.ndarray
    Qux: np.ndarray
    Quu: np.ndarray
    Lc: np.ndarray
    kf: np.ndarray
    idx: np.ndarray
    Qf: np.ndarray
    Lf: np.ndarray
    col: np.ndarray


@njit
def backward_work(n: int, m: int) -> BackwardWork:
    """A :class:`BackwardWork` for ``n`` states and ``m`` inputs."""
    return BackwardWork(np.empty((n, n)), np.empty((n, m)), np.empty(n), np.empty(n), np.empty((n, n)),
                        np.empty(n), np.empty(m), np.empty((n, n)), np.empty((n, m)), np.empty((n, n)),
                        np.empty((m, n)), np.empty((m, m)), np.zeros((m, m)), np.empty(m),
                        np.empty(m, dtype=np.int64), np.empty((m, m)), np.zeros((m, m)), np.empty(m))


@njit
def _backward(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, X: np.ndarray, U: np.ndarray,
              xs: np.ndarray, Q: np.ndarray, R: np.ndarray, QT: np.ndarray, mu: float, ulo: np.ndarray,
              uhi: np.ndarray, ang: int, kff: np.ndarray, Kfb: np.ndarray, W: BackwardWork) -> bool:
    """Gauss–Newton backward pass with clamped inputs; False if ``Q_uu`` is not positive definite.

    All in plain loops over preallocated scratch ``W`` (:class:`BackwardWork`; the matrices are
    2-4 wide: allocation and BLAS calls would cost more than the arithmetic).
    """
    T, m = U.shape
    n = X.shape[1]
    Ax, Bu, e, Vx, Vxx, Qx, Qu, VA, VB = W.Ax, W.Bu, W.e, W.Vx, W.Vxx, W.Qx, W.Qu, W.VA, W.VB
    Qxx, Qux, Quu, Lc, kf, idx, Qf, Lf, col = W.Qxx, W.Qux, W.Quu, W.Lc, W.kf, W.idx, W.Qf, W.Lf, W.col
    for i in range(n):
        e[i] = X[T, i] - xs[i]
    if ang >= 0:
        e[ang] = wrap_angle(e[ang])
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += QT[i, j] * e[j]
            Vxx[i, j] = QT[i, j]
        Vx[i] = acc
    for t in range(T - 1, -1, -1):
        robot_jacobians(code, fp, A, B, X[t], U[t], Ax, Bu)
        for i in range(n):
            e[i] = X[t, i] - xs[i]
        if ang >= 0:
            e[ang] = wrap_angle(e[ang])
        for i in range(n):
            acc = 0.0
            for j in range(n):
                acc += Q[i, j] * e[j] + Ax[j, i] * Vx[j]
            Qx[i] = acc
        for a in range(m):
            acc = 0.0
            for b in range(m):
                acc += R[a, b] * U[t, b]
            for j in range(n):
                acc += Bu[j, a] * Vx[j]
            Qu[a] = acc
        for i in range(n):
            for j in range(n):
                acc = 0.0
                for k in range(n):
                    acc += Vxx[i, k] * Ax[k, j]
                VA[i, j] = acc
            for a in range(m):
                acc = 0.0
                for k in range(n):
                    acc += Vxx[i, k] * Bu[k, a]
                VB[i, a] = acc
        for i in range(n):
            for j in range(n):
                acc = Q[i, j]
                for k in range(n):
                    acc += Ax[k, i] * VA[k, j]
                Qxx[i, j] = acc
        for a in range(m):
            for j in range(n):
                acc = 0.0
                for k in range(n):
                    acc += Bu[k, a] * VA[k, j]
                Qux[a, j] = acc
            for b in range(m):
                acc = R[a, b]
                for k in range(n):
                    acc += Bu[k, a] * VB[k, b]
                Quu[a, b] = acc
            Quu[a, a] += mu
        if not _chol_inplace(Quu, Lc):
            return False
        for a in range(m):
            kf[a] = -Qu[a]
        _chol_apply(Lc, kf)
        # Free inputs: not on a limit that the unconstrained step would push further.
        nf = 0
        for a in range(m):
            if not ((U[t, a] >= uhi[a] and kf[a] > 0) or (U[t, a] <= ulo[a] and kf[a] < 0)):
                idx[nf] = a
                nf += 1
        for a in range(m):
            kff[t, a] = 0.0
            for j in range(n):
                Kfb[t, a, j] = 0.0
        if nf:
            Qs = Qf[:nf, :nf]
            Ls = Lf[:nf, :nf]
            for a in range(nf):
                for b in range(nf):
                    Qs[a, b] = Quu[idx[a], idx[b]]
            _chol_inplace(Qs, Ls)
            cs = col[:nf]
            for c in range(n + 1):
                for a in range(nf):
                    cs[a] = -(Qu[idx[a]] if c == 0 else Qux[idx[a], c - 1])
                _chol_apply(Ls, cs)
                for a in range(nf):
                    if c == 0:
                        kff[t, idx[a]] = cs[a]
                    else:
                        Kfb[t, idx[a], c - 1] = cs[a]
        k, K = kff[t], Kfb[t]
        # Vx = Qx + Kᵀ Quu k + Kᵀ Qu + Quxᵀ k;  Vxx = Qxx + Kᵀ Quu K + Kᵀ Qux + Quxᵀ K.
        for a in range(m):
            acc = Qu[a]
            for b in range(m):
                acc += Quu[a, b] * k[b]
            kf[a] = acc  # Quu k + Qu
        for i in range(n):
            acc = Qx[i]
            for a in range(m):
                acc += K[a, i] * kf[a] + Qux[a, i] * k[a]
            Vx[i] = acc
        for i in range(n):
            for j in range(i, n):
                acc = Qxx[i, j]
                for a in range(m):
                    acc += K[a, i] * Qux[a, j] + Qux[a, i] * K[a, j]
                    for b in range(m):
                        acc += K[a, i] * Quu[a, b] * K[b, j]
                Vxx[i, j] = acc
                Vxx[j, i] = acc
    return True


@njit
def _initial_controls(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, x0: np.ndarray, ps: np.ndarray,
                      ulo: np.ndarray, uhi: np.ndarray, U: np.ndarray) -> None:
    """A first guess: turn toward the target and drive at the speed that reaches it in time."""
    T = U.shape[0]
    U[:, :] = 0.0
    if code == LINEAR:
        return
    x = x0.copy()
    nxt = np.empty_like(x)
    dt = fp[0]
    for t in range(T):
        dx, dy = ps[0] - x[0], ps[1] - x[1]
        err = wrap_angle(math.atan2(dy, dx) - x[2])
        dist = math.sqrt(dx * dx + dy * dy)
        left = max(T - t, 1) * dt
        if code == 1:  # unicycle (v, ω)
            U[t, 1] = _clip(err / max(dt * max(T / 3.0, 1.0), dt), ulo[1], uhi[1])
            U[t, 0] = _clip(dist * math.cos(err) / left, ulo[0], uhi[0])
        else:  # bicycle (a, δ)
            vdes = dist * math.cos(err) / left
            U[t, 0] = _clip((vdes - x[3]) / dt, ulo[0], uhi[0])
            w = err / max(dt * max(T / 3.0, 1.0), dt)
            v = x[3] if abs(x[3]) > 1e-3 else 1e-3
            U[t, 1] = _clip(math.atan(w * fp[1] / v), ulo[1], uhi[1])
        robot_step(code, fp, A, B, x, U[t], nxt)
        x[:] = nxt


@njit
def steer_edge(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, x0: np.ndarray, ps: np.ndarray,
               Q: np.ndarray, R: np.ndarray, QT: np.ndarray, ulo: np.ndarray, uhi: np.ndarray, ang: int,
               X: np.ndarray, U: np.ndarray, Kfb: np.ndarray) -> int:
    """Nominal ``X (T+1, n)``, ``U (T, m)`` and TV-LQR gains ``Kfb (T, m, n)`` of one edge.

    Returns the number of iLQR iterations taken.
    """
    T, m = U.shape
    n = x0.shape[0]
    xs = np.zeros(n)
    xs[0], xs[1] = ps[0], ps[1]
    if ang >= 0:
        xs[ang] = math.atan2(ps[1] - x0[1], ps[0] - x0[0])
    kff = np.zeros((T, m))
    Xn = np.empty((T + 1, n))
    Un = np.empty((T, m))
    W = backward_work(n, m)
    _initial_controls(code, fp, A, B, x0, ps, ulo, uhi, U)
    Kfb[:] = 0.0
    _rollout(code, fp, A, B, x0, X, U, kff, Kfb, 0.0, ulo, uhi, ang, X, U)
    J = _total_cost(X, U, xs, Q, R, QT, ang)
    mu = 0.0
    it = 0
    for _ in range(ILQR_MAX_ITER):
        it += 1
        if not _backward(code, fp, A, B, X, U, xs, Q, R, QT, mu, ulo, uhi, ang, kff, Kfb, W):
            mu = max(1e-6, 10.0 * mu)
            continue
        accepted = False
        alpha = 1.0
        for _ in range(8):
            _rollout(code, fp, A, B, x0, X, U, kff, Kfb, alpha, ulo, uhi, ang, Xn, Un)
            Jn = _total_cost(Xn, Un, xs, Q, R, QT, ang)
            if Jn < J:
                accepted = True
                break
            alpha *= 0.3
        if not accepted:
            if mu >= 1e6:
                break
            mu = max(1e-6, 10.0 * mu)
            continue
        X[:] = Xn
        U[:] = Un
        done = J - Jn <= ILQR_RTOL * max(J, 1e-300)
        J = Jn
        mu = mu * 0.1 if mu > 1e-6 else 0.0
        if done:
            break
    # The policy: the unregularised LQR gains about the final nominal, on every input (the
    # nominal keeps a margin from the limits, so the feedback has room).
    free_lo = np.full(m, -np.inf)
    free_hi = np.full(m, np.inf)
    if not _backward(code, fp, A, B, X, U, xs, Q, R, QT, 0.0, free_lo, free_hi, ang, kff, Kfb, W):
        _backward(code, fp, A, B, X, U, xs, Q, R, QT, max(mu, 1e-6), free_lo, free_hi, ang, kff, Kfb, W)
    return it


# ---------------------------------------------------------------- beliefs: EKF / UKF about the nominal
@njit
def _closed_loop_cov(Az: np.ndarray, Bz: np.ndarray, Cz: np.ndarray, Kz: np.ndarray, L: np.ndarray,
                     Gz: np.ndarray, Hz: np.ndarray, noise: np.ndarray, Pi: np.ndarray) -> np.ndarray:
    """``Ā Π Āᵀ + Ḡ N Ḡᵀ`` of the linearised closed loop (the blocks of
    :func:`ofdr.belief.closed_loop.closed_loop`, from this module's products)."""
    LC = mm(L, Cz)
    Ab, Gb = closed_loop_blocks(Az, mm(Bz, Kz), LC, mm(LC, Az), Gz, mm(LC, Gz), mm(L, Hz))
    out = mmt(mm(Ab, Pi), Ab) + mmt(mm(Gb, noise), Gb)
    return 0.5 * (out + out.T)  # type: ignore[no-any-return, unused-ignore]  # numpy arithmetic is Any


@njit
def ekf_predict_update(Az: np.ndarray, S: np.ndarray, GWG: np.ndarray, Cz: np.ndarray,
                       HVH: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """EKF covariance step: ``S⁻ = A S Aᵀ + GWGᵀ``, then the gain and the Joseph-form update with
    the sensor Jacobian ``Cz`` (as :func:`ofdr.belief.kalman.kalman_update`). Returns ``(L, S⁺)``."""
    Sp = mmt(mm(Az, S), Az) + GWG
    Sp = 0.5 * (Sp + Sp.T)
    CS = mm(Cz, Sp)
    _, X = chol_solve(mmt(CS, Cz) + HVH, CS)
    L = X.T.copy()
    IKC = np.eye(Az.shape[0]) - mm(L, Cz)
    Snew = mmt(mm(IKC, Sp), IKC) + mmt(mm(L, HVH), L)
    return L, 0.5 * (Snew + Snew.T)


@njit
def ekf_edge(code: int, fp: np.ndarray, ip: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray,
             landmarks: np.ndarray, n: int, pr: int, Gz: np.ndarray, Hz: np.ndarray, GWG: np.ndarray,
             HVH: np.ndarray, noise: np.ndarray, Z: np.ndarray, U: np.ndarray, Kz: np.ndarray,
             Pi0: np.ndarray, S0: np.ndarray, Pi_out: np.ndarray, S_out: np.ndarray,
             L_out: np.ndarray) -> None:
    """Per-step ``Π, S, L`` of one edge under the EKF linearised about the nominal ``Z, U``."""
    T = U.shape[0]
    nz = Z.shape[1]
    p = C.shape[0]
    Az = np.empty((nz, nz))
    Bz = np.empty((nz, U.shape[1]))
    Cz = np.empty((p, nz))
    Pi, S = Pi0, S0
    for t in range(T):
        env_jacobians(code, fp, A, B, n, Z[t], U[t], Az, Bz)
        env_measure_jacobian(code, ip, C, landmarks, n, pr, Z[t + 1], Cz)
        L, S = ekf_predict_update(Az, S, GWG, Cz, HVH)
        Pi = _closed_loop_cov(Az, Bz, Cz, Kz[t], L, Gz, Hz, noise, Pi)
        Pi_out[t] = Pi
        S_out[t] = S
        L_out[t] = L


@njit
def ukf_weights(nz: int) -> tuple[float, np.ndarray, np.ndarray]:
    """Merwe scaled sigma-point weights ``(λ, Wm (2nz+1,), Wc (2nz+1,))``."""
    lam = UKF_ALPHA * UKF_ALPHA * (nz + UKF_KAPPA) - nz
    Wm = np.full(2 * nz + 1, 0.5 / (nz + lam))
    Wc = Wm.copy()
    Wm[0] = lam / (nz + lam)
    Wc[0] = lam / (nz + lam) + (1.0 - UKF_ALPHA * UKF_ALPHA + UKF_BETA)
    return lam, Wm, Wc


@njit
def _sigma_points(x: np.ndarray, P: np.ndarray, lam: float) -> np.ndarray:
    """``2 nz + 1`` sigma points (rows): ``x``, ``x ± columns of chol((nz + λ) P)``."""
    nz = x.shape[0]
    M = (nz + lam) * P
    # A jitter keeps the factor defined for a singular P (a state known exactly).
    Lc = np.linalg.cholesky(M + 1e-15 * (np.trace(M) / nz + 1e-300) * np.eye(nz))
    X = np.empty((2 * nz + 1, nz))
    X[0] = x
    for k in range(nz):
        X[k + 1] = x + Lc[:, k]
        X[nz + k + 1] = x - Lc[:, k]
    return X


@njit
def _ut_mean(Y: np.ndarray, Wm: np.ndarray, ang_mask: np.ndarray) -> np.ndarray:
    """Weighted mean of rows, angles averaged as wrapped differences from the first row."""
    d = Y.shape[1]
    out = np.zeros(d)
    for j in range(d):
        if ang_mask[j]:
            acc = 0.0
            for i in range(Y.shape[0]):
                acc += Wm[i] * wrap_angle(Y[i, j] - Y[0, j])
            out[j] = Y[0, j] + acc
        else:
            acc = 0.0
            for i in range(Y.shape[0]):
                acc += Wm[i] * Y[i, j]
            out[j] = acc
    return out


@njit
def _residuals(Y: np.ndarray, mean: np.ndarray, ang_mask: np.ndarray) -> np.ndarray:
    D = Y - mean
    for j in range(Y.shape[1]):
        if ang_mask[j]:
            for i in range(Y.shape[0]):
                D[i, j] = wrap_angle(D[i, j])
    return D  # type: ignore[no-any-return, unused-ignore]  # numpy arithmetic is Any


@njit
def ukf_predict(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, n: int, GWG: np.ndarray,
                x: np.ndarray, S: np.ndarray, u: np.ndarray, ang_z: np.ndarray, lam: float, Wm: np.ndarray,
                Wc: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The UKF's prediction about ``x``: sigma points ``Xs``, their images ``Fs``, the predicted
    mean ``x⁻``, residuals ``Df = Fs − x⁻`` and covariance ``S⁻`` (process noise included)."""
    Xs = _sigma_points(x, S, lam)
    Fs = np.empty_like(Xs)
    for i in range(Xs.shape[0]):
        env_step(code, fp, A, B, n, Xs[i], u, Fs[i])
    fbar = _ut_mean(Fs, Wm, ang_z)
    Df = _residuals(Fs, fbar, ang_z)
    Sp = (Df.T * Wc) @ Df + GWG
    return Xs, fbar, Df, 0.5 * (Sp + Sp.T)


@njit
def ukf_filter_step(code: int, fp: np.ndarray, ip: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray,
                    landmarks: np.ndarray, n: int, pr: int, GWG: np.ndarray, HVH: np.ndarray, x: np.ndarray,
                    S: np.ndarray, u: np.ndarray, ang_z: np.ndarray, ang_y: np.ndarray, lam: float,
                    Wm: np.ndarray, Wc: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                             np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One UKF predict + update step about ``x`` (filterpy's: the update draws sigma points afresh
    from the predicted mean and covariance): what a flight needs. Returns ``S⁺, L, x⁻, ŷ`` (the
    filtered covariance, the gain, the predicted state and measurement means) and, for
    :func:`ukf_step`, ``Xs, Df, S⁻, Pxy`` (the prediction's sigma points and residuals, the
    predicted covariance, the cross covariance)."""
    p = C.shape[0]
    Xs, fbar, Df, Sp = ukf_predict(code, fp, A, B, n, GWG, x, S, u, ang_z, lam, Wm, Wc)
    # The update draws sigma points afresh from the prediction (as filterpy does: the cross
    # covariance then includes the process noise).
    Xp = _sigma_points(fbar, Sp, lam)
    Ys = np.empty((Xs.shape[0], p))
    for i in range(Xs.shape[0]):
        env_measure(code, ip, C, landmarks, n, pr, Xp[i], Ys[i])
    ybar = _ut_mean(Ys, Wm, ang_y)
    Dy = _residuals(Ys, ybar, ang_y)
    Dp = _residuals(Xp, fbar, ang_z)
    Pyy = (Dy.T * Wc) @ Dy + HVH
    Pxy = (Dp.T * Wc) @ Dy
    L = np.linalg.solve(Pyy.T, Pxy.T).T
    Snew = Sp - L @ Pyy @ L.T
    Snew = 0.5 * (Snew + Snew.T)
    return Snew, L, fbar, ybar, Xs, Df, Sp, Pxy


@njit
def ukf_step(code: int, fp: np.ndarray, ip: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray,
             landmarks: np.ndarray, n: int, pr: int, GWG: np.ndarray, HVH: np.ndarray, x: np.ndarray,
             S: np.ndarray, u: np.ndarray, ang_z: np.ndarray, ang_y: np.ndarray, lam: float, Wm: np.ndarray,
             Wc: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`ukf_filter_step` and the regression (statistical linearisation) matrices of the
    dynamics and the sensor the planner's beliefs need. Returns ``S⁺, L, Ã, C̃, x⁻, ŷ``.

    A flight needs no ``Ã, C̃``: their two pseudo-inverses cost three quarters of the step, so
    flights call :func:`ukf_filter_step` (the same ``S⁺, L, x⁻, ŷ``, bit for bit)."""
    Snew, L, fbar, ybar, Xs, Df, Sp, Pxy = ukf_filter_step(code, fp, ip, A, B, C, landmarks, n, pr, GWG,
                                                            HVH, x, S, u, ang_z, ang_y, lam, Wm, Wc)
    Dx = _residuals(Xs, x, ang_z)
    Pxf = (Dx.T * Wc) @ Df
    At = (np.linalg.pinv(S) @ Pxf).T
    Ct = (np.linalg.pinv(Sp) @ Pxy).T
    return Snew, L, At, Ct, fbar, ybar


@njit
def ukf_edge(code: int, fp: np.ndarray, ip: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray,
             landmarks: np.ndarray, n: int, pr: int, Gz: np.ndarray, Hz: np.ndarray, GWG: np.ndarray,
             HVH: np.ndarray, noise: np.ndarray, Z: np.ndarray, U: np.ndarray, Kz: np.ndarray,
             Pi0: np.ndarray, S0: np.ndarray, ang_z: np.ndarray, ang_y: np.ndarray, Pi_out: np.ndarray,
             S_out: np.ndarray, L_out: np.ndarray) -> None:
    """Per-step ``Π, S, L`` of one edge with the UKF about the nominal (see :func:`ukf_step`)."""
    T = U.shape[0]
    nz = Z.shape[1]
    lam, Wm, Wc = ukf_weights(nz)
    Az = np.empty((nz, nz))
    Bz = np.empty((nz, U.shape[1]))
    Pi, S = Pi0, S0
    for t in range(T):
        env_jacobians(code, fp, A, B, n, Z[t], U[t], Az, Bz)
        S, L, At, Ct, _, _ = ukf_step(code, fp, ip, A, B, C, landmarks, n, pr, GWG, HVH, Z[t], S, U[t],
                                ang_z, ang_y, lam, Wm, Wc)
        Pi = _closed_loop_cov(At, Bz, Ct, Kz[t], L, Gz, Hz, noise, Pi)
        Pi_out[t] = Pi
        S_out[t] = S
        L_out[t] = L


class EdgeKernel(NamedTuple):
    """Everything the one-edge kernels need, packed once per planner (:meth:`KernelModel.edge_kernel`).

    The Z-space model of :class:`KernelModel`, the robot blocks ``Ar (n, n)``, ``Br (n, m)``, the
    LQR weights, the nominal's input limits (:data:`NOMINAL_LIMIT_SHARE` of the full ones), the
    estimator (``ukf``) and the horizon ``T``. It is also the type by which the compiled planner
    loop picks this propagator's kernels (:mod:`ofdr.planning.compiled`).
    """

    code: int
    fp: np.ndarray
    ip: np.ndarray
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    landmarks: np.ndarray
    n: int
    pr: int
    Gz: np.ndarray
    Hz: np.ndarray
    GWG: np.ndarray
    HVH: np.ndarray
    noise: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    QT: np.ndarray
    ulo: np.ndarray
    uhi: np.ndarray
    ang: int
    ang_z: np.ndarray
    ang_y: np.ndarray
    ukf: bool
    T: int
    Ar: np.ndarray
    Br: np.ndarray


@njit
def nominal_edge(E: EdgeKernel, z0: np.ndarray, ps: np.ndarray, means: np.ndarray, U: np.ndarray,
                 K: np.ndarray) -> int:
    """The nominal of one edge from ``z0 (nz,)`` to the target position ``ps (2,)``: means
    ``(T + 1, nz)`` (the obstacle block by its linear model), inputs ``U (T, m)`` and the Z-space
    TV-LQR gains ``K (T, m, nz)`` (zero on the obstacle block). Returns the iLQR iterations."""
    T = E.T
    n = E.n
    nz = z0.shape[0]
    X = np.empty((T + 1, n))
    Kr = np.empty((T, U.shape[1], n))
    it = steer_edge(E.code, E.fp, E.Ar, E.Br, z0[:n].copy(), ps, E.Q, E.R, E.QT, E.ulo, E.uhi, E.ang,
                    X, U, Kr)
    means[:, :n] = X
    means[0] = z0
    nxt = np.empty(nz)
    for t in range(T):
        env_step(E.code, E.fp, E.A, E.B, n, means[t], U[t], nxt)
        for i in range(n, nz):
            means[t + 1, i] = nxt[i]
    K[:] = 0.0
    K[:, :, :n] = Kr
    return it


@njit
def edge_beliefs(E: EdgeKernel, means: np.ndarray, U: np.ndarray, K: np.ndarray, Pi0: np.ndarray,
                 S0: np.ndarray, Pi_out: np.ndarray, S_out: np.ndarray, L_out: np.ndarray) -> None:
    """Per-step ``Π (T, 2nz, 2nz)``, ``S (T, nz, nz)`` and ``L (T, nz, p)`` of one edge about its
    nominal (:func:`nominal_edge`), from the parent's terminal ``Π0``, ``S0``: EKF or UKF."""
    if E.ukf:
        ukf_edge(E.code, E.fp, E.ip, E.A, E.B, E.C, E.landmarks, E.n, E.pr, E.Gz, E.Hz, E.GWG, E.HVH,
                 E.noise, means, U, K, Pi0, S0, E.ang_z, E.ang_y, Pi_out, S_out, L_out)
    else:
        ekf_edge(E.code, E.fp, E.ip, E.A, E.B, E.C, E.landmarks, E.n, E.pr, E.Gz, E.Hz, E.GWG, E.HVH,
                 E.noise, means, U, K, Pi0, S0, Pi_out, S_out, L_out)


@njit
def propagate_edges(E: EdgeKernel, start_means: np.ndarray, start_Pi: np.ndarray, start_S: np.ndarray,
                    targets: np.ndarray, means: np.ndarray, U_out: np.ndarray, K_out: np.ndarray,
                    Pi_out: np.ndarray, S_out: np.ndarray, L_out: np.ndarray) -> None:
    """A batch of edges: nominal means ``(N, T+1, nz)``, inputs, Z-space gains and covariances
    (:func:`nominal_edge`, then :func:`edge_beliefs`, per edge)."""
    N = means.shape[0]
    for e in range(N):
        z0 = start_means[e if start_means.shape[0] > 1 else 0]
        ps = targets[e if targets.shape[0] > 1 else 0]
        nominal_edge(E, z0, ps, means[e], U_out[e], K_out[e])
        k = e if start_Pi.shape[0] > 1 else 0
        edge_beliefs(E, means[e], U_out[e], K_out[e], start_Pi[k], start_S[k], Pi_out[e], S_out[e],
                     L_out[e])


@njit
def _loop_nominal(kern: EdgeKernel, m0: np.ndarray, k0: int, px: float, py: float, means: np.ndarray,
                  keys: np.ndarray, U: np.ndarray, K: np.ndarray) -> int:
    """The compiled loop's :func:`~ofdr.belief.edge_kernels.edge_nominal`: the edge's own rows
    ``0..T`` (row 0 the parent's terminal belief, see :func:`_loop_beliefs`)."""
    ps = np.empty(2)
    ps[0] = px
    ps[1] = py
    nominal_edge(kern, m0, ps, means, U, K)
    for t in range(keys.shape[0]):
        keys[t] = t
    return 0


@njit
def _loop_beliefs(kern: EdgeKernel, Pi0: np.ndarray, S0: np.ndarray, means: np.ndarray, U: np.ndarray,
                  K: np.ndarray, Pi: np.ndarray, Sf: np.ndarray, Lg: np.ndarray) -> int:
    """The compiled loop's :func:`~ofdr.belief.edge_kernels.edge_beliefs` (the parent's belief in
    row 0, the edge's steps in rows ``1..T``)."""
    Pi[0] = Pi0
    Sf[0] = S0
    Lg[0] = 0.0
    edge_beliefs(kern, means, U, K, Pi0, S0, Pi[1:], Sf[1:], Lg[1:])
    return 0


@njit
def _loop_rows_needed(kern: EdgeKernel, T: int, max_depth: int, rows: int) -> int:
    # A new node's edge takes T rows; a rewire overwrites the rows its nodes own.
    return rows + T


register_edge_kernel(EdgeKernel, _loop_nominal, _loop_beliefs, _loop_rows_needed, True)


# ---------------------------------------------------------------- flying it: the online filters
@njit
def env_step_batch(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, n: int, Z: np.ndarray,
                   U: np.ndarray, out: np.ndarray) -> None:
    """``out[r] = F(Z[r], U[r])`` for every rollout ``r`` (rows)."""
    for r in range(Z.shape[0]):
        env_step(code, fp, A, B, n, Z[r], U[r], out[r])


@njit
def env_measure_batch(code: int, ip: np.ndarray, C: np.ndarray, landmarks: np.ndarray, n: int, pr: int,
                      Z: np.ndarray, out: np.ndarray) -> None:
    """``out[r] = h(Z[r])`` for every rollout ``r`` (rows)."""
    for r in range(Z.shape[0]):
        env_measure(code, ip, C, landmarks, n, pr, Z[r], out[r])


@njit
def policy_into(zbar: np.ndarray, ubar: np.ndarray, K: np.ndarray, ulo: np.ndarray, uhi: np.ndarray,
                ang_z: np.ndarray, zh: np.ndarray, u_out: np.ndarray) -> None:
    """``u_out = sat(ū + K (ẑ − z̄))``, the heading difference wrapped (a linear robot's affine
    policy ``K ẑ + k`` is ``z̄ = 0``, ``ū = k`` and infinite limits)."""
    m, nz = K.shape
    for i in range(m):
        acc = ubar[i]
        for j in range(nz):
            d = zh[j] - zbar[j]
            if ang_z[j]:
                d = wrap_angle(d)
            acc += K[i, j] * d
        u_out[i] = _clip(acc, ulo[i], uhi[i])


@njit
def policy_batch(zbar: np.ndarray, ubar: np.ndarray, K: np.ndarray, ulo: np.ndarray, uhi: np.ndarray,
                 ang_z: np.ndarray, Zh: np.ndarray, out: np.ndarray) -> None:
    """``out[r] = sat(ū + K (Ẑ[r] − z̄))`` for every row (:func:`policy_into`)."""
    for r in range(Zh.shape[0]):
        policy_into(zbar, ubar, K, ulo, uhi, ang_z, Zh[r], out[r])


@njit
def filter_batch(code: int, fp: np.ndarray, ip: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray,
                 landmarks: np.ndarray, n: int, pr: int, GWG: np.ndarray, HVH: np.ndarray, ang_z: np.ndarray,
                 ang_y: np.ndarray, ukf: bool, Zh: np.ndarray, S: np.ndarray, U: np.ndarray, Y: np.ndarray,
                 measured: bool, L_out: np.ndarray) -> None:
    """The online filter of every rollout, in place: the EKF with Jacobians at the estimate
    (``ukf`` False) or the UKF (the transform planning used); angle innovations wrapped.

    Parameters
    ----------
    Zh : numpy.ndarray, shape (R, nz)
        Estimates (updated).
    S : numpy.ndarray, shape (R, nz, nz)
        Filter covariances (updated).
    U : numpy.ndarray, shape (R, m)
        The inputs applied.
    Y : numpy.ndarray, shape (R, p)
        The measurements taken after the step (ignored unless ``measured``).
    measured : bool
        False: a dropout, the filter only predicts.
    L_out : numpy.ndarray, shape (R, nz, p)
        The gains applied (zeros after a prediction only).
    """
    R, nz = Zh.shape
    p = C.shape[0]
    m = U.shape[1]
    Az = np.empty((nz, nz))
    Bz = np.empty((nz, m))
    Cz = np.empty((p, nz))
    xp = np.empty(nz)
    yp = np.empty(p)
    innov = np.empty(p)
    lam, Wm, Wc = ukf_weights(nz)
    for r in range(R):
        if ukf and measured:
            Snew, L, fb, yb, _, _, _, _ = ukf_filter_step(code, fp, ip, A, B, C, landmarks, n, pr, GWG, HVH,
                                                          Zh[r].copy(), S[r].copy(), U[r], ang_z, ang_y, lam,
                                                          Wm, Wc)
            xp[:] = fb
            yp[:] = yb
        elif ukf:  # a prediction only
            _, fb, _, Snew = ukf_predict(code, fp, A, B, n, GWG, Zh[r].copy(), S[r].copy(), U[r], ang_z,
                                         lam, Wm, Wc)
            xp[:] = fb
            L = np.zeros((nz, p))
        else:
            env_jacobians(code, fp, A, B, n, Zh[r], U[r], Az, Bz)
            env_step(code, fp, A, B, n, Zh[r], U[r], xp)
            if measured:
                env_measure_jacobian(code, ip, C, landmarks, n, pr, xp, Cz)
                env_measure(code, ip, C, landmarks, n, pr, xp, yp)
                L, Snew = ekf_predict_update(Az, S[r], GWG, Cz, HVH)
            else:
                Snew = mmt(mm(Az, S[r]), Az) + GWG
                Snew = 0.5 * (Snew + Snew.T)
                L = np.zeros((nz, p))
        if measured:
            for i in range(p):
                d = Y[r, i] - yp[i]
                innov[i] = wrap_angle(d) if ang_y[i] else d
            for j in range(nz):
                acc = xp[j]
                for i in range(p):
                    acc += L[j, i] * innov[i]
                Zh[r, j] = acc
        else:
            Zh[r] = xp
        S[r] = Snew
        L_out[r] = L


@njit
def fly_step(code: int, fp: np.ndarray, ip: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray,
             landmarks: np.ndarray, n: int, pr: int, GWG: np.ndarray, HVH: np.ndarray, ulo: np.ndarray,
             uhi: np.ndarray, ang: int, ang_z: np.ndarray, ang_y: np.ndarray, ukf: bool, zbar: np.ndarray,
             ubar: np.ndarray, K: np.ndarray, Z: np.ndarray, Zh: np.ndarray, S: np.ndarray, w: np.ndarray,
             v: np.ndarray) -> None:
    """One step of ``R`` rollouts of the nonlinear closed loop, in place: the policy
    :func:`policy_batch`, the truth ``z⁺ = F(z, u) + w``, the measurement ``y = h(z⁺) + v`` and
    the online filter :func:`filter_batch`.

    Parameters
    ----------
    zbar : numpy.ndarray, shape (nz,)
    ubar : numpy.ndarray, shape (m,)
    K : numpy.ndarray, shape (m, nz)
    Z, Zh : numpy.ndarray, shape (R, nz)
        True states and estimates (updated).
    S : numpy.ndarray, shape (R, nz, nz)
        Each rollout's filter covariance (updated).
    w : numpy.ndarray, shape (R, nz)
        Process noise as it enters the state, ``G w``.
    v : numpy.ndarray, shape (R, p)
        Measurement noise as it enters, ``H v``.
    """
    R, nz = Z.shape
    U = np.empty((R, ubar.shape[0]))
    policy_batch(zbar, ubar, K, ulo, uhi, ang_z, Zh, U)
    nxt = np.empty_like(Z)
    env_step_batch(code, fp, A, B, n, Z, U, nxt)
    Z[:, :] = nxt + w
    Y = np.empty((R, C.shape[0]))
    env_measure_batch(code, ip, C, landmarks, n, pr, Z, Y)
    Y += v
    filter_batch(code, fp, ip, A, B, C, landmarks, n, pr, GWG, HVH, ang_z, ang_y, ukf, Zh, S, U, Y, True,
                 np.empty((R, nz, C.shape[0])))


@dataclass(frozen=True, eq=False)
class KernelModel:
    """A :class:`StateModel` packed as the kernels take it (one home for the packing).

    ``code`` is the robot's kernel code (:data:`~ofdr.problem.robots.LINEAR` for a linear robot
    run through this path); ``A, B, C`` the Z-space matrices (their robot blocks unused unless
    linear); ``pr`` the robot's sensor rows; ``ang`` the heading index (-1: none); ``ang_z``,
    ``ang_y`` the angle components of ``Z`` and of the measurement.
    """

    code: int
    fp: np.ndarray
    ip: np.ndarray
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    landmarks: np.ndarray
    n: int
    pr: int
    G: np.ndarray
    H: np.ndarray
    GWG: np.ndarray
    HVH: np.ndarray
    noise: np.ndarray
    ulo: np.ndarray
    uhi: np.ndarray
    ang: int
    ang_z: np.ndarray
    ang_y: np.ndarray

    @classmethod
    def of(cls, model: StateModel, dt: float = 0.1) -> KernelModel:
        robot = model.robot
        nz, n, p = model.nz, model.n_robot, model.C.shape[0]
        m = model.B.shape[1]
        ang_z = np.zeros(nz, dtype=bool)
        ang_y = np.zeros(p, dtype=bool)
        if robot is not None:
            code, fp, ip, lm, pr = robot.code, robot.fp, robot.ip, robot.landmarks, robot.p
            ulo, uhi, ang = robot.input_low, robot.input_high, robot.heading_index
            ang_z[ang] = True
            ang_y[:pr] = robot.angle_rows
        else:
            code, fp, ip, pr = LINEAR, np.array([dt, 1.0]), np.zeros(2, dtype=np.int64), p
            lm = np.zeros((0, 2))
            ulo, uhi, ang = np.full(m, -np.inf), np.full(m, np.inf), -1
        q = model.G.shape[1]
        noise = np.zeros((q + model.H.shape[1],) * 2)
        noise[:q, :q] = model.W
        noise[q:, q:] = model.V
        c = np.ascontiguousarray
        return cls(code=code, fp=c(fp, dtype=float), ip=c(ip, dtype=np.int64), A=c(model.A), B=c(model.B),
                   C=c(model.C), landmarks=c(lm, dtype=float), n=n, pr=pr, G=c(model.G), H=c(model.H),
                   GWG=model.G @ model.W @ model.G.T, HVH=model.H @ model.V @ model.H.T, noise=noise,
                   ulo=c(ulo, dtype=float), uhi=c(uhi, dtype=float), ang=ang, ang_z=ang_z, ang_y=ang_y)

    def edge_kernel(self, Q: np.ndarray, R: np.ndarray, QT: np.ndarray, ukf: bool, T: int) -> EdgeKernel:
        """This model packed for the one-edge kernels (:class:`EdgeKernel`) with the steering
        weights, the estimator and the horizon."""
        n = self.n
        c = np.ascontiguousarray
        return EdgeKernel(
            code=int(self.code), fp=self.fp, ip=self.ip, A=self.A, B=self.B, C=self.C,
            landmarks=self.landmarks, n=int(n), pr=int(self.pr), Gz=c(self.G), Hz=c(self.H),
            GWG=c(self.GWG), HVH=c(self.HVH), noise=c(self.noise), Q=c(Q, dtype=float),
            R=c(R, dtype=float), QT=c(QT, dtype=float), ulo=c(NOMINAL_LIMIT_SHARE * self.ulo),
            uhi=c(NOMINAL_LIMIT_SHARE * self.uhi), ang=int(self.ang), ang_z=c(self.ang_z),
            ang_y=c(self.ang_y), ukf=bool(ukf), T=int(T), Ar=c(self.A[:n, :n]), Br=c(self.B[:n]))

    def fly(self, ukf: bool, zbar: np.ndarray, ubar: np.ndarray, K: np.ndarray, Z: np.ndarray,
            Zh: np.ndarray, S: np.ndarray, w: np.ndarray, v: np.ndarray) -> None:
        """One step of the online closed loop of ``R`` rollouts (:func:`fly_step`), in place."""
        fly_step(self.code, self.fp, self.ip, self.A, self.B, self.C, self.landmarks, self.n, self.pr,
                 self.GWG, self.HVH, self.ulo, self.uhi, self.ang, self.ang_z, self.ang_y, ukf,
                 np.ascontiguousarray(zbar), np.ascontiguousarray(ubar), np.ascontiguousarray(K),
                 Z, Zh, S, np.ascontiguousarray(w), np.ascontiguousarray(v))


class NonlinearPropagator:
    """The :class:`~ofdr.belief.propagator.BeliefPropagator` of a nonlinear robot (see the module).

    Parameters
    ----------
    scenario : Scenario
        Its robot a :class:`~ofdr.problem.robots.NonlinearRobot`, or a linear
        :class:`~ofdr.problem.scenario.RobotModel` run through this path (the check that the path
        reduces to the linear planner).
    model : StateModel, optional
    estimator : {"ekf", "ukf"}
    """

    def __init__(self, scenario: Scenario, model: StateModel | None = None, estimator: str = "ekf") -> None:
        if estimator not in ESTIMATORS:
            raise ScenarioError(f"estimator: must be one of {', '.join(ESTIMATORS)}, got {estimator!r}")
        self.estimator = estimator
        self.model = model = model if model is not None else StateModel.from_scenario(scenario)
        c = scenario.controller
        self.horizon = T = c.horizon
        self.kernel_model = km = KernelModel.of(model, scenario.robot.dt)
        nz, n = model.nz, model.n_robot
        self._Q, self._R, self._QT = (np.ascontiguousarray(a, dtype=float) for a in (c.Q, c.R, c.QT))
        self._edge_kernel = km.edge_kernel(self._Q, self._R, self._QT, estimator == "ukf", T)
        self.store = BeliefStore(nz, model.C.shape[0], capacity=64 * (T + 1))
        S0, L0 = nonlinear_root_belief(model, model.prior_cov, scenario.root, scenario.robot)
        Pi0 = np.zeros((2 * nz, 2 * nz))
        Pi0[:nz, :nz] = S0
        self.root_cov, self.root_gain = S0, L0
        self.root_key = self.store.append(Pi0, S0, L0)
        self.root_mean = model.prior_mean.copy()
        # The nearest-node metric: the position block of the terminal weight (heading and speed
        # are not sampled, so they do not enter the distance to a sample).
        metric = np.zeros((n, n))
        pos = list(model.position_index)
        metric[np.ix_(pos, pos)] = c.QT[np.ix_(pos, pos)]
        if km.code == LINEAR:  # the linear planner's LQR cost-to-go metric
            from ofdr.belief.lqr import lqr_tracking

            r = scenario.robot
            assert isinstance(r, RobotModel)
            metric = lqr_tracking(r.A, r.B, c.Q, c.R, c.QT, T).P[0]
        self.metric = metric
        self._warm_up()

    def _warm_up(self) -> None:
        """Load (or, on first use, compile, said by a CompileNotice with the measured time) the
        kernels now, so that a plan's time is planning time."""
        if not HAVE_NUMBA or kernels_loaded():
            return
        if not kernels_cached():
            from ofdr.compile import notify_first_use

            notify_first_use("nonlinear", stacklevel=4)
        pos = list(self.model.position_index)
        self._edges(self.root_mean[None], np.array([self.root_key]), self.root_mean[pos] + 0.01)

    # The policy along edges is recomputed by the same kernel (deterministic) when asked for.
    def _edges(self, start_means: np.ndarray, start_keys: np.ndarray, targets: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        start_means = np.ascontiguousarray(np.atleast_2d(start_means), dtype=float)
        targets = np.ascontiguousarray(np.atleast_2d(targets), dtype=float)
        start_keys = np.asarray(start_keys, dtype=np.intp)
        N = max(start_means.shape[0], targets.shape[0], start_keys.shape[0])
        T, nz = self.horizon, self.model.nz
        k = self.kernel_model
        m, p = k.B.shape[1], k.C.shape[0]
        means = np.empty((N, T + 1, nz))
        U = np.empty((N, T, m))
        K = np.empty((N, T, m, nz))
        Pi = np.empty((N, T, 2 * nz, 2 * nz))
        S = np.empty((N, T, nz, nz))
        L = np.empty((N, T, nz, p))
        st = self.store
        first = HAVE_NUMBA and not kernels_loaded()
        propagate_edges(self._edge_kernel, start_means, np.ascontiguousarray(st.Pi[start_keys]),
                        np.ascontiguousarray(st.S[start_keys]), targets, means, U, K, Pi, S, L)
        if first:
            _mark_cached()
        return means, U, K, Pi, S, L

    def edge_kernel(self) -> EdgeKernel:
        """The compiled form of :meth:`propagate` for the compiled loop (:mod:`ofdr.belief.edge_kernels`)."""
        return self._edge_kernel

    def reserve_rows(self, new_nodes: int, max_depth: int) -> int:
        """Make room in the store for ``new_nodes`` more edges (``T`` rows each: in the compiled loop
        a node owns its edge's rows and a rewire overwrites them); returns the rows available."""
        st = self.store
        st.reserve(st.size + self.horizon * new_nodes)
        return int(st.Pi.shape[0])

    def propagate(self, start_means: np.ndarray, start_keys: np.ndarray, targets: np.ndarray) -> EdgeBeliefs:
        """Beliefs along a batch of edges (see :meth:`BeliefPropagator.propagate`); appends
        ``N · T`` rows to the store."""
        start_keys = np.asarray(start_keys, dtype=np.intp)
        means, _, _, Pi, S, L = self._edges(start_means, start_keys, targets)
        N, T = means.shape[0], self.horizon
        st = self.store
        base = st.size
        st.reserve(base + N * T)
        st.Pi[base : base + N * T] = Pi.reshape(N * T, *Pi.shape[2:])
        st.S[base : base + N * T] = S.reshape(N * T, *S.shape[2:])
        st.L[base : base + N * T] = L.reshape(N * T, *L.shape[2:])
        st._n = base + N * T
        keys = np.empty((N, T + 1), dtype=np.intp)
        keys[:, 0] = np.broadcast_to(start_keys, (N,))
        keys[:, 1:] = base + np.arange(N * T, dtype=np.intp).reshape(N, T)
        return EdgeBeliefs(means, keys)

    def policy(self, start_means: np.ndarray, start_keys: np.ndarray,
               targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``K (N, T, m, nz)`` and ``k (N, T, m)`` with ``u_t = sat(K_t ẑ_t + k_t)``, i.e.
        ``k_t = ū_t − K_t z̄_t`` (see :meth:`nominal_inputs` for ``ū``)."""
        means, U, K, _, _, _ = self._edges(start_means, start_keys, targets)
        k = U - np.einsum("ntmz,ntz->ntm", K, means[:, :-1])
        return K, k

    def nominal_inputs(self, start_means: np.ndarray, start_keys: np.ndarray,
                       targets: np.ndarray) -> np.ndarray:
        """The nominal inputs ``ū`` of a batch of edges, shape (N, T, m)."""
        return self._edges(start_means, start_keys, targets)[1]

    @property
    def input_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """``(low, high)`` input limits, each shape (m,)."""
        return self.kernel_model.ulo, self.kernel_model.uhi

    def compact(self, mark: int, keys: np.ndarray) -> np.ndarray:
        """Drop the store rows at or above ``mark`` that ``keys`` does not use; the kept rows move
        down (in order) and the remapped ``keys`` are returned.

        Parameters
        ----------
        mark : int
            Rows below it are kept as they are (the store's size when the iteration began).
        keys : numpy.ndarray of int, shape (k, T + 1)
            The keys of the nodes the iteration committed.
        """
        st = self.store
        live = np.unique(keys[keys >= mark])
        new = mark + np.arange(live.size)
        if live.size:
            st.Pi[new] = st.Pi[live]
            st.S[new] = st.S[live]
            st.L[new] = st.L[live]
        st._n = mark + live.size
        out = keys.copy()
        hi = keys >= mark
        out[hi] = mark + np.searchsorted(live, keys[hi])
        return out


def nonlinear_root_belief(model: StateModel, prior_cov: np.ndarray, root: str,
                          robot: NonlinearRobot | RobotModel) -> tuple[np.ndarray, np.ndarray]:
    """Root covariance and gain: the prior (``prior``), or conditioned on the first measurement with
    the sensor Jacobian at the prior mean (``measured``), or the filter's steady state at rest
    (``stationary``; refused when the filter at rest has none, e.g. a heading that no sensor sees).
    """
    prior_cov = np.asarray(prior_cov, dtype=float)
    if root == "prior":
        return prior_cov.copy(), np.zeros((model.nz, model.C.shape[0]))
    L0, S0 = kalman_update(prior_cov, model.C, model.H @ model.V @ model.H.T)
    if root == "stationary":
        if isinstance(robot, RobotModel):
            from ofdr.belief.linear import root_belief

            return root_belief(model, prior_cov, root, robot)
        n, pr = model.n_robot, robot.p
        assert robot.H is not None
        try:  # the robot at rest: its Jacobians at the prior mean and zero input
            return stationary_root(S0, L0, model.A[:n, :n], robot.G, robot.W,
                                   model.C[:pr, :n], robot.H, robot.V)
        except ValueError:
            raise ScenarioError(
                "root: 'stationary' needs the filter of the robot at rest to settle, and with these "
                "sensors it does not (a state no sensor sees grows without bound, e.g. the heading "
                "with position sensing only); use root = \"measured\"") from None
    return S0, L0


def propagate_nominal_policy(model: StateModel, root_mean: np.ndarray, root_cov: np.ndarray,
                             u_nominal: np.ndarray, K: np.ndarray, L: np.ndarray
                             ) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of the true state of an exported nonlinear plan, step by step.

    The check that a result's policy reproduces its path, independent of the planner's kernels
    but for the model functions: the nominal inputs rolled through the model give the means; the
    closed loop linearised at them (EKF Jacobians) with the exported ``K, L`` gives the
    covariances (:func:`ofdr.belief.closed_loop.closed_loop`).

    Parameters
    ----------
    model : StateModel
        With ``model.robot`` the nonlinear robot.
    root_mean : numpy.ndarray, shape (nz,)
    root_cov : numpy.ndarray, shape (nz, nz)
    u_nominal : numpy.ndarray, shape (N, m)
    K : numpy.ndarray, shape (N, m, nz)
    L : numpy.ndarray, shape (N, nz, p)

    Returns
    -------
    mean : numpy.ndarray, shape (N + 1, nz)
    cov : numpy.ndarray, shape (N + 1, nz, nz)
    """
    from ofdr.belief.closed_loop import closed_loop

    robot = model.robot
    assert robot is not None
    nz, n, pr = model.nz, model.n_robot, robot.p
    q = model.G.shape[1]
    noise = np.zeros((q + model.H.shape[1],) * 2)
    noise[:q, :q], noise[q:, q:] = model.W, model.V
    z = np.array(root_mean, dtype=float)
    Pi = np.zeros((2 * nz, 2 * nz))
    Pi[:nz, :nz] = root_cov
    means, covs = [z.copy()], [np.array(root_cov, dtype=float)]
    for t in range(u_nominal.shape[0]):
        A, B = model.A.copy(), model.B.copy()
        A[:n, :n], B[:n] = robot.jacobians(z[:n], u_nominal[t])
        nxt = model.A @ z
        nxt[:n] = robot.f(z[:n], u_nominal[t])
        C = model.C.copy()
        C[:pr] = 0.0
        C[:pr, :n] = robot.measure_jacobian(nxt[:n])
        Abar, Gbar = closed_loop(A, B, C, model.G, model.H, K[t], L[t])
        Pi = Abar @ Pi @ Abar.T + Gbar @ noise @ Gbar.T
        Pi = 0.5 * (Pi + Pi.T)
        z = nxt
        means.append(z.copy())
        covs.append(Pi[:nz, :nz].copy())
    return np.array(means), np.array(covs)


def ukf_path_beliefs(model: StateModel, root_cov: np.ndarray, mean: np.ndarray, u_nominal: np.ndarray,
                     K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Covariances of the true state and the gains of a UKF plan along its path, re-derived from
    the nominal ``mean (N+1, nz)``, ``u_nominal (N, m)`` and ``K (N, m, nz)``: what the reader of
    a UKF plan's ``result.json`` checks its ``path.cov`` and ``policy.L`` against.

    Returns
    -------
    cov : numpy.ndarray, shape (N + 1, nz, nz)
    L : numpy.ndarray, shape (N, nz, p)
    """
    k = KernelModel.of(model)
    nz = model.nz
    lam, Wm, Wc = ukf_weights(nz)
    Pi = np.zeros((2 * nz, 2 * nz))
    Pi[:nz, :nz] = root_cov
    S = np.array(root_cov, dtype=float)
    Bz = np.empty((nz, k.B.shape[1]))
    Az = np.empty((nz, nz))
    covs, gains = [S.copy()], []
    for t in range(u_nominal.shape[0]):
        z = np.ascontiguousarray(mean[t])
        u = np.ascontiguousarray(u_nominal[t])
        env_jacobians(k.code, k.fp, k.A, k.B, k.n, z, u, Az, Bz)
        S, Lt, At, Ct, _, _ = ukf_step(k.code, k.fp, k.ip, k.A, k.B, k.C, k.landmarks, k.n, k.pr, k.GWG,
                                       k.HVH, z.copy(), S, u, k.ang_z, k.ang_y, lam, Wm, Wc)
        Pi = _closed_loop_cov(At, Bz, Ct, np.ascontiguousarray(K[t]), Lt, k.G, k.H, k.noise, Pi)
        covs.append(Pi[:nz, :nz].copy())
        gains.append(Lt)
    p = model.C.shape[0]
    return np.array(covs), (np.array(gains) if gains else np.zeros((0, nz, p)))


def _marker() -> Any:
    """The file that says the kernels of this install are in numba's cache."""
    import hashlib
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for rel in ("belief/nonlinear.py", "problem/robots.py", "risk/_jit.py"):
        st = (root / rel).stat()
        h.update(f"{rel} {st.st_mtime_ns} {st.st_size}".encode())
    dispatcher: Any = propagate_edges
    return Path(dispatcher._cache.cache_path) / f"ofdr-nonlinear-{h.hexdigest()[:20]}.ok"


def kernels_loaded() -> bool:
    """Whether this process has compiled (or loaded) the planning kernels already."""
    dispatcher: Any = propagate_edges
    return bool(getattr(dispatcher, "signatures", ()))


def kernels_cached() -> bool:
    """Whether the nonlinear kernels were compiled and cached by an earlier process."""
    try:
        return bool(_marker().exists())
    except Exception:  # noqa: BLE001 - no cache to ask (JIT disabled, no cache locator): say nothing
        return True


def _mark_cached() -> None:
    try:
        _marker().touch()
    except Exception:  # noqa: BLE001 - a read-only cache: the notice shows again, nothing else
        pass
