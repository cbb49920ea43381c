"""A compiled interior-point solver for the union SDP's decision ``U <= alpha`` (issue 21).

The exact union SDP of :mod:`ofdr.risk.union.sdp` is tiny — in whitened coordinates ``z`` (``k``
of them, mean 0, covariance ``I``) it reads

    min tr(M)   over symmetric ``M`` ``(m x m)``, ``m = k + 1``, and ``tau >= 0``
    s.t.  S_0 = M >= 0,
          S_i = M - E + sum_{j in i} tau_j B_j >= 0     for every obstacle ``i``,

with ``E = e eᵀ`` (``e`` the last unit vector) and ``B_j = [[0, g_j/2], [g_jᵀ/2, -h_j]]`` for
the face ``g_jᵀ z <= h_j`` (unit ``g_j``) — but Clarabel, called from Python, spends most of
its ~0.8 ms per solve outside its own iterations. :func:`ipm_decide` solves the same problem in
compiled code (a primal-dual path-following method: HKM direction, Mehrotra's predictor and
corrector, the faces' multipliers eliminated block by block so that the linear system is the
``N x N`` one of ``M``'s ``N = m (m + 1) / 2`` entries) and stops as soon as its iterate
**proves** the decision, exactly as :meth:`PreparedUnionSDP.solve` with ``alpha`` does with
Clarabel's iterates:

* ``CERTIFIED``: the primal iterate, shifted by its largest eigenvalue deficit (the arithmetic
  of ``PreparedUnionSDP._early``), is a certificate with ``tr(M) <= alpha``;
* ``REFUTED``: the dual iterate's barycentres, moved inside their obstacles, carry a law with
  exactly the step's moments and mass ``> alpha`` (:func:`ofdr.risk.lower.law_bound`).

If neither proof is found (``|U - alpha|`` within the solver's accuracy, or a numerical
failure) it returns ``UNDECIDED`` and the caller solves with Clarabel as before. So every
decision it returns is the exact one, and the planner's trees do not depend on which solver
decided (tested: ``tests/test_union_ipm.py``). After a certificate, :data:`POLISH` more
iterations tighten it (for the pool of certificates: measured, one is worth its cost).

:func:`ipm_step` does what :meth:`PreparedUnionSDP.solve` does before its solve (the inside
test, the reduction to the obstacles' span, the whitening) and returns the certificate in the
original coordinates; :func:`decide_belief` is a belief's whole exact decision as
:meth:`~ofdr.risk.checker.RiskChecker.exact_decisions` takes it — the pool of certificates, the
pool of laws, then :func:`ipm_step`, whose certificate and law join the pools. The solver runs
in numba "leaf" functions (no numba runtime: no reference counting of the many arrays its
iterations pass around); about 10 iterations of 10 µs for a 3 x 3 problem with 5 obstacles.
"""

from __future__ import annotations

import math

import numpy as np

from ofdr.risk._jit import njit, njit_leaf
from ofdr.risk.lower import law_add, law_bound
from ofdr.risk.union.certificates import certificate_add, certificate_bound

UNDECIDED, CERTIFIED, REFUTED = 0, 1, 2
CANDIDATE_UPPER, CANDIDATE_LOWER, STEPPED = 5, 6, 7  # _ipm_run's returns to ipm_decide
#: Iterations after a proof that polish its certificate or law for the pools (the one proof is
#: kept that holds with the tightest value).
POLISH = 1
#: Iterations before giving up (the caller then solves with Clarabel).
MAX_ITERATIONS = 60
#: Fraction of the step to the boundary of the cones taken.
STEP_FRACTION = 0.98
#: Try the law (a lower bound) once the dual iterate's residual is below this.
LAW_RESIDUAL = 1e-3
#: Give up once the relative duality gap is below this without a proof (a tie with alpha).
TIE_GAP = 1e-11


@njit_leaf
def _chol(A: np.ndarray, n: int, L: np.ndarray) -> bool:
    """Cholesky factor of the SPD ``A[:n, :n]`` into ``L`` (lower); False if not positive definite."""
    for i in range(n):
        for j in range(i + 1):
            s = A[i, j]
            for q in range(j):
                s -= L[i, q] * L[j, q]
            if i == j:
                if not s > 0.0:
                    return False
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
        for j in range(i + 1, n):
            L[i, j] = 0.0
    return True


@njit_leaf
def _cholr(A: np.ndarray, n: int, L: np.ndarray) -> bool:
    """:func:`_chol` with the reciprocal of the diagonal on the diagonal (``L[i, i] = 1 / l_ii``:
    the solves below multiply instead of dividing)."""
    for i in range(n):
        for j in range(i + 1):
            s = A[i, j]
            for q in range(j):
                s -= L[i, q] * L[j, q]
            if i == j:
                if not s > 0.0:
                    return False
                L[i, i] = 1.0 / math.sqrt(s)
            else:
                L[i, j] = s * L[j, j]
        for j in range(i + 1, n):
            L[i, j] = 0.0
    return True


@njit_leaf
def _chol_solve(L: np.ndarray, n: int, b: np.ndarray) -> None:
    """Solve ``L Lᵀ x = b`` in place (``b (n,)``) with ``L`` from :func:`_cholr`."""
    for i in range(n):
        s = b[i]
        for q in range(i):
            s -= L[i, q] * b[q]
        b[i] = s * L[i, i]
    for i in range(n - 1, -1, -1):
        s = b[i]
        for q in range(i + 1, n):
            s -= L[q, i] * b[q]
        b[i] = s * L[i, i]


@njit_leaf
def _inv_from_chol(L: np.ndarray, m: int, out: np.ndarray) -> None:
    """``(L Lᵀ)^-1`` into ``out (m, m)`` (``L`` from :func:`_cholr`)."""
    for c in range(m):
        for i in range(m):
            out[i, c] = 1.0 if i == c else 0.0
        col = out[:, c]
        _chol_solve(L, m, col)
    for i in range(m):
        for j in range(i):
            v = 0.5 * (out[i, j] + out[j, i])
            out[i, j] = v
            out[j, i] = v


@njit_leaf
def _eig_min(A: np.ndarray, m: int, B: np.ndarray) -> float:
    """Smallest eigenvalue of the symmetric ``A[:m, :m]``: closed form up to 3 x 3, else cyclic
    Jacobi rotations on the scratch ``B (m, m)`` (no allocation)."""
    if m == 1:
        return A[0, 0]  # type: ignore[no-any-return, unused-ignore]
    if m == 2:
        a, b, d = A[0, 0], A[0, 1], A[1, 1]
        tr = 0.5 * (a + d)
        disc = math.sqrt(max(0.25 * (a - d) * (a - d) + b * b, 0.0))
        return tr - disc  # type: ignore[no-any-return, unused-ignore]
    if m == 3:
        a00, a01, a02, a11, a12, a22 = A[0, 0], A[0, 1], A[0, 2], A[1, 1], A[1, 2], A[2, 2]
        p1 = a01 * a01 + a02 * a02 + a12 * a12
        q = (a00 + a11 + a22) / 3.0
        p2 = (a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2.0 * p1
        if not p2 > 0.0:
            return q  # type: ignore[no-any-return, unused-ignore]
        pp = math.sqrt(p2 / 6.0)
        b00, b11, b22 = (a00 - q) / pp, (a11 - q) / pp, (a22 - q) / pp
        b01, b02, b12 = a01 / pp, a02 / pp, a12 / pp
        r = 0.5 * (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02)
                   + b02 * (b01 * b12 - b11 * b02))
        if r <= -1.0:
            phi = math.pi / 3.0
        elif r >= 1.0:
            phi = 0.0
        else:
            phi = math.acos(r) / 3.0
        return q + 2.0 * pp * math.cos(phi + 2.0 * math.pi / 3.0)  # type: ignore[no-any-return, unused-ignore]
    scale = 0.0
    for i in range(m):
        for j in range(m):
            B[i, j] = A[i, j]
            scale = max(scale, abs(A[i, j]))
    for _ in range(50):
        off = 0.0
        for p in range(m):
            for q in range(p + 1, m):
                off = max(off, abs(B[p, q]))
        if not off > 1e-15 * scale:
            break
        for p in range(m):
            for q in range(p + 1, m):
                if B[p, q] == 0.0:
                    continue
                theta = (B[q, q] - B[p, p]) / (2.0 * B[p, q])
                t = (1.0 if theta >= 0.0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
                c = 1.0 / math.sqrt(t * t + 1.0)
                sn = t * c
                for r in range(m):
                    brp, brq = B[r, p], B[r, q]
                    B[r, p] = c * brp - sn * brq
                    B[r, q] = sn * brp + c * brq
                for r in range(m):
                    bpr, bqr = B[p, r], B[q, r]
                    B[p, r] = c * bpr - sn * bqr
                    B[q, r] = sn * bpr + c * bqr
    lam = B[0, 0]
    for i in range(1, m):
        lam = min(lam, B[i, i])
    return lam  # type: ignore[no-any-return, unused-ignore]


@njit_leaf
def _max_step(L: np.ndarray, dX: np.ndarray, m: int, T1: np.ndarray, T2: np.ndarray) -> float:
    """Largest ``a`` (capped at 1e30) with ``X + a dX >= 0`` for ``X = L Lᵀ > 0`` (``L`` from
    :func:`_cholr`), from below: ``-1 / lambda`` with ``lambda <= lambda_min(L^-1 dX L^-T)``
    (:func:`_eig_lower`)."""
    # T1 = L^-1 dX, then T2 = T1 L^-T (columns by forward substitution)
    for c in range(m):
        for i in range(m):
            s = dX[i, c]
            for q in range(i):
                s -= L[i, q] * T1[q, c]
            T1[i, c] = s * L[i, i]
    for r in range(m):
        for i in range(m):
            s = T1[r, i]
            for q in range(i):
                s -= L[i, q] * T2[r, q]
            T2[r, i] = s * L[i, i]
    for i in range(m):
        for j in range(i):
            v = 0.5 * (T2[i, j] + T2[j, i])
            T2[i, j] = v
            T2[j, i] = v
    lam = _eig_lower(T2, m, T1)
    if lam >= 0.0:
        return 1e30
    return -1.0 / lam  # type: ignore[no-any-return, unused-ignore]


@njit_leaf
def _max_step3(L: np.ndarray, dX: np.ndarray) -> float:
    """:func:`_max_step` for 3 x 3 blocks, in scalars (``L`` from :func:`_cholr`)."""
    r0, l10, r1, l20, l21, r2 = L[0, 0], L[1, 0], L[1, 1], L[2, 0], L[2, 1], L[2, 2]
    d00, d01, d02, d11, d12, d22 = dX[0, 0], dX[0, 1], dX[0, 2], dX[1, 1], dX[1, 2], dX[2, 2]
    # T1 = L^-1 dX, column by column
    a00 = d00 * r0
    a10 = (d01 - l10 * a00) * r1
    a20 = (d02 - l20 * a00 - l21 * a10) * r2
    a01 = d01 * r0
    a11 = (d11 - l10 * a01) * r1
    a21 = (d12 - l20 * a01 - l21 * a11) * r2
    a02 = d02 * r0
    a12 = (d12 - l10 * a02) * r1
    a22 = (d22 - l20 * a02 - l21 * a12) * r2
    # T2 = T1 L^-T, row by row
    b00 = a00 * r0
    b01 = (a01 - l10 * b00) * r1
    b02 = (a02 - l20 * b00 - l21 * b01) * r2
    b10 = a10 * r0
    b11 = (a11 - l10 * b10) * r1
    b12 = (a12 - l20 * b10 - l21 * b11) * r2
    b20 = a20 * r0
    b21 = (a21 - l10 * b20) * r1
    b22 = (a22 - l20 * b20 - l21 * b21) * r2
    lam = _eig_lower3(b00, 0.5 * (b01 + b10), 0.5 * (b02 + b20), b11, 0.5 * (b12 + b21), b22)
    if lam >= 0.0:
        return 1e30
    return -1.0 / lam


@njit_leaf
def _inv3(L: np.ndarray, out: np.ndarray) -> None:
    """``(L Lᵀ)^-1`` for 3 x 3 ``L`` from :func:`_cholr`, in scalars."""
    r0, l10, r1, l20, l21, r2 = L[0, 0], L[1, 0], L[1, 1], L[2, 0], L[2, 1], L[2, 2]
    i10 = -l10 * r0 * r1
    i21 = -l21 * r1 * r2
    i20 = (l10 * l21 * r1 - l20) * r0 * r2
    # out = L^-T L^-1 with L^-1 = [[r0, 0, 0], [i10, r1, 0], [i20, i21, r2]]
    out[0, 0] = r0 * r0 + i10 * i10 + i20 * i20
    out[0, 1] = out[1, 0] = i10 * r1 + i20 * i21
    out[0, 2] = out[2, 0] = i20 * r2
    out[1, 1] = r1 * r1 + i21 * i21
    out[1, 2] = out[2, 1] = i21 * r2
    out[2, 2] = r2 * r2


@njit_leaf
def _eig_lower3(a00: float, a01: float, a02: float, a11: float, a12: float, a22: float) -> float:
    """:func:`_eig_lower` of a 3 x 3 matrix given by its upper triangle."""
    lam = min(a00 - abs(a01) - abs(a02), a11 - abs(a01) - abs(a12), a22 - abs(a02) - abs(a12))
    c2 = a00 + a11 + a22
    c1 = a00 * a11 + a00 * a22 + a11 * a22 - a01 * a01 - a02 * a02 - a12 * a12
    c0 = (a00 * (a11 * a22 - a12 * a12) - a01 * (a01 * a22 - a12 * a02) + a02 * (a01 * a12 - a11 * a02))
    for _ in range(8):
        p = ((-lam + c2) * lam - c1) * lam + c0
        dp = (-3.0 * lam + 2.0 * c2) * lam - c1
        if not p > 0.0 or not dp < 0.0:
            break
        step = p / dp
        lam -= step
        if -step <= 1e-9 * (abs(lam) + 1e-300):
            break
    return lam


@njit_leaf
def _eig_lower(A: np.ndarray, m: int, B: np.ndarray) -> float:
    """A lower bound on the smallest eigenvalue of the symmetric ``A[:m, :m]`` (a step length
    needs no more): 3 x 3 by Newton's method on the characteristic polynomial from Gershgorin's
    bound (monotone from below: the polynomial is convex and decreasing left of its smallest
    root), else :func:`_eig_min`."""
    if m != 3:
        return _eig_min(A, m, B)
    # p(x) = det(A - x I) = -x^3 + c2 x^2 - c1 x + c0
    return _eig_lower3(A[0, 0], A[0, 1], A[0, 2], A[1, 1], A[1, 2], A[2, 2])


@njit
def _pairs(m: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column of each of ``M``'s ``N`` free entries (upper triangle, row by row)."""
    N = m * (m + 1) // 2
    P = np.empty(N, np.int64)
    Q = np.empty(N, np.int64)
    a = 0
    for p in range(m):
        for q in range(p, m):
            P[a] = p
            Q[a] = q
            a += 1
    return P, Q


@njit_leaf
def _sym_pair(U: np.ndarray, p: int, q: int) -> float:
    """``<F_pq, U>`` with ``F_pq = e_p e_qᵀ + e_q e_pᵀ`` (``p != q``) or ``e_p e_pᵀ``."""
    if p == q:
        return U[p, p]  # type: ignore[no-any-return, unused-ignore]
    return U[p, q] + U[q, p]  # type: ignore[no-any-return, unused-ignore]


@njit_leaf
def _kron_add(Z: np.ndarray, W: np.ndarray, P: np.ndarray, Q: np.ndarray, N: int, H: np.ndarray) -> None:
    """``H[a, b] += <F_a, Z F_b W>`` over ``M``'s entries (the symmetric Kronecker product)."""
    for a in range(N):
        p, q = P[a], Q[a]
        for b in range(a, N):
            r, s = P[b], Q[b]
            v = Z[p, r] * W[s, q]
            if r != s:
                v += Z[p, s] * W[r, q]
            if p != q:
                v += Z[q, r] * W[s, p]
                if r != s:
                    v += Z[q, s] * W[r, p]
            H[a, b] += v
            if b != a:
                H[b, a] += v


@njit_leaf
def _face_matrix(g: np.ndarray, h: float, k: int, B: np.ndarray) -> None:
    m = k + 1
    for i in range(m):
        for j in range(m):
            B[i, j] = 0.0
    for a in range(k):
        B[a, k] = 0.5 * g[a]
        B[k, a] = 0.5 * g[a]
    B[k, k] = -h


@njit_leaf
def _prod3(A: np.ndarray, B: np.ndarray, C: np.ndarray, m: int, T: np.ndarray, out: np.ndarray) -> None:
    """``out = A B C`` (``m x m``); ``T`` scratch."""
    for i in range(m):
        for j in range(m):
            s = 0.0
            for q in range(m):
                s += A[i, q] * B[q, j]
            T[i, j] = s
    for i in range(m):
        for j in range(m):
            s = 0.0
            for q in range(m):
                s += T[i, q] * C[q, j]
            out[i, j] = s


@njit_leaf
def _slacks(M: np.ndarray, tau: np.ndarray, G: np.ndarray, h: np.ndarray, starts: np.ndarray, k: int,
            S: np.ndarray) -> None:
    """``S[0] = M``, ``S[i + 1] = M - E + sum_j tau_j B_j`` (obstacle ``i``'s faces)."""
    m = k + 1
    n = starts.shape[0] - 1
    for a in range(m):
        for b in range(m):
            S[0, a, b] = M[a, b]
    for i in range(n):
        Si = S[i + 1]
        for a in range(m):
            for b in range(m):
                Si[a, b] = M[a, b]
        Si[k, k] -= 1.0
        for j in range(starts[i], starts[i + 1]):
            t = tau[j]
            for a in range(k):
                v = 0.5 * t * G[j, a]
                Si[a, k] += v
                Si[k, a] += v
            Si[k, k] -= t * h[j]


@njit_leaf
def _newton(k: int, n: int, N: int, P: np.ndarray, Q: np.ndarray, starts: np.ndarray, Bf: np.ndarray,
            Z: np.ndarray, W: np.ndarray, z: np.ndarray, tau: np.ndarray,
            Hmm: np.ndarray, Hmt: np.ndarray, Htt: np.ndarray, Lt: np.ndarray, Y: np.ndarray,
            Hs: np.ndarray, Ls: np.ndarray, U: np.ndarray, Tm: np.ndarray) -> bool:
    """Factor the Newton system (HKM) at ``(Z, W = S^-1, z, tau)``: ``Lt`` the multipliers'
    blocks' Cholesky factors, ``Y = Htt^-1 Htm`` and ``Ls`` the factor of the Schur complement."""
    m = k + 1
    for a in range(N):
        for b in range(N):
            Hmm[a, b] = 0.0
    for blk in range(n + 1):
        _kron_add(Z[blk], W[blk], P, Q, N, Hmm)
    for i in range(n):
        j0, j1 = starts[i], starts[i + 1]
        F = j1 - j0
        Zi, Wi = Z[i + 1], W[i + 1]
        for jj in range(F):
            # U = Z B W with B = [[0, g/2], [gᵀ/2, -h]]: B W first (its nonzeros only)
            Bj = Bf[j0 + jj]
            for c in range(m):
                acc = Bj[k, k] * Wi[k, c]
                for a in range(k):
                    Tm[a, c] = Bj[a, k] * Wi[k, c]
                    acc += Bj[a, k] * Wi[a, c]
                Tm[k, c] = acc
            Uj = U[jj]
            for a in range(m):
                for c in range(m):
                    acc = 0.0
                    for q in range(m):
                        acc += Zi[a, q] * Tm[q, c]
                    Uj[a, c] = acc
            for a in range(N):
                Hmt[i, a, jj] = _sym_pair(Uj, P[a], Q[a])
        for jj in range(F):
            Bj = Bf[j0 + jj]
            for ll in range(jj, F):
                Ul = U[ll]
                s = Bj[k, k] * Ul[k, k]
                for a in range(k):
                    s += Bj[a, k] * (Ul[a, k] + Ul[k, a])
                if jj == ll:
                    s += z[j0 + jj] / tau[j0 + jj]
                Htt[i, jj, ll] = s
                Htt[i, ll, jj] = s
        if not _cholr(Htt[i], F, Lt[i]):
            return False
        for a in range(N):
            col = Y[i, a]
            for jj in range(F):
                col[jj] = Hmt[i, a, jj]
            _chol_solve(Lt[i], F, col)
    for a in range(N):
        for b in range(N):
            s = Hmm[a, b]
            for i in range(n):
                F = starts[i + 1] - starts[i]
                for jj in range(F):
                    s -= Hmt[i, a, jj] * Y[i, b, jj]
            Hs[a, b] = s
    for a in range(N):
        for b in range(a):
            v = 0.5 * (Hs[a, b] + Hs[b, a])
            Hs[a, b] = v
            Hs[b, a] = v
    return _cholr(Hs, N, Ls)


@njit_leaf
def _solve_newton(n: int, N: int, starts: np.ndarray, Lt: np.ndarray, Y: np.ndarray, Hmt: np.ndarray,
                  Ls: np.ndarray, rm: np.ndarray, rt: np.ndarray, dm: np.ndarray, dt: np.ndarray,
                  tmp: np.ndarray) -> None:
    """Solve the factored system for right-hand side ``(rm, rt)`` into ``(dm, dt)``."""
    # tmp_i = Htt_i^-1 rt_i;  Schur rhs = rm - sum_i Hmt_i tmp_i
    for a in range(N):
        dm[a] = rm[a]
    for i in range(n):
        j0, j1 = starts[i], starts[i + 1]
        F = j1 - j0
        for jj in range(F):
            tmp[jj] = rt[j0 + jj]
        _chol_solve(Lt[i], F, tmp)
        for jj in range(F):
            dt[j0 + jj] = tmp[jj]
        for a in range(N):
            s = 0.0
            for jj in range(F):
                s += Hmt[i, a, jj] * tmp[jj]
            dm[a] -= s
    _chol_solve(Ls, N, dm)
    for i in range(n):
        j0, j1 = starts[i], starts[i + 1]
        for jj in range(j1 - j0):
            s = 0.0
            for a in range(N):
                s += Y[i, a, jj] * dm[a]
            dt[j0 + jj] -= s


@njit_leaf
def _directions(k: int, n: int, N: int, P: np.ndarray, Q: np.ndarray, starts: np.ndarray, Bf: np.ndarray,
                dm: np.ndarray, dt: np.ndarray, dS: np.ndarray) -> None:
    """``dS`` of every block from ``(dm, dt)``: ``dS_0 = dM``, ``dS_i = dM + sum_j dtau_j B_j``."""
    m = k + 1
    for a in range(m):
        for b in range(m):
            dS[0, a, b] = 0.0
    for a in range(N):
        p, q = P[a], Q[a]
        dS[0, p, q] = dm[a]
        dS[0, q, p] = dm[a]
    for i in range(n):
        for a in range(m):
            for b in range(m):
                dS[i + 1, a, b] = dS[0, a, b]
        for j in range(starts[i], starts[i + 1]):  # the nonzeros of B_j
            for a in range(k):
                v = dt[j] * Bf[j, a, k]
                dS[i + 1, a, k] += v
                dS[i + 1, k, a] += v
            dS[i + 1, k, k] += dt[j] * Bf[j, k, k]


@njit_leaf
def _dual_direction(m: int, nb: int, target: float, Z: np.ndarray, W: np.ndarray, dS: np.ndarray,
                    corr: bool, dZa: np.ndarray, dSa: np.ndarray, dZ: np.ndarray, T1: np.ndarray,
                    T2: np.ndarray) -> None:
    """``dZ = target W - Z - sym(Z dS W) [- sym(dZa dSa W)]`` for every block."""
    for blk in range(nb):
        _prod3(Z[blk], dS[blk], W[blk], m, T1, T2)
        for a in range(m):
            for b in range(m):
                v = target * W[blk, a, b] - Z[blk, a, b] - 0.5 * (T2[a, b] + T2[b, a])
                dZ[blk, a, b] = v
        if corr:
            _prod3(dZa[blk], dSa[blk], W[blk], m, T1, T2)
            for a in range(m):
                for b in range(m):
                    dZ[blk, a, b] -= 0.5 * (T2[a, b] + T2[b, a])


@njit_leaf
def _rhs(k: int, n: int, N: int, P: np.ndarray, Q: np.ndarray, starts: np.ndarray, Bf: np.ndarray,
         target: float, W: np.ndarray, tau: np.ndarray, corr: bool, dZa: np.ndarray, dSa: np.ndarray,
         dza: np.ndarray, dta: np.ndarray, rm: np.ndarray, rt: np.ndarray, T1: np.ndarray,
         T2: np.ndarray, C: np.ndarray) -> None:
    """Right-hand side ``target <F_a, S^-1> - c_a [- <F_a, sym(dZa dSa W)>]``."""
    m = k + 1
    nb = n + 1
    for blk in range(nb):  # C[blk] = target W - [dZa dSa W]
        for a in range(m):
            for b in range(m):
                C[blk, a, b] = target * W[blk, a, b]
        if corr:
            _prod3(dZa[blk], dSa[blk], W[blk], m, T1, T2)
            for a in range(m):
                for b in range(m):
                    C[blk, a, b] -= 0.5 * (T2[a, b] + T2[b, a])
    for a in range(N):
        p, q = P[a], Q[a]
        s = -1.0 if p == q else 0.0
        for blk in range(nb):
            s += _sym_pair(C[blk], p, q)
        rm[a] = s
    for i in range(n):
        for j in range(starts[i], starts[i + 1]):
            s = Bf[j, k, k] * C[i + 1, k, k]  # <B_j, C>: its nonzeros
            for a in range(k):
                s += Bf[j, a, k] * (C[i + 1, a, k] + C[i + 1, k, a])
            s += target / tau[j]
            if corr:
                s -= dza[j] * dta[j] / tau[j]
            rt[j] = s


@njit_leaf
def _move_inside(pts: np.ndarray, mass: np.ndarray, RV: np.ndarray, bb: np.ndarray, starts: np.ndarray,
                 nrm2: np.ndarray, step: np.ndarray) -> None:
    """Points the solver left outside their obstacle by its tolerance: moved across each violated
    face (a few rounds), then dropped (mass 0) if still outside (``PreparedUnionSDP._law``)."""
    n = starts.shape[0] - 1
    k = pts.shape[1]
    for i in range(n):
        if not mass[i] > 0.0:
            continue
        for _ in range(4):
            bad = False
            for j in range(starts[i], starts[i + 1]):
                v = -bb[j]
                for a in range(k):
                    v += RV[j, a] * pts[i, a]
                if v > 0.0:
                    bad = True
            if not bad:
                break
            # every violated face at once (from the same point), as the numpy version
            for a in range(k):
                step[a] = 0.0
            for j in range(starts[i], starts[i + 1]):
                v = -bb[j]
                for a in range(k):
                    v += RV[j, a] * pts[i, a]
                if v > 0.0:
                    c = (v + 1e-12 * (1.0 + abs(bb[j]))) / nrm2[j]
                    for a in range(k):
                        step[a] -= c * RV[j, a]
            for a in range(k):
                pts[i, a] += step[a]
        for j in range(starts[i], starts[i + 1]):
            v = -bb[j]
            for a in range(k):
                v += RV[j, a] * pts[i, a]
            if v > 0.0:
                mass[i] = 0.0
                break


@njit_leaf
def _law(Z: np.ndarray, n: int, k: int, ybar: np.ndarray, L: np.ndarray, RV: np.ndarray, bb: np.ndarray,
         starts: np.ndarray, nrm2: np.ndarray, pts: np.ndarray, mass: np.ndarray, step: np.ndarray) -> None:
    """The dual iterate's law: obstacle ``i``'s mass ``Z_i[k, k]`` at its barycentre (in the
    obstacles' coordinates ``y``), moved inside (``PreparedUnionSDP._law``)."""
    for i in range(n):
        Zi = Z[i + 1]
        w = Zi[k, k]
        use = w > 1e-8
        mass[i] = w if use else 0.0
        ww = w if use else 1.0
        for a in range(k):
            s = ybar[a]
            for b in range(k):
                s += L[a, b] * Zi[b, k] / ww
            pts[i, a] = s
    _move_inside(pts, mass, RV, bb, starts, nrm2, step)


@njit
def _certificate(S: np.ndarray, nb: int, m: int, M: np.ndarray, T1: np.ndarray, Mout: np.ndarray) -> float:
    """``Mout = M + c I`` with ``c`` the largest eigenvalue deficit of the slacks ``S`` (times
    ``1 + 1e-9``, plus ``1e-15``: the shift of ``PreparedUnionSDP._early``), so that ``Mout``
    and every ``S_i + c I`` are positive semidefinite: a certificate. Returns ``c``."""
    deficit = 0.0
    for blk in range(nb):
        for a in range(m):
            for b in range(m):
                T1[a, b] = S[blk, a, b]
        lam = np.linalg.eigvalsh(T1)[0]
        if -lam > deficit:
            deficit = -lam
    shift = deficit * (1.0 + 1e-9) + 1e-15
    for a in range(m):
        for b in range(m):
            Mout[a, b] = M[a, b] + (shift if a == b else 0.0)
    return shift  # type: ignore[no-any-return, unused-ignore]


@njit_leaf
def _ipm_run(k: int, m: int, n: int, T: int, nb: int, N: int, P: np.ndarray, Q: np.ndarray, nu: float,
             Bf: np.ndarray, M: np.ndarray, tau: np.ndarray, z: np.ndarray, Z: np.ndarray, S: np.ndarray,
             W: np.ndarray, dS: np.ndarray, dZ: np.ndarray, dSa: np.ndarray, dZa: np.ndarray, Cb: np.ndarray,
             Lb: np.ndarray, LS: np.ndarray, LZ: np.ndarray, T1: np.ndarray, T2: np.ndarray, Hmm: np.ndarray,
             Hs: np.ndarray, Ls: np.ndarray,
             Hmt: np.ndarray, Htt: np.ndarray, Lt: np.ndarray, Y: np.ndarray, U: np.ndarray, rm: np.ndarray,
             rt: np.ndarray, dm: np.ndarray, dt: np.ndarray, dma: np.ndarray, dta: np.ndarray, dz: np.ndarray,
             dza: np.ndarray, tmp: np.ndarray, Mn: np.ndarray, taun: np.ndarray, Sn: np.ndarray,
             G: np.ndarray, h: np.ndarray, starts: np.ndarray, alpha: float, ybar: np.ndarray, cy: np.ndarray,
             L: np.ndarray, RV: np.ndarray, bb: np.ndarray, nrm2: np.ndarray, Mout: np.ndarray,
             pts: np.ndarray, mass: np.ndarray, info: np.ndarray, check: bool, stop_at: int) -> int:
    """:func:`ipm_decide`'s iterations over its scratch, from the iterate ``(M, tau, Z, z)``
    (and ``S``) and the iteration count ``info[1]``: no allocation and no reference counting
    (the views of the blocks cost nothing here). Returns ``CANDIDATE_UPPER`` when the primal
    objective is at most ``alpha``, ``CANDIDATE_LOWER`` when the dual one exceeds it with a
    small residual (the caller then tries the proof, which allocates, and resumes with ``check``
    False if it fails), or ``UNDECIDED`` (a tie, the iteration limit or a numerical failure).
    ``info[0]`` is the primal objective, ``info[2]`` the relative gap, ``info[3]`` the residual."""
    it = int(info[1])
    while it < MAX_ITERATIONS:
        info[1] = it
        # S^-1 of every block; mu
        gap = 0.0
        for blk in range(nb):
            if not _cholr(S[blk], m, LS[blk]) or not _cholr(Z[blk], m, LZ[blk]):
                return UNDECIDED
            if m == 3:
                _inv3(LS[blk], W[blk])
            else:
                _inv_from_chol(LS[blk], m, W[blk])
            for a in range(m):
                for b in range(m):
                    gap += S[blk, a, b] * Z[blk, a, b]
        for j in range(T):
            gap += tau[j] * z[j]
        mu = gap / nu
        primal = 0.0
        for a in range(m):
            primal += M[a, a]
        dual = 0.0
        for blk in range(1, nb):
            dual += Z[blk, k, k]
        # dual residual: Z_0 + sum Z_i = I on M's entries; <B_j, Z_i> + z_j = 0
        res = 0.0
        for a in range(m):
            for b in range(m):
                s = -1.0 if a == b else 0.0
                for blk in range(nb):
                    s += Z[blk, a, b]
                res = max(res, abs(s))
        for i in range(n):
            for j in range(starts[i], starts[i + 1]):
                s = z[j] + Bf[j, k, k] * Z[i + 1, k, k]
                for a in range(k):
                    s += Bf[j, a, k] * (Z[i + 1, a, k] + Z[i + 1, k, a])
                res = max(res, abs(s))
        info[0] = primal
        info[2] = abs(primal - dual) / max(1.0, abs(primal))
        info[3] = res
        if it >= stop_at:
            return STEPPED
        if check:  # candidates for a proof (tried by the caller)
            if primal <= alpha:
                return CANDIDATE_UPPER
            if dual > alpha and res <= LAW_RESIDUAL:
                return CANDIDATE_LOWER
        check = True
        if info[2] < TIE_GAP and res < TIE_GAP:
            break
        # --- predictor (sigma = 0)
        if not _newton(k, n, N, P, Q, starts, Bf, Z, W, z, tau, Hmm, Hmt, Htt, Lt, Y, Hs, Ls, U, T1):
            return UNDECIDED
        _rhs(k, n, N, P, Q, starts, Bf, 0.0, W, tau, False, dZa, dSa, dza, dta, rm, rt, T1, T2, Cb)
        _solve_newton(n, N, starts, Lt, Y, Hmt, Ls, rm, rt, dma, dta, tmp)
        _directions(k, n, N, P, Q, starts, Bf, dma, dta, dSa)
        _dual_direction(m, nb, 0.0, Z, W, dSa, False, dZa, dSa, dZa, T1, T2)
        for j in range(T):
            dza[j] = -z[j] - z[j] * dta[j] / tau[j]
        ap, ad = 1.0, 1.0
        for blk in range(nb):
            if m == 3:
                ap = min(ap, _max_step3(LS[blk], dSa[blk]))
                ad = min(ad, _max_step3(LZ[blk], dZa[blk]))
            else:
                ap = min(ap, _max_step(LS[blk], dSa[blk], m, T1, T2))
                ad = min(ad, _max_step(LZ[blk], dZa[blk], m, T1, T2))
        for j in range(T):
            if dta[j] < 0.0:
                ap = min(ap, -tau[j] / dta[j])
            if dza[j] < 0.0:
                ad = min(ad, -z[j] / dza[j])
        gap_a = 0.0
        for blk in range(nb):
            for a in range(m):
                for b in range(m):
                    gap_a += (S[blk, a, b] + ap * dSa[blk, a, b]) * (Z[blk, a, b] + ad * dZa[blk, a, b])
        for j in range(T):
            gap_a += (tau[j] + ap * dta[j]) * (z[j] + ad * dza[j])
        sigma = (max(gap_a, 0.0) / gap) ** 3
        if sigma > 1.0:
            sigma = 1.0
        # --- corrector
        target = sigma * mu
        _rhs(k, n, N, P, Q, starts, Bf, target, W, tau, True, dZa, dSa, dza, dta, rm, rt, T1, T2, Cb)
        _solve_newton(n, N, starts, Lt, Y, Hmt, Ls, rm, rt, dm, dt, tmp)
        _directions(k, n, N, P, Q, starts, Bf, dm, dt, dS)
        _dual_direction(m, nb, target, Z, W, dS, True, dZa, dSa, dZ, T1, T2)
        for j in range(T):
            dz[j] = target / tau[j] - z[j] - z[j] * dt[j] / tau[j] - dza[j] * dta[j] / tau[j]
        ap, ad = 1e30, 1e30
        for blk in range(nb):
            if m == 3:
                ap = min(ap, _max_step3(LS[blk], dS[blk]))
                ad = min(ad, _max_step3(LZ[blk], dZ[blk]))
            else:
                ap = min(ap, _max_step(LS[blk], dS[blk], m, T1, T2))
                ad = min(ad, _max_step(LZ[blk], dZ[blk], m, T1, T2))
        for j in range(T):
            if dt[j] < 0.0:
                ap = min(ap, -tau[j] / dt[j])
            if dz[j] < 0.0:
                ad = min(ad, -z[j] / dz[j])
        ap = min(1.0, STEP_FRACTION * ap)
        ad = min(1.0, STEP_FRACTION * ad)
        # primal step, backtracked until every slack (recomputed from (M, tau)) is positive definite
        ok = False
        for _ in range(30):
            for a in range(N):
                p, q = P[a], Q[a]
                Mn[p, q] = M[p, q] + ap * dm[a]
                Mn[q, p] = Mn[p, q]
            for j in range(T):
                taun[j] = tau[j] + ap * dt[j]
            _slacks(Mn, taun, G, h, starts, k, Sn)
            good = True
            for j in range(T):
                if not taun[j] > 0.0:
                    good = False
            if good:
                for blk in range(nb):
                    if not _cholr(Sn[blk], m, Lb):
                        good = False
                        break
            if good:
                ok = True
                break
            ap *= 0.5
        if not ok:
            return UNDECIDED
        for a in range(m):
            for b in range(m):
                M[a, b] = Mn[a, b]
        for j in range(T):
            tau[j] = taun[j]
        for blk in range(nb):
            for a in range(m):
                for b in range(m):
                    S[blk, a, b] = Sn[blk, a, b]
        for blk in range(nb):
            for a in range(m):
                for b in range(m):
                    Z[blk, a, b] += ad * dZ[blk, a, b]
        for j in range(T):
            z[j] += ad * dz[j]
        it += 1
    return UNDECIDED



@njit
def ipm_decide(G: np.ndarray, h: np.ndarray, starts: np.ndarray, alpha: float, ybar: np.ndarray,
               cy: np.ndarray, L: np.ndarray, RV: np.ndarray, bb: np.ndarray, nrm2: np.ndarray,
               Mout: np.ndarray, pts: np.ndarray, mass: np.ndarray, info: np.ndarray) -> int:
    """Decide ``U <= alpha`` for the whitened union SDP (module doc).

    Parameters
    ----------
    G : numpy.ndarray, shape (T, k)
        Every obstacle's faces in whitened coordinates, unit rows, obstacle by obstacle.
    h : numpy.ndarray, shape (T,)
        Their offsets (``g_jᵀ z <= h_j`` inside).
    starts : numpy.ndarray of int64, shape (n + 1,)
        Obstacle ``i``'s faces are rows ``starts[i]:starts[i + 1]``.
    alpha : float
    ybar, cy, L : numpy.ndarray, shapes (k,), (k, k), (k, k)
        The step in the obstacles' coordinates ``y``: mean, covariance and its Cholesky factor
        (``z = L^-1 (y - ybar)``).
    RV, bb, nrm2 : numpy.ndarray, shapes (T, k), (T,), (T,)
        The faces in ``y`` (``RV y <= bb``) and their rows' squared norms (the law's points).
    Mout : numpy.ndarray, shape (k + 1, k + 1)
        Output: the certificate (whitened; shifted) when certified, the last iterate otherwise.
    pts, mass : numpy.ndarray, shapes (n, k), (n,)
        Output: the dual iterate's law (in ``y``) when refuted (and for the pool of laws).
    info : numpy.ndarray, shape (4,)
        Output: ``[value, iterations, relative gap, dual residual]``; ``value`` the proved bound (upper when
        certified, lower when refuted), else the last primal objective.

    Returns
    -------
    int
        ``CERTIFIED``, ``REFUTED`` or ``UNDECIDED``.
    """
    k = G.shape[1]
    m = k + 1
    n = starts.shape[0] - 1
    T = G.shape[0]
    nb = n + 1
    N = m * (m + 1) // 2
    P, Q = _pairs(m)
    Fmax = 1
    for i in range(n):
        Fmax = max(Fmax, starts[i + 1] - starts[i])
    nu = float(nb * m + T)
    Bf = np.empty((T, m, m))
    for j in range(T):
        _face_matrix(G[j], h[j], k, Bf[j])
    # Start: M = I + E, tau small enough that every S_i is comfortably positive definite;
    # Z = I / (n + 1) (then sum Z = I: M's dual constraints hold), z = 1.
    M = np.zeros((m, m))
    for a in range(m):
        M[a, a] = 1.0
    M[k, k] = 2.0
    tau = np.empty(T)
    for i in range(n):
        F = starts[i + 1] - starts[i]
        for j in range(starts[i], starts[i + 1]):
            tau[j] = 0.1 / (F * max(1.0, abs(h[j])))
    z = np.ones(T)
    Z = np.zeros((nb, m, m))
    for blk in range(nb):
        for a in range(m):
            Z[blk, a, a] = 1.0 / nb
    S = np.empty((nb, m, m))
    W = np.empty((nb, m, m))
    dS = np.empty((nb, m, m))
    dZ = np.empty((nb, m, m))
    dSa = np.empty((nb, m, m))
    dZa = np.empty((nb, m, m))
    Cb = np.empty((nb, m, m))
    Lb = np.empty((m, m))
    LS = np.zeros((nb, m, m))
    LZ = np.zeros((nb, m, m))
    T1 = np.empty((m, m))
    T2 = np.empty((m, m))
    Hmm = np.empty((N, N))
    Hs = np.empty((N, N))
    Ls = np.empty((N, N))
    Hmt = np.zeros((max(n, 1), N, Fmax))
    Htt = np.zeros((max(n, 1), Fmax, Fmax))
    Lt = np.zeros((max(n, 1), Fmax, Fmax))
    Y = np.zeros((max(n, 1), N, Fmax))
    U = np.empty((Fmax, m, m))
    rm = np.empty(N)
    rt = np.empty(T)
    dm = np.empty(N)
    dt = np.empty(T)
    dma = np.empty(N)
    dta = np.empty(T)
    dz = np.empty(T)
    dza = np.empty(T)
    tmp = np.empty(max(Fmax, k))
    Mn = np.empty((m, m))
    taun = np.empty(T)
    Sn = np.empty((nb, m, m))
    _slacks(M, tau, G, h, starts, k, S)
    info[0] = math.nan
    info[1] = 0.0
    info[2] = math.inf
    info[3] = math.inf
    check = True
    while True:
        code = _ipm_run(k, m, n, T, nb, N, P, Q, nu, Bf, M, tau, z, Z, S, W, dS, dZ, dSa, dZa, Cb, Lb, LS, LZ,
                        T1, T2, Hmm, Hs, Ls, Hmt, Htt, Lt, Y, U, rm, rt, dm, dt, dma, dta, dz, dza, tmp, Mn,
                        taun, Sn, G, h, starts, alpha, ybar, cy, L, RV, bb, nrm2, Mout, pts, mass, info,
                        check, MAX_ITERATIONS)
        if code == CANDIDATE_UPPER:
            # the primal iterate is interior: its shift by the eigenvalue deficit is a certificate
            upper = info[0] + m * _certificate(S, nb, m, M, T1, Mout)
            if upper <= alpha:
                _law(Z, n, k, ybar, L, RV, bb, starts, nrm2, pts, mass, tmp)
                best = upper
                # polish: a few more iterations give a tighter certificate (for the pool)
                it = int(info[1])
                for extra in range(POLISH):
                    if _ipm_run(k, m, n, T, nb, N, P, Q, nu, Bf, M, tau, z, Z, S, W, dS, dZ, dSa, dZa, Cb, Lb,
                                LS, LZ, T1, T2, Hmm, Hs, Ls, Hmt, Htt, Lt, Y, U, rm, rt, dm, dt, dma, dta, dz,
                                dza, tmp, Mn, taun, Sn, G, h, starts, alpha, ybar, cy, L, RV, bb, nrm2, Mout,
                                pts, mass, info, False, it + 1 + extra) != STEPPED:
                        break
                    v = info[0] + m * _certificate(S, nb, m, M, T1, Mn)
                    if not v <= best:
                        break
                    best = v
                    for a in range(m):
                        for b in range(m):
                            Mout[a, b] = Mn[a, b]
                    _law(Z, n, k, ybar, L, RV, bb, starts, nrm2, pts, mass, tmp)
                info[0] = best
                return CERTIFIED
        elif code == CANDIDATE_LOWER:
            _law(Z, n, k, ybar, L, RV, bb, starts, nrm2, pts, mass, tmp)
            lower = law_bound(pts.reshape((1, n, k)), mass.reshape((1, n)), 1, 0, ybar, cy, alpha)
            if lower > alpha:
                _certificate(S, nb, m, M, T1, Mout)  # a valid quadratic for the pool as well
                info[0] = min(lower, 1.0)
                return REFUTED
        else:
            return UNDECIDED
        check = False  # no proof at this iterate: step on

INSIDE, DETERMINISTIC = 3, 4


@njit
def ipm_step(mean: np.ndarray, cov: np.ndarray, V: np.ndarray, R: np.ndarray, b: np.ndarray, RV: np.ndarray,
             nrm2: np.ndarray, starts: np.ndarray, alpha: float, Mout: np.ndarray, pts: np.ndarray,
             mass: np.ndarray, info: np.ndarray) -> int:
    """:func:`ipm_decide` for one step in the original coordinates (what
    :meth:`PreparedUnionSDP.solve` does before its Clarabel solve, in compiled code).

    Parameters
    ----------
    mean, cov : numpy.ndarray, shapes (n,), (n, n)
    V : numpy.ndarray, shape (n, k)
        Orthonormal basis of the obstacles' rows.
    R, b : numpy.ndarray, shapes (T, n), (T,)
        Every obstacle's kept rows and offsets (``R xi <= b`` inside), obstacle by obstacle.
    RV, nrm2 : numpy.ndarray, shapes (T, k), (T,)
        ``R V`` and its rows' squared norms.
    starts : numpy.ndarray of int64, shape (n_obs + 1,)
    alpha : float
    Mout : numpy.ndarray, shape (n + 1, n + 1)
        Output: the certificate (or the iterate's quadratic) in the original coordinates when
        certified or refuted.
    pts, mass, info
        As for :func:`ipm_decide`.

    Returns
    -------
    int
        ``INSIDE`` (the mean is in an obstacle), ``DETERMINISTIC`` (no covariance on the rows'
        span), else :func:`ipm_decide`'s code.
    """
    n = mean.shape[0]
    k = V.shape[1]
    n_obs = starts.shape[0] - 1
    T = R.shape[0]
    for i in range(n_obs):
        inside = True
        for j in range(starts[i], starts[i + 1]):
            s = 0.0
            for a in range(n):
                s += R[j, a] * mean[a]
            if not s <= b[j]:
                inside = False
                break
        if inside:
            return INSIDE
    C = np.empty((n, n))
    trc = 0.0
    for a in range(n):
        for c in range(n):
            C[a, c] = 0.5 * (cov[a, c] + cov[c, a])
        trc += C[a, a]
    ybar = np.zeros(k)
    for a in range(k):
        for c in range(n):
            ybar[a] += V[c, a] * mean[c]
    CV = np.zeros((n, k))
    for a in range(n):
        for c in range(k):
            s = 0.0
            for d in range(n):
                s += C[a, d] * V[d, c]
            CV[a, c] = s
    cy = np.empty((k, k))
    for a in range(k):
        for c in range(k):
            s = 0.0
            for d in range(n):
                s += V[d, a] * CV[d, c]
            cy[a, c] = s
    tr = 0.0
    for a in range(k):
        for c in range(a):
            v = 0.5 * (cy[a, c] + cy[c, a])
            cy[a, c] = v
            cy[c, a] = v
        tr += cy[a, a]
    if tr <= 1e-300 * max(1.0, trc) or tr <= 0.0:
        return DETERMINISTIC
    if np.linalg.eigvalsh(cy)[0] < 1e-12 * tr:  # reduction._JITTER
        for a in range(k):
            cy[a, a] += 1e-12 * tr
    L = np.zeros((k, k))
    if not _chol(cy, k, L):
        return UNDECIDED
    # faces in whitened coordinates: unit rows and offsets
    G = np.empty((T, k))
    h = np.empty(T)
    for j in range(T):
        nn = 0.0
        for c in range(k):
            s = 0.0
            for a in range(k):
                s += RV[j, a] * L[a, c]
            G[j, c] = s
            nn += s * s
        sc = math.sqrt(nn)
        for c in range(k):
            G[j, c] /= sc
        s = b[j]
        for a in range(n):
            s -= R[j, a] * mean[a]
        h[j] = s / sc
    m = k + 1
    Mz = np.empty((m, m))
    code = ipm_decide(G, h, starts, alpha, ybar, cy, L, RV, b, nrm2, Mz, pts, mass, info)
    if code != CERTIFIED and code != REFUTED:
        return code
    # [z; 1] = Tm [xi; 1] with Tm = [[L^-1 V^T, -L^-1 ybar], [0, 1]]  =>  M = Tm^T Mz Tm
    Li = np.zeros((k, k))
    for i in range(k):
        Li[i, i] = 1.0 / L[i, i]
        for j in range(i):
            s = 0.0
            for q in range(j, i):
                s += L[i, q] * Li[q, j]
            Li[i, j] = -s / L[i, i]
    Tm = np.zeros((m, n + 1))
    for a in range(k):
        for c in range(n):
            s = 0.0
            for d in range(k):
                s += Li[a, d] * V[c, d]
            Tm[a, c] = s
        s = 0.0
        for d in range(k):
            s += Li[a, d] * ybar[d]
        Tm[a, n] = -s
    Tm[k, n] = 1.0
    MT = np.zeros((m, n + 1))
    for a in range(m):
        for c in range(n + 1):
            s = 0.0
            for d in range(m):
                s += Mz[a, d] * Tm[d, c]
            MT[a, c] = s
    for a in range(n + 1):
        for c in range(n + 1):
            s = 0.0
            for d in range(m):
                s += Tm[d, a] * MT[d, c]
            Mout[a, c] = s
    for a in range(n + 1):
        for c in range(a):
            v = 0.5 * (Mout[a, c] + Mout[c, a])
            Mout[a, c] = v
            Mout[c, a] = v
    return code


#: :func:`decide_belief`'s outcomes.
BY_CERTIFICATE, BY_LAW, SDP_CERTIFIED, SDP_REFUTED, SDP_TRIVIAL, SDP_NEEDED = 0, 1, 2, 3, 4, 5


@njit
def decide_belief(mean: np.ndarray, cov: np.ndarray, alpha: float, cert_M: np.ndarray, cert_state: np.ndarray,
                  cert_keep: bool, laws: bool, law_pts: np.ndarray, law_mass: np.ndarray,
                  law_state: np.ndarray, V: np.ndarray, R: np.ndarray, b: np.ndarray, RV: np.ndarray,
                  nrm2: np.ndarray, starts: np.ndarray, out: np.ndarray) -> int:
    """One belief's exact decision ``U <= alpha`` as :meth:`ofdr.risk.checker.RiskChecker.exact_decisions`
    takes it, in compiled code: the pool of certificates (``tr(M Omega) <= alpha`` accepts), then
    the pool of laws (a lower bound ``> alpha`` refuses; if ``laws``), then the compiled SDP
    (:func:`ipm_step`), whose certificate and law join the pools.

    ``cert_M``/``cert_state`` are a :class:`~ofdr.risk.union.CertificatePool`'s arrays (``cert_keep``:
    its capacity is positive), ``law_pts``/``law_mass``/``law_state`` a :class:`~ofdr.risk.lower.LawPool`'s;
    ``V`` … ``starts`` as for :func:`ipm_step`. ``out (2,)`` receives ``[value, pool bound]``: the
    decided value (the certificate's bound, the law's lower bound capped at 1, the SDP's proved
    bound) and the certificate pool's bound (``inf`` if empty).

    Returns
    -------
    int
        ``BY_CERTIFICATE`` (feasible), ``BY_LAW`` (infeasible), ``SDP_CERTIFIED`` (feasible),
        ``SDP_REFUTED`` (infeasible), ``SDP_TRIVIAL`` (the SDP had nothing to solve: the mean in an
        obstacle, or no uncertainty on the obstacles' span; the checker refuses it, as before)
        or ``SDP_NEEDED`` (no proof: the caller solves with Clarabel).
    """
    bnd = certificate_bound(cert_M, cert_state[0], mean, cov)
    out[1] = bnd
    if bnd <= alpha:
        out[0] = bnd
        return BY_CERTIFICATE
    n = mean.shape[0]
    k = V.shape[1]
    if laws and law_state[0] > 0:
        ybar = np.zeros(k)
        C = np.zeros((k, k))
        for a in range(k):
            for c in range(n):
                ybar[a] += V[c, a] * mean[c]
        for a in range(k):
            for c in range(k):
                s = 0.0
                for d in range(n):
                    t = 0.0
                    for e in range(n):
                        t += cov[d, e] * V[e, c]
                    s += V[d, a] * t
                C[a, c] = s
        cap = law_pts.shape[0]
        newest = (law_state[1] - 1) % cap
        lb = law_bound(law_pts, law_mass, law_state[0], newest, ybar, C, alpha)
        if lb > alpha:
            out[0] = min(lb, 1.0)
            return BY_LAW
    n_obs = starts.shape[0] - 1
    Mq = np.empty((n + 1, n + 1))
    pts = np.zeros((n_obs, k))
    mass = np.zeros(n_obs)
    info = np.zeros(4)
    code = ipm_step(mean, cov, V, R, b, RV, nrm2, starts, alpha, Mq, pts, mass, info)
    if code == INSIDE or code == DETERMINISTIC:
        out[0] = min(bnd, 1.0)
        return SDP_TRIVIAL
    if code != CERTIFIED and code != REFUTED:
        return SDP_NEEDED
    if laws:
        law_add(law_pts, law_mass, law_state, pts, mass)
    if cert_keep:
        certificate_add(cert_M, cert_state, Mq)
    out[0] = info[0]
    return SDP_CERTIFIED if code == CERTIFIED else SDP_REFUTED
