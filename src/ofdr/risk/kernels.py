"""Optional compiled (numba) kernel for the edge check.

The numpy implementation in :mod:`ofdr.risk` is the reference; this kernel computes the same
check in one pass of plain loops, which removes the numpy call overhead that dominates small
batches. It is used when numba is installed (``pip install 'ofdr[fast]'``) and the option
``kernel`` is ``auto`` or ``numba``; the tests compare both implementations.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from ofdr.risk._jit import HAVE_NUMBA, njit, njit_inline, njit_leaf
from ofdr.risk.bounds import allocated_scalar, step_ok_scalar
from ofdr.risk.union.screen import anchor_bound_n, obstacle_bounds_n

__all__ = ["HAVE_NUMBA", "CheckProblem", "check_kernel", "path_length_kernel"]


class CheckProblem(NamedTuple):
    """What the edge-check kernel needs besides the edges: faces, workspace and the risk rule.

    Face arrays are face-major (column ``f * n_obs + i``) as in :class:`ofdr.risk.checker.RiskChecker`.
    """

    rows: np.ndarray
    """``(nz, F * n_obs)``: face value ``s = Zᵀ rows − offsets``."""
    offsets: np.ndarray
    """``(F * n_obs,)``."""
    ws_normals: np.ndarray
    """``(K, 2)`` workspace half-spaces: inside ⇔ ``normals @ p <= offsets``."""
    ws_offsets: np.ndarray
    pos0: int
    pos1: int
    mode: int
    """:data:`ofdr.risk.bounds.MODE_CODE`."""
    allocation: int
    """:data:`ofdr.risk.bounds.ALLOCATION_CODE`."""
    alpha: float
    limit: float
    """:func:`ofdr.risk.bounds.obstacle_limit`."""
    kappa_limit: float
    """Tightening factor of ``limit``."""
    n_obs: int
    n_faces: int
    ws_tol: float
    sd_rows: np.ndarray
    """``(nz, n_sd)`` the distinct face rows whose deviations the σ tables hold
    (:class:`ofdr.risk.checker.FaceStatistics`)."""
    sd_col: np.ndarray
    """``(F * n_obs,)`` int64: the σ tables' column of each face-major face."""
    cull: bool = False
    """Leave out obstacles far from each step (:mod:`ofdr.risk.culling`; axis-aligned boxes only)."""
    cull_r: float = 0.0
    """Half-widths of a step's box in standard deviations of x and y (0 for ``det``)."""
    tail: float = 0.0
    """The bound a left-out obstacle gets (at least its face bound: a box beyond ``cull_r`` σ)."""
    bbox: np.ndarray = np.zeros((1, 4))
    """``(n_obs, 4)`` each obstacle's ``(xmin, xmax, ymin, ymax)``."""
    sx_col: int = 0
    """Column of the σ tables holding the position's x deviation (a box's right face), and y's."""
    sy_col: int = 0


@njit
def _far(problem: CheckProblem | UnionProblem, i: int, x0: float, x1: float, y0: float, y1: float) -> bool:
    """Whether obstacle ``i``'s bounding box misses the box ``[x0, x1] × [y0, y1]``."""
    bb = problem.bbox
    return bb[i, 0] > x1 or bb[i, 1] < x0 or bb[i, 2] > y1 or bb[i, 3] < y0  # type: ignore[no-any-return, unused-ignore]  # numpy indexing is Any


@njit
def _ndtri(p: float) -> float:
    """Inverse standard normal CDF: Acklam's rational approximation refined by Newton steps.

    The refinement works on the lower tail (``p <= 0.5``), where ``Φ`` has full relative
    precision; the upper tail is taken by symmetry.
    """
    if p > 0.5:
        return -_ndtri(1.0 - p)
    a = (-3.969683028665376e01, 2.209460984245205e02, -2.759285104469687e02,
         1.383577518672690e02, -3.066479806614716e01, 2.506628277459239e00)
    b = (-5.447609879822406e01, 1.615858368580409e02, -1.556989798598866e02,
         6.680131188771972e01, -1.328068155288572e01)
    c = (-7.784894002430293e-03, -3.223964580411365e-01, -2.400758277161838e00,
         -2.549732539343734e00, 4.374664141464968e00, 2.938163982698783e00)
    d = (7.784695709041462e-03, 3.224671290700398e-01, 2.445134137142996e00,
         3.754408661907416e00)
    if p <= 0.0:
        return -math.inf
    if p >= 1.0:
        return math.inf
    if p < 0.02425:
        q = math.sqrt(-2.0 * math.log(p))
        x = (((((c[0] * q + c[1]) * q + c[2]) * q + c[3]) * q + c[4]) * q + c[5]) / (
            (((d[0] * q + d[1]) * q + d[2]) * q + d[3]) * q + 1.0)
    elif p <= 1.0 - 0.02425:
        q = p - 0.5
        r = q * q
        x = (((((a[0] * r + a[1]) * r + a[2]) * r + a[3]) * r + a[4]) * r + a[5]) * q / (
            ((((b[0] * r + b[1]) * r + b[2]) * r + b[3]) * r + b[4]) * r + 1.0)
    else:
        q = math.sqrt(-2.0 * math.log(1.0 - p))
        x = -(((((c[0] * q + c[1]) * q + c[2]) * q + c[3]) * q + c[4]) * q + c[5]) / (
            (((d[0] * q + d[1]) * q + d[2]) * q + d[3]) * q + 1.0)
    for _ in range(1):  # one Newton step on Φ(x) = p: Acklam (~1e-9) -> machine precision
        e = 0.5 * math.erfc(-x / math.sqrt(2.0)) - p
        x -= e * math.sqrt(2.0 * math.pi) * math.exp(0.5 * x * x)
    return x


@njit
def _kappa(mode: int, a: float) -> float:
    if mode == 0:
        return 0.0
    if mode == 1:
        return -_ndtri(a)
    return math.sqrt((1.0 - a) / a)


@njit
def _outside_workspace(px: float, py: float, ws_normals: np.ndarray, ws_offsets: np.ndarray,
                       ws_tol: float) -> bool:
    """Whether the point ``(px, py)`` violates a workspace half-space by more than ``ws_tol``."""
    for k in range(ws_offsets.shape[0]):
        if ws_normals[k, 0] * px + ws_normals[k, 1] * py - ws_offsets[k] > ws_tol:
            return True
    return False


@njit
def check_edge(means: np.ndarray, keys: np.ndarray, sd: np.ndarray, inv_sd: np.ndarray, problem: CheckProblem,
               risk: np.ndarray, step_ok: np.ndarray, segment_ok: np.ndarray, s: np.ndarray,
               kap: np.ndarray) -> tuple[bool, bool]:
    """The face-bound check of one edge, written into the given rows (see :func:`check_kernel`).

    Parameters
    ----------
    means : numpy.ndarray, shape (T1, nz)
    keys : numpy.ndarray of int64, shape (T1,)
    sd, inv_sd : numpy.ndarray, shape (n_keys, n_sd)
        Face standard deviations per key and distinct face row (``problem.sd_col`` maps a face
        to its column), and their inverses.
    problem : CheckProblem
    risk : numpy.ndarray, shape (T1, n_obs)
        Output: every obstacle's bound at every step.
    step_ok : numpy.ndarray of bool, shape (T1,)
        Output.
    segment_ok : numpy.ndarray of bool, shape (T1 - 1,)
        Output (all True unless every step passes and the edge stays in the workspace).
    s, kap : numpy.ndarray, shapes (T1, F * n_obs) and (T1, n_obs)
        Scratch.

    Returns
    -------
    (feasible, inside_ws) : (bool, bool)

    Notes
    -----
    With ``problem.cull`` (every obstacle an axis-aligned box), an obstacle whose box misses the
    box ``mean ± cull_r (σx, σy)`` of a step is not evaluated there: its x or y face is more than
    ``cull_r`` σ away, so its face bound is at most ``problem.tail``, which it is given; a segment
    tests only the obstacles meeting the box around both ends' boxes (the margins are at most
    ``cull_r`` times the larger of the two ends' σ, so the others are clear of it).
    """
    rows, offsets = problem.rows, problem.offsets
    ws_normals, ws_offsets = problem.ws_normals, problem.ws_offsets
    pos0, pos1, mode, alloc = problem.pos0, problem.pos1, problem.mode, problem.allocation
    alpha, limit, kappa_limit = problem.alpha, problem.limit, problem.kappa_limit
    n_obs, n_faces, ws_tol = problem.n_obs, problem.n_faces, problem.ws_tol
    cull, sd_col = problem.cull, problem.sd_col
    T1, nz = means.shape
    if cull:  # NaN marks a left-out obstacle's face values below: a non-finite mean is refused first
        for t in range(T1):
            for z in range(nz):
                if not math.isfinite(means[t, z]):
                    for u in range(T1):
                        step_ok[u] = False
                    for u in range(T1 - 1):
                        segment_ok[u] = False
                    return False, False
    inside_ws = True
    for t in range(T1):
        px, py = means[t, pos0], means[t, pos1]
        if _outside_workspace(px, py, ws_normals, ws_offsets, ws_tol):
            inside_ws = False
        hx = problem.cull_r * sd[keys[t], problem.sx_col]
        hy = problem.cull_r * sd[keys[t], problem.sy_col]
        for i in range(n_obs):
            # A far obstacle's face values are not needed (NaN marks them as not computed).
            if cull and _far(problem, i, px - hx, px + hx, py - hy, py + hy):
                s[t, i] = math.nan
                continue
            for f in range(n_faces):
                col = f * n_obs + i
                acc = -offsets[col]
                for z in range(nz):
                    acc += means[t, z] * rows[z, col]
                s[t, col] = acc
    for t in range(T1 - 1):
        segment_ok[t] = True
    all_ok = True
    for t in range(T1):
        tau = keys[t]
        total = 0.0
        worst = 0.0
        for i in range(n_obs):
            if cull and math.isnan(s[t, i]):
                r = problem.tail
            elif mode == 0:
                smax = -math.inf
                for f in range(n_faces):
                    v = s[t, f * n_obs + i]
                    if v > smax:
                        smax = v
                r = 1.0 if smax < 0.0 else 0.0
            else:
                dmax = -math.inf
                for f in range(n_faces):
                    col = f * n_obs + i
                    v = s[t, col] * inv_sd[tau, sd_col[col]]
                    if v > dmax:
                        dmax = v
                if mode == 2:
                    dp = dmax if dmax > 0.0 else 0.0
                    r = 1.0 / (1.0 + dp * dp)
                else:
                    r = 0.5 * math.erfc(dmax / math.sqrt(2.0))
            risk[t, i] = r
            total += r
            if r > worst:
                worst = r
        ok = step_ok_scalar(total, worst, alloc, alpha, limit)
        step_ok[t] = ok
        if not ok:
            all_ok = False
    if not (all_ok and inside_ws):
        return False, inside_ws
    # Margins per step and obstacle from the allocation (see RiskChecker._segment_hits).
    for t in range(T1):
        if alloc == 0:
            total = 0.0
            for i in range(n_obs):
                total += risk[t, i]
            for i in range(n_obs):
                a = allocated_scalar(risk[t, i], total, n_obs, alloc, alpha, limit)
                kap[t, i] = _kappa(mode, a)
        else:
            for i in range(n_obs):
                kap[t, i] = kappa_limit
    seg_all = True
    x0 = x1 = y0 = y1 = 0.0
    for t in range(T1 - 1):
        if cull:  # the box around both ends, as wide as the larger deviation (the margins' σ)
            k0, k1 = keys[t], keys[t + 1]
            hx = problem.cull_r * max(sd[k0, problem.sx_col], sd[k1, problem.sx_col])
            hy = problem.cull_r * max(sd[k0, problem.sy_col], sd[k1, problem.sy_col])
            x0 = min(means[t, pos0], means[t + 1, pos0]) - hx
            x1 = max(means[t, pos0], means[t + 1, pos0]) + hx
            y0 = min(means[t, pos1], means[t + 1, pos1]) - hy
            y1 = max(means[t, pos1], means[t + 1, pos1]) + hy
        hit_any = False
        for i in range(n_obs):
            if cull:
                if _far(problem, i, x0, x1, y0, y1):
                    continue
                for u in (t, t + 1):  # face values of a step where this obstacle was left out
                    if math.isnan(s[u, i]):
                        for f in range(n_faces):
                            col = f * n_obs + i
                            acc = -offsets[col]
                            for z in range(nz):
                                acc += means[u, z] * rows[z, col]
                            s[u, col] = acc
            clear = False
            for f in range(n_faces):
                col = f * n_obs + i
                m0 = kap[t, i] * sd[keys[t], sd_col[col]]
                m1 = kap[t + 1, i] * sd[keys[t + 1], sd_col[col]]
                m = m0 if m0 > m1 else m1
                if s[t, col] >= m and s[t + 1, col] >= m:
                    clear = True
                    break
            if clear:
                continue
            lo, hi, flat_ok = 0.0, 1.0, True
            for f in range(n_faces):
                col = f * n_obs + i
                m0 = kap[t, i] * sd[keys[t], sd_col[col]]
                m1 = kap[t + 1, i] * sd[keys[t + 1], sd_col[col]]
                m = m0 if m0 > m1 else m1
                ds = s[t + 1, col] - s[t, col]
                gap = m - s[t, col]
                if ds > 0.0:
                    hi = min(hi, gap / ds)
                elif ds < 0.0:
                    lo = max(lo, gap / ds)
                elif not gap > 0.0:
                    flat_ok = False
            if flat_ok and lo < hi:
                hit_any = True
                break
        if hit_any:
            segment_ok[t] = False
            seg_all = False
    return seg_all, inside_ws


@njit
def check_kernel(means: np.ndarray, keys: np.ndarray, sd: np.ndarray, inv_sd: np.ndarray,
                 problem: CheckProblem) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The edge check of :meth:`ofdr.risk.checker.RiskChecker.check` (face bound) in loops.

    Parameters
    ----------
    means : numpy.ndarray, shape (N, T1, nz)
    keys : numpy.ndarray of int64, shape (N, T1)
        Store keys of each step's covariances (rows of ``sd``).
    sd, inv_sd : numpy.ndarray, shape (n_keys, n_sd)
        Face standard deviations per key and distinct face row, and their inverses
        (:class:`ofdr.risk.checker.FaceStatistics`).
    problem : CheckProblem

    Returns
    -------
    ``(feasible (N,), risk (N, T1, n_obs), step_ok (N, T1), segment_ok (N, T1 - 1), inside_ws (N,))``
    """
    N, T1, nz = means.shape
    n_obs = problem.n_obs
    feasible = np.zeros(N, np.bool_)
    risk = np.zeros((N, T1, n_obs))
    step_ok = np.ones((N, T1), np.bool_)
    segment_ok = np.ones((N, T1 - 1), np.bool_)
    inside_ws = np.ones(N, np.bool_)
    s = np.empty((T1, n_obs * problem.n_faces))
    kap = np.empty((T1, n_obs))
    for n in range(N):
        feasible[n], inside_ws[n] = check_edge(means[n], keys[n], sd, inv_sd, problem, risk[n],
                                               step_ok[n], segment_ok[n], s, kap)
    return feasible, risk, step_ok, segment_ok, inside_ws


@njit
def path_length_kernel(means: np.ndarray, pos0: int, pos1: int) -> np.ndarray:
    """Length of each edge's mean polyline: ``means (N, T1, nz) -> (N,)``."""
    N, T1, _ = means.shape
    out = np.zeros(N)
    for n in range(N):
        acc = 0.0
        for t in range(T1 - 1):
            dx = means[n, t + 1, pos0] - means[n, t, pos0]
            dy = means[n, t + 1, pos1] - means[n, t, pos1]
            acc += math.sqrt(dx * dx + dy * dy)
        out[n] = acc
    return out


# --------------------------------------------------------------------------- union bound
#: How each step's union risk was decided (``EdgeCheck.step_method``); see :mod:`ofdr.risk.union`.
UNION_METHODS = ("summed", "slab", "cheap", "sdp", "single", "inside", "undecided", "certificate",
                 "pending")
M_SUMMED, M_SLAB, M_CHEAP, M_SDP, M_SINGLE, M_INSIDE, M_UNDECIDED, M_CERTIFICATE, M_PENDING = range(9)


class UnionProblem(NamedTuple):
    """What the union-bound kernel needs besides the edges (2-D relative positions per obstacle)."""

    rel: np.ndarray
    """``(n_obs, 2, nz)``: ``rel[i] @ Z`` is the position seen by obstacle (or wall) ``i``."""
    vertices: np.ndarray
    """``(n_obs, F, 2)`` polygons in those coordinates, padded by repeating the last vertex."""
    frame: np.ndarray
    """``(n_obs,)`` int64: obstacles sharing a frame share their whitening (known obstacles: 0)."""
    ws_normals: np.ndarray
    ws_offsets: np.ndarray
    pos0: int
    pos1: int
    alpha: float
    n_between: int
    """Interpolated beliefs checked between consecutive steps."""
    ws_tol: float
    jitter: float
    bbox: np.ndarray = np.zeros((1, 4))
    """``(n_obs, 4)`` each polygon's ``(xmin, xmax, ymin, ymax)`` (read only when culling)."""
    cull_r: float = 0.0
    """Culling radius ``r`` in standard deviations (0: every obstacle is checked). A known
    obstacle whose bounding box misses the box around the ``r``-σ ellipse of the position is
    left out; all of them together are charged ``tail`` (:func:`ofdr.risk.culling.cull_tail`)."""
    tail: float = 0.0
    shared: bool = False
    """Every frame-0 obstacle has the same ``rel`` (the robot's position) and so the same relative
    covariance: the screen computes them once, from obstacle ``i0`` (a map's many pieces)."""
    i0: int = 0
    urow: np.ndarray = np.zeros(1, np.int64)
    """``(n_obs,)`` int64: the row of the relative covariances (``relcov[key, urow[i]]``) obstacle
    ``i`` reads. Obstacles with the same relative rows share one (a map's pieces all see the robot's
    position: one row for all of them instead of one each); else ``urow[i] = i``."""
    rep: np.ndarray = np.zeros(1, np.int64)
    """``(n_rows,)`` int64: an obstacle of each row (the row is made from ``rel[rep[r]]``)."""
    iscr: np.ndarray = np.zeros((2, 1), np.int64)
    """``(2, n_obs)`` int64 scratch of the screens (their near obstacles and frames: an edge's
    screen allocates nothing; the kernels run one at a time)."""
    fscr: np.ndarray = np.zeros((10, 1))
    """``(10, n_obs)`` scratch: bounds, whitened distances and directions of one belief."""
    cscr: np.ndarray = np.zeros((2, 1, 5))
    """``(2, n_obs, 5)`` scratch: two steps' Marshall–Olkin certificates (union_screen_between)."""
    ccache: np.ndarray = np.zeros((1, 1, 5))
    """``(T_max, n_obs, 5)``: the last edge's steps' certificates, written by its step screen and
    read by its between-step screen if ``ctag`` says it is the same edge (a few obstacles only)."""
    bscr: np.ndarray = np.zeros(1)
    """``(n_between,)`` scratch: the interpolated beliefs' certificate bounds of one segment."""
    ctag: np.ndarray = np.zeros((1, 1))
    """``(T_max, nz + 5)``: that edge's means, keys and first relative covariance per step, and
    its step count in ``ctag[0, nz + 4]`` (0: none)."""


#: Steps per edge up to which the step screen keeps its certificates for the between-step screen.
CERT_CACHE_STEPS = 64


def union_scratch(n_obs: int, nz: int, n_between: int) -> dict[str, Any]:
    """The scratch fields of a :class:`UnionProblem` with ``n_obs`` obstacles in ``nz`` states
    and ``n_between`` interpolated beliefs per segment."""
    rows = CERT_CACHE_STEPS if n_obs <= 256 else 1
    return {"iscr": np.zeros((2, n_obs), np.int64), "fscr": np.zeros((10, n_obs)),
            "cscr": np.zeros((2, n_obs, 5)), "ccache": np.zeros((rows, n_obs, 5)),
            "bscr": np.zeros(max(n_between, 1)), "ctag": np.zeros((rows, nz + 5))}


@njit_leaf
def _same_edge(means: np.ndarray, keys: np.ndarray, relcov: np.ndarray, tag: np.ndarray) -> bool:
    """Whether ``tag`` (:attr:`UnionProblem.ctag`) records this edge: its step count, means,
    keys and each step's first relative covariance, bit for bit."""
    T1, nz = means.shape
    if T1 > tag.shape[0] or tag[0, nz + 4] != T1:
        return False
    for t in range(T1):
        for j in range(nz):
            if tag[t, j] != means[t, j]:
                return False
        kt = keys[t]
        if (tag[t, nz] != kt or tag[t, nz + 1] != relcov[kt, 0, 0, 0] or tag[t, nz + 2] != relcov[kt, 0, 1, 0]
                or tag[t, nz + 3] != relcov[kt, 0, 1, 1]):
            return False
    return True


@njit_leaf
def _tag_edge(means: np.ndarray, keys: np.ndarray, relcov: np.ndarray, tag: np.ndarray) -> None:
    T1, nz = means.shape
    for t in range(T1):
        for j in range(nz):
            tag[t, j] = means[t, j]
        kt = keys[t]
        tag[t, nz] = kt
        tag[t, nz + 1] = relcov[kt, 0, 0, 0]
        tag[t, nz + 2] = relcov[kt, 0, 1, 0]
        tag[t, nz + 3] = relcov[kt, 0, 1, 1]
    tag[0, nz + 4] = T1


@njit_inline
def _screen_belief(z: np.ndarray, c: np.ndarray, rel: np.ndarray, verts: np.ndarray, frame: np.ndarray,
                   bb: np.ndarray, cull_r: float, tail_r: float, shared: bool, i0: int, urow: np.ndarray,
                   jitter: float, alpha: float, q: np.ndarray, W: np.ndarray, rout: np.ndarray,
                   near: np.ndarray, fr: np.ndarray, r: np.ndarray, dist: np.ndarray, ux: np.ndarray,
                   uy: np.ndarray, lsc: np.ndarray, want: bool, cert: np.ndarray) -> tuple[float, int]:
    """Union screen of one belief: mean ``z (nz,)``, relative covariances ``c (n_rows, 2, 2)``
    (obstacle ``i`` reads row ``urow[i]``); the problem's fields (:class:`UnionProblem`: ``rel``,
    ``vertices``, ``frame``, ``bbox``, ``cull_r``, ``tail``, ``shared``, ``i0``, ``urow``,
    ``jitter``, ``alpha``) passed one by one.

    Writes every obstacle's bound into ``rout (n_obs,)`` and returns ``(value, method)`` with
    ``method`` one of the ``M_*`` codes. ``near``, ``fr`` (int64) and ``r``, ``dist``, ``ux``,
    ``uy`` (each ``(n_obs,)``), ``lsc (5, n_obs)`` are scratch: a belief allocates nothing. With
    ``want`` (and no culling) every obstacle's Marshall–Olkin certificate goes into ``cert
    (n_obs, 5)``, as :func:`_step_certificates` writes it (the between-step screen reuses it).
    The edge screens unpack the problem once per edge and pass its fields (a tuple of arrays
    passed per belief costs a reference count of each of its arrays).
    With culling (``cull_r > 0``) the known obstacles outside the box of the ``r``-σ
    ellipse are not screened: each gets the bound ``1 / (1 + r²)`` (its exact bound is below
    it) and together they add ``tail_r`` (the ellipse's Chebyshev tail, which bounds the
    worst-case probability of their union) to every value the step is decided by.
    """
    n_obs, F = verts.shape[0], verts.shape[1]
    nz = z.shape[0]
    far_r = 1.0 / (1.0 + cull_r * cull_r)
    # The frame-0 position, its whitening and its culling box, once (see UnionProblem.shared).
    px0 = py0 = l000 = l100 = l110 = hx0 = hy0 = 0.0
    u0 = 0
    if shared:
        u0 = urow[i0]
        for j in range(nz):
            px0 += rel[i0, 0, j] * z[j]
            py0 += rel[i0, 1, j] * z[j]
        jit = jitter * (c[u0, 0, 0] + c[u0, 1, 1]) + 1e-300
        l000 = math.sqrt(c[u0, 0, 0] + jit)
        l100 = c[u0, 1, 0] / l000
        l110 = math.sqrt(max(c[u0, 1, 1] + jit - l100 * l100, jit))
        hx0 = cull_r * math.sqrt(max(c[u0, 0, 0], 0.0))
        hy0 = cull_r * math.sqrt(max(c[u0, 1, 1], 0.0))
    k = 0
    culled = False
    for i in range(n_obs):
        fi = frame[i]
        ui = urow[i]
        mine = shared and fi == 0
        if mine:
            px, py, hx, hy = px0, py0, hx0, hy0
        else:
            px = 0.0
            py = 0.0
            for j in range(nz):
                px += rel[i, 0, j] * z[j]
                py += rel[i, 1, j] * z[j]
            hx = cull_r * math.sqrt(max(c[ui, 0, 0], 0.0))
            hy = cull_r * math.sqrt(max(c[ui, 1, 1], 0.0))
        if cull_r > 0.0 and fi == 0:
            if bb[i, 0] > px + hx or bb[i, 1] < px - hx or bb[i, 2] > py + hy or bb[i, 3] < py - hy:
                culled = True
                rout[i] = far_r
                continue
        near[k] = i
        fr[k] = fi
        if mine:
            l00, l10, l11 = l000, l100, l110
        else:
            jit = jitter * (c[ui, 0, 0] + c[ui, 1, 1]) + 1e-300
            l00 = math.sqrt(c[ui, 0, 0] + jit)
            l10 = c[ui, 1, 0] / l00
            l11 = math.sqrt(max(c[ui, 1, 1] + jit - l10 * l10, jit))
        q[k, 0] = px / l00
        q[k, 1] = (py - l10 * q[k, 0]) / l11
        if want:
            lsc[0, k], lsc[1, k], lsc[2, k], lsc[3, k], lsc[4, k] = l00, l10, l11, px, py
        for v in range(F):
            w0 = verts[i, v, 0] / l00
            W[k, v, 0] = w0
            W[k, v, 1] = (verts[i, v, 1] - l10 * w0) / l11
        k += 1
    tail = tail_r if culled else 0.0
    # The per-obstacle bounds decide most beliefs; the anchors' quadratics only the rest (the
    # same tests, in the same order, as ofdr.risk.union.union_screen_python).
    summed, largest, any_inside = obstacle_bounds_n(q, W, k, r, dist, ux, uy)
    for j in range(k):
        rout[near[j]] = r[j]
    if want:  # v = L^-T u (see _mo_certificate); d = 0: no certificate (the mean in or on it)
        for j in range(k):
            i = near[j]
            d = dist[j]
            cert[i, 0] = d
            l00, l10, l11 = lsc[0, j], lsc[1, j], lsc[2, j]
            cert[i, 1] = (ux[j] - l10 * uy[j] / l11) / l00 if d > 0.0 else 0.0
            cert[i, 2] = uy[j] / l11 if d > 0.0 else 0.0
            cert[i, 3] = lsc[3, j]
            cert[i, 4] = lsc[4, j]
    if any_inside:
        return 1.0, M_INSIDE
    if largest > alpha:
        return largest, M_SINGLE
    if summed + tail <= alpha:
        return summed + tail, M_SUMMED
    cheap, exact = anchor_bound_n(q, W, fr, k, r, dist, ux, uy)
    if exact:
        cheap = largest
    elif cheap > 1.0:
        cheap = 1.0
    cheap += tail
    if cheap > 1.0:
        cheap = 1.0
    if exact and cheap <= alpha:
        return cheap, M_SLAB
    if cheap <= alpha:
        return cheap, M_CHEAP
    return cheap, M_UNDECIDED


@njit_leaf
def union_screen_steps(means: np.ndarray, keys: np.ndarray, relcov: np.ndarray, problem: UnionProblem,
                       risk: np.ndarray, step_value: np.ndarray, step_method: np.ndarray, q: np.ndarray,
                       W: np.ndarray) -> tuple[bool, bool]:
    """Union screen of one edge's steps, written into the given rows.

    Parameters
    ----------
    means : numpy.ndarray, shape (T1, nz)
    keys : numpy.ndarray of int64, shape (T1,)
    relcov : numpy.ndarray, shape (n_keys, n_rows, 2, 2)
    problem : UnionProblem
    risk : numpy.ndarray, shape (T1, n_obs)
        Output: per-obstacle (and wall) bounds.
    step_value, step_method : numpy.ndarray, shape (T1,)
        Output: the deciding bound and its ``M_*`` code (left as they were outside the workspace).
    q, W : numpy.ndarray
        Scratch, shapes (n_obs, 2) and (n_obs, F, 2).

    Returns
    -------
    (inside_ws, refused) : (bool, bool)
        ``refused``: some step is inside an obstacle or has one obstacle's bound above α.
    """
    T1 = means.shape[0]
    rel, verts, frame, bb = problem.rel, problem.vertices, problem.frame, problem.bbox
    cull_r, tail_r, shared, i0 = problem.cull_r, problem.tail, problem.shared, problem.i0
    jitter, alpha = problem.jitter, problem.alpha
    for t in range(T1):
        if _outside_workspace(means[t, problem.pos0], means[t, problem.pos1], problem.ws_normals,
                              problem.ws_offsets, problem.ws_tol):
            return False, False
    refused = False
    iscr, fscr, ccache, ctag = problem.iscr, problem.fscr, problem.ccache, problem.ctag
    near, fr = iscr[0], iscr[1]
    r, dist, ux, uy, lsc = fscr[1], fscr[2], fscr[3], fscr[4], fscr[5:10]
    nz = means.shape[1]
    ctag[0, nz + 4] = 0.0
    want = cull_r == 0.0 and problem.n_between > 0 and T1 <= ccache.shape[0]
    for t in range(T1):
        val, meth = _screen_belief(means[t], relcov[keys[t]], rel, verts, frame, bb, cull_r, tail_r, shared,
                                   i0, problem.urow, jitter, alpha, q, W, risk[t], near, fr, r, dist, ux, uy,
                                   lsc, want, ccache[t if want else 0])
        step_value[t] = val
        step_method[t] = meth
        if meth == M_SINGLE or meth == M_INSIDE:
            refused = True
    if want:
        _tag_edge(means, keys, relcov, ctag)
    return True, refused


#: The interpolated beliefs' certificate bound (union_screen_between) decides only this far
#: (relative) below alpha: room for its rounding.
CERT_MARGIN = 1e-9


@njit_inline
def _mo_certificate(px: float, py: float, c00: float, c10: float, c11: float, verts: np.ndarray, i: int,
                    jitter: float) -> tuple[float, float, float]:
    """The Marshall–Olkin certificate of obstacle ``i`` (polygon ``verts[i]``) at a belief whose
    relative position has mean ``(px, py)`` and covariance ``[[c00, c10], [c10, c11]]``.

    With ``L`` the (jittered, as in the screen) Cholesky factor of the covariance, ``d`` the
    whitened distance from the mean to the polygon and ``u`` the unit direction to its nearest
    point, the quadratic ``q(x) = ((vᵀ(x − mean) + 1/d) / (d + 1/d))²`` with ``v = L^-T u`` is
    ``>= 0`` everywhere and ``>= 1`` on the polygon (which lies beyond ``uᵀ w >= d`` in whitened
    coordinates ``w``); its expectation is the exact bound ``1 / (1 + d²)`` at this belief and a
    valid bound at any other. Returns ``(d, v_x, v_y)``; ``d = 0`` when the mean is in (or on)
    the polygon (no certificate).
    """
    F = verts.shape[1]
    jit = jitter * (c00 + c11) + 1e-300
    l00 = math.sqrt(c00 + jit)
    i00 = 1.0 / l00
    l10 = c10 * i00
    l11 = math.sqrt(max(c11 + jit - l10 * l10, jit))
    i11 = 1.0 / l11
    # whitened coordinates relative to the mean: w = L^-1 (x - mean), the mean at 0
    best = math.inf
    nx = ny = 0.0
    pos = neg = False
    area2 = 0.0
    w0x = (verts[i, 0, 0] - px) * i00
    w0y = (verts[i, 0, 1] - py - l10 * w0x) * i11
    ax, ay = w0x, w0y
    for v in range(F):
        if v + 1 < F:
            bx = (verts[i, v + 1, 0] - px) * i00
            by = (verts[i, v + 1, 1] - py - l10 * bx) * i11
        else:
            bx, by = w0x, w0y
        ex = bx - ax
        ey = by - ay
        ll = ex * ex + ey * ey
        t = 0.0
        if ll > 0.0:
            t = -(ax * ex + ay * ey) / ll
            if t < 0.0:
                t = 0.0
            elif t > 1.0:
                t = 1.0
        cx = ax + t * ex
        cy = ay + t * ey
        dd = cx * cx + cy * cy
        if dd < best:
            best = dd
            nx = cx
            ny = cy
        cr = ey * ax - ex * ay
        if cr > 0.0:
            pos = True
        elif cr < 0.0:
            neg = True
        area2 += ax * by - bx * ay
        ax, ay = bx, by
    if (area2 != 0.0 and not (pos and neg)) or not best > 0.0:
        return 0.0, 0.0, 0.0
    d = math.sqrt(best)
    ux = nx / d
    uy = ny / d
    return d, (ux - l10 * uy * i11) * i00, uy * i11


@njit_inline
def _step_certificates(means: np.ndarray, keys: np.ndarray, relcov: np.ndarray, urow: np.ndarray,
                       rel: np.ndarray, verts: np.ndarray, jitter: float, t: int, out: np.ndarray) -> None:
    """Step ``t``'s certificate of every obstacle into ``out (n_obs, 5)``: ``(d, v_x, v_y)`` of
    :func:`_mo_certificate` and the relative mean (obstacle ``i``'s covariance ``relcov[·, urow[i]]``)."""
    nz = means.shape[1]
    kt = keys[t]
    for i in range(out.shape[0]):
        px = 0.0
        py = 0.0
        for j in range(nz):
            px += rel[i, 0, j] * means[t, j]
            py += rel[i, 1, j] * means[t, j]
        out[i, 3] = px
        out[i, 4] = py
        u = urow[i]
        out[i, 0], out[i, 1], out[i, 2] = _mo_certificate(
            px, py, relcov[kt, u, 0, 0], relcov[kt, u, 1, 0], relcov[kt, u, 1, 1], verts, i, jitter)


@njit_inline
def _between_bounds(K: int, k0: int, k1: int, relcov: np.ndarray, urow: np.ndarray, c0: np.ndarray,
                    c1: np.ndarray, out: np.ndarray) -> None:
    """Upper bounds on the union's worst-case probability at the ``K`` beliefs a fraction
    ``s = (j + 1) / (K + 1)`` of the way from a step (key ``k0``, certificates ``c0``:
    :func:`_step_certificates`) to the next (``k1``, ``c1``), means and covariances interpolated
    linearly, into ``out[:K]``: the sum over obstacles of the smaller of the two steps'
    Marshall–Olkin certificates (:func:`_mo_certificate`), each evaluated exactly at the belief
    (inf if neither step has one)."""
    n_obs = c0.shape[0]
    for j in range(K):
        out[j] = 0.0
    for i in range(n_obs):
        u = urow[i]
        dmx = c1[i, 3] - c0[i, 3]
        dmy = c1[i, 4] - c0[i, 4]
        # per step e: 1/d, v . (m1 - m0), v^T C0 v, v^T C1 v and (d + 1/d)^2 of its certificate
        ok0 = c0[i, 0] > 0.0
        ok1 = c1[i, 0] > 0.0
        a0 = b0 = p0 = q0 = h0 = a1 = b1 = p1 = q1 = h1 = 0.0
        if ok0:
            d, vx, vy = c0[i, 0], c0[i, 1], c0[i, 2]
            a0 = 1.0 / d
            b0 = vx * dmx + vy * dmy
            p0 = (vx * (relcov[k0, u, 0, 0] * vx + relcov[k0, u, 0, 1] * vy)
                  + vy * (relcov[k0, u, 1, 0] * vx + relcov[k0, u, 1, 1] * vy))
            q0 = (vx * (relcov[k1, u, 0, 0] * vx + relcov[k1, u, 0, 1] * vy)
                  + vy * (relcov[k1, u, 1, 0] * vx + relcov[k1, u, 1, 1] * vy))
            h0 = (d + a0) * (d + a0)
        if ok1:
            d, vx, vy = c1[i, 0], c1[i, 1], c1[i, 2]
            a1 = 1.0 / d
            b1 = vx * dmx + vy * dmy
            p1 = (vx * (relcov[k0, u, 0, 0] * vx + relcov[k0, u, 0, 1] * vy)
                  + vy * (relcov[k0, u, 1, 0] * vx + relcov[k0, u, 1, 1] * vy))
            q1 = (vx * (relcov[k1, u, 0, 0] * vx + relcov[k1, u, 0, 1] * vy)
                  + vy * (relcov[k1, u, 1, 0] * vx + relcov[k1, u, 1, 1] * vy))
            h1 = (d + a1) * (d + a1)
        for j in range(K):
            s = (j + 1.0) / (K + 1.0)
            best = math.inf
            if ok0:  # the belief's mean minus step 0's: s (m1 - m0)
                lin = s * b0 + a0
                best = (lin * lin + (1.0 - s) * p0 + s * q0) / h0
            if ok1:  # minus step 1's: (s - 1) (m1 - m0)
                lin = (s - 1.0) * b1 + a1
                v = (lin * lin + (1.0 - s) * p1 + s * q1) / h1
                if v < best:
                    best = v
            out[j] += best


@njit_leaf
def union_screen_between(means: np.ndarray, keys: np.ndarray, relcov: np.ndarray, problem: UnionProblem,
                         between_value: np.ndarray, between_method: np.ndarray, q: np.ndarray, W: np.ndarray,
                         z: np.ndarray, c: np.ndarray) -> bool:
    """Union screen of the ``K`` interpolated beliefs between each pair of one edge's steps.

    ``between_value``, ``between_method`` (shape ``(T1 - 1, K)``) are written; ``z (nz,)`` and
    ``c (n_rows, 2, 2)`` are scratch. Returns whether some interpolated belief is refused.
    """
    T1, nz = means.shape
    rel, verts, frame, bb = problem.rel, problem.vertices, problem.frame, problem.bbox
    cull_r, tail_r, shared, i0 = problem.cull_r, problem.tail, problem.shared, problem.i0
    jitter, alpha, urow = problem.jitter, problem.alpha, problem.urow
    n_obs = verts.shape[0]
    K = problem.n_between
    refused = False
    iscr, fscr, cscr, bscr = problem.iscr, problem.fscr, problem.cscr, problem.bscr
    near, fr = iscr[0], iscr[1]
    rout, r, dist, ux, uy, lsc = fscr[0], fscr[1], fscr[2], fscr[3], fscr[4], fscr[5:10]
    # The steps' Marshall-Olkin certificates (without culling): a quadratic per obstacle that
    # bounds it at every belief, evaluated exactly at the interpolated ones (_between_bound).
    # The step screen of this edge left them in ccache if it ran just before; else they are
    # made here, two steps' at a time (rows t % 2 and (t + 1) % 2 of cscr).
    certs = cull_r == 0.0 and K > 0
    cached = certs and _same_edge(means, keys, relcov, problem.ctag)
    if certs and not cached:
        _step_certificates(means, keys, relcov, urow, rel, verts, jitter, 0, cscr[0])
    for t in range(T1 - 1):
        k0 = keys[t]
        k1 = keys[t + 1]
        if certs and not cached:
            _step_certificates(means, keys, relcov, urow, rel, verts, jitter, t + 1, cscr[(t + 1) % 2])
        if certs:
            if cached:
                _between_bounds(K, k0, k1, relcov, urow, problem.ccache[t], problem.ccache[t + 1], bscr)
            else:
                _between_bounds(K, k0, k1, relcov, urow, cscr[t % 2], cscr[(t + 1) % 2], bscr)
        for j in range(K):
            s = (j + 1.0) / (K + 1.0)
            if certs:
                bound = bscr[j]
                if bound <= alpha * (1.0 - CERT_MARGIN):
                    between_value[t, j] = bound
                    between_method[t, j] = M_SUMMED
                    continue
            for k in range(nz):
                z[k] = (1.0 - s) * means[t, k] + s * means[t + 1, k]
            for i in range(n_obs):
                if shared and frame[i] == 0 and i != i0:
                    continue  # read from i0's (UnionProblem.shared)
                u = urow[i]
                for a in range(2):
                    for b in range(2):
                        c[u, a, b] = (1.0 - s) * relcov[k0, u, a, b] + s * relcov[k1, u, a, b]
            val, meth = _screen_belief(z, c, rel, verts, frame, bb, cull_r, tail_r, shared, i0, urow, jitter,
                                       alpha, q, W, rout, near, fr, r, dist, ux, uy, lsc, False, cscr[0])
            between_value[t, j] = val
            between_method[t, j] = meth
            if meth == M_SINGLE or meth == M_INSIDE:
                refused = True
    return refused


@njit
def union_check_kernel(means: np.ndarray, keys: np.ndarray, relcov: np.ndarray, problem: UnionProblem,
                       between: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                               np.ndarray]:
    """Union-bound screen of a batch of edges, at every step and (if ``between``) between steps.

    Parameters
    ----------
    means : numpy.ndarray, shape (N, T1, nz)
    keys : numpy.ndarray of int64, shape (N, T1)
    relcov : numpy.ndarray, shape (n_keys, n_rows, 2, 2)
        Covariance of every obstacle's relative position at every store key (obstacle ``i``'s
        in row ``problem.urow[i]``).
    problem : UnionProblem
    between : bool
        Also screen the interpolated beliefs between steps (the planner asks for them only for
        the edges it may accept).

    Returns
    -------
    ``(inside_ws (N,), risk (N, T1, n_obs), step_value (N, T1), step_method (N, T1),
    between_value (N, T1 - 1, K), between_method (N, T1 - 1, K))`` with ``K = n_between``;
    the values are the bound that decided (or, for undecided steps, the cheapest upper bound).
    """
    N, T1, nz = means.shape
    n_obs, F = problem.vertices.shape[0], problem.vertices.shape[1]
    K = problem.n_between
    inside_ws = np.ones(N, np.bool_)
    risk = np.zeros((N, T1, n_obs))
    step_value = np.zeros((N, T1))
    step_method = np.zeros((N, T1), np.int8)
    between_value = np.zeros((N, T1 - 1, K))
    between_method = np.zeros((N, T1 - 1, K), np.int8)
    q = np.empty((n_obs, 2))
    W = np.empty((n_obs, F, 2))
    z = np.empty(nz)
    c = np.empty((n_obs, 2, 2))
    for n in range(N):
        inside, refused = union_screen_steps(means[n], keys[n], relcov, problem, risk[n],
                                             step_value[n], step_method[n], q, W)
        inside_ws[n] = inside
        if not inside or refused or not between:
            continue  # an edge with a refused step needs no between-step checks
        union_screen_between(means[n], keys[n], relcov, problem, between_value[n], between_method[n],
                             q, W, z, c)
    return inside_ws, risk, step_value, step_method, between_value, between_method
