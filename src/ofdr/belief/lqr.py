"""Finite-horizon LQR tracking gains.

The gains ``K_t`` do not depend on the target and the feed-forward ``k_t`` is linear in it, so they
are computed once per scenario (DESIGN §3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class LQRGains:
    """Time-varying tracking law ``u_t = K[t] x_t + F[t] x_s`` for ``t = 0..T-1``.

    Attributes
    ----------
    K : numpy.ndarray, shape (T, m, n)
        Feedback gains.
    F : numpy.ndarray, shape (T, m, n)
        Feed-forward gains: ``k_t = F[t] @ x_s`` for target state ``x_s``.
    P : numpy.ndarray, shape (T + 1, n, n)
        Cost-to-go Hessians; ``P[0]`` is the metric of the nearest-node query.
    """

    K: np.ndarray
    F: np.ndarray
    P: np.ndarray

    @property
    def horizon(self) -> int:
        return int(self.K.shape[0])


def lqr_tracking(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, QT: np.ndarray, horizon: int
) -> LQRGains:
    """Gains minimising ``Σ_{t<T} e_tᵀ Q e_t + u_tᵀ R u_t + e_Tᵀ QT e_T`` with ``e_t = x_t − x_s``.

    Backward recursion (DESIGN §2): with ``q_t = M_t x_s``, ``M_T = −QT``,
    ``β = R + Bᵀ P_{t+1} B``, ``K_t = −β⁻¹ Bᵀ P_{t+1} A``, ``F_t = −β⁻¹ Bᵀ M_{t+1}``,
    ``P_t = Q + Aᵀ P_{t+1} (A + B K_t)``, ``M_t = (A + B K_t)ᵀ M_{t+1} − Q``.

    Parameters
    ----------
    A : numpy.ndarray, shape (n, n)
    B : numpy.ndarray, shape (n, m)
    Q, QT : numpy.ndarray, shape (n, n)
    R : numpy.ndarray, shape (m, m)
    horizon : int

    Returns
    -------
    LQRGains
    """
    n, m = B.shape
    K = np.zeros((horizon, m, n))
    F = np.zeros((horizon, m, n))
    P = np.zeros((horizon + 1, n, n))
    P[horizon] = QT
    M = -QT
    for t in range(horizon - 1, -1, -1):
        Pn = P[t + 1]
        beta = R + B.T @ Pn @ B
        rhs = np.hstack([B.T @ Pn @ A, B.T @ M])
        sol = np.linalg.solve(beta, rhs)
        K[t] = -sol[:, :n]
        F[t] = -sol[:, n:]
        Acl = A + B @ K[t]
        Pt = Q + A.T @ Pn @ Acl
        P[t] = 0.5 * (Pt + Pt.T)
        M = Acl.T @ M - Q
    return LQRGains(K, F, P)
