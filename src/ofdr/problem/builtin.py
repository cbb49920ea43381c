"""Built-in scenarios: the paper's experiment, the authors' published-code reading of it, moving
and uncertain obstacles, and nonlinear robots (unicycle, differential drive, car, the authors'
follow-up map)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import cast

import numpy as np

from ofdr.errors import ScenarioError
from ofdr.problem.checks import os_error_text
from ofdr.problem.geometry import ConvexPolygon
from ofdr.problem.robots import Bicycle, DiffDrive, Unicycle
from ofdr.problem.scenario import LQRWeights, Obstacle, RobotModel, Scenario

#: The paper's obstacles, ``(x_left, y_bottom, width, height)`` (docs/design.md §6).
PAPER_OBSTACLES = (
    (0.2, 1.2, 0.2, 0.5),
    (-0.9, 1.2, 0.25, 0.5),
    (0.2, 0.3, 0.2, 0.2),
    (-1.05, 0.2, 0.3, 0.4),
    (-0.6, 0.8, 0.6, 0.3),
)


def _decimal(x: object) -> np.ndarray:
    """Computed entries as the decimals they stand for (``0.1**2 / 2`` is 0.005000000000000001 in
    binary; the scenario means 0.005): 12 significant digits, so that ``ofdr scenarios --dump``
    writes what the scenario defines and the file reads back to the same numbers."""
    rounded = np.vectorize(lambda v: float(f"{v:.12g}"), otypes=[float])
    return cast(np.ndarray, rounded(np.asarray(x, dtype=float)))


def double_integrator(dt: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Planar double integrator, state ``[px, py, vx, vy]``, input 2-D force (unit mass).

    Returns
    -------
    A : numpy.ndarray, shape (4, 4)
    B : numpy.ndarray, shape (4, 2)
    """
    A = np.eye(4)
    A[0, 2] = A[1, 3] = dt
    B = _decimal([[dt**2 / 2, 0], [0, dt**2 / 2], [dt, 0], [0, dt]])
    return A, B


def _paper_robot() -> RobotModel:
    """The paper's double integrator, ``G = B``, ``W = 0.1 [[2, 1], [1, 2]]``, ``V = 1e-3 I``."""
    dt = 0.1
    A, B = double_integrator(dt)
    return RobotModel(
        A=A, B=B, G=B, C=np.hstack([np.eye(2), np.zeros((2, 2))]), H=np.eye(2),
        W=0.1 * np.array([[2.0, 1.0], [1.0, 2.0]]), V=1e-3 * np.eye(2), dt=dt,
    )


def paper() -> Scenario:
    """The experiment of Renganathan, Shames & Summers (IFAC 2020), read as docs/design.md §2/§6 says.

    ``G = B`` with the 2-D force disturbance ``W = 0.1 [[2, 1], [1, 2]]``, ``V = 1e-3 I``, prior
    ``0.1 I`` conditioned on the first position measurement, ``T = 5``,
    ``Q = QT = diag(40, 40, 2, 2)``, ``R = 0.02 I``.
    """
    robot = _paper_robot()
    Q = np.diag([40.0, 40.0, 2.0, 2.0])
    return Scenario(
        name="paper",
        description="The paper's double integrator in a 2.4 m x 2.2 m room with five obstacles",
        robot=robot,
        controller=LQRWeights(5, Q, 0.02 * np.eye(2), Q),
        start_mean=np.zeros(4),
        start_cov=0.1 * np.eye(4),
        workspace=ConvexPolygon.box(-1.2, 1.2, -0.1, 2.1, "workspace"),
        goal=ConvexPolygon.box(-1.2, -1.0, 0.8, 1.1, "goal"),
        obstacles=tuple(
            Obstacle(ConvexPolygon.rect(*r, name=f"O{i + 1}"), f"O{i + 1}")
            for i, r in enumerate(PAPER_OBSTACLES)
        ),
        root="measured",
    )


def paper_code() -> Scenario:
    """The paper's map with every reading the authors' published code makes.

    ``G = I`` with the paper's 4x4 ``Σw`` (velocity noise), the unconditioned prior as the root,
    ``QT = diag(100, 100, 2, 2)`` and risk ``α`` given to every obstacle (``per-obstacle``).
    """
    base = paper()
    r = _paper_robot()
    W4 = np.zeros((4, 4))
    W4[2:, 2:] = 0.1 * np.array([[2.0, 1.0], [1.0, 2.0]])
    robot = RobotModel(A=r.A, B=r.B, G=np.eye(4), C=r.C, H=r.H, W=W4, V=r.V, dt=r.dt)
    c = base.controller
    return base.replace(
        name="paper-code",
        description="The paper's map as the authors' code reads it (G = I, prior root, "
        "QT = diag(100,100,2,2), alpha per obstacle)",
        robot=robot,
        controller=LQRWeights(c.horizon, c.Q, c.R, np.diag([100.0, 100.0, 2.0, 2.0])),
        root="prior",
        planner={"risk_allocation": "per-obstacle"},
    )


def paper_uncertain(position_std: float = 0.03, sensor_std: float = 0.02) -> Scenario:
    """The paper's map with every obstacle's position known to ``position_std`` m (prior) and
    measured by the robot relative to itself with noise ``sensor_std`` m per axis.

    Each obstacle is ``estimated``, ``static``, its shape relative to its centre; relative sensing
    correlates robot and obstacle estimates, and the tightening uses ``Cov(p − c)`` exactly.
    """
    base = paper()
    obstacles = []
    for i, (x, y, w, h) in enumerate(PAPER_OBSTACLES):
        shape = ConvexPolygon.rect(-w / 2, -h / 2, w, h, name=f"O{i + 1}")
        obstacles.append(Obstacle(
            shape, f"O{i + 1}", kind="estimated", motion="static",
            mean=_decimal([x + w / 2, y + h / 2]), cov=_decimal(position_std**2 * np.eye(2)),
            sensor="relative", sensor_cov=_decimal(sensor_std**2 * np.eye(2)),
        ))
    return base.replace(
        name="paper-uncertain",
        description="The paper's map; obstacle positions known to 3 cm and measured relative to the robot",
        obstacles=tuple(obstacles),
    )


def crossing() -> Scenario:
    """A cart crosses the room from left to right at 0.35 m/s with growing uncertainty.

    The cart (0.4 m square) has a constant-velocity model with acceleration noise std 0.05 m/s²
    and is not measured, so its position uncertainty grows over time; it crosses the robot's
    straight line to the goal about 3.7 s after the start. The plan must pass before or behind it.
    """
    base = paper()
    cart = Obstacle(
        ConvexPolygon.rect(-0.2, -0.2, 0.4, 0.4, name="cart"), "cart", kind="estimated",
        motion="constant-velocity", mean=np.array([-1.3, 1.0, 0.35, 0.0]),
        cov=_decimal(np.diag([0.02**2, 0.02**2, 0.01**2, 0.01**2])),
        process_cov=_decimal(0.05**2 * np.eye(2)),
        sensor="none",
    )
    return base.replace(
        name="crossing",
        description="A cart crosses the robot's way with growing uncertainty; pass before or behind it",
        workspace=ConvexPolygon.box(-1.5, 1.5, -0.2, 2.2, "workspace"),
        goal=ConvexPolygon.box(-0.25, 0.25, 1.85, 2.1, "goal"),
        obstacles=(cart,),
    )


def unicycle() -> Scenario:
    """The paper's map with a unicycle ``(px, py, θ)``, inputs ``(v, ω)``, sensing its position.

    ``|v| <= 0.6`` m/s, ``|ω| <= 2`` rad/s, ``dt = 0.1`` s, 6 steps per edge; process noise
    ``G = I``, ``W = diag(0.003², 0.003², 0.01²)`` per step; position sensor noise ``1e-3 I`` (the
    paper's); prior ``diag(0.1, 0.1, 0.01)`` at heading 0, conditioned on the first measurement;
    ``Q = Q_T = diag(40, 40, 0)``, ``R = diag(0.2, 0.05)``.
    """
    base = paper()
    robot = Unicycle(
        dt=0.1, v_max=0.6, omega_max=2.0, G=np.eye(3),
        W=np.diag([0.003**2, 0.003**2, 0.01**2]), V=1e-3 * np.eye(2), position=True,
    )
    Q = np.diag([40.0, 40.0, 0.0])
    return base.replace(
        name="unicycle",
        description="The paper's map with a unicycle (v <= 0.6 m/s, omega <= 2 rad/s) sensing its position",
        robot=robot, controller=LQRWeights(6, Q, np.diag([0.2, 0.05]), Q),
        start_mean=np.zeros(3), start_cov=np.diag([0.1, 0.1, 0.01]),
        planner={"metric": "euclidean", "gamma": 1.5},
    )


def diffdrive() -> Scenario:
    """The ``unicycle`` scenario flown by a differential-drive robot commanding its wheel speeds.

    Wheel radius 0.05 m, track 0.25 m, ``|ω_l|, |ω_r| <= 12`` rad/s (at most 0.6 m/s straight,
    4.8 rad/s turning in place), the unicycle's noise, sensor, prior, map and ``Q``; the input
    weight is the unicycle's ``R = diag(0.2, 0.05)`` on ``(v, ω)`` written in wheel speeds,
    ``Jᵀ R J`` with ``(v, ω) = J (ω_l, ω_r)``.
    """
    uni = unicycle()
    robot = DiffDrive(
        dt=0.1, wheel_radius=0.05, track=0.25, wheel_speed_max=12.0, G=np.eye(3),
        W=np.diag([0.003**2, 0.003**2, 0.01**2]), V=1e-3 * np.eye(2), position=True,
    )
    J = np.array([[0.025, 0.025], [-0.2, 0.2]])  # (v, ω) per wheel speed: r / 2, r / b
    c = uni.controller
    return uni.replace(
        name="diffdrive",
        description="The paper's map with a differential-drive robot (wheel speeds <= 12 rad/s) sensing "
        "its position",
        robot=robot, controller=LQRWeights(c.horizon, c.Q, _decimal(J.T @ np.diag([0.2, 0.05]) @ J), c.QT),
    )


#: Landmarks of the ``car`` scenario (range and bearing are measured to each).
CAR_LANDMARKS = ((2.0, 0.1), (3.9, 1.5), (1.2, 2.9))


def car() -> Scenario:
    """A kinematic car that must make a U-turn around a wall, localising by three landmarks.

    Bicycle model ``(px, py, θ, v)``, inputs ``(a, δ)``, wheelbase 0.3 m, ``|a| <= 1`` m/s²,
    ``|δ| <= 0.6`` rad (turning radius 0.44 m), ``dt = 0.1`` s, 8 steps per edge. It measures range
    (std 5 cm) and bearing (std 0.03 rad) to the three landmarks of :data:`CAR_LANDMARKS`, no
    position. The room is 4 m x 3 m; a wall from the left edge to x = 3 m separates the start
    (lower left, heading east) from the goal (upper left).
    """
    robot = Bicycle(
        dt=0.1, wheelbase=0.3, a_max=1.0, delta_max=0.6, G=np.eye(4),
        W=_decimal(np.diag([0.002**2, 0.002**2, 0.005**2, 0.02**2])),
        V=_decimal(np.diag([0.05**2, 0.03**2] * len(CAR_LANDMARKS))), position=False,
        landmarks=np.array(CAR_LANDMARKS),
    )
    Q = np.diag([20.0, 20.0, 0.0, 0.0])
    return Scenario(
        name="car",
        description="A kinematic car makes a U-turn around a wall, localising by range and bearing "
        "to three landmarks",
        robot=robot, controller=LQRWeights(8, Q, np.diag([0.05, 0.05]), np.diag([40.0, 40.0, 0.0, 1.0])),
        start_mean=np.array([0.4, 0.5, 0.0, 0.0]), start_cov=np.diag([0.01, 0.01, 0.005, 0.001]),
        workspace=ConvexPolygon.box(0.0, 4.0, 0.0, 3.0, "workspace"),
        goal=ConvexPolygon.box(0.2, 0.9, 2.2, 2.8, "goal"),
        obstacles=(Obstacle(ConvexPolygon.rect(0.0, 1.3, 3.0, 0.3, name="wall"), "wall"),
                   Obstacle(ConvexPolygon.rect(1.6, 0.0, 0.3, 0.5, name="post"), "post")),
        planner={"metric": "euclidean", "gamma": 3.0, "max_step": 0.4},
    )


#: The "fly trap with gap" map (ENVNUM = 3) of the authors' nonlinear follow-up, obstacles as
#: ``(x_left, y_bottom, width, height)`` before inflation by the robot radius.
FLYTRAP_OBSTACLES = (
    (1.5, 1.0, 0.5, 3.2),
    (-3.0, 1.0, 5.0, 0.5),
    (-3.0, -1.0, 5.0, 0.5),
    (1.5, -3.5, 0.5, 1.5),
    (-4.3, -3.5, 6.3, 0.5),
)
FLYTRAP_ROBOT_RADIUS = 0.255
#: The LQR's weight on the heading error in ``flytrap`` (it was 0 until issue 20: see :func:`flytrap`).
FLYTRAP_HEADING_WEIGHT = 1.0


def flytrap() -> Scenario:
    """The unicycle map of Renganathan, Safaoui, Kothari, Gravell, Shames & Summers, "Risk bounded
    nonlinear robot motion planning with integrated perception & control" (Artificial
    Intelligence, 2023), rebuilt from their published code (TSummersLab/
    Risk_Bounded_Nonlinear_Robot_Motion_Planning, ``Unicycle Simulation/config.py``, ENVNUM 3).

    Their numbers: workspace [-5, 5]², five obstacles inflated by the robot radius 0.255 m, start
    (4, 4) heading 0, goal x in [-1, 1], y in [-2.5, -1.5], ``dt = 0.2`` s, 30 steps per edge (6 s),
    ``|v| <= 0.5`` m/s, ``|ω| <= π`` rad/s, prior ``0.1 I``, full-state measurement (position and
    heading). Ours: process and sensor noise ``1e-3 I`` (the middle of their Monte Carlo levels
    1e-7 .. 1e-2), our risk checks and LQR weights (theirs steer by an NLP), ``max_step`` 1 m
    (their ``SATLIM``), 15 steps per edge (their 30 gave 6 s edges that did not enter the trap's
    0.49 m gap within 6000 iterations; 15 finds a path in 3000, the scenario's default).

    The LQR weights the heading (``Q = diag(10, 10, 1)``, ``Q_T = 4 Q``). Without it (this scenario
    until issue 20; the golden cases keep it) the plan's beliefs did not describe its flight: on a
    short edge the nominal crawls (0.03-0.07 m/s) and the LQR, free to turn, steers sideways errors
    by large heading changes; the planned heading deviation reached 0.6 rad, where ``cos``/``sin``
    are far from their linearisation, and 1-2 % of the flights lost the nominal for good (their
    position several decimetres off; path position covariance up to 140x the planned one). With the
    weight the heading deviation stays below 0.15 rad and the flown moments match the planned ones
    (issue 20; ``benchmarks/nonlinear_checks.py --flytrap-moments``).
    """
    r = FLYTRAP_ROBOT_RADIUS
    robot = Unicycle(
        dt=0.2, v_max=0.5, omega_max=np.pi, G=np.eye(3), W=1e-3 * np.eye(3),
        V=1e-3 * np.eye(3), position=True, heading=True,
    )
    Q = np.diag([10.0, 10.0, FLYTRAP_HEADING_WEIGHT])
    obstacles = tuple(
        Obstacle(ConvexPolygon.rect(x - r, y - r, w + 2 * r, h + 2 * r, name=f"O{i + 1}"), f"O{i + 1}")
        for i, (x, y, w, h) in enumerate(FLYTRAP_OBSTACLES)
    )
    return Scenario(
        name="flytrap",
        description="The 'fly trap with gap' unicycle map of the authors' nonlinear follow-up (their code's "
        "numbers)",
        robot=robot, controller=LQRWeights(15, Q, np.diag([1.0, 0.1]), 4.0 * Q),
        start_mean=np.array([4.0, 4.0, 0.0]), start_cov=0.1 * np.eye(3),
        workspace=ConvexPolygon.box(-5.0 + r, 5.0 - r, -5.0 + r, 5.0 - r, "workspace"),
        goal=ConvexPolygon.box(-1.0, 1.0, -2.5, -1.5, "goal"),
        obstacles=obstacles,
        planner={"metric": "euclidean", "gamma": 10.0, "max_step": 1.0, "iterations": 3000},
    )


#: Side of the built-in office's goal square (m), centred on ``maps.OFFICE_GOAL``.
OFFICE_GOAL_SIZE = 0.6


def office() -> Scenario:
    """The paper's robot on an office floor map: 12 m x 8 m at 0.05 m per cell (a corridor, six rooms
    with doors, furniture, sensor speckle), from the lower-left room to the upper-right one.

    The map is :func:`ofdr.problem.maps.office_grid` (generated, no file; ``scripts/make_office_map.py``
    writes it as a map_server PGM + YAML), unknown cells taken as obstacles; the workspace is its
    extent. Robot, noise and controller as :func:`paper`; samples truncated to 0.5 m.
    """
    from ofdr.problem import maps  # lazy: shapely, PIL and yaml are not needed to import ofdr

    base = paper()
    sx, sy = maps.OFFICE_START
    gx, gy = maps.OFFICE_GOAL
    h = OFFICE_GOAL_SIZE / 2
    sc = base.replace(
        name="office",
        description="The paper's robot across an office floor map (12 m x 8 m, 0.05 m cells), room to room",
        start_mean=np.array([sx, sy, 0.0, 0.0]), obstacles=(),
        workspace=ConvexPolygon.box(sx - 0.5, sx + 0.5, sy - 0.5, sy + 0.5, "workspace"),
        goal=ConvexPolygon.box(sx - 0.2, sx + 0.2, sy - 0.2, sy + 0.2, "goal"),
        planner={"max_step": 0.5, "iterations": 6000},
    )
    sc = sc.with_map(maps.office_grid())
    return sc.replace(goal=ConvexPolygon.box(gx - h, gx + h, gy - h, gy + h, "goal"))


def office_unicycle() -> Scenario:
    """:func:`office` with the :func:`unicycle` robot (EKF beliefs, v <= 0.6 m/s)."""
    uni = unicycle()
    o = office()
    sx, sy = o.start_mean[:2]
    return o.replace(
        name="office-unicycle",
        description="A unicycle across the office floor map (12 m x 8 m, 0.05 m cells), room to room",
        robot=uni.robot, controller=uni.controller, start_mean=np.array([sx, sy, 0.0]),
        start_cov=uni.start_cov, planner={**uni.planner, "iterations": 6000},
    )


BUILTIN: dict[str, Callable[[], Scenario]] = {
    "paper": paper, "paper-code": paper_code, "paper-uncertain": paper_uncertain,
    "crossing": crossing, "unicycle": unicycle, "diffdrive": diffdrive, "car": car, "flytrap": flytrap,
    "office": office, "office-unicycle": office_unicycle,
}


def get(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name, or a scenario loaded from a TOML file path."""
    if not isinstance(name_or_path, str | Path):
        raise ScenarioError(f"scenario: expected a built-in name ({', '.join(BUILTIN)}) or a .toml "
                            f"path, got {name_or_path!r}")
    if isinstance(name_or_path, str) and name_or_path in BUILTIN:
        return BUILTIN[name_or_path]()
    p = Path(name_or_path)
    try:
        exists = p.exists()
    except OSError as err:  # a name too long, ...
        raise ScenarioError(f"scenario file {os_error_text(err, p)}") from None
    if p.suffix.lower() != ".toml" and not exists:
        raise ScenarioError(
            f"scenario: {name_or_path!r} is neither a built-in scenario "
            f"({', '.join(BUILTIN)}) nor a .toml file"
        )
    # lazy: pydantic (the scenario-file reader); the built-ins and `ofdr scenarios` stay light
    from ofdr.problem.files import load_scenario_file

    return load_scenario_file(p)
