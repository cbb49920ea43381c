"""Nonlinear robots: what every model shares (noise, sensors, checks, tables) and the registry.

A model is a subclass of :class:`NonlinearRobot` in a module of its own (``unicycle.py``,
``bicycle.py``, ``diffdrive.py``) that names itself (``model``, ``code``, ``state_names``,
``input_names``, ``parameters``), checks its own parameters, gives its input limits and the
kernels' parameter vector ``fp``, and is registered with :func:`register_model`. Its compiled
step, Jacobians and first guess are joined to the others in :mod:`ofdr.problem.robots.kernels`.
Time is discrete with step ``dt`` (forward Euler), plus ``G w``; the state starts
``(px, py, θ)`` (the sensors of :mod:`ofdr.problem.robots.sensors` read those).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, TypeVar

import numpy as np

from ofdr.errors import ScenarioError
from ofdr.problem.checks import MAX_MAGNITUDE, as_matrix, as_real, check_covariance, check_dt
from ofdr.problem.robots.base import Robot
from ofdr.problem.robots.sensors import robot_measure, robot_measure_jacobian
from ofdr.risk._jit import njit_inline, njit_leaf

#: The registered models by ``[robot] model`` name (:func:`register_model`).
MODELS: dict[str, type[NonlinearRobot]] = {}

_R = TypeVar("_R", bound="type[NonlinearRobot]")


def register_model(cls: _R) -> _R:
    """Class decorator: make a :class:`NonlinearRobot` subclass a ``[robot] model``."""
    for name in ("model", "code", "state_names", "input_names", "parameters"):
        if name not in cls.__dict__:
            raise TypeError(f"register_model: {cls.__name__} must set {name}")
    if cls.model in MODELS or cls.code in {c.code for c in MODELS.values()} or cls.code == 0:
        raise TypeError(f"register_model: {cls.__name__}: model name {cls.model!r} or code {cls.code} "
                        "is taken (0 is the linear robot)")
    MODELS[cls.model] = cls
    _check_keywords(cls)
    # In code order, whatever the import order (messages and documents list them so).
    ordered = sorted(MODELS.items(), key=lambda kv: kv[1].code)
    MODELS.clear()
    MODELS.update(ordered)
    return cls


def _check_keywords(cls: type[NonlinearRobot]) -> None:
    """Make ``cls(...)`` refuse an unknown keyword with a :class:`ScenarioError` naming it and the
    model's parameters (``DiffDrive(v_max=1.0)``), not the dataclass's bare ``TypeError``."""
    init = cls.__init__
    known = {f.name for f in fields(cls) if f.init}

    @functools.wraps(init)
    def __init__(self: NonlinearRobot, *args: Any, **kwargs: Any) -> None:
        extra = sorted(set(kwargs) - known)
        if extra:
            _foreign_parameters(cls.model, extra)  # another model's parameter: said so
            raise ScenarioError(f"robot.{extra[0]}: unknown parameter of a {cls.model} robot "
                                f"(its own: {', '.join(cls.parameters)}; every model's: "
                                f"{', '.join(sorted(known - set(cls.parameters)))})")
        init(self, *args, **kwargs)

    cls.__init__ = __init__  # type: ignore[method-assign]


def limit(name: str, value: object) -> float:
    """An input limit: a positive number (``inf``: none)."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | float | np.floating | np.integer):
        raise ScenarioError(f"robot.{name}: expected a positive number, or \"inf\" for no limit, "
                            f"got {value!r}")
    v = float(value)
    if not v > 0:
        raise ScenarioError(f"robot.{name}: must be a positive number (\"inf\" for no limit), got {value!r}")
    return v


def length(name: str, value: object) -> float:
    """A positive finite length (a wheelbase, a wheel radius, a track)."""
    v = as_real(f"robot.{name}", value)
    if not (np.isfinite(v) and 0 < v <= MAX_MAGNITUDE):
        raise ScenarioError(f"robot.{name}: must be a positive length, got {value!r}")
    return v


@njit_inline
def clip(a: float, lo: float, hi: float) -> float:
    """``a`` clipped to ``[lo, hi]``."""
    return lo if a < lo else (hi if a > hi else a)


@njit_leaf
def reset_jacobians(Ax: np.ndarray, Bu: np.ndarray) -> None:
    """``Ax = I`` (n, n), ``Bu = 0`` (n, m), in plain loops (at these sizes numba's slices cost
    more than the values); a model's ``jacobians`` then writes its non-trivial entries."""
    n, m = Ax.shape[0], Bu.shape[1]
    for i in range(n):
        for j in range(n):
            Ax[i, j] = 1.0 if i == j else 0.0
        for j in range(m):
            Bu[i, j] = 0.0


def finite_or_inf(v: float) -> float | str:
    """A limit for TOML/JSON (no infinity there): ``"inf"`` for no limit."""
    return "inf" if math.isinf(v) else v


@dataclass(frozen=True, eq=False)
class NonlinearRobot(Robot):
    """A nonlinear model with position, heading and range–bearing sensors (an abstract base:
    construct a model, e.g. :class:`~ofdr.problem.robots.unicycle.Unicycle`, or call
    :func:`nonlinear_robot` with the model's name).

    Attributes
    ----------
    G : numpy.ndarray, shape (n, q)
        How the process noise enters the state.
    W : numpy.ndarray, shape (q, q)
    V : numpy.ndarray, shape (r, r)
        Measurement noise covariance, rows in sensor order (position x, y; heading; per landmark
        range, bearing).
    H : numpy.ndarray, shape (p, r), optional
        How the measurement noise enters (identity when not given).
    dt : float
    position, heading : bool
        Which direct sensors are on.
    landmarks : numpy.ndarray, shape (k, 2)
        Positions of the landmarks measured by range and bearing.

    A model adds its own parameters as fields (named in ``parameters``).
    """

    model: ClassVar[str]
    code: ClassVar[int]
    #: State and input names, in order (the state starts ``px, py, theta``).
    state_names: ClassVar[tuple[str, ...]]
    input_names: ClassVar[tuple[str, ...]]
    #: The model's own ``[robot]`` keys, in the order :meth:`to_dict` writes them.
    parameters: ClassVar[tuple[str, ...]]

    G: np.ndarray
    W: np.ndarray
    V: np.ndarray
    H: np.ndarray | None = None
    dt: float = 0.1
    position: bool = True
    heading: bool = False
    landmarks: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    position_index: tuple[int, int] = (0, 1)

    def __post_init__(self) -> None:
        if type(self) not in MODELS.values():
            raise ScenarioError(f"robot.model: {type(self).__name__} is not a registered model; use one of "
                                f"{', '.join(MODELS)} (ofdr.problem.robots.nonlinear_robot)")
        n = self.n
        G = as_matrix("robot.G", self.G, (n, None))
        W = check_covariance("noise.W", self.W, G.shape[1])
        for flag in ("position", "heading"):
            if not isinstance(getattr(self, flag), bool | np.bool_):
                raise ScenarioError(f"sensor.{flag}: expected true or false, got {getattr(self, flag)!r}")
        lm = np.asarray(self.landmarks, dtype=float).reshape(-1, 2) if np.size(self.landmarks) \
            else np.zeros((0, 2))
        if not np.all(np.isfinite(lm)) or (lm.size and np.abs(lm).max() > MAX_MAGNITUDE):
            raise ScenarioError("sensor.landmarks: coordinates must be finite numbers")
        p = 2 * int(bool(self.position)) + int(bool(self.heading)) + 2 * lm.shape[0]
        if p == 0:
            raise ScenarioError("sensor: the robot has no sensor; set sensor.position = true, "
                                "sensor.heading = true or give [[sensor.landmarks]]")
        H = np.eye(p) if self.H is None else as_matrix("sensor.H", self.H, (p, None))
        V = check_covariance("noise.V", self.V, H.shape[1])
        HVH = H @ V @ H.T
        if np.min(np.linalg.eigvalsh(HVH)) <= 1e-12 * max(np.abs(HVH).max(), 1e-300):
            raise ScenarioError(
                f"noise.V: the measurement noise covariance H V H^T is singular; the {p} sensor rows "
                f"({', '.join(self.measurement_names(p, lm.shape[0]))}) each need some noise")
        dt = check_dt(self.dt)
        for k, v in {**self.checked_parameters(), **dict(
                G=G, W=W, V=V, H=H, landmarks=lm, dt=dt, position=bool(self.position),
                heading=bool(self.heading), position_index=(0, 1))}.items():
            object.__setattr__(self, k, v)

    # What a model defines -------------------------------------------------------------------
    def checked_parameters(self) -> dict[str, Any]:
        """The model's parameters, checked (a :class:`ScenarioError` naming ``robot.<key>``)."""
        raise NotImplementedError

    @property
    def input_high(self) -> np.ndarray:
        """Input limits ``|u_i| <= input_high[i]`` (``inf``: none), shape (m,)."""
        raise NotImplementedError

    @property
    def fp(self) -> np.ndarray:
        """The kernels' parameter vector ``(dt, ...)`` (what the model's step reads)."""
        raise NotImplementedError

    def check_start(self, root: str, start_mean: np.ndarray, controller: Any) -> None:
        """Nothing to refuse by default (a model overrides it, e.g. a car that must start at rest)."""

    # Shared ---------------------------------------------------------------------------------
    @staticmethod
    def measurement_names(p: int, n_landmarks: int) -> list[str]:
        names = []
        if p - 2 * n_landmarks >= 2:
            names += ["x", "y"]
        if (p - 2 * n_landmarks) % 2 == 1:
            names.append("heading")
        for i in range(n_landmarks):
            names += [f"range {i + 1}", f"bearing {i + 1}"]
        return names

    @property
    def n(self) -> int:
        return len(self.state_names)

    @property
    def m(self) -> int:
        return len(self.input_names)

    @property
    def p(self) -> int:
        """Number of sensor rows."""
        return 2 * int(self.position) + int(self.heading) + 2 * int(self.landmarks.shape[0])

    @property
    def heading_index(self) -> int:
        return 2

    @property
    def input_low(self) -> np.ndarray:
        return -self.input_high

    @property
    def angle_rows(self) -> np.ndarray:
        """Which sensor rows are angles (wrapped when compared), shape (p,) bool."""
        out = np.zeros(self.p, dtype=bool)
        k = 2 * int(self.position)
        if self.heading:
            out[k] = True
            k += 1
        out[k + 1 :: 2] = True
        return out

    @property
    def ip(self) -> np.ndarray:
        """``(position, heading)`` sensor flags for the kernels."""
        return np.array([int(self.position), int(self.heading)], dtype=np.int64)

    @property
    def nonlinear(self) -> NonlinearRobot:
        return self

    def linearised(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        A, B = self.jacobians(x, np.zeros(self.m))
        return A, B, self.measure_jacobian(x)

    def nearest_metric(self, controller: Any) -> np.ndarray:
        """The position block of the terminal weight (heading and speed are not sampled, so they do
        not enter the distance to a sample)."""
        metric = np.zeros((self.n, self.n))
        pos = list(self.position_index)
        metric[np.ix_(pos, pos)] = controller.QT[np.ix_(pos, pos)]
        return metric

    def observability_warning(self) -> str | None:
        if not self.position and self.landmarks.shape[0] < 2:
            return ("sensor: the robot measures neither its position nor two or more landmarks, so its "
                    "position uncertainty only grows and cc/dr plans will stall after a few edges; set "
                    "sensor.position = true or give landmarks")
        return None

    # Plain-array forms of the kernels (one state), for tests, checks and the linearisation at the start.
    def f(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``f(x, u)``, shape (n,)."""
        from ofdr.problem.robots.kernels import robot_step  # lazy: kernels imports every model

        out = np.empty(self.n)
        robot_step(self.code, self.fp, _NO_A, _NO_B, np.asarray(x, float), np.asarray(u, float), out)
        return out

    def jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(∂f/∂x (n, n), ∂f/∂u (n, m))`` at ``(x, u)``."""
        from ofdr.problem.robots.kernels import robot_jacobians  # lazy: kernels imports every model

        Ax, Bu = np.empty((self.n, self.n)), np.empty((self.n, self.m))
        robot_jacobians(self.code, self.fp, _NO_A, _NO_B, np.asarray(x, float), np.asarray(u, float), Ax, Bu)
        return Ax, Bu

    def h(self, x: np.ndarray) -> np.ndarray:
        """Sensor rows ``h(x)``, shape (p,)."""
        out = np.empty(self.p)
        robot_measure(self.code, self.ip, _NO_C, self.landmarks, np.asarray(x, float), out)
        return out

    def measure_jacobian(self, x: np.ndarray) -> np.ndarray:
        """``∂h/∂x``, shape (p, n)."""
        out = np.empty((self.p, self.n))
        robot_measure_jacobian(self.code, self.ip, _NO_C, self.landmarks, np.asarray(x, float), out)
        return out

    def parameter_dict(self) -> dict[str, Any]:
        """The model's ``[robot]`` keys as TOML/JSON values (``"inf"`` for no limit)."""
        return {k: finite_or_inf(getattr(self, k)) for k in self.parameters}

    def to_dict(self) -> dict[str, Any]:
        """The ``[robot]``, ``[sensor]`` and ``[noise]`` entries of a scenario document."""
        robot: dict[str, Any] = {"model": self.model, "dt": self.dt, "G": self.G.tolist(),
                                 **self.parameter_dict()}
        sensor: dict[str, Any] = {"position": self.position, "heading": self.heading,
                                  "landmarks": [{"x": float(a), "y": float(b)} for a, b in self.landmarks]}
        assert self.H is not None
        if not np.array_equal(self.H, np.eye(self.p)):
            sensor["H"] = self.H.tolist()
        return {"robot": robot, "sensor": sensor, "noise": {"W": self.W.tolist(), "V": self.V.tolist()}}


_NO_A = np.zeros((0, 0))
_NO_B = np.zeros((0, 0))
_NO_C = np.zeros((0, 0))

#: Keys every nonlinear model's tables take (besides the model's own ``parameters``).
COMMON_ROBOT_KEYS = ("model", "dt", "G")
NONLINEAR_SENSOR_KEYS = ("position", "heading", "landmarks", "H")


def model_class(model: object) -> type[NonlinearRobot]:
    """The registered model of that name (a :class:`ScenarioError` naming ``robot.model``)."""
    if isinstance(model, str) and model in MODELS:
        return MODELS[model]
    hint = (" (a linear robot is a RobotModel: give robot.A and robot.B instead of a model)"
            if model == "linear" else "")
    raise ScenarioError(f"robot.model: a nonlinear robot is one of {', '.join(MODELS)}, "
                        f"got {model!r}{hint}")


def _foreign_parameters(model: str, keys: Any) -> None:
    """Refuse another model's parameter by name (given to this one it would mean nothing)."""
    mine = MODELS[model].parameters
    for other, cls in MODELS.items():
        for name in cls.parameters:
            if other != model and name in keys and name not in mine:
                raise ScenarioError(f"robot.{name}: not a parameter of a {model} (a {other}'s); "
                                    f"the {model}'s are {', '.join(mine)}")


def nonlinear_robot(model: str, **kwargs: Any) -> NonlinearRobot:
    """The registered model ``model`` with these fields (e.g. ``nonlinear_robot("unicycle",
    G=..., W=..., V=..., v_max=0.6)``); another model's parameter is refused by name."""
    cls = model_class(model)
    _foreign_parameters(model, kwargs)
    allowed = {f.name for f in fields(cls)}
    extra = sorted(set(kwargs) - allowed)
    if extra:
        raise ScenarioError(f"robot.{extra[0]}: unknown parameter of a {model} robot "
                            f"(its own: {', '.join(cls.parameters)})")
    return cls(**kwargs)


def _limit_value(name: str, value: object) -> object:
    """A limit as written in TOML/JSON: a number, or ``"inf"``/``"none"`` for no limit."""
    if isinstance(value, str):
        if value.strip().lower() in ("inf", "none"):
            return math.inf
        raise ScenarioError(f"robot.{name}: expected a positive number, or \"inf\" for no limit, "
                            f"got {value!r}")
    return value


def nonlinear_robot_from_dict(data: Any) -> NonlinearRobot:
    """The robot of :meth:`NonlinearRobot.to_dict` (``{"robot": ..., "sensor": ..., "noise": ...}``).

    Raises
    ------
    ScenarioError
        Naming the key that is wrong (unknown keys included).
    """
    if not isinstance(data, dict):
        raise ScenarioError(f"robot: expected a table, got {data!r}")
    robot, sensor, noise = (data.get(k, {}) for k in ("robot", "sensor", "noise"))
    model = robot.get("model", "") if isinstance(robot, dict) else ""
    robot_keys = COMMON_ROBOT_KEYS + tuple(dict.fromkeys(k for c in MODELS.values() for k in c.parameters))
    for table, keys, label in ((robot, robot_keys, "robot"), (sensor, NONLINEAR_SENSOR_KEYS, "sensor"),
                               (noise, ("W", "V"), "noise")):
        if not isinstance(table, dict):
            raise ScenarioError(f"{label}: expected a table, got {table!r}")
        extra = sorted(set(table) - set(keys))
        if extra:
            hint = (" (a nonlinear robot has no A/B matrices: its model gives them)" if label == "robot"
                    and extra[0] in ("A", "B") else " (a nonlinear robot's sensors are position, heading and "
                    "landmarks)" if label == "sensor" and extra[0] == "C" else "")
            kind = robot.get("model", "nonlinear")
            raise ScenarioError(f"{label}.{extra[0]}: unknown key for a {kind} robot "
                                f"(keys: {', '.join(keys)}){hint}")
    for key, label in (("G", "robot.G"), ("W", "noise.W"), ("V", "noise.V")):
        table = robot if label.startswith("robot") else noise
        if key not in table:
            raise ScenarioError(f"{label}: required key is missing")
    cls = model_class(model)
    _foreign_parameters(model, robot)
    landmarks = sensor.get("landmarks", [])
    how = "write each as a [[sensor.landmarks]] table with x = ... and y = ..."
    if not isinstance(landmarks, list):
        raise ScenarioError(f"sensor.landmarks: expected a list of tables; {how}")
    for flag in ("position", "heading"):
        if flag in sensor and not isinstance(sensor[flag], bool):
            raise ScenarioError(f"sensor.{flag}: expected true or false, got {sensor[flag]!r}")
    pts = []
    for i, lm in enumerate(landmarks):
        if not (isinstance(lm, dict) and set(lm) == {"x", "y"}):
            raise ScenarioError(f"sensor.landmarks[{i}]: expected a table with x and y, got {lm!r}; {how}")
        pts.append([as_real(f"sensor.landmarks[{i}].{c}", lm[c]) for c in ("x", "y")])
    kw: dict[str, Any] = {k: _limit_value(k, robot[k]) for k in cls.parameters if k in robot}
    if "dt" in robot:
        kw["dt"] = robot["dt"]
    mats: dict[str, np.ndarray | None] = {}
    for label, table, key in (("robot.G", robot, "G"), ("noise.W", noise, "W"), ("noise.V", noise, "V"),
                              ("sensor.H", sensor, "H")):
        if table.get(key) is None:
            mats[key] = None
            continue
        try:
            mats[key] = np.asarray(table[key], dtype=float)
        except (TypeError, ValueError):
            raise ScenarioError(f"{label}: expected a numeric matrix (a list of equally long rows of "
                                "numbers)") from None
    G, W, V, H = mats["G"], mats["W"], mats["V"], mats["H"]
    assert G is not None and W is not None and V is not None  # required keys, checked above
    return cls(G=G, W=W, V=V, H=H, position=sensor.get("position", True),
               heading=sensor.get("heading", False),
               landmarks=np.array(pts, dtype=float).reshape(-1, 2), **kw)
