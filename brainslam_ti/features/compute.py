"""Decoder inputs and targets: windows of normalised log wavelet power with labels at each window's end.

Labels come from head tracking as in the paper: LED positions (short dropouts interpolated, long ones left
out) are projected onto the maze skeleton, lightly smoothed along time and re-projected, and speed and travel
direction are taken from the change of the projected position. A window's label is the label at the time of
its last LFP sample, so a decode looks only at the past (up to the wavelet's non-causal reach, see
`brainslam_ti.features.wavelets`).

Two window presets (the paper's text and the authors' code disagree):
  paper:   64 consecutive LFP samples of raw-rate power (32 ms at 2 kHz), one window every 64 samples;
  mindmap: power averaged over 250 samples into frames, 64 frames per window (8 s at 2 kHz), one window
           every frame (0.125 s).
mindmap is the default: 32 ms of LFP carries the rat's speed but little of where it is, and the paper
preset keeps the raw-rate power of every sample: 1.6 GB (float16) per 25 min of 16 channels, in memory and
in the cache file.
The first `train_fraction` of the session trains, the rest tests, with no LFP shared between the two: the
LFP a window's features depend on (its own samples widened by the wavelet's reach on both sides, see
`window_span`) ends at or before the split sample for training windows and starts at or after it for test
windows. Median / MAD statistics per (band, channel) use training windows only. Features are cached next to
the session file (or, where that folder is not writable, in the user cache folder; or in
$BRAINSLAM_TI_CACHE_DIR when set: `cache_folders`), keyed by the file's hash and the configuration.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import platformdirs
from scipy.ndimage import binary_dilation, gaussian_filter1d
from tqdm import tqdm

from ..geometry import direction_of
from ..runtime.atomic import atomic_path
from ..recording.maze import Maze, direction_class, travel_direction_speed
from ..recording.session import Session, Tracking
from .wavelets import auto_chunk_samples, band_frequencies, chunk_bounds, log_power_frames, wavelet_pad_samples

#: Bump when the cache layout or the meaning of a stored array changes.
CACHE_VERSION = 2
_HASH_BLOCK = 1 << 22


class FeatureError(ValueError):
    """A session or configuration that cannot give features (too short, no labels, bad parameters)."""


@dataclass(frozen=True)
class FeatureConfig:
    """Wavelet feature and label parameters. Defaults are the `mindmap` preset.

    window_frames: frames per window (T). average_samples: LFP samples averaged into one frame (1 = one frame
    per LFP sample). hop_samples: LFP samples between consecutive window ends (the SLAM step; a multiple of
    average_samples). f_min_hz, f_max_hz (None = Nyquist), bands_per_octave: the band grid.
    common_average_reference: subtract the across-channel mean before the transform. train_fraction: leading
    fraction of the session used for training (the rest tests). max_gap_s: tracking dropouts up to this long
    (s) are linearly interpolated; longer ones give invalid labels. label_smoothing_s: Gaussian sigma (s)
    applied to projected positions before differentiating (0 = none). min_speed_mps: below this speed (m/s)
    the travel direction is undefined. stats_max_frames: at most this many training frames (evenly spaced)
    enter the median / MAD. chunk_samples: LFP samples per wavelet chunk (None = automatic).
    """

    name: str = "mindmap"
    window_frames: int = 64
    average_samples: int = 250
    hop_samples: int = 250
    f_min_hz: float = 2.0
    f_max_hz: float | None = None
    bands_per_octave: float = 2.0
    common_average_reference: bool = False
    train_fraction: float = 0.8
    max_gap_s: float = 0.5
    label_smoothing_s: float = 0.25
    min_speed_mps: float = 0.05
    stats_max_frames: int = 100_000
    chunk_samples: int | None = None

    def __post_init__(self) -> None:
        if self.window_frames < 1 or self.average_samples < 1 or self.hop_samples < 1:
            raise FeatureError("window_frames, average_samples and hop_samples must be >= 1")
        if self.hop_samples % self.average_samples:
            raise FeatureError(
                f"hop_samples ({self.hop_samples}) must be a multiple of average_samples ({self.average_samples})"
            )
        if not 0.0 < self.train_fraction < 1.0:
            raise FeatureError(f"train_fraction must be in (0, 1), got {self.train_fraction}")
        if self.max_gap_s < 0 or self.label_smoothing_s < 0 or self.min_speed_mps < 0:
            raise FeatureError("max_gap_s, label_smoothing_s and min_speed_mps must be >= 0")

    @classmethod
    def paper(cls, **overrides) -> "FeatureConfig":
        """The paper's text: 64 consecutive raw-rate samples per window, windows back to back."""
        return cls(**{"name": "paper", "window_frames": 64, "average_samples": 1, "hop_samples": 64, **overrides})

    @classmethod
    def mindmap(cls, **overrides) -> "FeatureConfig":
        """The authors' code: 250-sample power averages, 64 frames per window, one window per frame."""
        return cls(**{"name": "mindmap", "window_frames": 64, "average_samples": 250, "hop_samples": 250, **overrides})

    @classmethod
    def preset(cls, name: str, **overrides) -> "FeatureConfig":
        presets = {"paper": cls.paper, "mindmap": cls.mindmap}
        if name not in presets:
            raise FeatureError(f"unknown feature preset '{name}' (choose from {sorted(presets)})")
        return presets[name](**overrides)

    @property
    def window_samples(self) -> int:
        """LFP samples spanned by one window."""
        return self.window_frames * self.average_samples

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "FeatureConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise FeatureError(f"unknown feature parameter(s) {unknown}")
        return cls(**d)


@dataclass
class Labels:
    """Targets at label times, all (N,): x, y (m, on the skeleton), speed (m/s), direction (rad in [0, 2 pi)),
    valid (bool: tracked, not in a long dropout). Invalid entries hold NaN."""

    x: np.ndarray
    y: np.ndarray
    speed: np.ndarray
    direction: np.ndarray
    valid: np.ndarray


@dataclass
class Features:
    """Windows of log wavelet power and their labels.

    frames: (M, F, C) float16 natural-log power of the frames any window uses, in time order. Window i is
    frames[window_start[i] : window_start[i] + T]; `windows(idx)` returns them normalised. end_sample (N,):
    exclusive LFP end of each window; t (N,): time (s) of its last sample = label time. labels: at t.
    train_idx / test_idx: window indices (time-ordered) of the training and test parts; no training window's
    features depend on LFP at or after split_time, no test window's on LFP before it. median, mad: (F, C)
    float32 statistics of the training frames. truth: synthetic ground truth at t (keys x, y, speed, direction, direction_class) or None.
    """

    config: FeatureConfig
    fs: float
    channel_names: list[str]
    freqs: np.ndarray
    frames: np.ndarray
    window_start: np.ndarray
    end_sample: np.ndarray
    t: np.ndarray
    labels: Labels
    train_idx: np.ndarray
    test_idx: np.ndarray
    split_time: float
    median: np.ndarray
    mad: np.ndarray
    truth: dict | None = None
    session_hash: str = ""

    def __len__(self) -> int:
        return len(self.t)

    @property
    def window_shape(self) -> tuple[int, int, int]:
        """(T, F, C) of one window."""
        return (self.config.window_frames, len(self.freqs), len(self.channel_names))

    @property
    def moving(self) -> np.ndarray:
        """(N,) bool: valid label with speed >= min_speed_mps (the travel direction is defined)."""
        return self.labels.valid & (np.nan_to_num(self.labels.speed) >= self.config.min_speed_mps)

    @property
    def reach_samples(self) -> int:
        """LFP samples on each side of a frame that its power depends on (the widest band's wavelet reach)."""
        return wavelet_pad_samples(self.freqs, self.fs)

    def lfp_span(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(len(idx),) int64 first and exclusive last LFP sample that the features of windows idx depend on."""
        return window_span(self.end_sample[np.asarray(idx, dtype=np.int64)], self.config, self.reach_samples)

    def window_rows(self, idx: np.ndarray) -> np.ndarray:
        """(len(idx), T) int64 rows of `frames` that windows idx are made of."""
        return self.window_start[np.asarray(idx, dtype=np.int64)][:, None] + np.arange(self.config.window_frames)

    def normalise(self, frames: np.ndarray) -> np.ndarray:
        """float32 (log power - median) / MAD of (..., F, C) frames (a new array)."""
        out = frames.astype(np.float32)
        out -= self.median
        out /= self.mad
        return out

    def windows(self, idx: np.ndarray, normalise: bool = True) -> np.ndarray:
        """(len(idx), T, F, C) float32 windows; normalised as (log power - median) / MAD unless told not."""
        frames = self.frames[self.window_rows(idx)]
        return self.normalise(frames) if normalise else frames.astype(np.float32)

    def with_stats(self, median: np.ndarray, mad: np.ndarray) -> "Features":
        """The same features normalised with other statistics (a trained model's)."""
        median = np.asarray(median, dtype=np.float32)
        mad = np.asarray(mad, dtype=np.float32)
        if median.shape != self.median.shape or mad.shape != self.mad.shape:
            raise FeatureError(f"statistics of shape {median.shape} do not fit features with (bands, channels) {self.median.shape}")
        return dataclasses.replace(self, median=median, mad=mad)

    def fingerprint(self) -> dict:
        """What a trained model must agree with: sample rate, channels, bands and feature parameters."""
        return {
            "fs": float(self.fs),
            "channel_names": list(self.channel_names),
            "freqs": [float(f) for f in self.freqs],
            "config": self.config.to_dict(),
        }


# ---- labels -----------------------------------------------------------------------------------------
def _fill_short_gaps(t: np.ndarray, xy: np.ndarray, max_gap_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Linearly interpolate NaN runs whose bracketing valid frames are at most max_gap_s apart.

    Returns the filled (M, 2) positions and the (M,) mask of frames that are valid afterwards (leading and
    trailing dropouts and long gaps stay invalid).
    """
    ok = np.all(np.isfinite(xy), axis=1)
    if ok.sum() < 2:
        return xy.copy(), ok
    good = np.flatnonzero(ok)
    prev = np.maximum.accumulate(np.where(ok, np.arange(len(t)), -1))
    nxt = np.minimum.accumulate(np.where(ok, np.arange(len(t)), len(t))[::-1])[::-1]
    inside = (prev >= 0) & (nxt < len(t))
    gap = np.full(len(t), np.inf)
    gap[inside] = t[nxt[inside]] - t[prev[inside]]
    fill = ~ok & inside & (gap <= max_gap_s)
    out = xy.copy()
    for k in range(2):
        out[fill, k] = np.interp(t[fill], t[good], xy[good, k])
    return out, ok | fill


def _smooth_valid(xy: np.ndarray, valid: np.ndarray, sigma_frames: float) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian smoothing along time over valid frames (normalised convolution).

    One-sided smoothing lags at the edge of a dropout or of the recording, so frames within 2 sigma of an
    invalid frame (or of either end) are dropped. Returns the smoothed (M, 2) positions and the new mask.
    """
    if sigma_frames <= 0:
        return xy, valid
    w = valid.astype(np.float64)
    num = gaussian_filter1d(np.where(valid[:, None], xy, 0.0), sigma_frames, axis=0, mode="constant")
    den = gaussian_filter1d(w, sigma_frames, mode="constant")
    keep = ~binary_dilation(~valid, iterations=int(np.ceil(2 * sigma_frames)), border_value=1)
    out = np.full_like(xy, np.nan)
    out[keep] = num[keep] / den[keep, None]
    return out, keep


def tracking_labels(tracking: Tracking, maze: Maze | None, t: np.ndarray, cfg: FeatureConfig) -> Labels:
    """Labels at times t (s) from raw LED tracking (NaN rows = dropouts), projected onto `maze` if given.

    Gaps up to cfg.max_gap_s are interpolated; a label is valid when both tracking frames around t are valid
    (frames within 2 smoothing sigmas of a long dropout or of the ends of the tracking are not).
    """
    if len(tracking.t) < 2:
        raise FeatureError("tracking has fewer than two frames; cannot derive speed or direction")
    xy, ok = _fill_short_gaps(tracking.t, tracking.xy, cfg.max_gap_s)
    if ok.sum() < 2:
        raise FeatureError("tracking has fewer than two valid frames; cannot derive labels")
    if maze is not None:
        xy = maze.project(xy).xy
    xy, ok = _smooth_valid(xy, ok, cfg.label_smoothing_s * tracking.fs)
    if maze is not None:
        xy = maze.project(xy).xy
    direction, speed = travel_direction_speed(xy, tracking.t, min_speed=cfg.min_speed_mps)
    ok &= np.isfinite(speed)
    valid = (np.interp(t, tracking.t, ok.astype(np.float64), left=0.0, right=0.0) > 1.0 - 1e-9)
    out = [np.interp(t, tracking.t, np.where(ok, v, 0.0)) for v in (xy[:, 0], xy[:, 1], speed, np.cos(direction), np.sin(direction))]
    nan = np.where(valid, 1.0, np.nan)
    return Labels(
        x=out[0] * nan,
        y=out[1] * nan,
        speed=out[2] * nan,
        direction=direction_of(out[3], out[4]) * nan,
        valid=valid,
    )


def _per_sample_labels(session: Session, idx: np.ndarray, cfg: FeatureConfig) -> Labels:
    """Labels from the LFP-rate Data/Pos (and Data/Speed, Data/Direction when present) at sample indices."""
    lo, hi = int(idx[0]), int(idx[-1]) + 1
    xy = np.asarray(session.pos[lo:hi], dtype=np.float64)[idx - lo]
    if session.maze is not None:
        xy = session.maze.project(xy).xy
    valid = np.all(np.isfinite(xy), axis=1)
    times = session.time()[idx]
    if session.speed is not None and session.direction is not None:
        speed = np.asarray(session.speed[lo:hi], dtype=np.float64)[idx - lo]
        direction = np.mod(np.asarray(session.direction[lo:hi], dtype=np.float64)[idx - lo], 2 * np.pi)
    else:
        direction, speed = travel_direction_speed(xy, times, min_speed=cfg.min_speed_mps)
    valid &= np.isfinite(speed) & np.isfinite(direction)
    nan = np.where(valid, 1.0, np.nan)
    return Labels(x=xy[:, 0] * nan, y=xy[:, 1] * nan, speed=speed * nan, direction=direction * nan, valid=valid)


def _truth_at(session: Session, idx: np.ndarray) -> dict | None:
    truth = session.truth or {}
    if not all(k in truth for k in ("pos", "speed", "direction")):
        return None
    lo, hi = int(idx[0]), int(idx[-1]) + 1

    def take(key: str) -> np.ndarray:
        return np.asarray(truth[key][lo:hi])[idx - lo]

    pos = take("pos").astype(np.float64)
    direction = np.mod(take("direction").astype(np.float64), 2 * np.pi)
    classes = take("direction_class").astype(np.int8) if "direction_class" in truth else direction_class(direction)
    return {"x": pos[:, 0], "y": pos[:, 1], "speed": take("speed").astype(np.float64), "direction": direction, "direction_class": classes}


def session_labels(session: Session, end_sample: np.ndarray, cfg: FeatureConfig) -> Labels:
    """Labels at the last sample of each window: from Tracking/ if present, else from Data/Pos, else none."""
    idx = np.asarray(end_sample, dtype=np.int64) - 1
    if session.tracking is not None and len(session.tracking.t):
        return tracking_labels(session.tracking, session.maze, session.time()[idx], cfg)
    if session.pos is not None:
        return _per_sample_labels(session, idx, cfg)
    nan = np.full(len(idx), np.nan)
    return Labels(x=nan, y=nan.copy(), speed=nan.copy(), direction=nan.copy(), valid=np.zeros(len(idx), bool))


# ---- windows, split, statistics ---------------------------------------------------------------------
def window_ends(n_samples: int, cfg: FeatureConfig) -> np.ndarray:
    """(N,) exclusive end samples: multiples of hop_samples, from the first full window to the last full frame."""
    last = n_samples - n_samples % cfg.average_samples
    first = -(-cfg.window_samples // cfg.hop_samples) * cfg.hop_samples
    return np.arange(first, last + 1, cfg.hop_samples, dtype=np.int64)


def window_span(end_sample: np.ndarray, cfg: FeatureConfig, reach: int) -> tuple[np.ndarray, np.ndarray]:
    """(N,) int64 [lo, hi) LFP samples that windows ending at end_sample depend on: their window_samples
    samples widened by `reach` (the wavelet's, samples) on each side."""
    end = np.asarray(end_sample, dtype=np.int64)
    return end - cfg.window_samples - reach, end + reach


def split_windows(end_sample: np.ndarray, n_samples: int, reach: int, cfg: FeatureConfig) -> tuple[np.ndarray, np.ndarray, int]:
    """Train / test window indices and the split sample.

    Train: windows whose LFP span (`window_span`) ends at or before the split; test: windows whose span starts
    at or after it. The first test window thus ends window_samples + 2 reach after the last training one.
    """
    split = int(round(cfg.train_fraction * n_samples))
    lo, hi = window_span(end_sample, cfg, reach)
    return np.flatnonzero(hi <= split), np.flatnonzero(lo >= split), split


def split_tail(features: Features, idx: np.ndarray, fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Time-ordered windows idx split into (head, tail) with no LFP shared between the two.

    tail: the last `fraction` of idx; head: the windows before it whose LFP span ends at or before the start
    of the first tail window's span (the same rule as the train / test split).
    """
    idx = np.asarray(idx, dtype=np.int64)
    tail = idx[int(len(idx) * (1.0 - fraction)) :]
    if len(tail) == 0:
        return idx, tail
    lo, _ = features.lfp_span(tail[:1])
    _, hi = features.lfp_span(idx)
    return idx[hi <= lo[0]], tail


def robust_stats(frames: np.ndarray, rows: np.ndarray, max_rows: int) -> tuple[np.ndarray, np.ndarray]:
    """Median and MAD (median |x - median|) over the given frame rows, per (band, channel): (F, C) float32 each.

    At most `max_rows` evenly spaced rows are used. A zero MAD (a flat channel) is replaced by 1.
    """
    if len(rows) == 0:
        raise FeatureError("no training frames for the normalisation statistics (session too short?)")
    if len(rows) > max_rows:
        rows = rows[np.linspace(0, len(rows) - 1, max_rows).round().astype(np.int64)]
    x = frames[rows].astype(np.float32)
    median = np.median(x, axis=0)
    mad = np.median(np.abs(x - median), axis=0)
    return median.astype(np.float32), np.where(mad > 0, mad, 1.0).astype(np.float32)


def _frames_used(starts: np.ndarray, length: int, n_frames: int) -> np.ndarray:
    """(n_frames,) bool: frames covered by any [start, start + length)."""
    diff = np.zeros(n_frames + 1, dtype=np.int64)
    np.add.at(diff, starts, 1)
    np.add.at(diff, starts + length, -1)
    return np.cumsum(diff[:-1]) > 0


# ---- cache ------------------------------------------------------------------------------------------
def file_hash(path: str | Path) -> str:
    """BLAKE2b (128-bit) hex digest of a file's bytes."""
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        while block := f.read(_HASH_BLOCK):
            h.update(block)
    return h.hexdigest()


#: Environment variable naming the one folder feature caches go to (the CLI's --cache-dir sets it).
CACHE_DIR_ENV = "BRAINSLAM_TI_CACHE_DIR"


def cache_folders(session_path: str | Path) -> list[Path]:
    """Folders a session's feature cache is looked for and written in, in order: $BRAINSLAM_TI_CACHE_DIR alone
    when set; else the session's folder, then the user cache folder (platformdirs, e.g. ~/.cache/brainslam-ti)
    for sessions in read-only folders."""
    if os.environ.get(CACHE_DIR_ENV):
        return [Path(os.environ[CACHE_DIR_ENV])]
    return [Path(session_path).parent, Path(platformdirs.user_cache_dir("brainslam-ti"))]


def cache_path(session_path: str | Path, session_key: str, cfg: FeatureConfig, folder: str | Path | None = None) -> Path:
    """Cache file <session>.features-<key>.h5 in `folder` (default: the session's), key from the session's key
    and the config."""
    key = hashlib.blake2b(
        json.dumps({"v": CACHE_VERSION, "session": session_key, "config": cfg.to_dict()}, sort_keys=True).encode(),
        digest_size=8,
    ).hexdigest()
    session_path = Path(session_path)
    return Path(folder or session_path.parent) / f"{session_path.name}.features-{key}.h5"


_ARRAYS = ("freqs", "frames", "window_start", "end_sample", "t", "train_idx", "test_idx", "median", "mad")
_LABELS = ("x", "y", "speed", "direction", "valid")


def save_features(features: Features, path: str | Path) -> Path:
    """Write features to an HDF5 file atomically (temporary file + rename)."""
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        f.attrs["cache_version"] = CACHE_VERSION
        f.attrs["config"] = json.dumps(features.config.to_dict())
        f.attrs["fs"] = features.fs
        f.attrs["channel_names"] = json.dumps(features.channel_names)
        f.attrs["split_time"] = features.split_time
        f.attrs["session_hash"] = features.session_hash
        for name in _ARRAYS:
            f.create_dataset(name, data=getattr(features, name))
        for name in _LABELS:
            f.create_dataset(f"labels/{name}", data=getattr(features.labels, name))
        for name, value in (features.truth or {}).items():
            f.create_dataset(f"truth/{name}", data=value)
    return Path(path)


def load_features(path: str | Path) -> Features:
    """Read a file written by `save_features`."""
    with h5py.File(path, "r") as f:
        if int(f.attrs.get("cache_version", -1)) != CACHE_VERSION:
            raise FeatureError(f"{path}: feature cache version {f.attrs.get('cache_version')} != {CACHE_VERSION}")
        arrays = {name: f[name][()] for name in _ARRAYS}
        labels = Labels(**{name: f[f"labels/{name}"][()] for name in _LABELS})
        truth = {name: ds[()] for name, ds in f["truth"].items()} if "truth" in f else None
        return Features(
            config=FeatureConfig.from_dict(json.loads(f.attrs["config"])),
            fs=float(f.attrs["fs"]),
            channel_names=json.loads(f.attrs["channel_names"]),
            labels=labels,
            split_time=float(f.attrs["split_time"]),
            truth=truth,
            session_hash=str(f.attrs["session_hash"]),
            **arrays,
        )


# ---- the pipeline -----------------------------------------------------------------------------------
def build_features(session: Session, cfg: FeatureConfig, progress: bool = True, session_hash: str = "") -> Features:
    """Compute features for a session (no cache): wavelet frames chunk by chunk, labels, split, statistics."""
    fs = float(session.fs)
    n = session.n_samples
    freqs = band_frequencies(fs, cfg.f_min_hz, cfg.f_max_hz, cfg.bands_per_octave)
    ends = window_ends(n, cfg)
    if len(ends) < 2:
        raise FeatureError(
            f"session of {n} samples is too short for {cfg.window_samples}-sample windows every {cfg.hop_samples} samples"
        )
    a_len, n_frames = cfg.average_samples, n // cfg.average_samples
    first_frame = ends // a_len - cfg.window_frames
    used = _frames_used(first_frame, cfg.window_frames, n_frames)
    compact = np.cumsum(used) - 1
    frames = np.empty((int(used.sum()), len(freqs), session.n_channels), dtype=np.float16)
    chunk = cfg.chunk_samples or auto_chunk_samples(freqs, fs)
    bounds = chunk_bounds(n, chunk, a_len)
    bar = tqdm(total=len(bounds), desc=f"wavelet features ({cfg.name})", unit="chunk", disable=not progress, leave=False)
    for k0, block in log_power_frames(session.lfp, fs, freqs, a_len, cfg.common_average_reference, chunk):
        keep = used[k0 : k0 + len(block)]
        frames[compact[k0 : k0 + len(block)][keep]] = block[keep]
        bar.update(1)
    bar.close()
    window_start = compact[first_frame]
    train_idx, test_idx, split = split_windows(ends, n, wavelet_pad_samples(freqs, fs), cfg)
    if len(train_idx) == 0 or len(test_idx) == 0:
        raise FeatureError(f"session of {n / fs:.1f} s leaves no training or no test windows")
    train_frames = np.flatnonzero(_frames_used(window_start[train_idx], cfg.window_frames, len(frames)))
    median, mad = robust_stats(frames, train_frames, cfg.stats_max_frames)
    times = session.time()
    return Features(
        config=cfg,
        fs=fs,
        channel_names=list(session.channel_names),
        freqs=freqs,
        frames=frames,
        window_start=window_start,
        end_sample=ends,
        t=times[ends - 1],
        labels=session_labels(session, ends, cfg),
        train_idx=train_idx,
        test_idx=test_idx,
        split_time=float(times[min(split, n - 1)]),
        median=median,
        mad=mad,
        truth=_truth_at(session, ends - 1),
        session_hash=session_hash,
    )


def label_source_digest(session: Session) -> str:
    """Digest of what a loaded session adds to its file: the sample rate, the maze the labels are projected on
    and the label arrays as scaled on load (so a file read with another fs, metres_per_unit or maze gets its own
    cache)."""
    h = hashlib.blake2b(digest_size=8)
    maze = None if session.maze is None else session.maze.to_dict()
    h.update(json.dumps({"fs": float(session.fs), "channels": list(session.channel_names), "maze": maze}).encode())
    if session.tracking is not None:
        h.update(np.ascontiguousarray(session.tracking.t).tobytes())
        h.update(np.ascontiguousarray(session.tracking.xy).tobytes())
    for name in ("pos", "speed", "direction"):
        value = getattr(session, name)
        if value is not None:
            h.update(np.ascontiguousarray(np.asarray(value[:], dtype=np.float64)).tobytes())
    return h.hexdigest()


def _compute(session: Session, path: Path | None, cfg: FeatureConfig, cache: bool, progress: bool, validate: bool) -> Features:
    session.require_lfp("LFP features (the CNN decoder's input)")
    digest = file_hash(path) if (cache and path is not None) else ""
    key = f"{digest}:{label_source_digest(session)}"
    targets = [cache_path(path, key, cfg, folder) for folder in cache_folders(path)] if digest else []
    for target in targets:
        if target.exists():
            try:
                features = load_features(target)
                logging.getLogger(__name__).info("features from the cache %s", target)
                return features
            except (OSError, KeyError, FeatureError):
                target.unlink(missing_ok=True)
    if validate:
        session.check_lfp_finite()
    features = build_features(session, cfg, progress, digest)
    _save_cache(features, targets)
    return features


def _save_cache(features: Features, targets: list[Path]) -> Path | None:
    """Write the features to the first of `targets` whose folder takes it (logs each one that does not)."""
    for target in targets:
        try:
            save_features(features, target)
            logging.getLogger(__name__).info("features cached in %s", target)
            return target
        except OSError as exc:
            logging.getLogger(__name__).warning("feature cache not written to %s (%s)", target.parent, exc.strerror or exc)
    return None


def compute_features(session: Session | str | Path, config: FeatureConfig | None = None, cache: bool = True, progress: bool = True) -> Features:
    """Features of a session (a path or an open Session), reusing its cache file (`cache_folders`) when valid.

    The cache is used when the session comes from a file; it is keyed by the file's BLAKE2b hash, the sample
    rate and label arrays as loaded, and the configuration, so an edited session or changed parameters
    recompute.
    """
    cfg = config or FeatureConfig()
    if isinstance(session, (str, Path)):
        with Session.load(session, validate_values=False) as opened:
            return _compute(opened, Path(session), cfg, cache, progress, validate=True)
    return _compute(session, session.path, cfg, cache, progress, validate=False)


#: Segments of a session a decoder decodes: the test part or all of it.
SEGMENTS = ("test", "all")


def window_indices(features: Features, segment: str) -> np.ndarray:
    """Window indices of a segment: 'test' (the last 20 %) or 'all'."""
    if segment not in SEGMENTS:
        raise ValueError(f"segment must be one of {SEGMENTS}, got '{segment}'")
    return features.test_idx if segment == "test" else np.arange(len(features))
