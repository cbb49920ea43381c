"""The compiled edge kernel of the nonlinear propagator: :class:`EdgeKernel` (EKF) and
:class:`UkfEdgeKernel` (UKF), a batch of edges (nominal, then beliefs) and the compiled loop's
kernels, registered at import (:mod:`ofdr.belief.edge_kernels`).

The estimator is the kernel tuple's **type**, not a flag in it: numba compiles every branch of a
function, so a flag would compile the UKF into every EKF plan (and the EKF into every UKF plan).
With one type each, an EKF plan's kernels (:func:`propagate_edges`, the compiled loop of
:class:`EdgeKernel`) never reach :func:`~ofdr.belief.nonlinear.ukf.ukf_edge_into`, and the UKF is
compiled when a UKF plan first needs it (``tests/test_compile_selection.py`` checks both)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ofdr.belief.edge_kernels import register as register_edge_kernel
from ofdr.belief.nonlinear.ekf import EkfEdgeWork, ekf_edge, ekf_edge_into, ekf_edge_work
from ofdr.belief.nonlinear.env import env_step
from ofdr.belief.nonlinear.ilqr import ILQR_MAX_ITER, ILQR_RTOL, SteerWork, steer_into, steer_work
from ofdr.belief.nonlinear.linalg import copy_into
from ofdr.belief.nonlinear.ukf import UKF_WORK_VECTORS, UkfWork, ukf_edge_into, ukf_work
from ofdr.risk._jit import njit, njit_leaf


class NominalWork(NamedTuple):
    """Scratch of one edge's kernels (one per :class:`EdgeKernel`, so that an edge allocates
    nothing): :func:`nominal_edge`'s — the steering's, the robot's nominal ``X (T+1, n)``, its gains
    ``Kr (T, m, n)``, its start ``x0 (n,)``, one Z-space state ``nxt (nz,)``, a target ``ps (2,)``
    — and the beliefs' (:func:`_loop_beliefs`, :func:`ukf_beliefs`: ``ekf``, the UKF's ``ukf``,
    the Jacobians ``Az (nz, nz)``, ``Bz (nz, m)``, ``Cz (p, nz)``)."""

    steer: SteerWork
    X: np.ndarray
    Kr: np.ndarray
    x0: np.ndarray
    nxt: np.ndarray
    ps: np.ndarray
    ekf: EkfEdgeWork
    Az: np.ndarray
    Bz: np.ndarray
    Cz: np.ndarray
    ukf: UkfWork


#: :func:`ekf_edge_work`, :func:`ukf_work` as plain Python (the scratch is built where the kernel
#: tuple is, in Python).
_ekf_work = getattr(ekf_edge_work, "py_func", ekf_edge_work)
_ukf_work = getattr(ukf_work, "py_func", ukf_work)


def nominal_work(T: int, n: int, m: int, nz: int, p: int, q: int, r: int, ukf: bool) -> NominalWork:
    """A :class:`NominalWork` for ``T`` steps, ``n`` robot states, ``m`` inputs, ``nz`` states,
    ``p`` measurements, ``q`` process and ``r`` measurement noise columns; the UKF's scratch is
    sized for a UKF kernel (``ukf``) only (an EKF kernel's is empty: its plan compiles nothing of
    the UKF, not even the weights)."""
    return NominalWork(steer_work(T, n, m), np.empty((T + 1, n)), np.empty((T, m, n)), np.empty(n),
                       np.empty(nz), np.empty(2), _ekf_work(nz, p, q, r), np.empty((nz, nz)),
                       np.empty((nz, m)), np.empty((p, nz)), _ukf_work(nz, p) if ukf else _no_ukf_work())


def _no_ukf_work() -> UkfWork:
    """An empty :class:`UkfWork` (its fields' types, no room)."""
    one, two = np.empty(0), np.empty((0, 0))
    return UkfWork(*(one if f in UKF_WORK_VECTORS else two for f in UkfWork._fields))


class EdgeKernel(NamedTuple):
    """Everything the one-edge kernels need, packed once per planner (:meth:`KernelModel.edge_kernel`).

    The Z-space model of :class:`KernelModel`, the robot blocks ``Ar (n, n)``, ``Br (n, m)``, the
    LQR weights, the nominal's input limits (:data:`NOMINAL_LIMIT_SHARE` of the full ones), the
    estimator (``ukf``) and the horizon ``T``. It is also the type by which the compiled planner
    loop picks this propagator's kernels (:mod:`ofdr.planning.compiled`): this type's kernels are
    the EKF's, :class:`UkfEdgeKernel`'s the UKF's (``ukf`` says the same, for Python readers).
    ``work`` is the steering's scratch (:class:`NominalWork`): one kernel steers one edge at a
    time (a planner's kernels are not shared between threads).
    """

    code: int
    fp: np.ndarray
    ip: np.ndarray
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    landmarks: np.ndarray
    n: int
    pr: int
    Gz: np.ndarray
    Hz: np.ndarray
    GWG: np.ndarray
    HVH: np.ndarray
    noise: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    QT: np.ndarray
    ulo: np.ndarray
    uhi: np.ndarray
    ang: int
    ang_z: np.ndarray
    ang_y: np.ndarray
    ukf: bool
    T: int
    Ar: np.ndarray
    Br: np.ndarray
    work: NominalWork


class UkfEdgeKernel(EdgeKernel):
    """:class:`EdgeKernel` of a UKF propagator: the same fields, its own type (so its own compiled
    kernels, see the module doc)."""

    __slots__ = ()


@njit_leaf
def nominal_edge(E: EdgeKernel, z0: np.ndarray, ps: np.ndarray, means: np.ndarray, U: np.ndarray,
                 K: np.ndarray) -> int:
    """The nominal of one edge from ``z0 (nz,)`` to the target position ``ps (2,)``: means
    ``(T + 1, nz)`` (the obstacle block by its linear model), inputs ``U (T, m)`` and the Z-space
    TV-LQR gains ``K (T, m, nz)`` (zero on the obstacle block). Returns the iLQR iterations.

    On the kernel's scratch (``E.work``): no allocation, no reference counting."""
    T = E.T
    n = E.n
    nz = z0.shape[0]
    m = U.shape[1]
    W = E.work
    X, Kr, x0, nxt = W.X, W.Kr, W.x0, W.nxt
    for i in range(n):
        x0[i] = z0[i]
    it = steer_into(E.code, E.fp, E.Ar, E.Br, x0, ps, E.Q, E.R, E.QT, E.ulo, E.uhi, E.ang, X, U, Kr,
                    W.steer, ILQR_MAX_ITER, ILQR_RTOL)
    for t in range(T + 1):
        for i in range(n):
            means[t, i] = X[t, i]
    for i in range(nz):
        means[0, i] = z0[i]
    for t in range(T):
        env_step(E.code, E.fp, E.A, E.B, n, means[t], U[t], nxt)
        for i in range(n, nz):
            means[t + 1, i] = nxt[i]
    for t in range(T):
        for a in range(m):
            for j in range(nz):
                K[t, a, j] = Kr[t, a, j] if j < n else 0.0
    return it


@njit
def edge_beliefs(E: EdgeKernel, means: np.ndarray, U: np.ndarray, K: np.ndarray, Pi0: np.ndarray,
                 S0: np.ndarray, Pi_out: np.ndarray, S_out: np.ndarray, L_out: np.ndarray) -> None:
    """Per-step ``Π (T, 2nz, 2nz)``, ``S (T, nz, nz)`` and ``L (T, nz, p)`` of one edge about its
    nominal (:func:`nominal_edge`), from the parent's terminal ``Π0``, ``S0``: EKF or UKF."""
    if E.ukf:
        ukf_beliefs(E, means, U, K, Pi0, S0, Pi_out, S_out, L_out)
    else:
        ekf_edge(E.code, E.fp, E.ip, E.A, E.B, E.C, E.landmarks, E.n, E.pr, E.Gz, E.Hz, E.GWG, E.HVH,
                 E.noise, means, U, K, Pi0, S0, Pi_out, S_out, L_out)


@njit
def ekf_beliefs(E: EdgeKernel, means: np.ndarray, U: np.ndarray, K: np.ndarray, Pi0: np.ndarray,
                S0: np.ndarray, Pi_out: np.ndarray, S_out: np.ndarray, L_out: np.ndarray) -> None:
    """:func:`edge_beliefs` of the EKF only (no UKF code compiled in)."""
    ekf_edge(E.code, E.fp, E.ip, E.A, E.B, E.C, E.landmarks, E.n, E.pr, E.Gz, E.Hz, E.GWG, E.HVH,
             E.noise, means, U, K, Pi0, S0, Pi_out, S_out, L_out)


@njit
def ukf_beliefs(E: EdgeKernel, means: np.ndarray, U: np.ndarray, K: np.ndarray, Pi0: np.ndarray,
                S0: np.ndarray, Pi_out: np.ndarray, S_out: np.ndarray, L_out: np.ndarray) -> None:
    """:func:`edge_beliefs` of the UKF only, on the kernel's scratch (:class:`NominalWork`)."""
    w = E.work
    ukf_edge_into(E.code, E.fp, E.ip, E.A, E.B, E.C, E.landmarks, E.n, E.pr, E.Gz, E.Hz, E.GWG, E.HVH,
                  E.noise, means, U, K, Pi0, S0, E.ang_z, E.ang_y, Pi_out, S_out, L_out, w.ukf, w.ekf, w.Az,
                  w.Bz)


@njit
def propagate_edges(E: EdgeKernel, start_means: np.ndarray, start_Pi: np.ndarray, start_S: np.ndarray,
                    targets: np.ndarray, means: np.ndarray, U_out: np.ndarray, K_out: np.ndarray,
                    Pi_out: np.ndarray, S_out: np.ndarray, L_out: np.ndarray) -> None:
    """A batch of EKF edges: nominal means ``(N, T+1, nz)``, inputs, Z-space gains and covariances
    (:func:`nominal_edge`, then :func:`ekf_beliefs`, per edge)."""
    N = means.shape[0]
    for e in range(N):
        z0 = start_means[e if start_means.shape[0] > 1 else 0]
        ps = targets[e if targets.shape[0] > 1 else 0]
        nominal_edge(E, z0, ps, means[e], U_out[e], K_out[e])
        k = e if start_Pi.shape[0] > 1 else 0
        ekf_beliefs(E, means[e], U_out[e], K_out[e], start_Pi[k], start_S[k], Pi_out[e], S_out[e], L_out[e])


@njit
def propagate_edges_ukf(E: EdgeKernel, start_means: np.ndarray, start_Pi: np.ndarray, start_S: np.ndarray,
                        targets: np.ndarray, means: np.ndarray, U_out: np.ndarray, K_out: np.ndarray,
                        Pi_out: np.ndarray, S_out: np.ndarray, L_out: np.ndarray) -> None:
    """:func:`propagate_edges` with the UKF's beliefs (:func:`ukf_beliefs`); a function of its
    own, so that the EKF's is compiled without the UKF (see the module doc)."""
    N = means.shape[0]
    for e in range(N):
        z0 = start_means[e if start_means.shape[0] > 1 else 0]
        ps = targets[e if targets.shape[0] > 1 else 0]
        nominal_edge(E, z0, ps, means[e], U_out[e], K_out[e])
        k = e if start_Pi.shape[0] > 1 else 0
        ukf_beliefs(E, means[e], U_out[e], K_out[e], start_Pi[k], start_S[k], Pi_out[e], S_out[e], L_out[e])


@njit_leaf
def _loop_nominal(kern: EdgeKernel, m0: np.ndarray, k0: int, px: float, py: float, means: np.ndarray,
                  keys: np.ndarray, U: np.ndarray, K: np.ndarray) -> int:
    """The compiled loop's :func:`~ofdr.belief.edge_kernels.edge_nominal`: the edge's own rows
    ``0..T`` (row 0 the parent's terminal belief, see :func:`_loop_beliefs`)."""
    ps = kern.work.ps
    ps[0] = px
    ps[1] = py
    nominal_edge(kern, m0, ps, means, U, K)
    for t in range(keys.shape[0]):
        keys[t] = t
    return 0


@njit_leaf
def _loop_beliefs(kern: EdgeKernel, Pi0: np.ndarray, S0: np.ndarray, means: np.ndarray, U: np.ndarray,
                  K: np.ndarray, Pi: np.ndarray, Sf: np.ndarray, Lg: np.ndarray) -> int:
    """The compiled loop's :func:`~ofdr.belief.edge_kernels.edge_beliefs` of an EKF edge (the
    parent's belief in row 0, the edge's steps in rows ``1..T``), on the kernel's scratch
    (:class:`NominalWork`): the same numbers as :func:`ekf_beliefs`."""
    copy_into(Pi0, Pi[0])
    copy_into(S0, Sf[0])
    L0 = Lg[0]
    for i in range(L0.shape[0]):
        for j in range(L0.shape[1]):
            L0[i, j] = 0.0
    E, w = kern, kern.work
    ekf_edge_into(E.code, E.fp, E.ip, E.A, E.B, E.C, E.landmarks, E.n, E.pr, E.Gz, E.Hz, E.GWG, E.HVH,
                  E.noise, means, U, K, Pi0, S0, Pi[1:], Sf[1:], Lg[1:], w.ekf, w.Az, w.Bz, w.Cz)
    return 0


@njit
def _loop_beliefs_ukf(kern: EdgeKernel, Pi0: np.ndarray, S0: np.ndarray, means: np.ndarray, U: np.ndarray,
                      K: np.ndarray, Pi: np.ndarray, Sf: np.ndarray, Lg: np.ndarray) -> int:
    """:func:`_loop_beliefs` of a UKF edge."""
    Pi[0] = Pi0
    Sf[0] = S0
    Lg[0] = 0.0
    ukf_beliefs(kern, means, U, K, Pi0, S0, Pi[1:], Sf[1:], Lg[1:])
    return 0


@njit
def _loop_rows_needed(kern: EdgeKernel, T: int, max_depth: int, rows: int) -> int:
    # A new node's edge takes T rows; a rewire overwrites the rows its nodes own.
    return rows + T


register_edge_kernel(EdgeKernel, _loop_nominal, _loop_beliefs, _loop_rows_needed, True)
register_edge_kernel(UkfEdgeKernel, _loop_nominal, _loop_beliefs_ukf, _loop_rows_needed, True)
