"""Planner options: one declarative table, the validated dataclass built on it, and the planner
label grammar (``mode[/bound][/allocation]``).

Each option is a field of :class:`PlannerOptions` whose metadata is an :class:`OptionSpec` — its
kind, choices (from the field's ``Literal`` type) or interval, unit, what ``None`` means, one-line
help and the longer meaning. Everything else reads that table: the validation below, the CLI's
flags (:func:`ofdr.cli.build_parser`), scenario files' ``[planner]`` keys and sweep specs (through
:meth:`PlannerOptions.from_mapping`), the options tables of ``docs/options.md`` and the README
(:func:`options_table`, written by ``scripts/options_table.py``; a test keeps them current), the
class docstring, and the generated negative tests (``tests/test_options_table.py``).
"""

from __future__ import annotations

import math
import numbers
import re
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Literal, get_args, get_type_hints

import numpy as np

from ofdr.errors import OptionError
from ofdr.risk.bounds import ALLOCATIONS, BOUNDS, MODES, Allocation, Bound, Mode, Walls
from ofdr.risk.culling import Culling

Metric = Literal["lqr", "euclidean"]
NearRule = Literal["radius", "knearest"]
EdgeCost = Literal["length", "lqg"]
Kernel = Literal["auto", "numba", "numpy"]
Estimator = Literal["ekf", "ukf"]
BeliefBound = Literal["calibrated", "linearised"]

#: Most interpolated beliefs per segment under the union bound (each costs a screen per edge).
MAX_BETWEEN_STEPS = 64

#: Largest seed: ``numpy.random.default_rng`` takes any integer, but ``tree.npz`` stores it as uint64.
MAX_SEED = 2**64 - 1

#: Most plans ``belief_bound = "calibrated"`` makes before it reports a plan as not certified.
CALIBRATION_ROUNDS = 3


@dataclass(frozen=True)
class OptionSpec:
    """What ofdr knows of one planner option besides its name, type and default (the field's).

    Attributes
    ----------
    kind : {"choice", "int", "float", "bool"}
        How a value is read and checked; a choice's names are the field's ``Literal`` arguments.
    help : str
        One line: the CLI flag's help and the README's table.
    doc : str
        The meaning in full (Markdown): the docs' options table and the class docstring.
    low, high : float or None
        The interval of a number (None: unbounded on that side).
    low_open, high_open : bool
        Whether that end is excluded.
    none : str or None
        What ``None`` means for this option ("no limit"), or None when it must be given.
    unit : str
        Unit of a number ("m", "s"; "" for none).
    metavar : str or None
        The CLI's placeholder for the value.
    interval_text : str or None
        The interval as people write it, where the numbers are unreadable (the seed's 2**64 - 1).
    none_flag : bool
        Also a switch ``--no-NAME`` that sets ``None`` (``--no-max-step``).
    cli : bool
        Whether the option is a flag of its own (``mode`` is ``plan --mode`` / ``compare --modes``).
    """

    kind: Literal["choice", "int", "float", "bool"]
    help: str
    doc: str = ""
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    none: str | None = None
    unit: str = ""
    metavar: str | None = None
    interval_text: str | None = None
    none_flag: bool = False
    cli: bool = True

    def interval(self) -> str:
        """The accepted numbers: ``(0, 0.5]``, ``>= 1``, ``> 0``, ``[0, 64]``."""
        if self.interval_text is not None:
            return self.interval_text

        def num(x: float) -> str:
            return str(int(x)) if float(x).is_integer() else repr(x)

        if self.low is not None and self.high is not None:
            return (f"{'(' if self.low_open else '['}{num(self.low)}, {num(self.high)}"
                    f"{')' if self.high_open else ']'}")
        if self.low is not None:
            return f"{'>' if self.low_open else '>='} {num(self.low)}"
        if self.high is not None:
            return f"{'<' if self.high_open else '<='} {num(self.high)}"
        return "any"

    def requirement(self) -> str:
        """What an error says a value must be: ``an integer >= 1``, ``in (0, 0.5]``."""
        what = "an integer" if self.kind == "int" else "a number"
        if self.low == 0 and self.low_open and self.high is None:
            text = "a positive integer" if self.kind == "int" else "a positive finite number"
        elif self.low is not None and self.high is not None:
            text = f"{what} in {self.interval()}" if self.kind == "int" else f"in {self.interval()}"
        elif self.low is not None or self.high is not None:
            text = f"{what} {self.interval()}"
        else:
            text = f"a finite {what.split()[-1]}"
        unit = {"m": " (metres)", "s": " (seconds)"}.get(self.unit, f" ({self.unit})" if self.unit else "")
        none = f" or none for {self.none}" if self.none else ""
        return f"{text}{unit}{none}"

    def contains(self, x: float) -> bool:
        """Whether the number ``x`` lies in the interval (and is finite)."""
        if isinstance(x, float) and not math.isfinite(x):
            return False
        if self.low is not None and (x <= self.low if self.low_open else x < self.low):
            return False
        return not (self.high is not None and (x >= self.high if self.high_open else x > self.high))


def _option(default: Any, **spec: Any) -> Any:
    """A :class:`PlannerOptions` field: its default and its :class:`OptionSpec`."""
    return field(default=default, metadata={"ofdr": OptionSpec(**spec)})


@dataclass(frozen=True)
class PlannerOptions:
    # The docstring is generated from the table below (_docstring), so it cannot drift from it.

    mode: Mode = _option(
        "dr", kind="choice", cli=False,
        help="risk check: dr moment ambiguity set (Cantelli), cc Gaussian, det none",
        doc="risk check: distributionally robust over the moment ambiguity set (Cantelli), Gaussian "
        "chance constraint, or deterministic (uncertainty ignored)")
    alpha: float = _option(
        0.05, kind="float", low=0.0, high=0.5, low_open=True,
        help="risk allowed per step",
        doc="total risk allowed per step")
    risk_allocation: Allocation = _option(
        "optimal", kind="choice",
        help="split of alpha for face/polytope: optimal (sum <= alpha), uniform (alpha/n), "
        "per-obstacle (alpha each: no guarantee on the total)",
        doc="for `face`/`polytope` only: `optimal`: the step is feasible iff the obstacles' bounds "
        "sum to ≤ α (the paper's sum guarantee, a union bound); `uniform`: α/n each; `per-obstacle`: "
        "α each — what the authors' code does, **no guarantee on the step's total**. `union` has no "
        "split and refuses `uniform`/`per-obstacle`")
    risk_bound: Bound = _option(
        "auto", kind="choice",
        help="union (exact worst case of the union, dr only), face (the paper's per-obstacle bound), "
        "polytope (exact per-obstacle bound); auto: union for dr, else face",
        doc="`union` (`dr` only): a step is feasible iff the worst-case probability of being inside "
        "*any* obstacle, over every law with the step's mean and covariance, is ≤ α — exact "
        "([the union bound](union-bound.md)); `face`: each obstacle's bound from its best face (the "
        "paper); `polytope` (`dr` only): each obstacle's exact bound `1/(1+d_C²)`, `d_C` the "
        "Mahalanobis distance to it. `face` and `polytope` are split over obstacles by "
        "`risk_allocation`. `auto`: `union` for `dr` with the `optimal` allocation, `face` otherwise")
    iterations: int = _option(
        1200, kind="int", low=1,
        help="iterations (samples) to run",
        doc="samples drawn (iterations of Algorithm 1)")
    time_budget: float | None = _option(
        None, kind="float", low=0.0, low_open=True, unit="s", none="no limit", metavar="S",
        help="stop planning after this many seconds",
        doc="stop planning after this long")
    seed: int = _option(
        0, kind="int", low=0, high=MAX_SEED, interval_text="[0, 2**64 - 1]",
        help="seed of the planner's sampling",
        doc="seed of the `numpy.random.Generator` that draws the samples; recorded in every output")
    goal_bias: float = _option(
        0.05, kind="float", low=0.0, high=1.0, high_open=True,
        help="probability of sampling the goal region",
        doc="probability of sampling the goal region instead of the workspace")
    max_step: float | None = _option(
        0.2, kind="float", low=0.0, low_open=True, unit="m", none="no truncation", metavar="M",
        none_flag=True,
        help="truncate a sample to this distance from its nearest node",
        doc="truncate a sample to this distance from its nearest node (as the authors' code)")
    metric: Metric = _option(
        "lqr", kind="choice",
        help="nearest/near distance: LQR cost-to-go (the paper) or euclidean",
        doc="nearest/near distance: `sqrt((x−y)ᵀP₀(x−y))`, the LQR cost-to-go of the steering law "
        "(paper), or Euclidean distance of positions")
    near: NearRule = _option(
        "radius", kind="choice",
        help="near set: radius min(gamma sqrt(log n / n), mu_max) or knearest (OMPL's rule)",
        doc="near set: nodes within `r = min(γ sqrt(log n / n), μ_max)` in the metric's units, or "
        "OMPL's `k = ⌈e·1.5·log n⌉` nearest")
    gamma: float = _option(
        20.0, kind="float", low=0.0, low_open=True,
        help="the near radius's constant gamma, metric units",
        doc="γ of the near radius, in the metric's units")
    mu_max: float | None = _option(
        None, kind="float", low=0.0, low_open=True, none="no cap", metavar="MU",
        help="cap on the near radius, metric units",
        doc="cap μ_max of the near radius, in the metric's units")
    edge_cost: EdgeCost = _option(
        "length", kind="choice",
        help="path length of the mean, or lqg (expected LQG cost)",
        doc="path length of the mean trajectory (m), or the expected LQG cost of the steering (mean "
        "and covariance terms)")
    rewire: bool = _option(
        True, kind="bool",
        help="the RRT* rewiring step",
        doc="the RRT* rewiring step (off: RRT with best-parent choice)")
    walls: Walls = _option(
        "mean", kind="choice",
        help="mean: only the mean stays in the room (the paper); risk: leaving the room counts as "
        "risk (union only)",
        doc="`mean`: only the mean must stay in the workspace (the paper); `risk` (`union` only): the "
        "outside of each workspace edge is an obstacle of the union, so leaving the room counts as "
        "risk. Also the scenario key `[workspace] walls`")
    between_steps: int = _option(
        3, kind="int", low=0, high=MAX_BETWEEN_STEPS, metavar="K",
        help="union: interpolated beliefs checked between consecutive steps",
        doc="`union` only (ignored by the other bounds): interpolated beliefs (mean on the segment, "
        "covariance blended) checked between consecutive steps ([the between-step "
        "rule](union-bound.md))")
    kernel: Kernel = _option(
        "auto", kind="choice",
        help="auto: the compiled iteration where it applies; numba; numpy (the reference)",
        doc="implementation: `auto` (numba installed) runs the **compiled iteration** — sample, "
        "nearest, near, steer, check, cost, choose parent, insert, rewire and subtree re-propagation "
        "in one numba function ([Performance](performance.md)), the same tree as the Python loop "
        "(tested) — where it applies (`length` cost, `face` or `union` bound, at least one "
        "obstacle), else the Python loop with the compiled edge check; `numba`: the same, refused "
        "without numba and with `polytope`; `numpy`: the Python loop with the numpy reference check "
        "(the same results, tested). `OFDR_DISABLE_NUMBA=1` in the environment makes ofdr behave as "
        "if numba were not installed")
    estimator: Estimator = _option(
        "ekf", kind="choice",
        help="nonlinear robots: ekf or ukf beliefs and online filter",
        doc="nonlinear robots: the filter the beliefs are planned for and `validate`/`run` fly — the "
        "EKF (Jacobians) or the UKF (unscented transform, as filterpy computes it); a linear robot's "
        "Kalman filter is exact and ignores it")
    belief_bound: BeliefBound = _option(
        "calibrated", kind="choice",
        help="nonlinear robots: calibrated (beliefs inflated until the plan's own flights fit inside "
        "them) or linearised",
        doc="nonlinear robots: `calibrated` — plan, fly the plan's policy on the nonlinear truth "
        "(`calibration_rollouts` per family: gaussian, laplace, student-t:5), and if the flown "
        "position moments are not inside the planned beliefs at every step (95 % upper bounds), "
        "re-plan with the covariances inflated by the factor they need, up to "
        f"{CALIBRATION_ROUNDS} plans ([Nonlinear robots](nonlinear.md#beliefs-that-bound-the-flight)); "
        "`linearised` — the linearisation about each edge's nominal, times `inflation`, no flights. "
        "A linear robot's beliefs are exact and ignore it, as does `det` (it ignores covariances)")
    inflation: float = _option(
        1.0, kind="float", low=1.0, high=100.0, metavar="C",
        help="nonlinear robots: factor on the planned covariances (calibrated: the first plan's)",
        doc="nonlinear robots: the factor the planned covariances are multiplied by (the noise, "
        "prior and filter covariances of the belief recursion all scaled by it, so the EKF's gains "
        "are unchanged); `calibrated` starts from it and raises it, `linearised` keeps it. A "
        "linear robot ignores it")
    calibration_rollouts: int = _option(
        2000, kind="int", low=200, high=100000, metavar="N",
        help="nonlinear robots, calibrated: flights per noise family that check the beliefs",
        doc="nonlinear robots with `belief_bound = calibrated`: rollouts per noise family (three "
        "families) of each plan's calibration flight; at least the number with which a plan at "
        "`alpha` can be certified is flown (its lost-flight bound must reach alpha/10: 765 at "
        "alpha = 0.05, 3 838 at 0.01; `result.json`'s `calibration.rounds[].rollouts` says how many)")
    culling: Culling = _option(
        "auto", kind="choice",
        help="leave out obstacles far from each belief, soundly, when there are more than 64; off",
        doc="`auto`: with more than 64 known obstacles (a map's pieces) the compiled checks leave out "
        "those far from each belief, soundly — under `union` their Chebyshev tail `2/r²` = 10 % of α "
        "is charged to the step; under `face` (axis-aligned boxes only) each left-out box gets the "
        "bound at `r` σ, chosen so it cannot change a `per-obstacle` decision ([Maps](maps.md)); "
        "`off`: every obstacle at every belief")

    def __post_init__(self) -> None:
        for f in fields(self):
            object.__setattr__(self, f.name, _normalise(f.name, getattr(self, f.name)))
        if self.kernel == "numba":
            # lazy: start-up time (the kernels and the union package, ~50 ms); read when asked
            from ofdr.risk.kernels import HAVE_NUMBA

            if not HAVE_NUMBA:
                raise OptionError("kernel: 'numba' needs numba installed (pip install 'ofdr[fast]'); "
                                  "use kernel 'auto' or 'numpy'")
        # Rules between options; each one's own type, choices and interval are the table's.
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


def option_specs() -> dict[str, OptionSpec]:
    """Every option's :class:`OptionSpec`, in the table's order."""
    return dict(_SPECS)


def choices(name: str) -> tuple[str, ...]:
    """The names a choice option accepts (its field's ``Literal`` arguments)."""
    return _CHOICES[name]


_SPECS: dict[str, OptionSpec] = {f.name: f.metadata["ofdr"] for f in fields(PlannerOptions)}
_DEFAULTS: dict[str, Any] = {f.name: f.default for f in fields(PlannerOptions)}
_HINTS = get_type_hints(PlannerOptions)
_CHOICES: dict[str, tuple[str, ...]] = {
    name: tuple(get_args(_HINTS[name])) for name, s in _SPECS.items() if s.kind == "choice"
}
#: Options that may be none (no limit); the library takes ``None``, a scenario file's ``[planner]``
#: table (TOML has no null) the string ``"none"``, and ``inf`` means the same.
NONE_OK: tuple[str, ...] = tuple(n for n, s in _SPECS.items() if s.none)


def _normalise(name: str, value: Any) -> Any:
    """The option's value in its canonical Python type, checked against its spec, or an OptionError
    naming the option.

    Numpy scalars count as the numbers they hold; booleans are not numbers and numbers are not
    booleans; strings are never converted (``"20"`` is refused: write the number without quotes),
    except ``"none"`` for the options in :data:`NONE_OK`.
    """
    spec = _SPECS[name]
    none_hint = ' (or "none" for no limit)' if spec.none else ""
    if value is None or (isinstance(value, str) and value == "none"):
        if spec.none:
            return None
        raise OptionError(f"{name}: must be given; only {', '.join(NONE_OK)} may be none")
    is_bool = isinstance(value, bool | np.bool_)
    if spec.kind == "bool":
        if not is_bool:
            raise OptionError(f"{name}: expected true or false, got {value!r}")
        return bool(value)
    if spec.kind == "choice":
        if not isinstance(value, str):
            raise OptionError(f"{name}: expected a name (string), got {value!r}")
        if value not in _CHOICES[name]:
            raise OptionError(f"{name}: must be one of {', '.join(_CHOICES[name])}, got {value!r}")
        return str(value)
    want = "an integer" if spec.kind == "int" else "a number"
    if is_bool:
        raise OptionError(f"{name}: expected {want}{none_hint}, got a boolean ({value!r})")
    if isinstance(value, str):
        raise OptionError(f"{name}: expected {want}{none_hint}, got the string {value!r} "
                          "(write numbers without quotes)")
    if spec.kind == "int":
        if not isinstance(value, numbers.Integral):
            hint = (f" (TOML reads 1e2 or 100.0 as a float: write {int(value)})"
                    if isinstance(value, float) and math.isfinite(value) and value == int(value) else "")
            raise OptionError(f"{name}: expected an integer, got {value!r}{hint}")
        out: float = int(value)
    else:
        if not isinstance(value, numbers.Real):
            raise OptionError(f"{name}: expected {want}{none_hint}, got {value!r}")
        # A float32 sweep value means its shortest decimal (np.float32(0.05) is 0.05, not
        # 0.0500000007...): the number the user wrote, not its binary neighbour.
        short = isinstance(value, np.floating) and value.dtype.itemsize < 8
        out = float(str(value)) if short else float(value)
        if math.isnan(out):
            raise OptionError(f"{name}: expected {want}{none_hint}, got NaN")
        if spec.none and out == math.inf:
            return None
    if not spec.contains(out):
        raise OptionError(f"{name}: must be {spec.requirement()}, got {value!r}")
    return out


# -- documentation from the table ---------------------------------------------------------------

def _default_text(name: str, default: Any) -> str:
    spec = _SPECS[name]
    if default is None:
        return "none"
    if spec.kind == "bool":
        return "on" if default else "off"
    if spec.kind == "choice":
        return f"`{default}`"
    text = f"{default:g}" if isinstance(default, float) else str(default)
    return f"{text} {spec.unit}" if spec.unit else text


def _range_text(name: str) -> str:
    spec = _SPECS[name]
    if spec.kind == "choice":
        return ", ".join(f"`{c}`" for c in _CHOICES[name])
    if spec.kind == "bool":
        return "on, off"
    text = spec.interval().replace(">=", "≥").replace("<=", "≤")
    if spec.unit:
        text += f" {spec.unit}"
    return text + (" or none" if spec.none else "")


def flag_names(name: str) -> list[str]:
    """The CLI flags of option ``name``: ``--alpha``; ``--no-rewire``; ``--max-step``, ``--no-max-step``."""
    spec, dashed = _SPECS[name], name.replace("_", "-")
    if not spec.cli:
        return []
    if spec.kind == "bool":
        return [f"--no-{dashed}" if _DEFAULTS[name] else f"--{dashed}"]
    return [f"--{dashed}"] + ([f"--no-{dashed}"] if spec.none_flag else [])


def options_table(full: bool = True, link_prefix: str = "") -> str:
    """The options as a Markdown table (option, default, accepted values, meaning): ``full`` with
    the meaning in full for ``docs/options.md``, else with the one-line help for the README.
    ``link_prefix`` goes before the relative links of the meanings (``docs/`` in the README)."""
    rows = ["| option | default | accepted | meaning |", "| --- | --- | --- | --- |"]
    for f in fields(PlannerOptions):
        spec = _SPECS[f.name]
        accepted = _range_text(f.name)
        if spec.none_flag:
            accepted += f" (`{flag_names(f.name)[-1]}`)"
        meaning = re.sub(r"\]\((?!https?:)", "](" + link_prefix, spec.doc) if full else spec.help
        rows.append(f"| `{f.name}` | {_default_text(f.name, f.default)} | {accepted} | {meaning} |")
    return "\n".join(rows) + "\n"


def _docstring() -> str:
    lines = ["Options of OFDR-RRT* (the planner's options table: each field's metadata is its",
             ":class:`OptionSpec`).", "", "Attributes", "----------"]
    for f in fields(PlannerOptions):
        spec = _SPECS[f.name]
        if spec.kind == "choice":
            kind = "{" + ", ".join(f'"{c}"' for c in _CHOICES[f.name]) + "}"
        else:
            kind = {"int": "int", "float": "float", "bool": "bool"}[spec.kind]
            kind += " or None" if spec.none else ""
        text = re.sub(r"\[([^]]+)\]\([^)]+\)", r"\1", spec.doc).replace("**", "")
        text = text.replace("`", "``").replace("````", "``")
        lines += [f"{f.name} : {kind}", f"    {text[0].upper() + text[1:]}. Default "
                  f"{_default_text(f.name, f.default).replace('`', '``')}; accepted: "
                  f"{_range_text(f.name).replace('`', '``')}.", ""]
    lines += ["Types are strict: numpy scalars are accepted as the numbers they hold, booleans and",
              "strings are refused for numbers (and numbers for booleans). The options that may be",
              'none take ``None``, the string ``"none"`` (for TOML, which has no null) or ``inf``,',
              "all stored as ``None``. Rules between options (``union`` needs ``dr`` and the optimal",
              "allocation, ``walls = \"risk\"`` needs ``union``, ...) are checked after each option's own."]
    return "\n".join(lines)


PlannerOptions.__doc__ = _docstring()


# -- the planner label grammar: mode[/bound][/allocation] -------------------------------------------

def default_bound(mode: str, risk_allocation: str) -> str:
    """The bound a planner uses when ``risk_bound`` is left at its default."""
    return PlannerOptions.from_mapping({"mode": mode, "risk_allocation": risk_allocation}).resolved_risk_bound


def planner_label(mode: str, risk_bound: str | None = None, risk_allocation: str = "optimal") -> str:
    """``mode[/bound][/allocation]`` with the defaults left out (``det`` has no allocation).

    The bound is shown when it differs from the one the default ``risk_bound`` gives this mode and
    allocation; the allocation when it is not ``optimal``.
    """
    parts = [mode]
    default = default_bound(mode, risk_allocation)
    if risk_bound not in (None, default, PlannerOptions().risk_bound):
        parts.append(risk_bound)
    if mode != "det" and risk_allocation != "optimal":
        parts.append(risk_allocation)
    return "/".join(parts)


def options_label(options: PlannerOptions) -> str:
    """The label of the planner ``options`` configure: its mode, effective bound and allocation."""
    return planner_label(options.mode, options.resolved_risk_bound, options.risk_allocation)


def planner_key(options: PlannerOptions) -> tuple[tuple[str, Any], ...]:
    """Options that plan the same tree compare equal (``auto`` and the bound it stands for)."""
    d = options.to_dict()
    d["risk_bound"] = options.resolved_risk_bound
    return tuple(sorted(d.items()))


def parse_planners(text: str) -> list[tuple[str, dict[str, Any]]]:
    """Planner labels ``mode[/bound][/allocation]``, comma-separated (``det,cc,dr/polytope``), as
    ``(item, {"mode": ..., "risk_bound": ..., "risk_allocation": ...})`` with the parts given.

    Raises
    ------
    OptionError
        For an empty item, an unknown mode, a part that is neither a bound nor an allocation, or
        one given twice; the message names the item (the caller prefixes where it came from).
    """
    grammar = (f"each item is mode[/bound][/allocation] with mode {'|'.join(MODES)}, bound "
               f"{'|'.join(BOUNDS)}, allocation {'|'.join(ALLOCATIONS)} (e.g. det,cc,dr/polytope)")
    out = []
    for k, raw in enumerate(text.split(",")):
        item = raw.strip()
        if not item:
            raise OptionError(f"item {k + 1} of {text!r} is empty; {grammar}")
        mode, *rest = [p.strip() for p in item.split("/")]
        if mode not in MODES:
            raise OptionError(f"{item!r}: unknown mode {mode!r}; {grammar}")
        extra: dict[str, Any] = {"mode": mode}
        for part in rest:
            key = "risk_bound" if part in BOUNDS else "risk_allocation" if part in ALLOCATIONS else None
            if key is None:
                raise OptionError(f"{item!r}: {part!r} is neither a bound nor an allocation; {grammar}")
            if key in extra:
                raise OptionError(f"{item!r}: gives the {key.split('_')[1]} twice; {grammar}")
            extra[key] = part
        out.append((item, extra))
    return out


#: Where a document holds a generated options table: between these two lines.
TABLE_START = "<!-- options table: generated from ofdr/options.py by scripts/options_table.py -->"
TABLE_END = "<!-- end of the options table -->"


def with_options_tables(text: str, full: bool, link_prefix: str = "") -> str:
    """``text`` with the table between :data:`TABLE_START` and :data:`TABLE_END` regenerated.

    Raises
    ------
    ValueError
        When ``text`` has no such pair of lines.
    """
    start, end = text.find(TABLE_START), text.find(TABLE_END)
    if start < 0 or end < start:
        raise ValueError(f"no generated options table: the lines {TABLE_START!r} and {TABLE_END!r}")
    head = text[: start + len(TABLE_START)]
    return f"{head}\n{options_table(full, link_prefix)}{text[end:]}"
