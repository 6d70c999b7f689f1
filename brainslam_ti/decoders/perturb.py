"""Decode error models: every way the project perturbs a decode stream (the oracle decoder, the stress bench).

A `Perturbation` is one error model; `perturb` applies it to a stream (the oracle's clean reference stream, or
real decodes) and returns a new `Decodes`. References (ref_*) are never touched, so metrics still compare
against the truth. Named models are in NOISE_MODELS ("none", "white", "cnn-like"); `parse_noise` reads the one
syntax the CLI and the stress grid share, MODEL[:KEY=VALUE,...] (keys: NOISE_KEYS; SI units except the keys
named there as degrees). Measuring a stream's errors and fitting the cnn-like model to them is
`decoders.error_fit`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Callable, Sequence

import numpy as np
from scipy.ndimage import gaussian_filter1d

from ..geometry import angle_error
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
#: The CNN's errors on a realistic session (the generator calibrated to R042): `error_fit.fit_cnn_like` on the
#: test-segment decodes of the cpu-preset CNN trained for 16,000 steps on tuning seed 1, a default 25-min session:
#:     python -m synth.generate --out seed1.h5 --seed 1
#:     brainslam-ti train seed1.h5 --out seed1.pt --epochs 32 --quiet
#:     python tools/fit_error_model.py seed1.h5 --model seed1.pt
#: Speed and direction parameters from that fit, position parameters from the previous fit (before the
#: calibration); place_scale_m is assumed (see error_fit.FitConfig), not fitted. The fit's statistics and why the position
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
