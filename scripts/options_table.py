"""Regenerate the options tables of ``docs/options.md`` and ``README.md`` from the options table
(``src/ofdr/options.py``); ``tests/test_options_table.py`` fails until they are current.

Usage::

    python scripts/options_table.py          # rewrite both files in place (atomically)
    python scripts/options_table.py --check  # exit 1 if either is out of date
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

from ofdr.options import with_options_tables

ROOT = Path(__file__).resolve().parents[1]
#: file -> (the full table?, prefix of its relative links)
TABLES = {ROOT / "docs" / "options.md": (True, ""), ROOT / "README.md": (False, "docs/")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only report files that are out of date")
    args = ap.parse_args(argv)
    stale = []
    for path, (full, prefix) in TABLES.items():
        old = path.read_text()
        new = with_options_tables(old, full, prefix)
        if new == old:
            continue
        stale.append(path)
        if not args.check:
            with tempfile.NamedTemporaryFile("w", dir=path.parent, delete=False, suffix=".tmp") as f:
                f.write(new)
            os.replace(f.name, path)
    for path in stale:
        print(f"{path.relative_to(ROOT)}: {'out of date' if args.check else 'rewritten'}")
    return 1 if (stale and args.check) else 0


if __name__ == "__main__":
    sys.exit(main())
