"""The simulated closed loop against the closed-loop matrices and the planned moments.

The rollouts are flown step by step (predict, measure, correct), independently of
``ofdr.belief.closed_loop.closed_loop``; the worst-case attack uses that function's matrices. Both
must describe the same system, and the empirical moments must satisfy the invariants of the plan:
``E[Z] = E[Ẑ] = mean``, ``Cov(Z − Ẑ) = filter_cov``, ``Cov(Ẑ) = estimate_cov``,
``Cov(Z) = Cov(Ẑ) + Cov(Z − Ẑ)`` — for Gaussian and for non-Gaussian noise of the same moments.
"""

from __future__ import annotations

import numpy as np
import pytest

import ofdr
from ofdr.montecarlo.noise import NoiseFamily, parse_family
from ofdr.montecarlo.validate import ClosedLoop
from ofdr.results.schema import load_plan


@pytest.fixture(scope="module")
def plan(one_obstacle):
    res = ofdr.plan(one_obstacle, mode="dr", iterations=800, seed=1)
    assert res.goal_reached
    return load_plan(res)


def test_simulated_rollouts_are_the_closed_loop_matrices_applied_to_the_same_noise(plan):
    loop = ClosedLoop(plan)
    eta = parse_family("laplace").standard(np.random.default_rng(0), (loop.D, 7))
    out = loop.simulate(eta, keep=7)
    pos = list(plan.position_index)
    for t in range(plan.steps + 1):
        S = loop._sensitivity(t)  # (2 nz, D): the closed loop is affine in the noise
        expect = plan.mean[t][pos][:, None] + S[pos] @ eta
        np.testing.assert_allclose(out["xy"][:, t].T, expect, rtol=1e-9, atol=1e-12)


def test_sensitivity_reproduces_every_planned_covariance(plan):
    loop = ClosedLoop(plan)
    ests = plan.estimate_cov
    for t in range(plan.steps + 1):
        S = loop._sensitivity(t)
        np.testing.assert_allclose(S[: loop.nz] @ S[: loop.nz].T, plan.cov[t], rtol=1e-9, atol=1e-14)
        np.testing.assert_allclose(S[loop.nz :] @ S[loop.nz :].T, ests[t], rtol=1e-9, atol=1e-14)


@pytest.mark.parametrize("family", ["gaussian", "sparse:0.2"])
def test_empirical_moments_satisfy_the_filter_invariants(plan, family):
    loop = ClosedLoop(plan)
    n = 40000
    out = loop.simulate(parse_family(family).standard(np.random.default_rng(5), (loop.D, n)),
                        estimate=True)
    est_planned = plan.estimate_cov
    err_planned = plan.filter_cov
    # The plan's own invariant, exact.
    np.testing.assert_allclose(est_planned + err_planned, plan.cov, rtol=1e-9, atol=1e-14)

    def cov(s, o):
        m = s / n
        return o / n - np.einsum("ti,tj->tij", m, m), m

    c_true, m_true = cov(out["dev_sum"], out["dev_outer"])
    c_est, m_est = cov(out["est_sum"], out["est_outer"])
    c_err, m_err = cov(out["err_sum"], out["err_outer"])
    scale = np.linalg.norm(plan.cov, axis=(1, 2))
    for t in range(1, plan.steps + 1):
        sd = np.sqrt(np.trace(plan.cov[t]))
        # Unbiased: the estimate and the state have the planned mean, the error mean 0.
        assert np.linalg.norm(m_true[t]) < 0.03 * sd and np.linalg.norm(m_est[t]) < 0.03 * sd
        assert np.linalg.norm(m_err[t]) < 0.03 * sd
        for emp, ref in ((c_true, plan.cov), (c_est, est_planned), (c_err, err_planned)):
            assert np.linalg.norm(emp[t] - ref[t]) < 0.06 * scale[t], t
        # Cov(Z) = Cov(Ẑ) + Cov(Z − Ẑ): the estimate is uncorrelated with its error.
        assert np.linalg.norm(c_true[t] - c_est[t] - c_err[t]) < 0.03 * scale[t], t
    # The root: the estimate is the known root mean, the error is the whole root covariance.
    assert np.all(out["est_outer"][0] == 0)
    np.testing.assert_allclose(c_err[0], plan.root_cov, atol=0.06 * max(scale[0], 1e-12))


def test_cov_check_can_fail(plan):
    """The invariant test above detects a wrong filter: a broken gain changes Cov(Z − Ẑ)."""
    import dataclasses

    bad = dataclasses.replace(plan, L=plan.L * 0.3)
    loop = ClosedLoop(bad)
    n = 20000
    out = loop.simulate(NoiseFamily("gaussian").standard(np.random.default_rng(1), (loop.D, n)),
                        estimate=True)
    err_planned = plan.filter_cov
    c_err = out["err_outer"] / n
    t = plan.steps
    assert np.linalg.norm(c_err[t] - err_planned[t]) > 0.1 * np.linalg.norm(err_planned[t])
