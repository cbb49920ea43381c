"""Big maps in bounded memory: the tree keeps each step's total, not every piece's bound; the union's
relative covariances are kept once for the pieces that share them; the exported path's per-piece
bounds are re-derived from its beliefs.

Checked against independent computations: the face bound's per-piece values against the closed-form
Cantelli bound from the path's own mean and covariance, the tree's totals against the per-piece
bounds summed, the compact relative covariances against one row per piece (the same screen, bit for
bit), and the set-up's memory estimate against the arrays a planner on a 20 000-piece grid holds.
"""

from __future__ import annotations

import numpy as np
import pytest

import ofdr
from ofdr.errors import ScenarioWarning
from ofdr.options import PlannerOptions
from ofdr.planning.planner import Planner
from ofdr.problem import maps
from ofdr.problem.checks import MEMORY_LIMIT_BYTES, planner_reserve_bytes
from ofdr.problem.geometry import ConvexPolygon
from ofdr.results.result import build_result
from ofdr.risk import bounds, kernels
from ofdr.risk.kernels import HAVE_NUMBA


def _cantelli(mean: np.ndarray, cov: np.ndarray, scenario: ofdr.Scenario) -> np.ndarray:
    """Each obstacle's face bound ``1 / (1 + max(0, d)²)`` at every step, ``d`` the largest whitened
    face distance ``(aᵀ p − b) / sqrt(aᵀ Σ_p a)`` — from the polygons, not the checker's arrays."""
    p, S = mean[:, :2], cov[:, :2, :2]
    out = np.zeros((mean.shape[0], len(scenario.obstacles)))
    for i, ob in enumerate(scenario.obstacles):
        a, b = ob.shape.normals, ob.shape.offsets
        d = (p @ a.T - b) / np.sqrt(np.einsum("fa,tab,fb->tf", a, S, a))
        dp = np.maximum(d.max(axis=1), 0.0)
        out[:, i] = 1.0 / (1.0 + dp * dp)
    return out


@pytest.mark.parametrize("loop", ["python", "compiled"] if HAVE_NUMBA else ["python"])
def test_path_bounds_are_the_closed_form_and_the_tree_keeps_their_sums(paper, loop):
    pl = Planner(paper, PlannerOptions(mode="dr", risk_allocation="per-obstacle", iterations=800, seed=0),
                 loop=loop)
    pl.run()
    res = build_result(pl)
    assert res.goal_reached
    path = res.path
    expect = _cantelli(path.mean, path.cov, paper)
    np.testing.assert_allclose(path.risk_per_obstacle, expect, rtol=1e-9, atol=1e-15)
    # The path's step risks are the tree's totals, which are these bounds added in obstacle order.
    np.testing.assert_array_equal(path.risk, bounds.step_totals(path.risk_per_obstacle))
    assert res.tree.risk.shape == res.tree.means.shape[:2]
    # every node's totals: its edge's per-piece bounds re-derived by the checker, summed
    t = pl.tree
    for i in range(t.n):
        again = bounds.step_totals(pl.checker.path_risk(t.means[i], t.keys[i]))
        np.testing.assert_array_equal(t.step_risk[i], again)


def test_step_totals_add_left_to_right():
    rng = np.random.default_rng(3)
    r = rng.random((4, 7, 300)) ** 8
    seq = np.zeros(r.shape[:2])
    for i in range(r.shape[2]):
        seq = seq + r[..., i]
    np.testing.assert_array_equal(bounds.step_totals(r), seq)
    assert bounds.step_totals(np.zeros((3, 0))).shape == (3,)
    assert float(bounds.step_totals(np.array([0.1, 0.2]))) == 0.1 + 0.2


def test_union_path_bounds_are_each_pieces_worst_case(office_planner):
    """Under the union bound the re-derived per-piece values of a path are each piece's exact
    worst case ``1 / (1 + d²)`` (``d`` the whitened distance from the mean to the polygon, computed
    here from the polygon), or the culling bound ``1 / (1 + r²)`` for a piece outside the r-σ box."""
    from ofdr.problem.geometry import nearest_boundary_point

    pl = office_planner
    chk, t = pl.checker, pl.tree
    far = 1.0 / (1.0 + chk.cull_r ** 2)
    node = int(np.argmax(t.depth[:t.n]))
    ids = t.path_to(node)[1:]
    mean = np.concatenate([t.means[q, 1:] for q in ids])
    keys = np.concatenate([t.keys[q, 1:] for q in ids])
    rpo = chk.path_risk(mean, keys)
    assert rpo.shape == (mean.shape[0], len(pl.scenario.obstacles))
    cov = pl.propagator.store.true_cov(keys)
    checked = 0
    for s in range(0, mean.shape[0], 3):
        S = cov[s, :2, :2]
        L = np.linalg.cholesky(S)
        for i in np.flatnonzero(rpo[s] != far)[:40]:
            v = pl.scenario.obstacles[i].shape.vertices
            w = np.linalg.solve(L, (v - mean[s, :2]).T).T
            q, _ = nearest_boundary_point(np.zeros(2), w)
            d = np.linalg.norm(q)
            assert rpo[s, i] == pytest.approx(1.0 / (1.0 + d * d), rel=1e-6)
            checked += 1
    assert checked > 50
    assert np.all((rpo >= 0) & (rpo <= 1)) and np.any(rpo == far)  # culled pieces: the culling bound
    # each step's decided union value is at least its largest single piece's worst case
    step = np.concatenate([t.step_risk[q, 1:] for q in ids])
    near = np.where(rpo != far, rpo, 0.0)
    assert np.all(step >= near.max(axis=1) * (1 - 1e-6))


@pytest.fixture(scope="module")
def office_planner():
    sc = ofdr.scenarios.get("office")
    pl = Planner(sc, PlannerOptions(iterations=1500, seed=0))
    pl.run()
    return pl


def _full_rows(up: kernels.UnionProblem, relcov: np.ndarray) -> tuple[kernels.UnionProblem, np.ndarray]:
    """The same problem with one relative-covariance row per piece (the layout before sharing)."""
    n = up.vertices.shape[0]
    ident = np.arange(n, dtype=np.int64)
    return up._replace(urow=ident, rep=ident), np.ascontiguousarray(relcov[:, up.urow])


def test_shared_rows_screen_the_same_bits(office_planner):
    pl = office_planner
    chk = pl.checker
    up = chk._union_problem
    assert up.rep.shape[0] == 1 < up.vertices.shape[0]  # one row for every piece of the map
    relcov = chk._relcov()
    assert relcov.shape[1] == 1
    rng = np.random.default_rng(4)
    t = pl.tree
    ids = rng.choice(t.n, size=min(200, t.n), replace=False)
    means, keys = np.ascontiguousarray(t.means[ids]), np.ascontiguousarray(t.keys[ids], dtype=np.int64)
    full_up, full = _full_rows(up, relcov)
    for between in (False, True):
        a = kernels.union_check_kernel(means, keys, relcov, up, between)
        b = kernels.union_check_kernel(means, keys, full, full_up, between)
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)
    # and without culling (the between-step certificates read the rows too)
    nocull = up._replace(cull_r=0.0, tail=0.0)
    a = kernels.union_check_kernel(means, keys, relcov, nocull, True)
    b = kernels.union_check_kernel(means, keys, full, full_up._replace(cull_r=0.0, tail=0.0), True)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


def _speckle_grid(side: int, seed: int) -> maps.OccupancyGrid:
    """A ``side``² grid (0.05 m cells) of isolated occupied cells every 4 cells (each its own piece,
    as a noisy SLAM map's speckle) around a free square in the middle, a third of the side wide."""
    rng = np.random.default_rng(seed)
    occ = np.zeros((side, side), bool)
    occ[::4, ::4] = rng.random(occ[::4, ::4].shape) < 0.9
    c, k = side // 2, side // 6
    occ[c - k:c + k, c - k:c + k] = False
    return maps.OccupancyGrid(occ, np.zeros_like(occ), 0.05, (0.0, 0.0), source="test:speckle")


@pytest.mark.parametrize("kw", [dict(mode="dr"), dict(mode="dr", risk_allocation="per-obstacle")],
                         ids=["union", "per-obstacle"])
def test_a_twenty_thousand_piece_grid_plans_in_bounded_memory(kw):
    side = 640
    mid = side * 0.05 / 2
    base = ofdr.scenarios.get("paper")
    start = np.array([mid - 3.0, mid, 0.0, 0.0])
    sc = base.replace(name="speckle", start_mean=start, obstacles=(),
                      workspace=ConvexPolygon.box(mid - 4, mid + 4, mid - 4, mid + 4, "workspace"),
                      goal=ConvexPolygon.box(mid - 3.2, mid - 2.8, mid - 0.2, mid + 0.2, "goal"))
    sc = sc.with_map(_speckle_grid(side, 0))
    sc = sc.replace(goal=ConvexPolygon.box(mid + 2.5, mid + 3.0, mid - 0.25, mid + 0.25, "goal"))
    n = len(sc.obstacles)
    assert n > 19_000
    T = sc.controller.horizon
    # before: the tree alone reserved 1024 (T + 1) n_obs floats (0.9 GiB here) and was refused
    assert 8 * 1024 * (T + 1) * n > 0.8 * MEMORY_LIMIT_BYTES
    assert planner_reserve_bytes(T, 4, 4, 2) < 0.05 * MEMORY_LIMIT_BYTES
    pl = Planner(sc, PlannerOptions(iterations=60, seed=0, **kw))
    pl.run()
    assert pl.tree.n > 1
    per_node = sum(getattr(pl.tree, k)[0].nbytes for k in pl.tree._ARRAYS)
    assert per_node < 2_000  # nothing per piece in the tree
    if "risk_allocation" not in kw:
        assert pl.checker._relcov().shape[1] == 1  # one relative covariance per key, not per piece


def test_prepared_union_sdp_of_many_pieces_is_the_one_by_one_preparation():
    """The union's SDP preparation on all pieces at once (pairs of float arrays) keeps the same rows,
    reduction and products, bit for bit, as the path that takes each obstacle apart (lists)."""
    from ofdr.risk.union.sdp import PreparedUnionSDP

    rng = np.random.default_rng(2)
    obs = []
    for i in range(300):
        R = rng.normal(size=(4, 4))
        b = rng.normal(size=4)
        if i % 7 == 0:
            R[2] = 0.0  # a padding row (kept out), b >= 0
            b[2] = 1.0
        if i % 50 == 3:
            R[1], b[1] = 0.0, -1.0  # an unsatisfiable padding row: the obstacle is empty
        obs.append((R, b))
    fast = PreparedUnionSDP(obs, 4)
    slow = PreparedUnionSDP([(R.tolist(), b.tolist()) for R, b in obs], 4)
    assert len(fast._kept) == len(slow._kept) == 300 - 6
    for a, b in zip(fast._kept, slow._kept, strict=True):
        assert a[0] == b[0]
        np.testing.assert_array_equal(a[1], b[1])
        np.testing.assert_array_equal(a[2], b[2])
        np.testing.assert_array_equal(a[3], b[3])
    np.testing.assert_array_equal(fast.V, slow.V)
    for a, b in zip(fast._RV, slow._RV, strict=True):
        np.testing.assert_array_equal(a, b)


def _office_with(start_xy=None, goal_box=None):
    sc = ofdr.scenarios.get("office")
    kw = {}
    if start_xy is not None:
        kw["start_mean"] = np.array([*start_xy, 0.0, 0.0])
    if goal_box is not None:
        kw["goal"] = ConvexPolygon.box(*goal_box, "goal")
    return sc.replace(**kw)


def test_map_checks_name_the_first_piece_as_one_by_one():
    """The scenario's checks over all pieces at once refuse what the one-by-one checks refused and
    name the same (first) piece."""
    sc = ofdr.scenarios.get("office")
    pieces = sc.obstacles[: sc.map.pieces]
    # a point inside a piece (its centre), and the pieces containing it, in order
    k = len(pieces) // 2
    c = pieces[k].shape.vertices.mean(axis=0)
    first = next(i for i, ob in enumerate(pieces) if ob.shape.contains(c))
    with pytest.raises(ofdr.ScenarioError, match=rf"piece {pieces[first].name}\b"):
        _office_with(start_xy=c)
    lo = pieces[first].shape.vertices.min(axis=0)
    hi = pieces[first].shape.vertices.max(axis=0)
    w = 0.25 * (hi - lo)
    with pytest.raises(ofdr.ScenarioError, match="goal: the goal region lies entirely in occupied cells"):
        _office_with(goal_box=(lo[0] + w[0], hi[0] - w[0], lo[1] + w[1], hi[1] - w[1]))
    # a piece outside the workspace warns, naming it (the first of two such)
    far = (ofdr.Obstacle(ConvexPolygon.box(100, 101, 100, 101), "far1"),
           ofdr.Obstacle(ConvexPolygon.box(-50, -49, 0, 1), "far2"))
    with pytest.warns(ScenarioWarning) as rec:
        sc.replace(obstacles=sc.obstacles + far)
    names = [str(r.message) for r in rec if "outside the workspace" in str(r.message)]
    assert len(names) == 2 and "(far1)" in names[0] and "(far2)" in names[1]


def test_many_pieces_outside_the_workspace_warn_once():
    """A map larger than the workspace: one warning naming the count and the first pieces."""
    sc = ofdr.scenarios.get("office")
    with pytest.warns(ScenarioWarning) as rec:
        sc.replace(workspace=ConvexPolygon.box(-0.2, 6.0, -0.2, 8.2, "workspace"),
                   goal=ConvexPolygon.box(4.5, 5.0, 6.5, 7.0, "goal"))
    lines = [str(r.message) for r in rec if "outside the workspace" in str(r.message)]
    assert len(lines) == 1
    n = int(lines[0].split()[0])
    assert n > 5 and "obstacles lie entirely outside the workspace (obstacles[" in lines[0]


@pytest.mark.parametrize("name", ["paper", "paper-uncertain", "office"])
def test_min_clearance_is_the_dense_minimum(name):
    """The pruned clearance (far pieces never measured) equals the minimum over every obstacle and
    every segment, computed densely, on random polylines."""
    from ofdr.problem.geometry import segment_polygon_distance
    from ofdr.problem.model import StateModel
    from ofdr.results.result import min_clearance

    sc = ofdr.scenarios.get(name)
    model = StateModel.from_scenario(sc)
    xmin, xmax, ymin, ymax = sc.workspace.bounds
    rng = np.random.default_rng(5)
    for n in (2, 7, 80):
        means = np.tile(model.prior_mean, (n, 1))
        means[:, :2] = rng.uniform([xmin, ymin], [xmax, ymax], size=(n, 2))
        rel = np.einsum("iaz,tz->tia", model.rel, means)
        dense = segment_polygon_distance(rel[:-1], rel[1:], model.vertices[None], model.face_normals[None],
                                         model.face_offsets[None]).min()
        assert min_clearance(means, model) == pytest.approx(float(dense), rel=1e-12, abs=1e-15)


def test_a_culled_face_bound_path_reports_what_was_checked():
    """On a map the face check leaves far pieces out (each charged the tail); the exported path's
    per-piece bounds are the check's — the root's as its own check computed them (every piece) —
    and each step's total is theirs summed."""
    sc = ofdr.scenarios.get("office")
    pl = Planner(sc, PlannerOptions(mode="cc", risk_bound="face", iterations=1500, seed=0))
    pl.run()
    assert pl.checker.cull_r > 0
    res = build_result(pl)
    assert res.path is not None
    rpo = res.path.risk_per_obstacle
    np.testing.assert_array_equal(rpo[0], pl.root_risk)
    np.testing.assert_array_equal(res.path.risk, bounds.step_totals(rpo))
    assert np.any(rpo[1:] == pl.checker.cull_tail)  # culled pieces carry the tail they were charged


def test_the_memory_estimate_counts_distinct_face_rows():
    office = ofdr.scenarios.get("office")
    assert office._face_rows() == 4  # boxes: ±x, ±y, however many
    paper = ofdr.scenarios.get("paper")
    normals = np.concatenate([ob.shape.normals for ob in paper.obstacles])
    assert paper._face_rows() == len({tuple(np.round(n, 12) + 0.0) for n in normals})
    unc = ofdr.scenarios.get("paper-uncertain")
    est = sum(ob.shape.n_faces for ob in unc.obstacles if ob.kind == "estimated")
    assert est > 0 and unc._face_rows() >= est
