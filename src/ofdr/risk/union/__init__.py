"""Exact distributionally robust risk of a union of polyhedral obstacles (DESIGN §9).

A step's random vector ``xi`` in ``R^n`` has mean ``mu`` and covariance ``Sigma``. Obstacles are
polyhedra ``O_i = {xi : R_i xi <= b_i}``; a wall is an obstacle with one face. This module computes

    U = sup_P P(xi in union_i O_i)   over all laws P with mean mu and covariance Sigma,

and cheap valid bounds on it:

* :func:`union_sdp` -- the exact value by a small SDP, solved with Clarabel directly.
  With ``Omega = E[[xi;1][xi;1]^T]``, ``U = min tr(M Omega)`` over symmetric ``M`` with ``M >= 0``
  and, for every obstacle ``i``, ``M - e e^T + sum_j tau_ij [[0, r_j/2], [r_j^T/2, -b_j]] >= 0``,
  ``tau_ij >= 0``: the quadratic ``q(xi) = [xi;1]^T M [xi;1]`` is ``>= 0`` everywhere and ``>= 1`` on
  every obstacle (exact by convex-QP duality because ``q`` is convex; the moment problem has no
  duality gap for a non-singular covariance).
* :func:`polytope_bound` / :func:`polygon_bounds_2d` -- the exact bound of one obstacle
  (Marshall--Olkin), ``1 / (1 + d^2)`` with ``d`` the Mahalanobis distance from the mean to it.
* :func:`cheap_union_bound` -- the summed bound, the "nearest-quadratic" bound and the slab test.
* :func:`decide_union` -- the cheapest test that decides ``U <= alpha``, the SDP only if needed.
* :func:`worst_case_law` / :func:`primal_lp_value` -- a discrete law with exactly the given moments
  that puts mass ``~U`` in the union (primal LP over discrete laws, column generation, HiGHS).
* :func:`union_screen_kernel` / :func:`fast_union_screen` -- the compiled 2-D screen of the planner's
  inner loop (numba when installed, plain Python otherwise).

Conventions shared by every function
-------------------------------------
``obstacles`` is a sequence of pairs ``(R, b)``, ``R`` of shape ``(F, n)`` and ``b`` of shape ``(F,)``
(a wall: ``F = 1``). The obstacle is the closed set ``{xi : R xi <= b}``. Rows of ``R`` with zero norm
are padding and are dropped; a zero row with ``b < 0`` makes the obstacle empty and it is ignored
(risk 0). An obstacle with no row left is the whole space (risk 1).

Reduction. The obstacles see ``xi`` only through the span of all their rows; every computation
works in an orthonormal basis ``V`` (``n x k``) of that span, whitened by the Cholesky factor ``L`` of
``V^T Sigma V``: ``z = L^{-1} (V^T xi - V^T mu)`` has mean 0 and covariance ``I_k``. ``Sigma`` may be
singular in directions no obstacle uses. If ``V^T Sigma V`` is singular (smallest eigenvalue below
``1e-12 * trace``) a jitter ``1e-12 * trace * I`` is added to it; results then hold for that
slightly inflated covariance (a change far below any tolerance used here). If the covariance is
zero on the whole span (a deterministic step) ``U`` is 0 when the mean is outside every obstacle.

If the mean lies in some obstacle (closed set) ``U = 1``, returned without solving.

Layout
------
``solution.py`` (:class:`UnionSolution`, the solver's statuses), ``reduction.py`` (validation, the
reduced whitened problem and its geometry), ``sdp.py`` (the exact SDP, fresh and prepared),
``cheap.py`` (the cheap bounds and :func:`decide_union`), ``screen.py`` (the compiled 2-D screen),
``laws.py`` (the primal LP and the worst-case law), ``certificates.py`` (the certificate pool). Every
name is importable from ``ofdr.risk.union``.
"""

from __future__ import annotations

from ofdr.risk._jit import HAVE_NUMBA
from ofdr.risk.union.certificates import CertificatePool as CertificatePool
from ofdr.risk.union.certificates import certificate_bound as certificate_bound
from ofdr.risk.union.certificates import certified_quadratic as certified_quadratic
from ofdr.risk.union.cheap import (
    CheapBound,
    UnionDecision,
    cheap_union_bound,
    decide_union,
    polygon_bounds_2d,
    polytope_bound,
    whiten_polygons_2d,
)
from ofdr.risk.union.laws import primal_lp_value, worst_case_law
from ofdr.risk.union.reduction import ObstacleLike as ObstacleLike
from ofdr.risk.union.screen import _anchor_bound as _anchor_bound
from ofdr.risk.union.screen import _obstacle_bounds as _obstacle_bounds
from ofdr.risk.union.screen import anchor_bound_kernel as anchor_bound_kernel
from ofdr.risk.union.screen import fast_union_screen, union_screen_kernel, union_screen_python
from ofdr.risk.union.screen import obstacle_bounds_kernel as obstacle_bounds_kernel
from ofdr.risk.union.sdp import EARLY_MARGIN as EARLY_MARGIN
from ofdr.risk.union.sdp import EARLY_RESIDUAL as EARLY_RESIDUAL
from ofdr.risk.union.sdp import PreparedUnionSDP as PreparedUnionSDP
from ofdr.risk.union.sdp import _settings as _settings
from ofdr.risk.union.sdp import union_sdp
from ofdr.risk.union.solution import SOLVED_STATUSES, UnionSolution, solver_status_name

__all__ = [
    "HAVE_NUMBA",
    "SOLVED_STATUSES",
    "CheapBound",
    "UnionDecision",
    "UnionSolution",
    "cheap_union_bound",
    "decide_union",
    "fast_union_screen",
    "polygon_bounds_2d",
    "polytope_bound",
    "primal_lp_value",
    "solver_status_name",
    "union_screen_kernel",
    "union_screen_python",
    "union_sdp",
    "whiten_polygons_2d",
    "worst_case_law",
]
