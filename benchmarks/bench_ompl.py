"""Reference: the paper's geometry planned by OMPL's geometric RRT* (a compiled point planner).

Run:  pip install 'ofdr[bench]' && python benchmarks/bench_ompl.py [--repeats 5]

Range 0.2 m, 1200 iterations (counted by the termination condition), goal within 0.1 m of the
goal region's centre, the validity checker a Python callback testing the five rectangles and the
workspace. No uncertainty, no dynamics: this is what a compiled point planner costs per iteration,
the floor a belief-space planner is compared with.
"""

from __future__ import annotations

import argparse
import statistics
import time

from ofdr.problem.builtin import PAPER_OBSTACLES


def run(iterations: int, seed: int) -> tuple[float, float | None, int]:
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    ou.setLogLevel(ou.LOG_ERROR)
    space = ob.RealVectorStateSpace(2)
    b = ob.RealVectorBounds(2)
    b.setLow(0, -1.2)
    b.setHigh(0, 1.2)
    b.setLow(1, -0.1)
    b.setHigh(1, 2.1)
    space.setBounds(b)

    def valid(s) -> bool:
        x, y = s[0], s[1]
        return not any(rx <= x <= rx + w and ry <= y <= ry + h for rx, ry, w, h in PAPER_OBSTACLES)

    ss = og.SimpleSetup(space)
    ss.setStateValidityChecker(valid)
    start, goal = space.allocState(), space.allocState()
    start[0], start[1] = 0.0, 0.0
    goal[0], goal[1] = -1.1, 0.95
    ss.setStartAndGoalStates(start, goal, 0.1)
    planner = og.RRTstar(ss.getSpaceInformation())
    planner.setRange(0.2)
    ss.setPlanner(planner)
    count = [0]

    def stop() -> bool:
        count[0] += 1
        return count[0] > iterations

    t = time.perf_counter()
    ss.solve(ob.PlannerTerminationCondition(stop))
    elapsed = time.perf_counter() - t
    pd = ob.PlannerData(ss.getSpaceInformation())
    ss.getPlannerData(pd)
    cost = ss.getSolutionPath().length() if ss.haveExactSolutionPath() else None
    return elapsed, cost, pd.numVertices()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--iterations", type=int, default=1200)
    args = ap.parse_args()
    try:
        import ompl  # noqa: F401
    except ImportError:
        print("ompl is not installed: pip install 'ofdr[bench]'")
        return
    from ompl import util as ou

    ou.RNG.setSeed(1)  # once, before any sampling: the sequence of runs is reproducible
    res = [run(args.iterations, s) for s in range(args.repeats)]
    ts = [r[0] for r in res]
    print(f"OMPL RRT* (range 0.2, {args.iterations} iterations, {args.repeats} seeds): median "
          f"{statistics.median(ts) * 1e3:.1f} ms ({min(ts) * 1e3:.1f}..{max(ts) * 1e3:.1f}), "
          f"{statistics.median(ts) / args.iterations * 1e6:.1f} us/iteration, "
          f"median vertices {statistics.median(r[2] for r in res):.0f}, "
          f"costs {[None if r[1] is None else round(r[1], 3) for r in res]}")


if __name__ == "__main__":
    main()
