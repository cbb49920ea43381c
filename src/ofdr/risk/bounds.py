"""Risk bounds of one obstacle (or face) and the tightening factor, per mode (DESIGN §4).

For a face value ``s`` with mean ``μ_s`` and std ``σ_s`` and ``d = μ_s / σ_s``: ``det`` 0 or 1, ``cc``
``Φ(−d)`` (exact for Gaussians), ``dr`` ``1 / (1 + d²)`` (Cantelli, exact over all laws with these
moments). For ``dr`` the exact bound of a whole convex polytope is ``1 / (1 + d_C²)``, ``d_C`` the
Mahalanobis distance to it.
"""

from __future__ import annotations

import numpy as np

MODES = ("det", "cc", "dr")
ALLOCATIONS = ("optimal", "uniform", "per-obstacle")
BOUNDS = ("face", "polytope")


def tightening(mode: str, alpha: np.ndarray | float) -> np.ndarray:
    """Tightening factor ``κ(α)``: the face must hold with margin ``κ σ``.

    ``det``: 0; ``cc``: ``Φ⁻¹(1 − α)``; ``dr``: ``sqrt((1 − α) / α)``.
    """
    a = np.asarray(alpha, dtype=float)
    if mode == "det":
        return np.zeros_like(a)
    if mode == "cc":
        from scipy.special import ndtri  # lazy: scipy.special is slow to import

        return -ndtri(a)  # = Φ⁻¹(1 − α), exact also for tiny α
    if mode == "dr":
        return np.sqrt((1.0 - a) / a)
    raise ValueError(f"unknown mode {mode!r}")


def risk_from_distance(mode: str, d: np.ndarray) -> np.ndarray:
    """Risk bound of a half-space (or, for ``dr``, a polytope) at standardised distance ``d``."""
    d = np.asarray(d, dtype=float)
    if mode == "det":
        return (d < 0).astype(float)
    if mode == "cc":
        from scipy.special import ndtr

        return ndtr(-d)
    if mode == "dr":
        # 1 / (1 + d²) for d > 0, and 1 for d <= 0 (where max(d, 0) = 0).
        dpos = np.maximum(d, 0.0)
        return 1.0 / (1.0 + dpos * dpos)
    raise ValueError(f"unknown mode {mode!r}")
