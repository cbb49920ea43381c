"""Occupancy-grid and polygon maps: reading, rectangles, convex decomposition (issue 21)."""

from __future__ import annotations

import hashlib
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import shapely
import shapely.affinity
from PIL import Image
from shapely.geometry import MultiPolygon, Point, Polygon, box

from ofdr.errors import ScenarioError
from ofdr.problem import maps
from ofdr.problem.geometry import ConvexPolygon
from ofdr.problem.maps import (
    OFFICE_GOAL,
    OFFICE_START,
    OccupancyGrid,
    box_pieces,
    decompose,
    grid_from_array,
    grid_pieces,
    grid_rectangles,
    mask_rectangles,
    office_grid,
    read_geojson,
    read_map_yaml,
    write_map_yaml,
)

REPO = Path(__file__).resolve().parent.parent

#: A 5 x 4 image, image row 0 at the top. With the default thresholds (p = (255 - v) / 255,
#: occupied if p > 0.65, free if p < 0.196): 0 and 89 occupied; 254 and 206 free; 205, 90 and
#: 128 unknown.
IMG = [[0, 254, 205, 254, 89],
       [254, 206, 254, 90, 254],
       [205, 0, 254, 254, 254],
       [254, 254, 0, 205, 128]]
OCC_TOP = [[1, 0, 0, 0, 1],
           [0, 0, 0, 0, 0],
           [0, 1, 0, 0, 0],
           [0, 0, 1, 0, 0]]
UNK_TOP = [[0, 0, 1, 0, 0],
           [0, 0, 0, 1, 0],
           [1, 0, 0, 0, 0],
           [0, 0, 0, 1, 1]]
#: The same image with ``negate: 1`` (p = v / 255).
NEG_OCC_TOP = [[0, 1, 1, 1, 0],
               [1, 1, 1, 0, 1],
               [1, 0, 1, 1, 1],
               [1, 1, 0, 1, 0]]
NEG_UNK_TOP = [[0, 0, 0, 0, 1],
               [0, 0, 0, 1, 0],
               [0, 0, 0, 0, 0],
               [0, 0, 0, 0, 1]]
#: Colour pixels whose channel mean is the grey level of IMG.
RGB = {0: (0, 0, 0), 254: (255, 253, 254), 205: (200, 210, 205), 89: (100, 80, 87), 206: (206, 200, 212),
       90: (120, 60, 90), 128: (255, 0, 129)}


def bottom_first(rows: list[list[int]]) -> np.ndarray:
    return np.array(rows[::-1], dtype=bool)


def write_pgm(path: Path, pixels: list[list[int]], kind: str = "P5", maxval: int = 255) -> Path:
    h, w = len(pixels), len(pixels[0])
    if kind == "P2":
        body = "\n".join(" ".join(str(v) for v in row) + "  # a comment" for row in pixels)
        path.write_text(f"P2\n# made by hand\n{w} {h}\n# another comment\n{maxval}\n{body}\n")
    else:
        dtype = np.uint8 if maxval < 256 else ">u2"
        path.write_bytes(f"P5\n# made by hand\n{w} {h}\n{maxval}\n".encode() + np.array(pixels, dtype=dtype)
                         .tobytes())
    return path


def write_yaml(path: Path, image: str = "map.pgm", **keys: object) -> Path:
    doc = {"image": image, "resolution": 0.5, "origin": [1.0, -2.0, 0.0], **keys}
    lines = [f"{k}: {json.dumps(v)}" for k, v in doc.items() if v is not None]
    path.write_text("\n".join(lines) + "\n")
    return path


# ---------------------------------------------------------------------------------------------
# map_server files
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["P2", "P5"])
def test_pgm_masks_are_exact_and_bottom_row_first(tmp_path, kind):
    write_pgm(tmp_path / "map.pgm", IMG, kind)
    grid = read_map_yaml(write_yaml(tmp_path / "map.yaml"))
    np.testing.assert_array_equal(grid.occupied, bottom_first(OCC_TOP))
    np.testing.assert_array_equal(grid.unknown, bottom_first(UNK_TOP))
    assert grid.shape == (4, 5)
    assert grid.resolution == 0.5 and grid.origin == (1.0, -2.0)
    yaml_bytes = (tmp_path / "map.yaml").read_bytes()
    assert grid.sha256 == hashlib.sha256(yaml_bytes + b"\0" + (tmp_path / "map.pgm").read_bytes()).hexdigest()
    assert grid.source == str(tmp_path / "map.yaml")


def test_sixteen_bit_pgm_reads_like_eight_bit(tmp_path):
    write_pgm(tmp_path / "map.pgm", [[v * 257 for v in row] for row in IMG], "P5", 65535)
    grid = read_map_yaml(write_yaml(tmp_path / "map.yaml"))
    np.testing.assert_array_equal(grid.occupied, bottom_first(OCC_TOP))
    np.testing.assert_array_equal(grid.unknown, bottom_first(UNK_TOP))


def test_negate_flips_the_grey_scale(tmp_path):
    write_pgm(tmp_path / "map.pgm", IMG)
    grid = read_map_yaml(write_yaml(tmp_path / "map.yaml", negate=1))
    np.testing.assert_array_equal(grid.occupied, bottom_first(NEG_OCC_TOP))
    np.testing.assert_array_equal(grid.unknown, bottom_first(NEG_UNK_TOP))


def test_scale_mode_classifies_like_trinary(tmp_path):
    write_pgm(tmp_path / "map.pgm", IMG)
    grid = read_map_yaml(write_yaml(tmp_path / "map.yaml", mode="scale"))
    np.testing.assert_array_equal(grid.occupied, bottom_first(OCC_TOP))
    np.testing.assert_array_equal(grid.unknown, bottom_first(UNK_TOP))


def test_thresholds_from_the_yaml_are_used(tmp_path):
    write_pgm(tmp_path / "map.pgm", IMG)
    # p(128) = 0.498 > 0.45: occupied; p(205) = 0.196 > 0.1 and p(206) = 0.192 > 0.1: unknown
    grid = read_map_yaml(write_yaml(tmp_path / "map.yaml", occupied_thresh=0.45, free_thresh=0.1))
    occ = np.array(OCC_TOP)
    occ[3, 4] = 1
    occ[1, 3] = 1  # p(90) = 0.647 > 0.45
    unk = np.array(UNK_TOP)
    unk[3, 4] = unk[1, 3] = 0
    unk[1, 1] = 1
    np.testing.assert_array_equal(grid.occupied, bottom_first(occ.tolist()))
    np.testing.assert_array_equal(grid.unknown, bottom_first(unk.tolist()))


def test_thresholds_are_strict_like_map_server(tmp_path):
    # p(102) = 153/255 = 0.6 exactly: not above occupied_thresh 0.6; p(204) = 0.2: not below 0.2
    write_pgm(tmp_path / "map.pgm", [[101, 102, 204, 205]])
    grid = read_map_yaml(write_yaml(tmp_path / "map.yaml", occupied_thresh=0.6, free_thresh=0.2))
    assert grid.occupied.tolist() == [[True, False, False, False]]
    assert grid.unknown.tolist() == [[False, True, True, False]]


def test_raw_mode_reads_occupancy_values(tmp_path):
    # raw: the value is the occupancy (0..100); above 100 (255 = -1) unknown
    pixels = [[0, 19, 20, 65], [66, 100, 101, 255]]
    write_pgm(tmp_path / "map.pgm", pixels)
    grid = read_map_yaml(write_yaml(tmp_path / "map.yaml", mode="raw"))
    np.testing.assert_array_equal(grid.occupied, bottom_first([[0, 0, 0, 0], [1, 1, 0, 0]]))
    np.testing.assert_array_equal(grid.unknown, bottom_first([[0, 0, 1, 1], [0, 0, 1, 1]]))


def test_png_grey_colour_and_alpha_read_like_the_pgm(tmp_path):
    Image.fromarray(np.array(IMG, dtype=np.uint8), mode="L").save(tmp_path / "grey.png")
    rgb = np.array([[RGB[v] for v in row] for row in IMG], dtype=np.uint8)
    assert np.array_equal(rgb.astype(float).mean(axis=-1), np.array(IMG, dtype=float))
    Image.fromarray(rgb, mode="RGB").save(tmp_path / "colour.png")
    alpha = np.where(np.arange(20).reshape(4, 5) % 3 == 0, 0, 255).astype(np.uint8)
    Image.fromarray(np.dstack([rgb, alpha]), mode="RGBA").save(tmp_path / "alpha.png")
    Image.fromarray(np.array(IMG, dtype=np.uint16) * 257).save(tmp_path / "sixteen.png")
    Image.fromarray(np.array(IMG, dtype=np.uint8), mode="L").convert("P").save(tmp_path / "palette.png")
    Image.fromarray(np.dstack([np.array(IMG, dtype=np.uint8), alpha]), mode="LA").save(tmp_path / "la.png")
    for name in ("grey.png", "colour.png", "alpha.png", "sixteen.png", "palette.png", "la.png"):
        grid = read_map_yaml(write_yaml(tmp_path / f"{name}.yaml", image=name))
        np.testing.assert_array_equal(grid.occupied, bottom_first(OCC_TOP), err_msg=name)
        np.testing.assert_array_equal(grid.unknown, bottom_first(UNK_TOP), err_msg=name)


def test_image_path_is_relative_to_the_yaml_and_may_be_absolute(tmp_path):
    (tmp_path / "img").mkdir()
    write_pgm(tmp_path / "img" / "map.pgm", IMG)
    (tmp_path / "cfg").mkdir()
    a = read_map_yaml(write_yaml(tmp_path / "cfg" / "map.yaml", image="../img/map.pgm"))
    b = read_map_yaml(write_yaml(tmp_path / "abs.yaml", image=str(tmp_path / "img" / "map.pgm")))
    assert np.array_equal(a.occupied, b.occupied)
    assert a.sha256 != b.sha256  # the YAML texts differ (the image path), so the maps' hashes do


def test_cell_world_rectangle_follows_origin_and_resolution(tmp_path):
    write_pgm(tmp_path / "map.pgm", IMG)
    grid = read_map_yaml(write_yaml(tmp_path / "map.yaml"))
    # image pixel (row 0, column 0) is the top-left: stored row 3, world [1, 1.5] x [-0.5, 0]
    assert grid.occupied[3, 0]
    assert grid.cell_bounds(3, 0) == (1.0, 1.5, -0.5, 0.0)
    assert grid.extent == (1.0, 3.5, -2.0, 0.0)
    rects = grid_rectangles(grid, unknown="free")
    assert [1.0, 1.5, -0.5, 0.0] in rects.tolist()
    # image pixel (row 3, column 2) is in the bottom row: world [2, 2.5] x [-2, -1.5]
    assert [2.0, 2.5, -2.0, -1.5] in rects.tolist()
    assert len(rects) == int(np.sum(OCC_TOP))  # all occupied pixels are isolated


# ---------------------------------------------------------------------------------------------
# map_server file errors: one line each, naming the file and the field
# ---------------------------------------------------------------------------------------------

YAML_CASES = [
    # (yaml text, or None for no file; what the message must mention)
    (None, "not found"),
    ("image: map.pgm\nresolution: [0.5\norigin: [0, 0, 0]\n", "not valid YAML"),
    ("- just\n- a list\n", "mapping"),
    ("resolution: 0.5\norigin: [0, 0, 0]\n", "image"),
    ("image: map.pgm\norigin: [0, 0, 0]\n", "resolution"),
    ("image: map.pgm\nresolution: 0.5\n", "origin"),
    ("image: map.pgm\nresolution: 0\norigin: [0, 0, 0]\n", "resolution"),
    ("image: map.pgm\nresolution: -0.1\norigin: [0, 0, 0]\n", "resolution"),
    ("image: map.pgm\nresolution: .nan\norigin: [0, 0, 0]\n", "resolution"),
    ("image: map.pgm\nresolution: .inf\norigin: [0, 0, 0]\n", "resolution"),
    ("image: map.pgm\nresolution: fine\norigin: [0, 0, 0]\n", "resolution"),
    ("image: map.pgm\nresolution: 0.5\norigin: [0, 0]\norigin: 3\n", "origin"),
    ("image: map.pgm\nresolution: 0.5\norigin: [0, .nan, 0]\n", "origin[1]"),
    ("image: map.pgm\nresolution: 0.5\norigin: [0, 0, 0.5]\n", "yaw"),
    ("image: map.pgm\nresolution: 0.5\norigin: [0, 0, 0]\nnegate: 2\n", "negate"),
    ("image: map.pgm\nresolution: 0.5\norigin: [0, 0, 0]\noccupied_thresh: 1.5\n", "occupied_thresh"),
    ("image: map.pgm\nresolution: 0.5\norigin: [0, 0, 0]\nfree_thresh: -0.1\n", "free_thresh"),
    ("image: map.pgm\nresolution: 0.5\norigin: [0, 0, 0]\nfree_thresh: 0.7\n", "free_thresh"),
    ("image: map.pgm\nresolution: 0.5\norigin: [0, 0, 0]\nmode: fancy\n", "mode"),
    ("image: missing.pgm\nresolution: 0.5\norigin: [0, 0, 0]\n", "not found"),
    ("image: garbage.png\nresolution: 0.5\norigin: [0, 0, 0]\n", "cannot read image"),
    ("image: empty.pgm\nresolution: 0.5\norigin: [0, 0, 0]\n", "empty"),
    ("image: zero.pgm\nresolution: 0.5\norigin: [0, 0, 0]\n", "empty"),
    ("image: short.pgm\nresolution: 0.5\norigin: [0, 0, 0]\n", "truncated"),
]


@pytest.mark.parametrize(("text", "needle"), YAML_CASES)
def test_map_yaml_mistakes_are_one_line_naming_file_and_field(tmp_path, text, needle):
    write_pgm(tmp_path / "map.pgm", IMG)
    (tmp_path / "garbage.png").write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    (tmp_path / "empty.pgm").write_bytes(b"")
    (tmp_path / "zero.pgm").write_bytes(b"P5\n0 4\n255\n")
    (tmp_path / "short.pgm").write_bytes(b"P5\n5 4\n255\n" + bytes(7))
    path = tmp_path / "bad.yaml"
    if text is not None:
        path.write_text(text)
    with pytest.raises(ScenarioError) as info:
        read_map_yaml(path)
    msg = str(info.value)
    assert "\n" not in msg
    assert str(path) in msg
    assert needle in msg, msg


# ---------------------------------------------------------------------------------------------
# Arrays and the grid dataclass
# ---------------------------------------------------------------------------------------------


def test_bool_array_is_occupied_with_nothing_unknown():
    a = np.array([[True, False], [False, False], [True, True]])
    grid = grid_from_array(a, 0.1, (2.0, 3.0))
    assert np.array_equal(grid.occupied, a) and not grid.unknown.any()
    assert grid.source == "array" and grid.extent == (2.0, 2.2, 3.0, 3.3)
    flipped = grid_from_array(a, 0.1, (2.0, 3.0), bottom_row_first=False)
    assert np.array_equal(flipped.occupied, a[::-1])


def test_nav_msgs_int_array_uses_map_server_default_thresholds():
    data = np.array([-1, 0, 19, 20, 64, 65, 100, 50], dtype=np.int8).reshape(2, 4)  # row 0 = bottom
    grid = grid_from_array(data, 0.05)
    assert grid.occupied.tolist() == [[False, False, False, False], [False, True, True, False]]
    assert grid.unknown.tolist() == [[True, False, False, True], [True, False, False, True]]
    floats = grid_from_array(np.array([[np.nan, 19.6, 19.7, 65.0]]), 1.0)
    assert floats.unknown.tolist() == [[True, False, True, False]]
    assert floats.occupied.tolist() == [[False, False, False, True]]
    custom = grid_from_array(np.array([[255, 0]]), 1.0, unknown_value=255)
    assert custom.unknown.tolist() == [[True, False]]


@pytest.mark.parametrize(("args", "needle"), [
    ((np.zeros(4), 0.1), "2-D"),
    ((np.array([[0, 150]]), 0.1), "outside 0..100"),
    ((np.array([[0, -2]]), 0.1), "outside 0..100"),
    ((np.array([["a", "b"]]), 0.1), "dtype"),
    ((np.zeros((2, 2)), 0.0), "resolution"),
    ((np.zeros((2, 2)), float("nan")), "resolution"),
    ((np.zeros((2, 2)), True), "resolution"),
    ((np.zeros((2, 2)), 0.1, (0.0, float("inf"))), "origin"),
    ((np.zeros((2, 2)), 0.1, (0.0, 1.0, 2.0)), "origin"),
    ((np.zeros((0, 3)), 0.1), "empty"),
])
def test_grid_from_array_mistakes(args, needle):
    with pytest.raises(ScenarioError, match=needle) as info:
        grid_from_array(*args)
    assert "\n" not in str(info.value)


def test_occupancy_grid_validates_its_fields():
    z = np.zeros((2, 3), dtype=bool)
    with pytest.raises(ScenarioError, match=r"grid\.unknown: shape"):
        OccupancyGrid(z, np.zeros((3, 2), dtype=bool), 0.1)
    with pytest.raises(ScenarioError, match=r"grid\.occupied: expected a boolean"):
        OccupancyGrid(z.astype(int), z, 0.1)
    with pytest.raises(ScenarioError, match=r"grid\.occupied: expected a 2-D"):
        OccupancyGrid(np.zeros(3, dtype=bool), np.zeros(3, dtype=bool), 0.1)
    with pytest.raises(ScenarioError, match="both occupied and unknown"):
        OccupancyGrid(~z, ~z, 0.1)
    with pytest.raises(ScenarioError, match=r"grid\.resolution"):
        OccupancyGrid(z, z, -1.0)
    with pytest.raises(ScenarioError, match=r"grid\.origin"):
        OccupancyGrid(z, z, 0.1, (0.0, float("nan")))
    with pytest.raises(ScenarioError, match=r"grid\.origin"):
        OccupancyGrid(z, z, 0.1, (0.0,))  # type: ignore[arg-type]
    with pytest.raises(ScenarioError, match=r"grid\.sha256"):
        OccupancyGrid(z, z, 0.1, sha256=None)  # type: ignore[arg-type]
    g = OccupancyGrid(z, z, 0.1)
    assert not g.occupied.flags.writeable and g.sha256
    assert OccupancyGrid(z.copy(), z.copy(), 0.1).sha256 == g.sha256
    assert OccupancyGrid(z, z, 0.1, (0.0, 0.1)).sha256 != g.sha256
    assert OccupancyGrid(z, z, 0.2).sha256 != g.sha256


# ---------------------------------------------------------------------------------------------
# Rectangles
# ---------------------------------------------------------------------------------------------


def rasterise(cells: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """How many rectangles cover each cell."""
    count = np.zeros(shape, dtype=np.int64)
    for r0, r1, c0, c1 in cells:
        count[r0:r1, c0:c1] += 1
    return count


def random_masks():
    rng = np.random.default_rng(21)
    for density in (0.02, 0.3, 0.5, 0.8, 0.98):
        yield f"noise-{density}", rng.random((60, 45)) < density
    blocks = np.zeros((120, 90), dtype=bool)
    for _ in range(40):
        y, x = rng.integers(0, 120), rng.integers(0, 90)
        blocks[y:y + rng.integers(1, 30), x:x + rng.integers(1, 30)] = True
    yield "blocks", blocks
    yield "full", np.ones((7, 5), dtype=bool)
    yield "empty", np.zeros((7, 5), dtype=bool)
    yield "one-row", rng.random((1, 50)) < 0.5
    yield "one-column", rng.random((50, 1)) < 0.5
    yield "single", np.ones((1, 1), dtype=bool)


@pytest.mark.parametrize(("label", "mask"), list(random_masks()))
def test_rectangles_cover_exactly_once(label, mask):
    cells = mask_rectangles(mask)
    assert cells.shape[1] == 4 and cells.dtype == np.int64
    np.testing.assert_array_equal(rasterise(cells, mask.shape), mask.astype(np.int64), err_msg=label)
    assert np.all(cells[:, 1] > cells[:, 0]) and np.all(cells[:, 3] > cells[:, 2])
    # runs with the same columns in consecutive rows were merged: no rectangle sits right on top of
    # one with the same columns
    tops = {(int(r1), int(c0), int(c1)) for _, r1, c0, c1 in cells}
    assert not any((int(r0), int(c0), int(c1)) in tops for r0, _, c0, c1 in cells)
    order = np.lexsort((cells[:, 2], cells[:, 0]))
    assert np.array_equal(order, np.arange(len(cells)))
    grid = grid_from_array(mask, 0.25, (-1.0, 2.0))
    world = grid_rectangles(grid)
    assert len(world) == len(cells)
    area = float(np.sum((world[:, 1] - world[:, 0]) * (world[:, 3] - world[:, 2])))
    assert math.isclose(area, int(mask.sum()) * 0.25**2, rel_tol=1e-12, abs_tol=1e-12)
    back = np.rint((world - [-1.0, -1.0, 2.0, 2.0]) / 0.25).astype(np.int64)[:, [2, 3, 0, 1]]
    np.testing.assert_array_equal(back, cells)


def test_office_rectangles_are_exact_and_keep_speckle():
    grid = office_grid()
    mask = grid.occupied | grid.unknown
    cells = mask_rectangles(mask)
    np.testing.assert_array_equal(rasterise(cells, mask.shape), mask.astype(np.int64))
    rects = grid_rectangles(grid)
    assert 150 <= len(rects) <= 600
    area = float(np.sum((rects[:, 1] - rects[:, 0]) * (rects[:, 3] - rects[:, 2])))
    assert math.isclose(area, int(mask.sum()) * grid.resolution**2, rel_tol=1e-12)
    # the speckle cells: isolated single occupied cells, each its own 1-cell rectangle
    padded = np.pad(grid.occupied, 1)
    neighbours = sum(np.roll(np.roll(padded, dy, 0), dx, 1) for dy in (-1, 0, 1) for dx in (-1, 0, 1)
                     if dy or dx)[1:-1, 1:-1]
    isolated = np.argwhere(grid.occupied & (neighbours == 0))
    assert len(isolated) >= 5
    singles = {(int(r0), int(c0)) for r0, r1, c0, c1 in cells if r1 - r0 == 1 and c1 - c0 == 1}
    assert {(int(r), int(c)) for r, c in isolated} <= singles


def test_unknown_policy_obstacle_or_free():
    occ = np.array([[1, 0, 0], [0, 0, 0]], dtype=bool)
    unk = np.array([[0, 1, 0], [0, 0, 1]], dtype=bool)
    grid = OccupancyGrid(occ, unk, 1.0)
    assert grid_rectangles(grid, "obstacle").tolist() == [[0.0, 2.0, 0.0, 1.0], [2.0, 3.0, 1.0, 2.0]]
    assert grid_rectangles(grid).tolist() == grid_rectangles(grid, "obstacle").tolist()
    assert grid_rectangles(grid, "free").tolist() == [[0.0, 1.0, 0.0, 1.0]]
    with pytest.raises(ScenarioError, match="unknown: expected 'obstacle'"):
        grid_rectangles(grid, "ignore")
    with pytest.raises(ScenarioError, match="grid: expected an OccupancyGrid"):
        grid_rectangles(occ)  # type: ignore[arg-type]


def test_box_pieces_match_validated_boxes():
    rng = np.random.default_rng(5)
    lo = rng.normal(size=(50, 2)) * 10
    rects = np.c_[lo[:, 0], lo[:, 0] + rng.random(50) + 0.01, lo[:, 1], lo[:, 1] + rng.random(50) + 0.01]
    fast = box_pieces(rects)
    for row, p in zip(rects, fast, strict=True):
        q = ConvexPolygon.box(*row)
        assert np.array_equal(p.vertices, q.vertices)
        assert np.array_equal(p.normals, q.normals)
        assert np.array_equal(p.offsets, q.offsets)
        assert not (p.vertices.flags.writeable or p.normals.flags.writeable or p.offsets.flags.writeable)
        assert math.isclose(p.area, (row[1] - row[0]) * (row[3] - row[2]))
    with pytest.raises(ScenarioError, match=r"rects\[1\]"):
        box_pieces(np.array([[0, 1, 0, 1], [0, 0, 0, 1]], dtype=float))
    with pytest.raises(ScenarioError, match=r"shape \(R, 4\)"):
        box_pieces(np.zeros((3, 3)))


def test_grid_pieces_contain_every_obstacle_cell_centre_once():
    grid = office_grid(0.1)
    pieces = grid_pieces(grid)
    assert len(pieces) == len(grid_rectangles(grid))
    h, w = grid.shape
    rows, cols = np.mgrid[0:h, 0:w]
    centres = np.stack([grid.origin[0] + (cols + 0.5) * grid.resolution,
                        grid.origin[1] + (rows + 0.5) * grid.resolution], axis=-1)
    inside = sum(p.contains(centres).astype(np.int64) for p in pieces)
    np.testing.assert_array_equal(inside, (grid.occupied | grid.unknown).astype(np.int64))


def test_many_box_pieces_build_quickly():
    import time

    rects = grid_rectangles(grid_from_array(np.random.default_rng(1).random((200, 200)) < 0.3, 0.05))[:2000]
    assert len(rects) == 2000
    start = time.perf_counter()
    box_pieces(rects)
    assert time.perf_counter() - start < 0.5  # about 0.01 s; validated boxes take about 1 s


# ---------------------------------------------------------------------------------------------
# Polygon decomposition
# ---------------------------------------------------------------------------------------------


def star(points: int = 5, outer: float = 2.0, inner: float = 0.8) -> Polygon:
    ang = np.linspace(0.0, 2 * np.pi, 2 * points, endpoint=False)
    r = np.where(np.arange(2 * points) % 2 == 0, outer, inner)
    return Polygon(np.c_[r * np.cos(ang), r * np.sin(ang)])


def random_simple(seed: int) -> Polygon:
    pts = shapely.MultiPoint(np.random.default_rng(seed).random((80, 2)) * 10)
    poly = shapely.concave_hull(pts, ratio=0.2)
    assert isinstance(poly, Polygon) and poly.is_valid
    return poly


SHAPES = {
    "square-with-hole": box(0, 0, 10, 10).difference(box(3, 3, 7, 7)),
    "L": Polygon([(0, 0), (4, 0), (4, 1), (1, 1), (1, 3), (0, 3)]),
    "star": star(),
    "multipolygon": MultiPolygon([box(0, 0, 10, 10).difference(box(3, 3, 7, 7)),
                                  Polygon([(20, 0), (25, 0), (25, 3)]),
                                  shapely.affinity.translate(star(), 30, 0)]),
    "collinear-outline": Polygon([(0, 0), (1, 0), (2, 0), (3, 0), (3, 1), (3, 2), (0, 2), (0, 1)]),
    "disc-with-two-holes": Point(0, 0).buffer(5, 16).difference(Point(2, 0).buffer(1, 8))
    .difference(box(-3, -1, -1, 1)),
    "random-1": random_simple(1),
    "random-2": random_simple(2),
    "random-3": random_simple(3),
}


def assert_exact_convex_partition(geom, pieces: list[ConvexPolygon]) -> None:
    polys = [Polygon(p.vertices) for p in pieces]
    union = shapely.union_all(polys)
    assert union.symmetric_difference(geom).area <= 1e-9 * geom.area
    total = sum(p.area for p in polys)
    assert math.isclose(total, geom.area, rel_tol=1e-9)  # with an exact union: no overlaps
    tree = shapely.STRtree(polys)
    for i, j in zip(*tree.query(polys, predicate="intersects"), strict=True):
        if i < j:
            assert polys[i].intersection(polys[j]).area <= 1e-12 * geom.area
    for p in pieces:
        v = p.vertices
        e1 = v - np.roll(v, 1, axis=0)
        e2 = np.roll(v, -1, axis=0) - v
        assert np.all(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] > 0)  # strictly convex, CCW


@pytest.mark.parametrize("label", list(SHAPES))
def test_decomposition_is_an_exact_convex_partition(label):
    geom = SHAPES[label]
    assert geom.is_valid
    pieces = decompose(geom)
    assert_exact_convex_partition(geom, pieces)
    triangles = len(shapely.constrained_delaunay_triangles(geom).geoms)
    assert 1 <= len(pieces) <= triangles


def test_decomposition_merges_to_few_pieces():
    assert len(decompose(box(0, 0, 3, 2))) == 1
    assert len(decompose(SHAPES["collinear-outline"])) == 1
    assert len(decompose(SHAPES["L"])) == 2
    assert len(decompose(SHAPES["square-with-hole"])) == 4
    assert len(decompose(star())) <= 6


def test_decompose_refuses_bad_input():
    with pytest.raises(ScenarioError, match="Self-intersection"):
        decompose(Polygon([(0, 0), (2, 2), (2, 0), (0, 2)]))
    with pytest.raises(ScenarioError, match="expected a shapely Polygon"):
        decompose(Point(0, 0))  # type: ignore[arg-type]
    with pytest.raises(ScenarioError, match="empty"):
        decompose(Polygon())


# ---------------------------------------------------------------------------------------------
# GeoJSON
# ---------------------------------------------------------------------------------------------


def feature(geometry: object, **props: object) -> dict:
    return {"type": "Feature", "properties": props, "geometry": geometry}


RING = [[0, 0], [10, 0], [10, 10], [0, 10], [0, 0]]
HOLE = [[3, 3], [3, 7], [7, 7], [7, 3], [3, 3]]


def test_geojson_feature_collection_with_hole_and_multipolygon(tmp_path):
    doc = {"type": "FeatureCollection", "features": [
        feature({"type": "Polygon", "coordinates": [RING, HOLE]}, name="walls"),
        feature({"type": "MultiPolygon", "coordinates": [[[[20, 0], [24, 0], [24, 1], [21, 1], [21, 3],
                                                           [20, 3], [20, 0]]], [[[30, 0], [31, 0], [30, 1],
                                                                                 [30, 0]]]]}),
    ]}
    path = tmp_path / "map.geojson"
    path.write_text(json.dumps(doc))
    pieces = read_geojson(path)
    expect = MultiPolygon([Polygon(RING, [HOLE]),
                           Polygon([(20, 0), (24, 0), (24, 1), (21, 1), (21, 3), (20, 3)]),
                           Polygon([(30, 0), (31, 0), (30, 1)])])
    assert_exact_convex_partition(expect, pieces)
    assert len(pieces) == 4 + 2 + 1


def test_geojson_single_feature_and_bare_geometry(tmp_path):
    (tmp_path / "f.json").write_text(json.dumps(feature({"type": "Polygon", "coordinates": [RING]})))
    (tmp_path / "g.json").write_text(json.dumps({"type": "Polygon", "coordinates": [RING, HOLE]}))
    assert len(read_geojson(tmp_path / "f.json")) == 1
    assert_exact_convex_partition(Polygon(RING, [HOLE]), read_geojson(tmp_path / "g.json"))


def collection(*geometries: object) -> dict:
    return {"type": "FeatureCollection", "features": [feature(g) for g in geometries]}


BOWTIE = [[[0, 0], [2, 2], [2, 0], [0, 2], [0, 0]]]


@pytest.mark.parametrize(("doc", "needle"), [
    (collection({"type": "Polygon", "coordinates": [RING]}, {"type": "LineString", "coordinates": RING}),
     "features[1]: geometry type LineString is not supported"),
    (collection(None), "features[0]: has no geometry"),
    (collection({"type": "Polygon", "coordinates": BOWTIE}),
     "features[0]: invalid Polygon (Self-intersection"),
    (collection({"type": "Polygon", "coordinates": [[[0, 0], [1]]]}), "features[0]: bad Polygon coordinates"),
    ({"type": "FeatureCollection", "features": {}}, "features: expected a list"),
    ({"type": "FeatureCollection", "features": [{"type": "Polygon"}]}, "features[0]: expected a Feature"),
    ({"type": "Point", "coordinates": [0, 0]}, "geometry: geometry type Point is not supported"),
    ({"type": "GeometryCollection", "geometries": []}, "geometry type GeometryCollection"),
    ([1, 2], "expected a GeoJSON object"),
])
def test_geojson_mistakes_are_one_line(tmp_path, doc, needle):
    path = tmp_path / "bad.geojson"
    path.write_text(json.dumps(doc))
    with pytest.raises(ScenarioError) as info:
        read_geojson(path)
    msg = str(info.value)
    assert "\n" not in msg and str(path) in msg
    assert needle in msg, msg


def test_geojson_file_errors(tmp_path):
    with pytest.raises(ScenarioError, match="not found"):
        read_geojson(tmp_path / "nope.geojson")
    (tmp_path / "bad.geojson").write_text('{"type": "Feature",')
    with pytest.raises(ScenarioError, match="not valid JSON at line 1"):
        read_geojson(tmp_path / "bad.geojson")


# ---------------------------------------------------------------------------------------------
# The built-in office
# ---------------------------------------------------------------------------------------------


def test_office_is_deterministic_and_start_goal_are_clear():
    grid = office_grid()
    assert np.array_equal(grid.occupied, office_grid().occupied) and grid.sha256 == office_grid().sha256
    assert grid.shape == (168, 248) and grid.origin == (-0.2, -0.2)
    x0, x1, y0, y1 = grid.extent
    assert math.isclose(x1 - x0, 12.4) and math.isclose(y1 - y0, 8.4)
    rects = grid_rectangles(grid)
    for p in (OFFICE_START, OFFICE_GOAL):
        dx = np.maximum(np.maximum(rects[:, 0] - p[0], p[0] - rects[:, 1]), 0.0)
        dy = np.maximum(np.maximum(rects[:, 2] - p[1], p[1] - rects[:, 3]), 0.0)
        assert np.hypot(dx, dy).min() >= 0.5, p


def test_office_start_reaches_goal_with_clearance():
    from scipy import ndimage

    grid = office_grid()
    rad = 6  # cells: a robot 0.3 m in radius (σ ≈ 0.1 m and a 3σ margin) passes every door on the way
    yy, xx = np.mgrid[-rad:rad + 1, -rad:rad + 1]
    room = ndimage.binary_erosion(grid.free, xx**2 + yy**2 <= rad**2)
    labels, _ = ndimage.label(room)

    def cell(p):
        return int((p[1] - grid.origin[1]) / grid.resolution), int((p[0] - grid.origin[0]) / grid.resolution)

    assert labels[cell(OFFICE_START)] != 0
    assert labels[cell(OFFICE_START)] == labels[cell(OFFICE_GOAL)]


def test_office_files_round_trip():
    grid = read_map_yaml(REPO / "examples" / "maps" / "office.yaml")
    ref = office_grid()
    assert np.array_equal(grid.occupied, ref.occupied)
    assert np.array_equal(grid.unknown, ref.unknown)
    assert grid.resolution == ref.resolution and grid.origin == ref.origin
    assert grid.unknown.any() and grid.occupied.any()


@pytest.mark.parametrize("resolution", [0.05, 0.1, 0.025])
def test_write_map_yaml_round_trip(tmp_path, resolution):
    ref = office_grid(resolution)
    path = write_map_yaml(ref, tmp_path / "o.yaml")
    grid = read_map_yaml(path)
    assert np.array_equal(grid.occupied, ref.occupied) and np.array_equal(grid.unknown, ref.unknown)
    assert grid.resolution == ref.resolution and grid.origin == ref.origin
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o.pgm", "o.yaml"]  # no temporary left


def test_make_office_map_script(tmp_path):
    proc = subprocess.run([sys.executable, str(REPO / "scripts" / "make_office_map.py"), "--out",
                           str(tmp_path / "maps")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    written = tmp_path / "maps"
    assert sorted(p.name for p in written.iterdir()) == ["office.pgm", "office.yaml"]
    assert (written / "office.pgm").read_bytes() == (REPO / "examples" / "maps" / "office.pgm").read_bytes()
    assert (written / "office.yaml").read_bytes() == (REPO / "examples" / "maps" / "office.yaml").read_bytes()
    assert (written / "office.pgm").read_bytes()[:2] == b"P5"


def test_office_resolution_is_checked():
    with pytest.raises(ScenarioError, match="resolution"):
        office_grid(0.0)
    with pytest.raises(ScenarioError, match="resolution"):
        office_grid(1.0)


def test_module_lists_its_public_names():
    for name in maps.__all__:
        assert hasattr(maps, name), name
