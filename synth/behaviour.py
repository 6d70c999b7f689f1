"""The rat's true path: the match-turn task as a route on a maze skeleton, run with a smooth speed process.

Task (per trial): a forced-turn epoch (run from the home node to the goal the door allows, pause for the reward,
run back home), a start-box pause, then a choice epoch (run out again; the rat picks the forced goal with
probability `p_correct`, otherwise another goal; reward pause or a short no-reward pause; run home). Start-box
pauses before each trial are inter-trial time (trial index -1).

How a route is chosen on a maze (any maze JSON works):

* Alternation layout (the default figure-8): an edge home-choice whose two ends both have degree 3 and where
  every other neighbour of the choice node can reach home without passing the choice node. The lower end of
  that edge (smaller y, then smaller x) is home (the stem base), the other is the choice point, and the goals are
  the choice node's two other neighbours sorted by x (goal 0 = left). A run goes home -> choice -> goal (reward
  at the goal: the end of the chosen top arm), then returns to home by the shortest path that avoids the choice
  node (down the outer side arm and along the return arm).
* Any other maze (out-and-back): home is the leaf with the smallest y (then x), or node 0 if there are no
  leaves; goals are the other leaves, or else every node of degree other than 2 except home, or else the node
  farthest from home. A run goes from home to the goal by the shortest path and back by the shortest path.

Speed: a log-normal stochastic process in distance along the run (correlation length = coherence time x mean
speed, so ~0.7 s at running speed), capped by a constant-acceleration ramp out of and into every stop, and
slowed near every turn (in proportion to the turn angle) and, at least as deeply and over a longer stretch, at
the choice node in choice runs. Time follows from integrating 1 / speed over distance, so the path is exact and
needs no per-sample loop. The speed process's median and log s.d. and the choice slowdown are calibrated to the
real rat R042 (synth.calibration: its lap times, running-speed percentiles and time at the choice point);
`with_realism` keeps the values before that calibration at realism 0.

Realism effects (each scales with the generator's realism factor through `BehaviourConfig.with_realism`; all
off at 0, which gives the path above bit for bit; their draws come from a separate generator):

* Head off the skeleton: the head moves laterally within the track (a slow bounded process; tracks are taken
  as 10 cm wide, the usual width of rat linear and figure-8 tracks), so the true head position is off the
  skeleton line by up to the half-width. The lateral direction is the normal of the route's chord over
  +-half-width, so it turns smoothly through corners, and the offset fades to zero where the route doubles back
  on itself (dead ends).
* Head scanning at the choice point (vicarious trial and error, VTE: Johnson & Redish 2007, J Neurosci 27:12176;
  Redish 2016, Nat Rev Neurosci 17:147): on a fraction of choice runs the rat stops at the choice node and
  sweeps its head from side to side (toward the arms) for a second or two before going on.
* Brief reversals: now and then the rat stops mid-edge, turns back a short way, stops, turns and resumes; the
  travel direction flips while it runs back.
* Variable pauses: every pause is multiplied by a mean-one log-normal factor, giving the long tail of real stop
  durations (a few very long stops) instead of the narrow gamma alone.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.signal import lfilter

from brainslam_ti.geometry import direction_of, phase_angle
from brainslam_ti.recording.maze import Maze, direction_class

from .calibration import calibrated

#: Epoch codes in truth["epoch"].
PAUSE, FORCED, CHOICE = 0, 1, 2


@dataclass(frozen=True)
class BehaviourConfig:
    """Task and locomotion parameters. Units: m, s, m/s, m/s^2."""

    p_correct: float = 0.8  #: probability of repeating the forced goal in the choice epoch
    speed_mean_m_s: float = 0.40  #: median of the running-speed process (m/s; R042-calibrated, 0.30 at realism 0)
    speed_log_sd: float = 0.55  #: standard deviation of log speed (R042-calibrated, 0.25 at realism 0)
    speed_coherence_s: float = 0.7  #: correlation time of the speed process at the median speed (s)
    speed_range_m_s: tuple[float, float] = (0.05, 0.9)  #: hard limits of the speed process (m/s)
    accel_m_s2: float = 0.6  #: acceleration out of / deceleration into each stop (m/s^2)
    corner_speed_fraction: float = 0.5  #: speed factor at a 90-degree turn (scaled by the turn angle)
    corner_length_m: float = 0.12  #: e-folding distance of the corner slowdown (m)
    choice_speed_fraction: float = 0.5  #: speed factor at the choice node in choice runs (R042-calibrated, 0.3 at
    #: realism 0; the deeper of it and the corner's applies)
    choice_length_m: float = 0.2  #: e-folding distance of the choice-point slowdown (m)
    start_pause_mean_s: float = 12.0  #: mean start-box pause before each epoch (s)
    reward_pause_mean_s: float = 8.0  #: mean pause at a rewarded goal (s)
    error_pause_mean_s: float = 3.0  #: mean pause at an unrewarded goal (s)
    pause_shape: float = 3.0  #: gamma-distribution shape of all pauses (larger = more regular)
    step_m: float = 0.002  #: distance resolution of the path integration (m)
    track_half_width_m: float = 0.05  #: half the track width, the bound of the head's lateral offset (m; 10 cm
    #: wide tracks assumed, typical of rat linear / figure-8 mazes; not realism-scaled)
    head_lateral_sd_m: float = 0.03  #: s.d. of the lateral head process before the bound (m; realism-scaled)
    head_lateral_smoothing_s: float = 1.0  #: Gaussian smoothing s.d. of the lateral head process (s; ~2 cm/s)
    scan_probability: float = 0.3  #: fraction of choice runs with a VTE scan at the choice node (realism-scaled;
    #: VTE is common early in learning and declines with it: Johnson & Redish 2007, Redish 2016)
    scan_duration_mean_s: float = 2.0  #: mean VTE scan (stop) duration at the choice node (s, gamma shape 4)
    scan_sweep_rad: float = 0.9  #: peak head yaw of a scan sweep, toward each arm (rad; ~50 degrees)
    scan_sweep_hz: float = 0.7  #: side-to-side sweep frequency of a scan (Hz)
    scan_reach_m: float = 0.04  #: lateral head displacement per unit sin(yaw) during a scan (neck length, m)
    reversal_rate_per_m: float = 0.05  #: brief reversals per metre run (realism-scaled; assumed, ~3 per 10 min)
    reversal_length_m: tuple[float, float] = (0.05, 0.3)  #: uniform range of the distance run back (m)
    reversal_speed_m_s: float = 0.15  #: peak speed of the run back and of the return to the turn point (m/s)
    turn_s: float = 0.3  #: time to turn round at each end of a reversal (s)
    pause_log_sd: float = 0.6  #: s.d. of the log of the mean-one pause-duration factor (realism-scaled; assumed:
    #: pause CV ~1 instead of the gamma's 0.58)

    def with_realism(self, k: float) -> "BehaviourConfig":
        """A copy with every realism effect's magnitude or rate multiplied by k (k = 0: all off): lateral head
        s.d., scan probability (capped at 1), reversal rate and pause log s.d.; and the R042-calibrated speed
        knobs blended from their values before the calibration (synth.calibration)."""
        if not (np.isfinite(k) and k >= 0):
            raise ValueError(f"realism must be a finite number >= 0, got {k}")
        return replace(calibrated(self, k), head_lateral_sd_m=self.head_lateral_sd_m * k,
                       scan_probability=min(1.0, self.scan_probability * k),
                       reversal_rate_per_m=self.reversal_rate_per_m * k, pause_log_sd=self.pause_log_sd * k)

    def __post_init__(self) -> None:
        for name in ("p_correct", "scan_probability"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"BehaviourConfig.{name} must lie in [0, 1], got {getattr(self, name)}")
        positive = ("speed_mean_m_s", "speed_coherence_s", "accel_m_s2", "corner_length_m", "choice_length_m",
                    "start_pause_mean_s", "reward_pause_mean_s", "error_pause_mean_s", "pause_shape", "step_m",
                    "track_half_width_m", "head_lateral_smoothing_s", "scan_duration_mean_s", "scan_sweep_hz",
                    "reversal_speed_m_s", "turn_s")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"BehaviourConfig.{name} must be positive, got {getattr(self, name)}")
        for name in ("head_lateral_sd_m", "scan_sweep_rad", "scan_reach_m", "reversal_rate_per_m", "pause_log_sd"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"BehaviourConfig.{name} must be >= 0, got {getattr(self, name)}")
        lo, hi = self.reversal_length_m
        if not 0 < lo <= hi:
            raise ValueError(f"reversal_length_m must be (low, high) with 0 < low <= high, got {self.reversal_length_m}")
        lo, hi = self.speed_range_m_s
        if not 0 < lo < hi:
            raise ValueError(f"speed_range_m_s must be (low, high) with 0 < low < high, got {self.speed_range_m_s}")


@dataclass(frozen=True)
class TaskLayout:
    """How the task maps onto a maze: home node, goal nodes (route index = position in `goals`), and the choice
    node (-1 for out-and-back mazes)."""

    kind: str  #: "alternation" or "out_and_back"
    home: int
    goals: tuple[int, ...]
    choice: int

    def route(self, maze: Maze, goal: int) -> tuple[list[int], list[int]]:
        """Node paths (outbound, return) of one run to goal index `goal`."""
        g = self.goals[goal]
        if self.kind == "alternation":
            return [self.home, self.choice, g], maze.shortest_path(g, self.home, avoid=self.choice)
        out = maze.shortest_path(self.home, g)
        return out, out[::-1]


@dataclass
class Behaviour:
    """The true path of one session.

    Knots (K,): `t_knots` s, `dist_knots` m (cumulative distance along the session route, non-decreasing),
    `speed_knots` m/s; position between knots is linear in time. Route segments (S,), one per traversed edge:
    `seg_start_m` (distance at segment start), `seg_edge`, `seg_forward` (traversed from the edge's first node),
    `seg_from` (S, 2) m, `seg_unit` (S, 2), `seg_direction` rad. Phases (P,), each a run or a pause:
    `phase_start_s`, `phase_epoch`, `phase_trial`, `phase_route` (goal index or -1). Trials (T,):
    `trial_start_s`, `trial_end_s` (NaN if cut by the session end), `trial_forced_goal`, `trial_choice_goal`
    (goal indices, -1 if not reached), `trial_correct` (1, 0, or -1 if undecided). Realism effects: `config`;
    `lateral_m` (L,) m, the unbounded lateral head process sampled every `lateral_step_s` from t = 0 (empty when
    the head stays on the skeleton); VTE scans (V,): `scan_start_s`, `scan_end_s`, `scan_sign` (+1: first sweep
    to the left). A reversal is a knot interval in which dist_knots decreases.
    """

    maze: Maze
    layout: TaskLayout
    duration_s: float
    t_knots: np.ndarray
    dist_knots: np.ndarray
    speed_knots: np.ndarray
    seg_start_m: np.ndarray
    seg_edge: np.ndarray
    seg_forward: np.ndarray
    seg_from: np.ndarray
    seg_unit: np.ndarray
    seg_direction: np.ndarray
    phase_start_s: np.ndarray
    phase_epoch: np.ndarray
    phase_trial: np.ndarray
    phase_route: np.ndarray
    trial_start_s: np.ndarray
    trial_end_s: np.ndarray
    trial_forced_goal: np.ndarray
    trial_choice_goal: np.ndarray
    trial_correct: np.ndarray
    config: BehaviourConfig
    lateral_step_s: float
    lateral_m: np.ndarray
    scan_start_s: np.ndarray
    scan_end_s: np.ndarray
    scan_sign: np.ndarray

    @property
    def n_completed_trials(self) -> int:
        return int(np.sum(np.isfinite(self.trial_end_s)))

    @property
    def distance_m(self) -> float:
        """Distance run within the session (m)."""
        return float(np.interp(self.duration_s, self.t_knots, self.dist_knots))

    def pauses(self) -> np.ndarray:
        """(Q, 2) start and end times (s) of every pause phase, clipped to the session (`pause_spans`)."""
        return pause_spans(self.phase_start_s, self.phase_epoch, self.duration_s)

    def _on_route(self, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Segment, edge, edge length, distance along the segment (m) and skeleton point (N, 2) at route
        distances dist (m)."""
        seg = np.clip(np.searchsorted(self.seg_start_m, dist, side="left") - 1, 0, len(self.seg_start_m) - 1)
        along = dist - self.seg_start_m[seg]
        edge = self.seg_edge[seg]
        length = self.maze.edge_lengths[edge]
        along = np.clip(along, 0.0, length)
        return seg, edge, length, along, self.seg_from[seg] + along[:, None] * self.seg_unit[seg]

    def head_yaw_at(self, t: np.ndarray) -> np.ndarray:
        """(N,) rad: the head's yaw from VTE scan sweeps (0 outside scans; positive = to the left of travel)."""
        t = np.asarray(t, dtype=np.float64)
        yaw = np.zeros(len(t))
        if len(self.scan_start_s) == 0:
            return yaw
        k = np.searchsorted(self.scan_start_s, t, side="right") - 1
        inside = (k >= 0) & (t < self.scan_end_s[np.maximum(k, 0)])
        k = k[inside]
        since = t[inside] - self.scan_start_s[k]
        envelope = np.sin(np.pi * since / (self.scan_end_s[k] - self.scan_start_s[k]))
        sweep = np.sin(2 * np.pi * self.config.scan_sweep_hz * since)
        yaw[inside] = self.scan_sign[k] * self.config.scan_sweep_rad * envelope * sweep
        return yaw

    def _head_offset(self, t: np.ndarray, dist: np.ndarray) -> np.ndarray:
        """(N, 2) m: the head's lateral offset from the skeleton point, bounded by the track half-width."""
        hw = self.config.track_half_width_m
        grid = np.arange(len(self.lateral_m)) * self.lateral_step_s
        x = np.interp(t, grid, self.lateral_m) + self.config.scan_reach_m * np.sin(self.head_yaw_at(t))
        chord = self._on_route(dist + hw)[4] - self._on_route(np.maximum(dist - hw, 0.0))[4]
        norm = np.linalg.norm(chord, axis=1)
        lateral = hw * np.tanh(x / hw) * np.minimum(norm / (2 * hw), 1.0) / np.maximum(norm, 1e-12)
        return lateral[:, None] * np.stack([-chord[:, 1], chord[:, 0]], axis=1)

    def state_at(self, t: np.ndarray) -> dict[str, np.ndarray]:
        """True state at times t (s), (N,): pos (N, 2) m (the head: the skeleton point plus the lateral head
        offset), linear m and edge int16 (the skeleton point along the route), direction rad (travel direction:
        flipped while running back in a reversal), direction_class int8, speed m/s (along the skeleton), epoch
        int8, trial int16, route int8 (goal index of the current epoch, -1 otherwise). While paused the skeleton
        point and direction are those at the end of the last run."""
        t = np.asarray(t, dtype=np.float64)
        dist = np.interp(t, self.t_knots, self.dist_knots)
        speed = np.interp(t, self.t_knots, self.speed_knots)
        seg, edge, length, along, pos = self._on_route(dist)
        offset = np.where(self.seg_forward[seg], along, length - along)
        direction = self.seg_direction[seg]
        if np.any(np.diff(self.dist_knots) < 0):
            k = np.clip(np.searchsorted(self.t_knots, t, side="right") - 1, 0, len(self.t_knots) - 2)
            back = self.dist_knots[k + 1] < self.dist_knots[k]
            direction = np.where(back, np.mod(direction + np.pi, 2 * np.pi), direction)
        if len(self.lateral_m):
            pos = pos + self._head_offset(t, dist)
        phase = np.clip(np.searchsorted(self.phase_start_s, t, side="right") - 1, 0, len(self.phase_start_s) - 1)
        return {
            "pos": pos,
            "linear": self.maze.edge_start_linear[edge] + offset,
            "edge": edge.astype(np.int16),
            "direction": direction,
            "direction_class": direction_class(direction),
            "speed": speed,
            "epoch": self.phase_epoch[phase].astype(np.int8),
            "trial": self.phase_trial[phase].astype(np.int16),
            "route": self.phase_route[phase].astype(np.int8),
        }

    def trial_table(self) -> dict[str, np.ndarray]:
        """Per-trial and layout truth tables (free-length truth keys)."""
        return {
            "trial_start_s": self.trial_start_s,
            "trial_end_s": self.trial_end_s,
            "trial_forced_goal": self.trial_forced_goal.astype(np.int16),
            "trial_choice_goal": self.trial_choice_goal.astype(np.int16),
            "trial_correct": self.trial_correct.astype(np.int8),
            "goal_nodes": np.array(self.layout.goals, dtype=np.int16),
            "home_node": np.array([self.layout.home], dtype=np.int16),
        }


def pause_spans(phase_start_s: np.ndarray, phase_epoch: np.ndarray, duration_s: float) -> np.ndarray:
    """(Q, 2) start and end times (s) of every PAUSE phase of a phase sequence (start times (P,) s, epoch codes
    (P,)), the last one ending at duration_s; empty spans left out."""
    ends = np.append(phase_start_s[1:], np.inf)
    sel = phase_epoch == PAUSE
    out = np.stack([phase_start_s[sel], np.minimum(ends[sel], duration_s)], axis=1)
    return out[out[:, 1] > out[:, 0]]


def task_layout(maze: Maze) -> TaskLayout:
    """Detect the task layout of a maze (see the module docstring for the rules)."""
    deg = maze.degree()
    nodes = maze.nodes
    candidates = []
    for a, b in maze.edges.tolist():
        if deg[a] != 3 or deg[b] != 3:
            continue
        home, choice = sorted((a, b), key=lambda v: (nodes[v, 1], nodes[v, 0]))
        others = [n for _, n in maze.neighbours(choice) if n != home]
        if len(others) == 2 and all(np.isfinite(maze.distances(g, avoid=choice)[home]) for g in others):
            goals = tuple(sorted(others, key=lambda v: (nodes[v, 0], nodes[v, 1])))
            candidates.append(TaskLayout("alternation", home, goals, choice))
    if candidates:
        return candidates[0]
    leaves = maze.leaves()
    order = sorted(range(len(nodes)), key=lambda v: (nodes[v, 1], nodes[v, 0]))
    home = min(leaves, key=order.index) if leaves else 0
    goals = [v for v in leaves if v != home]
    if not goals:
        goals = [v for v in range(len(nodes)) if deg[v] != 2 and v != home]
    if not goals:
        goals = [int(np.argmax(maze.distances(home)))]
    return TaskLayout("out_and_back", home, tuple(int(g) for g in goals), -1)


def simulate_behaviour(maze: Maze, duration_s: float, config: BehaviourConfig, rng: np.random.Generator,
                       effects_rng: np.random.Generator | None = None) -> Behaviour:
    """Run the match-turn task on `maze` for `duration_s` seconds. `effects_rng` draws the realism effects
    (None: a child of `rng` from `rng.spawn`, which leaves rng's own draws as they are)."""
    if not duration_s > 0:
        raise ValueError(f"duration must be positive, got {duration_s} s")
    layout = task_layout(maze)
    builder = _PathBuilder(maze, config, rng, effects_rng or rng.spawn(1)[0], layout)
    n_goals = len(layout.goals)
    trials: list[tuple[float, float, int, int, int]] = []
    while builder.t < duration_s:
        builder.pause(config.start_pause_mean_s, -1, -1)
        if builder.t >= duration_s:
            break
        k = len(trials)
        start = builder.t
        forced = int(rng.integers(n_goals))
        builder.run(forced, FORCED, k)
        choice = -1
        correct = -1
        if builder.t < duration_s:
            if n_goals == 1 or rng.random() < config.p_correct:
                choice = forced
            else:
                choice = int(rng.choice([g for g in range(n_goals) if g != forced]))
            correct = int(choice == forced)
            builder.pause(config.start_pause_mean_s, k, -1)
            builder.run(choice, CHOICE, k, rewarded=bool(correct))
        end = builder.t if builder.t <= duration_s else np.nan
        trials.append((start, end, forced, choice, correct))
    return builder.finish(duration_s, trials)


class _PathBuilder:
    """Accumulates knots, route segments and phases run by run (one Python step per run or pause)."""

    def __init__(self, maze: Maze, config: BehaviourConfig, rng: np.random.Generator, fx: np.random.Generator,
                 layout: TaskLayout):
        self.maze, self.cfg, self.rng, self.fx, self.layout = maze, config, rng, fx, layout
        self.scans: list[tuple[float, float, int]] = []  # (start, end, sign)
        self.t = 0.0
        self.dist = 0.0
        self.knots: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = [(np.zeros(1), np.zeros(1), np.zeros(1))]
        self.segments: list[tuple[int, int, int]] = []  # (edge, from node, to node)
        self.phases: list[tuple[float, int, int, int]] = []
        self.seg_start: list[float] = []

    def pause(self, mean_s: float, trial: int, route: int) -> None:
        duration = self.rng.gamma(self.cfg.pause_shape, mean_s / self.cfg.pause_shape)
        if self.cfg.pause_log_sd > 0:
            sd = self.cfg.pause_log_sd
            duration *= np.exp(sd * self.fx.standard_normal() - 0.5 * sd**2)
        self.phases.append((self.t, PAUSE, trial, route))
        self.t += duration
        self.knots.append((np.array([self.t]), np.array([self.dist]), np.zeros(1)))

    def run(self, goal: int, epoch: int, trial: int, rewarded: bool = True) -> None:
        out, back = self.layout.route(self.maze, goal)
        self._leg(out, epoch, trial, goal, slow_at_choice=epoch == CHOICE)
        mean = self.cfg.reward_pause_mean_s if rewarded else self.cfg.error_pause_mean_s
        self.pause(mean, trial, goal)
        self._leg(back, epoch, trial, goal, slow_at_choice=False)

    def _leg(self, path: list[int], epoch: int, trial: int, route: int, slow_at_choice: bool) -> None:
        cfg, maze = self.cfg, self.maze
        self.phases.append((self.t, epoch, trial, route))
        pts = maze.nodes[path]
        lengths = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        starts = self.dist + np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
        for a, b, start in zip(path[:-1], path[1:], starts):
            self.segments.append((maze.edge_between(a, b), a, b))
            self.seg_start.append(float(start))
        total = float(lengths.sum())
        n = max(int(np.ceil(total / cfg.step_m)), 4)
        s = np.linspace(0.0, total, n + 1)
        mid = 0.5 * (s[1:] + s[:-1])
        speed_mid = self._speed_profile(mid, path, pts, lengths, total, slow_at_choice)
        stops = self._stops(path, lengths, s, slow_at_choice)
        for j, _, _ in stops:
            speed_mid = np.minimum(speed_mid, np.sqrt(2.0 * cfg.accel_m_s2 * np.abs(mid - s[j])))
        dt = np.diff(s) / speed_mid
        t = self.t + np.cumsum(dt)
        speed_knot = np.interp(s[1:], mid, speed_mid)
        speed_knot[-1] = 0.0
        if not stops:
            self.knots.append((t, self.dist + s[1:], speed_knot))
        shift, prev = 0.0, 0
        for j, kind, value in stops:  # knot j - 1 sits at s[j]: stop there, then splice in the excursion
            speed_knot[j - 1] = 0.0
            self.knots.append((t[prev:j] + shift, self.dist + s[1:][prev:j], speed_knot[prev:j]))
            at = float(t[j - 1] + shift)
            if kind == "scan":
                et, ed, ev = np.array([value]), np.zeros(1), np.zeros(1)
                self.scans.append((at, at + value, 1 if self.fx.random() < 0.5 else -1))
            else:
                et, ed, ev = self._reversal(value)
            self.knots.append((at + et, self.dist + s[j] + ed, ev))
            shift += float(et[-1])
            prev = j
        if stops:
            self.knots.append((t[prev:] + shift, self.dist + s[1:][prev:], speed_knot[prev:]))
        self.t = float(t[-1] + shift)
        self.dist += total

    def _stops(self, path: list[int], lengths: np.ndarray, s: np.ndarray,
               slow_at_choice: bool) -> list[tuple[int, str, float]]:
        """Stops of one leg, sorted: (grid index into s, "scan" with its duration s, or "reversal" with the
        distance run back m). A scan is at the choice node; reversals lie inside one edge, >= 0.1 m from its
        ends (the run back included) and >= 0.3 m from any other stop."""
        cfg, fx = self.cfg, self.fx
        step = s[1] - s[0]
        wanted: list[tuple[float, str, float]] = []
        choice = self.layout.choice
        if slow_at_choice and cfg.scan_probability > 0 and choice in path[1:-1] and fx.random() < cfg.scan_probability:
            at = float(np.cumsum(lengths)[path[1:-1].index(choice)])
            wanted.append((at, "scan", float(fx.gamma(4.0, cfg.scan_duration_mean_s / 4.0))))
        if cfg.reversal_rate_per_m > 0:
            margin = 0.1
            edge_start = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
            for _ in range(fx.poisson(cfg.reversal_rate_per_m * float(lengths.sum()))):
                back = float(fx.uniform(*cfg.reversal_length_m))
                room = np.maximum(lengths - back - 2 * margin, 0.0)
                if room.sum() <= 0:
                    continue
                i = int(fx.choice(len(lengths), p=room / room.sum()))
                wanted.append((float(edge_start[i] + back + margin + fx.uniform(0.0, room[i])), "reversal", back))
        kept: list[tuple[int, str, float]] = []
        for at, kind, value in wanted:
            j = int(np.clip(np.rint(at / step), 1, len(s) - 2))
            if all(abs(s[j] - s[k]) >= 0.3 for k, _, _ in kept):
                kept.append((j, kind, value))
        return sorted(kept)

    def _reversal(self, back: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Knots of a reversal relative to its stop (times s, distances m, speeds m/s): turn, run `back` metres
        back, turn, run forward to the stop again."""
        cfg = self.cfg
        u = np.linspace(0.0, back, max(int(np.ceil(back / cfg.step_m)), 4) + 1)
        mid = 0.5 * (u[1:] + u[:-1])
        v = np.minimum(cfg.reversal_speed_m_s, np.sqrt(2.0 * cfg.accel_m_s2 * np.minimum(mid, back - mid)))
        run_t = np.cumsum(np.diff(u) / v)
        run_v = np.interp(u[1:], mid, v)
        run_v[-1] = 0.0
        turn, run = cfg.turn_s, float(run_t[-1])
        et = np.concatenate([[turn], turn + run_t, [2 * turn + run], 2 * turn + run + run_t])
        ed = np.concatenate([[0.0], -u[1:], [-back], u[1:] - back])
        ev = np.concatenate([[0.0], run_v, [0.0], run_v])
        return et, ed, ev

    def _speed_profile(self, s: np.ndarray, path: list[int], pts: np.ndarray, lengths: np.ndarray, total: float,
                       slow_at_choice: bool) -> np.ndarray:
        cfg = self.cfg
        corr_m = cfg.speed_coherence_s * cfg.speed_mean_m_s
        step = s[1] - s[0] if len(s) > 1 else cfg.step_m
        rho = np.exp(-step / corr_m)
        white = self.rng.standard_normal(len(s))
        start = self.rng.standard_normal()
        g = lfilter([np.sqrt(1.0 - rho**2)], [1.0, -rho], white, zi=[rho * start])[0]
        speed = np.clip(cfg.speed_mean_m_s * np.exp(cfg.speed_log_sd * g), *cfg.speed_range_m_s)
        if len(path) > 2:
            heading = np.arctan2(*np.diff(pts, axis=0)[:, ::-1].T)
            turn = np.abs(phase_angle(np.diff(heading)))
            node_s = np.cumsum(lengths)[:-1]
            frac = 1.0 - (1.0 - cfg.corner_speed_fraction) * np.minimum(turn / (np.pi / 2), 1.0)
            scale = np.full(len(turn), cfg.corner_length_m)
            if slow_at_choice and self.layout.choice >= 0:
                at_choice = np.asarray(path[1:-1]) == self.layout.choice
                frac = np.where(at_choice, np.minimum(frac, cfg.choice_speed_fraction), frac)
                scale = np.where(at_choice, cfg.choice_length_m, scale)
            dip = (1.0 - frac)[None, :] * np.exp(-(((s[:, None] - node_s[None, :]) / scale[None, :]) ** 2))
            speed = speed * np.prod(1.0 - dip, axis=1)
        ramp = np.sqrt(2.0 * cfg.accel_m_s2 * np.minimum(s, total - s))
        return np.minimum(speed, ramp)

    def finish(self, duration_s: float, trials: list[tuple[float, float, int, int, int]]) -> Behaviour:
        maze = self.maze
        t = np.concatenate([k[0] for k in self.knots])
        d = np.concatenate([k[1] for k in self.knots])
        v = np.concatenate([k[2] for k in self.knots])
        seg = np.array(self.segments, dtype=np.int64).reshape(-1, 3)
        if len(seg) == 0:  # the session ended inside the first pause: stand at home facing the first run
            out, _ = self.layout.route(maze, 0)
            seg = np.array([[maze.edge_between(out[0], out[1]), out[0], out[1]]])
            self.seg_start = [0.0]
        frm = maze.nodes[seg[:, 1]]
        vec = maze.nodes[seg[:, 2]] - frm
        unit = vec / np.linalg.norm(vec, axis=1, keepdims=True)
        cfg = self.cfg
        lateral_step = 0.1
        n_lateral = int(np.ceil(max(duration_s, self.t) / lateral_step)) + 2
        lateral = np.zeros(0)
        if cfg.head_lateral_sd_m > 0 or self.scans:
            sigma = cfg.head_lateral_smoothing_s / lateral_step  # unit variance after smoothing white noise:
            gain = np.sqrt(2.0 * np.sqrt(np.pi) * sigma)  # a unit-sum Gaussian kernel keeps 1 / (2 sqrt(pi) sigma)
            white = self.fx.standard_normal(n_lateral)
            lateral = cfg.head_lateral_sd_m * gain * gaussian_filter1d(white, sigma, mode="nearest")
        scans = np.array(self.scans, dtype=np.float64).reshape(-1, 3)
        ph = np.array(self.phases, dtype=np.float64).reshape(-1, 4)
        tr = np.array(trials, dtype=np.float64).reshape(-1, 5)
        return Behaviour(
            maze=maze,
            layout=self.layout,
            duration_s=float(duration_s),
            t_knots=t,
            dist_knots=d,
            speed_knots=v,
            seg_start_m=np.asarray(self.seg_start),
            seg_edge=seg[:, 0],
            seg_forward=maze.edges[seg[:, 0], 0] == seg[:, 1],
            seg_from=frm,
            seg_unit=unit,
            seg_direction=direction_of(unit[:, 0], unit[:, 1]),
            phase_start_s=ph[:, 0],
            phase_epoch=ph[:, 1].astype(np.int8),
            phase_trial=ph[:, 2].astype(np.int16),
            phase_route=ph[:, 3].astype(np.int8),
            trial_start_s=tr[:, 0],
            trial_end_s=tr[:, 1],
            trial_forced_goal=tr[:, 2].astype(np.int16),
            trial_choice_goal=tr[:, 3].astype(np.int16),
            trial_correct=tr[:, 4].astype(np.int8),
            config=cfg,
            lateral_step_s=lateral_step,
            lateral_m=lateral,
            scan_start_s=scans[:, 0],
            scan_end_s=scans[:, 1],
            scan_sign=scans[:, 2],
        )
