"""The thresholds every score uses (one frozen config for the evaluation stage)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class EvalConfig:
    """Thresholds of the metrics (metres, seconds).

    match_radius_m: the view cells' match distance (the paper's 20 px, 58 mm).
    noise_radius_m: the decode noise allowed on top of it when judging a closure (m, default 0.03), the same
        for every decoder so that precisions compare. lc_correct_m = match_radius_m + noise_radius_m.
    lc_min_gap_s: a closure or a revisit must be to a moment at least this long before.
    place_bin_m: side of the square places whose re-entries are the revisit events.
    event_window_s: a revisit event lasts until the rat leaves the place, and at least this long.
    pr_max_m, pr_points: the match thresholds of the place-recognition sweep (pr_points from 0 to pr_max_m).
    rpe_distance_m, rpe_interval_s: the distance travelled and the time of the relative-error pairs.
    erroneous_link_m: a map link joining places further apart than this in truth is erroneous (paper: 20 cm).
    coverage_m: a skeleton point is covered when a map link passes within this (5 cm).
    sample_step_m: spacing of the points sampled along links and along the skeleton.
    running_speed_mps, running_epochs: a step is 'running' when its tracked speed is at least running_speed_mps
        (the spike decoder's 5 cm/s) and it lies inside the session's intervals of the attribute running_epochs
        (a recording's run intervals; every step when the session has none): the steps of `metrics['running']`.
    """

    match_radius_m: float = 0.058
    noise_radius_m: float = 0.03
    lc_min_gap_s: float = 10.0
    place_bin_m: float = 0.10
    event_window_s: float = 1.0
    pr_max_m: float = 0.30
    pr_points: int = 61
    rpe_distance_m: float = 1.0
    rpe_interval_s: float = 10.0
    erroneous_link_m: float = 0.20
    coverage_m: float = 0.05
    sample_step_m: float = 0.01
    running_speed_mps: float = 0.05
    running_epochs: str = "runs_s"

    @property
    def lc_correct_m(self) -> float:
        return self.match_radius_m + self.noise_radius_m
