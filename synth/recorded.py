"""A recorded path as the generator's behaviour: `python -m synth.generate --trajectory FILE.csv`.

The path is a brainslam_ti.recording.trajectory_csv file (t, x, y in s and m; `brainslam-ti export-trajectory SESSION --out
FILE.csv` writes one from a session's tracking). Session time 0 is the first row.

How the path becomes the truth (`RecordedBehaviour.state_at`):

* Breaks. Consecutive rows further apart than `max_gap_s` are a gap (missing samples: tracking lost); rows whose
  displacement implies more than `max_speed_m_s` are a jump (a tracking glitch or a teleport). Either splits the
  path. Stretches between breaks shorter than `min_stretch_s` (e.g. a lone glitch frame between two jumps) are
  dropped, their time joining the break. Within a break the rat rests at the last position before it: speed 0 (no
  running drive to theta or to the speed cells), epoch GAP, then it is at the first position after it. Shorter
  holes (a few dropped frames) are interpolated linearly like any two rows.
* Position. `pos` is the recorded position, linearly interpolated in time between rows (exact at the rows);
  `linear` and `edge` are its projection onto the maze skeleton (`Maze.project`), as in the simulated behaviour
  where `pos` is the head and `linear` / `edge` its skeleton point.
* Speed and direction, along the track and zero-phase (non-causal: this is ground truth, not a decoder): the
  velocity of the projected point (central differences on the rows' times) smoothed by a Gaussian of s.d.
  `smoothing_s` within each stretch. Speed is its magnitude; the travel direction is the direction of the row's
  edge, flipped when the velocity along the edge is negative, and held from the last row above
  `direction_min_speed_m_s` while slower (taken from the first such row at the start). Rows further than
  `off_track_m` from the skeleton (off the maze, e.g. on a rest pedestal, where the nearest edge hops about) use
  the smoothed velocity of the recorded position itself and its direction instead.
* Epochs (codes beside behaviour.PAUSE): RUN while the smoothed speed is above `run_speed_m_s`, PAUSE once it
  falls below half of that (hysteresis, so that noise at the threshold does not chop phases), GAP in breaks. The
  task's forced / choice epochs and its trials are not derivable from a path: `trial` is -1 throughout and the
  trial tables are empty. `route` is the index of the first goal (behaviour.task_layout) reached in an excursion
  from home (leaving within `node_radius_m` of the home node to the next return there), -1 at home, before any
  goal is reached and in excursions that reach none.
* Realism effects of the simulated behaviour (lateral head offset, VTE scans, reversals, pause factors) are the
  recorded rat's own and are not added. Ripples fall in PAUSE phases, not in gaps.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import gaussian_filter1d

from brainslam_ti.geometry import direction_of
from brainslam_ti.recording.maze import Maze, direction_class, hold_last
from brainslam_ti.recording.trajectory_csv import Trajectory, TrajectoryError

from .behaviour import PAUSE, BehaviourConfig, TaskLayout, pause_spans, task_layout

#: Epoch codes of a recorded path in truth["epoch"] (PAUSE = behaviour.PAUSE = 0; 1 and 2 are the simulated
#: task's forced and choice epochs).
RUN, GAP = 3, 4


@dataclass(frozen=True)
class RecordedConfig:
    """How a recorded path is read. Units: s, m, m/s."""

    max_gap_s: float = 0.5  #: longer holes between rows are gaps (the rat rests; not interpolated)
    max_speed_m_s: float = 4.0  #: faster displacements between rows are jumps (rats sprint at ~1-2 m/s)
    min_stretch_s: float = 0.1  #: stretches between breaks shorter than this are dropped
    smoothing_s: float = 0.2  #: Gaussian s.d. of the zero-phase velocity smoothing (s)
    run_speed_m_s: float = 0.05  #: running above this speed, pausing below half of it
    direction_min_speed_m_s: float = 0.02  #: below this speed the travel direction is held
    node_radius_m: float = 0.1  #: at a node (home, goals) when the skeleton point is this close to it
    off_track_m: float = 0.15  #: a row further than this from the skeleton is off the maze (e.g. on a rest
    #: pedestal; its skeleton point hops between edges): speed and direction come from the row's own position

    def __post_init__(self) -> None:
        for f in ("max_gap_s", "max_speed_m_s", "smoothing_s", "run_speed_m_s", "node_radius_m",
                  "off_track_m"):
            if not getattr(self, f) > 0:
                raise ValueError(f"RecordedConfig.{f} must be positive, got {getattr(self, f)}")
        for f in ("min_stretch_s", "direction_min_speed_m_s"):
            if not getattr(self, f) >= 0:
                raise ValueError(f"RecordedConfig.{f} must be >= 0, got {getattr(self, f)}")


@dataclass
class RecordedBehaviour:
    """A recorded path in the role of behaviour.Behaviour: it has the attributes and methods of Behaviour that the
    generator reads (maze, layout, duration_s, config, phase_* / pauses() / state_at / head_yaw_at / trial_table,
    seg_edge / seg_forward = the directed edges run, scan_start_s = no scans). Rows kept (K,): `t` s from 0, `xy`
    (K, 2) m, `speed` m/s, `direction` rad, `epoch`, `route`; `break_after` (K,) bool: the interval after the row
    is a break. Breaks found in the file: `gaps_s` (G, 2) and `jumps_s` (J, 2) start and end times, `jumps_m`
    (J,) distance jumped; `dropped` rows removed as too-short stretches. `off_track_m` (K,) distance of each row
    from the skeleton (m)."""

    maze: Maze
    layout: TaskLayout
    duration_s: float
    config: BehaviourConfig
    recorded: RecordedConfig
    source: str
    t0_s: float
    t: np.ndarray
    xy: np.ndarray
    speed: np.ndarray
    direction: np.ndarray
    epoch: np.ndarray
    route: np.ndarray
    break_after: np.ndarray
    gaps_s: np.ndarray
    jumps_s: np.ndarray
    jumps_m: np.ndarray
    dropped: int
    off_track_m: np.ndarray
    seg_edge: np.ndarray
    seg_forward: np.ndarray
    phase_start_s: np.ndarray
    phase_epoch: np.ndarray
    phase_trial: np.ndarray
    phase_route: np.ndarray
    scan_start_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    n_completed_trials: int = 0

    @property
    def distance_m(self) -> float:
        """Distance run along the skeleton within the session (m), from the smoothed speed."""
        inside = self.t < self.duration_s
        dt = np.diff(np.append(self.t[inside], min(self.duration_s, self.t[-1])))
        return float(np.sum(np.where(self.break_after[inside], 0.0, self.speed[inside] * dt)))

    def off_track_fraction(self) -> float:
        """Fraction of kept rows further from the skeleton than the track half-width."""
        return float(np.mean(self.off_track_m > self.config.track_half_width_m))

    def pauses(self) -> np.ndarray:
        """(Q, 2) start and end times (s) of every PAUSE phase, clipped to the session (`pause_spans`)."""
        return pause_spans(self.phase_start_s, self.phase_epoch, self.duration_s)

    def head_yaw_at(self, t: np.ndarray) -> np.ndarray:
        """(N,) zeros: a recorded path adds no scan sweeps (its own head movements are in the positions)."""
        return np.zeros(len(np.asarray(t)))

    def state_at(self, t: np.ndarray) -> dict[str, np.ndarray]:
        """True state at times t (s), (N,), with the keys of Behaviour.state_at (module docstring: how)."""
        t = np.asarray(t, dtype=np.float64)
        k = len(self.t)
        i = np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, k - 1)
        j = np.minimum(i + 1, k - 1)
        gap = self.break_after[i] & (t > self.t[i])
        span = self.t[j] - self.t[i]
        frac = np.where(gap | (j == i), 0.0, np.clip((t - self.t[i]) / np.where(span > 0, span, 1.0), 0.0, 1.0))
        pos = self.xy[i] + frac[:, None] * (self.xy[j] - self.xy[i])
        speed = np.where(gap, 0.0, self.speed[i] + frac * (self.speed[j] - self.speed[i]))
        near = np.where(frac < 0.5, i, j)
        direction = self.direction[near]
        proj = self.maze.project(pos)
        return {
            "pos": pos,
            "linear": proj.linear,
            "edge": proj.edge.astype(np.int16),
            "direction": direction,
            "direction_class": direction_class(direction),
            "speed": speed,
            "epoch": np.where(gap, GAP, self.epoch[near]).astype(np.int8),
            "trial": np.full(len(t), -1, dtype=np.int16),
            "route": np.where(gap, -1, self.route[near]).astype(np.int8),
        }

    def trial_table(self) -> dict[str, np.ndarray]:
        """Empty trial tables (trials are not derivable from a path) and the layout's goal and home nodes."""
        return {
            "trial_start_s": np.zeros(0),
            "trial_end_s": np.zeros(0),
            "trial_forced_goal": np.zeros(0, dtype=np.int16),
            "trial_choice_goal": np.zeros(0, dtype=np.int16),
            "trial_correct": np.zeros(0, dtype=np.int8),
            "goal_nodes": np.array(self.layout.goals, dtype=np.int16),
            "home_node": np.array([self.layout.home], dtype=np.int16),
        }

    def report(self) -> dict:
        """JSON-able facts about the path (what the session's attrs and summary carry)."""
        return {
            "source": self.source,
            "t0_s": self.t0_s,
            "rows": int(len(self.t)),
            "rate_hz": float(1.0 / np.median(np.diff(self.t))),
            "gaps": int(len(self.gaps_s)),
            "gap_total_s": float(np.sum(np.diff(self.gaps_s, axis=1))) if len(self.gaps_s) else 0.0,
            "jumps": int(len(self.jumps_s)),
            "jump_total_m": float(np.sum(self.jumps_m)),
            "dropped_rows": int(self.dropped),
            "off_track_fraction": self.off_track_fraction(),
            "off_maze_fraction": float(np.mean(self.off_track_m > self.recorded.off_track_m)),
            "off_maze_m": float(self.recorded.off_track_m),
            "off_track_max_m": float(np.max(self.off_track_m)),
            "track_half_width_m": float(self.config.track_half_width_m),
        }


def recorded_behaviour(trajectory: Trajectory, maze: Maze, duration_s: float | None = None,
                       config: BehaviourConfig = BehaviourConfig(),
                       recorded: RecordedConfig = RecordedConfig()) -> RecordedBehaviour:
    """The behaviour of a recorded path on `maze` for its first `duration_s` seconds (None: all of it; the rows
    after that, bar the first, are left out, from the report too)."""
    t_all = np.asarray(trajectory.t, dtype=np.float64) - trajectory.t[0]
    length = float(t_all[-1])
    if duration_s is None:
        duration_s = length
    if not 0 < duration_s <= length + 1e-9:
        raise ValueError(f"session length {duration_s:g} s must be positive and at most the trajectory's "
                         f"{length:g} s ({trajectory.source or 'trajectory'})")
    n = min(int(np.searchsorted(t_all, duration_s, side="left")) + 1, len(t_all))
    t_all, xy_all = t_all[:n], np.asarray(trajectory.xy, dtype=np.float64)[:n]
    dt = np.diff(t_all)
    step = np.linalg.norm(np.diff(xy_all, axis=0), axis=1)
    is_gap = dt > recorded.max_gap_s
    is_jump = ~is_gap & (step > recorded.max_speed_m_s * dt)
    cut = is_gap | is_jump
    stretch = np.concatenate([[0], np.cumsum(cut)])
    first = np.flatnonzero(np.concatenate([[True], cut]))
    last = np.append(first[1:] - 1, len(t_all) - 1)
    short = (t_all[last] - t_all[first]) < recorded.min_stretch_s
    if short.all():
        raise TrajectoryError(f"{trajectory.source or 'trajectory'}: no stretch between gaps and jumps lasts "
                              f"{recorded.min_stretch_s:g} s")
    keep = ~short[stretch]
    rows = np.flatnonzero(keep)
    t, xy = t_all[rows], xy_all[rows]
    break_after = np.append((np.diff(rows) > 1) | cut[rows[:-1]], True)
    proj = maze.project(xy)
    piece = np.concatenate([[0], np.cumsum(break_after[:-1])])
    off = proj.distance > recorded.off_track_m
    velocity = np.where(off[:, None], _velocity(t, xy, piece, recorded.smoothing_s),
                        _velocity(t, proj.xy, piece, recorded.smoothing_s))
    speed = np.linalg.norm(velocity, axis=1)
    heading = maze.edge_headings[proj.edge]
    unit = np.stack([np.cos(heading), np.sin(heading)], axis=1)
    along = np.where(off, np.nan, np.einsum("nk,nk->n", velocity, unit))
    free = direction_of(velocity[:, 0], velocity[:, 1])
    direction = hold_last(np.where(off, free, np.mod(heading + np.where(along < 0, np.pi, 0.0), 2 * np.pi)),
                      speed >= recorded.direction_min_speed_m_s)
    running = _hysteresis(speed, recorded.run_speed_m_s, 0.5 * recorded.run_speed_m_s)
    epoch = np.where(running, RUN, PAUSE).astype(np.int8)
    layout = task_layout(maze)
    route = _routes(maze, layout, proj.xy, recorded.node_radius_m)
    moving = running & ~off & (speed >= recorded.direction_min_speed_m_s)
    if moving.any():
        pairs = np.unique(np.stack([proj.edge[moving], (along[moving] >= 0).astype(np.int64)], axis=1), axis=0)
    else:  # a path that never runs: fields may lie anywhere on the maze
        pairs = np.array([(e, f) for e in range(len(maze.edges)) for f in (0, 1)])
    phase_key = np.where(break_after[:-1], -1, epoch[:-1].astype(np.int64) * 1000 + route[:-1] + 1)  # -1: a break
    new = np.concatenate([[True], phase_key[1:] != phase_key[:-1]])
    gap_rows = np.flatnonzero(is_gap)
    jump_rows = np.flatnonzero(is_jump)
    return RecordedBehaviour(
        maze=maze, layout=layout, duration_s=float(duration_s), config=config, recorded=recorded,
        source=trajectory.source, t0_s=float(trajectory.t[0]), t=t, xy=xy, speed=speed, direction=direction,
        epoch=epoch, route=route, break_after=break_after,
        gaps_s=np.stack([t_all[gap_rows], t_all[gap_rows + 1]], axis=1).reshape(-1, 2),
        jumps_s=np.stack([t_all[jump_rows], t_all[jump_rows + 1]], axis=1).reshape(-1, 2),
        jumps_m=step[jump_rows], dropped=int(np.sum(~keep)), off_track_m=proj.distance,
        seg_edge=pairs[:, 0], seg_forward=pairs[:, 1].astype(bool),
        phase_start_s=t[:-1][new],
        phase_epoch=np.where(phase_key[new] < 0, GAP, epoch[:-1][new]).astype(np.int8),
        phase_trial=np.full(int(new.sum()), -1, dtype=np.int16),
        phase_route=np.where(phase_key[new] < 0, -1, route[:-1][new]).astype(np.int8),
    )


def _velocity(t: np.ndarray, xy: np.ndarray, piece: np.ndarray, smoothing_s: float) -> np.ndarray:
    """(K, 2) m/s: velocity of points xy (K, 2) m at times t (K,) s by central differences, Gaussian-smoothed
    (s.d. smoothing_s) within each piece (rows with one piece id; a piece of one row stands still)."""
    v = np.zeros_like(xy)
    sigma = smoothing_s / float(np.median(np.diff(t)))
    for p in np.unique(piece):
        sel = np.flatnonzero(piece == p)
        if len(sel) < 2:
            continue
        raw = np.stack([np.gradient(xy[sel, k], t[sel]) for k in range(2)], axis=1)
        v[sel] = gaussian_filter1d(raw, sigma, axis=0, mode="nearest")
    return v


def _hysteresis(x: np.ndarray, on: float, off: float) -> np.ndarray:
    """(K,) bool: True from where x rises above `on` until it falls below `off` (rows before the first decisive
    one take its state; all False if none is)."""
    state = np.where(x > on, 1, np.where(x < off, 0, -1))
    return hold_last(state, state >= 0) == 1


def _routes(maze: Maze, layout: TaskLayout, skeleton_xy: np.ndarray, radius: float) -> np.ndarray:
    """(K,) int8 route (goal index) of each row: the first goal reached in its excursion from home, -1 at home,
    before the first goal and in excursions without one (a break does not end an excursion)."""
    route = np.full(len(skeleton_xy), -1, dtype=np.int8)
    at_home = np.linalg.norm(skeleton_xy - maze.nodes[layout.home], axis=1) <= radius
    goal_hit = np.full(len(skeleton_xy), -1)
    for g, node in enumerate(layout.goals):
        goal_hit[(goal_hit < 0) & (np.linalg.norm(skeleton_xy - maze.nodes[node], axis=1) <= radius)] = g
    excursion = np.cumsum(np.concatenate([[False], at_home[1:] & ~at_home[:-1]]))
    for k in np.unique(excursion[~at_home]):
        rows = np.flatnonzero((excursion == k) & ~at_home)
        hits = rows[goal_hit[rows] >= 0]
        if hits.size:
            route[hits[0]:rows[-1] + 1] = goal_hit[hits[0]]
    route[at_home] = -1
    return route
