"""Sampling of target positions: the goal region with probability ``goal_bias``, else the free
workspace (rejection sampling from the bounding box)."""

from __future__ import annotations

import numpy as np

from ofdr.problem.model import StateModel
from ofdr.problem.scenario import Scenario

#: Rejection-sampling tries before falling back to a fixed point (the goal's centre or the start).
MAX_TRIES = 1000


class GoalBiasedSampler:
    """Draws target positions with an explicit ``numpy.random.Generator``.

    Parameters
    ----------
    scenario : Scenario
    model : StateModel
    goal_bias : float
        Probability in [0, 1) of sampling the goal region.
    rng : numpy.random.Generator
    """

    def __init__(self, scenario: Scenario, model: StateModel, goal_bias: float,
                 rng: np.random.Generator) -> None:
        self.scenario, self.goal_bias, self.rng = scenario, goal_bias, rng
        boxes = []
        for region in (scenario.goal, scenario.workspace):
            xmin, xmax, ymin, ymax = region.bounds
            boxes.append((np.array([xmin, ymin]), np.array([xmax - xmin, ymax - ymin]),
                          region.normals, region.offsets))
        self._goal_box, self._ws_box = boxes
        # Known obstacles and static estimated ones (at their prior mean) are rejected; moving
        # ones are not: a sample inside one's prior position may be a good place to be later.
        keep = [i for i, ob in enumerate(scenario.obstacles) if ob.motion == "static"]
        shift = np.zeros((model.n_obstacles, 2))
        for i, zi in enumerate(model.obstacle_z_index):
            if zi is not None:
                shift[i] = model.prior_mean[list(zi)]
        self._reject_normals = model.face_normals[keep]
        self._reject_offsets = (model.face_offsets + np.einsum("ifk,ik->if", model.face_normals, shift))[keep]

    def __call__(self) -> np.ndarray:
        """One target position, shape (2,)."""
        sc = self.scenario
        goal = self.rng.random() < self.goal_bias
        lo, span, normals, offsets = self._goal_box if goal else self._ws_box
        for _ in range(MAX_TRIES):
            p = lo + span * self.rng.random(2)
            if np.all(normals @ p <= offsets) and not self.in_obstacle(p):
                return p
        return sc.goal.vertices.mean(axis=0) if goal else sc.start_position

    def in_obstacle(self, p: np.ndarray) -> bool:
        """Whether ``p`` lies in a static obstacle (at its prior mean)."""
        if self._reject_offsets.shape[0] == 0:
            return False
        s = self._reject_normals @ p - self._reject_offsets
        return bool(np.any(np.all(s < 0.0, axis=1)))
