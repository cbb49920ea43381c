"""Iterations per second for nonlinear robots (unicycle, car, flytrap), EKF and UKF beliefs, in the
compiled loop and in the Python loop, measured side by side.

Run:  pip install -e '.[test]' && python benchmarks/bench_nonlinear.py [--repeats 5] [--iterations 1200]

For each scenario and estimator and seed ``0..repeats-1`` (interleaved, so that machine load hits
all alike) one plan of ``--iterations`` iterations with the scenario's own planner defaults
(``dr``, the union bound) in each loop; planning time only (``Planner.elapsed``), after a warm-up
plan that loads (or compiles) the compiled code. Printed per row: median iterations/s of the
compiled loop and of the Python loop, their ratio (median of the per-seed ratios, each measured
in the same run), nodes, edges whose nominal was computed and edges whose beliefs were computed
and checked per iteration in the compiled loop, whether both loops grew the same tree (parent
array), and how many seeds found a path.

Also the linear paper scenario in the same run (the linear compiled loop for comparison).
"""

from __future__ import annotations

import argparse
import hashlib
import os
import platform
import statistics

import numpy as np

import ofdr
from ofdr.api import resolve_options
from ofdr.planning.planner import Planner

CONFIGS = [
    ("unicycle", "ekf"), ("unicycle", "ukf"), ("car", "ekf"), ("car", "ukf"), ("flytrap", "ekf"),
    ("paper", "ekf"),
]


def one(name: str, estimator: str, iterations: int, seed: int, loop: str) -> dict[str, object]:
    scn = ofdr.scenarios.get(name)
    opts = resolve_options(scn, iterations=iterations, seed=seed, estimator=estimator)
    pl = Planner(scn, opts, loop=loop)
    assert pl.loop == loop, (name, loop)
    pl.run()
    n = pl.tree.n
    st = pl.stats
    return {"rate": iterations / max(pl.elapsed, 1e-12), "nodes": n,
            "parents": hashlib.sha256(np.asarray(pl.tree.parent[:n], np.int64).tobytes()).hexdigest(),
            "found": pl.best_node() is not None, "edges": st.edges_propagated / max(st.iterations, 1),
            "checked": st.edges_checked / max(st.iterations, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--iterations", type=int, default=1200)
    ap.add_argument("--no-python", action="store_true", help="skip the Python loop (it is slow)")
    args = ap.parse_args()
    os.environ.setdefault("OFDR_COMPILE", "foreground")
    print(f"# {platform.processor() or platform.machine()}, python {platform.python_version()}, "
          f"{args.iterations} iterations, {args.repeats} seeds, load average {os.getloadavg()[0]:.1f}")
    loops = ("compiled",) if args.no_python else ("compiled", "python")
    for name, est in CONFIGS:  # warm-up: load (or compile) the kernels and the compiled loop
        for loop in loops:
            one(name, est, 20, 0, loop)
    rows: dict[tuple[str, str, str], list[dict[str, object]]] = {}
    for seed in range(args.repeats):
        for name, est in CONFIGS:
            for loop in loops:
                rows.setdefault((name, est, loop), []).append(one(name, est, args.iterations, seed, loop))
    print(f"{'scenario':10} {'filter':6} {'compiled it/s':>13} {'min..max':>13} {'python it/s':>11} "
          f"{'ratio':>6} {'nodes':>6} {'edges/it':>8} {'checked/it':>10} {'same tree':>9} {'found':>5}")
    for name, est in CONFIGS:
        fast = rows[(name, est, "compiled")]
        rate = [float(r["rate"]) for r in fast]  # type: ignore[arg-type]
        med = statistics.median(rate)
        slow = rows.get((name, est, "python"))
        if slow:
            py = statistics.median(float(r["rate"]) for r in slow)  # type: ignore[arg-type]
            ratio = statistics.median(float(f["rate"]) / float(s["rate"])  # type: ignore[arg-type]
                                      for f, s in zip(fast, slow, strict=True))
            same = all(f["parents"] == s["parents"] for f, s in zip(fast, slow, strict=True))
            py_s, ratio_s, same_s = f"{py:11.0f}", f"{ratio:6.1f}", "yes" if same else "NO"
        else:
            py_s, ratio_s, same_s = f"{'-':>11}", f"{'-':>6}", "-"
        nodes = int(statistics.median(int(r["nodes"]) for r in fast))  # type: ignore[call-overload]
        edges = statistics.median(float(r["edges"]) for r in fast)  # type: ignore[arg-type]
        checked = statistics.median(float(r["checked"]) for r in fast)  # type: ignore[arg-type]
        found = sum(bool(r["found"]) for r in fast)
        label = est if name != "paper" else "kf"
        print(f"{name:10} {label:6} {med:13.0f} {min(rate):6.0f}..{max(rate):<6.0f} {py_s} {ratio_s} "
              f"{nodes:6d} {edges:8.1f} {checked:10.1f} {same_s:>9} {found:3d}/{len(fast)}")


if __name__ == "__main__":
    main()
