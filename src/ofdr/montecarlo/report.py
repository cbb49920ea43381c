"""The report of a Monte Carlo check (:func:`ofdr.montecarlo.validate.validate`): per noise family
(:class:`FamilyReport`) and per plan (:class:`ValidationReport`), the ``worst-case`` family's
single-obstacle attack (:class:`WorstCase`), and the Wilson intervals the figures carry."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ofdr import __version__
from ofdr.errors import OfdrError
from ofdr.montecarlo.attack import UnionAttack
from ofdr.results.plan import Plan

Z95 = 1.959963984540054



class MonteCarloError(OfdrError):
    """A Monte Carlo run produced (or was given) a non-finite number: never reported as safe."""


def wilson_interval(k: np.ndarray, n: int, z: float = Z95) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval of a binomial proportion ``k / n`` (elementwise)."""
    k = np.asarray(k, dtype=float)
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo = np.where(k <= 0, 0.0, np.clip(centre - half, 0.0, 1.0))
    hi = np.where(k >= n, 1.0, np.clip(centre + half, 0.0, 1.0))
    return lo, hi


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
    cov_ratio: np.ndarray | None = None
    """Per step, ``λ_max(P⁻¹ S)`` of the flown position covariance ``S`` over the planned one ``P``
    (≤ 1: the flights inside the beliefs; NaN where ``P`` is singular), shape (N+1,)."""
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
                **({} if self.cov_ratio is None else {
                    "cov_ratio": [None if not np.isfinite(x) else float(x) for x in self.cov_ratio],
                    "max_cov_ratio": float(np.nanmax(self.cov_ratio, initial=0.0))}),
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

    plan: Plan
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
        """One line per skipped family, and for a calibrated plan one per family whose flown
        position covariance leaves the planned one at some step (``cov_ratio`` > 1), for the user."""
        out = [f"{name} skipped: {why}" for name, why in self.skipped.items()]
        cal = (getattr(self.plan, "doc", None) or {}).get("calibration") or {}
        if not cal.get("rounds"):
            return out
        covered = list(cal.get("families") or [])
        for name, fam in self.families.items():
            worst = np.nanmax(fam.cov_ratio, initial=0.0) if fam.cov_ratio is not None else 0.0
            if not worst > 1.0:
                continue
            if name in covered:
                out.append(f"{name}: the flown position covariance exceeds the planned one at some "
                           f"step (cov_ratio {worst:.3g}), a family the beliefs were calibrated on: "
                           "within the calibration's per-step 95 % confidence, or plan again with "
                           "more --calibration-rollouts")
            else:
                out.append(f"{name}: the flown position covariance exceeds the planned one at some "
                           f"step (cov_ratio {worst:.3g}); the beliefs were calibrated on "
                           f"{', '.join(covered)}, not on this law: for it, the risk columns are "
                           "what is checked")
        return out

    @property
    def samples_run(self) -> dict[str, int]:
        return {k: v.samples for k, v in self.families.items()}

    def to_dict(self) -> dict[str, Any]:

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


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """``num / den`` elementwise; 0 where both are 0, NaN where only ``den`` is 0."""
    num, den = np.asarray(num, dtype=float), np.asarray(den, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.where(num > 0, np.nan, 0.0))
