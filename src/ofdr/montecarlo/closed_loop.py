"""The simulated closed loop of a plan (:class:`ClosedLoop`): its rollouts flown through
:mod:`ofdr.montecarlo.flight` (or in one compiled call, :mod:`ofdr.montecarlo.rollouts`), the union
events counted at every step and between samples, and the ``worst-case`` family's attacks."""

from __future__ import annotations

from typing import Any, cast

import numpy as np

from ofdr.belief.closed_loop import closed_loop
from ofdr.errors import OptionError, ResultFileError
from ofdr.montecarlo.attack import (
    SEARCH_ROLLOUTS,
    UnionAttack,
    build_union_attack,
    tune_for_truth,
    union_obstacles,
    union_values,
    walls_are_risk,
)
from ofdr.montecarlo.flight import (
    AffinePolicy,
    Flight,
    LinearDynamics,
    NonlinearDynamics,
    OnlineNonlinearFilter,
    SaturatedPolicy,
    ScheduledGainFilter,
    dynamics_for,
)
from ofdr.montecarlo.inside import InsideTest
from ofdr.montecarlo.noise import NoiseFamily, sqrt_factor
from ofdr.montecarlo.report import WorstCase
from ofdr.problem.geometry import WHITEN_JITTER, nearest_boundary_point, whiten_polygons, wrap_differences
from ofdr.problem.model import StateModel
from ofdr.results.plan import Plan
from ofdr.risk._jit import HAVE_NUMBA


class NothingToAttack(OptionError):
    """The ``worst-case`` family has no obstacle (or no uncertain step) to attack on this plan."""


class ClosedLoop:
    """The plan's closed loop, ready to simulate.

    The model (A, B, G, C, H, W, V), the relative-position maps ``rel``, the obstacle faces
    (``face_rows``, ``face_offsets``) and polygons (``vertices``, ``n_faces``) are ``plan.model``'s;
    nothing is rebuilt here. The rollouts are flown
    step by step as the robot would (predict, measure, correct) by :class:`~ofdr.montecarlo.flight.Flight`
    (the one implementation of the true dynamics and the filter, shared with ``ofdr run``) — independent
    of :func:`ofdr.belief.closed_loop.closed_loop`, whose matrices give the noise sensitivity that
    the ``worst-case`` attack needs (tests check that the two agree).

    Parameters
    ----------
    plan : Plan

    Raises
    ------
    ResultFileError
        If any array of the plan is NaN or infinite.
    """

    #: Fly nonlinear rollouts in one compiled call when numba is there (:attr:`compiled_flight`);
    #: False (on an instance or the class) takes the flight pieces, for comparison.
    use_compiled_flight: bool = True
    #: The compiled EKF flight's rollouts in lanes (:mod:`ofdr.montecarlo.lanes`; the same flights to
    #: the bit); False flies them one at a time, for comparison.
    use_lanes: bool = True

    def __init__(self, plan: Plan) -> None:
        self.plan = plan
        self.model = geo = plan.model
        _check_plan_finite(plan, geo)
        nz = geo.A.shape[0]
        self.nz, self.q, self.r = nz, geo.G.shape[1], geo.H.shape[1]
        self.N = plan.steps
        self.F0 = sqrt_factor(plan.root_cov)
        self.D = nz + self.N * (self.q + self.r)
        # Obstacles, face-major flat: row f * n_obs + i is face f of obstacle i.
        n_obs, F = geo.face_offsets.shape if geo.face_offsets.shape[0] else (0, 1)
        self.n_obs, self.F = n_obs, F
        self._oo = geo.face_offsets.T.reshape(-1)
        M = geo.face_rows.transpose(1, 0, 2).reshape(F * n_obs, nz) if n_obs else np.zeros((0, nz))
        # Which rollouts are inside which obstacle (bucketed when a map has many pieces).
        self._inside = InsideTest(M, self._oo, n_obs, geo.vertices,
                                  np.array([zi is None for zi in geo.obstacle_z_index], dtype=bool))
        self._pos = list(plan.position_index)
        # The true dynamics, sensors and filter: the one implementation ofdr run flies too.
        self.dynamics: LinearDynamics | NonlinearDynamics = dynamics_for(geo)
        # With walls = "risk" leaving the room is inside the union (a violation).
        self.walls_risk = walls_are_risk(plan)
        self._substeps: dict[int, list[tuple[np.ndarray, np.ndarray]] | np.ndarray] = {}
        # A heading that turned once more than the plan's is the same heading: deviations from the
        # plan's moments wrap it (else one flight circling once shows as a 2π moment error).
        self._angles = (np.flatnonzero(self.dynamics.kernel.ang_z)
                        if isinstance(self.dynamics, NonlinearDynamics) else np.zeros(0, dtype=np.int64))
        # Flights flown ahead (fly_ahead) for the simulate of the same noise array, by its id.
        self._ahead: dict[int, tuple[np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}

    @property
    def angles(self) -> np.ndarray:
        """Rows of the state that are angles (a heading), shape (k,) int: deviations wrap them."""
        return self._angles

    @property
    def Fw(self) -> np.ndarray:
        """Factor of the process noise covariance, ``Fw Fwᵀ = W``, shape (q, q)."""
        return self.dynamics.Fw

    @property
    def Fv(self) -> np.ndarray:
        """Factor of the measurement noise covariance, ``Fv Fvᵀ = V``, shape (r, r)."""
        return self.dynamics.Fv

    def flight(self) -> Flight:
        """The plan flown as exported: true dynamics, its policy ``u = K_t ẑ + k_t`` and the
        filter with its gains ``L_t`` (:mod:`ofdr.montecarlo.flight`)."""
        p = self.plan
        d = self.dynamics
        if isinstance(d, NonlinearDynamics):
            # The nonlinear truth, flown with the filter run online (Jacobians at the estimate, or
            # the UKF) and the saturated policy about the nominal.
            assert p.u_nominal is not None
            ukf = p.options.get("estimator") == "ukf"
            return Flight(d, OnlineNonlinearFilter(d, p.root_cov, ukf),
                          SaturatedPolicy(p.K, p.u_nominal, p.mean, d))
        return Flight(d, ScheduledGainFilter(d, p.L), AffinePolicy(p.K, p.k))

    def step_matrices(self, j: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(A, B, C)`` of step ``j`` of the (linearised) closed loop: the model's for a linear
        robot; a nonlinear one's Jacobians at the nominal ``(z̄_j, ū_j)`` (``C`` at ``z̄_{j+1}``)."""
        g, p = self.model, self.plan
        if g.robot is None:
            return g.A, g.B, g.C
        assert p.u_nominal is not None
        n, pr = g.n_robot, g.robot.p
        A, B, C = g.A.copy(), g.B.copy(), g.C.copy()
        A[:n, :n], B[:n] = g.robot.jacobians(p.mean[j, :n], p.u_nominal[j])
        C[:pr] = 0.0
        C[:pr, :n] = g.robot.measure_jacobian(p.mean[j + 1, :n])
        return A, B, C

    @property
    def compiled_flight(self) -> bool:
        """Whether :meth:`simulate` flies a nonlinear robot's rollouts through every step in one
        compiled call (:mod:`ofdr.montecarlo.rollouts`: the same arithmetic as the flight pieces,
        about 5x faster); False without numba, for a linear robot (a few dense products a step)
        and when :attr:`use_compiled_flight` is turned off."""
        return self.use_compiled_flight and HAVE_NUMBA and isinstance(self.dynamics, NonlinearDynamics)

    def _union_event(self, z: np.ndarray,
                     pos: np.ndarray) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
        """``(counts, outside, in_union)`` of states ``z (nz, R)`` at positions ``pos (2, R)``:
        rollouts inside each obstacle (None without obstacles), outside the room, and inside the
        union (any obstacle, or outside the room with walls = risk)."""
        p = self.plan
        outside = (p.workspace_normals @ pos > p.workspace_offsets[:, None]).any(axis=0)
        in_union = outside.copy() if self.walls_risk else np.zeros(z.shape[1], bool)
        counts = None
        if self.n_obs:
            counts, ins_any = self._inside(z, pos)
            in_union |= ins_any
        return counts, outside, in_union

    def _fly_compiled(self, z0: np.ndarray, eta: np.ndarray,
                      upto: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """True states and estimates of every step ``0..N``, shape (N + 1, nz, R) (:func:`rollouts.fly`),
        and the process noise as it entered, ``G F_w w_t``, shape (N, nz, R); with ``upto`` the steps
        ``0..upto`` only (``N`` read as ``upto`` in those shapes)."""
        from ofdr.montecarlo import rollouts  # lazy: numba (optional; rollouts compiles with it at import)

        p, d = self.plan, self.dynamics
        assert isinstance(d, NonlinearDynamics) and p.u_nominal is not None
        _, ws, vs = self.slices()
        R, N = eta.shape[1], self.N if upto is None else upto
        W = np.empty((N, self.nz, R))
        V = np.empty((N, d.HFv.shape[0], R))
        for t in range(N):  # the flight pieces' products, so the same noise to the bit
            np.matmul(d.GFw, eta[ws[t]], out=W[t])
            np.matmul(d.HFv, eta[vs[t]], out=V[t])
        Zs, Zhs = rollouts.fly(d.kernel, p.options.get("estimator") == "ukf", p.mean[: N + 1],
                               p.u_nominal[:N], p.K[:N], z0, p.root_mean, p.root_cov, W, V,
                               in_lanes=self.use_lanes)
        return Zs, Zhs, W

    def fly_ahead(self, eta: np.ndarray) -> None:
        """Fly the rollouts of ``eta`` (D, R) now, for the :meth:`simulate` of this very array
        (:attr:`compiled_flight` only; otherwise nothing): ``validate`` flies the next chunk in a
        thread while this one's figures are summed. The same flight :meth:`simulate` would fly."""
        if not self.compiled_flight:
            return
        init, _, _ = self.slices()
        z = self.plan.root_mean[:, None] + self.F0 @ eta[init]
        self._ahead[id(eta)] = (eta, self._fly_compiled(z, eta))

    def states_at(self, t: int, eta: np.ndarray) -> np.ndarray:
        """True states of ``R`` rollouts at step ``t`` (flown no further), shape (nz, R).

        The same flight as :meth:`simulate`'s (compiled when :attr:`compiled_flight`, else the
        flight pieces), for the attack's search (:func:`ofdr.montecarlo.attack.tune_for_truth`).

        Parameters
        ----------
        t : int
            Step in ``0..N``.
        eta : numpy.ndarray, shape (D, R)
            Stacked standardised noise, as :meth:`simulate` takes it.

        Raises
        ------
        ValueError
            ``t`` outside ``0..N``.
        """
        if not 0 <= t <= self.N:
            raise ValueError(f"states_at: step {t} outside 0..{self.N}")
        init, ws, vs = self.slices()
        p = self.plan
        z = p.root_mean[:, None] + self.F0 @ eta[init]
        if self.compiled_flight:
            return cast(np.ndarray, self._fly_compiled(z, eta, upto=t)[0][t])
        zh = np.repeat(p.root_mean[:, None], eta.shape[1], axis=1)
        flight = self.flight()
        for j in range(t):
            z, zh, _ = flight.step(z, zh, j, eta[ws[j]], eta[vs[j]])
        return cast(np.ndarray, z)

    def true_states(self, eta: np.ndarray) -> np.ndarray:
        """True states of ``R`` rollouts at every step ``0..N``, shape (N + 1, nz, R): the flight
        of :meth:`simulate` (compiled when :attr:`compiled_flight`, else the flight pieces), for
        statistics that need each rollout (:mod:`ofdr.montecarlo.calibration`).

        Parameters
        ----------
        eta : numpy.ndarray, shape (D, R)
            Stacked standardised noise, as :meth:`simulate` takes it.
        """
        init, ws, vs = self.slices()
        p = self.plan
        z = p.root_mean[:, None] + self.F0 @ eta[init]
        if self.compiled_flight:
            return np.asarray(self._fly_compiled(z, eta)[0])
        out = np.empty((self.N + 1, self.nz, eta.shape[1]))
        out[0] = z
        zh = np.repeat(p.root_mean[:, None], eta.shape[1], axis=1)
        flight = self.flight()
        for j in range(self.N):
            z, zh, _ = flight.step(z, zh, j, eta[ws[j]], eta[vs[j]])
            out[j + 1] = z
        return out

    def substep_maps(self, between: int) -> list[tuple[np.ndarray, np.ndarray]] | np.ndarray:
        """How the state moves between two samples, at the sub-steps ``τ = k / between`` of ``dt``
        (``k = 1 .. between − 1``), for :meth:`simulate`'s between-step check.

        The discrete model is read as a zero-order hold: the input is held over the step and the
        step's noise arrives at its end. A linear robot's ``z(τ dt) = A_τ z_t + B_τ u_t`` with
        ``[[A_τ, B_τ], [0, I]]`` the principal ``τ``-th power of ``[[A, B], [0, I]]`` (for the
        double integrator ``p + τ dt v + (τ dt)²/2 a``, the continuous motion under a held
        acceleration). A nonlinear robot's model is one Euler step of ``dt``; its sub-steps lie on
        that step's segment, ``z_t + τ (F(z_t, u_t) − z_t)``.

        Returns
        -------
        list of (A_τ, B_τ) for a linear robot, shapes (nz, nz), (nz, m); the ``τ`` values, shape
        (between − 1,), for a nonlinear one.

        Raises
        ------
        OptionError
            A linear model with no real continuous-time reading (``[[A, B], [0, I]]`` has an
            eigenvalue on the closed negative real axis).
        """
        cached = self._substeps.get(between)
        if cached is not None:  # every chunk asks again
            return cached
        taus = np.arange(1, between) / between
        if isinstance(self.dynamics, NonlinearDynamics):
            self._substeps[between] = taus
            return taus
        from scipy.linalg import fractional_matrix_power

        g = self.model
        nz, m = g.A.shape[0], g.B.shape[1]
        M = np.eye(nz + m)
        M[:nz, :nz], M[:nz, nz:] = g.A, g.B
        ev = np.linalg.eigvals(M)
        if np.any((np.abs(ev.imag) < 1e-12) & (ev.real <= 0.0)):
            raise OptionError("--between: the model's A has an eigenvalue on the negative real axis: it "
                              "has no real continuous-time reading between samples; drop --between")
        maps = []
        for tau in taus:
            P = np.real_if_close(fractional_matrix_power(M, tau), tol=1e6)
            if np.iscomplexobj(P):
                raise OptionError("--between: the model has no real continuous-time reading between "
                                  "samples; drop --between")
            maps.append((np.ascontiguousarray(P[:nz, :nz]), np.ascontiguousarray(P[:nz, nz:])))
        self._substeps[between] = maps
        return maps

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
        p, g, nz = self.plan, self.model, self.nz
        init, ws, vs = self.slices()
        S = np.zeros((2 * nz, self.D))
        S[:nz, init] = self.F0
        for j in range(t):
            Aj, Bj, Cj = self.step_matrices(j)
            Abar, Gbar = closed_loop(Aj, Bj, Cj, g.G, g.H, p.K[j], p.L[j])
            S = Abar @ S
            S[:, ws[j]] += Gbar[:, : self.q] @ self.Fw
            S[:, vs[j]] += Gbar[:, self.q :] @ self.Fv
        return S

    def critical(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Mahalanobis geometry of every step and obstacle, in the planner's whitened frames.

        Returns
        -------
        dist : (N+1, n_obs) distance from the planned mean to the obstacle's boundary (``inf``
            where the relative position has no uncertainty)
        Wh : (N+1, n_obs, 2, 2) whitening maps (:func:`ofdr.problem.geometry.whiten_polygons`)
        mu : (N+1, n_obs, 2) whitened planned mean
        near : (N+1, n_obs, 2) its nearest boundary point
        centre : (N+1, n_obs, 2) mean of the whitened polygon's vertices
        """
        p, g = self.plan, self.model
        cp = np.einsum("iaz,tzw,ibw->tiab", g.rel, p.cov, g.rel)
        Wh, vw, _, _ = whiten_polygons(cp, g.vertices, g.face_normals, g.face_offsets)
        mu = np.einsum("tiab,ibz,tz->tia", Wh, g.rel, p.mean)
        near, dist = nearest_boundary_point(mu, vw)
        real = np.arange(g.vertices.shape[1])[None, :] < g.n_faces[:, None]  # (n_obs, F')
        centre = (vw * real[..., None]).sum(axis=-2) / g.n_faces[:, None]
        lam = np.linalg.eigvalsh(cp)
        certain = lam[..., 0] <= WHITEN_JITTER * np.maximum(lam[..., 1], 1e-300)
        return np.where(certain, np.inf, dist), Wh, mu, near, centre

    def worst_case(self) -> WorstCase:
        """The most critical (step, obstacle) of the path — least Mahalanobis distance from the
        planned mean to the obstacle — and the noise directions that attack it.

        Raises
        ------
        NothingToAttack
            If the plan has no obstacles or no step with position uncertainty.
        """
        g = self.model
        if self.n_obs == 0:
            raise NothingToAttack("--noise worst-case: the plan has no obstacles to attack")
        dist, Wh_all, mu_all, near_all, centre_all = self.critical()
        if not np.any(np.isfinite(dist)):
            raise NothingToAttack("--noise worst-case: no step of the plan has position uncertainty")
        t, i = np.unravel_index(int(np.argmin(dist)), dist.shape)
        d, Wh, mu = float(dist[t, i]), Wh_all[t, i], mu_all[t, i]
        near, centre = near_all[t, i], centre_all[t, i]
        target = near + 1e-6 * (centre - near)  # a hair inside, next to the nearest point
        v = target - mu
        dprime = float(np.linalg.norm(v))
        vhat = v / dprime
        M = Wh @ g.rel[i] @ self._sensitivity(int(t))[: self.nz]  # whitened relative rows (2, D)
        gg = vhat @ M
        u = np.array([-vhat[1], vhat[0]]) @ M
        return WorstCase(int(t), int(i), d, 1.0 / (1.0 + dprime**2),
                         gg / np.linalg.norm(gg), u / np.linalg.norm(u), dprime)

    def union_attack(self, seed: int = 0, *, per_atom: int = SEARCH_ROLLOUTS) -> UnionAttack:
        """The union attack (:mod:`ofdr.montecarlo.attack`): at the step of the largest exact union
        value, noise whose state there follows the union SDP's worst-case law, all moments exact.
        For a nonlinear robot the law is then tuned on the nonlinear closed loop
        (:func:`~ofdr.montecarlo.attack.tune_for_truth`, ``per_atom`` rollouts per atom and
        candidate, drawn from a child of ``numpy.random.SeedSequence(seed)`` of its own).

        Raises
        ------
        NothingToAttack
            If the union is empty or its worst-case value is 0 at every step.
        """
        attack = build_union_attack(self)
        if isinstance(self.dynamics, NonlinearDynamics):
            attack = tune_for_truth(attack, self, seed, per_atom=per_atom)
        return attack

    def exit_bound(self) -> np.ndarray:
        """Per step, the exact worst-case probability of being outside the room (the walls' union
        alone, one SDP per step), shape (N+1,)."""
        walls, _ = union_obstacles(self.plan, walls=True, obstacles=False)
        return union_values(self.plan, walls)

    def draw(self, family: NoiseFamily, rng: np.random.Generator, R: int,
             wc: WorstCase | UnionAttack | None) -> np.ndarray:
        """Stacked standardised noise for ``R`` rollouts, shape (D, R) (one column a rollout)."""
        eta = family.standard(rng, (self.D, R))
        if family.name == "worst-case" and isinstance(wc, UnionAttack):
            return wc.draw(rng, eta)
        if family.name == "worst-case":
            assert isinstance(wc, WorstCase)
            q = 1.0 / (1.0 + wc.dprime**2)
            rare = rng.random(R) < q
            xi = np.where(rare, wc.dprime, -1.0 / wc.dprime)
            z2 = np.where(rare, 0.0, rng.standard_normal(R) / np.sqrt(1.0 - q))
            # Replace the components along g and u (orthonormal) by ξ and ζ₂.
            eta += np.outer(wc.g, xi - wc.g @ eta)
            eta += np.outer(wc.u, z2 - wc.u @ eta)
        return eta

    def simulate(self, eta: np.ndarray, keep: int = 0, estimate: bool = False,
                 between: int = 0) -> dict[str, Any]:
        """Fly ``R`` rollouts with stacked standardised noise ``eta``, shape (D, R).

        States are kept column-wise, ``(nz, R)``, so each step is a few dense matrix products.

        Parameters
        ----------
        eta : numpy.ndarray, shape (D, R)
        keep : int
            Positions of the first ``keep`` rollouts are returned (for the figure).
        estimate : bool
            Also return the moments of the estimate and of the filter error.

        Returns
        -------
        dict
            ``inside_counts (N+1, n_obs)``, ``any_counts (N+1,)`` (rollouts inside the union at each
            step: inside any obstacle, or outside the room when :attr:`walls_risk`),
            ``exit_counts (N+1,)`` (outside the room at each step), ``hit_count``, ``exit_count``
            (rollouts inside the union / outside the workspace at some step), ``dev_sum (N+1,
            nz)``, ``dev_outer (N+1, nz, nz)`` (sums of deviations of the true state from the
            planned mean, headings wrapped), ``xy (keep, N+1, 2)`` and ``hit_keep (keep,)`` of
            the first ``keep`` rollouts; with ``estimate`` also ``est_sum``, ``est_outer`` (the
            estimate's deviation from the planned mean) and ``err_sum``, ``err_outer`` (true state
            minus estimate), headings wrapped as well; with ``between`` also ``between_counts
            (N, between - 1)``: rollouts inside the union at the sub-steps ``k / between`` of each
            step (:meth:`substep_maps`).
        """
        p = self.plan
        R = eta.shape[1]
        N, nz, n_obs = self.N, self.nz, self.n_obs
        init, ws, vs = self.slices()
        flight = self.flight()
        z = p.root_mean[:, None] + self.F0 @ eta[init]
        zh = np.repeat(p.root_mean[:, None], R, axis=1)
        inside_counts = np.zeros((N + 1, n_obs), dtype=np.int64)
        any_counts = np.zeros(N + 1, dtype=np.int64)
        exit_counts = np.zeros(N + 1, dtype=np.int64)
        dev_sum = np.zeros((N + 1, nz))
        dev_outer = np.zeros((N + 1, nz, nz))
        extra: dict[str, np.ndarray] = {}
        if estimate:
            extra = {k: np.zeros((N + 1, nz)) for k in ("est_sum", "err_sum")}
            extra.update({k: np.zeros((N + 1, nz, nz)) for k in ("est_outer", "err_outer")})
        hit = np.zeros(R, bool)
        exit_ = np.zeros(R, bool)
        k = min(keep, R)
        xy = np.zeros((k, N + 1, 2))
        pos_idx = self._pos
        ahead = self._ahead.pop(id(eta), None)
        if ahead is not None and ahead[0] is not eta:  # another array of the same id: flown for it
            ahead = None
        flown = ahead[1] if ahead is not None else (self._fly_compiled(z, eta) if self.compiled_flight
                                                     else None)
        maps = self.substep_maps(between) if between > 1 else None
        between_counts = np.zeros((N, max(between - 1, 0)), dtype=np.int64)
        for t in range(N + 1):
            z_prev = z
            if flown is not None:  # every step already flown, rollout-major
                z, zh = flown[0][t], flown[1][t]  # the pieces' layouts: the same sums, bit for bit
            elif t > 0:
                j = t - 1
                z, zh, u = flight.step(z, zh, j, eta[ws[j]], eta[vs[j]])
            if maps is not None and t > 0:
                j = t - 1
                if isinstance(maps, list):  # linear: z(τ) = A_τ z_t + B_τ u_t
                    assert flown is None  # the compiled rollouts fly nonlinear robots only
                    subs = [A_k @ z_prev + B_k @ u for A_k, B_k in maps]
                else:  # nonlinear: on the Euler step's segment, z_t + τ (F(z_t, u_t) − z_t)
                    w = flown[2][j] if flown is not None else self.dynamics.GFw @ eta[ws[j]]
                    end = z - w
                    subs = [z_prev + tau * (end - z_prev) for tau in maps]
                for i_sub, z_sub in enumerate(subs):
                    in_union = self._union_event(z_sub, z_sub[pos_idx])[2]
                    between_counts[j, i_sub] = int(np.count_nonzero(in_union))
            pos = z[pos_idx]
            counts, outside, anyi = self._union_event(z, pos)
            exit_counts[t] = np.count_nonzero(outside)
            exit_ |= outside
            if counts is not None:
                inside_counts[t] += counts
            any_counts[t] += int(np.count_nonzero(anyi))
            hit |= anyi
            dev = wrap_differences(z - p.mean[t][:, None], self._angles)
            dev_sum[t] = dev.sum(axis=1)
            dev_outer[t] = dev @ dev.T
            if estimate:
                e = wrap_differences(zh - p.mean[t][:, None], self._angles)
                extra["est_sum"][t] = e.sum(axis=1)
                extra["est_outer"][t] = e @ e.T
                e = wrap_differences(z - zh, self._angles)
                extra["err_sum"][t] = e.sum(axis=1)
                extra["err_outer"][t] = e @ e.T
            if k:
                xy[:, t] = pos[:, :k].T
        return {"inside_counts": inside_counts, "any_counts": any_counts, "exit_counts": exit_counts,
                "hit_count": int(np.count_nonzero(hit)), "exit_count": int(np.count_nonzero(exit_)),
                "dev_sum": dev_sum, "dev_outer": dev_outer, "xy": xy, "hit_keep": hit[:k].copy(),
                **extra, **({"between_counts": between_counts} if between > 1 else {})}


def _check_plan_finite(plan: Plan, geo: StateModel) -> None:
    arrays = {
        "model.A": geo.A, "model.B": geo.B, "model.G": geo.G, "model.C": geo.C, "model.H": geo.H,
        "model.W": geo.W, "model.V": geo.V, "model.root_mean": plan.root_mean,
        "model.root_cov": plan.root_cov, "policy.K": plan.K, "policy.k": plan.k, "policy.L": plan.L,
        "path.mean": plan.mean, "path.cov": plan.cov, "path.risk_per_obstacle": plan.risk_per_obstacle,
        "obstacles.normals": geo.face_normals, "obstacles.offsets": geo.face_offsets,
        "workspace.normals": plan.workspace_normals, "workspace.offsets": plan.workspace_offsets,
    }
    if plan.risk_bound == "union":
        arrays["path.risk"] = plan.risk  # the planned union value the report compares with
    for key, a in arrays.items():
        if not np.all(np.isfinite(np.asarray(a, dtype=float))):
            raise ResultFileError(f"plan: {key} contains NaN or infinite values; nothing to validate")
