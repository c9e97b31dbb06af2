"""Fixtures shared by tests and benchmarks; production code never imports this package."""
