"""Running sweeps: records, failures, resuming, the summary and the Planner Arena database.

Serial sweeps (``workers=0``) here; the Dask cluster and SIGKILL tests are in test_sweep_dask.py.
"""

from __future__ import annotations

import csv
import math
import re
import sqlite3
import statistics
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

import ofdr
from ofdr.cli import main
from ofdr.sweep.benchmark_db import column_name
from ofdr.sweep.spec import SweepError

SPEC = """
[sweep]
name = "small"
scenarios = ["paper"]
modes = ["det", "dr/per-obstacle"]
alpha = [0.05, 0.1]
seeds = 3
iterations = 150
[sweep.validate]
samples = 300
noise = ["gaussian", "worst-case"]
seed = 3
"""
FAMILIES = ["gaussian", "worst-case"]


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    """One serial sweep shared by the read-only tests below."""
    d = tmp_path_factory.mktemp("serial")
    (d / "spec.toml").write_text(SPEC)
    res = ofdr.sweep(d / "spec.toml", out=d / "out", workers=0)
    return d, res


def wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The Wilson score interval, written out (independent of ofdr's)."""
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (0.0 if k == 0 else centre - half), (1.0 if k == n else centre + half)


def test_one_typed_record_per_run(serial):
    d, res = serial
    tab = pq.read_table(d / "out" / "runs.parquet")
    assert tab.num_rows == len(res.spec.runs) == 12
    assert tab.column("index").to_pylist() == list(range(12))  # grid order
    types = {f.name: str(f.type) for f in tab.schema}
    assert types["alpha"] == "double" and types["seed"] == "uint64" and types["goal_reached"] == "bool"
    assert types["gaussian.worst_violation"] == "double" and types["worst-case.worst_step"] == "int64"
    assert types["started"] == "timestamp[us, tz=UTC]"
    rows = tab.to_pylist()
    assert {r["status"] for r in rows} == {"ok"}
    det = [r for r in rows if r["mode"] == "det"]
    # det at 150 iterations: seed 1 misses the goal, the others reach it (a mix the summary must count)
    assert [r["goal_reached"] for r in det] == [True, False, True] * 2
    for r in rows:
        validated = r["goal_reached"]
        assert (r["gaussian.worst_violation"] is not None) == validated
        assert (r["validate_s"] is not None) == validated
        assert (r["cost"] is None) == (not validated)
        assert r["command"].startswith("ofdr plan --scenario paper --mode ")
        assert f"--seed {r['seed']}" in r["command"]
        assert f"--seed {r['validate_seed']}" in r["validate_command"]
    assert not list((d / "out" / "parts").iterdir())  # consolidated


def test_summary_numbers_recomputed_from_the_records(serial):
    d, res = serial
    rows = pq.read_table(d / "out" / "runs.parquet").to_pylist()
    with open(d / "out" / "summary.csv", newline="") as f:
        summary = list(csv.DictReader(f))
    assert len(summary) == 4
    for s in summary:
        mine = [r for r in rows if r["scenario"] == s["scenario"] and r["planner"] == s["planner"]
                and r["alpha"] == float(s["alpha"])]
        assert len(mine) == int(s["runs"]) == 3
        k = sum(r["goal_reached"] for r in mine)
        assert int(s["successes"]) == k
        assert float(s["success_rate"]) == pytest.approx(k / 3)
        lo, hi = wilson(k, 3)
        assert float(s["success_ci_low"]) == pytest.approx(lo, abs=1e-12)
        assert float(s["success_ci_high"]) == pytest.approx(hi, abs=1e-12)
        costs = sorted(r["cost"] for r in mine if r["goal_reached"])
        if costs:
            assert float(s["cost_median"]) == pytest.approx(statistics.median(costs))
            q1, _, q3 = (statistics.quantiles(costs, n=4, method="inclusive") if len(costs) > 1
                         else [costs[0]] * 3)
            assert float(s["cost_q1"]) == pytest.approx(q1) and float(s["cost_q3"]) == pytest.approx(q3)
        else:
            assert s["cost_median"] == ""
        plan_s = statistics.median(r["planning_s"] for r in mine)
        assert float(s["planning_s_median"]) == pytest.approx(plan_s)
        for fam in FAMILIES:
            ratios = [r[f"{fam}.worst_ratio"] for r in mine if r[f"{fam}.worst_ratio"] is not None]
            assert int(s[f"{fam}.validated"]) == len(ratios) == k
            if ratios:
                assert float(s[f"{fam}.worst_ratio_max"]) == pytest.approx(max(ratios))
                assert float(s[f"{fam}.worst_ratio_median"]) == pytest.approx(statistics.median(ratios))
    det = [s for s in summary if s["planner"] == "det"]
    assert [s["successes"] for s in det] == ["2", "2"]
    # det ignores uncertainty: the worst-case family puts its plans far over alpha
    assert all(float(s["worst-case.worst_ratio_max"]) > 1 for s in det)
    assert (d / "out" / "summary.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_worst_ratio_interval_in_records_and_summary(serial):
    """Every validated record carries the interval of its worst ratio (which contains the observed
    worst ratio); the summary row's interval is that of the plan with the largest ratio, and the
    printed table shows it, with the method and level in the names."""
    from ofdr.sweep.summary import table_rows

    d, res = serial
    rows = pq.read_table(d / "out" / "runs.parquet").to_pylist()
    with open(d / "out" / "summary.csv", newline="") as f:
        summary = list(csv.DictReader(f))
    checked = 0
    for fam in FAMILIES:
        lo_c, hi_c = f"{fam}.worst_ratio_bonf_wilson95_low", f"{fam}.worst_ratio_bonf_wilson95_high"
        for r in rows:
            if r[f"{fam}.worst_ratio"] is None:
                assert r[lo_c] is None and r[hi_c] is None
                continue
            assert r[lo_c] <= r[f"{fam}.worst_ratio"] <= r[hi_c]
            assert r[hi_c] > r[lo_c] >= 0
            checked += 1
        for s in summary:
            mine = [r for r in rows if r["planner"] == s["planner"] and r["alpha"] == float(s["alpha"])
                    and r[f"{fam}.worst_ratio"] is not None]
            if not mine:
                assert s[f"{fam}.worst_ratio_max_bonf_wilson95_low"] == ""
                continue
            top = max(mine, key=lambda r: r[f"{fam}.worst_ratio"])
            assert float(s[f"{fam}.worst_ratio_max_bonf_wilson95_low"]) == top[lo_c]
            assert float(s[f"{fam}.worst_ratio_max_bonf_wilson95_high"]) == top[hi_c]
    assert checked >= 4
    table = table_rows(res.summary, FAMILIES)
    key = "worst-case worst ratio med/max [95% Bonferroni-Wilson]"
    assert all(key in t for t in table)
    assert any(re.search(r"/[\d.e+]+ \[[\d.e+]+, [\d.e+]+\]$", t[key]) for t in table)


def test_worst_ratio_interval_covers_the_true_maximum():
    """The largest of many noisy step ratios is biased upwards (issue 22: 1.18-1.22 at 2 000
    rollouts, 0.96 at 100 000). The simultaneous (Bonferroni-Wilson) interval covers the true
    maximum in at least 95 % of simulated validations; an interval at the empirical worst step
    alone would not. Independent Wilson formula, seeded simulation."""
    from statistics import NormalDist
    from types import SimpleNamespace

    from ofdr.montecarlo.validate import FamilyReport

    rng = np.random.default_rng(7)
    steps, n, true_max = 60, 2000, 0.96
    allow = np.full(steps, 0.05)
    p = allow * true_max
    z1 = NormalDist().inv_cdf(0.975)
    covered = naive = 0
    reps = 300
    for _ in range(reps):
        k = rng.binomial(n, p)
        fr = SimpleNamespace(samples=n, step_allowance=allow, step_total=k / n)
        lo, hi = FamilyReport.worst_ratio_interval(fr, 0.95)  # type: ignore[arg-type]
        zb = NormalDist().inv_cdf(1 - 0.05 / (2 * steps))
        want = [[x / 0.05 for x in wilson(int(kk), n, zb)] for kk in k]
        assert lo == pytest.approx(max(w[0] for w in want), rel=1e-12)
        assert hi == pytest.approx(max(w[1] for w in want), rel=1e-12)
        covered += lo <= true_max <= hi
        t = int(np.argmax(k))
        nlo, nhi = (x / 0.05 for x in wilson(int(k[t]), n, z1))
        naive += nlo <= true_max <= nhi
    assert covered / reps >= 0.95
    assert naive / reps < 0.8  # the per-step interval at the worst step misses the truth


def test_summary_figure_draws_a_line_per_planner_and_alpha(serial):
    from ofdr.sweep.summary import figure

    d, res = serial
    fig = figure(res.records, res.summary, FAMILIES)
    axes = fig.axes
    assert len(axes) == 1 + len(FAMILIES)  # one scenario: a column of success + one row per family
    gids = {a.get_gid() for ax in axes for a in ax.get_children() if a.get_gid()}
    assert {"success:det", "success:dr/per-obstacle", "violation:gaussian:det", "alpha"} <= gids
    alpha_line = next(line for line in axes[1].get_lines() if line.get_gid() == "alpha")
    assert list(alpha_line.get_ydata()) == [0.05, 0.1]


def _synthetic_records():
    """Two scenarios, three planners of which two have identical numbers; only the first scenario
    validated (the second's family panel has nothing to draw)."""
    recs, idx = [], 0
    for scen in ("paper", "crossing"):
        for p in ("det", "dr", "dr/per-obstacle"):
            for a in (0.02, 0.05, 0.1):
                for seed in range(3):
                    r = {"index": idx, "scenario": scen, "planner": p, "alpha": a, "status": "ok",
                         "goal_reached": p != "det" or seed != 1, "cost": 4.5, "planning_s": 0.1,
                         "nodes": 100}
                    if scen == "paper":
                        r.update({"gaussian.worst_violation": 0.1 if p == "det" else 0.0,
                                  "gaussian.worst_ratio": 0.0, "gaussian.exceeds_alpha": False})
                    recs.append(r)
                    idx += 1
    return recs


def test_summary_figure_keeps_coinciding_lines_apart_and_says_no_data():
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from ofdr.sweep.summary import figure, summarize

    recs = _synthetic_records()
    rows = summarize(recs, ["gaussian"])
    fig = figure(recs, rows, ["gaussian"])
    FigureCanvasAgg(fig).draw()
    for gid_head in ("success", "violation:gaussian"):
        ax = fig.axes[0 if gid_head == "success" else 2]
        lines = {p: next(a for a in ax.get_lines() if a.get_gid() == f"{gid_head}:{p}")
                 for p in ("det", "dr", "dr/per-obstacle")}
        xs = {p: np.asarray(ln.get_xdata(), dtype=float) for p, ln in lines.items()}
        ys = {p: np.asarray(ln.get_ydata(), dtype=float) for p, ln in lines.items()}
        # dr and dr/per-obstacle have the same numbers: drawn side by side, not on top of each other
        np.testing.assert_array_equal(ys["dr"], ys["dr/per-obstacle"])
        assert np.all(np.abs(xs["dr"] - xs["dr/per-obstacle"]) > 0)
        for p in xs:  # within 10 % of the true alpha, whose ticks stay
            np.testing.assert_allclose(xs[p], [0.02, 0.05, 0.1], rtol=0.1)
        assert len({ln.get_marker() for ln in lines.values()}) == 3
    assert list(fig.axes[0].get_xticks()) == pytest.approx([0.02, 0.05, 0.1])
    # the crossing column's family panel (no validation) says so; the others have no such text
    texts = {i: [a.get_text() for a in ax.texts if a.get_gid() == "no-data"] for i, ax in enumerate(fig.axes)}
    crossing_family = 3  # axes: row-major [paper success, crossing success, paper family, crossing family]
    assert fig.axes[1].get_title() == "crossing"
    assert texts[crossing_family] and texts[crossing_family][0].startswith("no data")
    assert not any(texts[i] for i in texts if i != crossing_family)


def test_summary_figure_success_panel_without_data():
    from ofdr.sweep.summary import figure, summarize

    recs = [{"index": i, "scenario": "paper", "planner": "det", "alpha": 0.05, "status": "error",
             "goal_reached": None, "cost": None, "planning_s": None, "nodes": None} for i in range(2)]
    rows = summarize(recs, [])
    fig = figure(recs, rows, [])
    assert [a.get_text() for a in fig.axes[0].texts if a.get_gid() == "no-data"] == [
        "no data\n(every run failed)"]


def test_planner_arena_database(serial):
    d, res = serial
    con = sqlite3.connect(d / "out" / "benchmark.db")
    tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert {"experiments", "plannerConfigs", "runs", "enums", "progress"} <= tables
    cols = {r[1]: r[2] for r in con.execute("PRAGMA table_info(runs)")}
    for c, t in {"id": "INTEGER", "experimentid": "INTEGER", "plannerid": "INTEGER", "time": "REAL",
                 "solved": "BOOLEAN", "best_cost": "REAL", "graph_states": "INTEGER",
                 "status": "ENUM"}.items():
        assert cols[c] == t
    for fam in FAMILIES:
        assert cols[column_name(fam, "worst_violation")] == "REAL"
        assert cols[column_name(fam, "exceeds_alpha")] == "BOOLEAN"
    exp_cols = [r[1] for r in con.execute("PRAGMA table_info(experiments)")]
    assert exp_cols == ["id", "name", "totaltime", "timelimit", "memorylimit", "runcount", "version",
                        "hostname", "cpuinfo", "date", "seed", "setup"]
    assert [r[1] for r in con.execute("PRAGMA table_info(plannerConfigs)")] == ["id", "name", "settings"]
    exps = con.execute("SELECT name, runcount, version, seed FROM experiments ORDER BY id").fetchall()
    assert exps == [("paper alpha=0.05", 3, f"ofdr {ofdr.__version__}", 3), ("paper alpha=0.1", 3,
                                                                            f"ofdr {ofdr.__version__}", 3)]
    got = con.execute("SELECT r.run_key, e.name, p.name, r.seed, r.solved, r.best_cost, r.graph_states, "
                      "r.status, r.gaussian_worst_violation FROM runs r "
                      "JOIN experiments e ON r.experimentid = e.id "
                      "JOIN plannerConfigs p ON r.plannerid = p.id ORDER BY r.id").fetchall()
    assert len(got) == 12
    by_key = {r["key"]: r for r in res.records}
    for key, *row in got:
        rec = by_key.pop(key)
        assert tuple(row) == (f"paper alpha={rec['alpha']:g}", f"ofdr_{rec['planner']}", str(rec["seed"]),
                              int(rec["goal_reached"]), rec["cost"], rec["nodes"],
                              0 if rec["goal_reached"] else 1, rec["gaussian.worst_violation"])
    assert not by_key
    enums = con.execute("SELECT value, description FROM enums WHERE name = 'status' "
                        "ORDER BY value").fetchall()
    assert enums == [(0, "solved"), (1, "no path to the goal"), (2, "error")]
    assert con.execute("SELECT count(*) FROM plannerConfigs").fetchone()[0] == 2
    con.close()


@pytest.mark.slow
def test_a_failing_run_is_recorded_and_the_sweep_goes_on(tmp_path, monkeypatch, capsys):
    real = ofdr.plan

    def flaky(scenario, **options):
        if options["seed"] == 2 and options["mode"] == "det":
            raise RuntimeError("boom\nsecond line")
        return real(scenario, **options)

    monkeypatch.setattr(ofdr, "plan", flaky)
    (tmp_path / "spec.toml").write_text(SPEC)
    assert main(["sweep", str(tmp_path / "spec.toml"), "--out", str(tmp_path / "out"), "--workers", "0",
                 "--quiet"]) == 0
    cap = capsys.readouterr()
    rows = pq.read_table(tmp_path / "out" / "runs.parquet").to_pylist()
    bad = [r for r in rows if r["status"] == "error"]
    assert [(r["mode"], r["seed"]) for r in bad] == [("det", 2), ("det", 2)]
    assert all(r["error"] == "RuntimeError: boom second line" and r["goal_reached"] is None for r in bad)
    assert sum(r["status"] == "ok" for r in rows) == 10
    assert "failed: RuntimeError: boom second line" in cap.err
    with open(tmp_path / "out" / "summary.csv", newline="") as f:
        det = [s for s in csv.DictReader(f) if s["planner"] == "det"]
    # the failed run counts in neither numerator nor denominator: seeds 0 (reached) and 1 (missed)
    assert [(s["runs"], s["errors"], s["successes"]) for s in det] == [("3", "1", "1")] * 2
    assert float(det[0]["success_rate"]) == 0.5
    con = sqlite3.connect(tmp_path / "out" / "benchmark.db")
    assert con.execute("SELECT count(*) FROM runs WHERE status = 2 AND solved IS NULL").fetchone()[0] == 2
    con.close()
    # a failed run is a finished run, unless asked
    monkeypatch.setattr(ofdr, "plan", real)
    assert ofdr.sweep(tmp_path / "spec.toml", out=tmp_path / "out", workers=0).ran == 0
    again = ofdr.sweep(tmp_path / "spec.toml", out=tmp_path / "out", workers=0, retry_failed=True)
    assert (again.previous, again.ran, again.failed) == (10, 2, 0)


@pytest.mark.slow
def test_resume_does_not_redo_finished_runs_and_a_changed_spec_needs_force(tmp_path, monkeypatch, capsys):
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC.replace("seeds = 3", "seeds = 2").replace("alpha = [0.05, 0.1]", "alpha = 0.05"))
    first = ofdr.sweep(spec, out=tmp_path / "out", workers=0)
    ids = {r["key"]: r["record_id"] for r in first.records}
    assert (first.previous, first.ran) == (0, 4)

    calls = []
    real = ofdr.plan
    monkeypatch.setattr(ofdr, "plan", lambda sc, **o: calls.append(o) or real(sc, **o))
    again = ofdr.sweep(spec, out=tmp_path / "out", workers=0)
    assert (again.previous, again.ran, calls) == (4, 0, [])
    assert {r["key"]: r["record_id"] for r in again.records} == ids

    spec.write_text(SPEC.replace("alpha = [0.05, 0.1]", "alpha = 0.05"))  # seeds 0..2 now
    with pytest.raises(SweepError, match="different spec .4 of its 4 records are runs of this one.*--force"):
        ofdr.sweep(spec, out=tmp_path / "out", workers=0)
    assert main(["sweep", str(spec), "--out", str(tmp_path / "out"), "--workers", "0", "--quiet"]) == 2
    assert "pass --force" in capsys.readouterr().err
    assert calls == []
    more = ofdr.sweep(spec, out=tmp_path / "out", workers=0, force=True)
    assert (more.previous, more.ran, more.dropped) == (4, 2, 0)
    # only the new seed's runs (the warm-up's few-iteration plans give no seed)
    assert sorted(o["seed"] for o in calls if "seed" in o) == [2, 2]
    assert {k: v for k, v in ((r["key"], r["record_id"]) for r in more.records) if k in ids} == ids

    # a spec that drops runs: --force keeps the shared ones and removes the others from the records
    spec.write_text(SPEC.replace("seeds = 3", "seeds = [1]").replace("alpha = [0.05, 0.1]", "alpha = 0.05"))
    calls.clear()
    fewer = ofdr.sweep(spec, out=tmp_path / "out", workers=0, force=True)
    assert (fewer.previous, fewer.ran, fewer.dropped, calls) == (2, 0, 4, [])  # nothing to run: no warm-up
    assert pq.read_table(tmp_path / "out" / "runs.parquet").num_rows == 2


def test_interrupt_keeps_what_finished_and_writes_the_summary(tmp_path, monkeypatch):
    real = ofdr.plan
    count = []

    def ctrl_c_at_fifth(scenario, **options):
        count.append(1)
        if len(count) == 5:
            raise KeyboardInterrupt
        return real(scenario, **options)

    monkeypatch.setattr("ofdr.sweep.run.warm_up", lambda modes: 0.0)  # its plans would count too
    monkeypatch.setattr(ofdr, "plan", ctrl_c_at_fifth)
    (tmp_path / "spec.toml").write_text(SPEC)
    res = ofdr.sweep(tmp_path / "spec.toml", out=tmp_path / "out", workers=0)
    assert res.interrupted and res.ran == 4 and not res.complete
    assert pq.read_table(tmp_path / "out" / "runs.parquet").num_rows == 4
    with open(tmp_path / "out" / "summary.csv", newline="") as f:
        assert sum(int(s["runs"]) for s in csv.DictReader(f)) == 4
    monkeypatch.setattr(ofdr, "plan", real)
    rest = ofdr.sweep(tmp_path / "spec.toml", out=tmp_path / "out", workers=0)
    assert (rest.previous, rest.ran, rest.complete) == (4, 8, True)


def test_records_equal_whatever_the_order_runs_complete(tmp_path, serial):
    """Runs executed in reverse grid order give the same records, stored in grid order."""
    from ofdr.sweep.records import NONDETERMINISTIC, RecordStore
    from ofdr.sweep.run import execute_run

    _, res = serial
    store = RecordStore(tmp_path / "rev", res.spec)
    for run in reversed(res.spec.runs):
        store.add(execute_run(run, res.spec.scenarios[run.scenario]))
    store.consolidate()
    store.close()
    back = ofdr.sweep.read_records(tmp_path / "rev")
    assert [r["index"] for r in back] == list(range(12))
    strip = [{k: v for k, v in r.items() if k not in NONDETERMINISTIC} for r in back]
    assert strip == [{k: v for k, v in r.items() if k not in NONDETERMINISTIC} for r in res.records]
    assert np.isfinite([r["planning_s"] for r in back]).all()


def test_two_sweeps_cannot_share_a_directory(tmp_path, serial):
    from ofdr.sweep.records import RecordStore

    _, res = serial
    a = RecordStore(tmp_path / "d", res.spec)
    try:
        with pytest.raises(SweepError, match="another ofdr sweep is writing into this directory"):
            RecordStore(tmp_path / "d", res.spec)
    finally:
        a.close()
    RecordStore(tmp_path / "d", res.spec).close()  # released


def test_the_cli_prints_the_table(serial, tmp_path, capsys):
    d, _ = serial
    assert main(["sweep", str(d / "spec.toml"), "--out", str(d / "out"), "--workers", "0"]) == 0
    cap = capsys.readouterr()
    assert "resuming" in cap.err and "12 of 12 runs already done" in cap.err
    lines = cap.out.splitlines()
    assert lines[0].split()[:4] == ["scenario", "planner", "alpha", "runs"]
    assert any(line.split()[:4] == ["paper", "det", "0.05", "3"] and "2/3" in line for line in lines)
    assert f"wrote {d / 'out' / 'benchmark.db'}" in cap.out
    assert Path(d / "out" / "sweep.json").is_file()


@pytest.mark.parametrize("mode, compiles", [("off", False), ("foreground", True), ("background", True)])
def test_warm_up_honours_ofdr_compile(monkeypatch, mode, compiles):
    """A worker's warm-up builds the planner loop ahead, unless OFDR_COMPILE=off says never to
    start a compile (its plans then take the Python loop, as every plan does)."""
    from ofdr.planning import compiled
    from ofdr.sweep.run import warm_up

    calls = []
    monkeypatch.setenv("OFDR_COMPILE", mode)
    monkeypatch.setattr(compiled, "HAVE_NUMBA", True)
    monkeypatch.setattr(compiled, "compile_now", lambda *a, **k: calls.append(a))
    monkeypatch.setattr(ofdr, "plan", lambda *a, **k: None)
    warm_up([("det", "face", "optimal")])
    assert bool(calls) == compiles
