"""The library entry point :func:`plan`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ofdr.options import PlannerOptions
from ofdr.planning.planner import Callback, Planner
from ofdr.problem.builtin import get
from ofdr.problem.scenario import Scenario
from ofdr.results.result import PlanResult, build_result


def resolve_options(scenario: Scenario, **options: Any) -> PlannerOptions:
    """Defaults, then the scenario's ``planner`` table, then the options given.

    A given ``None`` is a value (``max_step=None``: no truncation), not "not given".
    """
    return PlannerOptions.from_mapping(options, PlannerOptions.from_mapping(scenario.planner))


def plan(
    scenario: Scenario | str | Path = "paper",
    *,
    root: str | None = None,
    callback: Callback | None = None,
    **options: Any,
) -> PlanResult:
    """Plan a risk-bounded trajectory and its output-feedback controller with OFDR-RRT*.

    Parameters
    ----------
    scenario : Scenario, str or path
        A scenario, the name of a built-in one (``"paper"``, ``"paper-code"``) or a TOML file.
    root : {"measured", "prior", "stationary"}, optional
        The root belief (default: the scenario's), as ``scenario.replace(root=...)`` and the CLI's
        ``--root``.
    callback : callable, optional
        ``callback(iteration, planner)`` after every iteration; return True to stop early.
    **options
        Any field of :class:`~ofdr.options.PlannerOptions` (``mode``, ``alpha``,
        ``risk_allocation``, ``risk_bound``, ``iterations``, ``time_budget``, ``seed``, ...).
        Options a scenario sets in its ``planner`` table are its defaults.

    Returns
    -------
    PlanResult
        For a nonlinear robot with ``belief_bound = "calibrated"`` (the default) the plan whose
        beliefs cover its own flights, after up to three plans (``result.calibration`` says which).

    Raises
    ------
    OptionError, ScenarioError
        For invalid or incompatible options and invalid scenarios.
    """
    if not isinstance(scenario, Scenario):
        scenario = get(scenario)
    if root is not None:
        scenario = scenario.replace(root=root)
    return plan_options(scenario, resolve_options(scenario, **options), callback)


def plan_options(scenario: Scenario, options: PlannerOptions,
                 callback: Callback | None = None) -> PlanResult:
    """:func:`plan` with the options already resolved: one plan, or for a nonlinear robot the
    calibrated plans (:func:`ofdr.montecarlo.calibration.calibrated_plan`)."""
    # lazy: start-up time (the Monte Carlo flights; calibrated nonlinear plans only)
    from ofdr.montecarlo.calibration import calibrated_plan

    def run_once(o: PlannerOptions) -> PlanResult:
        planner = Planner(scenario, o)
        planner.run(callback)
        return build_result(planner)

    return calibrated_plan(scenario, options, run_once)
