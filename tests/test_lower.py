"""Lower bounds from earlier SDPs' worst-case laws (ofdr.risk.lower): below the exact union value
at every step, and refusing with them leaves the planner's decisions unchanged."""

from __future__ import annotations

import numpy as np
import pytest

from ofdr.options import PlannerOptions
from ofdr.planning.planner import Planner
from ofdr.planning.termination import IterationLimit
from ofdr.risk.lower import LawPool, _top_eig, law_bound
from ofdr.risk.union import PreparedUnionSDP


@pytest.fixture(scope="module")
def paper():
    import ofdr

    return ofdr.scenarios.get("paper")


def _boxes():
    # (x0, y0, w, h) -> {p : R p <= b}
    out = []
    for x0, y0, w, h in [(0.2, 1.2, 0.2, 0.5), (-0.9, 1.2, 0.25, 0.5), (0.2, 0.3, 0.2, 0.2),
                         (-1.05, 0.2, 0.3, 0.4), (-0.6, 0.8, 0.6, 0.3)]:
        R = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
        out.append((R, np.array([x0 + w, -x0, y0 + h, -y0])))
    return out


def test_top_eigenpair_closed_form():
    rng = np.random.default_rng(0)
    for i in range(500):
        B = rng.standard_normal((3, 1 + i % 3)) * 10.0 ** rng.uniform(-3, 3)
        A = B @ B.T
        v = np.zeros(3)
        lam = _top_eig(A, 3, v)
        ref = np.linalg.eigvalsh(A)[-1]
        assert abs(lam - ref) <= 1e-12 * ref
        assert np.linalg.norm(A @ v - lam * v) <= 1e-10 * ref


def test_law_bounds_are_below_the_exact_union():
    """Every pool bound at a new belief is <= that belief's exact SDP value (a law with exactly
    its moments), and the pool's laws sit inside their obstacles."""
    obs = _boxes()
    sdp = PreparedUnionSDP(obs, 2)
    pool = LawPool(sdp.k, len(sdp._kept))
    rng = np.random.default_rng(1)
    hits = 0
    centre = np.array([-0.3, 0.6])
    for _ in range(150):
        mean = centre + rng.normal(0, 0.08, 2)
        A = rng.normal(0, 1, (2, 2))
        cov = 0.04**2 * (A @ A.T + 0.3 * np.eye(2))
        sol = sdp.solve(mean, cov)
        if sol.status not in ("Solved", "AlmostSolved"):
            continue
        V = sdp.V
        lb = pool.bound(V.T @ mean, V.T @ cov @ V, 1.0)  # alpha = 1: the full search
        assert lb <= sol.value + 1e-7, (lb, sol.value)
        hits += lb > 0.9 * sol.value
        if sdp.last_law is not None:
            pts, mass = sdp.last_law
            for j, (_, _, _, bk) in enumerate(sdp._kept):
                if mass[j] > 0:
                    assert np.all(sdp._RV[j] @ pts[j] <= bk)
            assert mass.sum() == pytest.approx(sol.value, abs=1e-6)
            pool.add(pts, mass)
    assert hits > 10, "the pool must come close to the exact value for this test to mean anything"


def test_law_bound_python_twin_agrees():
    obs = _boxes()
    sdp = PreparedUnionSDP(obs, 2)
    pool = LawPool(sdp.k, len(sdp._kept), capacity=8)
    rng = np.random.default_rng(2)
    for _ in range(8):
        sdp.solve(np.array([-0.3, 0.6]) + rng.normal(0, 0.05, 2), 0.03**2 * np.eye(2))
        pool.add(*sdp.last_law)
    mean, cov = np.array([-0.25, 0.62]), 0.035**2 * np.eye(2)
    fast = pool.bound(mean, cov, 1.0)
    py = getattr(law_bound, "py_func", law_bound)
    slow = py(pool.pts, pool.mass, pool.size, (pool._next - 1) % pool.capacity, mean, cov, 1.0)
    assert fast == pytest.approx(slow, rel=1e-12)


def test_law_refusals_and_early_stops_do_not_change_decisions(paper):
    """Refusing by an earlier SDP's law and stopping an SDP once its iterate proves the decision
    only save work: the same tree as solving every open belief's SDP to the end."""
    a = Planner(paper, PlannerOptions(seed=2))
    b = Planner(paper, PlannerOptions(seed=2))
    b.checker._laws = None  # never refuse by a law
    b.checker.early = False  # every SDP solved to the end
    a.run(termination=IterationLimit(400))
    b.run(termination=IterationLimit(400))
    assert a.checker.refuted > 0 and b.checker.refuted == 0
    assert b.checker.sdp_solves > a.checker.sdp_solves
    n = a.tree.n
    assert n == b.tree.n > 50
    np.testing.assert_array_equal(a.tree.parent[:n], b.tree.parent[:n])
    np.testing.assert_array_equal(a.tree.means[:n], b.tree.means[:n])


def test_early_decisions_are_proved_and_agree_with_the_exact_sdp():
    """solve(..., alpha) stops when the iterates decide; each early decision carries its proof
    (a certificate with bound <= alpha, or a law of mass > alpha) and agrees with the full solve."""
    obs = _boxes()
    early, full = PreparedUnionSDP(obs, 2), PreparedUnionSDP(obs, 2)
    rng = np.random.default_rng(4)
    alpha = 0.05
    seen = set()
    for _ in range(120):
        mean = np.array([-0.3, 0.55]) + rng.normal(0, 0.1, 2)
        A = rng.normal(0, 1, (2, 2))
        cov = 0.045**2 * (A @ A.T + 0.3 * np.eye(2))
        exact = full.solve(mean, cov)
        if exact.status not in ("Solved", "AlmostSolved") or exact.value >= 1.0:
            continue
        sol = early.solve(mean, cov, alpha)
        seen.add(sol.status)
        assert (sol.value <= alpha) == (exact.value <= alpha), (sol.status, sol.value, exact.value)
        Om = np.block([[cov + np.outer(mean, mean), mean[:, None]], [mean[None, :], np.ones((1, 1))]])
        bound = float(np.trace(sol.M @ Om))
        assert bound >= exact.value - 1e-7  # sol.M is a valid certificate
        if sol.status == "Certified":
            assert bound <= alpha + 1e-12 and sol.value >= exact.value - 1e-9
        if sol.status == "Refuted":
            assert alpha < sol.value <= exact.value + 1e-8
    assert {"Certified", "Refuted"} <= seen
