"""Planner properties: subtree invariant after rewiring, monotone costs, reproducibility."""

from __future__ import annotations

import numpy as np
import pytest

import ofdr
from ofdr.options import PlannerOptions
from ofdr.planning.planner import Planner
from ofdr.planning.termination import IterationLimit


def _run(scenario, callback=None, **kw):
    pl = Planner(scenario, PlannerOptions(**kw))
    pl.run(callback)
    return pl


def _check_tree_invariants(pl: Planner) -> None:
    """Every stored belief equals a fresh propagation from the root along its current path,
    every edge is feasible, depths, costs and child lists are consistent."""
    t = pl.tree
    fresh = np.zeros((t.n, pl.T + 1, pl.model.nz))
    fresh[0] = t.means[0]
    cost = np.zeros(t.n)
    root_key = pl.propagator.root_key
    for i in range(1, t.n):
        path = t.path_to(i)
        assert t.depth[i] == len(path) - 1
        m, k = t.means[0, -1][None], np.array([root_key])
        c = 0.0
        for q in path[1:]:
            edges, chk = pl.steer_and_check(m, k, t.target[q][None])
            assert chk.feasible[0], f"node {q} infeasible on its current path"
            c += pl.edge_cost(edges, t.target[q][None])[0]
            m, k = edges.terminal_means, edges.terminal_keys
        fresh[i] = edges.means[0]
        np.testing.assert_array_equal(t.keys[i], edges.keys[0])
        cost[i] = c
    np.testing.assert_allclose(t.means[: t.n], fresh, atol=1e-9)
    np.testing.assert_allclose(t.cost[: t.n], cost, rtol=1e-9, atol=1e-9)
    # Child lists are exactly the inverse of the parent array.
    for i in range(t.n):
        assert sorted(t.children(i)) == np.flatnonzero(t.parent[: t.n] == i).tolist()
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
    assert "root belief is infeasible" in res.message and "O3" in res.message
    face = ofdr.plan(paper.replace(root="prior"), mode="dr", risk_bound="face", iterations=20)
    assert "root belief is infeasible" in face.message and "obstacle O3" in face.message
    # no obstacles, only the walls (walls = 'risk'): the union's message names a wall
    walls = ofdr.plan(paper.replace(root="prior", obstacles=()), mode="dr", walls="risk", alpha=1e-3,
                      iterations=20)
    assert "root belief is infeasible" in walls.message and "wall" in walls.message


def test_stuck_root_is_explained(paper):
    res = ofdr.plan(paper, mode="dr", risk_bound="face", iterations=50)
    assert not res.goal_reached and res.n_nodes == 1
    # The paper's DR-with-sum case: names the bottleneck obstacle and the bound against alpha.
    assert "no edge from the root was feasible" in res.message
    assert "largest O3" in res.message and "> alpha 0.05" in res.message


def test_callback_stop_and_time_budget(paper):
    res = ofdr.plan(paper, mode="det", iterations=1000, callback=lambda it, pl: it >= 10)
    assert res.interrupted and res.stats["iterations"] == 10 and res.stats["stop_reason"] == "callback"
    res = ofdr.plan(paper, mode="det", iterations=10**6, time_budget=0.2)
    # Stopped by the budget (not by iterations), and not before it was spent.
    assert res.stats["stop_reason"] == "time_budget" and not res.interrupted
    assert res.planning_s >= 0.2
    res = ofdr.plan(paper, mode="det", iterations=7)
    assert res.stats["stop_reason"] == "iterations" and res.stats["iterations"] == 7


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
    face = Planner(one_obstacle, PlannerOptions(mode="dr", risk_bound="face"))
    poly = Planner(one_obstacle, PlannerOptions(mode="dr", risk_bound="polytope"))
    rng = np.random.default_rng(4)
    n = 400
    starts = np.c_[rng.uniform([-1.0, -0.2], [1.0, 1.8], size=(n, 2)), np.zeros((n, 2))]
    targets = starts[:, :2] + rng.uniform(-0.2, 0.2, size=(n, 2))
    depth = rng.integers(1, 6, size=n)
    a = face.steer_and_check(starts, depth * face.T, targets)[1]
    b = poly.steer_and_check(starts, depth * poly.T, targets)[1]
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
    assert free.options.max_step is None and trunc.options.max_step == 0.2
    n = min(free.n_nodes, trunc.n_nodes)
    assert not np.array_equal(free.tree.target[:n], trunc.tree.target[:n])


def _tree_state(pl: Planner) -> dict:
    t = pl.tree
    arrays = {name: getattr(t, name)[: t.n].copy() for name in t._ARRAYS}
    return {"arrays": arrays, "children": [t.children(i) for i in range(t.n)], "goal": set(pl.goal_nodes),
            "best": pl._best, "index": (pl.index.n, pl.index.points[: pl.index.n].copy())}


def _assert_same_state(a: dict, b: dict) -> None:
    for name, arr in a["arrays"].items():
        np.testing.assert_array_equal(arr, b["arrays"][name], err_msg=name)
    assert a["children"] == b["children"] and a["goal"] == b["goal"] and a["best"] == b["best"]
    assert a["index"][0] == b["index"][0]
    np.testing.assert_array_equal(a["index"][1], b["index"][1])


def test_rejected_rewire_leaves_the_tree_bit_identical(paper):
    """Every rejected re-parenting (infeasible subtree or a cost that would rise) changes nothing."""
    pl = Planner(paper, PlannerOptions(mode="dr", risk_allocation="per-obstacle", seed=3), loop="python")
    seen = {"rejected": 0, "accepted": 0}
    orig = pl._try_reparent

    def spy(*args):
        before = _tree_state(pl)
        ok = orig(*args)
        if not ok:
            _assert_same_state(before, _tree_state(pl))
            seen["rejected"] += 1
        else:
            seen["accepted"] += 1
        return ok

    pl._try_reparent = spy
    pl.run(termination=IterationLimit(700))
    assert seen["rejected"] > 0 and seen["accepted"] > 0, seen


def test_neighbour_index_matches_terminal_means_after_a_run(paper):
    """After adds and rewires, the index holds every node at its current terminal mean."""
    for metric in ("lqr", "euclidean"):
        pl = Planner(paper, PlannerOptions(mode="cc", seed=5, metric=metric), loop="python")
        pl.index.brute_max = 40  # exercise the KD-tree + buffer path, not only the scan
        pl.run(termination=IterationLimit(500))
        assert pl.stats.rewires_accepted > 0 and pl.index.rebuilds > 0
        n = pl.tree.n
        coords = pl._coords(pl.tree.means[:n, -1])
        assert pl.index.n == n
        np.testing.assert_allclose(pl.index.points[:n], coords, atol=1e-12)
        for i in range(0, n, 7):  # the queries find each node where it now is
            assert i in pl.index.within(coords[i], 1e-9)


def test_plan_takes_the_root_belief_as_a_keyword(paper):
    a = ofdr.plan(paper, root="stationary", mode="det", iterations=30)
    b = ofdr.plan(paper.replace(root="stationary"), mode="det", iterations=30)
    assert a.scenario.root == "stationary" == b.scenario.root
    np.testing.assert_array_equal(a.root_cov, b.root_cov)
    assert not np.array_equal(a.root_cov, ofdr.plan(paper, mode="det", iterations=30).root_cov)
    with pytest.raises(ofdr.ScenarioError, match="root"):
        ofdr.plan(paper, root="sideways", iterations=5)
