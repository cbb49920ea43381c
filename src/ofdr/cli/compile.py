"""``ofdr compile``: numba's compiled kernels built part by part now, with progress, instead of on first
use."""

from __future__ import annotations

import argparse
import sys

from ofdr.cli.common import _mark_ready
from ofdr.cli.tables import _print_table
from ofdr.compile import PartResult, cache_dir, compile_parts, measured_text, select, unavailable
from ofdr.errors import OptionError


def cmd_compile(args: argparse.Namespace) -> int:
    parts = select(args.parts)
    why = unavailable()
    if args.list:
        _print_table([{"part": p.key, "kernels": p.title,
                       "state": "-" if why else ("cached" if p.cached() else "not built"),
                       "first build": measured_text([p.key]).split(": ", 1)[1],
                       "used by": p.used_by} for p in parts])
        if why:
            print(f"ofdr: note: {why}: nothing to compile", file=sys.stderr)
        return 0
    if why is not None:
        raise OptionError(f"compile: {why}; ofdr runs without compiled code (the same results, slower)")
    current: list[PartResult] = []
    done: list[PartResult] = []

    def progress(i: int, n: int, res: PartResult) -> None:
        p = res.part
        if res.status == "running":
            current[:] = [res]
            if not args.quiet:
                print(f"ofdr compile: [{i}/{n}] {p.title}: compiling ({measured_text([p.key])})",
                      file=sys.stderr, flush=True)
            return
        done.append(res)
        current.clear()
        if not args.quiet:
            state = "cached already" if res.status == "cached" else f"done in {res.seconds:.1f} s"
            print(f"ofdr compile: [{i}/{n}] {p.title}: {state}", file=sys.stderr, flush=True)

    if not args.quiet:
        where = cache_dir()
        print(f"ofdr compile: {len(parts)} part{'s' if len(parts) > 1 else ''}, each kept in numba's "
              f"cache as it finishes{f' ({where})' if where else ''}", file=sys.stderr, flush=True)
    try:
        # Ready once a build runs: a Ctrl-C from then on stops it (tests wait for this).
        results = compile_parts([p.key for p in parts], progress=progress, started=_mark_ready)
    except KeyboardInterrupt:
        where = f"while compiling the {current[0].part.title}" if current else "between parts"
        print(f"ofdr compile: interrupted {where}; kept: {len(done)} finished part"
              f"{'' if len(done) == 1 else 's'} and what of the next one was compiled; "
              "`ofdr compile` again resumes", file=sys.stderr)
        return 130
    except RuntimeError as err:  # a part failed to build: its output, then one line
        first, _, rest = str(err).partition("\n")
        if rest:
            print(rest, file=sys.stderr)
        print(f"ofdr: error: compile: {first}", file=sys.stderr)
        return 1
    built = [r for r in results if r.status == "compiled"]
    print(f"ofdr compile: {len(built)} part{'' if len(built) == 1 else 's'} compiled"
          + (f" in {sum(r.seconds for r in built):.1f} s" if built else "")
          + f", {len(results) - len(built)} cached already")
    return 0
