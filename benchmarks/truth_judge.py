"""An independent judge of a nonlinear plan's promise on the nonlinear truth (issue 20).

Run:  python benchmarks/truth_judge.py DIR [DIR ...] --rollouts 4000 \\
          --families gaussian,laplace,student-t:5,uniform --seed 0 [--json FILE]

Each ``DIR`` holds a ``result.json`` written by ``ofdr plan``. The judge reads **only that file**
(with the standard library's ``json``) and flies the exported policy through its own simulator of
the nonlinear truth, written here in numpy from the models' equations (docs/nonlinear.md,
``src/ofdr/problem/robots/*.py``); it imports nothing of ``ofdr``, so a mistake shared by ofdr's
planner and ofdr's Monte Carlo does not hide here. Per rollout:

* truth ``z⁺ = F(z, u) + G w`` (forward Euler of ``unicycle``, ``diffdrive`` or ``bicycle``;
  estimated obstacles linear, ``A[n:, n:]``), measurement ``y = h(z⁺) + H v`` (position, heading,
  range and bearing to each landmark, bearings wrapped to ``[−π, π)`` before the noise; obstacle
  rows ``C[pr:] z``);
* policy ``u_t = sat(ū_t + K_t (ẑ_t − z̄_t))``, the heading difference wrapped, clipped to the
  robot's full input limits;
* filter: an EKF with the Jacobians at the estimate (written here; Joseph-form update, angle
  innovations wrapped) or, for plans made with ``estimator = "ukf"``, filterpy's
  ``UnscentedKalmanFilter`` with Merwe points α = 1, β = 2, κ = 0 and angle-aware means and
  residuals (one filter per rollout: slow, 1–2 ms per rollout-step);
* start: true state ``root_mean + F₀ ξ``, estimate ``root_mean``, filter covariance ``root_cov``.

Noise: every term (initial state, process, measurement) has the planned mean and covariance;
its standardised coordinates (mean 0, variance 1, independent) are ``gaussian``, ``laplace``,
``student-t:ν`` (ν > 2, scaled by ``sqrt((ν − 2)/ν)``), ``uniform`` (on ``±√3``) or ``zero`` (no
noise at all: the flight must be the nominal), mapped through a symmetric square root of the
covariance.

Printed per plan and family (N steps):

* (a) over the steps ``t = 0..N``, the worst step's share of rollouts inside any obstacle (inside
  the union: also outside the room when the plan has ``walls = "risk"``; among steps of equal
  count the one of the largest planned risk) with its Wilson 95 % interval, the plan's risk
  there, and how many steps have an interval entirely above α (the promise fails there);
* (b) over the steps ``t = 1..N`` (step 0 is the root, whose law is the plan's by
  construction), per step ``ρ_t = λ_max(P_t^{-1/2} S_t P_t^{-1/2})``, ``S_t`` the flown position covariance
  (sample covariance of the rollouts), ``P_t`` the planned one: median, max, share of steps with
  ``ρ_t > 1``; the same for a **basic-bootstrap** 95 % upper bound of ``ρ_t`` (``--bootstrap``
  resamples of the rollouts, the quantiles of the resampled ``ρ`` reflected about ``ρ_t``), and
  the share of steps whose 95 % *lower* bound exceeds 1 (the flown covariance is then
  significantly wider than planned). ``ρ_t`` is biased upward by sampling error (λ_max of a
  noisy matrix): with ``S_t = P_t`` exactly and 4000 rollouts its median is about 1.02 and
  ``ρ_t > 1`` on 80–90 % of the steps — what a perfect plan shows; the upper bound exceeds 1 on
  ≈ 98 % of such steps and the lower bound on ≈ 10 % (not 5 %: the bias is only removed to first
  order; measured on synthetic Gaussian steps, ``tests/test_truth_judge.py``);
* the mean error: ``max_t sqrt(eᵀ P_t⁻¹ e)``, ``e`` the flown minus the planned mean position, in
  planned standard deviations (sampling floor ≈ ``sqrt(6 / R)``, the 95 % point of
  ``sqrt(χ²₂ / R)``);
* lost: the share of flights ending more than 10 planned σ (Mahalanobis) from the planned mean —
  flights that left the nominal for good (under heavy tails a few do, and they dominate ``S_t``).

``--json FILE`` writes these figures (and the per-step series) atomically (a temporary file in the
same directory, then ``os.replace``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

MODELS = ("unicycle", "diffdrive", "bicycle")
FAMILIES = ("gaussian", "laplace", "student-t", "uniform", "zero")
#: Merwe scaled sigma points (what ofdr documents for its UKF).
UKF_ALPHA, UKF_BETA, UKF_KAPPA = 1.0, 2.0, 0.0
Z95 = 1.959963984540054
#: A flight ending this many planned standard deviations (Mahalanobis) from the planned mean has
#: lost the nominal (a Gaussian flight: probability e^-50).
LOST_SIGMA = 10.0


class JudgeError(Exception):
    """Bad input: the message is one line naming what is wrong."""


def wrap(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to ``[−π, π)``, same shape."""
    return np.asarray((a + np.pi) % (2.0 * np.pi) - np.pi)


# ----------------------------------------------------------------------------------- the plan file
@dataclass
class TruthPlan:
    """What the judge reads from one ``result.json``.

    Attributes
    ----------
    name : str
        The plan's label (its directory and scenario).
    model : str
        One of :data:`MODELS`.
    params : dict
        The model's parameters (``dt`` and e.g. ``wheelbase``), limits as floats (``inf``: none).
    n, nz, m, p, pr : int
        Robot states, environment states, inputs, sensor rows, the robot's sensor rows.
    A, C : numpy.ndarray, shapes (nz, nz), (p, nz)
        The environment model (only the obstacle blocks are used: the robot's come from its model).
    G, H, W, V : numpy.ndarray, shapes (nz, q), (p, r), (q, q), (r, r)
    position, heading : bool
    landmarks : numpy.ndarray, shape (k, 2)
    uhi : numpy.ndarray, shape (m,)
        Input limits ``|u_i| <= uhi[i]``.
    root_mean, root_cov : numpy.ndarray, shapes (nz,), (nz, nz)
    K : numpy.ndarray, shape (N, m, nz)
    u_nominal : numpy.ndarray, shape (N, m)
    z_nominal, mean : numpy.ndarray, shape (N + 1, nz)
    cov : numpy.ndarray, shape (N + 1, nz, nz)
    risk : numpy.ndarray, shape (N + 1,)
    pos : list of int
        The position's indices in ``z``.
    alpha : float
    ukf : bool
    obstacles : list of (vertices (k, 2), z_index or None)
    workspace : numpy.ndarray, shape (k, 2), or None
        The room's vertices when leaving it counts as risk (``walls = "risk"``).
    """

    name: str
    model: str
    params: dict[str, float]
    n: int
    nz: int
    m: int
    p: int
    pr: int
    A: np.ndarray
    C: np.ndarray
    G: np.ndarray
    H: np.ndarray
    W: np.ndarray
    V: np.ndarray
    position: bool
    heading: bool
    landmarks: np.ndarray
    uhi: np.ndarray
    root_mean: np.ndarray
    root_cov: np.ndarray
    K: np.ndarray
    u_nominal: np.ndarray
    z_nominal: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    risk: np.ndarray
    pos: list[int]
    alpha: float
    ukf: bool
    obstacles: list[tuple[np.ndarray, list[int] | None]]
    workspace: np.ndarray | None

    @property
    def steps(self) -> int:
        return int(self.K.shape[0])

    @property
    def ang_z(self) -> np.ndarray:
        """Which entries of ``z`` are angles (the heading), shape (nz,) bool."""
        out = np.zeros(self.nz, bool)
        out[2] = True
        return out

    @property
    def ang_y(self) -> np.ndarray:
        """Which sensor rows are angles (heading, bearings), shape (p,) bool."""
        out = np.zeros(self.p, bool)
        k = 2 * int(self.position)
        if self.heading:
            out[k] = True
            k += 1
        out[k + 1: k + 2 * len(self.landmarks): 2] = True
        return out


def _get(doc: Any, dotted: str) -> Any:
    cur = doc
    for key in dotted.split("."):
        if not isinstance(cur, dict) or key not in cur:
            raise JudgeError(f"{dotted}: missing")
        cur = cur[key]
    return cur


def _arr(doc: Any, dotted: str, shape: tuple[int | None, ...]) -> np.ndarray:
    try:
        a = np.array(_get(doc, dotted), dtype=float)
    except (TypeError, ValueError):
        raise JudgeError(f"{dotted}: expected a numeric array") from None
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape, strict=True)):
        raise JudgeError(f"{dotted}: expected shape {tuple('?' if s is None else s for s in shape)}, "
                         f"got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise JudgeError(f"{dotted}: contains NaN or infinite values")
    return a


def _limit(value: Any, key: str) -> float:
    if isinstance(value, str) and value.strip().lower() in ("inf", "none"):
        return math.inf
    if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
        raise JudgeError(f"model.robot.robot.{key}: expected a positive number or \"inf\", got {value!r}")
    return float(value)


def _convex_ccw(v: np.ndarray, where: str) -> np.ndarray:
    """``v`` (k, 2) as a counter-clockwise convex polygon, or a :class:`JudgeError`."""
    if v.ndim != 2 or v.shape[0] < 3 or v.shape[1] != 2:
        raise JudgeError(f"{where}: expected 3 or more [x, y] vertices")
    area2 = float((v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1]).sum())
    if area2 == 0.0:
        raise JudgeError(f"{where}: the polygon has no area")
    if area2 < 0:
        v = v[::-1]
    e = np.roll(v, -1, axis=0) - v
    turn = e[:, 0] * np.roll(e[:, 1], -1) - e[:, 1] * np.roll(e[:, 0], -1)
    if np.any(turn < -1e-12 * max(float(np.abs(v).max()), 1.0) ** 2):
        raise JudgeError(f"{where}: not convex (the judge's point test is for convex polygons)")
    return v


def read_plan(directory: str | Path) -> TruthPlan:
    """The plan in ``directory/result.json`` (or a ``result.json`` path itself).

    Raises
    ------
    JudgeError
        One line: the file is missing or not JSON, the plan has no path or is not a nonlinear
        robot's, or a key the judge needs is missing or malformed.
    """
    path = Path(directory)
    if path.is_dir():
        path = path / "result.json"
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise JudgeError(f"{path}: no such file (give a directory `ofdr plan --out DIR` wrote)") from None
    except (OSError, ValueError) as e:
        raise JudgeError(f"{path}: cannot read a JSON plan ({e})") from None
    try:
        return _plan_from(doc, path)
    except JudgeError as e:
        raise JudgeError(f"{path}: {e}") from None


def _plan_from(doc: Any, path: Path) -> TruthPlan:
    if not isinstance(doc, dict):
        raise JudgeError("expected a JSON object")
    if doc.get("policy") is None or doc.get("path") is None:
        raise JudgeError("the plan has no path (goal not reached): nothing to fly")
    rob = doc["model"].get("robot") if isinstance(doc.get("model"), dict) else None
    if not isinstance(rob, dict):
        raise JudgeError("model.robot: missing: a linear robot's plan (this judge flies nonlinear robots)")
    table, sensor, noise = (_get(rob, k) for k in ("robot", "sensor", "noise"))
    model = table.get("model")
    if model not in MODELS:
        raise JudgeError(f"model.robot.robot.model: expected one of {', '.join(MODELS)}, got {model!r}")
    n = 4 if model == "bicycle" else 3
    dt = float(_get(doc, "model.dt"))
    if not (math.isfinite(dt) and dt > 0):
        raise JudgeError(f"model.dt: expected a positive number, got {dt!r}")
    params: dict[str, float] = {"dt": dt}
    if model == "unicycle":
        uhi = [_limit(table["v_max"], "v_max"), _limit(table["omega_max"], "omega_max")]
    elif model == "diffdrive":
        params.update(wheel_radius=float(table["wheel_radius"]), track=float(table["track"]))
        w = _limit(table["wheel_speed_max"], "wheel_speed_max")
        uhi = [w, w]
    else:
        params["wheelbase"] = float(table["wheelbase"])
        uhi = [_limit(table["a_max"], "a_max"), _limit(table["delta_max"], "delta_max")]
    position, heading = bool(sensor.get("position", True)), bool(sensor.get("heading", False))
    lms = sensor.get("landmarks", [])
    landmarks = np.array([[lm["x"], lm["y"]] for lm in lms], dtype=float).reshape(-1, 2)
    pr = 2 * int(position) + int(heading) + 2 * len(landmarks)
    A = _arr(doc, "model.A", (None, None))
    nz = A.shape[0]
    if int(_get(doc, "model.n_robot")) != n or nz < n:
        raise JudgeError(f"model.n_robot: a {model} has {n} states, got {_get(doc, 'model.n_robot')}")
    B = _arr(doc, "model.B", (nz, None))
    m = B.shape[1]
    C = _arr(doc, "model.C", (None, nz))
    p = C.shape[0]
    if p < pr:
        raise JudgeError(f"model.C: {p} sensor rows, but the robot's sensors alone have {pr}")
    # The obstacle block must not see the robot (ofdr's step uses A[n:, n:] only).
    if np.any(A[n:, :n] != 0) or np.any(B[n:] != 0):
        raise JudgeError("model.A/B: estimated obstacles driven by the robot's state or input are not "
                         "supported")
    G = _arr(doc, "model.G", (nz, None))
    H = _arr(doc, "model.H", (p, None))
    W = _arr(doc, "model.W", (G.shape[1], G.shape[1]))
    V = _arr(doc, "model.V", (H.shape[1], H.shape[1]))
    K = _arr(doc, "policy.K", (None, m, nz))
    N = K.shape[0]
    obstacles: list[tuple[np.ndarray, list[int] | None]] = []
    for i, ob in enumerate(_get(doc, "obstacles")):
        zi = ob.get("z_index")
        if zi is not None and (len(zi) != 2 or not all(isinstance(j, int) and n <= j < nz for j in zi)):
            raise JudgeError(f"obstacles[{i}].z_index: expected two state indices of an estimated "
                             f"obstacle, got {zi!r}")
        verts = _arr(ob, "vertices", (None, 2))
        obstacles.append((_convex_ccw(verts, f"obstacles[{i}].vertices"), zi))
    workspace = None
    if doc.get("walls") == "risk":
        workspace = _convex_ccw(_arr(doc, "workspace.vertices", (None, 2)), "workspace.vertices")
    pos = [int(j) for j in _get(doc, "model.position_index")]
    if pos != [0, 1]:
        raise JudgeError(f"model.position_index: a {model}'s position is (0, 1), got {pos}")
    risk = _get(doc, "path.risk")
    return TruthPlan(
        name=f"{path.parent.name} ({_get(doc, 'scenario').get('name', '?')})",
        model=str(model), params=params, n=n, nz=nz, m=m, p=p, pr=pr, A=A, C=C, G=G, H=H, W=W, V=V,
        position=position, heading=heading, landmarks=landmarks, uhi=np.array(uhi),
        root_mean=_arr(doc, "model.root_mean", (nz,)), root_cov=_arr(doc, "model.root_cov", (nz, nz)),
        K=K, u_nominal=_arr(doc, "policy.u_nominal", (N, m)),
        z_nominal=_arr(doc, "policy.z_nominal", (N + 1, nz)), mean=_arr(doc, "path.mean", (N + 1, nz)),
        cov=_arr(doc, "path.cov", (N + 1, nz, nz)),
        risk=np.array([np.nan if r is None else r for r in risk], dtype=float),
        pos=pos, alpha=float(_get(doc, "alpha")),
        ukf=_get(doc, "options").get("estimator", "ekf") == "ukf",
        obstacles=obstacles, workspace=workspace)


# -------------------------------------------------------------------------------- the truth's model
def robot_step(plan: TruthPlan, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The robot's model, one Euler step: ``x⁺ = f(x, u)``, ``x (R, n)``, ``u (R, m)`` -> (R, n)."""
    P, dt = plan.params, plan.params["dt"]
    c, s = np.cos(x[:, 2]), np.sin(x[:, 2])
    out = np.empty_like(x)
    if plan.model == "bicycle":
        v = x[:, 3]
        out[:, 3] = v + dt * u[:, 0]
        w = v * np.tan(u[:, 1]) / P["wheelbase"]
    elif plan.model == "diffdrive":
        r, b = P["wheel_radius"], P["track"]
        v = 0.5 * r * (u[:, 0] + u[:, 1])
        w = r * (u[:, 1] - u[:, 0]) / b
    else:
        v, w = u[:, 0], u[:, 1]
    out[:, 0] = x[:, 0] + dt * v * c
    out[:, 1] = x[:, 1] + dt * v * s
    out[:, 2] = x[:, 2] + dt * w
    return out


def robot_jacobian(plan: TruthPlan, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``∂f/∂x`` at ``(x, u)``, shape (R, n, n)."""
    P, dt = plan.params, plan.params["dt"]
    R, n = x.shape
    J = np.repeat(np.eye(n)[None], R, axis=0)
    c, s = np.cos(x[:, 2]), np.sin(x[:, 2])
    if plan.model == "bicycle":
        v = x[:, 3]
        J[:, 0, 3] = dt * c
        J[:, 1, 3] = dt * s
        J[:, 2, 3] = dt * np.tan(u[:, 1]) / P["wheelbase"]
    elif plan.model == "diffdrive":
        v = 0.5 * P["wheel_radius"] * (u[:, 0] + u[:, 1])
    else:
        v = u[:, 0]
    J[:, 0, 2] = -dt * v * s
    J[:, 1, 2] = dt * v * c
    return J


def env_step(plan: TruthPlan, z: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``F(z, u)``: the robot by its model, estimated obstacles by ``A[n:, n:]``; (R, nz)."""
    n = plan.n
    out = np.empty_like(z)
    out[:, :n] = robot_step(plan, z[:, :n], u)
    out[:, n:] = z[:, n:] @ plan.A[n:, n:].T
    return out


def env_jacobian(plan: TruthPlan, z: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``∂F/∂z``, shape (R, nz, nz)."""
    n = plan.n
    J = np.repeat(plan.A[None], z.shape[0], axis=0)
    J[:, :n, :] = 0.0  # the robot's rows are its model's (model.A holds a reference linearisation)
    J[:, :n, :n] = robot_jacobian(plan, z[:, :n], u)
    return J


def measure(plan: TruthPlan, z: np.ndarray) -> np.ndarray:
    """Sensor rows ``h(z)`` without noise, shape (R, p): position, heading, per landmark range and
    bearing (wrapped), then the obstacle rows ``C[pr:] z``."""
    cols = []
    if plan.position:
        cols += [z[:, 0], z[:, 1]]
    if plan.heading:
        cols.append(z[:, 2])
    for lx, ly in plan.landmarks:
        dx, dy = lx - z[:, 0], ly - z[:, 1]
        cols += [np.hypot(dx, dy), wrap(np.arctan2(dy, dx) - z[:, 2])]
    rob = np.stack(cols, axis=1) if cols else np.zeros((z.shape[0], 0))
    return np.concatenate([rob, z @ plan.C[plan.pr:].T], axis=1)


def measure_jacobian(plan: TruthPlan, z: np.ndarray) -> np.ndarray:
    """``∂h/∂z``, shape (R, p, nz)."""
    R = z.shape[0]
    J = np.repeat(plan.C[None], R, axis=0)
    J[:, : plan.pr] = 0.0
    k = 0
    if plan.position:
        J[:, 0, 0] = J[:, 1, 1] = 1.0
        k = 2
    if plan.heading:
        J[:, k, 2] = 1.0
        k += 1
    for lx, ly in plan.landmarks:
        dx, dy = lx - z[:, 0], ly - z[:, 1]
        r2 = np.maximum(dx * dx + dy * dy, 1e-24)
        r = np.sqrt(r2)
        J[:, k, 0], J[:, k, 1] = -dx / r, -dy / r
        J[:, k + 1, 0], J[:, k + 1, 1], J[:, k + 1, 2] = dy / r2, -dx / r2, -1.0
        k += 2
    return J


def policy(plan: TruthPlan, t: int, zh: np.ndarray) -> np.ndarray:
    """``sat(ū_t + K_t (ẑ − z̄_t))`` with the heading difference wrapped, shape (R, m)."""
    d = zh - plan.z_nominal[t]
    d[:, plan.ang_z] = wrap(d[:, plan.ang_z])
    return np.asarray(np.clip(plan.u_nominal[t] + d @ plan.K[t].T, -plan.uhi, plan.uhi))


# ------------------------------------------------------------------------------------------ filters
class EKF:
    """The online EKF of ``R`` rollouts: Jacobians at the estimate, Joseph-form update.

    Parameters
    ----------
    plan : TruthPlan
    R : int
        Rollouts.
    """

    def __init__(self, plan: TruthPlan, R: int) -> None:
        self.plan = plan
        self.zh = np.repeat(plan.root_mean[None], R, axis=0)
        self.S = np.repeat(plan.root_cov[None], R, axis=0)
        self.GWG = plan.G @ plan.W @ plan.G.T
        self.HVH = plan.H @ plan.V @ plan.H.T

    def step(self, u: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Predict with input ``u (R, m)``, correct with ``y (R, p)``; the estimates (R, nz)."""
        pl = self.plan
        A = env_jacobian(pl, self.zh, u)
        xp = env_step(pl, self.zh, u)
        Sp = A @ self.S @ A.transpose(0, 2, 1) + self.GWG
        Cz = measure_jacobian(pl, xp)
        CS = Cz @ Sp
        Sy = CS @ Cz.transpose(0, 2, 1) + self.HVH
        Lg = np.linalg.solve(Sy, CS).transpose(0, 2, 1)  # S⁻ Cᵀ Sy⁻¹ (Sy symmetric)
        nu = y - measure(pl, xp)
        nu[:, pl.ang_y] = wrap(nu[:, pl.ang_y])
        IKC = np.eye(pl.nz) - Lg @ Cz
        S = IKC @ Sp @ IKC.transpose(0, 2, 1) + Lg @ self.HVH @ Lg.transpose(0, 2, 1)
        self.S = 0.5 * (S + S.transpose(0, 2, 1))
        self.zh = xp + np.einsum("rij,rj->ri", Lg, nu)
        return self.zh


class FilterpyUKF:
    """filterpy's ``UnscentedKalmanFilter``, one per rollout, with Merwe points (α = 1, β = 2,
    κ = 0) and angle-aware means (wrapped differences from the first point, as ofdr documents) and
    residuals.

    Parameters
    ----------
    plan : TruthPlan
    R : int
    """

    def __init__(self, plan: TruthPlan, R: int) -> None:
        from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter  # type: ignore[import-untyped]

        self.plan = plan
        az, ay = plan.ang_z, plan.ang_y
        nz = plan.nz

        def sqrt(M: np.ndarray) -> np.ndarray:
            # Upper factor (filterpy takes rows); a relative jitter of 1e-15 keeps it defined for
            # a state known exactly (ofdr's sigma points carry the same one).
            jit = 1e-15 * (np.trace(M) / nz + 1e-300)
            return np.asarray(np.linalg.cholesky(M + jit * np.eye(nz)).T)

        def mean_fn(ang: np.ndarray) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
            def f(sig: np.ndarray, Wm: np.ndarray) -> np.ndarray:
                out = Wm @ sig
                out[ang] = sig[0, ang] + Wm @ wrap(sig[:, ang] - sig[0, ang])
                return np.asarray(out)
            return f

        def resid(ang: np.ndarray) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
            def f(a: np.ndarray, b: np.ndarray) -> np.ndarray:
                d = np.asarray(a - b, dtype=float)
                d[..., ang] = wrap(d[..., ang])
                return d
            return f

        def fx(x: np.ndarray, dt: float, u: np.ndarray) -> np.ndarray:
            return np.asarray(env_step(plan, x[None], u[None])[0])

        def hx(x: np.ndarray) -> np.ndarray:
            return np.asarray(measure(plan, x[None])[0])

        self.filters = []
        GWG, HVH = plan.G @ plan.W @ plan.G.T, plan.H @ plan.V @ plan.H.T
        for _ in range(R):
            pts = MerweScaledSigmaPoints(nz, alpha=UKF_ALPHA, beta=UKF_BETA, kappa=UKF_KAPPA,
                                         sqrt_method=sqrt)
            f = UnscentedKalmanFilter(nz, plan.p, plan.params["dt"], hx, fx, pts, x_mean_fn=mean_fn(az),
                                      z_mean_fn=mean_fn(ay), residual_x=resid(az), residual_z=resid(ay))
            f.x, f.P, f.Q, f.R = plan.root_mean.copy(), plan.root_cov.copy(), GWG, HVH
            self.filters.append(f)
        self.zh = np.repeat(plan.root_mean[None], R, axis=0)

    def step(self, u: np.ndarray, y: np.ndarray) -> np.ndarray:
        for r, f in enumerate(self.filters):
            f.predict(u=u[r])
            f.update(y[r])
            self.zh[r] = f.x
        return self.zh


# ---------------------------------------------------------------------------------------- the noise
def sym_sqrt(M: np.ndarray) -> np.ndarray:
    """A factor ``F`` with ``F Fᵀ = M`` for a PSD (possibly singular) ``M``, shape (d, d)."""
    w, U = np.linalg.eigh(0.5 * (M + M.T))
    return np.asarray((U * np.sqrt(np.maximum(w, 0.0))) @ U.T)


def parse_families(text: str) -> list[tuple[str, float | None]]:
    """``"gaussian,student-t:5"`` -> ``[("gaussian", None), ("student-t", 5.0)]``.

    Raises
    ------
    JudgeError
        An unknown family, a bad or missing parameter, a repeated family.
    """
    out: list[tuple[str, float | None]] = []
    for item in (s.strip() for s in text.split(",")):
        if not item:
            continue
        name, _, par = item.partition(":")
        if name not in FAMILIES:
            raise JudgeError(f"--families: unknown family {name!r} (known: {', '.join(FAMILIES)})")
        if name == "student-t":
            try:
                nu = float(par) if par else 5.0
            except ValueError:
                raise JudgeError(f"--families: student-t's ν must be a number, got {par!r}") from None
            if not (math.isfinite(nu) and nu > 2):
                raise JudgeError(f"--families: student-t needs a finite ν > 2, got {par}")
            out.append((name, nu))
        elif par:
            raise JudgeError(f"--families: {name} takes no parameter, got {item!r}")
        else:
            out.append((name, None))
    labels = [family_label(f) for f in out]
    if not out or len(set(labels)) != len(labels):
        raise JudgeError("--families: give one or more distinct families, e.g. gaussian,laplace")
    return out


def family_label(fam: tuple[str, float | None]) -> str:
    return fam[0] if fam[1] is None else f"{fam[0]}:{fam[1]:g}"


def standard(fam: tuple[str, float | None], rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Independent draws with mean 0 and variance 1 of the family, ``shape``."""
    name, par = fam
    if name == "gaussian":
        return rng.standard_normal(shape)
    if name == "laplace":  # Var = 2 b²
        return rng.laplace(0.0, math.sqrt(0.5), shape)
    if name == "uniform":  # Var = a² / 3
        return rng.uniform(-math.sqrt(3.0), math.sqrt(3.0), shape)
    if name == "student-t":
        assert par is not None
        return rng.standard_t(par, shape) * math.sqrt((par - 2.0) / par)
    return np.zeros(shape)


def draw_noise(plan: TruthPlan, fam: tuple[str, float | None], rng: np.random.Generator,
               R: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Noise as it enters: the initial deviation ``F₀ ξ`` (R, nz), ``G F_w η_t`` (N, R, nz) and
    ``H F_v ζ_t`` (N, R, p)."""
    N = plan.steps
    F0, Fw, Fv = sym_sqrt(plan.root_cov), sym_sqrt(plan.W), sym_sqrt(plan.V)
    x0 = standard(fam, rng, (R, plan.nz)) @ F0.T
    w = standard(fam, rng, (N, R, Fw.shape[0])) @ (plan.G @ Fw).T
    v = standard(fam, rng, (N, R, Fv.shape[0])) @ (plan.H @ Fv).T
    return x0, w, v


# ------------------------------------------------------------------------------------------- flight
def inside_union(plan: TruthPlan, z: np.ndarray) -> np.ndarray:
    """Which rollouts ``z (R, nz)`` are inside an obstacle (closed polygons; an estimated one
    relative to its position ``z[z_index]``), or outside the room when it counts; shape (R,)."""
    xy = z[:, :2]
    hit = np.zeros(len(z), bool)
    for verts, zi in plan.obstacles:
        q = xy if zi is None else xy - z[:, zi]
        hit |= _in_convex(verts, q)
    if plan.workspace is not None:
        hit |= ~_in_convex(plan.workspace, xy)
    return hit


def _in_convex(v: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Points ``q (R, 2)`` in the closed counter-clockwise convex polygon ``v (k, 2)``, (R,)."""
    e = np.roll(v, -1, axis=0) - v
    cross = e[None, :, 0] * (q[:, None, 1] - v[None, :, 1]) - e[None, :, 1] * (q[:, None, 0] - v[None, :, 0])
    return np.asarray(np.all(cross >= 0.0, axis=1))


def fly(plan: TruthPlan, x0: np.ndarray, w: np.ndarray, v: np.ndarray,
        keep_states: bool = False) -> dict[str, np.ndarray]:
    """Fly the plan's policy with given noise (as it enters, :func:`draw_noise`).

    Parameters
    ----------
    x0 : numpy.ndarray, shape (R, nz)
        Deviation of the true initial state from ``root_mean``.
    w : numpy.ndarray, shape (N, R, nz)
    v : numpy.ndarray, shape (N, R, p)
    keep_states : bool
        Also return every true state.

    Returns
    -------
    dict
        ``xy (N+1, R, 2)`` true positions, ``inside (N+1, R)`` in the union, with ``keep_states``
        also ``z (N+1, R, nz)`` and ``zh (N+1, R, nz)`` (true states and estimates).
    """
    N, R = plan.steps, x0.shape[0]
    z = plan.root_mean[None] + x0
    filt: EKF | FilterpyUKF = FilterpyUKF(plan, R) if plan.ukf else EKF(plan, R)
    zh = filt.zh.copy()
    xy = np.empty((N + 1, R, 2))
    inside = np.empty((N + 1, R), bool)
    zs = np.empty((N + 1, R, plan.nz)) if keep_states else None
    zhs = np.empty((N + 1, R, plan.nz)) if keep_states else None
    for t in range(N + 1):
        if t:
            u = policy(plan, t - 1, zh)
            z = env_step(plan, z, u) + w[t - 1]
            y = measure(plan, z) + v[t - 1]
            zh = filt.step(u, y).copy()
        xy[t] = z[:, :2]
        inside[t] = inside_union(plan, z)
        if zs is not None and zhs is not None:
            zs[t], zhs[t] = z, zh
    out = {"xy": xy, "inside": inside}
    if zs is not None and zhs is not None:
        out.update(z=zs, zh=zhs)
    return out


# ------------------------------------------------------------------------------------------ figures
def wilson(k: np.ndarray, R: int, z: float = Z95) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval of ``k`` successes in ``R`` trials, each shape ``k.shape``."""
    ph = k / R
    den = 1.0 + z * z / R
    c = (ph + z * z / (2 * R)) / den
    h = z * np.sqrt(ph * (1 - ph) / R + z * z / (4 * R * R)) / den
    # Exactly 0 (or 1) at the ends, where the formula leaves rounding residue such as 5e-20.
    return np.where(k == 0, 0.0, np.maximum(c - h, 0.0)), np.where(k == R, 1.0, np.minimum(c + h, 1.0))


def lambda_max_2x2(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Largest eigenvalue of symmetric ``[[a, b], [b, c]]`` (arrays of one shape)."""
    return np.asarray(0.5 * (a + c) + np.sqrt(0.25 * (a - c) ** 2 + b * b))


def covariance_ratios(plan: TruthPlan, xy: np.ndarray, rng: np.random.Generator,
                      boot: int, trim: float | None = None) -> dict[str, Any]:
    """``ρ_t`` for steps ``1..N`` and its bootstrap 5 % and 95 % percentiles, and the mean error.

    Parameters
    ----------
    xy : numpy.ndarray, shape (N+1, R, 2)
    boot : int
        Bootstrap resamples of the rollouts (multinomial weights: every step resampled alike).
    trim : float or None
        If given, each step's moments leave out the flights farther than ``trim`` planned σ
        (Mahalanobis) from the planned mean at that step (ofdr's calibration counts those as lost
        instead, ``--trim-sigma``); their largest share over the steps is ``trimmed``.

    Returns
    -------
    dict
        ``rho``, ``rho_lo``, ``rho_hi``, ``mean_err`` (planned σ, Mahalanobis), each shape (N,);
        ``lost``, the share of rollouts ending more than :data:`LOST_SIGMA` planned σ off;
        ``trimmed``, the largest share left out at a step (0 without ``trim``).
    """
    R = xy.shape[1]
    P = plan.cov[1:][:, :2, :2]
    try:
        Lp = np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        raise JudgeError(f"{plan.name}: a planned position covariance is not positive definite") from None
    Li = np.linalg.inv(Lp)  # (N, 2, 2), lower triangular; ρ = λ_max(L⁻¹ S L⁻ᵀ)
    d = xy[1:] - plan.mean[1:, None, :2]  # deviations from the planned mean, (N, R, 2)
    e = np.einsum("tij,trj->tri", Li, d)  # whitened by the planned covariance
    keep = (np.linalg.norm(e, axis=2) <= trim) if trim is not None else np.ones(e.shape[:2], dtype=bool)
    n = np.maximum(keep.sum(axis=1), 2).astype(float)  # (N,) flights in each step's moments
    mu = np.where(keep[..., None], e, 0.0).sum(axis=1) / n[:, None]
    mean_err = np.linalg.norm(mu, axis=1)

    def ratio(w1: np.ndarray, w2: np.ndarray, m: np.ndarray) -> np.ndarray:
        # Sample covariance from first and second moments (weights sum to 1), unbiased form.
        m0, m1 = w1[..., 0], w1[..., 1]
        f = m / (m - 1)
        a = (w2[..., 0] - m0 * m0) * f
        b = (w2[..., 1] - m0 * m1) * f
        c = (w2[..., 2] - m1 * m1) * f
        return lambda_max_2x2(a, b, c)

    # Centred for accuracy (the ratio does not depend on the centre); left-out flights weigh 0.
    ec = np.where(keep[..., None], e - mu[:, None, :], 0.0)
    sq = np.stack([ec[..., 0] ** 2, ec[..., 0] * ec[..., 1], ec[..., 1] ** 2], axis=-1)  # (N, R, 3)
    rho = ratio(ec.sum(axis=1) / n[:, None], sq.sum(axis=1) / n[:, None], n)
    N = e.shape[0]
    lo, hi = np.full(N, np.nan), np.full(N, np.nan)
    if boot > 0:
        feats = np.concatenate([ec, sq], axis=-1).transpose(1, 0, 2).reshape(R, N * 5)
        kept = keep.T.astype(float)  # (R, N)
        reps = np.empty((boot, N))
        for s in range(0, boot, 100):  # chunks bound the memory
            cnt = rng.multinomial(R, np.full(R, 1.0 / R), size=min(100, boot - s)).astype(float)
            den = np.maximum(cnt @ kept, 2.0)  # (b, N) resampled flights kept at each step
            mom = (cnt @ feats).reshape(-1, N, 5) / den[..., None]
            reps[s: s + len(cnt)] = ratio(mom[..., :2], mom[..., 2:], den)
        # The basic (reverse-percentile) bootstrap: ρ̂ is biased upward (λ_max of a noisy
        # matrix) and its resamples once more; reflecting the quantiles about ρ̂ removes that
        # bias to first order, where the plain percentiles would count it twice.
        q05, q95 = np.percentile(reps, [5.0, 95.0], axis=0)
        lo, hi = 2.0 * rho - q95, 2.0 * rho - q05
    # Flights that ended far off (Mahalanobis distance > LOST_SIGMA in the last step's planned
    # position covariance): the few that lost the nominal for good dominate S_t under heavy tails.
    lost = float(np.mean(np.linalg.norm(e[-1], axis=1) > LOST_SIGMA))
    trimmed = float(1.0 - keep.mean(axis=1).min()) if trim is not None else 0.0
    return {"rho": rho, "rho_lo": lo, "rho_hi": hi, "mean_err": mean_err, "lost": lost,
            "trimmed": trimmed}


def judge(plan: TruthPlan, fam: tuple[str, float | None], R: int, rng: np.random.Generator,
          boot: int = 400, trim: float | None = None) -> dict[str, Any]:
    """Fly ``R`` rollouts of one family and compute the figures (see the module)."""
    t0 = time.perf_counter()
    x0, w, v = draw_noise(plan, fam, rng, R)
    out = fly(plan, x0, w, v)
    fly_s = time.perf_counter() - t0
    k = out["inside"].sum(axis=1)
    lo, hi = wilson(k, R)
    # The largest count; among equal counts (typically all 0) the step the plan deems riskiest.
    worst = int(np.lexsort((np.nan_to_num(plan.risk, nan=-1.0), k))[-1])
    cr = covariance_ratios(plan, out["xy"], rng, boot, trim)
    rho, rlo, rhi = cr["rho"], cr["rho_lo"], cr["rho_hi"]
    nominal_dev = float(np.abs(out["xy"] - plan.mean[:, None, :2]).max()) if fam[0] == "zero" else None

    def summary(a: np.ndarray) -> dict[str, float]:
        return {"median": float(np.median(a)), "max": float(np.max(a)),
                "share_above_1": float(np.mean(a > 1.0))}

    return {
        "family": family_label(fam), "rollouts": R, "steps": plan.steps, "alpha": plan.alpha,
        "worst_step": worst, "p_inside": float(k[worst] / R),
        "p_inside_ci95": [float(lo[worst]), float(hi[worst])],
        "planned_risk_there": None if not np.isfinite(plan.risk[worst]) else float(plan.risk[worst]),
        "worst_above_alpha": bool(lo[worst] > plan.alpha),
        "steps_above_alpha": int(np.sum(lo > plan.alpha)),
        "rho": summary(rho), "rho_hi95": summary(rhi) if boot else None,
        "share_rho_lo95_above_1": float(np.mean(rlo > 1.0)) if boot else None,
        "bound_held_share": float(np.mean(rho <= 1.0)),
        "mean_err_sigma_max": float(cr["mean_err"].max()),
        "lost_share": cr["lost"],
        "trim_sigma": trim, "trimmed_share_max": cr["trimmed"],
        "nominal_max_dev": nominal_dev,
        "bootstrap": boot, "ratio_bound_method": "basic bootstrap" if boot else None,
        "fly_s": fly_s,
        "per_step": {"inside_count": k.tolist(), "rho": rho.tolist(),
                     "rho_hi95": rhi.tolist() if boot else None, "rho_lo95": rlo.tolist() if boot else None,
                     "mean_err_sigma": cr["mean_err"].tolist()},
    }


# ---------------------------------------------------------------------------------------------- CLI
def write_json_atomic(path: str | Path, doc: Any) -> None:
    """Write ``doc`` as JSON to ``path``: a temporary file beside it, then an atomic rename."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent or ".")
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(doc, fh, indent=1, allow_nan=False)
            fh.write("\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


HEADER = (f"  {'family':12s} {'steps':>5s} {'worst':>5s} {'P(inside)':>9s} {'[95 %]':17s} {'planned':>7s} "
          f"{'> α':4s} {'ρ median/max/>1':22s} {'ρ 95 % upper: same':22s} {'lower > 1':>9s} "
          f"{'mean err σ':>10s} {'lost':>7s} {'(a) holds':>9s} {'fly s':>6s}")


def _row(r: dict[str, Any]) -> str:
    """One family's figures as a line under :data:`HEADER`."""
    lo, hi = r["p_inside_ci95"]
    rh = r["rho_hi95"]

    def trio(d: dict[str, float]) -> str:
        return f"{d['median']:.3f}/{d['max']:.3f}/{d['share_above_1']:6.1%}"

    risk = "-" if r["planned_risk_there"] is None else f"{r['planned_risk_there']:.4f}"
    above = f"{r['steps_above_alpha']}" if r["steps_above_alpha"] else "0"
    line = (f"  {r['family']:12s} {r['steps']:5d} {r['worst_step']:5d} {r['p_inside']:9.4f} "
            f"[{lo:.4f}, {hi:.4f}] {risk:>7s} {above:4s} {trio(r['rho']):22s} "
            f"{trio(rh) if rh else '-':22s} "
            f"{'-' if rh is None else format(r['share_rho_lo95_above_1'], '.1%'):>9s} "
            f"{r['mean_err_sigma_max']:10.3f} {r['lost_share']:7.3%} "
            f"{'yes' if r['steps_above_alpha'] == 0 else 'NO':>9s} "
            f"{r['fly_s']:6.1f}")
    if r["nominal_max_dev"] is not None:
        line += f"  (largest deviation from the nominal {r['nominal_max_dev']:.1e} m)"
    if r["trim_sigma"] is not None:
        line += f"  (left out, beyond {r['trim_sigma']:g} σ: up to {r['trimmed_share_max']:.3%} a step)"
    return line


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("dirs", nargs="+", metavar="DIR", help="plan directories (each with a result.json)")
    ap.add_argument("--rollouts", type=int, default=4000, help="rollouts per plan and family (default 4000)")
    ap.add_argument("--families", default="gaussian,laplace,student-t:5,uniform",
                    help=f"comma-separated, of {', '.join(FAMILIES)} (student-t:ν; zero: no noise)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the noise and the bootstrap (default 0)")
    ap.add_argument("--bootstrap", type=int, default=400,
                    help="bootstrap resamples for ρ's 95 %% bounds; 0: none (default 400)")
    ap.add_argument("--json", metavar="FILE", help="also write the figures to FILE (atomically)")
    ap.add_argument("--trim-sigma", type=float, default=None, metavar="S",
                    help="leave out of each step's moments the flights more than S planned σ off "
                    "(ofdr's calibration counts those as lost: S = 10); default: every flight")
    args = ap.parse_args(argv)
    try:
        if args.rollouts < 2:
            raise JudgeError(f"--rollouts: expected an integer >= 2, got {args.rollouts}")
        if args.bootstrap < 0:
            raise JudgeError(f"--bootstrap: expected an integer >= 0, got {args.bootstrap}")
        if args.seed < 0:
            raise JudgeError(f"--seed: expected an integer >= 0, got {args.seed}")
        if args.trim_sigma is not None and not args.trim_sigma > 0:
            raise JudgeError(f"--trim-sigma: expected a positive number, got {args.trim_sigma}")
        if args.json and not Path(args.json).resolve().parent.is_dir():
            raise JudgeError(f"--json: {Path(args.json).parent}: no such directory")
        fams = parse_families(args.families)
        plans = [read_plan(d) for d in args.dirs]
    except JudgeError as e:
        print(f"truth_judge: error: {e}", file=sys.stderr)
        return 2
    print("(a) the worst step's P(inside any obstacle) [Wilson 95 %], the planned risk there, the number "
          "of steps whose interval lies above α; (b) ρ = λmax(P^-1/2 S P^-1/2), flown over planned position "
          "covariance, over the steps: median/max/share > 1, the same for its basic-bootstrap 95 % upper "
          "bound, the share of steps whose 95 % lower bound > 1; the largest mean error (planned σ)")
    seeds = np.random.SeedSequence(args.seed).spawn(len(plans))
    doc: dict[str, Any] = {"rollouts": args.rollouts, "seed": args.seed, "bootstrap": args.bootstrap,
                           "plans": []}
    for plan, ss, d in zip(plans, seeds, args.dirs, strict=True):
        print(f"{plan.name}: {plan.model}, {'UKF (filterpy)' if plan.ukf else 'EKF'}, {plan.steps} steps, "
              f"α = {plan.alpha:g}")
        print(HEADER)
        rows = []
        for fam, fs in zip(fams, ss.spawn(len(fams)), strict=True):
            try:
                r = judge(plan, fam, args.rollouts, np.random.default_rng(fs), args.bootstrap,
                          args.trim_sigma)
            except JudgeError as e:
                print(f"truth_judge: error: {e}", file=sys.stderr)
                return 2
            print(_row(r))
            rows.append(r)
        doc["plans"].append({"dir": str(d), "name": plan.name, "model": plan.model,
                             "estimator": "ukf" if plan.ukf else "ekf", "families": rows})
    if args.json:
        write_json_atomic(args.json, doc)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
