"""The differential drive: state ``(px, py, θ)``, input the wheel speeds ``(ω_l, ω_r)`` (rad/s),
wheel radius ``r``, track (distance between the wheels) ``b``::

    v = r (ω_l + ω_r) / 2,  ω = r (ω_r − ω_l) / b,
    px⁺ = px + dt v cos θ,  py⁺ = py + dt v sin θ,  θ⁺ = θ + dt ω

The inputs are what its motor controllers take, so the limit ``|ω_l|, |ω_r| <= wheel_speed_max``
couples speed and turn rate the way the robot does (turning in place leaves no speed), which a
unicycle's separate ``v_max``/``omega_max`` box does not.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from ofdr.problem.robots.nonlinear import NonlinearRobot, length, limit, register_model, reset_jacobians
from ofdr.risk._jit import njit_leaf

CODE = 3


@njit_leaf
def step(fp: np.ndarray, x: np.ndarray, u: np.ndarray, out: np.ndarray) -> None:
    """``out = f(x, u)``; ``fp = (dt, r, b)``."""
    dt, r, b = fp[0], fp[1], fp[2]
    v = 0.5 * r * (u[0] + u[1])
    w = r * (u[1] - u[0]) / b
    c, s = math.cos(x[2]), math.sin(x[2])
    out[0] = x[0] + dt * v * c
    out[1] = x[1] + dt * v * s
    out[2] = x[2] + dt * w


@njit_leaf
def jacobians(fp: np.ndarray, x: np.ndarray, u: np.ndarray, Ax: np.ndarray, Bu: np.ndarray) -> None:
    """``Ax = ∂f/∂x``, ``Bu = ∂f/∂u`` at ``(x, u)``, in place."""
    dt, r, b = fp[0], fp[1], fp[2]
    reset_jacobians(Ax, Bu)
    v = 0.5 * r * (u[0] + u[1])
    c, s = math.cos(x[2]), math.sin(x[2])
    Ax[0, 2] = -dt * v * s
    Ax[1, 2] = dt * v * c
    Bu[0, 0] = Bu[0, 1] = 0.5 * dt * r * c
    Bu[1, 0] = Bu[1, 1] = 0.5 * dt * r * s
    Bu[2, 0] = -dt * r / b
    Bu[2, 1] = dt * r / b


@njit_leaf
def first_guess(fp: np.ndarray, x: np.ndarray, err: float, dist: float, left: float, T: int,
                ulo: np.ndarray, uhi: np.ndarray, u: np.ndarray) -> None:
    """The unicycle's guess (turn toward the target, cover ``dist`` in ``left``) in wheel speeds,
    both scaled down together when one exceeds its limit (the curvature, not the speed, is kept)."""
    dt, r, b = fp[0], fp[1], fp[2]
    w = err / max(dt * max(T / 3.0, 1.0), dt)
    v = dist * math.cos(err) / left
    ul = (v - 0.5 * b * w) / r
    ur = (v + 0.5 * b * w) / r
    scale = 1.0
    if ul > uhi[0]:
        scale = min(scale, uhi[0] / ul)
    elif ul < ulo[0]:
        scale = min(scale, ulo[0] / ul)
    if ur > uhi[1]:
        scale = min(scale, uhi[1] / ur)
    elif ur < ulo[1]:
        scale = min(scale, ulo[1] / ur)
    u[0] = scale * ul
    u[1] = scale * ur


@register_model
@dataclass(frozen=True, eq=False)
class DiffDrive(NonlinearRobot):
    """A differential-drive robot (see the module). ``wheel_radius`` ``r`` and ``track`` ``b`` in
    m; ``wheel_speed_max`` rad/s (``inf``: none)."""

    model: ClassVar[str] = "diffdrive"
    code: ClassVar[int] = CODE
    state_names: ClassVar[tuple[str, ...]] = ("px", "py", "theta")
    input_names: ClassVar[tuple[str, ...]] = ("omega_l", "omega_r")
    parameters: ClassVar[tuple[str, ...]] = ("wheel_radius", "track", "wheel_speed_max")

    wheel_radius: float = 0.05
    track: float = 0.3
    wheel_speed_max: float = math.inf

    def checked_parameters(self) -> dict[str, Any]:
        return {"wheel_radius": length("wheel_radius", self.wheel_radius),
                "track": length("track", self.track),
                "wheel_speed_max": limit("wheel_speed_max", self.wheel_speed_max)}

    @property
    def input_high(self) -> np.ndarray:
        return np.array([self.wheel_speed_max, self.wheel_speed_max])

    @property
    def fp(self) -> np.ndarray:
        return np.array([self.dt, self.wheel_radius, self.track])

    @property
    def speed_limits(self) -> tuple[float, float]:
        """The largest forward speed (m/s) and turn rate (rad/s) the wheel limit allows."""
        r, b, w = self.wheel_radius, self.track, self.wheel_speed_max
        return r * w, 2.0 * r * w / b
