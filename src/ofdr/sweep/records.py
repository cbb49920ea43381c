"""One record per run: its typed columns, the commands that reproduce it, and the store on disk.

Files in the output directory ``DIR``:

* ``DIR/parts/KEY.parquet`` — one file per finished run, written atomically (temporary file +
  rename) the moment the run's result reaches the client. A sweep killed at any point (SIGKILL
  included) loses only the runs in flight.
* ``DIR/runs.parquet`` — every finished run of the spec in grid order, rewritten atomically at
  most every :data:`CONSOLIDATE_EVERY_S` seconds and at the end; the part files it holds are then
  removed.
* ``DIR/sweep.json`` — the manifest: the spec as read and its digest (the hash of its set of run
  keys). A directory holding records of another digest is refused unless ``force`` (then the
  records of runs that are not in the new spec are dropped; a run's key hashes everything that
  determines its record, so the others are the same runs and are kept).

The store holds an exclusive lock (``flock`` on ``DIR/.sweep.lock``) while a sweep runs, so two
sweeps cannot write into one directory.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shlex
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ofdr import __version__
from ofdr.errors import OutputError
from ofdr.results.atomic import atomic_write_bytes
from ofdr.results.files import check_output_dir
from ofdr.sweep.spec import RunSpec, SweepError, SweepSpec, spec_summary

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX: no lock
    fcntl = None  # type: ignore[assignment]

#: Files of a sweep directory (checked before any work).
SWEEP_FILES = ("runs.parquet", "summary.csv", "summary.png", "benchmark.db", "sweep.json")
PARTS = "parts"

#: Longest time between two rewrites of ``runs.parquet`` while a sweep runs.
CONSOLIDATE_EVERY_S = 10.0

#: Columns that differ between two executions of the same run (timing, where and when it ran).
NONDETERMINISTIC = ("planning_s", "record_id", "worker", "started", "finished", "wall_s",
                    "validate_s")

#: Per noise family: column suffix and its meaning (docs/sweep.md's record table repeats these).
FAMILY_FIELDS: dict[str, str] = {
    "worst_violation": "largest per-step P(inside any obstacle) over the path (the step's union)",
    "ci_low": "95 % Wilson interval of worst_violation, lower end",
    "ci_high": "upper end",
    "worst_step": "the step of worst_violation",
    "worst_ratio": "largest step total over the step's allowance (union plans: the planned union value)",
    "worst_ratio_step": "the step of worst_ratio",
    "worst_ratio_bonf_wilson95_low": "95 % confidence interval of the largest true ratio, lower end: "
                                     "Wilson score intervals of every step's count at the Bonferroni "
                                     "level 1 - 0.05/steps, divided by the allowance, maxima over steps",
    "worst_ratio_bonf_wilson95_high": "upper end",
    "path_collision": "P(a rollout touches an obstacle at some step)",
    "exceeds_alpha": "ci_low > alpha at the worst step",
    "samples": "rollouts run",
}


def _pa() -> Any:
    try:
        import pyarrow as pa
    except ImportError:  # pragma: no cover - the extra is missing
        raise SweepError("sweep: needs pyarrow and dask (pip install 'ofdr[sweep]')") from None
    return pa


def schema(families: Sequence[str]) -> Any:
    """The ``pyarrow.Schema`` of a campaign's records (its noise families add columns)."""
    pa = _pa()
    f64, i64, s, b = pa.float64(), pa.int64(), pa.string(), pa.bool_()
    ts = pa.timestamp("us", tz="UTC")
    cols: list[tuple[str, Any]] = [
        ("key", s), ("index", i64), ("scenario", s), ("scenario_name", s), ("planner", s),
        ("mode_item", s), ("variant", s), ("mode", s), ("risk_bound", s), ("risk_allocation", s),
        ("alpha", f64), ("seed", pa.uint64()), ("iterations", i64), ("options", s),
        ("status", s), ("error", s), ("goal_reached", b), ("cost", f64), ("nodes", i64), ("steps", i64),
        ("min_clearance", f64), ("max_step_risk", f64), ("planning_s", f64), ("message", s),
        ("validate_seed", pa.uint64()), ("validate_spawn_key", pa.uint64()), ("validate_samples", i64),
        ("validate_note", s), ("validate_s", f64),
    ]
    types = {"worst_step": i64, "worst_ratio_step": i64, "exceeds_alpha": b, "samples": i64}
    for fam in families:
        cols += [(f"{fam}.{name}", types.get(name, f64)) for name in FAMILY_FIELDS]
    cols += [("command", s), ("validate_command", s), ("record_id", s), ("worker", s),
             ("started", ts), ("finished", ts), ("wall_s", f64), ("ofdr_version", s)]
    return pa.schema(cols)


# --------------------------------------------------------------------------- commands


def _flag_value(v: Any) -> str:
    if v is None:
        return "none"
    if isinstance(v, float):
        return repr(v)  # shortest round-trip text: the command plans with the same float
    return str(v)


def plan_command(run: RunSpec, out: str | None = None) -> str:
    """The ``ofdr plan`` command that plans this run's tree (``--out`` if given)."""
    scen = run.scenario_file if run.scenario_file is not None else run.scenario
    parts = ["ofdr", "plan", "--scenario", scen]
    given = dict(run.given)
    parts += ["--mode", str(given.pop("mode"))]
    for name in sorted(given):
        v = given[name]
        flag = "--" + name.replace("_", "-")
        if isinstance(v, bool):
            # Only the switch exists (--no-rewire); True is the default (or the scenario's value).
            if name == "rewire" and v is False:
                parts.append("--no-rewire")
            continue
        parts += [flag, _flag_value(v)]
    if out is not None:
        parts += ["--out", out]
    return " ".join(shlex.quote(p) for p in parts)


def validate_command(run: RunSpec, plan_dir: str) -> str | None:
    """The ``ofdr validate`` command that repeats this run's Monte Carlo check (None without one)."""
    if run.validate is None:
        return None
    parts = ["ofdr", "validate", plan_dir, "--samples", str(run.validate.samples),
             "--noise", ",".join(run.validate.noise), "--seed", str(run.validate_seed)]
    return " ".join(shlex.quote(p) for p in parts)


# --------------------------------------------------------------------------- records


def base_record(run: RunSpec) -> dict[str, Any]:
    """The columns a run's spec fixes (everything but its outcome)."""
    o = run.options
    resolved = o.to_dict()
    plan_dir = f"run-{run.key}"
    return {
        "key": run.key, "index": run.index, "scenario": run.scenario, "scenario_name": run.scenario_name,
        "planner": run.planner, "mode_item": run.mode_item, "variant": run.variant, "mode": o.mode,
        "risk_bound": o.resolved_risk_bound, "risk_allocation": o.risk_allocation, "alpha": o.alpha,
        "seed": o.seed, "iterations": o.iterations, "options": json.dumps(resolved, sort_keys=True),
        "validate_seed": run.validate_seed, "validate_spawn_key": run.validate_spawn_key,
        "validate_samples": None if run.validate is None else run.validate.samples,
        "command": plan_command(run, plan_dir), "validate_command": validate_command(run, plan_dir),
        "ofdr_version": __version__,
    }


def plan_fields(res: Any) -> dict[str, Any]:
    """Columns of a :class:`~ofdr.results.result.PlanResult`."""
    p = res.path
    return {
        "goal_reached": res.goal_reached, "nodes": res.n_nodes, "planning_s": res.planning_s,
        "message": res.message,
        "cost": None if p is None else float(p.cost),
        "steps": None if p is None else p.steps,
        "min_clearance": None if p is None else float(p.min_clearance),
        "max_step_risk": None if p is None else float(p.risk.max()),
    }


def validation_fields(report: Any, families: Sequence[str]) -> dict[str, Any]:
    """Columns of a :class:`~ofdr.montecarlo.report.ValidationReport` (None for skipped families)."""
    import numpy as np

    out: dict[str, Any] = {"validate_s": report.elapsed_s,
                           "validate_note": "; ".join(report.notes) or None}
    alpha = report.plan.alpha
    for fam in families:
        fr = report.families.get(fam)
        if fr is None:
            continue
        t = int(np.argmax(fr.step_total))
        lo, hi = fr.step_total_ci[0][t], fr.step_total_ci[1][t]
        out.update({
            f"{fam}.worst_violation": float(fr.step_total[t]), f"{fam}.ci_low": float(lo),
            f"{fam}.ci_high": float(hi), f"{fam}.worst_step": t, f"{fam}.worst_ratio": float(fr.worst_ratio),
            f"{fam}.path_collision": float(fr.path_collision), f"{fam}.exceeds_alpha": bool(lo > alpha),
            f"{fam}.samples": int(fr.samples),
        })
        rlo, rhi = fr.worst_ratio_interval(0.95)
        out.update({f"{fam}.worst_ratio_step": int(fr.worst_step),
                    f"{fam}.worst_ratio_bonf_wilson95_low": rlo,
                    f"{fam}.worst_ratio_bonf_wilson95_high": rhi})
    return out


def error_text(err: BaseException) -> str:
    """``Type: message`` on one line."""
    return f"{type(err).__name__}: {' '.join(str(err).split())}"


def table(records: Iterable[Mapping[str, Any]], families: Sequence[str]) -> Any:
    """Records (dicts) as a ``pyarrow.Table`` of :func:`schema`, in the order given."""
    sch = schema(families)
    rows = [{name: r.get(name) for name in sch.names} for r in records]
    return _pa().Table.from_pylist(rows, schema=sch)


def parquet_bytes(tab: Any) -> bytes:
    import pyarrow.parquet as pq

    buf = io.BytesIO()
    pq.write_table(tab, buf, compression="zstd")
    return buf.getvalue()


def read_records(path: str | Path) -> list[dict[str, Any]]:
    """The records of a ``runs.parquet`` file (or a sweep directory), as dicts in grid order.

    Part files of runs not yet in ``runs.parquet`` are included (a sweep that was killed).
    """
    p = Path(path)
    directory = p if p.is_dir() else p.parent
    rows = _read_dir(directory, None) if p.is_dir() else _read_file(p, None)
    return sorted(rows.values(), key=lambda r: r["index"])


def _read_file(path: Path, sch: Any) -> dict[str, dict[str, Any]]:
    import pyarrow.parquet as pq

    try:
        tab = pq.read_table(path)
        if sch is not None:
            tab = tab.select(sch.names).cast(sch)
    except (OSError, KeyError, ValueError) as err:
        import pyarrow as pa

        if isinstance(err, OSError) and not isinstance(err, pa.ArrowException):
            raise OutputError(f"{path}: cannot be read ({err})") from None
        why = " ".join(str(err).split())[:200]
        raise SweepError(f"{path}: not a record file of this spec's columns ({why}); "
                         "use a new --out") from None
    return {r["key"]: r for r in tab.to_pylist()}


def _read_dir(directory: Path, sch: Any) -> dict[str, dict[str, Any]]:
    rows: dict[str, dict[str, Any]] = {}
    main = directory / "runs.parquet"
    if main.is_file():
        rows.update(_read_file(main, sch))
    parts = directory / PARTS
    if parts.is_dir():
        for f in sorted(parts.glob("*.parquet")):
            for k, r in _read_file(f, sch).items():
                rows.setdefault(k, r)
    return rows


@dataclass
class StoreState:
    """What a store found when it opened a directory."""

    previous: int
    """Records of this spec's runs already there (not redone)."""
    dropped: int
    """Records of runs not in this spec, dropped (``force``)."""


class RecordStore:
    """The records of one sweep in its output directory (see the module docstring).

    Parameters
    ----------
    out : path
        The output directory (created if missing).
    spec : SweepSpec
    force : bool
        Accept a directory holding results of another spec: keep the records of runs that are in
        this spec, drop the others.

    Raises
    ------
    SweepError
        The directory holds results of another spec (without ``force``), or another sweep is
        writing into it.
    OutputError
        The directory cannot take the files.
    """

    def __init__(self, out: str | Path, spec: SweepSpec, force: bool = False) -> None:
        self.out = check_output_dir(out, SWEEP_FILES)
        self.spec = spec
        self.families = spec.families
        self.schema = schema(self.families)
        self._index = {r.key: r.index for r in spec.runs}
        try:
            self.out.mkdir(parents=True, exist_ok=True)
            (self.out / PARTS).mkdir(exist_ok=True)
        except OSError as err:
            raise OutputError(f"{self.out}: cannot be created ({err.strerror or err})") from None
        self._lock_fd = self._lock()
        for tmp in (self.out / PARTS).glob(".*.tmp"):  # a part being written when a sweep was killed
            tmp.unlink(missing_ok=True)
        try:
            self.state = self._open(force)
        except BaseException:
            self.close()
            raise
        self._last_consolidated = time.monotonic()

    def _lock(self) -> int:
        fd = os.open(self.out / ".sweep.lock", os.O_RDWR | os.O_CREAT, 0o666)
        if fcntl is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise SweepError(f"{self.out}: another ofdr sweep is writing into this directory; wait "
                                 "for it or choose another --out") from None
        return fd

    def close(self) -> None:
        """Release the directory's lock."""
        if self._lock_fd >= 0:
            os.close(self._lock_fd)
            self._lock_fd = -1

    def _open(self, force: bool) -> StoreState:
        manifest_path = self.out / "sweep.json"
        old = None
        if manifest_path.is_file():
            try:
                old = json.loads(manifest_path.read_text())
            except (OSError, ValueError) as err:
                raise SweepError(f"{manifest_path}: unreadable manifest ({err}); use a new --out") from None
        found = _read_dir(self.out, None)
        ours = {k: r for k, r in found.items() if k in self._index}
        other = len(found) - len(ours)
        changed = (old is not None and old.get("digest") != self.spec.digest) or (old is None and other)
        if changed and not force:
            what = (f"results of the spec {old.get('name')!r} (digest {old.get('digest')})" if old
                    else "records of other runs")
            raise SweepError(
                f"{self.out}: holds {what}, made with a different spec ({len(ours)} of its {len(found)} "
                f"records are runs of this one); use a new --out, or pass --force to keep those "
                f"{len(ours)} and drop the other {other}")
        if ours:  # re-read with this spec's columns: a record file of another layout is refused here
            ours = {k: r for k, r in _read_dir(self.out, self.schema).items() if k in self._index}
        self.records: dict[str, dict[str, Any]] = ours
        dropped = other
        if dropped:
            self.consolidate()  # the file now describes this spec only
        self._write_manifest()
        return StoreState(previous=len(ours), dropped=dropped)

    def _write_manifest(self) -> None:
        doc = spec_summary(self.spec)
        try:
            atomic_write_bytes(self.out / "sweep.json", (json.dumps(doc, indent=1) + "\n").encode())
        except OSError as err:
            raise OutputError(f"{self.out / 'sweep.json'}: could not write: {err.strerror or err}") from None

    @property
    def done(self) -> set[str]:
        """Keys of the finished runs."""
        return set(self.records)

    def add(self, record: Mapping[str, Any]) -> None:
        """Write one finished run's record (a part file, atomically) and keep it."""
        key = str(record["key"])
        rec = {name: record.get(name) for name in self.schema.names}
        rec["index"] = self._index[key]
        data = parquet_bytes(table([rec], self.families))
        try:
            atomic_write_bytes(self.out / PARTS / f"{key}.parquet", data)
        except OSError as err:
            raise OutputError(f"{self.out / PARTS}: could not write: {err.strerror or err}") from None
        self.records[key] = rec
        if time.monotonic() - self._last_consolidated > CONSOLIDATE_EVERY_S:
            self.consolidate()

    def forget(self, keys: Iterable[str]) -> None:
        """Treat these runs as not finished (their records are replaced when they finish again)."""
        for k in list(keys):
            self.records.pop(k, None)
            self.state.previous -= 1

    def ordered(self) -> list[dict[str, Any]]:
        """The finished runs' records in grid order."""
        return sorted(self.records.values(), key=lambda r: self._index[r["key"]])

    def consolidate(self) -> Path:
        """Rewrite ``runs.parquet`` with every finished run (atomically), then drop the part files."""
        rows = self.ordered()
        for r in rows:
            r["index"] = self._index[r["key"]]
        target = self.out / "runs.parquet"
        try:
            atomic_write_bytes(target, parquet_bytes(table(rows, self.families)))
            for f in (self.out / PARTS).glob("*.parquet"):
                with contextlib.suppress(FileNotFoundError):
                    f.unlink()
        except OSError as err:
            raise OutputError(f"{target}: could not write: {err.strerror or err}") from None
        self._last_consolidated = time.monotonic()
        return target
