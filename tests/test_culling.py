"""Culling far obstacles under the union bound (ofdr.risk.culling): sound, and exact-or-conservative.

Decisions with culling are compared with decisions over every obstacle on thousands of random
beliefs on the office map, the culled obstacles are shown to lie outside the belief's r-σ ellipse
by an exact distance computation, and every step of a culled plan is re-checked by an SDP over
all pieces.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import ofdr
from ofdr.options import PlannerOptions
from ofdr.planning.planner import Planner
from ofdr.risk import kernels
from ofdr.risk.checker import MIN_SIGMA
from ofdr.risk.culling import CULL_MIN_OBSTACLES, CULL_SHARE, cull_radius, cull_tail, culls, near_obstacles
from ofdr.risk.union import union_sdp

ALPHA = 0.05
ACCEPTED = (kernels.M_SUMMED, kernels.M_SLAB, kernels.M_CHEAP)
REFUSED = (kernels.M_SINGLE, kernels.M_INSIDE)


def _random_edges(pl, sc, n=300, seed=11, reach=0.3):
    """Random edges anywhere in the room (depths 0..7), each to a target within ``reach`` m."""
    rng = np.random.default_rng(seed)
    xmin, xmax, ymin, ymax = sc.workspace.bounds
    starts = np.tile(pl.model.prior_mean, (n, 1))
    starts[:, :2] = rng.uniform([xmin + 0.3, ymin + 0.3], [xmax - 0.3, ymax - 0.3], size=(n, 2))
    starts[:, 2:4] = rng.normal(0, 0.3, (n, 2))
    return pl.propagator.propagate(starts, rng.integers(0, 8, size=n) * pl.T,
                                   starts[:, :2] + rng.uniform(-reach, reach, size=(n, 2)))


@pytest.fixture(scope="module")
def office():
    return ofdr.scenarios.get("office")


@pytest.fixture(scope="module")
def beliefs(office):
    """Random edges over the office (means anywhere in the room, depths 0..7) for both checkers."""
    culled = Planner(office, PlannerOptions())
    return culled, _random_edges(culled, office, n=600, seed=5)


def _screen(pl, edges, cull=True):
    """The compiled screen of every step and interpolated belief, with culling or over every piece
    (the same problem with the culling radius set to 0, on the same store)."""
    chk = pl.checker
    problem = chk._union_problem if cull else chk._union_problem._replace(cull_r=0.0, tail=0.0)
    return kernels.union_check_kernel(np.ascontiguousarray(edges.means), edges.keys.astype(np.int64),
                                      chk._relcov(), problem, True)


def test_radius_and_tail():
    r = cull_radius(ALPHA)
    assert math.isclose(cull_tail(r), CULL_SHARE * ALPHA, rel_tol=1e-12)
    assert cull_radius(0.01) > cull_radius(0.05)  # a smaller budget looks further
    assert cull_tail(1.0) == 1.0 and cull_tail(0.0) == 0.0
    assert culls("auto", CULL_MIN_OBSTACLES + 1) and not culls("auto", CULL_MIN_OBSTACLES)
    assert not culls("off", 10_000)


def test_chebyshev_tail_is_attained():
    """2/r² is the worst case of leaving the r-σ ellipse in 2-D: a law with the given moments puts
    mass 2/r² on the ellipse (and the rest at the mean), so no smaller charge would be sound."""
    r = 4.0
    p = 2.0 / r**2
    # Atoms at ±r e_k with mass p/4 each and the rest at 0: mean 0, covariance (p r² / 2) I = I.
    atoms = np.array([[r, 0], [-r, 0], [0, r], [0, -r], [0, 0]], float)
    w = np.array([p / 4] * 4 + [1 - p])
    assert np.allclose(w @ atoms, 0) and np.allclose((atoms * w[:, None]).T @ atoms, np.eye(2))
    assert math.isclose(w[:4].sum(), cull_tail(r))


def test_office_culls_and_small_maps_do_not(office):
    pl = Planner(office, PlannerOptions())
    assert pl.checker.cull_r == pytest.approx(cull_radius(ALPHA))
    assert len(office.obstacles) > CULL_MIN_OBSTACLES
    assert Planner(ofdr.scenarios.paper(), PlannerOptions()).checker.cull_r == 0.0
    assert Planner(office, PlannerOptions(culling="off")).checker.cull_r == 0.0


def test_culled_decisions_are_exact_or_conservative(beliefs):
    """Over every step and interpolated belief of 600 random edges: whatever culling accepts, the
    full screen does not refuse, whatever the full screen refuses culling refuses, and the exact SDP
    over every piece is below the value culling accepted by (sampled near the budget)."""
    culled, edges = beliefs
    c, f = _screen(culled, edges), _screen(culled, edges, cull=False)
    inside = c[0]
    assert np.array_equal(inside, f[0])
    for meth_c, meth_f in ((c[3], f[3]), (c[5], f[5])):
        meth_c, meth_f = meth_c[inside], meth_f[inside]
        acc_c = np.isin(meth_c, ACCEPTED)
        ref_f = np.isin(meth_f, REFUSED)
        assert not np.any(acc_c & ref_f)
        assert np.array_equal(np.isin(meth_c, REFUSED), ref_f)  # refusals need no far obstacle
    assert np.isin(c[3][inside], ACCEPTED).sum() > 500, "the test must decide many steps"
    # What culling accepts, the exact SDP over every piece accepts: its value is below the culled one.
    store = culled.propagator.store
    m = culled.model
    obstacles = [(m.face_normals[i], m.face_offsets[i]) for i in range(m.n_obstacles)]
    pos = list(m.position_index)
    acc = np.argwhere(np.isin(c[3], ACCEPTED) & inside[:, None] & (c[2] > 0.5 * ALPHA))
    rng = np.random.default_rng(3)
    for n, t in acc[rng.choice(len(acc), size=min(15, len(acc)), replace=False)]:
        cov = store.true_cov(np.array([edges.keys[n, t]]))[0][np.ix_(pos, pos)]
        exact = union_sdp(edges.means[n, t, pos], cov, obstacles).value
        assert exact <= c[2][n, t] + 1e-7, (exact, c[2][n, t])


def test_culled_obstacles_lie_outside_the_ellipse(beliefs):
    """The obstacles the screen leaves out at a belief (bound 1/(1+r²)) are exactly those the
    numpy rule leaves out, and each is farther than r in Mahalanobis distance (computed exactly
    as the distance from the whitened mean to the whitened polygon)."""
    from ofdr.problem.geometry import nearest_boundary_point

    culled, edges = beliefs
    chk = culled.checker
    r = chk.cull_r
    out = _screen(culled, edges)
    risk = out[1]
    relcov = chk._relcov()[:, chk._union_problem.urow]  # per obstacle (the checker keeps shared rows once)
    verts = chk._union_problem.vertices
    rng = np.random.default_rng(0)
    checked = 0
    for n in rng.choice(np.flatnonzero(out[0]), size=40, replace=False):
        for t in (0, edges.means.shape[1] - 1):
            z, key = edges.means[n, t], edges.keys[n, t]
            pos = chk._union_rel @ z
            near = near_obstacles(chk._union_bbox, chk._union_frame, pos, relcov[key], r)
            far_k = risk[n, t] == 1.0 / (1.0 + r * r)
            assert np.array_equal(~near, far_k)
            for i in np.flatnonzero(~near):
                L = np.linalg.cholesky(relcov[key, i])
                w = np.linalg.solve(L, (verts[i] - pos[i]).T).T  # polygon in whitened coordinates
                q, _ = nearest_boundary_point(np.zeros(2), w)
                assert np.linalg.norm(q) > r
                checked += 1
    assert checked > 1000


@pytest.mark.slow
def test_undecided_beliefs_by_sdp_over_near_pieces_bound_the_full_sdp(beliefs):
    """The SDP path with culling (near pieces + tail) is never below the SDP over every piece."""
    culled, edges = beliefs
    c = _screen(culled, edges)
    store = culled.propagator.store
    m = culled.model
    obstacles = [(m.face_normals[i], m.face_offsets[i]) for i in range(m.n_obstacles)]
    pos = list(m.position_index)
    open_ = np.isin(c[3], (kernels.M_UNDECIDED, kernels.M_CHEAP, kernels.M_SUMMED))
    rows = np.argwhere(open_ & c[0][:, None])
    rng = np.random.default_rng(1)
    picked = rows[rng.choice(len(rows), size=min(12, len(rows)), replace=False)]
    for n, t in picked:
        mean = edges.means[n, t]
        cov = store.true_cov(np.array([edges.keys[n, t]]))[0]
        step_risk = np.array([0.0])
        meth = np.array([kernels.M_UNDECIDED], np.int8)
        culled.checker.exact_decisions(mean[None], None, step_risk, meth, np.zeros((0, 0)),
                                       np.zeros((0, 0), np.int8), covs=cov[None])
        exact = union_sdp(mean[pos], cov[np.ix_(pos, pos)], obstacles).value
        assert step_risk[0] >= exact - 1e-7, (step_risk[0], exact)


@pytest.mark.slow
def test_office_plan_reaches_the_goal_and_every_step_holds_over_all_pieces(office):
    """The default dr plan across the office (culling on), every path step and interpolated belief
    re-checked by the SDP over all 100+ pieces."""
    pl = Planner(office, PlannerOptions(seed=0))
    pl.run()
    from ofdr.results.result import build_result

    res = build_result(pl)
    assert res.goal_reached, res.message
    m, p = res.model, res.path
    obstacles = [(m.face_normals[i], m.face_offsets[i]) for i in range(m.n_obstacles)]
    pos = list(m.position_index)
    worst = 0.0
    K = 3
    for t in range(p.steps + 1):
        cov = p.cov[t][np.ix_(pos, pos)]
        worst = max(worst, union_sdp(p.mean[t, pos], cov, obstacles).value)
        if t < p.steps:
            for j in range(K):
                s = (j + 1.0) / (K + 1.0)
                mean = (1 - s) * p.mean[t, pos] + s * p.mean[t + 1, pos]
                cj = (1 - s) * cov + s * p.cov[t + 1][np.ix_(pos, pos)]
                worst = max(worst, union_sdp(mean, cj, obstacles).value)
    assert worst <= ALPHA + 1e-6, worst


@pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="the face bound culls in the compiled kernel only")
@pytest.mark.parametrize("mode,allocation", [("det", "optimal"), ("cc", "optimal"), ("cc", "per-obstacle"),
                                             ("dr", "per-obstacle"), ("dr", "optimal")])
def test_face_bound_culling_on_a_grid_map_is_exact_or_conservative(office, mode, allocation):
    """The face kernel with culling against the same kernel over every box, on 600 random edges:
    an edge culling accepts is accepted without it, step by step and segment by segment; each
    left-out box's bound is at least its own face bound; and culling leaves most boxes out."""
    opts = PlannerOptions(mode=mode, risk_allocation=allocation, risk_bound="face")
    pl = Planner(office, opts)
    chk = pl.checker
    problem = chk._kernel_problem
    assert problem.cull, "the office's pieces are boxes: the face kernel culls"
    edges = _random_edges(pl, office, n=600, seed=7, reach=0.4)
    chk.faces.sync()
    args = (np.ascontiguousarray(edges.means), edges.keys.astype(np.int64), chk.faces.sd,
            chk.faces.inv_sd)
    c = kernels.check_kernel(*args, problem)
    f = kernels.check_kernel(*args, problem._replace(cull=False))
    assert np.array_equal(c[4], f[4])
    assert not np.any(c[2] & ~f[2])  # a step culling accepts is accepted without it
    assert np.all(c[1] >= f[1] - 1e-15)  # every obstacle's bound: at least the exact face bound
    if allocation == "optimal":
        # A valid split of α: on every accepted edge the exact bounds of every box sum to <= α
        # (the segments then use the culled split, whose left-out boxes are clear by their margin:
        # on a tight step that can accept a segment the split of the full check refuses).
        acc = c[0]
        assert np.all(f[1][acc].sum(axis=-1) <= ALPHA + 1e-12)
    else:
        assert not np.any(c[0] & ~f[0])  # feasible with culling => feasible without
        both = c[0] & f[0]
        assert np.array_equal(c[3][both], f[3][both])
    bad = np.ascontiguousarray(edges.means[:3]).copy()
    bad[:, 2, 3] = np.nan  # a non-finite mean (a velocity) is refused, not read as a left-out box
    out = kernels.check_kernel(bad, edges.keys[:3].astype(np.int64), *args[2:], problem)
    assert not out[0].any()
    if mode == "dr" and allocation == "optimal":
        # 248 Cantelli bounds summed exceed α anywhere in the office, culled or not: maps need the
        # union bound (the default of dr) or a per-obstacle allocation.
        assert not f[0].any()
    else:
        assert c[0].sum() > 50, "the test must accept edges to mean anything"
    if mode == "det" or allocation == "per-obstacle":
        assert np.array_equal(c[0], f[0])  # far boxes cannot matter: the same decisions
    if mode == "cc" or allocation == "per-obstacle":  # (dr's optimal share reaches far: few are left out)
        left_out = (c[1] == chk.cull_tail) & (f[1] < chk.cull_tail)
        assert left_out[c[4]].mean() > 0.5


def test_shared_frame_screen_is_the_per_obstacle_screen_bit_for_bit(beliefs):
    """Many known obstacles see the same robot position: the screen computes its whitening once
    (UnionProblem.shared). The result must be that of the per-obstacle computation, exactly."""
    culled, edges = beliefs
    chk = culled.checker
    assert chk._union_problem.shared
    args = (np.ascontiguousarray(edges.means), edges.keys.astype(np.int64), chk._relcov())
    a = kernels.union_check_kernel(*args, chk._union_problem, True)
    b = kernels.union_check_kernel(*args, chk._union_problem._replace(shared=False), True)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x, y)


def test_face_deviations_of_a_map_by_one_matrix_product(beliefs):
    """Many faces: σ_f² = vec(Σ)·vec(r_f r_fᵀ) as one product over the distinct face rows (a grid's
    boxes have four: ±x, ±y), against the per-face formula; the paper's faces keep a column each."""
    culled, _ = beliefs
    faces = culled.checker.faces
    faces.sync()
    rows = faces.model.face_rows
    cov = faces.store.true_cov(np.arange(faces._n))
    ref = np.sqrt(np.maximum(np.einsum("ifz,kzy,ify->kif", rows, cov, rows), 0.0))
    assert rows.shape[0] > CULL_MIN_OBSTACLES
    assert faces.sd.shape[1] == 4 and faces.sd_col.shape == (rows.shape[0] * rows.shape[1],)
    np.testing.assert_allclose(faces.sigma, ref, rtol=1e-12, atol=1e-15)
    keys = np.array([[0, 3], [faces._n - 1, 1]])
    np.testing.assert_array_equal(faces.inv_sigma_at(keys),
                                  1.0 / np.maximum(faces.sigma_at(keys), MIN_SIGMA))
    paper = Planner(ofdr.scenarios.get("paper"), PlannerOptions(iterations=1)).checker.faces
    n_obs, F, _ = paper.model.face_rows.shape
    assert paper.sd.shape[1] == paper.sd_col.shape[0] == n_obs * F
    np.testing.assert_array_equal(paper.sd_col, np.arange(paper.sd_col.shape[0]))



@pytest.mark.parametrize("case", ["walls", "estimated"])
def test_culling_with_walls_as_risk_and_with_an_estimated_obstacle(office, case):
    """Walls as obstacles of the union (huge quads, culled when far) and an estimated obstacle among
    the map's pieces (its own frame: never culled, its relative covariance its own): culled
    acceptances are never refused by the full screen, and the shared-frame screen is bit-identical."""
    from ofdr.problem.geometry import ConvexPolygon
    from ofdr.problem.scenario import Obstacle

    sc, opts = office, PlannerOptions()
    if case == "walls":
        opts = PlannerOptions(walls="risk")
    else:
        cart = Obstacle(ConvexPolygon.box(-0.2, 0.2, -0.2, 0.2), "cart", kind="estimated", motion="static",
                        mean=np.array([6.0, 4.0]), cov=0.03**2 * np.eye(2), sensor="relative",
                        sensor_cov=0.02**2 * np.eye(2))
        sc = office.replace(obstacles=office.obstacles + (cart,))
    pl = Planner(sc, opts)
    chk = pl.checker
    up = chk._union_problem
    assert up.cull_r > 0 and up.shared
    assert (case == "estimated") == bool(np.any(chk._union_frame != 0))
    edges = _random_edges(pl, sc)
    args = (np.ascontiguousarray(edges.means), edges.keys.astype(np.int64), chk._relcov())
    c = kernels.union_check_kernel(*args, up, True)
    f = kernels.union_check_kernel(*args, up._replace(cull_r=0.0, tail=0.0), True)
    ns = kernels.union_check_kernel(*args, up._replace(shared=False), True)
    for x, y in zip(c, ns, strict=True):
        assert np.array_equal(x, y)
    inside = c[0]
    for mc, mf in ((c[3][inside], f[3][inside]), (c[5][inside], f[5][inside])):
        assert not np.any(np.isin(mc, ACCEPTED) & np.isin(mf, REFUSED))
        assert np.array_equal(np.isin(mc, REFUSED), np.isin(mf, REFUSED))
    assert np.isin(c[3][inside], ACCEPTED).sum() > 100
    # The numpy twin of the relative moments (the SDP path) against the per-obstacle formula.
    mean = edges.means[0, 1]
    cov = pl.propagator.store.true_cov(np.array([edges.keys[0, 1]]))[0]
    pos, rcov = chk._relative_moments(mean, cov)
    rel = chk._union_rel
    np.testing.assert_allclose(pos, rel @ mean, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(rcov, np.einsum("iaz,zy,iby->iab", rel, cov, rel), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(chk._relcov()[edges.keys[0, 1]][up.urow],
                               np.einsum("iaz,zy,iby->iab", rel, cov, rel), rtol=1e-12, atol=1e-15)
