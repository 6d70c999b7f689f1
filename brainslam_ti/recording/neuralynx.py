"""Readers for a Neuralynx / MClust recording folder (the van der Meer lab layout of data/R042) and its
conversion to a spikes-only session (`brainslam-ti import-neuralynx`).

A folder holds:

- `tfiles/*.t` and `*._t`: MClust spike files, one per unit (`.t` well isolated, `._t` poorer). A text
  header from `%%BEGINHEADER` to `%%ENDHEADER` plus newline, then big-endian unsigned timestamps in units of
  0.1 ms (MClust 3.5 writes uint32; later versions can write uint64), see `read_mclust_t`.
- a Neuralynx video file `*.nvt`, or a zip holding one (streamed, never unpacked): a 16 kB text header,
  then fixed-size little-endian records (`NVT_RECORD`): timestamp (us, Cheetah clock), 400 raw points,
  extracted x and y (pixels, 0 when no target was found), angle, 50 targets.
- `*_keys.m`: the ExpKeys MATLAB script (pixel-per-cm factors `convFact`, `task` interval in s, ...), see
  `read_keys`.
- `*metadata.mat`: `metadata.taskvars` with the 18 trial intervals (s), their L/R `sequence` and the rest
  (pedestal) intervals; `times.mat`: the run intervals (`run_start` / `run_end`, s).

Times in the files are on the Cheetah clock (s since acquisition start); a converted session starts at
0 s at the start of its epoch and keeps that start as the `neuralynx_t0_s` attribute.
"""

from __future__ import annotations

import re
import time
import zipfile
import zlib
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Iterator

import numpy as np

from .maze import Maze, MazeError
from .session import Session, Tracking, Units

#: Seconds per MClust timestamp tick (0.1 ms).
MCLUST_TICK_S = 1e-4
#: Text header of an MClust spike file ends with this line.
MCLUST_END = b"%%ENDHEADER\n"
#: Bytes of the text header of a Neuralynx file.
NLX_HEADER_BYTES = 16384
#: One Neuralynx video record (Neuralynx file format document: VideoRec), little-endian, packed, 1828 bytes.
NVT_RECORD = np.dtype([
    ("stx", "<u2"), ("id", "<u2"), ("data_size", "<u2"), ("timestamp_us", "<u8"), ("points", "<u4", 400),
    ("crc", "<i2"), ("x", "<i4"), ("y", "<i4"), ("angle", "<i4"), ("targets", "<i4", 50),
])
#: Record start marker every video record carries (0x0800).
NVT_STX = 0x0800
#: Records decoded per block while streaming a video file (about 15 MB).
NVT_BLOCK_RECORDS = 8192
#: Quality label of each MClust file suffix.
MCLUST_QUALITY = {".t": "good", "._t": "poor"}
EPOCHS = ("task", "all")
QUALITY_CHOICES = ("good", "all")


class NeuralynxError(ValueError):
    """A Neuralynx / MClust file that cannot be read; the message names the file and the problem."""


# ---- MClust spike files ---------------------------------------------------------------------------------
def read_mclust_t(path: str | Path) -> np.ndarray:
    """Spike times (s, float64, sorted) of one MClust `.t` / `._t` file.

    The payload after `%%ENDHEADER` is big-endian uint32 or uint64 ticks of 0.1 ms, and the file does not say
    which. The width is told from the values: any time under 2**32 ticks (119 h) has a zero high word, so a
    uint64 file read as uint32 has zeros at every even index; such a payload is uint64. Otherwise a sorted
    uint32 reading is uint32, and a payload sorted only as uint64 (times past 119 h) is uint64. A payload that
    is sorted in neither reading, or whose length is not a whole number of timestamps, is refused.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise NeuralynxError(f"{path}: cannot read MClust spike file ({exc})") from exc
    if not raw.startswith(b"%%BEGINHEADER"):
        raise NeuralynxError(f"{path}: not an MClust spike file (no %%BEGINHEADER at the start)")
    end = raw.find(MCLUST_END)
    if end < 0:
        raise NeuralynxError(f"{path}: MClust header has no %%ENDHEADER line (truncated header?)")
    payload = raw[end + len(MCLUST_END):]
    if len(payload) % 4:
        raise NeuralynxError(f"{path}: {len(payload)} bytes of timestamps is not a whole number of uint32 or "
                             "uint64 values (truncated file?)")
    as32 = np.frombuffer(payload, dtype=">u4")
    ticks: np.ndarray | None = None
    if len(as32) and len(as32) % 2 == 0 and not as32[0::2].any() and _sorted(as32[1::2]):
        ticks = as32[1::2]
    elif _sorted(as32):
        ticks = as32
    elif len(payload) % 8 == 0 and _sorted(as64 := np.frombuffer(payload, dtype=">u8")):
        ticks = as64
    if ticks is None:
        raise NeuralynxError(f"{path}: timestamps are not sorted when read as big-endian uint32 or uint64 "
                             "(corrupt file?)")
    return ticks.astype(np.float64) * MCLUST_TICK_S


def _sorted(values: np.ndarray) -> bool:
    return bool(np.all(values[1:] >= values[:-1]))


def mclust_files(folder: Path) -> list[tuple[Path, str, str]]:
    """(path, unit name, quality) of each MClust file under folder/tfiles (or folder), sorted by name; the
    unit name is the file name without its suffix and without the common session prefix."""
    tdir = folder / "tfiles" if (folder / "tfiles").is_dir() else folder
    found = []
    for p in sorted(tdir.iterdir()):
        suffix = "._t" if p.name.endswith("._t") else (".t" if p.suffix == ".t" else None)
        if suffix is not None:
            found.append((p, p.name[: -len(suffix)], MCLUST_QUALITY[suffix]))
    if not found:
        raise NeuralynxError(f"{tdir}: no MClust spike files (*.t, *._t)")
    stems = [stem for _, stem, _ in found]
    prefix = _common_prefix(stems)
    return [(p, stem[len(prefix):], q) for (p, stem, q) in found]


def _common_prefix(stems: list[str]) -> str:
    """The longest common prefix of the names that ends with a '-' (e.g. 'R042-2013-08-18-')."""
    prefix = stems[0]
    for s in stems[1:]:
        while not s.startswith(prefix):
            prefix = prefix[:-1]
    return prefix[: prefix.rfind("-") + 1] if len(stems) > 1 else ""


def read_units(folder: str | Path) -> Units:
    """Every MClust unit of a folder (`.t` 'good', `._t` 'poor'), spike times in s on the Cheetah clock."""
    files = mclust_files(Path(folder))
    trains = [read_mclust_t(p) for p, _, _ in files]
    return Units.from_trains(trains, [name for _, name, _ in files], [q for _, _, q in files])


# ---- Neuralynx video ------------------------------------------------------------------------------------
@dataclass
class Video:
    """Neuralynx video tracking: t_s (M,) s on the Cheetah clock, x_px / y_px (M,) extracted target in camera
    pixels (NaN where the tracker found none), header (key -> value text of the `-Key value` lines)."""

    t_s: np.ndarray
    x_px: np.ndarray
    y_px: np.ndarray
    header: dict[str, str]

    @property
    def n_frames(self) -> int:
        return int(len(self.t_s))


def parse_nlx_header(raw: bytes, name: str) -> dict[str, str]:
    """The `-Key value` lines of a 16 kB Neuralynx header (NUL padded text)."""
    if len(raw) < NLX_HEADER_BYTES:
        raise NeuralynxError(f"{name}: file ends inside its {NLX_HEADER_BYTES}-byte header ({len(raw)} bytes)")
    text = raw.rstrip(b"\0").decode("latin-1")
    if not text.startswith("######## Neuralynx Data File Header"):
        raise NeuralynxError(f"{name}: no Neuralynx header ('######## Neuralynx Data File Header') at the start")
    header = {}
    for line in text.splitlines():
        if line.startswith("-"):
            key, _, value = line[1:].partition(" ")
            header[key] = value.strip()
    return header


@contextmanager
def _open_video(path: Path) -> Iterator[tuple[IO[bytes], str]]:
    """A binary stream of the .nvt file `path`, or of the single .nvt member of the zip `path`."""
    if path.suffix.lower() != ".zip":
        with open(path, "rb") as f:
            yield f, str(path)
        return
    try:
        archive = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise NeuralynxError(f"{path}: not a readable zip file ({exc})") from exc
    with archive:
        members = [m for m in archive.namelist() if m.lower().endswith(".nvt")]
        if len(members) != 1:
            raise NeuralynxError(f"{path}: expected one .nvt file in the zip, found {len(members)}")
        with archive.open(members[0]) as f:
            yield f, f"{path}:{members[0]}"


def read_nvt(path: str | Path, block_records: int = NVT_BLOCK_RECORDS) -> Video:
    """Timestamps and extracted target position of a Neuralynx video file (.nvt, or a zip holding one),
    decoded `block_records` records at a time so memory stays bounded. A header that is not a video file
    of RecordSize 1828, a partial last record, a record without the 0x0800 start marker or timestamps that
    do not increase are refused with NeuralynxError."""
    path = Path(path)
    if not path.exists():
        raise NeuralynxError(f"video file {path} does not exist")
    t, x, y = [], [], []
    with _open_video(path) as (f, name):
        try:
            header = parse_nlx_header(f.read(NLX_HEADER_BYTES), name)
            if header.get("FileType") != "Video":
                raise NeuralynxError(f"{name}: header FileType is {header.get('FileType')!r}, not 'Video'")
            if header.get("RecordSize") != str(NVT_RECORD.itemsize):
                raise NeuralynxError(f"{name}: header RecordSize is {header.get('RecordSize')!r}; this reader knows "
                                     f"the {NVT_RECORD.itemsize}-byte video record only")
            done = 0
            while block := f.read(block_records * NVT_RECORD.itemsize):
                whole = len(block) // NVT_RECORD.itemsize
                if len(block) % NVT_RECORD.itemsize:  # a short read is the end of the stream
                    raise NeuralynxError(f"{name}: ends in a partial record ({len(block) % NVT_RECORD.itemsize} "
                                         f"of {NVT_RECORD.itemsize} bytes after record {done + whole})")
                rec = np.frombuffer(block, dtype=NVT_RECORD, count=whole)
                bad = rec["stx"] != NVT_STX
                if bad.any():
                    raise NeuralynxError(f"{name}: record {done + int(np.argmax(bad))} lacks the 0x0800 start marker "
                                         "(corrupt file?)")
                t.append(rec["timestamp_us"].astype(np.float64) * 1e-6)
                x.append(rec["x"].astype(np.float64))
                y.append(rec["y"].astype(np.float64))
                done += whole
        except (zipfile.BadZipFile, zlib.error, EOFError, OSError) as exc:
            raise NeuralynxError(f"{name}: cannot be read to its end ({exc}; truncated or corrupt zip?)") from exc
    if not t:
        raise NeuralynxError(f"{name}: holds no video records")
    t_s, x_px, y_px = np.concatenate(t), np.concatenate(x), np.concatenate(y)
    if np.any(np.diff(t_s) <= 0):
        i = int(np.argmax(np.diff(t_s) <= 0)) + 1
        raise NeuralynxError(f"{name}: timestamps do not increase at record {i} ({t_s[i]:.6f} s after {t_s[i - 1]:.6f} s)")
    lost = (x_px == 0) & (y_px == 0)
    x_px[lost] = np.nan
    y_px[lost] = np.nan
    return Video(t_s=t_s, x_px=x_px, y_px=y_px, header=header)


# ---- the keys file --------------------------------------------------------------------------------------
_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_ASSIGNMENT = re.compile(r"ExpKeys\.(\w+)\s*=\s*(.*?)\s*;\s*(?:%.*)?")


def _keys_value(text: str) -> Any:
    """One MATLAB value: 'string', number, [numbers] (spaces or commas) or {'strings'}; None otherwise."""
    if m := re.fullmatch(r"'([^']*)'", text):
        return m.group(1)
    if re.fullmatch(_NUMBER, text):
        return float(text)
    if m := re.fullmatch(r"\[(.*)\]", text):
        items = [s for s in re.split(r"[\s,]+", m.group(1).strip()) if s]
        if all(re.fullmatch(_NUMBER, s) for s in items):
            return [float(s) for s in items]
    if m := re.fullmatch(r"\{(.*)\}", text):
        items = re.findall(r"'([^']*)'", m.group(1))
        if re.fullmatch(r"(?:\s*'[^']*'\s*,?)*\s*", m.group(1)):
            return items
    return None


def read_keys(path: str | Path) -> dict[str, Any]:
    """The `ExpKeys.NAME = VALUE;` assignments of a keys file (MATLAB script, Latin-1 text): strings, numbers,
    numeric row vectors (lists of floats) and cells of strings. Blank and `%` comment lines are skipped; any
    other line is refused, naming the file and line."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("latin-1")
    except OSError as exc:
        raise NeuralynxError(f"{path}: cannot read keys file ({exc})") from exc
    keys: dict[str, Any] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("%"):
            continue
        m = _ASSIGNMENT.fullmatch(line)
        value = None if m is None else _keys_value(m.group(2))
        if value is None:
            raise NeuralynxError(f"{path}: line {number} is not an ExpKeys assignment of a string, number, "
                                 f"numeric vector or cell of strings: {line[:80]!r}")
        keys[m.group(1)] = value
    return keys


def _key_vector(keys: dict[str, Any], name: str, length: int, path: Path) -> np.ndarray:
    value = keys.get(name)
    if not isinstance(value, list) or len(value) != length:
        raise NeuralynxError(f"{path}: ExpKeys.{name} must be a vector of {length} numbers, got {value!r}")
    return np.asarray(value, dtype=np.float64)


# ---- trial metadata -------------------------------------------------------------------------------------
@dataclass
class Trials:
    """Task structure (Cheetah clock, s): trials (T, 2) start/end with side (T,) 'L' / 'R' (metadata.mat
    taskvars.trial_iv and sequence), rest (R, 2) pedestal rests (taskvars.rest_iv), runs (T, 2) the running
    part of each trial (times.mat run_start / run_end), or an empty (0, 2) array when times.mat is absent."""

    trials: np.ndarray
    side: list[str]
    rest: np.ndarray
    runs: np.ndarray


def _loadmat(path: Path) -> dict[str, Any]:
    from scipy.io import loadmat

    try:
        return loadmat(path, squeeze_me=True, struct_as_record=False)
    except Exception as exc:  # scipy raises ValueError, TypeError, OSError... on a damaged file
        raise NeuralynxError(f"{path}: not a readable MATLAB file ({type(exc).__name__}: {exc})") from exc


def _intervals(start: Any, end: Any, what: str, path: Path) -> np.ndarray:
    """(n, 2) float64 intervals from start and end arrays (s), refused unless finite and ordered."""
    try:
        iv = np.c_[np.atleast_1d(start), np.atleast_1d(end)].astype(np.float64)
    except (TypeError, ValueError) as exc:
        raise NeuralynxError(f"{path}: {what} are not equally long numeric arrays ({exc})") from exc
    if np.any(iv[:, 1] < iv[:, 0]) or not np.all(np.isfinite(iv)):
        raise NeuralynxError(f"{path}: {what} holds an interval that ends before it starts (or NaN)")
    return iv


def read_trials(metadata: str | Path, times: str | Path | None = None) -> Trials:
    """Trials, sides and rests from metadata.mat, runs from times.mat (s); see Trials."""
    metadata = Path(metadata)
    try:
        taskvars = _loadmat(metadata)["metadata"].taskvars
        trial_iv, rest_iv, sequence = taskvars.trial_iv, taskvars.rest_iv, taskvars.sequence
        trial_bounds, rest_bounds = (trial_iv.tstart, trial_iv.tend), (rest_iv.tstart, rest_iv.tend)
    except (KeyError, AttributeError) as exc:
        raise NeuralynxError(f"{metadata}: no metadata.taskvars with trial_iv, rest_iv (tstart, tend) and "
                             f"sequence ({exc})") from exc
    trials = _intervals(*trial_bounds, "metadata.taskvars.trial_iv", metadata)
    side = [str(s) for s in np.atleast_1d(sequence)]
    if len(side) != len(trials) or not set(side) <= {"L", "R"}:
        raise NeuralynxError(f"{metadata}: metadata.taskvars.sequence must give L or R for each of the "
                             f"{len(trials)} trials, got {side}")
    runs = np.zeros((0, 2))
    if times is not None:
        times = Path(times)
        m = _loadmat(times)
        if "run_start" not in m or "run_end" not in m:
            raise NeuralynxError(f"{times}: no run_start / run_end arrays")
        runs = _intervals(m["run_start"], m["run_end"], "run_start / run_end", times)
    return Trials(trials=trials, side=side, rest=_intervals(*rest_bounds, "metadata.taskvars.rest_iv", metadata), runs=runs)


# ---- the folder -----------------------------------------------------------------------------------------
@dataclass
class Recording:
    """A Neuralynx folder read into memory: units and video on the Cheetah clock, keys, trials."""

    folder: Path
    units: Units
    video: Video
    keys: dict[str, Any]
    trials: Trials

    @property
    def cm_per_px(self) -> np.ndarray:
        """(2,) camera x, y cm per pixel (1 / ExpKeys.convFact, which is pixels per cm)."""
        return 1.0 / _key_vector(self.keys, "convFact", 2, self.folder)

    @property
    def task_s(self) -> tuple[float, float]:
        start, end = _key_vector(self.keys, "task", 2, self.folder)
        return float(start), float(end)


def _one(folder: Path, pattern: str, what: str, required: bool = True) -> Path | None:
    found = sorted(folder.glob(pattern))
    if len(found) > 1:
        raise NeuralynxError(f"{folder}: several {what} files match {pattern}: {', '.join(p.name for p in found)}")
    if not found and required:
        raise NeuralynxError(f"{folder}: no {what} file ({pattern})")
    return found[0] if found else None


def read_folder(folder: str | Path) -> Recording:
    """Read a Neuralynx / MClust folder (see the module docstring for what it must hold)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise NeuralynxError(f"{folder} is not a folder")
    video = _one(folder, "*.nvt", "video", required=False) or _one(folder, "*VT1.zip", "zipped video")
    keys_path = _one(folder, "*keys.m", "keys")
    keys = read_keys(keys_path)
    _key_vector(keys, "convFact", 2, keys_path)
    _key_vector(keys, "task", 2, keys_path)
    trials = read_trials(_one(folder, "*metadata.mat", "metadata"), _one(folder, "times.mat", "times", required=False))
    return Recording(folder=folder, units=read_units(folder), video=read_nvt(video), keys=keys, trials=trials)


def to_session(rec: Recording, epoch: str = "task", quality: str = "good", maze: Maze | None = None) -> Session:
    """A spikes-only session of `rec`: epoch 'task' (ExpKeys.task) or 'all' (the whole video), units of
    quality 'good' (.t) or 'all'; times in s from the epoch start; tracking in metres (camera axes: x to the
    right, y down the image, as the keys file's factors), NaN where the tracker lost the rat.

    Trial, run and rest intervals within the epoch go into the attrs (session seconds): `trials_s`,
    `trial_side`, `runs_s`, `rest_s`; the Cheetah time of session 0 s is `neuralynx_t0_s`.
    """
    if epoch not in EPOCHS:
        raise NeuralynxError(f"epoch must be one of {', '.join(EPOCHS)}, got {epoch!r}")
    if quality not in QUALITY_CHOICES:
        raise NeuralynxError(f"quality must be one of {', '.join(QUALITY_CHOICES)}, got {quality!r}")
    v = rec.video
    start, end = rec.task_s if epoch == "task" else (float(v.t_s[0]), float(v.t_s[-1]) + 1e-6)
    frames = (v.t_s >= start) & (v.t_s < end)
    if frames.sum() < 2:
        raise NeuralynxError(f"{rec.folder}: fewer than two video frames in the {epoch} epoch {start:.1f}-{end:.1f} s")
    xy_m = np.c_[v.x_px[frames], v.y_px[frames]] * rec.cm_per_px / 100.0
    units = rec.units if quality == "all" else rec.units.subset(np.array(rec.units.quality) == "good")
    units = units.between(start, end, offset_s=start)

    def within(iv: np.ndarray) -> list[list[float]]:
        keep = (iv[:, 1] > start) & (iv[:, 0] < end)
        return (np.clip(iv[keep], start, end) - start).round(6).tolist()

    tr = rec.trials
    in_epoch = (tr.trials[:, 1] > start) & (tr.trials[:, 0] < end)
    attrs = {
        "source": "neuralynx", "neuralynx_folder": rec.folder.name, "neuralynx_t0_s": start, "epoch": epoch,
        "unit_quality": quality, "video_fs_hz": float(v.header.get("SamplingFrequency", "nan")),
        "cm_per_px": rec.cm_per_px.tolist(), "axes": "camera: x right, y down the image", "y_down": True,
        "trials_s": within(tr.trials), "trial_side": [s for s, k in zip(tr.side, in_epoch) if k],
        "runs_s": within(tr.runs) if len(tr.runs) else [], "rest_s": within(tr.rest),
        **{f"keys_{k}": rec.keys[k] for k in ("species", "behavior", "realTrackDims", "convFact", "task") if k in rec.keys},
    }
    return Session(lfp=None, fs=None, tracking=Tracking(t=v.t_s[frames] - start, xy=xy_m), units=units, maze=maze,
                   attrs=attrs)


def import_neuralynx(folder: str | Path, out: str | Path, maze: Maze | str | Path | None = None, epoch: str = "task",
                     quality: str = "good") -> tuple[Path, dict[str, float]]:
    """Convert a Neuralynx folder to the session file `out` (atomic write); returns its path and the read /
    write times (s). maze: a Maze or a maze JSON path; when None, the folder's maze.json is used if present."""
    folder = Path(folder)
    if maze is None and (folder / "maze.json").exists():
        maze = folder / "maze.json"
    if maze is not None and not isinstance(maze, Maze):
        try:
            maze = Maze.from_json(maze)
        except MazeError as exc:
            raise NeuralynxError(f"{maze}: not a valid maze ({exc})") from exc
    t0 = time.perf_counter()
    rec = read_folder(folder)
    t1 = time.perf_counter()
    path = to_session(rec, epoch, quality, maze).save(out)
    return path, {"read_s": t1 - t0, "write_s": time.perf_counter() - t1}
