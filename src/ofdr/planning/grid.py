"""Nearest / radius / k-nearest queries over a uniform grid of cells (the compiled loop's index).

Points live in *metric coordinates* (the planner's distance is Euclidean there: the LQR
cost-to-go metric, or plain position) and are filed into square cells by their 2-D *position*.
A metric distance is bounded below by ``scale`` times the position distance (for the LQR metric
``scale² = λ_min`` of the position block's Schur complement of ``P₀``: the cost-to-go of a
position offset, minimised over the other coordinates), so a query visits only the cells that
can hold an answer, in rings of growing distance, and tests the points in them exactly.

Points are added and moved in O(1) (doubly linked lists per cell). The cell size follows the
tree: the grid is rebuilt (O(n), compiled) when the number of points has grown fourfold since the
last build, so the total rebuild work is O(n) over a run and a cell holds about 2–8 points.
Points outside the grid's box go to a list that every query scans (there are none in a plan:
every node's mean is inside the workspace, which the box covers).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ofdr.risk._jit import njit

#: Target number of points per cell at a (re)build.
POINTS_PER_CELL = 2.0
#: The grid is rebuilt when the number of points exceeds this multiple of the count at the last build.
REBUILD_GROWTH = 4


class GridArrays(NamedTuple):
    """The index's arrays, as the compiled functions see them."""

    coords: np.ndarray
    """``(cap, dim)`` metric coordinates."""
    xy: np.ndarray
    """``(cap, 2)`` positions (which cell)."""
    head: np.ndarray
    """``(n_cells + 1,)`` first point of each cell's list (-1: empty); the last one is the outliers'."""
    nxt: np.ndarray
    """``(cap,)`` next point in the same cell's list (-1: last)."""
    prv: np.ndarray
    """``(cap,)`` previous point in the same cell's list (-1: first)."""
    cell: np.ndarray
    """``(cap,)`` the cell of each point."""
    fparams: np.ndarray
    """``[x0, y0, h, scale]``."""
    iparams: np.ndarray
    """``[nx, ny, n]``."""


@njit
def _cell_of(px: float, py: float, fparams: np.ndarray, iparams: np.ndarray) -> int:
    x0, y0, h = fparams[0], fparams[1], fparams[2]
    nx, ny = iparams[0], iparams[1]
    fx = (px - x0) / h
    fy = (py - y0) / h
    if not (fx >= 0.0 and fy >= 0.0 and fx < nx and fy < ny):  # also catches NaN
        return nx * ny  # type: ignore[no-any-return, unused-ignore]  # numpy indexing is Any
    return int(fy) * nx + int(fx)  # type: ignore[no-any-return, unused-ignore]  # numpy indexing is Any


@njit
def grid_insert(G: GridArrays, i: int, cm: np.ndarray, px: float, py: float) -> None:
    """File point ``i`` with metric coordinates ``cm (dim,)`` at position ``(px, py)``."""
    for d in range(cm.shape[0]):
        G.coords[i, d] = cm[d]
    G.xy[i, 0] = px
    G.xy[i, 1] = py
    c = _cell_of(px, py, G.fparams, G.iparams)
    G.cell[i] = c
    h = G.head[c]
    G.nxt[i] = h
    G.prv[i] = -1
    if h >= 0:
        G.prv[h] = i
    G.head[c] = i


@njit
def _unlink(G: GridArrays, i: int) -> None:
    c = G.cell[i]
    p, n = G.prv[i], G.nxt[i]
    if p >= 0:
        G.nxt[p] = n
    else:
        G.head[c] = n
    if n >= 0:
        G.prv[n] = p


@njit
def grid_add(G: GridArrays, i: int, cm: np.ndarray, px: float, py: float) -> None:
    """Add point ``i`` (ids ``0, 1, 2, ...`` in order)."""
    grid_insert(G, i, cm, px, py)
    G.iparams[2] = i + 1


@njit
def grid_move(G: GridArrays, i: int, cm: np.ndarray, px: float, py: float) -> None:
    """Give point ``i`` new coordinates."""
    _unlink(G, i)
    grid_insert(G, i, cm, px, py)


@njit
def _d2(G: GridArrays, i: int, qm: np.ndarray) -> float:
    acc = 0.0
    for d in range(qm.shape[0]):
        e = G.coords[i, d] - qm[d]
        acc += e * e
    return acc


@njit
def _query_cell(qx: float, qy: float, fparams: np.ndarray, iparams: np.ndarray) -> tuple[int, int, float]:
    """The query's cell indices (clamped into the grid) and its distance to that cell."""
    x0, y0, h = fparams[0], fparams[1], fparams[2]
    nx, ny = iparams[0], iparams[1]
    fx = (qx - x0) / h
    fy = (qy - y0) / h
    cx = min(max(int(math.floor(fx)), 0), nx - 1) if fx == fx else 0
    cy = min(max(int(math.floor(fy)), 0), ny - 1) if fy == fy else 0
    lox, loy = x0 + cx * h, y0 + cy * h
    dx = max(lox - qx, 0.0, qx - (lox + h))
    dy = max(loy - qy, 0.0, qy - (loy + h))
    return cx, cy, math.sqrt(dx * dx + dy * dy)


@njit
def grid_nearest(G: GridArrays, qm: np.ndarray, qx: float, qy: float) -> int:
    """Id of the point nearest to metric query ``qm`` (position ``(qx, qy)``); lowest id on ties
    (:func:`grid_knearest` with ``k = 1``); -1 when there are no points."""
    out = np.full(1, -1, np.int64)
    d = np.empty(1)
    grid_knearest(G, qm, qx, qy, 1, out, d)
    return out[0]  # type: ignore[no-any-return, unused-ignore]  # numpy indexing is Any


@njit
def grid_within(G: GridArrays, qm: np.ndarray, qx: float, qy: float, r: float, out: np.ndarray) -> int:
    """Ids of all points within metric distance ``r`` of ``qm``, sorted, into ``out``; returns
    their count."""
    n = G.iparams[2]
    nx, ny = G.iparams[0], G.iparams[1]
    x0, y0, h, scale = G.fparams[0], G.fparams[1], G.fparams[2], G.fparams[3]
    r2 = r * r
    k = 0
    if not (r < math.inf) or scale <= 0.0:
        for i in range(n):
            if _d2(G, i, qm) <= r2:
                out[k] = i
                k += 1
        return k
    i = G.head[nx * ny]
    while i >= 0:
        if _d2(G, i, qm) <= r2:
            out[k] = i
            k += 1
        i = G.nxt[i]
    rp = r / scale
    # Cell ranges clamped in floating point first: a huge rp must not overflow the int conversion.
    ix0 = int(math.floor(min(max((qx - rp - x0) / h, 0.0), nx - 1.0)))
    ix1 = int(math.floor(min(max((qx + rp - x0) / h, 0.0), nx - 1.0)))
    iy0 = int(math.floor(min(max((qy - rp - y0) / h, 0.0), ny - 1.0)))
    iy1 = int(math.floor(min(max((qy + rp - y0) / h, 0.0), ny - 1.0)))
    for iy in range(iy0, iy1 + 1):
        for ix in range(ix0, ix1 + 1):
            j = G.head[iy * nx + ix]
            while j >= 0:
                if _d2(G, j, qm) <= r2:
                    out[k] = j
                    k += 1
                j = G.nxt[j]
    out[:k].sort()
    return k


@njit
def _offer(kbest: np.ndarray, kd: np.ndarray, m: int, k: int, j: int, d: float) -> int:
    """Insert ``(d, j)`` into the sorted lists ``kd``/``kbest`` of length ``m`` (at most ``k``)."""
    if m == k and not (d < kd[m - 1] or (d == kd[m - 1] and j < kbest[m - 1])):
        return m
    pos = m if m < k else k - 1  # a full list drops its last entry
    while pos > 0 and (kd[pos - 1] > d or (kd[pos - 1] == d and kbest[pos - 1] > j)):
        kd[pos] = kd[pos - 1]
        kbest[pos] = kbest[pos - 1]
        pos -= 1
    kd[pos] = d
    kbest[pos] = j
    return m + 1 if m < k else m


@njit
def grid_knearest(G: GridArrays, qm: np.ndarray, qx: float, qy: float, k: int, out: np.ndarray,
                  dbuf: np.ndarray) -> int:
    """The ``k`` points nearest to ``qm`` (fewer if there are fewer), nearest first (lower id first
    on ties), into ``out``; returns their count. ``dbuf`` is scratch of length >= ``k``."""
    n = G.iparams[2]
    nx, ny = G.iparams[0], G.iparams[1]
    h, scale = G.fparams[2], G.fparams[3]
    if k <= 0:
        return 0
    m = 0
    if scale <= 0.0:
        for i in range(n):
            m = _offer(out, dbuf, m, k, i, _d2(G, i, qm))
        return m
    i = G.head[nx * ny]
    while i >= 0:
        m = _offer(out, dbuf, m, k, i, _d2(G, i, qm))
        i = G.nxt[i]
    cx, cy, off = _query_cell(qx, qy, G.fparams, G.iparams)
    for ring in range(max(nx, ny) + 1):
        lb = (ring - 1) * h - off
        if m == k and lb > 0.0 and scale * scale * lb * lb > dbuf[k - 1]:
            break
        for iy in range(max(cy - ring, 0), min(cy + ring, ny - 1) + 1):
            edge_row = iy == cy - ring or iy == cy + ring
            step = 1 if edge_row else 2 * ring
            ix = cx - ring
            while ix <= cx + ring:
                if 0 <= ix < nx:
                    j = G.head[iy * nx + ix]
                    while j >= 0:
                        m = _offer(out, dbuf, m, k, j, _d2(G, j, qm))
                        j = G.nxt[j]
                ix += step
    return m


@njit
def grid_refile(G: GridArrays) -> None:
    """File every point anew (after the cell size or the arrays changed)."""
    G.head[:] = -1
    for i in range(G.iparams[2]):
        grid_insert(G, i, G.coords[i].copy(), G.xy[i, 0], G.xy[i, 1])


class GridIndex:
    """The grid over a box, with capacity management and a rebuild rule (see the module doc).

    Parameters
    ----------
    dim : int
        Metric dimension.
    bounds : tuple of float
        ``(xmin, xmax, ymin, ymax)``: the box the cells cover (the workspace's bounding box).
    scale : float
        Lower bound of metric distance per unit of position distance (0: unknown, scan all).
    capacity : int
        Points allocated at first (grown by doubling).
    """

    def __init__(self, dim: int, bounds: tuple[float, float, float, float], scale: float,
                 capacity: int = 1024) -> None:
        xmin, xmax, ymin, ymax = (float(b) for b in bounds)
        pad = 1e-9 * max(xmax - xmin, ymax - ymin, 1.0)
        self._box = (xmin - pad, ymin - pad, xmax - xmin + 2 * pad, ymax - ymin + 2 * pad)
        self.dim, self.scale = dim, float(scale)
        self.n_built = 0
        self.rebuilds = 0
        self.arrays = GridArrays(
            coords=np.zeros((capacity, dim)), xy=np.zeros((capacity, 2)),
            head=np.full(1, -1, dtype=np.int64), nxt=np.full(capacity, -1, dtype=np.int64),
            prv=np.full(capacity, -1, dtype=np.int64), cell=np.zeros(capacity, dtype=np.int64),
            fparams=np.zeros(4), iparams=np.zeros(3, dtype=np.int64),
        )
        self._layout(1)

    @property
    def n(self) -> int:
        """Number of points."""
        return int(self.arrays.iparams[2])

    @property
    def capacity(self) -> int:
        return int(self.arrays.nxt.shape[0])

    def _layout(self, n: int) -> None:
        """Cell size for ``n`` points (about POINTS_PER_CELL per cell over the box), then refile."""
        x0, y0, w, hh = self._box
        h = math.sqrt(POINTS_PER_CELL * w * hh / max(n, 1))
        h = min(max(h, max(w, hh) / 2048.0), max(w, hh))  # at most 2048 cells a side
        nx, ny = max(1, math.ceil(w / h)), max(1, math.ceil(hh / h))
        G = self.arrays
        G.fparams[:] = (x0, y0, h, self.scale)
        G.iparams[0], G.iparams[1] = nx, ny
        self.arrays = G._replace(head=np.full(nx * ny + 1, -1, dtype=np.int64))
        grid_refile(self.arrays)
        self.n_built = max(n, 1)
        self.rebuilds += 1

    def needs_rebuild(self, n: int) -> bool:
        """Whether a tree of ``n`` points has outgrown the cells."""
        return n > REBUILD_GROWTH * self.n_built

    def prepare(self, n_next: int) -> None:
        """Room for point ``n_next - 1`` and cells sized for that many points."""
        if n_next > self.capacity:
            G = self.arrays
            cap = max(2 * self.capacity, n_next)

            def grow(a: np.ndarray, fill: float) -> np.ndarray:
                out = np.full((cap,) + a.shape[1:], fill, dtype=a.dtype)
                out[: a.shape[0]] = a
                return out

            self.arrays = G._replace(coords=grow(G.coords, 0.0), xy=grow(G.xy, 0.0),
                                     nxt=grow(G.nxt, -1), prv=grow(G.prv, -1), cell=grow(G.cell, 0))
        if self.needs_rebuild(n_next):
            self._layout(n_next)

    # Python-level conveniences (the compiled loop calls the functions directly).
    def add(self, i: int, coords: np.ndarray, xy: np.ndarray) -> None:
        self.prepare(i + 1)
        grid_add(self.arrays, i, np.asarray(coords, float), float(xy[0]), float(xy[1]))

    def move(self, i: int, coords: np.ndarray, xy: np.ndarray) -> None:
        grid_move(self.arrays, i, np.asarray(coords, float), float(xy[0]), float(xy[1]))

    def nearest(self, q: np.ndarray, qxy: np.ndarray) -> int:
        return int(grid_nearest(self.arrays, np.asarray(q, float), float(qxy[0]), float(qxy[1])))

    def within(self, q: np.ndarray, qxy: np.ndarray, r: float) -> np.ndarray:
        out = np.empty(max(self.n, 1), dtype=np.int64)
        k = grid_within(self.arrays, np.asarray(q, float), float(qxy[0]), float(qxy[1]), float(r), out)
        return out[:k].copy()

    def k_nearest(self, q: np.ndarray, qxy: np.ndarray, k: int) -> np.ndarray:
        out = np.empty(max(k, 1), dtype=np.int64)
        d = np.empty(max(k, 1))
        m = grid_knearest(self.arrays, np.asarray(q, float), float(qxy[0]), float(qxy[1]), int(k), out, d)
        return out[:m].copy()


def position_scale(P: np.ndarray, position_index: tuple[int, ...] | list[int]) -> float:
    """``sqrt(λ_min)`` of the Schur complement of ``P`` on the position coordinates: the least
    metric length ``sqrt(xᵀ P x)`` of a state offset per unit of position offset (0 if none)."""
    pos = list(position_index)
    rest = [i for i in range(P.shape[0]) if i not in pos]
    S = P[np.ix_(pos, pos)]
    if rest:
        S = S - P[np.ix_(pos, rest)] @ np.linalg.pinv(P[np.ix_(rest, rest)]) @ P[np.ix_(rest, pos)]
    lam = float(np.linalg.eigvalsh(0.5 * (S + S.T)).min())
    # A value at rounding level of P is no bound at all: scan everything instead of pruning wrongly.
    if not lam > 1e-12 * max(float(np.abs(P).max()), 1e-300):
        return 0.0
    # A little below the computed value: the bound must hold despite rounding.
    return math.sqrt(lam) * (1.0 - 1e-9)
