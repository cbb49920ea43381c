"""Whether an edge is feasible: the face check, or the union screen and (in object mode, in
Python) the exact decisions of the few beliefs it leaves open."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from ofdr.belief.edge_kernels import per_edge
from ofdr.planning.loop.edges import _ensure
from ofdr.planning.loop.state import C_CERT, C_CHECK, C_STOP, EdgeBatch, LoopProblem, LoopState, Scratch
from ofdr.risk._jit import HAVE_NUMBA, njit, njit_inline, njit_leaf, numba
from ofdr.risk.kernels import (
    M_CERTIFICATE,
    M_UNDECIDED,
    UnionProblem,
    check_edge,
    union_screen_between,
    union_screen_steps,
)
from ofdr.risk.union import certificate_bound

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




# --------------------------------------------------------------------------- the union's edge check
# The compiled loop passes its state as tuples of arrays (LoopProblem, LoopState, Scratch,
# EdgeBatch), and numba reference-counts every array of every tuple argument at a function's
# entry and exit (atomic operations: ~180 of them for these tuples, where numba does not prune
# them). The union's check therefore runs in array-level functions (_screen_edge, _resolve_edge)
# that _feasible calls directly; the wrappers the rewiring calls (_union_screen, _union_resolve)
# unpack their arrays the same way, and the edge's rows are picked by the beliefs' type
# (_pick) instead of by a function of the tuples. _feasible and the wrappers are inlined by numba
# into their callers (and _ensure into them): a call of one of them per checked edge would count
# the four tuples' arrays in and out again.

def _pick(kern: Any, store: np.ndarray, own: np.ndarray, a: int) -> np.ndarray:
    """The covariances-by-key an edge's checks read: the edge's own rows ``own[a]`` for per-edge
    beliefs, else the store's ``store`` (numba picks by the type of the edge kernel ``kern``)."""
    return own[a] if per_edge(kern) else store


if HAVE_NUMBA:
    from numba.extending import overload

    from ofdr.belief.edge_kernels import _KINDS

    @overload(_pick, inline="always", strict=False)
    def _ov_pick(kern: Any, store: Any, own: Any, a: Any) -> Callable[..., Any]:
        if _KINDS[kern.instance_class][3]:
            return lambda kern, store, own, a: own[a]
        return lambda kern, store, own, a: store


@njit_leaf
def _screen_edge(means: np.ndarray, keys: np.ndarray, relcov: np.ndarray, up: UnionProblem, urisk: np.ndarray,
                 srisk: np.ndarray, smeth: np.ndarray, q: np.ndarray, W: np.ndarray) -> bool:
    """:func:`_union_screen` on arrays (each obstacle's bound into the scratch ``urisk``)."""
    inside, refused = union_screen_steps(means, keys, relcov, up, urisk, srisk, smeth, q, W)
    return inside and not refused


@njit_leaf
def _step_totals_into(risk: np.ndarray, out: np.ndarray) -> None:
    """``out[t] = Σ_i risk[t, i]`` in obstacle order (:func:`ofdr.risk.bounds.step_totals`: the
    same bits), ``risk (T1, n_obs)``, ``out (T1,)``."""
    for t in range(risk.shape[0]):
        acc = 0.0
        for i in range(risk.shape[1]):
            acc += risk[t, i]
        out[t] = acc


#: :func:`_resolve_edge`'s outcomes.
INFEASIBLE, FEASIBLE, EXACT = 0, 1, 2


@njit_leaf
def _resolve_edge(means: np.ndarray, keys: np.ndarray, relcov: np.ndarray, Pi: np.ndarray, up: UnionProblem,
                  srisk: np.ndarray, smeth: np.ndarray, bval: np.ndarray, bmeth: np.ndarray, q: np.ndarray,
                  W: np.ndarray, z: np.ndarray, c: np.ndarray, cov: np.ndarray, cert_M: np.ndarray,
                  cert_state: np.ndarray, counters: np.ndarray, nz: int) -> int:
    """:func:`_union_resolve` on arrays, up to the exact decisions: ``FEASIBLE``, ``INFEASIBLE``
    or ``EXACT`` (some belief needs them: :func:`_exact_edge`). ``counters``: the loop's (the
    beliefs certified)."""
    open_ = False
    for t in range(means.shape[0]):
        if smeth[t] == M_UNDECIDED:
            open_ = True
    if up.n_between > 0:
        if union_screen_between(means, keys, relcov, up, bval, bmeth, q, W, z, c):
            return INFEASIBLE
        for t in range(bmeth.shape[0]):
            for j in range(bmeth.shape[1]):
                if bmeth[t, j] == M_UNDECIDED:
                    open_ = True
    if not open_:
        return FEASIBLE
    # The pool of earlier SDPs' quadratics, in the order the exact decisions take the beliefs
    # (steps, then interpolated ones row by row), up to the first it cannot certify: from there on
    # Python decides (the pool again, then an SDP), so the sequence of SDPs is the Python loop's.
    if _certify_in_order(nz, up.alpha, cert_M, cert_state, counters, means, keys, Pi, srisk, smeth, bval,
                         bmeth, z, cov):
        return FEASIBLE
    return EXACT


@njit
def _exact_edge(means: np.ndarray, keys: np.ndarray, Pi: np.ndarray, srisk: np.ndarray, smeth: np.ndarray,
                bval: np.ndarray, bmeth: np.ndarray, covs: np.ndarray, counters: np.ndarray, nz: int,
                handle: int) -> bool:
    """The exact decisions of an edge's open beliefs (in Python, object mode); whether all hold."""
    for t in range(means.shape[0]):
        covs[t] = Pi[keys[t], :nz, :nz]
    failed = _exact_decisions(handle, means, covs, srisk, smeth, bval, bmeth)
    if failed == -2:
        counters[C_STOP] = 1
    return failed == -1


@njit_inline
def _union_screen(P: LoopProblem, S: LoopState, X: Scratch, B: EdgeBatch, a: int) -> bool:
    """The union screen of edge ``a``'s steps; whether the edge is still open (inside the room,
    no step refused). Writes its ``srisk``/``smeth``."""
    _ensure(P, B, a)
    relcov = _pick(P.edges, S.relcov, B.rel, a)
    return _screen_edge(B.means[a], B.keys[a], relcov, P.union_problem, X.urisk, B.srisk[a], B.smeth[a],
                        X.q, X.W)


@njit_inline
def _union_resolve(P: LoopProblem, S: LoopState, X: Scratch, B: EdgeBatch, a: int) -> bool:
    """An open edge's between-step screen, then the exact decisions its screens left open."""
    _ensure(P, B, a)
    relcov, Pi = _pick(P.edges, S.relcov, B.rel, a), _pick(P.edges, S.Pi, B.Pi, a)
    means, keys, srisk, smeth = B.means[a], B.keys[a], B.srisk[a], B.smeth[a]
    code = _resolve_edge(means, keys, relcov, Pi, P.union_problem, srisk, smeth, X.bval, X.bmeth, X.q, X.W,
                         X.z, X.c, X.cov, S.cert_M, S.cert_state, S.counters, P.nz)
    if code != EXACT:
        return code == FEASIBLE
    return _exact_edge(means, keys, Pi, srisk, smeth, X.bval, X.bmeth, X.covs, S.counters, P.nz, P.handle)


@njit_leaf
def _certify_in_order(nz: int, alpha: float, cert_M: np.ndarray, cert_state: np.ndarray,
                      counters: np.ndarray, means: np.ndarray, keys: np.ndarray, Pi: np.ndarray,
                      srisk: np.ndarray, smeth: np.ndarray, bval: np.ndarray, bmeth: np.ndarray,
                      z: np.ndarray, cov: np.ndarray) -> bool:
    """Certify open beliefs with the pool until one fails; whether every open belief passed.

    ``Pi`` holds the covariances ``keys`` address; ``z (nz,)`` and ``cov (nz, nz)`` are scratch
    for the interpolated beliefs.
    """
    size = cert_state[0]
    if size == 0:
        return False
    for t in range(means.shape[0]):
        if smeth[t] == M_UNDECIDED:
            Pt = Pi[keys[t]]
            b = certificate_bound(cert_M, size, means[t], Pt[:nz, :nz])
            if not b <= alpha:
                return False
            srisk[t] = b
            smeth[t] = M_CERTIFICATE
            counters[C_CERT] += 1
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
            b = certificate_bound(cert_M, size, z, cov)
            if not b <= alpha:
                return False
            bval[t, j] = b
            bmeth[t, j] = M_CERTIFICATE
            counters[C_CERT] += 1
    return True


@njit_inline
def _feasible(P: LoopProblem, S: LoopState, X: Scratch, B: EdgeBatch, a: int) -> bool:
    """Check edge ``a`` of batch ``B``: the face bound, or the union screen then its exact
    decisions (its ``srisk``/``smeth`` are written: :class:`~ofdr.planning.loop.state.EdgeBatch`)."""
    S.counters[C_CHECK] += 1
    _ensure(P, B, a)
    if not P.union:
        if per_edge(P.edges):
            fm, ifm = B.fm[a], B.ifm[a]
        else:
            fm, ifm = S.face_sd, S.inv_face_sd
        ok, _ = check_edge(B.means[a], B.keys[a], fm, ifm, P.check, X.prisk, X.step_ok,
                           X.segment_ok, X.s, X.kap)
        if ok:
            _step_totals_into(X.prisk, B.srisk[a])
        return ok
    # The union: the array-level checks (see above).
    relcov, Pi = _pick(P.edges, S.relcov, B.rel, a), _pick(P.edges, S.Pi, B.Pi, a)
    up = P.union_problem
    means, keys, srisk, smeth = B.means[a], B.keys[a], B.srisk[a], B.smeth[a]
    if not _screen_edge(means, keys, relcov, up, X.urisk, srisk, smeth, X.q, X.W):
        return False
    code = _resolve_edge(means, keys, relcov, Pi, up, srisk, smeth, X.bval, X.bmeth, X.q, X.W, X.z, X.c,
                         X.cov, S.cert_M, S.cert_state, S.counters, P.nz)
    if code != EXACT:
        return code == FEASIBLE
    return _exact_edge(means, keys, Pi, srisk, smeth, X.bval, X.bmeth, X.covs, S.counters, P.nz, P.handle)
