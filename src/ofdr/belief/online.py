"""One step of one robot's online filter and policy, in one compiled call (``ofdr.Controller``).

A controller in a user's loop steps one robot at a time, so the cost of a step is mostly the cost
of getting into compiled code: :func:`online_step` does the EKF (or, for a linear robot, the Kalman
filter: the same equations with constant Jacobians) predict and update, the consistency monitor's
two statistics and the next input in a single call. The arithmetic of the filter is that of
:func:`ofdr.belief.nonlinear.filter_batch` (the same kernels, the innovation added in the same
order), which ``ofdr validate`` flies.
"""

from __future__ import annotations

import math

import numpy as np

from ofdr.belief.nonlinear import (
    _clip,
    chol_solve,
    ekf_predict_update,
    env_jacobians,
    env_measure,
    env_measure_jacobian,
    env_step,
    mm,
    mmt,
)
from ofdr.problem.robots import wrap_angle
from ofdr.risk._jit import njit


@njit
def online_step(code, fp, ip, A, B, C, landmarks, n, pr, GWG, HVH, ang_z, ang_y, zh, S, u, y, measured,
                zbar, ubar, K, ulo, uhi, has_next, mean, cov_inv, zh_out, S_out, u_out, L_out):
    """The filter after input ``u`` and measurement ``y``, the monitor and the next input.

    Parameters
    ----------
    zh : numpy.ndarray, shape (nz,)
    S : numpy.ndarray, shape (nz, nz)
        Estimate and error covariance before the step.
    u : numpy.ndarray, shape (m,)
        The input held over the step.
    y : numpy.ndarray, shape (p,)
        The measurement after the step (ignored unless ``measured``).
    zbar, ubar, K : numpy.ndarray, shapes (nz,), (m,), (m, nz)
        The next step's policy ``u = sat(ū + K (ẑ − z̄))`` (heading difference wrapped; a linear
        robot's affine policy is ``z̄ = 0``, ``ū = k`` with infinite limits).
    has_next : bool
        Whether there is a next input (False after the plan's last step: ``u_out`` untouched).
    mean, cov_inv : numpy.ndarray, shapes (nz,), (nz, nz)
        The planned belief at the next step: its mean and inverse covariance.
    zh_out, S_out, u_out, L_out : numpy.ndarray
        Written: the new estimate, covariance, the next input and the gain applied (zeros
        without a measurement).

    Returns
    -------
    nis : float
        The normalised innovation squared ``νᵀ Σ⁻¹ ν`` (``Σ = C̃ S⁻ C̃ᵀ + HVHᵀ``); NaN without a
        measurement.
    d2 : float
        ``(ẑ⁺ − z̄)ᵀ cov_inv (ẑ⁺ − z̄)``, the estimate's squared distance from the planned belief.
    """
    nz = zh.shape[0]
    p = C.shape[0]
    m = u.shape[0]
    Az = np.empty((nz, nz))
    Bz = np.empty((nz, m))
    xp = np.empty(nz)
    env_jacobians(code, fp, A, B, n, zh, u, Az, Bz)
    env_step(code, fp, A, B, n, zh, u, xp)
    Sp = mmt(mm(Az, S), Az) + GWG
    Sp = 0.5 * (Sp + Sp.T)
    nis = math.nan
    if measured:
        Cz = np.empty((p, nz))
        yp = np.empty(p)
        env_measure_jacobian(code, ip, C, landmarks, n, pr, xp, Cz)
        env_measure(code, ip, C, landmarks, n, pr, xp, yp)
        L, Snew = ekf_predict_update(Az, S, GWG, Cz, HVH)
        innov = np.empty((p, 1))
        for i in range(p):
            d = y[i] - yp[i]
            innov[i, 0] = wrap_angle(d) if ang_y[i] else d
        for j in range(nz):
            acc = xp[j]
            for i in range(p):
                acc += L[j, i] * innov[i, 0]
            zh_out[j] = acc
        S_out[:, :] = Snew
        L_out[:, :] = L
        ok, X = chol_solve(mmt(mm(Cz, Sp), Cz) + HVH, innov)
        nis = 0.0
        for i in range(p):
            nis += innov[i, 0] * X[i, 0]
        if not ok:
            nis = math.inf
    else:
        zh_out[:] = xp
        S_out[:, :] = Sp
        L_out[:, :] = 0.0
    dz = np.empty(nz)
    for j in range(nz):
        d = zh_out[j] - mean[j]
        dz[j] = wrap_angle(d) if ang_z[j] else d
    d2 = 0.0
    for i in range(nz):
        acc = 0.0
        for j in range(nz):
            acc += cov_inv[i, j] * dz[j]
        d2 += dz[i] * acc
    if has_next:
        for i in range(m):
            acc = ubar[i]
            for j in range(nz):
                d = zh_out[j] - zbar[j]
                if ang_z[j]:
                    d = wrap_angle(d)
                acc += K[i, j] * d
            u_out[i] = _clip(acc, ulo[i], uhi[i])
    return nis, d2
