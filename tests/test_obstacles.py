"""Estimated and moving obstacles in the environment state Z."""

from __future__ import annotations

import json

import numpy as np
import pytest

import ofdr
from ofdr.errors import ScenarioError, ScenarioWarning
from ofdr.montecarlo.noise import parse_families
from ofdr.montecarlo.validate import ClosedLoop, validate
from ofdr.options import PlannerOptions
from ofdr.planning.planner import Planner
from ofdr.problem.files import dump_scenario_toml, load_scenario_file
from ofdr.problem.geometry import ConvexPolygon
from ofdr.problem.scenario import Obstacle
from ofdr.results.files import write_result
from ofdr.results.schema import load_plan


def _estimated(one_obstacle, **kw):
    known = one_obstacle.obstacles[0]
    c = known.shape.vertices.mean(axis=0)
    shape = ConvexPolygon.from_vertices(known.shape.vertices - c, "O1")
    args = dict(kind="estimated", motion="static", mean=c, cov=np.zeros((2, 2)))
    args.update(kw)
    return one_obstacle.replace(obstacles=(Obstacle(shape, "O1", **args),))


def test_zero_uncertainty_estimated_obstacle_plans_like_known(one_obstacle):
    est = _estimated(one_obstacle)
    for mode in ("cc", "dr"):
        a = ofdr.plan(one_obstacle, mode=mode, iterations=300, seed=5)
        b = ofdr.plan(est, mode=mode, iterations=300, seed=5)
        assert a.n_nodes == b.n_nodes
        np.testing.assert_array_equal(a.tree.parent, b.tree.parent)
        np.testing.assert_allclose(a.tree.means,
                                   b.tree.means[:, :, :4], atol=1e-12)
        # The obstacle block stays at the obstacle's (fixed) position.
        np.testing.assert_allclose(b.tree.means[:, :, 4:],
                                   np.broadcast_to(est.obstacles[0].mean, (b.n_nodes, 6, 2)))


def test_relative_sensing_correlates_and_tightening_uses_it(one_obstacle):
    # The robot has no absolute position sensor; it only measures the obstacle relative to itself
    # (as in SLAM): both positions are uncertain, their difference is known well.
    r = one_obstacle.robot
    robot = ofdr.RobotModel(A=r.A, B=r.B, G=r.G, C=np.zeros((0, 4)), H=np.zeros((0, 0)),
                            W=r.W, V=np.zeros((0, 0)), dt=r.dt)
    # Without the relative sensor (the intermediate scenario) the robot cannot be located: a warning.
    with pytest.warns(ScenarioWarning, match="sensor.C"):
        blind = one_obstacle.replace(robot=robot, start_cov=np.diag([0.01, 0.01, 0.1, 0.1]))
    sc = _estimated(blind, cov=0.05**2 * np.eye(2), sensor="relative", sensor_cov=0.01**2 * np.eye(2))
    res = ofdr.plan(sc, mode="det", iterations=500, seed=1)
    assert res.goal_reached
    t = res.path.steps // 2
    S = res.path.cov[t]
    cross = S[np.ix_([0, 1], [4, 5])]
    assert np.abs(cross).max() > 1e-4, "relative sensing must correlate robot and obstacle"
    a = res.model.face_normals[0, 0]
    rel = res.model.rel[0]
    exact = np.sqrt(a @ rel @ S @ rel.T @ a)
    ignoring = np.sqrt(a @ (S[:2, :2] + S[4:, 4:]) @ a)
    pl = Planner(sc, PlannerOptions(mode="det"))
    pl.propagator.covariances.ensure(t)
    pl.checker.faces.sync()
    np.testing.assert_allclose(pl.checker.faces.sigma[t, 0, 0], exact, rtol=1e-12)
    assert ignoring > 1.5 * exact, (exact, ignoring)
    # Monte Carlo of the closed loop: the face value's std is the exact one, not the uncorrelated one.
    plan = load_plan(res)
    loop = ClosedLoop(plan)
    rng = np.random.default_rng(0)
    n = 40000
    out = loop.simulate(loop.draw(parse_families("gaussian")[0], rng, n, None))
    emp_cov = out["dev_outer"][t] / n - np.outer(out["dev_sum"][t], out["dev_sum"][t]) / n**2
    emp = np.sqrt(a @ rel @ emp_cov @ rel.T @ a)
    assert abs(emp - exact) < 0.03 * exact
    assert abs(emp - ignoring) > 0.5 * exact


def test_unmeasured_random_walk_uncertainty_grows_linearly_and_planner_keeps_away(one_obstacle):
    W = 0.01**2 * np.eye(2)
    sc = _estimated(one_obstacle, motion="random-walk", cov=0.02**2 * np.eye(2), process_cov=W)
    pl = Planner(sc, PlannerOptions(mode="dr"))
    pl.propagator.covariances.ensure(100)
    for tau in (0, 1, 10, 50, 100):
        np.testing.assert_allclose(pl.propagator.store.true_cov(tau)[4:, 4:], 0.02**2 * np.eye(2) + tau * W,
                                   rtol=1e-10, atol=1e-16)
    # The same edge, passing below the obstacle, is feasible early and refused later.
    ob = sc.obstacles[0]
    below = ob.mean + np.array([0.0, -0.45])
    start = np.r_[below + [-0.2, 0.0], 0.0, 0.0, ob.mean]
    feas = []
    for d in (2, 4, 20):
        edges, chk = pl.steer_and_check(start[None], np.array([d * pl.T]), below[None])
        feas.append(pl.checker.resolve(edges, chk, 0))
    assert feas[0] and not feas[-1], feas


@pytest.mark.slow
def test_crossing_plan_within_bound_under_every_family():
    sc = ofdr.scenarios.crossing()
    res = ofdr.plan(sc, mode="dr", iterations=1200, seed=0)
    assert res.goal_reached
    # The plan passes the cart with the cart's mean position at the same time: positive clearance.
    assert res.path.min_clearance > 0.1
    rep = validate(load_plan(res), parse_families("gaussian,laplace,sparse,worst-case"),
                   samples=20000, seed=0)
    for name, fr in rep.families.items():
        assert np.all(fr.step_total_ci[0] <= fr.allocated.sum(axis=1) + 1e-12), name
        assert fr.cov_error.max() < 0.06, name


def test_result_file_describes_estimated_obstacles(tmp_path):
    res = ofdr.plan("paper-uncertain", mode="det", iterations=400, seed=0)
    assert res.goal_reached
    write_result(res, tmp_path, figure=True)
    doc = json.loads((tmp_path / "result.json").read_text())
    nz = 4 + 2 * 5
    assert np.array(doc["path"]["mean"]).shape[1] == nz
    for i, ob in enumerate(doc["obstacles"]):
        assert ob["kind"] == "estimated" and ob["z_index"] == [4 + 2 * i, 5 + 2 * i]
        # Relative shape: the obstacle's own centre is inside.
        assert np.all(np.array(ob["normals"]) @ [0.0, 0.0] <= np.array(ob["offsets"]))
    assert len(doc["model"]["C"]) == 2 + 2 * 5
    plan = load_plan(tmp_path)
    assert plan.rel.shape == (5, 2, nz)


@pytest.mark.parametrize("kw,msg", [
    (dict(motion="constant-velocity"), "4-dimensional"),
    (dict(cov=np.array([[1e-4, 0.0], [0.0, -1e-4]])), "positive semi-definite"),
    (dict(sensor="absolute", sensor_cov=np.diag([1e-4, 0.0])), "innovation covariance"),
    (dict(sensor="relative"), "needs a noise covariance"),
    (dict(process_cov=1e-4 * np.eye(2)), "static obstacle has no process noise"),
    (dict(motion="spinning"), "motion"),
    (dict(sensor="lidar", sensor_cov=np.eye(2)), "sensor"),
])
def test_bad_estimated_obstacles(one_obstacle, kw, msg):
    with pytest.raises(ScenarioError, match=msg):
        _estimated(one_obstacle, **{"cov": 1e-4 * np.eye(2), **kw})


def test_prior_overlapping_start_and_known_with_sensor(one_obstacle):
    shape = ConvexPolygon.rect(-0.1, -0.1, 0.2, 0.2)
    with pytest.raises(ScenarioError, match="overlaps the start"):
        one_obstacle.replace(obstacles=(Obstacle(shape, "X", kind="estimated", mean=np.array([0.0, 0.15]),
                                                 cov=0.03**2 * np.eye(2)),))
    with pytest.raises(ScenarioError, match="known obstacle"):
        Obstacle(shape, "Y", sensor="absolute", sensor_cov=np.eye(2))


def test_toml_round_trip_of_estimated_scenarios(tmp_path):
    for name in ("paper-uncertain", "crossing"):
        sc = ofdr.scenarios.get(name)
        f = tmp_path / f"{name}.toml"
        f.write_text(dump_scenario_toml(sc))
        again = load_scenario_file(f)
        for a, b in zip(sc.obstacles, again.obstacles, strict=True):
            assert a.kind == b.kind and a.motion == b.motion and a.sensor == b.sensor
            np.testing.assert_array_equal(a.mean, b.mean)
            np.testing.assert_array_equal(a.cov, b.cov)
        r1 = ofdr.plan(sc, mode="cc", iterations=60)
        r2 = ofdr.plan(again, mode="cc", iterations=60)
        np.testing.assert_array_equal(r1.tree.means,
                                      r2.tree.means)
