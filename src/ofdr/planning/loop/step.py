"""One OFDR-RRT* iteration (:func:`_step`: sample, nearest, near, choose parent, insert, rewire)
and a chunk of them (:func:`run_iterations`), the entry the driver calls."""

from __future__ import annotations

import math

import numpy as np

from ofdr.belief.edge_kernels import rows_needed
from ofdr.planning.grid import (
    grid_add,
    grid_knearest,
    grid_nearest,
    grid_within,
)
from ofdr.planning.loop.checks import _feasible
from ofdr.planning.loop.edges import (
    _batch,
    _in_goal,
    _length,
    _node_coords,
    _propagate,
    _query_coords,
    _sample,
    _start_from_store,
)
from ofdr.planning.loop.rewire import _argsort_stable, _attach, _offer_best, _rewire, _write_edge
from ofdr.planning.loop.state import (
    C_ADDED,
    C_HIST,
    C_ITER,
    C_NEAREST_INF,
    C_STOP,
    DONE,
    M_BEST,
    M_MAXDEPTH,
    M_N,
    M_ROWS,
    NEED_ROOM,
    STOPPED,
    LoopProblem,
    LoopState,
    Scratch,
)
from ofdr.risk._jit import njit


@njit
def _step(rng: np.random.Generator, P: LoopProblem, S: LoopState, X: Scratch, iteration: int,
          near_buf: np.ndarray, dbuf: np.ndarray, anc: np.ndarray) -> None:
    """One iteration of Algorithm 1 (:meth:`Planner.step`).

    ``near_buf (cap,)`` int64 and ``dbuf (cap,)`` are scratch for the neighbour queries;
    ``anc (cap,)`` int64 marks the new node's ancestors with the iteration number.
    """
    T1 = P.T + 1
    S.counters[C_ITER] += 1
    p = _sample(rng, P)
    _query_coords(P, p[0], p[1], X.qm)
    nearest = grid_nearest(S.grid, X.qm, p[0], p[1])
    if P.max_step < math.inf:
        qx = S.means[nearest, T1 - 1, P.pos0]
        qy = S.means[nearest, T1 - 1, P.pos1]
        dist = math.hypot(p[0] - qx, p[1] - qy)
        if dist > P.max_step:
            f = P.max_step / dist
            p[0] = qx + (p[0] - qx) * f
            p[1] = qy + (p[1] - qy) * f
    _query_coords(P, p[0], p[1], X.qm)
    n = S.meta[M_N]
    if P.knearest:
        kk = max(1, math.ceil(math.e * 1.5 * math.log(max(n, 2))))
        n_near = grid_knearest(S.grid, X.qm, p[0], p[1], kk, near_buf, dbuf)
    else:
        r = math.inf if n < 2 else P.gamma * math.sqrt(math.log(n) / n)
        if P.mu_max < r:
            r = P.mu_max
        n_near = grid_within(S.grid, X.qm, p[0], p[1], r, near_buf)
    # Candidates: the near set and the nearest, sorted (numpy.union1d).
    has = False
    for a in range(n_near):
        if near_buf[a] == nearest:
            has = True
    n_cand = n_near if has else n_near + 1
    cand = np.empty(n_cand, np.int64)
    cand[:n_near] = near_buf[:n_near]
    if not has:
        cand[n_near] = nearest
    cand.sort()
    C = _batch(P, n_cand)
    costs = np.empty(n_cand)
    k_nearest = 0
    for a in range(n_cand):
        if cand[a] == nearest:
            k_nearest = a
    # The nearest first: if it is infeasible the sample is dropped and no other edge matters.
    k0 = S.keys[nearest, T1 - 1]
    _propagate(P, S, C, k_nearest, S.means[nearest, T1 - 1], k0, p[0], p[1])
    _start_from_store(P, S, C, k_nearest, k0)
    costs[k_nearest] = S.cost[nearest] + _length(P, C.means[k_nearest])
    if not _feasible(P, S, X, C, k_nearest):
        S.counters[C_NEAREST_INF] += 1
        return
    # A candidate whose cost-to-come alone exceeds the nearest's cost through it comes after the
    # nearest (a feasible edge) in cost order, so it is never looked at: its edge is not computed.
    bound = costs[k_nearest]
    for a in range(n_cand):
        if a == k_nearest:
            continue
        c = cand[a]
        if S.cost[c] > bound:
            costs[a] = math.inf
            continue
        k0 = S.keys[c, T1 - 1]
        _propagate(P, S, C, a, S.means[c, T1 - 1], k0, p[0], p[1])
        _start_from_store(P, S, C, a, k0)
        costs[a] = S.cost[c] + _length(P, C.means[a])
    b = k_nearest
    for a in _argsort_stable(costs, n_cand):
        if a == k_nearest:
            b = a
            break
        if _feasible(P, S, X, C, a):
            b = a
            break
    parent = cand[b]
    # Insert (BeliefTree.add).
    new = n
    S.target[new, 0] = p[0]
    S.target[new, 1] = p[1]
    S.parent[new] = parent
    S.depth[new] = S.depth[parent] + 1
    if S.depth[new] > S.meta[M_MAXDEPTH]:
        S.meta[M_MAXDEPTH] = S.depth[new]
    _write_edge(P, S, new, C, b, True)
    ec = costs[b] - S.cost[parent]
    S.edge_cost[new] = ec
    S.cost[new] = ec + S.cost[parent]
    z = C.means[b, T1 - 1]
    g = _in_goal(P, z)
    S.in_goal[new] = g
    S.first_child[new] = -1
    S.last_child[new] = -1
    _attach(S, new, parent)
    S.meta[M_N] = n + 1
    S.counters[C_ADDED] += 1
    _node_coords(P, z, X.cm)
    grid_add(S.grid, new, X.cm, z[P.pos0], z[P.pos1])
    if g:
        _offer_best(S, new)
    if P.rewire:
        q = new
        while q >= 0:  # mark the ancestors
            anc[q] = iteration
            q = S.parent[q]
        others = np.empty(n_near, np.int64)
        n_others = 0
        for a in range(n_near):
            if anc[near_buf[a]] != iteration:
                others[n_others] = near_buf[a]
                n_others += 1
        if n_others:
            _rewire(P, S, X, new, others, n_others)
    # Planner._record_best
    bnode = S.meta[M_BEST]
    if bnode >= 0:
        c = S.cost[bnode]
        h = S.counters[C_HIST]
        if h == 0 or c < S.hist_cost[h - 1]:
            S.hist_it[h] = iteration + 1
            S.hist_cost[h] = c
            S.counters[C_HIST] = h + 1


@njit
def run_iterations(rng: np.random.Generator, P: LoopProblem, S: LoopState, first_iteration: int, n_iter: int,
                   anc: np.ndarray) -> tuple[int, int]:
    """Run up to ``n_iter`` iterations; returns ``(done, why)`` with ``why`` one of ``DONE``,
    ``NEED_ROOM`` (the next iteration might run out of tree rows, covariance rows, grid cells or
    history rows; nothing of it was done) or ``STOPPED`` (a stop request during an SDP)."""
    T1, nz, n_obs = P.T + 1, P.nz, P.n_obs
    F = P.union_problem.vertices.shape[1]
    n_u = P.union_problem.vertices.shape[0]
    K = P.union_problem.n_between
    dim = P.metric.shape[1] if P.lqr_metric else 2
    X = Scratch(
        s=np.empty((T1, P.check.n_obs * P.check.n_faces)), kap=np.empty((T1, n_obs)),
        step_ok=np.empty(T1, np.bool_), segment_ok=np.empty(max(T1 - 1, 0), np.bool_),
        q=np.empty((n_u, 2)), W=np.empty((n_u, F, 2)), z=np.empty(nz), c=np.empty((n_u, 2, 2)),
        bval=np.zeros((max(T1 - 1, 0), K)), bmeth=np.zeros((max(T1 - 1, 0), K), np.int8),
        urisk=np.zeros((T1, n_u)), qm=np.empty(dim), cm=np.empty(dim), cov=np.empty((nz, nz)),
        covs=np.empty((T1, nz, nz)), prisk=np.zeros((T1, n_obs)),
    )
    cap = S.target.shape[0]
    near_buf = np.empty(cap, np.int64)
    dbuf = np.empty(cap)
    done = 0
    while done < n_iter:
        n = S.meta[M_N]
        need_keys = rows_needed(P.edges, P.T, S.meta[M_MAXDEPTH], S.meta[M_ROWS])
        if (n + 1 > cap or need_keys > S.n_keys or n + 1 > S.grid_limit
                or S.counters[C_HIST] + 1 > S.hist_it.shape[0] or n + 1 > S.grid.nxt.shape[0]):
            return done, NEED_ROOM
        _step(rng, P, S, X, first_iteration + done, near_buf, dbuf, anc)
        done += 1
        if S.counters[C_STOP]:
            return done, STOPPED
    return done, DONE
