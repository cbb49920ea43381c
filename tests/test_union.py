"""Tests of ofdr.risk.union: the exact DR risk of a union of obstacles and its cheap bounds.

Every check compares with an independent computation: cvxpy (with its bundled Clarabel) for the
SDP and for Mahalanobis distances, closed forms (Cantelli), a primal LP over discrete laws and
Monte Carlo draws from the worst-case law.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
from scipy.spatial import ConvexHull

from ofdr.errors import OfdrError
from ofdr.risk import union as un

# --------------------------------------------------------------------------------------------------
# helpers (independent of the module under test)
# --------------------------------------------------------------------------------------------------


def random_polygon(rng, center, size, n_points=7):
    """Convex polygon: (vertices CCW (F, 2), R (F, 2), b (F,)) with unit outward normals."""
    pts = np.asarray(center) + size * rng.standard_normal((n_points, 2))
    hull = ConvexHull(pts)
    return pts[hull.vertices], hull.equations[:, :2].copy(), -hull.equations[:, 2].copy()


def random_cov(rng, dim, scale=1.0, floor=0.05):
    A = rng.standard_normal((dim, dim))
    return scale * (A @ A.T / dim + floor * np.eye(dim))


def contains(R, b, x):
    return bool(np.all(R @ x <= b))


def random_layout(rng, n_obs, *, spread=2.0, size=0.5, mean=None, cov_scale=0.3, walls=0):
    """2-D step: mean, cov, obstacles (R, b) and polygon vertices; the mean is outside all."""
    mean = np.zeros(2) if mean is None else mean
    cov = random_cov(rng, 2, cov_scale)
    obstacles, vertices = [], []
    while len(obstacles) < n_obs:
        V, R, b = random_polygon(rng, mean + spread * rng.standard_normal(2), size)
        if contains(R, b, mean):
            continue
        obstacles.append((R, b))
        vertices.append(V)
    for _ in range(walls):
        a = rng.standard_normal(2)
        a /= np.linalg.norm(a)
        obstacles.append((-a[None, :], np.array([-(a @ mean + rng.uniform(0.5, 2.5))])))  # a.x >= a.mu + off
    return mean, cov, obstacles, vertices


def cvxpy_union(mean, cov, obstacles):
    """The union SDP in the original coordinates, written independently with cvxpy."""
    n = mean.size
    omega = np.block([[cov + np.outer(mean, mean), mean[:, None]], [mean[None, :], np.ones((1, 1))]])
    M = cp.Variable((n + 1, n + 1), symmetric=True)
    E = np.zeros((n + 1, n + 1))
    E[n, n] = 1.0
    cons = [M >> 0]
    for R, b in obstacles:
        tau = cp.Variable(len(b), nonneg=True)
        expr = M - E
        for j in range(len(b)):
            G = np.zeros((n + 1, n + 1))
            G[:n, n] = G[n, :n] = R[j] / 2.0
            G[n, n] = -b[j]
            expr = expr + tau[j] * G
        cons.append(expr >> 0)
    prob = cp.Problem(cp.Minimize(cp.trace(M @ omega)), cons)
    prob.solve(solver=cp.CLARABEL)
    assert prob.status in ("optimal", "optimal_inaccurate")
    return float(prob.value)


def cvxpy_mahalanobis(mean, cov, R, b):
    x = cp.Variable(mean.size)
    prob = cp.Problem(cp.Minimize(cp.quad_form(x - mean, np.linalg.inv(cov))), [R @ x <= b])
    prob.solve(solver=cp.CLARABEL)
    return float(np.sqrt(max(prob.value, 0.0)))


def pad(vertices, F):
    out = np.empty((len(vertices), F, 2))
    for i, V in enumerate(vertices):
        out[i, : len(V)] = V
        out[i, len(V):] = V[-1]
    return out


def joint_layout(rng, n_known, n_est):
    """xi = (p, c_1, ..., c_m) with correlated c's; returns mean, cov, obstacles and screen data."""
    n = 2 + 2 * n_est
    mean = np.zeros(n)
    mean[2:] = rng.standard_normal(2 * n_est) * 0.3
    cov = random_cov(rng, n, 0.3)
    obstacles, rel_mean, rel_cov, verts, frame = [], [], [], [], []
    while len(obstacles) < n_known + n_est:
        i = len(obstacles)
        est = i >= n_known
        V, A, b = random_polygon(rng, 2.0 * rng.standard_normal(2), 0.5)
        D = np.zeros((2, n))
        D[:, :2] = np.eye(2)
        if est:
            j = i - n_known
            D[:, 2 + 2 * j: 4 + 2 * j] = -np.eye(2)  # relative position p - c_j
        m, C = D @ mean, D @ cov @ D.T
        if contains(A, b, m):
            continue
        obstacles.append((A @ D, b))
        rel_mean.append(m)
        rel_cov.append(C)
        verts.append(V)
        frame.append(1 + i - n_known if est else 0)
    return mean, cov, obstacles, np.array(rel_mean), np.array(rel_cov), verts, np.array(frame)


# --------------------------------------------------------------------------------------------------
# one obstacle
# --------------------------------------------------------------------------------------------------


def test_single_polygon_is_marshall_olkin():
    rng = np.random.default_rng(1)
    for _ in range(8):
        mean, cov, obstacles, vertices = random_layout(rng, 1, spread=1.5)
        R, b = obstacles[0]
        d = cvxpy_mahalanobis(mean, cov, R, b)
        exact = 1.0 / (1.0 + d**2)
        assert abs(un.union_sdp(mean, cov, obstacles).value - exact) < 1e-7
        assert abs(un.polytope_bound(mean, cov, R, b) - exact) < 1e-7
        assert abs(un.polygon_bounds_2d(mean, cov, pad(vertices, 9))[0] - exact) < 1e-7
        # padding rows (zero, b = 1) change nothing
        Rp, bp = np.vstack([R, np.zeros((2, 2))]), np.concatenate([b, [1.0, 1.0]])
        assert abs(un.union_sdp(mean, cov, [(Rp, bp)]).value - exact) < 1e-7
        assert abs(un.cheap_union_bound(mean, cov, [(Rp, bp)]).bound - exact) < 1e-7


def test_single_half_plane_is_cantelli():
    rng = np.random.default_rng(2)
    for _ in range(8):
        mean = rng.standard_normal(2)
        cov = random_cov(rng, 2)
        r = rng.standard_normal(2)
        off = rng.uniform(0.2, 3.0)
        b = r @ mean - off * np.sqrt(r @ cov @ r)  # obstacle {r.x <= b}, d = off
        sol = un.union_sdp(mean, cov, [(r[None, :], np.array([b]))])
        assert abs(sol.value - 1.0 / (1.0 + off**2)) < 1e-7
        assert sol.tau[0].shape == (1,) and sol.tau[0][0] >= 0.0


# --------------------------------------------------------------------------------------------------
# the SDP against cvxpy, and its certificate
# --------------------------------------------------------------------------------------------------


def test_sdp_matches_cvxpy_and_certificate_holds():
    rng = np.random.default_rng(3)
    for case in range(10):
        mean, cov, obstacles, vertices = random_layout(rng, 3 + case % 3, walls=case % 2,
                                                       mean=rng.standard_normal(2))
        sol = un.union_sdp(mean, cov, obstacles)
        assert sol.status in ("Solved", "AlmostSolved")
        assert abs(sol.value - cvxpy_union(mean, cov, obstacles)) < 1e-6
        # certificate: M PSD, E q = value, q >= 1 on every obstacle (vertices and interior points)
        M = sol.M
        assert np.linalg.eigvalsh(M).min() > -1e-7
        omega = np.block([[cov + np.outer(mean, mean), mean[:, None]], [mean[None, :], np.ones((1, 1))]])
        assert abs(np.trace(M @ omega) - sol.value) < 1e-7
        for V in vertices:
            pts = np.vstack([V, V.mean(axis=0), 0.5 * (V + V.mean(axis=0))])
            X = np.hstack([pts, np.ones((len(pts), 1))])
            assert np.all(np.einsum("ni,ij,nj->n", X, M, X) >= 1.0 - 1e-6)
        E = np.zeros((3, 3))
        E[2, 2] = 1.0
        for (R, b), tau in zip(obstacles, sol.tau, strict=True):
            S = M - E
            for j in range(len(b)):
                S[:2, 2] += tau[j] * R[j] / 2.0
                S[2, :2] += tau[j] * R[j] / 2.0
                S[2, 2] -= tau[j] * b[j]
            assert np.all(tau >= -1e-9) and np.linalg.eigvalsh(S).min() > -1e-6


def test_trivial_cases():
    rng = np.random.default_rng(4)
    mean, cov, obstacles, _ = random_layout(rng, 3)
    R, b = obstacles[0]
    inside = [(R, b + np.abs(R @ mean - b) + 1.0)] + obstacles  # now contains the mean
    sol = un.union_sdp(mean, cov, inside)
    assert sol.value == 1.0 and sol.status == "inside"
    dec = un.decide_union(mean, cov, inside, 0.05)
    assert dec == un.UnionDecision(feasible=False, value=1.0, method="inside")
    assert un.union_sdp(mean, cov, []).value == 0.0
    assert un.cheap_union_bound(mean, cov, []).bound == 0.0
    # a zero row with b < 0 makes an obstacle empty; one with b = 1 is padding
    empty = (np.vstack([R, np.zeros((1, 2))]), np.concatenate([b, [-1.0]]))
    assert abs(un.union_sdp(mean, cov, [empty] + obstacles[1:]).value
               - un.union_sdp(mean, cov, obstacles[1:]).value) < 1e-8
    # infeasible rows: an empty obstacle adds nothing (a vacuous constraint in the SDP)
    void = (np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([-1.0, -1.0]))
    ref = un.union_sdp(mean, cov, obstacles).value
    assert abs(un.union_sdp(mean, cov, obstacles + [void]).value - ref) < 1e-7
    cb = un.cheap_union_bound(mean, cov, obstacles + [void])
    assert cb.r[-1] == 0.0 and abs(cb.bound - un.cheap_union_bound(mean, cov, obstacles).bound) < 1e-12
    assert un.decide_union(mean, cov, obstacles + [void], 0.0).feasible is False
    with pytest.raises(OfdrError):
        un.union_sdp(mean, np.eye(3), obstacles)
    with pytest.raises(OfdrError):
        un.union_sdp(mean, cov, [(np.ones((2, 3)), np.ones(2))])


def test_singular_covariance():
    rng = np.random.default_rng(5)
    mean, cov, obstacles, _ = random_layout(rng, 3)
    ref = un.union_sdp(mean, cov, obstacles).value
    # a third coordinate no obstacle uses, with zero variance: same value
    mean3 = np.append(mean, 7.0)
    cov3 = np.zeros((3, 3))
    cov3[:2, :2] = cov
    obs3 = [(np.hstack([R, np.zeros((len(b), 1))]), b) for R, b in obstacles]
    assert abs(un.union_sdp(mean3, cov3, obs3).value - ref) < 1e-7
    cheap3 = un.cheap_union_bound(mean3, cov3, obs3).bound
    assert abs(cheap3 - un.cheap_union_bound(mean, cov, obstacles).bound) < 1e-9
    # singular on the obstacles' span (jitter): close to the limit of a vanishing variance
    w, v = np.linalg.eigh(cov)
    sing = w[1] * np.outer(v[:, 1], v[:, 1])
    near = sing + 1e-9 * np.outer(v[:, 0], v[:, 0])
    val = un.union_sdp(mean, sing, obstacles).value
    assert np.isfinite(val) and 0.0 <= val <= 1.0
    assert abs(val - un.union_sdp(mean, near, obstacles).value) < 1e-4


# --------------------------------------------------------------------------------------------------
# primal LP over discrete laws, worst-case law
# --------------------------------------------------------------------------------------------------


def _close_layout(rng, n_obs):
    """Layouts with two polygons close to the mean; union value in (0.02, 0.95)."""
    while True:
        mean = np.zeros(2)
        cov = random_cov(rng, 2, 0.3)
        obstacles = []
        while len(obstacles) < n_obs:
            near = len(obstacles) < 2
            V, R, b = random_polygon(rng, (0.9 if near else 2.0) * rng.standard_normal(2), 0.4)
            if not contains(R, b, mean):
                obstacles.append((R, b))
        U = un.union_sdp(mean, cov, obstacles).value
        if 0.02 < U < 0.95:
            return mean, cov, obstacles, U


@pytest.mark.slow
def test_primal_lp_reaches_sdp_from_below():
    rng = np.random.default_rng(6)
    gaps = []
    for case in range(20):
        mean, cov, obstacles, U = _close_layout(rng, 3 + case % 3)
        lp = un.primal_lp_value(mean, cov, obstacles)  # generic start, no SDP information
        gaps.append(U - lp)
    gaps = np.array(gaps)
    assert np.all(gaps > -1e-7), gaps  # a law's value never exceeds the SDP
    assert np.all(gaps < 1e-4), gaps


def _union_mass(obstacles, atoms, weights):
    inside = np.zeros(len(atoms), dtype=bool)
    for R, b in obstacles:
        inside |= np.all(atoms @ R.T <= b, axis=1)
    return float(weights[inside].sum()), inside


def test_worst_case_law_moments_mass_and_monte_carlo():
    rng = np.random.default_rng(7)
    for case in range(4):
        mean, cov, obstacles, _ = _close_layout(rng, 3 + case % 2)
        mean = mean + rng.standard_normal(2)
        obstacles = [(R, b + R @ mean) for R, b in obstacles]  # translate with the mean
        U = un.union_sdp(mean, cov, obstacles).value
        atoms, w = un.worst_case_law(mean, cov, obstacles)
        assert atoms.shape == (len(w), 2) and np.all(w >= 0.0) and abs(w.sum() - 1.0) < 1e-12
        assert np.abs(w @ atoms - mean).max() < 1e-8
        d = atoms - mean
        assert np.abs(d.T @ (d * w[:, None]) - cov).max() < 1e-8
        mass, inside = _union_mass(obstacles, atoms, w)
        assert U - 1e-4 <= mass <= U + 1e-7
        draws = rng.choice(len(w), size=200_000, p=w)
        rate = inside[draws].mean()
        assert abs(rate - U) < 5.0 * np.sqrt(U * (1 - U) / 200_000) + 1e-4


def test_worst_case_law_in_joint_space():
    rng = np.random.default_rng(8)
    mean, cov, obstacles, *_ = joint_layout(rng, 1, 1)  # xi in R^4, span of rows 4-D
    U = un.union_sdp(mean, cov, obstacles).value
    atoms, w = un.worst_case_law(mean, cov, obstacles)
    assert np.abs(w @ atoms - mean).max() < 1e-8
    d = atoms - mean
    assert np.abs(d.T @ (d * w[:, None]) - cov).max() < 1e-8
    assert _union_mass(obstacles, atoms, w)[0] >= U - 1e-4
    # one estimated obstacle only: the rows span 2 of the 4 dimensions, the rest is lifted
    mean, cov, obstacles, *_ = joint_layout(rng, 0, 1)
    U = un.union_sdp(mean, cov, obstacles).value
    atoms, w = un.worst_case_law(mean, cov, obstacles)
    d = atoms - mean
    assert np.abs(w @ atoms - mean).max() < 1e-8 and np.abs(d.T @ (d * w[:, None]) - cov).max() < 1e-8
    assert _union_mass(obstacles, atoms, w)[0] >= U - 1e-4


# --------------------------------------------------------------------------------------------------
# cheap bounds and the decision
# --------------------------------------------------------------------------------------------------


def _slab_layout(rng):
    """Obstacles hidden behind the nearest one (beyond its q1 >= 1 slab): the union equals r1."""
    mean = np.zeros(2)
    cov = random_cov(rng, 2, 0.3)
    L = np.linalg.cholesky(cov)
    u = rng.standard_normal(2)
    u /= np.linalg.norm(u)
    d1 = rng.uniform(0.5, 2.0)
    obstacles = []
    for shift in (d1, d1 + rng.uniform(0.1, 1.0), d1 + rng.uniform(1.0, 3.0)):
        # whitened box beyond s = shift along u, mapped back
        side = np.array([-u[1], u[0]])
        corners = np.array([shift * u + t * side + e * u for t in (-0.5, 0.5) for e in (0.0, 0.6)])
        pts = corners @ L.T
        hull = ConvexHull(pts)
        obstacles.append((hull.equations[:, :2].copy(), -hull.equations[:, 2].copy()))
    return mean, cov, obstacles


def test_cheap_bounds_are_valid_and_slab_is_exact():
    rng = np.random.default_rng(9)
    ratios, n_exact = [], 0
    for case in range(150):
        if case % 5 == 4:
            mean, cov, obstacles = _slab_layout(rng)
        else:
            mean, cov, obstacles, _ = random_layout(rng, 2 + case % 4, walls=case % 3 == 0)
        U = un.union_sdp(mean, cov, obstacles).value
        cb = un.cheap_union_bound(mean, cov, obstacles)
        assert cb.largest - 1e-7 <= U <= cb.bound + 1e-7
        assert cb.bound <= cb.summed + 1e-12
        assert abs(cb.summed - cb.r.sum()) < 1e-12 and abs(cb.largest - cb.r.max()) < 1e-12
        if cb.exact:
            n_exact += 1
            assert abs(cb.bound - U) < 1e-7
        ratios.append(cb.bound / U)
    assert n_exact >= 30  # every slab layout, and some random ones
    assert np.median(ratios) < 1.2


@pytest.mark.slow
def test_decide_union_agrees_with_sdp():
    rng = np.random.default_rng(10)
    methods = {}
    for case in range(1200):
        mean, cov, obstacles, _ = random_layout(rng, 2 + case % 4, spread=2.5, walls=case % 4 == 0)
        if case % 50 == 0:
            R, b = obstacles[0]
            obstacles[0] = (R, b + np.abs(R @ mean - b) + 0.1)  # mean inside
        U = un.union_sdp(mean, cov, obstacles).value
        alpha = min(U * np.exp(rng.uniform(-0.5, 0.5)), 0.999)  # near U: every test gets to decide
        dec = un.decide_union(mean, cov, obstacles, alpha)
        methods[dec.method] = methods.get(dec.method, 0) + 1
        if abs(U - alpha) > 1e-6:
            assert dec.feasible == (U <= alpha), (dec, U, alpha)
        if dec.method in ("sdp", "slab", "inside"):
            assert abs(dec.value - U) < 1e-7
        elif dec.method == "single":
            assert dec.value > alpha and dec.value <= U + 1e-7
        else:
            assert dec.value <= alpha and dec.value >= U - 1e-7
    assert set(methods) == {"inside", "single", "summed", "slab", "cheap", "sdp"}, methods


def test_solver_status_names():
    """Clarabel's enum members map to their names (what results store); a solve that ends early
    is not ``solved`` and its decision falls back to the cheap bound."""
    import clarabel

    S = clarabel.SolverStatus
    assert un.solver_status_name(S.Solved) == "Solved"
    assert un.solver_status_name(S.AlmostSolved) == "AlmostSolved"
    assert un.solver_status_name(S.MaxIterations) == "MaxIterations"
    assert un.solver_status_name(S.PrimalInfeasible) == "PrimalInfeasible"
    assert un.solver_status_name(S.CallbackTerminated) == "CallbackTerminated"
    assert set(un.SOLVED_STATUSES) == {un.solver_status_name(S.Solved), un.solver_status_name(S.AlmostSolved)}
    rng = np.random.default_rng(3)
    mean, cov, obstacles, _ = random_layout(rng, 3, mean=rng.standard_normal(2))
    sol = un.union_sdp(mean, cov, obstacles)
    assert sol.status == "Solved" and sol.solved and isinstance(sol.status, str)
    assert not un.union_sdp(mean + 100.0, cov, obstacles + [(np.eye(2), mean + 101.0)]).solved  # inside


def test_a_failed_solve_is_named_and_refused(monkeypatch):
    settings = un._settings

    def one_iteration(tol):
        s = settings(tol)
        s.max_iter = 1
        return s

    monkeypatch.setattr(un.sdp, "_settings", one_iteration)
    rng = np.random.default_rng(3)
    mean, cov, obstacles, _ = random_layout(rng, 3, mean=rng.standard_normal(2))
    sol = un.union_sdp(mean, cov, obstacles)
    assert sol.status == "MaxIterations" and not sol.solved
    prep = un.PreparedUnionSDP(obstacles, 2)
    assert prep.solve(mean, cov).status == "MaxIterations"
    # The early stop (alpha given) that cannot run to a decision ends the same way (Clarabel's:
    # with numba the compiled solver, tried first, proves this decision; tests/test_union_ipm.py).
    if prep.compiled:
        assert prep.solve(mean, cov, alpha=0.5).status == "Certified"
    prep.compiled = False
    assert prep.solve(mean, cov, alpha=0.5).status == "MaxIterations"
    # decide_union refuses a step whose SDP failed, with the cheap bound as its value, even where
    # the solved SDP accepts it (alpha between U and the cheap bound).
    cb = un.cheap_union_bound(mean, cov, obstacles)
    alpha = 0.1785
    assert cb.largest < alpha < cb.summed and cb.bound > alpha and not cb.exact
    monkeypatch.setattr(un.sdp, "_settings", settings)
    assert un.decide_union(mean, cov, obstacles, alpha) == un.UnionDecision(
        feasible=True, value=pytest.approx(0.17823, abs=1e-5), method="sdp")
    monkeypatch.setattr(un.sdp, "_settings", one_iteration)
    dec = un.decide_union(mean, cov, obstacles, alpha)
    assert dec == un.UnionDecision(feasible=False, value=cb.bound, method="cheap")


# --------------------------------------------------------------------------------------------------
# joint space (estimated obstacles)
# --------------------------------------------------------------------------------------------------


def test_one_estimated_obstacle_is_2d_marshall_olkin():
    rng = np.random.default_rng(11)
    for _ in range(6):
        mean, cov, obstacles, rel_mean, rel_cov, verts, _ = joint_layout(rng, 0, 1)
        expected = un.polygon_bounds_2d(rel_mean, rel_cov, pad(verts, 9))[0]
        d = cvxpy_mahalanobis(rel_mean[0], rel_cov[0], obstacles[0][0][:, :2], obstacles[0][1])
        assert abs(expected - 1.0 / (1.0 + d**2)) < 1e-7
        sol = un.union_sdp(mean, cov, obstacles)
        assert sol.dim == 2 and abs(sol.value - expected) < 1e-7
        assert sol.M.shape == (5, 5)


def test_two_estimated_obstacles_vs_cvxpy():
    rng = np.random.default_rng(12)
    for n_known in (0, 2):
        mean, cov, obstacles, *_ = joint_layout(rng, n_known, 2)  # xi in R^6, c's correlated
        sol = un.union_sdp(mean, cov, obstacles)
        assert abs(sol.value - cvxpy_union(mean, cov, obstacles)) < 1e-6
        cb = un.cheap_union_bound(mean, cov, obstacles)
        assert cb.largest - 1e-7 <= sol.value <= cb.bound + 1e-7 <= cb.summed + 1e-7


# --------------------------------------------------------------------------------------------------
# compiled screen
# --------------------------------------------------------------------------------------------------


def _reference_code(cb, alpha):
    if cb.largest > alpha:
        return 0
    if cb.summed <= alpha or cb.exact or cb.bound <= alpha:
        return 1
    return -1


@pytest.mark.slow
def test_screen_matches_numpy_reference():
    rng = np.random.default_rng(13)
    seen = set()
    for case in range(2000):
        n_known, n_est = [(4, 0), (3, 1), (2, 2), (1, 0), (3, 0)][case % 5]
        mean, cov, obstacles, rel_mean, rel_cov, verts, frame = joint_layout(rng, n_known, n_est)
        q, W = un.whiten_polygons_2d(rel_mean, rel_cov, pad(verts, 10))
        cb = un.cheap_union_bound(mean, cov, obstacles)
        alpha = rng.uniform(0.8 * cb.largest, 1.1 * cb.summed)
        r, summed, cheap, exact, code = un.fast_union_screen(q, W, frame, alpha)
        np.testing.assert_allclose(r, cb.r, rtol=0, atol=1e-10)
        assert abs(summed - cb.summed) < 1e-10
        assert abs(cheap - cb.bound) < 1e-9
        assert exact == cb.exact
        assert code == _reference_code(cb, alpha)
        seen.add(code)
        if case % 40 == 0:  # the plain-Python twin gives the same numbers
            r2, s2, c2, e2, k2 = un.union_screen_python(q, W, frame, alpha)
            assert np.array_equal(r2, r) and (s2, c2, e2, k2) == (summed, cheap, exact, code)
    assert seen == {-1, 0, 1}


def test_screen_slab_and_inside():
    rng = np.random.default_rng(14)
    for _ in range(50):
        mean, cov, obstacles = _slab_layout(rng)
        verts = []
        for R, b in obstacles:
            # vertices of the H-representation, by pairwise intersection
            pts = []
            for i in range(len(b)):
                for j in range(i + 1, len(b)):
                    A = R[[i, j]]
                    if abs(np.linalg.det(A)) > 1e-12:
                        x = np.linalg.solve(A, b[[i, j]])
                        if np.all(R @ x <= b + 1e-9):
                            pts.append(x)
            pts = np.array(pts)
            verts.append(pts[ConvexHull(pts).vertices])
        q, W = un.whiten_polygons_2d(mean, cov, pad(verts, 6))
        frame = np.zeros(3, dtype=np.int64)
        r, summed, cheap, exact, code = un.fast_union_screen(q, W, frame, 0.99)
        assert exact and abs(cheap - un.union_sdp(mean, cov, obstacles).value) < 1e-7
        # move the mean into the first polygon
        q_in = np.repeat(W[0].mean(axis=0)[None, :], 3, axis=0)
        r, summed, cheap, exact, code = un.fast_union_screen(q_in, W, frame, 0.5)
        assert r[0] == 1.0 and cheap == 1.0 and code == 0
    # a degenerate polygon (a segment) on the line through the mean, but away from it
    seg = np.array([[[1.0, 0.0], [2.0, 0.0], [2.0, 0.0]]])
    r, summed, cheap, exact, code = un.fast_union_screen(np.zeros((1, 2)), seg, np.zeros(1), 0.1)
    assert abs(r[0] - 0.5) < 1e-15 and code == 0
    assert abs(un.polygon_bounds_2d(np.zeros(2), np.eye(2), seg)[0] - 0.5) < 1e-15
    none = un.fast_union_screen(np.zeros((0, 2)), np.zeros((0, 3, 2)), np.zeros(0), 0.1)
    r, summed, cheap, exact, code = none
    assert summed == 0.0 and cheap == 0.0 and exact and code == 1


def test_prepared_sdp_equals_union_sdp():
    """The planner's prepared solver does the general solver's computation (to rounding), for
    random layouts with walls, steps inside an obstacle, singular covariances on the span, extra
    coordinates no obstacle uses, and degenerate obstacle sets (handed to the general path)."""
    rng = np.random.default_rng(11)
    for case in range(12):
        mean, cov, obstacles, _ = random_layout(rng, 2 + case % 4, walls=case % 3)
        if case % 4 == 3:  # a third coordinate no obstacle uses
            mean = np.append(mean, 3.0)
            c3 = np.zeros((3, 3))
            c3[:2, :2] = cov
            c3[2, 2] = 0.5
            cov = c3
            obstacles = [(np.hstack([R, np.zeros((len(b), 1))]), b) for R, b in obstacles]
        prep = un.PreparedUnionSDP(obstacles, mean.size)
        for j in range(4):
            m = mean + (0.3 * rng.standard_normal(mean.size) if j else 0.0)
            c = cov if j != 2 else np.outer(cov[0], cov[0]) / cov[0, 0]  # rank one on the span
            a, b = un.union_sdp(m, c, obstacles), prep.solve(m, c)
            assert a.status == b.status and a.dim == b.dim
            assert b.value == pytest.approx(a.value, abs=1e-12)
            np.testing.assert_allclose(b.M, a.M, atol=1e-9 * max(1.0, np.abs(a.M).max()))
            for x, y in zip(a.tau, b.tau, strict=True):
                np.testing.assert_allclose(y, x, atol=1e-9 * max(1.0, np.abs(x).max()))
    R, b = obstacles[0]
    inside = [(R[:, :2] if R.shape[1] > 2 else R, np.full(len(b), 1e3))]
    assert un.PreparedUnionSDP(inside, 2).solve(np.zeros(2), np.eye(2)).status == "inside"
    assert un.PreparedUnionSDP([], 2).solve(np.zeros(2), np.eye(2)).value == 0.0
