"""Trajectory CSV: a recorded head path as rows `t,x,y` (s, m), e.g. for `python -m synth.generate --trajectory`.

The header names the columns t, x, y (any order, any case; other columns are ignored); every row holds numbers,
t strictly increasing, no NaN (leave tracking dropouts out: the missing rows are gaps to the reader of the path).
`export_trajectory` writes one from a session's tracking (its dropout frames left out).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..runtime.atomic import atomic_path
from .session import Session

#: A path spanning more than this (m) is taken to be in cm or pixels (mazes and arenas are a few metres).
MAX_SPAN_M = 20.0
#: A median row interval above this (s) is taken to be ms or frame numbers (trackers run at 10-60 Hz).
MAX_MEDIAN_STEP_S = 1.0


class TrajectoryError(ValueError):
    """A trajectory CSV that cannot be used (missing columns, non-numbers, NaN, time not increasing, wrong units)."""


@dataclass(frozen=True)
class Trajectory:
    """Rows of a trajectory file: t (N,) s as written, xy (N, 2) m; `source` names the file."""

    t: np.ndarray
    xy: np.ndarray
    source: str = ""

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0])


def read_trajectory_csv(path: str | Path) -> Trajectory:
    """Read and check a t, x, y CSV (s, m). TrajectoryError names the file and the culprit line or column."""
    path = Path(path)
    try:
        with path.open(newline="") as fh:
            rows = list(csv.reader(fh))
    except OSError as exc:
        raise TrajectoryError(f"cannot read trajectory file {path}: {exc.strerror}") from exc
    except (UnicodeDecodeError, csv.Error) as exc:
        raise TrajectoryError(f"trajectory file {path} is not a text CSV ({exc})") from exc
    if not rows:
        raise TrajectoryError(f"trajectory file {path} is empty; expected a header t,x,y and rows in s, m")
    header = [h.strip().lower() for h in rows[0]]
    missing = [c for c in ("t", "x", "y") if c not in header]
    if missing:
        raise TrajectoryError(f"trajectory file {path}: header {rows[0]} lacks column(s) {missing} (need t, x, y)")
    cols = [header.index(c) for c in ("t", "x", "y")]
    values = np.empty((len(rows) - 1, 3))
    for i, row in enumerate(rows[1:]):
        try:
            values[i] = [float(row[c]) for c in cols]
        except (ValueError, IndexError):
            raise TrajectoryError(f"trajectory file {path} line {i + 2}: expected numbers in columns t, x, y, got "
                                  f"{row}") from None
    if len(values) < 2:
        raise TrajectoryError(f"trajectory file {path} has {len(values)} row(s); need at least two")
    bad = np.flatnonzero(~np.all(np.isfinite(values), axis=1))
    if bad.size:
        raise TrajectoryError(f"trajectory file {path} line {bad[0] + 2}: NaN or infinite value {values[bad[0]].tolist()} "
                              f"({bad.size} such rows); leave tracking dropouts out instead (they become gaps)")
    t, xy = values[:, 0], values[:, 1:]
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        raise TrajectoryError(f"trajectory file {path} line {back[0] + 3}: t = {t[back[0] + 1]:g} s does not increase "
                              f"after {t[back[0]]:g} s (t must be strictly increasing)")
    span = float(np.max(np.ptp(xy, axis=0)))
    if span > MAX_SPAN_M:
        raise TrajectoryError(f"trajectory file {path}: x, y span {span:g} units, more than {MAX_SPAN_M:g} m; this "
                              "looks like cm or pixels (give metres)")
    step = float(np.median(np.diff(t)))
    if step > MAX_MEDIAN_STEP_S:
        raise TrajectoryError(f"trajectory file {path}: median row interval {step:g} s; this looks like ms or frame "
                              "numbers (give seconds)")
    return Trajectory(t=t, xy=xy, source=str(path))


def write_trajectory_csv(path: str | Path, t: np.ndarray, xy: np.ndarray) -> Path:
    """Write rows t (N,) s, xy (N, 2) m as a trajectory CSV, atomically (rows with NaN are left out)."""
    t = np.asarray(t, dtype=np.float64)
    xy = np.asarray(xy, dtype=np.float64)
    ok = np.isfinite(t) & np.all(np.isfinite(xy), axis=1)
    with atomic_path(path, suffix=".csv") as tmp:
        np.savetxt(tmp, np.column_stack([t[ok], xy[ok]]), fmt="%.6f", delimiter=",", header="t,x,y", comments="")
    return Path(path)


def export_trajectory(session: Session, path: str | Path, start_s: float = 0.0,
                      duration_s: float | None = None) -> tuple[Path, int, int]:
    """Write the session's tracking from `start_s` for `duration_s` seconds (None: to the end) as a trajectory
    CSV on the session's clock. Returns the path, the rows written and the dropout frames left out."""
    tr = session.tracking
    if tr is None or len(tr.t) < 2:
        raise ValueError("the session has no tracking to export (Tracking/t, Tracking/xy)")
    end = np.inf if duration_s is None else start_s + duration_s
    sel = (tr.t >= start_s) & (tr.t < end)
    ok = sel & np.all(np.isfinite(tr.xy), axis=1)
    if ok.sum() < 2:
        raise ValueError(f"fewer than two tracked frames between {start_s:g} s and {end:g} s (the tracking spans "
                         f"{tr.t[0]:g} to {tr.t[-1]:g} s)")
    return write_trajectory_csv(path, tr.t[ok], tr.xy[ok]), int(ok.sum()), int(np.sum(sel & ~ok))
