"""Write ``plans_nonlinear.json``: the golden record of nonlinear robots' trees (issue 19).

Run from the repository root with ``python tests/golden/make_golden_nonlinear.py``. It was run once
on 989679d (the Python loop was the only one for nonlinear robots then), before the planner loop
was redesigned; ``tests/test_golden.py`` re-plans every case and compares, as for the linear cases
of ``make_golden.py`` (same fingerprint).
"""

from __future__ import annotations

import json
from pathlib import Path

from make_golden import record

ITERATIONS = 300
CASES_BY_SCENARIO = {
    "unicycle": ({"estimator": "ekf"}, {"estimator": "ukf"}),
    "car": ({"estimator": "ekf"}, {"estimator": "ukf"}),
    "flytrap": ({"estimator": "ekf"},),
}
SEEDS = (0, 1)


def cases() -> list[dict]:
    return [
        {"scenario": sc, "seed": seed, "iterations": ITERATIONS, **extra}
        for sc, extras in CASES_BY_SCENARIO.items() for extra in extras for seed in SEEDS
    ]


if __name__ == "__main__":
    recs = [record(c) for c in cases()]
    path = Path(__file__).with_name("plans_nonlinear.json")
    path.write_text(json.dumps(recs, indent=1) + "\n")
    print(f"wrote {len(recs)} cases to {path}")
