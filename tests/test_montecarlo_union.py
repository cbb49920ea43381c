"""Monte Carlo of union plans: the union attack, union violations, walls as risk.

* the union attack realises the SDP's worst-case law at the step of the largest union value with
  every noise moment exact (checked analytically, not by sampling), puts mass = the SDP value in the
  union — several obstacles at once — and is measured at that mass;
* DR union plans stay within α (and within their planned union value) under every family;
* the per-step total is the probability of the union of the events (independent recount);
* ``walls = "risk"``: leaving the room is inside the union; ``walls = "mean"``: it is not.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import ofdr
from ofdr.cli import main
from ofdr.errors import OptionError
from ofdr.montecarlo.attack import (
    UnionAttack,
    _light_remainder,
    in_union,
    union_obstacles,
    union_values,
)
from ofdr.montecarlo.noise import NoiseFamily, parse_families, parse_family
from ofdr.montecarlo.validate import ClosedLoop, NothingToAttack, WorstCase, validate, wilson_interval
from ofdr.options import PlannerOptions
from ofdr.planning.planner import Planner
from ofdr.problem.geometry import ConvexPolygon
from ofdr.problem.scenario import Obstacle
from ofdr.results.files import write_result
from ofdr.results.schema import load_plan
from ofdr.risk.union import polytope_bound, union_sdp

ALPHA = 0.05
ALL = "gaussian,uniform,laplace,student-t,sparse,worst-case,worst-case:obstacle"


@pytest.fixture(scope="module")
def union_plan(paper):
    """``dr`` (union) on the paper map: its most critical step sits between O2 and O4."""
    res = ofdr.plan(paper, iterations=1000, seed=0)
    assert res.goal_reached
    return load_plan(res)


@pytest.fixture(scope="module")
def per_obstacle_plan(paper):
    res = ofdr.plan(paper, iterations=1500, seed=0, risk_allocation="per-obstacle")
    assert res.goal_reached
    return load_plan(res)


@pytest.fixture(scope="module")
def walls_plan(one_obstacle):
    """Walls as risk (the robot that waited at the start can leave it, see test_union_planner)."""
    res = ofdr.plan(one_obstacle.replace(root="stationary"), walls="risk", iterations=600, seed=1)
    assert res.goal_reached
    return load_plan(res)


@pytest.fixture(scope="module")
def union_report(union_plan):
    return validate(union_plan, parse_families(ALL), samples=20000, seed=0, quiet=True)


def _recount(loop: ClosedLoop, eta: np.ndarray, walls: bool):
    """Independent count: each step's state is ``m_t + S_t η`` (the closed-loop sensitivity); a state
    is in the union when it satisfies every row of some obstacle (or is outside the room)."""
    plan = loop.plan
    obstacles, _ = union_obstacles(plan, walls=False)
    ws_n, ws_o = plan.workspace_normals, plan.workspace_offsets
    union = np.zeros(plan.steps + 1, dtype=np.int64)
    per = np.zeros((plan.steps + 1, len(obstacles)), dtype=np.int64)
    exits = np.zeros(plan.steps + 1, dtype=np.int64)
    for t in range(plan.steps + 1):
        Z = plan.mean[t][:, None] + loop._sensitivity(t)[: loop.nz] @ eta  # (nz, R)
        ins = np.array([np.all(R @ Z <= b[:, None], axis=0) for R, b in obstacles]).reshape(-1, Z.shape[1])
        out = np.any(ws_n @ Z[list(plan.position_index)] > ws_o[:, None], axis=0)
        per[t] = ins.sum(axis=1)
        exits[t] = out.sum()
        union[t] = np.count_nonzero(ins.any(axis=0) | (out if walls else False))
    return union, per, exits


# --- the family and its parsing ---------------------------------------------------------------

def test_worst_case_targets_parse_and_are_checked():
    assert parse_family("worst-case:union") == NoiseFamily("worst-case", attack="union")
    assert parse_family("worst-case:obstacle").label == "worst-case:obstacle"
    assert parse_family("worst-case").attack is None
    labels = [f.label for f in parse_families("worst-case,worst-case:union")]
    assert labels == ["worst-case", "worst-case:union"]
    for bad, msg in [("worst-case:3", "union or obstacle"), ("worst-case:walls", "union or obstacle")]:
        with pytest.raises(OptionError, match=msg):
            parse_family(bad)
    with pytest.raises(OptionError, match="no target"):
        NoiseFamily("gaussian", attack="union")
    with pytest.raises(OptionError, match="attacks one of"):
        NoiseFamily("worst-case", attack="corner")


def test_worst_case_is_the_union_attack_on_union_plans_only(union_plan, per_obstacle_plan):
    fams = parse_families("worst-case,worst-case:union,worst-case:obstacle")
    rep = validate(union_plan, fams, samples=300, seed=0, quiet=True)
    kinds = {k: type(fr.worst_case) for k, fr in rep.families.items()}
    assert kinds == {"worst-case": UnionAttack, "worst-case:union": UnionAttack,
                     "worst-case:obstacle": WorstCase}
    rep = validate(per_obstacle_plan, fams, samples=300, seed=0, quiet=True)
    kinds = {k: type(fr.worst_case) for k, fr in rep.families.items()}
    assert kinds == {"worst-case": WorstCase, "worst-case:union": UnionAttack,
                     "worst-case:obstacle": WorstCase}


def test_the_planners_union_is_the_attacks_union(union_plan, walls_plan, one_obstacle):
    """Same obstacles in Z as the planner's exact SDP (padding dropped; walls as half-planes)."""
    cases = [(union_plan, Planner(ofdr.scenarios.paper(), PlannerOptions()).checker),
             (walls_plan, Planner(one_obstacle.replace(root="stationary"),
                                  PlannerOptions(walls="risk")).checker)]
    for plan, checker in cases:
        mine, names = union_obstacles(plan)
        theirs = checker._union_sdp_obstacles
        assert names == checker.union_names and len(mine) == len(theirs)
        for (R1, b1), (R2, b2) in zip(mine, theirs, strict=True):
            np.testing.assert_array_equal(R1, R2)
            np.testing.assert_array_equal(b1, b2)
    assert len(union_obstacles(walls_plan)[0]) == 1 + 4
    assert len(union_obstacles(walls_plan, walls=False)[0]) == 1


# --- the law: exact moments, the SDP's mass ---------------------------------------------------

def test_union_attack_law_has_exactly_the_planned_moments(union_plan):
    loop = ClosedLoop(union_plan)
    a = loop.union_attack()
    w, Y, Q = a.weights, a.Y, a.Q
    assert np.all(w >= 0) and abs(w.sum() - 1) < 1e-12
    np.testing.assert_allclose(Q.T @ Q, np.eye(Q.shape[1]), atol=1e-10)
    # η = Q y + (I − QQᵀ) ζ: mean Q E y, covariance Q Cov(y) Qᵀ + I − QQᵀ — exactly 0 and I.
    m = w @ Y
    Cy = (Y - m).T @ ((Y - m) * w[:, None])
    assert np.abs(m).max() < 1e-12
    np.testing.assert_allclose(Cy, np.eye(Q.shape[1]), atol=1e-10)
    # The state at the attacked step is exactly the law's atoms (the complement is invisible to it).
    S = loop._sensitivity(a.step)[: loop.nz]
    np.testing.assert_allclose(union_plan.mean[a.step] + (S @ Q @ Y.T).T, a.atoms, atol=1e-12)
    assert np.abs(S - S @ Q @ Q.T).max() < 1e-12 * np.abs(S).max()
    # ... whose mean and covariance are the planned ones; and every other step's are untouched
    # because Cov η = I (the planned covariances are S_s S_sᵀ, tested in test_montecarlo_closed_loop).
    xm = w @ a.atoms
    np.testing.assert_allclose(xm, union_plan.mean[a.step], atol=1e-12)
    C = (a.atoms - xm).T @ ((a.atoms - xm) * w[:, None])
    np.testing.assert_allclose(C, union_plan.cov[a.step], rtol=1e-8, atol=1e-14)


def test_union_attack_puts_the_sdp_value_inside_several_obstacles_at_once(union_plan):
    a = ClosedLoop(union_plan).union_attack()
    obstacles, names = union_obstacles(union_plan)
    exact = np.array([union_sdp(union_plan.mean[t], union_plan.cov[t], obstacles).value
                      for t in range(union_plan.steps + 1)])
    np.testing.assert_allclose(a.union, exact, atol=1e-9)
    assert a.step == int(np.argmax(exact)) and a.value == pytest.approx(exact.max(), abs=1e-12)
    # The law's mass in the union is the SDP value (to the primal LP's accuracy), recounted here.
    mass = a.weights[in_union(a.atoms, obstacles)].sum()
    assert mass == pytest.approx(a.mass, abs=1e-15)
    assert abs(a.mass - a.value) < 1e-4 and a.mass <= a.value + 1e-7
    singles = [polytope_bound(union_plan.mean[a.step], union_plan.cov[a.step], R, b) for R, b in obstacles]
    assert a.mass > max(singles) + 1e-3, "the union attack beats every single-obstacle attack here"
    hit = {n for n, v in zip(names, a.mass_by_member, strict=True) if v > 1e-4}
    assert len(hit) >= 2, hit
    # The planner's per-step value is the union as decided: an upper bound, exact where the SDP ran.
    assert np.all(exact <= union_plan.risk + 1e-7)
    sdp = np.array([m in ("sdp", "slab") for m in union_plan.risk_method])
    np.testing.assert_allclose(exact[sdp], union_plan.risk[sdp], atol=1e-6)
    assert a.planned == pytest.approx(union_plan.risk[a.step])


def test_light_remainder_keeps_the_moments_and_the_inside_mass():
    rng = np.random.default_rng(3)
    # A law with exact (0, I) moments and a far, light atom (what the LP's vertices often carry).
    Y = np.vstack([rng.standard_normal((30, 3)), [[400.0, 0.0, 0.0]]])
    w = np.concatenate([np.full(30, (1 - 1e-6) / 30), [1e-6]])
    m = w @ Y
    C = (Y - m).T @ ((Y - m) * w[:, None])
    Y = np.linalg.solve(np.linalg.cholesky(C), (Y - m).T).T
    def inside(Z):  # a box "obstacle" that the far atom misses
        return (Z[:, 1] > 1.2) & (Z[:, 1] < 4) & (np.abs(Z[:, 0]) < 4) & (np.abs(Z[:, 2]) < 4)

    assert 0 < w[inside(Y)].sum() < 0.5 and not inside(Y[-1:]).any()
    Y2, w2 = _light_remainder(Y, w, inside)
    assert w2[inside(Y2)].sum() == pytest.approx(w[inside(Y)].sum(), abs=1e-15)
    np.testing.assert_allclose(w2 @ Y2, 0.0, atol=1e-12)
    np.testing.assert_allclose(Y2.T @ (Y2 * w2[:, None]), np.eye(3), atol=1e-10)
    assert np.abs(Y2).max() < 0.1 * np.abs(Y).max(), "the far atom is gone"
    # If the light remainder would enter the obstacle, the law is kept as it was.
    Y3, w3 = _light_remainder(Y, w, lambda Z: Z[:, 0] > 0.5)
    assert Y3 is Y and w3 is w


# --- measured: the attack reaches its mass, DR union stays within alpha -----------------------

def test_union_attack_is_measured_at_its_mass(union_report):
    fr = union_report.families["worst-case"]
    a = fr.worst_case
    assert isinstance(a, UnionAttack)
    n = fr.samples
    k = round(fr.step_total[a.step] * n)
    lo, hi = wilson_interval(np.array(k), n, z=4.0)
    assert lo <= a.mass <= hi, (fr.step_total[a.step], a.mass)
    d = fr.to_dict()["worst_case"]
    assert d["kind"] == "union" and d["mass"] == a.mass and d["measured"] == fr.step_total[a.step]
    assert d["measured_ci"] == [fr.step_total_ci[0][a.step], fr.step_total_ci[1][a.step]]
    assert d["union_exact_max"] == pytest.approx(a.value) and d["steps_union_over_alpha"] == []
    # Sampled moments stay close: the light remainder removed the LP's far, rare atoms.
    assert fr.mean_error.max() < 0.04 and fr.cov_error.max() < 0.08


def test_dr_union_plan_within_alpha_and_its_planned_union_under_every_family(union_report, union_plan):
    assert set(union_report.families) == {f.label for f in parse_families(ALL)}
    for name, fr in union_report.families.items():
        assert np.all(fr.step_total_ci[0] <= ALPHA), name
        assert np.all(fr.step_total_ci[0] <= union_plan.risk + 1e-12), name
        u = fr.to_dict()["union"]
        assert u["over_alpha"] == [] and u["over_planned"] == [], name
        assert u["planned"] == union_plan.risk.tolist() and u["walls"] == "mean"
        ratio = np.array([np.nan if r is None else r for r in u["ratio"]])
        np.testing.assert_allclose(ratio, fr.step_total / union_plan.risk, rtol=1e-12)
        assert fr.worst_ratio == pytest.approx(np.nanmax(ratio))
    # The union attack comes within sampling error of the planned value at its step.
    wc = union_report.families["worst-case"]
    assert wc.worst_ratio > 0.9


def test_the_attack_shows_where_per_obstacle_plans_stand(per_obstacle_plan):
    rep = validate(per_obstacle_plan, parse_families("worst-case,worst-case:union"), samples=20000,
                   seed=1, quiet=True)
    union, single = rep.families["worst-case:union"], rep.families["worst-case"]
    a = union.worst_case
    # Per obstacle, each step is within alpha; the sum is not bounded: the union attack reports the
    # exact union of every step and where it exceeds alpha, and attacks the largest.
    assert np.all(per_obstacle_plan.risk_per_obstacle <= ALPHA + 1e-9)
    assert per_obstacle_plan.risk_per_obstacle.sum(axis=1).max() > ALPHA
    d = union.to_dict()["worst_case"]
    assert d["steps_union_over_alpha"] == np.flatnonzero(a.union > ALPHA).tolist()
    assert a.mass > single.worst_case.mass
    assert union.step_total[a.step] > single.step_total[single.worst_case.step] - 0.003
    assert "union" not in union.to_dict(), "no planned union value to compare with"


# --- the union of the events, walls -----------------------------------------------------------

def test_step_total_is_the_union_of_the_events_not_their_sum(one_obstacle):
    """Two overlapping obstacles: a rollout in both counts once in the step total."""
    sc = one_obstacle.replace(obstacles=(
        Obstacle(ConvexPolygon.rect(-0.4, 0.6, 0.6, 0.25, "A"), "A"),
        Obstacle(ConvexPolygon.rect(-0.3, 0.65, 0.6, 0.25, "B"), "B")))
    res = ofdr.plan(sc, mode="det", iterations=600, seed=1)
    assert res.goal_reached
    plan = load_plan(res)
    loop = ClosedLoop(plan)
    rng = np.random.default_rng(0)
    for fam, wc in ((NoiseFamily("gaussian"), None), (NoiseFamily("worst-case"), loop.worst_case())):
        eta = loop.draw(fam, rng, 4000, wc)
        out = loop.simulate(eta)
        union, per, _ = _recount(loop, eta, walls=False)
        np.testing.assert_array_equal(out["inside_counts"], per)
        np.testing.assert_array_equal(out["any_counts"], union)
    eta = loop.draw(NoiseFamily("gaussian"), rng, 4000, None)
    out = loop.simulate(eta)
    union, per, _ = _recount(loop, eta, walls=False)
    np.testing.assert_array_equal(out["inside_counts"], per)
    np.testing.assert_array_equal(out["any_counts"], union)
    assert np.any(out["any_counts"] < out["inside_counts"].sum(axis=1)), "the obstacles must overlap"


def test_walls_as_risk_count_leaving_the_room(walls_plan):
    loop = ClosedLoop(walls_plan)
    assert loop.walls_risk
    a = loop.union_attack()
    names = [n for n, v in zip(a.names, a.mass_by_member, strict=True) if v > 0]
    assert any(n.startswith("wall") for n in names), names
    eta = loop.draw(NoiseFamily("worst-case"), np.random.default_rng(1), 6000, a)
    out = loop.simulate(eta)
    union, _, exits = _recount(loop, eta, walls=True)
    np.testing.assert_array_equal(out["any_counts"], union)
    np.testing.assert_array_equal(out["exit_counts"], exits)
    assert exits[a.step] > 0, "the attack pushes rollouts through the wall"
    rep = validate(walls_plan, parse_families("gaussian,sparse,worst-case"), samples=20000, seed=0,
                   quiet=True)
    walls, _ = union_obstacles(walls_plan, walls=True, obstacles=False)
    bound = union_values(walls_plan, walls)
    for name, fr in rep.families.items():
        assert fr.walls_counted
        assert np.all(fr.step_total >= fr.exit_step) and fr.path_collision >= fr.workspace_exit
        np.testing.assert_allclose(fr.exit_bound, bound)
        e = fr.to_dict()["exit"]
        assert e["counted_as_violation"] is True and e["allowed"] == walls_plan.risk.tolist()
        assert e["over_allowed"] == [] and e["over_bound"] == [], name
        assert np.all(fr.step_total_ci[0] <= ALPHA), name
    # What the plan allowed the walls: their exact worst case, within the step's union budget.
    assert np.all(bound <= walls_plan.risk + 1e-7) and bound.max() > 1e-3
    wc = rep.families["worst-case"]
    assert wc.exit_step[wc.worst_case.step] > 0


def test_walls_as_mean_leaving_the_room_is_no_violation(per_obstacle_plan):
    """The per-obstacle paper path runs along a wall: many rollouts leave the room, none counts."""
    rep = validate(per_obstacle_plan, parse_families("gaussian"), samples=4000, seed=0, quiet=True)
    fr = rep.families["gaussian"]
    assert not fr.walls_counted and fr.exit_bound is None
    assert fr.workspace_exit > 0.05 and fr.exit_step.max() > 0.01
    assert fr.path_collision < 0.01
    e = fr.to_dict()["exit"]
    assert e["counted_as_violation"] is False and e["allowed"] is None and e["bound"] is None


# --- reports, nothing to attack, CLI ------------------------------------------------------------

def test_union_report_is_strict_json(union_report):
    doc = json.loads(json.dumps(union_report.to_dict(), allow_nan=False))
    assert doc["risk_bound"] == "union" and doc["walls"] == "mean"
    f = doc["families"]["worst-case"]
    for key in ("union", "exit", "worst_case"):
        assert key in f
    assert f["worst_case"]["mass_by_member"] and f["worst_case"]["planned"] is not None


def test_nothing_to_attack_without_obstacles_unless_walls_are_risk(one_obstacle):
    free = one_obstacle.replace(name="free", obstacles=(), root="stationary")
    plan = load_plan(ofdr.plan(free, iterations=300, seed=0))
    with pytest.raises(NothingToAttack, match="no obstacles"):
        ClosedLoop(plan).union_attack()
    rep = validate(plan, parse_families("gaussian,worst-case"), samples=200, quiet=True)
    assert rep.skipped == {"worst-case": "the plan has no obstacles to attack"}
    res = ofdr.plan(free, walls="risk", iterations=300, seed=0)
    assert res.goal_reached
    a = ClosedLoop(load_plan(res)).union_attack()
    assert a.mass > 1e-3 and all(n.startswith("wall") for n in a.names)


def test_cli_reports_the_attack(tmp_path, capsys, paper):
    res = ofdr.plan(paper, iterations=1000, seed=0)
    write_result(res, tmp_path / "run", figure=False)
    assert main(["validate", str(tmp_path / "run"), "--samples", "2000", "--quiet", "--noise",
                 "gaussian,worst-case,worst-case:obstacle", "--out", str(tmp_path / "v"),
                 "--no-figure"]) == 0
    out = capsys.readouterr().out
    assert "attack_mass" in out and "union 0.04" in out and "obstacle 0.04" in out
    doc = json.loads((tmp_path / "v" / "validate.json").read_text())
    assert doc["families"]["worst-case"]["worst_case"]["kind"] == "union"
