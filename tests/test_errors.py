"""Bad input gets one clear error naming the field (library and CLI)."""

from __future__ import annotations

import numpy as np
import pytest

import ofdr
from ofdr.cli import main
from ofdr.errors import OptionError, ScenarioError
from ofdr.problem.files import dump_scenario_toml
from ofdr.problem.geometry import ConvexPolygon
from ofdr.problem.scenario import Obstacle, RobotModel


def _robot(**kw):
    base = ofdr.scenarios.paper().robot
    d = dict(A=base.A, B=base.B, G=base.G, C=base.C, H=base.H, W=base.W, V=base.V)
    d.update(kw)
    return RobotModel(**d)


@pytest.mark.parametrize("kw,field", [
    (dict(A=np.eye(3)), "robot.B"),
    (dict(B=np.zeros((3, 2))), "robot.B"),
    (dict(W=np.array([[0.2, 0.1], [0.0, 0.2]])), "noise.W"),
    (dict(W=np.array([[0.1, 0.5], [0.5, 0.1]])), "noise.W"),
    (dict(V=np.zeros((2, 2))), "noise.V"),
    (dict(C=np.ones((2, 3))), "sensor.C"),
    (dict(A=[[1, 2], [3, "x"]]), "robot.A"),
])
def test_bad_matrices(kw, field):
    with pytest.raises(ScenarioError, match=field.replace(".", r"\.")):
        _robot(**kw)


def test_non_symmetric_message():
    with pytest.raises(ScenarioError, match="symmetric"):
        _robot(W=np.array([[0.2, 0.1], [0.0, 0.2]]))
    with pytest.raises(ScenarioError, match="positive semi-definite"):
        _robot(W=np.array([[0.1, 0.5], [0.5, 0.1]]))


@pytest.mark.parametrize("verts,msg", [
    ([[0, 0], [1, 0], [0.2, 0.2], [0, 1]], "convex"),
    ([[0, 0], [1, 0], [2, 0]], "zero area"),
    ([[0, 0], [1, 0]], "at least 3"),
    ([[0, 0], [1, 1], [1, 0], [0, 1]], "crosses itself"),
    ([[0, 0], [0, 0], [1, 0], [0, 1]], "repeated"),
])
def test_bad_polygons(verts, msg):
    with pytest.raises(ScenarioError, match=msg):
        ConvexPolygon.from_vertices(verts, "obstacles[0]")


def test_start_and_goal_placement(paper):
    with pytest.raises(ScenarioError, match="inside obstacle"):
        paper.replace(obstacles=(Obstacle(ConvexPolygon.box(-0.1, 0.1, -0.05, 0.1), "X"),))
    with pytest.raises(ScenarioError, match="outside the workspace"):
        paper.replace(start_mean=np.array([5.0, 0.0, 0.0, 0.0]))
    with pytest.raises(ScenarioError, match="goal"):
        paper.replace(goal=ConvexPolygon.box(1.0, 1.5, 0.0, 0.5))


@pytest.mark.parametrize("kw,field", [
    (dict(alpha=0.0), "alpha"), (dict(alpha=0.6), "alpha"), (dict(alpha=-1), "alpha"),
    (dict(mode="gauss"), "mode"), (dict(iterations=0), "iterations"),
    (dict(mode="cc", risk_bound="polytope"), "risk_bound"),
    (dict(goal_bias=1.0), "goal_bias"), (dict(colour="red"), "colour"),
])
def test_bad_options(paper, kw, field):
    with pytest.raises(OptionError, match=field):
        ofdr.plan(paper, **kw)


def _cli_error(capsys, argv):
    code = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith("ofdr: error:"), err
    assert "Traceback" not in err[0]
    return err[0]


def test_cli_bad_inputs(capsys, tmp_path):
    assert "alpha" in _cli_error(capsys, ["plan", "--alpha", "0.7", "--quiet"])
    assert "not found" in _cli_error(capsys, ["plan", "--scenario", str(tmp_path / "x.toml")])
    bad = tmp_path / "bad.toml"
    bad.write_text("this is = = not toml")
    assert "not valid TOML" in _cli_error(capsys, ["plan", "--scenario", str(bad)])
    text = dump_scenario_toml(ofdr.scenarios.paper())
    f = tmp_path / "typo.toml"
    f.write_text(text.replace("[controller]", "[controller]\nhorizont = 5"))
    assert "controller.horizont" in _cli_error(capsys, ["plan", "--scenario", str(f)])
    f.write_text(text.replace('root = "measured"', 'root = "measured"\n[planner]\nalpah = 0.1', 1)
                 if "[planner]" not in text else text.replace("[planner]", "[planner]\nalpah = 0.1"))
    assert "alpah" in _cli_error(capsys, ["plan", "--scenario", str(f), "--quiet"])
    f.write_text(text.replace("0.001", "-0.001"))
    assert "noise.V" in _cli_error(capsys, ["plan", "--scenario", str(f)])
    import tomli_w

    d = ofdr.scenarios.paper().to_dict()
    d["noise"]["X"] = 1.0
    f.write_text(tomli_w.dumps(d))
    assert "noise.X" in _cli_error(capsys, ["plan", "--scenario", str(f)])
    d = ofdr.scenarios.paper().to_dict()
    del d["robot"]["A"]
    f.write_text(tomli_w.dumps(d))
    assert "robot.A: required key is missing" in _cli_error(capsys, ["plan", "--scenario", str(f)])
    d = ofdr.scenarios.paper().to_dict()
    d["obstacles"][0]["vertices"] = [[0, 0], [1, 0], [0.2, 0.2], [0, 1]]
    f.write_text(tomli_w.dumps(d))
    assert "obstacles[0]" in _cli_error(capsys, ["plan", "--scenario", str(f)])
    assert "neither a built-in" in _cli_error(capsys, ["plan", "--scenario", "nosuch"])


def test_cli_unknown_flag_exits_2(capsys):
    assert "--alpah" in _cli_error(capsys, ["plan", "--alpah", "0.1"])
