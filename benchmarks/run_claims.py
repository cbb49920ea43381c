"""The measured claims of ``ofdr run`` (README, "Closed loop: ofdr run"): replanning against flying
the initial plan, 200 episodes each.

* ``crossing``: the cart is 30 % faster than its prior says (``obstacle_velocity_error = 0.3``),
  Gaussian noise; once as the built-in scenario (the cart is not measured: the robot cannot see the
  surprise) and once with the cart measured (absolute position, 5 cm std), where a replan from the
  current belief sees the cart where it is.
* the same with the cart twice as fast as its prior (``obstacle_velocity_error = 1.0``), where
  it reaches the robot's lane when the initial plan crosses it.
* ``paper``: the worst-case family (the union attack of the initial plan).

Every replan has a fixed iteration budget (not a time budget), so the table is reproducible to
the bit on any machine except the ``s/replan`` column::

    python benchmarks/run_claims.py                       # everything (about 15-25 min on 2 cores)
    python benchmarks/run_claims.py --only crossing --episodes 50
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

import ofdr


def crossing_measured() -> ofdr.Scenario:
    sc = ofdr.scenarios.crossing()
    cart = dataclasses.replace(sc.obstacles[0], sensor="absolute", sensor_cov=0.05**2 * np.eye(2))
    return sc.replace(name="crossing (cart measured)", obstacles=(cart,))


def row(label: str, res) -> str:
    s = res.summary()

    def r(k: str) -> str:
        lo, hi = s[f"{k}_ci"]
        return f"{s[f'{k}_rate']:.3f} [{lo:.3f}, {hi:.3f}]"

    ttg = s["time_to_goal_mean"]
    med = s["planning_s_per_replan_median"]
    p95 = s["planning_s_per_replan_p95"]
    return (f"| {label} | {res.settings.replan} | {s['episodes']} | {r('collision')} | {r('worst_step')} | "
            f"{r('success')} | {s['goal_rate']:.3f} | {'-' if ttg is None else f'{ttg:.2f}'} | "
            f"{s['path_length_mean']:.2f} | {s['replans_per_episode']:.1f} | {s['replans_kept_old']} | "
            f"{'-' if med is None else f'{med:.3f} / {p95:.3f}'} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--only", choices=["crossing", "crossing-measured", "paper"], action="append")
    ap.add_argument("--iterations", type=int, default=1200, help="initial plan iterations")
    ap.add_argument("--crossing-replan-iterations", type=int, default=600)
    ap.add_argument("--paper-replan-iterations", type=int, default=1000)
    a = ap.parse_args()
    cases = [
        ("crossing", ofdr.scenarios.crossing(), "gaussian", 0.3, a.crossing_replan_iterations),
        ("crossing-measured", crossing_measured(), "gaussian", 0.3, a.crossing_replan_iterations),
        ("crossing", ofdr.scenarios.crossing(), "gaussian", 1.0, a.crossing_replan_iterations),
        ("crossing-measured", crossing_measured(), "gaussian", 1.0, a.crossing_replan_iterations),
        ("paper", ofdr.scenarios.paper(), "worst-case", 0.0, a.paper_replan_iterations),
    ]
    print("| scenario | replan | episodes | collision [95 %] | worst step P(inside) [95 %] | "
          "success [95 %] | goal | time to goal s | path m | replans/ep | kept old | s/replan median / p95 |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, sc, noise, err, rit in cases:
        if a.only and name not in a.only:
            continue
        t0 = time.perf_counter()
        init = ofdr.plan(sc, iterations=a.iterations, seed=0)
        for rule in ("never", "edge"):
            res = ofdr.run(sc, episodes=a.episodes, replan=rule, replan_iterations=rit, replan_budget=None,
                           noise=noise, seed=0, obstacle_velocity_error=err, trace=None, initial=init,
                           iterations=a.iterations)
            assert res.initial is init
            print(row(f"{sc.name}" + (f", cart +{err:.0%}" if err else "") + f", {noise}", res), flush=True)
        print(f"<!-- {name}: {time.perf_counter() - t0:.0f} s; initial plan cost {init.path.cost:.2f} m, "
              f"{init.path.steps} steps -->", flush=True)


if __name__ == "__main__":
    main()
