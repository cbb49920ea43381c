"""Outputs a program can trust: locations checked before work, one-line write failures, result
sets consistent under concurrent runs (run ids), nothing stale left, strict JSON everywhere."""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import DEADLINE_S

import ofdr
from ofdr.cli import main
from ofdr.cli import plan as cli_plan
from ofdr.errors import OfdrError, OutputError
from ofdr.results import atomic
from ofdr.results.files import (
    VALIDATE_FILES,
    check_output_dir,
    check_output_file,
    write_result,
    write_validation,
)

IS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0


def _strict_json(path: Path) -> Any:
    def refuse(token: str) -> None:
        raise AssertionError(f"{path}: non-standard JSON token {token}")

    return json.loads(path.read_text(), parse_constant=refuse)


def _png_run_id(path: Path) -> str:
    from PIL import Image

    with Image.open(path) as im:
        text = im.text["Description"]
    assert text.startswith("ofdr run_id=")
    return text.split("=", 1)[1]


def _run_ids(d: Path) -> set[str]:
    ids = {_strict_json(d / "result.json")["run_id"], str(np.load(d / "tree.npz")["run_id"])}
    if (d / "plan.png").exists():
        ids.add(_png_run_id(d / "plan.png"))
    return ids


@pytest.fixture(scope="module")
def small(paper):
    res = ofdr.plan(paper, mode="det", iterations=300, seed=0)
    assert res.goal_reached
    return res


# --------------------------------------------------------------------------- checks before work


def _file(path: Path, then: Path | None = None) -> Path:
    path.write_text("x")
    return then or path


@pytest.mark.parametrize("make,reason", [
    (lambda t: _file(t / "f"), "exists and is a regular file, not a directory"),
    (lambda t: Path("/dev/null"), "exists and is a character device, not a directory"),
    (lambda t: Path("/dev/null/sub"), "cannot be created: /dev/null is a character device"),
    (lambda t: Path("/proc/self/ofdr-out"), "under /proc, a virtual file system"),
    (lambda t: Path("/sys/ofdr-out"), "under /sys, a virtual file system"),
    (lambda t: _file(t / "f", t / "f" / "a" / "b"), "is a regular file, not a directory"),
    (lambda t: (t / "d" / "result.json").mkdir(parents=True) or t / "d",
     "result.json: is a directory, where ofdr writes the file result.json"),
])
def test_check_output_dir_refuses(tmp_path, make, reason):
    path = make(tmp_path)
    with pytest.raises(OutputError) as err:
        check_output_dir(path)
    msg = str(err.value)
    assert msg.startswith(str(path)) and reason in msg and "\n" not in msg


def test_check_output_dir_accepts_and_creates_nothing(tmp_path):
    assert check_output_dir(tmp_path) == tmp_path
    new = tmp_path / "a" / "b"
    assert check_output_dir(new) == new and not (tmp_path / "a").exists()
    assert list(tmp_path.iterdir()) == []  # the write probe leaves nothing behind


@pytest.mark.skipif(IS_ROOT, reason="root writes into read-only directories")
def test_check_output_dir_refuses_unwritable(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        with pytest.raises(OutputError, match="not writable"):
            check_output_dir(ro)
        with pytest.raises(OutputError, match="cannot be created: .* is not writable"):
            check_output_dir(ro / "new")
    finally:
        ro.chmod(0o755)


def test_check_output_dir_refuses_where_writing_fails(tmp_path, monkeypatch):
    # What a read-only mount looks like: permission bits say yes, creating a file says no.
    import tempfile

    def refuse(*a: Any, **k: Any) -> Any:
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(tempfile, "mkstemp", refuse)
    with pytest.raises(OutputError, match=r"directory is not writable \(Read-only file system\)"):
        check_output_dir(tmp_path)


def test_check_output_file(tmp_path):
    assert check_output_file(tmp_path / "new" / "f.svg") == tmp_path / "new" / "f.svg"
    fifo = tmp_path / "pipe.png"
    os.mkfifo(fifo)
    for path, reason in [(tmp_path / "f.jpg", "must end in .png, .svg, .pdf"),
                         (tmp_path, "must end in"),
                         (fifo, "exists and is a named pipe"),
                         (Path("/proc/self/f.png"), "under /proc"),
                         (Path("/dev/null/f.png"), "/dev/null: exists and is a character device")]:
        with pytest.raises(OutputError, match=reason):
            check_output_file(path)
    (tmp_path / "d.png").mkdir()
    with pytest.raises(OutputError, match="exists and is a directory"):
        check_output_file(tmp_path / "d.png")


def _no_planning(monkeypatch):
    def boom(*a: Any, **k: Any) -> Any:
        raise AssertionError("planned although the output location is bad")

    monkeypatch.setattr(cli_plan, "_run_plan", boom)  # plan and compare


def _one_line_error(capsys, argv: list[str]) -> str:
    """The one ``ofdr: error:`` line of a run that exits 2 (other lines are the run's notes)."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith("ofdr: error: ")]
    assert len(errors) == 1 and "Traceback" not in err, err
    return errors[0]


def test_cli_refuses_bad_outputs_before_any_work(tmp_path, capsys, monkeypatch, small):
    f = tmp_path / "file"
    f.write_text("x")
    (tmp_path / "holder" / "result.json").mkdir(parents=True)
    (tmp_path / "cmp").mkdir()
    (tmp_path / "cmp" / "det").write_text("x")  # where compare writes a directory
    _no_planning(monkeypatch)
    for argv, where in [
        (["plan", "--out", str(f)], f"{f}: exists and is a regular file"),
        (["plan", "--out", "/dev/null"], "/dev/null: exists and is a character device"),
        (["plan", "--out", "/proc/ofdr"], "/proc/ofdr: is under /proc"),
        (["plan", "--out", str(tmp_path / "holder")], "result.json: is a directory"),
        (["compare", "--out", str(f)], f"{f}: exists and is a regular file"),
        (["compare", "--out", str(tmp_path / "cmp"), "--modes", "det"], "det: is a regular file"),
        (["compare", "--figure", "/proc/ofdr.png"], "/proc/ofdr.png: is under /proc"),
        (["compare", "--figure", str(f / "x.png")], "is a regular file, not a directory"),
    ]:
        assert where in _one_line_error(capsys, argv + ["--quiet", "--iterations", "5"]), argv
    write_result(small, tmp_path / "run", figure=False)
    import ofdr.montecarlo.validate as mc

    monkeypatch.setattr(mc, "validate", lambda *a, **k: (_ for _ in ()).throw(AssertionError("ran")))
    msg = _one_line_error(capsys, ["validate", str(tmp_path / "run"), "--out", str(f), "--samples", "10"])
    assert f"{f}: exists and is a regular file" in msg


def test_cli_write_failure_is_one_line_and_leaves_nothing(tmp_path, capsys, monkeypatch):
    def full(src: Any, dst: Any) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(atomic, "_publish", full)
    out = tmp_path / "run"
    msg = _one_line_error(capsys, ["plan", "--mode", "det", "--iterations", "20", "--quiet", "--out",
                                   str(out)])
    assert f"{out}: could not write: No space left on device" in msg
    assert list(out.iterdir()) == []  # no partial set, no temporary directory


# --------------------------------------------------------------------------- consistent sets


def test_every_file_records_the_run(small, tmp_path):
    paths = write_result(small, tmp_path, figure=True)
    assert [p.name for p in paths] == ["tree.npz", "plan.png", "result.json"]
    assert _run_ids(tmp_path) == {small.run_id}
    assert len(small.run_id) == 32 and int(small.run_id, 16) >= 0
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_rewriting_a_directory_leaves_nothing_stale(paper, small, tmp_path):
    from ofdr.montecarlo.noise import parse_families
    from ofdr.montecarlo.validate import validate
    from ofdr.results.schema import load_plan

    write_result(small, tmp_path, figure=True)
    rep = validate(load_plan(tmp_path), parse_families("gaussian"), samples=200, seed=0)
    write_validation(rep, tmp_path, figure=True)
    assert {"plan.png", "validate.json", "validate.png"} <= {p.name for p in tmp_path.iterdir()}
    write_validation(rep, tmp_path, figure=False)  # a validation without figure: no old figure
    assert not (tmp_path / "validate.png").exists() and (tmp_path / "validate.json").exists()
    other = ofdr.plan(paper, mode="det", iterations=200, seed=1)
    write_result(other, tmp_path, figure=False)  # a new plan: no figure and no validation of the old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.json", "tree.npz"]
    assert _run_ids(tmp_path) == {other.run_id}


def test_validate_json_names_the_plan_it_validated(small, tmp_path, capsys):
    write_result(small, tmp_path / "run", figure=False)
    assert main(["validate", str(tmp_path / "run"), "--samples", "200", "--noise", "gaussian",
                 "--out", str(tmp_path / "v"), "--quiet"]) == 0
    doc = _strict_json(tmp_path / "v" / "validate.json")
    assert doc["plan"]["path"] == str((tmp_path / "run" / "result.json").resolve())
    assert doc["plan"]["run_id"] == small.run_id and doc["plan"]["seed"] == 0
    assert len(doc["plan"]["sha256"]) == 64 and len(doc["run_id"]) == 32
    assert doc["run_id"] != small.run_id
    assert _png_run_id(tmp_path / "v" / "validate.png") == doc["run_id"]
    capsys.readouterr()


@pytest.mark.slow
def test_concurrent_plans_into_one_directory_leave_one_run(tmp_path):
    out = tmp_path / "same"
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    for trial in range(3):
        procs = [subprocess.Popen(
            [sys.executable, "-m", "ofdr.cli", "plan", "--mode", "det", "--iterations", str(40 + 20 * i),
             "--seed", str(trial * 2 + i), "--quiet", "--out", str(out)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env) for i in range(2)]
        for p in procs:
            _, err = p.communicate(timeout=120)
            assert p.returncode == 0, err
        ids = _run_ids(out)
        assert len(ids) == 1, f"trial {trial}: files of different runs {ids}"
        assert sorted(p.name for p in out.iterdir()) == ["plan.png", "result.json", "tree.npz"]


def test_overlapping_writes_are_serialised(paper, small, tmp_path, monkeypatch):
    """Force the overlap: A's last rename waits until B has reached the directory's lock (which A
    holds) or finished. With the lock B cannot start its renames before A is done, so the
    directory ends with all of B; without it, B's set would be completed and then A's result.json
    renamed over it. Events, not sleeps: the same interleaving however loaded the machine is."""
    other = ofdr.plan(paper, mode="det", iterations=200, seed=1)
    a_waits, b_blocked_or_done = threading.Event(), threading.Event()
    real_publish, real_locked = atomic._publish, atomic.locked

    def publish(src: Path, dst: Path) -> None:
        if dst.name == "result.json" and threading.current_thread().name == "A":
            a_waits.set()
            assert b_blocked_or_done.wait(DEADLINE_S)
        real_publish(src, dst)

    def locked(directory: Path) -> Any:
        if threading.current_thread().name != "A":
            b_blocked_or_done.set()  # B is at the lock A holds: it cannot pass it before A is done
        return real_locked(directory)

    monkeypatch.setattr(atomic, "_publish", publish)
    monkeypatch.setattr(atomic, "locked", locked)
    failed: list[BaseException] = []

    def write_a() -> None:
        try:
            write_result(small, tmp_path, False)
        except BaseException as err:  # reported below, in the test's thread
            failed.append(err)

    a = threading.Thread(target=write_a, name="A")
    a.start()
    assert a_waits.wait(DEADLINE_S)  # A holds the lock, waiting in its last rename
    write_result(other, tmp_path, figure=False)
    b_blocked_or_done.set()
    a.join(DEADLINE_S)
    assert not a.is_alive() and not failed, failed
    ids = _run_ids(tmp_path)
    assert ids == {other.run_id}


# --------------------------------------------------------------------------- strict JSON everywhere


def test_every_written_json_file_is_strict(paper, tmp_path, capsys):
    free = paper.replace(name="free", obstacles=())
    toml = tmp_path / "free.toml"
    from ofdr.problem.files import dump_scenario_toml

    toml.write_text(dump_scenario_toml(free))
    cmp = tmp_path / "cmp"
    assert main(["compare", "--scenario", str(toml), "--modes", "det,cc", "--iterations", "300",
                 "--time-budget", "inf", "--quiet", "--no-figure", "--out", str(cmp)]) == 0
    assert main(["validate", str(cmp / "det"), "--samples", "100", "--noise", "gaussian", "--quiet",
                 "--no-figure", "--out", str(tmp_path / "v")]) == 0
    files = sorted(tmp_path.rglob("*.json"))
    assert {p.name for p in files} == {"compare.json", "result.json", "validate.json"}
    for p in files:
        _strict_json(p)
    doc = _strict_json(cmp / "det" / "result.json")
    assert doc["path"]["min_clearance"] is None and doc["options"]["time_budget"] is None
    comp = _strict_json(cmp / "compare.json")
    assert comp["results"]["det"]["run_id"] == doc["run_id"]
    capsys.readouterr()


def test_nan_is_never_written(tmp_path):
    from ofdr.results.files import write_json

    with pytest.raises(OutputError, match=r"x\.y is NaN"):
        write_json(tmp_path / "a.json", {"x": {"y": float("nan")}})
    assert not (tmp_path / "a.json").exists()
    assert issubclass(OutputError, OfdrError)
    assert VALIDATE_FILES == ("validate.json", "validate.png")
