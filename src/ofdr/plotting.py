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

from .outputs import atomic_write_bytes  # noqa: E402
from .result import PlanResult  # noqa: E402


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


def draw_plan(ax: plt.Axes, result: PlanResult, title: str | None = None,
              ellipses: bool = True) -> None:
    """Draw a result's tree, ellipses at node ends, obstacles, start, goal and best path."""
    sc, pl = result.scenario, result.planner
    t = pl.tree
    n = t.n
    pos = list(pl.env.position_index)
    ws = sc.workspace
    ax.add_patch(MplPolygon(ws.vertices, closed=True, fill=False, ec="k", lw=1.2))
    for ob in sc.obstacles:
        ax.add_patch(MplPolygon(ob.shape.vertices, closed=True, fc="0.35", ec="k", lw=0.8))
    ax.add_patch(MplPolygon(sc.goal.vertices, closed=True, fc="tab:green", alpha=0.35, ec="g"))
    if n > 1:
        seg = t.means[1:n][:, :, pos]
        ax.add_collection(LineCollection(list(seg), colors="tab:blue", lw=0.5, alpha=0.7))
        if ellipses:
            depth = t.depth[1:n]
            taus = depth * pl.T
            pl.cache.ensure(int(taus.max()))
            cov = pl.cache.true_cov(taus)[:, pos][:, :, pos]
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
