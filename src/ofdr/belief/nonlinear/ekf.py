"""Planning-time EKF beliefs of one edge: the covariance step and the linearised closed loop's
covariance about the nominal."""

from __future__ import annotations

import numpy as np

from ofdr.belief.closed_loop import closed_loop_blocks
from ofdr.belief.nonlinear.env import env_jacobians, env_measure_jacobian
from ofdr.belief.nonlinear.linalg import chol_solve, mm, mmt
from ofdr.risk._jit import njit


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
