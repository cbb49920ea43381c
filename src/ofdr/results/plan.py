"""The one in-process form of a plan (:class:`Plan`): model, path, policy, risks and provenance."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from ofdr.problem.geometry import ConvexPolygon
from ofdr.problem.model import StateModel
from ofdr.problem.scenario import Scenario
from ofdr.results.strict_json import json_bytes
from ofdr.risk import bounds


@dataclass(frozen=True, eq=False)
class Plan:
    """One plan: the state model, the policy that flies it, the planned moments and risks, the map
    and where the plan came from.

    The one in-process form of a plan. :func:`ofdr.results.reader.load_plan` builds it from a
    ``result.json`` (or the directory holding one) and :meth:`PlanResult.to_plan
    <ofdr.results.result.PlanResult.to_plan>` from a plan in memory, both through the same checking
    reader (:func:`ofdr.results.reader.plan_from_document`), which re-derives the planned moments
    from the model and the policy; a plan from memory equals the plan read from its written file
    field by field. ``ofdr validate``, ``ofdr run`` (and its replanning), ``ofdr sweep`` and
    :class:`ofdr.Controller` consume it.

    Attributes
    ----------
    model : StateModel
        The environment-state model (matrices, prior, obstacle faces and polygons).
    root_mean : numpy.ndarray, shape (nz,)
    root_cov : numpy.ndarray, shape (nz, nz)
        Covariance of the true state around the root estimate.
    root_gain : numpy.ndarray, shape (nz, p)
    K, k, L : numpy.ndarray
        Policy, shapes (N, m, nz), (N, m), (N, nz, p).
    u_nominal : numpy.ndarray, shape (N, m), or None
        A nonlinear robot's nominal inputs (``model.robot`` says which robot; ``mean`` is the
        nominal state): ``u_t = sat(ū_t + K_t (ẑ_t − z̄_t)) = sat(K_t ẑ_t + k_t)``.
    mean, cov, estimate_cov, filter_cov : numpy.ndarray
        Planned moments, (N + 1, nz) and (N + 1, nz, nz).
    risk : numpy.ndarray, shape (N + 1,)
    risk_per_obstacle : numpy.ndarray, shape (N + 1, n_obs)
        The plan's risk bound per step and obstacle.
    risk_method : tuple of str or None
        Union bound only: how each step's ``risk`` was decided (see
        :class:`~ofdr.results.result.PathData`); None for the other bounds.
    walls : str
        How the workspace walls were treated (``options.walls``).
    cost : float
    min_clearance : float
        m; ``inf`` when there is nothing to be near (``null`` in the file).
    workspace, goal : ConvexPolygon
    options : dict
        Every planner option of the run (``None``: no limit).
    mode, risk_allocation, risk_bound : str
    alpha : float
    seed : int
    run_id : str
        The run that wrote the file.
    dt : float
    horizon : int
        Steps per edge ``T``.
    source : str
        What the plan was read from, as named in messages.
    path : pathlib.Path or None
        The file it was read from (None for a plan from memory).
    doc : dict
        The whole ``result.json`` document (plain JSON-ready data; ``doc["scenario"]`` is the
        scenario file's content, ``doc["options"]`` the run's options).
    text_sha256 : str or None
        SHA-256 of the JSON text the plan was read from; None for a plan from memory, whose
        :attr:`sha256` is computed when first asked for.
    scenario_object : Scenario or None
        The scenario a plan from memory was made in (None for a file: :attr:`scenario` reads it
        from ``doc["scenario"]`` when first asked for).
    """

    model: StateModel
    root_mean: np.ndarray
    root_cov: np.ndarray
    root_gain: np.ndarray
    K: np.ndarray
    k: np.ndarray
    L: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    estimate_cov: np.ndarray
    filter_cov: np.ndarray
    risk: np.ndarray
    risk_per_obstacle: np.ndarray
    risk_method: tuple[str, ...] | None
    walls: str
    cost: float
    min_clearance: float
    workspace: ConvexPolygon
    goal: ConvexPolygon
    options: dict[str, Any]
    mode: str
    risk_allocation: str
    risk_bound: str
    alpha: float
    seed: int
    run_id: str
    dt: float
    horizon: int
    source: str
    path: Path | None
    doc: dict[str, Any]
    text_sha256: str | None = None
    u_nominal: np.ndarray | None = None
    scenario_object: Scenario | None = None

    @cached_property
    def sha256(self) -> str:
        """SHA-256 of the ``result.json`` bytes: those read, or for a plan from memory those writing
        it gives (:func:`ofdr.results.files.write_result`), so a report names the file the plan
        belongs to. The JSON text of a plan from memory is made here, on first use only: planning
        and validating in one process never serialise the plan."""
        if self.text_sha256 is not None:
            return self.text_sha256
        return hashlib.sha256(json_bytes(self.doc)).hexdigest()

    @cached_property
    def scenario(self) -> Scenario:
        """The scenario the plan was made in (read from ``doc["scenario"]`` for a file, with the
        checks of a scenario file)."""
        if self.scenario_object is not None:
            return self.scenario_object
        from ofdr.problem.files import scenario_from_dict  # lazy: pydantic

        return scenario_from_dict(self.doc["scenario"], source=f"{self.source}: scenario")

    @property
    def steps(self) -> int:
        return int(self.K.shape[0])

    @property
    def n_obstacles(self) -> int:
        return self.model.n_obstacles

    def allocated(self) -> np.ndarray:
        """Risk the plan allowed each obstacle at each step, shape (N + 1, n_obs).

        :func:`ofdr.risk.bounds.allocated` of the plan's bounds (the one allocation rule).
        """
        return bounds.allocated(self.risk_per_obstacle, self.risk_allocation, self.alpha)

    # Read-only views of ``model`` under the names this class had before it held the model.
    @property
    def A(self) -> np.ndarray:
        return self.model.A

    @property
    def B(self) -> np.ndarray:
        return self.model.B

    @property
    def G(self) -> np.ndarray:
        return self.model.G

    @property
    def C(self) -> np.ndarray:
        return self.model.C

    @property
    def H(self) -> np.ndarray:
        return self.model.H

    @property
    def W(self) -> np.ndarray:
        return self.model.W

    @property
    def V(self) -> np.ndarray:
        return self.model.V

    @property
    def position_index(self) -> tuple[int, int]:
        return self.model.position_index

    @property
    def rel(self) -> np.ndarray:
        """``rel[i] @ Z`` is the robot position relative to obstacle ``i``, shape (n_obs, 2, nz)."""
        return self.model.rel

    @property
    def obstacle_normals(self) -> np.ndarray:
        """Padded face normals (zero on padding faces), shape (n_obs, F, 2)."""
        return self.model.face_normals

    @property
    def obstacle_offsets(self) -> np.ndarray:
        """Padded face offsets (1 on padding faces), shape (n_obs, F)."""
        return self.model.face_offsets

    @property
    def obstacle_names(self) -> tuple[str, ...]:
        return self.model.obstacle_names

    @property
    def workspace_normals(self) -> np.ndarray:
        return self.workspace.normals

    @property
    def workspace_offsets(self) -> np.ndarray:
        return self.workspace.offsets


#: The name :class:`Plan` had while files and results were read into separate types; kept so that
#: code written against it keeps working (deprecated: use :class:`Plan`).
PlanFile = Plan
