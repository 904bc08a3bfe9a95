"""Shared infrastructure of the pipeline stages."""
