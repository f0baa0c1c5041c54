"""Benchmarks: each prints figures (median, p99, max) beside a baseline run in the same invocation."""
