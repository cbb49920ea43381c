"""Closed-loop moments: invariants, batched vs step-by-step, and Monte Carlo."""

from __future__ import annotations

import numpy as np

from ofdr.belief.closed_loop import propagate_policy
from ofdr.options import PlannerOptions
from ofdr.planning.planner import Planner


def _planner(scenario, **kw):
    return Planner(scenario, PlannerOptions(**kw))


def test_cov_true_equals_cov_estimate_plus_filter_error(paper):
    pl = _planner(paper)
    pl.cache.ensure(60)
    for tau in range(61):
        np.testing.assert_allclose(
            pl.cache.true_cov(tau), pl.cache.estimate_cov(tau) + pl.cache.S[tau], atol=1e-12
        )


def test_measured_root_has_small_position_variance(paper):
    pl = _planner(paper)
    var = np.diag(pl.S0)
    assert 9e-4 < var[0] < 1.1e-3 and 9e-4 < var[1] < 1.1e-3
    np.testing.assert_allclose(var[2:], 0.1)
    prior = Planner(paper.replace(root="prior"), PlannerOptions())
    np.testing.assert_allclose(prior.S0, 0.1 * np.eye(4))


def test_batched_means_equal_step_by_step(paper):
    pl = _planner(paper)
    rng = np.random.default_rng(0)
    m0 = rng.normal(size=(7, 4))
    tg = rng.normal(size=(7, 2))
    batched = pl.meanmap.propagate(m0, tg)
    A, B = paper.robot.A, paper.robot.B
    for i in range(7):
        m = m0[i].copy()
        np.testing.assert_allclose(batched[i, 0], m)
        for t in range(pl.T):
            u = pl.gains.K[t] @ m + pl.gains.F[t] @ np.r_[tg[i], 0.0, 0.0]
            m = A @ m + B @ u
            np.testing.assert_allclose(batched[i, t + 1], m, atol=1e-12)


def test_cache_matches_independent_policy_propagation(paper):
    pl = _planner(paper)
    T, N = pl.T, 3 * pl.T
    pl.cache.ensure(N)
    K = np.concatenate([pl.Kz] * 3)
    k = np.zeros((N, 2))
    L = pl.cache.L[1 : N + 1]
    r = paper.robot
    mean, cov = propagate_policy(r.A, r.B, r.G, r.C, r.H, r.W, r.V, paper.start_mean, pl.S0, K, k, L)
    np.testing.assert_allclose(cov, pl.cache.true_cov(np.arange(N + 1)), atol=1e-12)
    assert T == 5


def test_monte_carlo_closed_loop_matches_propagated_moments(paper):
    """Simulate true dynamics, measurements, Kalman filter and LQR; compare the moments."""
    pl = _planner(paper)
    r = paper.robot
    rng = np.random.default_rng(42)
    n_roll, edges = 40000, 2
    targets = np.array([[-0.2, 0.1], [-0.35, 0.3]])
    N = edges * pl.T
    pl.cache.ensure(N)
    x = paper.start_mean + rng.multivariate_normal(np.zeros(4), pl.S0, size=n_roll)
    xhat = np.broadcast_to(paper.start_mean, (n_roll, 4)).copy()
    sums, outer = [x.mean(0)], [np.cov(x.T)]
    Lw = np.linalg.cholesky(r.W)
    Lv = np.linalg.cholesky(r.V)
    for t in range(N):
        j = t % pl.T
        xs = np.r_[targets[t // pl.T], 0.0, 0.0]
        u = xhat @ pl.gains.K[j].T + pl.gains.F[j] @ xs
        w = rng.normal(size=(n_roll, 2)) @ Lw.T
        v = rng.normal(size=(n_roll, 2)) @ Lv.T
        x = x @ r.A.T + u @ r.B.T + w @ r.G.T
        y = x @ r.C.T + v @ r.H.T
        pred = xhat @ r.A.T + u @ r.B.T
        xhat = pred + (y - pred @ r.C.T) @ pl.cache.L[t + 1].T
        sums.append(x.mean(0))
        outer.append(np.cov(x.T))
    # Planned: means from the mean map along the two edges, covariances from the cache.
    m1 = pl.meanmap.propagate(paper.start_mean[None], targets[:1])[0]
    m2 = pl.meanmap.propagate(m1[-1][None], targets[1:])[0]
    planned_mean = np.concatenate([m1, m2[1:]])
    planned_cov = pl.cache.true_cov(np.arange(N + 1))
    for t in range(N + 1):
        se = np.sqrt(np.diag(planned_cov[t]) / n_roll)
        assert np.all(np.abs(np.array(sums[t]) - planned_mean[t]) < 5 * se + 1e-12), t
        rel = np.abs(outer[t] - planned_cov[t]) / np.sqrt(
            np.outer(np.diag(planned_cov[t]), np.diag(planned_cov[t]))
        )
        assert np.all(rel < 0.05), (t, rel.max())
