"""Reproducible speed and quality measurements of hybrid_agent against its peers.

Run each as a module from the repository root, e.g. ``python -m benchmarks.train_throughput``.
Every benchmark prints a readable table and, as its last line, one JSON object. These are
measurements, not tests: see ``benchmarks/RESULTS.md`` for the numbers and how they were taken.
"""
