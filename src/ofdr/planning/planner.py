"""OFDR-RRT*: the paper's Algorithms 1 and 2 over a tree of beliefs.

The loop depends only on a belief propagator (:mod:`ofdr.belief.propagator`), the risk checker,
an edge cost, a sampler and a neighbour index; it does no I/O and reports progress by callback.

Rewiring semantics (DESIGN §5): a rewired node gets a new edge and depth, so its beliefs and those
of its whole subtree change. The subtree is re-propagated level by level and the rewire is
accepted only if every node of the subtree stays feasible and no node's cost-to-come rises
(so costs never increase during a run); otherwise the rewire is rejected and the tree is left as
it was.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np

from ofdr.belief.factory import propagator_for
from ofdr.belief.propagator import BeliefPropagator, EdgeBeliefs
from ofdr.compile import LOOP_PARTS, notify_first_use
from ofdr.errors import OptionError
from ofdr.options import PlannerOptions
from ofdr.planning import diagnosis
from ofdr.planning.neighbors import NeighborIndex
from ofdr.planning.objective import EdgeCost
from ofdr.planning.sampling import GoalBiasedSampler
from ofdr.planning.termination import (
    INTERRUPTING,
    CallbackCondition,
    IterationLimit,
    Termination,
    TimeLimit,
)
from ofdr.planning.tree import BeliefTree
from ofdr.problem.scenario import Scenario
from ofdr.risk.checker import EdgeCheck, RiskChecker

#: Relative tolerance of cost comparisons (a rewire must lower a cost by more than this).
COST_RTOL = 1e-12


@dataclass
class PlannerStats:
    """Counters of one run."""

    iterations: int = 0
    nearest_infeasible: int = 0
    nodes_added: int = 0
    rewires_tried: int = 0
    rewires_accepted: int = 0
    rewires_rejected_infeasible: int = 0
    rewires_rejected_cost: int = 0
    stop_reason: str = ""
    sdp_solves: int = 0
    """Union bound: exact SDPs solved (the cheap bounds and earlier certificates decided the rest)."""
    sdp_seconds: float = 0.0
    certified: int = 0
    """Union bound: beliefs decided by an earlier SDP's quadratic (no new solve)."""
    refuted: int = 0
    """Union bound: beliefs refused by an earlier SDP's worst-case law (a lower bound above α,
    :mod:`ofdr.risk.lower`; no new solve)."""
    loop: str = ""
    """The implementation that ran the iterations: ``compiled`` or ``python``."""
    edges_propagated: int = 0
    """Edges whose beliefs were computed (candidate parents, rewire candidates, subtree edges)."""
    edges_checked: int = 0
    """Edges risk-checked: all propagated ones in the Python loop, only those whose outcome can
    matter in the compiled loop (the nearest, then candidates in cost order until a feasible one;
    rewire candidates that would lower a cost; subtree edges)."""
    best_cost_history: list[tuple[int, float]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["best_cost_history"] = [[i, c] for i, c in self.best_cost_history]
        return d


Callback = Callable[[int, "Planner"], bool | None]


def default_propagator(scenario: Scenario, options: PlannerOptions) -> BeliefPropagator:
    """The scenario's belief model for these options (:func:`ofdr.belief.factory.propagator_for`)."""
    return propagator_for(scenario, estimator=options.estimator, edge_cost=options.edge_cost,
                          inflation=options.inflation)


class Planner:
    """One OFDR-RRT* planning problem: scenario, options and the growing tree.

    Parameters
    ----------
    scenario : Scenario
    options : PlannerOptions
    propagator : BeliefPropagator, optional
        The belief model (default: :class:`~ofdr.belief.linear.LinearPropagator`).
    loop : {"auto", "compiled", "python"}
        Which implementation runs the iterations: the compiled one (:mod:`ofdr.planning.compiled`,
        the same tree, faster) where it supports the problem, or this module's Python loop (the
        reference). ``compiled`` refuses a problem it does not support. ``auto`` uses the compiled
        loop for runs of :data:`~ofdr.planning.compiled.MIN_ITERATIONS` iterations or more (or
        with a time budget, or once the process has loaded it) once its code is cached; before
        that (the first use after installing) it runs the Python loop and compiles in a
        background process (``OFDR_COMPILE=foreground``: compile now, in this process).

    Attributes
    ----------
    loop : str
        The implementation in use, ``"compiled"`` or ``"python"``.
    """

    def __init__(self, scenario: Scenario, options: PlannerOptions,
                 propagator: BeliefPropagator | None = None, loop: str = "auto") -> None:
        self.scenario, self.options = scenario, options
        prop = propagator if propagator is not None else default_propagator(scenario, options)
        self.propagator = prop
        self.model = model = prop.model
        self.T = prop.horizon
        self.checker = RiskChecker(
            model, prop.store, scenario.workspace, options.mode, options.alpha,
            options.risk_allocation, options.resolved_risk_bound, options.kernel,
            walls=options.walls, between_steps=options.between_steps, culling=options.culling,
        )
        self.edge_cost = EdgeCost(options.edge_cost, prop, scenario.controller,
                                  compiled=self.checker.kernel == "numba")
        self.rng = np.random.default_rng(options.seed)
        self.sample = GoalBiasedSampler(scenario, model, options.goal_bias, self.rng)
        self.pos = list(model.position_index)
        self._nr = model.n_robot
        # Metric coordinates: ||x L|| = sqrt(xᵀ P0 x) for the LQR cost-to-go metric.
        if options.metric == "lqr":
            w, U = np.linalg.eigh(prop.metric)
            self._metric: np.ndarray | None = U * np.sqrt(np.maximum(w, 0.0))
            self.index = NeighborIndex(self._nr)
        else:
            self._metric = None
            self.index = NeighborIndex(2)
        self.tree = BeliefTree(self.T, model.nz)
        m0, k0 = prop.root_mean, prop.root_key
        root_risk, self.root_feasible, root_value, root_method = self.checker.root_check(m0, k0)
        self.root_risk = root_risk
        self.tree.add(
            -1, m0[self.pos], np.repeat(m0[None], self.T + 1, axis=0), np.full(self.T + 1, k0),
            np.full(self.T + 1, root_value), np.full(self.T + 1, root_method, np.int8),
            0.0, bool(scenario.goal.contains(m0[self.pos])),
        )
        self.index.add(0, self._coords(m0[None])[0])
        self._best: tuple[int, float] | None = (0, 0.0) if self.tree.in_goal[0] else None
        self.stats = PlannerStats()
        self.elapsed = 0.0
        self.interrupted = False
        self._compiled: Any = None
        if loop not in ("auto", "compiled", "python"):
            raise OptionError(f"loop: must be 'auto', 'compiled' or 'python', got {loop!r}")
        if loop != "python":
            from ofdr.planning import compiled  # lazy: numba and scipy; loop='python' never loads them

            why = compiled.supports(self)
            if why is not None and loop == "compiled":
                raise OptionError(f"loop: the compiled loop does not support this problem: {why}")
            # Loading the compiled code into a process costs ~0.1 s, ~500 Python iterations: short
            # runs in a fresh process take the Python loop (the same tree either way).
            kind = compiled.kind_of(prop) if why is None else ""
            worth = (compiled.is_loaded(kind) or options.time_budget is not None
                     or options.iterations >= compiled.MIN_ITERATIONS)
            if why is None and (loop == "compiled" or compiled.is_loaded(kind)
                                or (worth and (compiled.compile_mode() == "foreground"
                                               or compiled.is_compiled(kind)))):
                if not (compiled.is_loaded(kind) or compiled.is_compiled(kind)):
                    notify_first_use(LOOP_PARTS[kind], stacklevel=3)
                self._compiled = compiled.CompiledLoop(self)
            elif why is None and worth:  # first use: the same tree from the Python loop, compiled meanwhile
                if compiled.start_background_compile(kind) or compiled.is_compiling(kind):
                    notify_first_use(LOOP_PARTS[kind], background=True, stacklevel=3)
        self.loop = "python" if self._compiled is None else "compiled"

    @property
    def goal_nodes(self) -> set[int]:
        """Ids of the nodes whose terminal mean is in the goal region."""
        t = self.tree
        return set(np.flatnonzero(t.in_goal[: t.n]).tolist())

    # ----------------------------------------------------------------- helpers
    def _coords(self, means: np.ndarray) -> np.ndarray:
        """Metric coordinates of Z-means, shape (N, nz) -> (N, dim)."""
        if self._metric is None:
            return means[:, self.pos]
        return cast(np.ndarray, means[:, : self._nr] @ self._metric)

    def _query_point(self, p: np.ndarray) -> np.ndarray:
        if self._metric is None:
            return p
        x = np.zeros(self._nr)
        x[self.pos] = p
        return cast(np.ndarray, x @ self._metric)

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

    def steer_and_check(
        self, start_means: np.ndarray, start_keys: np.ndarray, targets: np.ndarray
    ) -> tuple[EdgeBeliefs, EdgeCheck]:
        """Propagate a batch of edges and check them (Algorithm 2's steer + risk test)."""
        edges = self.propagator.propagate(start_means, start_keys, targets)
        n = edges.means.shape[0]
        self.stats.edges_propagated += n
        self.stats.edges_checked += n
        return edges, self.checker.check(edges)

    def _cost_rises(self, new: np.ndarray, old: np.ndarray) -> np.ndarray:
        return cast(np.ndarray, new > old + COST_RTOL * np.maximum(1.0, np.abs(old)))

    # ----------------------------------------------------------------- the loop
    def step(self, iteration: int) -> None:
        """One iteration of Algorithm 1: sample, extend from the best feasible parent, rewire.

        ``iteration`` numbers the best-cost history (the compiled loop numbers it itself, from the
        iterations done so far, as :meth:`run` does).
        """
        if self._compiled is not None:
            if self._compiled.run_chunk(1)[1]:
                raise KeyboardInterrupt  # a stop request during an SDP: end the run as Ctrl-C does
            return
        with self._kept_rows():
            self._step(iteration)

    @contextmanager
    def _kept_rows(self) -> Iterator[None]:
        """Around work that propagates edges: with per-edge covariances (a nonlinear robot) the
        store rows of edges the tree did not keep are dropped afterwards."""
        compact = getattr(self.propagator, "compact", None)
        if compact is None:
            yield
            return
        mark = self.propagator.store.size
        try:
            yield
        finally:
            tree = self.tree
            keys = tree.keys[: tree.n]
            rows = np.flatnonzero(keys[:, -1] >= mark)  # an edge's keys grow along it
            if rows.size:
                keys[rows] = compact(mark, keys[rows])
            else:
                compact(mark, keys[:0])
            self.checker.forget(mark)

    def replay(self, parent: np.ndarray, target: np.ndarray) -> int:
        """Grow this planner's tree as another tree's edges, each propagated and risk-checked
        again under this planner's beliefs (e.g. a plan's tree re-checked with wider covariances).

        Parents come before children (breadth first from the root); an edge that fails its check
        is dropped with everything below it. No sampling and no rewiring: the result is the other
        tree's feasible part, with its costs and the best goal node recomputed.

        Parameters
        ----------
        parent : numpy.ndarray, shape (n,)
            The other tree's parent ids (``-1`` at its root, node 0).
        target : numpy.ndarray, shape (n, 2)
            Its nodes' targets (the sampled points their edges steer to).

        Returns
        -------
        int
            Nodes added (the root not counted).
        """
        if self._compiled is not None:
            raise OptionError("replay: needs a planner with loop='python'")
        t0 = time.perf_counter()
        tree, st = self.tree, self.stats
        children: dict[int, list[int]] = {}
        for j, p in enumerate(np.asarray(parent, dtype=np.intp).tolist()):
            if j:
                children.setdefault(int(p), []).append(j)
        # (node of the other tree, its parent here); an infeasible root keeps nothing
        order = deque((c, 0) for c in children.get(0, [])) if self.root_feasible else deque()
        added = 0
        while order:
            j, here = order.popleft()
            goal = np.asarray(target[j], dtype=float)[None]
            with self._kept_rows():
                edges, chk = self.steer_and_check(tree.means[here, -1][None], tree.keys[here, -1:], goal)
                if not (chk.feasible[0] if chk.undecided is None else self.checker.resolve(edges, chk, 0)):
                    continue
                ecost = float(self.edge_cost(edges, goal)[0])
                in_goal = bool(self.scenario.goal.contains(edges.means[0, -1, self.pos]))
                srisk, smeth = self.checker.step_record(chk, 0)
                new = tree.add(here, goal[0], edges.means[0], edges.keys[0], srisk, smeth, ecost, in_goal)
            st.nodes_added += 1
            added += 1
            self.index.add(new, self._coords(edges.means[0, -1][None])[0])
            if in_goal:
                self._offer_best(new)
            order.extend((c, new) for c in children.get(j, []))
        self._record_best(0)
        self.elapsed += time.perf_counter() - t0
        return added

    def _step(self, iteration: int) -> None:
        tree, st, o = self.tree, self.stats, self.options
        st.iterations += 1
        p = self.sample()
        nearest = self.index.nearest(self._query_point(p))
        if o.max_step is not None:
            q = tree.means[nearest, -1, self.pos]
            dist = float(np.hypot(*(p - q)))
            if dist > o.max_step:
                p = q + (p - q) * (o.max_step / dist)
        near = self._near(self._query_point(p))
        cand = np.union1d(near, [nearest])
        edges, chk = self.steer_and_check(tree.means[cand, -1], tree.keys[cand, -1], p)
        k_nearest = int(np.searchsorted(cand, nearest))
        if not (chk.feasible[k_nearest] if chk.undecided is None
                else self.checker.resolve(edges, chk, k_nearest)):
            st.nearest_infeasible += 1
            return
        costs = tree.cost[cand] + self.edge_cost(edges, p)
        if chk.undecided is None:
            b = int(np.argmin(np.where(chk.feasible, costs, np.inf)))
        else:
            b = self._best_parent(edges, chk, costs)
        parent = int(cand[b])
        in_goal = bool(self.scenario.goal.contains(edges.means[b, -1, self.pos]))
        srisk, smeth = self.checker.step_record(chk, b)
        new = tree.add(parent, p, edges.means[b], edges.keys[b], srisk, smeth,
                       float(costs[b] - tree.cost[parent]), in_goal)
        st.nodes_added += 1
        self.index.add(new, self._coords(edges.means[b, -1][None])[0])
        if in_goal:
            self._offer_best(new)
        if o.rewire:
            ancestors = tree.ancestors(new)
            others = np.array([j for j in near if j not in ancestors], dtype=np.intp)
            if others.size:
                self._rewire(new, others)
        self._record_best(iteration)

    def _best_parent(self, edges: EdgeBeliefs, chk: EdgeCheck, costs: np.ndarray) -> int:
        """The candidate of least cost among the feasible ones (exact decisions taken lazily, in
        cost order, so that the SDP runs only for candidates that could win)."""
        assert chk.undecided is not None
        open_costs = np.where(chk.feasible | chk.undecided, costs, np.inf)
        for b in np.argsort(open_costs, kind="stable"):
            if self.checker.resolve(edges, chk, int(b)):
                return int(b)
        raise AssertionError("the nearest candidate was feasible")

    def _rewire(self, new: int, others: np.ndarray) -> None:
        """Algorithm 1's rewiring: offer ``new`` as parent to each of ``others``, best gain first."""
        tree, st = self.tree, self.stats
        edges, chk = self.steer_and_check(tree.means[new, -1][None], tree.keys[new, -1:],
                                          tree.target[others])
        ecost = self.edge_cost(edges, tree.target[others])
        new_cost = tree.cost[new] + ecost
        gain = tree.cost[others] - new_cost
        open_ = chk.feasible if chk.undecided is None else chk.feasible | chk.undecided
        ok = open_ & (gain > COST_RTOL * np.maximum(1.0, np.abs(tree.cost[others])))
        # Stable: equal gains (common for nonlinear robots) in candidate order, as the compiled loop.
        for k in np.argsort(-gain, kind="stable"):
            if not ok[k]:
                continue
            j = int(others[k])
            # Earlier rewires in this loop may have lowered cost[j] already.
            if not new_cost[k] < tree.cost[j] - COST_RTOL * max(1.0, abs(tree.cost[j])):
                continue
            if chk.undecided is not None and not self.checker.resolve(edges, chk, int(k)):
                continue
            st.rewires_tried += 1
            srisk, smeth = self.checker.step_record(chk, int(k))
            self._try_reparent(j, new, edges.means[k], edges.keys[k], (srisk, smeth), float(ecost[k]))

    def _try_reparent(self, j: int, new: int, means_j: np.ndarray, keys_j: np.ndarray,
                      risk_j: tuple[np.ndarray, np.ndarray], ecost_j: float) -> bool:
        """Re-propagate ``j``'s subtree under parent ``new``; commit if all feasible and no cost rises.

        Nothing in the tree changes unless the whole subtree passes.
        """
        tree, st = self.tree, self.stats
        levels = [np.array([j])]
        upd_means, upd_keys = [means_j[None]], [keys_j[None]]
        s0, m0 = risk_j
        upd_srisk, upd_smeth = [s0[None]], [m0[None]]
        upd_ecost = [np.array([ecost_j])]
        upd_cost = [np.array([tree.cost[new] + ecost_j])]
        frontier = levels[0]
        f_means, f_keys, f_cost = means_j[None, -1], keys_j[None, -1], upd_cost[0]
        while True:
            kids, slot = [], []
            for s, q in enumerate(frontier):
                ch = tree.children(int(q))
                kids.extend(ch)
                slot.extend([s] * len(ch))
            if not kids:
                break
            kids_a = np.array(kids, dtype=np.intp)
            slot_a = np.array(slot, dtype=np.intp)
            targets = tree.target[kids_a]
            edges, chk = self.steer_and_check(f_means[slot_a], f_keys[slot_a], targets)
            if not (chk.feasible.all() if chk.undecided is None else self.checker.resolve_all(edges, chk)):
                st.rewires_rejected_infeasible += 1
                return False
            ecost = self.edge_cost(edges, targets)
            cost = f_cost[slot_a] + ecost
            if np.any(self._cost_rises(cost, tree.cost[kids_a])):
                st.rewires_rejected_cost += 1
                return False
            levels.append(kids_a)
            upd_means.append(edges.means)
            upd_keys.append(edges.keys)
            for row in range(kids_a.shape[0]):
                srisk, smeth = self.checker.step_record(chk, row)
                upd_srisk.append(srisk[None])
                upd_smeth.append(smeth[None])
            upd_ecost.append(ecost)
            upd_cost.append(cost)
            frontier, f_means, f_keys, f_cost = kids_a, edges.means[:, -1], edges.keys[:, -1], cost
        self._commit_subtree(j, new, levels, np.concatenate(upd_means), np.concatenate(upd_keys),
                             (np.concatenate(upd_srisk), np.concatenate(upd_smeth)),
                             np.concatenate(upd_ecost), np.concatenate(upd_cost))
        st.rewires_accepted += 1
        return True

    def _commit_subtree(self, j: int, new: int, levels: list[np.ndarray], means: np.ndarray,
                        keys: np.ndarray, risk: tuple[np.ndarray, np.ndarray],
                        ecost: np.ndarray,
                        cost: np.ndarray) -> None:
        """Write a re-propagated subtree (rooted at ``j``, now a child of ``new``) into the tree."""
        tree = self.tree
        ids = np.concatenate(levels)
        tree.reparent(j, new)
        tree.means[ids] = means
        tree.keys[ids] = keys
        tree.step_risk[ids], tree.step_method[ids] = risk
        tree.edge_cost[ids] = ecost
        tree.cost[ids] = cost
        depth = int(tree.depth[new]) + 1
        for level in levels:
            tree.depth[level] = depth
            depth += 1
        tree.max_depth = max(tree.max_depth, depth - 1)
        in_goal = self.scenario.goal.contains(means[:, -1, self.pos])
        tree.in_goal[ids] = in_goal
        coords = self._coords(means[:, -1])
        best_left = False
        for i, node in enumerate(ids):
            node = int(node)
            self.index.move(node, coords[i])
            if in_goal[i]:
                self._offer_best(node)
            else:
                best_left |= self._best is not None and self._best[0] == node
        if best_left:  # the best goal node was moved out of the goal region: search again
            self._best = None
            for node in np.flatnonzero(tree.in_goal[: tree.n]):
                self._offer_best(int(node))
        elif self._best is not None:  # its cost may have dropped
            b = self._best[0]
            self._best = (b, float(tree.cost[b]))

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

    def termination(self, callback: Callback | None = None) -> Termination:
        """The options' stopping rule: iterations, then the time budget, then the callback."""
        o = self.options
        cond: Termination = IterationLimit(o.iterations)
        if o.time_budget is not None:
            cond = cond | TimeLimit(o.time_budget)
        if callback is not None:
            cond = CallbackCondition(callback) | cond
        return cond

    def run(self, callback: Callback | None = None, termination: Termination | None = None,
            progress: Callback | None = None) -> None:
        """Iterate until the termination condition says stop (or Ctrl-C).

        Parameters
        ----------
        callback : callable, optional
            Called as ``callback(iteration, planner)`` after every iteration; returning True stops
            (an interruption, reason ``"callback"``). It makes the compiled loop return to Python
            after every iteration: for a progress bar use ``progress``.
        termination : Termination, optional
            Replaces the options' rule (iterations, time budget) and ``callback``.
        progress : callable, optional
            Called as ``progress(iterations_done, planner)`` every few tens of milliseconds (after
            every iteration in the Python loop); returning True stops (reason ``"stop-request"``).
        """
        cond = termination if termination is not None else self.termination(callback)
        t0 = time.perf_counter()
        cond.start()
        reason = "root-infeasible"
        try:
            if self.root_feasible and self._compiled is not None and termination is None and callback is None:
                o = self.options
                reason = self._compiled.run(o.iterations, o.time_budget, t0, progress)
            elif self.root_feasible:
                it = self.stats.iterations
                while True:
                    self.step(it)
                    it += 1
                    r = cond.reason(it, self)
                    if r is None and progress is not None and progress(it, self):
                        r = "stop-request"
                    if r is not None:
                        reason = r
                        break
        except KeyboardInterrupt:
            # Only between consistent states: step() commits each change in one block.
            reason = "stop-request"
        self.interrupted = reason in INTERRUPTING
        st = self.stats
        st.stop_reason = reason
        st.loop = self.loop
        st.sdp_solves, st.sdp_seconds = self.checker.sdp_solves, self.checker.sdp_seconds
        st.certified = getattr(self.checker, "certified", 0)
        st.refuted = getattr(self.checker, "refuted", 0)
        self.elapsed += time.perf_counter() - t0

    def explain(self) -> str:
        """Why no path was found, in one or two sentences (empty when a path exists)."""
        return diagnosis.explain(self)
