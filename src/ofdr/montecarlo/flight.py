"""The one implementation of the simulated closed loop: true dynamics, measurements, filter, policy.

``ofdr validate`` (:class:`ofdr.montecarlo.closed_loop.ClosedLoop`) and ``ofdr run``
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
  plan's exported gains ``L_t``, what ``validate`` flies). ``ofdr run`` flies the robot's side
  through :class:`ofdr.Controller` instead (one robot, the filter run online after a dropout),
  with the truth and sensors of this module.

A nonlinear robot is a second implementation of the same four pieces: :class:`NonlinearDynamics`
(``F(z, u)`` and ``h(z)`` of the unicycle or bicycle, the planner's kernels),
:class:`SaturatedPolicy` (``u = sat(ū_t + K_t (ẑ − z̄_t))``) and :class:`OnlineNonlinearFilter`
(the EKF with Jacobians at the estimate, or the UKF, one covariance per rollout).

The order of floating-point operations of :meth:`Flight.step` with the linear pieces is exactly
that of ``validate``'s loop before this module existed (bit-identical reports).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, cast

import numpy as np

from ofdr.belief.nonlinear import KernelModel, env_measure_batch, env_step_batch, filter_batch, policy_batch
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
        return cast(np.ndarray, self.K[t] @ zh + self.k[t][:, None])


class _NoiseEntry:
    """What both dynamics share: the model, dimensions, noise factors and how the standardised
    noise enters (``w -> G F_w w``, ``v -> H F_v v``: one product each per step)."""

    def __init__(self, model: StateModel) -> None:
        self.model = model
        self.nz = int(model.A.shape[0])
        self.q = int(model.G.shape[1])
        self.r = int(model.H.shape[1])
        self.Fw = sqrt_factor(model.W)
        self.Fv = sqrt_factor(model.V)
        self.GFw = model.G @ self.Fw
        self.HFv = model.H @ self.Fv


class LinearDynamics(_NoiseEntry):
    """``z⁺ = A z + B u + G F_w w``, ``y = C z + H F_v v`` (``F F ᵀ`` the noise covariances).

    Parameters
    ----------
    model : StateModel
        The environment-state model (robot and estimated obstacles).
    """

    def __init__(self, model: StateModel) -> None:
        super().__init__(model)
        self.A, self.B, self.C = model.A, model.B, model.C

    def input_effect(self, u: np.ndarray) -> np.ndarray:
        """``B u``, shape (nz, R)."""
        return cast(np.ndarray, self.B @ u)

    def true_step(self, z: np.ndarray, u: np.ndarray, w: np.ndarray,
                  Bu: np.ndarray | None = None) -> np.ndarray:
        """Next true state ``A z + B u + G F_w w``, shape (nz, R) (``Bu``: ``B u`` if known)."""
        if Bu is None:
            Bu = self.B @ u
        return cast(np.ndarray, self.A @ z + Bu + self.GFw @ w)

    def measure(self, z: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Measurement ``C z + H F_v v``, shape (p, R)."""
        return cast(np.ndarray, self.C @ z + self.HFv @ v)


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
            return cast(np.ndarray, pred)
        return cast(np.ndarray, pred + self.L[t] @ (y - d.C @ pred))


class Flight:
    """The closed loop of one plan: ``policy`` on the estimate, ``dynamics`` for the truth and
    sensors, ``estimator`` for the filter.

    Parameters
    ----------
    dynamics : LinearDynamics or NonlinearDynamics
    estimator : ScheduledGainFilter or OnlineNonlinearFilter
    policy : AffinePolicy or SaturatedPolicy
    """

    def __init__(self, dynamics: LinearDynamics | NonlinearDynamics,
                 estimator: ScheduledGainFilter | OnlineNonlinearFilter,
                 policy: AffinePolicy | SaturatedPolicy) -> None:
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


# ----------------------------------------------------------------------------- nonlinear robots
class NonlinearDynamics(_NoiseEntry):
    """A nonlinear robot's truth and sensors: ``z⁺ = F(z, u) + G F_w w``, ``y = h(z) + H F_v v``.

    ``F`` and ``h`` are the model's (:mod:`ofdr.problem.robots`, the robot part; estimated
    obstacles stay linear), evaluated by the same compiled kernels the planner uses.

    Parameters
    ----------
    model : StateModel
        With ``model.robot`` a :class:`~ofdr.problem.robots.NonlinearRobot`.
    """

    def __init__(self, model: StateModel) -> None:
        if model.robot is None:
            raise ValueError("NonlinearDynamics needs a model with a nonlinear robot")
        super().__init__(model)
        self.kernel = KernelModel.of(model)

    def input_effect(self, u: np.ndarray) -> None:
        """No linear input effect to share between truth and filter."""
        return None

    def true_step(self, z: np.ndarray, u: np.ndarray, w: np.ndarray,
                  Bu: np.ndarray | None = None) -> np.ndarray:
        """Next true state, shape (nz, R)."""
        k = self.kernel
        out = np.empty((z.shape[1], self.nz))
        env_step_batch(k.code, k.fp, k.A, k.B, k.n, np.ascontiguousarray(z.T),
                       np.ascontiguousarray(u.T), out)
        return cast(np.ndarray, out.T + self.GFw @ w)

    def measure(self, z: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Measurement, shape (p, R) (bearings in ``[−π, π)`` before the noise)."""
        k = self.kernel
        out = np.empty((z.shape[1], k.C.shape[0]))
        env_measure_batch(k.code, k.ip, k.C, k.landmarks, k.n, k.pr, np.ascontiguousarray(z.T), out)
        return cast(np.ndarray, out.T + self.HFv @ v)


def dynamics_for(model: StateModel) -> LinearDynamics | NonlinearDynamics:
    """The true dynamics and sensors of a plan's model: linear matrices, or the nonlinear model's
    compiled kernels (the one choice of the two; ``ofdr validate`` and ``ofdr run`` both ask here)."""
    return LinearDynamics(model) if model.robot is None else NonlinearDynamics(model)


@dataclass(frozen=True, eq=False)
class SaturatedPolicy:
    """``u_t = sat(ū_t + K_t (ẑ_t − z̄_t))``, the policy a nonlinear plan exports (heading
    differences wrapped, inputs clipped to the robot's limits).

    Attributes
    ----------
    K : numpy.ndarray, shape (N, m, nz)
    u_nominal : numpy.ndarray, shape (N, m)
    z_nominal : numpy.ndarray, shape (N + 1, nz)
    dynamics : NonlinearDynamics
    """

    K: np.ndarray
    u_nominal: np.ndarray
    z_nominal: np.ndarray
    dynamics: NonlinearDynamics

    @property
    def steps(self) -> int:
        return int(self.K.shape[0])

    def __call__(self, zh: np.ndarray, t: int) -> np.ndarray:
        k = self.dynamics.kernel
        out = np.empty((zh.shape[1], self.K.shape[1]))
        policy_batch(np.ascontiguousarray(self.z_nominal[t]), np.ascontiguousarray(self.u_nominal[t]),
                     np.ascontiguousarray(self.K[t]), k.ulo, k.uhi, k.ang_z, np.ascontiguousarray(zh.T), out)
        return out.T


class OnlineNonlinearFilter:
    """The EKF (Jacobians at the estimate) or UKF run online, one covariance per rollout.

    ``filter_step`` with ``y = None`` (a dropout) only predicts. :attr:`covariances` holds the
    rollouts' error covariances, shape (R, nz, nz), after the last step, :attr:`gains` their
    gains (R, nz, p).

    Parameters
    ----------
    dynamics : NonlinearDynamics
    S0 : numpy.ndarray, shape (nz, nz)
        Error covariance of the initial estimate (every rollout's).
    ukf : bool
    """

    def __init__(self, dynamics: NonlinearDynamics, S0: np.ndarray, ukf: bool = False) -> None:
        self.dyn = dynamics
        self.S0 = np.array(S0, dtype=float)
        self.ukf = ukf
        self.covariances = self.S0[None].copy()
        p = dynamics.model.C.shape[0]
        self.gains = np.zeros((1, dynamics.nz, p))

    def filter_step(self, zh: np.ndarray, u: np.ndarray, y: np.ndarray | None, t: int,
                    Bu: np.ndarray | None = None) -> np.ndarray:
        R = zh.shape[1]
        if self.covariances.shape[0] != R:
            self.covariances = np.repeat(self.covariances[:1], R, axis=0)
            self.gains = np.zeros((R,) + self.gains.shape[1:])
        k = self.dyn.kernel
        Zh = np.ascontiguousarray(zh.T)
        Y = np.zeros((R, k.C.shape[0])) if y is None else np.ascontiguousarray(y.T)
        filter_batch(k.code, k.fp, k.ip, k.A, k.B, k.C, k.landmarks, k.n, k.pr, k.GWG, k.HVH, k.ang_z,
                     k.ang_y, self.ukf, Zh, self.covariances, np.ascontiguousarray(u.T), Y, y is not None,
                     self.gains)
        return Zh.T
