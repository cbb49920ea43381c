"""The whole OFDR-RRT* iteration compiled (numba): sample, nearest, near, steer, check, cost,
choose parent, insert, rewire and subtree re-propagation over the tree's arrays.

The Python loop in :mod:`ofdr.planning.planner` is the reference (and the path without numba);
this one grows **the same tree** from the same seed (``tests/test_compiled_loop.py`` checks every
mode, bound, allocation and scenario). It is used for the linear belief model
(:class:`~ofdr.belief.linear.LinearPropagator`) with the ``length`` edge cost and the ``face`` or
``union`` bound; anything else runs the Python loop.

What differs is *how much* is computed, not what is decided:

* candidate parents are checked lazily, the nearest first (the algorithm drops the sample if it
  is infeasible), then in order of cost until the first feasible one;
* a rewire candidate is checked only if the cost would drop;
* neighbours come from a grid (:mod:`ofdr.planning.grid`), not a KD-tree.

The union bound's exact decisions (earlier SDPs' certificates, then an SDP) stay in Python: the
compiled code calls :meth:`ofdr.risk.checker.RiskChecker.exact_decisions` through numba's object
mode for the few beliefs that its screen leaves open.

The Python driver (:class:`CompiledLoop`) runs the compiled iterations in chunks and, between
them, grows what a chunk may need (tree rows, covariance rows, grid cells), checks the time
budget and reports progress; a chunk stops *before* an iteration that could run out of room,
so growing never changes the result. Ctrl-C is seen between chunks (a chunk lasts a few tens of
milliseconds); during an SDP it stops the run after the current iteration, whose undecided
beliefs are then counted as infeasible (the tree stays valid: every edge in it was decided).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from ofdr.belief.linear import affine_means
from ofdr.planning.grid import (
    GridArrays,
    GridIndex,
    grid_add,
    grid_knearest,
    grid_move,
    grid_nearest,
    grid_within,
    position_scale,
)
from ofdr.planning.sampling import MAX_TRIES
from ofdr.planning.tree import attach_child, detach_child
from ofdr.risk._jit import HAVE_NUMBA, njit, numba
from ofdr.risk.kernels import (
    M_CERTIFICATE,
    M_UNDECIDED,
    CheckProblem,
    UnionProblem,
    check_edge,
    union_screen_between,
    union_screen_steps,
)
from ofdr.risk.union import certificate_bound

if TYPE_CHECKING:
    from ofdr.planning.planner import Planner

#: Relative tolerance of cost comparisons; the same as :data:`ofdr.planning.planner.COST_RTOL`.
COST_RTOL = 1e-12

# Counters (``LoopState.counters``): PlannerStats' counters, then the best-cost history's length
# (C_HIST) and the stop-request flag (C_STOP), then two more PlannerStats counters and the beliefs
# certified by the pool in compiled code (C_CERT, added to the checker's count).
(C_ITER, C_NEAREST_INF, C_ADDED, C_TRIED, C_ACCEPTED, C_REJ_INF, C_REJ_COST, C_HIST, C_STOP, C_PROP,
 C_CHECK, C_CERT) = range(12)
# Indices into ``LoopState.meta``.
M_N, M_MAXDEPTH, M_BEST = range(3)
# Why a chunk returned.
DONE, NEED_ROOM, STOPPED = 0, 1, 2

#: Wall time a chunk aims at (s): short enough for Ctrl-C, a time budget and a progress bar.
CHUNK_SECONDS = 0.03
#: Below this many iterations a process that has not loaded the compiled code yet runs the
#: Python loop (loading costs about as much as this many Python iterations).
MIN_ITERATIONS = 300


class LoopProblem(NamedTuple):
    """Everything fixed during a run."""

    PhiT: np.ndarray
    """``(nz, (T + 1) nz)``: means of an edge ``= m0 @ PhiT + target @ PsiT``."""
    PsiT: np.ndarray
    """``(2, (T + 1) nz)``."""
    T: int
    nz: int
    pos0: int
    pos1: int
    metric: np.ndarray
    """``(n_robot, dim)``: metric coordinates ``= x[:n_robot] @ metric`` (LQR); unused for Euclid."""
    lqr_metric: bool
    goal_bias: float
    goal_lo: np.ndarray
    """``(2,)`` corner of the goal's bounding box (the sampler's box)."""
    goal_span: np.ndarray
    """``(2,)`` its size."""
    goal_normals: np.ndarray
    """``(K, 2)`` goal half-spaces: inside ⇔ ``normals @ p <= offsets``."""
    goal_offsets: np.ndarray
    """``(K,)``."""
    ws_lo: np.ndarray
    """``(2,)`` the workspace's box, as for the goal."""
    ws_span: np.ndarray
    ws_normals: np.ndarray
    ws_offsets: np.ndarray
    reject_normals: np.ndarray
    """``(k, F, 2)`` static obstacles a sample must avoid."""
    reject_offsets: np.ndarray
    """``(k, F)``."""
    goal_centre: np.ndarray
    """``(2,)`` the sampler's fallback in the goal."""
    start_pos: np.ndarray
    """``(2,)`` its fallback elsewhere."""
    max_tries: int
    knearest: bool
    gamma: float
    mu_max: float
    """``inf`` for none."""
    max_step: float
    """``inf`` for none."""
    rewire: bool
    union: bool
    n_obs: int
    check: CheckProblem
    union_problem: UnionProblem
    handle: int
    """Key of the exact decider in :data:`_DECIDERS` (object mode)."""


class LoopState(NamedTuple):
    """Everything a run changes: the tree's own arrays (shared with
    :class:`~ofdr.planning.tree.BeliefTree`, shapes as documented there, ``cap`` rows), the
    bookkeeping arrays below, and read-only views of the covariance statistics."""

    target: np.ndarray
    parent: np.ndarray
    depth: np.ndarray
    means: np.ndarray
    keys: np.ndarray
    risk: np.ndarray
    step_risk: np.ndarray
    step_method: np.ndarray
    edge_cost: np.ndarray
    cost: np.ndarray
    in_goal: np.ndarray
    first_child: np.ndarray
    next_sibling: np.ndarray
    last_child: np.ndarray
    meta: np.ndarray
    """``[n, max_depth, best node (-1: none)]``."""
    best_cost: np.ndarray
    """``(1,)``."""
    counters: np.ndarray
    """``(12,)`` int64, see the ``C_*`` indices."""
    hist_it: np.ndarray
    """``(h,)`` best-cost history: iteration numbers."""
    hist_cost: np.ndarray
    """``(h,)`` and costs."""
    sigma_fm: np.ndarray
    """``(n_keys, F * n_obs)`` face standard deviations per covariance key (face bound)."""
    inv_sigma_fm: np.ndarray
    relcov: np.ndarray
    """``(n_keys, n_union, 2, 2)`` relative-position covariances per key (union bound)."""
    Pi: np.ndarray
    """``(rows, 2 nz, 2 nz)`` the store's joint covariances (``[:nz, :nz]`` the true state's)."""
    cert_M: np.ndarray
    """The union checker's certificate pool (:class:`~ofdr.risk.union.CertificatePool`), shared."""
    cert_state: np.ndarray
    """Its ``[size, next]``, shared (SDPs in Python add to the pool between compiled tests)."""
    n_keys: int
    """Covariance rows available."""
    grid: GridArrays
    grid_limit: int
    """Points the grid's cells are sized for (a chunk stops before exceeding it)."""


# --------------------------------------------------------------------------- exact decisions
_DECIDERS: dict[int, Callable[..., int]] = {}


def _exact(handle: int, means: np.ndarray, keys: np.ndarray, step_risk: np.ndarray,
           step_method: np.ndarray, between_risk: np.ndarray, between_method: np.ndarray) -> int:
    """Object-mode entry: the registered checker's exact decisions; -2 after a stop request."""
    return _DECIDERS[handle](means, keys, step_risk, step_method, between_risk, between_method)


if HAVE_NUMBA:
    @numba.njit(cache=True)
    def _exact_decisions(handle, means, keys, step_risk, step_method, between_risk, between_method):
        with numba.objmode(failed="int64"):
            failed = _exact(handle, means, keys, step_risk, step_method, between_risk, between_method)
        return failed
else:  # pragma: no cover - the compiled loop is not used without numba
    _exact_decisions = _exact


# --------------------------------------------------------------------------- small pieces
@njit
def _sample(rng, P):
    """One target position, exactly as :class:`ofdr.planning.sampling.GoalBiasedSampler`."""
    goal = rng.random() < P.goal_bias
    if goal:
        lo, span, normals, offsets = P.goal_lo, P.goal_span, P.goal_normals, P.goal_offsets
    else:
        lo, span, normals, offsets = P.ws_lo, P.ws_span, P.ws_normals, P.ws_offsets
    p = np.empty(2)
    for _ in range(P.max_tries):
        u0 = rng.random()
        u1 = rng.random()
        p[0] = lo[0] + span[0] * u0
        p[1] = lo[1] + span[1] * u1
        inside = True
        for k in range(offsets.shape[0]):
            if not normals[k, 0] * p[0] + normals[k, 1] * p[1] <= offsets[k]:
                inside = False
                break
        if not inside:
            continue
        blocked = False
        RN, RO = P.reject_normals, P.reject_offsets
        for i in range(RO.shape[0]):
            allneg = True
            for f in range(RO.shape[1]):
                if not RN[i, f, 0] * p[0] + RN[i, f, 1] * p[1] - RO[i, f] < 0.0:
                    allneg = False
                    break
            if allneg:
                blocked = True
                break
        if not blocked:
            return p
    if goal:
        p[:] = P.goal_centre
    else:
        p[:] = P.start_pos
    return p


@njit
def _query_coords(P, px, py, out):
    """Metric coordinates of a target position (other state coordinates zero)."""
    if P.lqr_metric:
        for d in range(out.shape[0]):
            out[d] = px * P.metric[P.pos0, d] + py * P.metric[P.pos1, d]
    else:
        out[0] = px
        out[1] = py


@njit
def _node_coords(P, z, out):
    """Metric coordinates of a terminal mean ``z (nz,)``."""
    if P.lqr_metric:
        nr = P.metric.shape[0]
        for d in range(out.shape[0]):
            acc = 0.0
            for k in range(nr):
                acc += z[k] * P.metric[k, d]
            out[d] = acc
    else:
        out[0] = z[P.pos0]
        out[1] = z[P.pos1]


@njit
def _propagate(P, S, m0, px, py, out):
    """Per-step means ``out (T + 1, nz)`` of the edge from ``m0`` steering to ``(px, py)``."""
    S.counters[C_PROP] += 1
    affine_means(m0, px, py, P.PhiT, P.PsiT, out)


@njit
def _length(P, means):
    """Length of an edge's mean polyline, ``means (T + 1, nz)`` (the ``length`` edge cost)."""
    acc = 0.0
    for t in range(means.shape[0] - 1):
        dx = means[t + 1, P.pos0] - means[t, P.pos0]
        dy = means[t + 1, P.pos1] - means[t, P.pos1]
        acc += math.sqrt(dx * dx + dy * dy)
    return acc


@njit
def _in_goal(P, z):
    """Whether a mean ``z (nz,)`` lies in the goal polygon (boundary included)."""
    for k in range(P.goal_offsets.shape[0]):
        if not P.goal_normals[k, 0] * z[P.pos0] + P.goal_normals[k, 1] * z[P.pos1] - P.goal_offsets[k] <= 0.0:
            return False
    return True


class Scratch(NamedTuple):
    """Work arrays of one chunk (allocated once per :func:`run_iterations` call)."""

    s: np.ndarray
    kap: np.ndarray
    step_ok: np.ndarray
    segment_ok: np.ndarray
    q: np.ndarray
    W: np.ndarray
    z: np.ndarray
    c: np.ndarray
    bval: np.ndarray
    bmeth: np.ndarray
    urisk: np.ndarray
    qm: np.ndarray
    cm: np.ndarray
    cov: np.ndarray


@njit
def _union_screen(P, S, X, means, keys, risk, srisk, smeth):
    """The union screen of one edge's steps; whether the edge is still open (inside the room,
    no step refused). Writes ``risk`` (obstacles only) and ``srisk``/``smeth``."""
    inside, refused = union_screen_steps(means, keys, S.relcov, P.union_problem, X.urisk, srisk,
                                         smeth, X.q, X.W)
    if not inside:
        return False
    for t in range(means.shape[0]):
        for i in range(P.n_obs):
            risk[t, i] = X.urisk[t, i]
    return not refused


@njit
def _union_resolve(P, S, X, means, keys, srisk, smeth):
    """An open edge's between-step screen, then the exact decisions its screens left open."""
    open_ = False
    for t in range(means.shape[0]):
        if smeth[t] == M_UNDECIDED:
            open_ = True
    if P.union_problem.n_between > 0:
        if union_screen_between(means, keys, S.relcov, P.union_problem, X.bval, X.bmeth, X.q, X.W,
                                X.z, X.c):
            return False
        for t in range(X.bmeth.shape[0]):
            for j in range(X.bmeth.shape[1]):
                if X.bmeth[t, j] == M_UNDECIDED:
                    open_ = True
    if not open_:
        return True
    # The pool of earlier SDPs' quadratics, in the order the exact decisions take the beliefs
    # (steps, then interpolated ones row by row), up to the first it cannot certify: from there on
    # Python decides (the pool again, then an SDP), so the sequence of SDPs is the Python loop's.
    if _certify_in_order(P, S, means, keys, srisk, smeth, X.bval, X.bmeth, X.z, X.cov):
        return True
    failed = _exact_decisions(P.handle, means, keys, srisk, smeth, X.bval, X.bmeth)
    if failed == -2:
        S.counters[C_STOP] = 1
    return failed == -1


@njit
def _certify_in_order(P, S, means, keys, srisk, smeth, bval, bmeth, z, cov):
    """Certify open beliefs with the pool until one fails; whether every open belief passed.

    ``z (nz,)`` and ``cov (nz, nz)`` are scratch for the interpolated beliefs.
    """
    nz = P.nz
    alpha = P.union_problem.alpha
    size = S.cert_state[0]
    if size == 0:
        return False
    for t in range(means.shape[0]):
        if smeth[t] == M_UNDECIDED:
            Pt = S.Pi[keys[t]]
            b = certificate_bound(S.cert_M, size, means[t], Pt[:nz, :nz])
            if not b <= alpha:
                return False
            srisk[t] = b
            smeth[t] = M_CERTIFICATE
            S.counters[C_CERT] += 1
    K = bmeth.shape[1]
    for t in range(bmeth.shape[0]):
        for j in range(K):
            if bmeth[t, j] != M_UNDECIDED:
                continue
            s = (j + 1.0) / (K + 1.0)
            P0, P1 = S.Pi[keys[t]], S.Pi[keys[t + 1]]
            for a in range(nz):
                z[a] = (1 - s) * means[t, a] + s * means[t + 1, a]
                for c in range(nz):
                    cov[a, c] = (1 - s) * P0[a, c] + s * P1[a, c]
            b = certificate_bound(S.cert_M, size, z, cov)
            if not b <= alpha:
                return False
            bval[t, j] = b
            bmeth[t, j] = M_CERTIFICATE
            S.counters[C_CERT] += 1
    return True


@njit
def _feasible(P, S, X, means, keys, risk, srisk, smeth):
    """Check one edge: the face bound, or the union screen then its exact decisions.

    ``risk (T1, n_obs)`` and, for the union bound, ``srisk``/``smeth (T1,)`` are written.
    """
    S.counters[C_CHECK] += 1
    if not P.union:
        ok, _ = check_edge(means, keys, S.sigma_fm, S.inv_sigma_fm, P.check, risk, X.step_ok,
                           X.segment_ok, X.s, X.kap)
        return ok
    if not _union_screen(P, S, X, means, keys, risk, srisk, smeth):
        return False
    return _union_resolve(P, S, X, means, keys, srisk, smeth)


@njit
def _offer_best(S, node):
    """Make ``node`` (in the goal) the best if it is cheaper, or as cheap with a lower id."""
    c = S.cost[node]
    b = S.meta[M_BEST]
    if b < 0 or c < S.best_cost[0] or (c == S.best_cost[0] and node < b):
        S.meta[M_BEST] = node
        S.best_cost[0] = c


@njit
def _attach(S, i, parent):
    """Append ``i`` to ``parent``'s children (:func:`ofdr.planning.tree.attach_child`)."""
    attach_child(S.first_child, S.next_sibling, S.last_child, i, parent)


@njit
def _detach(S, i):
    """Remove ``i`` from its parent's children, keeping their order."""
    detach_child(S.first_child, S.next_sibling, S.last_child, S.parent, i)


@njit
def _write_edge(P, S, node, means, keys, risk, srisk, smeth):
    """Store an edge's beliefs and risk records as node ``node``'s (the union's step records only
    under the union bound, as :meth:`BeliefTree.add`)."""
    S.means[node] = means
    S.keys[node] = keys
    S.risk[node] = risk
    if P.union:
        S.step_risk[node] = srisk
        S.step_method[node] = smeth


@njit
def _edge_rows(n, T1, nz, n_obs):
    """Rows for ``n`` edges: means ``(n, T1, nz)``, keys ``(n, T1)``, per-obstacle risk
    ``(n, T1, n_obs)``, union step values ``(n, T1)`` and methods ``(n, T1)`` int8."""
    return (np.empty((n, T1, nz)), np.empty((n, T1), np.int64), np.zeros((n, T1, n_obs)),
            np.zeros((n, T1)), np.zeros((n, T1), np.int8))


@njit
def _argsort_stable(x, n):
    """Stable argsort of ``x[:n]`` (ties keep their order, as numpy's stable sort)."""
    return np.argsort(x[:n], kind="mergesort")


# --------------------------------------------------------------------------- the iteration
@njit
def _try_reparent(P, S, X, j, new, means_j, keys_j, risk_j, srisk_j, smeth_j, ecost_j):
    """:meth:`Planner._try_reparent`: re-propagate ``j``'s subtree under ``new``; commit only if
    every node stays feasible and no cost rises."""
    T1, nz, n_obs = P.T + 1, P.nz, P.n_obs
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
    sm, sk, sr, ss, sh = _edge_rows(m, T1, nz, n_obs)
    se = np.empty(m)
    sc = np.empty(m)
    ids[0] = j
    slot[0] = -1
    sm[0] = means_j
    sk[0] = keys_j
    sr[0] = risk_j
    if P.union:
        ss[0] = srisk_j
        sh[0] = smeth_j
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
            _propagate(P, S, sm[a, T1 - 1], S.target[kid, 0], S.target[kid, 1], sm[b])
            k0 = sk[a, T1 - 1]
            for t in range(T1):
                sk[b, t] = k0 + t
        # Feasibility of the whole level first (as the Python loop), then its costs.
        if P.union:
            for b in range(begin_level, end):  # the screen of every edge, then exact decisions
                S.counters[C_CHECK] += 1
                if not _union_screen(P, S, X, sm[b], sk[b], sr[b], ss[b], sh[b]):
                    S.counters[C_REJ_INF] += 1
                    return False
            for b in range(begin_level, end):
                if not _union_resolve(P, S, X, sm[b], sk[b], ss[b], sh[b]):
                    S.counters[C_REJ_INF] += 1
                    return False
        else:
            for b in range(begin_level, end):
                if not _feasible(P, S, X, sm[b], sk[b], sr[b], ss[b], sh[b]):
                    S.counters[C_REJ_INF] += 1
                    return False
        rises = False
        for b in range(begin_level, end):
            se[b] = _length(P, sm[b])
            sc[b] = sc[slot[b]] + se[b]
            old = S.cost[ids[b]]
            if sc[b] > old + COST_RTOL * max(1.0, abs(old)):
                rises = True
        if rises:
            S.counters[C_REJ_COST] += 1
            return False
        n_lvl += 1
        lvl[n_lvl] = end
    # Commit (Planner._commit_subtree).
    _detach(S, j)
    _attach(S, j, new)
    S.parent[j] = new
    for b in range(m):
        node = ids[b]
        _write_edge(P, S, node, sm[b], sk[b], sr[b], ss[b], sh[b])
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
def _rewire(P, S, X, new, others, n_others):
    """:meth:`Planner._rewire`: offer ``new`` as parent to ``others``, best gain first, checking
    an edge only when the cost would drop."""
    T1, nz, n_obs = P.T + 1, P.nz, P.n_obs
    em, ek, er, es, eh = _edge_rows(n_others, T1, nz, n_obs)
    ecost = np.empty(n_others)
    new_cost = np.empty(n_others)
    neg_gain = np.empty(n_others)
    tol0 = np.empty(n_others)
    m0 = S.means[new, T1 - 1]
    k0 = S.keys[new, T1 - 1]
    for k in range(n_others):
        j = others[k]
        _propagate(P, S, m0, S.target[j, 0], S.target[j, 1], em[k])
        for t in range(T1):
            ek[k, t] = k0 + t
        ecost[k] = _length(P, em[k])
        new_cost[k] = S.cost[new] + ecost[k]
        neg_gain[k] = -(S.cost[j] - new_cost[k])
        tol0[k] = COST_RTOL * max(1.0, abs(S.cost[j]))
    for k in _argsort_stable(neg_gain, n_others):
        if not -neg_gain[k] > tol0[k]:
            continue
        j = others[k]
        # Earlier rewires in this loop may have lowered cost[j] already.
        if not new_cost[k] < S.cost[j] - COST_RTOL * max(1.0, abs(S.cost[j])):
            continue
        if not _feasible(P, S, X, em[k], ek[k], er[k], es[k], eh[k]):
            continue
        S.counters[C_TRIED] += 1
        _try_reparent(P, S, X, j, new, em[k], ek[k], er[k], es[k], eh[k], ecost[k])


@njit
def _step(rng, P, S, X, iteration, near_buf, dbuf, anc):
    """One iteration of Algorithm 1 (:meth:`Planner.step`).

    ``near_buf (cap,)`` int64 and ``dbuf (cap,)`` are scratch for the neighbour queries;
    ``anc (cap,)`` int64 marks the new node's ancestors with the iteration number.
    """
    T1, nz, n_obs = P.T + 1, P.nz, P.n_obs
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
    cm, ck, cr, cs, ch = _edge_rows(n_cand, T1, nz, n_obs)
    costs = np.empty(n_cand)
    k_nearest = 0
    for a in range(n_cand):
        c = cand[a]
        if c == nearest:
            k_nearest = a
        _propagate(P, S, S.means[c, T1 - 1], p[0], p[1], cm[a])
        k0 = S.keys[c, T1 - 1]
        for t in range(T1):
            ck[a, t] = k0 + t
        costs[a] = S.cost[c] + _length(P, cm[a])
    if not _feasible(P, S, X, cm[k_nearest], ck[k_nearest], cr[k_nearest], cs[k_nearest], ch[k_nearest]):
        S.counters[C_NEAREST_INF] += 1
        return
    b = k_nearest
    for a in _argsort_stable(costs, n_cand):
        if a == k_nearest:
            b = a
            break
        if _feasible(P, S, X, cm[a], ck[a], cr[a], cs[a], ch[a]):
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
    _write_edge(P, S, new, cm[b], ck[b], cr[b], cs[b], ch[b])
    ec = costs[b] - S.cost[parent]
    S.edge_cost[new] = ec
    S.cost[new] = ec + S.cost[parent]
    z = cm[b, T1 - 1]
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
def run_iterations(rng, P, S, first_iteration, n_iter, anc):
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
    )
    cap = S.target.shape[0]
    near_buf = np.empty(cap, np.int64)
    dbuf = np.empty(cap)
    done = 0
    while done < n_iter:
        n = S.meta[M_N]
        # Keys of a node at depth d end at d·T (the root's key is 0). In one iteration the new node
        # is at most max_depth + 1 deep, and a rewired subtree (moved under it) at most
        # 2·max_depth + 1, so its edges need keys up to (2·max_depth + 1)·T; one T more as margin.
        need_keys = (2 * S.meta[M_MAXDEPTH] + 2) * P.T + 1
        if (n + 1 > cap or need_keys > S.n_keys or n + 1 > S.grid_limit
                or S.counters[C_HIST] + 1 > S.hist_it.shape[0] or n + 1 > S.grid.nxt.shape[0]):
            return done, NEED_ROOM
        _step(rng, P, S, X, first_iteration + done, near_buf, dbuf, anc)
        done += 1
        if S.counters[C_STOP]:
            return done, STOPPED
    return done, DONE


# --------------------------------------------------------------------------- the driver
def _normalised(t: Any) -> Any:
    """A copy of a NamedTuple with every array C-contiguous and writable, every number a plain
    ``int``/``float``/``bool``: one compiled signature for every scenario (a new array layout or a
    read-only flag would mean a new, long compilation)."""
    out = []
    for v in t:
        if isinstance(v, tuple) and hasattr(v, "_fields"):
            out.append(_normalised(v))
        elif isinstance(v, np.ndarray):
            out.append(np.array(v, order="C", copy=True))
        elif isinstance(v, bool | np.bool_):
            out.append(bool(v))
        elif isinstance(v, int | np.integer):
            out.append(int(v))
        else:
            out.append(float(v))
    return type(t)(*out)


def supports(planner: Planner) -> str | None:
    """Why the compiled loop cannot run this planner (None: it can)."""
    from ofdr.belief.linear import LinearPropagator

    if not HAVE_NUMBA:
        return "numba is not installed"
    if numba.config.DISABLE_JIT:
        return "numba's JIT is disabled (NUMBA_DISABLE_JIT)"
    if planner.options.kernel == "numpy":
        return "kernel = 'numpy'"
    if planner.model.robot is not None:
        return f"a {planner.model.robot.model} (nonlinear robots run the Python loop)"
    if type(planner.propagator) is not LinearPropagator:
        return "the belief propagator is not the linear one"
    if planner.options.edge_cost != "length":
        return "edge_cost is not 'length'"
    if planner.model.n_obstacles == 0:
        return "there are no obstacles"
    if planner.checker.bound not in ("face", "union"):
        return f"risk_bound {planner.checker.bound!r}"
    if planner.checker.bound == "face" and planner.checker.kernel != "numba":
        return "the face check runs in numpy"
    return None


class CompiledLoop:
    """Runs a :class:`~ofdr.planning.planner.Planner`'s iterations compiled (see the module doc)."""

    _next_handle = 1

    def __init__(self, planner: Planner) -> None:
        from ofdr.belief.linear import LinearPropagator

        self.planner = pl = planner
        o, sc, m = pl.options, pl.scenario, pl.model
        prop = pl.propagator
        assert isinstance(prop, LinearPropagator)  # supports() said so
        self._prop = prop
        smp = pl.sample
        chk = pl.checker
        (glo, gspan, gn, go), (wlo, wspan, wn, wo) = smp._goal_box, smp._ws_box
        if pl._metric is not None:
            metric, lqr = np.ascontiguousarray(pl._metric), True
            scale = position_scale(prop.metric, m.position_index)
        else:
            metric, lqr, scale = np.zeros((1, 2)), False, 1.0
        self.handle = CompiledLoop._next_handle
        CompiledLoop._next_handle += 1
        union = chk.bound == "union"
        if union:
            up = chk._union_problem
        else:  # a placeholder of the right types (never used)
            up = UnionProblem(
                rel=np.zeros((1, 2, m.nz)), vertices=np.zeros((1, 3, 2)), frame=np.zeros(1, np.int64),
                ws_normals=chk._ws_normals, ws_offsets=chk._ws_offsets, pos0=0, pos1=1, alpha=chk.alpha,
                n_between=0, ws_tol=0.0, jitter=0.0)
        ro = smp._reject_offsets
        nf = m.face_normals.shape[1]
        self.problem = _normalised(LoopProblem(
            PhiT=prop.meanmap._PhiT, PsiT=prop.meanmap._PsiT, T=pl.T, nz=m.nz,
            pos0=pl.pos[0], pos1=pl.pos[1], metric=metric, lqr_metric=lqr, goal_bias=float(o.goal_bias),
            goal_lo=glo, goal_span=gspan, goal_normals=gn, goal_offsets=go,
            ws_lo=wlo, ws_span=wspan, ws_normals=wn, ws_offsets=wo,
            reject_normals=np.asarray(smp._reject_normals, dtype=float).reshape(ro.shape[0], nf, 2),
            reject_offsets=np.asarray(ro, dtype=float).reshape(ro.shape[0], nf),
            goal_centre=sc.goal.vertices.mean(axis=0), start_pos=np.asarray(sc.start_position, float),
            max_tries=MAX_TRIES, knearest=o.near == "knearest", gamma=float(o.gamma),
            mu_max=math.inf if o.mu_max is None else float(o.mu_max),
            max_step=math.inf if o.max_step is None else float(o.max_step), rewire=bool(o.rewire),
            union=union, n_obs=m.n_obstacles, check=chk._kernel_problem, union_problem=up,
            handle=self.handle,
        ))
        self.grid = GridIndex(metric.shape[1] if lqr else 2, sc.workspace.bounds, scale)
        tree = pl.tree
        for i in range(tree.n):  # the root (and any nodes grown before)
            z = tree.means[i, -1]
            self.grid.add(i, pl._coords(z[None])[0], z[pl.pos])
        self.counters = np.zeros(12, dtype=np.int64)
        self.hist_it = np.zeros(64, dtype=np.int64)
        self.hist_cost = np.zeros(64)
        self.meta = np.zeros(3, dtype=np.int64)
        self.best_cost = np.zeros(1)
        self._anc = np.full(tree.capacity, -1, dtype=np.int64)
        self.stop_requested = False
        self._marked = False

    def _decide(self, *args: Any) -> int:
        if self.stop_requested:
            return -2
        try:
            return self.planner.checker.exact_decisions(*args)
        except KeyboardInterrupt:
            self.stop_requested = True
            return -2

    def _room(self, chunk: int) -> None:
        """Grow what the next iterations may need (deterministic values: never changes a result)."""
        pl = self.planner
        tree, T = pl.tree, pl.T
        n = tree.n
        tree.reserve(n + 2)
        if self._anc.shape[0] < tree.capacity:
            self._anc = np.concatenate([self._anc, np.full(tree.capacity - self._anc.shape[0], -1, np.int64)])
        need = (2 * tree.max_depth + 2) * T + 1
        store = pl.propagator.store
        if store.size < need + 4 * T:
            self._prop.covariances.ensure(2 * need + 4 * T)
        pl.checker.faces.sync()
        self.grid.prepare(n + 1)
        if self.hist_it.shape[0] < len(pl.stats.best_cost_history) + chunk + 1:
            size = 2 * (len(pl.stats.best_cost_history) + chunk + 1)
            self.hist_it = np.zeros(size, dtype=np.int64)
            self.hist_cost = np.zeros(size)

    def _state(self) -> LoopState:
        pl = self.planner
        t, chk = pl.tree, pl.checker
        st = pl.stats
        c = self.counters
        c[:] = (st.iterations, st.nearest_infeasible, st.nodes_added, st.rewires_tried,
                st.rewires_accepted, st.rewires_rejected_infeasible, st.rewires_rejected_cost, 0, 0,
                st.edges_propagated, st.edges_checked, 0)
        h = st.best_cost_history
        c[C_HIST] = len(h)
        if h:
            self.hist_it[: len(h)] = [i for i, _ in h]
            self.hist_cost[: len(h)] = [v for _, v in h]
        best = pl.best_node()
        self.meta[:] = (t.n, t.max_depth, -1 if best is None else best)
        self.best_cost[0] = 0.0 if best is None else float(t.cost[best])
        relcov = chk._relcov() if chk.bound == "union" else np.zeros((1, 1, 2, 2))
        nz = pl.model.nz
        pool = getattr(chk, "certificates", None)
        cert_M = pool.M if pool is not None else np.zeros((1, nz + 1, nz + 1))
        cert_state = pool.state if pool is not None else np.zeros(2, dtype=np.int64)
        faces = chk.faces
        n_keys = faces._n if chk.bound != "union" else min(faces._n, relcov.shape[0])
        return LoopState(
            target=t.target, parent=t.parent, depth=t.depth, means=t.means, keys=t.keys, risk=t.risk,
            step_risk=t.step_risk, step_method=t.step_method, edge_cost=t.edge_cost, cost=t.cost,
            in_goal=t.in_goal, first_child=t.first_child, next_sibling=t.next_sibling,
            last_child=t.last_child, meta=self.meta, best_cost=self.best_cost, counters=c,
            hist_it=self.hist_it, hist_cost=self.hist_cost, sigma_fm=faces.sigma_fm,
            inv_sigma_fm=faces.inv_sigma_fm, relcov=relcov, Pi=pl.propagator.store.Pi, cert_M=cert_M,
            cert_state=cert_state, n_keys=int(n_keys),
            grid=self.grid.arrays, grid_limit=int(4 * self.grid.n_built),
        )

    def _sync_back(self) -> None:
        pl = self.planner
        t, st, c = pl.tree, pl.stats, self.counters
        t.n = int(self.meta[M_N])
        t.max_depth = int(self.meta[M_MAXDEPTH])
        (st.iterations, st.nearest_infeasible, st.nodes_added, st.rewires_tried, st.rewires_accepted,
         st.rewires_rejected_infeasible, st.rewires_rejected_cost) = (int(v) for v in c[:7])
        st.edges_propagated, st.edges_checked = int(c[C_PROP]), int(c[C_CHECK])
        pl.checker.certified += int(c[C_CERT])
        c[C_CERT] = 0  # counted once (a chunk may sync more than once)
        h = int(c[C_HIST])
        st.best_cost_history = [(int(i), float(v)) for i, v in zip(self.hist_it[:h], self.hist_cost[:h],
                                                                    strict=True)]
        b = int(self.meta[M_BEST])
        pl._best = None if b < 0 else (b, float(t.cost[b]))

    def run_chunk(self, n_iter: int) -> tuple[int, bool]:
        """Run ``n_iter`` iterations (fewer only after a stop request); returns ``(done, stopped)``."""
        pl = self.planner
        _DECIDERS[self.handle] = self._decide
        start = pl.stats.iterations
        try:
            while pl.stats.iterations - start < n_iter:
                self._room(n_iter - (pl.stats.iterations - start))
                state = self._state()
                try:
                    _, why = run_iterations(pl.rng, self.problem, state, pl.stats.iterations,
                                            n_iter - (pl.stats.iterations - start), self._anc)
                finally:
                    # Also when Ctrl-C arrives as the call returns: the arrays are consistent.
                    self._sync_back()
                if not self._marked:  # the code is compiled and cached now
                    _write_marker()
                    self._marked = True
                if why == STOPPED or self.stop_requested:
                    return pl.stats.iterations - start, True
        finally:
            _DECIDERS.pop(self.handle, None)
        return pl.stats.iterations - start, False

    def run(self, limit: int, time_budget: float | None, t0: float,
            progress: Callable[[int, Any], bool | None] | None) -> str:
        """Iterate until ``limit`` iterations, the time budget or a stop; returns the stop reason."""
        pl = self.planner
        done, chunk = 0, 16
        while done < limit:
            t = time.perf_counter()
            n = min(chunk, limit - done)
            k, stopped = self.run_chunk(n)
            done += k
            if stopped:
                return "stop-request"
            dt = time.perf_counter() - t
            # Aim at CHUNK_SECONDS per chunk (and never more than doubling).
            rate = k / max(dt, 1e-6)
            chunk = int(min(max(1, rate * CHUNK_SECONDS), 2 * chunk + 1))
            if done >= limit:
                return "iterations"
            if time_budget is not None and time.perf_counter() - t0 >= time_budget:
                return "time_budget"
            if progress is not None and progress(pl.stats.iterations, pl):
                return "stop-request"
        return "iterations"


# --------------------------------------------------------------------------- first use
# Compiling the loop takes ~40 s (numba caches the result on disk, so once per installation and
# source version). On first use the planner therefore runs the Python loop — the same tree — and
# starts the compilation in a background process, which leaves a marker when the cache is written.
# ``OFDR_COMPILE=foreground`` compiles in the planning process instead (CI, benchmarks);
# ``python -m ofdr.planning.compiled`` compiles now.

#: Source files whose compiled code the loop uses (a change of any of them means a new compile).
_SOURCES = ("planning/compiled.py", "planning/grid.py", "planning/tree.py", "belief/linear.py",
            "risk/kernels.py", "risk/union.py", "risk/bounds.py", "risk/_jit.py")
#: A background compilation younger than this (s) is not started again.
_LOCK_SECONDS = 900.0


def _marker() -> Any:
    """Path of the marker that says the loop's compiled code is in numba's cache."""
    import hashlib
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256(f"{numba.__version__} {sys.version} {root}".encode())
    for rel in _SOURCES:
        st = (root / rel).stat()
        h.update(f"{rel} {st.st_mtime_ns} {st.st_size}".encode())
    dispatcher: Any = run_iterations  # a numba dispatcher (its cache knows where it lives)
    cache = dispatcher._cache
    return Path(cache.cache_path) / f"ofdr-loop-{h.hexdigest()[:20]}.ok"


def compile_mode() -> str:
    """``OFDR_COMPILE``: ``background`` (default), ``foreground`` or ``off`` (never start a
    compilation: the Python loop until the code is cached by other means)."""
    import os

    from ofdr.errors import OptionError

    mode = os.environ.get("OFDR_COMPILE", "").strip().lower() or "background"
    if mode not in ("background", "foreground", "off"):
        raise OptionError(f"OFDR_COMPILE: must be background, foreground or off, got {mode!r} "
                          "(unset it for the default, background)")
    return mode


def is_compiled() -> bool:
    """Whether the loop's compiled code is cached (loading it then takes a fraction of a second)."""
    try:
        return bool(_marker().exists())
    except Exception:  # noqa: BLE001 - no cache to ask (JIT disabled, an unusual numba): not cached
        return False


def _write_marker() -> None:
    """Record that the compiled code is in numba's cache (after a successful compilation)."""
    import os

    try:
        marker = _marker()
        if not marker.exists():
            tmp = marker.with_name(marker.name + f".{os.getpid()}.tmp")
            tmp.write_text("the compiled OFDR-RRT* loop is cached for these sources\n")
            os.replace(tmp, marker)
    except OSError:  # an unwritable cache directory: numba could not cache either
        pass


def is_loaded() -> bool:
    """Whether this process has the compiled loop in memory already."""
    return bool(getattr(run_iterations, "signatures", ())) if HAVE_NUMBA else False


def compile_now() -> None:
    """Compile the loop (one signature serves every scenario and option) and write the marker."""
    import ofdr
    from ofdr.options import PlannerOptions
    from ofdr.planning.planner import Planner

    sc = ofdr.scenarios.get("paper")
    for mode in ("det", "dr"):
        Planner(sc, PlannerOptions(mode=mode, iterations=3), loop="compiled").run()
    _write_marker()


def start_background_compile() -> bool:
    """Start :func:`compile_now` in a detached process unless one is running or failed for these
    sources; returns whether one was started. Its output goes to ``ofdr-loop-*.log`` beside the
    marker; a failure leaves ``ofdr-loop-*.failed`` (then no new attempt for these sources)."""
    import os
    import subprocess
    import sys
    import time as _time

    if compile_mode() == "off":
        return False
    if not os.path.basename(sys.executable).lower().startswith("python"):
        return False  # embedded interpreters (no `python -m` to start): compile on explicit request
    try:
        marker = _marker()
        lock, failed = marker.with_suffix(".lock"), marker.with_suffix(".failed")
        if failed.exists():
            return False
        if lock.exists() and _time.time() - lock.stat().st_mtime >= _LOCK_SECONDS:
            lock.unlink(missing_ok=True)  # a stale lock (its process died)
        lock.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)  # one at a time, atomically
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        log = open(marker.with_suffix(".log"), "w")  # noqa: SIM115 - handed to the child
        env = dict(os.environ, OFDR_COMPILE="foreground")
        subprocess.Popen([sys.executable, "-m", "ofdr.planning.compiled", "--background"],
                         stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env,
                         start_new_session=True)
        log.close()
        return True
    except Exception:  # noqa: BLE001 - no cache, no process: stay with the Python loop (same trees)
        return False


def _main(argv: list[str]) -> int:
    """``python -m ofdr.planning.compiled``: compile now and say where the code is cached."""
    import time as _time
    import traceback

    background = "--background" in argv
    t0 = _time.perf_counter()
    try:
        compile_now()
    except Exception:  # noqa: BLE001 - reported (and, in the background, remembered)
        text = traceback.format_exc()
        print(text)
        if background:
            try:
                _marker().with_suffix(".failed").write_text(text)
            except OSError:
                pass
        return 1
    finally:
        if background:
            try:
                _marker().with_suffix(".lock").unlink(missing_ok=True)
            except OSError:
                pass
    print(f"ofdr: the compiled planner loop is cached ({_time.perf_counter() - t0:.1f} s): {_marker()}")
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(_main(sys.argv[1:]))
