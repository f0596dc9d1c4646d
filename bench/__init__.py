"""Benchmarks of formation-gcs (``python -m bench.mpc``, ...); not tests."""
