"""Built-in scenarios: the paper's experiment and the authors' published-code reading of it."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from ofdr.errors import ScenarioError
from ofdr.problem.geometry import ConvexPolygon
from ofdr.problem.scenario import Controller, Obstacle, RobotModel, Scenario

#: The paper's obstacles, ``(x_left, y_bottom, width, height)`` (docs/design.md §6).
PAPER_OBSTACLES = (
    (0.2, 1.2, 0.2, 0.5),
    (-0.9, 1.2, 0.25, 0.5),
    (0.2, 0.3, 0.2, 0.2),
    (-1.05, 0.2, 0.3, 0.4),
    (-0.6, 0.8, 0.6, 0.3),
)


def double_integrator(dt: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Planar double integrator, state ``[px, py, vx, vy]``, input 2-D force (unit mass).

    Returns
    -------
    A : numpy.ndarray, shape (4, 4)
    B : numpy.ndarray, shape (4, 2)
    """
    A = np.eye(4)
    A[0, 2] = A[1, 3] = dt
    B = np.array([[dt**2 / 2, 0], [0, dt**2 / 2], [dt, 0], [0, dt]])
    return A, B


def paper() -> Scenario:
    """The experiment of Renganathan, Shames & Summers (IFAC 2020), read as docs/design.md §2/§6 says.

    ``G = B`` with the 2-D force disturbance ``W = 0.1 [[2, 1], [1, 2]]``, ``V = 1e-3 I``, prior
    ``0.1 I`` conditioned on the first position measurement, ``T = 5``,
    ``Q = QT = diag(40, 40, 2, 2)``, ``R = 0.02 I``.
    """
    dt = 0.1
    A, B = double_integrator(dt)
    robot = RobotModel(
        A=A, B=B, G=B, C=np.hstack([np.eye(2), np.zeros((2, 2))]), H=np.eye(2),
        W=0.1 * np.array([[2.0, 1.0], [1.0, 2.0]]), V=1e-3 * np.eye(2), dt=dt,
    )
    Q = np.diag([40.0, 40.0, 2.0, 2.0])
    return Scenario(
        name="paper",
        description="The paper's double integrator in a 2.4 m x 2.2 m room with five obstacles",
        robot=robot,
        controller=Controller(5, Q, 0.02 * np.eye(2), Q),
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
    r = base.robot
    W4 = np.zeros((4, 4))
    W4[2:, 2:] = 0.1 * np.array([[2.0, 1.0], [1.0, 2.0]])
    robot = RobotModel(A=r.A, B=r.B, G=np.eye(4), C=r.C, H=r.H, W=W4, V=r.V, dt=r.dt)
    c = base.controller
    return base.replace(
        name="paper-code",
        description="The paper's map as the authors' code reads it (G = I, prior root, "
        "QT = diag(100,100,2,2), alpha per obstacle)",
        robot=robot,
        controller=Controller(c.horizon, c.Q, c.R, np.diag([100.0, 100.0, 2.0, 2.0])),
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
            mean=np.array([x + w / 2, y + h / 2]), cov=position_std**2 * np.eye(2),
            sensor="relative", sensor_cov=sensor_std**2 * np.eye(2),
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
        cov=np.diag([0.02**2, 0.02**2, 0.01**2, 0.01**2]), process_cov=0.05**2 * np.eye(2),
        sensor="none",
    )
    return base.replace(
        name="crossing",
        description="A cart crosses the robot's way with growing uncertainty; pass before or behind it",
        workspace=ConvexPolygon.box(-1.5, 1.5, -0.2, 2.2, "workspace"),
        goal=ConvexPolygon.box(-0.25, 0.25, 1.85, 2.1, "goal"),
        obstacles=(cart,),
    )


BUILTIN: dict[str, Callable[[], Scenario]] = {
    "paper": paper, "paper-code": paper_code, "paper-uncertain": paper_uncertain,
    "crossing": crossing,
}


def get(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name, or a scenario loaded from a TOML file path."""
    if not isinstance(name_or_path, str | Path):
        raise ScenarioError(f"scenario: expected a built-in name ({', '.join(BUILTIN)}) or a .toml "
                            f"path, got {name_or_path!r}")
    if isinstance(name_or_path, str) and name_or_path in BUILTIN:
        return BUILTIN[name_or_path]()
    p = Path(name_or_path)
    if p.suffix.lower() != ".toml" and not p.exists():
        raise ScenarioError(
            f"scenario: {name_or_path!r} is neither a built-in scenario "
            f"({', '.join(BUILTIN)}) nor a .toml file"
        )
    from ofdr.problem.files import load_scenario_file

    return load_scenario_file(p)
