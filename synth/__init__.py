"""Synthetic test bench: a rat on a maze skeleton with place-cell-modulated multi-tetrode LFP."""

__version__ = "0.1.0"
