"""Planning on maps: iterations per second with hundreds and thousands of pieces, culling on and off,
the set-up of a large occupancy grid, and the office crossing per seed.

Run:  python benchmarks/bench_maps.py [--repeats 3] [--iterations 1200] [--seeds 5]
      python benchmarks/bench_maps.py --big-grid 4000 [--big-iterations 400] [--big-cli]

Maps: the built-in office (paper robot, 248 boxes at 0.05 m, including its speckle cells) and nine
offices in a 3 x 3 block (36 m x 24 m, 2 232 boxes). Per map and configuration — ``det``, ``cc``,
``dr/per-obstacle`` (face bound) and ``dr`` (the union bound, the default) — the median planning
time of ``--repeats`` seeds of the compiled loop with culling (``auto``), and of ``--off-repeats``
seeds without (``off``), interleaved so machine load hits all alike; ratios are of medians in the
same run. Then the set-up of a 4 000 x 4 000 grid (grid to pieces to a scenario to a planner),
and the default ``dr`` across the office for ``--seeds`` seeds: goal reached, planning seconds,
path length. ``--big-grid SIDE`` instead plans on a ``SIDE``² tiled office with each planner in a
fresh process: iterations per second and the process's peak resident memory.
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


def _big_grid_run(side: int, iterations: int, kw: dict) -> dict[str, float]:
    """In a fresh process: plan ``iterations`` on the ``side``² tiled office; seconds, nodes, peak RSS."""
    import resource

    base = maps.office_grid()
    reps = (-(-side // base.shape[0]), -(-side // base.shape[1]))
    grid = maps.OccupancyGrid(np.tile(base.occupied, reps)[:side, :side],
                              np.tile(base.unknown, reps)[:side, :side], 0.05, (-0.2, -0.2),
                              source="bench:tiled-office")
    sc = ofdr.scenarios.get("office").with_map(grid)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out = {"pieces": float(len(sc.obstacles)), "rss_setup_mib": before}
    if kw is not None:
        t = time.perf_counter()
        pl = Planner(sc, resolve_options(sc, iterations=iterations, seed=0, **kw))
        out["planner_setup_s"] = time.perf_counter() - t
        pl.run()
        out.update(planning_s=pl.elapsed, nodes=float(pl.tree.n))
    out["rss_peak_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def big_grid(side: int, iterations: int) -> None:
    """Plan on the ``side``² tiled office (92 348 pieces at 4 000): each planner in a fresh process,
    so that its peak resident memory is its own (the first row: the map and scenario alone)."""
    import concurrent.futures
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    print(f"\n## planning on a {side} x {side} grid (office tiled, 0.05 m), {iterations} iterations, seed 0")
    print(f"{'planner':20s} {'pieces':>7s} {'it/s':>8s} {'nodes':>6s} {'set-up s':>9s} {'peak RSS MiB':>13s}")
    for name, kw in [("(map only)", None)] + CONFIGS:
        with concurrent.futures.ProcessPoolExecutor(1, mp_context=ctx) as ex:
            r = ex.submit(_big_grid_run, side, iterations, kw).result()
        rate = f"{iterations / r['planning_s']:8.0f}" if "planning_s" in r else f"{'':8s}"
        nodes = f"{r['nodes']:6.0f}" if "nodes" in r else f"{'':6s}"
        setup = f"{r['planner_setup_s']:9.2f}" if "planner_setup_s" in r else f"{'':9s}"
        print(f"{name:20s} {r['pieces']:7.0f} {rate} {nodes} {setup} {r['rss_peak_mib']:13.0f}")


def big_grid_cli(side: int) -> None:
    """As a user with a large SLAM map: the ``side``² tiled office written as a map_server PGM +
    YAML, ``examples/maps/office.toml`` pointed at it with the first office as workspace, then
    ``ofdr plan --no-figure`` in a subprocess: wall time, planning time, goal, ``result.json``'s size."""
    import json
    import re
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    base = maps.office_grid()
    reps = (-(-side // base.shape[0]), -(-side // base.shape[1]))
    grid = maps.OccupancyGrid(np.tile(base.occupied, reps)[:side, :side],
                              np.tile(base.unknown, reps)[:side, :side], 0.05, (-0.2, -0.2),
                              source="bench:tiled-office")
    toml = (Path(__file__).resolve().parents[1] / "examples" / "maps" / "office.toml").read_text()
    toml = re.sub(r'file = "office.yaml".*', 'file = "big.yaml"', toml)
    xmin, xmax, ymin, ymax = base.extent
    toml += f"\n[workspace]\nbox = [{xmin}, {xmax}, {ymin}, {ymax}]\n"
    with tempfile.TemporaryDirectory() as d:
        maps.write_map_yaml(grid, Path(d) / "big.yaml")
        (Path(d) / "big.toml").write_text(toml)
        t = time.perf_counter()
        cmd = ["plan", "--scenario", str(Path(d) / "big.toml"), "--out", str(Path(d) / "run"), "--seed", "0",
               "--no-figure", "--quiet"]
        subprocess.run([sys.executable, "-m", "ofdr", *cmd], check=True)
        wall = time.perf_counter() - t
        res = Path(d) / "run" / "result.json"
        doc = json.loads(res.read_text())
        print(f"\n## ofdr plan on a {side} x {side} map_server map (the first office as workspace, seed 0)")
        print(f"wall {wall:.1f} s, planning {doc['timing']['planning_s']:.1f} s, "
              f"goal {'reached' if doc['goal_reached'] else 'NOT reached'}, "
              f"result.json {res.stat().st_size / 2**20:.0f} MiB")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--iterations", type=int, default=1200)
    ap.add_argument("--seeds", type=int, default=5, help="office crossings of the default dr (0: skip)")
    ap.add_argument("--off-repeats", type=int, default=1,
                    help="seeds of the culling-off rows (the union without culling is slow: default 1)")
    ap.add_argument("--no-setup", action="store_true", help="skip the 4 000 x 4 000 set-up")
    ap.add_argument("--big-grid", type=int, default=0, metavar="SIDE",
                    help="only plan on a SIDE x SIDE tiled office (e.g. 4000): it/s and peak memory")
    ap.add_argument("--big-iterations", type=int, default=400, help="iterations of --big-grid (default 400)")
    ap.add_argument("--big-cli", action="store_true",
                    help="with --big-grid: also run `ofdr plan` on it, written as a map_server map")
    args = ap.parse_args()
    if args.big_grid:
        big_grid(args.big_grid, args.big_iterations)
        if args.big_cli:
            big_grid_cli(args.big_grid)
        return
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
