"""Kalman filter steps: predict, and the Joseph-form update with its gain."""

from __future__ import annotations

from typing import cast

import numpy as np


def kalman_predict(S: np.ndarray, A: np.ndarray, GWG: np.ndarray) -> np.ndarray:
    """Predicted covariance ``A S Aᵀ + G W Gᵀ``, shape (n, n)."""
    Sp = A @ S @ A.T + GWG
    return cast(np.ndarray, 0.5 * (Sp + Sp.T))


def kalman_update(S_pred: np.ndarray, C: np.ndarray, HVH: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Kalman gain and Joseph-form updated covariance.

    Parameters
    ----------
    S_pred : numpy.ndarray, shape (n, n)
        Predicted covariance ``S⁻``.
    C : numpy.ndarray, shape (p, n)
    HVH : numpy.ndarray, shape (p, p)
        Measurement noise covariance ``H V Hᵀ``.

    Returns
    -------
    L : numpy.ndarray, shape (n, p)
        ``S⁻ Cᵀ (C S⁻ Cᵀ + H V Hᵀ)⁻¹`` (by a linear solve).
    S : numpy.ndarray, shape (n, n)
        ``(I − L C) S⁻ (I − L C)ᵀ + L H V Hᵀ Lᵀ``.
    """
    n = S_pred.shape[0]
    if C.shape[0] == 0:
        return np.zeros((n, 0)), S_pred.copy()
    innov = C @ S_pred @ C.T + HVH
    L = np.linalg.solve(innov, C @ S_pred).T
    IKC = np.eye(n) - L @ C
    S = IKC @ S_pred @ IKC.T + L @ HVH @ L.T
    return L, 0.5 * (S + S.T)
