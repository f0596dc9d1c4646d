"""The control tick: loop, solver thread, fallback decisions, obstacles, metrics."""
