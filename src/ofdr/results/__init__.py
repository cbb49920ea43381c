"""Results: the plain-data result of a run, the one ``result.json`` schema (written and read by the
same module), and writing result sets atomically."""
