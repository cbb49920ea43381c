"""Running a campaign: serially in this process or on a Dask distributed cluster.

* ``workers=0``: every run in this process, in grid order (debugging; no Dask needed).
* ``client=None`` and ``workers=N`` (default: the machine's cores): a local cluster of ``N``
  single-threaded worker processes, closed at the end.
* ``client``: a :class:`distributed.Client` of a running cluster (``Client("tcp://host:8786")``).

Each worker is warmed once (:class:`WarmUp`, a worker plugin: a tiny plan in every distinct
mode/bound of the campaign compiles or loads the numba kernels) before it takes runs, and again
if it is replaced. Runs are submitted as tasks with ``retries=1``; on a local cluster the
scheduler's ``allowed-failures`` is 1, so a run whose worker dies is redone once elsewhere and a
second death records the run as failed (``KilledWorker``). A run that raises is recorded with
its error; the sweep goes on. The client writes each record as its result arrives
(:class:`~ofdr.sweep.records.RecordStore`), so records are the same whatever the completion order.

Ctrl-C (KeyboardInterrupt) stops the sweep: runs in flight are cancelled, the finished ones are
consolidated into ``runs.parquet`` and summarised; the same command resumes.
"""

from __future__ import annotations

import datetime
import logging
import os
import signal
import socket
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import ofdr
from ofdr.belief.factory import propagator_for
from ofdr.montecarlo.validate import validate
from ofdr.planning import compiled
from ofdr.problem.scenario import Scenario
from ofdr.sweep.benchmark_db import write_database
from ofdr.sweep.records import (
    RecordStore,
    StoreState,
    base_record,
    error_text,
    plan_fields,
    read_records,
    validation_fields,
)
from ofdr.sweep.spec import RunSpec, SweepError, SweepSpec, load_spec
from ofdr.sweep.summary import write_outputs


def _now() -> datetime.datetime:
    return datetime.datetime.now(datetime.UTC)


def execute_run(run: RunSpec, scenario: Scenario) -> dict[str, Any]:
    """Plan one run and, when it reaches the goal, check it by Monte Carlo; its record.

    An exception (any :class:`Exception`) is recorded (``status = "error"``, ``error`` its type and
    message) instead of raised. A plan or check stopped by Ctrl-C raises KeyboardInterrupt: an
    interrupted run is not finished and is not recorded.
    """
    rec = base_record(run)
    rec["started"] = _now()
    rec["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    rec["record_id"] = uuid.uuid4().hex
    t0 = time.perf_counter()
    try:
        res = ofdr.plan(scenario, **run.given)  # exactly what `ofdr plan` does with the record's command
        if res.interrupted:
            raise KeyboardInterrupt
        rec.update(plan_fields(res))
        if run.validate is not None and res.goal_reached:
            report = validate(res.to_plan(), run.validate.families(), samples=run.validate.samples,
                              seed=run.validate_seed or 0, quiet=True, time_limit_s=None)
            if report.interrupted:
                raise KeyboardInterrupt
            rec.update(validation_fields(report, run.validate.noise))
        rec["status"] = "ok"
    except Exception as err:  # recorded, never fatal to the sweep
        rec["status"] = "error"
        rec["error"] = error_text(err)
    rec["finished"] = _now()
    rec["wall_s"] = time.perf_counter() - t0
    return rec


def warm_up(modes: list[tuple[str, str, str]]) -> float:
    """Load the compiled planner loop and plan a few iterations in each (mode, bound, allocation):
    numba compiles (or loads from its disk cache) the code these runs use, once per process.
    Returns the seconds it took."""
    t0 = time.perf_counter()
    if compiled.HAVE_NUMBA:
        try:  # the compiled planner loop: loaded from numba's cache, or compiled (minutes) once
            if compiled.compile_mode() != "off":  # OFDR_COMPILE=off: never start a compile
                compiled.compile_now()
        except Exception:  # noqa: BLE001 - best effort, as below: the Python loop grows the same trees
            pass
    for mode, bound, alloc in modes:
        try:
            ofdr.plan("paper", mode=mode, risk_bound=bound, risk_allocation=alloc, iterations=30)
        except Exception:  # noqa: BLE001 - warming is best effort; a real run reports real errors
            pass
    return time.perf_counter() - t0


def _load_belief_kernels(spec: SweepSpec) -> None:
    """Every scenario's belief propagator, built once here before the workers start: a nonlinear
    robot's kernels compile (minutes, with a notice) or load now, and the workers then find them in
    numba's disk cache instead of all compiling at once (a linear robot's costs milliseconds)."""
    for scenario in spec.scenarios.values():
        try:
            propagator_for(scenario)
        except Exception:  # noqa: BLE001 - a scenario that cannot be planned: its runs record why
            pass


def _modes(spec: SweepSpec) -> list[tuple[str, str, str]]:
    return sorted({(r.options.mode, r.options.resolved_risk_bound, r.options.risk_allocation)
                   for r in spec.runs})


def _warm_plugin(modes: list[tuple[str, str, str]]) -> Any:
    from distributed.diagnostics.plugin import WorkerPlugin

    class WarmUp(WorkerPlugin):
        """Warm each worker once, when it joins (:func:`warm_up`)."""

        name = "ofdr-warm-up"

        def __init__(self, modes: list[tuple[str, str, str]]) -> None:
            self.modes = modes

        async def setup(self, worker: Any) -> None:
            import asyncio

            # In a thread: the worker's event loop keeps answering the scheduler meanwhile.
            worker.ofdr_warm_up_s = await asyncio.to_thread(warm_up, self.modes)

    return WarmUp(modes)


@dataclass
class SweepResult:
    """The outcome of :func:`run_sweep`.

    Attributes
    ----------
    out : pathlib.Path
    spec : SweepSpec
    records : list of dict
        Every finished run of the spec (this and earlier sweeps into ``out``), in grid order.
    summary : list of dict
        :func:`ofdr.sweep.summary.summarize` of ``records``.
    previous : int
        Runs found finished in ``out`` and not redone.
    ran : int
        Runs finished by this call.
    failed : int
        Of all records, those whose run raised.
    interrupted : bool
        Stopped by Ctrl-C before every run was finished.
    wall_s : float
        Wall time of the runs: from handing out the first run (after the cluster started and its
        workers warmed up) to the last record written.
    warm_up_s : dict
        Per worker, the seconds its warm-up took.
    files : list of pathlib.Path
    """

    out: Path
    spec: SweepSpec
    records: list[dict[str, Any]]
    summary: list[dict[str, Any]]
    previous: int
    ran: int
    failed: int
    interrupted: bool
    wall_s: float
    dropped: int = 0
    warm_up_s: dict[str, float] = field(default_factory=dict)
    files: list[Path] = field(default_factory=list)

    @property
    def complete(self) -> bool:
        return len(self.records) == len(self.spec.runs)


@contextmanager
def _children_ignore_ctrl_c() -> Iterator[None]:
    """Start processes with SIGINT ignored (inherited; Python then installs no KeyboardInterrupt
    handler): Ctrl-C in a terminal reaches the whole process group, and the client, not each
    worker, should handle it — cancel, close the cluster, write what finished."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


class _NoHeartbeatNoise(logging.Filter):
    """Drops a local sweep's workers' "Failed to communicate with scheduler during heartbeat"
    record: when the sweep ends (Ctrl-C above all) the scheduler, in this process, closes while a
    worker it is stopping may still be sending its heartbeat, and the worker then logs a traceback
    that reports nothing (CI saw it on a loaded box). A remote cluster's workers are not touched."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("Failed to communicate with scheduler during heartbeat")


def _quiet_heartbeat_plugin() -> Any:
    from distributed.diagnostics.plugin import WorkerPlugin

    class QuietHeartbeat(WorkerPlugin):
        """:class:`_NoHeartbeatNoise` on each worker's ``distributed.worker`` logger."""

        name = "ofdr-quiet-heartbeat"

        def setup(self, worker: Any) -> None:
            logging.getLogger("distributed.worker").addFilter(_NoHeartbeatNoise())

    return QuietHeartbeat()


@contextmanager
def _local_client(workers: int) -> Iterator[Any]:
    import dask
    from distributed import Client, LocalCluster

    # A run whose worker dies is redone once, then recorded as failed (the rule).
    with dask.config.set({"distributed.scheduler.allowed-failures": 1,
                          "distributed.worker.daemon": False}):
        with _children_ignore_ctrl_c():
            cluster = LocalCluster(  # type: ignore[no-untyped-call, unused-ignore]  # distributed is untyped
                n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                silence_logs=logging.ERROR)
        try:
            client = Client(cluster)  # type: ignore[no-untyped-call, unused-ignore]  # distributed is untyped
            try:
                client.register_plugin(_quiet_heartbeat_plugin())
                yield client
            finally:
                client.close()  # type: ignore[no-untyped-call, unused-ignore]  # distributed is untyped
        finally:
            cluster.close()


QUIET_AFTER_CTRL_C = ("tornado.application", "tornado.general", "asyncio", "distributed")


@contextmanager
def _quiet_after_ctrl_c() -> Iterator[None]:
    """Ctrl-C during a distributed sweep cancels what was in flight; tornado and distributed then
    log the cancelled callbacks' tracebacks at ERROR level (``silence_logs`` keeps those; one is
    distributed's own ``NameError`` in ``sync``'s cancel callback). They are noise to a user who
    asked to stop: the sweep itself says what it kept. The loggers are quieted by the SIGINT
    handler itself, before KeyboardInterrupt unwinds into distributed: quieting them in an
    ``except`` clause raced with the event-loop thread, which logs as soon as the interrupt
    reaches ``sync`` (CI saw the traceback). The loggers stay quiet afterwards in this process:
    teardown callbacks can run after the sweep returns."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupted(signum: int, frame: Any) -> None:
        for name in QUIET_AFTER_CTRL_C:
            logging.getLogger(name).setLevel(logging.CRITICAL + 1)
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGINT, interrupted)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


def _progress(total: int, initial: int, name: str, quiet: bool) -> Any:
    from tqdm import tqdm

    show = not quiet and sys.stderr.isatty()
    return tqdm(total=total, initial=initial, disable=not show, unit="run", desc=name, file=sys.stderr,
                dynamic_ncols=True, smoothing=0.1)


def _serial(todo: list[RunSpec], spec: SweepSpec, store: RecordStore, bar: Any,
            clock: list[float]) -> dict[str, float]:
    warm = {"local": warm_up(_modes(spec))}
    clock.append(time.perf_counter())
    for run in todo:
        store.add(execute_run(run, spec.scenarios[run.scenario]))
        bar.update(1)
    return warm


def _distributed(todo: list[RunSpec], spec: SweepSpec, store: RecordStore, bar: Any,
                 client: Any, clock: list[float]) -> dict[str, float]:
    from distributed import as_completed

    client.register_plugin(_warm_plugin(_modes(spec)))
    warm = client.run(lambda dask_worker: getattr(dask_worker, "ofdr_warm_up_s", 0.0))
    scattered = {name: client.scatter(sc, broadcast=True) for name, sc in spec.scenarios.items()
                 if any(r.scenario == name for r in todo)}
    session = uuid.uuid4().hex[:8]  # task keys are global on a shared scheduler
    clock.append(time.perf_counter())
    runs: dict[str, RunSpec] = {}
    futures = []
    for run in todo:
        fut = client.submit(execute_run, run, scattered[run.scenario], key=f"ofdr-run-{run.key}-{session}",
                            retries=1, pure=False)
        runs[fut.key] = run
        futures.append(fut)
    try:
        for fut in as_completed(futures):  # type: ignore[no-untyped-call, unused-ignore]  # distributed is untyped
            run = runs[fut.key]
            if fut.status == "finished":
                record = fut.result()
            else:  # the task itself failed: its worker died twice (KilledWorker), or it could not run
                record = base_record(run)
                err = fut.exception()
                record.update(status="error", error=error_text(err) if err is not None else "cancelled",
                              finished=_now())
            store.add(record)
            bar.update(1)
            fut.release()
    except BaseException:
        client.cancel(futures)
        raise
    return {str(k): float(v) for k, v in warm.items()}


def run_sweep(
    spec: str | Path | Mapping[str, Any] | SweepSpec,
    client: Any = None,
    *,
    out: str | Path,
    workers: int | None = None,
    force: bool = False,
    retry_failed: bool = False,
    quiet: bool = True,
    figure: bool = True,
    on_open: Callable[[SweepSpec, StoreState], None] | None = None,
) -> SweepResult:
    """Run a campaign: every run of the spec not yet finished in ``out``; then the summary files.

    Parameters
    ----------
    spec : path, mapping or SweepSpec
        A spec file, its parsed TOML, or a checked spec (:func:`~ofdr.sweep.spec.load_spec`).
    client : distributed.Client, optional
        A client of a running cluster. None: a local cluster of ``workers`` processes.
    out : path
        Output directory: ``runs.parquet``, ``summary.csv``, ``summary.png``, ``benchmark.db``,
        ``sweep.json``. Runs already finished there (same run key) are not redone.
    workers : int, optional
        Without ``client``: worker processes (default ``os.cpu_count()``); 0 runs in this process.
    force : bool
        Accept an ``out`` holding results of another spec (keep the runs both specs share, drop
        the rest).
    retry_failed : bool
        Run again the runs recorded as failed (``status = "error"``); by default a failed run is a
        finished run.
    quiet : bool
        No progress bar (it is drawn on stderr when it is a terminal).
    figure : bool
        Write ``summary.png``.
    on_open : callable, optional
        ``on_open(spec, state)`` once the output directory is open, before any run (the CLI's
        "resuming" note).

    Returns
    -------
    SweepResult
        Also after Ctrl-C (``interrupted``), with the runs that finished.

    Raises
    ------
    SweepError, ScenarioError, OptionError
        A bad spec (before any work) or an output directory of another spec.
    OutputError
        ``out`` cannot take the files.
    """
    spec = load_spec(spec)
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 0):
        raise SweepError(f"--workers: must be an integer >= 0 (0: run in this process), got {workers!r}")
    if client is not None and workers is not None:
        raise SweepError("--workers: contradicts --scheduler (a running cluster has its own workers); "
                         "give one")
    store = RecordStore(out, spec, force=force)
    try:
        if retry_failed:
            store.forget([k for k, r in store.records.items() if r["status"] != "ok"])
        if on_open is not None:
            on_open(spec, store.state)
        todo = [r for r in spec.runs if r.key not in store.done]
        if todo:
            _load_belief_kernels(spec)
        interrupted = False
        warm: dict[str, float] = {}
        ran0 = len(store.records)
        clock: list[float] = []  # when the first run was handed out (after start-up and warm-up)
        with _progress(len(spec.runs), len(spec.runs) - len(todo), spec.name, quiet) as bar:
            try:
                if todo and client is None and workers == 0:
                    warm = _serial(todo, spec, store, bar, clock)
                elif todo and client is None:
                    n = workers if workers is not None else (os.cpu_count() or 1)
                    with _quiet_after_ctrl_c(), _local_client(n) as local:
                        warm = _distributed(todo, spec, store, bar, local, clock)
                elif todo:
                    with _quiet_after_ctrl_c():
                        warm = _distributed(todo, spec, store, bar, client, clock)
            except KeyboardInterrupt:
                interrupted = True
            except OSError as err:  # distributed's CommClosedError is one: the cluster went away
                store.consolidate()
                raise SweepError(f"sweep: lost the Dask cluster ({' '.join(str(err).split())}); the "
                                 f"{len(store.records)} finished runs are kept in {store.out}; the same "
                                 "command resumes") from None
        wall = time.perf_counter() - clock[0] if clock else 0.0
        # The records as stored (every column, types as read back): what a later reader gets.
        records = read_records(store.consolidate())
        rows, files = write_outputs(store.out, records, spec.families, figure_too=figure)
        import tomli_w

        setup = tomli_w.dumps(spec.document)
        seed = spec.validate.seed if spec.validate is not None else 0
        files = [store.out / "runs.parquet", *files,
                 write_database(store.out / "benchmark.db", records, spec.families, setup=setup,
                                seed=seed if seed < 2**63 else 0)]
        return SweepResult(
            out=store.out, spec=spec, records=records, summary=rows, previous=store.state.previous,
            ran=len(store.records) - ran0, failed=sum(r["status"] != "ok" for r in records),
            interrupted=interrupted, wall_s=wall, dropped=store.state.dropped, warm_up_s=warm, files=files)
    finally:
        store.close()
