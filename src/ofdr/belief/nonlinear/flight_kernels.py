"""Flying a plan: the batched step kernels the Monte Carlo and the controller run online (the
policy, the truth, the measurement and the online EKF/UKF of every rollout)."""

from __future__ import annotations

import numpy as np

from ofdr.belief.nonlinear.ekf import ekf_edge_work, predict_update_into
from ofdr.belief.nonlinear.env import env_jacobians, env_measure, env_measure_jacobian, env_step
from ofdr.belief.nonlinear.linalg import _clip, mm, mmt
from ofdr.belief.nonlinear.ukf import ukf_filter_step, ukf_predict, ukf_weights
from ofdr.problem.robots import wrap_angle
from ofdr.risk._jit import njit


@njit
def env_step_batch(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, n: int, Z: np.ndarray,
                   U: np.ndarray, out: np.ndarray) -> None:
    """``out[r] = F(Z[r], U[r])`` for every rollout ``r`` (rows)."""
    for r in range(Z.shape[0]):
        env_step(code, fp, A, B, n, Z[r], U[r], out[r])


@njit
def env_measure_batch(code: int, ip: np.ndarray, C: np.ndarray, landmarks: np.ndarray, n: int, pr: int,
                      Z: np.ndarray, out: np.ndarray) -> None:
    """``out[r] = h(Z[r])`` for every rollout ``r`` (rows)."""
    for r in range(Z.shape[0]):
        env_measure(code, ip, C, landmarks, n, pr, Z[r], out[r])


@njit
def policy_into(zbar: np.ndarray, ubar: np.ndarray, K: np.ndarray, ulo: np.ndarray, uhi: np.ndarray,
                ang_z: np.ndarray, zh: np.ndarray, u_out: np.ndarray) -> None:
    """``u_out = sat(ū + K (ẑ − z̄))``, the heading difference wrapped (a linear robot's affine
    policy ``K ẑ + k`` is ``z̄ = 0``, ``ū = k`` and infinite limits)."""
    m, nz = K.shape
    for i in range(m):
        acc = ubar[i]
        for j in range(nz):
            d = zh[j] - zbar[j]
            if ang_z[j]:
                d = wrap_angle(d)
            acc += K[i, j] * d
        u_out[i] = _clip(acc, ulo[i], uhi[i])


@njit
def policy_batch(zbar: np.ndarray, ubar: np.ndarray, K: np.ndarray, ulo: np.ndarray, uhi: np.ndarray,
                 ang_z: np.ndarray, Zh: np.ndarray, out: np.ndarray) -> None:
    """``out[r] = sat(ū + K (Ẑ[r] − z̄))`` for every row (:func:`policy_into`)."""
    for r in range(Zh.shape[0]):
        policy_into(zbar, ubar, K, ulo, uhi, ang_z, Zh[r], out[r])


@njit
def filter_batch(code: int, fp: np.ndarray, ip: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray,
                 landmarks: np.ndarray, n: int, pr: int, GWG: np.ndarray, HVH: np.ndarray, ang_z: np.ndarray,
                 ang_y: np.ndarray, ukf: bool, Zh: np.ndarray, S: np.ndarray, U: np.ndarray, Y: np.ndarray,
                 measured: bool, L_out: np.ndarray) -> None:
    """The online filter of every rollout, in place: the EKF with Jacobians at the estimate
    (``ukf`` False) or the UKF (the transform planning used); angle innovations wrapped.

    Parameters
    ----------
    Zh : numpy.ndarray, shape (R, nz)
        Estimates (updated).
    S : numpy.ndarray, shape (R, nz, nz)
        Filter covariances (updated).
    U : numpy.ndarray, shape (R, m)
        The inputs applied.
    Y : numpy.ndarray, shape (R, p)
        The measurements taken after the step (ignored unless ``measured``).
    measured : bool
        False: a dropout, the filter only predicts.
    L_out : numpy.ndarray, shape (R, nz, p)
        The gains applied (zeros after a prediction only).
    """
    R, nz = Zh.shape
    p = C.shape[0]
    m = U.shape[1]
    Az = np.empty((nz, nz))
    Bz = np.empty((nz, m))
    Cz = np.empty((p, nz))
    xp = np.empty(nz)
    yp = np.empty(p)
    innov = np.empty(p)
    lam, Wm, Wc = ukf_weights(nz)
    # The EKF step's scratch and outputs, once per batch (not per rollout).
    W = ekf_edge_work(nz, p, 1, 1)
    Lw = np.empty((nz, p))
    Sw = np.empty((nz, nz))
    for r in range(R):
        if ukf and measured:
            Snew, L, fb, yb, _, _, _, _ = ukf_filter_step(code, fp, ip, A, B, C, landmarks, n, pr, GWG, HVH,
                                                          Zh[r].copy(), S[r].copy(), U[r], ang_z, ang_y, lam,
                                                          Wm, Wc)
            xp[:] = fb
            yp[:] = yb
        elif ukf:  # a prediction only
            _, fb, _, Snew = ukf_predict(code, fp, A, B, n, GWG, Zh[r].copy(), S[r].copy(), U[r], ang_z,
                                         lam, Wm, Wc)
            xp[:] = fb
            L = np.zeros((nz, p))
        else:
            env_jacobians(code, fp, A, B, n, Zh[r], U[r], Az, Bz)
            env_step(code, fp, A, B, n, Zh[r], U[r], xp)
            if measured:
                env_measure_jacobian(code, ip, C, landmarks, n, pr, xp, Cz)
                env_measure(code, ip, C, landmarks, n, pr, xp, yp)
                predict_update_into(Az, S[r], GWG, Cz, HVH, W, Lw, Sw)
                L, Snew = Lw, Sw
            else:
                Snew = mmt(mm(Az, S[r]), Az) + GWG
                Snew = 0.5 * (Snew + Snew.T)
                L = np.zeros((nz, p))
        if measured:
            for i in range(p):
                d = Y[r, i] - yp[i]
                innov[i] = wrap_angle(d) if ang_y[i] else d
            for j in range(nz):
                acc = xp[j]
                for i in range(p):
                    acc += L[j, i] * innov[i]
                Zh[r, j] = acc
        else:
            Zh[r] = xp
        S[r] = Snew
        L_out[r] = L


@njit
def fly_step(code: int, fp: np.ndarray, ip: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray,
             landmarks: np.ndarray, n: int, pr: int, GWG: np.ndarray, HVH: np.ndarray, ulo: np.ndarray,
             uhi: np.ndarray, ang: int, ang_z: np.ndarray, ang_y: np.ndarray, ukf: bool, zbar: np.ndarray,
             ubar: np.ndarray, K: np.ndarray, Z: np.ndarray, Zh: np.ndarray, S: np.ndarray, w: np.ndarray,
             v: np.ndarray) -> None:
    """One step of ``R`` rollouts of the nonlinear closed loop, in place: the policy
    :func:`policy_batch`, the truth ``z⁺ = F(z, u) + w``, the measurement ``y = h(z⁺) + v`` and
    the online filter :func:`filter_batch`.

    Parameters
    ----------
    zbar : numpy.ndarray, shape (nz,)
    ubar : numpy.ndarray, shape (m,)
    K : numpy.ndarray, shape (m, nz)
    Z, Zh : numpy.ndarray, shape (R, nz)
        True states and estimates (updated).
    S : numpy.ndarray, shape (R, nz, nz)
        Each rollout's filter covariance (updated).
    w : numpy.ndarray, shape (R, nz)
        Process noise as it enters the state, ``G w``.
    v : numpy.ndarray, shape (R, p)
        Measurement noise as it enters, ``H v``.
    """
    R, nz = Z.shape
    U = np.empty((R, ubar.shape[0]))
    policy_batch(zbar, ubar, K, ulo, uhi, ang_z, Zh, U)
    nxt = np.empty_like(Z)
    env_step_batch(code, fp, A, B, n, Z, U, nxt)
    Z[:, :] = nxt + w
    Y = np.empty((R, C.shape[0]))
    env_measure_batch(code, ip, C, landmarks, n, pr, Z, Y)
    Y += v
    filter_batch(code, fp, ip, A, B, C, landmarks, n, pr, GWG, HVH, ang_z, ang_y, ukf, Zh, S, U, Y, True,
                 np.empty((R, nz, C.shape[0])))
