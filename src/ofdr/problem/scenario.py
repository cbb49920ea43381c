"""The scenario: robot model, sensors, noise moments, controller weights, map and task.

A :class:`Scenario` is a validated, immutable description of one planning problem. It converts to
and from a plain dictionary (the ``scenario`` entry of ``result.json``) and loads from TOML files
with the same content (:mod:`ofdr.scenario_file`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ofdr.errors import ScenarioError
from ofdr.problem.checks import as_matrix, as_vector, check_covariance, check_index
from ofdr.problem.geometry import ConvexPolygon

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


OBSTACLE_KINDS = ("known", "estimated")
MOTIONS = ("static", "random-walk", "constant-velocity")
SENSORS = ("none", "absolute", "relative")


@dataclass(frozen=True, eq=False)
class Obstacle:
    """A convex obstacle: a shape translated by a known or an estimated position ``c``.

    Attributes
    ----------
    shape : ConvexPolygon
        For a ``known`` obstacle, in world coordinates. For an ``estimated`` one, relative to its
        reference point ``c``: inside ⇔ ``normals · (p − c) <= offsets``.
    name : str
    kind : {"known", "estimated"}
    motion : {"static", "random-walk", "constant-velocity"}
        Model of ``c`` (estimated only). ``static``: ``c+ = c``, no noise; ``random-walk``:
        ``c+ = c + w``, ``Cov(w) = process_cov``; ``constant-velocity``: state ``[c; ċ]``,
        ``c+ = c + dt ċ + dt²/2 a``, ``ċ+ = ċ + dt a``, ``Cov(a) = process_cov``.
    mean : numpy.ndarray, shape (2,) or (4,)
        Prior mean of the obstacle state (``[cx, cy]``, or ``[cx, cy, vx, vy]`` for
        constant-velocity).
    cov : numpy.ndarray, shape (2, 2) or (4, 4)
        Prior covariance of the obstacle state.
    process_cov : numpy.ndarray, shape (2, 2) or None
        Process noise covariance (random-walk step or acceleration); zero if None.
    sensor : {"none", "absolute", "relative"}
        ``absolute``: the robot measures ``c + v``; ``relative``: it measures ``c − p + v`` (which
        correlates robot and obstacle estimates); ``none``: not measured.
    sensor_cov : numpy.ndarray, shape (2, 2) or None
        Covariance of ``v`` (positive definite when a sensor is on).
    """

    shape: ConvexPolygon
    name: str = ""
    kind: str = "known"
    motion: str = "static"
    mean: np.ndarray | None = None
    cov: np.ndarray | None = None
    process_cov: np.ndarray | None = None
    sensor: str = "none"
    sensor_cov: np.ndarray | None = None

    def __post_init__(self) -> None:
        label = f"obstacle {self.name}" if self.name else "obstacle"
        if self.kind not in OBSTACLE_KINDS:
            raise ScenarioError(f"{label}.kind: must be one of {', '.join(OBSTACLE_KINDS)}, "
                                f"got {self.kind!r}")
        if self.kind == "known":
            extra = [k for k in ("mean", "cov", "process_cov", "sensor_cov")
                     if getattr(self, k) is not None]
            if extra or self.sensor != "none" or self.motion != "static":
                raise ScenarioError(f"{label}: {', '.join(extra) or 'motion/sensor'} given for a "
                                    "known obstacle; set kind = \"estimated\" to estimate it")
            return
        if self.motion not in MOTIONS:
            raise ScenarioError(f"{label}.motion: must be one of {', '.join(MOTIONS)}, got {self.motion!r}")
        if self.sensor not in SENSORS:
            raise ScenarioError(f"{label}.sensor: must be one of {', '.join(SENSORS)}, got {self.sensor!r}")
        dim = 4 if self.motion == "constant-velocity" else 2
        if self.mean is None or self.cov is None:
            raise ScenarioError(f"{label}: an estimated obstacle needs a prior mean and cov")
        mean = np.asarray(self.mean, dtype=float)
        if mean.shape != (dim,):
            what = "[cx, cy, vx, vy]" if dim == 4 else "[cx, cy]"
            raise ScenarioError(f"{label}.mean: motion {self.motion!r} has a {dim}-dimensional state "
                                f"{what}, got {mean.size} numbers")
        object.__setattr__(self, "mean", as_vector(f"{label}.mean", mean, dim))
        object.__setattr__(self, "cov", check_covariance(f"{label}.cov", self.cov, dim))
        if self.process_cov is not None:
            if self.motion == "static":
                raise ScenarioError(f"{label}.process_cov: a static obstacle has no process noise; "
                                    "use motion = \"random-walk\"")
            object.__setattr__(self, "process_cov",
                               check_covariance(f"{label}.process_cov", self.process_cov, 2))
        if self.sensor == "none":
            if self.sensor_cov is not None:
                raise ScenarioError(f"{label}.sensor_cov: given but sensor is \"none\"")
        else:
            if self.sensor_cov is None:
                raise ScenarioError(f"{label}.sensor_cov: a {self.sensor} sensor needs a noise covariance")
            Vo = check_covariance(f"{label}.sensor_cov", self.sensor_cov, 2)
            if np.min(np.linalg.eigvalsh(Vo)) <= 1e-12 * max(float(np.abs(Vo).max()), 1e-300):
                raise ScenarioError(
                    f"{label}.sensor_cov: must be positive definite, or the innovation covariance "
                    "of its measurement is singular (give both coordinates some noise)"
                )
            object.__setattr__(self, "sensor_cov", Vo)

    @property
    def state_dim(self) -> int:
        if self.kind == "known":
            return 0
        return 4 if self.motion == "constant-velocity" else 2

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"name": self.name, "vertices": self.shape.vertices.tolist()}
        if self.kind == "estimated":
            d.update(kind="estimated", motion=self.motion, mean=self.mean.tolist(),
                     cov=self.cov.tolist(), sensor=self.sensor)
            if self.process_cov is not None:
                d["process_cov"] = self.process_cov.tolist()
            if self.sensor_cov is not None:
                d["sensor_cov"] = self.sensor_cov.tolist()
        return d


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
            label = ob.name or f"#{i}"
            if ob.kind == "known" and ob.shape.contains(p):
                raise ScenarioError(
                    f"start.mean: start position ({p[0]:g}, {p[1]:g}) is inside obstacle "
                    f"{label}; move the start or the obstacle"
                )
            if ob.kind == "estimated":
                # The prior of the obstacle, 3 standard deviations wide, must not cover the start.
                sd = np.sqrt(np.einsum("fk,kl,fl->f", ob.shape.normals, ob.cov[:2, :2], ob.shape.normals))
                if np.all(ob.shape.normals @ (p - ob.mean[:2]) <= ob.shape.offsets + 3 * sd):
                    raise ScenarioError(
                        f"obstacle {label}.mean: its prior (within 3 standard deviations) overlaps "
                        f"the start ({p[0]:g}, {p[1]:g}); move the obstacle or the start"
                    )
        if not self.workspace.contains_polygon(self.goal):
            raise ScenarioError("goal: the goal region must lie inside the workspace")
        free = [ob for ob in self.obstacles
                if ob.kind == "known" and ob.shape.contains_polygon(self.goal)]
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
            "obstacles": [ob.to_dict() for ob in self.obstacles],
            "planner": dict(self.planner),
        }
