"""What a first plan compiles, and where numba keeps it (issue 19 item 5).

* An EKF plan compiles no UKF code: the estimator is the edge kernel's type, so the EKF's kernels
  never reach the UKF's functions (read from the functions' code, the way numba compiles them:
  every branch), the plan's notices name EKF parts only, and a cold build in an empty cache writes
  no UKF function.
* numba's cache of ofdr's kernels is a directory per version of the kernel sources: it changes
  when a fingerprinted source changes (a stand-in file here: real sources are not edited) and
  stays otherwise; old directories are pruned; other numba code is not moved.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
import types
import warnings
from pathlib import Path

import pytest

import ofdr
from ofdr import compile as compile_mod
from ofdr.belief import edge_kernels
from ofdr.belief.nonlinear import edges, propagator
from ofdr.errors import CompileNotice
from ofdr.risk import _jit
from ofdr.risk._jit import HAVE_NUMBA

needs_numba = pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed")


# ----------------------------------------------------------------------------- an EKF plan's kernels
def _code_objects(code: types.CodeType) -> list[types.CodeType]:
    out = [code]
    for c in code.co_consts:
        if isinstance(c, types.CodeType):
            out.extend(_code_objects(c))
    return out


def _reachable(*fns: object) -> set[tuple[str, str]]:
    """``(module, name)`` of every ``@njit`` function that ``fns`` call, directly or not, through
    any branch — what numba compiles with them (it types every branch of a function)."""
    seen: set[tuple[str, str]] = set()
    todo = list(fns)
    while todo:
        f = todo.pop()
        py = getattr(f, "py_func", f)
        key = (py.__module__, py.__name__)
        if key in seen:
            continue
        seen.add(key)
        for code in _code_objects(py.__code__):
            for name in code.co_names:
                g = py.__globals__.get(name)
                if hasattr(g, "py_func"):
                    todo.append(g)
                elif isinstance(g, types.ModuleType):  # module.function
                    attrs = (getattr(g, n, None) for n in code.co_names)
                    todo.extend(a for a in attrs if hasattr(a, "py_func"))
    return seen


UKF = "ofdr.belief.nonlinear.ukf"
EKF_EDGE = ("ofdr.belief.nonlinear.ekf", "ekf_edge")
UKF_EDGE = (UKF, "ukf_edge_into")


@needs_numba  # without numba an @njit function is the plain function (no py_func to follow)
def test_the_call_graph_sees_every_branch():
    """The reader of the call graph is not blind: the estimator-flag function reaches both."""
    both = _reachable(edges.edge_beliefs)
    assert EKF_EDGE in both and UKF_EDGE in both


@needs_numba  # without numba an @njit function is the plain function (no py_func to follow)
def test_an_ekf_plans_kernels_reach_no_ukf_function():
    nominal, ekf_beliefs, needed, _ = edge_kernels._KINDS[edges.EdgeKernel]
    ekf = _reachable(edges.propagate_edges, nominal, ekf_beliefs, needed)
    assert EKF_EDGE in ekf and ("ofdr.belief.nonlinear.ilqr", "steer_into") in ekf
    assert not {k for k in ekf if k[0] == UKF}, "an EKF plan would compile UKF code"
    ukf = _reachable(edges.propagate_edges_ukf, *edge_kernels._KINDS[edges.UkfEdgeKernel][:3])
    assert UKF_EDGE in ukf and EKF_EDGE not in ukf
    # the compiled loop reaches the estimator only through the seam (by the kernel's type)
    from ofdr.planning.loop.step import run_iterations

    loop = _reachable(run_iterations)
    assert not {k for k in loop if k[0] == UKF} and EKF_EDGE not in loop


@needs_numba  # without numba nothing compiles: no notice
def test_an_ekf_plan_names_only_ekf_parts(monkeypatch):
    """The parts an EKF plan's first use names (its notices, its loop's part) and what `ofdr compile
    ekf` builds hold no UKF part; a UKF plan's do."""
    from ofdr.planning import compiled

    monkeypatch.setattr(propagator, "kernels_loaded", lambda *a: False)
    monkeypatch.setattr(propagator, "kernels_cached", lambda *a: False)  # first use: a notice
    monkeypatch.setattr(propagator.NonlinearPropagator, "_edges", lambda self, *a: None)  # no compile
    sc = ofdr.scenarios.get("unicycle")

    def first_use(estimator: str) -> tuple[list[str], str]:
        compile_mod._NOTIFIED.clear()
        with warnings.catch_warnings(record=True) as got:
            warnings.simplefilter("always")
            prop = propagator.NonlinearPropagator(sc, estimator=estimator)
        notes = [str(w.message) for w in got if issubclass(w.category, CompileNotice)]
        return notes, compile_mod.LOOP_PARTS[compiled.kind_of(prop)]

    monkeypatch.setattr(compile_mod, "_NOTIFIED", set())
    notes, loop_part = first_use("ekf")
    assert notes == [compile_mod.first_use_notice("nonlinear-ekf")]
    assert "UKF" not in notes[0]
    keys = [p.key for p in compile_mod.select([loop_part])]
    assert keys == ["checks", "nonlinear-ekf", "nonlinear-loop-ekf"]
    assert [p.key for p in compile_mod.select(["ekf"])] == keys
    notes, loop_part = first_use("ukf")
    assert notes == [compile_mod.first_use_notice("nonlinear-ukf")]
    assert [p.key for p in compile_mod.select([loop_part])] == ["checks", "nonlinear-ukf",
                                                                  "nonlinear-loop-ukf"]
    every = {p.key for p in compile_mod.select(["unicycle"])}
    assert {"nonlinear-ekf", "nonlinear-ukf", "nonlinear-loop-ekf", "nonlinear-loop-ukf",
            "montecarlo"} <= every


@needs_numba
@pytest.mark.slow
def test_a_cold_ekf_warm_up_writes_no_ukf_function(tmp_path):
    """In an empty numba cache, an EKF propagator's first use compiles (and caches) the EKF's edge
    kernels and not one UKF function — read from what numba wrote."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path), "OFDR_COMPILE": "foreground"}
    code = "import ofdr; from ofdr.belief.nonlinear import NonlinearPropagator as P; " \
           "P(ofdr.scenarios.get('unicycle'), estimator='ekf')"
    out = subprocess.run([sys.executable, "-W", "ignore", "-c", code], capture_output=True, text=True,
                         env=env)
    assert out.returncode == 0, out.stderr
    written = sorted(p.name for p in tmp_path.rglob("*.nbi"))
    assert any(n.startswith("ekf.ekf_edge-") for n in written), written
    assert any(n.startswith("edges.propagate_edges-") for n in written)
    assert not [n for n in written if n.startswith("ukf.") or "_ukf" in n], written


# ----------------------------------------------------------------------------- the cache directory
_PROBE = textwrap.dedent("""
    import json, sys
    from ofdr.risk import _jit
    _jit.COMPILED_ALSO = (*_jit.COMPILED_ALSO, sys.argv[1])  # a stand-in kernel source
    from ofdr.risk import kernels
    d = _jit.numba_cache_dir()
    print(json.dumps([d, kernels.union_screen_steps._cache.cache_path]))
""")


def _probe(root: Path, source: Path) -> tuple[str, str]:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(root)}
    out = subprocess.run([sys.executable, "-c", _PROBE, str(source)], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    d, used = json.loads(out.stdout.strip().splitlines()[-1])
    return d, used


@needs_numba
def test_the_cache_directory_follows_the_kernel_sources(tmp_path):
    source = tmp_path / "stand_in.py"  # absolute: joined to the package root it stays itself
    source.write_text("x = 1\n")
    root = tmp_path / "cache"
    first, used = _probe(root, source)
    assert Path(first).parent == root and Path(first).name.startswith("ofdr-")
    assert used.startswith(first + os.sep)  # numba caches the kernels there
    assert _probe(root, source)[0] == first  # the same sources: the same directory (warm)
    st = source.stat()
    os.utime(source, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # "edited"
    edited, used = _probe(root, source)
    assert edited != first and Path(edited).parent == root and used.startswith(edited + os.sep)
    assert _probe(root, source)[0] == edited


def test_old_source_versions_are_pruned_and_others_kept(tmp_path, monkeypatch):
    prefix = f"ofdr-{_jit._install_key()}-"
    now = time.time()

    def made(name: str, age: float) -> Path:
        d = tmp_path / name
        d.mkdir()
        (d / "last-used").touch()
        os.utime(d / "last-used", (now - age, now - age))
        return d

    current = made(f"{prefix}current", 0)
    old = [made(f"{prefix}old{i}", 3600.0 * (i + 1)) for i in range(_jit.CACHE_KEEP + 2)]
    recent = made(f"{prefix}recent", 10.0)  # a process may still use it
    other_install = made("ofdr-00000000-x", 10 * 3600.0)
    _jit._prune(tmp_path, prefix, current)
    kept = {p.name for p in tmp_path.iterdir()}
    # the newest CACHE_KEEP others (here the recent one and the two youngest old ones) stay
    assert kept == {current.name, recent.name, other_install.name,
                    *(d.name for d in old[: _jit.CACHE_KEEP - 1])}
    monkeypatch.setattr(_jit, "CACHE_GRACE_SECONDS", 1e9)  # all used "recently": nothing goes
    _jit._prune(tmp_path, prefix, current)
    assert {p.name for p in tmp_path.iterdir()} == kept


@needs_numba
def test_other_numba_code_is_cached_where_numba_puts_it(tmp_path):
    mod = tmp_path / "users_module.py"
    mod.write_text("import numba\n@numba.njit(cache=True)\ndef f(x):\n    return x\n")
    code = ("import sys; sys.path.insert(0, sys.argv[1]); from ofdr.risk import _jit; _jit.numba; "
            "import users_module; print(users_module.f._cache._impl.locator.__class__.__name__, "
            "users_module.f._cache.cache_path)")
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    name, path = out.stdout.split()
    assert name != "_OfdrLocator" and Path(path) == tmp_path / "__pycache__"


def test_the_parts_name_every_nonlinear_model():
    from ofdr.problem.robots import MODELS

    assert all(model in compile_mod._NONLINEAR for model in MODELS)
    assert all(compile_mod._NONLINEAR in p.used_by for p in compile_mod.PARTS if "nonlinear" in p.key)
