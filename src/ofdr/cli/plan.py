"""``ofdr plan`` and ``ofdr compare``: one planner, or several on the same scenario and seed (with an
optional Monte Carlo check of every path found)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from ofdr.cli.common import EXIT_INTERRUPTED, EXIT_NOT_CERTIFIED, _interrupted_note, _step
from ofdr.cli.flags import _option_values
from ofdr.cli.planning import _run_plan
from ofdr.cli.scenario import _load_scenario, _resolve, _scenario_where
from ofdr.cli.tables import _print_table, _summary_row, _validate_rows
from ofdr.cli.validate import _validate_one, _validation_settings
from ofdr.errors import OptionError
from ofdr.options import options_label, parse_planners, planner_key

#: Figure formats ``--figure`` writes (by the path's suffix).
FIGURE_SUFFIXES = (".png", ".svg", ".pdf")


DEFAULT_MODES = "det,cc,dr,dr/per-obstacle"


def _parse_modes(text: str) -> list[tuple[str, dict[str, Any]]]:
    """``--modes`` items: ``mode[/bound][/allocation]`` (:func:`ofdr.options.parse_planners`)."""
    try:
        return parse_planners(text)
    except OptionError as err:
        raise OptionError(f"--modes: {err}") from None


def _figure_path(args: argparse.Namespace, default: Path) -> Path | None:
    """Where the figure goes (None with --no-figure); the suffix must name a format we write."""
    if args.figure is not None and args.no_figure:
        raise OptionError("--figure: contradicts --no-figure; give one of them")
    if args.no_figure:
        return None
    path = Path(args.figure) if args.figure is not None else default
    if path.suffix.lower() not in FIGURE_SUFFIXES:
        raise OptionError(f"--figure: {str(path)!r} must end in {', '.join(FIGURE_SUFFIXES)} (the "
                          "suffix chooses the format)")
    return path


def cmd_plan(args: argparse.Namespace) -> int:
    scenario = _load_scenario(args)
    opts = _option_values(args)
    if args.mode is not None:
        opts["mode"] = args.mode
    _resolve(scenario, opts, _scenario_where(args.scenario))
    if args.out:
        from ofdr.results.files import check_output_dir  # lazy: start-up time (the result writers)

        check_output_dir(args.out)
    res = _run_plan(scenario, opts, args.quiet, force=args.force)
    _print_table([_summary_row(options_label(res.options), res)])
    if res.calibration is not None:
        from ofdr.montecarlo.calibration import calibration_text  # lazy: calibrated plans only

        certified = res.calibration["certified"]
        print(calibration_text(res.calibration), file=sys.stdout if certified else sys.stderr)
    if res.interrupted:
        print(_interrupted_note("", args.out), file=sys.stderr)
    if not res.goal_reached:
        print(f"ofdr: no path to the goal: {res.message}", file=sys.stderr)
    if args.out:
        from ofdr.results.files import write_result  # lazy: start-up time (the result writers)

        with _step(f"writing {args.out}{'' if args.no_figure else ' (drawing the figure)'}", args.quiet):
            written = write_result(res, Path(args.out), figure=not args.no_figure)
        for p in written:
            print(f"wrote {p}")
    if res.interrupted:
        return EXIT_INTERRUPTED
    uncertified = res.calibration is not None and not res.calibration["certified"]
    return EXIT_NOT_CERTIFIED if args.require_certified and (uncertified or not res.goal_reached) else 0


def cmd_compare(args: argparse.Namespace) -> int:
    scenario = _load_scenario(args)
    where = _scenario_where(args.scenario)
    base = _option_values(args)
    settings = _validation_settings(args, "compare")
    out = Path(args.out) if args.out else None
    figure = _figure_path(args, (out / "compare.png") if out is not None else Path("compare.png"))
    explicit = args.modes is not None
    runs: list[tuple[str, dict[str, Any]]] = []
    seen: dict[Any, str] = {}
    for item, extra in _parse_modes(args.modes if explicit else DEFAULT_MODES):
        opts = {**base, **extra}
        options = _resolve(scenario, opts, where, (item, extra))
        label = options_label(options)
        key = planner_key(options)
        if key in seen:
            same = ("is listed twice" if item == seen[key]
                    else f"is the same planner as {seen[key]!r} ({label} with these options)")
            if explicit:
                raise OptionError(f"--modes: {item!r} {same}; list each planner once")
            # The default list collapses when flags or the scenario make two items equal.
            print(f"ofdr: note: {item!r} {same}; planned once", file=sys.stderr)
            continue
        seen[key] = item
        runs.append((label, opts))
    # lazy: start-up time (the result writers)
    from ofdr.results.files import COMPARE_FILES, check_output_dir, check_output_file, result_dir_name

    if out is not None:
        check_output_dir(out, COMPARE_FILES + tuple(f"{result_dir_name(label)}/{name}" for label, _ in runs
                                                    for name in ("result.json", "tree.npz")))
    if figure is not None:
        check_output_file(figure)
    results = []
    for label, opts in runs:
        res = _run_plan(scenario, opts, args.quiet, label, force=args.force)
        results.append((label, res))
        if res.interrupted:
            left = len(runs) - len(results)
            print(_interrupted_note(f" during {label}" + (f" ({left} more not planned)" if left else ""),
                                    args.out), file=sys.stderr)
            break
    rows = [_summary_row(label, res) for label, res in results]
    interrupted = any(res.interrupted for _, res in results)
    _print_table(rows)
    for label, res in results:
        if res.calibration is not None:
            from ofdr.montecarlo.calibration import calibration_text  # lazy: calibrated plans only

            stream = sys.stdout if res.calibration["certified"] else sys.stderr
            print(f"{label}: {calibration_text(res.calibration)}", file=stream)
        if not res.goal_reached:
            print(f"ofdr: {label}: no path to the goal: {res.message}", file=sys.stderr)
    vrows: list[dict[str, Any]] = []
    if args.validate:
        families, samples, seed = settings
        for label, res in results:
            if res.goal_reached:
                report = _validate_one(res, families, samples, seed, args.quiet, args.force)
                vrows.extend(_validate_rows(label, report))
                if report.interrupted:
                    interrupted = True
                    break
        print()
        if vrows:
            _print_table(vrows)
        else:
            print("ofdr: no planner reached the goal; nothing to validate", file=sys.stderr)
    if out is not None:
        from ofdr.results.files import write_compare  # lazy: start-up time (the result writers)

        with _step(f"writing {out}", args.quiet):
            write_compare(out, results, figure=figure, summary={
                "scenario": scenario.name,
                "interrupted": interrupted,
                "seed": results[0][1].options.seed, "rows": rows,
                "validation": vrows or None,
                "validation_samples": settings[1] if args.validate else None,
                "validation_seed": settings[2] if args.validate else None,
            })
    if figure is not None:
        from ofdr.plotting import save_compare_figure  # lazy: heavy dependency (matplotlib)

        with _step(f"drawing {figure}", args.quiet):
            save_compare_figure(results, figure)
        print(f"wrote {figure}")
    return EXIT_INTERRUPTED if interrupted else 0
