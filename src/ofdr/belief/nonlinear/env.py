"""The Z-space model of a nonlinear robot among obstacles: the robot by its model, the obstacle
block linearly; step, measurement and their Jacobians."""

from __future__ import annotations

import numpy as np

from ofdr.belief.nonlinear.linalg import copy_into
from ofdr.problem.robots import (
    LINEAR,
    robot_jacobians,
    robot_measure,
    robot_measure_jacobian,
    robot_step,
)
from ofdr.risk._jit import njit_leaf


@njit_leaf
def env_step(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, n: int, z: np.ndarray, u: np.ndarray,
             out: np.ndarray) -> None:
    """``out = F(z, u)``: the robot by its model, the obstacle block linearly (``A[n:, n:]``)."""
    nz = z.shape[0]
    if code == LINEAR:
        robot_step(code, fp, A, B, z, u, out)
        return
    robot_step(code, fp, A, B, z[:n], u, out[:n])
    for i in range(n, nz):
        acc = 0.0
        for j in range(n, nz):
            acc += A[i, j] * z[j]
        out[i] = acc


@njit_leaf
def env_jacobians(code: int, fp: np.ndarray, A: np.ndarray, B: np.ndarray, n: int, z: np.ndarray,
                  u: np.ndarray, Az: np.ndarray, Bz: np.ndarray) -> None:
    """``Az = ∂F/∂z`` (nz, nz), ``Bz = ∂F/∂u`` (nz, m)."""
    copy_into(A, Az)
    copy_into(B, Bz)
    if code != LINEAR:
        robot_jacobians(code, fp, A, B, z[:n], u, Az[:n, :n], Bz[:n, :])


@njit_leaf
def env_measure(code: int, ip: np.ndarray, C: np.ndarray, landmarks: np.ndarray, n: int, pr: int,
                z: np.ndarray, out: np.ndarray) -> None:
    """``out = h(z)``: the robot's ``pr`` sensor rows by its model, obstacle rows ``C[pr:] z``."""
    if code == LINEAR:
        robot_measure(code, ip, C, landmarks, z, out)
        return
    robot_measure(code, ip, C, landmarks, z[:n], out[:pr])
    for i in range(pr, C.shape[0]):
        acc = 0.0
        for j in range(z.shape[0]):
            acc += C[i, j] * z[j]
        out[i] = acc


@njit_leaf
def env_measure_jacobian(code: int, ip: np.ndarray, C: np.ndarray, landmarks: np.ndarray, n: int, pr: int,
                         z: np.ndarray, out: np.ndarray) -> None:
    """``out = ∂h/∂z`` (p, nz)."""
    copy_into(C, out)
    if code != LINEAR:
        for i in range(pr):
            for j in range(out.shape[1]):
                out[i, j] = 0.0
        robot_measure_jacobian(code, ip, C, landmarks, z[:n], out[:pr, :n])
