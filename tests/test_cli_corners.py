"""Issue 22, items 3-9: CLI corners (parsing, paths, limits, messages, Ctrl-C)."""

from __future__ import annotations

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
