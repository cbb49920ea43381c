"""First use: how long each part of ``ofdr compile`` takes from an empty numba cache.

Run:  python benchmarks/bench_compile.py [PART ...] [--repeats 1]

Each repeat builds the parts (all by default; the parts they need are added) into a new, empty
``NUMBA_CACHE_DIR`` — exactly what a first ``ofdr compile`` does after installing — one part at a
time, each in its own process, and prints the seconds of each part with the load average before and
after it (the machine is shared: say what else was running when you quote a figure). These are the
figures of ``ofdr.compile.MEASURED``, under the loads ``ofdr.compile.CONDITIONS`` names. A cold
build takes minutes; nothing else of ofdr's is timed.

``--first-plan ekf`` (or ``ukf``) times instead what a user who never ran ``ofdr compile`` waits for
a first plan: ``ofdr plan --scenario unicycle --iterations 200 --quiet --no-figure`` with that
estimator, in a fresh process with an empty ``NUMBA_CACHE_DIR`` (a plan this short takes the Python
loop, so it compiles the edge checks and that estimator's edge kernels), and counts the functions
numba wrote by module (an EKF plan writes no ``ukf.*`` function).
"""

from __future__ import annotations

import argparse
import collections
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ofdr import compile as compile_mod


def first_plan(estimator: str, repeats: int) -> int:
    """Time a first plan with ``estimator`` from an empty cache ``repeats`` times (see the module doc)."""
    cmd = [sys.executable, "-m", "ofdr", "plan", "--scenario", "unicycle", "--iterations", "200",
           "--estimator", estimator, "--quiet", "--no-figure"]
    times = []
    for r in range(repeats):
        with tempfile.TemporaryDirectory(prefix="ofdr-cold-cache-") as cache, \
                tempfile.TemporaryDirectory(prefix="ofdr-cold-out-") as out:
            env = {**os.environ, "NUMBA_CACHE_DIR": cache, "OFDR_COMPILE": "background"}
            load0 = os.getloadavg()[0]
            t0 = time.perf_counter()
            done = subprocess.run([*cmd, "--out", out], capture_output=True, text=True, env=env)
            dt = time.perf_counter() - t0
            if done.returncode != 0:
                print(done.stderr, file=sys.stderr)
                return 1
            times.append(dt)
            written = collections.Counter(p.name.split(".")[0] for p in Path(cache).rglob("*.nbi"))
            print(f"repeat {r + 1}: first {estimator} plan {dt:7.1f} s   load average {load0:.2f} -> "
                  f"{os.getloadavg()[0]:.2f}   functions compiled by module: "
                  f"{', '.join(f'{k} {v}' for k, v in sorted(written.items()))}", flush=True)
    print(f"median of {repeats}: {statistics.median(times):.1f} s")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("parts", nargs="*", help="parts to build (default: all)")
    ap.add_argument("--repeats", type=int, default=1, help="cold builds to time (default 1)")
    ap.add_argument("--first-plan", choices=("ekf", "ukf"), metavar="ESTIMATOR",
                    help="time a first unicycle plan with this estimator from an empty cache instead")
    args = ap.parse_args(argv)
    why = compile_mod.unavailable()
    if why is not None:
        print(f"bench_compile: {why}; nothing to time", file=sys.stderr)
        return 2
    if args.first_plan:
        return first_plan(args.first_plan, args.repeats)
    parts = compile_mod.select(args.parts)
    times: dict[str, list[float]] = {p.key: [] for p in parts}
    for r in range(args.repeats):
        with tempfile.TemporaryDirectory(prefix="ofdr-cold-cache-") as cache:
            os.environ["NUMBA_CACHE_DIR"] = cache  # the child processes inherit it
            for p in parts:
                load0 = os.getloadavg()[0]
                t0 = time.perf_counter()
                compile_mod.compile_parts([p.key])  # its needs are cached already: only this part
                dt = time.perf_counter() - t0
                times[p.key].append(dt)
                print(f"repeat {r + 1}: {p.key:<18} {dt:7.1f} s   load average {load0:.2f} -> "
                      f"{os.getloadavg()[0]:.2f}", flush=True)
    print(f"\nmedians of {args.repeats} cold build(s), seconds (ofdr.compile.MEASURED: "
          f"{' / '.join(compile_mod.CONDITIONS)}):")
    for key, ts in times.items():
        recorded = " / ".join("-" if v is None else f"{v:.0f}" for v in compile_mod.MEASURED[key])
        print(f"  {key:<18} {statistics.median(ts):7.1f}   (recorded: {recorded})")
    print(f"  {'total':<18} {sum(statistics.median(ts) for ts in times.values()):7.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
