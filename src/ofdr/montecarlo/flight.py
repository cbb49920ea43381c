"""The one implementation of the simulated closed loop: true dynamics, measurements, filter, policy.

``ofdr validate`` (:class:`ofdr.montecarlo.validate.ClosedLoop`) and ``ofdr run``
(:mod:`ofdr.run.episode`) both fly a plan through these pieces, so the true dynamics and the
filter exist once. Every piece works on **columns**: a state is ``(nz, R)``, one column a rollout,
so a step of ``R`` rollouts is a few dense matrix products.

A flight is made of four pluggable pieces (the :class:`Flight` protocol):

* ``policy(zh, t) -> u`` — the controller on the estimate (:class:`AffinePolicy`:
  ``u = K_t ẑ + k_t``);
* ``true_step(z, u, w) -> z⁺`` — the true dynamics with *standardised* process noise ``w``
  (mean 0, identity covariance; :class:`LinearDynamics`: ``z⁺ = A z + B u + G F_w w`` with
  ``F_w F_wᵀ = W``);
* ``measure(z, v) -> y`` — the sensors with standardised measurement noise ``v``
  (``y = C z + H F_v v``);
* ``filter_step(zh, u, y, t) -> ẑ⁺`` — the robot's estimator: :class:`ScheduledGainFilter` (the
  plan's exported gains ``L_t``, what ``validate`` flies) or :class:`OnlineKalmanFilter` (the
  filter run online, its covariance and gain computed as the robot goes, with missing
  measurements (dropouts) handled by skipping the correction; what ``run`` flies — with every
  measurement present it reproduces the exported gains, tested).

A nonlinear robot (a unicycle ``f(z, u)``, an EKF linearised at the estimate, the policy
``u = sat(ū_t + K_t (ẑ − z̄_t))``) is a second implementation of the same four pieces.

The order of floating-point operations of :meth:`Flight.step` with the linear pieces is exactly
that of ``validate``'s loop before this module existed (bit-identical reports).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ofdr.belief.kalman import kalman_predict, kalman_update
from ofdr.montecarlo.noise import sqrt_factor
from ofdr.problem.model import StateModel


class Policy(Protocol):
    """A controller acting on the estimate: ``u = policy(ẑ, t)``, shapes (nz, R) -> (m, R)."""

    def __call__(self, zh: np.ndarray, t: int) -> np.ndarray: ...


class Dynamics(Protocol):
    """True dynamics and sensors with standardised noise (mean 0, identity covariance)."""

    nz: int
    q: int
    """Dimension of the standardised process noise ``w``."""
    r: int
    """Dimension of the standardised measurement noise ``v``."""

    def true_step(self, z: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """``z⁺`` from ``z (nz, R)``, ``u (m, R)``, ``w (q, R)``."""
        ...

    def measure(self, z: np.ndarray, v: np.ndarray) -> np.ndarray:
        """``y (p, R)`` from ``z (nz, R)`` and ``v (r, R)``."""
        ...


class Estimator(Protocol):
    """The robot's filter: ``ẑ⁺ = filter_step(ẑ, u, y, t)``; ``y = None``: no measurement."""

    def filter_step(self, zh: np.ndarray, u: np.ndarray, y: np.ndarray | None, t: int) -> np.ndarray: ...


@dataclass(frozen=True, eq=False)
class AffinePolicy:
    """``u_t = K_t ẑ_t + k_t``, the policy a linear plan exports.

    Attributes
    ----------
    K : numpy.ndarray, shape (N, m, nz)
    k : numpy.ndarray, shape (N, m)
    """

    K: np.ndarray
    k: np.ndarray

    @property
    def steps(self) -> int:
        return int(self.K.shape[0])

    def __call__(self, zh: np.ndarray, t: int) -> np.ndarray:
        """Inputs of step ``t``, shape (m, R), for estimates ``zh (nz, R)``."""
        return self.K[t] @ zh + self.k[t][:, None]


class LinearDynamics:
    """``z⁺ = A z + B u + G F_w w``, ``y = C z + H F_v v`` (``F F ᵀ`` the noise covariances).

    Parameters
    ----------
    model : StateModel
        The environment-state model (robot and estimated obstacles).
    """

    def __init__(self, model: StateModel) -> None:
        self.model = model
        self.A, self.B, self.C = model.A, model.B, model.C
        self.nz = int(model.A.shape[0])
        self.q = int(model.G.shape[1])
        self.r = int(model.H.shape[1])
        self.Fw = sqrt_factor(model.W)
        self.Fv = sqrt_factor(model.V)
        # Noise as it enters: w -> G Fw w, v -> H Fv v (one product each per step).
        self.GFw = model.G @ self.Fw
        self.HFv = model.H @ self.Fv

    def input_effect(self, u: np.ndarray) -> np.ndarray:
        """``B u``, shape (nz, R)."""
        return self.B @ u

    def true_step(self, z: np.ndarray, u: np.ndarray, w: np.ndarray,
                  Bu: np.ndarray | None = None) -> np.ndarray:
        """Next true state ``A z + B u + G F_w w``, shape (nz, R) (``Bu``: ``B u`` if known)."""
        if Bu is None:
            Bu = self.B @ u
        return self.A @ z + Bu + self.GFw @ w

    def measure(self, z: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Measurement ``C z + H F_v v``, shape (p, R)."""
        return self.C @ z + self.HFv @ v


class ScheduledGainFilter:
    """The filter with precomputed gains: ``ẑ⁻ = A ẑ + B u``, ``ẑ⁺ = ẑ⁻ + L_t (y − C ẑ⁻)``.

    Parameters
    ----------
    dynamics : LinearDynamics
    L : numpy.ndarray, shape (N, nz, p)
        The gain applied with measurement ``y_{t+1}`` at step ``t`` (a plan's ``policy.L``).
    """

    def __init__(self, dynamics: LinearDynamics, L: np.ndarray) -> None:
        self.dyn = dynamics
        self.L = L

    def filter_step(self, zh: np.ndarray, u: np.ndarray, y: np.ndarray | None, t: int,
                    Bu: np.ndarray | None = None) -> np.ndarray:
        d = self.dyn
        pred = d.A @ zh + (d.B @ u if Bu is None else Bu)
        if y is None:
            return pred
        return pred + self.L[t] @ (y - d.C @ pred)


class OnlineKalmanFilter:
    """The Kalman filter run online: covariance ``S`` and gain computed at every step.

    Every column shares ``S`` (for a linear model the covariance does not depend on the data).
    ``filter_step`` with ``y = None`` (a dropout) only predicts. :attr:`S` is the filter error
    covariance after the last step, :attr:`last_gain` its gain (zeros after a prediction only).

    Parameters
    ----------
    dynamics : LinearDynamics
    S0 : numpy.ndarray, shape (nz, nz)
        Error covariance of the initial estimate.
    """

    def __init__(self, dynamics: LinearDynamics, S0: np.ndarray) -> None:
        self.dyn = dynamics
        m = dynamics.model
        self._GWG = m.G @ m.W @ m.G.T
        self._HVH = m.H @ m.V @ m.H.T
        self.S = np.array(S0, dtype=float)
        self.last_gain = np.zeros((dynamics.nz, m.C.shape[0]))

    def filter_step(self, zh: np.ndarray, u: np.ndarray, y: np.ndarray | None, t: int,
                    Bu: np.ndarray | None = None) -> np.ndarray:
        d = self.dyn
        S_pred = kalman_predict(self.S, d.A, self._GWG)
        pred = d.A @ zh + (d.B @ u if Bu is None else Bu)
        if y is None:
            self.S = S_pred
            self.last_gain = np.zeros_like(self.last_gain)
            return pred
        L, self.S = kalman_update(S_pred, d.C, self._HVH)
        self.last_gain = L
        return pred + L @ (y - d.C @ pred)


class Flight:
    """The closed loop of one plan: ``policy`` on the estimate, ``dynamics`` for the truth and
    sensors, ``estimator`` for the filter.

    Parameters
    ----------
    dynamics : LinearDynamics
    estimator : ScheduledGainFilter or OnlineKalmanFilter
    policy : AffinePolicy
    """

    def __init__(self, dynamics: LinearDynamics, estimator: ScheduledGainFilter | OnlineKalmanFilter,
                 policy: AffinePolicy) -> None:
        self.dynamics = dynamics
        self.estimator = estimator
        self.policy = policy

    def step(self, z: np.ndarray, zh: np.ndarray, t: int, w: np.ndarray,
             v: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One step of true state and estimate.

        Parameters
        ----------
        z, zh : numpy.ndarray, shape (nz, R)
            True state and estimate at step ``t``.
        t : int
            Index into the policy (and the scheduled gains).
        w : numpy.ndarray, shape (q, R)
            Standardised process noise of the step.
        v : numpy.ndarray, shape (r, R), or None
            Standardised noise of the measurement taken after the step; None: no measurement
            (a dropout; the filter only predicts).

        Returns
        -------
        z, zh, u : numpy.ndarray
            Shapes (nz, R), (nz, R), (m, R): the next true state and estimate, and the input.
        """
        d = self.dynamics
        u = self.policy(zh, t)
        Bu = d.input_effect(u)
        z = d.true_step(z, u, w, Bu)
        y = None if v is None else d.measure(z, v)
        zh = self.estimator.filter_step(zh, u, y, t, Bu)
        return z, zh, u
