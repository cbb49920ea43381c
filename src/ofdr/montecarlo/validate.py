"""Monte Carlo validation of a plan: fly the exported controller under many noise realisations.

The real closed loop is simulated — true dynamics, noisy measurements, the Kalman filter with the
exported gains ``L_t`` and the policy ``u_t = K_t ẑ_t + k_t`` — vectorised over rollouts (one array
operation per time step for a whole chunk of rollouts), with noise of the chosen family but
exactly the planned means and covariances. Reported per step and obstacle: the empirical
probability of being inside the obstacle with a 95 % Wilson interval, against the risk the plan
allocated; per step, the probability of being inside **any** obstacle (the union of the events,
``step_total``), against the plan's total allowance.

Union plans (``risk_bound = "union"``): the per-step union probability is also compared with the
planned union value ``path.risk`` (:attr:`FamilyReport.union_planned`: ratio, and whether the
interval's lower end exceeds α or the planned value), and ``worst-case`` is the union attack of
:mod:`ofdr.montecarlo.attack` (the SDP's worst-case law at the step of the largest union value;
``worst-case:union`` runs it on any plan, ``worst-case:obstacle`` the single-obstacle attack on any
plan; for a nonlinear robot the union attack's law is searched on the nonlinear closed loop,
:func:`~ofdr.montecarlo.attack.tune_for_truth`). With ``walls = "risk"`` the walls are members of
the union: a rollout outside the room at a step is inside the union there (``step_total``,
``path_collision`` count it) and the per-step exit probability is compared with what the plan
allowed (:attr:`FamilyReport.exit_step`). With ``walls = "mean"`` leaving the room is reported
separately (``workspace_exit``, ``exit_step``) and is no violation.

The root is the planning-time belief: the true initial state is ``root_mean + F₀ η₀`` with
``F₀ F₀ᵀ = root_cov`` and the initial estimate equals ``root_mean``.

Trust rules:

* A non-finite number anywhere is an error, never counted as "outside every obstacle": in the
  plan's arrays :class:`~ofdr.errors.ResultFileError`, in a noise draw, a simulated state or a
  reported figure :class:`MonteCarloError`.
* A plan of 0 steps (the start already inside the goal) validates the root alone.
* ``worst-case`` needs something to attack; on a plan without obstacles (or without position
  uncertainty) it is skipped with a note in :attr:`ValidationReport.skipped` — unless it is the
  only family asked for, which is an :class:`~ofdr.errors.OptionError`.
* A run can be stopped (Ctrl-C, i.e. :class:`KeyboardInterrupt`, or the ``progress`` callback
  returning True): the report keeps every completed chunk of rollouts, is marked ``interrupted``
  and says how many rollouts each family actually ran.
* Before the bulk of the work the rate is measured on the first chunk (at most ``chunk_floats``
  noise values, a fraction of a second to a few seconds); a run estimated to take longer than
  ``time_limit_s`` (default :data:`TIME_LIMIT_S`, one hour) is refused unless ``force``.
"""

from __future__ import annotations

import numbers
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ofdr.belief.closed_loop import closed_loop
from ofdr.errors import OfdrError, OptionError, ResultFileError
from ofdr.montecarlo.attack import (
    SEARCH_ROLLOUTS,
    UnionAttack,
    build_union_attack,
    tune_for_truth,
    union_obstacles,
    union_values,
    walls_are_risk,
)
from ofdr.montecarlo.flight import (
    AffinePolicy,
    Flight,
    LinearDynamics,
    NonlinearDynamics,
    OnlineNonlinearFilter,
    SaturatedPolicy,
    ScheduledGainFilter,
)
from ofdr.montecarlo.inside import InsideTest
from ofdr.montecarlo.noise import NoiseFamily, sqrt_factor
from ofdr.problem.geometry import WHITEN_JITTER, nearest_boundary_point, whiten_polygons, wrap_differences
from ofdr.problem.model import StateModel
from ofdr.results.schema import PlanFile
from ofdr.risk._jit import HAVE_NUMBA
from ofdr.text import duration_text

_Z95 = 1.959963984540054

#: Default limit, in seconds, on the estimated run time of :func:`validate` (``force`` lifts it).
TIME_LIMIT_S = 3600.0

#: Largest request accepted for ``samples`` at all (counts stay exact in int64 far beyond this).
MAX_SAMPLES = 10**15
#: Most sub-steps per step of ``validate(between=...)``.
MAX_BETWEEN = 64


class MonteCarloError(OfdrError):
    """A Monte Carlo run produced (or was given) a non-finite number: never reported as safe."""


class NothingToAttack(OptionError):
    """The ``worst-case`` family has no obstacle (or no uncertain step) to attack on this plan."""


def wilson_interval(k: np.ndarray, n: int, z: float = _Z95) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval of a binomial proportion ``k / n`` (elementwise)."""
    k = np.asarray(k, dtype=float)
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo = np.where(k <= 0, 0.0, np.clip(centre - half, 0.0, 1.0))
    hi = np.where(k >= n, 1.0, np.clip(centre + half, 0.0, 1.0))
    return lo, hi


def parse_samples(text: str | int) -> int:
    """Rollouts per family from the command line: an integer, also written ``2e4`` or ``20_000``.

    Raises
    ------
    OptionError
        Naming ``--samples`` unless the value is a whole number in ``[1, MAX_SAMPLES]``.
    """
    try:
        value = float(str(text).replace("_", ""))
    except ValueError:
        raise OptionError(f"--samples: must be a whole number >= 1, got {text!r}") from None
    if not (np.isfinite(value) and value == int(value) and 1 <= value <= MAX_SAMPLES):
        raise OptionError(f"--samples: must be a whole number in [1, {MAX_SAMPLES:.0e}], got {text!r}")
    return int(value)


@dataclass(frozen=True)
class WorstCase:
    """The attack of the ``worst-case`` family on the plan's most critical step and obstacle.

    In the whitened position frame of that step, ``v`` points from the planned mean to a target a
    hair inside the obstacle next to its Mahalanobis-nearest point (``|v| = d'``, just above the
    distance ``d_C``). The stacked whitened noise is ``η = ĝ ξ + u ζ₂ + (rest of ζ)`` with ``ĝ`` the
    noise direction that moves the position along ``v`` and ``u`` the one that moves it across:
    ``ξ = d'`` with probability ``1/(1 + d'²)`` (the rollout lands on the target, inside) and
    ``−1/d'`` otherwise, the Cantelli-tight two-point law of the projection on the supporting
    line's normal; ``ζ₂ = 0`` on the rare branch and ``N(0, 1/(1 − q))`` on the other, so every
    noise term keeps mean 0 and identity whitened covariance and stays uncorrelated.
    """

    step: int
    obstacle: int
    d: float
    """Mahalanobis distance from the planned mean to the obstacle, ``d_C``."""
    mass: float
    """Probability put inside: ``1 / (1 + d'²)``, the exact DR bound of the polytope."""
    g: np.ndarray = field(repr=False)
    """Unit noise direction moving the position along ``v``, shape (D,)."""
    u: np.ndarray = field(repr=False)
    """Unit noise direction moving the position across ``v``, shape (D,)."""
    dprime: float = 0.0

    kind = "obstacle"


@dataclass(eq=False)
class FamilyReport:
    """Monte Carlo figures of one noise family (arrays over steps ``0..N``, step 0 the root)."""

    family: str
    violation: np.ndarray
    ci_low: np.ndarray
    ci_high: np.ndarray
    allocated: np.ndarray
    bound: np.ndarray
    step_total: np.ndarray
    step_total_ci: tuple[np.ndarray, np.ndarray]
    worst_ratio: float
    worst_step: int
    path_collision: float
    path_collision_ci: tuple[float, float]
    workspace_exit: float
    mean_error: np.ndarray
    cov_error: np.ndarray
    worst_case: WorstCase | UnionAttack | None = None
    rollouts_xy: np.ndarray | None = None
    rollouts_hit: np.ndarray | None = None
    samples: int = 0
    """Rollouts actually run for this family (fewer than requested after an interruption)."""
    alpha: float = 0.05
    exit_step: np.ndarray | None = None
    """Per step, the empirical probability of being outside the room, shape (N+1,)."""
    exit_step_ci: tuple[np.ndarray, np.ndarray] | None = None
    walls_counted: bool = False
    """Leaving the room is a violation (``walls = "risk"``): ``step_total`` and ``path_collision``
    count it."""
    exit_bound: np.ndarray | None = None
    """``walls = "risk"``: per step, the exact worst-case probability of being outside the room for
    the planned moments (the walls' union alone, by the SDP); what the plan allowed the walls."""
    union_planned: np.ndarray | None = None
    """Union plans: ``path.risk``, the per-step union value as the planner decided it (≤ α)."""
    union_method: tuple[str, ...] | None = None
    between: np.ndarray | None = None
    """``validate(between=S)``: per step ``t`` and sub-step ``k``, the share of rollouts inside the
    union at ``t + k/S`` of the step (see :meth:`ClosedLoop.substep_maps`), shape (N, S − 1)."""
    between_ci: tuple[np.ndarray, np.ndarray] | None = None

    def between_worst(self) -> tuple[float, float, float, int, float] | None:
        """The largest between-step share ``(p, ci_low, ci_high, step, τ)``, or None without the
        check (or a plan of 0 steps)."""
        if self.between is None or self.between.size == 0 or self.between_ci is None:
            return None
        t, k = np.unravel_index(int(np.argmax(self.between)), self.between.shape)
        S = self.between.shape[1] + 1
        return (float(self.between[t, k]), float(self.between_ci[0][t, k]), float(self.between_ci[1][t, k]),
                int(t), (k + 1) / S)

    @property
    def step_allowance(self) -> np.ndarray:
        """Per step, what ``worst_ratio`` divides by: the planned union value for a union plan,
        else the obstacles' allocations summed."""
        return self.union_planned if self.union_planned is not None else self.allocated.sum(axis=1)

    def worst_ratio_interval(self, level: float = 0.95) -> tuple[float, float]:
        """A ``level`` confidence interval for ``max_t p_t / a_t`` (``worst_ratio``'s target).

        ``p_t`` is step ``t``'s probability of being inside any obstacle, estimated by ``k_t`` of
        ``samples`` rollouts; ``a_t`` is the step's allowance (:attr:`step_allowance`, fixed by the
        plan). Wilson score intervals for every step at level ``1 − (1 − level)/m``, ``m`` the
        number of steps (Bonferroni), hold together with probability ≥ ``level``; the true maximum
        then lies in ``[max_t lo_t / a_t, max_t hi_t / a_t]``. Taking the step of the empirical
        maximum alone (a per-step interval there) would not cover it: the largest of many noisy
        ratios is biased upwards. Steps with ``a_t = 0`` count with ratio 0 where ``k_t = 0`` and
        ``inf`` otherwise (as ``worst_ratio``).
        """
        from scipy.special import ndtri

        n = self.samples
        allow = np.asarray(self.step_allowance, dtype=float)
        k = np.rint(np.asarray(self.step_total, dtype=float) * n)
        if n <= 0 or k.size == 0:
            return 0.0, float("inf")
        z = float(ndtri(1.0 - (1.0 - level) / (2.0 * k.size)))
        lo, hi = wilson_interval(k, n, z)
        pos = allow > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            lo_r = np.where(pos, lo / np.where(pos, allow, 1.0), np.where(k > 0, np.inf, 0.0))
            hi_r = np.where(pos, hi / np.where(pos, allow, 1.0), np.where(k > 0, np.inf, 0.0))
        return float(lo_r.max()), float(hi_r.max())

    @property
    def union_ratio(self) -> np.ndarray | None:
        """Union plans: per step, empirical union probability over the planned union value (NaN
        where the planned value is 0 and the empirical one is not; 0 where both are 0)."""
        if self.union_planned is None:
            return None
        return _ratio(self.step_total, self.union_planned)

    def _union_dict(self) -> dict[str, Any]:
        planned, lo = self.union_planned, self.step_total_ci[0]
        assert planned is not None
        ratio = _ratio(self.step_total, planned)
        finite = np.where(np.isfinite(ratio), ratio, np.inf)
        t = int(np.argmax(self.step_total))
        return {
            "walls": "risk" if self.walls_counted else "mean",
            "planned": planned.tolist(),
            "method": None if self.union_method is None else list(self.union_method),
            "ratio": [None if not np.isfinite(x) else float(x) for x in ratio],
            "worst_ratio": None if not np.isfinite(finite.max()) else float(finite.max()),
            "worst_ratio_step": int(np.argmax(finite)),
            "worst_step": t,
            "worst_violation": float(self.step_total[t]),
            "worst_violation_ci": [float(lo[t]), float(self.step_total_ci[1][t])],
            "over_alpha": np.flatnonzero(lo > self.alpha).tolist(),
            "over_planned": np.flatnonzero(lo > planned + 1e-12).tolist(),
        }

    def _exit_dict(self) -> dict[str, Any]:
        assert self.exit_step is not None and self.exit_step_ci is not None
        lo, hi = self.exit_step_ci
        t = int(np.argmax(self.exit_step))
        d: dict[str, Any] = {
            "counted_as_violation": self.walls_counted,
            "path": self.workspace_exit,
            "per_step": self.exit_step.tolist(), "ci_low": lo.tolist(), "ci_high": hi.tolist(),
            "worst_step": t, "worst": float(self.exit_step[t]),
            "worst_ci": [float(lo[t]), float(hi[t])],
            "allowed": None, "bound": None, "over_allowed": None,
        }
        if self.walls_counted and self.union_planned is not None:
            # The walls share each step's union budget: the plan allowed P(outside) <= path.risk.
            d["allowed"] = self.union_planned.tolist()
            d["over_allowed"] = np.flatnonzero(lo > self.union_planned + 1e-12).tolist()
        if self.exit_bound is not None:
            d["bound"] = self.exit_bound.tolist()
            d["over_bound"] = np.flatnonzero(lo > self.exit_bound + 1e-12).tolist()
        return d

    def _worst_case_dict(self) -> dict[str, Any]:
        w = self.worst_case
        assert w is not None
        t = w.step
        if isinstance(w, UnionAttack):
            d = w.to_dict(self.alpha)
            d["measured"] = float(self.step_total[t])
            d["measured_ci"] = [float(self.step_total_ci[0][t]), float(self.step_total_ci[1][t])]
            return d
        return {"kind": "obstacle", "step": t, "obstacle": w.obstacle, "d": w.d, "mass": w.mass,
                "measured": float(self.violation[t, w.obstacle]),
                "measured_ci": [float(self.ci_low[t, w.obstacle]), float(self.ci_high[t, w.obstacle])]}

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "samples": self.samples,
            "violation": self.violation.tolist(),
            "ci_low": self.ci_low.tolist(),
            "ci_high": self.ci_high.tolist(),
            "allocated": self.allocated.tolist(),
            "bound": self.bound.tolist(),
            "step_total": self.step_total.tolist(),
            "step_total_ci_low": self.step_total_ci[0].tolist(),
            "step_total_ci_high": self.step_total_ci[1].tolist(),
            "worst_ratio": self.worst_ratio,
            "worst_ratio_bonf_wilson95": list(self.worst_ratio_interval(0.95)),
            "worst_step": self.worst_step,
            "path_collision": self.path_collision,
            "path_collision_ci": list(self.path_collision_ci),
            "workspace_exit": self.workspace_exit,
            "moment_error": {
                "mean": self.mean_error.tolist(),
                "cov": self.cov_error.tolist(),
                "max_mean": float(self.mean_error.max()),
                "max_cov": float(self.cov_error.max()),
            },
        }
        if self.exit_step is not None:
            d["exit"] = self._exit_dict()
        if self.union_planned is not None:
            d["union"] = self._union_dict()
        if self.worst_case is not None:
            d["worst_case"] = self._worst_case_dict()
        worst = self.between_worst()
        if worst is not None and self.between is not None and self.between_ci is not None:
            d["between"] = {
                "substeps": int(self.between.shape[1] + 1),
                "share": self.between.tolist(),
                "ci_low": self.between_ci[0].tolist(),
                "ci_high": self.between_ci[1].tolist(),
                "max": worst[0], "max_ci": [worst[1], worst[2]], "max_step": worst[3], "max_tau": worst[4],
                "exceeds_alpha": bool(worst[1] > self.alpha),
            }
        return d

    def check_finite(self) -> None:
        """Raise :class:`MonteCarloError` if any reported figure is NaN or infinite."""
        items: dict[str, Any] = {
            "violation": self.violation, "ci_low": self.ci_low, "ci_high": self.ci_high,
            "step_total": self.step_total, "step_total_ci": self.step_total_ci,
            "worst_ratio": self.worst_ratio, "path_collision": self.path_collision,
            "path_collision_ci": self.path_collision_ci, "workspace_exit": self.workspace_exit,
            "moment_error.mean": self.mean_error, "moment_error.cov": self.cov_error,
        }
        if self.exit_step is not None:
            items["exit_step"] = self.exit_step
        if self.union_planned is not None:
            items["union.planned"] = self.union_planned
        if isinstance(self.worst_case, UnionAttack):
            items["worst_case.mass"] = self.worst_case.mass
        if self.between is not None:
            items["between"] = self.between
        for key, value in items.items():
            if not np.all(np.isfinite(np.asarray(value, dtype=float))):
                raise MonteCarloError(
                    f"validate: family {self.family}: {key} is not finite (NaN or infinite); "
                    "the run is not a valid check"
                )


@dataclass(eq=False)
class ValidationReport:
    """Monte Carlo validation of one plan under several noise families.

    ``samples`` is the number of rollouts per family *asked for*; each family's
    :attr:`FamilyReport.samples` is the number actually run. After an interruption
    ``interrupted`` is True, the family that was running holds the completed chunks, and the
    families never started are listed in ``not_run``. ``skipped`` maps a family label to the
    reason it was not run (``worst-case`` on a plan without obstacles).
    """

    plan: PlanFile
    samples: int
    seed: int
    families: dict[str, FamilyReport]
    rollout_steps_per_s: float
    elapsed_s: float
    interrupted: bool = False
    skipped: dict[str, str] = field(default_factory=dict)
    not_run: list[str] = field(default_factory=list)

    @property
    def notes(self) -> list[str]:
        """One line per skipped family, for the user."""
        return [f"{name} skipped: {why}" for name, why in self.skipped.items()]

    @property
    def samples_run(self) -> dict[str, int]:
        return {k: v.samples for k, v in self.families.items()}

    def to_dict(self) -> dict[str, Any]:
        from ofdr import __version__

        plan = self.plan
        return {
            "ofdr_version": __version__,
            "samples": self.samples,
            "samples_run": self.samples_run,
            "interrupted": self.interrupted,
            "not_run": list(self.not_run),
            "skipped": dict(self.skipped),
            "seed": self.seed,
            "plan": {
                "path": None if plan.path is None else str(plan.path),
                "run_id": plan.run_id,
                "seed": plan.seed,
                "sha256": plan.sha256,
            },
            "mode": self.plan.mode,
            "alpha": self.plan.alpha,
            "risk_allocation": self.plan.risk_allocation,
            "risk_bound": self.plan.risk_bound,
            "walls": self.plan.walls,
            "steps": self.plan.steps,
            "obstacles": list(self.plan.obstacle_names),
            "rollout_steps_per_s": self.rollout_steps_per_s,
            "elapsed_s": self.elapsed_s,
            "families": {k: v.to_dict() for k, v in self.families.items()},
        }


class ClosedLoop:
    """The plan's closed loop, ready to simulate.

    The model (A, B, G, C, H, W, V), the relative-position maps ``rel``, the obstacle faces
    (``face_rows``, ``face_offsets``) and polygons (``vertices``, ``n_faces``) are ``plan.model``'s;
    nothing is rebuilt here. The rollouts are flown
    step by step as the robot would (predict, measure, correct) by :class:`~ofdr.montecarlo.flight.Flight`
    (the one implementation of the true dynamics and the filter, shared with ``ofdr run``) — independent
    of :func:`ofdr.belief.closed_loop.closed_loop`, whose matrices give the noise sensitivity that
    the ``worst-case`` attack needs (tests check that the two agree).

    Parameters
    ----------
    plan : PlanFile

    Raises
    ------
    ResultFileError
        If any array of the plan is NaN or infinite.
    """

    #: Fly nonlinear rollouts in one compiled call when numba is there (:attr:`compiled_flight`);
    #: False (on an instance or the class) takes the flight pieces, for comparison.
    use_compiled_flight: bool = True

    def __init__(self, plan: PlanFile) -> None:
        self.plan = plan
        self.model = geo = plan.model
        _check_plan_finite(plan, geo)
        nz = geo.A.shape[0]
        self.nz, self.q, self.r = nz, geo.G.shape[1], geo.H.shape[1]
        self.N = plan.steps
        self.F0 = sqrt_factor(plan.root_cov)
        self.D = nz + self.N * (self.q + self.r)
        # Obstacles, face-major flat: row f * n_obs + i is face f of obstacle i.
        n_obs, F = geo.face_offsets.shape if geo.face_offsets.shape[0] else (0, 1)
        self.n_obs, self.F = n_obs, F
        self._oo = geo.face_offsets.T.reshape(-1)
        M = geo.face_rows.transpose(1, 0, 2).reshape(F * n_obs, nz) if n_obs else np.zeros((0, nz))
        # Which rollouts are inside which obstacle (bucketed when a map has many pieces).
        self._inside = InsideTest(M, self._oo, n_obs, geo.vertices,
                                  np.array([zi is None for zi in geo.obstacle_z_index], dtype=bool))
        self._pos = list(plan.position_index)
        # The true dynamics, sensors and filter: the one implementation ofdr run flies too.
        self.dynamics: LinearDynamics | NonlinearDynamics = (
            LinearDynamics(geo) if geo.robot is None else NonlinearDynamics(geo))
        # With walls = "risk" leaving the room is inside the union (a violation).
        self.walls_risk = walls_are_risk(plan)
        self._substeps: dict[int, list[tuple[np.ndarray, np.ndarray]] | np.ndarray] = {}
        # A heading that turned once more than the plan's is the same heading: deviations from the
        # plan's moments wrap it (else one flight circling once shows as a 2π moment error).
        self._angles = (np.flatnonzero(self.dynamics.kernel.ang_z)
                        if isinstance(self.dynamics, NonlinearDynamics) else np.zeros(0, dtype=np.int64))

    @property
    def angles(self) -> np.ndarray:
        """Rows of the state that are angles (a heading), shape (k,) int: deviations wrap them."""
        return self._angles

    @property
    def Fw(self) -> np.ndarray:
        """Factor of the process noise covariance, ``Fw Fwᵀ = W``, shape (q, q)."""
        return self.dynamics.Fw

    @property
    def Fv(self) -> np.ndarray:
        """Factor of the measurement noise covariance, ``Fv Fvᵀ = V``, shape (r, r)."""
        return self.dynamics.Fv

    def flight(self) -> Flight:
        """The plan flown as exported: true dynamics, its policy ``u = K_t ẑ + k_t`` and the
        filter with its gains ``L_t`` (:mod:`ofdr.montecarlo.flight`)."""
        p = self.plan
        d = self.dynamics
        if isinstance(d, NonlinearDynamics):
            # The nonlinear truth, flown with the filter run online (Jacobians at the estimate, or
            # the UKF) and the saturated policy about the nominal.
            assert p.u_nominal is not None
            ukf = p.options.get("estimator") == "ukf"
            return Flight(d, OnlineNonlinearFilter(d, p.root_cov, ukf),
                          SaturatedPolicy(p.K, p.u_nominal, p.mean, d))
        return Flight(d, ScheduledGainFilter(d, p.L), AffinePolicy(p.K, p.k))

    def step_matrices(self, j: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(A, B, C)`` of step ``j`` of the (linearised) closed loop: the model's for a linear
        robot; a nonlinear one's Jacobians at the nominal ``(z̄_j, ū_j)`` (``C`` at ``z̄_{j+1}``)."""
        g, p = self.model, self.plan
        if g.robot is None:
            return g.A, g.B, g.C
        assert p.u_nominal is not None
        n, pr = g.n_robot, g.robot.p
        A, B, C = g.A.copy(), g.B.copy(), g.C.copy()
        A[:n, :n], B[:n] = g.robot.jacobians(p.mean[j, :n], p.u_nominal[j])
        C[:pr] = 0.0
        C[:pr, :n] = g.robot.measure_jacobian(p.mean[j + 1, :n])
        return A, B, C

    @property
    def compiled_flight(self) -> bool:
        """Whether :meth:`simulate` flies a nonlinear robot's rollouts through every step in one
        compiled call (:mod:`ofdr.montecarlo.rollouts`: the same arithmetic as the flight pieces,
        about 5x faster); False without numba, for a linear robot (a few dense products a step)
        and when :attr:`use_compiled_flight` is turned off."""
        return self.use_compiled_flight and HAVE_NUMBA and isinstance(self.dynamics, NonlinearDynamics)

    def _union_event(self, z: np.ndarray,
                     pos: np.ndarray) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
        """``(counts, outside, in_union)`` of states ``z (nz, R)`` at positions ``pos (2, R)``:
        rollouts inside each obstacle (None without obstacles), outside the room, and inside the
        union (any obstacle, or outside the room with walls = risk)."""
        p = self.plan
        outside = (p.workspace_normals @ pos > p.workspace_offsets[:, None]).any(axis=0)
        in_union = outside.copy() if self.walls_risk else np.zeros(z.shape[1], bool)
        counts = None
        if self.n_obs:
            counts, ins_any = self._inside(z, pos)
            in_union |= ins_any
        return counts, outside, in_union

    def _fly_compiled(self, z0: np.ndarray, eta: np.ndarray,
                      upto: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """True states and estimates of every step ``0..N``, shape (N + 1, nz, R) (:func:`rollouts.fly`),
        and the process noise as it entered, ``G F_w w_t``, shape (N, nz, R); with ``upto`` the steps
        ``0..upto`` only (``N`` read as ``upto`` in those shapes)."""
        from ofdr.montecarlo import rollouts

        p, d = self.plan, self.dynamics
        assert isinstance(d, NonlinearDynamics) and p.u_nominal is not None
        _, ws, vs = self.slices()
        R, N = eta.shape[1], self.N if upto is None else upto
        W = np.empty((N, self.nz, R))
        V = np.empty((N, d.HFv.shape[0], R))
        for t in range(N):  # the flight pieces' products, so the same noise to the bit
            np.matmul(d.GFw, eta[ws[t]], out=W[t])
            np.matmul(d.HFv, eta[vs[t]], out=V[t])
        Zs, Zhs = rollouts.fly(d.kernel, p.options.get("estimator") == "ukf", p.mean[: N + 1],
                               p.u_nominal[:N], p.K[:N], z0, p.root_mean, p.root_cov, W, V)
        return Zs, Zhs, W

    def states_at(self, t: int, eta: np.ndarray) -> np.ndarray:
        """True states of ``R`` rollouts at step ``t`` (flown no further), shape (nz, R).

        The same flight as :meth:`simulate`'s (compiled when :attr:`compiled_flight`, else the
        flight pieces), for the attack's search (:func:`ofdr.montecarlo.attack.tune_for_truth`).

        Parameters
        ----------
        t : int
            Step in ``0..N``.
        eta : numpy.ndarray, shape (D, R)
            Stacked standardised noise, as :meth:`simulate` takes it.

        Raises
        ------
        ValueError
            ``t`` outside ``0..N``.
        """
        if not 0 <= t <= self.N:
            raise ValueError(f"states_at: step {t} outside 0..{self.N}")
        init, ws, vs = self.slices()
        p = self.plan
        z = p.root_mean[:, None] + self.F0 @ eta[init]
        if self.compiled_flight:
            return self._fly_compiled(z, eta, upto=t)[0][t]
        zh = np.repeat(p.root_mean[:, None], eta.shape[1], axis=1)
        flight = self.flight()
        for j in range(t):
            z, zh, _ = flight.step(z, zh, j, eta[ws[j]], eta[vs[j]])
        return z

    def substep_maps(self, between: int) -> list[tuple[np.ndarray, np.ndarray]] | np.ndarray:
        """How the state moves between two samples, at the sub-steps ``τ = k / between`` of ``dt``
        (``k = 1 .. between − 1``), for :meth:`simulate`'s between-step check.

        The discrete model is read as a zero-order hold: the input is held over the step and the
        step's noise arrives at its end. A linear robot's ``z(τ dt) = A_τ z_t + B_τ u_t`` with
        ``[[A_τ, B_τ], [0, I]]`` the principal ``τ``-th power of ``[[A, B], [0, I]]`` (for the
        double integrator ``p + τ dt v + (τ dt)²/2 a``, the continuous motion under a held
        acceleration). A nonlinear robot's model is one Euler step of ``dt``; its sub-steps lie on
        that step's segment, ``z_t + τ (F(z_t, u_t) − z_t)``.

        Returns
        -------
        list of (A_τ, B_τ) for a linear robot, shapes (nz, nz), (nz, m); the ``τ`` values, shape
        (between − 1,), for a nonlinear one.

        Raises
        ------
        OptionError
            A linear model with no real continuous-time reading (``[[A, B], [0, I]]`` has an
            eigenvalue on the closed negative real axis).
        """
        cached = self._substeps.get(between)
        if cached is not None:  # every chunk asks again
            return cached
        taus = np.arange(1, between) / between
        if isinstance(self.dynamics, NonlinearDynamics):
            self._substeps[between] = taus
            return taus
        from scipy.linalg import fractional_matrix_power

        g = self.model
        nz, m = g.A.shape[0], g.B.shape[1]
        M = np.eye(nz + m)
        M[:nz, :nz], M[:nz, nz:] = g.A, g.B
        ev = np.linalg.eigvals(M)
        if np.any((np.abs(ev.imag) < 1e-12) & (ev.real <= 0.0)):
            raise OptionError("--between: the model's A has an eigenvalue on the negative real axis: it "
                              "has no real continuous-time reading between samples; drop --between")
        maps = []
        for tau in taus:
            P = np.real_if_close(fractional_matrix_power(M, tau), tol=1e6)
            if np.iscomplexobj(P):
                raise OptionError("--between: the model has no real continuous-time reading between "
                                  "samples; drop --between")
            maps.append((np.ascontiguousarray(P[:nz, :nz]), np.ascontiguousarray(P[:nz, nz:])))
        self._substeps[between] = maps
        return maps

    def slices(self) -> tuple[slice, list[slice], list[slice]]:
        """Positions in the stacked noise η of the initial state, each ``w_t`` and each ``v_{t+1}``."""
        nz, q, r, N = self.nz, self.q, self.r, self.N
        init = slice(0, nz)
        w = [slice(nz + t * q, nz + (t + 1) * q) for t in range(N)]
        base = nz + N * q
        v = [slice(base + t * r, base + (t + 1) * r) for t in range(N)]
        return init, w, v

    def _sensitivity(self, t: int) -> np.ndarray:
        """``∂[Z; Ẑ]_t / ∂η``, shape (2 nz, D)."""
        p, g, nz = self.plan, self.model, self.nz
        init, ws, vs = self.slices()
        S = np.zeros((2 * nz, self.D))
        S[:nz, init] = self.F0
        for j in range(t):
            Aj, Bj, Cj = self.step_matrices(j)
            Abar, Gbar = closed_loop(Aj, Bj, Cj, g.G, g.H, p.K[j], p.L[j])
            S = Abar @ S
            S[:, ws[j]] += Gbar[:, : self.q] @ self.Fw
            S[:, vs[j]] += Gbar[:, self.q :] @ self.Fv
        return S

    def critical(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Mahalanobis geometry of every step and obstacle, in the planner's whitened frames.

        Returns
        -------
        dist : (N+1, n_obs) distance from the planned mean to the obstacle's boundary (``inf``
            where the relative position has no uncertainty)
        Wh : (N+1, n_obs, 2, 2) whitening maps (:func:`ofdr.problem.geometry.whiten_polygons`)
        mu : (N+1, n_obs, 2) whitened planned mean
        near : (N+1, n_obs, 2) its nearest boundary point
        centre : (N+1, n_obs, 2) mean of the whitened polygon's vertices
        """
        p, g = self.plan, self.model
        cp = np.einsum("iaz,tzw,ibw->tiab", g.rel, p.cov, g.rel)
        Wh, vw, _, _ = whiten_polygons(cp, g.vertices, g.face_normals, g.face_offsets)
        mu = np.einsum("tiab,ibz,tz->tia", Wh, g.rel, p.mean)
        near, dist = nearest_boundary_point(mu, vw)
        real = np.arange(g.vertices.shape[1])[None, :] < g.n_faces[:, None]  # (n_obs, F')
        centre = (vw * real[..., None]).sum(axis=-2) / g.n_faces[:, None]
        lam = np.linalg.eigvalsh(cp)
        certain = lam[..., 0] <= WHITEN_JITTER * np.maximum(lam[..., 1], 1e-300)
        return np.where(certain, np.inf, dist), Wh, mu, near, centre

    def worst_case(self) -> WorstCase:
        """The most critical (step, obstacle) of the path — least Mahalanobis distance from the
        planned mean to the obstacle — and the noise directions that attack it.

        Raises
        ------
        NothingToAttack
            If the plan has no obstacles or no step with position uncertainty.
        """
        g = self.model
        if self.n_obs == 0:
            raise NothingToAttack("--noise worst-case: the plan has no obstacles to attack")
        dist, Wh_all, mu_all, near_all, centre_all = self.critical()
        if not np.any(np.isfinite(dist)):
            raise NothingToAttack("--noise worst-case: no step of the plan has position uncertainty")
        t, i = np.unravel_index(int(np.argmin(dist)), dist.shape)
        d, Wh, mu = float(dist[t, i]), Wh_all[t, i], mu_all[t, i]
        near, centre = near_all[t, i], centre_all[t, i]
        target = near + 1e-6 * (centre - near)  # a hair inside, next to the nearest point
        v = target - mu
        dprime = float(np.linalg.norm(v))
        vhat = v / dprime
        M = Wh @ g.rel[i] @ self._sensitivity(int(t))[: self.nz]  # whitened relative rows (2, D)
        gg = vhat @ M
        u = np.array([-vhat[1], vhat[0]]) @ M
        return WorstCase(int(t), int(i), d, 1.0 / (1.0 + dprime**2),
                         gg / np.linalg.norm(gg), u / np.linalg.norm(u), dprime)

    def union_attack(self, seed: int = 0, *, per_atom: int = SEARCH_ROLLOUTS) -> UnionAttack:
        """The union attack (:mod:`ofdr.montecarlo.attack`): at the step of the largest exact union
        value, noise whose state there follows the union SDP's worst-case law, all moments exact.
        For a nonlinear robot the law is then tuned on the nonlinear closed loop
        (:func:`~ofdr.montecarlo.attack.tune_for_truth`, ``per_atom`` rollouts per atom and
        candidate, drawn from a child of ``numpy.random.SeedSequence(seed)`` of its own).

        Raises
        ------
        NothingToAttack
            If the union is empty or its worst-case value is 0 at every step.
        """
        attack = build_union_attack(self)
        if isinstance(self.dynamics, NonlinearDynamics):
            attack = tune_for_truth(attack, self, seed, per_atom=per_atom)
        return attack

    def exit_bound(self) -> np.ndarray:
        """Per step, the exact worst-case probability of being outside the room (the walls' union
        alone, one SDP per step), shape (N+1,)."""
        walls, _ = union_obstacles(self.plan, walls=True, obstacles=False)
        return union_values(self.plan, walls)

    def draw(self, family: NoiseFamily, rng: np.random.Generator, R: int,
             wc: WorstCase | UnionAttack | None) -> np.ndarray:
        """Stacked standardised noise for ``R`` rollouts, shape (D, R) (one column a rollout)."""
        eta = family.standard(rng, (self.D, R))
        if family.name == "worst-case" and isinstance(wc, UnionAttack):
            return wc.draw(rng, eta)
        if family.name == "worst-case":
            assert isinstance(wc, WorstCase)
            q = 1.0 / (1.0 + wc.dprime**2)
            rare = rng.random(R) < q
            xi = np.where(rare, wc.dprime, -1.0 / wc.dprime)
            z2 = np.where(rare, 0.0, rng.standard_normal(R) / np.sqrt(1.0 - q))
            # Replace the components along g and u (orthonormal) by ξ and ζ₂.
            eta += np.outer(wc.g, xi - wc.g @ eta)
            eta += np.outer(wc.u, z2 - wc.u @ eta)
        return eta

    def simulate(self, eta: np.ndarray, keep: int = 0, estimate: bool = False,
                 between: int = 0) -> dict[str, Any]:
        """Fly ``R`` rollouts with stacked standardised noise ``eta``, shape (D, R).

        States are kept column-wise, ``(nz, R)``, so each step is a few dense matrix products.

        Parameters
        ----------
        eta : numpy.ndarray, shape (D, R)
        keep : int
            Positions of the first ``keep`` rollouts are returned (for the figure).
        estimate : bool
            Also return the moments of the estimate and of the filter error.

        Returns
        -------
        dict
            ``inside_counts (N+1, n_obs)``, ``any_counts (N+1,)`` (rollouts inside the union at each
            step: inside any obstacle, or outside the room when :attr:`walls_risk`),
            ``exit_counts (N+1,)`` (outside the room at each step), ``hit_count``, ``exit_count``
            (rollouts inside the union / outside the workspace at some step), ``dev_sum (N+1,
            nz)``, ``dev_outer (N+1, nz, nz)`` (sums of deviations of the true state from the
            planned mean, headings wrapped), ``xy (keep, N+1, 2)`` and ``hit_keep (keep,)`` of
            the first ``keep`` rollouts; with ``estimate`` also ``est_sum``, ``est_outer`` (the
            estimate's deviation from the planned mean) and ``err_sum``, ``err_outer`` (true state
            minus estimate), headings wrapped as well; with ``between`` also ``between_counts
            (N, between - 1)``: rollouts inside the union at the sub-steps ``k / between`` of each
            step (:meth:`substep_maps`).
        """
        p = self.plan
        R = eta.shape[1]
        N, nz, n_obs = self.N, self.nz, self.n_obs
        init, ws, vs = self.slices()
        flight = self.flight()
        z = p.root_mean[:, None] + self.F0 @ eta[init]
        zh = np.repeat(p.root_mean[:, None], R, axis=1)
        inside_counts = np.zeros((N + 1, n_obs), dtype=np.int64)
        any_counts = np.zeros(N + 1, dtype=np.int64)
        exit_counts = np.zeros(N + 1, dtype=np.int64)
        dev_sum = np.zeros((N + 1, nz))
        dev_outer = np.zeros((N + 1, nz, nz))
        extra: dict[str, np.ndarray] = {}
        if estimate:
            extra = {k: np.zeros((N + 1, nz)) for k in ("est_sum", "err_sum")}
            extra.update({k: np.zeros((N + 1, nz, nz)) for k in ("est_outer", "err_outer")})
        hit = np.zeros(R, bool)
        exit_ = np.zeros(R, bool)
        k = min(keep, R)
        xy = np.zeros((k, N + 1, 2))
        pos_idx = self._pos
        flown = self._fly_compiled(z, eta) if self.compiled_flight else None
        maps = self.substep_maps(between) if between > 1 else None
        between_counts = np.zeros((N, max(between - 1, 0)), dtype=np.int64)
        for t in range(N + 1):
            z_prev = z
            if flown is not None:  # every step already flown, rollout-major
                z, zh = flown[0][t], flown[1][t]  # the pieces' layouts: the same sums, bit for bit
            elif t > 0:
                j = t - 1
                z, zh, u = flight.step(z, zh, j, eta[ws[j]], eta[vs[j]])
            if maps is not None and t > 0:
                j = t - 1
                if isinstance(maps, list):  # linear: z(τ) = A_τ z_t + B_τ u_t
                    assert flown is None  # the compiled rollouts fly nonlinear robots only
                    subs = [A_k @ z_prev + B_k @ u for A_k, B_k in maps]
                else:  # nonlinear: on the Euler step's segment, z_t + τ (F(z_t, u_t) − z_t)
                    w = flown[2][j] if flown is not None else self.dynamics.GFw @ eta[ws[j]]
                    end = z - w
                    subs = [z_prev + tau * (end - z_prev) for tau in maps]
                for i_sub, z_sub in enumerate(subs):
                    in_union = self._union_event(z_sub, z_sub[pos_idx])[2]
                    between_counts[j, i_sub] = int(np.count_nonzero(in_union))
            pos = z[pos_idx]
            counts, outside, anyi = self._union_event(z, pos)
            exit_counts[t] = np.count_nonzero(outside)
            exit_ |= outside
            if counts is not None:
                inside_counts[t] += counts
            any_counts[t] += int(np.count_nonzero(anyi))
            hit |= anyi
            dev = wrap_differences(z - p.mean[t][:, None], self._angles)
            dev_sum[t] = dev.sum(axis=1)
            dev_outer[t] = dev @ dev.T
            if estimate:
                e = wrap_differences(zh - p.mean[t][:, None], self._angles)
                extra["est_sum"][t] = e.sum(axis=1)
                extra["est_outer"][t] = e @ e.T
                e = wrap_differences(z - zh, self._angles)
                extra["err_sum"][t] = e.sum(axis=1)
                extra["err_outer"][t] = e @ e.T
            if k:
                xy[:, t] = pos[:, :k].T
        return {"inside_counts": inside_counts, "any_counts": any_counts, "exit_counts": exit_counts,
                "hit_count": int(np.count_nonzero(hit)), "exit_count": int(np.count_nonzero(exit_)),
                "dev_sum": dev_sum, "dev_outer": dev_outer, "xy": xy, "hit_keep": hit[:k].copy(),
                **extra, **({"between_counts": between_counts} if between > 1 else {})}


def _check_plan_finite(plan: PlanFile, geo: StateModel) -> None:
    arrays = {
        "model.A": geo.A, "model.B": geo.B, "model.G": geo.G, "model.C": geo.C, "model.H": geo.H,
        "model.W": geo.W, "model.V": geo.V, "model.root_mean": plan.root_mean,
        "model.root_cov": plan.root_cov, "policy.K": plan.K, "policy.k": plan.k, "policy.L": plan.L,
        "path.mean": plan.mean, "path.cov": plan.cov, "path.risk_per_obstacle": plan.risk_per_obstacle,
        "obstacles.normals": geo.face_normals, "obstacles.offsets": geo.face_offsets,
        "workspace.normals": plan.workspace_normals, "workspace.offsets": plan.workspace_offsets,
    }
    if plan.risk_bound == "union":
        arrays["path.risk"] = plan.risk  # the planned union value the report compares with
    for key, a in arrays.items():
        if not np.all(np.isfinite(np.asarray(a, dtype=float))):
            raise ResultFileError(f"plan: {key} contains NaN or infinite values; nothing to validate")


def _check_chunk_finite(eta: np.ndarray, out: dict[str, Any], label: str) -> None:
    if not np.all(np.isfinite(eta)):
        raise MonteCarloError(f"validate: family {label} drew NaN or infinite noise; the run is not a "
                              "valid check")
    # Every true state of every step enters dev_sum / dev_outer: one NaN or inf anywhere shows here.
    if not (np.all(np.isfinite(out["dev_sum"])) and np.all(np.isfinite(out["dev_outer"]))):
        raise MonteCarloError(
            f"validate: family {label}: a simulated state became NaN or infinite (the closed loop "
            "overflows); the run is not a valid check"
        )


@dataclass(frozen=True, eq=False)
class _Acc:
    """Sums over the completed chunks of one family (replaced whole, never updated in place, so an
    interruption between two chunks leaves a consistent state)."""

    n: int = 0
    inside: Any = 0
    any: Any = 0
    dev_sum: Any = 0
    dev_outer: Any = 0
    hit: int = 0
    exit: int = 0
    xy: np.ndarray | None = None
    hit_keep: np.ndarray | None = None
    exit_step: Any = 0
    between: Any = None

    def add(self, R: int, out: dict[str, Any]) -> _Acc:
        first = self.xy is None
        b = out.get("between_counts")
        return _Acc(
            self.n + R, self.inside + out["inside_counts"], self.any + out["any_counts"],
            self.dev_sum + out["dev_sum"], self.dev_outer + out["dev_outer"],
            self.hit + out["hit_count"], self.exit + out["exit_count"],
            out["xy"] if first else self.xy, out["hit_keep"] if first else self.hit_keep,
            self.exit_step + out["exit_counts"],
            None if b is None else (b if self.between is None else self.between + b),
        )


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """``num / den`` elementwise; 0 where both are 0, NaN where only ``den`` is 0."""
    num, den = np.asarray(num, dtype=float), np.asarray(den, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.where(num > 0, np.nan, 0.0))


def _family_report(plan: PlanFile, label: str, acc: _Acc, allocated: np.ndarray,
                   wc: WorstCase | UnionAttack | None, exit_bound: np.ndarray | None = None,
                   walls_counted: bool = False) -> FamilyReport:
    n = acc.n
    viol = acc.inside / n
    lo, hi = wilson_interval(acc.inside, n)
    tot = acc.any / n
    tlo, thi = wilson_interval(acc.any, n)
    union = plan.risk_bound == "union"
    # The step's total allowance: the planned union value for a union plan (what the step was
    # decided against, <= alpha), else the sum of the obstacles' allocations.
    alloc_tot = np.asarray(plan.risk, dtype=float) if union else allocated.sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(alloc_tot > 0, tot / alloc_tot, np.where(tot > 0, np.inf, 0.0))
    exit_step = acc.exit_step / n
    plo, phi = wilson_interval(np.array(acc.hit), n)
    mean_dev = acc.dev_sum / n
    cov_emp = acc.dev_outer / n - np.einsum("ti,tj->tij", mean_dev, mean_dev)
    if n > 1:
        cov_emp *= n / (n - 1)
    scale = np.sqrt(np.maximum(np.trace(plan.cov, axis1=1, axis2=2), 1e-300))
    mean_err = np.linalg.norm(mean_dev, axis=1) / scale
    cov_norm = np.maximum(np.linalg.norm(plan.cov, axis=(1, 2)), 1e-300)
    cov_err = np.linalg.norm(cov_emp - plan.cov, axis=(1, 2)) / cov_norm
    rep = FamilyReport(
        family=label, violation=viol, ci_low=lo, ci_high=hi, allocated=allocated,
        bound=plan.risk_per_obstacle, step_total=tot, step_total_ci=(tlo, thi),
        worst_ratio=float(ratio.max()), worst_step=int(ratio.argmax()),
        path_collision=acc.hit / n, path_collision_ci=(float(plo), float(phi)),
        workspace_exit=acc.exit / n, mean_error=mean_err, cov_error=cov_err, worst_case=wc,
        rollouts_xy=acc.xy, rollouts_hit=acc.hit_keep, samples=n, alpha=plan.alpha,
        exit_step=exit_step, exit_step_ci=wilson_interval(acc.exit_step, n), walls_counted=walls_counted,
        exit_bound=exit_bound, union_planned=np.asarray(plan.risk, dtype=float) if union else None,
        union_method=plan.risk_method if union else None,
        between=None if acc.between is None else acc.between / n,
        between_ci=None if acc.between is None else wilson_interval(acc.between, n),
    )
    rep.check_finite()
    return rep


def validate(
    plan: PlanFile,
    families: list[NoiseFamily],
    samples: int = 10000,
    seed: int = 0,
    keep: int = 300,
    chunk_floats: int = 4_000_000,
    *,
    quiet: bool = False,
    progress: Callable[[str, int, int], bool | None] | None = None,
    time_limit_s: float | None = TIME_LIMIT_S,
    force: bool = False,
    between: int = 0,
) -> ValidationReport:
    """Monte Carlo validation of a plan.

    Parameters
    ----------
    plan : PlanFile
        From :func:`ofdr.results.schema.load_plan`.
    families : list of NoiseFamily
        Distinct families. ``worst-case`` is skipped with a note when the plan has nothing to
        attack, unless it is the only one (then :class:`NothingToAttack`). For a nonlinear robot
        its union attack is first tuned on the nonlinear closed loop
        (:func:`~ofdr.montecarlo.attack.tune_for_truth`: about 20 flights of a few thousand
        rollouts to the attacked step, from the seed's own search stream).
    samples : int
        Rollouts per family, in ``[1, MAX_SAMPLES]``.
    seed : int
        Each family draws from its own child of ``numpy.random.SeedSequence(seed)``.
    keep : int
        Rollouts per family whose positions are kept for the figure.
    chunk_floats : int
        Rollouts are simulated in chunks of about this many noise values (bounded memory).
    quiet : bool
        No progress bar. Without it a bar is drawn on stderr when stderr is a terminal.
    progress : callable, optional
        ``progress(family_label, rollouts_done, samples)`` after every chunk; returning True stops
        the run as Ctrl-C does (the report is marked interrupted).
    time_limit_s : float or None
        Refuse (:class:`OptionError` naming ``--samples``) a run estimated, from the rate of its
        first chunk, to take longer than this (default one hour). None: no limit.
    force : bool
        Run whatever the estimate.
    between : int
        0 (default): sample times only. ``S`` in 2..64: also count, at ``S − 1`` evenly spaced
        instants between every two samples, the rollouts inside the union (the motion between
        samples as :meth:`ClosedLoop.substep_maps` reads the model): the check of the planner's
        between-step rule (``FamilyReport.between``).

    Returns
    -------
    ValidationReport
        Marked ``interrupted`` when stopped by :class:`KeyboardInterrupt` or ``progress``; the
        completed chunks are kept.

    Raises
    ------
    OptionError
        Bad ``samples``, ``seed``, ``families``, or a run over the time limit.
    MonteCarloError
        A non-finite number in the noise, the simulated states or the figures.
    """
    if isinstance(samples, bool) or not isinstance(samples, numbers.Integral) or not (
            1 <= samples <= MAX_SAMPLES):
        raise OptionError(f"--samples: must be an integer in [1, {MAX_SAMPLES:.0e}], got {samples!r}")
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise OptionError(f"--seed: must be a non-negative integer, got {seed!r}")
    samples, seed = int(samples), int(seed)
    if isinstance(between, bool) or not isinstance(between, numbers.Integral) or not (
            between == 0 or 2 <= between <= MAX_BETWEEN):
        raise OptionError(f"--between: must be 0 (off) or an integer in [2, {MAX_BETWEEN}] (sub-steps "
                          f"per step), got {between!r}")
    between = int(between)
    if not families:
        raise OptionError("--noise: give at least one family")
    labels = [f.label for f in families]
    if len(set(labels)) != len(labels):
        raise OptionError(f"--noise: a family is listed twice ({', '.join(labels)})")
    loop = ClosedLoop(plan)
    if between:
        loop.substep_maps(between)  # refuses a model without a continuous-time reading, up front
    wcs: dict[str, WorstCase | UnionAttack] = {}
    skipped: dict[str, str] = {}
    attacks: dict[str, WorstCase | UnionAttack | NothingToAttack] = {}
    for fam in families:
        if fam.name == "worst-case":
            kind = fam.attack or ("union" if plan.risk_bound == "union" else "obstacle")
            if kind not in attacks:
                if kind == "union" and isinstance(loop.dynamics, NonlinearDynamics) and (
                        not quiet and sys.stderr.isatty()):  # before the bar: the search takes seconds
                    print("validate: worst-case: searching the law on the nonlinear closed loop ...",
                          file=sys.stderr, flush=True)
                try:
                    attacks[kind] = loop.union_attack(seed) if kind == "union" else loop.worst_case()
                except NothingToAttack as err:
                    attacks[kind] = err
            got = attacks[kind]
            if isinstance(got, NothingToAttack):
                if len(families) == 1:
                    raise got
                skipped[fam.label] = str(got).removeprefix("--noise worst-case: ")
            else:
                wcs[fam.label] = got
    walls_counted = loop.walls_risk
    exit_bound = loop.exit_bound() if walls_counted else None
    run = [f for f in families if f.label not in skipped]
    chunk = max(256, min(samples, chunk_floats // max(loop.D, 1)))
    children = dict(zip(labels, np.random.SeedSequence(seed).spawn(len(families)), strict=True))
    allocated = plan.allocated()
    reports: dict[str, FamilyReport] = {}
    interrupted = False
    not_run: list[str] = []
    total = samples * len(run)
    t0 = time.perf_counter()
    from tqdm import tqdm

    show = not quiet and sys.stderr.isatty()
    with tqdm(total=total, disable=not show, unit="rollout", unit_scale=True, leave=False,
              file=sys.stderr, desc="validate") as bar:
        for fi, fam in enumerate(run):
            bar.set_description(fam.label)
            rng = np.random.default_rng(children[fam.label])
            wc = wcs.get(fam.label)
            acc = _Acc()
            try:
                while acc.n < samples:
                    probing = fi == 0 and acc.n == 0
                    R = min(chunk, samples - acc.n)
                    tc = time.perf_counter()
                    # Overflow and NaN are caught by the explicit check below, not as warnings.
                    with np.errstate(over="ignore", invalid="ignore"):
                        eta = loop.draw(fam, rng, R, wc)
                        # ``between`` only when asked: a simulate replaced for a test need not take it.
                        extra = {"between": between} if between else {}
                        out = loop.simulate(eta, keep=keep if acc.n == 0 else 0, **extra)
                    _check_chunk_finite(eta, out, fam.label)
                    acc = acc.add(R, out)
                    bar.update(R)
                    if probing and not force and time_limit_s is not None:
                        per = (time.perf_counter() - tc) / R
                        est = per * (total - R)
                        if est > time_limit_s:
                            raise OptionError(
                                f"--samples: {samples:,} rollouts x {len(run)} "
                                f"{'family' if len(run) == 1 else 'families'} would take "
                                f"about {duration_text(est)} at the measured "
                                f"{(plan.steps + 1) / per / 1e6:.2g} M rollout-steps/s, over the "
                                f"limit of {duration_text(time_limit_s)}; lower --samples or pass --force"
                            )
                    if progress is not None and progress(fam.label, acc.n, samples):
                        interrupted = True
                        break
            except KeyboardInterrupt:
                interrupted = True
            if acc.n:
                reports[fam.label] = _family_report(plan, fam.label, acc, allocated, wc, exit_bound,
                                                    walls_counted)
            if interrupted:
                not_run = [f.label for f in run[fi + (1 if acc.n else 0):]]
                break
    elapsed = time.perf_counter() - t0
    steps = sum(r.samples for r in reports.values()) * (plan.steps + 1)
    return ValidationReport(plan, samples, seed, reports, steps / max(elapsed, 1e-12), elapsed,
                            interrupted=interrupted, skipped=skipped, not_run=not_run)
