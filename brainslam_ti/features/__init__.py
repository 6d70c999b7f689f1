"""Wavelet features of the LFP: Morlet band power, windows and their labels, the train / test split, the cache."""
