"""The between-step rule of the union bound against dense sampling of the segments.

Run:  python benchmarks/between_steps.py [--iterations 1500] [--seed 0] [--points 15]

For ``between_steps`` 0, 1 and 3 it plans the paper scenario and evaluates the exact union SDP at
``--points`` interpolated beliefs of every segment of the exported path (mean on the segment,
covariance the convex combination), printing the largest value at the steps and between them.
"""

from __future__ import annotations

import argparse

import numpy as np

import ofdr
from ofdr.options import PlannerOptions
from ofdr.planning.planner import Planner
from ofdr.results.result import build_result
from ofdr.risk.union import cheap_union_bound, union_sdp


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=1500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--points", type=int, default=15)
    args = ap.parse_args()
    sc = ofdr.scenarios.paper()
    print(f"{'between_steps':>13s} {'path m':>7s} {'max at steps':>13s} {'max between':>12s}")
    for k in (0, 1, 3):
        pl = Planner(sc, PlannerOptions(iterations=args.iterations, seed=args.seed, between_steps=k))
        pl.run()
        p = build_result(pl).path
        if p is None:
            print(f"{k:13d} no path")
            continue
        obs = pl.checker._union_sdp_obstacles
        at_steps = max(union_sdp(p.mean[t], p.cov[t], obs).value for t in range(p.steps + 1))
        between = 0.0
        for t in range(p.steps):
            for s in np.linspace(0, 1, args.points + 2)[1:-1]:
                mean = (1 - s) * p.mean[t] + s * p.mean[t + 1]
                cov = (1 - s) * p.cov[t] + s * p.cov[t + 1]
                if cheap_union_bound(mean, cov, obs).bound <= between:
                    continue  # cannot raise the maximum
                between = max(between, union_sdp(mean, cov, obs).value)
        print(f"{k:13d} {p.cost:7.3f} {at_steps:13.5f} {between:12.5f}")


if __name__ == "__main__":
    main()
