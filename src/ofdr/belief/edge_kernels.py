"""The belief seam of the compiled planner loop: how :mod:`ofdr.planning.compiled` propagates an
edge, for any belief propagator that offers a compiled form.

A propagator's compiled form is a ``NamedTuple`` of arrays and numbers (its *edge kernel*,
returned by the propagator's ``edge_kernel()``), and the **type** of that tuple picks the
propagator's implementations of three functions, when numba compiles the loop — one compiled
loop per kind of propagator, no branch on a kind code inside it:

``edge_nominal(kern, m0, k0, px, py, means, keys, U, K)``
    (compiled without numba's runtime: it must not allocate or assign arrays)
    The edge's per-step means ``means (T + 1, nz)`` from the parent's terminal mean ``m0`` (key
    ``k0``) to the target ``(px, py)``, and the keys with which the risk check finds its
    covariances, ``keys (T + 1,)``; for a propagator with per-edge covariances also what
    :func:`edge_beliefs` needs later (nominal inputs ``U (T, m)``, gains ``K (T, m, nz)``).
``edge_beliefs(kern, Pi0, S0, means, U, K, Pi, Sf, Lg)``
    Per-edge covariances only: the edge's joint covariances ``Pi (T + 1, 2nz, 2nz)``, filter
    covariances ``Sf`` and gains ``Lg`` (row 0 the parent's ``Pi0``, ``S0``). Covariances that
    depend only on depth (the linear model) are never computed here: they are rows of the
    propagator's store, shared by all edges at a depth.
``rows_needed(kern, T, max_depth, rows)``
    The store rows (or keys) the next iteration may address, with a tree of depth ``max_depth``
    and ``rows`` store rows in use (the compiled loop returns to Python for more room first).
``per_edge(kern)``
    Whether the propagator's covariances are per edge (then the loop checks an edge against its
    own rows ``0..T`` and writes them to the node's rows of the store when the edge is kept).

Registering a new kind is :func:`register` with its tuple type and the three functions.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, TypeVar

from ofdr.risk._jit import HAVE_NUMBA

if TYPE_CHECKING:
    import numpy as np

_F = TypeVar("_F", bound=Callable[..., Any])

_KINDS: dict[type, tuple[Callable[..., int], Callable[..., int], Callable[..., int], bool]] = {}


def register(kind: type, nominal: Callable[..., int], beliefs: Callable[..., int],
             rows_needed: Callable[..., int], per_edge_rows: bool) -> None:
    """Make the compiled loop accept edge kernels of type ``kind`` (see the module doc)."""
    _KINDS[kind] = (nominal, beliefs, rows_needed, per_edge_rows)


def edge_nominal(kern: Any, m0: np.ndarray, k0: int, px: float, py: float, means: np.ndarray,
                 keys: np.ndarray, U: np.ndarray, K: np.ndarray) -> int:
    """See the module doc (Python dispatch; numba specialises by the kernel's type)."""
    return _KINDS[type(kern)][0](kern, m0, k0, px, py, means, keys, U, K)


def edge_beliefs(kern: Any, Pi0: np.ndarray, S0: np.ndarray, means: np.ndarray, U: np.ndarray, K: np.ndarray,
                 Pi: np.ndarray, Sf: np.ndarray, Lg: np.ndarray) -> int:
    """See the module doc."""
    return _KINDS[type(kern)][1](kern, Pi0, S0, means, U, K, Pi, Sf, Lg)


def rows_needed(kern: Any, T: int, max_depth: int, rows: int) -> int:
    """See the module doc."""
    return _KINDS[type(kern)][2](kern, T, max_depth, rows)


def per_edge(kern: Any) -> bool:
    """See the module doc."""
    return _KINDS[type(kern)][3]


_installed = False


def install() -> None:
    """Teach numba the seam (its ``@overload``s); called by the compiled loop's module, so that
    importing a propagator does not import numba."""
    global _installed
    if _installed or not HAVE_NUMBA:
        return
    _installed = True
    from numba.core import types
    from numba.extending import overload

    # numba is untyped. strict=False: numba's strict check compares the typing function's
    # parameters with the implementation's, annotations included, so annotating either side
    # (mypy --strict) would fail it.
    ov: Callable[..., Callable[[_F], _F]] = overload

    def _kind_of(kern: Any) -> tuple[Callable[..., int], Callable[..., int], Callable[..., int], bool]:
        cls = getattr(kern, "instance_class", None)
        if cls not in _KINDS:
            raise TypeError(f"no compiled edge kernel registered for {kern}")
        nominal, beliefs, needed, rows = _KINDS[cls]
        # numba compiles an overload's implementation from its Python source
        return (getattr(nominal, "py_func", nominal), getattr(beliefs, "py_func", beliefs),
                getattr(needed, "py_func", needed), rows)

    # The nominal runs for every candidate edge (a dozen or more per iteration): compiled as a
    # leaf (no numba runtime, so no reference counting of the kernel tuple's arrays per call),
    # which every kind's nominal must allow (no allocation, no array assignment).
    @ov(edge_nominal, strict=False, jit_options={"_nrt": False})
    def _ov_nominal(kern: Any, m0: Any, k0: Any, px: Any, py: Any, means: Any, keys: Any, U: Any,
                    K: Any) -> Callable[..., int] | None:
        if isinstance(kern, types.BaseNamedTuple):
            return _kind_of(kern)[0]
        return None

    @ov(edge_beliefs, strict=False)
    def _ov_beliefs(kern: Any, Pi0: Any, S0: Any, means: Any, U: Any, K: Any, Pi: Any, Sf: Any,
                    Lg: Any) -> Callable[..., int] | None:
        if isinstance(kern, types.BaseNamedTuple):
            return _kind_of(kern)[1]
        return None

    @ov(rows_needed, strict=False)
    def _ov_rows_needed(kern: Any, T: Any, max_depth: Any, rows: Any) -> Callable[..., int] | None:
        if isinstance(kern, types.BaseNamedTuple):
            return _kind_of(kern)[2]
        return None

    @ov(per_edge, strict=False)
    def _ov_per_edge(kern: Any) -> Callable[[Any], bool] | None:
        if isinstance(kern, types.BaseNamedTuple):
            if _kind_of(kern)[3]:
                return lambda kern: True
            return lambda kern: False
        return None
