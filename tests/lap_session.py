"""A hand-made session: constant-speed figure-8 laps with ground truth only (no LFP content)."""

import numpy as np
from brainslam_ti.recording.maze import Maze, travel_direction_speed
from brainslam_ti.recording.session import Session

def lap_session(minutes=3.0, fs=500.0, speed=0.3):
    """Figure-8 laps (left loop, right loop, ...) at constant speed; Truth only."""
    maze = Maze.default()
    route = [1, 4, 3, 0, 1, 4, 5, 2, 1]
    pts = maze.nodes[route]
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    lap = seg.sum()
    n = int(minutes * 60 * fs)
    t = np.arange(n) / fs
    s = np.mod(speed * t, lap)
    cum = np.r_[0, np.cumsum(seg)]
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    f = (s - cum[k]) / seg[k]
    pos = pts[k] + f[:, None] * (pts[k + 1] - pts[k])
    d = pts[k + 1] - pts[k]
    direction = np.mod(np.arctan2(d[:, 1], d[:, 0]), 2 * np.pi)
    truth = {"pos": pos, "speed": np.full(n, speed), "direction": direction}
    return Session(lfp=np.zeros((n, 1), np.float32), fs=fs, maze=maze, truth=truth)
