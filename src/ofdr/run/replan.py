"""Replanning from the robot's current belief.

The robot's belief at step ``t`` is its estimate ``ẑ_t`` and its filter's error covariance
``S_t`` over the whole environment state ``Z = [robot; estimated obstacles]``: the obstacles'
estimates are already moved to the current time, because the same filter predicts (and, where
they are measured, corrects) them at every step. A replan is a plan of the scenario whose prior is
that belief, with ``root = "prior"`` (the measurement of step ``t`` is already in ``ẑ_t``, so the
root is not conditioned again):

* robot ``start_mean = ẑ_t[:n]``, ``start_cov = S_t[:n, :n]``;
* each estimated obstacle's ``mean``/``cov`` its block of ``ẑ_t`` / ``S_t``;
* the joint prior ``prior_cov`` is the **whole** ``S_t``, cross-covariances between robot and
  obstacles included (with relative sensors the blocks are correlated), so the new plan's beliefs
  are exactly the closed loop's from ``ẑ_t``: a replan is a scenario, planned as any other.

**Re-grow, not re-root.** The covariance of a node depends on its depth, i.e. on the root belief:
when the root's covariance changes (as it does at every step: the true ``S_t`` differs from the
planned one after a dropout, and a replan's root is conditioned on the estimate, ``Π₀ = diag(S_t,
0)``, unlike the old node's ``Π``), every belief of the old tree changes, so a re-rooted tree would
have to be re-propagated and re-checked edge by edge anyway — the cost of growing it anew — and its
edges were sampled for a root that is no longer there. So each replan grows a fresh tree from the
current belief within the replan budget, and keeps the old plan when it finds no path in time.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from dataclasses import dataclass

import numpy as np

from ofdr.belief.factory import propagator_for
from ofdr.belief.linear import LinearPropagator
from ofdr.belief.nonlinear import NonlinearPropagator
from ofdr.errors import OfdrError, ScenarioWarning
from ofdr.options import PlannerOptions
from ofdr.planning.planner import Planner
from ofdr.problem.model import StateModel
from ofdr.problem.scenario import Scenario
from ofdr.results.result import PathData, extract_path


def belief_scenario(scenario: Scenario, model: StateModel, zh: np.ndarray, S: np.ndarray) -> Scenario:
    """The scenario whose prior is the belief ``(ẑ, S)`` (``root = "prior"``, joint prior ``S``).

    Parameters
    ----------
    scenario : Scenario
        The scenario the robot flies in.
    model : StateModel
        Its environment-state model (gives each estimated obstacle's indices in ``Z``).
    zh : numpy.ndarray, shape (nz,)
        Current estimate.
    S : numpy.ndarray, shape (nz, nz)
        Current filter error covariance.

    Raises
    ------
    ScenarioError
        When the belief is no valid start (the estimate outside the workspace, inside a known
        obstacle, or within 3 standard deviations of an estimated one).
    """
    n = scenario.robot.n
    S = 0.5 * (S + S.T)
    obstacles = []
    for ob, zi in zip(scenario.obstacles, model.obstacle_z_index, strict=True):
        if zi is None:
            obstacles.append(ob)
            continue
        sl = slice(zi[0], zi[0] + ob.state_dim)
        obstacles.append(dataclasses.replace(ob, mean=zh[sl].copy(), cov=S[sl, sl].copy()))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ScenarioWarning)
        return scenario.replace(start_mean=zh[:n].copy(), start_cov=S[:n, :n].copy(),
                                obstacles=tuple(obstacles), root="prior", prior_cov=S)


def belief_propagator(scenario: Scenario, estimator: str = "ekf",
                      inflation: float = 1.0) -> LinearPropagator | NonlinearPropagator:
    """The belief propagator of a scenario from :func:`belief_scenario`: rooted at its joint prior
    (cross-covariances included) with no root update, as every scenario with ``root = "prior"``.
    A plain :class:`~ofdr.belief.linear.LinearPropagator` for a linear robot (so the planner runs
    its compiled loop), a :class:`~ofdr.belief.nonlinear.NonlinearPropagator` otherwise (its
    beliefs inflated by ``inflation``: a replan keeps the initial plan's calibrated factor)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ScenarioWarning)
        return propagator_for(scenario, estimator=estimator, inflation=inflation)


@dataclass(frozen=True, eq=False)
class Replan:
    """The outcome of one replan.

    Attributes
    ----------
    step : int
        Episode step the replan started from.
    found : bool
        A path to the goal was found (it replaces the current plan).
    path : PathData or None
    planning_s : float
        Wall time of the replan (building the problem and planning).
    nodes : int
    iterations : int
    message : str
        Why no path was found, or why the belief was no valid start.
    reason : str
        Why the old plan was kept (one of :data:`KEPT_OLD_REASONS`), ``""`` when a path was found.
    """

    step: int
    found: bool
    path: PathData | None
    planning_s: float
    nodes: int = 0
    iterations: int = 0
    message: str = ""
    reason: str = ""


#: Why a replan kept the old plan, with the words the run summary uses for each.
KEPT_OLD_REASONS: dict[str, str] = {
    "invalid-belief": "the current belief is no valid start (e.g. the estimate too near an obstacle "
                      "or outside the workspace)",
    "root-infeasible": "the current belief itself is riskier than alpha",
    "no-edge-from-root": "no edge from the current belief was feasible",
    "goal-not-reached": "the tree grew but reached no goal within the replan's iterations/budget",
}


def replan(scenario: Scenario, model: StateModel, options: PlannerOptions, zh: np.ndarray,
           S: np.ndarray, step: int, *, seed: int, budget: float | None, iterations: int) -> Replan:
    """Plan from the belief ``(ẑ, S)`` with at most ``iterations`` iterations and ``budget`` seconds.

    Parameters
    ----------
    scenario, model : Scenario, StateModel
        What the robot flies in.
    options : PlannerOptions
        The initial plan's options; ``seed``, ``iterations`` and ``time_budget`` are replaced.
    zh : numpy.ndarray, shape (nz,)
    S : numpy.ndarray, shape (nz, nz)
    step : int
        Recorded in the outcome.
    seed : int
        The replan's planner seed.
    budget : float or None
    iterations : int

    Returns
    -------
    Replan
        ``found = False`` (with the reason) when the belief is no valid start or no path was found.

    Raises
    ------
    KeyboardInterrupt
        When the replan was interrupted (Ctrl-C).
    """
    t0 = time.perf_counter()
    try:
        scen = belief_scenario(scenario, model, zh, S)
        opts = dataclasses.replace(options, seed=int(seed), iterations=int(iterations), time_budget=budget)
        planner = Planner(scen, opts, propagator=belief_propagator(scen, options.estimator,
                                                                     options.inflation))
        planner.run()
    except OfdrError as err:
        return Replan(step, False, None, time.perf_counter() - t0, message=" ".join(str(err).split()),
                      reason="invalid-belief")
    if planner.interrupted:  # Ctrl-C during the replan: the episode is not finished
        raise KeyboardInterrupt
    best = planner.best_node()
    path = extract_path(planner, best) if best is not None else None
    msg = "" if path is not None else (planner.explain() or "no path to the goal within the budget")
    reason = ("" if path is not None else "root-infeasible" if not planner.root_feasible
              else "no-edge-from-root" if planner.tree.n == 1 else "goal-not-reached")
    return Replan(step, path is not None, path, time.perf_counter() - t0, planner.tree.n,
                  int(planner.stats.iterations), msg, reason)
