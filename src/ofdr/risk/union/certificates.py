"""Certificates: an SDP's quadratic bounds the union for every step (:func:`certified_quadratic`,
:func:`certificate_bound`, :class:`CertificatePool`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import cast

import numpy as np

from ofdr.risk._jit import njit
from ofdr.risk.union.reduction import ObstacleLike
from ofdr.risk.union.solution import UnionSolution


def certified_quadratic(solution: UnionSolution, obstacles: Sequence[ObstacleLike]) -> np.ndarray:
    """The SDP's quadratic, shifted so that it is a valid certificate to rounding error.

    The constraints of the SDP (``q >= 0`` everywhere, ``q >= 1`` on every obstacle) do not involve
    the step's moments, so any feasible ``M`` bounds the union for **every** mean and covariance:
    ``U(mu, Sigma) <= tr(M Omega(mu, Sigma))``. A solver's ``M`` meets its constraints only to its
    tolerance; adding ``c I`` with ``c`` the largest eigenvalue deficit of the constraint matrices
    (with the solver's multipliers) makes them hold exactly, at a cost of ``c (tr Sigma + |mu|² + 1)``.

    Returns
    -------
    numpy.ndarray, shape (n + 1, n + 1)
    """
    M = 0.5 * (solution.M + solution.M.T)
    n1 = M.shape[0]
    # M itself and, per obstacle, M - e eᵀ + Σ_j τ_j [[0, r_j/2], [r_jᵀ/2, -b_j]]
    # = M - e eᵀ + [[0, g/2], [gᵀ/2, -τ·b]] with g = Rᵀτ: their smallest eigenvalues in one call.
    C = np.repeat(M[None], 1 + len(obstacles), axis=0)
    for i, ((R, b), tau) in enumerate(zip(obstacles, solution.tau, strict=True)):
        g = np.asarray(R, float).T @ tau
        C[i + 1, :-1, -1] += 0.5 * g
        C[i + 1, -1, :-1] += 0.5 * g
        C[i + 1, -1, -1] -= 1.0 + float(np.asarray(b, float) @ tau)
    deficit = max(0.0, -float(np.linalg.eigvalsh(C)[:, 0].min()))
    return cast(np.ndarray, M + (deficit * (1.0 + 1e-9) + 1e-15) * np.eye(n1))


@njit
def certificate_bound(M: np.ndarray, size: int, mean: np.ndarray, cov: np.ndarray) -> float:
    """``min_k tr(M_k Omega)`` over the first ``size`` quadratics ``M (cap, n + 1, n + 1)`` with
    ``Omega = E[[xi; 1][xi; 1]^T]`` of a step with ``mean (n,)`` and ``cov (n, n)``; ``inf`` if none.

    The one implementation of the pool's test for both planner loops (so that they agree to the bit).
    """
    n = mean.shape[0]
    best = math.inf
    for k in range(size):
        acc = M[k, n, n]
        for i in range(n):
            acc += (M[k, i, n] + M[k, n, i]) * mean[i]
            for j in range(n):
                acc += M[k, i, j] * (cov[i, j] + mean[i] * mean[j])
        if acc < best:
            best = acc
    return best


@njit
def certificate_add(pool: np.ndarray, state: np.ndarray, M: np.ndarray) -> None:
    """Add the quadratic ``M`` to a pool's arrays ``pool (capacity, n + 1, n + 1)`` with
    ``state = [size, next slot]`` (:meth:`CertificatePool.add`, also called by compiled code;
    the pool's capacity is at least 1)."""
    cap = pool.shape[0]
    nxt = state[1]
    for a in range(M.shape[0]):
        for b in range(M.shape[1]):
            pool[nxt, a, b] = M[a, b]
    state[1] = (nxt + 1) % cap
    state[0] = min(state[0] + 1, cap)


class CertificatePool:
    """Quadratics from earlier SDPs, each a valid upper bound on the union at any step.

    A planner's steps are close to each other, so the quadratic that was optimal for one step is
    nearly optimal for its neighbours: evaluating the pool (``tr(M Omega)`` for each ``M``) decides
    most steps that the cheap bounds leave open, without a new SDP.

    Parameters
    ----------
    dim : int
        Dimension ``n`` of the steps' random vector.
    capacity : int
        Quadratics kept (the oldest is replaced first); 0 keeps none (every open step is solved).

    Attributes
    ----------
    M : numpy.ndarray, shape (capacity, n + 1, n + 1)
    state : numpy.ndarray of int64, shape (2,)
        ``[size, next slot]``, an array so that the compiled planner loop sees additions at once.
    """

    def __init__(self, dim: int, capacity: int = 512) -> None:
        self.M = np.zeros((max(capacity, 1), dim + 1, dim + 1))
        self.capacity = capacity
        self.state = np.zeros(2, dtype=np.int64)

    @property
    def size(self) -> int:
        """Quadratics held."""
        return int(self.state[0])

    def add(self, M: np.ndarray) -> None:
        if self.capacity == 0:
            return
        certificate_add(self.M, self.state, np.ascontiguousarray(M, dtype=float))

    def bound(self, mean: np.ndarray, cov: np.ndarray) -> float:
        """The smallest ``tr(M Omega)`` over the pool (``inf`` when empty)."""
        return float(certificate_bound(self.M, self.size, np.ascontiguousarray(mean, dtype=float),
                                       np.ascontiguousarray(cov, dtype=float)))
