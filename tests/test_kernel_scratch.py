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
