"""Robots as types: the interface, the registry, and the differential drive added through it."""

from __future__ import annotations

import ast
import dataclasses
import math
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest

import ofdr
from ofdr.errors import ScenarioError
from ofdr.problem import builtin
from ofdr.problem.files import dump_scenario_toml, scenario_from_dict
from ofdr.problem.robots import (
    MODELS,
    DiffDrive,
    NonlinearRobot,
    Robot,
    RobotModel,
    Unicycle,
    nonlinear_robot,
    register_model,
    robot_first_guess,
)

SRC = Path(ofdr.__file__).resolve().parent


def _toml_dict(name: str) -> dict[str, Any]:
    import tomllib

    return tomllib.loads(dump_scenario_toml(builtin.get(name)))


def _noise(n: int) -> dict[str, np.ndarray]:
    return {"G": np.eye(n), "W": 1e-4 * np.eye(n), "V": 1e-3 * np.eye(2)}


# ----------------------------------------------------------------------------- the interface
@pytest.mark.parametrize("name", ["paper", "unicycle", "diffdrive", "car"])
def test_every_robot_implements_the_interface(name):
    """Each member of :class:`Robot` answers for each robot type (none left to the base)."""
    sc = builtin.get(name)
    r = sc.robot
    assert isinstance(r, Robot)
    A, B, C = r.linearised(sc.start_mean)
    assert A.shape == (r.n, r.n) and B.shape == (r.n, r.m) and C.shape == (r.p, r.n)
    M = r.nearest_metric(sc.controller)
    assert M.shape == (r.n, r.n) and np.allclose(M, M.T) and np.min(np.linalg.eigvalsh(M)) >= -1e-12
    r.check_start(sc.root, sc.start_mean, sc.controller)
    assert r.observability_warning() is None
    tables = r.to_dict()
    assert set(tables) == {"robot", "sensor", "noise"}
    assert (r.nonlinear is None) == isinstance(r, RobotModel)


def test_no_module_outside_the_robots_package_tests_a_robot_class():
    """Robot kind is not an ``isinstance`` of a concrete robot class anywhere but in the robots
    package and the two type guards listed in docs/code-map.md."""
    robot_classes = {"RobotModel", "NonlinearRobot"} | {cls.__name__ for cls in MODELS.values()}
    allowed = {("belief/linear.py", "RobotModel")}  # LinearPropagator's guard (a clear error)
    found = []
    for path in SRC.rglob("*.py"):
        rel = path.relative_to(SRC).as_posix()
        if rel.startswith("problem/robots/"):
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "isinstance":
                names = {n.id for n in ast.walk(node.args[1]) if isinstance(n, ast.Name)}
                for name in names & robot_classes:
                    if (rel, name) not in allowed:
                        found.append(f"{rel}:{node.lineno} isinstance(..., {name})")
    assert not found, found


# ----------------------------------------------------------------------------- the models
@pytest.mark.parametrize("model", sorted(MODELS))
def test_each_models_jacobians_are_its_steps_derivatives(model):
    """Central differences of ``f`` against the compiled Jacobians, for every registered model."""
    cls = MODELS[model]
    n = len(cls.state_names)
    r = nonlinear_robot(model, **_noise(n))
    rng = np.random.default_rng(7)
    for _ in range(6):
        x = rng.normal(size=n)
        u = rng.uniform(-0.5, 0.5, size=r.m)
        Ax, Bu = r.jacobians(x, u)
        h = 1e-6
        for j in range(n):
            e = np.zeros(n)
            e[j] = h
            np.testing.assert_allclose(Ax[:, j], (r.f(x + e, u) - r.f(x - e, u)) / (2 * h), atol=1e-8)
        for j in range(r.m):
            e = np.zeros(r.m)
            e[j] = h
            np.testing.assert_allclose(Bu[:, j], (r.f(x, u + e) - r.f(x, u - e)) / (2 * h), atol=1e-8)


def test_a_differential_drive_moves_as_the_unicycle_of_its_wheel_speeds():
    """``v = r (ω_l + ω_r) / 2``, ``ω = r (ω_r − ω_l) / b``, then the unicycle's step."""
    dd = DiffDrive(wheel_radius=0.04, track=0.25, dt=0.1, **_noise(3))
    uni = Unicycle(dt=0.1, **_noise(3))
    rng = np.random.default_rng(1)
    for _ in range(10):
        x, (wl, wr) = rng.normal(size=3), rng.uniform(-10, 10, size=2)
        v, w = 0.04 * (wl + wr) / 2, 0.04 * (wr - wl) / 0.25
        np.testing.assert_allclose(dd.f(x, np.array([wl, wr])), uni.f(x, np.array([v, w])), atol=1e-14)
    # Turning in place: equal and opposite wheel speeds leave the position where it is.
    np.testing.assert_allclose(dd.f(np.zeros(3), np.array([-5.0, 5.0]))[:2], 0.0, atol=1e-15)
    assert dd.speed_limits == (math.inf, math.inf)
    assert DiffDrive(wheel_speed_max=10.0, wheel_radius=0.05, track=0.3, **_noise(3)).speed_limits == \
        pytest.approx((0.5, 2 * 0.05 * 10 / 0.3))


@pytest.mark.parametrize("model", sorted(MODELS))
def test_every_first_guess_respects_the_input_limits(model):
    cls = MODELS[model]
    limits = {"unicycle": {"v_max": 0.3, "omega_max": 0.5}, "bicycle": {"a_max": 0.4, "delta_max": 0.3},
              "diffdrive": {"wheel_speed_max": 4.0}}[model]
    r = nonlinear_robot(model, **_noise(len(cls.state_names)), **limits)
    rng = np.random.default_rng(5)
    u = np.empty(r.m)
    for _ in range(50):
        x = rng.normal(size=r.n)
        err, dist = rng.uniform(-math.pi, math.pi), rng.uniform(0.0, 5.0)
        robot_first_guess(r.code, r.fp, x, err, dist, 0.1 * rng.integers(1, 8), 8, r.input_low,
                          r.input_high, u)
        assert np.all(np.abs(u) <= r.input_high + 1e-12), (model, u)


def test_the_differential_drives_first_guess_keeps_its_curvature_when_it_saturates():
    r = DiffDrive(wheel_speed_max=4.0, **_noise(3))
    free = DiffDrive(**_noise(3))
    u, u_free = np.empty(2), np.empty(2)
    args = (np.zeros(3), 0.8, 3.0, 0.3, 6)
    robot_first_guess(r.code, r.fp, *args, r.input_low, r.input_high, u)
    robot_first_guess(free.code, free.fp, *args, free.input_low, free.input_high, u_free)
    assert np.max(np.abs(u_free)) > 4.0 and np.max(np.abs(u)) == pytest.approx(4.0)
    assert u[0] / u[1] == pytest.approx(u_free[0] / u_free[1])


# ----------------------------------------------------------------------------- checks and files
@pytest.mark.parametrize(("kwargs", "field"), [
    ({"wheel_radius": 0.0}, "robot.wheel_radius"),
    ({"wheel_radius": -0.1}, "robot.wheel_radius"),
    ({"track": math.nan}, "robot.track"),
    ({"wheel_speed_max": 0.0}, "robot.wheel_speed_max"),
    ({"wheel_speed_max": "fast"}, "robot.wheel_speed_max"),
    ({"v_max": 1.0}, "robot.v_max: not a parameter of a diffdrive"),
    ({"wheel": 1.0}, "robot.wheel: unknown parameter"),
])
def test_a_bad_differential_drive_is_refused_by_name(kwargs, field):
    with pytest.raises(ScenarioError, match=field.replace(".", r"\.")):
        nonlinear_robot("diffdrive", **_noise(3), **kwargs)


def test_a_model_name_nobody_registered_is_refused():
    with pytest.raises(ScenarioError, match=r"robot\.model: a nonlinear robot is one of unicycle, bicycle, "
                                            r"diffdrive, got 'tricycle'"):
        nonlinear_robot("tricycle", **_noise(3))
    d = _toml_dict("unicycle")
    d["robot"]["model"] = "tricycle"
    with pytest.raises(ScenarioError, match=r"robot\.model"):
        scenario_from_dict(d)
    with pytest.raises(ScenarioError, match="not a registered model"):
        NonlinearRobot(**_noise(3))


def test_a_linear_robot_refuses_a_models_parameter():
    d = _toml_dict("paper")
    d["robot"]["wheel_radius"] = 0.05
    with pytest.raises(ScenarioError,
                       match=r"robot\.wheel_radius: only for a nonlinear robot \(a diffdrive's\)"):
        scenario_from_dict(d)
    d = _toml_dict("paper")
    d["robot"]["wheelbsae"] = 0.05
    with pytest.raises(ScenarioError, match=r"robot\.wheelbsae: unknown key"):
        scenario_from_dict(d)


def test_the_differential_drive_scenario_reads_back_from_its_file():
    sc = builtin.get("diffdrive")
    back = scenario_from_dict(_toml_dict("diffdrive"))
    assert isinstance(back.robot, DiffDrive)
    for f in dataclasses.fields(DiffDrive):
        a, b = getattr(sc.robot, f.name), getattr(back.robot, f.name)
        assert np.array_equal(np.asarray(a), np.asarray(b)), f.name
    np.testing.assert_array_equal(back.controller.R, sc.controller.R)


def test_registering_a_model_checks_its_names_and_code():
    with pytest.raises(TypeError, match="must set code"):
        @register_model
        @dataclasses.dataclass(frozen=True, eq=False)
        class NoCode(NonlinearRobot):
            model: ClassVar[str] = "nocode"

    with pytest.raises(TypeError, match="is taken"):
        @register_model
        @dataclasses.dataclass(frozen=True, eq=False)
        class Twin(Unicycle):
            model: ClassVar[str] = "twin"
            code: ClassVar[int] = Unicycle.code
            state_names: ClassVar[tuple[str, ...]] = Unicycle.state_names
            input_names: ClassVar[tuple[str, ...]] = Unicycle.input_names
            parameters: ClassVar[tuple[str, ...]] = Unicycle.parameters
    assert "twin" not in MODELS and "nocode" not in MODELS


# ----------------------------------------------------------------------------- planned and flown
@pytest.fixture(scope="module")
def dd_plan():
    return ofdr.plan("diffdrive", iterations=900, seed=1)


def test_a_differential_drive_is_planned_within_its_wheel_limits(dd_plan):
    assert dd_plan.path is not None, "no path to the goal"
    r = dd_plan.scenario.robot
    assert isinstance(r, DiffDrive)
    u = dd_plan.path.u_nominal
    assert u is not None and u.shape[1] == 2
    assert np.all(np.abs(u) <= r.wheel_speed_max + 1e-9)
    assert float(np.max(dd_plan.path.risk)) <= dd_plan.options.alpha + 1e-12


def test_a_differential_drive_plan_keeps_its_promise_in_monte_carlo(dd_plan):
    """Flown on the nonlinear truth with the online EKF: the probability of being inside an
    obstacle at each step is not significantly above α (its 95 % interval's lower end)."""
    from ofdr.montecarlo.noise import parse_families
    from ofdr.montecarlo.validate import validate
    from ofdr.results.schema import load_plan

    plan = load_plan(dd_plan)
    rep = validate(plan, parse_families("gaussian,student-t:5"), samples=2000, seed=3)
    alpha = dd_plan.options.alpha
    for fam in rep.families.values():
        low, _ = fam.step_total_ci
        assert np.all(low <= alpha), (fam.family, float(np.max(low)))
