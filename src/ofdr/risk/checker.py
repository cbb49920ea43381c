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

from ofdr.belief.propagator import BeliefStore, EdgeBeliefs
from ofdr.problem.geometry import (
    ConvexPolygon,
    point_segment_distance,
    segment_hits_halfspaces,
    segment_polygon_distance,
    whiten_polygons,
)
from ofdr.problem.model import StateModel
from ofdr.risk import bounds
from ofdr.risk.bounds import risk_from_distance, tightening

#: Tolerance on the workspace test of a mean (m): a mean on the boundary is inside.
WORKSPACE_TOL = 1e-12
#: Smallest face standard deviation used as a divisor; zero-std faces (no uncertainty, or
#: padding) get a huge factor that keeps the sign of the face value.
MIN_SIGMA = 1e-150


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


class FaceStatistics:
    """Per-key statistics of every obstacle face, derived from a belief store and kept in step
    with it as it grows: ``sigma[k]`` the std of each face value (shape ``(n_obs, F)``), its
    face-major flat copies for the fast paths, and (on request) the obstacles whitened by each
    key's ``Cov(p − c)``.

    Parameters
    ----------
    model : StateModel
    store : BeliefStore
    """

    def __init__(self, model: StateModel, store: BeliefStore) -> None:
        self.model, self.store = model, store
        n_obs, F = model.face_offsets.shape
        self._n = 0
        self.sigma = np.zeros((0, n_obs, F))
        self.sigma_fm = np.zeros((0, F * n_obs))
        self.inv_sigma_fm = np.zeros((0, F * n_obs))
        self._whitened: tuple[np.ndarray, ...] | None = None
        self.sync()

    def sync(self) -> None:
        """Derive the statistics of store rows added since the last call."""
        n_new = self.store.size
        if n_new == self._n:
            return
        cap = self.sigma.shape[0]
        if n_new > cap:
            new = max(2 * cap, n_new)
            for name in ("sigma", "sigma_fm", "inv_sigma_fm"):
                old = getattr(self, name)
                grown = np.zeros((new,) + old.shape[1:])
                grown[: self._n] = old[: self._n]
                setattr(self, name, grown)
        rows = self.model.face_rows
        cov = self.store.true_cov(np.arange(self._n, n_new))
        sig = np.sqrt(np.maximum(np.einsum("ifz,kzy,ify->kif", rows, cov, rows), 0.0))
        self.sigma[self._n : n_new] = sig
        fm = sig.transpose(0, 2, 1).reshape(n_new - self._n, -1)
        self.sigma_fm[self._n : n_new] = fm
        self.inv_sigma_fm[self._n : n_new] = 1.0 / np.maximum(fm, MIN_SIGMA)
        self._n = n_new
        self._whitened = None

    def whitened(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Obstacles in the whitened frame of ``Cov(p − c)`` at every key.

        Returns
        -------
        Wh : numpy.ndarray, shape (n_keys, n_obs, 2, 2)
            Whitening matrices (``Wh Cov Whᵀ = I``).
        vertices : numpy.ndarray, shape (n_keys, n_obs, F, 2)
        normals : numpy.ndarray, shape (n_keys, n_obs, F, 2)
            Unit outward normals (zero on padded faces).
        offsets : numpy.ndarray, shape (n_keys, n_obs, F)
        """
        self.sync()
        if self._whitened is None:
            m = self.model
            Sig = self.store.true_cov(np.arange(self._n))
            cov = np.einsum("iaz,tzy,iby->tiab", m.rel, Sig, m.rel)
            self._whitened = whiten_polygons(cov, m.vertices, m.face_normals, m.face_offsets)
        return self._whitened  # type: ignore[return-value]


class RiskChecker:
    """Checks batches of edges against the obstacles and the workspace.

    Parameters
    ----------
    model : StateModel
    store : BeliefStore
        The propagator's covariance store that the edges' keys address.
    workspace : ConvexPolygon
    mode : {"det", "cc", "dr"}
    alpha : float
        Total risk per step, in (0, 0.5].
    allocation : {"optimal", "uniform", "per-obstacle"}
    bound : {"face", "polytope"}
    kernel : {"auto", "numba", "numpy"}
    """

    def __init__(
        self,
        model: StateModel,
        store: BeliefStore,
        workspace: ConvexPolygon,
        mode: str,
        alpha: float,
        allocation: str = "optimal",
        bound: str = "face",
        kernel: str = "auto",
    ) -> None:
        self.model, self.mode, self.alpha = model, mode, float(alpha)
        self.allocation, self.bound = allocation, bound
        self.faces = FaceStatistics(model, store)
        n_obs = model.n_obstacles
        self.n_obs = n_obs
        F = model.face_offsets.shape[1] if n_obs else 0
        self._F = F
        # Face-major order (index f * n_obs + i), see _max_over_faces.
        self._rows = model.face_rows.transpose(1, 0, 2).reshape(F * n_obs, model.nz).T.copy()
        self._offsets = model.face_offsets.T.reshape(-1)
        self._pos = list(model.position_index)
        self._ws_normals = workspace.normals
        self._ws_offsets = workspace.offsets
        self._limit = bounds.obstacle_limit(allocation, self.alpha, n_obs)
        self._kappa_limit = float(tightening(mode, self._limit))
        from ofdr.risk import kernels

        self.kernel = "numba" if (kernel != "numpy" and kernels.HAVE_NUMBA and bound == "face"
                                  and n_obs > 0) else "numpy"
        self._kernel_fn = kernels.check_kernel
        self._kernel_problem = kernels.CheckProblem(
            rows=self._rows, offsets=self._offsets, ws_normals=self._ws_normals,
            ws_offsets=self._ws_offsets, pos0=self._pos[0], pos1=self._pos[1],
            mode=bounds.MODE_CODE[mode], allocation=bounds.ALLOCATION_CODE[allocation],
            alpha=self.alpha, limit=self._limit, kappa_limit=self._kappa_limit,
            n_obs=n_obs, n_faces=F, ws_tol=WORKSPACE_TOL,
        )
        if self.kernel == "numba":
            # Load (or compile) the kernel now, so that planning time does not include it.
            self.check(EdgeBeliefs(np.zeros((1, 2, model.nz)), np.zeros((1, 2), dtype=np.intp)))

    def check(self, edges: EdgeBeliefs) -> EdgeCheck:
        """Check a batch of edges.

        Parameters
        ----------
        edges : EdgeBeliefs
            Per-step means ``(N, T + 1, nz)`` (index 0 the edge's start, its parent's terminal
            mean) and the store keys ``(N, T + 1)`` of their covariances.

        Returns
        -------
        EdgeCheck
        """
        means, keys = edges.means, edges.keys
        self.faces.sync()
        if self.kernel == "numba":
            f = self.faces
            out = self._kernel_fn(
                np.ascontiguousarray(means), np.ascontiguousarray(keys, dtype=np.int64),
                f.sigma_fm, f.inv_sigma_fm, self._kernel_problem,
            )
            return EdgeCheck(out[0], out[1], out[2], out[3], out[4])
        N, T1, _ = means.shape
        pos = means[:, :, self._pos]
        ws = pos @ self._ws_normals.T - self._ws_offsets
        inside_ws = ws.reshape(N, -1).max(axis=1) <= WORKSPACE_TOL
        n_obs = self.n_obs
        if n_obs == 0:
            z = np.zeros((N, T1, 0))
            ok = np.ones((N, T1), bool)
            return EdgeCheck(inside_ws, z, ok, np.ones((N, T1 - 1), bool), inside_ws)
        risk, s, sigma = self._risk(means, keys)
        step_ok = bounds.step_ok(risk, self.allocation, self.alpha)
        segment_ok = np.ones((N, T1 - 1), bool)
        cand = inside_ws & step_ok.all(axis=1)
        if cand.any():
            # Segments only for edges whose steps all pass (most rejected edges stop here).
            idx = np.flatnonzero(cand)
            segment_ok[idx] = ~self._segment_hits(means[idx], keys[idx], risk[idx], s[idx], sigma[idx])
        feasible = cand & segment_ok.all(axis=1)
        return EdgeCheck(feasible, risk, step_ok, segment_ok, inside_ws)

    def _segment_hits(
        self, means: np.ndarray, keys: np.ndarray, risk: np.ndarray, s: np.ndarray, sigma: np.ndarray
    ) -> np.ndarray:
        """Whether each segment enters an obstacle inflated by its allocated margin, (N, T)."""
        F, n_obs = self._F, self.n_obs
        if self.allocation == "optimal":
            kappa = tightening(self.mode, bounds.allocated(risk, self.allocation, self.alpha))
            if self.bound == "polytope":
                return self._polytope_segments(means, keys, kappa)
            margin = np.tile(kappa, F) * sigma
        else:
            if self.bound == "polytope":
                kappa = np.full(risk.shape, self._kappa_limit)
                return self._polytope_segments(means, keys, kappa)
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
        self, means: np.ndarray, keys: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-obstacle risk ``(N, T1, n_obs)``; face values and face sigmas, face-major
        ``(N, T1, F * n_obs)``."""
        s = means @ self._rows - self._offsets
        sigma = self.faces.sigma_fm[keys]
        if self.mode == "det":
            risk = (_max_over_faces(s, self._F) < 0).astype(float)
        elif self.bound == "polytope":
            risk = self._polytope_risk(means, keys, s)
        else:
            dmax = _max_over_faces(s * self.faces.inv_sigma_fm[keys], self._F)
            risk = risk_from_distance(self.mode, dmax)
        return risk, s, sigma

    def _polytope_risk(self, means: np.ndarray, keys: np.ndarray, s: np.ndarray) -> np.ndarray:
        Wh, verts, normals, offsets = self.faces.whitened()
        rel = np.einsum("iaz,ntz->ntia", self.model.rel, means)
        q = np.einsum("ntiab,ntib->ntia", Wh[keys], rel)
        v = verts[keys]
        v_next = np.roll(v, -1, axis=-2)
        dist = point_segment_distance(q[..., None, :], v, v_next).min(axis=-1)
        inside = _max_over_faces(s, self._F) < 0
        return risk_from_distance("dr", np.where(inside, -1.0, dist))

    def _polytope_segments(
        self, means: np.ndarray, keys: np.ndarray, kappa: np.ndarray
    ) -> np.ndarray:
        Wh, verts, normals, offsets = self.faces.whitened()
        rel = np.einsum("iaz,ntz->ntia", self.model.rel, means)
        hit = np.zeros((means.shape[0], means.shape[1] - 1, self.n_obs), bool)
        for end in (0, 1):  # whitening of each endpoint's covariance
            t = keys[:, end : keys.shape[1] - 1 + end]
            W = Wh[t]
            q0 = np.einsum("ntiab,ntib->ntia", W, rel[:, :-1])
            q1 = np.einsum("ntiab,ntib->ntia", W, rel[:, 1:])
            d = segment_polygon_distance(q0, q1, verts[t], normals[t], offsets[t])
            k = kappa[:, end : kappa.shape[1] - 1 + end]
            hit |= d < k
        return hit.any(axis=-1)

    def point_risk(self, means: np.ndarray, keys: np.ndarray) -> np.ndarray:
        """Risk bound of every obstacle at single beliefs.

        Parameters
        ----------
        means : numpy.ndarray, shape (N, nz)
        keys : numpy.ndarray of int, shape (N,)
            Store keys of their covariances.

        Returns
        -------
        numpy.ndarray, shape (N, n_obs)
        """
        if self.n_obs == 0:
            return np.zeros((means.shape[0], 0))
        self.faces.sync()
        risk, _, _ = self._risk(means[:, None, :], np.asarray(keys)[:, None])
        return risk[:, 0]
