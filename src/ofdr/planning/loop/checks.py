"""Whether an edge is feasible: the face check, or the union screen and (in object mode, in
Python) the exact decisions of the few beliefs it leaves open."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ofdr.belief.edge_kernels import per_edge
from ofdr.planning.loop.edges import _ensure, _pi_source, _rel_source
from ofdr.planning.loop.state import C_CERT, C_CHECK, C_STOP, EdgeBatch, LoopProblem, LoopState, Scratch
from ofdr.risk._jit import HAVE_NUMBA, njit, numba
from ofdr.risk.kernels import (
    M_CERTIFICATE,
    M_UNDECIDED,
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
