"""Reading scenarios from dictionaries and TOML files.

The file schema is checked by pydantic in strict mode (unknown keys and wrong types are reported
with their key path; ``"1"`` or ``true`` are not numbers, ``5.0`` is not an integer); the numerical
checks (shapes, symmetry, PSD, convexity, start/goal placement, controllability, ...) are those of
the dataclasses in :mod:`ofdr.problem.scenario`, and the ``[planner]`` table is checked as
:class:`~ofdr.options.PlannerOptions` (``"none"`` stands for no limit in ``max_step``,
``time_budget`` and ``mu_max``). Every error names the file.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationError, model_validator

from ofdr.errors import ScenarioError
from ofdr.problem.checks import check_coordinates, read_text_file
from ofdr.problem.geometry import ConvexPolygon
from ofdr.problem.mapinfo import MapInfo, map_pieces
from ofdr.problem.robots import MODELS, Robot, model_class, nonlinear_robot_from_dict
from ofdr.problem.scenario import LQRWeights, Obstacle, RobotModel, Scenario, piece_obstacles
from ofdr.run.settings import RunSettings

Matrix = list[list[float]]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class _Robot(_Strict):
    """``model = "linear"`` (A, B given) or a nonlinear model (:mod:`ofdr.problem.robots`)."""

    # A nonlinear model's own keys are extra keys here: each model checks its own (with their own
    # messages) in ofdr.problem.robots, and a linear robot refuses them in _robot.
    model_config = ConfigDict(extra="allow", strict=True)

    model: str = "linear"
    dt: float = 0.1
    position_index: list[int] | None = None
    A: Matrix | None = None
    B: Matrix | None = None
    G: Matrix


class _Sensor(_Strict):
    C: Matrix | None = None
    H: Matrix | None = None
    position: Any = None
    heading: Any = None
    landmarks: Any = None


class _Noise(_Strict):
    W: Matrix
    V: Matrix


class _Start(_Strict):
    mean: list[float]
    cov: Matrix


class _Prior(_Strict):
    cov: Matrix


class _Controller(_Strict):
    horizon: int = 5
    Q: Matrix
    R: Matrix
    QT: Matrix | None = None


class _Region(_Strict):
    """A convex region given by exactly one of ``vertices``, ``box`` or ``rect``."""

    name: str | None = None
    vertices: Matrix | None = None
    box: list[float] | None = None
    rect: list[float] | None = None

    @model_validator(mode="after")
    def _one_form(self) -> _Region:
        given = [k for k in ("vertices", "box", "rect") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError("give exactly one of vertices, box = [xmin, xmax, ymin, ymax], "
                             "rect = [x_left, y_bottom, width, height]")
        for k in ("box", "rect"):
            if getattr(self, k) is not None and len(getattr(self, k)) != 4:
                raise ValueError(f"{k} needs 4 numbers")
        return self

    def polygon(self, label: str) -> ConvexPolygon:
        for form in ("vertices", "box", "rect"):
            check_coordinates(f"{label}.{form}", getattr(self, form))
        if self.vertices is not None:
            return ConvexPolygon.from_vertices(self.vertices, label)
        if self.box is not None:
            xmin, xmax, ymin, ymax = self.box  # 4 numbers (checked by _one_form)
            return ConvexPolygon.box(xmin, xmax, ymin, ymax, name=label)
        assert self.rect is not None
        x, y, w, h = self.rect
        return ConvexPolygon.rect(x, y, w, h, name=label)


class _Workspace(_Region):
    """The workspace, and how its walls count: ``mean`` (the paper) or ``risk`` (the planner option
    ``walls``; a ``[planner]`` table may set it too, but not differently)."""

    walls: Literal["mean", "risk"] | None = None


class _Obstacle(_Region):
    kind: str = "known"
    motion: str = "static"
    mean: list[float] | None = None
    cov: Matrix | None = None
    process_cov: Matrix | None = None
    sensor: str = "none"
    sensor_cov: Matrix | None = None


class _Map(_Strict):
    """``[map]``: a map file whose occupied set becomes convex obstacle pieces (``file`` a ROS
    map_server YAML, or ``geojson``), or the record ``result.json`` holds of one (``kind``,
    ``source``, ``sha256``, ... — the pieces are then the listed obstacles)."""

    file: str | None = None
    geojson: str | None = None
    unknown: Literal["obstacle", "free"] | None = None
    kind: str | None = None
    source: str | None = None
    sha256: str | None = None
    pieces: int | None = None
    extent: list[float] | None = None
    resolution: float | None = None


class _Scenario(_Strict):
    name: str = "custom"
    description: str = ""
    root: str = "measured"
    robot: _Robot
    sensor: _Sensor
    noise: _Noise
    start: _Start
    controller: _Controller
    workspace: _Workspace | None = None
    goal: _Region
    obstacles: list[_Obstacle] = []
    planner: dict[str, Any] = {}
    map: _Map | None = None
    prior: _Prior | None = None


_EXPECTED = {"float_type": "a number", "int_type": "an integer", "string_type": "a string",
             "list_type": "a list", "dict_type": "a table", "model_type": "a table",
             "bool_type": "true or false"}


def _format_pydantic(err: ValidationError, source: str) -> str:
    first = err.errors()[0]
    loc = _location(first["loc"])
    msg = first["msg"]
    if first["type"] == "extra_forbidden":
        msg = "unknown key (check its spelling against the keys in docs/scenarios.md)"
    elif first["type"] == "missing":
        msg = "required key is missing"
    elif first["type"] in _EXPECTED:
        got = first.get("input")
        kind = ("the boolean " if isinstance(got, bool) else "the string " if isinstance(got, str)
                else "")
        hint = " (write numbers without quotes)" if isinstance(got, str) and first["type"] in (
            "float_type", "int_type") else ""
        if first["type"] == "int_type" and isinstance(got, float) and got == got and abs(got) < 1e300 \
                and got == int(got):
            hint = f" (TOML reads 1e2 or 100.0 as a float: write {int(got)})"
        msg = f"expected {_EXPECTED[first['type']]}, got {kind}{_toml_repr(got)}{hint}"
    more = f" (and {len(err.errors()) - 1} more problems)" if len(err.errors()) > 1 else ""
    return f"{source}: {loc or 'scenario'}: {msg}{more}"


def _location(loc: tuple[Any, ...]) -> str:
    """``("obstacles", 2, "mean", 0)`` → ``obstacles[2].mean[0]``."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out


def _toml_repr(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, dict | list) and len(repr(value)) > 60:
        return "a " + ("table" if isinstance(value, dict) else "list")
    return repr(value)


def _array(name: str, value: list[float] | Matrix) -> np.ndarray:
    """A schema-checked list of numbers (or of rows) as the float array the scenario dataclasses take.

    The dataclasses check shapes and entries; only ragged rows cannot become an array, and they are
    reported here with the dataclasses' message for a matrix that is not one.
    """
    try:
        return np.asarray(value, dtype=float)
    except ValueError:
        raise ScenarioError(f"{name}: expected a numeric matrix, got {value!r}") from None


def _optional_array(name: str, value: list[float] | Matrix | None) -> np.ndarray | None:
    return None if value is None else _array(name, value)


def _obstacle(o: _Obstacle, i: int) -> Obstacle:
    name = o.name or f"O{i + 1}"
    label = f"obstacle {name}"  # as Obstacle labels its fields
    return Obstacle(
        o.polygon(f"obstacles[{i}]"), name, kind=o.kind, motion=o.motion,
        mean=_optional_array(f"{label}.mean", o.mean), cov=_optional_array(f"{label}.cov", o.cov),
        process_cov=_optional_array(f"{label}.process_cov", o.process_cov), sensor=o.sensor,
        sensor_cov=_optional_array(f"{label}.sensor_cov", o.sensor_cov),
    )


def _position_index(value: list[int]) -> tuple[int, int]:
    if len(value) != 2:  # the message of RobotModel, which checks the indices themselves
        raise ScenarioError("robot.position_index: must name exactly two state indices (x, y)")
    return value[0], value[1]


_LINEAR_ONLY = (("robot", "A"), ("robot", "B"), ("robot", "position_index"), ("sensor", "C"))
_NONLINEAR_SENSOR = (("sensor", "position"), ("sensor", "heading"), ("sensor", "landmarks"))


def _robot(s: _Scenario) -> Robot:
    """The robot of a schema-checked scenario: linear (A, B, C, H) or a registered nonlinear model."""
    tables = {"robot": s.robot, "sensor": s.sensor}
    params = dict(s.robot.model_extra or {})
    if s.robot.model == "linear":
        models = ", ".join(f'"{m}"' for m in MODELS)
        for key in params:
            owner = [m for m, cls in MODELS.items() if key in cls.parameters]
            if owner:
                raise ScenarioError(f"robot.{key}: only for a nonlinear robot (a {owner[0]}'s); set "
                                    f"robot.model = {models} (or remove the key)")
            raise ScenarioError(f"robot.{key}: unknown key (check its spelling against the keys in "
                                "docs/scenarios.md)")
        for t, k in _NONLINEAR_SENSOR:
            if getattr(tables[t], k) is not None:
                raise ScenarioError(f"{t}.{k}: only for a nonlinear robot; set robot.model = {models} "
                                    "(or remove the key)")
        for t, k in (("robot", "A"), ("robot", "B"), ("sensor", "C"), ("sensor", "H")):
            if getattr(tables[t], k) is None:
                raise ScenarioError(f"{t}.{k}: required key is missing (a linear robot needs robot.A, "
                                    "robot.B, sensor.C and sensor.H; or set robot.model)")
        return RobotModel(
            A=_array("robot.A", s.robot.A or []), B=_array("robot.B", s.robot.B or []),
            G=_array("robot.G", s.robot.G), C=_array("sensor.C", s.sensor.C or []),
            H=_array("sensor.H", s.sensor.H or []), W=_array("noise.W", s.noise.W),
            V=_array("noise.V", s.noise.V), dt=s.robot.dt,
            position_index=_position_index(s.robot.position_index or [0, 1]),
        )
    model_class(s.robot.model)  # the model's name first, before its keys
    for t, k in _LINEAR_ONLY:
        if getattr(tables[t], k) is not None:
            raise ScenarioError(f"{t}.{k}: a {s.robot.model} robot has no {k} (its model gives the dynamics "
                                "and sensors; see docs/nonlinear.md)")
    robot = {k: v for k, v in s.robot.model_dump().items() if v is not None and k != "position_index"}
    sensor = {k: v for k, v in s.sensor.model_dump().items() if v is not None}
    return nonlinear_robot_from_dict({"robot": robot, "sensor": sensor,
                                      "noise": {"W": s.noise.W, "V": s.noise.V}})


def _map(m: _Map, base: Path | None) -> tuple[tuple[Obstacle, ...], MapInfo]:
    """The ``[map]`` table's pieces (none for a record: they are listed) and its :class:`MapInfo`."""
    given = [k for k in ("file", "geojson") if getattr(m, k) is not None]
    record = [k for k in ("kind", "source", "sha256", "pieces", "extent", "resolution")
              if getattr(m, k) is not None]
    if len(given) > 1:
        raise ScenarioError("map: give file (a map_server YAML) or geojson, not both")
    if given and record:
        raise ScenarioError(f"map.{record[0]}: is part of a map record (result.json); with map.{given[0]} "
                            "the map is read from the file, so leave it out")
    if not given:
        if not record:
            raise ScenarioError("map: give file = \"map.yaml\" (a ROS map_server map) or geojson = "
                                "\"map.geojson\"")
        return (), MapInfo.from_dict(m.model_dump(exclude_none=True))
    key = given[0]
    text = getattr(m, key)
    path = Path(text)
    if not path.is_absolute() and base is not None:
        path = base / path
    if key == "file" and path.suffix.lower() not in (".yaml", ".yml"):
        raise ScenarioError(f"map.file: {text!r} is not a map_server YAML (.yaml or .yml); for polygons "
                            "use map.geojson")
    if key == "geojson" and path.suffix.lower() not in (".geojson", ".json"):
        raise ScenarioError(f"map.geojson: {text!r} is not a GeoJSON file (.geojson or .json)")
    if key == "geojson" and m.unknown is not None:
        raise ScenarioError("map.unknown: applies to occupancy grids (map.file), not to GeoJSON polygons")
    pieces, info = map_pieces(path, m.unknown or "obstacle")
    return piece_obstacles(pieces), info


def scenario_from_dict(data: dict[str, Any], source: str = "scenario",
                       base: str | Path | None = None) -> Scenario:
    """Build and validate a :class:`Scenario` from the plain form of :meth:`Scenario.to_dict`.

    ``base`` is the directory relative map paths (``[map] file``) are read from (the scenario
    file's; default the working directory).

    Raises
    ------
    ScenarioError
        Naming the key that is wrong and how to fix it.
    """
    try:
        s = _Scenario.model_validate(data)
    except ValidationError as err:
        raise ScenarioError(_format_pydantic(err, source)) from None
    try:
        robot = _robot(s)
        Q = _array("controller.Q", s.controller.Q)
        ctrl = LQRWeights(
            s.controller.horizon, Q, _array("controller.R", s.controller.R),
            _array("controller.QT", s.controller.QT) if s.controller.QT is not None else Q,
        )
        for i, o in enumerate(s.obstacles):
            if o.name is not None and not o.name.strip():
                raise ScenarioError(f"obstacles[{i}].name: is empty; give a name or leave the key out "
                                    f"for the default O{i + 1}")
        obstacles = tuple(_obstacle(o, i) for i, o in enumerate(s.obstacles))
        info = None
        if s.map is not None:
            pieces, info = _map(s.map, None if base is None else Path(base))
            obstacles = pieces + obstacles
        planner = dict(s.planner)
        if s.workspace is None:
            if info is None:
                raise ScenarioError("workspace: required key is missing (give [workspace], or a [map] "
                                    "whose extent is then the workspace)")
            xmin, xmax, ymin, ymax = info.extent
            workspace = ConvexPolygon.box(xmin, xmax, ymin, ymax, "workspace")
        else:
            workspace = s.workspace.polygon("workspace")
        if s.workspace is not None and s.workspace.walls is not None:
            if planner.setdefault("walls", s.workspace.walls) != s.workspace.walls:
                raise ScenarioError(f"planner.walls: {planner['walls']!r} contradicts workspace.walls "
                                    f"{s.workspace.walls!r}; give one of them")
        return Scenario(
            name=s.name, description=s.description, robot=robot, controller=ctrl,
            start_mean=_array("start.mean", s.start.mean), start_cov=_array("start.cov", s.start.cov),
            root=s.root, workspace=workspace, goal=s.goal.polygon("goal"),
            obstacles=obstacles, planner=planner, map=info,
            prior_cov=None if s.prior is None else _array("prior.cov", s.prior.cov),
        )
    except ScenarioError as err:
        raise ScenarioError(f"{source}: {err}") from None


#: The table of ``ofdr run`` settings a scenario file may hold (read by ``ofdr run``, checked and
#: ignored by every other reader).
RUN_TABLE = "run"


def read_scenario_file(path: str | Path) -> tuple[Scenario, dict[str, Any]]:
    """A scenario file's scenario and its ``[run]`` table (empty without one).

    The ``[run]`` table is checked as ``ofdr run`` checks it (the same file is valid for every
    command) and returned as written.

    Raises
    ------
    ScenarioError
        If the file is missing, is not valid TOML, or holds an invalid scenario.
    OptionError
        A bad ``[run]`` table (``scenario file F: run.<key>: ...``).
    """
    p = Path(path)
    text = read_text_file(p, "scenario file", ScenarioError,
                          "; give a path or a built-in name (see `ofdr scenarios`)")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"scenario file {p}: not valid TOML ({err})") from None
    table = data.pop(RUN_TABLE, {})
    if not isinstance(table, dict):
        raise ScenarioError(f"scenario file {p}: run: expected a table of run settings ([run] with keys "
                            f"such as episodes = 100), got {_toml_repr(table)}")
    if table:
        RunSettings.from_mapping(table, where=f"scenario file {p}: run")
    return scenario_from_dict(data, source=f"scenario file {p}", base=p.parent), table


def load_scenario_file(path: str | Path) -> Scenario:
    """Load a scenario from a TOML file (its ``[run]`` table, for ``ofdr run``, is checked and left out).

    Raises
    ------
    ScenarioError
        If the file is missing, is not valid TOML, or holds an invalid scenario.
    """
    return read_scenario_file(path)[0]


def run_table_note(source: object, command: str) -> str:
    """The note a command that does not fly episodes gives for a file's ``[run]`` table."""
    return f"{source}: its [run] table is for `ofdr run`; `ofdr {command}` ignores it"


def _float_text(x: float) -> str:
    """The shortest decimal that reads back as ``x`` (Python's ``repr``), in TOML's spelling."""
    if x != x:
        return "nan"
    if x in (float("inf"), float("-inf")):
        return "inf" if x > 0 else "-inf"
    return repr(float(x))


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _inline(v: Any) -> str:
    """A TOML value on one line (numbers shortest round-trip, strings and the rest as tomli-w writes them)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return _float_text(v)
    if isinstance(v, list):
        return "[" + ", ".join(_inline(x) for x in v) + "]"
    import tomli_w

    return tomli_w.dumps({"v": v})[len("v = "):].rstrip("\n")


def _value(v: Any) -> str:
    """A TOML value: a matrix (a list of several lists of numbers) one row per line, else inline."""
    if (isinstance(v, list) and len(v) > 1
            and all(isinstance(r, list) and all(_is_number(x) for x in r) for r in v)):
        return "[\n" + "".join(f"    {_inline(r)},\n" for r in v) + "]"
    return _inline(v)


def _is_table_list(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def _key(k: str) -> str:
    import re

    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else _inline(k)


def _table_text(d: dict[str, Any], path: tuple[str, ...]) -> list[str]:
    """Lines of a table's plain keys, then its sub-tables and arrays of tables."""
    lines = [f"{_key(k)} = {_value(v)}" for k, v in d.items()
             if not isinstance(v, dict) and not _is_table_list(v)]
    for k, v in d.items():
        sub = (*path, _key(k))
        if isinstance(v, dict):
            lines += ["", f"[{'.'.join(sub)}]", *_table_text(v, sub)]
        elif _is_table_list(v):
            for item in v:
                lines += ["", f"[[{'.'.join(sub)}]]", *_table_text(item, sub)]
    return lines


def _shortest_sum_term(base: float, end: float) -> float:
    """The shortest decimal ``t`` with ``base + t == end`` exactly (``end - base`` if none is shorter)."""
    diff = end - base
    for digits in range(1, 18):
        t = float(f"{diff:.{digits}g}")
        if base + t == end:
            return t
    return diff


def _region_form(vertices: list[list[float]], form: str) -> dict[str, list[float]] | None:
    """An axis-aligned rectangle as ``box = [xmin, xmax, ymin, ymax]`` or ``rect = [x, y, w, h]``,
    the numbers chosen so that the loader rebuilds exactly these vertices; None if it cannot."""
    v = np.asarray(vertices, dtype=float)
    if v.shape != (4, 2):
        return None
    (x0, y0), (x1, _), (_, y1) = v[0], v[1], v[2]
    if not np.array_equal(v, np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])):
        return None
    try:
        if form == "box":
            numbers = [float(x0), float(x1), float(y0), float(y1)]
            poly = ConvexPolygon.box(numbers[0], numbers[1], numbers[2], numbers[3])
        else:
            numbers = [float(x0), float(y0), _shortest_sum_term(x0, x1), _shortest_sum_term(y0, y1)]
            poly = ConvexPolygon.rect(numbers[0], numbers[1], numbers[2], numbers[3])
    except ScenarioError:
        return None
    return {form: numbers} if np.array_equal(poly.vertices, v) else None


def _with_region_form(d: dict[str, Any], form: str) -> dict[str, Any]:
    """``d`` with its ``vertices`` written as a box or rect in the same place, where that is exact."""
    short = _region_form(d["vertices"], form) if "vertices" in d else None
    if short is None:
        return d
    return {**{(form if k == "vertices" else k): (short[form] if k == "vertices" else v)
               for k, v in d.items()}}


def dump_scenario_toml(scenario: Scenario) -> str:
    """The scenario as TOML text that :func:`load_scenario_file` reads back to the same scenario.

    Written for editing: a matrix one row per line, every number the shortest decimal that reads
    back as the same float (Python's ``repr``), an axis-aligned workspace or goal as ``box`` and an
    axis-aligned obstacle as ``rect`` (with the shortest width and height that rebuild the same
    vertices exactly), other polygons by their vertices.
    """
    d = scenario.to_dict()
    # TOML has no null: an option set to None (no limit) is written as the string "none".
    d["planner"] = {k: ("none" if v is None else v) for k, v in d["planner"].items()}
    for region in ("workspace", "goal"):
        d[region] = _with_region_form(d[region], "box")
    # A map's pieces as boxes: their corners are the decimals of cell edges, widths often are not.
    n_map = scenario.map.pieces if scenario.map is not None else 0
    d["obstacles"] = [_with_region_form(ob, "box" if i < n_map else "rect")
                      for i, ob in enumerate(d["obstacles"])]
    return "\n".join(_table_text(d, ())).lstrip("\n") + "\n"
