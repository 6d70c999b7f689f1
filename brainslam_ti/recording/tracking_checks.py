"""Checks of a recorded position series on import: repeated frames, a stuck tracker, positions off the maze.

`checked_tracking` turns raw frames (t, xy) into a `Tracking`:
  duplicates   a frame whose time and position repeat the previous frame's exactly is dropped (video
               pipelines repeat frames); a repeated time with another position, or time going back, is refused
               naming the series, the frame index and the time.
  stuck        a position that stays exactly constant for at least `stuck_s` seconds is a tracker that lost the
               animal (it holds the last or a border value); those frames become dropouts (NaN). A resting
               animal still moves its head by a pixel or more within seconds, so exact repeats over 10 s are not
               rest.
  off the maze when asked (`off_maze_m` > 0) and with a skeleton, frames farther than `off_maze_m` from it
               become dropouts (reflections, a second light source). Off by default: rats also sit on
               pedestals and in start boxes off the skeleton, and a maze in another frame would blank everything.
The counts go to the session's attributes (`tracking_duplicate_frames`, `tracking_stuck_frames`,
`tracking_off_maze_frames`), which `info` prints. Units: s, m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .maze import Maze
from .session import SessionError, Tracking


@dataclass(frozen=True)
class TrackingChecks:
    """stuck_s: shortest exactly-constant stretch taken as a stuck tracker (s, default 10; 0 = never);
    off_maze_m: farthest accepted distance from the skeleton (m, default 0 = no check; only with a maze)."""

    stuck_s: float = 10.0
    off_maze_m: float = 0.0


def _runs(same: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) frame ranges over which `same[i]` (frame i repeats frame i - 1) holds, including the first."""
    edges = np.diff(np.r_[0, same.astype(np.int8), 0])
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [(int(a) - 1, int(b)) for a, b in zip(starts, stops)]


def checked_tracking(t: np.ndarray, xy: np.ndarray, name: str, maze: Maze | None = None,
                     checks: TrackingChecks = TrackingChecks()) -> tuple[Tracking, dict[str, int]]:
    """A Tracking from raw frames t (M,) s and xy (M, 2) m of the series called `name`, and the counts of
    frames dropped or made dropouts (see the module docstring)."""
    t, xy = np.asarray(t, dtype=np.float64), np.asarray(xy, dtype=np.float64)
    if not np.all(np.isfinite(t)):
        i = int(np.argmin(np.isfinite(t)))
        raise SessionError(f"{name}: frame {i} has a timestamp of {t[i]}")
    dt = np.diff(t)
    repeated = np.r_[False, (dt == 0) & np.all((xy[1:] == xy[:-1]) | (np.isnan(xy[1:]) & np.isnan(xy[:-1])), axis=1)]
    bad = np.flatnonzero((dt <= 0) & ~repeated[1:])
    if bad.size:
        i = int(bad[0]) + 1
        what = "repeats the time of" if dt[i - 1] == 0 else "goes back in time from"
        raise SessionError(f"{name}: frame {i} at {t[i]:.6f} s {what} frame {i - 1} ({t[i - 1]:.6f} s) with another "
                           "position; timestamps must increase")
    t, xy = t[~repeated], xy[~repeated].copy()
    counts = {"tracking_duplicate_frames": int(repeated.sum()), "tracking_stuck_frames": 0, "tracking_off_maze_frames": 0}
    if checks.stuck_s > 0 and len(t) > 1:
        same = np.r_[False, np.all(xy[1:] == xy[:-1], axis=1)]
        for a, b in _runs(same):
            if t[b - 1] - t[a] >= checks.stuck_s:
                xy[a:b] = np.nan
                counts["tracking_stuck_frames"] += b - a
    if maze is not None and checks.off_maze_m > 0:
        ok = np.all(np.isfinite(xy), axis=1)
        far = np.zeros(len(t), dtype=bool)
        far[ok] = maze.project(xy[ok]).distance > checks.off_maze_m
        xy[far] = np.nan
        counts["tracking_off_maze_frames"] = int(far.sum())
    return Tracking(t, xy), counts
