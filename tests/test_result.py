"""Exported results: the policy reproduces the path, files hold what the README says."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
from conftest import assert_same

import ofdr
from ofdr.belief.closed_loop import propagate_policy
from ofdr.results.files import write_result


@pytest.fixture(scope="module")
def det_result(paper):
    return ofdr.plan(paper, mode="det", iterations=600, seed=0)


def test_policy_reproduces_path_from_json(det_result, tmp_path):
    assert det_result.goal_reached
    write_result(det_result, tmp_path, figure=False)
    doc = json.loads((tmp_path / "result.json").read_text())
    m = {k: np.array(v) for k, v in doc["model"].items() if isinstance(v, list)}
    pol = {k: np.array(v) for k, v in doc["policy"].items()}
    mean, cov = propagate_policy(m["A"], m["B"], m["G"], m["C"], m["H"], m["W"], m["V"],
                                 m["root_mean"], m["root_cov"], pol["K"], pol["k"], pol["L"])
    np.testing.assert_allclose(mean, np.array(doc["path"]["mean"]), atol=1e-9)
    np.testing.assert_allclose(cov, np.array(doc["path"]["cov"]), atol=1e-12)
    steps = doc["path"]["steps"]
    assert np.array(doc["path"]["mean"]).shape == (steps + 1, 4)
    assert np.array(doc["path"]["cov"]).shape == (steps + 1, 4, 4)
    assert np.array(pol["K"]).shape == (steps, 2, 4) and np.array(pol["L"]).shape == (steps, 4, 2)
    assert len(doc["path"]["risk"]) == steps + 1


def test_result_json_fields(det_result, tmp_path):
    write_result(det_result, tmp_path, figure=False)
    doc = json.loads((tmp_path / "result.json").read_text())
    for key in ("ofdr_version", "mode", "alpha", "risk_allocation", "risk_bound", "seed",
                "iterations", "goal_reached", "scenario", "model", "obstacles", "goal", "path",
                "policy", "timing"):
        assert key in doc
    assert doc["seed"] == 0 and doc["iterations"] == 600 and doc["mode"] == "det"
    ob = doc["obstacles"][0]
    n, b = np.array(ob["normals"]), np.array(ob["offsets"])
    # The paper's first obstacle (0.2, 1.2, 0.2, 0.5): its centre is inside, a point right of it not.
    assert np.all(n @ [0.3, 1.45] <= b) and not np.all(n @ [0.5, 1.45] <= b)
    # The scenario in the file re-creates the same scenario.
    from ofdr.problem.files import scenario_from_dict

    again = scenario_from_dict(doc["scenario"])
    np.testing.assert_array_equal(again.robot.A, det_result.scenario.robot.A)
    assert doc["timing"]["planning_s"] > 0


def test_tree_npz(det_result, tmp_path):
    write_result(det_result, tmp_path, figure=False)
    z = np.load(tmp_path / "tree.npz")
    n = det_result.n_nodes
    assert z["means"].shape == (n, 6, 4) and z["covs"].shape == (n, 6, 4, 4)
    assert z["parent"][0] == -1 and int(z["seed"]) == 0
    # Node covariances depend on depth only: the terminal one equals the path's at that step.
    path = det_result.path
    goal = path.nodes[-1]
    np.testing.assert_allclose(z["covs"][goal, -1], path.cov[-1], atol=1e-14)


def test_optimal_allocation_path_risk_within_alpha(paper):
    res = ofdr.plan(paper, mode="cc", iterations=1500, seed=2)
    if res.goal_reached:
        assert res.path.risk.max() <= 0.05 + 1e-12
    else:
        pytest.skip("cc found no path with this seed")


def test_plan_figure_written_with_the_run_id(det_result, tmp_path):
    from PIL import Image

    paths = write_result(det_result, tmp_path, figure=True)
    png = tmp_path / "plan.png"
    assert png in paths
    with Image.open(png) as im:  # what it draws is checked in test_plotting
        assert im.format == "PNG" and im.text["Description"] == f"ofdr run_id={det_result.run_id}"


def test_pickle_round_trip_equals(paper):
    res = ofdr.plan(paper, mode="dr", risk_allocation="per-obstacle", iterations=600, seed=0)
    again = pickle.loads(pickle.dumps(res))
    for name in ("tree", "path", "model", "root_cov", "root_gain", "stats", "n_goal_nodes", "message",
                 "interrupted", "run_id", "options"):
        assert_same(getattr(res, name), getattr(again, name), name)
    assert again.scenario.to_dict() == res.scenario.to_dict()
    np.testing.assert_array_equal(again.tree.terminal_cov, res.tree.terminal_cov)


def test_tree_pickles_without_its_redundant_columns(paper):
    res = ofdr.plan(paper, mode="cc", iterations=600, seed=0)
    t = res.tree
    plain = len(pickle.dumps(dict(t.__dict__)))  # the arrays as they are
    size = len(pickle.dumps(t))
    # Step 0 of every edge repeats its parent's last step: one of T + 1 columns is not stored.
    assert size < plain - (t.means.nbytes + t.risk.nbytes) / (t.means.shape[1]) * 0.9
    child = t.parent >= 0
    np.testing.assert_array_equal(t.means[child, 0], t.means[t.parent[child], -1])


def test_ellipse_parameters():
    from ofdr.plotting import ellipse_params

    th = np.radians(30)
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    cov = R @ np.diag([0.09, 0.01]) @ R.T
    w, h, a = ellipse_params(cov[None])
    np.testing.assert_allclose([w[0], h[0]], [0.6, 0.2])
    assert np.isclose(a[0] % 180, 30)
