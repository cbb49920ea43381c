"""The MuJoCo bridge (``examples/mujoco``): a plan's controller flying a simulated diff-drive.

Two small plans that reach the goal (unicycle: 400 iterations, seed 1, 48 steps; paper: 900
iterations, seed 0, 125 steps) are flown for a few episodes each. What is checked can fail: the
world matches the plan's map, episodes are reproducible, a noise-free flight follows the planned
mean, the wheels get exactly the controller's inputs, the risk event is the plain point-in-polygon
test, and a robot with the wrong wheels is caught by the controller's monitor.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

import ofdr  # noqa: E402
from ofdr.controller import Controller  # noqa: E402

EXAMPLES = Path(__file__).resolve().parents[1] / "examples" / "mujoco"


def _load(name: str):
    """Import ``examples/mujoco/<name>.py`` (a directory of scripts, not a package)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


dd = _load("diffdrive")


@pytest.fixture(scope="module")
def unicycle() -> Controller:
    res = ofdr.plan("unicycle", iterations=400, seed=1)
    assert res.goal_reached
    return Controller.from_plan(res)


@pytest.fixture(scope="module")
def paper() -> Controller:
    res = ofdr.plan("paper", iterations=900, seed=0)
    assert res.goal_reached
    return Controller.from_plan(res)


@pytest.fixture(scope="module")
def worlds(unicycle: Controller, paper: Controller) -> dict:
    return {"unicycle": dd.build_world(unicycle.plan), "paper": dd.build_world(paper.plan)}


def _ctrl(name: str, unicycle: Controller, paper: Controller) -> Controller:
    return unicycle if name == "unicycle" else paper


# ----------------------------------------------------------------------------- the world
@pytest.mark.parametrize("name", ["unicycle", "paper"])
def test_world_holds_the_plans_map(name: str, worlds: dict, unicycle: Controller, paper: Controller) -> None:
    """Every obstacle is a mesh whose footprint is exactly its polygon (bounding box and vertex
    set), visual only; the tracked site is where the robot kind puts it; the wheel speed limit
    is the plan's input limits."""
    plan = _ctrl(name, unicycle, paper).plan
    w = worlds[name]
    m, d = w.model, w.data
    mujoco.mj_forward(m, d)
    sm = plan.model
    for i, oname in enumerate(sm.obstacle_names):
        g = m.geom(f"obstacle:{oname}")
        assert g.type[0] == mujoco.mjtGeom.mjGEOM_MESH
        assert g.contype[0] == 0 and g.conaffinity[0] == 0
        mid = g.dataid[0]
        verts = m.mesh_vert[m.mesh_vertadr[mid]: m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
        world_v = verts @ d.geom_xmat[g.id].reshape(3, 3).T + d.geom_xpos[g.id]
        poly = sm.vertices[i, : sm.n_faces[i]]
        # The footprint: each polygon vertex is a mesh vertex (at both heights), nothing else; to a
        # micrometre, as MuJoCo keeps mesh vertices in single precision (the risk event is computed
        # on the plan's own polygons, not on these).
        footprint = {tuple(np.round(v, 6)) for v in world_v[:, :2]}
        assert footprint == {tuple(np.round(v, 6)) for v in poly}
    assert m.body("chassis").id == w.chassis
    site = m.site("track").pos
    assert site[0] == pytest.approx(0.0 if name == "unicycle" else w.hw.offset)
    lim = m.actuator_ctrlrange[0, 1]
    if name == "unicycle":
        r = sm.robot
        assert lim == pytest.approx((r.v_max + r.omega_max * w.hw.track / 2) / w.hw.wheel_radius)
    else:
        assert lim == w.hw.max_wheel_speed


def test_refuses_robots_it_cannot_fly() -> None:
    """A car, estimated obstacles: one-line BridgeError, before any MuJoCo."""
    from ofdr.problem.model import StateModel

    for sc, words in (("car", "bicycle"), ("paper-uncertain", "estimates obstacle")):
        model = StateModel.from_scenario(ofdr.scenarios.get(sc))
        with pytest.raises(dd.BridgeError, match=words) as err:
            dd.plan_kind(SimpleNamespace(model=model, dt=0.1))
        assert "\n" not in str(err.value)


# ----------------------------------------------------------------------------- reproducible
@pytest.mark.parametrize("name", ["unicycle", "paper"])
def test_same_seed_same_episode(name: str, worlds: dict, unicycle: Controller, paper: Controller) -> None:
    """Episode (seed, index) flown twice — with another episode in between, so nothing carries over
    from the last one — gives bit-identical truth, measurements and inputs; another index differs."""
    ctrl = _ctrl(name, unicycle, paper)
    w = worlds[name]
    a = dd.fly_episode(w, ctrl, 7, 2)
    other = dd.fly_episode(w, ctrl, 7, 3)
    b = dd.fly_episode(w, ctrl, 7, 2)
    for key in ("states", "measurements", "inputs", "applied", "estimates", "inside", "off_plan"):
        x, y = getattr(a, key), getattr(b, key)
        assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), key
    assert not np.array_equal(a.states, other.states)
    # The model twin draws the same noise: the same true start and the same measurement noise
    # (measurement minus true position), but its truth is the model's, not MuJoCo's.
    t = dd.fly_model_episode(ctrl.plan, ctrl, 7, 2)
    assert np.allclose(t.states[0], a.states[0], rtol=0, atol=1e-9)
    noise_a = a.measurements[1:, :2] - a.states[1:, :2]
    noise_t = t.measurements[1:, :2] - t.states[1:, :2]
    assert np.allclose(noise_a, noise_t, rtol=0, atol=1e-12)
    assert not np.allclose(t.states, a.states, rtol=0, atol=1e-3)


# ----------------------------------------------------------------------------- tracking
#: Noise-free tracking tolerances (m): the mean and largest distance of the true tracked point from
#: the planned mean. What is left is MuJoCo's mismatch alone: the servos' lag at each new input,
#: and on paper the wheels slipping at the hardest planned accelerations (up to 11 m/s², above the
#: tyres' grip, at the start of some edges: the largest errors, ~7 cm, measured).
TOLERANCE = {"unicycle": (0.012, 0.03), "paper": (0.012, 0.10)}


@pytest.mark.parametrize("name", ["unicycle", "paper"])
def test_noise_free_flight_tracks_the_plan(name: str, worlds: dict, unicycle: Controller,
                                           paper: Controller) -> None:
    ctrl = _ctrl(name, unicycle, paper)
    plan = ctrl.plan
    ep = dd.fly_episode(worlds[name], ctrl, 0, 0, noise=False)
    err = ep.tracking_error(plan)
    mean_tol, max_tol = TOLERANCE[name]
    assert err.mean() < mean_tol and err.max() < max_tol, (err.mean(), err.max())
    assert ep.goal_reached and not ep.inside.any()
    assert not ep.off_plan.any()  # the monitor does not cry wolf at MuJoCo's own small mismatch
    # The model twin without noise is the planned mean itself (the check of the check).
    twin = dd.fly_model_episode(plan, ctrl, 0, 0, noise=False)
    assert np.allclose(twin.states, plan.mean, atol=1e-9)


@pytest.mark.parametrize("name", ["unicycle", "paper"])
@pytest.mark.parametrize("disturbance", ["force", "input"])
def test_wheels_get_the_controllers_inputs(name: str, disturbance: str, worlds: dict,
                                           unicycle: Controller, paper: Controller) -> None:
    """With noise, the input decoded back from the wheel speed targets MuJoCo held (``(v, ω)``, or
    the slope of P's reference velocity) is what the controller returned, and feedback acted
    (the inputs are not the plan's nominal ones)."""
    ctrl = _ctrl(name, unicycle, paper)
    ep = dd.fly_episode(worlds[name], ctrl, 1, 0, disturbance=disturbance)
    assert ep.clipped == 0
    assert np.allclose(ep.applied, ep.inputs, rtol=0, atol=1e-9)
    assert np.abs(ep.inputs - dd.nominal_inputs(ctrl.plan)).max() > 1e-3


def test_unicycle_wheel_mapping(worlds: dict, unicycle: Controller) -> None:
    """``ω_L,R = (v ∓ ω b/2) / r`` with the bridge's r and b, clipped to the ctrlrange; and the
    robot then drives at v and turns at ω (within 3 %: MuJoCo's tyres creep a little)."""
    w = worlds["unicycle"]
    hw = w.hw
    dd._start(w, np.zeros(3))
    wl, wr, n = dd._wheel_targets(w, 0.3, 1.0)
    assert (wl, wr, n) == pytest.approx(((0.3 - 0.08) / 0.035, (0.3 + 0.08) / 0.035, 0))
    lim = w.ctrl_limit
    assert dd._wheel_targets(w, 10.0, 0.0) == (lim, lim, 2)
    w.data.ctrl[:] = [wl, wr]
    mujoco.mj_step(w.model, w.data, nstep=500)
    mujoco.mj_forward(w.model, w.data)
    vel = w.read("track_vel")[:2]
    assert np.linalg.norm(vel) == pytest.approx(0.3, rel=0.03)
    omega = w.data.qvel[w.free_dof + 5]
    assert omega == pytest.approx(1.0, rel=0.03)
    assert hw.track == 0.16


# ----------------------------------------------------------------------------- the risk event
def _crossing_inside(poly: np.ndarray, p: np.ndarray) -> bool:
    """Brute-force point in polygon: the crossing number of a ray to +x (even-odd rule)."""
    x, y = p
    inside = False
    n = len(poly)
    for k in range(n):
        (x1, y1), (x2, y2) = poly[k], poly[(k + 1) % n]
        if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
            inside = not inside
    return inside


def test_inside_check_is_point_in_polygon(worlds: dict, unicycle: Controller) -> None:
    """The episode's risk event (any obstacle contains the tracked point) agrees with a brute-force
    crossing-number test, on random points over the room and on the true positions of episodes
    that do enter obstacles (a robot with half-size wheels cuts into them)."""
    plan = unicycle.plan
    sm = plan.model
    polys = [sm.vertices[i, : sm.n_faces[i]] for i in range(sm.n_obstacles)]
    rng = np.random.default_rng(0)
    x0, x1, y0, y1 = plan.workspace.bounds
    pts = rng.uniform([x0, y0], [x1, y1], size=(3000, 2))
    wrong = dd.with_hardware(worlds["unicycle"], true_wheel_radius=0.0175)
    eps = [dd.fly_episode(wrong, unicycle, 0, i) for i in range(3)]
    pos = np.concatenate([e.positions for e in eps])
    hits = 0
    for p in np.concatenate([pts, pos]):
        brute = [_crossing_inside(poly, p) for poly in polys]
        ours = dd.inside_obstacles(plan, p)
        # Points within 1e-12 of an edge may go either way (the two tests round differently).
        d_edge = np.min(np.abs(np.einsum("ofk,k->of", sm.face_normals, p) - sm.face_offsets))
        if d_edge > 1e-12:
            assert list(ours) == brute, p
        hits += any(brute)
    assert hits > 100
    flagged = np.concatenate([e.inside for e in eps])
    brute_any = np.array([any(_crossing_inside(poly, p) for poly in polys) for p in pos])
    assert flagged.any() and np.array_equal(flagged, brute_any)
    first = eps[0].inside_obstacle[eps[0].inside]
    assert all(0 <= i < sm.n_obstacles for i in first)


# ----------------------------------------------------------------------------- a wrong model
def test_wrong_wheels_trip_the_monitor(worlds: dict, unicycle: Controller) -> None:
    """MuJoCo's wheels half the radius the bridge and the plan assume: the robot covers half the
    distance it is commanded. The controller's monitor says so (innovations far beyond their
    predicted covariance) within the first second and before the robot enters an obstacle; with
    the right wheels it stays quiet on the same seeds."""
    wrong = dd.with_hardware(worlds["unicycle"], true_wheel_radius=0.0175)
    for noise in (False, True):
        ep = dd.fly_episode(wrong, unicycle, 3, 0, noise=noise, keep_monitor=True)
        assert ep.off_plan.any()
        first = int(np.argmax(ep.off_plan))
        assert first <= 12, first
        assert "innovations" in ep.monitor[first].reason
        if ep.inside.any():
            assert first < int(np.argmax(ep.inside))
        good = dd.fly_episode(worlds["unicycle"], unicycle, 3, 0, noise=noise)
        assert not good.off_plan.any()


# ----------------------------------------------------------------------------- the command
def test_fly_command(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
                     tmp_path: Path, unicycle: Controller) -> None:
    """``fly.py`` plans, flies and prints the table; it flies a saved plan (``--plan DIR``); a
    missing plan and a missing MuJoCo are one-line errors with exit status 2."""
    import json

    fly = _load("fly")
    code = fly.main(["--scenario", "unicycle", "--iterations", "400", "--plan-seed", "1",
                     "--episodes", "2", "--no-twin"])
    out = capsys.readouterr().out
    assert code == 0
    assert "goal reached" in out and "alpha 0.05" in out and "episodes ever inside" in out
    assert "reproduce: python examples/mujoco/fly.py --scenario unicycle" in out
    (tmp_path / "result.json").write_text(json.dumps(unicycle.plan.doc))
    assert fly.main(["--plan", str(tmp_path), "--episodes", "1"]) == 0
    out = capsys.readouterr().out
    assert f"plan {tmp_path}" in out and "ofdr's model, same noise" in out
    assert fly.main(["--plan", str(tmp_path / "nothing"), "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fly.py: error: ") and err.count("\n") == 1
    monkeypatch.setitem(sys.modules, "mujoco", None)  # import mujoco now raises ImportError
    assert fly.main(["--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert err.strip() == "fly.py: error: MuJoCo is not installed: pip install 'ofdr[mujoco]'"
