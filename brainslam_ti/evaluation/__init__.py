"""Scoring and baselines: trajectory metrics, loop-closure events, the map graph, and the smoothers a back end is compared with."""
