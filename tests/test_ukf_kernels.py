"""The UKF step in plain loops on scratch (``belief/nonlinear/ukf.py``) against the same step written
with numpy's LAPACK (Cholesky factors, a solve, pseudo-inverses), the form it replaced: equal to
rounding on every built-in nonlinear robot, numpy's ``pinv`` itself where the covariance is too
ill-conditioned for a Cholesky solve to stand in for it, and the edge's beliefs on used scratch
equal to the step-by-step composition."""

from __future__ import annotations

import numpy as np
import pytest

import ofdr.belief.nonlinear as nl
from ofdr.belief.nonlinear import ukf as ukf_mod
from ofdr.belief.nonlinear.edges import ukf_beliefs
from ofdr.belief.nonlinear.ekf import _closed_loop_cov
from ofdr.problem import builtin
from ofdr.problem.geometry import ConvexPolygon
from ofdr.problem.robots import wrap_angle
from ofdr.problem.scenario import Obstacle


def _model(name, estimated=False):
    sc = builtin.get(name)
    if estimated:  # a cart measured relative to the robot: two obstacle states, nz = 5 (the generic copy)
        cart = Obstacle(ConvexPolygon.box(-0.2, 0.2, -0.2, 0.2), "cart", kind="estimated",
                        motion="random-walk", mean=np.array([1.0, 1.0]), cov=1e-2 * np.eye(2),
                        process_cov=1e-4 * np.eye(2), sensor="relative", sensor_cov=1e-3 * np.eye(2))
        sc = sc.replace(obstacles=(*sc.obstacles, cart))
    prop = nl.NonlinearPropagator(sc, estimator="ukf")
    return prop, nl.KernelModel.of(prop.model)


def _sigma(m, P, lam):
    nz = m.size
    M = (nz + lam) * P
    Lc = np.linalg.cholesky(M + 1e-15 * (np.trace(M) / nz + 1e-300) * np.eye(nz))
    return np.vstack([m, m + Lc.T, m - Lc.T])


def _mean(Y, Wm, ang):
    out = Wm @ Y
    for j in np.flatnonzero(ang):
        out[j] = Y[0, j] + Wm @ np.array([wrap_angle(a - Y[0, j]) for a in Y[:, j]])
    return out


def _res(Y, m, ang):
    D = Y - m
    for j in np.flatnonzero(ang):
        D[:, j] = [wrap_angle(d) for d in D[:, j]]
    return D


def _lapack_step(k, x, S, u, lam, Wm, Wc):
    """The UKF step and its regression as numpy writes them (the kernels' pre-rewrite form)."""
    p = k.C.shape[0]
    Xs = _sigma(x, S, lam)
    Fs = np.empty_like(Xs)
    for i in range(Xs.shape[0]):
        nl.env_step(k.code, k.fp, k.A, k.B, k.n, Xs[i].copy(), u, Fs[i])
    fbar = _mean(Fs, Wm, k.ang_z)
    Df = _res(Fs, fbar, k.ang_z)
    Sp = (Df.T * Wc) @ Df + k.GWG
    Sp = 0.5 * (Sp + Sp.T)
    Xp = _sigma(fbar, Sp, lam)
    Ys = np.empty((Xp.shape[0], p))
    for i in range(Xp.shape[0]):
        nl.env_measure(k.code, k.ip, k.C, k.landmarks, k.n, k.pr, Xp[i].copy(), Ys[i])
    ybar = _mean(Ys, Wm, k.ang_y)
    Dy = _res(Ys, ybar, k.ang_y)
    Dp = _res(Xp, fbar, k.ang_z)
    Pyy = (Dy.T * Wc) @ Dy + k.HVH
    Pxy = (Dp.T * Wc) @ Dy
    L = np.linalg.solve(Pyy.T, Pxy.T).T
    Snew = Sp - L @ Pyy @ L.T
    Snew = 0.5 * (Snew + Snew.T)
    Pxf = (_res(Xs, x, k.ang_z).T * Wc) @ Df
    At = (np.linalg.pinv(S) @ Pxf).T
    Ct = (np.linalg.pinv(Sp) @ Pxy).T
    return Snew, L, At, Ct, fbar, ybar


def _step(k, x, S, u):
    lam, Wm, Wc = nl.ukf_weights(x.size)
    return nl.ukf_step(k.code, k.fp, k.ip, k.A, k.B, k.C, k.landmarks, k.n, k.pr, k.GWG, k.HVH, x.copy(),
                       S.copy(), u, k.ang_z, k.ang_y, lam, Wm, Wc)


@pytest.mark.parametrize("name", ["unicycle", "car", "flytrap"])
def test_the_ukf_step_in_loops_equals_numpys_lapack_form(name):
    prop, k = _model(name)
    nz, m = prop.model.nz, k.B.shape[1]
    lam, Wm, Wc = nl.ukf_weights(nz)
    rng = np.random.default_rng(3)
    for _ in range(25):
        x = prop.root_mean + rng.normal(scale=0.3, size=nz)
        x[2] = rng.uniform(-4.0, 4.0)  # headings across the wrap
        G = rng.normal(size=(nz, nz)) * rng.uniform(0.01, 0.3)
        S = G @ G.T + 1e-5 * np.eye(nz)
        u = rng.normal(size=m) * 0.3
        got = _step(k, x, S, u)
        want = _lapack_step(k, x, S, u, lam, Wm, Wc)
        for g, w, what in zip(got, want, ("S", "L", "At", "Ct", "fbar", "ybar"), strict=True):
            # At, Ct carry S⁻¹: rounding grows with its condition (≤ 1e5 here), so an absolute
            # tolerance on the matrix's scale (its structural zeros come out as ±1e-12)
            np.testing.assert_allclose(g, w, rtol=1e-9, atol=1e-10 * max(1.0, np.abs(w).max()), err_msg=what)


@pytest.mark.parametrize("small,by_pinv", [(0.0, True), (1e-17, True), (1e-14, True), (1e-11, False)])
def test_an_ill_conditioned_covariance_takes_numpys_pinv(small, by_pinv):
    """A state (almost) known exactly. A singular covariance has no Cholesky factor; at 1e-17 and
    1e-14 it has one, but ``trace · ‖L⁻¹‖²_F`` exceeds :data:`COND_BOUND`, so numpy's ``pinv`` runs
    (which drops the 1e-17 direction: a Cholesky inverse would put 1e17-sized entries there); at
    1e-11 the bound admits the Cholesky solve, which then equals ``pinv`` to rounding (the
    condition number, 4e9, times machine precision)."""
    prop, k = _model("unicycle")
    lam, Wm, Wc = nl.ukf_weights(3)
    x = prop.root_mean.copy()
    S = np.diag([0.04, 0.02, small])
    u = np.array([0.4, 0.1])
    if small:
        fro = np.linalg.norm(np.linalg.inv(np.linalg.cholesky(S))) ** 2
        assert (fro * np.trace(S) > ukf_mod.COND_BOUND) == by_pinv
    got = _step(k, x, S, u)
    want = _lapack_step(k, x, S, u, lam, Wm, Wc)
    cond = 0.04 / small if small else np.inf
    tol = 1e-9 if by_pinv else 100 * np.finfo(float).eps * cond
    np.testing.assert_allclose(got[2], want[2], rtol=tol, atol=tol)
    if small == 1e-17:
        # pinv dropped the heading: Ã has no heading column, where an inverse would recover the
        # Jacobian's (py moves with the heading: v dt cos θ)
        Az, Bz = np.empty((3, 3)), np.empty((3, 2))
        nl.env_jacobians(k.code, k.fp, k.A, k.B, k.n, x, u, Az, Bz)
        assert np.abs(Az[:2, 2]).max() > 1e-3
        assert np.abs(got[2][:, 2]).max() < 1e-6


def _inverse_rows(Mat, Rhs, monkeypatch):
    """``_inverse_rows_into`` run as Python (its helpers compiled), counting numpy ``pinv`` calls:
    which branch the kernel's condition bound chose."""
    calls = []
    real = np.linalg.pinv
    monkeypatch.setattr(np.linalg, "pinv", lambda a: calls.append(1) or real(a))
    nz, k = Rhs.shape
    W = getattr(ukf_mod.ukf_work, "py_func", ukf_mod.ukf_work)(nz, 1)
    out = np.empty((k, nz))
    getattr(ukf_mod._inverse_rows_into, "py_func", ukf_mod._inverse_rows_into)(Mat, Rhs, out, W, nz, k)
    return out, bool(calls)


def _spd(rng, nz, cond):
    Q = np.linalg.qr(rng.normal(size=(nz, nz)))[0]
    lam = np.geomspace(1.0, 1.0 / cond, nz) * rng.uniform(0.01, 1.0)
    return (Q * lam) @ Q.T


@pytest.mark.parametrize("nz", [3, 4, 5])
def test_the_condition_bound_decides_cholesky_or_pinv(nz, monkeypatch):
    """Dense covariances (every forward-substitution term in play): the kernel solves by Cholesky
    exactly when ``trace(S) · trace(S⁻¹)`` (= ``trace · ‖L⁻¹‖²_F``) is below :data:`COND_BOUND`,
    and either way returns ``(pinv(S) R)ᵀ`` — to rounding of order the condition number times
    machine precision on the Cholesky side."""
    rng = np.random.default_rng(nz)
    seen = {True: 0, False: 0}
    for cond in (1e1, 1e4, 1e8, 1e10, 1e11, 1e13, 1e14, 1e16):
        for _ in range(4):
            S = _spd(rng, nz, cond)
            S = 0.5 * (S + S.T)
            R = rng.normal(size=(nz, nz + 1))
            bound = np.trace(S) * np.trace(np.linalg.inv(S)) if cond < 1e15 else np.inf
            if 0.5 * ukf_mod.COND_BOUND < bound < 2 * ukf_mod.COND_BOUND:
                continue  # at the bound the two computations of it may disagree by rounding
            try:
                np.linalg.cholesky(S)
                factored = True
            except np.linalg.LinAlgError:
                factored = False
            got, by_pinv = _inverse_rows(S, R, monkeypatch)
            assert by_pinv == (not factored or bound >= ukf_mod.COND_BOUND), (cond, bound)
            seen[by_pinv] += 1
            want = (np.linalg.pinv(S) @ R).T
            tol = 1e-9 if by_pinv else max(1e-9, 1e3 * np.finfo(float).eps * bound)
            np.testing.assert_allclose(got, want, rtol=tol, atol=tol * np.abs(want).max())
    assert seen[True] and seen[False]  # both branches ran


def test_planning_covariances_are_solved_by_cholesky(monkeypatch):
    """The fast path is the one planning takes: the filter covariances along a planned ``car`` edge
    are certified (no ``pinv`` call), far inside the bound."""
    prop, k = _model("car")
    E = prop.edge_kernel()
    nz, T, m, p = prop.model.nz, E.T, E.ulo.shape[0], E.C.shape[0]
    z0 = prop.root_mean.copy()
    means, U, K = np.empty((T + 1, nz)), np.empty((T, m)), np.empty((T, m, nz))
    nl.nominal_edge(E, z0, z0[:2] + np.array([0.6, 0.2]), means, U, K)
    S0 = prop.store.S[prop.root_key].copy()
    Pi0 = np.zeros((2 * nz, 2 * nz))
    Pi0[:nz, :nz] = S0
    Pi, S, L = np.empty((T, 2 * nz, 2 * nz)), np.empty((T, nz, nz)), np.empty((T, nz, p))
    ukf_beliefs(E, means, U, K, Pi0, S0, Pi, S, L)
    for St in (S0, *S):
        _, by_pinv = _inverse_rows(St, np.eye(nz), monkeypatch)
        assert not by_pinv
        assert np.trace(St) * np.trace(np.linalg.inv(St)) < 1e-3 * ukf_mod.COND_BOUND


@pytest.mark.parametrize("name,estimated", [("unicycle", False), ("car", False), ("unicycle", True)])
def test_the_edge_on_used_scratch_equals_the_step_by_step_composition(name, estimated):
    """``ukf_edge_into`` on the kernel's scratch, run on another edge first, equals ``ukf_step`` and
    the closed loop's covariance composed step by step (the reader's re-derivation) to the bit —
    the copies for 3 (unicycle) and 4 (car) states and the generic one (5: an estimated cart)."""
    prop, k = _model(name, estimated)
    E = prop.edge_kernel()
    nz = prop.model.nz
    z0 = prop.root_mean.copy()
    T, m = E.T, E.ulo.shape[0]
    edges = []
    for target in (z0[:2] + [0.6, 0.2], z0[:2] + [0.3, -0.5]):
        means, U, K = np.empty((T + 1, nz)), np.empty((T, m)), np.empty((T, m, nz))
        nl.nominal_edge(E, z0, np.asarray(target, float), means, U, K)
        edges.append((means, U, K))
    Pi0 = np.zeros((2 * nz, 2 * nz))
    S0 = prop.store.S[prop.root_key].copy()
    Pi0[:nz, :nz] = S0
    p = E.C.shape[0]
    outs = []
    for means, U, K in edges:
        Pi, S, L = np.empty((T, 2 * nz, 2 * nz)), np.empty((T, nz, nz)), np.empty((T, nz, p))
        ukf_beliefs(E, means, U, K, Pi0, S0, Pi, S, L)
        outs.append((Pi, S, L))
    means, U, K = edges[1]
    Pi, S, L = outs[1]
    Bz, Az = np.empty((nz, m)), np.empty((nz, nz))
    Pw, Sw = Pi0, S0
    for t in range(T):
        nl.env_jacobians(E.code, E.fp, E.A, E.B, E.n, means[t], U[t], Az, Bz)
        Sw, Lt, At, Ct, _, _ = _step(E, means[t], Sw, U[t])
        Pw = _closed_loop_cov(At, Bz, Ct, np.ascontiguousarray(K[t]), Lt, E.Gz, E.Hz, E.noise, Pw)
        assert Sw.tobytes() == S[t].tobytes(), t
        assert Lt.tobytes() == L[t].tobytes(), t
        assert Pw.tobytes() == Pi[t].tobytes(), t


def test_an_ekf_kernels_empty_ukf_scratch_has_the_ukf_scratchs_types():
    """An EKF kernel's ``NominalWork.ukf`` is empty but typed as a UKF kernel's (the same numba type
    of ``NominalWork`` for both kinds): every field's dimensions as :func:`ukf_work` makes them."""
    from ofdr.belief.nonlinear.edges import _no_ukf_work

    full = getattr(ukf_mod.ukf_work, "py_func", ukf_mod.ukf_work)(3, 2)
    empty = _no_ukf_work()
    for f in ukf_mod.UkfWork._fields:
        a, b = getattr(full, f), getattr(empty, f)
        assert (a.ndim, a.dtype) == (b.ndim, b.dtype) and b.size == 0, f
    ekf = nl.NonlinearPropagator(builtin.get("unicycle"), estimator="ekf")
    assert ekf.edge_kernel().work.ukf.Wm.size == 0  # the EKF's kernel: empty
    assert _model("unicycle")[0].edge_kernel().work.ukf.Wm.size == 7  # the UKF's: 2 nz + 1 weights
