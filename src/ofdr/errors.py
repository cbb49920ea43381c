"""Exceptions raised for bad input.

Every error names the offending field and says how to fix it; the CLI prints the message on one
line and exits with status 2.
"""

from __future__ import annotations


class OfdrError(ValueError):
    """Base class of all input errors raised by ofdr."""


class ScenarioError(OfdrError):
    """A scenario (model, obstacles, workspace, goal, start) is invalid."""


class OptionError(OfdrError):
    """A planner option is out of range or incompatible with another option."""


class ResultFileError(OfdrError):
    """A result file is missing, unreadable or inconsistent with its model."""
