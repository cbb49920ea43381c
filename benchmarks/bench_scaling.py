"""Scaling of planning cost with tree size: iterations per second, nodes and peak memory.

Run:  python benchmarks/bench_scaling.py [--iterations 1000,10000,100000] [--mode dr]
          [--risk-allocation per-obstacle] [--out benchmarks/scaling.png]

Each size runs in a fresh subprocess (so peak RSS is that run's own). The planner records the
wall time at checkpoints through its callback, so the per-iteration cost at every tree size is
visible; the figure plots it (log-log) together with the mean near-set size.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

CHILD = r"""
import json, resource, sys, time
import numpy as np
import ofdr
from ofdr.options import PlannerOptions
from ofdr.planning.planner import Planner
n, mode, alloc = int(sys.argv[1]), sys.argv[2], sys.argv[3]
ofdr.plan("paper", mode="det", iterations=20)  # compile / warm caches outside the timing
pl = Planner(ofdr.scenarios.paper(), PlannerOptions(mode=mode, risk_allocation=alloc, iterations=n))
marks, t0 = [], time.perf_counter()
near_sizes = []
orig_near = pl._near
def near(q):
    r = orig_near(q)
    near_sizes.append(r.size)
    return r
pl._near = near
checkpoints = set(int(x) for x in np.unique(np.geomspace(100, n, 30).astype(int)))
def cb(it, p):
    if it in checkpoints:
        marks.append((it, time.perf_counter() - t0, p.tree.n, float(np.mean(near_sizes[-100:]))))
pl.run(cb)
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
best = pl.best_node()
print(json.dumps({"iterations": n, "planning_s": pl.elapsed, "nodes": pl.tree.n, "marks": marks,
                  "peak_rss_mb": rss, "rewires": pl.stats.rewires_accepted,
                  "cost": None if best is None else float(pl.tree.cost[best])}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", default="1000,10000,100000")
    ap.add_argument("--mode", default="dr")
    ap.add_argument("--risk-allocation", default="per-obstacle")
    ap.add_argument("--out", default="benchmarks/scaling.png")
    args = ap.parse_args()
    runs = []
    print(f"# mode {args.mode}, allocation {args.risk_allocation}, scenario paper")
    print(f"{'iterations':>10s} {'planning s':>11s} {'it/s':>7s} {'nodes':>7s} {'peak RSS MB':>12s} "
          f"{'rewires':>8s} {'best cost':>10s}")
    for n in (int(x) for x in args.iterations.split(",")):
        t = time.perf_counter()
        out = subprocess.run([sys.executable, "-c", CHILD, str(n), args.mode, args.risk_allocation],
                             capture_output=True, text=True, check=True)
        r = json.loads(out.stdout.strip().splitlines()[-1])
        r["wall_s"] = time.perf_counter() - t
        runs.append(r)
        cost = "-" if r["cost"] is None else f"{r['cost']:.3f}"
        print(f"{n:10d} {r['planning_s']:11.2f} {n / r['planning_s']:7.0f} {r['nodes']:7d} "
              f"{r['peak_rss_mb']:12.0f} {r['rewires']:8d} {cost:>10s}", flush=True)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    big = max(runs, key=lambda r: r["iterations"])
    m = np.array(big["marks"])
    it, t, nodes, near = m[:, 0], m[:, 1], m[:, 2], m[:, 3]
    per_it = np.diff(t) / np.diff(it) * 1e6
    fig, ax = plt.subplots(figsize=(6, 4.2))
    ax.loglog(nodes[1:], per_it, "o-", label="time per iteration (µs)")
    ax.loglog(nodes[1:], near[1:], "s--", label="mean near-set size")
    ref = per_it[0] * (near[1:] / near[1]) * np.log(nodes[1:]) / np.log(nodes[1])
    ax.loglog(nodes[1:], ref, "k:", label="∝ near-set size × log n (target bound)")
    ax.set_xlabel("tree nodes n")
    ax.set_title(f"{args.mode}/{args.risk_allocation} on paper, {big['iterations']} iterations", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    fig.savefig(args.out, dpi=130, bbox_inches="tight")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
