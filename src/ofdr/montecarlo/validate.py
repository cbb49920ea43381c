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

The simulated loop lives in :mod:`ofdr.montecarlo.closed_loop` and the report in
:mod:`ofdr.montecarlo.report`; their public names are importable from here as well.
"""

from __future__ import annotations

import numbers
import sys
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from typing import Any

import numpy as np

from ofdr.errors import OptionError
from ofdr.montecarlo.attack import UnionAttack
from ofdr.montecarlo.closed_loop import ClosedLoop, NothingToAttack
from ofdr.montecarlo.flight import NonlinearDynamics
from ofdr.montecarlo.noise import NoiseFamily
from ofdr.montecarlo.report import FamilyReport, MonteCarloError, ValidationReport, WorstCase, wilson_interval
from ofdr.results.plan import Plan
from ofdr.text import duration_text

__all__ = ["MAX_BETWEEN", "MAX_SAMPLES", "TIME_LIMIT_S", "ClosedLoop", "FamilyReport", "MonteCarloError",
           "NothingToAttack", "ValidationReport", "WorstCase", "parse_samples", "validate", "wilson_interval"]

#: Default limit, in seconds, on the estimated run time of :func:`validate` (``force`` lifts it).
TIME_LIMIT_S = 3600.0

#: Largest request accepted for ``samples`` at all (counts stay exact in int64 far beyond this).
MAX_SAMPLES = 10**15
#: Most sub-steps per step of ``validate(between=...)``.
MAX_BETWEEN = 64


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


def covariance_ratio(flown: np.ndarray, planned: np.ndarray) -> np.ndarray:
    """Per step, the largest eigenvalue of ``planned⁻¹ flown`` (the flown covariance in the planned
    metric), NaN where ``planned`` is not positive definite.

    Parameters
    ----------
    flown, planned : numpy.ndarray, shape (T, k, k)

    Returns
    -------
    numpy.ndarray, shape (T,)
    """
    out = np.full(flown.shape[0], np.nan)
    for t in range(flown.shape[0]):
        try:
            Lc = np.linalg.cholesky(planned[t])
        except np.linalg.LinAlgError:
            continue
        Y = np.linalg.solve(Lc, np.linalg.solve(Lc, flown[t]).T)
        out[t] = float(np.linalg.eigvalsh(0.5 * (Y + Y.T))[-1])
    return out


def _family_report(plan: Plan, label: str, acc: _Acc, allocated: np.ndarray,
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
    pos = np.asarray(plan.position_index)
    cov_ratio = covariance_ratio(cov_emp[:, pos][:, :, pos], plan.cov[:, pos][:, :, pos])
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
        cov_ratio=cov_ratio,
    )
    rep.check_finite()
    return rep


#: Draw and fly the next chunk in a thread while a chunk's figures are summed (the compiled
#: nonlinear flight only; the same noise and flights either way). False: one after the other.
DRAW_AHEAD = True


def validate(
    plan: Plan,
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
    plan : Plan
        From :func:`ofdr.results.reader.load_plan` or :meth:`PlanResult.to_plan
        <ofdr.results.result.PlanResult.to_plan>`.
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
    # With the compiled nonlinear flight (numba's threads, without the GIL) the next chunk's noise
    # is drawn and flown in a thread of its own while this chunk's figures are summed (numpy, one
    # core): the same draws from the same generator in the same order (one at a time), so the same
    # noise and the same flights, with no core idle while the figures or the noise are computed.
    ahead = (ThreadPoolExecutor(1, thread_name_prefix="ofdr-ahead") if loop.compiled_flight and DRAW_AHEAD
             else None)

    def draw(fam: NoiseFamily, rng: np.random.Generator, R: int,
             wc: WorstCase | UnionAttack | None, fly: bool = False) -> np.ndarray:
        with np.errstate(over="ignore", invalid="ignore"):  # thread-local: set in the drawing thread
            eta = loop.draw(fam, rng, R, wc)
            if fly:
                loop.fly_ahead(eta)
            return eta

    try:
        with tqdm(total=total, disable=not show, unit="rollout", unit_scale=True, leave=False,
                  file=sys.stderr, desc="validate") as bar:
            for fi, fam in enumerate(run):
                bar.set_description(fam.label)
                rng = np.random.default_rng(children[fam.label])
                wc = wcs.get(fam.label)
                acc = _Acc()
                pending: Future[np.ndarray] | None = None
                try:
                    while acc.n < samples:
                        probing = fi == 0 and acc.n == 0
                        R = min(chunk, samples - acc.n)
                        tc = time.perf_counter()
                        # Overflow and NaN are caught by the explicit check below, not as warnings.
                        with np.errstate(over="ignore", invalid="ignore"):
                            eta = pending.result() if pending is not None else draw(fam, rng, R, wc)
                            pending = None
                            R_next = min(chunk, samples - acc.n - R)
                            if ahead is not None and R_next > 0:
                                pending = ahead.submit(draw, fam, rng, R_next, wc, True)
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
                finally:
                    if pending is not None:  # stopped early: the chunk ahead is not used
                        pending.cancel()
                        wait([pending])
                    loop._ahead.clear()
                if acc.n:
                    reports[fam.label] = _family_report(plan, fam.label, acc, allocated, wc, exit_bound,
                                                        walls_counted)
                if interrupted:
                    not_run = [f.label for f in run[fi + (1 if acc.n else 0):]]
                    break
    finally:
        if ahead is not None:
            ahead.shutdown(cancel_futures=True)
    elapsed = time.perf_counter() - t0
    steps = sum(r.samples for r in reports.values()) * (plan.steps + 1)
    return ValidationReport(plan, samples, seed, reports, steps / max(elapsed, 1e-12), elapsed,
                            interrupted=interrupted, skipped=skipped, not_run=not_run)
