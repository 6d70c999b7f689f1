"""Where streamed LFP comes from: a session file replayed in chunks (`replay:FILE`), or an LSL inlet
(`lsl:NAME`). A source hands over `Chunk`s; `read` returns None when nothing is there yet and raises
`EndOfStream` when the source has finished."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..runtime.lsl import require_pylsl
from .session import Session, SessionError


class EndOfStream(Exception):
    """The source has delivered everything it will."""


class SourceError(SessionError):
    """A source that cannot be opened or read (a bad spec, no such LSL stream)."""


@dataclass
class Chunk:
    """Consecutive samples: samples (n, C) float32 uV; times (n,) float64 s on the source's clock; received:
    time.perf_counter() (s) when the chunk was handed over; due: perf_counter() time at which it was due
    (replay at a set speed), else None."""

    samples: np.ndarray
    times: np.ndarray
    received: float
    due: float | None = None


class ReplaySource:
    """A session file's LFP in chunks of `chunk_samples`, at `speed` times real time (None: as fast as
    possible). Times are the file's Data/Timestamps (else sample / fs), as `Session.time`. Reads the file lazily:
    memory does not grow with the file."""

    clock: Callable[[], float] | None = None  # replayed times are not on a live clock
    nominal_times = False  # the steps' times are the file's own

    def __init__(self, path: str | Path, chunk_samples: int, speed: float | None = None, fs: float | None = None) -> None:
        if speed is not None and not speed > 0:
            raise ValueError(f"--speed must be > 0, got {speed}")
        self.path = Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f"replay source {self.path} does not exist")
        self.session = Session.load(self.path, fs=fs, validate_values=False)
        self.session.require_lfp("streaming")
        self.fs = float(self.session.fs)
        self.channel_names = list(self.session.channel_names)
        self.n_channels = self.session.n_channels
        self.chunk = int(chunk_samples)
        if self.chunk < 1:
            raise ValueError(f"chunk_samples must be >= 1, got {chunk_samples}")
        self.speed = speed
        self.position = 0
        self._start: float | None = None

    def describe(self) -> str:
        pace = "as fast as possible" if self.speed is None else f"{self.speed:g}x real time"
        return f"replay:{self.path} ({self.n_channels} channels at {self.fs:g} Hz, {pace})"

    def read(self, timeout: float) -> Chunk | None:
        n = self.session.n_samples
        if self.position >= n:
            raise EndOfStream
        stop = min(n, self.position + self.chunk)
        due = None
        if self.speed is not None:
            now = time.perf_counter()
            if self._start is None:
                self._start = now
            due = self._start + stop / (self.fs * self.speed)
            if due - now > timeout:
                time.sleep(timeout)
                return None
            if due > now:
                time.sleep(due - now)
        a, b = self.position, stop
        samples = np.asarray(self.session.lfp[a:b], dtype=np.float32)
        ts = self.session.timestamps
        times = np.asarray(ts[a:b], dtype=np.float64) if ts is not None else np.arange(a, b) / self.fs
        self.position = stop
        return Chunk(samples, times, time.perf_counter(), due)

    def close(self) -> None:
        self.session.close()


class LslSource:
    """An LSL inlet on the stream named `name` (N channels at a nominal rate fs). Times are the LSL
    timestamps with the clock offset to this machine applied (for gaps and lateness); `clock` is LSL's local
    clock, for end-to-end latency; the steps are timed by the nominal rate from the first sample
    (`nominal_times`), so timestamp jitter and clock-offset updates do not enter the odometry. A stream that
    disappears raises EndOfStream."""

    nominal_times = True

    def __init__(self, name: str, resolve_timeout_s: float = 10.0) -> None:
        pylsl = require_pylsl()
        from pylsl.util import LostError

        self._lost = LostError
        found = pylsl.resolve_byprop("name", name, minimum=1, timeout=resolve_timeout_s)
        if not found:
            raise SourceError(f"no LSL stream named {name!r} found within {resolve_timeout_s:g} s (check the "
                              "outlet runs and that LSLAPICFG gives both sides the same scope)")
        info = found[0]
        self.name = name
        self.fs = float(info.nominal_srate())
        if not self.fs > 0:
            raise SourceError(f"LSL stream {name!r} has no nominal sample rate (an irregular stream); LFP needs one")
        self.n_channels = int(info.channel_count())
        self.inlet = pylsl.StreamInlet(info, max_buflen=360, recover=False, processing_flags=pylsl.proc_clocksync)
        self.inlet.open_stream(timeout=resolve_timeout_s)
        full = self.inlet.info(timeout=resolve_timeout_s)
        self.channel_names = _lsl_channel_labels(full, self.n_channels)
        self.clock = pylsl.local_clock

    def describe(self) -> str:
        return f"lsl:{self.name} ({self.n_channels} channels at {self.fs:g} Hz)"

    def read(self, timeout: float) -> Chunk | None:
        try:
            data, stamps = self.inlet.pull_chunk(timeout=timeout, max_samples=max(1, int(self.fs)))
        except self._lost:
            raise EndOfStream from None
        if not stamps:
            return None
        return Chunk(np.asarray(data, dtype=np.float32).reshape(len(stamps), self.n_channels),
                     np.asarray(stamps, dtype=np.float64), time.perf_counter())

    def close(self) -> None:
        self.inlet.close_stream()


def _lsl_channel_labels(info, n: int) -> list[str]:
    """Channel labels from an LSL stream description (desc/channels/channel/label), or ch00.. when absent."""
    labels = []
    channel = info.desc().child("channels").child("channel")
    while not channel.empty() and len(labels) < n:
        labels.append(channel.child_value("label"))
        channel = channel.next_sibling()
    return labels if len(labels) == n and all(labels) else [f"ch{i:02d}" for i in range(n)]


def open_source(spec: str, chunk_samples: int, speed: float | None = None, fs: float | None = None):
    """A source from 'replay:FILE' (chunks of chunk_samples) or 'lsl:NAME'."""
    kind, _, target = spec.partition(":")
    if not target:
        raise ValueError(f"--source {spec!r}: give replay:SESSION.h5 or lsl:STREAM_NAME")
    if kind == "replay":
        return ReplaySource(target, chunk_samples, speed=speed, fs=fs)
    if kind == "lsl":
        if speed is not None:
            raise ValueError("--speed applies to replay sources only (an LSL stream arrives at its own pace)")
        return LslSource(target)
    raise ValueError(f"--source {spec!r}: unknown kind {kind!r} (replay or lsl)")
