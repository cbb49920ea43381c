"""Plan results as plain data: the best path, its beliefs and the policy that flies it, and the tree.

A :class:`PlanResult` holds arrays and small dataclasses only (no planner, no caches), so it pickles
small and can be sent between processes; :func:`build_result` extracts it from a finished planner.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from ofdr import __version__
from ofdr.options import PlannerOptions
from ofdr.problem.geometry import segment_polygon_distance
from ofdr.problem.model import StateModel
from ofdr.problem.scenario import Scenario

if TYPE_CHECKING:
    from ofdr.planning.planner import Planner

SCHEMA_VERSION = 1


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
        Risk bound of every step as checked, summed over obstacles.
    risk_per_obstacle : numpy.ndarray, shape (N + 1, n_obs)
    K : numpy.ndarray, shape (N, m, nz)
        Feedback gains: ``u_t = K_t ẑ_t + k_t``.
    k : numpy.ndarray, shape (N, m)
        Feed-forward terms.
    L : numpy.ndarray, shape (N, nz, p)
        Kalman gain applied with measurement ``y_{t+1}``.
    min_clearance : float
        Smallest Euclidean distance from the mean path (segments) to any obstacle, m.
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
    risk : numpy.ndarray, shape (n, T + 1, n_obs)
        Risk bound of every obstacle at every step of the edge, as checked.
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
        return self.covariances[self.cov_index[:, -1]]

    def step_covs(self) -> np.ndarray:
        """True-state covariance of every step of every edge, shape (n, T + 1, nz, nz)."""
        return self.covariances[self.cov_index]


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
        """The ``result.json`` document (see the README for its fields)."""
        return result_document(self)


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
    rel = np.einsum("iaz,tz->tia", model.rel, means)  # (N+1, n_obs, 2)
    d = segment_polygon_distance(
        rel[:-1], rel[1:], model.vertices[None], model.face_normals[None], model.face_offsets[None],
    )
    return float(d.min())


def extract_path(planner: Planner, node: int) -> PathData:
    """Per-step beliefs and policy along the tree path from the root to ``node``."""
    tree, prop = planner.tree, planner.propagator
    store = prop.store
    nodes = tree.path_to(node)
    edges = nodes[1:]
    mean = np.concatenate([tree.means[0, :1]] + [tree.means[q, 1:] for q in edges])
    keys = np.concatenate([tree.keys[0, :1]] + [tree.keys[q, 1:] for q in edges])
    risk = np.concatenate([tree.risk[0, :1]] + [tree.risk[q, 1:] for q in edges])
    m = planner.model.B.shape[1]
    nz = planner.model.nz
    if edges:
        ids = np.array(edges)
        K, k = prop.policy(tree.keys[ids, 0], tree.target[ids])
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
        risk=risk.sum(axis=-1),
        risk_per_obstacle=risk,
        K=K_a,
        k=k_a,
        L=store.gain(keys[1:]).copy(),
        min_clearance=min_clearance(mean, planner.model),
    )


def tree_data(planner: Planner) -> TreeData:
    """The planner's tree as plain arrays (covariances de-duplicated by store key)."""
    t, n = planner.tree, planner.tree.n
    keys = t.keys[:n]
    uniq, inverse = np.unique(keys, return_inverse=True)
    return TreeData(
        parent=t.parent[:n].copy(), depth=t.depth[:n].copy(), target=t.target[:n].copy(),
        cost=t.cost[:n].copy(), edge_cost=t.edge_cost[:n].copy(), in_goal=t.in_goal[:n].copy(),
        means=t.means[:n].copy(), risk=t.risk[:n].copy(),
        cov_index=inverse.reshape(keys.shape), covariances=planner.propagator.store.true_cov(uniq).copy(),
    )


def build_result(planner: Planner) -> PlanResult:
    """Collect a finished (or interrupted) planner's outcome as plain data."""
    best = planner.best_node()
    prop = planner.propagator
    return PlanResult(
        scenario=planner.scenario, options=planner.options, model=planner.model,
        root_cov=prop.store.true_cov(prop.root_key).copy(),
        root_gain=prop.store.gain(prop.root_key).copy(),
        tree=tree_data(planner),
        path=extract_path(planner, best) if best is not None else None,
        stats=planner.stats.to_dict(), n_goal_nodes=len(planner.goal_nodes),
        planning_s=planner.elapsed, message=planner.explain(), interrupted=planner.interrupted,
    )


def _arr(a: np.ndarray) -> list:
    return np.asarray(a, dtype=float).tolist()


def _obstacle_entry(ob: Any, zi: tuple[int, int] | None) -> dict[str, Any]:
    d: dict[str, Any] = {"name": ob.name, "kind": ob.kind, **ob.shape.to_dict()}
    if zi is not None:
        d["z_index"] = list(zi)
        d["motion"] = ob.motion
        d["sensor"] = ob.sensor
    return d


def result_document(res: PlanResult) -> dict[str, Any]:
    """``result.json`` content of a :class:`PlanResult`."""
    env = res.model
    o = res.options
    model = env.to_dict()
    model.update({
        "root_mean": _arr(env.prior_mean),
        "root_cov": _arr(res.root_cov),
        "root_gain": _arr(res.root_gain),
        "dt": res.scenario.robot.dt,
        "horizon": res.horizon,
    })
    doc: dict[str, Any] = {
        "schema_version": SCHEMA_VERSION,
        "ofdr_version": __version__,
        "mode": o.mode,
        "alpha": o.alpha,
        "risk_allocation": o.risk_allocation,
        "risk_bound": o.risk_bound,
        "seed": o.seed,
        "iterations": res.stats["iterations"],
        "goal_reached": res.goal_reached,
        "message": res.message,
        "interrupted": res.interrupted,
        "options": o.to_dict(),
        "scenario": res.scenario.to_dict(),
        "model": model,
        "obstacles": [_obstacle_entry(ob, zi) for ob, zi in
                      zip(res.scenario.obstacles, env.obstacle_z_index, strict=True)],
        "goal": res.scenario.goal.to_dict(),
        "workspace": res.scenario.workspace.to_dict(),
        "tree": {"nodes": res.n_nodes, "goal_nodes": res.n_goal_nodes},
        "stats": res.stats,
        "timing": {"planning_s": res.planning_s},
        "path": None,
        "policy": None,
    }
    if res.path is not None:
        p = res.path
        doc["path"] = {
            "cost": p.cost,
            "steps": p.steps,
            "nodes": p.nodes,
            "min_clearance": p.min_clearance,
            "mean": _arr(p.mean),
            "cov": _arr(p.cov),
            "estimate_cov": _arr(p.estimate_cov),
            "filter_cov": _arr(p.filter_cov),
            "risk": _arr(p.risk),
            "risk_per_obstacle": _arr(p.risk_per_obstacle),
        }
        doc["policy"] = {"K": _arr(p.K), "k": _arr(p.k), "L": _arr(p.L)}
    return doc
