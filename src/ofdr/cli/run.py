"""``ofdr run``: the initial plan flown in closed loop many times, replanning from the current belief."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ofdr.cli.common import EXIT_INTERRUPTED, _bar, _mark_ready, _step, _Stopper
from ofdr.cli.flags import _option_values
from ofdr.cli.planning import PLAN_PROBE_S, _check_episodes_estimate, _check_replan_estimate, _run_plan
from ofdr.cli.scenario import _resolve, _scenario_where, _with_root
from ofdr.cli.tables import _print_table, _run_row
from ofdr.errors import OptionError
from ofdr.run.settings import RunSettings

#: ``ofdr run`` flags that are run settings (destination = RunSettings field).
RUN_SETTING_FLAGS = ("episodes", "replan", "replan_budget", "replan_iterations", "noise", "seed",
                     "obstacle_velocity_error", "dropout", "max_steps")


def cmd_run(args: argparse.Namespace) -> int:
    # lazy: start-up time (the scenario files' schema loads pydantic)
    from ofdr.run.core import RunError, fly, load_run_scenario
    from ofdr.run.files import RUN_FILES, write_run

    scenario, table = load_run_scenario(args.scenario)
    scenario = _with_root(scenario, args.root)
    given = {k: getattr(args, k) for k in RUN_SETTING_FLAGS if getattr(args, k) is not None}
    if "dropout" in given and given["dropout"] == "none":
        given["dropout"] = None
    for k in ("replan_budget",):
        if given.get(k) == "none":
            given[k] = None
    base = RunSettings.from_mapping(table, where=f"{_scenario_where(args.scenario)}: run") if table else None
    try:
        settings = RunSettings.from_mapping(given, base)
    except OptionError as err:
        key = str(err).split(":", 1)[0]
        if key.split("[")[0] in given:  # name the flag the value came from
            raise OptionError(f"--{key.replace('_', '-')}:{str(err).split(':', 1)[1]}") from None
        raise
    opts = _option_values(args)
    if args.mode is not None:
        opts["mode"] = args.mode
    if args.plan_seed is not None:
        opts["seed"] = args.plan_seed
    _resolve(scenario, opts, _scenario_where(args.scenario))
    trace = None if args.no_figure else args.animate_episode
    if trace is not None and not 0 <= trace < settings.episodes:
        raise OptionError(f"--animate-episode: must be in [0, {settings.episodes - 1}] (an episode of this "
                          f"run), got {trace}")
    if args.gif_stride is not None and args.gif_stride < 1:
        raise OptionError(f"--gif-stride: must be >= 1 step, got {args.gif_stride}")
    if args.out:
        from ofdr.results.files import check_output_dir  # lazy: start-up time (the result writers)

        check_output_dir(args.out, RUN_FILES)
    initial = _run_plan(scenario, opts, args.quiet, "initial plan", force=args.force)
    if initial.interrupted:
        print("ofdr: interrupted during the initial plan; no episode flown", file=sys.stderr)
        return EXIT_INTERRUPTED
    if initial.path is None:
        raise RunError(f"initial plan: no path to the goal ({' '.join(initial.message.split())}); "
                       "nothing to fly: plan longer (--iterations) or change the scenario")
    if not args.force:
        _check_replan_estimate(initial, settings, scenario.controller.horizon)
    show = not args.quiet and sys.stderr.isatty()
    t0, checked = time.perf_counter(), [args.force]
    with _step(f"flying {settings.episodes} episodes", args.quiet or show), _Stopper() as stopper, \
            _bar(show, total=settings.episodes, desc="episodes", unit="ep") as bar:
        def progress(done: int, total: int) -> bool:
            bar.update(done - bar.n)
            _mark_ready()
            elapsed = time.perf_counter() - t0
            if not checked[0] and done and elapsed >= PLAN_PROBE_S:
                checked[0] = True
                _check_episodes_estimate(total, done, done / elapsed)
            return stopper.stop

        res = fly(scenario, initial.options, initial, settings, trace=trace, progress=progress)
    _print_table([_run_row(res)])
    if res.kept_old_note():
        print(res.kept_old_note())
    if res.interrupted:
        print(f"ofdr: interrupted; {len(res.episodes)} of {settings.episodes} episodes finished"
              + ("; writing them" if args.out else " (nothing is written without --out)"), file=sys.stderr)
    if args.out:
        with _step(f"writing {args.out}{'' if args.no_figure else ' (drawing run.png and episode.gif)'}",
                   args.quiet):
            written = write_run(res, Path(args.out), figure=not args.no_figure, stride=args.gif_stride)
        for p in written:
            print(f"wrote {p}")
    return EXIT_INTERRUPTED if res.interrupted else 0
