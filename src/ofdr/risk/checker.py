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

import time
from dataclasses import dataclass
from typing import Any, cast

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
from ofdr.risk import bounds, kernels
from ofdr.risk.bounds import risk_from_distance, tightening
from ofdr.risk.culling import CULL_MIN_OBSTACLES, cull_radius, cull_tail, culls, face_cull, near_obstacles
from ofdr.risk.kernels import M_CERTIFICATE, M_CHEAP, M_INSIDE, M_PENDING, M_SDP, M_SINGLE, M_UNDECIDED
from ofdr.risk.lower import LawPool
from ofdr.risk.union import CertificatePool, PreparedUnionSDP, certified_quadratic, ipm

#: Culling: prepared SDPs (with their certificates) kept for this many near sets.
MAX_CULLED_SETS = 256
#: Tolerance on the workspace test of a mean (m): a mean on the boundary is inside.
WORKSPACE_TOL = 1e-12
#: A wall is seen by the compiled union screen as a rectangle this many room sizes deep.
WALL_DEPTH = 1e4
#: Smallest face standard deviation used as a divisor; zero-std faces (no uncertainty, or
#: padding) get a huge factor that keeps the sign of the face value.
MIN_SIGMA = 1e-150


@dataclass(slots=True)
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
    undecided : numpy.ndarray of bool, shape (N,), optional
        Union bound only: edges whose cheap bounds could not decide some step (``feasible`` is
        False for them until :meth:`RiskChecker.resolve` runs the exact SDP).
    step_risk : numpy.ndarray, shape (N, T + 1), optional
        Union bound only: the step's risk as decided (exact where the SDP or the slab test ran,
        else the bound that decided; see ``step_method``).
    step_method : numpy.ndarray of int8, shape (N, T + 1), optional
        Union bound only: index into :data:`ofdr.risk.kernels.UNION_METHODS`.
    between_risk, between_method : numpy.ndarray, shape (N, T, K), optional
        Union bound only: the same at the ``K`` interpolated beliefs between consecutive steps.
    """

    feasible: np.ndarray
    risk: np.ndarray
    step_ok: np.ndarray
    segment_ok: np.ndarray
    inside_workspace: np.ndarray
    undecided: np.ndarray | None = None
    step_risk: np.ndarray | None = None
    step_method: np.ndarray | None = None
    between_risk: np.ndarray | None = None
    between_method: np.ndarray | None = None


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
    with it as it grows: the standard deviation of each face value, and (on request) the
    obstacles whitened by each key's ``Cov(p − c)``.

    A face value's deviation depends only on the face's row of ``rows`` (its normal in the state):
    faces that share a row share a column of :attr:`sd` (``sd_col`` maps each face-major face
    ``f * n_obs + i`` to it). A map's thousands of boxes have four distinct rows (±x, ±y), so the
    tables stay four columns wide however many pieces the map has. Up to ``CULL_MIN_OBSTACLES``
    obstacles every face has its own column (the arithmetic the golden trees were recorded with).

    Parameters
    ----------
    model : StateModel
    store : BeliefStore
    """

    def __init__(self, model: StateModel, store: BeliefStore) -> None:
        self.model, self.store = model, store
        n_obs, F = model.face_offsets.shape
        nz = model.nz
        self._n = 0
        self._shape = (n_obs, F)
        flat = model.face_rows.transpose(1, 0, 2).reshape(F * n_obs, nz)  # face-major rows
        self._shared = n_obs > CULL_MIN_OBSTACLES
        if self._shared:
            uniq, inverse = np.unique(flat, axis=0, return_inverse=True)
            self.sd_rows = np.ascontiguousarray(uniq.T)
            self.sd_col = inverse.reshape(-1).astype(np.int64)
            # r rᵀ of every distinct row, flattened: σ² = vec(Σ) · vec(r rᵀ), one matrix product.
            self._outer = np.einsum("fz,fy->fzy", uniq, uniq).reshape(len(uniq), nz * nz).T.copy()
        else:
            self.sd_rows = np.ascontiguousarray(flat.T)
            self.sd_col = np.arange(F * n_obs, dtype=np.int64)
        n_sd = self.sd_rows.shape[1]
        self.sd = np.zeros((0, n_sd))
        """``(capacity, n_sd)`` standard deviations per key and distinct row (rows ``>= n`` unset)."""
        self.inv_sd = np.zeros((0, n_sd))
        """``1 / max(sd, MIN_SIGMA)``."""
        self._whitened: tuple[np.ndarray, ...] | None = None
        self.sync()

    def sync(self) -> None:
        """Derive the statistics of store rows added since the last call."""
        n_new = self.store.size
        if n_new == self._n:
            return
        cap = self.sd.shape[0]
        if n_new > cap:
            new = max(2 * cap, n_new)
            for name in ("sd", "inv_sd"):
                old = getattr(self, name)
                grown = np.zeros((new,) + old.shape[1:])
                grown[: self._n] = old[: self._n]
                setattr(self, name, grown)
        cov = self.store.true_cov(np.arange(self._n, n_new))
        if self._shared:
            nz = cov.shape[-1]
            sd = np.sqrt(np.maximum(cov.reshape(-1, nz * nz) @ self._outer, 0.0))
        else:  # (the summation order the golden trees were recorded with)
            var = np.einsum("ifz,kzy,ify->kif", self.model.face_rows, cov, self.model.face_rows)
            sd = np.sqrt(np.maximum(var, 0.0)).transpose(0, 2, 1).reshape(n_new - self._n, -1)
        self.sd[self._n : n_new] = sd
        self.inv_sd[self._n : n_new] = 1.0 / np.maximum(sd, MIN_SIGMA)
        self._n = n_new
        self._whitened = None

    def sigma_at(self, keys: np.ndarray) -> np.ndarray:
        """Face standard deviations at ``keys`` (any shape ``K``), face-major: ``K + (F * n_obs,)``."""
        return cast(np.ndarray, self.sd[keys][..., self.sd_col])

    def inv_sigma_at(self, keys: np.ndarray) -> np.ndarray:
        """``1 / max(σ, MIN_SIGMA)`` at ``keys``, as :meth:`sigma_at`."""
        return cast(np.ndarray, self.inv_sd[keys][..., self.sd_col])

    @property
    def sigma(self) -> np.ndarray:
        """Face standard deviations ``(n_keys, n_obs, F)``."""
        n_obs, F = self._shape
        return self.sigma_at(np.arange(self._n)).reshape(self._n, F, n_obs).transpose(0, 2, 1)

    def truncate(self, n: int) -> None:
        """Forget the statistics of store rows ``n`` and above (the store dropped or moved them)."""
        if n < self._n:
            self._n = n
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


#: Values (steps × faces of every obstacle) per chunk of :meth:`RiskChecker.path_risk`.
PATH_CHUNK_VALUES = 1 << 20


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
        walls: str = "mean",
        between_steps: int = 3,
        culling: str = "auto",
    ) -> None:
        self.model, self.mode, self.alpha = model, mode, float(alpha)
        self.culling = culling
        self.cull_r = 0.0  # culling radius in σ (0: every obstacle is checked; ofdr.risk.culling)
        self.cull_tail = 0.0
        self.walls, self.between_steps = walls, between_steps
        self.sdp_solves = 0
        self.sdp_seconds = 0.0
        self.certified = 0
        self.refuted = 0  # beliefs refused by an earlier SDP's worst-case law (ofdr.risk.lower)
        self.early = True  # SDPs stop once their iterates prove the decision (PreparedUnionSDP.solve)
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

        self.kernel = "numba" if (kernel != "numpy" and kernels.HAVE_NUMBA and bound in ("face", "union")
                                  and n_obs > 0) else "numpy"
        if bound == "union":
            self._setup_union(workspace)
        self._kernel_fn = kernels.check_kernel
        cull = self._face_culling()
        self._kernel_problem = kernels.CheckProblem(
            rows=self._rows, offsets=self._offsets, ws_normals=self._ws_normals,
            ws_offsets=self._ws_offsets, pos0=self._pos[0], pos1=self._pos[1],
            mode=bounds.MODE_CODE[mode], allocation=bounds.ALLOCATION_CODE[allocation],
            alpha=self.alpha, limit=self._limit, kappa_limit=self._kappa_limit,
            n_obs=n_obs, n_faces=F, ws_tol=WORKSPACE_TOL, sd_rows=self.faces.sd_rows,
            sd_col=self.faces.sd_col, **cull,
        )
        if self.kernel == "numba" or bound == "union":
            # Load (or compile) the kernel now, so that planning time does not include it.
            self.check(EdgeBeliefs(np.zeros((1, 2, model.nz)), np.zeros((1, 2), dtype=np.intp)))

    def _face_culling(self) -> dict[str, Any]:
        """The face kernel's culling fields (:func:`ofdr.risk.culling.face_cull`): only for the
        compiled kernel, many obstacles, all of them known axis-aligned boxes."""
        m, n_obs = self.model, self.n_obs
        if not (self.kernel == "numba" and self.bound == "face" and culls(self.culling, n_obs)):
            return {}
        normals = m.face_normals
        a = np.abs(normals)
        boxes = (normals.shape[1] == 4 and np.allclose(a.max(axis=2), 1.0, atol=1e-12)
                 and np.allclose(a.min(axis=2), 0.0, atol=1e-12)
                 and np.allclose(normals.sum(axis=1), 0.0, atol=1e-12))  # ±x and ±y, each once
        if not boxes or any(zi is not None for zi in m.obstacle_z_index):
            return {}
        fx = int(np.argmax(np.abs(normals[0, :, 0])))
        fy = int(np.argmax(np.abs(normals[0, :, 1])))
        r, tail = face_cull(self.mode, self.allocation, self.alpha, n_obs)
        verts = m.vertices
        bbox = np.stack([verts[:, :, 0].min(axis=1), verts[:, :, 0].max(axis=1),
                         verts[:, :, 1].min(axis=1), verts[:, :, 1].max(axis=1)], axis=1)
        self.cull_r, self.cull_tail = r, tail
        return {"cull": True, "cull_r": r, "tail": tail, "bbox": np.ascontiguousarray(bbox),
                "sx_col": int(self.faces.sd_col[fx * n_obs]), "sy_col": int(self.faces.sd_col[fy * n_obs])}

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
        faces = self.faces
        if faces._n != faces.store.size:
            faces.sync()
        if self.bound == "union":
            return self._check_union(edges)
        if self.kernel == "numba":
            out = self._kernel_fn(
                np.ascontiguousarray(means), np.ascontiguousarray(keys, dtype=np.int64),
                faces.sd, faces.inv_sd, self._kernel_problem,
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
        sigma = self.faces.sigma_at(keys)
        if self.mode == "det":
            risk = (_max_over_faces(s, self._F) < 0).astype(float)
        elif self.bound == "polytope":
            risk = self._polytope_risk(means, keys, s)
        else:
            dmax = _max_over_faces(s * self.faces.inv_sigma_at(keys), self._F)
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
        out = hit.any(axis=-1)
        assert isinstance(out, np.ndarray)  # hit is 3-D: reducing one axis leaves an array, not a scalar
        return out

    # ------------------------------------------------------------------ union bound
    def _setup_union(self, workspace: ConvexPolygon) -> None:
        """Obstacles (and, with ``walls = "risk"``, the room's walls) for the union bound.

        The compiled screen sees every obstacle as a 2-D polygon in its own relative frame; a
        wall is the half-plane outside one workspace edge, which the screen sees as a rectangle
        reaching ``WALL_DEPTH`` room sizes outside the room (its worst-case probability differs from
        the half-plane's by ``O(1 / WALL_DEPTH²)``); the exact SDP uses the half-plane.
        """

        m = self.model
        n_obs, F = m.face_offsets.shape
        rel = [m.rel[i] for i in range(n_obs)]
        verts = [m.vertices[i] for i in range(n_obs)]
        frame = [0 if zi is None else 1 + i for i, zi in enumerate(m.obstacle_z_index)]
        # Exact SDP: obstacles as polyhedra in Z, {Z : rows Z <= offsets}, padding rows dropped.
        keep = np.linalg.norm(m.face_normals, axis=2) > 0  # (n_obs, F), all obstacles at once
        if keep.all():  # no padding rows (a map's boxes): the model's rows as they are
            sdp = list(zip(m.face_rows, m.face_offsets, strict=True))
        else:
            sdp = [(m.face_rows[i][keep[i]], m.face_offsets[i][keep[i]]) for i in range(n_obs)]
        P = m.position_selector
        self.union_names = list(m.obstacle_names)
        lo, hi = m.vertices.min(axis=1), m.vertices.max(axis=1)  # (n_obs, 2)
        boxes = list(np.stack([lo[:, 0], hi[:, 0], lo[:, 1], hi[:, 1]], axis=1))
        if self.walls == "risk":
            xmin, xmax, ymin, ymax = workspace.bounds
            depth = WALL_DEPTH * max(xmax - xmin, ymax - ymin)
            for a, b in zip(workspace.normals, workspace.offsets, strict=True):
                # Outside the room across this edge: a·p >= b, i.e. (−a)·p <= −b.
                sdp.append(((-a @ P)[None], np.array([-b])))
                self.union_names.append(_wall_name(a, b))
                t = np.array([-a[1], a[0]])
                o = a * b  # a point on the edge line (a is a unit normal)
                quad = np.array([o - depth * t, o + depth * t,
                                 o + depth * t + depth * a, o - depth * t + depth * a])
                pad = np.concatenate([quad, np.repeat(quad[-1:], max(F - 4, 0), axis=0)])
                verts.append(pad)
                rel.append(P)
                frame.append(0)
                boxes.append(np.r_[quad[:, 0].min(), quad[:, 0].max(), quad[:, 1].min(), quad[:, 1].max()])
            F = max(F, 4)
            verts = [np.concatenate([v, np.repeat(v[-1:], F - v.shape[0], axis=0)]) for v in verts]
        self._union_sdp_obstacles = sdp

        self._union_sdp = PreparedUnionSDP(sdp, m.nz)
        self._union_rel = np.array(rel).reshape(len(rel), 2, m.nz)
        self._union_frame = np.array(frame, dtype=np.int64)
        self._union_bbox = np.array(boxes, dtype=float).reshape(len(boxes), 4)
        # Culling (ofdr.risk.culling): far known obstacles are left out and charged a tail.
        n_known = int(np.sum(self._union_frame == 0))
        self.cull_r = cull_radius(self.alpha) if culls(self.culling, n_known) else 0.0
        self.cull_tail = cull_tail(self.cull_r)
        self._subset_sdps: dict[frozenset[int], Any] = {}
        shared = self._shared_frame()  # sets _relcov_shared, which _relcov_rows reads
        self._union_problem = kernels.UnionProblem(
            rel=self._union_rel,
            vertices=np.ascontiguousarray(np.array(verts, dtype=float).reshape(len(verts), F, 2)),
            frame=np.array(frame, dtype=np.int64), ws_normals=self._ws_normals,
            ws_offsets=self._ws_offsets, pos0=self._pos[0], pos1=self._pos[1], alpha=self.alpha,
            n_between=self.between_steps, ws_tol=WORKSPACE_TOL, jitter=1e-12,
            bbox=self._union_bbox, cull_r=self.cull_r, tail=self.cull_tail, **shared,
            **self._relcov_rows(), **kernels.union_scratch(len(verts), m.nz, self.between_steps),
        )
        self._union_relcov_buf = np.zeros((64, self._union_problem.rep.shape[0], 2, 2))
        self._union_relcov_n = 0
        self._union_kernel = kernels.union_check_kernel

        self.certificates = CertificatePool(m.nz)

        sdp_ = self._union_sdp
        self._laws = None if sdp_._fallback else LawPool(sdp_.k, len(sdp_._kept))
        self._no_laws = LawPool(max(getattr(sdp_, "k", 1), 1), 1, capacity=0)  # (no laws: a placeholder)
        self._decide_out = np.zeros(2)
        if kernels.HAVE_NUMBA and sdp_.compiled and not sdp_._fallback:
            # Load (or compile) the compiled exact decision now, so that planning time does not
            # include it: one decision of a dummy belief, against pools of its own.
            nz = m.nz
            ipm.decide_belief(np.zeros(nz), np.eye(nz), self.alpha, np.zeros((1, nz + 1, nz + 1)),
                              np.zeros(2, np.int64), False, False, self._no_laws.pts, self._no_laws.mass,
                              np.zeros(2, np.int64), *sdp_.rows(), np.zeros(2))

    def _shared_frame(self) -> dict[str, Any]:
        """``UnionProblem.shared``: frame-0 obstacles that all see the robot's own position (the
        screen whitens their common relative position once). Their relative covariances are then
        one product per key for many obstacles (``_relcov_shared``); for a few, the per-obstacle
        product, which gives each of them the same numbers (the same rows of ``rel``)."""
        known = np.flatnonzero(self._union_frame == 0)
        same = bool(np.all(self._union_rel[known] == self._union_rel[known[:1]]))
        self._relcov_shared = known.size > CULL_MIN_OBSTACLES and same
        if known.size < 2 or not same:
            return {}
        return {"shared": True, "i0": int(known[0])}

    def _relcov_rows(self) -> dict[str, Any]:
        """``UnionProblem.urow``/``rep``: with ``_relcov_shared`` every frame-0 obstacle reads one
        row of the relative covariances (they are the same numbers: a map's thousands of pieces
        would otherwise keep thousands of copies per key), every other obstacle its own; else
        one row per obstacle. Rows in the order of their first obstacle."""
        urow: list[int] = []
        rep: list[int] = []
        shared_row = -1
        for i, f in enumerate(self._union_frame.tolist()):
            if self._relcov_shared and f == 0:
                if shared_row < 0:
                    shared_row = len(rep)
                    rep.append(i)
                urow.append(shared_row)
            else:
                urow.append(len(rep))
                rep.append(i)
        return {"urow": np.array(urow, dtype=np.int64), "rep": np.array(rep, dtype=np.int64)}

    def _relative_moments(self, mean: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean ``(n_obs, 2)`` and covariance ``(n_obs, 2, 2)`` of every union obstacle's relative
        position at one belief (frame-0 obstacles sharing the robot's position computed once)."""
        rel = self._union_rel
        up = self._union_problem
        if not self._relcov_shared:
            return rel @ mean, np.einsum("iaz,zy,iby->iab", rel, cov, rel)
        own = np.flatnonzero(self._union_frame != 0)
        r0 = rel[up.i0]
        pos = np.broadcast_to(r0 @ mean, (rel.shape[0], 2)).copy()
        rcov = np.broadcast_to(r0 @ cov @ r0.T, (rel.shape[0], 2, 2)).copy()
        if own.size:
            pos[own] = rel[own] @ mean
            rcov[own] = np.einsum("iaz,zy,iby->iab", rel[own], cov, rel[own])
        return pos, rcov

    def _relcov(self) -> np.ndarray:
        """Covariance of every obstacle's relative position at every key, (n_keys, n_rows, 2, 2):
        obstacle ``i``'s in row ``UnionProblem.urow[i]`` (:meth:`_relcov_rows`)."""
        n = self.faces.store.size
        have = self._union_relcov_n
        if have < n:
            buf = self._union_relcov_buf
            if n > buf.shape[0]:  # grown by doubling: rows are added every iteration for per-edge beliefs
                grown = np.zeros((max(2 * buf.shape[0], n),) + buf.shape[1:])
                grown[:have] = buf[:have]
                self._union_relcov_buf = buf = grown
            cov = self.faces.store.true_cov(np.arange(have, n))
            rel, up = self._union_rel, self._union_problem
            if self._relcov_shared:  # every frame-0 obstacle sees the robot's position: one product
                r0 = rel[up.i0]
                buf[have:n, up.urow[up.i0]] = r0 @ cov @ r0.T
                own = np.flatnonzero(self._union_frame != 0)
                if own.size:
                    buf[have:n, up.urow[own]] = np.einsum("iaz,kzy,iby->kiab", rel[own], cov, rel[own])
            else:
                buf[have:n] = np.einsum("iaz,kzy,iby->kiab", rel, cov, rel)
            self._union_relcov_n = n
        return self._union_relcov_buf[:n]

    def forget(self, mark: int) -> None:
        """Store rows ``mark`` and above were dropped or replaced: forget what was derived from them."""
        self.faces.truncate(mark)
        if self.bound == "union":
            self._union_relcov_n = min(self._union_relcov_n, mark)

    def _check_union(self, edges: EdgeBeliefs) -> EdgeCheck:
        means = np.ascontiguousarray(edges.means)
        keys = np.ascontiguousarray(edges.keys, dtype=np.int64)
        # Steps only: the between-step beliefs and any SDP wait until the planner asks about an
        # edge it may accept (resolve), which is a small share of the candidates.
        inside_ws, risk, sval, smeth, bval, bmeth = self._union_kernel(
            means, keys, self._relcov(), self._union_problem, False)
        step_ok = ~((smeth == kernels.M_SINGLE) | (smeth == kernels.M_INSIDE))
        bmeth[:] = kernels.M_PENDING
        open_ = inside_ws & step_ok.all(axis=1)
        return EdgeCheck(
            feasible=np.zeros_like(open_), risk=risk[:, :, : self.n_obs], step_ok=step_ok,
            segment_ok=np.ones(bmeth.shape[:2], bool), inside_workspace=inside_ws, undecided=open_,
            step_risk=sval, step_method=smeth, between_risk=bval, between_method=bmeth,
        )

    def resolve(self, edges: EdgeBeliefs, chk: EdgeCheck, n: int) -> bool:
        """Decide edge ``n`` of a checked batch exactly (the SDP for its undecided beliefs).

        Updates ``chk`` in place (``feasible``, ``undecided``, the step and between values and
        methods) and returns the edge's feasibility. A no-op for decided edges.
        """
        und = chk.undecided
        if und is None or not und[n]:
            return bool(chk.feasible[n])

        assert chk.step_method is not None and chk.step_risk is not None
        assert chk.between_method is not None and chk.between_risk is not None
        means, keys = edges.means[n], edges.keys[n]
        bm = chk.between_method[n]
        if self.between_steps > 0 and bm.shape[0] and bm[0, 0] == M_PENDING:
            out = self._union_kernel(np.ascontiguousarray(means[None]),
                                     np.ascontiguousarray(keys[None], dtype=np.int64),
                                     self._relcov(), self._union_problem, True)
            chk.between_risk[n], bm[:] = out[4][0], out[5][0]
            refused = (bm == M_SINGLE) | (bm == M_INSIDE)
            if refused.any():
                chk.segment_ok[n] = ~refused.any(axis=-1)
                und[n] = False
                return False
        open_steps = np.flatnonzero(chk.step_method[n] == M_UNDECIDED)
        open_between = np.argwhere(bm == M_UNDECIDED)
        ok = True
        if open_steps.size or open_between.size:
            ok = self._resolve_exactly(chk, n, means, keys, open_steps, open_between)
        und[n] = False
        chk.feasible[n] = ok
        return ok

    def _resolve_exactly(self, chk: EdgeCheck, n: int, means: np.ndarray, keys: np.ndarray,
                         open_steps: np.ndarray, open_between: np.ndarray) -> bool:
        """The beliefs of edge ``n`` that the screen left open: certificates, then SDPs."""
        assert chk.step_method is not None and chk.step_risk is not None
        assert chk.between_method is not None and chk.between_risk is not None
        failed = self.exact_decisions(means, keys, chk.step_risk[n], chk.step_method[n],
                                      chk.between_risk[n], chk.between_method[n])
        T1 = means.shape[0]
        if failed < 0:
            return True
        if failed < T1:
            chk.step_ok[n, failed] = False
        else:
            chk.segment_ok[n, failed - T1] = False
        return False

    def exact_decisions(self, means: np.ndarray, keys: np.ndarray | None, step_risk: np.ndarray,
                        step_method: np.ndarray, between_risk: np.ndarray,
                        between_method: np.ndarray, covs: np.ndarray | None = None) -> int:
        """Decide one edge's beliefs that the screen left open (``M_UNDECIDED``): certificates of
        earlier SDPs first, then a new SDP; steps in order, then the interpolated beliefs.

        Parameters
        ----------
        means : numpy.ndarray, shape (T1, nz)
        keys : numpy.ndarray of int, shape (T1,), or None
            The steps' store keys (None: ``covs`` given).
        step_risk, step_method : numpy.ndarray, shape (T1,)
            Updated in place for the decided steps.
        between_risk, between_method : numpy.ndarray, shape (T1 - 1, K)
            Updated in place likewise.
        covs : numpy.ndarray, shape (T1, nz, nz), optional
            The steps' true-state covariances, in place of the store's rows (the compiled loop
            passes those of edges whose beliefs are not in the store yet).

        Returns
        -------
        int
            -1 if every open belief is within α; else the first failing one: its step ``t``, or
            ``T1 + t`` for an interpolated belief after step ``t`` (the rest stay undecided).
        """

        store = self.faces.store
        sdp0 = getattr(self, "_union_sdp", None)
        fast = (self.cull_r == 0 and self.early and sdp0 is not None and sdp0.compiled
                and not sdp0._fallback)
        if fast:
            assert sdp0 is not None
            sdp_rows = sdp0.rows()
            law_pool = self._laws if self._laws is not None else self._no_laws

        def decide(mean: np.ndarray, cov: np.ndarray) -> tuple[bool, float, int]:
            # The screen left this belief open (its cheap bounds straddle alpha): first the
            # quadratics of earlier SDPs (valid certificates for any step), then a new SDP.
            if self.cull_r > 0:
                return decide_culled(mean, cov)
            laws, sdp = self._laws, self._union_sdp
            if fast:  # the same steps in compiled code (ofdr.risk.union.ipm.decide_belief)
                t0 = time.perf_counter()
                out = self._decide_out
                pool = self.certificates
                V, R, rb, RV, nrm2, starts = sdp_rows
                code = ipm.decide_belief(
                    np.ascontiguousarray(mean), np.ascontiguousarray(cov), self.alpha, pool.M, pool.state,
                    pool.capacity > 0, laws is not None, law_pool.pts, law_pool.mass, law_pool.state,
                    V, R, rb, RV, nrm2, starts, out)
                if code == ipm.BY_CERTIFICATE:
                    self.certified += 1
                    return True, float(out[0]), M_CERTIFICATE
                if code == ipm.BY_LAW:
                    self.refuted += 1
                    return False, float(out[0]), M_SINGLE
                self.sdp_solves += 1
                if code != ipm.SDP_NEEDED:
                    self.sdp_seconds += time.perf_counter() - t0
                    if code == ipm.SDP_CERTIFIED:
                        return True, float(out[0]), M_CERTIFICATE
                    return False, float(out[0]), M_SINGLE if code == ipm.SDP_REFUTED else M_CHEAP
                return clarabel(mean, cov, float(out[1]), t0)  # no proof: Clarabel decides
            b = self.certificates.bound(mean, cov)
            if b <= self.alpha:
                self.certified += 1
                return True, b, M_CERTIFICATE
            if laws is not None:
                # An earlier SDP's worst-case law, re-weighted for this step's moments: a lower
                # bound above alpha refuses the belief as the SDP would (ofdr.risk.lower).
                V = sdp.V
                lb = laws.bound(V.T @ mean, V.T @ cov @ V, self.alpha)
                if lb > self.alpha:
                    self.refuted += 1
                    return False, min(lb, 1.0), M_SINGLE
            self.sdp_solves += 1
            return clarabel(mean, cov, b, time.perf_counter())

        def clarabel(mean: np.ndarray, cov: np.ndarray, b: float, t0: float) -> tuple[bool, float, int]:
            # The SDP by Clarabel (counted by the caller); b: the certificate pool's bound.
            laws, sdp = self._laws, self._union_sdp
            # (stops once proved)
            sol = sdp.solve(mean, cov, self.alpha if self.early else None, try_compiled=False)
            self.sdp_seconds += time.perf_counter() - t0
            if laws is not None and sdp.last_law is not None:
                laws.add(*sdp.last_law)
            if sol.status == "Certified":  # an upper bound <= alpha (sol.M is a certificate)
                self.certificates.add(sol.M)
                return True, sol.value, M_CERTIFICATE
            if sol.status == "Refuted":  # a law with the step's moments: a lower bound > alpha
                self.certificates.add(sol.M)
                return False, sol.value, M_SINGLE
            if not sol.solved:
                return False, min(b, 1.0), M_CHEAP  # refused, conservatively
            self.certificates.add(certified_quadratic(sol, self._union_sdp_obstacles))
            return sol.value <= self.alpha, sol.value, M_SDP

        def decide_culled(mean: np.ndarray, cov: np.ndarray) -> tuple[bool, float, int]:
            # The obstacles near this belief (the screen's rule, ofdr.risk.culling) decide it, plus
            # the Chebyshev tail of the rest. A certificate of an SDP over a set S of obstacles
            # bounds the union of any subset of S, so it certifies beliefs whose near set is in S.
            pos, rcov = self._relative_moments(mean, cov)
            near = near_obstacles(self._union_bbox, self._union_frame, pos, rcov, self.cull_r)
            idx = tuple(int(i) for i in np.flatnonzero(near))
            tail = self.cull_tail if len(idx) < near.shape[0] else 0.0
            if not idx:
                return tail <= self.alpha, tail, M_SDP
            subsets = self._subset_sdps
            want = frozenset(idx)
            for have, (_, pool) in reversed(subsets.items()):
                if pool.size and want <= have:
                    b = pool.bound(mean, cov) + tail
                    if b <= self.alpha:
                        self.certified += 1
                        return True, b, M_CERTIFICATE
            entry = subsets.pop(want, None)
            if entry is None:
                if len(subsets) >= MAX_CULLED_SETS:  # bounded memory: forget the oldest
                    subsets.pop(next(iter(subsets)))
                entry = (PreparedUnionSDP([self._union_sdp_obstacles[i] for i in idx], self.model.nz),
                         CertificatePool(self.model.nz, capacity=8))
            subsets[want] = entry  # most recently used last
            t0 = time.perf_counter()
            sol = entry[0].solve(mean, cov)
            self.sdp_seconds += time.perf_counter() - t0
            self.sdp_solves += 1
            if not sol.solved:
                return False, 1.0, M_CHEAP  # refused, conservatively
            entry[1].add(certified_quadratic(sol, entry[0].obstacles))
            value = min(1.0, sol.value + tail)
            return value <= self.alpha, value, M_SDP

        if covs is None:
            assert keys is not None
            covs = store.true_cov(np.asarray(keys, dtype=np.intp))
        T1 = means.shape[0]
        for t in np.flatnonzero(step_method == M_UNDECIDED):
            f, v, meth = decide(means[t], covs[t])
            step_risk[t], step_method[t] = v, meth
            if not f:
                return int(t)
        K = self.between_steps
        for t, j in np.argwhere(between_method == M_UNDECIDED):
            s = (j + 1.0) / (K + 1.0)
            cov = (1 - s) * covs[t] + s * covs[t + 1]
            f, v, meth = decide((1 - s) * means[t] + s * means[t + 1], cov)
            between_risk[t, j], between_method[t, j] = v, meth
            if not f:
                return cast(int, T1 + int(t))
        return -1

    def resolve_all(self, edges: EdgeBeliefs, chk: EdgeCheck) -> bool:
        """Whether every edge of the batch is feasible (deciding undecided ones exactly, in order,
        and stopping at the first infeasible one)."""
        if chk.undecided is None:
            return bool(chk.feasible.all())
        if not (chk.feasible | chk.undecided).all():
            return False
        return all(self.resolve(edges, chk, i) for i in range(chk.feasible.shape[0]))

    def step_record(self, chk: EdgeCheck, row: int) -> tuple[np.ndarray, np.ndarray]:
        """Each step's risk as checked and its method index, to store with an accepted edge,
        shapes ``(T + 1,)``: under the union bound the decided value and its
        :data:`~ofdr.risk.kernels.UNION_METHODS` index; otherwise the obstacles' bounds summed in
        obstacle order (:func:`ofdr.risk.bounds.step_totals`, as the compiled check adds them) and
        method 0 (``"summed"``)."""
        if chk.step_risk is not None and chk.step_method is not None:
            return chk.step_risk[row], chk.step_method[row]
        total = bounds.step_totals(chk.risk[row])
        return total, np.zeros(total.shape, np.int8)

    def path_risk(self, means: np.ndarray, keys: np.ndarray) -> np.ndarray:
        """Every obstacle's bound at every belief of a path, as the edge check computes them
        (its kernels, its culling: a left-out obstacle gets the tail it was charged).

        The tree keeps only each step's total (:class:`ofdr.planning.tree.BeliefTree`); an
        exported path's per-obstacle bounds are re-derived here from its beliefs. For beliefs
        the compiled loop propagates per edge (nonlinear robots) the covariances are read back
        from the store, so the bounds can differ from the loop's in the last bits. Arguments and
        result as :meth:`point_risk` (which evaluates every obstacle, without the check's culling).
        """
        means = np.asarray(means, dtype=float)
        keys = np.asarray(keys, dtype=np.int64)
        out = np.zeros((means.shape[0], self.n_obs))
        if self.n_obs == 0:
            return out
        # A chunk of steps at a time, checked as one edge (each step's bounds are its own): the
        # check's work arrays grow with steps × faces of every obstacle.
        chunk = max(1, PATH_CHUNK_VALUES // (self.n_obs * max(self._F, 1)))
        for a in range(0, means.shape[0], chunk):
            b = min(a + chunk, means.shape[0])
            chk = self.check(EdgeBeliefs(means[None, a:b], keys[None, a:b]))
            out[a:b] = chk.risk[0]
        return out

    def root_check(self, mean: np.ndarray, key: int) -> tuple[np.ndarray, bool, float, int]:
        """Risk bound of every obstacle at one belief and whether the belief is feasible.

        Returns
        -------
        risk : numpy.ndarray, shape (n_obs,)
        feasible : bool
            Under the union bound: the union's worst-case probability is at most α (decided
            exactly); otherwise the allocation's test of the obstacles' bounds.
        value : float
            The step's risk as in :meth:`step_record`.
        method : int
            As in :meth:`step_record`.
        """
        if self.bound != "union":
            risk = self.point_risk(mean[None], np.array([key]))[0]
            return (risk, bool(bounds.step_ok(risk, self.allocation, self.alpha)),
                    float(bounds.step_totals(risk)), 0)
        edges = EdgeBeliefs(mean[None, None], np.array([[key]]))
        chk = self.check(edges)
        ok = self.resolve(edges, chk, 0)
        assert chk.step_risk is not None and chk.step_method is not None
        return (chk.risk[0, 0], bool(ok and chk.step_ok[0, 0]), float(chk.step_risk[0, 0]),
                int(chk.step_method[0, 0]))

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


def _wall_name(a: np.ndarray, b: float) -> str:
    """A readable name for the wall outside ``a·p <= b`` (e.g. ``wall y < -0.1``)."""
    for k, axis in enumerate("xy"):
        if abs(abs(a[k]) - 1.0) < 1e-9:
            return f"wall {axis} {'>' if a[k] > 0 else '<'} {b * a[k]:g}"
    return f"wall {a[0]:.2g}·x + {a[1]:.2g}·y > {b:g}"
