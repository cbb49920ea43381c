"""Reading ``result.json`` into a :class:`~ofdr.results.plan.Plan`: :func:`load_plan` (a file, a
directory, or a :class:`~ofdr.results.result.PlanResult` in memory) and :func:`plan_from_document`.

The whole document is checked before anything is used, in three layers:

1. the version (``schema_version``: a different one may have a different layout);
2. every section through its strict pydantic model (:mod:`ofdr.results.sections`): each key present,
   of its JSON type, every number finite;
3. what depends on other keys: shapes (``path.cov: expected shape (N+1, nz, nz) = (126, 4, 4), got
   (125, 4, 4)``), index ranges, the sections agreeing (the run's keys with ``options``, the scenario's
   map with the model's, the obstacles with the model's), covariances symmetric and positive
   semi-definite, and the independent re-derivation of the moments from the policy
   (:mod:`ofdr.results.recheck`).

Each problem raises :class:`~ofdr.errors.ResultFileError`, one line naming the key path. The
``scenario`` entry is checked only as far as the reader uses it (its name and regions); it is a
complete scenario file and is fully checked when it is loaded as one (``ofdr.problem.files``).
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
from pydantic import ValidationError

from ofdr.errors import OfdrError, ResultFileError
from ofdr.problem.checks import os_error_text, read_text_file
from ofdr.problem.geometry import ConvexPolygon
from ofdr.problem.model import StateModel
from ofdr.results.document import OLDEST_SCHEMA_VERSION, SCHEMA_VERSION, result_document
from ofdr.results.plan import Plan
from ofdr.results.recheck import CONSISTENCY_RTOL, recheck_policy
from ofdr.results.result import PlanResult
from ofdr.results.sections import (
    PolicySection,
    PolygonSection,
    ResultDocument,
    SparseArray2,
    error_line,
    type_name,
)
from ofdr.risk import bounds
from ofdr.risk.kernels import UNION_METHODS

_RUN_ID = re.compile(r"[0-9a-f]{32}")


def _shape_text(shape: tuple[int, ...]) -> str:
    return "(" + ", ".join(str(n) for n in shape) + ("," if len(shape) == 1 else "") + ")"


def _known(shape: tuple[int | None, ...]) -> tuple[int, ...]:
    """A walked shape for a message (a length hidden below an empty list shows as 0)."""
    return tuple(0 if g is None else g for g in shape)


class _Checks:
    """The checks that depend on other keys, each failing with the key path named."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, key: str, what: str) -> NoReturn:
        raise ResultFileError(f"{self.source}: {key}: {what}")

    def array(self, key: str, v: Any, shape: Sequence[int | None], names: str) -> np.ndarray:
        """The nested lists ``v`` (numbers, checked by the section models) as an array of the given
        shape (``None``: any length >= 1 along that axis).

        ``names`` spells the shape symbolically for the message, e.g. ``"(N+1, nz, nz)"``.
        """
        got = self._walk(v, key, len(shape))
        # An empty axis hides the lengths below it ([] for a (0, m, nz) policy): unknown, not wrong.
        fits = all(g is None or n is None or g == n for g, n in zip(got, shape, strict=True))
        fits = fits and all(not (n is None and g in (None, 0)) for g, n in zip(got, shape, strict=True))
        if not fits:
            want = names
            if all(n is not None for n in shape):
                want = f"{names} = {_shape_text(tuple(int(n) for n in shape if n is not None))}"
            self.fail(key, f"expected shape {want}, got {_shape_text(_known(got))}")
        full = tuple(int(n if n is not None else g or 0) for n, g in zip(shape, got, strict=True))
        if 0 in full:
            return np.zeros(full)
        return np.array(v, dtype=float)

    def dense(self, key: str, v: Any, shape: tuple[int, int], names: str) -> np.ndarray:
        """:meth:`array` of a 2-D array that may be written sparse (:class:`SparseArray2`)."""
        if not isinstance(v, SparseArray2):
            return self.array(key, v, shape, names)
        if tuple(v.shape) != shape:
            self.fail(f"{key}.shape", f"expected {names} = {list(shape)}, got {list(v.shape)}")
        if len(v.value) != len(v.index):
            self.fail(f"{key}.value", f"expected one value per index entry ({len(v.index)}), "
                      f"got {len(v.value)}")
        out = np.full(shape, v.fill)
        for j, ij in enumerate(v.index):
            if len(ij) != 2 or ij[0] >= shape[0] or ij[1] >= shape[1]:
                self.fail(f"{key}.index[{j}]", f"expected [row, col] within {list(shape)}, got {ij}")
        if v.index:
            idx = np.asarray(v.index, dtype=np.int64)
            out[idx[:, 0], idx[:, 1]] = v.value
        return out

    def _walk(self, v: Any, key: str, depth: int) -> tuple[int | None, ...]:
        """Shape of nested lists of the given depth; a length below an empty list is None."""
        if depth == 0:
            return ()
        if not v:
            return (0,) + (None,) * (depth - 1)
        first = self._walk(v[0], f"{key}[0]", depth - 1)
        for i in range(1, len(v)):
            s = self._walk(v[i], f"{key}[{i}]", depth - 1)
            if s != first:
                self.fail(f"{key}[{i}]", f"expected shape {_shape_text(_known(first))} like {key}[0] "
                          f"(a rectangular array), got {_shape_text(_known(s))}")
        return (len(v),) + first

    def covariance(self, key: str, v: Any, n: int, names: str) -> np.ndarray:
        """A symmetric positive semi-definite (n, n) array (to :data:`CONSISTENCY_RTOL`)."""
        a = self.array(key, v, (n, n), names)
        scale = max(float(np.abs(a).max(initial=0.0)), 1e-300)
        if np.abs(a - a.T).max(initial=0.0) > CONSISTENCY_RTOL * scale:
            self.fail(key, "not symmetric")
        if n and float(np.linalg.eigvalsh(0.5 * (a + a.T)).min()) < -CONSISTENCY_RTOL * scale:
            self.fail(key, "not positive semi-definite (a covariance)")
        return a

    def polygon(self, key: str, v: Any) -> ConvexPolygon:
        """A convex polygon from its vertices ``v`` (at ``key``)."""
        a = self.array(key, v, (None, 2), "(K, 2)")
        try:
            poly = ConvexPolygon.from_vertices(a, key)
        except OfdrError as err:
            raise ResultFileError(f"{self.source}: {err}") from None
        if not np.array_equal(poly.vertices, a):
            self.fail(key, "expected the vertices counter-clockwise, as ofdr writes them")
        return poly

    def polygon_entry(self, key: str, entry: PolygonSection) -> ConvexPolygon:
        """The polygon of an entry whose ``vertices``, ``normals`` and ``offsets`` must agree."""
        poly = self.polygon(f"{key}.vertices", entry.vertices)
        K = poly.n_faces
        normals = self.array(f"{key}.normals", entry.normals, (K, 2), f"(K, 2) with K = len({key}.vertices)")
        offsets = self.array(f"{key}.offsets", entry.offsets, (K,), f"(K,) with K = len({key}.vertices)")
        scale = max(1.0, float(np.abs(poly.offsets).max()))
        if (np.abs(normals - poly.normals).max() > CONSISTENCY_RTOL
                or np.abs(offsets - poly.offsets).max() > CONSISTENCY_RTOL * scale):
            self.fail(key, f"{key}.normals/offsets are not the faces of {key}.vertices")
        return poly

    def choice(self, key: str, v: str, choices: Sequence[str]) -> str:
        if v not in choices:
            self.fail(key, f"expected one of {', '.join(choices)}, got {json.dumps(v)}")
        return v

    def in_range(self, key: str, v: int, lo: int, hi: int) -> int:
        if not lo <= v <= hi:
            self.fail(key, f"expected an integer in [{lo}, {hi}], got {v}")
        return v


def _sections(doc: Any, source: str) -> ResultDocument:
    """The version, then the document through its section models (layers 1 and 2)."""
    if not isinstance(doc, dict):
        raise ResultFileError(f"{source}: not a result document (expected a JSON object, got "
                              f"{type_name(doc)})")
    if "schema_version" not in doc:
        raise ResultFileError(f"{source}: schema_version: missing; not an ofdr result.json")
    version = doc["schema_version"]
    if isinstance(version, bool) or not isinstance(version, int):
        raise ResultFileError(f"{source}: schema_version: expected an integer, got {type_name(version)}")
    if version > SCHEMA_VERSION:
        raise ResultFileError(f"{source}: schema_version: {version} is newer than this ofdr reads "
                              f"({SCHEMA_VERSION}); upgrade ofdr")
    if version < OLDEST_SCHEMA_VERSION:
        raise ResultFileError(f"{source}: schema_version: {version} was written by an older ofdr; this "
                              f"one reads {OLDEST_SCHEMA_VERSION} to {SCHEMA_VERSION} (plan again to "
                              "rewrite it)")
    try:
        return ResultDocument.model_validate(doc)
    except ValidationError as err:
        key, what = error_line(err)
        raise ResultFileError(f"{source}: {key}: {what}") from None


def plan_from_document(doc: Any, source: str = "result", *, path: Path | None = None,
                       sha256: str | None = None, scenario: Any = None) -> Plan:
    """Check a ``result.json`` document completely and build a :class:`~ofdr.results.plan.Plan`.

    Parameters
    ----------
    doc : dict
        The parsed document.
    source : str
        Names the document in messages (e.g. ``"result file runs/a/result.json"``).
    path : pathlib.Path, optional
        The file it was read from.
    sha256 : str, optional
        SHA-256 of the text it was read from (None: computed from ``doc`` when first asked for).
    scenario : Scenario, optional
        The scenario a plan in memory was made in (recorded, not read again).

    Raises
    ------
    ResultFileError
        Naming the key path of the first missing, malformed or inconsistent entry, or saying the
        plan has no path (nothing to fly).
    """
    d = _sections(doc, source)
    c = _Checks(source)

    # The run.
    _run(c, d, doc["options"])
    mode, alpha, allocation, risk_bound, walls = d.mode, d.alpha, d.risk_allocation, d.risk_bound, d.walls
    options = doc["options"]

    # The map.
    workspace = c.polygon_entry("workspace", d.workspace)
    goal = c.polygon_entry("goal", d.goal)
    model, root_mean, root_cov, root_gain = _model(c, d, doc)
    _same_map(c, d, doc, model, workspace, goal)

    # The path and its policy.
    if not d.goal_reached:
        if d.path is not None:
            c.fail("path", "given although goal_reached is false")
        raise ResultFileError(f"{source}: the plan has no path (goal_reached is false); nothing to validate")
    if d.path is None or d.policy is None:
        c.fail("path" if d.path is None else "policy", "null although goal_reached is true")
    p, pol = d.path, d.policy
    nz, n_obs, horizon = model.nz, model.n_obstacles, d.model.horizon
    n_m, n_p = model.B.shape[1], model.C.shape[0]
    if not p.nodes:
        c.fail("path.nodes", "expected at least the root")
    N = p.steps
    if N != (len(p.nodes) - 1) * horizon:
        c.fail("path.steps", "expected (len(path.nodes) - 1) * model.horizon = "
               f"{(len(p.nodes) - 1) * horizon}, got {N}")
    mean = c.array("path.mean", p.mean, (N + 1, nz), "(N+1, nz)")
    covs = {k: c.array(f"path.{k}", getattr(p, k), (N + 1, nz, nz), "(N+1, nz, nz)")
            for k in ("cov", "estimate_cov", "filter_cov")}
    risk = c.array("path.risk", p.risk, (N + 1,), "(N+1,)")
    rpo = c.dense("path.risk_per_obstacle", p.risk_per_obstacle, (N + 1, n_obs), "(N+1, n_obs)")
    risk_method = _risk_method(c, p.risk_method, N, risk_bound)
    K = c.array("policy.K", pol.K, (N, n_m, nz), "(N, m, nz)")
    k = c.array("policy.k", pol.k, (N, n_m), "(N, m)")
    L = c.array("policy.L", pol.L, (N, nz, n_p), "(N, nz, p)")

    u_nominal = _nominal(c, model, pol, mean)
    recheck_policy(c.fail, doc, model, root_mean, root_cov, mean, covs["cov"], K, k, L, u_nominal)
    return Plan(
        model=model, root_mean=root_mean, root_cov=root_cov, root_gain=root_gain,
        K=K, k=k, L=L, u_nominal=u_nominal, mean=mean, cov=covs["cov"], estimate_cov=covs["estimate_cov"],
        filter_cov=covs["filter_cov"], risk=risk, risk_per_obstacle=rpo, risk_method=risk_method,
        walls=walls, cost=p.cost,
        min_clearance=math.inf if p.min_clearance is None else p.min_clearance,
        workspace=workspace, goal=goal, options=options, mode=mode,
        risk_allocation=allocation, risk_bound=risk_bound, alpha=alpha, seed=d.seed, run_id=d.run_id,
        dt=d.model.dt, horizon=horizon, source=source, path=path, doc=doc, text_sha256=sha256,
        scenario_object=scenario,
    )


def _run(c: _Checks, d: ResultDocument, options: dict[str, Any]) -> None:
    """The run's keys: their values, and ``options`` repeating them."""
    if not _RUN_ID.fullmatch(d.run_id):
        c.fail("run_id", f"expected 32 lowercase hex digits (a uuid4), got {json.dumps(d.run_id)[:40]}")
    c.choice("mode", d.mode, bounds.MODES)
    if not 0 < d.alpha < 1:
        c.fail("alpha", f"expected a number in (0, 1), got {d.alpha!r}")
    c.choice("risk_allocation", d.risk_allocation, bounds.ALLOCATIONS)
    c.choice("risk_bound", d.risk_bound, bounds.BOUNDS)
    c.choice("walls", d.walls, bounds.WALLS)
    # Every planner option as the run used it. Not rebuilt as PlannerOptions: that would refuse
    # e.g. kernel "numba" on a machine without numba, which does not matter for reading a plan.
    for key, value in (("mode", d.mode), ("alpha", d.alpha), ("risk_allocation", d.risk_allocation),
                       ("risk_bound", d.risk_bound), ("seed", d.seed)):
        if key not in options:
            c.fail(f"options.{key}", "missing")
        got = options[key]
        if key == "risk_bound" and got == "auto":
            continue  # the run's risk_bound is the bound "auto" stood for
        if isinstance(got, bool) or type(got) is not type(value):
            c.fail(f"options.{key}", f"expected {value!r} (as the run's {key}), got {got!r}")
        if got != value:
            # Both are read back and neither is derived from the other: name both.
            c.fail(f"{key} / options.{key}", f"{key} is {value!r} but options.{key} is {got!r} (the file "
                   f"states the run's {key} twice; they must agree): the file was edited or damaged; "
                   "restore the edited one, or plan again")


def _nominal(c: _Checks, model: StateModel, pol: PolicySection, mean: np.ndarray) -> np.ndarray | None:
    """A nonlinear robot's nominal inputs ``(N, m)`` (its nominal state must be ``path.mean``);
    None for a linear robot."""
    N, nz, n_m = mean.shape[0] - 1, model.nz, model.B.shape[1]
    if model.robot is None:
        if pol.u_nominal is not None:
            c.fail("model.robot", "missing, but the policy has u_nominal (a nonlinear robot's plan: its "
                   "model name and parameters are needed to fly it)")
        return None
    if pol.u_nominal is None or pol.z_nominal is None:
        c.fail("policy.u_nominal" if pol.u_nominal is None else "policy.z_nominal", "missing")
    u_nominal = c.array("policy.u_nominal", pol.u_nominal, (N, n_m), "(N, m)")
    zn = c.array("policy.z_nominal", pol.z_nominal, (N + 1, nz), "(N+1, nz)")
    if not np.array_equal(zn, mean):
        c.fail("policy.z_nominal", "differs from path.mean (the nominal state is the planned mean)")
    return u_nominal


def _model(c: _Checks, d: ResultDocument, doc: dict[str, Any]) -> tuple[StateModel, np.ndarray,
                                                                         np.ndarray, np.ndarray]:
    """``model``: shapes, index ranges and covariances; the model, root mean, covariance and gain."""
    m = d.model
    A = c.array("model.A", m.A, (None, None), "(nz, nz)")
    nz = A.shape[0]
    if A.shape != (nz, nz):
        c.fail("model.A", f"expected shape (nz, nz), a square matrix, got {_shape_text(A.shape)}")
    n_robot = c.in_range("model.n_robot", m.n_robot, 1, nz)
    if len(m.position_index) != 2:
        c.fail("model.position_index", f"expected 2 indices, got {len(m.position_index)}")
    for j, i in enumerate(m.position_index):
        c.in_range(f"model.position_index[{j}]", i, 0, n_robot - 1)
    B = c.array("model.B", m.B, (nz, None), f"(nz, m) = ({nz}, m)")
    G = c.array("model.G", m.G, (nz, None), f"(nz, q) = ({nz}, q)")
    C = c.array("model.C", m.C, (None, nz), f"(p, nz) = (p, {nz})")
    n_q, n_p = G.shape[1], C.shape[0]
    assert B.ndim == 2
    H = c.array("model.H", m.H, (n_p, None), f"(p, r) = ({n_p}, r)")
    n_r = H.shape[1]
    c.covariance("model.W", m.W, n_q, f"(q, q) = ({n_q}, {n_q})")
    c.covariance("model.V", m.V, n_r, f"(r, r) = ({n_r}, {n_r})")
    c.array("model.prior_mean", m.prior_mean, (nz,), f"(nz,) = ({nz},)")
    c.covariance("model.prior_cov", m.prior_cov, nz, f"(nz, nz) = ({nz}, {nz})")
    root_mean = c.array("model.root_mean", m.root_mean, (nz,), f"(nz,) = ({nz},)")
    root_cov = c.covariance("model.root_cov", m.root_cov, nz, f"(nz, nz) = ({nz}, {nz})")
    root_gain = c.array("model.root_gain", m.root_gain, (nz, n_p), "(nz, p)")
    for i, ob in enumerate(m.obstacles):
        key = f"model.obstacles[{i}]"
        c.polygon(f"{key}.vertices", ob.vertices)
        if ob.z_index is not None:
            if len(ob.z_index) != 2:
                c.fail(f"{key}.z_index", f"expected null (a known obstacle) or 2 indices, got "
                       f"{len(ob.z_index)}")
            for j, zi in enumerate(ob.z_index):
                c.in_range(f"{key}.z_index[{j}]", zi, n_robot, nz - 1)
    try:
        model = StateModel.from_dict(doc["model"])
    except OfdrError as err:
        raise ResultFileError(f"{c.source}: model: {err}") from None
    return model, root_mean, root_cov, root_gain


def _same_map(c: _Checks, d: ResultDocument, doc: dict[str, Any], model: StateModel,
              workspace: ConvexPolygon, goal: ConvexPolygon) -> None:
    """The scenario the run planned in and the obstacles as written for other readers must be the
    model's map (the same obstacles, in order)."""
    n_obs = model.n_obstacles
    scen = doc["scenario"]
    scen_obs = scen.get("obstacles", [])
    if not isinstance(scen_obs, list) or len(scen_obs) != n_obs:
        got = len(scen_obs) if isinstance(scen_obs, list) else type_name(scen_obs)
        c.fail("scenario.obstacles", f"has {got} obstacles but model.obstacles has {n_obs}: the scenario "
               "and the model describe different maps; the file was edited or damaged: plan again")
    for i, o in enumerate(scen_obs):
        name = (o.get("name") if isinstance(o, dict) else None) or f"O{i + 1}"
        if name != model.obstacle_names[i]:
            c.fail(f"scenario.obstacles[{i}].name", f"{name!r} differs from model.obstacles[{i}].name "
                   f"{model.obstacle_names[i]!r}: the file was edited or damaged: plan again")
    regions = [("workspace", workspace.vertices), ("goal", goal.vertices)]
    regions += [(f"obstacles[{i}]", model.vertices[i, : model.n_faces[i]]) for i in range(n_obs)]
    for key, vertices in regions:
        _same_vertices(c, scen, key, vertices)
    _obstacle_entries(c, d, doc, model)


def _obstacle_entries(c: _Checks, d: ResultDocument, doc: dict[str, Any], model: StateModel) -> None:
    """``obstacles``, as written for other readers, must be the model's obstacles."""
    n_obs = model.n_obstacles
    if len(d.obstacles) != n_obs:
        c.fail("obstacles", f"expected {n_obs} entries (as model.obstacles), got {len(d.obstacles)}")
    for i, ob in enumerate(d.obstacles):
        key = f"obstacles[{i}]"
        if ob.name != model.obstacle_names[i]:
            c.fail(f"{key}.name", f"{ob.name!r} differs from model.obstacles[{i}].name "
                   f"{model.obstacle_names[i]!r}")
        kind = c.choice(f"{key}.kind", ob.kind, ("known", "estimated"))
        poly = c.polygon_entry(key, ob)
        if not np.array_equal(poly.vertices, model.vertices[i, : model.n_faces[i]]):
            c.fail(f"{key}.vertices", f"differ from model.obstacles[{i}].vertices")
        zi = model.obstacle_z_index[i]
        if (kind == "estimated") != (zi is not None):
            c.fail(f"{key}.kind", f"{kind!r} does not fit model.obstacles[{i}].z_index "
                   f"{None if zi is None else list(zi)}")
        if zi is not None:
            for name in ("z_index", "motion", "sensor"):
                if getattr(ob, name) is None:
                    c.fail(f"{key}.{name}", "missing" if name not in doc["obstacles"][i] else
                           f"expected {'2 indices' if name == 'z_index' else 'a string'}, got null")
            assert ob.z_index is not None
            if len(ob.z_index) != 2:
                c.fail(f"{key}.z_index", f"expected 2 indices, got {len(ob.z_index)}")
            if ob.z_index != list(zi):
                c.fail(f"{key}.z_index", f"differs from model.obstacles[{i}].z_index {list(zi)}")


def _risk_method(c: _Checks, v: list[str] | None, N: int, risk_bound: str) -> tuple[str, ...] | None:
    """``path.risk_method``: one method name per step under the union bound, else null."""
    if risk_bound != "union":
        if v is not None:
            c.fail("path.risk_method", f"expected null for risk_bound {risk_bound!r}, got a value")
        return None
    if v is None or len(v) != N + 1:
        c.fail("path.risk_method", f"expected a list of N+1 = {N + 1} method names, got {str(v)[:40]}")
    decided = [m for m in UNION_METHODS if m not in ("undecided", "pending")]
    for i, m in enumerate(v):
        if m not in decided:
            c.fail(f"path.risk_method[{i}]", f"expected one of {', '.join(decided)}, got {m!r}")
    return tuple(v)


def _same_vertices(c: _Checks, scen: Any, key: str, vertices: np.ndarray) -> None:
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
        c.fail(f"scenario.{key}.vertices", "expected a list of [x, y] pairs")
    if given.shape != np.shape(vertices) or not np.allclose(given, vertices, rtol=1e-9, atol=1e-12):
        top = key if not key.startswith("obstacles") else f"model.{key}"
        c.fail(f"scenario.{key}.vertices", f"differ from {top}.vertices (the region the run planned "
               "in): the file was edited or damaged: plan again")


def plan_of(result: PlanResult) -> Plan:
    """The :class:`~ofdr.results.plan.Plan` of a result in memory, without JSON text.

    Read from its document (:func:`~ofdr.results.document.result_document`, plain JSON-ready data)
    by the same checking reader as a file, so both give equal plans; its ``sha256`` is that of the
    ``result.json`` bytes writing it gives, computed only when asked for.
    """
    return plan_from_document(result_document(result), "result", scenario=result.scenario)


def load_plan(source: str | Path | PlanResult) -> Plan:
    """A plan from a ``result.json`` path (or a directory holding one) or a :class:`PlanResult`.

    A :class:`~ofdr.results.result.PlanResult` is read by :func:`plan_of` (no JSON text round
    trip); a file by :func:`plan_from_document` of its parsed text, its ``sha256`` that of the bytes
    read.
    """
    if isinstance(source, PlanResult):
        return plan_of(source)
    p = Path(source)
    try:
        is_dir = p.is_dir()
    except OSError as err:  # a name too long, ...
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
