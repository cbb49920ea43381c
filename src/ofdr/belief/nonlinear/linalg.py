"""Small dense matrix helpers of the nonlinear kernels, in plain loops (the matrices are a few
rows wide: BLAS calls and allocation would cost more than the arithmetic)."""

from __future__ import annotations

import math

import numpy as np

from ofdr.risk._jit import njit, njit_inline, njit_leaf


@njit_inline
def _clip(a: float, lo: float, hi: float) -> float:
    return lo if a < lo else (hi if a > hi else a)


@njit_leaf
def mm_into(A: np.ndarray, B: np.ndarray, out: np.ndarray) -> None:
    """``out = A @ B`` in plain loops: for the few-by-few matrices here a BLAS call costs more than
    the arithmetic."""
    mm_sized(A, B, out, A.shape[0], A.shape[1], B.shape[1])


@njit_inline
def mm_sized(A: np.ndarray, B: np.ndarray, out: np.ndarray, n: int, k: int, m: int) -> None:
    """:func:`mm_into` of an ``(n, k)`` by a ``(k, m)`` matrix: inlined with sizes that callers
    know as constants (the compiler then unrolls the loops), the same numbers."""
    for i in range(n):
        for j in range(m):
            out[i, j] = 0.0
    for i in range(n):
        for l in range(k):
            a = A[i, l]
            if a != 0.0:
                for j in range(m):
                    out[i, j] += a * B[l, j]


@njit_leaf
def mmt_into(A: np.ndarray, B: np.ndarray, out: np.ndarray) -> None:
    """``out = A @ B.T`` in plain loops."""
    mmt_sized(A, B, out, A.shape[0], A.shape[1], B.shape[0])


@njit_inline
def mmt_sized(A: np.ndarray, B: np.ndarray, out: np.ndarray, n: int, k: int, m: int) -> None:
    """:func:`mmt_into` of an ``(n, k)`` by the transpose of an ``(m, k)`` matrix (see :func:`mm_sized`)."""
    for i in range(n):
        for j in range(m):
            acc = 0.0
            for l in range(k):
                acc += A[i, l] * B[j, l]
            out[i, j] = acc


@njit_leaf
def copy_into(src: np.ndarray, dst: np.ndarray) -> None:
    """``dst[:, :] = src`` for 2-D arrays in plain loops (a leaf function cannot assign arrays)."""
    for i in range(src.shape[0]):
        for j in range(src.shape[1]):
            dst[i, j] = src[i, j]


@njit
def mm(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A @ B`` (:func:`mm_into` into a new array)."""
    out = np.empty((A.shape[0], B.shape[1]))
    mm_into(A, B, out)
    return out


@njit
def mmt(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A @ B.T`` (:func:`mmt_into` into a new array)."""
    out = np.empty((A.shape[0], B.shape[0]))
    mmt_into(A, B, out)
    return out


@njit_inline
def _chol_inplace(M: np.ndarray, Lc: np.ndarray) -> bool:
    """Cholesky factor of ``M`` into ``Lc`` (lower); False unless ``M`` is positive definite."""
    return chol_sized(M, Lc, M.shape[0])


@njit_inline
def chol_sized(M: np.ndarray, Lc: np.ndarray, n: int) -> bool:
    """:func:`_chol_inplace` of an ``(n, n)`` matrix (see :func:`mm_sized`)."""
    for j in range(n):
        d = M[j, j]
        for k in range(j):
            d -= Lc[j, k] * Lc[j, k]
        if not d > 0.0:
            return False
        Lc[j, j] = math.sqrt(d)
        for i in range(j + 1, n):
            acc = M[i, j]
            for k in range(j):
                acc -= Lc[i, k] * Lc[j, k]
            Lc[i, j] = acc / Lc[j, j]
    return True


@njit_inline
def _chol_apply(Lc: np.ndarray, x: np.ndarray) -> None:
    """``x ← (Lc Lcᵀ)⁻¹ x`` in place (one right-hand side)."""
    chol_apply_sized(Lc, x, Lc.shape[0])


@njit_inline
def chol_apply_sized(Lc: np.ndarray, x: np.ndarray, n: int) -> None:
    """:func:`_chol_apply` with an ``(n, n)`` factor (see :func:`mm_sized`)."""
    for i in range(n):
        acc = x[i]
        for k in range(i):
            acc -= Lc[i, k] * x[k]
        x[i] = acc / Lc[i, i]
    for i in range(n - 1, -1, -1):
        acc = x[i]
        for k in range(i + 1, n):
            acc -= Lc[k, i] * x[k]
        x[i] = acc / Lc[i, i]


@njit
def chol_solve(M: np.ndarray, Rhs: np.ndarray) -> tuple[bool, np.ndarray]:
    """``M⁻¹ Rhs`` by Cholesky in plain loops; ``(ok, X)`` with ``ok`` False unless ``M`` is
    positive definite."""
    n = M.shape[0]
    Lc = np.zeros((n, n))
    X = Rhs.copy()
    if not _chol_inplace(M, Lc):
        return False, X
    col = np.empty(n)
    for c in range(X.shape[1]):
        for i in range(n):
            col[i] = X[i, c]
        _chol_apply(Lc, col)
        for i in range(n):
            X[i, c] = col[i]
    return True, X
