"""The environment state ``Z = [robot state; estimated obstacle states]`` and its matrices.

All propagation happens in ``Z``-space so that estimated obstacles (whose states join ``Z``) need
no change to the core. With only known obstacles the obstacle block is empty and ``Z = x``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import pad_polygons
from .scenario import Scenario


@dataclass(frozen=True, eq=False)
class Environment:
    """Z-space matrices of a scenario.

    Attributes
    ----------
    A, B, G : numpy.ndarray, shapes (nz, nz), (nz, m), (nz, q)
    C, H : numpy.ndarray, shapes (p, nz), (p, r)
    W, V : numpy.ndarray, shapes (q, q), (r, r)
    n_robot : int
        The robot state occupies ``Z[:n_robot]``.
    position_index : tuple of int
        Indices of the robot position in ``Z``.
    rel : numpy.ndarray, shape (n_obs, 2, nz)
        ``rel[i] @ Z`` is the robot position relative to obstacle ``i``'s reference point
        (for a known obstacle, the absolute robot position).
    face_normals : numpy.ndarray, shape (n_obs, F, 2)
        Unit outward normals, padded (zero normal) to a common face count ``F``.
    face_offsets : numpy.ndarray, shape (n_obs, F)
        Inside obstacle ``i`` ⇔ ``face_normals[i] @ (rel[i] @ Z) <= face_offsets[i]`` for all faces.
    face_rows : numpy.ndarray, shape (n_obs, F, nz)
        ``face_normals[i, f] @ rel[i]``: the face value is ``face_rows @ Z - face_offsets``.
    vertices : numpy.ndarray, shape (n_obs, F, 2)
        Polygon vertices in the same frame, padded by repeating the last vertex.
    n_faces : numpy.ndarray of int, shape (n_obs,)
    """

    A: np.ndarray
    B: np.ndarray
    G: np.ndarray
    C: np.ndarray
    H: np.ndarray
    W: np.ndarray
    V: np.ndarray
    n_robot: int
    position_index: tuple[int, int]
    rel: np.ndarray
    face_normals: np.ndarray
    face_offsets: np.ndarray
    face_rows: np.ndarray
    vertices: np.ndarray
    n_faces: np.ndarray
    obstacle_names: tuple[str, ...]

    @property
    def nz(self) -> int:
        return int(self.A.shape[0])

    @property
    def n_obstacles(self) -> int:
        return int(self.face_offsets.shape[0])

    @property
    def position_selector(self) -> np.ndarray:
        """``(2, nz)`` matrix picking the robot position out of ``Z``."""
        P = np.zeros((2, self.nz))
        P[0, self.position_index[0]] = 1.0
        P[1, self.position_index[1]] = 1.0
        return P

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> Environment:
        r = scenario.robot
        nz = r.n
        P = np.zeros((2, nz))
        P[0, r.position_index[0]] = P[1, r.position_index[1]] = 1.0
        polys = [ob.shape for ob in scenario.obstacles]
        verts, normals, offsets = pad_polygons(polys)
        n_obs = len(polys)
        rel = np.broadcast_to(P, (n_obs, 2, nz)).copy()
        rows = np.einsum("ifk,ikz->ifz", normals, rel)
        return cls(
            A=r.A, B=r.B, G=r.G, C=r.C, H=r.H, W=r.W, V=r.V,
            n_robot=r.n, position_index=r.position_index, rel=rel,
            face_normals=normals, face_offsets=offsets, face_rows=rows, vertices=verts,
            n_faces=np.array([p.n_faces for p in polys], dtype=int),
            obstacle_names=tuple(ob.name for ob in scenario.obstacles),
        )

    def to_dict(self) -> dict:
        return {
            "A": self.A.tolist(), "B": self.B.tolist(), "G": self.G.tolist(),
            "C": self.C.tolist(), "H": self.H.tolist(), "W": self.W.tolist(),
            "V": self.V.tolist(), "position_index": list(self.position_index),
        }
