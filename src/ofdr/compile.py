"""Build the compiled kernels ahead of use: ``ofdr compile`` and :func:`compile_parts`.

numba compiles a kernel the first time it runs and keeps it in its on-disk cache (beside the
sources, or under ``NUMBA_CACHE_DIR``); a later process loads it in a fraction of a second. So the
first use of each part of ofdr pays a compilation — minutes on a busy machine. This module builds
the kernels in **parts**, one at a time, each by running the code that uses them on a small problem
(so that exactly the signatures a real run needs are compiled):

================== ========================================= ==========================================
key                kernels                                   used by
================== ========================================= ==========================================
checks             edge checks and union screen              every plan
linear             planner loop for linear robots            ``paper`` and the other linear robots
nonlinear-ekf      iLQR steering and EKF edge beliefs        EKF plans of the nonlinear robots
                                                             (unicycle, bicycle, diffdrive), reader
nonlinear-ukf      iLQR steering and UKF edge beliefs        their UKF plans (``--estimator ukf``)
nonlinear-loop-ekf planner loop for nonlinear robots, EKF    their EKF plans of 300+ iterations
nonlinear-loop-ukf planner loop for nonlinear robots, UKF    their UKF plans of 300+ iterations
montecarlo         nonlinear flight (online EKF/UKF)         ``validate`` / ``run`` of those plans,
                                                             ``ofdr.Controller``
================== ========================================= ==========================================

The EKF and the UKF are parts of their own because numba compiles every branch of a function: the
estimator is the type of the edge kernel (:mod:`ofdr.belief.nonlinear.edges`), so an EKF plan
compiles no UKF code, and a UKF plan compiles its kernels when it first needs them. Aliases:
``nonlinear`` (both estimators' edge kernels), ``nonlinear-loop`` (both loops), ``ekf`` and
``ukf`` (what a plan of 300+ iterations with that estimator needs), ``unicycle`` (every part of
the nonlinear robots), ``paper`` (the linear robot's), ``all``.

A part that finishes is in numba's cache at once (numba writes every function as it compiles
it) and a marker says so; an interrupted ``ofdr compile`` resumes with the part it was building
(whose functions compiled before the interruption load from the cache), and a part already
cached is skipped. The cache is a directory per version of the kernel sources
(:func:`ofdr.risk._jit.numba_cache_dir`): after an edit of any kernel file everything builds
afresh. Asking for one part builds the parts it needs first and nothing else: a user of the linear
robot builds ``checks`` and ``linear`` only, an EKF user no UKF part.

The times of :data:`MEASURED` are the notices' and ``ofdr compile``'s estimates; they come from
``python benchmarks/bench_compile.py`` (an empty numba cache, the parts in order) on the
development machine.
"""

from __future__ import annotations

import os
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import ofdr
from ofdr.errors import CompileNotice, OptionError
from ofdr.problem.geometry import ConvexPolygon
from ofdr.risk._jit import HAVE_NUMBA, kernel_sources_fingerprint, numba_cache_dir
from ofdr.risk.lower import LawPool
from ofdr.text import duration_text

#: Seconds each part took to build from an empty numba cache, after the parts before it, on the
#: 2-core development machine (``python benchmarks/bench_compile.py``), under the two loads of
#: :data:`CONDITIONS` (None: not measured under that load).
MEASURED: dict[str, tuple[float | None, float | None]] = {
    # "quiet" since the union's compiled solver (2026-12-18): one `ofdr compile` of every part into
    # an empty cache in a fresh clone (the CI recipe) beside one other job, 681 s in all; the checks
    # now include the union's interior-point decision (15 s before it). "oversubscribed" from the
    # runs described below (before the solver: the checks' and the linear loop's are older).
    "checks": (55.0, None),
    "linear": (95.0, 555.0),
    # Since the EKF/UKF split (2026-12-18): "oversubscribed" from one `ofdr compile` of every part
    # into an empty cache at load 2.5-7.6 (heavier than the column's 3.5-4.5 for the loops: an
    # upper bound).
    "nonlinear-ekf": (102.0, None),
    # Since the UKF's plain loops with copies for 3 and 4 states (2026-12-18): one `ofdr compile` of
    # every part beside one other job (a CI clone compiling); not re-measured oversubscribed.
    "nonlinear-ukf": (180.0, None),
    # Since the steering's and the EKF's copies for the robots' sizes (2026-12-18): "quiet" from one
    # `ofdr compile` of every part in a fresh clone (the CI recipe), 866 s in all; the parts with
    # those copies (and the Monte Carlo's eight-lane rollouts) not re-measured oversubscribed
    # (before them: 93, 397, 462 s).
    "nonlinear-loop-ekf": (258.0, None),
    "nonlinear-loop-ukf": (348.0, None),
    "montecarlo": (78.0, None),
}
#: The loads of :data:`MEASURED`'s two figures. "quiet": at most one other job (load average
#: 1–2; numba compiles on one core, so one other job barely slows it: the nonlinear loop took
#: 677 s alone and 677 s beside a benchmark); "oversubscribed": load average 3.5–4.5, the build
#: sharing the two cores with three other jobs.
CONDITIONS = ("quiet", "oversubscribed")


def measured_text(keys: Sequence[str]) -> str:
    """How long the parts ``keys`` took together from an empty cache, under both loads."""

    def total(i: int) -> str:
        seconds = [MEASURED[k][i] for k in keys]
        return "not measured" if None in seconds else duration_text(sum(s or 0.0 for s in seconds))

    return f"measured on a 2-core machine: {total(0)} {CONDITIONS[0]}, {total(1)} {CONDITIONS[1]}"


# ----------------------------------------------------------------------------- the parts
def _near_goal(name: str) -> Any:
    """A built-in scenario with its goal next to the start, so that a few iterations find a path."""
    sc = ofdr.scenarios.get(name)
    x, y = (float(v) for v in sc.start_position)
    goal = ConvexPolygon.box(x - 0.15, x + 0.15, y + 0.05, y + 0.35, "goal")
    return sc.replace(name=f"{name}-compile", goal=goal)


def _python_plan(scenario: Any, **options: Any) -> Any:
    """A plan by the Python loop (which never starts a background compilation of the loop)."""
    # lazy: breaks the cycle planner -> compile -> planner (the warm-ups plan; the planner notifies)
    from ofdr.api import resolve_options
    from ofdr.planning.planner import Planner
    from ofdr.results.result import build_result  # lazy: start-up time (`ofdr --help` imports this module)

    planner = Planner(scenario, resolve_options(scenario, **options), loop="python")
    planner.run()
    return build_result(planner)


def _path_plan(name: str, **options: Any) -> Any:
    res = _python_plan(_near_goal(name), iterations=40, goal_bias=0.5, **options)
    if res.path is None:  # pragma: no cover - the goal is next to the start
        raise RuntimeError(f"no path in the small {name} problem that compiles the kernels")
    return res


def _build_checks() -> None:
    sc = ofdr.scenarios.get("paper")
    for mode in ("det", "dr", "cc"):
        _python_plan(sc, mode=mode, iterations=3)
    # The union's law bounds (ofdr.risk.lower): a plan first calls them after its second SDP.
    import numpy as np

    pool = LawPool(2, 1)
    pool.add(np.zeros((1, 2)), np.ones(1))
    pool.bound(np.zeros(2), np.eye(2), 0.05)


def _build_loop(kind: str) -> Callable[[], None]:
    def build() -> None:
        from ofdr.planning import compiled  # lazy: numba and scipy (start-up of `ofdr --help`)

        compiled.compile_now((kind,))

    return build


def _build_nonlinear(estimator: str) -> Callable[[], None]:
    def build() -> None:
        from ofdr.results.reader import load_plan  # lazy: start-up time (`ofdr --help` imports this module)

        load_plan(_path_plan("unicycle", estimator=estimator))  # plan, then re-derive as a reader

    return build


def _build_montecarlo() -> None:
    # lazy: start-up time (`ofdr --help` imports this module); Monte Carlo and the result reader
    from ofdr.montecarlo.noise import parse_families
    from ofdr.montecarlo.validate import validate
    from ofdr.results.reader import load_plan

    # The EKF's rollouts fly on numba's threads, the UKF's in a function of their own
    # (ofdr.montecarlo.rollouts): one flight of each builds them.
    validate(load_plan(_path_plan("unicycle", estimator="ukf")), parse_families("gaussian"), samples=16,
             quiet=True)
    plan = load_plan(_path_plan("unicycle"))
    validate(plan, parse_families("gaussian"), samples=16, quiet=True)
    # ofdr.Controller's one-robot steps (EKF and UKF, with a dropout: every branch).
    from ofdr.controller import Controller  # lazy: start-up time (`ofdr --help` imports this module)

    for estimator in ("ekf", "ukf"):
        ctrl = Controller(plan.model, plan, root_mean=plan.root_mean, root_cov=plan.root_cov,
                          root_gain=plan.root_gain, dt=plan.dt, estimator=estimator)
        y = plan.model.C @ plan.root_mean
        ctrl.step(y)
        for t in range(min(3, ctrl.steps - 1)):
            ctrl.step(None if t == 1 else y)


def _loop_cached(kind: str) -> Callable[[], bool]:
    def cached() -> bool:
        from ofdr.planning import compiled  # lazy: numba and scipy (start-up of `ofdr --help`)

        return compiled.is_compiled(kind)

    return cached


def _nonlinear_cached(estimator: str) -> Callable[[], bool]:
    def cached() -> bool:
        from ofdr.belief import nonlinear  # lazy: start-up time (`ofdr --help` imports this module)

        return nonlinear.kernels_cached(estimator)

    return cached


@dataclass(frozen=True)
class Part:
    """One part of the compiled kernels (see the module doc)."""

    key: str
    title: str
    used_by: str
    needs: tuple[str, ...]
    build: Callable[[], None]
    owner_cached: Callable[[], bool] | None = None
    """The owning module's own "cached" test (its marker), if it keeps one."""

    def cached(self) -> bool:
        """Whether the part's kernels are in numba's cache (loading them is then quick)."""
        try:
            if self.owner_cached is not None:
                return self.owner_cached()
            return _marker(self.key).exists()
        except Exception:  # noqa: BLE001 - no cache to ask (JIT disabled, no locator): not cached
            return False


#: The nonlinear models (``ofdr.problem.robots.MODELS``; a test keeps this true).
_NONLINEAR = "unicycle, bicycle (car) and diffdrive"
PARTS: tuple[Part, ...] = (
    Part("checks", "edge checks and union screen", "every plan", (), _build_checks),
    Part("linear", "planner loop, linear robots", "paper and the other linear robots", ("checks",),
         _build_loop("LinearEdges"), _loop_cached("LinearEdges")),
    Part("nonlinear-ekf", "nonlinear robots' EKF edge kernels (iLQR, EKF)",
         f"{_NONLINEAR} EKF plans, reading their result.json", ("checks",), _build_nonlinear("ekf"),
         _nonlinear_cached("ekf")),
    Part("nonlinear-ukf", "nonlinear robots' UKF edge kernels (iLQR, UKF)",
         f"{_NONLINEAR} UKF plans (--estimator ukf), reading their result.json", ("checks",),
         _build_nonlinear("ukf"), _nonlinear_cached("ukf")),
    Part("nonlinear-loop-ekf", "planner loop, nonlinear robots, EKF",
         f"{_NONLINEAR} EKF plans of 300+ iterations", ("checks", "nonlinear-ekf"),
         _build_loop("EdgeKernel"), _loop_cached("EdgeKernel")),
    Part("nonlinear-loop-ukf", "planner loop, nonlinear robots, UKF",
         f"{_NONLINEAR} UKF plans of 300+ iterations", ("checks", "nonlinear-ukf"),
         _build_loop("UkfEdgeKernel"), _loop_cached("UkfEdgeKernel")),
    Part("montecarlo", "nonlinear flight (Monte Carlo, ofdr.Controller)",
         f"validate and run of {_NONLINEAR} plans; ofdr.Controller",
         ("nonlinear-ekf", "nonlinear-ukf"), _build_montecarlo),
)
_BY_KEY = {p.key: p for p in PARTS}
#: The part that holds the compiled planner loop of each kind (:data:`ofdr.planning.compiled.KINDS`).
LOOP_PARTS = {"LinearEdges": "linear", "EdgeKernel": "nonlinear-loop-ekf",
              "UkfEdgeKernel": "nonlinear-loop-ukf"}
#: Names :func:`select` accepts besides the keys.
ALIASES: dict[str, tuple[str, ...]] = {
    "all": tuple(_BY_KEY),
    "paper": ("linear",),
    "nonlinear": ("nonlinear-ekf", "nonlinear-ukf"),
    "nonlinear-loop": ("nonlinear-loop-ekf", "nonlinear-loop-ukf"),
    "ekf": ("nonlinear-loop-ekf",),
    "ukf": ("nonlinear-loop-ukf",),
    "unicycle": ("nonlinear-loop-ekf", "nonlinear-loop-ukf", "montecarlo"),
}


def _fingerprint() -> str:
    """numba, Python and every source file with compiled kernels (path, mtime, size): an edit
    elsewhere (the CLI, the docs) leaves the kernels valid, as it leaves numba's cache valid."""
    return kernel_sources_fingerprint()


def _kernel_cache() -> Path:
    """The directory of the edge-check kernels in numba's cache (where the markers live)."""
    # lazy: start-up time (~50 ms of kernels; `ofdr --help` imports this module)
    from ofdr.risk import kernels

    dispatcher: Any = kernels.union_screen_steps
    return Path(dispatcher._cache.cache_path)


def _marker(key: str) -> Path:
    """This module's marker of a part (beside the edge-check kernels in numba's cache)."""
    return _kernel_cache() / f"ofdr-compile-{key}-{_fingerprint()}.ok"


def _write_marker(key: str) -> None:
    if _BY_KEY[key].owner_cached is not None:
        return  # the owning module wrote its own marker
    try:
        marker = _marker(key)
        marker.parent.mkdir(parents=True, exist_ok=True)
        tmp = marker.with_name(marker.name + f".{os.getpid()}.tmp")
        tmp.write_text(f"ofdr's {_BY_KEY[key].title} kernels are in numba's cache for these sources\n")
        os.replace(tmp, marker)
    except Exception:  # noqa: BLE001 - an unwritable cache: numba could not cache either
        pass


def cache_dir() -> str | None:
    """Where numba keeps the compiled kernels (None when nothing is compiled here): the directory
    of these kernel sources (:func:`ofdr.risk._jit.numba_cache_dir`), or, where numba could not use
    it, the edge checks' own cache directory."""
    if unavailable() is not None:
        return None
    try:
        where, ours = _kernel_cache(), Path(numba_cache_dir())
        return str(ours if ours in where.parents else where)
    except Exception:  # noqa: BLE001 - an unusual numba: say nothing
        return None


def unavailable() -> str | None:
    """Why nothing can be compiled here (None: numba is installed and its JIT enabled)."""
    if not HAVE_NUMBA:
        return "numba is not installed (pip install 'ofdr[fast]') or OFDR_DISABLE_NUMBA is set"
    import numba

    if getattr(numba.config, "DISABLE_JIT", False):
        return "numba's JIT is disabled (NUMBA_DISABLE_JIT)"
    return None


def select(names: Sequence[str] | None = None) -> list[Part]:
    """The parts ``names`` asks for (keys or aliases) and the parts they need, in build order;
    every part for None or an empty list."""
    if not names:
        return list(PARTS)
    want: set[str] = set()
    for name in names:
        name = name.strip()
        if name in _BY_KEY:
            want.add(name)
        elif name in ALIASES:
            want.update(ALIASES[name])
        else:
            known = ", ".join([*_BY_KEY, *ALIASES])
            what = f"unknown part {name!r}" if name else "an empty part name"
            raise OptionError(f"compile: {what}; give one or more of {known} (or none: all)")
    todo = list(want)
    while todo:
        for need in _BY_KEY[todo.pop()].needs:
            if need not in want:
                want.add(need)
                todo.append(need)
    return [p for p in PARTS if p.key in want]


@dataclass
class PartResult:
    """What :func:`compile_parts` did with one part."""

    part: Part
    status: str
    """``"running"`` (reported before the build starts), ``"compiled"`` or ``"cached"``."""
    seconds: float = 0.0


def _build_here(key: str) -> None:
    """Build one part in this process and write its marker."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CompileNotice)  # the caller says what is compiling
        _BY_KEY[key].build()
    _write_marker(key)


def _can_spawn() -> bool:
    """Whether ``sys.executable`` is a Python that runs ``-m`` (not an embedding application)."""
    return os.path.basename(sys.executable).lower().startswith("python")


def _build_in_child(part: Part, started: Callable[[], None] | None = None) -> None:
    """Build one part in a child process (``python -m ofdr.compile KEY``) and wait for it.

    Why a child: numba compiles mostly inside LLVM, and a Ctrl-C that arrives there is raised in
    the next Python code to run — often a ctypes callback of llvmlite, which swallows it (the build
    would go on). Here the parent only waits, so it sees the Ctrl-C, stops the child and re-raises
    it; what the child compiled so far is in numba's cache already. ``started()`` is called once the
    child runs (a Ctrl-C from then on stops it; before, there is no child to stop).
    """
    import subprocess

    env = dict(os.environ, OFDR_COMPILE="foreground")
    proc = None
    try:
        proc = subprocess.Popen([sys.executable, "-m", "ofdr.compile", part.key], stdin=subprocess.DEVNULL,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        if started is not None:
            started()
        out, _ = proc.communicate()
    except BaseException:  # Ctrl-C (or anything else): stop the build, keep what it wrote
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:  # pragma: no cover - a child that ignores SIGTERM
                proc.kill()
                proc.wait()
        raise
    if proc.returncode != 0:
        tail = "\n".join(out.strip().splitlines()[-15:])
        raise RuntimeError(f"building the {part.title} failed (exit status {proc.returncode}):\n{tail}")


def compile_parts(names: Sequence[str] | None = None, *,
                  progress: Callable[[int, int, PartResult], None] | None = None,
                  started: Callable[[], None] | None = None,
                  in_process: bool = False) -> list[PartResult]:
    """Build the compiled kernels of the parts ``names`` asks for (all by default; see
    :func:`select`), one part at a time, each kept in numba's cache as soon as it is built.

    Parameters
    ----------
    names : sequence of str, optional
        Part keys (:data:`PARTS`: ``checks``, ``linear``, ``nonlinear-ekf``, ``nonlinear-ukf``,
        ``nonlinear-loop-ekf``, ``nonlinear-loop-ukf``, ``montecarlo``) or aliases
        (:data:`ALIASES`); the parts they need are added.
    progress : callable, optional
        ``progress(i, n, result)`` before a part is built (``result.status == "running"``) and after
        it is done (``"compiled"`` or ``"cached"``); ``i`` counts from 1.
    started : callable, optional
        Called when a part's build has begun (its child process runs), each time.
    in_process : bool
        Build in this process. By default each part is built in a child process that this one
        waits for, so that a Ctrl-C stops the build at once (see :func:`_build_in_child`).

    Returns
    -------
    list of PartResult
        One per part, in build order. A KeyboardInterrupt during a build propagates (what was built
        is kept: calling again resumes).

    Raises
    ------
    OptionError
        For an unknown part, or when nothing can be compiled here (:func:`unavailable`).
    RuntimeError
        When a part fails to build (with the end of its output).
    """
    parts = select(names)
    why = unavailable()
    if why is not None:
        raise OptionError(f"compile: {why}; ofdr runs without compiled code (the same results, slower)")
    out = []
    for i, p in enumerate(parts, 1):
        t0 = time.perf_counter()
        if p.cached():
            res = PartResult(p, "cached")
        else:
            if progress is not None:
                progress(i, len(parts), PartResult(p, "running"))
            if in_process or not _can_spawn():
                if started is not None:
                    started()
                _build_here(p.key)
            else:
                _build_in_child(p, started)
            res = PartResult(p, "compiled", time.perf_counter() - t0)
        out.append(res)
        if progress is not None:
            progress(i, len(parts), res)
    return out


# ----------------------------------------------------------------------------- first-use notices
_NOTIFIED: set[str] = set()


def first_use_notice(key: str, background: bool = False) -> str:
    """The notice for a part compiled on first use, with its measured time.

    ``background``: the planner loop compiles in a background process while this run takes the
    Python loop (the same tree, slower)."""
    part = _BY_KEY[key]
    ahead = f"`ofdr compile {key}` builds it and what it needs, `ofdr compile` every part, with progress"
    if background:
        return (f"the compiled {part.title} is not built yet: this run takes the Python loop (the same "
                f"tree, about 5x slower) while it compiles in a background process "
                f"({measured_text([key])}); {ahead}")
    return (f"compiling the {part.title} on first use ({measured_text([key])}; cached on disk "
            f"afterwards; {ahead})")


def notify_first_use(key: str, background: bool = False, stacklevel: int = 2) -> None:
    """Warn (a :class:`~ofdr.errors.CompileNotice`, once per process and part) that ``key``
    compiles now, or in the background (see :func:`first_use_notice`)."""
    if key in _NOTIFIED:
        return
    _NOTIFIED.add(key)
    warnings.warn(first_use_notice(key, background), CompileNotice, stacklevel=stacklevel + 1)


def _main(argv: list[str]) -> int:
    """``python -m ofdr.compile KEY``: build one part here (what :func:`compile_parts` runs)."""
    import traceback

    if len(argv) != 1 or argv[0] not in _BY_KEY:
        print(f"usage: python -m ofdr.compile {{{','.join(_BY_KEY)}}} (or `ofdr compile`)")
        return 2
    try:
        _build_here(argv[0])
    except Exception:  # noqa: BLE001 - reported to the parent
        traceback.print_exc(file=sys.stdout)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
