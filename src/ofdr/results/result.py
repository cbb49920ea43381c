"""Plan results: the best path, its beliefs and the policy that flies it, and their export."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ofdr import __version__
from ofdr.options import PlannerOptions
from ofdr.planning.planner import Planner
from ofdr.problem.geometry import segment_polygon_distance
from ofdr.problem.scenario import Scenario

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


@dataclass(eq=False)
class PlanResult:
    """Outcome of one planning run.

    Attributes
    ----------
    scenario : Scenario
    options : PlannerOptions
    planner : Planner
        The planner with its tree and caches (for figures and the tree export).
    path : PathData or None
        The best goal-reaching path, None when no node reached the goal.
    planning_s : float
    message : str
        Why no path was found (empty when one was).
    interrupted : bool
        Stopped early by a stop request (Ctrl-C or callback).
    """

    scenario: Scenario
    options: PlannerOptions
    planner: Planner
    path: PathData | None
    planning_s: float
    message: str = ""
    interrupted: bool = False
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def goal_reached(self) -> bool:
        return self.path is not None

    @property
    def n_nodes(self) -> int:
        return self.planner.tree.n

    def to_dict(self) -> dict[str, Any]:
        """The ``result.json`` document (see the README for its fields)."""
        return result_document(self)


def min_clearance(means: np.ndarray, planner: Planner) -> float:
    """Smallest distance of the mean path to the (mean) obstacles, m (inf with none).

    Parameters
    ----------
    means : numpy.ndarray, shape (N + 1, nz)
        Z-means along the path; each obstacle is tested in its own frame (``p − c``), so moving
        obstacles are compared with their mean position at the same step.
    """
    env = planner.env
    if env.n_obstacles == 0 or means.shape[0] < 2:
        return float("inf")
    rel = np.einsum("iaz,tz->tia", env.rel, means)  # (N+1, n_obs, 2)
    d = segment_polygon_distance(
        rel[:-1], rel[1:], env.vertices[None], env.face_normals[None], env.face_offsets[None],
    )
    return float(d.min())


def extract_path(planner: Planner, node: int) -> PathData:
    """Per-step beliefs and policy along the tree path from the root to ``node``."""
    tree, cache = planner.tree, planner.cache
    nodes = tree.path_to(node)
    mean = [tree.means[0, 0][None]]
    risk = [tree.risk[0, 0][None]]
    K, k = [], []
    for q in nodes[1:]:
        mean.append(tree.means[q, 1:])
        risk.append(tree.risk[q, 1:])
        K.append(planner.Kz)
        k.append(np.einsum("tmk,k->tm", planner.Fp, tree.target[q]))
    mean_a = np.concatenate(mean)
    N = mean_a.shape[0] - 1
    cache.ensure(N)
    nz = planner.env.nz
    risk_a = np.concatenate(risk)
    K_a = np.concatenate(K) if K else np.zeros((0, planner.Kz.shape[1], nz))
    k_a = np.concatenate(k) if k else np.zeros((0, planner.Kz.shape[1]))
    return PathData(
        nodes=nodes,
        cost=float(tree.cost[node]),
        mean=mean_a,
        cov=cache.Pi[: N + 1, :nz, :nz].copy(),
        estimate_cov=cache.Pi[: N + 1, nz:, nz:].copy(),
        filter_cov=cache.S[: N + 1].copy(),
        risk=risk_a.sum(axis=-1),
        risk_per_obstacle=risk_a,
        K=K_a,
        k=k_a,
        L=cache.L[1 : N + 1].copy(),
        min_clearance=min_clearance(mean_a, planner),
    )


def build_result(planner: Planner) -> PlanResult:
    """Collect a finished (or interrupted) planner's outcome."""
    best = planner.best_node()
    path = extract_path(planner, best) if best is not None else None
    return PlanResult(
        scenario=planner.scenario, options=planner.options, planner=planner, path=path,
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
    pl = res.planner
    env = pl.env
    o = res.options
    model = env.to_dict()
    model.update({
        "root_mean": _arr(env.prior_mean),
        "root_cov": _arr(pl.S0),
        "root_gain": _arr(pl.L0),
        "dt": res.scenario.robot.dt,
        "horizon": pl.T,
    })
    doc: dict[str, Any] = {
        "schema_version": SCHEMA_VERSION,
        "ofdr_version": __version__,
        "mode": o.mode,
        "alpha": o.alpha,
        "risk_allocation": o.risk_allocation,
        "risk_bound": o.risk_bound,
        "seed": o.seed,
        "iterations": pl.stats.iterations,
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
        "tree": {"nodes": pl.tree.n, "goal_nodes": len(pl.goal_nodes)},
        "stats": pl.stats.to_dict(),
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
