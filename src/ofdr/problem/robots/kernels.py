"""The robots' compiled kernels joined by model code: the one place the kernels ask which robot.

Every kernel of :mod:`ofdr.belief.nonlinear` and the Monte Carlo calls these with the robot's
``code`` (a model's :attr:`~ofdr.problem.robots.base.Robot.code`); each branch calls the model's
own kernel. A model added in a module of its own joins here: its code in :data:`CODES` and one
branch per kernel (numba compiles one loop for every robot this way, instead of one per robot
type).
"""

from __future__ import annotations

import numpy as np

import ofdr.problem.robots.bicycle as bicycle
import ofdr.problem.robots.diffdrive as diffdrive
import ofdr.problem.robots.unicycle as unicycle
from ofdr.problem.robots.linear import CODE as LINEAR
from ofdr.problem.robots.linear import linear_jacobians, linear_step
from ofdr.risk._jit import njit_leaf

#: Every code the kernels below know (the linear robot and each model's).
CODES = (LINEAR, unicycle.CODE, bicycle.CODE, diffdrive.CODE)


@njit_leaf
def known_code(code: int) -> bool:
    """Whether ``code`` is one of :data:`CODES`."""
    known = False
    for c in CODES:
        known = known or code == c
    return known


@njit_leaf
def robot_step_known(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, x: np.ndarray, u: np.ndarray,
                     out: np.ndarray) -> None:
    """:func:`robot_step` for a code already checked (:func:`known_code`): no raise, so that a
    ``prange`` loop calling it keeps one exit and runs in parallel (``ofdr.montecarlo.rollouts``)."""
    if code == unicycle.CODE:
        unicycle.step(fp, x, u, out)
    elif code == bicycle.CODE:
        bicycle.step(fp, x, u, out)
    elif code == diffdrive.CODE:
        diffdrive.step(fp, x, u, out)
    else:
        linear_step(A, B, x, u, out)


@njit_leaf
def robot_jacobians_known(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, x: np.ndarray,
                          u: np.ndarray, Ax: np.ndarray, Bu: np.ndarray) -> None:
    """:func:`robot_jacobians` for a code already checked (:func:`known_code`), without a raise."""
    if code == unicycle.CODE:
        unicycle.jacobians(fp, x, u, Ax, Bu)
    elif code == bicycle.CODE:
        bicycle.jacobians(fp, x, u, Ax, Bu)
    elif code == diffdrive.CODE:
        diffdrive.jacobians(fp, x, u, Ax, Bu)
    else:
        linear_jacobians(A, B, Ax, Bu)


@njit_leaf
def robot_step(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, x: np.ndarray, u: np.ndarray,
               out: np.ndarray) -> None:
    """One step of the robot's mean dynamics, ``out = f(x, u)`` (no noise).

    Parameters
    ----------
    code : int
        The model's code (``LINEAR`` = 0 reads ``A``, ``B``).
    fp : numpy.ndarray
        The model's parameter vector ``(dt, ...)``.
    A, B : numpy.ndarray, shapes (n, n), (n, m)
        The linear robot's matrices (read only when ``code == LINEAR``).
    x : numpy.ndarray, shape (n,)
    u : numpy.ndarray, shape (m,)
    out : numpy.ndarray, shape (n,)
    """
    if not known_code(code):  # a model registered without its branch: an error, not another's motion
        raise ValueError("robot_step: unknown robot code (add the model's branch)")
    robot_step_known(code, fp, A, B, x, u, out)


@njit_leaf
def robot_jacobians(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, x: np.ndarray, u: np.ndarray,
                    Ax: np.ndarray, Bu: np.ndarray) -> None:
    """``Ax = ∂f/∂x`` (n, n) and ``Bu = ∂f/∂u`` (n, m) at ``(x, u)``, written in place."""
    if not known_code(code):
        raise ValueError("robot_jacobians: unknown robot code (add the model's branch)")
    robot_jacobians_known(code, fp, A, B, x, u, Ax, Bu)


@njit_leaf
def robot_first_guess(code: int, fp: np.ndarray, x: np.ndarray, err: float, dist: float, left: float,
                      T: int, ulo: np.ndarray, uhi: np.ndarray, u: np.ndarray) -> None:
    """The steering's first guess of one step's input ``u (m,)``: from state ``x``, a target
    ``dist`` away at heading error ``err``, ``left`` seconds to go in an edge of ``T`` steps."""
    if code == unicycle.CODE:
        unicycle.first_guess(fp, x, err, dist, left, T, ulo, uhi, u)
    elif code == bicycle.CODE:
        bicycle.first_guess(fp, x, err, dist, left, T, ulo, uhi, u)
    elif code == diffdrive.CODE:
        diffdrive.first_guess(fp, x, err, dist, left, T, ulo, uhi, u)
    else:  # a model registered without its first guess here
        raise ValueError("robot_first_guess: unknown robot code (add the model's first guess)")
