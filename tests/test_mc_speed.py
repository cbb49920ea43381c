"""The fast paths of ``ofdr validate``'s nonlinear flights (issue 20 item 4): the EKF's rollouts in
lanes (``ofdr.montecarlo.lanes``) against a straightforward numpy Joseph-form EKF and against the
robots' own kernels; the lanes' flights equal to the bit to one rollout at a time and to the
flight pieces, whatever the number of rollouts (lanes past the last one) and the split over
threads; ``validate`` with the noise drawn ahead in a thread reproduces its seed's figures and
those of the flight pieces (no thread, no compiled flight)."""

from __future__ import annotations

import json

import numpy as np
import pytest

import ofdr
from ofdr.problem.model import StateModel
from ofdr.problem.robots.sensors import wrap_angle
from ofdr.risk._jit import HAVE_NUMBA

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="the compiled rollouts need numba")


def _kernel(name: str):
    from ofdr.montecarlo.flight import NonlinearDynamics

    model = StateModel.from_scenario(ofdr.scenarios.get(name))
    return model, NonlinearDynamics(model).kernel


def _random_beliefs(model, km, rng, B):
    """Random estimates near the prior, random SPD covariances, inputs within limits and
    measurements near the predicted ones, for ``B`` lanes."""
    nz = model.nz
    robot = model.robot
    zh = model.prior_mean[None] + rng.normal(scale=0.3, size=(B, nz))
    if nz > 3:
        zh[:, 3] = rng.uniform(0.1, 0.6, B)  # the car's speed
    S = np.empty((nz, nz, B))
    for b in range(B):
        Q = rng.normal(size=(nz, nz))
        S[:, :, b] = 1e-2 * (Q @ Q.T) + 1e-3 * np.eye(nz)
    u = rng.uniform(0.2, 0.8, (B, model.B.shape[1])) * np.minimum(robot.input_high, 1.0)
    y = np.stack([robot.h(robot.f(zh[b], u[b])) for b in range(B)])
    y += rng.normal(scale=0.05, size=y.shape)
    return zh, S, u, y


def _numpy_ekf(robot, GWG, HVH, ang_y, zh, S, u, y):
    """The EKF step written out in numpy: Jacobians at the estimate, Joseph form, innovations
    wrapped where they are angles."""
    F = robot.jacobians(zh, u)[0]
    xp = robot.f(zh, u)
    Sp = F @ S @ F.T + GWG
    Sp = 0.5 * (Sp + Sp.T)
    H = robot.measure_jacobian(xp)
    Sig = H @ Sp @ H.T + HVH
    L = np.linalg.solve(Sig, H @ Sp).T
    IKH = np.eye(len(zh)) - L @ H
    Snew = IKH @ Sp @ IKH.T + L @ HVH @ L.T
    nu = y - robot.h(xp)
    nu = np.where(ang_y, [wrap_angle(d) for d in nu], nu)
    return xp + L @ nu, 0.5 * (Snew + Snew.T), L


@pytest.mark.parametrize("name", ["car", "unicycle", "diffdrive"])
def test_the_lanes_ekf_step_is_the_joseph_form_ekf(name):
    from ofdr.montecarlo import lanes

    model, km = _kernel(name)
    rng = np.random.default_rng(4)
    B = lanes.LANES
    zh, S, u, y = _random_beliefs(model, km, rng, B)
    refs = [_numpy_ekf(model.robot, km.GWG, km.HVH, km.ang_y, zh[b], S[:, :, b], u[b], y[b])
            for b in range(B)]
    zh_ref, S_ref, L_ref = zip(*refs, strict=True)
    L = lanes.ekf_lanes_step(km.code, km.fp, km.ip, km.A, km.B, km.landmarks, km.GWG, km.HVH, km.ang_y, zh, S,
                             u, y)
    for b in range(B):
        np.testing.assert_allclose(zh[b], zh_ref[b], rtol=1e-11, atol=1e-13)
        np.testing.assert_allclose(S[:, :, b], S_ref[b], rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(L[:, :, b], L_ref[b], rtol=1e-9, atol=1e-13)
        assert np.array_equal(S[:, :, b], S[:, :, b].T)


def test_a_lane_whose_innovation_covariance_is_not_positive_definite_takes_the_unsolved_gain():
    """As ``ekf_step_into``: ``Σ`` not positive definite, the gain is ``(C̃ S⁻)ᵀ`` unsolved."""
    from ofdr.montecarlo import lanes

    model, km = _kernel("car")
    zh, S, u, y = _random_beliefs(model, km, np.random.default_rng(5), lanes.LANES)
    HVH = km.HVH.copy()
    HVH[0, 0] = -1e6  # Σ's first pivot negative in every lane
    L = lanes.ekf_lanes_step(km.code, km.fp, km.ip, km.A, km.B, km.landmarks, km.GWG, HVH, km.ang_y,
                             zh.copy(), S.copy(), u, y)
    for b in range(lanes.LANES):
        F = model.robot.jacobians(zh[b], u[b])[0]
        Sp = F @ S[:, :, b] @ F.T + km.GWG
        Sp = 0.5 * (Sp + Sp.T)
        H = model.robot.measure_jacobian(model.robot.f(zh[b], u[b]))
        np.testing.assert_allclose(L[:, :, b], (H @ Sp).T, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("name", ["car", "unicycle", "diffdrive"])
def test_the_fused_kernels_are_the_robots_kernels_to_the_bit(name):
    from ofdr.montecarlo import lanes

    model, km = _kernel(name)
    robot = model.robot
    rng = np.random.default_rng(6)
    nz, m = model.nz, model.B.shape[1]
    for _ in range(50):
        x = rng.normal(size=nz)
        u = rng.uniform(-1.0, 1.0, m) * np.minimum(robot.input_high, 1.0)
        out, Ax, Bu = np.empty(nz), np.empty((nz, nz)), np.empty((nz, m))
        lanes.step_jacobian(km.code, km.fp, km.A, km.B, x, u, out, Ax, Bu)
        assert np.array_equal(out, robot.f(x, u))
        assert np.array_equal(Ax, robot.jacobians(x, u)[0])
        y, J = np.empty(robot.p), np.zeros((robot.p, nz))
        lanes.measure_jacobian(km.ip, km.landmarks, x, y, J)
        assert np.array_equal(y, robot.h(x))
        assert np.array_equal(J, robot.measure_jacobian(x))


@pytest.mark.parametrize("name", ["car", "unicycle"])
def test_lanes_fly_the_same_flights_whatever_the_rollouts_and_threads(name):
    """37 rollouts: four full groups of 8 lanes and one with three lanes past the last rollout."""
    import sys
    from pathlib import Path

    from ofdr.montecarlo import rollouts

    sys.path.insert(0, str(Path(__file__).parent))
    from test_rollouts import _case

    d, args, (Zs_ref, Zhs_ref) = _case(name, False, False, R=37, N=30, seed=2)
    flights = [rollouts.fly(d.kernel, *args, n_threads=t, in_lanes=k) for t in (1, 2) for k in (True, False)]
    for Zs, Zhs in flights:
        np.testing.assert_array_equal(Zs, Zs_ref)
        np.testing.assert_array_equal(Zhs, Zhs_ref)
    alone = (a[..., :1] if i in (4, 7, 8) else a for i, a in enumerate(args))  # Z0, W, V of rollout 0
    one = rollouts.fly(d.kernel, *alone, n_threads=1)
    np.testing.assert_array_equal(one[0][..., 0], Zs_ref[..., 0])  # a rollout flown alone: the same


@pytest.fixture(scope="module")
def unicycle_plan():
    from ofdr.results.schema import load_plan

    return load_plan(ofdr.plan("unicycle", iterations=300, seed=1))


def test_validate_with_the_noise_drawn_ahead_reproduces_the_flight_pieces(unicycle_plan):
    """Several chunks per family (the draw ahead in use), two families: the compiled flight with the
    noise drawn in a thread gives the figures of the flight pieces (no thread) to the bit, and
    the same seed the same figures again."""
    from ofdr.montecarlo.noise import parse_families
    from ofdr.montecarlo.validate import ClosedLoop, validate

    fams = parse_families("gaussian,student-t")
    kw = dict(samples=900, seed=3, keep=0, chunk_floats=1, quiet=True)  # chunks of 256 rollouts
    fast = validate(unicycle_plan, fams, **kw)
    again = validate(unicycle_plan, fams, **kw)
    try:
        ClosedLoop.use_compiled_flight = False
        ref = validate(unicycle_plan, fams, **kw)
    finally:
        ClosedLoop.use_compiled_flight = True
    assert fast.families.keys() == ref.families.keys() == again.families.keys()
    for label in ref.families:
        a, b, c = (json.dumps(r.families[label].to_dict(), sort_keys=True) for r in (fast, ref, again))
        assert a == b == c, label


def test_an_interrupted_validate_keeps_its_chunks_with_the_draw_ahead(unicycle_plan):
    from ofdr.montecarlo.noise import parse_families
    from ofdr.montecarlo.validate import validate

    calls = []

    def stop_after_two(label, done, total):
        calls.append(done)
        return len(calls) == 2

    rep = validate(unicycle_plan, parse_families("laplace"), samples=2000, seed=1, keep=0,
                   chunk_floats=1, quiet=True, progress=stop_after_two)
    assert rep.interrupted
    assert rep.families["laplace"].samples == calls[1] < 2000
