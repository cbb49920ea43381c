"""The planner options' flags and the command line's argument types.

Every field of :class:`~ofdr.options.PlannerOptions` is a flag of ``plan`` and ``compare`` (and, but
``--seed``, of ``run``), generated from the options table (:mod:`ofdr.options`); switches such as
``--no-rewire`` and ``--no-max-step`` set an option to its other value or to none. The argument types
turn a flag's text into its value or refuse it in one line naming the flag.
"""

from __future__ import annotations

import argparse
from dataclasses import fields
from decimal import Decimal, InvalidOperation
from typing import Any

from ofdr.errors import OptionError
from ofdr.options import PlannerOptions, choices, flag_names, option_specs


def _number_or_none(text: str) -> float | str:
    """A float, or the string ``"none"`` (no limit) that :class:`PlannerOptions` understands."""
    if text.strip().lower() == "none":
        return "none"
    return float(text)


_number_or_none.__name__ = "number (or none)"


def _integer(text: str) -> int:
    """An integer flag's value: ``100``, ``1e2``, ``1_000`` or ``1.0e3`` (a whole number however it is
    written, as ``--samples`` takes it); ``1.5`` and ``abc`` are refused naming the flag."""
    try:
        value = Decimal(text.strip().replace("_", ""))
    except InvalidOperation:
        value = None
    if value is None or not value.is_finite() or value != value.to_integral_value():
        raise argparse.ArgumentTypeError(f"expected a whole number (e.g. 100 or 1e2), got {text!r}")
    if value.adjusted() > 40:  # beyond every range below (seeds stop at 2**64 - 1, about 1.8e19)
        raise argparse.ArgumentTypeError(f"{text!r} is far beyond any accepted value; give a smaller number")
    return int(value)


def _seconds(text: str) -> float:
    """A positive, finite number of seconds."""
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (value > 0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds (e.g. 10), got {text!r}")
    return value


def _option_flags() -> tuple[list[tuple[str, dict[str, Any]]], dict[str, tuple[str, Any]]]:
    """The planner options' flags, generated from the options table (:mod:`ofdr.options`), and the
    switches among them: destination -> (option, value it sets)."""
    flags: list[tuple[str, dict[str, Any]]] = []
    switches: dict[str, tuple[str, Any]] = {}
    defaults = {f.name: f.default for f in fields(PlannerOptions)}
    for name, spec in option_specs().items():
        names, default = flag_names(name), defaults[name]
        if not names:
            continue
        if spec.kind == "bool":  # a switch to the other value: --no-rewire
            dest = names[0][2:].replace("-", "_")
            switches[dest] = (name, not default)
            flags.append((names[0], dict(action="store_true",
                                         help=f"{spec.help}: {'off' if default else 'on'} "
                                         f"(default {'on' if default else 'off'})")))
            continue
        shown = "none" if default is None else f"{default:g}" if isinstance(default, float) else default
        if spec.kind == "choice":
            kw: dict[str, Any] = dict(choices=list(choices(name)), help=f"{spec.help} (default {shown})")
        else:
            unit = f" {spec.unit}" if spec.unit else ""
            none = f", or none for {spec.none}" if spec.none else ""
            kw = dict(type=_number_or_none if spec.none else _integer if spec.kind == "int" else float,
                      help=f"{spec.help}; {spec.interval()}{unit}{none} (default {shown})")
        if spec.metavar:
            kw["metavar"] = spec.metavar
        kw["help"] = kw["help"].replace("%", "%%")  # argparse formats help with %
        flags.append((names[0], kw))
        for switch in names[1:]:  # --no-max-step: the option set to none
            switches[switch[2:].replace("-", "_")] = (name, "none")
            flags.append((switch, dict(action="store_true",
                                       help=f"{name} none: {spec.none} (= {names[0]} none)")))
    return flags, switches


OPTION_FLAGS, _SWITCHES = _option_flags()


def _option_values(args: argparse.Namespace) -> dict[str, Any]:
    """The planner options given on the command line (only those given)."""
    out: dict[str, Any] = {}
    for flag, _ in OPTION_FLAGS:
        name = flag[2:].replace("-", "_")
        if name in _SWITCHES:
            continue
        v = getattr(args, name)
        if v is not None:
            out[name] = v
    for dest, (name, value) in _SWITCHES.items():
        if getattr(args, dest):
            if name in out:
                given = name.replace("_", "-")
                raise OptionError(f"--{dest.replace('_', '-')}: contradicts --{given} {out[name]}; "
                                  "give one of them")
            out[name] = value
    return out


def _dropout(text: str) -> tuple[float, float] | str:
    """``T0:T1`` seconds, or ``none``."""
    if text.strip().lower() == "none":
        return "none"
    a, sep, b = text.partition(":")
    try:
        if not sep:
            raise ValueError
        return float(a), float(b)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected T0:T1 in seconds (e.g. 1.0:2.5) or none, got {text!r}") from None


_dropout.__name__ = "dropout window"
