"""Leaving out the obstacles that cannot matter to a step, soundly (DESIGN §12).

With many obstacles (a map's pieces) most of them lie far from a step's belief. Under moment
ambiguity the multivariate Chebyshev bound is exact: over all laws of the 2-D position with mean
``μ`` and covariance ``Σ``, ``sup P((p − μ)ᵀ Σ⁻¹ (p − μ) ≥ r²) = min(1, 2 / r²)``. Every known
obstacle whose bounding box misses the bounding box of that ``r``-σ ellipse lies outside the
ellipse, so the union of all such obstacles has worst-case probability at most ``2 / r²``, and
(worst-case probabilities being subadditive)

    worst-case P(any obstacle) <= worst-case P(any near obstacle) + 2 / r².

The union bound decides each step on the right-hand side: a step accepted with culling is
accepted without it, so culling is exact-or-conservative. ``r`` is chosen so that the tail is a
fixed share of α (:data:`CULL_SHARE`), and culling is used only where it pays: maps and other
scenarios with more than :data:`CULL_MIN_OBSTACLES` obstacles (``culling = "auto"``).

Estimated obstacles (their own random frames) are never culled.

The face bound (``det``, ``cc``, ``dr`` with ``risk_bound = "face"``) culls only maps of
axis-aligned boxes (occupancy grids): a box outside the box ``mean ± r (σx, σy)`` has an x or y
face more than ``r`` σ away, so its face bound is at most the bound at ``r`` (:func:`face_cull`),
which it is given — exact-or-conservative for every allocation. ``r`` is chosen so that left-out
boxes cannot matter: for ``per-obstacle``/``uniform`` their bound is the per-obstacle limit, for
``optimal`` all of them together take at most :data:`CULL_SHARE` of α; ``det`` looks at the
boxes containing the mean (``r = 0``).
"""

from __future__ import annotations

import math
from typing import Literal, cast, get_args

import numpy as np

from ofdr.risk.bounds import obstacle_limit, tightening

#: Share of α charged to the obstacles left out (the Chebyshev tail ``2 / r²``).
CULL_SHARE = 0.1
#: ``culling = "auto"`` culls when the union has more obstacles than this.
CULL_MIN_OBSTACLES = 64
Culling = Literal["auto", "off"]
CULLING: tuple[str, ...] = get_args(Culling)


def cull_radius(alpha: float, share: float = CULL_SHARE) -> float:
    """The radius ``r`` (standard deviations) whose 2-D Chebyshev tail ``2 / r²`` is ``share · α``."""
    return math.sqrt(2.0 / (share * alpha))


def cull_tail(r: float) -> float:
    """Worst-case probability of the 2-D position lying outside its ``r``-σ ellipse: ``min(1, 2 / r²)``."""
    return min(1.0, 2.0 / (r * r)) if r > 0 else 0.0


def culls(culling: str, n_known: int) -> bool:
    """Whether the union bound culls with this option and this many known obstacles."""
    return culling == "auto" and n_known > CULL_MIN_OBSTACLES


def face_cull(mode: str, allocation: str, alpha: float, n_obs: int) -> tuple[float, float]:
    """``(r, tail)`` of the face bound's culling: the box half-widths in σ and a left-out box's bound.

    ``tail`` is the per-obstacle limit (``per-obstacle``, ``uniform``) or ``CULL_SHARE · α / n``
    (``optimal``: all of them together at most that share), ``r`` the distance at which the mode's
    bound equals it (``κ(tail)``, so the segment margins, never above ``κ(tail)``, stay inside the
    boxes); ``det``: ``(0, 0)``.
    """

    if mode == "det":
        return 0.0, 0.0
    tail = obstacle_limit(allocation, alpha, n_obs) if allocation != "optimal" else CULL_SHARE * alpha / n_obs
    return float(tightening(mode, tail)), float(tail)


def near_obstacles(bbox: np.ndarray, frame: np.ndarray, pos: np.ndarray, cov: np.ndarray,
                   r: float) -> np.ndarray:
    """Which obstacles a belief must screen (the rule of the compiled screen, for the SDP path).

    Parameters
    ----------
    bbox : numpy.ndarray, shape (n_obs, 4)
        Each obstacle's ``(xmin, xmax, ymin, ymax)`` in its own relative coordinates.
    frame : numpy.ndarray of int, shape (n_obs,)
        0 for known obstacles (culled when far), else the estimated obstacle's frame (never culled).
    pos : numpy.ndarray, shape (n_obs, 2)
        Mean relative position seen by each obstacle.
    cov : numpy.ndarray, shape (n_obs, 2, 2)
        Covariance of each relative position.
    r : float
        Culling radius in standard deviations (``r <= 0``: every obstacle is near).

    Returns
    -------
    numpy.ndarray of bool, shape (n_obs,)
    """
    n = bbox.shape[0]
    if r <= 0:
        return np.ones(n, bool)
    hx = r * np.sqrt(np.maximum(cov[:, 0, 0], 0.0))
    hy = r * np.sqrt(np.maximum(cov[:, 1, 1], 0.0))
    px, py = pos[:, 0], pos[:, 1]
    far = (bbox[:, 0] > px + hx) | (bbox[:, 1] < px - hx) | (bbox[:, 2] > py + hy) | (bbox[:, 3] < py - hy)
    return cast(np.ndarray, ~(far & (frame == 0)))
