"""Benchmarks: one entry point per measured figure (``python -m benchmarks.NAME --help``)."""
