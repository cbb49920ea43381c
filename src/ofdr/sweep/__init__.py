"""Campaigns of plans and Monte Carlo checks (``ofdr sweep``), serial or on Dask distributed.

``ofdr.sweep`` is this package and, called, the function :func:`sweep`::

    import ofdr
    res = ofdr.sweep("examples/alpha-study.toml", out="runs/alpha-study", workers=2)
    res.summary[0]["success_rate"]

Modules: :mod:`~ofdr.sweep.spec` (the spec file and its runs), :mod:`~ofdr.sweep.run` (running
them), :mod:`~ofdr.sweep.records` (one record per run, ``runs.parquet``, resuming),
:mod:`~ofdr.sweep.summary` (``summary.csv``, the printed table, ``summary.png``) and
:mod:`~ofdr.sweep.benchmark_db` (the OMPL benchmark database Planner Arena reads). Importing this
package is cheap: Dask, pyarrow and matplotlib are imported when a sweep runs.
"""

from __future__ import annotations

import sys
import types
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ofdr.sweep.run import SweepResult
    from ofdr.sweep.spec import RunSpec, SweepError, SweepSpec, ValidateSpec, load_spec

#: Names imported on first use, so that ``import ofdr`` does not import pydantic or Dask.
_LAZY = {"load_spec": "spec", "SweepSpec": "spec", "RunSpec": "spec", "ValidateSpec": "spec",
         "SweepError": "spec", "SweepResult": "run"}

__all__ = ["sweep", "load_spec", "read_records", "SweepSpec", "RunSpec", "ValidateSpec", "SweepError",
           "SweepResult"]


def sweep(spec: str | Path | Mapping[str, Any] | SweepSpec, client: Any = None, *, out: str | Path,
          workers: int | None = None, force: bool = False, retry_failed: bool = False, quiet: bool = True,
          figure: bool = True, **kwargs: Any) -> SweepResult:
    """Run a campaign (see :func:`ofdr.sweep.run.run_sweep`, which documents every argument).

    Parameters
    ----------
    spec : path, mapping or SweepSpec
        The spec file (TOML), its parsed content, or a checked spec.
    client : distributed.Client, optional
        A client of a running cluster; None starts a local cluster of ``workers`` processes
        (``workers=0``: in this process, no Dask).
    out : path
        Output directory; finished runs found there are not redone.

    Returns
    -------
    SweepResult
    """
    # lazy: pydantic, dask and the planner; `import ofdr.sweep` stays light
    from ofdr.sweep.run import run_sweep

    return run_sweep(spec, client, out=out, workers=workers, force=force, retry_failed=retry_failed,
                     quiet=quiet, figure=figure, **kwargs)


def read_records(path: str | Path) -> list[dict[str, Any]]:
    """The records of a sweep directory or ``runs.parquet`` (see :func:`ofdr.sweep.records.read_records`)."""
    # lazy: pydantic (the spec's schema); `import ofdr.sweep` stays light
    from ofdr.sweep.records import read_records as read

    return read(path)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"ofdr.sweep.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class _CallablePackage(types.ModuleType):
    """Makes ``ofdr.sweep(spec, ...)`` work while ``ofdr.sweep`` stays the package: a function of
    the same name in ``ofdr`` would be replaced by the package the first time a submodule such as
    ``ofdr.sweep.records`` is imported."""

    def __call__(self, spec: Any, client: Any = None, **kwargs: Any) -> Any:
        return sweep(spec, client, **kwargs)


sys.modules[__name__].__class__ = _CallablePackage
