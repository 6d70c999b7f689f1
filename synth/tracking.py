"""Camera tracking of two head LEDs at 25 Hz, and the labels a lab derives from it.

The LEDs follow the true head (`Behaviour.state_at` pos, which realism moves off the skeleton within the track)
plus a smooth lateral sway of the LED pair (a few cm, larger while paused), and turn by a smooth yaw around the
travel direction plus the head sweeps of VTE scans (`Behaviour.head_yaw_at`). Two LEDs straddle the head along
its axis; each is measured with Gaussian noise, and the tracker loses whole frames in short bursts (NaN rows).
`Tracking.xy` is the LED midpoint. `LabLabels` repeats what a lab does with such data: fill dropouts by
interpolation, project onto the skeleton, smooth, re-project, take speed and travel direction from position
change, and interpolate everything to the LFP rate. The labels are therefore noisy estimates, not the truth.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.signal import lfilter

from brainslam_ti.geometry import direction_of, phase_angle
from brainslam_ti.recording.maze import Maze, travel_direction_speed
from brainslam_ti.recording.session import Tracking

from .behaviour import Behaviour


@dataclass(frozen=True)
class TrackingConfig:
    """LED tracker parameters. Units: Hz, m, s, rad."""

    fs_hz: float = 25.0  #: camera frame rate (Hz)
    sway_run_sd_m: float = 0.015  #: lateral head sway off the skeleton while running (m, s.d.)
    sway_rest_sd_m: float = 0.03  #: lateral head offset while paused (m, s.d.)
    sway_coherence_s: float = 0.4  #: correlation time of the sway (s)
    yaw_run_sd_rad: float = 0.25  #: head yaw about the travel direction while running (rad, s.d.)
    yaw_rest_sd_rad: float = 0.8  #: head yaw while paused (rad, s.d.)
    yaw_coherence_s: float = 0.3  #: correlation time of the yaw (s)
    led_separation_m: float = 0.05  #: distance between the two head LEDs (m)
    noise_sd_m: float = 0.004  #: measurement noise of each LED coordinate (m, s.d.)
    dropout_rate_hz: float = 0.1  #: dropout bursts per second
    dropout_mean_frames: float = 3.0  #: mean burst length (frames, geometric)
    label_smoothing_s: float = 0.12  #: Gaussian smoothing of the projected position before differencing (s)

    def __post_init__(self) -> None:
        for name in ("fs_hz", "sway_coherence_s", "yaw_coherence_s", "led_separation_m", "dropout_mean_frames",
                     "label_smoothing_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TrackingConfig.{name} must be positive, got {getattr(self, name)}")
        for name in ("sway_run_sd_m", "sway_rest_sd_m", "yaw_run_sd_rad", "yaw_rest_sd_rad", "noise_sd_m",
                     "dropout_rate_hz"):
            if getattr(self, name) < 0:
                raise ValueError(f"TrackingConfig.{name} must be >= 0, got {getattr(self, name)}")

    def scaled(self, noise_scale: float) -> "TrackingConfig":
        """A copy with sway, measurement noise and dropout rate multiplied by `noise_scale`."""
        return replace(
            self,
            sway_run_sd_m=self.sway_run_sd_m * noise_scale,
            sway_rest_sd_m=self.sway_rest_sd_m * noise_scale,
            noise_sd_m=self.noise_sd_m * noise_scale,
            dropout_rate_hz=self.dropout_rate_hz * noise_scale,
        )


@dataclass
class LedTracking:
    """Tracker output: `tracking` (frame times, LED midpoint with NaN dropouts) and `head_direction` (M,) rad
    from the LED pair (NaN on dropouts)."""

    tracking: Tracking
    head_direction: np.ndarray


def _ou(rng: np.random.Generator, n: int, step_s: float, coherence_s: float) -> np.ndarray:
    """Unit-variance Ornstein-Uhlenbeck samples (n,) at time step `step_s`, started from stationarity."""
    rho = np.exp(-step_s / coherence_s)
    return lfilter([np.sqrt(1.0 - rho**2)], [1.0, -rho], rng.standard_normal(n), zi=[rho * rng.standard_normal()])[0]


def track(behaviour: Behaviour, config: TrackingConfig, rng: np.random.Generator) -> LedTracking:
    """Simulate the LED tracker over the whole session."""
    dt = 1.0 / config.fs_hz
    t = np.arange(int(np.floor(behaviour.duration_s * config.fs_hz))) * dt
    m = len(t)
    state = behaviour.state_at(t)
    heading = state["direction"]
    moving = gaussian_filter1d((state["speed"] > 0.03).astype(float), 0.3 * config.fs_hz, mode="nearest")
    tangent = gaussian_filter1d(np.stack([np.cos(heading), np.sin(heading)], axis=1), 0.1 * config.fs_hz,
                                axis=0, mode="nearest")
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    sway_sd = config.sway_rest_sd_m + (config.sway_run_sd_m - config.sway_rest_sd_m) * moving
    yaw_sd = config.yaw_rest_sd_rad + (config.yaw_run_sd_rad - config.yaw_rest_sd_rad) * moving
    centre = state["pos"] + (sway_sd * _ou(rng, m, dt, config.sway_coherence_s))[:, None] * normal
    head = np.arctan2(tangent[:, 1], tangent[:, 0]) + yaw_sd * _ou(rng, m, dt, config.yaw_coherence_s)
    if len(behaviour.scan_start_s):
        head = head + behaviour.head_yaw_at(t)
    half = 0.5 * config.led_separation_m * np.stack([np.cos(head), np.sin(head)], axis=1)
    front = centre + half + config.noise_sd_m * rng.standard_normal((m, 2))
    back = centre - half + config.noise_sd_m * rng.standard_normal((m, 2))
    xy = 0.5 * (front + back)
    hd = direction_of(front[:, 0] - back[:, 0], front[:, 1] - back[:, 1])
    lost = dropout_mask(m, config.dropout_rate_hz / config.fs_hz, config.dropout_mean_frames, rng)
    xy[lost] = np.nan
    hd[lost] = np.nan
    return LedTracking(tracking=Tracking(t=t, xy=xy), head_direction=hd)


def dropout_mask(m: int, p_start: float, mean_frames: float, rng: np.random.Generator) -> np.ndarray:
    """(m,) bool: bursts start on each frame with probability p_start and last a geometric number of frames."""
    starts = np.flatnonzero(rng.random(m) < p_start)
    lengths = rng.geometric(min(1.0, 1.0 / mean_frames), size=len(starts))
    offsets = np.arange(lengths.sum()) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    idx = np.repeat(starts, lengths) + offsets
    mask = np.zeros(m, dtype=bool)
    mask[idx[idx < m]] = True
    return mask


class LabLabels:
    """Position, speed, travel direction and head direction as a lab derives them from the tracker.

    Built once per session at the camera rate; `at(t)` interpolates to any times (so chunks can ask for their
    own samples).
    """

    def __init__(self, led: LedTracking, maze: Maze, smoothing_s: float):
        t = led.tracking.t
        xy = led.tracking.xy
        ok = np.all(np.isfinite(xy), axis=1)
        if ok.sum() < 2:
            raise ValueError("tracking has fewer than two valid frames; cannot derive labels")
        filled = np.stack([np.interp(t, t[ok], xy[ok, k]) for k in range(2)], axis=1)
        proj = maze.project(filled).xy
        sigma = smoothing_s / np.median(np.diff(t))
        smooth = maze.project(gaussian_filter1d(proj, sigma, axis=0, mode="nearest"))
        direction, speed = travel_direction_speed(smooth.xy, t)
        hd_ok = np.isfinite(led.head_direction)
        hd = np.interp(t, t[hd_ok], np.unwrap(led.head_direction[hd_ok]))
        self.maze = maze
        self.t = t
        self.pos = smooth.xy
        self._edge = smooth.edge
        self.speed = speed
        self._dir_xy = np.stack([np.cos(direction), np.sin(direction)], axis=1)
        self._hd = hd

    def _direction(self, t: np.ndarray) -> np.ndarray:
        c = np.interp(t, self.t, self._dir_xy[:, 0])
        s = np.interp(t, self.t, self._dir_xy[:, 1])
        return direction_of(c, s)

    def at(self, t: np.ndarray, dt: float) -> dict[str, np.ndarray]:
        """Labels at times t (s): pos (N, 2) m on the skeleton, speed m/s, direction rad, direction_delta rad (change of
        direction since t - dt, wrapped to (-pi, pi]), head_direction rad."""
        t = np.asarray(t, dtype=np.float64)
        pos = np.stack([np.interp(t, self.t, self.pos[:, k]) for k in range(2)], axis=1)
        frame = np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, len(self.t) - 1)
        corner = self._edge[frame] != self._edge[np.minimum(frame + 1, len(self.t) - 1)]
        pos[corner] = self.maze.project(pos[corner]).xy  # frames on two edges: back onto the skeleton
        direction = self._direction(t)
        delta = phase_angle(direction - self._direction(t - dt))
        return {
            "pos": pos,
            "speed": np.interp(t, self.t, self.speed),
            "direction": direction,
            "direction_delta": delta,
            "head_direction": np.mod(np.interp(t, self.t, self._hd), 2 * np.pi),
        }
