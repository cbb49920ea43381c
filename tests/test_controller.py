"""ofdr.Controller: the plan's filter and policy stepped by a caller's loop, re-flown by
independent implementations (filterpy's Kalman filter, a hand-written unicycle EKF, ofdr's
validate pieces), its consistency monitor and its refusals."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import ofdr
from ofdr.controller import Controller, ControllerError
from ofdr.montecarlo.flight import (
    Flight,
    LinearDynamics,
    NonlinearDynamics,
    OnlineNonlinearFilter,
    SaturatedPolicy,
)

filterpy = pytest.importorskip("filterpy.kalman")


@pytest.fixture(scope="module")
def lin_plan(one_obstacle):
    res = ofdr.plan(one_obstacle, iterations=500, seed=0)
    assert res.path is not None
    return res


@pytest.fixture(scope="module")
def uni_plan():
    res = ofdr.plan("unicycle", iterations=900, seed=1)
    assert res.path is not None
    return res


def _truth(res, seed: int, scale: float = 1.0):
    """A true flight's noise: initial state, standardised process and measurement noise."""
    rng = np.random.default_rng(seed)
    m = res.model
    nz, q, r = m.nz, m.G.shape[1], m.H.shape[1]
    F0 = np.linalg.cholesky(res.root_cov + 1e-15 * np.eye(nz))
    N = res.path.steps
    return (res.model.prior_mean + scale * F0 @ rng.standard_normal(nz), scale * rng.standard_normal((N, q)),
            scale * rng.standard_normal((N, r)))


def _fly_controller(ctrl: Controller, dyn, z0, w, v, drop=()):
    """Fly ``ctrl`` against the truth ``dyn``; returns inputs (N, m), estimates (N + 1, nz), the
    measurements given (None for a dropout) and the monitor's NIS after every measurement."""
    z = z0[:, None].copy()
    us, zhs, ys, nis = [], [ctrl.estimate], [], []
    u = ctrl.step(None)
    for t in range(ctrl.steps):
        us.append(u)
        z = dyn.true_step(z, u[:, None], w[t][:, None])
        y = None if t + 1 in drop else dyn.measure(z, v[t][:, None])[:, 0]
        ys.append(y)
        if t < ctrl.steps - 1:
            u = ctrl.step(y)
        else:
            ctrl.observe(y)
        zhs.append(ctrl.estimate)
        nis.append(ctrl.monitor.nis)
    assert ctrl.done
    return np.array(us), np.array(zhs), ys, nis


# ----------------------------------------------------------------------------- linear robot
def test_linear_controller_flies_validates_closed_loop(lin_plan):
    """Every measurement arriving, the controller flies the plan's exported gains: the same
    inputs and estimates as validate's flight pieces on the same noise."""
    from ofdr.montecarlo.flight import AffinePolicy, ScheduledGainFilter

    res = lin_plan
    d = LinearDynamics(res.model)
    z0, w, v = _truth(res, 3)
    us, zhs, _, _ = _fly_controller(Controller.from_plan(res), d, z0, w, v)
    fl = Flight(d, ScheduledGainFilter(d, res.path.L), AffinePolicy(res.path.K, res.path.k))
    z, zh = z0[:, None].copy(), res.model.prior_mean[:, None].copy()
    for t in range(res.path.steps):
        z, zh, u = fl.step(z, zh, t, w[t][:, None], v[t][:, None])
        np.testing.assert_allclose(us[t], u[:, 0], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(zhs[t + 1], zh[:, 0], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("drop", [(), (3, 4, 5, 20)])
def test_linear_controller_equals_filterpy_kalman_filter(lin_plan, drop):
    """An independent implementation (filterpy's KalmanFilter, predict with the input, update
    unless dropped, u = K x + k) fed the same measurements gives the same inputs; after a dropout
    the controller runs the filter online, and its covariance is filterpy's; its NIS is
    filterpy's ``yᵀ S⁻¹ y``."""
    res = lin_plan
    m = res.model
    d = LinearDynamics(m)
    z0, w, v = _truth(res, 5)
    ctrl = Controller.from_plan(res, window=1)  # the monitor's NIS is then one measurement's
    us, zhs, ys, nis = _fly_controller(ctrl, d, z0, w, v, drop)
    kf = filterpy.KalmanFilter(dim_x=m.nz, dim_z=m.C.shape[0], dim_u=m.B.shape[1])
    kf.F, kf.B, kf.H = m.A, m.B, m.C
    kf.Q, kf.R = m.G @ m.W @ m.G.T, m.H @ m.V @ m.H.T
    kf.x, kf.P = res.model.prior_mean.copy(), res.root_cov.copy()
    K, k = res.path.K, res.path.k
    for t in range(res.path.steps):
        u = K[t] @ kf.x + k[t]
        np.testing.assert_allclose(us[t], u, rtol=1e-9, atol=1e-10)
        kf.predict(u=u)
        if ys[t] is not None:
            kf.update(ys[t])
            assert nis[t] == pytest.approx(float(kf.y @ np.linalg.solve(kf.S, kf.y)), rel=1e-8, abs=1e-10)
        np.testing.assert_allclose(zhs[t + 1], kf.x, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(ctrl.covariance, kf.P, rtol=1e-8, atol=1e-14)
    if not drop:  # on the plan's gains the covariance is the plan's
        np.testing.assert_array_equal(ctrl.covariance, res.path.filter_cov[-1])


def test_online_filter_reproduces_the_exported_gains(lin_plan):
    """With every measurement arriving, the filter run online (``gains="online"``, the path a
    dropout takes) and the plan's exported gains are the same filter: step by step the online
    covariances and gains are the plan's (computed apart: the compiled EKF step vs the planner)."""
    res = lin_plan
    ctrl = Controller.from_plan(res, gains="online")
    ctrl.step(None)
    for t in range(res.path.steps - 1):
        ctrl.step(res.model.C @ ctrl.planned_mean)
        np.testing.assert_allclose(ctrl.covariance, res.path.filter_cov[t + 1], rtol=1e-9, atol=1e-14)
        np.testing.assert_allclose(ctrl.gain, res.path.L[t], rtol=1e-8, atol=1e-12)


def test_first_measurement_goes_in_by_the_root_gain(lin_plan):
    """Step 0 with y₀: the estimate is the prior updated by y₀ (filterpy's update from the prior),
    whose covariance is the plan's root covariance (root = measured)."""
    res = lin_plan
    m = res.model
    kf = filterpy.KalmanFilter(dim_x=m.nz, dim_z=m.C.shape[0])
    kf.H, kf.R = m.C, m.H @ m.V @ m.H.T
    kf.x, kf.P = m.prior_mean.copy(), m.prior_cov.copy()
    y0 = m.C @ m.prior_mean + np.array([0.01, -0.02])
    kf.update(y0)
    np.testing.assert_allclose(kf.P, res.root_cov, rtol=1e-9, atol=1e-14)
    ctrl = Controller.from_plan(res)
    u0 = ctrl.step(y0)
    np.testing.assert_allclose(ctrl.estimate, kf.x, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(u0, res.path.K[0] @ kf.x + res.path.k[0], rtol=1e-10, atol=1e-10)
    assert ctrl.monitor.nis == pytest.approx(float(kf.y @ np.linalg.solve(kf.S, kf.y)), rel=1e-9)
    # A plan whose root holds no first measurement (root = prior or stationary: no root gain)
    # ignores y₀.
    c2 = Controller(m, res.path, root_mean=m.prior_mean, root_cov=res.root_cov,
                    root_gain=np.zeros_like(res.root_gain), dt=0.1)
    c2.step(y0)
    np.testing.assert_array_equal(c2.estimate, m.prior_mean)
    assert c2.monitor.nis_dof == 0


def test_zero_noise_follows_the_planned_mean(lin_plan):
    res = lin_plan
    d = LinearDynamics(res.model)
    N = res.path.steps
    _, zhs, _, nis = _fly_controller(Controller.from_plan(res), d, res.model.prior_mean,
                                     np.zeros((N, d.q)), np.zeros((N, d.r)))
    np.testing.assert_allclose(zhs, res.path.mean, rtol=0, atol=1e-10)
    assert max(nis) < 1e-12


def test_result_file_and_plan_result_give_the_same_controller(lin_plan, tmp_path):
    from ofdr.results.files import write_result

    out = tmp_path / "run"
    write_result(lin_plan, out, figure=False)
    d = LinearDynamics(lin_plan.model)
    z0, w, v = _truth(lin_plan, 9)
    a = _fly_controller(Controller.from_plan(lin_plan), d, z0, w, v)[0]
    b = _fly_controller(Controller.from_plan(out), d, z0, w, v)[0]
    c = _fly_controller(Controller.from_plan(out / "result.json"), d, z0, w, v)[0]
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)
    # A tampered file is refused as validate refuses it.
    doc = json.loads((out / "result.json").read_text())
    doc["policy"]["k"][0][0] += 0.5
    (out / "result.json").write_text(json.dumps(doc))
    with pytest.raises(ofdr.ResultFileError):
        Controller.from_plan(out)


# ----------------------------------------------------------------------------- nonlinear robot
def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def test_unicycle_controller_equals_a_hand_written_ekf(uni_plan):
    """An independent EKF of the unicycle (its equations and Jacobians written here, innovations
    of the position sensor, u = sat(ū + K (x̂ − z̄)) with the heading difference wrapped) fed the
    same measurements gives the same inputs."""
    res = uni_plan
    m, p = res.model, res.path
    r = m.robot
    dt = r.dt
    d = NonlinearDynamics(m)
    z0, w, v = _truth(res, 2)
    us, zhs, ys, nis = _fly_controller(Controller.from_plan(res, window=1), d, z0, w, v, drop=(4,))
    Q, R = m.G @ m.W @ m.G.T, m.H @ m.V @ m.H.T
    x, P = res.model.prior_mean.copy(), res.root_cov.copy()
    H = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    for t in range(p.steps):
        dz = x - p.mean[t]
        dz[2] = _wrap(dz[2])
        u = np.clip(p.u_nominal[t] + p.K[t] @ dz, r.input_low, r.input_high)
        np.testing.assert_allclose(us[t], u, rtol=1e-9, atol=1e-10)
        F = np.array([[1, 0, -dt * u[0] * math.sin(x[2])], [0, 1, dt * u[0] * math.cos(x[2])], [0, 0, 1]])
        x = np.array([x[0] + dt * u[0] * math.cos(x[2]), x[1] + dt * u[0] * math.sin(x[2]), x[2] + dt * u[1]])
        P = F @ P @ F.T + Q
        if ys[t] is not None:
            Sg = H @ P @ H.T + R
            Kg = P @ H.T @ np.linalg.inv(Sg)
            nu = ys[t] - H @ x
            assert nis[t] == pytest.approx(float(nu @ np.linalg.solve(Sg, nu)), rel=1e-7)
            x = x + Kg @ nu
            IKH = np.eye(3) - Kg @ H
            P = IKH @ P @ IKH.T + Kg @ R @ Kg.T
        np.testing.assert_allclose(zhs[t + 1], x, rtol=1e-9, atol=1e-10)


@pytest.mark.parametrize("estimator", ["ekf", "ukf"])
def test_nonlinear_controller_is_the_monte_carlo_filter(uni_plan, estimator):
    """The controller and validate's flight pieces (OnlineNonlinearFilter, SaturatedPolicy) fed the
    same noise give the same inputs, dropouts included."""
    res = uni_plan
    m, p = res.model, res.path
    d = NonlinearDynamics(m)
    z0, w, v = _truth(res, 7)
    ctrl = Controller(m, p, root_mean=res.model.prior_mean, root_cov=res.root_cov,
                      root_gain=np.zeros_like(res.root_gain), dt=m.robot.dt, estimator=estimator)
    us, zhs, _, _ = _fly_controller(ctrl, d, z0, w, v, drop=(2, 3))
    fl = Flight(d, OnlineNonlinearFilter(d, res.root_cov, estimator == "ukf"),
                SaturatedPolicy(p.K, p.u_nominal, p.mean, d))
    z, zh = z0[:, None].copy(), res.model.prior_mean[:, None].copy()
    for t in range(p.steps):
        z, zh, u = fl.step(z, zh, t, w[t][:, None], None if t + 1 in (2, 3) else v[t][:, None])
        np.testing.assert_allclose(us[t], u[:, 0], rtol=1e-11, atol=1e-12)
        np.testing.assert_allclose(zhs[t + 1], zh[:, 0], rtol=1e-11, atol=1e-12)


def test_saturation_as_planned(uni_plan):
    """An estimate far from the plan asks for more than the robot has: the input is clipped."""
    res = uni_plan
    r = res.model.robot
    ctrl = Controller.from_plan(res)
    ctrl.reset(estimate=res.model.prior_mean + np.array([3.0, -3.0, 2.0]))
    u = ctrl.step(None)
    assert np.all(u <= r.input_high + 1e-15) and np.all(u >= r.input_low - 1e-15)
    assert np.any(np.isclose(np.abs(u), r.input_high))
    assert ctrl.off_plan and ctrl.monitor.reason == "estimate"


# ----------------------------------------------------------------------------- the monitor
def ctrl_nz(res) -> int:
    return int(res.model.nz)


def _consistent_flights(res, ctrl: Controller, seeds: range) -> list:
    """Monitor readings after every measurement of Gaussian flights of the planning model."""
    d = LinearDynamics(res.model)
    out = []
    for seed in seeds:
        z0, w, v = _truth(res, seed)
        z = z0[:, None].copy()
        ctrl.reset()
        u = ctrl.step(None)
        for t in range(ctrl.steps - 1):
            z = d.true_step(z, u[:, None], w[t][:, None])
            u = ctrl.step(d.measure(z, v[t][:, None])[:, 0])
            out.append(ctrl.monitor)
    return out


def test_monitor_statistics_have_their_laws_on_a_consistent_flight(lin_plan):
    """Gaussian flights of the planning model: one measurement's NIS is χ²(p) (mean p, the
    false-alarm rate at its quantile), a window of five sums to mean 5p, and the estimate's
    distance from the planned belief stays under its χ²(nz) bound."""
    res = lin_plan
    one = _consistent_flights(res, Controller.from_plan(res, window=1, false_alarm=0.02), range(100, 130))
    nis = np.array([r.nis for r in one])
    p = one[0].nis_dof
    assert p == 2 and nis.mean() == pytest.approx(p, rel=0.1)
    assert abs(np.mean([r.nis > r.nis_threshold for r in one]) - 0.02) < 0.012
    assert np.mean([r.distance2 for r in one]) <= ctrl_nz(res)  # mean ≤ nz, as its law says
    five = _consistent_flights(res, Controller.from_plan(res, window=5), range(200, 215))
    full = np.array([r.nis for r in five if r.nis_dof == 10])
    assert full.mean() == pytest.approx(10, rel=0.15)
    assert np.mean([r.off_plan for r in five]) < 0.01


def test_monitor_fires_on_a_sensor_bias_and_names_it(lin_plan):
    res = lin_plan
    d = LinearDynamics(res.model)
    ctrl = Controller.from_plan(res)
    z = res.model.prior_mean[:, None].copy()
    u = ctrl.step(None)
    sd = math.sqrt(res.model.V[0, 0])
    fired_at = None
    for t in range(min(15, ctrl.steps - 1)):
        z = d.true_step(z, u[:, None], np.zeros((d.q, 1)))
        y = d.measure(z, np.zeros((d.r, 1)))[:, 0] + (8 * sd if t >= 5 else 0.0)
        u = ctrl.step(y)
        if t < 5:
            assert not ctrl.off_plan
        elif ctrl.off_plan and fired_at is None:
            fired_at = t
    assert fired_at is not None and fired_at <= 6
    assert "innovations" in ctrl.monitor.reason
    ctrl.reset()
    assert not ctrl.off_plan and ctrl.monitor.nis_dof == 0


# ----------------------------------------------------------------------------- the loop's rules
def test_time_checks_and_done(lin_plan):
    ctrl = Controller.from_plan(lin_plan)
    dt = ctrl.dt
    ctrl.step(None, t=0.0)
    ctrl.step(np.zeros(2), t=dt * 1.2)  # jitter within half a step
    with pytest.raises(ControllerError, match=r"^t: .* not the next step's time \(step 2"):
        ctrl.step(np.zeros(2), t=5 * dt)
    ctrl.reset()
    for _ in range(ctrl.steps):
        ctrl.step(None)
    assert ctrl.done and ctrl.plan_step == ctrl.steps == ctrl.elapsed
    ctrl.observe(np.zeros(2))  # the last measurement may still go in
    with pytest.raises(ControllerError, match="all been given"):
        ctrl.act()


@pytest.mark.parametrize("y, match", [
    (np.zeros(3), r"^y: the plan's sensors give 2 values, got shape \(3,\)"),
    (np.array([0.0, np.nan]), r"^y: contains NaN or inf; pass None"),
    ("abc", r"^y: must be an array of 2 real numbers \(the plan's sensors\), got 'abc'"),
    (np.zeros((2, 2)), r"^y: .*got shape \(2, 2\)"),
    (np.array([True, False]), r"^y: must be an array of 2 real numbers .* got dtype bool"),
    (["1", "2"], r"^y: must be an array of 2 real numbers .* got dtype <U1"),
    (np.array([1 + 1j, 0]), r"^y: must be an array of 2 real numbers .* got dtype complex128"),
])
def test_bad_measurements_are_refused_in_one_line(lin_plan, y, match):
    ctrl = Controller.from_plan(lin_plan)
    ctrl.step(None)
    with pytest.raises(ControllerError, match=match) as e:
        ctrl.step(y)
    assert "\n" not in str(e.value)
    ctrl.step(np.zeros((2, 1)))  # a column is taken; the controller is still usable


def test_misuse_is_refused(lin_plan):
    ctrl = Controller.from_plan(lin_plan)
    with pytest.raises(ControllerError, match="^act: observe the measurement at step 0"):
        ctrl.act()
    ctrl.observe(None)
    with pytest.raises(ControllerError, match="observed already"):
        ctrl.observe(None)
    ctrl.act()
    with pytest.raises(ControllerError, match="^follow: observe the measurement at step 1"):
        ctrl.follow(lin_plan.path)
    with pytest.raises(ControllerError, match=r"^estimate: .* give 4 values"):
        ctrl.reset(estimate=np.zeros(3))
    for kw, match in [({"window": 0}, "^window"), ({"false_alarm": 0.7}, "^false_alarm"),
                      ({"false_alarm": 0.0}, "^false_alarm")]:
        with pytest.raises(ControllerError, match=match):
            Controller.from_plan(lin_plan, **kw)


def test_a_plan_without_a_path_has_no_controller(one_obstacle):
    res = ofdr.plan(one_obstacle, iterations=2, seed=0)
    assert res.path is None
    with pytest.raises(ControllerError, match="reached no goal"):
        Controller.from_plan(res)


def test_follow_a_replan_from_the_current_belief(lin_plan):
    """follow() adopts a new plan now: the next input is the new plan's step 0 at the current
    estimate, the monitor measures against the new plan."""
    res = lin_plan
    ctrl = Controller.from_plan(res)
    ctrl.step(None)
    for _ in range(4):
        ctrl.step(res.model.C @ ctrl.planned_mean)
    ctrl.observe(res.model.C @ ctrl.planned_mean)
    zh = ctrl.estimate
    np.testing.assert_array_equal(ctrl.planned_covariance, res.path.cov[5])
    ctrl.follow(res.path)  # the same plan again, from here
    assert ctrl.plan_step == 0
    np.testing.assert_array_equal(ctrl.planned_covariance, res.path.cov[0])
    u = ctrl.act()
    np.testing.assert_allclose(u, res.path.K[0] @ zh + res.path.k[0], rtol=1e-12, atol=1e-12)


def test_run_flies_the_controller(lin_plan):
    """An ``ofdr run`` episode is the controller against the truth: the same noise flown through
    a Controller by hand (no replans, a dropout window) gives the episode's estimates and gains."""
    from ofdr.run.episode import RunContext
    from ofdr.run.settings import RunSettings

    res = lin_plan
    st = RunSettings(episodes=1, noise="gaussian", seed=3, replan="never", dropout=(0.5, 0.8))
    ctx = RunContext(res.scenario, res.options, res, st)
    tr = ctx.fly(0, keep_trace=True).trace
    eta0, w, v = ctx.noise(np.random.default_rng(np.random.SeedSequence(3, spawn_key=(0, 0))))
    d = LinearDynamics(res.model)
    ctrl = Controller(res.model, res.path, root_mean=res.model.prior_mean, root_cov=res.root_cov,
                      root_gain=np.zeros_like(res.root_gain), dt=res.scenario.robot.dt)
    drop = {t + 1 for t in range(res.path.steps) if not ctx.measured(t)}
    assert drop
    _, zhs, _, _ = _fly_controller(ctrl, d, res.model.prior_mean + ctx.F0 @ eta0, w, v, drop)
    np.testing.assert_array_equal(tr.zh, zhs)
    assert np.all(tr.gains[~tr.measured] == 0)


def test_replan_from_the_current_belief_and_fly_it(lin_plan, tmp_path):
    """replan() plans from the estimate and covariance (the plan's scenario and options, read
    back from its result.json) and flies the new plan from its step 0."""
    from ofdr.results.files import write_result

    write_result(lin_plan, tmp_path, figure=False)
    ctrl = Controller.from_plan(tmp_path)
    ctrl.step(None)
    for _ in range(6):
        ctrl.step(lin_plan.model.C @ ctrl.planned_mean + 0.01)
    with pytest.raises(ControllerError, match="^replan: observe the measurement at step 7"):
        ctrl.replan(iterations=300)
    ctrl.observe(lin_plan.model.C @ ctrl.planned_mean + 0.01)
    zh, S = ctrl.estimate, ctrl.covariance
    rp = ctrl.replan(iterations=600, seed=2)
    assert rp.found and rp.step == 7
    assert ctrl.plan_step == 0 and ctrl.elapsed == 7 and ctrl.steps == rp.path.steps
    np.testing.assert_allclose(rp.path.mean[0], zh, rtol=0, atol=1e-12)
    np.testing.assert_allclose(rp.path.filter_cov[0], S, rtol=0, atol=1e-12)
    u = ctrl.act()
    np.testing.assert_allclose(u, rp.path.K[0] @ zh + rp.path.k[0], rtol=1e-12, atol=1e-12)
    built = Controller(lin_plan.model, lin_plan.path, root_mean=lin_plan.model.prior_mean,
                       root_cov=lin_plan.root_cov, root_gain=lin_plan.root_gain, dt=0.1)
    built.observe(None)
    with pytest.raises(ControllerError, match="from its pieces"):
        built.replan()


def test_the_loop_in_the_docs_runs(capsys):
    """docs/flying.md's loop, as written, flies the paper's plan to its end."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "flying.md").read_text()
    code = text.split("```python\n", 1)[1].split("```", 1)[0]
    assert code.count("\n") <= 30
    scope: dict = {}
    exec(compile(code, "docs/flying.md", "exec"), scope)
    assert scope["ctrl"].done and not scope["ctrl"].off_plan  # seeded: a consistent flight to the end
    assert "estimate at the end" in capsys.readouterr().out



# ----------------------------------------------------------------------------- review round
def test_a_first_measurement_far_from_the_plans_start_is_reported_and_replanned(lin_plan):
    """The plan's root belief holds a first measurement at the prior mean; a robot that starts
    elsewhere (its truth drawn from the wide prior) sees it at step 0: the estimate moves by the
    root gain and the monitor says the plan does not cover it ("estimate"); a replan from that
    belief is on plan."""
    res = lin_plan
    m = res.model
    z0 = m.prior_mean + np.array([0.25, -0.2, 0.0, 0.0])  # ~1 σ of the prior 0.1 I
    y0 = m.C @ z0
    ctrl = Controller.from_plan(res)
    ctrl.observe(y0)
    assert ctrl.off_plan and ctrl.monitor.reason == "estimate"
    rp = ctrl.replan(iterations=800, seed=1)
    assert rp.found and not ctrl.off_plan
    np.testing.assert_allclose(rp.path.mean[0], ctrl.estimate, atol=1e-12)


def test_time_counts_from_the_start_across_replans(lin_plan):
    ctrl = Controller.from_plan(lin_plan)
    dt = ctrl.dt
    ctrl.step(None, t=0.0)
    for k in range(1, 5):
        ctrl.step(lin_plan.model.C @ ctrl.planned_mean, t=k * dt)
    ctrl.observe(lin_plan.model.C @ ctrl.planned_mean, t=5 * dt)
    ctrl.follow(lin_plan.path)
    ctrl.act()
    assert ctrl.plan_step == 1 and ctrl.elapsed == 6
    ctrl.step(lin_plan.model.C @ ctrl.planned_mean, t=6 * dt)  # not 1 dt: seconds since the start
    with pytest.raises(ControllerError, match=r"step 7 at 0.7 s"):
        ctrl.step(None, t=dt)
    for bad in ("0.7", True, np.array([0.7])):
        with pytest.raises(ControllerError, match="^t: must be a time in seconds"):
            ctrl.step(None, t=bad)


def test_reset_after_a_replan_flies_the_first_plan_again(lin_plan):
    res = lin_plan
    ctrl = Controller.from_plan(res)
    ctrl.step(None)
    ctrl.observe(res.model.C @ ctrl.planned_mean + 0.02)
    assert ctrl.replan(iterations=600, seed=3).found
    ctrl.reset()
    np.testing.assert_array_equal(ctrl.planned_mean, res.path.mean[0])
    np.testing.assert_array_equal(ctrl.estimate, res.model.prior_mean)
    assert ctrl.steps == res.path.steps and ctrl.elapsed == 0
    u = ctrl.step(None)
    np.testing.assert_allclose(u, res.path.K[0] @ res.model.prior_mean + res.path.k[0], atol=1e-12)


def test_a_replan_after_a_dropout_flies_its_exported_gains(lin_plan):
    """A dropout takes the filter online; a replan from that belief (its root covariance the
    filter's) flies the new plan's own exported gains again."""
    res = lin_plan
    ctrl = Controller.from_plan(res)
    ctrl.step(None)
    ctrl.step(res.model.C @ ctrl.planned_mean)
    ctrl.observe(None)  # a dropout
    rp = ctrl.replan(iterations=600, seed=4)
    assert rp.found
    ctrl.act()
    ctrl.step(res.model.C @ ctrl.planned_mean)
    np.testing.assert_array_equal(ctrl.gain, rp.path.L[0])  # the plan's own gain, not recomputed
    np.testing.assert_array_equal(ctrl.covariance, rp.path.filter_cov[1])


def test_a_wild_measurement_trips_the_monitor(lin_plan):
    """A measurement beyond any sensor's range makes the NIS infinite: the monitor fires (an
    infinity must not turn into NaN and silence the window)."""
    ctrl = Controller.from_plan(lin_plan)
    ctrl.step(None)
    with np.errstate(over="ignore"):  # numpy says so too, as a warning
        ctrl.step(np.array([1e155, 0.0]))
    assert ctrl.off_plan and "innovations" in ctrl.monitor.reason
    assert ctrl.monitor.nis == math.inf


def test_the_window_sums_the_last_measurements(lin_plan):
    res = lin_plan
    d = LinearDynamics(res.model)
    z0, w, v = _truth(res, 21)
    one, five = Controller.from_plan(res, window=1), Controller.from_plan(res, window=5)
    _, _, _, nis1 = _fly_controller(one, d, z0, w, v)
    _, _, _, nis5 = _fly_controller(five, d, z0, w, v)
    for t in range(4, len(nis1)):
        assert nis5[t] == pytest.approx(sum(nis1[t - 4:t + 1]), rel=1e-12)


def test_the_heading_difference_is_wrapped(uni_plan):
    res = uni_plan
    a, b = Controller.from_plan(res), Controller.from_plan(res)
    b.reset(estimate=res.model.prior_mean + np.array([0.0, 0.0, 2 * math.pi]))
    np.testing.assert_allclose(a.step(None), b.step(None), atol=1e-12)
    assert a.monitor.distance2 == pytest.approx(b.monitor.distance2, abs=1e-9)


def test_bad_construction_is_refused_in_one_line(lin_plan):
    res = lin_plan
    kw = dict(root_mean=res.model.prior_mean, root_cov=res.root_cov, root_gain=res.root_gain, dt=0.1)
    for change, match in [({"dt": 0.0}, "^dt: must be a time step"), ({"dt": "0.1"}, "^dt: must be"),
                          ({"root_mean": np.zeros(3)}, r"^root_mean: must be a finite array of shape \(4,\)"),
                          ({"root_cov": np.eye(3)}, "^root_cov: must be"), ({"gains": "fast"}, "^gains:"),
                          ({"window": 10**6}, "^window:"), ({"false_alarm": True}, "^false_alarm:")]:
        with pytest.raises(ControllerError, match=match) as e:
            Controller(res.model, res.path, **{**kw, **change})
        assert "\n" not in str(e.value)
    Controller(res.model, res.path, **kw, false_alarm=np.float32(0.01), window=np.int64(3))
    for source in (123, {}, res.path):
        with pytest.raises(ControllerError, match="^plan: expected"):
            Controller.from_plan(source)
    ctrl = Controller.from_plan(res)
    ctrl.observe(None)
    with pytest.raises(ControllerError, match="^follow: expected a plan's path"):
        ctrl.follow(123)
    ctrl.follow(res)  # a PlanResult: its path
    assert ctrl.plan_step == 0
