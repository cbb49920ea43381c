"""Cheap valid bounds on the union: the single-obstacle (Marshall--Olkin) bound, the summed and
nearest-quadratic bounds, the slab test, and :func:`decide_union` (the cheapest test that
decides, the SDP only if needed)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ofdr.risk.union.reduction import ObstacleLike, _Poly, _reduce, _Reduced, _risks
from ofdr.risk.union.sdp import _union_sdp_reduced

_PERP_TOL = 1e-9  # |u_perp| below this: q1 does not vary along the obstacle's free directions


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
