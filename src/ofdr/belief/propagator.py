"""The belief-propagator seam: what the planner, the risk check and the results ask of a belief model.

A propagator turns a batch of edges (each: the parent's terminal belief and a target position)
into the edges' per-step beliefs. Means are returned as arrays; covariances live in the
propagator's :class:`BeliefStore` and are addressed by integer **keys**, so that a propagator
whose covariances depend only on the time index (the linear model, :mod:`ofdr.belief.linear`)
can share one row among all edges at the same depth, while one whose covariances depend on the
edge (an EKF about each nominal) appends rows per edge. Nothing outside a propagator knows which.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, cast

import numpy as np

from ofdr.problem.model import StateModel


@dataclass(frozen=True, eq=False)
class EdgeBeliefs:
    """Per-step beliefs of a batch of edges.

    Attributes
    ----------
    means : numpy.ndarray, shape (N, T + 1, nz)
        True-state means (equal to the estimate's means); index 0 is the edge's start.
    keys : numpy.ndarray of int, shape (N, T + 1)
        Rows of the propagator's store with each step's covariances.
    """

    means: np.ndarray
    keys: np.ndarray

    @property
    def terminal_means(self) -> np.ndarray:
        """Means at the edges' ends, shape (N, nz)."""
        return self.means[:, -1]

    @property
    def terminal_keys(self) -> np.ndarray:
        """Store keys at the edges' ends, shape (N,)."""
        return self.keys[:, -1]


class BeliefStore:
    """Append-only table of closed-loop covariances, one row per key.

    Row ``k`` holds ``Pi[k]``, the joint covariance of true state and estimate ``[Z; Ẑ]``
    (shape ``(2 nz, 2 nz)``), ``S[k]`` the Kalman filter's error covariance and ``L[k]`` the Kalman
    gain that produced the estimate at that step.

    Parameters
    ----------
    nz : int
        Dimension of the environment state ``Z``.
    n_meas : int
        Dimension of the measurement.
    capacity : int
        Initial number of rows (grown by doubling).
    """

    def __init__(self, nz: int, n_meas: int, capacity: int = 64) -> None:
        self.nz = nz
        self.Pi = np.zeros((capacity, 2 * nz, 2 * nz))
        self.S = np.zeros((capacity, nz, nz))
        self.L = np.zeros((capacity, nz, n_meas))
        self._n = 0

    @property
    def size(self) -> int:
        """Number of rows filled."""
        return self._n

    def reserve(self, rows: int) -> None:
        """Make room for ``rows`` rows in total."""
        cap = self.Pi.shape[0]
        if rows <= cap:
            return
        new = max(2 * cap, rows)
        for name in ("Pi", "S", "L"):
            old = getattr(self, name)
            grown = np.zeros((new,) + old.shape[1:])
            grown[: self._n] = old[: self._n]
            setattr(self, name, grown)

    def set_size(self, n: int) -> None:
        """Say that rows ``0..n-1`` are filled (after a compiled loop wrote rows in place)."""
        if not 0 <= n <= self.Pi.shape[0]:
            raise ValueError(f"store size {n} outside 0..{self.Pi.shape[0]}")
        self._n = n

    def append(self, Pi: np.ndarray, S: np.ndarray, L: np.ndarray) -> int:
        """Store one row and return its key."""
        self.reserve(self._n + 1)
        k = self._n
        self.Pi[k], self.S[k], self.L[k] = Pi, S, L
        self._n += 1
        return k

    def true_cov(self, keys: np.ndarray | int) -> np.ndarray:
        """Covariance of the true state ``Z``, shape ``(..., nz, nz)``."""
        nz = self.nz
        return self.Pi[keys, :nz, :nz]

    def estimate_cov(self, keys: np.ndarray | int) -> np.ndarray:
        """Covariance of the estimate ``Ẑ``, shape ``(..., nz, nz)``."""
        nz = self.nz
        return self.Pi[keys, nz:, nz:]

    def filter_cov(self, keys: np.ndarray | int) -> np.ndarray:
        """Kalman filter error covariance ``S`` (``true = estimate + filter``), ``(..., nz, nz)``."""
        return cast(np.ndarray, self.S[keys])

    def gain(self, keys: np.ndarray | int) -> np.ndarray:
        """Kalman gain applied with the measurement of that step, shape ``(..., nz, p)``."""
        return cast(np.ndarray, self.L[keys])


class BeliefPropagator(Protocol):
    """What a belief model offers the planner (see :class:`ofdr.belief.linear.LinearPropagator`).

    Attributes
    ----------
    model : StateModel
        The environment-state model (dynamics, sensors, obstacles).
    horizon : int
        Steps per edge, ``T``.
    store : BeliefStore
        Where the covariances that ``keys`` address live.
    root_mean : numpy.ndarray, shape (nz,)
    root_key : int
    metric : numpy.ndarray, shape (n_robot, n_robot)
        The steering cost-to-go Hessian at the start of an edge (the LQR metric of the nearest
        query).
    """

    model: StateModel
    horizon: int
    store: BeliefStore
    root_mean: np.ndarray
    root_key: int
    metric: np.ndarray

    def propagate(self, start_means: np.ndarray, start_keys: np.ndarray, targets: np.ndarray) -> EdgeBeliefs:
        """Beliefs along a batch of edges.

        Parameters
        ----------
        start_means : numpy.ndarray, shape (N, nz) or (1, nz)
            The parents' terminal means (one row: the same start for every target).
        start_keys : numpy.ndarray of int, shape (N,) or (1,)
            The parents' terminal keys.
        targets : numpy.ndarray, shape (N, 2) or (2,)
            Target positions (one shared by all edges when 1-D).
        """
        ...

    def policy(self, start_means: np.ndarray, start_keys: np.ndarray,
               targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The controller along a batch of edges: ``u_t = K_t ẑ_t + k_t`` (saturated at the input
        limits of a nonlinear robot).

        Parameters are those of :meth:`propagate`.

        Returns
        -------
        K : numpy.ndarray, shape (N, T, m, nz)
        k : numpy.ndarray, shape (N, T, m)
        """
        ...
