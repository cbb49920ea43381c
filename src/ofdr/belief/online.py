"""The online EKF step on scratch arrays, and a controller's whole step in one compiled call
(``ofdr.Controller``).

:func:`ekf_step_into` is the EKF (Jacobians at the estimate; for a linear robot the Kalman filter,
its Jacobians being constant) predict and update in the arithmetic of
:func:`ofdr.belief.nonlinear.ekf_predict_update` and :func:`~ofdr.belief.nonlinear.filter_batch`
(the same kernels, loop orders and innovation order, so all give the same estimates), on scratch
arrays made once by :func:`ekf_work`: the small matrices of a step cost more to allocate than to
compute. :func:`online_step` is a controller's
whole step in one compiled call: entering compiled code once is most of the cost of a step.
"""

from __future__ import annotations

import math

import numpy as np

from ofdr.belief.nonlinear import (
    _chol_apply,
    _chol_inplace,
    env_jacobians,
    env_measure,
    env_measure_jacobian,
    env_step,
    mm_into,
    mmt_into,
    policy_into,
)
from ofdr.problem.robots import wrap_angle
from ofdr.risk._jit import njit

#: :func:`ekf_work`'s scratch arrays.
EkfWork = tuple[np.ndarray, ...]


@njit
def _add_into(M: np.ndarray, D: np.ndarray) -> None:
    """``M += D`` in plain loops (numba's array expression costs more than the arithmetic at these
    sizes; the same values)."""
    for i in range(M.shape[0]):
        for j in range(M.shape[1]):
            M[i, j] += D[i, j]


@njit
def _symmetrise(M: np.ndarray) -> None:
    """``M ← (M + Mᵀ) / 2`` in place (the same values as the out-of-place form)."""
    n = M.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            s = 0.5 * (M[i, j] + M[j, i])
            M[i, j] = s
            M[j, i] = s


@njit
def ekf_work(nz: int, p: int, m: int) -> EkfWork:
    """Scratch arrays of :func:`ekf_step_into` for a state of ``nz``, ``p`` measurements and
    ``m`` inputs: ``(Az, Bz, Cz, xp, yp, T1, Sp, CS, M, Lc, X, col, IKC, T2, T3, T4, innov)``."""
    return (np.empty((nz, nz)), np.empty((nz, m)), np.empty((p, nz)), np.empty(nz), np.empty(p),
            np.empty((nz, nz)), np.empty((nz, nz)), np.empty((p, nz)), np.empty((p, p)), np.zeros((p, p)),
            np.empty((p, nz)), np.empty(p), np.empty((nz, nz)), np.empty((nz, nz)), np.empty((nz, p)),
            np.empty((nz, nz)), np.empty(p))


@njit
def ekf_step_into(code: int, fp: np.ndarray, ip: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray,
                  landmarks: np.ndarray, n: int, pr: int, GWG: np.ndarray, HVH: np.ndarray, ang_y: np.ndarray,
                  zh: np.ndarray, S: np.ndarray, u: np.ndarray, y: np.ndarray, measured: bool, work: EkfWork,
                  zh_out: np.ndarray, S_out: np.ndarray, L_out: np.ndarray) -> float:
    """One EKF step after input ``u``: predict, and update with ``y`` when ``measured``.

    Parameters
    ----------
    zh : numpy.ndarray, shape (nz,)
    S : numpy.ndarray, shape (nz, nz)
        Estimate and error covariance before the step (may be ``zh_out``/``S_out`` themselves).
    u : numpy.ndarray, shape (m,)
    y : numpy.ndarray, shape (p,)
        The measurement after the step (read only when ``measured``).
    work : tuple
        :func:`ekf_work`'s arrays. After the call ``work[6]`` is the predicted covariance ``S⁻``
        and ``work[8]`` the innovation covariance ``Σ = C̃ S⁻ C̃ᵀ + HVHᵀ``.
    zh_out, S_out, L_out : numpy.ndarray, shapes (nz,), (nz, nz), (nz, p)
        Written: the estimate, covariance and gain (zeros without a measurement).

    Returns
    -------
    float
        The normalised innovation squared ``νᵀ Σ⁻¹ ν``; NaN without a measurement, inf when ``Σ``
        is not positive definite (the update then uses ``C̃ S⁻`` unsolved, as ``filter_batch``).
    """
    Az, Bz, Cz, xp, yp, T1, Sp, CS, M, Lc, X, col, IKC, T2, T3, T4, innov = work
    nz = zh.shape[0]
    p = C.shape[0]
    env_jacobians(code, fp, A, B, n, zh, u, Az, Bz)
    env_step(code, fp, A, B, n, zh, u, xp)
    mm_into(Az, S, T1)
    mmt_into(T1, Az, Sp)
    _add_into(Sp, GWG)
    _symmetrise(Sp)
    if not measured:
        for i in range(nz):
            zh_out[i] = xp[i]
            for j in range(nz):
                S_out[i, j] = Sp[i, j]
            for j in range(p):
                L_out[i, j] = 0.0
        return math.nan
    env_measure_jacobian(code, ip, C, landmarks, n, pr, xp, Cz)
    env_measure(code, ip, C, landmarks, n, pr, xp, yp)
    mm_into(Cz, Sp, CS)
    mmt_into(CS, Cz, M)
    _add_into(M, HVH)
    for i in range(p):
        for j in range(nz):
            X[i, j] = CS[i, j]
    ok = _chol_inplace(M, Lc)
    if ok:
        for c in range(nz):
            for i in range(p):
                col[i] = X[i, c]
            _chol_apply(Lc, col)
            for i in range(p):
                X[i, c] = col[i]
    for i in range(nz):
        for j in range(p):
            L_out[i, j] = X[j, i]
    mm_into(L_out, Cz, IKC)
    for i in range(nz):
        for j in range(nz):
            IKC[i, j] = (1.0 if i == j else 0.0) - IKC[i, j]
    mm_into(IKC, Sp, T2)
    mmt_into(T2, IKC, S_out)
    mm_into(L_out, HVH, T3)
    mmt_into(T3, L_out, T4)
    _add_into(S_out, T4)
    _symmetrise(S_out)
    for i in range(p):
        d = y[i] - yp[i]
        innov[i] = wrap_angle(d) if ang_y[i] else d
    for j in range(nz):
        acc = xp[j]
        for i in range(p):
            acc += L_out[j, i] * innov[i]
        zh_out[j] = acc
    if not ok:
        return math.inf
    # νᵀ Σ⁻¹ ν = ‖Lc⁻¹ ν‖² with the Cholesky factor of Σ the update used.
    nis = 0.0
    for i in range(p):
        acc = innov[i]
        for k in range(i):
            acc -= Lc[i, k] * col[k]
        col[i] = acc / Lc[i, i]
        nis += col[i] * col[i]
    return nis


@njit
def online_step(code: int, fp: np.ndarray, ip: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray,
                landmarks: np.ndarray, n: int, pr: int, GWG: np.ndarray, HVH: np.ndarray, ang_z: np.ndarray,
                ang_y: np.ndarray, zh: np.ndarray, S: np.ndarray, u: np.ndarray, y: np.ndarray,
                measured: bool,
                zbar: np.ndarray, ubar: np.ndarray, K: np.ndarray, ulo: np.ndarray, uhi: np.ndarray,
                has_next: bool, mean: np.ndarray, cov_inv: np.ndarray, zh_out: np.ndarray, S_out: np.ndarray,
                u_out: np.ndarray, L_out: np.ndarray) -> tuple[float, float]:
    """A controller's step: the EKF after input ``u`` and measurement ``y``
    (:func:`ekf_step_into`), the monitor's distance and the next input
    (:func:`~ofdr.belief.nonlinear.policy_into`).

    Parameters
    ----------
    zbar, ubar, K : numpy.ndarray, shapes (nz,), (m,), (m, nz)
        The next step's policy.
    has_next : bool
        Whether there is a next input (False after the plan's last step: ``u_out`` untouched).
    mean, cov_inv : numpy.ndarray, shapes (nz,), (nz, nz)
        The planned belief at the next step: its mean and inverse covariance.

    Returns
    -------
    nis : float
        See :func:`ekf_step_into`.
    d2 : float
        ``(ẑ⁺ − z̄)ᵀ cov_inv (ẑ⁺ − z̄)`` (heading difference wrapped).
    """
    nz = zh.shape[0]
    work = ekf_work(nz, C.shape[0], u.shape[0])
    nis = ekf_step_into(code, fp, ip, A, B, C, landmarks, n, pr, GWG, HVH, ang_y, zh, S, u, y, measured,
                        work, zh_out, S_out, L_out)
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
        policy_into(zbar, ubar, K, ulo, uhi, ang_z, zh_out, u_out)
    return nis, d2
