"""Closed-loop moments: invariants, batched vs step-by-step, and Monte Carlo."""

from __future__ import annotations

import numpy as np
import pytest

import ofdr
from ofdr.belief.closed_loop import closed_loop, closed_loop_blocks, propagate_policy
from ofdr.belief.kalman import kalman_predict, kalman_update
from ofdr.belief.linear import LinearPropagator, stationary_filter


def _prop(scenario):
    return LinearPropagator(scenario)


def test_cov_true_equals_cov_estimate_plus_filter_error(paper):
    pl = _prop(paper)
    pl.covariances.ensure(60)
    st = pl.store
    for tau in range(61):
        np.testing.assert_allclose(st.true_cov(tau), st.estimate_cov(tau) + st.filter_cov(tau), atol=1e-12)
    # The invariant is not a tautology: the estimate's covariance is far from the truth's.
    assert np.abs(st.estimate_cov(30)).max() > 10 * np.abs(st.filter_cov(30)).min()


def test_measured_root_has_small_position_variance(paper):
    pl = _prop(paper)
    var = np.diag(pl.root_cov)
    assert 9e-4 < var[0] < 1.1e-3 and 9e-4 < var[1] < 1.1e-3
    np.testing.assert_allclose(var[2:], 0.1)
    prior = _prop(paper.replace(root="prior"))
    np.testing.assert_allclose(prior.root_cov, 0.1 * np.eye(4))


def test_batched_means_equal_step_by_step(paper):
    pl = _prop(paper)
    rng = np.random.default_rng(0)
    m0 = rng.normal(size=(7, 4))
    tg = rng.normal(size=(7, 2))
    batched = pl.propagate(m0, np.zeros(7, dtype=int), tg).means
    A, B = paper.robot.A, paper.robot.B
    for i in range(7):
        m = m0[i].copy()
        np.testing.assert_allclose(batched[i, 0], m)
        for t in range(pl.horizon):
            u = pl.gains.K[t] @ m + pl.gains.F[t] @ np.r_[tg[i], 0.0, 0.0]
            m = A @ m + B @ u
            np.testing.assert_allclose(batched[i, t + 1], m, atol=1e-12)


def _independent_kalman_gains(r, S0, n):
    """Kalman gains by the textbook recursion with an explicit inverse (not ofdr's solve/Joseph)."""
    S, out = S0.copy(), []
    for _ in range(n):
        Sp = r.A @ S @ r.A.T + r.G @ r.W @ r.G.T
        L = Sp @ r.C.T @ np.linalg.inv(r.C @ Sp @ r.C.T + r.H @ r.V @ r.H.T)
        S = (np.eye(len(S)) - L @ r.C) @ Sp
        out.append(L)
    return np.array(out)


def test_planned_path_matches_independent_policy_propagation(paper):
    """A planned path's means and covariances, re-derived from its exported policy with gains
    computed independently, step by step."""
    res = ofdr.plan(paper, mode="cc", iterations=1000, seed=2)
    assert res.path is not None and res.path.steps >= 10
    p, r = res.path, paper.robot
    L = _independent_kalman_gains(r, res.root_cov, p.steps)
    np.testing.assert_allclose(L, p.L, atol=1e-10)
    mean, cov = propagate_policy(r.A, r.B, r.G, r.C, r.H, r.W, r.V, paper.start_mean, res.root_cov,
                                 p.K, p.k, L)
    np.testing.assert_allclose(mean, p.mean, atol=1e-10)
    np.testing.assert_allclose(cov, p.cov, atol=1e-12)
    # The feed-forward is the LQR law toward each edge's target, also re-derived here.
    T = res.horizon
    lqr = LinearPropagator(paper).gains
    for e, node in enumerate(p.nodes[1:]):
        xs = np.r_[res.tree.target[node], 0.0, 0.0]
        np.testing.assert_allclose(p.k[e * T:(e + 1) * T], np.einsum("tmn,n->tm", lqr.F, xs), atol=1e-12)


def test_monte_carlo_closed_loop_matches_propagated_moments(paper):
    """Simulate true dynamics, measurements, Kalman filter and LQR; compare the moments."""
    pl = _prop(paper)
    T = pl.horizon
    r = paper.robot
    rng = np.random.default_rng(42)
    n_roll, edges = 40000, 2
    targets = np.array([[-0.2, 0.1], [-0.35, 0.3]])
    N = edges * T
    pl.covariances.ensure(N)
    x = paper.start_mean + rng.multivariate_normal(np.zeros(4), pl.root_cov, size=n_roll)
    xhat = np.broadcast_to(paper.start_mean, (n_roll, 4)).copy()
    sums, outer = [x.mean(0)], [np.cov(x.T)]
    Lw = np.linalg.cholesky(r.W)
    Lv = np.linalg.cholesky(r.V)
    for t in range(N):
        j = t % T
        xs = np.r_[targets[t // T], 0.0, 0.0]
        u = xhat @ pl.gains.K[j].T + pl.gains.F[j] @ xs
        w = rng.normal(size=(n_roll, 2)) @ Lw.T
        v = rng.normal(size=(n_roll, 2)) @ Lv.T
        x = x @ r.A.T + u @ r.B.T + w @ r.G.T
        y = x @ r.C.T + v @ r.H.T
        pred = xhat @ r.A.T + u @ r.B.T
        xhat = pred + (y - pred @ r.C.T) @ pl.store.gain(t + 1).T
        sums.append(x.mean(0))
        outer.append(np.cov(x.T))
    # Planned: means and covariance keys from the propagator along the two edges.
    e1 = pl.propagate(paper.start_mean[None], np.array([pl.root_key]), targets[:1])
    e2 = pl.propagate(e1.terminal_means, e1.terminal_keys, targets[1:])
    planned_mean = np.concatenate([e1.means[0], e2.means[0, 1:]])
    planned_cov = pl.store.true_cov(np.concatenate([e1.keys[0], e2.keys[0, 1:]]))
    for t in range(N + 1):
        se = np.sqrt(np.diag(planned_cov[t]) / n_roll)
        assert np.all(np.abs(np.array(sums[t]) - planned_mean[t]) < 5 * se + 1e-12), t
        rel = np.abs(outer[t] - planned_cov[t]) / np.sqrt(
            np.outer(np.diag(planned_cov[t]), np.diag(planned_cov[t]))
        )
        assert np.all(rel < 0.05), (t, rel.max())


# --------------------------------------------------------------------------------------------------
# the stationary filter (a DARE) against the filter run until it settles
# --------------------------------------------------------------------------------------------------


def _iterated_stationary_filter(A, G, W, C, H, V, S0, rtol=1e-13, max_steps=100_000):
    """The independent reference: Kalman predict/update from ``S0`` until the covariance stops
    moving (what :func:`stationary_filter` did before it solved the Riccati equation)."""
    GWG, HVH = G @ W @ G.T, H @ V @ H.T
    S = np.asarray(S0, dtype=float)
    for _ in range(max_steps):
        L, S_new = kalman_update(kalman_predict(S, A, GWG), C, HVH)
        if np.abs(S_new - S).max() <= rtol * max(np.abs(S_new).max(), 1e-300):
            return S_new, L
        S = S_new
    raise AssertionError("the reference recursion did not settle")


def _random_system(rng, n, p, radius):
    """A random ``(A, G, W, C, H, V)`` with spectral radius ``radius`` (observable, noise on every state)."""
    A = rng.normal(size=(n, n))
    A *= radius / np.max(np.abs(np.linalg.eigvals(A)))
    G = rng.normal(size=(n, n))
    Wh = rng.normal(size=(n, n))
    C = rng.normal(size=(p, n))
    Vh = rng.normal(size=(p, p))
    return A, G, 0.01 * (Wh @ Wh.T + np.eye(n)), C, np.eye(p), 0.01 * (Vh @ Vh.T + np.eye(p))


def _marginal_system():
    """Two coupled undamped oscillators (every eigenvalue on the unit circle), one coordinate of each seen."""
    th = 0.3
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    A = np.zeros((4, 4))
    A[:2, :2], A[2:, 2:], A[1, 2] = R, R.T, 0.1
    C = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    return A, np.eye(4), 1e-3 * np.eye(4), C, np.eye(2), 1e-2 * np.eye(2)


def _cases():
    paper = ofdr.scenarios.paper().robot
    rng = np.random.default_rng(23)
    return {
        "paper": (paper.A, paper.G, paper.W, paper.C, paper.H, paper.V),
        "random-stable": _random_system(rng, 5, 2, 0.95),
        "random-unstable-observable": _random_system(rng, 4, 2, 1.2),
        "marginal": _marginal_system(),
    }


@pytest.mark.parametrize("name", list(_cases()))
def test_stationary_filter_is_the_settled_recursion(name):
    A, G, W, C, H, V = sys_ = _cases()[name]
    assert name != "marginal" or np.allclose(np.abs(np.linalg.eigvals(A)), 1.0)
    S, L = stationary_filter(*sys_)
    n = A.shape[0]
    for S0 in (np.eye(n), np.zeros((n, n))):  # the steady state does not depend on the start
        S_ref, L_ref = _iterated_stationary_filter(*sys_, S0)
        np.testing.assert_allclose(S, S_ref, rtol=1e-9, atol=1e-9 * np.abs(S_ref).max())
        np.testing.assert_allclose(L, L_ref, rtol=1e-9, atol=1e-9 * np.abs(L_ref).max())
    assert S.shape == (n, n) and L.shape == (n, C.shape[0])
    np.testing.assert_array_equal(S, S.T)
    # A fixed point of one predict/update.
    L1, S1 = kalman_update(kalman_predict(S, A, G @ W @ G.T), C, H @ V @ H.T)
    np.testing.assert_allclose(S1, S, rtol=1e-10, atol=1e-12 * np.abs(S).max())


def test_stationary_filter_gives_the_papers_numbers():
    r = ofdr.scenarios.paper().robot
    S, _ = stationary_filter(r.A, r.G, r.W, r.C, r.H, r.V)
    std = np.sqrt(np.diag(S))
    np.testing.assert_allclose(std, [0.020, 0.020, 0.080, 0.080], atol=5e-4)


def test_stationary_filter_without_a_sensor_is_the_lyapunov_solution():
    rng = np.random.default_rng(5)
    A, G, W, _, _, _ = _random_system(rng, 3, 1, 0.8)
    none = (np.zeros((0, 3)), np.zeros((0, 0)), np.zeros((0, 0)))
    S, L = stationary_filter(A, G, W, *none)
    S_ref, _ = _iterated_stationary_filter(A, G, W, *none, np.eye(3))
    np.testing.assert_allclose(S, S_ref, rtol=1e-9, atol=1e-9 * np.abs(S_ref).max())
    assert L.shape == (3, 0)
    with pytest.raises(ValueError, match="no steady state"):
        stationary_filter(np.diag([1.0, 0.5, 0.2]), G, W, *none)


def test_stationary_filter_refuses_an_undetectable_mode():
    C, H, V = np.array([[0.0, 1.0]]), np.eye(1), 1e-2 * np.eye(1)
    # Unstable and unseen: the covariance grows without bound (scipy finds no finite solution).
    with pytest.raises(ValueError, match="no steady state"):
        stationary_filter(np.diag([1.1, 0.5]), np.eye(2), 1e-2 * np.eye(2), C, H, V)
    # On the unit circle, unseen and noise-free: scipy returns a solution, but not a stabilising
    # one (its predicted-error loop keeps the eigenvalue 1): the filter's limit depends on its start.
    with pytest.raises(ValueError, match="no steady state"):
        stationary_filter(np.diag([1.0, 0.5]), np.array([[0.0], [1.0]]), np.eye(1), C, H, V)
    # The same mode seen: a steady state.
    S, _ = stationary_filter(np.diag([1.0, 0.5]), np.eye(2), 1e-2 * np.eye(2), np.eye(2), np.eye(2),
                             1e-2 * np.eye(2))
    assert np.all(np.isfinite(S))


def test_closed_loop_is_one_layout_for_numpy_and_the_kernels():
    """:func:`closed_loop` and the nonlinear kernels' ``_closed_loop_cov`` share one block layout,
    checked against the matrices written out with np.block."""
    from ofdr.belief.nonlinear import _closed_loop_cov

    rng = np.random.default_rng(4)
    nz, m, p, q, r = 5, 2, 3, 4, 3
    A, B, C = rng.normal(size=(nz, nz)), rng.normal(size=(nz, m)), rng.normal(size=(p, nz))
    G, H = rng.normal(size=(nz, q)), rng.normal(size=(p, r))
    K, L = rng.normal(size=(m, nz)), rng.normal(size=(nz, p))
    Abar, Gbar = closed_loop(A, B, C, G, H, K, L)
    LC = L @ C
    ref_A = np.block([[A, B @ K], [LC @ A, A - LC @ A + B @ K]])
    ref_G = np.block([[G, np.zeros((nz, r))], [LC @ G, L @ H]])
    np.testing.assert_allclose(Abar, ref_A, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(Gbar, ref_G, rtol=1e-13, atol=1e-13)
    compiled = closed_loop_blocks(A, B @ K, LC, LC @ A, G, LC @ G, L @ H)  # numba's, when installed
    np.testing.assert_array_equal(compiled[0], Abar)
    np.testing.assert_array_equal(compiled[1], Gbar)
    X = rng.normal(size=(2 * nz, 2 * nz))
    Pi = X @ X.T
    Nh = rng.normal(size=(q + r, q + r))
    noise = Nh @ Nh.T
    out = _closed_loop_cov(A, B, C, K, L, G, H, noise, Pi)
    want = ref_A @ Pi @ ref_A.T + ref_G @ noise @ ref_G.T
    np.testing.assert_allclose(out, 0.5 * (want + want.T), rtol=1e-12, atol=1e-12 * np.abs(want).max())
