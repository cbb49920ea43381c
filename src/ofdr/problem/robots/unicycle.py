"""The unicycle: state ``(px, py, θ)``, input ``(v, ω)``::

    px⁺ = px + dt v cos θ,  py⁺ = py + dt v sin θ,  θ⁺ = θ + dt ω
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from ofdr.problem.robots.nonlinear import NonlinearRobot, clip, limit, register_model, reset_jacobians
from ofdr.risk._jit import njit_leaf

CODE = 1


@njit_leaf
def step(fp: np.ndarray, x: np.ndarray, u: np.ndarray, out: np.ndarray) -> None:
    """``out = f(x, u)``; ``fp = (dt,)``."""
    dt = fp[0]
    c, s = math.cos(x[2]), math.sin(x[2])
    out[0] = x[0] + dt * u[0] * c
    out[1] = x[1] + dt * u[0] * s
    out[2] = x[2] + dt * u[1]


@njit_leaf
def jacobians(fp: np.ndarray, x: np.ndarray, u: np.ndarray, Ax: np.ndarray, Bu: np.ndarray) -> None:
    """``Ax = ∂f/∂x``, ``Bu = ∂f/∂u`` at ``(x, u)``, in place."""
    dt = fp[0]
    reset_jacobians(Ax, Bu)
    c, s = math.cos(x[2]), math.sin(x[2])
    Ax[0, 2] = -dt * u[0] * s
    Ax[1, 2] = dt * u[0] * c
    Bu[0, 0] = dt * c
    Bu[1, 0] = dt * s
    Bu[2, 1] = dt


@njit_leaf
def first_guess(fp: np.ndarray, x: np.ndarray, err: float, dist: float, left: float, T: int,
                ulo: np.ndarray, uhi: np.ndarray, u: np.ndarray) -> None:
    """Turn toward the target (heading error ``err``) and drive at the speed that covers ``dist``
    in the time ``left``."""
    dt = fp[0]
    u[1] = clip(err / max(dt * max(T / 3.0, 1.0), dt), ulo[1], uhi[1])
    u[0] = clip(dist * math.cos(err) / left, ulo[0], uhi[0])


@register_model
@dataclass(frozen=True, eq=False)
class Unicycle(NonlinearRobot):
    """A unicycle (see the module). ``v_max``, ``omega_max``: input limits ``|v| <= v_max`` m/s,
    ``|ω| <= omega_max`` rad/s (``inf``: none)."""

    model: ClassVar[str] = "unicycle"
    code: ClassVar[int] = CODE
    state_names: ClassVar[tuple[str, ...]] = ("px", "py", "theta")
    input_names: ClassVar[tuple[str, ...]] = ("v", "omega")
    parameters: ClassVar[tuple[str, ...]] = ("v_max", "omega_max")

    v_max: float = math.inf
    omega_max: float = math.inf

    def checked_parameters(self) -> dict[str, Any]:
        return {k: limit(k, getattr(self, k)) for k in self.parameters}

    @property
    def input_high(self) -> np.ndarray:
        return np.array([self.v_max, self.omega_max])

    @property
    def fp(self) -> np.ndarray:
        return np.array([self.dt])
