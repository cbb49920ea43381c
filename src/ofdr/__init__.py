"""ofdr: output-feedback, distributionally robust risk-bounded motion planning (OFDR-RRT*)."""

from __future__ import annotations

__version__ = "0.1.0"

from ofdr import run, sweep  # noqa: E402  (packages; callable: ofdr.run(...), ofdr.sweep(spec, out=...))
from ofdr.api import plan  # noqa: E402
from ofdr.errors import OfdrError, OptionError, ResultFileError, ScenarioError  # noqa: E402
from ofdr.options import PlannerOptions  # noqa: E402
from ofdr.problem import builtin as scenarios  # noqa: E402
from ofdr.problem.scenario import Controller, Obstacle, RobotModel, Scenario  # noqa: E402
from ofdr.results.result import PathData, PlanResult  # noqa: E402

__all__ = [
    "__version__", "plan", "PlannerOptions", "PlanResult", "PathData", "Scenario", "RobotModel",
    "Controller", "Obstacle", "scenarios", "OfdrError", "OptionError", "ScenarioError",
    "ResultFileError", "sweep", "run",
]
