"""Every step of a chunk of nonlinear rollouts in one compiled call (``ofdr validate``'s flights).

The flight pieces of :mod:`ofdr.montecarlo.flight` enter compiled code four times a step for all
rollouts at once and allocate the small matrices of every rollout's EKF step: about 6 µs per
rollout-step, most of it the allocations. :func:`fly_chunk` flies each rollout through all ``N``
steps in one loop on scratch arrays made once per rollout, with the same kernels and arithmetic:

* the policy :func:`~ofdr.belief.nonlinear.policy_into` (``sat(ū + K (ẑ − z̄))``, heading
  wrapped), the truth ``F(z, u) + G w`` and the measurement ``h(z) + H v`` by the robot's model;
* the EKF step :func:`~ofdr.belief.online.ekf_step_into` (``ofdr.Controller``'s: Jacobians at the
  estimate, Joseph form, wrapped innovations), or the UKF step
  :func:`~ofdr.belief.nonlinear.ukf_filter_step` as :func:`~ofdr.belief.nonlinear.filter_batch`
  calls it.

When the state is the robot alone (no estimated obstacle, the usual case) the robot's functions
and the EKF's small-matrix helpers are compiled *into* the loop (numba's ``inline="always"``
applied to the very same Python functions, rebound to each other), which removes the calls and
the array views that the Z-space wrappers make: the source of the arithmetic stays where it is.
Each rollout's steps run in a numba *leaf* function (:func:`_fly_rollout_robot`, compiled without
numba's runtime) on the scratch the loop allocates for it: in the runtime every array view
(``zbar[t]``, ``K[t]``) and the scratch tuple were reference counted in and out at every step,
atomically (without them one thread flies a rollout-step 1.14× faster on the car, 1.33× on the
unicycle; docs/performance.md). With estimated obstacles the loop calls the Z-space kernels
(which assign whole arrays: not leaf functions). Since issue 20 item 4 the EKF's rollouts of the
robot alone fly :data:`~ofdr.montecarlo.lanes.LANES` at a time (:func:`_fly_lanes_robot`: the
policy, truth, sensors and Jacobians per rollout, the filter's covariance algebra of all of them
at once, :mod:`ofdr.montecarlo.lanes`), the same flights to the bit, about 2x faster on the car;
``in_lanes=False`` flies them one at a time (:func:`_fly_rollout_robot`), for comparison.

The EKF's rollouts are split over numba's threads (``prange``; each rollout's flight is
independent, so the result does not depend on the split). numba runs a ``prange`` loop in parallel
only when it has one entry and one exit: nothing in the loop may raise. (The robots' dispatch on
the model code ends in a raise for an unknown code; inlined, it made the loop serial with a
``NumbaPerformanceWarning`` until the loop took their raise-free forms, ``robot_step_known``,
the code checked before the loop.) Nor may anything it calls raise: numba's threads do not pass
an error on (it ends the thread's share of the loop and leaves numba's error state set, so that
later calls fail too). The
EKF raises nothing (a covariance gone NaN fails its ``d > 0`` test); the UKF's fallback to numpy's
factorisations (when its own Cholesky fails) does raise, so the UKF's rollouts are flown one after
the other, where the error
reaches the caller, by a function compiled without ``parallel`` (in the parallel one each of its
array expressions became a parallel region launched every step: ten times the flight pieces'
time). Every rollout flown to the end is marked (``done``); should one not be, :func:`fly` flies
it again with the flight kernels and raises their error.
The threads are numba's threading layer's:
with GNU OpenMP (the layer numba picks on Linux when no TBB is installed) a process that forks
after a nonlinear ``validate`` must not run one again in the forked child (OpenMP is not fork-safe;
start worker processes with ``spawn``, as Dask and ``ofdr sweep`` do). Calls from several Python
threads are serialised (the ``workqueue`` layer must not be entered twice at once).
"""

from __future__ import annotations

import threading
import types
from collections.abc import Callable
from typing import Any, TypeVar, cast

import numpy as np

from ofdr.belief import nonlinear as nl
from ofdr.belief import online
from ofdr.montecarlo import lanes
from ofdr.problem import robots
from ofdr.problem.robots import kernels
from ofdr.risk._jit import numba  # numba with ofdr's cache location (ofdr.risk._jit)

_F = TypeVar("_F", bound=Callable[..., Any])


def _njit(**options: Any) -> Callable[[_F], _F]:
    """``numba.njit(**options)``, typed (numba has no type information)."""
    return cast(Callable[[_F], _F], numba.njit(**options))


def _inline(f: Any, **names: Any) -> Any:
    """``f`` (a :func:`ofdr.risk._jit.njit` function) compiled to be inlined into its callers,
    with the global names in ``names`` rebound (to other inlined functions)."""
    py = getattr(f, "py_func", f)
    g = dict(py.__globals__)
    g.update(names)
    fn = types.FunctionType(py.__code__, g, py.__name__, py.__defaults__, py.__closure__)
    fn.__qualname__ = py.__qualname__
    return numba.njit(inline="always")(fn)


_wrap = _inline(robots.wrap_angle)

# robots.robot_step and robot_jacobians raise for an unknown code. Inlined into the loop over
# rollouts, that raise is a second exit from the loop, and numba then runs the prange loop serially
# (a NumbaPerformanceWarning at compile time): the loop takes their raise-free forms, the code
# checked before it.
_robot_step = _inline(kernels.robot_step_known)
_robot_jacobians = _inline(kernels.robot_jacobians_known)
_robot_measure = _inline(robots.robot_measure, wrap_angle=_wrap)
_robot_measure_jacobian = _inline(robots.robot_measure_jacobian)


# The Z-space wrappers when Z is the robot's state alone (n == nz; no obstacle rows).
@_njit(inline="always")
def _step_robot_only(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, n: int, z: np.ndarray,
                     u: np.ndarray, out: np.ndarray) -> None:
    _robot_step(code, fp, A, B, z, u, out)


@_njit(inline="always")
def _jacobians_robot_only(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, n: int, z: np.ndarray,
                          u: np.ndarray, Az: np.ndarray, Bz: np.ndarray) -> None:
    _robot_jacobians(code, fp, A, B, z, u, Az, Bz)


@_njit(inline="always")
def _measure_robot_only(code: int, ip: np.ndarray, C: np.ndarray, landmarks: np.ndarray, n: int, pr: int,
                        z: np.ndarray, out: np.ndarray) -> None:
    _robot_measure(code, ip, C, landmarks, z, out)


@_njit(inline="always")
def _measure_jacobian_robot_only(code: int, ip: np.ndarray, C: np.ndarray, landmarks: np.ndarray, n: int,
                                 pr: int, z: np.ndarray, out: np.ndarray) -> None:
    _robot_measure_jacobian(code, ip, C, landmarks, z, out)


_policy = _inline(nl.policy_into, wrap_angle=_wrap, _clip=_inline(nl._clip))
_ekf_robot_only = _inline(
    online.ekf_step_into,
    env_step=_step_robot_only, env_jacobians=_jacobians_robot_only, env_measure=_measure_robot_only,
    env_measure_jacobian=_measure_jacobian_robot_only, mm_into=_inline(nl.mm_into),
    mmt_into=_inline(nl.mmt_into), _chol_inplace=_inline(nl._chol_inplace),
    _chol_apply=_inline(nl._chol_apply), _symmetrise=_inline(online._symmetrise),
    _add_into=_inline(online._add_into), wrap_angle=_wrap,
)


@_njit(cache=True, nogil=True, _nrt=False)
def _start_rollout(r: int, Z0: np.ndarray, zh0: np.ndarray, S0: np.ndarray, z: np.ndarray, zh: np.ndarray,
                   S: np.ndarray, Zs: np.ndarray, Zhs: np.ndarray) -> None:
    """Rollout ``r``'s start into its scratch (``z = Z0[:, r]``, ``zh = zh0``, ``S = S0``), recorded
    as step 0 of ``Zs``/``Zhs`` (a leaf: plain loops)."""
    nz = z.shape[0]
    for j in range(nz):
        z[j] = Z0[j, r]
        zh[j] = zh0[j]
        for i in range(nz):
            S[j, i] = S0[j, i]
    _record_step(0, r, z, zh, Zs, Zhs)


@_njit(cache=True, nogil=True, _nrt=False)
def _record_step(t: int, r: int, z: np.ndarray, zh: np.ndarray, Zs: np.ndarray, Zhs: np.ndarray) -> None:
    """``Zs[t, :, r] = z`` and ``Zhs[t, r] = zh`` (the outputs' layouts, in plain loops)."""
    for j in range(z.shape[0]):
        Zs[t, j, r] = z[j]
        Zhs[t, r, j] = zh[j]


@_njit(cache=True, nogil=True, _nrt=False)
def _fly_rollout_robot(r: int, code: int, fp: np.ndarray, ip: np.ndarray, A: np.ndarray, B: np.ndarray,
                       C: np.ndarray, landmarks: np.ndarray, n: int, pr: int, GWG: np.ndarray,
                       HVH: np.ndarray, ulo: np.ndarray, uhi: np.ndarray, ang_z: np.ndarray,
                       ang_y: np.ndarray, zbar: np.ndarray, ubar: np.ndarray, K: np.ndarray,
                       Z0: np.ndarray, zh0: np.ndarray, S0: np.ndarray, W: np.ndarray, V: np.ndarray,
                       Zs: np.ndarray, Zhs: np.ndarray, work: online.EkfWork, z: np.ndarray,
                       zh: np.ndarray, S: np.ndarray, L: np.ndarray, u: np.ndarray, nxt: np.ndarray,
                       y: np.ndarray) -> None:
    """Rollout ``r`` of :func:`fly_chunk` through every step when Z is the robot's state alone: a
    numba leaf (no runtime, so no reference counting of the views and the scratch tuple, which
    numba did not prune in the prange loop), on the caller's scratch
    (``work``: :func:`~ofdr.belief.online.ekf_work`'s; ``z, zh, S, L, u, nxt, y`` shapes (nz,),
    (nz,), (nz, nz), (nz, p), (m,), (nz,), (p,)). The arithmetic of the loop in :func:`fly_chunk`
    (the robot's functions and the EKF inlined)."""
    nz = z.shape[0]
    N = ubar.shape[0]
    p = y.shape[0]
    _start_rollout(r, Z0, zh0, S0, z, zh, S, Zs, Zhs)
    for t in range(N):
        _policy(zbar[t], ubar[t], K[t], ulo, uhi, ang_z, zh, u)
        _step_robot_only(code, fp, A, B, n, z, u, nxt)
        for j in range(nz):
            z[j] = nxt[j] + W[t, j, r]
        _measure_robot_only(code, ip, C, landmarks, n, pr, z, y)
        for i in range(p):
            y[i] += V[t, i, r]
        _ekf_robot_only(code, fp, ip, A, B, C, landmarks, n, pr, GWG, HVH, ang_y, zh, S, u, y, True,
                        work, zh, S, L)
        _record_step(t + 1, r, z, zh, Zs, Zhs)


@_njit(cache=True, nogil=True, _nrt=False)
def _fly_lanes_robot(r0: int, code: int, fp: np.ndarray, ip: np.ndarray, A: np.ndarray, B: np.ndarray,
                     C: np.ndarray, landmarks: np.ndarray, n: int, pr: int, GWG: np.ndarray, HVH: np.ndarray,
                     hdiag: bool, ulo: np.ndarray, uhi: np.ndarray, ang_z: np.ndarray, ang_y: np.ndarray,
                     zbar: np.ndarray, ubar: np.ndarray, K: np.ndarray, Z0: np.ndarray, zh0: np.ndarray,
                     S0: np.ndarray, W: np.ndarray, V: np.ndarray, Zs: np.ndarray, Zhs: np.ndarray,
                     lane: tuple[np.ndarray, ...], work: tuple[np.ndarray, ...]) -> None:
    """Rollouts ``r0 .. r0 + LANES − 1`` of :func:`fly_chunk` (those below ``R``) through every step
    side by side (:mod:`ofdr.montecarlo.lanes`), robot state alone, nonlinear sensors: per lane
    the policy, the truth, the sensors and the Jacobians (the robot's scalar kernels, inlined),
    then the filter's covariances of all lanes at once (:func:`~ofdr.montecarlo.lanes.lane_update`).
    A numba leaf on the caller's scratch (``lane``: :func:`_lane_scratch`'s, ``work``:
    :func:`~ofdr.montecarlo.lanes.lane_work`'s). Each lane's arithmetic is that of
    :func:`_fly_rollout_robot` to the bit."""
    z, zh, u, y, xp, yp, nxt, Azl, Bzl, Czl, innov, S, Az, Cz, Lg = lane
    nb, nz = z.shape
    N = ubar.shape[0]
    p = y.shape[1]
    R = Z0.shape[1]
    nc = 3 if nz > 3 else nz  # the nonlinear sensors' Jacobian has columns for (px, py, θ) only
    for i in range(p):
        for j in range(nz):
            Czl[i, j] = 0.0
    for b in range(nb):
        r = r0 + b if r0 + b < R else r0  # lanes past the last rollout fly a copy of the first
        for j in range(nz):
            z[b, j] = Z0[j, r]
            zh[b, j] = zh0[j]
            for i in range(nz):
                S[j, i, b] = S0[j, i]
        for i in range(p):
            for j in range(nz):
                Cz[i, j, b] = 0.0
        if r0 + b < R:
            _record_step(0, r, z[b], zh[b], Zs, Zhs)
    for t in range(N):
        for b in range(nb):
            r = r0 + b if r0 + b < R else r0
            zb, zhb, ub, yb = z[b], zh[b], u[b], y[b]
            _policy(zbar[t], ubar[t], K[t], ulo, uhi, ang_z, zhb, ub)
            _step_robot_only(code, fp, A, B, n, zb, ub, nxt)
            for j in range(nz):
                zb[j] = nxt[j] + W[t, j, r]
            _measure_robot_only(code, ip, C, landmarks, n, pr, zb, yb)
            for i in range(p):
                yb[i] += V[t, i, r]
            lanes.step_jacobian(code, fp, A, B, zhb, ub, xp[b], Azl, Bzl)
            lanes.measure_jacobian(ip, landmarks, xp[b], yp[b], Czl)
            for i in range(nz):
                for j in range(nz):
                    Az[i, j, b] = Azl[i, j]
            for i in range(p):
                for j in range(nc):
                    Cz[i, j, b] = Czl[i, j]
        lanes.lane_update(nc, GWG, HVH, hdiag, S, Az, Cz, Lg, work)
        for b in range(nb):
            for i in range(p):
                d = y[b, i] - yp[b, i]
                innov[i] = _wrap(d) if ang_y[i] else d
            for j in range(nz):
                acc = xp[b, j]
                for i in range(p):
                    acc += Lg[j, i, b] * innov[i]
                zh[b, j] = acc
            if r0 + b < R:
                _record_step(t + 1, r0 + b, z[b], zh[b], Zs, Zhs)


@_njit(inline="always")
def _lane_scratch(nz: int, p: int, m: int) -> tuple[np.ndarray, ...]:
    """Scratch of :func:`_fly_lanes_robot`: per lane ``z, ẑ, u, y, x̂⁻, ŷ`` (LANES, ·), one lane's
    ``F(z, u)``, ``Ã``, ``B̃``, ``C̃`` and innovation, and the lanes' ``S``, ``Ã``, ``C̃``, ``L``."""
    B = lanes.LANES
    return (np.empty((B, nz)), np.empty((B, nz)), np.empty((B, m)), np.empty((B, p)), np.empty((B, nz)),
            np.empty((B, p)), np.empty(nz), np.empty((nz, nz)), np.empty((nz, m)), np.empty((p, nz)),
            np.empty(p), np.empty((nz, nz, B)), np.empty((nz, nz, B)), np.empty((p, nz, B)),
            np.empty((nz, p, B)))


@_njit(cache=True, nogil=True, parallel=True)
def fly_chunk(code: int, fp: np.ndarray, ip: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray,
              landmarks: np.ndarray, n: int, pr: int, GWG: np.ndarray, HVH: np.ndarray, ulo: np.ndarray,
              uhi: np.ndarray, ang_z: np.ndarray, ang_y: np.ndarray, zbar: np.ndarray,
              ubar: np.ndarray, K: np.ndarray, Z0: np.ndarray, zh0: np.ndarray, S0: np.ndarray, W: np.ndarray,
              V: np.ndarray, Zs: np.ndarray, Zhs: np.ndarray, done: np.ndarray,
              in_lanes: bool = True) -> None:
    """Fly rollouts of the nonlinear closed loop with the EKF through every step, in place, on
    numba's threads (:func:`_fly_ukf` flies the UKF's).

    Parameters
    ----------
    code, fp, ip, A, B, C, landmarks, n, pr, GWG, HVH, ulo, uhi, ang_z, ang_y
        The model as :class:`~ofdr.belief.nonlinear.KernelModel` packs it.
    zbar : numpy.ndarray, shape (N + 1, nz)
    ubar : numpy.ndarray, shape (N, m)
    K : numpy.ndarray, shape (N, m, nz)
        The policy ``u_t = sat(ū_t + K_t (ẑ_t − z̄_t))``.
    Z0 : numpy.ndarray, shape (nz, R)
        True initial states.
    zh0 : numpy.ndarray, shape (nz,)
    S0 : numpy.ndarray, shape (nz, nz)
        The initial estimate and its error covariance (every rollout's).
    W : numpy.ndarray, shape (N, nz, R)
        Process noise as it enters the state, ``G w_t``.
    V : numpy.ndarray, shape (N, p, R)
        Measurement noise as it enters, ``H v_{t+1}``.
    Zs : numpy.ndarray, shape (N + 1, nz, R)
    Zhs : numpy.ndarray, shape (N + 1, R, nz)
        Written: true states and estimates at steps ``0..N`` (the layouts the flight pieces
        return; see :func:`fly`).
    done : numpy.ndarray of bool, shape (R,)
        Written: True for every rollout flown to the end (a guard: an error inside numba's
        threads would end a thread's share of the loop without reaching the caller).
    in_lanes : bool
        With the robot's state alone, fly :data:`~ofdr.montecarlo.lanes.LANES` rollouts side by
        side (:func:`_fly_lanes_robot`, the same flights to the bit, about 1.8x faster on the car);
        False: one at a time (:func:`_fly_rollout_robot`, for comparison).

    Raises
    ------
    ValueError
        A robot code outside :data:`~ofdr.problem.robots.kernels.CODES`.
    """
    nz, R = Z0.shape
    N, m = ubar.shape
    p = C.shape[0]
    _check_code(code)  # here, not in the loop: a raise in it would make numba run the loop serially
    robot_only = n == nz and code != robots.LINEAR
    if robot_only and in_lanes:
        hdiag = True  # HVH diagonal: L HVH one product per entry (lanes.lane_update)
        for i in range(p):
            for j in range(p):
                if i != j and HVH[i, j] != 0.0:
                    hdiag = False
        nb = lanes.LANES
        for g in numba.prange((R + nb - 1) // nb):
            for b in range(nb):
                if g * nb + b < R:
                    done[g * nb + b] = False
            lane = _lane_scratch(nz, p, m)
            work = lanes.lane_work(nz, p)
            _fly_lanes_robot(g * nb, code, fp, ip, A, B, C, landmarks, n, pr, GWG, HVH, hdiag, ulo, uhi,
                             ang_z, ang_y, zbar, ubar, K, Z0, zh0, S0, W, V, Zs, Zhs, lane, work)
            for b in range(nb):
                if g * nb + b < R:
                    done[g * nb + b] = True
        return
    # The EKF on numba's threads. Nothing in this loop raises (a raise would make numba run it
    # serially, and an error inside numba's threads is not passed on: it ends the thread's share of
    # the loop and leaves numba's error state set for later calls).
    for r in numba.prange(R):
        done[r] = False
        # Scratch once per rollout (allocated here, in numba's runtime); the steps run in a leaf.
        work = online.ekf_work(nz, p, m)
        z = np.empty(nz)
        zh = np.empty(nz)
        S = np.empty((nz, nz))
        L = np.empty((nz, p))
        u = np.empty(m)
        nxt = np.empty(nz)
        y = np.empty(p)
        if robot_only:
            _fly_rollout_robot(r, code, fp, ip, A, B, C, landmarks, n, pr, GWG, HVH, ulo, uhi, ang_z, ang_y,
                               zbar, ubar, K, Z0, zh0, S0, W, V, Zs, Zhs, work, z, zh, S, L, u, nxt, y)
        else:
            _start_rollout(r, Z0, zh0, S0, z, zh, S, Zs, Zhs)
            for t in range(N):
                # The same policy, truth and measurement as the leaf's and the UKF's loop below (kept
                # written out: a helper inlined here costs numba's reference counting of its arguments).
                _policy(zbar[t], ubar[t], K[t], ulo, uhi, ang_z, zh, u)
                nl.env_step(code, fp, A, B, n, z, u, nxt)
                for j in range(nz):
                    z[j] = nxt[j] + W[t, j, r]
                nl.env_measure(code, ip, C, landmarks, n, pr, z, y)
                for i in range(p):
                    y[i] += V[t, i, r]
                online.ekf_step_into(code, fp, ip, A, B, C, landmarks, n, pr, GWG, HVH, ang_y, zh, S, u, y,
                                     True, work, zh, S, L)
                _record_step(t + 1, r, z, zh, Zs, Zhs)
        done[r] = True


@_njit()
def _check_code(code: int) -> None:
    """Raise ValueError unless ``code`` is a robot code the kernels know (:func:`known_code
    <ofdr.problem.robots.kernels.known_code>`)."""
    if not kernels.known_code(code):
        raise ValueError("fly_chunk: unknown robot code (add the model to ofdr.problem.robots.kernels)")


@_njit(cache=True, nogil=True)
def _fly_ukf(code: int, fp: np.ndarray, ip: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray,
             landmarks: np.ndarray, n: int, pr: int, GWG: np.ndarray, HVH: np.ndarray, ulo: np.ndarray,
             uhi: np.ndarray, ang_z: np.ndarray, ang_y: np.ndarray, robot_only: bool, zbar: np.ndarray,
             ubar: np.ndarray, K: np.ndarray, Z0: np.ndarray, zh0: np.ndarray, S0: np.ndarray, W: np.ndarray,
             V: np.ndarray, Zs: np.ndarray, Zhs: np.ndarray, done: np.ndarray) -> None:
    """:func:`fly_chunk` with the UKF (its arguments; ``robot_only``: Z is the robot's state alone):
    every rollout in turn, compiled without ``parallel`` — the UKF's fallback to numpy's
    factorisations (a covariance that is not positive definite) raises, and the error must reach
    the caller (numba's threads swallow it); and in a parallel function
    its array expressions (``S[:, :] = Snew``) each became a parallel region launched every step,
    ten times the flight pieces' time."""
    _check_code(code)
    nz, R = Z0.shape
    N, m = ubar.shape
    p = C.shape[0]
    lam = nl.ukf_weights(nz)[0]
    Wu = nl.ukf_work(nz, p)
    for r in range(R):
        z = np.empty(nz)
        zh = np.empty(nz)
        S = np.empty((nz, nz))
        u = np.empty(m)
        nxt = np.empty(nz)
        y = np.empty(p)
        innov = np.empty(p)
        _start_rollout(r, Z0, zh0, S0, z, zh, S, Zs, Zhs)
        for t in range(N):
            _policy(zbar[t], ubar[t], K[t], ulo, uhi, ang_z, zh, u)
            if robot_only:
                _step_robot_only(code, fp, A, B, n, z, u, nxt)
            else:
                nl.env_step(code, fp, A, B, n, z, u, nxt)
            for j in range(nz):
                z[j] = nxt[j] + W[t, j, r]
            if robot_only:
                _measure_robot_only(code, ip, C, landmarks, n, pr, z, y)
            else:
                nl.env_measure(code, ip, C, landmarks, n, pr, z, y)
            for i in range(p):
                y[i] += V[t, i, r]
            # As filter_batch: the UKF step (on scratch), then the update with the wrapped innovation.
            nl.ukf_filter_step_into(code, fp, ip, A, B, C, landmarks, n, pr, GWG, HVH, zh, S, u, ang_z, ang_y,
                                    lam, Wu)
            Snew, Lu, fb, yb = Wu.S, Wu.L, Wu.fbar, Wu.ybar
            for i in range(p):
                d = y[i] - yb[i]
                innov[i] = robots.wrap_angle(d) if ang_y[i] else d
            for j in range(nz):
                acc = fb[j]
                for i in range(p):
                    acc += Lu[j, i] * innov[i]
                zh[j] = acc
            S[:, :] = Snew
            _record_step(t + 1, r, z, zh, Zs, Zhs)
        done[r] = True


#: numba's ``workqueue`` threading layer (the fallback when neither OpenMP nor TBB loads) must not be
#: entered by two threads at once; ofdr's own calls are serialised here.
_LAUNCH = threading.Lock()


def fly(km: nl.KernelModel, ukf: bool, zbar: np.ndarray, ubar: np.ndarray, K: np.ndarray, Z0: np.ndarray,
        zh0: np.ndarray, S0: np.ndarray, W: np.ndarray, V: np.ndarray,
        n_threads: int | None = None, in_lanes: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """True states and estimates of ``R`` rollouts at every step (:func:`fly_chunk`).

    Parameters
    ----------
    km : KernelModel
    ukf : bool
    zbar, ubar, K : numpy.ndarray, shapes (N + 1, nz), (N, m), (N, m, nz)
    Z0 : numpy.ndarray, shape (nz, R)
    zh0 : numpy.ndarray, shape (nz,)
    S0 : numpy.ndarray, shape (nz, nz)
    W : numpy.ndarray, shape (N, nz, R)
    V : numpy.ndarray, shape (N, p, R)
    n_threads : int, optional
        numba threads to split the rollouts over (default: numba's, the CPUs; the result does not
        depend on it).
    in_lanes : bool
        See :func:`fly_chunk` (the same flights either way).

    Returns
    -------
    Zs : numpy.ndarray, shape (N + 1, nz, R)
        True states: ``Zs[t]`` is row-major, as the pieces' truth.
    Zhs : numpy.ndarray, shape (N + 1, nz, R)
        Estimates: ``Zhs[t]`` is a transposed view of a row-major (R, nz) array, as the pieces'
        filter returns it (numpy's sums over rollouts then add in the same order).

    Raises
    ------
    ValueError
        A robot code outside :data:`~ofdr.problem.robots.kernels.CODES`.
    numpy.linalg.LinAlgError
        The UKF's factorisation of a covariance gone NaN or indefinite (as the flight pieces).
    """
    c = np.ascontiguousarray
    nz, R = Z0.shape
    N = ubar.shape[0]
    Zs = np.empty((N + 1, nz, R))
    Zhs = np.empty((N + 1, R, nz))
    done = np.zeros(R, dtype=bool)
    args: tuple[Any, ...]
    model = (km.code, km.fp, km.ip, km.A, km.B, km.C, km.landmarks, km.n, km.pr, km.GWG, km.HVH, km.ulo,
             km.uhi, km.ang_z, km.ang_y)
    flight = (c(zbar, dtype=float), c(ubar, dtype=float), c(K, dtype=float),
              *(c(a, dtype=float) for a in (Z0, zh0, S0, W, V)), Zs, Zhs, done)
    if ukf:
        robot_only = km.n == nz and km.code != robots.LINEAR
        _fly_ukf(*model, robot_only, *flight)
        return Zs, Zhs.transpose(0, 2, 1)
    args = (*model, *flight, in_lanes)
    with _LAUNCH:
        before = numba.get_num_threads()
        most = int(numba.config.NUMBA_NUM_THREADS)
        numba.set_num_threads(max(1, min(n_threads or most, most)))
        try:
            # Small shares of the loop handed out as threads free up (numba's default is one equal
            # share per thread: on a shared machine the slower thread then finishes alone).
            chunksize = numba.set_parallel_chunksize(4)
            try:
                fly_chunk(*args)
            finally:
                numba.set_parallel_chunksize(chunksize)
        finally:
            numba.set_num_threads(before)
    if not done.all():
        _raise_as_the_pieces(km, ukf, zbar, ubar, K, Z0, zh0, S0, W, V, int(np.argmin(done)))
    return Zs, Zhs.transpose(0, 2, 1)


def _raise_as_the_pieces(km: nl.KernelModel, ukf: bool, zbar: np.ndarray, ubar: np.ndarray, K: np.ndarray,
                         Z0: np.ndarray, zh0: np.ndarray, S0: np.ndarray, W: np.ndarray, V: np.ndarray,
                         r: int) -> None:
    """Raise the error that stopped rollout ``r`` of :func:`fly_chunk` (the first not flown to the
    end: the first that failed, as a serial loop would meet it).

    numba's threads do not pass an error on, so the rollout is flown again step by step by the
    flight kernels (:meth:`~ofdr.belief.nonlinear.KernelModel.fly`, the same arithmetic to the
    bit), outside the threads, where the error propagates.

    Raises
    ------
    Exception
        The error of that flight (``numpy.linalg.LinAlgError`` from the UKF's factorisations).
    RuntimeError
        If the flight kernels fly the rollout to the end.
    """
    # Copies: the flight kernels update Z, Zh and S in place.
    Z, Zh, S = (np.array(a, dtype=float, order="C")
                for a in (Z0[:, r][None], np.asarray(zh0)[None], S0[None]))
    for t in range(ubar.shape[0]):
        km.fly(bool(ukf), zbar[t], ubar[t], K[t], Z, Zh, S, W[t, :, r][None], V[t, :, r][None])
    raise RuntimeError(f"rollouts.fly: rollout {r} stopped in the compiled loop, but the flight kernels "
                       "fly it to the end")
