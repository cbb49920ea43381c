"""Issue 22, items 3-9: CLI corners (parsing, paths, limits, messages, Ctrl-C)."""

from __future__ import annotations

import argparse

import pytest

import ofdr.cli as cli
import ofdr.cli.plan as cli_plan
import ofdr.cli.planning as cli_planning
import ofdr.cli.run as cli_run
import ofdr.cli.sweep as cli_sweep
from ofdr.cli import main


@pytest.fixture
def no_planning(monkeypatch):
    """Fail the test if a command starts planning (its mistakes must be found before any work)."""
    def refuse(*args, **kwargs):
        raise AssertionError("planning started before the arguments were checked")

    for module in (cli_plan, cli_run):  # the commands that plan
        monkeypatch.setattr(module, "_run_plan", refuse)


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


def test_families_is_another_spelling_of_noise():
    """``--families`` (the benchmarks' word) names the Monte Carlo's families as ``--noise`` does."""
    ap = cli.build_parser()
    for argv in (["validate", "r.json", "--families", "gaussian,laplace"],
                 ["compare", "--validate", "--families", "gaussian,laplace"]):
        assert ap.parse_args(argv).noise == "gaussian,laplace", argv
    assert ap.parse_args(["validate", "r.json", "--noise", "laplace"]).noise == "laplace"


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


DEEP = "/".join(["a" * 200] * 25)  # every name short enough, the whole path over 4096 bytes


@pytest.mark.parametrize("argv", [
    ["plan", "--scenario", LONG], ["plan", "--scenario", LONG + ".toml"],
    ["plan", "--scenario", DEEP + ".toml"], ["validate", DEEP], ["plan", "--out", DEEP],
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
    label = ("scenario file" if "--scenario" in argv else "result file" if argv[0] == "validate"
             else "spec file" if argv[0] == "sweep" else "")
    assert msg.startswith(f"ofdr: error: {label}"), msg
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
    monkeypatch.setattr(argparse.ArgumentParser, "parse_known_args", lambda self, argv=None: (args, []))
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

    monkeypatch.setattr(cli_plan, "_run_plan", stop)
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
    monkeypatch.setattr(cli_planning, "PLAN_TIME_LIMIT_S", 1e-6)
    monkeypatch.setattr(cli_planning, "PLAN_PROBE_S", 0.0)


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
    monkeypatch.setattr(cli_planning, "PLAN_TIME_LIMIT_S", 10.0)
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


def test_the_docs_state_the_ctrl_c_convention():
    import re

    from conftest import ROOT

    assert re.search(r"stopped by Ctrl-C ends with exit\s+status 130", (ROOT / "docs" / "cli.md").read_text())
    assert re.search(r"Ctrl-C stops cleanly.*exits 130", (ROOT / "README.md").read_text(), flags=re.S)


# -- item 6: messages that name the wrong field ------------------------------------------------

def _scenario_file(tmp_path, edit, name: str = "paper") -> str:
    """A scenario file: the built-in ``name`` with ``edit(dict)`` applied."""
    import tomli_w

    from ofdr.problem.builtin import get

    d = get(name).to_dict()
    d["planner"] = {k: ("none" if v is None else v) for k, v in d["planner"].items()}
    edit(d)
    path = tmp_path / "s.toml"
    path.write_text(tomli_w.dumps(d))
    return str(path)


def _set(section: str, key: str, value):
    def edit(d):
        d[section][key] = value
    return edit


def _drop_last(section: str, key: str, rows: bool = True, cols: bool = True):
    def edit(d):
        m = d[section][key]
        m = m[:-1] if rows else m
        d[section][key] = [row[:-1] for row in m] if cols else m
    return edit


def _add_col(section: str, key: str):
    def edit(d):
        d[section][key] = [[*row, 0.0] for row in d[section][key]]
    return edit


# paper: A 4x4, B 4x2, G 4x2, C 2x4, H 2x2, W 2x2, V 2x2
@pytest.mark.parametrize("edit, field", [
    (_drop_last("robot", "A"), "robot.A"),
    (_set("robot", "A", []), "robot.A"),
    (_add_col("robot", "A"), "robot.A"),
    (_set("robot", "A", [[1.0]]), "robot.A"),
    (_drop_last("robot", "B", cols=False), "robot.B"),
    (_drop_last("robot", "G", cols=False), "robot.G"),
    (_add_col("robot", "G"), "robot.G"),
    (_drop_last("sensor", "C", rows=False), "sensor.C"),
    (_add_col("sensor", "C"), "sensor.C"),
    (_add_col("sensor", "H"), "sensor.H"),
    (_drop_last("sensor", "H", rows=True, cols=False), "sensor.H"),
    (_drop_last("sensor", "H"), "sensor.H"),
    (_set("sensor", "H", []), "sensor.H"),
    (_drop_last("noise", "W"), "noise.W"),
    (_add_col("noise", "W"), "noise.W"),
    (_set("noise", "W", []), "noise.W"),
    (_drop_last("noise", "V"), "noise.V"),
    (_add_col("noise", "V"), "noise.V"),
    (_set("noise", "V", []), "noise.V"),
    (_drop_last("controller", "Q"), "controller.Q"),
    (_drop_last("controller", "QT"), "controller.QT"),
    (_add_col("controller", "R"), "controller.R"),
    (_drop_last("start", "cov"), "start.cov"),
])
def test_every_matrix_shape_message_names_its_field(capsys, no_planning, tmp_path, edit, field):
    path = _scenario_file(tmp_path, edit)
    msg = cli_error(capsys, ["plan", "--scenario", path])
    head = msg.removeprefix(f"ofdr: error: scenario file {path}: ").split(":", 1)[0]
    assert head == field, msg
    assert "any x any" not in msg and f"fix {field}" in msg, msg


@pytest.mark.parametrize("where", ["obstacles", "workspace", "goal"])
@pytest.mark.parametrize("vertices, needles", [
    ([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], ("vertices: each vertex is an [x, y] pair",
                                                         "got 3 numbers per vertex")),
    ([[0.0, 0.0], [1.0, 0.0]], ("needs at least 3 vertices", "got 2")),
])
def test_vertices_messages(capsys, no_planning, tmp_path, where, vertices, needles):
    def edit(d):
        target = d["obstacles"][0] if where == "obstacles" else d[where]
        target.clear()
        target["vertices"] = vertices
    cli_error(capsys, ["plan", "--scenario", _scenario_file(tmp_path, edit)], *needles)


def test_byte_order_mark_is_read(capsys, tmp_path, monkeypatch):
    from ofdr.problem.builtin import get
    from ofdr.problem.files import dump_scenario_toml, load_scenario_file

    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + dump_scenario_toml(get("paper")).encode())
    assert load_scenario_file(path).to_dict() == get("paper").to_dict()
    spec = tmp_path / "spec.toml"
    spec.write_bytes(b"\xef\xbb\xbf" + b'[sweep]\nname = "t"\nscenarios = ["bom.toml"]\nmodes = ["dr"]\n')
    from ofdr.sweep.spec import load_spec

    assert len(load_spec(spec).runs) == 1


def test_not_utf8_is_one_line(capsys, no_planning, tmp_path):
    path = tmp_path / "latin1.toml"
    path.write_bytes('name = "caf\xe9"\n'.encode("latin-1"))
    cli_error(capsys, ["plan", "--scenario", str(path)], str(path), "not UTF-8 text", "save it as UTF-8")


@pytest.fixture(scope="module")
def result_doc(tmp_path_factory):
    import json

    import ofdr
    from ofdr.results.files import write_result

    out = tmp_path_factory.mktemp("res")
    write_result(ofdr.plan("paper", mode="det", iterations=300, seed=1), out, figure=False)
    return json.loads((out / "result.json").read_text())


@pytest.mark.parametrize("key", ["alpha", "mode", "seed", "risk_allocation"])
@pytest.mark.parametrize("where", ["top", "options"])
def test_tampered_run_settings_name_both_places(capsys, tmp_path, result_doc, key, where):
    import copy
    import json

    doc = copy.deepcopy(result_doc)
    new = {"alpha": 0.1, "mode": "cc", "seed": 7, "risk_allocation": "uniform"}[key]
    (doc if where == "top" else doc["options"])[key] = new
    path = tmp_path / "r.json"
    path.write_text(json.dumps(doc))
    cli_error(capsys, ["validate", str(path), "--samples", "100", "--out", str(tmp_path / "v")],
              f"{key} / options.{key}: ", "restore the edited one, or plan again")
    assert not (tmp_path / "v").exists()


# -- item 7: nonsense accepted silently --------------------------------------------------------

@pytest.mark.parametrize("edit", ["drop", "rename", "workspace", "goal", "obstacle"])
def test_result_whose_scenario_and_model_disagree(capsys, tmp_path, result_doc, edit):
    import copy
    import json

    doc = copy.deepcopy(result_doc)
    if edit == "drop":
        doc["scenario"]["obstacles"].pop()
        needles = ("scenario.obstacles: has", "but model.obstacles has", "plan again")
    elif edit == "rename":
        doc["scenario"]["obstacles"][0]["name"] = "other"
        needles = ("scenario.obstacles[0].name: 'other' differs from model.obstacles[0].name",)
    elif edit == "obstacle":
        doc["scenario"]["obstacles"][1]["vertices"][0][0] += 0.3
        needles = ("scenario.obstacles[1].vertices: differ from model.obstacles[1].vertices", "plan again")
    else:
        doc["scenario"][edit]["vertices"][0][0] -= 0.05
        needles = (f"scenario.{edit}.vertices: differ from {edit}.vertices", "plan again")
    path = tmp_path / "r.json"
    path.write_text(json.dumps(doc))
    cli_error(capsys, ["validate", str(path), "--samples", "100"], *needles)


def _shrink(factor: float):
    """Every length of the map (workspace, goal, obstacles, start position) times ``factor``; the
    noise left as it is."""
    def edit(d):
        for region in [d["workspace"], d["goal"], *d["obstacles"]]:
            region["vertices"] = [[x * factor, y * factor] for x, y in region["vertices"]]
        d["start"]["mean"] = [v * factor if i < 2 else v for i, v in enumerate(d["start"]["mean"])]
    return edit


@pytest.mark.parametrize("factor", [1e-9, 1e-4])
def test_a_room_smaller_than_the_noise_is_refused(capsys, no_planning, tmp_path, factor):
    cli_error(capsys, ["plan", "--scenario", _scenario_file(tmp_path, _shrink(factor))],
              "workspace: ", "m across at its narrowest, less than the position's standard deviation",
              "check the units")


def test_a_room_that_fits_the_noise_is_accepted(tmp_path):
    from ofdr.problem.files import load_scenario_file

    load_scenario_file(_scenario_file(tmp_path, _shrink(0.5)))


@pytest.mark.parametrize("dt", [1e-300, 1e-9, 5e-7])
@pytest.mark.parametrize("name", ["paper", "unicycle"])
def test_a_time_step_below_a_microsecond_is_refused(capsys, no_planning, tmp_path, dt, name):
    path = _scenario_file(tmp_path, _set("robot", "dt", dt), name)
    cli_error(capsys, ["plan", "--scenario", path], "robot.dt: ", "below 1e-06 s", "give dt in seconds")


def test_a_landmark_at_the_start_is_refused(capsys, no_planning, tmp_path):
    def edit(d):
        x, y = d["start"]["mean"][:2]
        d["sensor"]["landmarks"] = [{"x": x + 1.0, "y": y}, {"x": x, "y": y}]
        p = 2 + 2 * 2  # position, then range and bearing per landmark
        d["noise"]["V"] = [[1e-3 if i == j else 0.0 for j in range(p)] for i in range(p)]
    cli_error(capsys, ["plan", "--scenario", _scenario_file(tmp_path, edit, "unicycle")],
              "sensor.landmarks[1]: at the start position", "bearing is undefined", "move the landmark")


def test_episodes_over_the_limit_are_refused_with_an_estimate(capsys, monkeypatch, tmp_path):
    monkeypatch.setattr(cli_planning, "PLAN_TIME_LIMIT_S", 1e-6)
    for module in (cli_planning, cli_run):  # the initial plan's probe and the episodes'
        monkeypatch.setattr(module, "PLAN_PROBE_S", 0.0)
    monkeypatch.setattr(cli_planning, "_check_plan_estimate", lambda *a: None)  # the initial plan passes
    out = tmp_path / "out"
    cli_error(capsys, ["run", "--episodes", "50", "--iterations", "400", "--quiet", "--no-figure",
                       "--out", str(out)],
              "--episodes: 50 episodes would take at least about", "episodes/s", "--force")
    assert not out.exists()


@pytest.mark.parametrize("text, key", [
    ('iterations = 1e2\n', "sweep.iterations"),
    ('seeds = [0, 1]\n[sweep.validate]\nsamples = 2e4\n', "sweep.validate.samples"),
    ('[sweep.planner]\nbetween_steps = 2.0\n', "between_steps"),
])
def test_toml_integers_written_as_floats_say_how_to_write_them(capsys, no_planning, tmp_path, text, key):
    cli_error(capsys, ["sweep", _spec(tmp_path, 'modes = ["dr"]\n' + text), "--out", str(tmp_path / "o")],
              key, "expected an integer", "as a float: write")


def test_planner_table_integer_written_as_float(capsys, no_planning, tmp_path):
    def edit(d):
        d["planner"]["iterations"] = 1e2
    cli_error(capsys, ["plan", "--scenario", _scenario_file(tmp_path, edit)], "planner.iterations: ",
              "as a float: write 100")


def test_replanning_over_the_limit_is_refused_with_an_estimate(capsys, tmp_path):
    out = tmp_path / "out"
    cli_error(capsys, ["run", "--iterations", "400", "--episodes", "1000", "--replan", "edge",
                       "--replan-iterations", "1e7", "--quiet", "--no-figure", "--out", str(out)],
              "--replan-iterations: 1,000 episodes x about", "replans x", "would take at least about",
              "iterations/s", "--force")
    assert not out.exists()


@pytest.mark.parametrize("kind", ["device", "fifo"])
@pytest.mark.parametrize("command", ["plan", "validate", "sweep"])
def test_devices_and_pipes_are_not_read(capsys, no_planning, tmp_path, kind, command):
    import os

    if kind == "device":
        path = "/dev/zero"  # read_bytes() would never end
    else:
        path = str(tmp_path / "pipe.toml")
        os.mkfifo(path)  # opening it would block until a writer comes
    argv = {"plan": ["plan", "--scenario", path], "validate": ["validate", path],
            "sweep": ["sweep", path, "--out", str(tmp_path / "o")]}[command]
    what = "a character device" if kind == "device" else "a named pipe"
    cli_error(capsys, argv, f"{path}: is {what}, not a file")
    assert not (tmp_path / "o").exists()


def test_an_empty_scenario_name_in_a_spec(capsys, no_planning, tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text('[sweep]\nname = "t"\nscenarios = [""]\n')
    cli_error(capsys, ["sweep", str(spec), "--out", str(tmp_path / "o")], "sweep.scenarios[0]: is empty")


def test_sweep_limit_on_a_cluster_counts_its_workers(tmp_path):
    from ofdr.errors import OptionError
    from ofdr.sweep.spec import load_spec

    spec = load_spec(_spec(tmp_path, 'modes = ["det", "cc"]\nseeds = 100\niterations = 100000000\n'))
    with pytest.raises(OptionError, match="on the cluster's 2 workers"):
        cli_sweep._check_sweep_limits(spec, None, cluster=2)
    cli_sweep._check_sweep_limits(spec, None, cluster=200)  # 200 runs on 200 workers: about an hour
