"""Why a run found no path, in one or two sentences a user can act on."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ofdr.risk import bounds
from ofdr.risk.bounds import tightening
from ofdr.risk.union import cheap_union_bound

if TYPE_CHECKING:
    from ofdr.belief.propagator import EdgeBeliefs
    from ofdr.planning.planner import Planner
    from ofdr.risk.checker import EdgeCheck


def explain(planner: Planner) -> str:
    """The reason no node reached the goal (empty when one did)."""
    pl = planner
    if pl.best_node() is not None:
        return ""
    names = pl.model.obstacle_names
    o = pl.options
    if not pl.root_feasible:
        r = pl.root_risk
        std = np.sqrt(np.diag(pl.propagator.store.true_cov(pl.propagator.root_key))[pl.pos])
        if pl.checker.bound == "union":
            name, rmax = _union_largest(pl, pl.tree.means[0, 0], int(pl.tree.keys[0, 0]))
            return (
                f"the root belief is infeasible under mode {o.mode}: the worst-case probability of "
                f"the union is {pl.tree.step_risk[0, 0]:.3g} > alpha {o.alpha:g} (largest single: "
                f"{name} {rmax:.3g}"
                + ("; the walls count as obstacles (walls = 'risk')" if o.walls == "risk" else "")
                + f"); the root position std is ({std[0]:.3g}, {std[1]:.3g}) m"
            )
        worst = int(np.argmax(r))  # (the face bound: an infeasible root has an obstacle)
        if o.risk_allocation == "optimal":
            against = f"(total {r.sum():.3g}) > alpha {o.alpha:g}"
        else:
            limit = bounds.obstacle_limit(o.risk_allocation, o.alpha, len(r))
            against = f"> its limit {limit:.3g} under allocation {o.risk_allocation}"
        return (
            f"the root belief is infeasible under mode {o.mode}: obstacle {names[worst]} has "
            f"risk bound {r[worst]:.3g} {against}; the root "
            f"position std is ({std[0]:.3g}, {std[1]:.3g}) m"
            + ("; the root is the unconditioned prior (try root = 'measured')"
               if pl.scenario.root == "prior" else "")
        )
    if pl.tree.n == 1:
        return explain_stuck_root(pl)
    term = pl.tree.means[: pl.tree.n, -1][:, pl.pos]
    g = pl.scenario.goal
    dist = np.min(np.linalg.norm(term - g.vertices.mean(axis=0), axis=1))
    return (
        f"the tree has {pl.tree.n} nodes but none ends in the goal region; the closest "
        f"terminal mean is {dist:.3g} m from the goal's centre (try more iterations or a "
        "larger goal_bias)"
    )


def explain_stuck_root(planner: Planner, n_dir: int = 32) -> str:
    """Probe edges from the root in ``n_dir`` directions and report the best one's bottleneck."""
    pl = planner
    o = pl.options
    names = pl.model.obstacle_names
    step = o.max_step if o.max_step is not None else 0.2
    th = np.linspace(0.0, 2 * np.pi, n_dir, endpoint=False)
    root = pl.tree.means[0, -1]
    targets = root[pl.pos] + step * np.stack([np.cos(th), np.sin(th)], axis=1)
    starts = np.broadcast_to(root, (n_dir, pl.model.nz))
    edges, chk = pl.steer_and_check(starts, np.full(n_dir, pl.propagator.root_key), targets)
    kappa = float(tightening(o.mode, o.alpha))
    if pl.model.n_obstacles:
        pl.checker.faces.sync()
        sig = float(pl.checker.faces.sigma[edges.keys[0, 1:]].max())
    else:
        sig = 0.0
    rule = "union bound" if pl.checker.bound == "union" else f"allocation {o.risk_allocation}"
    head = (
        f"no edge from the root was feasible in {pl.stats.iterations} iterations under mode "
        f"{o.mode} ({rule}); the position std grows to {sig:.3g} m in the first edge"
        + ("" if pl.checker.bound == "union" else
           f", a margin of {kappa * sig:.3g} m per face at alpha {o.alpha:g}")
    )
    if pl.model.n_obstacles == 0:
        return head
    # Probes whose target lies outside the workspace can never be sampled: not candidates.
    inside = chk.inside_workspace & pl.scenario.workspace.contains(targets)
    if not inside.any():
        return head + "; every probe edge leaves the workspace"
    if pl.checker.bound == "union":
        return head + _union_bottleneck(pl, edges, chk, inside, n_dir, step)
    total = chk.risk[:, 1:].sum(axis=-1)  # (n_dir, T)
    worst_step = total.max(axis=1)
    worst_step = np.where(inside, worst_step, np.inf)
    b = int(np.argmin(worst_step))
    t = int(np.argmax(total[b])) + 1
    r = chk.risk[b, t]
    big = int(np.argmax(r))
    limit = bounds.obstacle_limit(o.risk_allocation, o.alpha, pl.model.n_obstacles)
    if chk.step_ok[b].all():
        return (
            head + f"; best of {n_dir} probe edges of {step:g} m: every step is within its allocation "
            f"(largest summed bound {total[b].max():.3g}; largest obstacle {names[big]}), but the "
            "segments between steps enter obstacles inflated by their allocated margins (the "
            "segment test); the union bound (risk_bound 'union') has no such inflation"
        )
    return (
        head + f"; best of {n_dir} probe edges of {step:g} m: step {t} has risk bound "
        f"{total[b, t - 1]:.3g} summed over obstacles (largest {names[big]}: {r[big]:.3g})"
        + ("" if chk.step_ok[b].all() else
           f" > alpha {o.alpha:g}" if o.risk_allocation == "optimal"
           else f" vs limit {limit:.3g} per obstacle")
    )


def _union_bottleneck(pl: Planner, edges: EdgeBeliefs, chk: EdgeCheck, inside: np.ndarray, n_dir: int,
                      step: float) -> str:
    """The best probe edge under the union bound: its worst step, the union value there and the
    obstacle (or wall) with the largest single bound."""
    assert chk.step_risk is not None
    for i in np.flatnonzero(inside):
        pl.checker.resolve(edges, chk, int(i))
    worst = np.where(inside, chk.step_risk[:, 1:].max(axis=1), np.inf)
    b = int(np.argmin(worst))
    t = int(np.argmax(chk.step_risk[b, 1:])) + 1
    name, rmax = _union_largest(pl, edges.means[b, t], int(edges.keys[b, t]))
    o = pl.options
    return (
        f"; best of {n_dir} probe edges of {step:g} m: step {t} has union risk {chk.step_risk[b, t]:.3g} "
        f"(largest single: {name} {rmax:.3g}) > alpha {o.alpha:g}"
        + ("; the walls count as obstacles (walls = 'risk')" if o.walls == "risk" else "")
        + ("" if pl.scenario.root == "stationary" else "; a robot that waited at the start has a smaller "
           "covariance (root = 'stationary')")
    )


def _union_largest(pl: Planner, mean: np.ndarray, key: int) -> tuple[str, float]:
    """The obstacle or wall with the largest single bound at one belief, and that bound."""
    obs = pl.checker._union_sdp_obstacles
    cb = cheap_union_bound(mean, pl.propagator.store.true_cov(key), obs)
    big = int(np.argmax(cb.r))
    return pl.checker.union_names[big], float(cb.r[big])
