"""The decode stream handed from a decoder (CNN, oracle, perturbation) to the SLAM back end."""

from __future__ import annotations

import heapq
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..runtime.atomic import atomic_path

#: CSV columns (units: s, m, m, m/s, rad; ref_* empty when absent).
CSV_COLUMNS = ("t", "x", "y", "speed", "direction", "ref_x", "ref_y", "ref_speed", "ref_direction")
#: Optional CSV columns, written only by a decoder that predicts them: the position s.d. per axis (m).
SD_COLUMNS = ("x_sd", "y_sd")


class DecodesError(ValueError):
    """A decodes CSV that cannot be read as a decode stream (bad data); the message names the file."""


def prefix_medians(values: np.ndarray) -> np.ndarray:
    """(M,) the median of values[:i + 1] for every i, for values (M,) (two heaps: O(M log M))."""
    low: list[float] = []  # the smaller half, negated (a max-heap)
    high: list[float] = []  # the larger half
    out = np.empty(len(values))
    for i, v in enumerate(np.asarray(values, dtype=np.float64).tolist()):
        if low and v > -low[0]:
            heapq.heappush(high, v)
        else:
            heapq.heappush(low, -v)
        if len(low) > len(high) + 1:
            heapq.heappush(high, -heapq.heappop(low))
        elif len(high) > len(low):
            heapq.heappush(low, -heapq.heappop(high))
        out[i] = -low[0] if len(low) > len(high) else 0.5 * (high[0] - low[0])
    return out


@dataclass
class Decodes:
    """One decode per SLAM step, all arrays of shape (N,).

    t: window-end time (s); x, y: decoded position (m); speed: decoded speed (m/s);
    direction: decoded travel direction (rad, 0 = +x, counter-clockwise).
    ref_*: the reference (ground truth or projected tracking) at the same times, or None.
    x_sd, y_sd: the decoder's predicted s.d. (m, > 0) of the x and y error, or None.
    """

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    speed: np.ndarray
    direction: np.ndarray
    ref_x: np.ndarray | None = None
    ref_y: np.ndarray | None = None
    ref_speed: np.ndarray | None = None
    ref_direction: np.ndarray | None = None
    x_sd: np.ndarray | None = None
    y_sd: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.t)
        for name in CSV_COLUMNS[1:] + SD_COLUMNS:
            value = getattr(self, name)
            if value is None:
                continue
            value = np.asarray(value, dtype=np.float64)
            if value.shape != (n,):
                raise ValueError(f"Decodes.{name} has shape {value.shape}, expected ({n},) like Decodes.t")
            setattr(self, name, value)
        self.t = np.asarray(self.t, dtype=np.float64)
        for name in ("t", "x", "y", "speed", "direction"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"Decodes.{name} contains NaN or inf")
        if n > 1 and np.any(np.diff(self.t) <= 0):
            raise ValueError("Decodes.t must be strictly increasing")
        if (self.x_sd is None) != (self.y_sd is None):
            raise ValueError("Decodes.x_sd and Decodes.y_sd come together")
        if self.x_sd is not None and not (np.all(self.x_sd > 0) and np.all(self.y_sd > 0)):
            raise ValueError("Decodes.x_sd and Decodes.y_sd must be positive (and not NaN)")

    @property
    def has_sd(self) -> bool:
        return self.x_sd is not None

    def relative_sd(self, causal: bool = False) -> np.ndarray | None:
        """(N, 2) the predicted s.d. of x and y over their median over both axes and every step (1: a typical
        decode), or None without s.d.: how much a smoother widens (> 1) or narrows (< 1) its decode noise at
        each step, its overall level left to its own fit. causal: the median at step i is over steps 0..i only,
        so step i's value uses no later decode. (The median, not the s.d. of the mean information
        sqrt(1 / mean(1 / s.d.^2)): on the CNN's test decodes of tuning seeds 1 and 3, whose s.d. span 0.5 to 40
        cm, that made a typical decode count far less and cost every smoother; tools/bench_baselines.py.)"""
        if not self.has_sd:
            return None
        sd = np.column_stack([self.x_sd, self.y_sd])
        return sd / (prefix_medians(sd.ravel())[1::2, None] if causal else np.median(sd))

    def __len__(self) -> int:
        return len(self.t)

    @property
    def has_reference(self) -> bool:
        return self.ref_x is not None and self.ref_y is not None

    def slice(self, start: int, stop: int) -> "Decodes":
        """The steps [start, stop) as a new Decodes."""
        sl = slice(start, stop)
        return Decodes(**{k: (None if v is None else v[sl]) for k, v in self.__dict__.items()})

    def to_csv(self, path: str | Path) -> Path:
        """Write one row per step (columns CSV_COLUMNS, then SD_COLUMNS if present; SI units) atomically."""
        path = Path(path)
        names = CSV_COLUMNS + (SD_COLUMNS if self.has_sd else ())
        cols = [getattr(self, c) for c in names]
        present = [c is not None for c in cols]
        table = np.column_stack([c if c is not None else np.full(len(self), np.nan) for c in cols])
        with atomic_path(path) as tmp, open(tmp, "w") as f:
            f.write(",".join(names) + "\n")
            for row in table:
                f.write(",".join(f"{v:.6f}" if p else "" for v, p in zip(row, present)) + "\n")
        return path

    @classmethod
    def from_csv(cls, path: str | Path) -> "Decodes":
        """Read a file written by `to_csv` (or any CSV with at least t, x, y, speed, direction columns);
        DecodesError naming the file when it is not one (missing columns, ragged rows, text, NaN, unordered t)."""
        path = Path(path)
        try:
            with open(path, encoding="utf-8") as f:
                header = f.readline().strip().split(",")
            missing = [c for c in CSV_COLUMNS[:5] if c not in header]
            if missing:
                raise ValueError(f"decodes CSV lacks column(s) {missing}")
            table = np.genfromtxt(path, delimiter=",", skip_header=1, ndmin=2)
            if table.shape[1] != len(header):
                raise ValueError(f"rows have {table.shape[1]} fields, header has {len(header)}")
            cols = {}
            for name in CSV_COLUMNS + SD_COLUMNS:
                if name in header:
                    col = table[:, header.index(name)]
                    cols[name] = None if name not in CSV_COLUMNS[:5] and np.isnan(col).all() else col
            return cls(**cols)
        except (ValueError, UnicodeDecodeError) as exc:
            raise DecodesError(f"{path}: {exc}") from None
