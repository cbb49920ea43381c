"""Planning-time EKF beliefs of one edge: the covariance step and the linearised closed loop's
covariance about the nominal.

The step and the closed loop's covariance are written once, into scratch (:class:`EkfEdgeWork`,
allocated once per edge: an edge of ``T`` steps used to allocate ≈ 25 small arrays per step), as
numba leaf functions; the allocating forms :func:`ekf_predict_update` and :func:`_closed_loop_cov`
(the Monte Carlo's filter, the UKF's closed loop, the reader's re-derivation) call them, so every
caller gets the same numbers to the bit.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ofdr.belief.closed_loop import closed_loop_blocks_into
from ofdr.belief.nonlinear.env import env_jacobians, env_measure_jacobian
from ofdr.belief.nonlinear.linalg import _chol_apply, _chol_inplace, mm_into, mmt_into
from ofdr.risk._jit import njit, njit_leaf


class EkfEdgeWork(NamedTuple):
    """Scratch of the planner's EKF step and closed-loop covariance (:func:`ekf_edge_work`) for
    ``nz`` states, ``p`` measurements, ``q`` process and ``r`` measurement noise columns (the
    online filter's scratch is :class:`ofdr.belief.online.EkfWork`)."""

    AS: np.ndarray    # (nz, nz)
    Sp: np.ndarray    # (nz, nz)
    Sp2: np.ndarray   # (nz, nz)
    CS: np.ndarray    # (p, nz)
    M: np.ndarray     # (p, p)
    Lc: np.ndarray    # (p, p)
    col: np.ndarray   # (p,)
    LC: np.ndarray    # (nz, nz)
    IKC: np.ndarray   # (nz, nz)
    T1: np.ndarray    # (nz, nz)
    T2: np.ndarray    # (nz, nz)
    LV: np.ndarray    # (nz, p)
    BK: np.ndarray    # (nz, nz)
    LCA: np.ndarray   # (nz, nz)
    LCG: np.ndarray   # (nz, q)
    LH: np.ndarray    # (nz, r)
    Ab: np.ndarray    # (2nz, 2nz)
    Gb: np.ndarray    # (2nz, q + r)
    AP: np.ndarray    # (2nz, 2nz)
    O1: np.ndarray    # (2nz, 2nz)
    GN: np.ndarray    # (2nz, q + r)
    O2: np.ndarray    # (2nz, 2nz)


@njit
def ekf_edge_work(nz: int, p: int, q: int, r: int) -> EkfEdgeWork:
    """An :class:`EkfEdgeWork` for ``nz`` states, ``p`` measurements, ``q`` process and ``r``
    measurement noise columns (``Gz (nz, q)``, ``Hz (p, r)``)."""
    e = np.empty
    return EkfEdgeWork(e((nz, nz)), e((nz, nz)), e((nz, nz)), e((p, nz)), e((p, p)), np.zeros((p, p)), e(p),
                   e((nz, nz)), e((nz, nz)), e((nz, nz)), e((nz, nz)), e((nz, p)), e((nz, nz)), e((nz, nz)),
                   e((nz, q)), e((nz, r)), e((2 * nz, 2 * nz)), np.zeros((2 * nz, q + r)),
                   e((2 * nz, 2 * nz)), e((2 * nz, 2 * nz)), e((2 * nz, q + r)), e((2 * nz, 2 * nz)))


@njit_leaf
def _sym_into(A: np.ndarray, out: np.ndarray) -> None:
    """``out = ½ (A + Aᵀ)``."""
    n = A.shape[0]
    for i in range(n):
        for j in range(n):
            out[i, j] = 0.5 * (A[i, j] + A[j, i])


@njit_leaf
def _add_into(A: np.ndarray, B: np.ndarray, out: np.ndarray) -> None:
    """``out = A + B``."""
    for i in range(A.shape[0]):
        for j in range(A.shape[1]):
            out[i, j] = A[i, j] + B[i, j]


@njit_leaf
def _sandwiches_into(A: np.ndarray, X: np.ndarray, B: np.ndarray, Y: np.ndarray, AX: np.ndarray,
                     AXA: np.ndarray, BY: np.ndarray, BYB: np.ndarray, out: np.ndarray) -> None:
    """``out = ½ (M + Mᵀ)`` with ``M = A X Aᵀ + B Y Bᵀ`` (the Joseph form's and the closed loop's
    covariance); ``AX``, ``AXA`` (A's rows, square), ``BY``, ``BYB`` are scratch. ``out`` may be
    ``X``."""
    mm_into(A, X, AX)
    mmt_into(AX, A, AXA)
    mm_into(B, Y, BY)
    mmt_into(BY, B, BYB)
    _add_into(AXA, BYB, AX)
    _sym_into(AX, out)


@njit_leaf
def predict_update_into(Az: np.ndarray, S: np.ndarray, GWG: np.ndarray, Cz: np.ndarray, HVH: np.ndarray,
                        W: EkfEdgeWork, L: np.ndarray, S_out: np.ndarray) -> None:
    """The EKF covariance step of :func:`ekf_predict_update` on scratch.

    Parameters
    ----------
    Az : numpy.ndarray, shape (nz, nz)
    S : numpy.ndarray, shape (nz, nz)
        The covariance before the step (may be ``S_out``).
    GWG : numpy.ndarray, shape (nz, nz)
    Cz : numpy.ndarray, shape (p, nz)
    HVH : numpy.ndarray, shape (p, p)
    W : EkfEdgeWork
        Scratch; after the call ``W.LC`` is ``L Cz`` (read by :func:`closed_loop_cov_into`).
    L, S_out : numpy.ndarray, shapes (nz, p), (nz, nz)
        Written: the gain and the updated covariance.
    """
    nz, p = Az.shape[0], Cz.shape[0]
    mm_into(Az, S, W.AS)
    mmt_into(W.AS, Az, W.T1)
    _add_into(W.T1, GWG, W.Sp2)
    _sym_into(W.Sp2, W.Sp)
    Sp = W.Sp
    mm_into(Cz, Sp, W.CS)
    mmt_into(W.CS, Cz, W.M)
    _add_into(W.M, HVH, W.M)
    # X = (Cz Sp Czᵀ + HVH)⁻¹ CS column by column (CS unsolved if not positive definite); L = Xᵀ.
    ok = _chol_inplace(W.M, W.Lc)
    col = W.col
    for c in range(nz):
        for i in range(p):
            col[i] = W.CS[i, c]
        if ok:
            _chol_apply(W.Lc, col)
        for i in range(p):
            L[c, i] = col[i]
    mm_into(L, Cz, W.LC)
    for i in range(nz):
        for j in range(nz):
            W.IKC[i, j] = (1.0 if i == j else 0.0) - W.LC[i, j]
    _sandwiches_into(W.IKC, Sp, L, HVH, W.T1, W.T2, W.LV, W.Sp2, S_out)


@njit_leaf
def closed_loop_cov_into(Az: np.ndarray, Bz: np.ndarray, Kz: np.ndarray, L: np.ndarray, Gz: np.ndarray,
                         Hz: np.ndarray, noise: np.ndarray, Pi: np.ndarray, W: EkfEdgeWork,
                         out: np.ndarray) -> None:
    """The linearised closed loop's covariance ``out = ½ (M + Mᵀ)``, ``M = Ā Π Āᵀ + Ḡ N Ḡᵀ``, on
    scratch (see :func:`_closed_loop_cov`).

    Parameters
    ----------
    Az, Bz, Kz, L : numpy.ndarray, shapes (nz, nz), (nz, m), (m, nz), (nz, p)
        The step's Jacobians, policy gain and filter gain; ``W.LC`` must hold ``L C`` (left there
        by :func:`predict_update_into`, or by the caller).
    Gz, Hz, noise : numpy.ndarray, shapes (nz, q), (p, r), (q + r, q + r)
    Pi : numpy.ndarray, shape (2nz, 2nz)
        The joint covariance before the step (may be ``out``).
    W : EkfEdgeWork
    out : numpy.ndarray, shape (2nz, 2nz)
    """
    mm_into(Bz, Kz, W.BK)
    mm_into(W.LC, Az, W.LCA)
    mm_into(W.LC, Gz, W.LCG)
    mm_into(L, Hz, W.LH)
    Ab, Gb = W.Ab, W.Gb
    closed_loop_blocks_into(Az, W.BK, W.LCA, Gz, W.LCG, W.LH, Ab, Gb)
    _sandwiches_into(Ab, Pi, Gb, noise, W.AP, W.O1, W.GN, W.O2, out)


@njit
def _closed_loop_cov(Az: np.ndarray, Bz: np.ndarray, Cz: np.ndarray, Kz: np.ndarray, L: np.ndarray,
                     Gz: np.ndarray, Hz: np.ndarray, noise: np.ndarray, Pi: np.ndarray) -> np.ndarray:
    """``Ā Π Āᵀ + Ḡ N Ḡᵀ`` of the linearised closed loop (the blocks of
    :func:`ofdr.belief.closed_loop.closed_loop`), symmetrised: ``(2nz, 2nz)``."""
    W = ekf_edge_work(Az.shape[0], Cz.shape[0], Gz.shape[1], Hz.shape[1])
    mm_into(L, Cz, W.LC)
    out = np.empty_like(W.Ab)
    closed_loop_cov_into(Az, Bz, Kz, L, Gz, Hz, noise, Pi, W, out)
    return out


@njit
def ekf_predict_update(Az: np.ndarray, S: np.ndarray, GWG: np.ndarray, Cz: np.ndarray,
                       HVH: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """EKF covariance step: ``S⁻ = A S Aᵀ + GWGᵀ``, then the gain and the Joseph-form update with
    the sensor Jacobian ``Cz`` (as :func:`ofdr.belief.kalman.kalman_update`). Returns ``(L, S⁺)``."""
    nz, p = Az.shape[0], Cz.shape[0]
    W = ekf_edge_work(nz, p, 1, 1)
    L = np.empty((nz, p))
    Snew = np.empty((nz, nz))
    predict_update_into(Az, S, GWG, Cz, HVH, W, L, Snew)
    return L, Snew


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
    W = ekf_edge_work(nz, p, Gz.shape[1], Hz.shape[1])
    for t in range(T):
        env_jacobians(code, fp, A, B, n, Z[t], U[t], Az, Bz)
        env_measure_jacobian(code, ip, C, landmarks, n, pr, Z[t + 1], Cz)
        predict_update_into(Az, S0 if t == 0 else S_out[t - 1], GWG, Cz, HVH, W, L_out[t], S_out[t])
        closed_loop_cov_into(Az, Bz, Kz[t], L_out[t], Gz, Hz, noise, Pi0 if t == 0 else Pi_out[t - 1], W,
                             Pi_out[t])
