"""A scenario's joint prior (``[prior] cov``): robot and estimated obstacles with their
cross-covariances, so a belief after relative measurements — a replan's root — is a scenario."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import ofdr
from ofdr.belief.linear import LinearPropagator
from ofdr.errors import ScenarioError
from ofdr.problem.files import dump_scenario_toml, load_scenario_file, scenario_from_dict
from ofdr.problem.model import StateModel


def _correlated(sc: ofdr.Scenario) -> tuple[ofdr.Scenario, np.ndarray]:
    """``sc`` whose prior is its block prior conditioned on one relative measurement of every
    estimated obstacle (computed here by the textbook update, not by ofdr's filter)."""
    model = StateModel.from_scenario(sc)
    P0 = model.prior_cov
    rows = model.C[sc.robot.C.shape[0]:]  # the obstacles' relative sensors: c - p + v
    R = model.V[sc.robot.C.shape[0]:, sc.robot.C.shape[0]:]
    Kg = P0 @ rows.T @ np.linalg.inv(rows @ P0 @ rows.T + R)
    P = P0 - Kg @ rows @ P0
    P = 0.5 * (P + P.T)
    n, obs, i = sc.robot.n, [], sc.robot.n
    for ob in sc.obstacles:
        if ob.state_dim:
            obs.append(dataclasses.replace(ob, cov=P[i:i + ob.state_dim, i:i + ob.state_dim].copy()))
            i += ob.state_dim
        else:
            obs.append(ob)
    joint = sc.replace(start_cov=P[:n, :n].copy(), obstacles=tuple(obs), prior_cov=P, root="prior")
    return joint, P


@pytest.fixture(scope="module")
def joint():
    return _correlated(ofdr.scenarios.get("paper-uncertain"))


def test_the_joint_prior_is_the_models_and_the_prior_roots(joint):
    sc, P = joint
    assert np.abs(P[:4, 4:]).max() > 1e-4  # robot-obstacle cross-covariances, the point of it
    model = StateModel.from_scenario(sc)
    np.testing.assert_array_equal(model.prior_cov, sc.prior_cov)
    prop = LinearPropagator(sc)
    np.testing.assert_allclose(prop.root_cov, P, rtol=0, atol=1e-15)
    assert not prop.root_gain.any()


def test_a_measured_root_conditions_the_joint_prior(joint):
    sc, P = joint
    measured = sc.replace(root="measured")
    model = StateModel.from_scenario(measured)
    C, HVH = model.C, model.H @ model.V @ model.H.T
    gain = P @ C.T @ np.linalg.inv(C @ P @ C.T + HVH)
    expect = P - gain @ C @ P
    prop = LinearPropagator(measured)
    np.testing.assert_allclose(prop.root_cov, expect, rtol=0, atol=1e-12)
    np.testing.assert_allclose(prop.root_gain, gain, rtol=0, atol=1e-10)
    # ... which differs from conditioning the block-diagonal prior: the correlation is used.
    blocks = measured.replace(prior_cov=None)
    assert np.abs(LinearPropagator(blocks).root_cov - expect).max() > 1e-6


def test_the_joint_prior_round_trips_through_dict_and_toml(joint, tmp_path):
    sc, P = joint
    back = scenario_from_dict(sc.to_dict())
    np.testing.assert_array_equal(back.prior_cov, sc.prior_cov)
    f = tmp_path / "joint.toml"
    f.write_text(dump_scenario_toml(sc))
    assert "[prior]" in f.read_text()
    np.testing.assert_array_equal(load_scenario_file(f).prior_cov, sc.prior_cov)
    assert "prior" not in ofdr.scenarios.get("paper-uncertain").to_dict()  # no table without one


def test_a_plan_with_a_joint_prior_writes_and_reads_it(joint, tmp_path):
    from ofdr.results.schema import load_plan

    sc, P = joint
    res = ofdr.plan(sc, mode="det", iterations=60, seed=0, kernel="numpy")
    doc = res.to_dict()
    assert doc["scenario"]["prior"]["cov"] == sc.prior_cov.tolist()
    np.testing.assert_allclose(np.array(doc["model"]["prior_cov"]), P, rtol=0, atol=1e-15)
    if res.path is not None:
        np.testing.assert_allclose(load_plan(res).root_cov, P, rtol=0, atol=1e-15)


@pytest.mark.parametrize(("edit", "message"), [
    (lambda P: P[:3, :3],
     r"prior\.cov: expected shape 14 x 14 \(Z = .*4 robot states \+ 10 obstacle states\)"),
    (lambda P: P + np.triu(np.full_like(P, 1e-3), 1), r"prior\.cov: covariance must be symmetric"),
    (lambda P: P - 2 * np.eye(len(P)) * np.abs(P).max(), r"prior\.cov: covariance must be positive"),
    (lambda P: _bump(P, 0, 0), r"prior\.cov: its block \[0:4, 0:4\] differs from start\.cov"),
    (lambda P: _bump(P, 6, 6), r"prior\.cov: its block \[6:8, 6:8\] differs from obstacles\[1\]\.cov"),
])
def test_a_bad_joint_prior_names_the_field_and_the_fix(joint, edit, message):
    sc, P = joint
    with pytest.raises(ScenarioError, match=message):
        sc.replace(prior_cov=edit(P.copy()))


def _bump(P: np.ndarray, i: int, j: int) -> np.ndarray:
    P[i, j] += 1e-3
    return P


def test_changing_a_block_alone_is_refused_and_says_why(joint):
    sc, _ = joint
    with pytest.raises(ScenarioError, match="differs from start.cov"):
        sc.replace(start_cov=2 * sc.start_cov)
