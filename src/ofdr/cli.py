"""Command-line interface: ``ofdr plan``, ``compare``, ``validate``, ``run``, ``sweep``, ``scenarios``,
``compile``.

Heavy modules (the planner, numba, scipy, matplotlib) are imported by the commands that use them,
so that ``ofdr --help`` and ``ofdr scenarios`` start quickly.

Conventions shared by every command:

* every planner option (every field of :class:`~ofdr.options.PlannerOptions`) is a flag of
  ``plan`` and ``compare`` (``--risk-allocation`` for ``risk_allocation``); ``--max-step``,
  ``--time-budget`` and ``--mu-max`` take ``none`` (no limit), ``--no-max-step`` is
  ``--max-step none``;
* ``--quiet`` is accepted by every command that runs (no progress bar);
* ``--seed`` is the planner's seed in ``plan`` and ``compare``, the Monte Carlo seed in
  ``validate`` and the episodes' seed in ``run`` (whose initial plan's seed is ``--plan-seed``);
  the Monte Carlo seed is ``--validate-seed`` in ``compare`` (and an alias in ``validate``);
* ``--modes`` items are ``mode[/bound][/allocation]`` (``dr/polytope/per-obstacle``); a row's
  label is its effective mode, bound and allocation with the defaults left out (the bound the
  default ``risk_bound`` gives that mode, and ``optimal``), so ``dr/per-obstacle`` reads the same
  whether the allocation came from the item, a flag or the scenario's ``[planner]`` table;
* contradictory or duplicated arguments are refused before any work;
* every error is one line ``ofdr: error: <field>: <what is wrong and how to fix it>`` on stderr
  with exit status 2 (argument errors included); warnings are one line ``ofdr: warning: ...``.
"""

from __future__ import annotations

import argparse
import difflib
import re
import signal
import sys
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np

from ofdr import __version__
from ofdr.errors import OfdrError, OptionError
from ofdr.options import (
    PlannerOptions,
    choices,
    flag_names,
    option_specs,
    options_label,
    parse_planners,
    planner_key,
    planner_label,
)
from ofdr.problem.checks import os_error_text
from ofdr.problem.scenario import ROOT_BELIEFS
from ofdr.risk.bounds import ALLOCATIONS, BOUNDS

#: Figure formats ``--figure`` writes (by the path's suffix).
FIGURE_SUFFIXES = (".png", ".svg", ".pdf")

DEFAULT_MODES = "det,cc,dr,dr/per-obstacle"
DEFAULT_FAMILIES = "gaussian,uniform,laplace,student-t,sparse,worst-case"
DEFAULT_SAMPLES = 10000

#: Exit status of every command stopped by Ctrl-C (128 + SIGINT, the shell's convention), whether
#: it wrote what finished (marked ``"interrupted": true``) or was aborted by a second Ctrl-C.
EXIT_INTERRUPTED = 130

FORCE_PLAN_HELP = ("plan (and fly) however long it is estimated to take (without it, iterations or "
                   "episodes estimated over an hour from the first second's rate are refused)")


def _number_or_none(text: str) -> float | str:
    """A float, or the string ``"none"`` (no limit) that :class:`PlannerOptions` understands."""
    if text.strip().lower() == "none":
        return "none"
    return float(text)


_number_or_none.__name__ = "number (or none)"


def _integer(text: str) -> int:
    """An integer flag's value: ``100``, ``1e2``, ``1_000`` or ``1.0e3`` (a whole number however it is
    written, as ``--samples`` takes it); ``1.5`` and ``abc`` are refused naming the flag."""
    from decimal import Decimal, InvalidOperation

    try:
        value = Decimal(text.strip().replace("_", ""))
    except InvalidOperation:
        value = None
    if value is None or not value.is_finite() or value != value.to_integral_value():
        raise argparse.ArgumentTypeError(f"expected a whole number (e.g. 100 or 1e2), got {text!r}")
    if value.adjusted() > 40:  # beyond every range below (seeds stop at 2**64 - 1, about 1.8e19)
        raise argparse.ArgumentTypeError(f"{text!r} is far beyond any accepted value; give a smaller number")
    return int(value)


def _seconds(text: str) -> float:
    """A positive, finite number of seconds."""
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (value > 0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds (e.g. 10), got {text!r}")
    return value

def _option_flags() -> tuple[list[tuple[str, dict[str, Any]]], dict[str, tuple[str, Any]]]:
    """The planner options' flags, generated from the options table (:mod:`ofdr.options`), and the
    switches among them: destination -> (option, value it sets)."""
    flags: list[tuple[str, dict[str, Any]]] = []
    switches: dict[str, tuple[str, Any]] = {}
    defaults = {f.name: f.default for f in fields(PlannerOptions)}
    for name, spec in option_specs().items():
        names, default = flag_names(name), defaults[name]
        if not names:
            continue
        if spec.kind == "bool":  # a switch to the other value: --no-rewire
            dest = names[0][2:].replace("-", "_")
            switches[dest] = (name, not default)
            flags.append((names[0], dict(action="store_true",
                                         help=f"{spec.help}: {'off' if default else 'on'} "
                                         f"(default {'on' if default else 'off'})")))
            continue
        shown = "none" if default is None else f"{default:g}" if isinstance(default, float) else default
        if spec.kind == "choice":
            kw: dict[str, Any] = dict(choices=list(choices(name)), help=f"{spec.help} (default {shown})")
        else:
            unit = f" {spec.unit}" if spec.unit else ""
            none = f", or none for {spec.none}" if spec.none else ""
            kw = dict(type=_number_or_none if spec.none else _integer if spec.kind == "int" else float,
                      help=f"{spec.help}; {spec.interval()}{unit}{none} (default {shown})")
        if spec.metavar:
            kw["metavar"] = spec.metavar
        kw["help"] = kw["help"].replace("%", "%%")  # argparse formats help with %
        flags.append((names[0], kw))
        for switch in names[1:]:  # --no-max-step: the option set to none
            switches[switch[2:].replace("-", "_")] = (name, "none")
            flags.append((switch, dict(action="store_true",
                                       help=f"{name} none: {spec.none} (= {names[0]} none)")))
    return flags, switches


OPTION_FLAGS, _SWITCHES = _option_flags()


def _with_root(scenario: Any, root: str | None) -> Any:
    """The scenario with ``--root`` applied (unchanged without it)."""
    return scenario if root is None else scenario.replace(root=root)


def _option_values(args: argparse.Namespace) -> dict[str, Any]:
    """The planner options given on the command line (only those given)."""
    out: dict[str, Any] = {}
    for flag, _ in OPTION_FLAGS:
        name = flag[2:].replace("-", "_")
        if name in _SWITCHES:
            continue
        v = getattr(args, name)
        if v is not None:
            out[name] = v
    for dest, (name, value) in _SWITCHES.items():
        if getattr(args, dest):
            if name in out:
                given = name.replace("_", "-")
                raise OptionError(f"--{dest.replace('_', '-')}: contradicts --{given} {out[name]}; "
                                  "give one of them")
            out[name] = value
    return out


def _scenario_where(name: str) -> str:
    from ofdr.problem.builtin import BUILTIN

    return f"scenario {name}" if name in BUILTIN else f"scenario file {name}"


def _resolve(scenario: Any, opts: dict[str, Any], where: str,
             item: tuple[str, dict[str, Any]] | None = None) -> Any:
    """The options a run will use, checked before any work; errors name where a value came from."""
    from ofdr.api import resolve_options

    try:
        return resolve_options(scenario, **opts)
    except OptionError as err:
        key = str(err).split(":", 1)[0].strip()
        if item is not None and key in item[1] and key != "mode":
            raise OptionError(f"--modes: {item[0]}: {err}") from None
        if item is not None and key == "risk_bound" and "risk_bound" not in item[1]:
            bound = opts.get("risk_bound", "polytope")
            raise OptionError(f"{err}; to compare {bound} DR beside det and cc, give the bound per "
                              f"mode: --modes det,cc,dr/{bound}") from None
        if key in scenario.planner and key not in opts:
            raise OptionError(f"{where}: planner.{err} (a command-line flag overrides the "
                              "scenario's [planner] table)") from None
        raise


def _parse_modes(text: str) -> list[tuple[str, dict[str, Any]]]:
    """``--modes`` items: ``mode[/bound][/allocation]`` (:func:`ofdr.options.parse_planners`)."""
    try:
        return parse_planners(text)
    except OptionError as err:
        raise OptionError(f"--modes: {err}") from None


class _Stopper:
    """Turns Ctrl-C into a stop request the planner sees between iterations."""

    def __init__(self) -> None:
        self.stop = False
        self._old: signal._HANDLER = None  # typeshed's alias for what signal.signal returns / takes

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


_ready = False


def _mark_ready() -> None:
    """Create the file ``$OFDR_READY_FILE`` names (if set), once per process, at the first progress
    report of a loop: set-up is over and Ctrl-C now stops cleanly. Tests wait for it (no sleeps)."""
    global _ready
    import os

    path = os.environ.get("OFDR_READY_FILE")
    if _ready or not path:
        return
    _ready = True
    try:
        Path(path).write_text(f"{os.getpid()}\n")
    except OSError as err:
        print(f"ofdr: warning: OFDR_READY_FILE: cannot write {path!r} ({err.strerror})", file=sys.stderr)


class _NoBar:
    """What the commands use of a tqdm bar, doing nothing (tqdm is not imported when not shown)."""

    n = 0

    def __enter__(self) -> _NoBar:
        return self

    def __exit__(self, *exc: object) -> None:
        pass

    def update(self, k: int) -> None:
        self.n += k


def _bar(show: bool, **kwargs: Any) -> Any:
    """A tqdm progress bar on stderr, or (not shown) a :class:`_NoBar`."""
    if not show:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(leave=False, file=sys.stderr, **kwargs)


#: A step still running after this many seconds says so on stderr (one line), and again when it is
#: done; ``OFDR_SLOW_STEP_S`` in the environment overrides it (0: every step says so at once).
SLOW_STEP_S = 3.0


@contextmanager
def _step(what: str, quiet: bool) -> Iterator[None]:
    """Say ``ofdr: <what> ...`` on stderr if the step is still running after :data:`SLOW_STEP_S`
    (where no progress bar shows it: set-up of a big scenario, planning into a log, drawing
    figures), and ``ofdr: <what>: done in X s`` at its end once it has said so."""
    if quiet:
        yield
        return
    import os
    import threading
    import time

    text = os.environ.get("OFDR_SLOW_STEP_S", "").strip()
    try:
        delay = float(text) if text else SLOW_STEP_S
        if delay != delay:  # NaN
            raise ValueError
    except ValueError:
        raise OptionError(f"OFDR_SLOW_STEP_S: must be a number of seconds, got {text!r} (unset it for "
                          f"the default, {SLOW_STEP_S:g})") from None
    lock, said = threading.Lock(), []
    t0 = time.perf_counter()

    def say() -> None:
        with lock:
            said.append(True)
            print(f"ofdr: {what} ...", file=sys.stderr, flush=True)

    timer = None
    if delay <= 0:
        say()
    else:
        timer = threading.Timer(delay, say)
        timer.daemon = True
        timer.start()
    try:
        yield
    finally:
        if timer is not None:
            timer.cancel()
        with lock:  # a line being printed now is finished first
            if said:
                print(f"ofdr: {what}: done in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)


#: Longest a plan may be estimated to take (from its measured rate) before ``--force`` is needed.
PLAN_TIME_LIMIT_S = 3600.0

#: Seconds of planning the rate is measured over before the estimate is made.
PLAN_PROBE_S = 1.0


def _run_plan(scenario: Any, opts: dict[str, Any], quiet: bool, label: str = "", force: bool = False) -> Any:
    """Plan; a plan estimated (from its rate over the first second) to take longer than
    :data:`PLAN_TIME_LIMIT_S` stops with an :class:`OptionError` naming ``--iterations``, unless
    ``force`` or a ``time_budget`` within the limit bounds it."""
    import time

    from ofdr.api import resolve_options
    from ofdr.planning.planner import Planner
    from ofdr.results.result import build_result

    options = resolve_options(scenario, **opts)
    name = f"{scenario.name}{f', {label}' if label else ''}"
    with _step(f"setting up {name} ({len(scenario.obstacles)} obstacles)", quiet):
        planner = Planner(scenario, options)
    show = not quiet and sys.stderr.isatty()
    bounded = options.time_budget is not None and options.time_budget <= PLAN_TIME_LIMIT_S
    probe: list[float] = []  # (time, iterations) at the first report; emptied once estimated
    with _step(f"planning {name}: {options.iterations} iterations", quiet or show), _Stopper() as stopper, \
            _bar(show, total=options.iterations, desc=label or options.mode, unit="it") as bar:
        def progress(it: int, pl: Planner) -> bool:
            bar.update(it - bar.n)
            _mark_ready()
            if not (force or bounded):
                now = time.perf_counter()
                if not probe:  # from the first report on: compilation and set-up are over
                    probe.extend((now, float(it)))
                elif len(probe) == 2 and now - probe[0] >= PLAN_PROBE_S and it > probe[1]:
                    probe.append(0.0)
                    rate = (it - probe[1]) / (now - probe[0])
                    _check_plan_estimate(options.iterations, it, rate)
            return stopper.stop

        planner.run(progress=progress)
    return build_result(planner)


def _check_replan_estimate(initial: Any, settings: Any, horizon: int) -> None:
    """Replanning's cost from the initial plan's rate: episodes x replans per episode (the initial
    plan's steps / T for ``edge``, / K for ``every:K``) x seconds per replan (its iterations at that
    rate, or ``--replan-budget`` if shorter). A lower bound: flying and the episodes' own extra
    steps are not counted."""
    from ofdr.text import duration_text

    rule, K = settings.replan_rule
    if rule == "never" or initial.path is None:
        return
    steps = max(int(initial.path.steps), 1)
    per_episode = max(steps // (horizon if rule == "edge" else K), 1)
    iterations = settings.replan_iterations or initial.options.iterations
    rate = int(initial.stats.get("iterations", initial.options.iterations)) / max(initial.planning_s, 1e-9)
    per_replan = iterations / max(rate, 1e-9)
    if settings.replan_budget is not None:
        per_replan = min(per_replan, settings.replan_budget)
    est = settings.episodes * per_episode * per_replan
    if est > PLAN_TIME_LIMIT_S:
        budget = settings.replan_budget
        flag = "--replan-budget" if budget is not None and per_replan == budget else "--replan-iterations"
        raise OptionError(
            f"{flag}: {settings.episodes:,} episodes x about {per_episode:,} replans x "
            f"{duration_text(per_replan)} would take at least about {duration_text(est)} (at the "
            f"initial plan's {rate:,.0f} iterations/s), "
            f"over the limit of {duration_text(PLAN_TIME_LIMIT_S)}; lower {flag}, --episodes or --replan, or "
            "pass --force")


def _check_rate_estimate(flag: str, total: int, done: int, rate: float, unit: str, fix: str) -> None:
    """Refuse (naming ``flag``) work of ``total`` ``unit`` estimated from the measured ``rate`` (after
    ``done`` of them) to take longer than :data:`PLAN_TIME_LIMIT_S`; ``fix`` says what to lower."""
    from ofdr.text import duration_text

    est = (total - done) / rate
    if est > PLAN_TIME_LIMIT_S:
        raise OptionError(
            f"{flag}: {total:,} {unit} would take at least about {duration_text(est)} at the measured "
            f"{rate:,.3g} {unit}/s (the first {done:,}), over the limit of "
            f"{duration_text(PLAN_TIME_LIMIT_S)}; {fix}, or pass --force")


def _check_episodes_estimate(episodes: int, done: int, rate: float) -> None:
    _check_rate_estimate("--episodes", episodes, done, rate, "episodes",
                         "fly fewer --episodes, replan less (--replan, --replan-iterations)")


def _check_plan_estimate(iterations: int, done: int, rate: float) -> None:
    # A lower bound: the tree grows slower as it grows.
    _check_rate_estimate("--iterations", iterations, done, rate, "iterations",
                         "lower --iterations, bound it with --time-budget")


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


def _figure_path(args: argparse.Namespace, default: Path) -> Path | None:
    """Where the figure goes (None with --no-figure); the suffix must name a format we write."""
    if args.figure is not None and args.no_figure:
        raise OptionError("--figure: contradicts --no-figure; give one of them")
    if args.no_figure:
        return None
    path = Path(args.figure) if args.figure is not None else default
    if path.suffix.lower() not in FIGURE_SUFFIXES:
        raise OptionError(f"--figure: {str(path)!r} must end in {', '.join(FIGURE_SUFFIXES)} (the "
                          "suffix chooses the format)")
    return path


def _interrupted_note(what: str, out: str | None) -> str:
    if out:
        return f"ofdr: interrupted{what}; writing what was found"
    return f"ofdr: interrupted{what}; showing what was found (nothing is written without --out)"


def _load_scenario(args: argparse.Namespace) -> Any:
    """``--scenario`` with ``--root``; a file's ``[run]`` table is checked and ignored with a note."""
    from ofdr.problem.files import run_table_note
    from ofdr.run.core import load_run_scenario

    scenario, table = load_run_scenario(args.scenario)
    if table:
        print(f"ofdr: note: {run_table_note(_scenario_where(args.scenario), args.command)}", file=sys.stderr)
    return _with_root(scenario, args.root)


def cmd_plan(args: argparse.Namespace) -> int:
    scenario = _load_scenario(args)
    opts = _option_values(args)
    if args.mode is not None:
        opts["mode"] = args.mode
    _resolve(scenario, opts, _scenario_where(args.scenario))
    if args.out:
        from ofdr.results.files import check_output_dir

        check_output_dir(args.out)
    res = _run_plan(scenario, opts, args.quiet, force=args.force)
    _print_table([_summary_row(options_label(res.options), res)])
    if res.interrupted:
        print(_interrupted_note("", args.out), file=sys.stderr)
    if not res.goal_reached:
        print(f"ofdr: no path to the goal: {res.message}", file=sys.stderr)
    if args.out:
        from ofdr.results.files import write_result

        with _step(f"writing {args.out}{'' if args.no_figure else ' (drawing the figure)'}", args.quiet):
            written = write_result(res, Path(args.out), figure=not args.no_figure)
        for p in written:
            print(f"wrote {p}")
    return EXIT_INTERRUPTED if res.interrupted else 0


def _validation_settings(args: argparse.Namespace, command: str) -> tuple[list[Any], int, int]:
    """Families, samples and Monte Carlo seed, checked before any work."""
    from ofdr.montecarlo.noise import parse_families

    if command == "compare" and not args.validate:
        given = [f for f, v in (("--samples", args.samples), ("--noise", args.noise),
                                ("--validate-seed", args.validate_seed)) if v is not None]
        if given:
            raise OptionError(f"{given[0]}: only used with --validate; add --validate or drop {given[0]}")
        return [], 0, 0
    samples = DEFAULT_SAMPLES if args.samples is None else args.samples
    if samples < 1:
        raise OptionError(f"--samples: must be >= 1, got {samples}")
    seed = 0 if args.validate_seed is None else args.validate_seed
    if not 0 <= seed <= 2**64 - 1:
        raise OptionError(f"--{'seed' if command == 'validate' else 'validate-seed'}: the Monte Carlo "
                          f"seed must be in [0, 2**64 - 1], got {seed}")
    return parse_families(args.noise if args.noise is not None else DEFAULT_FAMILIES), samples, seed


def cmd_compare(args: argparse.Namespace) -> int:
    scenario = _load_scenario(args)
    where = _scenario_where(args.scenario)
    base = _option_values(args)
    settings = _validation_settings(args, "compare")
    out = Path(args.out) if args.out else None
    figure = _figure_path(args, (out / "compare.png") if out is not None else Path("compare.png"))
    explicit = args.modes is not None
    runs: list[tuple[str, dict[str, Any]]] = []
    seen: dict[Any, str] = {}
    for item, extra in _parse_modes(args.modes if explicit else DEFAULT_MODES):
        opts = {**base, **extra}
        options = _resolve(scenario, opts, where, (item, extra))
        label = options_label(options)
        key = planner_key(options)
        if key in seen:
            same = ("is listed twice" if item == seen[key]
                    else f"is the same planner as {seen[key]!r} ({label} with these options)")
            if explicit:
                raise OptionError(f"--modes: {item!r} {same}; list each planner once")
            # The default list collapses when flags or the scenario make two items equal.
            print(f"ofdr: note: {item!r} {same}; planned once", file=sys.stderr)
            continue
        seen[key] = item
        runs.append((label, opts))
    from ofdr.results.files import COMPARE_FILES, check_output_dir, check_output_file, result_dir_name

    if out is not None:
        check_output_dir(out, COMPARE_FILES + tuple(f"{result_dir_name(label)}/{name}" for label, _ in runs
                                                    for name in ("result.json", "tree.npz")))
    if figure is not None:
        check_output_file(figure)
    results = []
    for label, opts in runs:
        res = _run_plan(scenario, opts, args.quiet, label, force=args.force)
        results.append((label, res))
        if res.interrupted:
            left = len(runs) - len(results)
            print(_interrupted_note(f" during {label}" + (f" ({left} more not planned)" if left else ""),
                                    args.out), file=sys.stderr)
            break
    rows = [_summary_row(label, res) for label, res in results]
    interrupted = any(res.interrupted for _, res in results)
    _print_table(rows)
    for label, res in results:
        if not res.goal_reached:
            print(f"ofdr: {label}: no path to the goal: {res.message}", file=sys.stderr)
    vrows: list[dict[str, Any]] = []
    if args.validate:
        families, samples, seed = settings
        for label, res in results:
            if res.goal_reached:
                report = _validate_one(res, families, samples, seed, args.quiet, args.force)
                vrows.extend(_validate_rows(label, report))
                if report.interrupted:
                    interrupted = True
                    break
        print()
        if vrows:
            _print_table(vrows)
        else:
            print("ofdr: no planner reached the goal; nothing to validate", file=sys.stderr)
    if out is not None:
        from ofdr.results.files import write_compare

        with _step(f"writing {out}", args.quiet):
            write_compare(out, results, figure=figure, summary={
                "scenario": scenario.name,
                "interrupted": interrupted,
                "seed": results[0][1].options.seed, "rows": rows,
                "validation": vrows or None,
                "validation_samples": settings[1] if args.validate else None,
                "validation_seed": settings[2] if args.validate else None,
            })
    if figure is not None:
        from ofdr.plotting import save_compare_figure

        with _step(f"drawing {figure}", args.quiet):
            save_compare_figure(results, figure)
        print(f"wrote {figure}")
    return EXIT_INTERRUPTED if interrupted else 0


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
            "attack_mass": (None if fr.worst_case is None
                            else f"{fr.worst_case.kind} {fr.worst_case.mass:.4f} @{fr.worst_case.step}"
                            + (" searched" if getattr(fr.worst_case, "search", None) else "")),
            "path_collision": round(fr.path_collision, 4),
            "moment_err": f"{fr.mean_error.max():.3f}/{fr.cov_error.max():.3f}",
        })
        worst = fr.between_worst()
        if worst is not None:  # ofdr validate --between: the worst instant between two samples
            p, lo, hi, step, tau = worst
            rows[-1]["between_steps"] = f"{p:.4f} [{lo:.4f}, {hi:.4f}] @{step}+{tau:.2f}"
            rows[-1]["between_exceeds"] = bool(lo > alpha)
    return rows


def _validate_one(source: Any, families: list[Any], samples: int, seed: int, quiet: bool,
                  force: bool = False, between: int = 0) -> Any:
    from ofdr.montecarlo.validate import validate
    from ofdr.results.schema import load_plan

    plan = load_plan(source)
    with _step(f"Monte Carlo: {samples} rollouts x {len(families)} noise famil"
               f"{'y' if len(families) == 1 else 'ies'}", quiet or sys.stderr.isatty()):
        report = validate(plan, families, samples=samples, seed=seed, quiet=quiet, force=force,
                          progress=lambda *_: _mark_ready(), between=between)
    for note in report.notes:
        print(f"ofdr: note: {note}", file=sys.stderr)
    if report.interrupted:
        done = ", ".join(f"{k} {v}" for k, v in report.samples_run.items()) or "none"
        print(f"ofdr: interrupted; rollouts done per family: {done} (of {report.samples}); "
              "the report is marked interrupted", file=sys.stderr)
    return report


def _plan_label(plan: Any) -> str:
    doc = getattr(plan, "doc", None) or {}
    bound = doc.get("risk_bound")
    return planner_label(str(plan.mode), None if bound is None else str(bound), str(plan.risk_allocation))


def cmd_validate(args: argparse.Namespace) -> int:
    from ofdr.results.files import VALIDATE_FILES, check_output_dir, write_validation

    families, samples, seed = _validation_settings(args, "validate")
    if args.out:
        check_output_dir(args.out, VALIDATE_FILES)
    report = _validate_one(args.result, families, samples, seed, args.quiet, args.force, args.between)
    rows = _validate_rows(_plan_label(report.plan), report)
    if rows:
        _print_table(rows)
    print(f"{report.samples} rollouts per family{' asked, interrupted' if report.interrupted else ''}, "
          f"{report.rollout_steps_per_s / 1e6:.1f} M rollout-steps/s")
    if args.out:
        with _step(f"writing {args.out}{'' if args.no_figure else ' (drawing the figure)'}", args.quiet):
            written = write_validation(report, Path(args.out), figure=not args.no_figure)
        for p in written:
            print(f"wrote {p}")
    return EXIT_INTERRUPTED if report.interrupted else 0


def _dropout(text: str) -> tuple[float, float] | str:
    """``T0:T1`` seconds, or ``none``."""
    if text.strip().lower() == "none":
        return "none"
    a, sep, b = text.partition(":")
    try:
        if not sep:
            raise ValueError
        return float(a), float(b)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected T0:T1 in seconds (e.g. 1.0:2.5) or none, got {text!r}") from None


_dropout.__name__ = "dropout window"

#: ``ofdr run`` flags that are run settings (destination = RunSettings field).
RUN_SETTING_FLAGS = ("episodes", "replan", "replan_budget", "replan_iterations", "noise", "seed",
                     "obstacle_velocity_error", "dropout", "max_steps")


def _run_row(res: Any) -> dict[str, Any]:
    s = res.summary()
    if not s["episodes"]:
        return {"episodes": 0}

    def rate(key: str) -> str:
        lo, hi = s[f"{key}_ci"]
        return f"{s[f'{key}_rate']:.3f} [{lo:.3f}, {hi:.3f}]"

    med = s["planning_s_per_replan_median"]
    ttg = s["time_to_goal_mean"]
    return {
        "replan": res.settings.replan, "noise": res.settings.noise, "episodes": s["episodes"],
        "success": rate("success"), "collision": rate("collision"),
        "worst_step": rate("worst_step"), "alpha": s["alpha"],
        "path_m": round(s["path_length_mean"], 3),
        "time_to_goal_s": None if ttg is None else round(ttg, 2),
        "replans/ep": round(s["replans_per_episode"], 1),
        "kept_old": s["replans_kept_old"],
        "s/replan": None if med is None else round(med, 3),
    }


def cmd_run(args: argparse.Namespace) -> int:
    from ofdr.run.core import RunError, fly, load_run_scenario
    from ofdr.run.files import RUN_FILES, write_run
    from ofdr.run.settings import RunSettings

    scenario, table = load_run_scenario(args.scenario)
    scenario = _with_root(scenario, args.root)
    given = {k: getattr(args, k) for k in RUN_SETTING_FLAGS if getattr(args, k) is not None}
    if "dropout" in given and given["dropout"] == "none":
        given["dropout"] = None
    for k in ("replan_budget",):
        if given.get(k) == "none":
            given[k] = None
    base = RunSettings.from_mapping(table, where=f"{_scenario_where(args.scenario)}: run") if table else None
    try:
        settings = RunSettings.from_mapping(given, base)
    except OptionError as err:
        key = str(err).split(":", 1)[0]
        if key.split("[")[0] in given:  # name the flag the value came from
            raise OptionError(f"--{key.replace('_', '-')}:{str(err).split(':', 1)[1]}") from None
        raise
    opts = _option_values(args)
    if args.mode is not None:
        opts["mode"] = args.mode
    if args.plan_seed is not None:
        opts["seed"] = args.plan_seed
    _resolve(scenario, opts, _scenario_where(args.scenario))
    trace = None if args.no_figure else args.animate_episode
    if trace is not None and not 0 <= trace < settings.episodes:
        raise OptionError(f"--animate-episode: must be in [0, {settings.episodes - 1}] (an episode of this "
                          f"run), got {trace}")
    if args.gif_stride is not None and args.gif_stride < 1:
        raise OptionError(f"--gif-stride: must be >= 1 step, got {args.gif_stride}")
    if args.out:
        from ofdr.results.files import check_output_dir

        check_output_dir(args.out, RUN_FILES)
    initial = _run_plan(scenario, opts, args.quiet, "initial plan", force=args.force)
    if initial.interrupted:
        print("ofdr: interrupted during the initial plan; no episode flown", file=sys.stderr)
        return EXIT_INTERRUPTED
    if initial.path is None:
        raise RunError(f"initial plan: no path to the goal ({' '.join(initial.message.split())}); "
                       "nothing to fly: plan longer (--iterations) or change the scenario")
    if not args.force:
        _check_replan_estimate(initial, settings, scenario.controller.horizon)
    show = not args.quiet and sys.stderr.isatty()
    import time

    t0, checked = time.perf_counter(), [args.force]
    with _step(f"flying {settings.episodes} episodes", args.quiet or show), _Stopper() as stopper, \
            _bar(show, total=settings.episodes, desc="episodes", unit="ep") as bar:
        def progress(done: int, total: int) -> bool:
            bar.update(done - bar.n)
            _mark_ready()
            elapsed = time.perf_counter() - t0
            if not checked[0] and done and elapsed >= PLAN_PROBE_S:
                checked[0] = True
                _check_episodes_estimate(total, done, done / elapsed)
            return stopper.stop

        res = fly(scenario, initial.options, initial, settings, trace=trace, progress=progress)
    _print_table([_run_row(res)])
    if res.kept_old_note():
        print(res.kept_old_note())
    if res.interrupted:
        print(f"ofdr: interrupted; {len(res.episodes)} of {settings.episodes} episodes finished"
              + ("; writing them" if args.out else " (nothing is written without --out)"), file=sys.stderr)
    if args.out:
        with _step(f"writing {args.out}{'' if args.no_figure else ' (drawing run.png and episode.gif)'}",
                   args.quiet):
            written = write_run(res, Path(args.out), figure=not args.no_figure, stride=args.gif_stride)
        for p in written:
            print(f"wrote {p}")
    return EXIT_INTERRUPTED if res.interrupted else 0


#: Local worker processes per core a sweep may start without ``--force``.
MAX_WORKERS_PER_CORE = 4

#: Memory of one local worker process, roughly (its peak RSS on a 100 000-node tree is 240 MB).
WORKER_BYTES = 250 * 2**20

#: Longest a campaign may be estimated to take before ``--force`` is needed.
SWEEP_TIME_LIMIT_S = 86400.0


def _check_sweep_limits(spec: Any, workers: int | None, cluster: int | None = None) -> None:
    """Refuse too many local workers and a campaign estimated over a day (``--force`` lifts both);
    ``cluster``: the number of workers of a running cluster (None: local workers)."""
    import os

    from ofdr.sweep.spec import ITERATIONS_PER_S, ROLLOUT_STEPS_PER_S, estimate_seconds
    from ofdr.text import duration_text

    cores = os.cpu_count() or 1
    if workers is not None and workers > MAX_WORKERS_PER_CORE * cores:
        raise OptionError(
            f"--workers: {workers:,} local processes on {cores} core{'s' if cores > 1 else ''} would need "
            f"about {workers * WORKER_BYTES / 2**30:,.1f} GiB of memory (about {WORKER_BYTES // 2**20} MiB "
            f"each) and wait for the cores, over the limit of {MAX_WORKERS_PER_CORE} per core "
            f"({MAX_WORKERS_PER_CORE * cores}); lower --workers (default: one per core) or pass --force")
    parallel = cluster if cluster is not None else 1 if workers == 0 else (workers or cores)
    parallel = max(1, min(parallel, len(spec.runs)))
    est = estimate_seconds(spec) / parallel
    if est > SWEEP_TIME_LIMIT_S:
        what = ("[sweep.validate] samples" if spec.validate is not None
                and estimate_seconds(spec, plans=False) > estimate_seconds(spec, validation=False)
                else "sweep.iterations")
        where = (f"the cluster's {parallel} workers" if cluster is not None
                 else f"{parallel} process{'es' if parallel > 1 else ''}")
        runs = f"{len(spec.runs):,} run{'s' if len(spec.runs) > 1 else ''}"
        raise OptionError(
            f"{spec.source}: {what}: the {runs} would take at least about {duration_text(est)} "
            f"on {where} (at the fastest measured {ITERATIONS_PER_S:,} iterations/s and "
            f"{ROLLOUT_STEPS_PER_S / 1e6:g} M rollout-steps/s), over the limit of "
            f"{duration_text(SWEEP_TIME_LIMIT_S)}; lower it, split the campaign, or pass --force")


def cmd_sweep(args: argparse.Namespace) -> int:
    from ofdr.sweep.run import run_sweep
    from ofdr.sweep.spec import SweepError, grid_text, load_spec

    if args.workers is not None and args.scheduler is not None:
        raise OptionError("--workers: contradicts --scheduler (a running cluster has its own workers); "
                          "give one of them")
    if args.workers is not None and args.workers < 0:
        raise OptionError(f"--workers: must be >= 0 (0: run in this process), got {args.workers}")
    from ofdr.results.files import check_output_dir
    from ofdr.sweep.records import SWEEP_FILES

    spec = load_spec(args.spec)  # every check before any work, the output directory's included
    for note in spec.notes:
        print(f"ofdr: note: {note}", file=sys.stderr)
    if not args.force:
        if args.scheduler is None:
            _check_sweep_limits(spec, args.workers)
    check_output_dir(args.out, SWEEP_FILES)
    try:  # Dask and pyarrow are the extra `sweep`: say so before anything starts
        import distributed  # noqa: F401
        import pyarrow  # noqa: F401
    except ImportError as err:
        raise SweepError(f"sweep: needs {err.name} (pip install 'ofdr[sweep]')") from None

    def opened(spec: Any, state: Any) -> None:
        if state.dropped:
            print(f"ofdr: note: --force: dropped {state.dropped} records of runs not in this spec",
                  file=sys.stderr)
        if state.previous:
            print(f"ofdr: resuming {args.out}: {state.previous} of {len(spec.runs)} runs already "
                  "done, not redone", file=sys.stderr)

    client = None
    if args.scheduler is not None:
        from distributed import Client

        try:
            client = Client(args.scheduler, timeout=args.connect_timeout)
        except (OSError, TimeoutError, ValueError) as err:
            why = " ".join(str(err).split())
            raise OptionError(f"--scheduler: cannot connect to {args.scheduler} ({why}); is `dask scheduler` "
                              "running there?") from None
        if not args.force:
            try:
                _check_sweep_limits(spec, None, len(client.scheduler_info().get("workers", {})))
            except OptionError:
                client.close()
                raise
    if not args.quiet:
        import os

        n = args.workers if args.workers is not None else os.cpu_count() or 1
        where = (f"the cluster at {args.scheduler}" if client is not None else "this process"
                 if n == 0 else f"{n} local worker process{'es' if n > 1 else ''}"
                 + (" (one per core)" if args.workers is None else ""))
        print(f"{spec.name}: {grid_text(spec.runs)} on {where}", file=sys.stderr)
    try:
        res = run_sweep(spec, client, out=args.out, workers=None if client is not None else args.workers,
                        force=args.force, retry_failed=args.retry_failed, quiet=args.quiet,
                        figure=not args.no_figure, on_open=opened)
    finally:
        if client is not None:
            client.close()
    from ofdr.sweep.summary import table_rows

    if res.summary:
        _print_table(table_rows(res.summary, spec.families))
    failed = [r for r in res.records if r["status"] != "ok"]
    for r in failed[:5]:
        print(f"ofdr: run {r['key']} ({r['scenario']}, {r['planner']}, alpha {r['alpha']:g}, seed "
              f"{r['seed']}) failed: {r['error']}", file=sys.stderr)
    if len(failed) > 5:
        print(f"ofdr: {len(failed) - 5} more runs failed (status = 'error' in runs.parquet)", file=sys.stderr)
    print(f"{res.ran} runs done now, {res.previous} before, {len(res.records)} of {len(spec.runs)} in "
          f"{res.out / 'runs.parquet'} ({len(failed)} failed); {res.wall_s:.1f} s")
    for p in res.files:
        print(f"wrote {p}")
    if res.interrupted:
        print(f"ofdr: interrupted; {len(spec.runs) - len(res.records)} runs not done; the same command "
              "resumes", file=sys.stderr)
        return EXIT_INTERRUPTED
    return 0


def cmd_scenarios(args: argparse.Namespace) -> int:
    from ofdr.problem.builtin import BUILTIN, get

    if args.dump:
        from ofdr.problem.files import dump_scenario_toml

        sys.stdout.write(dump_scenario_toml(get(args.dump)))
        return 0
    for name, make in BUILTIN.items():
        print(f"{name:16s} {make().description}")
    return 0


def cmd_compile(args: argparse.Namespace) -> int:
    from ofdr.compile import PartResult, cache_dir, compile_parts, measured_text, select, unavailable

    parts = select(args.parts)
    why = unavailable()
    if args.list:
        _print_table([{"part": p.key, "kernels": p.title,
                       "state": "-" if why else ("cached" if p.cached() else "not built"),
                       "first build": measured_text([p.key]).split(": ", 1)[1],
                       "used by": p.used_by} for p in parts])
        if why:
            print(f"ofdr: note: {why}: nothing to compile", file=sys.stderr)
        return 0
    if why is not None:
        raise OptionError(f"compile: {why}; ofdr runs without compiled code (the same results, slower)")
    current: list[PartResult] = []
    done: list[PartResult] = []

    def progress(i: int, n: int, res: PartResult) -> None:
        p = res.part
        if res.status == "running":
            current[:] = [res]
            if not args.quiet:
                print(f"ofdr compile: [{i}/{n}] {p.title}: compiling ({measured_text([p.key])})",
                      file=sys.stderr, flush=True)
            return
        done.append(res)
        current.clear()
        if not args.quiet:
            state = "cached already" if res.status == "cached" else f"done in {res.seconds:.1f} s"
            print(f"ofdr compile: [{i}/{n}] {p.title}: {state}", file=sys.stderr, flush=True)

    if not args.quiet:
        where = cache_dir()
        print(f"ofdr compile: {len(parts)} part{'s' if len(parts) > 1 else ''}, each kept in numba's "
              f"cache as it finishes{f' ({where})' if where else ''}", file=sys.stderr, flush=True)
    try:
        # Ready once a build runs: a Ctrl-C from then on stops it (tests wait for this).
        results = compile_parts([p.key for p in parts], progress=progress, started=_mark_ready)
    except KeyboardInterrupt:
        where = f"while compiling the {current[0].part.title}" if current else "between parts"
        print(f"ofdr compile: interrupted {where}; kept: {len(done)} finished part"
              f"{'' if len(done) == 1 else 's'} and what of the next one was compiled; "
              "`ofdr compile` again resumes", file=sys.stderr)
        return 130
    except RuntimeError as err:  # a part failed to build: its output, then one line
        first, _, rest = str(err).partition("\n")
        if rest:
            print(rest, file=sys.stderr)
        print(f"ofdr: error: compile: {first}", file=sys.stderr)
        return 1
    built = [r for r in results if r.status == "compiled"]
    print(f"ofdr compile: {len(built)} part{'' if len(built) == 1 else 's'} compiled"
          + (f" in {sum(r.seconds for r in built):.1f} s" if built else "")
          + f", {len(results) - len(built)} cached already")
    return 0


class _UsageError(Exception):
    """A command-line mistake found by argparse, already worded as ``<field>: <problem>``."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``<field>: <what is wrong>`` and where to find help.

    Options are never abbreviated (``--mode`` is not ``--modes``), and a value that starts with a
    minus and a digit (``-1``, ``-1:2``, ``-.5``) is a value, not an option (no flag looks like one).
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs["allow_abbrev"] = False
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = re.compile(r"^-\.?\d")

    def error(self, message: str) -> None:  # type: ignore[override]
        raise _UsageError(_reword(message, self.prog))


def _reword(message: str, prog: str) -> str:
    help_hint = f"see `{prog} --help`"
    if message.startswith("the following arguments are required:"):
        names = message.split(":", 1)[1].strip()
        if names == "command":
            return (f"command: missing; give one of plan, compare, validate, run, sweep, scenarios, "
                    f"compile ({help_hint})")
        return f"{names}: missing ({help_hint})"
    if message.startswith("argument "):
        field, _, rest = message[len("argument "):].partition(": ")
        field = field.split("/")[-1]
        return f"{field}: {rest} ({help_hint})"
    return f"{message} ({help_hint})"


def _unknown_arguments(extra: list[str], parser: argparse.ArgumentParser) -> str:
    first = extra[0]
    known = [s for a in parser._actions for s in a.option_strings]
    if first.startswith("-"):
        close = difflib.get_close_matches(first.split("=")[0], known, n=1)
        hint = f"did you mean {close[0]}? " if close else ""
        return f"{first}: unknown option of `{parser.prog}` ({hint}see `{parser.prog} --help`)"
    return f"{first}: unexpected argument of `{parser.prog}` (see `{parser.prog} --help`)"


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(
        prog="ofdr",
        description="OFDR-RRT*: risk-bounded motion planning with output feedback and "
        "distributionally robust chance constraints.",
    )
    ap.add_argument("--version", action="version", version=f"ofdr {__version__}")
    sub = ap.add_subparsers(dest="command", required=True, metavar="command")

    def quiet(p: argparse.ArgumentParser) -> None:
        p.add_argument("--quiet", action="store_true", help="no progress bar")

    def samples_arg(text: str) -> int:
        from ofdr.montecarlo.validate import parse_samples

        try:
            return parse_samples(text)
        except OptionError as err:
            raise argparse.ArgumentTypeError(str(err).removeprefix("--samples: ")) from None

    def validation_flags(p: argparse.ArgumentParser, seed_flags: tuple[str, ...]) -> None:
        p.add_argument("--samples", type=samples_arg, default=None,
                       help=f"rollouts per noise family, e.g. 20000 or 2e4 (default {DEFAULT_SAMPLES}); "
                       "a run estimated over an hour is refused without --force")
        p.add_argument("--force", action="store_true",
                       help="run however long it is estimated to take (without it, a Monte Carlo check, "
                       "or a plan, estimated over an hour is refused)")
        p.add_argument("--noise", default=None,
                       help="comma-separated families: gaussian, uniform, laplace, student-t[:nu], "
                       "sparse[:p], worst-case[:union|obstacle] (worst-case: the union attack on a "
                       f"union plan, the single-obstacle attack otherwise) (default {DEFAULT_FAMILIES})")
        p.add_argument(*seed_flags, dest="validate_seed", type=_integer, default=None,
                       help="seed of the Monte Carlo draws (noise and initial states), not the "
                       "planner's seed (default 0)")

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--scenario", default="paper",
                       help="built-in name (see `ofdr scenarios`) or TOML file (default paper)")
        p.add_argument("--root", choices=list(ROOT_BELIEFS), default=None,
                       help="root belief: measured (prior conditioned on y0), prior, or stationary "
                       "(the robot waited at the start with its filter running); default: the "
                       "scenario's")
        for flag, kw in OPTION_FLAGS:
            p.add_argument(flag, **kw)
        quiet(p)
        p.add_argument("--no-figure", action="store_true", help="do not draw figures")

    p = sub.add_parser("plan", help="plan one tree and its best path")
    common(p)
    p.add_argument("--mode", default=None, choices=list(choices("mode")),
                   help="risk check: distributionally robust, Gaussian, deterministic (default dr)")
    p.add_argument("--out", help="directory for result.json, tree.npz and plan.png")
    p.add_argument("--force", action="store_true", help=FORCE_PLAN_HELP)
    p.set_defaults(func=cmd_plan)

    p = sub.add_parser("compare", help="plan det, cc, dr (and dr/per-obstacle) with the same seed")
    common(p)
    p.add_argument("--modes", default=None,
                   help="comma-separated planners, each mode[/bound][/allocation]: mode det|cc|dr, "
                   f"bound {'|'.join(BOUNDS)}, allocation {'|'.join(ALLOCATIONS)} (e.g. "
                   f"det,cc,dr/polytope,dr/per-obstacle; default {DEFAULT_MODES}: the paper's three "
                   "and DR with alpha per obstacle, as the authors' code)")
    p.add_argument("--out", help="directory for compare.png, compare.json and one result per mode")
    p.add_argument("--figure", default=None,
                   help="figure path, .png, .svg or .pdf (default compare.png, or DIR/compare.png "
                   "with --out)")
    p.add_argument("--validate", action="store_true",
                   help="Monte Carlo check of every path found (see `ofdr validate`)")
    validation_flags(p, ("--validate-seed",))
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("validate", help="Monte Carlo check of a plan's risk under several noises")
    p.add_argument("result", help="result.json (or the directory holding it) from `ofdr plan --out`")
    validation_flags(p, ("--seed", "--validate-seed"))
    quiet(p)
    p.add_argument("--between", type=_integer, default=0, metavar="S",
                   help="also check S-1 instants between every two samples (S in 2..64; the motion "
                   "between samples as the model reads it: a held input, the step's noise at its end); "
                   "reported per family as between_steps (default 0: sample times only)")
    p.add_argument("--out", help="directory for validate.json and validate.png")
    p.add_argument("--no-figure", action="store_true", help="do not draw the figure")
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("run", help="fly the plan in closed loop many times, replanning from the "
                       "current belief")
    p.add_argument("--scenario", default="crossing",
                   help="built-in name or TOML file; a file's [run] table gives defaults for the run "
                   "settings below (default crossing)")
    p.add_argument("--root", choices=list(ROOT_BELIEFS), default=None,
                   help="root belief of the initial plan (default: the scenario's)")
    p.add_argument("--mode", default=None, choices=list(choices("mode")), help="risk check (default dr)")
    for flag, kw in OPTION_FLAGS:
        if flag != "--seed":
            p.add_argument(flag, **kw)
    p.add_argument("--plan-seed", type=_integer, default=None,
                   help="seed of the initial plan's sampling (the planner's seed; default 0)")
    p.add_argument("--episodes", type=_integer, default=None, help="episodes to fly (default 100)")
    p.add_argument("--replan", default=None, metavar="never|edge|every:K",
                   help="never: fly the initial plan; edge: replan from the current belief at every "
                   "node of the plan (every T steps); every:K: every K steps (default never)")
    p.add_argument("--replan-budget", type=_number_or_none, default=None, metavar="S",
                   help="seconds of planning per replan, or none (default none: only "
                   "--replan-iterations; a time budget makes runs machine-dependent)")
    p.add_argument("--replan-iterations", type=_integer, default=None, metavar="N",
                   help="iterations per replan (default: --iterations)")
    p.add_argument("--noise", default=None,
                   help="noise family of the true world with the modelled moments: gaussian, uniform, "
                   "laplace, student-t[:nu], sparse[:p], worst-case[:union|obstacle] (the initial "
                   "plan's attack), or none (default gaussian)")
    p.add_argument("--seed", type=_integer, default=None,
                   help="seed of the episodes' worlds and of the replans, not the initial plan's "
                   "planner seed (--plan-seed) (default 0)")
    p.add_argument("--obstacle-velocity-error", type=float, default=None, metavar="E",
                   help="moving obstacles' true velocity is off by E times their prior mean velocity "
                   "(0.3: 30%% faster; default 0)")
    p.add_argument("--dropout", type=_dropout, default=None, metavar="T0:T1",
                   help="no measurement reaches the filter between T0 and T1 seconds (default none)")
    p.add_argument("--max-steps", type=_integer, default=None,
                   help="stop an episode after this many steps (default 4 x the plan's + 10 T)")
    p.add_argument("--animate-episode", type=_integer, default=0, metavar="I",
                   help="episode drawn in episode.gif (default 0)")
    p.add_argument("--gif-stride", type=_integer, default=None, metavar="K",
                   help="draw every K-th step in episode.gif (default: at most 150 frames)")
    quiet(p)
    p.add_argument("--no-figure", action="store_true", help="no run.png and no episode.gif")
    p.add_argument("--out", help="directory for run.json, run.png and episode.gif")
    p.add_argument("--force", action="store_true", help=FORCE_PLAN_HELP)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("sweep", help="a campaign of plans and Monte Carlo checks from a spec file, on Dask")
    p.add_argument("spec", help="sweep spec (TOML, see docs/sweep.md)")
    p.add_argument("--out", required=True,
                   help="directory for runs.parquet, summary.csv, summary.png, benchmark.db, sweep.json; "
                   "finished runs found there are not redone")
    p.add_argument("--workers", type=_integer, default=None,
                   help="local Dask worker processes (default: one per core; 0: run in this process)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="use the running Dask cluster at ADDRESS (tcp://host:8786) instead of local workers")
    p.add_argument("--connect-timeout", type=_seconds, default=10.0, metavar="S",
                   help="seconds to wait for --scheduler (default 10)")
    p.add_argument("--force", action="store_true",
                   help="--out holds results of another spec: keep the runs both specs share, drop the "
                   "rest; also: run a campaign estimated over a day, or more workers than 4 per core")
    p.add_argument("--retry-failed", action="store_true",
                   help="run again the runs recorded as failed (by default a failed run is finished)")
    p.add_argument("--no-figure", action="store_true", help="do not draw summary.png")
    quiet(p)
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("scenarios", help="list the built-in scenarios")
    p.add_argument("--dump", metavar="NAME", help="print a scenario as TOML (a template to edit)")
    quiet(p)
    p.set_defaults(func=cmd_scenarios)

    p = sub.add_parser("compile", help="build the compiled (numba) kernels now, with progress, "
                       "instead of on first use",
                       description="Build numba's compiled kernels part by part, each kept in numba's "
                       "on-disk cache as it finishes: an interrupted build resumes where it stopped; a "
                       "part already cached is skipped.")
    p.add_argument("parts", nargs="*", metavar="PART",
                   help="checks, linear, nonlinear, nonlinear-loop, montecarlo, or all, paper (the "
                   "linear robot's parts), unicycle (the nonlinear robots' parts); the parts they "
                   "need are added (default: all)")
    p.add_argument("--list", action="store_true",
                   help="list the parts, whether each is cached and its measured build time; build nothing")
    p.add_argument("--quiet", action="store_true", help="only the final line")
    p.set_defaults(func=cmd_compile)
    ap.subparsers = sub  # type: ignore[attr-defined]
    return ap


#: Path arguments: destination -> how the message names it.
_PATH_ARGS = {"scenario": "--scenario", "result": "RESULT", "spec": "SPEC", "out": "--out",
              "figure": "--figure"}


def _check_paths(args: argparse.Namespace) -> None:
    """An empty path (an unset shell variable) is refused before any work, naming its argument."""
    for dest, name in _PATH_ARGS.items():
        value = getattr(args, dest, None)
        if value is not None and not str(value).strip():
            what = ("a built-in name or a .toml file" if dest == "scenario" else
                    "a directory" if dest == "out" else "a file name" if dest == "figure" else "a path")
            raise OptionError(f"{name}: empty path (an unset variable?); give {what}")


def _one_line_warning(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                      file: Any = None, line: str | None = None) -> None:
    text = " ".join(str(message).split())
    print(f"ofdr: warning: {text}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status (2 for every input error, one line on stderr)."""
    from ofdr.errors import CompileNotice, ScenarioWarning

    ap = build_parser()
    with warnings.catch_warnings():
        warnings.simplefilter("always", ScenarioWarning)
        warnings.simplefilter("always", CompileNotice)
        warnings.showwarning = _one_line_warning
        try:
            args, extra = ap.parse_known_args(argv)
            if extra:
                parser = ap.subparsers.choices.get(args.command, ap)  # type: ignore[attr-defined]
                raise _UsageError(_unknown_arguments(extra, parser))
        except _UsageError as err:
            print(f"ofdr: error: {err}", file=sys.stderr)
            return 2
        try:
            _check_paths(args)
            return int(args.func(args))
        except OfdrError as err:
            print(f"ofdr: error: {' '.join(str(err).split())}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print("ofdr: aborted", file=sys.stderr)
            return EXIT_INTERRUPTED
        except BrokenPipeError:
            return 0
        except (OverflowError, FloatingPointError, np.linalg.LinAlgError) as err:
            print(f"ofdr: error: numerics: {type(err).__name__} ({err}); the scenario's numbers are "
                  "out of range for float64 arithmetic: rescale its units", file=sys.stderr)
            return 2
        except OSError as err:  # every check names its path; this is the net under them
            print(f"ofdr: error: {os_error_text(err)}", file=sys.stderr)
            return 2
        except MemoryError:
            print("ofdr: error: memory: the run does not fit in memory; use fewer --iterations or a "
                  "shorter controller.horizon", file=sys.stderr)
            return 2


if __name__ == "__main__":
    sys.exit(main())
