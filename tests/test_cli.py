"""CLI smoke tests with few iterations, and the scenario file round trip."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
from conftest import interrupt_when_ready

import ofdr
from ofdr.cli import main
from ofdr.problem.files import dump_scenario_toml, load_scenario_file


def test_plan_writes_outputs(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["plan", "--mode", "det", "--iterations", "60", "--seed", "3", "--quiet",
                 "--out", str(out)]) == 0
    for name in ("result.json", "tree.npz", "plan.png"):
        assert (out / name).stat().st_size > 0
    doc = json.loads((out / "result.json").read_text())
    assert doc["seed"] == 3 and doc["iterations"] == 60 and doc["mode"] == "det"
    assert "nodes" in capsys.readouterr().out


def test_plan_without_path_exits_0_and_says_why(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["plan", "--iterations", "5", "--quiet", "--out", str(out)]) == 0
    doc = json.loads((out / "result.json").read_text())
    assert doc["goal_reached"] is False and doc["message"]
    assert "no path" in capsys.readouterr().err
    assert (out / "plan.png").exists()


def test_compare_writes_figure_and_table(tmp_path, capsys):
    out = tmp_path / "cmp"
    assert main(["compare", "--iterations", "40", "--quiet", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    for mode in ("det", "cc", "dr"):
        assert mode in text
    assert (out / "compare.png").stat().st_size > 10000
    rows = json.loads((out / "compare.json").read_text())["rows"]
    assert [r["planner"] for r in rows][:3] == ["det", "cc", "dr"]
    assert (out / "det" / "result.json").exists()


def test_scenarios_list_and_dump_round_trip(tmp_path, capsys):
    assert main(["scenarios"]) == 0
    listed = capsys.readouterr().out
    assert "paper" in listed and "paper-code" in listed
    for name in ("paper", "paper-code"):
        f = tmp_path / f"{name}.toml"
        f.write_text(dump_scenario_toml(ofdr.scenarios.get(name)))
        again = load_scenario_file(f)
        orig = ofdr.scenarios.get(name)
        np.testing.assert_array_equal(again.robot.G, orig.robot.G)
        np.testing.assert_array_equal(again.controller.QT, orig.controller.QT)
        assert again.root == orig.root and again.planner == orig.planner
        a = ofdr.plan(again, mode="det", iterations=40)
        b = ofdr.plan(orig, mode="det", iterations=40)
        np.testing.assert_array_equal(a.tree.means,
                                      b.tree.means)


def test_console_script_runs():
    r = subprocess.run([sys.executable, "-m", "ofdr.cli", "--version"], capture_output=True,
                       text=True, check=True)
    assert r.stdout.startswith("ofdr ")


def test_ctrl_c_stops_and_writes_what_was_found(tmp_path):
    out = tmp_path / "run"
    code, _, stderr = interrupt_when_ready(
        [sys.executable, "-m", "ofdr.cli", "plan", "--mode", "det", "--iterations", "100000000",
         "--force", "--quiet", "--no-figure", "--out", str(out)], tmp_path / "proc")
    assert code == 130, stderr  # the Unix convention: 128 + SIGINT, what finished written and marked
    doc = json.loads((out / "result.json").read_text())
    assert doc["interrupted"] is True and doc["iterations"] > 0
    assert "interrupted" in stderr
