"""Benchmarks that are not the product: console end to end, renderer, physics (python -m benchmarks.X)."""
