"""Monte Carlo throughput: rollout-steps per second of ``ofdr validate``.

Run:  python benchmarks/bench_validate.py [--repeats 5] [--samples 20000] [--scenario paper] [--mode det]
      python benchmarks/bench_validate.py --scenario car --mode dr --families gaussian,worst-case
      python benchmarks/bench_validate.py --scenario unicycle --estimator ukf --samples 2000
      python benchmarks/bench_validate.py --plan out/result.json --families gaussian --kernel

One rollout-step is one time step of one rollout: true dynamics, measurement, Kalman update,
policy and the collision test against every obstacle, plus drawing its noise. The plan is the
``det`` plan of the scenario (``--mode``, ``--seed``; the scenario's iterations); medians over
``repeats`` runs.
With many obstacles (``--scenario office``) each family also runs with the full inside test (every
face of every piece at every rollout, :data:`ofdr.montecarlo.inside.BUCKET_MIN_OBSTACLES` lifted),
interleaved, for the ratio. For a nonlinear robot (``--scenario unicycle``, ``car``) each family
also runs with the compiled rollouts flown one at a time and the noise drawn between chunks
(``(one at a time)``: :mod:`ofdr.montecarlo.rollouts` without its lanes and
:func:`~ofdr.montecarlo.validate.validate` without its draw ahead, as before issue 20 item 4) and,
unless ``--no-pieces``, with the flight pieces (policy, truth, sensors and online filter called
step by step for all rollouts), interleaved.
``--kernel`` (a nonlinear robot's EKF plan) also times the compiled flight alone on one thread
(:func:`ofdr.montecarlo.rollouts.fly` of 2 000 rollouts with the first family's noise), its
rollouts in lanes against one at a time (``in_lanes=False``), interleaved: less noisy than the
end-to-end rate on a shared machine. ``--plan`` validates a plan file instead of planning one.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

import ofdr
from ofdr.montecarlo import inside
from ofdr.montecarlo import validate as mc_validate
from ofdr.montecarlo.flight import NonlinearDynamics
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
    ap.add_argument("--plan", default=None, help="a result.json (or its directory) to validate instead")
    ap.add_argument("--no-pieces", action="store_true", help="without the flight pieces (the slowest)")
    ap.add_argument("--kernel", action="store_true",
                    help="also time the compiled flight alone on one thread, in lanes and one at a time")
    args = ap.parse_args()
    try:
        extra = {} if args.estimator is None else {"estimator": args.estimator}
        plan = load_plan(args.plan if args.plan else
                         ofdr.plan(args.scenario, mode=args.mode, seed=args.seed, **extra))
    except ofdr.OfdrError as e:  # an unknown scenario, or a plan that did not reach the goal
        ap.error(str(e))
    print(f"# plan: {plan.steps} steps, {plan.n_obstacles} obstacles; {args.samples} rollouts, "
          f"{args.repeats} repeats")
    print(f"{'family':26s} {'median M rollout-steps/s':>14s} {'min..max':>14s}")
    variants = [("", inside.BUCKET_MIN_OBSTACLES, True)]
    if plan.n_obstacles > inside.BUCKET_MIN_OBSTACLES:
        variants.append((" (full test)", 10**9, True))
    if plan.model.robot is not None:  # a nonlinear robot: the compiled flight before issue 20 item 4
        variants.append((" (one at a time)", inside.BUCKET_MIN_OBSTACLES, True))
        if not args.no_pieces:  # and the flight pieces, step by step
            variants.append((" (flight pieces)", inside.BUCKET_MIN_OBSTACLES, False))
    for fam in args.families.split(","):
        rates: dict[str, list[float]] = {label: [] for label, _, _ in variants}
        for r in range(args.repeats):
            for label, limit, compiled in variants:
                inside.BUCKET_MIN_OBSTACLES = limit
                ClosedLoop.use_compiled_flight = compiled
                # " (one at a time)": the rollouts one at a time, the noise drawn between chunks.
                ClosedLoop.use_lanes = mc_validate.DRAW_AHEAD = label != " (one at a time)"
                rep = validate(plan, parse_families(fam), samples=args.samples, seed=r, keep=0)
                rates[label].append(rep.rollout_steps_per_s / 1e6)
        inside.BUCKET_MIN_OBSTACLES = variants[0][1]
        ClosedLoop.use_compiled_flight = ClosedLoop.use_lanes = mc_validate.DRAW_AHEAD = True
        for label, rs in rates.items():
            print(f"{fam + label:26s} {statistics.median(rs):14.2f} {min(rs):6.2f}..{max(rs):6.2f}")
    if args.kernel and plan.model.robot is not None:
        kernel_alone(plan, parse_families(args.families.split(",")[0])[0], args.repeats)


def kernel_alone(plan, family, repeats: int, R: int = 2000) -> None:  # type: ignore[no-untyped-def]
    """ns per rollout-step of :func:`ofdr.montecarlo.rollouts.fly` on one thread, in lanes and one
    rollout at a time, interleaved (medians); the two flights compared to the bit."""
    from ofdr.montecarlo import rollouts

    loop = ClosedLoop(plan)
    if not loop.compiled_flight or plan.options.get("estimator") == "ukf":
        print("# --kernel: the EKF's compiled flight only")
        return
    d, N = loop.dynamics, plan.steps
    assert isinstance(d, NonlinearDynamics)
    eta = loop.draw(family, np.random.default_rng(0), R, None)
    init, ws, vs = loop.slices()
    z0 = plan.root_mean[:, None] + loop.F0 @ eta[init]
    W = np.stack([d.GFw @ eta[w] for w in ws])
    V = np.stack([d.HFv @ eta[v] for v in vs])
    args = (d.kernel, False, plan.mean, plan.u_nominal, plan.K, z0, plan.root_mean, plan.root_cov, W, V)
    times: dict[bool, list[float]] = {True: [], False: []}
    flights = {k: rollouts.fly(*args, n_threads=1, in_lanes=k) for k in times}  # (and compile)
    same = all(np.array_equal(a, b) for a, b in zip(flights[True], flights[False], strict=True))
    for _ in range(repeats):
        for k in times:
            t0 = time.perf_counter()
            rollouts.fly(*args, n_threads=1, in_lanes=k)
            times[k].append((time.perf_counter() - t0) / (R * N) * 1e9)
    one, lanes = statistics.median(times[False]), statistics.median(times[True])
    print(f"# kernel alone, one thread, {R} rollouts x {N} steps ({family.label}): one at a time "
          f"{one:.0f} ns, in lanes {lanes:.0f} ns per rollout-step (x{one / lanes:.2f}); the same flights "
          f"to the bit: {same}")

if __name__ == "__main__":
    main()
