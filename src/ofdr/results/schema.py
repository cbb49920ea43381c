"""The ``result.json`` schema: the one module that writes (:func:`result_document`) and reads
(:func:`plan_from_document`, :func:`load_plan`) it.

Strict JSON
-----------
Every file ofdr writes is RFC 8259 JSON: no ``NaN``, ``Infinity`` or ``-Infinity`` tokens. A
quantity that is infinite is written as ``null`` (:func:`json_ready`), and ``null`` has one
documented meaning per key:

* ``path.min_clearance: null`` — there is nothing to be near: no obstacles, or a one-point path
  (the distance is infinite); read back as ``inf``;
* ``options.time_budget``, ``options.max_step``, ``options.mu_max: null`` — no limit (the
  options' own ``None``);
* in ``compare.json`` rows, ``null`` is "not applicable" (no path: no cost, no clearance).

A NaN is never written: it would be a bug, and the writer refuses it naming the key.

Reading
-------
:func:`plan_from_document` checks the whole document before anything is used: every missing key,
wrong type, wrong shape, non-finite number or inconsistency between model, path and policy raises
:class:`~ofdr.errors.ResultFileError` naming the key path, e.g.
``path.cov: expected shape (N+1, nz, nz) = (126, 4, 4), got (125, 4, 4)``. The ``scenario`` entry is
checked only as far as the reader uses it (its workspace and goal polygons); it is a complete
scenario file and is fully checked when it is loaded as one (``ofdr.problem.files``).
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn, cast

import numpy as np

from ofdr import __version__
from ofdr.belief.closed_loop import propagate_policy
from ofdr.errors import OfdrError, ResultFileError
from ofdr.problem.checks import read_text_file
from ofdr.problem.geometry import ConvexPolygon
from ofdr.problem.model import StateModel
from ofdr.results.result import PlanResult
from ofdr.risk import bounds

#: Version of the ``result.json`` layout. 2: ``run_id``; ``model`` is ``StateModel.to_dict()`` (with
#: ``prior_mean``, ``prior_cov`` and the obstacle polygons) plus the root; strict JSON (null for
#: infinite values); polygons also as ``vertices``.
SCHEMA_VERSION = 2

#: Relative tolerance of the reader's consistency checks (symmetry of covariances, the path
#: reproduced by propagating the root through the policy).
CONSISTENCY_RTOL = 1e-6

_RUN_ID = re.compile(r"[0-9a-f]{32}")


# --------------------------------------------------------------------------- strict JSON


def json_ready(obj: Any, key: str = "") -> Any:
    """``obj`` with numpy values made plain and infinite floats replaced by ``None`` (null).

    Raises
    ------
    ValueError
        On a NaN, naming its key path (NaN is never written; it would be a bug).
    """
    if isinstance(obj, dict):
        return {k: json_ready(v, f"{key}.{k}" if key else str(k)) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_ready(v, f"{key}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, np.ndarray):
        return json_ready(obj.tolist(), key)
    if isinstance(obj, bool | np.bool_):
        return bool(obj)
    if isinstance(obj, int | np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        x = float(obj)
        if math.isnan(x):
            raise ValueError(f"{key or 'value'} is NaN")
        return x if math.isfinite(x) else None
    return obj


def dumps_strict(doc: Any, indent: int | None = 1) -> str:
    """RFC 8259 JSON text of ``doc`` (see :func:`json_ready`)."""
    return json.dumps(json_ready(doc), indent=indent, allow_nan=False)


# --------------------------------------------------------------------------- writing


def _arr(a: np.ndarray) -> list[Any]:
    return cast(list[Any], np.asarray(a, dtype=float).tolist())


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
            "risk_per_obstacle": _arr(p.risk_per_obstacle),
            "risk_method": None if p.risk_method is None else list(p.risk_method),
        }
        doc["policy"] = {"K": _arr(p.K), "k": _arr(p.k), "L": _arr(p.L)}
        if p.u_nominal is not None:
            # A nonlinear robot: u_t = sat(u_nominal_t + K_t (ẑ_t − z_nominal_t)), limits in model.robot.
            doc["policy"].update(u_nominal=_arr(p.u_nominal), z_nominal=_arr(p.mean))
    return cast(dict[str, Any], json_ready(doc))


# --------------------------------------------------------------------------- the plan as read


@dataclass(frozen=True, eq=False)
class PlanFile:
    """A plan as exported: the state model, the policy, the planned moments and the map.

    Attributes
    ----------
    model : StateModel
        The environment-state model (matrices, prior, obstacle faces and polygons).
    root_mean : numpy.ndarray, shape (nz,)
    root_cov : numpy.ndarray, shape (nz, nz)
        Covariance of the true state around the root estimate.
    root_gain : numpy.ndarray, shape (nz, p)
    K, k, L : numpy.ndarray
        Policy, shapes (N, m, nz), (N, m), (N, nz, p).
    u_nominal : numpy.ndarray, shape (N, m), or None
        A nonlinear robot's nominal inputs (``model.robot`` says which robot; ``mean`` is the
        nominal state): ``u_t = sat(ū_t + K_t (ẑ_t − z̄_t)) = sat(K_t ẑ_t + k_t)``.
    mean, cov, estimate_cov, filter_cov : numpy.ndarray
        Planned moments, (N + 1, nz) and (N + 1, nz, nz).
    risk : numpy.ndarray, shape (N + 1,)
    risk_per_obstacle : numpy.ndarray, shape (N + 1, n_obs)
        The plan's risk bound per step and obstacle.
    cost : float
    min_clearance : float
        m; ``inf`` when there is nothing to be near (``null`` in the file).
    workspace, goal : ConvexPolygon
    options : dict
        Every planner option of the run (``None``: no limit).
    mode, risk_allocation, risk_bound : str
    alpha : float
    seed : int
    run_id : str
        The run that wrote the file.
    dt : float
    horizon : int
        Steps per edge ``T``.
    source : str
        What the plan was read from, as named in messages.
    path : pathlib.Path or None
        The file it was read from (None for a :class:`PlanResult`).
    sha256 : str
        SHA-256 of the JSON text it was read from.
    doc : dict
        The whole document.
    """

    model: StateModel
    root_mean: np.ndarray
    root_cov: np.ndarray
    root_gain: np.ndarray
    K: np.ndarray
    k: np.ndarray
    L: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    estimate_cov: np.ndarray
    filter_cov: np.ndarray
    risk: np.ndarray
    risk_per_obstacle: np.ndarray
    risk_method: tuple[str, ...] | None
    walls: str
    cost: float
    min_clearance: float
    workspace: ConvexPolygon
    goal: ConvexPolygon
    options: dict[str, Any]
    mode: str
    risk_allocation: str
    risk_bound: str
    alpha: float
    seed: int
    run_id: str
    dt: float
    horizon: int
    source: str
    path: Path | None
    sha256: str
    doc: dict[str, Any]
    u_nominal: np.ndarray | None = None

    @property
    def steps(self) -> int:
        return int(self.K.shape[0])

    @property
    def n_obstacles(self) -> int:
        return self.model.n_obstacles

    def allocated(self) -> np.ndarray:
        """Risk the plan allowed each obstacle at each step, shape (N + 1, n_obs).

        :func:`ofdr.risk.bounds.allocated` of the plan's bounds (the one allocation rule).
        """
        return bounds.allocated(self.risk_per_obstacle, self.risk_allocation, self.alpha)

    # Read-only views of ``model`` under the names this class had before it held the model.
    @property
    def A(self) -> np.ndarray:
        return self.model.A

    @property
    def B(self) -> np.ndarray:
        return self.model.B

    @property
    def G(self) -> np.ndarray:
        return self.model.G

    @property
    def C(self) -> np.ndarray:
        return self.model.C

    @property
    def H(self) -> np.ndarray:
        return self.model.H

    @property
    def W(self) -> np.ndarray:
        return self.model.W

    @property
    def V(self) -> np.ndarray:
        return self.model.V

    @property
    def position_index(self) -> tuple[int, int]:
        return self.model.position_index

    @property
    def rel(self) -> np.ndarray:
        """``rel[i] @ Z`` is the robot position relative to obstacle ``i``, shape (n_obs, 2, nz)."""
        return self.model.rel

    @property
    def obstacle_normals(self) -> np.ndarray:
        """Padded face normals (zero on padding faces), shape (n_obs, F, 2)."""
        return self.model.face_normals

    @property
    def obstacle_offsets(self) -> np.ndarray:
        """Padded face offsets (1 on padding faces), shape (n_obs, F)."""
        return self.model.face_offsets

    @property
    def obstacle_names(self) -> tuple[str, ...]:
        return self.model.obstacle_names

    @property
    def workspace_normals(self) -> np.ndarray:
        return self.workspace.normals

    @property
    def workspace_offsets(self) -> np.ndarray:
        return self.workspace.offsets


# --------------------------------------------------------------------------- reading


def _shape_text(shape: tuple[int, ...]) -> str:
    return "(" + ", ".join(str(n) for n in shape) + ("," if len(shape) == 1 else "") + ")"


def _known(shape: tuple[int | None, ...]) -> tuple[int, ...]:
    """A walked shape for a message (a length hidden below an empty list shows as 0)."""
    return tuple(0 if g is None else g for g in shape)


def _type_name(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return f"the boolean {json.dumps(v)}"
    if isinstance(v, str):
        return f"the string {json.dumps(v)[:40]}"
    if isinstance(v, list):
        return "a list"
    if isinstance(v, dict):
        return "an object"
    return repr(v)


class _Reader:
    """Typed, key-path-naming access to a result document."""

    def __init__(self, doc: Any, source: str) -> None:
        self.doc = doc
        self.source = source

    def fail(self, key: str, what: str) -> NoReturn:
        raise ResultFileError(f"{self.source}: {key}: {what}")

    def get(self, key: str, parent: Any = None, parent_key: str = "") -> Any:
        """The value at ``key`` (dotted, with ``[i]`` list indices) below ``parent`` (default: root)."""
        cur = self.doc if parent is None else parent
        done = parent_key
        for part in re.findall(r"[^.\[\]]+|\[\d+\]", key):
            if part.startswith("["):
                i = int(part[1:-1])
                if not isinstance(cur, list):
                    self.fail(done, f"expected a list, got {_type_name(cur)}")
                if i >= len(cur):
                    self.fail(f"{done}{part}", "missing")
                cur = cur[i]
                done = f"{done}{part}"
            else:
                if not isinstance(cur, dict):
                    self.fail(done or "document", f"expected an object, got {_type_name(cur)}")
                done = f"{done}.{part}" if done else part
                if part not in cur:
                    self.fail(done, "missing")
                cur = cur[part]
        return cur

    def obj(self, key: str) -> dict[str, Any]:
        v = self.get(key)
        if not isinstance(v, dict):
            self.fail(key, f"expected an object, got {_type_name(v)}")
        return v

    def lst(self, key: str) -> list[Any]:
        v = self.get(key)
        if not isinstance(v, list):
            self.fail(key, f"expected a list, got {_type_name(v)}")
        return v

    def string(self, key: str, choices: Sequence[str] | None = None) -> str:
        v = self.get(key)
        if not isinstance(v, str):
            self.fail(key, f"expected a string, got {_type_name(v)}")
        if choices is not None and v not in choices:
            self.fail(key, f"expected one of {', '.join(choices)}, got {json.dumps(v)}")
        return v

    def boolean(self, key: str) -> bool:
        v = self.get(key)
        if not isinstance(v, bool):
            self.fail(key, f"expected true or false, got {_type_name(v)}")
        return v

    def integer(self, key: str, lo: int | None = None, hi: int | None = None) -> int:
        v = self.get(key)
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(key, f"expected an integer, got {_type_name(v)}")
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            rng = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
            self.fail(key, f"expected an integer {rng}, got {v}")
        return v

    def number(self, key: str, null: float | None = None, positive: bool = False,
               nonnegative: bool = False) -> float:
        """A finite number; ``null`` (when given) is what a JSON null decodes to."""
        v = self.get(key)
        if v is None and null is not None:
            return null
        if isinstance(v, bool) or not isinstance(v, int | float):
            self.fail(key, f"expected a number{' or null' if null is not None else ''}, got {_type_name(v)}")
        x = float(v)
        if not math.isfinite(x):
            self.fail(key, f"expected a finite number, got {x!r}")
        if positive and not x > 0:
            self.fail(key, f"expected a positive number, got {x!r}")
        if nonnegative and not x >= 0:
            self.fail(key, f"expected a number >= 0, got {x!r}")
        return x

    def array(self, key: str, shape: Sequence[int | None], names: str) -> np.ndarray:
        """A finite float array of the given shape (``None``: any length >= 1 along that axis).

        ``names`` spells the shape symbolically for the message, e.g. ``"(N+1, nz, nz)"``.
        """
        v = self.get(key)
        got = self._walk(v, key, len(shape))
        # An empty axis hides the lengths below it ([] for a (0, m, nz) policy): unknown, not wrong.
        fits = all(g is None or n is None or g == n for g, n in zip(got, shape, strict=True))
        fits = fits and all(not (n is None and g in (None, 0)) for g, n in zip(got, shape, strict=True))
        if not fits:
            want = names
            if all(n is not None for n in shape):
                want = f"{names} = {_shape_text(tuple(int(n) for n in shape))}"  # type: ignore[arg-type]
            self.fail(key, f"expected shape {want}, got {_shape_text(_known(got))}")
        full = tuple(int(n if n is not None else g) for n, g in zip(shape, got, strict=True))  # type: ignore[arg-type]
        if 0 in full:
            return np.zeros(full)
        return np.array(v, dtype=float)

    def _walk(self, v: Any, key: str, depth: int) -> tuple[int | None, ...]:
        """Shape of a nested list of finite numbers (not booleans) of the given depth; a length
        below an empty list is None."""
        if depth == 0:
            if isinstance(v, bool) or not isinstance(v, int | float):
                self.fail(key, f"expected a number, got {_type_name(v)}")
            if not math.isfinite(v):
                self.fail(key, f"expected a finite number, got {float(v)!r}")
            return ()
        if not isinstance(v, list):
            self.fail(key, f"expected a {depth}-d array (nested lists), got {_type_name(v)}")
        if not v:
            return (0,) + (None,) * (depth - 1)
        first = self._walk(v[0], f"{key}[0]", depth - 1)
        for i in range(1, len(v)):
            s = self._walk(v[i], f"{key}[{i}]", depth - 1)
            if s != first:
                self.fail(f"{key}[{i}]", f"expected shape {_shape_text(_known(first))} like {key}[0] "
                          f"(a rectangular array), got {_shape_text(_known(s))}")
        return (len(v),) + first

    def covariance(self, key: str, n: int, names: str) -> np.ndarray:
        """A symmetric positive semi-definite (n, n) array (to :data:`CONSISTENCY_RTOL`)."""
        a = self.array(key, (n, n), names)
        scale = max(float(np.abs(a).max(initial=0.0)), 1e-300)
        if np.abs(a - a.T).max(initial=0.0) > CONSISTENCY_RTOL * scale:
            self.fail(key, "not symmetric")
        if n and float(np.linalg.eigvalsh(0.5 * (a + a.T)).min()) < -CONSISTENCY_RTOL * scale:
            self.fail(key, "not positive semi-definite (a covariance)")
        return a

    def polygon(self, key: str) -> ConvexPolygon:
        """A convex polygon from its vertices at ``key``."""
        v = self.array(key, (None, 2), "(K, 2)")
        try:
            poly = ConvexPolygon.from_vertices(v, key)
        except OfdrError as err:
            raise ResultFileError(f"{self.source}: {err}") from None
        if not np.array_equal(poly.vertices, v):
            self.fail(key, "expected the vertices counter-clockwise, as ofdr writes them")
        return poly

    def polygon_entry(self, key: str) -> ConvexPolygon:
        """An object with ``vertices``, ``normals`` and ``offsets`` that describe one polygon."""
        self.obj(key)
        poly = self.polygon(f"{key}.vertices")
        K = poly.n_faces
        normals = self.array(f"{key}.normals", (K, 2), f"(K, 2) with K = len({key}.vertices)")
        offsets = self.array(f"{key}.offsets", (K,), f"(K,) with K = len({key}.vertices)")
        scale = max(1.0, float(np.abs(poly.offsets).max()))
        if (np.abs(normals - poly.normals).max() > CONSISTENCY_RTOL
                or np.abs(offsets - poly.offsets).max() > CONSISTENCY_RTOL * scale):
            self.fail(key, f"{key}.normals/offsets are not the faces of {key}.vertices")
        return poly


def plan_from_document(doc: Any, source: str = "result", *, path: Path | None = None,
                       sha256: str = "") -> PlanFile:
    """Check a ``result.json`` document completely and build a :class:`PlanFile` from it.

    Parameters
    ----------
    doc : dict
        The parsed document.
    source : str
        Names the document in messages (e.g. ``"result file runs/a/result.json"``).
    path, sha256 :
        Recorded in the :class:`PlanFile` (where it was read from, hash of its text).

    Raises
    ------
    ResultFileError
        Naming the key path of the first missing, malformed or inconsistent entry, or saying the
        plan has no path (nothing to fly).
    """
    r = _Reader(doc, source)
    if not isinstance(doc, dict):
        raise ResultFileError(f"{source}: not a result document (expected a JSON object, got "
                              f"{_type_name(doc)})")
    if "schema_version" not in doc:
        raise ResultFileError(f"{source}: schema_version: missing; not an ofdr result.json")
    version = r.integer("schema_version", lo=1)
    if version > SCHEMA_VERSION:
        r.fail("schema_version", f"{version} is newer than this ofdr reads ({SCHEMA_VERSION}); upgrade ofdr")
    if version < SCHEMA_VERSION:
        r.fail("schema_version", f"{version} was written by an older ofdr; this one reads "
               f"{SCHEMA_VERSION} (plan again to rewrite it)")
    r.string("ofdr_version")
    run_id = r.string("run_id")
    if not _RUN_ID.fullmatch(run_id):
        r.fail("run_id", f"expected 32 lowercase hex digits (a uuid4), got {json.dumps(run_id)[:40]}")

    # The run.
    mode = r.string("mode", bounds.MODES)
    alpha = r.number("alpha")
    if not 0 < alpha < 1:
        r.fail("alpha", f"expected a number in (0, 1), got {alpha!r}")
    allocation = r.string("risk_allocation", bounds.ALLOCATIONS)
    risk_bound = r.string("risk_bound", bounds.BOUNDS)
    walls = r.string("walls", bounds.WALLS)
    seed = r.integer("seed", lo=0)
    r.integer("iterations", lo=0)
    goal_reached = r.boolean("goal_reached")
    r.string("message")
    r.boolean("interrupted")
    # Every planner option as the run used it. Not rebuilt as PlannerOptions: that would refuse
    # e.g. kernel "numba" on a machine without numba, which does not matter for reading a plan.
    options = r.obj("options")
    for key, value in (("mode", mode), ("alpha", alpha), ("risk_allocation", allocation),
                       ("risk_bound", risk_bound), ("seed", seed)):
        got = r.get(f"options.{key}")
        if key == "risk_bound" and got == "auto":
            continue  # the run's risk_bound is the bound "auto" stood for
        if isinstance(got, bool) or type(got) is not type(value):
            r.fail(f"options.{key}", f"expected {value!r} (as the run's {key}), got {got!r}")
        if got != value:
            # Both are read back and neither is derived from the other: name both.
            r.fail(f"{key} / options.{key}", f"{key} is {value!r} but options.{key} is {got!r} (the file "
                   f"states the run's {key} twice; they must agree): the file was edited or damaged; "
                   "restore the edited one, or plan again")

    # The map. (``scenario`` is a scenario file's content, checked when loaded as one.)
    r.obj("scenario")
    r.string("scenario.name")
    workspace = r.polygon_entry("workspace")
    goal = r.polygon_entry("goal")

    # The model.
    m = r.obj("model")
    A = r.array("model.A", (None, None), "(nz, nz)")
    nz = A.shape[0]
    if A.shape != (nz, nz):
        r.fail("model.A", f"expected shape (nz, nz), a square matrix, got {_shape_text(A.shape)}")
    n_robot = r.integer("model.n_robot", lo=1, hi=nz)
    pos_v = r.lst("model.position_index")
    if len(pos_v) != 2:
        r.fail("model.position_index", f"expected 2 indices, got {len(pos_v)}")
    for j in range(2):
        r.integer(f"model.position_index[{j}]", 0, n_robot - 1)
    B = r.array("model.B", (nz, None), f"(nz, m) = ({nz}, m)")
    G = r.array("model.G", (nz, None), f"(nz, q) = ({nz}, q)")
    C = r.array("model.C", (None, nz), f"(p, nz) = (p, {nz})")
    n_m, n_q, n_p = B.shape[1], G.shape[1], C.shape[0]
    H = r.array("model.H", (n_p, None), f"(p, r) = ({n_p}, r)")
    n_r = H.shape[1]
    r.covariance("model.W", n_q, f"(q, q) = ({n_q}, {n_q})")
    r.covariance("model.V", n_r, f"(r, r) = ({n_r}, {n_r})")
    r.array("model.prior_mean", (nz,), f"(nz,) = ({nz},)")
    r.covariance("model.prior_cov", nz, f"(nz, nz) = ({nz}, {nz})")
    root_mean = r.array("model.root_mean", (nz,), f"(nz,) = ({nz},)")
    root_cov = r.covariance("model.root_cov", nz, f"(nz, nz) = ({nz}, {nz})")
    root_gain = r.array("model.root_gain", (nz, n_p), "(nz, p)")
    dt = r.number("model.dt", positive=True)
    horizon = r.integer("model.horizon", lo=1)
    n_obs = len(r.lst("model.obstacles"))
    for i in range(n_obs):
        key = f"model.obstacles[{i}]"
        r.obj(key)
        r.string(f"{key}.name")
        r.polygon(f"{key}.vertices")
        zi = r.get(f"{key}.z_index")
        if zi is not None:
            if not isinstance(zi, list) or len(zi) != 2:
                r.fail(f"{key}.z_index",
                       f"expected null (a known obstacle) or 2 indices, got {_type_name(zi)}")
            for j in range(2):
                r.integer(f"{key}.z_index[{j}]", n_robot, nz - 1)
    try:
        model = StateModel.from_dict(m)
    except OfdrError as err:
        raise ResultFileError(f"{source}: model: {err}") from None

    # The scenario the run planned in must be the model's map (the same obstacles, in order).
    scen_obs = r.get("scenario").get("obstacles", [])
    if not isinstance(scen_obs, list) or len(scen_obs) != n_obs:
        got = len(scen_obs) if isinstance(scen_obs, list) else _type_name(scen_obs)
        r.fail("scenario.obstacles", f"has {got} obstacles but model.obstacles has {n_obs}: the scenario "
               "and the model describe different maps; the file was edited or damaged: plan again")
    for i, o in enumerate(scen_obs):
        name = (o.get("name") if isinstance(o, dict) else None) or f"O{i + 1}"
        if name != model.obstacle_names[i]:
            r.fail(f"scenario.obstacles[{i}].name", f"{name!r} differs from model.obstacles[{i}].name "
                   f"{model.obstacle_names[i]!r}: the file was edited or damaged: plan again")

    scen = r.get("scenario")
    regions = [("workspace", workspace.vertices), ("goal", goal.vertices)]
    regions += [(f"obstacles[{i}]", model.vertices[i, : model.n_faces[i]]) for i in range(n_obs)]
    for key, vertices in regions:
        _same_vertices(r, scen, key, vertices)

    # The obstacles as written for other readers: they must describe the same obstacles.
    if len(r.lst("obstacles")) != n_obs:
        r.fail("obstacles", f"expected {n_obs} entries (as model.obstacles), got {len(doc['obstacles'])}")
    for i in range(n_obs):
        key = f"obstacles[{i}]"
        r.obj(key)
        name = r.string(f"{key}.name")
        if name != model.obstacle_names[i]:
            r.fail(f"{key}.name", f"{name!r} differs from model.obstacles[{i}].name "
                   f"{model.obstacle_names[i]!r}")
        kind = r.string(f"{key}.kind", ("known", "estimated"))
        poly = r.polygon_entry(key)
        if not np.array_equal(poly.vertices, model.vertices[i, : model.n_faces[i]]):
            r.fail(f"{key}.vertices", f"differ from model.obstacles[{i}].vertices")
        zi = model.obstacle_z_index[i]
        if (kind == "estimated") != (zi is not None):
            r.fail(f"{key}.kind", f"{kind!r} does not fit model.obstacles[{i}].z_index "
                   f"{None if zi is None else list(zi)}")
        if zi is not None:
            if not isinstance(r.get(f"{key}.z_index"), list) or len(r.get(f"{key}.z_index")) != 2:
                r.fail(f"{key}.z_index", f"expected 2 indices, got {_type_name(r.get(f'{key}.z_index'))}")
            for j in range(2):
                r.integer(f"{key}.z_index[{j}]", lo=0)
            if r.get(f"{key}.z_index") != list(zi):
                r.fail(f"{key}.z_index", f"differs from model.obstacles[{i}].z_index {list(zi)}")
            r.string(f"{key}.motion")
            r.string(f"{key}.sensor")

    # Counters.
    r.obj("tree")
    r.integer("tree.nodes", lo=1)
    r.integer("tree.goal_nodes", lo=0)
    r.obj("stats")
    r.obj("timing")
    r.number("timing.planning_s", nonnegative=True)

    # The path and its policy.
    path_v, policy_v = r.get("path"), r.get("policy")
    if not goal_reached:
        if path_v is not None:
            r.fail("path", "given although goal_reached is false")
        raise ResultFileError(f"{source}: the plan has no path (goal_reached is false); nothing to validate")
    if path_v is None or policy_v is None:
        r.fail("path" if path_v is None else "policy", "null although goal_reached is true")
    r.obj("path")
    r.obj("policy")
    nodes = r.lst("path.nodes")
    if not nodes:
        r.fail("path.nodes", "expected at least the root")
    for i in range(len(nodes)):
        r.integer(f"path.nodes[{i}]", lo=0)
    N = r.integer("path.steps", lo=0)
    if N != (len(nodes) - 1) * horizon:
        r.fail("path.steps", "expected (len(path.nodes) - 1) * model.horizon = "
               f"{(len(nodes) - 1) * horizon}, got {N}")
    cost = r.number("path.cost", nonnegative=True)
    clearance = r.number("path.min_clearance", null=math.inf, nonnegative=True)
    mean = r.array("path.mean", (N + 1, nz), "(N+1, nz)")
    covs = {k: r.array(f"path.{k}", (N + 1, nz, nz), "(N+1, nz, nz)")
            for k in ("cov", "estimate_cov", "filter_cov")}
    risk = r.array("path.risk", (N + 1,), "(N+1,)")
    rpo = r.array("path.risk_per_obstacle", (N + 1, n_obs), "(N+1, n_obs)")
    risk_method = _risk_method(r, N, risk_bound)
    K = r.array("policy.K", (N, n_m, nz), "(N, m, nz)")
    k = r.array("policy.k", (N, n_m), "(N, m)")
    L = r.array("policy.L", (N, nz, n_p), "(N, nz, p)")

    u_nominal = None
    if model.robot is None and "u_nominal" in doc["policy"]:
        r.fail("model.robot", "missing, but the policy has u_nominal (a nonlinear robot's plan: its "
               "model name and parameters are needed to fly it)")
    if model.robot is None:
        pm, pc = propagate_policy(model.A, model.B, model.G, model.C, model.H, model.W, model.V,
                                  root_mean, root_cov, K, k, L)
    else:
        from ofdr.belief.nonlinear import propagate_nominal_policy

        u_nominal = r.array("policy.u_nominal", (N, n_m), "(N, m)")
        zn = r.array("policy.z_nominal", (N + 1, nz), "(N+1, nz)")
        if not np.array_equal(zn, mean):
            r.fail("policy.z_nominal", "differs from path.mean (the nominal state is the planned mean)")
        scale_u = max(1.0, float(np.abs(u_nominal).max(initial=0.0)))
        k_err = np.abs(np.einsum("tmz,tz->tm", K, mean[:-1]) + k - u_nominal).max(initial=0.0)
        if k_err > CONSISTENCY_RTOL * scale_u:
            r.fail("policy.k", "inconsistent with policy.u_nominal: expected k = u_nominal - K z_nominal")
        _check_nonlinear_robot(r, doc, model, u_nominal)
        pm, pc = propagate_nominal_policy(model, root_mean, root_cov, u_nominal, K, L)
        if options.get("estimator") == "ukf":  # the UKF's own gains and statistical linearisation
            from ofdr.belief.nonlinear import ukf_path_beliefs

            pc, L_ukf = ukf_path_beliefs(model, root_cov, mean, u_nominal, K)
            if N and np.abs(L_ukf - L).max() > CONSISTENCY_RTOL * max(1.0, float(np.abs(L).max())):
                r.fail("policy.L", "inconsistent with the UKF along the nominal (options.estimator "
                       "is \"ukf\"; the file was edited or is corrupt)")
    scale_m = max(1.0, float(np.abs(mean).max()))
    scale_c = max(1e-12, float(np.abs(covs["cov"]).max()))
    if (np.abs(pm - mean).max() > CONSISTENCY_RTOL * scale_m
            or np.abs(pc - covs["cov"]).max() > CONSISTENCY_RTOL * scale_c):
        r.fail("path", "inconsistent: propagating model.root_mean/root_cov through the policy does "
               "not reproduce path.mean/path.cov (the file was edited or is corrupt)")
    return PlanFile(
        model=model, root_mean=root_mean, root_cov=root_cov, root_gain=root_gain,
        K=K, k=k, L=L, u_nominal=u_nominal, mean=mean, cov=covs["cov"], estimate_cov=covs["estimate_cov"],
        filter_cov=covs["filter_cov"], risk=risk, risk_per_obstacle=rpo, risk_method=risk_method,
        walls=walls, cost=cost,
        min_clearance=clearance, workspace=workspace, goal=goal, options=options, mode=mode,
        risk_allocation=allocation, risk_bound=risk_bound, alpha=alpha, seed=seed, run_id=run_id,
        dt=dt, horizon=horizon, source=source, path=path, sha256=sha256, doc=doc,
    )


def _check_nonlinear_robot(r: _Reader, doc: dict[str, Any], model: StateModel, u_nominal: np.ndarray) -> None:
    """A nonlinear plan's robot: one description (model, scenario), its noise the model's, its
    nominal inputs within the share of the limits the planner keeps them in."""
    from ofdr.belief.nonlinear import NOMINAL_LIMIT_SHARE

    robot = model.robot
    assert robot is not None
    tables = robot.to_dict()
    scen = doc["scenario"]
    for key in ("robot", "sensor", "noise"):
        if json_ready(scen.get(key)) != json_ready(tables[key]):
            r.fail(f"scenario.{key}", f"differs from model.robot.{key} (one robot, written twice; the "
                   "file was edited or is corrupt)")
    for name, a, b in (("G", robot.G, model.G[: model.n_robot, : robot.G.shape[1]]),
                       ("W", robot.W, model.W[: robot.W.shape[0], : robot.W.shape[0]]),
                       ("V", robot.V, model.V[: robot.V.shape[0], : robot.V.shape[0]])):
        if a.shape != b.shape or not np.array_equal(a, b):
            r.fail(f"model.robot.{'robot' if name == 'G' else 'noise'}.{name}",
                   f"differs from model.{name} (the file was edited or is corrupt)")
    hi = NOMINAL_LIMIT_SHARE * robot.input_high
    if u_nominal.size and np.any(np.abs(u_nominal) > hi * (1 + 1e-9) + 1e-12):
        r.fail("policy.u_nominal", f"beyond {NOMINAL_LIMIT_SHARE:g} of model.robot's input limits "
               f"{robot.input_high.tolist()}, where the planner keeps the nominal (the file was edited)")


def _risk_method(r: _Reader, N: int, risk_bound: str) -> tuple[str, ...] | None:
    """``path.risk_method``: one method name per step under the union bound, else null."""
    from ofdr.risk.kernels import UNION_METHODS

    v = r.get("path.risk_method")
    if risk_bound != "union":
        if v is not None:
            r.fail("path.risk_method", f"expected null for risk_bound {risk_bound!r}, got a value")
        return None
    if not isinstance(v, list) or len(v) != N + 1:
        r.fail("path.risk_method", f"expected a list of N+1 = {N + 1} method names, got {str(v)[:40]}")
    decided = [m for m in UNION_METHODS if m not in ("undecided", "pending")]
    for i, m in enumerate(v):
        if m not in decided:
            r.fail(f"path.risk_method[{i}]", f"expected one of {', '.join(decided)}, got {m!r}")
    return tuple(v)


def _same_vertices(r: Any, scen: Any, key: str, vertices: np.ndarray) -> None:
    """The scenario's region ``key`` (when given by vertices) must be the one the run used."""
    node: Any = scen
    for part in key.replace("]", "").replace("[", ".").split("."):
        if isinstance(node, dict):
            node = node.get(part)
        elif isinstance(node, list) and part.isdigit() and int(part) < len(node):
            node = node[int(part)]
        else:
            return
    if not isinstance(node, dict) or "vertices" not in node:
        return  # a box or rect: its vertices are derived (and checked when loaded as a scenario)
    try:
        given = np.asarray(node["vertices"], dtype=float)
    except (TypeError, ValueError):
        r.fail(f"scenario.{key}.vertices", "expected a list of [x, y] pairs")
    if given.shape != np.shape(vertices) or not np.allclose(given, vertices, rtol=1e-9, atol=1e-12):
        top = key if not key.startswith("obstacles") else f"model.{key}"
        r.fail(f"scenario.{key}.vertices", f"differ from {top}.vertices (the region the run planned "
               "in): the file was edited or damaged: plan again")


def load_plan(source: str | Path | PlanResult) -> PlanFile:
    """A plan from a ``result.json`` path (or a directory holding one) or a :class:`PlanResult`.

    A :class:`PlanResult` is read from its document (:func:`result_document`, already plain
    JSON-ready data: no text round trip) by the same checking reader as a file, so both give equal
    plans; its ``sha256`` is that of the ``result.json`` bytes writing it would give (the same as
    the file's once written, so a validation in memory names the file it belongs to).
    """
    if isinstance(source, PlanResult):
        doc = result_document(source)
        text = dumps_strict(doc) + "\n"  # exactly what ofdr.results.files writes
        return plan_from_document(doc, "result", sha256=hashlib.sha256(text.encode()).hexdigest())
    p = Path(source)
    try:
        is_dir = p.is_dir()
    except OSError as err:  # a name too long, ...
        from ofdr.problem.checks import os_error_text

        raise ResultFileError(f"result file {os_error_text(err, p)}") from None
    if is_dir:
        if not (p / "result.json").exists() and (p / "compare.json").exists():
            subs = sorted(q.name for q in p.iterdir() if (q / "result.json").is_file())
            raise ResultFileError(f"result file {p}: a compare directory; validate one of its plans: "
                                  + ", ".join(str(p / q) for q in subs))
        p = p / "result.json"
    raw = read_text_file(p, "result file", ResultFileError)
    try:
        doc = json.loads(raw)
    except json.JSONDecodeError as err:
        raise ResultFileError(f"result file {p}: not valid JSON, truncated or corrupt ({err})") from None
    except RecursionError:
        raise ResultFileError(f"result file {p}: not a result document (nested too deeply)") from None
    return plan_from_document(doc, f"result file {p}", path=p,
                              sha256=hashlib.sha256(raw.encode()).hexdigest())
