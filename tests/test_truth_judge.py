"""The independent judge of the nonlinear truth (``benchmarks/truth_judge.py``, issue 20).

The judge reads only ``result.json`` and flies the plan through its own numpy simulator; here it
is checked where it must agree with ofdr and on its own: its models against ofdr's kernels and
against finite differences, its flight against ``ofdr validate``'s flight of the same noise (to
rounding, EKF and UKF), its Gaussian moments against an independent ofdr Monte Carlo (within 4
standard errors), zero noise giving the nominal, its statistics against scipy, its noise
families' moments, its one-line errors, and that it imports nothing of ofdr.
"""

from __future__ import annotations

import ast
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import ofdr
from ofdr.montecarlo.noise import parse_families
from ofdr.montecarlo.validate import ClosedLoop
from ofdr.problem.robots import nonlinear_robot
from ofdr.results.files import write_result
from ofdr.results.reader import load_plan
from ofdr.risk._jit import HAVE_NUMBA

ROOT = Path(__file__).resolve().parents[1]
JUDGE = ROOT / "benchmarks" / "truth_judge.py"

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="nonlinear plans take minutes without numba")


def _load_judge():
    spec = importlib.util.spec_from_file_location("truth_judge", JUDGE)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["truth_judge"] = mod  # dataclasses look their module up here
    spec.loader.exec_module(mod)
    return mod


tj = _load_judge()


@pytest.fixture(scope="module")
def uni_dir(tmp_path_factory):
    res = ofdr.plan("unicycle", iterations=400, seed=1)
    assert res.goal_reached
    d = tmp_path_factory.mktemp("uni")
    write_result(res, d, figure=False)
    return d


@pytest.fixture(scope="module")
def ukf_dir(tmp_path_factory):
    pytest.importorskip("filterpy")
    res = ofdr.plan("unicycle", iterations=400, seed=1, estimator="ukf")
    assert res.goal_reached
    d = tmp_path_factory.mktemp("uni_ukf")
    write_result(res, d, figure=False)
    return d


def _common_noise(loop: ClosedLoop, R: int, seed: int):
    """ofdr's stacked noise and the same noise as it enters, for the judge's :func:`fly`."""
    eta = loop.draw(parse_families("gaussian")[0], np.random.default_rng(seed), R, None)
    init, ws, vs = loop.slices()
    d = loop.dynamics
    x0 = (loop.F0 @ eta[init]).T
    w = np.stack([(d.GFw @ eta[ws[t]]).T for t in range(loop.N)])
    v = np.stack([(d.HFv @ eta[vs[t]]).T for t in range(loop.N)])
    return eta, x0, w, v


# ------------------------------------------------------------------------------------ the models
ROBOTS = {
    "unicycle": dict(v_max=0.6, omega_max=2.0),
    "diffdrive": dict(wheel_radius=0.05, track=0.25, wheel_speed_max=12.0),
    "bicycle": dict(wheelbase=0.3, a_max=1.0, delta_max=0.6),
}


def _pair(model: str, heading: bool = True):
    """ofdr's robot and the judge's plan of the same model and sensors (two landmarks)."""
    n = 4 if model == "bicycle" else 3
    lm = np.array([[2.0, 0.1], [-1.0, 1.5]])
    robot = nonlinear_robot(model, G=np.eye(n), W=1e-4 * np.eye(n), V=1e-3 * np.eye(3 + 4),
                            heading=heading, landmarks=lm, dt=0.1, **ROBOTS[model])
    p = robot.p
    geometry = ("wheel_radius", "track", "wheelbase")
    params = {"dt": 0.1, **{k: v for k, v in ROBOTS[model].items() if k in geometry}}
    plan = tj.TruthPlan(
        name="t", model=model, params=params, n=n, nz=n, m=2, p=p, pr=p, A=np.eye(n), C=np.zeros((p, n)),
        G=np.eye(n), H=np.eye(p), W=1e-4 * np.eye(n), V=1e-3 * np.eye(p), position=True, heading=heading,
        landmarks=lm, uhi=robot.input_high, root_mean=np.zeros(n), root_cov=np.eye(n),
        K=np.zeros((0, 2, n)), u_nominal=np.zeros((0, 2)), z_nominal=np.zeros((1, n)), mean=np.zeros((1, n)),
        cov=np.eye(n)[None], risk=np.zeros(1), pos=[0, 1], alpha=0.05, ukf=False, obstacles=[],
        workspace=None)
    return robot, plan


@pytest.mark.parametrize("model", list(ROBOTS))
def test_models_match_ofdr_kernels(model):
    robot, plan = _pair(model)
    rng = np.random.default_rng(0)
    X = rng.normal(size=(20, plan.n)) * ([1.0, 1.0, 4.0] + [0.5] * (plan.n - 3))  # headings beyond ±π too
    U = rng.normal(size=(20, 2)) * [0.5, 0.4]
    f, J = tj.robot_step(plan, X, U), tj.robot_jacobian(plan, X, U)
    h, Hj = tj.measure(plan, X), tj.measure_jacobian(plan, X)
    for r in range(len(X)):
        np.testing.assert_allclose(f[r], robot.f(X[r], U[r]), rtol=0, atol=1e-14)
        np.testing.assert_allclose(J[r], robot.jacobians(X[r], U[r])[0], rtol=0, atol=1e-14)
        np.testing.assert_allclose(h[r], robot.h(X[r]), rtol=0, atol=1e-13)
        np.testing.assert_allclose(Hj[r], robot.measure_jacobian(X[r]), rtol=0, atol=1e-12)
    bearings = h[:, [4, 6]]  # rows x, y, heading (not wrapped), range 1, bearing 1, range 2, bearing 2
    assert np.all((bearings >= -np.pi) & (bearings < np.pi)) and np.ptp(X[:, 2]) > 2 * np.pi


@pytest.mark.parametrize("model", list(ROBOTS))
def test_jacobians_are_the_derivatives(model):
    """Independent of ofdr: central differences of the judge's own step and sensors."""
    _, plan = _pair(model)
    rng = np.random.default_rng(1)
    x = rng.normal(size=(1, plan.n)) * 0.7
    x[0, :2] += [0.3, 0.4]  # away from the landmarks
    u = np.array([[0.3, 0.2]])
    eps = 1e-6
    for fun, jac in ((lambda z: tj.robot_step(plan, z, u), tj.robot_jacobian(plan, x, u)[0]),
                     (lambda z: tj.measure(plan, z), tj.measure_jacobian(plan, x)[0])):
        num = np.stack([(fun(x + eps * e) - fun(x - eps * e))[0] / (2 * eps) for e in np.eye(plan.n)], axis=1)
        np.testing.assert_allclose(jac, num, rtol=0, atol=1e-7)


# ------------------------------------------------------------------------------------- the flight
@pytest.fixture(scope="module")
def other_dirs(tmp_path_factory):
    """Small plans of the other two models and of a unicycle among estimated obstacles (the
    paper's five, measured relative to the robot), each found in a second or two."""
    uncertain = ofdr.scenarios.get("unicycle").replace(
        name="unicycle-uncertain", obstacles=ofdr.scenarios.get("paper-uncertain").obstacles)
    out = {}
    for name, scenario, it, seed in (("diffdrive", "diffdrive", 400, 0), ("car", "car", 600, 1),
                                     ("estimated", uncertain, 800, 0)):
        res = ofdr.plan(scenario, iterations=it, seed=seed)
        assert res.goal_reached
        out[name] = tmp_path_factory.mktemp(name)
        write_result(res, out[name], figure=False)
    return out


@pytest.mark.parametrize("name", ["unicycle", "diffdrive", "car", "estimated"])
def test_flight_of_the_same_noise_is_ofdrs(name, uni_dir, other_dirs):
    """Given ofdr's noise as it enters, the judge's truth is ofdr's flight's, to rounding, and it
    counts the same rollouts inside obstacles (by its point-in-polygon; ofdr by face rows)."""
    d = uni_dir if name == "unicycle" else other_dirs[name]
    plan = tj.read_plan(d)
    assert plan.model == {"car": "bicycle", "estimated": "unicycle"}.get(name, name)
    assert (plan.nz > plan.n) == (name == "estimated")
    loop = ClosedLoop(load_plan(d / "result.json"))
    eta, x0, w, v = _common_noise(loop, 200, 3)
    z = tj.fly(plan, x0, w, v, keep_states=True)["z"]
    for t in (1, loop.N // 2, loop.N):
        np.testing.assert_allclose(z[t], loop.states_at(t, eta).T, rtol=0, atol=1e-9)
    # Noise 4x the planned standard deviations, so that rollouts hit.
    eta, x0, w, v = _common_noise(loop, 1000, 5)
    mine = tj.fly(plan, 4 * x0, 4 * w, 4 * v)["inside"].sum(axis=1)
    theirs = loop.simulate(4 * eta)["any_counts"]
    assert theirs.sum() > 20
    np.testing.assert_array_equal(mine, theirs)


def test_point_in_polygon_against_shapely():
    from shapely.geometry import Point, Polygon

    rng = np.random.default_rng(8)
    for _ in range(10):
        hull = rng.normal(size=(7, 2))
        poly = Polygon(hull).convex_hull
        verts = np.array(poly.exterior.coords)[:-1]
        for v in (verts, verts[::-1]):  # either orientation
            ccw = tj._convex_ccw(v, "test")
            q = rng.normal(size=(400, 2)) * 1.5
            expect = np.array([poly.covers(Point(x, y)) for x, y in q])
            np.testing.assert_array_equal(tj._in_convex(ccw, q), expect)
    with pytest.raises(tj.JudgeError, match="not convex"):
        tj._convex_ccw(np.array([[0.0, 0.0], [2.0, 0.0], [1.0, 0.3], [1.0, 2.0]]), "x")


def test_ukf_flight_is_ofdrs(ukf_dir):
    """filterpy's UKF with the documented sigma points flies as ofdr's UKF does."""
    plan = tj.read_plan(ukf_dir)
    assert plan.ukf
    loop = ClosedLoop(load_plan(ukf_dir / "result.json"))
    eta, x0, w, v = _common_noise(loop, 12, 4)
    z = tj.fly(plan, x0, w, v, keep_states=True)["z"]
    np.testing.assert_allclose(z[loop.N], loop.states_at(loop.N, eta).T, rtol=0, atol=1e-9)


def _worst_z(plan, z: np.ndarray, sim: dict, R: int, steps) -> float:
    """Largest |judge − ofdr| / standard error over the means and covariance entries of the
    true state at ``steps`` (headings wrapped)."""
    worst = 0.0
    for t in steps:
        d = z[t] - plan.mean[t]
        d[:, 2] = tj.wrap(d[:, 2])
        mj, mo = d.mean(axis=0), sim["dev_sum"][t] / R
        se = np.sqrt(2 * d.var(axis=0, ddof=1) / R)  # two independent samples of R
        worst = max(worst, float(np.max(np.abs(mj - mo) / se)))
        c = d - mj
        prod = c[:, :, None] * c[:, None, :]
        se_c = np.sqrt(2 * prod.var(axis=0, ddof=1) / R)
        co = sim["dev_outer"][t] / R - np.outer(mo, mo)
        worst = max(worst, float(np.max(np.abs(np.cov(d.T) - co) / se_c)))
    return worst


def test_gaussian_moments_agree_with_validate_within_sampling_error(uni_dir):
    """Independent noise: the judge's Gaussian flight against ofdr validate's Monte Carlo
    (ClosedLoop.simulate, what validate flies), means and covariances within 4 standard errors."""
    R = 4000
    plan = tj.read_plan(uni_dir)
    loop = ClosedLoop(load_plan(uni_dir / "result.json"))
    steps = (loop.N // 4, loop.N // 2, loop.N)
    eta = loop.draw(parse_families("gaussian")[0], np.random.default_rng(12), R, None)
    sim = loop.simulate(eta)
    x0, w, v = tj.draw_noise(plan, ("gaussian", None), np.random.default_rng(11), R)
    assert _worst_z(plan, tj.fly(plan, x0, w, v, keep_states=True)["z"], sim, R, steps) < 4.0
    # The test can fail: process noise 20 % wider (in standard deviation) in the judge is seen.
    assert _worst_z(plan, tj.fly(plan, x0, 1.2 * w, v, keep_states=True)["z"], sim, R, steps) > 4.0


def test_zero_noise_flies_the_nominal(uni_dir):
    plan = tj.read_plan(uni_dir)
    R, N = 3, plan.steps
    z = tj.fly(plan, np.zeros((R, plan.nz)), np.zeros((N, R, plan.nz)), np.zeros((N, R, plan.p)),
               keep_states=True)["z"]
    np.testing.assert_allclose(z, np.broadcast_to(plan.z_nominal[:, None], z.shape), rtol=0, atol=1e-9)
    np.testing.assert_allclose(plan.z_nominal, plan.mean, rtol=0, atol=1e-12)
    loop = ClosedLoop(load_plan(uni_dir / "result.json"))
    sim = loop.simulate(np.zeros((loop.D, R)))
    assert np.abs(sim["dev_sum"]).max() < 1e-9
    r = tj.judge(plan, ("zero", None), 4, np.random.default_rng(0), boot=0)
    assert r["nominal_max_dev"] < 1e-9


# ------------------------------------------------------------------------------------ statistics
def test_wilson_and_ratio_against_scipy():
    from scipy.linalg import eigh
    from scipy.stats import binomtest

    for k, n in ((0, 4000), (7, 4000), (200, 4000), (4000, 4000)):
        lo, hi = tj.wilson(np.array([k]), n)
        ci = binomtest(k, n).proportion_ci(0.95, method="wilson")
        assert abs(lo[0] - ci.low) < 1e-9 and abs(hi[0] - ci.high) < 1e-9
    rng = np.random.default_rng(2)
    for _ in range(20):
        a = rng.normal(size=(2, 2))
        P = a @ a.T + 0.1 * np.eye(2)
        b = rng.normal(size=(2, 2))
        S = b @ b.T
        Li = np.linalg.inv(np.linalg.cholesky(P))
        M = Li @ S @ Li.T
        assert abs(tj.lambda_max_2x2(M[0, 0], M[0, 1], M[1, 1]) - eigh(S, P, eigvals_only=True)[-1]) < 1e-10


def _synthetic(N: int, R: int, scale: float, rng: np.random.Generator):
    """A plan whose planned position covariances are ``P_t`` and positions drawn with
    covariance ``scale² P_t`` about the planned means."""
    plan = _pair("unicycle")[1]
    A = rng.normal(size=(N + 1, 2, 2))
    P = A @ A.transpose(0, 2, 1) + 0.2 * np.eye(2)
    plan.cov = np.zeros((N + 1, 3, 3))
    plan.cov[:, :2, :2] = P
    plan.mean = rng.normal(size=(N + 1, 3))
    L = np.linalg.cholesky(P)
    xy = plan.mean[:, None, :2] + scale * np.einsum("tij,trj->tri", L, rng.standard_normal((N + 1, R, 2)))
    return plan, xy


def test_covariance_ratio_bounds_behave():
    """On exact planned moments the lower 95 % bound rarely exceeds 1 and the upper mostly does;
    on a 10 % wider flight the lower bound exceeds 1 nearly everywhere."""
    rng = np.random.default_rng(5)
    plan, xy = _synthetic(60, 4000, 1.0, rng)
    cr = tj.covariance_ratios(plan, xy, rng, 300)
    assert np.all(cr["rho_lo"] <= cr["rho"]) and np.all(cr["rho"] <= cr["rho_hi"])
    assert np.mean(cr["rho_lo"] > 1) < 0.2 and np.mean(cr["rho_hi"] > 1) > 0.9
    assert np.median(cr["mean_err"]) < np.sqrt(6 / 4000)
    plan, xy = _synthetic(60, 4000, np.sqrt(1.1), rng)
    cr = tj.covariance_ratios(plan, xy, rng, 300)
    assert np.mean(cr["rho_lo"] > 1) > 0.9


@pytest.mark.parametrize("fam,kurt", [(("gaussian", None), 3.0), (("laplace", None), 6.0),
                                      (("uniform", None), 1.8), (("student-t", 7.0), 3.0 + 6.0 / 3.0)])
def test_families_are_standardised(fam, kurt):
    x = tj.standard(fam, np.random.default_rng(0), (400_000,))
    assert abs(x.mean()) < 0.01 and abs(x.var() - 1.0) < 0.02
    k = np.mean(x**4) / x.var() ** 2
    assert abs(k - kurt) < 0.15 * kurt


# ---------------------------------------------------------------------------------- the command
def test_cli_prints_and_writes_json(uni_dir, tmp_path):
    out = tmp_path / "judge.json"
    proc = subprocess.run([sys.executable, str(JUDGE), str(uni_dir), "--rollouts", "300", "--families",
                           "gaussian,zero", "--bootstrap", "50", "--json", str(out)],
                          capture_output=True, text=True, check=True)
    assert "gaussian" in proc.stdout and "deviation from the nominal" in proc.stdout
    doc = json.loads(out.read_text())
    fams = doc["plans"][0]["families"]
    assert [f["family"] for f in fams] == ["gaussian", "zero"]
    assert fams[1]["nominal_max_dev"] < 1e-9 and fams[0]["steps"] == len(fams[0]["per_step"]["rho"])
    assert list(tmp_path.iterdir()) == [out]  # no temporary left


@pytest.mark.parametrize("args,needle", [
    (["{missing}"], "no such file"),
    (["{uni}", "--families", "cauchy"], "unknown family 'cauchy'"),
    (["{uni}", "--families", "student-t:2"], "finite ν > 2"),
    (["{uni}", "--rollouts", "1"], "--rollouts"),
    (["{linear}"], "linear robot"),
    (["{nopath}"], "no path"),
])
def test_bad_input_gets_one_line(uni_dir, tmp_path, args, needle, capsys):
    doc = json.loads((uni_dir / "result.json").read_text())
    lin = {**doc, "model": {k: v for k, v in doc["model"].items() if k != "robot"}}
    (tmp_path / "linear").mkdir()
    (tmp_path / "linear" / "result.json").write_text(json.dumps(lin))
    (tmp_path / "nopath").mkdir()
    (tmp_path / "nopath" / "result.json").write_text(json.dumps({**doc, "path": None, "policy": None}))
    paths = {"missing": str(tmp_path / "nothing"), "uni": str(uni_dir), "linear": str(tmp_path / "linear"),
             "nopath": str(tmp_path / "nopath")}
    assert tj.main([a.format(**paths) for a in args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("truth_judge: error: ") and needle in err and "\n" not in err


def test_the_judge_imports_nothing_of_ofdr():
    tree = ast.parse(JUDGE.read_text())
    names = [a.name for node in ast.walk(tree) if isinstance(node, ast.Import) for a in node.names]
    names += [node.module or "" for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)]
    assert not [n for n in names if n.split(".")[0] == "ofdr"]
    code = (f"import runpy, sys; runpy.run_path({str(JUDGE)!r}); "
            "assert not [m for m in sys.modules if m.split('.')[0] == 'ofdr'], 'ofdr imported'")
    subprocess.run([sys.executable, "-c", code], check=True)
