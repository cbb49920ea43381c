"""The compiled OFDR-RRT* iteration's kernels (numba), by concept; the driver that runs them in
chunks is :mod:`ofdr.planning.compiled`.

* :mod:`~ofdr.planning.loop.state`: what the loop reads and writes (:class:`LoopProblem`,
  :class:`LoopState`, :class:`EdgeBatch`, :class:`Scratch`, the counters' indices);
* :mod:`~ofdr.planning.loop.edges`: sampling, coordinates, a batch of edges through the belief seam;
* :mod:`~ofdr.planning.loop.checks`: feasibility (face check, union screen, exact decisions);
* :mod:`~ofdr.planning.loop.rewire`: writing, attaching and detaching edges; the rewire;
* :mod:`~ofdr.planning.loop.step`: one iteration and a chunk of them (:func:`run_iterations`).
"""
