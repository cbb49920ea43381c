"""Built-in scenarios: the paper's experiment and the authors' published-code reading of it."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from .errors import ScenarioError
from .geometry import ConvexPolygon
from .scenario import Controller, Obstacle, RobotModel, Scenario

#: The paper's obstacles, ``(x_left, y_bottom, width, height)`` (DESIGN §6).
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
    """The experiment of Renganathan, Shames & Summers (IFAC 2020), read as DESIGN §2/§6 says.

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


BUILTIN: dict[str, Callable[[], Scenario]] = {"paper": paper, "paper-code": paper_code}


def get(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name, or a scenario loaded from a TOML file path."""
    if isinstance(name_or_path, str) and name_or_path in BUILTIN:
        return BUILTIN[name_or_path]()
    p = Path(name_or_path)
    if p.suffix.lower() != ".toml" and not p.exists():
        raise ScenarioError(
            f"scenario: {name_or_path!r} is neither a built-in scenario "
            f"({', '.join(BUILTIN)}) nor a .toml file"
        )
    from .scenario_file import load_scenario_file

    return load_scenario_file(p)
