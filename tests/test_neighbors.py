"""KD-tree + buffer index against brute force, with insertions and moves."""

from __future__ import annotations

import numpy as np
import pytest

from ofdr.planning.neighbors import NeighborIndex


def test_index_matches_brute_force_under_adds_and_moves():
    rng = np.random.default_rng(0)
    idx = NeighborIndex(4, min_buffer=16, brute_max=0)
    pts = np.zeros((0, 4))
    for step in range(1500):
        p = rng.normal(size=4)
        idx.add(step, p)
        pts = np.vstack([pts, p])
        if step > 10 and rng.random() < 0.3:
            j = int(rng.integers(0, step))
            pts[j] = rng.normal(size=4)
            idx.move(j, pts[j])
        if step % 37 == 0:
            q = rng.normal(size=4)
            d = np.linalg.norm(pts - q, axis=1)
            assert idx.nearest(q) == int(np.argmin(d))
            r = 0.8
            np.testing.assert_array_equal(idx.within(q, r), np.flatnonzero(d <= r))
            k = 7
            np.testing.assert_array_equal(np.sort(idx.k_nearest(q, k)), np.sort(np.argsort(d)[:k]))
    assert idx.rebuilds > 3, "the test must exercise the KD-tree, not only the buffer"


def test_brute_force_and_kd_paths_agree():
    rng = np.random.default_rng(1)
    brute = NeighborIndex(2, brute_max=10**9)
    kd = NeighborIndex(2, min_buffer=8, brute_max=50)
    for i in range(800):
        p = rng.uniform(size=2)
        brute.add(i, p)
        kd.add(i, p)
        if i > 5 and i % 3 == 0:
            j = int(rng.integers(0, i))
            p = rng.uniform(size=2)
            brute.move(j, p)
            kd.move(j, p)
    for _ in range(50):
        q = rng.uniform(size=2)
        assert brute.nearest(q) == kd.nearest(q)
        np.testing.assert_array_equal(brute.within(q, 0.1), kd.within(q, 0.1))
        np.testing.assert_array_equal(brute.k_nearest(q, 9), kd.k_nearest(q, 9))
    assert kd.rebuilds > 0 and brute.rebuilds == 0


# --------------------------------------------------------------------------- the compiled loop's grid
def _metric_case(rng, kind: str):
    """A metric (coords = x @ M, positions = x[:2]) and the grid's position scale for it."""
    from ofdr.planning.grid import position_scale

    if kind == "euclidean":
        return np.eye(2), 1.0, 2
    A = rng.normal(size=(4, 4))
    P = A @ A.T + 0.5 * np.eye(4)
    w, U = np.linalg.eigh(P)
    return U * np.sqrt(w), position_scale(P, (0, 1)), 4



@pytest.mark.parametrize("kind", ["euclidean", "lqr"])
def test_grid_matches_brute_force_under_adds_moves_and_rebuilds(kind):
    """Nearest, radius and k-nearest queries equal a brute-force scan of the metric distances,
    with points added, moved (also outside the grid's box) and the grid re-sized as it grows."""
    from ofdr.planning.grid import GridIndex

    rng = np.random.default_rng(3 if kind == "lqr" else 4)
    M, scale, dim = _metric_case(rng, kind)
    assert scale > 0
    bounds = (-1.0, 1.5, -0.5, 2.0)
    grid = GridIndex(dim, bounds, scale, capacity=4)
    X = np.zeros((0, dim))

    def state(pos):
        x = np.zeros(dim)
        x[:2] = pos
        if dim > 2:
            x[2:] = rng.normal(0, 0.3, dim - 2)
        return x

    for i in range(1200):
        inside = rng.random() > 0.02
        pos = rng.uniform([-1, -0.5], [1.5, 2.0]) if inside else rng.uniform(-3, 4, 2)
        x = state(pos)
        grid.add(i, x @ M, x[:2])
        X = np.vstack([X, x])
        if i > 5 and rng.random() < 0.3:
            j = int(rng.integers(0, i))
            X[j] = state(rng.uniform([-1, -0.5], [1.5, 2.0]))
            grid.move(j, X[j] @ M, X[j, :2])
        if i % 23 == 0:
            qpos = rng.uniform([-1.2, -0.7], [1.7, 2.2])  # also a little outside the box
            q = np.zeros(dim)
            q[:2] = qpos
            d = np.linalg.norm(X @ M - q @ M, axis=1)
            assert grid.nearest(q @ M, qpos) == int(np.argmin(d))
            for r in (0.05, 0.4, 2.0, np.inf):
                np.testing.assert_array_equal(grid.within(q @ M, qpos, r), np.flatnonzero(d <= r))
            for k in (1, 7, 40):
                want = np.argsort(d, kind="stable")[:k]
                np.testing.assert_array_equal(grid.k_nearest(q @ M, qpos, k), want)
    assert grid.rebuilds >= 4, "the test must exercise re-sizing"
    assert grid.arrays.head[-1] >= 0, "and points outside the box"


def test_grid_position_scale_is_a_lower_bound_of_the_metric():
    """sqrt(xᵀPx) >= scale · |position of x| for every x (the grid's pruning rule)."""
    from ofdr.planning.grid import position_scale

    rng = np.random.default_rng(5)
    for _ in range(20):
        A = rng.normal(size=(4, 4))
        P = A @ A.T + 0.1 * np.eye(4)
        s = position_scale(P, (0, 1))
        x = rng.normal(size=(2000, 4))
        lhs = np.sqrt(np.einsum("ni,ij,nj->n", x, P, x))
        assert np.all(lhs >= s * np.linalg.norm(x[:, :2], axis=1) - 1e-12)
        # and it is tight: the minimising velocity attains it
        w, V = np.linalg.eigh(P[:2, :2] - P[:2, 2:] @ np.linalg.solve(P[2:, 2:], P[2:, :2]))
        p = V[:, 0]
        v = -np.linalg.solve(P[2:, 2:], P[2:, :2] @ p)
        xs = np.concatenate([p, v])
        assert np.sqrt(xs @ P @ xs) == pytest.approx(s, rel=1e-6)
    assert position_scale(np.diag([1.0, 1.0, 0.0, 0.0]), (0, 1)) == pytest.approx(1.0, rel=1e-6)
    assert position_scale(np.diag([0.0, 1.0, 1.0, 1.0]), (0, 1)) == 0.0


def test_grid_with_a_tiny_scale_still_finds_every_point():
    """A scale so small that r / scale overflows an integer: the query covers every cell."""
    from ofdr.planning.grid import GridIndex, position_scale

    rng = np.random.default_rng(7)
    for scale in (1e-200, 1e-12):
        grid = GridIndex(2, (-1.0, 1.0, -1.0, 1.0), scale)
        pts = rng.uniform(-1, 1, (50, 2))
        for i, p in enumerate(pts):
            grid.add(i, p * scale, p)
        q = np.array([0.1, -0.2])
        d = np.linalg.norm(pts * scale - q * scale, axis=1)
        np.testing.assert_array_equal(grid.within(q * scale, q, 1.0), np.flatnonzero(d <= 1.0))
        assert grid.nearest(q * scale, q) == int(np.argmin(d))
    # an eigenvalue at rounding level of P is no bound: scan everything
    assert position_scale(np.diag([1e-20, 1e-20, 1.0, 1.0]), (0, 1)) == 0.0
