"""The nonlinear robots' sensors (shared by every model whose state starts ``(px, py, θ)``).

Stacked in this order: the position ``(px, py)`` (``position``), the heading ``θ``
(``heading``) and, for every landmark ``ℓ``, its range ``|ℓ − p|`` and bearing
``atan2(ℓy − py, ℓx − px) − θ`` (wrapped to ``[−π, π)``), plus ``H v``. A linear robot's rows are
``C x`` (``code == LINEAR``).
"""

from __future__ import annotations

import math

import numpy as np

from ofdr.problem.robots.linear import CODE as LINEAR
from ofdr.risk._jit import njit_inline, njit_leaf


@njit_inline
def wrap_angle(a: float) -> float:
    """``a`` wrapped to ``[−π, π)``."""
    x = a + math.pi
    if 0.0 <= x < 2.0 * math.pi:  # Python's x % 2π is x itself here (the same bits, no fmod call)
        return x - math.pi
    return x % (2.0 * math.pi) - math.pi


@njit_leaf
def robot_measure(code: int, ip: np.ndarray, C: np.ndarray, landmarks: np.ndarray, x: np.ndarray,
                  out: np.ndarray) -> None:
    """The robot's sensor rows ``out (p_r,) = h(x)``.

    ``ip = (position, heading)`` flags (0/1) for the nonlinear models; a linear robot reads
    ``C (p_r, n)``.
    """
    if code == LINEAR:
        for i in range(C.shape[0]):
            acc = 0.0
            for j in range(C.shape[1]):
                acc += C[i, j] * x[j]
            out[i] = acc
        return
    k = 0
    if ip[0]:
        out[0] = x[0]
        out[1] = x[1]
        k = 2
    if ip[1]:
        out[k] = x[2]
        k += 1
    for i in range(landmarks.shape[0]):
        dx, dy = landmarks[i, 0] - x[0], landmarks[i, 1] - x[1]
        out[k] = math.sqrt(dx * dx + dy * dy)
        out[k + 1] = wrap_angle(math.atan2(dy, dx) - x[2])
        k += 2


@njit_leaf
def robot_measure_jacobian(code: int, ip: np.ndarray, C: np.ndarray, landmarks: np.ndarray, x: np.ndarray,
                           out: np.ndarray) -> None:
    """``out (p_r, n) = ∂h/∂x`` at ``x``."""
    if code == LINEAR:
        for i in range(out.shape[0]):
            for j in range(out.shape[1]):
                out[i, j] = C[i, j]
        return
    for i in range(out.shape[0]):
        for j in range(out.shape[1]):
            out[i, j] = 0.0
    k = 0
    if ip[0]:
        out[0, 0] = 1.0
        out[1, 1] = 1.0
        k = 2
    if ip[1]:
        out[k, 2] = 1.0
        k += 1
    for i in range(landmarks.shape[0]):
        dx, dy = landmarks[i, 0] - x[0], landmarks[i, 1] - x[1]
        r2 = max(dx * dx + dy * dy, 1e-24)
        r = math.sqrt(r2)
        out[k, 0] = -dx / r
        out[k, 1] = -dy / r
        out[k + 1, 0] = dy / r2
        out[k + 1, 1] = -dx / r2
        out[k + 1, 2] = -1.0
        k += 2
