"""Atomic writes: one file (temporary file + rename) and a set of files in one directory.

A leaf module (standard library only), so that both :mod:`ofdr.results.files` and
:mod:`ofdr.plotting` write through it without importing each other.

**A set of files** (``result.json``, ``tree.npz``, ``plan.png`` of one run) is written by
:func:`write_set`: every file is first written completely into a private temporary directory
inside the target directory, then, holding an exclusive lock on the target directory
(``flock`` on the directory itself, so no lock file is left behind), files of the set that this
write does not produce are removed (stale ``plan.png`` / ``validate.*`` of an earlier run) and the
new files are renamed into place. Two runs writing into the same directory take turns for these
few renames, so the directory always ends with one complete set from one run — never
``result.json`` of one beside ``tree.npz`` of the other.

Why a lock rather than renaming a whole temporary directory onto the target: the target may hold
files that are not ours (``ofdr validate run --out run`` writes beside the plan; ``--out .`` is the
working directory), so it cannot be replaced as a whole.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX: no lock (each file is still atomic)
    fcntl = None  # type: ignore[assignment]

TMP_PREFIX = ".ofdr-tmp-"


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _write_file(path: Path, data: bytes) -> None:
    """Write and fsync a new file with the usual permissions."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666 & ~_umask())
    with os.fdopen(fd, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _publish(src: Path, dst: Path) -> None:
    """Rename one finished file into place (a seam for tests)."""
    os.replace(src, dst)


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def locked(directory: Path) -> Iterator[None]:
    """Hold an exclusive advisory lock on ``directory`` (``flock`` on the directory itself)."""
    fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        if fcntl is not None:
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file and a rename, so readers never see a
    partial file and an interrupted write leaves the previous version intact.

    Raises
    ------
    OSError
        If the directory cannot be created or written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600 files; use the usual mode
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_set(directory: Path, files: Mapping[str, bytes], stale: Iterable[str] = ()) -> list[Path]:
    """Write a set of files into ``directory`` as one unit (see the module docstring).

    Parameters
    ----------
    directory : pathlib.Path
        Created (with parents) if missing.
    files : mapping of str to bytes
        Names relative to ``directory`` (one level of sub-directory allowed, ``"det/result.json"``)
        and contents, renamed into place in this order (put the file readers look for last).
    stale : iterable of str
        Names (relative, as ``files``) removed if present and not in ``files``; a sub-directory
        left empty by the removal is removed too.

    Returns
    -------
    list of pathlib.Path
        The files written, in order.

    Raises
    ------
    OSError
        Nothing partial is left of this write: its temporary directory is removed.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=directory, prefix=TMP_PREFIX))
    try:
        for name, data in files.items():
            (tmp / name).parent.mkdir(parents=True, exist_ok=True)
            _write_file(tmp / name, data)
        with locked(directory):
            for name in stale:
                if name in files:
                    continue
                target = directory / name
                if target.is_file() or target.is_symlink():
                    target.unlink()
                    if target.parent != directory:
                        with contextlib.suppress(OSError):
                            target.parent.rmdir()  # only if now empty
            out = []
            for name in files:
                target = directory / name
                target.parent.mkdir(parents=True, exist_ok=True)
                _publish(tmp / name, target)
                out.append(target)
            _fsync_dir(directory)
        return out
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
