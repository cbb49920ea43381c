"""The compiled edge-check kernel against the numpy reference."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import ndtri

import ofdr
from ofdr.belief.propagator import EdgeBeliefs
from ofdr.options import PlannerOptions
from ofdr.planning.planner import Planner
from ofdr.risk import kernels

needs_numba = pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="numba not installed")


def test_ndtri_matches_scipy():
    p = np.geomspace(1e-300, 0.5, 400)
    ours = np.array([kernels._ndtri(float(x)) for x in p])
    np.testing.assert_allclose(ours, ndtri(p), rtol=1e-13, atol=1e-14)
    q = np.linspace(0.5, 1 - 1e-9, 200)
    np.testing.assert_allclose([kernels._ndtri(float(x)) for x in q], ndtri(q), rtol=1e-8, atol=1e-12)


@needs_numba
@pytest.mark.parametrize("mode", ["det", "cc", "dr"])
@pytest.mark.parametrize("alloc", ["optimal", "uniform", "per-obstacle"])
@pytest.mark.parametrize("scenario", ["paper", "paper-uncertain"])
def test_kernel_equals_numpy_on_random_edges(mode, alloc, scenario):
    sc = ofdr.scenarios.get(scenario)
    fast = Planner(sc, PlannerOptions(mode=mode, risk_allocation=alloc, risk_bound="face", kernel="numba"))
    ref = Planner(sc, PlannerOptions(mode=mode, risk_allocation=alloc, risk_bound="face", kernel="numpy"))
    assert fast.checker.kernel == "numba" and ref.checker.kernel == "numpy"
    rng = np.random.default_rng(0)
    n = 600
    starts = np.tile(fast.model.prior_mean, (n, 1))
    starts[:, :2] = rng.uniform([-1.2, -0.1], [1.2, 2.1], size=(n, 2))
    starts[:, 2:4] = rng.normal(0, 0.3, (n, 2))
    targets = starts[:, :2] + rng.uniform(-0.25, 0.25, size=(n, 2))
    keys = rng.integers(0, 8, size=n) * fast.T
    _, a = fast.steer_and_check(starts, keys, targets)
    _, b = ref.steer_and_check(starts, keys, targets)
    np.testing.assert_array_equal(a.feasible, b.feasible)
    np.testing.assert_array_equal(a.step_ok, b.step_ok)
    np.testing.assert_array_equal(a.inside_workspace, b.inside_workspace)
    np.testing.assert_allclose(a.risk, b.risk, rtol=1e-12, atol=1e-15)
    ok = a.step_ok.all(axis=1) & a.inside_workspace
    np.testing.assert_array_equal(a.segment_ok[ok], b.segment_ok[ok])
    assert 0 < a.feasible.sum() < n, "the batch must mix feasible and infeasible edges"


@needs_numba
def test_kernel_plans_the_same_tree():
    for mode in ("cc", "dr"):
        a = ofdr.plan("paper", mode=mode, risk_allocation="per-obstacle", iterations=400, kernel="numba")
        b = ofdr.plan("paper", mode=mode, risk_allocation="per-obstacle", iterations=400, kernel="numpy")
        assert a.n_nodes == b.n_nodes
        np.testing.assert_array_equal(a.tree.parent, b.tree.parent)
        np.testing.assert_allclose(a.tree.means, b.tree.means)


def test_numpy_kernel_is_used_without_numba(monkeypatch):
    monkeypatch.setattr(kernels, "HAVE_NUMBA", False)
    pl = Planner(ofdr.scenarios.paper(), PlannerOptions(mode="dr"))
    assert pl.checker.kernel == "numpy"
    with pytest.raises(ofdr.OptionError, match="numba"):
        PlannerOptions(kernel="numba")


def _mixed_scenario():
    from ofdr.problem.geometry import ConvexPolygon
    from ofdr.problem.scenario import Obstacle

    base = ofdr.scenarios.paper()
    tri = ConvexPolygon.from_vertices([[0.3, 0.6], [0.8, 0.7], [0.5, 1.1]], "tri")
    pent = ConvexPolygon.from_vertices(
        [[-0.5 + 0.25 * np.cos(a), 1.4 + 0.25 * np.sin(a)] for a in np.linspace(0, 2 * np.pi, 6)[:-1]],
        "pent")
    return base.replace(name="mixed", obstacles=(Obstacle(tri, "tri"), Obstacle(pent, "pent")))


@pytest.mark.parametrize("mode", ["cc", "dr"])
def test_mixed_face_counts_plan_and_validate(mode):
    sc = _mixed_scenario()
    kinds = ["numpy"] + (["numba"] if kernels.HAVE_NUMBA else [])
    res = {k: ofdr.plan(sc, mode=mode, iterations=400, seed=3, kernel=k) for k in kinds}
    ref = res["numpy"]
    for r in res.values():
        assert r.n_nodes == ref.n_nodes
        np.testing.assert_allclose(r.tree.means, ref.tree.means)
    assert ref.n_nodes > 50
    empty = ofdr.plan(sc.replace(obstacles=()), mode=mode, iterations=200, seed=3)
    assert empty.n_nodes > ref.n_nodes * 0.5 and empty.goal_reached


@needs_numba
def test_length_kernel_equals_numpy():
    sc = ofdr.scenarios.paper()
    fast = Planner(sc, PlannerOptions(kernel="numba"))
    ref = Planner(sc, PlannerOptions(kernel="numpy"))
    assert fast.edge_cost._length_kernel is not None and ref.edge_cost._length_kernel is None
    m = np.random.default_rng(2).normal(size=(40, 6, 4))
    edges = EdgeBeliefs(m, np.zeros((40, 6), dtype=int))
    np.testing.assert_allclose(fast.edge_cost(edges, m[:, -1, :2]), ref.edge_cost(edges, m[:, -1, :2]),
                               rtol=1e-13)


@needs_numba
@pytest.mark.parametrize("scenario,walls",
                         [("paper", "mean"), ("paper", "risk"), ("paper-uncertain", "mean")])
def test_union_kernel_equals_its_python_twin(monkeypatch, scenario, walls):
    """The compiled union screen of whole edges (steps and between steps) against the same code
    run as plain Python (every inner function too)."""
    from ofdr.risk.union import screen

    sc = ofdr.scenarios.get(scenario).replace(root="stationary")
    pl = Planner(sc, PlannerOptions(walls=walls))
    rng = np.random.default_rng(1)
    n = 200
    starts = np.tile(pl.model.prior_mean, (n, 1))
    starts[:, :2] = rng.uniform([-1.2, -0.1], [1.2, 2.1], size=(n, 2))
    starts[:, 2:4] = rng.normal(0, 0.3, (n, 2))
    edges = pl.propagator.propagate(starts, rng.integers(0, 8, size=n) * pl.T,
                                    starts[:, :2] + rng.uniform(-0.25, 0.25, size=(n, 2)))
    args = (np.ascontiguousarray(edges.means), edges.keys.astype(np.int64), pl.checker._relcov(),
            pl.checker._union_problem, True)
    fast = kernels.union_check_kernel(*args)
    monkeypatch.setattr(kernels, "_screen_belief", kernels._screen_belief.py_func)
    monkeypatch.setattr(kernels, "union_screen_steps", kernels.union_screen_steps.py_func)
    monkeypatch.setattr(kernels, "union_screen_between", kernels.union_screen_between.py_func)
    monkeypatch.setattr(kernels, "obstacle_bounds_n", screen._obstacle_bounds_n)
    monkeypatch.setattr(kernels, "anchor_bound_n", screen._anchor_bound_n)
    slow = kernels.union_check_kernel.py_func(*args)
    for a, b in zip(fast, slow, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)
    methods = set(np.unique(fast[3]).tolist())
    assert {kernels.M_SUMMED, kernels.M_SINGLE} <= methods, methods
