"""Costs of the compiled loop's pieces, measured inside compiled code on a grown tree.

Run:  python benchmarks/bench_loop_parts.py [--iterations 100000]

Grows a ``dr --risk-allocation per-obstacle`` tree on the paper map with the compiled loop, then
times, in numba-compiled loops (no interpreter in between): a nearest plus a near-radius query on
the grid at the tree's current radius, and an edge's mean propagation plus its length cost; then the
union bound's compiled screen per edge and per belief on a 1500-iteration union tree.
"""

from __future__ import annotations

import argparse
import time

import numba
import numpy as np

import ofdr
from ofdr.options import PlannerOptions
from ofdr.planning import compiled as C
from ofdr.planning import grid as G
from ofdr.planning.planner import Planner


@numba.njit
def _grid_queries(S, P, qs, r, reps):
    out = np.empty(S.grid.nxt.shape[0], np.int64)
    qm = np.empty(P.metric.shape[1])
    tot = 0
    for k in range(reps):
        q = qs[k % qs.shape[0]]
        C._query_coords(P, q[0], q[1], qm)
        tot += G.grid_nearest(S.grid, qm, q[0], q[1])
        tot += G.grid_within(S.grid, qm, q[0], q[1], r, out)
    return tot


@numba.njit
def _propagations(S, P, reps):
    out = np.empty((P.T + 1, P.nz))
    acc = 0.0
    for k in range(reps):
        C._propagate(P, S, S.means[k % 1000, P.T], 0.1, 0.2, out)
        acc += C._length(P, out)
    return acc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=100_000)
    args = ap.parse_args()
    pl = Planner(ofdr.scenarios.get("paper"),
                 PlannerOptions(mode="dr", risk_allocation="per-obstacle", iterations=args.iterations),
                 loop="compiled")
    pl.run()
    loop = pl._compiled
    P, S = loop.problem, loop._state()
    qs = np.random.default_rng(0).uniform([-1.2, -0.1], [1.2, 2.1], (1000, 2))
    n = pl.tree.n
    r = pl.near_radius(n)
    _grid_queries(S, P, qs, r, 10)
    _propagations(S, P, 10)
    t = time.perf_counter()
    _grid_queries(S, P, qs, r, 100_000)
    print(f"tree of {n} nodes: nearest + near query {(time.perf_counter() - t) / 1e5 * 1e6:.2f} us")
    t = time.perf_counter()
    _propagations(S, P, 1_000_000)
    print(f"edge propagation + length cost {(time.perf_counter() - t) / 1e6 * 1e6:.3f} us")
    union_screen()


def union_screen() -> None:
    """The union bound's compiled screen on the edges of a grown union tree (steps, then steps
    and the interpolated beliefs between them)."""
    from ofdr.risk import kernels

    pl = Planner(ofdr.scenarios.get("paper"), PlannerOptions(iterations=1500), loop="compiled")
    pl.run()
    chk, t = pl.checker, pl.tree
    means = np.ascontiguousarray(t.means[1 : t.n])
    keys = np.ascontiguousarray(t.keys[1 : t.n], dtype=np.int64)
    relcov = chk._relcov()
    for between in (False, True):
        kernels.union_check_kernel(means[:5], keys[:5], relcov, chk._union_problem, between)
        t0 = time.perf_counter()
        for _ in range(5):
            kernels.union_check_kernel(means, keys, relcov, chk._union_problem, between)
        dt = (time.perf_counter() - t0) / 5 / means.shape[0]
        beliefs = means.shape[1] + (chk.between_steps * (means.shape[1] - 1) if between else 0)
        print(f"union screen{' with between-step beliefs' if between else ''}: {dt * 1e6:.1f} us per "
              f"edge, {dt / beliefs * 1e6:.2f} us per belief")


if __name__ == "__main__":
    main()
