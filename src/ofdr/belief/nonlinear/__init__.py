"""Beliefs of a nonlinear robot: iLQR steering, time-varying LQR about it, EKF or UKF covariances.

An edge from a parent's terminal mean ``z̄₀`` to a target position ``p_s`` is planned in three
steps, all in compiled kernels (numba, when installed) over one edge at a time:

1. **Nominal**: iterative LQR (Gauss–Newton DDP, Li & Todorov 2004) on the scenario's LQR cost
   ``Σ_{t<T} e_tᵀQe_t + u_tᵀRu_t + e_TᵀQ_T e_T`` with ``e = x − x_s`` (``x_s``: the target
   position, zero speed, heading toward the target; heading errors wrapped), from a rollout of a
   turn-toward-the-target law, with line search and Levenberg–Marquardt regularisation. The
   nominal keeps within :data:`NOMINAL_LIMIT_SHARE` of the input limits (the rest is room for
   the feedback), honoured by clamping in the forward pass; an input that sits on that limit and
   that the step would push further is taken out of the step (the clamped directions of Tassa,
   Mansard & Todorov's control-limited DDP, 2014). It stops at a relative cost decrease below
   :data:`ILQR_RTOL` (within ~1 % of the converged cost, tested). The same cost as the linear
   planner, solved by the method that is exact for it in one step when the robot is linear (then
   the nominal is the linear planner's mean path).
2. **Policy**: the LQR gains ``K_t`` about the final nominal (unregularised, every input) — the
   time-varying LQR: ``u_t = sat(ū_t + K_t (ẑ_t − z̄_t))``, saturated at the full limits.
3. **Beliefs**: the closed loop of true state and estimate linearised about the nominal, with the
   EKF's Jacobians (``estimator = "ekf"``) or the UKF's statistical linearisation
   (``estimator = "ukf"``: predicted and filtered covariances and gain by the unscented transform
   as filterpy computes them, the joint covariance of true state and estimate with the regression
   matrices of the same sigma points). Means are the nominal (to first order the closed loop's
   mean). Saturation of the feedback is outside the linearisation: the Monte Carlo reports the
   moment error it causes.

Covariances now depend on the edge, so every edge appends its ``T`` rows to the store; rows of
edges that were not kept are dropped at the end of each iteration (:meth:`compact`).
The package by concept (each name importable from here as before):

* :mod:`~ofdr.belief.nonlinear.linalg`: small matrix helpers in plain loops (``mm``, Cholesky);
* :mod:`~ofdr.belief.nonlinear.env`: the Z-space model (robot + obstacles) and its Jacobians;
* :mod:`~ofdr.belief.nonlinear.ilqr`: steering, the iLQR nominal and the TV-LQR gains;
* :mod:`~ofdr.belief.nonlinear.ekf`, :mod:`~ofdr.belief.nonlinear.ukf`: the planning-time beliefs
  of one edge (the UKF module also holds the filter steps the flights use);
* :mod:`~ofdr.belief.nonlinear.edges`: :class:`EdgeKernel`, a batch of edges and the compiled
  loop's kernels, registered with :mod:`ofdr.belief.edge_kernels` when this package is imported;
* :mod:`~ofdr.belief.nonlinear.flight_kernels`: the step kernels flown online (Monte Carlo,
  controller);
* :mod:`~ofdr.belief.nonlinear.kernel_model`: :class:`KernelModel`, the model packed for them;
* :mod:`~ofdr.belief.nonlinear.propagator`: :class:`NonlinearPropagator`, the root belief and the
  kernels' cache marker;
* :mod:`~ofdr.belief.nonlinear.recheck`: the reader's re-derivation of an exported plan.
"""

from __future__ import annotations

from ofdr.belief.nonlinear.edges import (
    EdgeKernel,
    _loop_beliefs,
    _loop_nominal,
    _loop_rows_needed,
    edge_beliefs,
    nominal_edge,
    propagate_edges,
)
from ofdr.belief.nonlinear.ekf import (
    _closed_loop_cov,
    ekf_edge,
    ekf_predict_update,
)
from ofdr.belief.nonlinear.env import (
    env_jacobians,
    env_measure,
    env_measure_jacobian,
    env_step,
)
from ofdr.belief.nonlinear.flight_kernels import (
    env_measure_batch,
    env_step_batch,
    filter_batch,
    fly_step,
    policy_batch,
    policy_into,
)
from ofdr.belief.nonlinear.ilqr import (
    ILQR_MAX_ITER,
    ILQR_RTOL,
    NOMINAL_LIMIT_SHARE,
    BackwardWork,
    _backward,
    _initial_controls,
    _quad_err,
    _rollout,
    _total_cost,
    backward_work,
    steer_edge,
)
from ofdr.belief.nonlinear.kernel_model import (
    KernelModel,
)
from ofdr.belief.nonlinear.linalg import (
    _chol_apply,
    _chol_inplace,
    _clip,
    chol_solve,
    mm,
    mm_into,
    mmt,
    mmt_into,
)
from ofdr.belief.nonlinear.propagator import (
    ESTIMATORS,
    NonlinearPropagator,
    _mark_cached,
    _marker,
    kernels_cached,
    kernels_loaded,
    nonlinear_root_belief,
)
from ofdr.belief.nonlinear.recheck import (
    propagate_nominal_policy,
    ukf_path_beliefs,
)
from ofdr.belief.nonlinear.ukf import (
    UKF_ALPHA,
    UKF_BETA,
    UKF_KAPPA,
    UkfWork,
    ukf_edge,
    ukf_edge_into,
    ukf_filter_step,
    ukf_filter_step_into,
    ukf_predict,
    ukf_step,
    ukf_weights,
    ukf_work,
)

__all__ = [
    "BackwardWork",
    "ESTIMATORS",
    "EdgeKernel",
    "ILQR_MAX_ITER",
    "ILQR_RTOL",
    "KernelModel",
    "NOMINAL_LIMIT_SHARE",
    "NonlinearPropagator",
    "UKF_ALPHA",
    "UKF_BETA",
    "UKF_KAPPA",
    "UkfWork",
    "_backward",
    "_chol_apply",
    "_chol_inplace",
    "_clip",
    "_closed_loop_cov",
    "_initial_controls",
    "_loop_beliefs",
    "_loop_nominal",
    "_loop_rows_needed",
    "_mark_cached",
    "_marker",
    "_quad_err",
    "_rollout",
    "_total_cost",
    "backward_work",
    "chol_solve",
    "edge_beliefs",
    "ekf_edge",
    "ekf_predict_update",
    "env_jacobians",
    "env_measure",
    "env_measure_batch",
    "env_measure_jacobian",
    "env_step",
    "env_step_batch",
    "filter_batch",
    "fly_step",
    "kernels_cached",
    "kernels_loaded",
    "mm",
    "mm_into",
    "mmt",
    "mmt_into",
    "nominal_edge",
    "nonlinear_root_belief",
    "policy_batch",
    "policy_into",
    "propagate_edges",
    "propagate_nominal_policy",
    "steer_edge",
    "ukf_edge",
    "ukf_edge_into",
    "ukf_filter_step",
    "ukf_filter_step_into",
    "ukf_path_beliefs",
    "ukf_predict",
    "ukf_step",
    "ukf_weights",
    "ukf_work",
]
