"""Figures: the belief tree with 1-σ ellipses, obstacles, start, goal and the best path.

Imported only when a figure is drawn (matplotlib is slow to import).
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import EllipseCollection, LineCollection  # noqa: E402
from matplotlib.patches import Polygon as MplPolygon  # noqa: E402

from ofdr.montecarlo.validate import ValidationReport  # noqa: E402
from ofdr.results.files import atomic_write_bytes  # noqa: E402
from ofdr.results.result import PlanResult  # noqa: E402


def ellipse_params(cov: np.ndarray, n_sigma: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Full axis lengths and angle of n-σ ellipses of 2x2 covariances.

    Parameters
    ----------
    cov : numpy.ndarray, shape (N, 2, 2)

    Returns
    -------
    width, height : numpy.ndarray, shape (N,)
        ``2 n_sigma sqrt(λ)`` along the major and minor eigenvectors.
    angle : numpy.ndarray, shape (N,)
        Angle of the major axis in degrees.
    """
    w, v = np.linalg.eigh(cov)
    w = np.maximum(w, 0.0)
    major = v[:, :, 1]
    angle = np.degrees(np.arctan2(major[:, 1], major[:, 0]))
    return 2 * n_sigma * np.sqrt(w[:, 1]), 2 * n_sigma * np.sqrt(w[:, 0]), angle


def _draw_estimated(ax: plt.Axes, result: PlanResult, times: Sequence[float] | None) -> None:
    """Estimated obstacles: mean position and 1-σ ellipse of ``c`` at chosen times, mean paths."""
    sc, env = result.scenario, result.model
    est = [i for i, zi in enumerate(env.obstacle_z_index) if zi is not None]
    if not est:
        return
    dt = sc.robot.dt
    # Obstacle covariances over time come from the path's beliefs; without a path only the
    # root's is known (the mean motion is drawn all the same).
    path_cov = result.path.cov if result.path is not None else result.root_cov[None]
    horizon = result.path.steps if result.path is not None else 10 * result.horizon
    if times is None:
        moving = any(sc.obstacles[i].motion == "constant-velocity" for i in est)
        times = np.arange(0.0, horizon * dt + 1e-9, 1.0) if moving else [0.0]
    steps = sorted({min(int(round(t / dt)), horizon) for t in times})
    means = env.obstacle_means(horizon)
    cmap = plt.get_cmap("viridis")
    for i in est:
        zi = list(env.obstacle_z_index[i])
        ob = sc.obstacles[i]
        if ob.motion == "constant-velocity":
            ax.plot(means[:, i, 0], means[:, i, 1], ":", color="0.3", lw=1.0)
        for k, t in enumerate(steps):
            c = means[t, i]
            shade = cmap(k / max(len(steps) - 1, 1)) if len(steps) > 1 else "0.35"
            ax.add_patch(MplPolygon(ob.shape.vertices + c, closed=True, fc=shade, ec="k", lw=0.6,
                                    alpha=0.55 if len(steps) > 1 else 0.8))
            if t < path_cov.shape[0]:
                cov = path_cov[t][np.ix_(zi, zi)]
                w, h, a = ellipse_params(cov[None])
                ax.add_collection(EllipseCollection(
                    w, h, a, units="xy", offsets=c[None], offset_transform=ax.transData,
                    facecolors="none", edgecolors="k", linewidths=0.8,
                ))
            if len(steps) > 1:
                ax.annotate(f"{t * dt:.0f}s", c, fontsize=6, ha="center", va="center")
    if result.path is not None and len(steps) > 1:
        # The robot's mean at the same times, in the same colours: who passes where when.
        pos = list(env.position_index)
        for k, t in enumerate(steps):
            p = result.path.mean[min(t, result.path.steps), pos]
            ax.plot(p[0], p[1], "o", ms=7, mec="k", mew=0.6,
                    color=cmap(k / max(len(steps) - 1, 1)), zorder=5)
            ax.annotate(f"{t * dt:.0f}s", p, xytext=(5, -3), textcoords="offset points", fontsize=6)


def draw_plan(ax: plt.Axes, result: PlanResult, title: str | None = None,
              ellipses: bool = True, times: Sequence[float] | None = None) -> None:
    """Draw a result's tree, ellipses at node ends, obstacles, start, goal and best path.

    Estimated obstacles are drawn at their mean position with the 1-σ ellipse of their position
    at ``times`` (seconds; default every second along the best path for moving obstacles, the
    start for static ones).
    """
    sc, t = result.scenario, result.tree
    n = t.n_nodes
    pos = list(result.model.position_index)
    ws = sc.workspace
    ax.add_patch(MplPolygon(ws.vertices, closed=True, fill=False, ec="k", lw=1.2))
    for ob in sc.obstacles:
        if ob.kind == "known":
            ax.add_patch(MplPolygon(ob.shape.vertices, closed=True, fc="0.35", ec="k", lw=0.8))
    _draw_estimated(ax, result, times)
    ax.add_patch(MplPolygon(sc.goal.vertices, closed=True, fc="tab:green", alpha=0.35, ec="g"))
    if n > 1:
        seg = t.means[1:n][:, :, pos]
        ax.add_collection(LineCollection(list(seg), colors="tab:blue", lw=0.5, alpha=0.7))
        if ellipses:
            cov = t.terminal_cov[1:n][:, pos][:, :, pos]
            wdt, hgt, ang = ellipse_params(cov)
            ax.add_collection(EllipseCollection(
                wdt, hgt, ang, units="xy", offsets=t.means[1:n, -1][:, pos],
                offset_transform=ax.transData, facecolors="none", edgecolors="tab:red",
                linewidths=0.4, alpha=0.6,
            ))
    if result.path is not None:
        p = result.path.mean[:, pos]
        ax.plot(p[:, 0], p[:, 1], color="tab:orange", lw=2.2, label="best path")
    s = sc.start_position
    ax.plot(s[0], s[1], "o", color="k", ms=6, label="start")
    xmin, xmax, ymin, ymax = ws.bounds
    pad = 0.05 * max(xmax - xmin, ymax - ymin)
    ax.set_xlim(xmin - pad, xmax + pad)
    ax.set_ylim(ymin - pad, ymax + pad)
    ax.set_aspect("equal")
    o = result.options
    cost = f"{result.path.cost:.2f}" if result.path is not None else "no path"
    ax.set_title(title or f"{o.mode} ({o.risk_allocation}), alpha={o.alpha:g}: {n} nodes, cost {cost}",
                 fontsize=9)
    ax.tick_params(labelsize=7)


def _save(fig: plt.Figure, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=130, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(Path(path), buf.getvalue())


def save_plan_figure(result: PlanResult, path: Path) -> None:
    """Write the plan figure of one result as PNG."""
    fig, ax = plt.subplots(figsize=(6, 5.6))
    draw_plan(ax, result)
    _save(fig, path)


def save_compare_figure(results: Sequence[tuple[str, PlanResult]], path: Path) -> None:
    """Write the side-by-side figure of several results (one panel each)."""
    k = len(results)
    fig, axes = plt.subplots(1, k, figsize=(4.6 * k, 4.6), squeeze=False)
    for ax, (label, res) in zip(axes[0], results, strict=True):
        cost = f"{res.path.cost:.2f} m" if res.path is not None else "no path"
        draw_plan(ax, res, title=f"{label}: {res.n_nodes} nodes, cost {cost}")
    _save(fig, path)


def save_validate_figure(report: ValidationReport, path: Path) -> None:
    """Plan with rollouts over it (colliding ones in red) and per-step violation per family."""
    plan = report.plan
    fig, (ax, bx) = plt.subplots(2, 1, figsize=(7.5, 9.5), gridspec_kw={"height_ratios": [1.25, 1]})
    ws = plan.doc.get("scenario", {}).get("workspace", {}).get("vertices")
    if ws is not None:
        ax.add_patch(MplPolygon(np.array(ws), closed=True, fill=False, ec="k", lw=1.2))
    for ob in plan.doc.get("scenario", {}).get("obstacles", []):
        ax.add_patch(MplPolygon(np.array(ob["vertices"]), closed=True, fc="0.35", ec="k", lw=0.8))
    goal = plan.doc.get("scenario", {}).get("goal", {}).get("vertices")
    if goal is not None:
        ax.add_patch(MplPolygon(np.array(goal), closed=True, fc="tab:green", alpha=0.35, ec="g"))
    first = next(iter(report.families.values()))
    if first.rollouts_xy is not None and first.rollouts_xy.shape[0]:
        xy, hit = first.rollouts_xy, first.rollouts_hit
        ok = [r for r, h in zip(xy, hit, strict=True) if not h]
        bad = [r for r, h in zip(xy, hit, strict=True) if h]
        ax.add_collection(LineCollection(ok, colors="tab:blue", lw=0.3, alpha=0.35))
        if bad:
            ax.add_collection(LineCollection(bad, colors="tab:red", lw=0.6, alpha=0.9))
    pos = list(plan.position_index)
    m = plan.mean[:, pos]
    ax.plot(m[:, 0], m[:, 1], color="tab:orange", lw=2.0, label="planned mean")
    ax.autoscale_view()
    ax.set_aspect("equal")
    ax.set_title(f"{plan.mode} ({plan.risk_allocation}), alpha={plan.alpha:g}: "
                 f"{first.rollouts_xy.shape[0] if first.rollouts_xy is not None else 0} "
                 f"{first.family} rollouts (red: touch an obstacle)", fontsize=9)
    steps = np.arange(plan.steps + 1)
    alloc = next(iter(report.families.values())).allocated.sum(axis=1)
    bx.plot(steps, alloc, "k--", lw=1.2, label="allocated (sum over obstacles)")
    bx.axhline(plan.alpha, color="k", lw=0.8, ls=":", label=f"alpha = {plan.alpha:g}")
    for name, fr in report.families.items():
        line, = bx.plot(steps, fr.step_total, lw=1.2, label=name)
        bx.fill_between(steps, fr.step_total_ci[0], fr.step_total_ci[1], color=line.get_color(),
                        alpha=0.2)
    bx.set_xlabel("step")
    bx.set_ylabel("P(inside an obstacle)")
    bx.set_yscale("symlog", linthresh=1e-3)
    bx.set_ylim(0, 1)
    bx.legend(fontsize=7, ncol=2)
    bx.set_title(f"{report.samples} rollouts per family, 95 % Wilson intervals", fontsize=9)
    _save(fig, path)
