"""Closed-loop moments of true state and estimate under the Kalman filter + LQR steering law.

Two facts make this cheap (DESIGN §3):

* the **mean** of the true state equals the mean of the estimate and is an affine map of the
  edge's start mean and target, the same for every edge (:class:`MeanMap`);
* the **covariances** do not depend on means or targets; with a time-invariant model and a fixed
  horizon they depend only on the time index ``τ = depth · T + j`` (:class:`DepthCovariances`).

:class:`LinearPropagator` is the :class:`~ofdr.belief.propagator.BeliefPropagator` built on both.
"""

from __future__ import annotations

from typing import NamedTuple, cast

import numpy as np

from ofdr.belief.closed_loop import closed_loop
from ofdr.belief.edge_kernels import register as register_edge_kernel
from ofdr.belief.kalman import kalman_predict, kalman_update
from ofdr.belief.lqr import LQRGains, lqr_tracking
from ofdr.belief.propagator import BeliefStore, EdgeBeliefs
from ofdr.errors import ScenarioError
from ofdr.problem.model import StateModel
from ofdr.problem.scenario import RobotModel, Scenario
from ofdr.risk._jit import HAVE_NUMBA, njit, njit_leaf


def embed_gains(env: StateModel, gains: LQRGains) -> tuple[np.ndarray, np.ndarray]:
    """LQR gains in Z-space with a position-only target.

    Returns
    -------
    Kz : numpy.ndarray, shape (T, m, nz)
        Feedback on the estimate of ``Z`` (zero on obstacle states).
    Fp : numpy.ndarray, shape (T, m, 2)
        Feed-forward per unit target position (target velocity zero): ``k_t = Fp[t] @ p_s``.
    """
    T, m, n = gains.K.shape
    Kz = np.zeros((T, m, env.nz))
    Kz[:, :, :n] = gains.K
    Fp = gains.F[:, :, list(env.position_index)]
    return Kz, Fp


@njit_leaf
def affine_means(m0: np.ndarray, px: float, py: float, PhiT: np.ndarray, PsiT: np.ndarray,
                 out: np.ndarray) -> None:
    """One edge's per-step means ``out (T + 1, nz) = m0 @ PhiT + (px, py) @ PsiT`` in plain loops.

    The one implementation of the sum's order for the compiled paths (the batch kernel below and
    the compiled planner loop), so that both loops compute bit-identical means.
    """
    nz = m0.shape[0]
    for c in range(PhiT.shape[1]):
        acc = 0.0
        for k in range(nz):
            acc += m0[k] * PhiT[k, c]
        out[c // nz, c % nz] = acc + (px * PsiT[0, c] + py * PsiT[1, c])


@njit
def affine_means_batch(m0: np.ndarray, targets: np.ndarray, PhiT: np.ndarray, PsiT: np.ndarray) -> np.ndarray:
    """:func:`affine_means` of a batch: ``m0 (N or 1, nz)``, ``targets (N or 1, 2)`` ->
    ``(N, T + 1, nz)`` (a single row is shared by every edge)."""
    nz = PhiT.shape[0]
    N = max(m0.shape[0], targets.shape[0])
    out = np.empty((N, PhiT.shape[1] // nz, nz))
    for n in range(N):
        a = m0[n] if m0.shape[0] > 1 else m0[0]
        p = targets[n] if targets.shape[0] > 1 else targets[0]
        affine_means(a, p[0], p[1], PhiT, PsiT, out[n])
    return out


class LinearEdges(NamedTuple):
    """The linear propagator's edge kernel: means ``= m0 @ PhiT + target @ PsiT`` (flattened
    ``(T + 1) nz`` columns), covariances by depth (key ``k0 + t``)."""

    PhiT: np.ndarray
    """``(nz, (T + 1) nz)``."""
    PsiT: np.ndarray
    """``(2, (T + 1) nz)``."""



@njit_leaf
def _linear_nominal(kern: LinearEdges, m0: np.ndarray, k0: int, px: float, py: float, means: np.ndarray,
                    keys: np.ndarray, U: np.ndarray, K: np.ndarray) -> int:
    affine_means(m0, px, py, kern.PhiT, kern.PsiT, means)
    for t in range(keys.shape[0]):
        keys[t] = k0 + t
    return 0


@njit
def _no_beliefs(kern: LinearEdges, Pi0: np.ndarray, S0: np.ndarray, means: np.ndarray, U: np.ndarray,
                K: np.ndarray, Pi: np.ndarray, Sf: np.ndarray, Lg: np.ndarray) -> int:
    return 0


@njit
def _linear_rows_needed(kern: LinearEdges, T: int, max_depth: int, rows: int) -> int:
    # See LinearPropagator.reserve_rows.
    return (2 * max_depth + 2) * T + 1


register_edge_kernel(LinearEdges, _linear_nominal, _no_beliefs, _linear_rows_needed, False)


class MeanMap:
    """Affine map from (start mean, target position) to the edge's per-step means.

    ``m_{j+1} = (A + B K_j) m_j + B Fp_j p_s``, so ``m_j = Phi[j] m_0 + Psi[j] p_s``.

    Parameters
    ----------
    env : StateModel
    Kz, Fp : numpy.ndarray
        From :func:`embed_gains`.
    """

    def __init__(self, env: StateModel, Kz: np.ndarray, Fp: np.ndarray) -> None:
        T = Kz.shape[0]
        nz = env.nz
        Phi = np.zeros((T + 1, nz, nz))
        Psi = np.zeros((T + 1, nz, 2))
        Phi[0] = np.eye(nz)
        for j in range(T):
            Acl = env.A + env.B @ Kz[j]
            Phi[j + 1] = Acl @ Phi[j]
            Psi[j + 1] = Acl @ Psi[j] + env.B @ Fp[j]
        self.horizon = T
        self.Phi = Phi
        self.Psi = Psi
        # Stacked so that one matrix product serves a whole batch of edges.
        self.PhiT = Phi.reshape((T + 1) * nz, nz).T.copy()
        self.PsiT = Psi.reshape((T + 1) * nz, 2).T.copy()

    def propagate(self, m0: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Per-step means of a batch of edges.

        Parameters
        ----------
        m0 : numpy.ndarray, shape (N, nz)
            Start means (the parents' terminal means).
        target : numpy.ndarray, shape (N, 2) or (2,)
            Target positions (one shared by all edges when 1-D).

        Returns
        -------
        numpy.ndarray, shape (N, T + 1, nz)
            Index 0 is ``m0`` itself.
        """
        if HAVE_NUMBA:  # the compiled loop's arithmetic, to the last bit
            return affine_means_batch(np.ascontiguousarray(m0, dtype=float),
                                      np.ascontiguousarray(np.atleast_2d(target), dtype=float),
                                      self.PhiT, self.PsiT)
        out = m0 @ self.PhiT + target @ self.PsiT
        return cast(np.ndarray, out.reshape(out.shape[0], self.horizon + 1, -1))


class DepthCovariances:
    """Covariances of the closed loop per time index ``τ``, grown on demand into a store.

    With a time-invariant model and a fixed horizon, every edge that starts at depth ``d`` has
    the same covariances: row ``τ = d · T + j`` of the store is step ``j`` of such an edge
    (DESIGN §3). Row 0 is the root: its estimate is known, so ``Pi[0] = diag(S0, 0)``;
    ``L[0]`` is the root update's gain (zero for an unconditioned root).

    Parameters
    ----------
    model : StateModel
    Kz : numpy.ndarray, shape (T, m, nz)
    S0 : numpy.ndarray, shape (nz, nz)
        Root estimation-error covariance.
    L0 : numpy.ndarray, shape (nz, p)
        Gain of the root update.
    """

    def __init__(self, model: StateModel, Kz: np.ndarray, S0: np.ndarray, L0: np.ndarray) -> None:
        self.model = model
        self.Kz = Kz
        self.T = Kz.shape[0]
        nz = model.nz
        self.step = ClosedLoopStep(model)
        self.store = BeliefStore(nz, model.C.shape[0], capacity=8 * self.T + 1)
        Pi0 = np.zeros((2 * nz, 2 * nz))
        Pi0[:nz, :nz] = S0
        self.store.append(Pi0, S0, L0)

    def ensure(self, tau_max: int) -> None:
        """Make sure every index up to and including ``tau_max`` is computed."""
        st = self.store
        if tau_max < st.size:
            return
        st.reserve(tau_max + 1 + self.T)
        for tau in range(st.size, tau_max + 1):
            Pi, S, L = self.step(st.Pi[tau - 1], st.S[tau - 1], self.Kz[(tau - 1) % self.T])
            st.append(Pi, S, L)


class ClosedLoopStep:
    """One step of the closed loop's covariances: ``(Pi, S)`` and the step's feedback gain
    ``K`` to the next ``(Pi, S, L)`` (Kalman predict/update, then the joint propagation)."""

    def __init__(self, model: StateModel) -> None:
        self.model = model
        self._GWG = model.G @ model.W @ model.G.T
        self._HVH = model.H @ model.V @ model.H.T
        q = model.G.shape[1]
        self._noise = np.zeros((q + model.H.shape[1],) * 2)
        self._noise[:q, :q] = model.W
        self._noise[q:, q:] = model.V

    def __call__(self, Pi: np.ndarray, S: np.ndarray,
                 K: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Next step's joint covariance, filter covariance and Kalman gain.

        Parameters
        ----------
        Pi : numpy.ndarray, shape (2 nz, 2 nz)
        S : numpy.ndarray, shape (nz, nz)
        K : numpy.ndarray, shape (m, nz)
        """
        m = self.model
        S_pred = kalman_predict(S, m.A, self._GWG)
        L, S_new = kalman_update(S_pred, m.C, self._HVH)
        Abar, Gbar = closed_loop(m.A, m.B, m.C, m.G, m.H, K, L)
        Pi_new = Abar @ Pi @ Abar.T + Gbar @ self._noise @ Gbar.T
        return 0.5 * (Pi_new + Pi_new.T), S_new, L


class LinearPropagator:
    """Beliefs of the linear model under Kalman filter + LQR steering (the paper's setting).

    Means follow the affine :class:`MeanMap`; covariances depend only on the time index and are
    computed once per index (:class:`DepthCovariances`): the key of step ``j`` of an edge that
    starts at key ``τ`` is ``τ + j``.

    Parameters
    ----------
    scenario : Scenario
    model : StateModel, optional
        The scenario's state model (built from the scenario when not given).
    """

    def __init__(self, scenario: Scenario, model: StateModel | None = None) -> None:
        self.model = model = model if model is not None else StateModel.from_scenario(scenario)
        c, r = scenario.controller, scenario.robot
        if not isinstance(r, RobotModel):  # a type check for the reader (and mypy), not a dispatch
            raise ScenarioError(f"robot: a {r.model} is not linear; its beliefs are "
                                "ofdr.belief.nonlinear.NonlinearPropagator's (ofdr.belief.factory."
                                "propagator_for picks the right one)")
        self.horizon = T = c.horizon
        self.gains = lqr_tracking(r.A, r.B, c.Q, c.R, c.QT, T)
        self.Kz, self.Fp = embed_gains(model, self.gains)
        self.root_cov, self.root_gain = root_belief(model, model.prior_cov, scenario.root, r)
        self.covariances = DepthCovariances(model, self.Kz, self.root_cov, self.root_gain)
        self.covariances.ensure(4 * T)
        self.store = self.covariances.store
        self.meanmap = MeanMap(model, self.Kz, self.Fp)
        self.root_mean = model.prior_mean.copy()
        self.root_key = 0
        self.metric = self.gains.P[0]
        self._steps = np.arange(T + 1, dtype=np.intp)

    def edge_kernel(self) -> LinearEdges:
        """The compiled form of :meth:`propagate` for the compiled loop (:mod:`ofdr.belief.edge_kernels`)."""
        return LinearEdges(PhiT=self.meanmap.PhiT, PsiT=self.meanmap.PsiT)

    def reserve_rows(self, new_nodes: int, max_depth: int) -> int:
        """Make the store hold every key a compiled iteration may address in a tree of depth
        ``max_depth`` (``new_nodes`` does not matter: keys are per depth); returns the keys available.

        Keys of a node at depth d end at d·T (the root's key is 0). In one iteration the new node is
        at most ``max_depth + 1`` deep, and a rewired subtree (moved under it) at most
        ``2 max_depth + 1``, so its edges need keys up to ``(2 max_depth + 1) T``; one T more as margin.
        """
        T = self.horizon
        need = (2 * max_depth + 2) * T + 1
        if self.store.size < need + 4 * T:
            self.covariances.ensure(2 * need + 4 * T)
        return self.store.size

    def propagate(self, start_means: np.ndarray, start_keys: np.ndarray, targets: np.ndarray) -> EdgeBeliefs:
        """Beliefs along a batch of edges (see :meth:`BeliefPropagator.propagate`)."""
        means = self.meanmap.propagate(start_means, targets)
        N = means.shape[0]
        if start_keys.shape[0] == 1:  # one start (a rewire from one node): the same keys for all
            top = int(start_keys[0]) + self.horizon
            keys = np.empty((N, self.horizon + 1), dtype=np.intp)
            keys[:] = self._steps + (top - self.horizon)
        else:
            keys = start_keys[:, None] + self._steps
            top = int(keys[:, -1].max())
        if top >= self.store.size:
            self.covariances.ensure(top)
        return EdgeBeliefs(means, keys)

    def policy(self, start_means: np.ndarray, start_keys: np.ndarray,
               targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``K (N, T, m, nz)`` (the same on every edge) and ``k (N, T, m)`` linear in the target."""
        targets = np.atleast_2d(targets)
        N = max(len(start_keys), targets.shape[0])
        K = np.broadcast_to(self.Kz, (N,) + self.Kz.shape)
        k = np.einsum("tmk,nk->ntm", self.Fp, np.broadcast_to(targets, (N, 2)))
        return K, k


def stationary_filter(A: np.ndarray, G: np.ndarray, W: np.ndarray, C: np.ndarray, H: np.ndarray,
                      V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The Kalman filter's steady state: the stabilising solution of the filter's Riccati equation.

    A robot that waits at rest with its filter running ends with this estimation-error
    covariance (the paper's numbers: position std 0.020 m, velocity std 0.080 m/s). The predicted
    covariance ``P`` solves the filter DARE ``P = A P Aᵀ − A P Cᵀ (C P Cᵀ + H V Hᵀ)⁻¹ C P Aᵀ + G W Gᵀ``
    (:func:`scipy.linalg.solve_discrete_are` on the dual pair ``(Aᵀ, Cᵀ)``); the filtered
    covariance and the gain are one Kalman update of it. The stabilising solution is unique, so
    the filter reaches it from any start.

    Returns
    -------
    S : numpy.ndarray, shape (n, n)
        Filtered (after-update) steady-state covariance.
    L : numpy.ndarray, shape (n, p)
        Its Kalman gain.

    Raises
    ------
    ValueError
        When there is no stabilising solution (an unobservable, unstable mode; also an unobserved
        mode on the unit circle, which no filter drives to a steady state from every start).
    """
    import scipy.linalg  # lazy: scipy stays out of ``import ofdr``

    A = np.asarray(A, dtype=float)
    C = np.asarray(C, dtype=float)
    n, p = A.shape[0], C.shape[0]
    GWG, HVH = G @ W @ G.T, H @ V @ H.T
    GWG, HVH = 0.5 * (GWG + GWG.T), 0.5 * (HVH + HVH.T)
    try:
        if p == 0:  # no sensor: the predicted covariance solves the Lyapunov equation
            if np.max(np.abs(np.linalg.eigvals(A)), initial=0.0) >= 1.0:
                raise ValueError("unstable")
            P = scipy.linalg.solve_discrete_lyapunov(A, GWG)
        else:
            P = scipy.linalg.solve_discrete_are(A.T, C.T, GWG, HVH)
    except (np.linalg.LinAlgError, ValueError):
        raise ValueError(NO_STEADY_STATE) from None
    scale = max(float(np.abs(P).max(initial=0.0)), float(np.abs(GWG).max(initial=0.0)), 1e-300)
    if not (np.all(np.isfinite(P)) and float(np.abs(P - P.T).max(initial=0.0)) <= STATIONARY_RTOL * scale):
        raise ValueError(NO_STEADY_STATE)
    P = 0.5 * (P + P.T)
    try:
        L, S = kalman_update(P, C, HVH) if p else (np.zeros((n, 0)), P)
    except np.linalg.LinAlgError:  # a singular innovation covariance
        raise ValueError(NO_STEADY_STATE) from None
    ok = bool(np.all(np.isfinite(L)) and np.all(np.isfinite(S)))
    if ok:  # the stabilising solution: PSD, a fixed point, and a stable predicted-error loop
        Sp = kalman_predict(S, A, GWG)
        ok = (np.linalg.eigvalsh(P)[0] >= -STATIONARY_RTOL * scale
              and float(np.abs(Sp - P).max()) <= STATIONARY_RTOL * scale
              and float(np.max(np.abs(np.linalg.eigvals(A - A @ L @ C)), initial=0.0)) < 1.0)
    if not ok:
        raise ValueError(NO_STEADY_STATE)
    return S, L


#: The stationary filter's checks: a solution's eigenvalues may be this far (relative) below zero,
#: and one predict/update may move it by this much (relative) and still count as the fixed point.
STATIONARY_RTOL = 1e-9
NO_STEADY_STATE = "the Kalman filter has no steady state (an unobservable mode grows)"


def root_belief(
    env: StateModel, prior_cov: np.ndarray, root: str, robot: RobotModel | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Root estimation-error covariance and the gain of its update.

    Parameters
    ----------
    env : StateModel
    prior_cov : numpy.ndarray, shape (nz, nz)
    root : {"measured", "prior", "stationary"}
        ``prior``: the unconditioned prior. ``measured``: the prior conditioned on the first
        measurement ``y_0`` (one Kalman update). ``stationary``: the robot waited at rest at the
        start with its filter running: its block is the robot filter's steady state
        (:func:`stationary_filter`); estimated obstacles keep the ``measured`` reading (their
        states would move or shrink while the robot waits, which the scenario does not say).
    robot : RobotModel
        Needed for ``stationary``.

    Returns
    -------
    S0 : numpy.ndarray, shape (nz, nz)
    L0 : numpy.ndarray, shape (nz, p)
    """
    prior_cov = np.asarray(prior_cov, dtype=float)
    if root == "prior":
        return prior_cov.copy(), np.zeros((env.nz, env.C.shape[0]))
    L0, S0 = kalman_update(prior_cov, env.C, env.H @ env.V @ env.H.T)
    if root == "stationary":
        if robot is None:
            raise ValueError("root 'stationary' needs the robot model")
        return stationary_root(S0, L0, robot.A, robot.G, robot.W, robot.C, robot.H, robot.V)
    return S0, L0


def stationary_root(S0: np.ndarray, L0: np.ndarray, A: np.ndarray, G: np.ndarray, W: np.ndarray,
                    C: np.ndarray, H: np.ndarray, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The measured root ``(S0, L0)`` with the robot's block (its ``n = A.shape[0]`` states) replaced
    by the steady state of the robot's filter ``(A, G, W, C, H, V)`` (:func:`stationary_filter`,
    which raises ValueError when there is none); no root gain.
    """
    n = A.shape[0]
    Sr, _ = stationary_filter(A, G, W, C, H, V)
    S0 = S0.copy()
    S0[:n, :] = 0.0
    S0[:, :n] = 0.0
    S0[:n, :n] = Sr
    # The root's estimate is given, not computed by an update from the prior: no root gain.
    return S0, np.zeros_like(L0)
