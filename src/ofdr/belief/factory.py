"""The one place that picks a robot's belief propagator (docs/code-map.md lists the others that ask
which robot)."""

from __future__ import annotations

from ofdr.belief.linear import LinearPropagator
from ofdr.belief.nonlinear.propagator import NonlinearPropagator
from ofdr.errors import OptionError
from ofdr.problem.scenario import Scenario


def propagator_for(scenario: Scenario, estimator: str = "ekf", edge_cost: str = "length",
                   inflation: float = 1.0) -> LinearPropagator | NonlinearPropagator:
    """The scenario's belief model: a linear robot's Kalman filter + LQR, propagated exactly
    (:class:`~ofdr.belief.linear.LinearPropagator`), or for a nonlinear model the EKF/UKF about iLQR
    nominals (:class:`~ofdr.belief.nonlinear.NonlinearPropagator`, ``estimator`` ``"ekf"`` or
    ``"ukf"``, its covariances multiplied by ``inflation``; a linear robot's beliefs are exact and
    ignore it).

    Raises
    ------
    OptionError
        ``edge_cost = "lqg"`` with a nonlinear robot (its covariance part is cached per depth, which
        only a linear robot's beliefs allow).
    """
    if scenario.robot.nonlinear is None:
        return LinearPropagator(scenario)
    if edge_cost == "lqg":
        raise OptionError("edge_cost: 'lqg' is for linear robots (its covariance part is cached per "
                          "depth); use edge_cost 'length' with a nonlinear robot")
    return NonlinearPropagator(scenario, estimator=estimator, inflation=inflation)
