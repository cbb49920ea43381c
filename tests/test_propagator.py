"""The belief-propagator seam: a second propagator plugs in without touching the planner loop.

``PerEdgeLinearPropagator`` is the linear model without the depth cache and without the affine
mean map: it propagates every edge step by step and appends each edge's covariances to its store
under fresh keys, as a propagator whose covariances depend on the edge (an EKF) must. It gives
the same trees as the cached :class:`~ofdr.belief.linear.LinearPropagator`.
"""

from __future__ import annotations

import numpy as np
import pytest

import ofdr
from ofdr.belief.linear import ClosedLoopStep, LinearPropagator
from ofdr.belief.propagator import BeliefStore, EdgeBeliefs
from ofdr.options import PlannerOptions
from ofdr.planning.planner import Planner
from ofdr.results.result import build_result


class PerEdgeLinearPropagator:
    """Linear beliefs propagated edge by edge (no sharing of rows between edges)."""

    def __init__(self, scenario: ofdr.Scenario) -> None:
        ref = LinearPropagator(scenario)  # only for the model, gains and root belief
        self.model, self.horizon = ref.model, ref.horizon
        self.Kz, self.Fp, self.metric = ref.Kz, ref.Fp, ref.metric
        self.step = ClosedLoopStep(self.model)
        self.store = BeliefStore(self.model.nz, self.model.C.shape[0])
        nz = self.model.nz
        Pi0 = np.zeros((2 * nz, 2 * nz))
        Pi0[:nz, :nz] = ref.root_cov
        self.root_key = self.store.append(Pi0, ref.root_cov, ref.root_gain)
        self.root_mean = ref.root_mean
        self.edges_propagated = 0

    def propagate(self, start_means, start_keys, targets):
        m, T = self.model, self.horizon
        targets = np.atleast_2d(targets)
        N = max(start_means.shape[0], targets.shape[0])
        targets = np.broadcast_to(targets, (N, 2))
        start_means = np.broadcast_to(start_means, (N, m.nz))
        start_keys = np.broadcast_to(start_keys, (N,))
        means = np.zeros((N, T + 1, m.nz))
        keys = np.zeros((N, T + 1), dtype=np.intp)
        st = self.store
        for n in range(N):
            x, k = start_means[n].copy(), int(start_keys[n])
            means[n, 0], keys[n, 0] = x, k
            for j in range(T):
                u = self.Kz[j] @ x + self.Fp[j] @ targets[n]
                x = m.A @ x + m.B @ u
                Pi, S, L = self.step(st.Pi[k], st.S[k], self.Kz[j])
                k = st.append(Pi, S, L)
                means[n, j + 1], keys[n, j + 1] = x, k
        self.edges_propagated += N
        return EdgeBeliefs(means, keys)

    def policy(self, start_means, start_keys, targets):
        targets = np.atleast_2d(targets)
        N = max(len(start_keys), targets.shape[0])
        return (np.broadcast_to(self.Kz, (N,) + self.Kz.shape),
                np.einsum("tmk,nk->ntm", self.Fp, np.broadcast_to(targets, (N, 2))))


@pytest.mark.slow
@pytest.mark.parametrize("scenario,mode,kw", [
    ("paper", "cc", {}),
    ("paper", "dr", {"risk_allocation": "per-obstacle", "edge_cost": "lqg"}),
    ("paper-uncertain", "dr", {"risk_allocation": "per-obstacle", "risk_bound": "polytope"}),
])
def test_per_edge_propagator_plans_the_same_tree(scenario, mode, kw):
    sc = ofdr.scenarios.get(scenario)
    opts = PlannerOptions(mode=mode, iterations=250, seed=1, **kw)
    cached = Planner(sc, opts)
    per_edge = Planner(sc, opts, propagator=PerEdgeLinearPropagator(sc))
    cached.run()
    per_edge.run()
    a, b = build_result(cached), build_result(per_edge)
    assert per_edge.propagator.edges_propagated > 100 and a.stats["rewires_accepted"] > 0
    # The per-edge store really is per edge: far more rows than the depth cache.
    assert per_edge.propagator.store.size > 10 * cached.propagator.store.size
    assert a.n_nodes == b.n_nodes > 20
    np.testing.assert_array_equal(a.tree.parent, b.tree.parent)
    np.testing.assert_allclose(a.tree.means, b.tree.means, atol=1e-10)
    np.testing.assert_allclose(a.tree.cost, b.tree.cost, rtol=1e-10)
    np.testing.assert_allclose(a.tree.step_covs(), b.tree.step_covs(), atol=1e-14)
    assert a.goal_reached == b.goal_reached
    if a.path is not None:
        assert a.path.nodes == b.path.nodes
        for name in ("mean", "cov", "estimate_cov", "filter_cov", "K", "k", "L"):
            np.testing.assert_allclose(getattr(a.path, name), getattr(b.path, name), atol=1e-10, err_msg=name)


def test_store_keys_address_rows():
    st = BeliefStore(nz=2, n_meas=1, capacity=1)
    keys = [st.append(np.eye(4) * i, np.eye(2) * i, np.ones((2, 1)) * i) for i in range(5)]
    assert keys == list(range(5)) and st.size == 5
    np.testing.assert_array_equal(st.true_cov(np.array([3, 1])), np.stack([3 * np.eye(2), np.eye(2)]))
    np.testing.assert_array_equal(st.filter_cov(4), 4 * np.eye(2))
    np.testing.assert_array_equal(st.gain(2), 2 * np.ones((2, 1)))
