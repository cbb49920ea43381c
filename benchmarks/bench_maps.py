"""Planning on maps: iterations per second with hundreds and thousands of pieces, culling on and off,
the set-up of a large occupancy grid, and the office crossing per seed.

Run:  python benchmarks/bench_maps.py [--repeats 3] [--iterations 1200] [--seeds 5]

Maps: the built-in office (paper robot, 248 boxes at 0.05 m, including its speckle cells) and nine
offices in a 3 x 3 block (36 m x 24 m, 2 232 boxes). Per map and configuration — ``det``, ``cc``,
``dr/per-obstacle`` (face bound) and ``dr`` (the union bound, the default) — the median planning
time of ``--repeats`` seeds of the compiled loop with culling (``auto``), and of ``--off-repeats``
seeds without (``off``), interleaved so machine load hits all alike; ratios are of medians in the
same run. Then the set-up of a 4 000 x 4 000 grid (grid to pieces to a scenario to a planner),
and the default ``dr`` across the office for ``--seeds`` seeds: goal reached, planning seconds,
path length.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import numpy as np

import ofdr
from ofdr.api import resolve_options
from ofdr.planning.planner import Planner
from ofdr.problem import maps

CONFIGS = [
    ("det", dict(mode="det")),
    ("cc", dict(mode="cc")),
    ("dr/per-obstacle", dict(mode="dr", risk_allocation="per-obstacle")),
    ("dr (union)", dict(mode="dr")),
]


def map_2000() -> ofdr.Scenario:
    """Nine offices in a 3 x 3 block (36 m x 24 m, 2 232 box pieces), starting in the first office's
    lower-left room (its goal, in that office's upper-right room, is far outside a 1 200-iteration
    tree: the figure here is the cost per iteration of a tree growing among thousands of pieces)."""
    one = maps.office_grid()
    big = maps.OccupancyGrid(np.tile(one.occupied, (3, 3)), np.tile(one.unknown, (3, 3)), one.resolution,
                             one.origin, source="bench:nine-offices")
    return ofdr.scenarios.get("office").with_map(big).replace(name="nine-offices")


def plan_time(sc: ofdr.Scenario, iterations: int, seed: int, kw: dict) -> tuple[float, int]:
    pl = Planner(sc, resolve_options(sc, iterations=iterations, seed=seed, **kw))
    pl.run()
    return pl.elapsed, pl.tree.n


def setup_time(side: int = 4000) -> dict[str, float]:
    """Seconds to turn a ``side``² office-like grid into pieces, a scenario and a planner."""
    base = maps.office_grid()
    reps = (-(-side // base.shape[0]), -(-side // base.shape[1]))
    occ = np.tile(base.occupied, reps)[:side, :side]
    unk = np.tile(base.unknown, reps)[:side, :side]
    out = {}
    t = time.perf_counter()
    grid = maps.OccupancyGrid(occ, unk, 0.05, (-0.2, -0.2), source="bench:tiled-office")
    pieces = maps.grid_pieces(grid)
    out["grid to pieces"] = time.perf_counter() - t
    out["pieces"] = float(len(pieces))
    t = time.perf_counter()
    try:
        sc = ofdr.scenarios.get("office").with_map(grid)
    except ofdr.ScenarioError as err:  # the set-up's memory check (see the README's limitations)
        print(f"scenario refused: {err}")
        return out
    out["pieces to scenario"] = time.perf_counter() - t
    t = time.perf_counter()
    Planner(sc, resolve_options(sc, iterations=10))
    out["planner set-up"] = time.perf_counter() - t
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--iterations", type=int, default=1200)
    ap.add_argument("--seeds", type=int, default=5, help="office crossings of the default dr (0: skip)")
    ap.add_argument("--off-repeats", type=int, default=1,
                    help="seeds of the culling-off rows (the union without culling is slow: default 1)")
    ap.add_argument("--no-setup", action="store_true", help="skip the 4 000 x 4 000 set-up")
    args = ap.parse_args()
    maps_ = {"office": ofdr.scenarios.get("office"), "nine offices": map_2000()}
    for sc in maps_.values():  # warm-up: imports, compiled code from the cache
        for _, kw in CONFIGS:
            plan_time(sc, 30, 0, kw)
    print(f"# ofdr {ofdr.__version__}, python {platform.python_version()}, {platform.machine()}, "
          f"{os.cpu_count()} cores; medians of {args.repeats} seeds, {args.iterations} iterations")
    for label, sc in maps_.items():
        rows: dict[str, list[tuple[float, int]]] = {}
        for seed in range(args.repeats):
            for name, kw in CONFIGS:
                for cull in ("auto", "off"):
                    if cull == "off" and seed >= args.off_repeats:
                        continue
                    rows.setdefault(f"{name} [{cull}]", []).append(
                        plan_time(sc, args.iterations, seed, {**kw, "culling": cull}))
        print(f"\n## {label}: {len(sc.obstacles)} pieces")
        print(f"{'planner':28s} {'it/s':>8s} {'min..max it/s':>16s} {'nodes':>7s} {'speed-up':>9s}")
        for name, _ in CONFIGS:
            med = {}
            for cull in ("auto", "off"):
                ts = [t for t, _ in rows[f"{name} [{cull}]"]]
                med[cull] = statistics.median(ts)
                lo, hi = args.iterations / max(ts), args.iterations / min(ts)
                nodes = statistics.median(n for _, n in rows[f"{name} [{cull}]"])
                up = f"{med['off'] / med['auto']:8.1f}x" if cull == "off" else ""
                print(f"{name + ' [culling ' + cull + ']':28s} {args.iterations / med[cull]:8.0f} "
                      f"{lo:7.0f}..{hi:7.0f} {nodes:7.0f} {up:>9s}")
    if not args.no_setup:
        print("\n## set-up of a 4 000 x 4 000 grid (office tiled, 0.05 m)")
        for k, v in setup_time().items():
            print(f"{k:20s} {v:10.2f}" + ("" if k == "pieces" else " s"))
    if args.seeds:
        print(f"\n## default dr across the office, {args.seeds} seeds (the scenario's 6 000 iterations)")
        sc = maps_["office"]
        for seed in range(args.seeds):
            r = ofdr.plan(sc, seed=seed)
            cost = f"{r.path.cost:.2f} m" if r.goal_reached else "-"
            print(f"seed {seed}: goal {'reached' if r.goal_reached else 'NOT reached'}, planning "
                  f"{r.planning_s:.1f} s, path {cost}")


if __name__ == "__main__":
    main()
