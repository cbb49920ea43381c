"""The union bound's cost: ``dr`` (union, default) against ``dr --risk-allocation per-obstacle``.

Run:  python benchmarks/bench_union.py [--repeats 5] [--iterations 3000]

Both planners run on the paper scenario with seeds 0..repeats-1, interleaved (machine load hits
both alike). Printed per seed: planning time of each, their ratio, and for the union planner the
number of exact SDPs solved (by the compiled interior-point method, ``ofdr.risk.union.ipm``, or
Clarabel where it proves nothing), their total time, the beliefs decided by an earlier SDP's
quadratic (a certificate, no new solve) and those refused by an earlier SDP's worst-case law (a
lower bound above alpha, no new solve). The issue's budget is a ratio of medians <= 2.
"""

from __future__ import annotations

import argparse
import platform
import statistics

import ofdr


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--iterations", type=int, default=3000)
    ap.add_argument("--scenario", default="paper")
    args = ap.parse_args()
    sc = ofdr.scenarios.get(args.scenario)
    # warm-up: imports and compiled kernels, the exact decisions' too (a plan's first SDPs come
    # after some hundred iterations)
    ofdr.plan(sc, iterations=600)
    ofdr.plan(sc, iterations=600, risk_allocation="per-obstacle")
    print(f"# ofdr {ofdr.__version__}, python {platform.python_version()}, {args.scenario}, "
          f"{args.iterations} iterations")
    print(f"{'seed':>4s} {'union s':>8s} {'per-obs s':>9s} {'ratio':>6s} {'SDPs':>5s} {'SDP s':>6s} "
          f"{'ms/SDP':>7s} {'certified':>9s} {'refuted':>7s} {'goal':>5s} {'cost m':>7s}")
    tu, tp = [], []
    for seed in range(args.repeats):
        u = ofdr.plan(sc, iterations=args.iterations, seed=seed)
        p = ofdr.plan(sc, iterations=args.iterations, seed=seed, risk_allocation="per-obstacle")
        tu.append(u.planning_s)
        tp.append(p.planning_s)
        st = u.stats
        per = 1e3 * st["sdp_seconds"] / max(st["sdp_solves"], 1)
        print(f"{seed:4d} {u.planning_s:8.3f} {p.planning_s:9.3f} {u.planning_s / p.planning_s:6.2f} "
              f"{st['sdp_solves']:5d} {st['sdp_seconds']:6.2f} {per:7.2f} {st['certified']:9d} "
              f"{st.get('refuted', 0):7d} "
              f"{'yes' if u.goal_reached else 'no':>5s} {u.path.cost if u.path else float('nan'):7.3f}")
    mu, mp = statistics.median(tu), statistics.median(tp)
    print(f"median: union {mu:.3f} s ({args.iterations / mu:,.0f} it/s), per-obstacle {mp:.3f} s "
          f"({args.iterations / mp:,.0f} it/s), ratio of medians {mu / mp:.2f}")
    sdp_values(sc, args.iterations)


def sdp_values(sc: ofdr.Scenario, iterations: int) -> None:
    """Where the beliefs that needed an SDP lie: their exact union value over alpha (seed 0)."""
    import numpy as np

    from ofdr.options import PlannerOptions
    from ofdr.planning.planner import Planner
    from ofdr.risk import checker
    from ofdr.risk.union import ipm

    pl = Planner(sc, PlannerOptions(iterations=iterations, seed=0))
    solver, values = pl.checker._union_sdp, []
    decide, solve = ipm.decide_belief, solver.solve

    def exact(mean, cov):  # solved to the end (not stopped at the decision): the exact value
        values.append(solve(mean, cov, None, try_compiled=False).value)

    def recording_compiled(mean, cov, *args):
        code = decide(mean, cov, *args)
        if code not in (ipm.BY_CERTIFICATE, ipm.BY_LAW):  # an SDP was needed
            exact(mean, cov)
        return code

    def recording(mean, cov, alpha=None, try_compiled=True):  # the Clarabel path (no numba, fallbacks)
        exact(mean, cov)
        return solve(mean, cov, alpha, try_compiled)

    checker.ipm.decide_belief = recording_compiled
    solver.solve = recording
    try:
        pl.run()
    finally:
        checker.ipm.decide_belief = decide
    v = np.array(values) / pl.options.alpha
    q = np.percentile(v, [0, 50, 100])
    print(f"SDP values / alpha, seed 0 ({v.size} SDPs): min {q[0]:.2f}, median {q[1]:.2f}, "
          f"max {q[2]:.2f}; {np.mean(v > 1):.0%} above alpha")


if __name__ == "__main__":
    main()
