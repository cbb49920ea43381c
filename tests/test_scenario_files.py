"""``ofdr scenarios --dump``: a file people edit — one matrix row per line, the shortest numbers
that read back exactly, rectangles as ``box``/``rect`` — that loads back to the same scenario."""

from __future__ import annotations

import re
import tomllib

import numpy as np
import pytest

import ofdr
from ofdr.cli import main
from ofdr.problem.files import dump_scenario_toml, load_scenario_file
from ofdr.problem.geometry import ConvexPolygon
from ofdr.problem.scenario import Obstacle

BUILTIN = ["paper", "paper-code", "paper-uncertain", "crossing", "unicycle", "diffdrive", "car", "flytrap",
           "office", "office-unicycle"]
NUMBER = re.compile(r"(?<![\w.\"])-?\d+\.\d+(?:e[-+]?\d+)?|(?<![\w.\"])-?\d+e[-+]?\d+")


def _matrices(d, path=""):
    """(key path, matrix) of every list of several lists of numbers in a scenario document."""
    if isinstance(d, dict):
        for k, v in d.items():
            yield from _matrices(v, f"{path}.{k}" if path else k)
    elif isinstance(d, list):
        if len(d) > 1 and all(isinstance(r, list) and r and all(isinstance(x, float | int) for x in r)
                              for r in d):
            yield path, d
        else:
            for i, v in enumerate(d):
                yield from _matrices(v, f"{path}[{i}]")


def test_builtin_list_is_complete():
    from ofdr.problem.builtin import BUILTIN as REGISTRY

    assert sorted(BUILTIN) == sorted(REGISTRY)


@pytest.mark.parametrize("name", BUILTIN)
def test_dump_loads_back_to_the_same_scenario(name, tmp_path, capsys):
    sc = ofdr.scenarios.get(name)
    assert main(["scenarios", "--dump", name]) == 0
    text = capsys.readouterr().out
    assert text == dump_scenario_toml(sc)
    f = tmp_path / f"{name}.toml"
    f.write_text(text)
    again = load_scenario_file(f)
    # to_dict holds every field (the result.json form); == on floats is exact.
    assert again.to_dict() == sc.to_dict()
    assert dump_scenario_toml(again) == text  # a fixed point

    # One row per line: each matrix of the document is written as its rows, each on its own line.
    doc = tomllib.loads(text)
    found = list(_matrices(doc))
    assert found, "no matrix found: the walk is broken"
    lines = text.splitlines()
    for path, mat in found:
        key = path.rsplit(".", 1)[-1]
        rows = [f"    [{', '.join(repr(float(x)) if isinstance(x, float) else str(x) for x in r)}],"
                for r in mat]
        starts = [i for i, ln in enumerate(lines) if ln == f"{key} = ["]
        assert any(lines[i + 1: i + 1 + len(rows)] == rows and lines[i + 1 + len(rows)] == "]"
                   for i in starts), (path, rows)
    # Every number is the shortest decimal of its float (Python's repr is shortest round-trip).
    tokens = NUMBER.findall(text)
    assert tokens
    for tok in tokens:
        assert repr(float(tok)) == tok, tok
    # Far fewer lines than one number per line (the 4 x 4 matrices were 26 lines each); a map's
    # pieces are four lines each.
    assert len(lines) < 170 + 4 * len(sc.obstacles) * (sc.map is not None)


def test_the_built_ins_define_decimals(capsys):
    """Values the built-ins compute (dt²/2, a centre x + w/2, a variance 0.05²) are the decimals
    they stand for, so the file shows 0.005, not 0.005000000000000001."""
    for name in BUILTIN:
        text = dump_scenario_toml(ofdr.scenarios.get(name))
        long = [t for t in NUMBER.findall(text) if len(t.lstrip("-").replace(".", "")) > 13]
        assert long in ([], ["3.141592653589793"]), (name, long)  # flytrap's omega_max is pi
    paper = dump_scenario_toml(ofdr.scenarios.paper())
    assert "B = [\n    [0.005, 0.0],\n    [0.0, 0.005],\n    [0.1, 0.0],\n    [0.0, 0.1],\n]" in paper
    assert ofdr.scenarios.paper().robot.B[0, 0] == 0.005
    assert 'rect = [0.2, 1.2, 0.2, 0.5]' in paper and "box = [-1.2, 1.2, -0.1, 2.1]" in paper


def test_polygons_that_are_no_rectangle_keep_their_vertices(tmp_path):
    """A rotated square and a triangle stay vertices; an option set to none is written "none"."""
    paper = ofdr.scenarios.paper()
    tri = ConvexPolygon.from_vertices([[0.5, 1.8], [0.9, 1.8], [0.7, 2.0]], "tri")
    diamond = ConvexPolygon.from_vertices([[0.7, 0.7], [0.8, 0.8], [0.7, 0.9], [0.6, 0.8]], "diamond")
    sc = paper.replace(obstacles=(*paper.obstacles, Obstacle(tri, "tri"), Obstacle(diamond, "diamond")),
                       planner={"max_step": None, "gamma": 1 / 3})
    text = dump_scenario_toml(sc)
    doc = tomllib.loads(text)
    kinds = {o["name"]: ("rect" if "rect" in o else "vertices") for o in doc["obstacles"]}
    assert kinds == {"O1": "rect", "O2": "rect", "O3": "rect", "O4": "rect", "O5": "rect",
                     "tri": "vertices", "diamond": "vertices"}
    assert doc["planner"] == {"max_step": "none", "gamma": 1 / 3}
    f = tmp_path / "s.toml"
    f.write_text(text)
    assert load_scenario_file(f).to_dict() == sc.to_dict()


def test_a_rectangle_whose_width_has_no_short_decimal_is_exact(tmp_path):
    """rect's width is the shortest decimal w with x + w == the right edge; the vertices come back
    bit for bit even when the edge is an arbitrary float."""
    paper = ofdr.scenarios.paper()
    x0, x1 = 0.1 + 1e-17 * 3, 0.1 + np.pi / 10
    box = ConvexPolygon.from_vertices([[x0, 1.8], [x1, 1.8], [x1, 1.95], [x0, 1.95]], "odd")
    sc = paper.replace(obstacles=(Obstacle(box, "odd"),))
    f = tmp_path / "s.toml"
    f.write_text(dump_scenario_toml(sc))
    np.testing.assert_array_equal(load_scenario_file(f).obstacles[0].shape.vertices, box.vertices)


def test_the_readme_reads_runs_parquet_with_what_the_install_provides():
    """pandas is in no extra: the documentation's reading suggestions use pyarrow / ofdr, and a
    pandas one says to install pandas first."""
    import tomllib as _toml
    from pathlib import Path

    from conftest import documentation_text

    root = Path(__file__).resolve().parents[1]
    text = documentation_text()
    extras = _toml.loads((root / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert not any(dep.startswith("pandas") for deps in extras.values() for dep in deps)
    assert "ofdr.sweep.read_records(DIR)" in text and "pyarrow.parquet.read_table" in text
    for m in re.finditer(r"read_parquet", text):
        before = text[max(0, m.start() - 120): m.start()]
        assert "pip install pandas" in before, before


def test_a_scenario_without_obstacles_round_trips(tmp_path):
    free = ofdr.scenarios.paper().replace(name="free", obstacles=())
    text = dump_scenario_toml(free)
    assert "obstacles = []" in text.split("[robot]")[0]  # a plain key, before the first table
    f = tmp_path / "free.toml"
    f.write_text(text)
    assert load_scenario_file(f).to_dict() == free.to_dict()
