"""Planning-time benchmark on the built-in paper scenario.

Run:  python benchmarks/bench_plan.py [--repeats 5] [--iterations 1200]

Every configuration is run ``repeats`` times with seeds 0..repeats-1, interleaved (so machine load
hits all alike); the table gives the median and the spread (min-max) of planning time, the median
node count and whether the goal was reached. Ratios are of medians measured in the same run.
``dr`` is the union bound (the default); ``dr/face`` the paper's summed face bounds, which cannot
leave the root on the paper map (see the README), so it does almost no work; ``dr/per-obstacle``
is the authors' code's reading (alpha per obstacle, no guarantee on the sum).
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import ofdr

CONFIGS = [
    ("det", dict(mode="det")),
    ("cc", dict(mode="cc")),
    ("dr", dict(mode="dr")),
    ("dr/face", dict(mode="dr", risk_bound="face")),
    ("dr/per-obstacle", dict(mode="dr", risk_allocation="per-obstacle")),
    ("dr/polytope/per-obstacle", dict(mode="dr", risk_bound="polytope", risk_allocation="per-obstacle")),
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--iterations", type=int, default=1200)
    ap.add_argument("--scenario", default="paper")
    args = ap.parse_args()
    scenario = ofdr.scenarios.get(args.scenario)
    ofdr.plan(scenario, mode="det", iterations=50)  # warm-up (imports, caches)
    times: dict[str, list[float]] = {k: [] for k, _ in CONFIGS}
    nodes: dict[str, list[int]] = {k: [] for k, _ in CONFIGS}
    reached: dict[str, int] = {k: 0 for k, _ in CONFIGS}
    costs: dict[str, list[float]] = {k: [] for k, _ in CONFIGS}
    t_all = time.perf_counter()
    for seed in range(args.repeats):
        for name, kw in CONFIGS:
            r = ofdr.plan(scenario, iterations=args.iterations, seed=seed, **kw)
            times[name].append(r.planning_s)
            nodes[name].append(r.n_nodes)
            reached[name] += r.goal_reached
            if r.goal_reached:
                costs[name].append(r.path.cost)
    print(f"# ofdr {ofdr.__version__} on {platform.processor() or platform.machine()}, "
          f"python {platform.python_version()}, scenario {args.scenario}, "
          f"{args.iterations} iterations, {args.repeats} seeds")
    print(f"{'planner':26s} {'median s':>9s} {'min..max s':>14s} {'it/s':>7s} {'nodes':>6s} {'goal':>5s} "
          f"{'path costs m':>14s}")
    med = {}
    for name, _ in CONFIGS:
        ts = times[name]
        med[name] = statistics.median(ts)
        print(f"{name:26s} {med[name]:9.3f} {min(ts):6.3f}..{max(ts):6.3f} "
              f"{args.iterations / med[name]:7.0f} {statistics.median(nodes[name]):6.0f} "
              f"{reached[name]:>2d}/{args.repeats} "
              f"{', '.join(f'{c:.2f}' for c in costs[name]) or '-':>14s}")
    pairs = (("dr/per-obstacle", "det"), ("dr/per-obstacle", "cc"), ("cc", "det"), ("dr", "dr/per-obstacle"))
    for a, b in pairs:
        print(f"ratio {a} / {b}: {med[a] / med[b]:.2f}")
    print(f"# total wall time {time.perf_counter() - t_all:.1f} s")
    check_microbenchmark(scenario, args.repeats)


def check_microbenchmark(scenario: ofdr.Scenario, repeats: int) -> None:
    """The same batch of 15 edges checked by every mode: the cost of the risk check alone."""
    import numpy as np

    from ofdr.options import PlannerOptions
    from ofdr.planning.planner import Planner

    rng = np.random.default_rng(0)
    n = 15
    starts = np.c_[rng.uniform([-1.2, -0.1], [1.2, 2.1], (n, 2)), rng.normal(0, 0.3, (n, 2))]
    targets = starts[:, :2] + rng.uniform(-0.2, 0.2, (n, 2))
    depth = rng.integers(0, 6, n)
    print("# one check of the same 15 edges, face bounds (us, median of repeats x 2000 calls)")
    print(f"{'kernel':8s} {'det':>7s} {'cc':>7s} {'dr':>7s} {'dr/det':>7s} {'dr/cc':>7s}")
    for kernel in ("numba", "numpy"):
        res = {}
        for mode in ("det", "cc", "dr"):
            try:
                pl = Planner(scenario, PlannerOptions(mode=mode, kernel=kernel, risk_bound="face"))
            except ofdr.OptionError:
                break
            edges = pl.propagator.propagate(starts, depth * pl.T, targets)
            pl.checker.check(edges)
            times = []
            for _ in range(repeats):
                t = time.perf_counter()
                for _ in range(2000):
                    pl.checker.check(edges)
                times.append((time.perf_counter() - t) / 2000 * 1e6)
            res[mode] = statistics.median(times)
        if len(res) == 3:
            print(f"{kernel:8s} {res['det']:7.1f} {res['cc']:7.1f} {res['dr']:7.1f} "
                  f"{res['dr'] / res['det']:7.2f} {res['dr'] / res['cc']:7.2f}")


if __name__ == "__main__":
    main()
