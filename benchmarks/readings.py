"""What each reading of the DR guarantee does on the paper map: one table, seeds 0..seeds-1.

Run:  python benchmarks/readings.py [--seeds 5] [--iterations 3000] [--scenario paper] [--json FILE]

Rows (every ``dr`` row has alpha per step unless said otherwise):

* ``dr/face (sum, the paper)``: the paper's face bounds, alpha split over the obstacles (optimal
  allocation); the sum of the shares is <= alpha.
* ``dr/per-obstacle (authors' code)``: alpha for every obstacle on its own; no guarantee on the sum.
* ``dr/polytope (sum)``: the exact per-obstacle polytope bounds, alpha split as above.
* ``dr/union``: the exact worst-case probability of the union of obstacles <= alpha (the default).
* ``+ walls=risk``: the workspace edges join the union as half-plane obstacles.
* ``+ root=stationary``: the root covariance is the filter's steady state at the start mean.
* ``det`` and ``cc`` for reference.

Columns: goals reached out of ``seeds``, the path cost of every seed (``-`` where no goal),
median tree nodes, median planning time, median exact SDPs solved and their median total time,
and for a row that misses the goal on some seed the message of the first such seed (truncated in
the table, in full below it). Seeds are interleaved over the rows, so
machine load hits all rows alike.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from typing import Any

import ofdr

# (label, scenario changes, planner options)
READINGS: list[tuple[str, dict[str, Any], dict[str, Any]]] = [
    ("det", {}, dict(mode="det")),
    ("cc", {}, dict(mode="cc")),
    ("dr/face (sum, the paper)", {}, dict(mode="dr", risk_bound="face")),
    ("dr/per-obstacle (authors' code)", {}, dict(mode="dr", risk_allocation="per-obstacle")),
    ("dr/polytope (sum)", {}, dict(mode="dr", risk_bound="polytope")),
    ("dr/union", {}, dict(mode="dr", risk_bound="union")),
    ("dr/union + walls=risk", {}, dict(mode="dr", risk_bound="union", walls="risk")),
    ("dr/union + root=stationary", dict(root="stationary"), dict(mode="dr", risk_bound="union")),
    ("dr/union + stationary + walls", dict(root="stationary"),
     dict(mode="dr", risk_bound="union", walls="risk")),
]

MSG_CHARS = 90


def run(scenario: ofdr.Scenario, seeds: int, iterations: int) -> list[dict[str, Any]]:
    variants = {label: (scenario.replace(**sc) if sc else scenario, kw) for label, sc, kw in READINGS}
    runs: dict[str, list[dict[str, Any]]] = {label: [] for label, _, _ in READINGS}
    for seed in range(seeds):
        for label, _, _ in READINGS:
            sc, kw = variants[label]
            r = ofdr.plan(sc, iterations=iterations, seed=seed, **kw)
            runs[label].append(dict(
                seed=seed,
                goal_reached=bool(r.goal_reached),
                cost=float(r.path.cost) if r.goal_reached and r.path is not None else None,
                n_nodes=int(r.n_nodes),
                planning_s=float(r.planning_s),
                sdp_solves=int(r.stats.get("sdp_solves", 0)),
                sdp_seconds=float(r.stats.get("sdp_seconds", 0.0)),
                certified=int(r.stats.get("certified", 0)),
                message=r.message,
            ))
    rows = []
    for label, sc, kw in READINGS:
        rs = runs[label]
        fail = next((x for x in rs if not x["goal_reached"]), None)
        rows.append(dict(
            reading=label,
            scenario_changes=sc,
            options=kw,
            goals=sum(x["goal_reached"] for x in rs),
            seeds=len(rs),
            costs=[x["cost"] for x in rs],
            median_nodes=statistics.median(x["n_nodes"] for x in rs),
            median_planning_s=statistics.median(x["planning_s"] for x in rs),
            median_sdp_solves=statistics.median(x["sdp_solves"] for x in rs),
            median_sdp_seconds=statistics.median(x["sdp_seconds"] for x in rs),
            first_failure=None if fail is None else dict(seed=fail["seed"], message=fail["message"]),
            runs=rs,
        ))
    return rows


def _short(text: str, n: int = MSG_CHARS) -> str:
    text = " ".join(text.split())
    return text if len(text) <= n else text[: n - 1] + "…"


def table(rows: list[dict[str, Any]]) -> str:
    w = max(len(r["reading"]) for r in rows)
    lines = [f"{'reading':{w}s} {'goal':>5s}  {'path costs m (per seed)':30s} {'nodes':>6s} "
             f"{'plan s':>7s} {'SDPs':>5s} {'SDP s':>6s}  first failure"]
    for r in rows:
        costs = " ".join("-" if c is None else f"{c:.2f}" for c in r["costs"])
        fail = r["first_failure"]
        why = "" if fail is None else f"seed {fail['seed']}: {_short(fail['message'])}"
        lines.append(f"{r['reading']:{w}s} {r['goals']:>2d}/{r['seeds']:<2d}  {costs:30s} "
                     f"{r['median_nodes']:6.0f} {r['median_planning_s']:7.2f} "
                     f"{r['median_sdp_solves']:5.0f} {r['median_sdp_seconds']:6.2f}  {why}".rstrip())
    full = [f"#   {r['reading']}, seed {r['first_failure']['seed']}: {r['first_failure']['message']}"
            for r in rows if r["first_failure"] is not None]
    if full:
        lines += ["# first failures in full:", *full]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5, help="seeds 0..SEEDS-1 (default 5)")
    ap.add_argument("--iterations", type=int, default=3000, help="RRT* iterations (default 3000)")
    ap.add_argument("--scenario", default="paper", help="built-in scenario or TOML file (default paper)")
    ap.add_argument("--json", metavar="FILE", help="also save the numbers (every run) as JSON")
    args = ap.parse_args()
    if args.seeds < 1 or args.iterations < 1:
        ap.error("--seeds and --iterations must be >= 1")
    scenario = ofdr.scenarios.get(args.scenario)
    ofdr.plan(scenario, iterations=50)  # warm-up: imports, compiled kernels, the solver
    t0 = time.perf_counter()
    rows = run(scenario, args.seeds, args.iterations)
    wall = time.perf_counter() - t0
    head = (f"# ofdr {ofdr.__version__}, python {platform.python_version()}, scenario {args.scenario}, "
            f"{args.iterations} iterations, seeds 0-{args.seeds - 1}; medians over seeds; "
            f"alpha per step")
    print(head)
    print(table(rows))
    print(f"# total wall time {wall:.1f} s")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(dict(ofdr_version=ofdr.__version__, python=platform.python_version(),
                           scenario=args.scenario, iterations=args.iterations, seeds=args.seeds,
                           wall_s=wall, rows=rows), f, indent=2)
            f.write("\n")


if __name__ == "__main__":
    main()
