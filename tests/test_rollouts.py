"""The compiled rollouts of nonlinear plans (``ofdr.montecarlo.rollouts``) against the flight
pieces of ``ofdr.montecarlo.flight`` (policy, truth, sensors and online filter one step at a time
for all rollouts): the same states and estimates at every step, to the bit, for the unicycle and
the car (landmarks), EKF and UKF, with and without an estimated obstacle in the state; the split
over threads changes nothing; ``validate`` reports the same figures either way."""

from __future__ import annotations

import numpy as np
import pytest

import ofdr
from ofdr.problem.geometry import ConvexPolygon
from ofdr.problem.model import StateModel
from ofdr.problem.scenario import Obstacle
from ofdr.risk._jit import HAVE_NUMBA

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="the compiled rollouts need numba")


def _scenario(name: str, estimated: bool) -> ofdr.Scenario:
    sc = ofdr.scenarios.get(name)
    if estimated:  # a cart measured relative to the robot: obstacle rows in Z and in y
        cart = Obstacle(ConvexPolygon.box(-0.2, 0.2, -0.2, 0.2), "cart", kind="estimated",
                        motion="random-walk", mean=np.array([1.0, 1.0]), cov=1e-2 * np.eye(2),
                        process_cov=1e-4 * np.eye(2), sensor="relative", sensor_cov=1e-3 * np.eye(2))
        sc = sc.replace(obstacles=(*sc.obstacles, cart))
    return sc


def _case(name: str, estimated: bool, ukf: bool, R: int = 40, N: int = 25, seed: int = 0):
    """A nominal of ``N`` steps (the robot's model under random inputs), a random gain, and the
    rollouts flown by the flight pieces."""
    from ofdr.montecarlo.flight import Flight, NonlinearDynamics, OnlineNonlinearFilter, SaturatedPolicy

    model = StateModel.from_scenario(_scenario(name, estimated))
    d = NonlinearDynamics(model)
    rng = np.random.default_rng(seed)
    nz, m = model.nz, model.B.shape[1]
    robot = model.robot
    ubar = rng.uniform(0.2, 0.8, (N, m)) * np.minimum(robot.input_high, 1.0)
    zbar = np.empty((N + 1, nz))
    zbar[0] = model.prior_mean
    for t in range(N):
        zbar[t + 1] = zbar[t]
        zbar[t + 1, : model.n_robot] = robot.f(zbar[t, : model.n_robot], ubar[t])
    K = rng.normal(scale=0.3, size=(N, m, nz))
    S0 = 0.5 * model.prior_cov
    q, r = model.G.shape[1], model.H.shape[1]
    Z0 = zbar[0][:, None] + np.linalg.cholesky(S0) @ rng.standard_normal((nz, R))
    w = rng.standard_normal((N, q, R))
    v = rng.standard_normal((N, r, R))
    flight = Flight(d, OnlineNonlinearFilter(d, S0, ukf), SaturatedPolicy(K, ubar, zbar, d))
    z, zh = Z0.copy(), np.repeat(zbar[0][:, None], R, axis=1)
    Zs, Zhs = [z.copy()], [zh.copy()]
    for t in range(N):
        z, zh, _ = flight.step(z, zh, t, w[t], v[t])
        Zs.append(z.copy())
        Zhs.append(zh.copy())
    W = np.stack([d.GFw @ w[t] for t in range(N)])
    V = np.stack([d.HFv @ v[t] for t in range(N)])
    return d, (ukf, zbar, ubar, K, Z0, zbar[0], S0, W, V), (np.stack(Zs), np.stack(Zhs))


@pytest.mark.parametrize("name,estimated,ukf", [
    ("unicycle", False, False), ("unicycle", False, True), ("car", False, False), ("car", False, True),
    ("unicycle", True, False), ("car", True, True), ("diffdrive", False, False),
])
def test_compiled_rollouts_equal_the_flight_pieces(name, estimated, ukf):
    from ofdr.montecarlo import rollouts

    d, args, (Zs_ref, Zhs_ref) = _case(name, estimated, ukf)
    Zs, Zhs = rollouts.fly(d.kernel, *args)
    assert np.all(np.isfinite(Zs_ref)) and np.abs(Zs_ref[-1] - Zs_ref[0]).max() > 0.1  # it moved
    np.testing.assert_array_equal(Zs, Zs_ref)
    np.testing.assert_array_equal(Zhs, Zhs_ref)


@pytest.mark.parametrize("name,estimated", [("car", False), ("unicycle", True)])
def test_the_split_over_threads_changes_nothing(name, estimated):
    """Both paths of the EKF's loop: the robot alone (a leaf function per rollout) and with an
    estimated obstacle in the state (the Z-space kernels)."""
    from ofdr.montecarlo import rollouts

    d, args, _ = _case(name, estimated, False, R=300)
    one = rollouts.fly(d.kernel, *args, n_threads=1)
    two = rollouts.fly(d.kernel, *args, n_threads=2)
    for a, b in zip(one, two, strict=True):
        np.testing.assert_array_equal(a, b)


def test_validate_reports_the_same_figures_with_the_compiled_rollouts():
    from ofdr.montecarlo.noise import parse_families
    from ofdr.montecarlo.validate import ClosedLoop
    from ofdr.results.schema import load_plan

    plan = load_plan(ofdr.plan("unicycle", iterations=300, seed=1))
    loop = ClosedLoop(plan)
    assert loop.compiled_flight
    eta = loop.draw(parse_families("laplace")[0], np.random.default_rng(3), 200, None)
    fast = loop.simulate(eta, keep=20, estimate=True)
    loop.use_compiled_flight = False
    assert not loop.compiled_flight
    ref = loop.simulate(eta, keep=20, estimate=True)
    assert fast.keys() == ref.keys()
    for key in ref:
        np.testing.assert_array_equal(fast[key], ref[key], err_msg=key)


def test_every_registered_model_is_a_code_the_compiled_loop_knows():
    """The kernels' raise-free dispatch (what ``fly_chunk`` inlines: a raise inside the loop would
    make numba run it serially) knows a code per registered model: one registered without its
    branch there must fail here."""
    from ofdr.problem.robots import LINEAR, MODELS, kernels

    assert {cls.code for cls in MODELS.values()} | {LINEAR} == set(kernels.CODES)


def test_an_unknown_robot_code_is_refused_before_the_loop():
    import dataclasses

    from ofdr.montecarlo import rollouts

    d, args, _ = _case("unicycle", False, False, R=4, N=3)
    with pytest.raises(ValueError, match="unknown robot code"):
        rollouts.fly(dataclasses.replace(d.kernel, code=99), *args)


@pytest.mark.parametrize("n_threads", [1, 2])
def test_the_ukf_raises_as_the_flight_kernels_raise(n_threads):
    """The UKF's factorisation of a covariance gone NaN raises (its fallback, numpy's Cholesky): the
    error must reach the caller, as the flight kernels flying the same rollouts step by step raise
    it (inside numba's threads it would end the thread's share of the loop silently); and a later
    call flies normally (numba's error state is not left set)."""
    from ofdr.montecarlo import rollouts

    d, args, ref_ok = _case("unicycle", False, True, R=40, N=10)
    ukf, zbar, ubar, K, Z0, zh0, S0, W, V = args
    bad = Z0.copy()
    bad[:, 25] = np.nan  # rollout 25's measurements, then its estimate and covariance, turn NaN
    R = Z0.shape[1]
    Z, Zh, S = np.ascontiguousarray(bad.T), np.repeat(zh0[None], R, axis=0), np.repeat(S0[None], R, axis=0)
    with pytest.raises(np.linalg.LinAlgError) as ref:
        for t in range(ubar.shape[0]):
            d.kernel.fly(ukf, zbar[t], ubar[t], K[t], Z, Zh, S, W[t].T, V[t].T)
    with pytest.raises(np.linalg.LinAlgError) as got:
        rollouts.fly(d.kernel, ukf, zbar, ubar, K, bad, zh0, S0, W, V, n_threads=n_threads)
    assert str(got.value) == str(ref.value)
    # The guard's replay of a rollout the compiled loop did not finish raises the same error.
    with pytest.raises(np.linalg.LinAlgError) as replay:
        rollouts._raise_as_the_pieces(d.kernel, ukf, zbar, ubar, K, bad, zh0, S0, W, V, 25)
    assert str(replay.value) == str(ref.value)
    with pytest.raises(RuntimeError, match="flight kernels fly it to the end"):
        rollouts._raise_as_the_pieces(d.kernel, ukf, zbar, ubar, K, Z0, zh0, S0, W, V, 25)
    Zs, Zhs = rollouts.fly(d.kernel, ukf, zbar, ubar, K, Z0, zh0, S0, W, V, n_threads=n_threads)
    np.testing.assert_array_equal(Zs, ref_ok[0])
    np.testing.assert_array_equal(Zhs, ref_ok[1])
