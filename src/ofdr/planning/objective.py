"""Edge costs: path length of the mean trajectory, or the expected LQG steering cost (DESIGN §5)."""

from __future__ import annotations

from typing import cast

import numpy as np

from ofdr.belief.propagator import BeliefPropagator, EdgeBeliefs
from ofdr.problem.scenario import LQRWeights
from ofdr.risk.kernels import path_length_kernel


class EdgeCost:
    """Cost of a batch of edges.

    Parameters
    ----------
    kind : {"length", "lqg"}
    propagator : BeliefPropagator
        For the LQG cost: the policy along an edge and its estimate covariances.
    controller : LQRWeights
        Weights ``Q``, ``R``, ``Q_T`` of the LQG cost.
    compiled : bool
        Use the compiled length kernel (numba).
    """

    def __init__(self, kind: str, propagator: BeliefPropagator, controller: LQRWeights,
                 compiled: bool = False) -> None:
        self.kind, self.propagator, self.controller = kind, propagator, controller
        model = propagator.model
        self._pos = list(model.position_index)
        self._nr = model.n_robot
        self._T = propagator.horizon
        self._cov_cost: dict[int, float] = {}
        self._length_kernel = None
        if compiled and kind == "length":
            self._length_kernel = path_length_kernel

    def __call__(self, edges: EdgeBeliefs, targets: np.ndarray) -> np.ndarray:
        """Costs, shape (N,), of edges steering to ``targets`` (N, 2) or (2,)."""
        means = edges.means
        if self.kind == "length":
            if self._length_kernel is not None:
                return self._length_kernel(means, self._pos[0], self._pos[1])
            pos = means[:, :, self._pos]
            d = pos[:, 1:] - pos[:, :-1]
            return cast(np.ndarray, np.sqrt(np.einsum("ntk,ntk->nt", d, d)).sum(axis=1))
        c, nr, T = self.controller, self._nr, self._T
        N = means.shape[0]
        targets = np.broadcast_to(targets, (N, 2))
        xs = np.zeros((N, nr))
        xs[:, self._pos] = targets
        e = means[:, :, :nr] - xs[:, None]
        stage = np.einsum("ntj,jk,ntk->n", e[:, :T], c.Q, e[:, :T])
        K, k = self.propagator.policy(means[:, 0], edges.keys[:, 0], targets)
        u = np.einsum("ntmz,ntz->ntm", K, means[:, :T]) + k
        effort = np.einsum("ntm,mk,ntk->n", u, c.R, u)
        term = np.einsum("nj,jk,nk->n", e[:, T], c.QT, e[:, T])
        covc = np.array([self.covariance_cost(edges.keys[n], K[n]) for n in range(N)])
        return cast(np.ndarray, stage + effort + term + covc)

    def covariance_cost(self, keys: np.ndarray, K: np.ndarray) -> float:
        """Covariance part of an edge's expected LQG cost: ``Σ_j tr((Q + KᵀRK) Cov(ẑ_j)) + tr(Q_T Cov(ẑ_T))``.

        Parameters
        ----------
        keys : numpy.ndarray of int, shape (T + 1,)
            Store keys of the edge's steps.
        K : numpy.ndarray, shape (T, m, nz)
            The edge's feedback gains.

        It depends on the edge only through its covariances and gains, so it is cached per start
        key (exact for propagators whose covariances the start key determines, as the linear one).
        """
        start = int(keys[0])
        hit = self._cov_cost.get(start)
        if hit is not None:
            return hit
        c, nr, T = self.controller, self._nr, self._T
        store = self.propagator.store
        total = 0.0
        for j in range(T + 1):
            Ce = store.estimate_cov(int(keys[j]))[:nr, :nr]
            if j < T:
                Kj = K[j][:, :nr]
                total += float(np.trace((c.Q + Kj.T @ c.R @ Kj) @ Ce))
            else:
                total += float(np.trace(c.QT @ Ce))
        self._cov_cost[start] = total
        return total
