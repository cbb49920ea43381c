"""The UKF: Merwe scaled sigma points, predict and update steps (filterpy's), the statistical
linearisation the planner's beliefs need, and the beliefs of one edge."""

from __future__ import annotations

import numpy as np

from ofdr.belief.nonlinear.ekf import closed_loop_cov_into, ekf_edge_work
from ofdr.belief.nonlinear.env import env_jacobians, env_measure, env_step
from ofdr.belief.nonlinear.linalg import mm_into
from ofdr.problem.robots import wrap_angle
from ofdr.risk._jit import njit

#: Merwe scaled sigma points of the UKF (filterpy's ``MerweScaledSigmaPoints``): alpha, beta, kappa.
UKF_ALPHA, UKF_BETA, UKF_KAPPA = 1.0, 2.0, 0.0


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
    W = ekf_edge_work(nz, C.shape[0], Gz.shape[1], Hz.shape[1])
    S = S0
    for t in range(T):
        env_jacobians(code, fp, A, B, n, Z[t], U[t], Az, Bz)
        S, L, At, Ct, _, _ = ukf_step(code, fp, ip, A, B, C, landmarks, n, pr, GWG, HVH, Z[t], S, U[t],
                                ang_z, ang_y, lam, Wm, Wc)
        mm_into(L, Ct, W.LC)
        closed_loop_cov_into(At, Bz, Kz[t], L, Gz, Hz, noise, Pi0 if t == 0 else Pi_out[t - 1], W, Pi_out[t])
        S_out[t] = S
        L_out[t] = L
