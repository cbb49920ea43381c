"""The scenario and the planner options a command runs: ``--scenario`` with ``--root``, and the options
resolved and checked before any work, an error naming where its value came from (a flag, a
``--modes`` item or the scenario's ``[planner]`` table)."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from ofdr.errors import OptionError
from ofdr.problem.builtin import BUILTIN


def _with_root(scenario: Any, root: str | None) -> Any:
    """The scenario with ``--root`` applied (unchanged without it)."""
    return scenario if root is None else scenario.replace(root=root)


def _scenario_where(name: str) -> str:
    return f"scenario {name}" if name in BUILTIN else f"scenario file {name}"


def _resolve(scenario: Any, opts: dict[str, Any], where: str,
             item: tuple[str, dict[str, Any]] | None = None) -> Any:
    """The options a run will use, checked before any work; errors name where a value came from."""
    from ofdr.api import resolve_options  # lazy: start-up time (ofdr.api loads the planner)

    try:
        return resolve_options(scenario, **opts)
    except OptionError as err:
        key = str(err).split(":", 1)[0].strip()
        if item is not None and key in item[1] and key != "mode":
            raise OptionError(f"--modes: {item[0]}: {err}") from None
        if item is not None and key == "risk_bound" and "risk_bound" not in item[1]:
            bound = opts.get("risk_bound", "polytope")
            raise OptionError(f"{err}; to compare {bound} DR beside det and cc, give the bound per "
                              f"mode: --modes det,cc,dr/{bound}") from None
        if key in scenario.planner and key not in opts:
            raise OptionError(f"{where}: planner.{err} (a command-line flag overrides the "
                              "scenario's [planner] table)") from None
        raise


def _load_scenario(args: argparse.Namespace) -> Any:
    """``--scenario`` with ``--root``; a file's ``[run]`` table is checked and ignored with a note."""
    # lazy: start-up time (the scenario files' schema loads pydantic)
    from ofdr.problem.files import run_table_note
    from ofdr.run.core import load_run_scenario

    scenario, table = load_run_scenario(args.scenario)
    if table:
        print(f"ofdr: note: {run_table_note(_scenario_where(args.scenario), args.command)}", file=sys.stderr)
    return _with_root(scenario, args.root)
