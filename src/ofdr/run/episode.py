"""One episode of ``ofdr run``: draw a true world, fly the plan's policy with the robot's Kalman
filter on simulated measurements, replan from the current belief, record what happened.

The true world of an episode (all from its own seed, ``SeedSequence(seed, spawn_key=(i,))``):

* the true initial environment state ``Z₀ = root_mean + F₀ η₀`` (``F₀F₀ᵀ`` the initial plan's root
  covariance, as ``ofdr validate``): the robot's initial state and every estimated obstacle's
  initial state; the robot's estimate starts at ``root_mean``;
* moving obstacles' true initial velocity shifted by ``obstacle_velocity_error`` times their prior
  mean velocity (the filter does not know);
* process and measurement noise of the chosen family with the modelled moments, every step; with
  ``worst-case``, the first ``N`` steps (``N`` the initial plan's length) are the initial plan's
  attack (``ofdr validate``'s ``worst-case`` family for that plan), later steps Gaussian;
* no measurement during the dropout window.

The truth is :mod:`ofdr.montecarlo.flight`'s dynamics and sensors (the same code as ``ofdr
validate``); the robot's side is :class:`ofdr.Controller`, the object a user's own loop flies: the
plan's exported gains ``L_t`` as long as every measurement arrives, the filter run online after a
dropout, the plan's policy, and a replan adopted with :meth:`~ofdr.Controller.follow`.

An episode ends when the current plan's policy is exhausted (its last step flown, or a replan
from an estimate inside the goal returns a path of no steps) or after ``max_steps``. Being inside
an obstacle does not stop it (as in ``ofdr validate``, it is the risk event counted at every
step); the first contact is recorded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np

from ofdr.controller import Controller
from ofdr.montecarlo.flight import LinearDynamics, NonlinearDynamics, dynamics_for
from ofdr.montecarlo.noise import NoiseFamily
from ofdr.montecarlo.validate import ClosedLoop
from ofdr.options import PlannerOptions
from ofdr.problem.model import StateModel
from ofdr.problem.scenario import Scenario
from ofdr.results.result import PathData, PlanResult, min_clearance
from ofdr.run.replan import Replan, replan
from ofdr.run.settings import RunSettings


@dataclass(eq=False)
class Trace:
    """Everything of one episode step by step (for the animation and the tests); ``n`` steps.

    Attributes
    ----------
    z, zh : numpy.ndarray, shape (n + 1, nz)
        True state and estimate.
    S : numpy.ndarray, shape (n + 1, nz, nz)
        The filter's error covariance.
    gains : numpy.ndarray, shape (n, nz, p)
        The online filter's gain at each step (zeros during a dropout).
    plan_index : numpy.ndarray of int, shape (n + 1,)
        Which plan (0 the initial one, ``i`` the ``i``-th adopted replan) is flown from each step.
    plan_start : list of int
        Step at which each plan started.
    plan_means : list of numpy.ndarray
        Each plan's planned means, (N_i + 1, nz).
    measured : numpy.ndarray of bool, shape (n,)
        Whether the measurement after step ``t`` reached the filter.
    """

    z: np.ndarray
    zh: np.ndarray
    S: np.ndarray
    gains: np.ndarray
    plan_index: np.ndarray
    plan_start: list[int]
    plan_means: list[np.ndarray]
    measured: np.ndarray


@dataclass(eq=False)
class EpisodeRecord:
    """What happened in one episode (plain data; ``to_dict`` is its ``run.json`` entry)."""

    index: int
    spawn_key: tuple[int, ...]
    steps: int
    reached_goal: bool
    goal_step: int | None
    collided: bool
    collision: dict[str, Any] | None
    """First contact: ``obstacle`` (name), ``step``, ``time`` (s), the true robot ``position``
    ``[x, y]`` then and, for an estimated obstacle, its true reference point ``obstacle_position``
    ``[cx, cy]`` (its polygon is relative to it; None for a known obstacle)."""
    inside_steps: list[int]
    """Steps at which the true robot was inside any obstacle."""
    left_workspace: bool
    min_clearance: float
    """Smallest distance of the true path to the true obstacles, m (0 when it touched one)."""
    path_length: float
    replans: list[dict[str, Any]]
    positions: np.ndarray
    """True robot positions, (steps + 1, 2)."""
    end_reason: str
    trace: Trace | None = field(default=None, repr=False)

    @property
    def success(self) -> bool:
        """Reached the goal without touching an obstacle."""
        return self.reached_goal and not self.collided

    def to_dict(self, dt: float) -> dict[str, Any]:
        return {
            "index": self.index, "spawn_key": list(self.spawn_key), "steps": self.steps,
            "duration_s": self.steps * dt, "reached_goal": self.reached_goal,
            "time_to_goal_s": None if self.goal_step is None else self.goal_step * dt,
            "success": self.success, "collided": self.collided, "collision": self.collision,
            "inside_steps": list(self.inside_steps), "left_workspace": self.left_workspace,
            "min_clearance": self.min_clearance, "path_length": self.path_length,
            "end_reason": self.end_reason, "replans": self.replans,
            "positions": np.round(self.positions, 6).tolist(),
        }


class RunContext:
    """What every episode of a run shares: the scenario, the initial plan, the model, the noise
    family and its attack, the settings.

    Parameters
    ----------
    scenario : Scenario
    options : PlannerOptions
        The initial plan's options (replans use them with their own seed, iterations and budget).
    initial : PlanResult
        The initial plan (must have a path).
    settings : RunSettings
    """

    def __init__(self, scenario: Scenario, options: PlannerOptions, initial: PlanResult,
                 settings: RunSettings) -> None:
        assert initial.path is not None
        self.scenario, self.options, self.initial, self.settings = scenario, options, initial, settings
        self.model: StateModel = initial.model
        self.dynamics: LinearDynamics | NonlinearDynamics = dynamics_for(self.model)
        self.T = initial.horizon
        self.dt = scenario.robot.dt
        self.path0: PathData = initial.path
        N = self.path0.steps
        self.max_steps = settings.max_steps if settings.max_steps is not None else 4 * N + 10 * self.T
        self.loop = ClosedLoop(initial.to_plan())
        self.family: NoiseFamily | None = settings.family
        self.attack: Any = None
        if self.family is not None and self.family.name == "worst-case":
            kind = self.family.attack or ("union" if self.loop.plan.risk_bound == "union" else "obstacle")
            self.attack = self.loop.union_attack(settings.seed) if kind == "union" else self.loop.worst_case()
        self.root_mean = self.model.prior_mean.copy()
        self.root_cov = initial.root_cov.copy()
        self.F0 = self.loop.F0
        # Velocity indices of moving estimated obstacles (the surprise acts on them).
        vel: list[int] = []
        for ob, zi in zip(scenario.obstacles, self.model.obstacle_z_index, strict=True):
            if zi is not None and ob.motion == "constant-velocity":
                vel += [zi[0] + 2, zi[0] + 3]
        self.velocity_index = np.array(vel, dtype=np.intp)
        d = settings.dropout
        self.dropout = None if d is None else (d[0], d[1])
        self.rule, self.every = settings.replan_rule
        self.replan_iterations = (settings.replan_iterations if settings.replan_iterations is not None
                                  else options.iterations)
        g = self.model
        self._face_rows = g.face_rows  # (n_obs, F, nz)
        self._face_offsets = g.face_offsets
        self._names = g.obstacle_names
        self._pos = list(g.position_index)
        self._controller: Controller | None = None

    # ------------------------------------------------------------------ the true world
    def noise(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The episode's standardised noise: ``init (nz,)``, ``w (max_steps, q)``, ``v (max_steps, r)``."""
        dyn, n_max = self.dynamics, self.max_steps
        nz, q, r = dyn.nz, dyn.q, dyn.r
        if self.family is None:
            return np.zeros(nz), np.zeros((n_max, q)), np.zeros((n_max, r))
        loop = self.loop
        N = min(loop.N, n_max)
        eta = loop.draw(self.family, rng, 1, self.attack)[:, 0]
        init, ws, vs = loop.slices()
        w = np.empty((n_max, q))
        v = np.empty((n_max, r))
        for t in range(N):
            w[t], v[t] = eta[ws[t]], eta[vs[t]]
        if n_max > N:
            base = self.family if self.family.name != "worst-case" else NoiseFamily("gaussian")
            ext = base.standard(rng, ((n_max - N) * (q + r), 1))[:, 0]
            w[N:] = ext[: (n_max - N) * q].reshape(n_max - N, q)
            v[N:] = ext[(n_max - N) * q:].reshape(n_max - N, r)
        return eta[init].copy(), w, v

    def measured(self, t: int) -> bool:
        """Whether the measurement taken after step ``t`` (at time ``(t + 1) dt``) arrives."""
        if self.dropout is None:
            return True
        s = (t + 1) * self.dt
        return not (self.dropout[0] - 1e-9 <= s < self.dropout[1] - 1e-9)

    def _due(self, t: int, j: int) -> bool:
        if t == 0 or self.rule == "never":
            return False
        if self.rule == "edge":
            return j > 0 and j % self.T == 0
        return t % self.every == 0

    def _inside(self, z: np.ndarray) -> np.ndarray:
        """Per obstacle, whether the true robot is inside it, shape (n_obs,)."""
        if not self._names:
            return np.zeros(0, bool)
        vals = self._face_rows @ z - self._face_offsets
        return cast(np.ndarray, np.all(vals <= 0.0, axis=1))

    # ------------------------------------------------------------------ one episode
    def fly(self, index: int, keep_trace: bool = False) -> EpisodeRecord:
        """Fly episode ``index`` (reproducible: its world comes from ``SeedSequence(seed,
        spawn_key=(index,))``).

        Raises
        ------
        KeyboardInterrupt
            When a replan was interrupted (the episode is not finished).
        """
        st = self.settings
        key = (int(index),)
        noise_rng = np.random.default_rng(np.random.SeedSequence(st.seed, spawn_key=key + (0,)))
        plan_rng = np.random.default_rng(np.random.SeedSequence(st.seed, spawn_key=key + (1,)))
        eta0, w, v = self.noise(noise_rng)
        z = (self.root_mean + self.F0 @ eta0)[:, None]
        if self.velocity_index.size and st.obstacle_velocity_error:
            z[self.velocity_index, 0] += st.obstacle_velocity_error * self.root_mean[self.velocity_index]
        d = self.dynamics
        ctrl = self.controller()
        ctrl.reset()
        ctrl.observe(None)  # step 0: the root belief (the plan's, which holds the first measurement)
        path = self.path0
        goal, ws = self.scenario.goal, self.scenario.workspace
        nz = self.dynamics.nz
        zs, zhs, Ss = [z[:, 0].copy()], [ctrl.estimate], [ctrl.covariance]
        gains: list[np.ndarray] = []
        plan_idx, measured = [0], []
        plan_start, plan_means = [0], [path.mean]
        replans: list[dict[str, Any]] = []
        inside_steps: list[int] = []
        collision: dict[str, Any] | None = None
        goal_step: int | None = None
        left = False
        t = 0
        plan_no = 0
        end = "max-steps"

        def observe(t: int, zc: np.ndarray) -> None:
            nonlocal collision, goal_step, left
            p = zc[self._pos]
            ins = self._inside(zc)
            if ins.any():
                inside_steps.append(t)
                if collision is None:
                    i = int(np.argmax(ins))
                    zi = self.model.obstacle_z_index[i]
                    collision = {"obstacle": self._names[i], "step": t, "time": t * self.dt,
                                 "position": [float(x) for x in p],
                                 # an estimated obstacle's true reference point then (None: known)
                                 "obstacle_position": None if zi is None
                                 else [float(zc[zi[0]]), float(zc[zi[1]])]}
            if goal_step is None and goal.contains(p):
                goal_step = t
            if not ws.contains(p):
                left = True

        observe(0, z[:, 0])
        while t < self.max_steps:
            if self._due(t, ctrl.plan_step):
                zh, S = ctrl.estimate, ctrl.covariance
                rp = self._replan(zh, S, t, plan_rng)
                replans.append(self._replan_entry(rp, zh, S, t))
                if rp.found:
                    assert rp.path is not None
                    path = rp.path
                    ctrl.follow(path)
                    plan_no += 1
                    plan_start.append(t)
                    plan_means.append(path.mean)
            if ctrl.done:
                end = "plan-done"
                break
            meas = self.measured(t)
            u = ctrl.act()[:, None]
            z = d.true_step(z, u, w[t][:, None])
            ctrl.observe(d.measure(z, v[t][:, None])[:, 0] if meas else None)
            t += 1
            observe(t, z[:, 0])
            zs.append(z[:, 0].copy())
            if keep_trace:
                zhs.append(ctrl.estimate)
                Ss.append(ctrl.covariance)
                gains.append(ctrl.gain)
                plan_idx.append(plan_no)
                measured.append(meas)
        traj = np.array(zs)
        trace = None
        if keep_trace:
            p = self.dynamics.model.C.shape[0]
            trace = Trace(z=traj, zh=np.array(zhs), S=np.array(Ss),
                          gains=np.array(gains) if gains else np.zeros((0, nz, p)),
                          plan_index=np.array(plan_idx), plan_start=plan_start, plan_means=plan_means,
                          measured=np.array(measured, dtype=bool))
        pos = traj[:, self._pos]
        clearance = min_clearance(traj, self.model)
        if inside_steps:
            clearance = 0.0
        length = float(np.linalg.norm(np.diff(pos, axis=0), axis=1).sum()) if len(pos) > 1 else 0.0
        return EpisodeRecord(
            index=int(index), spawn_key=key, steps=t, reached_goal=goal_step is not None,
            goal_step=goal_step, collided=collision is not None, collision=collision,
            inside_steps=inside_steps, left_workspace=left, min_clearance=clearance,
            path_length=length, replans=replans, positions=pos, end_reason=end, trace=trace,
        )

    def controller(self) -> Controller:
        """The robot's controller for the initial plan (one per run, reset by each episode; no
        first measurement: an episode starts from the plan's root mean, as ``ofdr validate``'s
        rollouts do)."""
        if self._controller is None:
            self._controller = Controller(self.model, self.path0, root_mean=self.root_mean,
                                          root_cov=self.root_cov,
                                          root_gain=np.zeros_like(self.initial.root_gain), dt=self.dt,
                                          estimator=self.options.estimator)
        return self._controller

    def _replan(self, zh: np.ndarray, S: np.ndarray, t: int, rng: np.random.Generator) -> Replan:
        seed = int(rng.integers(0, 2**63))
        return replan(self.scenario, self.model, self.options, zh, S, t, seed=seed,
                      budget=self.settings.replan_budget, iterations=self.replan_iterations)

    def _replan_entry(self, rp: Replan, zh: np.ndarray, S: np.ndarray, t: int) -> dict[str, Any]:
        p = rp.path
        return {
            "step": t, "time": t * self.dt, "found": rp.found, "planning_s": rp.planning_s,
            "nodes": rp.nodes, "iterations": rp.iterations,
            "cost": None if p is None else p.cost, "plan_steps": None if p is None else p.steps,
            "message": rp.message, "reason": rp.reason,
            "belief": {"mean": zh.tolist(), "cov": (0.5 * (S + S.T)).tolist()},
        }


def wilson(k: int, n: int) -> tuple[float, float]:
    """95 % Wilson interval of ``k`` successes in ``n`` trials."""
    if n <= 0:
        return 0.0, 1.0
    z = 1.959963984540054
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (0.0 if k == 0 else max(0.0, c - h)), (1.0 if k == n else min(1.0, c + h))
