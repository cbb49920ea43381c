"""Occupancy-grid maps and polygon maps turned into the convex obstacles the planner needs.

Two sources of obstacles are supported:

* **Occupancy grids** — a ROS ``map_server`` map (a YAML file naming a PGM or PNG image, see
  :func:`read_map_yaml`) or an array in the ``nav_msgs/OccupancyGrid`` convention
  (:func:`grid_from_array`). :func:`grid_rectangles` merges the occupied cells into axis-aligned
  rectangles whose union is exactly the occupied cell set and which never overlap;
  :func:`grid_pieces` turns them into :class:`~ofdr.problem.geometry.ConvexPolygon` boxes.
* **Polygons** — shapely (multi)polygons, holes allowed, and GeoJSON files
  (:func:`decompose`, :func:`read_geojson`): a constrained Delaunay triangulation merged into
  few convex pieces (Hertel–Mehlhorn) whose union is exactly the input.

Grids are stored **bottom row first**: row 0 of :attr:`OccupancyGrid.occupied` is the row of
smallest ``y`` (the image flipped, since image row 0 is the top). Cell ``(r, c)`` covers
``[x0 + c·res, x0 + (c+1)·res] × [y0 + r·res, y0 + (r+1)·res]`` where ``(x0, y0)`` is
:attr:`OccupancyGrid.origin`.

:func:`office_grid` is a deterministic built-in office floor (12 m × 8 m) with suggested start
and goal points :data:`OFFICE_START` and :data:`OFFICE_GOAL`.

shapely, PyYAML and Pillow are imported on first use only.
"""

from __future__ import annotations

import hashlib
import json
import math
import numbers
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from ofdr.errors import ScenarioError
from ofdr.problem.geometry import ConvexPolygon

if TYPE_CHECKING:
    from PIL import Image as PILImage
    from shapely.geometry.base import BaseGeometry

__all__ = [
    "ARRAY_FREE_MAX",
    "ARRAY_OCCUPIED_MIN",
    "OFFICE_GOAL",
    "OFFICE_START",
    "OccupancyGrid",
    "box_pieces",
    "classify_grey",
    "decompose",
    "grid_from_array",
    "grid_pieces",
    "grid_rectangles",
    "mask_rectangles",
    "office_grid",
    "read_geojson",
    "read_map_yaml",
    "write_map_yaml",
]

#: ``nav_msgs/OccupancyGrid`` values at or above this are occupied in :func:`grid_from_array`
#: (map_server's default ``occupied_thresh`` 0.65 on the 0..100 scale).
ARRAY_OCCUPIED_MIN = 65.0

#: ``nav_msgs/OccupancyGrid`` values at or below this are free in :func:`grid_from_array`
#: (map_server's default ``free_thresh`` 0.196 on the 0..100 scale); values in between are unknown.
ARRAY_FREE_MAX = 19.6

#: Grey levels written by :func:`write_map_yaml` (those of ROS ``map_saver``): occupied, free,
#: unknown. With the default thresholds they read back as the same classes.
PGM_OCCUPIED, PGM_FREE, PGM_UNKNOWN = 0, 254, 205

#: Suggested start of the built-in office (lower-left room), metres; ≥ 0.5 m from any obstacle.
OFFICE_START = (1.0, 1.0)

#: Suggested goal of the built-in office (upper-right room), metres; ≥ 0.5 m from any obstacle.
OFFICE_GOAL = (11.0, 7.0)

#: Decimals (of a metre) grid coordinates are rounded to (see :func:`grid_rectangles`).
GRID_DECIMALS = 12

_MODES = ("trinary", "scale", "raw")
_UNKNOWN_POLICIES = ("obstacle", "free")


# ---------------------------------------------------------------------------------------------
# The grid
# ---------------------------------------------------------------------------------------------


def _array_digest(occupied: np.ndarray, unknown: np.ndarray, resolution: float,
                  origin: tuple[float, float]) -> str:
    """sha256 of the masks' bytes, the shape, the resolution and the origin (exact float reprs)."""
    h = hashlib.sha256()
    h.update(f"ofdr-grid {occupied.shape[0]} {occupied.shape[1]} {resolution!r} {origin[0]!r} "
             f"{origin[1]!r}\n".encode())
    h.update(np.packbits(np.ascontiguousarray(occupied, dtype=bool)).tobytes())
    h.update(np.packbits(np.ascontiguousarray(unknown, dtype=bool)).tobytes())
    return h.hexdigest()


@dataclass(frozen=True, eq=False)
class OccupancyGrid:
    """An occupancy grid with occupied and unknown cells, bottom row first.

    Attributes
    ----------
    occupied : numpy.ndarray of bool, shape (H, W)
        Occupied cells; row 0 is the bottom row (smallest ``y``), column 0 the left (smallest
        ``x``). Stored read-only.
    unknown : numpy.ndarray of bool, shape (H, W)
        Unknown cells (never also occupied). Cells neither occupied nor unknown are free.
    resolution : float
        Side of a cell in metres.
    origin : tuple of float
        World ``(x, y)`` of the lower-left corner of the lower-left cell.
    source : str
        Where the grid came from: a file path, ``"array"`` or ``"builtin:office"``.
    sha256 : str
        Hex digest of the image file's bytes for a grid read from a file; otherwise of the masks,
        shape, resolution and origin (computed when left empty).
    """

    occupied: np.ndarray
    unknown: np.ndarray
    resolution: float
    origin: tuple[float, float] = (0.0, 0.0)
    source: str = "array"
    sha256: str = ""

    def __post_init__(self) -> None:
        masks = {}
        for field in ("occupied", "unknown"):
            value = getattr(self, field)
            if not isinstance(value, np.ndarray) or value.dtype != np.bool_:
                got = f"dtype {value.dtype}" if isinstance(value, np.ndarray) else type(value).__name__
                raise ScenarioError(f"grid.{field}: expected a boolean numpy array, got {got}; convert "
                                    "occupancy values with grid_from_array")
            if value.ndim != 2:
                raise ScenarioError(f"grid.{field}: expected a 2-D array (rows, columns), got "
                                    f"{value.ndim} dimension{'s' if value.ndim != 1 else ''}")
            if value.size == 0:
                raise ScenarioError(f"grid.{field}: the grid is empty (shape {value.shape}); give at least "
                                    "one cell")
            arr = value.copy() if value.flags.writeable else value
            arr.setflags(write=False)
            masks[field] = arr
        if masks["occupied"].shape != masks["unknown"].shape:
            raise ScenarioError(f"grid.unknown: shape {masks['unknown'].shape} differs from grid.occupied's "
                                f"{masks['occupied'].shape}; give both masks the same shape")
        both = masks["occupied"] & masks["unknown"]
        if both.any():
            r, c = (int(i) for i in np.argwhere(both)[0])
            raise ScenarioError(f"grid.unknown: cell (row {r}, column {c}) is both occupied and unknown; a "
                                "cell is one or the other")
        res = self.resolution
        if isinstance(res, bool) or not isinstance(res, numbers.Real) or not (math.isfinite(res) and res > 0):
            raise ScenarioError(f"grid.resolution: expected a finite number > 0 (metres per cell), "
                                f"got {res!r}")
        try:
            ox, oy = (float(v) for v in self.origin)
        except (TypeError, ValueError):
            raise ScenarioError(f"grid.origin: expected (x, y) of the lower-left corner in metres, got "
                                f"{self.origin!r}") from None
        if any(isinstance(v, bool | str) for v in self.origin) or not (math.isfinite(ox)
                                                                        and math.isfinite(oy)):
            raise ScenarioError(f"grid.origin: expected two finite numbers (x, y) in metres, "
                                f"got {self.origin!r}")
        if not isinstance(self.source, str):
            raise ScenarioError(f"grid.source: expected a string, got {type(self.source).__name__}")
        object.__setattr__(self, "occupied", masks["occupied"])
        object.__setattr__(self, "unknown", masks["unknown"])
        object.__setattr__(self, "resolution", float(res))
        object.__setattr__(self, "origin", (ox, oy))
        if not isinstance(self.sha256, str):
            raise ScenarioError(f"grid.sha256: expected a hex digest string (or \"\" to compute it), got "
                                f"{type(self.sha256).__name__}")
        if not self.sha256:
            object.__setattr__(self, "sha256", _array_digest(masks["occupied"], masks["unknown"], float(res),
                                                             (ox, oy)))

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)``: rows and columns."""
        h, w = self.occupied.shape
        return int(h), int(w)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(xmin, xmax, ymin, ymax)`` of the whole grid in metres."""
        h, w = self.shape
        ox, oy = self.origin
        return tuple(round(v, GRID_DECIMALS) for v in (ox, ox + w * self.resolution, oy,
                                                        oy + h * self.resolution))  # type: ignore[return-value]

    @property
    def free(self) -> np.ndarray:
        """Free cells (neither occupied nor unknown), shape (H, W)."""
        return cast(np.ndarray, ~(self.occupied | self.unknown))

    def cell_bounds(self, row: int, col: int) -> tuple[float, float, float, float]:
        """World rectangle ``(xmin, xmax, ymin, ymax)`` of cell ``(row, col)`` (row 0 = bottom)."""
        ox, oy = self.origin
        r = self.resolution
        return ox + col * r, ox + (col + 1) * r, oy + row * r, oy + (row + 1) * r


# ---------------------------------------------------------------------------------------------
# ROS map_server files
# ---------------------------------------------------------------------------------------------


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _parse_pgm(data: bytes, label: str) -> np.ndarray:
    """Grey levels (0..255, image row 0 = top) of a P2 or P5 PGM, shape (H, W)."""
    magic = data[:2]
    pos = 2
    tokens: list[int] = []
    n = len(data)
    while len(tokens) < 3:
        while pos < n and (data[pos:pos + 1].isspace() or data[pos:pos + 1] == b"#"):
            if data[pos:pos + 1] == b"#":
                end = data.find(b"\n", pos)
                pos = n if end < 0 else end + 1
            else:
                pos += 1
        start = pos
        while pos < n and not data[pos:pos + 1].isspace() and data[pos:pos + 1] != b"#":
            pos += 1
        word = data[start:pos]
        if not word:
            raise ScenarioError(f"{label}: not a valid PGM (header ends early); re-save the image")
        if not word.isdigit():
            raise ScenarioError(f"{label}: not a valid PGM (header field {word[:20]!r} is not a whole "
                                "number); re-save the image")
        tokens.append(int(word))
    width, height, maxval = tokens
    if width == 0 or height == 0:
        raise ScenarioError(f"{label}: the image is empty ({width} x {height} pixels); give a map image "
                            "with at least one pixel")
    if not 0 < maxval < 65536:
        raise ScenarioError(f"{label}: not a valid PGM (maximum grey value {maxval} is outside 1..65535)")
    count = width * height
    if magic == b"P5":
        pos += 1  # the single whitespace after maxval
        size = 1 if maxval < 256 else 2
        raw = data[pos:pos + count * size]
        if len(raw) < count * size:
            raise ScenarioError(f"{label}: PGM pixel data is truncated ({len(raw)} of {count * size} bytes); "
                                "re-save the image")
        values = np.frombuffer(raw, dtype=np.uint8 if size == 1 else ">u2").astype(np.int64)
    else:
        text = b"\n".join(line.split(b"#", 1)[0] for line in data[pos:].splitlines())
        words = text.split()
        if len(words) < count:
            raise ScenarioError(f"{label}: PGM pixel data is truncated ({len(words)} of {count} values); "
                                "re-save the image")
        try:
            values = np.array([int(w) for w in words[:count]], dtype=np.int64)
        except ValueError:
            raise ScenarioError(f"{label}: not a valid PGM (pixel values must be whole numbers)") from None
    if values.size and int(values.max()) > maxval:
        raise ScenarioError(f"{label}: not a valid PGM (a pixel value {int(values.max())} exceeds the "
                            f"maximum {maxval})")
    if maxval != 255:
        values = (values * 255 + maxval // 2) // maxval
    return values.reshape(height, width).astype(np.float64)


def _pil_grey(im: PILImage.Image) -> np.ndarray:
    """Grey levels (0..255 floats, row 0 = top) the way map_server computes them: the mean of the
    colour channels, an alpha channel left out of the mean."""
    mode = im.mode
    if mode in ("1", "L"):
        return np.asarray(im.convert("L"), dtype=np.float64)
    if mode in ("LA", "La"):
        return np.asarray(im, dtype=np.float64)[..., 0]
    if mode.startswith("I"):  # 16-bit (or 32-bit) grey: scaled to 0..255
        a = np.clip(np.asarray(im, dtype=np.int64), 0, 65535)
        return ((a * 255 + 32767) // 65535).astype(np.float64)
    if mode == "RGB":
        return cast(np.ndarray, np.asarray(im, dtype=np.float64).mean(axis=-1))
    if mode not in ("RGBA",):
        im = im.convert("RGBA" if (mode.endswith("A") or "transparency" in im.info) else "RGB")
        if im.mode == "RGB":
            return cast(np.ndarray, np.asarray(im, dtype=np.float64).mean(axis=-1))
    return cast(np.ndarray, np.asarray(im, dtype=np.float64)[..., :3].mean(axis=-1))


def _read_image(path: Path, label: str) -> tuple[np.ndarray, bytes]:
    """Grey levels (H, W) (row 0 = top, 0..255) and the file's bytes."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ScenarioError(f"{label}: image file {str(path)!r} not found; fix the path (relative to the "
                            "YAML file)") from None
    except OSError as e:
        reason = _one_line(e.strerror or str(e))
        raise ScenarioError(f"{label}: cannot read image file {str(path)!r} ({reason})") from None
    if not data:
        raise ScenarioError(f"{label}: image file {str(path)!r} is empty (0 bytes)")
    if data[:2] in (b"P2", b"P5"):
        return _parse_pgm(data, f"{label} ({path.name})"), data
    import io

    from PIL import Image

    try:
        with Image.open(io.BytesIO(data)) as im:
            im.load()
            grey = _pil_grey(im)
    except Exception as e:  # Pillow raises OSError, ValueError, DecompressionBombError, SyntaxError...
        reason = _one_line(str(e)) or type(e).__name__
        raise ScenarioError(f"{label}: cannot read image {str(path)!r} ({reason}); give a PGM or PNG image"
                            ) from None
    if grey.ndim != 2 or grey.size == 0:
        raise ScenarioError(f"{label}: the image {str(path)!r} is empty; give a map image with pixels")
    return grey, data


def _number(label: str, key: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ScenarioError(f"{label}: {key}: expected a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ScenarioError(f"{label}: {key}: expected a finite number, got {value!r}")
    return v


def classify_grey(grey: np.ndarray, *, negate: bool = False, occupied_thresh: float = 0.65,
                  free_thresh: float = 0.196, mode: str = "trinary") -> tuple[np.ndarray, np.ndarray]:
    """Classify map_server grey levels into occupied and unknown masks (same row order as given).

    Parameters
    ----------
    grey : numpy.ndarray, shape (H, W)
        Grey levels 0..255 (the mean of the colour channels).
    negate, occupied_thresh, free_thresh, mode
        As in the map_server YAML. ``trinary`` and ``scale``: ``p = (255 − v)/255`` (``v/255`` when
        negated); occupied if ``p > occupied_thresh``, free if ``p < free_thresh``, unknown otherwise
        (scale mode's graded values in between are unknown for planning). ``raw``: ``v`` (after
        negation, ``255 − v``, truncated to a whole number) is the occupancy value itself, 0..100;
        values above 100 (255 is ``-1`` as a signed byte) are unknown, otherwise occupied if
        ``v/100 > occupied_thresh`` and free if ``v/100 < free_thresh``.

    Returns
    -------
    occupied, unknown : numpy.ndarray of bool, shape (H, W)
    """
    g = 255.0 - grey if negate else np.asarray(grey, dtype=np.float64)
    if mode == "raw":
        v = np.floor(g)
        invalid = v > 100
        p = v / 100.0
        occupied = (p > occupied_thresh) & ~invalid
        free = (p < free_thresh) & ~invalid
    else:
        p = (255.0 - g) / 255.0
        occupied = p > occupied_thresh
        free = p < free_thresh
    return occupied, ~(occupied | free)


def read_map_yaml(path: str | os.PathLike[str]) -> OccupancyGrid:
    """Read a ROS ``map_server`` map: a YAML file and the PGM or PNG image it names.

    YAML keys: ``image`` (path relative to the YAML file), ``resolution`` (m per pixel),
    ``origin`` ``[x, y, yaw]`` (the lower-left pixel's lower-left corner; ``yaw`` must be 0: ofdr
    plans in the map frame and does not rotate maps), ``negate`` (0 or 1, default 0),
    ``occupied_thresh`` (default 0.65), ``free_thresh`` (default 0.196) and ``mode``
    (``trinary`` default, ``scale`` or ``raw``); see :func:`classify_grey` for how pixels are
    classified. Images: PGM (P2, P5, 8 or 16 bit) read directly, anything else (PNG...) through
    Pillow. Colour pixels count as the mean of their colour channels, an alpha channel left out
    (map_server makes transparent pixels of the middle band unknown in scale mode, which is the
    class they get here anyway). Other keys are ignored, as map_server does.

    Parameters
    ----------
    path : str or os.PathLike
        The YAML file.

    Returns
    -------
    OccupancyGrid
        Bottom row first (the image flipped); ``sha256`` of the YAML text and the image file's
        bytes (a changed threshold or origin is another map), ``source`` the YAML path.

    Raises
    ------
    ScenarioError
        One line naming the file and the field for every mistake.
    """
    import yaml

    path = Path(path)
    label = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError(f"{label}: map YAML file not found; check the path") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ScenarioError(f"{label}: cannot read the map YAML file ({_one_line(str(e))})") from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(e, "problem", None) or str(e)
        raise ScenarioError(f"{label}: not valid YAML{where} ({_one_line(problem)})") from None
    if not isinstance(doc, dict):
        raise ScenarioError(f"{label}: expected a YAML mapping with keys image, resolution and origin, got "
                            f"{type(doc).__name__ if doc is not None else 'an empty file'}")
    for key in ("image", "resolution", "origin"):
        if key not in doc:
            raise ScenarioError(f"{label}: {key}: missing; a map_server YAML needs image, resolution and "
                                "origin")
    image = doc["image"]
    if not isinstance(image, str) or not image.strip():
        raise ScenarioError(f"{label}: image: expected the image file name, got {image!r}")
    resolution = _number(label, "resolution", doc["resolution"])
    if resolution <= 0:
        raise ScenarioError(f"{label}: resolution: expected metres per pixel > 0, got {doc['resolution']!r}")
    origin = doc["origin"]
    if not isinstance(origin, list | tuple) or len(origin) not in (2, 3):
        raise ScenarioError(f"{label}: origin: expected [x, y, yaw] (metres, radians), got {origin!r}")
    ox, oy = (_number(label, f"origin[{i}]", v) for i, v in enumerate(origin[:2]))
    yaw = _number(label, "origin[2]", origin[2]) if len(origin) == 3 else 0.0
    if abs(yaw) >= 1e-9:
        raise ScenarioError(f"{label}: origin: yaw {yaw!r} is not 0; ofdr plans in the map frame and does "
                            "not rotate maps (rotate the image, or set yaw 0 and plan in the map frame)")
    negate = doc.get("negate", 0)
    if isinstance(negate, bool):
        negate = int(negate)
    if isinstance(negate, str) or negate not in (0, 1):
        raise ScenarioError(f"{label}: negate: expected 0 or 1, got {negate!r}")
    thresholds = {}
    for key, default in (("occupied_thresh", 0.65), ("free_thresh", 0.196)):
        value = _number(label, key, doc.get(key, default))
        if not 0.0 <= value <= 1.0:
            raise ScenarioError(f"{label}: {key}: expected a probability in [0, 1], got {doc.get(key)!r}")
        thresholds[key] = value
    if thresholds["free_thresh"] >= thresholds["occupied_thresh"]:
        raise ScenarioError(f"{label}: free_thresh: {thresholds['free_thresh']!r} must be below "
                            f"occupied_thresh {thresholds['occupied_thresh']!r}")
    mode = doc.get("mode", "trinary")
    if not isinstance(mode, str) or mode.strip().lower() not in _MODES:
        raise ScenarioError(f"{label}: mode: expected one of trinary, scale, raw, got {mode!r}")
    image_path = Path(image)
    if not image_path.is_absolute():
        image_path = path.parent / image_path
    grey, data = _read_image(image_path, f"{label}: image")
    occupied, unknown = classify_grey(grey, negate=bool(negate), mode=mode.strip().lower(), **thresholds)
    return OccupancyGrid(occupied=occupied[::-1].copy(), unknown=unknown[::-1].copy(), resolution=resolution,
                         origin=(ox, oy), source=str(path),
                         sha256=hashlib.sha256(text.encode() + b"\0" + data).hexdigest())


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o644)  # mkstemp makes the file private; a map is an ordinary data file
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_map_yaml(grid: OccupancyGrid, path: str | os.PathLike[str]) -> Path:
    """Write ``grid`` as a map_server map: a P5 PGM next to the YAML file (same stem, ``.pgm``).

    Pixels are 0 (occupied), 254 (free) and 205 (unknown), as ROS ``map_saver`` writes them, with
    the default thresholds, ``negate: 0`` and ``mode: trinary``; :func:`read_map_yaml` gives the
    same masks, resolution and origin back. Both files are written atomically (a temporary file,
    then :func:`os.replace`), the image first.

    Returns
    -------
    pathlib.Path
        The YAML file's path.
    """
    path = Path(path)
    image = path.with_suffix(".pgm")
    pixels = np.full(grid.shape, PGM_FREE, dtype=np.uint8)
    pixels[grid.occupied] = PGM_OCCUPIED
    pixels[grid.unknown] = PGM_UNKNOWN
    h, w = grid.shape
    header = f"P5\n# ofdr {grid.source}\n{w} {h}\n255\n".encode()
    _atomic_write(image, header + pixels[::-1].tobytes())
    ox, oy = grid.origin
    text = (f"image: {image.name}\nmode: trinary\nresolution: {grid.resolution!r}\n"
            f"origin: [{ox!r}, {oy!r}, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n")
    _atomic_write(path, text.encode())
    return path


# ---------------------------------------------------------------------------------------------
# Arrays
# ---------------------------------------------------------------------------------------------


def grid_from_array(occupancy: object, resolution: float, origin: Sequence[float] = (0.0, 0.0), *,
                    unknown_value: float | None = -1, bottom_row_first: bool = True) -> OccupancyGrid:
    """An :class:`OccupancyGrid` from an array.

    Parameters
    ----------
    occupancy : array_like, shape (H, W)
        Either booleans (True = occupied, nothing unknown) or numbers in the
        ``nav_msgs/OccupancyGrid`` convention: 0..100 occupancy probability in percent, occupied
        when ``>= ARRAY_OCCUPIED_MIN`` (65), free when ``<= ARRAY_FREE_MAX`` (19.6), unknown in
        between (map_server's default thresholds 0.65 and 0.196), and ``unknown_value`` (and NaN)
        unknown.
    resolution : float
        Metres per cell.
    origin : (float, float)
        World ``(x, y)`` of the lower-left corner of the lower-left cell.
    unknown_value : float or None
        The value marking unknown cells (``-1`` in nav_msgs; None: no such value).
    bottom_row_first : bool
        True when row 0 is the bottom row (nav_msgs ``data`` reshaped to (H, W)); False for an image
        (row 0 at the top), which is flipped.

    Returns
    -------
    OccupancyGrid
        ``source = "array"``; ``sha256`` of the masks, shape, resolution and origin.

    Raises
    ------
    ScenarioError
        Not a 2-D array, values outside 0..100 other than ``unknown_value``, a bad resolution or origin.
    """
    try:
        a = np.asarray(occupancy)
    except (TypeError, ValueError):
        raise ScenarioError("occupancy: expected a 2-D array of booleans or 0..100 values") from None
    if a.ndim != 2:
        raise ScenarioError(f"occupancy: expected a 2-D array (rows, columns), got shape {a.shape}; reshape "
                            "nav_msgs data to (height, width)")
    if a.dtype == np.bool_:
        occupied = a.copy()
        unknown = np.zeros_like(occupied)
    elif np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating):
        v = a.astype(np.float64)
        unknown = np.isnan(v)
        if unknown_value is not None:
            unknown |= v == float(unknown_value)
        bad = ~unknown & ~((v >= 0) & (v <= 100))
        if bad.any():
            r, c = (int(i) for i in np.argwhere(bad)[0])
            raise ScenarioError(f"occupancy: value {a[r, c]!r} at row {r}, column {c} is outside 0..100 and "
                                f"is not unknown_value {unknown_value!r}; give nav_msgs occupancy (percent)")
        occupied = ~unknown & (v >= ARRAY_OCCUPIED_MIN)
        unknown |= ~occupied & (v > ARRAY_FREE_MAX)
    else:
        raise ScenarioError(f"occupancy: expected booleans or numbers, got dtype {a.dtype}")
    if not bottom_row_first:
        occupied, unknown = occupied[::-1], unknown[::-1]
    try:
        org = tuple(origin)
    except TypeError:
        raise ScenarioError(f"origin: expected (x, y) in metres, got {origin!r}") from None
    if len(org) != 2:
        raise ScenarioError(f"origin: expected (x, y) in metres, got {origin!r}")
    return OccupancyGrid(np.ascontiguousarray(occupied), np.ascontiguousarray(unknown), resolution,
                         (org[0], org[1]), source="array")


# ---------------------------------------------------------------------------------------------
# Rectangles and boxes
# ---------------------------------------------------------------------------------------------


def _obstacle_mask(grid: OccupancyGrid, unknown: str) -> np.ndarray:
    if not isinstance(grid, OccupancyGrid):
        raise ScenarioError(f"grid: expected an OccupancyGrid, got {type(grid).__name__}")
    if unknown not in _UNKNOWN_POLICIES:
        raise ScenarioError(f"unknown: expected 'obstacle' (unknown cells block) or 'free', got {unknown!r}")
    return grid.occupied | grid.unknown if unknown == "obstacle" else grid.occupied


def _cell_rectangles(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(row0, row1, col0, col1)`` of the rectangles of :func:`mask_rectangles`, each shape (R,)."""
    m = np.asarray(mask, dtype=bool)
    h, w = m.shape
    stride = w + 1
    padded = np.zeros((h, w + 2), dtype=np.int8)
    padded[:, 1:-1] = m
    # +1 where a run starts, -1 just after it ends; in row-major order starts and ends alternate.
    edges = np.flatnonzero(np.diff(padded, axis=1))
    start, end = edges[0::2], edges[1::2]
    n = start.size
    if n == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, empty, empty
    rows = start // stride
    c0 = start - rows * stride
    c1 = end - rows * stride
    # The run just below (previous row, same start column), if any: ``start`` is sorted.
    below = start - stride
    j = np.minimum(np.searchsorted(start, below), n - 1)
    cont = (start[j] == below) & (c1[j] == c1)  # same start and end one row below: same rectangle
    # Every run's first run of its vertical stack, by pointer jumping (log2 of the tallest stack).
    head = np.where(cont, j, np.arange(n))
    active = np.flatnonzero(cont)
    while active.size:
        nxt = head[head[active]]
        moved = nxt != head[active]
        head[active] = nxt
        active = active[moved]
    has_above = np.zeros(n, dtype=bool)
    has_above[j[cont]] = True
    tops = np.flatnonzero(~has_above)
    row1 = np.empty(n, dtype=np.int64)
    row1[head[tops]] = rows[tops] + 1
    heads = np.flatnonzero(~cont)  # runs are in row-major order, so rectangles are too
    return rows[heads], row1[heads], c0[heads], c1[heads]


def mask_rectangles(mask: np.ndarray) -> np.ndarray:
    """Disjoint cell rectangles covering exactly the True cells of a mask.

    Horizontal runs of True cells in each row; runs with the same start and end columns in
    consecutive rows merge into one rectangle. Vectorised (no Python loop over cells or runs):
    ``O(N log N)`` in the number of runs ``N``.

    Parameters
    ----------
    mask : numpy.ndarray of bool, shape (H, W)

    Returns
    -------
    numpy.ndarray of int64, shape (R, 4)
        Rows ``(row0, row1, col0, col1)``, half-open: the rectangle is rows ``row0 .. row1-1`` and
        columns ``col0 .. col1-1``; sorted by ``row0`` then ``col0``.
    """
    return np.stack(_cell_rectangles(mask), axis=1).reshape(-1, 4)


def grid_rectangles(grid: OccupancyGrid, unknown: str = "obstacle") -> np.ndarray:
    """Axis-aligned rectangles whose union is exactly the grid's obstacle cells, none overlapping.

    Parameters
    ----------
    grid : OccupancyGrid
    unknown : {"obstacle", "free"}
        Whether unknown cells are obstacles (the safe default) or free.

    Returns
    -------
    numpy.ndarray, shape (R, 4)
        Rows ``(xmin, xmax, ymin, ymax)`` in metres, sorted bottom to top then left to right (see
        :func:`mask_rectangles`). Isolated single cells are kept.
    """
    row0, row1, c0, c1 = _cell_rectangles(_obstacle_mask(grid, unknown))
    ox, oy = grid.origin
    res = grid.resolution
    out = np.empty((row0.size, 4), dtype=np.float64)
    out[:, 0] = ox + c0 * res
    out[:, 1] = ox + c1 * res
    out[:, 2] = oy + row0 * res
    out[:, 3] = oy + row1 * res
    # To 1e-12 m: cell edges are the decimals they stand for (files show 0.15, not
    # 0.15000000000000002); every edge is rounded alike, so neighbours still meet exactly.
    return np.round(out, GRID_DECIMALS)


#: Unit outward normals of a box's edges bottom, right, top, left (vertices counter-clockwise
#: from the lower-left corner), shared read-only by every box :func:`box_pieces` builds.
_BOX_NORMALS = np.array([[0.0, -1.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
_BOX_NORMALS.setflags(write=False)


def box_pieces(rects: np.ndarray) -> list[ConvexPolygon]:
    """Convex polygons for axis-aligned boxes, built directly (no per-polygon validation).

    Gives the same vertices, normals and offsets as :meth:`ConvexPolygon.box` — vertices
    counter-clockwise from ``(xmin, ymin)``, unit outward normals, ``offsets = normals · vertex``,
    read-only arrays — about 30 times faster; the boxes are checked all at once.

    Parameters
    ----------
    rects : numpy.ndarray, shape (R, 4)
        Rows ``(xmin, xmax, ymin, ymax)``.

    Returns
    -------
    list of ConvexPolygon, length R

    Raises
    ------
    ScenarioError
        A row with ``xmax <= xmin``, ``ymax <= ymin`` or a non-finite value.
    """
    b = np.asarray(rects, dtype=np.float64)
    if b.ndim != 2 or b.shape[1] != 4:
        raise ScenarioError(f"rects: expected shape (R, 4) rows (xmin, xmax, ymin, ymax), got {b.shape}")
    bad = ~np.isfinite(b).all(axis=1) | ~(b[:, 1] > b[:, 0]) | ~(b[:, 3] > b[:, 2])
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ScenarioError(f"rects[{i}]: box {b[i].tolist()} needs finite values, xmax > xmin and "
                            "ymax > ymin")
    x0, x1, y0, y1 = b.T
    verts = np.stack([np.stack([x0, y0], 1), np.stack([x1, y0], 1), np.stack([x1, y1], 1),
                      np.stack([x0, y1], 1)], axis=1)
    offsets = np.stack([-y0, x1, y1, -x0], axis=1)
    verts.setflags(write=False)
    offsets.setflags(write=False)
    return [ConvexPolygon(verts[i], _BOX_NORMALS, offsets[i]) for i in range(b.shape[0])]


def grid_pieces(grid: OccupancyGrid, unknown: str = "obstacle") -> list[ConvexPolygon]:
    """The rectangles of :func:`grid_rectangles` as convex boxes (built by :func:`box_pieces`).

    Piece ``i`` is meant to be named ``f"cell-rect-{i}"`` where names are needed (a
    :class:`ConvexPolygon` itself has no name).

    Returns
    -------
    list of ConvexPolygon
        Disjoint boxes whose union is exactly the obstacle cells.
    """
    return box_pieces(grid_rectangles(grid, unknown))


# ---------------------------------------------------------------------------------------------
# Polygons: constrained Delaunay triangulation + Hertel–Mehlhorn
# ---------------------------------------------------------------------------------------------

#: Sine below which a turn counts as straight when merging pieces (a merge needs every angle ≤ 180°).
_STRAIGHT_SINE = 1e-12


def _turn_ok(u: np.ndarray, v: np.ndarray, w: np.ndarray) -> bool:
    """Whether the boundary ``u → v → w`` turns left or goes straight on (convex at ``v``)."""
    e1 = v - u
    e2 = w - v
    cross = float(e1[0] * e2[1] - e1[1] * e2[0])
    norm = float(np.hypot(*e1) * np.hypot(*e2))
    if norm == 0.0:
        return False
    if cross > _STRAIGHT_SINE * norm:
        return True
    return cross >= -_STRAIGHT_SINE * norm and float(e1 @ e2) > 0


def _drop_straight(pts: np.ndarray) -> np.ndarray:
    """Remove (nearly) collinear vertices, as :meth:`ConvexPolygon.from_vertices` refuses them."""
    v = pts
    while v.shape[0] > 3:
        scale = float(np.ptp(v, axis=0).max())
        e1 = v - np.roll(v, 1, axis=0)
        e2 = np.roll(v, -1, axis=0) - v
        cross = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
        k = int(np.argmin(cross))
        if cross[k] > 4e-12 * scale * scale:
            break
        v = np.delete(v, k, axis=0)
    return v


def _hertel_mehlhorn(coords: np.ndarray, triangles: list[list[int]]) -> list[list[int]]:
    """Merge CCW triangles (vertex indices into ``coords``) across diagonals while convex."""
    pieces: dict[int, list[int]] = {i: t for i, t in enumerate(triangles)}
    owner: dict[tuple[int, int], int] = {}
    for i, t in enumerate(triangles):
        for j in range(3):
            owner[(t[j], t[(j + 1) % 3])] = i
    diagonals = [(a, b) for (a, b) in owner if a < b and (b, a) in owner]
    diagonals.sort(key=lambda e: -float(np.hypot(*(coords[e[0]] - coords[e[1]]))))  # long ones first
    for a, b in diagonals:
        p, q = owner.get((a, b)), owner.get((b, a))
        if p is None or q is None or p == q:
            continue
        pp, qq = pieces[p], pieces[q]
        i = pp.index(b)
        p_rot = pp[i:] + pp[:i]  # b ... a
        j = qq.index(a)
        q_rot = qq[j:] + qq[:j]  # a ... b
        if p_rot[-1] != a or q_rot[-1] != b:
            continue
        merged = p_rot + q_rot[1:-1]  # b ... a q1 ... (before b)
        if len(set(merged)) != len(merged):
            continue
        ia = len(p_rot) - 1
        n = len(merged)
        if not (_turn_ok(coords[merged[ia - 1]], coords[a], coords[merged[(ia + 1) % n]])
                and _turn_ok(coords[merged[-1]], coords[b], coords[merged[1]])):
            continue
        del owner[(a, b)], owner[(b, a)]
        for k in range(len(qq)):
            e = (qq[k], qq[(k + 1) % len(qq)])
            if e in owner:
                owner[e] = p
        pieces[p] = merged
        del pieces[q]
    return list(pieces.values())


def decompose(geometry: BaseGeometry, name: str = "polygon") -> list[ConvexPolygon]:
    """Split a shapely Polygon or MultiPolygon (holes allowed) into few convex pieces.

    A constrained Delaunay triangulation (:func:`shapely.constrained_delaunay_triangles`, which
    adds no vertices) merged by Hertel–Mehlhorn: diagonals are removed, longest first, while the
    merged piece stays convex; straight-angle vertices are dropped. The pieces' union is the input
    (up to rounding) and their interiors are disjoint; there are at most as many pieces as
    triangles and at most four times the fewest possible.

    Parameters
    ----------
    geometry : shapely.geometry.Polygon or shapely.geometry.MultiPolygon
        A valid polygonal geometry in metres.
    name : str
        Used in error messages.

    Returns
    -------
    list of ConvexPolygon

    Raises
    ------
    ScenarioError
        Not a (multi)polygon, empty, or invalid (shapely's reason in the message).
    """
    import shapely
    from shapely.geometry import MultiPolygon, Polygon
    from shapely.validation import explain_validity

    if not isinstance(geometry, Polygon | MultiPolygon):
        raise ScenarioError(f"{name}: expected a shapely Polygon or MultiPolygon, "
                            f"got {type(geometry).__name__}")
    if geometry.is_empty:
        raise ScenarioError(f"{name}: the polygon is empty; give at least one outline with area")
    if not geometry.is_valid:
        reason = _one_line(explain_validity(geometry))
        raise ScenarioError(f"{name}: invalid polygon ({reason}); fix the outline (no self-intersections)")
    if not np.all(np.isfinite(shapely.get_coordinates(geometry))):
        raise ScenarioError(f"{name}: coordinates contain NaN or infinite values")
    tris = shapely.constrained_delaunay_triangles(geometry)
    index: dict[tuple[float, float], int] = {}
    coords_list: list[tuple[float, float]] = []
    triangles: list[list[int]] = []
    for tri in tris.geoms:
        ring = shapely.get_coordinates(tri)[:3]
        ids = []
        for x, y in ring:
            key = (float(x), float(y))
            if key not in index:
                index[key] = len(coords_list)
                coords_list.append(key)
            ids.append(index[key])
        (x0, y0), (x1, y1), (x2, y2) = ring
        area2 = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if area2 == 0 or len(set(ids)) < 3:
            continue  # a flat triangle covers nothing
        triangles.append(ids if area2 > 0 else ids[::-1])
    coords = np.array(coords_list, dtype=np.float64).reshape(-1, 2)
    out: list[ConvexPolygon] = []
    for piece in _hertel_mehlhorn(coords, triangles):
        pts = _drop_straight(coords[piece])
        scale = float(np.ptp(pts, axis=0).max())
        e1 = pts - np.roll(pts, 1, axis=0)
        e2 = np.roll(pts, -1, axis=0) - pts
        if float(np.min(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])) <= 4e-12 * scale * scale:
            continue  # a sliver of (rounding-level) zero area
        out.append(ConvexPolygon.from_vertices(pts, f"{name} piece {len(out)}"))
    return out


def read_geojson(path: str | os.PathLike[str]) -> list[ConvexPolygon]:
    """Convex obstacle pieces from a GeoJSON file of polygons.

    Accepts a FeatureCollection, a single Feature or a bare geometry; each geometry must be a
    Polygon or MultiPolygon (holes allowed). Coordinates are taken as planar metres in the planning
    frame: project longitude/latitude data first (any ``crs`` member is ignored).

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    list of ConvexPolygon
        The pieces of every feature, in file order (see :func:`decompose`).

    Raises
    ------
    ScenarioError
        One line naming the file and the feature: missing file, bad JSON, an unsupported or missing
        geometry, bad coordinates, or an invalid polygon (shapely's reason).
    """
    from shapely.geometry import shape
    from shapely.validation import explain_validity

    path = Path(path)
    label = str(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ScenarioError(f"{label}: GeoJSON file not found; check the path") from None
    except json.JSONDecodeError as e:
        raise ScenarioError(f"{label}: not valid JSON at line {e.lineno}, column {e.colno} ({e.msg})"
                            ) from None
    except (OSError, UnicodeDecodeError) as e:
        raise ScenarioError(f"{label}: cannot read the GeoJSON file ({_one_line(str(e))})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("type"), str):
        raise ScenarioError(f"{label}: expected a GeoJSON object with a \"type\" (FeatureCollection, "
                            "Feature, Polygon or MultiPolygon)")
    kind = doc["type"]
    items: list[tuple[str, Any]]
    if kind == "FeatureCollection":
        features = doc.get("features")
        if not isinstance(features, list):
            raise ScenarioError(f"{label}: features: expected a list of Feature objects")
        items = []
        for i, feat in enumerate(features):
            if not isinstance(feat, dict) or feat.get("type") != "Feature":
                raise ScenarioError(f"{label}: features[{i}]: expected a Feature object")
            items.append((f"features[{i}]", feat.get("geometry")))
    elif kind == "Feature":
        items = [("feature", doc.get("geometry"))]
    else:
        items = [("geometry", doc)]
    pieces: list[ConvexPolygon] = []
    for where, geom in items:
        if geom is None:
            raise ScenarioError(f"{label}: {where}: has no geometry; give a Polygon or MultiPolygon")
        gtype = geom.get("type") if isinstance(geom, dict) else None
        if gtype not in ("Polygon", "MultiPolygon"):
            shown = gtype if isinstance(gtype, str) else type(geom).__name__
            raise ScenarioError(f"{label}: {where}: geometry type {shown} is not supported; obstacles are "
                                "areas: give a Polygon or MultiPolygon")
        try:
            shp = shape(geom)
        except Exception as e:  # shapely raises ValueError, TypeError, GEOSException, IndexError...
            reason = _one_line(str(e)) or type(e).__name__
            raise ScenarioError(f"{label}: {where}: bad {gtype} coordinates ({reason})") from None
        if shp.is_empty:
            raise ScenarioError(f"{label}: {where}: the {gtype} is empty; give an outline with area")
        if not shp.is_valid:
            reason = _one_line(explain_validity(shp))
            raise ScenarioError(f"{label}: {where}: invalid {gtype} ({reason}); fix the outline")
        pieces.extend(decompose(shp, f"{label}: {where}"))
    return pieces


# ---------------------------------------------------------------------------------------------
# The built-in office
# ---------------------------------------------------------------------------------------------

#: Unknown margin (m) around the office's outer walls, as a SLAM map has.
_OFFICE_MARGIN = 0.2

#: Walls and furniture ``(xmin, xmax, ymin, ymax)`` in metres. The building is
#: ``[0, 12] × [0, 8]``: outer walls 0.2 m, inner walls 0.1 m, a corridor ``y ∈ [3.3, 4.7]``,
#: three rooms below and three above, each with a 1.2 m door onto the corridor.
_OFFICE_BOXES: tuple[tuple[float, float, float, float], ...] = (
    # outer walls
    (0.0, 12.0, 0.0, 0.2), (0.0, 12.0, 7.8, 8.0), (0.0, 0.2, 0.0, 8.0), (11.8, 12.0, 0.0, 8.0),
    # lower corridor wall, doors x ∈ [2.4, 3.6], [5.4, 6.6], [8.6, 9.8]
    (0.2, 2.4, 3.2, 3.3), (3.6, 5.4, 3.2, 3.3), (6.6, 8.6, 3.2, 3.3), (9.8, 11.8, 3.2, 3.3),
    # upper corridor wall, doors x ∈ [1.0, 2.2], [6.2, 7.4], [8.6, 9.8]
    (0.2, 1.0, 4.7, 4.8), (2.2, 6.2, 4.7, 4.8), (7.4, 8.6, 4.7, 4.8), (9.8, 11.8, 4.7, 4.8),
    # room dividers
    (3.95, 4.05, 0.2, 3.2), (7.95, 8.05, 0.2, 3.2), (3.95, 4.05, 4.8, 7.8), (7.95, 8.05, 4.8, 7.8),
    # room A (lower left, the start): desk, cabinet
    (0.2, 0.9, 1.9, 3.1), (2.0, 3.0, 0.2, 0.6),
    # room B (lower middle): two desks, a table
    (4.3, 5.7, 0.2, 0.9), (6.2, 7.6, 0.2, 0.9), (5.2, 6.8, 1.6, 2.4),
    # room C (lower right, kitchen): L-shaped counter, fridge
    (10.9, 11.8, 0.8, 2.6), (9.0, 11.8, 0.2, 0.8), (8.05, 8.7, 0.2, 0.9),
    # room D (upper left, meeting room): shelves, meeting table, cabinet
    (0.5, 3.5, 7.4, 7.8), (1.2, 3.0, 5.6, 6.6), (3.3, 3.95, 5.0, 5.8),
    # room E (upper middle): desks
    (4.05, 4.75, 5.2, 7.5), (5.6, 7.0, 7.1, 7.8),
    # room F (upper right, the goal): desk, cabinet
    (8.05, 8.8, 6.0, 7.8), (11.2, 11.8, 4.8, 5.6),
    # corridor: a cabinet at the right end
    (11.4, 11.8, 3.3, 3.8),
)

#: Round tables, plant pots and chairs ``(x, y, radius)`` in metres (cells whose centre is inside).
_OFFICE_DISCS: tuple[tuple[float, float, float], ...] = (
    (2.6, 1.7, 0.4),  # room A round table
    (7.5, 2.8, 0.2),  # room B plant
    (9.7, 2.0, 0.45),  # room C round table
    (0.55, 4.0, 0.2),  # corridor plant
    (2.6, 5.25, 0.25), (2.1, 7.0, 0.25), (0.8, 6.1, 0.25),  # room D chairs
    (6.6, 5.9, 0.35),  # room E round table
    (10.0, 6.0, 0.4),  # room F round table
    (4.4, 2.85, 0.2),  # room B plant
    (1.2, 2.5, 0.22), (3.35, 1.7, 0.22),  # room A chairs
    (5.0, 1.15, 0.22), (6.9, 1.15, 0.22), (4.85, 2.0, 0.22), (7.15, 2.0, 0.22),  # room B chairs
    (9.0, 2.0, 0.22), (10.4, 2.0, 0.22), (9.7, 2.7, 0.22),  # room C chairs
    (3.4, 6.1, 0.22),  # room D chair
    (5.05, 6.4, 0.22), (6.3, 6.8, 0.22),  # room E chairs
    (9.1, 6.9, 0.22),  # room F chair
)

#: Isolated single occupied cells (sensor speckle): the cells containing these points.
_OFFICE_SPECKLE: tuple[tuple[float, float], ...] = (
    (1.62, 0.52), (5.03, 3.92), (10.47, 3.61), (2.98, 4.33), (5.42, 5.62), (9.03, 1.47), (5.51, 1.22),
)

#: Rotated furniture ``(x, y, length, width, angle in degrees)`` (cells whose centre is inside).
_OFFICE_ROTATED: tuple[tuple[float, float, float, float, float], ...] = (
    (7.35, 6.55, 1.0, 0.5, 60.0),  # room E sofa
    (7.6, 1.6, 0.6, 0.3, -30.0),  # room B bench
)


def _office_wall_bumps() -> tuple[tuple[float, float, float, float], ...]:
    """Small deterministic bumps on the walls' faces (a SLAM map's ragged walls), as boxes.

    Positions follow a golden-ratio sequence along each face; bumps are 0.05–0.15 m wide and
    0.05–0.1 m deep, none within 0.6 m of :data:`OFFICE_START` or :data:`OFFICE_GOAL`.
    """
    # (fixed coordinate of the face, along-from, along-to, outward direction, horizontal face?, count)
    faces = [(0.2, 0.2, 11.8, 1, True, 10), (7.8, 0.2, 11.8, -1, True, 10),
             (0.2, 0.2, 7.8, 1, False, 10), (11.8, 0.2, 7.8, -1, False, 10)]
    for x0, x1, y0, y1 in _OFFICE_BOXES[4:12]:  # the corridor walls' segments, both faces
        faces += [(y0, x0, x1, -1, True, 2), (y1, x0, x1, 1, True, 2)]
    bumps = []
    for k, (fixed, lo, hi, out, horizontal, count) in enumerate(faces):
        for i in range(count):
            t = ((i + 1) * 0.6180339887498949 + k * 0.3090169943749474) % 1.0
            width, depth = 0.05 * (1 + i % 3), 0.05 * (1 + i % 2)
            a = round((lo + 0.1 + t * (hi - lo - 0.2 - width)) / 0.05) * 0.05
            f0, f1 = (fixed, fixed + depth) if out > 0 else (fixed - depth, fixed)
            box = (a, a + width, f0, f1) if horizontal else (f0, f1, a, a + width)
            near = False
            for px, py in (OFFICE_START, OFFICE_GOAL):
                dx = max(box[0] - px, px - box[1], 0.0)
                dy = max(box[2] - py, py - box[3], 0.0)
                near = near or math.hypot(dx, dy) < 0.6
            if not near:
                bumps.append(box)
    return tuple(bumps)


def office_grid(resolution: float = 0.05) -> OccupancyGrid:
    """A deterministic built-in office floor, 12 m × 8 m, with a 0.2 m unknown margin outside.

    Outer walls 0.2 m thick, inner walls 0.1 m; a corridor along the middle (``y`` from 3.3 to
    4.7 m) with three rooms on each side, each with a 1.2 m door; desks, tables, cabinets, an
    L-shaped kitchen counter, round tables, chairs and plants, and a few isolated speckle cells.
    :data:`OFFICE_START` (lower-left room) and :data:`OFFICE_GOAL` (upper-right room) are at least
    0.5 m from every obstacle. Boxes mark every cell they overlap; discs the cells whose centre
    they contain.

    Parameters
    ----------
    resolution : float
        Metres per cell (0.05 gives 248 × 168 cells and a few hundred rectangles).

    Returns
    -------
    OccupancyGrid
        ``origin = (-0.2, -0.2)``, ``source = "builtin:office"``.
    """
    if isinstance(resolution, bool) or not isinstance(resolution, numbers.Real) or not (
            math.isfinite(resolution) and 0 < resolution <= 0.2):
        raise ScenarioError(f"resolution: expected metres per cell in (0, 0.2] for the office map, got "
                            f"{resolution!r}")
    res = float(resolution)
    m = _OFFICE_MARGIN
    ox = oy = -m
    w = math.ceil((12.0 + 2 * m) / res - 1e-9)
    h = math.ceil((8.0 + 2 * m) / res - 1e-9)
    occupied = np.zeros((h, w), dtype=bool)

    def cols(a: float, b: float, origin: float, n: int) -> slice:
        lo = math.floor((a - origin) / res + 1e-9)
        hi = math.ceil((b - origin) / res - 1e-9)
        return slice(max(lo, 0), min(hi, n))

    for x0, x1, y0, y1 in _OFFICE_BOXES:
        occupied[cols(y0, y1, oy, h), cols(x0, x1, ox, w)] = True
    xc = ox + (np.arange(w) + 0.5) * res
    yc = oy + (np.arange(h) + 0.5) * res
    for cx, cy, rad in _OFFICE_DISCS:
        occupied |= (xc[None, :] - cx) ** 2 + (yc[:, None] - cy) ** 2 <= rad * rad
    for x0, x1, y0, y1 in _office_wall_bumps():
        occupied[cols(y0, y1, oy, h), cols(x0, x1, ox, w)] = True
    for cx, cy, length, width, angle in _OFFICE_ROTATED:
        c, s = math.cos(math.radians(angle)), math.sin(math.radians(angle))
        along = (xc[None, :] - cx) * c + (yc[:, None] - cy) * s
        across = -(xc[None, :] - cx) * s + (yc[:, None] - cy) * c
        occupied |= (np.abs(along) <= length / 2) & (np.abs(across) <= width / 2)
    for px, py in _OFFICE_SPECKLE:
        occupied[math.floor((py - oy) / res), math.floor((px - ox) / res)] = True
    unknown = np.ones((h, w), dtype=bool)
    unknown[cols(0.0, 8.0, oy, h), cols(0.0, 12.0, ox, w)] = False
    unknown &= ~occupied
    return OccupancyGrid(occupied, unknown, res, (ox, oy), source="builtin:office")
