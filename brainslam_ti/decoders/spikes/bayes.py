"""Bayesian population decoder of position from sorted spikes, giving the `Decodes` stream the CNN gives.

Method (Zhang et al. 1998 J Neurophysiol 79:1017; Brown et al. 1998 J Neurosci 18:7411):
- Bins: every maze edge is cut into equal bins of about `bin_m` (bins end at the maze's nodes); distances
  between bin centres are measured along the skeleton (`graph_bins`).
- Rate maps from the training part (the first `train_fraction` of the session, the CNN's split): spike counts
  and occupancy per bin over running samples only (speed >= `min_speed_mps`, and inside the session's run
  intervals `epochs_attr` when it lists them), each smoothed with a Gaussian of
  the graph distance (normalised convolution, so smoothing follows the track through junctions), rate =
  smoothed counts / smoothed occupancy, floored at `min_rate_hz`. Bins with less smoothed occupancy than
  `min_occupancy_s` are never decoded.
- Flat prior: in each causal window (t - window_s, t], independent Poisson units, posterior proportional to
  prod_u rate_u(x)^n_u exp(-window_s * rate_u(x)).
- Continuity prior (`continuity=True`): a forward (causal) filter over the bins, an HMM whose transition from
  one step to the next is a Gaussian of the graph distance with sigma = `random_walk_mps` * step_s, mixed
  with a uniform jump of probability `jump_probability` per step; each step's emission is the Poisson
  likelihood of the spikes of that step only, (t - step_s, t], so every spike enters the filter once and the
  past reaches the present through the prior (the window does not apply).
- Estimate: the posterior mean of the bins within `local_mean_m` (along the graph) of the posterior mode,
  projected on the skeleton: the mode refined by its neighbourhood (a global posterior mean between two arms
  would lie off the track).
- Speed and travel direction (`causal_kinematics`): least-squares velocity over the last `kinematics_window_s`
  of the decoded track with its jumps (steps faster than `max_speed_mps`) removed, taken along the decoded
  bin's edge (travel on the maze is along its edges); the direction is carried forward while the speed is
  under `min_speed_mps`.
Test decodes start one window after the split, so no spike of a scored window precedes the split (the
CNN's rule that train and test share no input); `running_only` hands on only those inside the run intervals.
Library entry points: `decoder_table` (decodes and the table; `brainslam-ti decode-bayes` and `map --decoder
bayes` write them through `pipelines.decode.decode_and_score_spikes`); `prepare`, `fit`, `posterior` and `decodes_from_posterior` are its steps.
The time-shifted-label control fits the rate maps to training positions rotated in time by at least
`shift.MIN_SHIFT_S` each way round the training part (by default the least correlated such shift, as for
the CNN), then decodes the same test windows.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from tqdm import tqdm

from ...geometry import direction_of
from ..decodes import Decodes
from ...features.compute import FeatureConfig, Labels, session_labels, tracking_labels
from ...recording.maze import Maze, hold_last
from ..perturb import CNN_STEP_S
from .ratemaps import occupancy_and_counts
from ...recording.session import Session, Units

SEGMENTS = ("test", "all")
#: Most bins a maze may be cut into (its (B, B) distance, kernel and transition matrices are float64).
MAX_BINS = 4000
#: Region of the synthetic generator whose cells stand for sorted CA1 units.
SYNTH_REGION = "hpc"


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
    train_fraction: leading fraction of the session whose spikes and positions make the rate maps.
    position_dt_s: sampling interval of the position stream the rate maps are made from (s).
    continuity: use the continuity prior (forward filter) instead of the flat prior. random_walk_mps: the
    filter's random-walk scale (m/s): sigma of one step's displacement along the graph = random_walk_mps *
    step_s. jump_probability: per-step probability of a jump to any bin (recovers from a lost track).
    local_mean_m: the estimate is the posterior mean of the bins within this distance (m, along the graph) of
    the posterior mode, projected on the skeleton (0: the mode's bin centre).
    kinematics_window_s: span (s) of the causal velocity fit of the decoded positions. max_speed_mps: a decoded
    step faster than this (m/s; rats run at up to about 1.5 m/s) is a jump of the decode and left out of it.
    qualities: unit quality labels (Units/quality) that are decoded. epochs_attr: session attribute with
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
    qualities: tuple[str, ...] = ("good",)
    epochs_attr: str | None = "runs_s"
    running_only: bool = False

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


# ---- bins on the maze graph -----------------------------------------------------------------------------
@dataclass(frozen=True)
class GraphBins:
    """B bins along the skeleton. edge (B,) int: the edge of each bin; xy (B, 2) m: bin centres; linear_edges
    (B + 1,) m: bin boundaries in the maze's linear coordinate (`Maze.project(...).linear`); distance (B, B) m:
    shortest distance along the skeleton between bin centres."""

    edge: np.ndarray
    xy: np.ndarray
    linear_edges: np.ndarray
    distance: np.ndarray

    def __len__(self) -> int:
        return len(self.edge)


def graph_bins(maze: Maze, bin_m: float) -> GraphBins:
    """Each edge cut into ceil(length / bin_m) equal bins; graph distances between bin centres (Dijkstra over
    a chain of bin centres per edge joined at the maze's nodes)."""
    lengths = maze.edge_lengths
    counts = np.maximum(np.ceil(lengths / bin_m - 1e-9), 1)
    if counts.sum() > MAX_BINS:
        raise BayesError(f"maze '{maze.name}' has {maze.length:.4g} m of track: {counts.sum():.0f} bins of {bin_m} m, "
                         f"more than {MAX_BINS} (is the maze in metres?)")
    counts = counts.astype(int)
    n_bins, n_nodes = int(counts.sum()), len(maze.nodes)
    edge = np.repeat(np.arange(len(lengths)), counts)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    k = np.arange(n_bins) - first[edge]
    width = lengths[edge] / counts[edge]
    xy = maze.point_at(edge, (k + 0.5) * width)
    linear_edges = np.append(maze.edge_start_linear[edge] + k * width, maze.length)
    rows, cols, weights = [], [], []
    for e, (a, b) in enumerate(maze.edges.tolist()):
        chain = [n_bins + a, *range(first[e], first[e] + counts[e]), n_bins + b]
        h = lengths[e] / counts[e]
        rows += chain[:-1]
        cols += chain[1:]
        weights += [h / 2] + [h] * (counts[e] - 1) + [h / 2]
    graph = coo_matrix((weights, (rows, cols)), shape=(n_bins + n_nodes,) * 2)
    distance = dijkstra(graph, directed=False, indices=np.arange(n_bins))[:, :n_bins]
    return GraphBins(edge=edge, xy=xy, linear_edges=linear_edges, distance=distance)


# ---- rate maps --------------------------------------------------------------------------------------------
@dataclass
class RateMaps:
    """rates_hz (U, B) smoothed, floored rate maps; occupancy_s (B,) smoothed running occupancy; decodable (B,)
    bool: bins with at least min_occupancy_s of smoothed occupancy."""

    bins: GraphBins
    rates_hz: np.ndarray
    occupancy_s: np.ndarray
    decodable: np.ndarray


def fit_rate_maps(times_s: np.ndarray, unit: np.ndarray, n_units: int, t_s: np.ndarray, linear_m: np.ndarray,
                  speed_mps: np.ndarray, bins: GraphBins, cfg: BayesConfig) -> RateMaps:
    """Rate maps from spikes (times_s (K,) s, unit (K,) int) and a regularly sampled position stream (t_s (N,) s,
    linear_m (N,) m along the maze, NaN where invalid; speed_mps (N,)), over running samples."""
    speed = np.nan_to_num(np.asarray(speed_mps, dtype=float), nan=-1.0)
    occupancy, counts = occupancy_and_counts(times_s, unit, n_units, t_s, linear_m, bins.linear_edges,
                                             speed_m_s=speed, min_speed=cfg.min_speed_mps - 1e-12)
    kernel = np.exp(-0.5 * (bins.distance / cfg.smoothing_m) ** 2)
    occ = kernel @ occupancy
    decodable = occ >= max(cfg.min_occupancy_s, 1e-12)
    if not decodable.any():
        raise BayesError(f"no bin has {cfg.min_occupancy_s} s of running occupancy in the training part "
                         f"(running: speed >= {cfg.min_speed_mps} m/s)")
    with np.errstate(invalid="ignore", divide="ignore"):
        rates = np.where(decodable, (counts @ kernel) / occ, 0.0)
    return RateMaps(bins=bins, rates_hz=np.maximum(rates, cfg.min_rate_hz), occupancy_s=occ, decodable=decodable)


# ---- likelihood and posterior -------------------------------------------------------------------------------
def window_counts(times_s: np.ndarray, unit: np.ndarray, n_units: int, t_end: np.ndarray, duration_s: float) -> np.ndarray:
    """(N, U) spike counts of each unit in the causal windows (t_end - duration_s, t_end] (s)."""
    t_end = np.asarray(t_end, dtype=float)
    out = np.zeros((len(t_end), n_units), dtype=np.int64)
    order = np.argsort(unit, kind="stable")
    bounds = np.searchsorted(np.asarray(unit)[order], np.arange(n_units + 1))
    times = np.asarray(times_s, dtype=float)[order]
    for u in range(n_units):
        tu = times[bounds[u] : bounds[u + 1]]
        out[:, u] = np.searchsorted(tu, t_end, side="right") - np.searchsorted(tu, t_end - duration_s, side="right")
    return out


def log_likelihood(maps: RateMaps, counts: np.ndarray, duration_s: float) -> np.ndarray:
    """(N, B) Poisson log likelihood (up to a constant per window) of (N, U) window counts in windows of
    duration_s (s) at every bin; -inf at bins that are not decodable."""
    rates = maps.rates_hz
    out = counts @ np.log(rates * duration_s) - duration_s * rates.sum(axis=0)
    out[:, ~maps.decodable] = -np.inf
    return out


def flat_posterior(loglik: np.ndarray) -> np.ndarray:
    """(N, B) posterior under a flat prior: the normalised exponential of each row of the log likelihood."""
    p = np.exp(loglik - loglik.max(axis=1, keepdims=True))
    return p / p.sum(axis=1, keepdims=True)


def transition_matrix(maps: RateMaps, sigma_m: float, jump_probability: float) -> np.ndarray:
    """(B, B) column-stochastic transition T[i, j] = P(bin i at the next step | bin j now) over the decodable
    bins: a Gaussian of the graph distance (sigma_m, m) mixed with a uniform jump of probability jump_probability."""
    ok = maps.decodable
    g = np.exp(-0.5 * (maps.bins.distance / sigma_m) ** 2) * ok[:, None]
    g /= np.maximum(g.sum(axis=0, keepdims=True), 1e-300)
    return (1.0 - jump_probability) * g + jump_probability * ok[:, None] / ok.sum()


def forward_filter(loglik: np.ndarray, transition: np.ndarray, decodable: np.ndarray, progress: bool = False) -> np.ndarray:
    """(N, B) causal posteriors P(bin at step k | spikes up to step k) of an HMM with the given (B, B)
    column-stochastic transition and (N, B) per-step emission log likelihoods; the first step's prior is flat
    over the decodable bins."""
    post = np.zeros(loglik.shape)
    prior = decodable / decodable.sum()
    for k in tqdm(range(len(loglik)), desc="forward filter", unit="step", disable=not progress, leave=False):
        row = loglik[k]
        p = np.exp(row - row.max()) * prior
        post[k] = p / p.sum()
        prior = transition @ post[k]
    return post


def local_mean(post: np.ndarray, bins: GraphBins, radius_m: float, chunk: int = 4096) -> np.ndarray:
    """(N, 2) m: for each (B,) posterior row, the posterior-weighted mean of the bin centres within radius_m (m,
    along the graph) of its mode: the mode refined by its neighbourhood, never averaged across arms."""
    out = np.empty((len(post), 2))
    for start in range(0, len(post), chunk):
        p = post[start : start + chunk]
        w = p * (bins.distance[np.argmax(p, axis=1)] <= radius_m + 1e-9)
        out[start : start + chunk] = (w @ bins.xy) / w.sum(axis=1, keepdims=True)
    return out


# ---- kinematics of the decoded track ------------------------------------------------------------------------
def causal_kinematics(t: np.ndarray, xy: np.ndarray, along: np.ndarray, window_s: float, max_speed: float,
                      min_speed: float) -> tuple[np.ndarray, np.ndarray]:
    """Speed (N,) m/s and travel direction (N,) rad in [0, 2 pi) at times t (N,) s of a decoded track xy (N, 2)
    m whose points lie on edges with unit vectors `along` (N, 2).

    Steps faster than max_speed (m/s) are jumps of the decode, not travel: they are removed from the track
    before its velocity is fitted (least squares over the points in [t - window_s, t], causal). Travel is along
    the current edge: speed is the velocity's component along it, direction the edge's way round that has the
    component positive; the direction is carried forward while the speed is under min_speed (0 before)."""
    t = np.asarray(t, dtype=float)
    step = np.diff(xy, axis=0)
    travel = np.hypot(step[:, 0], step[:, 1]) <= max_speed * np.diff(t)
    track = np.vstack([xy[:1], xy[:1] + np.cumsum(step * travel[:, None], axis=0)])
    start = np.searchsorted(t, t - window_s - 1e-9, side="left")
    velocity = np.zeros((len(t), 2))
    for k in range(len(t)):
        tt = t[start[k] : k + 1]
        if len(tt) < 2:
            continue
        dt = tt - tt.mean()
        velocity[k] = dt @ (track[start[k] : k + 1] - track[start[k] : k + 1].mean(axis=0)) / (dt @ dt)
    component = np.einsum("nk,nk->n", velocity, along)
    heading = np.where(component >= 0, 1.0, -1.0)[:, None] * along
    direction = direction_of(heading[:, 0], heading[:, 1])
    moving = np.abs(component) >= min_speed
    return np.abs(component), np.where(np.maximum.accumulate(moving), hold_last(direction, moving), 0.0)


# ---- session inputs -------------------------------------------------------------------------------------------
def session_spikes(session: Session, qualities: tuple[str, ...] = ("good",)) -> Units:
    """The session's sorted units of the given qualities (Units/), else a synthetic session's simulated spikes
    of its hpc cells (Truth/spike_sample, spike_cell, cell_region; times from the sample clock) as units."""
    if session.units is not None:
        keep = np.isin(np.asarray(session.units.quality), list(qualities))
        if not keep.any():
            raise BayesError(f"no unit has quality {list(qualities)} (the session's qualities: "
                             f"{sorted(set(session.units.quality))})")
        return session.units.subset(keep)
    truth = session.truth or {}
    if not all(k in truth for k in ("spike_sample", "spike_cell", "cell_region")):
        raise BayesError("the session has no sorted units (Units/) and no simulated spikes (Truth/spike_sample, "
                         "spike_cell, cell_region): the spike decoder has nothing to decode")
    regions = session.attrs.get("region_index", ["hpc", "pfc", "pc"])
    if SYNTH_REGION not in regions:
        raise BayesError(f"the session's cell regions {regions} have no '{SYNTH_REGION}'")
    cells = np.flatnonzero(np.asarray(truth["cell_region"]) == regions.index(SYNTH_REGION))
    if len(cells) == 0:
        raise BayesError(f"the session has no simulated {SYNTH_REGION} cells")
    sample = np.asarray(truth["spike_sample"], dtype=np.int64)
    cell = np.asarray(truth["spike_cell"], dtype=np.int64)
    lookup = np.full(len(truth["cell_region"]), -1, dtype=np.int32)
    lookup[cells] = np.arange(len(cells))
    keep = lookup[cell] >= 0
    times = session.time()[sample[keep]]
    order = np.argsort(times, kind="stable")
    return Units(times_s=times[order], unit=lookup[cell[keep]][order], names=[f"cell{c}" for c in cells],
                 quality=["good"] * len(cells))


def running_epochs(session: Session, t: np.ndarray, attr: str | None) -> np.ndarray:
    """(N,) bool: times t (s) inside the [start, end] intervals of session attribute `attr`, all True when the
    session has no such attribute (or attr is None)."""
    if attr is None or attr not in session.attrs:
        return np.ones(len(t), bool)
    intervals = np.asarray(session.attrs[attr], dtype=float).reshape(-1, 2)
    t = np.asarray(t, dtype=float)
    return ((t[:, None] >= intervals[:, 0]) & (t[:, None] <= intervals[:, 1])).any(axis=1)


def session_span(session: Session) -> tuple[float, float]:
    """First and last time (s) of the session: its LFP clock, else its tracking."""
    if session.n_samples > 0:
        times = session.time()
        return float(times[0]), float(times[-1])
    if session.tracking is None or len(session.tracking.t) < 2:
        raise BayesError("a session without LFP needs Tracking/ (camera frames) for its positions")
    return float(session.tracking.t[0]), float(session.tracking.t[-1])


def position_labels(session: Session, t: np.ndarray) -> Labels:
    """Positions, speed and direction at times t (s) by the CNN's label rules (`features.tracking_labels`:
    projected onto the maze, short gaps filled, smoothed): from Tracking/, else from Data/Pos."""
    cfg = FeatureConfig()
    if session.tracking is not None and len(session.tracking.t) >= 2:
        return tracking_labels(session.tracking, session.maze, t, cfg)
    if session.n_samples > 0 and session.pos is not None:
        times = session.time()
        idx = np.clip(np.searchsorted(times, t), 0, session.n_samples - 1)
        return session_labels(session, idx + 1, cfg)
    raise BayesError("the session has no positions (Tracking/ or Data/Pos) to make rate maps from")


# ---- the decoder on a session -------------------------------------------------------------------------------
@dataclass
class BayesRun:
    """What `prepare` reads from a session once: its spikes, the maze and its bins, the training part's position
    stream (train_t (M,) s, labels, linear position along the maze, NaN where unused), the split time and the
    session's span (s); `decode_times` gives the decode times of a segment."""

    spikes: Units
    maze: Maze
    bins: GraphBins
    train_t: np.ndarray
    train_labels: Labels
    train_linear: np.ndarray
    split_s: float
    span: tuple[float, float]
    config: BayesConfig

    def decode_times(self, segment: str) -> np.ndarray:
        """(N,) decode times (s): every step_s from one window after the split ('test') or after the session's
        start ('all') to its end."""
        if segment not in SEGMENTS:
            raise BayesError(f"segment must be one of {SEGMENTS}, got '{segment}'")
        cfg = self.config
        start = self.split_s if segment == "test" else self.span[0]
        t = start + cfg.window_s + cfg.step_s * np.arange(int(np.floor((self.span[1] - start - cfg.window_s) / cfg.step_s + 1e-9)) + 1)
        if len(t) < 2:
            raise BayesError(f"the {segment} segment ({self.span[1] - start:.1f} s) holds fewer than two "
                             f"{cfg.window_s} s windows")
        return t


def prepare(session: Session, cfg: BayesConfig = BayesConfig()) -> BayesRun:
    """Spikes, maze bins and the training part's position stream of a session."""
    if session.maze is None:
        raise BayesError("the spike decoder bins positions along the maze skeleton, and the session has none "
                         "(pass --maze FILE.json)")
    spikes = session_spikes(session, cfg.qualities)
    t0, t1 = session_span(session)
    split = t0 + cfg.train_fraction * (t1 - t0)
    train_t = np.arange(t0, split, cfg.position_dt_s)
    labels = position_labels(session, train_t)
    if not labels.valid.any():
        raise BayesError("no position of the training part is valid (tracking dropouts?)")
    use = labels.valid & running_epochs(session, train_t, cfg.epochs_attr)
    if not use.any():
        raise BayesError(f"no valid position of the training part lies in a running epoch ('{cfg.epochs_attr}')")
    linear = np.full(len(train_t), np.nan)
    linear[use] = session.maze.project(np.c_[labels.x, labels.y][use]).linear
    return BayesRun(spikes=spikes, maze=session.maze, bins=graph_bins(session.maze, cfg.bin_m), train_t=train_t,
                    train_labels=labels, train_linear=linear, split_s=split, span=(t0, t1), config=cfg)


def shift_samples(run: BayesRun, shift_s: float | None = None) -> int:
    """Samples of the training position stream by which the control rotates it: shift_s (s) rounded up, or the
    allowed shift whose rotated labels correlate least with the originals (`shift.rotation_correlation`).
    Both ways round the training part the shift is at least `shift.MIN_SHIFT_S`."""
    from ..shift import choose_shift, rotation_correlation

    lab = run.train_labels
    return choose_shift(len(run.train_t), run.config.position_dt_s,
                        lambda: rotation_correlation([lab.x, lab.y, lab.speed, np.cos(lab.direction), np.sin(lab.direction)],
                                                     lab.valid), shift_s, BayesError)


def fit(run: BayesRun, shift: int = 0) -> RateMaps:
    """Rate maps of the training part; with shift > 0 the training positions are rotated by `shift` samples
    (sample i gets the position of sample (i + shift) mod n), the time-shifted-label control."""
    from ..shift import rotation_source

    linear, speed = run.train_linear, run.train_labels.speed
    if shift:
        source = rotation_source(len(linear), shift)
        linear, speed = linear[source], speed[source]
    s = run.spikes
    inside = s.times_s < run.split_s
    return fit_rate_maps(s.times_s[inside], s.unit[inside], s.n_units, run.train_t, linear, speed, run.bins, run.config)


def posterior(run: BayesRun, maps: RateMaps, t: np.ndarray, progress: bool = False) -> np.ndarray:
    """(N, B) causal posteriors at decode times t (s): flat prior over the window, or the forward filter."""
    cfg, s = run.config, run.spikes
    if not cfg.continuity:
        return flat_posterior(log_likelihood(maps, window_counts(s.times_s, s.unit, s.n_units, t, cfg.window_s), cfg.window_s))
    loglik = log_likelihood(maps, window_counts(s.times_s, s.unit, s.n_units, t, cfg.step_s), cfg.step_s)
    transition = transition_matrix(maps, cfg.random_walk_mps * cfg.step_s, cfg.jump_probability)
    return forward_filter(loglik, transition, maps.decodable, progress)


def decodes_from_posterior(run: BayesRun, t: np.ndarray, post: np.ndarray, reference: Labels | None) -> Decodes:
    """Decodes at times t from (N, B) posteriors: the posterior mean near the mode (`local_mean`) projected on
    the skeleton, the causal speed and direction of the decoded track, and `reference` (NaN where invalid) as
    ref_*."""
    maze, cfg = run.maze, run.config
    estimate = maze.project(local_mean(post, run.bins, cfg.local_mean_m))
    xy, along = estimate.xy, maze.edge_units[estimate.edge]
    speed, direction = causal_kinematics(t, xy, along, cfg.kinematics_window_s, cfg.max_speed_mps, cfg.min_speed_mps)
    ref = {} if reference is None else {f"ref_{k}": getattr(reference, k) for k in ("x", "y", "speed", "direction")}
    return Decodes(t=t, x=xy[:, 0].copy(), y=xy[:, 1].copy(), speed=speed, direction=direction, **ref)


# ---- the decoder table --------------------------------------------------------------------------------------
def scores(decodes: Decodes, min_speed: float, epochs: np.ndarray | None = None) -> dict:
    """`decoders.table.errors` plus, over the running steps (reference speed >= min_speed, m/s, and inside the
    (N,) bool `epochs` if given): location_median_running_cm, location_mae_running_cm,
    direction_mae_running_deg, speed_mae_running_cm_s and n_running (None where no step runs)."""
    from ...geometry import angle_error
    from ..table import errors

    out = errors(decodes, min_speed)
    ok = np.isfinite(decodes.ref_x) & np.isfinite(decodes.ref_direction) & (np.nan_to_num(decodes.ref_speed) >= min_speed)
    if epochs is not None:
        ok &= epochs
    dist = np.hypot(decodes.x - decodes.ref_x, decodes.y - decodes.ref_y)[ok]
    running = {
        "location_median_running_cm": 100 * np.median(dist) if ok.any() else None,
        "location_mae_running_cm": 100 * dist.mean() if ok.any() else None,
        "direction_mae_running_deg": np.degrees(angle_error(decodes.direction, decodes.ref_direction)[ok]).mean() if ok.any() else None,
        "speed_mae_running_cm_s": 100 * np.abs(decodes.speed - decodes.ref_speed)[ok].mean() if ok.any() else None,
    }
    out.update({k: None if v is None else float(v) for k, v in running.items()})
    out["n_running"] = int(ok.sum())
    return out


def truth_reference(session: Session, t: np.ndarray) -> Labels | None:
    """A synthetic session's true position, speed and direction at times t (s), or None without truth."""
    truth = session.truth or {}
    if session.n_samples == 0 or not all(k in truth for k in ("pos", "speed", "direction")):
        return None
    from ..oracle import reference_at

    pos, speed, direction = reference_at(session, t)
    return Labels(x=pos[:, 0], y=pos[:, 1], speed=speed, direction=direction, valid=np.ones(len(t), bool))


#: Rows of the decoder table: key -> label.
TABLE_ROWS = {"bayes": "Bayes (as configured)", "flat_prior": "flat prior", "continuity": "continuity prior",
              "time_shifted": "time-shifted labels", "flat_prior_time_shifted": "flat, time-shifted",
              "continuity_time_shifted": "continuity, time-shifted", "bayes_vs_truth": "Bayes vs ground truth"}


def decoder_table(session: Session, cfg: BayesConfig = BayesConfig(), segment: str = "test", controls: bool = True,
                  shift_s: float | None = None, progress: bool = False, shifted_priors: bool = False) -> tuple[Decodes, dict]:
    """The configured decoder's decodes of `segment` (inside the running epochs only with cfg.running_only) and
    the decoder table (JSON-able), scored on every test window (test_from_s to test_to_s, s): the configured
    decoder, both priors, with `controls` the time-shifted-label control of the configured decoder (skipped, with
    the reason in 'control', when the training part is too short to shift) and with `shifted_priors` that control
    of both priors too, and the configured decoder against the ground truth on synthetic sessions."""
    run = prepare(session, cfg)
    t_all = run.decode_times(segment)
    labels = position_labels(session, t_all)
    maps = fit(run)
    post = posterior(run, maps, t_all, progress)
    reference = labels if labels.valid.any() else None
    decodes = decodes_from_posterior(run, t_all, post, reference)
    if cfg.running_only:
        if cfg.epochs_attr not in session.attrs:
            raise BayesError(f"running_only (--runs-only) needs the run intervals of the session attribute "
                             f"'{cfg.epochs_attr}' (import-neuralynx writes them); this session has none")
        keep = running_epochs(session, t_all, cfg.epochs_attr)
        if keep.sum() < 2:
            raise BayesError(f"fewer than two decodes of the {segment} segment lie in a running epoch")
        kept = None if reference is None else Labels(**{f.name: getattr(reference, f.name)[keep] for f in dataclasses.fields(Labels)})
        handed_on = decodes_from_posterior(run, t_all[keep], post[keep], kept)
    else:
        handed_on = decodes
    info = {"decoder": "bayes", "config": dataclasses.asdict(cfg), "n_units": run.spikes.n_units, "n_bins": len(run.bins),
            "decodable_bins": int(maps.decodable.sum()), "split_s": run.split_s, "segment_scored": "test"}
    if not decodes.has_reference:
        return handed_on, info
    t = run.decode_times("test")
    test_labels = position_labels(session, t)
    epochs = running_epochs(session, t, cfg.epochs_attr)
    test = decodes.slice(int(np.searchsorted(t_all, t[0] - 1e-9)), len(t_all))  # the test part, on t_all's own grid
    test_epochs = running_epochs(session, test.t, cfg.epochs_attr)
    table = {**info, "n_windows": len(t), "test_from_s": float(t[0] - cfg.window_s), "test_to_s": float(t[-1]),
             "min_speed_mps": cfg.min_speed_mps, "running_epochs": cfg.epochs_attr if cfg.epochs_attr in session.attrs
             else None, "bayes": scores(test, cfg.min_speed_mps, test_epochs)}

    def row(continuity: bool, rate_maps: RateMaps) -> dict:
        """Scores on the test windows of one prior with the given rate maps (the configured decoder's posterior
        is reused when it was computed on these very windows)."""
        other = dataclasses.replace(run, config=dataclasses.replace(cfg, continuity=continuity))
        reuse = segment == "test" and continuity == cfg.continuity and rate_maps is maps
        p = post if reuse else posterior(other, rate_maps, t, progress)
        return scores(decodes_from_posterior(other, t, p, test_labels), cfg.min_speed_mps, epochs)

    for key, continuity in (("flat_prior", False), ("continuity", True)):
        table[key] = row(continuity, maps)
    if controls:
        try:
            shift = shift_samples(run, shift_s)
        except BayesError as exc:
            table["control"] = {"kind": "time-shifted labels", "skipped": str(exc)}
        else:
            shifted = fit(run, shift)
            table["time_shifted"] = row(cfg.continuity, shifted)
            if shifted_priors:
                for key, continuity in (("flat_prior_time_shifted", False), ("continuity_time_shifted", True)):
                    table[key] = dict(table["time_shifted"]) if continuity == cfg.continuity else row(continuity, shifted)
            table["control"] = {"kind": "time-shifted labels", "label_shift_s": shift * cfg.position_dt_s}
    truth = truth_reference(session, test.t)
    if truth is not None:
        against = Decodes(t=test.t, x=test.x, y=test.y, speed=test.speed, direction=test.direction, ref_x=truth.x,
                          ref_y=truth.y, ref_speed=truth.speed, ref_direction=truth.direction)
        table["bayes_vs_truth"] = scores(against, cfg.min_speed_mps, test_epochs)
    return handed_on, table


def format_table(table: dict) -> str:
    """The decoder table as aligned text (cm, deg, cm/s): errors over the running steps, then the median over all."""
    def cell(v: float | None) -> str:
        return "-" if v is None else f"{v:.1f}"

    lines = [f"{'':<24}{'running: median cm':>19}{'MAE cm':>8}{'direction deg':>15}{'speed cm/s':>12}{'steps':>7}"
             f"{'all: median cm':>16}{'windows':>9}"]
    for key, label in TABLE_ROWS.items():
        if key in table:
            r = table[key]
            lines.append(f"{label:<24}{cell(r['location_median_running_cm']):>19}{cell(r['location_mae_running_cm']):>8}"
                         f"{cell(r['direction_mae_running_deg']):>15}{cell(r['speed_mae_running_cm_s']):>12}{r['n_running']:>7}"
                         f"{cell(r['location_median_cm']):>16}{r['n_scored']:>9}")
    return "\n".join(lines)
