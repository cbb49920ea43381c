"""Plan results as plain data: the best path, its beliefs and the policy that flies it, and the tree.

A :class:`PlanResult` holds arrays and small dataclasses only (no planner, no caches), so it pickles
small and can be sent between processes; :func:`build_result` extracts it from a finished planner.
Its file form (``result.json``) is written by :mod:`ofdr.results.document`; :meth:`PlanResult.to_plan`
gives the in-process :class:`~ofdr.results.plan.Plan` that validation, runs, sweeps and the
controller use (read by :mod:`ofdr.results.reader`, without JSON text).
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from ofdr.options import PlannerOptions
from ofdr.problem.geometry import segment_polygon_distance
from ofdr.problem.model import StateModel
from ofdr.problem.scenario import Scenario
from ofdr.results.document import result_document

if TYPE_CHECKING:
    from ofdr.planning.planner import Planner
    from ofdr.results.plan import Plan


@dataclass(frozen=True, eq=False)
class PathData:
    """The best path, step by step (``N = depth · T`` steps, ``N + 1`` beliefs).

    Attributes
    ----------
    nodes : list of int
        Tree node ids from the root to the goal node.
    cost : float
        Cost-to-come of the goal node.
    mean : numpy.ndarray, shape (N + 1, nz)
        True-state mean (equal to the estimate's mean) at every step.
    cov : numpy.ndarray, shape (N + 1, nz, nz)
        True-state covariance at every step.
    estimate_cov : numpy.ndarray, shape (N + 1, nz, nz)
        Covariance of the estimate.
    filter_cov : numpy.ndarray, shape (N + 1, nz, nz)
        Kalman filter error covariance ``S_t`` (``cov = estimate_cov + filter_cov``).
    risk : numpy.ndarray, shape (N + 1,)
        Risk of every step as checked: under the union bound the worst-case probability of the
        union as decided (see ``risk_method``), else the obstacles' bounds summed.
    risk_per_obstacle : numpy.ndarray, shape (N + 1, n_obs)
        Each obstacle's own bound (the exact polytope bound under ``union``), re-derived after
        planning from the path's beliefs by the checker's own kernels
        (:meth:`ofdr.risk.checker.RiskChecker.path_risk`: the tree keeps only each step's total).
    risk_method : tuple of str or None
        Union bound only: how each step's ``risk`` was decided — ``"sdp"`` or ``"slab"`` (the exact
        value), ``"summed"``, ``"cheap"`` or ``"certificate"`` (an upper bound that proved the step
        within α). None for the face and polytope bounds.
    K : numpy.ndarray, shape (N, m, nz)
        Feedback gains: ``u_t = K_t ẑ_t + k_t``.
    k : numpy.ndarray, shape (N, m)
        Feed-forward terms.
    L : numpy.ndarray, shape (N, nz, p)
        Kalman gain applied with measurement ``y_{t+1}``.
    min_clearance : float
        Smallest Euclidean distance from the mean path (segments) to any obstacle, m.
    u_nominal : numpy.ndarray, shape (N, m), or None
        Nonlinear robots: the nominal inputs ``ū_t`` about which the policy is linearised
        (``u_t = sat(ū_t + K_t (ẑ_t − z̄_t))`` with ``z̄ = mean``, which is ``sat(K_t ẑ_t + k_t)``);
        None for a linear robot.
    """

    nodes: list[int]
    cost: float
    mean: np.ndarray
    cov: np.ndarray
    estimate_cov: np.ndarray
    filter_cov: np.ndarray
    risk: np.ndarray
    risk_per_obstacle: np.ndarray
    K: np.ndarray
    k: np.ndarray
    L: np.ndarray
    min_clearance: float
    risk_method: tuple[str, ...] | None = None
    u_nominal: np.ndarray | None = None

    @property
    def steps(self) -> int:
        return int(self.K.shape[0])


@dataclass(frozen=True, eq=False)
class TreeData:
    """The tree as arrays, one row per node (``n`` nodes, ``T`` steps per edge).

    Attributes
    ----------
    parent : numpy.ndarray of int, shape (n,)
        ``-1`` for the root.
    depth : numpy.ndarray of int, shape (n,)
    target : numpy.ndarray, shape (n, 2)
    cost : numpy.ndarray, shape (n,)
        Cost-to-come.
    edge_cost : numpy.ndarray, shape (n,)
    in_goal : numpy.ndarray of bool, shape (n,)
    means : numpy.ndarray, shape (n, T + 1, nz)
        The edge's true-state means; index 0 is the parent's terminal mean (the root repeats its
        mean).
    risk : numpy.ndarray, shape (n, T + 1)
        Each step's risk as checked: under the union bound the union's value as decided, else
        the obstacles' bounds summed (each obstacle's own bound is kept for the best path only,
        :attr:`PathData.risk_per_obstacle`).
    cov_index : numpy.ndarray of int, shape (n, T + 1)
        Row of ``covariances`` for every step of every edge.
    covariances : numpy.ndarray, shape (n_cov, nz, nz)
        The distinct true-state covariances of the tree (few rows for the linear model, whose
        covariances depend only on depth).
    """

    parent: np.ndarray
    depth: np.ndarray
    target: np.ndarray
    cost: np.ndarray
    edge_cost: np.ndarray
    in_goal: np.ndarray
    means: np.ndarray
    risk: np.ndarray
    cov_index: np.ndarray
    covariances: np.ndarray

    @property
    def n_nodes(self) -> int:
        return int(self.parent.shape[0])

    @property
    def terminal_mean(self) -> np.ndarray:
        """Means at the nodes, shape (n, nz)."""
        return self.means[:, -1]

    @property
    def terminal_cov(self) -> np.ndarray:
        """True-state covariances at the nodes, shape (n, nz, nz)."""
        return cast(np.ndarray, self.covariances[self.cov_index[:, -1]])

    def step_covs(self) -> np.ndarray:
        """True-state covariance of every step of every edge, shape (n, T + 1, nz, nz)."""
        return cast(np.ndarray, self.covariances[self.cov_index])

    # Pickled compactly: step 0 of an edge repeats its parent's last step (means, risk, covariance
    # row), so it is stored only for the rows where it does not (the root, and any edge whose step
    # 0 was computed apart); integer arrays are stored in the smallest dtype that holds them. The
    # rebuilt arrays are bit-identical, dtypes included.
    _EDGE_ARRAYS = ("means", "risk", "cov_index")
    _INT_ARRAYS = ("parent", "depth", "cov_index")

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        if self.means.shape[1] > 1:
            from_parent = np.maximum(self.parent, 0)
            for k in self._EDGE_ARRAYS:
                a = getattr(self, k)
                same = (_bits(a[:, 0]) == _bits(a[from_parent, -1])).reshape(a.shape[0], -1).all(axis=1)
                same &= self.parent >= 0
                state[k] = a[:, 1:]
                state[f"_{k}_own0"] = np.flatnonzero(~same)
                state[f"_{k}_first"] = a[~same, 0]
        for k in self._INT_ARRAYS:
            state[k] = _small_int(state[k])
            state[f"_{k}_dtype"] = getattr(self, k).dtype.str
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        state = dict(state)
        for k in self._INT_ARRAYS:
            state[k] = state[k].astype(np.dtype(state.pop(f"_{k}_dtype")))
        if "_means_own0" in state:
            from_parent = np.maximum(state["parent"], 0)
            for k in self._EDGE_ARRAYS:
                tail = state[k]
                full = np.empty((tail.shape[0], tail.shape[1] + 1) + tail.shape[2:], dtype=tail.dtype)
                full[:, 1:] = tail
                full[:, 0] = tail[from_parent, -1]
                full[state.pop(f"_{k}_own0"), 0] = state.pop(f"_{k}_first")
                state[k] = full
        for k, v in state.items():
            object.__setattr__(self, k, v)


def _bits(a: np.ndarray) -> np.ndarray:
    """The values' bit patterns (so that -0.0 differs from 0.0 and NaN equals itself)."""
    a = np.ascontiguousarray(a)
    return a.view(f"u{a.dtype.itemsize}") if a.dtype.itemsize in (1, 2, 4, 8) else a


def _small_int(a: np.ndarray) -> np.ndarray:
    """``a`` in the smallest signed integer dtype that holds its values."""
    if a.size == 0:
        return a.astype(np.int8)
    lo, hi = int(a.min()), int(a.max())
    for dt in (np.int8, np.int16, np.int32):
        if np.iinfo(dt).min <= lo and hi <= np.iinfo(dt).max:
            return a.astype(dt)
    return a


@dataclass(eq=False)
class PlanResult:
    """Outcome of one planning run, as plain data.

    Attributes
    ----------
    scenario : Scenario
    options : PlannerOptions
    model : StateModel
        The environment-state model the plan was made with.
    root_cov : numpy.ndarray, shape (nz, nz)
        Covariance of the true state around the root estimate.
    root_gain : numpy.ndarray, shape (nz, p)
        Kalman gain of the root update (zeros for an unconditioned root).
    tree : TreeData
    path : PathData or None
        The best goal-reaching path, None when no node reached the goal.
    stats : dict
        The planner's counters (``PlannerStats.to_dict()``).
    n_goal_nodes : int
    planning_s : float
    message : str
        Why no path was found (empty when one was).
    interrupted : bool
        Stopped early by a stop request (Ctrl-C or callback).
    run_id : str
        A fresh ``uuid4`` hex per result; every file written from it records it, so a set of
        files can be checked to come from one run.
    calibration : dict or None
        A nonlinear robot's ``belief_bound = "calibrated"`` verdict: whether the plan's beliefs
        cover its own flights, the inflation, every round
        (:func:`ofdr.montecarlo.calibration.calibrated_plan`); None when not calibrated.
    """

    scenario: Scenario
    options: PlannerOptions
    model: StateModel
    root_cov: np.ndarray
    root_gain: np.ndarray
    tree: TreeData
    path: PathData | None
    stats: dict[str, Any]
    n_goal_nodes: int
    planning_s: float
    message: str = ""
    interrupted: bool = False
    run_id: str = field(default_factory=lambda: uuid.uuid4().hex)
    calibration: dict[str, Any] | None = None

    @property
    def goal_reached(self) -> bool:
        return self.path is not None

    @property
    def n_nodes(self) -> int:
        return self.tree.n_nodes

    @property
    def horizon(self) -> int:
        return int(self.tree.means.shape[1] - 1)

    def to_dict(self) -> dict[str, Any]:
        """The ``result.json`` document (strict-JSON-ready data; see :mod:`ofdr.results.document`)."""
        return result_document(self)

    def to_plan(self) -> Plan:
        """This result's :class:`~ofdr.results.plan.Plan`, as :func:`ofdr.results.reader.load_plan`
        of its written ``result.json`` would give it (the same checks and re-derivation; no JSON
        text is made).

        Raises
        ------
        ResultFileError
            The plan has no path (nothing to fly).
        """
        from ofdr.results.reader import plan_of  # lazy: pydantic (the reader's section models)

        return plan_of(self)


def min_clearance(means: np.ndarray, model: StateModel) -> float:
    """Smallest distance of the mean path to the (mean) obstacles, m (inf with none).

    Parameters
    ----------
    means : numpy.ndarray, shape (N + 1, nz)
        Z-means along the path; each obstacle is tested in its own frame (``p − c``), so moving
        obstacles are compared with their mean position at the same step.
    model : StateModel
    """
    if model.n_obstacles == 0 or means.shape[0] < 2:
        return float("inf")
    moving = np.array([zi is not None for zi in model.obstacle_z_index], dtype=bool)
    best = float("inf")
    if moving.any():  # each in its own frame
        rel = np.einsum("iaz,tz->tia", model.rel[moving], means)  # (N+1, n_moving, 2)
        d = segment_polygon_distance(rel[:-1], rel[1:], model.vertices[moving][None],
                                     model.face_normals[moving][None], model.face_offsets[moving][None])
        best = float(d.min())
    if not moving.all():
        best = min(best, _clearance_known(means[:, list(model.position_index)], model, ~moving))
    return best


#: Path segments measured against the pieces at a time (:func:`_clearance_known`).
CLEARANCE_CHUNK = 32


def _clearance_known(pos: np.ndarray, model: StateModel, which: np.ndarray) -> float:
    """Smallest distance from the polyline ``pos (N+1, 2)`` to the known obstacles ``which``: a
    chunk of segments at a time, measured exactly only against the obstacles whose bounding box
    is within the best distance so far of the chunk's (the box distance is a lower bound, so the
    minimum is exact; a map's thousands of far pieces are never measured)."""
    verts, nrm, off = model.vertices[which], model.face_normals[which], model.face_offsets[which]
    lo, hi = verts.min(axis=1), verts.max(axis=1)  # (k, 2)

    def nearest(seg: np.ndarray, idx: np.ndarray) -> float:
        d = segment_polygon_distance(seg[:-1, None], seg[1:, None], verts[idx][None], nrm[idx][None],
                                     off[idx][None])
        return float(d.min(initial=np.inf))

    best = float("inf")
    for a in range(0, pos.shape[0] - 1, CLEARANCE_CHUNK):
        seg = pos[a:a + CLEARANCE_CHUNK + 1]
        gap = np.maximum(np.maximum(lo - seg.max(axis=0), seg.min(axis=0) - hi), 0.0)
        box = np.hypot(gap[:, 0], gap[:, 1])  # (k,) box-to-box distance <= the true distance
        if best == float("inf"):  # a first bound: the few nearest boxes' pieces
            best = nearest(seg, np.argpartition(box, min(7, box.size - 1))[:8])
        best = min(best, nearest(seg, np.flatnonzero(box <= best)))
    return best


def extract_path(planner: Planner, node: int) -> PathData:
    """Per-step beliefs and policy along the tree path from the root to ``node``."""
    tree, prop = planner.tree, planner.propagator
    store = prop.store
    nodes = tree.path_to(node)
    edges = nodes[1:]
    mean = np.concatenate([tree.means[0, :1]] + [tree.means[q, 1:] for q in edges])
    keys = np.concatenate([tree.keys[0, :1]] + [tree.keys[q, 1:] for q in edges])
    risk = planner.checker.path_risk(mean, keys)
    # Row 0 is the root, checked by RiskChecker.root_check (under the face bound every piece
    # evaluated, no culling): its bounds as that check computed them.
    risk[0] = planner.root_risk
    step_risk = np.concatenate([tree.step_risk[0, :1]] + [tree.step_risk[q, 1:] for q in edges])
    method: tuple[str, ...] | None = None
    if planner.checker.bound == "union":
        from ofdr.risk.kernels import UNION_METHODS  # lazy: kernels + union package, union plans only

        step_method = np.concatenate([tree.step_method[0, :1]] + [tree.step_method[q, 1:] for q in edges])
        method = tuple(UNION_METHODS[int(c)] for c in step_method)
    m = planner.model.B.shape[1]
    nz = planner.model.nz
    if edges:
        ids = np.array(edges)
        K, k = prop.policy(tree.means[ids, 0], tree.keys[ids, 0], tree.target[ids])
        K_a = K.reshape(-1, m, nz)
        k_a = k.reshape(-1, m)
    else:
        K_a, k_a = np.zeros((0, m, nz)), np.zeros((0, m))
    return PathData(
        nodes=nodes,
        cost=float(tree.cost[node]),
        mean=mean,
        cov=store.true_cov(keys).copy(),
        estimate_cov=store.estimate_cov(keys).copy(),
        filter_cov=store.filter_cov(keys).copy(),
        risk=step_risk,
        risk_per_obstacle=risk,
        risk_method=method,
        K=K_a,
        k=k_a,
        L=store.gain(keys[1:]).copy(),
        min_clearance=min_clearance(mean, planner.model),
        u_nominal=_nominal_inputs(planner, edges),
    )


def _nominal_inputs(planner: Planner, edges: list[int]) -> np.ndarray | None:
    """The path's nominal inputs ``(N, m)`` for a propagator that linearises (else None)."""
    prop, tree = planner.propagator, planner.tree
    nominal = getattr(prop, "nominal_inputs", None)
    if nominal is None:
        return None
    m = planner.model.B.shape[1]
    if not edges:
        return np.zeros((0, m))
    ids = np.array(edges)
    return np.asarray(nominal(tree.means[ids, 0], tree.keys[ids, 0], tree.target[ids])).reshape(-1, m)


def tree_data(planner: Planner) -> TreeData:
    """The planner's tree as plain arrays (covariances de-duplicated by store key)."""
    t, n = planner.tree, planner.tree.n
    keys = t.keys[:n]
    uniq, inverse = np.unique(keys, return_inverse=True)
    return TreeData(
        parent=t.parent[:n].copy(), depth=t.depth[:n].copy(), target=t.target[:n].copy(),
        cost=t.cost[:n].copy(), edge_cost=t.edge_cost[:n].copy(), in_goal=t.in_goal[:n].copy(),
        means=t.means[:n].copy(), risk=t.step_risk[:n].copy(),
        cov_index=inverse.reshape(keys.shape), covariances=planner.propagator.store.true_cov(uniq).copy(),
    )


def flown_root_cov(prop: Any) -> np.ndarray:
    """The true state's covariance at the root, as a flight starts from it: the store's root row,
    unless the propagator's beliefs are inflated (then its own ``root_cov``), shape (nz, nz)."""
    if float(getattr(prop, "inflation", 1.0)) != 1.0:
        return np.array(prop.root_cov, dtype=float)
    return np.array(prop.store.true_cov(prop.root_key), dtype=float)


def build_result(planner: Planner) -> PlanResult:
    """Collect a finished (or interrupted) planner's outcome as plain data."""
    best = planner.best_node()
    prop = planner.propagator
    return PlanResult(
        scenario=planner.scenario, options=planner.options, model=planner.model,
        root_cov=flown_root_cov(prop),
        root_gain=prop.store.gain(prop.root_key).copy(),
        tree=tree_data(planner),
        path=extract_path(planner, best) if best is not None else None,
        stats=planner.stats.to_dict(), n_goal_nodes=len(planner.goal_nodes),
        planning_s=planner.elapsed, message=planner.explain(), interrupted=planner.interrupted,
    )

