"""The nonlinear kernels on scratch: the steering, the EKF step and the closed loop's covariance
write into work arrays held by the edge kernel (no allocation, no reference counting in the
planner's hot path). Checked here: the fast path of ``wrap_angle`` is Python's modulo to the bit,
a kernel's scratch carries nothing from one edge to the next, and the scratch forms of the EKF
step and the closed loop equal their numpy formulas."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ofdr.api import resolve_options
from ofdr.belief.closed_loop import closed_loop
from ofdr.belief.nonlinear import ekf as ekf_mod
from ofdr.belief.nonlinear.edges import nominal_edge
from ofdr.belief.nonlinear.ilqr import ILQR_MAX_ITER, ILQR_RTOL, steer_edge, steer_into, steer_work
from ofdr.planning.planner import default_propagator
from ofdr.problem import builtin
from ofdr.problem.robots import wrap_angle


def _bits(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a, dtype=float).tobytes()


def test_wrap_angle_is_pythons_modulo_to_the_bit():
    """The fast path (no ``fmod`` for ``a + π`` in ``[0, 2π)``) gives the same bits as
    ``(a + π) % 2π − π`` everywhere, the interval's ends and the non-finite values included."""
    rng = np.random.default_rng(0)
    pi = math.pi
    special = [0.0, -0.0, pi, -pi, 2 * pi, -2 * pi, 3 * pi, -3 * pi, 1e-300, -1e-300, 1e300, -1e300,
               math.inf, -math.inf, math.nan]
    special += [math.nextafter(v, d) for v in (pi, -pi, 3 * pi) for d in (math.inf, -math.inf)]
    values = special + list(rng.uniform(-20 * pi, 20 * pi, 2000)) + list(rng.normal(0, 1e-3, 200))
    py = getattr(wrap_angle, "py_func", wrap_angle)
    for a in values:
        want = (a + pi) % (2.0 * pi) - pi
        for got in (wrap_angle(a), py(a)):
            if math.isnan(want):
                assert math.isnan(got), a
            else:
                assert np.float64(got).tobytes() == np.float64(want).tobytes(), (a, got, want)


@pytest.fixture(scope="module", params=["unicycle", "car", "office-unicycle"])
def kernel(request):
    scn = builtin.get(request.param)
    prop = default_propagator(scn, resolve_options(scn, iterations=10, seed=0))
    return prop, prop.edge_kernel()


def _nominal(E, z0, ps):
    T, nz, m = E.T, z0.shape[0], E.ulo.shape[0]
    means, U, K = np.empty((T + 1, nz)), np.empty((T, m)), np.empty((T, m, nz))
    it = nominal_edge(E, z0, ps, means, U, K)
    return it, means, U, K


def test_a_kernels_scratch_carries_nothing_from_edge_to_edge(kernel):
    """The same edge steered before and after other edges (on the kernel's one scratch), and on a
    kernel with fresh scratch, gives the same nominal, inputs and gains to the bit."""
    prop, E = kernel
    rng = np.random.default_rng(1)
    root = prop.root_mean
    z0 = root + rng.normal(0, 0.2, root.shape[0])
    ps = z0[:2] + np.array([0.4, -0.2])
    first = _nominal(E, z0, ps)
    for _ in range(5):  # other edges, some far (a saturated first guess), some near
        z = root + rng.normal(0, 0.5, root.shape[0])
        _nominal(E, z, z[:2] + rng.normal(0, 1.5, 2))
    again = _nominal(E, z0, ps)
    fresh_E = prop.kernel_model.edge_kernel(E.Q, E.R, E.QT, E.ukf, E.T)
    fresh = _nominal(fresh_E, z0, ps)
    assert first[0] == again[0] == fresh[0]
    for a, b, c in zip(first[1:], again[1:], fresh[1:], strict=True):
        assert _bits(a) == _bits(b) == _bits(c)
    # The allocating steering (its own scratch per call) gives the same bits as the kernel's.
    n = E.n
    X, U, Kr = np.empty((E.T + 1, n)), np.empty((E.T, E.ulo.shape[0])), np.empty((E.T, E.ulo.shape[0], n))
    it = steer_edge(E.code, E.fp, E.Ar, E.Br, z0[:n].copy(), ps, E.Q, E.R, E.QT, E.ulo, E.uhi, E.ang,
                    X, U, Kr)
    assert it == first[0]
    assert _bits(X) == _bits(first[1][:, :n]) and _bits(U) == _bits(first[2])
    assert _bits(Kr) == _bits(first[3][:, :, :n])
    assert not first[3][:, :, n:].any()  # no feedback on the obstacle block


def test_steering_on_used_scratch_equals_steering_on_fresh_scratch():
    scn = builtin.unicycle()
    E = default_propagator(scn, resolve_options(scn, iterations=10)).edge_kernel()
    n, m, T = E.n, E.ulo.shape[0], E.T
    W = steer_work(T, n, m)
    for i in range(W.Xn.shape[0]):  # garbage in every work array
        W.Xn[i] = np.nan
    W.kff[:] = 7.0
    W.xs[:] = -3.0
    outs = []
    for work in (W, steer_work(T, n, m)):
        X, U, K = np.empty((T + 1, n)), np.empty((T, m)), np.empty((T, m, n))
        it = steer_into(E.code, E.fp, E.Ar, E.Br, np.array([0.1, -0.2, 0.3]), np.array([0.5, 0.2]), E.Q, E.R,
                        E.QT, E.ulo, E.uhi, E.ang, X, U, K, work, ILQR_MAX_ITER, ILQR_RTOL)
        outs.append((it, _bits(X), _bits(U), _bits(K)))
    assert outs[0] == outs[1]


def _random_spd(rng, n):
    A = rng.normal(size=(n, n))
    return A @ A.T + 0.1 * np.eye(n)


def test_the_ekf_step_on_scratch_is_the_joseph_form_update():
    rng = np.random.default_rng(2)
    for nz, p in ((3, 2), (4, 3), (5, 5)):
        A, S = rng.normal(size=(nz, nz)), _random_spd(rng, nz)
        GWG, HVH = _random_spd(rng, nz), _random_spd(rng, p)
        C = rng.normal(size=(p, nz))
        L, Snew = ekf_mod.ekf_predict_update(A, S, GWG, C, HVH)
        Sp = A @ S @ A.T + GWG
        Lw = Sp @ C.T @ np.linalg.inv(C @ Sp @ C.T + HVH)
        IKC = np.eye(nz) - Lw @ C
        Sw = IKC @ Sp @ IKC.T + Lw @ HVH @ Lw.T
        np.testing.assert_allclose(L, Lw, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(Snew, 0.5 * (Sw + Sw.T), rtol=1e-9, atol=1e-12)
        assert _bits(Snew) == _bits(Snew.T)  # exactly symmetric
        # In place (S_out is S) gives the same bits as into a new array.
        W = ekf_mod.ekf_edge_work(nz, p, 1, 1)
        L2, S2 = np.empty((nz, p)), S.copy()
        ekf_mod.predict_update_into(A, S2, GWG, C, HVH, W, L2, S2)
        assert _bits(L2) == _bits(L) and _bits(S2) == _bits(Snew)


def test_the_closed_loop_covariance_on_scratch_is_the_stacked_closed_loop():
    rng = np.random.default_rng(3)
    for nz, m, p, q in ((3, 2, 2, 3), (4, 2, 3, 2)):
        A, B, C = rng.normal(size=(nz, nz)), rng.normal(size=(nz, m)), rng.normal(size=(p, nz))
        G, H = rng.normal(size=(nz, q)), rng.normal(size=(p, p))
        K, L = rng.normal(size=(m, nz)), rng.normal(size=(nz, p))
        Pi, N = _random_spd(rng, 2 * nz), _random_spd(rng, q + p)
        got = ekf_mod._closed_loop_cov(A, B, C, K, L, G, H, N, Pi)
        Ab, Gb = closed_loop(A, B, C, G, H, K, L)
        want = Ab @ Pi @ Ab.T + Gb @ N @ Gb.T
        np.testing.assert_allclose(got, 0.5 * (want + want.T), rtol=1e-9, atol=1e-11)
        assert _bits(got) == _bits(got.T)


def _py_chol(M):
    """The Cholesky factor of ``M`` in the kernels' order of operations (None unless positive
    definite), in Python."""
    k = M.shape[0]
    Lc = np.zeros((k, k))
    for j in range(k):
        s = M[j, j]
        for c in range(j):
            s -= Lc[j, c] * Lc[j, c]
        if not s > 0.0:
            return None
        Lc[j, j] = math.sqrt(s)
        for i in range(j + 1, k):
            s = M[i, j]
            for c in range(j):
                s -= Lc[i, c] * Lc[j, c]
            Lc[i, j] = s / Lc[j, j]
    return Lc


def _dense_backward(E, X, U, xs, mu, ulo, uhi):
    """The iLQR backward pass in Python, its loops over the sizes read from the arrays: the oracle
    of the compiled pass, whose copies for the built-in sizes (``ilqr._backward_sized`` with
    constant sizes, loops unrolled by the compiler) must give the same numbers to the bit."""
    from ofdr.problem.robots import robot_jacobians

    T, m = U.shape
    n = X.shape[1]
    Q, R, QT, ang = E.Q, E.R, E.QT, E.ang

    def err(x):
        e = [x[i] - xs[i] for i in range(n)]
        if ang >= 0:
            e[ang] = wrap_angle(e[ang])
        return e

    def solve(Lc, x):
        from ofdr.belief.nonlinear.linalg import _chol_apply
        x = np.array(x, dtype=float)
        getattr(_chol_apply, "py_func", _chol_apply)(Lc, x)
        return x

    kff, Kfb = np.zeros((T, m)), np.zeros((T, m, n))
    e = err(X[T])
    Vx = np.empty(n)
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += QT[i, j] * e[j]
        Vx[i] = acc
    Vxx = QT.copy()
    Ax, Bu = np.empty((n, n)), np.empty((n, m))
    for t in range(T - 1, -1, -1):
        robot_jacobians(E.code, E.fp, E.Ar, E.Br, X[t], U[t], Ax, Bu)
        e = err(X[t])
        Qx, Qu = np.empty(n), np.empty(m)
        for i in range(n):
            acc = 0.0
            for j in range(n):
                acc += Q[i, j] * e[j] + Ax[j, i] * Vx[j]
            Qx[i] = acc
        for a in range(m):
            acc = 0.0
            for b in range(m):
                acc += R[a, b] * U[t, b]
            for j in range(n):
                acc += Bu[j, a] * Vx[j]
            Qu[a] = acc
        VA, VB = np.empty((n, n)), np.empty((n, m))
        for i in range(n):
            for j in range(n):
                acc = 0.0
                for k in range(n):
                    acc += Vxx[i, k] * Ax[k, j]
                VA[i, j] = acc
            for a in range(m):
                acc = 0.0
                for k in range(n):
                    acc += Vxx[i, k] * Bu[k, a]
                VB[i, a] = acc
        Qxx, Qux, Quu = np.empty((n, n)), np.empty((m, n)), np.empty((m, m))
        for i in range(n):
            for j in range(n):
                acc = Q[i, j]
                for k in range(n):
                    acc += Ax[k, i] * VA[k, j]
                Qxx[i, j] = acc
        for a in range(m):
            for j in range(n):
                acc = 0.0
                for k in range(n):
                    acc += Bu[k, a] * VA[k, j]
                Qux[a, j] = acc
            for b in range(m):
                acc = R[a, b]
                for k in range(n):
                    acc += Bu[k, a] * VB[k, b]
                Quu[a, b] = acc
            Quu[a, a] += mu
        Lc = _py_chol(Quu)
        if Lc is None:
            return None
        kf = solve(Lc, -Qu)
        free = [a for a in range(m)
                if not ((U[t, a] >= uhi[a] and kf[a] > 0) or (U[t, a] <= ulo[a] and kf[a] < 0))]
        if len(free) == m:
            kff[t] = kf
            for c in range(n):
                Kfb[t, :, c] = solve(Lc, -Qux[:, c])
        elif free:
            Ls = _py_chol(Quu[np.ix_(free, free)])
            kff[t, free] = solve(Ls, -Qu[free])
            for c in range(n):
                Kfb[t, free, c] = solve(Ls, -Qux[free, c])
        k, K = kff[t], Kfb[t]
        kq = np.empty(m)
        for a in range(m):
            acc = Qu[a]
            for b in range(m):
                acc += Quu[a, b] * k[b]
            kq[a] = acc
        for i in range(n):
            acc = Qx[i]
            for a in range(m):
                acc += K[a, i] * kq[a] + Qux[a, i] * k[a]
            Vx[i] = acc
        for i in range(n):
            for j in range(i, n):
                acc = Qxx[i, j]
                for a in range(m):
                    acc += K[a, i] * Qux[a, j] + Qux[a, i] * K[a, j]
                    for b in range(m):
                        acc += K[a, i] * Quu[a, b] * K[b, j]
                Vxx[i, j] = acc
                Vxx[j, i] = acc
    return kff, Kfb


@pytest.mark.parametrize("name", ["unicycle", "car", "diffdrive", "flytrap"])
def test_the_sized_backward_pass_equals_the_dense_loops_to_the_bit(name):
    """The compiled backward pass (a copy per built-in size: 3 states for the unicycle, diffdrive
    and flytrap, 4 for the car); on random nominals (some inputs on their limits, so that the
    clamped branch runs too) its gains are the Python loops' to the bit."""
    from ofdr.belief.nonlinear.ilqr import _backward, backward_work

    scn = builtin.get(name)
    E = default_propagator(scn, resolve_options(scn, iterations=10, seed=0)).edge_kernel()
    n, m, T = E.n, E.ulo.shape[0], E.T
    rng = np.random.default_rng(4)
    clamped = 0
    for trial in range(12):
        U = rng.uniform(E.ulo, E.uhi, (T, m))
        if trial % 3 == 1:  # some inputs on their limits
            U[rng.random((T, m)) < 0.3] = E.uhi[0] if m == 1 else np.take(E.uhi, rng.integers(0, m))
            U = np.clip(U, E.ulo, E.uhi)
            U[rng.random((T, m)) < 0.2, ...] = 0.0
        X = np.empty((T + 1, n))
        X[0] = rng.normal(0, 0.5, n)
        from ofdr.problem.robots import robot_step
        for t in range(T):
            robot_step(E.code, E.fp, E.Ar, E.Br, X[t], U[t], X[t + 1])
        xs = np.zeros(n)
        xs[:2] = X[T, :2] + rng.normal(0, 0.3, 2)
        mu = 0.0 if trial % 2 == 0 else 1e-3
        want = _dense_backward(E, X, U, xs, mu, E.ulo, E.uhi)
        kff, Kfb = np.full((T, m), np.nan), np.full((T, m, n), np.nan)
        ok = _backward(E.code, E.fp, E.Ar, E.Br, X, U, xs, E.Q, E.R, E.QT, mu, E.ulo, E.uhi, E.ang, kff, Kfb,
                       backward_work(n, m))
        assert ok == (want is not None)
        if want is not None:
            assert _bits(kff) == _bits(want[0]) and _bits(Kfb) == _bits(want[1])
            # Steps with some but not all inputs held (the restricted factorisation's branch).
            held = (Kfb == 0.0).all(axis=2)
            clamped += int((held.any(axis=1) & ~held.all(axis=1)).sum())
    assert clamped  # the partly clamped branch was reached



def _py_mm(A, B):
    """``A @ B`` in the loops of the products' first form (zero, then rows of ``A`` skipping its
    zeros), sizes read from the arrays."""
    n, k = A.shape
    m = B.shape[1]
    out = np.zeros((n, m))
    for i in range(n):
        for l in range(k):
            a = A[i, l]
            if a != 0.0:
                for j in range(m):
                    out[i, j] += a * B[l, j]
    return out


def _py_mmt(A, B):
    n, k = A.shape
    out = np.empty((n, B.shape[0]))
    for i in range(n):
        for j in range(B.shape[0]):
            acc = 0.0
            for l in range(k):
                acc += A[i, l] * B[j, l]
            out[i, j] = acc
    return out


def _py_sym(A):
    n = A.shape[0]
    return np.array([[0.5 * (A[i, j] + A[j, i]) for j in range(n)] for i in range(n)])


def _py_sandwich(A, X, B, Y):
    AXA = _py_mmt(_py_mm(A, X), A)
    BYB = _py_mmt(_py_mm(B, Y), B)
    return _py_sym(AXA + BYB)


def _py_ekf_edge(E, Z, U, Kz, Pi0, S0):
    """One edge's EKF beliefs in Python loops, sizes read from the arrays: the oracle of the
    compiled edge's sized copies."""
    from ofdr.belief.nonlinear.env import env_jacobians, env_measure_jacobian
    from ofdr.belief.nonlinear.linalg import _chol_apply

    T, m = U.shape
    nz, p = Z.shape[1], E.C.shape[0]
    apply = getattr(_chol_apply, "py_func", _chol_apply)
    Az, Bz, Cz = np.empty((nz, nz)), np.empty((nz, m)), np.empty((p, nz))
    S, Pi = S0, Pi0
    out_S, out_Pi, out_L = [], [], []
    for t in range(T):
        env_jacobians(E.code, E.fp, E.A, E.B, E.n, Z[t], U[t], Az, Bz)
        env_measure_jacobian(E.code, E.ip, E.C, E.landmarks, E.n, E.pr, Z[t + 1], Cz)
        Sp = _py_sym(_py_mmt(_py_mm(Az, S), Az) + E.GWG)
        CS = _py_mm(Cz, Sp)
        M = _py_mmt(CS, Cz) + E.HVH
        Lc = _py_chol(M)
        ok = Lc is not None
        L = np.empty((nz, p))
        for c in range(nz):
            col = CS[:, c].copy()
            if ok:
                apply(Lc, col)
            L[c] = col
        LC = _py_mm(L, Cz)
        IKC = np.array([[(1.0 if i == j else 0.0) - LC[i, j] for j in range(nz)] for i in range(nz)])
        S = _py_sandwich(IKC, Sp, L, E.HVH)
        BK, LCA, LCG, LH = _py_mm(Bz, Kz[t]), _py_mm(LC, Az), _py_mm(LC, E.Gz), _py_mm(L, E.Hz)
        q = E.Gz.shape[1]
        Ab, Gb = np.empty((2 * nz, 2 * nz)), np.zeros((2 * nz, q + LH.shape[1]))
        for i in range(nz):
            for j in range(nz):
                Ab[i, j], Ab[i, nz + j], Ab[nz + i, j] = Az[i, j], BK[i, j], LCA[i, j]
                Ab[nz + i, nz + j] = Az[i, j] - LCA[i, j] + BK[i, j]
            Gb[i, :q], Gb[nz + i, :q], Gb[nz + i, q:] = E.Gz[i], LCG[i], LH[i]
        Pi = _py_sandwich(Ab, Pi, Gb, E.noise)
        out_S.append(S)
        out_Pi.append(Pi)
        out_L.append(L)
    return np.array(out_Pi), np.array(out_S), np.array(out_L)


@pytest.mark.parametrize("name", ["unicycle", "car", "flytrap"])
def test_the_sized_ekf_edge_equals_python_loops_to_the_bit(name):
    """An edge's EKF beliefs through the compiled copy for its state size (``ekf._ekf_edge_sized``
    with a constant size: 3 on unicycle and flytrap, 4 on the car) equal the same algebra written
    in Python loops over the arrays' sizes, bit for bit."""
    from ofdr.belief.nonlinear.ekf import ekf_edge

    scn = builtin.get(name)
    prop = default_propagator(scn, resolve_options(scn, iterations=10, seed=0))
    E = prop.edge_kernel()
    rng = np.random.default_rng(6)
    root = prop.root_mean
    nz, p = root.shape[0], E.C.shape[0]
    for _ in range(3):
        z0 = root + rng.normal(0, 0.3, nz)
        _, means, U, K = _nominal(E, z0, z0[:2] + rng.normal(0, 0.6, 2))
        Pi0, S0 = _random_spd(rng, 2 * nz), _random_spd(rng, nz)
        T = U.shape[0]
        Pi, S, L = np.empty((T, 2 * nz, 2 * nz)), np.empty((T, nz, nz)), np.empty((T, nz, p))
        ekf_edge(E.code, E.fp, E.ip, E.A, E.B, E.C, E.landmarks, E.n, E.pr, E.Gz, E.Hz, E.GWG, E.HVH,
                 E.noise, means, U, K, Pi0, S0, Pi, S, L)
        want = _py_ekf_edge(E, means, U, K, Pi0, S0)
        assert _bits(Pi) == _bits(want[0]) and _bits(S) == _bits(want[1]) and _bits(L) == _bits(want[2])


@pytest.mark.parametrize("name", ["unicycle", "car"])
def test_the_sized_rollout_and_cost_equal_python_loops_to_the_bit(name):
    """The forward pass (clipped inputs, wrapped heading) and the steering's cost through their
    sized copies equal the same loops in Python, bit for bit."""
    from ofdr.belief.nonlinear.ilqr import _rollout, _total_cost
    from ofdr.belief.nonlinear.linalg import _clip
    from ofdr.problem.robots import robot_step

    scn = builtin.get(name)
    E = default_propagator(scn, resolve_options(scn, iterations=10, seed=0)).edge_kernel()
    n, m, T = E.n, E.ulo.shape[0], E.T
    clip = getattr(_clip, "py_func", _clip)
    rng = np.random.default_rng(7)
    hit = 0
    for _ in range(6):
        x0 = rng.normal(0, 0.5, n)
        Xref = rng.normal(0, 0.5, (T + 1, n))
        Uref = rng.uniform(E.ulo, E.uhi, (T, m))
        kff, Kfb = rng.normal(0, 0.5, (T, m)), rng.normal(0, 2.0, (T, m, n))
        alpha = float(rng.uniform(0.1, 1.0))
        X, U = np.empty((T + 1, n)), np.empty((T, m))
        _rollout(E.code, E.fp, E.Ar, E.Br, x0, Xref, Uref, kff, Kfb, alpha, E.ulo, E.uhi, E.ang, X, U)
        Xw, Uw = np.empty((T + 1, n)), np.empty((T, m))
        Xw[0] = x0
        for t in range(T):
            da = wrap_angle(Xw[t, E.ang] - Xref[t, E.ang]) if E.ang >= 0 else 0.0
            for i in range(m):
                v = Uref[t, i] + alpha * kff[t, i]
                for j in range(n):
                    d = da if j == E.ang else Xw[t, j] - Xref[t, j]
                    v += Kfb[t, i, j] * d
                Uw[t, i] = clip(v, E.ulo[i], E.uhi[i])
            robot_step(E.code, E.fp, E.Ar, E.Br, Xw[t], Uw[t], Xw[t + 1])
        assert _bits(X) == _bits(Xw) and _bits(U) == _bits(Uw)
        hit += int(((U == E.ulo) | (U == E.uhi)).any())
        xs = rng.normal(0, 0.5, n)

        def quad(x, M, xs=xs):
            ea = wrap_angle(x[E.ang] - xs[E.ang]) if E.ang >= 0 else 0.0
            c = 0.0
            for i in range(n):
                ei = ea if i == E.ang else x[i] - xs[i]
                for j in range(n):
                    ej = ea if j == E.ang else x[j] - xs[j]
                    c += ei * M[i, j] * ej
            return c

        want = 0.0
        for t in range(T):
            want += quad(X[t], E.Q)
            for i in range(m):
                for j in range(m):
                    want += U[t, i] * E.R[i, j] * U[t, j]
        want += quad(X[T], E.QT)
        got = _total_cost(X, U, xs, E.Q, E.R, E.QT, E.ang)
        assert np.float64(got).tobytes() == np.float64(want).tobytes()
    assert hit  # some inputs were clipped
