"""``ofdr validate``: the Monte Carlo check of a plan's risk under several noise families (also run by
``ofdr compare --validate``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from ofdr.cli.common import EXIT_INTERRUPTED, _mark_ready, _step
from ofdr.cli.tables import _print_table, _validate_rows
from ofdr.errors import OptionError
from ofdr.montecarlo.noise import parse_families
from ofdr.options import planner_label

DEFAULT_FAMILIES = "gaussian,uniform,laplace,student-t,sparse,worst-case"
DEFAULT_SAMPLES = 10000


def _validation_settings(args: argparse.Namespace, command: str) -> tuple[list[Any], int, int]:
    """Families, samples and Monte Carlo seed, checked before any work."""
    if command == "compare" and not args.validate:
        given = [f for f, v in (("--samples", args.samples), ("--noise", args.noise),
                                ("--validate-seed", args.validate_seed)) if v is not None]
        if given:
            raise OptionError(f"{given[0]}: only used with --validate; add --validate or drop {given[0]}")
        return [], 0, 0
    samples = DEFAULT_SAMPLES if args.samples is None else args.samples
    if samples < 1:
        raise OptionError(f"--samples: must be >= 1, got {samples}")
    seed = 0 if args.validate_seed is None else args.validate_seed
    if not 0 <= seed <= 2**64 - 1:
        raise OptionError(f"--{'seed' if command == 'validate' else 'validate-seed'}: the Monte Carlo "
                          f"seed must be in [0, 2**64 - 1], got {seed}")
    return parse_families(args.noise if args.noise is not None else DEFAULT_FAMILIES), samples, seed


def _validate_one(source: Any, families: list[Any], samples: int, seed: int, quiet: bool,
                  force: bool = False, between: int = 0) -> Any:
    # lazy: start-up time (the Monte Carlo check, the result reader)
    from ofdr.montecarlo.validate import validate
    from ofdr.results.reader import load_plan

    plan = load_plan(source)
    with _step(f"Monte Carlo: {samples} rollouts x {len(families)} noise famil"
               f"{'y' if len(families) == 1 else 'ies'}", quiet or sys.stderr.isatty()):
        report = validate(plan, families, samples=samples, seed=seed, quiet=quiet, force=force,
                          progress=lambda *_: _mark_ready(), between=between)
    for note in report.notes:
        print(f"ofdr: note: {note}", file=sys.stderr)
    if report.interrupted:
        done = ", ".join(f"{k} {v}" for k, v in report.samples_run.items()) or "none"
        print(f"ofdr: interrupted; rollouts done per family: {done} (of {report.samples}); "
              "the report is marked interrupted", file=sys.stderr)
    return report


def _plan_label(plan: Any) -> str:
    doc = getattr(plan, "doc", None) or {}
    bound = doc.get("risk_bound")
    return planner_label(str(plan.mode), None if bound is None else str(bound), str(plan.risk_allocation))


def cmd_validate(args: argparse.Namespace) -> int:
    # lazy: start-up time (the result writers)
    from ofdr.results.files import VALIDATE_FILES, check_output_dir, write_validation

    families, samples, seed = _validation_settings(args, "validate")
    if args.out:
        check_output_dir(args.out, VALIDATE_FILES)
    report = _validate_one(args.result, families, samples, seed, args.quiet, args.force, args.between)
    rows = _validate_rows(_plan_label(report.plan), report)
    if rows:
        _print_table(rows)
    print(f"{report.samples} rollouts per family{' asked, interrupted' if report.interrupted else ''}, "
          f"{report.rollout_steps_per_s / 1e6:.1f} M rollout-steps/s")
    if args.out:
        with _step(f"writing {args.out}{'' if args.no_figure else ' (drawing the figure)'}", args.quiet):
            written = write_validation(report, Path(args.out), figure=not args.no_figure)
        for p in written:
            print(f"wrote {p}")
    return EXIT_INTERRUPTED if report.interrupted else 0
