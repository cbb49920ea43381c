"""The options table (``ofdr.options``): every option's checks are generated from its entry and
tried here, on the library, a scenario file's ``[planner]`` table and the command line; the
documents that show the table are current; the label grammar reads back what it writes."""

from __future__ import annotations

import math
from dataclasses import fields

import numpy as np
import pytest
from conftest import ROOT

from ofdr.cli import build_parser, main
from ofdr.errors import OptionError
from ofdr.options import (
    TABLE_END,
    TABLE_START,
    PlannerOptions,
    choices,
    flag_names,
    option_specs,
    options_label,
    options_table,
    parse_planners,
    planner_label,
    with_options_tables,
)
from ofdr.risk.kernels import HAVE_NUMBA

SPECS = option_specs()
DEFAULTS = {f.name: f.default for f in fields(PlannerOptions)}
NUMBERS = [n for n, s in SPECS.items() if s.kind in ("int", "float")]


def _bad_values() -> list[tuple[str, object, str]]:
    """(option, value, the start of its error) for every option, from its table entry alone."""
    out: list[tuple[str, object, str]] = []
    for name, s in SPECS.items():
        if s.kind == "choice":
            out += [(name, "nonsense", f"{name}: must be one of {', '.join(choices(name))}"),
                    (name, 3, f"{name}: expected a name")]
        elif s.kind == "bool":
            out += [(name, 1, f"{name}: expected true or false"), (name, "true", f"{name}: expected true")]
        else:
            must = f"{name}: must be {s.requirement()}"
            step = 1 if s.kind == "int" else 1e-9
            if s.low is not None:
                out.append((name, s.low if s.low_open else s.low - step, must))
            if s.high is not None:
                out.append((name, s.high if s.high_open else s.high + step, must))
            want = "an integer" if s.kind == "int" else "a number"
            out += [(name, "1", f"{name}: expected {want}"), (name, True, f"{name}: expected {want}"),
                    (name, np.bool_(False), f"{name}: expected {want}")]
            if s.kind == "int":
                out += [(name, 2.0, f"{name}: expected an integer, got 2.0 (TOML reads"), (name, 2.5,
                        f"{name}: expected an integer")]
            else:
                out.append((name, math.nan, f"{name}: expected a number"))
                if not s.none:
                    out.append((name, math.inf, must))
        if not s.none:
            out.append((name, None, f"{name}: must be given"))
    return out


def _good_values() -> list[tuple[str, object, object]]:
    """(option, value, value stored): every choice, each closed end and points just inside."""
    out: list[tuple[str, object, object]] = []
    for name, s in SPECS.items():
        if s.kind == "choice":
            out += [(name, c, c) for c in choices(name) if not (name == "kernel" and c == "numba"
                                                                  and not HAVE_NUMBA)]
        elif s.kind == "bool":
            out += [(name, True, True), (name, False, False), (name, np.bool_(True), True)]
        else:
            step = 1 if s.kind == "int" else 1e-9
            if s.low is not None:
                v = s.low + step if s.low_open else s.low
                out.append((name, v, v))
            if s.high is not None:
                v = s.high - step if s.high_open else s.high
                out.append((name, v, v))
            if s.high is None:
                out.append((name, 10**6, 10**6 if s.kind == "int" else 1e6))
            kind = np.int32 if s.kind == "int" else np.float32
            out.append((name, kind(DEFAULTS[name] if DEFAULTS[name] is not None else 1), None))
            if s.none:
                out += [(name, None, "none"), (name, "none", "none"), (name, math.inf, "none")]
    return out


@pytest.mark.parametrize(("name", "value", "error"), _bad_values(),
                         ids=lambda v: repr(v)[:30])
def test_every_option_refuses_what_its_entry_excludes(name, value, error):
    with pytest.raises(OptionError) as err:
        PlannerOptions(**{name: value})
    assert str(err.value).startswith(error), str(err.value)


@pytest.mark.parametrize(("name", "value", "stored"), _good_values(), ids=lambda v: repr(v)[:30])
def test_every_option_takes_what_its_entry_allows(name, value, stored):
    got = getattr(PlannerOptions(**{name: value}), name)
    if stored == "none":
        assert got is None
    elif stored is None:  # a numpy scalar: stored as the Python number it holds (a float32 as
        # its shortest decimal, the number the user wrote)
        assert type(got) is (int if SPECS[name].kind == "int" else float) and got == float(str(value))
    else:
        assert got == stored and type(got) is type(stored if not isinstance(stored, np.generic)
                                                    else stored.item())


def test_the_table_and_the_dataclass_agree():
    assert list(SPECS) == [f.name for f in fields(PlannerOptions)]
    for name, s in SPECS.items():
        default = DEFAULTS[name]
        assert PlannerOptions().to_dict()[name] == default  # the default passes its own checks
        if s.kind == "choice":
            assert default in choices(name) and len(set(choices(name))) == len(choices(name)) >= 2
        if s.kind in ("int", "float") and default is not None:
            assert s.contains(default), name
        assert s.help and s.doc, name
        assert (s.none is not None) == (type(default) is type(None) or "None" in str(
            next(f.type for f in fields(PlannerOptions) if f.name == name))), name
    assert choices("mode") == ("det", "cc", "dr")
    # The docstring is the table's: every option is an attribute with its accepted values.
    doc = PlannerOptions.__doc__ or ""
    for name in SPECS:
        assert f"\n{name} : " in doc, name


@pytest.mark.parametrize("name", [n for n, s in SPECS.items() if s.cli])
def test_every_option_is_a_flag_of_plan_and_compare(name):
    for command in ("plan", "compare"):
        sub = build_parser()._subparsers._group_actions[0].choices[command]  # type: ignore[union-attr]
        flags = {o for a in sub._actions for o in a.option_strings}
        assert set(flag_names(name)) <= flags, (command, name)


def _cli_bad_values() -> list[tuple[str, str, str]]:
    """(flag, text, what the one-line error names) for each flag with a value."""
    out = []
    for name, s in SPECS.items():
        names = flag_names(name)
        if not names or s.kind == "bool":
            continue
        if s.kind == "choice":
            out.append((names[0], "nonsense", names[0]))
        else:
            out.append((names[0], "abc", names[0]))
            if s.low is not None:
                low = s.low if s.low_open else s.low - 1
                out.append((names[0], str(int(low) if float(low).is_integer() else low), name))
    return out


@pytest.mark.parametrize(("flag", "text", "named"), _cli_bad_values())
def test_every_flag_refuses_a_bad_value_in_one_line(capsys, monkeypatch, flag, text, named):
    import ofdr.cli.plan as cli_plan

    def refuse(*args, **kwargs):
        raise AssertionError("planning started before the arguments were checked")

    monkeypatch.setattr(cli_plan, "_run_plan", refuse)
    code = main(["plan", flag, text, "--quiet", "--no-figure"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert err[0].startswith(f"ofdr: error: {named}"), err


@pytest.mark.parametrize(("name", "value", "error"),
                         [(n, v, e) for n, v, e in _bad_values() if not isinstance(v, np.generic)
                          and not (isinstance(v, float) and not math.isfinite(v))][::3])
def test_a_scenario_planner_table_refuses_them_too(tmp_path, name, value, error):
    """The same entries guard a scenario file's ``[planner]`` table (every third case: the
    library test above has all of them; TOML has no NaN/inf literals here)."""
    import tomli_w

    from ofdr.errors import ScenarioError
    from ofdr.problem.builtin import get
    from ofdr.problem.files import load_scenario_file

    d = get("paper").to_dict()
    d["planner"] = {name: "none" if value is None else value}
    f = tmp_path / "s.toml"
    f.write_text(tomli_w.dumps(d))
    with pytest.raises((ScenarioError, OptionError)) as err:
        sc = load_scenario_file(f)
        PlannerOptions.from_mapping(sc.planner)
    assert name in str(err.value) and "Traceback" not in str(err.value)


@pytest.mark.parametrize("page", ["docs/options.md", "README.md"])
def test_the_documents_show_the_current_table(page):
    text = (ROOT / page).read_text()
    full = page.startswith("docs")
    assert with_options_tables(text, full, "" if full else "docs/") == text, \
        f"{page}: the options table is out of date; run python scripts/options_table.py"
    assert options_table(full).count("\n") == len(SPECS) + 2


def test_a_document_without_the_markers_is_refused():
    with pytest.raises(ValueError, match="no generated options table"):
        with_options_tables("# Options\n", True)
    text = f"a\n{TABLE_START}\nold\n{TABLE_END}\nb\n"
    new = with_options_tables(text, True)
    assert new.startswith(f"a\n{TABLE_START}\n| option |") and new.endswith(f"{TABLE_END}\nb\n")
    assert "old" not in new


@pytest.mark.parametrize("mode", choices("mode"))
@pytest.mark.parametrize("bound", [None, "face", "polytope", "union"])
@pytest.mark.parametrize("allocation", choices("risk_allocation"))
def test_a_planner_label_reads_back_as_the_same_planner(mode, bound, allocation):
    values = {"mode": mode, "risk_allocation": allocation} | ({"risk_bound": bound} if bound else {})
    try:
        options = PlannerOptions.from_mapping(values)
    except OptionError:
        return  # not a planner (union with per-obstacle, polytope with cc, ...)
    label = options_label(options)
    [(item, parsed)] = parse_planners(label)
    again = PlannerOptions.from_mapping(parsed)
    assert item == label and options_label(again) == label
    assert again.resolved_risk_bound == options.resolved_risk_bound
    assert again.mode == options.mode
    if mode != "det":  # det checks no risk: its label has no allocation
        assert again.risk_allocation == options.risk_allocation
    assert planner_label(mode) == mode


@pytest.mark.parametrize(("text", "error"), [
    ("dr,,cc", "item 2 of 'dr,,cc' is empty"), ("xx", "'xx': unknown mode 'xx'"),
    ("dr/nope", "'dr/nope': 'nope' is neither"), ("dr/face/union", "'dr/face/union': gives the bound twice"),
])
def test_a_bad_label_names_its_item(text, error):
    with pytest.raises(OptionError, match="^" + error.replace("(", r"\(")):
        parse_planners(text)
