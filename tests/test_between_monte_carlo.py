"""``ofdr validate --between S``: the Monte Carlo between samples (issue 20, item 5).

The motion between samples: a linear robot's principal fractional power of ``[[A, B], [0, I]]``
(the double integrator's held-acceleration kinematics, checked in closed form), a nonlinear
robot's Euler step's segment; the counts at the sub-steps against a direct re-computation from
the rollouts; the plans' between-step rule checked on ``paper``; bad input refused in one line.
"""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

import ofdr
from ofdr.cli import main
from ofdr.errors import OptionError
from ofdr.montecarlo.noise import parse_families
from ofdr.montecarlo.validate import ClosedLoop, validate
from ofdr.results.files import write_result
from ofdr.results.schema import load_plan
from ofdr.risk._jit import HAVE_NUMBA


@pytest.fixture(scope="module")
def paper_dr():
    res = ofdr.plan("paper", iterations=1500, seed=0)
    assert res.goal_reached
    return res


def test_double_integrator_between_samples_is_the_held_acceleration_kinematics(paper_dr):
    plan = load_plan(paper_dr)
    dt = plan.dt
    maps = ClosedLoop(plan).substep_maps(4)
    assert len(maps) == 3
    for k, (A_t, B_t) in enumerate(maps, start=1):
        h = k / 4 * dt
        A_ref, B_ref = np.eye(4), np.zeros((4, 2))
        A_ref[0, 2] = A_ref[1, 3] = h
        B_ref[0, 0] = B_ref[1, 1] = h * h / 2
        B_ref[2, 0] = B_ref[3, 1] = h
        np.testing.assert_allclose(A_t[:4, :4], A_ref, atol=1e-12)
        np.testing.assert_allclose(B_t[:4], B_ref, atol=1e-12)
    # A half step twice is the whole step (the semigroup the reading must be).
    (A_h, B_h), = ClosedLoop(plan).substep_maps(2)
    g = plan.model
    np.testing.assert_allclose(A_h @ A_h, g.A, atol=1e-12)
    np.testing.assert_allclose(A_h @ B_h + B_h, g.B, atol=1e-12)


def _inside_union(loop: ClosedLoop, z: np.ndarray) -> np.ndarray:
    """Brute force: inside any obstacle's half-spaces (every face), or outside the room."""
    g, p = loop.model, loop.plan
    pos = z[list(p.position_index)]
    out = np.zeros(z.shape[1], bool)
    for i in range(g.face_offsets.shape[0]):
        vals = np.einsum("fz,zr->fr", g.face_rows[i], z) - g.face_offsets[i][:, None]
        out |= np.all(vals <= 0.0, axis=0)
    if loop.walls_risk:
        out |= (p.workspace_normals @ pos > p.workspace_offsets[:, None]).any(axis=0)
    return out


def test_between_counts_equal_a_direct_recomputation(paper_dr):
    """The counts at the sub-steps = the union test on ``A_τ z_t + B_τ u_t`` recomputed here from
    the flight pieces' states and inputs."""
    plan = load_plan(paper_dr)
    loop = ClosedLoop(plan)
    eta = loop.draw(parse_families("laplace")[0], np.random.default_rng(1), 3000, None)
    out = loop.simulate(eta, between=3)
    counts = out["between_counts"]
    assert counts.shape == (plan.steps, 2)
    maps = loop.substep_maps(3)
    init, ws, vs = loop.slices()
    flight = loop.flight()
    z = plan.root_mean[:, None] + loop.F0 @ eta[init]
    zh = np.repeat(plan.root_mean[:, None], 3000, axis=1)
    for t in range(plan.steps):
        z_next, zh, u = flight.step(z, zh, t, eta[ws[t]], eta[vs[t]])
        for k, (A_k, B_k) in enumerate(maps):
            assert counts[t, k] == np.count_nonzero(_inside_union(loop, A_k @ z + B_k @ u))
        z = z_next
    assert counts.sum() > 0  # the check sees something on this path (it passes corners)


def test_nonlinear_sub_steps_lie_on_the_euler_segment():
    """For a unicycle the sub-step states are ``z_t + τ (F(z_t, u_t) − z_t)``: recompute them from
    the flight pieces and compare the counts."""
    res = ofdr.plan("unicycle", iterations=300, seed=1)
    plan = load_plan(res)
    loop = ClosedLoop(plan)
    taus = loop.substep_maps(4)
    np.testing.assert_allclose(taus, [0.25, 0.5, 0.75])
    eta = loop.draw(parse_families("gaussian")[0], np.random.default_rng(2), 500, None)
    loop.use_compiled_flight = False
    out = loop.simulate(eta, between=4)
    d = loop.dynamics
    init, ws, vs = loop.slices()
    flight = loop.flight()
    z = plan.root_mean[:, None] + loop.F0 @ eta[init]
    zh = np.repeat(plan.root_mean[:, None], 500, axis=1)
    for t in range(plan.steps):
        u = flight.policy(zh, t)
        end = d.true_step(z, u, np.zeros_like(eta[ws[t]]))  # F(z_t, u_t), noise-free
        z_next, zh, _ = flight.step(z, zh, t, eta[ws[t]], eta[vs[t]])
        for k, tau in enumerate(taus):
            # F(z, u) here, (F(z, u) + Gw) − Gw there: equal up to rounding, which can move a
            # rollout exactly on a face.
            assert abs(out["between_counts"][t, k] - np.count_nonzero(
                _inside_union(loop, z + tau * (end - z)))) <= 1
        z = z_next
    if HAVE_NUMBA:  # the compiled rollouts give the same counts
        loop.use_compiled_flight = True
        np.testing.assert_array_equal(loop.simulate(eta, between=4)["between_counts"], out["between_counts"])


def test_the_plans_between_step_rule_holds_between_samples(paper_dr):
    """``paper``'s union plan checks 3 interpolated beliefs a segment: between samples, under
    every family with the planned moments, the share inside stays within α (95 % Wilson)."""
    rep = validate(load_plan(paper_dr), parse_families("gaussian,laplace,worst-case"), samples=20000,
                   seed=0, between=4)
    for name, fr in rep.families.items():
        worst = fr.between_worst()
        assert worst is not None
        p, lo, hi, step, tau = worst
        assert lo <= 0.05, (name, worst)
        assert 0 <= step < load_plan(paper_dr).steps and tau in (0.25, 0.5, 0.75)
        assert fr.to_dict()["between"]["substeps"] == 4


def test_between_flag_and_its_errors(paper_dr, tmp_path, capsys):
    write_result(paper_dr, tmp_path / "run", figure=False)
    assert main(["validate", str(tmp_path / "run"), "--samples", "500", "--noise", "gaussian",
                 "--between", "3", "--out", str(tmp_path / "v"), "--no-figure"]) == 0
    out = capsys.readouterr().out
    assert "between_steps" in out and "between_exceeds" in out
    doc = json.loads((tmp_path / "v" / "validate.json").read_text())
    b = doc["families"]["gaussian"]["between"]
    assert b["substeps"] == 3 and np.array(b["share"]).shape == (doc["steps"], 2)
    for bad in ("1", "65", "-2", "2.5", "x"):
        assert main(["validate", str(tmp_path / "run"), "--samples", "100", "--between", bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "between" in err[0], (bad, err)
    with pytest.raises(OptionError, match="--between"):
        validate(load_plan(paper_dr), parse_families("gaussian"), samples=10, between=True)


def test_a_model_without_a_continuous_reading_is_refused(paper_dr):
    """``A = −I`` (a flip every step) has no real fractional power: refused naming the flag."""
    plan = load_plan(paper_dr)
    loop = ClosedLoop(plan)
    loop.model = copy.copy(loop.model)
    object.__setattr__(loop.model, "A", -np.eye(plan.model.A.shape[0]))
    with pytest.raises(OptionError, match="--between: .*negative real axis"):
        loop.substep_maps(2)
