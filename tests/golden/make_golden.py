"""Write ``plans.json``: the golden record of trees and paths that a refactor must reproduce.

Run from the repository root with ``python tests/golden/make_golden.py``. It was run once on the
code before the restructure (issue 8); ``tests/test_golden.py`` re-plans every case and compares.
Each case keeps the node count, a hash of the parent array, the sum of the tree's costs and of its
terminal means, and the best path's nodes, cost and node-end means.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np

import ofdr

ITERATIONS = 600
SEEDS = (0, 1, 2)
SCENARIOS = ("paper", "paper-uncertain", "crossing")
MODES = (
    {"mode": "det"},
    {"mode": "cc"},
    {"mode": "dr", "risk_allocation": "per-obstacle"},
    {"mode": "dr", "risk_allocation": "per-obstacle", "risk_bound": "polytope"},
)


def cases() -> list[dict]:
    return [
        {"scenario": sc, "seed": seed, "iterations": ITERATIONS, **mode}
        for sc in SCENARIOS for mode in MODES for seed in SEEDS
    ]


def tree_fingerprint(res) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """Node count, parents, costs-to-come and terminal means of a result's tree."""
    tree = getattr(res, "tree", None)
    if tree is None:  # the layout before the restructure: the live planner's tree
        t = res.planner.tree
        n = t.n
        return n, t.parent[:n], t.cost[:n], t.means[:n, -1]
    return tree.n_nodes, tree.parent, tree.cost, tree.terminal_mean


def scenario_as_recorded(name: str):
    """The scenario a case was recorded with. A built-in scenario whose definition changed after
    its cases were recorded is pinned here as it was, so the golden cases keep testing the
    planner's arithmetic, not the scenario's choices."""
    if name == "flytrap":  # issue 20 gave the built-in a heading weight (Q = diag(10, 10, 1))
        sc = ofdr.scenarios.get("flytrap")
        Q = np.diag([10.0, 10.0, 0.0])
        return dataclasses.replace(sc, controller=ofdr.LQRWeights(15, Q, np.diag([1.0, 0.1]), 4.0 * Q))
    return name


def record(case: dict) -> dict:
    """The fingerprint of one plan: what must not change."""
    opts = {k: v for k, v in case.items() if k != "scenario"}
    res = ofdr.plan(scenario_as_recorded(case["scenario"]), **opts)
    n, parent, cost, terminal = tree_fingerprint(res)
    out = {
        "case": case,
        "n_nodes": int(n),
        "parent_sha256": hashlib.sha256(np.asarray(parent, dtype=np.int64).tobytes()).hexdigest(),
        "cost_sum": float(np.sum(cost)),
        "terminal_mean_sum": float(np.sum(terminal)),
        "goal_reached": bool(res.goal_reached),
        "path": None,
    }
    if res.path is not None:
        p = res.path
        T = len(p.mean) - 1
        depth = len(p.nodes) - 1
        ends = p.mean[:: T // depth] if depth else p.mean[:1]
        out["path"] = {"nodes": [int(i) for i in p.nodes], "cost": float(p.cost),
                       "node_means": ends.tolist(), "mean_sum": float(p.mean.sum())}
    return out


if __name__ == "__main__":
    recs = [record(c) for c in cases()]
    path = Path(__file__).with_name("plans.json")
    path.write_text(json.dumps(recs, indent=1) + "\n")
    print(f"wrote {len(recs)} cases to {path}")
