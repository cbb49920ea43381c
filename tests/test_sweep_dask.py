"""Sweeps on a real local Dask cluster (2 worker processes): the same records as serial, a failing
run recorded, a worker killed mid-sweep, and ``ofdr sweep`` killed by SIGKILL and resumed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import pytest
from conftest import DEADLINE_S, sigint_as_at_a_terminal

import ofdr
from ofdr.cli import main
from ofdr.problem.files import dump_scenario_toml
from ofdr.sweep.records import NONDETERMINISTIC

pytest.importorskip("distributed")
pytestmark = pytest.mark.slow  # a Dask cluster per module, sweeps in subprocesses

SPEC = """
[sweep]
name = "cluster"
scenarios = ["paper", "open.toml"]
modes = ["det", "dr/per-obstacle"]
alpha = [0.05, 0.1]
seeds = 2
iterations = 150
[sweep.validate]
samples = 300
noise = ["worst-case"]      # nothing to attack in open.toml: its validated runs raise (recorded)
"""


def strip(records):
    return [{k: v for k, v in r.items() if k not in NONDETERMINISTIC} for r in records]


@pytest.fixture(scope="module")
def client():
    from ofdr.sweep.run import _local_client

    with _local_client(2) as c:
        yield c


@pytest.fixture(scope="module")
def spec_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("cluster")
    open_room = ofdr.scenarios.paper().replace(name="open", obstacles=())
    (d / "open.toml").write_text(dump_scenario_toml(open_room))
    (d / "spec.toml").write_text(SPEC)
    return d


def test_distributed_records_equal_serial_records_and_failures_are_recorded(client, spec_dir):
    serial = ofdr.sweep(spec_dir / "spec.toml", out=spec_dir / "serial", workers=0)
    dist = ofdr.sweep(spec_dir / "spec.toml", client, out=spec_dir / "dist")
    assert len(dist.records) == len(serial.records) == 16
    assert strip(dist.records) == strip(serial.records)
    # the runs really ran on the workers, each warmed up once
    assert all(not r["worker"].endswith(f":{os.getpid()}") for r in dist.records)
    assert len(dist.warm_up_s) == 2 and all(v > 0 for v in dist.warm_up_s.values())
    failed = [r for r in dist.records if r["status"] == "error"]
    assert failed and {r["scenario"] for r in failed} == {"open.toml"}
    assert all(r["error"].startswith("NothingToAttack: ") and r["goal_reached"] for r in failed)
    assert dist.failed == len(failed)
    ok_paper = [r for r in dist.records if r["scenario"] == "paper" and r["goal_reached"]]
    assert ok_paper and all(r["status"] == "ok" and r["worst-case.worst_ratio"] > 0 for r in ok_paper)


def test_a_killed_worker_loses_no_run(client, spec_dir, tmp_path):
    """SIGKILL one worker while runs are in flight: Dask redoes its run elsewhere; nothing is lost."""
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC.replace('scenarios = ["paper", "open.toml"]', 'scenarios = ["paper"]')
                    .replace("seeds = 2", "seeds = 6")
                    .replace('noise = ["worst-case"]', 'noise = ["gaussian"]'))
    out = tmp_path / "out"
    box: dict = {}
    worker = threading.Thread(target=lambda: box.update(res=ofdr.sweep(spec, client, out=out)))
    worker.start()
    deadline = time.monotonic() + DEADLINE_S
    while not list((out / "parts").glob("*.parquet")):
        assert worker.is_alive(), "the sweep ended before it wrote a record"
        assert time.monotonic() < deadline, f"the sweep wrote no records in {DEADLINE_S:.0f} s"
        time.sleep(0.02)
    pids = client.run(os.getpid)
    victim = sorted(pids.values())[0]
    os.kill(victim, signal.SIGKILL)
    worker.join(timeout=DEADLINE_S)
    assert not worker.is_alive(), f"the sweep did not finish in {DEADLINE_S:.0f} s after the kill"
    res = box["res"]
    assert res.complete and res.failed == 0 and len(res.records) == 24
    assert strip(res.records) == strip(ofdr.sweep(spec, out=tmp_path / "serial", workers=0).records)


def test_sigkill_of_the_sweep_then_resume(tmp_path, capsys):
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC.replace('scenarios = ["paper", "open.toml"]', 'scenarios = ["paper"]')
                    .replace('modes = ["det", "dr/per-obstacle"]', 'modes = ["dr", "dr/per-obstacle"]')
                    .replace("seeds = 2", "seeds = 6").replace("iterations = 150", "iterations = 300")
                    .replace('noise = ["worst-case"]', 'noise = ["gaussian"]'))
    out = tmp_path / "out"
    # A new session: the SIGKILL goes to the sweep and its worker processes, as when a machine dies.
    argv = [sys.executable, "-m", "ofdr", "sweep", str(spec), "--out", str(out), "--workers", "2", "--quiet"]
    proc = subprocess.Popen(argv, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + DEADLINE_S
    try:
        while len(list((out / "parts").glob("*.parquet"))) < 2 and proc.poll() is None:
            assert time.monotonic() < deadline, f"the sweep wrote no records in {DEADLINE_S:.0f} s"
            time.sleep(0.01)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read() if proc.stderr else ""
    before = {r["key"]: r["record_id"] for r in ofdr.sweep.read_records(out)}
    assert 2 <= len(before) < 24, len(before)

    assert main(["sweep", str(spec), "--out", str(out), "--workers", "0", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert f"resuming {out}: {len(before)} of 24 runs already done, not redone" in err
    after = ofdr.sweep.read_records(out)
    assert len(after) == 24 and len({r["key"] for r in after}) == 24
    assert {r["key"]: r["record_id"] for r in after if r["key"] in before} == before
    assert not list((out / "parts").iterdir())
    # and the records are those of one uninterrupted sweep
    whole = ofdr.sweep(spec, out=tmp_path / "whole", workers=0)
    assert strip(after) == strip(whole.records)


def test_ctrl_c_of_a_distributed_sweep_writes_what_finished(tmp_path):
    """SIGINT to the whole process group, as Ctrl-C in a terminal: exit 130, no worker tracebacks."""
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC.replace('scenarios = ["paper", "open.toml"]', 'scenarios = ["paper"]')
                    .replace("seeds = 2", "seeds = 8").replace("iterations = 150", "iterations = 300")
                    .replace('noise = ["worst-case"]', 'noise = ["gaussian"]'))
    out = tmp_path / "out"
    argv = [sys.executable, "-m", "ofdr", "sweep", str(spec), "--out", str(out), "--workers", "2", "--quiet"]
    proc = subprocess.Popen(argv, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, preexec_fn=sigint_as_at_a_terminal)
    deadline = time.monotonic() + DEADLINE_S
    while not list((out / "parts").glob("*.parquet")) and proc.poll() is None:
        assert time.monotonic() < deadline, f"the sweep wrote no records in {DEADLINE_S:.0f} s"
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=DEADLINE_S)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert "ofdr: interrupted;" in stderr and "the same command resumes" in stderr
    done = ofdr.sweep.read_records(out / "runs.parquet")
    assert 1 <= len(done) < 32
    assert f"{len(done)} of 32 in" in stdout
    assert (out / "summary.csv").is_file() and (out / "benchmark.db").is_file()


def test_ctrl_c_quiets_the_teardown_loggers_before_the_interrupt_unwinds():
    """The SIGINT handler itself quiets tornado/distributed, so the first ``except`` that sees the
    KeyboardInterrupt (distributed's ``sync``, which schedules the callback that logs a traceback)
    already runs with them quiet: quieting them later raced with the event-loop thread."""
    import logging

    from ofdr.sweep.run import QUIET_AFTER_CTRL_C, _quiet_after_ctrl_c

    loggers = [logging.getLogger(name) for name in QUIET_AFTER_CTRL_C]
    before = [lg.level for lg in loggers]
    handler = signal.getsignal(signal.SIGINT)
    seen = []
    try:
        with pytest.raises(KeyboardInterrupt), _quiet_after_ctrl_c():
            assert all(lg.level <= logging.ERROR for lg in loggers)
            try:
                signal.raise_signal(signal.SIGINT)
            except KeyboardInterrupt:
                seen = [lg.level for lg in loggers]
                raise
        assert seen and all(level > logging.CRITICAL for level in seen)
        assert signal.getsignal(signal.SIGINT) is handler
    finally:
        for lg, level in zip(loggers, before, strict=True):
            lg.setLevel(level)
