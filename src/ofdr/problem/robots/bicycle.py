"""The kinematic bicycle (a car): state ``(px, py, θ, v)``, input ``(a, δ)``, wheelbase ``L``::

    px⁺ = px + dt v cos θ,  py⁺ = py + dt v sin θ,  θ⁺ = θ + dt v tan δ / L,  v⁺ = v + dt a
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from ofdr.errors import ScenarioError
from ofdr.problem.robots.nonlinear import NonlinearRobot, clip, length, limit, register_model, reset_jacobians
from ofdr.risk._jit import njit_leaf

CODE = 2
#: Steering angles at or beyond this are refused (tan δ is unbounded at π/2).
MAX_STEER = 1.4


@njit_leaf
def step(fp: np.ndarray, x: np.ndarray, u: np.ndarray, out: np.ndarray) -> None:
    """``out = f(x, u)``; ``fp = (dt, L)``."""
    dt = fp[0]
    c, s = math.cos(x[2]), math.sin(x[2])
    v = x[3]
    out[0] = x[0] + dt * v * c
    out[1] = x[1] + dt * v * s
    out[2] = x[2] + dt * v * math.tan(u[1]) / fp[1]
    out[3] = v + dt * u[0]


@njit_leaf
def jacobians(fp: np.ndarray, x: np.ndarray, u: np.ndarray, Ax: np.ndarray, Bu: np.ndarray) -> None:
    """``Ax = ∂f/∂x``, ``Bu = ∂f/∂u`` at ``(x, u)``, in place."""
    dt = fp[0]
    reset_jacobians(Ax, Bu)
    c, s = math.cos(x[2]), math.sin(x[2])
    v, L = x[3], fp[1]
    t = math.tan(u[1])
    Ax[0, 2] = -dt * v * s
    Ax[0, 3] = dt * c
    Ax[1, 2] = dt * v * c
    Ax[1, 3] = dt * s
    Ax[2, 3] = dt * t / L
    Bu[3, 0] = dt
    Bu[2, 1] = dt * v * (1.0 + t * t) / L


@njit_leaf
def first_guess(fp: np.ndarray, x: np.ndarray, err: float, dist: float, left: float, T: int,
                ulo: np.ndarray, uhi: np.ndarray, u: np.ndarray) -> None:
    """Accelerate to the speed that covers ``dist`` in ``left`` and steer at the turn rate that
    removes the heading error ``err`` over a third of the edge."""
    dt = fp[0]
    vdes = dist * math.cos(err) / left
    u[0] = clip((vdes - x[3]) / dt, ulo[0], uhi[0])
    w = err / max(dt * max(T / 3.0, 1.0), dt)
    v = x[3] if abs(x[3]) > 1e-3 else 1e-3
    u[1] = clip(math.atan(w * fp[1] / v), ulo[1], uhi[1])


@register_model
@dataclass(frozen=True, eq=False)
class Bicycle(NonlinearRobot):
    """A kinematic bicycle (see the module). ``wheelbase`` ``L`` (m); input limits ``|a| <= a_max``
    m/s², ``|δ| <= delta_max`` rad (below :data:`MAX_STEER`)."""

    model: ClassVar[str] = "bicycle"
    code: ClassVar[int] = CODE
    state_names: ClassVar[tuple[str, ...]] = ("px", "py", "theta", "v")
    input_names: ClassVar[tuple[str, ...]] = ("a", "delta")
    parameters: ClassVar[tuple[str, ...]] = ("wheelbase", "a_max", "delta_max")

    wheelbase: float = 0.3
    a_max: float = math.inf
    delta_max: float = 1.0

    def checked_parameters(self) -> dict[str, Any]:
        a = limit("a_max", self.a_max)
        d = limit("delta_max", self.delta_max)
        if d >= MAX_STEER:
            raise ScenarioError(f"robot.delta_max: must be below {MAX_STEER} rad (tan δ is unbounded at "
                                f"π/2), got {self.delta_max!r}")
        return {"a_max": a, "delta_max": d, "wheelbase": length("wheelbase", self.wheelbase)}

    @property
    def input_high(self) -> np.ndarray:
        return np.array([self.a_max, self.delta_max])

    @property
    def fp(self) -> np.ndarray:
        return np.array([self.dt, self.wheelbase])

    def check_start(self, root: str, start_mean: np.ndarray, controller: Any) -> None:
        if root == "stationary" and start_mean[3] != 0.0:
            raise ScenarioError("root: 'stationary' means the robot waited at rest, but start.mean "
                                f"has speed {start_mean[3]:g}; start at rest or use root = \"measured\"")
