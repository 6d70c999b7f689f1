"""Ground-truth walks and noisy decode streams for testing and benchmarking the back end alone
(no CNN, no LFP generator): a figure-8 round the 1.3 x 1.7 m maze skeleton (`Maze.default`)."""

from __future__ import annotations

import numpy as np

from ..decoders.decodes import Decodes

FIGURE8_NODES = np.array([(0, 0), (0.65, 0), (1.3, 0), (0, 1.7), (0.65, 1.7), (1.3, 1.7)])
FIGURE8_ROUTE = (1, 4, 3, 0, 1, 4, 5, 2)  # up the stem, left loop, up the stem, right loop


def figure8_walk(cycles: int, speed: float = 0.3, rate_hz: float = 31.25):
    """A constant-speed walk `cycles` times round the figure-8, sampled at rate_hz.

    Returns t (N,) s, xy (N, 2) m, direction (N,) rad, speed (N,) m/s."""
    if cycles < 1:
        raise ValueError(f"cycles must be >= 1, got {cycles}")
    corners = np.concatenate([FIGURE8_NODES[list(FIGURE8_ROUTE)]] * cycles + [FIGURE8_NODES[[FIGURE8_ROUTE[0]]]])
    seg = np.diff(corners, axis=0)
    length = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(length)])
    s = np.arange(0.0, cum[-1], speed / rate_hz)
    k = np.searchsorted(cum, s, side="right") - 1
    xy = corners[k] + seg[k] * ((s - cum[k]) / length[k])[:, None]
    return np.arange(len(s)) / rate_hz, xy, np.arctan2(seg[k, 1], seg[k, 0]), np.full(len(s), speed)


def noisy_decodes(t, xy, direction, speed, position_sd_m: float = 0.03, seed: int = 0) -> Decodes:
    """Decodes = truth + Gaussian position noise (s.d. per axis, m) + odometry errors that drift: speed
    scale 1 +- 10 % (37 s period) with 5 % white noise, heading bias +-8 deg (23 s period) with 3 deg
    white noise. The truth is kept as the reference."""
    rng = np.random.default_rng(seed)
    n = len(t)
    scale = 1 + 0.1 * np.sin(2 * np.pi * t / 37.0)
    bias = np.radians(8.0) * np.sin(2 * np.pi * t / 23.0)
    return Decodes(
        t=t, x=xy[:, 0] + rng.normal(0, position_sd_m, n), y=xy[:, 1] + rng.normal(0, position_sd_m, n),
        speed=speed * scale * (1 + rng.normal(0, 0.05, n)),
        direction=direction + bias + rng.normal(0, np.radians(3.0), n),
        ref_x=xy[:, 0], ref_y=xy[:, 1], ref_speed=speed, ref_direction=direction)
