"""Planning from a command: one plan with its progress bar, Ctrl-C and the time limit estimated from
its measured rate; the estimates ``ofdr run`` checks (replanning, episodes) against the same limit."""

from __future__ import annotations

import sys
import time
from typing import Any

from ofdr.cli.common import _bar, _mark_ready, _step, _Stopper
from ofdr.errors import OptionError
from ofdr.text import duration_text

#: Longest a plan may be estimated to take (from its measured rate) before ``--force`` is needed.
PLAN_TIME_LIMIT_S = 3600.0

#: Seconds of planning the rate is measured over before the estimate is made.
PLAN_PROBE_S = 1.0


def _run_plan(scenario: Any, opts: dict[str, Any], quiet: bool, label: str = "", force: bool = False) -> Any:
    """Plan; a plan estimated (from its rate over the first second) to take longer than
    :data:`PLAN_TIME_LIMIT_S` stops with an :class:`OptionError` naming ``--iterations``, unless
    ``force`` or a ``time_budget`` within the limit bounds it."""
    # lazy: start-up time (the planner, its beliefs and risk checks; the calibration's Monte Carlo)
    from ofdr.api import resolve_options
    from ofdr.montecarlo.calibration import calibrated_plan

    options = resolve_options(scenario, **opts)
    name = f"{scenario.name}{f', {label}' if label else ''}"
    rounds = [0]

    def run_once(o: Any) -> Any:
        rounds[0] += 1
        again = f" again, beliefs x{o.inflation:.3g} (round {rounds[0]})" if rounds[0] > 1 else ""
        return _plan_once(scenario, o, quiet, name + again, label, force)

    return calibrated_plan(scenario, options, run_once, step=lambda text: _step(text, quiet))


def _plan_once(scenario: Any, options: Any, quiet: bool, name: str, label: str, force: bool) -> Any:
    """One plan of :func:`_run_plan` (a calibrated nonlinear plan may take several)."""
    # lazy: start-up time (the planner, its beliefs and risk checks; the result it builds)
    from ofdr.planning.planner import Planner
    from ofdr.results.result import build_result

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
