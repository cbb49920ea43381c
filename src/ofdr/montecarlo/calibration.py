"""Beliefs that bound the flight: a nonlinear plan's beliefs checked against its own flights on the
nonlinear truth, and the inflation of the planned covariances they need
(``docs/nonlinear.md#beliefs-that-bound-the-flight``).

A nonlinear robot's beliefs are the closed loop linearised about each edge's nominal; the truth
(the nonlinear model, the online filter's Jacobians at its estimate, saturated inputs) differs by
second-order terms that no moment set bounds (they depend on the noise's fourth moments). So ofdr
makes a statistical statement about each exported plan instead of a deterministic one:

1. plan with the covariances multiplied by ``c`` (:class:`~ofdr.belief.nonlinear.NonlinearPropagator`'s
   ``inflation``; ``c = 1`` is the linearisation);
2. fly the plan's own policy ``R`` times under each of :data:`FAMILIES` (noise with the planned
   moments) on the nonlinear truth and, at every step, compare the flown position moments with the
   planned ones in the planned metric: ``ρ_t = λ_max(P_t^{-1/2} S_t P_t^{-1/2})`` (flown covariance
   ``S_t``, planned ``P_t``) and the mean error ``β_t = ‖P_t^{-1/2} (m_t − μ_t)‖``, each raised to
   a one-sided upper confidence bound (:data:`Z_UPPER`: ``ρ`` by its sampling variance from the
   sample kurtosis along the worst direction, ``β`` by the χ²₂ radius of the mean's error);
3. the step is *covered* when ``need_t = (sqrt(ρ_t⁺) + β_t⁺ / κ_α)² <= 1`` with ``κ_α =
   sqrt((1 − α)/α)``: a law with mean ``μ + b`` and covariance ``S`` moves a half-space whose
   Cantelli bound at ``(μ, P)`` is ``α`` by at most ``‖P^{-1/2} b‖`` planned standard deviations,
   which widening the standard deviation by ``β/κ_α`` absorbs (the planned risk test at its
   threshold then still holds for the flown law);
4. flights farther than :data:`LOST_SIGMA` planned standard deviations from the plan at a step
   have left it for good (the local feedback cannot bring them back; under heavy tails about one
   in 10 000) and are counted, not averaged: a handful would otherwise decide the covariance,
   while what they can add to the step's risk is their probability;
5. the plan is *certified* when every step is covered and the lost share is at most
   :data:`LOST_SHARE_OF_ALPHA` · α (95 % Wilson bound); else ``c · max_t need_t`` (times
   :data:`REPLAN_MARGIN`) is the next plan's inflation (:func:`calibrated_plan`, at most
   :data:`~ofdr.options.CALIBRATION_ROUNDS` plans).

The statement: with about 95 % confidence at each step, for each tested family the flights of the
exported plan that stay within 10 planned σ have position moments inside its beliefs in the sense
of 3., so their chance of being in an obstacle is at most α, and the share that leaves (reported)
is at most a tenth of α more — not a bound for every law with the planned moments (that would
need bounded support or given fourth moments).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from ofdr.montecarlo.closed_loop import ClosedLoop
from ofdr.montecarlo.noise import parse_families
from ofdr.montecarlo.report import Z95, MonteCarloError, wilson_interval
from ofdr.options import CALIBRATION_ROUNDS, PlannerOptions, option_specs
from ofdr.planning.planner import Planner
from ofdr.results.result import build_result

if TYPE_CHECKING:
    from ofdr.problem.scenario import Scenario
    from ofdr.results.plan import Plan
    from ofdr.results.result import PlanResult

#: The noise families a calibration flies (heavier tails than Gaussian, lighter than ``sparse``,
#: whose kurtosis ``1/p`` would need far more rollouts for the same confidence).
FAMILIES = "gaussian,laplace,student-t:5"

_FAMILY_LABELS = tuple(FAMILIES.split(","))

#: One-sided normal quantile of the per-step upper confidence bounds (95 %).
Z_UPPER = 1.6448536269514722

#: One-sided 95 % radius of a 2-D Gaussian mean error in standard errors: sqrt(χ²₂ quantile).
CHI2_RADIUS = math.sqrt(-2.0 * math.log(0.05))

#: A re-plan's inflation over what the flights asked for: the next plan's path differs.
REPLAN_MARGIN = 1.1

#: Planned standard deviations (whitened distance) beyond which a flight counts as lost at a step.
LOST_SIGMA = 10.0

#: Largest share of lost flights (95 % upper bound, any step), as a share of α, a certified plan
#: may have: what the lost flights can add to a step's risk on top of α.
LOST_SHARE_OF_ALPHA = 0.1

#: The largest inflation a calibration asks for (the option's upper end).
MAX_INFLATION = float(option_specs()["inflation"].high or math.inf)


@dataclass(frozen=True, eq=False)
class Calibration:
    """How well one plan's beliefs cover its own flights (see the module).

    Attributes
    ----------
    inflation : float
        The factor the plan's covariances were computed with.
    required : float
        ``inflation · max_t need_t``: the smallest factor under which every step is covered.
    certified : bool
        ``required <= inflation`` and few enough lost flights (``lost_upper``).
    need : numpy.ndarray, shape (N + 1,)
        Per step, the largest over families of ``need_t`` (<= 1: covered).
    ratio : numpy.ndarray, shape (N + 1,)
        Per step, the largest over families of ``ρ_t`` (point estimate, no confidence bound).
    mean_error : numpy.ndarray, shape (N + 1,)
        Per step, the largest over families of ``β_t`` (point estimate, planned σ).
    lost : numpy.ndarray, shape (N + 1,)
        Per step, the largest over families of the share of lost flights (:func:`step_needs`).
    lost_upper : float
        Wilson 95 % upper bound of the largest lost share; a certified plan has it at most
        :data:`LOST_SHARE_OF_ALPHA` · α.
    worst_step : int
    worst_family : str
    families : tuple of str
    rollouts : int
        Per family.
    seed : int
        The flights' seed (``numpy.random.SeedSequence(seed)``, one child per family).
    """

    inflation: float
    required: float
    certified: bool
    need: np.ndarray
    ratio: np.ndarray
    mean_error: np.ndarray
    lost: np.ndarray
    lost_upper: float
    worst_step: int
    worst_family: str
    families: tuple[str, ...]
    rollouts: int
    seed: int

    @property
    def covered_share(self) -> float:
        """Share of steps whose need is <= 1."""
        return float(np.mean(self.need <= 1.0))

    def to_dict(self) -> dict[str, Any]:
        """Plain data for ``result.json``'s ``calibration.rounds``."""
        return {
            "inflation": self.inflation, "required": self.required, "certified": self.certified,
            "covered_share": self.covered_share, "worst_step": self.worst_step,
            "worst_family": self.worst_family, "families": list(self.families),
            "rollouts": self.rollouts, "seed": self.seed,
            "max_ratio": float(self.ratio.max(initial=0.0)),
            "max_mean_error": float(self.mean_error.max(initial=0.0)),
            "max_lost": float(self.lost.max(initial=0.0)), "lost_upper": self.lost_upper,
            "need": self.need.tolist(), "ratio": self.ratio.tolist(),
            "mean_error": self.mean_error.tolist(),
        }


def step_needs(flown: np.ndarray, mean: np.ndarray, cov: np.ndarray, alpha: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per step, the need, the covariance ratio, the mean error and the lost share of flown
    positions (module, 2.-3.).

    Flights farther than :data:`LOST_SIGMA` planned standard deviations from the planned mean at a
    step are *lost* there (they left the nominal for good: the local feedback cannot bring them
    back) and are left out of that step's moments: a handful of them would otherwise decide the
    covariance, while their probability is what they add to the risk.

    Parameters
    ----------
    flown : numpy.ndarray, shape (N + 1, 2, R)
        Flown positions, ``R >= 2`` rollouts.
    mean : numpy.ndarray, shape (N + 1, 2)
        Planned position means.
    cov : numpy.ndarray, shape (N + 1, 2, 2)
        Planned position covariances, positive definite.
    alpha : float
        The plan's risk level, in (0, 0.5].

    Returns
    -------
    need, ratio, mean_error, lost : numpy.ndarray, each shape (N + 1,)
        ``lost`` is the share of flights lost at each step.

    Raises
    ------
    MonteCarloError
        A planned covariance that is not positive definite, or a non-finite flown position.
    """
    R = flown.shape[2]
    if R < 2:
        raise MonteCarloError("calibration: needs at least 2 rollouts")
    if not np.all(np.isfinite(flown)):
        raise MonteCarloError("calibration: a flown position became NaN or infinite (the closed "
                              "loop overflows); the plan's beliefs cannot be checked")
    try:
        chol = np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        raise MonteCarloError("calibration: a planned position covariance is not positive definite; "
                              "there is no metric to compare the flights in") from None
    y = np.linalg.solve(chol, flown - mean[:, :, None])  # whitened by the planned covariance
    keep = np.einsum("tir,tir->tr", y, y) <= LOST_SIGMA**2
    n = np.maximum(keep.sum(axis=1), 2).astype(float)
    w = keep[:, None, :]
    m = np.where(w, y, 0.0).sum(axis=2) / n[:, None]
    yc = np.where(w, y - m[:, :, None], 0.0)
    S = yc @ yc.transpose(0, 2, 1) / (n - 1)[:, None, None]
    lam, U = np.linalg.eigh(S)
    rho = lam[:, -1]
    proj = np.einsum("ti,tir->tr", U[:, :, -1], yc)
    m2 = np.maximum((proj**2).sum(axis=1) / n, 1e-300)
    kurt = (proj**4).sum(axis=1) / n / m2**2
    rho_up = rho * (1.0 + Z_UPPER * np.sqrt(np.maximum(kurt - 1.0, 0.0) / n))
    beta = np.linalg.norm(m, axis=1)
    beta_up = beta + CHI2_RADIUS * np.sqrt(rho_up / n)
    kappa = math.sqrt((1.0 - alpha) / alpha)
    need = (np.sqrt(rho_up) + beta_up / kappa) ** 2
    return need, rho, beta, 1.0 - keep.mean(axis=1)


def fly(plan: Plan, rollouts: int = 2000, seed: int = 0, families: str = FAMILIES) -> list[np.ndarray]:
    """Fly ``plan``'s policy on the nonlinear truth, ``rollouts`` times per family.

    Parameters
    ----------
    plan : Plan
        A nonlinear robot's plan (``plan.u_nominal`` set), with a path.
    rollouts : int
        Per family, >= 2.
    seed : int
        Root of the flights' noise (one ``SeedSequence`` child per family).
    families : str
        Noise families as ``ofdr validate --noise`` takes them (not ``worst-case``).

    Returns
    -------
    list of numpy.ndarray, each shape (N + 1, 2, rollouts)
        Per family, the true positions at every step.
    """
    fams = parse_families(families)
    if any(f.name == "worst-case" for f in fams):
        raise MonteCarloError("calibration: the worst-case family is a search, not a law to calibrate on")
    loop = ClosedLoop(plan)
    pos = list(plan.position_index)
    out = []
    for fam, child in zip(fams, np.random.SeedSequence(seed).spawn(len(fams)), strict=True):
        rng = np.random.default_rng(child)
        with np.errstate(over="ignore", invalid="ignore"):
            eta = loop.draw(fam, rng, rollouts, None)
            out.append(loop.true_states(eta)[:, pos, :])
    return out


def calibrate(plan: Plan, rollouts: int = 2000, seed: int = 0, families: str = FAMILIES,
              flown: list[np.ndarray] | None = None) -> Calibration:
    """Fly ``plan`` on the nonlinear truth and say how well its beliefs cover the flights.

    Parameters
    ----------
    plan, rollouts, seed, families
        As :func:`fly` takes them.
    flown : list of numpy.ndarray, optional
        :func:`fly`'s output for these ``rollouts``, ``seed`` and ``families`` on a plan with the
        same policy (nominal, gains, root): its beliefs are judged against these flights, not new ones.

    Returns
    -------
    Calibration
    """
    fams = parse_families(families)
    if flown is None:
        flown = fly(plan, rollouts, seed, families)
    shape = (plan.steps + 1, 2, rollouts)
    if len(flown) != len(fams) or any(f.shape != shape for f in flown):
        raise MonteCarloError(f"calibration: flown must be {len(fams)} arrays of shape {shape} (one per "
                              "family, fly()'s output for this plan)")
    pos = list(plan.position_index)
    mean = np.asarray(plan.mean)[:, pos]
    cov = np.asarray(plan.cov)[:, pos][:, :, pos]
    c = float(plan.options.get("inflation", 1.0))
    needs, ratios, errors, losts = [], [], [], []
    for positions in flown:
        need, rho, beta, lost = step_needs(positions, mean, cov, plan.alpha)
        # Step 0 is the root: flown from the root covariance itself, planned as c times it — known,
        # not estimated (its sample would only add noise to the verdict).
        need[0], rho[0], beta[0], lost[0] = 1.0 / c, 1.0 / c, 0.0, 0.0
        needs.append(need)
        ratios.append(rho)
        errors.append(beta)
        losts.append(lost)
    need_all = np.array(needs)
    worst_f, worst_t = np.unravel_index(int(np.argmax(need_all)), need_all.shape)
    worst = float(need_all.max())
    lost_all = np.array(losts).max(axis=0)
    lost_up = float(wilson_interval(np.array([round(lost_all.max() * rollouts)]), rollouts)[1][0])
    return Calibration(
        inflation=c, required=c * worst,
        certified=worst <= 1.0 and lost_up <= LOST_SHARE_OF_ALPHA * plan.alpha,
        need=need_all.max(axis=0), ratio=np.array(ratios).max(axis=0),
        mean_error=np.array(errors).max(axis=0), lost=lost_all, lost_upper=lost_up,
        worst_step=int(worst_t), worst_family=fams[int(worst_f)].label,
        families=tuple(f.label for f in fams), rollouts=int(rollouts), seed=int(seed),
    )


def rollouts_to_certify(alpha: float) -> int:
    """The fewest flights per family with which a plan at ``alpha`` can be certified: with none
    lost, the lost share's Wilson 95 % upper bound ``z² / (R + z²)`` must be at most
    :data:`LOST_SHARE_OF_ALPHA` · α (765 at α = 0.05, 3 838 at α = 0.01). :func:`calibrated_plan`
    flies at least this many, whatever ``calibration_rollouts`` says."""
    share = LOST_SHARE_OF_ALPHA * alpha
    if not 0.0 < share < 1.0:
        raise ValueError(f"rollouts_to_certify: the lost share allowed, {share!r}, must be in (0, 1)")
    n = max(2, math.ceil(Z95**2 * (1.0 - share) / share) - 2)
    for _ in range(8):  # the closed form is exact up to rounding: a step or two at most
        if float(wilson_interval(np.zeros(1), n)[1][0]) <= share:
            return n
        n += 1
    raise AssertionError("unreachable: the Wilson bound at zero falls below the share")  # pragma: no cover


def calibrated_plan(scenario: Scenario, options: PlannerOptions,
                    run_once: Callable[[PlannerOptions], PlanResult],
                    step: Callable[[str], AbstractContextManager[Any]] | None = None) -> PlanResult:
    """Plan until the plan's beliefs cover its flights (``belief_bound = "calibrated"``).

    ``run_once(options)`` makes one plan (the caller's planner loop: progress bars, time limits);
    a linear robot's plan, a ``det`` plan (it ignores the covariances) or ``belief_bound =
    "linearised"`` is that one plan. Otherwise each
    plan with a path is calibrated (:func:`calibrate`; its seed from the planner's seed and the
    round), and while a plan is not certified the next one is made with the inflation its flights
    required (times :data:`REPLAN_MARGIN`), at most :data:`~ofdr.options.CALIBRATION_ROUNDS`
    rounds: first by re-checking the last plan's tree at that inflation (:func:`rechecked`, no new
    search), and only when no goal path survives that by a new search. The result's
    ``calibration`` records every round (``plan``: ``"planned"`` or ``"re-checked"``) and whether
    the returned plan is certified; when a wider plan finds no path the last plan with one is
    returned, not certified.
    ``step(text)``, if given, wraps each calibration flight (the CLI's progress line).
    """
    # det ignores the covariances: no inflation could change its plan.
    if scenario.robot.nonlinear is None or options.belief_bound != "calibrated" or options.mode == "det":
        return run_once(options)
    c = options.inflation
    # Fewer flights could never certify: their lost share's bound would exceed α/10 with none lost.
    rollouts = max(options.calibration_rollouts, rollouts_to_certify(options.alpha))
    rounds: list[dict[str, Any]] = []
    last: PlanResult | None = None
    spent = {"planning_s": 0.0, "calibration_s": 0.0, "plans": 0, "rechecks": 0}
    flights: tuple[tuple[np.ndarray, ...], int, list[np.ndarray]] | None = None  # policy, seed, flown
    for rnd in range(1, CALIBRATION_ROUNDS + 1):
        res, how = None, "re-checked"
        if last is not None:  # the last plan's tree at the wider beliefs first: no new search
            try:
                res = rechecked(scenario, replace(options, inflation=c), last)
            except KeyboardInterrupt:  # keep the last plan: interrupted, not certified
                last.interrupted = True
                last.calibration = _record(rounds, False, "not certified: interrupted while its "
                                           f"tree was re-checked at inflation {c:.3g}", spent)
                return last
            spent["planning_s"] += res.planning_s - last.planning_s
            spent["rechecks"] += 1
            if res.path is None:
                res = None
        if res is None:
            res, how = run_once(replace(options, inflation=c)), "planned"
            spent["planning_s"] += res.planning_s
            spent["plans"] += 1
        if res.path is None or res.interrupted:
            why = "was interrupted" if res.interrupted else "found no path to the goal"
            if last is None or res.interrupted:
                res.calibration = _record(rounds, False, f"not flown: the plan {why}", spent)
                return res
            last.calibration = _record(rounds, False, (
                f"not certified: the plan with inflation {c:.3g} {why}; this is the plan with "
                f"inflation {rounds[-1]['inflation']:.3g}, whose flights need {rounds[-1]['required']:.3g} "
                "(more iterations may find a path with the wider beliefs)"), spent)
            return last
        t0 = time.perf_counter()
        seed = int(np.random.SeedSequence([options.seed, rnd]).generate_state(1, np.uint64)[0])
        policy = _policy(res)
        reuse = flights is not None and _same(flights[0], policy)
        try:
            with (step or _no_step)(f"checking the beliefs (x{c:.3g}) against {len(_FAMILY_LABELS)} x "
                                    f"{rollouts} flights on the nonlinear truth"
                                    + (" (the last round's: the same policy)" if reuse else "")):
                plan = res.to_plan()
                if reuse:
                    assert flights is not None
                    seed, flown = flights[1], flights[2]
                else:
                    flown = fly(plan, rollouts, seed)
                flights = (policy, seed, flown)
                cal = calibrate(plan, rollouts=rollouts, seed=seed, flown=flown)
        except KeyboardInterrupt:  # keep the plan: interrupted, not certified
            res.interrupted = True
            res.calibration = _record(rounds, False, "not certified: interrupted during the "
                                      "calibration's flights", spent)
            return res
        spent["calibration_s"] += time.perf_counter() - t0
        rounds.append({**cal.to_dict(), "plan": how, "flights": "reused" if reuse else "flown"})
        last = res
        if cal.certified or rnd == CALIBRATION_ROUNDS or c >= MAX_INFLATION:
            note = "" if cal.certified else (
                f"not certified after {rnd} plans: the flights need inflation {cal.required:.3g} "
                f"(step {cal.worst_step}, {cal.worst_family}); plan with --inflation "
                f"{min(cal.required * REPLAN_MARGIN, MAX_INFLATION):.3g} or more iterations"
                if cal.required > cal.inflation else
                f"not certified after {rnd} plans: up to {cal.lost_upper:.2%} of the flights (95 % "
                f"bound) leave the plan for good, more than {LOST_SHARE_OF_ALPHA:g} alpha")
            res.calibration = _record(rounds, cal.certified, note, spent)
            return res
        c = min(max(cal.required * REPLAN_MARGIN, c * REPLAN_MARGIN), MAX_INFLATION)
    raise AssertionError("unreachable: the last round returns")  # pragma: no cover


def rechecked(scenario: Scenario, options: PlannerOptions, previous: PlanResult) -> PlanResult:
    """``previous``'s tree re-checked under ``options``' beliefs (a wider ``inflation``): every
    edge propagated and risk-checked again, parents first, the failing ones dropped with their
    subtrees (:meth:`~ofdr.planning.planner.Planner.replay`); the best goal node of what remains is
    the path. One plan's search serves several inflations while its path stays feasible: the
    nominal (iLQR) and the gains (TV-LQR) do not depend on the inflation and the online filter flies
    with the true noise, so a surviving path flies as before (EKF or UKF).

    The result's ``stats`` are ``previous``'s search's (plus ``rechecked_nodes``), its
    ``planning_s`` the search's and the re-check's.
    """
    planner = Planner(scenario, options, loop="python")
    kept = planner.replay(previous.tree.parent, previous.tree.target)
    res = build_result(planner)
    res.stats = {**previous.stats, "rechecked_nodes": kept, "loop": "python"}
    res.planning_s = previous.planning_s + planner.elapsed
    return res


def _policy(res: PlanResult) -> tuple[np.ndarray, ...]:
    """What a nonlinear plan's flights depend on: the flown root, the nominal states and inputs and
    the feedback gains (the online filter runs on the model's true noise, not on the beliefs)."""
    p = res.path
    assert p is not None and p.u_nominal is not None
    return (res.root_cov, p.mean, p.u_nominal, p.K)


def _same(a: tuple[np.ndarray, ...], b: tuple[np.ndarray, ...]) -> bool:
    return all(x.shape == y.shape and np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def calibration_text(record: dict[str, Any]) -> str:
    """One line on a result's ``calibration`` record (the CLI prints it under the plan's table)."""
    if not record.get("rounds"):
        return f"beliefs: not calibrated ({record.get('note') or 'no flights'})"
    last = record["rounds"][-1]
    flights = f"{len(last['families'])} families x {last['rollouts']} flights"
    plans, rechecks = record["plans"], record.get("rechecks", 0)
    work = f"{plans} plan{'s' if plans > 1 else ''}" + (
        f" + {rechecks} re-check{'s' if rechecks > 1 else ''} of a tree" if rechecks else "")
    if record["certified"]:
        return (f"beliefs: calibrated, the linearisation x{last['inflation']:.3g} covers the plan's "
                f"{flights} at every step ({work}, {record['calibration_s']:.1f} s of flights)")
    return f"beliefs: NOT certified: {record['note'].removeprefix('not certified: ')}"


def _no_step(text: str) -> AbstractContextManager[Any]:
    return nullcontext()


def _record(rounds: list[dict[str, Any]], certified: bool, note: str,
            spent: dict[str, float]) -> dict[str, Any]:
    """``result.json``'s ``calibration``: the verdict on the returned plan and every round."""
    return {"certified": certified, "inflation": rounds[-1]["inflation"] if rounds else None,
            "plans": int(spent["plans"]), "rechecks": int(spent["rechecks"]), "note": note,
            "families": list(_FAMILY_LABELS),
            "planning_s": spent["planning_s"], "calibration_s": spent["calibration_s"],
            "rounds": rounds}
