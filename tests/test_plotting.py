"""Figures, checked by what they draw (artist coordinates, labels, texts), not by file size."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import ofdr
from ofdr.errors import OutputError


def _by_gid(fig, gid: str) -> list:
    return [a for a in fig.findobj() if a.get_gid() == gid]


def _one(fig, gid: str):
    found = _by_gid(fig, gid)
    assert len(found) == 1, (gid, found)
    return found[0]


def _polygon_xy(patch) -> np.ndarray:
    xy = patch.get_xy()
    return xy[:-1] if len(xy) > 1 and np.array_equal(xy[0], xy[-1]) else xy


@pytest.fixture(scope="module")
def det_plan(paper):
    res = ofdr.plan(paper, mode="det", iterations=400, seed=0)
    assert res.goal_reached
    return res


@pytest.fixture(scope="module")
def uncertain():
    res = ofdr.plan("paper-uncertain", mode="det", iterations=400, seed=0)
    assert res.goal_reached
    return res


@pytest.mark.slow
def test_importing_and_drawing_leave_the_users_backend_alone(tmp_path):
    code = textwrap.dedent(f"""
        import sys, matplotlib
        before = matplotlib.get_backend()
        import ofdr
        from ofdr.plotting import plan_figure, render
        res = ofdr.plan("paper", mode="det", iterations=30)
        png = render(plan_figure(res), "png")
        from ofdr.results.files import write_result
        write_result(res, {str(tmp_path)!r})
        assert png.startswith(b"\\x89PNG")
        assert matplotlib.get_backend() == before, (before, matplotlib.get_backend())
        assert "matplotlib.pyplot" not in sys.modules
        print(before)
    """)
    for backend in ("svg", "pdf"):
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           env={**os.environ, "MPLBACKEND": backend})
        assert r.returncode == 0, r.stderr
        assert r.stdout.strip() == backend


def test_no_import_cycle_between_writers_and_plotting():
    import ast
    import inspect

    import ofdr.plotting
    import ofdr.results.atomic

    def imports(mod) -> set[str]:
        tree = ast.parse(inspect.getsource(mod))
        names = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module:
                names.add(node.module)
            elif isinstance(node, ast.Import):
                names |= {a.name for a in node.names}
        return names

    assert "ofdr.results.files" not in imports(ofdr.plotting)
    assert not {n for n in imports(ofdr.results.atomic) if n.startswith("ofdr")}


def test_plan_figure_draws_the_map_and_path_where_they_are(det_plan):
    from ofdr.plotting import plan_figure

    fig = plan_figure(det_plan)
    ax = fig.axes[0]
    assert ax.get_xlabel() == "x [m]" and ax.get_ylabel() == "y [m]"
    sc = det_plan.scenario
    np.testing.assert_allclose(_polygon_xy(_one(fig, "workspace")), sc.workspace.vertices)
    np.testing.assert_allclose(_polygon_xy(_one(fig, "goal")), sc.goal.vertices)
    for ob in sc.obstacles:
        np.testing.assert_allclose(_polygon_xy(_one(fig, f"obstacle:{ob.name}")), ob.shape.vertices)
        label = _one(fig, f"label:{ob.name}")
        assert label.get_text() == ob.name
        np.testing.assert_allclose(label.get_position(), ob.shape.vertices.mean(axis=0))
    np.testing.assert_allclose(_one(fig, "path").get_xydata(), det_plan.path.mean[:, :2])
    np.testing.assert_allclose(_one(fig, "start").get_xydata()[0], sc.start_position)
    segs = _one(fig, "tree").get_segments()
    assert len(segs) == det_plan.n_nodes - 1
    np.testing.assert_allclose(segs[0], det_plan.tree.means[1][:, :2])
    title = ax.get_title()
    assert title.startswith("det, α = 0.05") and f"path cost {det_plan.path.cost:.2f} m" in title


def test_title_of_a_plan_without_path(paper):
    from ofdr.plotting import plan_figure

    res = ofdr.plan(paper, mode="dr", iterations=5)
    assert not res.goal_reached
    title = plan_figure(res).axes[0].get_title()
    assert "no path to the goal" in title and "cost" not in title


def test_estimated_obstacles_drawn_at_their_mean(uncertain):
    from ofdr.plotting import plan_figure

    fig = plan_figure(uncertain)
    for ob in uncertain.scenario.obstacles:
        xy = _polygon_xy(_one(fig, f"obstacle:{ob.name}"))
        np.testing.assert_allclose(xy, ob.shape.vertices + ob.mean[:2])
        np.testing.assert_allclose(_one(fig, f"label:{ob.name}").get_position(), xy.mean(axis=0))


@pytest.fixture(scope="module")
def uncertain_report(uncertain):
    from ofdr.montecarlo.noise import parse_families
    from ofdr.montecarlo.validate import validate
    from ofdr.results.schema import load_plan

    return validate(load_plan(uncertain), parse_families("gaussian,laplace,sparse"), samples=300, seed=0)


def test_validate_figure_draws_estimated_obstacles_at_their_mean(uncertain, uncertain_report):
    from ofdr.plotting import validate_figure

    fig = validate_figure(uncertain_report)
    ax = fig.axes[0]
    assert ax.get_xlabel() == "x [m]" and ax.get_ylabel() == "y [m]"
    for ob in uncertain.scenario.obstacles:
        xy = _polygon_xy(_one(fig, f"obstacle:{ob.name}"))
        # Not at the origin (the bug): at the obstacle's planned mean position.
        np.testing.assert_allclose(xy, ob.shape.vertices + ob.mean[:2], atol=1e-12)
        assert np.linalg.norm(xy.mean(axis=0)) > 0.3
        assert _one(fig, f"label:{ob.name}").get_text() == ob.name
    np.testing.assert_allclose(_one(fig, "planned-mean").get_xydata(), uncertain.path.mean[:, :2])
    np.testing.assert_allclose(_polygon_xy(_one(fig, "workspace")), uncertain.scenario.workspace.vertices)


def test_validate_interval_bands_are_distinguishable(uncertain_report):
    from ofdr.plotting import validate_figure

    fig = validate_figure(uncertain_report)
    fams = list(uncertain_report.families)
    bands = [_one(fig, f"band:{f}") for f in fams]
    # One panel per family, each with its own colour, its band around its own estimate.
    assert len({id(b.axes) for b in bands}) == len(fams)
    assert len({tuple(np.round(b.get_facecolor()[0][:3], 3)) for b in bands}) == len(fams)
    for f, b in zip(fams, bands, strict=True):
        fr = uncertain_report.families[f]
        line = _one(fig, f"violation:{f}")
        assert line.axes is b.axes and b.axes.get_title() == f
        np.testing.assert_allclose(line.get_ydata(), fr.step_total)
        verts = np.concatenate([p.vertices for p in b.get_paths()])
        assert verts[:, 1].min() >= fr.step_total_ci[0].min() - 1e-12
        assert verts[:, 1].max() <= fr.step_total_ci[1].max() + 1e-12


@pytest.mark.parametrize("suffix,magic", [(".png", b"\x89PNG"), (".svg", b"<?xml"), (".pdf", b"%PDF")])
def test_figure_format_by_suffix(det_plan, tmp_path, suffix, magic):
    from ofdr.plotting import save_compare_figure, save_plan_figure

    save_plan_figure(det_plan, tmp_path / f"p{suffix}")
    save_compare_figure([("det", det_plan), ("again", det_plan)], tmp_path / f"c{suffix}")
    for name in ("p", "c"):
        assert (tmp_path / f"{name}{suffix}").read_bytes().startswith(magic)


def test_figure_writer_errors_are_one_line(det_plan, tmp_path):
    from ofdr.plotting import save_plan_figure

    with pytest.raises(OutputError, match=r"the suffix must be one of \.png, \.svg, \.pdf"):
        save_plan_figure(det_plan, tmp_path / "p.jpg")
    (tmp_path / "f").write_text("x")
    with pytest.raises(OutputError, match="could not write"):
        save_plan_figure(det_plan, tmp_path / "f" / "p.png")


def test_compare_panels_titled_by_label(det_plan):
    from ofdr.plotting import compare_figure

    fig = compare_figure([("det", det_plan), ("cc/uniform", det_plan)])
    titles = [ax.get_title() for ax in fig.axes]
    assert titles[0].startswith("det, α") and titles[1].startswith("cc/uniform, α")
    assert all(ax.get_xlabel() == "x [m]" for ax in fig.axes)


def test_validate_figure_draws_the_planned_union_risk_for_union_plans(one_obstacle):
    """Under the union bound the dashed allowance is the plan's per-step union value (<= alpha),
    not the per-obstacle allocation summed (which can exceed alpha)."""
    from ofdr.montecarlo.noise import parse_families
    from ofdr.montecarlo.validate import validate
    from ofdr.plotting import validate_figure
    from ofdr.results.schema import load_plan

    res = ofdr.plan(one_obstacle, iterations=300, seed=1)
    assert res.goal_reached and res.options.resolved_risk_bound == "union"
    plan = load_plan(res)
    rep = validate(plan, parse_families("gaussian"), samples=500, seed=0, quiet=True)
    fig = validate_figure(rep)
    lines = _by_gid(fig, "allocated")
    assert lines
    for ln in lines:
        np.testing.assert_allclose(ln.get_ydata(), plan.risk)
        assert ln.get_label() == "planned union risk"
    assert max(np.max(ln.get_ydata()) for ln in lines) <= plan.alpha + 1e-12


def _legend_labels(legend) -> list[str]:
    return [t.get_text() for t in legend.get_texts()]


PLAN_KEYS = {"tree (mean trajectories)", "1-σ position ellipse at node ends", "best path", "goal", "start",
             "obstacle"}


def test_plan_figure_has_a_legend_for_every_kind_of_line(det_plan):
    """Tree, 1-σ ellipses, best path, goal, start and obstacles are named in a legend, whose proxy
    lines have the colours the drawn artists have."""
    from matplotlib.colors import to_rgba

    from ofdr.plotting import plan_figure

    fig = plan_figure(det_plan)
    leg = _one(fig, "legend")
    labels = _legend_labels(leg)
    assert PLAN_KEYS <= set(labels), labels
    handles = dict(zip(labels, leg.legend_handles, strict=True))
    tree = _one(fig, "tree")
    assert to_rgba(handles["tree (mean trajectories)"].get_color())[:3] == tuple(tree.get_colors()[0][:3])
    path = _one(fig, "path")
    assert handles["best path"].get_color() == path.get_color()
    # drawn below the axes, not over the map
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig).draw()
    ax_box = fig.axes[0].get_window_extent()
    assert leg.get_window_extent().y1 <= ax_box.y0 + 1


def test_a_plan_without_path_has_no_best_path_entry(paper):
    from ofdr.plotting import plan_figure

    res = ofdr.plan(paper, mode="dr", iterations=5)
    labels = set(_legend_labels(_one(plan_figure(res), "legend")))
    assert "best path" not in labels and {"goal", "start", "obstacle"} <= labels


def test_estimated_obstacles_named_in_the_legend(uncertain):
    from ofdr.plotting import plan_figure

    labels = _legend_labels(_one(plan_figure(uncertain), "legend"))
    assert any(lab.startswith("estimated obstacle at its mean") for lab in labels)
    assert "obstacle" not in labels  # paper-uncertain has no known obstacle


def test_compare_figure_has_one_legend_for_all_panels(det_plan, paper):
    from ofdr.plotting import compare_figure

    stuck = ofdr.plan(paper, mode="dr", iterations=5)
    fig = compare_figure([("det", det_plan), ("dr", stuck)])
    legends = _by_gid(fig, "legend")
    assert len(legends) == 1 and legends[0] in fig.legends
    labels = _legend_labels(legends[0])
    assert PLAN_KEYS <= set(labels) and len(labels) == len(set(labels))
    assert all(ax.get_legend() is None for ax in fig.axes)


@pytest.mark.slow  # the nonlinear kernels compile on first use
def test_nonlinear_plan_legend_names_the_heading_arrows():
    from ofdr.plotting import plan_figure

    res = ofdr.plan("unicycle", iterations=300, seed=1)  # the figure viewed for issue 22
    assert res.goal_reached
    fig = plan_figure(res)
    labels = _legend_labels(_one(fig, "legend"))
    assert "heading" in labels and _by_gid(fig, "heading")
    assert {"tree (mean trajectories)", "best path", "start", "goal"} <= set(labels)
