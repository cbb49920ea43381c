"""Campaign specs: the ``[sweep]`` TOML table, checked before any work, and the runs it expands to.

A spec file::

    [sweep]
    name = "alpha-study"
    scenarios = ["paper", "crossing", "my-room.toml"]   # built-in names or files (relative to the spec)
    modes = ["det", "cc", "dr", "dr/per-obstacle"]       # mode[/bound][/allocation], as `ofdr compare`
    alpha = [0.01, 0.05, 0.1]                            # a number or a list
    seeds = 30                                           # planner seeds 0..29, or a list of seeds
    iterations = 1200                                    # a number or a list (another axis)
    [sweep.planner]                                      # any other planner option; a list is an axis
    gamma = [10.0, 20.0]
    [sweep.validate]                                     # optional: Monte Carlo check of each plan
    samples = 20000                                      # that reaches the goal
    noise = ["gaussian", "sparse", "worst-case"]
    seed = 0                                             # root of the per-run SeedSequence children

The schema is checked by pydantic in strict mode (unknown keys, wrong types), every value by the
same checks as the planner options and noise families, and every run's options are resolved
against its scenario (whose ``[planner]`` table gives defaults, as for ``ofdr plan``) — so a bad
spec fails before any planning with one line naming the key. :func:`load_spec` returns a
:class:`SweepSpec` whose :attr:`SweepSpec.runs` lists every run in grid order (scenario, mode,
variant, α, seed).

Each run is keyed by a hash of everything that determines its record (:attr:`RunSpec.key`): the
scenario's full content, the resolved planner options, the validation settings and seed, and the
ofdr version. Its Monte Carlo seed is the child of ``numpy.random.SeedSequence(validate.seed)``
with spawn key the hash of the run's identity (scenario, options), so a run's seed depends on what
the run is, not on its position in the grid or the order runs complete in.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ofdr import __version__
from ofdr.api import resolve_options
from ofdr.errors import OfdrError, OptionError, ScenarioError
from ofdr.montecarlo.noise import parse_families, parse_family
from ofdr.montecarlo.validate import MAX_SAMPLES
from ofdr.options import MAX_SEED, PlannerOptions, options_label, parse_planners, planner_key
from ofdr.problem.builtin import BUILTIN, get
from ofdr.problem.checks import read_text_file
from ofdr.problem.files import _format_pydantic as _format_scenario_pydantic
from ofdr.problem.files import read_scenario_file, run_table_note
from ofdr.problem.scenario import Scenario
from ofdr.results.strict_json import dumps_strict, json_ready


class SweepError(OfdrError):
    """A sweep spec is invalid, or an output directory holds results of another spec."""


#: Keys of ``[sweep]`` that are axes of their own and therefore not allowed in ``[sweep.planner]``.
_OWN_AXES = {"mode": "modes", "alpha": "alpha", "seed": "seeds", "iterations": "iterations"}

DEFAULT_MODES = ("det", "cc", "dr", "dr/per-obstacle")
DEFAULT_NOISE = ("gaussian", "sparse", "worst-case")
DEFAULT_SAMPLES = 10000

#: Most runs one spec may expand to (checking them takes about 0.25 ms each; a typo such as
#: ``seeds = 1000000`` should not start a year of work).
MAX_RUNS = 100_000


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class _Validate(_Strict):
    samples: int = DEFAULT_SAMPLES
    noise: list[str] = list(DEFAULT_NOISE)
    seed: int = 0


class _Sweep(_Strict):
    name: str
    scenarios: list[str]
    modes: list[str] = list(DEFAULT_MODES)
    # Number-or-list keys are checked by hand below (clearer messages than pydantic's unions).
    alpha: Any = 0.05
    seeds: Any = 1
    iterations: Any = None
    planner: dict[str, Any] = {}
    # "validate" would shadow a BaseModel method: the field is validate_, read from the key "validate".
    validate_: _Validate | None = Field(default=None, alias="validate")


class _File(_Strict):
    sweep: _Sweep


@dataclass(frozen=True)
class ValidateSpec:
    """Monte Carlo settings of a campaign (``[sweep.validate]``).

    Attributes
    ----------
    samples : int
        Rollouts per noise family and plan.
    noise : tuple of str
        Family labels (``gaussian``, ``student-t:5``, ``worst-case``, ...), as ``ofdr validate --noise``.
    seed : int
        Root of the per-run ``SeedSequence`` children.
    """

    samples: int
    noise: tuple[str, ...]
    seed: int = 0

    def families(self) -> list[Any]:
        """The parsed :class:`~ofdr.montecarlo.noise.NoiseFamily` list."""
        return parse_families(",".join(self.noise))


@dataclass(frozen=True)
class RunSpec:
    """One run of a campaign: a plan and, when it reaches the goal, its Monte Carlo check.

    Attributes
    ----------
    index : int
        Position in the grid (scenario, mode, variant, α, seed order).
    scenario : str
        As written in the spec (a built-in name or a file path).
    scenario_file : str or None
        Absolute path of a scenario file (None for a built-in).
    scenario_name : str
        The scenario's own ``name``.
    mode_item : str
        The ``modes`` item as written (``dr/per-obstacle``).
    planner : str
        Label: the effective mode, bound and allocation with the defaults left out (as
        ``ofdr compare``), then the variant, if any (``dr/per-obstacle gamma=10``).
    variant : str
        The ``[sweep.planner]`` axis values of this run (``gamma=10 walls=risk``), or ``""``.
    given : dict
        The options this run sets (mode parts, α, seed, iterations, ``[sweep.planner]`` values);
        the scenario's ``[planner]`` table and the defaults fill in the rest, as for ``ofdr plan``.
    options : PlannerOptions
        The resolved options.
    validate : ValidateSpec or None
    validate_seed : int or None
        The run's Monte Carlo seed (``ofdr validate --seed``): a 64-bit word of its SeedSequence child.
    validate_spawn_key : int or None
        The child's spawn key under ``SeedSequence(validate.seed)``.
    key : str
        Hash of everything that determines the record (see the module docstring).
    """

    index: int
    scenario: str
    scenario_file: str | None
    scenario_name: str
    mode_item: str
    planner: str
    variant: str
    given: dict[str, Any] = field(hash=False)
    options: PlannerOptions
    validate: ValidateSpec | None
    validate_seed: int | None
    validate_spawn_key: int | None
    key: str


@dataclass(frozen=True)
class SweepSpec:
    """A checked campaign.

    Attributes
    ----------
    name : str
    source : str
        Where it came from (``spec file alpha-study.toml``), for messages.
    scenarios : dict of str to Scenario
        Each scenario as written in the spec, loaded and checked.
    runs : tuple of RunSpec
        Every run, in grid order.
    validate : ValidateSpec or None
    document : dict
        The ``[sweep]`` table as read (for the manifest and the OMPL database's setup text).
    """

    name: str
    source: str
    scenarios: dict[str, Scenario] = field(hash=False)
    runs: tuple[RunSpec, ...]
    validate: ValidateSpec | None
    document: dict[str, Any] = field(hash=False)
    #: Notes for the user (a scenario file's ``[run]` table, which a sweep ignores).
    notes: tuple[str, ...] = field(default=(), hash=False, compare=False)

    @property
    def families(self) -> tuple[str, ...]:
        """Noise family labels (empty without validation)."""
        return () if self.validate is None else self.validate.noise

    @property
    def digest(self) -> str:
        """Hash of the set of runs: two specs with the same digest make the same records."""
        h = hashlib.sha256()
        for key in sorted(r.key for r in self.runs):
            h.update(key.encode())
        return h.hexdigest()[:16]


def _canonical(obj: Any) -> str:
    return dumps_strict(json_ready(obj), indent=None)


def _hash(obj: Any) -> str:
    return hashlib.sha256(_canonical(obj).encode()).hexdigest()


def _fail(source: str, key: str, what: str) -> SweepError:
    return SweepError(f"{source}: {key}: {what}")


def _format_pydantic(err: ValidationError, source: str) -> str:
    return _format_scenario_pydantic(err, source).replace("docs/scenarios.md", "docs/sweep.md")


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _axis(source: str, key: str, value: Any, integer: bool) -> list[Any]:
    """A number-or-list key as a non-empty list without repeats, elements type-checked."""
    want = "an integer" if integer else "a number"
    values = value if isinstance(value, list) else [value]
    if not values:
        raise _fail(source, key, f"is an empty list; give {want} or a list of them")
    for i, v in enumerate(values):
        where = f"{key}[{i}]" if isinstance(value, list) else key
        ok = isinstance(v, int) and not isinstance(v, bool) if integer else _is_number(v)
        if not ok:
            got = f"the string {v!r} (write numbers without quotes)" if isinstance(v, str) else repr(v)
            if integer and isinstance(v, float) and math.isfinite(v) and v == int(v):
                got += f" (TOML reads 1e2 or 100.0 as a float: write {int(v)})"
            raise _fail(source, where, f"expected {want}, got {got}")
        if not integer and not math.isfinite(v):
            raise _fail(source, where, f"expected a finite number, got {v!r}")
    dup = [v for i, v in enumerate(values) if v in values[:i]]
    if dup:
        raise _fail(source, key, f"{dup[0]!r} is listed twice; list each value once")
    return list(values)


def _seeds(source: str, value: Any) -> list[int]:
    if isinstance(value, int) and not isinstance(value, bool):
        if not 1 <= value <= MAX_RUNS:
            raise _fail(source, "sweep.seeds", f"a count must be in [1, {MAX_RUNS}] (seeds 0..n-1), got "
                        f"{value}; or give a list of seeds")
        return list(range(value))
    if not isinstance(value, list):
        raise _fail(source, "sweep.seeds", f"expected a count (seeds 0..n-1) or a list of seeds, got "
                    f"{value!r}")
    seeds = _axis(source, "sweep.seeds", value, integer=True)
    for i, s in enumerate(seeds):
        if not 0 <= s <= MAX_SEED:
            raise _fail(source, f"sweep.seeds[{i}]", f"a planner seed must be in [0, 2**64 - 1], got {s}")
    return seeds


def _option_error(source: str, key: str, err: OptionError) -> SweepError:
    text = str(err)
    name, _, rest = text.partition(":")
    return _fail(source, key, rest.strip() if name.strip() in key else text)


def _check_value(source: str, key: str, name: str, value: Any) -> None:
    """One planner option value on its own (type, range), named by its spec key."""
    try:
        PlannerOptions.from_mapping({name: value})
    except OptionError as err:
        raise _option_error(source, key, err) from None


def _planner_axes(source: str, table: Mapping[str, Any]) -> dict[str, list[Any]]:
    known = {f for f in PlannerOptions.__dataclass_fields__}
    axes: dict[str, list[Any]] = {}
    for name, value in table.items():
        key = f"sweep.planner.{name}"
        if name in _OWN_AXES:
            raise _fail(source, key, f"is a key of [sweep] itself; give it as sweep.{_OWN_AXES[name]}")
        if name not in known:
            import difflib

            close = difflib.get_close_matches(name, sorted(known), n=1)
            hint = f"did you mean {close[0]}? " if close else ""
            raise _fail(source, key, f"unknown planner option ({hint}known: {', '.join(sorted(known))})")
        values = value if isinstance(value, list) else [value]
        if not values:
            raise _fail(source, key, "is an empty list; give a value or a list of values (an axis)")
        for i, v in enumerate(values):
            _check_value(source, f"{key}[{i}]" if isinstance(value, list) else key, name, v)
        dup = [v for i, v in enumerate(values) if v in values[:i]]
        if dup:
            raise _fail(source, key, f"{dup[0]!r} is listed twice; list each value once")
        axes[name] = values
    return axes


def _variant_text(values: Mapping[str, Any], axes: Mapping[str, list[Any]]) -> str:
    """The axis values that vary (lists of more than one value), e.g. ``gamma=10 walls=risk``."""
    parts = []
    for name, v in values.items():
        if len(axes[name]) > 1:
            shown = "none" if v is None or v == "none" else ("true" if v is True else "false" if v is False
                                                             else f"{v:g}" if isinstance(v, float) else v)
            parts.append(f"{name}={shown}")
    return " ".join(parts)


def _load_scenarios(source: str, names: list[str], base: Path | None,
                    notes: list[str] | None = None) -> dict[str, tuple[Scenario, str | None]]:
    if not names:
        raise _fail(source, "sweep.scenarios", "is an empty list; give built-in names (see `ofdr "
                    "scenarios`) or .toml files")
    out: dict[str, tuple[Scenario, str | None]] = {}
    for i, name in enumerate(names):
        key = f"sweep.scenarios[{i}]"
        if name in out:
            raise _fail(source, "sweep.scenarios", f"{name!r} is listed twice; list each scenario once")
        if name in BUILTIN:
            out[name] = (get(name), None)
            continue
        if not name.strip():
            raise _fail(source, key, "is empty; give a built-in name (see `ofdr scenarios`) or a .toml file")
        path = Path(name)
        if not path.is_absolute() and base is not None:
            path = base / path  # relative to the spec file, so the spec runs from any directory
        try:
            if path.suffix.lower() != ".toml":
                raise ScenarioError(f"{name!r} is neither a built-in scenario ({', '.join(BUILTIN)}) nor "
                                    "a .toml file")
            scenario, table = read_scenario_file(path)
            out[name] = (scenario, str(path.resolve()))
            if table and notes is not None:
                notes.append(run_table_note(f"{key} ({name})", "sweep"))
        except (ScenarioError, OptionError) as err:
            raise _fail(source, key, str(err).removeprefix("scenario: ")) from None
    return out


def _validate_spec(source: str, v: _Validate | None) -> ValidateSpec | None:
    if v is None:
        return None
    if not 1 <= v.samples <= MAX_SAMPLES:
        raise _fail(source, "sweep.validate.samples", f"must be in [1, {MAX_SAMPLES:.0e}], got {v.samples}")
    if not 0 <= v.seed <= MAX_SEED:
        raise _fail(source, "sweep.validate.seed", f"must be in [0, 2**64 - 1], got {v.seed}")
    if not v.noise:
        raise _fail(source, "sweep.validate.noise", "is an empty list; give families such as "
                    '["gaussian", "sparse", "worst-case"]')
    labels = []
    for i, text in enumerate(v.noise):
        if "," in text:
            raise _fail(source, f"sweep.validate.noise[{i}]", f"{text!r}: give one family per list item")
        try:
            labels.append(parse_family(text).label)
        except OptionError as err:
            raise _fail(source, f"sweep.validate.noise[{i}]", str(err).removeprefix("--noise: ")) from None
    dup = [x for i, x in enumerate(labels) if x in labels[:i]]
    if dup:
        raise _fail(source, "sweep.validate.noise", f"family {dup[0]} is listed twice")
    return ValidateSpec(v.samples, tuple(labels), v.seed)


def _modes(source: str, items: list[str]) -> list[tuple[str, dict[str, Any]]]:
    if not items:
        raise _fail(source, "sweep.modes", 'is an empty list; give items such as "dr" or "dr/per-obstacle"')
    out = []
    for i, item in enumerate(items):
        if "," in item:
            raise _fail(source, f"sweep.modes[{i}]", f"{item!r}: give one planner per list item")
        try:
            out.extend(parse_planners(item))
        except OptionError as err:
            raise _fail(source, f"sweep.modes[{i}]", str(err)) from None
    return out


def _validate_seed(root: int, identity: str) -> tuple[int, int]:
    """The run's Monte Carlo seed: a 64-bit word of the child of ``SeedSequence(root)`` whose spawn
    key is the hash of the run's identity; and that spawn key."""
    spawn_key = int(identity[:15], 16)  # 60 bits of the identity hash
    child = np.random.SeedSequence(root, spawn_key=(spawn_key,))
    return int(child.generate_state(1, dtype=np.uint64)[0]), spawn_key


def build_spec(document: Mapping[str, Any], source: str = "spec", base: Path | None = None) -> SweepSpec:
    """Check a spec document (the parsed TOML) and expand it to its runs.

    Parameters
    ----------
    document : mapping
        ``{"sweep": {...}}`` as read from TOML.
    source : str
        Prefix of error messages (``spec file study.toml``).
    base : pathlib.Path, optional
        Directory that relative scenario paths are relative to (the spec file's).

    Raises
    ------
    SweepError
        One line naming the key that is wrong and how to fix it.
    """
    try:
        doc = _File.model_validate(dict(document))
    except ValidationError as err:
        raise SweepError(_format_pydantic(err, source)) from None
    s = doc.sweep
    if not s.name.strip():
        raise _fail(source, "sweep.name", "is empty; name the campaign")
    alphas = _axis(source, "sweep.alpha", s.alpha, integer=False)
    for i, a in enumerate(alphas):
        _check_value(source, f"sweep.alpha[{i}]" if isinstance(s.alpha, list) else "sweep.alpha", "alpha", a)
    seeds = _seeds(source, s.seeds)
    iterations: list[Any] = [None]
    if s.iterations is not None:
        iterations = _axis(source, "sweep.iterations", s.iterations, integer=True)
        for i, n in enumerate(iterations):
            key = f"sweep.iterations[{i}]" if isinstance(s.iterations, list) else "sweep.iterations"
            _check_value(source, key, "iterations", n)
    axes = _planner_axes(source, s.planner)
    if len(iterations) > 1:
        axes_all = {"iterations": iterations, **axes}
    else:
        axes_all = dict(axes)
    modes = _modes(source, s.modes)
    validate = _validate_spec(source, s.validate_)
    notes: list[str] = []
    scenarios = _load_scenarios(source, s.scenarios, base, notes)
    n_runs = (len(scenarios) * len(modes) * len(alphas) * len(seeds) * len(iterations)
              * math.prod(len(v) for v in axes.values()))
    if n_runs > MAX_RUNS:
        raise _fail(source, "sweep", f"expands to {n_runs:,} runs, over the limit of {MAX_RUNS:,}; "
                    "split the campaign")
    variants = [dict(zip(axes, combo, strict=True)) for combo in itertools.product(*axes.values())]
    runs: list[RunSpec] = []
    vsettings = None if validate is None else {"samples": validate.samples, "noise": list(validate.noise)}
    for scen_text, (scenario, scen_file) in scenarios.items():
        scen_hash = _hash(scenario.to_dict())
        seen: dict[Any, str] = {}
        for item, mode_opts in modes:
            for n_it in iterations:
                for var in variants:
                    shown = _variant_text({**({"iterations": n_it} if len(iterations) > 1 else {}), **var},
                                          axes_all)
                    for alpha in alphas:
                        for seed in seeds:
                            given: dict[str, Any] = {**var, **mode_opts, "alpha": alpha, "seed": seed}
                            if n_it is not None:
                                given["iterations"] = n_it
                            try:
                                options = resolve_options(scenario, **given)
                            except OptionError as err:
                                where = f"scenario {scen_text}, modes item {item!r}" + (
                                    f", {shown}" if shown else "") + f", alpha {alpha:g}"
                                raise SweepError(f"{source}: sweep: the run ({where}) is refused: "
                                                 f"{err}") from None
                            if seed == seeds[0] and alpha == alphas[0]:
                                # Two items that plan the same trees collide at every alpha and seed.
                                pkey = planner_key(options)
                                if pkey in seen:
                                    raise _fail(source, "sweep.modes", f"{item!r} is the same planner as "
                                                f"{seen[pkey]!r} on scenario {scen_text}; list each "
                                                "planner once")
                                seen[pkey] = item
                            label = options_label(options) + (f" {shown}" if shown else "")
                            resolved = options.to_dict()
                            resolved["risk_bound"] = options.resolved_risk_bound
                            identity = _hash({"scenario": scen_hash, "options": resolved})
                            vseed = vkey = None
                            if validate is not None:
                                vseed, vkey = _validate_seed(validate.seed, identity)
                            key = _hash({"identity": identity, "validate": vsettings, "validate_seed": vseed,
                                         "ofdr": __version__})[:16]
                            runs.append(RunSpec(
                                index=len(runs), scenario=scen_text, scenario_file=scen_file,
                                scenario_name=scenario.name, mode_item=item, planner=label, variant=shown,
                                given=given, options=options, validate=validate, validate_seed=vseed,
                                validate_spawn_key=vkey, key=key))
    keys = [r.key for r in runs]
    if len(set(keys)) != len(keys):  # only if two spec entries name the same run
        raise _fail(source, "sweep", "two entries give the same run (e.g. a scenario file that is a copy of "
                    "another); list each once")
    return SweepSpec(name=s.name, source=source, scenarios={k: v[0] for k, v in scenarios.items()},
                     runs=tuple(runs), validate=validate, document=dict(document), notes=tuple(notes))


def load_spec(spec: str | Path | Mapping[str, Any] | SweepSpec) -> SweepSpec:
    """A checked :class:`SweepSpec` from a TOML file path, a parsed document or a spec.

    Raises
    ------
    SweepError
        The file is missing or not TOML, or the spec is invalid (one line naming the key).
    """
    if isinstance(spec, SweepSpec):
        return spec
    if isinstance(spec, Mapping):
        return build_spec(spec, "spec")
    path = Path(spec)
    text = read_text_file(path, "spec file", SweepError, "; give the path of a sweep spec (.toml)")
    try:
        document = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise SweepError(f"spec file {path}: not valid TOML ({err})") from None
    return build_spec(document, f"spec file {path}", base=path.resolve().parent)


#: Fastest planning rate measured (``det`` on ``paper``, compiled loop): estimates are lower bounds.
ITERATIONS_PER_S = 30_000

#: Fastest Monte Carlo rate assumed (rollout-steps per second and process; measured: 0.5-5 M).
ROLLOUT_STEPS_PER_S = 20e6


def estimate_seconds(spec: SweepSpec, plans: bool = True, validation: bool = True) -> float:
    """A lower bound on a campaign's compute in one process, in seconds.

    Each run plans its ``iterations`` (or its ``time_budget``, if shorter) at
    :data:`ITERATIONS_PER_S`; with ``[sweep.validate]`` each run checks ``samples`` rollouts per
    family of at least one edge (``controller.horizon + 1`` steps) at :data:`ROLLOUT_STEPS_PER_S`.
    """
    total = 0.0
    for r in spec.runs:
        if plans:
            t = r.options.iterations / ITERATIONS_PER_S
            total += t if r.options.time_budget is None else min(t, r.options.time_budget)
        if validation and r.validate is not None:
            steps = spec.scenarios[r.scenario].controller.horizon + 1
            total += r.validate.samples * len(r.validate.noise) * steps / ROLLOUT_STEPS_PER_S
    return total


def spec_summary(spec: SweepSpec) -> dict[str, Any]:
    """The spec's manifest entry: name, digest, run count, the document as read."""
    return {"name": spec.name, "digest": spec.digest, "runs": len(spec.runs), "ofdr_version": __version__,
            "spec": json.loads(_canonical(spec.document))}


def grid_text(runs: Sequence[RunSpec]) -> str:
    """``3 scenarios x 4 planners x 3 alpha x 30 seeds = 1080 runs`` (the distinct values per axis)."""
    def n(attr: str) -> int:
        return len({getattr(r, attr) if attr != "seed" else r.options.seed for r in runs})

    return (f"{n('scenario')} scenario(s) x {n('planner')} planner(s) x "
            f"{len({r.options.alpha for r in runs})} alpha x {n('seed')} seed(s) = {len(runs)} runs")
