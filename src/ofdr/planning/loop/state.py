"""The compiled loop's data: the problem it reads (:class:`LoopProblem`), the tree and stores it
writes (:class:`LoopState`), a batch of edges (:class:`EdgeBatch`), a chunk's work arrays
(:class:`Scratch`) and the counters' indices."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from ofdr.belief.edge_kernels import install
from ofdr.planning.grid import (
    GridArrays,
)
from ofdr.risk.kernels import (
    CheckProblem,
    UnionProblem,
)

install()  # the belief seam's overloads, before numba compiles the loop


#: Relative tolerance of cost comparisons; the same as :data:`ofdr.planning.planner.COST_RTOL`.
COST_RTOL = 1e-12

# Counters (``LoopState.counters``): PlannerStats' counters, then the best-cost history's length
# (C_HIST) and the stop-request flag (C_STOP), then two more PlannerStats counters and the beliefs
# certified by the pool in compiled code (C_CERT, added to the checker's count).
(C_ITER, C_NEAREST_INF, C_ADDED, C_TRIED, C_ACCEPTED, C_REJ_INF, C_REJ_COST, C_HIST, C_STOP, C_PROP,
 C_CHECK, C_CERT) = range(12)
# Indices into ``LoopState.meta``.
M_N, M_MAXDEPTH, M_BEST, M_ROWS = range(4)
# Why a chunk returned.
DONE, NEED_ROOM, STOPPED = 0, 1, 2



class LoopProblem(NamedTuple):
    """Everything fixed during a run."""

    edges: Any
    """The propagator's edge kernel (:mod:`ofdr.belief.edge_kernels`); its type picks the kernels."""
    T: int
    nz: int
    n_in: int
    """Inputs ``m``."""
    n_meas: int
    """Measurements ``p``."""
    pos0: int
    pos1: int
    metric: np.ndarray
    """``(n_robot, dim)``: metric coordinates ``= x[:n_robot] @ metric`` (LQR); unused for Euclid."""
    lqr_metric: bool
    goal_bias: float
    goal_lo: np.ndarray
    """``(2,)`` corner of the goal's bounding box (the sampler's box)."""
    goal_span: np.ndarray
    """``(2,)`` its size."""
    goal_normals: np.ndarray
    """``(K, 2)`` goal half-spaces: inside ⇔ ``normals @ p <= offsets``."""
    goal_offsets: np.ndarray
    """``(K,)``."""
    ws_lo: np.ndarray
    """``(2,)`` the workspace's box, as for the goal."""
    ws_span: np.ndarray
    ws_normals: np.ndarray
    ws_offsets: np.ndarray
    reject_normals: np.ndarray
    """``(k, F, 2)`` static obstacles a sample must avoid."""
    reject_offsets: np.ndarray
    """``(k, F)``."""
    goal_centre: np.ndarray
    """``(2,)`` the sampler's fallback in the goal."""
    start_pos: np.ndarray
    """``(2,)`` its fallback elsewhere."""
    max_tries: int
    knearest: bool
    gamma: float
    mu_max: float
    """``inf`` for none."""
    max_step: float
    """``inf`` for none."""
    rewire: bool
    union: bool
    n_obs: int
    check: CheckProblem
    union_problem: UnionProblem
    handle: int
    """Key of the exact decider in :data:`_DECIDERS` (object mode)."""


class LoopState(NamedTuple):
    """Everything a run changes: the tree's own arrays (shared with
    :class:`~ofdr.planning.tree.BeliefTree`, shapes as documented there, ``cap`` rows), the
    bookkeeping arrays below, and read-only views of the covariance statistics."""

    target: np.ndarray
    parent: np.ndarray
    depth: np.ndarray
    means: np.ndarray
    keys: np.ndarray
    step_risk: np.ndarray
    step_method: np.ndarray
    edge_cost: np.ndarray
    cost: np.ndarray
    in_goal: np.ndarray
    first_child: np.ndarray
    next_sibling: np.ndarray
    last_child: np.ndarray
    meta: np.ndarray
    """``[n, max_depth, best node (-1: none), store rows in use]``."""
    best_cost: np.ndarray
    """``(1,)``."""
    counters: np.ndarray
    """``(12,)`` int64, see the ``C_*`` indices."""
    hist_it: np.ndarray
    """``(h,)`` best-cost history: iteration numbers."""
    hist_cost: np.ndarray
    """``(h,)`` and costs."""
    face_sd: np.ndarray
    """``(n_keys, n_sd)`` face standard deviations per covariance key and distinct face row
    (face bound; :class:`ofdr.risk.checker.FaceStatistics`)."""
    inv_face_sd: np.ndarray
    relcov: np.ndarray
    """``(n_keys, n_union, 2, 2)`` relative-position covariances per key (union bound)."""
    Pi: np.ndarray
    """``(rows, 2 nz, 2 nz)`` the store's joint covariances (``[:nz, :nz]`` the true state's)."""
    Sf: np.ndarray
    """``(rows, nz, nz)`` the store's filter covariances."""
    Lg: np.ndarray
    """``(rows, nz, p)`` the store's Kalman gains."""
    cert_M: np.ndarray
    """The union checker's certificate pool (:class:`~ofdr.risk.union.CertificatePool`), shared."""
    cert_state: np.ndarray
    """Its ``[size, next]``, shared (SDPs in Python add to the pool between compiled tests)."""
    n_keys: int
    """Covariance rows (keys) available."""
    grid: GridArrays
    grid_limit: int
    """Points the grid's cells are sized for (a chunk stops before exceeding it)."""




class EdgeBatch(NamedTuple):
    """Work arrays of a batch of ``n`` edges (candidate parents, rewire candidates, a subtree).

    ``means (n, T1, nz)``, ``keys (n, T1)``, each step's risk as checked ``srisk (n, T1)`` (the
    union's value as decided, or the face bounds summed) and its method ``smeth (n, T1)``
    (:meth:`~ofdr.risk.checker.RiskChecker.step_record`; each obstacle's own bound lives only in
    the check's scratch, :attr:`Scratch.prisk`); for a propagator with per-edge
    covariances (:func:`~ofdr.belief.edge_kernels.per_edge`) also each edge's own belief rows
    ``0..T`` (row 0 the parent's): nominal inputs ``U (n, T, m)``, gains ``K (n, T, m, nz)``,
    ``Pi (n, T1, 2nz, 2nz)``, ``Sf (n, T1, nz, nz)``, ``Lg (n, T1, nz, p)``, what the risk check
    derives from them (``rel (n, T1, n_rows, 2, 2)`` relative covariances, one per
    ``UnionProblem.rep`` row, ``fm``/``ifm (n, T1, n_sd)``
    face deviations and their inverses) and ``ready (n,)`` (beliefs computed). Depth-cached
    propagators get one-row placeholders there.
    """

    means: np.ndarray
    keys: np.ndarray
    srisk: np.ndarray
    smeth: np.ndarray
    U: np.ndarray
    K: np.ndarray
    Pi: np.ndarray
    Sf: np.ndarray
    Lg: np.ndarray
    rel: np.ndarray
    fm: np.ndarray
    ifm: np.ndarray
    ready: np.ndarray




class Scratch(NamedTuple):
    """Work arrays of one chunk (allocated once per :func:`run_iterations` call)."""

    s: np.ndarray
    kap: np.ndarray
    step_ok: np.ndarray
    segment_ok: np.ndarray
    q: np.ndarray
    W: np.ndarray
    z: np.ndarray
    c: np.ndarray
    bval: np.ndarray
    bmeth: np.ndarray
    urisk: np.ndarray
    qm: np.ndarray
    cm: np.ndarray
    cov: np.ndarray
    covs: np.ndarray
    prisk: np.ndarray
    """``(T1, n_obs)`` the face check's bound of every obstacle at every step of the edge it checks."""
