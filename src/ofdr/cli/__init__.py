"""Command-line interface: ``ofdr plan``, ``compare``, ``validate``, ``run``, ``sweep``, ``scenarios``,
``compile``.

Heavy modules (the planner, numba, scipy, matplotlib) are imported by the commands that use them,
so that ``ofdr --help`` and ``ofdr scenarios`` start quickly.

One module per concept: :mod:`.parser` (the parser, :func:`build_parser`), :mod:`.flags` (argument
types, the generated planner-option flags), :mod:`.scenario` (the scenario and options a command
runs), :mod:`.common` (Ctrl-C, progress, slow-step notices), :mod:`.planning` (a plan with its time
limit), :mod:`.tables` (what is printed), and one module per command or pair of commands:
:mod:`.plan` (``plan``, ``compare``), :mod:`.validate`, :mod:`.run`, :mod:`.sweep`,
:mod:`.scenarios`, :mod:`.compile`. :func:`main` (here) turns every error into one line.

Conventions shared by every command:

* every planner option (every field of :class:`~ofdr.options.PlannerOptions`) is a flag of
  ``plan`` and ``compare`` (``--risk-allocation`` for ``risk_allocation``); ``--max-step``,
  ``--time-budget`` and ``--mu-max`` take ``none`` (no limit), ``--no-max-step`` is
  ``--max-step none``;
* ``--quiet`` is accepted by every command that runs (no progress bar);
* ``--seed`` is the planner's seed in ``plan`` and ``compare``, the Monte Carlo seed in
  ``validate`` and the episodes' seed in ``run`` (whose initial plan's seed is ``--plan-seed``);
  the Monte Carlo seed is ``--validate-seed`` in ``compare`` (and an alias in ``validate``);
* ``--modes`` items are ``mode[/bound][/allocation]`` (``dr/polytope/per-obstacle``); a row's
  label is its effective mode, bound and allocation with the defaults left out (the bound the
  default ``risk_bound`` gives that mode, and ``optimal``), so ``dr/per-obstacle`` reads the same
  whether the allocation came from the item, a flag or the scenario's ``[planner]`` table;
* contradictory or duplicated arguments are refused before any work;
* every error is one line ``ofdr: error: <field>: <what is wrong and how to fix it>`` on stderr
  with exit status 2 (argument errors included); warnings are one line ``ofdr: warning: ...``.
"""

from __future__ import annotations

import sys
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from ofdr.cli.common import EXIT_INTERRUPTED
from ofdr.cli.parser import _check_paths, _unknown_arguments, _UsageError, build_parser
from ofdr.errors import CompileNotice, OfdrError, ScenarioWarning
from ofdr.problem.checks import os_error_text

__all__ = ["build_parser", "main"]


def _one_line_warning(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                      file: Any = None, line: str | None = None) -> None:
    text = " ".join(str(message).split())
    print(f"ofdr: warning: {text}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status (2 for every input error, one line on stderr)."""
    ap = build_parser()
    with warnings.catch_warnings():
        warnings.simplefilter("always", ScenarioWarning)
        warnings.simplefilter("always", CompileNotice)
        warnings.showwarning = _one_line_warning
        try:
            args, extra = ap.parse_known_args(argv)
            if extra:
                parser = ap.subparsers.choices.get(args.command, ap)  # type: ignore[attr-defined]
                raise _UsageError(_unknown_arguments(extra, parser))
        except _UsageError as err:
            print(f"ofdr: error: {err}", file=sys.stderr)
            return 2
        try:
            _check_paths(args)
            return int(args.func(args))
        except OfdrError as err:
            print(f"ofdr: error: {' '.join(str(err).split())}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print("ofdr: aborted", file=sys.stderr)
            return EXIT_INTERRUPTED
        except BrokenPipeError:
            return 0
        except (OverflowError, FloatingPointError, np.linalg.LinAlgError) as err:
            print(f"ofdr: error: numerics: {type(err).__name__} ({err}); the scenario's numbers are "
                  "out of range for float64 arithmetic: rescale its units", file=sys.stderr)
            return 2
        except OSError as err:  # every check names its path; this is the net under them
            print(f"ofdr: error: {os_error_text(err)}", file=sys.stderr)
            return 2
        except MemoryError:
            print("ofdr: error: memory: the run does not fit in memory; use fewer --iterations or a "
                  "shorter controller.horizon", file=sys.stderr)
            return 2
