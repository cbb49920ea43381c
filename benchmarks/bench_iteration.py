"""Per-iteration planning cost against OMPL's geometric RRT*, measured in the same run.

Run:  pip install -e '.[test,bench]' && python benchmarks/bench_iteration.py [--repeats 5]
      python benchmarks/bench_iteration.py --long        # also 100 000 iterations of dr/per-obstacle

For each iteration count (default 1200 and 30 000) and seed ``0..repeats-1``, interleaved so that
machine load hits all alike: OMPL RRT* on the paper's geometry (``benchmarks/bench_ompl.py``:
range 0.2, a Python validity callback), then ofdr's compiled loop for ``det``,
``dr --risk-allocation per-obstacle`` and ``dr`` (the union bound), and at 1200 iterations also
the Python loop (the reference, the same trees). Planning time only (``PlanResult.planning_s``;
OMPL's ``solve``). Printed: median µs per iteration, spread, nodes, and the ratios of medians.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time

import ofdr
from ofdr.api import resolve_options
from ofdr.planning.planner import Planner

sys.path.insert(0, os.path.dirname(__file__))

CONFIGS = [
    ("det", dict(mode="det"), "compiled"),
    ("dr/per-obstacle", dict(mode="dr", risk_allocation="per-obstacle"), "compiled"),
    ("dr (union)", dict(mode="dr"), "compiled"),
    ("det [python loop]", dict(mode="det"), "python"),
    ("dr/per-obstacle [python loop]", dict(mode="dr", risk_allocation="per-obstacle"), "python"),
]


CHECKED: dict[str, list[float]] = {}  # per config: share of propagated edges that were checked


def plan_time(scenario: ofdr.Scenario, iterations: int, seed: int, kw: dict, loop: str) -> tuple[float, int]:
    pl = Planner(scenario, resolve_options(scenario, iterations=iterations, seed=seed, **kw), loop=loop)
    pl.run()
    st = pl.stats
    CHECKED.setdefault(f"{kw} {loop} {iterations}", []).append(st.edges_checked / max(st.edges_propagated, 1))
    return pl.elapsed, pl.tree.n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--iterations", type=int, nargs="+", default=[1200, 30000])
    ap.add_argument("--long", action="store_true", help="also 100 000 iterations of dr/per-obstacle")
    args = ap.parse_args()
    try:
        import bench_ompl
        import ompl  # noqa: F401
        from ompl import util as ou

        ou.RNG.setSeed(1)
        have_ompl = True
    except ImportError:
        print("# ompl is not installed (pip install 'ofdr[bench]'): ofdr figures only")
        have_ompl = False
    sc = ofdr.scenarios.get("paper")
    for _, kw, loop in CONFIGS:  # warm-up: imports, compiled code from the cache
        plan_time(sc, 30, 0, kw, loop)
    print(f"# ofdr {ofdr.__version__}, python {platform.python_version()}, {platform.machine()}, "
          f"{os.cpu_count()} cores; paper scenario; medians of {args.repeats} seeds")
    for n_it in args.iterations:
        rows: dict[str, list[tuple[float, int]]] = {}
        names = (["OMPL RRT*"] if have_ompl else []) + [
            c[0] for c in CONFIGS if c[2] == "compiled" or n_it <= 1200]
        for seed in range(args.repeats):
            if have_ompl:
                t, _, nv = bench_ompl.run(n_it, seed)
                rows.setdefault("OMPL RRT*", []).append((t, nv))
            for name, kw, loop in CONFIGS:
                if loop == "python" and n_it > 1200:
                    continue
                rows.setdefault(name, []).append(plan_time(sc, n_it, seed, kw, loop))
        print(f"\n## {n_it} iterations")
        print(f"{'planner':32s} {'us/it':>8s} {'min..max us/it':>16s} {'nodes':>7s} {'vs OMPL':>8s}")
        med = {k: statistics.median(t for t, _ in v) for k, v in rows.items()}
        for name in names:
            ts = [t for t, _ in rows[name]]
            vs = f"{med[name] / med['OMPL RRT*']:8.2f}" if have_ompl else "       -"
            lo, hi = min(ts) / n_it * 1e6, max(ts) / n_it * 1e6
            print(f"{name:32s} {med[name] / n_it * 1e6:8.1f} {lo:7.1f}..{hi:7.1f} "
                  f"{statistics.median(n for _, n in rows[name]):7.0f} {vs}")
        print(f"ratio dr (union) / dr/per-obstacle: {med['dr (union)'] / med['dr/per-obstacle']:.2f}")
        for name, kw, loop in CONFIGS:
            share = CHECKED.get(f"{kw} {loop} {n_it}")
            if share and loop == "compiled":
                print(f"{name}: edges checked / propagated {statistics.median(share):.2f}")
        if n_it <= 1200:
            for name in ("det", "dr/per-obstacle"):
                ratio = med[name + " [python loop]"] / med[name]
                print(f"speed-up of the compiled loop, {name}: {ratio:.1f}x")
    if args.long:
        ts = []
        for seed in range(3):
            t0 = time.perf_counter()
            t, n = plan_time(sc, 100_000, seed, dict(mode="dr", risk_allocation="per-obstacle"), "compiled")
            ts.append(t)
            print(f"100 000 iterations dr/per-obstacle, seed {seed}: planning {t:.2f} s, {n} nodes "
                  f"(wall {time.perf_counter() - t0:.2f} s)")
        print(f"median {statistics.median(ts):.2f} s")


if __name__ == "__main__":
    main()
