"""The compiled iteration (ofdr.planning.compiled) against the Python loop, the reference.

Same seed, same options: the same tree — node for node (parents, depths, children order), costs
and means to rounding, the same risk records, counters and best-cost history — for every mode,
bound, allocation and scenario, and for the options that change the loop's control flow.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import ofdr
from ofdr.options import PlannerOptions
from ofdr.planning import compiled
from ofdr.planning.planner import Planner
from ofdr.planning.termination import IterationLimit
from ofdr.risk.kernels import HAVE_NUMBA

needs_numba = pytest.mark.skipif(not HAVE_NUMBA, reason="numba not installed")


def _assert_same_tree(a: Planner, b: Planner, same_keys: bool = True) -> None:
    """``a`` the Python loop's planner, ``b`` the compiled one's. Per-edge covariances (nonlinear
    robots) live at other rows of the store in the two loops: their values are compared instead."""
    ta, tb = a.tree, b.tree
    assert ta.n == tb.n
    n = ta.n
    if not same_keys:
        sa, sb = a.propagator.store, b.propagator.store
        for name in ("Pi", "S", "L"):
            np.testing.assert_array_equal(getattr(sa, name)[ta.keys[:n]], getattr(sb, name)[tb.keys[:n]],
                                          err_msg=name)
    names = ("parent", "depth", "keys", "in_goal", "step_method")
    for name in names if same_keys else tuple(x for x in names if x != "keys"):
        np.testing.assert_array_equal(getattr(ta, name)[:n], getattr(tb, name)[:n], err_msg=name)
    # Both loops run the same compiled arithmetic (means, lengths, checks, the same SDP inputs):
    # every number is bit-identical, not only the decisions.
    for name in ("cost", "edge_cost", "means", "target", "step_risk"):
        np.testing.assert_array_equal(getattr(ta, name)[:n], getattr(tb, name)[:n], err_msg=name)
    assert [ta.children(i) for i in range(n)] == [tb.children(i) for i in range(n)]
    assert a.goal_nodes == b.goal_nodes and a.best_node() == b.best_node()
    sa, sb = a.stats.to_dict(), b.stats.to_dict()
    for key in ("iterations", "nearest_infeasible", "nodes_added", "rewires_tried", "rewires_accepted",
                "rewires_rejected_infeasible", "rewires_rejected_cost", "stop_reason", "sdp_solves",
                "certified"):
        assert sa[key] == sb[key], key
    # The compiled loop leaves out edges that cannot matter (see its module doc).
    assert 0 < sb["edges_propagated"] <= sa["edges_propagated"]
    assert sb["edges_checked"] <= sa["edges_checked"]
    ha, hb = sa["best_cost_history"], sb["best_cost_history"]
    assert [i for i, _ in ha] == [i for i, _ in hb]
    assert [c for _, c in ha] == [c for _, c in hb]


def _pair(scenario: str, iterations: int, **kw) -> tuple[Planner, Planner]:
    sc = ofdr.scenarios.get(scenario)
    opts = PlannerOptions(iterations=iterations, **kw)
    ref = Planner(sc, opts, loop="python")
    fast = Planner(sc, opts, loop="compiled")
    assert ref.loop == "python" and fast.loop == "compiled"
    ref.run()
    fast.run()
    assert ref.stats.loop == "python" and fast.stats.loop == "compiled"
    return ref, fast


CASES = [
    ("paper", 700, dict(mode="det")),
    ("paper", 700, dict(mode="cc")),
    ("paper", 700, dict(mode="dr", risk_bound="face", alpha=0.3)),  # summed bounds: stuck at 0.05
    ("paper", 700, dict(mode="dr", risk_bound="face", risk_allocation="uniform", alpha=0.3)),
    ("paper", 700, dict(mode="dr", risk_allocation="per-obstacle")),
    ("paper", 700, dict(mode="cc", risk_allocation="per-obstacle", near="knearest")),
    ("paper", 700, dict(mode="dr")),  # the union bound, the default
    ("paper", 500, dict(mode="dr", between_steps=0, metric="euclidean")),
    ("paper", 400, dict(mode="dr", alpha=0.1, seed=4)),
    ("paper", 600, dict(mode="det", metric="euclidean", max_step=None, goal_bias=0.3, seed=1)),
    ("paper", 600, dict(mode="dr", risk_allocation="per-obstacle", rewire=False, seed=2)),
    ("paper", 600, dict(mode="cc", mu_max=0.5, seed=3)),
    ("paper-code", 500, dict(mode="det", seed=1)),  # its prior root: cc and dr stay at the root
    ("crossing", 500, dict(mode="cc", seed=2)),
    ("crossing", 300, dict(mode="dr", seed=2)),
    ("paper-uncertain", 400, dict(mode="dr", risk_allocation="per-obstacle", seed=1)),
    ("paper-uncertain", 400, dict(mode="det", seed=0)),
    ("paper-uncertain", 60, dict(mode="dr", seed=0)),  # union with estimated obstacles: 12-D SDPs
]


@needs_numba
@pytest.mark.parametrize("scenario,iterations,kw", CASES,
                         ids=[f"{c[0]}-{'-'.join(f'{k}={v}' for k, v in c[2].items())}" for c in CASES])
def test_compiled_loop_grows_the_python_loops_tree(scenario, iterations, kw):
    ref, fast = _pair(scenario, iterations, **kw)
    assert ref.tree.n > 1
    _assert_same_tree(ref, fast)


NONLINEAR_CASES = [
    ("unicycle", 200, dict()),  # the scenario's own planner: dr, the union bound, EKF
    ("unicycle", 200, dict(estimator="ukf", seed=1)),
    ("unicycle", 200, dict(mode="dr", risk_bound="face", risk_allocation="per-obstacle", seed=2)),
    ("unicycle", 200, dict(mode="cc", near="knearest", seed=3)),
    ("unicycle", 200, dict(mode="det", metric="euclidean", rewire=False, seed=4)),
    ("diffdrive", 200, dict(seed=5)),
    ("car", 150, dict(seed=1)),
    ("car", 100, dict(estimator="ukf", walls="risk", seed=2)),
    ("flytrap", 120, dict(mode="dr", risk_bound="face", alpha=0.2)),
]


@needs_numba
@pytest.mark.parametrize("scenario,iterations,kw", NONLINEAR_CASES,
                         ids=[f"{c[0]}-{'-'.join(f'{k}={v}' for k, v in c[2].items())}"
                              for c in NONLINEAR_CASES])
def test_compiled_loop_grows_the_python_loops_tree_for_nonlinear_robots(scenario, iterations, kw):
    """Per-edge EKF/UKF beliefs in the compiled loop: the same tree, the same covariances."""
    from ofdr.api import resolve_options

    sc = ofdr.scenarios.get(scenario)
    opts = resolve_options(sc, iterations=iterations, **kw)
    ref, fast = Planner(sc, opts, loop="python"), Planner(sc, opts, loop="compiled")
    ref.run()
    fast.run()
    assert ref.tree.n > 10 and fast.stats.loop == "compiled"
    _assert_same_tree(ref, fast, same_keys=False)


@needs_numba
def test_nonlinear_rows_in_the_store_are_each_nodes_edge_re_propagated():
    """Every node owns its edge's rows in the compiled loop (a rewire writes them again): each
    node's rows equal its edge propagated afresh from its parent's end, by the Python API."""
    from ofdr.api import resolve_options

    sc = ofdr.scenarios.get("unicycle")
    pl = Planner(sc, resolve_options(sc, iterations=300, seed=1), loop="compiled")
    pl.run()
    t, st = pl.tree, pl.propagator.store
    n = t.n
    assert pl.stats.rewires_accepted > 0  # rows were written again in place
    own = t.keys[1:n, 1:].ravel()
    assert np.unique(own).size == own.size and own.max() < st.size  # disjoint, within the store
    for i in range(1, n):
        p = int(t.parent[i])
        assert t.keys[i, 0] == t.keys[p, -1]
        e = pl.propagator.propagate(t.means[p, -1][None], t.keys[p, -1:], t.target[i])
        np.testing.assert_array_equal(e.means[0], t.means[i])
        np.testing.assert_allclose(st.Pi[e.keys[0, 1:]], st.Pi[t.keys[i, 1:]], rtol=0, atol=0)


@needs_numba
def test_same_tree_with_walls_as_risk_and_a_stationary_root():
    sc = ofdr.scenarios.get("paper").replace(root="stationary")
    opts = PlannerOptions(iterations=500, seed=1)
    ref, fast = Planner(sc, opts, loop="python"), Planner(sc, opts, loop="compiled")
    ref.run()
    fast.run()
    assert ref.stats.sdp_solves > 0
    _assert_same_tree(ref, fast)


@needs_numba
def test_growth_of_tree_store_and_grid_does_not_change_the_tree():
    """2500 det iterations: tree rows grown twice, the grid rebuilt five times, deep rewires."""
    ref, fast = _pair("paper", 2500, mode="det", seed=6)
    assert fast.tree.n > 2048 and fast._compiled.grid.rebuilds >= 5
    _assert_same_tree(ref, fast)


@needs_numba
def test_per_iteration_callback_and_chunks_give_the_same_tree():
    sc = ofdr.scenarios.get("paper")
    opts = PlannerOptions(mode="dr", risk_allocation="per-obstacle", iterations=400, seed=8)
    a, b = Planner(sc, opts, loop="compiled"), Planner(sc, opts, loop="compiled")
    calls = []
    a.run(callback=lambda it, pl: calls.append(it))  # one compiled iteration per call
    b.run()
    assert calls == list(range(1, 401))
    _assert_same_tree(a, b)
    # Two runs of 200 iterations continue where the first stopped.
    c = Planner(sc, dataclasses.replace(opts, iterations=200), loop="compiled")
    c.run()
    c.run()
    assert c.tree.n == b.tree.n
    np.testing.assert_array_equal(c.tree.parent[: c.tree.n], b.tree.parent[: b.tree.n])


def _check_tree_invariants(pl: Planner) -> None:
    t = pl.tree
    n = t.n
    for i in range(n):
        assert sorted(t.children(i)) == np.flatnonzero(t.parent[:n] == i).tolist()
    for i in range(1, n):
        p = t.parent[i]
        assert t.depth[i] == t.depth[p] + 1
        np.testing.assert_allclose(t.means[i, 0], t.means[p, -1], atol=1e-12)
        assert t.cost[i] == pytest.approx(t.cost[p] + t.edge_cost[i], rel=1e-12)
    # The grid holds every node at its current terminal mean.
    g = pl._compiled.grid
    assert g.n == n
    np.testing.assert_allclose(g.arrays.coords[:n], pl._coords(t.means[:n, -1]), atol=1e-12)
    for i in range(0, n, 5):
        assert g.nearest(g.arrays.coords[i], t.means[i, -1, pl.pos]) == i


@needs_numba
def test_stop_by_progress_and_by_time_budget_leave_a_valid_tree():
    sc = ofdr.scenarios.get("paper")
    pl = Planner(sc, PlannerOptions(mode="cc", iterations=10**6, seed=1), loop="compiled")
    seen = []

    def progress(it, planner):
        seen.append(it)
        return it >= 300

    pl.run(progress=progress)
    assert pl.stats.stop_reason == "stop-request" and pl.interrupted
    assert 300 <= pl.stats.iterations < 10**6 and seen == sorted(seen)
    _check_tree_invariants(pl)
    tb = Planner(sc, PlannerOptions(mode="cc", iterations=10**7, time_budget=0.3, seed=1), loop="compiled")
    tb.run()
    assert tb.stats.stop_reason == "time_budget" and 0 < tb.stats.iterations < 10**7
    _check_tree_invariants(tb)


@needs_numba
def test_ctrl_c_during_an_sdp_ends_the_run_with_every_edge_decided():
    sc = ofdr.scenarios.get("paper")
    pl = Planner(sc, PlannerOptions(iterations=3000, seed=0), loop="compiled")
    orig = pl.checker.exact_decisions
    calls = [0]

    def interrupted(*args, **kw):
        calls[0] += 1
        if calls[0] == 40:
            raise KeyboardInterrupt
        return orig(*args, **kw)

    pl.checker.exact_decisions = interrupted
    pl.run()
    assert pl.stats.stop_reason == "stop-request" and pl.stats.iterations < 3000
    assert calls[0] == 40  # no exact decision after the request
    _check_tree_invariants(pl)
    # Every step stored is decided (no undecided method codes left in the tree).
    from ofdr.risk.kernels import M_PENDING, M_UNDECIDED

    meth = pl.tree.step_method[1 : pl.tree.n, 1:]
    assert not np.isin(meth, [M_UNDECIDED, M_PENDING]).any()


@needs_numba
def test_invariants_after_a_long_union_run():
    pl = Planner(ofdr.scenarios.get("paper"), PlannerOptions(iterations=1500, seed=3), loop="compiled")
    pl.run()
    assert pl.stats.rewires_accepted > 0
    _check_tree_invariants(pl)


@pytest.mark.parametrize("kw,why", [
    (dict(mode="dr", risk_bound="polytope", risk_allocation="per-obstacle"), "polytope"),
    (dict(mode="det", edge_cost="lqg"), "edge_cost"),
    (dict(mode="det", kernel="numpy"), "numpy"),
])
def test_unsupported_problems_run_the_python_loop(kw, why):
    sc = ofdr.scenarios.get("paper")
    pl = Planner(sc, PlannerOptions(iterations=5, **kw))
    assert pl.loop == "python"
    reason = compiled.supports(pl)
    assert reason is not None and (why in reason or not HAVE_NUMBA)
    with pytest.raises(ofdr.OptionError, match="compiled loop does not support"):
        Planner(sc, PlannerOptions(iterations=5, **kw), loop="compiled")


@needs_numba
def test_which_loop_auto_chooses(monkeypatch):
    """auto: compiled once cached (or with OFDR_COMPILE=foreground) for runs worth loading it;
    short runs in a fresh process and the first use take the Python loop (starting the
    background compilation on first use)."""
    sc = ofdr.scenarios.get("paper")
    started = []
    monkeypatch.setattr(compiled, "start_background_compile", lambda *a: started.append(1) or True)
    monkeypatch.setattr(compiled, "is_loaded", lambda *a: False)
    monkeypatch.setattr(compiled, "is_compiled", lambda *a: True)
    monkeypatch.setenv("OFDR_COMPILE", "background")
    assert Planner(sc, PlannerOptions(iterations=400)).loop == "compiled"
    assert Planner(sc, PlannerOptions(iterations=5)).loop == "python"
    assert Planner(sc, PlannerOptions(iterations=5, time_budget=1.0)).loop == "compiled"
    assert started == []
    monkeypatch.setattr(compiled, "is_compiled", lambda *a: False)  # first use
    assert Planner(sc, PlannerOptions(iterations=400)).loop == "python"
    assert started == [1]
    monkeypatch.setenv("OFDR_COMPILE", "foreground")
    assert Planner(sc, PlannerOptions(iterations=400)).loop == "compiled"
    monkeypatch.setattr(compiled, "is_loaded", lambda *a: True)
    assert Planner(sc, PlannerOptions(iterations=5)).loop == "compiled"
    pl = Planner(sc, PlannerOptions(iterations=5), loop="python")
    assert pl.loop == "python"
    pl.run(termination=IterationLimit(5))
    assert pl.stats.iterations == 5


def test_bad_loop_and_compile_mode_are_clear_errors(monkeypatch):
    sc = ofdr.scenarios.get("paper")
    with pytest.raises(ofdr.OptionError, match="loop: must be"):
        Planner(sc, PlannerOptions(iterations=5), loop="fast")
    if HAVE_NUMBA:
        monkeypatch.setattr(compiled, "is_loaded", lambda *a: False)  # a fresh process
        monkeypatch.setenv("OFDR_COMPILE", "fg")
        with pytest.raises(ofdr.OptionError, match="OFDR_COMPILE: must be background, foreground or off"):
            Planner(sc, PlannerOptions(iterations=400))


@needs_numba
def test_no_compiled_loop_when_numbas_jit_is_disabled(monkeypatch):
    import numba

    monkeypatch.setattr(numba.config, "DISABLE_JIT", True)
    pl = Planner(ofdr.scenarios.get("paper"), PlannerOptions(iterations=400))
    assert pl.loop == "python" and "JIT" in compiled.supports(pl)


@needs_numba
@pytest.mark.xdist_group("compile-marker")  # both delete the marker: one worker
def test_a_compiled_run_writes_the_marker_and_off_starts_nothing(monkeypatch):
    marker = compiled._marker()
    marker.unlink(missing_ok=True)
    pl = Planner(ofdr.scenarios.get("paper"), PlannerOptions(iterations=20), loop="compiled")
    pl.run()
    assert compiled.is_compiled()
    monkeypatch.setenv("OFDR_COMPILE", "off")
    assert compiled.start_background_compile() is False


@needs_numba
@pytest.mark.xdist_group("compile-marker")  # both delete the marker: one worker
def test_background_compile_writes_the_marker():
    """The first-use compilation runs in a detached process (one at a time) and leaves the
    marker that makes later planners take the compiled loop."""
    import time

    marker = compiled._marker()
    lock, log = marker.with_suffix(".lock"), marker.with_suffix(".log")
    for f in (marker, lock, marker.with_suffix(".failed")):
        f.unlink(missing_ok=True)
    assert not compiled.is_compiled()
    assert compiled.start_background_compile() is True
    assert compiled.is_compiling()  # the lock names the live compiling process
    assert compiled.start_background_compile() is False  # the lock: not twice
    deadline = time.time() + 600

    def done() -> bool:  # the signal: the marker, no lock, and the process's last line in its log
        return marker.exists() and not lock.exists() and log.exists() and \
            "the compiled planner loop is cached" in log.read_text()

    while not done() and time.time() < deadline:
        time.sleep(0.2)
    assert compiled.is_compiled() and not lock.exists() and not compiled.is_compiling()
    assert "the compiled planner loop is cached" in log.read_text()
