"""A plan's tree re-checked under other beliefs (``Planner.replay``, ``calibration.rechecked``):
the calibration's way to widen a plan's beliefs without a new search."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import ofdr
from ofdr.api import resolve_options
from ofdr.montecarlo.calibration import _policy, _same, calibrate, calibrated_plan, fly, rechecked
from ofdr.montecarlo.report import MonteCarloError
from ofdr.options import PlannerOptions
from ofdr.planning.planner import Planner
from ofdr.problem import builtin
from ofdr.results.result import build_result, extract_path


def _planned(name: str, iterations: int, **kw) -> tuple[Planner, PlannerOptions]:
    sc = builtin.get(name)
    opts = resolve_options(sc, iterations=iterations, seed=3, **kw)
    pl = Planner(sc, opts, loop="python")
    pl.run()
    return pl, opts


def _replayed(src: Planner, opts: PlannerOptions) -> Planner:
    pl = Planner(src.scenario, opts, loop="python")
    n = src.tree.n
    pl.replay(src.tree.parent[:n], src.tree.target[:n])
    return pl


@pytest.mark.parametrize(("name", "kw"), [("paper", {}), ("unicycle", {"belief_bound": "linearised"})])
def test_replay_under_the_same_beliefs_rebuilds_the_tree(name, kw):
    """Every edge of a finished tree passed its check when it was made (or re-made by a rewire):
    replayed under the same options it is kept, with the same beliefs and costs."""
    src, opts = _planned(name, 300, **kw)
    again = _replayed(src, opts)
    assert again.tree.n == src.tree.n
    np.testing.assert_allclose(np.sort(again.tree.cost[: again.tree.n]), np.sort(src.tree.cost[: src.tree.n]),
                               rtol=1e-12)
    a, b = build_result(src).path, build_result(again).path
    assert (a is None) == (b is None)
    if a is not None:
        assert b.cost == pytest.approx(a.cost, rel=1e-12)
        np.testing.assert_allclose(b.mean, a.mean, rtol=0, atol=1e-12)
        np.testing.assert_allclose(b.cov, a.cov, rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(b.K, a.K, rtol=1e-10, atol=1e-12)


def _node_with_target(pl: Planner, target: np.ndarray) -> int:
    hits = np.flatnonzero(np.all(pl.tree.target[: pl.tree.n] == target, axis=1))
    assert hits.size == 1
    return int(hits[0])


def test_replay_under_wider_ekf_beliefs_keeps_a_feasible_subtree_with_c_times_the_covariances():
    src, opts = _planned("unicycle", 600, belief_bound="linearised")
    kept = []
    for c in (1.0, 1.5, 3.0, 8.0):
        wide = _replayed(src, dataclasses.replace(opts, inflation=c))
        kept.append(wide.tree.n)
        t = wide.tree
        # the subtree: each kept node's parent is its parent in the source tree
        for j in range(1, t.n):
            here = _node_with_target(src, t.target[j])
            assert _node_with_target(src, t.target[t.parent[j]]) == src.tree.parent[here]
        best = wide.best_node()
        if best is None:
            continue
        p_wide = extract_path(wide, best)
        p_src = extract_path(src, _node_with_target(src, t.target[best]))
        # the EKF's recursions are homogeneous: the same path, c times every covariance, same policy
        np.testing.assert_allclose(p_wide.mean, p_src.mean, rtol=0, atol=1e-12)
        np.testing.assert_allclose(p_wide.cov[1:], c * p_src.cov[1:], rtol=1e-8, atol=1e-14)
        np.testing.assert_allclose(p_wide.K, p_src.K, rtol=1e-8, atol=1e-12)
        assert np.all(p_wide.risk <= opts.alpha * (1 + 1e-9))
    assert kept == sorted(kept, reverse=True) and kept[0] == src.tree.n and kept[-1] < kept[0]


def test_rechecked_keeps_the_search_and_the_calibration_uses_it():
    sc = builtin.get("unicycle")
    opts = resolve_options(sc, iterations=600, seed=2, belief_bound="linearised")
    first = ofdr.plan(sc, iterations=600, seed=2, belief_bound="linearised")
    wide = rechecked(sc, dataclasses.replace(opts, inflation=1.3), first)
    assert wide.stats["iterations"] == first.stats["iterations"] and wide.planning_s >= first.planning_s
    assert wide.options.inflation == 1.3 and wide.stats["rechecked_nodes"] <= first.tree.parent.size - 1
    # The premise of reusing a round's flights: the same path under wider EKF beliefs has the same
    # policy, so it flies the same states (bit for bit, same noise); its beliefs are 1.3 x wider.
    assert wide.path is not None and first.path is not None  # (this seed's path survives x1.3)
    np.testing.assert_array_equal(wide.path.mean, first.path.mean)  # the same path
    assert _same(_policy(first), _policy(wide))
    np.testing.assert_allclose(wide.path.cov[1:], 1.3 * first.path.cov[1:], rtol=1e-8, atol=1e-14)
    a, b = first.to_plan(), wide.to_plan()
    for x, y in zip(fly(a, 200, 9), fly(b, 200, 9), strict=True):
        np.testing.assert_array_equal(x, y)
    ca, cb = calibrate(a, 200, 9), calibrate(b, 200, 9, flown=fly(b, 200, 9))
    np.testing.assert_allclose(cb.ratio[1:], ca.ratio[1:] / 1.3, rtol=0.2)  # up to lost flights
    with pytest.raises(MonteCarloError, match="flown"):
        calibrate(b, 100, 9, flown=fly(b, 200, 9))
    # the calibrated plan: a later round re-checks the last tree before it searches again
    calls = []

    def once(o):
        calls.append(o.inflation)
        return ofdr.plan(sc, iterations=1500, seed=2, belief_bound="linearised", inflation=o.inflation)

    res = calibrated_plan(sc, resolve_options(sc, iterations=1500, seed=2), once)
    cal = res.calibration
    hows = [r["plan"] for r in cal["rounds"]]
    assert hows.count("planned") == cal["plans"] == len(calls)
    assert cal["rechecks"] >= hows.count("re-checked")
    # this seed: one search at c = 1, its tree re-checked wider, the same path judged on its flights
    rounds = [(r["plan"], r["flights"]) for r in cal["rounds"]]
    assert rounds == [("planned", "flown"), ("re-checked", "reused")]
    assert cal["certified"] and calls == [1.0]
    for before, after in zip(cal["rounds"], cal["rounds"][1:], strict=False):
        if after["flights"] == "reused":  # only a re-checked tree with the last round's policy
            assert after["plan"] == "re-checked" and after["seed"] == before["seed"]
        else:
            assert after["seed"] != before["seed"]
    assert res.options.inflation == cal["rounds"][-1]["inflation"]
    assert res.to_plan().steps == res.path.mean.shape[0] - 1  # the reader re-derives it


def test_require_certified_gives_exit_3_without_a_path_and_0_with_a_certified_plan(tmp_path, capsys):
    from ofdr.cli import main

    out = tmp_path / "none"
    assert main(["plan", "--scenario", "unicycle", "--iterations", "2", "--quiet", "--no-figure",
                 "--out", str(out), "--require-certified"]) == 3
    assert (out / "result.json").exists()  # written all the same
    assert main(["plan", "--scenario", "unicycle", "--iterations", "2", "--quiet", "--no-figure"]) == 0
    assert main(["plan", "--scenario", "unicycle", "--iterations", "1500", "--seed", "2", "--quiet",
                 "--no-figure", "--require-certified"]) == 0
    assert "beliefs: calibrated" in capsys.readouterr().out


def test_require_certified_gives_exit_3_for_a_path_whose_beliefs_are_not_certified(monkeypatch, capsys):
    from ofdr.cli import main
    from ofdr.montecarlo import calibration

    monkeypatch.setattr(calibration, "LOST_SHARE_OF_ALPHA", -1.0)  # no plan can be certified
    monkeypatch.setattr(calibration, "rollouts_to_certify", lambda alpha: 765)  # (its floor, as at 0.05)
    assert main(["plan", "--scenario", "unicycle", "--iterations", "1500", "--seed", "2", "--quiet",
                 "--no-figure", "--require-certified"]) == 3
    captured = capsys.readouterr()
    assert "goal" in captured.out and "NOT certified" in captured.err


def test_an_interrupted_re_check_keeps_the_last_plan(monkeypatch):
    from ofdr.montecarlo import calibration

    def stop(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(calibration, "rechecked", stop)
    res = ofdr.plan("unicycle", iterations=1500, seed=2)  # its first round is not certified
    assert res.goal_reached and res.interrupted and res.options.inflation == 1.0
    cal = res.calibration
    assert not cal["certified"] and "re-checked" in cal["note"] and len(cal["rounds"]) == 1


def test_a_surviving_ukf_path_keeps_its_policy_so_its_flights_are_the_same():
    """The UKF's planned covariances are not c x the linearised ones (its sigma points spread), but
    the nominal and the gains do not depend on c, and the online UKF flies with the true noise: a
    path that survives the re-check flies bit for bit as before."""
    sc = builtin.get("unicycle")
    opts = resolve_options(sc, iterations=600, seed=2, belief_bound="linearised", estimator="ukf")
    first = ofdr.plan(sc, iterations=600, seed=2, belief_bound="linearised", estimator="ukf")
    wide = rechecked(sc, dataclasses.replace(opts, inflation=1.3), first)
    assert first.path is not None and wide.path is not None  # (this seed's path survives x1.3)
    np.testing.assert_array_equal(wide.path.mean, first.path.mean)
    assert _same(_policy(first), _policy(wide))
    assert not np.allclose(wide.path.cov[1:], first.path.cov[1:])  # the beliefs did widen
    for x, y in zip(fly(first.to_plan(), 50, 4), fly(wide.to_plan(), 50, 4), strict=True):
        np.testing.assert_array_equal(x, y)


def test_compare_says_each_calibrated_planners_verdict(capsys):
    from ofdr.cli import main

    assert main(["compare", "--scenario", "unicycle", "--modes", "det,dr", "--iterations", "1500",
                 "--seed", "2", "--quiet", "--no-figure"]) == 0
    out = capsys.readouterr().out
    assert "dr: beliefs: calibrated" in out  # dr is calibrated, det is not (it ignores covariances)
    assert "det: beliefs" not in out
