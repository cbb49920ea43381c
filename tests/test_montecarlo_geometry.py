"""The geometry the Monte Carlo attack uses: nearest boundary points,
against brute force on random polygons, and the attack's distance against a brute-force
Mahalanobis distance."""

from __future__ import annotations

import numpy as np

from ofdr.problem.geometry import (
    ConvexPolygon,
    nearest_boundary_point,
    pad_polygons,
    whiten_polygons,
)


def random_polygon(rng: np.random.Generator, k: int) -> ConvexPolygon:
    """A random convex polygon with ``k`` vertices (points on a random ellipse, sorted by angle)."""
    while True:
        ang = np.sort(rng.uniform(0, 2 * np.pi, k))
        if np.min(np.diff(np.concatenate([ang, ang[:1] + 2 * np.pi]))) < 0.05:
            continue
        a, b = rng.uniform(0.3, 2.0, 2)
        rot = rng.uniform(0, np.pi)
        R = np.array([[np.cos(rot), -np.sin(rot)], [np.sin(rot), np.cos(rot)]])
        v = (np.stack([a * np.cos(ang), b * np.sin(ang)], axis=1) @ R.T) + rng.uniform(-3, 3, 2)
        try:
            return ConvexPolygon.from_vertices(v)
        except Exception:
            continue


def brute_nearest(q: np.ndarray, verts: np.ndarray, n: int = 4000) -> tuple[np.ndarray, float]:
    """Nearest boundary point by dense sampling of every edge (and the vertices themselves)."""
    a, b = verts, np.roll(verts, -1, axis=0)
    t = np.linspace(0, 1, n)[None, :, None]
    pts = (a[:, None] + t * (b - a)[:, None]).reshape(-1, 2)
    d = np.linalg.norm(pts - q, axis=1)
    j = int(np.argmin(d))
    return pts[j], float(d[j])


def test_nearest_boundary_point_matches_brute_force_on_random_polygons():
    rng = np.random.default_rng(0)
    for _ in range(60):
        poly = random_polygon(rng, int(rng.integers(3, 9)))
        q = rng.uniform(-6, 6, (5, 2))
        q[0] = poly.vertices.mean(axis=0)  # one inside: nearest point of the boundary, too
        pt, dist = nearest_boundary_point(q, poly.vertices)
        assert pt.shape == (5, 2) and dist.shape == (5,)
        for j in range(5):
            bp, bd = brute_nearest(q[j], poly.vertices)
            # The exact point is never farther than the best sample, and close to it.
            assert dist[j] <= bd + 1e-12
            assert bd - dist[j] < 2e-3
            np.testing.assert_allclose(np.linalg.norm(pt[j] - q[j]), dist[j], rtol=1e-12, atol=1e-12)
            # It lies on the boundary: on some edge's line within the polygon.
            assert poly.contains(pt[j], tol=1e-9)
            assert np.min(np.abs(poly.normals @ pt[j] - poly.offsets)) < 1e-9


def test_nearest_boundary_point_broadcasts_over_padded_polygons():
    rng = np.random.default_rng(1)
    polys = [random_polygon(rng, k) for k in (3, 6, 4)]
    verts, _, _ = pad_polygons(polys)  # (3, 6, 2), last vertex repeated
    q = rng.uniform(-5, 5, (7, 3, 2))
    pt, dist = nearest_boundary_point(q, verts)
    assert pt.shape == (7, 3, 2) and dist.shape == (7, 3)
    for i, poly in enumerate(polys):
        p1, d1 = nearest_boundary_point(q[:, i], poly.vertices)
        np.testing.assert_allclose(dist[:, i], d1, rtol=1e-14)
        np.testing.assert_allclose(pt[:, i], p1, rtol=1e-14, atol=1e-14)


def test_whitened_distance_is_the_brute_force_mahalanobis_distance():
    """What the worst-case attack minimises: whiten (the planner's whitening), then nearest point."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        poly = random_polygon(rng, int(rng.integers(3, 7)))
        verts, normals, offsets = pad_polygons([poly])
        L = rng.normal(size=(2, 2))
        cov = L @ L.T + 0.05 * np.eye(2)
        mu = rng.uniform(-6, 6, 2)
        while poly.contains(mu):
            mu = rng.uniform(-6, 6, 2)
        Wh, vw, _, _ = whiten_polygons(cov[None], verts, normals, offsets)
        _, d = nearest_boundary_point(Wh[0] @ mu, vw[0])
        a, b = poly.vertices, np.roll(poly.vertices, -1, axis=0)
        t = np.linspace(0, 1, 20000)[None, :, None]
        pts = (a[:, None] + t * (b - a)[:, None]).reshape(-1, 2) - mu
        brute = np.sqrt(np.min(np.einsum("ni,ij,nj->n", pts, np.linalg.inv(cov), pts)))
        assert float(d) <= brute * (1 + 1e-9)
        assert brute - float(d) < 1e-3 * max(1.0, brute)
