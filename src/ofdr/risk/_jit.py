"""numba's ``njit`` when numba is installed (``pip install 'ofdr[fast]'``), else the identity.

Setting the environment variable ``OFDR_DISABLE_NUMBA=1`` makes ofdr behave as if numba were not
installed (the numpy reference everywhere); CI runs the test suite both ways.

numba is imported on first use, not here: importing it costs 0.5-1 s (several seconds on a busy
machine), so ``import ofdr``, ``ofdr --help`` and ``ofdr scenarios`` must not. :func:`njit`
therefore returns a :class:`LazyDispatcher`, which builds numba's dispatcher (importing numba) the
first time the function is called, compiled into a caller, or asked for a dispatcher attribute
(``signatures``, ``_cache``, ...). ``numba`` (this module's attribute, as ``from ofdr.risk._jit
import numba``) imports numba when it is asked for. ``HAVE_NUMBA`` says whether numba is installed
(found, not imported): an installed numba that fails to import now fails at the first compiled call
instead of being ignored.
"""

from __future__ import annotations

import functools
import importlib.util
import os
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar, cast

F = TypeVar("F", bound=Callable[..., Any])


def _numba_wanted() -> bool:
    if os.environ.get("OFDR_DISABLE_NUMBA", "") not in ("", "0"):
        return False  # disabled by OFDR_DISABLE_NUMBA
    try:
        return importlib.util.find_spec("numba") is not None  # found, not imported
    except (ImportError, ValueError):  # pragma: no cover - a broken install
        return False


HAVE_NUMBA = _numba_wanted()
_LOCK = threading.Lock()  # one dispatcher per function, also when threads race to the first call


def _numba() -> Any:
    """The numba module (imported now if it was not yet)."""
    import numba

    return numba


def _dispatcher(f: Callable[..., Any], inline: bool = False, nrt: bool = True) -> Any:
    """numba's dispatcher of ``f`` (compiled lazily by numba, cached on disk); ``inline``: numba
    inlines it into every compiled caller (``inline="always"``).

    Without a writable cache location (a read-only install and no writable home) numba refuses
    ``cache=True``; the function is then compiled per process instead.
    """
    numba = _numba()
    extra: dict[str, Any] = {"inline": "always"} if inline else {}
    if not nrt:
        extra["_nrt"] = False
    try:
        return numba.njit(cache=True, fastmath=False, **extra)(f)
    except RuntimeError:  # "cannot cache function ...: no locator available"
        return numba.njit(cache=False, fastmath=False, **extra)(f)


class LazyDispatcher:
    """A numba-compiled function whose dispatcher (and numba) is created on first use.

    Called, it calls the dispatcher; any other attribute (``signatures``, ``_cache``,
    ``_numba_type_``, by which numba types it as a global of a function being compiled) is the
    dispatcher's. ``py_func`` is the Python function (without importing numba).
    """

    __slots__ = ("py_func", "_disp", "_inline", "_nrt", "__dict__", "__weakref__")

    def __init__(self, f: Callable[..., Any], inline: bool = False, nrt: bool = True) -> None:
        self.py_func = f
        self._disp: Any = None
        self._inline = inline
        self._nrt = nrt
        for name in ("__module__", "__name__", "__qualname__", "__doc__"):
            setattr(self, name, getattr(f, name, None))
        self.__wrapped__ = f

    def dispatcher(self) -> Any:
        """numba's dispatcher (created, and numba imported, on the first request)."""
        d = self._disp
        if d is None:
            with _LOCK:
                if self._disp is None:
                    self._disp = _dispatcher(self.py_func, self._inline, self._nrt)
                d = self._disp
        return d

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        d = self._disp
        if d is None:
            d = self.dispatcher()
        return d(*args, **kwargs)

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__") and name.endswith("__"):  # copy, pickle and friends: not a dispatcher's
            raise AttributeError(name)
        return getattr(self.dispatcher(), name)

    def __reduce__(self) -> tuple[Any, tuple[str, str]]:
        return _by_name, (self.py_func.__module__, self.py_func.__qualname__)

    def __repr__(self) -> str:
        state = "not loaded" if self._disp is None else "loaded"
        return f"<ofdr lazy numba function {self.py_func.__module__}.{self.py_func.__qualname__} ({state})>"


def _by_name(module: str, qualname: str) -> Any:
    """Unpickle a :class:`LazyDispatcher`: the module's attribute of that name."""
    obj: Any = importlib.import_module(module)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    return obj


def njit(f: F) -> F:
    """Compile ``f`` with numba (cached on disk, on first use) when available; plain Python otherwise."""
    if HAVE_NUMBA:
        return cast(F, LazyDispatcher(f))
    return f


def njit_leaf(f: F) -> F:
    """:func:`njit` for a function that allocates nothing (no numba runtime: no reference counting
    of the arrays passed to it, which numba does not always prune in hot loops). Called, not
    inlined, by compiled code."""
    if HAVE_NUMBA:
        return cast(F, LazyDispatcher(f, nrt=False))
    return f


def njit_inline(f: F) -> F:
    """:func:`njit`, inlined by numba into the compiled functions that call it (small helpers of
    hot loops: no call, and no reference counting of the array views passed to it)."""
    if HAVE_NUMBA:
        return cast(F, LazyDispatcher(f, inline=True))
    return f


@functools.cache
def _kernel_files() -> tuple[str, ...]:
    """Paths (relative to the package) of the source files that define ``@njit`` kernels."""
    root = Path(__file__).resolve().parents[1]
    return tuple(sorted(p.relative_to(root).as_posix() for p in root.rglob("*.py")
                        if "@njit" in p.read_text(encoding="utf-8")))


def kernel_sources_fingerprint(extra: tuple[str, ...] = ()) -> str:
    """A hash of numba's and Python's versions, the package's location and the path, mtime and
    size of every source file with an ``@njit`` kernel (plus ``extra`` paths, relative to the
    package): the key of every "compiled and cached" marker. numba's own cache checks only the
    file of the function it caches, not callees inlined from other files; a marker keyed on all
    kernel files is rebuilt after any kernel edit."""
    import hashlib
    import sys

    root = Path(__file__).resolve().parents[1]
    version = _numba().__version__ if HAVE_NUMBA else "none"
    h = hashlib.sha256(f"{version} {sys.version} {root}".encode())
    for rel in sorted(set(_kernel_files()) | set(extra)):
        st = (root / rel).stat()
        h.update(f"{rel} {st.st_mtime_ns} {st.st_size}".encode())
    return h.hexdigest()[:20]


def loaded() -> bool:
    """Whether numba has been imported into this process."""
    import sys

    return "numba" in sys.modules


def __getattr__(name: str) -> Any:
    """``numba``: the module, imported on first request (None without numba)."""
    if name == "numba":
        return _numba() if HAVE_NUMBA else None
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
