"""Validate at scale: interruption keeps what was run, huge requests are estimated up front, a
progress bar only on a terminal and never with ``quiet``."""

from __future__ import annotations

import io
import json
import sys

import numpy as np
import pytest

import ofdr
from ofdr.errors import OptionError
from ofdr.montecarlo.noise import NoiseFamily, parse_families
from ofdr.montecarlo.validate import MAX_SAMPLES, ClosedLoop, parse_samples, validate
from ofdr.results.schema import load_plan


@pytest.fixture(scope="module")
def plan(one_obstacle):
    res = ofdr.plan(one_obstacle, mode="cc", iterations=600, seed=1)
    assert res.goal_reached
    return load_plan(res)


def small_chunks(plan) -> int:
    """``chunk_floats`` giving 256-rollout chunks."""
    return 256 * ClosedLoop(plan).D


FAMS = "gaussian,laplace,worst-case"


def _counts(fr):
    return (fr.samples, fr.violation.tolist(), fr.step_total.tolist(), fr.path_collision,
            fr.mean_error.tolist())


@pytest.mark.parametrize("how", ["callback-stop", "keyboard-interrupt-in-callback",
                                 "keyboard-interrupt-in-simulate"])
def test_interruption_keeps_the_completed_chunks(plan, monkeypatch, how):
    cf = small_chunks(plan)
    calls = []

    def progress(label, done, total):
        calls.append((label, done, total))
        if label == "laplace" and done == 768:
            if how == "callback-stop":
                return True
            if how == "keyboard-interrupt-in-callback":
                raise KeyboardInterrupt
        return False

    if how == "keyboard-interrupt-in-simulate":
        real, n = ClosedLoop.simulate, {"k": 0}

        def sim(self, eta, keep=0, estimate=False):
            n["k"] += 1
            if n["k"] == 8 + 4:  # gaussian: 8 chunks of 256; laplace: the 4th chunk
                raise KeyboardInterrupt
            return real(self, eta, keep, estimate)

        monkeypatch.setattr(ClosedLoop, "simulate", sim)
    rep = validate(plan, parse_families(FAMS), samples=2048, seed=3, chunk_floats=cf, progress=progress)
    assert rep.interrupted
    assert list(rep.families) == ["gaussian", "laplace"] and rep.not_run == ["worst-case"]
    assert rep.samples == 2048 and rep.samples_run == {"gaussian": 2048, "laplace": 768}
    doc = json.loads(json.dumps(rep.to_dict(), allow_nan=False))
    assert doc["interrupted"] is True and doc["samples_run"] == {"gaussian": 2048, "laplace": 768}
    assert doc["families"]["laplace"]["samples"] == 768 and doc["not_run"] == ["worst-case"]
    assert calls[0] == ("gaussian", 256, 2048)
    # The partial family is exactly the first 768 rollouts of an uninterrupted run.
    monkeypatch.undo()
    full = validate(plan, parse_families(FAMS), samples=768, seed=3, chunk_floats=cf)
    assert _counts(rep.families["laplace"]) == _counts(full.families["laplace"])
    assert not full.interrupted and full.not_run == []


def test_interruption_in_the_first_chunk_reports_nothing_run(plan):
    def progress(label, done, total):
        raise KeyboardInterrupt

    rep = validate(plan, parse_families("gaussian,sparse"), samples=1000, progress=progress,
                   chunk_floats=small_chunks(plan))
    # The first chunk completed before the callback: it is kept.
    assert rep.interrupted and rep.samples_run == {"gaussian": 256} and rep.not_run == ["sparse:0.05"]


def test_huge_requests_are_estimated_and_refused_up_front(plan):
    calls = []

    def progress(label, done, samples):
        calls.append(done)
        return False

    with pytest.raises(OptionError) as exc:
        validate(plan, parse_families("gaussian,sparse"), samples=10**13, progress=progress)
    msg = str(exc.value)
    # Refused after the first (measuring) chunk, not after running anything like the request.
    assert len(calls) <= 2 and max(calls, default=0) < 10**7
    assert msg.startswith("--samples: ") and "\n" not in msg
    assert ("years" in msg or "days" in msg) and "limit of 60 min" in msg and "--force" in msg
    assert "rollout-steps/s" in msg


def test_time_limit_and_force(plan):
    fams = [NoiseFamily("gaussian")]
    cf = small_chunks(plan)
    with pytest.raises(OptionError, match="limit of 0 s"):
        validate(plan, fams, samples=2000, chunk_floats=cf, time_limit_s=1e-9)
    rep = validate(plan, fams, samples=2000, chunk_floats=cf, time_limit_s=1e-9, force=True)
    assert rep.samples_run == {"gaussian": 2000}
    rep = validate(plan, fams, samples=2000, chunk_floats=cf, time_limit_s=None)
    assert rep.samples_run == {"gaussian": 2000}
    # A run done in its first chunk has nothing left to estimate.
    validate(plan, fams, samples=200, time_limit_s=1e-9)


@pytest.mark.parametrize("bad", [0, -3, 1.5, "100", True, np.float64(100.0), MAX_SAMPLES + 1])
def test_samples_must_be_a_whole_number_in_range(plan, bad):
    with pytest.raises(OptionError, match="--samples"):
        validate(plan, [NoiseFamily("gaussian")], samples=bad)


def test_numpy_integers_are_accepted(plan):
    rep = validate(plan, [NoiseFamily("gaussian")], samples=np.int64(300), seed=np.uint32(2))
    assert rep.samples == 300 and rep.seed == 2 and type(rep.samples) is int


@pytest.mark.parametrize("text, value", [("10000", 10000), ("2e4", 20000), ("1E10", 10**10),
                                         ("20_000", 20000), (" 7 ", 7)])
def test_parse_samples(text, value):
    assert parse_samples(text) == value


@pytest.mark.parametrize("text", ["0", "-1", "1.5", "1e16", "inf", "nan", "many", ""])
def test_parse_samples_refuses(text):
    with pytest.raises(OptionError, match="--samples"):
        parse_samples(text)


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.mark.parametrize("tty, quiet, shown", [(True, False, True), (True, True, False),
                                               (False, False, False)])
def test_progress_bar_only_on_a_terminal_and_not_quiet(plan, monkeypatch, tty, quiet, shown):
    err = _Tty() if tty else io.StringIO()
    out = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    monkeypatch.setattr(sys, "stdout", out)
    validate(plan, parse_families("gaussian,sparse"), samples=1024, chunk_floats=small_chunks(plan),
             quiet=quiet)
    assert out.getvalue() == ""  # never on stdout
    text = err.getvalue()
    if shown:
        assert "rollout" in text and "gaussian" in text
    else:
        assert text == ""
