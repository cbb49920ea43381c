"""The reader's re-derivation of an exported nonlinear plan: means and covariances from its
policy (EKF Jacobians), and a UKF plan's covariances and gains."""

from __future__ import annotations

import numpy as np

from ofdr.belief.closed_loop import closed_loop
from ofdr.belief.nonlinear.ekf import _closed_loop_cov
from ofdr.belief.nonlinear.env import env_jacobians
from ofdr.belief.nonlinear.kernel_model import KernelModel
from ofdr.belief.nonlinear.ukf import ukf_step, ukf_weights
from ofdr.problem.model import StateModel


def propagate_nominal_policy(model: StateModel, root_mean: np.ndarray, root_cov: np.ndarray,
                             u_nominal: np.ndarray, K: np.ndarray, L: np.ndarray,
                             inflation: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of the true state of an exported nonlinear plan, step by step.

    The check that a result's policy reproduces its path, independent of the planner's kernels
    but for the model functions: the nominal inputs rolled through the model give the means; the
    closed loop linearised at them (EKF Jacobians) with the exported ``K, L`` gives the
    covariances (:func:`ofdr.belief.closed_loop.closed_loop`).

    Parameters
    ----------
    model : StateModel
        With ``model.robot`` the nonlinear robot.
    root_mean : numpy.ndarray, shape (nz,)
    root_cov : numpy.ndarray, shape (nz, nz)
    u_nominal : numpy.ndarray, shape (N, m)
    K : numpy.ndarray, shape (N, m, nz)
    L : numpy.ndarray, shape (N, nz, p)
    inflation : float
        The plan's belief inflation: root and noise covariances multiplied by it, as the planner's
        :class:`~ofdr.belief.nonlinear.NonlinearPropagator` does (``root_cov`` is the flown one).

    Returns
    -------
    mean : numpy.ndarray, shape (N + 1, nz)
    cov : numpy.ndarray, shape (N + 1, nz, nz)
    """
    robot = model.robot
    assert robot is not None
    nz, n, pr = model.nz, model.n_robot, robot.p
    q = model.G.shape[1]
    noise = np.zeros((q + model.H.shape[1],) * 2)
    noise[:q, :q], noise[q:, q:] = model.W, model.V
    root_cov = _inflated(root_cov, inflation)
    noise = _inflated(noise, inflation)
    z = np.array(root_mean, dtype=float)
    Pi = np.zeros((2 * nz, 2 * nz))
    Pi[:nz, :nz] = root_cov
    means, covs = [z.copy()], [np.array(root_cov, dtype=float)]
    for t in range(u_nominal.shape[0]):
        A, B = model.A.copy(), model.B.copy()
        A[:n, :n], B[:n] = robot.jacobians(z[:n], u_nominal[t])
        nxt = model.A @ z
        nxt[:n] = robot.f(z[:n], u_nominal[t])
        C = model.C.copy()
        C[:pr] = 0.0
        C[:pr, :n] = robot.measure_jacobian(nxt[:n])
        Abar, Gbar = closed_loop(A, B, C, model.G, model.H, K[t], L[t])
        Pi = Abar @ Pi @ Abar.T + Gbar @ noise @ Gbar.T
        Pi = 0.5 * (Pi + Pi.T)
        z = nxt
        means.append(z.copy())
        covs.append(Pi[:nz, :nz].copy())
    return np.array(means), np.array(covs)


def ukf_path_beliefs(model: StateModel, root_cov: np.ndarray, mean: np.ndarray, u_nominal: np.ndarray,
                     K: np.ndarray, inflation: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Covariances of the true state and the gains of a UKF plan along its path, re-derived from
    the nominal ``mean (N+1, nz)``, ``u_nominal (N, m)`` and ``K (N, m, nz)``: what the reader of
    a UKF plan's ``result.json`` checks its ``path.cov`` and ``policy.L`` against (root and noise
    covariances multiplied by the plan's ``inflation``, as the planner computed them).

    Returns
    -------
    cov : numpy.ndarray, shape (N + 1, nz, nz)
    L : numpy.ndarray, shape (N, nz, p)
    """
    k = KernelModel.of(model).inflated(float(inflation))
    root_cov = _inflated(root_cov, inflation)
    nz = model.nz
    lam, Wm, Wc = ukf_weights(nz)
    Pi = np.zeros((2 * nz, 2 * nz))
    Pi[:nz, :nz] = root_cov
    S = np.array(root_cov, dtype=float)
    Bz = np.empty((nz, k.B.shape[1]))
    Az = np.empty((nz, nz))
    covs, gains = [S.copy()], []
    for t in range(u_nominal.shape[0]):
        z = np.ascontiguousarray(mean[t])
        u = np.ascontiguousarray(u_nominal[t])
        env_jacobians(k.code, k.fp, k.A, k.B, k.n, z, u, Az, Bz)
        S, Lt, At, Ct, _, _ = ukf_step(k.code, k.fp, k.ip, k.A, k.B, k.C, k.landmarks, k.n, k.pr, k.GWG,
                                       k.HVH, z.copy(), S, u, k.ang_z, k.ang_y, lam, Wm, Wc)
        Pi = _closed_loop_cov(At, Bz, Ct, np.ascontiguousarray(K[t]), Lt, k.G, k.H, k.noise, Pi)
        covs.append(Pi[:nz, :nz].copy())
        gains.append(Lt)
    p = model.C.shape[0]
    return np.array(covs), (np.array(gains) if gains else np.zeros((0, nz, p)))


def _inflated(a: np.ndarray, c: float) -> np.ndarray:
    """``c · a`` (``a`` itself, as floats, for ``c = 1``: the same bits as an uninflated plan)."""
    a = np.asarray(a, dtype=float)
    return a if c == 1.0 else c * a
