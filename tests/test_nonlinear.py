"""Nonlinear robots: models, Jacobians, the EKF/UKF beliefs against filterpy, iLQR steering, the
planner on per-edge beliefs, exported plans and the nonlinear closed loop."""

from __future__ import annotations

import json

import numpy as np
import pytest

import ofdr
from ofdr.belief import nonlinear as nl
from ofdr.belief.linear import LinearPropagator
from ofdr.errors import OptionError, ResultFileError, ScenarioError
from ofdr.options import PlannerOptions
from ofdr.planning.planner import Planner
from ofdr.problem import builtin
from ofdr.problem.files import dump_scenario_toml, load_scenario_file, scenario_from_dict
from ofdr.problem.robots import NonlinearRobot, nonlinear_robot, wrap_angle
from ofdr.results.schema import dumps_strict, plan_from_document

filterpy = pytest.importorskip("filterpy.kalman")


def _fd_jacobian(f, x, eps=1e-6):
    x = np.asarray(x, float)
    f0 = f(x)
    J = np.zeros((f0.size, x.size))
    for j in range(x.size):
        d = np.zeros_like(x)
        d[j] = eps
        J[:, j] = (f(x + d) - f(x - d)) / (2 * eps)
    return J


@pytest.fixture(scope="module")
def unicycle():
    return builtin.unicycle()


@pytest.fixture(scope="module")
def car():
    return builtin.car()


@pytest.fixture(scope="module")
def uni_plan():
    # The linearised beliefs: these tests check the linearisation itself (the calibrated default
    # widens it; tests/test_calibration.py).
    return ofdr.plan("unicycle", iterations=900, seed=1, belief_bound="linearised")


# ----------------------------------------------------------------------------- models
@pytest.mark.parametrize("name", ["unicycle", "diffdrive", "car", "flytrap"])
def test_jacobians_match_finite_differences(name):
    r = builtin.get(name).robot
    assert isinstance(r, NonlinearRobot)
    rng = np.random.default_rng(3)
    for _ in range(5):
        x = rng.normal(size=r.n) + np.array([0.5, 0.7] + [0.0] * (r.n - 2))
        if r.model == "bicycle":
            x[3] = 0.4 + rng.random()
        u = rng.uniform(-0.5, 0.5, r.m)
        Ax, Bu = r.jacobians(x, u)
        np.testing.assert_allclose(Ax, _fd_jacobian(lambda z, u=u: r.f(z, u), x), atol=1e-8)
        np.testing.assert_allclose(Bu, _fd_jacobian(lambda w, x=x: r.f(x, w), u), atol=1e-8)
        Hx = r.measure_jacobian(x)
        # Bearings are wrapped: differentiate away from the cut (the test points are).
        np.testing.assert_allclose(Hx, _fd_jacobian(r.h, x), atol=1e-7)


def test_models_are_the_stated_equations():
    r = builtin.unicycle().robot
    x, u = np.array([0.3, -0.2, 0.7]), np.array([0.5, -1.0])
    dt = r.dt
    np.testing.assert_allclose(r.f(x, u), [0.3 + dt * 0.5 * np.cos(0.7), -0.2 + dt * 0.5 * np.sin(0.7),
                                           0.7 - dt], rtol=0, atol=1e-15)
    c = builtin.car().robot
    x, u = np.array([1.0, 2.0, 0.3, 0.8]), np.array([0.2, 0.25])
    L = c.wheelbase
    np.testing.assert_allclose(c.f(x, u), [1.0 + c.dt * 0.8 * np.cos(0.3), 2.0 + c.dt * 0.8 * np.sin(0.3),
                                           0.3 + c.dt * 0.8 * np.tan(0.25) / L, 0.8 + c.dt * 0.2], atol=1e-15)
    # Range and bearing to each landmark, the bearing wrapped.
    x = np.array([0.5, 0.5, 3.0, 0.0])
    y = c.h(x)
    for i, (lx, ly) in enumerate(c.landmarks):
        assert y[2 * i] == pytest.approx(np.hypot(lx - 0.5, ly - 0.5))
        assert y[2 * i + 1] == pytest.approx(wrap_angle(np.arctan2(ly - 0.5, lx - 0.5) - 3.0))
        assert -np.pi <= y[2 * i + 1] < np.pi


# ----------------------------------------------------------------------------- filters vs filterpy
def _edge(scn, target, estimator="ekf"):
    prop = nl.NonlinearPropagator(scn, estimator=estimator)
    e = prop.propagate(prop.root_mean[None], np.array([prop.root_key]), np.asarray(target, float))
    U = prop.nominal_inputs(prop.root_mean[None], np.array([prop.root_key]), np.asarray(target, float))[0]
    return prop, e, U


@pytest.mark.parametrize("name", ["unicycle", "diffdrive", "car"])
def test_planning_ekf_equals_filterpy_extended_kalman_filter(name):
    scn = builtin.get(name)
    prop, e, U = _edge(scn, scn.start_position + np.array([0.25, 0.15]))
    r, model = scn.robot, prop.model
    st = prop.store
    Z = e.means[0]
    ekf = filterpy.ExtendedKalmanFilter(dim_x=model.nz, dim_z=model.C.shape[0])
    ekf.Q = model.G @ model.W @ model.G.T
    ekf.R = model.H @ model.V @ model.H.T
    P = st.S[e.keys[0, 0]].copy()
    for t in range(prop.horizon):
        ekf.x, ekf.P = Z[t].copy(), P
        ekf.F = r.jacobians(Z[t], U[t])[0]
        ekf.predict()  # P = F P Fᵀ + Q (the state prediction is replaced next)
        ekf.x = r.f(Z[t], U[t])
        np.testing.assert_allclose(ekf.x, Z[t + 1], atol=1e-12)
        ekf.update(r.h(ekf.x), HJacobian=r.measure_jacobian, Hx=r.h)
        k = e.keys[0, t + 1]
        np.testing.assert_allclose(st.S[k], ekf.P, rtol=1e-9, atol=1e-14)
        np.testing.assert_allclose(st.L[k], ekf.K, rtol=1e-9, atol=1e-12)
        P = ekf.P.copy()


def _ut_mean_fn(ang):
    def mean(sigmas, Wm):
        out = Wm @ sigmas
        for j in ang:
            out[j] = sigmas[0, j] + Wm @ np.array([wrap_angle(a - sigmas[0, j]) for a in sigmas[:, j]])
        return out
    return mean


def _residual_fn(ang):
    def res(a, b):
        d = np.asarray(a, float) - b
        for j in ang:
            d[j] = wrap_angle(d[j])
        return d
    return res


@pytest.mark.parametrize("name", ["unicycle", "diffdrive", "car"])
def test_planning_ukf_equals_filterpy_unscented_kalman_filter(name):
    scn = builtin.get(name)
    prop, e, U = _edge(scn, scn.start_position + np.array([0.25, 0.15]), "ukf")
    r, model = scn.robot, prop.model
    nz, p = model.nz, model.C.shape[0]
    angy = list(np.flatnonzero(r.angle_rows))
    pts = filterpy.MerweScaledSigmaPoints(nz, alpha=nl.UKF_ALPHA, beta=nl.UKF_BETA, kappa=nl.UKF_KAPPA,
                                          subtract=_residual_fn([2]))
    ukf = filterpy.UnscentedKalmanFilter(
        dim_x=nz, dim_z=p, dt=r.dt, hx=lambda x: r.h(x), fx=lambda x, dt, u: r.f(x, u), points=pts,
        x_mean_fn=_ut_mean_fn([2]), z_mean_fn=_ut_mean_fn(angy), residual_x=_residual_fn([2]),
        residual_z=_residual_fn(angy))
    ukf.Q = model.G @ model.W @ model.G.T
    ukf.R = model.H @ model.V @ model.H.T
    st = prop.store
    P = st.S[e.keys[0, 0]].copy()
    for t in range(prop.horizon):
        ukf.x, ukf.P = e.means[0, t].copy(), P
        ukf.predict(u=U[t])
        ukf.update(r.h(e.means[0, t + 1]))
        k = e.keys[0, t + 1]
        np.testing.assert_allclose(st.S[k], ukf.P, rtol=1e-7, atol=1e-13)
        np.testing.assert_allclose(st.L[k], ukf.K, rtol=1e-7, atol=1e-11)
        P = st.S[k].copy()


@pytest.mark.slow
def test_online_filter_equals_filterpy_on_a_noisy_rollout(uni_plan):
    """The Monte Carlo's EKF (Jacobians at the estimate, angle-wrapped innovations) step by step."""
    res = uni_plan
    model, p = res.model, res.path
    r = model.robot
    km = nl.KernelModel.of(model)
    rng = np.random.default_rng(5)
    Z = (p.mean[0] + rng.normal(scale=0.05, size=3))[None].copy()
    Zh = p.mean[0][None].copy()
    S = res.root_cov[None].copy()
    ekf = filterpy.ExtendedKalmanFilter(dim_x=3, dim_z=2)
    ekf.Q, ekf.R = model.G @ model.W @ model.G.T, model.H @ model.V @ model.H.T
    lo, hi = r.input_low, r.input_high
    for t in range(12):
        w = rng.normal(scale=0.01, size=(1, 3))
        v = rng.normal(scale=0.03, size=(1, 2))
        dz = Zh[0] - p.mean[t]
        dz[2] = wrap_angle(dz[2])
        u = np.clip(p.u_nominal[t] + p.K[t] @ dz, lo, hi)
        z_true = r.f(Z[0], u) + w[0]
        y = r.h(z_true) + v[0]
        ekf.x, ekf.P = Zh[0].copy(), S[0].copy()
        ekf.F = r.jacobians(Zh[0], u)[0]
        ekf.predict()
        ekf.x = r.f(Zh[0], u)
        ekf.update(y, HJacobian=r.measure_jacobian, Hx=r.h, residual=_residual_fn([]))
        km.fly(False, p.mean[t], p.u_nominal[t], p.K[t], Z, Zh, S, w, v)
        np.testing.assert_allclose(Z[0], z_true, atol=1e-13)
        np.testing.assert_allclose(Zh[0], ekf.x, atol=1e-10)
        np.testing.assert_allclose(S[0], ekf.P, rtol=1e-9, atol=1e-14)


# ----------------------------------------------------------------------------- steering
def test_saturation_is_respected_by_every_nominal(uni_plan, car):
    """The nominal keeps within NOMINAL_LIMIT_SHARE of the limits (room for the feedback), the
    flown policy within the limits themselves."""
    r = uni_plan.model.robot
    lim = nl.NOMINAL_LIMIT_SHARE * r.input_high
    assert np.all(np.abs(uni_plan.path.u_nominal) <= lim + 1e-12)
    assert np.any(np.isclose(np.abs(uni_plan.path.u_nominal), lim))  # the limits bind somewhere
    prop = nl.NonlinearPropagator(car)
    targets = car.start_position + np.random.default_rng(0).uniform(-0.6, 0.6, (40, 2))
    U = prop.nominal_inputs(prop.root_mean[None], np.array([0]), targets)
    assert np.all(np.abs(U) <= nl.NOMINAL_LIMIT_SHARE * car.robot.input_high + 1e-12)
    # The flown policy: far-off estimates ask for more than the limits and get the limits.
    from ofdr.montecarlo.flight import NonlinearDynamics, SaturatedPolicy

    d = NonlinearDynamics(uni_plan.model)
    p = uni_plan.path
    pol = SaturatedPolicy(p.K, p.u_nominal, p.mean, d)
    zh = p.mean[5][:, None] + np.random.default_rng(1).normal(scale=1.0, size=(3, 200))
    u = pol(zh, 5)
    assert np.all(np.abs(u) <= r.input_high[:, None] + 1e-15)
    assert np.any(np.isclose(np.abs(u), r.input_high[:, None]))


def test_ilqr_reaches_a_reachable_target_and_lowers_the_cost(unicycle):
    prop = nl.NonlinearPropagator(unicycle)
    ahead = np.array([0.2, 0.02])
    e = prop.propagate(prop.root_mean[None], np.array([0]), ahead)
    assert np.hypot(*(e.means[0, -1, :2] - ahead)) < 0.02
    tg = np.array([0.15, 0.1])
    e = prop.propagate(prop.root_mean[None], np.array([0]), tg)
    # The iLQR cost is below that of its first guess (a turn-toward-the-target rollout).
    k = prop.kernel_model
    lo, hi = nl.NOMINAL_LIMIT_SHARE * k.ulo, nl.NOMINAL_LIMIT_SHARE * k.uhi  # the nominal's limits
    n = 3
    X0, U0 = np.empty((prop.horizon + 1, n)), np.empty((prop.horizon, 2))
    nl._initial_controls(k.code, k.fp, k.A[:n, :n].copy(), k.B[:n].copy(), prop.root_mean.copy(), tg,
                         lo, hi, U0)
    zero = np.zeros((prop.horizon, 2, n))
    nl._rollout(k.code, k.fp, k.A[:n, :n].copy(), k.B[:n].copy(), prop.root_mean.copy(), X0, U0,
                np.zeros((prop.horizon, 2)), zero, 0.0, lo, hi, 2, X0, U0)
    xs = np.array([tg[0], tg[1], np.arctan2(tg[1], tg[0])])
    U = prop.nominal_inputs(prop.root_mean[None], np.array([0]), tg)[0]
    J0 = nl._total_cost(X0, U0, xs, prop._Q, prop._R, prop._QT, 2)
    J = nl._total_cost(e.means[0, :, :3].copy(), U, xs, prop._Q, prop._R, prop._QT, 2)
    assert J < J0
    # ... and within 1 % of the cost iLQR converges to with a tolerance of 1e-12 (the planner
    # stops at a relative decrease of 1e-3 per iteration).
    X, Uc, Kc = np.empty_like(X0), np.empty_like(U0), np.empty((prop.horizon, 2, n))
    from ofdr.belief.nonlinear import ilqr  # the module whose globals steer_edge's Python form reads

    old = ilqr.ILQR_MAX_ITER, ilqr.ILQR_RTOL
    steer = getattr(ilqr.steer_edge, "py_func", ilqr.steer_edge)  # the module constants read live
    args = (k.code, k.fp, k.A[:n, :n].copy(), k.B[:n].copy(), prop.root_mean.copy(), tg,
            prop._Q, prop._R, prop._QT, lo, hi, 2)
    try:
        ilqr.ILQR_MAX_ITER = 1  # the patch reaches the steering (it did not when set on the package)
        assert steer(*args, np.empty_like(X0), np.empty_like(U0), np.empty_like(Kc)) == 1
        ilqr.ILQR_MAX_ITER, ilqr.ILQR_RTOL = 200, 1e-12
        iterations = steer(*args, X, Uc, Kc)
    finally:
        ilqr.ILQR_MAX_ITER, ilqr.ILQR_RTOL = old
    assert iterations < 200  # converged (or stalled at the optimum), not cut off
    Jc = nl._total_cost(X, Uc, xs, prop._Q, prop._R, prop._QT, 2)
    assert Jc <= J <= 1.01 * Jc


def test_linear_robot_through_the_nonlinear_path_gives_the_linear_tree(one_obstacle):
    """iLQR is exact in one step on a linear-quadratic problem, the EKF is the Kalman filter:
    the per-edge path must grow the linear planner's tree."""
    o = PlannerOptions(iterations=150, seed=4, mode="dr", risk_bound="face")
    lin = Planner(one_obstacle, o, loop="python")
    lin.run()
    nlp = Planner(one_obstacle, o, propagator=nl.NonlinearPropagator(one_obstacle), loop="python")
    nlp.run()
    n = lin.tree.n
    assert nlp.tree.n == n and n > 20
    np.testing.assert_array_equal(nlp.tree.parent[:n], lin.tree.parent[:n])
    np.testing.assert_allclose(nlp.tree.means[:n], lin.tree.means[:n], atol=1e-9)
    np.testing.assert_allclose(nlp.tree.cost[:n], lin.tree.cost[:n], rtol=1e-9)
    # The covariances of every node agree too (per edge there, per depth here).
    cn = nlp.propagator.store.true_cov(nlp.tree.keys[:n])
    cl = lin.propagator.store.true_cov(lin.tree.keys[:n])
    np.testing.assert_allclose(cn, cl, rtol=1e-8, atol=1e-14)
    assert isinstance(lin.propagator, LinearPropagator)


def test_store_compaction_keeps_every_node_belief(unicycle):
    """Rows of edges that were not kept are dropped each iteration; every node must still address
    the beliefs of its own edge: re-propagate each node from its parent and compare."""
    pl = Planner(unicycle, PlannerOptions.from_mapping(dict(unicycle.planner, iterations=300, seed=2)))
    pl.run()
    t, prop = pl.tree, pl.propagator
    n = t.n
    live = np.unique(t.keys[:n])
    assert live.size == 1 + (n - 1) * prop.horizon  # each node owns its edge's rows
    # Only kept rows remain (and rows of subtrees a rewire replaced), far fewer than propagated.
    assert prop.store.size < 0.3 * pl.stats.edges_propagated * prop.horizon
    ids = np.arange(1, n)
    par = t.parent[ids]
    e = prop.propagate(t.means[par, -1], t.keys[par, -1], t.target[ids])
    np.testing.assert_array_equal(e.means, t.means[ids])
    np.testing.assert_array_equal(prop.store.Pi[e.keys[:, 1:]], prop.store.Pi[t.keys[ids, 1:]])
    np.testing.assert_array_equal(t.keys[ids, 0], t.keys[par, -1])


def test_ukf_and_ekf_plans_agree_to_first_order(unicycle):
    tg = np.array([0.2, 0.1])
    pe = nl.NonlinearPropagator(unicycle, estimator="ekf")
    pu = nl.NonlinearPropagator(unicycle, estimator="ukf")
    ee = pe.propagate(pe.root_mean[None], np.array([0]), tg)
    eu = pu.propagate(pu.root_mean[None], np.array([0]), tg)
    np.testing.assert_array_equal(ee.means, eu.means)  # the same nominal
    ce, cu = pe.store.true_cov(ee.keys[0]), pu.store.true_cov(eu.keys[0])
    assert np.abs(ce - cu).max() <= 0.05 * np.abs(ce).max()
    assert not np.allclose(ce[1:], cu[1:], rtol=1e-9, atol=0)  # ... and they are different filters


# ----------------------------------------------------------------------------- plans, files, checks
def test_plan_exports_a_flyable_policy_and_the_reader_checks_it(uni_plan):
    res = uni_plan
    assert res.goal_reached and res.stats["loop"] in ("compiled", "python")  # the same tree either way
    p = res.path
    np.testing.assert_allclose(np.einsum("tmz,tz->tm", p.K, p.mean[:-1]) + p.k, p.u_nominal, atol=1e-12)
    doc = json.loads(dumps_strict(res.to_dict()))
    assert doc["model"]["robot"]["robot"]["model"] == "unicycle"
    assert len(doc["policy"]["u_nominal"]) == p.steps
    pf = plan_from_document(doc)
    np.testing.assert_array_equal(pf.u_nominal, p.u_nominal)
    assert pf.model.kind == "unicycle"
    bad = json.loads(dumps_strict(res.to_dict()))
    bad["policy"]["u_nominal"][3][0] += 0.05
    with pytest.raises(ResultFileError, match="policy"):
        plan_from_document(bad)


def test_risk_bound_holds_along_the_path(uni_plan):
    assert uni_plan.path.risk.max() <= uni_plan.options.alpha * (1 + 1e-9)


def test_zero_noise_rollout_follows_the_nominal_exactly(uni_plan):
    p, model = uni_plan.path, uni_plan.model
    km = nl.KernelModel.of(model)
    R = 3
    Z = np.repeat(p.mean[:1], R, axis=0)
    Zh = Z.copy()
    S = np.repeat(uni_plan.root_cov[None], R, axis=0)
    zw, zv = np.zeros((R, 3)), np.zeros((R, 2))
    for t in range(p.steps):
        km.fly(False, p.mean[t], p.u_nominal[t], p.K[t], Z, Zh, S, zw, zv)
        np.testing.assert_array_equal(Z, np.repeat(p.mean[t + 1][None], R, axis=0))
        np.testing.assert_array_equal(Zh, Z)


def test_small_noise_monte_carlo_converges_to_the_planned_moments(uni_plan):
    """Scaling W, V and the root covariance by ε² scales the linearised covariances by ε² and leaves
    the gains alone: the nonlinear closed loop's moments / ε² must approach the plan as ε → 0."""
    res = uni_plan
    p, model = res.path, res.model
    km = nl.KernelModel.of(model)
    N = min(p.steps, 60)
    R = 6000

    def empirical(eps, seed):
        rng = np.random.default_rng(seed)
        F0 = np.linalg.cholesky(res.root_cov + 1e-300 * np.eye(3))
        Z = p.mean[0] + eps * rng.standard_normal((R, 3)) @ F0.T
        Zh = np.repeat(p.mean[:1], R, axis=0)
        S = np.repeat((eps**2 * res.root_cov)[None], R, axis=0)
        km_eps = nl.KernelModel(**{**km.__dict__, "GWG": eps**2 * km.GWG, "HVH": eps**2 * km.HVH})
        Fw, Fv = np.linalg.cholesky(model.W), np.linalg.cholesky(model.V)
        for t in range(N):
            w = eps * rng.standard_normal((R, 3)) @ (model.G @ Fw).T
            v = eps * rng.standard_normal((R, 2)) @ (model.H @ Fv).T
            km_eps.fly(False, p.mean[t], p.u_nominal[t], p.K[t], Z, Zh, S, w, v)
        d = Z - p.mean[N]
        d[:, 2] = np.vectorize(wrap_angle)(d[:, 2])
        return d.mean(axis=0) / eps, (d.T @ d / R) / eps**2

    planned = p.cov[N]
    sd = np.sqrt(np.diag(planned))
    m_small, c_small = empirical(0.02, 1)
    corr = c_small / np.outer(sd, sd)
    # Sampling error of a covariance entry over R draws is about sqrt(2/R) ≈ 0.018 in correlation units.
    assert np.abs(corr - planned / np.outer(sd, sd)).max() < 0.08
    assert np.all(np.abs(m_small) < 5 * sd / np.sqrt(R) + 0.02 * sd)
    # Heavy noise: the linearisation error is visible (larger than at small noise).
    _, c_big = empirical(3.0, 1)
    err_small = np.abs(c_small - planned).max() / np.abs(planned).max()
    err_big = np.abs(c_big - planned).max() / np.abs(planned).max()
    assert err_big > err_small


# ----------------------------------------------------------------------------- scenario files and errors
@pytest.mark.parametrize("name", ["unicycle", "diffdrive", "car", "flytrap"])
def test_nonlinear_scenarios_round_trip_through_toml(tmp_path, name):
    scn = builtin.get(name)
    f = tmp_path / f"{name}.toml"
    f.write_text(dump_scenario_toml(scn))
    back = load_scenario_file(f)
    assert isinstance(back.robot, NonlinearRobot)
    assert back.to_dict() == scn.to_dict()


def _toml_dict(name="unicycle"):
    return builtin.get(name).to_dict()


@pytest.mark.parametrize("edit, match", [
    (lambda d: d["robot"].update(model="tricycle"), "robot.model"),
    (lambda d: d["robot"].update(A=[[1.0]]), "robot.A"),
    (lambda d: d["sensor"].update(C=[[1.0, 0, 0]]), "sensor.C"),
    (lambda d: d["robot"].update(v_max=-1.0), "robot.v_max"),
    (lambda d: d["robot"].update(v_max="fast"), "robot.v_max"),
    (lambda d: d["noise"].update(V=[[1e-3]]), "noise.V"),
    (lambda d: d["robot"].update(G=[[1.0, 0.0], [0.0, 1.0]]), "robot.G"),
    (lambda d: d["sensor"].update(position=False), "sensor"),
    (lambda d: d["start"].update(mean=[0.0, 0.0]), "start.mean"),
    (lambda d: d["sensor"].update(landmarks=[{"x": 1.0}]), "sensor.landmarks"),
])
def test_bad_nonlinear_scenarios_name_the_field(edit, match):
    d = _toml_dict()
    edit(d)
    with pytest.raises(ScenarioError, match=match.replace(".", r"\.")):
        scenario_from_dict(d, "test")


@pytest.mark.slow
def test_bicycle_steering_limit_and_stationary_root_are_checked():
    d = _toml_dict("car")
    d["robot"]["delta_max"] = 1.5
    with pytest.raises(ScenarioError, match="delta_max"):
        scenario_from_dict(d)
    scn = builtin.unicycle()
    with pytest.raises(ScenarioError, match="stationary"):
        Planner(scn.replace(root="stationary"), PlannerOptions(iterations=5))


def test_lqg_cost_is_refused_for_a_nonlinear_robot(unicycle):
    with pytest.raises(OptionError, match="edge_cost"):
        ofdr.plan(unicycle, iterations=5, edge_cost="lqg")
    with pytest.raises(OptionError, match="estimator"):
        ofdr.plan(unicycle, iterations=5, estimator="pf")


# ----------------------------------------------------------------------------- validate and run
@pytest.mark.slow
def test_validate_flies_the_nonlinear_truth_with_the_online_filter(uni_plan):
    """``validate``'s rollouts (the flight pieces: NonlinearDynamics, OnlineNonlinearFilter,
    SaturatedPolicy) equal the combined kernel fed the same noise, and the report carries the
    linearisation's moment error."""
    from ofdr.montecarlo.flight import OnlineNonlinearFilter
    from ofdr.montecarlo.noise import parse_families, sqrt_factor
    from ofdr.montecarlo.validate import ClosedLoop, validate
    from ofdr.results.schema import load_plan

    plan = load_plan(uni_plan)
    loop = ClosedLoop(plan)
    assert isinstance(loop.flight().estimator, OnlineNonlinearFilter)
    # The worst-case attacks' noise sensitivity is the closed loop linearised along the nominal:
    # it reproduces the planned covariances.
    for t in (1, plan.steps // 2, plan.steps):
        Sens = loop._sensitivity(t)[: plan.model.nz]
        np.testing.assert_allclose(Sens @ Sens.T, plan.cov[t], rtol=1e-9, atol=1e-15)
    R = 50
    eta = loop.draw(parse_families("gaussian")[0], np.random.default_rng(2), R, None)
    out = loop.simulate(eta, keep=R)
    model, p = plan.model, uni_plan.path
    km = nl.KernelModel.of(model)
    init, ws, vs = loop.slices()
    Z = (plan.root_mean[:, None] + sqrt_factor(plan.root_cov) @ eta[init]).T.copy()
    Zh = np.repeat(plan.root_mean[None], R, axis=0)
    S = np.repeat(plan.root_cov[None], R, axis=0)
    GF, HF = model.G @ sqrt_factor(model.W), model.H @ sqrt_factor(model.V)
    for t in range(plan.steps):
        km.fly(False, p.mean[t], p.u_nominal[t], p.K[t], Z, Zh, S, (GF @ eta[ws[t]]).T, (HF @ eta[vs[t]]).T)
    np.testing.assert_allclose(out["xy"][:, -1], Z[:, :2], rtol=0, atol=1e-9)
    rep = validate(plan, parse_families("gaussian,worst-case"), samples=300, seed=0)
    for fr in rep.families.values():
        assert np.all(np.isfinite(fr.mean_error)) and np.all(np.isfinite(fr.cov_error))
        assert fr.mean_error[0] < 0.5  # the root: exact up to sampling error
    assert "moment_error" in rep.to_dict()["families"]["gaussian"]


def test_moment_error_counts_a_full_turn_of_the_heading_as_no_error(uni_plan):
    """The same flight against the plan's headings turned by 2π (the same headings): the same
    deviations. Unwrapped, one flight circling once showed as a 2π moment error (flytrap's
    thousands, issue 20)."""
    import dataclasses

    from ofdr.montecarlo.noise import parse_families
    from ofdr.montecarlo.validate import ClosedLoop
    from ofdr.problem.geometry import wrap_differences
    from ofdr.results.schema import load_plan

    plan = load_plan(uni_plan)
    mean = plan.mean.copy()
    mean[:, 2] += 2.0 * np.pi
    turned = dataclasses.replace(plan, mean=mean)
    loop, loop2 = ClosedLoop(plan), ClosedLoop(turned)
    eta = loop.draw(parse_families("gaussian")[0], np.random.default_rng(5), 64, None)
    a, b = loop.simulate(eta, estimate=True), loop2.simulate(eta, estimate=True)
    np.testing.assert_array_equal(a["xy"], b["xy"])  # the policy wraps: the same flight
    for key in ("dev_sum", "dev_outer", "est_sum", "est_outer", "err_sum", "err_outer"):
        np.testing.assert_allclose(a[key], b[key], rtol=0, atol=1e-9, err_msg=key)
    assert np.abs(a["dev_sum"][:, 2]).max() < 64 * np.pi  # each wrapped row within [−π, π)
    d = np.array([[2 * np.pi + 0.1, -3 * np.pi], [1.0, 7.0]])
    np.testing.assert_allclose(wrap_differences(d.copy(), np.array([True, False])),
                               [[0.1, -np.pi], [1.0, 7.0]], atol=1e-12)
    np.testing.assert_array_equal(wrap_differences(d.copy(), np.zeros(0, dtype=int)), d)


@pytest.mark.slow
def test_run_flies_a_nonlinear_robot_and_replans_from_its_belief():
    res = ofdr.run("unicycle", episodes=2, replan="edge", replan_iterations=150, noise="gaussian",
                   iterations=600, seed=3, trace=0)
    assert len(res.episodes) == 2
    ep = res.episodes[0]
    assert ep.replans and all(r["belief"]["mean"] for r in ep.replans)
    assert ep.trace is not None and ep.trace.S.shape[1:] == (3, 3)
    again = ofdr.run("unicycle", episodes=1, replan="edge", replan_iterations=150, noise="gaussian",
                     iterations=600, seed=3, trace=None)
    np.testing.assert_array_equal(again.episodes[0].positions, ep.positions)  # reproducible


@pytest.mark.slow
def test_run_with_zero_noise_follows_the_nonlinear_plan():
    res = ofdr.run("unicycle", episodes=1, replan="never", noise="none", iterations=600, seed=1, trace=0)
    ep, path = res.episodes[0], res.initial.path
    np.testing.assert_allclose(ep.trace.z, path.mean[: ep.trace.z.shape[0]], atol=1e-12)


def test_parameters_of_the_other_model_are_refused():
    d = _toml_dict("car")
    d["robot"]["v_max"] = 0.5
    with pytest.raises(ScenarioError, match=r"robot\.v_max: not a parameter of a bicycle"):
        scenario_from_dict(d)
    with pytest.raises(ScenarioError, match=r"robot\.wheelbase: not a parameter of a unicycle"):
        nonlinear_robot("unicycle", G=np.eye(3), W=np.eye(3), V=np.eye(2), wheelbase=0.5)
    d = _toml_dict("unicycle")
    d["robot"]["v_max"] = "none"  # no limit, as "inf"
    assert np.isinf(scenario_from_dict(d).robot.v_max)
    d["sensor"]["landmarks"] = [[2.0, 0.1]]
    with pytest.raises(ScenarioError, match=r"\[\[sensor\.landmarks\]\]"):
        scenario_from_dict(d)


def _double_W(table):
    table["W"] = (2 * np.array(table["W"])).tolist()


@pytest.mark.parametrize("edit, match", [
    (lambda d: d["model"]["robot"]["robot"].update(v_max=0.3), "scenario.robot"),
    (lambda d: (d["model"]["robot"]["robot"].update(v_max=0.3), d["scenario"]["robot"].update(v_max=0.3)),
     "policy.u_nominal"),
    (lambda d: d["model"].pop("robot"), "model.robot: missing"),
    (lambda d: _double_W(d["model"]["robot"]["noise"]), "scenario.noise"),
    (lambda d: (_double_W(d["model"]["robot"]["noise"]), _double_W(d["scenario"]["noise"])),
     "model.robot.noise.W"),
    (lambda d: d["options"].update(estimator="ukf"), "policy.L"),
])
def test_edited_nonlinear_plans_are_refused(uni_plan, edit, match):
    doc = json.loads(dumps_strict(uni_plan.to_dict()))
    edit(doc)
    with pytest.raises(ResultFileError, match=match.replace(".", r"\.")):
        plan_from_document(doc)


@pytest.mark.slow
def test_ukf_plan_is_re_derived_by_the_reader():
    res = ofdr.plan("unicycle", iterations=300, seed=1, estimator="ukf")
    doc = json.loads(dumps_strict(res.to_dict()))
    pf = plan_from_document(doc)
    cov, L = nl.ukf_path_beliefs(pf.model, pf.root_cov, pf.mean, pf.u_nominal, pf.K)
    np.testing.assert_allclose(cov, pf.cov, rtol=0, atol=1e-15)
    np.testing.assert_allclose(L, pf.L, rtol=0, atol=1e-15)


@pytest.mark.slow
def test_figure_draws_headings_and_landmarks():
    import matplotlib

    matplotlib.use("Agg")
    from ofdr.plotting import plan_figure

    res = ofdr.plan("car", iterations=60, seed=0)
    fig = plan_figure(res)
    gids = {a.get_gid() for ax in fig.axes for a in ax.get_children()}
    assert "landmarks" in gids
    res = ofdr.plan("unicycle", iterations=300, seed=1)
    assert res.path is not None
    gids = {a.get_gid() for ax in plan_figure(res).axes for a in ax.get_children()}
    assert "heading" in gids


def test_compiled_loop_takes_nonlinear_robots_and_refuses_a_propagator_without_a_compiled_form(unicycle):
    from ofdr.risk._jit import HAVE_NUMBA

    if HAVE_NUMBA:
        assert Planner(unicycle, PlannerOptions(iterations=5), loop="compiled").loop == "compiled"

    class NoCompiledForm(nl.NonlinearPropagator):
        edge_kernel = None  # type: ignore[assignment]

    with pytest.raises(OptionError, match="compiled loop does not support"):
        Planner(unicycle, PlannerOptions(iterations=5), propagator=NoCompiledForm(unicycle), loop="compiled")


def test_an_unknown_robot_code_is_an_error_not_another_robots_motion():
    """A model added to ``MODELS`` without its kernel branches fails loudly (it used to fall
    through to the linear robot's step and the bicycle's Jacobians)."""
    from ofdr.problem.robots import robot_jacobians, robot_step

    fp, x, u = np.array([0.1, 0.3]), np.zeros(4), np.zeros(2)
    A, B = np.eye(4), np.zeros((4, 2))
    with pytest.raises(ValueError, match="unknown robot code"):
        robot_step(99, fp, A, B, x, u, np.empty(4))
    with pytest.raises(ValueError, match="unknown robot code"):
        robot_jacobians(99, fp, A, B, x, u, np.empty((4, 4)), np.empty((4, 2)))
    from ofdr.belief.nonlinear import _initial_controls

    with pytest.raises(ValueError, match="unknown robot code"):
        _initial_controls(99, fp, A, B, x, np.ones(2), -np.ones(2), np.ones(2), np.empty((3, 2)))
