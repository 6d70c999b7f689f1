"""Sorted units in the session file, and the Neuralynx / MClust readers on the real rat R042 (data/R042)."""

from __future__ import annotations

import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

from brainslam_ti.recording.maze import Maze
from brainslam_ti.recording.neuralynx import (NLX_HEADER_BYTES, NVT_RECORD, NeuralynxError, read_folder, read_keys, read_mclust_t,
                                              read_nvt, read_trials, to_session)
from brainslam_ti.recording.session import Session, SessionError, Tracking, Units


def _units() -> Units:
    return Units.from_trains([np.array([0.5, 1.0, 3.0]), np.array([0.2, 1.0]), np.zeros(0)],
                             ["TT1_1", "TT2_1", "TT2_2"], ["good", "poor", "good"])


def test_units_merge_sorted_and_index_their_trains():
    u = _units()
    np.testing.assert_array_equal(u.times_s, [0.2, 0.5, 1.0, 1.0, 3.0])
    np.testing.assert_array_equal(u.unit, [1, 0, 0, 1, 0])
    assert u.n_units == 3 and u.n_spikes == 5
    np.testing.assert_array_equal(u.counts(), [3, 2, 0])
    good = u.subset(np.array(u.quality) == "good")
    assert good.names == ["TT1_1", "TT2_2"]
    np.testing.assert_array_equal(good.times_s, [0.5, 1.0, 3.0])
    np.testing.assert_array_equal(good.unit, [0, 0, 0])
    late = u.between(0.4, 3.0, offset_s=0.4)
    np.testing.assert_allclose(late.times_s, [0.1, 0.6, 0.6])


@pytest.mark.parametrize("kwargs, match", [
    ({"times_s": [1.0, 0.5], "unit": [0, 0]}, "sorted"),
    ({"times_s": [0.5, np.nan], "unit": [0, 0]}, "NaN"),
    ({"times_s": [0.5], "unit": [3]}, "indices"),
    ({"times_s": [0.5], "unit": [0.0]}, "integer"),
    ({"times_s": [0.5, 1.0], "unit": [0]}, "equal length"),
])
def test_units_refuse_malformed_arrays(kwargs, match):
    with pytest.raises(SessionError, match=match):
        Units(names=["a"], quality=["good"], **kwargs)


def test_units_refuse_mismatched_labels():
    with pytest.raises(SessionError, match="quality has 1 labels for 2"):
        Units(times_s=[], unit=[], names=["a", "b"], quality=["good"])
    with pytest.raises(SessionError, match="unique"):
        Units(times_s=[], unit=[], names=["a", "a"], quality=["good", "good"])


def test_spikes_only_session_round_trips_and_refuses_lfp_work(tmp_path):
    tracking = Tracking(t=np.arange(8) * 0.5, xy=np.c_[np.arange(8) * 0.1, np.full(8, np.nan)])
    session = Session(lfp=None, fs=None, units=_units(), tracking=tracking, attrs={"source": "test"})
    assert session.n_samples == 0 and session.duration_s == 3.5
    path = session.save(tmp_path / "s.h5")
    with Session.load(path) as loaded:
        assert loaded.lfp is None and loaded.fs is None and "Data/LFP" in loaded.missing
        np.testing.assert_array_equal(loaded.units.times_s, session.units.times_s)
        np.testing.assert_array_equal(loaded.units.unit, session.units.unit)
        assert loaded.units.names == session.units.names and loaded.units.quality == session.units.quality
        np.testing.assert_array_equal(loaded.tracking.xy, tracking.xy)
        summary = loaded.summary()["units"]
        assert summary["n_units"] == 3 and summary["by_quality"] == {"good": 2, "poor": 1} and summary["n_spikes"] == 5
        with pytest.raises(SessionError, match="needs the LFP.*no Data/LFP"):
            loaded.require_lfp("features")
    with pytest.raises(SessionError, match="must hold Units"):
        Session(lfp=None, fs=None, tracking=tracking)
    with pytest.raises(SessionError, match="Data/Pos are per LFP sample"):
        Session(lfp=None, fs=None, units=_units(), pos=np.zeros((4, 2)))


def test_lfp_session_keeps_its_units(tmp_path):
    session = Session(lfp=np.zeros((100, 2), np.float32), fs=100.0, units=_units())
    with Session.load(session.save(tmp_path / "s.h5")) as loaded:
        assert loaded.units.names == ["TT1_1", "TT2_1", "TT2_2"] and loaded.lfp.shape == (100, 2)


def test_features_name_the_missing_lfp(tmp_path):
    from brainslam_ti.features.compute import compute_features

    path = Session(lfp=None, fs=None, units=_units()).save(tmp_path / "spikes.h5")
    with pytest.raises(SessionError, match="LFP features.*no Data/LFP"):
        compute_features(path, progress=False)


# ---- the real rat R042 -----------------------------------------------------------------------------------
R042 = Path(__file__).resolve().parents[1] / "data" / "R042"


@pytest.fixture(scope="module")
def r042():
    return read_folder(R042)


def test_r042_units_match_the_lab_summary(r042):
    from scipy.io import loadmat

    units = r042.units
    assert units.n_units == 107 and units.quality.count("good") == 67 and units.quality.count("poor") == 40
    good = units.subset(np.array(units.quality) == "good")
    assert good.n_spikes == 109_980
    summary = loadmat(R042 / "Spike.mat", squeeze_me=True, struct_as_record=False)["S"]
    for label, times in zip(summary.label, summary.t):
        name = str(label).removeprefix("R042-2013-08-18-").removesuffix(".t")
        np.testing.assert_allclose(good.times_s[good.unit == good.names.index(name)], times, atol=1e-9)


def test_r042_video_keys_and_trials(r042):
    video = r042.video
    assert video.n_frames == 131_898
    assert video.t_s[-1] - video.t_s[0] == pytest.approx(4437, abs=1)
    assert video.header["SamplingFrequency"] == "29.97"
    assert 0.005 < np.mean(np.isnan(video.x_px)) < 0.05  # lost frames (x = y = 0 in the file) became NaN
    assert np.nanmax(video.x_px) < 720 and np.nanmax(video.y_px) < 480  # within the 720 x 480 image
    assert r042.task_s == pytest.approx((3238.67853, 5645.16153))
    np.testing.assert_allclose(r042.cm_per_px, [1 / 2.9176, 1 / 2.3794])
    assert r042.keys["realTrackDims"] == [139.0, 185.0] and r042.keys["experimenter"] == ["MvdM", "aacarey"]
    tr = r042.trials
    assert len(tr.trials) == len(tr.runs) == 18 and tr.side.count("L") == tr.side.count("R") == 9
    assert np.all((tr.trials[:, 0] > 3238.6) & (tr.trials[:, 1] < 5645.2))
    # each run (times.mat) starts inside its trial (metadata.mat)
    assert np.all((tr.runs[:, 0] >= tr.trials[:, 0]) & (tr.runs[:, 0] < tr.trials[:, 1]))


def test_r042_session_in_metres_on_the_track(r042):
    session = to_session(r042, epoch="task", quality="all", maze=Maze.from_json(R042 / "maze.json"))
    assert session.attrs["neuralynx_t0_s"] == pytest.approx(3238.67853)
    assert session.duration_s == pytest.approx(5645.16153 - 3238.67853, abs=0.1)
    assert session.units.n_units == 107 and session.units.times_s.min() >= 0
    assert len(session.attrs["trials_s"]) == 18 and session.attrs["trial_side"][0] == "L"
    t, xy = session.tracking.t, session.tracking.xy
    in_run = np.zeros(len(t), dtype=bool)
    for a, b in session.attrs["runs_s"]:
        in_run |= (t >= a) & (t < b)
    running = xy[in_run & np.all(np.isfinite(xy), axis=1)]
    extent = np.percentile(running, 99, axis=0) - np.percentile(running, 1, axis=0)
    assert extent == pytest.approx([1.39, 1.85], abs=0.06)  # the keys file's track size (x, y), in metres
    d = session.maze.project(running).distance
    assert np.median(d) < 0.03 and np.mean(d < 0.10) > 0.9


def test_import_neuralynx_cli_and_info(tmp_path, capsys):
    from brainslam_ti.cli import main

    out = tmp_path / "r042.h5"
    assert main(["import-neuralynx", str(R042), "--out", str(out), "--quality", "all"]) == 0
    with Session.load(out) as s:
        assert s.units.n_units == 107 and s.maze is not None and s.maze.name.startswith("R042")
        assert s.attrs["epoch"] == "task" and len(s.attrs["runs_s"]) == 18
        task_good = s.units.subset(np.array(s.units.quality) == "good")
    capsys.readouterr()
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "no LFP" in text and "107 (67 good, 40 poor)" in text and f"{s.units.n_spikes} spikes" in text
    good = tmp_path / "good.h5"
    assert main(["import-neuralynx", str(R042), "--out", str(good), "--epoch", "all"]) == 0
    with Session.load(good) as s:
        assert s.units.n_units == 67 and s.units.n_spikes > task_good.n_spikes
        assert len(s.tracking.t) == 131_898


# ---- bad and truncated files ----------------------------------------------------------------------------
def test_truncated_mclust_file(tmp_path):
    src = R042 / "tfiles" / "R042-2013-08-18-TT01r_10.t"
    raw = src.read_bytes()
    bad = tmp_path / "cut.t"
    bad.write_bytes(raw[:-3])
    with pytest.raises(NeuralynxError, match="cut.t.*not a whole number"):
        read_mclust_t(bad)
    bad.write_bytes(raw[:200])
    with pytest.raises(NeuralynxError, match="cut.t.*no %%ENDHEADER"):
        read_mclust_t(bad)
    bad.write_bytes(b"garbage" + raw)
    with pytest.raises(NeuralynxError, match="cut.t.*not an MClust spike file"):
        read_mclust_t(bad)


def test_mclust_timestamp_width_is_detected(tmp_path):
    header = b"%%BEGINHEADER\n% test\n%%ENDHEADER\n"
    ticks = np.array([10, 20_000, 3_000_000, 4_000_000_000], dtype=np.uint64)
    for dtype in (">u4", ">u8"):
        path = tmp_path / f"u{dtype[-1]}.t"
        path.write_bytes(header + ticks.astype(dtype).tobytes())
        np.testing.assert_allclose(read_mclust_t(path), ticks * 1e-4)
    late = np.array([2**32 + 5, 2**33], dtype=">u8")  # past 119 h: a non-zero high word
    (tmp_path / "late.t").write_bytes(header + late.tobytes())
    np.testing.assert_allclose(read_mclust_t(tmp_path / "late.t"), late.astype(np.float64) * 1e-4)
    (tmp_path / "shuffled.t").write_bytes(header + np.array([5, 3, 9], dtype=">u4").tobytes())
    with pytest.raises(NeuralynxError, match="shuffled.t.*not sorted"):
        read_mclust_t(tmp_path / "shuffled.t")


def _video_bytes(n_records: int) -> bytes:
    with zipfile.ZipFile(R042 / "R042-2013-08-18-VT1.zip") as z, z.open("VT1.nvt") as f:
        return f.read(NLX_HEADER_BYTES + n_records * NVT_RECORD.itemsize)


def test_truncated_and_corrupt_video(tmp_path):
    raw = _video_bytes(20)
    good = tmp_path / "VT1.nvt"
    good.write_bytes(raw)
    video = read_nvt(good, block_records=7)  # blocks that do not divide the record count
    assert video.n_frames == 20 and np.all(np.diff(video.t_s) > 0)
    cut = tmp_path / "cut.nvt"
    cut.write_bytes(raw[:-100])
    with pytest.raises(NeuralynxError, match="cut.nvt.*partial record.*after record 19"):
        read_nvt(cut)
    cut.write_bytes(raw[:5000])
    with pytest.raises(NeuralynxError, match="cut.nvt.*inside its 16384-byte header"):
        read_nvt(cut)
    corrupt = bytearray(raw)
    corrupt[NLX_HEADER_BYTES + 5 * NVT_RECORD.itemsize] ^= 0xFF
    cut.write_bytes(bytes(corrupt))
    with pytest.raises(NeuralynxError, match="cut.nvt.*record 5 lacks the 0x0800"):
        read_nvt(cut)
    zipped = tmp_path / "VT1.zip"
    with zipfile.ZipFile(zipped, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("VT1.nvt", raw)
    np.testing.assert_array_equal(read_nvt(zipped).t_s, video.t_s)
    zipped.write_bytes(zipped.read_bytes()[:-200])
    with pytest.raises(NeuralynxError, match="VT1.zip"):
        read_nvt(zipped)


def test_bad_keys_and_metadata(tmp_path, capsys):
    keys = (R042 / "R042_2013_08_18_keys.m").read_bytes()
    bad = tmp_path / "bad_keys.m"
    bad.write_bytes(keys + b"\nExpKeys.broken = [1 2\n")
    with pytest.raises(NeuralynxError, match=r"bad_keys.m: line \d+ is not an ExpKeys assignment"):
        read_keys(bad)
    folder = tmp_path / "R042"
    shutil.copytree(R042, folder)
    (folder / "R042_2013_08_18_keys.m").write_bytes(keys.replace(b"ExpKeys.convFact = [2.9176 2.3794];", b""))
    with pytest.raises(NeuralynxError, match="keys.m: ExpKeys.convFact must be a vector of 2 numbers"):
        read_folder(folder)
    from brainslam_ti.cli import main

    assert main(["import-neuralynx", str(folder), "--out", str(tmp_path / "x.h5")]) == 3  # bad data
    assert "convFact" in capsys.readouterr().err and not (tmp_path / "x.h5").exists()
    meta = folder / "R042-2013-08-18-metadata.mat"
    meta.write_bytes(meta.read_bytes()[:3000])
    with pytest.raises(NeuralynxError, match="metadata.mat: not a readable MATLAB file"):
        read_trials(meta)


# ---- NWB Units tables ------------------------------------------------------------------------------------
def _write_nwb_units(path, units: Units, tracking: Tracking | None, quality: bool = True, lfp_start_s: float | None = None):
    """An NWB file written by pynwb: a Units table of `units`, Position from `tracking`, optionally an LFP."""
    from datetime import datetime, timezone

    pynwb = pytest.importorskip("pynwb")
    from pynwb.behavior import Position, SpatialSeries
    from pynwb.ecephys import ElectricalSeries

    f = pynwb.NWBFile(session_description="R042 units", identifier="r042", session_start_time=datetime(2013, 8, 18, tzinfo=timezone.utc))
    f.add_unit_column(name="unit_name", description="MClust file")
    if quality:
        f.add_unit_column(name="quality", description="good (.t) or poor (._t)")
    for i, name in enumerate(units.names):
        f.add_unit(spike_times=units.times_s[units.unit == i], unit_name=name,
                   **({"quality": units.quality[i]} if quality else {}))
    if tracking is not None:
        f.create_processing_module("behavior", "tracking").add(Position(name="Position", spatial_series=SpatialSeries(
            name="led", data=tracking.xy, timestamps=tracking.t, reference_frame="camera", unit="meters")))
    if lfp_start_s is not None:
        device = f.create_device(name="amp")
        group = f.create_electrode_group(name="tt1", description="tetrode", location="CA1", device=device)
        f.add_electrode(group=group, location="CA1")
        region = f.create_electrode_table_region([0], "ch")
        f.add_acquisition(ElectricalSeries(name="lfp", data=np.zeros((500, 1), np.float32), electrodes=region,
                                           rate=100.0, starting_time=lfp_start_s))
    with pynwb.NWBHDF5IO(str(path), "w") as io:
        io.write(f)


def test_nwb_units_of_r042_round_trip(r042, tmp_path):
    from brainslam_ti.recording.nwb import import_nwb

    session = to_session(r042, epoch="task", quality="all")
    _write_nwb_units(tmp_path / "r042.nwb", session.units, session.tracking)
    import_nwb(tmp_path / "r042.nwb", tmp_path / "r042.h5")
    with Session.load(tmp_path / "r042.h5") as s:
        assert s.lfp is None and s.attrs["nwb_start_time_s"] == 0.0
        assert s.units.names == session.units.names and s.units.quality == session.units.quality
        np.testing.assert_array_equal(s.units.times_s, session.units.times_s)
        np.testing.assert_array_equal(s.units.unit, session.units.unit)
        np.testing.assert_array_equal(s.tracking.xy, session.tracking.xy)


def test_nwb_units_beside_an_lfp_share_its_clock(tmp_path):
    from brainslam_ti.recording.nwb import UNKNOWN_QUALITY, import_nwb

    units = _units()
    _write_nwb_units(tmp_path / "lfp.nwb", units, None, quality=False, lfp_start_s=0.1)
    import_nwb(tmp_path / "lfp.nwb", tmp_path / "lfp.h5")
    with Session.load(tmp_path / "lfp.h5") as s:
        assert s.lfp.shape == (500, 1) and s.units.quality == [UNKNOWN_QUALITY] * 3
        np.testing.assert_allclose(s.units.times_s, units.times_s - 0.1)  # on the session clock of the LFP


def test_spikes_only_session_exports_its_units_to_nwb(tmp_path):
    pytest.importorskip("pynwb")
    from brainslam_ti.decoders.decodes import Decodes
    from brainslam_ti.outputs.nwb import export_nwb
    from brainslam_ti.recording.nwb import import_nwb

    tracking = Tracking(t=np.arange(8) * 0.5, xy=np.c_[np.arange(8) * 0.1, np.zeros(8)])
    session = Session(lfp=None, fs=None, units=_units(), tracking=tracking)
    t = np.arange(0.5, 3.5, 0.5)
    (tmp_path / "map").mkdir()
    Decodes(t=t, x=t, y=t, speed=t, direction=t).to_csv(tmp_path / "map" / "decodes.csv")
    np.savetxt(tmp_path / "map" / "trajectory.csv", np.c_[t, t, t, t, t, t], delimiter=",", comments="",
               header="t,x,y,theta,online_x,online_y")
    export_nwb(session, tmp_path / "map", tmp_path / "out.nwb")  # no LFP to write: left out
    import_nwb(tmp_path / "out.nwb", tmp_path / "back.h5", position="tracking")
    with Session.load(tmp_path / "back.h5") as back:
        assert back.lfp is None and back.units.names == session.units.names and back.units.quality == session.units.quality
        np.testing.assert_array_equal(back.units.times_s, session.units.times_s)
        np.testing.assert_array_equal(back.units.unit, session.units.unit)
