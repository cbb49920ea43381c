"""Robots as types: the interface, the linear robot, the nonlinear models and their kernels.

* :mod:`~ofdr.problem.robots.base`: :class:`Robot`, what every robot gives the rest of ofdr;
* :mod:`~ofdr.problem.robots.linear`: :class:`RobotModel`, ``x⁺ = A x + B u + G w``, ``y = C x + H v``;
* :mod:`~ofdr.problem.robots.nonlinear`: :class:`NonlinearRobot` (noise, sensors, tables shared by
  the models), the registry :data:`MODELS` and :func:`nonlinear_robot`;
* one module per model: :mod:`~ofdr.problem.robots.unicycle` (``(px, py, θ)``, ``(v, ω)``),
  :mod:`~ofdr.problem.robots.bicycle` (a kinematic car, ``(px, py, θ, v)``, ``(a, δ)``),
  :mod:`~ofdr.problem.robots.diffdrive` (``(px, py, θ)``, wheel speeds ``(ω_l, ω_r)``);
* :mod:`~ofdr.problem.robots.sensors`: position, heading and range–bearing sensors;
* :mod:`~ofdr.problem.robots.kernels`: the compiled step, Jacobians and first guess joined by
  model code — the one place a kernel asks which robot.

To add a model: a module like ``diffdrive.py`` (a registered :class:`NonlinearRobot` subclass
with its step, Jacobians and first guess), its code in ``kernels.CODES`` and one branch per kernel
in ``kernels.py``, its import below (docs/code-map.md).
"""

from ofdr.problem.robots.base import Robot
from ofdr.problem.robots.bicycle import MAX_STEER, Bicycle
from ofdr.problem.robots.diffdrive import DiffDrive
from ofdr.problem.robots.kernels import robot_first_guess, robot_jacobians, robot_step
from ofdr.problem.robots.linear import CODE as LINEAR
from ofdr.problem.robots.linear import RobotModel
from ofdr.problem.robots.nonlinear import (
    MODELS,
    NonlinearRobot,
    model_class,
    nonlinear_robot,
    nonlinear_robot_from_dict,
    register_model,
)
from ofdr.problem.robots.sensors import robot_measure, robot_measure_jacobian, wrap_angle
from ofdr.problem.robots.unicycle import Unicycle

__all__ = [
    "LINEAR", "MAX_STEER", "MODELS", "Bicycle", "DiffDrive", "NonlinearRobot", "Robot", "RobotModel",
    "Unicycle", "model_class", "nonlinear_robot", "nonlinear_robot_from_dict", "register_model",
    "robot_first_guess", "robot_jacobians", "robot_measure", "robot_measure_jacobian", "robot_step",
    "wrap_angle",
]
