"""The interface every robot gives the rest of ofdr (:class:`Robot`).

A robot is a *type*: :class:`~ofdr.problem.robots.linear.RobotModel` (``x⁺ = A x + B u + G w``)
and the nonlinear models (:class:`~ofdr.problem.robots.nonlinear.NonlinearRobot` and its
subclasses, one module each) implement the members below; the scenario, the state model and the
file formats call them and never ask which robot they hold. The compiled kernels dispatch on
:attr:`Robot.code` in one place, :mod:`ofdr.problem.robots.kernels`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

if TYPE_CHECKING:
    from ofdr.problem.robots.nonlinear import NonlinearRobot


class Robot:
    """What a robot provides: sizes, noise, its reference linearisation, checks and its tables.

    Attributes (set by every implementation)
    ----------------------------------------
    model : str
        The ``[robot] model`` name (``"linear"``, ``"unicycle"``, ...).
    code : int
        The kernels' code of the model (:mod:`ofdr.problem.robots.kernels`).
    G : numpy.ndarray, shape (n, q)
    W : numpy.ndarray, shape (q, q)
    V : numpy.ndarray, shape (r, r)
    H : numpy.ndarray, shape (p, r)
    dt : float
    position_index : tuple of int
        The two state indices holding the planar position.
    """

    model: ClassVar[str]
    code: ClassVar[int]
    G: np.ndarray
    W: np.ndarray
    V: np.ndarray
    H: np.ndarray | None
    dt: float
    position_index: tuple[int, int]

    @property
    def n(self) -> int:
        """Number of states."""
        raise NotImplementedError

    @property
    def m(self) -> int:
        """Number of inputs."""
        raise NotImplementedError

    @property
    def p(self) -> int:
        """Number of sensor rows."""
        raise NotImplementedError

    def linearised(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(A (n, n), B (n, m), C (p, n))``: the model's Jacobians at ``x`` and zero input (a
        linear robot's own matrices)."""
        raise NotImplementedError

    @property
    def nonlinear(self) -> NonlinearRobot | None:
        """The robot as the nonlinear kernels take it (``None`` for a linear robot: its matrices
        are the whole model, and beliefs are propagated exactly)."""
        raise NotImplementedError

    def nearest_metric(self, controller: Any) -> np.ndarray:
        """The weight ``M (n, n)`` of the planner's distance ``(x − s)ᵀ M (x − s)`` from a node to a
        sample under this steering law (``controller``: the scenario's LQR weights)."""
        raise NotImplementedError

    def observability_warning(self) -> str | None:
        """Why the sensors cannot locate the position (a :class:`~ofdr.errors.ScenarioWarning`'s
        text), or ``None``."""
        raise NotImplementedError

    def check_start(self, root: str, start_mean: np.ndarray, controller: Any) -> None:
        """Refuse a start or steering law this robot cannot plan from (a
        :class:`~ofdr.errors.ScenarioError` naming the field)."""
        raise NotImplementedError

    def to_dict(self) -> dict[str, Any]:
        """The ``[robot]``, ``[sensor]`` and ``[noise]`` tables of a scenario document."""
        raise NotImplementedError
