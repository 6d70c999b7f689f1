"""Hidden-Markov-model smoothers of a decode stream: baselines that get only what the SLAM gets (t, x, y, speed,
direction), the skeleton HMM also the maze skeleton.

Two state spaces, one model:
  grid_hmm      positions on a square grid (cells of cell_m) over the decodes' extent plus margin_m (or given
                bounds): uses nothing but the decodes.
  skeleton_hmm  positions along the skeleton's edges, about cell_m apart (map matching of a GPS trace, Newson &
                Krumm 2009): the rat stays on the track, and a move passes through junctions along the graph.
Motion into step i (dt = t[i] - t[i-1]): the decoded move u = dt * speed * (cos, sin)(direction) plus Gaussian
diffusion of s.d. dt * sqrt(motion_sd_mps^2 + (speed_sd_frac * speed)^2) per axis, at least MIN_SD_CELLS of a
cell so that a move shorter than a cell is not lost to rounding. On the grid this is a shifted Gaussian kernel,
applied as two 1-D convolutions (one per axis; mass that would leave the grid is renormalised onto it). On the
skeleton a state moves to the states at most reach_m away along the track, weighted by the same Gaussian of
(their displacement - u) and renormalised over them, so only the move's component along the track counts and at
a junction it picks the branch the decoded direction points into. (Mixing in a share of moves that ignore the
decoded direction, tried for the decoder's wrong directions near turns, made both HMMs worse on the tuning seeds.)
Decoder regime: a two-state Markov chain independent of position, entered at jump_rate_hz and left after
jump_duration_s on average (the decoder's persistent stretches on another arm). Normal: a decode is the position
plus Gaussian noise of decode_sd_m per axis, mixed (weight floor_weight) with the flat density; jumped: every
decode has the flat density, that of a decode anywhere on the grid (1 / its area) or anywhere on the track
(1 / (skeleton length * jump_spread_m)). Decodes with a predicted s.d. (x_sd, y_sd; and use_sd on) have a
normal-regime s.d. per step and axis of decode_sd_m times that axis's s.d. over a reference s.d.
(`Decodes.relative_sd`: the median s.d. over the whole stream for the smoother, over the decodes so far for the
filter, which then runs a forward pass of its own): a decode the decoder doubts is spread wider, a typical one
keeps decode_sd_m. Both regimes share the position chain, so forward-backward runs over (regime, position), in
float64 (float32 messages underflowed to disjoint supports).
Estimates: causal = the posterior mean given decodes 0..i (the forward filter, the online baseline); offline =
the posterior mean given every decode (forward-backward, the offline baseline; forward messages kept every
checkpoint_steps when all of them do not fit in memory_mb, and recomputed in between); jump_probability = the
posterior probability of the jumped regime. Units: m, s, m/s, 1/s.
The defaults were chosen on tuning seeds 1 and 3 only (the cnn-like oracle stream of default 25-min sessions) by
the coordinate search of tools/bench_baselines.py --tune: two rounds on their test segments (the last 20 %) from
first guesses, then rounds on the whole sessions (the grid: decode_sd_m, motion, speed s.d., jump_duration_s,
restart_prob; the skeleton: every field). The objective is flat near the optimum (most single changes move the
mean by < 0.5 cm), so the values are one good point, not sharp estimates; no held-out seed was used.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.ndimage import convolve1d, correlate1d
from scipy.sparse import coo_matrix, csc_matrix
from scipy.sparse.csgraph import dijkstra

from ..decoders.decodes import Decodes
from ..recording.maze import Maze

#: Smallest diffusion s.d. of a step, in cells: a fractional move then shifts the mass's mean by its length.
MIN_SD_CELLS = 0.6
#: The grid's motion kernel is cut at this many s.d. beyond its shift (its tail mass there is below 1e-5).
TRUNCATE_SD = 4.5
#: Largest grid the grid HMM accepts (cells): a wider decode extent is an error, not an out-of-memory.
MAX_GRID_CELLS = 250_000


@dataclass(frozen=True)
class HmmConfig:
    """Parameters of both HMMs (see the module doc). Units: m, s, m/s, 1/s; weights are fractions of 1.

    cell_m: grid cell side / spacing of the skeleton states (2.5 cm).
    margin_m: grid HMM only: the grid covers the decodes' bounding box plus this on every side (m).
    reach_m: skeleton HMM only: a step moves at most this far along the track (m).
    decode_sd_m: s.d. per axis of a decoded position in the normal regime (m; that of a decode of the reference
        s.d. of `Decodes.relative_sd` when the decodes carry s.d. and use_sd is on).
    use_sd: scale decode_sd_m per step and axis by the decodes' predicted s.d. when they carry one (relative to
        their median over the decodes so far for the forward filter, over the whole stream for the smoother).
    floor_weight: weight of the flat density in the normal regime's decode likelihood.
    motion_sd_mps, speed_sd_frac: diffusion of a step, dt * sqrt(motion_sd_mps^2 + (speed_sd_frac * speed)^2)
        (m/s; fraction of the decoded speed).
    jump_rate_hz, jump_duration_s: entry rate (1/s) and mean length (s) of the jumped regime.
    jump_spread_m: skeleton HMM only: width of the band around the track a jumped decode spreads over (m).
    restart_prob: probability per step that the position is redrawn uniformly over the states: a numerical
        floor, far below the mass diffusion itself carries across the maze, that keeps every message positive
        (so the forward and backward messages always overlap; without it they can underflow to disjoint
        supports). Larger values let a run of consistent jumped decodes relocalise the HMM: on the tuning
        seeds' whole sessions 1e-60, 1e-30 and 1e-12 cost the grid HMM 1.5, 5.5 and 8 cm.
    memory_mb, checkpoint_steps: the forward messages are all kept for the backward pass when they fit in
        memory_mb (MiB), else one every checkpoint_steps steps, and those in between recomputed.
    """

    cell_m: float = 0.025
    margin_m: float = 0.15
    reach_m: float = 0.35
    decode_sd_m: float = 0.2
    floor_weight: float = 0.005
    motion_sd_mps: float = 0.02
    speed_sd_frac: float = 0.1
    jump_rate_hz: float = 0.01
    jump_duration_s: float = 2.0
    jump_spread_m: float = 0.3
    restart_prob: float = 1e-100
    memory_mb: float = 256.0
    checkpoint_steps: int = 128
    use_sd: bool = True

    def __post_init__(self) -> None:
        for name in ("cell_m", "reach_m", "decode_sd_m", "jump_duration_s", "jump_spread_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"HmmConfig.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("margin_m", "motion_sd_mps", "speed_sd_frac", "jump_rate_hz", "memory_mb"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"HmmConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0 <= self.restart_prob < 1:
            raise ValueError(f"HmmConfig.restart_prob must be in [0, 1), got {self.restart_prob!r}")
        if not 0 <= self.floor_weight < 1:
            raise ValueError(f"HmmConfig.floor_weight must be in [0, 1), got {self.floor_weight!r}")
        if self.checkpoint_steps < 1:
            raise ValueError(f"HmmConfig.checkpoint_steps must be >= 1, got {self.checkpoint_steps!r}")

    @classmethod
    def skeleton(cls, **changes) -> "HmmConfig":
        """The skeleton HMM's defaults (SKELETON_DEFAULTS over the grid HMM's, the class defaults), then changes."""
        return cls(**{**SKELETON_DEFAULTS, **changes})


#: Where the skeleton HMM's defaults differ from the grid HMM's (HmmConfig's own), chosen the same way.
SKELETON_DEFAULTS: dict[str, float] = {"floor_weight": 0.02, "motion_sd_mps": 0.1, "speed_sd_frac": 0.8, "jump_duration_s": 14.0}


@dataclass
class HmmResult:
    """offline_xy, causal_xy (N, 2) m: posterior means given every decode / the decodes up to each step;
    jump_probability, causal_jump_probability (N,): the same posteriors' probability of the jumped regime."""

    offline_xy: np.ndarray
    causal_xy: np.ndarray
    jump_probability: np.ndarray
    causal_jump_probability: np.ndarray


@dataclass
class _Model:
    """One state space of S positions (shape `shape`): predict(a, i) applies the position transition into step
    i to a (2, *shape) (both regimes), adjoint(b, i) its transpose; likelihood(i) (*shape) is the normal
    regime's decode density at step i (1/m^2); mean_xy(p) the mean position (2,) m of p (*shape)."""

    predict: Callable[[np.ndarray, int], np.ndarray]
    adjoint: Callable[[np.ndarray, int], np.ndarray]
    likelihood: Callable[[int], np.ndarray]
    mean_xy: Callable[[np.ndarray], np.ndarray]
    shape: tuple[int, ...]


def motion(decodes: Decodes, cfg: HmmConfig) -> tuple[np.ndarray, np.ndarray]:
    """Decoded move u (N, 2) m into each step (u[0] = 0) and the diffusion s.d. (N,) m of each step."""
    dt = np.diff(decodes.t, prepend=decodes.t[0])
    u = (decodes.speed * dt)[:, None] * np.column_stack([np.cos(decodes.direction), np.sin(decodes.direction)])
    sd = dt * np.hypot(cfg.motion_sd_mps, cfg.speed_sd_frac * decodes.speed)
    return u, np.maximum(sd, MIN_SD_CELLS * cfg.cell_m)


def decode_sds(decodes: Decodes, cfg: HmmConfig, causal: bool = False) -> np.ndarray:
    """(N, 2) s.d. (m) of each step's decoded x and y in the normal regime: decode_sd_m, scaled by
    `Decodes.relative_sd` (its reference from the decodes so far when `causal`) when cfg.use_sd and the decodes
    have s.d."""
    rel = decodes.relative_sd(causal) if cfg.use_sd else None
    return np.full((len(decodes), 2), cfg.decode_sd_m) if rel is None else cfg.decode_sd_m * rel


def weighs_by_sd(decodes: Decodes, cfg: HmmConfig) -> bool:
    """Whether the decode likelihood depends on the decodes' s.d. (and so the filter's on their causal reference)."""
    return cfg.use_sd and decodes.has_sd


def regime_chain(t: np.ndarray, cfg: HmmConfig) -> tuple[np.ndarray, np.ndarray]:
    """Probabilities (N,) of entering and of leaving the jumped regime between step i - 1 and step i."""
    dt = np.diff(t, prepend=t[0])
    return -np.expm1(-cfg.jump_rate_hz * dt), -np.expm1(-dt / cfg.jump_duration_s)


def jumped_share(cfg: HmmConfig) -> float:
    """Stationary probability of the jumped regime, r d / (1 + r d): the prior of step 0."""
    rd = cfg.jump_rate_hz * cfg.jump_duration_s
    return rd / (1 + rd)


def _forward_backward(model: _Model, t: np.ndarray, cfg: HmmConfig, jump_density: float,
                      causal_likelihood: Callable[[int], np.ndarray] | None = None, smooth: bool = True) -> HmmResult:
    """The two-regime forward filter and forward-backward smoother over model's positions (see the module doc).
    causal_likelihood: the filter's own decode density (one whose step i uses decodes 0..i only), run as a forward
    pass of its own; None: the filter is the smoother's forward pass. smooth: False runs the filter alone (the
    offline arrays are then NaN)."""
    n, n_states = len(t), int(np.prod(model.shape))
    p_in, p_out = regime_chain(t, cfg)
    flat, keep = cfg.floor_weight * jump_density, 1 - cfg.floor_weight

    def weigh(a: np.ndarray, i: int, likelihood: Callable[[int], np.ndarray]) -> np.ndarray:
        """a (2, *S) times the likelihoods of decode i in each regime (the normal one's `likelihood`), in place."""
        a[0] *= keep * likelihood(i) + flat
        a[1] *= jump_density
        return a

    def normalised(a: np.ndarray, i: int) -> np.ndarray:
        total = a.sum()
        if not total > 0:
            raise ValueError(f"step {i}: the decode has zero likelihood at every state (set floor_weight > 0 or jump_rate_hz > 0)")
        return np.divide(a, total, out=a)

    def restarted(moved: np.ndarray, a: np.ndarray) -> np.ndarray:
        """(1 - restart) moved + restart * (a's mass per regime spread evenly over the positions), in place in
        moved: the restart's part of the transition applied to a (it is its own transpose)."""
        spread = a.reshape(2, -1).sum(axis=1) * cfg.restart_prob / n_states
        moved *= 1 - cfg.restart_prob
        moved += spread.reshape((2,) + (1,) * (a.ndim - 1))
        return moved

    def forward(a: np.ndarray, i: int, likelihood: Callable[[int], np.ndarray]) -> np.ndarray:
        pred = restarted(model.predict(a, i), a)
        normal = (1 - p_in[i]) * pred[0] + p_out[i] * pred[1]
        pred[1] = p_in[i] * pred[0] + (1 - p_out[i]) * pred[1]
        pred[0] = normal
        return normalised(weigh(pred, i, likelihood), i)

    def backward(b: np.ndarray, i: int) -> np.ndarray:
        """The backward message of step i - 1 from that of step i."""
        g = weigh(b, i, model.likelihood)
        normal = (1 - p_in[i]) * g[0] + p_in[i] * g[1]
        g[1] = p_out[i] * g[0] + (1 - p_out[i]) * g[1]
        g[0] = normal
        back = restarted(model.adjoint(g, i), g)
        return np.divide(back, back.max(), out=back)

    def summary(p: np.ndarray) -> tuple[np.ndarray, float]:
        total = p.sum()
        return model.mean_xy(p.sum(axis=0) / total), float(p[1].sum() / total)

    def first_alpha(likelihood: Callable[[int], np.ndarray]) -> np.ndarray:
        prior = np.full((2,) + model.shape, 1.0 / n_states)
        prior[0] *= 1 - jumped_share(cfg)
        prior[1] *= jumped_share(cfg)
        return normalised(weigh(prior, 0, likelihood), 0)

    causal, offline = np.empty((n, 2)), np.full((n, 2), np.nan)
    causal_jump, offline_jump = np.empty(n), np.full(n, np.nan)
    if causal_likelihood is not None or not smooth:
        likelihood = model.likelihood if causal_likelihood is None else causal_likelihood
        alpha = first_alpha(likelihood)
        for i in range(n):
            if i:
                alpha = forward(alpha, i, likelihood)
            causal[i], causal_jump[i] = summary(alpha)
        if not smooth:
            return HmmResult(offline, causal, offline_jump, causal_jump)
    alpha = first_alpha(model.likelihood)
    k = 1 if n * alpha.nbytes <= cfg.memory_mb * 2**20 else cfg.checkpoint_steps
    kept = {}
    for i in range(n):
        if i:
            alpha = forward(alpha, i, model.likelihood)
        if i % k == 0:
            kept[i] = alpha
        if causal_likelihood is None:
            causal[i], causal_jump[i] = summary(alpha)
    beta = np.ones((2,) + model.shape)
    for start in range(((n - 1) // k) * k, -1, -k):
        block = [kept.pop(start)]
        for i in range(start + 1, min(start + k, n)):
            block.append(forward(block[-1], i, model.likelihood))
        for i in range(min(start + k, n) - 1, start - 1, -1):
            if i < n - 1:
                beta = backward(beta, i + 1)
            offline[i], offline_jump[i] = summary(block.pop() * beta)
    return HmmResult(offline, causal, offline_jump, causal_jump)


def _check(decodes: Decodes) -> None:
    if len(decodes) < 2:
        raise ValueError("the HMM baselines need at least two decodes")


def grid_axes(bounds: tuple[float, float, float, float], cfg: HmmConfig) -> tuple[np.ndarray, np.ndarray]:
    """Cell centres (m) along x (W,) and y (H,) of a grid covering bounds (xmin, ymin, xmax, ymax) m plus
    cfg.margin_m on every side, centred on the bounds."""
    xmin, ymin, xmax, ymax = bounds
    axes = []
    for lo, hi in ((xmin, xmax), (ymin, ymax)):
        count = int(np.ceil((hi - lo + 2 * cfg.margin_m) / cfg.cell_m - 1e-9)) + 1
        axes.append((lo + hi) / 2 + (np.arange(count) - (count - 1) / 2) * cfg.cell_m)
    if len(axes[0]) * len(axes[1]) > MAX_GRID_CELLS:
        raise ValueError(f"the grid HMM's grid over {xmax - xmin:.2f} m x {ymax - ymin:.2f} m at {cfg.cell_m} m cells has "
                         f"{len(axes[0]) * len(axes[1])} cells (more than {MAX_GRID_CELLS}): decodes far outside the maze?")
    return axes[0], axes[1]


class AxisMove:
    """The grid's transition along one axis of K cells for one step: a Gaussian of the move (dest - source) cells
    with mean shift and s.d. sd (cells), over the lags -L..L, L = ceil(|shift| + TRUNCATE_SD * sd) (at most
    K - 1); each source's mass that would leave the grid is renormalised onto it, so every source keeps mass 1.
    Applied as a 1-D convolution (scipy.ndimage, no BLAS threads) along `axis` of a (..., H, W) array."""

    def __init__(self, cells: int, shift: float, sd: float, axis: int):
        reach = int(min(cells - 1, np.ceil(abs(shift) + TRUNCATE_SD * sd)))
        self.weights = np.exp(-0.5 * ((np.arange(-reach, reach + 1) - shift) / sd) ** 2)
        # source j reaches dest 0..K-1: lags -j..K-1-j (weights index lag + reach); summed directly, as a
        # difference of cumulative sums would cancel to 0 for a source whose kernel lies almost all off the grid
        j = np.arange(cells)[:, None]
        index = np.arange(2 * reach + 1)[None, :]
        on_grid = (index >= reach - j) & (index < reach + cells - j)
        # a source whose whole kernel underflows off the grid (> 38 s.d. out) loses its mass instead of dividing by 0
        self.mass = np.maximum(on_grid @ self.weights, np.finfo(np.float64).tiny)
        self.axis = axis

    def _shape(self, ndim: int) -> tuple[int, ...]:
        shape = [1] * ndim
        shape[self.axis] = -1
        return tuple(shape)

    def apply(self, a: np.ndarray) -> np.ndarray:
        """out[dest] = sum over sources of kernel(dest - source) * a[source] / mass[source] along the axis."""
        scaled = a / self.mass.reshape(self._shape(a.ndim))
        return convolve1d(scaled, self.weights, axis=self.axis, mode="constant", cval=0.0)

    def adjoint(self, b: np.ndarray) -> np.ndarray:
        """The transpose of `apply`: out[source] = sum over dests of kernel(dest - source) * b[dest] / mass[source]."""
        back = correlate1d(b, self.weights, axis=self.axis, mode="constant", cval=0.0)
        return np.divide(back, self.mass.reshape(self._shape(b.ndim)), out=back)


def grid_hmm(decodes: Decodes, cfg: HmmConfig = HmmConfig(),
             bounds: tuple[float, float, float, float] | None = None) -> HmmResult:
    """The grid HMM (see the module doc) of a decode stream over bounds (xmin, ymin, xmax, ymax) m plus
    cfg.margin_m (default: the decodes' own extent, so it uses nothing but the decodes; that extent is the one
    thing the causal filter takes from later decodes: pass the arena's bounds for a strictly causal run).
    Arrays have N rows."""
    _check(decodes)
    if bounds is None:
        bounds = (float(decodes.x.min()), float(decodes.y.min()), float(decodes.x.max()), float(decodes.y.max()))
    xs, ys = grid_axes(bounds, cfg)
    u, sd = (m / cfg.cell_m for m in motion(decodes, cfg))
    kernels: dict[int, tuple[AxisMove, AxisMove]] = {}

    def moves(i: int) -> tuple[AxisMove, AxisMove]:
        """(along y, along x) of step i; the last one is kept (the backward pass asks twice)."""
        if i not in kernels:
            kernels.clear()
            kernels[i] = AxisMove(len(ys), u[i, 1], sd[i], axis=-2), AxisMove(len(xs), u[i, 0], sd[i], axis=-1)
        return kernels[i]

    def predict(a: np.ndarray, i: int) -> np.ndarray:
        along_y, along_x = moves(i)
        return along_x.apply(along_y.apply(a))

    def adjoint(b: np.ndarray, i: int) -> np.ndarray:
        along_y, along_x = moves(i)
        return along_y.adjoint(along_x.adjoint(b))

    def likelihood_of(decode_sd: np.ndarray) -> Callable[[int], np.ndarray]:
        def likelihood(i: int) -> np.ndarray:
            sx, sy = decode_sd[i]
            gx = np.exp(-0.5 * ((xs - decodes.x[i]) / sx) ** 2)
            gy = np.exp(-0.5 * ((ys - decodes.y[i]) / sy) ** 2)
            return np.outer(gy, gx) / (2 * np.pi * sx * sy)
        return likelihood

    def mean_xy(p: np.ndarray) -> np.ndarray:
        return np.array([p.sum(axis=0) @ xs, p.sum(axis=1) @ ys])

    area = len(xs) * len(ys) * cfg.cell_m**2
    model = _Model(predict, adjoint, likelihood_of(decode_sds(decodes, cfg)), mean_xy, (len(ys), len(xs)))
    causal = likelihood_of(decode_sds(decodes, cfg, causal=True)) if weighs_by_sd(decodes, cfg) else None
    return _forward_backward(model, decodes.t, cfg, 1.0 / area, causal)


@dataclass(frozen=True)
class TrackStates:
    """The skeleton HMM's states: xy (S, 2) m, edge (S,) and offset (S,) m along it; the pairs (P,) of states
    source -> target at most reach_m apart along the track (each state with itself included), sorted by source
    then target, and their distance along the track (P,) m."""

    xy: np.ndarray
    edge: np.ndarray
    offset: np.ndarray
    source: np.ndarray
    target: np.ndarray
    along: np.ndarray


def track_states(maze: Maze, cell_m: float, reach_m: float) -> TrackStates:
    """States every about cell_m along each edge (equal pieces, centred in them, so none sits on a node) and
    the distances along the track (shortest path through the graph's nodes) between states at most reach_m
    apart."""
    edges, offsets = [], []
    for e, length in enumerate(maze.edge_lengths):
        count = max(int(np.ceil(length / cell_m - 1e-9)), 1)
        edges.append(np.full(count, e))
        offsets.append((np.arange(count) + 0.5) * length / count)
    edge, offset = np.concatenate(edges), np.concatenate(offsets)
    n_nodes, n_states = len(maze.nodes), len(edge)
    ids = n_nodes + np.arange(n_states)
    first = np.r_[True, edge[1:] != edge[:-1]]
    last = np.r_[edge[1:] != edge[:-1], True]
    spacing = maze.edge_lengths[edge] / np.bincount(edge)[edge]
    inner = ~last
    src = np.concatenate([maze.edges[edge[first], 0], ids[inner], ids[last]])
    dst = np.concatenate([ids[first], ids[inner] + 1, maze.edges[edge[last], 1]])
    length = np.concatenate([spacing[first] / 2, spacing[inner], spacing[last] / 2])
    graph = coo_matrix((length, (src, dst)), shape=(n_nodes + n_states,) * 2).tocsr()
    dist = dijkstra(graph, directed=False, indices=ids, limit=reach_m + 1e-9)[:, n_nodes:]
    source, target = np.nonzero(np.isfinite(dist))  # row-major: sorted by source, then target
    return TrackStates(maze.point_at(edge, offset), edge, offset, source, target, dist[source, target])


def skeleton_hmm(decodes: Decodes, maze: Maze, cfg: HmmConfig = HmmConfig(), smooth: bool = True) -> HmmResult:
    """The skeleton HMM (map matching; see the module doc) of a decode stream on `maze`. Arrays have N rows;
    a posterior mean may lie between arms where the posterior is split between them. smooth: False runs the
    forward filter alone (offline_xy and jump_probability NaN)."""
    _check(decodes)
    states = track_states(maze, cfg.cell_m, cfg.reach_m)
    n_states = len(states.xy)
    u, sd = motion(decodes, cfg)
    source, target = states.source, states.target
    disp = states.xy[target] - states.xy[source]
    half_sq = 0.5 * np.sum(disp * disp, axis=1)
    starts = np.searchsorted(source, np.arange(n_states))
    indptr = np.r_[starts, len(source)]
    kernels: dict[int, csc_matrix] = {}

    def transition(i: int):
        if i not in kernels:
            # log of exp(-|d - u|^2 / (2 sd^2)) up to a term constant per source (|u|^2)
            a = (disp @ u[i] - half_sq) / sd[i] ** 2
            w = np.exp(a - np.maximum.reduceat(a, starts)[source])
            w /= np.add.reduceat(w, starts)[source]
            kernels.clear()
            kernels[i] = csc_matrix((w, target, indptr), shape=(n_states, n_states))  # [target, source]
        return kernels[i]

    def predict(a: np.ndarray, i: int) -> np.ndarray:
        return (transition(i) @ a.T).T

    def adjoint(b: np.ndarray, i: int) -> np.ndarray:
        return (transition(i).T @ b.T).T

    def likelihood_of(decode_sd: np.ndarray) -> Callable[[int], np.ndarray]:
        def likelihood(i: int) -> np.ndarray:
            sx, sy = decode_sd[i]
            z2 = ((states.xy[:, 0] - decodes.x[i]) / sx) ** 2 + ((states.xy[:, 1] - decodes.y[i]) / sy) ** 2
            return np.exp(-0.5 * z2) / (2 * np.pi * sx * sy)
        return likelihood

    model = _Model(predict, adjoint, likelihood_of(decode_sds(decodes, cfg)), lambda p: p @ states.xy, (n_states,))
    causal = likelihood_of(decode_sds(decodes, cfg, causal=True)) if weighs_by_sd(decodes, cfg) else None
    return _forward_backward(model, decodes.t, cfg, 1.0 / (maze.length * cfg.jump_spread_m), causal, smooth)
