"""Monte Carlo throughput: rollout-steps per second of ``ofdr validate``.

Run:  python benchmarks/bench_validate.py [--repeats 5] [--samples 20000] [--scenario paper] [--mode det]
      python benchmarks/bench_validate.py --scenario car --mode dr --families gaussian,worst-case
      python benchmarks/bench_validate.py --scenario unicycle --estimator ukf --samples 2000

One rollout-step is one time step of one rollout: true dynamics, measurement, Kalman update,
policy and the collision test against every obstacle, plus drawing its noise. The plan is the
``det`` plan of the scenario (``--mode``, ``--seed``; the scenario's iterations); medians over
``repeats`` runs.
With many obstacles (``--scenario office``) each family also runs with the full inside test (every
face of every piece at every rollout, :data:`ofdr.montecarlo.inside.BUCKET_MIN_OBSTACLES` lifted),
interleaved, for the ratio. For a nonlinear robot (``--scenario unicycle``, ``car``) each family
also runs with the flight pieces (policy, truth, sensors and online filter called step by step for
all rollouts) instead of the compiled rollouts of :mod:`ofdr.montecarlo.rollouts`, interleaved.
"""

from __future__ import annotations

import argparse
import statistics

import ofdr
from ofdr.montecarlo import inside
from ofdr.montecarlo.noise import parse_families
from ofdr.montecarlo.validate import ClosedLoop, validate
from ofdr.results.schema import load_plan


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--samples", type=int, default=20000)
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--families", default="gaussian,laplace,student-t,sparse,worst-case")
    ap.add_argument("--mode", default="det", choices=["det", "cc", "dr"], help="the plan mode (default det)")
    ap.add_argument("--seed", type=int, default=0, help="the planner's seed (default 0)")
    ap.add_argument("--estimator", default=None, choices=["ekf", "ukf"],
                    help="a nonlinear robot's filter (default: the scenario's)")
    args = ap.parse_args()
    try:
        extra = {} if args.estimator is None else {"estimator": args.estimator}
        plan = load_plan(ofdr.plan(args.scenario, mode=args.mode, seed=args.seed, **extra))
    except ofdr.OfdrError as e:  # an unknown scenario, or a plan that did not reach the goal
        ap.error(str(e))
    print(f"# plan: {plan.steps} steps, {plan.n_obstacles} obstacles; {args.samples} rollouts, "
          f"{args.repeats} repeats")
    print(f"{'family':26s} {'median M rollout-steps/s':>14s} {'min..max':>14s}")
    variants = [("", inside.BUCKET_MIN_OBSTACLES, True)]
    if plan.n_obstacles > inside.BUCKET_MIN_OBSTACLES:
        variants.append((" (full test)", 10**9, True))
    if plan.model.robot is not None:  # a nonlinear robot: also the flight pieces, step by step
        variants.append((" (flight pieces)", inside.BUCKET_MIN_OBSTACLES, False))
    for fam in args.families.split(","):
        rates: dict[str, list[float]] = {label: [] for label, _, _ in variants}
        for r in range(args.repeats):
            for label, limit, compiled in variants:
                inside.BUCKET_MIN_OBSTACLES = limit
                ClosedLoop.use_compiled_flight = compiled
                rep = validate(plan, parse_families(fam), samples=args.samples, seed=r, keep=0)
                rates[label].append(rep.rollout_steps_per_s / 1e6)
        inside.BUCKET_MIN_OBSTACLES = variants[0][1]
        ClosedLoop.use_compiled_flight = True
        for label, rs in rates.items():
            print(f"{fam + label:26s} {statistics.median(rs):14.2f} {min(rs):6.2f}..{max(rs):6.2f}")

if __name__ == "__main__":
    main()
