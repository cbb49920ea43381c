"""``ofdr scenarios``: the built-in scenarios, or one of them as TOML."""

from __future__ import annotations

import argparse
import sys

from ofdr.problem.builtin import BUILTIN, get


def cmd_scenarios(args: argparse.Namespace) -> int:
    if args.dump:
        from ofdr.problem.files import dump_scenario_toml  # lazy: start-up time (pydantic)

        sys.stdout.write(dump_scenario_toml(get(args.dump)))
        return 0
    for name, make in BUILTIN.items():
        print(f"{name:16s} {make().description}")
    return 0
