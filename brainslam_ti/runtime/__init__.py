"""Plumbing every stage may use: atomic writes, signals, usable CPUs, logging, the process-pool / Dask schedulers."""
