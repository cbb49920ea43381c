"""What every command that runs shares: Ctrl-C as a stop request, the ready file the tests wait for,
progress bars, slow-step notices and the note of an interrupted run."""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from ofdr.errors import OptionError

#: Exit status of every command stopped by Ctrl-C (128 + SIGINT, the shell's convention), whether
#: it wrote what finished (marked ``"interrupted": true``) or was aborted by a second Ctrl-C.
EXIT_INTERRUPTED = 130
#: ``ofdr plan --require-certified``: no path, or a nonlinear plan whose beliefs are not certified.
EXIT_NOT_CERTIFIED = 3


class _Stopper:
    """Turns Ctrl-C into a stop request the planner sees between iterations."""

    def __init__(self) -> None:
        self.stop = False
        self._old: signal._HANDLER = None  # typeshed's alias for what signal.signal returns / takes

    def __enter__(self) -> _Stopper:
        def handler(signum: int, frame: object) -> None:
            if self.stop:  # second Ctrl-C: give up at once
                raise KeyboardInterrupt
            self.stop = True
            print("\nofdr: stopping after this iteration (Ctrl-C again to abort)", file=sys.stderr)

        self._old = signal.signal(signal.SIGINT, handler)
        return self

    def __exit__(self, *exc: object) -> None:
        signal.signal(signal.SIGINT, self._old)


_ready = False


def _mark_ready() -> None:
    """Create the file ``$OFDR_READY_FILE`` names (if set), once per process, at the first progress
    report of a loop: set-up is over and Ctrl-C now stops cleanly. Tests wait for it (no sleeps)."""
    global _ready
    path = os.environ.get("OFDR_READY_FILE")
    if _ready or not path:
        return
    _ready = True
    try:
        Path(path).write_text(f"{os.getpid()}\n")
    except OSError as err:
        print(f"ofdr: warning: OFDR_READY_FILE: cannot write {path!r} ({err.strerror})", file=sys.stderr)


class _NoBar:
    """What the commands use of a tqdm bar, doing nothing (tqdm is not imported when not shown)."""

    n = 0

    def __enter__(self) -> _NoBar:
        return self

    def __exit__(self, *exc: object) -> None:
        pass

    def update(self, k: int) -> None:
        self.n += k


def _bar(show: bool, **kwargs: Any) -> Any:
    """A tqdm progress bar on stderr, or (not shown) a :class:`_NoBar`."""
    if not show:
        return _NoBar()
    from tqdm import tqdm  # lazy: start-up time (tqdm is imported only when a bar is shown)

    return tqdm(leave=False, file=sys.stderr, **kwargs)


#: A step still running after this many seconds says so on stderr (one line), and again when it is
#: done; ``OFDR_SLOW_STEP_S`` in the environment overrides it (0: every step says so at once).
SLOW_STEP_S = 3.0


@contextmanager
def _step(what: str, quiet: bool) -> Iterator[None]:
    """Say ``ofdr: <what> ...`` on stderr if the step is still running after :data:`SLOW_STEP_S`
    (where no progress bar shows it: set-up of a big scenario, planning into a log, drawing
    figures), and ``ofdr: <what>: done in X s`` at its end once it has said so."""
    if quiet:
        yield
        return
    text = os.environ.get("OFDR_SLOW_STEP_S", "").strip()
    try:
        delay = float(text) if text else SLOW_STEP_S
        if delay != delay:  # NaN
            raise ValueError
    except ValueError:
        raise OptionError(f"OFDR_SLOW_STEP_S: must be a number of seconds, got {text!r} (unset it for "
                          f"the default, {SLOW_STEP_S:g})") from None
    lock, said = threading.Lock(), []
    t0 = time.perf_counter()

    def say() -> None:
        with lock:
            said.append(True)
            print(f"ofdr: {what} ...", file=sys.stderr, flush=True)

    timer = None
    if delay <= 0:
        say()
    else:
        timer = threading.Timer(delay, say)
        timer.daemon = True
        timer.start()
    try:
        yield
    finally:
        if timer is not None:
            timer.cancel()
        with lock:  # a line being printed now is finished first
            if said:
                print(f"ofdr: {what}: done in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)


def _interrupted_note(what: str, out: str | None) -> str:
    if out:
        return f"ofdr: interrupted{what}; writing what was found"
    return f"ofdr: interrupted{what}; showing what was found (nothing is written without --out)"
