"""The oracle decoder: a session's reference (ground truth) plus chosen noise, as a decode stream.

It stands in for the CNN so that the SLAM back end can be run and stress-tested in seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .decodes import Decodes
from .session import Session


@dataclass(frozen=True)
class OracleConfig:
    """pos_noise_m: s.d. of Gaussian noise on each position coordinate (m); speed_noise_mps: s.d. on speed
    (m/s, result clipped at 0); direction_noise_rad: s.d. of wrapped Gaussian noise on direction (rad);
    step_s: SLAM step (s; 0.032 = one 64-sample window at 2 kHz); seed: noise seed."""

    pos_noise_m: float = 0.03
    speed_noise_mps: float = 0.02
    direction_noise_rad: float = float(np.radians(10.0))
    step_s: float = 0.032
    seed: int = 0

    @classmethod
    def parse(cls, text: str, **overrides) -> "OracleConfig":
        """From 'pos=0.03,speed=0.02,dir=10' (pos in m, speed in m/s, dir in degrees)."""
        keys = {"pos": ("pos_noise_m", 1.0), "speed": ("speed_noise_mps", 1.0), "dir": ("direction_noise_rad", np.pi / 180)}
        values = dict(overrides)
        for part in filter(None, (p.strip() for p in text.split(","))):
            name, _, value = part.partition("=")
            if name not in keys or not value:
                raise ValueError(f"bad oracle noise item '{part}': expected pos=M, speed=M_PER_S, dir=DEGREES")
            field, unit = keys[name]
            try:
                number = float(value)
            except ValueError:
                raise ValueError(f"bad oracle noise value '{value}' for {name}") from None
            if not number >= 0:
                raise ValueError(f"oracle noise {name} must be >= 0, got {number}")
            values[field] = number * unit
        return cls(**values)


def reference_at(session: Session, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """True position (N, 2) m, speed (N,) m/s and direction (N,) rad at times t (s), from Truth/."""
    if not session.has_truth or not all(k in session.truth for k in ("pos", "speed", "direction")):
        raise ValueError("the oracle needs Truth/pos, Truth/speed and Truth/direction (a synthetic session)")
    idx = np.clip(np.round(np.asarray(t) * session.fs).astype(np.int64), 0, session.n_samples - 1)
    truth = session.truth
    # h5py fancy indexing wants sorted unique indices: read the covered span once, then index in memory
    lo, hi = int(idx.min()), int(idx.max()) + 1
    pos = np.asarray(truth["pos"][lo:hi], dtype=np.float64)[idx - lo]
    speed = np.asarray(truth["speed"][lo:hi], dtype=np.float64)[idx - lo]
    direction = np.asarray(truth["direction"][lo:hi], dtype=np.float64)[idx - lo]
    return pos, speed, direction


def oracle_decodes(session: Session, cfg: OracleConfig = OracleConfig(), start_s: float = 0.0, stop_s: float | None = None) -> Decodes:
    """One decode every cfg.step_s over [start_s, stop_s): the reference plus independent Gaussian noise."""
    stop_s = session.duration_s if stop_s is None else min(stop_s, session.duration_s)
    t = np.arange(start_s + cfg.step_s, stop_s + 1e-9, cfg.step_s)
    if len(t) < 2:
        raise ValueError(f"segment {start_s:.2f}-{stop_s:.2f} s holds fewer than two {cfg.step_s} s steps")
    pos, speed, direction = reference_at(session, t)
    rng = np.random.default_rng(cfg.seed)
    noisy_pos = pos + rng.normal(0.0, cfg.pos_noise_m, pos.shape)
    noisy_speed = np.maximum(speed + rng.normal(0.0, cfg.speed_noise_mps, len(t)), 0.0)
    noisy_dir = np.mod(direction + rng.normal(0.0, cfg.direction_noise_rad, len(t)), 2 * np.pi)
    return Decodes(
        t=t, x=noisy_pos[:, 0], y=noisy_pos[:, 1], speed=noisy_speed, direction=noisy_dir,
        ref_x=pos[:, 0], ref_y=pos[:, 1], ref_speed=speed, ref_direction=direction,
    )
