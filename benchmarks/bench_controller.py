"""Time per call of ``ofdr.Controller.step`` (measurement in, input out), per robot and filter.

Run:  python benchmarks/bench_controller.py [--repeats 7] [--iterations 2000] [--seed 0]

For each case a plan is made once (``ofdr.plan(scenario, iterations=..., seed=...)``), its flight
is simulated once to get realistic measurements (the planning model's truth, Gaussian noise), and
then the controller is reset and stepped through the whole plan ``--repeats`` times; printed: the
median (min..max over repeats) of the time per ``step`` call, in µs, with the consistency monitor
on (it always is). Cases: the paper's double integrator on its plan's gains (every measurement
arrives), the same with one dropout at step 1 (the Kalman filter then runs online), the unicycle
with its EKF and with its UKF. Targets (issue 24): ≤ 20 µs for the paper's robot, ≤ 60 µs for the
unicycle EKF. Run ``ofdr compile`` first (the nonlinear filter's kernels come from numba's cache).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

import ofdr
from ofdr.controller import Controller
from ofdr.montecarlo.flight import LinearDynamics, NonlinearDynamics


def measurements(ctrl: Controller, rng: np.random.Generator) -> list[np.ndarray]:
    """A flight of the plan through the planning model with Gaussian noise: ``y_1 … y_N``."""
    m = ctrl.model
    dyn = LinearDynamics(m) if m.robot is None else NonlinearDynamics(m)
    z = (ctrl.root_mean + np.linalg.cholesky(ctrl.root_cov + 1e-12 * np.eye(ctrl.nz))
         @ rng.standard_normal(ctrl.nz))[:, None]
    ctrl.reset()
    u = ctrl.step(None)
    ys = []
    for t in range(ctrl.steps):
        z = dyn.true_step(z, u[:, None], rng.standard_normal((dyn.q, 1)))
        y = dyn.measure(z, rng.standard_normal((dyn.r, 1)))[:, 0]
        ys.append(y)
        if t < ctrl.steps - 1:
            u = ctrl.step(y)
    return ys


def time_per_step(ctrl: Controller, ys: list[np.ndarray], drop_first: bool, repeats: int) -> list[float]:
    """µs per ``step`` call over a whole flight, ``repeats`` times."""
    out = []
    for _ in range(repeats):
        ctrl.reset()
        ctrl.step(None)
        n = ctrl.steps - 1
        t0 = time.perf_counter()
        for t in range(n):
            ctrl.step(None if drop_first and t == 0 else ys[t])
        out.append((time.perf_counter() - t0) / n * 1e6)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--iterations", type=int, default=2000, help="planner iterations per plan")
    ap.add_argument("--seed", type=int, default=0, help="planner seed (the measurements use seed + 1)")
    a = ap.parse_args()
    cases = [("paper", "ekf", False, "paper (plan's gains)"),
             ("paper", "ekf", True, "paper (online KF after a dropout)"),
             ("unicycle", "ekf", False, "unicycle EKF"), ("unicycle", "ukf", False, "unicycle UKF")]
    print(f"ofdr.Controller.step, µs per call: median (min..max) of {a.repeats} flights; "
          f"plans: --iterations {a.iterations} --seed {a.seed}")
    plans: dict[tuple[str, str], Controller] = {}
    for scen, est, drop, label in cases:
        key = (scen, est)
        if key not in plans:
            res = ofdr.plan(scen, iterations=a.iterations, seed=a.seed, estimator=est)
            if res.path is None:
                print(f"{label:36s} no path at --iterations {a.iterations} --seed {a.seed}")
                continue
            plans[key] = Controller.from_plan(res)
        ctrl = plans[key]
        ys = measurements(ctrl, np.random.default_rng(a.seed + 1))
        time_per_step(ctrl, ys, drop, 1)  # warm-up (first calls load the kernels)
        ts = time_per_step(ctrl, ys, drop, a.repeats)
        print(f"{label:36s} {statistics.median(ts):7.1f} ({min(ts):.1f}..{max(ts):.1f})  "
              f"N = {ctrl.steps} steps, nz = {ctrl.nz}, p = {ctrl.p}")


if __name__ == "__main__":
    main()
