"""The ``result.json`` layout as strict pydantic models, one per section, and their errors as one
line naming the key.

The models check what a key's value is: present (or explicitly optional), of the right JSON type
(no coercion: ``"1"`` is not a number, ``true`` not an integer), arrays nested to the right depth,
every number finite, simple bounds. What depends on other keys — shapes ``(N+1, nz, nz)``, index
ranges, the sections agreeing with each other, the policy reproducing the planned moments — is
checked after them by :mod:`ofdr.results.reader` and :mod:`ofdr.results.recheck`.

Keys the models do not name are ignored (a newer ofdr may add some; ``schema_version`` says when
the layout changes).
"""

from __future__ import annotations

import json
from typing import Annotated, Any, cast

from pydantic import BaseModel, ConfigDict, Field, ValidationError

#: A finite number (an integer is read as a float; booleans and strings are refused).
Number = float
#: Nested lists of finite numbers, by depth (shapes are checked by the reader).
Array1 = list[float]
Array2 = list[list[float]]
Array3 = list[list[list[float]]]
NonNegative = Annotated[float, Field(ge=0)]
Index = Annotated[int, Field(ge=0)]


class _Section(BaseModel):
    model_config = ConfigDict(strict=True, allow_inf_nan=False, extra="ignore", frozen=True)


class PolygonSection(_Section):
    """``workspace``, ``goal``: a convex polygon and its faces."""

    vertices: Array2
    normals: Array2
    offsets: Array1


class ObstacleSection(PolygonSection):
    """``obstacles[i]``: an obstacle as written for other readers (``z_index``, ``motion`` and
    ``sensor`` only for an estimated one)."""

    name: str
    kind: str
    z_index: list[int] | None = None
    motion: str | None = None
    sensor: str | None = None


class ModelObstacleSection(_Section):
    """``model.obstacles[i]``: name, polygon (relative to its reference point when estimated) and
    the indices of ``Z`` that hold its position (null: a known obstacle)."""

    name: str
    vertices: Array2
    z_index: list[int] | None


class ModelSection(_Section):
    """``model``: :meth:`StateModel.to_dict <ofdr.problem.model.StateModel.to_dict>` plus the root."""

    A: Array2
    n_robot: Annotated[int, Field(ge=1)]
    position_index: list[int]
    B: Array2
    G: Array2
    C: Array2
    H: Array2
    W: Array2
    V: Array2
    prior_mean: Array1
    prior_cov: Array2
    root_mean: Array1
    root_cov: Array2
    root_gain: Array2
    dt: Annotated[float, Field(gt=0)]
    horizon: Annotated[int, Field(ge=1)]
    obstacles: list[ModelObstacleSection]
    robot: dict[str, Any] | None = None


class ScenarioSection(_Section):
    """``scenario``: a scenario file's content; checked here only as far as the reader uses it (its
    ``name``; its regions are compared with the model's), fully when loaded as a scenario."""

    name: str


class TreeSection(_Section):
    nodes: Annotated[int, Field(ge=1)]
    goal_nodes: Index


class TimingSection(_Section):
    planning_s: NonNegative


class SparseArray2(_Section):
    """A 2-D array written sparse (:func:`ofdr.results.document.sparse_entry`): every entry is
    ``fill`` but ``value[j]`` at ``index[j] = [row, col]``."""

    shape: list[Index]
    fill: Number
    index: list[list[Index]]
    value: list[Number]


class PathSection(_Section):
    """``path``: the planned moments and risks, step by step (shapes checked by the reader)."""

    cost: NonNegative
    steps: Index
    nodes: list[Index]
    min_clearance: NonNegative | None
    mean: Array2
    cov: Array3
    estimate_cov: Array3
    filter_cov: Array3
    risk: Array1
    risk_per_obstacle: Array2 | SparseArray2
    risk_method: list[str] | None


class PolicySection(_Section):
    """``policy``: ``K, k, L``, and for a nonlinear robot the nominal it is linearised about."""

    K: Array3
    k: Array2
    L: Array3
    u_nominal: Array2 | None = None
    z_nominal: Array2 | None = None


class ResultDocument(_Section):
    """The whole ``result.json`` (``schema_version`` is checked before, by hand: a different
    version may have a different layout)."""

    schema_version: int
    ofdr_version: str
    run_id: str
    mode: str
    alpha: Number
    risk_allocation: str
    risk_bound: str
    walls: str
    seed: Index
    iterations: Index
    goal_reached: bool
    message: str
    interrupted: bool
    options: dict[str, Any]
    scenario: ScenarioSection
    workspace: PolygonSection
    goal: PolygonSection
    model: ModelSection
    obstacles: list[ObstacleSection]
    tree: TreeSection
    stats: dict[str, Any]
    timing: TimingSection
    path: PathSection | None
    policy: PolicySection | None
    #: A calibrated nonlinear plan's record (free-form; absent in files written before it existed).
    calibration: dict[str, Any] | None = None


# --------------------------------------------------------------------------- errors

#: pydantic error type -> what was expected, as the message says it.
_EXPECTED = {
    "float_type": "a number", "int_type": "an integer", "string_type": "a string",
    "bool_type": "true or false", "list_type": "a list", "dict_type": "an object",
    "model_type": "an object", "model_attributes_type": "an object",
}


def type_name(v: Any) -> str:
    """How a JSON value is named in a message: ``null``, ``the string "x"``, ``a list``, ..."""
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


#: pydantic's names of the members of ``Array2 | SparseArray2`` in an error's location.
_MEMBERS = ("list[list[float]]", "SparseArray2")


def key_path(loc: tuple[int | str, ...]) -> str:
    """``("model", "obstacles", 2, "z_index", 0)`` → ``model.obstacles[2].z_index[0]`` (the names
    pydantic gives a union's members are left out)."""
    out = ""
    for part in loc:
        if part in _MEMBERS:
            continue
        out += f"[{part}]" if isinstance(part, int) else ("." if out else "") + str(part)
    return out


def _first_error(err: ValidationError) -> dict[str, Any]:
    """The error to report: a value that may be nested lists or a sparse object
    (``Array2 | SparseArray2``) fails both; the member of the value's own JSON type speaks (a
    list's number, a sparse object's field), not the other's "expected an object/a list"."""
    errs = err.errors()
    first = errs[0]
    tags = [p for p in first["loc"] if p in _MEMBERS]
    if not tags:
        return cast(dict[str, Any], first)
    at = first["loc"][: first["loc"].index(tags[0])]
    same = [e for e in errs if tuple(e["loc"][: len(at)]) == tuple(at)]
    wrong_kind = ("list_type", "model_type", "model_attributes_type", "dict_type")
    whole = [e.get("input") for e in same if e["loc"][-1] in _MEMBERS]
    value = whole[0] if whole else first.get("input")
    own = [e for e in same if not (e["type"] in wrong_kind and e["loc"][-1] in _MEMBERS)]
    if own and not (isinstance(value, dict) and not set(value) & set(SparseArray2.model_fields)):
        return cast(dict[str, Any], own[0])
    # neither nested lists nor an object with any of the sparse form's keys
    return {"loc": at, "type": "sparse_or_list", "input": value, "msg": ""}


def error_line(err: ValidationError) -> tuple[str, str]:
    """(key path, what is wrong) of the first problem pydantic found, in the reader's words.

    ``path.mean[3][1]``, ``expected a finite number, got nan``; ``tree.nodes``, ``missing``.
    """
    first = _first_error(err)
    key = key_path(tuple(first["loc"])) or "document"
    kind = first["type"]
    got: Any = first.get("input")
    if kind == "missing":
        return key, "missing"
    if kind == "sparse_or_list":
        return key, ("expected nested lists of numbers or a sparse object (shape, fill, index, value), "
                     f"got {type_name(got)}")
    if kind in _EXPECTED:
        return key, f"expected {_EXPECTED[kind]}, got {type_name(got)}"
    if kind == "finite_number":
        return key, f"expected a finite number, got {float(got)!r}"
    ctx = first.get("ctx") or {}
    what = "an integer" if isinstance(got, int) else "a number"
    if kind == "greater_than_equal":
        ge = ctx.get("ge")
        ge = int(ge) if isinstance(ge, float) and ge.is_integer() else ge  # 0, not 0.0
        return key, f"expected {what} >= {ge}, got {got!r}"
    if kind == "greater_than":
        return key, f"expected a positive number, got {got!r}"
    msg = str(first["msg"]).replace("Input should be ", "expected ")  # any other: pydantic's words
    return key, f"{msg}, got {type_name(got)}"
