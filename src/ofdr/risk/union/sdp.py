"""The exact union SDP: built and solved for one step (:func:`union_sdp`) and prepared once for
many steps against the same obstacles (:class:`PreparedUnionSDP`)."""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any, cast

import numpy as np

from ofdr.risk._jit import HAVE_NUMBA
from ofdr.risk.lower import law_bound
from ofdr.risk.union.ipm import CERTIFIED, DETERMINISTIC, INSIDE, REFUTED, ipm_step
from ofdr.risk.union.reduction import _JITTER, _RANK_TOL, ObstacleLike, _as_problem, _reduce, _Reduced
from ofdr.risk.union.solution import UnionSolution, solver_status_name


@functools.lru_cache(maxsize=64)
def _svec_index(m: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column of each entry of Clarabel's svec: upper triangle, column by column (cached)."""
    rows = np.array([i for j in range(m) for i in range(j + 1)], dtype=np.int64)
    cols = np.array([j for j in range(m) for i in range(j + 1)], dtype=np.int64)
    rows.setflags(write=False)
    cols.setflags(write=False)
    return rows, cols


def _smat(v: np.ndarray, m: int) -> np.ndarray:
    """Symmetric ``(m, m)`` matrix of a Clarabel svec (off-diagonals scaled by sqrt 2)."""
    rows, cols = _svec_index(m)
    vals = np.where(rows == cols, v, v / np.sqrt(2.0))
    out = np.zeros((m, m))
    out[rows, cols] = vals
    out[cols, rows] = vals
    return out


def _settings(tol: float) -> Any:
    import clarabel  # lazy: the solver (and scipy.sparse) load only when an SDP is solved

    s = clarabel.DefaultSettings()
    s.verbose = False
    s.tol_gap_abs = tol
    s.tol_gap_rel = tol
    s.tol_feas = tol
    s.tol_ktratio = 1e-7
    s.max_iter = 100
    s.presolve_enable = False
    s.chordal_decomposition_enable = False
    return s


@functools.lru_cache(maxsize=64)
def _sdp_structure(k: int, nf: tuple[int, ...]) -> tuple[
        np.ndarray, np.ndarray, tuple[int, int], np.ndarray, np.ndarray, tuple[np.ndarray, ...],
        tuple[np.ndarray, ...], np.ndarray, np.ndarray, int, int]:
    """The SDP's constant parts for a reduced dimension ``k`` and face counts ``nf``.

    Returns the CSC pattern of the constraint matrix (``indices``, ``indptr``, ``shape``), the
    permutation ``perm`` from the COO value order to CSC order, the template values, the COO
    slots where each obstacle's face normals and offsets go, ``b``, ``q`` and the cone sizes.
    """
    import scipy.sparse as sp

    m1 = k + 1
    N = m1 * (m1 + 1) // 2
    rows, cols = _svec_index(m1)
    diag_idx = np.flatnonzero(rows == cols)
    T = int(sum(nf))
    nvar = N + T
    off_last = k * (k + 1) // 2  # svec index of (0, k); (a, k) is off_last + a
    ii, jj, vv = [np.arange(N)], [np.arange(N)], [-np.ones(N)]  # block 0: s = svec(M) in PSD
    bvec = np.zeros(N * (1 + len(nf)) + T)
    g_slots, h_slots = [], []
    pos, t0 = N, N
    for i, F in enumerate(nf):
        r0 = N * (i + 1)
        ii.append(r0 + np.arange(N))
        jj.append(np.arange(N))
        vv.append(-np.ones(N))
        pos += N
        # -svec(G_j) on tau_ij: entries (a, k) -> g_a / sqrt 2 (svec scaling of g_a / 2), (k, k) -> -h
        a_rows = r0 + off_last + np.arange(k)
        ii.append(np.repeat(a_rows[None, :], F, axis=0).ravel())
        jj.append(np.repeat(t0 + np.arange(F), k))
        vv.append(np.zeros(F * k))
        g_slots.append(pos + np.arange(F * k))
        pos += F * k
        ii.append(np.full(F, r0 + N - 1))
        jj.append(t0 + np.arange(F))
        vv.append(np.zeros(F))
        h_slots.append(pos + np.arange(F))
        pos += F
        bvec[r0 + N - 1] = -1.0  # -svec(e e^T)
        t0 += F
    r0 = N * (1 + len(nf))
    ii.append(r0 + np.arange(T))
    jj.append(N + np.arange(T))
    vv.append(-np.ones(T))
    ii_a, jj_a, vv_a = np.concatenate(ii), np.concatenate(jj), np.concatenate(vv)
    shape = (bvec.size, nvar)
    order = sp.csc_matrix((np.arange(1, vv_a.size + 1, dtype=float), (ii_a, jj_a)), shape=shape)
    perm = order.data.astype(np.int64) - 1
    qvec = np.zeros(nvar)
    qvec[diag_idx] = 1.0  # tr(M Omega) with Omega = I
    return (order.indices.copy(), order.indptr.copy(), shape, perm, vv_a, tuple(g_slots),
            tuple(h_slots), bvec, qvec, N, T)


def _solve_reduced_sdp(red: _Reduced, tol: float
                       ) -> tuple[float, np.ndarray, list[np.ndarray], list[np.ndarray], Any]:
    """Solve the SDP in whitened coordinates (Omega = I). Returns (value, Mz, tau_z list, Z list, sol)."""
    import clarabel
    import scipy.sparse as sp

    k = red.k
    m1 = k + 1
    polys = red.polys
    nf = tuple(p.G.shape[0] for p in polys)
    indices, indptr, shape, perm, template, g_slots, h_slots, bvec, qvec, N, T = _sdp_structure(k, nf)
    vv = template.copy()
    for p, gs, hs in zip(polys, g_slots, h_slots, strict=True):
        vv[gs] = (-p.G / np.sqrt(2.0)).ravel()
        vv[hs] = p.h
    A = sp.csc_matrix((vv[perm], indices, indptr), shape=shape)
    P = sp.csc_matrix(shape[1:] * 2)
    cones = [clarabel.PSDTriangleConeT(m1) for _ in range(1 + len(polys))]
    if T:
        cones.append(clarabel.NonnegativeConeT(T))
    sol = clarabel.DefaultSolver(P, qvec, A, bvec, cones, _settings(tol)).solve()
    x = np.asarray(sol.x)
    z = np.asarray(sol.z)
    Mz = _smat(x[:N], m1)
    taus, t0 = [], N
    for F in nf:
        taus.append(x[t0:t0 + F].copy())
        t0 += F
    Zs = [_smat(z[N * i:N * (i + 1)], m1) for i in range(1 + len(polys))]
    return float(sol.obj_val), Mz, taus, Zs, sol


def _to_original(red: _Reduced, Mz: np.ndarray) -> np.ndarray:
    """Quadratic in the original coordinates: [z;1] = T [xi;1]  =>  M = T^T Mz T."""
    n, k = red.n, red.k
    T = np.zeros((k + 1, n + 1))
    Linv = np.linalg.inv(red.L)
    T[:k, :n] = Linv @ red.V.T
    T[:k, n] = -Linv @ red.ybar
    T[k, n] = 1.0
    M = T.T @ Mz @ T
    return cast(np.ndarray, 0.5 * (M + M.T))


def _trivial_solution(red: _Reduced, value: float, status: str) -> UnionSolution:
    n = red.n
    M = np.zeros((n + 1, n + 1))
    if value >= 1.0:
        M[n, n] = 1.0  # q = 1 everywhere
    tau = tuple(np.zeros(c) for c in red.row_counts)
    return UnionSolution(value=value, M=M, tau=tau, status=status, dim=red.k, solve_time=0.0)


def _union_sdp_reduced(red: _Reduced, tol: float) -> tuple[
        UnionSolution, tuple[np.ndarray, list[np.ndarray], list[np.ndarray]] | None]:
    if red.inside:
        return _trivial_solution(red, 1.0, "inside"), None
    if red.deterministic:
        return _trivial_solution(red, 0.0, "deterministic"), None
    if not red.polys:
        return _trivial_solution(red, 0.0, "empty"), None
    value, Mz, taus, Zs, sol = _solve_reduced_sdp(red, tol)
    tau_full = [np.zeros(c) for c in red.row_counts]
    for p, t in zip(red.polys, taus, strict=True):
        tau_full[p.index][p.rows] = t / p.scale
    out = UnionSolution(value=float(min(max(value, 0.0), 1.0)), M=_to_original(red, Mz), tau=tuple(tau_full),
                        status=solver_status_name(sol.status), dim=red.k, solve_time=float(sol.solve_time))
    return out, (Mz, taus, Zs)


def union_sdp(mean: np.ndarray, cov: np.ndarray, obstacles: Sequence[ObstacleLike], *,
              tol: float = 1e-9) -> UnionSolution:
    """Exact worst-case probability of the union of polyhedral obstacles (SDP, Clarabel).

    Parameters
    ----------
    mean : ndarray, shape (n,)
    cov : ndarray, shape (n, n)
        Positive semidefinite; may be singular in directions no obstacle uses (see the module
        notes for the jitter applied when it is singular on the obstacles' span).
    obstacles : sequence of (R, b)
        ``R`` shape (F_i, n), ``b`` shape (F_i,); obstacle ``{xi : R xi <= b}``.
    tol : float
        Clarabel's gap and feasibility tolerances (the value is accurate to about ``10 * tol``).

    Returns
    -------
    UnionSolution
        ``value`` is ``U``; ``M`` the certificate in the original coordinates (shape (n+1, n+1)).

    Notes
    -----
    The SDP is solved in the whitened reduced coordinates (``Omega = I``, unit face normals), with
    ``1 + n_obstacles`` PSD cones of size ``k + 1`` and one non-negative cone for the multipliers.
    """
    sol, _ = _union_sdp_reduced(_reduce(mean, cov, obstacles, geometry=False), tol)
    return sol


#: :meth:`PreparedUnionSDP.solve` with ``alpha``: the iterates decide once both objectives are
#: this far (relative) on one side of alpha and both residuals are below :data:`EARLY_RESIDUAL`.
EARLY_MARGIN = 0.002
EARLY_RESIDUAL = 1e-3


class PreparedUnionSDP:
    """:func:`union_sdp` for many steps against the same obstacles (the planner's exact decisions).

    What depends only on the obstacles is done once: validation, the basis ``V`` of the rows'
    span, the unit rows, the SDP's sparsity pattern, cones and settings (the constraint matrix's
    values are updated in place). :meth:`solve` then does what depends on the step: the
    whitening, the faces in whitened coordinates, one Clarabel solve and the certificate in the
    original coordinates — the same computation as :func:`union_sdp`, to rounding.

    Parameters
    ----------
    obstacles : sequence of (R, b)
        As for :func:`union_sdp`; validated here.
    dim : int
        Dimension ``n`` of the steps' random vector.
    tol : float
        As for :func:`union_sdp`.
    """

    def __init__(self, obstacles: Sequence[ObstacleLike], dim: int, tol: float = 1e-9) -> None:
        _, _, obs = _as_problem(np.zeros(dim), np.eye(dim), obstacles)
        self.n, self.tol = dim, tol
        self.obstacles = obs
        self.row_counts = tuple(len(b) for _, b in obs)
        kept = []
        # Each row's norm and each obstacle's largest, for all obstacles at once (a map's
        # thousands of pieces): a row is padding when its norm is ~0 against its obstacle's.
        counts = np.array(self.row_counts, dtype=np.intp)
        zero_all = empty = padded = np.zeros(0, bool)
        if obs and counts.min() > 0:
            norms = np.linalg.norm(np.concatenate([R for R, _ in obs]), axis=1)
            starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
            largest = np.maximum.reduceat(norms, starts)
            zero_all = norms <= 1e-12 * np.repeat(np.maximum(largest, 1e-300), counts)
            empty = np.logical_or.reduceat(zero_all & (np.concatenate([b for _, b in obs]) < 0.0), starts)
            padded = np.logical_or.reduceat(zero_all, starts)
        at = 0
        every: dict[int, np.ndarray] = {}  # all rows kept: one index array per row count
        for i, (R, b) in enumerate(obs):
            if zero_all.size:
                zero, at = zero_all[at:at + len(b)], at + len(b)
                if empty[i]:
                    continue
                if not padded[i]:
                    rows = every.get(len(b))
                    if rows is None:
                        rows = every[len(b)] = np.arange(len(b))
                    kept.append((i, rows, R, b))
                    continue
            else:
                norms_i = np.linalg.norm(R, axis=1)
                zero = norms_i <= 1e-12 * max(float(norms_i.max(initial=0.0)), 1e-300)
                if np.any(zero & (b < 0.0)):
                    continue
            rows = np.flatnonzero(~zero)
            kept.append((i, rows, R[rows], b[rows]))
        self._whole = any(len(rows) == 0 for _, rows, _, _ in kept)
        self._kept = [item for item in kept if len(item[1])]
        self._fallback = self._whole or not self._kept
        #: The last solve's worst-case law ``(points (m, k), masses (m,))`` (:meth:`_law`), or None.
        self.last_law: tuple[np.ndarray, np.ndarray] | None = None
        #: Decide with the compiled solver first (:mod:`ofdr.risk.union.ipm`; numba only).
        self.compiled = HAVE_NUMBA
        if self._fallback:  # degenerate obstacle sets: the general path handles them
            return
        Rs = np.concatenate([Rk for _, _, Rk, _ in self._kept])
        allrows = Rs / np.linalg.norm(Rs, axis=1, keepdims=True)
        _, sv, vt = np.linalg.svd(allrows, full_matrices=False)
        self.k = k = int(np.sum(sv > _RANK_TOL * sv[0]))
        self.V = vt[:k].T
        self._RV = [Rk @ self.V for _, _, Rk, _ in self._kept]
        self._nf = tuple(len(rows) for _, rows, _, _ in self._kept)
        self._A: Any = None
        self._solver: Any = None  # the last step's solver
        self._inside_rows: np.ndarray | None = None

    def _solver_parts(self) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...], tuple[np.ndarray, ...],
                                     np.ndarray, np.ndarray, int]:
        if self._A is None:
            import clarabel
            import scipy.sparse as sp

            (indices, indptr, shape, perm, template, g_slots, h_slots, bvec, qvec, N,
             T) = _sdp_structure(self.k, self._nf)
            self._A = sp.csc_matrix((template[perm], indices, indptr), shape=shape)
            self._P = sp.csc_matrix(shape[1:] * 2)
            self._cones = [clarabel.PSDTriangleConeT(self.k + 1) for _ in range(1 + len(self._nf))]
            if T:
                self._cones.append(clarabel.NonnegativeConeT(T))
            self._settings = _settings(self.tol)
            self._struct = (perm, template, g_slots, h_slots, bvec, qvec, N)
        return self._struct

    def solve(self, mean: np.ndarray, cov: np.ndarray, alpha: float | None = None,
              try_compiled: bool = True) -> UnionSolution:
        """The exact worst-case probability of the union at one step (see :func:`union_sdp`).

        With ``alpha``, only the decision ``U <= alpha`` is wanted: the interior-point method
        stops once its iterates lie clearly on one side of ``alpha`` (:data:`EARLY_MARGIN`), and
        the decision is then proved from the iterate alone: status ``"Certified"`` — the iterate's
        quadratic shifted by its eigenvalue deficit (in whitened coordinates) is a certificate
        with ``tr(M Omega) = value <= alpha``; ``"Refuted"`` — the iterate's dual names point
        masses inside the obstacles whose re-scaled law has exactly the step's moments and mass
        ``value > alpha`` (:mod:`ofdr.risk.lower`). ``M`` is a valid certificate in both cases.
        If neither proof holds the solve continues to the end (the exact value, as without
        ``alpha``).

        With ``alpha`` and numba the compiled solver (:mod:`ofdr.risk.union.ipm`) is asked first
        (unless ``try_compiled`` is False or :attr:`compiled` is): it returns the same two proofs
        from its own iterates, or nothing, and then Clarabel solves as above.
        """
        self.last_law = None
        if self._fallback:
            return union_sdp(mean, cov, self.obstacles, tol=self.tol)
        mean = np.asarray(mean, dtype=float)
        cov = np.asarray(cov, dtype=float)
        cov = 0.5 * (cov + cov.T)
        n, k, V = self.n, self.k, self.V
        if self._inside_rows is None:
            self.rows()
        if alpha is not None and self.compiled and try_compiled:
            decided = self._compiled_decision(mean, cov, alpha)
            if decided is not None:
                return decided
        for _, _, Rk, bk in self._kept:
            if np.all(Rk @ mean <= bk):
                return self._trivial(1.0, "inside")
        ybar = V.T @ mean
        cy = V.T @ cov @ V
        cy = 0.5 * (cy + cy.T)
        tr = float(np.trace(cy))
        if tr <= 1e-300 * max(1.0, float(np.trace(cov))) or tr <= 0.0:
            return self._trivial(0.0, "deterministic")
        if np.linalg.eigvalsh(cy)[0] < _JITTER * tr:
            cy = cy + _JITTER * tr * np.eye(k)
        L = np.linalg.cholesky(cy)
        perm, template, g_slots, h_slots, bvec, qvec, N = self._solver_parts()
        # Faces in whitened coordinates: unit rows G and offsets h (obstacle by obstacle, the
        # arithmetic of union_sdp, so that both give the same values to the last digit).
        vv = template.copy()
        Gs, hs_, scales = [], [], []
        for (_, _, Rk, bk), RV, gs, hs in zip(self._kept, self._RV, g_slots, h_slots, strict=True):
            Gt = RV @ L
            sc = np.linalg.norm(Gt, axis=1)
            G1, h1 = Gt / sc[:, None], (bk - Rk @ mean) / sc
            vv[gs] = (-G1 / np.sqrt(2.0)).ravel()
            vv[hs] = h1
            Gs.append(G1)
            hs_.append(h1)
            scales.append(sc)
        scale = np.concatenate(scales)
        self._A.data[:] = vv[perm]
        import clarabel

        # A new solver each step: Clarabel's update() would keep the first step's equilibration,
        # so values would differ from union_sdp's in the last digits (and M, not unique, by more).
        # Measured (issue 23, clarabel 0.11.1): update() saves ~0.14 ms of ~0.87 ms per SDP, but
        # values move by up to 1e-9, M by 3e-5 (relative), a status now and then (Solved vs
        # AlmostSolved), and the planner's trees with them.
        self._solver = clarabel.DefaultSolver(self._P, qvec, self._A, bvec, self._cones, self._settings)
        m1 = k + 1
        sol = None
        if alpha is not None:
            early, sol = self._early(alpha, N, ybar, cy, L, np.vstack(Gs), np.concatenate(hs_))
            if early is not None:
                return early
        if sol is None:
            if alpha is not None:  # stopped without a proof: solved again, from scratch, to the end
                self._solver = clarabel.DefaultSolver(self._P, qvec, self._A, bvec, self._cones,
                                                      self._settings)
            sol = self._solver.solve()
        x = np.asarray(sol.x)
        Mz = _smat(x[:N], m1)
        self.last_law = self._law(np.asarray(sol.z), N, ybar, L)
        tau_full = [np.zeros(c) for c in self.row_counts]
        t0 = N
        for (i, rows, _, _), F in zip(self._kept, self._nf, strict=True):
            tau_full[i][rows] = x[t0:t0 + F] / scale[t0 - N:t0 - N + F]
            t0 += F
        Tm = np.zeros((k + 1, n + 1))
        Linv = np.linalg.inv(L)
        Tm[:k, :n] = Linv @ V.T
        Tm[:k, n] = -Linv @ ybar
        Tm[k, n] = 1.0
        M = Tm.T @ Mz @ Tm
        return UnionSolution(value=float(min(max(float(sol.obj_val), 0.0), 1.0)), M=0.5 * (M + M.T),
                             tau=tuple(tau_full), status=solver_status_name(sol.status), dim=k,
                             solve_time=float(sol.solve_time))

    def rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The arrays of the compiled decision (:func:`ofdr.risk.union.ipm.ipm_step`), made on the
        first request: ``(V, R, b, RV, nrm2, starts)`` — the basis of the rows' span
        (contiguous), every kept row and offset stacked obstacle by obstacle, the rows in the span's
        coordinates and their squared norms, and each obstacle's first row."""
        if self._inside_rows is None:  # every kept row stacked (also for _law)
            self._inside_rows = np.vstack([Rk for _, _, Rk, _ in self._kept])
            self._inside_b = np.concatenate([bk for _, _, _, bk in self._kept])
            self._inside_starts = np.cumsum((0,) + self._nf[:-1])
            self._RV_all = np.vstack(self._RV)
            self._row_obstacle = np.repeat(np.arange(len(self._nf)), self._nf)
            self._RV_nrm2 = np.einsum("fk,fk->f", self._RV_all, self._RV_all)
            self._starts = np.concatenate([[0], np.cumsum(self._nf)]).astype(np.int64)
            self._V_c = np.ascontiguousarray(self.V)
        return self._V_c, self._inside_rows, self._inside_b, self._RV_all, self._RV_nrm2, self._starts

    def _compiled_decision(self, mean: np.ndarray, cov: np.ndarray, alpha: float) -> UnionSolution | None:
        """The decision ``U <= alpha`` proved by the compiled solver (:func:`ofdr.risk.union.ipm.ipm_step`:
        the same reduction, whitening and proofs as this class's Clarabel path), or None when it
        found no proof (the caller then solves with Clarabel)."""
        n, k, n_obs = self.n, self.k, len(self._nf)
        M = np.empty((n + 1, n + 1))
        pts = np.zeros((n_obs, k))
        mass = np.zeros(n_obs)
        info = np.zeros(4)
        V, R, b, RV, nrm2, starts = self.rows()
        code = ipm_step(np.ascontiguousarray(mean), np.ascontiguousarray(cov), V, R, b, RV, nrm2, starts,
                            float(alpha), M, pts, mass, info)
        if code == INSIDE:
            return self._trivial(1.0, "inside")
        if code == DETERMINISTIC:
            return self._trivial(0.0, "deterministic")
        if code != CERTIFIED and code != REFUTED:
            return None
        self.last_law = pts, mass
        status = "Certified" if code == CERTIFIED else "Refuted"
        return UnionSolution(value=float(info[0]), M=M, tau=tuple(np.zeros(c) for c in self.row_counts),
                             status=status, dim=k, solve_time=0.0)

    def _to_original(self, Mz: np.ndarray, ybar: np.ndarray, L: np.ndarray) -> np.ndarray:
        """The quadratic ``[z;1]^T Mz [z;1]`` with ``z = L^{-1}(V^T xi - ybar)`` as a matrix in ``xi``."""
        n, k = self.n, self.k
        Tm = np.zeros((k + 1, n + 1))
        Linv = np.linalg.inv(L)
        Tm[:k, :n] = Linv @ self.V.T
        Tm[:k, n] = -Linv @ ybar
        Tm[k, n] = 1.0
        M = Tm.T @ Mz @ Tm
        return cast(np.ndarray, 0.5 * (M + M.T))

    def _early(self, alpha: float, N: int, ybar: np.ndarray, cy: np.ndarray, L: np.ndarray,
               G: np.ndarray, h: np.ndarray) -> tuple[UnionSolution | None, Any]:
        """Solve until the iterates decide ``U <= alpha`` and prove the decision (see :meth:`solve`).

        Returns ``(decided, None)``; or ``(None, sol)`` when the solver ended by itself (``sol`` its
        solution); or ``(None, None)`` when neither proof holds (the caller solves again)."""

        lo, hi = alpha * (1.0 - EARLY_MARGIN), alpha * (1.0 + EARLY_MARGIN)

        def decided(info: Any) -> bool:
            if info.iterations < 2 or info.res_primal > EARLY_RESIDUAL or info.res_dual > EARLY_RESIDUAL:
                return False
            cp, cd = info.cost_primal, info.cost_dual
            return cast(bool, max(cp, cd) < lo or min(cp, cd) > hi)

        import clarabel

        solver = self._solver
        solver.set_termination_callback(decided)
        try:
            sol = solver.solve()
        finally:
            solver.unset_termination_callback()
        if sol.status != clarabel.SolverStatus.CallbackTerminated:
            return None, sol  # ended by itself (solved, or failed)
        k = self.k
        m1 = k + 1
        x = np.asarray(sol.x)
        Mz = _smat(x[:N], m1)
        tau = np.maximum(x[N:], 0.0)
        # Certificate: q(z) >= 0 and q >= 1 on every obstacle hold exactly after adding c I, c the
        # largest eigenvalue deficit of Mz and of Mz - e e^T + sum_j tau_j [[0, g_j/2], [g_j^T/2, -h_j]]
        # (whitened unit rows g_j, offsets h_j: the SDP's own data at this step).
        nk = len(self._kept)
        C = np.repeat(Mz[None], nk + 1, axis=0)
        g = np.zeros((nk, k))
        np.add.at(g, self._row_obstacle, tau[:, None] * G)
        th = np.zeros(nk)
        np.add.at(th, self._row_obstacle, tau * h)
        C[1:, :k, k] += 0.5 * g
        C[1:, k, :k] += 0.5 * g
        C[1:, k, k] -= 1.0 + th
        deficit = max(0.0, -float(np.linalg.eigvalsh(C)[:, 0].min()))
        Mc = Mz + (deficit * (1.0 + 1e-9) + 1e-15) * np.eye(m1)
        M = self._to_original(Mc, ybar, L)
        upper = float(np.trace(Mc))  # tr(Mc Omega_z) with Omega_z = I here (<= it with a jitter)
        self.last_law = pts, mass = self._law(np.asarray(sol.z), N, ybar, L)
        tau_full = tuple(np.zeros(c) for c in self.row_counts)
        if upper <= alpha:
            return UnionSolution(value=upper, M=M, tau=tau_full, status="Certified", dim=k,
                                 solve_time=float(sol.solve_time)), None
        lower = float(law_bound(pts[None], mass[None], 1, 0, ybar, cy, alpha))
        if lower > alpha:
            return UnionSolution(value=min(lower, 1.0), M=M, tau=tau_full, status="Refuted", dim=k,
                                 solve_time=float(sol.solve_time)), None
        self.last_law = None
        return None, None

    def _law(self, z: np.ndarray, N: int, ybar: np.ndarray, L: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The worst-case law read off the SDP's dual (:mod:`ofdr.risk.lower`): for each obstacle
        the barycentre of its mass, in ``y = V^T xi`` coordinates (moved inside the obstacle if the
        solver left it outside by its tolerance; dropped if that fails), and the mass."""
        k = self.k
        nk = len(self._kept)
        # Obstacle j's dual matrix Z_j is cone j + 1; in svec order its (k, k) entry is the last and
        # its (a, k) entries (a < k) are at off + a, scaled by sqrt 2.
        off = k * (k + 1) // 2
        zc = z[N:N * (nk + 1)].reshape(nk, N)
        mass = zc[:, N - 1].copy()
        use = mass > 1e-8  # smaller masses add nothing to a bound (and their barycentres are noise)
        mass[~use] = 0.0
        w = np.where(use, mass, 1.0)
        pts = ybar + ((zc[:, off:off + k] / np.sqrt(2.0)) / w[:, None]) @ L.T
        # Points the solver left outside by its tolerance: moved across each violated face, all
        # obstacles at once (a few rounds for faces that are not orthogonal), then checked.
        RVa, ba, rows_of = self._RV_all, self._inside_b, self._row_obstacle
        eps = 1e-12 * (1.0 + np.abs(ba))
        for _ in range(4):
            viol = np.einsum("fk,fk->f", RVa, pts[rows_of]) - ba
            bad = (viol > 0.0) & use[rows_of]
            if not bad.any():
                break
            step = np.where(bad, (viol + eps) / self._RV_nrm2, 0.0)
            delta = np.zeros_like(pts)
            np.add.at(delta, rows_of, -step[:, None] * RVa)
            pts += delta
        else:
            viol = np.einsum("fk,fk->f", RVa, pts[rows_of]) - ba
        outside = np.maximum.reduceat(viol, self._inside_starts) > 0.0
        mass[outside] = 0.0
        return pts, mass

    def _trivial(self, value: float, status: str) -> UnionSolution:
        M = np.zeros((self.n + 1, self.n + 1))
        if value >= 1.0:
            M[self.n, self.n] = 1.0
        return UnionSolution(value=value, M=M, tau=tuple(np.zeros(c) for c in self.row_counts),
                             status=status, dim=self.k, solve_time=0.0)
