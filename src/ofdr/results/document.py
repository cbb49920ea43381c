"""The ``result.json`` document of a :class:`~ofdr.results.result.PlanResult`: the one writer of
the layout that :mod:`ofdr.results.reader` reads (see ``docs/output-files.md``)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, cast

import numpy as np

from ofdr import __version__
from ofdr.problem.geometry import ConvexPolygon
from ofdr.results.strict_json import json_ready

if TYPE_CHECKING:
    from ofdr.results.result import PlanResult

#: Version of the ``result.json`` layout. 2: ``run_id``; ``model`` is ``StateModel.to_dict()`` (with
#: ``prior_mean``, ``prior_cov`` and the obstacle polygons) plus the root; strict JSON (null for
#: infinite values); polygons also as ``vertices``.
#: 3: ``path.risk_per_obstacle`` may be written sparse (:func:`sparse_entry`) and ``tree.npz``'s
#: ``risk`` holds each step's total ``(n, T+1)`` (2: every obstacle's bound, ``(n, T+1, n_obs)``).
SCHEMA_VERSION = 3
#: The oldest ``result.json`` the reader takes: 2 is 3 without sparse arrays.
OLDEST_SCHEMA_VERSION = 2

#: Entries from which an array may be written sparse (:func:`sparse_entry`).
SPARSE_MIN_ENTRIES = 4096


def _arr(a: np.ndarray) -> list[Any]:
    return cast(list[Any], np.asarray(a, dtype=float).tolist())


def sparse_entry(a: np.ndarray) -> list[Any] | dict[str, Any]:
    """A 2-D array as nested lists, or — when it is large and at least two thirds of its entries
    share one value (a map's pieces outside every step's culling box all get the same bound) —
    ``{"shape": [rows, cols], "fill": v, "index": [[row, col], ...], "value": [...]}``: every
    entry is ``fill`` but those listed. The reader accepts both."""
    a = np.asarray(a, dtype=float)
    if a.size < SPARSE_MIN_ENTRIES:
        return _arr(a)
    vals, counts = np.unique(a, return_counts=True)
    fill = vals[int(np.argmax(counts))]
    rows, cols = np.nonzero(a != fill)
    if 3 * rows.size > a.size:
        return _arr(a)
    return {"shape": [int(n) for n in a.shape], "fill": float(fill),
            "index": np.stack([rows, cols], axis=1).tolist(), "value": a[rows, cols].tolist()}


def _polygon_entry(poly: ConvexPolygon) -> dict[str, Any]:
    return {**poly.to_dict(), "vertices": poly.vertices.tolist()}


def _obstacle_entry(ob: Any, zi: tuple[int, int] | None) -> dict[str, Any]:
    d: dict[str, Any] = {"name": ob.name, "kind": ob.kind, **_polygon_entry(ob.shape)}
    if zi is not None:
        d["z_index"] = list(zi)
        d["motion"] = ob.motion
        d["sensor"] = ob.sensor
    return d


def result_document(res: PlanResult) -> dict[str, Any]:
    """``result.json`` content of a :class:`PlanResult`: plain, strict-JSON-ready data."""
    env = res.model
    o = res.options
    model = env.to_dict()
    model.update({
        "root_mean": _arr(env.prior_mean),
        "root_cov": _arr(res.root_cov),
        "root_gain": _arr(res.root_gain),
        "dt": res.scenario.robot.dt,
        "horizon": res.horizon,
    })
    doc: dict[str, Any] = {
        "schema_version": SCHEMA_VERSION,
        "ofdr_version": __version__,
        "run_id": res.run_id,
        "mode": o.mode,
        "alpha": o.alpha,
        "risk_allocation": o.risk_allocation,
        "risk_bound": str(getattr(o, "resolved_risk_bound", o.risk_bound)),  # the bound used
        "walls": o.walls,
        "seed": o.seed,
        "iterations": res.stats["iterations"],
        "goal_reached": res.goal_reached,
        "message": res.message,
        "interrupted": res.interrupted,
        "options": o.to_dict(),
        "scenario": res.scenario.to_dict(),
        "model": model,
        "obstacles": [_obstacle_entry(ob, zi) for ob, zi in
                      zip(res.scenario.obstacles, env.obstacle_z_index, strict=True)],
        "goal": _polygon_entry(res.scenario.goal),
        "workspace": _polygon_entry(res.scenario.workspace),
        "tree": {"nodes": res.n_nodes, "goal_nodes": res.n_goal_nodes},
        "stats": res.stats,
        "timing": {"planning_s": res.planning_s},
        "path": None,
        "policy": None,
        "calibration": res.calibration,
    }
    if res.path is not None:
        p = res.path
        doc["path"] = {
            "cost": p.cost,
            "steps": p.steps,
            "nodes": [int(q) for q in p.nodes],
            "min_clearance": p.min_clearance,  # inf (nothing to be near) is written as null
            "mean": _arr(p.mean),
            "cov": _arr(p.cov),
            "estimate_cov": _arr(p.estimate_cov),
            "filter_cov": _arr(p.filter_cov),
            "risk": _arr(p.risk),
            "risk_per_obstacle": sparse_entry(p.risk_per_obstacle),
            "risk_method": None if p.risk_method is None else list(p.risk_method),
        }
        doc["policy"] = {"K": _arr(p.K), "k": _arr(p.k), "L": _arr(p.L)}
        if p.u_nominal is not None:
            # A nonlinear robot: u_t = sat(u_nominal_t + K_t (ẑ_t − z_nominal_t)), limits in model.robot.
            doc["policy"].update(u_nominal=_arr(p.u_nominal), z_nominal=_arr(p.mean))
    return cast(dict[str, Any], json_ready(doc))
