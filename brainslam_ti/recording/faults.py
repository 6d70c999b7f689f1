"""Faults of streamed LFP, found and repaired chunk by chunk: late chunks, missing samples, NaN samples and
flat channels. Everything is counted (`FaultCounts`) and logged; a gap too long to bridge raises `SourceGap`."""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass

import numpy as np

from .session import SessionError
from .sources import Chunk

log = logging.getLogger(__name__)


class StreamFault(SessionError):
    """A stream that cannot go on (the base of the named stream errors)."""


class SourceGap(StreamFault):
    """Samples missing for longer than the stream may bridge."""


class SourceStopped(StreamFault):
    """The source delivered nothing for longer than the stream waits."""


@dataclass(frozen=True)
class FaultConfig:
    """late_s: a chunk arriving more than this (s) after it was due (replay at a set speed; on a timestamped live
    source, after its newest sample's time) is late. max_gap_s: missing samples up to this long (s) are filled
    by holding each channel's last value; a longer gap raises SourceGap. flat_s: a channel whose last this-many
    seconds of samples are all equal is flat (counted once per episode). gap_samples: a jump of more than this
    many sample periods between chunks' timestamps is a gap."""

    late_s: float = 0.125
    max_gap_s: float = 1.0
    flat_s: float = 0.5
    gap_samples: float = 2.5


@dataclass
class FaultCounts:
    """late_chunks, gaps (chunks after missing samples), missing_samples (filled), nan_samples (replaced by the
    channel's last finite value), flat_episodes (a channel going flat)."""

    late_chunks: int = 0
    gaps: int = 0
    missing_samples: int = 0
    nan_samples: int = 0
    flat_episodes: int = 0

    def total(self) -> int:
        return self.late_chunks + self.gaps + self.nan_samples + self.flat_episodes

    def to_dict(self) -> dict:
        return asdict(self)


class FaultMonitor:
    """Checks and repairs chunks of (n, C) samples at fs (Hz); `clean` returns (samples, times) to use."""

    def __init__(self, fs: float, channel_names: list[str], cfg: FaultConfig = FaultConfig(), clock=None) -> None:
        self.fs = float(fs)
        self.names = list(channel_names)
        self.cfg = cfg
        self.clock = clock
        self.counts = FaultCounts()
        c = len(self.names)
        self._last = np.zeros(c, dtype=np.float32)  # each channel's last finite sample
        self._last_time: float | None = None
        self._run = np.zeros(c, dtype=np.int64)  # trailing samples equal to the channel's last one
        self._flat = np.zeros(c, dtype=bool)
        self._flat_samples = max(2, int(round(cfg.flat_s * self.fs)))
        self.flat_channels: set[str] = set()

    def clean(self, chunk: Chunk) -> tuple[np.ndarray, np.ndarray]:
        x, times = chunk.samples, chunk.times
        self._check_late(chunk)
        fill_x, fill_t = self._gap(times[0])
        x = self._replace_nan(x)
        if len(fill_x):
            x, times = np.concatenate([fill_x, x]), np.concatenate([fill_t, times])
        self._check_flat(x)
        self._last = x[-1].copy()
        self._last_time = float(times[-1])
        return x, times

    def _check_late(self, chunk: Chunk) -> None:
        if chunk.due is not None:
            late = chunk.received - chunk.due
        elif self.clock is not None:
            late = self.clock() - float(chunk.times[-1])
        else:
            return
        if late > self.cfg.late_s:
            self.counts.late_chunks += 1
            log.warning("chunk %.0f ms late (%d late so far)", 1e3 * late, self.counts.late_chunks)

    def _gap(self, first_time: float) -> tuple[np.ndarray, np.ndarray]:
        if self._last_time is None:
            return np.zeros((0, len(self.names)), dtype=np.float32), np.zeros(0)
        missing = int(round((first_time - self._last_time) * self.fs)) - 1
        if missing < self.cfg.gap_samples - 1:
            return np.zeros((0, len(self.names)), dtype=np.float32), np.zeros(0)
        seconds = missing / self.fs
        if seconds > self.cfg.max_gap_s:
            raise SourceGap(f"{seconds:.3f} s of samples missing after t = {self._last_time:.3f} s (more than the "
                            f"{self.cfg.max_gap_s:g} s a stream bridges)")
        self.counts.gaps += 1
        self.counts.missing_samples += missing
        log.warning("%d samples (%.0f ms) missing after t = %.3f s: each channel's last value held", missing,
                    1e3 * seconds, self._last_time)
        return (np.repeat(self._last[None], missing, axis=0),
                self._last_time + np.arange(1, missing + 1) / self.fs)

    def _replace_nan(self, x: np.ndarray) -> np.ndarray:
        bad = ~np.isfinite(x)
        n_bad = int(bad.sum())
        if not n_bad:
            return x
        self.counts.nan_samples += n_bad
        channels = [self.names[c] for c in np.flatnonzero(bad.any(axis=0))]
        log.warning("%d NaN or infinite samples on %s: each replaced by the channel's last finite value", n_bad,
                    ", ".join(channels))
        ext = np.concatenate([self._last[None], x])
        ok = np.concatenate([np.ones((1, x.shape[1]), dtype=bool), ~bad])
        rows = np.maximum.accumulate(np.where(ok, np.arange(len(ext))[:, None], 0), axis=0)
        return ext[rows, np.arange(x.shape[1])][1:]

    def _check_flat(self, x: np.ndarray) -> None:
        """Count every run of equal samples that reaches flat_s (a run carried over from earlier chunks counts
        once); `_run` keeps each channel's trailing run for the next chunk."""
        changed = x != np.concatenate([self._last[None], x[:-1]])
        limit = self._flat_samples
        for c in range(x.shape[1]):
            starts = np.flatnonzero(changed[:, c])
            if len(starts) == 0:
                run = self._run[c] + len(x)
                if run >= limit and not self._flat[c]:
                    self._went_flat(c, run)
                self._run[c] = run
                continue
            first = self._run[c] + starts[0]  # the run carried in, ended by the first change
            if first >= limit and not self._flat[c]:
                self._went_flat(c, first)
            inner = np.diff(starts)
            for run in inner[inner >= limit]:
                self._went_flat(c, run)
            self._run[c] = len(x) - starts[-1]
            self._flat[c] = False
            if self._run[c] >= limit:
                self._went_flat(c, self._run[c])

    def _went_flat(self, c: int, run: int) -> None:
        self.counts.flat_episodes += 1
        self.flat_channels.add(self.names[c])
        self._flat[c] = True
        log.warning("channel %s flat for %.2f s", self.names[c], run / self.fs)
