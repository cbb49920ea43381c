"""ofdr run: closed-loop episodes, replanning from the current belief, records, figures, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

import ofdr
from ofdr.cli import main
from ofdr.montecarlo.noise import NoiseFamily
from ofdr.montecarlo.validate import ClosedLoop
from ofdr.results.schema import load_plan
from ofdr.run.core import RunResult, fly
from ofdr.run.episode import RunContext
from ofdr.run.settings import RunSettings

ITER = 400


@pytest.fixture(scope="module")
def crossing_plan():
    res = ofdr.plan("crossing", iterations=ITER, seed=0)
    assert res.path is not None
    return res


def _fly(initial, **settings) -> RunResult:
    trace = settings.pop("trace", 0)
    return fly(initial.scenario, initial.options, initial, RunSettings(**settings), trace=trace)


def test_zero_noise_follows_the_planned_mean(crossing_plan):
    res = _fly(crossing_plan, episodes=1, noise="none")
    tr = res.episodes[0].trace
    p = crossing_plan.path
    assert res.episodes[0].steps == p.steps and res.episodes[0].end_reason == "plan-done"
    np.testing.assert_allclose(tr.z, p.mean, rtol=0, atol=1e-12)
    np.testing.assert_allclose(tr.zh, p.mean, rtol=0, atol=1e-12)


def test_online_filter_equals_the_exported_gains_without_replans(crossing_plan):
    res = _fly(crossing_plan, episodes=1, noise="laplace", seed=4)
    tr, p = res.episodes[0].trace, crossing_plan.path
    np.testing.assert_allclose(tr.gains, p.L, rtol=0, atol=1e-12)
    np.testing.assert_allclose(tr.S, p.filter_cov, rtol=0, atol=1e-12)


def test_episode_flies_the_same_closed_loop_as_validate(crossing_plan):
    """The episode's noise is the validate layout: the same draw through ClosedLoop.simulate (the
    scheduled gains) gives the same true path as the episode (the online filter)."""
    seed = 11
    res = _fly(crossing_plan, episodes=1, noise="gaussian", seed=seed)
    loop = ClosedLoop(load_plan(crossing_plan))
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0, 0)))
    eta = loop.draw(NoiseFamily("gaussian"), rng, 1, None)
    xy = loop.simulate(eta, keep=1)["xy"][0]
    np.testing.assert_allclose(res.episodes[0].positions, xy, rtol=0, atol=1e-12)


def test_obstacle_velocity_error_moves_the_true_cart(crossing_plan):
    e = 0.3
    res = _fly(crossing_plan, episodes=1, noise="none", obstacle_velocity_error=e)
    tr = res.episodes[0].trace
    m = crossing_plan.model
    i0 = m.obstacle_z_index[0][0]
    c0, v0 = m.prior_mean[i0:i0 + 2], m.prior_mean[i0 + 2:i0 + 4]
    t = np.arange(tr.z.shape[0])[:, None] * crossing_plan.scenario.robot.dt
    np.testing.assert_allclose(tr.z[:, i0:i0 + 2], c0 + (1 + e) * v0 * t, atol=1e-12)
    # The filter does not know: the cart's estimate follows the prior (it is not measured).
    np.testing.assert_allclose(tr.zh[:, i0:i0 + 2], c0 + v0 * t, atol=1e-12)


def test_dropout_only_predicts(crossing_plan):
    res = _fly(crossing_plan, episodes=1, dropout=(1.0, 1.5))
    tr = res.episodes[0].trace
    gone = ~tr.measured
    assert np.flatnonzero(gone).tolist() == list(range(9, 14))  # measurements at 1.0 .. 1.4 s
    assert np.all(tr.gains[gone] == 0) and np.all(np.abs(tr.gains[~gone]).max(axis=(1, 2)) > 0)
    pos_var = np.trace(tr.S[:, :2, :2], axis1=1, axis2=2)
    assert np.all(np.diff(pos_var[9:15]) > 0)  # grows while nothing is measured


def test_replan_from_a_node_belief_reproduces_its_subtree():
    """Plan paper-uncertain (relative sensors: robot and obstacle estimates are correlated), take a
    node's planned belief (its mean as the estimate, its filter covariance), replan from it and
    re-propagate the node's subtree: means, filter covariances and gains are the tree's; the true
    covariances are the tree's minus the part the known estimate removes, Ψ Cov(Ẑ) Ψᵀ."""
    from ofdr.planning.planner import Planner
    from ofdr.run.replan import belief_propagator, belief_scenario

    sc = ofdr.scenarios.get("paper-uncertain")
    pl = Planner(sc, ofdr.PlannerOptions(mode="det", iterations=150, seed=1), loop="python")
    pl.run()
    tree, store, T = pl.tree, pl.propagator.store, pl.T
    n = tree.n
    depth = tree.depth[:n]
    kids = {i: [j for j in range(n) if tree.parent[j] == i] for i in range(n)}
    node = next(i for i in range(n) if depth[i] >= 2 and kids[i])
    key = int(tree.keys[node, -1])
    S = store.filter_cov(np.array([key]))[0]
    assert np.abs(S[:4, 4:]).max() > 1e-8  # robot-obstacle cross-covariance present
    zh = tree.means[node, -1]
    new_sc = belief_scenario(sc, pl.model, zh, S)
    prop = belief_propagator(new_sc)
    np.testing.assert_array_equal(prop.root_cov, 0.5 * (S + S.T))  # the joint prior, no update
    A, B = pl.model.A, pl.model.B
    E = store.estimate_cov(np.array([key]))[0]
    checked = 0
    frontier = [(c, zh, 0) for c in kids[node]]
    while frontier:
        c, m0, k0 = frontier.pop()
        eb = prop.propagate(m0[None], np.array([k0]), tree.target[c][None])
        np.testing.assert_allclose(eb.means[0], tree.means[c], rtol=0, atol=1e-10)
        old = tree.keys[c]
        np.testing.assert_allclose(prop.store.filter_cov(eb.keys[0]), store.filter_cov(old), atol=1e-12)
        np.testing.assert_allclose(prop.store.gain(eb.keys[0][1:]), store.gain(old[1:]), atol=1e-12)
        # Ψ over the steps from the node to each step of this edge: K_t depends on t mod T only.
        steps = eb.keys[0]
        Psi = np.eye(pl.model.nz)
        Psis = []
        for tau in range(int(steps[-1]) + 1):
            if tau >= steps[0]:
                Psis.append(Psi.copy())
            Psi = (A + B @ pl.propagator.Kz[tau % T]) @ Psi
        expect = np.array([store.true_cov(old)[j] - P @ E @ P.T for j, P in enumerate(Psis)])
        np.testing.assert_allclose(prop.store.true_cov(eb.keys[0]), expect, rtol=0, atol=1e-10)
        checked += 1
        frontier += [(g, eb.means[0, -1], int(eb.keys[0, -1])) for g in kids[c]]
    assert checked >= 1


def _record(e) -> dict:
    """An episode's run.json entry without wall times."""
    d = e.to_dict(0.1)
    for r in d["replans"]:
        del r["planning_s"]
    return d


def test_episode_reproducible_from_its_seed(crossing_plan):
    kw = dict(episodes=2, replan="edge", replan_iterations=60, seed=5, obstacle_velocity_error=0.3)
    a = _fly(crossing_plan, **kw)
    b = _fly(crossing_plan, **kw)
    da = [_record(e) for e in a.episodes]
    assert da == [_record(e) for e in b.episodes]
    assert sum(r["found"] for e in a.episodes for r in e.replans) > 0
    # Episode 1 alone, from its seed, is the same episode.
    ctx = RunContext(crossing_plan.scenario, crossing_plan.options, crossing_plan, RunSettings(**kw))
    assert _record(ctx.fly(1)) == da[1]
    c = _fly(crossing_plan, **{**kw, "seed": 6})
    assert [_record(e) for e in c.episodes] != da


def test_old_plan_kept_when_no_replan_is_found(crossing_plan):
    """With one iteration per replan no path is found: the episode flies the initial plan, exactly
    as with replan = never under the same noise."""
    never = _fly(crossing_plan, episodes=3, seed=2, trace=None)
    edge = _fly(crossing_plan, episodes=3, seed=2, replan="every:3", replan_iterations=1, trace=None)
    same = 0
    for a, b in zip(never.episodes, edge.episodes, strict=True):
        assert b.replans
        if not any(r["found"] for r in b.replans):
            assert np.array_equal(a.positions, b.positions)
            same += 1
        for r in b.replans:
            assert len(r["belief"]["mean"]) == crossing_plan.model.nz
    assert same >= 1


def test_replans_that_keep_the_old_plan_say_why(crossing_plan):
    """Each replan outcome carries the reason the code knows; the summary counts them per reason
    and the note names them (the old plan kept without a word was issue 22, item 12)."""
    from ofdr.run.core import kept_old_note
    from ofdr.run.replan import KEPT_OLD_REASONS, replan

    sc, model, opts = crossing_plan.scenario, crossing_plan.model, crossing_plan.options
    root_mean, root_cov = crossing_plan.path.mean[0], crossing_plan.root_cov
    kw = {"seed": 0, "budget": None}
    ok = replan(sc, model, opts, root_mean, root_cov, 0, iterations=ITER, **kw)
    assert ok.found and ok.reason == ""
    one = replan(sc, model, opts, root_mean, root_cov, 0, iterations=1, **kw)
    assert not one.found and one.reason in ("no-edge-from-root", "goal-not-reached")
    inside = root_mean.copy()
    inside[list(model.position_index)] = [10.0, 10.0]  # the estimate outside the workspace
    bad = replan(sc, model, opts, inside, root_cov, 3, iterations=10, **kw)
    assert not bad.found and bad.reason == "invalid-belief" and bad.message
    wide = root_cov.copy()
    pos = list(model.position_index)
    wide[np.ix_(pos, pos)] += 0.25 * np.eye(2)  # 0.5 m position std near the cart's lane
    risky = replan(sc, model, opts, root_mean, wide, 3, iterations=10, **kw)
    assert not risky.found and risky.reason == "root-infeasible", risky.message
    assert {one.reason, bad.reason, risky.reason} <= set(KEPT_OLD_REASONS)

    res = _fly(crossing_plan, episodes=2, seed=2, replan="every:3", replan_iterations=1, trace=None)
    rp = [r for e in res.episodes for r in e.replans]
    s = res.summary()
    assert s["replans_kept_old"] == sum(not r["found"] for r in rp) > 0
    by = s["replans_kept_old_by_reason"]
    assert sum(by.values()) == s["replans_kept_old"]
    for reason in by:
        assert by[reason] == sum(not r["found"] and r["reason"] == reason for r in rp)
    note = res.kept_old_note()
    total = len(rp)
    assert note.startswith(f"{s['replans_kept_old']} of {total} replans (")
    for reason, n in by.items():
        assert f"{n} {reason} ({KEPT_OLD_REASONS[reason]})" in note
    assert kept_old_note({"replans_kept_old": 0, "replans_found": 5}) == ""


@pytest.mark.slow
def test_files_summary_and_gif_frames(crossing_plan, tmp_path):
    from PIL import Image

    from ofdr.run.figures import episode_frames
    from ofdr.run.files import write_run

    res = _fly(crossing_plan, episodes=3, replan="edge", replan_iterations=60, seed=1)
    stride = 4
    write_run(res, tmp_path, stride=stride)
    doc = json.loads((tmp_path / "run.json").read_text())
    assert doc["seed"] == 1 and doc["episodes_done"] == 3 and doc["interrupted"] is False
    s = doc["summary"]
    for k in ("success_rate", "collision_rate", "collision_ci", "worst_step_rate", "path_length_mean",
              "planning_s_per_replan_median", "replans_per_episode"):
        assert k in s
    steps = res.episodes[0].steps
    expect = len(range(0, steps + 1, stride)) + (steps % stride != 0)
    assert len(episode_frames(steps, stride)) == expect
    with Image.open(tmp_path / "episode.gif") as im:
        assert im.n_frames == expect
    assert (tmp_path / "run.png").stat().st_size > 0


@pytest.fixture(scope="module")
def collided_run(crossing_plan):
    """The cart twice as fast as believed: some episodes touch it (with the episode traced)."""
    res = _fly(crossing_plan, episodes=12, seed=3, obstacle_velocity_error=1.0, trace=0)
    assert any(e.collided for e in res.episodes)
    return res


def _gid(fig, gid):
    return [a for a in fig.findobj() if a.get_gid() == gid]


def test_run_figure_marks_where_and_when_each_collision_happened(collided_run):
    """A cross at the true robot's position at each first contact, the moving obstacle's outline
    where it truly was then (the robot's contact point inside it), times written, and a legend."""
    from ofdr.run.figures import run_figure

    res = collided_run
    m = res.initial.model
    hit = [e for e in res.episodes if e.collided]
    fig = run_figure(res)
    (marks,) = _gid(fig, "collisions")
    np.testing.assert_allclose(marks.get_xydata(), [e.positions[e.collision["step"]] for e in hit])
    cart = next(i for i, zi in enumerate(m.obstacle_z_index) if zi is not None)
    verts = m.vertices[cart, : m.n_faces[cart]]
    for e in hit:
        col = e.collision
        assert col["obstacle"] == m.obstacle_names[cart] and col["time"] == col["step"] * res.dt
        (outline,) = _gid(fig, f"collision-obstacle:{e.index}")
        xy = outline.get_xy()[:-1]
        np.testing.assert_allclose(xy, verts + np.asarray(col["obstacle_position"]))
        # the contact point lies in the outline drawn (the obstacle where it was at that time)
        from matplotlib.path import Path as MplPath

        assert MplPath(xy).contains_point(col["position"], radius=1e-9) or \
            np.min(np.abs(xy - np.asarray(col["position"]))) < 1e-9
    times = [t for t in fig.findobj() if str(t.get_gid()).startswith("collision-time:")]
    assert times and all(t.get_text().endswith(" s") for t in times)
    assert {t.get_text() for t in times} <= {f"{e.collision['time']:.1f} s" for e in hit}
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert any(lab.startswith(f"first contact ({len(hit)} episodes") for lab in labels)
    assert "obstacle where it was at the contact" in labels and "initial plan (mean)" in labels
    assert "true path that touched an obstacle" in labels
    doc = res.to_dict()["episodes"]
    assert all(d["collision"]["position"] == e.collision["position"] for d, e in zip(
        [d for d in doc if d["collided"]], hit, strict=True))


def test_episode_gif_is_wide_with_a_key(collided_run, tmp_path):
    """At least 800 px wide; the key names true state and estimate."""
    from PIL import Image

    from ofdr.run.figures import episode_animation

    n = episode_animation(collided_run, tmp_path / "e.gif", stride=10)
    with Image.open(tmp_path / "e.gif") as im:
        assert im.size[0] >= 800 and im.n_frames == n

    # the key, read from the figure the animation draws
    import matplotlib.animation as manim

    seen = {}

    class Grab(manim.PillowWriter):
        def finish(self):
            seen["fig"] = self.fig
            super().finish()

    orig = manim.PillowWriter
    manim.PillowWriter = Grab
    try:
        episode_animation(collided_run, tmp_path / "f.gif", stride=50)
    finally:
        manim.PillowWriter = orig
    labels = [t.get_text() for t in seen["fig"].legends[0].get_texts()]
    assert "true robot (red: inside an obstacle)" in labels and "estimate (Kalman filter)" in labels
    assert "estimate's 1-σ position ellipse" in labels


def test_interrupted_run_keeps_finished_episodes(crossing_plan, tmp_path):
    from ofdr.run.files import write_run

    res = fly(crossing_plan.scenario, crossing_plan.options, crossing_plan, RunSettings(episodes=5),
              trace=None, progress=lambda done, total: done >= 2)
    assert res.interrupted and len(res.episodes) == 2
    write_run(res, tmp_path, figure=False)
    doc = json.loads((tmp_path / "run.json").read_text())
    assert doc["interrupted"] is True and len(doc["episodes"]) == 2


def test_worst_case_episode_uses_the_initial_plans_attack(crossing_plan):
    res = _fly(crossing_plan, episodes=1, noise="worst-case", seed=3)
    ctx = RunContext(crossing_plan.scenario, crossing_plan.options, crossing_plan,
                     RunSettings(noise="worst-case"))
    assert ctx.attack is not None and ctx.attack.kind == "union"
    assert res.episodes[0].steps == crossing_plan.path.steps


@pytest.mark.parametrize("argv,start", [
    (["run", "--episodes", "0"], "ofdr: error: --episodes: expected a whole number"),
    (["run", "--replan", "sometimes"], "ofdr: error: --replan: expected never, edge or every:K"),
    (["run", "--replan", "every:0"], "ofdr: error: --replan: every:K needs"),
    (["run", "--noise", "gauss"], "ofdr: error: --noise: unknown family"),
    (["run", "--dropout", "3:1"], "ofdr: error: --dropout: needs 0 <= t0 < t1"),
    (["run", "--dropout", "x"], "ofdr: error: --dropout: expected T0:T1"),
    (["run", "--replan-budget", "-1"], "ofdr: error: --replan-budget: must be > 0"),
    (["run", "--obstacle-velocity-error", "nan"], "ofdr: error: --obstacle-velocity-error: must be finite"),
    (["run", "--episodes", "3", "--animate-episode", "3"],
     "ofdr: error: --animate-episode: must be in [0, 2]"),
    (["run", "--alpha", "0.9"], "ofdr: error: alpha"),
])
def test_cli_errors_before_any_work(capsys, monkeypatch, argv, start):
    from ofdr.cli import run as cli

    monkeypatch.setattr(cli, "_run_plan", lambda *a, **k: (_ for _ in ()).throw(AssertionError("planned")))
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(start), err


def test_run_table_of_a_scenario_file(tmp_path):
    from ofdr.errors import OptionError
    from ofdr.problem.files import dump_scenario_toml
    from ofdr.run.core import load_run_scenario

    text = dump_scenario_toml(ofdr.scenarios.crossing())
    f = tmp_path / "s.toml"
    f.write_text(text + "\n[run]\nobstacle_velocity_error = 0.3\nreplan = \"edge\"\n")
    sc, table = load_run_scenario(f)
    assert sc.name == "crossing" and table == {"obstacle_velocity_error": 0.3, "replan": "edge"}
    st = RunSettings.from_mapping({"replan": "never"}, RunSettings.from_mapping(table))
    assert st.replan == "never" and st.obstacle_velocity_error == 0.3
    with pytest.raises(OptionError, match=r"run\.epsiodes: not a run setting \(did you mean episodes\?"):
        RunSettings.from_mapping({"epsiodes": 3}, where="run")


def test_cli_smoke(tmp_path, capsys):
    out = tmp_path / "r"
    code = main(["run", "--episodes", "2", "--iterations", str(ITER), "--replan", "edge",
                 "--replan-iterations", "60", "--gif-stride", "10", "--quiet", "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    doc = json.loads((out / "run.json").read_text())
    assert doc["episodes_done"] == 2 and doc["animated_episode"] == 0
    assert {p.name for p in out.iterdir()} == {"run.json", "run.png", "episode.gif"}
