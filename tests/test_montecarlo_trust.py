"""A Monte Carlo figure a program can trust: no NaN reported as safe, plans that plan wrote validate.

* non-finite noise parameters are refused (``student-t:inf`` included), whether parsed or built;
* NaN/inf in the noise, the simulated states, the plan or the figures is an error, never a row;
* a plan of 0 steps (start inside the goal) validates the root alone;
* an obstacle-free plan validates under the default families, ``worst-case`` skipped with a note.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

import ofdr
from ofdr.errors import OfdrError, OptionError, ResultFileError
from ofdr.montecarlo.noise import NoiseFamily, parse_families, parse_family
from ofdr.montecarlo.validate import (
    ClosedLoop,
    MonteCarloError,
    NothingToAttack,
    validate,
)
from ofdr.problem.geometry import ConvexPolygon
from ofdr.results.files import write_result
from ofdr.results.schema import load_plan

ALL = "gaussian,uniform,laplace,student-t,sparse,worst-case"
MODEL_FIELDS = set("ABGCHWV")


def replace(plan, **kw):
    """``dataclasses.replace`` that puts model matrices into ``plan.model`` when the plan has one."""
    model = getattr(plan, "model", None)
    if model is not None:
        mkw = {k: kw.pop(k) for k in list(kw) if k in MODEL_FIELDS}
        if mkw:
            kw["model"] = dataclasses.replace(model, **mkw)
    return dataclasses.replace(plan, **kw)


@pytest.fixture(scope="module")
def plan(one_obstacle):
    res = ofdr.plan(one_obstacle, mode="cc", iterations=600, seed=1)
    assert res.goal_reached
    return load_plan(res)


# --- non-finite parameters -------------------------------------------------------------------

@pytest.mark.parametrize("text", ["student-t:inf", "student-t:Infinity", "student-t:-inf", "student-t:nan",
                                  "sparse:nan", "sparse:inf"])
def test_non_finite_parameters_are_refused(text):
    with pytest.raises(OptionError, match="--noise: .*(finite|p in|nu > 2)") as exc:
        parse_family(text)
    assert "\n" not in str(exc.value)


def test_student_t_inf_points_at_gaussian():
    with pytest.raises(OptionError, match="finite.*gaussian"):
        parse_family("student-t:inf")


@pytest.mark.parametrize("name, param", [("student-t", float("inf")), ("student-t", float("nan")),
                                         ("student-t", 2.0), ("sparse", float("nan")), ("sparse", 0.0),
                                         ("gaussian", 3.0), ("cauchy", None), ("student-t", "5"),
                                         ("sparse", True)])
def test_families_built_directly_are_checked_too(name, param):
    with pytest.raises(OptionError):
        NoiseFamily(name, param)


def test_defaults_and_numpy_parameters():
    assert NoiseFamily("student-t").param == 5.0 and NoiseFamily("sparse").label == "sparse:0.05"
    assert NoiseFamily("student-t", np.float32(4.0)).param == 4.0
    assert NoiseFamily("sparse", np.float64(0.5)).label == "sparse:0.5"


def test_a_family_listed_twice_is_refused():
    with pytest.raises(OptionError, match="twice"):
        parse_families("gaussian,student-t:5,student-t")


# --- NaN in a run is an error ------------------------------------------------------------------

@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_noise_is_an_error_not_a_safe_row(plan, monkeypatch, bad):
    real = NoiseFamily.standard

    def poisoned(self, rng, shape):
        x = real(self, rng, shape)
        x[..., 3] = bad  # one rollout
        return x

    monkeypatch.setattr(NoiseFamily, "standard", poisoned)
    with pytest.raises(MonteCarloError, match="gaussian.*(NaN|infinite)"):
        validate(plan, [NoiseFamily("gaussian")], samples=500, seed=0)


def test_nan_states_are_detected_even_where_the_noise_is_finite(plan, monkeypatch):
    """Where NaN arises inside the loop (here: a state), counts alone would read 'never inside'."""
    real = ClosedLoop.simulate

    def overflowing(self, eta, keep=0, estimate=False):
        out = real(self, eta, keep, estimate)
        out["dev_outer"][-1, 0, 0] = np.nan
        return out

    monkeypatch.setattr(ClosedLoop, "simulate", overflowing)
    with pytest.raises(MonteCarloError, match="state became NaN"):
        validate(plan, [NoiseFamily("uniform")], samples=300)


def test_an_overflowing_closed_loop_is_an_error(plan):
    # A feedback gain 1e80 times too large: the states overflow to inf, then NaN.
    bad = replace(plan, K=plan.K * 1e80)
    with pytest.raises(MonteCarloError, match="NaN or infinite"):
        validate(bad, [NoiseFamily("gaussian")], samples=300)


@pytest.mark.parametrize("key", ["K", "L", "mean", "root_cov", "A"])
def test_a_plan_holding_nan_is_refused_by_name(plan, key):
    arr = np.array(getattr(plan, key), dtype=float)
    arr.reshape(-1)[0] = np.nan
    bad = replace(plan, **{key: arr})
    with pytest.raises(ResultFileError, match=f"{key} contains NaN"):
        validate(bad, [NoiseFamily("gaussian")], samples=100)


def test_report_figures_are_checked(plan):
    rep = validate(plan, [NoiseFamily("gaussian")], samples=300)
    fr = rep.families["gaussian"]
    fr.check_finite()
    fr.violation = fr.violation.copy()
    fr.violation[0, 0] = np.nan
    with pytest.raises(MonteCarloError, match="violation"):
        fr.check_finite()


def test_report_is_strict_json(plan):
    rep = validate(plan, parse_families(ALL), samples=400, seed=1)
    text = json.dumps(rep.to_dict(), allow_nan=False)  # raises on NaN / Infinity
    doc = json.loads(text)
    assert doc["interrupted"] is False and doc["skipped"] == {}
    assert doc["samples_run"] == {k: 400 for k in doc["families"]}
    assert len(doc["plan"]["sha256"]) == 64


# --- plans that plan wrote ---------------------------------------------------------------------

@pytest.fixture(scope="module")
def zero_step(one_obstacle, tmp_path_factory):
    """Start inside the goal: a 1-node path with an empty policy."""
    x0 = np.array(one_obstacle.start_mean, dtype=float)
    x0[list(one_obstacle.robot.position_index)] = [0.0, 1.45]
    res = ofdr.plan(one_obstacle.replace(name="in-goal", start_mean=x0), iterations=50, seed=0)
    assert res.goal_reached and res.path.mean.shape[0] == 1
    d = tmp_path_factory.mktemp("zero")
    write_result(res, d, figure=False)
    return res, d


def test_a_zero_step_plan_validates_its_root(zero_step):
    res, d = zero_step
    for source in (res, d, d / "result.json"):
        plan = load_plan(source)
        assert plan.steps == 0 and plan.K.shape[0] == 0
    rep = validate(plan, parse_families(ALL), samples=2000, seed=0)
    assert rep.plan.steps == 0
    for name, fr in rep.families.items():
        assert fr.violation.shape == (1, 1) and fr.samples == 2000, name
        assert fr.rollouts_xy.shape[1] == 1
    # The root is far from the obstacle (d ≈ 19): smooth noise never gets there, the worst case
    # puts exactly the plan's bound inside, at the root.
    assert all(fr.step_total[0] == 0 for k, fr in rep.families.items() if k != "worst-case")
    wc = rep.families["worst-case"]
    assert wc.worst_case.step == 0
    np.testing.assert_allclose(wc.worst_case.mass, plan.risk_per_obstacle[0, 0], rtol=1e-6)
    assert wc.ci_low[0, 0] <= plan.risk_per_obstacle[0, 0] <= wc.ci_high[0, 0]
    json.dumps(rep.to_dict(), allow_nan=False)


def without_obstacles(plan):
    """The same plan on a map without obstacles (validate alone, independent of the planner)."""
    m = plan.model
    keep = np.zeros(m.n_obstacles, bool)
    model = dataclasses.replace(
        m, rel=m.rel[keep], face_normals=m.face_normals[keep], face_offsets=m.face_offsets[keep],
        face_rows=m.face_rows[keep], vertices=m.vertices[keep], n_faces=m.n_faces[keep],
        obstacle_names=(), obstacle_z_index=(),
    )
    return dataclasses.replace(plan, model=model, risk_per_obstacle=plan.risk_per_obstacle[:, keep])


@pytest.fixture(scope="module")
def obstacle_free(plan):
    free = without_obstacles(plan)
    assert free.n_obstacles == 0 and free.allocated().shape == (plan.steps + 1, 0)
    return free


def test_obstacle_free_plan_passes_the_default_families_worst_case_skipped(obstacle_free):
    rep = validate(obstacle_free, parse_families(ALL), samples=1000, seed=0)
    assert "worst-case" not in rep.families and len(rep.families) == 5
    assert rep.skipped == {"worst-case": "the plan has no obstacles to attack"}
    assert rep.notes == ["worst-case skipped: the plan has no obstacles to attack"]
    doc = json.loads(json.dumps(rep.to_dict(), allow_nan=False))
    assert doc["skipped"] == {"worst-case": "the plan has no obstacles to attack"}
    for fr in rep.families.values():
        assert fr.violation.shape == (obstacle_free.steps + 1, 0)
        assert fr.path_collision == 0 and fr.worst_ratio == 0


def test_worst_case_alone_on_an_obstacle_free_plan_is_a_clear_error(obstacle_free):
    with pytest.raises(NothingToAttack, match="no obstacles to attack") as exc:
        validate(obstacle_free, [NoiseFamily("worst-case")], samples=100)
    assert isinstance(exc.value, OfdrError)


def test_worst_case_without_position_uncertainty_is_skipped(plan):
    """Nothing uncertain to push: zero noise everywhere (root, process, sensors)."""
    z = replace(plan, root_cov=0 * plan.root_cov, cov=0 * plan.cov, W=0 * plan.W)
    rep = validate(z, parse_families("gaussian,worst-case"), samples=200)
    assert rep.skipped == {"worst-case": "no step of the plan has position uncertainty"}
    assert rep.families["gaussian"].step_total.max() == 0


def test_attack_polygons_are_the_scenario_polygons(plan):
    """The attack's polygons are the model's: the scenario's obstacle, in the frame of its faces."""
    loop = ClosedLoop(plan)
    assert loop.model is plan.model
    rect = ConvexPolygon.rect(-0.4, 0.6, 0.6, 0.25)
    v = loop.model.vertices[0, : loop.model.n_faces[0]]
    assert sorted(map(tuple, np.round(v, 12))) == sorted(map(tuple, np.round(rect.vertices, 12)))
