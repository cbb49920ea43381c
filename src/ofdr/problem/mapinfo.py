"""A scenario's map: where its pieces came from, and turning a map into obstacles.

A map (an occupancy grid, GeoJSON polygons, shapely geometries) enters a scenario as convex
*pieces* — known obstacles whose union is exactly the map's occupied set (merged cell rectangles
for grids, a convex decomposition for polygons, :mod:`ofdr.problem.maps`). The scenario keeps a
:class:`MapInfo` beside them: the map's kind, source, content hash, resolution and extent. The
pieces themselves are the scenario's obstacles, so a result file holds everything the reader and
``ofdr validate`` re-derive, without the map file; the hash says which map they came from.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ofdr.errors import ScenarioError
from ofdr.problem import maps
from ofdr.problem.geometry import ConvexPolygon

if TYPE_CHECKING:
    from ofdr.problem.maps import OccupancyGrid

MAP_KINDS = ("occupancy", "polygons")
UNKNOWN_CELLS = ("obstacle", "free")
#: Name of map piece ``i`` (1-based) among the scenario's obstacles.
PIECE_PREFIX = "map"


@dataclass(frozen=True)
class MapInfo:
    """Provenance of a scenario's map pieces (recorded in ``result.json`` as ``scenario.map``).

    Attributes
    ----------
    kind : {"occupancy", "polygons"}
    source : str
        The file it was read from (as given), ``"array"``, ``"shapely"`` or ``"builtin:office"``.
    sha256 : str
        Hex digest of the map file's bytes (of the image for a map_server map), or of the grid's
        masks for an array.
    pieces : int
        How many convex pieces the map became (the scenario's first ``pieces`` obstacles).
    unknown : {"obstacle", "free"} or None
        Occupancy grids: how unknown cells were taken.
    resolution : float or None
        Occupancy grids: metres per cell.
    extent : tuple of float
        ``(xmin, xmax, ymin, ymax)`` of the map.
    grid : OccupancyGrid or None
        The grid itself, for drawing it under the plan (kept in memory only; not written).
    """

    kind: str
    source: str
    sha256: str
    pieces: int
    extent: tuple[float, float, float, float]
    unknown: str | None = None
    resolution: float | None = None
    grid: OccupancyGrid | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        if self.kind not in MAP_KINDS:
            raise ScenarioError(f"map.kind: must be one of {', '.join(MAP_KINDS)}, got {self.kind!r}")
        if self.unknown is not None and self.unknown not in UNKNOWN_CELLS:
            raise ScenarioError(f"map.unknown: must be one of {', '.join(UNKNOWN_CELLS)}, "
                                f"got {self.unknown!r}")
        if not isinstance(self.pieces, int | np.integer) or isinstance(self.pieces, bool) or self.pieces < 0:
            raise ScenarioError(f"map.pieces: expected a count >= 0, got {self.pieces!r}")
        ext = tuple(float(v) for v in self.extent)
        finite = len(ext) == 4 and all(math.isfinite(v) for v in ext)
        if not finite or not (ext[1] > ext[0] and ext[3] > ext[2]):
            raise ScenarioError(f"map.extent: expected (xmin, xmax, ymin, ymax) with xmax > xmin and "
                                f"ymax > ymin, got {self.extent!r}")
        object.__setattr__(self, "extent", ext)
        object.__setattr__(self, "pieces", int(self.pieces))

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"kind": self.kind, "source": self.source, "sha256": self.sha256,
                             "pieces": self.pieces, "extent": list(self.extent)}
        if self.unknown is not None:
            d["unknown"] = self.unknown
        if self.resolution is not None:
            d["resolution"] = self.resolution
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MapInfo:
        """The record :meth:`to_dict` writes (``result.json``'s ``scenario.map``)."""
        missing = [k for k in ("kind", "source", "sha256", "pieces", "extent") if d.get(k) is None]
        if missing:
            raise ScenarioError(f"map.{missing[0]}: missing from the map record; give file = \"...\" (or "
                                "geojson = \"...\") to read a map, or the whole record result.json holds")
        try:
            return cls(kind=d["kind"], source=str(d["source"]), sha256=str(d["sha256"]),
                       pieces=d["pieces"], extent=tuple(d["extent"]), unknown=d.get("unknown"),
                       resolution=None if d.get("resolution") is None else float(d["resolution"]))
        except KeyError as err:
            raise ScenarioError(f"map.{err.args[0]}: missing from the map record; give file = \"...\" "
                                "(or geojson = \"...\") to read a map") from None


def _polygons_digest(pieces: list[ConvexPolygon]) -> str:
    h = hashlib.sha256(b"ofdr-polygons\n")
    for p in pieces:
        h.update(np.ascontiguousarray(p.vertices, dtype=np.float64).tobytes())
    return h.hexdigest()


def _extent(pieces: list[ConvexPolygon]) -> tuple[float, float, float, float]:
    if not pieces:
        return 0.0, 1.0, 0.0, 1.0
    v = np.concatenate([p.vertices for p in pieces])
    return float(v[:, 0].min()), float(v[:, 0].max()), float(v[:, 1].min()), float(v[:, 1].max())


def map_pieces(source: object, unknown: str = "obstacle") -> tuple[list[ConvexPolygon], MapInfo]:
    """A map's convex pieces and its :class:`MapInfo`.

    Parameters
    ----------
    source : path, OccupancyGrid, shapely geometry or sequence of shapely polygons
        A ROS map_server YAML file (``.yaml``/``.yml``), a GeoJSON file (``.geojson``/``.json``),
        an :class:`~ofdr.problem.maps.OccupancyGrid` (e.g. from
        :func:`~ofdr.problem.maps.grid_from_array`), or shapely (Multi)Polygons with holes.
    unknown : {"obstacle", "free"}
        Occupancy grids: how unknown cells count.

    Raises
    ------
    ScenarioError
        One line naming the file or field (missing image, bad YAML, resolution <= 0, ...).
    """
    if unknown not in UNKNOWN_CELLS:
        raise ScenarioError(f"map.unknown: must be one of {', '.join(UNKNOWN_CELLS)}, got {unknown!r}")
    if isinstance(source, str | Path):
        path = Path(source)
        suffix = path.suffix.lower()
        if suffix in (".yaml", ".yml"):
            source = maps.read_map_yaml(path)
        elif suffix in (".geojson", ".json"):
            pieces = maps.read_geojson(path)
            try:
                digest = hashlib.sha256(path.read_bytes()).hexdigest()
            except OSError as err:  # read_geojson read it a moment ago
                raise ScenarioError(f"map.geojson: cannot read {path} ({err.strerror})") from None
            return pieces, MapInfo("polygons", str(source), digest, len(pieces), _extent(pieces))
        else:
            raise ScenarioError(f"map: {path} is neither a map_server YAML (.yaml, .yml) nor GeoJSON "
                                "(.geojson, .json); give file = \"map.yaml\" or geojson = \"map.geojson\"")
    if isinstance(source, maps.OccupancyGrid):
        pieces = maps.grid_pieces(source, unknown)
        return pieces, MapInfo("occupancy", source.source, source.sha256, len(pieces), source.extent,
                               unknown=unknown, resolution=source.resolution, grid=source)
    geoms = list(source) if isinstance(source, list | tuple) else [source]
    if not geoms or not all(hasattr(g, "geom_type") for g in geoms):
        raise ScenarioError(f"map: expected a map file path, an OccupancyGrid or shapely polygons, got "
                            f"{type(source).__name__}")
    pieces = [p for g in geoms for p in maps.decompose(g)]  # type: ignore[arg-type]  # duck-typed above
    return pieces, MapInfo("polygons", "shapely", _polygons_digest(pieces), len(pieces), _extent(pieces))
