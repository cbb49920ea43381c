"""``ofdr.run``: plan once, fly many episodes in closed loop, replan, summarise."""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ofdr import __version__
from ofdr.api import plan_options, resolve_options
from ofdr.errors import OptionError, ScenarioError
from ofdr.options import PlannerOptions
from ofdr.problem.builtin import BUILTIN, get
from ofdr.problem.checks import os_error_text
from ofdr.problem.files import (
    RUN_TABLE,  # noqa: F401  (re-exported: where the [run] table is read from)
    read_scenario_file,
)
from ofdr.problem.scenario import Scenario
from ofdr.results.result import PlanResult
from ofdr.run.episode import EpisodeRecord, RunContext, wilson
from ofdr.run.replan import KEPT_OLD_REASONS
from ofdr.run.settings import RunSettings


def kept_old_by_reason(replans: list[dict[str, Any]]) -> dict[str, int]:
    """How many replans kept the old plan, per reason (:data:`~ofdr.run.replan.KEPT_OLD_REASONS`
    order; reasons that did not occur left out; ``unknown`` for records without one)."""
    counts: dict[str, int] = {}
    for r in replans:
        if not r["found"]:
            key = r.get("reason") or "unknown"
            counts[key] = counts.get(key, 0) + 1
    order = [*KEPT_OLD_REASONS, "unknown"]
    return {k: counts[k] for k in sorted(counts, key=lambda k: order.index(k) if k in order else len(order))}


def kept_old_note(summary: Mapping[str, Any]) -> str:
    """One line for the terminal: how many replans kept the old plan and why ("" if none did).

    ``"12 of 40 replans (30 %) kept the old plan: 10 goal-not-reached (…), 2 invalid-belief (…)"``.
    """
    kept = int(summary.get("replans_kept_old") or 0)
    if not kept:
        return ""
    total = kept + int(summary.get("replans_found") or 0)
    why = ", ".join(f"{n} {k} ({KEPT_OLD_REASONS.get(k, 'reason not recorded')})"
                    for k, n in summary.get("replans_kept_old_by_reason", {}).items())
    return f"{kept} of {total} replans ({kept / total:.0%}) kept the old plan: {why}"


class RunError(OptionError):
    """A run cannot start (e.g. the initial plan reaches no goal: there is nothing to fly)."""


def load_run_scenario(source: str | Path | Scenario) -> tuple[Scenario, dict[str, Any]]:
    """A scenario and its ``[run]`` table (empty for built-in scenarios and files without one).

    A scenario file may hold a ``[run]`` table of :class:`RunSettings` keys; the rest of the file is
    the scenario, read as ``ofdr plan`` reads it.

    Raises
    ------
    ScenarioError
        As :func:`ofdr.problem.builtin.get`, naming the file.
    """
    if isinstance(source, Scenario):
        return source, {}
    if isinstance(source, str) and source in BUILTIN:
        return get(source), {}
    p = Path(source)
    try:
        is_file = p.is_file()
    except OSError as err:  # a name too long, ...
        raise ScenarioError(f"scenario file {os_error_text(err, p)}") from None
    if p.suffix.lower() != ".toml" or not is_file:
        return get(source), {}  # the error message of ofdr plan
    return read_scenario_file(p)


@dataclass(eq=False)
class RunResult:
    """The outcome of ``ofdr run``: the initial plan, every finished episode, the summary.

    Attributes
    ----------
    scenario : Scenario
    options : PlannerOptions
        The initial plan's options.
    settings : RunSettings
    initial : PlanResult
    episodes : list of EpisodeRecord
        The finished episodes, in order (after an interruption, fewer than ``settings.episodes``).
    interrupted : bool
    elapsed_s : float
    run_id : str
    """

    scenario: Scenario
    options: PlannerOptions
    settings: RunSettings
    initial: PlanResult
    episodes: list[EpisodeRecord]
    interrupted: bool = False
    elapsed_s: float = 0.0
    run_id: str = field(default_factory=lambda: uuid.uuid4().hex)

    @property
    def dt(self) -> float:
        return self.scenario.robot.dt

    @property
    def traced(self) -> EpisodeRecord | None:
        """The episode whose step-by-step trace was kept (for the animation), if any."""
        return next((e for e in self.episodes if e.trace is not None), None)

    def summary(self) -> dict[str, Any]:
        """Rates with 95 % Wilson intervals, lengths, times and replanning compute over episodes."""
        eps = self.episodes
        n = len(eps)
        path = self.initial.path
        assert path is not None
        out: dict[str, Any] = {"episodes": n, "alpha": self.options.alpha,
                               "planned_max_step_risk": float(path.risk.max())}
        if n == 0:
            return out
        succ = sum(e.success for e in eps)
        coll = sum(e.collided for e in eps)
        goal = sum(e.reached_goal for e in eps)
        steps = np.array([e.steps for e in eps])
        inside_total = sum(len(e.inside_steps) for e in eps)
        # Per step index: P(inside at step t) over the episodes still flying at t.
        T_max = int(steps.max())
        flying = np.array([(steps >= t).sum() for t in range(T_max + 1)])
        inside_t = np.zeros(T_max + 1, dtype=int)
        for e in eps:
            inside_t[e.inside_steps] += 1
        ok = flying >= max(1, n // 2)
        rate_t = np.where(ok, inside_t / np.maximum(flying, 1), 0.0)
        tw = int(np.argmax(rate_t))
        ttg = [e.goal_step * self.dt for e in eps if e.goal_step is not None]
        rp = [r for e in eps for r in e.replans]
        ps = np.array([r["planning_s"] for r in rp]) if rp else np.zeros(0)
        out.update({
            "success_rate": succ / n, "success_ci": list(wilson(succ, n)),
            "collision_rate": coll / n, "collision_ci": list(wilson(coll, n)),
            "goal_rate": goal / n, "goal_ci": list(wilson(goal, n)),
            "left_workspace_rate": sum(e.left_workspace for e in eps) / n,
            "step_collision_rate": inside_total / max(int(steps.sum()) + n, 1),
            "step_collision_ci": list(wilson(inside_total, int(steps.sum()) + n)),
            "worst_step": tw, "worst_step_rate": float(rate_t[tw]),
            "worst_step_ci": list(wilson(int(inside_t[tw]), int(flying[tw]))),
            "path_length_mean": float(np.mean([e.path_length for e in eps])),
            "path_length_median": float(np.median([e.path_length for e in eps])),
            "time_to_goal_mean": float(np.mean(ttg)) if ttg else None,
            "time_to_goal_median": float(np.median(ttg)) if ttg else None,
            "steps_mean": float(steps.mean()),
            "min_clearance_median": float(np.median([e.min_clearance for e in eps])),
            "replans_per_episode": len(rp) / n,
            "replans_found": sum(r["found"] for r in rp),
            "replans_kept_old": sum(not r["found"] for r in rp),
            "replans_kept_old_by_reason": kept_old_by_reason(rp),
            "planning_s_per_replan_mean": float(ps.mean()) if ps.size else None,
            "planning_s_per_replan_median": float(np.median(ps)) if ps.size else None,
            "planning_s_per_replan_p95": float(np.quantile(ps, 0.95)) if ps.size else None,
            "planning_s_per_replan_max": float(ps.max()) if ps.size else None,
        })
        return out

    def kept_old_note(self) -> str:
        """:func:`kept_old_note` of this run's summary."""
        return kept_old_note(self.summary())

    def to_dict(self) -> dict[str, Any]:
        """The ``run.json`` document."""
        path = self.initial.path
        assert path is not None
        return {
            "ofdr_version": __version__, "run_id": self.run_id, "scenario": self.scenario.name,
            "seed": self.settings.seed, "settings": self.settings.to_dict(),
            "options": self.options.to_dict(), "interrupted": self.interrupted,
            "episodes_asked": self.settings.episodes, "episodes_done": len(self.episodes),
            "elapsed_s": self.elapsed_s, "dt": self.dt,
            "initial_plan": {"run_id": self.initial.run_id, "cost": path.cost, "steps": path.steps,
                             "planning_s": self.initial.planning_s,
                             "max_step_risk": float(path.risk.max()),
                             "mean": path.mean[:, list(self.initial.model.position_index)].tolist()},
            "summary": self.summary(),
            "episodes": [e.to_dict(self.dt) for e in self.episodes],
        }


def _settings(values: Mapping[str, Any], table: Mapping[str, Any], where: str) -> RunSettings:
    base = RunSettings.from_mapping(table, where=where) if table else None
    return RunSettings.from_mapping(values, base)


def run(
    scenario: Scenario | str | Path = "crossing",
    *,
    episodes: int | None = None,
    replan: str | None = None,
    replan_budget: float | None | str = "default",
    replan_iterations: int | None | str = "default",
    noise: str | None = None,
    seed: int | None = None,
    obstacle_velocity_error: float | None = None,
    dropout: tuple[float, float] | None | str = "default",
    max_steps: int | None | str = "default",
    root: str | None = None,
    trace: int | None = 0,
    initial: PlanResult | None = None,
    progress: Callable[[int, int], bool | None] | None = None,
    **planner_options: Any,
) -> RunResult:
    """Plan once, then fly ``episodes`` episodes of the plan in closed loop, replanning as told.

    Parameters
    ----------
    scenario : Scenario, str or path
        A scenario, a built-in name or a TOML file (whose ``[run]`` table gives defaults for the
        settings below).
    episodes, replan, replan_budget, replan_iterations, noise, seed : see RunSettings
    obstacle_velocity_error, dropout, max_steps : see RunSettings
        :class:`~ofdr.run.settings.RunSettings` (left out: the file's ``[run]`` table, then the
        defaults).
    root : str, optional
        The initial plan's root belief (as ``ofdr.plan``).
    trace : int or None
        Index of the episode whose step-by-step :class:`~ofdr.run.episode.Trace` is kept (for the
        animation); None keeps none.
    initial : PlanResult, optional
        Fly this plan instead of planning (its scenario must be ``scenario``).
    progress : callable, optional
        ``progress(episodes_done, episodes)`` after every episode; True stops the run (marked
        interrupted, the finished episodes kept).
    **planner_options
        :class:`~ofdr.options.PlannerOptions` of the initial plan (``mode``, ``iterations``,
        ``seed`` is the *planner's* seed here: pass it as ``plan_seed``).

    Returns
    -------
    RunResult

    Raises
    ------
    OptionError, ScenarioError
        Bad settings or options (naming the field), or an initial plan without a path (RunError).
    """
    sc, table = load_run_scenario(scenario)
    if root is not None:
        sc = sc.replace(root=root)
    given: dict[str, Any] = {k: v for k, v in {
        "episodes": episodes, "replan": replan, "noise": noise, "seed": seed,
        "obstacle_velocity_error": obstacle_velocity_error}.items() if v is not None}
    for k, v in (("replan_budget", replan_budget), ("replan_iterations", replan_iterations),
                 ("dropout", dropout), ("max_steps", max_steps)):
        if not (isinstance(v, str) and v == "default"):
            given[k] = v
    settings = _settings(given, table, "run")
    if "seed" in planner_options:
        raise OptionError("seed: ofdr.run's seed is the episodes' seed; give the initial plan's planner "
                          "seed as plan_seed=")
    if "plan_seed" in planner_options:
        planner_options["seed"] = planner_options.pop("plan_seed")
    options = resolve_options(sc, **planner_options)
    if initial is None:
        initial = plan_options(sc, options)
    return fly(sc, options, initial, settings, trace=trace, progress=progress)


def fly(scenario: Scenario, options: PlannerOptions, initial: PlanResult, settings: RunSettings, *,
        trace: int | None = 0, progress: Callable[[int, int], bool | None] | None = None) -> RunResult:
    """Fly the episodes of a run from a finished initial plan (see :func:`run`).

    Ctrl-C (:class:`KeyboardInterrupt`) or ``progress`` returning True stops after the episodes
    finished so far, which are kept; the result is marked interrupted.
    """
    if initial.path is None:
        raise RunError(f"initial plan: no path to the goal ({initial.message or 'none found'}); "
                       "nothing to fly — plan longer (--iterations) or change the scenario")
    if initial.interrupted:
        raise RunError("initial plan: interrupted before the run started")
    t0 = time.perf_counter()
    # Replans keep the initial plan's belief inflation (calibrated once, for the initial plan).
    options = replace(options, inflation=initial.options.inflation)
    ctx = RunContext(scenario, options, initial, settings)
    done: list[EpisodeRecord] = []
    interrupted = False
    try:
        for i in range(settings.episodes):
            done.append(ctx.fly(i, keep_trace=trace is not None and i == trace))
            if progress is not None and progress(len(done), settings.episodes):
                interrupted = len(done) < settings.episodes
                break
    except KeyboardInterrupt:
        interrupted = True
    return RunResult(scenario, options, settings, initial, done, interrupted,
                     time.perf_counter() - t0)
