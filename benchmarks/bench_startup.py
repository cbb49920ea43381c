"""Start-up cost: ``ofdr plan --iterations 1 --quiet --no-figure`` wall time and where it goes.

Run:  python benchmarks/bench_startup.py [--repeats 5]

Each measurement is a fresh process (warm disk caches, the compiled code already cached). Printed:
the median wall time of the command, of ``import ofdr``, of ``import numba``, and of numba's first
cache load (the face-check kernel's warm-up, which makes numba import ``scipy.linalg``).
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
print(t1 - t0, t2 - t0, t3 - t2, "scipy.linalg" in sys.modules)
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    cmd = [sys.executable, "-m", "ofdr", "plan", "--iterations", "1", "--quiet", "--no-figure"]
    walls, parts = [], []
    for _ in range(args.repeats):
        t = time.perf_counter()
        subprocess.run(cmd, capture_output=True, check=False)
        walls.append(time.perf_counter() - t)
        out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, check=True)
        a, b, c, linalg = out.stdout.split()
        parts.append((float(a), float(b), float(c), linalg == "True"))
    med = statistics.median
    print(f"ofdr plan --iterations 1 --quiet --no-figure: median {med(walls):.3f} s wall "
          f"({min(walls):.3f}..{max(walls):.3f})")
    print(f"  import numba {med(p[0] for p in parts):.3f} s; import ofdr (with numba) "
          f"{med(p[1] for p in parts):.3f} s; a det planner with its kernel loaded from numba's "
          f"cache {med(p[2] for p in parts):.3f} s (scipy.linalg imported: {parts[0][3]})")


if __name__ == "__main__":
    main()
