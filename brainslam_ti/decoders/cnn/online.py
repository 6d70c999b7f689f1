"""The CNN on a stream: the newest window of normalised frames in a ring, one forward per SLAM step."""

from __future__ import annotations

import numpy as np
import torch

from .checkpoint import build_model, normalisation
from .train import set_threads


class WindowDecoder:
    """A checkpoint's best model and the last T frames (T = the model's window length).

    `add` takes one (F, C) frame of natural-log power, rounds it to float16 as the offline feature cache stores
    frames and normalises it with the checkpoint's median / MAD, exactly as `Features.windows` does; `decode`
    runs the model on the newest window. Memory: 2 T frames, whatever the stream's length.
    """

    def __init__(self, ckpt: dict, threads: int | None = None) -> None:
        self.model = build_model(ckpt)
        self.threads = set_threads(threads)
        self.median, self.mad = normalisation(ckpt)
        self.frames = int(ckpt["window_shape"][0])
        self._ring = np.zeros((2 * self.frames, *self.median.shape), dtype=np.float32)
        self.added = 0

    @property
    def full(self) -> bool:
        """Whether a whole window has been added."""
        return self.added >= self.frames

    def add(self, log_power: np.ndarray) -> None:
        """Append one (F, C) frame of natural-log power."""
        frame = np.asarray(log_power).astype(np.float16).astype(np.float32)
        frame -= self.median
        frame /= self.mad
        pos = self.added % self.frames
        self._ring[pos] = frame
        self._ring[pos + self.frames] = frame
        self.added += 1

    def window(self) -> np.ndarray:
        """(T, F, C) float32 view of the newest window, oldest frame first."""
        pos = self.added % self.frames
        return self._ring[pos : pos + self.frames]

    @torch.no_grad()
    def decode(self) -> dict[str, float]:
        """x, y (m), speed (m/s), direction (rad) of the newest window."""
        out = self.model.predict(torch.from_numpy(self.window()[None]))
        return {k: float(v.numpy().astype(np.float64)[0]) for k, v in out.items()}
