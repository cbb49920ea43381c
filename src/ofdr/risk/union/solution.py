"""The exact union value with its certificate (:class:`UnionSolution`) and the names of
Clarabel's statuses (:func:`solver_status_name`, :data:`SOLVED_STATUSES`)."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class UnionSolution:
    """Exact worst-case probability of the union, with its certificate.

    Attributes
    ----------
    value : float
        ``U = min tr(M Omega)``, the worst-case probability of the union (1.0 if the mean is
        inside an obstacle, 0.0 without obstacles or for a deterministic step outside them).
    M : ndarray, shape (n + 1, n + 1)
        The optimal quadratic in the **original** coordinates: ``q(xi) = [xi;1]^T M [xi;1]`` is
        ``>= 0`` everywhere, ``>= 1`` on every obstacle and ``E q = value``.
    tau : tuple of ndarray, shapes (F_i,)
        Multipliers of the faces of each obstacle in the caller's row order (0 for dropped rows),
        such that ``M - e e^T + sum_j tau_ij [[0, r_j/2], [r_j^T/2, -b_j]]`` is PSD.
    status : str
        The name of Clarabel's ``SolverStatus`` (``"Solved"``, ``"AlmostSolved"``, ...;
        :func:`solver_status_name`), or ``"inside"``, ``"empty"``, ``"deterministic"`` when no
        solve was needed, or ``"Certified"`` / ``"Refuted"`` (:meth:`PreparedUnionSDP.solve`).
    dim : int
        Dimension ``k`` of the reduced problem (the SDP matrices are ``(k + 1) x (k + 1)``).
    solve_time : float
        Clarabel's own solve time in seconds (0.0 without a solve).
    """

    value: float
    M: np.ndarray
    tau: tuple[np.ndarray, ...]
    status: str
    dim: int
    solve_time: float

    @property
    def solved(self) -> bool:
        """Whether Clarabel solved the SDP to the end (``value`` is then the exact ``U``)."""
        return self.status in SOLVED_STATUSES


#: Names (:func:`solver_status_name`) of the Clarabel statuses whose solution is the exact value.
SOLVED_STATUSES = ("Solved", "AlmostSolved")


@functools.cache
def _solver_status_names() -> dict[Any, str]:
    import clarabel

    S = clarabel.SolverStatus
    return {getattr(S, a): a for a in dir(S) if isinstance(getattr(S, a), S)}


def solver_status_name(status: Any) -> str:
    """The readable name of a ``clarabel.SolverStatus`` member (``"Solved"``, ``"MaxIterations"``,
    ...): the one conversion from Clarabel's enum to :attr:`UnionSolution.status`."""
    return _solver_status_names().get(status, str(status))
