"""Same results as before the restructure: every golden case re-planned and compared.

``tests/golden/plans.json`` was written by ``tests/golden/make_golden.py`` on the code before the
restructure (issue 8). Trees must be identical (node count and parent array exactly, costs to
1e-12), and so must the best paths.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

GOLDEN = Path(__file__).parent / "golden"
sys.path.insert(0, str(GOLDEN))
import make_golden  # noqa: E402
import make_golden_nonlinear  # noqa: E402

from ofdr.risk._jit import HAVE_NUMBA  # noqa: E402

RECORDS = json.loads((GOLDEN / "plans.json").read_text())
#: Nonlinear robots (unicycle, car, flytrap; EKF and UKF), recorded on 989679d before the loop
#: redesign of issue 19, when only the Python loop planned them.
NONLINEAR = json.loads((GOLDEN / "plans_nonlinear.json").read_text())


def _id(rec: dict) -> str:
    c = rec["case"]
    return "-".join(str(c.get(k, "")) for k in ("scenario", "mode", "risk_allocation", "risk_bound", "seed"))


def test_golden_covers_the_judged_cases():
    assert len(RECORDS) == len(make_golden.cases()) == 36
    assert [r["case"] for r in RECORDS] == make_golden.cases()


def test_nonlinear_golden_covers_its_cases():
    assert [r["case"] for r in NONLINEAR] == make_golden_nonlinear.cases()
    assert {r["case"]["scenario"] for r in NONLINEAR} == {"unicycle", "car", "flytrap"}


def _nl_id(rec: dict) -> str:
    c = rec["case"]
    return f"{c['scenario']}-{c['estimator']}-{c['seed']}"


@pytest.mark.skipif(not HAVE_NUMBA, reason="nonlinear kernels as plain Python: minutes per case")
@pytest.mark.parametrize("rec", NONLINEAR, ids=_nl_id)
def test_nonlinear_same_tree_and_path(rec):
    test_same_tree_and_path(rec)


# The polytope bound runs the Python loop (no compiled polytope check): seconds per case.
@pytest.mark.parametrize("rec", [pytest.param(r, id=_id(r), marks=pytest.mark.slow)
                                 if r["case"].get("risk_bound") == "polytope" else pytest.param(r, id=_id(r))
                                 for r in RECORDS])
def test_same_tree_and_path(rec):
    got = make_golden.record(rec["case"])
    assert got["n_nodes"] == rec["n_nodes"]
    assert got["parent_sha256"] == rec["parent_sha256"]
    assert got["cost_sum"] == pytest.approx(rec["cost_sum"], rel=1e-12)
    assert got["terminal_mean_sum"] == pytest.approx(rec["terminal_mean_sum"], rel=1e-10, abs=1e-10)
    assert got["goal_reached"] == rec["goal_reached"]
    if rec["path"] is None:
        assert got["path"] is None
        return
    assert got["path"]["nodes"] == rec["path"]["nodes"]
    assert got["path"]["cost"] == pytest.approx(rec["path"]["cost"], rel=1e-12)
    np.testing.assert_allclose(got["path"]["node_means"], rec["path"]["node_means"], rtol=0, atol=1e-10)
    assert got["path"]["mean_sum"] == pytest.approx(rec["path"]["mean_sum"], rel=1e-10, abs=1e-10)


def test_fingerprint_detects_a_change():
    """The comparison can fail: a different seed gives a different fingerprint."""
    case = dict(RECORDS[0]["case"], seed=7)
    got = make_golden.record(case)
    assert got["parent_sha256"] != RECORDS[0]["parent_sha256"] or got["cost_sum"] != RECORDS[0]["cost_sum"]


NUMPY_CASES = [r for r in RECORDS if r["case"]["seed"] == 0 and r["case"].get("risk_bound") != "polytope"]


@pytest.mark.parametrize("rec", NUMPY_CASES, ids=_id)
def test_numpy_reference_gives_the_same_tree(rec):
    """The numpy edge check (the fallback without numba) reproduces the golden trees too."""
    got = make_golden.record(dict(rec["case"], kernel="numpy"))
    assert got["n_nodes"] == rec["n_nodes"] and got["parent_sha256"] == rec["parent_sha256"]
    assert got["cost_sum"] == pytest.approx(rec["cost_sum"], rel=1e-12)
