"""Planner properties: subtree invariant after rewiring, monotone costs, reproducibility."""

from __future__ import annotations

import numpy as np
import pytest

import ofdr
from ofdr.options import PlannerOptions
from ofdr.planning.planner import Planner


def _run(scenario, callback=None, **kw):
    pl = Planner(scenario, PlannerOptions(**kw))
    pl.run(callback)
    return pl


def _check_tree_invariants(pl: Planner) -> None:
    """Every stored belief equals a fresh propagation from the root along its current path,
    every edge is feasible, depths, costs and child lists are consistent."""
    t = pl.tree
    fresh = np.zeros((t.n, pl.T + 1, pl.env.nz))
    fresh[0] = t.means[0]
    cost = np.zeros(t.n)
    for i in range(1, t.n):
        path = t.path_to(i)
        assert t.depth[i] == len(path) - 1
        m = t.means[0, -1][None]
        c = 0.0
        for d, q in enumerate(path[1:]):
            means, chk = pl._steer_check(m, t.target[q][None], np.array([d]))
            assert chk.feasible[0], f"node {q} infeasible on its current path"
            c += pl.edge_costs(means, t.target[q][None], np.array([d]))[0]
            m = means[:, -1]
        fresh[i] = means[0]
        cost[i] = c
    np.testing.assert_allclose(t.means[: t.n], fresh, atol=1e-9)
    np.testing.assert_allclose(t.cost[: t.n], cost, rtol=1e-9, atol=1e-9)
    for i in range(t.n):
        for c in t.children[i]:
            assert t.parent[c] == i
    assert sum(len(c) for c in t.children) == t.n - 1
    goal = pl.scenario.goal.contains(t.means[: t.n, -1][:, :2])
    np.testing.assert_array_equal(t.in_goal[: t.n], goal)
    assert pl.goal_nodes == set(np.flatnonzero(goal).tolist())


@pytest.mark.parametrize("mode,alloc,cost,iters", [("det", "optimal", "length", 300),
                                                   ("dr", "per-obstacle", "length", 700),
                                                   ("cc", "optimal", "lqg", 300)])
def test_subtree_invariant_after_rewiring(paper, mode, alloc, cost, iters):
    pl = _run(paper, mode=mode, risk_allocation=alloc, edge_cost=cost, iterations=iters, seed=3)
    assert pl.stats.rewires_accepted > 0, "the test must exercise rewiring"
    assert pl.tree.n > 50
    _check_tree_invariants(pl)


def test_costs_never_rise(paper):
    snapshots = []

    def cb(it, pl):
        snapshots.append(pl.tree.cost[: pl.tree.n].copy())

    pl = _run(paper, callback=cb, mode="det", iterations=300, seed=1)
    assert pl.stats.rewires_accepted > 0
    for a, b in zip(snapshots, snapshots[1:], strict=False):
        assert np.all(b[: a.size] <= a + 1e-12)
    h = [c for _, c in pl.stats.best_cost_history]
    assert h and all(y < x for x, y in zip(h, h[1:], strict=False))


def test_rejected_rewires_are_counted(paper):
    pl = _run(paper, mode="dr", risk_allocation="per-obstacle", iterations=600, seed=0)
    st = pl.stats
    assert st.rewires_tried == (st.rewires_accepted + st.rewires_rejected_infeasible
                                + st.rewires_rejected_cost)


def test_same_seed_same_tree_different_seed_different_tree(paper):
    a = _run(paper, mode="cc", iterations=150, seed=7)
    b = _run(paper, mode="cc", iterations=150, seed=7)
    c = _run(paper, mode="cc", iterations=150, seed=8)
    assert a.tree.n == b.tree.n
    np.testing.assert_array_equal(a.tree.means[: a.tree.n], b.tree.means[: b.tree.n])
    np.testing.assert_array_equal(a.tree.parent[: a.tree.n], b.tree.parent[: b.tree.n])
    assert c.tree.n != a.tree.n or not np.array_equal(c.tree.target[: c.tree.n], a.tree.target[: a.tree.n])


def test_det_reaches_goal_and_path_is_collision_free(paper):
    res = ofdr.plan(paper, mode="det", iterations=1200, seed=0)
    assert res.goal_reached
    assert res.path.min_clearance > 0
    assert paper.goal.contains(res.path.mean[-1, :2])


def test_more_uncertainty_aware_modes_keep_further_away(paper):
    """Min clearance of the best path grows det < dr (per-obstacle, which reaches the goal)."""
    det = ofdr.plan(paper, mode="det", iterations=1200, seed=0)
    dr = ofdr.plan(paper, mode="dr", risk_allocation="per-obstacle", iterations=1200, seed=0)
    assert det.goal_reached and dr.goal_reached
    assert dr.path.min_clearance > det.path.min_clearance
    assert dr.path.cost > det.path.cost


def test_unconditioned_root_is_explained(paper):
    res = ofdr.plan(paper.replace(root="prior"), mode="dr", iterations=20)
    assert not res.goal_reached and res.n_nodes == 1
    assert "root belief is infeasible" in res.message and "obstacle" in res.message


def test_stuck_root_is_explained(paper):
    res = ofdr.plan(paper, mode="dr", iterations=50)
    assert not res.goal_reached and res.n_nodes == 1
    # The paper's DR-with-sum case: names the bottleneck obstacle and the bound against alpha.
    assert "no edge from the root was feasible" in res.message
    assert "largest O3" in res.message and "> alpha 0.05" in res.message


def test_callback_stop_and_time_budget(paper):
    res = ofdr.plan(paper, mode="det", iterations=1000, callback=lambda it, pl: it >= 10)
    assert res.interrupted and res.planner.stats.iterations == 10
    res = ofdr.plan(paper, mode="det", iterations=10**6, time_budget=0.2)
    assert res.planner.stats.iterations < 10**6


@pytest.mark.parametrize("kw", [dict(metric="euclidean"), dict(near="knearest"),
                                dict(mode="dr", risk_bound="polytope"), dict(max_step=None),
                                dict(mu_max=5.0), dict(rewire=False)])
def test_options_plan_consistent_trees(one_obstacle, kw):
    kw = {"mode": "cc", **kw}
    pl = _run(one_obstacle, iterations=150, seed=2, **kw)
    assert pl.tree.n > 5
    _check_tree_invariants(pl)


def test_polytope_bound_is_less_conservative(one_obstacle):
    """The exact polytope bound never exceeds the face bound, so every step that passes under
    the face bound passes under the polytope bound (same edges, same depths)."""
    face = Planner(one_obstacle, PlannerOptions(mode="dr"))
    poly = Planner(one_obstacle, PlannerOptions(mode="dr", risk_bound="polytope"))
    rng = np.random.default_rng(4)
    n = 400
    starts = np.c_[rng.uniform([-1.0, -0.2], [1.0, 1.8], size=(n, 2)), np.zeros((n, 2))]
    targets = starts[:, :2] + rng.uniform(-0.2, 0.2, size=(n, 2))
    depth = rng.integers(1, 6, size=n)
    a = face._steer_check(starts, targets, depth)[1]
    b = poly._steer_check(starts, targets, depth)[1]
    assert np.all(b.risk <= a.risk + 1e-12)
    assert np.all(b.step_ok >= a.step_ok)
    assert (b.step_ok & ~a.step_ok).any(), "the polytope bound must accept some step the face bound refuses"


def test_incremental_best_equals_brute_force(paper):
    def cb(it, pl):
        t = pl.tree
        ids = np.flatnonzero(t.in_goal[: t.n])
        if ids.size:
            c = t.cost[ids]
            expect = int(ids[np.flatnonzero(c == c.min())[0]])
            assert pl.best_node() == expect
        else:
            assert pl.best_node() is None

    pl = _run(paper, callback=cb, mode="det", iterations=600, goal_bias=0.3, seed=4)
    assert pl.best_node() is not None



def test_plan_accepts_none_as_a_value(paper):
    """``max_step=None`` (no truncation) given to ofdr.plan reaches the planner and overrides the
    0.2 m default (it used to be dropped as "not given")."""
    free = ofdr.plan(paper, mode="det", iterations=60, seed=1, max_step=None)
    trunc = ofdr.plan(paper, mode="det", iterations=60, seed=1)
    assert free.planner.options.max_step is None and trunc.planner.options.max_step == 0.2
    n = min(free.n_nodes, trunc.n_nodes)
    assert not np.array_equal(free.planner.tree.target[:n], trunc.planner.tree.target[:n])
