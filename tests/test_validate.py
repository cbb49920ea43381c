"""Monte Carlo validation: noise moments, closed-loop moments, the DR promise, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

import ofdr
from ofdr.cli import main
from ofdr.errors import OptionError, ResultFileError
from ofdr.montecarlo.noise import FAMILIES, NoiseFamily, parse_families, parse_family
from ofdr.montecarlo.validate import ClosedLoop, validate, wilson_interval
from ofdr.results.files import write_result
from ofdr.results.schema import load_plan

ALL = "gaussian,uniform,laplace,student-t,sparse,worst-case"


@pytest.mark.parametrize("text", ["gaussian", "uniform", "laplace", "student-t:5", "student-t:3.5",
                                  "sparse:0.05", "sparse:0.5"])
def test_family_moments(text):
    fam = parse_family(text)
    x = fam.standard(np.random.default_rng(0), (6, 400000))
    n = x.shape[1]
    np.testing.assert_allclose(x.mean(axis=1), 0.0, atol=6 / np.sqrt(n) * 2)
    cov = np.cov(x)
    # Heavy tails make the variance noisy; the bound scales with the fourth moment.
    tol = 0.03 if fam.name in ("gaussian", "uniform", "laplace") else 0.12
    np.testing.assert_allclose(cov, np.eye(6), atol=tol)


def test_family_shapes_differ():
    rng = np.random.default_rng(1)
    kurt = {}
    for t in ("gaussian", "uniform", "laplace", "sparse:0.05"):
        x = parse_family(t).standard(rng, (200000,))
        kurt[t] = np.mean(x**4)
    assert kurt["uniform"] < 2 < kurt["gaussian"] < 4 < kurt["laplace"] < 10 < kurt["sparse:0.05"]


def test_parse_errors():
    for bad, msg in [("cauchy", "unknown family"), ("student-t:2", "nu > 2"), ("sparse:0", "p in"),
                     ("sparse:1.5", "p in"), ("gaussian:3", "no parameter"), ("", "at least one"),
                     ("student-t:inf", "finite"), ("student-t:nan", "finite"), ("sparse:nan", "finite")]:
        with pytest.raises(OptionError, match=msg):
            parse_families(bad)
    assert set(FAMILIES) == {f.name for f in parse_families(ALL)}


def test_wilson_interval_closed_form():
    lo, hi = wilson_interval(np.array(0), 100)
    assert lo == 0 and abs(hi - 0.0370) < 1e-3
    lo, hi = wilson_interval(np.array(50), 100)
    assert abs(lo - 0.4038) < 1e-3 and abs(hi - 0.5962) < 1e-3


@pytest.fixture(scope="module")
def plans(one_obstacle):
    """CC and DR plans on the one-obstacle map (the DR margin is active on its path)."""
    out = {}
    for mode in ("cc", "dr"):
        res = ofdr.plan(one_obstacle, mode=mode, iterations=800, seed=1)
        assert res.goal_reached, mode
        out[mode] = res
    return out


def test_simulated_moments_match_planned(plans):
    plan = load_plan(plans["dr"])
    rep = validate(plan, parse_families("gaussian,sparse:0.2,worst-case"), samples=40000, seed=3)
    for name, fr in rep.families.items():
        assert fr.mean_error.max() < 0.03, name
        assert fr.cov_error.max() < 0.06, name


def test_worst_case_direction_matches_planned_std(plans):
    plan = load_plan(plans["cc"])
    loop = ClosedLoop(plan)
    wc = loop.worst_case()
    S = loop._sensitivity(wc.step)[: loop.nz][list(plan.position_index)]
    # The sensitivity reproduces the planned position covariance at that step.
    np.testing.assert_allclose(S @ S.T, plan.cov[wc.step][:2, :2], rtol=1e-9, atol=1e-15)
    assert abs(np.linalg.norm(wc.g) - 1) < 1e-12 and abs(wc.g @ wc.u) < 1e-9
    assert wc.dprime >= wc.d and wc.mass <= 1 / (1 + wc.d**2)


def test_dr_within_bound_under_every_family_cc_exceeded_by_worst_case(plans):
    dr = validate(load_plan(plans["dr"]), parse_families(ALL), samples=20000, seed=0)
    for name, fr in dr.families.items():
        # Empirical violation within the allocation (up to sampling error) at every step.
        assert np.all(fr.ci_low <= fr.allocated + 1e-12), name
        assert np.all(fr.step_total_ci[0] <= fr.allocated.sum(axis=1) + 1e-12), name
    wc = dr.families["worst-case"]
    assert wc.step_total.max() > 0.2 * 0.05, "the worst case must actually attack the DR plan"
    cc = validate(load_plan(plans["cc"]), parse_families("gaussian,worst-case"), samples=20000, seed=0)
    assert np.all(cc.families["gaussian"].step_total_ci[0] <= 0.05)
    t = cc.families["worst-case"].worst_case.step
    assert cc.families["worst-case"].step_total_ci[0][t] > 0.05
    assert cc.families["worst-case"].worst_ratio > 1.5


def test_same_seed_same_figures(plans):
    plan = load_plan(plans["cc"])
    a = validate(plan, parse_families("laplace,worst-case"), samples=3000, seed=5).to_dict()
    b = validate(plan, parse_families("laplace,worst-case"), samples=3000, seed=5).to_dict()
    c = validate(plan, parse_families("laplace,worst-case"), samples=3000, seed=6).to_dict()
    for d in (a, b, c):
        d.pop("elapsed_s"), d.pop("rollout_steps_per_s")
    assert a == b and a != c


def test_chunking_keeps_the_statistics(plans):
    plan = load_plan(plans["cc"])
    fam = [NoiseFamily("gaussian")]
    big = validate(plan, fam, samples=3000, seed=2, chunk_floats=10**9)
    small = validate(plan, fam, samples=3000, seed=2, chunk_floats=1)  # 256-rollout chunks
    # Different chunking draws different numbers, but the statistics agree in distribution.
    assert abs(big.families["gaussian"].path_collision - small.families["gaussian"].path_collision) < 0.02
    assert small.samples == 3000


def test_result_file_errors(plans, tmp_path):
    with pytest.raises(ResultFileError, match="not found"):
        load_plan(tmp_path / "nope.json")
    write_result(plans["cc"], tmp_path, figure=False)
    f = tmp_path / "result.json"
    text = f.read_text()
    (tmp_path / "trunc.json").write_text(text[: len(text) // 2])
    with pytest.raises(ResultFileError, match="truncated"):
        load_plan(tmp_path / "trunc.json")
    doc = json.loads(text)
    doc["schema_version"] = 99
    (tmp_path / "new.json").write_text(json.dumps(doc))
    with pytest.raises(ResultFileError, match="newer"):
        load_plan(tmp_path / "new.json")
    doc = json.loads(text)
    doc["policy"]["k"][3][0] += 0.5
    (tmp_path / "edited.json").write_text(json.dumps(doc))
    with pytest.raises(ResultFileError, match="inconsistent"):
        load_plan(tmp_path / "edited.json")
    doc = json.loads(text)
    doc["goal_reached"] = False
    doc["path"] = None
    (tmp_path / "nopath.json").write_text(json.dumps(doc))
    with pytest.raises(ResultFileError, match="no path"):
        load_plan(tmp_path / "nopath.json")
    assert load_plan(tmp_path).steps > 0  # a directory holding result.json


def test_cli_validate(plans, tmp_path, capsys):
    write_result(plans["dr"], tmp_path / "run", figure=False)
    assert main(["validate", str(tmp_path / "run"), "--samples", "2000", "--noise",
                 "gaussian,sparse:0.1,worst-case", "--seed", "4", "--out", str(tmp_path / "v")]) == 0
    doc = json.loads((tmp_path / "v" / "validate.json").read_text())
    assert doc["samples"] == 2000 and doc["seed"] == 4
    steps = doc["steps"]
    for fam in ("gaussian", "sparse:0.1", "worst-case"):
        f = doc["families"][fam]
        for key in ("violation", "ci_low", "ci_high", "allocated"):
            assert np.array(f[key]).shape == (steps + 1, 1)
        assert "worst_ratio" in f and "path_collision" in f and "moment_error" in f
        lo, hi = f["worst_ratio_bonf_wilson95"]
        assert 0 <= lo <= f["worst_ratio"] <= hi
    assert (tmp_path / "v" / "validate.png").stat().st_size > 10000
    capsys.readouterr()
    for argv, msg in [(["validate", str(tmp_path / "run"), "--samples", "0"], "samples"),
                      (["validate", str(tmp_path / "run"), "--noise", "cauchy"], "unknown family"),
                      (["validate", str(tmp_path / "run"), "--noise", "student-t:1"], "nu > 2"),
                      (["validate", str(tmp_path / "missing")], "not found")]:
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0]


def test_compare_validate(tmp_path, capsys):
    assert main(["compare", "--modes", "det,cc", "--iterations", "600", "--quiet", "--validate",
                 "--samples", "500", "--noise", "gaussian,worst-case", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "worst_step_violation" in out
    doc = json.loads((tmp_path / "compare.json").read_text())
    assert doc["validation"] and {r["noise"] for r in doc["validation"]} == {"gaussian", "worst-case"}
