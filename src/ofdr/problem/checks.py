"""Validation helpers shared by the dataclasses at the library boundary."""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from pathlib import Path
from typing import cast

import numpy as np

from ofdr.errors import ScenarioError

#: Relative tolerance (to the largest entry) of the symmetry and positive semi-definiteness checks.
COV_RTOL = 1e-8

#: Largest magnitude accepted for any matrix entry, vector entry or coordinate of a scenario.
#: Products of a few such numbers stay far from float64 overflow (1.8e308); anything larger is a
#: unit mistake (rescale: metres and seconds keep the paper's numbers between 1e-4 and 1e2).
MAX_MAGNITUDE = 1e12

#: Shortest time step accepted (s): below a microsecond a step is a unit mistake (dt is in seconds).
MIN_DT = 1e-6

#: Memory the planner may reserve up front for the covariance cache and the tree's first block of
#: nodes (see :func:`planner_reserve_bytes`). A scenario that needs more is refused before any
#: work: such a horizon would take minutes per edge and fail allocating.
MEMORY_LIMIT_BYTES = 1 << 30

#: Relative tolerance of the rank tests (singular values below ``RANK_TOL · largest`` are zero).
RANK_TOL = 1e-9


def _check_magnitude(name: str, arr: np.ndarray, error: type[Exception]) -> None:
    if not np.all(np.isfinite(arr)):
        raise error(f"{name}: contains NaN or infinite entries")
    if arr.size and float(np.max(np.abs(arr))) > MAX_MAGNITUDE:
        k = np.unravel_index(int(np.argmax(np.abs(arr))), arr.shape)
        where = "[" + ", ".join(map(str, k)) + "]"
        raise error(
            f"{name}: entry {where} = {float(arr[k]):.3g} is beyond the limit ±{MAX_MAGNITUDE:.0e}; "
            "rescale the units (metres, seconds) so that entries stay moderate"
        )


def _reject_bool_or_str(name: str, value: object, what: str, error: type[Exception]) -> None:
    """Refuse booleans and strings anywhere in ``value`` (numpy would turn them into numbers)."""
    if isinstance(value, bool | np.bool_ | str | bytes):
        kind = "a boolean" if isinstance(value, bool | np.bool_) else "a string"
        raise error(f"{name}: expected {what}, got {kind} {value!r}")
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "bUS":
            raise error(f"{name}: expected {what}, got an array of {value.dtype}")
        if value.dtype.kind == "O":
            for v in value.ravel():
                _reject_bool_or_str(name, v, what, error)
        return
    if isinstance(value, list | tuple):
        for v in value:
            _reject_bool_or_str(name, v, what, error)


def shape_text(value: object) -> str:
    """How a message shows what was given in place of a matrix: ``2 x 3``, ``an empty list``, ..."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return "ragged rows"
    if arr.size == 0:
        return "an empty list" if arr.ndim == 1 else f"an empty {' x '.join(map(str, arr.shape))} matrix"
    if arr.ndim == 0:
        return "a scalar"
    if arr.ndim == 1:
        return f"a list of {arr.shape[0]} numbers (write a matrix as a list of rows)"
    return " x ".join(map(str, arr.shape))


def shape2(value: object) -> tuple[int, int] | None:
    """The (rows, columns) of a non-empty 2-D numeric value, None for anything else."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return None
    return (int(arr.shape[0]), int(arr.shape[1])) if arr.ndim == 2 and arr.size else None


def as_matrix(
    name: str,
    value: object,
    shape: tuple[int | None, int | None],
    error: type[Exception] = ScenarioError,
    why: str = "",
) -> np.ndarray:
    """Convert ``value`` to a finite float matrix of the given shape.

    Parameters
    ----------
    name : str
        Field name used in the error message.
    value : array_like
        The candidate matrix (booleans and strings are refused, not converted).
    shape : tuple of (int or None)
        Required shape; ``None`` accepts any size along that axis.
    why : str
        Where the required sizes come from, for the message (``4 rows: robot.A is 4 x 4``).

    Returns
    -------
    numpy.ndarray
        A read-only float64 copy, shape ``shape``.
    """
    _reject_bool_or_str(name, value, "a numeric matrix", error)
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise error(f"{name}: expected a numeric matrix, got {value!r}") from None
    if arr.ndim == 1 and shape[0] == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or any(s is not None and s != a for s, a in zip(shape, arr.shape, strict=True)) or (
            arr.size == 0 and shape[0] is None and shape[1] is None):
        want = ("a non-empty matrix" if shape == (None, None) else
                "shape " + " x ".join("any" if s is None else str(s) for s in shape))
        reason = f" ({why})" if why else ""
        raise error(f"{name}: expected {want}{reason}, got {shape_text(value)}; fix {name}")
    _check_magnitude(name, arr, error)
    arr.setflags(write=False)
    return arr


def as_vector(
    name: str, value: object, size: int | None, error: type[Exception] = ScenarioError
) -> np.ndarray:
    """Convert ``value`` to a finite float vector of length ``size`` (any length if None)."""
    _reject_bool_or_str(name, value, "a list of numbers", error)
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise error(f"{name}: expected a list of numbers, got {value!r}") from None
    if arr.ndim != 1 or (size is not None and arr.shape[0] != size):
        got = arr.shape[0] if arr.ndim == 1 else f"shape {arr.shape}"
        raise error(f"{name}: expected {size} numbers, got {got}")
    _check_magnitude(name, arr, error)
    arr.setflags(write=False)
    return arr


def check_coordinates(name: str, value: object, error: type[Exception] = ScenarioError) -> None:
    """Refuse non-finite or absurdly large coordinates of a region before it is built."""
    if value is None:
        return
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        return  # the polygon constructor reports the shape problem
    _check_magnitude(name, arr, error)


def as_real(name: str, value: object, error: type[Exception] = ScenarioError) -> float:
    """A real number (Python or numpy, not a boolean or string) as ``float``."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
        raise error(f"{name}: expected a number, got {value!r}")
    return float(value)


def check_dt(value: object) -> float:
    """``robot.dt``: a positive number of seconds, at least :data:`MIN_DT`."""
    dt = as_real("robot.dt", value)
    if not (np.isfinite(dt) and 0 < dt <= MAX_MAGNITUDE):
        raise ScenarioError(f"robot.dt: must be a positive number of seconds, got {value}")
    if dt < MIN_DT:
        raise ScenarioError(f"robot.dt: {value:g} s is below {MIN_DT:g} s (a microsecond), not a "
                            "time step a robot is controlled at; give dt in seconds (e.g. 0.1)")
    return dt


def as_int(name: str, value: object, error: type[Exception] = ScenarioError) -> int:
    """An integer (Python or numpy, not a boolean, float or string) as ``int``."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Integral):
        raise error(f"{name}: expected an integer, got {value!r}")
    return int(value)


def check_covariance(
    name: str, value: object, n: int, error: type[Exception] = ScenarioError, why: str = ""
) -> np.ndarray:
    """Validate a covariance matrix: shape ``(n, n)``, symmetric and PSD up to a relative tolerance.

    Returns the matrix, exactly symmetrised, as a read-only array.
    """
    arr = np.array(as_matrix(name, value, (n, n), error, why))
    if n == 0:
        arr.setflags(write=False)
        return arr
    scale = max(float(np.max(np.abs(arr))), 1e-300)
    if np.max(np.abs(arr - arr.T)) > COV_RTOL * scale:
        raise error(f"{name}: covariance must be symmetric (entry [i,j] must equal [j,i])")
    arr = 0.5 * (arr + arr.T)
    if n and np.min(np.linalg.eigvalsh(arr)) < -COV_RTOL * scale:
        raise error(
            f"{name}: covariance must be positive semi-definite (it has a negative eigenvalue "
            f"{np.min(np.linalg.eigvalsh(arr)):.3g})"
        )
    arr.setflags(write=False)
    return cast(np.ndarray, arr)


def check_index(name: str, value: Sequence[int], n: int) -> tuple[int, ...]:
    """Validate a tuple of distinct state indices in ``[0, n)``."""
    if isinstance(value, str | bytes):
        raise ScenarioError(f"{name}: expected a list of state indices, got {value!r}")
    idx = tuple(as_int(name, i) for i in value)
    if len(set(idx)) != len(idx) or any(i < 0 or i >= n for i in idx):
        raise ScenarioError(f"{name}: indices must be distinct and in [0, {n}), got {list(idx)}")
    return idx


def _rank(M: np.ndarray) -> tuple[int, np.ndarray]:
    """Numerical rank and an orthonormal basis (rows) of the row space of ``M``."""
    if M.size == 0:
        return 0, np.zeros((0, M.shape[1]))
    _, s, Vt = np.linalg.svd(M, full_matrices=False)
    r = int(np.sum(s > RANK_TOL * max(float(s[0]), 1e-300))) if s.size and s[0] > 0 else 0
    return r, Vt[:r]


def _normalised(blocks: list[np.ndarray]) -> list[np.ndarray]:
    """The blocks, each scaled to unit largest entry (keeps powers of A comparable)."""
    out = []
    for b in blocks:
        s = float(np.max(np.abs(b))) if b.size else 0.0
        out.append(b / s if s > 0 else b)
    return out


def uncontrollable_position(A: np.ndarray, B: np.ndarray, position_index: Sequence[int]) -> int:
    """Rank deficit of the position in the controllability matrix ``[B, AB, ..., A^(n-1) B]``.

    Zero when inputs can move the planar position anywhere (what steering to a sample needs);
    ``2`` when they cannot move it at all (for example ``B = 0``).
    """
    n = A.shape[0]
    blocks, Ak_B = [], B
    for _ in range(n):
        blocks.append(Ak_B)
        Ak_B = A @ Ak_B
    Kc = np.hstack(_normalised(blocks))
    r, _ = _rank(Kc[list(position_index)])
    return 2 - r


def unobservable_position(A: np.ndarray, C: np.ndarray, position_index: Sequence[int]) -> int:
    """How many position coordinates are not determined by the noise-free outputs ``y_0..y_(n-1)``.

    The position is observable when both unit rows ``e_px, e_py`` lie in the row space of the
    observability matrix ``[C; CA; ...; C A^(n-1)]``; otherwise its estimate never improves on the
    prior and its covariance grows without bound under process noise.
    """
    n = A.shape[0]
    blocks, C_Ak = [], C
    for _ in range(n):
        blocks.append(C_Ak)
        C_Ak = C_Ak @ A
    O = np.vstack(_normalised(blocks)) if C.shape[0] else np.zeros((0, n))
    _, basis = _rank(O)
    E = np.zeros((len(position_index), n))
    E[np.arange(len(position_index)), list(position_index)] = 1.0
    residual = E - (E @ basis.T) @ basis
    return int(np.sum(np.linalg.norm(residual, axis=1) > 1e-6))


def planner_reserve_bytes(horizon: int, nz: int, face_rows: int, p: int) -> int:
    """Memory the planner reserves before its first iteration, roughly, in bytes.

    The covariance cache holds per time index the joint covariance of true state and estimate
    ``(2 nz)²``, the filter covariance ``nz²``, the Kalman gain ``nz p`` and three copies of the
    face standard deviations, one per distinct face row (``face_rows``: on a map the pieces'
    faces share a few normals, :class:`ofdr.risk.checker.FaceStatistics`), for ``8 T + 1``
    indices (eight edges deep; it doubles as the tree deepens). The tree reserves 1024 nodes of
    ``T + 1`` means ``nz`` and step risks (it keeps no per-obstacle bounds).
    Everything is float64 (8 bytes).
    """
    cache = (8 * horizon + 1) * ((2 * nz) ** 2 + nz * nz + nz * p + 3 * face_rows)
    tree = 1024 * (horizon + 1) * (nz + 2)
    return 8 * (cache + tree)


def shown_path(path: object, limit: int = 100) -> str:
    """A path as messages show it: whole, or its start and end around ``…`` when very long."""
    text = str(path)
    if len(text) <= limit:
        return text
    return f"{text[:limit // 2]}…{text[-(limit // 2):]} ({len(text)} characters)"


def os_error_text(err: OSError, path: object = None) -> str:
    """One line for an OS error: the path it concerns, what is wrong and the fix when there is one."""
    import errno

    where = path if path is not None else err.filename
    why = err.strerror or str(err)
    why = why[:1].lower() + why[1:]  # "File name too long" reads as the rest of the sentence
    fix = {errno.ENAMETOOLONG: "; each name in a path may have at most 255 bytes (the whole path 4096): "
                               "give a shorter path",
           errno.EACCES: "; check the permissions or choose another path",
           errno.EPERM: "; check the permissions or choose another path",
           errno.EROFS: "; choose a path on a writable file system",
           errno.ENOSPC: "; free some space or choose another disk",
           errno.EISDIR: "; give a file, not a directory",
           errno.ENOTDIR: "; a part of the path is a file, not a directory: fix the path",
           errno.ELOOP: "; a symbolic link on the path loops: fix the link"}.get(err.errno or 0, "")
    return f"{why}{fix}" if where is None else f"{shown_path(where)}: {why}{fix}"


def read_text_file(path: Path, label: str, error: type[Exception], hint: str = "") -> str:
    """A file's UTF-8 text, or ``error`` saying it is missing or unreadable (``label`` names it).

    A UTF-8 byte-order mark (which some Windows editors write) is dropped.
    """
    import stat

    try:
        mode = Path(path).stat().st_mode
        if not stat.S_ISREG(mode) and not stat.S_ISDIR(mode):  # a device or pipe would never end
            what = ("a character device" if stat.S_ISCHR(mode) else "a block device" if stat.S_ISBLK(mode)
                    else "a named pipe" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode)
                    else "not a regular file")
            fix = hint or "; give the path of a file"
            raise error(f"{label} {shown_path(path)}: is {what}, not a file{fix}")
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise error(f"{label} {shown_path(path)}: not found{hint}") from None
    except OSError as err:
        raise error(f"{label} {os_error_text(err, path)}") from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise error(f"{label} {shown_path(path)}: not UTF-8 text (byte {err.start}); save it as "
                    "UTF-8") from None
