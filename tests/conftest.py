"""Shared fixtures: small scenarios that plan quickly; interrupting an ``ofdr`` subprocess."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

import ofdr
from ofdr.problem.geometry import ConvexPolygon
from ofdr.problem.scenario import Obstacle

#: The project's documentation: the README and the pages of ``docs/`` (the site's sources).
ROOT = Path(__file__).resolve().parents[1]
DOC_FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def documentation_text() -> str:
    """The README and every ``docs/*.md`` page, one after the other (what a reader can find)."""
    return "\n\n".join(f.read_text() for f in DOC_FILES)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Under pytest-xdist (``-n``), the tests marked slow go first (stable order otherwise): the
    longest of them then runs beside the short ones instead of ending the run alone."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        items.sort(key=lambda item: item.get_closest_marker("slow") is None)


@pytest.fixture(scope="session")
def paper() -> ofdr.Scenario:
    return ofdr.scenarios.paper()


@pytest.fixture(scope="session")
def one_obstacle() -> ofdr.Scenario:
    """The paper's robot in a 2 m x 2 m room with a single obstacle between start and goal."""
    base = ofdr.scenarios.paper()
    return base.replace(
        name="one-obstacle",
        workspace=ConvexPolygon.box(-1.0, 1.0, -0.2, 1.8, "workspace"),
        goal=ConvexPolygon.box(-0.2, 0.2, 1.3, 1.6, "goal"),
        obstacles=(Obstacle(ConvexPolygon.rect(-0.4, 0.6, 0.6, 0.25, "O1"), "O1"),),
    )


def rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def assert_same(a, b, where: str = "") -> None:
    """Field-by-field equality of (nested) dataclasses, arrays included (dtype and shape too)."""
    from dataclasses import fields

    if hasattr(a, "__dataclass_fields__"):
        assert type(a) is type(b), where
        for f in fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape, where
        assert np.array_equal(a, b), where
    elif isinstance(a, list | tuple) and a and hasattr(a[0], "__dataclass_fields__"):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


#: How long a subprocess may take to reach its loop, or to finish after Ctrl-C (s). Generous: on a
#: loaded machine start-up (imports, loading or compiling numba's code) can take minutes.
DEADLINE_S = 600.0


def sigint_as_at_a_terminal() -> None:
    """``preexec_fn`` for a child that is to be interrupted: SIGINT back to its default. A test
    runner started in the background by a non-interactive shell (``cmd &``, nohup) has SIGINT
    ignored, an ignored signal is inherited across exec, and Python then installs no
    KeyboardInterrupt handler: the child would never see the Ctrl-C the test sends."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def interrupt_when_ready(argv: list[str], where: Path) -> tuple[int, str, str]:
    """Run ``argv`` (an ``ofdr`` command) with ``OFDR_READY_FILE`` set, wait for the file (the loop
    has begun), send SIGINT, and return the exit status, stdout and stderr. No fixed sleep: the
    signal goes once the program says it is ready, however loaded the machine is."""
    where.mkdir(parents=True, exist_ok=True)
    ready, out, err = where / "ready", where / "stdout", where / "stderr"
    env = {**os.environ, "OFDR_READY_FILE": str(ready)}
    with open(out, "w") as fo, open(err, "w") as fe:  # files, not pipes: nothing can block on output
        proc = subprocess.Popen(argv, stdout=fo, stderr=fe, text=True, env=env,
                                preexec_fn=sigint_as_at_a_terminal)
        try:
            deadline = time.monotonic() + DEADLINE_S
            while not ready.exists():
                if proc.poll() is not None:
                    pytest.fail(f"exited with {proc.returncode} before it was ready: {err.read_text()}")
                if time.monotonic() > deadline:
                    pytest.fail(f"not ready after {DEADLINE_S:.0f} s: {err.read_text()}")
                time.sleep(0.05)
            proc.send_signal(signal.SIGINT)
            code = proc.wait(timeout=DEADLINE_S)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return code, out.read_text(), err.read_text()
