"""Benchmarks; each script runs with no arguments and prints a table (``--json``: one JSON line)."""
