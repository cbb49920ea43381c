"""The union attack searched on the nonlinear closed loop (issue 20, item 3).

For a nonlinear robot the SDP's worst-case law, realised through the linearised sensitivity, lands
its atoms on obstacle boundaries only to first order: most of its mass misses. The search
(:func:`ofdr.montecarlo.attack.tune_for_truth`) moves the atoms in, corrects their noise and keeps
every planned moment exact. Checked here: the moments (exactly, and the largest weight that keeps
them), the search's stratified estimate against plain sampling through the full flight, the flight
to one step against the full flight, reproducibility, and linear robots untouched.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import ofdr
from ofdr.cli import main
from ofdr.montecarlo import attack as atk
from ofdr.montecarlo.noise import parse_families
from ofdr.montecarlo.validate import ClosedLoop
from ofdr.results.files import write_result
from ofdr.results.schema import load_plan
from ofdr.risk._jit import HAVE_NUMBA

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="nonlinear plans take minutes without numba")


@pytest.fixture(scope="module")
def uni():
    res = ofdr.plan("unicycle", iterations=300, seed=1)
    assert res.goal_reached
    return res


@pytest.fixture(scope="module")
def searched(uni):
    loop = ClosedLoop(load_plan(uni))
    return loop, atk.build_union_attack(loop), loop.union_attack(0, per_atom=60)


def _moments(Y: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    m = w @ Y
    return m, (Y - m).T @ ((Y - m) * w[:, None])


def test_complete_law_keeps_the_moments_with_the_largest_inside_weight():
    rng = np.random.default_rng(0)
    for r in (2, 3, 4):
        for _ in range(20):
            Yi = rng.normal(size=(rng.integers(1, 6), r)) * rng.uniform(0.5, 6.0)
            wi = rng.dirichlet(np.ones(len(Yi))) * rng.uniform(0.005, 0.2)
            Y, w, gamma = atk.complete_law(Yi, wi)
            m, C = _moments(Y, w)
            np.testing.assert_allclose(m, 0.0, atol=1e-12)
            np.testing.assert_allclose(C, np.eye(r), atol=1e-10)
            assert np.all(w >= 0) and abs(w.sum() - 1.0) < 1e-12
            assert 0 < gamma <= 1 and np.allclose(w[: len(wi)], gamma * wi)
            # The inside atoms stay where they were (the re-whitening moves them by rounding only).
            np.testing.assert_allclose(Y[: len(wi)], Yi, atol=1e-6 * (1 + np.abs(Yi).max()))
            # No larger weight is possible: the remainder's moment matrix I - γ' M₁ turns indefinite.
            lift = np.hstack([np.ones((len(wi), 1)), Yi])
            M1 = lift.T @ (lift * wi[:, None])
            if gamma < 1:
                assert np.linalg.eigvalsh(np.eye(r + 1) - gamma * 1.001 * M1)[0] < 0
            assert np.linalg.eigvalsh(np.eye(r + 1) - gamma * M1)[0] > -1e-9


def test_the_searched_law_keeps_every_planned_moment(searched):
    loop, _, a = searched
    assert a.search is not None
    m, C = _moments(a.Y, a.weights)
    np.testing.assert_allclose(m, 0.0, atol=1e-12)
    np.testing.assert_allclose(C, np.eye(a.Y.shape[1]), atol=1e-10)
    # Drawn as validate draws it: the attacked directions carry an atom of the law each (so their
    # moments are the law's, exactly), the rest is the Gaussian ζ; the sample mean is 0 within 5σ.
    R = 20000
    eta = loop.draw(parse_families("worst-case")[0], np.random.default_rng(3), R, a)
    proj = (a.Q.T @ eta).T
    gap = np.abs(proj[:, None, :] - a.Y[None]).max(axis=2).min(axis=1)
    assert gap.max() < 1e-9
    assert np.abs(eta.mean(axis=1)).max() < 5 / np.sqrt(R)


def test_the_search_pushes_the_truth_towards_the_bound(searched):
    _, base, a = searched
    s = a.search
    assert s is not None and s.candidates == 1 + len(atk.SEARCH_DEPTHS) * (atk.SEARCH_CORRECTIONS + 1)
    assert a.mass == s.tuned >= s.linearised  # the linearised law is one of the candidates
    # On the unicycle the linearised law lands a few per cent of its mass; the search most of it.
    assert s.linearised < 0.3 * a.value < s.tuned
    assert base.search is None and a.step == base.step and a.value == base.value
    assert a.mass_by_member.sum() >= a.mass - 1e-12


def test_the_search_corrects_and_moves_in(searched, uni):
    """The chosen law is a corrected one at a positive depth, and each ingredient pays: without
    Newton corrections, or at depth 0 only, the search finds less (a flipped Newton sign or a
    missing step leaves the corrected candidates no better than the uncorrected ones)."""
    loop, base, a = searched
    assert a.search.corrections > 0 and a.search.depth > 0
    flat = atk.tune_for_truth(base, loop, 0, per_atom=60, corrections=0)
    shallow = atk.tune_for_truth(base, loop, 0, per_atom=60, depths=(0.0,))
    assert flat.search.candidates == 1 + len(atk.SEARCH_DEPTHS)
    assert flat.mass < a.mass and shallow.mass < a.mass


def test_inward_points_into_the_obstacle():
    box = [(np.array([[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]]), np.array([1.0, 1, 2, 0]))]
    d = atk._inward(np.array([1.0, 2.0, 0.3]), box)  # the corner (1, 2): along the bisector
    np.testing.assert_allclose(d, [-np.sqrt(0.5), -np.sqrt(0.5), 0.0], atol=1e-12)
    d = atk._inward(np.array([0.2, 0.0, 0.0]), box)  # on the face y = 0: its inward normal
    np.testing.assert_allclose(d, [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_array_equal(atk._inward(np.array([5.0, 5.0, 0.0]), box), 0.0)


def test_the_search_estimate_is_what_plain_sampling_through_the_whole_flight_measures(searched):
    """The stratified estimate (states flown to the step only) against the attack drawn as
    ``validate`` draws it and flown through every step by ``simulate``: the same probability
    within both sampling errors (the estimate's stratified variance ``Σ w_k² / (4 n)`` at most)
    and its small upward bias (best of 19 on its own rollouts)."""
    loop, _, a = searched
    R = 6000
    eta = loop.draw(parse_families("worst-case")[0], np.random.default_rng(11), R, a)
    p = loop.simulate(eta)["any_counts"][a.step] / R
    sd = np.sqrt(a.mass * (1 - a.mass) / R + (a.weights**2).sum() / (4 * 60))
    assert -4.5 * sd - 0.003 < p - a.mass < 4.5 * sd


@pytest.mark.parametrize("bad", ["all", "first-depth"])
def test_a_flight_that_overflows_is_never_the_law_kept(uni, monkeypatch, bad):
    """A candidate whose flight has a non-finite state scores -inf (validate would refuse the
    family) and no Newton step is taken from it; the search ends with a finite law."""
    loop = ClosedLoop(load_plan(uni))
    base = atk.build_union_attack(loop)
    real = loop.states_at
    calls = []

    def flaky(t, eta):
        Z = real(t, eta)
        calls.append(1)
        if (bad == "all" and len(calls) > 1) or (bad == "first-depth" and len(calls) == 2):
            Z[0, -1] = np.inf  # one rollout of the last atom
        return Z

    monkeypatch.setattr(loop, "states_at", flaky)
    a = atk.tune_for_truth(base, loop, 0, per_atom=40)
    assert np.isfinite(a.mass) and np.all(np.isfinite(a.Y))
    n = len(atk.SEARCH_DEPTHS)
    if bad == "all":  # every depth stops at its first flight; the linearised law is kept
        assert a.search.candidates == 1 + n and np.isnan(a.search.depth) and a.mass == a.search.linearised
    else:  # depth 0 stops at its first flight, the others run their corrections
        assert a.search.candidates == 2 + (n - 1) * (atk.SEARCH_CORRECTIONS + 1)
        assert a.search.depth > 0
    assert json.dumps(a.search.to_dict(), allow_nan=False)


def test_bad_search_arguments_are_refused(searched):
    loop, base, _ = searched
    with pytest.raises(ValueError, match="per_atom"):
        atk.tune_for_truth(base, loop, 0, per_atom=1)
    with pytest.raises(ValueError, match="outside 0"):
        loop.states_at(loop.N + 1, np.zeros((loop.D, 2)))


def test_states_at_a_step_are_the_whole_flights(uni):
    plan = load_plan(uni)
    loop = ClosedLoop(plan)
    eta = loop.draw(parse_families("laplace")[0], np.random.default_rng(4), 64, None)
    t = plan.steps // 2
    Zs, _, _ = loop._fly_compiled(plan.root_mean[:, None] + loop.F0 @ eta[: loop.nz], eta)
    np.testing.assert_array_equal(loop.states_at(t, eta), Zs[t])
    pieces = ClosedLoop(plan)
    pieces.use_compiled_flight = False
    np.testing.assert_array_equal(pieces.states_at(t, eta), Zs[t])
    np.testing.assert_array_equal(loop.states_at(0, eta), Zs[0])


def test_the_search_is_reproducible_from_the_seed(uni, searched):
    loop = ClosedLoop(load_plan(uni))
    _, _, a = searched
    b = loop.union_attack(0, per_atom=60)
    np.testing.assert_array_equal(a.Y, b.Y)
    np.testing.assert_array_equal(a.weights, b.weights)
    assert a.search == b.search
    c = loop.union_attack(1, per_atom=60)
    assert c.search is not None and c.search.seed == 1 and c.mass != a.mass


def test_a_linear_robot_is_attacked_as_before():
    res = ofdr.plan("paper", iterations=1500, seed=0)
    loop = ClosedLoop(load_plan(res))
    a, b = loop.union_attack(5), atk.build_union_attack(loop)
    assert a.search is None and a.to_dict(0.05)["search"] is None
    np.testing.assert_array_equal(a.Y, b.Y)
    assert a.mass == b.mass


@pytest.mark.slow
def test_cli_reports_the_search(tmp_path, capsys, uni):
    write_result(uni, tmp_path / "plan")
    assert main(["validate", str(tmp_path / "plan"), "--noise", "worst-case", "--samples", "400",
                 "--seed", "2", "--quiet", "--no-figure", "--out", str(tmp_path / "v")]) == 0
    out = capsys.readouterr().out
    assert "searched" in out
    doc = json.loads((tmp_path / "v" / "validate.json").read_text())
    s = doc["families"]["worst-case"]["worst_case"]["search"]
    assert s["seed"] == 2 and s["per_atom"] == atk.SEARCH_ROLLOUTS and s["tuned"] >= s["linearised"]
