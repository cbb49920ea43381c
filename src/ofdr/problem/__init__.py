"""The planning problem: scenario (robot, sensors, noise, map, task), its files and built-ins, the
environment-state model ``Z`` built from it, geometry, and the input checks at the boundary."""
