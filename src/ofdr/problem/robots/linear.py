"""The linear robot ``x⁺ = A x + B u + G w``, ``y = C x + H v`` (the paper's), and its kernels."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from ofdr.belief.lqr import lqr_tracking
from ofdr.errors import ScenarioError
from ofdr.problem.checks import (
    as_matrix,
    check_covariance,
    check_dt,
    check_index,
    shape2,
    shape_text,
    uncontrollable_position,
    unobservable_position,
)
from ofdr.problem.robots.base import Robot
from ofdr.risk._jit import njit_leaf

#: The kernels' code of the linear robot (the nonlinear kernels run it too: estimated obstacles
#: with a linear robot, the Monte Carlo's common path).
CODE = 0


@njit_leaf
def linear_step(A: np.ndarray, B: np.ndarray, x: np.ndarray, u: np.ndarray, out: np.ndarray) -> None:
    """``out (n,) = A x + B u``."""
    n, m = A.shape[0], B.shape[1]
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += A[i, j] * x[j]
        for j in range(m):
            acc += B[i, j] * u[j]
        out[i] = acc


@njit_leaf
def linear_jacobians(A: np.ndarray, B: np.ndarray, Ax: np.ndarray, Bu: np.ndarray) -> None:
    """``Ax = A``, ``Bu = B`` (plain loops: at these sizes numba's slices cost more than the values)."""
    n, m = Ax.shape[0], Bu.shape[1]
    for i in range(n):
        for j in range(n):
            Ax[i, j] = A[i, j]
        for j in range(m):
            Bu[i, j] = B[i, j]


def _blame_dimensions(robot: Any) -> None:
    """Name the matrix whose size disagrees with the others (not the next one checked).

    The state dimension is voted by ``robot.B``, ``robot.G`` (rows) and ``sensor.C`` (columns):
    when they agree and ``robot.A`` does not, ``robot.A`` is wrong. A noise covariance that is
    square gives the column count of its matrix (``noise.W`` of ``robot.G``, ``noise.V`` of
    ``sensor.H``): when that matrix has another one, that matrix is blamed.
    """
    sA, sB, sG, sC, sH, sW, sV = (shape2(getattr(robot, k)) for k in "ABGCHWV")
    votes = {"robot.B": None if sB is None else sB[0], "robot.G": None if sG is None else sG[0],
             "sensor.C": None if sC is None else sC[1]}
    given = {k: v for k, v in votes.items() if v is not None}
    agreed = set(given.values())
    if len(given) >= 2 and len(agreed) == 1:
        j = agreed.pop()
        if sA != (j, j):
            names = ", ".join(given)
            raise ScenarioError(
                f"robot.A: expected shape {j} x {j} ({names} describe {j} states), got "
                f"{shape_text(robot.A)}; fix robot.A (one row and column per state)")
    # The usual forms: noise entering through the inputs (G has B's columns), one noise per output
    # (H square). A matrix of its usual form is taken as right and its covariance blamed.
    usual = {"robot.G": sB is not None and sG is not None and sG[1] == sB[1],
             "sensor.H": sH is not None and sH[0] == sH[1]}
    for mat, cov, name, label in ((sG, sW, "robot.G", "noise.W"), (sH, sV, "sensor.H", "noise.V")):
        if mat is None or cov is None or (cov[0] == cov[1] == mat[1]):
            continue
        rows = sA[0] if name == "robot.G" and sA is not None else sC[0] if name == "sensor.H" and sC else None
        if rows is not None and mat[0] != rows:
            continue  # its rows are wrong too: the checks below name it
        what = "process" if label == "noise.W" else "measurement"
        if usual[name] or cov[0] != cov[1]:
            raise ScenarioError(
                f"{label}: expected shape {mat[1]} x {mat[1]} (one row and column per {what} noise: {name} "
                f"is {mat[0]} x {mat[1]}), got {cov[0]} x {cov[1]}; fix {label} (or {name})")
        raise ScenarioError(
            f"{name}: expected {cov[0]} column{'s' if cov[0] > 1 else ''} (one per {what} noise: {label} "
            f"is {cov[0]} x {cov[1]}), got {mat[0]} x {mat[1]}; fix {name} (or {label})")


@dataclass(frozen=True, eq=False)
class RobotModel(Robot):
    """Linear stochastic robot ``x+ = A x + B u + G w``, ``y = C x + H v``.

    Attributes
    ----------
    A : numpy.ndarray, shape (n, n)
    B : numpy.ndarray, shape (n, m)
    G : numpy.ndarray, shape (n, q)
    C : numpy.ndarray, shape (p, n)
    H : numpy.ndarray, shape (p, r)
    W : numpy.ndarray, shape (q, q)
        Covariance of the process noise ``w`` (zero mean).
    V : numpy.ndarray, shape (r, r)
        Covariance of the measurement noise ``v`` (zero mean).
    dt : float
        Time step in seconds (used for reporting only).
    position_index : tuple of int
        The two state indices holding the planar position.
    """

    model: ClassVar[str] = "linear"
    code: ClassVar[int] = CODE

    A: np.ndarray
    B: np.ndarray
    G: np.ndarray
    C: np.ndarray
    H: np.ndarray
    W: np.ndarray
    V: np.ndarray
    dt: float = 0.1
    position_index: tuple[int, int] = (0, 1)

    def __post_init__(self) -> None:
        _blame_dimensions(self)
        A = as_matrix("robot.A", self.A, (None, None))
        n = A.shape[0]
        if A.shape[1] != n:
            raise ScenarioError(f"robot.A: must be square (n x n, n the number of states), got "
                                f"{A.shape[0]} x {A.shape[1]}; fix robot.A")
        a_is = f"robot.A is {n} x {n}"
        B = as_matrix("robot.B", self.B, (n, None), why=f"one row per state: {a_is}")
        G = as_matrix("robot.G", self.G, (n, None), why=f"one row per state: {a_is}")
        C = as_matrix("sensor.C", self.C, (None, n), why=f"one column per state: {a_is}")
        p = C.shape[0]
        H = as_matrix("sensor.H", self.H, (p, None), why=f"one row per output: sensor.C has {p} rows")
        W = check_covariance("noise.W", self.W, G.shape[1],
                             why=f"one row and column per column of robot.G, which is {n} x {G.shape[1]}")
        V = check_covariance("noise.V", self.V, H.shape[1],
                             why=f"one row and column per column of sensor.H, which is {p} x {H.shape[1]}")
        HVH = H @ V @ H.T
        if C.shape[0] and np.min(np.linalg.eigvalsh(HVH)) <= 1e-12 * max(np.abs(HVH).max(), 1e-300):
            raise ScenarioError(
                "noise.V / sensor.H: the measurement noise covariance H V H^T is singular; every "
                "measured output needs some noise (give V positive variances)"
            )
        dt = check_dt(self.dt)
        pos = check_index("robot.position_index", self.position_index, n)
        if len(pos) != 2:
            raise ScenarioError("robot.position_index: must name exactly two state indices (x, y)")
        deficit = uncontrollable_position(A, B, pos)
        if deficit:
            what = ("B is zero" if not np.any(B)
                    else f"{deficit} of the 2 position directions cannot be reached")
            raise ScenarioError(
                f"robot.B: (A, B) cannot steer the position (states {pos[0]}, {pos[1]}): the position rows "
                f"of [B, AB, ..., A^{n - 1}B] have rank {2 - deficit} < 2 ({what}); every planar "
                "direction needs an input that moves it"
            )
        for k, v in dict(A=A, B=B, G=G, C=C, H=H, W=W, V=V, position_index=pos).items():
            object.__setattr__(self, k, v)
        object.__setattr__(self, "dt", dt)

    @property
    def n(self) -> int:
        return int(self.A.shape[0])

    @property
    def m(self) -> int:
        return int(self.B.shape[1])

    @property
    def p(self) -> int:
        return int(self.C.shape[0])

    def linearised(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.A, self.B, self.C

    @property
    def nonlinear(self) -> None:
        return None

    def nearest_metric(self, controller: Any) -> np.ndarray:
        """The LQR cost-to-go of the steering law at the edge's first step."""
        c = controller
        P: np.ndarray = lqr_tracking(self.A, self.B, c.Q, c.R, c.QT, c.horizon).P[0]
        return P

    def observability_warning(self) -> str | None:
        missing = unobservable_position(self.A, self.C, self.position_index)
        if not missing:
            return None
        what = "the robot has no sensor rows" if self.C.shape[0] == 0 else (
            f"{missing} of the 2 position coordinates cannot be inferred from y = C x + H v")
        return (f"sensor.C: (A, C) cannot locate the position (states {self.position_index[0]}, "
                f"{self.position_index[1]}): {what}, so its uncertainty only grows and cc/dr plans will "
                "stall after a few edges; measure the position, or an obstacle relative to the robot")

    def check_start(self, root: str, start_mean: np.ndarray, controller: Any) -> None:
        """The LQR recursion of the steering law must give finite gains."""
        c = controller
        try:
            with np.errstate(all="ignore"):
                g = lqr_tracking(self.A, self.B, c.Q, c.R, c.QT, c.horizon)
            finite = all(np.all(np.isfinite(a)) for a in (g.K, g.F, g.P))
        except np.linalg.LinAlgError:
            finite = False
        if not finite:
            big = max((("robot.A", self.A), ("robot.B", self.B), ("controller.Q", c.Q),
                       ("controller.QT", c.QT)), key=lambda kv: float(np.abs(kv[1]).max()))
            raise ScenarioError(
                f"{big[0]}: the LQR steering gains overflow over the horizon of {c.horizon} steps "
                f"(largest entry {float(np.abs(big[1]).max()):.3g}); rescale the model's units or "
                "shorten controller.horizon"
            )

    def to_dict(self) -> dict[str, Any]:
        return {
            "robot": {"dt": self.dt, "position_index": list(self.position_index), "A": self.A.tolist(),
                      "B": self.B.tolist(), "G": self.G.tolist()},
            "sensor": {"C": self.C.tolist(), "H": self.H.tolist()},
            "noise": {"W": self.W.tolist(), "V": self.V.tolist()},
        }
