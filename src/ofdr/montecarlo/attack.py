"""The union attack of the ``worst-case`` family: the SDP's worst-case law, realised in the closed loop.

A plan's steps are feasible when ``U_t = sup_P P(Z_t in O_1 ∪ … ∪ O_n) <= α`` over all laws ``P`` of
the state ``Z_t`` with the planned mean ``m_t`` and covariance ``Σ_t`` (the union bound; with
``walls = "risk"`` each workspace edge adds the half-plane outside it as one more ``O_i``).
:func:`ofdr.risk.union.worst_case_law` names a discrete law with exactly these moments that puts
mass ``≈ U_t`` inside the union, its atoms spread over several obstacles at once where that pays.
This module makes the simulated robot's state at one step follow that law, while every noise term
keeps its planned moments.

How
---
The closed loop is linear, so the true state at step ``t`` is an affine image of the stacked
whitened noise ``η`` (initial state, every ``w_s``, every ``v_s``; ``D`` numbers, mean 0 and
identity covariance for every family): ``Z_t = m_t + S η`` with ``S = ∂Z_t/∂η`` of shape
``(nz, D)`` (:meth:`ofdr.montecarlo.validate.ClosedLoop._sensitivity`) and ``S Sᵀ = Σ_t``. Take the
thin SVD ``S = U diag(s) Qᵀ`` (``r`` non-zero singular values, ``Q`` of shape ``(D, r)``
orthonormal: the noise directions the state at step ``t`` sees) and the worst-case law's atoms
``x_k`` (weights ``w_k``) for ``(m_t, S Sᵀ)``. Every atom's deviation lies in ``range(Σ_t) =
range(U)``, so ``y_k = diag(1/s) Uᵀ (x_k − m_t)`` satisfies ``m_t + U diag(s) y_k = x_k``; the
``y_k`` have weighted mean 0 and covariance ``I_r`` (the atoms' covariance is ``Σ_t = U diag(s²)
Uᵀ``) — they are re-centred and re-whitened once, exactly, to remove the rounding of the law
(a move of about 1e-12; the atoms inside obstacles keep a margin of 1e-7 whitened). Each rollout
then draws

    η = Q y + (I − Q Qᵀ) ζ,     y = y_k with probability w_k,  ζ ~ N(0, I_D) independent of y.

* **The state at step t follows the law exactly**: ``S (I − Q Qᵀ) = 0``, so
  ``Z_t = m_t + U diag(s) y = x_k``.
* **Every moment stays exact**: ``E η = Q E y = 0`` and ``Cov η = Q I_r Qᵀ + (I − Q Qᵀ) = I_D``
  (no cross term: ``y`` and ``ζ`` are independent, and ``(I − QQᵀ) Q = 0``). So every noise term
  — the initial state, each ``w_s``, each ``v_s`` — has exactly its planned mean and covariance
  and the terms are uncorrelated (not independent: they share ``y``, as in the obstacle attack),
  and the state and estimate at **every** step, both linear in ``η``, keep their planned means
  and covariances: the law is one of those the DR guarantee covers.

It is the obstacle attack's mechanism (replace the components of ``η`` along the directions that
move the attacked quantity, keep Gaussian noise elsewhere) with ``r`` directions instead of two.

Which step
----------
The attack goes to the step of the largest **exact** union value ``U_t``, the SDP solved at every
step of the path (a fraction of a second on the paper map). For a union plan this is the largest
planned value wherever ``path.risk`` is exact (``sdp``, ``slab``); where a step was proved
feasible by a cheaper upper bound (``summed``, ``cheap``, ``certificate``) ``path.risk`` may
exceed ``U_t``, and attacking the largest ``path.risk`` would attack a step whose true worst case
is smaller. The plan's value at the attacked step is reported beside (``planned``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from ofdr.montecarlo.validate import ClosedLoop
    from ofdr.results.schema import PlanFile

#: Singular values of the sensitivity below this fraction of the largest are treated as zero.
_RANK_TOL = 1e-12


def walls_are_risk(plan: PlanFile) -> bool:
    """Whether leaving the room is part of the plan's union (``risk_bound = "union"``, ``walls = "risk"``)."""
    return plan.risk_bound == "union" and plan.walls == "risk"


def union_obstacles(plan: PlanFile, *, walls: bool | None = None,
                    obstacles: bool = True) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[str]]:
    """The plan's union in ``Z``: ``{Z : R Z <= b}`` pairs and their names.

    The same list the planner's exact SDP uses (:meth:`ofdr.risk.checker.RiskChecker._setup_union`):
    each obstacle's face rows with the padding rows dropped, then — with ``walls`` (default: the
    plan's :func:`walls_are_risk`) — one half-plane per workspace edge, the outside of the room
    across it, ``(−a)·p <= −b`` for the edge ``a·p <= b``. ``obstacles=False`` leaves the obstacles
    out (the walls alone).
    """
    from ofdr.risk.checker import _wall_name  # the planner's names for the walls

    m = plan.model
    out: list[tuple[np.ndarray, np.ndarray]] = []
    names: list[str] = []
    if obstacles:
        for i in range(m.face_offsets.shape[0]):
            keep = np.linalg.norm(m.face_normals[i], axis=1) > 0
            out.append((m.face_rows[i][keep], m.face_offsets[i][keep]))
            names.append(str(m.obstacle_names[i]))
    if walls_are_risk(plan) if walls is None else walls:
        P = m.position_selector
        for a, b in zip(plan.workspace_normals, plan.workspace_offsets, strict=True):
            out.append(((-a @ P)[None], np.array([-float(b)])))
            names.append(_wall_name(a, float(b)))
    return out, names


def union_values(plan: PlanFile, obstacles: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Exact worst-case probability of the union at every step ``0..N`` (one SDP per step)."""
    from ofdr.risk.union import union_sdp

    if not obstacles:
        return np.zeros(plan.steps + 1)
    return np.array([union_sdp(plan.mean[t], plan.cov[t], obstacles).value for t in range(plan.steps + 1)])


def in_union(X: np.ndarray, obstacles: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Which rows of ``X`` (K, nz) lie in some obstacle (closed sets), shape (K,)."""
    inside = np.zeros(X.shape[0], dtype=bool)
    for R, b in obstacles:
        inside |= np.all(X @ R.T <= b, axis=1)
    return inside


@dataclass(frozen=True, eq=False)
class UnionAttack:
    """The union attack on one step: the worst-case law of the state there and the noise that makes it.

    See the module notes for the construction and why every moment stays exact.
    """

    step: int
    """The attacked step (largest exact union value of the path)."""
    value: float
    """Exact worst-case probability of the union at that step (the SDP)."""
    mass: float
    """Probability the realised law puts inside the union at that step (``≈ value``)."""
    planned: float | None
    """``path.risk`` at that step (the union value as the planner decided it), None for other plans."""
    union: np.ndarray = field(repr=False)
    """Exact union value at every step ``0..N``, shape (N+1,)."""
    names: tuple[str, ...] = ()
    """Names of the union's members: obstacles, then walls (with ``walls = "risk"``)."""
    mass_by_member: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    """Mass of the law inside each member (atoms in two members count in both)."""
    atoms: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 0)))
    """The law's atoms ``x_k`` of the state at the attacked step, shape (K, nz)."""
    weights: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    """Their probabilities, shape (K,), summing to 1."""
    Q: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 0)))
    """Orthonormal noise directions the state at the attacked step sees, shape (D, r)."""
    Y: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 0)))
    """Their coordinates for each atom, shape (K, r): weighted mean 0, covariance ``I_r``."""

    kind = "union"

    def draw(self, rng: np.random.Generator, eta: np.ndarray) -> np.ndarray:
        """Replace the components of Gaussian ``eta`` (D, R) along ``Q`` by an atom's ``y`` (in place)."""
        R = eta.shape[1]
        idx = rng.choice(len(self.weights), size=R, p=self.weights)
        eta -= self.Q @ (self.Q.T @ eta)
        eta += self.Q @ self.Y[idx].T
        return eta

    def to_dict(self, alpha: float) -> dict[str, Any]:
        over = np.flatnonzero(self.union > alpha)
        return {
            "kind": "union", "step": self.step, "mass": self.mass, "union_value": self.value,
            "planned": self.planned, "atoms": int(len(self.weights)),
            "mass_by_member": {n: float(v) for n, v in zip(self.names, self.mass_by_member, strict=True)
                               if v > 0},
            "union_exact": self.union.tolist(),
            "union_exact_max": float(self.union.max(initial=0.0)),
            "steps_union_over_alpha": over.tolist(),
        }


def _light_remainder(Y: np.ndarray, w: np.ndarray, inside) -> tuple[np.ndarray, np.ndarray]:
    """The same inside atoms, with the law's outside part replaced by a light-tailed one of the same
    moments, when that one stays outside the union (else the law unchanged).

    The LP's vertex laws often carry much of the covariance on atoms hundreds of standard deviations
    away with weights of 1e-7: exact moments, but no Monte Carlo run of realistic size draws them, so
    the *sampled* covariance is far off. With the inside part (mass ``U``, first and second moments
    ``s₁``, ``M₂``) fixed, any outside law of mass ``1 − U``, mean ``m_o = −s₁/(1 − U)`` and covariance
    ``C_o = (I − M₂)/(1 − U) − m_o m_oᵀ`` keeps the total law's moments exactly (``C_o`` is the
    covariance of the old outside part, so PSD). A symmetric one, ``m_o ± c_j v_j`` over the positive
    eigenpairs ``(λ_j, v_j)`` of ``C_o``, is used if none of its atoms lies in the union.
    """
    ins = inside(Y)
    U = float(w[ins].sum())
    if not (0.0 < U < 1.0) or ins.all():
        return Y, w
    Yi, wi = Y[ins], w[ins]
    s1 = wi @ Yi
    M2 = Yi.T @ (Yi * wi[:, None])
    mo = -s1 / (1.0 - U)
    Co = (np.eye(Y.shape[1]) - M2) / (1.0 - U) - np.outer(mo, mo)
    lam, vec = np.linalg.eigh(0.5 * (Co + Co.T))
    good = lam > 1e-12 * max(float(lam.max()), 1e-300)
    lam, vec = lam[good], vec[:, good]
    if not len(lam):
        candidates = [(mo[None, :], np.ones(1))]
    else:
        # Atoms m_o ± c_j v_j with probability π_j each: covariance sum_j 2 π_j c_j² v_j v_jᵀ = C_o
        # for c_j = sqrt(λ_j / (2 π_j)). First π_j ∝ λ_j (every atom at radius sqrt(tr C_o), the
        # smallest reach when one direction dominates), then equal π_j (radius sqrt(p λ_j)).
        candidates = []
        for pi in (lam / (2 * lam.sum()), np.full(len(lam), 0.5 / len(lam))):
            S = vec * np.sqrt(lam / (2 * pi))
            candidates.append((mo + np.vstack([S.T, -S.T]), np.concatenate([pi, pi])))
    for new, pn in candidates:
        if not inside(new).any():
            return np.vstack([Yi, new]), np.concatenate([wi, (1.0 - U) * pn])
    return Y, w


def build_union_attack(loop: ClosedLoop) -> UnionAttack:
    """The union attack on the plan of ``loop`` (see the module notes).

    Raises
    ------
    NothingToAttack
        If the union is empty (no obstacle, walls not risk) or its worst-case value is 0 at every
        step (no position uncertainty anywhere outside the obstacles).
    """
    from ofdr.montecarlo.validate import NothingToAttack
    from ofdr.risk.union import worst_case_law

    plan = loop.plan
    obstacles, names = union_obstacles(plan)
    if not obstacles:
        raise NothingToAttack("--noise worst-case: the plan has no obstacles to attack")
    union = union_values(plan, obstacles)
    t = int(np.argmax(union))
    if not union[t] > 0:
        raise NothingToAttack("--noise worst-case: no step of the plan has position uncertainty")
    S = loop._sensitivity(t)[: loop.nz]
    mean = plan.mean[t]
    cov = S @ S.T
    X, w = worst_case_law(mean, 0.5 * (cov + cov.T), obstacles)
    w = np.clip(w, 0.0, None)
    w = w / w.sum()
    U, s, Vt = np.linalg.svd(S, full_matrices=False)
    r = int(np.sum(s > _RANK_TOL * s[0]))
    U, s, Q = U[:, :r], s[:r], Vt[:r].T
    Y = ((X - mean) @ U) / s
    # Exact mean 0 and covariance I_r (removes the law's rounding and any jitter of a singular span).
    m = w @ Y
    C = (Y - m).T @ ((Y - m) * w[:, None])
    Lc = np.linalg.cholesky(0.5 * (C + C.T))
    Y = np.linalg.solve(Lc, (Y - m).T).T
    Y, w = _light_remainder(Y, w, lambda Yc: in_union(mean + (Yc * s) @ U.T, obstacles))
    atoms = mean + (Y * s) @ U.T
    members = np.array([np.all(atoms @ Rr.T <= b, axis=1) for Rr, b in obstacles])  # (n, K)
    mass = float(w[members.any(axis=0)].sum())
    planned = float(plan.risk[t]) if plan.risk_bound == "union" else None
    return UnionAttack(step=t, value=float(union[t]), mass=mass, planned=planned, union=union,
                       names=tuple(names), mass_by_member=members.astype(float) @ w, atoms=atoms,
                       weights=w, Q=Q, Y=Y)
