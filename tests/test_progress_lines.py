"""Steps longer than a few seconds say so on stderr when no progress bar shows them (issue 22 item 2):
set-up, planning into a log, writing and drawing. ``OFDR_SLOW_STEP_S`` sets the threshold, so these
tests do not depend on how long a step takes (0: every step says so at once; 1e9: none does)."""

from __future__ import annotations

import re

import pytest

import ofdr
from ofdr.cli import main


def _plan(tmp_path, capsys, *extra: str) -> tuple[int, list[str]]:
    code = main(["plan", "--iterations", "20", "--out", str(tmp_path / "out"), *extra])
    return code, capsys.readouterr().err.strip().splitlines()


def test_every_step_says_what_it_does_and_how_long_it_took(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("OFDR_SLOW_STEP_S", "0")
    code, err = _plan(tmp_path, capsys)
    assert code == 0
    steps = [line for line in err if not line.startswith("ofdr: warning:")]
    starts = [line[len("ofdr: "):-len(" ...")] for line in steps if line.endswith(" ...")]
    n = len(ofdr.scenarios.get("paper").obstacles)
    assert starts == [f"setting up paper ({n} obstacles)", "planning paper: 20 iterations",
                      f"writing {tmp_path / 'out'} (drawing the figure)"]
    for what in starts:  # each start has its end, after it, with a time
        begin = steps.index(f"ofdr: {what} ...")
        done = rf"ofdr: {re.escape(what)}: done in \d+\.\d s"
        end = [i for i, line in enumerate(steps) if re.fullmatch(done, line)]
        assert len(end) == 1 and end[0] > begin


def test_quick_steps_and_quiet_runs_say_nothing(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("OFDR_SLOW_STEP_S", "1e9")
    code, err = _plan(tmp_path / "a", capsys)
    assert code == 0 and not [line for line in err if line.endswith(" ...") or " done in " in line]
    monkeypatch.setenv("OFDR_SLOW_STEP_S", "0")
    code, err = _plan(tmp_path / "b", capsys, "--quiet")
    assert code == 0 and not [line for line in err if line.endswith(" ...") or " done in " in line]


@pytest.mark.parametrize("value", ["soon", "nan"])
def test_a_bad_threshold_is_one_line(tmp_path, capsys, monkeypatch, value):
    monkeypatch.setenv("OFDR_SLOW_STEP_S", value)
    code, err = _plan(tmp_path, capsys)
    assert code == 2 and len(err) == 1
    assert err[0].startswith("ofdr: error: OFDR_SLOW_STEP_S: must be a number")
    assert not (tmp_path / "out").exists()
