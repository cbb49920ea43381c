"""Monte Carlo throughput: rollout-steps per second of ``ofdr validate`` on the paper scenario.

Run:  python benchmarks/bench_validate.py [--repeats 5] [--samples 20000]

One rollout-step is one time step of one rollout: true dynamics, measurement, Kalman update,
policy and the collision test against every obstacle, plus drawing its noise. The plan is the
``det`` plan of the paper scenario (seed 0, 1200 iterations); medians over ``repeats`` runs.
"""

from __future__ import annotations

import argparse
import statistics

import ofdr
from ofdr.montecarlo.noise import parse_families
from ofdr.montecarlo.validate import validate
from ofdr.results.schema import load_plan


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--samples", type=int, default=20000)
    args = ap.parse_args()
    res = ofdr.plan("paper", mode="det", seed=0)
    plan = load_plan(res)
    print(f"# plan: {plan.steps} steps, {plan.n_obstacles} obstacles; {args.samples} rollouts, "
          f"{args.repeats} repeats")
    print(f"{'family':14s} {'median M rollout-steps/s':>26s} {'min..max':>14s}")
    for fam in ("gaussian", "laplace", "student-t", "sparse", "worst-case"):
        rates = []
        for r in range(args.repeats):
            rep = validate(plan, parse_families(fam), samples=args.samples, seed=r, keep=0)
            rates.append(rep.rollout_steps_per_s / 1e6)
        print(f"{fam:14s} {statistics.median(rates):26.2f} {min(rates):6.2f}..{max(rates):6.2f}")


if __name__ == "__main__":
    main()
