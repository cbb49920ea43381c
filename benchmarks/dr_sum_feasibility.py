"""Why DR with the sum guarantee finds no path on the paper map: the numbers quoted in the README.

Run:  python benchmarks/dr_sum_feasibility.py

Prints the planner's own diagnosis of the root (best of 32 probe edges), then the DR risk bound
summed over the five obstacles at points of the goal region, at the steady-state covariance
(time index 150, 15 s into the plan).
"""

from __future__ import annotations

import numpy as np

import ofdr
from ofdr.options import PlannerOptions
from ofdr.planning.planner import Planner


def main() -> None:
    res = ofdr.plan("paper", mode="dr", iterations=50)
    print("root:", res.message)
    pl = Planner(ofdr.scenarios.paper(), PlannerOptions(mode="dr"))
    tau = 150
    pl.cache.ensure(tau)
    std = float(np.sqrt(pl.cache.true_cov(tau)[0, 0]))
    xs, ys = np.meshgrid(np.linspace(-1.19, -1.01, 10), np.linspace(0.81, 1.09, 15))
    pts = np.c_[xs.ravel(), ys.ravel(), np.zeros((xs.size, 2))]
    total = pl.checker.point_risk(pts, np.full(len(pts), tau)).sum(axis=1)
    centre = pl.checker.point_risk(np.array([[-1.1, 0.95, 0.0, 0.0]]), np.array([tau]))[0]
    print(f"steady-state position std {std:.3f} m; summed DR bound over the goal region: "
          f"{total.min():.3f}..{total.max():.3f}; at its centre {centre.sum():.3f} "
          f"(per obstacle {np.round(centre, 4).tolist()})")


if __name__ == "__main__":
    main()
