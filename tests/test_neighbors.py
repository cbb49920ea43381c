"""KD-tree + buffer index against brute force, with insertions and moves."""

from __future__ import annotations

import numpy as np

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
