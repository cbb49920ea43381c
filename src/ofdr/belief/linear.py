"""Closed-loop moments of true state and estimate under the Kalman filter + LQR steering law.

Two facts make this cheap (DESIGN §3):

* the **mean** of the true state equals the mean of the estimate and is an affine map of the
  edge's start mean and target, the same for every edge (:class:`MeanMap`);
* the **covariances** do not depend on means or targets; with a time-invariant model and a fixed
  horizon they depend only on the time index ``τ = depth · T + j`` (:class:`CovarianceCache`).
"""

from __future__ import annotations

import numpy as np

from ofdr.belief.closed_loop import closed_loop
from ofdr.belief.kalman import kalman_predict, kalman_update
from ofdr.belief.lqr import LQRGains
from ofdr.problem.model import Environment


def embed_gains(env: Environment, gains: LQRGains) -> tuple[np.ndarray, np.ndarray]:
    """LQR gains in Z-space with a position-only target.

    Returns
    -------
    Kz : numpy.ndarray, shape (T, m, nz)
        Feedback on the estimate of ``Z`` (zero on obstacle states).
    Fp : numpy.ndarray, shape (T, m, 2)
        Feed-forward per unit target position (target velocity zero): ``k_t = Fp[t] @ p_s``.
    """
    T, m, n = gains.K.shape
    Kz = np.zeros((T, m, env.nz))
    Kz[:, :, :n] = gains.K
    Fp = gains.F[:, :, list(env.position_index)]
    return Kz, Fp


class MeanMap:
    """Affine map from (start mean, target position) to the edge's per-step means.

    ``m_{j+1} = (A + B K_j) m_j + B Fp_j p_s``, so ``m_j = Phi[j] m_0 + Psi[j] p_s``.

    Parameters
    ----------
    env : Environment
    Kz, Fp : numpy.ndarray
        From :func:`embed_gains`.
    """

    def __init__(self, env: Environment, Kz: np.ndarray, Fp: np.ndarray) -> None:
        T = Kz.shape[0]
        nz = env.nz
        Phi = np.zeros((T + 1, nz, nz))
        Psi = np.zeros((T + 1, nz, 2))
        Phi[0] = np.eye(nz)
        for j in range(T):
            Acl = env.A + env.B @ Kz[j]
            Phi[j + 1] = Acl @ Phi[j]
            Psi[j + 1] = Acl @ Psi[j] + env.B @ Fp[j]
        self.horizon = T
        self.Phi = Phi
        self.Psi = Psi
        # Stacked so that one matrix product serves a whole batch of edges.
        self._PhiT = Phi.reshape((T + 1) * nz, nz).T.copy()
        self._PsiT = Psi.reshape((T + 1) * nz, 2).T.copy()

    def propagate(self, m0: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Per-step means of a batch of edges.

        Parameters
        ----------
        m0 : numpy.ndarray, shape (N, nz)
            Start means (the parents' terminal means).
        target : numpy.ndarray, shape (N, 2) or (2,)
            Target positions (one shared by all edges when 1-D).

        Returns
        -------
        numpy.ndarray, shape (N, T + 1, nz)
            Index 0 is ``m0`` itself.
        """
        out = m0 @ self._PhiT + target @ self._PsiT
        return out.reshape(out.shape[0], self.horizon + 1, -1)


class CovarianceCache:
    """Per-time-index covariances of the closed loop, grown on demand.

    For ``τ = 0, 1, ...``: ``Pi[τ]`` is the joint covariance of ``[Z; Ẑ]`` (shape ``(2nz, 2nz)``),
    ``S[τ]`` the filter's error covariance, ``L[τ]`` the Kalman gain that produced the estimate at
    ``τ`` (``L[0]`` is the root's, zero for an unconditioned root), and ``face_sigma[τ]`` the
    standard deviation of every obstacle face value (shape ``(n_obs, F)``).

    Parameters
    ----------
    env : Environment
    Kz : numpy.ndarray, shape (T, m, nz)
    S0 : numpy.ndarray, shape (nz, nz)
        Root estimation-error covariance; the root's estimate is known, so ``Pi[0] = diag(S0, 0)``.
    L0 : numpy.ndarray, shape (nz, p)
        Gain of the root update (zeros when the root is the unconditioned prior).
    """

    def __init__(self, env: Environment, Kz: np.ndarray, S0: np.ndarray, L0: np.ndarray) -> None:
        self.env = env
        self.Kz = Kz
        self.T = Kz.shape[0]
        nz = env.nz
        self._GWG = env.G @ env.W @ env.G.T
        self._HVH = env.H @ env.V @ env.H.T
        self._noise = np.zeros((env.G.shape[1] + env.H.shape[1],) * 2)
        q = env.G.shape[1]
        self._noise[:q, :q] = env.W
        self._noise[q:, q:] = env.V
        Pi0 = np.zeros((2 * nz, 2 * nz))
        Pi0[:nz, :nz] = S0
        self._n = 1
        cap = 8 * self.T + 1
        self.Pi = np.zeros((cap, 2 * nz, 2 * nz))
        self.S = np.zeros((cap, nz, nz))
        self.L = np.zeros((cap, nz, env.C.shape[0]))
        self.Pi[0], self.S[0], self.L[0] = Pi0, S0, L0
        self.face_sigma = np.zeros((cap, env.n_obstacles, env.face_offsets.shape[1]))
        self.face_sigma[0] = self._sigmas(S0)
        # Face-major flat copies (index f * n_obs + i) for the checker's fast kernels.
        self.sigma_fm = np.zeros((cap, self.face_sigma.shape[2] * env.n_obstacles))
        self.inv_sigma_fm = np.zeros_like(self.sigma_fm)
        self._store_fm(0)
        self._whiten: np.ndarray | None = None

    @property
    def size(self) -> int:
        """Number of time indices computed so far."""
        return self._n

    def _sigmas(self, Sigma: np.ndarray) -> np.ndarray:
        rows = self.env.face_rows
        return np.sqrt(np.maximum(np.einsum("ifz,zy,ify->if", rows, Sigma, rows), 0.0))

    def _store_fm(self, tau: int) -> None:
        fm = self.face_sigma[tau].T.reshape(-1)
        self.sigma_fm[tau] = fm
        # Zero-std faces (no uncertainty, or padding) get a huge factor that keeps the sign of s.
        self.inv_sigma_fm[tau] = 1.0 / np.maximum(fm, 1e-150)

    def ensure(self, tau_max: int) -> None:
        """Make sure every index up to and including ``tau_max`` is computed."""
        if tau_max < self._n:
            return
        cap = self.Pi.shape[0]
        if tau_max >= cap:
            new = max(2 * cap, tau_max + 1 + self.T)
            for name in ("Pi", "S", "L", "face_sigma", "sigma_fm", "inv_sigma_fm"):
                old = getattr(self, name)
                grown = np.zeros((new,) + old.shape[1:])
                grown[: self._n] = old[: self._n]
                setattr(self, name, grown)
        env = self.env
        nz = env.nz
        A, B, C, G, H = env.A, env.B, env.C, env.G, env.H
        for tau in range(self._n, tau_max + 1):
            K = self.Kz[(tau - 1) % self.T]
            S_pred = kalman_predict(self.S[tau - 1], A, self._GWG)
            L, S = kalman_update(S_pred, C, self._HVH)
            Abar, Gbar = closed_loop(A, B, C, G, H, K, L)
            Pi = Abar @ self.Pi[tau - 1] @ Abar.T + Gbar @ self._noise @ Gbar.T
            self.Pi[tau] = 0.5 * (Pi + Pi.T)
            self.S[tau], self.L[tau] = S, L
            self.face_sigma[tau] = self._sigmas(self.Pi[tau, :nz, :nz])
            self._store_fm(tau)
        self._n = tau_max + 1
        self._whiten = None

    def true_cov(self, tau: np.ndarray | int) -> np.ndarray:
        """Covariance of the true state ``Z`` at ``τ``, shape ``(..., nz, nz)``."""
        nz = self.env.nz
        return self.Pi[tau, :nz, :nz]

    def estimate_cov(self, tau: np.ndarray | int) -> np.ndarray:
        """Covariance of the estimate ``Ẑ`` at ``τ``, shape ``(..., nz, nz)``."""
        nz = self.env.nz
        return self.Pi[tau, nz:, nz:]

    def whitened_obstacles(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Obstacles in the whitened frame of ``Cov(p − c)`` at every computed ``τ``.

        Returns
        -------
        Wh : numpy.ndarray, shape (n_tau, n_obs, 2, 2)
            Whitening matrices (``Wh Cov Whᵀ = I``).
        vertices : numpy.ndarray, shape (n_tau, n_obs, F, 2)
        normals : numpy.ndarray, shape (n_tau, n_obs, F, 2)
            Unit outward normals (zero on padded faces).
        offsets : numpy.ndarray, shape (n_tau, n_obs, F)
        """
        if self._whiten is not None and self._whiten[0].shape[0] == self._n:
            return self._whiten
        env = self.env
        nz = env.nz
        Sig = self.Pi[: self._n, :nz, :nz]
        cov = np.einsum("iaz,tzy,iby->tiab", env.rel, Sig, env.rel)
        jitter = 1e-12 * np.maximum(np.trace(cov, axis1=-2, axis2=-1), 1e-24)
        cov = cov + jitter[..., None, None] * np.eye(2)
        Lc = np.linalg.cholesky(cov)
        Wh = np.linalg.inv(Lc)
        verts = np.einsum("tiab,ifb->tifa", Wh, env.vertices)
        # a·x <= b with x = Wh⁻¹ q  ⇔  (Wh⁻ᵀ a)·q <= b; Wh⁻¹ = Lc.
        nrm = np.einsum("tiba,ifb->tifa", Lc, env.face_normals)
        length = np.linalg.norm(nrm, axis=-1)
        safe = np.where(length > 0, length, 1.0)
        normals = nrm / safe[..., None]
        offsets = np.where(length > 0, env.face_offsets[None] / safe, 1.0)
        self._whiten = (Wh, verts, normals, offsets)
        return self._whiten


def root_belief(
    env: Environment, prior_cov: np.ndarray, measured: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Root estimation-error covariance and the gain of its update.

    Parameters
    ----------
    env : Environment
    prior_cov : numpy.ndarray, shape (nz, nz)
    measured : bool
        Condition the prior on the first measurement ``y_0`` (one Kalman update).

    Returns
    -------
    S0 : numpy.ndarray, shape (nz, nz)
    L0 : numpy.ndarray, shape (nz, p)
    """
    if not measured:
        return np.array(prior_cov, dtype=float), np.zeros((env.nz, env.C.shape[0]))
    L0, S0 = kalman_update(np.asarray(prior_cov, float), env.C, env.H @ env.V @ env.H.T)
    return S0, L0
