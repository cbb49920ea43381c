"""The ``result.json`` schema under its former single-module name.

The schema is now split by concept; this module re-exports its names so that code written
against ``ofdr.results.schema`` keeps working:

* :mod:`ofdr.results.strict_json` — strict RFC 8259 JSON (:func:`json_ready`, :func:`dumps_strict`);
* :mod:`ofdr.results.document` — the writer (:func:`result_document`, :data:`SCHEMA_VERSION`);
* :mod:`ofdr.results.plan` — the in-process plan (:class:`Plan`; ``PlanFile`` is its old name);
* :mod:`ofdr.results.sections` — the layout as strict pydantic models, one per section;
* :mod:`ofdr.results.reader` — reading (:func:`load_plan`, :func:`plan_from_document`, :func:`plan_of`);
* :mod:`ofdr.results.recheck` — the reader's re-derivation of the moments from the policy.
"""

from __future__ import annotations

from ofdr.results.document import SCHEMA_VERSION, result_document
from ofdr.results.plan import Plan, PlanFile
from ofdr.results.reader import load_plan, plan_from_document, plan_of
from ofdr.results.recheck import CONSISTENCY_RTOL
from ofdr.results.strict_json import dumps_strict, json_ready

__all__ = ["CONSISTENCY_RTOL", "SCHEMA_VERSION", "Plan", "PlanFile", "dumps_strict", "json_ready",
           "load_plan", "plan_from_document", "plan_of", "result_document"]
