"""Strict JSON: every file ofdr writes is RFC 8259 JSON, with no ``NaN``, ``Infinity`` or
``-Infinity`` tokens.

A quantity that is infinite is written as ``null`` (:func:`json_ready`), and ``null`` has one
documented meaning per key:

* ``path.min_clearance: null`` — there is nothing to be near: no obstacles, or a one-point path
  (the distance is infinite); read back as ``inf``;
* ``options.time_budget``, ``options.max_step``, ``options.mu_max: null`` — no limit (the
  options' own ``None``);
* in ``compare.json`` rows, ``null`` is "not applicable" (no path: no cost, no clearance).

A NaN is never written: it would be a bug, and the writer refuses it naming the key.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np


def json_ready(obj: Any, key: str = "") -> Any:
    """``obj`` with numpy values made plain and infinite floats replaced by ``None`` (null).

    Raises
    ------
    ValueError
        On a NaN, naming its key path (NaN is never written; it would be a bug).
    """
    if isinstance(obj, dict):
        return {k: json_ready(v, f"{key}.{k}" if key else str(k)) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_ready(v, f"{key}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, np.ndarray):
        return json_ready(obj.tolist(), key)
    if isinstance(obj, bool | np.bool_):
        return bool(obj)
    if isinstance(obj, int | np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        x = float(obj)
        if math.isnan(x):
            raise ValueError(f"{key or 'value'} is NaN")
        return x if math.isfinite(x) else None
    return obj


def dumps_strict(doc: Any, indent: int | None = 1) -> str:
    """RFC 8259 JSON text of ``doc`` (see :func:`json_ready`)."""
    return json.dumps(json_ready(doc), indent=indent, allow_nan=False)


def json_bytes(doc: Any) -> bytes:
    """The bytes of a JSON file ofdr writes: :func:`dumps_strict` text and a final newline (so the
    hash of a plan in memory is that of its written ``result.json``)."""
    return (dumps_strict(doc) + "\n").encode()
