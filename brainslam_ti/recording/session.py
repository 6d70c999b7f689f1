"""One recording session in one HDF5 file: LFP and/or sorted units, tracking, labels, optional ground truth.

Layout (format version 1; the `Data/` group is the BrainSLAM authors' layout, so their files load too):

    /                       attrs: format="brainslam-ti-session", format_version=1, fs (Hz),
                            channel_names (JSON list), regions (JSON list), units (JSON object),
                            maze (JSON: {"name", "nodes", "edges"}), json_attrs (JSON list of attr names
                            stored as JSON), plus free metadata (generator version, seed, parameters, ...)
    /Data/LFP               (N, C) float32, microvolts, at fs            required unless Units/ is present
    /Data/Timestamps        (N,) float64, s                              optional (gives fs if the attr is absent)
    /Data/Pos               (N, 2) m (or camera units, see metres_per_unit)  optional
    /Data/Speed             (N,) m/s                                     optional
    /Data/Direction         (N,) rad, travel direction                   optional
    /Data/DirectionDelta    (N,) rad, change of travel direction         optional
    /Data/Theta             (N,) rad, head direction                     optional
    /Tracking/t             (M,) s, camera frame times                   optional (with xy)
    /Tracking/xy            (M, 2) m, raw LED position, NaN on dropouts  optional (with t)
    /Units/times_s          (K,) float64, s, spike times, sorted         optional (sorted units)
    /Units/unit             (K,) int32, index of each spike's unit       with Units/times_s
    /Units                  attrs: names (JSON list), quality (JSON list, one label per unit)
    /Truth/<key>            synthetic sessions only (see TRUTH_PER_SAMPLE)

A session without Data/LFP (spikes and tracking only, e.g. a real recording with no LFP channels) has
n_samples = 0, no per-sample Data arrays and fs = None; stages that need the LFP call `require_lfp`.

Arrays at the LFP rate are returned as lazy h5py datasets while the file is open: slice them.
"""

from __future__ import annotations

import json
import os
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import h5py
import numpy as np

from ..runtime.atomic import default_mode
from .maze import Maze, MazeError

FORMAT_NAME = "brainslam-ti-session"
FORMAT_VERSION = 1

#: Session field -> key in the Data/ group (all at the LFP rate, first axis N).
DATA_KEYS = {
    "timestamps": "Timestamps",
    "pos": "Pos",
    "speed": "Speed",
    "direction": "Direction",
    "direction_delta": "DirectionDelta",
    "head_direction": "Theta",
}
#: Truth keys that are per LFP sample (first axis N); other Truth keys (e.g. place-cell tables) are free.
TRUTH_PER_SAMPLE = ("pos", "linear", "edge", "direction", "direction_class", "speed", "epoch", "trial")
UNITS = {
    "lfp": "uV",
    "timestamps": "s",
    "pos": "m",
    "speed": "m/s",
    "direction": "rad",
    "direction_delta": "rad",
    "head_direction": "rad",
    "tracking.t": "s",
    "tracking.xy": "m",
    "units.times_s": "s",
}
#: Conventional unit quality labels (MClust: `.t` files are well isolated, `._t` files poorer).
UNIT_QUALITIES = ("good", "poor")
_COPY_ROWS = 1 << 16
#: Relative difference between --fs and a file's own rate above which the two are a conflict.
FS_TOLERANCE = 1e-6
_RESERVED_ATTRS = {"format", "format_version", "fs", "channel_names", "regions", "units", "maze", "json_attrs"}


def _string_list_attr(attrs: dict, key: str, path: Path) -> list[str]:
    """Root attribute `key` as a JSON list of strings ([] when absent); SessionError naming it otherwise."""
    if key not in attrs:
        return []
    try:
        value = json.loads(attrs[key])
    except (TypeError, ValueError):
        value = None
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise SessionError(f"{path}: root attribute '{key}' must be a JSON list of strings, got {str(attrs[key])[:80]!r}")
    return value


class SessionError(ValueError):
    """A session file or object that is malformed; the message names the key and what is wrong."""


@dataclass
class Tracking:
    """Camera-rate head tracking: t (M,) s, xy (M, 2) m raw LED position (NaN rows are dropouts)."""

    t: np.ndarray
    xy: np.ndarray

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, dtype=np.float64)
        self.xy = np.asarray(self.xy, dtype=np.float64)
        if self.t.ndim != 1 or self.xy.shape != (len(self.t), 2):
            raise SessionError(f"Tracking/xy must have shape (M, 2) with M = len(Tracking/t) = {len(self.t)}, got {self.xy.shape}")
        if len(self.t) > 1 and np.any(np.diff(self.t) <= 0):
            raise SessionError("Tracking/t must be strictly increasing")

    @property
    def fs(self) -> float:
        """Camera frame rate (Hz) from the median frame interval."""
        return float(1.0 / np.median(np.diff(self.t))) if len(self.t) > 1 else float("nan")

    @property
    def dropout_fraction(self) -> float:
        return float(np.mean(~np.all(np.isfinite(self.xy), axis=1))) if len(self.t) else 0.0


@dataclass
class Units:
    """Sorted single units: times_s (K,) float64 s spike times sorted ascending, unit (K,) int32 index into
    `names` of each spike's unit, names (U,) unique unit names, quality (U,) a label per unit (UNIT_QUALITIES
    by convention)."""

    times_s: np.ndarray
    unit: np.ndarray
    names: list[str]
    quality: list[str]

    def __post_init__(self) -> None:
        self.times_s = np.asarray(self.times_s, dtype=np.float64)
        unit = np.asarray(self.unit)
        if unit.size and not np.issubdtype(unit.dtype, np.integer):
            raise SessionError(f"Units/unit must hold integer unit indices, got dtype {unit.dtype}")
        self.unit = unit.astype(np.int32)
        self.names = [str(name) for name in self.names]
        self.quality = [str(label) for label in self.quality]
        if self.times_s.ndim != 1 or self.unit.shape != self.times_s.shape:
            raise SessionError(f"Units/times_s and Units/unit must be 1-D of equal length, got shapes "
                               f"{self.times_s.shape} and {self.unit.shape}")
        if not self.names:
            raise SessionError("Units has no units (names is empty)")
        if len(set(self.names)) != len(self.names):
            raise SessionError(f"Units names must be unique, got duplicates {sorted({n for n in self.names if self.names.count(n) > 1})}")
        if len(self.quality) != len(self.names):
            raise SessionError(f"Units quality has {len(self.quality)} labels for {len(self.names)} units")
        if not np.all(np.isfinite(self.times_s)):
            raise SessionError(f"Units/times_s holds NaN or inf (first at spike {int(np.argmin(np.isfinite(self.times_s)))})")
        if np.any(np.diff(self.times_s) < 0):
            raise SessionError(f"Units/times_s must be sorted ascending (spike {int(np.argmax(np.diff(self.times_s) < 0)) + 1} "
                               "is earlier than the one before)")
        if self.unit.size and (self.unit.min() < 0 or self.unit.max() >= len(self.names)):
            raise SessionError(f"Units/unit indices must lie in 0..{len(self.names) - 1}, got {self.unit.min()}..{self.unit.max()}")

    @classmethod
    def from_trains(cls, trains: list[np.ndarray], names: list[str], quality: list[str]) -> "Units":
        """Units from one spike-time array (s) per unit, merged into one sorted stream (stable by unit)."""
        times = np.concatenate([np.asarray(t, dtype=np.float64) for t in trains]) if trains else np.zeros(0)
        unit = np.concatenate([np.full(len(t), i, dtype=np.int32) for i, t in enumerate(trains)]) if trains else np.zeros(0, np.int32)
        order = np.argsort(times, kind="stable")
        return cls(times_s=times[order], unit=unit[order], names=names, quality=quality)

    @property
    def n_units(self) -> int:
        return len(self.names)

    @property
    def n_spikes(self) -> int:
        return int(len(self.times_s))

    def counts(self) -> np.ndarray:
        """(U,) spikes per unit."""
        return np.bincount(self.unit, minlength=self.n_units)

    def subset(self, keep: np.ndarray) -> "Units":
        """The units whose (U,) boolean mask `keep` is true, re-indexed in their original order."""
        keep = np.asarray(keep, dtype=bool)
        if keep.shape != (self.n_units,):
            raise SessionError(f"Units subset mask has shape {keep.shape}, expected ({self.n_units},)")
        new_index = np.cumsum(keep) - 1
        sel = keep[self.unit]
        return Units(times_s=self.times_s[sel], unit=new_index[self.unit[sel]],
                     names=[n for n, k in zip(self.names, keep) if k], quality=[q for q, k in zip(self.quality, keep) if k])

    def between(self, start_s: float, stop_s: float, offset_s: float = 0.0) -> "Units":
        """Spikes in [start_s, stop_s) s, with offset_s subtracted from their times (every unit kept)."""
        lo, hi = np.searchsorted(self.times_s, [start_s, stop_s], side="left")
        return Units(times_s=self.times_s[lo:hi] - offset_s, unit=self.unit[lo:hi], names=self.names, quality=self.quality)


@dataclass
class Session:
    """A recording session. `lfp` is (N, C) float32 microvolts (numpy array, memmap or lazy h5py dataset), or
    None for a spikes-only session (then `units` is required, `fs` is None and there are no per-sample arrays).

    Per-sample arrays (`timestamps`, `pos`, `speed`, `direction`, `direction_delta`, `head_direction`) are at
    the LFP rate or None. `truth` holds synthetic ground truth (TRUTH_PER_SAMPLE keys at the LFP rate, plus
    free tables). `attrs` is free metadata (JSON-able values). `missing` lists the optional Data keys absent
    from a loaded file.
    """

    lfp: Any
    fs: float | None
    channel_names: list[str] = field(default_factory=list)
    regions: list[str] = field(default_factory=list)
    timestamps: Any = None
    pos: Any = None
    speed: Any = None
    direction: Any = None
    direction_delta: Any = None
    head_direction: Any = None
    tracking: Tracking | None = None
    units: Units | None = None
    maze: Maze | None = None
    truth: dict[str, Any] | None = None
    attrs: dict[str, Any] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)
    _file: h5py.File | None = field(default=None, repr=False)
    _path: Path | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if not self.channel_names and getattr(self.lfp, "ndim", 0) == 2:
            self.channel_names = [f"ch{i:02d}" for i in range(self.lfp.shape[1])]
        if not self.regions and self.channel_names:
            self.regions = ["unknown"] * len(self.channel_names)
        self.validate(check_values=not isinstance(self.lfp, h5py.Dataset))

    # ---- shape facts --------------------------------------------------------------------------------
    @property
    def has_lfp(self) -> bool:
        return self.lfp is not None

    @property
    def n_samples(self) -> int:
        return int(self.lfp.shape[0]) if self.has_lfp else 0

    @property
    def n_channels(self) -> int:
        return int(self.lfp.shape[1]) if self.has_lfp else 0

    @property
    def duration_s(self) -> float:
        """LFP duration (s); without LFP, the time (s) of the last tracking frame or spike."""
        if self.has_lfp:
            return self.n_samples / self.fs
        ends = [self.units.times_s[-1]] if self.units.n_spikes else []
        if self.tracking is not None and len(self.tracking.t):
            ends.append(self.tracking.t[-1])
        return float(max(ends, default=0.0))

    def require_lfp(self, purpose: str) -> None:
        """Raise SessionError naming the missing Data/LFP and the `purpose` that needs it (e.g. 'features')."""
        if not self.has_lfp:
            where = f"{self._path}: " if self._path is not None else ""
            raise SessionError(f"{where}{purpose} needs the LFP, but this session has no Data/LFP (spikes and "
                               "tracking only); use a spike decoder (--decoder bayes) instead")

    @property
    def path(self) -> Path | None:
        """The file this session was loaded from (kept after `close()`), or None for one built in memory."""
        return self._path

    @property
    def has_truth(self) -> bool:
        return bool(self.truth)

    def time(self) -> np.ndarray:
        """(N,) sample times in s: Data/Timestamps when present, else n / fs."""
        if self.timestamps is not None:
            return np.asarray(self.timestamps, dtype=np.float64)
        return np.arange(self.n_samples) / self.fs if self.has_lfp else np.zeros(0)

    # ---- validation ---------------------------------------------------------------------------------
    def validate(self, check_values: bool = True) -> None:
        """Raise SessionError naming the key if shapes, lengths or values are wrong."""
        if not self.has_lfp:
            self._validate_without_lfp()
            return
        lfp = self.lfp
        shape = getattr(lfp, "shape", None)
        if shape is None or len(shape) != 2:
            raise SessionError(f"Data/LFP must be a 2-D (samples, channels) array, got shape {shape}")
        n, c = shape
        if n < 1 or c < 1:
            raise SessionError(f"Data/LFP is empty (shape {shape})")
        if not np.issubdtype(lfp.dtype, np.floating):
            raise SessionError(f"Data/LFP must hold floating-point microvolts, got dtype {lfp.dtype}")
        if not (np.isfinite(self.fs) and self.fs > 0):
            raise SessionError(f"sample rate fs must be a positive number of Hz, got {self.fs}")
        if len(self.channel_names) != c:
            raise SessionError(f"channel_names has {len(self.channel_names)} entries but Data/LFP has {c} channels")
        if len(self.regions) != c:
            raise SessionError(f"regions has {len(self.regions)} entries but Data/LFP has {c} channels")
        for name, key in DATA_KEYS.items():
            value = getattr(self, name)
            if value is None:
                continue
            want = (n, 2) if name == "pos" else (n,)
            if tuple(value.shape) != want:
                raise SessionError(f"Data/{key} has shape {tuple(value.shape)}, expected {want} (one row per LFP sample)")
        for key, value in (self.truth or {}).items():
            if key in TRUTH_PER_SAMPLE and value.shape[0] != n:
                raise SessionError(f"Truth/{key} has {value.shape[0]} rows, expected {n} (one per LFP sample)")
        if "pos" in (self.truth or {}) and tuple(self.truth["pos"].shape) != (n, 2):
            raise SessionError(f"Truth/pos has shape {tuple(self.truth['pos'].shape)}, expected ({n}, 2)")
        if check_values:
            self.check_lfp_finite()

    def _validate_without_lfp(self) -> None:
        if self.units is None:
            raise SessionError("missing required key Data/LFP (a session without LFP must hold Units/)")
        if self.fs is not None:
            raise SessionError(f"a session without Data/LFP has no sample rate, got fs={self.fs}")
        if self.channel_names or self.regions:
            raise SessionError(f"a session without Data/LFP has no channels, got {len(self.channel_names)} channel names")
        present = [f"Data/{key}" for name, key in DATA_KEYS.items() if getattr(self, name) is not None]
        present += [f"Truth/{key}" for key in TRUTH_PER_SAMPLE if key in (self.truth or {})]
        if present:
            raise SessionError(f"{', '.join(present)} are per LFP sample, but the session has no Data/LFP")

    def check_lfp_finite(self) -> None:
        """Scan Data/LFP in chunks; raise SessionError at the first NaN/inf (nothing to scan without LFP)."""
        for start in range(0, self.n_samples, _COPY_ROWS):
            block = np.asarray(self.lfp[start : start + _COPY_ROWS])
            bad = ~np.isfinite(block)
            if bad.any():
                row, col = np.argwhere(bad)[0]
                raise SessionError(
                    f"Data/LFP contains NaN or inf (first at sample {start + row}, channel {col} "
                    f"'{self.channel_names[col]}')"
                )

    # ---- I/O ----------------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path, fs: float | None = None, metres_per_unit: float = 1.0, validate_values: bool = True,
             maze: Maze | None = None) -> "Session":
        """Open a session file. Arrays at the LFP rate stay lazy (h5py datasets) until `close()`.

        fs: sample rate (Hz) for files that carry neither an fs attribute nor Data/Timestamps; a file's own rate
        wins, and an fs that differs from it (relative difference over FS_TOLERANCE) is refused.
        metres_per_unit: scale (> 0) for Data/Pos and Data/Speed of foreign files in camera units (e.g. 0.0029 m/px).
        maze: skeleton used instead of the file's maze attribute (real recordings carry none).
        """
        if not (np.isfinite(metres_per_unit) and metres_per_unit > 0):
            raise SessionError(f"metres_per_unit (--metres-per-unit) must be a positive number of metres, got {metres_per_unit}")
        if fs is not None and not (np.isfinite(fs) and fs > 0):
            raise SessionError(f"fs (--fs) must be a positive number of Hz, got {fs}")
        path = Path(path)
        if not path.exists():
            raise SessionError(f"session file {path} does not exist")
        try:
            f = h5py.File(path, "r")
        except OSError as exc:
            raise SessionError(f"{path} is not a readable HDF5 file ({exc})") from exc
        try:
            session = cls._from_file(f, path, fs, metres_per_unit, maze)
            if validate_values:
                session.check_lfp_finite()
        except Exception:
            f.close()
            raise
        return session

    @staticmethod
    def _sample_rate(path: Path, attrs: dict, timestamps: h5py.Dataset | None, fs_arg: float | None) -> float:
        """The LFP rate (Hz): the fs attribute, else 1 / the median step of Data/Timestamps, else fs_arg.
        Data/Timestamps, when present, must be finite and strictly increasing whichever gives the rate."""
        if timestamps is not None and timestamps.ndim == 1:
            check_increasing(timestamps, f"{path}: Data/Timestamps")
        if "fs" in attrs:
            try:
                own, source = float(attrs["fs"]), "'fs' attribute"
            except (TypeError, ValueError):
                raise SessionError(f"{path}: root attribute 'fs' must be a number (Hz), got {attrs['fs']!r}") from None
        elif timestamps is not None and timestamps.shape[0] > 1:
            ts = np.asarray(timestamps[: min(timestamps.shape[0], 100_000)], dtype=np.float64)
            own, source = float(1.0 / np.median(np.diff(ts))), "Data/Timestamps"
        elif fs_arg is not None:
            return float(fs_arg)
        else:
            raise SessionError(
                f"{path}: no sample rate: the file has no 'fs' attribute and no Data/Timestamps; pass fs= (CLI: --fs HZ)"
            )
        if fs_arg is not None and abs(fs_arg - own) > FS_TOLERANCE * own:
            raise SessionError(f"{path}: --fs {fs_arg:g} Hz conflicts with the file's {source} ({own:g} Hz); the file's "
                               "rate wins, so drop --fs (it is for files with neither an fs attribute nor Data/Timestamps)")
        return own

    @classmethod
    def _from_file(cls, f: h5py.File, path: Path, fs_arg: float | None, metres_per_unit: float,
                   maze: Maze | None) -> "Session":
        attrs = dict(f.attrs)
        version = attrs.get("format_version")
        if version is not None and str(version) != str(FORMAT_VERSION):
            raise SessionError(f"{path}: unknown format_version {version} (this version reads {FORMAT_VERSION})")
        units = cls._read_units(f, path)
        if ("Data" not in f or "LFP" not in f["Data"]) and units is None:
            raise SessionError(f"{path}: missing required key Data/LFP (a session without LFP must hold Units/)")
        data = f["Data"] if "Data" in f else {}
        lfp = data["LFP"] if "LFP" in data else None
        arrays = {name: data[key] if key in data else None for name, key in DATA_KEYS.items()}
        missing = [f"Data/{key}" for name, key in DATA_KEYS.items() if arrays[name] is None]

        if lfp is None:
            missing = ["Data/LFP"]  # the other Data keys are per LFP sample: not applicable
            fs = None
        else:
            fs = cls._sample_rate(path, attrs, arrays["timestamps"], fs_arg)

        if metres_per_unit != 1.0:
            for name in ("pos", "speed"):
                if arrays[name] is not None:
                    arrays[name] = np.asarray(arrays[name], dtype=np.float64) * metres_per_unit

        json_attrs = set(json.loads(attrs.get("json_attrs", "[]")))
        channel_names = _string_list_attr(attrs, "channel_names", path)
        regions = _string_list_attr(attrs, "regions", path)
        if maze is None and "maze" in attrs:
            try:
                maze = Maze.from_dict(json.loads(attrs["maze"]))
            except (MazeError, json.JSONDecodeError) as exc:
                raise SessionError(f"{path}: root attribute 'maze' is not a valid maze: {exc}") from exc
        tracking = None
        if "Tracking" in f:
            g = f["Tracking"]
            for key in ("t", "xy"):
                if key not in g:
                    raise SessionError(f"{path}: Tracking group present but Tracking/{key} is missing")
            tracking = Tracking(t=g["t"][()], xy=g["xy"][()])
        truth = {key: ds for key, ds in f["Truth"].items()} if "Truth" in f else None
        meta = {}
        for key, value in attrs.items():
            if key in _RESERVED_ATTRS:
                continue
            if isinstance(value, bytes):
                value = value.decode()
            if key in json_attrs:
                value = json.loads(value)
            elif isinstance(value, np.generic):
                value = value.item()
            meta[key] = value
        return cls(
            lfp=lfp,
            fs=fs,
            channel_names=channel_names,
            regions=regions,
            tracking=tracking,
            units=units,
            maze=maze,
            truth=truth,
            attrs=meta,
            missing=missing,
            _file=f,
            _path=path,
            **arrays,
        )

    @staticmethod
    def _read_units(f: h5py.File, path: Path) -> Units | None:
        if "Units" not in f:
            return None
        g = f["Units"]
        for key in ("times_s", "unit"):
            if key not in g:
                raise SessionError(f"{path}: Units group present but Units/{key} is missing")
        try:
            names, quality = json.loads(g.attrs["names"]), json.loads(g.attrs["quality"])
        except (KeyError, json.JSONDecodeError, TypeError) as exc:
            raise SessionError(f"{path}: Units attributes 'names' and 'quality' must be JSON lists ({exc})") from exc
        try:
            return Units(times_s=g["times_s"][()], unit=g["unit"][()], names=names, quality=quality)
        except SessionError as exc:
            raise SessionError(f"{path}: {exc}") from exc

    def save(self, path: str | Path) -> Path:
        """Write atomically: a temporary file beside `path`, renamed over it only when complete."""
        with SessionWriter(path, self.n_samples, self.fs, self.channel_names, self.regions, self.maze, self.attrs,
                           self.tracking, self.units) as writer:
            for start in range(0, self.n_samples, _COPY_ROWS):
                writer.write_lfp(start, self.lfp[start : start + _COPY_ROWS])
            rows = {f"data/{name}": getattr(self, name) for name in DATA_KEYS if getattr(self, name) is not None}
            truth = dict(self.truth or {})
            rows.update({f"truth/{key}": truth.pop(key) for key in TRUTH_PER_SAMPLE if key in truth})
            writer.write_rows(0, {key: np.asarray(value) for key, value in rows.items()})
            return writer.finish({key: np.asarray(value) for key, value in truth.items()})

    def close(self) -> None:
        """Close the underlying file (lazy arrays become unusable)."""
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> "Session":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- summary ------------------------------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        """Facts for `brainslam-ti info` (JSON-able)."""
        by_region: dict[str, int] = {}
        for region in self.regions:
            by_region[region] = by_region.get(region, 0) + 1
        out: dict[str, Any] = {
            "has_lfp": self.has_lfp,
            "duration_s": self.duration_s,
            "fs_hz": self.fs,
            "n_samples": self.n_samples,
            "n_channels": self.n_channels,
            "channels_by_region": by_region,
            "maze": None if self.maze is None else {"name": self.maze.name, "length_m": self.maze.length, "bbox_m": self.maze.bbox},
            "has_truth": self.has_truth,
            "missing_optional_keys": list(self.missing),
        }
        if self.tracking is not None:
            out["tracking"] = {
                "frames": len(self.tracking.t),
                "fs_hz": self.tracking.fs,
                "dropout_fraction": self.tracking.dropout_fraction,
            }
        else:
            out["tracking"] = None
        out["units"] = None if self.units is None else units_summary(self.units, self.duration_s)
        for key in ("generator_version", "seed", "difficulty"):
            if key in self.attrs:
                out[key] = self.attrs[key]
        return out


def units_summary(units: Units, duration_s: float) -> dict[str, Any]:
    """Unit count by quality label, spike count, and mean rate per unit (Hz) over duration_s."""
    labels = sorted(set(units.quality), key=lambda q: (UNIT_QUALITIES.index(q) if q in UNIT_QUALITIES else len(UNIT_QUALITIES), q))
    by_quality = {label: units.quality.count(label) for label in labels}
    return {"n_units": units.n_units, "by_quality": by_quality, "n_spikes": units.n_spikes,
            "mean_rate_hz": units.n_spikes / units.n_units / duration_s if duration_s > 0 else float("nan")}


def check_increasing(values: Any, name: str) -> None:
    """Raise SessionError naming `name` unless the (N,) times `values` (s) are finite and strictly increasing;
    reads in blocks, so a lazy dataset is scanned at bounded memory."""
    previous = -np.inf
    for start in range(0, values.shape[0], _COPY_ROWS):
        block = np.asarray(values[start : start + _COPY_ROWS], dtype=np.float64)
        if not np.all(np.isfinite(block)):
            raise SessionError(f"{name} holds NaN or inf (first at sample {start + int(np.argmin(np.isfinite(block)))})")
        before = np.r_[previous, block[:-1]]
        if np.any(block <= before):
            i = int(np.argmax(block <= before))
            raise SessionError(f"{name} is not strictly increasing: sample {start + i} is at {block[i]:.6f} s, "
                               f"sample {start + i - 1} at {before[i]:.6f} s")
        previous = block[-1]


@contextmanager
def opened(session: "Session | str | Path", **load: Any) -> Iterator["Session"]:
    """The Session itself (left open for its owner), or the file at that path opened once with
    `Session.load(path, **load)` and closed when the block ends."""
    if isinstance(session, Session):
        yield session
        return
    with Session.load(session, **load) as loaded:
        yield loaded


class SessionWriter:
    """Streams a session of n_samples rows into `path` in blocks, at bounded memory.

    Use as a context manager: `write_lfp` and `write_rows` in any order, then `finish()`, which checks every
    LFP row was written and renames the temporary file into place. Leaving the block without `finish()`
    (or with an exception) deletes the temporary file, so `path` is never half-written.
    """

    def __init__(self, path: str | Path, n_samples: int, fs: float | None, channel_names: list[str], regions: list[str],
                 maze: Maze | None = None, attrs: dict[str, Any] | None = None, tracking: Tracking | None = None,
                 units: Units | None = None) -> None:
        self.path = Path(path)
        self.n_samples = int(n_samples)
        if self.n_samples == 0 and units is not None:
            if fs is not None or channel_names or regions:
                raise SessionError("a session without LFP (n_samples=0) takes fs=None and no channel names or regions")
        else:
            if self.n_samples < 1:
                raise SessionError(f"a session needs at least one LFP sample (or Units), got n_samples={n_samples}")
            if fs is None or not (np.isfinite(fs) and fs > 0):
                raise SessionError(f"sample rate fs must be a positive number of Hz, got {fs}")
            if len(channel_names) != len(regions) or not channel_names:
                raise SessionError(f"need one region per channel: {len(channel_names)} channel names, {len(regions)} regions")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent)
        os.close(fd)
        os.chmod(tmp, default_mode())
        self._tmp = Path(tmp)
        self._file = h5py.File(tmp, "w")
        self._written = 0
        f = self._file
        try:
            f.attrs["format"] = FORMAT_NAME
            f.attrs["format_version"] = FORMAT_VERSION
            if fs is not None:
                f.attrs["fs"] = float(fs)
            f.attrs["channel_names"] = json.dumps(list(channel_names))
            f.attrs["regions"] = json.dumps(list(regions))
            f.attrs["units"] = json.dumps(UNITS)
            if maze is not None:
                f.attrs["maze"] = maze.to_json()
            json_attrs = []
            for key, value in (attrs or {}).items():
                if key in _RESERVED_ATTRS:
                    raise SessionError(f"attrs key '{key}' is reserved by the file format")
                if isinstance(value, (str, int, float, bool, np.generic)):
                    f.attrs[key] = value
                else:
                    f.attrs[key] = json.dumps(value)
                    json_attrs.append(key)
            f.attrs["json_attrs"] = json.dumps(json_attrs)
            c = len(channel_names)
            self._lfp = None if self.n_samples == 0 else f.create_group("Data").create_dataset(
                "LFP", shape=(self.n_samples, c), dtype=np.float32, chunks=(min(self.n_samples, 8192), c))
            if tracking is not None:
                g = f.create_group("Tracking")
                g.create_dataset("t", data=tracking.t)
                g.create_dataset("xy", data=tracking.xy)
            if units is not None:
                g = f.create_group("Units")
                g.create_dataset("times_s", data=units.times_s)
                g.create_dataset("unit", data=units.unit)
                g.attrs["names"] = json.dumps(units.names)
                g.attrs["quality"] = json.dumps(units.quality)
        except BaseException:
            self.abort()
            raise

    def write_lfp(self, start: int, block: Any) -> None:
        """Rows [start, start + len(block)) of Data/LFP, (n, C) microvolts; NaN/inf are refused."""
        block = np.asarray(block, dtype=np.float32)
        if self._lfp is None:
            raise SessionError("this session has no Data/LFP (n_samples=0): there are no LFP rows to write")
        if block.ndim != 2 or block.shape[1] != self._lfp.shape[1]:
            raise SessionError(f"LFP block has shape {block.shape}, expected (n, {self._lfp.shape[1]})")
        if start < 0 or start + len(block) > self.n_samples:
            raise SessionError(f"LFP block rows {start}..{start + len(block) - 1} fall outside 0..{self.n_samples - 1}")
        if not np.all(np.isfinite(block)):
            raise SessionError(f"Data/LFP contains NaN or inf in samples {start}..{start + len(block) - 1}")
        self._lfp[start : start + len(block)] = block
        self._written += len(block)

    def write_rows(self, start: int, rows: dict[str, np.ndarray]) -> None:
        """Per-sample arrays keyed 'data/<Session field>' or 'truth/<key>', rows [start, start + n)."""
        for key, value in rows.items():
            group, _, name = key.partition("/")
            if group == "data":
                if name not in DATA_KEYS:
                    raise SessionError(f"unknown per-sample data field '{name}' (known: {', '.join(DATA_KEYS)})")
                h5name = f"Data/{DATA_KEYS[name]}"
            elif group == "truth":
                h5name = f"Truth/{name}"
            else:
                raise SessionError(f"row key '{key}' must start with 'data/' or 'truth/'")
            value = np.asarray(value)
            if start < 0 or start + len(value) > self.n_samples:
                raise SessionError(f"{h5name} rows {start}..{start + len(value) - 1} fall outside 0..{self.n_samples - 1}")
            if h5name not in self._file:
                self._file.create_dataset(h5name, shape=(self.n_samples,) + value.shape[1:], dtype=value.dtype,
                                          chunks=(min(self.n_samples, 65536),) + value.shape[1:])
            self._file[h5name][start : start + len(value)] = value

    def finish(self, truth_tables: dict[str, np.ndarray] | None = None) -> Path:
        """Add free-length Truth tables, check completeness, close and rename into place."""
        try:
            for key, value in (truth_tables or {}).items():
                self._file.create_dataset(f"Truth/{key}", data=np.asarray(value))
            if self._written != self.n_samples:
                raise SessionError(f"only {self._written} of {self.n_samples} LFP rows were written")
            self._file.close()
            os.replace(self._tmp, self.path)
        except BaseException:
            self.abort()
            raise
        self._file = None
        return self.path

    def abort(self) -> None:
        """Discard the temporary file."""
        if self._file is not None:
            self._file.close()
            self._file = None
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> "SessionWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        if self._file is not None:
            self.abort()
