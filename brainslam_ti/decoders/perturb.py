"""Decode error models: every way the project perturbs a decode stream (the oracle decoder, the stress bench).

A `Perturbation` is one error model; `perturb` applies it to a stream (the oracle's clean reference stream, or
real decodes) and returns a new `Decodes`. References (ref_*) are never touched, so metrics still compare
against the truth. Named models are in NOISE_MODELS ("none", "white", "cnn-like"); `parse_noise` reads the one
syntax the CLI and the stress grid share, MODEL[:KEY=VALUE,...] (keys: NOISE_KEYS; SI units except the keys
named there as degrees). `error_statistics` measures a stream's errors against its reference and
`fit_cnn_like` fits the cnn-like model to them (tools/fit_error_model.py prints the comparison).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Callable, Sequence

import numpy as np
from scipy.ndimage import gaussian_filter1d

from ..geometry import angle_error, phase_angle
from .decodes import Decodes
from ..recording.maze import Maze

#: The CNN's decode step (s): the default mindmap features' hop of 250 samples at 2 kHz. Its window is
#: 64 such frames, 8 s.
CNN_STEP_S = 0.125
#: A reference direction that turns by more than this (rad) between t - turn_window_s and t + turn_window_s
#: marks step t as near a turn.
TURN_ANGLE_RAD = math.radians(45.0)


@dataclass(frozen=True)
class Perturbation:
    """One decode error model (all zero = the stream unchanged). Units: m, s, m/s, rad, 1/s; fractions of 1.

    Position
      pos_noise_m: s.d. per axis of the position error (m), a stationary AR(1) (Ornstein-Uhlenbeck) process.
      pos_tau_s: its time constant (s): the error's autocorrelation at lag pos_tau_s is exp(-1); 0 = white.
      pos_jitter_s: s.d. (s) of a timing error: the decode is off along the direction of travel by the speed
        times an AR(1) time error of this s.d. (time constant pos_tau_s), so a running rat's decodes are
        ahead of or behind it and a resting rat's are not.
      place_bias_m: s.d. per axis of a place-dependent bias (m): a smooth random field over the floor, a
        function of where the decode would be, fixed by the seed (`bias_field`).
      place_scale_m: that field's correlation length (m): correlation exp(-d^2 / (2 place_scale_m^2)) at d.
      jump_rate_hz: rate (1/s of ordinary decoding) at which a stretch of decodes lands on another place of
        the skeleton (aliasing to another arm).
      jump_duration_s: mean length (s) of such a stretch (geometric in steps); the expected fraction of steps in
        stretches is r d / (1 + r d) (`jump_fraction`).
      jump_min_m: a stretch lands at a skeleton point at least this far (m) from where it starts.
      bias_m, bias_timescale_s: s.d. (m) per axis of a slow bias in time (a smoothed random walk) and its
        smoothing time constant (s).
      alias_radius_m: steps truly within this distance (m) of place A are decoded at place B (0 = off); A and
        B are the two skeleton nodes at equal y furthest apart in x (`alias_places`).
      outlier_frac: fraction of steps decoded at a uniformly random point of the skeleton.
    Speed
      speed_gain: multiplicative speed error (0.1 = decoded 10 % too fast).
      speed_noise_mps, speed_tau_s: s.d. (m/s) and time constant (s, 0 = white) of an AR(1) speed error;
        the decoded speed is clipped at 0.
      speed_knee_mps: below this speed (m/s) the speed error's s.d. shrinks in proportion to the speed, so a
        resting rat's speed is decoded nearly right (0 = the same s.d. at every speed).
    Direction
      direction_noise_rad, direction_tau_s: s.d. (rad) and time constant (s, 0 = white) of a wrapped AR(1)
        direction error.
      turn_noise_rad: s.d. (rad) of an extra error, added in quadrature, on steps near a turn (`near_turn`).
      turn_window_s: half-width (s) of the window in which a turn of the reference direction counts.
    Steps
      drop_frac: fraction of steps removed (the SLAM sees longer gaps).
    """

    pos_noise_m: float = 0.0
    pos_tau_s: float = 0.0
    pos_jitter_s: float = 0.0
    place_bias_m: float = 0.0
    place_scale_m: float = 0.35
    jump_rate_hz: float = 0.0
    jump_duration_s: float = 1.0
    jump_min_m: float = 0.5
    bias_m: float = 0.0
    bias_timescale_s: float = 30.0
    alias_radius_m: float = 0.0
    outlier_frac: float = 0.0
    speed_gain: float = 0.0
    speed_noise_mps: float = 0.0
    speed_tau_s: float = 0.0
    speed_knee_mps: float = 0.0
    direction_noise_rad: float = 0.0
    direction_tau_s: float = 0.0
    turn_noise_rad: float = 0.0
    turn_window_s: float = 0.5
    drop_frac: float = 0.0

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not np.isfinite(value) or value < 0 and name != "speed_gain":
                raise ValueError(f"Perturbation.{name} must be a finite number >= 0, got {value}")
            object.__setattr__(self, name, float(value))
        for name in ("outlier_frac", "drop_frac"):
            if getattr(self, name) >= 1:
                raise ValueError(f"Perturbation.{name} must be < 1")
        for name in ("place_scale_m", "jump_duration_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"Perturbation.{name} must be > 0")
        if self.speed_gain <= -1:
            raise ValueError("Perturbation.speed_gain must be > -1")

    @property
    def jump_fraction(self) -> float:
        """Expected fraction of steps in jump stretches: r d / (1 + r d)."""
        rd = self.jump_rate_hz * self.jump_duration_s
        return rd / (1.0 + rd)


#: The old oracle's noise: white, 3 cm per axis, 2 cm/s, 10 degrees.
WHITE = Perturbation(pos_noise_m=0.03, speed_noise_mps=0.02, direction_noise_rad=math.radians(10.0))
#: The CNN's errors on a realistic session (the generator calibrated to R042): `fit_cnn_like` on the test-segment
#: decodes of the cpu-preset CNN trained for 16,000 steps on tuning seed 1, a default 25-min session:
#:     python -m synth.generate --out seed1.h5 --seed 1
#:     brainslam-ti train seed1.h5 --out seed1.pt --epochs 32 --quiet
#:     python tools/fit_error_model.py seed1.h5 --model seed1.pt
#: Speed and direction parameters from that fit, position parameters from the previous fit (before the
#: calibration); place_scale_m is assumed (see FitConfig), not fitted. The fit's statistics and why the position
#: parameters were kept: docs/results.md ("Tuning record").
CNN_LIKE = Perturbation(
    pos_noise_m=0.022, pos_tau_s=0.293, pos_jitter_s=0.567, place_bias_m=0.0923, place_scale_m=0.35,
    jump_rate_hz=0.0291, jump_duration_s=7.28, jump_min_m=0.5,
    speed_gain=-0.0977, speed_noise_mps=0.133, speed_tau_s=0.796, speed_knee_mps=0.0486,
    direction_noise_rad=math.radians(40.6), direction_tau_s=0.882, turn_noise_rad=math.radians(65.9), turn_window_s=0.5,
)
#: The same fit on the stationary generator (tuning seed 1 before the non-stationary effects, now `--realism 0`),
#: whose CNN decoded location to 4.6 cm: 2.3 / 5.6 cm per axis at rest / running, an error time of 1.5 s, one
#: 0.6 s excursion > 40 cm in 289 s, directions right to 8 degrees except within 0.5 s of a turn (62 degrees).
#: Kept to reproduce results of that generator.
CNN_LIKE_STATIONARY = Perturbation(
    pos_noise_m=0.0128, pos_tau_s=1.67, pos_jitter_s=0.276, place_bias_m=0.0209, place_scale_m=0.35,
    jump_rate_hz=0.00265, jump_duration_s=0.613, jump_min_m=0.5,
    speed_gain=-0.0322, speed_noise_mps=0.0562, speed_tau_s=0.660, speed_knee_mps=0.0674,
    direction_noise_rad=math.radians(7.90), direction_tau_s=0.289, turn_noise_rad=math.radians(62.7), turn_window_s=0.5,
)
#: Named error models of the CLI and the stress grid.
NOISE_MODELS = {"none": Perturbation(), "white": WHITE, "cnn-like": CNN_LIKE, "cnn-like-stationary": CNN_LIKE_STATIONARY}

_DEG = math.pi / 180.0
#: Keys of the noise syntax: key -> (Perturbation field, factor from the key's unit to SI). dir and turn_dir
#: are in degrees; every other key is in the field's SI unit. The field names themselves are keys too, and
#: so is each *_rad field written *_deg (in degrees).
NOISE_KEYS = {
    "pos": ("pos_noise_m", 1.0), "tau": ("pos_tau_s", 1.0), "jitter": ("pos_jitter_s", 1.0),
    "place_bias": ("place_bias_m", 1.0), "place_scale": ("place_scale_m", 1.0),
    "jump_rate": ("jump_rate_hz", 1.0), "jump_s": ("jump_duration_s", 1.0), "jump_min": ("jump_min_m", 1.0),
    "slow_bias": ("bias_m", 1.0), "slow_bias_s": ("bias_timescale_s", 1.0),
    "alias": ("alias_radius_m", 1.0), "outliers": ("outlier_frac", 1.0),
    "gain": ("speed_gain", 1.0), "speed": ("speed_noise_mps", 1.0), "speed_tau": ("speed_tau_s", 1.0),
    "speed_knee": ("speed_knee_mps", 1.0),
    "dir": ("direction_noise_rad", _DEG), "dir_tau": ("direction_tau_s", 1.0),
    "turn_dir": ("turn_noise_rad", _DEG), "turn_s": ("turn_window_s", 1.0),
    "drop": ("drop_frac", 1.0),
}
FIELDS = tuple(f.name for f in fields(Perturbation))
_KEY_OF = {field: key for key, (field, _) in NOISE_KEYS.items()}


def noise_field(key: str, value: float) -> tuple[str, float]:
    """(Perturbation field, value in SI) of one noise key: a NOISE_KEYS key, a field name, or a *_rad field
    written *_deg (degrees). The one place where degrees become radians."""
    if key in NOISE_KEYS:
        field, factor = NOISE_KEYS[key]
        return field, value * factor
    if key in FIELDS:
        return key, value
    if key.endswith("_deg") and key[: -len("_deg")] + "_rad" in FIELDS:
        return key[: -len("_deg")] + "_rad", value * _DEG
    raise ValueError(f"unknown noise key '{key}' (known: {', '.join(NOISE_KEYS)}, or a Perturbation field)")


def parse_noise(text: str) -> Perturbation:
    """An error model from 'MODEL[:KEY=VALUE,...]' or 'KEY=VALUE,...' (on top of 'none'), e.g. 'cnn-like',
    'cnn-like:tau=8', 'white:pos=0.03,speed=0.02,dir=10'. Keys: NOISE_KEYS (dir, turn_dir in degrees)."""
    text = text.strip()
    name, sep, items = text.partition(":")
    if not sep and "=" in name:
        name, items = "none", name
    name = name.strip() or "none"
    if name not in NOISE_MODELS:
        raise ValueError(f"unknown noise model '{name}' (known: {', '.join(NOISE_MODELS)}); syntax MODEL[:KEY=VALUE,...]")
    values = {}
    for part in filter(None, (p.strip() for p in items.split(","))):
        key, eq, value = (s.strip() for s in part.partition("="))
        if not eq or not value:
            raise ValueError(f"bad noise item '{part}': expected KEY=VALUE, e.g. pos=0.03 (m), dir=10 (degrees)")
        try:
            number = float(value)
        except ValueError:
            raise ValueError(f"bad noise value '{value}' for {key}: not a number") from None
        field, si = noise_field(key, number)
        values[field] = si
    try:
        return replace(NOISE_MODELS[name], **values)
    except ValueError as exc:
        raise ValueError(f"bad noise '{text}': {exc}") from None


def format_noise(p: Perturbation, digits: int | None = None) -> str:
    """The shortest 'MODEL[:KEY=VALUE,...]' that `parse_noise` reads back as p (keys of NOISE_KEYS); with
    `digits`, values are rounded to that many significant digits (for reading, not for reading back)."""
    best = None
    for name, model in NOISE_MODELS.items():
        items = []
        for field in FIELDS:
            value = getattr(p, field)
            if value != getattr(model, field):
                key = _KEY_OF[field]
                value /= NOISE_KEYS[key][1]
                items.append(f"{key}={value!r}" if digits is None else f"{key}={value:.{digits}g}")
        text = name + (":" + ",".join(items) if items else "")
        if best is None or len(items) < best[0]:
            best = (len(items), text)
    return best[1]


# ---- the parts ---------------------------------------------------------------------------------------
def _with(d: Decodes, **changes) -> Decodes:
    return replace(d, **changes)


def ar1(t: np.ndarray, sd: float, tau_s: float, rng: np.random.Generator, width: int = 1) -> np.ndarray:
    """(N, width) stationary AR(1) at times t (s): s.d. sd, autocorrelation exp(-lag / tau_s) (tau_s 0: white).
    Exact for any spacing of t (an Ornstein-Uhlenbeck process sampled at t)."""
    z = rng.normal(0.0, 1.0, (len(t), width))
    if tau_s <= 0 or len(t) < 2:
        return sd * z
    rho = np.exp(-np.diff(t) / tau_s)
    gain = np.sqrt(1.0 - rho**2)
    out = np.empty_like(z)
    out[0] = z[0]
    for k in range(1, len(t)):
        out[k] = rho[k - 1] * out[k - 1] + gain[k - 1] * z[k]
    return sd * out


def bias_field(sd_m: float, scale_m: float, rng: np.random.Generator, features: int = 128) -> Callable[[np.ndarray], np.ndarray]:
    """A smooth random field (N, 2) points (m) -> (N, 2) bias (m): per axis a Gaussian process of s.d. sd_m and
    correlation exp(-d^2 / (2 scale_m^2)), drawn as `features` random Fourier features per axis (fixed by rng)."""
    omega = rng.normal(0.0, 1.0 / scale_m, (2, 2 * features))  # (xy, axis-major feature) rad/m
    phase = rng.uniform(0.0, 2 * np.pi, 2 * features)
    amp = sd_m * math.sqrt(2.0 / features)

    def field(xy: np.ndarray) -> np.ndarray:
        waves = np.cos(np.asarray(xy, dtype=np.float64) @ omega + phase)  # (N, 2 * features)
        return amp * waves.reshape(len(waves), 2, features).sum(axis=2)

    return field


def place_bias(d: Decodes, sd_m: float, scale_m: float, rng: np.random.Generator) -> Decodes:
    """Add `bias_field` evaluated at each decoded position."""
    b = bias_field(sd_m, scale_m, rng)(np.c_[d.x, d.y])
    return _with(d, x=d.x + b[:, 0], y=d.y + b[:, 1])


def position_noise(d: Decodes, sd_m: float, jitter_s: float, tau_s: float, rng: np.random.Generator) -> Decodes:
    """Add AR(1) noise (time constant tau_s) of s.d. sd_m to each position axis, and the decoded velocity
    (speed along direction) times an AR(1) time error of s.d. jitter_s."""
    e = ar1(d.t, 1.0, tau_s, rng, width=3)
    ahead = jitter_s * e[:, 2] * d.speed
    return _with(d, x=d.x + sd_m * e[:, 0] + ahead * np.cos(d.direction), y=d.y + sd_m * e[:, 1] + ahead * np.sin(d.direction))


def random_skeleton_points(maze: Maze, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 2) points uniform along the skeleton's length."""
    edge = rng.choice(len(maze.edges), size=n, p=maze.edge_lengths / maze.length)
    return maze.point_at(edge, rng.uniform(0, 1, n) * maze.edge_lengths[edge])


def jump_mask(t: np.ndarray, rate_hz: float, duration_s: float, rng: np.random.Generator) -> np.ndarray:
    """(N,) bool: a two-state Markov chain at times t (s) that enters a stretch with probability rate_hz * dt
    per step of dt (s) and leaves it with probability dt / duration_s (at most 1), so stretches last
    duration_s on average and take a fraction r d / (1 + r d) of the steps; it starts in that distribution."""
    dt = np.diff(t, prepend=t[0] - (t[1] - t[0] if len(t) > 1 else 1.0))
    p_start, p_end = np.minimum(rate_hz * dt, 1.0), np.minimum(dt / duration_s, 1.0)
    u = rng.uniform(0.0, 1.0, len(t))
    mask = np.zeros(len(t), dtype=bool)
    inside = u[0] < rate_hz * duration_s / (1 + rate_hz * duration_s)
    for k in range(len(t)):
        if k:
            inside = u[k] >= p_end[k] if inside else u[k] < p_start[k]
        mask[k] = inside
    return mask


def jumps(d: Decodes, rate_hz: float, duration_s: float, min_m: float, maze: Maze,
          rng: np.random.Generator) -> tuple[Decodes, np.ndarray]:
    """Stretches (`jump_mask`) of decodes held at one skeleton point >= min_m from the position where each
    starts; also returns the (N,) mask."""
    mask = jump_mask(d.t, rate_hz, duration_s, rng)
    x, y = d.x.copy(), d.y.copy()
    starts = np.flatnonzero(mask & ~np.r_[False, mask[:-1]])
    ends = np.flatnonzero(mask & ~np.r_[mask[1:], False]) + 1
    for s, e in zip(starts, ends):
        candidates = random_skeleton_points(maze, 64, rng)
        far = np.linalg.norm(candidates - [d.x[s], d.y[s]], axis=1)
        k = int(np.argmax(far >= min_m)) if (far >= min_m).any() else int(np.argmax(far))
        x[s:e], y[s:e] = candidates[k]
    return _with(d, x=x, y=y), mask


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


def speed_error(d: Decodes, gain: float, sd_mps: float, tau_s: float, knee_mps: float, rng: np.random.Generator) -> Decodes:
    """Speed times (1 + gain) plus AR(1) noise (time constant tau_s) of s.d. sd_mps, scaled by speed / knee_mps
    below knee_mps (knee 0: no scaling); clipped at 0."""
    speed = d.speed * (1.0 + gain)
    if sd_mps > 0:
        scale = np.minimum(d.speed / knee_mps, 1.0) if knee_mps > 0 else 1.0
        speed = speed + sd_mps * scale * ar1(d.t, 1.0, tau_s, rng)[:, 0]
    return _with(d, speed=np.maximum(speed, 0.0))


def near_turn(t: np.ndarray, direction: np.ndarray, window_s: float) -> np.ndarray:
    """(N,) bool: the direction (rad) at t + window_s differs from that at t - window_s (nearest steps, clipped
    to the stream) by more than TURN_ANGLE_RAD."""
    after = np.clip(np.searchsorted(t, t + window_s), 0, len(t) - 1)
    before = np.clip(np.searchsorted(t, t - window_s), 0, len(t) - 1)
    return angle_error(direction[after], direction[before]) > TURN_ANGLE_RAD


def direction_error(d: Decodes, sd_rad: float, tau_s: float, turn_sd_rad: float, turn_window_s: float,
                    rng: np.random.Generator) -> Decodes:
    """Add a wrapped AR(1) error (time constant tau_s) of s.d. sd_rad, sqrt(sd_rad^2 + turn_sd_rad^2) near
    turns of the reference direction (the decoded one without a reference)."""
    sd = np.full(len(d), sd_rad)
    if turn_sd_rad > 0:
        ref = d.ref_direction if d.ref_direction is not None else d.direction
        sd[near_turn(d.t, ref, turn_window_s)] = math.hypot(sd_rad, turn_sd_rad)
    return _with(d, direction=np.mod(d.direction + sd * ar1(d.t, 1.0, tau_s, rng)[:, 0], 2 * np.pi))


def drop_steps(d: Decodes, frac: float, rng: np.random.Generator) -> Decodes:
    """Remove exactly round(frac * N) steps, never the first."""
    n = int(round(frac * (len(d) - 1)))
    drop = 1 + rng.choice(len(d) - 1, size=n, replace=False)
    keep = np.ones(len(d), dtype=bool)
    keep[drop] = False
    return Decodes(**{k: (None if v is None else v[keep]) for k, v in d.__dict__.items()})


#: The parts of `perturb`, in the order applied; each draws from its own generator (seed, part index), so a
#: part's randomness (e.g. the place-bias field) does not depend on which other parts are on.
PARTS = ("aliasing", "jumps", "place_bias", "slow_bias", "position", "outliers", "speed", "direction", "drop")


def perturb(d: Decodes, p: Perturbation, maze: Maze | None, seed: int | Sequence[int]) -> Decodes:
    """Apply every non-zero part of `p` in the order of PARTS. maze: needed by aliasing, jumps and outliers."""
    rngs = dict(zip(PARTS, (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(len(PARTS)))))
    if maze is None and (p.alias_radius_m > 0 or p.jump_rate_hz > 0 or p.outlier_frac > 0):
        raise ValueError("aliasing, jumps and outliers need the maze skeleton; this stream has none")
    if p.alias_radius_m > 0:
        d, _ = aliasing(d, p.alias_radius_m, maze)
    if p.jump_rate_hz > 0:
        d, _ = jumps(d, p.jump_rate_hz, p.jump_duration_s, p.jump_min_m, maze, rngs["jumps"])
    if p.place_bias_m > 0:
        d = place_bias(d, p.place_bias_m, p.place_scale_m, rngs["place_bias"])
    if p.bias_m > 0:
        d = slow_bias(d, p.bias_m, p.bias_timescale_s, rngs["slow_bias"])
    if p.pos_noise_m > 0 or p.pos_jitter_s > 0:
        d = position_noise(d, p.pos_noise_m, p.pos_jitter_s, p.pos_tau_s, rngs["position"])
    if p.outlier_frac > 0:
        d, _ = outliers(d, p.outlier_frac, maze, rngs["outliers"])
    if p.speed_gain != 0 or p.speed_noise_mps > 0:
        d = speed_error(d, p.speed_gain, p.speed_noise_mps, p.speed_tau_s, p.speed_knee_mps, rngs["speed"])
    if p.direction_noise_rad > 0 or p.turn_noise_rad > 0:
        d = direction_error(d, p.direction_noise_rad, p.direction_tau_s, p.turn_noise_rad, p.turn_window_s,
                            rngs["direction"])
    if p.drop_frac > 0:
        d = drop_steps(d, p.drop_frac, rngs["drop"])
    return d


# ---- measuring and fitting ---------------------------------------------------------------------------
#: A decode whose position error exceeds this (m) is in the tail (a jump to another place).
TAIL_M = 0.4
#: Tail steps separated by at most this long (s) of smaller errors belong to one tail stretch.
TAIL_GAP_S = 0.25
#: A step whose reference speed is at least this (m/s) is moving (the CNN labels' moving threshold); direction
#: errors are measured on moving steps only: a resting rat has no travel direction, and the SLAM holds its
#: heading then.
MOVING_MPS = 0.05
#: Bin length (m) along the skeleton of the bias map.
BIAS_BIN_M = 0.1
#: A bin enters the bias map when each half of the stream has at least this many non-tail steps in it.
BIAS_BIN_STEPS = 3
#: Longest lag (s) searched for an autocorrelation time.
MAX_LAG_S = 60.0
#: The fit corrects the jump parameters only when the simulations hold at least this many tail stretches
#: (fewer make the correction noise); otherwise they keep their direct estimate.
MIN_TAIL_STRETCHES = 40
#: The statistics of `error_statistics`, with their report units (cm, s, deg, %).
STATISTICS = {
    "pos_sd_rest_m": "position error s.d. per axis, resting, non-tail (cm)",
    "pos_sd_moving_m": "position error s.d. per axis, moving, non-tail (cm)",
    "pos_tau_s": "position error autocorrelation time (s)",
    "bias_var_m2": "bias-map variance (cm^2)",
    "tail_frac": f"tail fraction: position error > {100 * TAIL_M:g} cm (%)",
    "tail_run_s": f"mean tail stretch, gaps <= {TAIL_GAP_S:g} s bridged (s)",
    "speed_gain": "speed gain: mean decoded / mean true - 1 (%)",
    "speed_sd_mps": "speed error s.d. after the gain, moving (cm/s)",
    "speed_rest_sd_mps": "speed error s.d. after the gain, resting (cm/s)",
    "speed_tau_s": "speed error autocorrelation time (s)",
    "dir_sd_rad": "direction error s.d., moving, away from turns (deg)",
    "dir_turn_sd_rad": "direction error s.d., moving, near turns (deg)",
    "dir_tau_s": "direction error autocorrelation time, moving (s)",
}


def _on_grid(t: np.ndarray) -> tuple[np.ndarray, float]:
    """(N,) integer step index of each time on the stream's regular grid, and the grid step (s)."""
    dt = float(np.median(np.diff(t)))
    return np.round((t - t[0]) / dt).astype(np.int64), dt


def correlation_time(t: np.ndarray, values: np.ndarray, valid: np.ndarray) -> float:
    """First lag (s, linearly interpolated) at which the autocorrelation of values (N,) or (N, k) (columns
    pooled, each mean-removed over the valid steps) falls below exp(-1); MAX_LAG_S if it never does, nan for
    values without variance."""
    k, dt = _on_grid(t)
    v = np.asarray(values, dtype=np.float64).reshape(len(t), -1)
    grid = np.full((k[-1] + 1, v.shape[1]), np.nan)
    grid[k[valid]] = v[valid] - v[valid].mean(axis=0)
    ok = np.isfinite(grid)
    g = np.where(ok, grid, 0.0)
    var = (g * g).sum() / ok.sum()
    if not var > 0:
        return float("nan")
    prev = 1.0
    for lag in range(1, min(int(MAX_LAG_S / dt), len(grid) - 1) + 1):
        pairs = (ok[lag:] & ok[:-lag]).sum()
        r = (g[lag:] * g[:-lag]).sum() / pairs / var if pairs else np.nan
        if r < math.exp(-1):
            return float(dt * (lag - 1 + (prev - math.exp(-1)) / (prev - r)))
        prev = r
    return MAX_LAG_S


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x**2))) if len(x) else float("nan")


def _bias_map_variance(d: Decodes, err: np.ndarray, core: np.ndarray, maze: Maze) -> float:
    """Mean over skeleton bins (BIAS_BIN_M, by reference position) and axes of the product of the mean non-tail
    error in the first half of the stream and in the second (nan without a bin seen in both)."""
    k, _ = _on_grid(d.t)
    linear = maze.project(np.c_[d.ref_x, d.ref_y][core]).linear
    flat = 2 * np.floor(linear / BIAS_BIN_M).astype(np.int64) + (k[core] >= k[-1] / 2)
    n_bins = int(flat.max()) // 2 + 1 if len(flat) else 0
    counts = np.bincount(flat, minlength=2 * n_bins).reshape(n_bins, 2)
    both = (counts >= BIAS_BIN_STEPS).all(axis=1)
    if not both.any():
        return float("nan")
    products = []
    for axis in range(2):
        means = np.bincount(flat, weights=err[core, axis], minlength=2 * n_bins).reshape(n_bins, 2)[both] / counts[both]
        products.append(means[:, 0] * means[:, 1])
    return float(np.mean(np.concatenate(products)))


def error_statistics(d: Decodes, maze: Maze, turn_window_s: float = Perturbation.turn_window_s) -> dict[str, float]:
    """The errors of a stream against its reference, as STATISTICS names them (SI units, fractions of 1), and
    tail_stretches (the count behind tail_run_s).

    Steps with every reference finite count. Resting / moving: reference speed below / at least MOVING_MPS.
    Position s.d.: RMS error per axis (about zero, so a mean offset counts) over non-tail steps. Bias-map
    variance: `_bias_map_variance`; time-correlated noise averages out of it, a bias fixed to places does not.
    Speed gain: mean decoded / mean true speed - 1; the speed s.d.s are of decoded - (1 + gain) true speed.
    Near a turn: `near_turn` of the reference direction with turn_window_s.
    """
    if not d.has_reference or d.ref_speed is None or d.ref_direction is None:
        raise ValueError("error statistics need every reference column (ref_x, ref_y, ref_speed, ref_direction)")
    keep = np.isfinite(d.ref_x) & np.isfinite(d.ref_y) & np.isfinite(d.ref_speed) & np.isfinite(d.ref_direction)
    if keep.sum() < 2:
        raise ValueError("error statistics need at least two steps with a finite reference")
    d = Decodes(**{k: (None if v is None else v[keep]) for k, v in d.__dict__.items()})
    _, dt = _on_grid(d.t)
    err = np.c_[d.x - d.ref_x, d.y - d.ref_y]
    tail = np.linalg.norm(err, axis=1) > TAIL_M
    moving = d.ref_speed >= MOVING_MPS
    core = ~tail
    hits = np.flatnonzero(tail)
    breaks = np.flatnonzero(np.diff(d.t[hits]) > TAIL_GAP_S + dt / 2)
    stretches_s = [d.t[b[-1]] - d.t[b[0]] + dt for b in np.split(hits, breaks + 1)] if len(hits) else []
    gain = float(d.speed.mean() / d.ref_speed.mean() - 1.0)
    speed_res = d.speed - (1.0 + gain) * d.ref_speed
    dir_err = phase_angle(d.direction - d.ref_direction)
    turn = near_turn(d.t, d.ref_direction, turn_window_s)
    return {
        "pos_sd_rest_m": _rms(err[core & ~moving]),
        "pos_sd_moving_m": _rms(err[core & moving]),
        "pos_tau_s": correlation_time(d.t, err, core),
        "bias_var_m2": _bias_map_variance(d, err, core, maze),
        "tail_frac": float(tail.mean()),
        "tail_run_s": float(np.mean(stretches_s)) if stretches_s else 0.0,
        "tail_stretches": float(len(stretches_s)),
        "speed_gain": gain,
        "speed_sd_mps": _rms(speed_res[moving] - speed_res[moving].mean()),
        "speed_rest_sd_mps": _rms(speed_res[~moving] - speed_res[~moving].mean()),
        "speed_tau_s": correlation_time(d.t, speed_res, np.ones(len(d), dtype=bool)),
        "dir_sd_rad": _rms(dir_err[moving & ~turn]),
        "dir_turn_sd_rad": _rms(dir_err[moving & turn]),
        "dir_tau_s": correlation_time(d.t, dir_err, moving),
    }


def reference_stream(d: Decodes) -> Decodes:
    """The clean stream of a stream's reference: its steps with every reference finite, decoded as the truth."""
    if not d.has_reference or d.ref_speed is None or d.ref_direction is None:
        raise ValueError("a reference stream needs every reference column (ref_x, ref_y, ref_speed, ref_direction)")
    keep = np.isfinite(d.ref_x) & np.isfinite(d.ref_y) & np.isfinite(d.ref_speed) & np.isfinite(d.ref_direction)
    ref = [v[keep] for v in (d.ref_x, d.ref_y, d.ref_speed, d.ref_direction)]
    return Decodes(d.t[keep], *ref, *(v.copy() for v in ref))


def simulated_statistics(clean: Decodes, p: Perturbation, maze: Maze, seeds: Sequence[int],
                         turn_window_s: float | None = None) -> tuple[dict[str, float], dict[str, float]]:
    """Mean and s.d. over seeds of the `error_statistics` of `perturb(clean, p, maze, seed)`; the mean tail
    stretch pools the stretches of every seed, tail_stretches is their total."""
    window = p.turn_window_s if turn_window_s is None else turn_window_s
    runs = [error_statistics(perturb(clean, p, maze, s), maze, window) for s in seeds]
    mean = {k: float(np.mean([r[k] for r in runs])) for k in runs[0]}
    sd = {k: float(np.std([r[k] for r in runs])) for k in runs[0]}
    total = sum(r["tail_stretches"] for r in runs)
    mean["tail_run_s"] = sum(r["tail_run_s"] * r["tail_stretches"] for r in runs) / total if total else 0.0
    mean["tail_stretches"] = float(total)
    return mean, sd


@dataclass(frozen=True)
class FitConfig:
    """iterations: rounds of simulate-and-correct after the direct estimate; seeds: noise seeds of the
    simulations averaged per round; turn_window_s: half-width of a turn (s); place_scale_m: correlation
    length of the place bias (m), not fitted: a few minutes of decodes visit each place too rarely to fit it
    (on seed 1's CNN decodes the cross-half bias covariance of 10 cm bins fell to 0.8, 0.5 and 0.2 of its
    zero-separation value at 0.3, 0.4 and 0.5 m, about a 0.35 m Gaussian correlation length)."""

    iterations: int = 6
    seeds: tuple[int, ...] = tuple(range(64))
    turn_window_s: float = Perturbation.turn_window_s
    place_scale_m: float = Perturbation.place_scale_m


def _update(p: Perturbation, want: dict, got: dict, moving_v2: float) -> Perturbation:
    """One simulate-and-correct step: each parameter moved so that its statistic would land on `want`.
    Variances add (resting position variance = noise + place bias; moving adds jitter^2 speed^2 / 2 per axis,
    moving_v2 the mean squared moving speed, m^2/s^2), times and rates scale, the gain shifts, and the speed
    knee scales inversely with the resting speed s.d. it sets."""
    def delta(name: str) -> float:
        return want[name] ** 2 - got[name] ** 2

    def add(cur: float, change: float, scale: float = 1.0) -> float:
        return math.sqrt(max(cur**2 + change * scale, 0.0))

    def ratio(cur: float, w: float, g: float) -> float:
        return cur * w / g if g > 0 and w > 0 else cur

    bias = max(want["bias_var_m2"], 0.0) - max(got["bias_var_m2"], 0.0)
    tails = got["tail_stretches"] >= MIN_TAIL_STRETCHES
    return replace(
        p,
        pos_noise_m=add(p.pos_noise_m, delta("pos_sd_rest_m") - bias),
        pos_jitter_s=add(p.pos_jitter_s, delta("pos_sd_moving_m") - delta("pos_sd_rest_m"), 2.0 / moving_v2),
        pos_tau_s=ratio(p.pos_tau_s, want["pos_tau_s"], got["pos_tau_s"]),
        place_bias_m=add(p.place_bias_m, bias),
        jump_rate_hz=ratio(p.jump_rate_hz, want["tail_frac"], got["tail_frac"]) if tails else p.jump_rate_hz,
        jump_duration_s=ratio(p.jump_duration_s, want["tail_run_s"], got["tail_run_s"]) if tails else p.jump_duration_s,
        speed_gain=max(p.speed_gain + want["speed_gain"] - got["speed_gain"], -0.9),
        speed_noise_mps=add(p.speed_noise_mps, delta("speed_sd_mps")),
        speed_knee_mps=ratio(p.speed_knee_mps, got["speed_rest_sd_mps"], want["speed_rest_sd_mps"]),
        speed_tau_s=ratio(p.speed_tau_s, want["speed_tau_s"], got["speed_tau_s"]),
        direction_noise_rad=add(p.direction_noise_rad, delta("dir_sd_rad")),
        direction_tau_s=ratio(p.direction_tau_s, want["dir_tau_s"], got["dir_tau_s"]),
        turn_noise_rad=add(p.turn_noise_rad, delta("dir_turn_sd_rad") - delta("dir_sd_rad")),
    )


def fit_cnn_like(d: Decodes, maze: Maze, cfg: FitConfig = FitConfig()) -> tuple[Perturbation, dict, dict]:
    """Fit the cnn-like model's parameters to a stream's errors against its reference: a direct estimate
    from `error_statistics`, then cfg.iterations rounds that simulate the model on the stream's own reference
    (`reference_stream`) and correct each parameter by its statistic's miss (`_update`). Returns (fitted
    model, measured statistics, statistics of streams simulated from the fit, mean over cfg.seeds)."""
    want = error_statistics(d, maze, cfg.turn_window_s)
    clean = reference_stream(d)
    moving = clean.speed >= MOVING_MPS
    moving_v2 = float(np.mean(clean.speed[moving] ** 2)) if moving.any() else 1.0
    frac, run = want["tail_frac"], max(want["tail_run_s"], 1e-3)
    bias = max(want["bias_var_m2"], 0.0)
    p = Perturbation(
        pos_noise_m=math.sqrt(max(want["pos_sd_rest_m"] ** 2 - bias, 0.0)),
        pos_jitter_s=math.sqrt(max(2 * (want["pos_sd_moving_m"] ** 2 - want["pos_sd_rest_m"] ** 2) / moving_v2, 0.0)),
        pos_tau_s=want["pos_tau_s"],
        place_bias_m=math.sqrt(bias), place_scale_m=cfg.place_scale_m,
        jump_rate_hz=frac / (run * (1.0 - frac)), jump_duration_s=run,
        speed_gain=want["speed_gain"], speed_noise_mps=want["speed_sd_mps"], speed_tau_s=want["speed_tau_s"],
        speed_knee_mps=MOVING_MPS,
        direction_noise_rad=want["dir_sd_rad"], direction_tau_s=want["dir_tau_s"],
        turn_noise_rad=math.sqrt(max(want["dir_turn_sd_rad"] ** 2 - want["dir_sd_rad"] ** 2, 0.0)),
        turn_window_s=cfg.turn_window_s,
    )
    got, _ = simulated_statistics(clean, p, maze, cfg.seeds)
    for _ in range(cfg.iterations):
        p = _update(p, want, got, moving_v2)
        got, _ = simulated_statistics(clean, p, maze, cfg.seeds)
    return p, want, got
