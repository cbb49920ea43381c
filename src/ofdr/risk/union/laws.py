"""Worst-case laws: the primal LP over discrete laws with matched moments (column generation,
HiGHS; :func:`primal_lp_value`) and a law that attains ``~U`` (:func:`worst_case_law`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, cast

import numpy as np

from ofdr.risk.union.reduction import (
    _FEAS_TOL,
    ObstacleLike,
    _combos,
    _min_norm_point,
    _Poly,
    _reduce,
    _Reduced,
    _vertices_and_rays,
)
from ofdr.risk.union.sdp import _union_sdp_reduced

_LAW_MARGIN = 1e-7  # atoms inside an obstacle keep this whitened distance from its boundary
_INSIDE_EPS = 1e-6  # mass moved away from an inside mean by worst_case_law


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
