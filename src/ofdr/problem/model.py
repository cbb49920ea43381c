"""The environment state ``Z = [robot state; estimated obstacle states]`` and its matrices.

All propagation happens in ``Z``-space so that estimated obstacles (whose states join ``Z``) need
no change to the core. With only known obstacles the obstacle block is empty and ``Z = x``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ofdr.problem.geometry import ConvexPolygon, pad_polygons
from ofdr.problem.robots import NonlinearRobot, nonlinear_robot_from_dict
from ofdr.problem.scenario import Scenario


@dataclass(frozen=True, eq=False)
class StateModel:
    """The model of the environment state ``Z``: dynamics, sensors, noise, prior and obstacle faces.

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
    prior_mean: np.ndarray
    prior_cov: np.ndarray
    obstacle_z_index: tuple[tuple[int, int] | None, ...]
    """For each obstacle, the two indices of ``Z`` holding its position (None if known)."""
    robot: NonlinearRobot | None = None
    """The nonlinear robot model, or None for a linear robot. For a nonlinear robot the robot
    blocks of ``A, B, C`` are its Jacobians at the prior mean and zero input (a reference
    linearisation; planning and Monte Carlo use the model itself)."""

    @property
    def kind(self) -> str:
        """The robot's model name: ``"linear"`` or a nonlinear model's (``"unicycle"``, ...)."""
        return "linear" if self.robot is None else self.robot.model

    @property
    def landmarks(self) -> np.ndarray:
        """The positions the robot measures range and bearing to, shape (k, 2) (none: (0, 2))."""
        return self.robot.landmarks if self.robot is not None else np.zeros((0, 2))

    @property
    def heading_index(self) -> int | None:
        """The state index of the robot's heading (None: its state has no heading)."""
        return self.robot.heading_index if self.robot is not None else None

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
    def from_scenario(cls, scenario: Scenario) -> StateModel:
        """Stack the robot and every estimated obstacle into ``Z`` (robot first)."""
        r = scenario.robot
        dt = r.dt
        nonlinear = r.nonlinear
        rA, rB, rC = r.linearised(scenario.start_mean)
        assert r.H is not None
        blocks_A, blocks_G, blocks_W = [rA], [r.G], [r.W]
        means, covs = [scenario.start_mean], [scenario.start_cov]
        z_index: list[tuple[int, int] | None] = []
        sensors: list[tuple[str, int, np.ndarray]] = []
        start = r.n
        for ob in scenario.obstacles:
            if ob.kind == "known":
                z_index.append(None)
                continue
            d = ob.state_dim
            if ob.motion == "constant-velocity":
                Ao = np.block([[np.eye(2), dt * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
                Go = np.vstack([0.5 * dt**2 * np.eye(2), dt * np.eye(2)])
            else:
                Ao, Go = np.eye(2), np.eye(2)
            blocks_A.append(Ao)
            if ob.process_cov is not None:
                blocks_G.append(Go)
                blocks_W.append(ob.process_cov)
            else:
                blocks_G.append(np.zeros((d, 0)))
                blocks_W.append(np.zeros((0, 0)))
            # Obstacle requires a mean and cov when estimated, and a sensor_cov when it has a sensor
            assert ob.mean is not None and ob.cov is not None
            means.append(ob.mean)
            covs.append(ob.cov)
            z_index.append((start, start + 1))
            if ob.sensor != "none":
                assert ob.sensor_cov is not None
                sensors.append((ob.sensor, start, ob.sensor_cov))
            start += d
        nz = start
        A = _blockdiag(blocks_A)
        G = _blockdiag(blocks_G)
        W = _blockdiag(blocks_W)
        B = np.zeros((nz, r.m))
        B[: r.n] = rB
        P = np.zeros((2, nz))
        P[0, r.position_index[0]] = P[1, r.position_index[1]] = 1.0
        C_rows = [np.hstack([rC, np.zeros((rC.shape[0], nz - r.n))])]
        H_blocks, V_blocks = [r.H], [r.V]
        for kind, i0, Vo in sensors:
            row = np.zeros((2, nz))
            row[:, i0 : i0 + 2] = np.eye(2)
            if kind == "relative":
                row -= P
            C_rows.append(row)
            H_blocks.append(np.eye(2))
            V_blocks.append(Vo)
        C = np.vstack(C_rows)
        H = _blockdiag(H_blocks)
        V = _blockdiag(V_blocks)
        faces = obstacle_faces([ob.shape for ob in scenario.obstacles], z_index, r.position_index, nz)
        return cls(
            A=A, B=B, G=G, C=C, H=H, W=W, V=V,
            n_robot=r.n, position_index=r.position_index, **faces,
            obstacle_names=tuple(ob.name for ob in scenario.obstacles),
            prior_mean=np.concatenate(means),
            prior_cov=_blockdiag(covs) if scenario.prior_cov is None else np.array(scenario.prior_cov),
            obstacle_z_index=tuple(z_index), robot=nonlinear,
        )

    def obstacle_means(self, steps: int) -> np.ndarray:
        """Mean reference point of every obstacle at steps ``0..steps``, shape (steps+1, n_obs, 2).

        Obstacle states evolve autonomously (the robot's input does not act on them), so their
        means follow ``A`` alone; a known obstacle's reference point is the origin of its shape.
        """
        out = np.zeros((steps + 1, self.n_obstacles, 2))
        z = self.prior_mean.copy()
        for t in range(steps + 1):
            for i, zi in enumerate(self.obstacle_z_index):
                if zi is not None:
                    out[t, i] = z[list(zi)]
            z = self.A @ z
        return out

    def to_dict(self) -> dict[str, Any]:
        """Plain, JSON-serialisable form that :meth:`from_dict` reads back into an equal model.

        Keys: ``n_robot``, ``position_index``, the matrices ``A, B, G, C, H, W, V``, ``prior_mean``,
        ``robot`` (a nonlinear robot's ``robot``/``sensor``/``noise`` tables; absent when linear),
        ``prior_cov`` and ``obstacles``: for each, ``name``, ``vertices`` (its polygon, counter-
        clockwise, relative to its reference point when estimated) and ``z_index`` (the two indices
        of ``Z`` holding its position, or None when known). The face matrices are not stored; they
        are rebuilt from the polygons by :func:`obstacle_faces`.
        """
        return {
            "n_robot": self.n_robot,
            "position_index": list(self.position_index),
            "A": self.A.tolist(), "B": self.B.tolist(), "G": self.G.tolist(),
            "C": self.C.tolist(), "H": self.H.tolist(), "W": self.W.tolist(),
            "V": self.V.tolist(),
            "prior_mean": self.prior_mean.tolist(), "prior_cov": self.prior_cov.tolist(),
            "obstacles": [
                {"name": name, "vertices": self.vertices[i, : self.n_faces[i]].tolist(),
                 "z_index": None if zi is None else list(zi)}
                for i, (name, zi) in enumerate(zip(self.obstacle_names, self.obstacle_z_index, strict=True))
            ],
            **({} if self.robot is None else {"robot": self.robot.to_dict()}),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> StateModel:
        """The model written by :meth:`to_dict` (extra keys are ignored).

        The input is trusted to be well formed (``ofdr.results.schema`` checks a file's ``model``
        entry key by key before calling this); a polygon that is not convex raises ScenarioError.
        """
        def mat(key: str) -> np.ndarray:
            return np.array(data[key], dtype=float)

        A = mat("A")
        nz = A.shape[0]
        pos = tuple(int(i) for i in data["position_index"])
        obstacles = data["obstacles"]
        names = tuple(str(o["name"]) for o in obstacles)
        z_index = tuple(None if o["z_index"] is None else (int(o["z_index"][0]), int(o["z_index"][1]))
                        for o in obstacles)
        polys = [ConvexPolygon.from_vertices(o["vertices"], n) for o, n in zip(obstacles, names, strict=True)]
        return cls(
            A=A, B=mat("B").reshape(nz, -1), G=mat("G").reshape(nz, -1), C=mat("C").reshape(-1, nz),
            H=mat("H"), W=mat("W"), V=mat("V"),
            n_robot=int(data["n_robot"]), position_index=(pos[0], pos[1]),
            **obstacle_faces(polys, z_index, (pos[0], pos[1]), nz),
            obstacle_names=names, prior_mean=mat("prior_mean"), prior_cov=mat("prior_cov"),
            obstacle_z_index=z_index,
            robot=None if data.get("robot") is None else nonlinear_robot_from_dict(data["robot"]),
        )


def obstacle_faces(
    polygons: Sequence[ConvexPolygon],
    z_index: Sequence[tuple[int, int] | None],
    position_index: tuple[int, int],
    nz: int,
) -> dict[str, np.ndarray]:
    """The obstacle face matrices of a :class:`StateModel` — the one place they are built.

    Parameters
    ----------
    polygons : sequence of ConvexPolygon
        Each obstacle's shape, relative to its reference point when estimated.
    z_index : sequence of (int, int) or None
        Per obstacle, the two indices of ``Z`` holding its reference point (None: known obstacle).
    position_index : (int, int)
        Indices of the robot position in ``Z``.
    nz : int

    Returns
    -------
    dict
        The :class:`StateModel` fields ``rel (n_obs, 2, nz)``, ``face_normals (n_obs, F, 2)``,
        ``face_offsets (n_obs, F)``, ``face_rows (n_obs, F, nz)``, ``vertices (n_obs, F, 2)`` and
        ``n_faces (n_obs,)``, padded to a common face count ``F`` (see
        :func:`~ofdr.problem.geometry.pad_polygons`).
    """
    verts, normals, offsets = pad_polygons(list(polygons))
    n_obs = len(polygons)
    P = np.zeros((2, nz))
    P[0, position_index[0]] = P[1, position_index[1]] = 1.0
    rel = np.broadcast_to(P, (n_obs, 2, nz)).copy()
    for i, zi in enumerate(z_index):
        if zi is not None:
            rel[i, 0, zi[0]] -= 1.0
            rel[i, 1, zi[1]] -= 1.0
    rows = np.einsum("ifk,ikz->ifz", normals, rel)
    return {
        "rel": rel, "face_normals": normals, "face_offsets": offsets, "face_rows": rows,
        "vertices": verts, "n_faces": np.array([p.n_faces for p in polygons], dtype=int),
    }


def _blockdiag(blocks: list[np.ndarray]) -> np.ndarray:
    """Block-diagonal matrix of possibly non-square (or empty) blocks."""
    rows = sum(b.shape[0] for b in blocks)
    cols = sum(b.shape[1] for b in blocks)
    out = np.zeros((rows, cols))
    r = c = 0
    for b in blocks:
        out[r : r + b.shape[0], c : c + b.shape[1]] = b
        r += b.shape[0]
        c += b.shape[1]
    return out
