"""Band power summaries of feature windows: the inputs of the linear decoders (ridge baseline, cortical
odometry) and of the LFP familiarity templates.

A summary is the normalised log power ((log power - median) / MAD, see `Features.normalise`) averaged over
blocks of frames, one (F, C) block after another, flattened to (N, blocks * F * C).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .compute import Features

#: Windows summarised at a time (bounds the memory of one batch, not the result).
BATCH = 512


def band_power(features: Features, idx: np.ndarray, blocks: Sequence[Sequence[int]], channels: Sequence[int] | None = None,
               dtype: type = np.float32) -> np.ndarray:
    """(len(idx), len(blocks) * F * C') mean normalised log power of windows idx over each block of frames.

    blocks: for each block, its frames as offsets from each window's first frame (negative offsets reach
    before the window, clipped at the session's first frame), summed in the order given; channels: the column
    indices kept (default all C); dtype: the accumulator and result type (float32 or float64).
    """
    idx = np.asarray(idx, dtype=np.int64)
    cols = slice(None) if channels is None else list(channels)
    n_channels = len(features.channel_names) if channels is None else len(channels)
    out = np.empty((len(idx), len(blocks) * len(features.freqs) * n_channels), dtype=dtype)
    for start in range(0, len(idx), BATCH):
        first = features.window_start[idx[start : start + BATCH]]
        parts = []
        for block in blocks:
            acc = np.zeros((len(first), len(features.freqs), n_channels), dtype=dtype)
            for k in block:
                acc += features.normalise(features.frames[np.clip(first + k, 0, None)])[:, :, cols]
            parts.append((acc / len(block)).reshape(len(first), -1))
        out[start : start + len(first)] = np.concatenate(parts, axis=1)
    return out


def equal_blocks(window_frames: int, blocks: int) -> list[range]:
    """`blocks` (at most window_frames) consecutive blocks of about equal length covering a window's frames."""
    blocks = min(blocks, window_frames)
    edges = np.linspace(0, window_frames, blocks + 1).round().astype(int)
    return [range(a, b) for a, b in zip(edges[:-1], edges[1:])]


def trailing_blocks(window_frames: int, blocks: int, block_frames: int) -> list[list[int]]:
    """`blocks` blocks of block_frames frames each, back from a window's last frame (the last block first, each
    from its latest frame back)."""
    return [[window_frames - 1 - b * block_frames - k for k in range(block_frames)] for b in range(blocks)]
