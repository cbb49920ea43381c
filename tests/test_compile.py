"""``ofdr compile``: parts, progress, interruption and resumption; first-use notices with measured times
(issue 19 item 5, issue 22 item 2)."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import warnings

import pytest
from conftest import interrupt_when_ready

import ofdr
from ofdr import compile as compile_mod
from ofdr.cli import compile as cli_compile
from ofdr.cli import main
from ofdr.errors import CompileNotice
from ofdr.options import PlannerOptions
from ofdr.planning.planner import Planner
from ofdr.risk._jit import HAVE_NUMBA

needs_numba = pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed")


def test_select_adds_what_a_part_needs_in_build_order():
    keys = lambda names: [p.key for p in compile_mod.select(names)]  # noqa: E731
    assert keys(None) == keys([]) == keys(["all"]) == [p.key for p in compile_mod.PARTS]
    assert keys(["linear"]) == ["checks", "linear"]  # a linear-robot user builds nothing nonlinear
    assert keys(["paper"]) == ["checks", "linear"]
    assert keys(["nonlinear-loop-ekf"]) == ["checks", "nonlinear-ekf", "nonlinear-loop-ekf"]
    assert keys(["ekf"]) == keys(["nonlinear-loop-ekf"])  # an EKF user builds no UKF part
    assert keys(["ukf"]) == ["checks", "nonlinear-ukf", "nonlinear-loop-ukf"]
    assert keys(["nonlinear-loop"]) == ["checks", "nonlinear-ekf", "nonlinear-ukf", "nonlinear-loop-ekf",
                                        "nonlinear-loop-ukf"]
    assert keys(["nonlinear"]) == ["checks", "nonlinear-ekf", "nonlinear-ukf"]
    assert keys(["montecarlo", "checks"]) == ["checks", "nonlinear-ekf", "nonlinear-ukf", "montecarlo"]
    assert "linear" not in keys(["unicycle"])
    assert [k for k in keys(["all"]) if k not in keys(["unicycle"])] == ["linear"]
    for part in compile_mod.PARTS:  # every need is built before the part
        order = keys([part.key])
        assert order[-1] == part.key and all(order.index(n) < order.index(part.key) for n in part.needs)


@pytest.mark.parametrize("names, fragment", [(["bogus"], "unknown part 'bogus'"),
                                             ([""], "an empty part name")])
def test_unknown_part_is_one_line_naming_it(names, fragment, capsys):
    with pytest.raises(ofdr.OptionError, match=fragment):
        compile_mod.select(names)
    assert main(["compile", *names]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ofdr: error: compile: ") and "checks, linear" in err[0]


def test_every_part_and_loop_kind_has_a_measured_time(monkeypatch):
    from ofdr.planning import compiled

    assert set(compile_mod.MEASURED) == {p.key for p in compile_mod.PARTS}
    assert set(compile_mod.LOOP_PARTS) == set(compiled.KINDS)
    for lighter, heavier in compile_mod.MEASURED.values():
        assert lighter is not None or heavier is not None
        assert all(v is None or v > 0 for v in (lighter, heavier))
        assert lighter is None or heavier is None or lighter <= heavier
    assert "not measured oversubscribed" in compile_mod.measured_text(["checks", "montecarlo"])
    monkeypatch.setitem(compile_mod.MEASURED, "nonlinear-loop-ekf", (None, 397.0))  # a part not timed quiet
    assert compile_mod.measured_text(["checks", "nonlinear-loop-ekf"]).startswith(
        "measured on a 2-core machine: not measured quiet, ")
    text = compile_mod.measured_text(["checks", "linear"])
    q = sum(compile_mod.MEASURED[k][0] or 0.0 for k in ("checks", "linear"))
    assert compile_mod.duration_text(q) in text and all(c in text for c in compile_mod.CONDITIONS)
    assert compile_mod.duration_text(59) == "59 s" and compile_mod.duration_text(600) == "10 min"
    assert compile_mod.duration_text(236) == "3.9 min" and compile_mod.duration_text(3600) == "60 min"


def test_notices_say_the_measured_time_and_the_way_ahead():
    for key in compile_mod.MEASURED:
        for background in (False, True):
            text = compile_mod.first_use_notice(key, background)
            assert compile_mod.measured_text([key]) in text and "`ofdr compile`" in text
            assert f"`ofdr compile {key}`" in text  # the smallest build that covers it
    assert "Python loop" in compile_mod.first_use_notice("linear", background=True)


@needs_numba
def test_planner_says_when_the_loop_compiles_now_or_in_the_background(monkeypatch):
    from ofdr.planning import compiled

    sc = ofdr.scenarios.get("paper")
    monkeypatch.setattr(compiled, "is_loaded", lambda *a: False)
    monkeypatch.setattr(compiled, "is_compiled", lambda *a: False)  # first use
    monkeypatch.setattr(compiled, "start_background_compile", lambda *a: True)
    monkeypatch.setattr(compiled, "CompiledLoop", lambda planner: object())  # nothing compiles here
    monkeypatch.setattr(compile_mod, "_NOTIFIED", set())

    def notices(**env: str) -> list[str]:
        for k, v in env.items():
            monkeypatch.setenv(k, v)
        compile_mod._NOTIFIED.clear()
        with warnings.catch_warnings(record=True) as got:
            warnings.simplefilter("always")
            Planner(sc, PlannerOptions(iterations=400))
        return [str(w.message) for w in got if issubclass(w.category, CompileNotice)]

    assert notices(OFDR_COMPILE="background") == [compile_mod.first_use_notice("linear", background=True)]
    assert notices(OFDR_COMPILE="foreground") == [compile_mod.first_use_notice("linear")]
    monkeypatch.setattr(compiled, "is_compiled", lambda *a: True)  # cached: nothing to say
    assert notices(OFDR_COMPILE="background") == []
    monkeypatch.setattr(compiled, "is_compiled", lambda *a: False)
    monkeypatch.setattr(compiled, "start_background_compile", lambda *a: False)  # OFDR_COMPILE=off
    assert notices(OFDR_COMPILE="background") == []


def test_nothing_to_compile_without_numba_is_one_line():
    env = {**os.environ, "OFDR_DISABLE_NUMBA": "1"}
    out = subprocess.run([sys.executable, "-m", "ofdr", "compile"], capture_output=True, text=True, env=env)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "numba is not installed" in lines[0] and "same results" in lines[0]
    listing = subprocess.run([sys.executable, "-m", "ofdr", "compile", "--list"], capture_output=True,
                             text=True, env=env)
    assert listing.returncode == 0 and "nothing to compile" in listing.stderr
    assert all(key in listing.stdout for key in compile_mod.MEASURED)


@needs_numba
def test_a_failed_part_is_reported_and_not_marked(monkeypatch, capsys):
    def broken() -> None:
        raise RuntimeError("kaputt")

    part = dataclasses.replace(compile_mod._BY_KEY["checks"], build=broken, owner_cached=lambda: False)
    monkeypatch.setattr(compile_mod, "_BY_KEY", {**compile_mod._BY_KEY, "checks": part})
    monkeypatch.setattr(compile_mod, "PARTS", (part,))
    written = []
    monkeypatch.setattr(compile_mod, "_write_marker", written.append)
    with pytest.raises(RuntimeError, match="kaputt"):
        compile_mod.compile_parts(["checks"], in_process=True)
    assert written == []

    def fails(*a, **k):
        raise RuntimeError("building the edge checks failed (exit status 1):\nTraceback ...\nkaputt")

    monkeypatch.setattr(cli_compile, "compile_parts", fails)  # what `ofdr compile` calls
    assert main(["compile", "checks", "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == "ofdr: error: compile: building the edge checks failed (exit status 1):"
    assert "kaputt" in err[-2]


@needs_numba
@pytest.mark.slow
def test_compile_is_interrupted_resumed_and_then_cached(tmp_path, monkeypatch):
    """In an empty numba cache: Ctrl-C during a part (exit 130, said, nothing marked), then the
    same command builds it with a progress line before and after, and a third call finds it cached."""
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "cache"))  # interrupt_when_ready passes it on
    ofdr_cmd = [sys.executable, "-m", "ofdr", "compile"]
    code, _, err = interrupt_when_ready([*ofdr_cmd, "checks"], tmp_path / "int")
    assert code == 130, err
    assert "interrupted while compiling the edge checks and union screen" in err
    assert "kept: 0 finished parts" in err and "Traceback" not in err

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([*ofdr_cmd, *args], capture_output=True, text=True, env=dict(os.environ))

    assert "not built" in run("--list", "checks").stdout
    done = run("checks")
    assert done.returncode == 0, done.stderr
    lines = done.stderr.strip().splitlines()
    assert "[1/1] edge checks and union screen: compiling (measured on a 2-core machine" in lines[1]
    assert "[1/1] edge checks and union screen: done in" in lines[2]
    assert done.stdout.startswith("ofdr compile: 1 part compiled in ")
    assert "cached" in run("--list", "checks").stdout.splitlines()[1]
    again = run("checks")
    assert "cached already" in again.stderr and again.stdout.startswith("ofdr compile: 0 parts compiled")
    assert list((tmp_path / "cache").rglob("ofdr-compile-checks-*.ok"))


@needs_numba
def test_a_lock_is_alive_only_while_its_process_runs(tmp_path, monkeypatch):
    """A background compile's lock names its process: a lock of a process that is gone (or an
    unreadable one) is stale, whatever its age, and a new compile may start."""
    from ofdr.planning import compiled

    marker = tmp_path / "ofdr-loop-LinearEdges-x.ok"
    monkeypatch.setattr(compiled, "_marker", lambda kind="LinearEdges": marker)
    lock = marker.with_suffix(".lock")
    assert not compiled.is_compiling()
    lock.write_text(f"{os.getpid()}\n")
    assert compiled.is_compiling()
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    lock.write_text(f"{gone.pid}\n")
    assert not compiled.is_compiling()
    lock.write_text("not a pid")
    assert not compiled.is_compiling()
    lock.write_text(f"{os.getpid()}\n")
    old = lock.stat().st_mtime - compiled._LOCK_SECONDS - 1
    os.utime(lock, (old, old))
    assert not compiled.is_compiling()  # too old: a reused process id
