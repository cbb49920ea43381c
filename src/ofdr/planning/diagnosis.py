"""Why a run found no path, in one or two sentences a user can act on."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ofdr.risk import bounds
from ofdr.risk.bounds import tightening

if TYPE_CHECKING:
    from ofdr.planning.planner import Planner


def explain(planner: Planner) -> str:
    """The reason no node reached the goal (empty when one did)."""
    pl = planner
    if pl.best_node() is not None:
        return ""
    names = pl.model.obstacle_names
    o = pl.options
    if not pl.root_feasible:
        r = pl.root_risk
        worst = int(np.argmax(r))
        std = np.sqrt(np.diag(pl.propagator.store.true_cov(pl.propagator.root_key))[pl.pos])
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
    head = (
        f"no edge from the root was feasible in {pl.stats.iterations} iterations under mode "
        f"{o.mode} (allocation {o.risk_allocation}); the position std grows to {sig:.3g} m "
        f"in the first edge, a margin of {kappa * sig:.3g} m per face at alpha {o.alpha:g}"
    )
    if pl.model.n_obstacles == 0:
        return head
    # Probes whose target lies outside the workspace can never be sampled: not candidates.
    inside = chk.inside_workspace & pl.scenario.workspace.contains(targets)
    if not inside.any():
        return head + "; every probe edge leaves the workspace"
    total = chk.risk[:, 1:].sum(axis=-1)  # (n_dir, T)
    worst_step = total.max(axis=1)
    worst_step = np.where(inside, worst_step, np.inf)
    b = int(np.argmin(worst_step))
    t = int(np.argmax(total[b])) + 1
    r = chk.risk[b, t]
    big = int(np.argmax(r))
    limit = bounds.obstacle_limit(o.risk_allocation, o.alpha, pl.model.n_obstacles)
    return (
        head + f"; best of {n_dir} probe edges of {step:g} m: step {t} has risk bound "
        f"{total[b, t - 1]:.3g} summed over obstacles (largest {names[big]}: {r[big]:.3g})"
        + ("" if chk.step_ok[b].all() else
           f" > alpha {o.alpha:g}" if o.risk_allocation == "optimal" else f" vs limit {limit:.3g} per obstacle")
    )
