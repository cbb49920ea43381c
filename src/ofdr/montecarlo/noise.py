"""Noise families with the same mean and covariance: the distributions a Monte Carlo check uses.

Every family draws *standardised* samples (mean 0, identity covariance) that the simulation maps
through a covariance factor, so every noise term has exactly the specified moments; only the
shape differs.

* ``gaussian`` — standard normal.
* ``uniform`` — ``U(−√3, √3)`` per coordinate.
* ``laplace`` — Laplace with scale ``1/√2`` per coordinate.
* ``student-t[:ν]`` — Student-t with ``ν > 2`` degrees of freedom, scaled by ``sqrt((ν − 2)/ν)``
  (default ν = 5).
* ``sparse[:p]`` — 0 with probability ``1 − p``, ``±1/√p`` with probability ``p/2`` each, per
  coordinate: rare, large shocks (default p = 0.05).
* ``worst-case`` — built per plan (see :mod:`ofdr.validate`): the stacked noise is
  ``η = ĝ ξ + (I − ĝĝᵀ) ζ`` with ``ξ`` the two-point variable that makes Cantelli's bound tight on
  the plan's most critical face and ``ζ`` Gaussian.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ofdr.errors import OptionError

FAMILIES = ("gaussian", "uniform", "laplace", "student-t", "sparse", "worst-case")


@dataclass(frozen=True)
class NoiseFamily:
    """A noise family and its shape parameter.

    Attributes
    ----------
    name : str
        One of :data:`FAMILIES`.
    param : float or None
        ν for ``student-t``, p for ``sparse``, unused otherwise.
    """

    name: str
    param: float | None = None

    @property
    def label(self) -> str:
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
        if n == "student-t":
            nu = float(self.param)
            return rng.standard_t(nu, shape) * np.sqrt((nu - 2.0) / nu)
        if n == "sparse":
            p = float(self.param)
            u = rng.random(shape)
            mag = 1.0 / np.sqrt(p)
            return np.where(u < p / 2, mag, np.where(u < p, -mag, 0.0))
        raise AssertionError(n)


def parse_family(text: str) -> NoiseFamily:
    """Parse ``name[:param]``; raises :class:`OptionError` naming the problem."""
    name, _, param = text.strip().partition(":")
    if name not in FAMILIES:
        raise OptionError(f"--noise: unknown family {name!r} (known: {', '.join(FAMILIES)})")
    if name in ("student-t", "sparse"):
        default = 5.0 if name == "student-t" else 0.05
        try:
            value = float(param) if param else default
        except ValueError:
            raise OptionError(f"--noise: {name} parameter must be a number, got {param!r}") from None
        if name == "student-t" and not value > 2:
            raise OptionError(f"--noise: student-t needs nu > 2 for a finite covariance, got {value:g}")
        if name == "sparse" and not (0 < value <= 1):
            raise OptionError(f"--noise: sparse needs p in (0, 1], got {value:g}")
        return NoiseFamily(name, value)
    if param:
        raise OptionError(f"--noise: family {name} takes no parameter")
    return NoiseFamily(name)


def parse_families(text: str) -> list[NoiseFamily]:
    """Parse a comma-separated list of families."""
    fams = [parse_family(t) for t in text.split(",") if t.strip()]
    if not fams:
        raise OptionError("--noise: give at least one family, e.g. gaussian,sparse,worst-case")
    return fams


def sqrt_factor(cov: np.ndarray) -> np.ndarray:
    """A factor ``F`` with ``F Fᵀ = cov`` for a PSD (possibly singular) matrix, shape (n, n)."""
    w, U = np.linalg.eigh(0.5 * (cov + cov.T))
    return U * np.sqrt(np.maximum(w, 0.0))
