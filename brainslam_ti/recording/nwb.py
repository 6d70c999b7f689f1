"""NWB import (the optional `nwb` extra: `pip install -e ".[nwb]"`; pynwb is imported inside the functions).

`import_nwb` turns an NWB file's LFP (an ElectricalSeries under processing/ecephys/LFP or acquisition),
electrodes, Position, CompassDirection and Units table into a session file, streaming the LFP in row blocks.
Times are shifted so the session starts at 0 s at the LFP's first sample (NWB time 0 for a file with units and
no LFP); the shift is kept as the `nwb_start_time_s` attribute. The export of a map run is
`brainslam_ti.outputs.nwb`.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ..geometry import phase_angle
from .maze import Maze
from .session import Session, SessionError, SessionWriter, Tracking, Units, check_increasing

#: Region of a brain location: short names matched as whole words, long ones as word beginnings.
REGION_WORDS = {
    "hpc": ("hpc", "ca1", "ca2", "ca3", "dg", "dentate", "hippocamp", "subicul"),
    "pfc": ("pfc", "mpfc", "prefrontal", "prelimbic", "infralimbic"),
    "pc": ("pc", "ppc", "parietal"),
}
#: Metres per unit of a SpatialSeries unit string (lower case).
LENGTH_UNITS = {
    **dict.fromkeys(("m", "meter", "meters", "metre", "metres"), 1.0),
    **dict.fromkeys(("cm", "centimeter", "centimeters", "centimetre", "centimetres"), 0.01),
    **dict.fromkeys(("mm", "millimeter", "millimeters", "millimetre", "millimetres"), 0.001),
}
#: Radians per unit of a CompassDirection unit string (lower case).
ANGLE_UNITS = {**dict.fromkeys(("rad", "radian", "radians"), 1.0), **dict.fromkeys(("deg", "degree", "degrees"), math.pi / 180)}
#: Rows of LFP read, converted and written at a time: 65,536 x 128 channels is 32 MiB of float32.
CHUNK_ROWS = 1 << 16


class NwbError(ValueError):
    """An NWB file or option that cannot be imported or exported; the message names the object."""


def require_pynwb():
    try:
        import pynwb
    except ImportError as exc:
        raise NwbError('NWB support needs pynwb: pip install -e ".[nwb]"') from exc
    return pynwb


def region_of(location: str) -> str:
    """Session region (hpc, pfc, pc) of an electrode location such as 'CA1' or 'medial prefrontal cortex';
    other locations keep their own name ('unknown' when empty)."""
    words = re.findall(r"[a-z0-9]+", location.lower())
    for region, keys in REGION_WORDS.items():
        if any(w == k or (len(k) > 4 and w.startswith(k)) for w in words for k in keys):
            return region
    return location.strip() or "unknown"


def _objects(nwbfile) -> dict[str, Any]:
    """Every data object of acquisition and processing, by path ('acquisition/NAME', 'processing/MOD/NAME')."""
    found = {f"acquisition/{name}": obj for name, obj in nwbfile.acquisition.items()}
    for mod_name, module in nwbfile.processing.items():
        found.update({f"processing/{mod_name}/{name}": obj for name, obj in module.data_interfaces.items()})
    return found


def _series_of(nwbfile, container_type, series_type, attr: str) -> dict[str, Any]:
    """Series of `series_type` held directly or in containers of `container_type` (e.g. LFP, Position), by path."""
    out = {}
    for path, obj in _objects(nwbfile).items():
        if isinstance(obj, container_type):
            out.update({f"{path}/{name}": s for name, s in getattr(obj, attr).items()})
        elif isinstance(obj, series_type):
            out[path] = obj
    return out


def _pick(candidates: dict[str, Any], name: str | None, what: str, option: str, nwb_path: Path) -> tuple[str, Any] | None:
    """The candidate whose path or last component is `name`; without a name the only one (None if there is none)."""
    if name is not None:
        hits = [p for p in candidates if p == name or p.rsplit("/", 1)[-1] == name]
        if len(hits) != 1:
            known = ", ".join(candidates) or "none"
            why = "matches several" if hits else "matches none"
            raise NwbError(f"{nwb_path}: {option} {name!r} {why} of the {what}s in the file ({known})")
        return hits[0], candidates[hits[0]]
    if not candidates:
        return None
    if len(candidates) > 1:
        raise NwbError(f"{nwb_path}: several {what}s ({', '.join(candidates)}); choose one with {option} NAME")
    return next(iter(candidates.items()))


def _times(series) -> np.ndarray:
    """(M,) sample times of a (small) TimeSeries, s."""
    if series.timestamps is not None:
        return np.asarray(series.timestamps[:], dtype=np.float64)
    return (series.starting_time or 0.0) + np.arange(len(series.data)) / float(series.rate)


def _values(series, units: dict[str, float], what: str) -> np.ndarray:
    """Data of a SpatialSeries in SI (m or rad): data * conversion + offset, times the unit's SI factor."""
    unit = str(series.unit).strip().lower()
    if unit not in units:
        raise NwbError(f"{what} '{series.name}' has unit {series.unit!r}; known units: {', '.join(units)}")
    data = np.asarray(series.data[:], dtype=np.float64)
    return (data * series.conversion + getattr(series, "offset", 0.0)) * units[unit]


def _select(spec: str | None, locations: list[str], regions: list[str], rows: np.ndarray, nwb_path: Path) -> np.ndarray:
    """Columns of the series chosen by `spec`: comma-separated electrode-table rows ('0-15,32') and/or region or
    location names ('hpc', 'CA1'); all columns without a spec."""
    if spec is None:
        return np.arange(len(rows))
    chosen: list[int] = []
    for item in (s.strip() for s in spec.split(",") if s.strip()):
        span = re.fullmatch(r"(\d+)(?:-(\d+))?", item)
        if span:
            lo, hi = int(span[1]), int(span[2] or span[1])
            for row in range(lo, hi + 1):
                where = np.flatnonzero(rows == row)
                if not len(where):
                    raise NwbError(f"{nwb_path}: --electrodes row {row} is not recorded by this series "
                                   f"(rows {rows.min()}-{rows.max()})")
                chosen.append(int(where[0]))
        else:
            hits = [i for i, (loc, reg) in enumerate(zip(locations, regions)) if item.lower() in (loc.lower(), reg.lower())]
            if not hits:
                raise NwbError(f"{nwb_path}: --electrodes {item!r} names no region or location of this series "
                               f"(regions {', '.join(sorted(set(regions)))})")
            chosen.extend(hits)
    return np.array(sorted(set(chosen)), dtype=np.int64)


def _electrodes(series, cols_spec: str | None, nwb_path: Path) -> tuple[np.ndarray, list[str], list[str], list[str]]:
    """Chosen columns, their channel names (a channel_name or label column, else 'group:id'), regions and locations."""
    n_cols = series.data.shape[1]
    if series.electrodes is None:
        rows = np.arange(n_cols)
        names, locations = [f"ch{i:02d}" for i in rows], ["unknown"] * n_cols
    else:
        table = series.electrodes.table
        rows = np.asarray(series.electrodes.data[:], dtype=np.int64)
        ids = np.asarray(table.id[:])[rows]
        columns = table.colnames
        group = list(table["group"].data[:]) if "group" in columns else [None] * len(table)
        groups = [g.name if g is not None else "ch" for g in group]
        group_loc = [g.location if g is not None else "" for g in group]
        loc = list(table["location"].data[:]) if "location" in columns else group_loc
        locations = [str(loc[r] or group_loc[r]) for r in rows]
        label = next((c for c in ("channel_name", "label") if c in columns), None)
        names = ([str(table[label].data[r]) for r in rows] if label else [f"{groups[r]}:{i}" for r, i in zip(rows, ids)])
    if len(rows) != n_cols:
        raise NwbError(f"{nwb_path}: ElectricalSeries '{series.name}' has {n_cols} columns but {len(rows)} electrodes")
    regions = [region_of(loc) for loc in locations]
    cols = _select(cols_spec, locations, regions, rows, nwb_path)
    return cols, [names[c] for c in cols], [regions[c] for c in cols], [locations[c] for c in cols]


def _lfp_timing(series, name: str) -> tuple[float, float]:
    """(t0 s, fs Hz) of an ElectricalSeries: its first timestamp and median rate, else starting_time and rate."""
    timestamps = series.timestamps
    if timestamps is None:
        return float(series.starting_time or 0.0), float(series.rate)
    check_increasing(timestamps, f"{name}/timestamps")
    head = np.asarray(timestamps[: min(len(timestamps), 100_000)], dtype=np.float64)
    return float(head[0]), float(1.0 / np.median(np.diff(head)))


def _behaviour(nwbfile, position: str | None, t0: float, nwb_path: Path) -> tuple[Tracking | None, tuple | None, dict]:
    """Tracking from the Position SpatialSeries, (t s, unwrapped rad) of the first CompassDirection's finite
    frames, and attributes naming them; times on the session clock (NWB time - t0)."""
    from pynwb.behavior import CompassDirection, Position, SpatialSeries

    tracking, heading, attrs = None, None, {}
    picked = _pick(_series_of(nwbfile, Position, SpatialSeries, "spatial_series"), position, "position SpatialSeries",
                   "--position", nwb_path)
    if picked is not None:
        path, spatial = picked
        xy = _values(spatial, LENGTH_UNITS, "SpatialSeries")
        if xy.ndim != 2 or xy.shape[1] < 2:
            raise NwbError(f"{nwb_path}: SpatialSeries {path} needs x and y columns, got shape {xy.shape}")
        tracking = Tracking(_times(spatial) - t0, xy[:, :2])
        attrs.update(nwb_position=path, position_reference_frame=str(spatial.reference_frame or ""))
    compass = _series_of(nwbfile, CompassDirection, (), "spatial_series")
    if compass:
        path, series = next(iter(compass.items()))
        angle = _values(series, ANGLE_UNITS, "CompassDirection series").reshape(len(series.data), -1)[:, 0]
        known = np.isfinite(angle)
        if known.any():
            heading = ((_times(series) - t0)[known], np.unwrap(angle[known]))
            attrs["nwb_head_direction"] = path
    return tracking, heading, attrs


#: Quality label of an NWB unit when the Units table has no 'quality' column.
UNKNOWN_QUALITY = "unknown"


def _units(nwbfile, t0: float, nwb_path: Path) -> Units | None:
    """The NWB Units table as Units (spike times - t0, s), or None when the file has none. Unit names come from a
    'unit_name', 'name' or 'label' column, else 'unit<id>'; quality labels from a 'quality' column, else
    UNKNOWN_QUALITY."""
    table = nwbfile.units
    if table is None or len(table) == 0:
        return None
    columns = table.colnames
    if "spike_times" not in columns:
        raise NwbError(f"{nwb_path}: the Units table has no spike_times column")
    flat = np.asarray(table["spike_times"].target.data[:], dtype=np.float64)
    ends = np.asarray(table["spike_times"].data[:], dtype=np.int64)
    trains = [flat[a:b] - t0 for a, b in zip(np.r_[0, ends[:-1]], ends)]
    label = next((c for c in ("unit_name", "name", "label") if c in columns), None)
    ids = np.asarray(table.id[:])
    names = [str(v) for v in table[label].data[:]] if label else [f"unit{i}" for i in ids]
    quality = [str(v) for v in table["quality"].data[:]] if "quality" in columns else [UNKNOWN_QUALITY] * len(ids)
    try:
        return Units.from_trains(trains, names, quality)
    except SessionError as exc:
        raise NwbError(f"{nwb_path}: Units table: {exc}") from exc


def import_nwb(nwb_path: str | Path, out: str | Path, lfp: str | None = None, position: str | None = None,
               electrodes: str | None = None, maze: Maze | None = None, chunk_rows: int = CHUNK_ROWS) -> Path:
    """Write the session file `out` from an NWB file; returns its path.

    lfp / position: name (or path) of the ElectricalSeries / SpatialSeries when the file has several
    (LFP under processing is preferred to acquisition). electrodes: rows and/or regions to keep (see `_select`).
    maze: skeleton stored in the session. chunk_rows: LFP rows per block (bounds memory). The first
    CompassDirection series, if any, becomes Data/Theta (head direction at the LFP rate, rad, interpolated
    over its NaN frames). A Units table becomes Units/ (see `_units`); a file with units and no
    ElectricalSeries gives a spikes-only session (no Data/LFP, times on the NWB clock).
    """
    pynwb = require_pynwb()
    from pynwb.ecephys import LFP, ElectricalSeries

    nwb_path = check_readable(Path(nwb_path))
    with pynwb.NWBHDF5IO(str(nwb_path), "r") as io:
        try:
            nwbfile = io.read()
        except Exception as exc:
            raise NwbError(f"{nwb_path} is not a readable NWB file ({exc})") from exc
        every = _series_of(nwbfile, LFP, ElectricalSeries, "electrical_series")
        preferred = {p: s for p, s in every.items() if p.startswith("processing/")} or every
        picked = _pick(every if lfp is not None else preferred, lfp, "ElectricalSeries", "--lfp", nwb_path)
        if picked is None:
            if nwbfile.units is None or len(nwbfile.units) == 0:
                raise NwbError(f"{nwb_path} holds no ElectricalSeries (looked in acquisition and processing, e.g. "
                               "processing/ecephys/LFP) and no Units table; nothing to import")
            return _import_units_only(nwbfile, nwb_path, out, position, maze)
        lfp_path, series = picked
        data = series.data
        if data.ndim != 2 or data.shape[0] < 2:
            raise NwbError(f"{nwb_path}: ElectricalSeries {lfp_path} must be (samples, channels), got shape {data.shape}")
        cols, names, regions, locations = _electrodes(series, electrodes, nwb_path)
        scale = np.full(len(cols), 1e6 * series.conversion)  # to microvolts
        if getattr(series, "channel_conversion", None) is not None:
            scale *= np.asarray(series.channel_conversion[:], dtype=np.float64)[cols]
        offset_uv = 1e6 * getattr(series, "offset", 0.0)
        t0, fs = _lfp_timing(series, f"{nwb_path}: {lfp_path}")
        tracking, heading, attrs = _behaviour(nwbfile, position, t0, nwb_path)
        attrs.update(source="nwb", nwb_file=nwb_path.name, nwb_lfp=lfp_path, nwb_start_time_s=t0,
                     nwb_session_start_time=nwbfile.session_start_time.isoformat(),
                     nwb_session_description=nwbfile.session_description, electrode_locations=locations)
        n = data.shape[0]
        with SessionWriter(out, n, fs, names, regions, maze, attrs, tracking, _units(nwbfile, t0, nwb_path)) as writer:
            for start in range(0, n, chunk_rows):
                block = np.asarray(data[start : start + chunk_rows])[:, cols].astype(np.float64)
                writer.write_lfp(start, block * scale + offset_uv)
                rows = {}
                if series.timestamps is not None:
                    rows["data/timestamps"] = np.asarray(series.timestamps[start : start + chunk_rows], dtype=np.float64) - t0
                if heading is not None:
                    t = rows.get("data/timestamps", np.arange(start, start + len(block)) / fs)
                    rows["data/head_direction"] = phase_angle(np.interp(t, *heading))
                if rows:
                    writer.write_rows(start, rows)
            return writer.finish()


def _import_units_only(nwbfile, nwb_path: Path, out: str | Path, position: str | None, maze: Maze | None) -> Path:
    """A spikes-only session (Units/, Tracking/, no LFP) of an NWB file without an ElectricalSeries."""
    tracking, _, attrs = _behaviour(nwbfile, position, 0.0, nwb_path)
    attrs.update(source="nwb", nwb_file=nwb_path.name, nwb_start_time_s=0.0,
                 nwb_session_start_time=nwbfile.session_start_time.isoformat(),
                 nwb_session_description=nwbfile.session_description)
    session = Session(lfp=None, fs=None, tracking=tracking, units=_units(nwbfile, 0.0, nwb_path), maze=maze, attrs=attrs)
    return session.save(out)


def check_readable(nwb_path: Path) -> Path:
    """nwb_path, or NwbError unless it exists and is HDF5."""
    if not nwb_path.exists():
        raise NwbError(f"NWB file {nwb_path} does not exist")
    if not h5py.is_hdf5(nwb_path):
        raise NwbError(f"{nwb_path} is not an NWB file (not HDF5)")
    return nwb_path
