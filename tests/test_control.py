"""LQR tracking and Kalman filter against closed-form and brute-force computations."""

from __future__ import annotations

import numpy as np

from ofdr.belief.kalman import kalman_predict, kalman_update
from ofdr.belief.lqr import lqr_tracking
from ofdr.problem.builtin import double_integrator


def _qp_optimal_inputs(A, B, Q, R, QT, T, x0, xs):
    """Solve the finite-horizon tracking problem as one least-squares problem in u_0..u_{T-1}."""
    n, m = B.shape
    # x_t = A^t x0 + sum_{s<t} A^{t-1-s} B u_s  ->  X = Sx x0 + Su U
    Sx = np.vstack([np.linalg.matrix_power(A, t) for t in range(T + 1)])
    Su = np.zeros(((T + 1) * n, T * m))
    for t in range(1, T + 1):
        for s in range(t):
            Su[t * n:(t + 1) * n, s * m:(s + 1) * m] = np.linalg.matrix_power(A, t - 1 - s) @ B
    Wx = np.zeros(((T + 1) * n, (T + 1) * n))
    for t in range(T):
        Wx[t * n:(t + 1) * n, t * n:(t + 1) * n] = Q
    Wx[T * n:, T * n:] = QT
    Wu = np.kron(np.eye(T), R)
    Xs = np.tile(xs, T + 1)
    H = Su.T @ Wx @ Su + Wu
    g = Su.T @ Wx @ (Sx @ x0 - Xs)
    U = -np.linalg.solve(H, g)
    X = Sx @ x0 + Su @ U
    cost = (X - Xs) @ Wx @ (X - Xs) + U @ Wu @ U
    return U.reshape(T, m), cost


def test_lqr_matches_brute_force_qp():
    A, B = double_integrator(0.1)
    Q = np.diag([40.0, 40.0, 2.0, 2.0])
    R = 0.02 * np.eye(2)
    QT = np.diag([100.0, 100.0, 2.0, 2.0])
    T = 5
    g = lqr_tracking(A, B, Q, R, QT, T)
    rng = np.random.default_rng(1)
    for _ in range(5):
        x0 = rng.normal(size=4)
        xs = np.r_[rng.normal(size=2), 0.0, 0.0]
        U_qp, cost_qp = _qp_optimal_inputs(A, B, Q, R, QT, T, x0, xs)
        x, cost = x0.copy(), 0.0
        for t in range(T):
            u = g.K[t] @ x + g.F[t] @ xs
            np.testing.assert_allclose(u, U_qp[t], rtol=1e-8, atol=1e-8)
            cost += (x - xs) @ Q @ (x - xs) + u @ R @ u
            x = A @ x + B @ u
        cost += (x - xs) @ QT @ (x - xs)
        np.testing.assert_allclose(cost, cost_qp, rtol=1e-9)


def test_lqr_cost_to_go_hessian_is_p0():
    """The optimal cost is quadratic in x0 with Hessian 2 P0 (checked by finite differences)."""
    A, B = double_integrator(0.1)
    Q, R = np.diag([40.0, 40.0, 2.0, 2.0]), 0.02 * np.eye(2)
    g = lqr_tracking(A, B, Q, R, Q, 5)
    xs = np.zeros(4)
    e = np.eye(4)
    for i in range(4):
        for j in range(4):
            c = [_qp_optimal_inputs(A, B, Q, R, Q, 5, s1 * e[i] + s2 * e[j], xs)[1]
                 for s1, s2 in ((1, 1), (1, -1), (-1, 1), (-1, -1))]
            hess = (c[0] - c[1] - c[2] + c[3]) / 4
            np.testing.assert_allclose(hess, 2 * g.P[0][i, j], rtol=1e-8, atol=1e-8)


def test_scalar_kalman_closed_form():
    S, q, r = 2.0, 0.3, 0.5
    Sp = kalman_predict(np.array([[S]]), np.eye(1), np.array([[q]]))
    L, Snew = kalman_update(Sp, np.eye(1), np.array([[r]]))
    np.testing.assert_allclose(Sp, [[S + q]])
    np.testing.assert_allclose(L, [[(S + q) / (S + q + r)]])
    np.testing.assert_allclose(Snew, [[(S + q) * r / (S + q + r)]])


def test_joseph_form_equals_standard_form_for_optimal_gain():
    rng = np.random.default_rng(3)
    M = rng.normal(size=(4, 4))
    Sp = M @ M.T + 0.1 * np.eye(4)
    C = rng.normal(size=(2, 4))
    V = np.diag([0.2, 0.05])
    L, S = kalman_update(Sp, C, V)
    np.testing.assert_allclose(L, Sp @ C.T @ np.linalg.inv(C @ Sp @ C.T + V), rtol=1e-10)
    np.testing.assert_allclose(S, (np.eye(4) - L @ C) @ Sp, rtol=1e-9, atol=1e-12)
    assert np.allclose(S, S.T)
