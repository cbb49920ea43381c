"""Lower bounds on the worst-case union probability from earlier SDPs' worst-case laws.

The exact union risk (DESIGN §9, :mod:`ofdr.risk.union`) is a supremum over laws with a step's
mean and covariance. Its SDP's dual names a worst-case law whose mass inside obstacle ``i`` can be
moved to one point, the barycentre ``x_i`` of that mass (a point of ``O_i``, which is convex),
without changing the law's mean or covariance budget: with ``e_i = [x_i; 1]`` and
``Omega = E[[y;1][y;1]^T]`` of the step,

    U(Omega) >= sum_i p_i   for every p >= 0 with  sum_i p_i e_i e_i^T <= Omega  (Loewner order),

because ``Omega - sum_i p_i e_i e_i^T`` is then the moment matrix of the rest of a law (mass
``1 - sum p``), so ``p_i`` at ``x_i`` plus that rest is a law with exactly the step's moments that
puts at least ``sum p`` in the union. The points ``x_i`` are fixed in the obstacles' own
coordinates, so the atoms of one step's SDP give a lower bound at **every** step — the mirror of
the certificate pool's upper bounds (:class:`ofdr.risk.union.CertificatePool`). A step whose lower
bound exceeds α is infeasible, exactly as the SDP would decide, without solving it.

For a pool entry (points ``x``, masses ``p``) the bound at a step is ``t sum p`` with ``t`` the
largest scale such that ``t sum p_i e_i e_i^T <= Omega`` (one small eigenvalue problem), then a few
multiplicative re-weightings of ``p`` (each re-scaled to feasibility, so every value tried is a
valid lower bound) for the entries that came closest.
"""

from __future__ import annotations

import math

import numpy as np

from ofdr.risk._jit import njit

#: Multiplicative re-weightings of the masses tried for the best entries.
REWEIGHT_ITERATIONS = 20
#: Entries (those of largest scaled bound) re-weighted.
REWEIGHT_ENTRIES = 4
#: Only entries whose scaled bound is at least this share of alpha are re-weighted.
REWEIGHT_FROM = 0.6
#: Relative safety factor on the scale ``t`` (eigenvalue rounding).
SCALE_SAFETY = 1.0 - 1e-9


@njit
def _top_eig(A: np.ndarray, k1: int, v: np.ndarray) -> float:
    """Largest eigenvalue of the symmetric PSD ``A (k1, k1)``; its unit eigenvector into ``v``.

    3 x 3 (2-D obstacles): closed form (trigonometric, absolute error ~ 1e-16 |A|) and the
    eigenvector from a cross product of two rows of ``A - lambda I``; otherwise LAPACK."""
    if k1 == 3:
        a00, a01, a02, a11, a12, a22 = A[0, 0], A[0, 1], A[0, 2], A[1, 1], A[1, 2], A[2, 2]
        p1 = a01 * a01 + a02 * a02 + a12 * a12
        q = (a00 + a11 + a22) / 3.0
        p2 = (a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2.0 * p1
        if not p2 > 0.0:  # a multiple of the identity
            v[0], v[1], v[2] = 1.0, 0.0, 0.0
            return q  # type: ignore[no-any-return, unused-ignore]  # numpy indexing is Any
        pp = math.sqrt(p2 / 6.0)
        b00, b11, b22 = (a00 - q) / pp, (a11 - q) / pp, (a22 - q) / pp
        b01, b02, b12 = a01 / pp, a02 / pp, a12 / pp
        r = 0.5 * (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02)
                   + b02 * (b01 * b12 - b11 * b02))  # det(B) / 2
        if r <= -1.0:
            phi = math.pi / 3.0
        elif r >= 1.0:
            phi = 0.0
        else:
            phi = math.acos(r) / 3.0
        lam = q + 2.0 * pp * math.cos(phi)
        # eigenvector: the largest cross product of two rows of A - lam I
        r0 = (a00 - lam, a01, a02)
        r1 = (a01, a11 - lam, a12)
        r2 = (a02, a12, a22 - lam)
        best = -1.0
        for (x, y) in ((r0, r1), (r0, r2), (r1, r2)):
            c0 = x[1] * y[2] - x[2] * y[1]
            c1 = x[2] * y[0] - x[0] * y[2]
            c2 = x[0] * y[1] - x[1] * y[0]
            nn = c0 * c0 + c1 * c1 + c2 * c2
            if nn > best:
                best = nn
                v[0], v[1], v[2] = c0, c1, c2
        if best > 0.0:
            nrm = math.sqrt(best)
            v[0] /= nrm
            v[1] /= nrm
            v[2] /= nrm
        else:
            v[0], v[1], v[2] = 1.0, 0.0, 0.0
        return lam  # type: ignore[no-any-return, unused-ignore]  # numpy indexing is Any
    lam, vec = np.linalg.eigh(A)
    for a in range(k1):
        v[a] = vec[a, k1 - 1]
    return lam[k1 - 1]  # type: ignore[no-any-return, unused-ignore]  # numpy indexing is Any


@njit
def _entry_bound(Et: np.ndarray, p: np.ndarray, m: int, k1: int, A: np.ndarray, v: np.ndarray) -> float:
    """``sum p / lambda_max(sum_j p_j Et_j Et_j^T)`` for whitened points ``Et (k1, m)`` (the
    binding direction into ``v``), times the safety factor; 0.0 if degenerate."""
    tot = 0.0
    for a in range(k1):
        for b in range(k1):
            A[a, b] = 0.0
    for j in range(m):
        pj = p[j]
        tot += pj
        for a in range(k1):
            ea = pj * Et[a, j]
            for b in range(a, k1):
                A[a, b] += ea * Et[b, j]
    for a in range(k1):
        for b in range(a):
            A[a, b] = A[b, a]
    top = _top_eig(A, k1, v)
    if not top > 0.0:
        return 0.0
    return SCALE_SAFETY * tot / top


@njit
def _whiten_entry(pts: np.ndarray, mass: np.ndarray, e: int, Li: np.ndarray, k: int, Et: np.ndarray,
                  p: np.ndarray) -> int:
    """Whitened homogeneous points ``Li [x; 1]`` of entry ``e`` with positive mass into
    ``Et (k + 1, m)`` and their masses into ``p``; returns ``m``."""
    m = 0
    for j in range(pts.shape[1]):
        w = mass[e, j]
        if w > 0.0:
            for a in range(k + 1):
                acc = Li[a, k]
                for b in range(k):
                    acc += Li[a, b] * pts[e, j, b]
                Et[a, m] = acc
            p[m] = w
            m += 1
    return m


@njit
def law_bound(pts: np.ndarray, mass: np.ndarray, size: int, newest: int, ybar: np.ndarray, C: np.ndarray,
              alpha: float) -> float:
    """Largest lower bound on the union's worst-case probability over the pool's first ``size``
    entries (``pts (cap, m, k)``, ``mass (cap, m)``, zero mass = unused; tried newest first from
    index ``newest``) at a step whose obstacle coordinates have mean ``ybar (k,)`` and
    covariance ``C (k, k)``; 0.0 if none applies. Stops as soon as a bound exceeds ``alpha``
    (the caller only needs to know that)."""
    k = ybar.shape[0]
    k1 = k + 1
    m_max = pts.shape[1]
    cap = pts.shape[0]
    # Cholesky of Omega = [[C + ybar ybar^T, ybar], [ybar^T, 1]] (positive definite for a
    # non-singular covariance; singular: no bound), then its inverse (lower triangular).
    L = np.zeros((k1, k1))
    for i in range(k1):
        for j in range(i + 1):
            if i < k and j < k:
                s = C[i, j] + ybar[i] * ybar[j]
            elif i == k and j == k:
                s = 1.0
            else:
                s = ybar[j] if i == k else ybar[i]
            for q in range(j):
                s -= L[i, q] * L[j, q]
            if i == j:
                if not s > 0.0:
                    return 0.0
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    Li = np.zeros((k1, k1))
    for i in range(k1):
        Li[i, i] = 1.0 / L[i, i]
        for j in range(i):
            acc = 0.0
            for q in range(j, i):
                acc += L[i, q] * Li[q, j]
            Li[i, j] = -acc / L[i, i]
    best = 0.0
    scores = np.zeros(size)
    Et = np.zeros((k1, m_max))
    p = np.zeros(m_max)
    A = np.zeros((k1, k1))
    v = np.zeros(k1)
    skip_below = REWEIGHT_FROM * alpha
    for r in range(size):
        e = (newest - r) % cap
        m = _whiten_entry(pts, mass, e, Li, k, Et, p)
        if m == 0:
            continue
        # The entry's bound is at most k1 sum p / tr(A) (the largest eigenvalue is at least the
        # mean one): when that is neither above the best so far nor enough to be re-weighted,
        # its eigenvalue is not needed (the result is the same).
        tot = 0.0
        tr = 0.0
        for j in range(m):
            tot += p[j]
            for a in range(k1):
                tr += p[j] * Et[a, j] * Et[a, j]
        if tr > 0.0:
            ub = tot * k1 / tr
            if ub <= best and ub <= skip_below:
                continue
        lb = _entry_bound(Et, p, m, k1, A, v)
        scores[r] = lb
        if lb > best:
            best = lb
            if best > alpha:
                return best
    # Re-weight the masses of the entries that came closest (each iterate is re-scaled: valid).
    order = np.argsort(-scores)
    g = np.zeros(m_max)
    for i in range(min(REWEIGHT_ENTRIES, size)):
        r = order[i]
        if not scores[r] > REWEIGHT_FROM * alpha:
            break
        e = (newest - r) % cap
        m = _whiten_entry(pts, mass, e, Li, k, Et, p)
        for _ in range(REWEIGHT_ITERATIONS):
            lb = _entry_bound(Et, p, m, k1, A, v)
            if lb > best:
                best = lb
                if best > alpha:
                    return best
            # grow the masses whose points load the binding direction least
            gm = 0.0
            for j in range(m):
                acc = 0.0
                for a in range(k1):
                    acc += v[a] * Et[a, j]
                g[j] = acc * acc
                gm += g[j]
            gm /= m
            if not gm > 0.0:
                break
            for j in range(m):
                p[j] = p[j] * math.exp(0.5 * (1.0 - g[j] / gm))
    return best


@njit
def law_add(pts_pool: np.ndarray, mass_pool: np.ndarray, state: np.ndarray, pts: np.ndarray,
            mass: np.ndarray) -> None:
    """Add one law to a pool's arrays (:meth:`LawPool.add`, also called by compiled code):
    ``state = [size, next slot]``; nothing if no mass is positive."""
    cap = pts_pool.shape[0]
    any_mass = False
    for j in range(mass.shape[0]):
        if mass[j] > 0.0:
            any_mass = True
    if not any_mass:
        return
    i = state[1]
    m, k = pts.shape[0], pts.shape[1]
    for j in range(pts_pool.shape[1]):
        mass_pool[i, j] = mass[j] if j < m else 0.0
        for a in range(pts_pool.shape[2]):
            pts_pool[i, j, a] = pts[j, a] if (j < m and a < k) else 0.0
    state[1] = (i + 1) % cap
    state[0] = min(state[0] + 1, cap)


class LawPool:
    """Point-mass laws of earlier SDPs (one point per obstacle, in the obstacles' coordinates
    ``y = V^T xi``), each a lower bound on the union at any step (module doc).

    Parameters
    ----------
    k : int
        Dimension of ``y``.
    n_points : int
        Points per entry (the obstacles of the SDP).
    capacity : int
        Entries kept (the oldest replaced first).

    Attributes
    ----------
    pts, mass : numpy.ndarray, shapes (capacity, n_points, k), (capacity, n_points)
    state : numpy.ndarray of int64, shape (2,)
        ``[size, next slot]``, an array so that compiled code (:func:`law_add`) updates it too.
    """

    def __init__(self, k: int, n_points: int, capacity: int = 128) -> None:
        self.pts = np.zeros((max(capacity, 1), max(n_points, 1), k))
        self.mass = np.zeros((max(capacity, 1), max(n_points, 1)))
        self.capacity = capacity
        self.state = np.zeros(2, dtype=np.int64)

    @property
    def size(self) -> int:
        """Laws held."""
        return int(self.state[0])

    @property
    def _next(self) -> int:
        return int(self.state[1])

    def add(self, pts: np.ndarray, mass: np.ndarray) -> None:
        """Add one law: ``pts (m, k)`` points, each inside its obstacle, ``mass (m,)`` >= 0."""
        if self.capacity == 0 or not np.any(mass > 0.0):
            return
        law_add(self.pts, self.mass, self.state, np.ascontiguousarray(pts, dtype=float),
                np.ascontiguousarray(mass, dtype=float))

    def bound(self, ybar: np.ndarray, C: np.ndarray, alpha: float) -> float:
        """A lower bound on the union's worst-case probability at a step (0.0: none known); the
        search stops once it exceeds ``alpha``."""
        if self.size == 0:
            return 0.0
        newest = (self._next - 1) % self.capacity
        return float(law_bound(self.pts, self.mass, self.size, newest,
                               np.ascontiguousarray(ybar, dtype=float), np.ascontiguousarray(C, dtype=float),
                               float(alpha)))
