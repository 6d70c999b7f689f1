"""NWB import and export: a session -> NWB written by pynwb -> import gives the session back; exports read back."""

import sys
from datetime import datetime, timezone

import numpy as np
import pytest

pynwb = pytest.importorskip("pynwb")
from pynwb.behavior import CompassDirection, Position, SpatialSeries  # noqa: E402
from pynwb.ecephys import LFP, ElectricalSeries  # noqa: E402

from brainslam_ti.recording import nwb  # noqa: E402
from brainslam_ti.cli import main  # noqa: E402
from brainslam_ti.decoders.decodes import Decodes  # noqa: E402
from brainslam_ti.recording.maze import Maze  # noqa: E402
from brainslam_ti.recording.session import Session, SessionWriter, Tracking  # noqa: E402

FS = 1000.0
VOLTS_PER_BIT = 0.195e-6  # an Intan amplifier's step
OFFSET_V = 2e-5
HALF_STEP_UV = VOLTS_PER_BIT * 1e6 / 2 + 1e-4  # the int16 quantisation, plus float32 rounding of ~100 uV
START_S = 12.5
LOCATIONS = ["CA1", "CA1", "dorsal hippocampus", "mPFC", "medial prefrontal cortex", "posterior parietal cortex", "V1"]
GROUPS = ["tt1", "tt1", "tt2", "tt3", "tt3", "tt4", "tt5"]


def original_session() -> tuple[Session, np.ndarray]:
    """7 channels, 2.05 s at 1 kHz of 100 uV noise, and the int16 counts a recording system would store for it
    (VOLTS_PER_BIT per count above OFFSET_V); 25 Hz tracking with a dropout."""
    lfp = np.random.default_rng(3).normal(0, 100, size=(2050, len(LOCATIONS))).astype(np.float32)
    bits = np.round((lfp * 1e-6 - OFFSET_V) / VOLTS_PER_BIT).astype(np.int16)
    t = np.arange(0, 2.05, 0.04)
    xy = np.c_[0.3 + 0.2 * np.cos(t), 0.5 + 0.1 * t]
    xy[5] = np.nan
    return Session(lfp=lfp, fs=FS, tracking=Tracking(t, xy)), bits


def write_nwb(path, bits, tracking, lfp_in_processing=True, timestamps=None, extra_acquisition=False):
    """What a lab's pipeline writes: int16 LFP with conversion/offset, electrodes with groups and locations,
    Position in centimetres and CompassDirection in degrees."""
    f = pynwb.NWBFile(session_description="test rat", identifier="id", session_start_time=datetime(2026, 1, 2, tzinfo=timezone.utc))
    device = f.create_device(name="drive")
    groups = {g: f.create_electrode_group(name=g, description="tetrode", location="brain", device=device) for g in dict.fromkeys(GROUPS)}
    for g, loc in zip(GROUPS, LOCATIONS):
        f.add_electrode(group=groups[g], location=loc)
    region = f.create_electrode_table_region(list(range(len(GROUPS))), "all")
    timing = {"timestamps": timestamps} if timestamps is not None else {"rate": FS, "starting_time": START_S}
    series = ElectricalSeries(name="lfp", data=bits.astype(np.int16), electrodes=region, conversion=VOLTS_PER_BIT,
                              offset=OFFSET_V, **timing)
    if lfp_in_processing:
        container = LFP()
        f.create_processing_module("ecephys", "lfp").add(container)
        container.add_electrical_series(series)
    else:
        f.add_acquisition(series)
    if extra_acquisition:
        f.add_acquisition(ElectricalSeries(name="raw", data=bits.astype(np.int16), electrodes=region, rate=FS))
    behavior = f.create_processing_module("behavior", "tracking")
    behavior.add(Position(spatial_series=SpatialSeries(name="head", data=100 * tracking.xy, timestamps=tracking.t + START_S,
                                                       reference_frame="top-left corner of the arena", unit="cm")))
    heading = np.degrees(np.arctan2(np.gradient(tracking.xy[:, 1]), 1.0))
    behavior.add(CompassDirection(spatial_series=SpatialSeries(name="hd", data=heading, timestamps=tracking.t + START_S,
                                                               reference_frame="east", unit="degrees")))
    with pynwb.NWBHDF5IO(str(path), "w") as io:
        io.write(f)


def test_round_trip_through_nwb(tmp_path, monkeypatch):
    session, bits = original_session()
    write_nwb(tmp_path / "rat.nwb", bits, session.tracking)
    blocks = []
    write_lfp = SessionWriter.write_lfp
    monkeypatch.setattr(SessionWriter, "write_lfp", lambda self, start, block: (blocks.append(len(block)), write_lfp(self, start, block)))
    nwb.import_nwb(tmp_path / "rat.nwb", tmp_path / "s.h5", chunk_rows=300, maze=Maze.default())
    assert blocks == [300] * 6 + [250]  # streamed in blocks of the chunk size
    with Session.load(tmp_path / "s.h5") as s:
        np.testing.assert_allclose(s.lfp[:], session.lfp, atol=HALF_STEP_UV)
        assert s.fs == FS and s.timestamps is None and s.attrs["nwb_start_time_s"] == START_S
        np.testing.assert_allclose(s.tracking.t, session.tracking.t, atol=1e-9)
        np.testing.assert_allclose(s.tracking.xy, session.tracking.xy, atol=1e-12)
        assert s.regions == ["hpc", "hpc", "hpc", "pfc", "pfc", "pc", "V1"]
        assert s.channel_names == [f"{g}:{i}" for i, g in enumerate(GROUPS)]
        assert s.attrs["position_reference_frame"] == "top-left corner of the arena"
        assert s.maze == Maze.default()
        # head direction at the LFP rate: the CompassDirection, interpolated, in radians
        k = 1000  # 1.0 s, a tracking frame
        want = np.arctan2(np.gradient(session.tracking.xy[:, 1]), 1.0)[25]
        assert s.head_direction[k] == pytest.approx(want, abs=1e-9)


def test_timestamps_acquisition_and_selection(tmp_path):
    session, bits = original_session()
    stamps = START_S + np.arange(len(bits)) / FS
    write_nwb(tmp_path / "rat.nwb", bits, session.tracking, lfp_in_processing=False, timestamps=stamps)
    nwb.import_nwb(tmp_path / "rat.nwb", tmp_path / "s.h5", electrodes="pfc,0", chunk_rows=512)
    with Session.load(tmp_path / "s.h5") as s:
        assert s.channel_names == ["tt1:0", "tt3:3", "tt3:4"] and s.regions == ["hpc", "pfc", "pfc"]
        np.testing.assert_allclose(s.lfp[:], session.lfp[:, [0, 3, 4]], atol=HALF_STEP_UV)
        np.testing.assert_allclose(s.timestamps[:], np.arange(len(bits)) / FS, atol=1e-9)
        assert s.fs == pytest.approx(FS)


@pytest.mark.parametrize("args, message", [
    (["--lfp", "nope"], "--lfp 'nope' matches none"),
    (["--electrodes", "amygdala"], "'amygdala' names no region"),
    (["--electrodes", "40"], "row 40 is not recorded"),
    (["--electrodes", "5-2"], "--electrodes '5-2': a range of rows runs from the lower to the higher, e.g. 2-5"),
    (["--position", "tail"], "--position 'tail' matches none"),
])
def test_import_errors_name_the_option(tmp_path, capsys, args, message):
    session, bits = original_session()
    write_nwb(tmp_path / "rat.nwb", bits, session.tracking)
    assert main(["import-nwb", str(tmp_path / "rat.nwb"), "--out", str(tmp_path / "s.h5"), *args]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "s.h5").exists()


def test_several_series_need_a_name_and_none_is_refused(tmp_path):
    session, bits = original_session()
    write_nwb(tmp_path / "two.nwb", bits, session.tracking, lfp_in_processing=False, extra_acquisition=True)
    with pytest.raises(nwb.NwbError, match="several ElectricalSeries.*--lfp"):
        nwb.import_nwb(tmp_path / "two.nwb", tmp_path / "s.h5")
    nwb.import_nwb(tmp_path / "two.nwb", tmp_path / "s.h5", lfp="raw")
    f = pynwb.NWBFile(session_description="empty", identifier="e", session_start_time=datetime(2026, 1, 2, tzinfo=timezone.utc))
    with pynwb.NWBHDF5IO(str(tmp_path / "empty.nwb"), "w") as io:
        io.write(f)
    with pytest.raises(nwb.NwbError, match="no ElectricalSeries"):
        nwb.import_nwb(tmp_path / "empty.nwb", tmp_path / "e.h5")


def test_region_names():
    assert [nwb.region_of(s) for s in ("CA3", "Dentate gyrus", "hippocampus CA1", "PrL", "prefrontal", "PPC", "dca1x", "")] == \
        ["hpc", "hpc", "hpc", "PrL", "pfc", "pc", "dca1x", "unknown"]


def test_export_reads_back(tmp_path):
    session, bits = original_session()
    write_nwb(tmp_path / "rat.nwb", bits, session.tracking)
    nwb.import_nwb(tmp_path / "rat.nwb", tmp_path / "s.h5")
    with Session.load(tmp_path / "s.h5") as imported:
        lfp_uv = imported.lfp[:]
    t = np.arange(0.125, 2.0, 0.125)
    d = Decodes(t=t, x=np.sin(t), y=np.cos(t), speed=0.1 * t, direction=np.full(len(t), 0.5))
    (tmp_path / "map").mkdir()
    d.to_csv(tmp_path / "map" / "decodes.csv")
    traj = np.c_[np.arange(len(t)), t, t, 2 * t, 0.1 * t, 3 * t, 4 * t, np.full((len(t), 4), np.nan)]
    np.savetxt(tmp_path / "map" / "trajectory.csv", traj, delimiter=",", comments="", fmt="%.6f",
               header="step,t,x,y,theta,online_x,online_y,aligned_x,aligned_y,ref_x,ref_y")
    out = tmp_path / "out.nwb"
    assert main(["export-nwb", str(tmp_path / "s.h5"), "--map", str(tmp_path / "map"), "--out", str(out)]) == 0
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
    with pynwb.NWBHDF5IO(str(out), "r") as io:
        f = io.read()
        mod = f.processing["brainslam"]
        decoded = mod["decoded_position"]["decoded"]
        np.testing.assert_allclose(decoded.timestamps[:], t + START_S, atol=1e-6)
        np.testing.assert_allclose(decoded.data[:], np.c_[np.sin(t), np.cos(t)], atol=1e-6)
        np.testing.assert_allclose(mod["decoded_speed"].data[:], 0.1 * t, atol=1e-6)
        np.testing.assert_allclose(mod["decoded_direction"]["decoded_direction"].data[:], 0.5, atol=1e-6)
        np.testing.assert_allclose(mod["slam_trajectory"]["map"].data[:], np.c_[t, 2 * t], atol=1e-6)
        np.testing.assert_allclose(mod["slam_trajectory"]["online"].data[:], np.c_[3 * t, 4 * t], atol=1e-6)
        np.testing.assert_allclose(mod["slam_heading"]["map_theta"].data[:], 0.1 * t, atol=1e-6)
        assert mod["slam_trajectory"]["map"].unit == "meters"
        lfp = f.processing["ecephys"]["LFP"]["lfp"]
        np.testing.assert_array_equal(lfp.data[:], lfp_uv)  # float32 microvolts
        assert lfp.conversion == 1e-6 and lfp.unit == "volts"
        assert lfp.starting_time == START_S and lfp.rate == FS
        assert list(f.electrodes["location"].data[:]) == ["hpc", "hpc", "hpc", "pfc", "pfc", "pc", "V1"]
    # and the export imports again: its tracking, not the decodes or SLAM poses beside it, and no head direction
    nwb.import_nwb(out, tmp_path / "again.h5")
    with Session.load(tmp_path / "again.h5") as s:
        assert s.attrs["nwb_position"] == "processing/behavior/Position/tracking" and "nwb_head_direction" not in s.attrs
        assert s.channel_names == [f"{g}:{i}" for i, g in enumerate(GROUPS)] and s.regions[:3] == ["hpc"] * 3
        np.testing.assert_allclose(s.lfp[:], lfp_uv, rtol=1e-6)
        np.testing.assert_allclose(s.tracking.xy, session.tracking.xy, atol=1e-12)


def test_unreadable_files_and_a_missing_pynwb(tmp_path, capsys, monkeypatch):
    (tmp_path / "notes.nwb").write_text("not hdf5")  # bad data (3), as a truncated NWB file is
    assert main(["import-nwb", str(tmp_path / "notes.nwb"), "--out", str(tmp_path / "s.h5")]) == 3
    assert "not an NWB file" in capsys.readouterr().err
    path = Session(lfp=np.zeros((10, 2), np.float32), fs=10.0).save(tmp_path / "session.h5")
    assert main(["import-nwb", str(path), "--out", str(tmp_path / "s.h5")]) == 3
    assert "is not a readable NWB file" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "pynwb", None)
    assert main(["import-nwb", str(path), "--out", str(tmp_path / "s.h5")]) == 2
    assert 'pip install -e ".[nwb]"' in capsys.readouterr().err
    assert not (tmp_path / "s.h5").exists()


def test_export_into_a_copy_of_the_input(tmp_path, capsys):
    session, bits = original_session()
    write_nwb(tmp_path / "rat.nwb", bits, session.tracking)
    before = (tmp_path / "rat.nwb").read_bytes()
    nwb.import_nwb(tmp_path / "rat.nwb", tmp_path / "s.h5")
    t = np.arange(0.125, 2.0, 0.125)
    (tmp_path / "map").mkdir()
    Decodes(t=t, x=np.sin(t), y=np.cos(t), speed=0.1 * t, direction=np.full(len(t), 0.5)).to_csv(tmp_path / "map" / "decodes.csv")
    traj = np.c_[np.arange(len(t)), t, t, 2 * t, 0.1 * t, 3 * t, 4 * t, np.full((len(t), 4), np.nan)]
    np.savetxt(tmp_path / "map" / "trajectory.csv", traj, delimiter=",", comments="", fmt="%.6f",
               header="step,t,x,y,theta,online_x,online_y,aligned_x,aligned_y,ref_x,ref_y")
    out = tmp_path / "with_slam.nwb"
    argv = ["export-nwb", str(tmp_path / "s.h5"), "--map", str(tmp_path / "map"), "--out", str(out), "--into", str(tmp_path / "rat.nwb")]
    assert main(argv) == 0
    assert (tmp_path / "rat.nwb").read_bytes() == before  # the input is untouched
    with pynwb.NWBHDF5IO(str(out), "r") as io:
        f = io.read()
        assert f.identifier == "id" and f.session_description == "test rat"  # the input's own file, not a new one
        np.testing.assert_array_equal(f.processing["ecephys"]["LFP"]["lfp"].data[:], bits)  # its int16 LFP kept
        decoded = f.processing["brainslam"]["decoded_position"]["decoded"]
        np.testing.assert_allclose(decoded.timestamps[:], t + START_S, atol=1e-6)
        np.testing.assert_allclose(decoded.data[:], np.c_[np.sin(t), np.cos(t)], atol=1e-6)
        np.testing.assert_allclose(f.processing["brainslam"]["slam_trajectory"]["map"].data[:], np.c_[t, 2 * t], atol=1e-6)
    argv[argv.index("--into") + 1] = str(out)
    argv[argv.index("--out") + 1] = str(tmp_path / "twice.nwb")
    assert main(argv) == 2 and "already has a processing module 'brainslam'" in capsys.readouterr().err
    assert not (tmp_path / "twice.nwb").exists()


def test_export_writes_run_and_rest_intervals_that_import_reads_back(tmp_path):
    """A spikes-only session with run and rest intervals (as import-neuralynx writes them): the exported epochs,
    read back by import-nwb, are the same intervals on the imported clock (shifted by its nwb_start_time_s)."""
    from brainslam_ti.recording.session import Units

    runs, rest = [[1.5, 4.0], [9.0, 12.25]], [[4.5, 8.5]]
    t = np.arange(1.0, 14.0, 0.04)
    spikes = np.sort(np.random.default_rng(5).uniform(1.2, 13.5, 300))
    session = Session(lfp=None, fs=None, tracking=Tracking(t, np.c_[0.1 * t, 0.2 + 0.0 * t]), attrs={"runs_s": runs, "rest_s": rest},
                      units=Units(spikes, np.zeros(len(spikes), int), ["u0"], ["good"]))
    session.save(tmp_path / "s.h5")
    (tmp_path / "map").mkdir()
    Decodes(t=t, x=0.1 * t, y=0.2 + 0 * t, speed=np.full(len(t), 0.1), direction=np.zeros(len(t))).to_csv(tmp_path / "map" / "decodes.csv")
    traj = np.c_[np.arange(len(t)), t, 0.1 * t, 0.2 + 0 * t, 0 * t, 0.1 * t, 0.2 + 0 * t, np.full((len(t), 4), np.nan)]
    np.savetxt(tmp_path / "map" / "trajectory.csv", traj, delimiter=",", comments="", fmt="%.6f",
               header="step,t,x,y,theta,online_x,online_y,aligned_x,aligned_y,ref_x,ref_y")
    assert main(["export-nwb", str(tmp_path / "s.h5"), "--map", str(tmp_path / "map"), "--out", str(tmp_path / "o.nwb")]) == 0
    nwb.import_nwb(tmp_path / "o.nwb", tmp_path / "back.h5")
    with Session.load(tmp_path / "back.h5") as back:
        shift = back.attrs["nwb_start_time_s"]
        assert shift == pytest.approx(1.0)  # the imported clock starts at the first tracking frame
        np.testing.assert_allclose(np.asarray(back.attrs["runs_s"]) + shift, runs, atol=1e-9)
        np.testing.assert_allclose(np.asarray(back.attrs["rest_s"]) + shift, rest, atol=1e-9)
        np.testing.assert_allclose(back.units.times_s + shift, spikes, atol=1e-9)
