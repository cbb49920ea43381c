"""One CLI convention (issue 9, item 10, and Ctrl-C without --out from item 8)."""

from __future__ import annotations

import re
import subprocess
import sys
import types
from pathlib import Path

import pytest
from conftest import interrupt_when_ready

import ofdr.cli.common as cli_common
import ofdr.cli.plan as cli_plan
import ofdr.cli.run as cli_run
import ofdr.cli.validate as cli_validate
from ofdr.cli import build_parser, main

README = Path(__file__).resolve().parents[1] / "README.md"


def _cli_error(capsys, argv) -> str:
    code = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, err
    assert len(err) == 1 and err[0].startswith("ofdr: error: "), err
    assert "Traceback" not in err[0] and "usage:" not in err[0]
    return err[0]


@pytest.fixture
def no_planning(monkeypatch):
    """Fail the test if a command starts planning (its mistakes must be found before any work)."""
    def refuse(*args, **kwargs):
        raise AssertionError("planning started before the arguments were checked")

    for module in (cli_plan, cli_run):  # the commands that plan
        monkeypatch.setattr(module, "_run_plan", refuse)


def _subparser(name):
    return build_parser().subparsers.choices[name]


def _flags(name):
    return {s for a in _subparser(name)._actions for s in a.option_strings}


def test_every_option_is_a_flag():
    from dataclasses import fields

    from ofdr.options import PlannerOptions

    for command in ("plan", "compare"):
        flags = _flags(command)
        for f in fields(PlannerOptions):
            if f.name == "mode":
                continue
            name = f.name.replace("_", "-")
            assert {f"--{name}", f"--no-{name}"} & flags, (command, f.name)


@pytest.mark.parametrize("page", ["README.md", "docs/options.md"])
def test_every_documented_option_is_a_flag(page):
    text = (README.parent / page).read_text()
    table = text.split("# Options", 1)[1].split("\n## ", 1)[0]
    names = [n for cell in re.findall(r"^\| ((?:`[a-z_]+`(?:, )?)+) \|", table, flags=re.M)
             for n in re.findall(r"`([a-z_]+)`", cell)]
    assert "kernel" in names and "mu_max" in names and len(names) >= 19
    for command in ("plan", "compare"):
        flags = _flags(command)
        for name in names:
            if name == "mode":
                want = "--mode" if command == "plan" else "--modes"
            elif name == "rewire":
                want = "--no-rewire"
            else:
                want = "--" + name.replace("_", "-")
            assert want in flags, (command, want)


@pytest.mark.parametrize("argv", [
    ["plan", "--quiet"], ["compare", "--quiet"], ["validate", "r.json", "--quiet"],
    ["scenarios", "--quiet"],
])
def test_quiet_is_accepted_by_every_command(argv):
    assert build_parser().parse_args(argv).quiet is True


def test_validate_passes_quiet_down(monkeypatch):
    seen = {}

    report = types.SimpleNamespace(notes=[], interrupted=False)

    def validate(plan, families, samples=10000, seed=0, *, quiet=False, **kwargs):
        seen.update(samples=samples, seed=seed, quiet=quiet)
        return report

    monkeypatch.setitem(sys.modules, "ofdr.montecarlo.validate", types.SimpleNamespace(validate=validate))
    monkeypatch.setitem(sys.modules, "ofdr.results.reader", types.SimpleNamespace(load_plan=lambda s: s))
    assert cli_validate._validate_one("plan", [], 7, 3, True) is report
    assert seen == {"samples": 7, "seed": 3, "quiet": True}


def test_one_naming_of_the_monte_carlo_seed():
    val, cmp_ = _subparser("validate"), _subparser("compare")
    a = build_parser().parse_args(["validate", "r.json", "--seed", "4"])
    b = build_parser().parse_args(["validate", "r.json", "--validate-seed", "4"])
    c = build_parser().parse_args(["compare", "--validate", "--validate-seed", "4", "--seed", "1"])
    assert a.validate_seed == b.validate_seed == c.validate_seed == 4 and c.seed == 1
    for p, flag in ((val, "--seed"), (cmp_, "--validate-seed")):
        action = next(x for x in p._actions if flag in x.option_strings)
        assert "Monte Carlo" in action.help and "not the planner's seed" in action.help
    planner_seed = next(x for x in cmp_._actions if "--seed" in x.option_strings)
    assert "planner" in planner_seed.help


@pytest.mark.parametrize("argv,field", [
    ([], "command: missing"),
    (["plna"], "command: invalid choice"),
    (["plan", "--alpah", "0.1"], "--alpah: unknown option of `ofdr plan` (did you mean --alpha?"),
    (["plan", "--alpha", "x"], "--alpha: invalid float value"),
    (["plan", "--mode", "gauss"], "--mode: invalid choice"),
    (["validate"], "result: missing"),
    (["compare", "stray"], "stray: unexpected argument"),
    (["plan", "--m", "0.3"], "--m: unknown option of `ofdr plan`"),
])
def test_argparse_errors_are_one_line(capsys, argv, field):
    assert _cli_error(capsys, argv).startswith(f"ofdr: error: {field}")


def test_python_dash_m_ofdr():
    r = subprocess.run([sys.executable, "-m", "ofdr", "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.startswith("ofdr ")
    r = subprocess.run([sys.executable, "-m", "ofdr", "plan", "--alpah", "1"], capture_output=True,
                       text=True)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0
    assert r.stderr.startswith("ofdr: error: --alpah")


@pytest.mark.parametrize("argv,field", [
    (["plan", "--max-step", "0.3", "--no-max-step"], "--no-max-step: contradicts --max-step"),
    (["compare", "--modes", "det,det"], "--modes: 'det' is listed twice"),
    (["compare", "--modes", "dr,dr/optimal"], "--modes: 'dr/optimal' is the same planner as 'dr'"),
    (["compare", "--modes", "cc,cc/face"], "--modes: 'cc/face' is the same planner as 'cc'"),
    (["compare", "--risk-allocation", "per-obstacle", "--modes", "dr,dr/per-obstacle"],
     "--modes: 'dr/per-obstacle' is the same planner as 'dr'"),
    (["compare", "--modes", "det,,cc"], "--modes: item 2"),
    (["compare", "--modes", "gauss"], "--modes: 'gauss': unknown mode"),
    (["compare", "--modes", "dr/face/polytope"], "--modes: 'dr/face/polytope': gives the bound twice"),
    (["compare", "--modes", "dr/bogus"], "--modes: 'dr/bogus'"),
    (["compare", "--modes", "det/polytope"], "--modes: det/polytope: risk_bound"),
    (["compare", "--risk-bound", "polytope"], "risk_bound: "),
    (["compare", "--figure", "cmp.jpg"], "--figure: 'cmp.jpg' must end in .png, .svg, .pdf"),
    (["compare", "--figure", "cmp.svg", "--no-figure"], "--figure: contradicts --no-figure"),
    (["compare", "--samples", "100"], "--samples: only used with --validate"),
    (["compare", "--validate-seed", "1"], "--validate-seed: only used with --validate"),
    (["compare", "--validate", "--noise", "bogus"], "--noise: unknown family"),
    (["compare", "--validate", "--samples", "0"], "--samples: "),
    (["plan", "--seed", "-1"], "seed: "),
    (["plan", "--time-budget", "-1"], "time_budget: "),
])
def test_contradictions_and_mistakes_are_refused_before_planning(capsys, no_planning, argv, field):
    assert _cli_error(capsys, argv + ["--quiet"]).startswith(f"ofdr: error: {field}")


def test_none_flags_reach_the_options(monkeypatch, capsys):
    seen = []

    def fake_run(scenario, opts, quiet, label="", force=False):
        seen.append(dict(opts))
        raise KeyboardInterrupt  # stop right there (exit 130)

    monkeypatch.setattr(cli_plan, "_run_plan", fake_run)
    assert main(["plan", "--max-step", "none", "--time-budget", "none", "--mu-max", "None"]) == 130
    assert main(["plan", "--no-max-step", "--kernel", "numpy"]) == 130
    assert seen[0] == {"max_step": "none", "time_budget": "none", "mu_max": "none"}
    assert seen[1] == {"max_step": "none", "kernel": "numpy"}
    capsys.readouterr()


def test_figure_path_and_format_are_passed_to_the_writer(monkeypatch, tmp_path, capsys):
    written = []
    fake = types.SimpleNamespace(save_compare_figure=lambda results, path: written.append(Path(path)))
    monkeypatch.setitem(sys.modules, "ofdr.plotting", fake)
    fig = tmp_path / "cmp.svg"
    assert main(["compare", "--modes", "det", "--iterations", "5", "--quiet", "--figure", str(fig)]) == 0
    assert written == [fig]
    capsys.readouterr()


def test_row_labels_show_bound_and_allocation(capsys):
    argv = ["compare", "--modes", "det,cc/uniform,dr,dr/polytope/per-obstacle", "--iterations", "5",
            "--quiet", "--no-figure"]
    assert main(argv) == 0
    labels = [line.split()[0] for line in capsys.readouterr().out.splitlines()[1:]]
    assert labels == ["det", "cc/uniform", "dr", "dr/polytope/per-obstacle"]
    # An allocation from a flag or the scenario's [planner] table shows in the label too.
    assert main(["plan", "--iterations", "3", "--quiet", "--risk-bound", "polytope",
                 "--risk-allocation", "per-obstacle"]) == 0
    assert capsys.readouterr().out.splitlines()[1].split()[0] == "dr/polytope/per-obstacle"
    assert main(["compare", "--scenario", "paper-code", "--iterations", "3", "--quiet", "--no-figure"]) == 0
    cap = capsys.readouterr()
    labels = [line.split()[0] for line in cap.out.splitlines()[1:]]
    assert labels == ["det", "cc/per-obstacle", "dr/per-obstacle"]
    assert "planned once" in cap.err


def test_ctrl_c_without_out_does_not_claim_to_write(tmp_path):
    code, _, stderr = interrupt_when_ready(
        [sys.executable, "-m", "ofdr", "plan", "--mode", "det", "--iterations", "100000000",
         "--force", "--quiet", "--no-figure"], tmp_path / "proc")
    assert code == 130, stderr
    assert "interrupted" in stderr and "writing" not in stderr
    assert "nothing is written without --out" in stderr


def test_the_ready_file_is_written_once_a_loop_runs(monkeypatch, tmp_path, capsys):
    """``OFDR_READY_FILE``: the sign the Ctrl-C tests wait for; not written before the loop begins."""
    import os

    ready = tmp_path / "ready"
    monkeypatch.setenv("OFDR_READY_FILE", str(ready))
    monkeypatch.setattr(cli_common, "_ready", False)
    assert main(["plan", "--iterations", "0", "--quiet", "--no-figure"]) == 2
    assert not ready.exists()
    # (progress is reported between chunks of iterations: a run of a few iterations may end first)
    assert main(["plan", "--mode", "det", "--iterations", "300", "--quiet", "--no-figure"]) == 0
    assert ready.read_text() == f"{os.getpid()}\n"
    capsys.readouterr()
