"""Maps in scenarios: the ``[map]`` table, ``Scenario.with_map``, the built-in office, mistakes as one
line, figures with the map under the plan, and result files that keep the map's pieces and hash."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import ofdr
from ofdr.errors import ScenarioError
from ofdr.problem import maps
from ofdr.problem.files import dump_scenario_toml, load_scenario_file, scenario_from_dict

ROOT = Path(__file__).resolve().parent.parent
OFFICE_YAML = ROOT / "examples" / "maps" / "office.yaml"


def _scenario_text(map_table: str, start=(1.0, 1.0), goal=(10.7, 11.3, 6.7, 7.3), workspace: str = "") -> str:
    """A paper-robot scenario whose obstacles come from a map."""
    base = dump_scenario_toml(ofdr.scenarios.paper())
    head, _, _ = base.partition("[workspace]")
    head = head.replace("mean = [0.0, 0.0, 0.0, 0.0]", f"mean = [{start[0]}, {start[1]}, 0.0, 0.0]")
    return (head + workspace + f"[goal]\nbox = [{goal[0]}, {goal[1]}, {goal[2]}, {goal[3]}]\n\n" + map_table)


def _write_grid(tmp_path: Path, occupied: np.ndarray, resolution=0.1, origin=(0.0, 0.0)) -> Path:
    grid = maps.grid_from_array(occupied, resolution, origin)
    return maps.write_map_yaml(grid, tmp_path / "map.yaml")


def test_map_file_in_a_scenario_gives_exact_pieces_and_the_workspace(tmp_path):
    f = tmp_path / "office.toml"
    f.write_text(_scenario_text(f'[map]\nfile = "{OFFICE_YAML}"\n'))
    sc = load_scenario_file(f)
    grid = maps.read_map_yaml(OFFICE_YAML)
    assert sc.map is not None and sc.map.kind == "occupancy" and sc.map.sha256 == grid.sha256
    assert sc.map.pieces == len(sc.obstacles) > 50
    assert [ob.name for ob in sc.obstacles[:3]] == ["map1", "map2", "map3"]
    assert sc.workspace.bounds == pytest.approx(grid.extent)
    # Rasterise the pieces back: exactly the occupied and unknown cells.
    mask = np.zeros(grid.occupied.shape, bool)
    ox, oy = grid.origin
    for ob in sc.obstacles:
        x0, x1, y0, y1 = ob.shape.bounds
        c0, c1 = round((x0 - ox) / grid.resolution), round((x1 - ox) / grid.resolution)
        r0, r1 = round((y0 - oy) / grid.resolution), round((y1 - oy) / grid.resolution)
        assert not mask[r0:r1, c0:c1].any(), "pieces overlap"
        mask[r0:r1, c0:c1] = True
    assert np.array_equal(mask, grid.occupied | grid.unknown)


def test_map_path_is_relative_to_the_scenario_file_and_unknown_free(tmp_path):
    occ = np.zeros((40, 60), int)
    occ[10:30, 20:22] = 100  # a wall
    occ[0:5, 50:60] = -1  # unknown corner
    occ[35, 5] = 100  # speckle
    _write_grid(tmp_path, occ)
    text = _scenario_text('[map]\nfile = "map.yaml"\nunknown = "free"\n', start=(0.5, 2.0),
                          goal=(4.5, 5.0, 2.0, 2.5))
    (tmp_path / "s.toml").write_text(text)
    sc = load_scenario_file(tmp_path / "s.toml")
    assert sc.map.unknown == "free" and sc.map.pieces == 2  # the wall and the speckle cell
    text = text.replace('unknown = "free"', 'unknown = "obstacle"')
    (tmp_path / "s.toml").write_text(text)
    assert load_scenario_file(tmp_path / "s.toml").map.pieces == 3
    speck = [ob for ob in load_scenario_file(tmp_path / "s.toml").obstacles if ob.shape.area < 0.011]
    assert len(speck) == 1 and speck[0].shape.bounds == pytest.approx((0.5, 0.6, 3.5, 3.6))


def test_geojson_polygons_with_a_hole(tmp_path):
    square = [[3, 3], [7, 3], [7, 6], [3, 6], [3, 3]]
    hole = [[4, 4], [6, 4], [6, 5], [4, 5], [4, 4]]
    geometry = {"type": "Polygon", "coordinates": [square, hole]}
    feature = {"type": "Feature", "properties": {}, "geometry": geometry}
    doc = {"type": "FeatureCollection", "features": [feature]}
    (tmp_path / "walls.geojson").write_text(json.dumps(doc))
    text = _scenario_text('[map]\ngeojson = "walls.geojson"\n', start=(1.0, 1.0), goal=(8.0, 9.0, 7.0, 8.0),
                          workspace="[workspace]\nbox = [0.0, 10.0, 0.0, 10.0]\n\n")
    (tmp_path / "g.toml").write_text(text)
    sc = load_scenario_file(tmp_path / "g.toml")
    assert sc.map.kind == "polygons" and sc.map.pieces >= 4
    assert sum(ob.shape.area for ob in sc.obstacles) == pytest.approx(12.0 - 2.0)
    assert sc.workspace.bounds == (0.0, 10.0, 0.0, 10.0)  # given, so kept


def test_with_map_in_the_library_from_an_array_and_from_shapely():
    from shapely.geometry import Polygon

    base = ofdr.scenarios.paper()
    occ = np.zeros((22, 24), bool)
    occ[5:8, 15:18] = True
    sc = base.replace(obstacles=()).with_map(maps.grid_from_array(occ, 0.1, (-1.2, -0.1)))
    assert sc.map.kind == "occupancy" and sc.map.source == "array" and sc.map.pieces == 1
    assert sc.obstacles[0].shape.bounds == pytest.approx((0.3, 0.6, 0.4, 0.7))
    ell = Polygon([(0.2, 0.5), (0.8, 0.5), (0.8, 0.7), (0.4, 0.7), (0.4, 1.2), (0.2, 1.2)])
    sc2 = base.replace(obstacles=()).with_map(ell, workspace="keep")
    assert sc2.map.kind == "polygons" and sc2.map.pieces == 2 and sc2.workspace == base.workspace
    assert sum(ob.shape.area for ob in sc2.obstacles) == pytest.approx(ell.area)
    # A second map replaces the first; the scenario's own obstacles stay.
    both = base.with_map(ell, workspace="keep")
    assert len(both.obstacles) == 2 + len(base.obstacles)
    again = both.with_map(maps.grid_from_array(occ, 0.1, (-1.2, -0.1)), workspace="keep")
    assert len(again.obstacles) == 1 + len(base.obstacles) and again.map.kind == "occupancy"


@pytest.mark.parametrize("table,expect", [
    ('[map]\nfile = "missing.yaml"\n', "missing.yaml"),
    ('[map]\nfile = "map.png"\n', "map.file: 'map.png' is not a map_server YAML"),
    ('[map]\ngeojson = "m.geojson"\nunknown = "free"\n', "map.unknown: applies to occupancy grids"),
    ('[map]\nfile = "map.yaml"\ngeojson = "m.geojson"\n', "map: give file (a map_server YAML) or geojson"),
    ('[map]\nunknown = "free"\n', 'map: give file = "map.yaml"'),
    ('[map]\nfile = "map.yaml"\nunknown = "maybe"\n', "map.unknown"),
    ('[map]\nfile = "map.yaml"\nsha256 = "ab"\n', "map.sha256: is part of a map record"),
    ('[map]\nfile = "map.yaml"\ncolour = 1\n', "map.colour"),
])
def test_map_mistakes_are_one_line_naming_the_key(tmp_path, table, expect):
    occ = np.zeros((40, 60), int)
    _write_grid(tmp_path, occ)
    (tmp_path / "s.toml").write_text(_scenario_text(table, start=(0.5, 2.0), goal=(4.5, 5.0, 2.0, 2.5)))
    with pytest.raises(ScenarioError) as e:
        load_scenario_file(tmp_path / "s.toml")
    msg = str(e.value)
    assert expect in msg and "\n" not in msg and str(tmp_path / "s.toml") in msg


def test_bad_map_files_and_placements(tmp_path):
    occ = np.zeros((40, 60), int)
    occ[15:25, 0:60] = 100  # a wall right across the room at y in [1.5, 2.5]
    yaml_path = _write_grid(tmp_path, occ)
    cases = {
        "start": (_scenario_text('[map]\nfile = "map.yaml"\n', start=(3.0, 2.0), goal=(4.5, 5.0, 3.0, 3.5)),
                  "start.mean: start position (3, 2) is in an occupied cell of the map (piece map"),
        "goal": (_scenario_text('[map]\nfile = "map.yaml"\n', start=(0.5, 0.5), goal=(1.0, 5.0, 1.6, 2.4)),
                 "goal: the goal region lies entirely in occupied cells of the map"),
        "outside": (_scenario_text('[map]\nfile = "map.yaml"\n', start=(0.5, 0.5), goal=(5.0, 7.0, 3.0, 3.5)),
                    "goal: the goal region must lie inside the workspace"),
    }
    for name, (text, expect) in cases.items():
        (tmp_path / f"{name}.toml").write_text(text)
        with pytest.raises(ScenarioError, match=None) as e:
            load_scenario_file(tmp_path / f"{name}.toml")
        assert expect in str(e.value), (name, str(e.value))
    yaml_path.write_text(yaml_path.read_text().replace("resolution: 0.1", "resolution: -1"))
    (tmp_path / "r.toml").write_text(cases["start"][0])
    with pytest.raises(ScenarioError, match="resolution"):
        load_scenario_file(tmp_path / "r.toml")


def test_cli_plans_on_a_map_file_and_refuses_a_bad_one_with_exit_2(tmp_path):
    occ = np.zeros((30, 40), int)
    occ[10:20, 18:20] = 100
    _write_grid(tmp_path, occ)
    (tmp_path / "s.toml").write_text(_scenario_text('[map]\nfile = "map.yaml"\n', start=(0.5, 1.5),
                                                    goal=(3.4, 3.8, 1.3, 1.7)))
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "ofdr", "plan", "--scenario", str(tmp_path / "s.toml"), "--iterations",
           "200", "--quiet", "--out", str(out)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=1200)
    assert p.returncode == 0, p.stderr
    doc = json.loads((out / "result.json").read_text())
    rec = doc["scenario"]["map"]
    assert rec["kind"] == "occupancy" and rec["pieces"] == 1 and len(rec["sha256"]) == 64
    assert doc["scenario"]["obstacles"][0]["name"] == "map1"
    # The result file is read back without the map file: its pieces are in it.
    (tmp_path / "map.pgm").unlink()
    from ofdr.results.schema import load_plan

    plan = load_plan(out / "result.json")
    assert plan.model.n_obstacles == 1 and plan.doc["scenario"]["map"] == rec
    again = scenario_from_dict(plan.doc["scenario"])  # the scenario too, from the record and pieces
    assert again.map is not None and again.map.sha256 == rec["sha256"] and again.obstacles[0].name == "map1"
    bad = tmp_path / "bad.toml"
    bad.write_text((tmp_path / "s.toml").read_text())
    p = subprocess.run(cmd[:5] + [str(bad)] + cmd[6:], capture_output=True, text=True, timeout=600)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "map.pgm" in p.stderr, p.stderr


def test_office_builtins(tmp_path):
    sc = ofdr.scenarios.get("office")
    assert sc.map is not None and sc.map.grid is not None and 80 <= sc.map.pieces <= 400
    assert sc.workspace.bounds == pytest.approx(maps.office_grid().extent)
    uni = ofdr.scenarios.get("office-unicycle")
    assert uni.map == sc.map and uni.robot.model == "unicycle"
    # The figure draws the grid under the pieces (one collection, no 100 labels).
    from ofdr.plotting import plan_figure

    res = ofdr.plan(sc, iterations=30)
    fig = plan_figure(res)
    ax = fig.axes[0]
    assert [im.get_gid() for im in ax.images] == ["map"]
    assert any(c.get_gid() == "obstacles" and len(c.get_paths()) == sc.map.pieces for c in ax.collections)
    assert not any((t.get_gid() or "").startswith("label:") for t in ax.texts)


def test_scenario_dict_round_trip_keeps_the_map_record():
    sc = ofdr.scenarios.get("office")
    again = scenario_from_dict(sc.to_dict())
    assert again.map == sc.map and again.map.grid is None
    assert again.to_dict() == sc.to_dict()


def test_the_example_office_file_is_the_builtin_office():
    """examples/maps/office.toml reads office.yaml (written by scripts/make_office_map.py): the same
    pieces, workspace, start, goal and planner defaults as the built-in office."""
    a = load_scenario_file(ROOT / "examples" / "maps" / "office.toml")
    b = ofdr.scenarios.get("office")
    assert len(a.obstacles) == len(b.obstacles)
    for x, y in zip(a.obstacles, b.obstacles, strict=True):
        assert np.array_equal(x.shape.vertices, y.shape.vertices) and x.name == y.name
    assert a.workspace.bounds == b.workspace.bounds and a.goal.bounds == b.goal.bounds
    assert np.array_equal(a.start_mean, b.start_mean) and a.planner == b.planner
    assert a.map.source.endswith("office.yaml") and a.map.pieces == b.map.pieces


def test_the_office_script_writes_the_example_files(tmp_path):
    p = subprocess.run([sys.executable, str(ROOT / "scripts" / "make_office_map.py"), "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    for name in ("office.yaml", "office.pgm"):
        assert (tmp_path / name).read_bytes() == (ROOT / "examples" / "maps" / name).read_bytes()


def test_a_partial_map_record_is_one_line_and_own_obstacles_named_map_stay(tmp_path):
    occ = np.zeros((40, 60), int)
    _write_grid(tmp_path, occ)
    (tmp_path / "s.toml").write_text(_scenario_text('[map]\nkind = "occupancy"\n', start=(0.5, 2.0),
                                                    goal=(4.5, 5.0, 2.0, 2.5),
                                                    workspace="[workspace]\nbox = [0.0, 6.0, 0.0, 4.0]\n\n"))
    with pytest.raises(ScenarioError, match="map.source: missing from the map record"):
        load_scenario_file(tmp_path / "s.toml")
    from shapely.geometry import box

    from ofdr.problem.geometry import ConvexPolygon
    from ofdr.problem.scenario import Obstacle

    base = ofdr.scenarios.paper()
    shelf = Obstacle(ConvexPolygon.box(-1.1, -0.9, 1.6, 1.8), "mapshelf")
    sc = base.replace(obstacles=base.obstacles + (shelf,))
    twice = sc.with_map(box(0.6, 0.7, 1.4, 1.5), workspace="keep").with_map(box(0.6, 0.8, 1.4, 1.5),
                                                                              workspace="keep")
    names = [ob.name for ob in twice.obstacles]
    assert names[0] == "map1" and "mapshelf" in names and len(names) == 1 + len(base.obstacles) + 1
