"""Which rollouts are inside which obstacles at one step, with many obstacles (maps).

The Monte Carlo's inside test evaluates every face of every obstacle at every rollout: with a map's
hundreds or thousands of pieces that test is most of a validation's time. :class:`InsideTest` buckets
the known (fixed) obstacles by a uniform grid over their bounding boxes, so each rollout evaluates only
the few pieces whose box meets its cell, with the same arithmetic as the full test (the same face
values, summed in the same order: the same booleans). A position outside every box is outside every
known obstacle; estimated obstacles, whose position is part of the state, are tested in full.
"""

from __future__ import annotations

import numpy as np

#: Below this many known obstacles the full test is as fast (and it is the one the paper's runs use).
BUCKET_MIN_OBSTACLES = 64
#: Boxes are widened by this much (m) before bucketing, so rounding at a box's edge cannot matter.
BOX_PAD = 1e-9
#: About this many grid cells per known obstacle.
CELLS_PER_OBSTACLE = 4


class InsideTest:
    """Face-value inside test of rollout states against every obstacle.

    Parameters
    ----------
    rows : numpy.ndarray, shape (F * n_obs, nz)
        Face rows, face-major (row ``f * n_obs + i`` is face ``f`` of obstacle ``i``): the face value
        is ``rows @ z − offsets`` and a state is inside obstacle ``i`` when all its face values are
        ``<= 0`` (padded faces repeat a real one).
    offsets : numpy.ndarray, shape (F * n_obs,)
    n_obs : int
    vertices : numpy.ndarray, shape (n_obs, F, 2)
        Polygon vertices (world frame for known obstacles).
    known : numpy.ndarray of bool, shape (n_obs,)
        Obstacles at a fixed place (their faces involve only the robot's position).
    """

    def __init__(self, rows: np.ndarray, offsets: np.ndarray, n_obs: int, vertices: np.ndarray,
                 known: np.ndarray) -> None:
        self.n_obs = n_obs
        self.F = F = rows.shape[0] // n_obs if n_obs else 1
        # Only the columns of z that matter, in increasing order (the full test's summation order).
        self._cols = [j for j in range(rows.shape[1]) if np.any(rows[:, j])]
        known_idx = np.flatnonzero(known)
        self.bucketed = known_idx.size > BUCKET_MIN_OBSTACLES
        full = np.arange(n_obs) if not self.bucketed else np.flatnonzero(~known)
        self._full = full
        self._full_rows = np.concatenate([f * n_obs + full for f in range(F)]) if full.size else None
        if self._full_rows is not None:
            self._full_offsets = -offsets[self._full_rows][:, None]
            self._full_cols = [(j, rows[self._full_rows, j : j + 1]) for j in self._cols]
        if not self.bucketed:
            return
        lo = vertices[known_idx].min(axis=1) - BOX_PAD  # (k, 2)
        hi = vertices[known_idx].max(axis=1) + BOX_PAD
        self._origin = lo.min(axis=0)
        extent = np.maximum(hi.max(axis=0) - self._origin, 1e-12)
        cell = float(np.sqrt(extent[0] * extent[1] / (CELLS_PER_OBSTACLE * known_idx.size)))
        cell = max(cell, float(extent.max()) / 4096)  # at most 4096 cells a side
        self._cell = cell
        self._shape = shape = np.maximum(np.ceil(extent / cell).astype(np.int64), 1)
        c0 = np.clip(np.floor((lo - self._origin) / cell).astype(np.int64), 0, shape - 1)
        c1 = np.clip(np.floor((hi - self._origin) / cell).astype(np.int64), 0, shape - 1)
        spans = (c1 - c0 + 1).prod(axis=1)
        owner = np.repeat(np.arange(known_idx.size), spans)
        # Every (cell, obstacle) pair: the cells of each box's span, row-major in the box.
        start = np.repeat(np.cumsum(spans) - spans, spans)
        k = np.arange(owner.size) - start
        wx = (c1 - c0 + 1)[owner, 0]
        cx = c0[owner, 0] + k % wx
        cy = c0[owner, 1] + k // wx
        flat = cx * shape[1] + cy
        order = np.lexsort((known_idx[owner], flat))
        flat, obs = flat[order], known_idx[owner][order]
        n_cells = int(shape[0] * shape[1])
        counts = np.bincount(flat, minlength=n_cells)
        kmax = int(counts.max())
        # Candidates per cell, padded with a dummy obstacle (index n_obs, never inside); one more
        # cell (index n_cells) for positions outside the grid.
        cand = np.full((n_cells + 1, kmax), n_obs, dtype=np.int64)
        first = np.cumsum(counts) - counts
        cand[flat, np.arange(flat.size) - first[flat]] = obs
        self._cand = cand
        self._n_cells = n_cells
        # Face rows and offsets with the dummy appended per face: offset −1 gives face value 1 > 0.
        self._rows_d = np.zeros((F, n_obs + 1, rows.shape[1]))
        self._offsets_d = np.full((F, n_obs + 1), -1.0)
        for f in range(F):
            self._rows_d[f, :n_obs] = rows[f * n_obs : (f + 1) * n_obs]
            self._offsets_d[f, :n_obs] = offsets[f * n_obs : (f + 1) * n_obs]

    def __call__(self, z: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rollouts inside each obstacle, and inside any.

        Parameters
        ----------
        z : numpy.ndarray, shape (nz, R)
            States, one column a rollout.
        pos : numpy.ndarray, shape (2, R)
            Their positions (rows of ``z``).

        Returns
        -------
        counts : numpy.ndarray of int64, shape (n_obs,)
            Rollouts inside each obstacle.
        inside_any : numpy.ndarray of bool, shape (R,)
        """
        n_obs, F = self.n_obs, self.F
        R = z.shape[1]
        counts = np.zeros(n_obs, dtype=np.int64)
        inside_any = np.zeros(R, bool)
        if self._full_rows is not None:
            sv = self._full_offsets
            for j, col in self._full_cols:
                sv = sv + col * z[j]
            m = self._full.size
            ins = sv[:m] <= 0.0
            for f in range(1, F):
                ins &= sv[f * m : (f + 1) * m] <= 0.0
            counts[self._full] += np.count_nonzero(ins, axis=1)
            inside_any |= ins.any(axis=0)
        if self.bucketed:
            cell = np.floor((pos - self._origin[:, None]) / self._cell)
            ok = np.isfinite(cell).all(axis=0)
            ok &= (cell >= 0).all(axis=0) & (cell[0] < self._shape[0]) & (cell[1] < self._shape[1])
            c = np.where(ok, np.where(ok, cell[0], 0) * self._shape[1] + np.where(ok, cell[1], 0),
                         self._n_cells).astype(np.int64)
            cand = self._cand[c]  # (R, kmax)
            ins = np.ones(cand.shape, bool)
            for f in range(F):
                sv = -self._offsets_d[f][cand]
                for j in self._cols:
                    sv = sv + self._rows_d[f, :, j][cand] * z[j][:, None]
                ins &= sv <= 0.0
            counts += np.bincount(cand[ins], minlength=n_obs + 1)[:n_obs]
            inside_any |= ins.any(axis=1)
        return counts, inside_any
