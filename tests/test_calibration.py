"""Beliefs that bound the flight: the calibration's statistics, the inflated beliefs, the re-plan
loop, and an independent Monte Carlo of a calibrated plan against its beliefs."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import ofdr
from ofdr.api import resolve_options
from ofdr.belief.factory import propagator_for
from ofdr.errors import OptionError, ResultFileError
from ofdr.montecarlo.calibration import (
    CHI2_RADIUS,
    Z_UPPER,
    calibrate,
    calibrated_plan,
    step_needs,
)
from ofdr.montecarlo.closed_loop import ClosedLoop
from ofdr.montecarlo.noise import parse_families, parse_family
from ofdr.montecarlo.validate import validate
from ofdr.problem import builtin
from ofdr.results.schema import load_plan


def _flown(rng: np.random.Generator, mean: np.ndarray, cov: np.ndarray, R: int) -> np.ndarray:
    """Gaussian positions with ``mean (T, 2)``, ``cov (T, 2, 2)``, shape (T, 2, R)."""
    L = np.linalg.cholesky(cov)
    return mean[:, :, None] + L @ rng.standard_normal((mean.shape[0], 2, R))


def _planned(T: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    A = rng.normal(size=(T, 2, 2))
    return rng.normal(size=(T, 2)), A @ A.transpose(0, 2, 1) + 0.1 * np.eye(2)


def test_the_need_is_the_flown_ratio_plus_its_confidence_and_the_mean_margin():
    rng = np.random.default_rng(0)
    mean, P = _planned(40, rng)
    R = 4000
    flown = _flown(rng, mean, 0.5 * P, R)
    need, rho, beta, lost = step_needs(flown, mean, P, 0.05)
    # Independent: the largest eigenvalue of P^{-1} S from the sample covariance, per step.
    for t in (0, 17, 39):
        d = flown[t] - mean[t][:, None]
        S = np.cov(d)
        lam = np.max(np.real(np.linalg.eigvals(np.linalg.solve(P[t], S))))
        assert rho[t] == pytest.approx(lam, rel=1e-9)
        b = np.linalg.solve(np.linalg.cholesky(P[t]), d.mean(axis=1))
        assert beta[t] == pytest.approx(np.linalg.norm(b), rel=1e-9)
    assert np.all(np.abs(rho - 0.5) < 0.05)  # a Gaussian with half the covariance
    assert np.all(need > rho) and np.all(need < 1.0)  # covered, and the bound is above the estimate
    assert not np.all(step_needs(_flown(rng, mean, 1.3 * P, R), mean, P, 0.05)[0] <= 1.0)
    assert np.all(lost == 0.0)


def test_lost_flights_are_counted_not_averaged():
    rng = np.random.default_rng(5)
    mean, P = _planned(10, rng)
    flown = _flown(rng, mean, 0.5 * P, 2000)
    base = step_needs(flown, mean, P, 0.05)
    far = flown.copy()
    far[3, :, :2] = mean[3][:, None] + 50 * np.sqrt(np.trace(P[3]))  # two flights 50 sigma away
    need, rho, beta, lost = step_needs(far, mean, P, 0.05)
    assert lost[3] == pytest.approx(2 / 2000) and np.all(np.delete(lost, 3) == 0)
    assert need[3] < 1.0 and abs(rho[3] - base[1][3]) < 0.02  # the rest's moments, not theirs
    # Without the rule those two flights alone would decide the step's covariance:
    d = far[3] - mean[3][:, None]
    assert np.max(np.linalg.eigvals(np.linalg.solve(P[3], np.cov(d))).real) > 3.0


def test_the_need_scales_exactly_with_the_planned_covariance():
    """Inflating the planned covariances by k divides every need by k: so a plan whose beliefs are
    re-inflated to ``required`` is covered by the same flights."""
    rng = np.random.default_rng(1)
    mean, P = _planned(25, rng)
    flown = _flown(rng, mean + 0.2, P, 1000)
    need, rho, beta, _ = step_needs(flown, mean, P, 0.1)
    for k in (1.5, 3.0):
        need_k, rho_k, beta_k, _ = step_needs(flown, mean, k * P, 0.1)
        np.testing.assert_allclose(need_k, need / k, rtol=1e-10)
        np.testing.assert_allclose(rho_k, rho / k, rtol=1e-10)
        np.testing.assert_allclose(beta_k, beta / math.sqrt(k), rtol=1e-10)


def test_the_mean_margin_keeps_every_half_space_at_its_threshold():
    """The covering argument: a law with mean ``μ + b`` and covariance ``S`` with
    ``(sqrt(λmax(P⁻¹S)) + ‖P^{-1/2} b‖/κ)² <= 1`` has, in every direction, a Cantelli bound at the
    half-space where ``(μ, P)``'s Cantelli bound is α of at most α."""
    rng = np.random.default_rng(2)
    for alpha in (0.01, 0.05, 0.2):
        kappa = math.sqrt((1 - alpha) / alpha)
        for _ in range(300):
            A = rng.normal(size=(2, 2))
            P = A @ A.T + 0.05 * np.eye(2)
            Lp = np.linalg.cholesky(P)
            B = rng.normal(size=(2, 2))
            S0 = B @ B.T + 0.01 * np.eye(2)
            b0 = rng.normal(size=2)
            rho0 = np.max(np.linalg.eigvalsh(np.linalg.solve(Lp, np.linalg.solve(Lp, S0).T)))
            beta0 = np.linalg.norm(np.linalg.solve(Lp, b0))
            # Scale the law so that its need is exactly 1 (the boundary of "covered").
            s = rng.uniform(0.2, 0.95)  # share of the need taken by the covariance
            S = S0 * (s**2 / rho0)
            b = b0 * ((1 - s) * kappa / beta0)
            for _ in range(20):
                a = rng.normal(size=2)
                a /= np.linalg.norm(a)
                sig_p = math.sqrt(a @ P @ a)
                d = kappa * sig_p  # Cantelli at (μ, P) is α here
                sig_t = math.sqrt(a @ S @ a)
                shift = a @ b
                assert d > shift
                cantelli = sig_t**2 / (sig_t**2 + (d - shift) ** 2)
                assert cantelli <= alpha * (1 + 1e-9)


def test_the_confidence_terms_are_the_stated_quantiles():
    from scipy import stats

    assert Z_UPPER == pytest.approx(stats.norm.ppf(0.95), rel=1e-12)
    assert CHI2_RADIUS**2 == pytest.approx(stats.chi2.ppf(0.95, 2), rel=1e-12)


def test_inflated_ekf_beliefs_are_the_linearised_ones_times_the_factor():
    sc = builtin.get("car")
    plain = propagator_for(sc, "ekf")
    wide = propagator_for(sc, "ekf", inflation=1.7)
    start = plain.root_mean[None]
    targets = np.array([[1.0, 0.5], [-0.5, 1.5], [0.3, -0.4]])
    a = plain.propagate(start, np.array([plain.root_key]), targets)
    b = wide.propagate(start, np.array([wide.root_key]), targets)
    np.testing.assert_array_equal(a.means, b.means)  # the nominal does not see the noise
    np.testing.assert_allclose(wide.store.Pi[b.keys], 1.7 * plain.store.Pi[a.keys], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(wide.store.S[b.keys], 1.7 * plain.store.S[a.keys], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(wide.store.L[b.keys], plain.store.L[a.keys], rtol=1e-7, atol=1e-12)
    np.testing.assert_array_equal(wide.root_cov, plain.root_cov)  # the flown root is not inflated
    with pytest.raises(Exception, match="inflation"):
        propagator_for(sc, "ekf", inflation=0.5)


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    res = ofdr.plan("unicycle", iterations=800, seed=0)
    out = tmp_path_factory.mktemp("cal")
    from ofdr.results.files import write_result

    write_result(res, out, figure=False)
    return res, out


def test_a_calibrated_plan_records_its_rounds_and_is_certified(calibrated):
    res, out = calibrated
    assert res.goal_reached
    cal = res.calibration
    assert cal is not None and cal["certified"], cal["note"]
    hows = [r["plan"] for r in cal["rounds"]]  # a search, or the last tree re-checked wider
    assert hows[0] == "planned" and hows.count("planned") == cal["plans"]
    assert cal["rechecks"] >= hows.count("re-checked") and set(hows) <= {"planned", "re-checked"}
    last = cal["rounds"][-1]
    assert res.options.inflation == last["inflation"] == cal["inflation"]
    assert last["required"] <= last["inflation"]
    assert max(last["need"]) <= 1.0
    for before, after in zip(cal["rounds"], cal["rounds"][1:], strict=False):  # raised, not lowered
        assert after["inflation"] > before["inflation"] and after["inflation"] >= before["required"]
    doc = json.loads((out / "result.json").read_text())
    assert doc["calibration"]["certified"] is True
    assert doc["options"]["inflation"] == res.options.inflation
    np.testing.assert_array_equal(np.array(doc["model"]["root_cov"]), res.root_cov)


def test_a_calibrated_plan_holds_in_an_independent_monte_carlo(calibrated):
    """Flights with a seed the calibration did not use (another child stream, 4000 rollouts): the
    flown position covariance is inside the planned one (within its sampling error) at every step,
    and no step's chance of being in an obstacle is significantly above α."""
    res, out = calibrated
    plan = load_plan(out)
    loop = ClosedLoop(plan)
    rng = np.random.default_rng(np.random.SeedSequence(12345))
    pos = list(plan.position_index)
    R = 4000
    for fam in ("gaussian", "laplace"):
        eta = loop.draw(parse_family(fam), rng, R, None)
        Z = loop.true_states(eta)[:, pos, :]
        d = Z - plan.mean[:, pos, None]
        for t in range(1, plan.steps + 1):
            S = np.cov(d[t])
            P = plan.cov[t][np.ix_(pos, pos)]
            lam = np.max(np.real(np.linalg.eigvals(np.linalg.solve(P, S))))
            assert lam <= 1.0 + 4 * math.sqrt(2 / R) * 2, (fam, t, lam)
    report = validate(plan, parse_families("gaussian,student-t:5"), samples=3000, seed=7, quiet=True)
    for name, fam in report.families.items():
        assert np.max(fam.step_total_ci[0]) <= plan.alpha, name


def test_the_reader_refuses_an_edited_inflation(calibrated, tmp_path):
    res, out = calibrated
    doc = json.loads((out / "result.json").read_text())
    doc["options"]["inflation"] = 1.0 if res.options.inflation != 1.0 else 2.0
    (tmp_path / "result.json").write_text(json.dumps(doc))
    with pytest.raises(ResultFileError, match="path"):
        load_plan(tmp_path)
    doc["options"]["inflation"] = "wide"
    (tmp_path / "result.json").write_text(json.dumps(doc))
    with pytest.raises(ResultFileError, match="inflation"):
        load_plan(tmp_path)


def test_linear_robots_and_linearised_beliefs_are_planned_once():
    calls = []

    def once(o):
        calls.append(o)
        return ofdr.plan("paper", iterations=50, seed=0, belief_bound=o.belief_bound)

    res = calibrated_plan(builtin.get("paper"), resolve_options(builtin.get("paper")), once)
    assert len(calls) == 1 and res.calibration is None
    res = ofdr.plan("unicycle", iterations=200, seed=0, belief_bound="linearised", inflation=1.3)
    assert res.calibration is None and res.options.inflation == 1.3
    assert ofdr.plan("unicycle", iterations=200, seed=0, mode="det").calibration is None


def test_calibration_is_reproducible(calibrated):
    _, out = calibrated
    plan = load_plan(out)
    a = calibrate(plan, rollouts=300, seed=4)
    b = calibrate(plan, rollouts=300, seed=4)
    np.testing.assert_array_equal(a.need, b.need)
    assert a.to_dict() == b.to_dict()


@pytest.mark.parametrize(("opts", "field"), [
    ({"inflation": 0.9}, "inflation"), ({"inflation": float("nan")}, "inflation"),
    ({"calibration_rollouts": 10}, "calibration_rollouts"), ({"belief_bound": "tight"}, "belief_bound"),
])
def test_bad_calibration_options_name_the_field(opts, field):
    with pytest.raises(OptionError, match=f"^{field}: "):
        ofdr.plan("unicycle", iterations=10, **opts)


def test_the_linearised_car_is_optimistic_and_the_calibration_sees_it():
    """The reason for the bound: the car's linearised beliefs (range and bearing to landmarks a few
    metres away) are narrower than its flights — the point estimate alone, no confidence term."""
    res = ofdr.plan("car", iterations=1200, seed=1, belief_bound="linearised")
    assert res.goal_reached and res.calibration is None
    cal = calibrate(res.to_plan(), rollouts=2000, seed=3)
    assert not cal.certified
    assert cal.ratio.max() > 1.4 and np.median(cal.ratio) > 1.05


def test_an_inflated_ukf_plan_is_re_derived_by_the_reader(tmp_path):
    """The UKF's inflated beliefs (its sigma points spread too): the reader re-derives them with the
    recorded inflation, and refuses them without it."""
    res = ofdr.plan("unicycle", iterations=800, seed=0, estimator="ukf", belief_bound="linearised",
                    inflation=1.6)
    assert res.goal_reached
    from ofdr.results.files import write_result

    write_result(res, tmp_path, figure=False)
    plan = load_plan(tmp_path)
    np.testing.assert_array_equal(plan.cov, res.path.cov)
    doc = json.loads((tmp_path / "result.json").read_text())
    doc["options"]["inflation"] = 1.0
    (tmp_path / "result.json").write_text(json.dumps(doc))
    with pytest.raises(ResultFileError):
        load_plan(tmp_path)


def test_an_interrupted_calibration_keeps_the_plan(monkeypatch):
    import ofdr.montecarlo.calibration as calmod

    def stop(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(calmod, "calibrate", stop)
    res = ofdr.plan("unicycle", iterations=800, seed=0)
    assert res.goal_reached and res.interrupted
    assert res.calibration is not None and not res.calibration["certified"]
    assert "interrupted" in res.calibration["note"]


def test_validate_notes_a_covariance_outside_the_beliefs_and_says_which_laws_were_calibrated(calibrated):
    _, out = calibrated
    plan = load_plan(out)
    report = validate(plan, parse_families("gaussian,sparse:0.05"), samples=300, seed=3, quiet=True)
    fams = plan.doc["calibration"]["families"]
    assert "gaussian" in fams and "sparse:0.05" not in fams
    for name, fam in report.families.items():  # the note follows the measured ratio, not the name
        assert fam.cov_ratio is not None
        said = [n for n in report.notes if n.startswith(f"{name}:")]
        assert bool(said) == bool(np.nanmax(fam.cov_ratio) > 1.0)
    report.families["gaussian"].cov_ratio = np.array([0.5, 1.2])
    report.families["sparse:0.05"].cov_ratio = np.array([0.5, 1.5])
    notes = report.notes
    assert any(n.startswith("gaussian:") and "calibrated on" in n and "--calibration-rollouts" in n
               for n in notes)
    assert any(n.startswith("sparse:0.05:") and "1.5" in n and "not on this law" in n for n in notes)


def test_the_calibration_flies_at_least_the_flights_that_can_certify(monkeypatch):
    """With R flights and none lost, the lost share's Wilson bound is z²/(R + z²): below
    ``rollouts_to_certify(α)`` it exceeds α/10 and no plan could be certified, so the calibration
    flies at least that many whatever ``calibration_rollouts`` says."""
    from ofdr.montecarlo import calibration as calmod
    from ofdr.montecarlo.report import wilson_interval

    for a in (0.5, 0.05, 0.01):
        n = calmod.rollouts_to_certify(a)
        s = calmod.LOST_SHARE_OF_ALPHA * a
        assert n == math.ceil(calmod.Z95**2 * (1 - s) / s)  # the closed form at zero lost
        assert wilson_interval(np.zeros(1), n)[1][0] <= s < wilson_interval(np.zeros(1), n - 1)[1][0]
    assert calmod.rollouts_to_certify(0.05) == 765 and calmod.rollouts_to_certify(0.01) == 3838
    monkeypatch.setattr(calmod, "LOST_SHARE_OF_ALPHA", 0.0)  # no number of flights could certify
    with pytest.raises(ValueError, match="lost share"):
        calmod.rollouts_to_certify(0.05)
    monkeypatch.undo()
    seen = []
    real = calmod.fly

    def spy(plan, rollouts, seed, *rest):
        seen.append(rollouts)
        return real(plan, rollouts, seed, *rest)

    monkeypatch.setattr(calmod, "fly", spy)
    res = ofdr.plan("unicycle", iterations=800, seed=0, calibration_rollouts=200)
    assert seen and set(seen) == {765}
    assert {r["rollouts"] for r in res.calibration["rounds"]} == {765}
