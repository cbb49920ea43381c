"""Planner options: one validated dataclass shared by the library API and the CLI."""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from ofdr.errors import OptionError
from ofdr.risk.bounds import ALLOCATIONS, BOUNDS, MODES, WALLS
from ofdr.risk.culling import CULLING

METRICS = ("lqr", "euclidean")
NEAR_RULES = ("radius", "knearest")
EDGE_COSTS = ("length", "lqg")
KERNELS = ("auto", "numba", "numpy")
ESTIMATORS = ("ekf", "ukf")

#: Most interpolated beliefs per segment under the union bound (each costs a screen per edge).
MAX_BETWEEN_STEPS = 64

#: Largest seed: ``numpy.random.default_rng`` takes any integer, but ``tree.npz`` stores it as uint64.
MAX_SEED = 2**64 - 1

#: Options that may be "none" (no limit). Library keywords take ``None``; a scenario file's
#: ``[planner]`` table, which TOML gives no null for, takes the string ``"none"``; ``inf`` means
#: the same (no limit) and is stored as ``None``.
NONE_OK = ("time_budget", "max_step", "mu_max")
_FLOATS = ("alpha", "goal_bias", "gamma", "time_budget", "max_step", "mu_max")
_INTS = ("iterations", "seed", "between_steps")
_BOOLS = ("rewire",)


def _normalise(name: str, value: Any) -> Any:
    """The option's value in its canonical Python type, or an OptionError naming the key.

    Numpy scalars count as the numbers they hold; booleans are not numbers and numbers are not
    booleans; strings are never converted (``"20"`` is refused: write the number without quotes),
    except ``"none"`` for the options in :data:`NONE_OK`.
    """
    none_hint = ' (or "none" for no limit)' if name in NONE_OK else ""
    if value is None or (isinstance(value, str) and value == "none"):
        if name in NONE_OK:
            return None
        raise OptionError(f"{name}: must be given; only {', '.join(NONE_OK)} may be none")
    is_bool = isinstance(value, bool | np.bool_)
    if name in _BOOLS:
        if not is_bool:
            raise OptionError(f"{name}: expected true or false, got {value!r}")
        return bool(value)
    if name in _INTS or name in _FLOATS:
        want = "an integer" if name in _INTS else "a number"
        if is_bool:
            raise OptionError(f"{name}: expected {want}{none_hint}, got a boolean ({value!r})")
        if isinstance(value, str):
            raise OptionError(f"{name}: expected {want}{none_hint}, got the string {value!r} "
                              "(write numbers without quotes)")
        if name in _INTS:
            if not isinstance(value, numbers.Integral):
                hint = (f" (TOML reads 1e2 or 100.0 as a float: write {int(value)})"
                        if isinstance(value, float) and math.isfinite(value) and value == int(value) else "")
                raise OptionError(f"{name}: expected an integer, got {value!r}{hint}")
            return int(value)
        if not isinstance(value, numbers.Real):
            raise OptionError(f"{name}: expected {want}{none_hint}, got {value!r}")
        # A float32 sweep value means its shortest decimal (np.float32(0.05) is 0.05, not
        # 0.0500000007...): the number the user wrote, not its binary neighbour.
        x = float(str(value)) if isinstance(value, np.floating) and value.dtype.itemsize < 8 else float(value)
        if math.isnan(x):
            raise OptionError(f"{name}: expected {want}{none_hint}, got NaN")
        if name in NONE_OK and x == math.inf:
            return None
        return x
    if not isinstance(value, str):
        raise OptionError(f"{name}: expected a name (string), got {value!r}")
    return str(value)


@dataclass(frozen=True)
class PlannerOptions:
    """Options of OFDR-RRT*.

    Attributes
    ----------
    mode : {"dr", "cc", "det"}
        Risk check: distributionally robust (moment ambiguity set), Gaussian chance constraint,
        or deterministic (uncertainty ignored).
    alpha : float
        Total risk allowed per step, in (0, 0.5].
    risk_allocation : {"optimal", "uniform", "per-obstacle"}
        How α is split over obstacles: ``optimal`` (sum of the obstacles' bounds <= α), ``uniform``
        (α / n each) or ``per-obstacle`` (α each; no guarantee on the sum, as in the authors' code).
    risk_bound : {"auto", "face", "polytope", "union"}
        ``union`` (``dr`` only): a step is feasible iff the worst-case probability of being inside
        *any* obstacle, over all laws with the step's mean and covariance, is at most α (exact,
        by an SDP where cheap bounds cannot decide). ``face``: each obstacle's bound from its best
        face (the paper); ``polytope`` (``dr`` only): each obstacle's exact bound; both are split
        by ``risk_allocation``. ``auto``: ``union`` for ``dr`` with the ``optimal`` allocation,
        ``face`` otherwise.
    iterations : int
        Iterations (samples) to run, >= 1.
    time_budget : float or None
        Stop after this many seconds of planning (None: no limit).
    seed : int
        Seed of the ``numpy.random.Generator`` that draws the samples, in ``[0, 2**64 - 1]``.
    goal_bias : float
        Probability in [0, 1) of sampling the goal region instead of the workspace.
    max_step : float or None
        Truncate each sample to this distance (m) from its nearest node (None: no truncation).
    metric : {"lqr", "euclidean"}
        Distance for nearest and near queries: LQR cost-to-go ``sqrt((x-y)ᵀ P_0 (x-y))`` or
        Euclidean distance of positions.
    near : {"radius", "knearest"}
        Near set: all nodes within ``min(γ sqrt(log n / n), μ_max)`` (in the metric's units), or
        the ``k = ceil(e (1 + 1/2) log n)`` nearest (OMPL's unit-free rule).
    gamma : float
        RRT* radius constant γ (metric units), > 0.
    mu_max : float or None
        Cap on the near radius (metric units); None for no cap.
    edge_cost : {"length", "lqg"}
        Edge cost: path length of the mean trajectory (m) or the expected LQG steering cost.
    rewire : bool
        Run the RRT* rewiring step (False gives RRT with best-parent choice).
    walls : {"mean", "risk"}
        ``mean``: only the mean must stay in the workspace (the paper). ``risk`` (``union`` only):
        the region outside each workspace edge is an obstacle and joins the union.
    between_steps : int
        ``union`` only: interpolated beliefs (mean on the segment, covariance blended) checked
        between consecutive steps, >= 0.
    kernel : {"auto", "numba", "numpy"}
        Implementation of the edge check: the compiled numba kernel (``auto`` uses it when numba
        is installed and the bound is ``face``) or the numpy reference. Results are the same.
    culling : {"auto", "off"}
        ``union`` only: ``auto`` leaves out the known obstacles far from each belief (beyond the
        box of its ``r``-σ ellipse) when there are more than 64 of them, charging them together
        the Chebyshev tail ``2 / r²`` = 10 % of α (exact-or-conservative, :mod:`ofdr.risk.culling`);
        ``off`` checks every obstacle at every belief.
    estimator : {"ekf", "ukf"}
        Nonlinear robots: the filter whose planning-time covariances the beliefs are (EKF
        Jacobians, or the UKF's unscented transform; :mod:`ofdr.belief.nonlinear`). A linear
        robot's Kalman filter is exact and either value gives it.

    Types are strict: numpy scalars are accepted as the numbers they hold, booleans and strings
    are refused for numbers (and numbers for ``rewire``). ``time_budget``, ``max_step`` and
    ``mu_max`` take ``None``, the string ``"none"`` (for TOML, which has no null) or ``inf``, all
    stored as ``None``.
    """

    mode: str = "dr"
    alpha: float = 0.05
    risk_allocation: str = "optimal"
    risk_bound: str = "auto"
    iterations: int = 1200
    time_budget: float | None = None
    seed: int = 0
    goal_bias: float = 0.05
    max_step: float | None = 0.2
    metric: str = "lqr"
    near: str = "radius"
    gamma: float = 20.0
    mu_max: float | None = None
    edge_cost: str = "length"
    rewire: bool = True
    walls: str = "mean"
    between_steps: int = 3
    kernel: str = "auto"
    estimator: str = "ekf"
    culling: str = "auto"

    def __post_init__(self) -> None:
        for f in fields(self):
            object.__setattr__(self, f.name, _normalise(f.name, getattr(self, f.name)))

        def choice(name: str, allowed: tuple[str, ...]) -> None:
            if getattr(self, name) not in allowed:
                raise OptionError(
                    f"{name}: must be one of {', '.join(allowed)}, got {getattr(self, name)!r}"
                )

        choice("mode", MODES)
        choice("risk_allocation", ALLOCATIONS)
        choice("risk_bound", BOUNDS)
        choice("walls", WALLS)
        choice("metric", METRICS)
        choice("near", NEAR_RULES)
        choice("edge_cost", EDGE_COSTS)
        choice("kernel", KERNELS)
        choice("estimator", ESTIMATORS)
        choice("culling", CULLING)
        if self.kernel == "numba":
            from ofdr.risk.kernels import HAVE_NUMBA

            if not HAVE_NUMBA:
                raise OptionError("kernel: 'numba' needs numba installed (pip install 'ofdr[fast]'); "
                                  "use kernel 'auto' or 'numpy'")
        if not (0.0 < self.alpha <= 0.5):
            raise OptionError(f"alpha: must be in (0, 0.5], got {self.alpha!r}")
        if self.iterations < 1:
            raise OptionError(f"iterations: must be an integer >= 1, got {self.iterations!r}")
        if self.time_budget is not None and not (self.time_budget > 0):
            raise OptionError(f"time_budget: must be a positive number of seconds (or none for no "
                              f"limit), got {self.time_budget!r}")
        if not (0 <= self.seed <= MAX_SEED):
            raise OptionError(f"seed: must be an integer in [0, 2**64 - 1] (what numpy and tree.npz "
                              f"store), got {self.seed!r}")
        if not (0.0 <= self.goal_bias < 1.0):
            raise OptionError(f"goal_bias: must be in [0, 1), got {self.goal_bias!r}")
        if self.max_step is not None and not (self.max_step > 0):
            raise OptionError(f"max_step: must be a positive distance in metres (or none for no "
                              f"truncation), got {self.max_step!r}")
        if not (self.gamma > 0 and math.isfinite(self.gamma)):
            raise OptionError(f"gamma: must be a positive finite number, got {self.gamma!r}")
        if self.mu_max is not None and not (self.mu_max > 0):
            raise OptionError(f"mu_max: must be positive (or none for no cap), got {self.mu_max!r}")
        if self.risk_bound in ("polytope", "union") and self.mode != "dr":
            raise OptionError(
                f"risk_bound: {self.risk_bound!r} is an exact distributionally robust bound and applies "
                f"to mode 'dr' only; use risk_bound 'face' with mode {self.mode!r}"
            )
        if self.risk_bound == "union" and self.risk_allocation != "optimal":
            raise OptionError(
                f"risk_allocation: {self.risk_allocation!r} gives each obstacle its own share of alpha, "
                "which needs per-obstacle bounds; the union bound has no shares (the whole step's risk "
                "is <= alpha). Use risk_bound 'face' or 'polytope' with it, or leave risk_allocation "
                "at 'optimal'"
            )
        if self.walls == "risk" and self.resolved_risk_bound != "union":
            raise OptionError("walls: 'risk' makes the walls obstacles of the union bound; it needs "
                              "mode 'dr' with risk_bound 'union' (or 'auto' and the optimal allocation)")
        if not 0 <= self.between_steps <= MAX_BETWEEN_STEPS:
            raise OptionError(f"between_steps: must be an integer in [0, {MAX_BETWEEN_STEPS}] (points "
                              f"checked per segment), got {self.between_steps!r}")
        if self.kernel == "numba" and self.resolved_risk_bound == "polytope":
            raise OptionError("kernel: 'numba' has no compiled polytope bound; use kernel 'auto' or "
                              "'numpy' with risk_bound 'polytope'")

    @property
    def resolved_risk_bound(self) -> str:
        """The bound ``auto`` stands for: ``union`` for ``dr`` with the optimal allocation, else ``face``."""
        if self.risk_bound != "auto":
            return self.risk_bound
        return "union" if (self.mode == "dr" and self.risk_allocation == "optimal") else "face"

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], base: PlannerOptions | None = None) -> PlannerOptions:
        """Options from ``base`` (defaults if None) with ``values`` applied; unknown names refused."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise OptionError(
                f"{unknown[0]}: unknown planner option (known: {', '.join(sorted(names))})"
            )
        d = asdict(base or cls())
        d.update(values)
        return cls(**d)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
