"""The Monte Carlo's bucketed inside test (``ofdr.montecarlo.inside``) against the full face test and
against box geometry: the same counts and the same union event, for a map's pieces alone and with an
estimated obstacle among them, with positions on piece edges and corners, outside the map, and NaN."""

from __future__ import annotations

import numpy as np
import pytest

import ofdr
from ofdr.montecarlo import inside as inside_mod
from ofdr.montecarlo.inside import InsideTest
from ofdr.problem.geometry import ConvexPolygon
from ofdr.problem.model import StateModel
from ofdr.problem.scenario import Obstacle


def _test_of(sc: ofdr.Scenario, bucketed: bool, monkeypatch: pytest.MonkeyPatch) -> InsideTest:
    m = StateModel.from_scenario(sc)
    n_obs, F, nz = m.face_rows.shape
    rows = m.face_rows.transpose(1, 0, 2).reshape(F * n_obs, nz)
    offsets = m.face_offsets.T.reshape(-1)
    known = np.array([zi is None for zi in m.obstacle_z_index])
    with monkeypatch.context() as mp:
        if not bucketed:
            mp.setattr(inside_mod, "BUCKET_MIN_OBSTACLES", 10**9)
        test = InsideTest(rows, offsets, n_obs, m.vertices, known)
    assert test.bucketed == bucketed
    return test


def _states(sc: ofdr.Scenario, nz: int, rng: np.random.Generator) -> np.ndarray:
    """Uniform positions over (and a little beyond) the workspace, every piece's corners and edge
    midpoints exactly, and a NaN column; other state entries random."""
    ws = sc.workspace.vertices
    lo, hi = ws.min(axis=0) - 0.5, ws.max(axis=0) + 0.5
    pts = [rng.uniform(lo, hi, (20_000, 2))]
    for ob in sc.obstacles:
        v = ob.shape.vertices
        pts += [v, 0.5 * (v + np.roll(v, -1, axis=0))]
    pos = np.concatenate(pts + [np.full((1, 2), np.nan)]).T
    z = rng.normal(size=(nz, pos.shape[1]))
    z[list(sc.robot.position_index)] = pos
    return z


@pytest.mark.parametrize("estimated", [False, True])
def test_bucketed_inside_test_equals_the_full_one(monkeypatch, estimated):
    sc = ofdr.scenarios.get("office")
    if estimated:
        cart = Obstacle(ConvexPolygon.box(-0.2, 0.2, -0.2, 0.2), "cart", kind="estimated", motion="static",
                        mean=np.array([6.0, 4.0]), cov=0.03**2 * np.eye(2), sensor="relative",
                        sensor_cov=0.02**2 * np.eye(2))
        sc = sc.replace(obstacles=sc.obstacles + (cart,))
    fast, full = _test_of(sc, True, monkeypatch), _test_of(sc, False, monkeypatch)
    nz = StateModel.from_scenario(sc).nz
    z = _states(sc, nz, np.random.default_rng(3))
    if estimated:  # put the cart's estimated position at the robot's for a share of the columns
        zi = StateModel.from_scenario(sc).obstacle_z_index[-1]
        z[list(zi), ::7] = z[list(sc.robot.position_index), ::7]
    pos = z[list(sc.robot.position_index)]
    c1, a1 = fast(z, pos)
    c2, a2 = full(z, pos)
    np.testing.assert_array_equal(c1, c2)
    np.testing.assert_array_equal(a1, a2)
    assert c1.sum() > 1000 and a1.sum() > 1000  # the points do hit pieces (on edges included)
    if estimated:
        assert c1[-1] > 0


def test_inside_test_against_box_geometry(monkeypatch):
    """The office's pieces are boxes: inside ⇔ xmin <= x <= xmax and ymin <= y <= ymax (closed)."""
    sc = ofdr.scenarios.get("office")
    fast = _test_of(sc, True, monkeypatch)
    m = StateModel.from_scenario(sc)
    z = _states(sc, m.nz, np.random.default_rng(4))
    pos = z[list(sc.robot.position_index)]
    counts, any_in = fast(z, pos)
    boxes = np.array([[*ob.shape.vertices.min(axis=0), *ob.shape.vertices.max(axis=0)]
                      for ob in sc.obstacles])
    x, y = pos[0][:, None], pos[1][:, None]
    geo = (boxes[:, 0] <= x) & (x <= boxes[:, 2]) & (boxes[:, 1] <= y) & (y <= boxes[:, 3])
    np.testing.assert_array_equal(counts, geo.sum(axis=0))
    np.testing.assert_array_equal(any_in, geo.any(axis=1))
    assert not any_in[-1]  # the NaN column


def test_few_obstacles_are_tested_in_full(monkeypatch):
    assert not _test_of(ofdr.scenarios.get("paper"), False, monkeypatch).bucketed
