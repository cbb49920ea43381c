"""Sweep specs: expansion to runs, run keys and seeds, the reproducing commands, bad specs."""

from __future__ import annotations

import json
import shlex
import tomllib
from pathlib import Path

import numpy as np
import pytest

import ofdr
from ofdr.cli import build_parser, main
from ofdr.cli.flags import _option_values
from ofdr.problem.files import dump_scenario_toml
from ofdr.sweep.records import plan_command
from ofdr.sweep.spec import SweepError, build_spec, load_spec

BASE = """
[sweep]
name = "t"
scenarios = ["paper"]
modes = ["det", "dr/per-obstacle"]
alpha = [0.05, 0.1]
seeds = 3
iterations = 150
"""

#: Seed 2, alpha 0.1: one run per mode.
ONE_RUN = BASE.replace("seeds = 3", "seeds = [2]").replace("alpha = [0.05, 0.1]", "alpha = 0.1")


def doc(text: str = BASE) -> dict:
    return tomllib.loads(text)


def test_expansion_order_and_fields():
    spec = build_spec(doc(BASE + "[sweep.planner]\ngamma = [10.0, 20.0]\nrewire = false\n"))
    assert len(spec.runs) == 1 * 2 * 2 * 2 * 3
    assert [r.index for r in spec.runs] == list(range(len(spec.runs)))
    first = spec.runs[0]
    got = (first.mode_item, first.variant, first.options.alpha, first.options.seed)
    assert got == ("det", "gamma=10", 0.05, 0)
    assert first.planner == "det gamma=10"
    # rewire has one value: fixed for every run, not a variant
    assert all(r.options.rewire is False and "rewire" not in r.variant for r in spec.runs)
    po = [r for r in spec.runs if r.mode_item == "dr/per-obstacle"]
    assert {r.options.risk_allocation for r in po} == {"per-obstacle"}
    assert {r.options.iterations for r in spec.runs} == {150}
    assert [r.options.seed for r in spec.runs[:3]] == [0, 1, 2]
    assert len({r.key for r in spec.runs}) == len(spec.runs)


def test_keys_and_validation_seeds_depend_on_the_run_not_its_position():
    v = "[sweep.validate]\nsamples = 100\nnoise = [\"gaussian\"]\nseed = 7\n"
    a = build_spec(doc(BASE + v))
    b = build_spec(doc(ONE_RUN + v))
    ra = {(r.mode_item, r.options.alpha, r.options.seed): r for r in a.runs}
    for r in b.runs:
        twin = ra[(r.mode_item, 0.1, 2)]
        assert r.index != twin.index
        assert (r.key, r.validate_seed) == (twin.key, twin.validate_seed)
    # the seed is the SeedSequence child named in the record
    r = a.runs[4]
    child = np.random.SeedSequence(7, spawn_key=(r.validate_spawn_key,))
    assert r.validate_seed == int(child.generate_state(1, dtype=np.uint64)[0])
    assert len({r.validate_seed for r in a.runs}) == len(a.runs)
    # another root seed, another sample count: other runs (keys), other seeds
    c = build_spec(doc(BASE + v.replace("seed = 7", "seed = 8")))
    assert not {r.key for r in c.runs} & {r.key for r in a.runs}
    assert not {r.validate_seed for r in c.runs} & {r.validate_seed for r in a.runs}
    d = build_spec(doc(BASE + v.replace("samples = 100", "samples = 101")))
    assert not {r.key for r in d.runs} & {r.key for r in a.runs}
    assert a.digest == build_spec(doc(BASE + v)).digest != d.digest


def test_key_follows_the_scenario_file_content(tmp_path):
    f = tmp_path / "room.toml"
    f.write_text(dump_scenario_toml(ofdr.scenarios.paper()))
    spec_text = BASE.replace('["paper"]', '["room.toml"]')
    (tmp_path / "s.toml").write_text(spec_text)
    k1 = [r.key for r in load_spec(tmp_path / "s.toml").runs]
    assert load_spec(tmp_path / "s.toml").runs[0].scenario_file == str(f.resolve())
    f.write_text(dump_scenario_toml(ofdr.scenarios.paper().replace(name="edited")))
    k2 = [r.key for r in load_spec(tmp_path / "s.toml").runs]
    assert not set(k1) & set(k2)


def test_plan_command_parses_back_to_the_runs_options():
    spec = build_spec(doc(BASE.replace('modes = ["det", "dr/per-obstacle"]',
                                       'modes = ["det", "dr/polytope/uniform", "dr"]')
                          + "[sweep.planner]\nmax_step = [\"none\", 0.3]\nrewire = false\ngamma = 12.5\n"))
    parser = build_parser()
    for run in spec.runs:
        argv = shlex.split(plan_command(run))
        assert argv[:2] == ["ofdr", "plan"]
        args = parser.parse_args(argv[1:])
        opts = _option_values(args)
        opts["mode"] = args.mode
        got = ofdr.api.resolve_options(ofdr.scenarios.get(args.scenario), **opts)
        assert got == run.options, plan_command(run)


def test_the_record_command_reproduces_the_row(tmp_path):
    """Plan and validate with the record's own commands: same tree, same Monte Carlo figures."""
    from ofdr.sweep.run import execute_run

    spec = build_spec(doc(ONE_RUN
                          + "[sweep.validate]\nsamples = 300\nnoise = [\"gaussian\", \"sparse\"]\n"))
    run = next(r for r in spec.runs if r.mode_item == "det")
    rec = execute_run(run, spec.scenarios[run.scenario])
    assert rec["status"] == "ok" and rec["goal_reached"]
    plan_argv = shlex.split(rec["command"])
    out = tmp_path / plan_argv[plan_argv.index("--out") + 1]
    plan_argv[plan_argv.index("--out") + 1] = str(out)
    assert main(plan_argv[1:] + ["--quiet", "--no-figure"]) == 0
    res = json.loads((out / "result.json").read_text())
    assert res["path"]["cost"] == rec["cost"] and res["tree"]["nodes"] == rec["nodes"]
    val_argv = shlex.split(rec["validate_command"])
    val_argv[2] = str(out)
    assert main(val_argv[1:] + ["--quiet", "--no-figure", "--out", str(tmp_path / "v")]) == 0
    v = json.loads((tmp_path / "v" / "validate.json").read_text())
    assert v["seed"] == rec["validate_seed"]
    for fam in ("gaussian", "sparse:0.05"):
        ours = v["families"][fam]
        assert max(ours["step_total"]) == rec[f"{fam}.worst_violation"]
        assert ours["path_collision"] == rec[f"{fam}.path_collision"]


H = '[sweep]\nname = "x"\nscenarios = ["paper"]\n'
BAD = [
    (H + 'alhpa = 0.1\n', "sweep.alhpa: unknown key"),
    (H + 'alpha = [0.05, 0.7]\n', "sweep.alpha[1]: must be in (0, 0.5]"),
    (H + 'alpha = "0.1"\n', "sweep.alpha: expected a number, got the string"),
    (H + 'alpha = []\n', "sweep.alpha: is an empty list"),
    (H + 'modes = ["dr/bogus"]\n', "sweep.modes[0]: 'dr/bogus'"),
    (H + 'modes = ["dr", "dr/union"]\n', "sweep.modes: 'dr/union' is the same"),
    ('[sweep]\nname = "x"\nscenarios = ["nope.toml"]\n', "sweep.scenarios[0]: scenario file"),
    ('[sweep]\nname = "x"\nscenarios = ["papr"]\n', "sweep.scenarios[0]: 'papr' is neither"),
    ('[sweep]\nname = "x"\nscenarios = []\n', "sweep.scenarios: is an empty list"),
    ('[sweep]\nname = "x"\n', "sweep.scenarios: required key is missing"),
    (H + 'seeds = 0\n', "sweep.seeds: a count must be in [1,"),
    (H + 'seeds = [1, 1]\n', "sweep.seeds: 1 is listed twice"),
    (H + 'iterations = 0\n', "sweep.iterations: must be an integer >= 1"),
    (H + '[sweep.planner]\ngama = 3\n', "did you mean gamma?"),
    (H + '[sweep.planner]\ngamma = [1.0, -2.0]\n',
     "sweep.planner.gamma[1]: must be a positive finite number"),
    (H + '[sweep.planner]\nalpha = 0.1\n', "give it as sweep.alpha"),
    (H + 'modes = ["det"]\n[sweep.planner]\nwalls = "risk"\n',
     "modes item 'det', alpha 0.05) is refused: walls: 'risk'"),
    (H + '[sweep.validate]\nnoise = ["gaussian", "bogus"]\n',
     "sweep.validate.noise[1]: unknown family 'bogus'"),
    (H + '[sweep.validate]\nsamples = 0\n', "sweep.validate.samples"),
    ('[sweep]\nname = 3\nscenarios = ["paper"]\n', "sweep.name: expected a string"),
    (H + 'seeds = 30000\n', "expands to 120,000 runs, over the limit"),
    ("[sweep\n", "not valid TOML"),
    ("[other]\n", "sweep: required key is missing"),
]


@pytest.mark.parametrize("text, expected", BAD, ids=[b[1][:40] for b in BAD])
def test_bad_specs_fail_before_any_work_with_one_line(tmp_path, capsys, text, expected):
    spec = tmp_path / "bad.toml"
    spec.write_text(text)
    out = tmp_path / "out"
    assert main(["sweep", str(spec), "--out", str(out), "--workers", "0", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"ofdr: error: spec file {spec}: "), err
    assert expected in err, err
    assert not out.exists()


def test_library_errors_are_sweep_errors():
    with pytest.raises(SweepError, match="sweep.alpha"):
        build_spec({"sweep": {"name": "x", "scenarios": ["paper"], "alpha": True}})
    assert issubclass(SweepError, ofdr.OfdrError)


def test_flag_errors(tmp_path, capsys):
    spec = tmp_path / "s.toml"
    spec.write_text(BASE)
    assert main(["sweep", str(spec), "--out", str(tmp_path / "o"), "--workers", "-1"]) == 2
    assert "--workers: must be >= 0" in capsys.readouterr().err
    both = ["--workers", "1", "--scheduler", "tcp://x:1"]
    assert main(["sweep", str(spec), "--out", str(tmp_path / "o"), *both]) == 2
    assert "--workers: contradicts --scheduler" in capsys.readouterr().err
    assert main(["sweep", str(spec)]) == 2
    assert "--out: missing" in capsys.readouterr().err
    (tmp_path / "file").write_text("")
    assert main(["sweep", str(spec), "--out", str(tmp_path / "file"), "--workers", "0"]) == 2
    assert capsys.readouterr().err.startswith(f"ofdr: error: {tmp_path / 'file'}")
    assert not Path(tmp_path / "o").exists()
