"""The compiled 2-D union screen of the planner's inner loop (numba when installed, plain Python
otherwise): :func:`union_screen_kernel`, :func:`fast_union_screen` and their kernels."""

from __future__ import annotations

import numpy as np

from ofdr.errors import OfdrError
from ofdr.risk._jit import njit, njit_inline


def _obstacle_bounds_n(q: np.ndarray, W: np.ndarray, n: int, r: np.ndarray, dist: np.ndarray,
                       ux: np.ndarray, uy: np.ndarray) -> tuple[float, float, bool]:
    """:func:`_obstacle_bounds` of the first ``n`` obstacles into ``r``, ``dist``, ``ux``, ``uy``
    (each at least ``n`` long; the screen's scratch, so that a belief allocates nothing);
    returns ``(summed, largest, any_inside)``."""
    nf = W.shape[1]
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
            dist[i] = 0.0
            ux[i] = 0.0
            uy[i] = 0.0
        else:
            d = np.sqrt(best)
            dist[i] = d
            ux[i] = (nx - px) / d
            uy[i] = (ny - py) / d
            r[i] = 1.0 / (1.0 + best)
        summed += r[i]
        if r[i] > largest:
            largest = r[i]
    return summed, largest, any_inside


def _anchor_bound_n(q: np.ndarray, W: np.ndarray, frame: np.ndarray, n: int, r: np.ndarray,
                    dist: np.ndarray, ux: np.ndarray, uy: np.ndarray) -> tuple[float, bool]:
    """:func:`_anchor_bound` of the first ``n`` obstacles."""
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


obstacle_bounds_n = njit_inline(_obstacle_bounds_n)
"""Compiled :func:`_obstacle_bounds_n`, inlined into its compiled callers (the planner's screen)."""
anchor_bound_n = njit_inline(_anchor_bound_n)
"""Compiled :func:`_anchor_bound_n`, inlined into its compiled callers."""


def _obstacle_bounds(q: np.ndarray, W: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, float, bool]:
    """Per-obstacle part of the screen: Marshall--Olkin bound ``r``, whitened distance, unit
    direction to the nearest point, and whether the mean is inside any polygon."""
    n = q.shape[0]
    r = np.zeros(n)
    dist = np.zeros(n)
    ux = np.zeros(n)
    uy = np.zeros(n)
    summed, largest, any_inside = obstacle_bounds_n(q, W, n, r, dist, ux, uy)
    return r, dist, ux, uy, summed, largest, any_inside


def _anchor_bound(q: np.ndarray, W: np.ndarray, frame: np.ndarray, r: np.ndarray, dist: np.ndarray,
                  ux: np.ndarray, uy: np.ndarray) -> tuple[float, bool]:
    """Nearest-quadratic part of the screen: every obstacle as anchor; ``(cheap, exact)``."""
    return anchor_bound_n(q, W, frame, q.shape[0], r, dist, ux, uy)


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
