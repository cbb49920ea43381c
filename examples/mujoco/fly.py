"""Plan with ofdr, then fly the plan's controller on a MuJoCo differential-drive robot.

Run (from a fresh install with ``pip install 'ofdr[mujoco]'``)::

    python examples/mujoco/fly.py [--scenario paper|unicycle|unicycle-heading] [--episodes 20]
        [--seed 0] [--iterations N] [--plan-seed S] [--plan DIR] [--disturbance force|input|none]

It plans (``ofdr.plan``; or loads ``--plan DIR``, a ``result.json`` or its run directory), builds
the MuJoCo world of the plan's map (``diffdrive.py``), flies ``--episodes`` episodes with the
plan's controller (:class:`ofdr.controller.Controller`) closing the loop through MuJoCo's sensors,
and prints, beside the same episodes flown in ofdr's own model of the robot (same noise, same
controller: the "model twin"), the goal rate, the largest per-step probability of being inside an
obstacle (with a 95 % Wilson interval, against the plan's α), the rate of episodes ever inside,
the tracking error against the planned mean and how often the controller's monitor said the
robot was off its plan. ``--save-xml FILE`` writes the world's MJCF (open it in MuJoCo's viewer:
``python -m mujoco.viewer --mjcf FILE``).
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path
from typing import Any, NoReturn

#: Scenarios the bridge flies (``unicycle-heading``: ``unicycle`` with a heading sensor too).
SCENARIOS = ("paper", "unicycle", "unicycle-heading")


def _error(msg: str) -> int:
    print(f"fly.py: error: {msg}", file=sys.stderr)
    return 2


def _count(text: str) -> int:
    """A positive whole number (``20``, ``1e3``, ``1_000``)."""
    try:
        v = float(text.replace("_", ""))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if not v.is_integer() or v < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative whole number, got {text!r}")
    return int(v)


class _Parser(argparse.ArgumentParser):
    """argparse with ofdr's error style: one line, exit status 2 (no usage block)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"fly.py: error: {message}\n")


def parser() -> argparse.ArgumentParser:
    """The command line (see the module docstring)."""
    ap = _Parser(prog="fly.py", description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", choices=SCENARIOS, default="paper",
                    help="the robot and map to plan for (default: paper)")
    ap.add_argument("--plan", metavar="DIR", help="fly this plan (a result.json or its run directory) "
                    "instead of planning; --scenario, --iterations and --plan-seed are then unused")
    ap.add_argument("--episodes", type=_count, default=20, help="episodes to fly (default 20)")
    ap.add_argument("--seed", type=_count, default=0, help="the episodes' seed (default 0): episode i "
                    "draws from SeedSequence(seed, spawn_key=(i,))")
    ap.add_argument("--iterations", type=_count, default=None,
                    help="planner iterations (default: the scenario's, 1200)")
    ap.add_argument("--plan-seed", type=_count, default=0, help="the planner's seed (default 0)")
    ap.add_argument("--disturbance", choices=("force", "input", "none"), default="force",
                    help="how the modelled process noise enters MuJoCo (default force; see diffdrive.py)")
    ap.add_argument("--save-xml", metavar="FILE", help="write the world's MJCF to FILE")
    ap.add_argument("--no-twin", action="store_true", help="do not fly the model twin")
    return ap


def main(argv: list[str] | None = None) -> int:
    """Run the command; returns the exit status (2: a one-line error on stderr)."""
    args = parser().parse_args(argv)
    try:
        import mujoco  # noqa: F401  (the check; the bridge imports it where it is used)
    except ImportError:
        return _error("MuJoCo is not installed: pip install 'ofdr[mujoco]'")
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import diffdrive as dd

    import ofdr
    from ofdr.controller import Controller

    if args.episodes < 1:
        return _error("--episodes: must be at least 1")
    try:
        t0 = time.perf_counter()
        if args.plan is not None:
            ctrl = Controller.from_plan(args.plan)
            what = f"plan {args.plan}"
        else:
            sc = dd.scenario(args.scenario)
            opts: dict[str, Any] = {"seed": args.plan_seed}
            if args.iterations is not None:
                opts["iterations"] = args.iterations
            res = ofdr.plan(sc, **opts)
            if res.path is None:
                return _error(f"the plan reached no goal ({res.message}); try more --iterations or "
                              "another --plan-seed")
            ctrl = Controller.from_plan(res)
            what = (f"{args.scenario}, plan seed {args.plan_seed}, {res.stats['iterations']} iterations "
                    f"({time.perf_counter() - t0:.1f} s)")
        plan = ctrl.plan
        world = dd.build_world(plan)
        if args.save_xml:
            Path(args.save_xml).write_text(dd.world_spec(plan, world.hw).to_xml())
        t1 = time.perf_counter()
        eps = dd.fly(world, ctrl, args.seed, args.episodes, disturbance=args.disturbance)
        fly_s = time.perf_counter() - t1
        twin = None if args.no_twin else [dd.fly_model_episode(plan, ctrl, args.seed, i)
                                          for i in range(args.episodes)]
    except (ofdr.OfdrError, dd.BridgeError, OSError) as err:
        return _error(str(err).splitlines()[0])
    print(f"ofdr on MuJoCo: {what}")
    print(f"plan: {plan.mode}, alpha {plan.alpha:g}, {plan.steps} steps of {plan.dt:g} s, cost "
          f"{plan.cost:.2f} m, max planned step risk {plan.risk.max():.4f}; robot: {world.kind}")
    print(f"episodes: {args.episodes}, seed {args.seed}, disturbance {args.disturbance}, gaussian noise; "
          f"MuJoCo {fly_s / args.episodes:.2f} s per episode")
    print(table(plan, eps, twin))
    cmd = ["python", "examples/mujoco/fly.py", *(sys.argv[1:] if argv is None else argv)]
    print(f"reproduce: {shlex.join(cmd)}")
    return 0


def table(plan: Any, eps: list[Any], twin: list[Any] | None) -> str:
    """The summary rows of the MuJoCo episodes, and of the model twin's beside them."""
    import diffdrive as dd

    cols = [dd.summarise(plan, eps).rows()]
    heads = ["MuJoCo"]
    if twin is not None:
        cols.append(dd.summarise(plan, twin).rows())
        heads.append("ofdr's model, same noise")
    w0 = max(len(label) for label, _ in cols[0])
    w1 = max(len(v) for _, v in cols[0])
    lines = [f"{'':{w0}}  {heads[0]:{w1}}  {heads[1] if len(heads) > 1 else ''}".rstrip()]
    for i, (label, value) in enumerate(cols[0]):
        other = cols[1][i][1] if len(cols) > 1 else ""
        lines.append(f"{label:{w0}}  {value:{w1}}  {other}".rstrip())
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
