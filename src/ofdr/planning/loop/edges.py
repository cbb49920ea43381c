"""Sampling, neighbour coordinates and a batch of edges: their nominals and beliefs through the
belief seam (:mod:`ofdr.belief.edge_kernels`), the statistics the checks derive, length, goal."""

from __future__ import annotations

import math

import numpy as np

from ofdr.belief.edge_kernels import edge_beliefs, edge_nominal, per_edge
from ofdr.belief.nonlinear.linalg import copy_into
from ofdr.planning.loop.state import C_PROP, EdgeBatch, LoopProblem, LoopState
from ofdr.risk._jit import njit, njit_inline, njit_leaf
from ofdr.risk.checker import MIN_SIGMA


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


@njit_leaf
def _query_coords(P: LoopProblem, px: float, py: float, out: np.ndarray) -> None:
    """Metric coordinates of a target position (other state coordinates zero)."""
    if P.lqr_metric:
        for d in range(out.shape[0]):
            out[d] = px * P.metric[P.pos0, d] + py * P.metric[P.pos1, d]
    else:
        out[0] = px
        out[1] = py


@njit_leaf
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



@njit
def _batch(P: LoopProblem, n: int) -> EdgeBatch:
    """An :class:`EdgeBatch` for ``n`` edges."""
    T1, nz = P.T + 1, P.nz
    own = per_edge(P.edges)
    b = n if own else 1
    R = T1 if own else 1
    Tm = P.T if own else 1
    n_u = P.union_problem.rep.shape[0]  # relative-covariance rows (UnionProblem.urow)
    nf = P.check.sd_rows.shape[1]
    return EdgeBatch(
        np.empty((n, T1, nz)), np.empty((n, T1), np.int64), np.zeros((n, T1)), np.zeros((n, T1), np.int8),
        np.empty((b, Tm, P.n_in)), np.empty((b, Tm, P.n_in, nz)), np.empty((b, R, 2 * nz, 2 * nz)),
        np.empty((b, R, nz, nz)), np.empty((b, R, nz, P.n_meas)), np.empty((b, R, n_u, 2, 2)),
        np.empty((b, R, nf)), np.empty((b, R, nf)), np.zeros(b, np.bool_))


@njit_leaf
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


@njit_leaf
def _start_from_store(P: LoopProblem, S: LoopState, B: EdgeBatch, a: int, k0: int) -> None:
    """Per-edge beliefs: edge ``a`` starts from the store's row ``k0`` (a tree node's end)."""
    if per_edge(P.edges):
        copy_into(S.Pi[k0], B.Pi[a, 0])
        copy_into(S.Sf[k0], B.Sf[a, 0])


@njit_leaf
def _start_from_edge(P: LoopProblem, B: EdgeBatch, a: int, C: EdgeBatch, c: int) -> None:
    """Per-edge beliefs: edge ``a`` of ``B`` starts where edge ``c`` of batch ``C`` ends."""
    if per_edge(P.edges):
        T = P.T
        copy_into(C.Pi[c, T], B.Pi[a, 0])
        copy_into(C.Sf[c, T], B.Sf[a, 0])


@njit_leaf
def _derive(P: LoopProblem, B: EdgeBatch, a: int) -> None:
    """What the risk check reads of edge ``a``'s own rows: relative-position covariances of every
    row of the union's obstacles (``UnionProblem.rep``: a map's pieces share one) and the
    deviations of every face (as :class:`ofdr.risk.checker.RiskChecker`)."""
    nz = P.nz
    rel = P.union_problem.rel
    rep = P.union_problem.rep
    rows = P.check.sd_rows
    for t in range(P.T + 1):
        Pt = B.Pi[a, t]
        if P.union:
            for u in range(rep.shape[0]):
                i = rep[u]
                for r in range(2):
                    for c in range(2):
                        acc = 0.0
                        for z in range(nz):
                            tz = 0.0
                            for y in range(nz):
                                tz += Pt[z, y] * rel[i, c, y]
                            acc += rel[i, r, z] * tz
                        B.rel[a, t, u, r, c] = acc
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


@njit_inline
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


@njit_leaf
def _length(P: LoopProblem, means: np.ndarray) -> float:
    """Length of an edge's mean polyline, ``means (T + 1, nz)`` (the ``length`` edge cost)."""
    acc = 0.0
    for t in range(means.shape[0] - 1):
        dx = means[t + 1, P.pos0] - means[t, P.pos0]
        dy = means[t + 1, P.pos1] - means[t, P.pos1]
        acc += math.sqrt(dx * dx + dy * dy)
    return acc


@njit_leaf
def _in_goal(P: LoopProblem, z: np.ndarray) -> bool:
    """Whether a mean ``z (nz,)`` lies in the goal polygon (boundary included)."""
    for k in range(P.goal_offsets.shape[0]):
        if not P.goal_normals[k, 0] * z[P.pos0] + P.goal_normals[k, 1] * z[P.pos1] - P.goal_offsets[k] <= 0.0:
            return False
    return True
