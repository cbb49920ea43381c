"""Scale figures of ``ofdr sweep``: a 1000-run campaign with 1 and 2 local Dask workers.

The campaign: ``paper``, modes det, cc, dr (union) and dr/per-obstacle, α in {0.02, 0.04, 0.06,
0.08, 0.1}, planner seeds 0..49 (4 × 5 × 50 = 1000 runs), each plan that reaches the goal checked
by Monte Carlo under ``gaussian`` and ``worst-case`` noise. For each worker count, a fresh output
directory and a fresh local cluster; printed per count:

* ``wall s``: the whole ``ofdr.sweep`` call (cluster start, warm-up, runs, summary files);
* ``runs s``: from the first task submitted (the workers started and warmed up) to the last
  record written;
* ``busy s``: the sum over runs of the time inside the task (plan + Monte Carlo);
* ``overhead ms/task``: ``(workers × runs s − busy s) / runs`` — per run, the worker time not
  spent in a task (scheduling, transfers, writing records, idle workers at the end);
* scaling efficiency ``runs s(1) / (2 × runs s(2))``.

Also the scheduler's round trip for an empty task (``--noop-tasks`` no-op tasks through the same
client, submitted at once and collected with ``as_completed``), and whether the records of the two
sweeps are identical (they must be). The machine's load average before and after is printed: the
box is shared, so a loaded machine lowers the 2-worker figure.

    python benchmarks/bench_sweep.py                       # the README figures (~15 min)
    python benchmarks/bench_sweep.py --seeds 5 --samples 500 --iterations 300   # a quick look
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import ofdr
from ofdr.sweep.records import NONDETERMINISTIC


def spec(seeds: int, iterations: int, samples: int) -> dict:
    return {"sweep": {
        "name": "bench-1000", "scenarios": ["paper"], "modes": ["det", "cc", "dr", "dr/per-obstacle"],
        "alpha": [0.02, 0.04, 0.06, 0.08, 0.1], "seeds": seeds, "iterations": iterations,
        "validate": {"samples": samples, "noise": ["gaussian", "worst-case"], "seed": 0},
    }}


def noop_round_trip(n: int) -> float:
    """Seconds per no-op task on a 2-worker local cluster (submitted at once, as the sweep does)."""
    from distributed import as_completed

    from ofdr.sweep.run import _local_client

    with _local_client(2) as client:
        client.submit(int, 0).result()  # the cluster is up
        t0 = time.perf_counter()
        futures = [client.submit(int, i, pure=False) for i in range(n)]
        for _ in as_completed(futures):
            pass
        return (time.perf_counter() - t0) / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--iterations", type=int, default=1200)
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts (default 1,2)")
    ap.add_argument("--noop-tasks", type=int, default=1000)
    ap.add_argument("--keep", default=None, help="keep the output directories under this path")
    args = ap.parse_args()
    doc = spec(args.seeds, args.iterations, args.samples)
    n_runs = len(ofdr.sweep.load_spec(doc).runs)
    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench-sweep-"))
    print(f"ofdr {ofdr.__version__}, Python {platform.python_version()}, {os.cpu_count()} cores; "
          f"{n_runs} runs: paper x det,cc,dr,dr/per-obstacle x 5 alpha x {args.seeds} seeds, "
          f"{args.iterations} iterations, Monte Carlo {args.samples} rollouts x gaussian,worst-case")
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    rows = {}
    records = {}
    for w in [int(x) for x in args.workers.split(",")]:
        out = root / f"workers-{w}"
        shutil.rmtree(out, ignore_errors=True)
        t0 = time.perf_counter()
        res = ofdr.sweep(doc, out=out, workers=w)
        wall = time.perf_counter() - t0
        busy = sum(r["wall_s"] for r in res.records)
        rows[w] = (wall, res.wall_s, busy, res)
        records[w] = [{k: v for k, v in r.items() if k not in NONDETERMINISTIC} for r in res.records]
        print(f"workers {w}: wall {wall:.1f} s, runs {res.wall_s:.1f} s, busy {busy:.1f} s, overhead "
              f"{(w * res.wall_s - busy) / n_runs * 1e3:.1f} ms/task, warm-up "
              f"{', '.join(f'{v:.1f}' for v in res.warm_up_s.values())} s, {res.failed} failed; "
              f"load average {os.getloadavg()[0]:.2f}", flush=True)
    print()
    print("| workers | wall s | runs s | busy s (sum over runs) | overhead ms/task | runs/s |")
    print("| --- | --- | --- | --- | --- | --- |")
    for w, (wall, runs, busy, _) in rows.items():
        print(f"| {w} | {wall:.1f} | {runs:.1f} | {busy:.1f} | {(w * runs - busy) / n_runs * 1e3:.1f} | "
              f"{n_runs / runs:.2f} |")
    if 1 in rows and 2 in rows:
        print(f"\nscaling efficiency (runs s): {rows[1][1] / (2 * rows[2][1]):.2f}; "
              f"(wall s): {rows[1][0] / (2 * rows[2][0]):.2f}")
        print(f"records identical with 1 and 2 workers: {records[1] == records[2]}")
    if args.noop_tasks:
        per = noop_round_trip(args.noop_tasks)
        print(f"no-op task round trip on 2 local workers: {per * 1e3:.2f} ms/task ({args.noop_tasks} tasks)")
    any_res = next(iter(rows.values()))[3]
    succ = sum(r["goal_reached"] is True for r in any_res.records)
    print(f"{succ} of {n_runs} plans reached the goal; outputs in {root}")
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
