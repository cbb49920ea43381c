"""Issue 22, items 3-9: CLI corners (parsing, paths, limits, messages, Ctrl-C)."""

from __future__ import annotations

from pathlib import Path

import pytest

import ofdr.cli as cli
from ofdr.cli import main


@pytest.fixture
def no_planning(monkeypatch):
    """Fail the test if a command starts planning (its mistakes must be found before any work)."""
    def refuse(*args, **kwargs):
        raise AssertionError("planning started before the arguments were checked")

    monkeypatch.setattr(cli, "_run_plan", refuse)


def cli_error(capsys, argv, *needles: str) -> str:
    """Run the CLI; assert exit 2 and one ``ofdr: error:`` line holding every needle."""
    code = main(argv)
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert code == 2, (code, captured.err)
    assert len(err) == 1 and err[0].startswith("ofdr: error: "), err
    assert "Traceback" not in captured.err
    for needle in needles:
        assert needle in err[0], (needle, err[0])
    return err[0]


# -- item 9: parsing corners -------------------------------------------------------------------

@pytest.mark.parametrize("argv, needles", [
    (["compare", "--mode", "dr"], ("--mode: unknown option", "--modes")),
    (["plan", "--iter", "20"], ("--iter: unknown option",)),
    (["sweep", "s.toml", "--out", "o", "--work", "2"], ("--work: unknown option",)),
    (["run", "--episode", "2"], ("--episode: unknown option",)),
])
def test_no_abbreviations(capsys, no_planning, argv, needles):
    cli_error(capsys, argv, *needles)


@pytest.mark.parametrize("argv, needles", [
    (["run", "--dropout", "-1:2"], ("--dropout", "0 <= t0 < t1")),
    (["run", "--dropout", "-.5:2"], ("--dropout", "0 <= t0 < t1")),
    (["sweep", "s.toml", "--out", "o", "--connect-timeout", "-1"], ("--connect-timeout", "positive")),
    (["sweep", "s.toml", "--out", "o", "--connect-timeout", "nan"], ("--connect-timeout", "positive")),
    (["sweep", "s.toml", "--out", "o", "--connect-timeout", "inf"], ("--connect-timeout", "positive")),
    (["plan", "--seed", "-1"], ("seed", "[0, 2**64 - 1]")),
    (["sweep", "s.toml", "--out", "o", "--workers", "-1"], ("--workers", ">= 0")),
])
def test_negative_values_are_values(capsys, no_planning, argv, needles):
    msg = cli_error(capsys, argv, *needles)
    assert "expected one argument" not in msg and "could not convert" not in msg


@pytest.mark.parametrize("flag, command", [
    ("--iterations", "plan"), ("--seed", "plan"), ("--between-steps", "compare"),
    ("--episodes", "run"), ("--max-steps", "run"), ("--plan-seed", "run"), ("--replan-iterations", "run"),
    ("--gif-stride", "run"), ("--animate-episode", "run"), ("--samples", "validate"),
])
@pytest.mark.parametrize("text", ["1.5", "abc", "nan", "inf", "1e2x"])
def test_integer_flags_refuse_fractions_alike(capsys, no_planning, flag, command, text):
    argv = [command, "r.json"] if command == "validate" else [command]
    cli_error(capsys, [*argv, flag, text], flag, "whole number")


def test_integer_flags_accept_integral_floats():
    ap = cli.build_parser()
    for argv, dest, want in [
        (["plan", "--iterations", "1e2"], "iterations", 100),
        (["plan", "--iterations", "1_000"], "iterations", 1000),
        (["plan", "--seed", "2e3"], "seed", 2000),
        (["run", "--episodes", "1.0e1"], "episodes", 10),
        (["sweep", "s.toml", "--out", "o", "--workers", "2.0"], "workers", 2),
        (["validate", "r.json", "--samples", "2e4"], "samples", 20000),
        (["plan", "--seed", str(2**64 - 1)], "seed", 2**64 - 1),  # exact, not through a float
    ]:
        assert getattr(ap.parse_args(argv), dest) == want, argv


def test_huge_integer_is_one_short_line(capsys, no_planning):
    msg = cli_error(capsys, ["run", "--episodes", "1e400"], "--episodes")
    assert len(msg) < 200


# -- item 5: empty and odd paths ---------------------------------------------------------------

LONG = "a" * 300


@pytest.mark.parametrize("argv, needles", [
    (["plan", "--out", ""], ("--out: empty path", "give a directory")),
    (["plan", "--out", "  "], ("--out: empty path",)),
    (["compare", "--out", ""], ("--out: empty path",)),
    (["compare", "--figure", ""], ("--figure: empty path",)),
    (["validate", "r.json", "--out", ""], ("--out: empty path",)),
    (["run", "--out", ""], ("--out: empty path",)),
    (["sweep", "s.toml", "--out", ""], ("--out: empty path",)),
    (["plan", "--scenario", ""], ("--scenario: empty path", "built-in name")),
    (["compare", "--scenario", ""], ("--scenario: empty path",)),
    (["run", "--scenario", ""], ("--scenario: empty path",)),
    (["validate", ""], ("RESULT: empty path",)),
    (["sweep", "", "--out", "o"], ("SPEC: empty path",)),
])
def test_empty_paths_are_refused(capsys, no_planning, tmp_path, monkeypatch, argv, needles):
    monkeypatch.chdir(tmp_path)
    cli_error(capsys, argv, *needles)
    assert list(tmp_path.iterdir()) == []  # nothing written


@pytest.mark.parametrize("argv", [
    ["plan", "--scenario", LONG], ["plan", "--scenario", LONG + ".toml"],
    ["run", "--scenario", LONG], ["run", "--scenario", LONG + ".toml"],
    ["compare", "--scenario", LONG + ".toml"],
    ["plan", "--out", LONG], ["plan", "--out", f"{LONG}/sub"], ["run", "--out", LONG],
    ["compare", "--out", LONG], ["compare", "--figure", LONG + ".png"],
    ["validate", LONG], ["validate", LONG + ".json"], ["validate", "r.json", "--out", LONG],
    ["sweep", LONG + ".toml", "--out", "o"],
])
def test_over_long_names_are_one_line(capsys, no_planning, tmp_path, monkeypatch, argv):
    monkeypatch.chdir(tmp_path)
    if argv[0] == "validate" and argv[1] == "r.json":
        pytest.skip("needs a result file: covered by the plan/run --out cases")
    msg = cli_error(capsys, argv, "file name too long", "shorter path", "aaaa")
    assert len(msg) < 400
    assert list(tmp_path.iterdir()) == []


def test_directory_as_scenario_or_spec(capsys, no_planning, tmp_path):
    cli_error(capsys, ["plan", "--scenario", str(tmp_path)], str(tmp_path), "is a directory")
    d = tmp_path / "d.toml"
    d.mkdir()
    cli_error(capsys, ["plan", "--scenario", str(d)], str(d), "is a directory")
    cli_error(capsys, ["sweep", str(d), "--out", str(tmp_path / "o")], str(d), "is a directory")
    assert not (tmp_path / "o").exists()


def test_os_error_net_names_the_path(capsys, monkeypatch):
    import errno

    def boom(args):
        raise OSError(errno.EACCES, "Permission denied", "/some/where")

    ap = cli.build_parser()
    args = ap.parse_args(["scenarios"])
    args.func = boom
    monkeypatch.setattr(cli.argparse.ArgumentParser, "parse_known_args", lambda self, argv=None: (args, []))
    cli_error(capsys, ["scenarios"], "/some/where: permission denied", "permissions")


# -- item 3: one scenario file for every command -----------------------------------------------

def _with_run_table(tmp_path, extra: str = "") -> str:
    from ofdr.problem.builtin import get
    from ofdr.problem.files import dump_scenario_toml

    path = tmp_path / "room.toml"
    table = "\n[run]\nepisodes = 3\nreplan = \"edge\"\n"
    path.write_text(dump_scenario_toml(get("crossing")) + table + extra)
    return str(path)


class _Stop(Exception):
    pass


@pytest.mark.parametrize("command", ["plan", "compare"])
def test_run_table_is_accepted_with_a_note(capsys, monkeypatch, tmp_path, command):
    def stop(*args, **kwargs):
        raise _Stop

    monkeypatch.setattr(cli, "_run_plan", stop)
    path = _with_run_table(tmp_path)
    with pytest.raises(_Stop):  # the scenario loaded: planning was about to start
        main([command, "--scenario", path, "--quiet"])
    err = capsys.readouterr().err
    assert f"ofdr: note: scenario file {path}: its [run] table is for `ofdr run`; `ofdr {command}` " \
        "ignores it" in err
    assert "error" not in err


def test_run_table_is_accepted_by_a_sweep(tmp_path):
    from ofdr.sweep.spec import load_spec

    _with_run_table(tmp_path)
    spec = tmp_path / "s.toml"
    spec.write_text('[sweep]\nname = "t"\nscenarios = ["room.toml", "paper"]\nmodes = ["dr"]\n')
    loaded = load_spec(spec)
    assert len(loaded.runs) == 2
    assert loaded.notes == ("sweep.scenarios[0] (room.toml): its [run] table is for `ofdr run`; "
                            "`ofdr sweep` ignores it",)


def test_run_table_does_not_change_the_scenario(tmp_path):
    from ofdr.problem.builtin import get
    from ofdr.run.core import load_run_scenario

    scenario, table = load_run_scenario(_with_run_table(tmp_path))
    assert table == {"episodes": 3, "replan": "edge"}
    assert scenario.to_dict() == get(tmp_path / "room.toml").to_dict() == get("crossing").to_dict()


@pytest.mark.parametrize("command", ["plan", "compare", "run", "sweep"])
@pytest.mark.parametrize("extra, needles", [
    ("episdes = 3\n", ("run.episdes: not a run setting", "did you mean episodes")),
    ("episodes = 0\n", ("episodes",)),
])
def test_bad_run_table_is_refused_everywhere(capsys, no_planning, tmp_path, command, extra, needles):
    from ofdr.problem.builtin import get
    from ofdr.problem.files import dump_scenario_toml

    path = tmp_path / "room.toml"
    path.write_text(dump_scenario_toml(get("crossing")) + "\n[run]\n" + extra)
    if command == "sweep":
        spec = tmp_path / "s.toml"
        spec.write_text('[sweep]\nname = "t"\nscenarios = ["room.toml"]\nmodes = ["dr"]\n')
        argv = ["sweep", str(spec), "--out", str(tmp_path / "o")]
    else:
        argv = [command, "--scenario", str(path)]
    cli_error(capsys, argv, str(path), *needles)
    assert not (tmp_path / "o").exists()


# -- item 4: limits with estimates, everywhere -------------------------------------------------

@pytest.fixture
def tiny_plan_limit(monkeypatch):
    """Every plan longer than a microsecond is over the limit, estimated from its first reports."""
    monkeypatch.setattr(cli, "PLAN_TIME_LIMIT_S", 1e-6)
    monkeypatch.setattr(cli, "PLAN_PROBE_S", 0.0)


@pytest.mark.parametrize("command", [["plan", "--mode", "det"], ["compare", "--modes", "det,cc"],
                                     ["run", "--mode", "det"]])
def test_iterations_over_the_limit_are_refused_with_an_estimate(capsys, tiny_plan_limit, tmp_path, command):
    out = tmp_path / "out"
    cli_error(capsys, [*command, "--iterations", "1e5", "--quiet", "--no-figure", "--out", str(out)],
              "--iterations: 100,000 iterations would take at least about", "iterations/s",
              "over the limit of", "--time-budget", "--force")
    assert not out.exists()  # nothing partial


def test_force_or_a_time_budget_lifts_the_plan_limit(capsys, tiny_plan_limit, monkeypatch):
    assert main(["plan", "--mode", "det", "--iterations", "30", "--quiet", "--no-figure", "--force"]) == 0
    monkeypatch.setattr(cli, "PLAN_TIME_LIMIT_S", 10.0)
    assert main(["plan", "--mode", "det", "--iterations", "1e9", "--time-budget", "0.5", "--quiet",
                 "--no-figure"]) == 0
    capsys.readouterr()


def _spec(tmp_path, text: str) -> str:
    path = tmp_path / "s.toml"
    path.write_text('[sweep]\nname = "t"\nscenarios = ["paper"]\n' + text)
    return str(path)


@pytest.mark.parametrize("text, needles", [
    ('modes = ["det"]\niterations = 20\n[sweep.validate]\nsamples = 1000000000000\nnoise = ["gaussian"]\n',
     ("[sweep.validate] samples: the 1 run would take at least about", "rollout-steps/s", "--force")),
    ('modes = ["det", "cc"]\nseeds = 100\niterations = 100000000\n',
     ("sweep.iterations: the 200 runs would take at least about", "iterations/s", "--force")),
])
def test_sweep_over_a_day_is_refused_with_an_estimate(capsys, tmp_path, text, needles):
    out = tmp_path / "out"
    cli_error(capsys, ["sweep", _spec(tmp_path, text), "--out", str(out), "--workers", "0"], *needles)
    assert not out.exists()


def test_too_many_workers_are_refused_with_an_estimate(capsys, tmp_path):
    import os

    out = tmp_path / "out"
    n = 4 * (os.cpu_count() or 1) + 1
    cli_error(capsys, ["sweep", _spec(tmp_path, 'modes = ["det"]\niterations = 20\n'), "--out", str(out),
                       "--workers", str(n)], f"--workers: {n:,} local processes", "GiB of memory",
              "per core", "--force")
    assert not out.exists()


def test_sweep_estimate_is_a_lower_bound_per_run(tmp_path):
    from ofdr.sweep.spec import ITERATIONS_PER_S, ROLLOUT_STEPS_PER_S, estimate_seconds, load_spec

    spec = load_spec(_spec(tmp_path, 'modes = ["det"]\nseeds = 3\niterations = 3000\n'
                                     '[sweep.validate]\nsamples = 1000\nnoise = ["gaussian", "sparse"]\n'))
    horizon = spec.scenarios["paper"].controller.horizon
    plans = 3 * 3000 / ITERATIONS_PER_S
    checks = 3 * 1000 * 2 * (horizon + 1) / ROLLOUT_STEPS_PER_S
    assert estimate_seconds(spec) == pytest.approx(plans + checks)
    assert estimate_seconds(spec, validation=False) == pytest.approx(plans)


# -- item 8: one Ctrl-C convention -------------------------------------------------------------

def test_compare_ctrl_c_exits_130_with_what_finished_marked(tmp_path):
    import json
    import sys

    from conftest import interrupt_when_ready

    out = tmp_path / "cmp"
    code, _, stderr = interrupt_when_ready(
        [sys.executable, "-m", "ofdr", "compare", "--modes", "det,cc", "--iterations", "1e8", "--force",
         "--quiet", "--no-figure", "--out", str(out)], tmp_path / "proc")
    assert code == 130, stderr
    doc = json.loads((out / "compare.json").read_text())
    assert doc["interrupted"] is True
    assert json.loads((out / "det" / "result.json").read_text())["interrupted"] is True
    assert "interrupted during det" in stderr and "Traceback" not in stderr


def test_readme_states_the_ctrl_c_convention():
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    import re

    assert re.search(r"stopped by Ctrl-C ends with exit\s+status 130", readme)
