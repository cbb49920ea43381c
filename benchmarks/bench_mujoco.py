"""The plan's promise on a physics engine: ofdr's controller flying a MuJoCo diff-drive, many times.

Run:  python benchmarks/bench_mujoco.py [--episodes 1000] [--seed 0] [--scenarios paper,unicycle]
          [--columns gaussian/force,gaussian/input,worst-case/input] [--plan-seed 0] [--iterations N]
          [--reference-samples 100000]

For each scenario it plans once (``ofdr.plan``, the scenario's defaults: 1200 iterations, ``dr``,
α = 0.05), then flies ``--episodes`` episodes of the plan's controller on the MuJoCo robot of
``examples/mujoco/diffdrive.py`` for every ``family/disturbance`` column (noise family:
``gaussian`` or ``validate``'s ``worst-case`` attack on the plan; process noise as a ``force`` on
the chassis or through the actuators, ``input``; see ``diffdrive.py``), and per family the same
episodes (same noise draws, same controller) in ofdr's own model of the robot (the model twin).
Beside them: ``ofdr validate``'s Monte Carlo of the same plan and family with as many rollouts as
episodes (the matched sample count) and with ``--reference-samples`` rollouts (the model's rates,
precisely). Per column:

* the largest per-step probability of being inside an obstacle (the plan's promise is ≤ α at
  every step) with its 95 % Wilson interval, and the step where it is; for ``worst-case``, the
  probability at the attacked step too (on the model it is the bound itself, ≈ α);
* the probability of an episode ever being inside (no promise; what a user cares about);
* the goal rate, the tracking error against the planned mean (mean and max over all steps);
* the controller's off-plan rate (its consistency monitor at a 1e-3 false-alarm rate per test);
* the model mismatch measured: the realised one-step process noise ``z⁺ − f(z, u)`` of the truth,
  its standard deviation per state component as a multiple of the model's ``sqrt(diag(G W Gᵀ))``
  (the twin is 1 by construction) and its mean, and the wheel slip (the encoders' velocity error
  of ``P``).

The numbers of one run are printed with the seeds and the command that reproduces them.

Measured (``python benchmarks/bench_mujoco.py --episodes 1000 --seed 0``, plan seed 0, MuJoCo 4.1,
the 2-core development box: 24 min; MuJoCo 0.17–0.25 s an episode):

* Gaussian noise: no episode of any column was ever inside an obstacle — MuJoCo, the model twin
  and ``validate`` alike (0 of 100 000 rollouts either): the DR plans' Cantelli margins are far
  wider than Gaussian tails need, so at any affordable count the comparison only bounds the rate
  (95 % upper limit 0.0038 at 1000 episodes, against α = 0.05).
* ``worst-case`` noise, paper: the model twin 0.050 [0.038, 0.065] at the attacked step
  (``validate`` 100 000: 0.0467, the attack's mass), MuJoCo 0.000 there and 0.003 at most: the
  attack puts its mass a hair inside an obstacle's corner, and MuJoCo's centimetre mismatch moves
  it out. This says the attack is brittle, not that the robot is safer. On the unicycle the attack
  is already defused by the nonlinear model itself (``validate`` 0.0029).
* Mismatch: with no injected noise the truth's one-step residuals are 1.4–1.8× the modelled
  standard deviation on paper (wheel slip at the plan's 11 m/s² edge starts, servo lag) and
  0.9–1.3× on the unicycle (heading 1.34×, biased −9e-4 rad a step: the servos under-turn).
  Tracking error (mean over steps): paper 2.9 cm MuJoCo against 5.2 cm on the model, unicycle 1.8
  against 2.1 cm: the servos' rejection of disturbances outweighs the unmodelled dynamics.
* Monitor: off-plan in 2–8 % of MuJoCo episodes against 4–6 % on the model (its false-alarm level
  over a flight); with a heading sensor (``--scenarios unicycle-heading``) 17–31 % against 2 %: the
  sensor sees the heading mismatch the model's W does not cover.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples" / "mujoco"))


def _list(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0, help="episodes' seed (validate's too)")
    ap.add_argument("--scenarios", type=_list, default=["paper", "unicycle"])
    ap.add_argument("--columns", type=_list, default=["gaussian/force", "gaussian/input", "worst-case/input"],
                    help="family/disturbance pairs flown in MuJoCo")
    ap.add_argument("--plan-seed", type=int, default=0)
    ap.add_argument("--iterations", type=int, default=None, help="planner iterations (default 1200)")
    ap.add_argument("--reference-samples", type=int, default=100_000,
                    help="ofdr validate rollouts for the model's precise rates (0: skip)")
    args = ap.parse_args(argv)
    try:
        import mujoco
    except ImportError:
        print("bench_mujoco.py: error: MuJoCo is not installed: pip install 'ofdr[mujoco]'", file=sys.stderr)
        return 2
    import diffdrive as dd

    import ofdr
    from ofdr.controller import Controller

    columns: dict[str, list[str]] = {}
    for c in args.columns:
        fam, _, dist = c.partition("/")
        if fam not in ("gaussian", "worst-case") or dist not in dd.DISTURBANCES:
            ap.error(f"--columns: {c!r} is not family/disturbance (gaussian or worst-case / "
                     f"{', '.join(dd.DISTURBANCES)})")
        columns.setdefault(fam, []).append(dist)
    print(f"# bench_mujoco: {args.episodes} episodes per column, episode seed {args.seed}, plan seed "
          f"{args.plan_seed}, MuJoCo {mujoco.__version__}, ofdr {ofdr.__version__}")
    for name in args.scenarios:
        opts: dict[str, Any] = {"seed": args.plan_seed}
        if args.iterations is not None:
            opts["iterations"] = args.iterations
        t0 = time.perf_counter()
        res = ofdr.plan(dd.scenario(name), **opts)
        if res.path is None:
            print(f"\n## {name}: the plan reached no goal ({res.message}); skipped")
            continue
        ctrl = Controller.from_plan(res)
        plan = ctrl.plan
        world = dd.build_world(plan)
        print(f"\n## {name}: {plan.mode}, alpha {plan.alpha:g}, {res.stats['iterations']} iterations "
              f"({time.perf_counter() - t0:.1f} s), {plan.steps} steps of {plan.dt:g} s, cost "
              f"{plan.cost:.2f} m, max planned step risk {plan.risk.max():.4f}; robot {world.kind}, "
              f"physics {world.hw.physics_dt * 1e3:g} ms, low-level loop {world.hw.servo_dt * 1e3:g} ms")
        for fam, dists in columns.items():
            family = dd.WorstCaseNoise(plan) if fam == "worst-case" else None
            attacked = family.step if family is not None else None
            if family is not None:
                print(f"worst-case: {family.name} attack on step {attacked} (the model puts "
                      f"{family.attack.mass:.4f} inside there)")
            cols: dict[str, dict[str, str]] = {}
            for dist in dists:
                t1 = time.perf_counter()
                eps = dd.fly(world, ctrl, args.seed, args.episodes, disturbance=dist, family=family)
                per = (time.perf_counter() - t1) / args.episodes
                cols[f"MuJoCo {dist}"] = _episode_column(plan, eps, dd, per, attacked)
                _progress(name, f"{fam} MuJoCo {dist}", per, args.episodes)
            t1 = time.perf_counter()
            twin = [dd.fly_model_episode(plan, ctrl, args.seed, i, family=family)
                    for i in range(args.episodes)]
            per = (time.perf_counter() - t1) / args.episodes
            cols["model twin"] = _episode_column(plan, twin, dd, per, attacked)
            _progress(name, f"{fam} model twin", per, args.episodes)
            cols[f"validate {args.episodes}"] = _validate_column(plan, fam, args.episodes, args.seed,
                                                                 attacked)
            if args.reference_samples:
                cols[f"validate {args.reference_samples}"] = _validate_column(
                    plan, fam, args.reference_samples, args.seed, attacked)
            print(f"\n{name}, {fam} noise:")
            _print_table(cols)
    cmd = ["python", "benchmarks/bench_mujoco.py", *(sys.argv[1:] if argv is None else argv)]
    print(f"\nreproduce: {shlex.join(cmd)}")
    return 0


def _progress(name: str, what: str, per: float, n: int) -> None:
    print(f"# {name}: {what}: {n} episodes, {per:.3f} s each", file=sys.stderr, flush=True)


def _rate(k: int, n: int) -> str:
    from ofdr.run.episode import wilson

    lo, hi = wilson(k, n)
    return f"{k / n:.4f} [{lo:.4f}, {hi:.4f}]"


def _episode_column(plan: Any, eps: list[Any], dd: Any, per_episode_s: float,
                    attacked: int | None) -> dict[str, str]:
    """The figures of a batch of episodes (MuJoCo or the model twin)."""
    n = len(eps)
    s = dd.summarise(plan, eps)
    k_worst = int(round(s.worst_inside * n))
    hits = int(round(s.collision_rate * n))
    at = {} if attacked is None else {
        "P(inside) at the attacked step": _rate(int(sum(e.inside[attacked] for e in eps)), n)}
    resid = dd.process_residuals(plan, eps)
    sm = plan.model
    model_sd = np.sqrt(np.diag(sm.G @ sm.W @ sm.G.T))
    ratio = resid.std(axis=0) / np.where(model_sd > 0, model_sd, np.nan)
    odo = np.concatenate([e.odometry_error[1:] for e in eps])
    return {
        "max_t P(inside) [95% Wilson]": _rate(k_worst, n) + (f" @{s.worst_step}" if k_worst else ""),
        **at,
        "P(ever inside) [95% Wilson]": _rate(hits, n),
        "goal reached": f"{s.goal_rate:.3f}",
        "tracking error mean / max (m)": f"{s.tracking_mean:.4f} / {s.tracking_max:.3f}",
        "off-plan episodes": f"{s.off_plan_rate:.3f}",
        "process noise sd / model's": " ".join(f"{r:.2f}" for r in ratio),
        "process noise mean (model units)": " ".join(f"{m:+.1e}" for m in resid.mean(axis=0)),
        "wheel slip: encoder error of P (m/s) mean / max": (f"{odo.mean():.4f} / {odo.max():.3f}"
                                                           if odo.any() else "-"),
        "wheel speed clips": f"{s.clipped}",
        "s per episode": f"{per_episode_s:.3f}",
    }


def _validate_column(plan: Any, family: str, samples: int, seed: int, attacked: int | None) -> dict[str, str]:
    """``ofdr validate``'s Monte Carlo of the plan for one family (its rollouts, its seed)."""
    from ofdr.montecarlo.noise import parse_family
    from ofdr.montecarlo.validate import validate

    fam = parse_family(family if family != "worst-case" or plan.risk_bound != "union" else "worst-case:union")
    t0 = time.perf_counter()
    rep = validate(plan, [fam], samples=samples, seed=seed, keep=0, quiet=True)
    f = rep.families[fam.label]
    t = int(np.argmax(f.step_total))
    k = int(round(f.step_total[t] * samples))
    hits = int(round(f.path_collision * samples))
    per = (time.perf_counter() - t0) / samples
    out = {"max_t P(inside) [95% Wilson]": _rate(k, samples) + (f" @{t}" if k else "")}
    if attacked is not None:
        out["P(inside) at the attacked step"] = _rate(int(round(f.step_total[attacked] * samples)), samples)
    out["P(ever inside) [95% Wilson]"] = _rate(hits, samples)
    out["s per episode"] = f"{per:.1e}"
    return out


def _print_table(cols: dict[str, dict[str, str]]) -> None:
    rows: list[str] = []
    for c in cols.values():
        rows += [r for r in c if r not in rows]
    heads = list(cols)
    w0 = max(len(r) for r in rows)
    widths = [max(len(h), *(len(c.get(r, "-")) for r in rows)) for h, c in cols.items()]
    print("| " + " | ".join([" " * w0] + [h.ljust(w) for h, w in zip(heads, widths, strict=True)]) + " |")
    print("| " + " | ".join(["-" * w0] + ["-" * w for w in widths]) + " |")
    for r in rows:
        vals = [cols[h].get(r, "-").ljust(w) for h, w in zip(heads, widths, strict=True)]
        print("| " + " | ".join([r.ljust(w0)] + vals) + " |")


if __name__ == "__main__":
    sys.exit(main())
