"""Export a campaign's records as an OMPL benchmark database (the SQLite file Planner Arena reads).

The schema is the one OMPL's ``ompl_benchmark_statistics.py`` writes from benchmark logs:

* ``experiments(id, name, totaltime, timelimit, memorylimit, runcount, version, hostname, cpuinfo,
  date, seed, setup)`` — one experiment (a "problem" in Planner Arena) per scenario × α
  (× variant of the ``[sweep.planner]`` axes): ``name`` ``"paper alpha=0.05"``, ``runcount`` the
  planner seeds, ``version`` ``"ofdr X.Y.Z"``, ``seed`` the spec's Monte Carlo root seed, ``setup``
  the spec; ``timelimit`` and ``memorylimit`` are 0 (runs are bounded by iterations);
* ``plannerConfigs(id, name, settings)`` — one per planner (``ofdr_dr/per-obstacle``), ``settings``
  its resolved options (α and seed left out: they vary over experiments and runs);
* ``runs(id, experimentid, plannerid, <property columns>)`` — one row per run, with OMPL's usual
  ``time`` (planning s), ``solved``, ``best_cost``, ``graph_states`` (nodes), ``status`` (an ENUM
  whose values are in ``enums``) and the risk fields as further properties: ``seed``, ``run_key``
  (the record's ``key`` in ``runs.parquet``), ``steps``,
  ``min_clearance``, ``max_step_risk`` and per noise family ``F`` (``-``, ``:`` and ``.`` become
  ``_``: ``worst_case``) ``F_worst_violation``, ``F_ci_low``, ``F_ci_high``, ``F_worst_ratio``,
  ``F_path_collision``, ``F_exceeds_alpha``;
* ``enums(name, value, description)`` and an empty ``progress(runid, time)``.

Missing values (no path: no cost; no validation) are NULL, which Planner Arena counts as missing.
"""

from __future__ import annotations

import datetime
import json
import platform
import re
import socket
import sqlite3
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ofdr import __version__
from ofdr.errors import OutputError

#: ``status`` ENUM: value -> description.
STATUS = ("solved", "no path to the goal", "error")

_DDL = """
CREATE TABLE experiments (id INTEGER PRIMARY KEY AUTOINCREMENT, name VARCHAR(512), totaltime REAL,
    timelimit REAL, memorylimit REAL, runcount INTEGER, version VARCHAR(128), hostname VARCHAR(1024),
    cpuinfo TEXT, date DATETIME, seed INTEGER, setup TEXT);
CREATE TABLE plannerConfigs (id INTEGER PRIMARY KEY AUTOINCREMENT, name VARCHAR(512) NOT NULL,
    settings TEXT);
CREATE TABLE enums (name VARCHAR(512), value INTEGER, description TEXT, PRIMARY KEY (name, value));
CREATE TABLE runs (id INTEGER PRIMARY KEY AUTOINCREMENT, experimentid INTEGER, plannerid INTEGER,
    FOREIGN KEY (experimentid) REFERENCES experiments(id) ON DELETE CASCADE,
    FOREIGN KEY (plannerid) REFERENCES plannerConfigs(id) ON DELETE CASCADE);
CREATE TABLE progress (runid INTEGER, time REAL, PRIMARY KEY (runid, time),
    FOREIGN KEY (runid) REFERENCES runs(id) ON DELETE CASCADE);
"""


def column_name(family: str, field: str) -> str:
    """A family's property as an SQL identifier: (worst-case, worst_ratio) → ``worst_case_worst_ratio``."""
    return re.sub(r"[^0-9A-Za-z_]", "_", f"{family}_{field}")


def properties(families: Sequence[str]) -> list[tuple[str, str, str | None]]:
    """``(column, SQL type, record column)`` of every run property (None: computed)."""
    props: list[tuple[str, str, str | None]] = [
        ("time", "REAL", "planning_s"), ("solved", "BOOLEAN", "goal_reached"), ("best_cost", "REAL", "cost"),
        ("graph_states", "INTEGER", "nodes"), ("status", "ENUM", None),
        # VARCHAR: a planner seed may exceed SQLite's signed 64-bit INTEGER.
        ("seed", "VARCHAR(24)", "seed"), ("run_key", "VARCHAR(16)", "key"), ("steps", "INTEGER", "steps"),
        ("min_clearance", "REAL", "min_clearance"), ("max_step_risk", "REAL", "max_step_risk"),
    ]
    for fam in families:
        for f, kind in (("worst_violation", "REAL"), ("ci_low", "REAL"), ("ci_high", "REAL"),
                        ("worst_ratio", "REAL"), ("path_collision", "REAL"), ("exceeds_alpha", "BOOLEAN")):
            props.append((column_name(fam, f), kind, f"{fam}.{f}"))
    return props


def _value(v: Any) -> Any:
    if isinstance(v, bool):
        return int(v)
    if isinstance(v, float) and v != v:  # NaN: missing
        return None
    return v


def _settings(record: Mapping[str, Any]) -> str:
    opts = json.loads(record["options"])
    for k in ("alpha", "seed"):
        opts.pop(k, None)
    return "".join(f"{k}={'none' if v is None else v};" for k, v in sorted(opts.items()))


def write_database(path: str | Path, records: Sequence[Mapping[str, Any]], families: Sequence[str],
                   setup: str = "", seed: int = 0) -> Path:
    """Write the records as an OMPL benchmark database at ``path`` (atomically: a temporary file,
    then a rename).

    Parameters
    ----------
    path : path
    records : sequence of mapping
        As :func:`ofdr.sweep.records.read_records` returns them.
    families : sequence of str
        The campaign's noise family labels.
    setup : str
        Text for ``experiments.setup`` (the spec).
    seed : int
        ``experiments.seed``: the campaign's Monte Carlo root seed.

    Raises
    ------
    OutputError
        The file cannot be written.
    """
    import os

    target = Path(path)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    os.close(fd)
    try:
        con = sqlite3.connect(tmp)
        try:
            _fill(con, records, families, setup, seed)
            con.commit()
        finally:
            con.close()
        os.chmod(tmp, 0o644)
        os.replace(tmp, target)
    except (OSError, sqlite3.Error) as err:
        Path(tmp).unlink(missing_ok=True)
        raise OutputError(f"{target}: could not write the benchmark database: {err}") from None
    return target


def _fill(con: sqlite3.Connection, records: Sequence[Mapping[str, Any]], families: Sequence[str],
          setup: str, seed: int) -> None:
    c = con.cursor()
    c.execute("PRAGMA foreign_keys = ON")
    c.executescript(_DDL)
    c.executemany("INSERT INTO enums VALUES (?, ?, ?)", [("status", i, d) for i, d in enumerate(STATUS)])
    props = properties(families)
    for col, kind, _ in props:
        c.execute(f'ALTER TABLE runs ADD "{col}" {kind}')
    host, cpu = socket.gethostname(), platform.processor() or platform.machine()
    date = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M:%S")
    experiments: dict[tuple[Any, ...], list[Mapping[str, Any]]] = {}
    for r in sorted(records, key=lambda r: r["index"]):
        experiments.setdefault((r["scenario"], r["alpha"], r["variant"]), []).append(r)
    planners: dict[tuple[str, str], int] = {}
    names = [f'"{col}"' for col, _, _ in props]
    insert = (f"INSERT INTO runs (experimentid, plannerid, {', '.join(names)}) "
              f"VALUES ({', '.join('?' * (len(props) + 2))})")
    for (scen, alpha, variant), rs in experiments.items():
        name = f"{scen} alpha={alpha:g}" + (f" {variant}" if variant else "")
        per_planner: dict[str, int] = {}
        for r in rs:
            per_planner[r["planner"]] = per_planner.get(r["planner"], 0) + 1
        total = sum((r.get("wall_s") or 0.0) for r in rs)
        c.execute("INSERT INTO experiments (name, totaltime, timelimit, memorylimit, runcount, version, "
                  "hostname, cpuinfo, date, seed, setup) VALUES (?, ?, 0, 0, ?, ?, ?, ?, ?, ?, ?)",
                  (name, total, max(per_planner.values()), f"ofdr {__version__}", host, cpu, date, seed,
                   setup))
        exp_id = c.lastrowid
        for r in rs:
            # The variant is part of the experiment's name; the planner config is the mode item.
            pname = "ofdr_" + (r["planner"][: -len(variant) - 1] if variant else r["planner"])
            settings = _settings(r)
            pid = planners.get((pname, settings))
            if pid is None:
                c.execute("INSERT INTO plannerConfigs (name, settings) VALUES (?, ?)", (pname, settings))
                pid = planners[(pname, settings)] = int(c.lastrowid or 0)
            status = 2 if r["status"] != "ok" else 0 if r["goal_reached"] else 1
            values = [status if src is None else (str(r[src]) if col == "seed" else _value(r.get(src)))
                      for col, _, src in props]
            c.execute(insert, [exp_id, pid, *values])
