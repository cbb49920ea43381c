"""The closed loop of true state and estimate under the Kalman filter + LQR policy (DESIGN §2).

``[Z; Ẑ]+ = Ā [Z; Ẑ] + B̄ k + Ḡ [w; v]``: one step, and an independent step-by-step propagation of a
given policy's moments (the check that a result's policy reproduces its path).
"""

from __future__ import annotations

import numpy as np

from ofdr.risk._jit import njit, njit_inline, njit_leaf


@njit
def closed_loop_blocks(A: np.ndarray, BK: np.ndarray, LC: np.ndarray, LCA: np.ndarray, G: np.ndarray,
                       LCG: np.ndarray, LH: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(Ā, Ḡ)`` of :func:`closed_loop` from the step's products (the one layout of the blocks).

    ``BK = B K``, ``LC = L C``, ``LCA = L C A``, ``LCG = L C G``, ``LH = L H``: computed by the
    caller (numpy's ``@`` in :func:`closed_loop`, the compiled kernels' own products in
    :mod:`ofdr.belief.nonlinear`), so that each keeps its arithmetic to the last bit. The compiled
    kernels write the same blocks in place (:func:`closed_loop_blocks_into`).
    """
    nz, q = G.shape
    Abar = np.empty((2 * nz, 2 * nz))
    Abar[:nz, :nz] = A
    Abar[:nz, nz:] = BK
    Abar[nz:, :nz] = LCA
    Abar[nz:, nz:] = A - LCA + BK
    Gbar = np.zeros((2 * nz, q + LH.shape[1]))
    Gbar[:nz, :q] = G
    Gbar[nz:, :q] = LCG
    Gbar[nz:, q:] = LH
    return Abar, Gbar


@njit_leaf
def closed_loop_blocks_into(A: np.ndarray, BK: np.ndarray, LCA: np.ndarray, G: np.ndarray, LCG: np.ndarray,
                            LH: np.ndarray, Abar: np.ndarray, Gbar: np.ndarray) -> None:
    """:func:`closed_loop_blocks` written into ``Abar (2nz, 2nz)`` and ``Gbar (2nz, q + r)`` in
    plain loops (the compiled kernels' form: no allocation; the same layout and the same
    ``A − LCA + BK``, so the same bits)."""
    closed_loop_blocks_sized(A, BK, LCA, G, LCG, LH, Abar, Gbar, G.shape[0], G.shape[1], LH.shape[1])


@njit_inline
def closed_loop_blocks_sized(A: np.ndarray, BK: np.ndarray, LCA: np.ndarray, G: np.ndarray, LCG: np.ndarray,
                             LH: np.ndarray, Abar: np.ndarray, Gbar: np.ndarray, nz: int, q: int,
                             r: int) -> None:
    """:func:`closed_loop_blocks_into` with its sizes as arguments (inlined where they are known
    constants: :mod:`ofdr.belief.nonlinear.ekf`)."""
    for i in range(nz):
        for j in range(nz):
            Abar[i, j] = A[i, j]
            Abar[i, nz + j] = BK[i, j]
            Abar[nz + i, j] = LCA[i, j]
            Abar[nz + i, nz + j] = A[i, j] - LCA[i, j] + BK[i, j]
        for j in range(q):
            Gbar[i, j] = G[i, j]
            Gbar[nz + i, j] = LCG[i, j]
        for j in range(r):
            Gbar[i, q + j] = 0.0
            Gbar[nz + i, q + j] = LH[i, j]


#: :func:`closed_loop_blocks` as plain Python (numpy callers need no compiled code).
_blocks = getattr(closed_loop_blocks, "py_func", closed_loop_blocks)


def closed_loop(
    A: np.ndarray, B: np.ndarray, C: np.ndarray, G: np.ndarray, H: np.ndarray,
    K: np.ndarray, L: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """One step of true state and estimate stacked, ``[Z; Ẑ]+ = Ā [Z; Ẑ] + B̄ k + Ḡ [w; v]``.

    Parameters
    ----------
    A, B, C, G, H : numpy.ndarray
        Z-space model, shapes (nz, nz), (nz, m), (p, nz), (nz, q), (p, r).
    K : numpy.ndarray, shape (m, nz)
        Feedback gain of the step.
    L : numpy.ndarray, shape (nz, p)
        Kalman gain applied with the step's measurement.

    Returns
    -------
    Abar : numpy.ndarray, shape (2 nz, 2 nz)
    Gbar : numpy.ndarray, shape (2 nz, q + r)
    """
    LC = L @ C
    # Blocks filled in place (np.block's bookkeeping cost more than the products at nz = 4).
    return _blocks(A, B @ K, LC, LC @ A, G, LC @ G, L @ H)


def propagate_policy(
    A: np.ndarray, B: np.ndarray, G: np.ndarray, C: np.ndarray, H: np.ndarray,
    W: np.ndarray, V: np.ndarray, root_mean: np.ndarray, root_cov: np.ndarray,
    K: np.ndarray, k: np.ndarray, L: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of the true state under a given output-feedback policy.

    An independent, step-by-step implementation of the closed loop (true state and estimate
    stacked), used to check that a result's policy reproduces its path.

    Parameters
    ----------
    A, B, G, C, H : numpy.ndarray
        Z-space model, shapes (nz, nz), (nz, m), (nz, q), (p, nz), (p, r).
    W, V : numpy.ndarray
        Process and measurement noise covariances, (q, q) and (r, r).
    root_mean : numpy.ndarray, shape (nz,)
        Mean of the true state at the root; the root estimate equals it.
    root_cov : numpy.ndarray, shape (nz, nz)
        Covariance of the true state around the (known) root estimate.
    K : numpy.ndarray, shape (N, m, nz)
    k : numpy.ndarray, shape (N, m)
    L : numpy.ndarray, shape (N, nz, p)

    Returns
    -------
    mean : numpy.ndarray, shape (N + 1, nz)
    cov : numpy.ndarray, shape (N + 1, nz, nz)
    """
    nz = A.shape[0]
    N = K.shape[0]
    mz = np.concatenate([root_mean, root_mean])
    Pi = np.zeros((2 * nz, 2 * nz))
    Pi[:nz, :nz] = root_cov
    means, covs = [root_mean.copy()], [root_cov.copy()]
    for t in range(N):
        # True: z+ = A z + B (K ẑ + k) + G w;  estimate: ẑ+ = ẑ⁻ + L (C z+ + H v − C ẑ⁻).
        Az = np.zeros((2 * nz, 2 * nz))
        Az[:nz, :nz] = A
        Az[:nz, nz:] = B @ K[t]
        pred = np.hstack([np.zeros((nz, nz)), A + B @ K[t]])
        true_next = Az[:nz]
        Az[nz:] = pred + L[t] @ C @ (true_next - pred)
        q, r = G.shape[1], H.shape[1]
        Gz = np.zeros((2 * nz, q + r))
        Gz[:nz, :q] = G
        Gz[nz:, :q] = L[t] @ C @ G
        Gz[nz:, q:] = L[t] @ H
        bz = np.concatenate([B @ k[t], B @ k[t]])
        noise = np.zeros((q + r, q + r))
        noise[:q, :q], noise[q:, q:] = W, V
        mz = Az @ mz + bz
        Pi = Az @ Pi @ Az.T + Gz @ noise @ Gz.T
        means.append(mz[:nz].copy())
        covs.append(Pi[:nz, :nz].copy())
    return np.array(means), np.array(covs)
