"""Writing results to disk: checked output locations, strict JSON and consistent sets of files.

* :func:`check_output_dir` / :func:`check_output_file` refuse, before any work, a place that
  cannot take the files (an existing regular file or device, ``/proc``, ``/sys``, an unwritable
  directory, a directory where a file of the set should go, ...) with one line naming the path.
* Every JSON file is strict RFC 8259 JSON (:func:`ofdr.results.strict_json.dumps_strict`).
* Every set of files is written as one unit (:func:`ofdr.results.atomic.write_set`: a temporary
  directory, a lock and renames) and each of its files records the ``run_id`` that wrote it
  (``result.json``/``validate.json``/``compare.json``: the key ``run_id``; ``tree.npz``: the array
  ``run_id``; figures: their metadata). Writing a set removes the files of the set an earlier run
  left that this one does not write (a plan removes an old ``plan.png`` when written without a
  figure, and the ``validate.*`` of the plan it replaces).
* A write that fails raises :class:`~ofdr.errors.OutputError` (one line), never a bare OSError.
"""

from __future__ import annotations

import io
import json
import os
import stat
import tempfile
import uuid
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ofdr import __version__
from ofdr.errors import OutputError
from ofdr.problem.checks import os_error_text
from ofdr.results.atomic import atomic_write_bytes, write_set
from ofdr.results.document import SCHEMA_VERSION
from ofdr.results.result import PlanResult
from ofdr.results.strict_json import json_bytes

if TYPE_CHECKING:
    from ofdr.montecarlo.validate import ValidationReport

__all__ = [
    "PLAN_FILES", "VALIDATE_FILES", "COMPARE_FILES", "FIGURE_SUFFIXES", "check_output_dir",
    "check_output_file", "write_json", "tree_arrays", "write_result", "write_validation",
    "write_compare", "write_figure", "atomic_write_bytes",
]

FIGURE_SUFFIXES = (".png", ".svg", ".pdf")

#: Files of a plan's result set, and the files a new plan makes stale.
PLAN_FILES = ("result.json", "tree.npz", "plan.png")
VALIDATE_FILES = ("validate.json", "validate.png")
COMPARE_FILES = ("compare.json", "compare.png")
_PLAN_STALE = PLAN_FILES + ("plan.svg", "plan.pdf", "validate.json", "validate.png", "validate.svg",
                            "validate.pdf")
_VALIDATE_STALE = VALIDATE_FILES + ("validate.svg", "validate.pdf")

_VIRTUAL = ("/proc", "/sys")


# --------------------------------------------------------------------------- checks before work


def _kind(mode: int) -> str:
    if stat.S_ISREG(mode):
        return "a regular file"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISFIFO(mode):
        return "a named pipe"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file or directory"


def _under_virtual(real: Path) -> str | None:
    for root in _VIRTUAL:
        r = Path(root)
        if real == r or r in real.parents:
            return root
    return None


def _unwritable(d: Path) -> str | None:
    """Why new files cannot be made in the existing directory ``d`` (None: they can)."""
    if not os.access(d, os.W_OK | os.X_OK):
        return "permission denied"
    try:  # os.access trusts permission bits; a read-only mount only shows on writing
        fd, probe = tempfile.mkstemp(dir=d, prefix=".ofdr-probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        return str(err.strerror or err)
    return None


def _stat(p: Path) -> os.stat_result | None:
    """``p``'s status (symlinks followed), None if it does not exist."""
    try:
        return p.stat()
    except (FileNotFoundError, NotADirectoryError):
        return None
    except OSError as err:  # a name too long, a symlink loop, ...: one line naming the path
        raise OutputError(os_error_text(err, p)) from None


def _real_on_disk(p: Path, shown: str, what: str) -> Path:
    """The resolved path, refused (one line) when it lies in /proc, /sys or another virtual file system."""
    real = Path(os.path.realpath(p))
    root = _under_virtual(real)
    if root is not None:
        raise OutputError(f"{shown}: is under {root}, a virtual file system of the kernel, not a "
                          f"place for files; choose {what} on a disk")
    return real


def check_output_dir(path: str | Path, names: Iterable[str] = PLAN_FILES, flag: str = "--out") -> Path:
    """Check that ``path`` can take a set of files, before any work is done.

    Parameters
    ----------
    path : str or pathlib.Path
        The output directory (need not exist; its nearest existing ancestor must then be a
        writable directory).
    names : iterable of str
        The files the set will hold, relative to ``path`` (``"det/result.json"`` allowed): none of
        them (nor a sub-directory on the way) may exist as the wrong kind (a directory where a file
        goes, a file where a directory goes).
    flag : str
        Names the option in the message when ``path`` is empty.

    Returns
    -------
    pathlib.Path

    Raises
    ------
    OutputError
        One line naming the path and the reason.
    """
    shown = str(path)
    if not shown.strip():
        raise OutputError(f"{flag}: empty path; give a directory")
    p = Path(path)
    real = _real_on_disk(p, shown, "a directory")
    st = _stat(real)
    if st is not None:
        if not stat.S_ISDIR(st.st_mode):
            raise OutputError(f"{shown}: exists and is {_kind(st.st_mode)}, not a directory; "
                              "give a directory (it is created if missing)")
        why = _unwritable(real)
        if why:
            raise OutputError(f"{shown}: directory is not writable ({why})")
        for name in names:
            parts = Path(name).parts
            for depth in range(1, len(parts) + 1):
                q = real.joinpath(*parts[:depth])
                sq = _stat(q)
                if sq is None:
                    break
                is_leaf = depth == len(parts)
                if is_leaf and stat.S_ISDIR(sq.st_mode):
                    raise OutputError(f"{p / name}: is a directory, where ofdr writes the file "
                                      f"{parts[-1]}; remove or rename it, or choose another directory")
                if not is_leaf and not stat.S_ISDIR(sq.st_mode):
                    raise OutputError(f"{p.joinpath(*parts[:depth])}: is {_kind(sq.st_mode)}, where "
                                      "ofdr writes a directory; remove or rename it")
                if is_leaf and not stat.S_ISREG(sq.st_mode):
                    raise OutputError(f"{p / name}: is {_kind(sq.st_mode)}, where ofdr writes the file "
                                      f"{parts[-1]}; remove it, or choose another directory")
                if not is_leaf and (why := _unwritable(q)):
                    raise OutputError(f"{p.joinpath(*parts[:depth])}: directory is not writable ({why})")
        return p
    anc = real.parent
    while _stat(anc) is None and anc != anc.parent:
        anc = anc.parent
    sa = _stat(anc)
    if sa is None or not stat.S_ISDIR(sa.st_mode):
        raise OutputError(f"{shown}: cannot be created: {anc} is "
                          f"{_kind(sa.st_mode) if sa else 'missing'}, not a directory")
    why = _unwritable(anc)
    if why:
        raise OutputError(f"{shown}: cannot be created: {anc} is not writable ({why})")
    return p


def check_output_file(path: str | Path, suffixes: Sequence[str] = FIGURE_SUFFIXES,
                      flag: str = "--figure") -> Path:
    """Check that a single file (a figure) can be written at ``path``, before any work.

    The suffix must be one of ``suffixes`` (it chooses the format); the path must not be a
    directory, a device or under ``/proc``/``/sys``; its directory must exist or be creatable, and
    be writable.

    Raises
    ------
    OutputError
    """
    shown = str(path)
    if not shown.strip():
        raise OutputError(f"{flag}: empty path; give a file name")
    p = Path(path)
    if suffixes and p.suffix.lower() not in suffixes:
        raise OutputError(f"{flag}: {shown!r} must end in {', '.join(suffixes)} (the suffix chooses "
                          "the format)")
    real = _real_on_disk(p, shown, "a file")
    st = _stat(real)
    if st is not None and not stat.S_ISREG(st.st_mode):
        what = "a directory" if stat.S_ISDIR(st.st_mode) else _kind(st.st_mode)
        raise OutputError(f"{shown}: exists and is {what}; give a file name")
    check_output_dir(real.parent, (), flag)
    return p


def _fail(where: Path, err: BaseException) -> OutputError:
    reason = err.strerror if isinstance(err, OSError) and err.strerror else str(err)
    return OutputError(f"{where}: could not write: {reason}")


# --------------------------------------------------------------------------- contents


def _json_bytes(doc: Any, where: Path) -> bytes:
    try:
        return json_bytes(doc)
    except ValueError as err:  # a NaN: never written
        raise OutputError(f"{where}: not written: {err} (a bug: please report it)") from None


def write_json(path: str | Path, doc: dict[str, Any]) -> Path:
    """Write one strict-JSON file atomically (see :func:`ofdr.results.strict_json.json_ready`)."""
    path = Path(path)
    data = _json_bytes(doc, path)
    try:
        atomic_write_bytes(path, data)
    except OSError as err:
        raise _fail(path, err) from None
    return path


def tree_arrays(result: PlanResult) -> dict[str, np.ndarray]:
    """Every node's per-step beliefs, for ``tree.npz``.

    Returns
    -------
    dict
        ``parent (n,)``, ``depth (n,)``, ``target (n, 2)``, ``cost (n,)``, ``edge_cost (n,)``,
        ``in_goal (n,)``, ``means (n, T+1, nz)`` (index 0 = parent's terminal mean),
        ``covs (n, T+1, nz, nz)`` true-state covariances, ``risk (n, T+1)`` each step's risk as
        checked (:attr:`ofdr.results.result.TreeData.risk`), ``seed``,
        ``best_node`` (-1: no path), ``run_id`` (str), ``schema_version``
        (:data:`~ofdr.results.document.SCHEMA_VERSION`).
    """
    t = result.tree
    return {
        "parent": t.parent, "depth": t.depth, "target": t.target, "cost": t.cost,
        "edge_cost": t.edge_cost, "in_goal": t.in_goal, "means": t.means, "covs": t.step_covs(),
        "risk": t.risk, "seed": np.array(result.options.seed),
        "best_node": np.array(-1 if result.path is None else result.path.nodes[-1]),
        "run_id": np.array(result.run_id), "schema_version": np.array(SCHEMA_VERSION),
    }


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)  # type: ignore[arg-type]
    return buf.getvalue()


def _result_files(result: PlanResult, figure: bool, prefix: str = "") -> dict[str, bytes]:
    files = {f"{prefix}tree.npz": _npz_bytes(tree_arrays(result))}
    if figure:
        from ofdr.plotting import plan_figure, render  # lazy: matplotlib

        files[f"{prefix}plan.png"] = render(plan_figure(result), "png", result.run_id)
    files[f"{prefix}result.json"] = _json_bytes(result.to_dict(), Path(prefix) / "result.json")
    return files


# --------------------------------------------------------------------------- sets of files


def write_result(result: PlanResult, out_dir: str | Path, figure: bool = True) -> list[Path]:
    """Write ``result.json``, ``tree.npz`` and (optionally) ``plan.png`` into ``out_dir`` as one set.

    Removes what an earlier run left there that no longer belongs: ``plan.*`` when written without
    a figure and the ``validate.*`` of the plan this one replaces.

    Raises
    ------
    OutputError
        If the files cannot be written (nothing partial is left).
    """
    out_dir = Path(out_dir)
    files = _result_files(result, figure)
    try:
        return write_set(out_dir, files, _PLAN_STALE)
    except OSError as err:
        raise _fail(out_dir, err) from None


def write_validation(report: ValidationReport, out_dir: str | Path, figure: bool = True,
                     run_id: str | None = None) -> list[Path]:
    """Write ``validate.json`` and (optionally) ``validate.png`` into ``out_dir`` as one set.

    ``validate.json`` is the report's document plus ``run_id`` (of this validation) and ``plan``:
    which plan was validated — ``path`` (the result file, null for a plan given in memory),
    ``run_id``, ``seed`` (the planner's) and ``sha256`` (of its JSON text).

    Raises
    ------
    OutputError
    """
    out_dir = Path(out_dir)
    run_id = run_id or uuid.uuid4().hex
    plan = report.plan
    doc = dict(report.to_dict())
    doc["run_id"] = run_id
    doc["plan"] = {
        **(doc.get("plan") or {}),
        "path": None if plan.path is None else str(Path(plan.path).resolve()),
        "run_id": plan.run_id, "seed": plan.seed, "sha256": plan.sha256,
    }
    files: dict[str, bytes] = {}
    if figure:
        from ofdr.plotting import render, validate_figure  # lazy: matplotlib

        files["validate.png"] = render(validate_figure(report), "png", run_id)
    files["validate.json"] = _json_bytes(doc, out_dir / "validate.json")
    try:
        return write_set(out_dir, files, _VALIDATE_STALE)
    except OSError as err:
        raise _fail(out_dir, err) from None


def result_dir_name(label: str) -> str:
    """The sub-directory of ``ofdr compare --out`` holding one planner's result."""
    return label.replace("/", "_")


def write_compare(out_dir: str | Path, results: Sequence[tuple[str, PlanResult]], summary: dict[str, Any],
                  figure: str | Path | None = None, run_id: str | None = None) -> list[Path]:
    """Write ``compare.json`` and one result set per planner (``out_dir/<label>/``) as one set.

    Parameters
    ----------
    summary : dict
        The content of ``compare.json``; ``run_id`` and ``results`` (label → directory and run id)
        are added.
    figure : path, optional
        Where the caller writes the compare figure: a ``compare.*`` figure in ``out_dir`` that is not
        this path is stale and removed.
    """
    out_dir = Path(out_dir)
    run_id = run_id or uuid.uuid4().hex
    doc = {"ofdr_version": __version__, **summary, "run_id": run_id, "results": {
        label: {"dir": result_dir_name(label), "run_id": res.run_id} for label, res in results}}
    files: dict[str, bytes] = {}
    for label, res in results:
        files.update(_result_files(res, False, f"{result_dir_name(label)}/"))
    files["compare.json"] = _json_bytes(doc, out_dir / "compare.json")
    keep = None if figure is None else Path(os.path.realpath(figure))
    stale = [f"compare{s}" for s in FIGURE_SUFFIXES
             if keep is None or Path(os.path.realpath(out_dir / f"compare{s}")) != keep]
    for label, _ in results:
        stale += [f"{result_dir_name(label)}/{n}" for n in _PLAN_STALE]
    stale += _old_compare_members(out_dir, {result_dir_name(label) for label, _ in results})
    try:
        return write_set(out_dir, files, stale)
    except OSError as err:
        raise _fail(out_dir, err) from None


def _old_compare_members(out_dir: Path, keep: set[str]) -> list[str]:
    """Files of the result directories an earlier ``compare.json`` in ``out_dir`` listed and this
    compare does not write (so that a re-used directory holds no results of planners not run)."""
    try:
        old = json.loads((out_dir / "compare.json").read_text())
        dirs = [v["dir"] for v in old["results"].values()]
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return []
    return [f"{d}/{n}" for d in dirs if isinstance(d, str) and "/" not in d and d not in keep
            and d not in ("", ".", "..") for n in _PLAN_STALE]


def write_figure(fig_bytes: bytes, path: str | Path) -> Path:
    """Write one rendered figure atomically (see :func:`ofdr.plotting.render`)."""
    path = Path(path)
    try:
        atomic_write_bytes(path, fig_bytes)
    except OSError as err:
        raise _fail(path, err) from None
    return path
