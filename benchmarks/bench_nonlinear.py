"""Iterations per second for nonlinear robots (unicycle, car, flytrap), EKF and UKF beliefs.

Run:  pip install -e '.[test]' && python benchmarks/bench_nonlinear.py [--repeats 5] [--iterations 1200]

For each scenario and estimator and seed ``0..repeats-1`` (interleaved, so that machine load hits
all alike) one plan of ``--iterations`` iterations with the scenario's own planner defaults
(``dr``, the union bound); planning time only (``PlanResult.planning_s``), after a warm-up plan
that loads the compiled kernels. Printed: median iterations/s, spread, nodes, share of the time
in the belief propagation (iLQR + TV-LQR + EKF/UKF), its µs per edge and how many seconds the
authors' steering NLP (0.7-1.5 s per sample, their logs) would take for the same number of samples.

Also the linear paper scenario in the same run for a ratio measured alongside (the same Python
loop; the compiled loop of the linear planner is much faster still).
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import ofdr
from ofdr.api import resolve_options
from ofdr.planning.planner import Planner

CONFIGS = [
    ("unicycle", "ekf"), ("unicycle", "ukf"), ("car", "ekf"), ("car", "ukf"), ("flytrap", "ekf"),
    ("paper", "ekf"),
]


def one(name: str, estimator: str, iterations: int, seed: int) -> tuple[float, int, float, bool, float]:
    scn = ofdr.scenarios.get(name)
    opts = resolve_options(scn, iterations=iterations, seed=seed, estimator=estimator)
    pl = Planner(scn, opts, loop="python")
    prop = pl.propagator
    spent = [0.0]
    inner = prop.propagate

    def timed(*a, **k):  # the belief propagation's share of the time
        t = time.perf_counter()
        out = inner(*a, **k)
        spent[0] += time.perf_counter() - t
        return out

    prop.propagate = timed  # type: ignore[method-assign]
    pl.run()
    per_edge = spent[0] / max(pl.stats.edges_propagated, 1)
    return pl.elapsed, pl.tree.n, spent[0] / max(pl.elapsed, 1e-12), pl.best_node() is not None, per_edge


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--iterations", type=int, default=1200)
    args = ap.parse_args()
    print(f"# {platform.processor() or platform.machine()}, python {platform.python_version()}, "
          f"{args.iterations} iterations, {args.repeats} seeds, Python loop")
    for name, est in CONFIGS:  # warm-up: load (or compile) the kernels
        one(name, est, 20, 0)
    rows: dict[tuple[str, str], list[tuple[float, int, float, bool, float]]] = {c: [] for c in CONFIGS}
    for seed in range(args.repeats):
        for c in CONFIGS:
            rows[c].append(one(*c, args.iterations, seed))
    base = statistics.median(args.iterations / r[0] for r in rows[("paper", "ekf")])
    print(f"{'scenario':10} {'filter':6} {'it/s median':>11} {'min..max':>15} {'nodes':>6} "
          f"{'beliefs %':>9} {'us/edge':>7} {'found':>5} {'vs paper':>8} {'NLP 0.7-1.5 s/sample':>21}")
    for (name, est), rs in rows.items():
        rate = [args.iterations / r[0] for r in rs]
        med = statistics.median(rate)
        nodes = int(statistics.median(r[1] for r in rs))
        share = statistics.median(r[2] for r in rs)
        found = sum(r[3] for r in rs)
        edge_us = 1e6 * statistics.median(r[4] for r in rs)
        label = est if name != "paper" else "kf"
        print(f"{name:10} {label:6} {med:11.0f} {min(rate):7.0f}..{max(rate):<7.0f} {nodes:6d} "
              f"{100 * share:8.0f}% {edge_us:7.0f} {found:3d}/{len(rs)} {med / base:8.2f} "
              f"{0.7 * args.iterations:8.0f}-{1.5 * args.iterations:.0f} s")


if __name__ == "__main__":
    main()
