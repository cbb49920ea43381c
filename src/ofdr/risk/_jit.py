"""numba's ``njit`` when numba is installed (``pip install 'ofdr[fast]'``), else the identity.

Setting the environment variable ``OFDR_DISABLE_NUMBA=1`` makes ofdr behave as if numba were not
installed (the numpy reference everywhere); CI runs the test suite both ways.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])

numba: Any
try:  # pragma: no cover - exercised where numba is installed
    if os.environ.get("OFDR_DISABLE_NUMBA", "") not in ("", "0"):
        raise ImportError("disabled by OFDR_DISABLE_NUMBA")
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    numba = None
    HAVE_NUMBA = False


def njit(f: F) -> F:
    """Compile ``f`` with numba (cached on disk) when available; plain Python otherwise.

    Without a writable cache location (a read-only install and no writable home) numba refuses
    ``cache=True``; the function is then compiled per process instead.
    """
    if HAVE_NUMBA:
        try:
            return numba.njit(cache=True, fastmath=False)(f)
        except RuntimeError:  # "cannot cache function ...: no locator available"
            return numba.njit(cache=False, fastmath=False)(f)
    return f
