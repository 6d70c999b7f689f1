"""NWB export of a map run (the optional `nwb` extra; pynwb is imported inside the function).

`export_nwb` writes a session with a map run's decodes and SLAM trajectory as SpatialSeries into a new NWB file
(or into a copy of an existing one).
"""

from __future__ import annotations

import shutil
import uuid
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from ..runtime.atomic import atomic_path, check_interrupted
from ..decoders.decodes import Decodes
from ..recording.nwb import CHUNK_ROWS, EXPORT_MODULE, NwbDataError, NwbError, check_readable, require_pynwb
from ..recording.session import Session

#: Rows per HDF5 chunk of an exported series (divides CHUNK_ROWS): 4,096 x 128 channels is 2 MiB.
HDF5_CHUNK_ROWS = 1 << 12


def _row_blocks(array: Any, shift: float = 0.0):
    """An (N, ...) array-like (e.g. a lazy h5py dataset) plus `shift` as an hdmf chunk iterator that reads
    CHUNK_ROWS rows at a time and writes HDF5 chunks of HDF5_CHUNK_ROWS rows."""
    from hdmf.data_utils import GenericDataChunkIterator

    class RowBlocks(GenericDataChunkIterator):
        def _get_data(self, selection: tuple) -> np.ndarray:
            check_interrupted()  # hdmf writes the series in one call: its blocks are the safe points
            return np.asarray(array[selection[0]])[(slice(None),) + tuple(selection[1:])] + shift

        def _get_maxshape(self) -> tuple:
            return tuple(array.shape)

        def _get_dtype(self) -> np.dtype:
            return np.dtype(array.dtype)

    n, rest = array.shape[0], tuple(array.shape[1:])
    return RowBlocks(buffer_shape=(min(CHUNK_ROWS, n),) + rest, chunk_shape=(min(HDF5_CHUNK_ROWS, n),) + rest,
                     display_progress=False)


def _csv_columns(path: Path, required: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Columns of a CSV with a header row, by name; refuses a file missing one of `required`."""
    if not path.exists():
        raise NwbError(f"{path} does not exist (written by brainslam-ti map)")
    header = path.read_text().split("\n", 1)[0].strip().split(",")
    missing = [c for c in required if c not in header]
    if missing:
        raise NwbDataError(f"{path} lacks column(s) {', '.join(missing)}")
    table = np.genfromtxt(path, delimiter=",", skip_header=1, ndmin=2)
    return {name: table[:, i] for i, name in enumerate(header)}


def _check_series(path: Path, columns: dict[str, np.ndarray], finite: tuple[str, ...]) -> None:
    """NwbDataError naming `path` unless the `finite` columns hold numbers only and t strictly increases (an NWB
    reader takes timestamps as sorted; a file with NaN or unordered ones is invalid)."""
    for name in finite:
        bad = np.flatnonzero(~np.isfinite(columns[name]))
        if bad.size:
            raise NwbDataError(f"{path}: column {name} holds NaN, inf or text at row {int(bad[0]) + 1}")
    t = columns["t"]
    step = np.flatnonzero(np.diff(t) <= 0)
    if step.size:
        i = int(step[0]) + 1
        raise NwbDataError(f"{path}: t must be strictly increasing; row {i + 1} has t = {t[i]:g} s after {t[i - 1]:g} s")


#: Session attributes of intervals (s) written as NWB epochs, with their tag (`recording.nwb` reads them back).
EPOCH_TAGS = {"runs_s": "run", "rest_s": "rest"}


def _session_nwbfile(pynwb, session: Session, t0: float, frame: str, lfp: bool):
    """A new NWBFile of the session: its LFP (unless lfp=False or it has none), tracking, run and rest intervals
    (EPOCH_TAGS, as the epochs table) and units, times shifted by t0 (s) onto the NWB clock; `frame` describes
    the spatial reference frame."""
    from pynwb.behavior import Position, SpatialSeries
    from pynwb.ecephys import LFP, ElectricalSeries

    start = session.attrs.get("nwb_session_start_time")
    nwbfile = pynwb.NWBFile(
        session_description=str(session.attrs.get("nwb_session_description", f"brainslam-ti session {session.path}")),
        identifier=str(uuid.uuid4()),
        session_start_time=datetime.fromisoformat(start) if start else datetime.now(timezone.utc),
    )
    if lfp and session.has_lfp:
        device = nwbfile.create_device(name="brainslam-ti", description="channels of the session file")
        groups = {r: nwbfile.create_electrode_group(name=r, description=f"{r} channels", location=r, device=device)
                  for r in dict.fromkeys(session.regions)}
        nwbfile.add_electrode_column(name="channel_name", description="channel name in the session file")
        for name, region in zip(session.channel_names, session.regions):
            nwbfile.add_electrode(group=groups[region], location=region, channel_name=name)
        region = nwbfile.create_electrode_table_region(list(range(session.n_channels)), "all channels")
        timing = ({"timestamps": _row_blocks(session.timestamps, t0)} if session.timestamps is not None
                  else {"rate": float(session.fs), "starting_time": t0})
        series = ElectricalSeries(name="lfp", data=_row_blocks(session.lfp), electrodes=region, conversion=1e-6,
                                  description="LFP in microvolts (data * conversion gives volts)", **timing)
        container = LFP()
        nwbfile.create_processing_module("ecephys", "LFP from brainslam-ti").add(container)
        container.add_electrical_series(series)  # once the container is in the file, beside the electrodes table
    if session.tracking is not None:
        behavior = nwbfile.create_processing_module("behavior", "tracking from brainslam-ti")
        behavior.add(Position(name="Position", spatial_series=SpatialSeries(
            name="tracking", data=session.tracking.xy, timestamps=session.tracking.t + t0, reference_frame=frame,
            unit="meters", description="raw head position; NaN rows are tracker dropouts")))
    epochs = [(a + t0, b + t0, tag) for attr, tag in EPOCH_TAGS.items()
              for a, b in np.asarray(session.attrs.get(attr, []), dtype=np.float64).reshape(-1, 2)]
    for start, stop, tag in sorted(epochs):
        nwbfile.add_epoch(start_time=start, stop_time=stop, tags=[tag])
    if session.units is not None:
        nwbfile.add_unit_column(name="unit_name", description="unit name in the session file")
        nwbfile.add_unit_column(name="quality", description="unit quality label in the session file")
        for i, (name, label) in enumerate(zip(session.units.names, session.units.quality)):
            nwbfile.add_unit(spike_times=session.units.times_s[session.units.unit == i] + t0, unit_name=name, quality=label)
    return nwbfile


def export_nwb(session: Session, map_dir: str | Path, out: str | Path, lfp: bool = True,
               into: str | Path | None = None) -> Path:
    """Write NWB file `out` (atomically) holding, in processing/brainslam, the map run's decodes
    (map_dir/decodes.csv) and SLAM trajectory (map_dir/trajectory.csv) as SpatialSeries in metres and radians.
    With `into` (an NWB file, e.g. the one the session was imported from), `out` is a copy of it with that module
    added; else a new file that also holds the session's LFP as an ElectricalSeries (processing/ecephys/LFP,
    float32 microvolts streamed in row blocks, conversion 1e-6 to volts) unless lfp=False or the session has
    none, its tracking in processing/behavior, its runs_s and rest_s as epochs tagged run and rest (so that
    `--test-runs` and the running scores work on the file read back) and its units as the Units table
    (unit_name and quality columns). Times are on the NWB clock of an imported session (the session's times plus its
    nwb_start_time_s)."""
    pynwb = require_pynwb()
    from pynwb.behavior import CompassDirection, Position, SpatialSeries

    map_dir = Path(map_dir)
    if not (map_dir / "decodes.csv").exists():
        raise NwbError(f"{map_dir / 'decodes.csv'} does not exist (written by brainslam-ti map)")
    decodes = Decodes.from_csv(map_dir / "decodes.csv")
    traj = _csv_columns(map_dir / "trajectory.csv", ("t", "x", "y", "theta", "online_x", "online_y"))
    _check_series(map_dir / "trajectory.csv", traj, ("t", "x", "y", "theta", "online_x", "online_y"))
    t0 = float(session.attrs.get("nwb_start_time_s", 0.0))
    frame = "session frame of brainslam-ti: x east, y north, metres; angles counter-clockwise from +x"

    def add_module(nwbfile) -> None:
        if EXPORT_MODULE in nwbfile.processing:
            raise NwbError(f"{into} already has a processing module 'brainslam' (an earlier export); copy the original")
        module = nwbfile.create_processing_module(EXPORT_MODULE, f"brainslam-ti decodes and SLAM trajectory from {map_dir}")

        def spatial(name: str, t: np.ndarray, values: np.ndarray, unit: str, description: str) -> SpatialSeries:
            return SpatialSeries(name=name, data=values, timestamps=t + t0, reference_frame=frame, unit=unit, description=description)

        module.add(Position(name="decoded_position", spatial_series=spatial(
            "decoded", decodes.t, np.c_[decodes.x, decodes.y], "meters", "decoded position")))
        module.add(CompassDirection(name="decoded_direction", spatial_series=spatial(
            "decoded_direction", decodes.t, decodes.direction, "radians", "decoded travel direction")))
        module.add(pynwb.TimeSeries(name="decoded_speed", data=decodes.speed, timestamps=decodes.t + t0, unit="m/s",
                                    description="decoded running speed"))
        module.add(Position(name="slam_trajectory", spatial_series=[
            spatial("map", traj["t"], np.c_[traj["x"], traj["y"]], "meters", "SLAM final map pose"),
            spatial("online", traj["t"], np.c_[traj["online_x"], traj["online_y"]], "meters", "SLAM online pose")]))
        module.add(CompassDirection(name="slam_heading", spatial_series=spatial(
            "map_theta", traj["t"], traj["theta"], "radians", "SLAM final map heading")))

    if into is not None:
        with atomic_path(out, suffix=".nwb") as tmp:
            shutil.copyfile(check_readable(Path(into)), tmp)
            with pynwb.NWBHDF5IO(str(tmp), "a") as io:
                nwbfile = io.read()
                add_module(nwbfile)
                io.write(nwbfile)
        return Path(out)
    nwbfile = _session_nwbfile(pynwb, session, t0, frame, lfp)
    add_module(nwbfile)
    with atomic_path(out, suffix=".nwb") as tmp, pynwb.NWBHDF5IO(str(tmp), "w") as io:
        io.write(nwbfile)
    return Path(out)
