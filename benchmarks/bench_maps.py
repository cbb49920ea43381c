"""Planning on maps: iterations per second with hundreds and thousands of pieces, culling on and off,
the set-up of a large occupancy grid, and the office crossing per seed.

Run:  python benchmarks/bench_maps.py [--repeats 3] [--iterations 1200] [--seeds 5]

Maps: the built-in office (paper robot, 248 boxes at 0.05 m) and the same office with 1 750 sensor
speckle cells scattered in its free space (about 2 000 boxes; speckle is what SLAM maps are full
of, and each cell is a real obstacle). Per map and configuration — ``det``, ``cc``,
``dr/per-obstacle`` (face bound) and ``dr`` (the union bound, the default) — the median planning
time of ``--repeats`` seeds of the compiled loop, with culling (``auto``) and without (``off``),
interleaved so machine load hits all alike; ratios are of medians in the same run. Then the set-up
of a 4 000 x 4 000 grid (grid to pieces to a scenario to a planner), and the default ``dr`` across
the office for ``--seeds`` seeds: goal reached, planning seconds, path length.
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


def speckled_office(n_speckle: int = 1750, seed: int = 0) -> ofdr.Scenario:
    """The office with ``n_speckle`` isolated occupied cells in free space away from start and goal."""
    grid = maps.office_grid()
    occ = grid.occupied.copy()
    rng = np.random.default_rng(seed)
    free = np.argwhere(grid.free)
    xy = np.array(grid.origin) + (free[:, ::-1] + 0.5) * grid.resolution
    far = (np.hypot(*(xy - maps.OFFICE_START).T) > 0.6) & (np.hypot(*(xy - maps.OFFICE_GOAL).T) > 0.6)
    # Isolated: no two speckles side by side (each stays its own piece).
    pick = free[far][rng.permutation(int(far.sum()))]
    taken = np.zeros_like(occ)
    n = 0
    for r, c in pick:
        if n == n_speckle:
            break
        box = (slice(max(r - 1, 0), r + 2), slice(max(c - 1, 0), c + 2))
        if taken[box].any() or occ[box].any():
            continue
        occ[r, c] = taken[r, c] = True
        n += 1
    speck = maps.OccupancyGrid(occ, grid.unknown, grid.resolution, grid.origin,
                               source="bench:speckled-office")
    return ofdr.scenarios.get("office").with_map(speck).replace(name="office-speckled")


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
    t = time.perf_counter()
    sc = ofdr.scenarios.get("office").with_map(grid)
    out["pieces to scenario"] = time.perf_counter() - t
    t = time.perf_counter()
    Planner(sc, resolve_options(sc, iterations=10))
    out["planner set-up"] = time.perf_counter() - t
    out["pieces"] = float(len(pieces))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--iterations", type=int, default=1200)
    ap.add_argument("--seeds", type=int, default=5, help="office crossings of the default dr (0: skip)")
    ap.add_argument("--no-setup", action="store_true", help="skip the 4 000 x 4 000 set-up")
    args = ap.parse_args()
    maps_ = {"office": ofdr.scenarios.get("office"), "office + speckle": speckled_office()}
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
