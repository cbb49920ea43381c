"""Reading a plan back from ``result.json`` (or a :class:`PlanResult`) for validation."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ofdr.belief.closed_loop import propagate_policy
from ofdr.errors import ResultFileError
from ofdr.problem.checks import read_text_file
from ofdr.problem.geometry import pad_polygons_halfspaces
from ofdr.results.result import SCHEMA_VERSION, PlanResult, result_document


@dataclass(frozen=True, eq=False)
class PlanFile:
    """A plan as exported: model, policy, planned moments and the map.

    Attributes
    ----------
    A, B, G, C, H, W, V : numpy.ndarray
        Z-space model and noise covariances.
    position_index : tuple of int
    root_mean : numpy.ndarray, shape (nz,)
    root_cov : numpy.ndarray, shape (nz, nz)
    K, k, L : numpy.ndarray
        Policy, shapes (N, m, nz), (N, m), (N, nz, p).
    mean, cov : numpy.ndarray
        Planned true-state moments, (N + 1, nz) and (N + 1, nz, nz).
    risk_per_obstacle : numpy.ndarray, shape (N + 1, n_obs)
        The plan's risk bound per step and obstacle.
    obstacle_normals : numpy.ndarray, shape (n_obs, F, 2)
        Padded (zero normal, offset 1 on padding faces).
    obstacle_offsets : numpy.ndarray, shape (n_obs, F)
    obstacle_names : tuple of str
    workspace_normals, workspace_offsets : numpy.ndarray
    mode, risk_allocation : str
    alpha : float
    doc : dict
        The whole document.
    """

    A: np.ndarray
    B: np.ndarray
    G: np.ndarray
    C: np.ndarray
    H: np.ndarray
    W: np.ndarray
    V: np.ndarray
    position_index: tuple[int, int]
    root_mean: np.ndarray
    root_cov: np.ndarray
    K: np.ndarray
    k: np.ndarray
    L: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    risk_per_obstacle: np.ndarray
    obstacle_normals: np.ndarray
    obstacle_offsets: np.ndarray
    obstacle_names: tuple[str, ...]
    rel: np.ndarray
    """``rel[i] @ Z`` is the robot position relative to obstacle ``i``, shape (n_obs, 2, nz)."""
    workspace_normals: np.ndarray
    workspace_offsets: np.ndarray
    mode: str
    risk_allocation: str
    alpha: float
    doc: dict

    @property
    def steps(self) -> int:
        return int(self.K.shape[0])

    @property
    def n_obstacles(self) -> int:
        return int(self.obstacle_offsets.shape[0])

    def allocated(self) -> np.ndarray:
        """Risk the plan allowed each obstacle at each step, shape (N + 1, n_obs).

        ``optimal``: the bound plus an equal share of the step's unused risk (sums to α);
        ``uniform``: α / n; ``per-obstacle``: α.
        """
        r = self.risk_per_obstacle
        n = max(self.n_obstacles, 1)
        if self.risk_allocation == "uniform":
            return np.full_like(r, self.alpha / n)
        if self.risk_allocation == "per-obstacle":
            return np.full_like(r, self.alpha)
        slack = np.maximum(self.alpha - r.sum(axis=1), 0.0) / n
        return r + slack[:, None]


def _get(doc: dict, *keys: str) -> Any:
    cur: Any = doc
    for k in keys:
        if not isinstance(cur, dict) or k not in cur:
            raise ResultFileError(f"result file: missing key {'.'.join(keys)}")
        cur = cur[k]
    return cur


def plan_from_document(doc: dict[str, Any], source: str = "result") -> PlanFile:
    """Build a :class:`PlanFile` from a ``result.json`` document, checking it is consistent."""
    if not isinstance(doc, dict):
        raise ResultFileError(f"{source}: not a result document (expected a JSON object)")
    version = doc.get("schema_version")
    if not isinstance(version, int):
        raise ResultFileError(f"{source}: no schema_version; not an ofdr result.json")
    if version > SCHEMA_VERSION:
        raise ResultFileError(
            f"{source}: schema_version {version} is newer than this ofdr reads ({SCHEMA_VERSION}); "
            "upgrade ofdr"
        )
    if not doc.get("goal_reached") or doc.get("path") is None:
        raise ResultFileError(f"{source}: the plan has no path (goal_reached is false); nothing to validate")
    try:
        m = {k: np.array(_get(doc, "model", k), dtype=float) for k in "ABGCHWV"}
        arr = {k: np.array(_get(doc, "policy", k), dtype=float) for k in ("K", "k", "L")}
        mean = np.array(_get(doc, "path", "mean"), dtype=float)
        cov = np.array(_get(doc, "path", "cov"), dtype=float)
        rpo = np.array(_get(doc, "path", "risk_per_obstacle"), dtype=float)
        root_mean = np.array(_get(doc, "model", "root_mean"), dtype=float)
        root_cov = np.array(_get(doc, "model", "root_cov"), dtype=float)
        pos = tuple(int(i) for i in _get(doc, "model", "position_index"))
        obstacles = _get(doc, "obstacles")
        ws = _get(doc, "workspace")
    except (TypeError, ValueError) as err:
        raise ResultFileError(f"{source}: malformed array ({err})") from None
    N = arr["K"].shape[0] if arr["K"].ndim == 3 else -1
    nz = m["A"].shape[0] if m["A"].ndim == 2 else -1
    if (N < 0 or nz < 0 or mean.shape != (N + 1, nz) or cov.shape != (N + 1, nz, nz)
            or arr["L"].shape[:2] != (N, nz) or arr["k"].shape[0] != N):
        raise ResultFileError(f"{source}: path and policy shapes do not fit each other")
    try:
        normals, offsets = pad_polygons_halfspaces(
            [(np.array(o["normals"], float), np.array(o["offsets"], float)) for o in obstacles]
        )
    except (KeyError, TypeError, ValueError):
        raise ResultFileError(f"{source}: obstacles must each have normals and offsets") from None
    rel = np.zeros((len(obstacles), 2, nz))
    for i, o in enumerate(obstacles):
        rel[i, 0, pos[0]] = rel[i, 1, pos[1]] = 1.0
        if o.get("kind", "known") == "estimated":
            zi = o.get("z_index")
            if not (isinstance(zi, list) and len(zi) == 2 and all(0 <= int(j) < nz for j in zi)):
                raise ResultFileError(f"{source}: obstacle {i} is estimated but has no valid z_index")
            rel[i, 0, int(zi[0])] -= 1.0
            rel[i, 1, int(zi[1])] -= 1.0
    if rpo.shape != (N + 1, len(obstacles)):
        raise ResultFileError(f"{source}: path.risk_per_obstacle does not fit the path and obstacles")
    pm, pc = propagate_policy(m["A"], m["B"], m["G"], m["C"], m["H"], m["W"], m["V"],
                              root_mean, root_cov, arr["K"], arr["k"], arr["L"])
    scale_m = max(1.0, float(np.abs(mean).max()))
    scale_c = max(1e-12, float(np.abs(cov).max()))
    if np.abs(pm - mean).max() > 1e-6 * scale_m or np.abs(pc - cov).max() > 1e-6 * scale_c:
        raise ResultFileError(
            f"{source}: inconsistent: propagating root_mean/root_cov through the policy does not "
            "reproduce path.mean/path.cov (the file was edited or is corrupt)"
        )
    return PlanFile(
        A=m["A"], B=m["B"], G=m["G"], C=m["C"], H=m["H"], W=m["W"], V=m["V"],
        position_index=pos, root_mean=root_mean, root_cov=root_cov,
        K=arr["K"], k=arr["k"], L=arr["L"], mean=mean, cov=cov, risk_per_obstacle=rpo,
        obstacle_normals=normals, obstacle_offsets=offsets,
        obstacle_names=tuple(str(o.get("name", f"O{i + 1}")) for i, o in enumerate(obstacles)),
        rel=rel,
        workspace_normals=np.array(ws["normals"], float), workspace_offsets=np.array(ws["offsets"], float),
        mode=str(doc.get("mode")), risk_allocation=str(doc.get("risk_allocation")),
        alpha=float(doc.get("alpha")), doc=doc,
    )


def load_plan(source: str | Path | PlanResult) -> PlanFile:
    """A plan from a ``result.json`` path (or a directory holding one) or a :class:`PlanResult`."""
    if isinstance(source, PlanResult):
        return plan_from_document(json.loads(json.dumps(result_document(source))), "result")
    p = Path(source)
    if p.is_dir():
        p = p / "result.json"
    text = read_text_file(p, "result file", ResultFileError)
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as err:
        raise ResultFileError(f"result file {p}: not valid JSON, truncated or corrupt ({err})") from None
    return plan_from_document(doc, f"result file {p}")
