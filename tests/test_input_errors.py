"""Classes of input mistakes (issue 9, items 6, 7, 8, 11): each is refused with one line naming the
key (and the file), or warned about where refusing would be wrong. Library and CLI."""

from __future__ import annotations

import copy
import time
import warnings

import numpy as np
import pytest
import tomli_w

import ofdr
from ofdr.cli import main
from ofdr.errors import OptionError, ScenarioError, ScenarioWarning
from ofdr.options import PlannerOptions
from ofdr.problem.files import dump_scenario_toml, load_scenario_file
from ofdr.problem.geometry import ConvexPolygon
from ofdr.problem.scenario import LQRWeights, Obstacle, RobotModel


def _cli_error(capsys, argv) -> str:
    code = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, err
    assert len(err) == 1 and err[0].startswith("ofdr: error: "), err
    return err[0]


def _write(tmp_path, change, name="s.toml"):
    d = copy.deepcopy(ofdr.scenarios.paper().to_dict())
    change(d)
    f = tmp_path / name
    f.write_text(tomli_w.dumps(d))
    return f


def _robot(**kw):
    base = ofdr.scenarios.paper().robot
    d = dict(A=base.A, B=base.B, G=base.G, C=base.C, H=base.H, W=base.W, V=base.V)
    d.update(kw)
    return RobotModel(**d)


# ----------------------------------------------------------------------------- 6: option types


def test_numpy_scalars_are_the_numbers_they_hold():
    o = PlannerOptions(seed=np.int64(3), alpha=np.float32(0.05), iterations=np.int32(10),
                       gamma=np.float64(20), goal_bias=np.float32(0.1), rewire=np.bool_(False))
    assert o.seed == 3 and type(o.seed) is int
    assert o.alpha == 0.05 and type(o.alpha) is float  # the float32's decimal, not 0.0500000007
    assert o.iterations == 10 and type(o.iterations) is int
    assert o.goal_bias == 0.1 and o.rewire is False
    assert o == PlannerOptions(seed=3, alpha=0.05, iterations=10, gamma=20.0, goal_bias=0.1, rewire=False)


def test_plan_with_numpy_seed_equals_plain_seed(paper):
    a = ofdr.plan(paper, mode="det", iterations=30, seed=np.int64(3), alpha=np.float32(0.05))
    b = ofdr.plan(paper, mode="det", iterations=30, seed=3)
    assert a.options == b.options and a.n_nodes == b.n_nodes


@pytest.mark.parametrize("kw,key", [
    (dict(seed=True), "seed"), (dict(seed=3.0), "seed"), (dict(seed="3"), "seed"),
    (dict(iterations=True), "iterations"), (dict(iterations=100.0), "iterations"),
    (dict(alpha="0.05"), "alpha"), (dict(alpha=True), "alpha"), (dict(alpha=float("nan")), "alpha"),
    (dict(gamma="20"), "gamma"), (dict(goal_bias="0.1"), "goal_bias"),
    (dict(max_step="0.2"), "max_step"), (dict(time_budget=False), "time_budget"),
    (dict(rewire="no"), "rewire"), (dict(rewire=1), "rewire"), (dict(mode=3), "mode"),
    (dict(gamma="none"), "gamma"), (dict(alpha=None), "alpha"),
    (dict(seed=2**64), "seed"), (dict(seed=-1), "seed"),
])
def test_wrong_option_types_are_refused_naming_the_key(kw, key):
    with pytest.raises(OptionError, match=rf"^{key}: "):
        PlannerOptions(**kw)


def test_none_for_the_unlimited_options():
    o = PlannerOptions(max_step="none", time_budget="none", mu_max="none")
    assert o.max_step is None and o.time_budget is None and o.mu_max is None
    o = PlannerOptions(max_step=float("inf"), time_budget=np.inf, mu_max=None)
    assert o.max_step is None and o.time_budget is None and o.mu_max is None
    assert PlannerOptions(seed=2**64 - 1).seed == 2**64 - 1


def test_planner_table_none_round_trips_through_toml(tmp_path):
    f = _write(tmp_path, lambda d: d.update(planner={"max_step": "none", "time_budget": "none",
                                                   "mu_max": 1.5}))
    sc = load_scenario_file(f)
    assert sc.planner == {"max_step": None, "time_budget": None, "mu_max": 1.5}
    g = tmp_path / "again.toml"
    g.write_text(dump_scenario_toml(sc))
    assert load_scenario_file(g).planner == sc.planner
    assert ofdr.api.resolve_options(sc).max_step is None


@pytest.mark.parametrize("table,key", [
    ({"max_step": "fast"}, "max_step"), ({"time_budget": "soon"}, "time_budget"),
    ({"gamma": "20"}, "gamma"), ({"goal_bias": "0.1"}, "goal_bias"), ({"rewire": "no"}, "rewire"),
    ({"iterations": True}, "iterations"), ({"seed": 2**63 - 1 + 0.5}, "seed"), ({"alpah": 0.1}, "alpah"),
])
def test_planner_table_errors_name_the_file_and_key(tmp_path, capsys, table, key):
    f = _write(tmp_path, lambda d: d.update(planner=table))
    msg = _cli_error(capsys, ["plan", "--scenario", str(f), "--quiet"])
    assert str(f) in msg and f"planner.{key}:" in msg, msg


def test_conflict_between_planner_table_and_flag_names_the_file(tmp_path, capsys):
    f = _write(tmp_path, lambda d: d.update(planner={"risk_bound": "polytope"}))
    msg = _cli_error(capsys, ["plan", "--scenario", str(f), "--mode", "cc", "--quiet"])
    assert str(f) in msg and "planner.risk_bound" in msg


def test_planner_table_is_checked_in_the_library_too(paper):
    with pytest.raises(ScenarioError, match=r"planner\.gamma: expected a number"):
        paper.replace(planner={"gamma": "20"})
    assert paper.replace(planner={"seed": np.int64(4)}).planner == {"seed": 4}


@pytest.mark.parametrize("change,key", [
    (lambda d: d["robot"]["A"][0].__setitem__(0, "1"), "robot.A[0][0]"),
    (lambda d: d["robot"]["A"][0].__setitem__(0, True), "robot.A[0][0]"),
    (lambda d: d["noise"]["W"][0].__setitem__(0, "0.2"), "noise.W[0][0]"),
    (lambda d: d["robot"].__setitem__("dt", "0.1"), "robot.dt"),
    (lambda d: d["robot"].__setitem__("dt", True), "robot.dt"),
    (lambda d: d["controller"].__setitem__("horizon", "5"), "controller.horizon"),
    (lambda d: d["controller"].__setitem__("horizon", True), "controller.horizon"),
    (lambda d: d["controller"].__setitem__("horizon", 5.0), "controller.horizon"),
    (lambda d: d["start"]["mean"].__setitem__(0, "0"), "start.mean[0]"),
])
def test_scenario_file_types_are_strict(tmp_path, capsys, change, key):
    f = _write(tmp_path, change)
    msg = _cli_error(capsys, ["plan", "--scenario", str(f), "--quiet"])
    assert f"{key}: expected" in msg, msg


def test_library_matrices_refuse_booleans_and_strings():
    with pytest.raises(ScenarioError, match=r"robot\.A"):
        _robot(A=np.eye(4, dtype=bool))
    with pytest.raises(ScenarioError, match=r"robot\.dt"):
        _robot(dt=True)
    with pytest.raises(ScenarioError, match=r"controller\.horizon"):
        ofdr.scenarios.paper().replace(controller=LQRWeights(True, np.eye(4), np.eye(2), np.eye(4)))


# ----------------------------------------------------------------------------- 7: numerical extremes


def test_huge_matrix_entries_are_refused(tmp_path, capsys):
    A = np.eye(4)
    A[0, 1] = 1e308
    with pytest.raises(ScenarioError, match=r"robot\.A: entry \[0, 1\]"):
        _robot(A=A)
    f = _write(tmp_path, lambda d: d["robot"]["A"][0].__setitem__(1, 1e308))
    assert "robot.A" in _cli_error(capsys, ["plan", "--scenario", str(f), "--quiet"])


def test_huge_workspace_is_refused(tmp_path, capsys, paper):
    f = _write(tmp_path, lambda d: d.update(workspace={"box": [-1e300, 1e300, -1e300, 1e300]}))
    assert "workspace" in _cli_error(capsys, ["plan", "--scenario", str(f), "--quiet"])
    with pytest.raises(ScenarioError, match="workspace: coordinates"):
        paper.replace(workspace=ConvexPolygon.box(-1e100, 1e100, -1e100, 1e100))


def test_overflowing_lqr_gains_are_refused(paper):
    with pytest.raises(ScenarioError, match="LQR steering gains overflow"):
        paper.replace(robot=_robot(A=1e11 * np.eye(4)),
                      controller=LQRWeights(40, paper.controller.Q, paper.controller.R,
                                            paper.controller.QT))


def test_huge_horizon_is_refused_at_once(tmp_path, capsys):
    f = _write(tmp_path, lambda d: d["controller"].__setitem__("horizon", 100000))
    t0 = time.perf_counter()
    msg = _cli_error(capsys, ["plan", "--scenario", str(f), "--quiet"])
    assert time.perf_counter() - t0 < 10
    assert "controller.horizon" in msg and "GiB" in msg


# ----------------------------------------------------------------------------- 8: diagnoses


def test_uncontrollable_robot_is_refused(tmp_path, capsys):
    with pytest.raises(ScenarioError, match=r"robot\.B: .*B is zero"):
        _robot(B=np.zeros((4, 2)))
    B = ofdr.scenarios.paper().robot.B.copy()
    B[:, 1] = 0.0  # no input moves y
    with pytest.raises(ScenarioError, match=r"robot\.B: \(A, B\) cannot steer"):
        _robot(B=B)
    f = _write(tmp_path, lambda d: d["robot"].__setitem__("B", [[0.0, 0.0]] * 4))
    assert "robot.B" in _cli_error(capsys, ["plan", "--scenario", str(f), "--quiet"])


def test_unobservable_robot_is_named(paper, tmp_path, capsys):
    C = np.hstack([np.zeros((2, 2)), np.eye(2)])  # velocity only: the position drifts
    with pytest.warns(ScenarioWarning, match=r"sensor\.C: \(A, C\) cannot locate the position"):
        paper.replace(robot=_robot(C=C))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        paper.replace(robot=_robot())  # the paper's robot is observable: no warning
    f = _write(tmp_path, lambda d: d["sensor"].__setitem__("C", C.tolist()))
    assert main(["plan", "--scenario", str(f), "--mode", "det", "--iterations", "3", "--quiet"]) == 0
    err = capsys.readouterr().err.splitlines()
    assert [e for e in err if e.startswith("ofdr: warning: sensor.C")], err


def test_wrong_b_shape_is_blamed_on_b(tmp_path, capsys):
    B = np.hstack([ofdr.scenarios.paper().robot.B, np.zeros((4, 1))])
    f = _write(tmp_path, lambda d: d["robot"].__setitem__("B", B.tolist()))
    msg = _cli_error(capsys, ["plan", "--scenario", str(f), "--quiet"])
    assert "robot.B" in msg and "4 x 2" in msg and "controller.R:" not in msg, msg
    with pytest.raises(ScenarioError, match=r"controller\.R"):  # a non-square R is R's fault
        ofdr.scenarios.paper().replace(controller=LQRWeights(5, np.eye(4), np.ones((2, 3)), np.eye(4)))


# ----------------------------------------------------------------------------- 11: questionable scenarios


def test_duplicate_obstacle_names_are_refused(paper, tmp_path, capsys):
    obs = paper.obstacles
    with pytest.raises(ScenarioError, match=r"obstacles\[1\]\.name: 'O1'"):
        paper.replace(obstacles=(obs[0], Obstacle(obs[1].shape, "O1")))
    f = _write(tmp_path, lambda d: d["obstacles"][2].__setitem__("name", "O1"))
    assert "obstacles[2].name" in _cli_error(capsys, ["plan", "--scenario", str(f), "--quiet"])


def test_unnamed_obstacles_get_positional_names(paper):
    sc = paper.replace(obstacles=(Obstacle(paper.obstacles[0].shape), Obstacle(paper.obstacles[1].shape)))
    assert [o.name for o in sc.obstacles] == ["O1", "O2"]


def test_empty_names_are_refused(paper, tmp_path, capsys):
    with pytest.raises(ScenarioError, match="^name: "):
        paper.replace(name="")
    with pytest.raises(ScenarioError, match=r"obstacles\[0\]\.name"):
        paper.replace(obstacles=(Obstacle(paper.obstacles[0].shape, "  "),))
    f = _write(tmp_path, lambda d: d.update(name=""))
    assert ": name: " in _cli_error(capsys, ["plan", "--scenario", str(f), "--quiet"])
    f = _write(tmp_path, lambda d: d["obstacles"][0].__setitem__("name", ""))
    assert "obstacles[0].name" in _cli_error(capsys, ["plan", "--scenario", str(f), "--quiet"])


def test_random_walk_needs_process_noise(paper):
    shape = ConvexPolygon.rect(-0.1, -0.1, 0.2, 0.2)
    kw = dict(kind="estimated", motion="random-walk", mean=np.array([0.5, 1.5]), cov=1e-3 * np.eye(2))
    with pytest.raises(ScenarioError, match=r"X\.process_cov: motion \"random-walk\" needs"):
        Obstacle(shape, "X", **kw)
    Obstacle(shape, "X", process_cov=1e-4 * np.eye(2), **kw)


def test_obstacle_outside_the_workspace_is_a_warning(paper, tmp_path, capsys):
    far = Obstacle(ConvexPolygon.rect(5.0, 5.0, 1.0, 1.0), "far")
    with pytest.warns(ScenarioWarning, match=r"obstacles\[5\] \(far\): lies entirely outside"):
        sc = paper.replace(obstacles=paper.obstacles + (far,))
    assert sc.obstacles[-1].name == "far"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        paper.replace(name="same-map")  # obstacles inside: no warning
    f = _write(tmp_path, lambda d: d["obstacles"].append({"name": "far", "rect": [5, 5, 1, 1]}))
    assert main(["plan", "--scenario", str(f), "--mode", "det", "--iterations", "3", "--quiet"]) == 0
    err = capsys.readouterr().err.splitlines()
    assert sum(e.startswith("ofdr: warning: obstacles[5] (far)") for e in err) == 1, err


def test_start_on_the_workspace_boundary_is_refused(paper):
    with pytest.raises(ScenarioError, match="start.mean: .* on the workspace boundary"):
        paper.replace(start_mean=np.array([-1.2, 0.0, 0.0, 0.0]))
    with pytest.raises(ScenarioError, match="start.mean: .* on the workspace boundary"):
        paper.replace(start_mean=np.array([0.3, -0.1, 0.0, 0.0]))
    paper.replace(start_mean=np.array([-1.19, 0.0, 0.0, 0.0]))


def test_seed_beyond_uint64_is_refused(capsys):
    msg = _cli_error(capsys, ["plan", "--seed", str(2**64), "--iterations", "2", "--quiet"])
    assert "seed" in msg and "2**64" in msg
