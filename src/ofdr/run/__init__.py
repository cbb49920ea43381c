"""Closed-loop runs (``ofdr run``): fly a plan's policy many times, replan from the current belief.

``ofdr.run`` is this package and, called, the function :func:`~ofdr.run.core.run`::

    import ofdr
    res = ofdr.run("crossing", episodes=50, replan="edge", replan_budget=0.2,
                   obstacle_velocity_error=0.3, iterations=1200)
    res.summary()["collision_rate"], res.episodes[0].replans

Modules: :mod:`~ofdr.run.settings` (the validated settings), :mod:`~ofdr.run.episode` (one
episode: the true world, the flight, the records), :mod:`~ofdr.run.replan` (planning from the
current belief), :mod:`~ofdr.run.core` (the run and its summary), :mod:`~ofdr.run.figures`
(``run.png``, ``episode.gif``) and :mod:`~ofdr.run.files` (writing ``DIR``).
"""

from __future__ import annotations

import sys
import types
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ofdr.run.core import RunError, RunResult, fly, load_run_scenario
    from ofdr.run.settings import RunSettings

#: Names imported on first use, so that ``import ofdr`` stays as fast as before.
_LAZY = {"RunResult": "core", "RunError": "core", "fly": "core", "load_run_scenario": "core",
         "RunSettings": "settings"}

__all__ = ["run", "fly", "RunResult", "RunSettings", "RunError", "load_run_scenario"]


def run(*args: Any, **kwargs: Any) -> RunResult:
    """Plan once and fly episodes in closed loop (see :func:`ofdr.run.core.run`, which documents
    every argument)."""
    from ofdr.run.core import run as _run  # lazy: the package's names load on first use (start-up)

    return _run(*args, **kwargs)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"ofdr.run.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class _CallablePackage(types.ModuleType):
    """Makes ``ofdr.run(...)`` work while ``ofdr.run`` stays the package (a function of that name
    in ``ofdr`` would be replaced by the package when a submodule is imported)."""

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        return run(*args, **kwargs)


sys.modules[__name__].__class__ = _CallablePackage
