"""The spike decoder's parameters and its error, apart from the decoder so that reading the defaults (the CLI's
help) imports nothing heavy."""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..perturb import CNN_STEP_S


class BayesError(ValueError):
    """A session or configuration the spike decoder cannot use (no spikes, no maze, no labels, bad value)."""


@dataclass(frozen=True)
class BayesConfig:
    """Spike decoder parameters (metres, seconds).

    bin_m: bin length along each edge (m). smoothing_m: Gaussian sigma of the rate-map smoothing along the
    graph (m). min_speed_mps: running threshold (m/s) for the rate maps, for the direction carry-forward and for
    'running' in the error table. min_occupancy_s: smoothed occupancy (s) below which a bin is never decoded.
    min_rate_hz: floor of every rate map (Hz; a silent unit's map would otherwise forbid a bin outright).
    window_s: causal window of the flat-prior decoder (s). step_s: time between decodes (s; the CNN's 0.125).
    train_fraction: leading fraction of the session whose spikes and positions make the rate maps (when no test
    segment is given). test_from_s / test_to_s: the held-out test segment (s, session clock; rate maps come from
    before it; None = the last 1 - train_fraction / the end). test_runs: hold out the last K run intervals of
    `epochs_attr` instead (0 = off).
    position_dt_s: sampling interval of the position stream the rate maps are made from (s).
    continuity: use the continuity prior (forward filter) instead of the flat prior. random_walk_mps: the
    filter's random-walk scale (m/s): sigma of one step's displacement along the graph = random_walk_mps *
    step_s. jump_probability: per-step probability of a jump to any bin (recovers from a lost track).
    local_mean_m: the estimate is the posterior mean of the bins within this distance (m, along the graph) of
    the posterior mode, projected on the skeleton (0: the mode's bin centre).
    kinematics_window_s: span (s) of the causal velocity fit of the decoded positions. max_speed_mps: a decoded
    step faster than this (m/s; rats run at up to about 1.5 m/s) is a jump of the decode and left out of it.
    units: which sorted units are decoded: 'auto' (the 'good' ones when any unit is labelled good, else all),
    'all', or quality labels, comma-separated (`select_units`). epochs_attr: session attribute with
    [start, end] intervals (s) of the running epochs (a real recording's runs, `neuralynx` import): when the
    session has it, rate maps use only samples inside them and 'running' in the error table means inside them
    too (the rat's head moves on the rest pedestal between runs, off the track); None ignores it.
    running_only: hand on only the decodes inside those epochs (the filter still runs through the rests, and
    speed and direction are fitted within each epoch, so each starts at speed 0): SLAM on the laps alone.
    """

    bin_m: float = 0.025
    smoothing_m: float = 0.05
    min_speed_mps: float = 0.05
    min_occupancy_s: float = 0.1
    min_rate_hz: float = 0.1
    window_s: float = 0.5
    step_s: float = CNN_STEP_S
    train_fraction: float = 0.8
    position_dt_s: float = 0.02
    continuity: bool = True
    random_walk_mps: float = 0.5
    jump_probability: float = 1e-3
    local_mean_m: float = 0.2
    kinematics_window_s: float = 1.0
    max_speed_mps: float = 1.5
    units: str = "auto"
    epochs_attr: str | None = "runs_s"
    running_only: bool = False
    test_from_s: float | None = None
    test_to_s: float | None = None
    test_runs: int = 0

    def __post_init__(self) -> None:
        positive = ("bin_m", "smoothing_m", "window_s", "step_s", "position_dt_s", "random_walk_mps", "kinematics_window_s",
                    "max_speed_mps")
        for name in positive:
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise BayesError(f"BayesConfig.{name} must be a positive finite number, got {getattr(self, name)}")
        for name in ("min_speed_mps", "min_occupancy_s", "min_rate_hz", "local_mean_m"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise BayesError(f"BayesConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.min_rate_hz <= 0:
            raise BayesError(f"BayesConfig.min_rate_hz must be > 0 (log of a zero rate), got {self.min_rate_hz}")
        if not 0.0 < self.train_fraction < 1.0:
            raise BayesError(f"BayesConfig.train_fraction must be in (0, 1), got {self.train_fraction}")
        if not 0.0 <= self.jump_probability < 1.0:
            raise BayesError(f"BayesConfig.jump_probability must be in [0, 1), got {self.jump_probability}")
        if self.window_s < self.step_s - 1e-12:
            raise BayesError(f"BayesConfig.window_s ({self.window_s} s) must be at least step_s ({self.step_s} s)")
        for name in ("test_from_s", "test_to_s"):
            value = getattr(self, name)
            if value is not None and not math.isfinite(value):
                raise BayesError(f"BayesConfig.{name} must be a finite time (s) or None, got {value}")
        if self.test_from_s is not None and self.test_to_s is not None and self.test_to_s <= self.test_from_s:
            raise BayesError(f"the test segment must end after it starts: --test-from {self.test_from_s:g} s, "
                             f"--test-to {self.test_to_s:g} s")
        if self.test_runs < 0 or (self.test_runs and (self.test_from_s is not None or self.test_to_s is not None)):
            raise BayesError("hold out either the last K runs (--test-runs K >= 1) or a time span (--test-from / "
                             "--test-to), not both")
