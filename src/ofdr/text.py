"""Text shared by messages: how long something takes."""

from __future__ import annotations


def duration_text(seconds: float) -> str:
    """A duration for a person: ``"40 s"``, ``"8.2 min"``, ``"17 min"``, ``"3.5 h"``,
    ``"2.1 days"``, ``"4.2e+03 years"``."""
    s = float(seconds)
    if s < 100:
        return f"{s:.0f} s"
    if s < 600:
        return f"{s / 60:.1f} min"
    if s < 2 * 3600:
        return f"{s / 60:.0f} min"
    if s < 2 * 86400:
        return f"{s / 3600:.1f} h"
    if s < 2 * 365 * 86400:
        return f"{s / 86400:.1f} days"
    return f"{s / (365 * 86400):.3g} years"
