"""Figures of a run: ``run.png`` (every episode's true path, collisions red) and ``episode.gif``
(one episode animated). Built on :class:`matplotlib.figure.Figure` with the Agg canvas, never
through ``pyplot``; the animation is written by matplotlib's ``PillowWriter``.

Artists carry a ``gid`` for tests: ``"episodes"``, ``"episodes-hit"``, ``"initial-plan"``,
``"true-robot"``, ``"estimate"``, ``"estimate-ellipse"``, ``"current-plan"``, ``"obstacle:NAME"``,
``"obstacle-ellipse:NAME"``; in ``run.png`` also ``"collisions"`` (the first-contact crosses),
``"collision-obstacle:EPISODE"`` (a moving obstacle's outline at that contact),
``"collision-time:EPISODE"`` (its time label) and ``"legend"`` (both figures).
"""

from __future__ import annotations

import os
import tempfile
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.patches import Ellipse
from matplotlib.patches import Polygon as MplPolygon

from ofdr.plotting import OBSTACLE_COLOR, _axes_in_metres, _known_obstacles, _polygon, ellipse_params

if TYPE_CHECKING:
    from ofdr.run.core import RunResult

#: Longest animation drawn by default (frames); longer episodes are drawn every k-th step.
MAX_FRAMES = 150
#: ``episode.gif``'s width in pixels and the resolution it is drawn at.
GIF_WIDTH_PX = 840
GIF_DPI = 100


def _map(ax: Any, res: RunResult) -> None:
    sc = res.scenario
    _polygon(ax, sc.workspace.vertices, "workspace", fill=False, ec="k", lw=1.2)
    _known_obstacles(ax, [(ob.name, ob.shape.vertices) for ob in sc.obstacles if ob.kind == "known"],
                     sc.map.grid if sc.map is not None else None)
    _polygon(ax, sc.goal.vertices, "goal", fc="tab:green", alpha=0.35, ec="g")
    _axes_in_metres(ax, sc.workspace.bounds)


def _estimated(res: RunResult) -> list[tuple[int, str, np.ndarray, tuple[int, int]]]:
    """(index, name, relative vertices, z_index) of every estimated obstacle."""
    m = res.initial.model
    return [(i, m.obstacle_names[i], m.vertices[i, : m.n_faces[i]], zi)
            for i, zi in enumerate(m.obstacle_z_index) if zi is not None]


#: Collisions whose time is written next to their marker in ``run.png`` (more would clutter).
MAX_COLLISION_LABELS = 8


def run_figure(res: RunResult) -> Figure:
    """All episodes' true robot paths over the map (red: touched an obstacle), the initial plan's
    mean path, each estimated obstacle's prior mean path (dashed) and, for every episode that
    touched an obstacle, where and when: a cross at the true robot's position at the first contact
    (the first few labelled with the time) and, for an estimated obstacle, its outline at its true
    position then. A legend names every kind of line."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    fig = Figure(figsize=(6.4, 6.4))
    ax = fig.add_subplot()
    _map(ax, res)
    m = res.initial.model
    path = res.initial.path
    assert path is not None
    steps = max([e.steps for e in res.episodes], default=path.steps)
    obs_mean = m.obstacle_means(max(steps, path.steps))
    handles: list[Any] = [Patch(fc="tab:green", alpha=0.35, ec="g", label="goal")]
    if any(ob.kind == "known" for ob in res.scenario.obstacles):
        handles.insert(0, Patch(fc=OBSTACLE_COLOR, ec="k", label="obstacle"))
    est = _estimated(res)
    for i, name, verts, _ in est:
        c = obs_mean[:, i]
        ax.plot(c[:, 0], c[:, 1], "--", color="0.5", lw=0.8, gid=f"prior-path:{name}")
        _polygon(ax, verts + c[0], f"obstacle:{name}", fc="0.6", ec="k", lw=0.6, alpha=0.5)
    if est:
        handles += [Patch(fc="0.6", ec="k", alpha=0.5, label="estimated obstacle at its prior mean, t = 0"),
                    Line2D([], [], ls="--", color="0.5", lw=0.8, label="its prior mean path")]
    ok = [e.positions for e in res.episodes if not e.collided]
    hit = [e for e in res.episodes if e.collided]
    if ok:
        lc = LineCollection(ok, colors="tab:blue", lw=0.5, alpha=0.35)
        lc.set_gid("episodes")
        ax.add_collection(lc)
        handles.append(Line2D([], [], color="tab:blue", lw=1, alpha=0.6,
                              label="true path, no contact"))
    if hit:
        lc = LineCollection([e.positions for e in hit], colors="tab:red", lw=0.9, alpha=0.6)
        lc.set_gid("episodes-hit")
        ax.add_collection(lc)
        handles.append(Line2D([], [], color="tab:red", lw=1, label="true path that touched an obstacle"))
    p = path.mean[:, list(m.position_index)]
    ax.plot(p[:, 0], p[:, 1], color="tab:orange", lw=2, gid="initial-plan", label="initial plan")
    handles.append(Line2D([], [], color="tab:orange", lw=2, label="initial plan (mean)"))
    shapes = {name: verts for _i, name, verts, _zi in est}
    if hit:
        where = np.array([e.collision["position"] for e in hit if e.collision is not None])
        ax.plot(where[:, 0], where[:, 1], "X", color="tab:red", mec="k", mew=0.6, ms=8, ls="none",
                zorder=7, gid="collisions")
        times = [e.collision["time"] for e in hit if e.collision is not None]
        span = f"{min(times):.1f} s" if max(times) - min(times) < 0.05 else \
            f"{min(times):.1f}–{max(times):.1f} s"
        handles.append(Line2D([], [], marker="X", color="tab:red", mec="k", mew=0.6, ms=8, ls="none",
                              label=f"first contact ({len(hit)} episodes, t = {span})"))
        outlined = False
        outline_alpha = 0.8 if len(hit) <= 8 else max(0.2, 6.0 / len(hit))  # many contacts: lighter
        labelled: list[np.ndarray] = []
        bounds = res.scenario.workspace.bounds
        near = 0.06 * max(bounds[1] - bounds[0], bounds[3] - bounds[2])
        for e in hit:
            col = e.collision
            assert col is not None
            oc = col.get("obstacle_position")
            if oc is not None and col["obstacle"] in shapes:
                _polygon(ax, shapes[col["obstacle"]] + np.asarray(oc), f"collision-obstacle:{e.index}",
                         fill=False, ec="tab:red", lw=0.9, ls="-", alpha=outline_alpha, zorder=6)
                outlined = True
            xy = np.asarray(col["position"], dtype=float)
            if len(labelled) < MAX_COLLISION_LABELS and all(np.linalg.norm(xy - q) > near for q in labelled):
                labelled.append(xy)
                t = ax.annotate(f"{col['time']:.1f} s", col["position"], xytext=(8, 7),
                                textcoords="offset points", fontsize=7, color="tab:red", zorder=9,
                                bbox={"boxstyle": "round,pad=0.15", "fc": "w", "ec": "none", "alpha": 0.85})
                t.set_gid(f"collision-time:{e.index}")
        if outlined:
            handles.append(Patch(fill=False, ec="tab:red", label="obstacle where it was at the contact"))
    s = res.summary()
    n = s["episodes"]
    title = (f"{res.scenario.name}: {n} episodes, replan {res.settings.replan}, noise {res.settings.noise}")
    if n:
        title += (f"\nsuccess {s['success_rate']:.0%}, collision {s['collision_rate']:.1%} "
                  f"({len(hit)} episodes), goal {s['goal_rate']:.0%}")
    ax.set_title(title, fontsize=9)
    leg = ax.legend(handles=handles, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.1),
                    ncol=2, frameon=False)
    leg.set_gid("legend")
    return fig


def episode_frames(steps: int, stride: int | None = None) -> list[int]:
    """The steps drawn as frames of an episode of ``steps`` steps (the last one always)."""
    if stride is None:
        stride = max(1, -(-(steps + 1) // MAX_FRAMES))
    frames = list(range(0, steps + 1, stride))
    if frames[-1] != steps:
        frames.append(steps)
    return frames


def episode_animation(res: RunResult, path: str | os.PathLike[str], stride: int | None = None,
                      fps: int = 10) -> int:
    """Write the traced episode as an animated GIF at ``path``; returns the number of frames.

    Each frame: the true robot (black dot), its estimate (blue) with the 1-σ ellipse of the filter
    covariance, every estimated obstacle at its true position with its estimated position's 1-σ
    ellipse, the plan being flown (orange; a replan's first frames are marked in the title), and
    the true path so far.
    """
    from matplotlib.animation import FuncAnimation, PillowWriter
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    ep = res.traced
    if ep is None or ep.trace is None:
        raise ValueError("no episode was traced (run with trace=<episode index>)")
    tr = ep.trace
    m = res.initial.model
    pos = list(m.position_index)
    frames = episode_frames(ep.steps, stride)
    fig = Figure(figsize=(GIF_WIDTH_PX / GIF_DPI, GIF_WIDTH_PX / GIF_DPI * 0.92))
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.1, 0.2, 0.85, 0.74))
    _map(ax, res)
    ax.tick_params(labelsize=9)  # readable at the GIF's size
    ax.xaxis.label.set_fontsize(10)
    ax.yaxis.label.set_fontsize(10)
    est = _estimated(res)
    polys, ells = [], []
    for _i, name, verts, _zi in est:
        poly = MplPolygon(verts, closed=True, fc="0.35", ec="k", lw=0.8)
        poly.set_gid(f"obstacle:{name}")
        ax.add_patch(poly)
        el = Ellipse((0, 0), 0, 0, fill=False, ec="tab:purple", lw=1)
        el.set_gid(f"obstacle-ellipse:{name}")
        ax.add_patch(el)
        polys.append(poly)
        ells.append(el)
    (plan_line,) = ax.plot([], [], color="tab:orange", lw=1.8, gid="current-plan")
    (trail,) = ax.plot([], [], color="k", lw=0.8, alpha=0.6)
    (true_pt,) = ax.plot([], [], "o", color="k", ms=5, gid="true-robot")
    (est_pt,) = ax.plot([], [], "o", color="tab:blue", ms=4, gid="estimate")
    est_el = Ellipse((0, 0), 0, 0, fill=False, ec="tab:blue", lw=1)
    est_el.set_gid("estimate-ellipse")
    ax.add_patch(est_el)
    title = ax.set_title("", fontsize=10)
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    key: list[Any] = [
        Line2D([], [], marker="o", color="k", ms=6, ls="none", label="true robot (red: inside an obstacle)"),
        Line2D([], [], color="k", lw=0.8, alpha=0.6, label="true path so far"),
        Line2D([], [], marker="o", color="tab:blue", ms=5, ls="none", label="estimate (Kalman filter)"),
        Patch(fill=False, ec="tab:blue", label="estimate's 1-σ position ellipse"),
        Line2D([], [], color="tab:orange", lw=1.8, label="plan being flown (red: just replanned)"),
        Patch(fc="tab:green", alpha=0.35, ec="g", label="goal"),
    ]
    if est:
        key += [Patch(fc="0.35", ec="k", label="estimated obstacle, true position"),
                Patch(fill=False, ec="tab:purple", label="its estimate's 1-σ ellipse")]
    leg = fig.legend(handles=key, loc="lower center", ncol=2, fontsize=8, frameon=False)
    leg.set_gid("legend")
    replan_steps = {r["step"]: r["found"] for r in ep.replans}
    inside = set(ep.inside_steps)

    def set_ellipse(el: Ellipse, centre: np.ndarray, cov: np.ndarray) -> None:
        w, h, a = ellipse_params(cov[None])
        el.set_center((float(centre[0]), float(centre[1])))
        el.width, el.height, el.angle = float(w[0]), float(h[0]), float(a[0])

    def draw(t: int) -> list[Any]:
        z, zh, S = tr.z[t], tr.zh[t], tr.S[t]
        k = int(tr.plan_index[t])
        pm = tr.plan_means[k][:, pos]
        plan_line.set_data(pm[:, 0], pm[:, 1])
        trail.set_data(tr.z[: t + 1, pos[0]], tr.z[: t + 1, pos[1]])
        true_pt.set_data([z[pos[0]]], [z[pos[1]]])
        true_pt.set_color("tab:red" if t in inside else "k")
        est_pt.set_data([zh[pos[0]]], [zh[pos[1]]])
        set_ellipse(est_el, zh[pos], S[np.ix_(pos, pos)])
        for (_i, _name, verts, zi), poly, el in zip(est, polys, ells, strict=True):
            c = z[list(zi)]
            poly.set_xy(verts + c)
            set_ellipse(el, zh[list(zi)], S[np.ix_(list(zi), list(zi))])
        recent = [s for s in replan_steps if t - 3 <= s <= t]
        note = ""
        if recent:
            s = max(recent)
            note = f"  REPLAN at {s * res.dt:.1f} s" + ("" if replan_steps[s] else " (kept old plan)")
            plan_line.set_color("tab:red" if replan_steps[s] else "tab:orange")
        else:
            plan_line.set_color("tab:orange")
        meas = "" if t == 0 or tr.measured[t - 1] else "  (no measurement)"
        title.set_text(f"episode {ep.index}: t = {t * res.dt:.1f} s, plan {k}{note}{meas}")
        return [plan_line, trail, true_pt, est_pt, est_el, title, *polys, *ells]

    anim = FuncAnimation(fig, draw, frames=frames, blit=False, repeat=False)
    anim.save(os.fspath(path), writer=PillowWriter(fps=fps), dpi=GIF_DPI)
    return len(frames)


def episode_gif_bytes(res: RunResult, stride: int | None = None, fps: int = 10) -> bytes:
    """The animation as GIF bytes (written through a temporary file)."""
    fd, tmp = tempfile.mkstemp(suffix=".gif")
    os.close(fd)
    try:
        episode_animation(res, tmp, stride, fps)
        with open(tmp, "rb") as f:
            return f.read()
    finally:
        os.unlink(tmp)
