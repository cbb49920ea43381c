"""One Plan type: a plan in memory and the plan read from its written file are the same Plan; the
section models refuse every key with one line naming it; planning and checking in one process
never turn the plan into JSON text."""

from __future__ import annotations

import copy
import dataclasses
import json
import typing
from typing import Any

import numpy as np
import pytest
from conftest import assert_same
from pydantic import BaseModel

import ofdr
from ofdr.errors import ResultFileError
from ofdr.results import schema
from ofdr.results.document import result_document
from ofdr.results.files import write_result
from ofdr.results.plan import Plan, PlanFile
from ofdr.results.reader import load_plan, plan_from_document, plan_of
from ofdr.results.sections import ResultDocument
from ofdr.results.strict_json import json_bytes

# Provenance: where a plan came from, which differs between a plan in memory and its file.
PROVENANCE = {"source", "path", "text_sha256", "scenario_object"}


@pytest.fixture(scope="module")
def linear():
    res = ofdr.plan("paper-uncertain", mode="cc", iterations=400, seed=0)
    assert res.goal_reached
    return res


@pytest.fixture(scope="module")
def unicycle():
    res = ofdr.plan("unicycle", iterations=300, seed=1)
    assert res.goal_reached and res.path is not None and res.path.u_nominal is not None
    return res


def _same_plan(mem: Plan, disk: Plan) -> None:
    for f in dataclasses.fields(Plan):
        if f.name not in PROVENANCE:
            assert_same(getattr(mem, f.name), getattr(disk, f.name), f.name)
    assert mem.sha256 == disk.sha256
    assert_same(mem.scenario, disk.scenario, "scenario")


@pytest.mark.parametrize("which", ["linear", "unicycle"])
def test_a_plan_from_memory_is_the_plan_read_from_its_file(which, request, tmp_path):
    res = request.getfixturevalue(which)
    write_result(res, tmp_path, figure=False)
    mem, disk = res.to_plan(), load_plan(tmp_path / "result.json")
    assert type(mem) is type(disk) is Plan
    _same_plan(mem, disk)
    # Provenance says where each came from; the memory one names the file's bytes all the same.
    assert (mem.path, mem.text_sha256, mem.scenario_object) == (None, None, res.scenario)
    assert disk.path == tmp_path / "result.json" and disk.scenario_object is None
    assert disk.text_sha256 == disk.sha256 == __import__("hashlib").sha256(
        (tmp_path / "result.json").read_bytes()).hexdigest()
    # The policy, the moments and the risks are the result's own arrays, value for value.
    p = res.path
    for name in ("K", "k", "L", "mean", "cov", "estimate_cov", "filter_cov", "risk", "risk_per_obstacle"):
        np.testing.assert_array_equal(getattr(mem, name), getattr(p, name), err_msg=name)
    if p.u_nominal is not None:
        np.testing.assert_array_equal(mem.u_nominal, p.u_nominal)


def test_every_way_to_a_plan_gives_the_same_plan(linear, tmp_path):
    write_result(linear, tmp_path, figure=False)
    ways = [linear.to_plan(), plan_of(linear), load_plan(linear), schema.load_plan(linear),
            load_plan(tmp_path), load_plan(str(tmp_path / "result.json"))]
    for other in ways[1:]:
        _same_plan(ways[0], other)
    assert PlanFile is Plan and schema.PlanFile is Plan and schema.plan_from_document is plan_from_document


def test_the_written_file_is_the_document_byte_for_byte(linear, tmp_path):
    """``result.json`` is the serialisation of the document the Plan is read from."""
    write_result(linear, tmp_path, figure=False)
    assert (tmp_path / "result.json").read_bytes() == json_bytes(result_document(linear))


# --------------------------------------------------------------------------- no JSON text in process


class _NoText:
    """``json.dumps`` that refuses a plan's document (anything holding a ``policy``)."""

    def __init__(self) -> None:
        self.real = json.dumps

    def __call__(self, obj: Any, *args: Any, **kwargs: Any) -> str:
        if isinstance(obj, dict) and ("policy" in obj or "schema_version" in obj):
            raise AssertionError("the plan was serialised to JSON text")
        return self.real(obj, *args, **kwargs)


def test_in_process_validation_makes_no_json_text(linear, monkeypatch):
    from ofdr.montecarlo.noise import parse_families
    from ofdr.montecarlo.validate import validate

    monkeypatch.setattr(json, "dumps", _NoText())
    with pytest.raises(AssertionError, match="serialised"):
        json.dumps(result_document(linear))  # the guard bites
    plan = linear.to_plan()
    rep = validate(plan, parse_families("gaussian"), samples=200, seed=0, quiet=True)
    assert rep.families["gaussian"].samples == 200
    assert "sha256" not in plan.__dict__  # never asked for, so never computed
    monkeypatch.undo()
    assert len(plan.sha256) == 64  # on request (a report names the file), made then


def test_a_sweep_run_makes_no_json_text_of_its_plan(tmp_path, monkeypatch):
    from ofdr.sweep.run import execute_run
    from ofdr.sweep.spec import load_spec

    (tmp_path / "spec.toml").write_text(
        '[sweep]\nname = "one"\nscenarios = ["paper"]\nmodes = ["det"]\nalpha = [0.1]\nseeds = 1\n'
        'iterations = 200\n[sweep.validate]\nsamples = 200\nnoise = ["gaussian"]\nseed = 0\n')
    spec = load_spec(tmp_path / "spec.toml")
    run = spec.runs[0]
    monkeypatch.setattr(json, "dumps", _NoText())
    rec = execute_run(run, spec.scenarios[run.scenario])
    assert rec["status"] == "ok", rec.get("error")
    assert rec["goal_reached"] and rec["gaussian.samples"] == 200


# --------------------------------------------------------------------------- the section models


def _fields(model: type[BaseModel], prefix: str = "") -> list[tuple[str, Any]]:
    """(key path, annotation) of every field of a section model, nested models recursed (a list of
    models through its first element)."""
    out = []
    hints = typing.get_type_hints(model, include_extras=True)
    for name in model.model_fields:
        key = f"{prefix}.{name}" if prefix else name
        ann = hints[name]
        out.append((key, ann))
        inner = [a for a in typing.get_args(ann) if isinstance(a, type) and issubclass(a, BaseModel)]
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            inner = [ann]
        if typing.get_origin(ann) is list and inner:
            out += _fields(inner[0], f"{key}[0]")
        elif inner:
            out += _fields(inner[0], key)
    return out


def _at(doc: dict, key: str) -> tuple[Any, Any] | None:
    import re

    cur: Any = doc
    parts = re.findall(r"[^.\[\]]+|\[\d+\]", key)
    for p in parts[:-1]:
        idx: Any = int(p[1:-1]) if p.startswith("[") else p
        in_list = isinstance(cur, list) and isinstance(idx, int) and idx < len(cur)
        if in_list or isinstance(cur, dict) and idx in cur:
            cur = cur[idx]
        else:
            return None
    last = parts[-1]
    if not isinstance(cur, dict) or last not in cur:
        return None
    return cur, last


@pytest.mark.parametrize("which", ["linear", "unicycle"])
def test_every_field_the_models_refuse_is_named_in_one_line(which, request):
    """Each field of every section model, given a value of no JSON type it accepts, is refused
    with ``<source>: <its key path>: expected ...`` — one line, no traceback."""
    doc = json.loads(json.dumps(result_document(request.getfixturevalue(which))))
    n = 0
    for key, ann in _fields(ResultDocument):
        if key == "schema_version":
            continue  # checked before the models (a different version has a different layout)
        found = _at(doc, key)
        if found is None:
            continue  # an optional key the document leaves out (a linear robot's u_nominal, ...)
        box, idx = found
        d = copy.deepcopy(doc)
        box_d, _ = _at(d, key)  # type: ignore[misc]
        # An object where none is taken, a list where an object is.
        takes_object = typing.get_origin(ann) is not list and ("dict" in str(ann) or "Section" in str(ann))
        box_d[idx] = [1] if takes_object else {"x": 1}
        with pytest.raises(ResultFileError) as err:
            plan_from_document(d, "result file r.json")
        msg = str(err.value)
        assert msg.startswith(f"result file r.json: {key}: expected "), (key, msg)
        assert "\n" not in msg and "Input should" not in msg and "pydantic" not in msg, msg
        n += 1
    assert n > 60


def test_missing_and_bounded_keys_name_what_is_expected(linear):
    doc = json.loads(json.dumps(result_document(linear)))
    for key, bad, want in [("tree.nodes", 0, "tree.nodes: expected an integer >= 1, got 0"),
                           ("timing.planning_s", -1.0, "timing.planning_s: expected a number >= 0, got -1.0"),
                           ("model.dt", 0.0, "model.dt: expected a positive number, got 0.0"),
                           ("path.nodes[1]", -2, "path.nodes[1]: expected an integer >= 0, got -2"),
                           ("seed", True, "seed: expected an integer, got the boolean true"),
                           ("obstacles[0].kind", 3, "obstacles[0].kind: expected a string, got 3")]:
        d = copy.deepcopy(doc)
        box, idx = _at(d, key) if "[1]" not in key else (d["path"]["nodes"], 1)  # type: ignore[misc]
        box[idx] = bad
        with pytest.raises(ResultFileError) as err:
            plan_from_document(d, "result")
        assert str(err.value) == f"result: {want}"
