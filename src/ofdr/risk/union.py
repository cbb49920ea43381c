"""Exact distributionally robust risk of a union of polyhedral obstacles (DESIGN §9).

A step's random vector ``xi`` in ``R^n`` has mean ``mu`` and covariance ``Sigma``. Obstacles are
polyhedra ``O_i = {xi : R_i xi <= b_i}``; a wall is an obstacle with one face. This module computes

    U = sup_P P(xi in union_i O_i)   over all laws P with mean mu and covariance Sigma,

and cheap valid bounds on it:

* :func:`union_sdp` -- the exact value by a small SDP, solved with Clarabel directly.
  With ``Omega = E[[xi;1][xi;1]^T]``, ``U = min tr(M Omega)`` over symmetric ``M`` with ``M >= 0``
  and, for every obstacle ``i``, ``M - e e^T + sum_j tau_ij [[0, r_j/2], [r_j^T/2, -b_j]] >= 0``,
  ``tau_ij >= 0``: the quadratic ``q(xi) = [xi;1]^T M [xi;1]`` is ``>= 0`` everywhere and ``>= 1`` on
  every obstacle (exact by convex-QP duality because ``q`` is convex; the moment problem has no
  duality gap for a non-singular covariance).
* :func:`polytope_bound` / :func:`polygon_bounds_2d` -- the exact bound of one obstacle
  (Marshall--Olkin), ``1 / (1 + d^2)`` with ``d`` the Mahalanobis distance from the mean to it.
* :func:`cheap_union_bound` -- the summed bound, the "nearest-quadratic" bound and the slab test.
* :func:`decide_union` -- the cheapest test that decides ``U <= alpha``, the SDP only if needed.
* :func:`worst_case_law` / :func:`primal_lp_value` -- a discrete law with exactly the given moments
  that puts mass ``~U`` in the union (primal LP over discrete laws, column generation, HiGHS).
* :func:`union_screen_kernel` / :func:`fast_union_screen` -- the compiled 2-D screen of the planner's
  inner loop (numba when installed, plain Python otherwise).

Conventions shared by every function
-------------------------------------
``obstacles`` is a sequence of pairs ``(R, b)``, ``R`` of shape ``(F, n)`` and ``b`` of shape ``(F,)``
(a wall: ``F = 1``). The obstacle is the closed set ``{xi : R xi <= b}``. Rows of ``R`` with zero norm
are padding and are dropped; a zero row with ``b < 0`` makes the obstacle empty and it is ignored
(risk 0). An obstacle with no row left is the whole space (risk 1).

Reduction. The obstacles see ``xi`` only through the span of all their rows; every computation
works in an orthonormal basis ``V`` (``n x k``) of that span, whitened by the Cholesky factor ``L`` of
``V^T Sigma V``: ``z = L^{-1} (V^T xi - V^T mu)`` has mean 0 and covariance ``I_k``. ``Sigma`` may be
singular in directions no obstacle uses. If ``V^T Sigma V`` is singular (smallest eigenvalue below
``1e-12 * trace``) a jitter ``1e-12 * trace * I`` is added to it; results then hold for that
slightly inflated covariance (a change far below any tolerance used here). If the covariance is
zero on the whole span (a deterministic step) ``U`` is 0 when the mean is outside every obstacle.

If the mean lies in some obstacle (closed set) ``U = 1``, returned without solving.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from ofdr.errors import OfdrError
from ofdr.risk._jit import HAVE_NUMBA, njit

if TYPE_CHECKING:
    pass


__all__ = [
    "HAVE_NUMBA",
    "SOLVED_STATUSES",
    "CheapBound",
    "UnionDecision",
    "UnionSolution",
    "cheap_union_bound",
    "decide_union",
    "fast_union_screen",
    "polygon_bounds_2d",
    "polytope_bound",
    "primal_lp_value",
    "solver_status_name",
    "union_screen_kernel",
    "union_screen_python",
    "union_sdp",
    "whiten_polygons_2d",
    "worst_case_law",
]

ObstacleLike = tuple[np.ndarray, np.ndarray]

_JITTER = 1e-12  # relative jitter added to a singular projected covariance
_RANK_TOL = 1e-10  # relative singular-value cut for row spans
_FEAS_TOL = 1e-9  # feasibility slack for unit rows in whitened coordinates
_PERP_TOL = 1e-9  # |u_perp| below this: q1 does not vary along the obstacle's free directions
_LAW_MARGIN = 1e-7  # atoms inside an obstacle keep this whitened distance from its boundary
_INSIDE_EPS = 1e-6  # mass moved away from an inside mean by worst_case_law


# --------------------------------------------------------------------------------------------------
# results
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class UnionSolution:
    """Exact worst-case probability of the union, with its certificate.

    Attributes
    ----------
    value : float
        ``U = min tr(M Omega)``, the worst-case probability of the union (1.0 if the mean is
        inside an obstacle, 0.0 without obstacles or for a deterministic step outside them).
    M : ndarray, shape (n + 1, n + 1)
        The optimal quadratic in the **original** coordinates: ``q(xi) = [xi;1]^T M [xi;1]`` is
        ``>= 0`` everywhere, ``>= 1`` on every obstacle and ``E q = value``.
    tau : tuple of ndarray, shapes (F_i,)
        Multipliers of the faces of each obstacle in the caller's row order (0 for dropped rows),
        such that ``M - e e^T + sum_j tau_ij [[0, r_j/2], [r_j^T/2, -b_j]]`` is PSD.
    status : str
        The name of Clarabel's ``SolverStatus`` (``"Solved"``, ``"AlmostSolved"``, ...;
        :func:`solver_status_name`), or ``"inside"``, ``"empty"``, ``"deterministic"`` when no
        solve was needed, or ``"Certified"`` / ``"Refuted"`` (:meth:`PreparedUnionSDP.solve`).
    dim : int
        Dimension ``k`` of the reduced problem (the SDP matrices are ``(k + 1) x (k + 1)``).
    solve_time : float
        Clarabel's own solve time in seconds (0.0 without a solve).
    """

    value: float
    M: np.ndarray
    tau: tuple[np.ndarray, ...]
    status: str
    dim: int
    solve_time: float

    @property
    def solved(self) -> bool:
        """Whether Clarabel solved the SDP to the end (``value`` is then the exact ``U``)."""
        return self.status in SOLVED_STATUSES


#: Names (:func:`solver_status_name`) of the Clarabel statuses whose solution is the exact value.
SOLVED_STATUSES = ("Solved", "AlmostSolved")


@functools.cache
def _solver_status_names() -> dict[Any, str]:
    import clarabel

    S = clarabel.SolverStatus
    return {getattr(S, a): a for a in dir(S) if isinstance(getattr(S, a), S)}


def solver_status_name(status: Any) -> str:
    """The readable name of a ``clarabel.SolverStatus`` member (``"Solved"``, ``"MaxIterations"``,
    ...): the one conversion from Clarabel's enum to :attr:`UnionSolution.status`."""
    return _solver_status_names().get(status, str(status))


@dataclass(frozen=True)
class CheapBound:
    """Cheap valid bounds on the worst-case probability ``U`` of the union.

    Attributes
    ----------
    bound : float
        The nearest-quadratic bound (minimum over every obstacle as anchor ``q1``), capped at 1;
        ``U <= bound <= summed``. Equals ``U`` when ``exact``.
    exact : bool
        True when ``bound`` is the exact ``U``: the slab test held (every other obstacle lies where
        the anchor's Cantelli quadratic is ``>= 1``), there is at most one obstacle, or the mean is
        inside an obstacle.
    largest : float
        The largest single bound ``max_i r_i`` (a lower bound: ``U >= largest``).
    summed : float
        The summed bound ``sum_i r_i``.
    r : ndarray, shape (n_obstacles,)
        Per-obstacle Marshall--Olkin bounds in the caller's order (0 for empty obstacles).
    anchor : int
        Index of the obstacle whose quadratic gave ``bound`` (-1 without obstacles or inside).
    """

    bound: float
    exact: bool
    largest: float
    summed: float
    r: np.ndarray
    anchor: int


@dataclass(frozen=True)
class UnionDecision:
    """Whether a step's worst-case union probability is at most ``alpha``.

    Attributes
    ----------
    feasible : bool
        The decision ``U <= alpha``.
    value : float
        ``method == "sdp"`` or ``"slab"``: the exact ``U``; ``"inside"``: 1.0 (exact);
        ``"single"``: the largest single bound (a lower bound on ``U`` that exceeds ``alpha``);
        ``"summed"``: the summed bound, ``"cheap"``: the nearest-quadratic bound (upper bounds on
        ``U`` that are ``<= alpha``; if the SDP solve fails, ``"cheap"`` with ``feasible=False`` and
        the cheap bound, which is then ``> alpha``: the step is refused, conservatively).
    method : str
        One of ``"inside"``, ``"single"``, ``"summed"``, ``"slab"``, ``"cheap"``, ``"sdp"``: the test
        that decided, in the order they are tried.
    """

    feasible: bool
    value: float
    method: str


# --------------------------------------------------------------------------------------------------
# small linear algebra helpers
# --------------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=64)
def _svec_index(m: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column of each entry of Clarabel's svec: upper triangle, column by column (cached)."""
    rows = np.array([i for j in range(m) for i in range(j + 1)], dtype=np.int64)
    cols = np.array([j for j in range(m) for i in range(j + 1)], dtype=np.int64)
    rows.setflags(write=False)
    cols.setflags(write=False)
    return rows, cols


def _smat(v: np.ndarray, m: int) -> np.ndarray:
    """Symmetric ``(m, m)`` matrix of a Clarabel svec (off-diagonals scaled by sqrt 2)."""
    rows, cols = _svec_index(m)
    vals = np.where(rows == cols, v, v / np.sqrt(2.0))
    out = np.zeros((m, m))
    out[rows, cols] = vals
    out[cols, rows] = vals
    return out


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


# --------------------------------------------------------------------------------------------------
# single obstacle (Marshall--Olkin)
# --------------------------------------------------------------------------------------------------


def polytope_bound(mean: np.ndarray, cov: np.ndarray, R: np.ndarray, b: np.ndarray) -> float:
    """Exact worst-case probability of one polyhedron, ``1 / (1 + d^2)`` (Marshall--Olkin).

    Parameters
    ----------
    mean : ndarray, shape (n,)
    cov : ndarray, shape (n, n)
        Positive semidefinite; may be singular in directions the obstacle does not use.
    R : ndarray, shape (F, n)
    b : ndarray, shape (F,)
        The obstacle ``{xi : R xi <= b}`` (zero rows are padding).

    Returns
    -------
    float
        ``1 / (1 + d^2)``, ``d`` the Mahalanobis distance from ``mean`` to the obstacle, computed
        from the marginal of ``R xi`` (a small QP solved exactly by active-set enumeration); 1.0 if
        the mean is in the obstacle, 0.0 if the obstacle is empty.
    """
    red = _reduce(mean, cov, [(R, b)])
    if red.inside:
        return 1.0
    if red.deterministic or not red.polys:
        return 0.0
    return float(1.0 / (1.0 + red.polys[0].dist ** 2))


def _polygon_dist_whitened(q: np.ndarray, W: np.ndarray) -> np.ndarray:
    """Euclidean distance from points ``q`` (m, 2) to convex polygons ``W`` (m, F, 2); 0 inside."""
    A = W
    Bv = np.roll(W, -1, axis=1)
    E = Bv - A
    ll = np.einsum("mfk,mfk->mf", E, E)
    rel = q[:, None, :] - A
    t = np.where(ll > 0.0, np.einsum("mfk,mfk->mf", rel, E) / np.where(ll > 0.0, ll, 1.0), 0.0)
    t = np.clip(t, 0.0, 1.0)
    diff = rel - t[..., None] * E
    dist = np.sqrt(np.min(np.einsum("mfk,mfk->mf", diff, diff), axis=1))
    cross = E[..., 0] * rel[..., 1] - E[..., 1] * rel[..., 0]
    area2 = np.sum(A[..., 0] * Bv[..., 1] - Bv[..., 0] * A[..., 1], axis=1)
    inside = (area2 != 0.0) & ~(np.any(cross > 0.0, axis=1) & np.any(cross < 0.0, axis=1))
    return np.where(inside, 0.0, dist)


def whiten_polygons_2d(means: np.ndarray, covs: np.ndarray,
                       vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Whitened points and polygons for :func:`fast_union_screen`.

    Parameters
    ----------
    means : ndarray, shape (m, 2) or (2,)
        Mean of the relative position seen by each polygon (``p`` for a known obstacle, ``p - c``
        for an estimated one).
    covs : ndarray, shape (m, 2, 2) or (2, 2)
        Its covariance (positive definite).
    vertices : ndarray, shape (m, F, 2)
        Convex polygons in the same relative coordinates, either orientation, padded by repeating
        the last vertex.

    Returns
    -------
    q : ndarray, shape (m, 2)
        ``L^{-1} mean`` with ``L`` the lower Cholesky factor of the covariance.
    W : ndarray, shape (m, F, 2)
        ``L^{-1} vertex`` for every vertex.
    """
    vertices = np.asarray(vertices, dtype=float)
    m = vertices.shape[0]
    means = np.broadcast_to(np.asarray(means, dtype=float), (m, 2))
    covs = np.broadcast_to(np.asarray(covs, dtype=float), (m, 2, 2))
    L = np.linalg.cholesky(covs)
    q = np.linalg.solve(L, means[..., None])[..., 0]
    W = np.linalg.solve(L, np.swapaxes(vertices, 1, 2))
    return q, np.ascontiguousarray(np.swapaxes(W, 1, 2))


def polygon_bounds_2d(means: np.ndarray, covs: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Batched Marshall--Olkin bound of convex polygons in the plane.

    Parameters
    ----------
    means : ndarray, shape (m, 2) or (2,)
    covs : ndarray, shape (m, 2, 2) or (2, 2)
        Positive definite.
    vertices : ndarray, shape (m, F, 2)
        Convex polygons (either orientation), padded by repeating the last vertex.

    Returns
    -------
    ndarray, shape (m,)
        ``1 / (1 + d^2)``, ``d`` the Euclidean distance from the whitened mean to the whitened
        polygon (0 inside, closed polygons).
    """
    q, W = whiten_polygons_2d(means, covs, vertices)
    d = _polygon_dist_whitened(q, W)
    return 1.0 / (1.0 + d**2)


# --------------------------------------------------------------------------------------------------
# the exact SDP
# --------------------------------------------------------------------------------------------------


def _settings(tol: float) -> Any:
    import clarabel  # lazy: the solver (and scipy.sparse) load only when an SDP is solved

    s = clarabel.DefaultSettings()
    s.verbose = False
    s.tol_gap_abs = tol
    s.tol_gap_rel = tol
    s.tol_feas = tol
    s.tol_ktratio = 1e-7
    s.max_iter = 100
    s.presolve_enable = False
    s.chordal_decomposition_enable = False
    return s


@functools.lru_cache(maxsize=64)
def _sdp_structure(k: int, nf: tuple[int, ...]) -> tuple[
        np.ndarray, np.ndarray, tuple[int, int], np.ndarray, np.ndarray, tuple[np.ndarray, ...],
        tuple[np.ndarray, ...], np.ndarray, np.ndarray, int, int]:
    """The SDP's constant parts for a reduced dimension ``k`` and face counts ``nf``.

    Returns the CSC pattern of the constraint matrix (``indices``, ``indptr``, ``shape``), the
    permutation ``perm`` from the COO value order to CSC order, the template values, the COO
    slots where each obstacle's face normals and offsets go, ``b``, ``q`` and the cone sizes.
    """
    import scipy.sparse as sp

    m1 = k + 1
    N = m1 * (m1 + 1) // 2
    rows, cols = _svec_index(m1)
    diag_idx = np.flatnonzero(rows == cols)
    T = int(sum(nf))
    nvar = N + T
    off_last = k * (k + 1) // 2  # svec index of (0, k); (a, k) is off_last + a
    ii, jj, vv = [np.arange(N)], [np.arange(N)], [-np.ones(N)]  # block 0: s = svec(M) in PSD
    bvec = np.zeros(N * (1 + len(nf)) + T)
    g_slots, h_slots = [], []
    pos, t0 = N, N
    for i, F in enumerate(nf):
        r0 = N * (i + 1)
        ii.append(r0 + np.arange(N))
        jj.append(np.arange(N))
        vv.append(-np.ones(N))
        pos += N
        # -svec(G_j) on tau_ij: entries (a, k) -> g_a / sqrt 2 (svec scaling of g_a / 2), (k, k) -> -h
        a_rows = r0 + off_last + np.arange(k)
        ii.append(np.repeat(a_rows[None, :], F, axis=0).ravel())
        jj.append(np.repeat(t0 + np.arange(F), k))
        vv.append(np.zeros(F * k))
        g_slots.append(pos + np.arange(F * k))
        pos += F * k
        ii.append(np.full(F, r0 + N - 1))
        jj.append(t0 + np.arange(F))
        vv.append(np.zeros(F))
        h_slots.append(pos + np.arange(F))
        pos += F
        bvec[r0 + N - 1] = -1.0  # -svec(e e^T)
        t0 += F
    r0 = N * (1 + len(nf))
    ii.append(r0 + np.arange(T))
    jj.append(N + np.arange(T))
    vv.append(-np.ones(T))
    ii_a, jj_a, vv_a = np.concatenate(ii), np.concatenate(jj), np.concatenate(vv)
    shape = (bvec.size, nvar)
    order = sp.csc_matrix((np.arange(1, vv_a.size + 1, dtype=float), (ii_a, jj_a)), shape=shape)
    perm = order.data.astype(np.int64) - 1
    qvec = np.zeros(nvar)
    qvec[diag_idx] = 1.0  # tr(M Omega) with Omega = I
    return (order.indices.copy(), order.indptr.copy(), shape, perm, vv_a, tuple(g_slots),
            tuple(h_slots), bvec, qvec, N, T)


def _solve_reduced_sdp(red: _Reduced, tol: float
                       ) -> tuple[float, np.ndarray, list[np.ndarray], list[np.ndarray], Any]:
    """Solve the SDP in whitened coordinates (Omega = I). Returns (value, Mz, tau_z list, Z list, sol)."""
    import clarabel
    import scipy.sparse as sp

    k = red.k
    m1 = k + 1
    polys = red.polys
    nf = tuple(p.G.shape[0] for p in polys)
    indices, indptr, shape, perm, template, g_slots, h_slots, bvec, qvec, N, T = _sdp_structure(k, nf)
    vv = template.copy()
    for p, gs, hs in zip(polys, g_slots, h_slots, strict=True):
        vv[gs] = (-p.G / np.sqrt(2.0)).ravel()
        vv[hs] = p.h
    A = sp.csc_matrix((vv[perm], indices, indptr), shape=shape)
    P = sp.csc_matrix(shape[1:] * 2)
    cones = [clarabel.PSDTriangleConeT(m1) for _ in range(1 + len(polys))]
    if T:
        cones.append(clarabel.NonnegativeConeT(T))
    sol = clarabel.DefaultSolver(P, qvec, A, bvec, cones, _settings(tol)).solve()
    x = np.asarray(sol.x)
    z = np.asarray(sol.z)
    Mz = _smat(x[:N], m1)
    taus, t0 = [], N
    for F in nf:
        taus.append(x[t0:t0 + F].copy())
        t0 += F
    Zs = [_smat(z[N * i:N * (i + 1)], m1) for i in range(1 + len(polys))]
    return float(sol.obj_val), Mz, taus, Zs, sol


def _to_original(red: _Reduced, Mz: np.ndarray) -> np.ndarray:
    """Quadratic in the original coordinates: [z;1] = T [xi;1]  =>  M = T^T Mz T."""
    n, k = red.n, red.k
    T = np.zeros((k + 1, n + 1))
    Linv = np.linalg.inv(red.L)
    T[:k, :n] = Linv @ red.V.T
    T[:k, n] = -Linv @ red.ybar
    T[k, n] = 1.0
    M = T.T @ Mz @ T
    return cast(np.ndarray, 0.5 * (M + M.T))


def _trivial_solution(red: _Reduced, value: float, status: str) -> UnionSolution:
    n = red.n
    M = np.zeros((n + 1, n + 1))
    if value >= 1.0:
        M[n, n] = 1.0  # q = 1 everywhere
    tau = tuple(np.zeros(c) for c in red.row_counts)
    return UnionSolution(value=value, M=M, tau=tau, status=status, dim=red.k, solve_time=0.0)


def _union_sdp_reduced(red: _Reduced, tol: float) -> tuple[
        UnionSolution, tuple[np.ndarray, list[np.ndarray], list[np.ndarray]] | None]:
    if red.inside:
        return _trivial_solution(red, 1.0, "inside"), None
    if red.deterministic:
        return _trivial_solution(red, 0.0, "deterministic"), None
    if not red.polys:
        return _trivial_solution(red, 0.0, "empty"), None
    value, Mz, taus, Zs, sol = _solve_reduced_sdp(red, tol)
    tau_full = [np.zeros(c) for c in red.row_counts]
    for p, t in zip(red.polys, taus, strict=True):
        tau_full[p.index][p.rows] = t / p.scale
    out = UnionSolution(value=float(min(max(value, 0.0), 1.0)), M=_to_original(red, Mz), tau=tuple(tau_full),
                        status=solver_status_name(sol.status), dim=red.k, solve_time=float(sol.solve_time))
    return out, (Mz, taus, Zs)


def union_sdp(mean: np.ndarray, cov: np.ndarray, obstacles: Sequence[ObstacleLike], *,
              tol: float = 1e-9) -> UnionSolution:
    """Exact worst-case probability of the union of polyhedral obstacles (SDP, Clarabel).

    Parameters
    ----------
    mean : ndarray, shape (n,)
    cov : ndarray, shape (n, n)
        Positive semidefinite; may be singular in directions no obstacle uses (see the module
        notes for the jitter applied when it is singular on the obstacles' span).
    obstacles : sequence of (R, b)
        ``R`` shape (F_i, n), ``b`` shape (F_i,); obstacle ``{xi : R xi <= b}``.
    tol : float
        Clarabel's gap and feasibility tolerances (the value is accurate to about ``10 * tol``).

    Returns
    -------
    UnionSolution
        ``value`` is ``U``; ``M`` the certificate in the original coordinates (shape (n+1, n+1)).

    Notes
    -----
    The SDP is solved in the whitened reduced coordinates (``Omega = I``, unit face normals), with
    ``1 + n_obstacles`` PSD cones of size ``k + 1`` and one non-negative cone for the multipliers.
    """
    sol, _ = _union_sdp_reduced(_reduce(mean, cov, obstacles, geometry=False), tol)
    return sol


#: :meth:`PreparedUnionSDP.solve` with ``alpha``: the iterates decide once both objectives are
#: this far (relative) on one side of alpha and both residuals are below :data:`EARLY_RESIDUAL`.
EARLY_MARGIN = 0.002
EARLY_RESIDUAL = 1e-3


class PreparedUnionSDP:
    """:func:`union_sdp` for many steps against the same obstacles (the planner's exact decisions).

    What depends only on the obstacles is done once: validation, the basis ``V`` of the rows'
    span, the unit rows, the SDP's sparsity pattern, cones and settings (the constraint matrix's
    values are updated in place). :meth:`solve` then does what depends on the step: the
    whitening, the faces in whitened coordinates, one Clarabel solve and the certificate in the
    original coordinates — the same computation as :func:`union_sdp`, to rounding.

    Parameters
    ----------
    obstacles : sequence of (R, b)
        As for :func:`union_sdp`; validated here.
    dim : int
        Dimension ``n`` of the steps' random vector.
    tol : float
        As for :func:`union_sdp`.
    """

    def __init__(self, obstacles: Sequence[ObstacleLike], dim: int, tol: float = 1e-9) -> None:
        _, _, obs = _as_problem(np.zeros(dim), np.eye(dim), obstacles)
        self.n, self.tol = dim, tol
        self.obstacles = obs
        self.row_counts = tuple(len(b) for _, b in obs)
        kept = []
        for i, (R, b) in enumerate(obs):
            norms = np.linalg.norm(R, axis=1)
            zero = norms <= 1e-12 * max(float(norms.max(initial=0.0)), 1e-300)
            if np.any(zero & (b < 0.0)):
                continue
            rows = np.flatnonzero(~zero)
            kept.append((i, rows, R[rows], b[rows]))
        self._whole = any(len(rows) == 0 for _, rows, _, _ in kept)
        self._kept = [item for item in kept if len(item[1])]
        self._fallback = self._whole or not self._kept
        #: The last solve's worst-case law ``(points (m, k), masses (m,))`` (:meth:`_law`), or None.
        self.last_law: tuple[np.ndarray, np.ndarray] | None = None
        if self._fallback:  # degenerate obstacle sets: the general path handles them
            return
        allrows = np.vstack([Rk / np.linalg.norm(Rk, axis=1, keepdims=True) for _, _, Rk, _ in self._kept])
        _, sv, vt = np.linalg.svd(allrows, full_matrices=False)
        self.k = k = int(np.sum(sv > _RANK_TOL * sv[0]))
        self.V = vt[:k].T
        self._RV = [Rk @ self.V for _, _, Rk, _ in self._kept]
        self._nf = tuple(len(rows) for _, rows, _, _ in self._kept)
        self._A: Any = None
        self._solver: Any = None  # the last step's solver
        self._inside_rows: np.ndarray | None = None

    def _solver_parts(self) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...], tuple[np.ndarray, ...],
                                     np.ndarray, np.ndarray, int]:
        if self._A is None:
            import clarabel
            import scipy.sparse as sp

            (indices, indptr, shape, perm, template, g_slots, h_slots, bvec, qvec, N,
             T) = _sdp_structure(self.k, self._nf)
            self._A = sp.csc_matrix((template[perm], indices, indptr), shape=shape)
            self._P = sp.csc_matrix(shape[1:] * 2)
            self._cones = [clarabel.PSDTriangleConeT(self.k + 1) for _ in range(1 + len(self._nf))]
            if T:
                self._cones.append(clarabel.NonnegativeConeT(T))
            self._settings = _settings(self.tol)
            self._struct = (perm, template, g_slots, h_slots, bvec, qvec, N)
        return self._struct

    def solve(self, mean: np.ndarray, cov: np.ndarray, alpha: float | None = None) -> UnionSolution:
        """The exact worst-case probability of the union at one step (see :func:`union_sdp`).

        With ``alpha``, only the decision ``U <= alpha`` is wanted: the interior-point method
        stops once its iterates lie clearly on one side of ``alpha`` (:data:`EARLY_MARGIN`), and
        the decision is then proved from the iterate alone: status ``"Certified"`` — the iterate's
        quadratic shifted by its eigenvalue deficit (in whitened coordinates) is a certificate
        with ``tr(M Omega) = value <= alpha``; ``"Refuted"`` — the iterate's dual names point
        masses inside the obstacles whose re-scaled law has exactly the step's moments and mass
        ``value > alpha`` (:mod:`ofdr.risk.lower`). ``M`` is a valid certificate in both cases.
        If neither proof holds the solve continues to the end (the exact value, as without
        ``alpha``).
        """
        self.last_law = None
        if self._fallback:
            return union_sdp(mean, cov, self.obstacles, tol=self.tol)
        mean = np.asarray(mean, dtype=float)
        cov = np.asarray(cov, dtype=float)
        cov = 0.5 * (cov + cov.T)
        n, k, V = self.n, self.k, self.V
        if self._inside_rows is None:  # every kept row stacked (for _law)
            self._inside_rows = np.vstack([Rk for _, _, Rk, _ in self._kept])
            self._inside_b = np.concatenate([bk for _, _, _, bk in self._kept])
            self._inside_starts = np.cumsum((0,) + self._nf[:-1])
            self._RV_all = np.vstack(self._RV)
            self._row_obstacle = np.repeat(np.arange(len(self._nf)), self._nf)
            self._RV_nrm2 = np.einsum("fk,fk->f", self._RV_all, self._RV_all)
        for _, _, Rk, bk in self._kept:
            if np.all(Rk @ mean <= bk):
                return self._trivial(1.0, "inside")
        ybar = V.T @ mean
        cy = V.T @ cov @ V
        cy = 0.5 * (cy + cy.T)
        tr = float(np.trace(cy))
        if tr <= 1e-300 * max(1.0, float(np.trace(cov))) or tr <= 0.0:
            return self._trivial(0.0, "deterministic")
        if np.linalg.eigvalsh(cy)[0] < _JITTER * tr:
            cy = cy + _JITTER * tr * np.eye(k)
        L = np.linalg.cholesky(cy)
        perm, template, g_slots, h_slots, bvec, qvec, N = self._solver_parts()
        # Faces in whitened coordinates: unit rows G and offsets h (obstacle by obstacle, the
        # arithmetic of union_sdp, so that both give the same values to the last digit).
        vv = template.copy()
        Gs, hs_, scales = [], [], []
        for (_, _, Rk, bk), RV, gs, hs in zip(self._kept, self._RV, g_slots, h_slots, strict=True):
            Gt = RV @ L
            sc = np.linalg.norm(Gt, axis=1)
            G1, h1 = Gt / sc[:, None], (bk - Rk @ mean) / sc
            vv[gs] = (-G1 / np.sqrt(2.0)).ravel()
            vv[hs] = h1
            Gs.append(G1)
            hs_.append(h1)
            scales.append(sc)
        scale = np.concatenate(scales)
        self._A.data[:] = vv[perm]
        import clarabel

        # A new solver each step: Clarabel's update() would keep the first step's equilibration,
        # so values would differ from union_sdp's in the last digits (and M, not unique, by more).
        # Measured (issue 23, clarabel 0.11.1): update() saves ~0.14 ms of ~0.87 ms per SDP, but
        # values move by up to 1e-9, M by 3e-5 (relative), a status now and then (Solved vs
        # AlmostSolved), and the planner's trees with them.
        self._solver = clarabel.DefaultSolver(self._P, qvec, self._A, bvec, self._cones, self._settings)
        m1 = k + 1
        sol = None
        if alpha is not None:
            early, sol = self._early(alpha, N, ybar, cy, L, np.vstack(Gs), np.concatenate(hs_))
            if early is not None:
                return early
        if sol is None:
            if alpha is not None:  # stopped without a proof: solved again, from scratch, to the end
                self._solver = clarabel.DefaultSolver(self._P, qvec, self._A, bvec, self._cones,
                                                      self._settings)
            sol = self._solver.solve()
        x = np.asarray(sol.x)
        Mz = _smat(x[:N], m1)
        self.last_law = self._law(np.asarray(sol.z), N, ybar, L)
        tau_full = [np.zeros(c) for c in self.row_counts]
        t0 = N
        for (i, rows, _, _), F in zip(self._kept, self._nf, strict=True):
            tau_full[i][rows] = x[t0:t0 + F] / scale[t0 - N:t0 - N + F]
            t0 += F
        Tm = np.zeros((k + 1, n + 1))
        Linv = np.linalg.inv(L)
        Tm[:k, :n] = Linv @ V.T
        Tm[:k, n] = -Linv @ ybar
        Tm[k, n] = 1.0
        M = Tm.T @ Mz @ Tm
        return UnionSolution(value=float(min(max(float(sol.obj_val), 0.0), 1.0)), M=0.5 * (M + M.T),
                             tau=tuple(tau_full), status=solver_status_name(sol.status), dim=k,
                             solve_time=float(sol.solve_time))

    def _to_original(self, Mz: np.ndarray, ybar: np.ndarray, L: np.ndarray) -> np.ndarray:
        """The quadratic ``[z;1]^T Mz [z;1]`` with ``z = L^{-1}(V^T xi - ybar)`` as a matrix in ``xi``."""
        n, k = self.n, self.k
        Tm = np.zeros((k + 1, n + 1))
        Linv = np.linalg.inv(L)
        Tm[:k, :n] = Linv @ self.V.T
        Tm[:k, n] = -Linv @ ybar
        Tm[k, n] = 1.0
        M = Tm.T @ Mz @ Tm
        return cast(np.ndarray, 0.5 * (M + M.T))

    def _early(self, alpha: float, N: int, ybar: np.ndarray, cy: np.ndarray, L: np.ndarray,
               G: np.ndarray, h: np.ndarray) -> tuple[UnionSolution | None, Any]:
        """Solve until the iterates decide ``U <= alpha`` and prove the decision (see :meth:`solve`).

        Returns ``(decided, None)``; or ``(None, sol)`` when the solver ended by itself (``sol`` its
        solution); or ``(None, None)`` when neither proof holds (the caller solves again)."""
        from ofdr.risk.lower import law_bound

        lo, hi = alpha * (1.0 - EARLY_MARGIN), alpha * (1.0 + EARLY_MARGIN)

        def decided(info: Any) -> bool:
            if info.iterations < 2 or info.res_primal > EARLY_RESIDUAL or info.res_dual > EARLY_RESIDUAL:
                return False
            cp, cd = info.cost_primal, info.cost_dual
            return cast(bool, max(cp, cd) < lo or min(cp, cd) > hi)

        import clarabel

        solver = self._solver
        solver.set_termination_callback(decided)
        try:
            sol = solver.solve()
        finally:
            solver.unset_termination_callback()
        if sol.status != clarabel.SolverStatus.CallbackTerminated:
            return None, sol  # ended by itself (solved, or failed)
        k = self.k
        m1 = k + 1
        x = np.asarray(sol.x)
        Mz = _smat(x[:N], m1)
        tau = np.maximum(x[N:], 0.0)
        # Certificate: q(z) >= 0 and q >= 1 on every obstacle hold exactly after adding c I, c the
        # largest eigenvalue deficit of Mz and of Mz - e e^T + sum_j tau_j [[0, g_j/2], [g_j^T/2, -h_j]]
        # (whitened unit rows g_j, offsets h_j: the SDP's own data at this step).
        nk = len(self._kept)
        C = np.repeat(Mz[None], nk + 1, axis=0)
        g = np.zeros((nk, k))
        np.add.at(g, self._row_obstacle, tau[:, None] * G)
        th = np.zeros(nk)
        np.add.at(th, self._row_obstacle, tau * h)
        C[1:, :k, k] += 0.5 * g
        C[1:, k, :k] += 0.5 * g
        C[1:, k, k] -= 1.0 + th
        deficit = max(0.0, -float(np.linalg.eigvalsh(C)[:, 0].min()))
        Mc = Mz + (deficit * (1.0 + 1e-9) + 1e-15) * np.eye(m1)
        M = self._to_original(Mc, ybar, L)
        upper = float(np.trace(Mc))  # tr(Mc Omega_z) with Omega_z = I here (<= it with a jitter)
        self.last_law = pts, mass = self._law(np.asarray(sol.z), N, ybar, L)
        tau_full = tuple(np.zeros(c) for c in self.row_counts)
        if upper <= alpha:
            return UnionSolution(value=upper, M=M, tau=tau_full, status="Certified", dim=k,
                                 solve_time=float(sol.solve_time)), None
        lower = float(law_bound(pts[None], mass[None], 1, 0, ybar, cy, alpha))
        if lower > alpha:
            return UnionSolution(value=min(lower, 1.0), M=M, tau=tau_full, status="Refuted", dim=k,
                                 solve_time=float(sol.solve_time)), None
        self.last_law = None
        return None, None

    def _law(self, z: np.ndarray, N: int, ybar: np.ndarray, L: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The worst-case law read off the SDP's dual (:mod:`ofdr.risk.lower`): for each obstacle
        the barycentre of its mass, in ``y = V^T xi`` coordinates (moved inside the obstacle if the
        solver left it outside by its tolerance; dropped if that fails), and the mass."""
        k = self.k
        nk = len(self._kept)
        # Obstacle j's dual matrix Z_j is cone j + 1; in svec order its (k, k) entry is the last and
        # its (a, k) entries (a < k) are at off + a, scaled by sqrt 2.
        off = k * (k + 1) // 2
        zc = z[N:N * (nk + 1)].reshape(nk, N)
        mass = zc[:, N - 1].copy()
        use = mass > 1e-8  # smaller masses add nothing to a bound (and their barycentres are noise)
        mass[~use] = 0.0
        w = np.where(use, mass, 1.0)
        pts = ybar + ((zc[:, off:off + k] / np.sqrt(2.0)) / w[:, None]) @ L.T
        # Points the solver left outside by its tolerance: moved across each violated face, all
        # obstacles at once (a few rounds for faces that are not orthogonal), then checked.
        RVa, ba, rows_of = self._RV_all, self._inside_b, self._row_obstacle
        eps = 1e-12 * (1.0 + np.abs(ba))
        for _ in range(4):
            viol = np.einsum("fk,fk->f", RVa, pts[rows_of]) - ba
            bad = (viol > 0.0) & use[rows_of]
            if not bad.any():
                break
            step = np.where(bad, (viol + eps) / self._RV_nrm2, 0.0)
            delta = np.zeros_like(pts)
            np.add.at(delta, rows_of, -step[:, None] * RVa)
            pts += delta
        else:
            viol = np.einsum("fk,fk->f", RVa, pts[rows_of]) - ba
        outside = np.maximum.reduceat(viol, self._inside_starts) > 0.0
        mass[outside] = 0.0
        return pts, mass

    def _trivial(self, value: float, status: str) -> UnionSolution:
        M = np.zeros((self.n + 1, self.n + 1))
        if value >= 1.0:
            M[self.n, self.n] = 1.0
        return UnionSolution(value=value, M=M, tau=tuple(np.zeros(c) for c in self.row_counts),
                             status=status, dim=self.k, solve_time=0.0)


# --------------------------------------------------------------------------------------------------
# cheap bounds
# --------------------------------------------------------------------------------------------------


def _s_range(p: _Poly, u: np.ndarray) -> tuple[float, float]:
    """Range of ``s = u^T z`` over obstacle ``p`` (u a unit vector in z)."""
    up = p.B.T @ u
    if np.linalg.norm(u - p.B @ up) > _PERP_TOL:
        return -np.inf, np.inf
    s = p.vertices @ up
    smin, smax = float(s.min()), float(s.max())
    if len(p.rays):
        dr = p.rays @ up
        if np.any(dr < -1e-12):
            smin = -np.inf
        if np.any(dr > 1e-12):
            smax = np.inf
    return smin, smax


def _cheap_reduced(red: _Reduced) -> CheapBound:
    r = _risks(red)
    summed = float(r.sum())
    largest = float(r.max(initial=0.0))
    if red.inside:
        return CheapBound(bound=1.0, exact=True, largest=1.0, summed=summed, r=r, anchor=int(np.argmax(r)))
    polys = red.polys
    if len(polys) == 0:
        return CheapBound(bound=0.0, exact=True, largest=0.0, summed=0.0, r=r, anchor=-1)
    best, anchor, exact = np.inf, -1, False
    for j, pj in enumerate(polys):
        d = pj.dist
        u = pj.nearest / d
        c = -1.0 / d
        den = d + 1.0 / d
        total, all_hit = r[pj.index], True
        for i, pi in enumerate(polys):
            if i == j:
                continue
            smin, smax = _s_range(pi, u)
            if smin > c:
                m = ((smin - c) / den) ** 2
            elif smax < c:
                m = ((smax - c) / den) ** 2
            else:
                m = 0.0
            if m < 1.0:
                all_hit = False
                total += (1.0 - m) * r[pi.index]
        if total < best:
            best, anchor = total, pj.index
        if all_hit:
            exact = True
    bound = largest if exact else min(best, 1.0)
    return CheapBound(bound=float(bound), exact=exact, largest=largest, summed=summed, r=r, anchor=anchor)


def cheap_union_bound(mean: np.ndarray, cov: np.ndarray, obstacles: Sequence[ObstacleLike]) -> CheapBound:
    """Cheap valid bounds on the worst-case probability of the union (DESIGN §9).

    Parameters
    ----------
    mean : ndarray, shape (n,)
    cov : ndarray, shape (n, n)
    obstacles : sequence of (R, b)
        ``R`` shape (F_i, n), ``b`` shape (F_i,).

    Returns
    -------
    CheapBound
        ``largest <= U <= bound <= summed``.

    Notes
    -----
    Every obstacle is tried as the anchor ``q1`` (its Cantelli quadratic
    ``q1 = ((s + 1/d1) / (d1 + 1/d1))^2``, ``s = u^T z`` along the whitened direction ``u`` to its
    nearest point) and the smallest bound ``r1 + sum_{i != 1} (1 - m_i)_+ r_i`` is kept; this costs
    ``O(n_obstacles^2)`` dot products with the vertices, negligible next to the SDP.
    ``m_i = min over O_i of q1`` is exact: the range ``[s_min, s_max]`` of ``s`` over ``O_i`` comes
    from its vertices and extreme rays, and is the whole line when ``u`` has a component along a
    direction ``O_i`` does not constrain (e.g. an obstacle of another frame); the minimum of the
    parabola over that interval is then taken (0 if it contains ``-1/d1``).
    """
    return _cheap_reduced(_reduce(mean, cov, obstacles))


def decide_union(mean: np.ndarray, cov: np.ndarray, obstacles: Sequence[ObstacleLike], alpha: float, *,
                 tol: float = 1e-9) -> UnionDecision:
    """Decide ``U <= alpha`` with the cheapest sufficient test.

    Order: mean inside an obstacle -> largest single bound ``> alpha`` (infeasible) -> summed
    bound ``<= alpha`` (feasible) -> slab test (exact) -> nearest-quadratic bound ``<= alpha`` ->
    the SDP.

    Parameters
    ----------
    mean : ndarray, shape (n,)
    cov : ndarray, shape (n, n)
    obstacles : sequence of (R, b)
    alpha : float
        Risk budget of the step.
    tol : float
        Tolerance of the SDP if it runs.

    Returns
    -------
    UnionDecision
        See :class:`UnionDecision` for what ``value`` holds for each method.
    """
    red = _reduce(mean, cov, obstacles)
    if red.inside:
        return UnionDecision(feasible=bool(1.0 <= alpha), value=1.0, method="inside")
    cb = _cheap_reduced(red)
    if cb.largest > alpha:
        return UnionDecision(feasible=False, value=cb.largest, method="single")
    if cb.summed <= alpha:
        return UnionDecision(feasible=True, value=cb.summed, method="summed")
    if cb.exact:
        return UnionDecision(feasible=bool(cb.bound <= alpha), value=cb.bound, method="slab")
    if cb.bound <= alpha:
        return UnionDecision(feasible=True, value=cb.bound, method="cheap")
    sol, _ = _union_sdp_reduced(red, tol)
    if not sol.solved:
        return UnionDecision(feasible=False, value=cb.bound, method="cheap")
    return UnionDecision(feasible=bool(sol.value <= alpha), value=sol.value, method="sdp")


# --------------------------------------------------------------------------------------------------
# compiled 2-D screen
# --------------------------------------------------------------------------------------------------


def _obstacle_bounds(q: np.ndarray, W: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, float, bool]:
    """Per-obstacle part of the screen: Marshall--Olkin bound ``r``, whitened distance, unit
    direction to the nearest point, and whether the mean is inside any polygon."""
    n = q.shape[0]
    nf = W.shape[1]
    r = np.zeros(n)
    dist = np.zeros(n)
    ux = np.zeros(n)
    uy = np.zeros(n)
    any_inside = False
    summed = 0.0
    largest = 0.0
    for i in range(n):
        px = q[i, 0]
        py = q[i, 1]
        best = np.inf
        nx = 0.0
        ny = 0.0
        pos = False
        neg = False
        area2 = 0.0
        for v in range(nf):
            ax = W[i, v, 0]
            ay = W[i, v, 1]
            w = v + 1
            if w == nf:
                w = 0
            bx = W[i, w, 0]
            by = W[i, w, 1]
            ex = bx - ax
            ey = by - ay
            ll = ex * ex + ey * ey
            t = 0.0
            if ll > 0.0:
                t = ((px - ax) * ex + (py - ay) * ey) / ll
                if t < 0.0:
                    t = 0.0
                elif t > 1.0:
                    t = 1.0
            cx = ax + t * ex
            cy = ay + t * ey
            dd = (px - cx) * (px - cx) + (py - cy) * (py - cy)
            if dd < best:
                best = dd
                nx = cx
                ny = cy
            cr = ex * (py - ay) - ey * (px - ax)
            if cr > 0.0:
                pos = True
            elif cr < 0.0:
                neg = True
            area2 += ax * by - bx * ay
        inside = area2 != 0.0 and not (pos and neg)
        if inside or best <= 0.0:
            any_inside = True
            r[i] = 1.0
        else:
            d = np.sqrt(best)
            dist[i] = d
            ux[i] = (nx - px) / d
            uy[i] = (ny - py) / d
            r[i] = 1.0 / (1.0 + best)
        summed += r[i]
        if r[i] > largest:
            largest = r[i]
    return r, dist, ux, uy, summed, largest, any_inside


def _anchor_bound(q: np.ndarray, W: np.ndarray, frame: np.ndarray, r: np.ndarray, dist: np.ndarray,
                  ux: np.ndarray, uy: np.ndarray) -> tuple[float, bool]:
    """Nearest-quadratic part of the screen: every obstacle as anchor; ``(cheap, exact)``."""
    n = q.shape[0]
    nf = W.shape[1]
    cheap = np.inf
    exact = n <= 1
    for j in range(n):
        d = dist[j]
        c = -1.0 / d
        den = d + 1.0 / d
        total = r[j]
        all_hit = True
        for i in range(n):
            if i == j:
                continue
            m = 0.0
            if frame[i] == frame[j]:
                smin = np.inf
                smax = -np.inf
                for v in range(nf):
                    s = ux[j] * (W[i, v, 0] - q[j, 0]) + uy[j] * (W[i, v, 1] - q[j, 1])
                    if s < smin:
                        smin = s
                    if s > smax:
                        smax = s
                if smin > c:
                    m = ((smin - c) / den) ** 2
                elif smax < c:
                    m = ((smax - c) / den) ** 2
            if m < 1.0:
                all_hit = False
                total += (1.0 - m) * r[i]
        if total < cheap:
            cheap = total
        if all_hit:
            exact = True
    return cheap, exact


obstacle_bounds_kernel = njit(_obstacle_bounds)
anchor_bound_kernel = njit(_anchor_bound)


def union_screen_python(q: np.ndarray, W: np.ndarray, frame: np.ndarray, alpha: float
                        ) -> tuple[np.ndarray, float, float, bool, int]:
    """2-D union screen (plain Python; :func:`union_screen_kernel` is its compiled twin).

    Parameters
    ----------
    q : ndarray, float64, shape (n_obs, 2)
        Whitened mean of the relative position seen by each obstacle (see
        :func:`whiten_polygons_2d`).
    W : ndarray, float64, shape (n_obs, F, 2)
        Whitened convex polygons (either orientation), padded by repeating the last vertex.
    frame : ndarray, int64, shape (n_obs,)
        Obstacles with the same frame share one whitening and one ``q`` (e.g. every known obstacle
        frame 0, each estimated obstacle its own frame). ``m_i`` is computed only within a frame,
        otherwise ``m_i = 0`` (valid, since the anchor's quadratic then varies along directions the
        other obstacle does not constrain).
    alpha : float
        Risk budget.

    Returns
    -------
    r : ndarray, shape (n_obs,)
        Marshall--Olkin bound of each obstacle.
    summed : float
    cheap : float
        Nearest-quadratic bound, every obstacle tried as anchor, capped at 1 (1.0 if the mean is in
        an obstacle; equal to ``max r`` when ``exact``).
    exact : bool
        ``cheap`` is the exact union value (slab test, at most one obstacle, or inside).
    code : int
        1 feasible, 0 infeasible, -1 undecided (the SDP is needed). Order as in
        :func:`decide_union`.
    """
    r, dist, ux, uy, summed, largest, any_inside = obstacle_bounds_kernel(q, W)
    if any_inside:
        code = 1 if alpha >= 1.0 else 0
        return r, summed, 1.0, True, code
    cheap, exact = anchor_bound_kernel(q, W, frame, r, dist, ux, uy)
    if exact:
        cheap = largest
    elif cheap > 1.0:
        cheap = 1.0
    if largest > alpha:
        code = 0
    elif summed <= alpha or exact or cheap <= alpha:
        code = 1
    else:
        code = -1
    return r, summed, cheap, exact, code


union_screen_kernel = njit(union_screen_python)
"""Compiled :func:`union_screen_python` (numba ``njit(cache=True)``; the plain function without numba)."""


def fast_union_screen(q: np.ndarray, W: np.ndarray, frame: np.ndarray, alpha: float
                      ) -> tuple[np.ndarray, float, float, bool, int]:
    """:func:`union_screen_kernel` with its arguments converted to the dtypes it needs.

    Parameters and returns as :func:`union_screen_python`.
    """
    q = np.ascontiguousarray(q, dtype=np.float64)
    W = np.ascontiguousarray(W, dtype=np.float64)
    frame = np.ascontiguousarray(frame, dtype=np.int64)
    if q.ndim != 2 or q.shape[1] != 2 or W.ndim != 3 or W.shape[0] != q.shape[0] or W.shape[2] != 2:
        raise OfdrError(f"fast_union_screen: q must be (n, 2) and W (n, F, 2); got {q.shape}, {W.shape}")
    if frame.shape != (q.shape[0],):
        raise OfdrError(f"fast_union_screen: frame must have shape ({q.shape[0]},); got {frame.shape}")
    if W.shape[1] == 0:
        raise OfdrError("fast_union_screen: polygons need at least one vertex")
    r, summed, cheap, exact, code = union_screen_kernel(q, W, frame, float(alpha))
    return r, float(summed), float(cheap), bool(exact), int(code)


# --------------------------------------------------------------------------------------------------
# primal LP over discrete laws, worst-case law
# --------------------------------------------------------------------------------------------------


class _Region:
    """A polytope ``{z : G z <= h}`` (bounded) with its faces, to minimise any quadratic over it."""

    def __init__(self, G: np.ndarray, h: np.ndarray, max_subsets: int = 20000):
        self.G, self.h = G, h
        F, k = G.shape
        self.k = k
        self.ok = True
        self.faces: list[np.ndarray] = []
        if sum(math.comb(F, s) for s in range(k + 1)) > max_subsets:
            self.ok = False
            self.vertices = np.zeros((0, k))
            return
        verts, _ = _vertices_and_rays(G, h)
        self.vertices = verts
        if len(verts) == 0:
            self.ok = False
            return
        act = np.abs(verts @ G.T - h) <= 1e-9 * (1.0 + np.abs(h))  # (nv, F)
        for s in range(1, k):
            S = _combos(F, s)
            on_face = np.all(act[:, S], axis=2)  # (nv, nS)
            keep = np.any(on_face, axis=0)
            GS = G[S[keep]]
            if len(GS):
                rank_ok = np.linalg.svd(GS, compute_uv=False)[:, -1] > 1e-10
                self.faces.append(S[keep][rank_ok])

    def minimise(self, Q: np.ndarray, c: np.ndarray, c0: float, count: int = 4) -> np.ndarray:
        """Up to ``count`` candidate points of lowest ``z^T Q z + c^T z + c0`` (the first is global)."""
        k = self.k
        cands = [self.vertices]
        try:
            cands.append(np.linalg.solve(2.0 * Q, -c)[None, :])
        except np.linalg.LinAlgError:
            pass
        for S in self.faces:
            s = S.shape[1]
            GS = self.G[S]
            K = np.zeros((len(S), k + s, k + s))
            K[:, :k, :k] = 2.0 * Q
            K[:, :k, k:] = np.swapaxes(GS, 1, 2)
            K[:, k:, :k] = GS
            rhs = np.concatenate([np.broadcast_to(-c, (len(S), k)), self.h[S]], axis=1)
            try:
                sol = np.linalg.solve(K, rhs[..., None])[..., 0]
            except np.linalg.LinAlgError:
                sol = np.einsum("nij,nj->ni", np.linalg.pinv(K), rhs)
            cands.append(sol[:, :k])
        Z = np.vstack(cands)
        Z = Z[np.all(np.isfinite(Z), axis=1)]
        Z = Z[np.all(Z @ self.G.T <= self.h + _FEAS_TOL * (1.0 + np.abs(self.h)), axis=1)]
        if len(Z) == 0:
            return Z
        val = np.einsum("ni,ij,nj->n", Z, Q, Z) + Z @ c + c0
        order = np.argsort(val)[:count]
        return Z[order]


def _columns(Z: np.ndarray) -> np.ndarray:
    """Moment columns ``[1, z, z_a z_b (a <= b)]`` of atoms ``Z`` (K, k) -> (1 + k + k(k+1)/2, K)."""
    K, k = Z.shape
    a, b = np.triu_indices(k)
    return np.vstack([np.ones((1, K)), Z.T, (Z[:, a] * Z[:, b]).T])


def _in_union(red: _Reduced, Z: np.ndarray, margin: float) -> np.ndarray:
    inside = np.zeros(len(Z), dtype=bool)
    for p in red.polys:
        inside |= np.all(Z @ p.G.T <= p.h - margin, axis=1)
    return inside


def _project_into(p: _Poly, x: np.ndarray, margin: float) -> np.ndarray | None:
    """Nearest point to ``x`` in ``{z : G z <= h - margin}``, or None if that set is empty."""
    w = _min_norm_point(p.G, p.h - margin - p.G @ x)
    return None if w is None else x + w


def _sdp_atoms(red: _Reduced, Mz: np.ndarray, Zs: list[np.ndarray], box: float) -> np.ndarray:
    """Candidate atoms from the SDP's complementary slackness (whitened coordinates)."""
    k = red.k
    pts = []
    ws, xbars = [], []
    for p, Z in zip(red.polys, Zs[1:], strict=True):
        w = Z[k, k]
        if w > 1e-10:
            x = _project_into(p, Z[:k, k] / w, _LAW_MARGIN)
            if x is not None:
                pts.append(x)
                ws.append(w)
                xbars.append(x)
        lam, vec = np.linalg.eigh(Z)
        for j in range(k + 1):
            if lam[j] > 1e-9 and abs(vec[k, j]) > 1e-6:
                x = _project_into(p, vec[:k, j] / vec[k, j], _LAW_MARGIN)
                if x is not None:
                    pts.append(x)
    lam, vec = np.linalg.eigh(Zs[0])
    for j in range(k + 1):
        if lam[j] > 1e-9 and abs(vec[k, j]) > 1e-6:
            pts.append(vec[:k, j] / vec[k, j])
    # the remainder law: Omega minus the point masses at the obstacles' barycentres
    rest = np.eye(k + 1)
    for w, x in zip(ws, xbars, strict=True):
        e = np.append(x, 1.0)
        rest -= w * np.outer(e, e)
    w0 = rest[k, k]
    if w0 > 1e-10:
        m0 = rest[:k, k] / w0
        C0 = rest[:k, :k] / w0 - np.outer(m0, m0)
        lam, vec = np.linalg.eigh(0.5 * (C0 + C0.T))
        S = vec * np.sqrt(np.clip(lam, 0.0, None))
        for j in range(k):
            pts.append(m0 + np.sqrt(k) * S[:, j])
            pts.append(m0 - np.sqrt(k) * S[:, j])
    # touch points: minimisers of the convex q* over each obstacle (q* = 1 there when active)
    Q, c, c0 = Mz[:k, :k], 2.0 * Mz[:k, k], Mz[k, k]
    for p in red.polys:
        reg = _Region(np.vstack([p.G, np.eye(k), -np.eye(k)]),
                      np.concatenate([p.h - _LAW_MARGIN, np.full(2 * k, box)]))
        if reg.ok:
            pts.extend(reg.minimise(Q, c, c0, count=2))
    atoms = np.array(pts).reshape(-1, k)
    return cast(np.ndarray, atoms[np.all(np.isfinite(atoms), axis=1)
                                  & (np.abs(atoms).max(axis=1, initial=0.0) <= box)])


def _primal_lp(red: _Reduced, seed: np.ndarray | None, box: float, max_iter: int, tol: float
               ) -> tuple[float, np.ndarray, np.ndarray, int, bool]:
    """Column generation for max P(union) over discrete laws with moments (0, I) in whitened coords.

    Returns (value, atoms (K, k), weights (K,), iterations, converged).
    """
    k = red.k
    base = np.sqrt(k) * np.vstack([np.eye(k), -np.eye(k)])  # equal weights match (0, I) exactly
    rng = np.random.default_rng(0)
    cloud = rng.standard_normal((8 * k, k)) * 2.0
    pool = [base, cloud]
    if seed is not None and len(seed):
        pool.append(seed)
    Z = np.vstack(pool)
    a, b = np.triu_indices(k)
    rhs = np.concatenate([[1.0], np.zeros(k), (a == b).astype(float)])
    boxG, boxh = np.vstack([np.eye(k), -np.eye(k)]), np.full(2 * k, box)
    regions = [(_Region(boxG, boxh), 0.0)]
    for p in red.polys:
        regions.append((_Region(np.vstack([p.G, boxG]), np.concatenate([p.h - _LAW_MARGIN, boxh])), 1.0))
    regions = [(reg, t) for reg, t in regions if reg.ok]
    opts = dict(primal_feasibility_tolerance=1e-10, dual_feasibility_tolerance=1e-10)
    converged = False
    it = 0
    best: tuple[Any, np.ndarray] | None = None  # (result, atoms) of the last LP solved to optimality
    for it in range(1, max_iter + 1):  # noqa: B007
        val = _in_union(red, Z, 0.5 * _LAW_MARGIN).astype(float)
        from scipy.optimize import linprog  # lazy: slow to import

        res = linprog(-val, A_eq=_columns(Z), b_eq=rhs, bounds=(0.0, None), method="highs", options=opts)
        if res.status != 0:
            if best is None:
                raise RuntimeError(f"primal LP failed: {res.message}")
            break  # keep the last optimal LP (a valid law; its value a lower bound)
        best = (res, Z)
        lam = -np.asarray(res.eqlin.marginals)  # q(z) = lam . column(z)
        c0, c = lam[0], lam[1:1 + k]
        Q = np.zeros((k, k))
        Q[a, b] = lam[1 + k:]
        Q = 0.5 * (Q + Q.T)
        new: list[np.ndarray] = []
        for reg, target in regions:
            cand = reg.minimise(Q, c, c0, count=4)
            if len(cand) == 0:
                continue
            qv = np.einsum("ni,ij,nj->n", cand, Q, cand) + cand @ c + c0
            gain = np.maximum(target, _in_union(red, cand, 0.5 * _LAW_MARGIN).astype(float)) - qv
            new.append(cand[gain > tol])
        added = np.vstack(new) if new else np.zeros((0, k))
        if len(added) == 0:
            converged = True
            break
        Z = np.vstack([Z, added])
    # the first round either solves its LP to optimality or raises, so best is set (max_iter >= 1)
    assert best is not None
    res, Z = best
    w = np.clip(np.asarray(res.x), 0.0, None)
    keep = w > 1e-14
    return float(-res.fun), Z[keep], w[keep], it, converged


def _lp_setup(mean: np.ndarray, cov: np.ndarray, obstacles: Sequence[ObstacleLike], seed_with_sdp: bool,
              box: float, tol: float) -> tuple[_Reduced, np.ndarray | None]:
    red = _reduce(mean, cov, obstacles)
    seed = None
    if not (red.inside or red.deterministic or not red.polys) and seed_with_sdp:
        _, extra = _union_sdp_reduced(red, tol)
        assert extra is not None  # None only in the inside / deterministic / no-obstacle cases excluded above
        Mz, _, Zs = extra
        seed = _sdp_atoms(red, Mz, Zs, box)
    return red, seed


def primal_lp_value(mean: np.ndarray, cov: np.ndarray, obstacles: Sequence[ObstacleLike], *,
                    seed_with_sdp: bool = False, box: float = 1000.0, max_iter: int = 400,
                    tol: float = 1e-8) -> float:
    """Value of the primal LP over discrete laws with matched moments (a lower bound on ``U``).

    Maximises ``sum_k w_k [z_k in union]`` over weights ``w >= 0`` on atoms ``z_k`` (whitened reduced
    coordinates, ``|z|_inf <= box``) with ``sum w = 1``, ``sum w z = 0``, ``sum w z z^T = I``, by
    column generation with HiGHS: the LP's dual is a quadratic ``q``; each round adds the points of
    the box (and of each obstacle shrunk by 1e-7) where ``q`` is smallest, found exactly by
    enumerating the faces of each region (exact for the small dimensions of 2-D steps; for large
    ``k`` the enumeration is skipped and only the seeded atoms are used).

    Parameters
    ----------
    mean, cov, obstacles
        As :func:`union_sdp`.
    seed_with_sdp : bool
        Start from atoms read off the SDP's complementary slackness (default False: an independent
        check of the SDP from generic starting atoms).
    box : float
        Bound on the atoms' whitened coordinates.
    max_iter : int
        Rounds of column generation.
    tol : float
        Smallest reduced cost of an added column.

    Returns
    -------
    float
        The LP value; ``<= U`` (up to LP tolerances).
    """
    red, seed = _lp_setup(mean, cov, obstacles, seed_with_sdp, box, 1e-10)
    if red.inside:
        return 1.0
    if red.deterministic or not red.polys:
        return 0.0
    value, _, _, _, _ = _primal_lp(red, seed, box, max_iter, tol)
    return value


def worst_case_law(mean: np.ndarray, cov: np.ndarray, obstacles: Sequence[ObstacleLike], *,
                   box: float = 1000.0, max_iter: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """A discrete law with exactly the given moments that puts mass ``~U`` in the union.

    Atoms come from the SDP's complementary slackness (the obstacles' barycentres of the optimal
    dual moments, the minimisers of the optimal ``q`` over each obstacle, the zero set of ``q``),
    completed by column generation on the primal LP (:func:`primal_lp_value`). The LP's law is
    then corrected by the affine map that makes its mean and covariance exact (a move of about
    the LP tolerance; atoms inside obstacles keep a whitened margin of 1e-7 from the boundary so
    they stay inside), and lifted to ``R^n``: ``xi = mu + Sigma V L^{-T} z + e``, ``e`` a symmetric
    discrete law of the covariance left unexplained by the obstacles' span, independent of ``z``.

    Parameters
    ----------
    mean : ndarray, shape (n,)
    cov : ndarray, shape (n, n)
    obstacles : sequence of (R, b)
    box, max_iter
        As :func:`primal_lp_value`.

    Returns
    -------
    atoms : ndarray, shape (K, n)
    weights : ndarray, shape (K,)
        Non-negative, summing to 1; ``sum w atoms = mean`` and the covariance equals ``cov`` up to
        rounding (about 1e-12 relative; plus the jitter of a singular projected covariance).
    """
    red, seed = _lp_setup(mean, cov, obstacles, True, box, 1e-10)
    mean, cov = red.mean, red.cov
    n = red.n
    if red.inside or red.deterministic or not red.polys:
        # U = 1 (inside; a sup, not attained in general): mass 1 - eps at the mean, the covariance
        # carried by eps far away.  U = 0: any law with these moments.
        Zw = np.zeros((1, 0))
        weights = np.ones(1)
        k = 0
        eps = _INSIDE_EPS if red.inside else 1.0
    else:
        _, Zw, weights, _, _ = _primal_lp(red, seed, box, max_iter, 1e-9)
        weights = weights / weights.sum()
        k = red.k
        # exact moments in whitened coordinates
        m = weights @ Zw
        C = (Zw - m).T @ ((Zw - m) * weights[:, None])
        Lc = np.linalg.cholesky(0.5 * (C + C.T))
        Zw = np.linalg.solve(Lc, (Zw - m).T).T
        eps = 1.0
    if k:
        lift = cov @ red.V @ np.linalg.inv(red.L).T  # (n, k)
        X = mean + Zw @ lift.T
        resid = cov - lift @ lift.T
    else:
        X = np.broadcast_to(mean, (len(weights), n)).copy()
        resid = cov.copy()
    lam, vec = np.linalg.eigh(0.5 * (resid + resid.T))
    good = lam > 1e-14 * max(float(np.trace(cov)), 1e-300)
    S = vec[:, good] * np.sqrt(lam[good])
    rk = S.shape[1]
    if rk:
        shifts = np.sqrt(rk / eps) * np.hstack([S, -S]).T  # (2 rk, n): mean 0, covariance S S^T / eps
        X = (X[:, None, :] + shifts[None, :, :]).reshape(-1, n)
        weights = np.repeat(weights * eps / (2 * rk), 2 * rk)
        if eps < 1.0:
            X = np.vstack([mean[None, :], X])
            weights = np.concatenate([[1.0 - eps], weights])
    return X, weights


# --------------------------------------------------------------------------------------------------
# certificates: an SDP's quadratic bounds the union for every step
# --------------------------------------------------------------------------------------------------


def certified_quadratic(solution: UnionSolution, obstacles: Sequence[ObstacleLike]) -> np.ndarray:
    """The SDP's quadratic, shifted so that it is a valid certificate to rounding error.

    The constraints of the SDP (``q >= 0`` everywhere, ``q >= 1`` on every obstacle) do not involve
    the step's moments, so any feasible ``M`` bounds the union for **every** mean and covariance:
    ``U(mu, Sigma) <= tr(M Omega(mu, Sigma))``. A solver's ``M`` meets its constraints only to its
    tolerance; adding ``c I`` with ``c`` the largest eigenvalue deficit of the constraint matrices
    (with the solver's multipliers) makes them hold exactly, at a cost of ``c (tr Sigma + |mu|² + 1)``.

    Returns
    -------
    numpy.ndarray, shape (n + 1, n + 1)
    """
    M = 0.5 * (solution.M + solution.M.T)
    n1 = M.shape[0]
    # M itself and, per obstacle, M - e eᵀ + Σ_j τ_j [[0, r_j/2], [r_jᵀ/2, -b_j]]
    # = M - e eᵀ + [[0, g/2], [gᵀ/2, -τ·b]] with g = Rᵀτ: their smallest eigenvalues in one call.
    C = np.repeat(M[None], 1 + len(obstacles), axis=0)
    for i, ((R, b), tau) in enumerate(zip(obstacles, solution.tau, strict=True)):
        g = np.asarray(R, float).T @ tau
        C[i + 1, :-1, -1] += 0.5 * g
        C[i + 1, -1, :-1] += 0.5 * g
        C[i + 1, -1, -1] -= 1.0 + float(np.asarray(b, float) @ tau)
    deficit = max(0.0, -float(np.linalg.eigvalsh(C)[:, 0].min()))
    return cast(np.ndarray, M + (deficit * (1.0 + 1e-9) + 1e-15) * np.eye(n1))


@njit
def certificate_bound(M: np.ndarray, size: int, mean: np.ndarray, cov: np.ndarray) -> float:
    """``min_k tr(M_k Omega)`` over the first ``size`` quadratics ``M (cap, n + 1, n + 1)`` with
    ``Omega = E[[xi; 1][xi; 1]^T]`` of a step with ``mean (n,)`` and ``cov (n, n)``; ``inf`` if none.

    The one implementation of the pool's test for both planner loops (so that they agree to the bit).
    """
    n = mean.shape[0]
    best = math.inf
    for k in range(size):
        acc = M[k, n, n]
        for i in range(n):
            acc += (M[k, i, n] + M[k, n, i]) * mean[i]
            for j in range(n):
                acc += M[k, i, j] * (cov[i, j] + mean[i] * mean[j])
        if acc < best:
            best = acc
    return best


class CertificatePool:
    """Quadratics from earlier SDPs, each a valid upper bound on the union at any step.

    A planner's steps are close to each other, so the quadratic that was optimal for one step is
    nearly optimal for its neighbours: evaluating the pool (``tr(M Omega)`` for each ``M``) decides
    most steps that the cheap bounds leave open, without a new SDP.

    Parameters
    ----------
    dim : int
        Dimension ``n`` of the steps' random vector.
    capacity : int
        Quadratics kept (the oldest is replaced first); 0 keeps none (every open step is solved).

    Attributes
    ----------
    M : numpy.ndarray, shape (capacity, n + 1, n + 1)
    state : numpy.ndarray of int64, shape (2,)
        ``[size, next slot]``, an array so that the compiled planner loop sees additions at once.
    """

    def __init__(self, dim: int, capacity: int = 512) -> None:
        self.M = np.zeros((max(capacity, 1), dim + 1, dim + 1))
        self.capacity = capacity
        self.state = np.zeros(2, dtype=np.int64)

    @property
    def size(self) -> int:
        """Quadratics held."""
        return int(self.state[0])

    def add(self, M: np.ndarray) -> None:
        if self.capacity == 0:
            return
        nxt = int(self.state[1])
        self.M[nxt] = M
        self.state[1] = (nxt + 1) % self.capacity
        self.state[0] = min(self.size + 1, self.capacity)

    def bound(self, mean: np.ndarray, cov: np.ndarray) -> float:
        """The smallest ``tr(M Omega)`` over the pool (``inf`` when empty)."""
        return float(certificate_bound(self.M, self.size, np.ascontiguousarray(mean, dtype=float),
                                       np.ascontiguousarray(cov, dtype=float)))
