"""What the calibrated beliefs cost and change: nonlinear plans with ``belief_bound = "calibrated"``
(the default) against the plain linearisation, in the same run.

Run:  python benchmarks/bench_calibration.py                       # unicycle, diffdrive, car, flytrap
      python benchmarks/bench_calibration.py --scenarios unicycle --iterations 1500 --seeds 0,1,2

Printed per scenario and seed: the linearised plan (wall s, path m) and the calibrated one (plans
made, trees re-checked at a wider inflation, final inflation, certified, path m, wall s: planning +
flights), and the planner's own speed — iterations per second of one plan at the calibrated
inflation against one at 1 (the same seed, the same loop: the inflation only scales the noise the
beliefs are computed with, so a ratio near 1 says the bound costs the loop nothing; the rest is
re-plans and flights; ``--no-rate`` skips it). Medians over seeds at
the end. The box is shared: read ratios from one run, not absolute numbers across runs.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time

import ofdr


def _rate(scenario: str, iterations: int, seed: int, inflation: float) -> float:
    res = ofdr.plan(scenario, iterations=iterations, seed=seed, belief_bound="linearised",
                    inflation=inflation)
    return float(res.stats["iterations"]) / max(res.planning_s, 1e-9)


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--scenarios", default="unicycle,diffdrive,car,flytrap")
    ap.add_argument("--iterations", type=int, default=3000)
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--no-rate", action="store_true",
                    help="skip the loop's it/s at c and at 1 (two more plans per seed)")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    print(f"load average {os.getloadavg()[0]:.1f}; {args.iterations} iterations")
    print(f"{'scenario':10s} {'seed':>4s} {'lin s':>6s} {'lin m':>6s} {'plans':>5s} {'rechk':>5s} {'c':>6s} "
          f"{'cert':>5s} "
          f"{'cal m':>6s} {'cal s':>6s} {'flights s':>9s} {'it/s c=1':>9s} {'it/s c':>8s} {'ratio':>6s}")
    for name in args.scenarios.split(","):
        ratios, walls = [], []
        for seed in seeds:
            t0 = time.perf_counter()
            lin = ofdr.plan(name, iterations=args.iterations, seed=seed, belief_bound="linearised")
            t_lin = time.perf_counter() - t0
            t0 = time.perf_counter()
            cal = ofdr.plan(name, iterations=args.iterations, seed=seed)
            t_cal = time.perf_counter() - t0
            rec = cal.calibration or {}
            c = float(cal.options.inflation)
            r1 = math.nan if args.no_rate else _rate(name, args.iterations, seed, 1.0)
            rc = math.nan if args.no_rate else _rate(name, args.iterations, seed, c)
            ratios.append(rc / r1)
            walls.append(t_cal / t_lin)
            print(f"{name:10s} {seed:4d} {t_lin:6.1f} {lin.path.cost if lin.path else float('nan'):6.2f} "
                  f"{rec.get('plans', 1):5d} {rec.get('rechecks', 0):5d} {c:6.3f} "
                  f"{str(rec.get('certified', '-')):>5s} "
                  f"{cal.path.cost if cal.path else float('nan'):6.2f} {t_cal:6.1f} "
                  f"{rec.get('calibration_s', 0.0):9.1f} {r1:9.0f} {rc:8.0f} {rc / r1:6.2f}")
        print(f"{name:10s} median: calibrated / linearised wall {statistics.median(walls):.2f}x; "
              f"loop speed at c / at 1 {statistics.median(ratios):.2f}x")


if __name__ == "__main__":
    main()
