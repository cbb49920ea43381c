"""The scenario: robot model, sensors, noise moments, controller weights, map and task.

A :class:`Scenario` is a validated, immutable description of one planning problem. It converts to
and from a plain dictionary (the ``scenario`` entry of ``result.json``) and loads from TOML files
with the same content (:mod:`ofdr.scenario_file`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import ScenarioError
from .geometry import ConvexPolygon
from .validation import as_matrix, as_vector, check_covariance, check_index

ROOT_BELIEFS = ("measured", "prior")


@dataclass(frozen=True, eq=False)
class RobotModel:
    """Linear stochastic robot ``x+ = A x + B u + G w``, ``y = C x + H v``.

    Attributes
    ----------
    A : numpy.ndarray, shape (n, n)
    B : numpy.ndarray, shape (n, m)
    G : numpy.ndarray, shape (n, q)
    C : numpy.ndarray, shape (p, n)
    H : numpy.ndarray, shape (p, r)
    W : numpy.ndarray, shape (q, q)
        Covariance of the process noise ``w`` (zero mean).
    V : numpy.ndarray, shape (r, r)
        Covariance of the measurement noise ``v`` (zero mean).
    dt : float
        Time step in seconds (used for reporting only).
    position_index : tuple of int
        The two state indices holding the planar position.
    """

    A: np.ndarray
    B: np.ndarray
    G: np.ndarray
    C: np.ndarray
    H: np.ndarray
    W: np.ndarray
    V: np.ndarray
    dt: float = 0.1
    position_index: tuple[int, int] = (0, 1)

    def __post_init__(self) -> None:
        A = as_matrix("robot.A", self.A, (None, None))
        n = A.shape[0]
        if A.shape[1] != n:
            raise ScenarioError(f"robot.A: must be square, got {A.shape[0]} x {A.shape[1]}")
        B = as_matrix("robot.B", self.B, (n, None))
        G = as_matrix("robot.G", self.G, (n, None))
        C = as_matrix("sensor.C", self.C, (None, n))
        H = as_matrix("sensor.H", self.H, (C.shape[0], None))
        W = check_covariance("noise.W", self.W, G.shape[1])
        V = check_covariance("noise.V", self.V, H.shape[1])
        HVH = H @ V @ H.T
        if C.shape[0] and np.min(np.linalg.eigvalsh(HVH)) <= 1e-12 * max(np.abs(HVH).max(), 1e-300):
            raise ScenarioError(
                "noise.V / sensor.H: the measurement noise covariance H V H^T is singular; every "
                "measured output needs some noise (give V positive variances)"
            )
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ScenarioError(f"robot.dt: must be a positive number of seconds, got {self.dt}")
        pos = check_index("robot.position_index", self.position_index, n)
        if len(pos) != 2:
            raise ScenarioError("robot.position_index: must name exactly two state indices (x, y)")
        for k, v in dict(A=A, B=B, G=G, C=C, H=H, W=W, V=V, position_index=pos).items():
            object.__setattr__(self, k, v)
        object.__setattr__(self, "dt", float(self.dt))

    @property
    def n(self) -> int:
        return int(self.A.shape[0])

    @property
    def m(self) -> int:
        return int(self.B.shape[1])


@dataclass(frozen=True, eq=False)
class Controller:
    """Finite-horizon LQR steering weights.

    Attributes
    ----------
    horizon : int
        Steps per tree edge ``T``.
    Q, QT : numpy.ndarray, shape (n, n)
        Stage and terminal state weights (PSD).
    R : numpy.ndarray, shape (m, m)
        Input weight (positive definite).
    """

    horizon: int
    Q: np.ndarray
    R: np.ndarray
    QT: np.ndarray

    def check(self, robot: RobotModel) -> Controller:
        if int(self.horizon) != self.horizon or self.horizon < 1:
            raise ScenarioError(f"controller.horizon: must be an integer >= 1, got {self.horizon}")
        Q = check_covariance("controller.Q", self.Q, robot.n)
        QT = check_covariance("controller.QT", self.QT, robot.n)
        R = check_covariance("controller.R", self.R, robot.m)
        if np.min(np.linalg.eigvalsh(R)) <= 0:
            raise ScenarioError("controller.R: must be positive definite (every input needs a cost)")
        return Controller(int(self.horizon), Q, R, QT)


@dataclass(frozen=True, eq=False)
class Obstacle:
    """A known, static convex obstacle.

    Attributes
    ----------
    shape : ConvexPolygon
    name : str
    """

    shape: ConvexPolygon
    name: str = ""
    kind: str = "known"


@dataclass(frozen=True, eq=False)
class Scenario:
    """One planning problem.

    Attributes
    ----------
    name : str
    robot : RobotModel
    controller : Controller
    start_mean : numpy.ndarray, shape (n,)
        Mean of the robot's initial state (prior).
    start_cov : numpy.ndarray, shape (n, n)
        Covariance of the robot's initial state (prior).
    workspace : ConvexPolygon
        Bounds on the mean position (not treated probabilistically).
    goal : ConvexPolygon
        Goal region for the terminal mean position.
    obstacles : tuple of Obstacle
    root : {"measured", "prior"}
        ``measured``: the robot takes its first measurement before planning, so the root belief
        is the prior conditioned on ``y_0``. ``prior``: the root is the unconditioned prior.
    planner : dict
        Default planner options for this scenario (overridden by explicit arguments).
    description : str
    """

    name: str
    robot: RobotModel
    controller: Controller
    start_mean: np.ndarray
    start_cov: np.ndarray
    workspace: ConvexPolygon
    goal: ConvexPolygon
    obstacles: tuple[Obstacle, ...] = ()
    root: str = "measured"
    planner: dict[str, Any] = field(default_factory=dict)
    description: str = ""

    def __post_init__(self) -> None:
        n = self.robot.n
        object.__setattr__(self, "controller", self.controller.check(self.robot))
        object.__setattr__(self, "start_mean", as_vector("start.mean", self.start_mean, n))
        object.__setattr__(self, "start_cov", check_covariance("start.cov", self.start_cov, n))
        object.__setattr__(self, "obstacles", tuple(self.obstacles))
        if self.root not in ROOT_BELIEFS:
            raise ScenarioError(f"root: must be one of {', '.join(ROOT_BELIEFS)}, got {self.root!r}")
        p = self.start_mean[list(self.robot.position_index)]
        if not self.workspace.contains(p):
            raise ScenarioError(
                f"start.mean: start position ({p[0]:g}, {p[1]:g}) is outside the workspace; "
                "move the start or enlarge the workspace"
            )
        for i, ob in enumerate(self.obstacles):
            if ob.shape.contains(p):
                label = ob.name or f"#{i}"
                raise ScenarioError(
                    f"start.mean: start position ({p[0]:g}, {p[1]:g}) is inside obstacle "
                    f"{label}; move the start or the obstacle"
                )
        if not self.workspace.contains_polygon(self.goal):
            raise ScenarioError("goal: the goal region must lie inside the workspace")
        free = [ob for ob in self.obstacles if ob.shape.contains_polygon(self.goal)]
        if free:
            raise ScenarioError(f"goal: the goal region lies entirely inside obstacle {free[0].name}")

    @property
    def position_index(self) -> tuple[int, int]:
        return self.robot.position_index

    @property
    def start_position(self) -> np.ndarray:
        return self.start_mean[list(self.robot.position_index)]

    def replace(self, **changes: Any) -> Scenario:
        """A copy with some fields changed (validated again)."""
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d.update(changes)
        return Scenario(**d)

    def to_dict(self) -> dict[str, Any]:
        """Plain, JSON/TOML-serialisable form (the format :func:`scenario_from_dict` reads)."""
        r, c = self.robot, self.controller
        return {
            "name": self.name,
            "description": self.description,
            "root": self.root,
            "robot": {
                "dt": r.dt,
                "position_index": list(r.position_index),
                "A": r.A.tolist(),
                "B": r.B.tolist(),
                "G": r.G.tolist(),
            },
            "sensor": {"C": r.C.tolist(), "H": r.H.tolist()},
            "noise": {"W": r.W.tolist(), "V": r.V.tolist()},
            "start": {"mean": self.start_mean.tolist(), "cov": self.start_cov.tolist()},
            "controller": {
                "horizon": c.horizon,
                "Q": c.Q.tolist(),
                "R": c.R.tolist(),
                "QT": c.QT.tolist(),
            },
            "workspace": {"vertices": self.workspace.vertices.tolist()},
            "goal": {"vertices": self.goal.vertices.tolist()},
            "obstacles": [
                {"name": ob.name, "vertices": ob.shape.vertices.tolist()} for ob in self.obstacles
            ],
            "planner": dict(self.planner),
        }
