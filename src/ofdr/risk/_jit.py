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

**Where numba caches ofdr's kernels.** numba's own cache checks only the source file of the
function it loads, not the callees compiled into it from other files: after an edit of
``belief/nonlinear/ilqr.py`` the cached planner loop would go on linking the old iLQR. So ofdr's
kernels are cached in a directory of their own per version of the kernel sources,
``ROOT/ofdr-<install>-<kernel_sources_fingerprint()>`` (:func:`numba_cache_dir`): an edit of any
kernel source file gives a new, empty directory; the same sources (``ofdr compile``, then the
tests, as CI runs them) the same directory. ``ROOT`` is ``NUMBA_CACHE_DIR`` when set, else
``__pycache__/numba`` in the package (a writable install) or ``~/.cache/ofdr/numba`` (or under
``XDG_CACHE_HOME``). Directories of older sources of the same install are pruned: the newest
:data:`CACHE_KEEP` stay, and none that a process used in the last :data:`CACHE_GRACE_SECONDS`. numba is
taught this location (:func:`_install_locator`) when ofdr first imports it — only for functions in
ofdr's own files; any other numba code of the process caches where numba would put it.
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


#: Directories of older kernel sources (of the same install) kept in numba's cache root.
CACHE_KEEP = 3
#: A directory used this recently (s) is never pruned (a process may still be writing to it).
CACHE_GRACE_SECONDS = 600.0
_PACKAGE = Path(__file__).resolve().parents[1]
#: Files compiled into kernels without an ``@njit`` of their own (the compiled loop's tuple types,
#: the belief seam's overloads): they key the cache directory too.
COMPILED_ALSO = ("planning/loop/state.py", "belief/edge_kernels.py")
_INSTALLED = False


def _numba() -> Any:
    """The numba module (imported now if it was not yet), with ofdr's cache locator installed."""
    import numba

    if not _INSTALLED:
        _install_locator()
    return numba


def _cache_root() -> Path:
    """Where the directories of :func:`numba_cache_dir` live (see the module doc)."""
    env = os.environ.get("NUMBA_CACHE_DIR", "")
    if env:
        return Path(env)
    if os.access(_PACKAGE, os.W_OK):
        return _PACKAGE / "__pycache__" / "numba"
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "ofdr" / "numba"


def _install_key() -> str:
    """A short hash of the package's location: installs sharing a cache root prune only their own."""
    import hashlib

    return hashlib.sha256(str(_PACKAGE).encode()).hexdigest()[:8]


@functools.cache
def numba_cache_dir() -> str:
    """The directory numba caches ofdr's kernels in, for this process (see the module doc): keyed on
    :func:`kernel_sources_fingerprint` as it was at the first call. Created, marked as used now,
    and older sources' directories of this install pruned."""
    root = _cache_root()
    prefix = f"ofdr-{_install_key()}-"
    path = root / f"{prefix}{kernel_sources_fingerprint(COMPILED_ALSO)}"
    try:
        path.mkdir(parents=True, exist_ok=True)
        (path / "last-used").touch()  # the prune's clock (a directory's mtime moves only with its entries)
        _prune(root, prefix, path)
    except OSError:  # an unwritable root: numba falls back to its own locations (_OfdrLocator)
        pass
    return str(path)


def _prune(root: Path, prefix: str, current: Path) -> None:
    """Remove this install's directories of older sources but the newest :data:`CACHE_KEEP`
    (and any used within :data:`CACHE_GRACE_SECONDS`)."""
    import shutil
    import time

    def used(p: Path) -> float:
        try:
            return (p / "last-used").stat().st_mtime
        except OSError:
            return 0.0

    others = sorted((p for p in root.glob(f"{prefix}*") if p != current and p.is_dir()), key=used,
                    reverse=True)
    now = time.time()
    for old in others[CACHE_KEEP:]:
        if now - used(old) >= CACHE_GRACE_SECONDS:
            shutil.rmtree(old, ignore_errors=True)


def _install_locator() -> None:
    """Put :func:`numba_cache_dir` first in numba's cache locators, for ofdr's source files only.

    A locator is numba's (semi-private) way to choose a function's cache directory; numba asks its
    locators in order when a ``cache=True`` function is created, and the first that can (an
    existing, writable directory) wins. If numba has changed that interface, ofdr's kernels are
    cached where numba's own locators put them (the old behaviour)."""
    global _INSTALLED
    _INSTALLED = True
    try:
        from numba.core import caching

        mod: Any = caching
        # public names in newer numba, "_"-prefixed in older
        base: Any = getattr(mod, "UserProvidedCacheLocator", None) or mod._UserProvidedCacheLocator
        impl: Any = getattr(mod, "CacheImpl", None) or mod._CacheImpl
        locators: list[Any] = impl._locator_classes
    except (ImportError, AttributeError):  # pragma: no cover - a numba without the interface
        return
    package = str(_PACKAGE) + os.sep

    class _OfdrLocator(base):  # type: ignore[misc]  # numba is untyped
        """numba's user-directory locator with :func:`numba_cache_dir` as the directory."""

        def __init__(self, py_func: Any, py_file: str) -> None:
            self._py_file = py_file
            self._lineno = py_func.__code__.co_firstlineno
            self._cache_path = os.path.join(numba_cache_dir(), self.get_suitable_cache_subpath(py_file))

        @classmethod
        def from_function(cls, py_func: Any, py_file: str) -> Any:
            if not os.path.abspath(py_file).startswith(package):
                return None  # not ofdr's: numba's own locators
            self = cls(py_func, py_file)
            try:
                self.ensure_cache_path()
            except OSError:  # not writable: numba's own locators
                return None
            return self

    if not any(getattr(c, "__name__", "") == "_OfdrLocator" for c in locators):
        locators.insert(0, _OfdrLocator)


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
