"""Benchmarks (JSON): simulation speed, optimizer speed, online controller speed, the report."""
