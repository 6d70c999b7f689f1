"""Where the streamed pose goes: a CSV file (`csv:FILE`), stdout (`stdout`), or an LSL outlet (`lsl:NAME`).

Every sink takes one row per SLAM step with the columns `POSE_COLUMNS`. The CSV file is written under a
temporary name beside FILE (FILE.partial), flushed every row, and renamed to FILE when the sink closes (also
after an error or a signal), so a finished FILE is always whole.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from ..runtime.lsl import require_pylsl

#: One row per step: step, t (s), the online map pose x, y (m), heading (rad) and the s.d. of x and y (m; the
#: pose graph's marginal, NaN with RatSLAM), the decode (x, y m, their predicted s.d. m, NaN from a model without
#: an s.d. head, speed m/s, direction rad), the experience id (the pose graph's keyframe) and the step's compute
#: latency (ms).
POSE_COLUMNS = ("step", "t", "x", "y", "heading", "x_sd", "y_sd", "decoded_x", "decoded_y", "decoded_x_sd",
                "decoded_y_sd", "speed", "direction", "experience", "latency_ms")
#: The unit of each of POSE_COLUMNS (the LSL outlet's channel metadata).
POSE_UNITS = ("count", "s", "m", "m", "rad", "m", "m", "m", "m", "m", "m", "m/s", "rad", "id", "ms")


def _text(row) -> str:
    return ",".join(str(v) if isinstance(v, int) else repr(float(v)) for v in row)


class CsvSink:
    """Rows into a CSV file, exact (floats as their shortest round-trip text)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if self.path.is_dir():
            raise IsADirectoryError(f"--sink csv:{self.path} is a folder; give a file name")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.partial = self.path.with_name(self.path.name + ".partial")
        self._file = open(self.partial, "w", encoding="utf-8")
        self._file.write(",".join(POSE_COLUMNS) + "\n")
        self.rows = 0

    def describe(self) -> str:
        return f"csv:{self.path}"

    def write(self, row) -> None:
        self._file.write(_text(row) + "\n")
        self._file.flush()
        self.rows += 1

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()
            os.replace(self.partial, self.path)


class StdoutSink:
    """Rows as CSV lines on stdout, flushed every row."""

    def __init__(self, stream=None) -> None:
        self.stream = stream or sys.stdout
        self.stream.write(",".join(POSE_COLUMNS) + "\n")
        self.rows = 0

    def describe(self) -> str:
        return "stdout"

    def write(self, row) -> None:
        self.stream.write(_text(row) + "\n")
        self.stream.flush()
        self.rows += 1

    def close(self) -> None:
        self.stream.flush()


class LslSink:
    """An LSL outlet `name` of type 'Pose': one double-precision sample of `POSE_COLUMNS` per step, at the
    nominal rate of the steps (Hz)."""

    def __init__(self, name: str, rate_hz: float) -> None:
        pylsl = require_pylsl()
        info = pylsl.StreamInfo(name, "Pose", len(POSE_COLUMNS), rate_hz, "double64", f"brainslam-ti-{name}")
        channels = info.desc().append_child("channels")
        for label, unit in zip(POSE_COLUMNS, POSE_UNITS, strict=True):
            ch = channels.append_child("channel")
            ch.append_child_value("label", label)
            ch.append_child_value("unit", unit)
        self.name = name
        self.outlet = pylsl.StreamOutlet(info)
        self.rows = 0

    def describe(self) -> str:
        return f"lsl:{self.name}"

    def write(self, row) -> None:
        self.outlet.push_sample([float(v) for v in row])
        self.rows += 1

    def close(self) -> None:
        self.outlet = None


def open_sink(spec: str, rate_hz: float):
    """A sink from 'csv:FILE', 'stdout' or 'lsl:NAME'."""
    if spec == "stdout":
        return StdoutSink()
    kind, _, target = spec.partition(":")
    if kind == "csv" and target:
        return CsvSink(target)
    if kind == "lsl" and target:
        return LslSink(target, rate_hz)
    raise ValueError(f"--sink {spec!r}: give csv:FILE, stdout or lsl:NAME")


class LfpOutlet:
    """An LSL outlet `name` of type 'EEG' carrying LFP: n channels (labels `channel_names`, uV) at fs (Hz),
    float32 (the `--emit` test source)."""

    def __init__(self, name: str, channel_names: list[str], fs: float) -> None:
        pylsl = require_pylsl()
        self._pylsl = pylsl
        info = pylsl.StreamInfo(name, "EEG", len(channel_names), fs, "float32", f"brainslam-ti-emit-{name}")
        channels = info.desc().append_child("channels")
        for label in channel_names:
            ch = channels.append_child("channel")
            ch.append_child_value("label", label)
            ch.append_child_value("unit", "microvolts")
        self.name = name
        self.outlet = pylsl.StreamOutlet(info)

    def wait_for_consumer(self, timeout_s: float) -> bool:
        """Whether an inlet connected within timeout_s (s)."""
        return bool(self.outlet.wait_for_consumers(timeout_s))

    def has_consumer(self) -> bool:
        """Whether an inlet is connected now."""
        return bool(self.outlet.have_consumers())

    def push(self, samples, timestamps) -> None:
        """(n, C) samples stamped with their own times (s, on LSL's local clock)."""
        self.outlet.push_chunk(samples.tolist(), timestamps.tolist())

    def close(self) -> None:
        self.outlet = None
