"""Exceptions raised for bad input, and the warning issued for questionable input.

Every error names the offending field and says how to fix it; the CLI prints the message on one
line (``ofdr: error: <field>: <what is wrong and how to fix it>``) and exits with status 2.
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


class OutputError(OfdrError):
    """An output location cannot take the files (checked before any work), or writing them failed."""


class ScenarioWarning(UserWarning):
    """A scenario is valid but probably not what was meant (the CLI prints ``ofdr: warning: ...``)."""


class CompileNotice(UserWarning):
    """Compiled code is being built on first use (it is cached on disk afterwards); the CLI prints
    ``ofdr: warning: ...``."""
