"""Risk bounds of one obstacle (or face) and the tightening factor, per mode (DESIGN §4).

For a face value ``s`` with mean ``μ_s`` and std ``σ_s`` and ``d = μ_s / σ_s``: ``det`` 0 or 1, ``cc``
``Φ(−d)`` (exact for Gaussians), ``dr`` ``1 / (1 + d²)`` (Cantelli, exact over all laws with these
moments). For ``dr`` the exact bound of a whole convex polytope is ``1 / (1 + d_C²)``, ``d_C`` the
Mahalanobis distance to it.
"""

from __future__ import annotations

from typing import Literal, cast, get_args

import numpy as np

from ofdr.risk._jit import njit

Mode = Literal["det", "cc", "dr"]
Allocation = Literal["optimal", "uniform", "per-obstacle"]
Bound = Literal["auto", "face", "polytope", "union"]
Walls = Literal["mean", "risk"]
MODES: tuple[str, ...] = get_args(Mode)
ALLOCATIONS: tuple[str, ...] = get_args(Allocation)
BOUNDS: tuple[str, ...] = get_args(Bound)
WALLS: tuple[str, ...] = get_args(Walls)


def tightening(mode: str, alpha: np.ndarray | float) -> np.ndarray:
    """Tightening factor ``κ(α)``: the face must hold with margin ``κ σ``.

    ``det``: 0; ``cc``: ``Φ⁻¹(1 − α)``; ``dr``: ``sqrt((1 − α) / α)``.
    """
    a = np.asarray(alpha, dtype=float)
    if mode == "det":
        return np.zeros_like(a)
    if mode == "cc":
        from scipy.special import ndtri  # lazy: scipy.special is slow to import

        return cast(np.ndarray, -ndtri(a))  # = Φ⁻¹(1 − α), exact also for tiny α
    if mode == "dr":
        return cast(np.ndarray, np.sqrt((1.0 - a) / a))
    raise ValueError(f"unknown mode {mode!r}")


def risk_from_distance(mode: str, d: np.ndarray) -> np.ndarray:
    """Risk bound of a half-space (or, for ``dr``, a polytope) at standardised distance ``d``."""
    d = np.asarray(d, dtype=float)
    if mode == "det":
        return (d < 0).astype(float)
    if mode == "cc":
        from scipy.special import ndtr

        return cast(np.ndarray, ndtr(-d))
    if mode == "dr":
        # 1 / (1 + d²) for d > 0, and 1 for d <= 0 (where max(d, 0) = 0).
        dpos = np.maximum(d, 0.0)
        return cast(np.ndarray, 1.0 / (1.0 + dpos * dpos))
    raise ValueError(f"unknown mode {mode!r}")


# --------------------------------------------------------------------------- allocation
# How α is split over the obstacles of a step (DESIGN §4). This is the one home of the rule: the
# numpy check, the compiled kernel (through ALLOCATION_CODE and the scalar twins below) and the
# result reader all use it.
ALLOCATION_CODE = {name: i for i, name in enumerate(ALLOCATIONS)}
MODE_CODE = {name: i for i, name in enumerate(MODES)}

#: Smallest allocated risk: keeps the tightening factor finite where a step has no slack.
MIN_ALLOCATED = 1e-300


def obstacle_limit(allocation: str, alpha: float, n_obs: int) -> float:
    """The bound each obstacle must meet under ``uniform`` (α / n) and ``per-obstacle`` (α).

    Under ``optimal`` there is no per-obstacle limit; the value returned is α, which no single
    obstacle's bound may exceed either.
    """
    return alpha / max(n_obs, 1) if allocation == "uniform" else alpha


def step_totals(risk: np.ndarray) -> np.ndarray:
    """Each step's obstacle bounds summed in obstacle order (what the tree keeps of a face-bound
    check: the compiled check adds them in this order, so the sums are the same bits).

    Parameters
    ----------
    risk : numpy.ndarray, shape (..., n_obs)

    Returns
    -------
    numpy.ndarray, shape (...)
    """
    risk = np.asarray(risk, dtype=float)
    if risk.shape[-1] == 0:
        return np.zeros(risk.shape[:-1])
    # cumsum adds left to right (np.sum adds pairwise, which rounds differently)
    return np.array(np.cumsum(risk, axis=-1)[..., -1])


def step_ok(risk: np.ndarray, allocation: str, alpha: float) -> np.ndarray:
    """Whether each step's obstacle bounds fit the allocation.

    Parameters
    ----------
    risk : numpy.ndarray, shape (..., n_obs)
        Risk bound of every obstacle at each step.

    Returns
    -------
    numpy.ndarray of bool, shape (...)
        ``optimal``: ``Σ_i r_i <= α``; otherwise ``r_i <=`` :func:`obstacle_limit` for every ``i``.
    """
    risk = np.asarray(risk, dtype=float)
    if risk.shape[-1] == 0:
        return np.ones(risk.shape[:-1], bool)
    if allocation == "optimal":
        return cast(np.ndarray, risk.sum(axis=-1) <= alpha)
    return cast(np.ndarray, risk.max(axis=-1) <= obstacle_limit(allocation, alpha, risk.shape[-1]))


def allocated(risk: np.ndarray, allocation: str, alpha: float) -> np.ndarray:
    """The risk ``α_i`` each obstacle is given at each step, shape like ``risk`` ``(..., n_obs)``.

    ``optimal``: the obstacle's bound plus an equal share of the step's unused risk,
    ``α_i = r_i + (α − Σ r) / n`` clipped to ``[MIN_ALLOCATED, α]`` (sums to α on a feasible step);
    ``uniform``: α / n; ``per-obstacle``: α. The segment test inflates each obstacle by the margin
    of its ``α_i``, and the Monte Carlo check compares each obstacle's empirical rate with it.
    """
    risk = np.asarray(risk, dtype=float)
    n = risk.shape[-1]
    if allocation != "optimal":
        return np.full_like(risk, obstacle_limit(allocation, alpha, n))
    slack = (alpha - risk.sum(axis=-1)) / max(n, 1)
    return cast(np.ndarray, np.clip(risk + slack[..., None], MIN_ALLOCATED, alpha))


@njit
def step_ok_scalar(total: float, worst: float, allocation: int, alpha: float, limit: float) -> bool:
    """:func:`step_ok` of one step from its summed and largest bound (for compiled loops).

    ``allocation`` is :data:`ALLOCATION_CODE` of the rule; ``limit`` its :func:`obstacle_limit`.
    """
    return total <= alpha if allocation == 0 else worst <= limit


@njit
def allocated_scalar(r: float, total: float, n_obs: int, allocation: int, alpha: float,
                     limit: float) -> float:
    """:func:`allocated` of one obstacle at one step (for compiled loops)."""
    if allocation != 0:
        return limit
    a = r + (alpha - total) / n_obs
    return min(max(a, MIN_ALLOCATED), alpha)
