"""Risk bounds, tightening and the geometric kernels against closed forms and brute force."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import norm

from ofdr.options import PlannerOptions
from ofdr.planning.planner import Planner
from ofdr.problem.geometry import ConvexPolygon, segment_hits_halfspaces, segment_polygon_distance
from ofdr.risk.bounds import risk_from_distance, tightening


def test_tightening_closed_form_and_order():
    alphas = np.linspace(0.001, 0.5, 200)
    np.testing.assert_allclose(tightening("dr", 0.05), np.sqrt(0.95 / 0.05))
    np.testing.assert_allclose(tightening("cc", 0.05), norm.ppf(0.95))
    for mode in ("cc", "dr"):
        k = tightening(mode, alphas)
        assert np.all(np.diff(k) < 0), "tightening must grow as alpha shrinks"
    det, cc, dr = (tightening(m, alphas[:-1]) for m in ("det", "cc", "dr"))
    assert np.all(det < cc) and np.all(cc < dr)


def test_risk_is_inverse_of_tightening():
    for mode in ("cc", "dr"):
        for a in (0.01, 0.05, 0.2, 0.5):
            np.testing.assert_allclose(risk_from_distance(mode, tightening(mode, a)), a, rtol=1e-10)
    np.testing.assert_allclose(risk_from_distance("dr", np.array([1.0, 3.0, -1.0])), [0.5, 0.1, 1.0])
    np.testing.assert_allclose(risk_from_distance("det", np.array([0.1, -0.1])), [0.0, 1.0])


def _brute_mahalanobis(poly: ConvexPolygon, mu, cov, n=20000):
    """Min Mahalanobis distance from mu to the polygon by dense sampling of its boundary."""
    v = poly.vertices
    pts = []
    for k in range(len(v)):
        a, b = v[k], v[(k + 1) % len(v)]
        t = np.linspace(0, 1, n // len(v))[:, None]
        pts.append(a + t * (b - a))
    pts = np.concatenate(pts)
    d = pts - mu
    Si = np.linalg.inv(cov)
    return np.sqrt(np.min(np.einsum("ni,ij,nj->n", d, Si, d)))


def test_polytope_bound_is_exact_and_below_face_bound(one_obstacle):
    pl_face = Planner(one_obstacle, PlannerOptions(mode="dr"))
    pl_poly = Planner(one_obstacle, PlannerOptions(mode="dr", risk_bound="polytope"))
    pl_poly.propagator.covariances.ensure(20)
    pl_face.propagator.covariances.ensure(20)
    poly = one_obstacle.obstacles[0].shape
    rng = np.random.default_rng(5)
    for _ in range(40):
        tau = int(rng.integers(0, 20))
        mu = rng.uniform([-1, -0.2], [1, 1.8])
        if poly.contains(mu):
            continue
        m = np.r_[mu, 0.0, 0.0]
        r_poly = pl_poly.checker.point_risk(m[None], np.array([tau]))[0, 0]
        r_face = pl_face.checker.point_risk(m[None], np.array([tau]))[0, 0]
        cov = pl_poly.propagator.store.true_cov(tau)[:2, :2]
        dC = _brute_mahalanobis(poly, mu, cov)
        np.testing.assert_allclose(r_poly, 1 / (1 + dC**2), rtol=2e-3)
        assert r_poly <= r_face + 1e-12


def test_segment_test_against_dense_sampling():
    rng = np.random.default_rng(7)
    poly = ConvexPolygon.from_vertices([[0, 0], [1, 0], [1.3, 0.8], [0.2, 1.0]])
    lam = np.linspace(0, 1, 4001)
    checked = 0
    for _ in range(400):
        p0, p1 = rng.uniform(-1, 2, size=(2, 2))
        margin = rng.uniform(0, 0.3, size=4)
        s0 = poly.normals @ p0 - poly.offsets
        s1 = poly.normals @ p1 - poly.offsets
        pts = p0 + lam[:, None] * (p1 - p0)
        s = pts @ poly.normals.T - poly.offsets
        sampled = np.any(np.all(s < margin, axis=1))
        robust = np.any(np.all(s < margin - 1e-3, axis=1)) == np.any(np.all(s < margin + 1e-3, axis=1))
        if robust:
            assert segment_hits_halfspaces(s0, s1, margin) == sampled
            checked += 1
    assert checked > 300


@pytest.mark.slow
def test_segment_polygon_distance_against_dense_sampling():
    rng = np.random.default_rng(8)
    poly = ConvexPolygon.from_vertices([[0, 0], [1, 0], [1.3, 0.8], [0.2, 1.0]])
    v = poly.vertices
    boundary = np.concatenate([v[k] + np.linspace(0, 1, 800)[:, None] * (v[(k + 1) % 4] - v[k])
                               for k in range(4)])
    lam = np.linspace(0, 1, 800)[:, None]
    for _ in range(60):
        p0, p1 = rng.uniform(-1, 2, size=(2, 2))
        d = segment_polygon_distance(p0, p1, v, poly.normals, poly.offsets)
        seg = p0 + lam * (p1 - p0)
        if np.any(poly.contains(seg)):
            assert d == 0.0
            continue
        brute = np.min(np.linalg.norm(seg[:, None] - boundary[None], axis=-1))
        assert abs(d - brute) < 5e-3


@pytest.mark.parametrize("alloc", ["optimal", "uniform", "per-obstacle"])
def test_feasible_sets_are_nested_det_cc_dr(paper, alloc):
    """An edge feasible under dr is feasible under cc, and one feasible under cc under det."""
    pls = {m: Planner(paper.replace(root="measured"),
                      PlannerOptions(mode=m, risk_allocation=alloc, risk_bound="face"))
           for m in ("det", "cc", "dr")}
    rng = np.random.default_rng(11)
    n = 400
    starts = np.c_[rng.uniform([-1.2, -0.1], [1.2, 2.1], size=(n, 2)), rng.normal(0, 0.3, (n, 2))]
    targets = starts[:, :2] + rng.uniform(-0.2, 0.2, size=(n, 2))
    depth = rng.integers(0, 6, size=n)
    feas = {m: pl.steer_and_check(starts, depth * pl.T, targets)[1].feasible for m, pl in pls.items()}
    assert np.all(feas["det"] >= feas["cc"]) and np.all(feas["cc"] >= feas["dr"])
    assert feas["dr"].sum() > 0 and feas["det"].sum() > feas["dr"].sum()


def test_edge_through_obstacle_is_infeasible_in_every_mode(one_obstacle):
    for mode in ("det", "cc", "dr"):
        pl = Planner(one_obstacle, PlannerOptions(mode=mode))
        # Fast pass straight through the obstacle: endpoints on either side, segment crosses it.
        start = np.array([[-0.1, 0.4, 0.0, 3.0]])
        _, chk = pl.steer_and_check(start, np.array([2 * pl.T]), np.array([[-0.1, 1.1]]))
        assert not chk.feasible[0]
        assert not chk.segment_ok[0].all() or not chk.step_ok[0].all()


def test_optimal_allocation_risk_sum_within_alpha(paper):
    pl = Planner(paper, PlannerOptions(mode="cc"))
    rng = np.random.default_rng(3)
    starts = np.c_[rng.uniform([-1.2, -0.1], [1.2, 2.1], size=(300, 2)), np.zeros((300, 2))]
    _, chk = pl.steer_and_check(starts, np.full(300, 3 * pl.T), starts[:, :2] + 0.1)
    ok = chk.feasible
    assert ok.any()
    assert np.all(chk.risk[ok].sum(axis=-1) <= 0.05 + 1e-12)
