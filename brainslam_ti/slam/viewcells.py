"""Local view cells as decoded-position templates (the BrainSLAM paper's loop-closure module).

A decode within `match_distance_m` of an existing view cell's decoded position re-activates the nearest
such cell; otherwise a new cell is created, linked to the current pose-cell centre. The `exclude_recent`
newest cells other than the active one, while younger than `recent_max_age_s`, are recent: they cannot
be matched, and a decode that only they are near keeps the active cell (no flipping back to the cells
just made, and no duplicate of them). With `keep_active_cell`
the active cell also wins while the decode is still within its match distance. Re-activating a cell
injects energy at its pose-cell position with OpenRatSLAM's rule E0 * (30 - exp(1.2 * decay)) / 30, where
decay grows by `active_decay` while the same cell stays active and every cell restores `restore` per step
(floor `active_decay`); recent cells inject nothing. Matching uses a grid
hash with bins of one match distance, so a lookup costs the same with 10 or 10^5 cells.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .config import RatSLAMConfig

#: Decay at which injection reaches zero (exp(1.2 d) = 30). Decay is held there: OpenRatSLAM lets it grow
#: without bound, so after a long pause on one cell (a reward stop) that cell stayed silent for minutes and
#: exp() overflowed; holding it makes a cell silent while it stays active and lets it recover in
#: (DECAY_SILENT - active_decay) / restore steps once the rat moves on.
DECAY_SILENT = math.log(30.0) / 1.2


@dataclass
class ViewCellMatch:
    """Outcome of one decode.

    cell: active view cell id; created: it was made by this decode; created_step: the step it was made at;
    pose: (3,) pose-cell position (cells) linked to the cell; energy: energy to inject at `pose` (0: none);
    revisit: a cell that is not recent, and was not active the step before, was re-activated (the start of
    a return to a known place).
    """

    cell: int
    created: bool
    created_step: int
    pose: np.ndarray
    energy: float
    revisit: bool = False


class GrowingArray:
    """A (capacity, *shape) array that doubles when full; `view` is the filled part."""

    def __init__(self, shape=(), dtype=np.float64, capacity=256):
        self.data = np.zeros((capacity, *shape), dtype=dtype)
        self.size = 0

    def append(self, value) -> int:
        if self.size == len(self.data):
            self.data = np.concatenate([self.data, np.zeros_like(self.data)])
        self.data[self.size] = value
        self.size += 1
        return self.size - 1

    @property
    def view(self) -> np.ndarray:
        return self.data[: self.size]


class ViewCells:
    """Decoded-position templates with a grid-hash index."""

    def __init__(self, config: RatSLAMConfig) -> None:
        self.config = config
        self._xy = GrowingArray((2,))
        self._pose = GrowingArray((3,))
        self._step = GrowingArray(dtype=np.int64)
        self._time = GrowingArray()
        # decay after the restore of step `_touched`; restores since then are applied lazily
        self._decay = GrowingArray()
        self._touched = GrowingArray(dtype=np.int64)
        self._bins: dict[tuple[int, int], list[int]] = {}
        self.active = -1

    def __len__(self) -> int:
        return self._xy.size

    @property
    def xy(self) -> np.ndarray:
        """(V, 2) decoded position (m) of each view cell."""
        return self._xy.view

    @property
    def pose(self) -> np.ndarray:
        """(V, 3) pose-cell position (cells) linked to each view cell."""
        return self._pose.view

    @property
    def created_step(self) -> np.ndarray:
        """(V,) step at which each view cell was created."""
        return self._step.view

    def _bin(self, x: float, y: float) -> tuple[int, int]:
        size = self.config.match_distance_m
        return math.floor(x / size), math.floor(y / size)

    def _recent(self, cell: int, t: float | None) -> bool:
        """The cell is one of the `exclude_recent` newest and (with t, s) younger than `recent_max_age_s`."""
        if cell < len(self) - self.config.exclude_recent:
            return False
        return t is None or t - self._time.data[cell] < self.config.recent_max_age_s

    def nearest(self, x: float, y: float, t: float | None = None) -> tuple[int, bool]:
        """Nearest matchable view cell within the match distance of (x, y) m (-1 if none), and whether an
        unmatchable recent cell lies within the match distance.

        Matchable: the active cell, and every cell that is not recent at time t (s; None: recency by
        count only)."""
        bx, by = self._bin(x, y)
        best, best_d = -1, math.inf
        recent_near = False
        radius = self.config.match_distance_m
        xy = self._xy.data
        for i in (bx - 1, bx, bx + 1):
            for j in (by - 1, by, by + 1):
                for cell in self._bins.get((i, j), ()):
                    d = math.hypot(xy[cell, 0] - x, xy[cell, 1] - y)
                    if d > radius:
                        continue
                    if cell != self.active and self._recent(cell, t):
                        recent_near = True
                    elif d < best_d or (d == best_d and cell < best):
                        best, best_d = cell, d
        return best, recent_near

    def _decay_now(self, cell: int, step: int) -> float:
        restores = step - 1 - self._touched.data[cell]
        return max(self._decay.data[cell] - self.config.restore * restores, self.config.active_decay)

    def observe(self, x: float, y: float, pose_centre: np.ndarray, step: int, t: float | None = None) -> ViewCellMatch:
        """Match or create the view cell for a decode at (x, y) m at time t (s; None: recency by count
        only); pose_centre: current pose-cell centre."""
        cfg = self.config
        cell = -1
        if cfg.loop_closure:
            active = self.active
            if cfg.keep_active_cell and active >= 0 and math.hypot(
                    self._xy.data[active, 0] - x, self._xy.data[active, 1] - y) <= cfg.match_distance_m:
                cell = active
            else:
                cell, recent_near = self.nearest(x, y, t)
                if cell < 0 and recent_near:
                    cell = active  # ground just covered by a recent cell: neither flip back nor duplicate it
        if cell < 0:
            cell = self._xy.append((x, y))
            self._pose.append(pose_centre)
            self._step.append(step)
            self._time.append(math.nan if t is None else t)
            self._decay.append(cfg.active_decay)
            self._touched.append(step)
            self._bins.setdefault(self._bin(x, y), []).append(cell)
            self.active = cell
            return ViewCellMatch(cell, True, step, self._pose.data[cell].copy(), 0.0)
        energy = 0.0
        decay = self._decay_now(cell, step)
        old = not self._recent(cell, t)
        if old:
            if cell == self.active:
                decay += cfg.active_decay
            energy = max(cfg.inject_energy * (30.0 - math.exp(1.2 * min(decay, DECAY_SILENT))) / 30.0, 0.0)
        self._decay.data[cell] = max(min(decay, DECAY_SILENT) - cfg.restore, cfg.active_decay)
        self._touched.data[cell] = step
        revisit = old and cell != self.active
        self.active = cell
        return ViewCellMatch(cell, False, int(self._step.data[cell]), self._pose.data[cell].copy(), energy, revisit)
