"""Benchmarks (commands that print a table and write JSON): goal delivery, calibration, capture, footprint."""
