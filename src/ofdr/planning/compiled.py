"""The whole OFDR-RRT* iteration compiled (numba): sample, nearest, near, steer, check, cost,
choose parent, insert, rewire and subtree re-propagation over the tree's arrays.

The Python loop in :mod:`ofdr.planning.planner` is the reference (and the path without numba);
this one grows **the same tree** from the same seed (``tests/test_compiled_loop.py`` checks every
mode, bound, allocation and scenario, linear and nonlinear robots). It runs any belief propagator
that offers a compiled form (``edge_kernel()``, :mod:`ofdr.belief.edge_kernels`): the linear
model (covariances per depth, keys ``k0 + t``) and the nonlinear robots (iLQR nominal, EKF/UKF
covariances per edge), with the ``length`` edge cost and the ``face`` or ``union`` bound;
anything else runs the Python loop. The propagator's kind is the type of its edge kernel, so
numba compiles one loop per kind, with no branch on a kind code inside.

What differs is *how much* is computed, not what is decided:

* the nearest candidate's edge is computed and checked first (the algorithm drops the sample if
  it is infeasible); then only candidates whose cost-to-come does not exceed the nearest's cost
  through it (the others come after the nearest, a feasible edge, in cost order); candidates are
  checked lazily, in order of cost until the first feasible one;
* a rewire candidate's edge is computed only if its cost-to-come exceeds the new node's (an edge
  has a length >= 0), and checked only if the cost would drop;
* per-edge covariances (EKF/UKF) are computed only for the edges that are checked; an edge is
  checked against its own belief rows, and a node owns ``T`` rows of the store, which a rewire
  writes again in place (so nothing needs compacting);
* neighbours come from a grid (:mod:`ofdr.planning.grid`), not a KD-tree.

The union bound's exact decisions (earlier SDPs' certificates, then an SDP) stay in Python: the
compiled code calls :meth:`ofdr.risk.checker.RiskChecker.exact_decisions` through numba's object
mode, with the covariances, for the few beliefs that its screen leaves open.

The kernels live by concept in :mod:`ofdr.planning.loop` (state, edges, checks, rewire, step); this
module is their driver and their first-use compilation. The Python driver (:class:`CompiledLoop`)
runs the compiled iterations in chunks and, between
them, grows what a chunk may need (tree rows, covariance rows, grid cells), checks the time
budget and reports progress; a chunk stops *before* an iteration that could run out of room,
so growing never changes the result. Ctrl-C is seen between chunks (a chunk lasts a few tens of
milliseconds); during an SDP it stops the run after the current iteration, whose undecided
beliefs are then counted as infeasible (the tree stays valid: every edge in it was decided).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from ofdr.belief.edge_kernels import per_edge
from ofdr.errors import OptionError
from ofdr.planning.grid import (
    GridIndex,
    position_scale,
)
from ofdr.planning.loop.checks import _DECIDERS
from ofdr.planning.loop.state import (
    C_CERT,
    C_CHECK,
    C_HIST,
    C_PROP,
    M_BEST,
    M_MAXDEPTH,
    M_N,
    M_ROWS,
    STOPPED,
    LoopProblem,
    LoopState,
)
from ofdr.planning.loop.step import run_iterations
from ofdr.planning.sampling import MAX_TRIES
from ofdr.risk._jit import HAVE_NUMBA as HAVE_NUMBA  # re-exported (ofdr.sweep.run reads it here)
from ofdr.risk._jit import kernel_sources_fingerprint, numba
from ofdr.risk.kernels import (
    UnionProblem,
)

if TYPE_CHECKING:
    from ofdr.planning.planner import Planner


#: Wall time a chunk aims at (s): short enough for Ctrl-C, a time budget and a progress bar.
CHUNK_SECONDS = 0.03
#: Below this many iterations a process that has not loaded the compiled code yet runs the
#: Python loop (loading costs about as much as this many Python iterations).
MIN_ITERATIONS = 300


# --------------------------------------------------------------------------- the driver
def _normalised(t: Any) -> Any:
    """A copy of a NamedTuple with every array C-contiguous and writable, every number a plain
    ``int``/``float``/``bool``: one compiled signature for every scenario (a new array layout or a
    read-only flag would mean a new, long compilation)."""
    out = []
    for v in t:
        if isinstance(v, tuple) and hasattr(v, "_fields"):
            out.append(_normalised(v))
        elif isinstance(v, np.ndarray):
            out.append(np.array(v, order="C", copy=True))
        elif isinstance(v, bool | np.bool_):
            out.append(bool(v))
        elif isinstance(v, int | np.integer):
            out.append(int(v))
        else:
            out.append(float(v))
    return type(t)(*out)


def supports(planner: Planner) -> str | None:
    """Why the compiled loop cannot run this planner (None: it can)."""
    if not HAVE_NUMBA:
        return "numba is not installed"
    if numba.config.DISABLE_JIT:
        return "numba's JIT is disabled (NUMBA_DISABLE_JIT)"
    if planner.options.kernel == "numpy":
        return "kernel = 'numpy'"
    if not callable(getattr(planner.propagator, "edge_kernel", None)):
        return "the belief propagator has no compiled form (edge_kernel)"
    if planner.options.edge_cost != "length":
        return "edge_cost is not 'length'"
    if planner.model.n_obstacles == 0:
        return "there are no obstacles"
    if planner.checker.bound not in ("face", "union"):
        return f"risk_bound {planner.checker.bound!r}"
    if planner.checker.bound == "face" and planner.checker.kernel != "numba":
        return "the face check runs in numpy"
    return None


class CompiledLoop:
    """Runs a :class:`~ofdr.planning.planner.Planner`'s iterations compiled (see the module doc)."""

    _next_handle = 1

    def __init__(self, planner: Planner) -> None:
        self.planner = pl = planner
        o, sc, m = pl.options, pl.scenario, pl.model
        prop = pl.propagator
        self._prop = prop
        edges = prop.edge_kernel()  # type: ignore[attr-defined]  # supports() said so
        self._per_edge = bool(per_edge(edges))
        self._kind = type(edges).__name__
        self._n_keys = 0
        smp = pl.sample
        chk = pl.checker
        (glo, gspan, gn, go), (wlo, wspan, wn, wo) = smp._goal_box, smp._ws_box
        if pl._metric is not None:
            metric, lqr = np.ascontiguousarray(pl._metric), True
            scale = position_scale(prop.metric, m.position_index)
        else:
            metric, lqr, scale = np.zeros((1, 2)), False, 1.0
        self.handle = CompiledLoop._next_handle
        CompiledLoop._next_handle += 1
        union = chk.bound == "union"
        if union:
            up = chk._union_problem
        else:  # a placeholder of the right types (never used)
            up = UnionProblem(
                rel=np.zeros((1, 2, m.nz)), vertices=np.zeros((1, 3, 2)), frame=np.zeros(1, np.int64),
                ws_normals=chk._ws_normals, ws_offsets=chk._ws_offsets, pos0=0, pos1=1, alpha=chk.alpha,
                n_between=0, ws_tol=0.0, jitter=0.0)
        ro = smp._reject_offsets
        nf = m.face_normals.shape[1]
        self.problem = _normalised(LoopProblem(
            edges=edges, T=pl.T, nz=m.nz, n_in=m.B.shape[1], n_meas=m.C.shape[0],
            pos0=pl.pos[0], pos1=pl.pos[1], metric=metric, lqr_metric=lqr, goal_bias=float(o.goal_bias),
            goal_lo=glo, goal_span=gspan, goal_normals=gn, goal_offsets=go,
            ws_lo=wlo, ws_span=wspan, ws_normals=wn, ws_offsets=wo,
            reject_normals=np.asarray(smp._reject_normals, dtype=float).reshape(ro.shape[0], nf, 2),
            reject_offsets=np.asarray(ro, dtype=float).reshape(ro.shape[0], nf),
            goal_centre=sc.goal.vertices.mean(axis=0), start_pos=np.asarray(sc.start_position, float),
            max_tries=MAX_TRIES, knearest=o.near == "knearest", gamma=float(o.gamma),
            mu_max=math.inf if o.mu_max is None else float(o.mu_max),
            max_step=math.inf if o.max_step is None else float(o.max_step), rewire=bool(o.rewire),
            union=union, n_obs=m.n_obstacles, check=chk._kernel_problem, union_problem=up,
            handle=self.handle,
        ))
        self.grid = GridIndex(metric.shape[1] if lqr else 2, sc.workspace.bounds, scale)
        tree = pl.tree
        for i in range(tree.n):  # the root (and any nodes grown before)
            z = tree.means[i, -1]
            self.grid.add(i, pl._coords(z[None])[0], z[pl.pos])
        self.counters = np.zeros(12, dtype=np.int64)
        self.hist_it = np.zeros(64, dtype=np.int64)
        self.hist_cost = np.zeros(64)
        self.meta = np.zeros(4, dtype=np.int64)
        self.best_cost = np.zeros(1)
        self._anc = np.full(tree.capacity, -1, dtype=np.int64)
        self.stop_requested = False
        self._marked = False

    def _decide(self, means: np.ndarray, covs: np.ndarray, step_risk: np.ndarray, step_method: np.ndarray,
                between_risk: np.ndarray, between_method: np.ndarray) -> int:
        if self.stop_requested:
            return -2
        try:
            return self.planner.checker.exact_decisions(means, None, step_risk, step_method, between_risk,
                                                        between_method, covs=covs)
        except KeyboardInterrupt:
            self.stop_requested = True
            return -2

    def _room(self, chunk: int) -> None:
        """Grow what the next iterations may need (deterministic values: never changes a result)."""
        pl = self.planner
        tree = pl.tree
        n = tree.n
        tree.reserve(n + 2)
        if self._anc.shape[0] < tree.capacity:
            self._anc = np.concatenate([self._anc, np.full(tree.capacity - self._anc.shape[0], -1, np.int64)])
        self._n_keys = self._prop.reserve_rows(chunk + 1, tree.max_depth)  # type: ignore[attr-defined]
        if not self._per_edge:  # the checker's statistics of every depth's rows, read by key
            pl.checker.faces.sync()
        self.grid.prepare(n + 1)
        if self.hist_it.shape[0] < len(pl.stats.best_cost_history) + chunk + 1:
            size = 2 * (len(pl.stats.best_cost_history) + chunk + 1)
            self.hist_it = np.zeros(size, dtype=np.int64)
            self.hist_cost = np.zeros(size)

    def _state(self) -> LoopState:
        pl = self.planner
        t, chk = pl.tree, pl.checker
        st = pl.stats
        c = self.counters
        c[:] = (st.iterations, st.nearest_infeasible, st.nodes_added, st.rewires_tried,
                st.rewires_accepted, st.rewires_rejected_infeasible, st.rewires_rejected_cost, 0, 0,
                st.edges_propagated, st.edges_checked, 0)
        h = st.best_cost_history
        c[C_HIST] = len(h)
        if h:
            self.hist_it[: len(h)] = [i for i, _ in h]
            self.hist_cost[: len(h)] = [v for _, v in h]
        best = pl.best_node()
        store = pl.propagator.store
        self.meta[:] = (t.n, t.max_depth, -1 if best is None else best, store.size)
        self.best_cost[0] = 0.0 if best is None else float(t.cost[best])
        per = self._per_edge  # per-edge beliefs carry their own statistics (EdgeBatch)
        relcov = chk._relcov() if chk.bound == "union" and not per else np.zeros((1, 1, 2, 2))
        nz = pl.model.nz
        pool = getattr(chk, "certificates", None)
        cert_M = pool.M if pool is not None else np.zeros((1, nz + 1, nz + 1))
        cert_state = pool.state if pool is not None else np.zeros(2, dtype=np.int64)
        faces = chk.faces
        if per:
            n_keys = self._n_keys
            face_sd = inv_face_sd = np.zeros((1, faces.sd.shape[1]))
        else:
            n_keys = faces._n if chk.bound != "union" else min(faces._n, relcov.shape[0])
            face_sd, inv_face_sd = faces.sd, faces.inv_sd
        return LoopState(
            target=t.target, parent=t.parent, depth=t.depth, means=t.means, keys=t.keys,
            step_risk=t.step_risk, step_method=t.step_method, edge_cost=t.edge_cost, cost=t.cost,
            in_goal=t.in_goal, first_child=t.first_child, next_sibling=t.next_sibling,
            last_child=t.last_child, meta=self.meta, best_cost=self.best_cost, counters=c,
            hist_it=self.hist_it, hist_cost=self.hist_cost, face_sd=face_sd,
            inv_face_sd=inv_face_sd, relcov=relcov, Pi=store.Pi, Sf=store.S, Lg=store.L, cert_M=cert_M,
            cert_state=cert_state, n_keys=int(n_keys),
            grid=self.grid.arrays, grid_limit=int(4 * self.grid.n_built),
        )

    def _sync_back(self) -> None:
        pl = self.planner
        t, st, c = pl.tree, pl.stats, self.counters
        t.n = int(self.meta[M_N])
        t.max_depth = int(self.meta[M_MAXDEPTH])
        (st.iterations, st.nearest_infeasible, st.nodes_added, st.rewires_tried, st.rewires_accepted,
         st.rewires_rejected_infeasible, st.rewires_rejected_cost) = (int(v) for v in c[:7])
        st.edges_propagated, st.edges_checked = int(c[C_PROP]), int(c[C_CHECK])
        pl.checker.certified += int(c[C_CERT])
        c[C_CERT] = 0  # counted once (a chunk may sync more than once)
        h = int(c[C_HIST])
        st.best_cost_history = [(int(i), float(v)) for i, v in zip(self.hist_it[:h], self.hist_cost[:h],
                                                                    strict=True)]
        b = int(self.meta[M_BEST])
        pl._best = None if b < 0 else (b, float(t.cost[b]))
        if self._per_edge:
            # The loop wrote rows in place (a rewired node's own rows): what the checker derived
            # from the store is stale.
            pl.propagator.store.set_size(int(self.meta[M_ROWS]))
            pl.checker.forget(0)

    def run_chunk(self, n_iter: int) -> tuple[int, bool]:
        """Run ``n_iter`` iterations (fewer only after a stop request); returns ``(done, stopped)``."""
        pl = self.planner
        _DECIDERS[self.handle] = self._decide
        start = pl.stats.iterations
        try:
            while pl.stats.iterations - start < n_iter:
                self._room(n_iter - (pl.stats.iterations - start))
                state = self._state()
                try:
                    _, why = run_iterations(pl.rng, self.problem, state, pl.stats.iterations,
                                            n_iter - (pl.stats.iterations - start), self._anc)
                finally:
                    # Also when Ctrl-C arrives as the call returns: the arrays are consistent.
                    self._sync_back()
                if not self._marked:  # the code is compiled and cached now
                    _write_marker(self._kind)
                    self._marked = True
                if why == STOPPED or self.stop_requested:
                    return pl.stats.iterations - start, True
        finally:
            _DECIDERS.pop(self.handle, None)
        return pl.stats.iterations - start, False

    def run(self, limit: int, time_budget: float | None, t0: float,
            progress: Callable[[int, Any], bool | None] | None) -> str:
        """Iterate until ``limit`` iterations, the time budget or a stop; returns the stop reason."""
        pl = self.planner
        done, chunk = 0, 16
        while done < limit:
            t = time.perf_counter()
            n = min(chunk, limit - done)
            k, stopped = self.run_chunk(n)
            done += k
            if stopped:
                return "stop-request"
            dt = time.perf_counter() - t
            # Aim at CHUNK_SECONDS per chunk (and never more than doubling).
            rate = k / max(dt, 1e-6)
            chunk = int(min(max(1, rate * CHUNK_SECONDS), 2 * chunk + 1))
            if done >= limit:
                return "iterations"
            if time_budget is not None and time.perf_counter() - t0 >= time_budget:
                return "time_budget"
            if progress is not None and progress(pl.stats.iterations, pl):
                return "stop-request"
        return "iterations"


# --------------------------------------------------------------------------- first use
# Compiling the loop takes ~40 s (numba caches the result on disk, so once per installation and
# source version). On first use the planner therefore runs the Python loop — the same tree — and
# starts the compilation in a background process, which leaves a marker when the cache is written.
# ``OFDR_COMPILE=foreground`` compiles in the planning process instead (CI, benchmarks);
# ``python -m ofdr.planning.compiled`` compiles now.

#: Source files whose compiled code the loop uses besides every file with an ``@njit`` kernel
#: (a change of any of them means a new compile; numba's own cache does not track callees that
#: are inlined from other files).
_SOURCES = ("planning/compiled.py", "planning/loop/state.py", "planning/loop/edges.py",
            "planning/loop/checks.py", "planning/loop/rewire.py", "planning/loop/step.py",
            "belief/edge_kernels.py", "risk/_jit.py")
#: The kinds of propagator the loop is compiled for (one compiled loop each), by the name of
#: their edge kernel's type, with the scenario and options :func:`compile_now` plans to compile
#: each (the EKF and the UKF are kinds of their own, so that an EKF user compiles no UKF).
KINDS: dict[str, tuple[str, dict[str, str]]] = {
    "LinearEdges": ("paper", {}), "EdgeKernel": ("unicycle", {}),
    "UkfEdgeKernel": ("unicycle", {"estimator": "ukf"})}
_LOADED: set[str] = set()


def kind_of(propagator: Any) -> str:
    """The compiled loop's kind for a propagator (the name of its edge kernel's type)."""
    return type(propagator.edge_kernel()).__name__
#: A background compilation's lock names its process; a lock whose process is gone is stale, and so
#: is one older than this (s; a process id reused by the system) — the nonlinear loop alone takes
#: over 15 min on a loaded 2-core machine, so age alone cannot tell.
_LOCK_SECONDS = 3 * 3600.0


def _marker(kind: str = "LinearEdges") -> Any:
    """Path of the marker that says the loop's compiled code for ``kind`` is in numba's cache."""
    from pathlib import Path

    dispatcher: Any = run_iterations  # a numba dispatcher (its cache knows where it lives)
    cache = dispatcher._cache
    return Path(cache.cache_path) / f"ofdr-loop-{kind}-{kernel_sources_fingerprint(_SOURCES)}.ok"


def compile_mode() -> str:
    """``OFDR_COMPILE``: ``background`` (default), ``foreground`` or ``off`` (never start a
    compilation: the Python loop until the code is cached by other means)."""
    import os

    mode = os.environ.get("OFDR_COMPILE", "").strip().lower() or "background"
    if mode not in ("background", "foreground", "off"):
        raise OptionError(f"OFDR_COMPILE: must be background, foreground or off, got {mode!r} "
                          "(unset it for the default, background)")
    return mode


def is_compiled(kind: str = "LinearEdges") -> bool:
    """Whether the loop's compiled code for ``kind`` is cached (loading it then takes a fraction
    of a second)."""
    try:
        return bool(_marker(kind).exists())
    except Exception:  # noqa: BLE001 - no cache to ask (JIT disabled, an unusual numba): not cached
        return False


def _write_marker(kind: str = "LinearEdges") -> None:
    """Record that the compiled code for ``kind`` is in numba's cache (after a successful compilation)."""
    import os

    _LOADED.add(kind)
    try:
        marker = _marker(kind)
        if not marker.exists():
            tmp = marker.with_name(marker.name + f".{os.getpid()}.tmp")
            tmp.write_text("the compiled OFDR-RRT* loop is cached for these sources\n")
            os.replace(tmp, marker)
    except OSError:  # an unwritable cache directory: numba could not cache either
        pass


def is_loaded(kind: str = "LinearEdges") -> bool:
    """Whether this process has the compiled loop for ``kind`` in memory already."""
    return kind in _LOADED


def compile_now(kinds: tuple[str, ...] | None = None) -> None:
    """Compile the loop for each kind (one signature serves every scenario and option of a kind)
    and write each kind's marker as it is done (an interrupted compilation keeps what finished)."""
    import ofdr  # lazy: the cycle api -> planner -> compiled (compile_now plans to compile)
    from ofdr.api import resolve_options  # lazy: as above
    from ofdr.planning.planner import Planner  # lazy: the cycle planner -> compiled -> planner

    for kind in kinds if kinds is not None else tuple(KINDS):
        if is_loaded(kind):
            continue
        name, options = KINDS[kind]
        sc = ofdr.scenarios.get(name)
        for mode in ("det", "dr"):
            Planner(sc, resolve_options(sc, mode=mode, iterations=3, **options), loop="compiled").run()
        _write_marker(kind)


def _lock_alive(lock: Any) -> bool:
    """Whether the background compilation that holds ``lock`` is still running."""
    import os
    import time as _time

    try:
        age = _time.time() - lock.stat().st_mtime
        pid = int(lock.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return False
    if age >= _LOCK_SECONDS:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # another user's process: alive
        return True
    return True


def is_compiling(kind: str = "LinearEdges") -> bool:
    """Whether a background process is compiling the loop for ``kind`` now."""
    try:
        return _lock_alive(_marker(kind).with_suffix(".lock"))
    except Exception:  # noqa: BLE001 - no cache to ask: nothing is compiling
        return False


def start_background_compile(kind: str = "LinearEdges") -> bool:
    """Start :func:`compile_now` in a detached process unless one is running or failed for these
    sources; returns whether one was started. Its output goes to ``ofdr-loop-*.log`` beside the
    marker; a failure leaves ``ofdr-loop-*.failed`` (then no new attempt for these sources)."""
    import os
    import subprocess
    import sys

    if compile_mode() == "off":
        return False
    if not os.path.basename(sys.executable).lower().startswith("python"):
        return False  # embedded interpreters (no `python -m` to start): compile on explicit request
    try:
        marker = _marker(kind)
        lock, failed = marker.with_suffix(".lock"), marker.with_suffix(".failed")
        if failed.exists():
            return False
        if lock.exists() and not _lock_alive(lock):
            lock.unlink(missing_ok=True)  # a stale lock (its process died)
        lock.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)  # one at a time, atomically
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        log = open(marker.with_suffix(".log"), "w")  # noqa: SIM115 - handed to the child
        env = dict(os.environ, OFDR_COMPILE="foreground")
        child = subprocess.Popen([sys.executable, "-m", "ofdr.planning.compiled", "--background", kind],
                                 stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env,
                                 start_new_session=True)
        log.close()
        tmp = lock.with_name(lock.name + f".{os.getpid()}.tmp")
        tmp.write_text(f"{child.pid}\n")  # the lock names the compiling process from now on
        os.replace(tmp, lock)
        return True
    except Exception:  # noqa: BLE001 - no cache, no process: stay with the Python loop (same trees)
        return False


def _main(argv: list[str]) -> int:
    """``python -m ofdr.planning.compiled``: compile now and say where the code is cached."""
    import time as _time
    import traceback

    background = "--background" in argv
    kinds = tuple(a for a in argv if a in KINDS) or tuple(KINDS)
    kind = kinds[0] if background else "all"
    t0 = _time.perf_counter()
    try:
        compile_now(kinds)
    except Exception:  # noqa: BLE001 - reported (and, in the background, remembered)
        text = traceback.format_exc()
        print(text)
        if background:
            try:
                _marker(kind).with_suffix(".failed").write_text(text)
            except OSError:
                pass
        return 1
    finally:
        if background:
            try:
                _marker(kind).with_suffix(".lock").unlink(missing_ok=True)
            except OSError:
                pass
    print(f"ofdr: the compiled planner loop is cached ({_time.perf_counter() - t0:.1f} s): "
          f"{_marker().parent}")
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(_main(sys.argv[1:]))
