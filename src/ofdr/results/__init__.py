"""Results: the plain-data result of a run (``result.py``), the one in-process plan (``plan.py``),
the ``result.json`` layout — written by ``document.py``, read through strict section models
(``sections.py``) by ``reader.py``, re-derived by ``recheck.py`` — and writing result sets
atomically (``files.py``, ``atomic.py``)."""
