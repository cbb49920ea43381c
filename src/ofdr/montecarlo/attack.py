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
``(nz, D)`` (:meth:`ofdr.montecarlo.closed_loop.ClosedLoop._sensitivity`) and ``S Sᵀ = Σ_t``. Take the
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

Nonlinear robots
----------------
``S`` is then the closed loop linearised along the nominal, and ``Z_t = m_t + S η`` holds to first
order only: an atom on an obstacle's boundary lands a little off it (second-order terms) and
spread (``ζ`` acts through them), so most of the law's mass misses (on ``unicycle`` a few per cent
of it lands inside). Any law of ``y`` with mean 0 and covariance ``I_r`` still keeps every noise
term's planned moments — the argument above does not use linearity — so :func:`tune_for_truth`
searches that set on the nonlinear closed loop itself: inside atoms moved into their obstacles,
their noise Newton-corrected with ``S`` as Jacobian, their weight scaled down as far as the
moments require, the law with the largest estimated probability inside kept. What it finds is a lower bound on
the worst case of the truth, not the worst case.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, NamedTuple, cast

import numpy as np

from ofdr.problem.geometry import wrap_differences
from ofdr.risk.checker import _wall_name  # the planner's names for the walls
from ofdr.risk.union import union_sdp, worst_case_law

if TYPE_CHECKING:
    from ofdr.montecarlo.validate import ClosedLoop
    from ofdr.results.plan import Plan

#: Singular values of the sensitivity below this fraction of the largest are treated as zero.
_RANK_TOL = 1e-12


def walls_are_risk(plan: Plan) -> bool:
    """Whether leaving the room is part of the plan's union (``risk_bound = "union"``, ``walls = "risk"``)."""
    return plan.risk_bound == "union" and plan.walls == "risk"


def union_obstacles(plan: Plan, *, walls: bool | None = None,
                    obstacles: bool = True) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[str]]:
    """The plan's union in ``Z``: ``{Z : R Z <= b}`` pairs and their names.

    The same list the planner's exact SDP uses (:meth:`ofdr.risk.checker.RiskChecker._setup_union`):
    each obstacle's face rows with the padding rows dropped, then — with ``walls`` (default: the
    plan's :func:`walls_are_risk`) — one half-plane per workspace edge, the outside of the room
    across it, ``(−a)·p <= −b`` for the edge ``a·p <= b``. ``obstacles=False`` leaves the obstacles
    out (the walls alone).
    """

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


def union_values(plan: Plan, obstacles: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Exact worst-case probability of the union at every step ``0..N`` (one SDP per step)."""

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
    """Probability the realised law puts inside the union at that step (``≈ value``); for a
    searched law (:attr:`search`) the search's estimate on the nonlinear loop."""
    planned: float | None
    """``path.risk`` at that step (the union value as the planner decided it), None for other plans."""
    union: np.ndarray = field(repr=False)
    """Exact union value at every step ``0..N``, shape (N+1,)."""
    names: tuple[str, ...] = ()
    """Names of the union's members: obstacles, then walls (with ``walls = "risk"``)."""
    mass_by_member: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    """Mass of the law inside each member (atoms in two members count in both); for a searched law
    as realised on the search's rollouts."""
    atoms: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 0)))
    """The law's atoms ``x_k`` of the state at the attacked step, shape (K, nz); for a searched law
    their linearised images ``m_t + U diag(s) y_k`` (the nonlinear loop lands near, not on them)."""
    weights: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    """Their probabilities, shape (K,), summing to 1."""
    Q: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 0)))
    """Orthonormal noise directions the state at the attacked step sees, shape (D, r)."""
    Y: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 0)))
    """Their coordinates for each atom, shape (K, r): weighted mean 0, covariance ``I_r``."""
    span: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 0)))
    """``U`` of the thin SVD ``S = U diag(s) Qᵀ`` of the state's sensitivity, shape (nz, r)."""
    scales: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    """Its singular values ``s``, shape (r,): the state moves by ``U diag(s) y`` (linearised)."""
    search: TruthSearch | None = None
    """For a nonlinear robot, how the law was tuned on the nonlinear closed loop
    (:func:`tune_for_truth`); None for a linear one (its law is realised exactly)."""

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
            "search": None if self.search is None else self.search.to_dict(),
        }


def _whiten(Y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``Y`` (K, r) re-centred and re-whitened exactly under weights ``w`` (K,): weighted mean 0,
    covariance ``I_r`` (removes a law's rounding; a move of about 1e-12 for an exact one)."""
    m = w @ Y
    C = (Y - m).T @ ((Y - m) * w[:, None])
    Lc = np.linalg.cholesky(0.5 * (C + C.T))
    return np.linalg.solve(Lc, (Y - m).T).T


def _remainder(Yi: np.ndarray, wi: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """What a law of mean 0 and covariance ``I`` leaves outside the atoms ``Yi`` (K, r) of weights
    ``wi`` (K,): its mean ``m_o`` (r,), covariance ``C_o`` (r, r) and mass ``1 − Σ wi``."""
    U = float(wi.sum())
    s1 = wi @ Yi
    M2 = Yi.T @ (Yi * wi[:, None])
    mo = -s1 / (1.0 - U)
    Co = (np.eye(Yi.shape[1]) - M2) / (1.0 - U) - np.outer(mo, mo)
    return mo, 0.5 * (Co + Co.T), 1.0 - U


def _symmetric_atoms(mo: np.ndarray, Co: np.ndarray, mass: float,
                     equal: bool) -> tuple[np.ndarray, np.ndarray]:
    """Atoms ``m_o ± c_j v_j`` over the positive eigenpairs ``(λ_j, v_j)`` of ``C_o``, probability
    ``π_j`` each: mean ``m_o``, covariance ``Σ_j 2 π_j c_j² v_j v_jᵀ = C_o`` for ``c_j = sqrt(λ_j /
    (2 π_j))``. ``π_j ∝ λ_j`` (every atom at radius ``sqrt(tr C_o)``, the smallest reach when one
    direction dominates) or, with ``equal``, equal (radius ``sqrt(p λ_j)``). Total weight ``mass``.

    Returns
    -------
    Y : numpy.ndarray, shape (2 p, r) (one atom ``m_o`` when ``C_o`` is 0)
    w : numpy.ndarray, shape (2 p,)
    """
    lam, vec = np.linalg.eigh(Co)
    good = lam > 1e-12 * max(float(lam.max()), 1e-300)
    lam, vec = lam[good], vec[:, good]
    if not len(lam):
        return mo[None, :], np.array([mass])
    pi = np.full(len(lam), 0.5 / len(lam)) if equal else lam / (2 * lam.sum())
    S = vec * np.sqrt(lam / (2 * pi))
    return mo + np.vstack([S.T, -S.T]), mass * np.concatenate([pi, pi])


def _light_remainder(Y: np.ndarray, w: np.ndarray,
                     inside: Callable[[np.ndarray], np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The same inside atoms, with the law's outside part replaced by a light-tailed one of the same
    moments, when that one stays outside the union (else the law unchanged).

    The LP's vertex laws often carry much of the covariance on atoms hundreds of standard deviations
    away with weights of 1e-7: exact moments, but no Monte Carlo run of realistic size draws them, so
    the *sampled* covariance is far off. With the inside part (mass ``U``, first and second moments
    ``s₁``, ``M₂``) fixed, any outside law of mass ``1 − U``, mean ``m_o = −s₁/(1 − U)`` and covariance
    ``C_o = (I − M₂)/(1 − U) − m_o m_oᵀ`` keeps the total law's moments exactly (``C_o`` is the
    covariance of the old outside part, so PSD). The symmetric atoms of :func:`_symmetric_atoms`
    (first ``π_j ∝ λ_j``, then equal ``π_j``) are used if none of them lies in the union.
    """
    ins = inside(Y)
    U = float(w[ins].sum())
    if not (0.0 < U < 1.0) or ins.all():
        return Y, w
    Yi, wi = Y[ins], w[ins]
    mo, Co, mass = _remainder(Yi, wi)
    for equal in (False, True):
        new, pn = _symmetric_atoms(mo, Co, mass, equal)
        if not inside(new).any():
            return np.vstack([Yi, new]), np.concatenate([wi, pn])
    return Y, w


def build_union_attack(loop: ClosedLoop) -> UnionAttack:
    """The union attack on the plan of ``loop`` (see the module notes).

    Raises
    ------
    NothingToAttack
        If the union is empty (no obstacle, walls not risk) or its worst-case value is 0 at every
        step (no position uncertainty anywhere outside the obstacles).
    """
    from ofdr.montecarlo.validate import NothingToAttack  # lazy: the cycle validate -> closed_loop -> attack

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
    Y = _whiten(Y, w)  # exact moments (the law's rounding, any jitter of a singular span)
    Y, w = _light_remainder(Y, w, lambda Yc: in_union(mean + (Yc * s) @ U.T, obstacles))
    atoms = mean + (Y * s) @ U.T
    members = np.array([np.all(atoms @ Rr.T <= b, axis=1) for Rr, b in obstacles])  # (n, K)
    mass = float(w[members.any(axis=0)].sum())
    planned = float(plan.risk[t]) if plan.risk_bound == "union" else None
    return UnionAttack(step=t, value=float(union[t]), mass=mass, planned=planned, union=union,
                       names=tuple(names), mass_by_member=members.astype(float) @ w, atoms=atoms,
                       weights=w, Q=Q, Y=Y, span=U, scales=s)


# --- The attack on the nonlinear truth -------------------------------------------------------------

#: Rollouts per atom and candidate law in :func:`tune_for_truth` (common to every candidate).
SEARCH_ROLLOUTS = 200
#: Depths tried: how far each inside atom's target moves into its obstacle, in standard deviations
#: of its rollouts' realised states along that way (0: the SDP's atom, on the boundary).
SEARCH_DEPTHS = (0.0, 1.0, 2.0, 3.0, 4.0, 6.0)
#: Newton corrections of the inside atoms' noise per depth (each one flight).
SEARCH_CORRECTIONS = 2
#: The search's random stream is ``SeedSequence(seed, spawn_key=(_SEARCH_KEY,))``: a stream of its
#: own, so the families' draws (children ``0, 1, …`` of the seed) are the same with or without it.
_SEARCH_KEY = 1_000_003


@dataclass(frozen=True)
class TruthSearch:
    """How :func:`tune_for_truth` tuned the union attack on a nonlinear closed loop.

    Every figure is a stratified Monte Carlo estimate on the search's own rollouts (``per_atom``
    per atom, the same noise for every candidate); the validation's rollouts, drawn afresh, give
    the unbiased figure (``measured`` in the report).
    """

    per_atom: int
    """Rollouts per atom and candidate."""
    seed: int
    """The validation's seed; the search draws from its own child stream of it."""
    linearised: float
    """Realised probability inside the union at the attacked step of the law built on the
    linearisation (the attack as for a linear robot); ``-inf`` when a flight of it overflowed."""
    tuned: float
    """The same for the chosen law (``>= linearised``: that law is a candidate)."""
    depth: float
    """Chosen depth (standard deviations into the obstacle); ``nan`` when the linearised law won."""
    corrections: int
    """Newton corrections of the chosen law (0 for the linearised one)."""
    scale: float
    """Factor on the inside atoms' weights that kept the moments exact at that depth (``γ``)."""
    candidates: int
    """Laws compared (each one flight of every atom's rollouts)."""

    def to_dict(self) -> dict[str, Any]:
        def num(x: float) -> float | None:  # strict JSON: a non-finite figure is null
            return float(x) if np.isfinite(x) else None

        return {"per_atom": self.per_atom, "seed": self.seed, "linearised": num(self.linearised),
                "tuned": num(self.tuned), "depth": num(self.depth),
                "corrections": self.corrections, "scale": self.scale, "candidates": self.candidates}


def _inward(x: np.ndarray, obstacles: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Unit direction from a point into the first union member that contains it.

    Minus the sum of the unit normals of the member's faces within 1e-6 of the least slack: the
    inward normal on a face, the bisector at a corner.

    Parameters
    ----------
    x : numpy.ndarray, shape (nz,)
    obstacles : list of (R (k, nz), b (k,))
        The union's members ``{Z : R Z <= b}`` (:func:`union_obstacles`).

    Returns
    -------
    numpy.ndarray, shape (nz,)
        Zeros when no member contains ``x``.
    """
    for R, b in obstacles:
        slack = b - R @ x
        if np.all(slack >= -1e-9):
            norms = np.linalg.norm(R, axis=1)
            norms = np.where(norms > 0, norms, 1.0)
            rel = slack / norms
            act = rel <= rel.min() + 1e-6
            d = -(R[act] / norms[act, None]).sum(axis=0)
            if np.linalg.norm(d) < 1e-9:  # opposite faces of a sliver: the nearest face alone
                d = -R[int(np.argmin(rel))] / norms[int(np.argmin(rel))]
            return cast(np.ndarray, d / np.linalg.norm(d))
    return np.zeros_like(x)


def complete_law(Yi: np.ndarray, wi: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """A whitened law (mean 0, covariance ``I_r``): the atoms ``Yi`` with weights ``γ wi`` and a
    symmetric remainder, for the largest ``γ <= 1`` for which a remainder exists.

    The remainder must have mass ``1 − γU``, first moment ``−γ s₁`` and second moment ``I − γ M₂``:
    it exists iff its moment matrix ``I_{r+1} − γ M₁`` is PSD, with ``M₁ = Σ_k wi_k [1; y_k][1;
    y_k]ᵀ`` (PSD, so the feasible ``γ`` are ``[0, 1 / λ_max(M₁)]``); ``γ`` is taken a hair below
    that, so the remainder keeps a positive mass. It is :func:`_symmetric_atoms` of its mean and
    covariance (``π_j ∝ λ_j``); unlike :func:`_light_remainder`'s it may lie in the union (the
    search counts every rollout that lands inside, whichever atom it came from).

    Parameters
    ----------
    Yi : numpy.ndarray, shape (K, r)
        Atoms that keep their place (the search's inside atoms).
    wi : numpy.ndarray, shape (K,)
        Their weights before scaling, summing to less than 1.

    Returns
    -------
    Y : numpy.ndarray, shape (K + k, r)
        ``Yi`` first, then the remainder's atoms (those of weight 0 dropped); re-whitened exactly.
    w : numpy.ndarray, shape (K + k,)
        Their weights, summing to 1.
    gamma : float
        The factor on ``wi``.
    """
    lift = np.hstack([np.ones((len(wi), 1)), Yi])
    M1 = lift.T @ (lift * wi[:, None])
    lam_max = float(np.linalg.eigvalsh(0.5 * (M1 + M1.T))[-1])
    gamma = min(1.0, (1.0 - 1e-9) / lam_max) if lam_max > 0 else 1.0
    mo, Co, mass = _remainder(Yi, gamma * wi)
    Yo, wo = _symmetric_atoms(mo, Co, mass, equal=False)
    keep = wo > 1e-12  # at the limit of γ some eigenvalue of C_o is ~0: atoms no draw would pick
    Y, w = np.vstack([Yi, Yo[keep]]), np.concatenate([gamma * wi, wo[keep]])
    return _whiten(Y, w), w / w.sum(), gamma


class _Candidate(NamedTuple):
    """One law the search compared: its realised probability and how it was made."""

    score: float
    depth: float
    corrections: int
    gamma: float
    Y: np.ndarray
    w: np.ndarray
    Z: np.ndarray
    """Realised states of its rollouts, shape (K, nz, per_atom)."""


def tune_for_truth(attack: UnionAttack, loop: ClosedLoop, seed: int, *, per_atom: int = SEARCH_ROLLOUTS,
                   depths: tuple[float, ...] = SEARCH_DEPTHS,
                   corrections: int = SEARCH_CORRECTIONS) -> UnionAttack:
    """The union attack tuned on the nonlinear closed loop: a search over laws with the planned
    moments for one that puts the most rollouts inside the union at the attacked step.

    For a nonlinear robot the attack's noise ``η = Q y + (I − QQᵀ) ζ`` does not land the state on
    the atoms: ``S = ∂Z_t/∂η`` is the linearisation, the realised state of an atom's rollouts is
    shifted (second-order terms) and spread (``ζ`` moves it through them), and an atom on an
    obstacle's boundary lands inside for a fraction of its rollouts only. Every law of ``y`` with
    mean 0 and covariance ``I_r`` keeps every noise term's planned moments (the module notes), so
    the search may change the law freely within that set:

    * each inside atom's target moves ``depth`` standard deviations (of its rollouts' realised
      state, along the way in) into its obstacle, the bisector at a corner (:func:`_inward`);
    * its noise ``y_k`` is corrected by Newton steps with the linearisation as Jacobian,
      ``y_k += diag(1/s) Uᵀ (target_k − mean realised state_k)`` (``corrections`` flights);
    * the inside weights are scaled by the largest ``γ <= 1`` for which a remainder completes the
      moments exactly (:func:`complete_law`).

    Candidates are the linearised law and every (depth, correction) pair; the one with the largest
    estimated probability inside (``Σ_k w_k`` × the share of atom ``k``'s rollouts inside, on
    ``per_atom`` rollouts per atom with the same ``ζ`` for every candidate) is kept. A candidate
    with a non-finite realised state is never kept. A derivative-free search on a grid, not a proof
    of the worst law: what it reaches is a lower bound on how far the truth can be pushed, and its
    estimate of the winner is biased up (best of many, on the rollouts it was tuned on).

    Parameters
    ----------
    attack : UnionAttack
        From :func:`build_union_attack` on the same loop.
    loop : ClosedLoop
    seed : int
        The search draws from ``SeedSequence(seed, spawn_key=(_SEARCH_KEY,))``.
    per_atom : int
        Rollouts per atom and candidate, at least 2.
    depths : tuple of float
        Depths tried.
    corrections : int
        Newton corrections per depth.

    Returns
    -------
    UnionAttack
        With the chosen law (``Y``, ``weights``; ``atoms`` their linearised images), ``mass`` and
        ``mass_by_member`` as realised on the search's rollouts, and :attr:`UnionAttack.search`.

    Raises
    ------
    ValueError
        ``per_atom < 2`` or ``corrections < 0``.
    """
    if per_atom < 2 or corrections < 0:
        raise ValueError(f"tune_for_truth: per_atom must be >= 2 and corrections >= 0, got {per_atom}, "
                         f"{corrections}")
    t, plan = attack.step, loop.plan
    obstacles, _ = union_obstacles(plan)
    U, s, Q = attack.span, attack.scales, attack.Q
    mean = plan.mean[t]
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(_SEARCH_KEY,)))
    G = rng.standard_normal((loop.D, per_atom))
    zeta = G - Q @ (Q.T @ G)
    # Atoms per flight so that the stacked noise stays within about validate's chunk (4 M numbers).
    group = max(1, 4_000_000 // max(loop.D * per_atom, 1))

    def fly(Y: np.ndarray) -> np.ndarray:
        """Realised states of every atom's rollouts, shape (K, nz, per_atom)."""
        out = np.empty((Y.shape[0], loop.nz, per_atom))
        for a in range(0, Y.shape[0], group):
            Yg = Y[a : a + group]
            eta = np.tile(zeta, len(Yg)) + Q @ np.repeat(Yg.T, per_atom, axis=1)
            with np.errstate(over="ignore", invalid="ignore"):
                Z = loop.states_at(t, eta)
            out[a : a + len(Yg)] = Z.reshape(loop.nz, len(Yg), per_atom).transpose(1, 0, 2)
        return out

    def score(Z: np.ndarray, w: np.ndarray) -> float:
        """``Σ_k w_k`` × share of atom k's rollouts inside; -inf with a non-finite state (validate
        would refuse the family: never the law to keep)."""
        if not np.isfinite(Z).all():
            return -np.inf
        K = Z.shape[0]
        ins = in_union(Z.transpose(0, 2, 1).reshape(-1, loop.nz), obstacles).reshape(K, per_atom)
        return float(w @ ins.mean(axis=1))

    def to_y(X: np.ndarray) -> np.ndarray:
        return cast(np.ndarray, ((X - mean) @ U) / s)

    inside = in_union(attack.atoms, obstacles)
    Xi, wi = attack.atoms[inside], attack.weights[inside]
    Zb = fly(attack.Y)
    best = _Candidate(score(Zb, attack.weights), np.nan, 0, 1.0, attack.Y, attack.weights, Zb)
    linearised = best.score
    n_cand = 1
    if len(wi) and np.isfinite(Zb[inside]).all():
        dirs = np.array([_inward(x, obstacles) for x in Xi])
        spread = np.array([np.std(d @ Zk) for d, Zk in zip(dirs, Zb[inside], strict=True)])
        for depth in depths:
            T = Xi + depth * spread[:, None] * dirs
            c = np.zeros((len(wi), len(s)))
            for k in range(corrections + 1):
                Y, w, gamma = complete_law(to_y(T) + c, wi)
                Z = fly(Y)
                n_cand += 1
                f = score(Z, w)
                if f > best.score:
                    best = _Candidate(f, float(depth), k, gamma, Y, w, Z)
                if k == corrections or not np.isfinite(f):
                    break  # no correction from non-finite states: the next depth starts afresh
                # Newton: pull each inside atom's mean realised state onto its target.
                dev = Z[: len(wi)] - T[:, :, None]
                wrap_differences(dev.transpose(1, 0, 2), loop.angles)
                c -= (dev.mean(axis=2) @ U) / s
    f, depth, k, gamma, Y, w, Z = best
    members = np.array([[np.all(Zk.T @ R.T <= b, axis=1).mean() for R, b in obstacles] for Zk in Z])
    search = TruthSearch(per_atom=per_atom, seed=seed, linearised=linearised, tuned=f, depth=depth,
                         corrections=k, scale=gamma, candidates=n_cand)
    return replace(attack, mass=f, mass_by_member=w @ members, atoms=mean + (Y * s) @ U.T, weights=w,
                   Y=Y, search=search)
