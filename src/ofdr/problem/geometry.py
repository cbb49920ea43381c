"""Convex polygons and the vectorised geometric kernels the risk checks use.

A polygon is stored both as counter-clockwise vertices and as half-spaces with unit outward
normals: inside ⇔ ``normals @ p <= offsets``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, cast

import numpy as np

from ofdr.errors import ScenarioError


def wrap_differences(d: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``d`` with its angle rows wrapped to ``[−π, π)``, in place (numpy; the formula of the
    kernels' ``wrap_angle``).

    Parameters
    ----------
    d : numpy.ndarray, shape (nz,) or (nz, R)
        Differences of states (a true state minus a mean or an estimate).
    rows : numpy.ndarray, shape (nz,) bool or (k,) int
        Which rows are angles (a heading).

    Returns
    -------
    numpy.ndarray
        ``d`` itself.
    """
    rows = np.asarray(rows)
    if rows.size and (rows.dtype != bool or rows.any()):
        d[rows] = (d[rows] + np.pi) % (2.0 * np.pi) - np.pi
    return d


@dataclass(frozen=True, eq=False)
class ConvexPolygon:
    """A convex polygon in the plane.

    Attributes
    ----------
    vertices : numpy.ndarray, shape (K, 2)
        Vertices in counter-clockwise order.
    normals : numpy.ndarray, shape (K, 2)
        Unit outward normal of edge ``k`` (from vertex ``k`` to vertex ``k+1``).
    offsets : numpy.ndarray, shape (K,)
        Offsets: inside ⇔ ``normals @ p <= offsets``.
    """

    vertices: np.ndarray
    normals: np.ndarray
    offsets: np.ndarray

    @classmethod
    def from_vertices(cls, vertices: object, name: str = "polygon") -> ConvexPolygon:
        """Build a polygon from its vertices (either orientation), refusing non-convex input.

        Raises
        ------
        ScenarioError
            If there are fewer than 3 vertices, repeated or collinear vertices, zero area, a
            self-intersecting or non-convex outline.
        """
        try:
            v = np.array(vertices, dtype=float)
        except (TypeError, ValueError):
            raise ScenarioError(f"{name}: vertices must be a list of [x, y] pairs") from None
        if v.ndim == 2 and v.shape[0] and v.shape[1] != 2:
            raise ScenarioError(f"{name}.vertices: each vertex is an [x, y] pair (the plane), got "
                                f"{v.shape[1]} number{'s' if v.shape[1] != 1 else ''} per vertex; give "
                                "2 coordinates per vertex")
        if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 3:
            got = f"got {v.shape[0]}" if v.ndim == 2 else "got none"
            raise ScenarioError(f"{name}: needs at least 3 vertices given as [x, y] pairs ({got})")
        if not np.all(np.isfinite(v)):
            raise ScenarioError(f"{name}: vertices contain NaN or infinite values")
        edges = np.roll(v, -1, axis=0) - v
        lengths = np.linalg.norm(edges, axis=1)
        scale = max(float(np.ptp(v, axis=0).max()), 1e-300)
        if np.any(lengths <= 1e-12 * scale):
            raise ScenarioError(f"{name}: has repeated consecutive vertices (degenerate edge)")
        area2 = float(np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1]))
        if abs(area2) <= 1e-12 * scale**2:
            raise ScenarioError(f"{name}: has zero area (degenerate, or its outline crosses itself)")
        if area2 < 0:
            v = v[::-1].copy()
            edges = np.roll(v, -1, axis=0) - v
            lengths = np.linalg.norm(edges, axis=1)
        nxt = np.roll(edges, -1, axis=0)
        cross = edges[:, 0] * nxt[:, 1] - edges[:, 1] * nxt[:, 0]
        if np.any(cross <= 1e-12 * scale**2):
            raise ScenarioError(
                f"{name}: must be convex with no collinear vertices, listed in order around "
                "the outline (split a non-convex obstacle into convex pieces)"
            )
        turning = np.sum(np.arctan2(cross, np.sum(edges * nxt, axis=1)))
        if abs(turning - 2 * np.pi) > 1e-6:
            raise ScenarioError(f"{name}: outline winds more than once (self-intersecting)")
        normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1) / lengths[:, None]
        offsets = np.sum(normals * v, axis=1)
        for a in (v, normals, offsets):
            a.setflags(write=False)
        return cls(v, normals, offsets)

    @classmethod
    def box(cls, xmin: float, xmax: float, ymin: float, ymax: float, name: str = "box") -> ConvexPolygon:
        """Axis-aligned box ``[xmin, xmax] x [ymin, ymax]``."""
        if not (xmax > xmin and ymax > ymin):
            raise ScenarioError(f"{name}: box needs xmax > xmin and ymax > ymin")
        return cls.from_vertices([[xmin, ymin], [xmax, ymin], [xmax, ymax], [xmin, ymax]], name)

    @classmethod
    def rect(cls, x: float, y: float, w: float, h: float, name: str = "rect") -> ConvexPolygon:
        """Rectangle given as ``(x_left, y_bottom, width, height)``."""
        if not (w > 0 and h > 0):
            raise ScenarioError(f"{name}: rectangle width and height must be positive")
        return cls.box(x, x + w, y, y + h, name)

    @property
    def n_faces(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def area(self) -> float:
        v = self.vertices
        return 0.5 * float(np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1]))

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """``(xmin, xmax, ymin, ymax)``."""
        lo, hi = self.vertices.min(axis=0), self.vertices.max(axis=0)
        return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])

    def contains(self, points: np.ndarray, tol: float = 0.0) -> np.ndarray:
        """Points inside or on the boundary (``normals @ p <= offsets + tol``).

        Parameters
        ----------
        points : numpy.ndarray, shape (..., 2)

        Returns
        -------
        numpy.ndarray of bool, shape (...)
        """
        s = np.asarray(points) @ self.normals.T - self.offsets
        return cast(np.ndarray, np.all(s <= tol, axis=-1))

    def interior_contains(self, points: np.ndarray) -> np.ndarray:
        """Points strictly inside (``normals @ p < offsets``), shape (...)."""
        s = np.asarray(points) @ self.normals.T - self.offsets
        return cast(np.ndarray, np.all(s < 0.0, axis=-1))

    def contains_polygon(self, other: ConvexPolygon) -> bool:
        """True when every vertex of ``other`` lies in this polygon (so all of it does)."""
        return bool(np.all(self.contains(other.vertices, tol=1e-12)))

    def to_dict(self) -> dict[str, Any]:
        return {"normals": self.normals.tolist(), "offsets": self.offsets.tolist()}


#: One group of :func:`stack_polygons`: ``(index, vertices, normals, offsets)``.
PolygonGroup = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def stack_polygons(polys: Sequence[ConvexPolygon]) -> list[PolygonGroup]:
    """Polygons grouped by their number of faces, as arrays (a map's thousands of pieces tested at
    once instead of one by one).

    Returns
    -------
    list of (index, vertices, normals, offsets)
        Per group: ``index (k,)`` the polygons' positions in ``polys`` (ascending), ``vertices``
        and ``normals`` ``(k, F, 2)``, ``offsets`` ``(k, F)``.
    """
    groups: dict[int, list[int]] = {}
    for i, poly in enumerate(polys):
        groups.setdefault(poly.vertices.shape[0], []).append(i)
    return [(np.array(idx, dtype=np.intp), np.stack([polys[i].vertices for i in idx]),
             np.stack([polys[i].normals for i in idx]), np.stack([polys[i].offsets for i in idx]))
            for idx in groups.values()]


def point_segment_distance(q: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distance from points to segments, broadcasting over leading axes.

    Parameters
    ----------
    q, a, b : numpy.ndarray, shape (..., 2)
        Query points and segment endpoints.

    Returns
    -------
    numpy.ndarray, shape (...)
    """
    ab = b - a
    denom = np.sum(ab * ab, axis=-1)
    t = np.sum((q - a) * ab, axis=-1) / np.where(denom > 0, denom, 1.0)
    t = np.clip(t, 0.0, 1.0)
    d = q - (a + t[..., None] * ab)
    return cast(np.ndarray, np.sqrt(np.sum(d * d, axis=-1)))


def segment_hits_halfspaces(s0: np.ndarray, s1: np.ndarray, margin: np.ndarray) -> np.ndarray:
    """Whether segments enter the open intersection of half-spaces ``{s < margin}`` (Liang–Barsky).

    The segment is ``s(λ) = s0 + λ (s1 − s0)`` for ``λ ∈ [0, 1]``, evaluated face by face, where
    ``s = normal @ p − offset`` is the signed face value at the endpoints.

    Parameters
    ----------
    s0, s1 : numpy.ndarray, shape (..., F)
        Face values at the segment's start and end.
    margin : numpy.ndarray, shape (..., F)
        Inflation of each face (0 for the bare polygon).

    Returns
    -------
    numpy.ndarray of bool, shape (...)
        True where some point of the segment is strictly inside every inflated face.
    """
    ds = s1 - s0
    gap = margin - s0  # need λ * ds < gap
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = gap / ds
    inc = ds > 0
    dec = ds < 0
    upper = np.where(inc, ratio, np.inf).min(axis=-1)
    lower = np.where(dec, ratio, -np.inf).max(axis=-1)
    flat_ok = np.all(inc | dec | (gap > 0), axis=-1)
    lo = np.maximum(lower, 0.0)
    hi = np.minimum(upper, 1.0)
    return cast(np.ndarray, flat_ok & (lo < hi))


def segment_polygon_distance(
    p0: np.ndarray, p1: np.ndarray, vertices: np.ndarray, normals: np.ndarray, offsets: np.ndarray
) -> np.ndarray:
    """Euclidean distance between segments and convex polygons (0 where they intersect).

    Polygons may be padded to a common vertex count by repeating their last vertex, with padded
    faces given ``normals = 0`` and ``offsets = 1`` (a face that every point satisfies).

    Parameters
    ----------
    p0, p1 : numpy.ndarray, shape (..., 2)
        Segment endpoints.
    vertices : numpy.ndarray, shape (..., K, 2)
        Polygon vertices in order, broadcast against the segments.
    normals : numpy.ndarray, shape (..., K, 2)
    offsets : numpy.ndarray, shape (..., K)

    Returns
    -------
    numpy.ndarray, shape (...)
    """
    s0 = np.einsum("...kj,...j->...k", normals, p0) - offsets
    s1 = np.einsum("...kj,...j->...k", normals, p1) - offsets
    hit = segment_hits_halfspaces(s0, s1, np.zeros_like(s0))
    v_next = np.roll(vertices, -1, axis=-2)
    d_end0 = point_segment_distance(p0[..., None, :], vertices, v_next).min(axis=-1)
    d_end1 = point_segment_distance(p1[..., None, :], vertices, v_next).min(axis=-1)
    d_vert = point_segment_distance(vertices, p0[..., None, :], p1[..., None, :]).min(axis=-1)
    d = np.minimum(np.minimum(d_end0, d_end1), d_vert)
    return np.where(hit, 0.0, d)


def pad_polygons(polys: list[ConvexPolygon]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stack polygons with different vertex counts into padded arrays.

    Returns
    -------
    vertices : numpy.ndarray, shape (n, K, 2)
        Padding repeats the last vertex (zero-length edges).
    normals : numpy.ndarray, shape (n, K, 2)
        Padding faces have a zero normal.
    offsets : numpy.ndarray, shape (n, K)
        Padding faces have offset 1, so ``normal @ p - offset = -1``: always satisfied as "inside",
        never a face that could keep a point out.
    """
    n = len(polys)
    k = max((p.n_faces for p in polys), default=3)
    verts = np.zeros((n, k, 2))
    normals = np.zeros((n, k, 2))
    offsets = np.ones((n, k))
    for i, p in enumerate(polys):
        f = p.n_faces
        verts[i, :f] = p.vertices
        verts[i, f:] = p.vertices[-1]
        normals[i, :f] = p.normals
        offsets[i, :f] = p.offsets
    return verts, normals, offsets


#: Relative jitter added to a covariance before whitening (keeps Cholesky defined when the
#: position is known exactly, e.g. at a root without uncertainty).
WHITEN_JITTER = 1e-12


def whiten_polygons(
    cov: np.ndarray, vertices: np.ndarray, normals: np.ndarray, offsets: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Polygons in the whitened frame of a 2-D covariance (Mahalanobis distances become Euclidean).

    With ``Lc Lcᵀ = cov`` (plus ``WHITEN_JITTER · trace`` on the diagonal) and ``Wh = Lc⁻¹``, a
    point ``p`` maps to ``Wh p``; the face ``a·p <= b`` becomes ``(Lcᵀ a)·q <= b``, renormalised.

    Parameters
    ----------
    cov : numpy.ndarray, shape (..., n, 2, 2)
        Covariance of the point relative to each polygon's frame.
    vertices : numpy.ndarray, shape (n, F, 2)
        Padded polygons (see :func:`pad_polygons`).
    normals : numpy.ndarray, shape (n, F, 2)
    offsets : numpy.ndarray, shape (n, F)

    Returns
    -------
    Wh : numpy.ndarray, shape (..., n, 2, 2)
    vertices : numpy.ndarray, shape (..., n, F, 2)
    normals : numpy.ndarray, shape (..., n, F, 2)
        Unit normals (zero on padded faces).
    offsets : numpy.ndarray, shape (..., n, F)
        (1 on padded faces.)
    """
    jitter = WHITEN_JITTER * np.maximum(np.trace(cov, axis1=-2, axis2=-1), 1e-24)
    cov = cov + jitter[..., None, None] * np.eye(2)
    Lc = np.linalg.cholesky(cov)
    Wh = np.linalg.inv(Lc)
    verts = np.einsum("...iab,ifb->...ifa", Wh, vertices)
    nrm = np.einsum("...iba,ifb->...ifa", Lc, normals)
    length = np.linalg.norm(nrm, axis=-1)
    safe = np.where(length > 0, length, 1.0)
    return Wh, verts, nrm / safe[..., None], np.where(length > 0, offsets / safe, 1.0)


def nearest_boundary_point(q: np.ndarray, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest point on the boundary of polygons to query points, and its distance.

    The boundary is the closed chain of edges ``vertices[k] → vertices[k+1]`` (the last back to the
    first); padded polygons (last vertex repeated, see :func:`pad_polygons`) are fine, their padding
    edges have zero length. A point inside the polygon gets the nearest point of the boundary too.

    Parameters
    ----------
    q : numpy.ndarray, shape (..., 2)
    vertices : numpy.ndarray, shape (..., K, 2)
        Broadcast against ``q``.

    Returns
    -------
    point : numpy.ndarray, shape (..., 2)
    distance : numpy.ndarray, shape (...)
    """
    q = np.asarray(q, dtype=float)
    a = np.asarray(vertices, dtype=float)
    b = np.roll(a, -1, axis=-2)
    ab = b - a
    qa = q[..., None, :] - a
    den = np.sum(ab * ab, axis=-1)
    t = np.clip(np.sum(qa * ab, axis=-1) / np.where(den > 0, den, 1.0), 0.0, 1.0)
    pts = a + t[..., None] * ab
    d2 = np.sum((q[..., None, :] - pts) ** 2, axis=-1)
    k = np.argmin(d2, axis=-1)
    point = np.take_along_axis(pts, k[..., None, None], axis=-2)[..., 0, :]
    dist = np.sqrt(np.take_along_axis(d2, k[..., None], axis=-1)[..., 0])
    return point, dist
