"""A step's problem validated, reduced to the span of the obstacles' rows and whitened
(:func:`_reduce`), with the small polyhedral geometry it needs (see :mod:`ofdr.risk.union`)."""

from __future__ import annotations

import functools
import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ofdr.errors import OfdrError

ObstacleLike = tuple[np.ndarray, np.ndarray]

_JITTER = 1e-12  # relative jitter added to a singular projected covariance
_RANK_TOL = 1e-10  # relative singular-value cut for row spans
_FEAS_TOL = 1e-9  # feasibility slack for unit rows in whitened coordinates


@functools.lru_cache(maxsize=256)
def _combos(n_items: int, size: int) -> np.ndarray:
    """All index subsets of a given size, shape (n_subsets, size) (cached, read-only)."""
    out = np.array(list(itertools.combinations(range(n_items), size)), dtype=np.int64).reshape(-1, size)
    out.setflags(write=False)
    return out


def _geometry_2d(G: np.ndarray, h: np.ndarray) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
    """Min-norm point, vertices and candidate extreme rays of ``{w in R^2 : G w <= h}`` (unit rows).

    The 2-D case of :func:`_min_norm_point` and :func:`_vertices_and_rays`, by Cramer's rule.
    """
    F = G.shape[0]
    tol = _FEAS_TOL * (1.0 + np.abs(h))
    S = _combos(F, 2)
    gi, gj = G[S[:, 0]], G[S[:, 1]]
    hi, hj = h[S[:, 0]], h[S[:, 1]]
    det = gi[:, 0] * gj[:, 1] - gi[:, 1] * gj[:, 0]
    ok = np.abs(det) > 1e-12
    det = np.where(ok, det, 1.0)
    verts = np.stack([(hi * gj[:, 1] - hj * gi[:, 1]) / det, (gi[:, 0] * hj - gj[:, 0] * hi) / det], axis=1)
    verts = verts[ok & np.all(verts @ G.T <= h + tol, axis=1)]
    perp = np.stack([-G[:, 1], G[:, 0]], axis=1)
    cand = np.vstack([perp, -perp])
    rays = cand[np.all(cand @ G.T <= 1e-12, axis=1)]
    if np.all(h >= 0.0):
        return np.zeros(2), verts, rays
    proj = G * h[:, None]
    proj = proj[np.all(proj @ G.T <= h + tol, axis=1)]
    pts = np.vstack([proj, verts])
    if len(pts) == 0:
        return None, verts, rays
    return pts[np.argmin(np.einsum("nk,nk->n", pts, pts))], verts, rays


def _min_norm_point(G: np.ndarray, h: np.ndarray) -> np.ndarray | None:
    """Minimum-norm point of ``{w : G w <= h}`` (unit rows), or None if the set is empty.

    Exact active-set enumeration: the minimiser is the projection of 0 onto the affine hull of a
    linearly independent subset of the active rows, and every such feasible projection is a
    feasible point. Cost grows like ``C(F, <= k)``; meant for obstacles of a few faces.
    """
    F, k = G.shape
    if F == 0 or np.all(h >= 0.0):
        return np.zeros(k)
    best, best_val = None, np.inf
    for size in range(1, min(k, F) + 1):
        S = _combos(F, size)
        GS = G[S]  # (nS, size, k)
        gram = GS @ np.swapaxes(GS, 1, 2)
        ok = np.linalg.eigvalsh(gram)[:, 0] > 1e-12
        if not np.any(ok):
            continue
        GS, gram, hS = GS[ok], gram[ok], h[S[ok]]
        lam = np.linalg.solve(gram, hS[..., None])[..., 0]
        pts = np.einsum("nsk,ns->nk", GS, lam)
        feas = np.all(pts @ G.T <= h + _FEAS_TOL * (1.0 + np.abs(h)), axis=1)
        if np.any(feas):
            nrm = np.einsum("nk,nk->n", pts, pts)
            nrm[~feas] = np.inf
            i = int(np.argmin(nrm))
            if nrm[i] < best_val:
                best, best_val = pts[i], nrm[i]
    return best


def _vertices_and_rays(G: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and candidate extreme rays of a pointed polyhedron ``{w : G w <= h}``.

    ``G`` (F, k) has rank k. Vertices: feasible solutions of k independent rows held with
    equality; rays: unit directions ``d`` with ``G d <= 0`` in the null space of k - 1 independent
    rows. The polyhedron is ``conv(vertices) + cone(rays)``.
    """
    F, k = G.shape
    tol = _FEAS_TOL * (1.0 + np.abs(h))
    S = _combos(F, k)
    GS = G[S]
    det_ok = np.abs(np.linalg.det(GS)) > 1e-12
    if np.any(det_ok):
        verts = np.linalg.solve(GS[det_ok], h[S[det_ok]][..., None])[..., 0]
        verts = verts[np.all(verts @ G.T <= h + tol, axis=1)]
    else:
        verts = np.zeros((0, k))
    if k == 1:
        cand = np.array([[1.0], [-1.0]])
    else:
        S = _combos(F, k - 1)
        _, sv, vt = np.linalg.svd(G[S])  # (nS, k-1, k) -> vt (nS, k, k)
        full = sv[:, -1] > 1e-12
        nullv = vt[full, -1, :]
        cand = np.vstack([nullv, -nullv])
    rays = cand[np.all(cand @ G.T <= 1e-12, axis=1)] if len(cand) else np.zeros((0, k))
    return verts, rays


@dataclass(frozen=True)
class _Poly:
    """One obstacle in the whitened reduced coordinates ``z`` (internal)."""

    index: int  # position in the caller's obstacle list
    rows: np.ndarray  # kept rows of the caller's R, shape (F,)
    G: np.ndarray  # unit rows in z, shape (F, k)
    h: np.ndarray  # offsets, shape (F,)
    scale: np.ndarray  # norm of each row before normalising (tau_orig = tau_z / scale)
    B: np.ndarray  # orthonormal basis of the row span, shape (k, k_i)
    vertices: np.ndarray  # in w = B^T z, shape (nv, k_i)
    rays: np.ndarray  # in w, shape (nr, k_i)
    dist: float  # Mahalanobis distance from the mean (z = 0)
    nearest: np.ndarray  # nearest point in z, shape (k,)


@dataclass(frozen=True)
class _Reduced:
    """A step reduced to the span of the obstacles' rows and whitened (internal)."""

    n: int
    k: int
    mean: np.ndarray
    cov: np.ndarray
    V: np.ndarray  # (n, k)
    ybar: np.ndarray  # (k,)
    L: np.ndarray  # (k, k) Cholesky factor of V^T cov V (+ jitter)
    polys: tuple[_Poly, ...]
    n_obstacles: int
    row_counts: tuple[int, ...]
    whole: tuple[int, ...]  # obstacles without any row (the whole space)
    inside: bool
    deterministic: bool
    jitter: float


def _well_formed(obstacles: Sequence[ObstacleLike], n: int) -> bool:
    """Whether every obstacle is already a pair of float arrays ``R (F, n)``, ``b (F,)``, all
    finite — what the checks of :func:`_as_problem` would pass unchanged (any other input takes
    them one by one, for their messages)."""
    f64 = np.dtype(float)
    for item in obstacles:
        if not (type(item) is tuple and len(item) == 2):
            return False
        R, b = item
        if not (isinstance(R, np.ndarray) and isinstance(b, np.ndarray) and R.dtype == f64
                and b.dtype == f64 and R.ndim == 2 and b.ndim == 1 and R.shape == (b.size, n)):
            return False
    if not obstacles:
        return True
    return bool(np.isfinite(np.concatenate([R.ravel() for R, _ in obstacles])).all()
                and np.isfinite(np.concatenate([b for _, b in obstacles])).all())


def _as_problem(mean: np.ndarray, cov: np.ndarray, obstacles: Sequence[ObstacleLike]
                ) -> tuple[np.ndarray, np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    mean = np.asarray(mean, dtype=float).reshape(-1)
    n = mean.size
    cov = np.asarray(cov, dtype=float)
    if cov.shape != (n, n):
        raise OfdrError(f"cov must have shape ({n}, {n}) to match mean; got {cov.shape}")
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
        raise OfdrError("mean and cov must be finite")
    cov = 0.5 * (cov + cov.T)
    if _well_formed(obstacles, n):  # (a map's thousands of pieces: one finiteness test for all)
        return mean, cov, list(obstacles)  # pairs of float arrays, checked
    obs = []
    for i, item in enumerate(obstacles):
        try:
            R, b = item
        except (TypeError, ValueError) as exc:
            raise OfdrError(f"obstacle {i} must be a pair (R, b)") from exc
        R = np.atleast_2d(np.asarray(R, dtype=float))
        b = np.asarray(b, dtype=float).reshape(-1)
        if R.shape != (b.size, n):
            raise OfdrError(f"obstacle {i}: R must have shape (F, {n}) and b shape (F,); "
                            f"got {R.shape}, {b.shape}")
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(b))):
            raise OfdrError(f"obstacle {i}: R and b must be finite")
        obs.append((R, b))
    return mean, cov, obs


def _reduce(mean: np.ndarray, cov: np.ndarray, obstacles: Sequence[ObstacleLike],
            geometry: bool = True) -> _Reduced:
    """Reduce and whiten; ``geometry=False`` skips vertices, rays and distances (SDP only)."""
    mean, cov, obs = _as_problem(mean, cov, obstacles)
    n = mean.size
    eig = np.linalg.eigvalsh(cov) if n else np.zeros(0)
    if n and eig[0] < -1e-9 * max(eig[-1], 1e-300):
        raise OfdrError("cov must be positive semidefinite")
    kept = []  # (index, rows, R, b)
    inside = False
    for i, (R, b) in enumerate(obs):
        norms = np.linalg.norm(R, axis=1)
        zero = norms <= 1e-12 * max(float(norms.max(initial=0.0)), 1e-300)
        if np.any(zero & (b < 0.0)):
            continue  # an unsatisfiable padding row: the obstacle is empty
        rows = np.flatnonzero(~zero)
        Rk, bk = R[rows], b[rows]
        if np.all(Rk @ mean <= bk):
            inside = True
        kept.append((i, rows, Rk, bk))
    counts = tuple(len(b) for _, b in obs)
    whole = tuple(i for i, rows, _, _ in kept if len(rows) == 0)  # no row left: the whole space
    kept = [item for item in kept if len(item[1])]
    base: dict[str, Any] = dict(n=n, mean=mean, cov=cov, n_obstacles=len(obs), row_counts=counts, whole=whole)
    if not kept:
        return _Reduced(k=0, V=np.zeros((n, 0)), ybar=np.zeros(0), L=np.zeros((0, 0)), polys=(),
                        inside=inside, deterministic=False, jitter=0.0, **base)
    allrows = np.vstack([Rk / np.linalg.norm(Rk, axis=1, keepdims=True) for _, _, Rk, _ in kept])
    _, sv, vt = np.linalg.svd(allrows, full_matrices=False)
    k = int(np.sum(sv > _RANK_TOL * sv[0]))
    V = vt[:k].T
    ybar = V.T @ mean
    cy = V.T @ cov @ V
    cy = 0.5 * (cy + cy.T)
    tr = float(np.trace(cy))
    if tr <= 1e-300 * max(1.0, float(np.trace(cov))) or tr <= 0.0:
        return _Reduced(k=k, V=V, ybar=ybar, L=np.zeros((k, k)), polys=(), inside=inside,
                        deterministic=not inside, jitter=0.0, **base)
    jitter = 0.0
    if np.linalg.eigvalsh(cy)[0] < _JITTER * tr:
        jitter = _JITTER * tr
        cy = cy + jitter * np.eye(k)
    L = np.linalg.cholesky(cy)
    polys = []
    for i, rows, Rk, bk in kept:
        Gt = (Rk @ V) @ L
        ht = bk - Rk @ mean
        scale = np.linalg.norm(Gt, axis=1)
        G, h = Gt / scale[:, None], ht / scale
        if not geometry:  # the SDP needs the faces only (no basis, vertices or distances)
            polys.append(_Poly(index=i, rows=rows, G=G, h=h, scale=scale, B=np.zeros((k, 0)),
                               vertices=np.zeros((0, 0)), rays=np.zeros((0, 0)), dist=np.nan,
                               nearest=np.full(k, np.nan)))
            continue
        _, s2, vt2 = np.linalg.svd(G, full_matrices=False)
        ki = int(np.sum(s2 > _RANK_TOL * s2[0]))
        B = vt2[:ki].T
        Gw = G @ B
        if ki == 2:
            w, verts, rays = _geometry_2d(Gw, h)
            if w is None:
                continue  # empty polyhedron
        else:
            w = _min_norm_point(Gw, h)
            if w is None:
                continue  # empty polyhedron
            verts, rays = _vertices_and_rays(Gw, h)
        dist = float(np.linalg.norm(w))
        if dist <= 0.0:
            inside = True
        polys.append(_Poly(index=i, rows=rows, G=G, h=h, scale=scale, B=B, vertices=verts, rays=rays,
                           dist=dist, nearest=B @ w))
    return _Reduced(k=k, V=V, ybar=ybar, L=L, polys=tuple(polys), inside=inside, deterministic=False,
                    jitter=jitter, **base)


def _risks(red: _Reduced) -> np.ndarray:
    r = np.zeros(red.n_obstacles)
    for p in red.polys:
        r[p.index] = 1.0 / (1.0 + p.dist**2)
    r[list(red.whole)] = 1.0
    return r
