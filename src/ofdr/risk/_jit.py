"""numba's ``njit`` when numba is installed (``pip install 'ofdr[fast]'``), else the identity."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])

try:  # pragma: no cover - exercised where numba is installed
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    numba = None
    HAVE_NUMBA = False


def njit(f: F) -> F:
    """Compile ``f`` with numba (cached on disk) when available; plain Python otherwise."""
    if HAVE_NUMBA:
        return numba.njit(cache=True, fastmath=False)(f)  # type: ignore[no-any-return]
    return f
