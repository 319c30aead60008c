"""Benchmarks for diffdrive: reference loops written as a user would, and timing helpers."""
