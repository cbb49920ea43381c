"""Fly an ofdr plan's controller on a differential-drive robot simulated by MuJoCo.

The plan's controller (:class:`ofdr.controller.Controller`: the Kalman filter and LQR policy that
the plan exports) runs unchanged; what changes is the truth. Instead of ofdr's own discrete model
(:mod:`ofdr.montecarlo.flight`), the robot is a rigid body with two velocity-servoed wheels on a
floor with friction (``diffdrive.xml``), integrated at a fine physics step, and the controller sees
only what MuJoCo's sensors report plus the plan's measurement noise.

Two kinds of plan can be flown:

``unicycle`` (state ``(px, py, θ)``, input ``(v, ω)``, the ``unicycle`` scenario)
    The tracked point is the axle midpoint; ``(v, ω)`` becomes wheel speed targets
    ``ω_L,R = (v ∓ ω b/2) / r``, held for the plan step (``b`` the track width, ``r`` the wheel
    radius the bridge believes).

``double-integrator`` (state ``(px, py, vx, vy)``, input the acceleration ``(ax, ay)``: ``paper``)
    A diff-drive cannot accelerate sideways, but a point ``P`` at distance ``ℓ`` ahead of the axle
    can move in any direction: ``Ṗ = R(θ) [v, ℓω]ᵀ`` is invertible for ``ℓ > 0`` (the "hand
    position" feedback linearisation). The tracked and measured point is ``P``. The low-level loop
    (every ``servo_dt``, faster than the plan) integrates the commanded acceleration into a
    reference velocity of ``P`` (started at the velocity the robot starts with), inverts ``P``'s
    kinematics at the current heading (the chassis orientation sensor: an onboard IMU) and sets
    the wheel speed targets. The reference is integrated continuously rather than restarted from
    the encoders each step: after a wheel slips the encoders overstate the speed, while the
    servos bring the true speed back to the reference once the wheels grip again.

What the plan's model has and MuJoCo reproduces: the kinematics of the tracked point, additive
process noise of the modelled covariance (see ``disturbance`` below), position (and heading)
measurements with exactly the plan's noise covariance ``V``, the input limits (as wheel speed
limits). What MuJoCo has that the model does not (the mismatch this bridge exists to measure): the
wheel servos' lag and torque limit, wheel slip when a commanded acceleration exceeds the tyres'
grip (the paper's plans ask for up to 11 m/s² at the start of some edges, above ``μ g``), the
creep of the soft friction contacts, the chassis' inertia and pitching, a continuous-time truth
against the plan's forward-Euler step (unicycle), the low-level loop's sampling, and for the double
integrator that ``P``'s velocity is the servos' output rather than a free state: an external force
is resisted by the wheels instead of being integrated. Not modelled in MuJoCo either: bumps,
uneven floors, sensor latency or bias, actuator noise; the heading the offset-point inversion uses
is MuJoCo's exact orientation (an ideal IMU). The obstacles are the plan's polygons (MuJoCo keeps
mesh vertices in single precision, ~1e-7 m) and, by default, do not collide: the risk event is the
tracked point inside a polygon, as ``ofdr validate`` counts it, computed on the plan's own faces.

Process noise (``disturbance``):

``force`` (default)
    A random external force on the chassis each plan step with the modelled covariance: for the
    double integrator (``G = B`` on ``paper``) ``w`` is an acceleration and the force is
    ``mass × w`` at ``P`` for the whole step (what a free body needs to receive exactly the
    modelled ``G w``); for the unicycle (``G = I``) ``w`` is a displacement per step and the force
    is a push and pull of the same size (``± 4 m δ / dt²``, first and second half of the step; a
    torque ``± 4 I_zz δθ / dt²`` for the heading), which moves a free body by ``δ`` and leaves it at
    rest. The wheels are not free: their grip and servos resist. Measured
    (``benchmarks/bench_mujoco.py``, 1000 episodes): on the double integrator the force adds about
    0.6–0.9 of the modelled standard deviation to the one-step residuals but the servos undo it
    within the step instead of letting it integrate into velocity, so tracking is as without it
    (2.9 cm mean error against 5.2 cm on the model); on the unicycle 0.2–0.3 of it gets through.
``input``
    The noise enters through the actuators, where ``G = B`` puts it for the double integrator
    (``a + w`` is integrated); for the unicycle the along-track part of the displacement and the
    heading part are added to ``v`` and ``ω`` for the step, and the sideways part is dropped (a
    diff-drive cannot make it without slipping).
``none``
    No process noise: only MuJoCo's own mismatch.

Episodes are reproducible: episode ``i`` of seed ``s`` draws all its noise from
``numpy.random.default_rng(SeedSequence(s, spawn_key=(i,)))`` and MuJoCo is deterministic. The
same draws fly in ofdr's own model with :func:`fly_model_episode` (the model twin): what differs
between an episode and its twin is MuJoCo's mismatch alone.

Use::

    import ofdr, diffdrive
    from ofdr.controller import Controller
    ctrl = Controller.from_plan(ofdr.plan("unicycle", iterations=400, seed=1))
    world = diffdrive.build_world(ctrl.plan)
    ep = diffdrive.fly_episode(world, ctrl, seed=0, index=0)
    ep.inside.any(), ep.goal_reached, ep.off_plan.any()
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

if TYPE_CHECKING:
    import mujoco

    from ofdr.problem.scenario import Scenario
    from ofdr.results.plan import Plan

#: The robot's MJCF file (the obstacles are added per plan by :func:`world_spec`).
XML = Path(__file__).with_name("diffdrive.xml")

#: The kinds of plan the bridge flies (see the module docstring).
KINDS = ("unicycle", "double-integrator")

#: The process-noise models of an episode (see the module docstring).
DISTURBANCES = ("force", "input", "none")

#: Obstacle, goal and workspace outline colours (obstacles translucent so the robot stays visible).
_OBSTACLE_RGBA = (0.8, 0.2, 0.2, 0.5)
_GOAL_RGBA = (0.2, 0.8, 0.2, 0.4)
_WALL_RGBA = (0.3, 0.3, 0.3, 0.6)


class BridgeError(ValueError):
    """A plan the bridge cannot fly, or bad bridge settings (the message is one line)."""


class PlanController(Protocol):
    """What the bridge needs of a controller: :class:`ofdr.controller.Controller`'s interface."""

    @property
    def done(self) -> bool: ...

    @property
    def off_plan(self) -> bool: ...

    def reset(self, estimate: np.ndarray | None = None) -> None: ...

    def step(self, y: np.ndarray | None, t: float | None = None) -> np.ndarray: ...

    def observe(self, y: np.ndarray | None, t: float | None = None) -> None: ...


@dataclass(frozen=True)
class Hardware:
    """The physical robot and its low-level loop.

    Attributes
    ----------
    wheel_radius : float
        Wheel radius ``r`` the bridge maps inputs with and reads the encoders with, m.
    track : float
        Distance ``b`` between the wheels, m (the MJCF's wheels are 0.16 m apart: change both).
    offset : float
        ``ℓ``: how far ahead of the axle the tracked point ``P`` of a double-integrator plan is, m.
        Larger is gentler on the wheels (``ω = v_sideways / ℓ``), smaller tracks tighter turns.
    physics_dt : float
        MuJoCo's time step, s.
    servo_dt : float
        Period of the double integrator's low-level loop (reference velocity, heading, wheel
        targets), s; a multiple of ``physics_dt`` dividing the plan's ``dt``.
    true_wheel_radius : float or None
        The wheel radius MuJoCo simulates; None: ``wheel_radius``. A different value is a robot
        the bridge (and the plan) misjudges: every wheel speed then moves it by the wrong amount.
    max_wheel_speed : float
        Wheel speed limit of a plan without input limits (the double integrator), rad/s: 60 rad/s
        is 2.1 m/s at the rim, above the paper plans' planned speeds (≤ 1.4 m/s).
    lead : bool
        Double integrator: add ``τ_s a`` to the wheel speed targets' velocity (``τ_s`` the wheel
        servo's time constant), which cancels a first-order servo's lag on a velocity ramp.
    solid_obstacles : bool
        Make the obstacles collide with the robot (default: visual only; see the module docstring).
    """

    wheel_radius: float = 0.035
    track: float = 0.16
    offset: float = 0.12
    physics_dt: float = 0.002
    servo_dt: float = 0.01
    true_wheel_radius: float | None = None
    max_wheel_speed: float = 60.0
    lead: bool = True
    solid_obstacles: bool = False

    @property
    def simulated_radius(self) -> float:
        """The radius of MuJoCo's wheels, m."""
        return self.wheel_radius if self.true_wheel_radius is None else self.true_wheel_radius


# ---------------------------------------------------------------------------- plans and scenarios
def scenario(name: str) -> Scenario:
    """A scenario by name: a built-in one, or ``unicycle-heading``.

    ``unicycle-heading`` is ``unicycle`` with a heading sensor as well (``Unicycle(...,
    heading=True)``; heading noise std 0.02 rad, an IMU's yaw): the EKF then observes the heading
    directly instead of only through the motion of the position.
    """
    import ofdr
    from ofdr.problem.robots import Unicycle

    if name != "unicycle-heading":
        return ofdr.scenarios.get(name)
    base = ofdr.scenarios.unicycle()
    r = base.robot
    assert isinstance(r, Unicycle)
    V = np.diag([r.V[0, 0], r.V[1, 1], 0.02**2])
    robot = Unicycle(dt=r.dt, v_max=r.v_max, omega_max=r.omega_max, G=r.G, W=r.W,
                           V=V, position=True, heading=True)
    return base.replace(name="unicycle-heading",
                        description="unicycle with a heading sensor (std 0.02 rad) as well as position",
                        robot=robot)


def plan_kind(plan: Plan) -> str:
    """Which of :data:`KINDS` a plan is, or :class:`BridgeError` saying why it cannot be flown."""
    m = plan.model
    if any(zi is not None for zi in m.obstacle_z_index):
        raise BridgeError("the MuJoCo bridge flies maps of known obstacles only; this plan estimates "
                          "obstacle positions")
    if m.robot is not None:
        r = m.robot
        if r.model != "unicycle":
            raise BridgeError(f"the MuJoCo bridge flies a unicycle or a planar double integrator, not a "
                              f"{r.model}")
        if not r.position or r.landmarks.shape[0]:
            raise BridgeError("the MuJoCo bridge's unicycle senses its position (and optionally its "
                              "heading); this plan's sensors differ (landmarks or no position)")
        return "unicycle"
    dt = plan.dt
    A_di = np.eye(4)
    A_di[0, 2] = A_di[1, 3] = dt
    B_di = np.array([[dt**2 / 2, 0], [0, dt**2 / 2], [dt, 0], [0, dt]])
    C_di = np.hstack([np.eye(2), np.zeros((2, 2))])
    if (m.nz != 4 or tuple(m.position_index) != (0, 1) or not np.allclose(m.A, A_di, atol=1e-9)
            or not np.allclose(m.B, B_di, atol=1e-9) or m.C.shape != (2, 4)
            or not np.allclose(m.C, C_di)):
        raise BridgeError("the MuJoCo bridge flies a unicycle or a planar double integrator (state "
                          "px, py, vx, vy; input the acceleration; position sensed); this linear "
                          "plan is another robot")
    return "double-integrator"


def nominal_inputs(plan: Plan) -> np.ndarray:
    """The plan's inputs along its mean, shape (N, m): ``ū_t`` (nonlinear) or ``K_t z̄_t + k_t``."""
    if plan.u_nominal is not None:
        return np.array(plan.u_nominal, dtype=float)
    return np.einsum("tij,tj->ti", plan.K, plan.mean[:-1]) + plan.k


class NominalInputs:
    """An open-loop stand-in with the controller's interface: the plan's nominal inputs in order.

    It ignores every measurement, so it isolates the MuJoCo side (model, sensors, wheel mapping)
    from the filter: with no noise, the truth it produces differs from the planned mean only by
    MuJoCo's mismatch.

    Parameters
    ----------
    plan : Plan
    """

    def __init__(self, plan: Plan) -> None:
        self.plan = plan
        self._u = nominal_inputs(plan)
        self.steps = int(self._u.shape[0])
        self.dt = float(plan.dt)
        self._i = 0

    @property
    def done(self) -> bool:
        return self._i >= self.steps

    @property
    def off_plan(self) -> bool:
        """Never: there is no filter to tell."""
        return False

    def reset(self, estimate: np.ndarray | None = None) -> None:
        self._i = 0

    def step(self, y: np.ndarray | None, t: float | None = None) -> np.ndarray:
        if self.done:
            raise ValueError("step after done")
        u = self._u[self._i].copy()
        self._i += 1
        return u

    def observe(self, y: np.ndarray | None, t: float | None = None) -> None:
        """The final measurement: ignored."""


# ---------------------------------------------------------------------------- the world
def _require_mujoco() -> Any:
    try:
        import mujoco
    except ImportError:
        raise BridgeError("MuJoCo is not installed: pip install 'ofdr[mujoco]'") from None
    return mujoco


def _polygon_mesh(spec: Any, name: str, vertices: np.ndarray, z0: float, z1: float) -> None:
    """A mesh asset: the convex polygon extruded from ``z0`` to ``z1`` (MuJoCo takes the hull)."""
    v = np.asarray(vertices, dtype=float)
    pts = np.vstack([np.column_stack([v, np.full(len(v), z0)]), np.column_stack([v, np.full(len(v), z1)])])
    mesh = spec.add_mesh()
    mesh.name = name
    mesh.uservert = pts.reshape(-1).tolist()


def _element(spec: Any, kind: str, name: str) -> Any:
    """A named element of an ``MjSpec``: ``spec.body(name)`` (MuJoCo ≥ 3.3) or
    ``spec.find_body(name)`` (3.2)."""
    get = getattr(spec, kind, None)
    el = get(name) if callable(get) else getattr(spec, f"find_{kind}")(name)
    if el is None:
        raise BridgeError(f"{XML.name}: no {kind} named {name!r}")
    return el


def _full_inertia(mujoco: Any, model: Any, data: Any) -> np.ndarray:
    """The dense mass matrix (``mj_fullM``'s arguments changed in MuJoCo 4: ``(m, d, dst)``)."""
    M = np.zeros((model.nv, model.nv))
    try:
        mujoco.mj_fullM(model, data, M)
    except TypeError:
        mujoco.mj_fullM(model, M, data.qM)
    return M


def world_spec(plan: Plan, hw: Hardware | None = None) -> Any:
    """The MJCF of the robot and the plan's map, as a ``mujoco.MjSpec`` (not compiled).

    The robot comes from ``diffdrive.xml``; this sets its wheel radius (``hw.simulated_radius``:
    wheels, axle height and casters follow), the tracked site (``P`` at ``hw.offset`` ahead of the
    axle for a double integrator, the axle midpoint for a unicycle), the wheel speed limits (the
    plan's input limits, or ``hw.max_wheel_speed``) and the physics step, and adds the obstacles,
    the goal and the workspace outline as extruded polygons.

    Raises
    ------
    BridgeError
        A plan the bridge cannot fly, or inconsistent timing.
    """
    mujoco = _require_mujoco()
    hw = hw or Hardware()
    kind = plan_kind(plan)
    _check_timing(plan, hw)
    spec = mujoco.MjSpec.from_file(str(XML))
    spec.option.timestep = hw.physics_dt
    R = hw.simulated_radius
    if not (0.015 <= R <= 0.2):
        raise BridgeError(f"true_wheel_radius: {R} m is outside the MJCF's range [0.015, 0.2] m")
    _element(spec, "body", "chassis").pos = [0.0, 0.0, R]
    for side in ("left_wheel", "right_wheel"):
        g = _element(spec, "geom", side)
        g.size = [R, 0.0, 0.0]
        rim = _element(spec, "geom", side.replace("wheel", "rim"))
        rim.size = [R, rim.size[1], 0.0]
    for caster in ("front_caster", "back_caster"):
        g = _element(spec, "geom", caster)
        # Keep each caster's bottom 1 mm above the floor when the chassis is level.
        g.pos = [g.pos[0], g.pos[1], -(R - g.size[0] - 0.001)]
    _element(spec, "site", "track").pos = [hw.offset if kind == "double-integrator" else 0.0, 0.0, 0.0]
    limit = wheel_speed_limit(plan, hw)
    for act in ("left", "right"):
        _element(spec, "actuator", act).ctrlrange = [-limit, limit]
    # The map: extruded polygons, visual only unless solid_obstacles (see the module docstring).
    m = plan.model
    solid = 1 if hw.solid_obstacles else 0
    for i, name in enumerate(m.obstacle_names):
        mesh = f"obstacle_{i}"
        _polygon_mesh(spec, mesh, m.vertices[i, : m.n_faces[i]], 0.0, 0.25)
        spec.worldbody.add_geom(name=f"obstacle:{name}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=mesh,
                                contype=solid, conaffinity=solid, rgba=list(_OBSTACLE_RGBA), group=1)
    _polygon_mesh(spec, "goal", plan.goal.vertices, 0.0, 0.002)
    spec.worldbody.add_geom(name="goal", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="goal", contype=0,
                            conaffinity=0, rgba=list(_GOAL_RGBA), group=1)
    ws = plan.workspace.vertices
    for k in range(len(ws)):
        a, b = ws[k], ws[(k + 1) % len(ws)]
        spec.worldbody.add_geom(name=f"wall_{k}", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.005, 0, 0],
                                fromto=[a[0], a[1], 0.005, b[0], b[1], 0.005], contype=0, conaffinity=0,
                                rgba=list(_WALL_RGBA), group=1)
    return spec


def wheel_speed_limit(plan: Plan, hw: Hardware) -> float:
    """The wheels' speed limit (the actuators' ctrlrange), rad/s.

    A unicycle's limits ``|v| ≤ v_max``, ``|ω| ≤ ω_max`` need at most ``(v_max + ω_max b/2)/r`` of a
    wheel (the policy saturates to those limits, so this never clips the plan's inputs); a plan
    without limits gets :attr:`Hardware.max_wheel_speed`.
    """
    r = plan.model.robot
    if r is not None and math.isfinite(r.v_max) and math.isfinite(r.omega_max):
        return (r.v_max + r.omega_max * hw.track / 2) / hw.wheel_radius * (1 + 1e-9)
    return hw.max_wheel_speed


def _check_timing(plan: Plan, hw: Hardware) -> None:
    n = plan.dt / hw.physics_dt
    s = hw.servo_dt / hw.physics_dt
    if hw.physics_dt <= 0 or abs(n - round(n)) > 1e-6 or round(n) < 2:
        raise BridgeError(f"physics_dt: {hw.physics_dt} s must divide the plan's dt = {plan.dt} s at "
                          "least twice")
    if abs(s - round(s)) > 1e-6 or round(s) < 1 or round(n) % round(s):
        raise BridgeError(f"servo_dt: {hw.servo_dt} s must be a multiple of physics_dt = {hw.physics_dt} s "
                          f"dividing the plan's dt = {plan.dt} s")


@dataclass(eq=False)
class World:
    """The compiled MuJoCo model of a plan's robot and map, and the ids the bridge uses.

    Build with :func:`build_world`; :func:`fly_episode` resets ``data`` at every episode start.

    Attributes
    ----------
    plan : Plan
    kind : str
        One of :data:`KINDS`.
    hw : Hardware
    model, data : mujoco.MjModel, mujoco.MjData
    mass : float
        The whole robot's mass (chassis, wheels, casters), kg.
    yaw_inertia : float
        Its moment of inertia about the vertical through the axle midpoint, kg m².
    servo_tau : float
        The wheel servo's time constant ``J_eff / kv`` for straight motion, s.
    """

    plan: Plan
    kind: str
    hw: Hardware
    model: mujoco.MjModel
    data: mujoco.MjData
    mass: float
    yaw_inertia: float
    servo_tau: float
    sensor: dict[str, slice] = field(default_factory=dict)
    chassis: int = 0
    wheel_dof: tuple[int, int] = (6, 7)
    free_qpos: int = 0
    free_dof: int = 0
    vref: np.ndarray = field(default_factory=lambda: np.zeros(2))
    """Double integrator: the low-level loop's reference velocity of ``P`` (per episode)."""
    accel_from_noise: np.ndarray = field(default_factory=lambda: np.zeros((2, 0)))
    """Double integrator: ``pinv(B) G``, the constant acceleration over a step that best gives
    the modelled state increment ``G F_w w`` of a drawn ``F_w w``."""
    quat_adr: int = 0
    track_site: int = 0
    axle_site: int = 0
    ctrl_limit: float = 0.0

    @property
    def n_sub(self) -> int:
        """Physics steps per plan step."""
        return int(round(self.plan.dt / self.hw.physics_dt))

    @property
    def n_servo(self) -> int:
        """Physics steps per low-level loop tick (double integrator)."""
        return int(round(self.hw.servo_dt / self.hw.physics_dt))

    def read(self, name: str) -> np.ndarray:
        """A sensor's reading (a copy), as of the last :func:`mujoco.mj_forward`."""
        return self.data.sensordata[self.sensor[name]].copy()

    def yaw(self) -> float:
        """The chassis heading from the ``chassis_quat`` sensor, in ``(−π, π]``."""
        q = self.data.sensordata
        i = self.quat_adr
        w, x, y, z = float(q[i]), float(q[i + 1]), float(q[i + 2]), float(q[i + 3])
        return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def build_world(plan: Plan, hw: Hardware | None = None) -> World:
    """Compile the MuJoCo world of a plan (:func:`world_spec`) and look up what the bridge uses.

    Parameters
    ----------
    plan : Plan
        ``controller.plan``, or :func:`ofdr.results.reader.load_plan` of a plan.
    hw : Hardware, optional

    Returns
    -------
    World
    """
    mujoco = _require_mujoco()
    hw = hw or Hardware()
    kind = plan_kind(plan)
    model = world_spec(plan, hw).compile()
    data = mujoco.MjData(model)
    sensor = {}
    for i in range(model.nsensor):
        s = model.sensor(i)
        sensor[s.name] = slice(int(s.adr[0]), int(s.adr[0] + s.dim[0]))
    chassis = model.body("chassis").id
    jnt = model.joint("root")
    wheel_dof = (int(model.joint("left").dofadr[0]), int(model.joint("right").dofadr[0]))
    mass = float(model.body_subtreemass[chassis])
    # Yaw inertia about the axle midpoint and the servo's effective inertia, from MuJoCo's own mass
    # matrix at rest (the free joint's origin is the axle midpoint; its angular dofs are local).
    mujoco.mj_forward(model, data)
    M = _full_inertia(mujoco, model, data)
    d0 = int(jnt.dofadr[0])
    yaw_inertia = float(M[d0 + 5, d0 + 5])
    R = hw.simulated_radius
    # Straight motion, both wheels together: per wheel, half the robot's mass at the rim plus the
    # wheel's own inertia and its motor's armature (M's wheel diagonal holds both).
    J_eff = mass * R * R / 2 + float(M[wheel_dof[0], wheel_dof[0]])
    kv = float(model.actuator("left").gainprm[0])
    sm = plan.model
    accel = (np.linalg.pinv(sm.B) @ sm.G if kind == "double-integrator" else np.zeros((2, sm.G.shape[1])))
    return World(plan=plan, kind=kind, hw=hw, model=model, data=data, mass=mass, yaw_inertia=yaw_inertia,
                 servo_tau=J_eff / kv, sensor=sensor, chassis=chassis, wheel_dof=wheel_dof,
                 free_qpos=int(jnt.qposadr[0]), free_dof=d0, accel_from_noise=accel,
                 quat_adr=sensor["chassis_quat"].start, track_site=model.site("track").id,
                 axle_site=model.site("axle").id, ctrl_limit=float(model.actuator_ctrlrange[0, 1]))


# ---------------------------------------------------------------------------- geometry helpers
def inside_obstacles(plan: Plan, points: np.ndarray) -> np.ndarray:
    """Which obstacle each point is inside, shape (..., n_obs) bool: ``normals · p ≤ offsets`` on
    every face (the plan's own faces; padded faces have normal 0 and offset 1, always true) — the
    test ``ofdr validate`` applies to a rollout's position."""
    m = plan.model
    p = np.asarray(points, dtype=float)
    s = np.einsum("ofk,...k->...of", m.face_normals, p) - m.face_offsets
    return np.asarray(np.all(s <= 0.0, axis=-1))


def _rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _initial_heading(plan: Plan) -> float:
    """A double integrator's start heading: the direction the planned mean first moves in (the
    model has no heading; facing the way the plan goes keeps the first turn small)."""
    p = plan.mean[:, :2]
    d = np.linalg.norm(p - p[0], axis=1)
    j = int(np.argmax(d > 1e-3)) if np.any(d > 1e-3) else 0
    if j == 0:
        return 0.0
    v = p[j] - p[0]
    return math.atan2(v[1], v[0])


# ---------------------------------------------------------------------------- one episode
@dataclass(eq=False)
class Episode:
    """One flight in MuJoCo, step by step (``N`` the plan's steps; step 0 is the start).

    Attributes
    ----------
    index : int
    seed : int
    states : numpy.ndarray, shape (N + 1, nz)
        The truth in the plan's state coordinates: ``(px, py, θ)`` (axle midpoint, heading
        unwrapped) or ``(px, py, vx, vy)`` (the point ``P``), read from MuJoCo's sensors.
    positions : numpy.ndarray, shape (N + 1, 2)
        True position of the tracked point (``states[:, :2]``).
    estimates : numpy.ndarray, shape (N + 1, nz)
        The controller's estimate ``ẑ_t`` after it took step ``t``'s measurement (NaN for a
        controller without one).
    measurements : numpy.ndarray, shape (N + 1, p)
        What the controller was given (row 0 NaN: the start is the plan's root belief).
    inputs : numpy.ndarray, shape (N, m)
        What the controller returned.
    applied : numpy.ndarray, shape (N, m)
        The input the actuators were commanded, decoded back from the wheel speed targets
        MuJoCo received (``(v, ω)``, or the acceleration of ``P``'s reference velocity), the
        ``input`` disturbance's noise taken out; equal to ``inputs`` unless a wheel speed limit
        clipped.
    disturbance : numpy.ndarray, shape (N, q)
        The process noise drawn for each step (``F_w w``, in the model's units).
    inside : numpy.ndarray of bool, shape (N + 1,)
        The tracked point inside any obstacle (the plan's risk event).
    inside_obstacle : numpy.ndarray of int, shape (N + 1,)
        The first obstacle it is inside, −1 for none.
    off_plan : numpy.ndarray of bool, shape (N + 1,)
        The controller's ``off_plan`` after it took each step's measurement (step 0: the root
        belief; step ``N``: the final measurement, taken by ``observe`` after the last input).
    goal_step : int or None
        First step at which the tracked point is in the goal region.
    clipped : int
        Servo ticks at which a wheel speed target was clipped to the wheel speed limit.
    odometry_error : numpy.ndarray, shape (N + 1,)
        Double integrator: ``|encoder velocity of P − true velocity of P|``, m/s (wheel slip and
        scrub); zeros for the unicycle.
    monitor : list
        With ``keep_monitor``: the controller's monitor reading at each step, ``N + 1`` of them.
    """

    index: int
    seed: int
    states: np.ndarray
    estimates: np.ndarray
    measurements: np.ndarray
    inputs: np.ndarray
    applied: np.ndarray
    disturbance: np.ndarray
    inside: np.ndarray
    inside_obstacle: np.ndarray
    off_plan: np.ndarray
    goal_step: int | None
    clipped: int
    odometry_error: np.ndarray
    monitor: list[Any] = field(default_factory=list, repr=False)

    @property
    def positions(self) -> np.ndarray:
        return self.states[:, :2]

    @property
    def steps(self) -> int:
        return int(self.inputs.shape[0])

    @property
    def goal_reached(self) -> bool:
        return self.goal_step is not None

    @property
    def collided(self) -> bool:
        """Inside an obstacle at any step."""
        return bool(self.inside.any())

    def tracking_error(self, plan: Plan) -> np.ndarray:
        """``|true position − planned mean position|`` per step, m, shape (N + 1,)."""
        return np.linalg.norm(self.positions - plan.mean[: len(self.positions), :2], axis=1)


def episode_rng(seed: int, index: int) -> np.random.Generator:
    """The generator of episode ``index``: ``default_rng(SeedSequence(seed, spawn_key=(index,)))``."""
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(int(index),)))


def fly_episode(world: World, controller: PlanController, seed: int, index: int, *,
                noise: bool = True, disturbance: str = "force", family: Any = None,
                keep_monitor: bool = False) -> Episode:
    """Fly one episode of the plan in MuJoCo with ``controller`` closing the loop.

    The true start is drawn from the plan's root belief (``root_mean + F₀η``, ``F₀F₀ᵀ =
    root_cov``, as ``ofdr validate``) and the controller starts from the root estimate
    (``reset()``, then ``step(None)``): the root belief of a ``measured`` root already holds the
    first measurement, and giving it again would count it twice. At every later plan step the
    controller gets the tracked point's position (and heading, if the plan senses it) from
    MuJoCo's sensors plus noise of the plan's covariance ``V``, and the final measurement (after
    the last input) goes to ``observe`` so that the monitor sees the end of the flight too.

    Parameters
    ----------
    world : World
    controller : PlanController
        :class:`ofdr.controller.Controller` (or :class:`NominalInputs`) of ``world.plan``.
    seed, index : int
        The episode's noise comes from :func:`episode_rng`\\ ``(seed, index)``.
    noise : bool
        False: start at the root mean, no measurement noise, no process noise.
    disturbance : {"force", "input", "none"}
        How the process noise enters (see the module docstring).
    family : ofdr.montecarlo.noise.NoiseFamily or WorstCaseNoise, optional
        The standardised noise's law (default Gaussian); every term keeps the modelled moments.
    keep_monitor : bool
        Keep the controller's monitor reading of every step.

    Returns
    -------
    Episode
    """
    mujoco = _require_mujoco()
    if disturbance not in DISTURBANCES:
        raise BridgeError(f"disturbance: one of {', '.join(DISTURBANCES)}, got {disturbance!r}")
    plan, d = world.plan, world.data
    sm = plan.model
    nz, N = sm.nz, plan.steps
    z0, dist, meas_noise = draw_noise(plan, seed, index, noise=noise, family=family)
    _start(world, z0)
    controller.reset()
    heading_sensed = sm.robot is not None and bool(sm.robot.heading)
    p_meas = sm.C.shape[0]

    states = np.full((N + 1, nz), np.nan)
    estimates = np.full((N + 1, nz), np.nan)
    measurements = np.full((N + 1, p_meas), np.nan)
    inputs = np.zeros((N, sm.B.shape[1]))
    applied = np.zeros_like(inputs)
    off = np.zeros(N + 1, dtype=bool)
    odo = np.zeros(N + 1)
    monitor: list[Any] = []
    clipped = 0
    yaw_prev = float(z0[2]) if world.kind == "unicycle" else _initial_heading(plan)
    states[0], yaw_prev, odo[0] = _truth(world, yaw_prev)
    d.qfrc_applied[:] = 0.0
    t0 = d.time
    for t in range(N + 1):
        y = None
        if t > 0:
            h = states[t, :2].copy()
            if heading_sensed:
                h = np.append(h, states[t, 2])
            y = h + meas_noise[t - 1]
            measurements[t] = y
        # MuJoCo's clock, counted from the start (the controller checks it is the step's time).
        if t < N:
            u = np.asarray(controller.step(y, t=d.time - t0), dtype=float)
        else:
            controller.observe(y, t=d.time - t0)
        off[t] = bool(getattr(controller, "off_plan", False))
        est = getattr(controller, "estimate", None)
        if est is not None:
            estimates[t] = est
        if keep_monitor:
            monitor.append(getattr(controller, "monitor", None))
        if t == N:
            break
        inputs[t] = u
        if world.kind == "unicycle":
            applied[t], c = _fly_unicycle_step(world, mujoco, u, dist[t], disturbance)
        else:
            applied[t], c = _fly_point_step(world, mujoco, u, dist[t], disturbance)
        clipped += c
        states[t + 1], yaw_prev, odo[t + 1] = _truth(world, yaw_prev)
    ins = inside_obstacles(plan, states[:, :2])
    inside = np.asarray(ins.any(axis=1))
    first = np.where(inside, np.argmax(ins, axis=1), -1)
    in_goal = plan.goal.contains(states[:, :2])
    goal_step = int(np.argmax(in_goal)) if in_goal.any() else None
    return Episode(index=int(index), seed=int(seed), states=states, estimates=estimates,
                   measurements=measurements, inputs=inputs, applied=applied, disturbance=dist,
                   inside=inside, inside_obstacle=first, off_plan=off, goal_step=goal_step,
                   clipped=clipped, odometry_error=odo, monitor=monitor)


def draw_noise(plan: Plan, seed: int, index: int, *, noise: bool = True,
               family: Any = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Episode ``index``'s true start and noise, in the model's units.

    All of it is one draw of standardised noise from :func:`episode_rng`, in a fixed order (the
    start, then every step's process noise, then every measurement's), so the MuJoCo episode and
    its model twin (:func:`fly_model_episode`) see the same numbers.

    Returns
    -------
    z0 : numpy.ndarray, shape (nz,)
        ``root_mean + F₀ η₀`` (``F₀ F₀ᵀ = root_cov``); the root mean without ``noise``.
    process : numpy.ndarray, shape (N, q)
        ``F_w w_t`` (``F_w F_wᵀ = W``): what ``G`` maps into the state at step ``t``.
    measurement : numpy.ndarray, shape (N, p)
        ``H F_v v_t``: added to the measurement after step ``t`` (taken at step ``t + 1``).
    """
    sm = plan.model
    nz, N = sm.nz, plan.steps
    q, r = sm.G.shape[1], sm.H.shape[1]
    D = nz + N * (q + r)
    if not noise:
        eta = np.zeros(D)
    elif isinstance(family, WorstCaseNoise):
        eta = family.eta(seed, index)
    else:
        rng = episode_rng(seed, index)
        eta = family.standard(rng, (D,)) if family is not None else rng.standard_normal(D)
    e0 = eta[:nz]
    ew = eta[nz: nz + N * q].reshape(N, q)
    ev = eta[nz + N * q:].reshape(N, r)
    z0 = plan.root_mean + _sqrt(plan.root_cov) @ e0
    return z0, ew @ _sqrt(sm.W).T, ev @ (sm.H @ _sqrt(sm.V)).T


class WorstCaseNoise:
    """``ofdr validate``'s ``worst-case`` family for one plan, one episode at a time.

    At the plan's most critical step (the largest exact union value for a union plan, else the
    least Mahalanobis distance to an obstacle) the noise makes the state follow the worst-case law
    of the plan's risk bound, with every noise term keeping its modelled mean and covariance: on
    the model the probability of being inside there is the bound itself (≈ α on a plan that uses
    its budget). Flown in MuJoCo the same noise meets MuJoCo's truth: what changes at that step is
    the mismatch's effect on the tightest case the promise covers.

    Parameters
    ----------
    plan : Plan
    attack : {"union", "obstacle"}, optional
        Default: ``union`` for a union plan, else ``obstacle`` (as ``ofdr validate``).
    """

    def __init__(self, plan: Plan, attack: str | None = None) -> None:
        from ofdr.montecarlo.noise import NoiseFamily
        from ofdr.montecarlo.validate import ClosedLoop

        self.kind = attack or ("union" if plan.risk_bound == "union" else "obstacle")
        self._loop = ClosedLoop(plan)
        self.attack = self._loop.union_attack() if self.kind == "union" else self._loop.worst_case()
        self._family = NoiseFamily("worst-case", attack=self.kind)
        self.name = f"worst-case:{self.kind}"

    @property
    def step(self) -> int:
        """The attacked step."""
        return int(self.attack.step)

    def eta(self, seed: int, index: int) -> np.ndarray:
        """Episode ``index``'s standardised noise, shape (D,), in :func:`draw_noise`'s order (which
        is ``ClosedLoop.slices()``'s: start, every ``w_t``, every ``v_{t+1}``)."""
        return self._loop.draw(self._family, episode_rng(seed, index), 1, self.attack)[:, 0]


def fly_model_episode(plan: Plan, controller: PlanController, seed: int, index: int, *,
                      noise: bool = True, family: Any = None) -> Episode:
    """Episode ``index`` flown in ofdr's own model of the robot instead of MuJoCo: the twin.

    The truth is the plan's model (:mod:`ofdr.montecarlo.flight`: ``A z + B u + G F_w w``, or the
    unicycle's ``f(z, u) + G F_w w``), with the very noise :func:`fly_episode` draws for the same
    ``seed`` and ``index``, and the same controller calls. Whatever differs between the two
    episodes is MuJoCo's mismatch with the model.
    """
    from ofdr.montecarlo.flight import LinearDynamics, NonlinearDynamics

    sm = plan.model
    nz, N, m = sm.nz, plan.steps, sm.B.shape[1]
    dyn = LinearDynamics(sm) if sm.robot is None else NonlinearDynamics(sm)
    z, process, meas = draw_noise(plan, seed, index, noise=noise, family=family)
    # The dynamics take standardised noise; hand them the drawn increment through G directly.
    G = sm.G
    states = np.zeros((N + 1, nz))
    estimates = np.full((N + 1, nz), np.nan)
    measurements = np.full((N + 1, sm.C.shape[0]), np.nan)
    inputs = np.zeros((N, m))
    off = np.zeros(N + 1, dtype=bool)
    states[0] = z
    controller.reset()
    dt = float(plan.dt)
    zero_w = np.zeros((dyn.q, 1))
    zero_v = np.zeros((dyn.r, 1))
    for t in range(N + 1):
        y = None
        if t > 0:
            y = dyn.measure(z[:, None], zero_v)[:, 0] + meas[t - 1]
            measurements[t] = y
        if t < N:
            u = np.asarray(controller.step(y, t=t * dt), dtype=float)
        else:
            controller.observe(y, t=t * dt)
        off[t] = bool(getattr(controller, "off_plan", False))
        est = getattr(controller, "estimate", None)
        if est is not None:
            estimates[t] = est
        if t == N:
            break
        inputs[t] = u
        z = dyn.true_step(z[:, None], u[:, None], zero_w)[:, 0] + G @ process[t]
        states[t + 1] = z
    ins = inside_obstacles(plan, states[:, list(sm.position_index)])
    inside = np.asarray(ins.any(axis=1))
    in_goal = plan.goal.contains(states[:, list(sm.position_index)])
    return Episode(index=int(index), seed=int(seed), states=states, estimates=estimates,
                   measurements=measurements, inputs=inputs, applied=inputs.copy(), disturbance=process,
                   inside=inside, inside_obstacle=np.where(inside, np.argmax(ins, axis=1), -1), off_plan=off,
                   goal_step=int(np.argmax(in_goal)) if in_goal.any() else None, clipped=0,
                   odometry_error=np.zeros(N + 1))


def process_residuals(plan: Plan, episodes: Sequence[Episode]) -> np.ndarray:
    """The process noise the truth actually had: ``z_{t+1} − f(z_t, u_t)`` for every step of every
    episode, shape (episodes · N, nz) (``f`` the plan's model without noise: ``A z + B u``, or the
    unicycle's step). For the model twin this is ``G F_w w`` exactly; its covariance against the
    model's ``G W Gᵀ``, and its mean against 0, measure MuJoCo's mismatch."""
    sm = plan.model
    out = []
    for e in episodes:
        z, u = e.states[:-1], e.inputs
        if sm.robot is None:
            pred = z @ sm.A.T + u @ sm.B.T
        else:
            pred = np.array([sm.robot.f(zi, ui) for zi, ui in zip(z, u, strict=True)])
        out.append(e.states[1:] - pred)
    return np.concatenate(out) if out else np.zeros((0, sm.nz))


def _sqrt(cov: np.ndarray) -> np.ndarray:
    from ofdr.montecarlo.noise import sqrt_factor

    return sqrt_factor(np.asarray(cov, dtype=float))


def _start(world: World, z0: np.ndarray) -> None:
    """Reset MuJoCo to the true start ``z0`` (plan coordinates), rolling without slip."""
    mujoco = _require_mujoco()
    m, d, hw = world.model, world.data, world.hw
    mujoco.mj_resetData(m, d)
    R, b, ell = hw.simulated_radius, hw.track, hw.offset
    if world.kind == "unicycle":
        theta = float(z0[2])
        axle = np.array(z0[:2], dtype=float)
        v = w = 0.0  # the unicycle's state has no velocity: it starts at rest
    else:
        theta = _initial_heading(world.plan)
        axle = np.asarray(z0[:2]) - ell * np.array([math.cos(theta), math.sin(theta)])
        # P's velocity from the axle's speed and the turn rate: [vx, vy] = R(θ) [v, ℓω].
        vl = _rot(theta).T @ np.asarray(z0[2:4])
        v, w = float(vl[0]), float(vl[1] / ell)
    qa, da = world.free_qpos, world.free_dof
    d.qpos[qa: qa + 3] = [axle[0], axle[1], R]
    d.qpos[qa + 3: qa + 7] = [math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2)]
    d.qvel[da: da + 3] = [v * math.cos(theta), v * math.sin(theta), 0.0]
    d.qvel[da + 3: da + 6] = [0.0, 0.0, w]  # the free joint's angular velocity is in the body frame
    wl, wr = (v - w * b / 2) / R, (v + w * b / 2) / R
    d.qvel[world.wheel_dof[0]], d.qvel[world.wheel_dof[1]] = wl, wr
    # The servos hold the speeds the robot starts with (what its encoders read), and the double
    # integrator's reference velocity starts at P's velocity as those encoders give it.
    d.ctrl[:] = [(v - w * b / 2) / hw.wheel_radius, (v + w * b / 2) / hw.wheel_radius]
    mujoco.mj_forward(m, d)
    world.vref = _encoder_velocity(world, theta) if world.kind == "double-integrator" else np.zeros(2)


def _truth(world: World, yaw_prev: float) -> tuple[np.ndarray, float, float]:
    """The true state in plan coordinates from the sensors, the unwrapped yaw, and the encoder
    velocity error of ``P`` (double integrator)."""
    pos = world.read("track_pos")[:2]
    yaw = world.yaw()
    yaw = yaw_prev + (yaw - yaw_prev + math.pi) % (2 * math.pi) - math.pi  # continuous heading
    if world.kind == "unicycle":
        return np.array([pos[0], pos[1], yaw]), yaw, 0.0
    vel = world.read("track_vel")[:2]
    odo = _encoder_velocity(world, yaw)
    return np.concatenate([pos, vel]), yaw, float(np.linalg.norm(odo - vel))


def _encoder_velocity(world: World, yaw: float) -> np.ndarray:
    """``P``'s velocity as the robot knows it: wheel encoders (with the radius it believes) and
    the heading, ``R(θ) [v, ℓω]``."""
    hw = world.hw
    wl = float(world.read("left_speed")[0])
    wr = float(world.read("right_speed")[0])
    v = hw.wheel_radius * (wr + wl) / 2
    w = hw.wheel_radius * (wr - wl) / hw.track
    return _rot(yaw) @ np.array([v, hw.offset * w])


def _wheel_targets(world: World, v: float, w: float) -> tuple[float, float, int]:
    """Wheel speed targets for ``(v, ω)`` (``(v ∓ ω b/2)/r``), clipped to the limit; the count of
    clipped wheels."""
    hw = world.hw
    lim = world.ctrl_limit
    wl = (v - w * hw.track / 2) / hw.wheel_radius
    wr = (v + w * hw.track / 2) / hw.wheel_radius
    n = int(abs(wl) > lim) + int(abs(wr) > lim)
    return min(max(wl, -lim), lim), min(max(wr, -lim), lim), n


def _decode(world: World) -> tuple[float, float]:
    """``(v, ω)`` the wheel targets MuJoCo holds stand for (the inverse of :func:`_wheel_targets`)."""
    hw = world.hw
    wl, wr = float(world.data.ctrl[0]), float(world.data.ctrl[1])
    return hw.wheel_radius * (wr + wl) / 2, hw.wheel_radius * (wr - wl) / hw.track


def _fly_unicycle_step(world: World, mujoco: Any, u: np.ndarray, dist: np.ndarray,
                       disturbance: str) -> tuple[np.ndarray, int]:
    """Hold ``(v, ω)`` for one plan step; returns the decoded command and the clip count."""
    m, d = world.model, world.data
    v, w = float(u[0]), float(u[1])
    dt = float(world.plan.dt)
    G = world.plan.model.G
    delta = G @ dist  # the modelled increment of (px, py, θ) this step
    theta = world.yaw()
    if disturbance == "input":
        # Along-track displacement and heading through the wheels; sideways is dropped.
        v += (math.cos(theta) * delta[0] + math.sin(theta) * delta[1]) / dt
        w += delta[2] / dt
    wl, wr, clipped = _wheel_targets(world, v, w)
    d.ctrl[:] = [wl, wr]
    cmd = np.array(_decode(world))
    if disturbance == "input":
        cmd = cmd - np.array([(math.cos(theta) * delta[0] + math.sin(theta) * delta[1]) / dt, delta[2] / dt])
    half = world.n_sub // 2
    if disturbance == "force":
        # Push then pull: moves a free body by delta over the step and leaves it at rest.
        F = 4.0 * world.mass * np.array([delta[0], delta[1], 0.0]) / dt**2
        tau = np.array([0.0, 0.0, 4.0 * world.yaw_inertia * delta[2] / dt**2])
        for sign, n in ((1.0, half), (-1.0, world.n_sub - half)):
            _apply_force(world, mujoco, sign * F, sign * tau, world.axle_site)
            mujoco.mj_step(m, d, nstep=n)
        d.qfrc_applied[:] = 0.0
    else:
        mujoco.mj_step(m, d, nstep=world.n_sub)
    mujoco.mj_forward(m, d)
    return cmd, clipped


def _apply_force(world: World, mujoco: Any, force: np.ndarray, torque: np.ndarray, site: int) -> None:
    """Set ``qfrc_applied`` to a force and torque on the chassis at a site (held until changed)."""
    d = world.data
    d.qfrc_applied[:] = 0.0
    mujoco.mj_applyFT(world.model, d, force, torque, d.site_xpos[site], world.chassis, d.qfrc_applied)


def _fly_point_step(world: World, mujoco: Any, u: np.ndarray, dist: np.ndarray,
                    disturbance: str) -> tuple[np.ndarray, int]:
    """One plan step of the double integrator through the offset point ``P``.

    The low-level loop, every ``servo_dt``: reference velocity of ``P``
    ``v_ref(τ) = v₀ + (τ + h/2) a`` (``v₀`` the reference at the step's start; ``τ + h/2``: the
    tick's mid-time, so a perfect servo moves ``P`` exactly as ``p + dt v₀ + dt²/2 a``), plus the
    servo-lag lead ``τ_s a``; then ``[v, ℓω] = R(θ)ᵀ v_ref`` at the current heading, and the wheel
    targets. (Scalar arithmetic: this loop runs ten times a plan step.)
    """
    m, d, hw = world.model, world.data, world.hw
    dt = float(world.plan.dt)
    # The modelled acceleration disturbance: the constant acceleration over the step that best
    # gives the modelled state increment G w (exactly w when G = B, as on paper).
    wx, wy = (float(x) for x in world.accel_from_noise @ dist)
    ax, ay = float(u[0]), float(u[1])
    if disturbance == "input":
        ax, ay = ax + wx, ay + wy
    v0x, v0y = float(world.vref[0]), float(world.vref[1])
    lead = world.servo_tau if hw.lead else 0.0
    h, ell = hw.servo_dt, hw.offset
    ticks = world.n_sub // world.n_servo
    force = np.array([world.mass * wx, world.mass * wy, 0.0])
    no_torque = np.zeros(3)
    clipped = 0
    first = last = (0.0, 0.0)
    for j in range(ticks):
        s = (j + 0.5) * h + lead
        vx, vy = v0x + s * ax, v0y + s * ay
        yaw = world.yaw()
        c, sn = math.cos(yaw), math.sin(yaw)
        wl, wr, n = _wheel_targets(world, c * vx + sn * vy, (c * vy - sn * vx) / ell)
        clipped += n
        d.ctrl[0], d.ctrl[1] = wl, wr
        # What the actuators were told, back in P's velocity (checks the wheel mapping).
        v, w = _decode(world)
        told = (c * v - sn * ell * w, sn * v + c * ell * w)
        if j == 0:
            first = told
        last = told
        if disturbance == "force":
            # Re-applied every tick: the force acts at P, which moves and turns with the chassis.
            d.qfrc_applied[:] = 0.0
            mujoco.mj_applyFT(m, d, force, no_torque, d.site_xpos[world.track_site], world.chassis,
                              d.qfrc_applied)
        mujoco.mj_step(m, d, nstep=world.n_servo)
        mujoco.mj_forward(m, d)
    d.qfrc_applied[:] = 0.0
    world.vref = np.array([v0x + dt * ax, v0y + dt * ay])
    if ticks > 1:
        span = (ticks - 1) * h
        cmd = np.array([(last[0] - first[0]) / span, (last[1] - first[1]) / span])
    else:
        cmd = np.array([ax, ay])
    if disturbance == "input":
        cmd = cmd - np.array([wx, wy])
    return cmd, clipped


# ---------------------------------------------------------------------------- many episodes
def fly(world: World, controller: PlanController, seed: int, episodes: int, *, start: int = 0,
        **kwargs: Any) -> list[Episode]:
    """Episodes ``start .. start + episodes − 1`` of ``seed`` (see :func:`fly_episode`)."""
    return [fly_episode(world, controller, seed, i, **kwargs) for i in range(start, start + episodes)]


@dataclass(frozen=True)
class Summary:
    """What a batch of episodes says about the plan's promise (rates with 95 % Wilson intervals)."""

    episodes: int
    alpha: float
    goal_rate: float
    step_inside: np.ndarray
    """Per step, the fraction of episodes inside an obstacle, shape (N + 1,)."""
    worst_step: int
    worst_inside: float
    worst_inside_ci: tuple[float, float]
    collision_rate: float
    collision_ci: tuple[float, float]
    tracking_mean: float
    tracking_max: float
    off_plan_rate: float
    """Fraction of episodes flagged off-plan at any step."""
    clipped: int

    def rows(self) -> list[tuple[str, str]]:
        """The summary as ``(label, value)`` rows."""
        lo, hi = self.worst_inside_ci
        clo, chi = self.collision_ci
        return [
            ("episodes", f"{self.episodes}"),
            ("goal reached", f"{self.goal_rate:.3f}"),
            (f"max over steps of P(inside), alpha {self.alpha:g}",
             f"{self.worst_inside:.4f} [{lo:.4f}, {hi:.4f}]"
             + (f" (step {self.worst_step})" if self.worst_inside > 0 else "")),
            ("episodes ever inside", f"{self.collision_rate:.4f} [{clo:.4f}, {chi:.4f}]"),
            ("tracking error mean / max", f"{self.tracking_mean:.4f} / {self.tracking_max:.4f} m"),
            ("off-plan episodes", f"{self.off_plan_rate:.3f}"),
            ("wheel speed clips", f"{self.clipped}"),
        ]


def summarise(plan: Plan, episodes: Sequence[Episode]) -> Summary:
    """Rates over ``episodes`` of one plan (:class:`Summary`)."""
    from ofdr.run.episode import wilson

    n = len(episodes)
    inside = np.array([e.inside for e in episodes])  # (n, N + 1)
    k = inside.sum(axis=0)
    t = int(np.argmax(k))
    err = np.array([e.tracking_error(plan) for e in episodes])
    hits = int(sum(e.collided for e in episodes))
    return Summary(
        episodes=n, alpha=float(plan.alpha),
        goal_rate=float(np.mean([e.goal_reached for e in episodes])),
        step_inside=k / n, worst_step=t, worst_inside=float(k[t] / n), worst_inside_ci=wilson(int(k[t]), n),
        collision_rate=hits / n, collision_ci=wilson(hits, n),
        tracking_mean=float(err.mean()), tracking_max=float(err.max()),
        off_plan_rate=float(np.mean([e.off_plan.any() for e in episodes])),
        clipped=int(sum(e.clipped for e in episodes)),
    )


def with_hardware(world: World, **changes: Any) -> World:
    """A new world of the same plan with some :class:`Hardware` fields changed."""
    return build_world(world.plan, replace(world.hw, **changes))
