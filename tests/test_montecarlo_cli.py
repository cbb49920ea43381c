"""``ofdr validate`` (and ``compare --validate``) from the command line: one line and exit 2 for every
mistake, plans that plan wrote validate, an interrupted run is written and marked."""

from __future__ import annotations

import json

import numpy as np
import pytest

import ofdr
from ofdr.cli import main
from ofdr.montecarlo.validate import ClosedLoop
from ofdr.results.files import write_result


@pytest.fixture(scope="module")
def run_dir(one_obstacle, tmp_path_factory):
    res = ofdr.plan(one_obstacle, mode="dr", iterations=600, seed=1)
    assert res.goal_reached
    d = tmp_path_factory.mktemp("run")
    write_result(res, d, figure=False)
    return d


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("ofdr: error: ")
    return err[0]


@pytest.mark.parametrize("argv, words", [
    (["--samples", "1e10"], ["--samples", "10,000,000,000", "limit of 60 min", "--force"]),
    (["--samples", "0"], ["--samples"]),
    (["--samples", "2.5"], ["--samples"]),
    (["--samples", "lots"], ["--samples"]),
    (["--noise", "student-t:inf"], ["--noise", "finite", "gaussian"]),
    (["--noise", "sparse:nan"], ["--noise", "sparse"]),
    (["--noise", "gaussian,gaussian"], ["--noise", "twice"]),
])
def test_validate_mistakes_are_one_line(run_dir, capsys, argv, words):
    assert main(["validate", str(run_dir), "--quiet", *argv]) == 2
    line = one_error_line(capsys)
    for w in words:
        assert w in line, (w, line)


def test_samples_in_scientific_notation_and_force(run_dir, tmp_path, capsys):
    assert main(["validate", str(run_dir), "--samples", "1.5e3", "--noise", "gaussian", "--quiet",
                 "--force", "--out", str(tmp_path), "--no-figure"]) == 0
    doc = json.loads((tmp_path / "validate.json").read_text())
    assert doc["samples"] == 1500 and doc["samples_run"] == {"gaussian": 1500}
    assert doc["interrupted"] is False


def test_a_zero_step_plan_validates(one_obstacle, tmp_path, capsys):
    x0 = np.array(one_obstacle.start_mean, dtype=float)
    x0[list(one_obstacle.robot.position_index)] = [0.0, 1.45]
    res = ofdr.plan(one_obstacle.replace(name="in-goal", start_mean=x0), iterations=50, seed=0)
    write_result(res, tmp_path / "run", figure=False)
    assert main(["validate", str(tmp_path / "run"), "--samples", "500", "--quiet",
                 "--out", str(tmp_path / "v")]) == 0
    doc = json.loads((tmp_path / "v" / "validate.json").read_text())
    assert doc["steps"] == 0 and len(doc["families"]) == 6
    assert (tmp_path / "v" / "validate.png").exists()


def test_an_obstacle_free_plan_passes_the_default_list(one_obstacle, tmp_path, capsys):
    res = ofdr.plan(one_obstacle.replace(name="free", obstacles=()), iterations=300, seed=0)
    write_result(res, tmp_path / "run", figure=False)
    assert main(["validate", str(tmp_path / "run"), "--samples", "500", "--quiet",
                 "--out", str(tmp_path / "v")]) == 0
    cap = capsys.readouterr()
    assert "worst-case skipped: the plan has no obstacles to attack" in cap.err
    doc = json.loads((tmp_path / "v" / "validate.json").read_text())
    assert "worst-case" not in doc["families"] and "worst-case" in doc["skipped"]
    assert main(["validate", str(tmp_path / "run"), "--noise", "worst-case", "--quiet"]) == 2
    assert "no obstacles to attack" in one_error_line(capsys)


def test_ctrl_c_writes_the_rollouts_done_marked_interrupted(run_dir, tmp_path, capsys, monkeypatch):
    real, n = ClosedLoop.simulate, {"k": 0}

    def sim(self, eta, keep=0, estimate=False):
        n["k"] += 1
        if n["k"] == 2:  # 3000 rollouts are one chunk: gaussian done, laplace interrupted
            raise KeyboardInterrupt
        return real(self, eta, keep, estimate)

    monkeypatch.setattr(ClosedLoop, "simulate", sim)
    rc = main(["validate", str(run_dir), "--samples", "3000", "--noise", "gaussian,laplace", "--quiet",
               "--out", str(tmp_path)])
    cap = capsys.readouterr()
    assert rc == 130
    assert "interrupted" in cap.err and "Traceback" not in cap.err
    doc = json.loads((tmp_path / "validate.json").read_text())
    assert doc["interrupted"] is True and doc["not_run"] == ["laplace"]
    assert doc["samples"] == 3000 and doc["samples_run"] == {"gaussian": 3000}
    assert doc["families"]["gaussian"]["samples"] == 3000 and "laplace" not in doc["families"]
    assert "rollouts done per family: gaussian 3000 (of 3000)" in cap.err


def test_compare_checks_its_validate_options_before_planning(capsys, monkeypatch):
    from ofdr.planning.planner import Planner

    def no_planning(*a, **k):
        raise AssertionError("planned before checking the validate options")

    monkeypatch.setattr(Planner, "run", no_planning)
    for argv in (["--noise", "student-t:inf"], ["--samples", "0"], ["--samples", "1e99"],
                 ["--noise", "cauchy"]):
        assert main(["compare", "--modes", "det,cc", "--iterations", "50", "--quiet", "--no-figure",
                     "--validate", *argv]) == 2
        one_error_line(capsys)
