"""The reader's independent re-derivation of a plan: the stored policy, flown from the stored root
through the stored model, must reproduce the stored moments; a nonlinear plan's robot, nominal and
(under the UKF) gains must be the ones the planner would have used.

Nothing here trusts the planner's arrays: an edited or corrupt ``result.json`` whose parts each
look right but do not belong together is refused here, naming what disagrees.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NoReturn

import numpy as np

from ofdr.belief.closed_loop import propagate_policy
from ofdr.problem.model import StateModel
from ofdr.results.strict_json import json_ready

#: Relative tolerance of the reader's consistency checks (symmetry of covariances, the path
#: reproduced by propagating the root through the policy).
CONSISTENCY_RTOL = 1e-6

#: ``fail(key, what)`` raises the reader's one-line error naming ``key``.
Fail = Callable[[str, str], NoReturn]


def recheck_policy(fail: Fail, doc: dict[str, Any], model: StateModel, root_mean: np.ndarray,
                   root_cov: np.ndarray, mean: np.ndarray, cov: np.ndarray, K: np.ndarray,
                   k: np.ndarray, L: np.ndarray, u_nominal: np.ndarray | None) -> None:
    """Re-propagate the policy and compare with the planned moments.

    Parameters
    ----------
    fail : callable
        Raises the reader's error for a key.
    doc : dict
        The whole document (``scenario``, ``options``, ``policy`` as written).
    model : StateModel
    root_mean : numpy.ndarray, shape (nz,)
    root_cov : numpy.ndarray, shape (nz, nz)
    mean : numpy.ndarray, shape (N + 1, nz)
    cov : numpy.ndarray, shape (N + 1, nz, nz)
    K, k, L : numpy.ndarray
        Shapes (N, m, nz), (N, m), (N, nz, p).
    u_nominal : numpy.ndarray, shape (N, m), or None
        A nonlinear robot's nominal inputs (None: a linear robot).
    """
    N = K.shape[0]
    if model.robot is None or u_nominal is None:
        pm, pc = propagate_policy(model.A, model.B, model.G, model.C, model.H, model.W, model.V,
                                  root_mean, root_cov, K, k, L)
    else:
        from ofdr.belief.nonlinear import propagate_nominal_policy  # lazy: nonlinear plans only

        scale_u = max(1.0, float(np.abs(u_nominal).max(initial=0.0)))
        k_err = np.abs(np.einsum("tmz,tz->tm", K, mean[:-1]) + k - u_nominal).max(initial=0.0)
        if k_err > CONSISTENCY_RTOL * scale_u:
            fail("policy.k", "inconsistent with policy.u_nominal: expected k = u_nominal - K z_nominal")
        check_nonlinear_robot(fail, doc, model, u_nominal)
        c = doc["options"].get("inflation", 1.0)  # the plan's belief inflation (1: none)
        if isinstance(c, bool) or not isinstance(c, int | float) or not (np.isfinite(c) and c >= 1):
            fail("options.inflation", f"must be a number >= 1 (the plan's belief inflation), got {c!r}")
        c = float(c)
        pm, pc = propagate_nominal_policy(model, root_mean, root_cov, u_nominal, K, L, inflation=c)
        if doc["options"].get("estimator") == "ukf":  # the UKF's own gains and statistical linearisation
            from ofdr.belief.nonlinear import ukf_path_beliefs  # lazy: nonlinear plans only

            pc, L_ukf = ukf_path_beliefs(model, root_cov, mean, u_nominal, K, inflation=c)
            if N and np.abs(L_ukf - L).max() > CONSISTENCY_RTOL * max(1.0, float(np.abs(L).max())):
                fail("policy.L", "inconsistent with the UKF along the nominal (options.estimator "
                     "is \"ukf\"; the file was edited or is corrupt)")
    scale_m = max(1.0, float(np.abs(mean).max()))
    scale_c = max(1e-12, float(np.abs(cov).max()))
    if (np.abs(pm - mean).max() > CONSISTENCY_RTOL * scale_m
            or np.abs(pc - cov).max() > CONSISTENCY_RTOL * scale_c):
        fail("path", "inconsistent: propagating model.root_mean/root_cov through the policy does "
             "not reproduce path.mean/path.cov (the file was edited or is corrupt)")


def check_nonlinear_robot(fail: Fail, doc: dict[str, Any], model: StateModel,
                          u_nominal: np.ndarray) -> None:
    """A nonlinear plan's robot: one description (model, scenario), its noise the model's, its
    nominal inputs within the share of the limits the planner keeps them in."""
    from ofdr.belief.nonlinear import NOMINAL_LIMIT_SHARE  # lazy: nonlinear plans only

    robot = model.robot
    assert robot is not None
    tables = robot.to_dict()
    scen = doc["scenario"]
    for key in ("robot", "sensor", "noise"):
        if json_ready(scen.get(key)) != json_ready(tables[key]):
            fail(f"scenario.{key}", f"differs from model.robot.{key} (one robot, written twice; the "
                 "file was edited or is corrupt)")
    for name, a, b in (("G", robot.G, model.G[: model.n_robot, : robot.G.shape[1]]),
                       ("W", robot.W, model.W[: robot.W.shape[0], : robot.W.shape[0]]),
                       ("V", robot.V, model.V[: robot.V.shape[0], : robot.V.shape[0]])):
        if a.shape != b.shape or not np.array_equal(a, b):
            fail(f"model.robot.{'robot' if name == 'G' else 'noise'}.{name}",
                 f"differs from model.{name} (the file was edited or is corrupt)")
    hi = NOMINAL_LIMIT_SHARE * robot.input_high
    if u_nominal.size and np.any(np.abs(u_nominal) > hi * (1 + 1e-9) + 1e-12):
        fail("policy.u_nominal", f"beyond {NOMINAL_LIMIT_SHARE:g} of model.robot's input limits "
             f"{robot.input_high.tolist()}, where the planner keeps the nominal (the file was edited)")
