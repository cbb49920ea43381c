"""Risk bounds, tightening and the feasibility check of a batch of edges (DESIGN §4).

For a face with value ``s = aᵀ(p − c) − b`` (``s >= 0`` outside), mean ``μ_s`` and standard
deviation ``σ_s``, write ``d = μ_s / σ_s``. The risk bound of the face is

* ``det``: 0 if ``μ_s >= 0`` else 1 (uncertainty ignored);
* ``cc``: ``Φ(−d)``, exact for Gaussian noise;
* ``dr``: ``1 / (1 + d²)`` for ``d > 0`` else 1, the one-sided Chebyshev (Cantelli) bound, exact
  over all distributions with the given mean and covariance.

An obstacle's bound is the smallest over its faces (``face``), or for ``dr`` the exact bound of
the whole polytope ``1 / (1 + d_C²)`` with ``d_C`` the Mahalanobis distance from the mean to it
(``polytope``, Marshall–Olkin).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ofdr.belief.linear import CovarianceCache
from ofdr.problem.geometry import (
    ConvexPolygon,
    point_segment_distance,
    segment_hits_halfspaces,
    segment_polygon_distance,
)
from ofdr.problem.model import Environment
from ofdr.risk.bounds import risk_from_distance, tightening


@dataclass(frozen=True)
class EdgeCheck:
    """Result of checking a batch of edges.

    Attributes
    ----------
    feasible : numpy.ndarray of bool, shape (N,)
    risk : numpy.ndarray, shape (N, T + 1, n_obs)
        Risk bound of every obstacle at every step (index 0 = the edge's start).
    step_ok : numpy.ndarray of bool, shape (N, T + 1)
        The step's risk is within its allocation.
    segment_ok : numpy.ndarray of bool, shape (N, T)
        The segment from step ``j`` to ``j + 1`` avoids the inflated obstacles.
    inside_workspace : numpy.ndarray of bool, shape (N,)
    """

    feasible: np.ndarray
    risk: np.ndarray
    step_ok: np.ndarray
    segment_ok: np.ndarray
    inside_workspace: np.ndarray


def _max_over_faces(x: np.ndarray, n_faces: int) -> np.ndarray:
    """Max over the face axis of a face-major array ``(..., F * n_obs)`` -> ``(..., n_obs)``.

    Explicit pairwise maxima over contiguous slices: numpy's reductions over tiny axes are slow.
    """
    n = x.shape[-1] // n_faces
    out = x[..., :n]
    for f in range(1, n_faces):
        out = np.maximum(out, x[..., f * n : (f + 1) * n])
    return out


def _any_over_faces(x: np.ndarray, n_faces: int) -> np.ndarray:
    """Logical or over the face axis of a face-major boolean array."""
    n = x.shape[-1] // n_faces
    out = x[..., :n]
    for f in range(1, n_faces):
        out = out | x[..., f * n : (f + 1) * n]
    return out


class RiskChecker:
    """Checks batches of edges against the obstacles and the workspace.

    Parameters
    ----------
    env : Environment
    cache : CovarianceCache
    workspace : ConvexPolygon
    mode : {"det", "cc", "dr"}
    alpha : float
        Total risk per step, in (0, 0.5].
    allocation : {"optimal", "uniform", "per-obstacle"}
    bound : {"face", "polytope"}
    """

    def __init__(
        self,
        env: Environment,
        cache: CovarianceCache,
        workspace: ConvexPolygon,
        mode: str,
        alpha: float,
        allocation: str = "optimal",
        bound: str = "face",
        kernel: str = "auto",
    ) -> None:
        self.env, self.cache, self.mode, self.alpha = env, cache, mode, float(alpha)
        self.allocation, self.bound = allocation, bound
        n_obs = env.n_obstacles
        self.n_obs = n_obs
        F = env.face_offsets.shape[1] if n_obs else 0
        self._F = F
        # Face-major order (index f * n_obs + i), see _max_over_faces.
        self._rows = env.face_rows.transpose(1, 0, 2).reshape(F * n_obs, env.nz).T.copy()
        self._offsets = env.face_offsets.T.reshape(-1)
        self._pos = list(env.position_index)
        self._ws_normals = workspace.normals
        self._ws_offsets = workspace.offsets
        self._limit = {"optimal": self.alpha, "uniform": self.alpha / max(n_obs, 1),
                       "per-obstacle": self.alpha}[allocation]
        self._kappa_limit = float(tightening(mode, self._limit))
        from ofdr.risk import kernels

        self.kernel = "numba" if (kernel != "numpy" and kernels.HAVE_NUMBA and bound == "face"
                                  and n_obs > 0) else "numpy"
        self._codes = (kernels.MODE_CODES[mode], kernels.ALLOC_CODES[allocation])
        self._kernel_fn = kernels.check_kernel
        if self.kernel == "numba":
            # Load (or compile) the kernel now, so that planning time does not include it.
            self.check(np.zeros((1, 2, env.nz)), np.zeros(1, dtype=np.int64))

    def check(self, means: np.ndarray, tau0: np.ndarray) -> EdgeCheck:
        """Check a batch of edges.

        Parameters
        ----------
        means : numpy.ndarray, shape (N, T + 1, nz)
            Per-step true-state means, index 0 the edge's start (its parent's terminal mean).
        tau0 : numpy.ndarray of int, shape (N,)
            Time index of each edge's start (``parent depth · T``).

        Returns
        -------
        EdgeCheck
        """
        if self.kernel == "numba":
            c = self.cache
            out = self._kernel_fn(
                np.ascontiguousarray(means), np.asarray(tau0, dtype=np.int64), self._rows,
                self._offsets, c.sigma_fm, c.inv_sigma_fm, self._ws_normals, self._ws_offsets,
                self._pos[0], self._pos[1], self._codes[0], self._codes[1], self.alpha,
                self._limit, self._kappa_limit, self.n_obs, self._F,
            )
            return EdgeCheck(out[0], out[1], out[2], out[3], out[4])
        N, T1, _ = means.shape
        pos = means[:, :, self._pos]
        ws = pos @ self._ws_normals.T - self._ws_offsets
        inside_ws = ws.reshape(N, -1).max(axis=1) <= 1e-12
        n_obs = self.n_obs
        if n_obs == 0:
            z = np.zeros((N, T1, 0))
            ok = np.ones((N, T1), bool)
            return EdgeCheck(inside_ws, z, ok, np.ones((N, T1 - 1), bool), inside_ws)
        taus = tau0[:, None] + np.arange(T1)
        risk, s, sigma = self._risk(means, taus)
        if self.allocation == "optimal":
            total = risk.sum(axis=-1)
            step_ok = total <= self.alpha
        else:
            step_ok = risk.max(axis=-1) <= self._limit
        segment_ok = np.ones((N, T1 - 1), bool)
        cand = inside_ws & step_ok.all(axis=1)
        if cand.any():
            # Segments only for edges whose steps all pass (most rejected edges stop here).
            idx = np.flatnonzero(cand)
            segment_ok[idx] = ~self._segment_hits(means[idx], taus[idx], risk[idx], s[idx], sigma[idx])
        feasible = cand & segment_ok.all(axis=1)
        return EdgeCheck(feasible, risk, step_ok, segment_ok, inside_ws)

    def _segment_hits(
        self, means: np.ndarray, taus: np.ndarray, risk: np.ndarray, s: np.ndarray, sigma: np.ndarray
    ) -> np.ndarray:
        """Whether each segment enters an obstacle inflated by its allocated margin, (N, T)."""
        F, n_obs = self._F, self.n_obs
        if self.allocation == "optimal":
            # Share the unused risk equally: α_i = r_i + (α − Σ r) / n, a valid allocation.
            slack = (self.alpha - risk.sum(axis=-1)) / n_obs
            alloc = np.clip(risk + slack[..., None], 1e-300, self.alpha)
            kappa = tightening(self.mode, alloc)
            if self.bound == "polytope":
                return self._polytope_segments(means, taus, kappa)
            margin = np.tile(kappa, F) * sigma
        else:
            if self.bound == "polytope":
                kappa = np.full(risk.shape, self._kappa_limit)
                return self._polytope_segments(means, taus, kappa)
            margin = self._kappa_limit * sigma
        # The obstacle inflated by the larger of its two endpoint margins.
        margin = np.maximum(margin[:, :-1], margin[:, 1:])
        s0, s1 = s[:, :-1], s[:, 1:]
        # Cheap exclusion: both endpoints beyond the same inflated face -> no hit.
        clear = _any_over_faces((s0 >= margin) & (s1 >= margin), F)
        N, T = clear.shape[:2]
        hits = np.zeros((N, T), bool)
        if clear.all():
            return hits
        n, t, i = np.nonzero(~clear)
        cols = np.arange(F)[None, :] * n_obs + i[:, None]
        h = segment_hits_halfspaces(
            s0[n[:, None], t[:, None], cols], s1[n[:, None], t[:, None], cols],
            margin[n[:, None], t[:, None], cols],
        )
        np.logical_or.at(hits, (n, t), h)
        return hits

    def _risk(
        self, means: np.ndarray, taus: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-obstacle risk ``(N, T1, n_obs)``; face values and face sigmas, face-major
        ``(N, T1, F * n_obs)``."""
        s = means @ self._rows - self._offsets
        sigma = self.cache.sigma_fm[taus]
        if self.mode == "det":
            risk = (_max_over_faces(s, self._F) < 0).astype(float)
        elif self.bound == "polytope":
            risk = self._polytope_risk(means, taus, s)
        else:
            dmax = _max_over_faces(s * self.cache.inv_sigma_fm[taus], self._F)
            risk = risk_from_distance(self.mode, dmax)
        return risk, s, sigma

    def _polytope_risk(self, means: np.ndarray, taus: np.ndarray, s: np.ndarray) -> np.ndarray:
        Wh, verts, normals, offsets = self.cache.whitened_obstacles()
        rel = np.einsum("iaz,ntz->ntia", self.env.rel, means)
        q = np.einsum("ntiab,ntib->ntia", Wh[taus], rel)
        v = verts[taus]
        v_next = np.roll(v, -1, axis=-2)
        dist = point_segment_distance(q[..., None, :], v, v_next).min(axis=-1)
        inside = _max_over_faces(s, self._F) < 0
        return risk_from_distance("dr", np.where(inside, -1.0, dist))

    def _polytope_segments(
        self, means: np.ndarray, taus: np.ndarray, kappa: np.ndarray
    ) -> np.ndarray:
        Wh, verts, normals, offsets = self.cache.whitened_obstacles()
        rel = np.einsum("iaz,ntz->ntia", self.env.rel, means)
        hit = np.zeros((means.shape[0], means.shape[1] - 1, self.n_obs), bool)
        for end in (0, 1):  # whitening of each endpoint's covariance
            t = taus[:, end : taus.shape[1] - 1 + end]
            W = Wh[t]
            q0 = np.einsum("ntiab,ntib->ntia", W, rel[:, :-1])
            q1 = np.einsum("ntiab,ntib->ntia", W, rel[:, 1:])
            d = segment_polygon_distance(q0, q1, verts[t], normals[t], offsets[t])
            k = kappa[:, end : kappa.shape[1] - 1 + end]
            hit |= d < k
        return hit.any(axis=-1)

    def point_risk(self, means: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Risk bound of every obstacle at single beliefs.

        Parameters
        ----------
        means : numpy.ndarray, shape (N, nz)
        tau : numpy.ndarray of int, shape (N,)

        Returns
        -------
        numpy.ndarray, shape (N, n_obs)
        """
        if self.n_obs == 0:
            return np.zeros((means.shape[0], 0))
        risk, _, _ = self._risk(means[:, None, :], np.asarray(tau)[:, None])
        return risk[:, 0]
