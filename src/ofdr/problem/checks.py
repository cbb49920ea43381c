"""Validation helpers shared by the dataclasses at the library boundary."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ofdr.errors import ScenarioError

#: Relative tolerance for symmetry and positive semi-definiteness checks.
REL_TOL = 1e-9


def as_matrix(
    name: str,
    value: object,
    shape: tuple[int | None, int | None],
    error: type[Exception] = ScenarioError,
) -> np.ndarray:
    """Convert ``value`` to a finite float matrix of the given shape.

    Parameters
    ----------
    name : str
        Field name used in the error message.
    value : array_like
        The candidate matrix.
    shape : tuple of (int or None)
        Required shape; ``None`` accepts any size along that axis.

    Returns
    -------
    numpy.ndarray
        A read-only float64 copy, shape ``shape``.
    """
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise error(f"{name}: expected a numeric matrix, got {value!r}") from None
    if arr.ndim == 1 and shape[0] == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or any(s is not None and s != a for s, a in zip(shape, arr.shape, strict=True)):
        want = " x ".join("any" if s is None else str(s) for s in shape)
        got = " x ".join(map(str, arr.shape)) if arr.ndim else "a scalar"
        raise error(f"{name}: expected shape {want}, got {got}; fix the matrix dimensions")
    if not np.all(np.isfinite(arr)):
        raise error(f"{name}: contains NaN or infinite entries")
    arr.setflags(write=False)
    return arr


def as_vector(
    name: str, value: object, size: int | None, error: type[Exception] = ScenarioError
) -> np.ndarray:
    """Convert ``value`` to a finite float vector of length ``size`` (any length if None)."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise error(f"{name}: expected a list of numbers, got {value!r}") from None
    if arr.ndim != 1 or (size is not None and arr.shape[0] != size):
        got = arr.shape[0] if arr.ndim == 1 else f"shape {arr.shape}"
        raise error(f"{name}: expected {size} numbers, got {got}")
    if not np.all(np.isfinite(arr)):
        raise error(f"{name}: contains NaN or infinite entries")
    arr.setflags(write=False)
    return arr


def check_covariance(
    name: str, value: object, n: int, error: type[Exception] = ScenarioError
) -> np.ndarray:
    """Validate a covariance matrix: shape ``(n, n)``, symmetric and PSD up to a relative tolerance.

    Returns the matrix, exactly symmetrised, as a read-only array.
    """
    arr = np.array(as_matrix(name, value, (n, n), error))
    if n == 0:
        arr.setflags(write=False)
        return arr
    scale = max(float(np.max(np.abs(arr))), 1e-300)
    if np.max(np.abs(arr - arr.T)) > 1e-8 * scale:
        raise error(f"{name}: covariance must be symmetric (entry [i,j] must equal [j,i])")
    arr = 0.5 * (arr + arr.T)
    if n and np.min(np.linalg.eigvalsh(arr)) < -1e-8 * scale:
        raise error(
            f"{name}: covariance must be positive semi-definite (it has a negative eigenvalue "
            f"{np.min(np.linalg.eigvalsh(arr)):.3g})"
        )
    arr.setflags(write=False)
    return arr


def check_index(name: str, value: Sequence[int], n: int) -> tuple[int, ...]:
    """Validate a tuple of distinct state indices in ``[0, n)``."""
    idx = tuple(int(i) for i in value)
    if len(set(idx)) != len(idx) or any(i < 0 or i >= n for i in idx):
        raise ScenarioError(f"{name}: indices must be distinct and in [0, {n}), got {list(idx)}")
    return idx


def read_text_file(path: Path, label: str, error: type[Exception], hint: str = "") -> str:
    """A file's UTF-8 text, or ``error`` saying it is missing or unreadable (``label`` names it)."""
    try:
        return Path(path).read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise error(f"{label} {path}: not found{hint}") from None
    except (OSError, UnicodeDecodeError) as err:
        raise error(f"{label} {path}: cannot be read ({err})") from None
