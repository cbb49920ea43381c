"""The union bound in the planner: the paper's guarantee (every step's total risk <= alpha for every
law with the step's moments), re-checked by independent computations."""

from __future__ import annotations

import numpy as np
import pytest

import ofdr
from ofdr.belief.propagator import EdgeBeliefs
from ofdr.options import PlannerOptions
from ofdr.planning.planner import Planner
from ofdr.planning.termination import IterationLimit
from ofdr.results.result import build_result
from ofdr.risk.union import cheap_union_bound, union_sdp

ALPHA = 0.05


@pytest.fixture(scope="module")
def union_plan():
    pl = Planner(ofdr.scenarios.paper(), PlannerOptions(iterations=1500, seed=0))
    pl.run()
    return pl, build_result(pl)


def _cvxpy_union(mean, cov, obstacles):
    """The union SDP written independently in cvxpy (the formulation of ``tests/test_union.py``)."""
    pytest.importorskip("cvxpy")
    from test_union import cvxpy_union

    return cvxpy_union(mean, cov, obstacles)


def test_union_is_the_default_of_dr_and_reaches_the_goal(union_plan):
    pl, res = union_plan
    assert pl.options.resolved_risk_bound == "union" and pl.checker.bound == "union"
    assert res.goal_reached, res.message
    assert 4.3 < res.path.cost < 4.9
    assert pl.checker.sdp_solves > 0 and pl.checker.certified > 0


@pytest.mark.slow
def test_every_path_step_is_within_alpha_by_an_independent_sdp(union_plan):
    """Re-check every exported step with a cvxpy formulation of the SDP in position coordinates."""
    pl, res = union_plan
    p, m = res.path, res.model
    obstacles = []
    for i in range(m.n_obstacles):
        keep = np.linalg.norm(m.face_normals[i], axis=1) > 0
        obstacles.append((m.face_normals[i][keep], m.face_offsets[i][keep]))
    pos = list(m.position_index)
    worst = 0.0
    for t in range(p.steps + 1):
        worst = max(worst, _cvxpy_union(p.mean[t, pos], p.cov[t][np.ix_(pos, pos)], obstacles))
    assert worst <= ALPHA + 1e-6, worst
    assert worst > 0.5 * ALPHA, "the path must come near its budget for this test to mean anything"


@pytest.mark.slow
def test_between_steps_against_dense_sampling(union_plan):
    """The rule (3 interpolated beliefs per segment) against 15 per segment, exact SDP values."""
    pl, res = union_plan
    p, obs = res.path, pl.checker._union_sdp_obstacles
    worst = 0.0
    for t in range(p.steps):
        for s in np.linspace(0, 1, 17)[1:-1]:
            mean = (1 - s) * p.mean[t] + s * p.mean[t + 1]
            cov = (1 - s) * p.cov[t] + s * p.cov[t + 1]
            if cheap_union_bound(mean, cov, obs).bound <= 0.6 * ALPHA:
                continue
            worst = max(worst, union_sdp(mean, cov, obs).value)
    assert worst <= ALPHA + 1e-6, worst


def test_certificates_do_not_change_decisions(paper):
    """Reusing earlier SDPs' quadratics only saves solves: the same tree as solving every time."""
    a = Planner(paper, PlannerOptions(seed=2))
    b = Planner(paper, PlannerOptions(seed=2))
    from ofdr.risk.union import CertificatePool

    b.checker.certificates = CertificatePool(b.model.nz, capacity=0)  # never reuse
    a.run(termination=IterationLimit(400))
    b.run(termination=IterationLimit(400))
    assert a.checker.certified > 0 and b.checker.certified == 0
    assert b.checker.sdp_solves > a.checker.sdp_solves
    n = a.tree.n
    assert n == b.tree.n > 50
    np.testing.assert_array_equal(a.tree.parent[:n], b.tree.parent[:n])
    np.testing.assert_array_equal(a.tree.means[:n], b.tree.means[:n])


def test_union_accepts_every_step_the_summed_bounds_accept(paper):
    """U <= sum of polytope bounds <= sum of face bounds, so steps nest: face-sum ⊆ union."""
    face = Planner(paper, PlannerOptions(risk_bound="face"))
    uni = Planner(paper, PlannerOptions(risk_bound="union"))
    rng = np.random.default_rng(3)
    n = 300
    starts = np.c_[rng.uniform([-1.2, -0.1], [1.2, 2.1], size=(n, 2)), rng.normal(0, 0.2, (n, 2))]
    targets = starts[:, :2] + rng.uniform(-0.2, 0.2, size=(n, 2))
    keys = rng.integers(0, 6, size=n) * face.T
    edges = face.propagator.propagate(starts, keys, targets)
    uni.propagator.covariances.ensure(int(keys.max()) + face.T)
    a = face.checker.check(edges)
    b = uni.checker.check(EdgeBeliefs(edges.means, edges.keys))
    for i in range(n):
        uni.checker.resolve(edges, b, i)
    ok_face = a.step_ok & a.inside_workspace[:, None]
    ok_union = b.step_ok & b.inside_workspace[:, None]
    assert np.all(ok_union[ok_face]), "a step the summed bound accepts must pass the union bound"
    assert (ok_union & ~ok_face).sum() > 0, "the union bound must accept steps the sum refuses"
    # And what it decided agrees with the exact SDP at the steps it had to solve.
    sdp_steps = np.argwhere(b.step_method == 3)
    for e, t in sdp_steps[:20]:
        v = union_sdp(edges.means[e, t], uni.propagator.store.true_cov(edges.keys[e, t]),
                      uni.checker._union_sdp_obstacles).value
        assert (v <= ALPHA + 1e-7) == bool(b.step_ok[e, t])
        assert v == pytest.approx(b.step_risk[e, t], abs=1e-7)


def test_walls_as_risk_keep_the_robot_in_the_room(one_obstacle):
    """With walls as obstacles every exported step's union (walls included) stays within alpha."""
    # The start is 0.2 m from a wall: from the measured root (std 0.074 m after one edge) the wall
    # alone exceeds alpha; the robot that waited with its filter running (std 0.02 m) can leave.
    stuck = ofdr.plan(one_obstacle, walls="risk", iterations=100, seed=1)
    assert not stuck.goal_reached and stuck.n_nodes == 1
    sc = one_obstacle.replace(root="stationary")
    res = ofdr.plan(sc, walls="risk", iterations=600, seed=1)
    assert res.goal_reached, res.message
    pl = Planner(sc, PlannerOptions(walls="risk"))
    obs = pl.checker._union_sdp_obstacles
    assert len(obs) == one_obstacle.obstacles.__len__() + one_obstacle.workspace.n_faces
    p = res.path
    vals = [union_sdp(p.mean[t], p.cov[t], obs).value for t in range(0, p.steps + 1, 2)]
    assert max(vals) <= ALPHA + 1e-6
    ws_only = [union_sdp(p.mean[t], p.cov[t], obs[1:]).value for t in range(0, p.steps + 1, 2)]
    assert max(ws_only) > 1e-3, "the walls must contribute risk somewhere on the path"


def test_union_options_are_checked():
    with pytest.raises(ofdr.OptionError, match="risk_bound"):
        PlannerOptions(mode="cc", risk_bound="union")
    with pytest.raises(ofdr.OptionError, match="risk_allocation"):
        PlannerOptions(risk_bound="union", risk_allocation="uniform")
    with pytest.raises(ofdr.OptionError, match="walls"):
        PlannerOptions(mode="cc", walls="risk")
    assert PlannerOptions(risk_allocation="per-obstacle").resolved_risk_bound == "face"
    assert PlannerOptions(mode="cc").resolved_risk_bound == "face"
    assert PlannerOptions().resolved_risk_bound == "union"


def test_result_file_records_how_each_step_was_decided(union_plan, tmp_path):
    from ofdr.results.files import write_result
    from ofdr.results.schema import load_plan

    pl, res = union_plan
    doc = res.to_dict()
    assert doc["risk_bound"] == "union" and doc["walls"] == "mean"
    methods = doc["path"]["risk_method"]
    assert len(methods) == res.path.steps + 1
    assert set(methods) <= {"summed", "slab", "cheap", "sdp", "certificate"}
    assert {"summed", "certificate"} <= set(methods) or "sdp" in methods
    risk = np.array(doc["path"]["risk"])
    assert risk.max() <= ALPHA + 1e-9
    # An upper bound at least as large as the largest single obstacle (a lower bound on the union).
    assert np.all(risk >= np.array(doc["path"]["risk_per_obstacle"]).max(axis=1) - 1e-12)
    write_result(res, tmp_path, figure=False)
    plan = load_plan(tmp_path)
    assert plan.risk_method == tuple(methods) and plan.walls == "mean" and plan.risk_bound == "union"


def test_option_and_input_mistakes_around_the_union_bound(tmp_path, one_obstacle):
    from ofdr.results.schema import load_plan

    with pytest.raises(ofdr.OptionError, match="between_steps"):
        PlannerOptions(between_steps=10**6)
    from ofdr.risk.kernels import HAVE_NUMBA

    # Refused either way: no compiled polytope bound (or, without numba, no compiled kernel at all).
    with pytest.raises(ofdr.OptionError, match="polytope" if HAVE_NUMBA else "needs numba"):
        PlannerOptions(risk_bound="polytope", kernel="numba")
    with pytest.raises(ofdr.ScenarioError, match="walls"):
        one_obstacle.replace(walls="risk")
    (tmp_path / "cmp" / "dr").mkdir(parents=True)
    (tmp_path / "cmp" / "compare.json").write_text("{}")
    (tmp_path / "cmp" / "dr" / "result.json").write_text("{}")
    with pytest.raises(ofdr.ResultFileError, match="compare directory.*dr"):
        load_plan(tmp_path / "cmp")
