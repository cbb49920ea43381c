"""Iterations per second for nonlinear robots (unicycle, car, flytrap), EKF and UKF beliefs, in the
compiled loop and in the Python loop, measured side by side.

Run:  pip install -e '.[test]' && python benchmarks/bench_nonlinear.py [--repeats 5] [--iterations 1200]
      python benchmarks/bench_nonlinear.py --no-python --cpu --scenarios unicycle,car,paper

For each scenario and estimator and seed ``0..repeats-1`` (interleaved, so that machine load hits
all alike) one plan of ``--iterations`` iterations with the scenario's own planner defaults
(``dr``, the union bound) in each loop; planning time only (``Planner.elapsed``; with ``--cpu`` this
thread's CPU time over ``Planner.run``), after a warm-up
plan that loads (or compiles) the compiled code. Printed per row: median iterations/s of the
compiled loop and of the Python loop, their ratio (median of the per-seed ratios, each measured
in the same run), nodes, edges whose nominal was computed and edges whose beliefs were computed
and checked per iteration in the compiled loop, whether both loops grew the same tree (parent
array), and how many seeds found a path.

Also the linear paper scenario in the same run (the linear compiled loop for comparison).

``--kernels`` first prints the edge kernels alone (the nonlinear rows): microseconds per edge of
the iLQR nominal (a compiled loop over 400 random edges from near the root) and of the nominal
with its beliefs (the propagator's batch kernel, ``propagate_edges``: the EKF edge with its scratch
allocated per edge, where the compiled loop reuses the kernel's), medians of 7 runs.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import platform
import statistics
import time

import numpy as np

import ofdr
from ofdr.api import resolve_options
from ofdr.belief.nonlinear.edges import EdgeKernel, nominal_edge
from ofdr.planning.planner import Planner, default_propagator
from ofdr.risk._jit import numba

CONFIGS = [
    ("unicycle", "ekf"), ("unicycle", "ukf"), ("car", "ekf"), ("car", "ukf"), ("flytrap", "ekf"),
    ("paper", "ekf"),
]


#: The clock of the rates: wall time (``Planner.elapsed``) or, with ``--cpu``, this thread's CPU time
#: (``time.thread_time``: the loop runs in the calling thread; time spent waiting for a core that
#: another job holds is not counted, so runs on a shared, loaded box compare).
CLOCK = {"cpu": False}


def _now() -> float:
    return time.thread_time() if CLOCK["cpu"] else time.perf_counter()


def one(name: str, estimator: str, iterations: int, seed: int, loop: str) -> dict[str, object]:
    scn = ofdr.scenarios.get(name)
    opts = resolve_options(scn, iterations=iterations, seed=seed, estimator=estimator)
    pl = Planner(scn, opts, loop=loop)
    assert pl.loop == loop, (name, loop)
    t0 = time.thread_time()
    pl.run()
    spent = time.thread_time() - t0 if CLOCK["cpu"] else pl.elapsed
    n = pl.tree.n
    st = pl.stats
    return {"rate": iterations / max(spent, 1e-12), "nodes": n,
            "parents": hashlib.sha256(np.asarray(pl.tree.parent[:n], np.int64).tobytes()).hexdigest(),
            "found": pl.best_node() is not None, "edges": st.edges_propagated / max(st.iterations, 1),
            "checked": st.edges_checked / max(st.iterations, 1)}


# Not cached: numba's cache of a function outside the package does not see edits of the kernels it
# inlines (ofdr's own cache does, see ofdr.risk._jit), and would time an old steering.
@numba.njit(cache=False)
def _nominals(E: EdgeKernel, starts: np.ndarray, targets: np.ndarray, means: np.ndarray, U: np.ndarray,
              K: np.ndarray) -> int:
    it = 0
    for e in range(starts.shape[0]):
        it += nominal_edge(E, starts[e], targets[e], means, U, K)
    return it


def kernels(n_edges: int = 400, repeats: int = 7) -> None:
    """Print µs per edge of the nominal alone and of the nominal with its beliefs."""
    print(f"{'scenario':10} {'filter':6} {'nominal µs':>10} {'+ beliefs µs':>12} {'iLQR it':>7}")
    for name, est in CONFIGS:
        if name == "paper":
            continue
        scn = ofdr.scenarios.get(name)
        prop = default_propagator(scn, resolve_options(scn, iterations=10, seed=0, estimator=est))
        E = prop.edge_kernel()  # type: ignore[attr-defined]  # a nonlinear propagator's
        rng = np.random.default_rng(1)
        root = prop.root_mean
        starts = np.ascontiguousarray(root + rng.normal(0, 0.3, (n_edges, root.shape[0])))
        targets = np.ascontiguousarray(starts[:, :2] + rng.normal(0, 0.6, (n_edges, 2)))
        keys = np.full(n_edges, prop.root_key)
        T, nz, m = E.T, root.shape[0], E.ulo.shape[0]
        means, U, K = np.empty((T + 1, nz)), np.empty((T, m)), np.empty((T, m, nz))
        its = _nominals(E, starts, targets, means, U, K)
        nom, full = [], []
        for _ in range(repeats):
            t0 = _now()
            _nominals(E, starts, targets, means, U, K)
            t1 = _now()
            prop.nominal_inputs(starts, keys, targets)
            t2 = _now()
            nom.append(t1 - t0)
            full.append(t2 - t1)
        print(f"{name:10} {est:6} {statistics.median(nom) / n_edges * 1e6:10.1f} "
              f"{statistics.median(full) / n_edges * 1e6:12.1f} {its / n_edges:7.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--iterations", type=int, default=1200)
    ap.add_argument("--no-python", action="store_true", help="skip the Python loop (it is slow)")
    ap.add_argument("--kernels", action="store_true", help="first time the edge kernels alone")
    ap.add_argument("--cpu", action="store_true",
                    help="rates by this thread's CPU time, not wall time (for a shared, loaded box)")
    ap.add_argument("--scenarios", default=None,
                    help="comma-separated names to run (default: all of unicycle, car, flytrap, paper)")
    args = ap.parse_args()
    CLOCK["cpu"] = args.cpu
    if args.scenarios:
        keep = set(args.scenarios.split(","))
        unknown = keep - {c[0] for c in CONFIGS}
        if unknown:
            ap.error(f"--scenarios: unknown {', '.join(sorted(unknown))} "
                     f"(choose from {', '.join(sorted({c[0] for c in CONFIGS}))})")
        CONFIGS[:] = [c for c in CONFIGS if c[0] in keep]
    os.environ.setdefault("OFDR_COMPILE", "foreground")
    print(f"# {platform.processor() or platform.machine()}, python {platform.python_version()}, "
          f"{args.iterations} iterations, {args.repeats} seeds, load average {os.getloadavg()[0]:.1f}, "
          f"{'CPU' if args.cpu else 'wall'} time")
    if args.kernels:
        kernels()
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
