"""The oracle decoder: a session's reference (ground truth) as a decode stream, plus an error model.

It stands in for the CNN so that the SLAM back end can be run and stress-tested in seconds. `oracle_decodes`
is the clean stream (decodes equal to the truth); `oracle_stream` applies the configured error model
(`perturb.Perturbation`, default the CNN-like one) to it, as `brainslam-ti map --decoder oracle` and
`brainslam-ti stress` both do.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .decodes import Decodes
from .perturb import CNN_LIKE, CNN_STEP_S, Perturbation, perturb
from ..recording.session import Session


@dataclass(frozen=True)
class OracleConfig:
    """noise: the error model applied to the clean stream (default `perturb.CNN_LIKE`); step_s: decode step
    (s; default the CNN's, 0.125); seed: seed of the noise."""

    noise: Perturbation = CNN_LIKE
    step_s: float = CNN_STEP_S
    seed: int = 0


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


def oracle_decodes(session: Session, step_s: float = CNN_STEP_S, start_s: float = 0.0, stop_s: float | None = None) -> Decodes:
    """The clean stream: one decode every step_s (s) over [start_s, stop_s), equal to the truth (and its reference)."""
    stop_s = session.duration_s if stop_s is None else min(stop_s, session.duration_s)
    t = np.arange(start_s + step_s, stop_s + 1e-9, step_s)
    if len(t) < 2:
        raise ValueError(f"segment {start_s:.2f}-{stop_s:.2f} s holds fewer than two {step_s} s steps")
    pos, speed, direction = reference_at(session, t)
    return Decodes(
        t=t, x=pos[:, 0].copy(), y=pos[:, 1].copy(), speed=speed.copy(), direction=direction.copy(),
        ref_x=pos[:, 0], ref_y=pos[:, 1], ref_speed=speed, ref_direction=direction,
    )


def oracle_stream(session: Session, cfg: OracleConfig = OracleConfig(), start_s: float = 0.0, stop_s: float | None = None) -> Decodes:
    """The clean stream at cfg.step_s with cfg.noise applied (seed cfg.seed; the session's maze for jumps)."""
    return perturb(oracle_decodes(session, cfg.step_s, start_s, stop_s), cfg.noise, session.maze, cfg.seed)
