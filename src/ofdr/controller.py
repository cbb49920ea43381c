"""The plan's controller, for any control loop: measurement in, input out.

A plan's product is its output-feedback controller — the filter that turns measurements into an
estimate and the policy that turns the estimate into an input. :class:`Controller` is that
controller as an object a user's loop (a robot, MuJoCo, a simulator of their own) calls once per
time step ``dt``::

    ctrl = ofdr.Controller.from_plan("out/result.json")
    y = sense()                      # the first measurement (or None)
    while not ctrl.done:
        u = ctrl.step(y)             # fold y into the estimate, return this step's input
        apply(u)                     # hold it for dt
        y = sense()                  # None when no measurement arrived (a dropout)
        if ctrl.off_plan:            # the robot has left the plan: replan from ctrl.estimate
            ...

It is the same loop ``ofdr validate`` and ``ofdr run`` fly (``ofdr run`` flies through this
object): at step ``t`` the estimate ``ẑ_t`` holds every measurement up to ``y_t`` and the input is

* linear robot: ``u_t = K_t ẑ_t + k_t``, and the filter ``ẑ_{t+1} = ẑ⁻ + L (y_{t+1} − C ẑ⁻)``,
  ``ẑ⁻ = A ẑ_t + B u_t``, with the plan's exported gains ``L_t`` while every measurement has
  arrived (the filter the plan's promise is about) and the Kalman filter run online after a
  dropout (the gain and covariance computed as the robot goes);
* nonlinear robot: ``u_t = sat(ū_t + K_t (ẑ_t − z̄_t))`` (heading difference wrapped, inputs
  clipped to the robot's limits) and the EKF (Jacobians at the estimate) or UKF the plan was made
  with, run online.

Step 0: the plan's root belief (mean ``root_mean``, error covariance ``root_cov``) is the prior
conditioned on the first measurement when the plan's ``root`` is ``measured`` (the default); a
first measurement ``y_0`` given to :meth:`step` moves the estimate by the plan's root gain
(``ẑ_0 = root_mean + L_0 (y_0 − h(root_mean))``), the covariance is the root's. With
``root = prior`` or ``stationary`` the root gain is zero: the plan assumed no first measurement.

**Consistency monitor.** Two statistics tell the caller when the robot no longer flies the plan:

* the normalised innovation squared ``NIS_t = ν_tᵀ Σ_t⁻¹ ν_t`` (``ν`` the innovation, ``Σ`` its
  covariance as the filter predicts it) summed over a sliding window of the last ``window``
  measurements; a consistent filter gives mean ``p`` per measurement (whatever the noise law) and,
  with Gaussian noise, a χ² law with ``p · (measurements in the window)`` degrees of freedom: the
  monitor fires above its ``1 − false_alarm`` quantile (the model under-predicts the innovations:
  a bump, slip, a wrong sensor model, a moved obstacle);
* the estimate's squared Mahalanobis distance from the planned belief,
  ``d² = (ẑ_t − z̄_t)ᵀ Σ̄_t⁻¹ (ẑ_t − z̄_t)`` (``z̄, Σ̄`` the plan's mean and true-state covariance at
  step ``t``): the estimate varies about the planned mean with the plan's estimate covariance,
  which is below ``Σ̄``, so ``d²`` has mean at most ``nz`` and, Gaussian, is below the χ²(nz)
  ``1 − false_alarm`` quantile with at least that probability. The monitor fires above it (the
  robot is somewhere the plan's risk bound does not speak for).

The thresholds are exact false-alarm rates for Gaussian noise only; for other laws with the same
moments the statistics keep their means but not their quantiles (a heavier tail fires more often).
For a nonlinear robot ``Σ_t`` is the EKF's linearised innovation covariance (for the UKF the
statistical linearisation of its sensor about the predicted belief).
"""

from __future__ import annotations

import functools
import math
import numbers
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, cast

import numpy as np

from ofdr.belief import nonlinear as nl
from ofdr.belief.nonlinear import KernelModel
from ofdr.belief.online import online_step
from ofdr.errors import OfdrError
from ofdr.options import PlannerOptions
from ofdr.problem.geometry import wrap_differences
from ofdr.problem.model import StateModel
from ofdr.results.plan import Plan
from ofdr.results.reader import load_plan
from ofdr.results.result import PlanResult
from ofdr.run.replan import Replan, replan

#: Default sliding window of the innovation test, in measurements.
DEFAULT_WINDOW = 10
#: Default false-alarm probability of each test (per step, Gaussian noise).
DEFAULT_FALSE_ALARM = 1e-3


class ControllerError(OfdrError):
    """A controller cannot take this call: a measurement of the wrong size or not finite, a time
    that is not the next step's, a step after the plan is done, a plan with no path."""


class Schedule(Protocol):
    """What a controller flies: a plan's path and policy (a :class:`~ofdr.results.result.PathData`
    or a :class:`~ofdr.results.plan.Plan`)."""

    @property
    def K(self) -> np.ndarray: ...
    @property
    def k(self) -> np.ndarray: ...
    @property
    def L(self) -> np.ndarray: ...
    @property
    def mean(self) -> np.ndarray: ...
    @property
    def cov(self) -> np.ndarray: ...
    @property
    def filter_cov(self) -> np.ndarray: ...
    @property
    def u_nominal(self) -> np.ndarray | None: ...


@dataclass(frozen=True)
class MonitorReading:
    """The consistency monitor after the last measurement (plain data).

    Attributes
    ----------
    step : int
        The plan step the reading belongs to (the estimate ``ẑ_step``).
    nis : float
        Normalised innovation squared summed over the window (0 with no measurement in it).
    nis_dof : int
        Its degrees of freedom: ``p`` times the measurements in the window.
    nis_threshold : float
        The χ² ``1 − false_alarm`` quantile of ``nis_dof`` degrees of freedom (``inf`` when 0).
    distance2 : float
        Squared Mahalanobis distance of the estimate from the planned belief at ``step``.
    distance_threshold : float
        The χ²(nz) ``1 − false_alarm`` quantile.
    off_plan : bool
        Either statistic above its threshold.
    reason : str or None
        ``"innovations"``, ``"estimate"``, ``"innovations and estimate"``, or None.
    """

    step: int
    nis: float
    nis_dof: int
    nis_threshold: float
    distance2: float
    distance_threshold: float
    off_plan: bool
    reason: str | None


@functools.lru_cache(maxsize=256)
def _chi2_quantile(q: float, dof: int) -> float:
    """The χ² ``q`` quantile of ``dof`` degrees of freedom (``inf`` for none)."""
    from scipy.stats import chi2

    return float(chi2.ppf(q, dof)) if dof > 0 else math.inf


def _real(name: str, v: Any, what: str) -> float:
    """A real number (bool, complex and strings refused), as float."""
    if isinstance(v, bool | np.bool_) or not isinstance(v, numbers.Real):
        raise ControllerError(f"{name}: must be {what}, got {v!r}")
    return float(v)


class Controller:
    """A plan's filter and policy, stepped by the caller's loop (see the module docstring).

    Build it with :meth:`from_plan`; the constructor takes the pieces (``ofdr run`` uses it).

    Parameters
    ----------
    model : StateModel
        The environment-state model the plan was made with.
    schedule : Schedule
        The path and policy: ``K (N, m, nz)``, ``k (N, m)``, ``L (N, nz, p)``, ``mean (N + 1, nz)``,
        ``cov``, ``filter_cov (N + 1, nz, nz)``, ``u_nominal (N, m)`` (nonlinear robots, else None).
    root_mean : numpy.ndarray, shape (nz,)
    root_cov : numpy.ndarray, shape (nz, nz)
        The root belief: estimate and its error covariance at step 0.
    root_gain : numpy.ndarray, shape (nz, p)
        Gain of a first measurement ``y_0`` (zeros: the plan assumed none).
    dt : float
        Seconds per step (> 0).
    estimator : {"ekf", "ukf"}
        Nonlinear robots: the filter the plan was made with.
    gains : {"plan", "online"}
        Linear robots: ``"plan"`` flies the plan's exported gains while every measurement arrives
        (the Kalman filter online after a dropout); ``"online"`` runs the Kalman filter online
        throughout (the same filter when nothing is lost, tested; slower).
    window : int
        Measurements in the innovation test's sliding window (>= 1).
    false_alarm : float
        Per-test, per-step false-alarm probability under Gaussian noise, in (0, 0.5].
    plan : Plan, optional
        The plan read back (:meth:`from_plan` sets it; :meth:`replan` needs its scenario).
    """

    def __init__(self, model: StateModel, schedule: Schedule, *, root_mean: np.ndarray,
                 root_cov: np.ndarray, root_gain: np.ndarray, dt: float, estimator: str = "ekf",
                 gains: str = "plan", window: int = DEFAULT_WINDOW,
                 false_alarm: float = DEFAULT_FALSE_ALARM, plan: Any = None) -> None:
        if isinstance(window, bool) or not isinstance(window, int | np.integer) or not 1 <= window <= 100_000:
            raise ControllerError(f"window: must be an integer in [1, 100000] (measurements), got {window!r}")
        fa = _real("false_alarm", false_alarm, "a probability in (0, 0.5]")
        if not 0.0 < fa <= 0.5:
            raise ControllerError(f"false_alarm: must be a probability in (0, 0.5], got {false_alarm!r}")
        if estimator not in ("ekf", "ukf"):
            raise ControllerError(f"estimator: must be 'ekf' or 'ukf', got {estimator!r}")
        if gains not in ("plan", "online"):
            raise ControllerError(f"gains: must be 'plan' or 'online', got {gains!r}")
        self.dt = _real("dt", dt, "a time step in seconds > 0")
        if not (self.dt > 0 and math.isfinite(self.dt)):
            raise ControllerError(f"dt: must be a time step in seconds > 0, got {dt!r}")
        self.model = model
        self.plan = plan
        self.estimator = estimator
        self.gains = gains
        self.nz = int(model.nz)
        self.m = int(model.B.shape[1])
        self.p = int(model.C.shape[0])
        self.window = int(window)
        self.false_alarm = fa
        nz, p = self.nz, self.p
        self.root_mean = self._array("root_mean", root_mean, (nz,))
        self.root_cov = self._array("root_cov", root_cov, (nz, nz))
        self.root_gain = self._array("root_gain", root_gain, (nz, p))
        self._GWG = model.G @ model.W @ model.G.T
        self._HVH = model.H @ model.V @ model.H.T
        self._dist_q = _chi2_quantile(1.0 - fa, nz)
        self._fly: _LinearFilter | _NonlinearFilter = (
            _LinearFilter(model, self._GWG, self._HVH) if model.robot is None
            else _NonlinearFilter(model, estimator == "ukf"))
        # y_0's innovation covariance: the prior's, seen through the sensors at the root mean.
        self._root_innov_inv = self._fly.root_innovation_inverse(model.prior_cov, self.root_mean,
                                                                 self._HVH)
        self._u: np.ndarray | None = None  # the input of the step just flown
        self._u_next: np.ndarray | None = None  # the next input, if the filter step computed it
        self._reading: MonitorReading | None = None
        self._stats: tuple[float, float, int] = (0.0, 0.0, 0)
        self._no_gain = np.zeros((nz, p))
        self._gain = self._no_gain
        self._zh: np.ndarray = self.root_mean
        self._S: np.ndarray = self.root_cov
        self._observed = False
        self._t = self._elapsed = self._lost = 0
        self._scheduled = False
        self._initial = schedule
        self._load(schedule)
        self._restart(self.root_mean.copy(), self.root_cov.copy())

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_plan(cls, source: Any, *, gains: str = "plan", window: int = DEFAULT_WINDOW,
                  false_alarm: float = DEFAULT_FALSE_ALARM) -> Controller:
        """The controller of a plan.

        Parameters
        ----------
        source : PlanResult, Plan, str or pathlib.Path
            What :func:`ofdr.plan` returned, a plan read by :func:`ofdr.results.reader.load_plan`,
            or a ``result.json`` (or the run directory holding it). A file is read and checked as
            ``ofdr validate`` reads it (every policy term re-derived from the model).
        gains, window, false_alarm
            See the class.

        Raises
        ------
        ControllerError
            The plan reached no goal (there is no controller to fly), or ``source`` is none of the
            above.
        ResultFileError
            An unreadable or inconsistent ``result.json``.
        """
        if isinstance(source, PlanResult) and source.path is None:
            raise ControllerError("plan: it reached no goal, so it has no controller to fly; plan with "
                                  "more iterations or a larger alpha")
        if not isinstance(source, PlanResult | Plan | str | Path):
            raise ControllerError(f"plan: expected what ofdr.plan returned or a result.json path, got "
                                  f"{type(source).__name__}")
        plan = source if isinstance(source, Plan) else (
            source.to_plan() if isinstance(source, PlanResult) else load_plan(Path(source)))
        return cls(plan.model, plan, root_mean=plan.root_mean, root_cov=plan.root_cov,
                   root_gain=plan.root_gain, dt=plan.dt,
                   estimator=str(plan.options.get("estimator") or "ekf"), gains=gains, window=window,
                   false_alarm=false_alarm, plan=plan)

    # ------------------------------------------------------------------ state
    @property
    def steps(self) -> int:
        """Inputs in the plan being flown, ``N``."""
        return int(self._K.shape[0])

    @property
    def plan_step(self) -> int:
        """Index of the next input in the plan being flown (0 … N; 0 again after a replan)."""
        return self._t

    @property
    def elapsed(self) -> int:
        """Steps flown since :meth:`reset` (across replans): the next measurement's time is
        ``elapsed · dt``."""
        return self._elapsed

    @property
    def done(self) -> bool:
        """Every input of the plan has been given."""
        return self._t >= self.steps

    @property
    def estimate(self) -> np.ndarray:
        """The filter's estimate ``ẑ``, shape (nz,) (a copy)."""
        return self._zh.copy()

    @property
    def covariance(self) -> np.ndarray:
        """The filter's error covariance ``S``, shape (nz, nz) (a copy)."""
        return self._S.copy()

    @property
    def gain(self) -> np.ndarray:
        """The filter gain applied with the last measurement, shape (nz, p) (zeros when none
        arrived; the plan's ``L_t`` while on its gains)."""
        return self._gain.copy()

    @property
    def planned_mean(self) -> np.ndarray:
        """The plan's mean at the current step, shape (nz,)."""
        return cast(np.ndarray, self._mean[self._t].copy())

    @property
    def planned_covariance(self) -> np.ndarray:
        """The plan's true-state covariance at the current step, shape (nz, nz)."""
        return np.array(self._schedule.cov[self._t], dtype=float)

    @property
    def monitor(self) -> MonitorReading:
        """The consistency monitor's statistics after the last measurement."""
        if self._reading is None:
            nis, d2, s = self._stats
            n = len(self._nis)
            q_nis = _chi2_quantile(1.0 - self.false_alarm, self.p * n)
            bad_nis, bad_d = not nis <= q_nis, d2 > self._dist_q
            reason = ("innovations and estimate" if bad_nis and bad_d else "innovations" if bad_nis
                      else "estimate" if bad_d else None)
            self._reading = MonitorReading(step=s, nis=nis, nis_dof=self.p * n, nis_threshold=q_nis,
                                           distance2=d2, distance_threshold=self._dist_q,
                                           off_plan=reason is not None, reason=reason)
        return self._reading

    @property
    def off_plan(self) -> bool:
        """Whether the monitor says the robot has left the plan (see the module docstring)."""
        nis, d2, _ = self._stats
        return (not nis <= _chi2_quantile(1.0 - self.false_alarm, self.p * len(self._nis))
                or d2 > self._dist_q)

    # ------------------------------------------------------------------ the loop
    def reset(self, estimate: np.ndarray | None = None) -> None:
        """Back to step 0 of the plan the controller was built with (a replan it followed is
        dropped): the root belief, an empty monitor window.

        Parameters
        ----------
        estimate : numpy.ndarray, shape (nz,), optional
            An initial estimate of your own instead of the plan's root mean (the covariance stays
            the root's; the monitor then says how far it is from the plan's start).
        """
        zh = self.root_mean.copy()
        if estimate is not None:
            zh = self._vector("estimate", estimate, self.nz, "the environment state")
        if self._schedule is not self._initial:
            self._load(self._initial)
        self._restart(zh, self.root_cov.copy())

    def follow(self, schedule: Schedule) -> None:
        """Fly a new plan from the current belief (a replan rooted at :attr:`estimate` and
        :attr:`covariance`): its step 0 is now, after the measurement just observed.

        Call it between :meth:`observe` and :meth:`act` (``ofdr run`` does, when it replans).

        Parameters
        ----------
        schedule : Schedule
            The new plan's path and policy (e.g. a ``PathData``; its ``filter_cov[0]`` is this
            controller's covariance when the plan was made from it, and then a linear robot flies
            its exported gains again; otherwise the filter runs online).
        """
        if not self._observed:
            raise ControllerError(f"follow: observe the measurement at step {self._elapsed} first: the new "
                                  "plan starts from the belief that holds it")
        path = getattr(schedule, "path", schedule)  # a PlanResult: its path
        if not all(hasattr(path, a) for a in ("K", "k", "L", "mean", "cov", "filter_cov")):
            raise ControllerError(f"follow: expected a plan's path (PathData), got {type(schedule).__name__}")
        self._load(path)
        self._u = None  # step 0 of the new plan is the current belief, already observed
        self._u_next = None
        self._lost = 0
        self._scheduled = self._on_schedule()
        self._read()

    def replan(self, *, iterations: int | None = None, seed: int = 0,
               budget: float | None = None) -> Replan:
        """Plan anew from the current belief and fly the new plan if one is found (what to do when
        :attr:`off_plan` fires and the robot can wait for a plan).

        The scenario and options are the plan's (its ``result.json`` holds both); the new plan's
        root is :attr:`estimate` with the error covariance :attr:`covariance`, cross-covariances
        with estimated obstacles included, as ``ofdr run`` replans. Call it between
        :meth:`observe` and :meth:`act`.

        Parameters
        ----------
        iterations : int, optional
            Planner iterations (default: the plan's).
        seed : int
            The replan's planner seed.
        budget : float, optional
            Seconds of planning at most.

        Returns
        -------
        ofdr.run.replan.Replan
            ``found``, the new ``path``, ``planning_s``, and when nothing was found the ``reason``
            (the old plan is then kept).
        """

        if self.plan is None:
            raise ControllerError("replan: this controller was built from its pieces; build it with "
                                  "Controller.from_plan to replan with the plan's scenario and options")
        if not self._observed:
            raise ControllerError(f"replan: observe the measurement at step {self._elapsed} first: the new "
                                  "plan starts from the belief that holds it")
        scenario = self.plan.scenario
        options = PlannerOptions.from_mapping(self.plan.options)
        rp = replan(scenario, self.model, options, self._zh.copy(), self._S.copy(), self._elapsed,
                    seed=seed, budget=budget,
                    iterations=options.iterations if iterations is None else int(iterations))
        if rp.found:
            assert rp.path is not None
            self.follow(rp.path)
        return rp

    def step(self, y: np.ndarray | None, t: float | None = None) -> np.ndarray:
        """Fold the measurement of this step into the estimate and return this step's input
        (:meth:`observe` then :meth:`act`).

        Parameters
        ----------
        y : numpy.ndarray, shape (p,), or None
            The measurement taken at this step's time (after the previous input was held for
            ``dt``; at step 0 the first measurement); None: none arrived (the filter predicts).
        t : float, optional
            The time of ``y`` in seconds since the start (:meth:`reset`); checked to be the next
            step's, ``elapsed · dt``, within half a step.

        Returns
        -------
        numpy.ndarray, shape (m,)
            The input to hold until the next step.

        Raises
        ------
        ControllerError
            ``y`` of the wrong size, not real or not finite, ``t`` not the next step's time, or
            the plan done.
        """
        self.observe(y, t)
        return self.act()

    def observe(self, y: np.ndarray | None, t: float | None = None) -> None:
        """Fold the measurement of this step into the estimate (predicting with the last input).

        At step 0, ``y`` is the first measurement: it moves the estimate by the plan's root gain
        (zero unless the plan's ``root`` is ``measured``), the covariance is the root's. After the
        plan's last input (:attr:`done`) this folds in the final measurement, for an up-to-date
        estimate and monitor.

        Parameters
        ----------
        y, t
            As :meth:`step`.

        Raises
        ------
        ControllerError
            As :meth:`step`; also a second call without :meth:`act` between.
        """
        if self._observed:
            raise ControllerError(
                f"observe: the measurement at step {self._elapsed} was observed already; "
                + ("the plan is done: reset() or follow() a new plan" if self.done
                   else "call act() for its input (or step(y) for both)"))
        if t is not None:
            self._check_time(t)
        yv = None if y is None else self._vector("y", y, self.p, "the plan's sensors")
        nis: float | None
        d2: float | None = None
        self._u_next = None
        if self._t == 0 and self._u is None:  # step 0: the root belief, with y_0 by the root gain
            nis = None
            self._gain = self._no_gain
            if yv is not None and self.root_gain.any():
                innov = self._fly.innovation(yv, self._zh)
                self._zh = self._zh + self.root_gain @ innov
                nis = float(innov @ self._root_innov_inv @ innov)
                self._gain = self.root_gain
        else:
            assert self._u is not None
            if yv is None:
                self._lost += 1
                self._scheduled = False
            if self._scheduled and yv is not None:
                assert isinstance(self._fly, _LinearFilter)
                self._zh, nis, d2, self._u_next = self._fly.scheduled(self._t - 1, self._zh, self._u, yv)
                self._S = self._filter_cov[self._t]
                self._gain = self._L[self._t - 1]
            else:
                self._zh, self._S, nis, d2, self._u_next = self._fly.online(self._t, self._zh, self._S,
                                                                            self._u, yv)
                self._gain = self._fly.gain
        if nis is not None:
            self._nis.append(nis if math.isfinite(nis) else math.inf)
        self._read(d2)
        self._observed = True

    def act(self) -> np.ndarray:
        """This step's input from the estimate (the second half of :meth:`step`).

        Returns
        -------
        numpy.ndarray, shape (m,)

        Raises
        ------
        ControllerError
            Before this step's :meth:`observe`, after the plan's last input, or when the estimate
            is no longer finite.
        """
        if not self._observed:
            raise ControllerError(f"act: observe the measurement at step {self._elapsed} first (observe(y), "
                                  "or observe(None) when none arrived)")
        if self.done:
            raise ControllerError(f"act: the plan's {self.steps} inputs have all been given (done); reset() "
                                  "to fly it again, or follow() a new plan")
        if not np.isfinite(self._zh).all():
            raise ControllerError("act: the estimate is no longer finite (a measurement far outside the "
                                  "sensors' range?); reset() from a belief of your own")
        u = self._u_next if self._u_next is not None else self._fly.policy(self._t, self._zh)
        self._u = u
        self._t += 1
        self._elapsed += 1
        self._observed = False
        return u.copy()

    # ------------------------------------------------------------------ helpers
    def _load(self, schedule: Schedule) -> None:
        """Take a plan's arrays (checked against the model) and what the monitor needs of them."""
        nz, m, p = self.nz, self.m, self.p
        K = np.asarray(schedule.K, dtype=float)
        N = K.shape[0] if K.ndim == 3 else -1
        shapes = {"K": (K, (N, m, nz)), "k": (schedule.k, (N, m)), "L": (schedule.L, (N, nz, p)),
                  "mean": (schedule.mean, (N + 1, nz)), "cov": (schedule.cov, (N + 1, nz, nz)),
                  "filter_cov": (schedule.filter_cov, (N + 1, nz, nz))}
        if self.model.robot is not None:
            if schedule.u_nominal is None:
                raise ControllerError("plan: a nonlinear robot's plan needs its nominal inputs (u_nominal)")
            shapes["u_nominal"] = (schedule.u_nominal, (N, m))
        arrays = {}
        for key, (a, want) in shapes.items():
            arr = np.asarray(a, dtype=float)
            if N < 0 or arr.shape != want:
                need = ", ".join("N" if i == 0 and N < 0 else str(d) for i, d in enumerate(want))
                raise ControllerError(f"plan: {key} has shape {arr.shape}, this robot's plan of N steps "
                                      f"needs ({need})")
            arrays[key] = arr
        self._schedule = schedule
        self._K, self._k, self._L = arrays["K"], arrays["k"], arrays["L"]
        self._mean, self._filter_cov = arrays["mean"], arrays["filter_cov"]
        self._u_nominal = arrays.get("u_nominal")
        cov = arrays["cov"]
        self._cov_inv = np.linalg.pinv(0.5 * (cov + np.swapaxes(cov, 1, 2)), hermitian=True)
        self._fly.follow(self._K, self._k, self._u_nominal, self._mean, self._filter_cov, self._L,
                         self._cov_inv)
        self._t = 0

    def _on_schedule(self) -> bool:
        """The plan's exported gains hold while the filter covariance is the plan's (linear robots)."""
        return (self.model.robot is None and self.gains == "plan" and self._lost == 0
                and np.array_equal(self._S, self._filter_cov[0]))

    def _restart(self, zh: np.ndarray, S: np.ndarray) -> None:
        """Step 0 of the loaded plan from the belief ``(zh, S)``; an empty monitor window."""
        self._t = 0
        self._elapsed = 0  # steps flown since the reset, across replans
        self._zh, self._S = zh, S
        self._u = None
        self._u_next = None
        self._observed = False
        self._nis: deque[float] = deque(maxlen=self.window)
        self._lost = 0  # measurements lost (a dropout takes the filter off the plan's gains)
        self._scheduled = self._on_schedule()
        self._read()

    def _read(self, d2: float | None = None) -> None:
        """The monitor's statistics for the current estimate (``d2`` if known; the reading itself
        is made on request). The window's sum is re-added each time (a few terms; a running sum
        would carry an infinity or rounding along)."""
        s = self._t
        if d2 is None:
            d = self._fly.difference(self._zh, self._mean[s])
            d2 = float(d @ (self._cov_inv[s] @ d))
        self._stats = (math.fsum(self._nis) if self._nis else 0.0, d2, s)
        self._reading = None

    def _check_time(self, t: Any) -> None:
        tf = _real("t", t, "a time in seconds since the start")
        if not math.isfinite(tf):
            raise ControllerError(f"t: must be a finite time in seconds, got {t!r}")
        k = self._elapsed
        if abs(tf - k * self.dt) > 0.5 * self.dt:
            raise ControllerError(
                f"t: {tf:g} s is not the next step's time (step {k} at {k * self.dt:g} s, "
                f"dt = {self.dt:g} s); call step once per dt, with t counted from the start")

    @staticmethod
    def _array(name: str, v: Any, shape: tuple[int, ...]) -> np.ndarray:
        try:
            a = np.array(v, dtype=float)
        except (TypeError, ValueError):
            raise ControllerError(f"{name}: must be a real array of shape {shape}") from None
        if a.shape != shape or not np.isfinite(a).all():
            raise ControllerError(f"{name}: must be a finite array of shape {shape}, got shape {a.shape}")
        return a

    @staticmethod
    def _vector(name: str, v: Any, n: int, what: str) -> np.ndarray:
        if type(v) is np.ndarray and v.shape == (n,) and v.dtype == np.float64:
            vals = v.tolist()  # the common case, checked on Python floats (cheaper than a ufunc for a few)
            if all(map(math.isfinite, vals)):
                return np.array(vals)
        a = np.asarray(v) if isinstance(v, np.ndarray | list | tuple) else None
        if a is None or a.dtype.kind not in "iuf" or a.dtype == bool:
            got = f"dtype {a.dtype}" if a is not None else repr(v)
            raise ControllerError(f"{name}: must be an array of {n} real numbers ({what}), got {got}")
        a = a.astype(float)
        if a.shape != (n,):
            if a.size == n and a.ndim == 2 and 1 in a.shape:
                a = a.reshape(-1)
            else:
                none = " or None when no measurement arrived" if name == "y" else ""
                raise ControllerError(f"{name}: {what} give {n} values, got shape {a.shape}; pass an "
                                      f"array of shape ({n},){none}")
        if not np.isfinite(a).all():
            fix = "; pass None when a measurement is missing" if name == "y" else ""
            raise ControllerError(f"{name}: contains NaN or inf{fix}")
        return a.copy()


# ----------------------------------------------------------------------------- the filters
def _whitener(P: np.ndarray) -> np.ndarray:
    """``W`` with ``Wᵀ W = P`` for PSD ``P`` (batched, shape (..., n, n)): ``‖W x‖² = xᵀ P x``."""
    lam, U = np.linalg.eigh(0.5 * (P + np.swapaxes(P, -1, -2)))
    return cast(np.ndarray, np.sqrt(np.clip(lam, 0.0, None))[..., :, None] * np.swapaxes(U, -1, -2))


#: An online filter step's result: ``ẑ_t, S_t``, the NIS (None without a measurement), ``d²``, ``u_t``.
_Stepped = tuple[np.ndarray, np.ndarray, float | None, float, np.ndarray | None]


class _OnlineFilter:
    """The filter run online, one compiled call a step (:func:`ofdr.belief.online.online_step`):
    the Kalman filter of a linear robot (its constant Jacobians) or a nonlinear robot's EKF, the
    monitor's statistics and the next input."""

    def __init__(self, model: StateModel, km: KernelModel) -> None:
        self.km = km
        self._kernel = online_step
        self._head = (km.code, km.fp, km.ip, km.A, km.B, km.C, km.landmarks, km.n, km.pr, km.GWG, km.HVH,
                      km.ang_z, km.ang_y)
        nz, m, p = model.nz, model.B.shape[1], model.C.shape[0]
        self._nz, self._m, self._p = nz, m, p
        self._no_y = np.zeros(p)
        self._zero = np.zeros(nz)

    def follow(self, K: np.ndarray, ubar: np.ndarray, zbar: np.ndarray | None, mean: np.ndarray,
               cov_inv: np.ndarray) -> None:
        """The policy ``u_t = sat(ū_t + K_t (ẑ − z̄_t))`` (``zbar`` None: ``z̄ = 0``, affine)."""
        c = np.ascontiguousarray
        self.K, self.ubar, self.mean, self.cov_inv = c(K), c(ubar), c(mean), c(cov_inv)
        self.zbar = None if zbar is None else c(zbar)

    def step(self, t: int, zh: np.ndarray, S: np.ndarray, u: np.ndarray,
             y: np.ndarray | None) -> _Stepped:
        """Step ``t − 1 → t``: ``ẑ_t``, ``S_t``, the NIS (None without ``y``), ``d²`` and ``u_t``
        (None after the last step)."""
        N = self.K.shape[0]
        has_next = t < N
        j = t if has_next else N - 1
        zbar = self._zero if self.zbar is None else self.zbar[j]
        zh_out = np.empty(self._nz)
        S_out = np.empty((self._nz, self._nz))
        u_out = np.empty(self._m)
        self.gain = np.empty((self._nz, self._p))
        km = self.km
        nis, d2 = self._kernel(*self._head, np.ascontiguousarray(zh), np.ascontiguousarray(S),
                               np.ascontiguousarray(u, dtype=float), self._no_y if y is None else y,
                               y is not None, zbar, self.ubar[j], self.K[j], km.ulo, km.uhi, has_next,
                               self.mean[t], self.cov_inv[t], zh_out, S_out, u_out, self.gain)
        return zh_out, S_out, (None if y is None else float(nis)), float(d2), (u_out if has_next else None)


class _LinearFilter:
    """The linear robot: the plan's own filter (exported gains) as one product a step while every
    measurement arrives; the Kalman filter run online after a dropout."""

    def __init__(self, model: StateModel, GWG: np.ndarray, HVH: np.ndarray) -> None:
        self.A, self.B, self.C = model.A, model.B, model.C
        self.GWG, self.HVH = GWG, HVH
        self._online = _OnlineFilter(model, KernelModel.of(model))
        self.gain = np.zeros((model.nz, model.C.shape[0]))

    def follow(self, K: np.ndarray, k: np.ndarray, u_nominal: np.ndarray | None, mean: np.ndarray,
               filter_cov: np.ndarray, L: np.ndarray, cov_inv: np.ndarray) -> None:
        self.K, self.k = K, k
        self._M = self._fused(K, k, mean, filter_cov, L, cov_inv)
        nz, p, m = self.A.shape[0], self.C.shape[0], self.B.shape[1]
        self._x = np.zeros(nz + m + p + 1)
        self._x[-1] = 1.0
        self._cut = (nz, nz + p, nz + p + m)
        self._online.follow(K, k, None, mean, cov_inv)

    def _fused(self, K: np.ndarray, k: np.ndarray, mean: np.ndarray, filter_cov: np.ndarray,
               L: np.ndarray, cov_inv: np.ndarray) -> np.ndarray:
        """The plan's filter step, the next input and the monitor's whitened vectors as one
        matrix per step:
        ``M_t [ẑ_t; u_t; y_{t+1}; 1] = [ẑ_{t+1}; W_t ν; u_{t+1}; D_{t+1} (ẑ_{t+1} − z̄_{t+1})]``.

        ``ẑ_{t+1} = (I − L_t C)(A ẑ_t + B u_t) + L_t y_{t+1}``, ``ν = y_{t+1} − C (A ẑ_t + B u_t)``,
        ``u_{t+1} = K_{t+1} ẑ_{t+1} + k_{t+1}`` (zero after the last step); ``W_tᵀ W_t = Σ_t⁻¹``
        with ``Σ_t = C (A S_t Aᵀ + GWGᵀ) Cᵀ + HVHᵀ`` the innovation covariance the exported gains
        assume, ``D_tᵀ D_t`` the inverse of the planned covariance at ``t``. Shape
        (N, 2 nz + p + m, nz + m + p + 1). One product a step (a handful of small products would
        cost more than their arithmetic).
        """
        A, B, C = self.A, self.B, self.C
        N, m, nz = K.shape
        p = C.shape[0]
        M = np.zeros((N, 2 * nz + p + m, nz + m + p + 1))
        if N == 0:
            return M
        S = filter_cov[:-1]
        Sigma = C @ (A @ S @ A.T + self.GWG) @ C.T + self.HVH
        W = _whitener(np.linalg.inv(0.5 * (Sigma + np.swapaxes(Sigma, 1, 2))))  # (N, p, p)
        D = _whitener(cov_inv[1:])  # (N, nz, nz)
        IKC = np.eye(nz) - L @ C  # (N, nz, nz)
        Z = np.concatenate([IKC @ A, IKC @ B, L, np.zeros((N, nz, 1))], axis=2)  # ẑ_{t+1} rows
        nu = np.concatenate([np.broadcast_to(-C @ A, (N, p, nz)), np.broadcast_to(-C @ B, (N, p, m)),
                             np.broadcast_to(np.eye(p), (N, p, p)), np.zeros((N, p, 1))], axis=2)
        M[:, :nz] = Z
        M[:, nz:nz + p] = W @ nu
        K_next = np.concatenate([K[1:], np.zeros((1, m, nz))])
        k_next = np.concatenate([k[1:], np.zeros((1, m))])
        M[:, nz + p:nz + p + m] = K_next @ Z
        M[:, nz + p:nz + p + m, -1] += k_next
        M[:, nz + p + m:] = D @ Z
        M[:, nz + p + m:, -1] -= np.einsum("tij,tj->ti", D, mean[1:])
        return M

    def policy(self, t: int, zh: np.ndarray) -> np.ndarray:
        return cast(np.ndarray, self.K[t] @ zh + self.k[t])

    def difference(self, zh: np.ndarray, mean: np.ndarray) -> np.ndarray:
        return cast(np.ndarray, zh - mean)

    def innovation(self, y: np.ndarray, zh: np.ndarray) -> np.ndarray:
        return cast(np.ndarray, y - self.C @ zh)

    def root_innovation_inverse(self, P0: np.ndarray, mean: np.ndarray, HVH: np.ndarray) -> np.ndarray:
        return np.linalg.inv(self.C @ P0 @ self.C.T + HVH)

    def scheduled(self, t: int, zh: np.ndarray, u: np.ndarray,
                  y: np.ndarray) -> tuple[np.ndarray, float, float, np.ndarray | None]:
        """The plan's filter after step ``t`` (:meth:`_fused`): ``ẑ_{t+1}``, the NIS, the squared
        distance from the planned belief and the next input (None after the last step)."""
        x = self._x
        a, b, c = self._cut
        x[:a] = zh
        x[a:a + u.shape[0]] = u
        x[a + u.shape[0]:-1] = y
        out = self._M[t].dot(x)
        wn, wd = out[a:b], out[c:]
        return (out[:a], float(wn.dot(wn)), float(wd.dot(wd)),
                out[b:c] if t + 1 < self._M.shape[0] else None)

    def online(self, t: int, zh: np.ndarray, S: np.ndarray, u: np.ndarray,
               y: np.ndarray | None) -> _Stepped:
        out = self._online.step(t, zh, S, u, y)
        self.gain = self._online.gain
        return out


class _NonlinearFilter:
    """The nonlinear robot's filter run online (EKF: :class:`_OnlineFilter`; UKF: the planner's
    unscented transform) and its saturated policy, on the planner's compiled kernels."""

    def __init__(self, model: StateModel, ukf: bool) -> None:
        self.km = km = nl.KernelModel.of(model)
        self.ukf = ukf
        self.nl = nl
        self.nz, self.p, self.m = model.nz, model.C.shape[0], model.B.shape[1]
        self._args_f = (km.code, km.fp, km.A, km.B, km.n)
        self._args_h = (km.code, km.ip, km.C, km.landmarks, km.n, km.pr)
        self._Cz = np.empty((self.p, self.nz))
        self._yp = np.empty(self.p)
        self._ang_z = np.flatnonzero(km.ang_z)
        self._ang_y = np.flatnonzero(km.ang_y)
        self._online = _OnlineFilter(model, km)
        self.gain = np.zeros((self.nz, self.p))
        if ukf:
            self._ukf_w = nl.ukf_weights(self.nz)

    def follow(self, K: np.ndarray, k: np.ndarray, u_nominal: np.ndarray | None, mean: np.ndarray,
               filter_cov: np.ndarray, L: np.ndarray, cov_inv: np.ndarray) -> None:
        assert u_nominal is not None
        c = np.ascontiguousarray
        self.K, self.ubar, self.zbar, self.cov_inv = c(K), c(u_nominal), c(mean), c(cov_inv)
        self._online.follow(K, u_nominal, mean, mean, cov_inv)

    def policy(self, t: int, zh: np.ndarray) -> np.ndarray:
        km = self.km
        u = np.empty(self.m)
        self.nl.policy_into(self.zbar[t], self.ubar[t], self.K[t], km.ulo, km.uhi, km.ang_z,
                            np.ascontiguousarray(zh), u)
        return u

    def difference(self, zh: np.ndarray, mean: np.ndarray) -> np.ndarray:
        return wrap_differences(zh - mean, self._ang_z)

    def innovation(self, y: np.ndarray, zh: np.ndarray) -> np.ndarray:
        self.nl.env_measure(*self._args_h, np.ascontiguousarray(zh), self._yp)
        return wrap_differences(y - self._yp, self._ang_y)

    def root_innovation_inverse(self, P0: np.ndarray, mean: np.ndarray, HVH: np.ndarray) -> np.ndarray:
        self.nl.env_measure_jacobian(*self._args_h, np.ascontiguousarray(mean), self._Cz)
        return np.linalg.inv(self._Cz @ P0 @ self._Cz.T + HVH)

    def online(self, t: int, zh: np.ndarray, S: np.ndarray, u: np.ndarray,
               y: np.ndarray | None) -> _Stepped:
        """Step ``t − 1 → t`` of the EKF (Jacobians at the estimate) or the UKF, as
        :func:`ofdr.belief.nonlinear.filter_batch` computes it."""
        if not self.ukf:
            out = self._online.step(t, zh, S, u, y)
            self.gain = self._online.gain
            return out
        nl, km = self.nl, self.km
        zh = np.ascontiguousarray(zh)
        u = np.ascontiguousarray(u, dtype=float)
        lam, Wm, Wc = self._ukf_w
        _, fb, _, Sp = nl.ukf_predict(*self._args_f, km.GWG, zh.copy(), S.copy(), u, km.ang_z, lam, Wm, Wc)
        nis: float | None = None
        if y is None:
            zh_new, S_new = fb.copy(), Sp
            self.gain = np.zeros((self.nz, self.p))
        else:
            S_new, L, _, Ct, fb, yb = nl.ukf_step(*self._args_f[:2], km.ip, km.A, km.B, km.C, km.landmarks,
                                                  km.n, km.pr, km.GWG, km.HVH, zh.copy(), S.copy(), u,
                                                  km.ang_z, km.ang_y, lam, Wm, Wc)
            innov = wrap_differences(y - yb, self._ang_y)
            self.gain = L
            zh_new = fb.copy()
            for i in range(self.p):  # the order filter_batch adds the terms in
                zh_new += L[:, i] * innov[i]
            Sigma = Ct @ Sp @ Ct.T + km.HVH
            nis = float(innov @ np.linalg.solve(Sigma, innov))
        d = self.difference(zh_new, self.zbar[t])
        d2 = float(d @ (self.cov_inv[t] @ d))
        return zh_new, S_new, nis, d2, (self.policy(t, zh_new) if t < self.K.shape[0] else None)
