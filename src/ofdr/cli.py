"""Command-line interface: ``ofdr plan``, ``ofdr compare``, ``ofdr scenarios``."""

from __future__ import annotations

import argparse
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ofdr import __version__
from ofdr.errors import OfdrError

OPTION_FLAGS: list[tuple[str, dict[str, Any]]] = [
    ("--alpha", dict(type=float, help="total risk per step, in (0, 0.5] (default 0.05)")),
    ("--risk-allocation", dict(choices=["optimal", "uniform", "per-obstacle"],
                               help="split of alpha over obstacles (default optimal)")),
    ("--risk-bound", dict(choices=["face", "polytope"],
                          help="obstacle bound: best face (paper) or exact DR polytope (default face)")),
    ("--iterations", dict(type=int, help="iterations to run (default 1200)")),
    ("--time-budget", dict(type=float, help="stop after this many seconds of planning")),
    ("--seed", dict(type=int, help="random seed (default 0)")),
    ("--goal-bias", dict(type=float, help="probability of sampling the goal (default 0.05)")),
    ("--max-step", dict(type=float, help="truncate samples to this distance in m (default 0.2)")),
    ("--no-max-step", dict(action="store_true", help="do not truncate samples")),
    ("--metric", dict(choices=["lqr", "euclidean"], help="nearest/near metric (default lqr)")),
    ("--near", dict(choices=["radius", "knearest"], help="near-set rule (default radius)")),
    ("--gamma", dict(type=float, help="RRT* radius constant, metric units (default 20)")),
    ("--mu-max", dict(type=float, help="cap on the near radius, metric units (default none)")),
    ("--edge-cost", dict(choices=["length", "lqg"], help="edge cost (default length)")),
    ("--no-rewire", dict(action="store_true", help="skip the RRT* rewiring step")),
]


def _option_values(args: argparse.Namespace) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for flag, _ in OPTION_FLAGS:
        name = flag[2:].replace("-", "_")
        if name in ("no_max_step", "no_rewire"):
            continue
        v = getattr(args, name)
        if v is not None:
            out[name] = v
    if args.no_max_step:
        out["max_step"] = None
    if args.no_rewire:
        out["rewire"] = False
    return out


class _Stopper:
    """Turns Ctrl-C into a stop request the planner sees between iterations."""

    def __init__(self) -> None:
        self.stop = False
        self._old = None

    def __enter__(self) -> _Stopper:
        def handler(signum: int, frame: object) -> None:
            if self.stop:  # second Ctrl-C: give up at once
                raise KeyboardInterrupt
            self.stop = True
            print("\nofdr: stopping after this iteration (Ctrl-C again to abort)", file=sys.stderr)

        self._old = signal.signal(signal.SIGINT, handler)
        return self

    def __exit__(self, *exc: object) -> None:
        signal.signal(signal.SIGINT, self._old)


def _run_plan(scenario: Any, opts: dict[str, Any], quiet: bool, label: str = "") -> Any:
    from tqdm import tqdm

    from ofdr.api import resolve_options
    from ofdr.planning.planner import Planner
    from ofdr.results.result import build_result

    options = resolve_options(scenario, **opts)
    planner = Planner(scenario, options)
    show = not quiet and sys.stderr.isatty()
    with _Stopper() as stopper, tqdm(
        total=options.iterations, disable=not show, desc=label or options.mode,
        unit="it", leave=False, file=sys.stderr,
    ) as bar:
        def callback(it: int, pl: Planner) -> bool:
            bar.update(1)
            return stopper.stop

        planner.run(callback)
    return build_result(planner)


def _summary_row(label: str, res: Any) -> dict[str, Any]:
    p = res.path
    return {
        "planner": label,
        "nodes": res.n_nodes,
        "goal_reached": res.goal_reached,
        "path_cost": None if p is None else round(p.cost, 4),
        "min_clearance_m": None if p is None else round(p.min_clearance, 4),
        "max_step_risk": None if p is None else round(float(p.risk.max()), 5),
        "planning_s": round(res.planning_s, 3),
    }


def _print_table(rows: list[dict[str, Any]]) -> None:
    cols = list(rows[0])
    cells = [[("-" if r[c] is None else str(r[c])) for c in cols] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(cols)]
    print("  ".join(c.ljust(w) for c, w in zip(cols, widths, strict=True)))
    for row in cells:
        print("  ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)))


def cmd_plan(args: argparse.Namespace) -> int:
    from ofdr.problem.builtin import get

    scenario = get(args.scenario)
    opts = _option_values(args)
    if args.mode is not None:
        opts["mode"] = args.mode
    res = _run_plan(scenario, opts, args.quiet)
    _print_table([_summary_row(res.options.mode, res)])
    if res.interrupted:
        print("ofdr: interrupted; writing what was found", file=sys.stderr)
    if not res.goal_reached:
        print(f"ofdr: no path to the goal: {res.message}", file=sys.stderr)
    if args.out:
        from ofdr.results.files import write_result

        for p in write_result(res, Path(args.out), figure=not args.no_figure):
            print(f"wrote {p}")
    return 0


def _parse_modes(text: str) -> list[tuple[str, dict[str, Any]]]:
    out = []
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        mode, _, alloc = item.partition("/")
        extra: dict[str, Any] = {"mode": mode}
        if alloc:
            extra["risk_allocation"] = alloc
        out.append((item, extra))
    if not out:
        raise OfdrError("--modes: give at least one of det, cc, dr (e.g. det,cc,dr)")
    return out


def cmd_compare(args: argparse.Namespace) -> int:
    from ofdr.problem.builtin import get
    from ofdr.results.files import write_json, write_result

    scenario = get(args.scenario)
    base = _option_values(args)
    results = []
    for label, extra in _parse_modes(args.modes):
        opts = dict(base)
        opts.update(extra)
        res = _run_plan(scenario, opts, args.quiet, label)
        results.append((label, res))
        if res.interrupted:
            break
    rows = [_summary_row(label, res) for label, res in results]
    _print_table(rows)
    for label, res in results:
        if not res.goal_reached:
            print(f"ofdr: {label}: no path to the goal: {res.message}", file=sys.stderr)
    out = Path(args.out) if args.out else None
    vrows: list[dict[str, Any]] = []
    if args.validate:
        for label, res in results:
            if res.goal_reached:
                vrows.extend(_validate_rows(label, _validate_one(res, args, label)))
        print()
        if vrows:
            _print_table(vrows)
        else:
            print("ofdr: no planner reached the goal; nothing to validate", file=sys.stderr)
    if out is not None:
        for label, res in results:
            write_result(res, out / label.replace("/", "_"), figure=False)
        write_json(out / "compare.json", {
            "ofdr_version": __version__, "scenario": scenario.name,
            "seed": results[0][1].options.seed, "rows": rows,
            "validation": vrows or None,
            "validation_samples": args.samples if args.validate else None,
        })
    if not args.no_figure:
        from ofdr.plotting import save_compare_figure

        fig = (out / "compare.png") if out is not None else Path(args.figure)
        save_compare_figure(results, fig)
        print(f"wrote {fig}")
    return 0


DEFAULT_FAMILIES = "gaussian,uniform,laplace,student-t,sparse,worst-case"


def _validate_rows(label: str, report: Any) -> list[dict[str, Any]]:
    rows = []
    alpha = report.plan.alpha
    for name, fr in report.families.items():
        t = int(np.argmax(fr.step_total))
        rows.append({
            "planner": label,
            "noise": name,
            "worst_step_violation": f"{fr.step_total[t]:.4f} [{fr.step_total_ci[0][t]:.4f}, "
                                    f"{fr.step_total_ci[1][t]:.4f}]",
            "alpha": alpha,
            "exceeds_alpha": bool(fr.step_total_ci[0][t] > alpha),
            "worst_ratio": round(fr.worst_ratio, 3),
            "path_collision": round(fr.path_collision, 4),
            "moment_err": f"{fr.mean_error.max():.3f}/{fr.cov_error.max():.3f}",
        })
    return rows


def _validate_one(source: Any, args: argparse.Namespace, label: str) -> Any:
    from ofdr.montecarlo.noise import parse_families
    from ofdr.montecarlo.validate import validate
    from ofdr.results.schema import load_plan

    families = parse_families(args.noise)
    if args.samples < 1:
        raise OfdrError(f"--samples: must be >= 1, got {args.samples}")
    plan = load_plan(source)
    return validate(plan, families, samples=args.samples, seed=args.validate_seed)


def cmd_validate(args: argparse.Namespace) -> int:
    from ofdr.results.files import write_json

    report = _validate_one(args.result, args, "plan")
    rows = _validate_rows(report.plan.mode, report)
    _print_table(rows)
    print(f"{report.samples} rollouts per family, {report.rollout_steps_per_s / 1e6:.1f} M "
          f"rollout-steps/s")
    if args.out:
        out = Path(args.out)
        write_json(out / "validate.json", report.to_dict())
        print(f"wrote {out / 'validate.json'}")
        if not args.no_figure:
            from ofdr.plotting import save_validate_figure

            save_validate_figure(report, out / "validate.png")
            print(f"wrote {out / 'validate.png'}")
    return 0


def cmd_scenarios(args: argparse.Namespace) -> int:
    from ofdr.problem.builtin import BUILTIN, get

    if args.dump:
        from ofdr.problem.files import dump_scenario_toml

        sys.stdout.write(dump_scenario_toml(get(args.dump)))
        return 0
    for name, make in BUILTIN.items():
        print(f"{name:12s} {make().description}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="ofdr",
        description="OFDR-RRT*: risk-bounded motion planning with output feedback and "
        "distributionally robust chance constraints.",
    )
    ap.add_argument("--version", action="version", version=f"ofdr {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)

    def validation_flags(p: argparse.ArgumentParser, seed_flag: str = "--validate-seed") -> None:
        p.add_argument("--samples", type=int, default=10000,
                       help="rollouts per noise family (default 10000)")
        p.add_argument("--noise", default=DEFAULT_FAMILIES,
                       help="comma-separated families: gaussian, uniform, laplace, student-t[:nu], "
                       f"sparse[:p], worst-case (default {DEFAULT_FAMILIES})")
        p.add_argument(seed_flag, dest="validate_seed", type=int, default=0,
                       help="seed of the Monte Carlo draws (default 0)")

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--scenario", default="paper",
                       help="built-in name (see `ofdr scenarios`) or TOML file (default paper)")
        for flag, kw in OPTION_FLAGS:
            p.add_argument(flag, **kw)
        p.add_argument("--quiet", action="store_true", help="no progress bar")
        p.add_argument("--no-figure", action="store_true", help="do not draw figures")

    p = sub.add_parser("plan", help="plan one tree and its best path")
    common(p)
    p.add_argument("--mode", default=None, choices=["dr", "cc", "det"],
                   help="risk check: distributionally robust, Gaussian, deterministic (default dr)")
    p.add_argument("--out", help="directory for result.json, tree.npz and plan.png")
    p.set_defaults(func=cmd_plan)

    p = sub.add_parser("compare", help="plan det, cc, dr (and dr/per-obstacle) with the same seed")
    common(p)
    p.add_argument("--modes", default="det,cc,dr,dr/per-obstacle",
                   help="comma-separated modes, each optionally mode/allocation (default "
                   "det,cc,dr,dr/per-obstacle: the paper's three and DR with alpha per obstacle, "
                   "as the authors' code)")
    p.add_argument("--out", help="directory for compare.png, compare.json and one result per mode")
    p.add_argument("--figure", default="compare.png",
                   help="figure path when --out is not given (default compare.png)")
    p.add_argument("--validate", action="store_true",
                   help="Monte Carlo check of every path found (see `ofdr validate`)")
    validation_flags(p)
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("validate", help="Monte Carlo check of a plan's risk under several noises")
    p.add_argument("result", help="result.json (or the directory holding it) from `ofdr plan --out`")
    validation_flags(p, seed_flag="--seed")
    p.add_argument("--out", help="directory for validate.json and validate.png")
    p.add_argument("--no-figure", action="store_true", help="do not draw the figure")
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("scenarios", help="list the built-in scenarios")
    p.add_argument("--dump", metavar="NAME", help="print a scenario as TOML (a template to edit)")
    p.set_defaults(func=cmd_scenarios)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except OfdrError as err:
        print(f"ofdr: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ofdr: aborted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
