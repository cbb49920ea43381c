"""Settings of ``ofdr run``: episodes, replanning rule, noise and the surprises, validated.

The same names work as library keywords (``ofdr.run(..., replan="edge")``), CLI flags
(``--replan edge``) and keys of a scenario file's ``[run]`` table (explicit arguments win).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from ofdr.errors import OptionError
from ofdr.montecarlo.noise import NoiseFamily, parse_family

#: Largest number of episodes accepted.
MAX_EPISODES = 1_000_000

#: The ``noise`` value that flies without any noise (true state = planned mean, for checks).
NO_NOISE = "none"


def parse_replan(text: str) -> tuple[str, int]:
    """``never``, ``edge`` or ``every:K`` -> (rule, K) (K = 0 unless ``every``).

    Raises
    ------
    OptionError
        Naming ``replan``.
    """
    if not isinstance(text, str):
        raise OptionError(f"replan: expected never, edge or every:K, got {text!r}")
    t = text.strip()
    if t in ("never", "edge"):
        return t, 0
    head, _, k = t.partition(":")
    if head == "every":
        try:
            K = int(k)
        except ValueError:
            K = 0
        if K >= 1 and str(K) == k.strip():
            return "every", K
        raise OptionError(f"replan: every:K needs a whole number of steps K >= 1, got {text!r} "
                          "(e.g. every:10)")
    raise OptionError(f"replan: expected never, edge or every:K (e.g. every:10), got {text!r}")


def _number(key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        raise OptionError(f"{key}: expected a number, got {v!r}")
    x = float(v)
    if not math.isfinite(x):
        raise OptionError(f"{key}: must be finite, got {v!r}")
    return x


def _integer(key: str, v: Any, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, numbers.Integral) or not lo <= int(v) <= hi:
        raise OptionError(f"{key}: expected a whole number in [{lo}, {hi}], got {v!r}")
    return int(v)


@dataclass(frozen=True)
class RunSettings:
    """What ``ofdr run`` simulates (validated at construction).

    Attributes
    ----------
    episodes : int
        Episodes to fly, each with its own true world drawn from ``SeedSequence(seed).spawn``.
    replan : str
        ``never`` (fly the initial plan), ``edge`` (replan from the current belief whenever a node
        of the current plan is reached, i.e. every ``T`` steps) or ``every:K`` (every ``K`` steps).
    replan_budget : float or None
        Seconds of planning per replan (None: only ``replan_iterations`` limits it). With a time
        budget the trees depend on the machine's speed; runs are bit-reproducible with
        ``replan_budget = None``.
    replan_iterations : int or None
        Iterations per replan (None: the planner's ``iterations``).
    noise : str
        The noise family of the true world (``ofdr validate``'s names, see
        :mod:`ofdr.montecarlo.noise`), or ``none``: no noise at all (the true initial state is the
        root estimate; the robot flies the planned mean).
    seed : int
        Seed of the episodes' worlds (and of the replans' planner seeds), recorded in ``run.json``.
    obstacle_velocity_error : float
        Every moving (constant-velocity) estimated obstacle's true initial velocity is its drawn
        velocity plus this fraction of its prior mean velocity (0.3: 30 % faster than the prior
        says); the robot's filter still starts from the prior.
    dropout : tuple of float or None
        ``(t0, t1)`` seconds: no measurement reaches the filter for ``t0 <= t < t1`` (it only
        predicts; its covariance grows).
    max_steps : int or None
        Stop an episode after this many steps (None: 4 × the initial plan's steps + 10 × T).
    """

    episodes: int = 100
    replan: str = "never"
    replan_budget: float | None = None
    replan_iterations: int | None = None
    noise: str = "gaussian"
    seed: int = 0
    obstacle_velocity_error: float = 0.0
    dropout: tuple[float, float] | None = None
    max_steps: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "episodes", _integer("episodes", self.episodes, 1, MAX_EPISODES))
        parse_replan(self.replan)
        object.__setattr__(self, "replan", self.replan.strip())
        if self.replan_budget is not None:
            b = _number("replan_budget", self.replan_budget)
            if not b > 0:
                raise OptionError(f"replan_budget: must be > 0 seconds (or none), got {self.replan_budget!r}")
            object.__setattr__(self, "replan_budget", b)
        if self.replan_iterations is not None:
            object.__setattr__(self, "replan_iterations",
                               _integer("replan_iterations", self.replan_iterations, 1, 10**9))
        if not isinstance(self.noise, str):
            raise OptionError(f"noise: expected a family name, got {self.noise!r}")
        if self.noise.strip() != NO_NOISE:
            try:
                fam = parse_family(self.noise)
            except OptionError as err:
                raise OptionError(f"noise: {str(err).removeprefix('--noise: ')}") from None
            object.__setattr__(self, "noise", fam.label)
        else:
            object.__setattr__(self, "noise", NO_NOISE)
        object.__setattr__(self, "seed", _integer("seed", self.seed, 0, 2**64 - 1))
        e = _number("obstacle_velocity_error", self.obstacle_velocity_error)
        if not -1.0 <= e <= 10.0:
            raise OptionError(f"obstacle_velocity_error: must be a fraction of the prior velocity in "
                              f"[-1, 10] (0.3: 30 % faster), got {e:g}")
        object.__setattr__(self, "obstacle_velocity_error", e)
        if self.dropout is not None:
            d = self.dropout
            if isinstance(d, str) or not hasattr(d, "__len__") or len(d) != 2:
                raise OptionError(f"dropout: expected [t0, t1] in seconds, got {d!r}")
            t0, t1 = _number("dropout[0]", d[0]), _number("dropout[1]", d[1])
            if not 0 <= t0 < t1:
                raise OptionError(f"dropout: needs 0 <= t0 < t1 seconds, got [{t0:g}, {t1:g}]")
            object.__setattr__(self, "dropout", (t0, t1))
        if self.max_steps is not None:
            object.__setattr__(self, "max_steps", _integer("max_steps", self.max_steps, 1, 10**7))

    @property
    def replan_rule(self) -> tuple[str, int]:
        """(``never``|``edge``|``every``, K)."""
        return parse_replan(self.replan)

    @property
    def family(self) -> NoiseFamily | None:
        """The noise family, None for ``none``."""
        return None if self.noise == NO_NOISE else parse_family(self.noise)

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["dropout"] = None if self.dropout is None else list(self.dropout)
        return d

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], base: RunSettings | None = None,
                     where: str = "") -> RunSettings:
        """Settings from ``values`` over ``base`` (default: the defaults); unknown keys refused.

        ``"none"`` stands for None in ``replan_budget``, ``replan_iterations``, ``dropout`` and
        ``max_steps`` (TOML has no null).
        """
        names = [f.name for f in fields(cls)]
        prefix = f"{where}." if where else ""
        unknown = sorted(set(values) - set(names))
        if unknown:
            import difflib

            close = difflib.get_close_matches(unknown[0], names, n=1)
            hint = f"did you mean {close[0]}? " if close else ""
            raise OptionError(f"{prefix}{unknown[0]}: not a run setting ({hint}settings: {', '.join(names)})")
        d = (base or cls()).to_dict()
        for k, v in values.items():
            if isinstance(v, str) and v.strip().lower() == "none" and k in (
                    "replan_budget", "replan_iterations", "dropout", "max_steps"):
                v = None
            d[k] = v
        if d["dropout"] is not None and not isinstance(d["dropout"], str | bytes):
            d["dropout"] = tuple(d["dropout"]) if hasattr(d["dropout"], "__iter__") else d["dropout"]
        try:
            return cls(**d)
        except OptionError as err:
            if prefix:
                raise OptionError(f"{prefix}{err}") from None
            raise
