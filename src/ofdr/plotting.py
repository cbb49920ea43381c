"""Figures: the belief tree with 1-σ ellipses, obstacles, start, goal and the best path; the
Monte Carlo check of a plan.

Figures are built on :class:`matplotlib.figure.Figure` and rendered by the backend of the output
format (Agg for PNG), never through ``pyplot``: importing or using this module leaves the user's
matplotlib backend and pyplot state alone. Imported only when a figure is drawn (matplotlib is
slow to import).

Artists that tests and users may want to find carry a ``gid``: ``"workspace"``, ``"goal"``,
``"obstacle:NAME"`` (polygons), ``"label:NAME"`` (obstacle names), ``"path"``, ``"start"``,
``"tree"``, ``"planned-mean"``, ``"rollouts"``, ``"rollouts-hit"``, ``"band:FAMILY"``,
``"violation:FAMILY"``, ``"allocated"``, ``"legend"`` (plan and compare figures: the key of every
kind of line, see :func:`plan_legend_handles`).
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib
import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import EllipseCollection, LineCollection, PolyCollection
from matplotlib.figure import Figure
from matplotlib.patches import Polygon as MplPolygon

from ofdr.errors import OutputError
from ofdr.options import options_label, planner_label
from ofdr.results.atomic import atomic_write_bytes

if TYPE_CHECKING:
    from ofdr.montecarlo.validate import ValidationReport
    from ofdr.results.result import PlanResult

#: Formats a figure is written in, chosen by the file's suffix.
FIGURE_FORMATS = ("png", "svg", "pdf")

OBSTACLE_COLOR = "0.35"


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


def _polygon(ax: Axes, vertices: np.ndarray, gid: str, **kw: Any) -> MplPolygon:
    patch = MplPolygon(np.asarray(vertices, dtype=float), closed=True, **kw)
    patch.set_gid(gid)
    ax.add_patch(patch)
    return patch


def _obstacle(ax: Axes, name: str, vertices: np.ndarray, **kw: Any) -> None:
    """An obstacle polygon with its name written at its centroid."""
    kw = {"fc": OBSTACLE_COLOR, "ec": "k", "lw": 0.8, **kw}
    _polygon(ax, vertices, f"obstacle:{name}", **kw)
    c = np.asarray(vertices, dtype=float).mean(axis=0)
    t = ax.text(c[0], c[1], name, ha="center", va="center", fontsize=7, color="w",
                fontweight="bold", zorder=6,
                bbox={"boxstyle": "round,pad=0.15", "fc": OBSTACLE_COLOR, "ec": "none", "alpha": 0.9})
    t.set_gid(f"label:{name}")


#: With more known obstacles than this, names are not written on them (a map's pieces).
MAX_LABELLED = 24


def _known_obstacles(ax: Axes, named: Sequence[tuple[str, np.ndarray]], grid: Any = None) -> None:
    """Known obstacles: each a labelled polygon, or — many of them (a map's pieces) — one collection
    of outlined pieces without names, over the occupancy grid when there is one (``grid``, an
    :class:`ofdr.problem.maps.OccupancyGrid`: occupied black, unknown grey, free white)."""
    if grid is not None:
        img = np.ones(grid.occupied.shape)
        img[grid.unknown] = 0.75
        img[grid.occupied] = 0.0
        xmin, xmax, ymin, ymax = grid.extent
        im = ax.imshow(img, cmap="gray", vmin=0.0, vmax=1.0, origin="lower", extent=(xmin, xmax, ymin, ymax),
                       interpolation="nearest", zorder=0)
        im.set_gid("map")
    if len(named) <= MAX_LABELLED:
        for name, verts in named:
            _obstacle(ax, name, verts)
        return
    pieces = PolyCollection([np.asarray(v, dtype=float) for _, v in named], closed=True,
                            facecolors=OBSTACLE_COLOR, edgecolors="tab:orange", linewidths=0.4,
                            alpha=0.6 if grid is not None else 1.0, zorder=1)
    pieces.set_gid("obstacles")
    ax.add_collection(pieces)


def _axes_in_metres(ax: Axes, bounds: tuple[float, float, float, float]) -> None:
    xmin, xmax, ymin, ymax = bounds
    pad = 0.05 * max(xmax - xmin, ymax - ymin)
    ax.set_xlim(xmin - pad, xmax + pad)
    ax.set_ylim(ymin - pad, ymax + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]", fontsize=8)
    ax.set_ylabel("y [m]", fontsize=8)
    ax.tick_params(labelsize=7)


def plan_label(options: Any) -> str:
    """The planner's label as the CLI prints it (:func:`ofdr.options.options_label`)."""
    return options_label(options)


def plan_title(result: PlanResult, label: str | None = None) -> str:
    """``label, α: n nodes, path cost c m`` or ``..., no path to the goal``."""
    o = result.options
    head = f"{label or plan_label(o)}, α = {o.alpha:g}: {result.n_nodes} nodes"
    if result.path is None:
        return f"{head}, no path to the goal"
    unit = " m" if o.edge_cost == "length" else ""
    return f"{head}, path cost {result.path.cost:.2f}{unit}"


def _draw_estimated(ax: Axes, result: PlanResult, times: Sequence[float] | None) -> None:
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
        times = list(np.arange(0.0, horizon * dt + 1e-9, 1.0)) if moving else [0.0]
    steps = sorted({min(int(round(t / dt)), horizon) for t in times})
    means = env.obstacle_means(horizon)
    cmap = matplotlib.colormaps["viridis"]
    for i in est:
        zi_i = env.obstacle_z_index[i]
        assert zi_i is not None
        zi = list(zi_i)
        ob = sc.obstacles[i]
        if ob.motion == "constant-velocity":
            ax.plot(means[:, i, 0], means[:, i, 1], ":", color="0.3", lw=1.0)
        for k, t in enumerate(steps):
            c = means[t, i]
            shade = cmap(k / max(len(steps) - 1, 1)) if len(steps) > 1 else OBSTACLE_COLOR
            verts = ob.shape.vertices + c
            if k == 0:
                _obstacle(ax, ob.name, verts, fc=shade, lw=0.6, alpha=0.55 if len(steps) > 1 else 0.8)
            else:
                _polygon(ax, verts, f"obstacle:{ob.name}@{t}", fc=shade, ec="k", lw=0.6, alpha=0.55)
            if t < path_cov.shape[0]:
                cov = path_cov[t][np.ix_(zi, zi)]
                w, h, a = ellipse_params(cov[None])
                ax.add_collection(EllipseCollection(
                    w, h, a, units="xy", offsets=c[None], offset_transform=ax.transData,
                    facecolors="none", edgecolors="k", linewidths=0.8,
                ))
            if len(steps) > 1 and k > 0:
                ax.annotate(f"{t * dt:.0f} s", (c[0], c[1]), fontsize=6, ha="center", va="center")
    if result.path is not None and len(steps) > 1:
        # The robot's mean at the same times, in the same colours: who passes where when.
        pos = list(env.position_index)
        for k, t in enumerate(steps):
            p = result.path.mean[min(t, result.path.steps), pos]
            ax.plot(p[0], p[1], "o", ms=7, mec="k", mew=0.6,
                    color=cmap(k / max(len(steps) - 1, 1)), zorder=5)
            ax.annotate(f"{t * dt:.0f} s", (p[0], p[1]), xytext=(5, -3), textcoords="offset points",
                        fontsize=6)


def plan_legend_handles(result: PlanResult, ellipses: bool = True) -> list[Any]:
    """Legend entries (proxy artists) for what :func:`draw_plan` draws of ``result``: obstacles,
    goal, tree, 1-σ ellipses, best path, start, and landmarks, headings and estimated obstacles
    where there are any."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    sc = result.scenario
    h: list[Any] = []
    if any(ob.kind == "known" for ob in sc.obstacles):
        h.append(Patch(fc=OBSTACLE_COLOR, ec="k", label="obstacle"))
    if any(ob.kind == "estimated" for ob in sc.obstacles):
        h.append(Patch(fc=OBSTACLE_COLOR, ec="k", alpha=0.55, label="estimated obstacle at its mean "
                       "(ring: 1-σ of its position)"))
    h.append(Patch(fc="tab:green", alpha=0.35, ec="g", label="goal"))
    if result.tree.n_nodes > 1:
        h.append(Line2D([], [], color="tab:blue", lw=0.8, alpha=0.7, label="tree (mean trajectories)"))
        if ellipses:
            h.append(Line2D([], [], marker="o", ms=9, mfc="none", mec="tab:red", ls="none", alpha=0.8,
                            label="1-σ position ellipse at node ends"))
    if result.path is not None:
        h.append(Line2D([], [], color="tab:orange", lw=2.2, label="best path"))
        if result.model.heading_index is not None:
            h.append(Line2D([], [], marker=r"$\rightarrow$", ms=9, color="k", ls="none", label="heading"))
    lm = result.model.landmarks
    if lm.shape[0]:
        h.append(Line2D([], [], marker="*", color="tab:purple", ms=11, mec="k", mew=0.5, ls="none",
                        label="landmark"))
    h.append(Line2D([], [], marker="o", color="k", ms=6, ls="none", label="start"))
    return h


def _merged_handles(groups: Sequence[Sequence[Any]]) -> list[Any]:
    """Legend handles of several panels, each label once, in first-seen order."""
    seen: dict[str, Any] = {}
    for hs in groups:
        for h in hs:
            seen.setdefault(h.get_label(), h)
    return list(seen.values())


def draw_plan(ax: Axes, result: PlanResult, title: str | None = None,
              ellipses: bool = True, times: Sequence[float] | None = None, legend: bool = True) -> None:
    """Draw a result's tree, ellipses at node ends, obstacles, start, goal and best path.

    Estimated obstacles are drawn at their mean position with the 1-σ ellipse of their position
    at ``times`` (seconds; default every second along the best path for moving obstacles, the
    start for static ones). ``legend``: a legend below the axes naming each kind of line
    (:func:`plan_legend_handles`; its ``gid`` is ``"legend"``).
    """
    sc, t = result.scenario, result.tree
    n = t.n_nodes
    pos = list(result.model.position_index)
    ws = sc.workspace
    _polygon(ax, ws.vertices, "workspace", fill=False, ec="k", lw=1.2)
    grid = sc.map.grid if sc.map is not None else None
    _known_obstacles(ax, [(ob.name, ob.shape.vertices) for ob in sc.obstacles if ob.kind == "known"], grid)
    _draw_estimated(ax, result, times)
    _polygon(ax, sc.goal.vertices, "goal", fc="tab:green", alpha=0.35, ec="g")
    if n > 1:
        seg = t.means[1:n][:, :, pos]
        tree = LineCollection(list(seg), colors="tab:blue", lw=0.5, alpha=0.7)
        tree.set_gid("tree")
        ax.add_collection(tree)
        if ellipses:
            cov = t.terminal_cov[1:n][:, pos][:, :, pos]
            wdt, hgt, ang = ellipse_params(cov)
            ax.add_collection(EllipseCollection(
                wdt, hgt, ang, units="xy", offsets=t.means[1:n, -1][:, pos],
                offset_transform=ax.transData, facecolors="none", edgecolors="tab:red",
                linewidths=0.4, alpha=0.6,
            ))
    lm = result.model.landmarks
    if lm.shape[0]:  # range-bearing landmarks of a nonlinear robot
        ax.plot(lm[:, 0], lm[:, 1], "*", color="tab:purple", ms=11, mec="k", mew=0.5, zorder=5,
                label="landmark", gid="landmarks")
    if result.path is not None:
        p = result.path.mean[:, pos]
        ax.plot(p[:, 0], p[:, 1], color="tab:orange", lw=2.2, label="best path", gid="path")
        heading = result.model.heading_index
        if heading is not None:  # a robot with a heading: drawn along the path, every edge end
            T = max(result.horizon, 1)
            idx = np.arange(0, result.path.steps + 1, T)
            th = result.path.mean[idx, heading]
            size = 0.025 * float(np.ptp(ws.vertices, axis=0).max())
            ax.quiver(p[idx, 0], p[idx, 1], np.cos(th), np.sin(th), angles="xy", scale_units="xy",
                      scale=1.0 / size, width=0.004, color="k", zorder=4, gid="heading",
                      label="heading")
    s = sc.start_position
    ax.plot(s[0], s[1], "o", color="k", ms=6, label="start", gid="start")
    _axes_in_metres(ax, ws.bounds)
    ax.set_title(title or plan_title(result), fontsize=9)
    if legend:
        leg = ax.legend(handles=plan_legend_handles(result, ellipses), fontsize=7, loc="upper center",
                        bbox_to_anchor=(0.5, -0.1), ncol=3, frameon=False)
        leg.set_gid("legend")


def plan_figure(result: PlanResult, title: str | None = None) -> Figure:
    """The figure of one plan."""
    fig = Figure(figsize=(6, 5.6))
    draw_plan(fig.add_subplot(), result, title)
    return fig


def compare_figure(results: Sequence[tuple[str, PlanResult]]) -> Figure:
    """Several plans side by side (one panel each, titled by its label)."""
    k = len(results)
    fig = Figure(figsize=(4.6 * k, 4.8))
    axes = fig.subplots(1, k, squeeze=False)[0]
    for ax, (label, res) in zip(axes, results, strict=True):
        draw_plan(ax, res, title=plan_title(res, label), legend=False)
    # One legend for all panels (they draw the same kinds of lines), below them.
    handles = _merged_handles([plan_legend_handles(res) for _, res in results])
    leg = fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 8), fontsize=8,
                     frameon=False, bbox_to_anchor=(0.5, -0.02))
    leg.set_gid("legend")
    return fig


def validate_figure(report: ValidationReport) -> Figure:
    """The plan with rollouts over it (those touching an obstacle in red), and per family the
    per-step probability of being inside an obstacle with its 95 % interval, against the risk the
    plan allocated and α (one panel per family, so the intervals do not hide each other)."""
    plan = report.plan
    model = plan.model
    fams = list(report.families.values())
    cols = min(3, max(len(fams), 1))
    rows = -(-len(fams) // cols)
    fig = Figure(figsize=(3.2 * cols + 1.0, 6.0 + 2.3 * rows))
    gs = fig.add_gridspec(1 + rows, cols, height_ratios=[6.0] + [2.3] * rows, hspace=0.55, wspace=0.3)
    ax = fig.add_subplot(gs[0, :])
    _polygon(ax, plan.workspace.vertices, "workspace", fill=False, ec="k", lw=1.2)
    _polygon(ax, plan.goal.vertices, "goal", fc="tab:green", alpha=0.35, ec="g")
    known = [(name, model.vertices[i, : model.n_faces[i]]) for i, name in enumerate(model.obstacle_names)
             if model.obstacle_z_index[i] is None]
    _known_obstacles(ax, known)
    for i, name in enumerate(model.obstacle_names):
        verts = model.vertices[i, : model.n_faces[i]]
        zi = model.obstacle_z_index[i]
        if zi is None:
            continue
        # An estimated obstacle's polygon is relative to its reference point: draw it at the
        # planned mean of that point (at the start; moving ones also at the end, and their track).
        track = plan.mean[:, list(zi)]
        _obstacle(ax, name, verts + track[0], alpha=0.8)
        if np.ptp(track, axis=0).max() > 1e-9:
            ax.plot(track[:, 0], track[:, 1], ":", color="0.3", lw=1.0, gid=f"track:{name}")
            _polygon(ax, verts + track[-1], f"obstacle:{name}@end", fill=False, ec="0.3", ls="--",
                     lw=0.8)
    first = fams[0] if fams else None
    n_roll = 0
    if first is not None and first.rollouts_xy is not None and first.rollouts_xy.shape[0]:
        xy, hit = first.rollouts_xy, np.asarray(first.rollouts_hit, bool)
        n_roll = xy.shape[0]
        ok = LineCollection(list(xy[~hit]), colors="tab:blue", lw=0.3, alpha=0.35)
        ok.set_gid("rollouts")
        ax.add_collection(ok)
        if hit.any():
            bad = LineCollection(list(xy[hit]), colors="tab:red", lw=0.6, alpha=0.9)
            bad.set_gid("rollouts-hit")
            ax.add_collection(bad)
    pos = list(model.position_index)
    m = plan.mean[:, pos]
    ax.plot(m[:, 0], m[:, 1], color="tab:orange", lw=2.0, label="planned mean", gid="planned-mean")
    ax.plot(m[0, 0], m[0, 1], "o", color="k", ms=6, gid="start")
    _axes_in_metres(ax, plan.workspace.bounds)
    name = planner_label(plan.mode, plan.risk_bound, plan.risk_allocation)
    ax.set_title(f"{name}, α = {plan.alpha:g}: {n_roll} of {report.samples} "
                 f"{first.family if first else ''} rollouts (red: touch an obstacle)\n"
                 f"below: P(inside an obstacle) per step, {report.samples} rollouts per family, "
                 "95 % Wilson intervals", fontsize=9)
    steps = np.arange(plan.steps + 1)
    # The step's allowance: under the union bound its planned union value (<= alpha), otherwise
    # the per-obstacle allocation summed.
    union = plan.risk_bound == "union"
    alloc = np.asarray(plan.risk, dtype=float) if union else plan.allocated().sum(axis=1)
    alloc_label = "planned union risk" if union else "allocated"
    colors = matplotlib.colormaps["tab10"]
    share = None
    for j, fr in enumerate(fams):
        bx = fig.add_subplot(gs[1 + j // cols, j % cols], sharex=share, sharey=share)
        share = share or bx
        c = colors(j % 10)
        band = bx.fill_between(steps, fr.step_total_ci[0], fr.step_total_ci[1], color=c, alpha=0.3,
                               lw=0, label="95 % interval")
        band.set_gid(f"band:{fr.family}")
        bx.plot(steps, fr.step_total, color=c, lw=1.2, label="P(inside)", gid=f"violation:{fr.family}")
        bx.plot(steps, alloc, "k--", lw=1.0, label=alloc_label, gid="allocated")
        bx.axhline(plan.alpha, color="k", lw=0.8, ls=":", label=f"α = {plan.alpha:g}")
        bx.set_yscale("symlog", linthresh=1e-3)
        bx.set_ylim(0, 1)
        bx.set_title(fr.family, fontsize=8, color=c)
        bx.tick_params(labelsize=6)
        if j // cols == rows - 1:
            bx.set_xlabel(f"step (Δt = {plan.dt:g} s)", fontsize=7)
        if j % cols == 0:
            bx.set_ylabel("P(inside an obstacle)", fontsize=7)
        if j == 0:
            bx.legend(fontsize=6, loc="upper left")
    return fig


def render(fig: Figure, fmt: str = "png", run_id: str | None = None) -> bytes:
    """The figure as a file's bytes in ``fmt`` (``png``, ``svg`` or ``pdf``), with the run id (if
    given) in its metadata (PNG/SVG ``Description``, PDF ``Subject``) and no creation date (the
    same figure gives the same bytes)."""
    if fmt not in FIGURE_FORMATS:
        raise ValueError(f"unknown figure format {fmt!r} (known: {', '.join(FIGURE_FORMATS)})")
    note = f"ofdr run_id={run_id}" if run_id else "ofdr"
    metadata: dict[str, Any] = {"Description": note}
    if fmt == "svg":
        metadata["Date"] = None
    elif fmt == "pdf":
        metadata = {"Subject": note, "CreationDate": None}
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)  # attaches itself to the figure: no pyplot, no global backend
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt, metadata=metadata, dpi=130, bbox_inches="tight")
    return buf.getvalue()


def figure_format(path: str | Path) -> str:
    """The format a figure path's suffix names (``.png`` → ``png``)."""
    fmt = Path(path).suffix.lower().lstrip(".")
    if fmt not in FIGURE_FORMATS:
        raise ValueError(f"{path}: the suffix must be one of "
                         f"{', '.join('.' + f for f in FIGURE_FORMATS)} (it chooses the format)")
    return fmt


def save_figure(fig: Figure, path: str | Path, run_id: str | None = None) -> None:
    """Write a figure atomically in the format its suffix names.

    Raises
    ------
    OutputError
        If the suffix names no format, or the file cannot be written (one line).
    """
    try:
        fmt = figure_format(path)
    except ValueError as err:
        raise OutputError(str(err)) from None
    data = render(fig, fmt, run_id)
    try:
        atomic_write_bytes(Path(path), data)
    except OSError as err:
        raise OutputError(f"{path}: could not write: {err.strerror or err}") from None


def save_plan_figure(result: PlanResult, path: str | Path) -> None:
    """Write the plan figure of one result (format by suffix)."""
    save_figure(plan_figure(result), path, result.run_id)


def save_compare_figure(results: Sequence[tuple[str, PlanResult]], path: str | Path,
                        run_id: str | None = None) -> None:
    """Write the side-by-side figure of several results (format by suffix)."""
    save_figure(compare_figure(results), path, run_id)


def save_validate_figure(report: ValidationReport, path: str | Path, run_id: str | None = None) -> None:
    """Write the Monte Carlo figure of a validation (format by suffix)."""
    save_figure(validate_figure(report), path, run_id)
