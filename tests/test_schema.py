"""The result.json schema: strict JSON out, a reader that names every bad key, round trips."""

from __future__ import annotations

import copy
import json
import math
from dataclasses import fields
from typing import Any

import numpy as np
import pytest
from conftest import assert_same

import ofdr
from ofdr.errors import ResultFileError
from ofdr.problem.geometry import ConvexPolygon
from ofdr.problem.model import StateModel
from ofdr.results.files import write_result
from ofdr.results.schema import (
    SCHEMA_VERSION,
    Plan,
    PlanFile,
    dumps_strict,
    json_ready,
    load_plan,
    plan_from_document,
    result_document,
)
from ofdr.risk import bounds

# Parts of the document the reader checks only partly: a scenario file's content (checked when
# loaded as one), the free-form counters, and the options beyond those the run's keys repeat.
PARTLY_CHECKED = {"scenario": {"name"}, "stats": set(),
                  "options": {"mode", "alpha", "risk_allocation", "risk_bound", "seed"}}


def _strict_loads(text: str) -> Any:
    def refuse(token: str) -> None:
        raise AssertionError(f"non-standard JSON token {token}")

    return json.loads(text, parse_constant=refuse)


@pytest.fixture(scope="module")
def uncertain():
    """A plan with estimated obstacles (z_index, motion and sensor keys are present)."""
    res = ofdr.plan("paper-uncertain", mode="det", iterations=400, seed=0)
    assert res.goal_reached
    return res


@pytest.fixture(scope="module")
def doc(uncertain):
    return _strict_loads(dumps_strict(result_document(uncertain)))


def _keys(node: Any, prefix: str = "") -> list[tuple[str, Any]]:
    """Every (key path, value) the reader must check, objects recursed, lists of objects through
    their first and last element, free-form parts skipped."""
    out = []
    if isinstance(node, dict):
        for k, v in node.items():
            key = f"{prefix}.{k}" if prefix else k
            if prefix == "" and k in PARTLY_CHECKED:
                out.append((key, v))
                out += [(f"{key}.{kk}", node[k][kk]) for kk in sorted(PARTLY_CHECKED[k])]
                continue
            out.append((key, v))
            out += _keys(v, key)
    elif isinstance(node, list) and node and all(isinstance(x, dict) for x in node):
        for i in sorted({0, len(node) - 1}):
            out += _keys(node[i], f"{prefix}[{i}]")
    return out


def _at(doc: dict, key: str) -> tuple[Any, Any]:
    """(container, index) of a key path like ``model.obstacles[2].z_index``."""
    import re

    parts = re.findall(r"[^.\[\]]+|\[\d+\]", key)
    cur: Any = doc
    for p in parts[:-1]:
        cur = cur[int(p[1:-1])] if p.startswith("[") else cur[p]
    last = parts[-1]
    return cur, (int(last[1:-1]) if last.startswith("[") else last)


def _expect(doc: dict, *needles: str) -> str:
    with pytest.raises(ResultFileError) as err:
        plan_from_document(doc, "result")
    msg = str(err.value)
    for n in needles:
        assert n in msg, f"{n!r} not in {msg!r}"
    assert "\n" not in msg
    return msg


def test_written_document_is_read(doc, uncertain):
    plan = plan_from_document(copy.deepcopy(doc))
    assert isinstance(plan, PlanFile) and isinstance(plan.model, StateModel)
    assert plan.steps == uncertain.path.steps and plan.run_id == uncertain.run_id
    assert plan.seed == 0 and plan.mode == "det" and plan.horizon == uncertain.horizon


#: Keys a file may lack: ``calibration`` (written since the calibrated beliefs; older files read).
OPTIONAL_KEYS = {"calibration"}


def test_every_missing_key_is_named(doc):
    keys = _keys(doc)
    assert len(keys) > 80
    for key, _ in keys:
        if key in OPTIONAL_KEYS:
            continue
        d = copy.deepcopy(doc)
        box, idx = _at(d, key)
        del box[idx]
        _expect(d, f"{key}: missing")


def _wrong(v: Any) -> Any:
    if isinstance(v, bool):
        return 1
    if isinstance(v, int):
        return 1.5
    if isinstance(v, float):
        return "0.5"
    if isinstance(v, str):
        return 5
    if isinstance(v, dict):
        return [v]
    return "x"


def _leaf_path(v: Any, key: str) -> str:
    """Key path of the first number of a (nested) list of numbers."""
    while isinstance(v, list) and v:
        key, v = f"{key}[0]", v[0]
    return key


@pytest.mark.slow
def test_every_wrong_type_is_named(doc):
    n = 0
    for key, v in _keys(doc):
        if v is None or key in ("scenario", "stats", "options"):
            continue
        d = copy.deepcopy(doc)
        box, idx = _at(d, key)
        if isinstance(v, list) and v and not isinstance(v[0], dict):
            # An array (or list of names/indices): corrupt its first number, then its whole value.
            leaf = _leaf_path(v, key)
            lbox, lidx = _at(d, leaf)
            for bad in ("1", True, None):
                lbox[lidx] = bad
                _expect(d, f"{leaf}: expected ")
            box[idx] = {"not": "a list"}
            _expect(d, key)
        else:
            box[idx] = _wrong(v)
            _expect(d, f"{key}: expected")
        n += 1
    assert n > 60


def _arrays(doc: dict) -> list[str]:
    return [k for k, v in _keys(doc)
            if isinstance(v, list) and v and not isinstance(v[0], dict | str)]


def test_every_wrong_shape_is_named(doc):
    names = _arrays(doc)
    assert {"path.cov", "policy.K", "model.A", "obstacles[0].normals"} <= set(names)
    for key in names:
        d = copy.deepcopy(doc)
        box, idx = _at(d, key)
        box[idx] = box[idx][:-1]  # one row short
        msg = _expect(d)
        assert key in msg or key.rsplit(".", 1)[0] in msg, (key, msg)
        if isinstance(box[idx][0] if box[idx] else None, list) and len(box[idx]) > 1:
            d = copy.deepcopy(doc)
            box, idx = _at(d, key)
            box[idx][1] = box[idx][1][:-1]  # ragged rows
            _expect(d, f"{key}[1]: expected shape")


def test_shape_message_spells_symbols_and_numbers(doc):
    d = copy.deepcopy(doc)
    d["path"]["cov"] = d["path"]["cov"][:-1]
    N, nz = d["path"]["steps"], len(d["model"]["A"])
    msg = _expect(d)
    assert msg == (f"result: path.cov: expected shape (N+1, nz, nz) = ({N + 1}, {nz}, {nz}), "
                   f"got ({N}, {nz}, {nz})")
    d = copy.deepcopy(doc)
    d["policy"]["L"] = [row[:-1] for row in d["policy"]["L"]]  # policy and path disagree on nz
    _expect(d, "policy.L: expected shape (N, nz, p)")


def test_non_finite_values_are_refused(doc):
    for key, bad in [("path.mean", math.nan), ("model.W", math.inf), ("policy.k", -math.inf)]:
        d = copy.deepcopy(doc)
        leaf = _leaf_path(d[key.split(".")[0]][key.split(".")[1]], key)
        box, idx = _at(d, leaf)
        box[idx] = bad
        # Written non-strictly (NaN / Infinity tokens), as another program might.
        _expect(json.loads(json.dumps(d)), f"{leaf}: expected a finite number")
    d = copy.deepcopy(doc)
    d["alpha"] = math.inf
    _expect(d, "alpha: expected a finite number")


def test_inconsistencies_are_named(doc):
    d = copy.deepcopy(doc)
    d["mode"] = "dr"
    _expect(d, "mode / options.mode: mode is 'dr' but options.mode is 'det'")
    d = copy.deepcopy(doc)
    d["path"]["steps"] -= 1
    _expect(d, "path.steps: expected (len(path.nodes) - 1) * model.horizon")
    d = copy.deepcopy(doc)
    d["obstacles"][1]["name"] = "X"
    _expect(d, "obstacles[1].name: 'X' differs from model.obstacles[1].name")
    d = copy.deepcopy(doc)
    d["obstacles"][0]["offsets"][0] += 0.1
    _expect(d, "obstacles[0]: obstacles[0].normals/offsets are not the faces of obstacles[0].vertices")
    d = copy.deepcopy(doc)
    d["model"]["W"][0][1] += 1.0
    _expect(d, "model.W: not symmetric")
    d = copy.deepcopy(doc)
    d["model"]["obstacles"][0]["z_index"] = [0, 1]  # the robot's own position
    _expect(d, "model.obstacles[0].z_index[0]: expected an integer in")
    d = copy.deepcopy(doc)
    d["policy"]["k"][3][0] += 0.5
    _expect(d, "path: inconsistent")
    d = copy.deepcopy(doc)
    d["run_id"] = "not-a-uuid"
    _expect(d, "run_id: expected 32 lowercase hex digits")
    d = copy.deepcopy(doc)
    d["goal_reached"] = False
    _expect(d, "path: given although goal_reached is false")
    d = copy.deepcopy(doc)
    d["policy"] = None
    _expect(d, "policy: null although goal_reached is true")


def test_versions_and_non_documents(doc):
    for v, msg in [(SCHEMA_VERSION + 1, "newer"), (1, "older"), ("3", "expected an integer")]:
        d = copy.deepcopy(doc)
        d["schema_version"] = v
        _expect(d, "schema_version", msg)
    _expect([doc], "not a result document")
    d = copy.deepcopy(doc)
    del d["schema_version"]
    _expect(d, "schema_version: missing; not an ofdr result.json")


def test_load_plan_of_result_equals_load_plan_of_file(uncertain, tmp_path):
    write_result(uncertain, tmp_path, figure=False)
    a, b = load_plan(uncertain), load_plan(tmp_path / "result.json")
    assert b.path == tmp_path / "result.json" and a.path is None
    for f in fields(Plan):
        if f.name not in ("source", "path", "text_sha256", "scenario_object"):
            assert_same(getattr(a, f.name), getattr(b, f.name), f.name)
    assert a.text_sha256 is None and a.sha256 == b.sha256 == b.text_sha256
    # The scenario: the one planned in (memory), and that file's scenario entry read back (file).
    assert a.scenario is uncertain.scenario and b.scenario_object is None
    assert_same(a.scenario, b.scenario, "scenario")


@pytest.mark.parametrize("name", ["paper", "paper-uncertain", "crossing", "no-obstacles"])
def test_state_model_round_trip(name):
    sc = ofdr.scenarios.paper().replace(obstacles=()) if name == "no-obstacles" else ofdr.scenarios.get(name)
    model = StateModel.from_scenario(sc)
    again = StateModel.from_dict(_strict_loads(json.dumps(model.to_dict())))
    assert_same(model, again)
    assert again.n_obstacles == len(sc.obstacles)


def test_plan_file_views_delegate_to_the_model(uncertain):
    plan = load_plan(uncertain)
    m = plan.model
    for name, value in [("A", m.A), ("B", m.B), ("G", m.G), ("C", m.C), ("H", m.H), ("W", m.W),
                        ("V", m.V), ("rel", m.rel), ("obstacle_normals", m.face_normals),
                        ("obstacle_offsets", m.face_offsets)]:
        assert getattr(plan, name) is value, name
    assert plan.position_index == m.position_index and plan.obstacle_names == m.obstacle_names
    assert plan.workspace_normals is plan.workspace.normals and plan.n_obstacles == 5
    with pytest.raises(AttributeError):
        plan.A = np.eye(2)  # read-only


@pytest.mark.parametrize("allocation", ["optimal", "uniform", "per-obstacle"])
def test_allocated_is_the_risk_modules_rule(one_obstacle, allocation):
    res = ofdr.plan(one_obstacle, mode="cc", risk_allocation=allocation, iterations=800, seed=1)
    assert res.goal_reached
    plan = load_plan(res)
    expect = bounds.allocated(plan.risk_per_obstacle, allocation, plan.alpha)
    np.testing.assert_array_equal(plan.allocated(), expect)
    if allocation == "optimal":
        assert np.allclose(plan.allocated().sum(axis=1), plan.alpha)


def test_strict_json_null_encodings(paper, tmp_path):
    free = paper.replace(obstacles=())
    res = ofdr.plan(free, mode="det", iterations=300, seed=0, time_budget=float("inf"))
    assert res.goal_reached and res.path.min_clearance == math.inf
    write_result(res, tmp_path, figure=False)
    doc = _strict_loads((tmp_path / "result.json").read_text())
    assert doc["path"]["min_clearance"] is None and doc["options"]["time_budget"] is None
    assert doc["options"]["mu_max"] is None
    plan = load_plan(tmp_path)
    assert plan.min_clearance == math.inf and plan.options["time_budget"] is None
    assert plan.allocated().shape == (plan.steps + 1, 0)


def test_one_point_path_is_read(paper):
    s = paper.start_position
    sc = paper.replace(goal=ConvexPolygon.box(s[0] - 0.1, s[0] + 0.1, s[1] - 0.05, s[1] + 0.1, "goal"))
    res = ofdr.plan(sc, mode="det", iterations=5)
    assert res.goal_reached and res.path.steps == 0
    plan = load_plan(res)
    assert plan.K.shape == (0, 2, 4) and plan.L.shape == (0, 4, 2) and plan.mean.shape == (1, 4)
    assert plan.min_clearance == math.inf


def test_json_ready_encodes_inf_as_null_and_refuses_nan():
    assert json_ready({"a": [1.0, math.inf, -math.inf], "b": np.float64(2), "c": np.int64(3),
                       "d": np.array([True])}) == {"a": [1.0, None, None], "b": 2.0, "c": 3, "d": [True]}
    with pytest.raises(ValueError, match=r"families\.x\[1\] is NaN"):
        json_ready({"families": {"x": [0.0, math.nan]}})


def test_a_plan_in_memory_and_its_written_file_are_the_same_plan(tmp_path):
    """load_plan(PlanResult) reads the document without a JSON text round trip; the file written
    from the same result gives an equal plan and the same sha256 (provenance names the file)."""
    import dataclasses

    import ofdr
    from ofdr.results.files import write_result
    from ofdr.results.schema import load_plan

    res = ofdr.plan("paper", mode="det", iterations=200, seed=0)
    assert res.path is not None
    write_result(res, tmp_path, figure=False)
    mem, disk = load_plan(res), load_plan(tmp_path)
    assert mem.sha256 == disk.sha256
    assert mem.path is None and disk.path == tmp_path / "result.json"
    for f in dataclasses.fields(mem):
        a, b = getattr(mem, f.name), getattr(disk, f.name)
        if f.name in ("source", "path", "model", "workspace", "goal", "text_sha256", "scenario_object"):
            continue
        if isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, b, err_msg=f.name)
        else:
            assert a == b, f.name
    np.testing.assert_array_equal(mem.model.prior_cov, disk.model.prior_cov)


def test_sparse_per_obstacle_bounds_read_back(doc):
    """``path.risk_per_obstacle`` written sparse (as a big map's are) reads back to the same array;
    a malformed sparse entry gets one line naming the key."""
    from ofdr.results.document import sparse_entry

    dense = np.array(doc["path"]["risk_per_obstacle"])
    fill = 0.5  # a value no entry has: every entry is listed
    rows, cols = np.nonzero(dense != fill)
    d = copy.deepcopy(doc)
    d["path"]["risk_per_obstacle"] = {"shape": list(dense.shape), "fill": fill,
                                      "index": np.stack([rows, cols], 1).tolist(),
                                      "value": dense[rows, cols].tolist()}
    np.testing.assert_array_equal(plan_from_document(d).risk_per_obstacle, dense)
    for key, val, msg in [("shape", [dense.shape[0] + 1, dense.shape[1]], "risk_per_obstacle.shape"),
                          ("index", [[dense.shape[0], 0]], "risk_per_obstacle.index[0]"),
                          ("index", [[0]], "risk_per_obstacle.index[0]"),
                          ("value", [], "risk_per_obstacle.value: expected one value per index entry"),
                          ("fill", None, "risk_per_obstacle")]:
        bad = copy.deepcopy(d)
        bad["path"]["risk_per_obstacle"][key] = val
        if key == "index":
            bad["path"]["risk_per_obstacle"]["value"] = [0.5]
        _expect(bad, msg)
    # the writer: dense for small arrays, sparse when most entries share a value, and exact
    rng = np.random.default_rng(0)
    big = np.full((300, 400), 0.0125)
    big[rng.integers(0, 300, 900), rng.integers(0, 400, 900)] = rng.random(900)
    entry = sparse_entry(big)
    assert isinstance(entry, dict) and entry["fill"] == 0.0125
    back = np.full(entry["shape"], entry["fill"])
    idx = np.array(entry["index"])
    back[idx[:, 0], idx[:, 1]] = entry["value"]
    np.testing.assert_array_equal(back, big)
    assert isinstance(sparse_entry(rng.random((300, 400))), list)  # nothing shared: dense
    assert isinstance(sparse_entry(np.zeros((3, 5))), list)  # small: dense
    old = copy.deepcopy(doc)
    old["schema_version"] = 2  # version 2 files (dense only) are read too
    np.testing.assert_array_equal(plan_from_document(old).risk_per_obstacle, dense)
