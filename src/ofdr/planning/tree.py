"""Storage of the belief tree: growable arrays, one row per node."""

from __future__ import annotations

import numpy as np

from ofdr.risk._jit import njit


@njit
def attach_child(first_child: np.ndarray, next_sibling: np.ndarray, last_child: np.ndarray, i: int,
                 parent: int) -> None:
    """Append node ``i`` to ``parent``'s children (the link arrays of :class:`BeliefTree`)."""
    next_sibling[i] = -1
    last = last_child[parent]
    if last < 0:
        first_child[parent] = i
    else:
        next_sibling[last] = i
    last_child[parent] = i


@njit
def detach_child(first_child: np.ndarray, next_sibling: np.ndarray, last_child: np.ndarray,
                 parent: np.ndarray, i: int) -> None:
    """Remove node ``i`` from the children of ``parent[i]``, keeping the others' order."""
    old = parent[i]
    prev = -1
    c = first_child[old]
    while c != i:
        prev = c
        c = next_sibling[c]
    nxt = next_sibling[i]
    if prev < 0:
        first_child[old] = nxt
    else:
        next_sibling[prev] = nxt
    if last_child[old] == i:
        last_child[old] = prev


class BeliefTree:
    """Nodes of the OFDR-RRT* tree.

    Row ``i`` holds node ``i``: the target it steers to, its parent, its depth (edges from the
    root), its edge's per-step true-state means (index 0 = the parent's terminal mean; for the
    root, the root mean repeated) and the keys of their covariances in the belief propagator's
    store, each step's risk as checked (``step_risk``: under the union bound the union's value as
    decided, with ``step_method`` its :data:`~ofdr.risk.kernels.UNION_METHODS` index; else the
    obstacles' bounds summed, method 0), the edge cost and the cost-to-come. Children are kept
    as lists (rewiring moves subtrees).

    Each obstacle's own bound is not kept (on a map that would be the tree's largest array, by
    far): :func:`ofdr.results.result.extract_path` re-derives them for the path it exports.

    Parameters
    ----------
    horizon : int
    nz : int
    """

    def __init__(self, horizon: int, nz: int, capacity: int = 1024) -> None:
        self.T, self.nz = horizon, nz
        self.n = 0
        self.target = np.zeros((capacity, 2))
        self.parent = np.full(capacity, -1, dtype=np.intp)
        self.depth = np.zeros(capacity, dtype=np.intp)
        self.means = np.zeros((capacity, horizon + 1, nz))
        self.keys = np.zeros((capacity, horizon + 1), dtype=np.intp)
        self.step_risk = np.zeros((capacity, horizon + 1))
        self.step_method = np.zeros((capacity, horizon + 1), dtype=np.int8)
        self.edge_cost = np.zeros(capacity)
        self.cost = np.zeros(capacity)
        self.in_goal = np.zeros(capacity, dtype=bool)
        self.first_child = np.full(capacity, -1, dtype=np.intp)
        self.next_sibling = np.full(capacity, -1, dtype=np.intp)
        self.last_child = np.full(capacity, -1, dtype=np.intp)
        self.max_depth = 0
        """An upper bound of every node's depth (exact unless rewiring made subtrees shallower)."""

    _ARRAYS = ("target", "parent", "depth", "means", "keys", "step_risk", "step_method",
               "edge_cost", "cost", "in_goal", "first_child", "next_sibling", "last_child")

    @property
    def capacity(self) -> int:
        """Rows allocated."""
        return int(self.target.shape[0])

    def reserve(self, rows: int) -> None:
        """Make room for ``rows`` nodes in total."""
        while self.capacity < rows:
            self._grow()

    def _grow(self) -> None:
        cap = self.target.shape[0]
        for name in self._ARRAYS:
            old = getattr(self, name)
            new = np.full((2 * cap,) + old.shape[1:], -1 if name in self._LINKS else 0, dtype=old.dtype)
            new[:cap] = old
            setattr(self, name, new)

    _LINKS = ("first_child", "next_sibling", "last_child")

    def add(
        self,
        parent: int,
        target: np.ndarray,
        means: np.ndarray,
        keys: np.ndarray,
        step_risk: np.ndarray,
        step_method: np.ndarray,
        edge_cost: float,
        in_goal: bool,
    ) -> int:
        """Append a node and return its id (``step_risk``/``step_method`` ``(T + 1,)``: as the
        checker's :meth:`~ofdr.risk.checker.RiskChecker.step_record`)."""
        if self.n == self.target.shape[0]:
            self._grow()
        i = self.n
        self.target[i] = target
        self.parent[i] = parent
        self.depth[i] = 0 if parent < 0 else self.depth[parent] + 1
        self.means[i] = means
        self.keys[i] = keys
        self.step_risk[i] = step_risk
        self.step_method[i] = step_method
        self.edge_cost[i] = edge_cost
        self.cost[i] = edge_cost + (self.cost[parent] if parent >= 0 else 0.0)
        self.in_goal[i] = in_goal
        if parent >= 0:
            self._attach(i, parent)
            self.max_depth = max(self.max_depth, int(self.depth[i]))
        self.n += 1
        return i

    def _attach(self, i: int, parent: int) -> None:
        attach_child(self.first_child, self.next_sibling, self.last_child, i, parent)

    def children(self, i: int) -> list[int]:
        """Children of node ``i`` in the order they were attached."""
        out = []
        c = int(self.first_child[i])
        while c >= 0:
            out.append(c)
            c = int(self.next_sibling[c])
        return out

    def ancestors(self, i: int) -> set[int]:
        """The node itself and every node on its path to the root."""
        out = set()
        while i >= 0:
            out.add(i)
            i = int(self.parent[i])
        return out

    def path_to(self, i: int) -> list[int]:
        """Node ids from the root to ``i``."""
        out = []
        while i >= 0:
            out.append(i)
            i = int(self.parent[i])
        return out[::-1]

    def reparent(self, i: int, new_parent: int) -> None:
        """Move node ``i`` (and so its subtree) under ``new_parent``; depths are the caller's."""
        detach_child(self.first_child, self.next_sibling, self.last_child, self.parent, i)
        self._attach(i, new_parent)
        self.parent[i] = new_parent
