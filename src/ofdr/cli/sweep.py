"""``ofdr sweep``: a campaign of plans and Monte Carlo checks from a spec file, on Dask, and its limits
(local workers, the estimated duration)."""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

from ofdr.cli.common import EXIT_INTERRUPTED
from ofdr.cli.tables import _print_table
from ofdr.errors import OptionError
from ofdr.text import duration_text

#: Local worker processes per core a sweep may start without ``--force``.
MAX_WORKERS_PER_CORE = 4

#: Memory of one local worker process, roughly (its peak RSS on a 100 000-node tree is 240 MB).
WORKER_BYTES = 250 * 2**20

#: Longest a campaign may be estimated to take before ``--force`` is needed.
SWEEP_TIME_LIMIT_S = 86400.0


def _check_sweep_limits(spec: Any, workers: int | None, cluster: int | None = None) -> None:
    """Refuse too many local workers and a campaign estimated over a day (``--force`` lifts both);
    ``cluster``: the number of workers of a running cluster (None: local workers)."""
    # lazy: start-up time (the spec's schema loads pydantic)
    from ofdr.sweep.spec import ITERATIONS_PER_S, ROLLOUT_STEPS_PER_S, estimate_seconds

    cores = os.cpu_count() or 1
    if workers is not None and workers > MAX_WORKERS_PER_CORE * cores:
        raise OptionError(
            f"--workers: {workers:,} local processes on {cores} core{'s' if cores > 1 else ''} would need "
            f"about {workers * WORKER_BYTES / 2**30:,.1f} GiB of memory (about {WORKER_BYTES // 2**20} MiB "
            f"each) and wait for the cores, over the limit of {MAX_WORKERS_PER_CORE} per core "
            f"({MAX_WORKERS_PER_CORE * cores}); lower --workers (default: one per core) or pass --force")
    parallel = cluster if cluster is not None else 1 if workers == 0 else (workers or cores)
    parallel = max(1, min(parallel, len(spec.runs)))
    est = estimate_seconds(spec) / parallel
    if est > SWEEP_TIME_LIMIT_S:
        what = ("[sweep.validate] samples" if spec.validate is not None
                and estimate_seconds(spec, plans=False) > estimate_seconds(spec, validation=False)
                else "sweep.iterations")
        where = (f"the cluster's {parallel} workers" if cluster is not None
                 else f"{parallel} process{'es' if parallel > 1 else ''}")
        runs = f"{len(spec.runs):,} run{'s' if len(spec.runs) > 1 else ''}"
        raise OptionError(
            f"{spec.source}: {what}: the {runs} would take at least about {duration_text(est)} "
            f"on {where} (at the fastest measured {ITERATIONS_PER_S:,} iterations/s and "
            f"{ROLLOUT_STEPS_PER_S / 1e6:g} M rollout-steps/s), over the limit of "
            f"{duration_text(SWEEP_TIME_LIMIT_S)}; lower it, split the campaign, or pass --force")


def cmd_sweep(args: argparse.Namespace) -> int:
    # lazy: start-up time (the spec's schema loads pydantic; running loads the planner)
    from ofdr.sweep.run import run_sweep
    from ofdr.sweep.spec import SweepError, grid_text, load_spec

    if args.workers is not None and args.scheduler is not None:
        raise OptionError("--workers: contradicts --scheduler (a running cluster has its own workers); "
                          "give one of them")
    if args.workers is not None and args.workers < 0:
        raise OptionError(f"--workers: must be >= 0 (0: run in this process), got {args.workers}")
    # lazy: start-up time (the result writers, pydantic)
    from ofdr.results.files import check_output_dir
    from ofdr.sweep.records import SWEEP_FILES

    spec = load_spec(args.spec)  # every check before any work, the output directory's included
    for note in spec.notes:
        print(f"ofdr: note: {note}", file=sys.stderr)
    if not args.force:
        if args.scheduler is None:
            _check_sweep_limits(spec, args.workers)
    check_output_dir(args.out, SWEEP_FILES)
    try:  # Dask and pyarrow are the extra `sweep`: say so before anything starts
        # lazy: heavy dependency (Dask, pyarrow; the optional extra)
        import distributed  # noqa: F401
        import pyarrow  # noqa: F401
    except ImportError as err:
        raise SweepError(f"sweep: needs {err.name} (pip install 'ofdr[sweep]')") from None

    def opened(spec: Any, state: Any) -> None:
        if state.dropped:
            print(f"ofdr: note: --force: dropped {state.dropped} records of runs not in this spec",
                  file=sys.stderr)
        if state.previous:
            print(f"ofdr: resuming {args.out}: {state.previous} of {len(spec.runs)} runs already "
                  "done, not redone", file=sys.stderr)

    client = None
    if args.scheduler is not None:
        from distributed import Client  # lazy: heavy dependency (Dask)

        try:
            client = Client(args.scheduler, timeout=args.connect_timeout)  # type: ignore[no-untyped-call, unused-ignore]  # distributed is untyped
        except (OSError, TimeoutError, ValueError) as err:
            why = " ".join(str(err).split())
            raise OptionError(f"--scheduler: cannot connect to {args.scheduler} ({why}); is `dask scheduler` "
                              "running there?") from None
        if not args.force:
            try:
                _check_sweep_limits(spec, None, len(client.scheduler_info().get("workers", {})))
            except OptionError:
                client.close()  # type: ignore[no-untyped-call, unused-ignore]  # distributed is untyped
                raise
    if not args.quiet:
        n = args.workers if args.workers is not None else os.cpu_count() or 1
        where = (f"the cluster at {args.scheduler}" if client is not None else "this process"
                 if n == 0 else f"{n} local worker process{'es' if n > 1 else ''}"
                 + (" (one per core)" if args.workers is None else ""))
        print(f"{spec.name}: {grid_text(spec.runs)} on {where}", file=sys.stderr)
    try:
        res = run_sweep(spec, client, out=args.out, workers=None if client is not None else args.workers,
                        force=args.force, retry_failed=args.retry_failed, quiet=args.quiet,
                        figure=not args.no_figure, on_open=opened)
    finally:
        if client is not None:
            client.close()  # type: ignore[no-untyped-call, unused-ignore]  # distributed is untyped
    from ofdr.sweep.summary import table_rows  # lazy: start-up time (its CSV and file writers)

    if res.summary:
        _print_table(table_rows(res.summary, spec.families))
    failed = [r for r in res.records if r["status"] != "ok"]
    for r in failed[:5]:
        print(f"ofdr: run {r['key']} ({r['scenario']}, {r['planner']}, alpha {r['alpha']:g}, seed "
              f"{r['seed']}) failed: {r['error']}", file=sys.stderr)
    if len(failed) > 5:
        print(f"ofdr: {len(failed) - 5} more runs failed (status = 'error' in runs.parquet)", file=sys.stderr)
    print(f"{res.ran} runs done now, {res.previous} before, {len(res.records)} of {len(spec.runs)} in "
          f"{res.out / 'runs.parquet'} ({len(failed)} failed); {res.wall_s:.1f} s")
    for p in res.files:
        print(f"wrote {p}")
    if res.interrupted:
        print(f"ofdr: interrupted; {len(spec.runs) - len(res.records)} runs not done; the same command "
              "resumes", file=sys.stderr)
        return EXIT_INTERRUPTED
    return 0
