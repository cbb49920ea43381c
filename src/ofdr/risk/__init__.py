"""Risk: per-obstacle bounds and their allocation (:mod:`~ofdr.risk.bounds`), the exact union bound
(:mod:`~ofdr.risk.union`), the edge check (:mod:`~ofdr.risk.checker`) and its compiled kernels."""
