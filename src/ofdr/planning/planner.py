"""OFDR-RRT*: the paper's Algorithms 1 and 2 over a tree of beliefs.

The loop depends only on the steering map (:class:`~ofdr.belief.MeanMap`), the covariance cache,
the risk checker and the neighbour index; it does no I/O and reports progress by callback.

Rewiring semantics (DESIGN §5): a rewired node gets a new edge and depth, so its beliefs and those
of its whole subtree change. The subtree is re-propagated level by level and the rewire is
accepted only if every node of the subtree stays feasible and no node's cost-to-come rises
(so costs never increase during a run); otherwise the rewire is rejected and the tree is left as
it was.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ofdr.belief.linear import CovarianceCache, MeanMap, embed_gains, root_belief
from ofdr.belief.lqr import lqr_tracking
from ofdr.options import PlannerOptions
from ofdr.planning.neighbors import NeighborIndex
from ofdr.planning.tree import BeliefTree
from ofdr.problem.model import Environment
from ofdr.problem.scenario import Scenario
from ofdr.risk.bounds import tightening
from ofdr.risk.checker import RiskChecker

_COST_EPS = 1e-12


@dataclass
class PlannerStats:
    """Counters of one run."""

    iterations: int = 0
    samples_in_goal: int = 0
    nearest_infeasible: int = 0
    nodes_added: int = 0
    rewires_tried: int = 0
    rewires_accepted: int = 0
    rewires_rejected_infeasible: int = 0
    rewires_rejected_cost: int = 0
    best_cost_history: list[tuple[int, float]] = field(default_factory=list)

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        d["best_cost_history"] = [[i, c] for i, c in self.best_cost_history]
        return d


Callback = Callable[[int, "Planner"], bool | None]


class Planner:
    """One OFDR-RRT* planning problem: scenario, options and the growing tree.

    Parameters
    ----------
    scenario : Scenario
    options : PlannerOptions
    """

    def __init__(self, scenario: Scenario, options: PlannerOptions) -> None:
        self.scenario, self.options = scenario, options
        env = Environment.from_scenario(scenario)
        self.env = env
        c = scenario.controller
        r = scenario.robot
        self.gains = lqr_tracking(r.A, r.B, c.Q, c.R, c.QT, c.horizon)
        self.Kz, self.Fp = embed_gains(env, self.gains)
        self.T = c.horizon
        self.S0, self.L0 = root_belief(env, env.prior_cov, scenario.root == "measured")
        self.cache = CovarianceCache(env, self.Kz, self.S0, self.L0)
        self.cache.ensure(4 * self.T)
        self.meanmap = MeanMap(env, self.Kz, self.Fp)
        self.checker = RiskChecker(
            env, self.cache, scenario.workspace, options.mode, options.alpha,
            options.risk_allocation, options.risk_bound, options.kernel,
        )
        self.rng = np.random.default_rng(options.seed)
        self._pos = list(env.position_index)
        self._nr = env.n_robot
        # Metric coordinates: ||x L|| = sqrt(xᵀ P0 x) for the LQR cost-to-go metric.
        if options.metric == "lqr":
            w, U = np.linalg.eigh(self.gains.P[0])
            self._metric = U * np.sqrt(np.maximum(w, 0.0))
            self.index = NeighborIndex(self._nr)
        else:
            self._metric = None
            self.index = NeighborIndex(2)
        self._cov_cost: list[float] = []
        self._fast_length = self.checker.kernel == "numba"
        if self._fast_length:
            from ofdr.risk.kernels import path_length_kernel

            self._length_kernel = path_length_kernel
        boxes = []
        for region in (scenario.goal, scenario.workspace):
            xmin, xmax, ymin, ymax = region.bounds
            boxes.append((np.array([xmin, ymin]), np.array([xmax - xmin, ymax - ymin]),
                          region.normals, region.offsets))
        self._goal_box, self._ws_box = boxes
        keep = [i for i, ob in enumerate(scenario.obstacles) if ob.motion == "static"]
        shift = np.zeros((env.n_obstacles, 2))
        for i, zi in enumerate(env.obstacle_z_index):
            if zi is not None:
                shift[i] = env.prior_mean[list(zi)]
        self._reject_normals = env.face_normals[keep]
        self._reject_offsets = (env.face_offsets + np.einsum("ifk,ik->if", env.face_normals, shift))[keep]
        self.tree = BeliefTree(self.T, env.nz, env.n_obstacles)
        m0 = env.prior_mean.copy()
        root_risk = self.checker.point_risk(m0[None], np.array([0]))[0]
        self.root_risk = root_risk
        self.tree.add(
            -1, m0[self._pos], np.repeat(m0[None], self.T + 1, axis=0),
            np.repeat(root_risk[None], self.T + 1, axis=0), 0.0,
            bool(scenario.goal.contains(m0[self._pos])),
        )
        self.index.add(0, self._coords(m0[None])[0])
        self.root_feasible = self._step_ok(root_risk)
        self.goal_nodes: set[int] = {0} if self.tree.in_goal[0] else set()
        self._best: tuple[int, float] | None = (0, 0.0) if self.tree.in_goal[0] else None
        self.stats = PlannerStats()
        self.elapsed = 0.0
        self.interrupted = False

    # ----------------------------------------------------------------- helpers
    def _step_ok(self, risk: np.ndarray) -> bool:
        o = self.options
        if risk.size == 0:
            return True
        if o.risk_allocation == "optimal":
            return bool(risk.sum() <= o.alpha)
        limit = o.alpha / risk.size if o.risk_allocation == "uniform" else o.alpha
        return bool(np.all(risk <= limit))

    def _coords(self, means: np.ndarray) -> np.ndarray:
        """Metric coordinates of Z-means, shape (N, nz) -> (N, dim)."""
        if self._metric is None:
            return means[:, self._pos]
        return means[:, : self._nr] @ self._metric

    def _query_point(self, p: np.ndarray) -> np.ndarray:
        if self._metric is None:
            return p
        x = np.zeros(self._nr)
        x[self._pos] = p
        return x @ self._metric

    def near_radius(self, n: int) -> float:
        """Near radius ``min(γ sqrt(log n / n), μ_max)`` for a tree of ``n`` nodes (metric units)."""
        o = self.options
        r = math.inf if n < 2 else o.gamma * math.sqrt(math.log(n) / n)
        return min(r, o.mu_max) if o.mu_max is not None else r

    def near_k(self, n: int) -> int:
        """OMPL's ``k = ceil(e (1 + 1/d) log n)`` with ``d = 2``."""
        return max(1, math.ceil(math.e * 1.5 * math.log(max(n, 2))))

    def _near(self, q: np.ndarray) -> np.ndarray:
        n = self.tree.n
        if self.options.near == "knearest":
            return self.index.k_nearest(q, self.near_k(n))
        return self.index.within(q, self.near_radius(n))

    def _sample(self) -> np.ndarray:
        """A position uniform in the goal region (probability ``goal_bias``) or in the free
        workspace (rejection sampling from the bounding box)."""
        sc = self.scenario
        goal = self.rng.random() < self.options.goal_bias
        lo, span, normals, offsets = self._goal_box if goal else self._ws_box
        for _ in range(1000):
            p = lo + span * self.rng.random(2)
            if np.all(normals @ p <= offsets) and not self._in_obstacle(p):
                return p
        return sc.goal.vertices.mean(axis=0) if goal else sc.start_position

    def _in_obstacle(self, p: np.ndarray) -> bool:
        # Known obstacles and static estimated ones (at their prior mean); moving ones are not
        # used: a sample inside one's prior position may be a good place to be later.
        if self._reject_offsets.shape[0] == 0:
            return False
        s = self._reject_normals @ p - self._reject_offsets
        return bool(np.any(np.all(s < 0.0, axis=1)))

    def cov_cost(self, depth: int) -> float:
        """Covariance part of the expected LQG cost of an edge that starts at ``depth``."""
        while len(self._cov_cost) <= depth:
            d = len(self._cov_cost)
            self.cache.ensure((d + 1) * self.T)
            c = self.scenario.controller
            nr, total = self._nr, 0.0
            for j in range(self.T + 1):
                Ce = self.cache.estimate_cov(d * self.T + j)[:nr, :nr]
                if j < self.T:
                    K = self.gains.K[j]
                    total += float(np.trace((c.Q + K.T @ c.R @ K) @ Ce))
                else:
                    total += float(np.trace(c.QT @ Ce))
            self._cov_cost.append(total)
        return self._cov_cost[depth]

    def edge_costs(self, means: np.ndarray, target: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Cost of a batch of edges.

        Parameters
        ----------
        means : numpy.ndarray, shape (N, T + 1, nz)
        target : numpy.ndarray, shape (N, 2)
        depth : numpy.ndarray of int, shape (N,)
            Depth of each edge's start node.

        Returns
        -------
        numpy.ndarray, shape (N,)
        """
        if self.options.edge_cost == "length":
            if self._fast_length:
                return self._length_kernel(means, self._pos[0], self._pos[1])
            pos = means[:, :, self._pos]
            d = pos[:, 1:] - pos[:, :-1]
            return np.sqrt(np.einsum("ntk,ntk->nt", d, d)).sum(axis=1)
        c, nr, T = self.scenario.controller, self._nr, self.T
        target = np.broadcast_to(target, (means.shape[0], 2))
        xs = np.zeros((means.shape[0], nr))
        xs[:, self._pos] = target
        e = means[:, :, :nr] - xs[:, None]
        stage = np.einsum("ntj,jk,ntk->n", e[:, :T], c.Q, e[:, :T])
        u = np.einsum("tmz,ntz->ntm", self.Kz, means[:, :T]) + np.einsum(
            "tmk,nk->ntm", self.Fp, target
        )
        effort = np.einsum("ntm,mk,ntk->n", u, c.R, u)
        term = np.einsum("nj,jk,nk->n", e[:, T], c.QT, e[:, T])
        covc = np.array([self.cov_cost(int(d)) for d in depth])
        return stage + effort + term + covc

    def _steer_check(self, starts: np.ndarray, targets: np.ndarray, depth: np.ndarray):
        means = self.meanmap.propagate(starts, targets)
        tau0 = depth * self.T
        self.cache.ensure(int(tau0.max()) + self.T)
        return means, self.checker.check(means, tau0)

    # ----------------------------------------------------------------- the loop
    def step(self, iteration: int) -> None:
        """One iteration of Algorithm 1 (sample, extend with best parent, rewire)."""
        tree, st = self.tree, self.stats
        st.iterations += 1
        p = self._sample()
        nearest = self.index.nearest(self._query_point(p))
        o = self.options
        if o.max_step is not None:
            q = tree.means[nearest, -1, self._pos]
            dist = float(np.hypot(*(p - q)))
            if dist > o.max_step:
                p = q + (p - q) * (o.max_step / dist)
        near = self._near(self._query_point(p))
        cand = np.union1d(near, [nearest])
        depth = tree.depth[cand]
        means, chk = self._steer_check(tree.means[cand, -1], p, depth)
        k_nearest = int(np.searchsorted(cand, nearest))
        if not chk.feasible[k_nearest]:
            st.nearest_infeasible += 1
            return
        costs = tree.cost[cand] + self.edge_costs(means, p, depth)
        costs = np.where(chk.feasible, costs, np.inf)
        b = int(np.argmin(costs))
        parent = int(cand[b])
        in_goal = bool(self.scenario.goal.contains(means[b, -1, self._pos]))
        new = tree.add(parent, p, means[b], chk.risk[b], float(costs[b] - tree.cost[parent]), in_goal)
        st.nodes_added += 1
        self.index.add(new, self._coords(means[b, -1][None])[0])
        if in_goal:
            self.goal_nodes.add(new)
            self._offer_best(new)
        if o.rewire:
            ancestors = tree.ancestors(new)
            others = np.array([j for j in near if j not in ancestors], dtype=np.intp)
            if others.size:
                self._rewire(new, others)
        self._record_best(iteration)

    def _rewire(self, new: int, others: np.ndarray) -> None:
        tree, st = self.tree, self.stats
        d = np.full(others.size, tree.depth[new])
        starts = tree.means[new, -1][None]
        targets = tree.target[others]
        means, chk = self._steer_check(starts, targets, d)
        ecost = self.edge_costs(means, targets, d)
        new_cost = tree.cost[new] + ecost
        gain = tree.cost[others] - new_cost
        ok = chk.feasible & (gain > _COST_EPS * np.maximum(1.0, np.abs(tree.cost[others])))
        for k in np.argsort(-gain):
            if not ok[k]:
                continue
            j = int(others[k])
            # Earlier rewires in this loop may have lowered cost[j] already.
            if not new_cost[k] < tree.cost[j] - _COST_EPS * max(1.0, abs(tree.cost[j])):
                continue
            st.rewires_tried += 1
            self._try_reparent(j, new, means[k], chk.risk[k], float(ecost[k]))

    def _try_reparent(
        self, j: int, new: int, means_j: np.ndarray, risk_j: np.ndarray, ecost_j: float
    ) -> bool:
        """Re-propagate ``j``'s subtree under parent ``new``; commit if all feasible and no cost rises."""
        tree, st = self.tree, self.stats
        pos = self._pos
        goal = self.scenario.goal
        upd_ids = [np.array([j])]
        upd_means = [means_j[None]]
        upd_risk = [risk_j[None]]
        upd_ecost = [np.array([ecost_j])]
        upd_cost = [np.array([tree.cost[new] + ecost_j])]
        depth = int(tree.depth[new]) + 1
        frontier = np.array([j])
        f_term, f_cost = means_j[None, -1], upd_cost[0]
        while True:
            kids, parent_slot = [], []
            for s, q in enumerate(frontier):
                ch = tree.children[int(q)]
                kids.extend(ch)
                parent_slot.extend([s] * len(ch))
            if not kids:
                break
            kids_a = np.array(kids, dtype=np.intp)
            slot = np.array(parent_slot, dtype=np.intp)
            targets = tree.target[kids_a]
            dvec = np.full(kids_a.size, depth)
            means, chk = self._steer_check(f_term[slot], targets, dvec)
            if not chk.feasible.all():
                st.rewires_rejected_infeasible += 1
                return False
            ecost = self.edge_costs(means, targets, dvec)
            cost = f_cost[slot] + ecost
            if np.any(cost > tree.cost[kids_a] + _COST_EPS * np.maximum(1.0, np.abs(tree.cost[kids_a]))):
                st.rewires_rejected_cost += 1
                return False
            upd_ids.append(kids_a)
            upd_means.append(means)
            upd_risk.append(chk.risk)
            upd_ecost.append(ecost)
            upd_cost.append(cost)
            frontier, f_term, f_cost = kids_a, means[:, -1], cost
            depth += 1
        ids = np.concatenate(upd_ids)
        all_means = np.concatenate(upd_means)
        tree.reparent(j, new)
        tree.means[ids] = all_means
        tree.risk[ids] = np.concatenate(upd_risk)
        tree.edge_cost[ids] = np.concatenate(upd_ecost)
        tree.cost[ids] = np.concatenate(upd_cost)
        base = int(tree.depth[new]) + 1
        depth_of = base
        for level in upd_ids:
            tree.depth[level] = depth_of
            depth_of += 1
        in_goal = goal.contains(all_means[:, -1, pos])
        tree.in_goal[ids] = in_goal
        coords = self._coords(all_means[:, -1])
        best_left = False
        for i, node in enumerate(ids):
            node = int(node)
            self.index.move(node, coords[i])
            if in_goal[i]:
                self.goal_nodes.add(node)
                self._offer_best(node)
            else:
                self.goal_nodes.discard(node)
                best_left |= self._best is not None and self._best[0] == node
        if best_left:  # the best goal node was moved out of the goal region: search again
            self._best = None
            for node in self.goal_nodes:
                self._offer_best(node)
        elif self._best is not None:  # its cost may have dropped
            b = self._best[0]
            self._best = (b, float(tree.cost[b]))
        st.rewires_accepted += 1
        return True

    def _offer_best(self, node: int) -> None:
        c = float(self.tree.cost[node])
        if self._best is None or c < self._best[1] or (c == self._best[1] and node < self._best[0]):
            self._best = (node, c)

    def best_node(self) -> int | None:
        """The goal node of least cost-to-come (lowest id among equals), or None.

        Kept incrementally: costs only fall, and goal membership changes only on add/rewire.
        """
        return None if self._best is None else self._best[0]

    def _record_best(self, iteration: int) -> None:
        b = self.best_node()
        if b is None:
            return
        c = float(self.tree.cost[b])
        h = self.stats.best_cost_history
        if not h or c < h[-1][1]:
            h.append((iteration + 1, c))

    def run(self, callback: Callback | None = None) -> None:
        """Run the configured number of iterations (or until the time budget or a stop request).

        Parameters
        ----------
        callback : callable, optional
            Called as ``callback(iteration, planner)`` after every iteration; returning True stops.
        """
        o = self.options
        t0 = time.perf_counter()
        start = self.stats.iterations
        try:
            if self.root_feasible:
                for it in range(start, start + o.iterations):
                    self.step(it)
                    if callback is not None and callback(it + 1, self):
                        self.interrupted = True
                        break
                    if o.time_budget is not None and time.perf_counter() - t0 >= o.time_budget:
                        break
        except KeyboardInterrupt:
            # Only between consistent states: step() commits each change in one block.
            self.interrupted = True
        self.elapsed += time.perf_counter() - t0

    # ----------------------------------------------------------------- diagnosis
    def explain(self) -> str:
        """Why no path was found, in one or two sentences (empty when a path exists)."""
        if self.best_node() is not None:
            return ""
        names = self.env.obstacle_names
        o = self.options
        if not self.root_feasible:
            r = self.root_risk
            worst = int(np.argmax(r))
            std = np.sqrt(np.diag(self.cache.true_cov(0))[self._pos])
            return (
                f"the root belief is infeasible under mode {o.mode}: obstacle {names[worst]} has "
                f"risk bound {r[worst]:.3g} (total {r.sum():.3g}) > alpha {o.alpha:g}; the root "
                f"position std is ({std[0]:.3g}, {std[1]:.3g}) m"
                + ("; the root is the unconditioned prior (try root = 'measured')"
                   if self.scenario.root == "prior" else "")
            )
        if self.tree.n == 1:
            return self._explain_stuck_root()
        term = self.tree.means[: self.tree.n, -1][:, self._pos]
        g = self.scenario.goal
        dist = np.min(np.linalg.norm(term - g.vertices.mean(axis=0), axis=1))
        return (
            f"the tree has {self.tree.n} nodes but none ends in the goal region; the closest "
            f"terminal mean is {dist:.3g} m from the goal's centre (try more iterations or a "
            "larger goal_bias)"
        )

    def _explain_stuck_root(self, n_dir: int = 32) -> str:
        """Probe edges from the root in ``n_dir`` directions and report the best one's bottleneck."""
        o = self.options
        names = self.env.obstacle_names
        step = o.max_step if o.max_step is not None else 0.2
        th = np.linspace(0.0, 2 * np.pi, n_dir, endpoint=False)
        root = self.tree.means[0, -1]
        targets = root[self._pos] + step * np.stack([np.cos(th), np.sin(th)], axis=1)
        starts = np.broadcast_to(root, (n_dir, self.env.nz))
        _, chk = self._steer_check(starts, targets, np.zeros(n_dir, dtype=np.intp))
        kappa = float(tightening(o.mode, o.alpha))
        sig = float(self.cache.face_sigma[1 : self.T + 1].max()) if self.env.n_obstacles else 0.0
        head = (
            f"no edge from the root was feasible in {self.stats.iterations} iterations under mode "
            f"{o.mode} (allocation {o.risk_allocation}); the position std grows to {sig:.3g} m "
            f"in the first edge, a margin of {kappa * sig:.3g} m per face at alpha {o.alpha:g}"
        )
        if self.env.n_obstacles == 0:
            return head
        inside = chk.inside_workspace
        if not inside.any():
            return head + "; every probe edge leaves the workspace"
        total = chk.risk[:, 1:].sum(axis=-1)  # (n_dir, T)
        worst_step = total.max(axis=1)
        worst_step = np.where(inside, worst_step, np.inf)
        b = int(np.argmin(worst_step))
        t = int(np.argmax(total[b])) + 1
        r = chk.risk[b, t]
        big = int(np.argmax(r))
        return (
            head + f"; best of {n_dir} probe edges of {step:g} m: step {t} has risk bound "
            f"{total[b, t - 1]:.3g} summed over obstacles (largest {names[big]}: {r[big]:.3g})"
            + ("" if chk.step_ok[b].all() else f" > alpha {o.alpha:g}")
        )
