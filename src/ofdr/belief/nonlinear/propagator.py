"""The :class:`NonlinearPropagator` (store, compaction), the root belief of a nonlinear robot and
the marker that says its kernels are in numba's cache."""

from __future__ import annotations

from typing import Any

import numpy as np

from ofdr.belief.kalman import kalman_update
from ofdr.belief.linear import stationary_root
from ofdr.belief.nonlinear.edges import EdgeKernel, propagate_edges, propagate_edges_ukf
from ofdr.belief.nonlinear.kernel_model import KernelModel
from ofdr.belief.propagator import BeliefStore, EdgeBeliefs
from ofdr.compile import notify_first_use
from ofdr.errors import ScenarioError
from ofdr.problem.model import StateModel
from ofdr.problem.robots import Robot
from ofdr.problem.scenario import Scenario
from ofdr.risk._jit import HAVE_NUMBA, kernel_sources_fingerprint

ESTIMATORS = ("ekf", "ukf")


class NonlinearPropagator:
    """The :class:`~ofdr.belief.propagator.BeliefPropagator` of a nonlinear robot (see the module).

    Parameters
    ----------
    scenario : Scenario
        Its robot a :class:`~ofdr.problem.robots.NonlinearRobot`, or a linear
        :class:`~ofdr.problem.scenario.RobotModel` run through this path (the check that the path
        reduces to the linear planner).
    model : StateModel, optional
    estimator : {"ekf", "ukf"}
    inflation : float
        ``c >= 1``: the beliefs are computed with the prior, process and measurement covariances
        all multiplied by ``c``. Under the EKF that multiplies every planned covariance by ``c``
        exactly and leaves the gains unchanged (the recursions are homogeneous in them); under the
        UKF the sigma points spread by ``sqrt(c)`` as well. The flown root (:attr:`root_cov`) and
        the online filter keep the true covariances; only the plan's beliefs are wider
        (:mod:`ofdr.montecarlo.calibration` picks ``c``).

    Attributes
    ----------
    root_cov : numpy.ndarray, shape (nz, nz)
        The true state's covariance at the root as flown (not inflated; the store's root row is
        ``inflation * root_cov``).
    """

    def __init__(self, scenario: Scenario, model: StateModel | None = None, estimator: str = "ekf",
                 inflation: float = 1.0) -> None:
        if estimator not in ESTIMATORS:
            raise ScenarioError(f"estimator: must be one of {', '.join(ESTIMATORS)}, got {estimator!r}")
        if not (np.isfinite(inflation) and inflation >= 1.0):
            raise ScenarioError(f"inflation: must be a finite number >= 1, got {inflation!r}")
        self.estimator = estimator
        self.inflation = c_inf = float(inflation)
        self.model = model = model if model is not None else StateModel.from_scenario(scenario)
        c = scenario.controller
        self.horizon = T = c.horizon
        self.kernel_model = km = KernelModel.of(model, scenario.robot.dt)
        nz = model.nz
        self._Q, self._R, self._QT = (np.ascontiguousarray(a, dtype=float) for a in (c.Q, c.R, c.QT))
        self._edge_kernel = km.inflated(c_inf).edge_kernel(self._Q, self._R, self._QT, estimator == "ukf", T)
        self.store = BeliefStore(nz, model.C.shape[0], capacity=64 * (T + 1))
        S0, L0 = nonlinear_root_belief(model, model.prior_cov, scenario.root, scenario.robot)
        self.root_cov, self.root_gain = S0, L0
        # The root rules are homogeneous in the covariances too: c S0 with the same gain L0.
        S0 = c_inf * S0 if c_inf != 1.0 else S0
        Pi0 = np.zeros((2 * nz, 2 * nz))
        Pi0[:nz, :nz] = S0
        self.root_key = self.store.append(Pi0, S0, L0)
        self.root_mean = model.prior_mean.copy()
        self.metric = scenario.robot.nearest_metric(c)
        self._warm_up()

    def _warm_up(self) -> None:
        """Load (or, on first use, compile, said by a CompileNotice with the measured time) the
        kernels now, so that a plan's time is planning time."""
        if not HAVE_NUMBA or kernels_loaded(self.estimator):
            return
        if not kernels_cached(self.estimator):
            notify_first_use(f"nonlinear-{self.estimator}", stacklevel=4)
        pos = list(self.model.position_index)
        self._edges(self.root_mean[None], np.array([self.root_key]), self.root_mean[pos] + 0.01)

    # The policy along edges is recomputed by the same kernel (deterministic) when asked for.
    def _edges(self, start_means: np.ndarray, start_keys: np.ndarray, targets: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        start_means = np.ascontiguousarray(np.atleast_2d(start_means), dtype=float)
        targets = np.ascontiguousarray(np.atleast_2d(targets), dtype=float)
        start_keys = np.asarray(start_keys, dtype=np.intp)
        N = max(start_means.shape[0], targets.shape[0], start_keys.shape[0])
        T, nz = self.horizon, self.model.nz
        k = self.kernel_model
        m, p = k.B.shape[1], k.C.shape[0]
        means = np.empty((N, T + 1, nz))
        U = np.empty((N, T, m))
        K = np.empty((N, T, m, nz))
        Pi = np.empty((N, T, 2 * nz, 2 * nz))
        S = np.empty((N, T, nz, nz))
        L = np.empty((N, T, nz, p))
        st = self.store
        first = HAVE_NUMBA and not kernels_loaded(self.estimator)
        _kernel(self.estimator)(self._edge_kernel, start_means, np.ascontiguousarray(st.Pi[start_keys]),
                                np.ascontiguousarray(st.S[start_keys]), targets, means, U, K, Pi, S, L)
        if first:
            _mark_cached(self.estimator)
        return means, U, K, Pi, S, L

    def edge_kernel(self) -> EdgeKernel:
        """The compiled form of :meth:`propagate` for the compiled loop (:mod:`ofdr.belief.edge_kernels`)."""
        return self._edge_kernel

    def reserve_rows(self, new_nodes: int, max_depth: int) -> int:
        """Make room in the store for ``new_nodes`` more edges (``T`` rows each: in the compiled loop
        a node owns its edge's rows and a rewire overwrites them); returns the rows available."""
        st = self.store
        st.reserve(st.size + self.horizon * new_nodes)
        return int(st.Pi.shape[0])

    def propagate(self, start_means: np.ndarray, start_keys: np.ndarray, targets: np.ndarray) -> EdgeBeliefs:
        """Beliefs along a batch of edges (see :meth:`BeliefPropagator.propagate`); appends
        ``N · T`` rows to the store."""
        start_keys = np.asarray(start_keys, dtype=np.intp)
        means, _, _, Pi, S, L = self._edges(start_means, start_keys, targets)
        N, T = means.shape[0], self.horizon
        st = self.store
        base = st.size
        st.reserve(base + N * T)
        st.Pi[base : base + N * T] = Pi.reshape(N * T, *Pi.shape[2:])
        st.S[base : base + N * T] = S.reshape(N * T, *S.shape[2:])
        st.L[base : base + N * T] = L.reshape(N * T, *L.shape[2:])
        st._n = base + N * T
        keys = np.empty((N, T + 1), dtype=np.intp)
        keys[:, 0] = np.broadcast_to(start_keys, (N,))
        keys[:, 1:] = base + np.arange(N * T, dtype=np.intp).reshape(N, T)
        return EdgeBeliefs(means, keys)

    def policy(self, start_means: np.ndarray, start_keys: np.ndarray,
               targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``K (N, T, m, nz)`` and ``k (N, T, m)`` with ``u_t = sat(K_t ẑ_t + k_t)``, i.e.
        ``k_t = ū_t − K_t z̄_t`` (see :meth:`nominal_inputs` for ``ū``)."""
        means, U, K, _, _, _ = self._edges(start_means, start_keys, targets)
        k = U - np.einsum("ntmz,ntz->ntm", K, means[:, :-1])
        return K, k

    def nominal_inputs(self, start_means: np.ndarray, start_keys: np.ndarray,
                       targets: np.ndarray) -> np.ndarray:
        """The nominal inputs ``ū`` of a batch of edges, shape (N, T, m)."""
        return self._edges(start_means, start_keys, targets)[1]

    @property
    def input_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """``(low, high)`` input limits, each shape (m,)."""
        return self.kernel_model.ulo, self.kernel_model.uhi

    def compact(self, mark: int, keys: np.ndarray) -> np.ndarray:
        """Drop the store rows at or above ``mark`` that ``keys`` does not use; the kept rows move
        down (in order) and the remapped ``keys`` are returned.

        Parameters
        ----------
        mark : int
            Rows below it are kept as they are (the store's size when the iteration began).
        keys : numpy.ndarray of int, shape (k, T + 1)
            The keys of the nodes the iteration committed.
        """
        st = self.store
        live = np.unique(keys[keys >= mark])
        new = mark + np.arange(live.size)
        if live.size:
            st.Pi[new] = st.Pi[live]
            st.S[new] = st.S[live]
            st.L[new] = st.L[live]
        st._n = mark + live.size
        out = keys.copy()
        hi = keys >= mark
        out[hi] = mark + np.searchsorted(live, keys[hi])
        return out


def nonlinear_root_belief(model: StateModel, prior_cov: np.ndarray, root: str,
                          robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    """Root covariance and gain: the prior (``prior``), or conditioned on the first measurement with
    the sensor Jacobian at the prior mean (``measured``), or the filter's steady state at rest
    (``stationary``; refused when the filter at rest has none, e.g. a heading that no sensor sees).
    """
    prior_cov = np.asarray(prior_cov, dtype=float)
    if root == "prior":
        return prior_cov.copy(), np.zeros((model.nz, model.C.shape[0]))
    L0, S0 = kalman_update(prior_cov, model.C, model.H @ model.V @ model.H.T)
    if root == "stationary":
        n, pr = model.n_robot, robot.p
        assert robot.H is not None
        try:  # the robot at rest: its Jacobians at the prior mean and zero input
            return stationary_root(S0, L0, model.A[:n, :n], robot.G, robot.W,
                                   model.C[:pr, :n], robot.H, robot.V)
        except ValueError:
            raise ScenarioError(
                "root: 'stationary' needs the filter of the robot at rest to settle, and with these "
                "sensors it does not (a state no sensor sees grows without bound, e.g. the heading "
                "with position sensing only); use root = \"measured\"") from None
    return S0, L0


def _kernel(estimator: str) -> Any:
    """The batch kernel of ``estimator``'s edges (a numba dispatcher)."""
    return propagate_edges_ukf if estimator == "ukf" else propagate_edges


def _marker(estimator: str = "ekf") -> Any:
    """The file that says ``estimator``'s kernels of this install are in numba's cache."""
    from pathlib import Path

    dispatcher: Any = _kernel(estimator)
    key = kernel_sources_fingerprint(("risk/_jit.py",))
    return Path(dispatcher._cache.cache_path) / f"ofdr-nonlinear-{estimator}-{key}.ok"


def kernels_loaded(estimator: str = "ekf") -> bool:
    """Whether this process has compiled (or loaded) ``estimator``'s planning kernels already."""
    dispatcher: Any = _kernel(estimator)
    return bool(getattr(dispatcher, "signatures", ()))


def kernels_cached(estimator: str = "ekf") -> bool:
    """Whether ``estimator``'s nonlinear kernels were compiled and cached by an earlier process."""
    try:
        return bool(_marker(estimator).exists())
    except Exception:  # noqa: BLE001 - no cache to ask (JIT disabled, no cache locator): say nothing
        return True


def _mark_cached(estimator: str = "ekf") -> None:
    try:
        _marker(estimator).touch()
    except Exception:  # noqa: BLE001 - a read-only cache: the notice shows again, nothing else
        pass
