"""Noise families with the same mean and covariance: the distributions a Monte Carlo check uses.

Every family draws *standardised* samples (mean 0, identity covariance) that the simulation maps
through a covariance factor, so every noise term has exactly the specified moments; only the
shape differs.

* ``gaussian`` — standard normal.
* ``uniform`` — ``U(−√3, √3)`` per coordinate.
* ``laplace`` — Laplace with scale ``1/√2`` per coordinate.
* ``student-t[:ν]`` — Student-t with ``ν > 2`` degrees of freedom, scaled by ``sqrt((ν − 2)/ν)``
  (default ν = 5). ν must be finite: ``student-t:inf`` is refused (its limit is ``gaussian``; ask
  for that by name) rather than drawn as ``t(∞) · sqrt(∞/∞)`` = NaN.
* ``sparse[:p]`` — 0 with probability ``1 − p``, ``±1/√p`` with probability ``p/2`` each, per
  coordinate: rare, large shocks (default p = 0.05).
* ``worst-case[:union|obstacle]`` — built per plan. ``obstacle`` (see
  :meth:`ofdr.montecarlo.closed_loop.ClosedLoop.worst_case`): the stacked noise is
  ``η = ĝ ξ + (I − ĝĝᵀ) ζ`` with ``ξ`` the two-point variable that makes Cantelli's bound tight on
  the plan's most critical obstacle and ``ζ`` Gaussian. ``union`` (see
  :mod:`ofdr.montecarlo.attack`): at the step of the largest exact union value, the state follows
  the union SDP's worst-case law, ``η = Q y + (I − QQᵀ) ζ``. Plain ``worst-case`` is ``union`` on a
  plan of ``risk_bound = "union"`` and ``obstacle`` on every other plan.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import numpy as np

from ofdr.errors import OptionError

FAMILIES = ("gaussian", "uniform", "laplace", "student-t", "sparse", "worst-case")


_DEFAULT_PARAM = {"student-t": 5.0, "sparse": 0.05}

#: The targets of the ``worst-case`` family (``worst-case:union``, ``worst-case:obstacle``).
ATTACKS = ("union", "obstacle")


def _check_family(name: str, param: float | None) -> str | None:
    """Why ``(name, param)`` is not a usable family, or None when it is."""
    if name not in FAMILIES:
        return f"unknown family {name!r} (known: {', '.join(FAMILIES)})"
    if name not in _DEFAULT_PARAM:
        return None if param is None else f"family {name} takes no parameter"
    if param is None:
        return f"{name} needs a parameter"
    if isinstance(param, bool) or not isinstance(param, int | float | np.integer | np.floating):
        return f"{name} parameter must be a number, got {param!r}"
    value = float(param)
    if not np.isfinite(value):
        hint = " (its limit is the gaussian family: ask for gaussian)" if name == "student-t" else ""
        return f"{name} parameter must be finite, got {value:g}{hint}"
    if name == "student-t" and not value > 2:
        return f"student-t needs nu > 2 for a finite covariance, got {value:g}"
    if name == "sparse" and not (0 < value <= 1):
        return f"sparse needs p in (0, 1], got {value:g}"
    return None


@dataclass(frozen=True)
class NoiseFamily:
    """A noise family and its shape parameter.

    Attributes
    ----------
    name : str
        One of :data:`FAMILIES`.
    param : float or None
        ν for ``student-t`` (finite, > 2), p for ``sparse`` (in (0, 1]), None otherwise; None for
        those two means the default (5 and 0.05).
    attack : {"union", "obstacle"} or None
        ``worst-case`` only: what it attacks (None: ``union`` on a union plan, else ``obstacle``).

    Raises
    ------
    OptionError
        For an unknown name or a parameter out of range, NaN or infinite.
    """

    name: str
    param: float | None = None
    attack: str | None = None

    def __post_init__(self) -> None:
        if self.attack is not None and (self.name != "worst-case" or self.attack not in ATTACKS):
            raise OptionError(f"noise family: {self.name} has no target {self.attack!r}"
                              if self.name != "worst-case" else
                              f"noise family: worst-case attacks one of {', '.join(ATTACKS)}, "
                              f"got {self.attack!r}")
        param = self.param
        if param is None and self.name in _DEFAULT_PARAM:
            param = _DEFAULT_PARAM[self.name]
        problem = _check_family(self.name, param)
        if problem is not None:
            raise OptionError(f"noise family: {problem}")
        object.__setattr__(self, "param", None if param is None else float(param))

    @property
    def label(self) -> str:
        if self.attack is not None:
            return f"{self.name}:{self.attack}"
        return self.name if self.param is None else f"{self.name}:{self.param:g}"

    def standard(self, rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
        """Standardised draws (mean 0, variance 1, independent coordinates)."""
        n = self.name
        if n == "gaussian" or n == "worst-case":
            return rng.standard_normal(shape)
        if n == "uniform":
            return rng.uniform(-np.sqrt(3.0), np.sqrt(3.0), shape)
        if n == "laplace":
            return rng.laplace(0.0, 1.0 / np.sqrt(2.0), shape)
        assert self.param is not None
        if n == "student-t":
            nu = self.param
            return cast(np.ndarray, rng.standard_t(nu, shape) * np.sqrt((nu - 2.0) / nu))
        if n == "sparse":
            p = self.param
            u = rng.random(shape)
            mag = 1.0 / np.sqrt(p)
            return np.where(u < p / 2, mag, np.where(u < p, -mag, 0.0))
        raise AssertionError(n)


def parse_family(text: str) -> NoiseFamily:
    """Parse ``name[:param]``; raises :class:`OptionError` naming the problem.

    Parameters must be finite numbers: ``student-t:inf``, ``sparse:nan`` are refused.
    ``worst-case`` takes a target instead: ``worst-case:union`` or ``worst-case:obstacle``.
    """
    name, _, param = text.strip().partition(":")
    if name not in FAMILIES:
        raise OptionError(f"--noise: unknown family {name!r} (known: {', '.join(FAMILIES)})")
    if name == "worst-case" and param:
        if param not in ATTACKS:
            raise OptionError(f"--noise: worst-case attacks {' or '.join(ATTACKS)} "
                              f"(worst-case:union, worst-case:obstacle), got {param!r}")
        return NoiseFamily(name, attack=param)
    value: float | None = None
    if name in _DEFAULT_PARAM:
        try:
            value = float(param) if param else _DEFAULT_PARAM[name]
        except ValueError:
            raise OptionError(f"--noise: {name} parameter must be a number, got {param!r}") from None
    elif param:
        raise OptionError(f"--noise: family {name} takes no parameter")
    problem = _check_family(name, value)
    if problem is not None:
        raise OptionError(f"--noise: {problem}")
    return NoiseFamily(name, value)


def parse_families(text: str) -> list[NoiseFamily]:
    """Parse a comma-separated list of families."""
    fams = [parse_family(t) for t in text.split(",") if t.strip()]
    if not fams:
        raise OptionError("--noise: give at least one family, e.g. gaussian,sparse,worst-case")
    labels = [f.label for f in fams]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise OptionError(f"--noise: family {dup[0]} is listed twice")
    return fams


def sqrt_factor(cov: np.ndarray) -> np.ndarray:
    """A factor ``F`` with ``F Fᵀ = cov`` for a PSD (possibly singular) matrix, shape (n, n)."""
    w, U = np.linalg.eigh(0.5 * (cov + cov.T))
    return cast(np.ndarray, U * np.sqrt(np.maximum(w, 0.0)))
