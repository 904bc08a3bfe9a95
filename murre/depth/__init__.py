"""Depth stage: per-view depth; its benchmarks in bench.py."""
