"""The command line's parser: every command and its flags (:func:`build_parser`), one-line usage
errors, and the checks of path arguments before any work."""

from __future__ import annotations

import argparse
import difflib
import re
from typing import Any

from ofdr import __version__
from ofdr.cli.compile import cmd_compile
from ofdr.cli.flags import OPTION_FLAGS, _dropout, _integer, _number_or_none, _seconds
from ofdr.cli.plan import DEFAULT_MODES, cmd_compare, cmd_plan
from ofdr.cli.run import cmd_run
from ofdr.cli.scenarios import cmd_scenarios
from ofdr.cli.sweep import cmd_sweep
from ofdr.cli.validate import DEFAULT_FAMILIES, DEFAULT_SAMPLES, cmd_validate
from ofdr.errors import OptionError
from ofdr.options import choices
from ofdr.problem.scenario import ROOT_BELIEFS
from ofdr.risk.bounds import ALLOCATIONS, BOUNDS

FORCE_PLAN_HELP = ("plan (and fly) however long it is estimated to take (without it, iterations or "
                   "episodes estimated over an hour from the first second's rate are refused)")


class _UsageError(Exception):
    """A command-line mistake found by argparse, already worded as ``<field>: <problem>``."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``<field>: <what is wrong>`` and where to find help.

    Options are never abbreviated (``--mode`` is not ``--modes``), and a value that starts with a
    minus and a digit (``-1``, ``-1:2``, ``-.5``) is a value, not an option (no flag looks like one).
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs["allow_abbrev"] = False
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = re.compile(r"^-\.?\d")

    def error(self, message: str) -> None:  # type: ignore[override]
        raise _UsageError(_reword(message, self.prog))


def _reword(message: str, prog: str) -> str:
    help_hint = f"see `{prog} --help`"
    if message.startswith("the following arguments are required:"):
        names = message.split(":", 1)[1].strip()
        if names == "command":
            return (f"command: missing; give one of plan, compare, validate, run, sweep, scenarios, "
                    f"compile ({help_hint})")
        return f"{names}: missing ({help_hint})"
    if message.startswith("argument "):
        field, _, rest = message[len("argument "):].partition(": ")
        field = field.split("/")[-1]
        return f"{field}: {rest} ({help_hint})"
    return f"{message} ({help_hint})"


def _unknown_arguments(extra: list[str], parser: argparse.ArgumentParser) -> str:
    first = extra[0]
    known = [s for a in parser._actions for s in a.option_strings]
    if first.startswith("-"):
        close = difflib.get_close_matches(first.split("=")[0], known, n=1)
        hint = f"did you mean {close[0]}? " if close else ""
        return f"{first}: unknown option of `{parser.prog}` ({hint}see `{parser.prog} --help`)"
    return f"{first}: unexpected argument of `{parser.prog}` (see `{parser.prog} --help`)"


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(
        prog="ofdr",
        description="OFDR-RRT*: risk-bounded motion planning with output feedback and "
        "distributionally robust chance constraints.",
    )
    ap.add_argument("--version", action="version", version=f"ofdr {__version__}")
    sub = ap.add_subparsers(dest="command", required=True, metavar="command")

    def quiet(p: argparse.ArgumentParser) -> None:
        p.add_argument("--quiet", action="store_true", help="no progress bar")

    def samples_arg(text: str) -> int:
        from ofdr.montecarlo.validate import parse_samples  # lazy: start-up time (the Monte Carlo check)

        try:
            return parse_samples(text)
        except OptionError as err:
            raise argparse.ArgumentTypeError(str(err).removeprefix("--samples: ")) from None

    def validation_flags(p: argparse.ArgumentParser, seed_flags: tuple[str, ...]) -> None:
        p.add_argument("--samples", type=samples_arg, default=None,
                       help=f"rollouts per noise family, e.g. 20000 or 2e4 (default {DEFAULT_SAMPLES}); "
                       "a run estimated over an hour is refused without --force")
        p.add_argument("--force", action="store_true",
                       help="run however long it is estimated to take (without it, a Monte Carlo check, "
                       "or a plan, estimated over an hour is refused)")
        p.add_argument("--noise", "--families", dest="noise", default=None,
                       help="comma-separated families: gaussian, uniform, laplace, student-t[:nu], "
                       "sparse[:p], worst-case[:union|obstacle] (worst-case: the union attack on a "
                       f"union plan, the single-obstacle attack otherwise) (default {DEFAULT_FAMILIES})")
        p.add_argument(*seed_flags, dest="validate_seed", type=_integer, default=None,
                       help="seed of the Monte Carlo draws (noise and initial states), not the "
                       "planner's seed (default 0)")

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--scenario", default="paper",
                       help="built-in name (see `ofdr scenarios`) or TOML file (default paper)")
        p.add_argument("--root", choices=list(ROOT_BELIEFS), default=None,
                       help="root belief: measured (prior conditioned on y0), prior, or stationary "
                       "(the robot waited at the start with its filter running); default: the "
                       "scenario's")
        for flag, kw in OPTION_FLAGS:
            p.add_argument(flag, **kw)
        quiet(p)
        p.add_argument("--no-figure", action="store_true", help="do not draw figures")

    p = sub.add_parser("plan", help="plan one tree and its best path")
    common(p)
    p.add_argument("--mode", default=None, choices=list(choices("mode")),
                   help="risk check: distributionally robust, Gaussian, deterministic (default dr)")
    p.add_argument("--out", help="directory for result.json, tree.npz and plan.png")
    p.add_argument("--force", action="store_true", help=FORCE_PLAN_HELP)
    p.add_argument("--require-certified", action="store_true",
                   help="exit status 3 (after writing --out) when no path was found or a nonlinear "
                   "robot's calibrated beliefs are not certified, for scripts (default: 0 either way)")
    p.set_defaults(func=cmd_plan)

    p = sub.add_parser("compare", help="plan det, cc, dr (and dr/per-obstacle) with the same seed")
    common(p)
    p.add_argument("--modes", default=None,
                   help="comma-separated planners, each mode[/bound][/allocation]: mode det|cc|dr, "
                   f"bound {'|'.join(BOUNDS)}, allocation {'|'.join(ALLOCATIONS)} (e.g. "
                   f"det,cc,dr/polytope,dr/per-obstacle; default {DEFAULT_MODES}: the paper's three "
                   "and DR with alpha per obstacle, as the authors' code)")
    p.add_argument("--out", help="directory for compare.png, compare.json and one result per mode")
    p.add_argument("--figure", default=None,
                   help="figure path, .png, .svg or .pdf (default compare.png, or DIR/compare.png "
                   "with --out)")
    p.add_argument("--validate", action="store_true",
                   help="Monte Carlo check of every path found (see `ofdr validate`)")
    validation_flags(p, ("--validate-seed",))
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("validate", help="Monte Carlo check of a plan's risk under several noises")
    p.add_argument("result", help="result.json (or the directory holding it) from `ofdr plan --out`")
    validation_flags(p, ("--seed", "--validate-seed"))
    quiet(p)
    p.add_argument("--between", type=_integer, default=0, metavar="S",
                   help="also check S-1 instants between every two samples (S in 2..64; the motion "
                   "between samples as the model reads it: a held input, the step's noise at its end); "
                   "reported per family as between_steps (default 0: sample times only)")
    p.add_argument("--out", help="directory for validate.json and validate.png")
    p.add_argument("--no-figure", action="store_true", help="do not draw the figure")
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("run", help="fly the plan in closed loop many times, replanning from the "
                       "current belief")
    p.add_argument("--scenario", default="crossing",
                   help="built-in name or TOML file; a file's [run] table gives defaults for the run "
                   "settings below (default crossing)")
    p.add_argument("--root", choices=list(ROOT_BELIEFS), default=None,
                   help="root belief of the initial plan (default: the scenario's)")
    p.add_argument("--mode", default=None, choices=list(choices("mode")), help="risk check (default dr)")
    for flag, kw in OPTION_FLAGS:
        if flag != "--seed":
            p.add_argument(flag, **kw)
    p.add_argument("--plan-seed", type=_integer, default=None,
                   help="seed of the initial plan's sampling (the planner's seed; default 0)")
    p.add_argument("--episodes", type=_integer, default=None, help="episodes to fly (default 100)")
    p.add_argument("--replan", default=None, metavar="never|edge|every:K",
                   help="never: fly the initial plan; edge: replan from the current belief at every "
                   "node of the plan (every T steps); every:K: every K steps (default never)")
    p.add_argument("--replan-budget", type=_number_or_none, default=None, metavar="S",
                   help="seconds of planning per replan, or none (default none: only "
                   "--replan-iterations; a time budget makes runs machine-dependent)")
    p.add_argument("--replan-iterations", type=_integer, default=None, metavar="N",
                   help="iterations per replan (default: --iterations)")
    p.add_argument("--noise", default=None,
                   help="noise family of the true world with the modelled moments: gaussian, uniform, "
                   "laplace, student-t[:nu], sparse[:p], worst-case[:union|obstacle] (the initial "
                   "plan's attack), or none (default gaussian)")
    p.add_argument("--seed", type=_integer, default=None,
                   help="seed of the episodes' worlds and of the replans, not the initial plan's "
                   "planner seed (--plan-seed) (default 0)")
    p.add_argument("--obstacle-velocity-error", type=float, default=None, metavar="E",
                   help="moving obstacles' true velocity is off by E times their prior mean velocity "
                   "(0.3: 30%% faster; default 0)")
    p.add_argument("--dropout", type=_dropout, default=None, metavar="T0:T1",
                   help="no measurement reaches the filter between T0 and T1 seconds (default none)")
    p.add_argument("--max-steps", type=_integer, default=None,
                   help="stop an episode after this many steps (default 4 x the plan's + 10 T)")
    p.add_argument("--animate-episode", type=_integer, default=0, metavar="I",
                   help="episode drawn in episode.gif (default 0)")
    p.add_argument("--gif-stride", type=_integer, default=None, metavar="K",
                   help="draw every K-th step in episode.gif (default: at most 150 frames)")
    quiet(p)
    p.add_argument("--no-figure", action="store_true", help="no run.png and no episode.gif")
    p.add_argument("--out", help="directory for run.json, run.png and episode.gif")
    p.add_argument("--force", action="store_true", help=FORCE_PLAN_HELP)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("sweep", help="a campaign of plans and Monte Carlo checks from a spec file, on Dask")
    p.add_argument("spec", help="sweep spec (TOML, see docs/sweep.md)")
    p.add_argument("--out", required=True,
                   help="directory for runs.parquet, summary.csv, summary.png, benchmark.db, sweep.json; "
                   "finished runs found there are not redone")
    p.add_argument("--workers", type=_integer, default=None,
                   help="local Dask worker processes (default: one per core; 0: run in this process)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="use the running Dask cluster at ADDRESS (tcp://host:8786) instead of local workers")
    p.add_argument("--connect-timeout", type=_seconds, default=10.0, metavar="S",
                   help="seconds to wait for --scheduler (default 10)")
    p.add_argument("--force", action="store_true",
                   help="--out holds results of another spec: keep the runs both specs share, drop the "
                   "rest; also: run a campaign estimated over a day, or more workers than 4 per core")
    p.add_argument("--retry-failed", action="store_true",
                   help="run again the runs recorded as failed (by default a failed run is finished)")
    p.add_argument("--no-figure", action="store_true", help="do not draw summary.png")
    quiet(p)
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("scenarios", help="list the built-in scenarios")
    p.add_argument("--dump", metavar="NAME", help="print a scenario as TOML (a template to edit)")
    quiet(p)
    p.set_defaults(func=cmd_scenarios)

    p = sub.add_parser("compile", help="build the compiled (numba) kernels now, with progress, "
                       "instead of on first use",
                       description="Build numba's compiled kernels part by part, each kept in numba's "
                       "on-disk cache as it finishes: an interrupted build resumes where it stopped; a "
                       "part already cached is skipped.")
    p.add_argument("parts", nargs="*", metavar="PART",
                   help="checks, linear, nonlinear-ekf, nonlinear-ukf, nonlinear-loop-ekf, "
                   "nonlinear-loop-ukf, montecarlo, or all, paper (the linear robot's parts), ekf / "
                   "ukf (a nonlinear robot's parts for that estimator), nonlinear / nonlinear-loop "
                   "(both estimators'), unicycle (every nonlinear part); the parts they need are added "
                   "(default: all)")
    p.add_argument("--list", action="store_true",
                   help="list the parts, whether each is cached and its measured build time; build nothing")
    p.add_argument("--quiet", action="store_true", help="only the final line")
    p.set_defaults(func=cmd_compile)
    ap.subparsers = sub  # type: ignore[attr-defined]
    return ap


#: Path arguments: destination -> how the message names it.
_PATH_ARGS = {"scenario": "--scenario", "result": "RESULT", "spec": "SPEC", "out": "--out",
              "figure": "--figure"}


def _check_paths(args: argparse.Namespace) -> None:
    """An empty path (an unset shell variable) is refused before any work, naming its argument."""
    for dest, name in _PATH_ARGS.items():
        value = getattr(args, dest, None)
        if value is not None and not str(value).strip():
            what = ("a built-in name or a .toml file" if dest == "scenario" else
                    "a directory" if dest == "out" else "a file name" if dest == "figure" else "a path")
            raise OptionError(f"{name}: empty path (an unset variable?); give {what}")
