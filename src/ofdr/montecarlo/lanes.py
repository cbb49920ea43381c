"""The EKF's rollouts in lanes: :data:`LANES` rollouts flown side by side, the filter's matrix
algebra a loop over the lanes innermost (``ofdr validate``'s nonlinear flights, robot state alone).

One rollout's EKF step is a chain of 3x3 .. 6x6 products, a Cholesky factorisation and triangular
solves: every sum a dependent chain of a few terms and every solve a chain of divisions, so one
rollout at a time waits on latencies (about 1.2 µs of the car's 1.4 µs rollout-step). Flying
:data:`LANES` rollouts at once with every array ``(..., LANES)`` and the lanes the innermost loop
gives the processor independent work at every operation. Each lane's arithmetic is the scalar
kernels' to the bit (the same sums in the same order; :func:`ofdr.belief.online.ekf_step_into`):

* the structural zeros are skipped where skipping is exact: the nonlinear sensors' Jacobian
  ``C̃`` has columns only for ``(px, py, θ)`` (:func:`ofdr.problem.robots.sensors.robot_measure_jacobian`),
  so its other columns add ``x · 0`` terms to the sums (dropped; the same value for finite
  operands), and ``I − L C̃`` is the identity there;
* the innovation covariance ``Σ = C̃ S⁻ C̃ᵀ + HVHᵀ`` is computed on its lower triangle only, all the
  Cholesky factorisation reads (:func:`~ofdr.belief.nonlinear._chol_inplace`);
* ``L HVH`` of a diagonal ``HVH`` is one product per entry (the dense sum's other terms are zeros);
* the dynamics and its Jacobian at the estimate share their sines, cosines and tangent
  (:func:`step_jacobian`; ``∂f/∂u``, which the filter does not use, is not computed), the sensors
  and their Jacobian the differences to the landmarks and the range (:func:`measure_jacobian`);
* the normalised innovation squared of :func:`~ofdr.belief.online.ekf_step_into` (not used by
  the flights) is not computed.

Only a covariance gone non-finite could tell the difference (``0 · inf`` is NaN in a dropped
term): such a flight is NaN or infinite either way, and ``validate`` refuses it. The Cholesky
factorisation's test ``d > 0`` is per lane: a lane whose ``Σ`` is not positive definite takes
``C̃ S⁻`` unsolved as its gain, as the scalar step does. Lanes past the last rollout of a chunk
fly a copy of the group's first rollout and are not recorded.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, TypeVar, cast

import numpy as np

from ofdr.problem.robots import bicycle, kernels, unicycle
from ofdr.problem.robots.sensors import wrap_angle
from ofdr.risk._jit import numba

#: Rollouts flown side by side (8: two AVX2 registers of doubles; 4 is about 10 % slower on the car).
LANES = 8

_F = TypeVar("_F", bound=Callable[..., Any])


def _njit(**options: Any) -> Callable[[_F], _F]:
    """``numba.njit(**options)``, typed (numba has no type information)."""
    return cast(Callable[[_F], _F], numba.njit(**options))


def _inlined(f: Any) -> Any:
    """The Python function of an ofdr kernel, compiled to be inlined into its callers."""
    return numba.njit(inline="always")(getattr(f, "py_func", f))


_leaf_inline = _njit(inline="always", _nrt=False)
_robot_step = _inlined(kernels.robot_step_known)
_robot_jacobians = _inlined(kernels.robot_jacobians_known)
_wrap = _inlined(wrap_angle)


@_leaf_inline
def step_jacobian(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, x: np.ndarray, u: np.ndarray,
                  out: np.ndarray, Ax: np.ndarray, Bu: np.ndarray) -> None:
    """``out = f(x, u)`` and ``Ax = ∂f/∂x`` (n, n) of a code already checked, in one call: the
    bicycle's and the unicycle's with their trigonometry once, in the expressions of their
    ``step`` and ``jacobians`` (the same bits; a test checks); another model's by its two kernels
    (``Bu`` (n, m) their scratch)."""
    if code == bicycle.CODE:
        dt = fp[0]
        c, s = math.cos(x[2]), math.sin(x[2])
        v, L = x[3], fp[1]
        t = math.tan(u[1])
        out[0] = x[0] + dt * v * c
        out[1] = x[1] + dt * v * s
        out[2] = x[2] + dt * v * t / fp[1]
        out[3] = v + dt * u[0]
        for i in range(4):
            for j in range(4):
                Ax[i, j] = 1.0 if i == j else 0.0
        Ax[0, 2] = -dt * v * s
        Ax[0, 3] = dt * c
        Ax[1, 2] = dt * v * c
        Ax[1, 3] = dt * s
        Ax[2, 3] = dt * t / L
    elif code == unicycle.CODE:
        dt = fp[0]
        c, s = math.cos(x[2]), math.sin(x[2])
        out[0] = x[0] + dt * u[0] * c
        out[1] = x[1] + dt * u[0] * s
        out[2] = x[2] + dt * u[1]
        for i in range(3):
            for j in range(3):
                Ax[i, j] = 1.0 if i == j else 0.0
        Ax[0, 2] = -dt * u[0] * s
        Ax[1, 2] = dt * u[0] * c
    else:
        _robot_jacobians(code, fp, A, B, x, u, Ax, Bu)
        _robot_step(code, fp, A, B, x, u, out)


@_leaf_inline
def measure_jacobian(ip: np.ndarray, landmarks: np.ndarray, x: np.ndarray, out: np.ndarray,
                     J: np.ndarray) -> None:
    """The nonlinear sensors ``out (p,) = h(x)`` and their Jacobian's columns ``J[:, :3]`` (the
    others are zero and left untouched), in the expressions of
    :func:`~ofdr.problem.robots.sensors.robot_measure` and ``robot_measure_jacobian`` (one
    difference and one square root per landmark for both)."""
    p = out.shape[0]
    for i in range(p):
        J[i, 0] = 0.0
        J[i, 1] = 0.0
        J[i, 2] = 0.0
    k = 0
    if ip[0]:
        out[0] = x[0]
        out[1] = x[1]
        J[0, 0] = 1.0
        J[1, 1] = 1.0
        k = 2
    if ip[1]:
        out[k] = x[2]
        J[k, 2] = 1.0
        k += 1
    for i in range(landmarks.shape[0]):
        dx, dy = landmarks[i, 0] - x[0], landmarks[i, 1] - x[1]
        d2 = dx * dx + dy * dy
        out[k] = math.sqrt(d2)
        out[k + 1] = _wrap(math.atan2(dy, dx) - x[2])
        r2 = max(d2, 1e-24)
        r = out[k] if d2 >= 1e-24 else math.sqrt(r2)  # sqrt(max(d2, 1e-24)), as the Jacobian's
        J[k, 0] = -dx / r
        J[k, 1] = -dy / r
        J[k + 1, 0] = dy / r2
        J[k + 1, 1] = -dx / r2
        J[k + 1, 2] = -1.0
        k += 2


@_leaf_inline
def lane_update(nc: int, GWG: np.ndarray, HVH: np.ndarray, hdiag: bool, S: np.ndarray, Az: np.ndarray,
                Cz: np.ndarray, Lg: np.ndarray, work: tuple[np.ndarray, ...]) -> None:
    """The EKF's covariance predict and Joseph-form update of :data:`LANES` lanes, in place:
    ``S⁻ = sym(Ã S Ãᵀ + GWGᵀ)``, ``Σ = C̃ S⁻ C̃ᵀ + HVHᵀ``, ``L = S⁻ C̃ᵀ Σ⁻¹`` (``C̃ S⁻`` unsolved
    where ``Σ`` is not positive definite), ``S⁺ = sym((I − L C̃) S⁻ (I − L C̃)ᵀ + L HVH Lᵀ)``.

    Parameters
    ----------
    nc : int
        ``C̃``'s leading columns that may be non-zero (3 for the nonlinear sensors).
    GWG, HVH : numpy.ndarray, shapes (nz, nz), (p, p)
    hdiag : bool
        Whether ``HVH`` is diagonal.
    S : numpy.ndarray, shape (nz, nz, LANES)
        The covariances, replaced by the updated ones.
    Az, Cz : numpy.ndarray, shapes (nz, nz, LANES), (p, nz, LANES)
        The Jacobians at the estimate and at the predicted estimate.
    Lg : numpy.ndarray, shape (nz, p, LANES)
        Written: the gains.
    work : tuple
        :func:`lane_work`'s scratch (after the call ``work[0]`` is ``S⁻``).
    """
    Sp, T1, CS, M, Lc, Y, IKC, T2, T3, ok, dv = work
    nz = S.shape[0]
    p = Cz.shape[0]
    B = LANES
    # Every loop over the lanes innermost; each lane's sums in the order of the scalar kernels
    # (mm_into, mmt_into, _chol_inplace, _chol_apply; ofdr.belief.online.ekf_step_into).
    for i in range(nz):
        for j in range(nz):
            for b in range(B):
                T1[i, j, b] = 0.0
            for q in range(nz):
                for b in range(B):
                    T1[i, j, b] += Az[i, q, b] * S[q, j, b]
    for i in range(nz):
        for j in range(nz):
            for b in range(B):
                Sp[i, j, b] = 0.0
            for q in range(nz):
                for b in range(B):
                    Sp[i, j, b] += T1[i, q, b] * Az[j, q, b]
            g = GWG[i, j]
            for b in range(B):
                Sp[i, j, b] += g
    for i in range(nz):
        for j in range(i + 1, nz):
            for b in range(B):
                s = 0.5 * (Sp[i, j, b] + Sp[j, i, b])
                Sp[i, j, b] = s
                Sp[j, i, b] = s
    for i in range(p):
        for j in range(nz):
            for b in range(B):
                CS[i, j, b] = 0.0
            for q in range(nc):
                for b in range(B):
                    CS[i, j, b] += Cz[i, q, b] * Sp[q, j, b]
    for i in range(p):
        for j in range(i + 1):  # the lower triangle: all the factorisation reads
            for b in range(B):
                M[i, j, b] = 0.0
            for q in range(nc):
                for b in range(B):
                    M[i, j, b] += CS[i, q, b] * Cz[j, q, b]
            h = HVH[i, j]
            for b in range(B):
                M[i, j, b] += h
    for b in range(B):
        ok[b] = True
    for j in range(p):
        for b in range(B):
            dv[b] = M[j, j, b]
        for k in range(j):
            for b in range(B):
                dv[b] -= Lc[j, k, b] * Lc[j, k, b]
        for b in range(B):
            d = dv[b]
            good = d > 0.0
            ok[b] = ok[b] and good
            Lc[j, j, b] = math.sqrt(d) if good else 1.0  # a lane that failed goes on harmlessly
        for i in range(j + 1, p):
            for b in range(B):
                Lc[i, j, b] = M[i, j, b]
            for k in range(j):
                for b in range(B):
                    Lc[i, j, b] -= Lc[i, k, b] * Lc[j, k, b]
            for b in range(B):
                Lc[i, j, b] = Lc[i, j, b] / Lc[j, j, b]
    # Y = Σ⁻¹ C̃ S⁻, all columns at once (each column's arithmetic as _chol_apply's).
    for i in range(p):
        for c in range(nz):
            for b in range(B):
                Y[i, c, b] = CS[i, c, b]
            for k in range(i):
                for b in range(B):
                    Y[i, c, b] -= Lc[i, k, b] * Y[k, c, b]
            for b in range(B):
                Y[i, c, b] = Y[i, c, b] / Lc[i, i, b]
    for i in range(p - 1, -1, -1):
        for c in range(nz):
            for k in range(i + 1, p):
                for b in range(B):
                    Y[i, c, b] -= Lc[k, i, b] * Y[k, c, b]
            for b in range(B):
                Y[i, c, b] = Y[i, c, b] / Lc[i, i, b]
    for i in range(nz):
        for j in range(p):
            for b in range(B):
                Lg[i, j, b] = Y[j, i, b] if ok[b] else CS[j, i, b]
    # I − L C̃: the identity in the columns C̃ does not have.
    for i in range(nz):
        for j in range(nz):
            dij = 1.0 if i == j else 0.0
            if j < nc:
                for b in range(B):
                    dv[b] = 0.0
                for q in range(p):
                    for b in range(B):
                        dv[b] += Lg[i, q, b] * Cz[q, j, b]
                for b in range(B):
                    IKC[i, j, b] = dij - dv[b]
            else:
                for b in range(B):
                    IKC[i, j, b] = dij
    for i in range(nz):
        for j in range(nz):
            for b in range(B):
                T2[i, j, b] = 0.0
            for q in range(nc):
                for b in range(B):
                    T2[i, j, b] += IKC[i, q, b] * Sp[q, j, b]
            if i >= nc:
                for b in range(B):
                    T2[i, j, b] += Sp[i, j, b]
    for i in range(nz):
        for j in range(nz):
            for b in range(B):
                S[i, j, b] = 0.0
            for q in range(nc):
                for b in range(B):
                    S[i, j, b] += T2[i, q, b] * IKC[j, q, b]
            if j >= nc:
                for b in range(B):
                    S[i, j, b] += T2[i, j, b]
    if hdiag:
        for i in range(nz):
            for j in range(p):
                h = HVH[j, j]
                for b in range(B):
                    T3[i, j, b] = Lg[i, j, b] * h
    else:
        for i in range(nz):
            for j in range(p):
                for b in range(B):
                    T3[i, j, b] = 0.0
            for q in range(p):
                for j in range(p):
                    h = HVH[q, j]
                    for b in range(B):
                        T3[i, j, b] += Lg[i, q, b] * h
    for i in range(nz):
        for j in range(nz):
            for b in range(B):
                dv[b] = 0.0
            for q in range(p):
                for b in range(B):
                    dv[b] += T3[i, q, b] * Lg[j, q, b]
            for b in range(B):
                S[i, j, b] += dv[b]
    for i in range(nz):
        for j in range(i + 1, nz):
            for b in range(B):
                s = 0.5 * (S[i, j, b] + S[j, i, b])
                S[i, j, b] = s
                S[j, i, b] = s


@_njit(inline="always")
def lane_work(nz: int, p: int) -> tuple[np.ndarray, ...]:
    """Scratch of :func:`lane_update`: ``(S⁻, T1, C̃S⁻, Σ, Lc, Y, I − LC̃, T2, L HVH, ok, dv)``."""
    B = LANES
    return (np.empty((nz, nz, B)), np.empty((nz, nz, B)), np.empty((p, nz, B)), np.empty((p, p, B)),
            np.zeros((p, p, B)), np.empty((p, nz, B)), np.empty((nz, nz, B)), np.empty((nz, nz, B)),
            np.empty((nz, p, B)), np.empty(B, dtype=np.bool_), np.empty(B))


@_njit(cache=True)
def ekf_lanes_step(code: int, fp: np.ndarray, ip: np.ndarray, A: np.ndarray, B: np.ndarray,
                   landmarks: np.ndarray, GWG: np.ndarray, HVH: np.ndarray, ang_y: np.ndarray,
                   zh: np.ndarray, S: np.ndarray, u: np.ndarray, y: np.ndarray) -> np.ndarray:
    """One EKF step of :data:`LANES` lanes as the rollouts fly it (for the tests): ``zh (LANES, nz)``
    and ``S (nz, nz, LANES)`` updated in place after inputs ``u (LANES, m)`` and measurements
    ``y (LANES, p)``; returns the gains, shape (nz, p, LANES)."""
    nz = zh.shape[1]
    p = y.shape[1]
    nc = 3 if nz > 3 else nz
    hdiag = True
    for i in range(p):
        for j in range(p):
            if i != j and HVH[i, j] != 0.0:
                hdiag = False
    Az = np.empty((nz, nz, LANES))
    Cz = np.zeros((p, nz, LANES))
    Lg = np.empty((nz, p, LANES))
    xp = np.empty((LANES, nz))
    yp = np.empty((LANES, p))
    Azl = np.empty((nz, nz))
    Bzl = np.empty((nz, u.shape[1]))
    Czl = np.zeros((p, nz))
    for b in range(LANES):
        step_jacobian(code, fp, A, B, zh[b], u[b], xp[b], Azl, Bzl)
        measure_jacobian(ip, landmarks, xp[b], yp[b], Czl)
        Az[:, :, b] = Azl
        Cz[:, :nc, b] = Czl[:, :nc]
    lane_update(nc, GWG, HVH, hdiag, S, Az, Cz, Lg, lane_work(nz, p))
    for b in range(LANES):
        for j in range(nz):
            acc = xp[b, j]
            for i in range(p):
                d = y[b, i] - yp[b, i]
                acc += Lg[j, i, b] * (_wrap(d) if ang_y[i] else d)
            zh[b, j] = acc
    return Lg
