"""Tree updates: a node's edge written, attached and detached, the best goal node offered, and the
rewire (a candidate reparented through the new node, its subtree re-propagated and re-checked)."""

from __future__ import annotations

import math

import numpy as np

from ofdr.belief.edge_kernels import per_edge
from ofdr.belief.nonlinear.linalg import copy_into
from ofdr.planning.grid import (
    grid_move,
)
from ofdr.planning.loop.checks import _feasible, _union_resolve, _union_screen
from ofdr.planning.loop.edges import (
    _batch,
    _in_goal,
    _length,
    _node_coords,
    _propagate,
    _start_from_edge,
    _start_from_store,
)
from ofdr.planning.loop.state import (
    C_ACCEPTED,
    C_CHECK,
    C_REJ_COST,
    C_REJ_INF,
    C_TRIED,
    COST_RTOL,
    M_BEST,
    M_MAXDEPTH,
    M_N,
    M_ROWS,
    EdgeBatch,
    LoopProblem,
    LoopState,
    Scratch,
)
from ofdr.planning.tree import attach_child, detach_child
from ofdr.risk._jit import njit, njit_leaf


@njit
def _offer_best(S: LoopState, node: int) -> None:
    """Make ``node`` (in the goal) the best if it is cheaper, or as cheap with a lower id."""
    c = S.cost[node]
    b = S.meta[M_BEST]
    if b < 0 or c < S.best_cost[0] or (c == S.best_cost[0] and node < b):
        S.meta[M_BEST] = node
        S.best_cost[0] = c


@njit
def _attach(S: LoopState, i: int, parent: int) -> None:
    """Append ``i`` to ``parent``'s children (:func:`ofdr.planning.tree.attach_child`)."""
    attach_child(S.first_child, S.next_sibling, S.last_child, i, parent)


@njit
def _detach(S: LoopState, i: int) -> None:
    """Remove ``i`` from its parent's children, keeping their order."""
    detach_child(S.first_child, S.next_sibling, S.last_child, S.parent, i)


@njit_leaf
def _write_edge(P: LoopProblem, S: LoopState, node: int, B: EdgeBatch, a: int, new: bool) -> None:
    """Store edge ``a`` of ``B`` as node ``node``'s (as :meth:`BeliefTree.add`); ``S.parent[node]``
    must be set.

    Per-edge beliefs: a node owns ``T`` rows of the store — taken from its end for a ``new``
    node, its own again when a rewire re-propagates it — and its keys are its parent's last row,
    then its own rows.
    """
    copy_into(B.means[a], S.means[node])
    for t in range(B.srisk.shape[1]):
        S.step_risk[node, t] = B.srisk[a, t]
        S.step_method[node, t] = B.smeth[a, t]
    if not per_edge(P.edges):
        for t in range(B.keys.shape[1]):
            S.keys[node, t] = B.keys[a, t]
        return
    T = P.T
    if new:
        base = S.meta[M_ROWS]
        S.meta[M_ROWS] = base + T
    else:
        base = S.keys[node, 1]
    S.keys[node, 0] = S.keys[S.parent[node], T]
    for t in range(T):
        S.keys[node, t + 1] = base + t
        copy_into(B.Pi[a, t + 1], S.Pi[base + t])
        copy_into(B.Sf[a, t + 1], S.Sf[base + t])
        copy_into(B.Lg[a, t + 1], S.Lg[base + t])


@njit
def _argsort_stable(x: np.ndarray, n: int) -> np.ndarray:
    """Stable argsort of ``x[:n]`` (ties keep their order, as numpy's stable sort)."""
    return np.argsort(x[:n], kind="mergesort")



@njit
def _try_reparent(P: LoopProblem, S: LoopState, X: Scratch, j: int, new: int, E: EdgeBatch, k: int,
                  ecost_j: float) -> bool:
    """:meth:`Planner._try_reparent`: re-propagate ``j``'s subtree under ``new`` (its first edge
    is edge ``k`` of batch ``E``); commit only if every node stays feasible and no cost rises."""
    T1 = P.T + 1
    # Subtree size, then breadth-first order with the same child order as the Python loop.
    m = 0
    stack = [j]
    while len(stack) > 0:
        q = stack.pop()
        m += 1
        c = S.first_child[q]
        while c >= 0:
            stack.append(c)
            c = S.next_sibling[c]
    ids = np.empty(m, np.int64)
    slot = np.empty(m, np.int64)
    lvl = np.empty(m + 1, np.int64)
    B = _batch(P, m)
    se = np.empty(m)
    sc = np.empty(m)
    ids[0] = j
    slot[0] = -1
    B.means[0] = E.means[k]
    B.keys[0] = E.keys[k]
    B.srisk[0] = E.srisk[k]
    B.smeth[0] = E.smeth[k]
    if per_edge(P.edges):
        B.Pi[0] = E.Pi[k]
        B.Sf[0] = E.Sf[k]
        B.Lg[0] = E.Lg[k]
        B.rel[0] = E.rel[k]
        B.fm[0] = E.fm[k]
        B.ifm[0] = E.ifm[k]
        B.ready[0] = True
    se[0] = ecost_j
    sc[0] = S.cost[new] + ecost_j
    n_lvl = 1
    lvl[0] = 0
    lvl[1] = 1
    end = 1
    while True:
        begin_level = end
        for a in range(lvl[n_lvl - 1], lvl[n_lvl]):
            c = S.first_child[ids[a]]
            while c >= 0:
                ids[end] = c
                slot[end] = a
                end += 1
                c = S.next_sibling[c]
        if end == begin_level:
            break
        for b in range(begin_level, end):
            a = slot[b]
            kid = ids[b]
            _propagate(P, S, B, b, B.means[a, T1 - 1], B.keys[a, T1 - 1], S.target[kid, 0],
                       S.target[kid, 1])
            _start_from_edge(P, B, b, B, a)
        # Feasibility of the whole level first (as the Python loop), then its costs.
        if P.union:
            for b in range(begin_level, end):  # the screen of every edge, then exact decisions
                S.counters[C_CHECK] += 1
                if not _union_screen(P, S, X, B, b):
                    S.counters[C_REJ_INF] += 1
                    return False
            for b in range(begin_level, end):
                if not _union_resolve(P, S, X, B, b):
                    S.counters[C_REJ_INF] += 1
                    return False
        else:
            for b in range(begin_level, end):
                if not _feasible(P, S, X, B, b):
                    S.counters[C_REJ_INF] += 1
                    return False
        rises = False
        for b in range(begin_level, end):
            se[b] = _length(P, B.means[b])
            sc[b] = sc[slot[b]] + se[b]
            old = S.cost[ids[b]]
            if sc[b] > old + COST_RTOL * max(1.0, abs(old)):
                rises = True
        if rises:
            S.counters[C_REJ_COST] += 1
            return False
        n_lvl += 1
        lvl[n_lvl] = end
    # Commit (Planner._commit_subtree): parents are written before their children.
    _detach(S, j)
    _attach(S, j, new)
    S.parent[j] = new
    for b in range(m):
        node = ids[b]
        _write_edge(P, S, node, B, b, False)
        S.edge_cost[node] = se[b]
        S.cost[node] = sc[b]
    depth = S.depth[new] + 1
    for L in range(n_lvl):
        for b in range(lvl[L], lvl[L + 1]):
            S.depth[ids[b]] = depth
        depth += 1
    if depth - 1 > S.meta[M_MAXDEPTH]:
        S.meta[M_MAXDEPTH] = depth - 1
    best_left = False
    for b in range(m):
        node = ids[b]
        z = S.means[node, T1 - 1]
        g = _in_goal(P, z)
        S.in_goal[node] = g
        _node_coords(P, z, X.cm)
        grid_move(S.grid, node, X.cm, z[P.pos0], z[P.pos1])
        if g:
            _offer_best(S, node)
        elif S.meta[M_BEST] == node:
            best_left = True
    if best_left:  # the best goal node was moved out of the goal region: search again
        S.meta[M_BEST] = -1
        for node in range(S.meta[M_N]):
            if S.in_goal[node]:
                _offer_best(S, node)
    elif S.meta[M_BEST] >= 0:
        S.best_cost[0] = S.cost[S.meta[M_BEST]]
    S.counters[C_ACCEPTED] += 1
    return True


@njit
def _rewire(P: LoopProblem, S: LoopState, X: Scratch, new: int, others: np.ndarray, n_others: int) -> None:
    """:meth:`Planner._rewire`: offer ``new`` as parent to ``others``, best gain first, checking
    an edge only when the cost would drop."""
    T1 = P.T + 1
    E = _batch(P, n_others)
    ecost = np.empty(n_others)
    new_cost = np.empty(n_others)
    neg_gain = np.empty(n_others)
    tol0 = np.empty(n_others)
    m0 = S.means[new, T1 - 1]
    k0 = S.keys[new, T1 - 1]
    for k in range(n_others):
        j = others[k]
        tol0[k] = COST_RTOL * max(1.0, abs(S.cost[j]))
        if not S.cost[j] - S.cost[new] > tol0[k]:
            # No edge (length >= 0) from new can lower cost[j] enough: never tried, not computed.
            ecost[k] = math.inf
            new_cost[k] = math.inf
            neg_gain[k] = math.inf
            continue
        _propagate(P, S, E, k, m0, k0, S.target[j, 0], S.target[j, 1])
        _start_from_store(P, S, E, k, k0)
        ecost[k] = _length(P, E.means[k])
        new_cost[k] = S.cost[new] + ecost[k]
        neg_gain[k] = -(S.cost[j] - new_cost[k])
    for k in _argsort_stable(neg_gain, n_others):
        if not -neg_gain[k] > tol0[k]:
            continue
        j = others[k]
        # Earlier rewires in this loop may have lowered cost[j] already.
        if not new_cost[k] < S.cost[j] - COST_RTOL * max(1.0, abs(S.cost[j])):
            continue
        if not _feasible(P, S, X, E, k):
            continue
        S.counters[C_TRIED] += 1
        _try_reparent(P, S, X, j, new, E, k, ecost[k])
