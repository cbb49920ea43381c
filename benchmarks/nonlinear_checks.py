"""The README's other figures for nonlinear robots, each from one command.

Run:  python benchmarks/nonlinear_checks.py                 # rows, limit share, covariance, seeds, no-numba
      python benchmarks/nonlinear_checks.py --compile       # also the first-use compile time (~70 s)
      python benchmarks/nonlinear_checks.py --flytrap       # also flytrap, 30 vs 15 steps per edge (~4 min)
      python benchmarks/nonlinear_checks.py --flytrap-moments   # only flytrap's heading weight (~8 min)
      python benchmarks/nonlinear_checks.py --attack        # only the worst-case law, independently (~3 min)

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
* ``--flytrap-moments``: ``flytrap`` planned (3000 iterations, seeds 0-4) with the LQR's heading
  weight 0 (the scenario before issue 20; the golden cases' version) and 1 (the built-in), each
  path flown 4000 times by a simulator written here in numpy from the unicycle's equations (not
  ofdr's flight code: truth, EKF with Jacobians at the estimate, saturated policy): the largest
  planned heading standard deviation, the mean error in planned standard deviations, the ratio of
  the flown to the planned position covariance's trace (median, max, share of steps above 1) and
  the share of flights ending more than 0.3 m from the planned mean; and ``ofdr validate``'s own
  ``moment_err`` (Gaussian, 4000 rollouts).
* ``--attack``: ``unicycle`` and ``flytrap`` (3000 iterations, seed 0): the ``worst-case`` family's
  noise (20 000 rollouts), as built on the linearisation and as searched on the nonlinear loop
  (``tune_for_truth``), flown by the same simulator: P(in an obstacle) at the attacked step (point in
  polygon from the scenario's vertices) beside ``ofdr validate``'s flight of the same noise and the
  union bound.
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


def _fly_unicycle(result: dict, R: int, seed: int, noise: tuple | None = None) -> dict:
    """Fly a unicycle plan's exported policy (``result.json`` as a dict) ``R`` times, in numpy from
    the model's equations: ``x⁺ = x + dt (v cos θ, v sin θ, ω) + w``, ``y = C x + v`` (the plan's
    linear sensors: the position, or the full state), the EKF with Jacobians at the estimate,
    ``u = sat(ū + K (x̂ − x̄))`` with the heading difference wrapped. ``noise`` = ``(x0 (R, 3),
    w (N, R, 3), v (N, R, p))`` flies given noise instead of drawing Gaussian noise. Returns the
    moment figures over the plan's steps and the positions, shape (N + 1, R, 2)."""
    m, pol, path = result["model"], result["policy"], result["path"]
    dt = m["dt"]
    sensor = m["robot"]["sensor"]
    if sensor["landmarks"]:
        raise SystemExit("this simulator flies linear sensors only (position, heading)")
    C = np.array(m["C"], dtype=float)
    v_max, w_max = m["robot"]["robot"]["v_max"], m["robot"]["robot"]["omega_max"]
    W, V = np.array(m["W"]), np.array(m["V"])
    K, ubar, zbar = np.array(pol["K"]), np.array(pol["u_nominal"]), np.array(pol["z_nominal"])
    mean, cov = np.array(path["mean"]), np.array(path["cov"])
    rng = np.random.default_rng(seed)
    wrap = lambda a: (a + np.pi) % (2 * np.pi) - np.pi  # noqa: E731
    heading_seen = bool(sensor["heading"])
    if noise is None:
        x = rng.multivariate_normal(m["root_mean"], m["root_cov"], R)
    else:
        x = noise[0].copy()
    xh = np.repeat(np.array(m["root_mean"], dtype=float)[None], R, 0)
    P = np.repeat(np.array(m["root_cov"], dtype=float)[None], R, 0)
    err, ratio, xy = [], [], [x[:, :2].copy()]
    for t in range(len(ubar)):
        d = xh - zbar[t]
        d[:, 2] = wrap(d[:, 2])
        u = np.clip(ubar[t] + d @ K[t].T, [-v_max, -w_max], [v_max, w_max])

        def f(s, u=u):
            v, w = dt * u[:, 0], dt * u[:, 1]
            return np.stack([s[:, 0] + v * np.cos(s[:, 2]), s[:, 1] + v * np.sin(s[:, 2]), s[:, 2] + w], 1)

        A = np.repeat(np.eye(3)[None], R, 0)
        A[:, 0, 2] = -dt * u[:, 0] * np.sin(xh[:, 2])
        A[:, 1, 2] = dt * u[:, 0] * np.cos(xh[:, 2])
        if noise is None:
            x = f(x) + rng.multivariate_normal(np.zeros(3), W, R)
            y = x @ C.T + rng.multivariate_normal(np.zeros(len(V)), V, R)
        else:
            x = f(x) + noise[1][t]
            y = x @ C.T + noise[2][t]
        xy.append(x[:, :2].copy())
        xp, Pp = f(xh), A @ P @ A.transpose(0, 2, 1) + W
        G = Pp @ C.T @ np.linalg.inv(C @ Pp @ C.T + V)
        nu = y - xp @ C.T
        if heading_seen:
            nu[:, -1] = wrap(nu[:, -1])
        xh, P = xp + np.einsum("rij,rj->ri", G, nu), (np.eye(3) - G @ C) @ Pp
        dev = x - mean[t + 1]
        dev[:, 2] = wrap(dev[:, 2])
        err.append(np.linalg.norm(dev[:, :2].mean(0)) / np.sqrt(np.trace(cov[t + 1][:2, :2])))
        ratio.append(np.trace(np.cov(dev[:, :2].T)) / np.trace(cov[t + 1][:2, :2]))
    ratio_a = np.array(ratio)
    lost = float(np.mean(np.linalg.norm(x[:, :2] - mean[-1, :2], axis=1) > 0.3))
    return {"heading_sd": float(np.sqrt(cov[1:, 2, 2]).max()), "mean_err": max(err),
            "ratio_median": float(np.median(ratio_a)), "ratio_max": float(ratio_a.max()),
            "above": float(np.mean(ratio_a > 1.0)), "lost": lost, "xy": np.array(xy)}


def _inside_polygons(result: dict, xy: np.ndarray) -> np.ndarray:
    """Which positions ``xy`` (R, 2) lie in a scenario obstacle (closed convex polygons, from their
    vertices in ``result.json``; not ofdr's face rows), shape (R,)."""
    inside = np.zeros(len(xy), bool)
    for ob in result["scenario"]["obstacles"]:
        v = np.array(ob["vertices"], dtype=float)
        e = np.roll(v, -1, axis=0) - v
        dx, dy = xy[:, 0][:, None] - v[:, 0][None], xy[:, 1][:, None] - v[:, 1][None]
        cross = e[:, 0][None] * dy - e[:, 1][None] * dx  # (R, edges): left of every edge if CCW
        sign = 1.0 if (v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1]).sum() > 0 else -1.0
        inside |= np.all(sign * cross >= 0, axis=1)
    return inside


def attack() -> None:
    """The worst-case family's searched law flown by this file's simulator: the same noise as
    ``ofdr validate`` flies, through an independent implementation of the truth."""
    import json

    from ofdr.montecarlo.attack import build_union_attack
    from ofdr.montecarlo.validate import wilson_interval

    R = 20000
    fam = parse_families("worst-case")[0]
    print(f"worst-case family, {R} rollouts, 3000 iterations, seed 0: scenario, attacked step, the "
          "union bound there, P(in an obstacle) there by this simulator [95 %] and by ofdr validate's "
          "flight (the same noise), for the law built on the linearisation and the searched one")
    for name in ("unicycle", "flytrap"):
        r = ofdr.plan(name, iterations=3000, seed=0)
        doc = json.loads(json.dumps(r.to_dict()))
        loop = ClosedLoop(load_plan(r))
        d = loop.dynamics
        init, ws, vs = loop.slices()
        t0 = time.perf_counter()
        searched = loop.union_attack(0)
        print(f"  {name}: the search took {time.perf_counter() - t0:.1f} s")
        for label, law in (("linearised", build_union_attack(loop)), ("searched", searched)):
            eta = loop.draw(fam, np.random.default_rng(7), R, law)
            x0 = (loop.plan.root_mean[:, None] + loop.F0 @ eta[init]).T
            w = np.stack([(d.GFw @ eta[ws[t]]).T for t in range(loop.N)])
            v = np.stack([(d.HFv @ eta[vs[t]]).T for t in range(loop.N)])
            fig = _fly_unicycle(doc, R, 0, noise=(x0, w, v))
            k = int(_inside_polygons(doc, fig["xy"][law.step]).sum())
            lo, hi = wilson_interval(np.array([k]), R)
            theirs = int(loop.simulate(eta)["any_counts"][law.step])
            print(f"  {name:9s} {label:10s} step {law.step:3d}  bound {law.value:.4f}  here "
                  f"{k / R:.4f} [{lo[0]:.4f}, {hi[0]:.4f}]  ofdr {theirs / R:.4f}")


def flytrap_moments() -> None:
    import json

    base = ofdr.scenarios.get("flytrap")
    c = base.controller
    print("flytrap (3000 iterations): heading weight, seed, path m, max planned heading sd (rad), "
          "mean error (sd), flown/planned position trace median / max / share > 1, flights > 0.3 m "
          "off at the end, validate moment_err (mean / cov)")
    for weight in (0.0, 1.0):
        Q = c.Q.copy()
        Q[2, 2] = weight
        sc = base.replace(controller=LQRWeights(c.horizon, Q, c.R, 4.0 * Q))
        for seed in range(5):
            r = ofdr.plan(sc, seed=seed)
            if r.path is None:
                print(f"  {weight:.0f}  {seed}  no path")
                continue
            doc = json.loads(json.dumps(r.to_dict()))  # result.json as a reader gets it
            fig = _fly_unicycle(doc, 4000, seed)
            rep = validate(load_plan(r), parse_families("gaussian"), samples=4000, seed=seed, quiet=True)
            fam = rep.families["gaussian"]
            print(f"  {weight:.0f}  {seed}  {r.path.cost:5.2f}  {fig['heading_sd']:.3f}  "
                  f"{fig['mean_err']:.2f}  {fig['ratio_median']:.2f} / {fig['ratio_max']:.1f} / "
                  f"{fig['above']:.0%}  {fig['lost']:.1%}  {fam.mean_error.max():.2f} / "
                  f"{fam.cov_error.max():.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--compile", action="store_true", help="also time the first-use compilation")
    ap.add_argument("--flytrap", action="store_true", help="also flytrap with 30 vs 15 steps per edge")
    ap.add_argument("--flytrap-moments", action="store_true",
                    help="only flytrap's heading weight 0 vs 1: planned against flown moments")
    ap.add_argument("--attack", action="store_true",
                    help="only the worst-case family's law flown by this file's own simulator")
    args = ap.parse_args()
    if args.attack:
        attack()
        return
    if args.flytrap_moments:
        flytrap_moments()
        return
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
