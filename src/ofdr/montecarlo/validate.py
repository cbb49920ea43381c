"""Monte Carlo validation of a plan: fly the exported controller under many noise realisations.

The real closed loop is simulated — true dynamics, noisy measurements, the Kalman filter with the
exported gains ``L_t`` and the policy ``u_t = K_t ẑ_t + k_t`` — vectorised over rollouts (one array
operation per time step for a whole chunk of rollouts), with noise of the chosen family but
exactly the planned means and covariances. Reported per step and obstacle: the empirical
probability of being inside the obstacle with a 95 % Wilson interval, against the risk the plan
allocated.

The root is the planning-time belief: the true initial state is ``root_mean + F₀ η₀`` with
``F₀ F₀ᵀ = root_cov`` and the initial estimate equals ``root_mean``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ofdr.belief.closed_loop import closed_loop
from ofdr.errors import OptionError
from ofdr.montecarlo.noise import NoiseFamily, sqrt_factor
from ofdr.results.schema import PlanFile

_Z95 = 1.959963984540054


def wilson_interval(k: np.ndarray, n: int, z: float = _Z95) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval of a binomial proportion ``k / n`` (elementwise)."""
    k = np.asarray(k, dtype=float)
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo = np.where(k <= 0, 0.0, np.clip(centre - half, 0.0, 1.0))
    hi = np.where(k >= n, 1.0, np.clip(centre + half, 0.0, 1.0))
    return lo, hi


@dataclass(frozen=True)
class WorstCase:
    """The attack of the ``worst-case`` family on the plan's most critical step and obstacle.

    In the whitened position frame of that step, ``v`` points from the planned mean to a target a
    hair inside the obstacle next to its Mahalanobis-nearest point (``|v| = d'``, just above the
    distance ``d_C``). The stacked whitened noise is ``η = ĝ ξ + u ζ₂ + (rest of ζ)`` with ``ĝ`` the
    noise direction that moves the position along ``v`` and ``u`` the one that moves it across:
    ``ξ = d'`` with probability ``1/(1 + d'²)`` (the rollout lands on the target, inside) and
    ``−1/d'`` otherwise, the Cantelli-tight two-point law of the projection on the supporting
    line's normal; ``ζ₂ = 0`` on the rare branch and ``N(0, 1/(1 − q))`` on the other, so every
    noise term keeps mean 0 and identity whitened covariance and stays uncorrelated.
    """

    step: int
    obstacle: int
    d: float
    """Mahalanobis distance from the planned mean to the obstacle, ``d_C``."""
    mass: float
    """Probability put inside: ``1 / (1 + d'²)``, the exact DR bound of the polytope."""
    g: np.ndarray = field(repr=False)
    """Unit noise direction moving the position along ``v``, shape (D,)."""
    u: np.ndarray = field(repr=False)
    """Unit noise direction moving the position across ``v``, shape (D,)."""
    dprime: float = 0.0


@dataclass(eq=False)
class FamilyReport:
    """Monte Carlo figures of one noise family (arrays over steps ``0..N``, step 0 the root)."""

    family: str
    violation: np.ndarray
    ci_low: np.ndarray
    ci_high: np.ndarray
    allocated: np.ndarray
    bound: np.ndarray
    step_total: np.ndarray
    step_total_ci: tuple[np.ndarray, np.ndarray]
    worst_ratio: float
    worst_step: int
    path_collision: float
    path_collision_ci: tuple[float, float]
    workspace_exit: float
    mean_error: np.ndarray
    cov_error: np.ndarray
    worst_case: WorstCase | None = None
    rollouts_xy: np.ndarray | None = None
    rollouts_hit: np.ndarray | None = None

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "violation": self.violation.tolist(),
            "ci_low": self.ci_low.tolist(),
            "ci_high": self.ci_high.tolist(),
            "allocated": self.allocated.tolist(),
            "bound": self.bound.tolist(),
            "step_total": self.step_total.tolist(),
            "step_total_ci_low": self.step_total_ci[0].tolist(),
            "step_total_ci_high": self.step_total_ci[1].tolist(),
            "worst_ratio": self.worst_ratio,
            "worst_step": self.worst_step,
            "path_collision": self.path_collision,
            "path_collision_ci": list(self.path_collision_ci),
            "workspace_exit": self.workspace_exit,
            "moment_error": {
                "mean": self.mean_error.tolist(),
                "cov": self.cov_error.tolist(),
                "max_mean": float(self.mean_error.max()),
                "max_cov": float(self.cov_error.max()),
            },
        }
        if self.worst_case is not None:
            w = self.worst_case
            d["worst_case"] = {"step": w.step, "obstacle": w.obstacle, "d": w.d,
                               "mass": w.mass}
        return d


@dataclass(eq=False)
class ValidationReport:
    """Monte Carlo validation of one plan under several noise families."""

    plan: PlanFile
    samples: int
    seed: int
    families: dict[str, FamilyReport]
    rollout_steps_per_s: float
    elapsed_s: float

    def to_dict(self) -> dict[str, Any]:
        from ofdr import __version__

        return {
            "ofdr_version": __version__,
            "samples": self.samples,
            "seed": self.seed,
            "mode": self.plan.mode,
            "alpha": self.plan.alpha,
            "risk_allocation": self.plan.risk_allocation,
            "steps": self.plan.steps,
            "obstacles": list(self.plan.obstacle_names),
            "rollout_steps_per_s": self.rollout_steps_per_s,
            "elapsed_s": self.elapsed_s,
            "families": {k: v.to_dict() for k, v in self.families.items()},
        }


class ClosedLoop:
    """The plan's closed loop, ready to simulate.

    Parameters
    ----------
    plan : PlanFile
    """

    def __init__(self, plan: PlanFile) -> None:
        self.plan = plan
        nz = plan.A.shape[0]
        self.nz, self.q, self.r = nz, plan.G.shape[1], plan.H.shape[1]
        self.N = plan.steps
        self.F0 = sqrt_factor(plan.root_cov)
        self.Fw = sqrt_factor(plan.W)
        self.Fv = sqrt_factor(plan.V)
        self.D = nz + self.N * (self.q + self.r)
        # Obstacles, face-major flat: column f * n_obs + i.
        n_obs, F = plan.obstacle_offsets.shape if plan.n_obstacles else (0, 1)
        self.n_obs, self.F = n_obs, F
        self._oo = plan.obstacle_offsets.T.reshape(-1)
        # Face values as a linear map of Z: row f * n_obs + i is normal_fi · rel_i (face-major).
        if n_obs:
            nrm = plan.obstacle_normals.transpose(1, 0, 2)  # (F, n_obs, 2)
            M = np.einsum("fik,ikz->fiz", nrm, plan.rel).reshape(F * n_obs, -1)
        else:
            M = np.zeros((0, plan.A.shape[0]))
        # Only the columns of Z that matter (robot position, estimated obstacles' positions):
        # a few broadcast multiply-adds beat a matrix product with a tiny inner dimension.
        self._face_cols = [(j, M[:, j : j + 1].copy()) for j in range(M.shape[1]) if np.any(M[:, j])]
        self._pos = list(plan.position_index)
        # Noise as it enters: w_t -> G Fw η, v -> H Fv η.
        self._GFw = plan.G @ self.Fw
        self._HFv = plan.H @ self.Fv

    def slices(self) -> tuple[slice, list[slice], list[slice]]:
        """Positions in the stacked noise η of the initial state, each ``w_t`` and each ``v_{t+1}``."""
        nz, q, r, N = self.nz, self.q, self.r, self.N
        init = slice(0, nz)
        w = [slice(nz + t * q, nz + (t + 1) * q) for t in range(N)]
        base = nz + N * q
        v = [slice(base + t * r, base + (t + 1) * r) for t in range(N)]
        return init, w, v

    def _sensitivity(self, t: int) -> np.ndarray:
        """``∂[Z; Ẑ]_t / ∂η``, shape (2 nz, D)."""
        p, nz = self.plan, self.nz
        init, ws, vs = self.slices()
        S = np.zeros((2 * nz, self.D))
        S[:nz, init] = self.F0
        for j in range(t):
            Abar, Gbar = closed_loop(p.A, p.B, p.C, p.G, p.H, p.K[j], p.L[j])
            S = Abar @ S
            S[:, ws[j]] += Gbar[:, : self.q] @ self.Fw
            S[:, vs[j]] += Gbar[:, self.q :] @ self.Fv
        return S

    def worst_case(self) -> WorstCase:
        """The most critical (step, obstacle) of the path — least Mahalanobis distance from the
        planned mean to the obstacle — and the noise directions that attack it."""
        p = self.plan
        if self.n_obs == 0:
            raise OptionError("--noise worst-case: the plan has no obstacles to attack")
        polys = [_polygon_vertices(p.obstacle_normals[i], p.obstacle_offsets[i])
                 for i in range(self.n_obs)]
        best = (np.inf, 0, 0, None, None)
        for t in range(self.N + 1):
            for i, v in enumerate(polys):
                # The frame of p − c_i: its mean and covariance (cross-covariance included).
                cp = p.rel[i] @ p.cov[t] @ p.rel[i].T
                w, U = np.linalg.eigh(cp)
                if np.min(w) <= 1e-300:
                    continue
                Wh = (U / np.sqrt(w)).T  # whitening: Wh cp Whᵀ = I
                mu = Wh @ (p.rel[i] @ p.mean[t])
                vw = v @ Wh.T
                near = _nearest_on_polygon(mu, vw)
                dist = float(np.linalg.norm(near - mu))
                if dist < best[0]:
                    best = (dist, t, i, Wh, (near, vw.mean(axis=0), mu))
        d, t, i, Wh, (near, centre, mu) = best
        if Wh is None:
            raise OptionError("--noise worst-case: no step of the plan has position uncertainty")
        target = near + 1e-6 * (centre - near)  # a hair inside, next to the nearest point
        v = target - mu
        dprime = float(np.linalg.norm(v))
        vhat = v / dprime
        M = Wh @ p.rel[i] @ self._sensitivity(t)[: self.nz]  # whitened relative rows (2, D)
        g = vhat @ M
        u = np.array([-vhat[1], vhat[0]]) @ M
        return WorstCase(int(t), int(i), float(d), 1.0 / (1.0 + dprime**2),
                         g / np.linalg.norm(g), u / np.linalg.norm(u), dprime)

    def draw(self, family: NoiseFamily, rng: np.random.Generator, R: int,
             wc: WorstCase | None) -> np.ndarray:
        """Stacked standardised noise for ``R`` rollouts, shape (D, R) (one column a rollout)."""
        eta = family.standard(rng, (self.D, R))
        if family.name == "worst-case":
            assert wc is not None
            q = 1.0 / (1.0 + wc.dprime**2)
            rare = rng.random(R) < q
            xi = np.where(rare, wc.dprime, -1.0 / wc.dprime)
            z2 = np.where(rare, 0.0, rng.standard_normal(R) / np.sqrt(1.0 - q))
            # Replace the components along g and u (orthonormal) by ξ and ζ₂.
            eta += np.outer(wc.g, xi - wc.g @ eta)
            eta += np.outer(wc.u, z2 - wc.u @ eta)
        return eta

    def simulate(self, eta: np.ndarray, keep: int = 0) -> dict[str, np.ndarray]:
        """Fly ``R`` rollouts with stacked standardised noise ``eta``, shape (D, R).

        States are kept column-wise, ``(nz, R)``, so each step is a few dense matrix products.

        Returns
        -------
        dict
            ``inside_counts (N+1, n_obs)``, ``any_counts (N+1,)``, ``hit (R,)``, ``exit (R,)``,
            ``dev_sum (N+1, nz)``, ``dev_outer (N+1, nz, nz)`` (sums of deviations from the planned
            mean), and ``xy (keep, N+1, 2)`` of the first ``keep`` rollouts.
        """
        p = self.plan
        R = eta.shape[1]
        N, nz, n_obs, F = self.N, self.nz, self.n_obs, self.F
        init, ws, vs = self.slices()
        A, B, C = p.A, p.B, p.C
        GFw, HFv = self._GFw, self._HFv
        oo = self._oo[:, None]  # (F n_obs, 1)
        wn, wo = p.workspace_normals, p.workspace_offsets[:, None]
        z = p.root_mean[:, None] + self.F0 @ eta[init]
        zh = np.repeat(p.root_mean[:, None], R, axis=1)
        inside_counts = np.zeros((N + 1, n_obs), dtype=np.int64)
        any_counts = np.zeros(N + 1, dtype=np.int64)
        dev_sum = np.zeros((N + 1, nz))
        dev_outer = np.zeros((N + 1, nz, nz))
        hit = np.zeros(R, bool)
        exit_ = np.zeros(R, bool)
        k = min(keep, R)
        xy = np.zeros((k, N + 1, 2))
        pos_idx = self._pos
        for t in range(N + 1):
            if t > 0:
                j = t - 1
                Bu = B @ (p.K[j] @ zh + p.k[j][:, None])
                pred = A @ zh + Bu
                z = A @ z + Bu + GFw @ eta[ws[j]]
                y = C @ z + HFv @ eta[vs[j]]
                zh = pred + p.L[j] @ (y - C @ pred)
            pos = z[pos_idx]
            if n_obs:
                sv = -oo
                for j, col in self._face_cols:
                    sv = sv + col * z[j]
                ins = sv[:n_obs] <= 0.0
                for f in range(1, F):
                    ins &= sv[f * n_obs : (f + 1) * n_obs] <= 0.0
                inside_counts[t] += np.count_nonzero(ins, axis=1)
                anyi = ins.any(axis=0)
                any_counts[t] += int(np.count_nonzero(anyi))
                hit |= anyi
            exit_ |= (wn @ pos > wo).any(axis=0)
            dev = z - p.mean[t][:, None]
            dev_sum[t] = dev.sum(axis=1)
            dev_outer[t] = dev @ dev.T
            if k:
                xy[:, t] = pos[:, :k].T
        return {"inside_counts": inside_counts, "any_counts": any_counts, "hit": hit,
                "exit": exit_, "dev_sum": dev_sum, "dev_outer": dev_outer, "xy": xy}


def _polygon_vertices(normals: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Vertices (in order) of a convex polygon given by (padded) half-spaces."""
    real = np.linalg.norm(normals, axis=1) > 0
    n, o = normals[real], offsets[real]
    ang = np.arctan2(n[:, 1], n[:, 0])
    order = np.argsort(ang)
    n, o = n[order], o[order]
    n2, o2 = np.roll(n, -1, axis=0), np.roll(o, -1)
    det = n[:, 0] * n2[:, 1] - n[:, 1] * n2[:, 0]
    x = (o * n2[:, 1] - n[:, 1] * o2) / det
    y = (n[:, 0] * o2 - o * n2[:, 0]) / det
    return np.stack([x, y], axis=1)


def validate(
    plan: PlanFile,
    families: list[NoiseFamily],
    samples: int = 10000,
    seed: int = 0,
    keep: int = 300,
    chunk_floats: int = 4_000_000,
) -> ValidationReport:
    """Monte Carlo validation of a plan.

    Parameters
    ----------
    plan : PlanFile
        From :func:`ofdr.resultfile.load_plan`.
    families : list of NoiseFamily
    samples : int
        Rollouts per family, >= 1.
    seed : int
        Each family draws from its own child of ``numpy.random.SeedSequence(seed)``.
    keep : int
        Rollouts per family whose positions are kept for the figure.
    chunk_floats : int
        Rollouts are simulated in chunks of about this many noise values (bounded memory).

    Returns
    -------
    ValidationReport
    """
    if not isinstance(samples, int) or samples < 1:
        raise OptionError(f"--samples: must be an integer >= 1, got {samples!r}")
    if not isinstance(seed, int) or seed < 0:
        raise OptionError(f"--seed: must be a non-negative integer, got {seed!r}")
    if not families:
        raise OptionError("--noise: give at least one family")
    loop = ClosedLoop(plan)
    chunk = max(256, min(samples, chunk_floats // max(loop.D, 1)))
    children = np.random.SeedSequence(seed).spawn(len(families))
    allocated = plan.allocated()
    reports: dict[str, FamilyReport] = {}
    t0 = time.perf_counter()
    for fam, ss in zip(families, children, strict=True):
        rng = np.random.default_rng(ss)
        wc = loop.worst_case() if fam.name == "worst-case" else None
        acc: dict[str, Any] = {}
        hits, exits, xy = [], [], None
        done = 0
        while done < samples:
            R = min(chunk, samples - done)
            eta = loop.draw(fam, rng, R, wc)
            out = loop.simulate(eta, keep=keep if done == 0 else 0)
            for k in ("inside_counts", "any_counts", "dev_sum", "dev_outer"):
                acc[k] = acc.get(k, 0) + out[k]
            hits.append(out["hit"])
            exits.append(out["exit"])
            if done == 0:
                xy = out["xy"]
                hit_keep = out["hit"][: out["xy"].shape[0]].copy()
            done += R
        n = samples
        viol = acc["inside_counts"] / n
        lo, hi = wilson_interval(acc["inside_counts"], n)
        tot = acc["any_counts"] / n
        tlo, thi = wilson_interval(acc["any_counts"], n)
        alloc_tot = allocated.sum(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(alloc_tot > 0, tot / alloc_tot, np.where(tot > 0, np.inf, 0.0))
        hit_n = int(np.concatenate(hits).sum())
        plo, phi = wilson_interval(np.array(hit_n), n)
        mean_dev = acc["dev_sum"] / n
        cov_emp = acc["dev_outer"] / n - np.einsum("ti,tj->tij", mean_dev, mean_dev)
        if n > 1:
            cov_emp *= n / (n - 1)
        scale = np.sqrt(np.maximum(np.trace(plan.cov, axis1=1, axis2=2), 1e-300))
        mean_err = np.linalg.norm(mean_dev, axis=1) / scale
        cov_norm = np.maximum(np.linalg.norm(plan.cov, axis=(1, 2)), 1e-300)
        cov_err = np.linalg.norm(cov_emp - plan.cov, axis=(1, 2)) / cov_norm
        reports[fam.label] = FamilyReport(
            family=fam.label, violation=viol, ci_low=lo, ci_high=hi, allocated=allocated,
            bound=plan.risk_per_obstacle, step_total=tot, step_total_ci=(tlo, thi),
            worst_ratio=float(ratio.max()), worst_step=int(ratio.argmax()),
            path_collision=hit_n / n, path_collision_ci=(float(plo), float(phi)),
            workspace_exit=float(np.concatenate(exits).mean()),
            mean_error=mean_err, cov_error=cov_err, worst_case=wc,
            rollouts_xy=xy, rollouts_hit=hit_keep,
        )
    elapsed = time.perf_counter() - t0
    steps = samples * len(families) * (plan.steps + 1)
    return ValidationReport(plan, samples, seed, reports, steps / max(elapsed, 1e-12), elapsed)
