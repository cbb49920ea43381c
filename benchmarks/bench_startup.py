"""Start-up cost: ``ofdr plan --iterations 1 --quiet --no-figure`` wall time and where it goes.

Run:  python benchmarks/bench_startup.py [--repeats 5]

Each measurement is a fresh process (warm disk caches, the compiled code already cached: run
``ofdr compile`` first). Printed, as medians (min..max): the wall time of ``import ofdr``,
``ofdr --help``, ``ofdr scenarios`` (none of which may import numba: checked) and ``ofdr plan
--iterations 1 --quiet --no-figure``; then the parts of the plan's start-up: ``import numba``,
``import ofdr``, and a det planner built with its kernel loaded from numba's cache (numba's first
cache load, which makes numba import ``scipy.linalg``).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

PROBE = r"""
import time, sys
t0 = time.perf_counter()
import numba
t1 = time.perf_counter()
import ofdr
t2 = time.perf_counter()
from ofdr.options import PlannerOptions
from ofdr.planning.planner import Planner
Planner(ofdr.scenarios.get("paper"), PlannerOptions(mode="det", iterations=1), loop="python")
t3 = time.perf_counter()
print(t1 - t0, t2 - t1, t3 - t2, "scipy.linalg" in sys.modules)
"""

#: Runs the CLI (``sys.argv[1:]``) and fails if it imported numba.
NO_NUMBA = r"""
import contextlib, io, sys
from ofdr.cli import main
with contextlib.redirect_stdout(io.StringIO()):
    try:
        main(sys.argv[1:])
    except SystemExit:
        pass
assert "numba" not in sys.modules, "numba was imported"
"""

COMMANDS = {
    "import ofdr": [sys.executable, "-c", "import ofdr, sys; assert 'numba' not in sys.modules"],
    "ofdr --help": [sys.executable, "-c", NO_NUMBA, "--help"],
    "ofdr scenarios": [sys.executable, "-c", NO_NUMBA, "scenarios"],
    "ofdr plan --iterations 1 --quiet --no-figure": [sys.executable, "-m", "ofdr", "plan", "--iterations",
                                                     "1", "--quiet", "--no-figure"],
}


def _wall(cmd: list[str]) -> float:
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd[1:3])}: failed:\n{proc.stderr}")
    return wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    walls: dict[str, list[float]] = {k: [] for k in COMMANDS}
    parts = []
    for _ in range(args.repeats):
        for name, cmd in COMMANDS.items():
            walls[name].append(_wall(cmd))
        out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, check=True)
        a, b, c, linalg = out.stdout.split()
        parts.append((float(a), float(b), float(c), linalg == "True"))
    med = statistics.median
    for name, w in walls.items():
        print(f"{name}: median {med(w):.3f} s wall ({min(w):.3f}..{max(w):.3f})")
    print(f"  import numba {med(p[0] for p in parts):.3f} s; import ofdr (numba already imported) "
          f"{med(p[1] for p in parts):.3f} s; a det planner with its kernel loaded from numba's "
          f"cache {med(p[2] for p in parts):.3f} s (scipy.linalg imported: {parts[0][3]})")


if __name__ == "__main__":
    main()
