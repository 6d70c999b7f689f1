"""Familiarity templates from the LFP alone: one vector per decode window, for `VectorViewCells`.

Kinds (`EMBEDDINGS`):
  bandpower  the population vector of normalised log band power (every band x channel) averaged over the
             window's last `recent_frames` frames: the simple baseline;
  cnn        the penultimate layer of the position head of a CNN trained on another environment
             (`Decoder.embed`);
  tc         a time-contrastive embedding fitted on this session's own band-power vectors, no labels
             (`contrastive.fit_time_contrastive`).
Each kind is standardised per dimension over the session (offline, label-free), so the cosine similarity
compares deviations from the session's mean state.

Aliasing (two places with similar templates) is rejected by sequence matching, as SeqSLAM does for images:
the template a view cell stores and matches is the concatenation of the unit templates at `sequence_length`
points spaced `sequence_spacing_m` apart back along the odometry path (travelled distance, so a lap run
faster or slower gives the same sequence), divided by sqrt(sequence_length). The cosine of two such
sequences is the mean of the cosines of their aligned elements: a place matches only if the last
(sequence_length - 1) * sequence_spacing_m of track matched as well.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..features.band_power import band_power, trailing_blocks
from .contrastive import ContrastiveConfig, fit_time_contrastive
from ..features.compute import Features

EMBEDDINGS = ("tc", "cnn", "bandpower")


@dataclass(frozen=True)
class FamiliarityConfig:
    """embedding: a name of EMBEDDINGS (default cnn, the A-trained CNN's penultimate layer; how it was chosen:
    docs/results.md, "Tuning record"); recent_frames: frames (0.125 s each for the mindmap features) averaged
    into a band-power vector (default 8: the last 1 s); sequence_length and
    sequence_spacing_m: the sequence matched (default 8 points 5 cm apart: the last 35 cm of track);
    contrastive: the tc encoder's fit."""

    embedding: str = "cnn"
    recent_frames: int = 8
    sequence_length: int = 8
    sequence_spacing_m: float = 0.05
    contrastive: ContrastiveConfig = ContrastiveConfig()

    def __post_init__(self) -> None:
        if self.embedding not in EMBEDDINGS:
            raise ValueError(f"embedding must be one of {EMBEDDINGS}, got {self.embedding!r}")
        if self.recent_frames < 1 or self.sequence_length < 1 or self.sequence_spacing_m <= 0:
            raise ValueError("recent_frames and sequence_length must be >= 1 and sequence_spacing_m > 0")


def standardise(x: np.ndarray) -> np.ndarray:
    """(N, D) float32: each column minus its mean over N, over its s.d. (columns without variance: 0)."""
    x = np.asarray(x, dtype=np.float64)
    sd = x.std(axis=0)
    return ((x - x.mean(axis=0)) / np.where(sd > 0, sd, np.inf)).astype(np.float32)


def bandpower_vectors(features: Features, recent_frames: int) -> np.ndarray:
    """(N, F * C) float32 normalised log power of every window, averaged over its last recent_frames frames."""
    window = features.config.window_frames
    return band_power(features, np.arange(len(features)), trailing_blocks(window, 1, min(recent_frames, window)))


def cnn_vectors(model, features: Features, batch: int = 256) -> np.ndarray:
    """(N, head_units) float32 `Decoder.embed` of every window (features normalised with the model's statistics)."""
    import torch

    model.eval()
    parts = [model.embed(torch.from_numpy(features.windows(np.arange(i, min(i + batch, len(features)))))).numpy()
             for i in range(0, len(features), batch)]
    return np.concatenate(parts).astype(np.float32)


def embedding(features: Features, cfg: FamiliarityConfig, cnn: np.ndarray | None = None) -> np.ndarray:
    """(N, D) standardised per-window templates of cfg.embedding; the cnn kind needs `cnn`, the `cnn_vectors` of
    the features."""
    if cfg.embedding == "cnn":
        if cnn is None:
            raise ValueError("the cnn embedding needs the cnn_vectors of the trained model")
        return standardise(cnn)
    power = standardise(bandpower_vectors(features, cfg.recent_frames))
    if cfg.embedding == "bandpower":
        return power
    step_s = float(np.median(np.diff(features.t)))
    return standardise(fit_time_contrastive(power, step_s, cfg.contrastive))


def travelled(t: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """(N,) distance (m) travelled by the decoded speed (m/s) at times t (s), 0 at the first step."""
    return np.concatenate([[0.0], np.cumsum(np.diff(t) * speed[1:])])


def unit_rows(vectors: np.ndarray) -> np.ndarray:
    """(N, D) the rows of vectors (N, D) scaled to unit length; all-zero rows stay zero."""
    norm = np.linalg.norm(vectors, axis=1, keepdims=True)
    return vectors / np.where(norm > 0, norm, 1.0)


def sequence_templates(vectors: np.ndarray, distance_m: np.ndarray, length: int, spacing_m: float) -> np.ndarray:
    """(N, length * D) float32 sequence template of each step: the unit vectors (N, D) at the latest steps
    whose travelled distance distance_m (N,) m is at most distance_m[i] - k * spacing_m, k = 0..length-1
    (the first step where the path is shorter), concatenated and divided by sqrt(length)."""
    unit = unit_rows(vectors)
    back = distance_m[:, None] - spacing_m * np.arange(length)[None, :]
    idx = np.clip(np.searchsorted(distance_m, back + 1e-12, side="right") - 1, 0, len(distance_m) - 1)
    idx[:, 0] = np.arange(len(distance_m))
    return (unit[idx].reshape(len(vectors), -1) / np.sqrt(length)).astype(np.float32)


def partner_edges(n_edges: int) -> np.ndarray:
    """(E,) the edge each edge's places are aliased with: 0 <-> 1, 2 <-> 3, ...; the last of an odd count stays
    itself (unaliased)."""
    partner = np.arange(n_edges) ^ 1
    partner[partner >= n_edges] = n_edges - 1
    return partner


def draw_places(key: np.ndarray, fraction: np.ndarray, target: np.ndarray, rng: np.random.Generator,
                tolerance: float = 0.05, t: np.ndarray | None = None, min_gap_s: float = 0.0, tries: int = 20) -> np.ndarray:
    """(N,) for each window i a window j drawn at random among those with key[j] == target[i] and a fraction
    within `tolerance` of fraction[i] (and, with t (s), at least min_gap_s from t[i]: up to `tries` draws); -1
    where none is found or target[i] < 0. key, target (N,) int; fraction (N,) in [0, 1]."""
    drawn = np.full(len(key), -1, dtype=np.int64)
    for k in np.unique(target[target >= 0]):
        mine, theirs = np.flatnonzero(target == k), np.flatnonzero(key == k)
        if len(theirs) == 0:
            continue
        order = theirs[np.argsort(fraction[theirs], kind="stable")]
        f = fraction[order]
        lo = np.searchsorted(f, fraction[mine] - tolerance, side="left")
        hi = np.searchsorted(f, fraction[mine] + tolerance, side="right")
        open_ = hi > lo
        for _ in range(tries if t is not None else 1):
            todo = np.flatnonzero(open_)
            if not len(todo):
                break
            pick = order[lo[todo] + (rng.random(len(todo)) * (hi[todo] - lo[todo])).astype(np.int64)]
            ok = np.ones(len(todo), bool) if t is None else np.abs(t[pick] - t[mine[todo]]) >= min_gap_s
            drawn[mine[todo[ok]]] = pick[ok]
            open_[todo[ok]] = False
    return drawn


def alias_places(vectors: np.ndarray, edge: np.ndarray, fraction: np.ndarray, mix: float, rng: np.random.Generator,
                 lane: np.ndarray | None = None, tolerance: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Make paired places look alike: each window's unit vector becomes (1 - mix) u_i + mix u_j, u_j the unit
    vector of a window drawn (`draw_places`) among those on the partner edge (`partner_edges`) at the same
    fraction of the edge's length (within `tolerance`) and in the same lane (e.g. the direction of travel along
    the edge, so that whole stretches of track alias, not single places). vectors (N, D); edge (N,) edge index
    (-1: unknown); fraction (N,) position along the edge in [0, 1]; lane (N,) 0 or 1, or None (one lane); mix
    in [0, 0.5] (0: unchanged, 0.5: a place and its partner share one template). Windows without a partner
    (unknown place, unpaired edge, no window near the same fraction) keep their own vector. Returns the (N, D)
    float32 vectors and, for each window, the index of the partner window drawn (-1: none)."""
    if not 0.0 <= mix <= 0.5:
        raise ValueError(f"mix must be in [0, 0.5], got {mix}")
    unit = unit_rows(vectors)
    lane = np.zeros(len(edge), dtype=np.int64) if lane is None else np.asarray(lane, dtype=np.int64)
    partner = partner_edges(max(int(edge.max()) + 1 if len(edge) else 1, 1))
    known = edge >= 0
    pe = np.where(known, partner[np.maximum(edge, 0)], -1)
    key = np.where(known, 2 * edge + lane, -1)
    target = np.where(known & (pe != edge), 2 * pe + lane, -1)
    drawn = draw_places(key, fraction, target, rng, tolerance)
    out = unit.copy()
    ok = drawn >= 0
    out[ok] = (1.0 - mix) * unit[ok] + mix * unit[drawn[ok]]
    return out.astype(np.float32), drawn


def mean_cosine(vectors: np.ndarray, i: np.ndarray, j: np.ndarray) -> float:
    """Mean cosine similarity of rows i and j of vectors (N, D) (NaN for no rows)."""
    if len(i) == 0:
        return float("nan")
    a, b = vectors[i], vectors[j]
    den = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)
    return float(np.mean(np.sum(a * b, axis=1) / np.where(den > 0, den, 1.0)))
