"""Write the built-in office floor as a ROS map_server map: ``office.pgm`` (P5) and ``office.yaml``.

Usage::

    python scripts/make_office_map.py [--out DIR] [--resolution 0.05]

Both files are written atomically (a temporary file, then ``os.replace``). Reading them back with
:func:`ofdr.problem.maps.read_map_yaml` gives exactly :func:`ofdr.problem.maps.office_grid`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ofdr.errors import ScenarioError
from ofdr.problem.maps import grid_rectangles, office_grid, write_map_yaml

#: ``examples/maps`` of the repository this script lives in.
DEFAULT_OUT = Path(__file__).resolve().parent.parent / "examples" / "maps"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT,
                        help="directory to write office.pgm and office.yaml into (default: %(default)s)")
    parser.add_argument("--resolution", type=float, default=0.05, help="metres per cell (default: 0.05)")
    args = parser.parse_args(argv)
    try:
        grid = office_grid(args.resolution)
        args.out.mkdir(parents=True, exist_ok=True)
        path = write_map_yaml(grid, args.out / "office.yaml")
    except (ScenarioError, OSError) as e:
        print(f"make_office_map: {e}", file=sys.stderr)
        return 1
    h, w = grid.shape
    print(f"wrote {path} and {path.with_suffix('.pgm').name}: {w} x {h} cells at {grid.resolution} m, "
          f"{len(grid_rectangles(grid))} rectangles")
    return 0


if __name__ == "__main__":
    sys.exit(main())
