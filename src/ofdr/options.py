"""Planner options: one validated dataclass shared by the library API and the CLI."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

from ofdr.errors import OptionError
from ofdr.risk.bounds import ALLOCATIONS, BOUNDS, MODES

METRICS = ("lqr", "euclidean")
NEAR_RULES = ("radius", "knearest")
EDGE_COSTS = ("length", "lqg")
KERNELS = ("auto", "numba", "numpy")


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
    risk_bound : {"face", "polytope"}
        Obstacle bound from its best face (the paper) or, for ``dr`` only, the exact polytope bound.
    iterations : int
        Iterations (samples) to run, >= 1.
    time_budget : float or None
        Stop after this many seconds of planning (None: no limit).
    seed : int
        Seed of the ``numpy.random.Generator`` that draws the samples.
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
    kernel : {"auto", "numba", "numpy"}
        Implementation of the edge check: the compiled numba kernel (``auto`` uses it when numba
        is installed and the bound is ``face``) or the numpy reference. Results are the same.
    """

    mode: str = "dr"
    alpha: float = 0.05
    risk_allocation: str = "optimal"
    risk_bound: str = "face"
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
    kernel: str = "auto"

    def __post_init__(self) -> None:
        def choice(name: str, allowed: tuple[str, ...]) -> None:
            if getattr(self, name) not in allowed:
                raise OptionError(
                    f"{name}: must be one of {', '.join(allowed)}, got {getattr(self, name)!r}"
                )

        choice("mode", MODES)
        choice("risk_allocation", ALLOCATIONS)
        choice("risk_bound", BOUNDS)
        choice("metric", METRICS)
        choice("near", NEAR_RULES)
        choice("edge_cost", EDGE_COSTS)
        choice("kernel", KERNELS)
        if self.kernel == "numba":
            from ofdr.risk.kernels import HAVE_NUMBA

            if not HAVE_NUMBA:
                raise OptionError("kernel: 'numba' needs numba installed (pip install 'ofdr[fast]'); "
                                  "use kernel 'auto' or 'numpy'")
        if not isinstance(self.alpha, int | float) or not (0.0 < self.alpha <= 0.5):
            raise OptionError(f"alpha: must be in (0, 0.5], got {self.alpha!r}")
        if not isinstance(self.iterations, int) or self.iterations < 1:
            raise OptionError(f"iterations: must be an integer >= 1, got {self.iterations!r}")
        if self.time_budget is not None and not (self.time_budget > 0):
            raise OptionError(f"time_budget: must be a positive number of seconds, got {self.time_budget!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise OptionError(f"seed: must be a non-negative integer, got {self.seed!r}")
        if not (0.0 <= self.goal_bias < 1.0):
            raise OptionError(f"goal_bias: must be in [0, 1), got {self.goal_bias!r}")
        if self.max_step is not None and not (self.max_step > 0 and math.isfinite(self.max_step)):
            raise OptionError(f"max_step: must be a positive distance in metres, got {self.max_step!r}")
        if not (self.gamma > 0 and math.isfinite(self.gamma)):
            raise OptionError(f"gamma: must be positive, got {self.gamma!r}")
        if self.mu_max is not None and not (self.mu_max > 0):
            raise OptionError(f"mu_max: must be positive (or None for no cap), got {self.mu_max!r}")
        if self.risk_bound == "polytope" and self.mode != "dr":
            raise OptionError(
                "risk_bound: 'polytope' is the exact distributionally robust bound and applies to "
                f"mode 'dr' only; use risk_bound 'face' with mode {self.mode!r}"
            )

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
