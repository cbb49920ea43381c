"""Nonlinear robots: the unicycle and the kinematic bicycle, their sensors and Jacobians.

A :class:`NonlinearRobot` is the robot part of a scenario when ``[robot] model`` is
``"unicycle"`` or ``"bicycle"`` (a :class:`~ofdr.problem.scenario.RobotModel` is the linear one).
Time is discrete with step ``dt`` (forward Euler, as the issue and the authors' follow-ups state
the models):

* unicycle, state ``(px, py, θ)``, input ``(v, ω)``::

      px⁺ = px + dt v cos θ,  py⁺ = py + dt v sin θ,  θ⁺ = θ + dt ω

* kinematic bicycle, state ``(px, py, θ, v)``, input ``(a, δ)``, wheelbase ``L``::

      px⁺ = px + dt v cos θ,  py⁺ = py + dt v sin θ,  θ⁺ = θ + dt v tan δ / L,  v⁺ = v + dt a

plus ``G w``. Sensors, stacked in this order: the position ``(px, py)`` (``position``), the heading
``θ`` (``heading``) and, for every landmark ``ℓ``, its range ``|ℓ − p|`` and bearing
``atan2(ℓy − py, ℓx − px) − θ`` (wrapped to ``[−π, π)``), plus ``H v``.

The model functions are plain-loop kernels (compiled by numba when it is installed) over one
state; :mod:`ofdr.belief.nonlinear` and the Monte Carlo call the same kernels, so the planner and
the check share one implementation of the dynamics and the sensors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from ofdr.errors import ScenarioError
from ofdr.problem.checks import MAX_MAGNITUDE, MIN_DT, as_matrix, as_real, check_covariance
from ofdr.risk._jit import njit

#: Kernel codes of the models (``LINEAR`` runs a linear robot through the nonlinear path).
LINEAR, UNICYCLE, BICYCLE = 0, 1, 2
MODELS = {"unicycle": UNICYCLE, "bicycle": BICYCLE}
STATE_NAMES = {"unicycle": ("px", "py", "theta"), "bicycle": ("px", "py", "theta", "v")}
INPUT_NAMES = {"unicycle": ("v", "omega"), "bicycle": ("a", "delta")}
#: Steering angles at or beyond this are refused (tan δ is unbounded at π/2).
MAX_STEER = 1.4


@njit
def wrap_angle(a: float) -> float:
    """``a`` wrapped to ``[−π, π)``."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@njit
def robot_step(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, x: np.ndarray, u: np.ndarray,
               out: np.ndarray) -> None:
    """One step of the robot's mean dynamics, ``out = f(x, u)`` (no noise).

    Parameters
    ----------
    code : int
        :data:`LINEAR`, :data:`UNICYCLE` or :data:`BICYCLE`.
    fp : numpy.ndarray, shape (2,)
        ``(dt, wheelbase)``.
    A, B : numpy.ndarray, shapes (n, n), (n, m)
        The linear robot's matrices (read only when ``code == LINEAR``).
    x : numpy.ndarray, shape (n,)
    u : numpy.ndarray, shape (m,)
    out : numpy.ndarray, shape (n,)
    """
    dt = fp[0]
    if code == UNICYCLE:
        c, s = math.cos(x[2]), math.sin(x[2])
        out[0] = x[0] + dt * u[0] * c
        out[1] = x[1] + dt * u[0] * s
        out[2] = x[2] + dt * u[1]
    elif code == BICYCLE:
        c, s = math.cos(x[2]), math.sin(x[2])
        v = x[3]
        out[0] = x[0] + dt * v * c
        out[1] = x[1] + dt * v * s
        out[2] = x[2] + dt * v * math.tan(u[1]) / fp[1]
        out[3] = v + dt * u[0]
    elif code == LINEAR:
        n, m = A.shape[0], B.shape[1]
        for i in range(n):
            acc = 0.0
            for j in range(n):
                acc += A[i, j] * x[j]
            for j in range(m):
                acc += B[i, j] * u[j]
            out[i] = acc
    else:  # a model added to MODELS without its branch here: an error, not another robot's motion
        raise ValueError("robot_step: unknown robot code (add the model's branch)")


@njit
def robot_jacobians(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, x: np.ndarray, u: np.ndarray,
                    Ax: np.ndarray, Bu: np.ndarray) -> None:
    """``Ax = ∂f/∂x`` (n, n) and ``Bu = ∂f/∂u`` (n, m) at ``(x, u)``, written in place."""
    dt = fp[0]
    n, m = Ax.shape[0], Bu.shape[1]
    # Plain loops, not slice assignments: at these sizes numba's slices cost more than the values.
    if code == LINEAR:
        for i in range(n):
            for j in range(n):
                Ax[i, j] = A[i, j]
            for j in range(m):
                Bu[i, j] = B[i, j]
        return
    for i in range(n):
        for j in range(n):
            Ax[i, j] = 1.0 if i == j else 0.0
        for j in range(m):
            Bu[i, j] = 0.0
    c, s = math.cos(x[2]), math.sin(x[2])
    if code == UNICYCLE:
        Ax[0, 2] = -dt * u[0] * s
        Ax[1, 2] = dt * u[0] * c
        Bu[0, 0] = dt * c
        Bu[1, 0] = dt * s
        Bu[2, 1] = dt
    elif code == BICYCLE:
        v, L = x[3], fp[1]
        t = math.tan(u[1])
        Ax[0, 2] = -dt * v * s
        Ax[0, 3] = dt * c
        Ax[1, 2] = dt * v * c
        Ax[1, 3] = dt * s
        Ax[2, 3] = dt * t / L
        Bu[3, 0] = dt
        Bu[2, 1] = dt * v * (1.0 + t * t) / L
    else:
        raise ValueError("robot_jacobians: unknown robot code (add the model's branch)")


@njit
def robot_measure(code: int, ip: np.ndarray, C: np.ndarray, landmarks: np.ndarray, x: np.ndarray,
                  out: np.ndarray) -> None:
    """The robot's sensor rows ``out (p_r,) = h(x)``.

    ``ip = (position, heading)`` flags (0/1) for the nonlinear models; a linear robot reads
    ``C (p_r, n)``.
    """
    if code == LINEAR:
        for i in range(C.shape[0]):
            acc = 0.0
            for j in range(C.shape[1]):
                acc += C[i, j] * x[j]
            out[i] = acc
        return
    k = 0
    if ip[0]:
        out[0] = x[0]
        out[1] = x[1]
        k = 2
    if ip[1]:
        out[k] = x[2]
        k += 1
    for i in range(landmarks.shape[0]):
        dx, dy = landmarks[i, 0] - x[0], landmarks[i, 1] - x[1]
        out[k] = math.sqrt(dx * dx + dy * dy)
        out[k + 1] = wrap_angle(math.atan2(dy, dx) - x[2])
        k += 2


@njit
def robot_measure_jacobian(code: int, ip: np.ndarray, C: np.ndarray, landmarks: np.ndarray, x: np.ndarray,
                           out: np.ndarray) -> None:
    """``out (p_r, n) = ∂h/∂x`` at ``x``."""
    if code == LINEAR:
        for i in range(out.shape[0]):
            for j in range(out.shape[1]):
                out[i, j] = C[i, j]
        return
    for i in range(out.shape[0]):
        for j in range(out.shape[1]):
            out[i, j] = 0.0
    k = 0
    if ip[0]:
        out[0, 0] = 1.0
        out[1, 1] = 1.0
        k = 2
    if ip[1]:
        out[k, 2] = 1.0
        k += 1
    for i in range(landmarks.shape[0]):
        dx, dy = landmarks[i, 0] - x[0], landmarks[i, 1] - x[1]
        r2 = max(dx * dx + dy * dy, 1e-24)
        r = math.sqrt(r2)
        out[k, 0] = -dx / r
        out[k, 1] = -dy / r
        out[k + 1, 0] = dy / r2
        out[k + 1, 1] = -dx / r2
        out[k + 1, 2] = -1.0
        k += 2


def _limit(name: str, value: object) -> float:
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | float | np.floating | np.integer):
        raise ScenarioError(f"robot.{name}: expected a positive number, or \"inf\" for no limit, "
                            f"got {value!r}")
    v = float(value)
    if not v > 0:
        raise ScenarioError(f"robot.{name}: must be a positive number (\"inf\" for no limit), got {value!r}")
    return v


#: Parameters of one model only (given to the other, they would be silently meaningless).
MODEL_PARAMETERS = {"unicycle": ("v_max", "omega_max"), "bicycle": ("wheelbase", "a_max", "delta_max")}


@dataclass(frozen=True, eq=False)
class NonlinearRobot:
    """A unicycle or kinematic bicycle with position, heading and range–bearing sensors.

    Attributes
    ----------
    model : {"unicycle", "bicycle"}
    G : numpy.ndarray, shape (n, q)
        How the process noise enters the state (``n = 3`` unicycle, ``4`` bicycle).
    W : numpy.ndarray, shape (q, q)
    V : numpy.ndarray, shape (r, r)
        Measurement noise covariance, rows in sensor order (position x, y; heading; per landmark
        range, bearing).
    H : numpy.ndarray, shape (p, r), optional
        How the measurement noise enters (identity when not given).
    dt : float
    wheelbase : float
        ``L`` of the bicycle (ignored for the unicycle).
    v_max, omega_max : float
        Unicycle input limits ``|v| <= v_max``, ``|ω| <= omega_max`` (``inf``: none).
    a_max, delta_max : float
        Bicycle input limits ``|a| <= a_max``, ``|δ| <= delta_max`` (``delta_max < 1.4`` rad).
    position, heading : bool
        Which direct sensors are on.
    landmarks : numpy.ndarray, shape (k, 2)
        Positions of the landmarks measured by range and bearing.
    """

    model: str
    G: np.ndarray
    W: np.ndarray
    V: np.ndarray
    H: np.ndarray | None = None
    dt: float = 0.1
    wheelbase: float = 0.3
    v_max: float = math.inf
    omega_max: float = math.inf
    a_max: float = math.inf
    delta_max: float = 1.0
    position: bool = True
    heading: bool = False
    landmarks: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    position_index: tuple[int, int] = (0, 1)

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            hint = (" (a linear robot is a RobotModel: give robot.A and robot.B instead of a model)"
                    if self.model == "linear" else "")
            raise ScenarioError(f"robot.model: a nonlinear robot is one of {', '.join(MODELS)}, "
                                f"got {self.model!r}{hint}")
        defaults = {f.name: f.default for f in fields(self)}
        for other, names in MODEL_PARAMETERS.items():
            if other == self.model:
                continue
            for name in names:
                v = getattr(self, name)
                if not (v is defaults[name] or (isinstance(v, float) and v == defaults[name])):
                    mine = ", ".join(MODEL_PARAMETERS[self.model])
                    raise ScenarioError(f"robot.{name}: not a parameter of a {self.model} (a {other}'s); "
                                        f"the {self.model}'s are {mine}")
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
        dt = as_real("robot.dt", self.dt)
        if not (np.isfinite(dt) and 0 < dt <= MAX_MAGNITUDE):
            raise ScenarioError(f"robot.dt: must be a positive number of seconds, got {self.dt}")
        if dt < MIN_DT:
            raise ScenarioError(f"robot.dt: {self.dt:g} s is below {MIN_DT:g} s (a microsecond), not a "
                                "time step a robot is controlled at; give dt in seconds (e.g. 0.1)")
        for name in ("v_max", "omega_max", "a_max"):
            object.__setattr__(self, name, _limit(name, getattr(self, name)))
        d = _limit("delta_max", self.delta_max)
        if self.model == "bicycle" and d >= MAX_STEER:
            raise ScenarioError(f"robot.delta_max: must be below {MAX_STEER} rad (tan δ is unbounded at "
                                f"π/2), got {self.delta_max!r}")
        L = as_real("robot.wheelbase", self.wheelbase)
        if not (np.isfinite(L) and L > 0):
            raise ScenarioError(f"robot.wheelbase: must be a positive length, got {self.wheelbase!r}")
        for k, v in dict(G=G, W=W, V=V, H=H, landmarks=lm, dt=dt, wheelbase=L, delta_max=d,
                         position=bool(self.position), heading=bool(self.heading),
                         position_index=(0, 1)).items():
            object.__setattr__(self, k, v)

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
    def code(self) -> int:
        return MODELS[self.model]

    @property
    def n(self) -> int:
        return len(STATE_NAMES[self.model])

    @property
    def m(self) -> int:
        return 2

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
    def input_high(self) -> np.ndarray:
        if self.model == "unicycle":
            return np.array([self.v_max, self.omega_max])
        if self.model == "bicycle":
            return np.array([self.a_max, self.delta_max])
        raise AssertionError(f"input_high: no limits for model {self.model!r} (add its branch)")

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
    def fp(self) -> np.ndarray:
        """``(dt, wheelbase)`` for the kernels."""
        return np.array([self.dt, self.wheelbase])

    @property
    def ip(self) -> np.ndarray:
        """``(position, heading)`` sensor flags for the kernels."""
        return np.array([int(self.position), int(self.heading)], dtype=np.int64)

    # Plain-array forms of the kernels (one state), for tests, checks and the linearisation at the start.
    def f(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``f(x, u)``, shape (n,)."""
        out = np.empty(self.n)
        robot_step(self.code, self.fp, _NO_A, _NO_B, np.asarray(x, float), np.asarray(u, float), out)
        return out

    def jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(∂f/∂x (n, n), ∂f/∂u (n, m))`` at ``(x, u)``."""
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

    def to_dict(self) -> dict[str, Any]:
        """The ``[robot]``, ``[sensor]`` and ``[noise]`` entries of a scenario document."""
        robot: dict[str, Any] = {"model": self.model, "dt": self.dt, "G": self.G.tolist()}
        if self.model == "unicycle":
            robot.update(v_max=_finite(self.v_max), omega_max=_finite(self.omega_max))
        elif self.model == "bicycle":
            robot.update(wheelbase=self.wheelbase, a_max=_finite(self.a_max), delta_max=self.delta_max)
        else:
            raise AssertionError(f"to_dict: no parameters for model {self.model!r} (add its branch)")
        sensor: dict[str, Any] = {"position": self.position, "heading": self.heading,
                                  "landmarks": [{"x": float(a), "y": float(b)} for a, b in self.landmarks]}
        assert self.H is not None
        if not np.array_equal(self.H, np.eye(self.p)):
            sensor["H"] = self.H.tolist()
        return {"robot": robot, "sensor": sensor, "noise": {"W": self.W.tolist(), "V": self.V.tolist()}}


def _finite(v: float) -> float | str:
    """A limit for TOML/JSON (no infinity there): ``"inf"`` for no limit."""
    return "inf" if math.isinf(v) else v


_NO_A = np.zeros((0, 0))
_NO_B = np.zeros((0, 0))
_NO_C = np.zeros((0, 0))


def _limit_value(name: str, value: object) -> object:
    """A limit as written in TOML/JSON: a number, or ``"inf"``/``"none"`` for no limit."""
    if isinstance(value, str):
        if value.strip().lower() in ("inf", "none"):
            return math.inf
        raise ScenarioError(f"robot.{name}: expected a positive number, or \"inf\" for no limit, "
                            f"got {value!r}")
    return value


NONLINEAR_ROBOT_KEYS = ("model", "dt", "G", "wheelbase", "v_max", "omega_max", "a_max", "delta_max")
NONLINEAR_SENSOR_KEYS = ("position", "heading", "landmarks", "H")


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
    for table, keys, label in ((robot, NONLINEAR_ROBOT_KEYS, "robot"),
                               (sensor, NONLINEAR_SENSOR_KEYS, "sensor"),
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
    if model in MODEL_PARAMETERS:
        for other, names in MODEL_PARAMETERS.items():
            for name in names:
                if other != model and name in robot:
                    mine = ", ".join(MODEL_PARAMETERS[model])
                    raise ScenarioError(f"robot.{name}: not a parameter of a {model} (a {other}'s); "
                                        f"the {model}'s are {mine}")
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
    kw: dict[str, Any] = {k: _limit_value(k, robot[k]) for k in ("v_max", "omega_max", "a_max", "delta_max")
                          if k in robot}
    for k in ("dt", "wheelbase"):
        if k in robot:
            kw[k] = robot[k]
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
    return NonlinearRobot(
        model=robot.get("model", ""), G=G, W=W, V=V, H=H,
        position=sensor.get("position", True), heading=sensor.get("heading", False),
        landmarks=np.array(pts, dtype=float).reshape(-1, 2), **kw,
    )
