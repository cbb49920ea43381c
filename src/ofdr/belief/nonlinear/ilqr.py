"""Steering one edge: the iLQR nominal (clamped inputs, line search, Levenberg–Marquardt) and
the TV-LQR gains about it (see :mod:`ofdr.belief.nonlinear`)."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ofdr.belief.nonlinear.linalg import _chol_apply, _chol_inplace, _clip, copy_into
from ofdr.problem.robots import LINEAR, robot_first_guess, robot_jacobians, robot_step, wrap_angle
from ofdr.risk._jit import njit, njit_inline, njit_leaf

#: The nominal inputs stay within this share of the input limits: the rest is the feedback's
#: room, so that the policy rarely saturates about the nominal and the linearised beliefs hold.
NOMINAL_LIMIT_SHARE = 0.6
#: iLQR iterations per edge at most, and the relative cost decrease at which it stops.
ILQR_MAX_ITER = 12
ILQR_RTOL = 1e-3


@njit_inline
def _quad_err(x: np.ndarray, xs: np.ndarray, M: np.ndarray, ang: int, n: int) -> float:
    """``eᵀ M e`` with ``e = x − xs`` (the heading difference wrapped), ``n`` states."""
    c = 0.0
    # The heading difference is wrapped once (the same numbers as wrapping it at every use).
    ea = wrap_angle(x[ang] - xs[ang]) if ang >= 0 else 0.0
    for i in range(n):
        ei = ea if i == ang else x[i] - xs[i]
        for j in range(n):
            mij = M[i, j]
            if mij != 0.0:  # a zero weight adds an exact ±0: skipped, the same sum (M is diagonal mostly)
                ej = ea if j == ang else x[j] - xs[j]
                c += ei * mij * ej
    return c


@njit_leaf
def _rollout(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, x0: np.ndarray, Xref: np.ndarray,
             Uref: np.ndarray, kff: np.ndarray, Kfb: np.ndarray, alpha: float, ulo: np.ndarray,
             uhi: np.ndarray, ang: int, X: np.ndarray, U: np.ndarray) -> None:
    """Forward pass: ``u_t = clip(ū_t + α k_t + K_t (x_t − x̄_t))``; returns nothing (X, U written).
    Sized copies as :func:`_backward`'s."""
    n, m = x0.shape[0], U.shape[1]
    if n == 3 and m == 2:
        _rollout_sized(code, fp, A, B, x0, Xref, Uref, kff, Kfb, alpha, ulo, uhi, ang, X, U, 3, 2)
    elif n == 4 and m == 2:
        _rollout_sized(code, fp, A, B, x0, Xref, Uref, kff, Kfb, alpha, ulo, uhi, ang, X, U, 4, 2)
    else:
        _rollout_sized(code, fp, A, B, x0, Xref, Uref, kff, Kfb, alpha, ulo, uhi, ang, X, U, n, m)


@njit_inline
def _rollout_sized(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, x0: np.ndarray, Xref: np.ndarray,
                   Uref: np.ndarray, kff: np.ndarray, Kfb: np.ndarray, alpha: float, ulo: np.ndarray,
                   uhi: np.ndarray, ang: int, X: np.ndarray, U: np.ndarray, n: int, m: int) -> None:
    """:func:`_rollout` for ``n`` states and ``m`` inputs."""
    T = U.shape[0]
    for j in range(n):
        X[0, j] = x0[j]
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


@njit_leaf
def _total_cost(X: np.ndarray, U: np.ndarray, xs: np.ndarray, Q: np.ndarray, R: np.ndarray, QT: np.ndarray,
                ang: int) -> float:
    """The steering's cost of ``X (T+1, n)``, ``U (T, m)`` (sized copies as :func:`_backward`'s)."""
    n, m = X.shape[1], U.shape[1]
    if n == 3 and m == 2:
        return _total_cost_sized(X, U, xs, Q, R, QT, ang, 3, 2)
    if n == 4 and m == 2:
        return _total_cost_sized(X, U, xs, Q, R, QT, ang, 4, 2)
    return _total_cost_sized(X, U, xs, Q, R, QT, ang, n, m)


@njit_inline
def _total_cost_sized(X: np.ndarray, U: np.ndarray, xs: np.ndarray, Q: np.ndarray, R: np.ndarray,
                      QT: np.ndarray, ang: int, n: int, m: int) -> float:
    T = U.shape[0]
    c = 0.0
    for t in range(T):
        c += _quad_err(X[t], xs, Q, ang, n)
        for i in range(m):
            for j in range(m):
                c += U[t, i] * R[i, j] * U[t, j]
    return c + _quad_err(X[T], xs, QT, ang, n)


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


@njit_leaf
def _backward(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, X: np.ndarray, U: np.ndarray,
              xs: np.ndarray, Q: np.ndarray, R: np.ndarray, QT: np.ndarray, mu: float, ulo: np.ndarray,
              uhi: np.ndarray, ang: int, kff: np.ndarray, Kfb: np.ndarray, W: BackwardWork) -> bool:
    """Gauss–Newton backward pass with clamped inputs; False if ``Q_uu`` is not positive definite.

    All in plain loops over preallocated scratch ``W`` (:class:`BackwardWork`; the matrices are
    2-4 wide: allocation and BLAS calls would cost more than the arithmetic). The built-in
    models' sizes get a copy of the pass with the sizes as constants (numba inlines
    :func:`_backward_sized` with them; the compiler then unrolls the small loops): the same
    operations in the same order, so the same numbers.
    """
    n, m = X.shape[1], U.shape[1]
    if n == 3 and m == 2:
        return _backward_sized(code, fp, A, B, X, U, xs, Q, R, QT, mu, ulo, uhi, ang, kff, Kfb, W, 3, 2)
    if n == 4 and m == 2:
        return _backward_sized(code, fp, A, B, X, U, xs, Q, R, QT, mu, ulo, uhi, ang, kff, Kfb, W, 4, 2)
    return _backward_sized(code, fp, A, B, X, U, xs, Q, R, QT, mu, ulo, uhi, ang, kff, Kfb, W, n, m)


@njit_inline
def _backward_sized(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, X: np.ndarray, U: np.ndarray,
                    xs: np.ndarray, Q: np.ndarray, R: np.ndarray, QT: np.ndarray, mu: float, ulo: np.ndarray,
                    uhi: np.ndarray, ang: int, kff: np.ndarray, Kfb: np.ndarray, W: BackwardWork, n: int,
                    m: int) -> bool:
    """:func:`_backward` for ``n`` states and ``m`` inputs."""
    T = U.shape[0]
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
        if nf == m:
            # Every input free: the restricted problem is the full one, whose factor (Lc) and
            # feedforward (kf) are already computed — the same numbers a second factorisation
            # and solve would give, so the gains are solved with Lc directly.
            for a in range(m):
                kff[t, a] = kf[a]
            for c in range(1, n + 1):
                for a in range(m):
                    col[a] = -Qux[a, c - 1]
                _chol_apply(Lc, col)
                for a in range(m):
                    Kfb[t, a, c - 1] = col[a]
        elif nf:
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


class SteerWork(NamedTuple):
    """Scratch of one edge's steering (:func:`steer_into`): the backward pass's, the feedforward
    ``kff (T, m)``, the line search's trial ``Xn (T+1, n)``, ``Un (T, m)``, the target state
    ``xs (n,)``, unbounded limits ``free_lo``, ``free_hi (m,)`` and two states for the first guess."""

    back: BackwardWork
    kff: np.ndarray
    Xn: np.ndarray
    Un: np.ndarray
    xs: np.ndarray
    free_lo: np.ndarray
    free_hi: np.ndarray
    x: np.ndarray
    nxt: np.ndarray


@njit
def steer_work(T: int, n: int, m: int) -> SteerWork:
    """A :class:`SteerWork` for ``T`` steps, ``n`` states and ``m`` inputs."""
    return SteerWork(backward_work(n, m), np.zeros((T, m)), np.empty((T + 1, n)), np.empty((T, m)),
                     np.zeros(n), np.full(m, -np.inf), np.full(m, np.inf), np.empty(n), np.empty(n))


@njit_leaf
def _initial_controls_into(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, x0: np.ndarray,
                           ps: np.ndarray, ulo: np.ndarray, uhi: np.ndarray, U: np.ndarray, x: np.ndarray,
                           nxt: np.ndarray) -> None:
    """The steering's first guess ``U (T, m)``: from ``x0 (n,)``, turn toward the target ``ps (2,)``
    and drive at the speed that reaches it in time (each model's ``first_guess``), clipped to
    ``[ulo, uhi]``; ``x``, ``nxt (n,)`` are scratch. A linear robot's guess is zero."""
    T, m = U.shape
    for t in range(T):
        for i in range(m):
            U[t, i] = 0.0
    if code == LINEAR:
        return
    n = x0.shape[0]
    for i in range(n):
        x[i] = x0[i]
    dt = fp[0]
    for t in range(T):
        dx, dy = ps[0] - x[0], ps[1] - x[1]
        err = wrap_angle(math.atan2(dy, dx) - x[2])
        dist = math.sqrt(dx * dx + dy * dy)
        left = max(T - t, 1) * dt
        robot_first_guess(code, fp, x, err, dist, left, T, ulo, uhi, U[t])
        robot_step(code, fp, A, B, x, U[t], nxt)
        for i in range(n):
            x[i] = nxt[i]


@njit
def _initial_controls(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, x0: np.ndarray, ps: np.ndarray,
                      ulo: np.ndarray, uhi: np.ndarray, U: np.ndarray) -> None:
    """:func:`_initial_controls_into` with its scratch allocated."""
    _initial_controls_into(code, fp, A, B, x0, ps, ulo, uhi, U, np.empty_like(x0), np.empty_like(x0))


@njit_leaf
def steer_into(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, x0: np.ndarray, ps: np.ndarray,
               Q: np.ndarray, R: np.ndarray, QT: np.ndarray, ulo: np.ndarray, uhi: np.ndarray, ang: int,
               X: np.ndarray, U: np.ndarray, Kfb: np.ndarray, W: SteerWork, max_iter: int,
               rtol: float) -> int:
    """:func:`steer_edge` on scratch: no allocation, no reference counting (the steering is most
    of a nonlinear plan's time).

    Parameters
    ----------
    code, fp, A, B : int, numpy.ndarray
        The robot's model code, parameters and (linear robot) matrices ``A (n, n)``, ``B (n, m)``.
    x0 : numpy.ndarray, shape (n,)
    ps : numpy.ndarray, shape (2,)
        Start state and target position.
    Q, R, QT : numpy.ndarray, shapes (n, n), (m, m), (n, n)
    ulo, uhi : numpy.ndarray, shape (m,)
        The nominal's input limits.
    ang : int
        The heading's index (−1: none).
    X, U, Kfb : numpy.ndarray, shapes (T + 1, n), (T, m), (T, m, n)
        Written: the nominal and its TV-LQR gains.
    W : SteerWork
        Scratch (:func:`steer_work`); nothing in it is read before it is written.
    max_iter, rtol : int, float
        :data:`ILQR_MAX_ITER`, :data:`ILQR_RTOL` (arguments, so that Python callers can vary them).

    Returns
    -------
    int
        The iLQR iterations taken.
    """
    T, m = U.shape
    n = x0.shape[0]
    xs, kff, Xn, Un, Wb = W.xs, W.kff, W.Xn, W.Un, W.back
    for i in range(n):
        xs[i] = 0.0
    xs[0], xs[1] = ps[0], ps[1]
    if ang >= 0:
        xs[ang] = math.atan2(ps[1] - x0[1], ps[0] - x0[0])
    for t in range(T):
        for i in range(m):
            kff[t, i] = 0.0
            for j in range(n):
                Kfb[t, i, j] = 0.0
    _initial_controls_into(code, fp, A, B, x0, ps, ulo, uhi, U, W.x, W.nxt)
    _rollout(code, fp, A, B, x0, X, U, kff, Kfb, 0.0, ulo, uhi, ang, X, U)
    J = _total_cost(X, U, xs, Q, R, QT, ang)
    mu = 0.0
    it = 0
    for _ in range(max_iter):
        it += 1
        if not _backward(code, fp, A, B, X, U, xs, Q, R, QT, mu, ulo, uhi, ang, kff, Kfb, Wb):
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
        copy_into(Xn, X)
        copy_into(Un, U)
        done = J - Jn <= rtol * max(J, 1e-300)
        J = Jn
        mu = mu * 0.1 if mu > 1e-6 else 0.0
        if done:
            break
    # The policy: the unregularised LQR gains about the final nominal, on every input (the
    # nominal keeps a margin from the limits, so the feedback has room).
    free_lo, free_hi = W.free_lo, W.free_hi
    if not _backward(code, fp, A, B, X, U, xs, Q, R, QT, 0.0, free_lo, free_hi, ang, kff, Kfb, Wb):
        _backward(code, fp, A, B, X, U, xs, Q, R, QT, max(mu, 1e-6), free_lo, free_hi, ang, kff, Kfb, Wb)
    return it


@njit
def steer_edge(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, x0: np.ndarray, ps: np.ndarray,
               Q: np.ndarray, R: np.ndarray, QT: np.ndarray, ulo: np.ndarray, uhi: np.ndarray, ang: int,
               X: np.ndarray, U: np.ndarray, Kfb: np.ndarray) -> int:
    """Nominal ``X (T+1, n)``, ``U (T, m)`` and TV-LQR gains ``Kfb (T, m, n)`` of one edge.

    Returns the number of iLQR iterations taken (:data:`ILQR_MAX_ITER` at most; the iLQR stops
    at a relative cost decrease of :data:`ILQR_RTOL`).
    """
    T, m = U.shape
    return steer_into(code, fp, A, B, x0, ps, Q, R, QT, ulo, uhi, ang, X, U, Kfb,
                      steer_work(T, x0.shape[0], m), ILQR_MAX_ITER, ILQR_RTOL)
