"""The scenario: robot model, sensors, noise moments, controller weights, map and task.

A :class:`Scenario` is a validated, immutable description of one planning problem. It converts to
and from a plain dictionary (the ``scenario`` entry of ``result.json``) and loads from TOML files
with the same content (:mod:`ofdr.problem.files`).

Besides shapes, symmetry and definiteness, a scenario is refused up front when it cannot be planned
sensibly: inputs that cannot move the position (controllability), LQR gains that overflow,
magnitudes beyond :data:`~ofdr.problem.checks.MAX_MAGNITUDE`, a horizon whose covariance cache would
exceed :data:`~ofdr.problem.checks.MEMORY_LIMIT_BYTES`, a start on the workspace boundary, duplicate
or empty names, a random walk without process noise and an invalid ``planner`` table. Two things
are only warned about (:class:`~ofdr.errors.ScenarioWarning`), because they can be meant: sensors
that cannot locate the position (dead reckoning; ``det`` plans are unaffected) and an obstacle
entirely outside the workspace (a wall beyond the boundary still adds risk).
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ofdr.errors import OfdrError, ScenarioError, ScenarioWarning
from ofdr.options import PlannerOptions
from ofdr.problem.checks import (
    COV_RTOL,
    MAX_MAGNITUDE,
    MEMORY_LIMIT_BYTES,
    as_int,
    as_vector,
    check_covariance,
    planner_reserve_bytes,
)
from ofdr.problem.geometry import ConvexPolygon, PolygonGroup, stack_polygons
from ofdr.problem.mapinfo import PIECE_PREFIX, MapInfo, map_pieces
from ofdr.problem.robots import Robot, RobotModel

__all__ = ["LQRWeights", "Obstacle", "RobotModel", "Scenario"]

ROOT_BELIEFS = ("measured", "prior", "stationary")


@dataclass(frozen=True, eq=False)
class LQRWeights:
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

    def check(self, robot: Robot) -> LQRWeights:
        horizon = as_int("controller.horizon", self.horizon)
        if horizon < 1:
            raise ScenarioError(f"controller.horizon: must be an integer >= 1, got {self.horizon}")
        Q = check_covariance("controller.Q", self.Q, robot.n)
        QT = check_covariance("controller.QT", self.QT, robot.n)
        try:
            R_shape = np.shape(np.array(self.R, dtype=float))
        except (TypeError, ValueError):
            R_shape = ()
        if len(R_shape) == 2 and R_shape[0] == R_shape[1] and R_shape[0] != robot.m:
            # R is a well-formed weight for R_shape[0] inputs; B disagrees on the input count.
            raise ScenarioError(
                f"robot.B: has {robot.m} columns (inputs) but controller.R weighs {R_shape[0]}; "
                f"expected robot.B of shape {robot.n} x {R_shape[0]} (one column per input), or give "
                f"controller.R as {robot.m} x {robot.m}"
            )
        R = check_covariance("controller.R", self.R, robot.m)
        if np.min(np.linalg.eigvalsh(R)) <= 0:
            raise ScenarioError("controller.R: must be positive definite (every input needs a cost)")
        return LQRWeights(horizon, Q, R, QT)


def _check_polygon_magnitude(name: str, poly: ConvexPolygon) -> None:
    if float(np.abs(poly.vertices).max()) > MAX_MAGNITUDE:
        raise ScenarioError(f"{name}: coordinates beyond ±{MAX_MAGNITUDE:.0e}; rescale the units")


def _disjoint(region: ConvexPolygon, vertices: np.ndarray, shape: ConvexPolygon) -> bool:
    """Whether the polygon with ``vertices`` (faces of ``shape``) has no interior point in ``region``.

    Separating-axis test over the faces of both convex polygons (touching counts as disjoint).
    """
    if np.any(np.min(vertices @ region.normals.T - region.offsets, axis=0) >= 0):
        return True
    offsets = shape.offsets + shape.normals @ (vertices[0] - shape.vertices[0])
    return bool(np.any(np.min(region.vertices @ shape.normals.T - offsets, axis=0) >= 0))


#: Obstacles outside the workspace warned about one by one; more get one warning together.
MAX_OUTSIDE_WARNINGS = 5

#: The array pre-tests' tolerance (relative to the workspace): wider than the exact tests' own.
_LOOSE = 1e-9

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
        if not isinstance(self.name, str):
            raise ScenarioError(f"obstacle name: expected a string, got {self.name!r}")
        if not isinstance(self.shape, ConvexPolygon):
            raise ScenarioError(f"obstacle {self.name}: shape must be a ConvexPolygon, got "
                                f"{type(self.shape).__name__}")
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
        if self.process_cov is None and self.motion == "random-walk":
            raise ScenarioError(
                f"{label}.process_cov: motion \"random-walk\" needs process_cov (the covariance of "
                "its step); without it the obstacle does not move, so say motion = \"static\""
            )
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
            assert self.mean is not None and self.cov is not None  # __post_init__ requires both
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
    robot : Robot
        A linear robot, or a nonlinear model (unicycle, kinematic bicycle, differential drive:
        :mod:`ofdr.problem.robots`).
    controller : LQRWeights
    start_mean : numpy.ndarray, shape (n,)
        Mean of the robot's initial state (prior).
    start_cov : numpy.ndarray, shape (n, n)
        Covariance of the robot's initial state (prior).
    workspace : ConvexPolygon
        Bounds on the mean position (not treated probabilistically).
    goal : ConvexPolygon
        Goal region for the terminal mean position.
    obstacles : tuple of Obstacle
    root : {"measured", "prior", "stationary"}
        ``measured``: the robot takes its first measurement before planning, so the root belief
        is the prior conditioned on ``y_0``. ``prior``: the root is the unconditioned prior.
        ``stationary``: the robot waited at rest at the start with its filter running, so its
        root covariance is the Kalman filter's steady state (see
        :func:`ofdr.belief.linear.root_belief`).
    planner : dict
        Default planner options for this scenario (overridden by explicit arguments).
    description : str
    map : MapInfo or None
        Where the map pieces among the obstacles came from (:meth:`with_map`, the ``[map]`` table):
        the first ``map.pieces`` obstacles, named ``map1``, ``map2``, ...
    prior_cov : numpy.ndarray, shape (nz, nz), or None
        The joint prior covariance of the environment state ``Z = [robot; estimated obstacles'
        states]`` (in the order of :attr:`obstacles`), cross-covariances included — the
        ``[prior] cov`` table. Its diagonal blocks must equal ``start_cov`` and each estimated
        obstacle's ``cov``; it adds what they cannot say, how the robot's and the obstacles'
        errors are correlated (a belief after relative measurements, e.g. a replan's root). None:
        the block-diagonal prior of those blocks.
    """

    name: str
    robot: Robot
    controller: LQRWeights
    start_mean: np.ndarray
    start_cov: np.ndarray
    workspace: ConvexPolygon
    goal: ConvexPolygon
    obstacles: tuple[Obstacle, ...] = ()
    root: str = "measured"
    planner: dict[str, Any] = field(default_factory=dict)
    description: str = ""
    map: MapInfo | None = None
    prior_cov: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise ScenarioError(f"name: must be a non-empty string (it names outputs and figures), "
                                f"got {self.name!r}")
        if not isinstance(self.description, str):
            raise ScenarioError(f"description: expected a string, got {self.description!r}")
        if not isinstance(self.robot, Robot):
            raise ScenarioError(f"robot: expected a robot (a RobotModel, or a nonlinear model such as "
                                f"ofdr.problem.robots.Unicycle), got {type(self.robot).__name__}")
        for key, cls in (("controller", LQRWeights), ("workspace", ConvexPolygon), ("goal", ConvexPolygon)):
            if not isinstance(getattr(self, key), cls):
                got = type(getattr(self, key)).__name__
                raise ScenarioError(f"{key}: expected a {cls.__name__}, got {got}")
        if self.map is not None and not isinstance(self.map, MapInfo):
            raise ScenarioError(f"map: expected a MapInfo (use Scenario.with_map), "
                                f"got {type(self.map).__name__}")
        n = self.robot.n
        object.__setattr__(self, "controller", self.controller.check(self.robot))
        object.__setattr__(self, "start_mean", as_vector("start.mean", self.start_mean, n))
        object.__setattr__(self, "start_cov", check_covariance("start.cov", self.start_cov, n))
        object.__setattr__(self, "obstacles", self._named_obstacles())
        if self.map is not None:
            k = self.map.pieces
            head = self.obstacles[:k]
            if len(head) < k or any(ob.kind != "known" or ob.name != f"{PIECE_PREFIX}{i + 1}"
                                    for i, ob in enumerate(head)):
                raise ScenarioError(f"map.pieces: {k} map pieces must be the first obstacles, known and "
                                    f"named {PIECE_PREFIX}1 ... {PIECE_PREFIX}{k} "
                                    "(Scenario.with_map builds them)")
        if self.root not in ROOT_BELIEFS:
            raise ScenarioError(f"root: must be one of {', '.join(ROOT_BELIEFS)}, got {self.root!r}")
        if self.prior_cov is not None:
            object.__setattr__(self, "prior_cov", self._checked_joint_prior(self.prior_cov))
        object.__setattr__(self, "planner", self._checked_planner())
        for key in ("workspace", "goal"):
            _check_polygon_magnitude(key, getattr(self, key))
        # The obstacles' polygons as arrays, grouped by face count: a map's thousands of pieces are
        # checked at once below (the same tests as one by one, the first offender named).
        stacks = stack_polygons([ob.shape for ob in self.obstacles])
        big = [int(idx[np.abs(v).max(axis=(1, 2)) > MAX_MAGNITUDE].min(initial=len(self.obstacles)))
               for idx, v, _, _ in stacks]
        if big and min(big) < len(self.obstacles):
            _check_polygon_magnitude(f"obstacles[{min(big)}]", self.obstacles[min(big)].shape)
        p = self.start_mean[list(self.robot.position_index)]
        if not self.workspace.contains(p):
            raise ScenarioError(
                f"start.mean: start position ({p[0]:g}, {p[1]:g}) is outside the workspace; "
                "move the start or enlarge the workspace"
            )
        ws = self.workspace
        size = max(float(np.ptp(ws.vertices, axis=0).max()), 1e-300)
        if np.max(ws.normals @ p - ws.offsets) >= -1e-9 * size:
            raise ScenarioError(
                f"start.mean: start position ({p[0]:g}, {p[1]:g}) is on the workspace boundary; "
                "move it inside (on the boundary half of the start's uncertainty lies outside the "
                "workspace, as touching an obstacle counts as inside it)"
            )
        # The arrays pick the candidates (a tolerance wider than the tests' own, so that none is
        # missed); each candidate, in order, then takes the test it always took.
        mag = max([float(np.abs(off).max()) for _, _, _, off in stacks] + [float(np.abs(p).max()), size, 1.0])
        loose = _LOOSE * mag
        known = np.array([ob.kind == "known" for ob in self.obstacles], dtype=bool)
        hit = np.zeros(len(self.obstacles), dtype=bool)  # the start inside (or on) a known obstacle
        for idx, _, nrm, off in stacks:
            hit[idx] = np.all(nrm @ p - off <= loose, axis=1)
        for i in np.flatnonzero(~known | hit).tolist():
            ob = self.obstacles[i]
            label = ob.name
            if ob.kind == "known" and ob.shape.contains(p):
                if self._is_map_piece(ob):
                    raise ScenarioError(
                        f"start.mean: start position ({p[0]:g}, {p[1]:g}) is in an occupied cell of the "
                        f"map (piece {label}); move the start to free space"
                    )
                raise ScenarioError(
                    f"start.mean: start position ({p[0]:g}, {p[1]:g}) is inside obstacle "
                    f"{label}; move the start or the obstacle"
                )
            if ob.kind == "estimated":
                # The prior of the obstacle, 3 standard deviations wide, must not cover the start.
                assert ob.mean is not None and ob.cov is not None  # required by Obstacle for "estimated"
                sd = np.sqrt(np.einsum("fk,kl,fl->f", ob.shape.normals, ob.cov[:2, :2], ob.shape.normals))
                if np.all(ob.shape.normals @ (p - ob.mean[:2]) <= ob.shape.offsets + 3 * sd):
                    raise ScenarioError(
                        f"obstacle {label}.mean: its prior (within 3 standard deviations) overlaps "
                        f"the start ({p[0]:g}, {p[1]:g}); move the obstacle or the start"
                    )
        self._check_scale(p)
        if not self.workspace.contains_polygon(self.goal):
            raise ScenarioError("goal: the goal region must lie inside the workspace")
        covers = np.zeros(len(self.obstacles), dtype=bool)  # known obstacles the goal may lie in
        gv = self.goal.vertices
        for idx, _, nrm, off in stacks:
            covers[idx] = np.all(np.einsum("kfa,ga->kgf", nrm, gv) - off[:, None, :] <= loose, axis=(1, 2))
        free = [self.obstacles[i] for i in np.flatnonzero(covers & known).tolist()
                if self.obstacles[i].shape.contains_polygon(self.goal)]
        if free and self._is_map_piece(free[0]):
            raise ScenarioError(f"goal: the goal region lies entirely in occupied cells of the map (piece "
                                f"{free[0].name}); move the goal to free space")
        if free:
            raise ScenarioError(f"goal: the goal region lies entirely inside obstacle {free[0].name}")
        self._check_goal_covered(stacks, known)
        self._check_observable()
        self._check_memory()
        self._check_gains()
        self._warn_outside(stacks, known, loose)

    def _is_map_piece(self, ob: Obstacle) -> bool:
        """Whether ``ob`` is one of the map's pieces (the first ``map.pieces`` obstacles)."""
        return self.map is not None and any(ob is p for p in self.obstacles[: self.map.pieces])

    def _check_goal_covered(self, stacks: list[PolygonGroup], known: np.ndarray) -> None:
        """Refuse a goal region covered by several known obstacles together (a goal in a map's
        occupied cells), tested on a grid of points in the goal: no mean could end there.
        ``stacks``: the obstacles' polygons (:func:`~ofdr.problem.geometry.stack_polygons`),
        ``known (n_obs,)`` which are known."""
        if known.sum() < 2:
            return
        g = self.goal
        xmin, xmax, ymin, ymax = g.bounds
        gx, gy = np.meshgrid(np.linspace(xmin, xmax, 9), np.linspace(ymin, ymax, 9))
        pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
        pts = pts[g.contains(pts)]
        lo = np.zeros((len(self.obstacles), 2))
        hi = np.zeros((len(self.obstacles), 2))
        for idx, v, _, _ in stacks:
            lo[idx], hi[idx] = v.min(axis=1), v.max(axis=1)
        covered = np.zeros(len(pts), bool)
        near = known & (lo[:, 0] <= xmax) & (hi[:, 0] >= xmin) & (lo[:, 1] <= ymax) & (hi[:, 1] >= ymin)
        for k in np.flatnonzero(near):
            covered |= self.obstacles[k].shape.contains(pts)
        if len(pts) and covered.all():
            where = "occupied cells of the map" if self.map is not None else "the obstacles"
            raise ScenarioError(f"goal: the goal region lies entirely in {where}; move the goal to "
                                "free space")

    def _check_scale(self, p: np.ndarray) -> None:
        """Refuse a workspace narrower than one standard deviation of the robot's position (of the
        start, or of one step's process noise): no plan in such a room means anything, and it is
        a unit mistake. Refuse a landmark at the start position (its bearing is undefined there)."""
        ws = self.workspace
        width = min(float(np.ptp(ws.vertices @ nrm)) for nrm in ws.normals)
        pos = list(self.robot.position_index)
        r = self.robot
        spreads = {"start.cov": self.start_cov[np.ix_(pos, pos)]}
        GWG = np.asarray(r.G) @ np.asarray(r.W) @ np.asarray(r.G).T
        if GWG.shape[0] > max(pos):
            spreads["noise.W"] = GWG[np.ix_(pos, pos)]
        for key, S in spreads.items():
            sd = float(np.sqrt(max(float(np.linalg.eigvalsh(S).max()), 0.0)))
            if sd > width:
                what = "the start" if key == "start.cov" else "one step's process noise (robot.G noise.W)"
                raise ScenarioError(
                    f"workspace: {width:.3g} m across at its narrowest, less than the position's standard "
                    f"deviation {sd:.3g} m from {what}: the uncertainty dwarfs the room and no plan in it "
                    f"means anything; check the units (metres) of the workspace and of {key}")
        landmarks = np.asarray(getattr(r, "landmarks", np.zeros((0, 2))), dtype=float).reshape(-1, 2)
        scale = max(float(np.ptp(ws.vertices, axis=0).max()), 1e-300)
        for i, lm in enumerate(landmarks):
            if float(np.hypot(*(lm - p[:2]))) <= 1e-9 * scale:
                raise ScenarioError(
                    f"sensor.landmarks[{i}]: at the start position ({p[0]:g}, {p[1]:g}), where its bearing "
                    "is undefined (and its range has no gradient); move the landmark or the start")

    def _named_obstacles(self) -> tuple[Obstacle, ...]:
        """The obstacles, unnamed ones called ``O<i+1>``; names must be unique."""
        out: list[Obstacle] = []
        seen: dict[str, int] = {}
        for i, ob in enumerate(self.obstacles):
            if not isinstance(ob, Obstacle):
                raise ScenarioError(f"obstacles[{i}]: expected an Obstacle, got {type(ob).__name__}")
            if not ob.name.strip():
                if ob.name:
                    raise ScenarioError(f"obstacles[{i}].name: is blank; give a name or leave it out "
                                        f"for the default O{i + 1}")
                ob = dataclasses.replace(ob, name=f"O{i + 1}")
            if ob.name in seen:
                raise ScenarioError(
                    f"obstacles[{i}].name: {ob.name!r} is also the name of obstacles[{seen[ob.name]}]; "
                    "give each obstacle its own name (messages and result files refer to obstacles by "
                    "name; unnamed obstacles are called O1, O2, ... by position)"
                )
            seen[ob.name] = i
            out.append(ob)
        return tuple(out)

    def _checked_planner(self) -> dict[str, Any]:
        """The ``planner`` table validated as planner options, values in canonical types."""
        if not isinstance(self.planner, Mapping):
            raise ScenarioError(f"planner: expected a table of planner options, got {self.planner!r}")
        try:
            opts = PlannerOptions.from_mapping(self.planner)
        except OfdrError as err:
            raise ScenarioError(f"planner.{err}") from None
        return {k: getattr(opts, k) for k in self.planner}

    def _check_observable(self) -> None:
        """Warn when the robot's sensors cannot locate its position (a rank test of (A, C)).

        A warning, not an error: planning stays correct (the risk checks use the growing
        uncertainty, and ``det`` ignores it), as for a robot that navigates by dead reckoning.
        Skipped when an estimated obstacle is measured relative to the robot: the robot is then
        located relative to that obstacle, which is what its risk depends on.
        """
        if any(ob.kind == "estimated" and ob.sensor == "relative" for ob in self.obstacles):
            return
        text = self.robot.observability_warning()
        if text is not None:
            warnings.warn(text, ScenarioWarning, stacklevel=4)

    def prior_blocks(self) -> list[tuple[str, slice, np.ndarray]]:
        """The diagonal blocks of the joint prior: ``(key, its slice of Z, its covariance)`` for
        the robot (``start.cov``) and each estimated obstacle (``obstacles[i].cov``), in ``Z``'s order."""
        n = self.robot.n
        out = [("start.cov", slice(0, n), self.start_cov)]
        for i, ob in enumerate(self.obstacles):
            if ob.state_dim:
                assert ob.cov is not None  # an estimated obstacle has its prior
                out.append((f"obstacles[{i}].cov", slice(n, n + ob.state_dim), ob.cov))
                n += ob.state_dim
        return out

    def _checked_joint_prior(self, value: object) -> np.ndarray:
        blocks = self.prior_blocks()
        nz = blocks[-1][1].stop
        why = (f"Z = [robot; estimated obstacles' states]: {self.robot.n} robot states + "
               f"{nz - self.robot.n} obstacle states")
        P = check_covariance("prior.cov", value, nz, why=why)
        scale = max(float(np.max(np.abs(P))), 1e-300)
        for key, sl, block in blocks:
            if np.max(np.abs(P[sl, sl] - block), initial=0.0) > COV_RTOL * scale:
                raise ScenarioError(
                    f"prior.cov: its block [{sl.start}:{sl.stop}, {sl.start}:{sl.stop}] differs from "
                    f"{key}; the joint prior's diagonal blocks are the robot's start.cov and each "
                    "estimated obstacle's cov (it only adds their cross-covariances): make them equal")
        return P

    def _check_memory(self) -> None:
        nz = self.robot.n + sum(ob.state_dim for ob in self.obstacles)
        p = self.robot.p + sum(2 for ob in self.obstacles
                                        if ob.kind == "estimated" and ob.sensor != "none")
        T = self.controller.horizon
        need = planner_reserve_bytes(T, nz, self._face_rows(), p)
        if need > MEMORY_LIMIT_BYTES:
            raise ScenarioError(
                f"controller.horizon: {T} steps per edge need about {need / 2**30:.1f} GiB before "
                f"planning starts (covariance cache and tree, {nz} states), more than the limit "
                f"{MEMORY_LIMIT_BYTES / 2**30:.0f} GiB; use fewer steps per edge (a horizon of "
                f"{int(T * MEMORY_LIMIT_BYTES / need)} or less fits)"
            )

    def _face_rows(self) -> int:
        """Distinct face rows the face statistics keep, roughly: a known obstacle's face per
        distinct normal (on a map the pieces share a few, :class:`ofdr.risk.checker.FaceStatistics`;
        a handful of obstacles, which share nothing, need a few kilobytes either way) and every
        face of the estimated ones."""
        known = [ob.shape.normals for ob in self.obstacles if ob.kind != "estimated"]
        # distinct (x, y) pairs, each read as one complex number (a 1-D sort, not a row sort)
        pairs = np.ascontiguousarray(np.round(np.concatenate(known), 12) + 0.0) if known else np.zeros((0, 2))
        normals = int(np.unique(pairs.view(np.complex128)).shape[0])
        return normals + sum(ob.shape.n_faces for ob in self.obstacles if ob.kind == "estimated")

    def _check_gains(self) -> None:
        """The robot refuses what it cannot plan from (a linear robot: steering gains that overflow)."""
        self.robot.check_start(self.root, self.start_mean, self.controller)

    def _warn_outside(self, stacks: list[PolygonGroup], known: np.ndarray, loose: float) -> None:
        """Warn about obstacles that lie entirely outside the workspace (they still add risk).

        The separating-axis test of :func:`_disjoint` picks the candidates among the known
        obstacles all at once (within ``loose``), then decides for each."""
        ws = self.workspace
        outside = np.zeros(len(self.obstacles), dtype=bool)
        for idx, v, nrm, off in stacks:
            by_ws = np.any(np.min(v @ ws.normals.T - ws.offsets, axis=1) >= -loose, axis=1)
            rel = np.einsum("wa,kfa->kwf", ws.vertices, nrm) - off[:, None, :]
            outside[idx] = by_ws | np.any(np.min(rel, axis=1) >= -loose, axis=1)
        out: list[int] = []
        for i in np.flatnonzero(~known | outside).tolist():
            ob = self.obstacles[i]
            if ob.kind == "known":
                shape = ob.shape.vertices
            elif ob.motion == "static":
                assert ob.mean is not None  # an estimated obstacle (not "known") always has a mean
                shape = ob.shape.vertices + ob.mean[:2]
            else:
                continue  # a moving obstacle may enter later
            if _disjoint(self.workspace, shape, ob.shape):
                out.append(i)
        why = ("the mean path cannot reach {} but {} risk still counts near the boundary (fine for a "
               "wall beyond the boundary, otherwise check {} coordinates)")
        if len(out) <= MAX_OUTSIDE_WARNINGS:
            for i in out:
                warnings.warn(f"obstacles[{i}] ({self.obstacles[i].name}): lies entirely outside the "
                              f"workspace; {why.format('it', 'its', 'its')}", ScenarioWarning, stacklevel=4)
        elif out:  # a map larger than the workspace: one line, not one per piece
            first = ", ".join(f"obstacles[{i}] ({self.obstacles[i].name})" for i in out[:3])
            warnings.warn(f"{len(out)} obstacles lie entirely outside the workspace ({first}, ...); "
                          f"{why.format('them', 'their', 'their')}", ScenarioWarning, stacklevel=4)

    @property
    def position_index(self) -> tuple[int, int]:
        return self.robot.position_index

    @property
    def start_position(self) -> np.ndarray:
        return self.start_mean[list(self.robot.position_index)]

    def replace(self, **changes: Any) -> Scenario:
        """A copy with some fields changed (validated again)."""
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        unknown = sorted(set(changes) - set(d))
        if unknown:
            hint = " (walls is a planner option: ofdr.plan(..., walls=...))" if "walls" in unknown else ""
            raise ScenarioError(f"{unknown[0]}: not a scenario field (fields: {', '.join(d)}){hint}")
        d.update(changes)
        return Scenario(**d)

    def with_map(self, source: object, *, unknown: str = "obstacle", workspace: str = "map") -> Scenario:
        """This scenario in a map: the map's convex pieces become known obstacles ``map1``, ...

        Parameters
        ----------
        source : path, OccupancyGrid or shapely geometry
            As :func:`ofdr.problem.mapinfo.map_pieces` reads it (map_server YAML, GeoJSON, a grid
            from :func:`ofdr.problem.maps.grid_from_array`, shapely (Multi)Polygons).
        unknown : {"obstacle", "free"}
            Occupancy grids: how unknown cells count.
        workspace : {"map", "keep"}
            ``map``: the workspace becomes the map's extent; ``keep``: this scenario's.

        Returns
        -------
        Scenario
            The obstacles are the map's pieces, then this scenario's obstacles that are not map
            pieces (a previous map is replaced).
        """
        if workspace not in ("map", "keep"):
            raise ScenarioError(f"workspace: must be \"map\" (the map's extent) or \"keep\", "
                                f"got {workspace!r}")
        pieces, info = map_pieces(source, unknown)
        own = self.obstacles[self.map.pieces:] if self.map is not None else self.obstacles
        ws = self.workspace
        if workspace == "map":
            xmin, xmax, ymin, ymax = info.extent
            ws = ConvexPolygon.box(xmin, xmax, ymin, ymax, "workspace")
        return self.replace(obstacles=piece_obstacles(pieces) + own, workspace=ws, map=info)

    def to_dict(self) -> dict[str, Any]:
        """Plain, JSON/TOML-serialisable form (the format :func:`scenario_from_dict` reads)."""
        r, c = self.robot, self.controller
        robot_tables = r.to_dict()
        return {
            "name": self.name,
            "description": self.description,
            "root": self.root,
            **robot_tables,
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
            **({"map": self.map.to_dict()} if self.map is not None else {}),
            **({"prior": {"cov": self.prior_cov.tolist()}} if self.prior_cov is not None else {}),
        }


def piece_obstacles(pieces: list[ConvexPolygon]) -> tuple[Obstacle, ...]:
    """Known obstacles ``map1``, ``map2``, ... for a map's pieces."""
    return tuple(Obstacle(p, f"{PIECE_PREFIX}{i + 1}") for i, p in enumerate(pieces))
