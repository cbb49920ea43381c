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

from ofdr.belief.closed_loop import closed_loop_blocks_sized
from ofdr.belief.nonlinear.env import env_jacobians, env_measure_jacobian
from ofdr.belief.nonlinear.linalg import chol_apply_sized, chol_sized, mm_into, mm_sized, mmt_sized
from ofdr.risk._jit import njit, njit_inline, njit_leaf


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
    _sym_sized(A, out, A.shape[0])


@njit_inline
def _sym_sized(A: np.ndarray, out: np.ndarray, n: int) -> None:
    for i in range(n):
        for j in range(n):
            out[i, j] = 0.5 * (A[i, j] + A[j, i])


@njit_leaf
def _add_into(A: np.ndarray, B: np.ndarray, out: np.ndarray) -> None:
    """``out = A + B``."""
    _add_sized(A, B, out, A.shape[0], A.shape[1])


@njit_inline
def _add_sized(A: np.ndarray, B: np.ndarray, out: np.ndarray, n: int, m: int) -> None:
    for i in range(n):
        for j in range(m):
            out[i, j] = A[i, j] + B[i, j]


@njit_leaf
def _sandwiches_into(A: np.ndarray, X: np.ndarray, B: np.ndarray, Y: np.ndarray, AX: np.ndarray,
                     AXA: np.ndarray, BY: np.ndarray, BYB: np.ndarray, out: np.ndarray) -> None:
    """``out = ½ (M + Mᵀ)`` with ``M = A X Aᵀ + B Y Bᵀ`` (the Joseph form's and the closed loop's
    covariance); ``AX``, ``AXA`` (A's rows, square), ``BY``, ``BYB`` are scratch. ``out`` may be
    ``X``."""
    _sandwiches_sized(A, X, B, Y, AX, AXA, BY, BYB, out, A.shape[0], A.shape[1], B.shape[1])


@njit_inline
def _sandwiches_sized(A: np.ndarray, X: np.ndarray, B: np.ndarray, Y: np.ndarray, AX: np.ndarray,
                      AXA: np.ndarray, BY: np.ndarray, BYB: np.ndarray, out: np.ndarray, na: int, nx: int,
                      nb: int) -> None:
    """:func:`_sandwiches_into` with ``A (na, nx)``, ``B (na, nb)`` (see ``linalg.mm_sized``)."""
    mm_sized(A, X, AX, na, nx, nx)
    mmt_sized(AX, A, AXA, na, nx, na)
    mm_sized(B, Y, BY, na, nb, nb)
    mmt_sized(BY, B, BYB, na, nb, na)
    _add_sized(AXA, BYB, AX, na, na)
    _sym_sized(AX, out, na)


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
    _predict_update_sized(Az, S, GWG, Cz, HVH, W, L, S_out, Az.shape[0], Cz.shape[0])


@njit_inline
def _predict_update_sized(Az: np.ndarray, S: np.ndarray, GWG: np.ndarray, Cz: np.ndarray, HVH: np.ndarray,
                          W: EkfEdgeWork, L: np.ndarray, S_out: np.ndarray, nz: int, p: int) -> None:
    """:func:`predict_update_into` for ``nz`` states and ``p`` measurements (inlined where they are
    constants: :func:`ekf_edge_into`)."""
    mm_sized(Az, S, W.AS, nz, nz, nz)
    mmt_sized(W.AS, Az, W.T1, nz, nz, nz)
    _add_sized(W.T1, GWG, W.Sp2, nz, nz)
    _sym_sized(W.Sp2, W.Sp, nz)
    Sp = W.Sp
    mm_sized(Cz, Sp, W.CS, p, nz, nz)
    mmt_sized(W.CS, Cz, W.M, p, nz, p)
    _add_sized(W.M, HVH, W.M, p, p)
    # X = (Cz Sp Czᵀ + HVH)⁻¹ CS column by column (CS unsolved if not positive definite); L = Xᵀ.
    ok = chol_sized(W.M, W.Lc, p)
    col = W.col
    for c in range(nz):
        for i in range(p):
            col[i] = W.CS[i, c]
        if ok:
            chol_apply_sized(W.Lc, col, p)
        for i in range(p):
            L[c, i] = col[i]
    mm_sized(L, Cz, W.LC, nz, p, nz)
    for i in range(nz):
        for j in range(nz):
            W.IKC[i, j] = (1.0 if i == j else 0.0) - W.LC[i, j]
    _sandwiches_sized(W.IKC, Sp, L, HVH, W.T1, W.T2, W.LV, W.Sp2, S_out, nz, nz, p)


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
    closed_loop_cov_sized(Az, Bz, Kz, L, Gz, Hz, noise, Pi, W, out, Az.shape[0], Bz.shape[1], L.shape[1],
                          Gz.shape[1], Hz.shape[1])


@njit_inline
def closed_loop_cov_sized(Az: np.ndarray, Bz: np.ndarray, Kz: np.ndarray, L: np.ndarray, Gz: np.ndarray,
                          Hz: np.ndarray, noise: np.ndarray, Pi: np.ndarray, W: EkfEdgeWork, out: np.ndarray,
                          nz: int, m: int, p: int, q: int, r: int) -> None:
    """:func:`closed_loop_cov_into` for ``nz`` states, ``m`` inputs, ``p`` measurements, ``q``
    process and ``r`` measurement noise columns (see :func:`_predict_update_sized`)."""
    mm_sized(Bz, Kz, W.BK, nz, m, nz)
    mm_sized(W.LC, Az, W.LCA, nz, nz, nz)
    mm_sized(W.LC, Gz, W.LCG, nz, nz, q)
    mm_sized(L, Hz, W.LH, nz, p, r)
    Ab, Gb = W.Ab, W.Gb
    closed_loop_blocks_sized(Az, W.BK, W.LCA, Gz, W.LCG, W.LH, Ab, Gb, nz, q, r)
    _sandwiches_sized(Ab, Pi, Gb, noise, W.AP, W.O1, W.GN, W.O2, out, 2 * nz, 2 * nz, q + r)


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
    """Per-step ``Π, S, L`` of one edge under the EKF linearised about the nominal ``Z, U``
    (:func:`ekf_edge_into` with its scratch allocated)."""
    nz = Z.shape[1]
    p = C.shape[0]
    ekf_edge_into(code, fp, ip, A, B, C, landmarks, n, pr, Gz, Hz, GWG, HVH, noise, Z, U, Kz, Pi0, S0, Pi_out,
                  S_out, L_out, ekf_edge_work(nz, p, Gz.shape[1], Hz.shape[1]), np.empty((nz, nz)),
                  np.empty((nz, U.shape[1])), np.empty((p, nz)))


@njit_leaf
def ekf_edge_into(code: int, fp: np.ndarray, ip: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray,
                  landmarks: np.ndarray, n: int, pr: int, Gz: np.ndarray, Hz: np.ndarray, GWG: np.ndarray,
                  HVH: np.ndarray, noise: np.ndarray, Z: np.ndarray, U: np.ndarray, Kz: np.ndarray,
                  Pi0: np.ndarray, S0: np.ndarray, Pi_out: np.ndarray, S_out: np.ndarray,
                  L_out: np.ndarray, W: EkfEdgeWork, Az: np.ndarray, Bz: np.ndarray, Cz: np.ndarray) -> None:
    """:func:`ekf_edge` on scratch ``W`` and Jacobians ``Az (nz, nz)``, ``Bz (nz, m)``,
    ``Cz (p, nz)`` (no allocation, no reference counting: the planner loop's per-edge beliefs).
    The built-in robots' state sizes (3, 4) get a copy with the size as a constant (the compiler
    unrolls the products' loops): the same operations in the same order, the same numbers."""
    nz = Z.shape[1]
    if nz == 3:
        _ekf_edge_sized(code, fp, ip, A, B, C, landmarks, n, pr, Gz, Hz, GWG, HVH, noise, Z, U, Kz, Pi0, S0,
                        Pi_out, S_out, L_out, W, Az, Bz, Cz, 3)
    elif nz == 4:
        _ekf_edge_sized(code, fp, ip, A, B, C, landmarks, n, pr, Gz, Hz, GWG, HVH, noise, Z, U, Kz, Pi0, S0,
                        Pi_out, S_out, L_out, W, Az, Bz, Cz, 4)
    else:
        _ekf_edge_sized(code, fp, ip, A, B, C, landmarks, n, pr, Gz, Hz, GWG, HVH, noise, Z, U, Kz, Pi0, S0,
                        Pi_out, S_out, L_out, W, Az, Bz, Cz, nz)


@njit_inline
def _ekf_edge_sized(code: int, fp: np.ndarray, ip: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray,
                    landmarks: np.ndarray, n: int, pr: int, Gz: np.ndarray, Hz: np.ndarray, GWG: np.ndarray,
                    HVH: np.ndarray, noise: np.ndarray, Z: np.ndarray, U: np.ndarray, Kz: np.ndarray,
                    Pi0: np.ndarray, S0: np.ndarray, Pi_out: np.ndarray, S_out: np.ndarray,
                    L_out: np.ndarray, W: EkfEdgeWork, Az: np.ndarray, Bz: np.ndarray, Cz: np.ndarray,
                    nz: int) -> None:
    """:func:`ekf_edge_into` for ``nz`` states."""
    T, m = U.shape
    p, q, r = C.shape[0], Gz.shape[1], Hz.shape[1]
    for t in range(T):
        env_jacobians(code, fp, A, B, n, Z[t], U[t], Az, Bz)
        env_measure_jacobian(code, ip, C, landmarks, n, pr, Z[t + 1], Cz)
        _predict_update_sized(Az, S0 if t == 0 else S_out[t - 1], GWG, Cz, HVH, W, L_out[t], S_out[t], nz, p)
        closed_loop_cov_sized(Az, Bz, Kz[t], L_out[t], Gz, Hz, noise, Pi0 if t == 0 else Pi_out[t - 1], W,
                              Pi_out[t], nz, m, p, q, r)
