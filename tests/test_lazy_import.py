"""numba (and the planner, scipy, matplotlib) stay out of ``import ofdr``, ``ofdr --help`` and
``ofdr scenarios``; the public names still load on first use (issue 19, item 4)."""

from __future__ import annotations

import pickle
import subprocess
import sys

import numpy as np
import pytest

HEAVY = ("numba", "llvmlite", "scipy", "matplotlib")

#: Runs the CLI's main with ``sys.argv[1:]`` and prints the heavy modules it loaded.
CLI_PROBE = f"""
import contextlib, io, sys
from ofdr.cli import main
out = io.StringIO()
with contextlib.redirect_stdout(out):
    try:
        status = main(sys.argv[1:])
    except SystemExit as e:  # --help
        status = e.code
assert status == 0, (status, out.getvalue())
assert out.getvalue(), "no output"
print(" ".join(m for m in {HEAVY} if m in sys.modules))
"""


def _loaded(code: str, *args: str) -> list[str]:
    proc = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.split()


def test_import_ofdr_loads_no_numba():
    code = f"import ofdr, sys; print(' '.join(m for m in {HEAVY} if m in sys.modules))"
    assert _loaded(code) == []
    assert _loaded('import ofdr, sys; assert "numba" not in sys.modules; print(ofdr.__version__)') != []


@pytest.mark.parametrize("argv", [["--help"], ["scenarios"], ["plan", "--help"]])
def test_cli_help_and_scenarios_load_no_numba(argv):
    assert _loaded(CLI_PROBE, *argv) == []


def test_public_names_load_on_first_use():
    code = ("import sys, ofdr; assert 'ofdr.api' not in sys.modules; f = ofdr.plan; "
            "assert 'ofdr.api' in sys.modules and f is ofdr.plan; "
            "from ofdr import *; assert Scenario is ofdr.Scenario and callable(run); "
            "assert set(ofdr.__all__) <= set(dir(ofdr)); print('ok')")
    assert _loaded(code) == ["ok"]


def test_every_public_name_resolves():
    import ofdr

    for name in ofdr.__all__:
        assert getattr(ofdr, name) is not None, name
    assert ofdr.scenarios.get("paper").name == "paper"
    with pytest.raises(AttributeError, match="no attribute 'no_such_name'"):
        ofdr.no_such_name  # noqa: B018


def test_options_validation_loads_no_numba():
    code = ("import sys; from ofdr.options import PlannerOptions; import ofdr; "
            "PlannerOptions(mode='cc', risk_bound='face', alpha=0.1); "
            "sc = ofdr.scenarios.get('unicycle'); "
            "print(' '.join(m for m in ('numba', 'scipy') if m in sys.modules))")
    assert _loaded(code) == []


def test_compiled_functions_are_lazy_until_used():
    from ofdr.risk import _jit, kernels

    code = ("import sys; from ofdr.risk import kernels; f = kernels.path_length_kernel; "
            "getattr(f, 'py_func', f); repr(f); print(' '.join(m for m in ('numba',) if m in sys.modules))")
    assert _loaded(code) == []  # defined, its Python function read: numba not imported yet
    f = kernels.path_length_kernel
    means = np.array([[[0.0, 0.0], [3.0, 4.0]]])
    assert f(means, 0, 1)[0] == pytest.approx(5.0)
    if _jit.HAVE_NUMBA:
        assert isinstance(f, _jit.LazyDispatcher)
        assert "numba" in sys.modules and f.signatures  # compiled (or loaded from the cache) on use
        assert pickle.loads(pickle.dumps(f)) is f
        assert "path_length_kernel" in repr(f) and "loaded" in repr(f)


def _readme_names() -> tuple[list[str], list[str]]:
    """The dotted ``ofdr.…`` names the documentation (README and ``docs/``) mentions, and the error
    classes the Library page lists as importable from ``ofdr`` (written there without the prefix)."""
    import re

    from conftest import documentation_text

    text = documentation_text()
    dotted = sorted(set(re.findall(r"\bofdr(?:\.[A-Za-z_]\w*)+", text)))
    m = re.search(r"Errors are `ofdr\.OfdrError`[^:]*subclasses: ([^.]*)\.", text)
    assert m, "docs/library.md's list of error classes moved; update this test"
    errors = re.findall(r"`(\w+)`", m.group(1))
    return dotted, errors


def test_every_name_the_readme_imports_from_ofdr_resolves():
    """Every ``ofdr.X[.Y…]`` of the README resolves (attributes, or submodules imported on the way),
    every error class it lists is an attribute of ``ofdr`` and an ``OfdrError``; and none of the
    top-level ones loads numba (checked in a fresh process)."""
    import importlib

    import ofdr

    dotted, errors = _readme_names()
    assert "ofdr.OfdrError" in dotted and "OutputError" in errors  # the parse found what it should
    for name in dotted:
        parts = name.split(".")
        obj: object = ofdr
        for i, part in enumerate(parts[1:], start=2):
            try:
                obj = getattr(obj, part)
            except AttributeError:
                obj = importlib.import_module(".".join(parts[:i]))
        assert obj is not None, name
    for name in errors:
        cls = getattr(ofdr, name)
        assert isinstance(cls, type) and issubclass(cls, ofdr.OfdrError), name
        assert name in ofdr.__all__, name
    # The documentation's top-level names that are not subpackages are public (in __all__); the error
    # classes import without numba (a script that only catches them stays light).
    top = {n.split(".")[1] for n in dotted} | set(errors)
    subpackages = {"belief", "cli", "montecarlo", "planning", "plotting", "problem", "results", "risk"}
    assert top - subpackages <= set(ofdr.__all__), top - subpackages - set(ofdr.__all__)
    code = (f"import sys\nfrom ofdr import {', '.join(errors)}\n"
            "print(' '.join(m for m in ('numba', 'llvmlite', 'scipy') if m in sys.modules))")
    assert _loaded(code) == []
