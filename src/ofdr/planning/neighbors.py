"""Nearest and near-node queries over points that are added and moved (KD-tree + buffer).

scipy's ``cKDTree`` is static, while the planner adds a node per iteration and rewiring moves
nodes. The index keeps a KD-tree over a snapshot and a small buffer of points added or moved
since; queries merge both (stale tree entries are filtered out), and the tree is rebuilt when the
buffer outgrows ``max(min_buffer, 4 sqrt(n))``. Queries cost ``O(log n + sqrt(n))`` amortised,
never a scan of all nodes once the tree is large.
"""

from __future__ import annotations

import numpy as np


class NeighborIndex:
    """Dynamic point set with nearest / radius / k-nearest queries (Euclidean, in given coordinates).

    Parameters
    ----------
    dim : int
        Coordinate dimension.
    min_buffer : int
        Buffer size below which the tree is not rebuilt.
    brute_max : int
        Up to this many points every query is a vectorised scan of all of them (faster than a
        KD-tree query's overhead for small sets); the KD-tree is built only beyond it.
    """

    def __init__(self, dim: int, min_buffer: int = 64, brute_max: int = 3000) -> None:
        self.dim = dim
        self.min_buffer = min_buffer
        self.brute_max = brute_max
        self.points = np.zeros((256, dim))
        self.n = 0
        self._tree = None  # scipy.spatial.cKDTree, imported when first needed
        self._tree_ids = np.zeros(0, dtype=np.intp)
        self._stale = np.zeros(256, dtype=bool)  # True: not (correctly) represented in the tree
        self._buf = np.zeros(256, dtype=np.intp)  # ids added or moved since the last rebuild
        self._nbuf = 0
        self.rebuilds = 0

    def _grow(self, need: int) -> None:
        cap = self.points.shape[0]
        if need <= cap:
            return
        new = max(2 * cap, need)
        pts = np.zeros((new, self.dim))
        pts[:cap] = self.points
        st = np.ones(new, dtype=bool)
        st[:cap] = self._stale
        self.points, self._stale = pts, st

    def add(self, i: int, x: np.ndarray) -> None:
        """Insert point ``i`` (ids must be ``0, 1, 2, ...`` in order) at coordinates ``x``."""
        assert i == self.n, "ids must be added in order"
        self._grow(i + 1)
        self.points[i] = x
        self.n = i + 1
        self._stale[i] = True
        self._push(i)
        self._maybe_rebuild()

    def _push(self, i: int) -> None:
        if self._nbuf == self._buf.shape[0]:
            self._buf = np.concatenate([self._buf, np.zeros_like(self._buf)])
        self._buf[self._nbuf] = i
        self._nbuf += 1

    def move(self, i: int, x: np.ndarray) -> None:
        """Change the coordinates of an existing point."""
        self.points[i] = x
        if not self._stale[i]:
            self._stale[i] = True
            self._push(i)
            self._maybe_rebuild()

    def _maybe_rebuild(self) -> None:
        if self.n > self.brute_max and self._nbuf > max(self.min_buffer, 4.0 * np.sqrt(self.n)):
            self.rebuild()

    def rebuild(self) -> None:
        """Rebuild the KD-tree over all current points and empty the buffer."""
        from scipy.spatial import cKDTree

        self._tree = cKDTree(self.points[: self.n])
        self._tree_ids = np.arange(self.n)
        self._stale[: self.n] = False
        self._nbuf = 0
        self.rebuilds += 1

    def _buffer_ids(self) -> np.ndarray:
        return self._buf[: self._nbuf]

    def nearest(self, q: np.ndarray) -> int:
        """Id of the point nearest to ``q`` (shape ``(dim,)``)."""
        if self.n <= self.brute_max:
            d = self.points[: self.n] - q
            return int(np.argmin(np.einsum("ij,ij->i", d, d)))
        best, best_d = -1, np.inf
        if self._nbuf:
            ids = self._buffer_ids()
            d = np.sum((self.points[ids] - q) ** 2, axis=1)
            j = int(np.argmin(d))
            best, best_d = int(ids[j]), float(d[j])
        if self._tree is not None:
            k, n_tree = 1, self._tree_ids.shape[0]
            while True:
                dist, idx = self._tree.query(q, k=k)
                dist, idx = np.atleast_1d(dist), np.atleast_1d(idx)
                fresh = ~self._stale[idx]
                if fresh.any():
                    j = int(np.argmax(fresh))
                    if dist[j] ** 2 < best_d:
                        best, best_d = int(idx[j]), float(dist[j] ** 2)
                    break
                if k >= n_tree:
                    break
                k = min(4 * k, n_tree)
        return best

    def within(self, q: np.ndarray, r: float) -> np.ndarray:
        """Ids of all points within distance ``r`` of ``q``, sorted."""
        if self.n <= self.brute_max:
            d = self.points[: self.n] - q
            return np.flatnonzero(np.einsum("ij,ij->i", d, d) <= r * r)
        parts = []
        if self._tree is not None:
            idx = np.asarray(self._tree.query_ball_point(q, r), dtype=np.intp)
            parts.append(idx[~self._stale[idx]])
        if self._nbuf:
            ids = self._buffer_ids()
            d = np.sum((self.points[ids] - q) ** 2, axis=1)
            parts.append(ids[d <= r * r])
        if not parts:
            return np.zeros(0, dtype=np.intp)
        return np.sort(np.concatenate(parts))

    def k_nearest(self, q: np.ndarray, k: int) -> np.ndarray:
        """Ids of the ``k`` nearest points (fewer if there are fewer), nearest first."""
        if self.n <= self.brute_max:
            d = self.points[: self.n] - q
            d2 = np.einsum("ij,ij->i", d, d)
            return np.argsort(d2, kind="stable")[:k]
        cand_ids, cand_d = [], []
        if self._tree is not None:
            n_tree = self._tree_ids.shape[0]
            kk = min(n_tree, k + self._nbuf)
            dist, idx = self._tree.query(q, k=kk)
            dist, idx = np.atleast_1d(dist), np.atleast_1d(idx)
            fresh = ~self._stale[idx]
            cand_ids.append(idx[fresh])
            cand_d.append(dist[fresh] ** 2)
        if self._nbuf:
            ids = self._buffer_ids()
            cand_ids.append(ids)
            cand_d.append(np.sum((self.points[ids] - q) ** 2, axis=1))
        if not cand_ids:
            return np.zeros(0, dtype=np.intp)
        ids = np.concatenate(cand_ids)
        d = np.concatenate(cand_d)
        order = np.argsort(d, kind="stable")[:k]
        return ids[order]
