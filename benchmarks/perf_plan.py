"""Where a plan's time goes inside the compiled code: ``perf`` samples named by numba function.

Run:  python benchmarks/perf_plan.py --scenario unicycle [--iterations 1200] [--seed 0] [--top 40]

numba's code lives in memory the JIT loaded, so ``perf`` cannot name it. This script plans once to
load (or compile) every kernel, then writes ``/tmp/perf-<pid>.map`` (the perf map format: start,
size, name per line) from the object code of every loaded numba function — each library's ELF
object read with ``nm -S``, placed at the address the JIT gave its entry symbol — and runs a second
plan with ``perf record`` attached to this process (started and stopped around the plan only,
through perf's control FIFO), then prints ``perf report``'s flat profile.

Needs ``perf`` and ``nm`` (binutils) on the PATH; Linux only. ``perf_event_paranoid`` must allow
attaching to one's own process (as root, or ``kernel.perf_event_paranoid <= 1``).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import tempfile
import time
from typing import Any

import ofdr
from ofdr.api import resolve_options
from ofdr.planning.planner import Planner

#: Object code of every numba library loaded since :func:`keep_object_code` (numba drops it).
_OBJECTS: list[tuple[Any, bytes]] = []


def keep_object_code() -> None:
    """Keep each numba code library's object code as it is loaded or compiled (call first)."""
    from numba.core import codegen

    orig: Any = codegen.CPUCodeLibrary._set_compiled_object

    def keep(self: Any, value: bytes) -> None:
        _OBJECTS.append((self, bytes(value)))
        orig(self, value)

    codegen.CPUCodeLibrary._set_compiled_object = keep  # type: ignore[method-assign]


def write_perf_map(path: str) -> int:
    """Write the perf map of every numba function kept by :func:`keep_object_code` to ``path``;
    returns the entries written."""
    rows: list[tuple[int, int, str]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, (lib, obj) in enumerate(_OBJECTS):
            f = os.path.join(tmp, f"{k}.o")
            with open(f, "wb") as fh:
                fh.write(obj)
            out = subprocess.run(["nm", "-S", "--defined-only", f], capture_output=True, text=True).stdout
            syms = []
            for line in out.splitlines():
                parts = line.split()
                if len(parts) == 4 and parts[2] in "tTwW":
                    syms.append((int(parts[0], 16), int(parts[1], 16), parts[3]))
            # The object's load address: the JIT's address of an exported symbol less its offset.
            # A symbol that several objects define resolves to one copy only, so the base most
            # of this object's exported symbols agree on is taken.
            bases: dict[int, int] = {}
            for value, _size, name in syms:
                addr = lib.codegen._engine.get_function_address(name) if name.startswith("_ZN") else 0
                if addr:
                    bases[addr - value] = bases.get(addr - value, 0) + 1
            base = max(bases, key=lambda b: bases[b]) if bases else None
            if base is None:
                continue
            rows += [(base + v, s, n) for v, s, n in syms if s > 0]
    if _OBJECTS:  # numba's runtime (reference counting) is JIT code of its own
        engine = _OBJECTS[0][0].codegen._engine
        for name in ("NRT_incref", "NRT_decref", "NRT_MemInfo_call_dtor"):
            addr = engine.get_function_address(name)
            if addr:
                rows.append((addr, 16, name))
    rows.sort()
    with open(path, "w") as fh:
        for a, s, n in rows:
            fh.write(f"{a:x} {s:x} {_short(n)}\n")
    return len(rows)


def _short(name: str) -> str:
    """A numba mangled name shortened to its module-qualified function name."""
    if not name.startswith("_ZN"):
        return name
    parts, i = [], 3
    while i < len(name) and name[i].isdigit():
        j = i
        while name[j].isdigit():
            j += 1
        n = int(name[i:j])
        parts.append(name[j:j + n])
        i = j + n
    return ".".join(p for p in parts if p) or name


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="unicycle")
    ap.add_argument("--estimator", default=None, choices=["ekf", "ukf"])
    ap.add_argument("--iterations", type=int, default=1200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3, help="plans recorded (seeds seed..seed+repeats-1)")
    ap.add_argument("--top", type=int, default=40)
    args = ap.parse_args()
    keep_object_code()
    try:
        scn = ofdr.scenarios.get(args.scenario)
    except ofdr.ScenarioError as e:
        ap.error(str(e))

    def plan(seed: int, iterations: int) -> Planner:
        kw = {} if args.estimator is None else {"estimator": args.estimator}
        pl = Planner(scn, resolve_options(scn, iterations=iterations, seed=seed, **kw), loop="compiled")
        pl.run()
        return pl

    plan(args.seed, 20)  # load every kernel
    for tool in ("perf", "nm"):
        if shutil.which(tool) is None:
            raise SystemExit(f"perf_plan: `{tool}` is not on the PATH (install linux-tools / binutils)")
    map_path = f"/tmp/perf-{os.getpid()}.map"
    n = write_perf_map(map_path)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            ctl, ack, data, log = (os.path.join(tmp, x) for x in ("ctl", "ack", "perf.data", "perf.log"))
            os.mkfifo(ctl)
            os.mkfifo(ack)
            with open(log, "w") as err:
                rec = subprocess.Popen(["perf", "record", "-F", "2000", "-g", "-o", data, "--control",
                                        f"fifo:{ctl},{ack}", "-D", "-1", "-p", str(os.getpid())],
                                       stdout=subprocess.DEVNULL, stderr=err)
            # perf opens the control FIFO once it runs; if it exits first (perf_event_paranoid, a
            # perf without --control), opening the FIFO would block for ever: poll instead.
            fd = -1
            deadline = time.monotonic() + 30.0
            while fd < 0:
                if rec.poll() is not None or time.monotonic() > deadline:
                    rec.kill()
                    with open(log) as fh:
                        raise SystemExit("perf_plan: perf record did not start: " + fh.read().strip()[-500:])
                try:
                    fd = os.open(ctl, os.O_WRONLY | os.O_NONBLOCK)
                except OSError:  # no reader yet
                    time.sleep(0.05)
            with os.fdopen(fd, "w") as c, open(ack) as a:
                c.write("enable\n")
                c.flush()
                a.readline()
                t0 = time.perf_counter()
                rates = []
                for s in range(args.repeats):
                    pl = plan(args.seed + s, args.iterations)
                    rates.append(args.iterations / pl.elapsed)
                wall = time.perf_counter() - t0
                c.write("disable\n")
                c.flush()
                a.readline()
            rec.terminate()
            rec.wait()
            print(f"# {args.scenario}: {n} numba symbols mapped; {args.repeats} plans of {args.iterations} "
                  f"iterations in {wall:.2f} s; it/s {', '.join(f'{r:.0f}' for r in rates)}")
            rep = subprocess.run(["perf", "report", "-i", data, "--no-children", "--stdio", "--sort",
                                  "symbol", "-g", "none", "--percent-limit", "0.3"],
                                 capture_output=True, text=True).stdout
            lines = [ln for ln in rep.splitlines() if ln.strip() and not ln.startswith("#")]
            print("\n".join(lines[:args.top]))
    finally:
        if os.path.exists(map_path):
            os.remove(map_path)


if __name__ == "__main__":
    main()
