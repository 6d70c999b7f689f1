"""Perturbations of a decode stream, for stress-testing the SLAM back end.

Each function takes a `Decodes` and a NumPy Generator and returns a new `Decodes`; references (ref_*) are
never touched, so metrics still compare against the truth. `perturb` applies a `Perturbation` in a fixed order.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np
from scipy.ndimage import gaussian_filter1d

from .decodes import Decodes
from .maze import Maze


@dataclass(frozen=True)
class Perturbation:
    """What to do to a decode stream (all zero = unchanged).

    pos_noise_m: s.d. of white Gaussian noise per position coordinate (m).
    outlier_frac: fraction of steps decoded at a uniformly random point of the skeleton.
    bias_m: amplitude (s.d., m) of a slow position bias per axis (smoothed random walk).
    bias_timescale_s: smoothing time constant of that bias (s).
    alias_radius_m: steps truly within this distance of place A are decoded at place B (0 = off). A and B
        are the two skeleton nodes furthest apart in x at the same y (by default the two top corners).
    speed_gain: multiplicative speed error (0.1 = decoded 10 % too fast).
    speed_noise_mps: s.d. of white noise on speed (m/s), clipped at 0.
    direction_noise_rad: s.d. of wrapped Gaussian noise on direction (rad).
    drop_frac: fraction of steps removed (the SLAM sees longer gaps).
    """

    pos_noise_m: float = 0.0
    outlier_frac: float = 0.0
    bias_m: float = 0.0
    bias_timescale_s: float = 30.0
    alias_radius_m: float = 0.0
    speed_gain: float = 0.0
    speed_noise_mps: float = 0.0
    direction_noise_rad: float = 0.0
    drop_frac: float = 0.0

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not np.isfinite(value) or value < 0 and name != "speed_gain":
                raise ValueError(f"Perturbation.{name} must be a finite number >= 0, got {value}")
        for name in ("outlier_frac", "drop_frac"):
            if getattr(self, name) >= 1:
                raise ValueError(f"Perturbation.{name} must be < 1")
        if self.speed_gain <= -1:
            raise ValueError("Perturbation.speed_gain must be > -1")


def _with(d: Decodes, **changes) -> Decodes:
    return replace(d, **changes)


def position_noise(d: Decodes, sigma_m: float, rng: np.random.Generator) -> Decodes:
    return _with(d, x=d.x + rng.normal(0, sigma_m, len(d)), y=d.y + rng.normal(0, sigma_m, len(d)))


def random_skeleton_points(maze: Maze, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 2) points uniform along the skeleton's length."""
    edge = rng.choice(len(maze.edges), size=n, p=maze.edge_lengths / maze.length)
    return maze.point_at(edge, rng.uniform(0, 1, n) * maze.edge_lengths[edge])


def outliers(d: Decodes, frac: float, maze: Maze, rng: np.random.Generator) -> tuple[Decodes, np.ndarray]:
    """Replace exactly round(frac * N) positions by random skeleton points; also returns the (N,) mask."""
    n = int(round(frac * len(d)))
    mask = np.zeros(len(d), dtype=bool)
    mask[rng.choice(len(d), size=n, replace=False)] = True
    pts = random_skeleton_points(maze, n, rng)
    x, y = d.x.copy(), d.y.copy()
    x[mask], y[mask] = pts[:, 0], pts[:, 1]
    return _with(d, x=x, y=y), mask


def slow_bias(d: Decodes, amplitude_m: float, timescale_s: float, rng: np.random.Generator) -> Decodes:
    """Add a smooth bias per axis with s.d. amplitude_m varying over about timescale_s."""
    dt = float(np.median(np.diff(d.t))) if len(d) > 1 else 1.0
    sigma = max(timescale_s / dt, 1.0)
    out = {}
    for axis in ("x", "y"):
        walk = gaussian_filter1d(rng.normal(0, 1, len(d)), sigma, mode="reflect")
        walk = walk / (walk.std() or 1.0) * amplitude_m
        out[axis] = getattr(d, axis) + walk
    return _with(d, **out)


def alias_places(maze: Maze) -> tuple[np.ndarray, np.ndarray]:
    """Two distinct places to confuse, (A, B) with A left of B: the pair of nodes at equal y furthest apart in x
    (the two top corners on the default maze); without such a pair, node 0 and the node furthest from it."""
    order = np.argsort(-maze.nodes[:, 1], kind="stable")  # ties go to the highest row of nodes
    best, pair = -1.0, (0, 1)
    for k, i in enumerate(order):
        for j in order[k + 1 :]:
            if abs(maze.nodes[i, 1] - maze.nodes[j, 1]) < 1e-9:
                gap = abs(maze.nodes[i, 0] - maze.nodes[j, 0])
                if gap > best:
                    best, pair = gap, (int(i), int(j))
    if best < 0:
        pair = (0, int(np.argmax(np.linalg.norm(maze.nodes - maze.nodes[0], axis=1))))
    a, b = sorted(pair, key=lambda k: maze.nodes[k, 0])
    return maze.nodes[a], maze.nodes[b]


def aliasing(d: Decodes, radius_m: float, maze: Maze) -> tuple[Decodes, np.ndarray]:
    """Steps whose true position is within radius_m of place A are decoded as the same offset around place B."""
    if not d.has_reference:
        raise ValueError("aliasing needs the reference positions (ref_x, ref_y)")
    a, b = alias_places(maze)
    ref = np.c_[d.ref_x, d.ref_y]
    mask = np.linalg.norm(ref - a, axis=1) <= radius_m
    x, y = d.x.copy(), d.y.copy()
    x[mask] += b[0] - a[0]
    y[mask] += b[1] - a[1]
    return _with(d, x=x, y=y), mask


def speed_error(d: Decodes, gain: float, sigma_mps: float, rng: np.random.Generator) -> Decodes:
    speed = d.speed * (1.0 + gain)
    if sigma_mps > 0:
        speed = speed + rng.normal(0, sigma_mps, len(d))
    return _with(d, speed=np.maximum(speed, 0.0))


def direction_noise(d: Decodes, sigma_rad: float, rng: np.random.Generator) -> Decodes:
    return _with(d, direction=np.mod(d.direction + rng.normal(0, sigma_rad, len(d)), 2 * np.pi))


def drop_steps(d: Decodes, frac: float, rng: np.random.Generator) -> Decodes:
    """Remove exactly round(frac * N) steps, never the first."""
    n = int(round(frac * (len(d) - 1)))
    drop = 1 + rng.choice(len(d) - 1, size=n, replace=False)
    keep = np.ones(len(d), dtype=bool)
    keep[drop] = False
    return Decodes(**{k: (None if v is None else v[keep]) for k, v in d.__dict__.items()})


def perturb(d: Decodes, p: Perturbation, maze: Maze, seed: int) -> Decodes:
    """Apply every non-zero part of `p`: aliasing, bias, noise, outliers, speed, direction, then drops."""
    rng = np.random.default_rng(seed)
    if p.alias_radius_m > 0:
        d, _ = aliasing(d, p.alias_radius_m, maze)
    if p.bias_m > 0:
        d = slow_bias(d, p.bias_m, p.bias_timescale_s, rng)
    if p.pos_noise_m > 0:
        d = position_noise(d, p.pos_noise_m, rng)
    if p.outlier_frac > 0:
        d, _ = outliers(d, p.outlier_frac, maze, rng)
    if p.speed_gain != 0 or p.speed_noise_mps > 0:
        d = speed_error(d, p.speed_gain, p.speed_noise_mps, rng)
    if p.direction_noise_rad > 0:
        d = direction_noise(d, p.direction_noise_rad, rng)
    if p.drop_frac > 0:
        d = drop_steps(d, p.drop_frac, rng)
    return d
