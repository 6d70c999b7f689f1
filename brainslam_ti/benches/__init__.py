"""Benchmarks over many runs: the stress grid, its report and break-point search, `map` over many sessions."""
