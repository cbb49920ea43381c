"""ofdr: output-feedback, distributionally robust risk-bounded motion planning (OFDR-RRT*).

The public names load on first use (PEP 562), so that ``import ofdr`` is fast: it imports
neither numba nor the planner; ``ofdr.plan`` (or any other name below) imports what it needs.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

if TYPE_CHECKING:
    from ofdr import run, sweep  # packages; callable: ofdr.run(...), ofdr.sweep(spec, out=...)
    from ofdr.api import plan
    from ofdr.controller import Controller, ControllerError
    from ofdr.errors import OfdrError, OptionError, OutputError, ResultFileError, ScenarioError
    from ofdr.options import PlannerOptions
    from ofdr.problem import builtin as scenarios
    from ofdr.problem.robots import Bicycle, DiffDrive, Robot, Unicycle
    from ofdr.problem.scenario import LQRWeights, Obstacle, RobotModel, Scenario
    from ofdr.results.result import PathData, PlanResult

#: Public name -> (module, attribute in it; None: the module itself).
_LAZY: dict[str, tuple[str, str | None]] = {
    "plan": ("ofdr.api", "plan"),
    "PlannerOptions": ("ofdr.options", "PlannerOptions"),
    "PlanResult": ("ofdr.results.result", "PlanResult"),
    "PathData": ("ofdr.results.result", "PathData"),
    "Scenario": ("ofdr.problem.scenario", "Scenario"),
    "RobotModel": ("ofdr.problem.scenario", "RobotModel"),
    "Robot": ("ofdr.problem.robots", "Robot"),
    "Unicycle": ("ofdr.problem.robots", "Unicycle"),
    "Bicycle": ("ofdr.problem.robots", "Bicycle"),
    "DiffDrive": ("ofdr.problem.robots", "DiffDrive"),
    "LQRWeights": ("ofdr.problem.scenario", "LQRWeights"),
    "Controller": ("ofdr.controller", "Controller"),
    "ControllerError": ("ofdr.controller", "ControllerError"),
    "Obstacle": ("ofdr.problem.scenario", "Obstacle"),
    "scenarios": ("ofdr.problem.builtin", None),
    "OfdrError": ("ofdr.errors", "OfdrError"),
    "OptionError": ("ofdr.errors", "OptionError"),
    "ScenarioError": ("ofdr.errors", "ScenarioError"),
    "ResultFileError": ("ofdr.errors", "ResultFileError"),
    "OutputError": ("ofdr.errors", "OutputError"),
    "sweep": ("ofdr.sweep", None),
    "run": ("ofdr.run", None),
}

__all__ = [
    "__version__", "plan", "PlannerOptions", "PlanResult", "PathData", "Scenario", "RobotModel",
    "Robot", "Unicycle", "Bicycle", "DiffDrive",
    "LQRWeights", "Controller", "ControllerError", "Obstacle", "scenarios", "OfdrError", "OptionError",
    "ScenarioError",
    "ResultFileError", "OutputError", "sweep", "run",
]


if not TYPE_CHECKING:  # to type checkers the names are the imports above (a typo stays an error)

    def __getattr__(name: str) -> Any:
        """The public names, imported on first use (then kept in the module's namespace)."""
        try:
            module, attr = _LAZY[name]
        except KeyError:
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
        value = importlib.import_module(module)
        if attr is not None:
            value = getattr(value, attr)
        globals()[name] = value
        return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
