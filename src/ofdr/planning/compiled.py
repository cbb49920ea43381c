"""The whole OFDR-RRT* iteration compiled (numba): sample, nearest, near, steer, check, cost,
choose parent, insert, rewire and subtree re-propagation over the tree's arrays.

The Python loop in :mod:`ofdr.planning.planner` is the reference (and the path without numba);
this one grows **the same tree** from the same seed (``tests/test_compiled_loop.py`` checks every
mode, bound, allocation and scenario, linear and nonlinear robots). It runs any belief propagator
that offers a compiled form (``edge_kernel()``, :mod:`ofdr.belief.edge_kernels`): the linear
model (covariances per depth, keys ``k0 + t``) and the nonlinear robots (iLQR nominal, EKF/UKF
covariances per edge), with the ``length`` edge cost and the ``face`` or ``union`` bound;
anything else runs the Python loop. The propagator's kind is the type of its edge kernel, so
numba compiles one loop per kind, with no branch on a kind code inside.

What differs is *how much* is computed, not what is decided:

* the nearest candidate's edge is computed and checked first (the algorithm drops the sample if
  it is infeasible); then only candidates whose cost-to-come does not exceed the nearest's cost
  through it (the others come after the nearest, a feasible edge, in cost order); candidates are
  checked lazily, in order of cost until the first feasible one;
* a rewire candidate's edge is computed only if its cost-to-come exceeds the new node's (an edge
  has a length >= 0), and checked only if the cost would drop;
* per-edge covariances (EKF/UKF) are computed only for the edges that are checked; an edge is
  checked against its own belief rows, and a node owns ``T`` rows of the store, which a rewire
  writes again in place (so nothing needs compacting);
* neighbours come from a grid (:mod:`ofdr.planning.grid`), not a KD-tree.

The union bound's exact decisions (earlier SDPs' certificates, then an SDP) stay in Python: the
compiled code calls :meth:`ofdr.risk.checker.RiskChecker.exact_decisions` through numba's object
mode, with the covariances, for the few beliefs that its screen leaves open.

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

from ofdr.belief.edge_kernels import edge_beliefs, edge_nominal, install, per_edge, rows_needed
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
from ofdr.risk._jit import HAVE_NUMBA as HAVE_NUMBA  # re-exported (ofdr.sweep.run reads it here)
from ofdr.risk._jit import kernel_sources_fingerprint, njit, numba
from ofdr.risk.checker import MIN_SIGMA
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

install()  # the belief seam's overloads, before numba compiles the loop

#: Relative tolerance of cost comparisons; the same as :data:`ofdr.planning.planner.COST_RTOL`.
COST_RTOL = 1e-12

# Counters (``LoopState.counters``): PlannerStats' counters, then the best-cost history's length
# (C_HIST) and the stop-request flag (C_STOP), then two more PlannerStats counters and the beliefs
# certified by the pool in compiled code (C_CERT, added to the checker's count).
(C_ITER, C_NEAREST_INF, C_ADDED, C_TRIED, C_ACCEPTED, C_REJ_INF, C_REJ_COST, C_HIST, C_STOP, C_PROP,
 C_CHECK, C_CERT) = range(12)
# Indices into ``LoopState.meta``.
M_N, M_MAXDEPTH, M_BEST, M_ROWS = range(4)
# Why a chunk returned.
DONE, NEED_ROOM, STOPPED = 0, 1, 2

#: Wall time a chunk aims at (s): short enough for Ctrl-C, a time budget and a progress bar.
CHUNK_SECONDS = 0.03
#: Below this many iterations a process that has not loaded the compiled code yet runs the
#: Python loop (loading costs about as much as this many Python iterations).
MIN_ITERATIONS = 300


class LoopProblem(NamedTuple):
    """Everything fixed during a run."""

    edges: Any
    """The propagator's edge kernel (:mod:`ofdr.belief.edge_kernels`); its type picks the kernels."""
    T: int
    nz: int
    n_in: int
    """Inputs ``m``."""
    n_meas: int
    """Measurements ``p``."""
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
    """``[n, max_depth, best node (-1: none), store rows in use]``."""
    best_cost: np.ndarray
    """``(1,)``."""
    counters: np.ndarray
    """``(12,)`` int64, see the ``C_*`` indices."""
    hist_it: np.ndarray
    """``(h,)`` best-cost history: iteration numbers."""
    hist_cost: np.ndarray
    """``(h,)`` and costs."""
    face_sd: np.ndarray
    """``(n_keys, n_sd)`` face standard deviations per covariance key and distinct face row
    (face bound; :class:`ofdr.risk.checker.FaceStatistics`)."""
    inv_face_sd: np.ndarray
    relcov: np.ndarray
    """``(n_keys, n_union, 2, 2)`` relative-position covariances per key (union bound)."""
    Pi: np.ndarray
    """``(rows, 2 nz, 2 nz)`` the store's joint covariances (``[:nz, :nz]`` the true state's)."""
    Sf: np.ndarray
    """``(rows, nz, nz)`` the store's filter covariances."""
    Lg: np.ndarray
    """``(rows, nz, p)`` the store's Kalman gains."""
    cert_M: np.ndarray
    """The union checker's certificate pool (:class:`~ofdr.risk.union.CertificatePool`), shared."""
    cert_state: np.ndarray
    """Its ``[size, next]``, shared (SDPs in Python add to the pool between compiled tests)."""
    n_keys: int
    """Covariance rows (keys) available."""
    grid: GridArrays
    grid_limit: int
    """Points the grid's cells are sized for (a chunk stops before exceeding it)."""


# --------------------------------------------------------------------------- exact decisions
_DECIDERS: dict[int, Callable[..., int]] = {}


def _exact(handle: int, means: np.ndarray, covs: np.ndarray, step_risk: np.ndarray,
           step_method: np.ndarray, between_risk: np.ndarray, between_method: np.ndarray) -> int:
    """Object-mode entry: the registered checker's exact decisions; -2 after a stop request."""
    return _DECIDERS[handle](means, covs, step_risk, step_method, between_risk, between_method)


if HAVE_NUMBA:
    # numba is untyped; typed here so that the decorated function keeps its signature
    _objmode_njit: Callable[[Callable[..., int]], Callable[..., int]] = numba.njit(cache=True)

    @_objmode_njit
    def _exact_decisions(handle: int, means: np.ndarray, covs: np.ndarray, step_risk: np.ndarray,
                          step_method: np.ndarray, between_risk: np.ndarray,
                          between_method: np.ndarray) -> int:
        with numba.objmode(failed="int64"):
            failed = _exact(handle, means, covs, step_risk, step_method, between_risk, between_method)
        return failed
else:  # pragma: no cover - the compiled loop is not used without numba
    _exact_decisions = _exact


# --------------------------------------------------------------------------- small pieces
@njit
def _sample(rng: np.random.Generator, P: LoopProblem) -> np.ndarray:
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
def _query_coords(P: LoopProblem, px: float, py: float, out: np.ndarray) -> None:
    """Metric coordinates of a target position (other state coordinates zero)."""
    if P.lqr_metric:
        for d in range(out.shape[0]):
            out[d] = px * P.metric[P.pos0, d] + py * P.metric[P.pos1, d]
    else:
        out[0] = px
        out[1] = py


@njit
def _node_coords(P: LoopProblem, z: np.ndarray, out: np.ndarray) -> None:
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


class EdgeBatch(NamedTuple):
    """Work arrays of a batch of ``n`` edges (candidate parents, rewire candidates, a subtree).

    ``means (n, T1, nz)``, ``keys (n, T1)``, per-obstacle ``risk (n, T1, n_obs)``, the union's
    step values ``srisk (n, T1)`` and methods ``smeth (n, T1)``; for a propagator with per-edge
    covariances (:func:`~ofdr.belief.edge_kernels.per_edge`) also each edge's own belief rows
    ``0..T`` (row 0 the parent's): nominal inputs ``U (n, T, m)``, gains ``K (n, T, m, nz)``,
    ``Pi (n, T1, 2nz, 2nz)``, ``Sf (n, T1, nz, nz)``, ``Lg (n, T1, nz, p)``, what the risk check
    derives from them (``rel (n, T1, n_u, 2, 2)`` relative covariances, ``fm``/``ifm (n, T1, n_sd)``
    face deviations and their inverses) and ``ready (n,)`` (beliefs computed). Depth-cached
    propagators get one-row placeholders there.
    """

    means: np.ndarray
    keys: np.ndarray
    risk: np.ndarray
    srisk: np.ndarray
    smeth: np.ndarray
    U: np.ndarray
    K: np.ndarray
    Pi: np.ndarray
    Sf: np.ndarray
    Lg: np.ndarray
    rel: np.ndarray
    fm: np.ndarray
    ifm: np.ndarray
    ready: np.ndarray


@njit
def _batch(P: LoopProblem, n: int) -> EdgeBatch:
    """An :class:`EdgeBatch` for ``n`` edges."""
    T1, nz = P.T + 1, P.nz
    own = per_edge(P.edges)
    b = n if own else 1
    R = T1 if own else 1
    Tm = P.T if own else 1
    n_u = P.union_problem.rel.shape[0]
    nf = P.check.sd_rows.shape[1]
    return EdgeBatch(
        np.empty((n, T1, nz)), np.empty((n, T1), np.int64), np.zeros((n, T1, P.n_obs)),
        np.zeros((n, T1)), np.zeros((n, T1), np.int8), np.empty((b, Tm, P.n_in)),
        np.empty((b, Tm, P.n_in, nz)), np.empty((b, R, 2 * nz, 2 * nz)), np.empty((b, R, nz, nz)),
        np.empty((b, R, nz, P.n_meas)), np.empty((b, R, n_u, 2, 2)), np.empty((b, R, nf)),
        np.empty((b, R, nf)), np.zeros(b, np.bool_))


@njit
def _propagate(P: LoopProblem, S: LoopState, B: EdgeBatch, a: int, m0: np.ndarray, k0: int, px: float,
               py: float) -> None:
    """Edge ``a`` of batch ``B`` from a parent's terminal mean ``m0 (nz,)`` (key ``k0``) to
    ``(px, py)``: its means and keys (and, per-edge, the nominal its beliefs need later)."""
    S.counters[C_PROP] += 1
    if per_edge(P.edges):
        edge_nominal(P.edges, m0, k0, px, py, B.means[a], B.keys[a], B.U[a], B.K[a])
        B.ready[a] = False
    else:
        edge_nominal(P.edges, m0, k0, px, py, B.means[a], B.keys[a], B.U[0], B.K[0])


@njit
def _start_from_store(P: LoopProblem, S: LoopState, B: EdgeBatch, a: int, k0: int) -> None:
    """Per-edge beliefs: edge ``a`` starts from the store's row ``k0`` (a tree node's end)."""
    if per_edge(P.edges):
        B.Pi[a, 0] = S.Pi[k0]
        B.Sf[a, 0] = S.Sf[k0]


@njit
def _start_from_edge(P: LoopProblem, B: EdgeBatch, a: int, C: EdgeBatch, c: int) -> None:
    """Per-edge beliefs: edge ``a`` of ``B`` starts where edge ``c`` of batch ``C`` ends."""
    if per_edge(P.edges):
        T = P.T
        B.Pi[a, 0] = C.Pi[c, T]
        B.Sf[a, 0] = C.Sf[c, T]


@njit
def _derive(P: LoopProblem, B: EdgeBatch, a: int) -> None:
    """What the risk check reads of edge ``a``'s own rows: relative-position covariances of every
    union obstacle and the deviations of every face (as :class:`ofdr.risk.checker.RiskChecker`)."""
    nz = P.nz
    rel = P.union_problem.rel
    rows = P.check.sd_rows
    for t in range(P.T + 1):
        Pt = B.Pi[a, t]
        if P.union:
            for i in range(rel.shape[0]):
                for r in range(2):
                    for c in range(2):
                        acc = 0.0
                        for z in range(nz):
                            tz = 0.0
                            for y in range(nz):
                                tz += Pt[z, y] * rel[i, c, y]
                            acc += rel[i, r, z] * tz
                        B.rel[a, t, i, r, c] = acc
        else:
            for f in range(rows.shape[1]):
                acc = 0.0
                for z in range(nz):
                    tz = 0.0
                    for y in range(nz):
                        tz += Pt[z, y] * rows[y, f]
                    acc += rows[z, f] * tz
                sd = math.sqrt(acc) if acc > 0.0 else 0.0
                B.fm[a, t, f] = sd
                B.ifm[a, t, f] = 1.0 / max(sd, MIN_SIGMA)


@njit
def _ensure(P: LoopProblem, B: EdgeBatch, a: int) -> None:
    """Per-edge beliefs: compute edge ``a``'s rows (EKF/UKF about its nominal) unless done."""
    if per_edge(P.edges) and not B.ready[a]:
        edge_beliefs(P.edges, B.Pi[a, 0], B.Sf[a, 0], B.means[a], B.U[a], B.K[a], B.Pi[a], B.Sf[a],
                     B.Lg[a])
        _derive(P, B, a)
        B.ready[a] = True


@njit
def _rel_source(P: LoopProblem, S: LoopState, B: EdgeBatch, a: int) -> np.ndarray:
    """The relative covariances the keys of edge ``a`` address: its own rows or the store's."""
    if per_edge(P.edges):
        return B.rel[a]  # type: ignore[no-any-return, unused-ignore]  # numpy indexing is Any
    return S.relcov


@njit
def _pi_source(P: LoopProblem, S: LoopState, B: EdgeBatch, a: int) -> np.ndarray:
    if per_edge(P.edges):
        return B.Pi[a]  # type: ignore[no-any-return, unused-ignore]  # numpy indexing is Any
    return S.Pi


@njit
def _length(P: LoopProblem, means: np.ndarray) -> float:
    """Length of an edge's mean polyline, ``means (T + 1, nz)`` (the ``length`` edge cost)."""
    acc = 0.0
    for t in range(means.shape[0] - 1):
        dx = means[t + 1, P.pos0] - means[t, P.pos0]
        dy = means[t + 1, P.pos1] - means[t, P.pos1]
        acc += math.sqrt(dx * dx + dy * dy)
    return acc


@njit
def _in_goal(P: LoopProblem, z: np.ndarray) -> bool:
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
    covs: np.ndarray


@njit
def _union_screen(P: LoopProblem, S: LoopState, X: Scratch, B: EdgeBatch, a: int) -> bool:
    """The union screen of edge ``a``'s steps; whether the edge is still open (inside the room,
    no step refused). Writes its ``risk`` (obstacles only) and ``srisk``/``smeth``."""
    _ensure(P, B, a)
    means, risk = B.means[a], B.risk[a]
    inside, refused = union_screen_steps(means, B.keys[a], _rel_source(P, S, B, a), P.union_problem,
                                         X.urisk, B.srisk[a], B.smeth[a], X.q, X.W)
    if not inside:
        return False
    for t in range(means.shape[0]):
        for i in range(P.n_obs):
            risk[t, i] = X.urisk[t, i]
    return not refused


@njit
def _union_resolve(P: LoopProblem, S: LoopState, X: Scratch, B: EdgeBatch, a: int) -> bool:
    """An open edge's between-step screen, then the exact decisions its screens left open."""
    means, keys, srisk, smeth = B.means[a], B.keys[a], B.srisk[a], B.smeth[a]
    open_ = False
    for t in range(means.shape[0]):
        if smeth[t] == M_UNDECIDED:
            open_ = True
    if P.union_problem.n_between > 0:
        if union_screen_between(means, keys, _rel_source(P, S, B, a), P.union_problem, X.bval, X.bmeth,
                                X.q, X.W, X.z, X.c):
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
    Pi = _pi_source(P, S, B, a)
    if _certify_in_order(P, S, means, keys, Pi, srisk, smeth, X.bval, X.bmeth, X.z, X.cov):
        return True
    nz = P.nz
    for t in range(means.shape[0]):
        X.covs[t] = Pi[keys[t], :nz, :nz]
    failed = _exact_decisions(P.handle, means, X.covs, srisk, smeth, X.bval, X.bmeth)
    if failed == -2:
        S.counters[C_STOP] = 1
    return failed == -1


@njit
def _certify_in_order(P: LoopProblem, S: LoopState, means: np.ndarray, keys: np.ndarray, Pi: np.ndarray,
                      srisk: np.ndarray, smeth: np.ndarray, bval: np.ndarray, bmeth: np.ndarray,
                      z: np.ndarray, cov: np.ndarray) -> bool:
    """Certify open beliefs with the pool until one fails; whether every open belief passed.

    ``Pi`` holds the covariances ``keys`` address; ``z (nz,)`` and ``cov (nz, nz)`` are scratch
    for the interpolated beliefs.
    """
    nz = P.nz
    alpha = P.union_problem.alpha
    size = S.cert_state[0]
    if size == 0:
        return False
    for t in range(means.shape[0]):
        if smeth[t] == M_UNDECIDED:
            Pt = Pi[keys[t]]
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
            P0, P1 = Pi[keys[t]], Pi[keys[t + 1]]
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
def _feasible(P: LoopProblem, S: LoopState, X: Scratch, B: EdgeBatch, a: int) -> bool:
    """Check edge ``a`` of batch ``B``: the face bound, or the union screen then its exact
    decisions (its ``risk`` and, for the union bound, ``srisk``/``smeth`` are written)."""
    S.counters[C_CHECK] += 1
    if not P.union:
        _ensure(P, B, a)
        if per_edge(P.edges):
            fm, ifm = B.fm[a], B.ifm[a]
        else:
            fm, ifm = S.face_sd, S.inv_face_sd
        ok, _ = check_edge(B.means[a], B.keys[a], fm, ifm, P.check, B.risk[a], X.step_ok,
                           X.segment_ok, X.s, X.kap)
        return ok
    if not _union_screen(P, S, X, B, a):
        return False
    return _union_resolve(P, S, X, B, a)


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


@njit
def _write_edge(P: LoopProblem, S: LoopState, node: int, B: EdgeBatch, a: int, new: bool) -> None:
    """Store edge ``a`` of ``B`` as node ``node``'s (the union's step records only under the union
    bound, as :meth:`BeliefTree.add`); ``S.parent[node]`` must be set.

    Per-edge beliefs: a node owns ``T`` rows of the store — taken from its end for a ``new``
    node, its own again when a rewire re-propagates it — and its keys are its parent's last row,
    then its own rows.
    """
    S.means[node] = B.means[a]
    S.risk[node] = B.risk[a]
    if P.union:
        S.step_risk[node] = B.srisk[a]
        S.step_method[node] = B.smeth[a]
    if not per_edge(P.edges):
        S.keys[node] = B.keys[a]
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
        S.Pi[base + t] = B.Pi[a, t + 1]
        S.Sf[base + t] = B.Sf[a, t + 1]
        S.Lg[base + t] = B.Lg[a, t + 1]


@njit
def _argsort_stable(x: np.ndarray, n: int) -> np.ndarray:
    """Stable argsort of ``x[:n]`` (ties keep their order, as numpy's stable sort)."""
    return np.argsort(x[:n], kind="mergesort")


# --------------------------------------------------------------------------- the iteration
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
    B.risk[0] = E.risk[k]
    if P.union:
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
        covs=np.empty((T1, nz, nz)),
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
    if not HAVE_NUMBA:
        return "numba is not installed"
    if numba.config.DISABLE_JIT:
        return "numba's JIT is disabled (NUMBA_DISABLE_JIT)"
    if planner.options.kernel == "numpy":
        return "kernel = 'numpy'"
    if not callable(getattr(planner.propagator, "edge_kernel", None)):
        return "the belief propagator has no compiled form (edge_kernel)"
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
        self.planner = pl = planner
        o, sc, m = pl.options, pl.scenario, pl.model
        prop = pl.propagator
        self._prop = prop
        edges = prop.edge_kernel()  # type: ignore[attr-defined]  # supports() said so
        self._per_edge = bool(per_edge(edges))
        self._kind = type(edges).__name__
        self._n_keys = 0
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
            edges=edges, T=pl.T, nz=m.nz, n_in=m.B.shape[1], n_meas=m.C.shape[0],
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
        self.meta = np.zeros(4, dtype=np.int64)
        self.best_cost = np.zeros(1)
        self._anc = np.full(tree.capacity, -1, dtype=np.int64)
        self.stop_requested = False
        self._marked = False

    def _decide(self, means: np.ndarray, covs: np.ndarray, step_risk: np.ndarray, step_method: np.ndarray,
                between_risk: np.ndarray, between_method: np.ndarray) -> int:
        if self.stop_requested:
            return -2
        try:
            return self.planner.checker.exact_decisions(means, None, step_risk, step_method, between_risk,
                                                        between_method, covs=covs)
        except KeyboardInterrupt:
            self.stop_requested = True
            return -2

    def _room(self, chunk: int) -> None:
        """Grow what the next iterations may need (deterministic values: never changes a result)."""
        pl = self.planner
        tree = pl.tree
        n = tree.n
        tree.reserve(n + 2)
        if self._anc.shape[0] < tree.capacity:
            self._anc = np.concatenate([self._anc, np.full(tree.capacity - self._anc.shape[0], -1, np.int64)])
        self._n_keys = self._prop.reserve_rows(chunk + 1, tree.max_depth)  # type: ignore[attr-defined]
        if not self._per_edge:  # the checker's statistics of every depth's rows, read by key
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
        store = pl.propagator.store
        self.meta[:] = (t.n, t.max_depth, -1 if best is None else best, store.size)
        self.best_cost[0] = 0.0 if best is None else float(t.cost[best])
        per = self._per_edge  # per-edge beliefs carry their own statistics (EdgeBatch)
        relcov = chk._relcov() if chk.bound == "union" and not per else np.zeros((1, 1, 2, 2))
        nz = pl.model.nz
        pool = getattr(chk, "certificates", None)
        cert_M = pool.M if pool is not None else np.zeros((1, nz + 1, nz + 1))
        cert_state = pool.state if pool is not None else np.zeros(2, dtype=np.int64)
        faces = chk.faces
        if per:
            n_keys = self._n_keys
            face_sd = inv_face_sd = np.zeros((1, faces.sd.shape[1]))
        else:
            n_keys = faces._n if chk.bound != "union" else min(faces._n, relcov.shape[0])
            face_sd, inv_face_sd = faces.sd, faces.inv_sd
        return LoopState(
            target=t.target, parent=t.parent, depth=t.depth, means=t.means, keys=t.keys, risk=t.risk,
            step_risk=t.step_risk, step_method=t.step_method, edge_cost=t.edge_cost, cost=t.cost,
            in_goal=t.in_goal, first_child=t.first_child, next_sibling=t.next_sibling,
            last_child=t.last_child, meta=self.meta, best_cost=self.best_cost, counters=c,
            hist_it=self.hist_it, hist_cost=self.hist_cost, face_sd=face_sd,
            inv_face_sd=inv_face_sd, relcov=relcov, Pi=store.Pi, Sf=store.S, Lg=store.L, cert_M=cert_M,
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
        if self._per_edge:
            # The loop wrote rows in place (a rewired node's own rows): what the checker derived
            # from the store is stale.
            pl.propagator.store.set_size(int(self.meta[M_ROWS]))
            pl.checker.forget(0)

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
                    _write_marker(self._kind)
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

#: Source files whose compiled code the loop uses besides every file with an ``@njit`` kernel
#: (a change of any of them means a new compile; numba's own cache does not track callees that
#: are inlined from other files).
_SOURCES = ("planning/compiled.py", "belief/edge_kernels.py", "risk/_jit.py")
#: The kinds of propagator the loop is compiled for (one compiled loop each), by the name of
#: their edge kernel's type, with the scenario :func:`compile_now` plans to compile each.
KINDS = {"LinearEdges": "paper", "EdgeKernel": "unicycle"}
_LOADED: set[str] = set()


def kind_of(propagator: Any) -> str:
    """The compiled loop's kind for a propagator (the name of its edge kernel's type)."""
    return type(propagator.edge_kernel()).__name__
#: A background compilation's lock names its process; a lock whose process is gone is stale, and so
#: is one older than this (s; a process id reused by the system) — the nonlinear loop alone takes
#: over 15 min on a loaded 2-core machine, so age alone cannot tell.
_LOCK_SECONDS = 3 * 3600.0


def _marker(kind: str = "LinearEdges") -> Any:
    """Path of the marker that says the loop's compiled code for ``kind`` is in numba's cache."""
    from pathlib import Path

    dispatcher: Any = run_iterations  # a numba dispatcher (its cache knows where it lives)
    cache = dispatcher._cache
    return Path(cache.cache_path) / f"ofdr-loop-{kind}-{kernel_sources_fingerprint(_SOURCES)}.ok"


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


def is_compiled(kind: str = "LinearEdges") -> bool:
    """Whether the loop's compiled code for ``kind`` is cached (loading it then takes a fraction
    of a second)."""
    try:
        return bool(_marker(kind).exists())
    except Exception:  # noqa: BLE001 - no cache to ask (JIT disabled, an unusual numba): not cached
        return False


def _write_marker(kind: str = "LinearEdges") -> None:
    """Record that the compiled code for ``kind`` is in numba's cache (after a successful compilation)."""
    import os

    _LOADED.add(kind)
    try:
        marker = _marker(kind)
        if not marker.exists():
            tmp = marker.with_name(marker.name + f".{os.getpid()}.tmp")
            tmp.write_text("the compiled OFDR-RRT* loop is cached for these sources\n")
            os.replace(tmp, marker)
    except OSError:  # an unwritable cache directory: numba could not cache either
        pass


def is_loaded(kind: str = "LinearEdges") -> bool:
    """Whether this process has the compiled loop for ``kind`` in memory already."""
    return kind in _LOADED


def compile_now(kinds: tuple[str, ...] | None = None) -> None:
    """Compile the loop for each kind (one signature serves every scenario and option of a kind)
    and write each kind's marker as it is done (an interrupted compilation keeps what finished)."""
    import ofdr
    from ofdr.api import resolve_options
    from ofdr.planning.planner import Planner

    for kind in kinds if kinds is not None else tuple(KINDS):
        if is_loaded(kind):
            continue
        sc = ofdr.scenarios.get(KINDS[kind])
        for mode in ("det", "dr"):
            Planner(sc, resolve_options(sc, mode=mode, iterations=3), loop="compiled").run()
        _write_marker(kind)


def _lock_alive(lock: Any) -> bool:
    """Whether the background compilation that holds ``lock`` is still running."""
    import os
    import time as _time

    try:
        age = _time.time() - lock.stat().st_mtime
        pid = int(lock.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return False
    if age >= _LOCK_SECONDS:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # another user's process: alive
        return True
    return True


def is_compiling(kind: str = "LinearEdges") -> bool:
    """Whether a background process is compiling the loop for ``kind`` now."""
    try:
        return _lock_alive(_marker(kind).with_suffix(".lock"))
    except Exception:  # noqa: BLE001 - no cache to ask: nothing is compiling
        return False


def start_background_compile(kind: str = "LinearEdges") -> bool:
    """Start :func:`compile_now` in a detached process unless one is running or failed for these
    sources; returns whether one was started. Its output goes to ``ofdr-loop-*.log`` beside the
    marker; a failure leaves ``ofdr-loop-*.failed`` (then no new attempt for these sources)."""
    import os
    import subprocess
    import sys

    if compile_mode() == "off":
        return False
    if not os.path.basename(sys.executable).lower().startswith("python"):
        return False  # embedded interpreters (no `python -m` to start): compile on explicit request
    try:
        marker = _marker(kind)
        lock, failed = marker.with_suffix(".lock"), marker.with_suffix(".failed")
        if failed.exists():
            return False
        if lock.exists() and not _lock_alive(lock):
            lock.unlink(missing_ok=True)  # a stale lock (its process died)
        lock.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)  # one at a time, atomically
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        log = open(marker.with_suffix(".log"), "w")  # noqa: SIM115 - handed to the child
        env = dict(os.environ, OFDR_COMPILE="foreground")
        child = subprocess.Popen([sys.executable, "-m", "ofdr.planning.compiled", "--background", kind],
                                 stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env,
                                 start_new_session=True)
        log.close()
        tmp = lock.with_name(lock.name + f".{os.getpid()}.tmp")
        tmp.write_text(f"{child.pid}\n")  # the lock names the compiling process from now on
        os.replace(tmp, lock)
        return True
    except Exception:  # noqa: BLE001 - no cache, no process: stay with the Python loop (same trees)
        return False


def _main(argv: list[str]) -> int:
    """``python -m ofdr.planning.compiled``: compile now and say where the code is cached."""
    import time as _time
    import traceback

    background = "--background" in argv
    kinds = tuple(a for a in argv if a in KINDS) or tuple(KINDS)
    kind = kinds[0] if background else "all"
    t0 = _time.perf_counter()
    try:
        compile_now(kinds)
    except Exception:  # noqa: BLE001 - reported (and, in the background, remembered)
        text = traceback.format_exc()
        print(text)
        if background:
            try:
                _marker(kind).with_suffix(".failed").write_text(text)
            except OSError:
                pass
        return 1
    finally:
        if background:
            try:
                _marker(kind).with_suffix(".lock").unlink(missing_ok=True)
            except OSError:
                pass
    print(f"ofdr: the compiled planner loop is cached ({_time.perf_counter() - t0:.1f} s): "
          f"{_marker().parent}")
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(_main(sys.argv[1:]))
