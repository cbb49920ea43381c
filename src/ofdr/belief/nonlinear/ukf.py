"""The UKF: Merwe scaled sigma points, predict and update steps (filterpy's), the statistical
linearisation the planner's beliefs need, and the beliefs of one edge.

Every step runs on scratch (:class:`UkfWork`, allocated once per edge or per rollout) in plain
loops: the matrices are a few rows wide, and the factorisations numpy's LAPACK did (two Cholesky
factors, a solve, two pseudo-inverses, each allocating) cost more than the arithmetic. The
allocating forms :func:`ukf_predict`, :func:`ukf_filter_step`, :func:`ukf_step` (the online filter,
the flights, the reader's re-derivation) run the same functions, so every caller gets the same
numbers to the bit.

The statistical linearisation's pseudo-inverses ``pinv(S)``, ``pinv(S⁻)`` are solves by Cholesky
when the covariance is certifiably well conditioned (``trace(S) · ‖L⁻¹‖²_F < 10¹²`` bounds its
condition number far below the ``10¹⁵`` where numpy's ``pinv`` starts dropping singular values: the
same matrix then, up to rounding); otherwise numpy's ``pinv`` itself runs.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ofdr.belief.nonlinear.ekf import EkfEdgeWork, closed_loop_cov_sized, ekf_edge_work
from ofdr.belief.nonlinear.env import env_jacobians, env_measure, env_step
from ofdr.belief.nonlinear.linalg import chol_apply_sized, chol_sized, copy_into, mm_sized, mmt_sized
from ofdr.problem.robots import wrap_angle
from ofdr.risk._jit import njit, njit_inline

#: Merwe scaled sigma points of the UKF (filterpy's ``MerweScaledSigmaPoints``): alpha, beta, kappa.
UKF_ALPHA, UKF_BETA, UKF_KAPPA = 1.0, 2.0, 0.0

#: A covariance is inverted by Cholesky (not numpy's ``pinv``) when ``trace · ‖L⁻¹‖²_F`` — an upper
#: bound of its condition number — is below this: ``pinv`` (cutoff ``10⁻¹⁵ σ_max``) drops nothing.
COND_BOUND = 1e12


class UkfWork(NamedTuple):
    """Scratch of one UKF step (:func:`ukf_work`) for ``nz`` states and ``p`` measurements
    (``ns = 2 nz + 1`` sigma points); after a step ``S``, ``L``, ``fbar``, ``ybar`` (and ``At``,
    ``Ct`` when regressed) hold its results."""

    Wm: np.ndarray    # (ns,)
    Wc: np.ndarray    # (ns,)
    M: np.ndarray     # (nz, nz)
    Lc: np.ndarray    # (nz, nz), lower (the upper triangle stays zero)
    Xs: np.ndarray    # (ns, nz)
    Fs: np.ndarray    # (ns, nz)
    fbar: np.ndarray  # (nz,)
    Df: np.ndarray    # (ns, nz)
    Sq: np.ndarray    # (nz, nz)
    Sp: np.ndarray    # (nz, nz)
    Xp: np.ndarray    # (ns, nz)
    Ys: np.ndarray    # (ns, p)
    ybar: np.ndarray  # (p,)
    Dy: np.ndarray    # (ns, p)
    Dp: np.ndarray    # (ns, nz)
    Pyy: np.ndarray   # (p, p)
    Lp: np.ndarray    # (p, p)
    Pxy: np.ndarray   # (nz, p)
    L: np.ndarray     # (nz, p)
    LP: np.ndarray    # (nz, p)
    S: np.ndarray     # (nz, nz)
    Dx: np.ndarray    # (ns, nz)
    Pxf: np.ndarray   # (nz, nz)
    At: np.ndarray    # (nz, nz)
    Ct: np.ndarray    # (p, nz)
    Lf: np.ndarray    # (nz, nz)
    cz: np.ndarray    # (nz,)
    cp: np.ndarray    # (p,)


#: The one-dimensional fields of :class:`UkfWork` (the others are matrices).
UKF_WORK_VECTORS = ("Wm", "Wc", "fbar", "ybar", "cz", "cp")


@njit
def ukf_weights(nz: int) -> tuple[float, np.ndarray, np.ndarray]:
    """Merwe scaled sigma-point weights ``(λ, Wm (2nz+1,), Wc (2nz+1,))``."""
    lam = UKF_ALPHA * UKF_ALPHA * (nz + UKF_KAPPA) - nz
    Wm = np.full(2 * nz + 1, 0.5 / (nz + lam))
    Wc = Wm.copy()
    Wm[0] = lam / (nz + lam)
    Wc[0] = lam / (nz + lam) + (1.0 - UKF_ALPHA * UKF_ALPHA + UKF_BETA)
    return lam, Wm, Wc


@njit
def ukf_work(nz: int, p: int) -> UkfWork:
    """A :class:`UkfWork` for ``nz`` states and ``p`` measurements (``2 nz + 1`` sigma points), its
    weights :func:`ukf_weights`'."""
    ns = 2 * nz + 1
    e = np.empty
    _, Wm, Wc = ukf_weights(nz)
    return UkfWork(Wm, Wc, e((nz, nz)), np.zeros((nz, nz)), e((ns, nz)), e((ns, nz)), e(nz),
                   e((ns, nz)), e((nz, nz)), e((nz, nz)), e((ns, nz)), e((ns, p)), e(p), e((ns, p)),
                   e((ns, nz)), e((p, p)), np.zeros((p, p)), e((nz, p)), e((nz, p)), e((nz, p)), e((nz, nz)),
                   e((ns, nz)), e((nz, nz)), e((nz, nz)), e((p, nz)), np.zeros((nz, nz)), e(nz), e(p))


@njit
def _work_with(Wm: np.ndarray, Wc: np.ndarray, nz: int, p: int) -> UkfWork:
    """:func:`ukf_work` with the caller's weights (the allocating forms take them as arguments)."""
    W = ukf_work(nz, p)
    for i in range(Wm.shape[0]):
        W.Wm[i] = Wm[i]
        W.Wc[i] = Wc[i]
    return W


@njit_inline
def _sigma_into(x: np.ndarray, P: np.ndarray, lam: float, W: UkfWork, X: np.ndarray, nz: int) -> None:
    """``2 nz + 1`` sigma points (rows of ``X``): ``x``, ``x ± columns of chol((nz + λ) P)``."""
    M, Lc = W.M, W.Lc
    tr = 0.0
    for i in range(nz):
        for j in range(nz):
            M[i, j] = (nz + lam) * P[i, j]
        tr += M[i, i]
    # A jitter keeps the factor defined for a singular P (a state known exactly).
    jit = 1e-15 * (tr / nz + 1e-300)
    for i in range(nz):
        M[i, i] += jit
    if not chol_sized(M, Lc, nz):
        # numpy's factor (it raises the LinAlgError a non positive definite P always raised)
        copy_into(np.linalg.cholesky(M), Lc)
    for j in range(nz):
        X[0, j] = x[j]
    for k in range(nz):
        for j in range(nz):
            X[k + 1, j] = x[j] + Lc[j, k]
            X[nz + k + 1, j] = x[j] - Lc[j, k]


@njit_inline
def _ut_mean_into(Y: np.ndarray, Wm: np.ndarray, ang_mask: np.ndarray, out: np.ndarray, ns: int,
                  d: int) -> None:
    """Weighted mean of the ``ns`` rows of ``Y (ns, d)``, angles averaged as wrapped differences
    from the first row."""
    for j in range(d):
        acc = 0.0
        if ang_mask[j]:
            for i in range(ns):
                acc += Wm[i] * wrap_angle(Y[i, j] - Y[0, j])
            out[j] = Y[0, j] + acc
        else:
            for i in range(ns):
                acc += Wm[i] * Y[i, j]
            out[j] = acc


@njit_inline
def _residuals_into(Y: np.ndarray, mean: np.ndarray, ang_mask: np.ndarray, D: np.ndarray, ns: int,
                    d: int) -> None:
    """``D = Y − mean`` row by row (``(ns, d)``), angles wrapped."""
    for i in range(ns):
        for j in range(d):
            r = Y[i, j] - mean[j]
            D[i, j] = wrap_angle(r) if ang_mask[j] else r


@njit_inline
def _weighted_outer_into(Da: np.ndarray, Db: np.ndarray, Wc: np.ndarray, out: np.ndarray, ns: int, a_: int,
                         b_: int) -> None:
    """``out = Σ_i Wc_i Da_iᵀ Db_i`` (``(Da.T * Wc) @ Db``; ``Da (ns, a_)``, ``Db (ns, b_)``)."""
    for a in range(a_):
        for b in range(b_):
            acc = 0.0
            for i in range(ns):
                acc += (Da[i, a] * Wc[i]) * Db[i, b]
            out[a, b] = acc


@njit_inline
def _predict_into(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, n: int, GWG: np.ndarray,
                  x: np.ndarray, S: np.ndarray, u: np.ndarray, ang_z: np.ndarray, lam: float,
                  W: UkfWork, nz: int) -> None:
    """The prediction about ``x``: sigma points ``W.Xs``, images ``W.Fs``, mean ``W.fbar``,
    residuals ``W.Df`` and covariance ``W.Sp`` (process noise included)."""
    ns = 2 * nz + 1
    _sigma_into(x, S, lam, W, W.Xs, nz)
    for i in range(ns):
        env_step(code, fp, A, B, n, W.Xs[i], u, W.Fs[i])
    _ut_mean_into(W.Fs, W.Wm, ang_z, W.fbar, ns, nz)
    _residuals_into(W.Fs, W.fbar, ang_z, W.Df, ns, nz)
    _weighted_outer_into(W.Df, W.Df, W.Wc, W.Sq, ns, nz, nz)
    Sq, Sp = W.Sq, W.Sp
    for i in range(nz):  # ½ (M + Mᵀ), M = Sq + GWG
        for j in range(nz):
            Sp[i, j] = 0.5 * ((Sq[i, j] + GWG[i, j]) + (Sq[j, i] + GWG[j, i]))


@njit_inline
def _update_into(code: int, ip: np.ndarray, C: np.ndarray, landmarks: np.ndarray, n: int, pr: int,
                 HVH: np.ndarray, ang_z: np.ndarray, ang_y: np.ndarray, lam: float, W: UkfWork, nz: int,
                 p: int) -> None:
    """The update after :func:`_predict_into` (sigma points drawn afresh from the prediction, as
    filterpy does: the cross covariance then includes the process noise): ``W.ybar``, ``W.Pxy``,
    the gain ``W.L`` and the filtered covariance ``W.S``."""
    ns = 2 * nz + 1
    _sigma_into(W.fbar, W.Sp, lam, W, W.Xp, nz)
    for i in range(ns):
        env_measure(code, ip, C, landmarks, n, pr, W.Xp[i], W.Ys[i])
    _ut_mean_into(W.Ys, W.Wm, ang_y, W.ybar, ns, p)
    _residuals_into(W.Ys, W.ybar, ang_y, W.Dy, ns, p)
    _residuals_into(W.Xp, W.fbar, ang_z, W.Dp, ns, nz)
    _weighted_outer_into(W.Dy, W.Dy, W.Wc, W.Pyy, ns, p, p)
    for i in range(p):
        for j in range(p):
            W.Pyy[i, j] += HVH[i, j]
    _weighted_outer_into(W.Dp, W.Dy, W.Wc, W.Pxy, ns, nz, p)
    # L = Pxy Pyy⁻¹, row by row (Pyy is a covariance plus the sensor noise: positive definite)
    L, cp = W.L, W.cp
    if chol_sized(W.Pyy, W.Lp, p):
        for c in range(nz):
            for i in range(p):
                cp[i] = W.Pxy[c, i]
            chol_apply_sized(W.Lp, cp, p)
            for i in range(p):
                L[c, i] = cp[i]
    else:  # numpy's solve (its LinAlgError for a singular Pyy)
        copy_into(np.linalg.solve(W.Pyy.T, W.Pxy.T).T, L)
    # S⁺ = S⁻ − L Pyy Lᵀ, symmetrised
    mm_sized(L, W.Pyy, W.LP, nz, p, p)
    mmt_sized(W.LP, L, W.Sq, nz, p, nz)
    for i in range(nz):
        for j in range(nz):
            W.M[i, j] = W.Sp[i, j] - W.Sq[i, j]
    for i in range(nz):
        for j in range(nz):
            W.S[i, j] = 0.5 * (W.M[i, j] + W.M[j, i])


@njit_inline
def _inverse_rows_into(Mat: np.ndarray, Rhs: np.ndarray, out: np.ndarray, W: UkfWork, nz: int,
                       k: int) -> None:
    """``out = (pinv(Mat) Rhs)ᵀ`` for a covariance ``Mat (nz, nz)``, ``Rhs (nz, k)``: by Cholesky
    when :data:`COND_BOUND` certifies ``Mat`` well conditioned, else by numpy's ``pinv``."""
    Lf, cz = W.Lf, W.cz
    ok = chol_sized(Mat, Lf, nz)
    if ok:
        tr = 0.0
        fro = 0.0  # ‖Lf⁻¹‖²_F, column by column of Lf⁻¹ (forward substitution of e_k)
        for e in range(nz):
            tr += Mat[e, e]
            for i in range(nz):
                acc = 1.0 if i == e else 0.0
                for l in range(e, i):
                    acc -= Lf[i, l] * cz[l]
                cz[i] = acc / Lf[i, i] if i >= e else 0.0
                fro += cz[i] * cz[i]
        ok = fro * tr < COND_BOUND
    if ok:
        for c in range(k):
            for i in range(nz):
                cz[i] = Rhs[i, c]
            chol_apply_sized(Lf, cz, nz)
            for i in range(nz):
                out[c, i] = cz[i]
    else:
        copy_into((np.linalg.pinv(Mat) @ Rhs).T, out)


@njit_inline
def _regress_into(x: np.ndarray, S: np.ndarray, ang_z: np.ndarray, W: UkfWork, nz: int, p: int) -> None:
    """The statistical linearisation after :func:`_update_into`: ``W.At = (pinv(S) Pxf)ᵀ`` of the
    dynamics (``Pxf`` the prior's sigma points' cross covariance with their images) and
    ``W.Ct = (pinv(S⁻) Pxy)ᵀ`` of the sensor."""
    ns = 2 * nz + 1
    _residuals_into(W.Xs, x, ang_z, W.Dx, ns, nz)
    _weighted_outer_into(W.Dx, W.Df, W.Wc, W.Pxf, ns, nz, nz)
    _inverse_rows_into(S, W.Pxf, W.At, W, nz, nz)
    _inverse_rows_into(W.Sp, W.Pxy, W.Ct, W, nz, p)


@njit
def ukf_predict(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, n: int, GWG: np.ndarray,
                x: np.ndarray, S: np.ndarray, u: np.ndarray, ang_z: np.ndarray, lam: float, Wm: np.ndarray,
                Wc: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The UKF's prediction about ``x``: sigma points ``Xs``, the predicted mean ``x⁻``, residuals
    ``Df = Fs − x⁻`` of the images and covariance ``S⁻`` (process noise included)."""
    W = _work_with(Wm, Wc, x.shape[0], 1)
    _predict_into(code, fp, A, B, n, GWG, x, S, u, ang_z, lam, W, x.shape[0])
    return W.Xs.copy(), W.fbar.copy(), W.Df.copy(), W.Sp.copy()


@njit
def ukf_filter_step(code: int, fp: np.ndarray, ip: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray,
                    landmarks: np.ndarray, n: int, pr: int, GWG: np.ndarray, HVH: np.ndarray, x: np.ndarray,
                    S: np.ndarray, u: np.ndarray, ang_z: np.ndarray, ang_y: np.ndarray, lam: float,
                    Wm: np.ndarray, Wc: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                             np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One UKF predict + update step about ``x`` (filterpy's: the update draws sigma points afresh
    from the predicted mean and covariance): what a flight needs. Returns ``S⁺, L, x⁻, ŷ`` (the
    filtered covariance, the gain, the predicted state and measurement means) and ``Xs, Df, S⁻,
    Pxy`` (the prediction's sigma points and residuals, the predicted covariance, the cross
    covariance)."""
    W = _work_with(Wm, Wc, x.shape[0], C.shape[0])
    ukf_filter_step_into(code, fp, ip, A, B, C, landmarks, n, pr, GWG, HVH, x, S, u, ang_z, ang_y, lam, W)
    return (W.S.copy(), W.L.copy(), W.fbar.copy(), W.ybar.copy(), W.Xs.copy(), W.Df.copy(), W.Sp.copy(),
            W.Pxy.copy())


@njit
def ukf_filter_step_into(code: int, fp: np.ndarray, ip: np.ndarray, A: np.ndarray, B: np.ndarray,
                         C: np.ndarray, landmarks: np.ndarray, n: int, pr: int, GWG: np.ndarray,
                         HVH: np.ndarray, x: np.ndarray, S: np.ndarray, u: np.ndarray, ang_z: np.ndarray,
                         ang_y: np.ndarray, lam: float, W: UkfWork) -> None:
    """:func:`ukf_filter_step` on scratch (a rollout's filter: nothing allocated).

    Parameters
    ----------
    code, fp, ip, A, B, C, landmarks, n, pr, GWG, HVH, ang_z, ang_y
        The Z-space model as :func:`ukf_filter_step` takes it (``C (p, nz)``, ``GWG (nz, nz)``,
        ``HVH (p, p)``).
    x : numpy.ndarray, shape (nz,)
        The estimate before the step.
    S : numpy.ndarray, shape (nz, nz)
        Its covariance. ``x`` and ``S`` are read before ``W`` is written: they may be ``W.fbar``,
        ``W.S`` of the step before.
    u : numpy.ndarray, shape (m,)
    lam : float
        :func:`ukf_weights`' ``λ``.
    W : UkfWork
        Scratch for ``nz`` states, ``p`` measurements (:func:`ukf_work`; its weights are used).
        After the call ``W.S (nz, nz)``, ``W.L (nz, p)``, ``W.fbar (nz,)``, ``W.ybar (p,)`` hold
        ``S⁺, L, x⁻, ŷ``.
    """
    _predict_into(code, fp, A, B, n, GWG, x, S, u, ang_z, lam, W, x.shape[0])
    _update_into(code, ip, C, landmarks, n, pr, HVH, ang_z, ang_y, lam, W, x.shape[0], C.shape[0])


@njit
def ukf_step(code: int, fp: np.ndarray, ip: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray,
             landmarks: np.ndarray, n: int, pr: int, GWG: np.ndarray, HVH: np.ndarray, x: np.ndarray,
             S: np.ndarray, u: np.ndarray, ang_z: np.ndarray, ang_y: np.ndarray, lam: float, Wm: np.ndarray,
             Wc: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`ukf_filter_step` and the regression (statistical linearisation) matrices of the
    dynamics and the sensor the planner's beliefs need. Returns ``S⁺, L, Ã, C̃, x⁻, ŷ``.

    A flight needs no ``Ã, C̃``, so flights call :func:`ukf_filter_step` (the same ``S⁺, L, x⁻,
    ŷ``, bit for bit)."""
    W = _work_with(Wm, Wc, x.shape[0], C.shape[0])
    ukf_filter_step_into(code, fp, ip, A, B, C, landmarks, n, pr, GWG, HVH, x, S, u, ang_z, ang_y, lam, W)
    _regress_into(x, S, ang_z, W, x.shape[0], C.shape[0])
    return W.S.copy(), W.L.copy(), W.At.copy(), W.Ct.copy(), W.fbar.copy(), W.ybar.copy()


@njit
def ukf_edge(code: int, fp: np.ndarray, ip: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray,
             landmarks: np.ndarray, n: int, pr: int, Gz: np.ndarray, Hz: np.ndarray, GWG: np.ndarray,
             HVH: np.ndarray, noise: np.ndarray, Z: np.ndarray, U: np.ndarray, Kz: np.ndarray,
             Pi0: np.ndarray, S0: np.ndarray, ang_z: np.ndarray, ang_y: np.ndarray, Pi_out: np.ndarray,
             S_out: np.ndarray, L_out: np.ndarray) -> None:
    """Per-step ``Π, S, L`` of one edge with the UKF about the nominal (:func:`ukf_edge_into` with
    its scratch allocated)."""
    nz, p = Z.shape[1], C.shape[0]
    EW = ekf_edge_work(nz, p, Gz.shape[1], Hz.shape[1])
    ukf_edge_into(code, fp, ip, A, B, C, landmarks, n, pr, Gz, Hz, GWG, HVH, noise, Z, U, Kz, Pi0, S0, ang_z,
                  ang_y, Pi_out, S_out, L_out, ukf_work(nz, p), EW, np.empty((nz, nz)),
                  np.empty((nz, U.shape[1])))


@njit
def ukf_edge_into(code: int, fp: np.ndarray, ip: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray,
                  landmarks: np.ndarray, n: int, pr: int, Gz: np.ndarray, Hz: np.ndarray, GWG: np.ndarray,
                  HVH: np.ndarray, noise: np.ndarray, Z: np.ndarray, U: np.ndarray, Kz: np.ndarray,
                  Pi0: np.ndarray, S0: np.ndarray, ang_z: np.ndarray, ang_y: np.ndarray, Pi_out: np.ndarray,
                  S_out: np.ndarray, L_out: np.ndarray, W: UkfWork, EW: EkfEdgeWork, Az: np.ndarray,
                  Bz: np.ndarray) -> None:
    """Per-step ``Π, S, L`` of one edge with the UKF about the nominal (:func:`ukf_step`'s
    numbers, on scratch). The built-in robots' state sizes (3, 4) get a copy with the size as a
    constant, as :func:`~ofdr.belief.nonlinear.ekf.ekf_edge_into` does (the same operations, the
    same numbers).

    Parameters
    ----------
    code, fp, ip, A, B, C, landmarks, n, pr, Gz, Hz, GWG, HVH, noise, ang_z, ang_y
        The Z-space model (``C (p, nz)``, ``Gz (nz, q)``, ``Hz (p, r)``, ``noise (q + r, q + r)``).
    Z : numpy.ndarray, shape (T + 1, nz)
        The nominal states.
    U : numpy.ndarray, shape (T, m)
        The nominal inputs.
    Kz : numpy.ndarray, shape (T, m, nz)
        The policy's gains.
    Pi0, S0 : numpy.ndarray, shapes (2nz, 2nz), (nz, nz)
        The joint and the filter covariance at the edge's start.
    Pi_out, S_out, L_out : numpy.ndarray, shapes (T, 2nz, 2nz), (T, nz, nz), (T, nz, p)
        Written: each step's joint covariance, filter covariance and gain.
    W : UkfWork
        The UKF's scratch for ``nz`` states and ``p`` measurements (:func:`ukf_work`).
    EW : EkfEdgeWork
        The closed loop's scratch (:func:`~ofdr.belief.nonlinear.ekf.ekf_edge_work`).
    Az, Bz : numpy.ndarray, shapes (nz, nz), (nz, m)
        Scratch for the Jacobians (the input Jacobian enters the closed loop; the dynamics' is the
        statistical linearisation's ``Ã``).
    """
    nz = Z.shape[1]
    if nz == 3:
        _ukf_edge_sized(code, fp, ip, A, B, C, landmarks, n, pr, Gz, Hz, GWG, HVH, noise, Z, U, Kz, Pi0, S0,
                        ang_z, ang_y, Pi_out, S_out, L_out, W, EW, Az, Bz, 3)
    elif nz == 4:
        _ukf_edge_sized(code, fp, ip, A, B, C, landmarks, n, pr, Gz, Hz, GWG, HVH, noise, Z, U, Kz, Pi0, S0,
                        ang_z, ang_y, Pi_out, S_out, L_out, W, EW, Az, Bz, 4)
    else:
        _ukf_edge_sized(code, fp, ip, A, B, C, landmarks, n, pr, Gz, Hz, GWG, HVH, noise, Z, U, Kz, Pi0, S0,
                        ang_z, ang_y, Pi_out, S_out, L_out, W, EW, Az, Bz, nz)


@njit_inline
def _ukf_edge_sized(code: int, fp: np.ndarray, ip: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray,
                    landmarks: np.ndarray, n: int, pr: int, Gz: np.ndarray, Hz: np.ndarray, GWG: np.ndarray,
                    HVH: np.ndarray, noise: np.ndarray, Z: np.ndarray, U: np.ndarray, Kz: np.ndarray,
                    Pi0: np.ndarray, S0: np.ndarray, ang_z: np.ndarray, ang_y: np.ndarray, Pi_out: np.ndarray,
                    S_out: np.ndarray, L_out: np.ndarray, W: UkfWork, EW: EkfEdgeWork, Az: np.ndarray,
                    Bz: np.ndarray, nz: int) -> None:
    """:func:`ukf_edge_into` for ``nz`` states."""
    T, m = U.shape
    p, q, r = C.shape[0], Gz.shape[1], Hz.shape[1]
    lam = UKF_ALPHA * UKF_ALPHA * (nz + UKF_KAPPA) - nz
    for t in range(T):
        env_jacobians(code, fp, A, B, n, Z[t], U[t], Az, Bz)
        S = S0 if t == 0 else S_out[t - 1]
        _predict_into(code, fp, A, B, n, GWG, Z[t], S, U[t], ang_z, lam, W, nz)
        _update_into(code, ip, C, landmarks, n, pr, HVH, ang_z, ang_y, lam, W, nz, p)
        _regress_into(Z[t], S, ang_z, W, nz, p)
        copy_into(W.S, S_out[t])
        copy_into(W.L, L_out[t])
        mm_sized(W.L, W.Ct, EW.LC, nz, p, nz)
        closed_loop_cov_sized(W.At, Bz, Kz[t], W.L, Gz, Hz, noise, Pi0 if t == 0 else Pi_out[t - 1], EW,
                               Pi_out[t], nz, m, p, q, r)
