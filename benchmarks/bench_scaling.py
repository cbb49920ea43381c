"""Scaling of planning cost with tree size: iterations per second, nodes and peak memory.

Run:  python benchmarks/bench_scaling.py [--iterations 1000,10000,100000] [--mode dr]
          [--risk-allocation per-obstacle] [--out benchmarks/scaling.png]

Each size runs in a fresh subprocess (so peak RSS is that run's own). The planner records the
wall time at checkpoints through its progress hook, so the per-iteration cost at every tree size
is visible; the figure plots it (log-log) together with the edges propagated and checked per
iteration (candidate parents, rewire candidates, re-propagated subtrees).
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
ofdr.plan("paper", mode="det", iterations=400)  # load the compiled code outside the timing
pl = Planner(ofdr.scenarios.paper(), PlannerOptions(mode=mode, risk_allocation=alloc, iterations=n))
marks, t0 = [], time.perf_counter()
def progress(it, p):  # every few tens of milliseconds
    s = p.stats
    marks.append((it, time.perf_counter() - t0, p.tree.n, s.edges_propagated, s.edges_checked))
pl.run(progress=progress)
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
best = pl.best_node()
print(json.dumps({"iterations": n, "planning_s": pl.elapsed, "nodes": pl.tree.n, "marks": marks,
                  "peak_rss_mb": rss, "rewires": pl.stats.rewires_accepted, "loop": pl.loop,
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
    m = m[m[:, 0] >= 100]
    # Windows of about a tenth of a decade of iterations.
    keep = np.unique(np.searchsorted(m[:, 0], np.geomspace(m[0, 0], m[-1, 0], 30)))
    m = m[np.minimum(keep, len(m) - 1)]
    it, t, nodes, prop, chk = m[:, 0], m[:, 1], m[:, 2], m[:, 3], m[:, 4]
    d_it = np.diff(it)
    per_it = np.diff(t) / d_it * 1e6
    fig, ax = plt.subplots(figsize=(6, 4.2))
    ax.loglog(nodes[1:], per_it, "o-", label="time per iteration (µs)")
    ax.loglog(nodes[1:], np.diff(prop) / d_it, "s--", label="edges propagated per iteration")
    ax.loglog(nodes[1:], np.diff(chk) / d_it, "^:", label="edges checked per iteration")
    ax.set_xlabel("tree nodes n")
    ax.set_title(f"{args.mode}/{args.risk_allocation} on paper, {big['iterations']} iterations "
                 f"({big['loop']} loop)", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    fig.savefig(args.out, dpi=130, bbox_inches="tight")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
