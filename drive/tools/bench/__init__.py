"""Benchmarks (``jointsense bench ...``): each prints figures; tests check correctness."""
