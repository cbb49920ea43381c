"""The OFDR-RRT* planner: the loop (:mod:`~ofdr.planning.planner`), the tree, sampling, edge costs,
termination conditions, the neighbour index and the diagnosis of a run that found no path."""
