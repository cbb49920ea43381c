"""The README's other figures for nonlinear robots, each from one command.

Run:  python benchmarks/nonlinear_checks.py                 # rows, limit share, covariance, seeds, no-numba
      python benchmarks/nonlinear_checks.py --compile       # also the first-use compile time (~70 s)
      python benchmarks/nonlinear_checks.py --flytrap       # also flytrap, 30 vs 15 steps per edge (~4 min)

Printed:

* **rows**: belief-store rows kept after a 3000-iteration ``unicycle`` plan (seed 0), those the
  tree's nodes use, and the rows propagated in all;
* **limit share**: ``unicycle`` (900 iterations, seed 1) planned with the nominal allowed 100 % and
  60 % (the default) of the input limits: the share of nominal inputs on a limit and the largest
  covariance error of 3000 Gaussian Monte Carlo rollouts (relative to the planned covariance);
* **covariance**: for ``unicycle`` and ``car`` (3000 iterations, seed 0) the ratio of the true
  position covariance's trace (4000 Gaussian rollouts) to the planned one over the steps: median,
  range and the share of steps where the truth is wider;
* **seeds**: ``unicycle``'s best path length for seeds 0-3 at 3000 iterations and seed 1 at 300;
* **no numba**: ``unicycle`` iterations per second with ``OFDR_DISABLE_NUMBA=1`` (200 iterations);
* ``--compile``: seconds of the first plan of a ``unicycle`` in a fresh process with an empty numba
  cache (the kernels compile);
* ``--flytrap``: whether ``flytrap`` finds a path with 30 steps per edge (the authors') in 6000
  iterations and with 15 (ours) in 3000, seed 0.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

import ofdr
from ofdr.api import resolve_options
from ofdr.belief import nonlinear as nl
from ofdr.montecarlo.noise import parse_families
from ofdr.montecarlo.validate import ClosedLoop, validate
from ofdr.planning.planner import Planner
from ofdr.problem.scenario import LQRWeights
from ofdr.results.schema import load_plan


def rows() -> None:
    s = ofdr.scenarios.get("unicycle")
    pl = Planner(s, resolve_options(s, iterations=3000, seed=0))
    pl.run()
    live = np.unique(pl.tree.keys[: pl.tree.n]).size
    print(f"rows: kept {pl.propagator.store.size}, in use by the nodes {live}, propagated "
          f"{pl.stats.edges_propagated * pl.T} ({pl.tree.n} nodes)")


def limit_share() -> None:
    s = ofdr.scenarios.get("unicycle")
    old = nl.NOMINAL_LIMIT_SHARE
    try:
        for share in (1.0, 0.6):
            nl.NOMINAL_LIMIT_SHARE = share
            res = ofdr.plan(s, iterations=900, seed=1)
            assert res.path is not None and res.path.u_nominal is not None
            on = np.mean(np.isclose(np.abs(res.path.u_nominal), share * s.robot.input_high))
            rep = validate(load_plan(res), parse_families("gaussian"), samples=3000, seed=0)
            fr = rep.families["gaussian"]
            print(f"limit share {share:.1f}: nominal inputs on a limit {on:.2f}, max covariance error "
                  f"{fr.cov_error.max():.3f}, max mean error {fr.mean_error.max():.3f} (sd units)")
    finally:
        nl.NOMINAL_LIMIT_SHARE = old


def covariance() -> None:
    for name in ("unicycle", "car"):
        res = ofdr.plan(name, iterations=3000, seed=0)
        plan = load_plan(res)
        loop = ClosedLoop(plan)
        R = 4000
        out = loop.simulate(loop.draw(parse_families("gaussian")[0], np.random.default_rng(0), R, None))
        md = out["dev_sum"] / R
        emp = out["dev_outer"] / R - np.einsum("ti,tj->tij", md, md)
        ratio = (np.trace(emp[1:, :2, :2], axis1=1, axis2=2)
                 / np.trace(plan.cov[1:, :2, :2], axis1=1, axis2=2))
        print(f"covariance {name}: true/planned position trace median {np.median(ratio):.3f}, "
              f"range {ratio.min():.3f}-{ratio.max():.3f}, truth wider on {np.mean(ratio > 1):.0%} of steps")


def seeds() -> None:
    runs = [(s, 3000) for s in range(4)] + [(1, 300)]
    out = []
    for seed, it in runs:
        r = ofdr.plan("unicycle", iterations=it, seed=seed)
        out.append(f"seed {seed} @ {it}: {'-' if r.path is None else f'{r.path.cost:.2f} m'}")
    print("seeds unicycle: " + "; ".join(out))


def no_numba() -> None:
    code = ("import ofdr; r = ofdr.plan('unicycle', iterations=200, seed=1); "
            "print(f'{200 / r.planning_s:.1f}')")
    rate = subprocess.run([sys.executable, "-c", code], env={**os.environ, "OFDR_DISABLE_NUMBA": "1"},
                          check=True, capture_output=True, text=True).stdout.strip()
    print(f"no numba: unicycle {rate} it/s")


def compile_time() -> None:
    code = "import ofdr; ofdr.plan('unicycle', iterations=30)"
    with tempfile.TemporaryDirectory() as cache:
        t = time.perf_counter()
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        subprocess.run([sys.executable, "-W", "ignore", "-c", code], env=env, check=True, capture_output=True)
        print(f"compile: first unicycle plan with an empty numba cache {time.perf_counter() - t:.0f} s")


def flytrap() -> None:
    base = ofdr.scenarios.get("flytrap")
    c = base.controller
    for T, it in ((30, 6000), (15, 3000)):
        sc = base.replace(controller=LQRWeights(T, c.Q, c.R, c.QT))
        r = ofdr.plan(sc, iterations=it, seed=0)
        print(f"flytrap {T} steps per edge, {it} iterations: "
              f"{'path ' + format(r.path.cost, '.2f') + ' m' if r.path is not None else 'no path'}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--compile", action="store_true", help="also time the first-use compilation")
    ap.add_argument("--flytrap", action="store_true", help="also flytrap with 30 vs 15 steps per edge")
    args = ap.parse_args()
    ofdr.plan("unicycle", iterations=20)  # load the kernels
    rows()
    limit_share()
    covariance()
    seeds()
    no_numba()
    if args.compile:
        compile_time()
    if args.flytrap:
        flytrap()


if __name__ == "__main__":
    main()
