"""Closed-loop moments: invariants, batched vs step-by-step, and Monte Carlo."""

from __future__ import annotations

import numpy as np

import ofdr
from ofdr.belief.closed_loop import propagate_policy
from ofdr.belief.linear import LinearPropagator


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
