"""Writing results to disk: atomic writes of result.json, tree.npz and figures."""

from __future__ import annotations

import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from ofdr.results.result import PlanResult


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file and a rename, so readers never see a
    partial file and an interrupted write leaves the previous version intact."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600 files; use the usual mode
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path: Path, doc: dict[str, Any]) -> None:
    atomic_write_bytes(path, (json.dumps(doc, indent=1, allow_nan=True) + "\n").encode())


def tree_arrays(result: PlanResult) -> dict[str, np.ndarray]:
    """Every node's per-step beliefs, for ``tree.npz``.

    Returns
    -------
    dict
        ``parent (N,)``, ``depth (N,)``, ``target (N, 2)``, ``cost (N,)``, ``edge_cost (N,)``,
        ``in_goal (N,)``, ``means (N, T+1, nz)`` (index 0 = parent's terminal mean),
        ``covs (N, T+1, nz, nz)`` true-state covariances, ``risk (N, T+1, n_obs)``, ``seed``.
    """
    t = result.tree
    return {
        "parent": t.parent, "depth": t.depth, "target": t.target, "cost": t.cost,
        "edge_cost": t.edge_cost, "in_goal": t.in_goal, "means": t.means, "covs": t.step_covs(),
        "risk": t.risk, "seed": np.array(result.options.seed),
        "best_node": np.array(-1 if result.path is None else result.path.nodes[-1]),
    }


def write_result(result: PlanResult, out_dir: Path, figure: bool = True) -> list[Path]:
    """Write ``result.json``, ``tree.npz`` and (optionally) ``plan.png`` into ``out_dir``."""
    out_dir = Path(out_dir)
    paths = []
    p = out_dir / "result.json"
    write_json(p, result.to_dict())
    paths.append(p)
    buf = io.BytesIO()
    np.savez_compressed(buf, **tree_arrays(result))
    p = out_dir / "tree.npz"
    atomic_write_bytes(p, buf.getvalue())
    paths.append(p)
    if figure:
        from ofdr.plotting import save_plan_figure

        p = out_dir / "plan.png"
        save_plan_figure(result, p)
        paths.append(p)
    return paths
