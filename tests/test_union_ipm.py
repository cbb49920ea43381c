"""The compiled decision of the union SDP (ofdr.risk.union.ipm, issue 21).

:meth:`PreparedUnionSDP.solve` with ``alpha`` first asks the compiled interior-point method for
a *proved* decision: a certificate (an upper bound <= alpha) or a law with the step's moments (a
lower bound > alpha). Every proof is re-checked here against an independent SDP (cvxpy), every
certificate against its defining inequalities (q >= 0 everywhere, q >= 1 on every obstacle, by
an independent QP), and the planner's trees against the Clarabel-only solver.
"""

from __future__ import annotations

import hashlib

import cvxpy as cp
import numpy as np
import pytest

import ofdr
from ofdr.risk import union as un
from ofdr.risk._jit import HAVE_NUMBA
from ofdr.risk.union import ipm

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="the compiled decision is used with numba only")

from test_union import cvxpy_union, joint_layout, random_layout  # noqa: E402


def _qp_min_on(M: np.ndarray, R: np.ndarray, b: np.ndarray) -> float:
    """min over {R x <= b} of [x;1]^T M [x;1] (M positive semidefinite: a convex QP), by cvxpy."""
    n = M.shape[0] - 1
    A = 0.5 * (M[:n, :n] + M[:n, :n].T)
    w, U = np.linalg.eigh(A)
    F = U * np.sqrt(np.maximum(w, 0.0))  # A = F F^T (up to the clipped rounding)
    x = cp.Variable(n)
    obj = cp.sum_squares(F.T @ x) + 2 * M[:n, n] @ x + M[n, n]
    prob = cp.Problem(cp.Minimize(obj), [R @ x <= b])
    prob.solve(solver=cp.CLARABEL)
    assert prob.status in ("optimal", "optimal_inaccurate")
    return float(prob.value)


def _cases(rng, n_cases):
    for case in range(n_cases):
        if case % 5 == 4:  # estimated obstacles: k > 2 (the general eigenvalue path)
            mean, cov, obstacles, *_ = joint_layout(rng, 2, 1)
        else:
            mean, cov, obstacles, _ = random_layout(rng, 2 + case % 4, walls=case % 3,
                                                    mean=rng.standard_normal(2))
        yield mean, cov, obstacles


def test_every_compiled_decision_is_proved_and_right():
    """Over random layouts (walls, estimated obstacles) and alpha on both sides of the exact
    value, close to it and far: a "Certified" step has U <= value <= alpha with a certificate
    that holds (checked by an independent QP per obstacle), a "Refuted" one alpha < value <= U;
    both agree with an independent SDP, and the compiled solver decides nearly every case."""
    rng = np.random.default_rng(5)
    decided = total = 0
    for mean, cov, obstacles in _cases(rng, 20):
        U = cvxpy_union(mean, cov, obstacles)
        if not 1e-4 < U < 0.9:
            continue
        prep = un.PreparedUnionSDP(obstacles, mean.size)
        omega = np.block([[cov + np.outer(mean, mean), mean[:, None]], [mean[None, :], np.ones((1, 1))]])
        for f in (0.5, 0.9, 0.99, 1.01, 1.1, 2.0):
            alpha = f * U
            total += 1
            sol = prep.solve(mean, cov, alpha)
            if sol.status not in ("Certified", "Refuted"):
                assert sol.solved  # no proof: Clarabel's exact solve decided
                continue
            decided += 1
            if sol.status == "Certified":
                assert f > 1.0 and U <= sol.value * (1 + 1e-6) + 1e-9 and sol.value <= alpha
                assert float(np.trace(sol.M @ omega)) == pytest.approx(sol.value, rel=1e-6, abs=1e-9)
                assert np.linalg.eigvalsh(0.5 * (sol.M + sol.M.T))[0] >= -1e-9
                for R, b in obstacles:
                    assert _qp_min_on(sol.M, R, b) >= 1.0 - 1e-6
            else:
                assert f < 1.0 and alpha < sol.value <= U * (1 + 1e-6) + 1e-9
                pts, mass = prep.last_law
                assert np.all(mass >= 0.0) and mass.sum() > 0.0
    assert decided >= 0.95 * total, (decided, total)


def test_law_points_lie_in_their_obstacles():
    """The pool of laws (ofdr.risk.lower) gets the compiled solver's law: each point with mass
    lies in its obstacle (in the obstacles' coordinates y = V^T xi)."""
    rng = np.random.default_rng(8)
    for mean, cov, obstacles in _cases(rng, 10):
        prep = un.PreparedUnionSDP(obstacles, mean.size)
        U = un.union_sdp(mean, cov, obstacles).value
        sol = prep.solve(mean, cov, 0.8 * U)
        if sol.status not in ("Certified", "Refuted"):
            continue
        pts, mass = prep.last_law
        for (_, _, _, bk), RV, p, w in zip(prep._kept, prep._RV, pts, mass, strict=True):
            if w > 0.0:
                assert np.all(RV @ p <= bk + 1e-12 * (1 + np.abs(bk)))


def test_no_proof_falls_back_to_clarabel(monkeypatch):
    """When the compiled solver proves nothing, the step is solved by Clarabel as before."""
    rng = np.random.default_rng(3)
    mean, cov, obstacles, _ = random_layout(rng, 3, mean=rng.standard_normal(2))
    prep = un.PreparedUnionSDP(obstacles, 2)
    U = un.union_sdp(mean, cov, obstacles).value
    assert prep.solve(mean, cov, 0.5 * U).status == "Refuted"
    monkeypatch.setattr(un.sdp, "ipm_step", lambda *args: ipm.UNDECIDED)
    sol = prep.solve(mean, cov, 0.5 * U)
    assert sol.status in ("Refuted", "Solved", "AlmostSolved") and sol.value > 0.5 * U  # Clarabel's
    prep.compiled = False
    assert prep.solve(mean, cov, 0.5 * U).status == sol.status


def test_trivial_steps():
    """A mean inside an obstacle and a step without uncertainty on the obstacles' span are
    decided without a solve, as by the Clarabel path."""
    R = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    prep = un.PreparedUnionSDP([(R, np.array([1.0, 1.0, 1.0, 1.0]))], 2)
    assert prep.solve(np.zeros(2), np.eye(2), 0.1).status == "inside"
    assert prep.solve(np.array([3.0, 0.0]), np.zeros((2, 2)), 0.1).status == "deterministic"


def _tree(res):
    t = res.tree
    digest = hashlib.sha256(np.asarray(t.parent, np.int64).tobytes()).hexdigest()
    return t.n_nodes, digest, float(np.sum(t.cost))


@pytest.mark.parametrize("scenario", ["paper", "paper-uncertain"])
def test_trees_do_not_depend_on_the_solver(monkeypatch, scenario):
    """Every decision is the exact one either way, so the planner grows the same tree with the
    compiled decisions as with Clarabel's alone (the SDPs it needs may differ: the pools of
    certificates and laws hold other quadratics)."""
    from ofdr.risk.union import sdp

    sc = ofdr.scenarios.get(scenario)
    got = {}
    init = sdp.PreparedUnionSDP.__init__
    for compiled in (True, False):
        def patched(self, *a, _c=compiled, **k):
            init(self, *a, **k)
            self.compiled = _c

        monkeypatch.setattr(sdp.PreparedUnionSDP, "__init__", patched)
        res = ofdr.plan(sc, iterations=600, seed=1)
        got[compiled] = (_tree(res), res.stats["sdp_solves"])
    assert got[True][0] == got[False][0]
    assert got[True][1] > 0
