"""A :class:`~ofdr.problem.model.StateModel` packed as the nonlinear kernels take it."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ofdr.belief.nonlinear.edges import EdgeKernel, UkfEdgeKernel, nominal_work
from ofdr.belief.nonlinear.flight_kernels import fly_step
from ofdr.belief.nonlinear.ilqr import NOMINAL_LIMIT_SHARE
from ofdr.problem.model import StateModel
from ofdr.problem.robots import LINEAR


@dataclass(frozen=True, eq=False)
class KernelModel:
    """A :class:`StateModel` packed as the kernels take it (one home for the packing).

    ``code`` is the robot's kernel code (:data:`~ofdr.problem.robots.LINEAR` for a linear robot
    run through this path); ``A, B, C`` the Z-space matrices (their robot blocks unused unless
    linear); ``pr`` the robot's sensor rows; ``ang`` the heading index (-1: none); ``ang_z``,
    ``ang_y`` the angle components of ``Z`` and of the measurement.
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
    G: np.ndarray
    H: np.ndarray
    GWG: np.ndarray
    HVH: np.ndarray
    noise: np.ndarray
    ulo: np.ndarray
    uhi: np.ndarray
    ang: int
    ang_z: np.ndarray
    ang_y: np.ndarray

    @classmethod
    def of(cls, model: StateModel, dt: float = 0.1) -> KernelModel:
        robot = model.robot
        nz, n, p = model.nz, model.n_robot, model.C.shape[0]
        m = model.B.shape[1]
        ang_z = np.zeros(nz, dtype=bool)
        ang_y = np.zeros(p, dtype=bool)
        if robot is not None:
            code, fp, ip, lm, pr = robot.code, robot.fp, robot.ip, robot.landmarks, robot.p
            ulo, uhi, ang = robot.input_low, robot.input_high, robot.heading_index
            ang_z[ang] = True
            ang_y[:pr] = robot.angle_rows
        else:
            code, fp, ip, pr = LINEAR, np.array([dt, 1.0]), np.zeros(2, dtype=np.int64), p
            lm = np.zeros((0, 2))
            ulo, uhi, ang = np.full(m, -np.inf), np.full(m, np.inf), -1
        q = model.G.shape[1]
        noise = np.zeros((q + model.H.shape[1],) * 2)
        noise[:q, :q] = model.W
        noise[q:, q:] = model.V
        c = np.ascontiguousarray
        return cls(code=code, fp=c(fp, dtype=float), ip=c(ip, dtype=np.int64), A=c(model.A), B=c(model.B),
                   C=c(model.C), landmarks=c(lm, dtype=float), n=n, pr=pr, G=c(model.G), H=c(model.H),
                   GWG=model.G @ model.W @ model.G.T, HVH=model.H @ model.V @ model.H.T, noise=noise,
                   ulo=c(ulo, dtype=float), uhi=c(uhi, dtype=float), ang=ang, ang_z=ang_z, ang_y=ang_y)

    def inflated(self, c: float) -> KernelModel:
        """This model with its noise covariances multiplied by ``c`` (:class:`NonlinearPropagator`'s
        inflated beliefs; ``c = 1`` returns ``self``)."""
        if c == 1.0:
            return self
        return replace(self, GWG=c * self.GWG, HVH=c * self.HVH, noise=c * self.noise)

    def edge_kernel(self, Q: np.ndarray, R: np.ndarray, QT: np.ndarray, ukf: bool, T: int) -> EdgeKernel:
        """This model packed for the one-edge kernels (:class:`EdgeKernel`) with the steering
        weights, the estimator and the horizon (a :class:`UkfEdgeKernel` for the UKF: the estimator
        is the type, so that each compiles without the other)."""
        n = self.n
        c = np.ascontiguousarray
        return (UkfEdgeKernel if ukf else EdgeKernel)(
            code=int(self.code), fp=self.fp, ip=self.ip, A=self.A, B=self.B, C=self.C,
            landmarks=self.landmarks, n=int(n), pr=int(self.pr), Gz=c(self.G), Hz=c(self.H),
            GWG=c(self.GWG), HVH=c(self.HVH), noise=c(self.noise), Q=c(Q, dtype=float),
            R=c(R, dtype=float), QT=c(QT, dtype=float), ulo=c(NOMINAL_LIMIT_SHARE * self.ulo),
            uhi=c(NOMINAL_LIMIT_SHARE * self.uhi), ang=int(self.ang), ang_z=c(self.ang_z),
            ang_y=c(self.ang_y), ukf=bool(ukf), T=int(T), Ar=c(self.A[:n, :n]), Br=c(self.B[:n]),
            work=nominal_work(int(T), int(n), int(self.B.shape[1]), int(self.A.shape[0]),
                              int(self.C.shape[0]), int(self.G.shape[1]), int(self.H.shape[1]), bool(ukf)))

    def fly(self, ukf: bool, zbar: np.ndarray, ubar: np.ndarray, K: np.ndarray, Z: np.ndarray,
            Zh: np.ndarray, S: np.ndarray, w: np.ndarray, v: np.ndarray) -> None:
        """One step of the online closed loop of ``R`` rollouts (:func:`fly_step`), in place."""
        fly_step(self.code, self.fp, self.ip, self.A, self.B, self.C, self.landmarks, self.n, self.pr,
                 self.GWG, self.HVH, self.ulo, self.uhi, self.ang, self.ang_z, self.ang_y, ukf,
                 np.ascontiguousarray(zbar), np.ascontiguousarray(ubar), np.ascontiguousarray(K),
                 Z, Zh, S, np.ascontiguousarray(w), np.ascontiguousarray(v))
