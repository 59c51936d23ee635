"""Metrics, the runner (backend × sequences), reports and benchmarks."""
