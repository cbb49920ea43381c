"""When a planning run stops: composable termination conditions (as OMPL's).

A condition is asked after every iteration and answers with a reason to stop (a short string) or
``None``. Combine them with ``|`` (stop when any says so). The planner records the reason.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

#: Reasons that count as an interruption (a stop request), not a normal end.
INTERRUPTING = frozenset({"callback", "stop-request"})


class Termination:
    """Base class: ``reason(iteration, planner) -> str | None``; ``start()`` at the run's start."""

    def start(self) -> None:
        """Called once when a run starts (resets clocks and counters)."""

    def reason(self, iteration: int, planner: Any) -> str | None:
        """Why to stop after iteration number ``iteration`` (counted over the planner's life,
        from 1), or None to go on. Called exactly once per iteration."""
        raise NotImplementedError

    def __or__(self, other: Termination) -> Termination:
        return AnyOf(self, other)


class AnyOf(Termination):
    """Stops when any of its conditions does (the first one's reason is reported)."""

    def __init__(self, *conditions: Termination) -> None:
        self.conditions: list[Termination] = []
        for c in conditions:
            self.conditions.extend(c.conditions if isinstance(c, AnyOf) else [c])

    def start(self) -> None:
        for c in self.conditions:
            c.start()

    def reason(self, iteration: int, planner: Any) -> str | None:
        for c in self.conditions:
            r = c.reason(iteration, planner)
            if r is not None:
                return r
        return None


class IterationLimit(Termination):
    """Stops after ``n`` iterations of the run (counted from ``start()``)."""

    def __init__(self, n: int) -> None:
        self.n = n
        self._done = 0

    def start(self) -> None:
        self._done = 0

    def reason(self, iteration: int, planner: Any) -> str | None:
        self._done += 1
        return "iterations" if self._done >= self.n else None


class TimeLimit(Termination):
    """Stops once ``seconds`` of wall time have passed since the run started."""

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds
        self._t0 = time.perf_counter()

    def start(self) -> None:
        self._t0 = time.perf_counter()

    def reason(self, iteration: int, planner: Any) -> str | None:
        return "time_budget" if time.perf_counter() - self._t0 >= self.seconds else None


class CallbackCondition(Termination):
    """Stops when ``callback(iteration, planner)`` returns True (an interruption)."""

    def __init__(self, callback: Callable[[int, Any], bool | None]) -> None:
        self.callback = callback

    def reason(self, iteration: int, planner: Any) -> str | None:
        return "callback" if self.callback(iteration, planner) else None
