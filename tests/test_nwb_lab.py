"""A recording as a lab writes it to NWB, taken through import-nwb, info, fit-maze and decode-bayes with no
workaround: sorted units with no quality column, a Position series in pixels on a clock that starts hours in, one
repeated video frame, a tracker stuck at the image border, and an epochs table of run and rest blocks."""

import json
from datetime import datetime, timezone

import numpy as np
import pytest

from brainslam_ti.cli import main
from brainslam_ti.decoders.spikes.bayes import BayesConfig, prepare
from brainslam_ti.recording.maze import Maze
from brainslam_ti.recording.maze_fit import compare_mazes
from brainslam_ti.recording.session import Session, SessionError, Tracking, Units, select_units
from brainslam_ti.recording.tracking_checks import TrackingChecks, checked_tracking
from synth.generate import GeneratorConfig, generate_session

pynwb = pytest.importorskip("pynwb")

CLOCK_S = 4397.0  # the NWB clock at the first frame
METRES_PER_PIXEL = 0.0029
STUCK = slice(3000, 3600)  # 24 s at 25 Hz
STUCK_AT = (0.0, 479.0)  # px: the image border


@pytest.fixture(scope="module")
def lab_nwb(tmp_path_factory):
    """The NWB file and the synthetic session it was made from (6 min, 8 hpc tetrodes)."""
    from pynwb.behavior import Position, SpatialSeries

    session = generate_session(GeneratorConfig(minutes=6.0, seed=5, fs=1000.0, tetrodes={"hpc": 8}), progress=False)
    units = prepare(session, BayesConfig()).spikes
    f = pynwb.NWBFile(session_description="lab rat", identifier="lab",
                      session_start_time=datetime(2026, 5, 1, tzinfo=timezone.utc))
    f.add_unit_column(name="unit_name", description="sorted cluster")
    for i, name in enumerate(units.names):
        f.add_unit(spike_times=units.times_s[units.unit == i] + CLOCK_S, unit_name=name)
    t = np.asarray(session.tracking.t) + CLOCK_S
    px = np.asarray(session.tracking.xy) / METRES_PER_PIXEL
    px[STUCK] = STUCK_AT
    t, px = np.insert(t, 100, t[100]), np.insert(px, 100, px[100], axis=0)  # one repeated frame
    f.create_processing_module("behavior", "tracking").add(Position(name="Position", spatial_series=SpatialSeries(
        name="led", data=px, timestamps=t, reference_frame="camera top-left", unit="pixels")))
    for start, stop, label in ((0, 150, "run"), (150, 200, "rest"), (200, 360, "run")):
        f.add_epoch(start_time=CLOCK_S + start, stop_time=CLOCK_S + stop, tags=[label])
    path = tmp_path_factory.mktemp("lab") / "rec.nwb"
    with pynwb.NWBHDF5IO(str(path), "w") as io:
        io.write(f)
    return path, session, units


def test_lab_nwb_imports_with_its_clock_units_epochs_and_tracking_faults(lab_nwb, tmp_path, capsys):
    path, session, units = lab_nwb
    out = tmp_path / "s.h5"
    assert main(["import-nwb", str(path), "--out", str(out)]) == 2  # pixels without a scale: named
    assert "--metres-per-unit" in capsys.readouterr().err
    assert main(["import-nwb", str(path), "--out", str(out), "--metres-per-unit", str(METRES_PER_PIXEL)]) == 0
    with Session.load(out) as s:
        assert s.attrs["nwb_start_time_s"] == pytest.approx(CLOCK_S)
        assert s.duration_s == pytest.approx(session.tracking.t[-1] - session.tracking.t[0], abs=1.0)
        assert s.attrs["tracking_duplicate_frames"] == 1 and s.attrs["tracking_stuck_frames"] == 600
        assert len(s.tracking.t) == len(session.tracking.t)
        assert np.all(np.isnan(s.tracking.xy[STUCK]))
        ok = np.all(np.isfinite(s.tracking.xy), axis=1)
        np.testing.assert_allclose(s.tracking.xy[ok], np.asarray(session.tracking.xy)[ok], atol=1e-9)
        np.testing.assert_allclose(s.attrs["runs_s"], [[0, 150], [200, 360]], atol=1e-6)
        np.testing.assert_allclose(s.attrs["rest_s"], [[150, 200]], atol=1e-6)
        assert set(s.units.quality) == {"unknown"} and s.units.n_units == units.n_units
        rate = units.n_spikes / units.n_units / session.duration_s
    capsys.readouterr()
    assert main(["info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["units"]["mean_rate_hz"] == pytest.approx(rate, rel=0.02)
    assert info["runs"] == {"count": 2, "total_s": pytest.approx(310.0)} and info["tracking_stuck_frames"] == 600
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "1 repeated frames dropped, 600 stuck-tracker frames" in text and "runs         2 intervals" in text


def test_lab_nwb_fits_its_maze_and_decodes_every_unit_without_labels(lab_nwb, tmp_path, capsys):
    path, session, units = lab_nwb
    out, maze = tmp_path / "s.h5", tmp_path / "maze.json"
    assert main(["import-nwb", str(path), "--out", str(out), "--metres-per-unit", str(METRES_PER_PIXEL)]) == 0
    assert main(["fit-maze", str(out), "--out", str(maze)]) == 0
    fitted = Maze.from_json(maze)
    score = compare_mazes(fitted, Maze.default())
    # in these 6 min the rat runs the right-hand loop (x 0.58-1.36 m) only: the fit is that loop, on the track
    assert score["fitted_to_true_p90_cm"] < 3 and fitted.length > 3.0
    capsys.readouterr()
    assert main(["decode-bayes", str(out), "--maze", str(maze), "--out", str(tmp_path / "d.csv"), "--quiet"]) == 0
    table = json.loads((tmp_path / "d.table.json").read_text())
    assert table["n_units"] == units.n_units
    assert "no unit is labelled good" in capsys.readouterr().err
    assert main(["decode-bayes", str(out), "--maze", str(maze), "--units", "good", "--out",
                 str(tmp_path / "e.csv"), "--quiet"]) == 3
    assert "no unit has quality ['good']" in capsys.readouterr().err


def test_select_units_by_label():
    units = Units.from_trains([np.array([1.0]), np.array([2.0]), np.array([3.0])], ["a", "b", "c"], ["good", "poor", "mua"])
    assert select_units(units, "auto")[0].names == ["a"]
    assert select_units(units, "all")[0].n_units == 3
    chosen, said = select_units(units, "poor, mua")
    assert chosen.names == ["b", "c"] and "2 of 3 units" in said
    with pytest.raises(SessionError, match="no unit has quality"):
        select_units(units, "noise")


def test_tracking_checks_refuse_time_going_back_and_name_the_frame():
    t = np.array([0.0, 0.04, 0.08, 0.08, 0.12])
    xy = np.array([[0, 0], [1, 0], [2, 0], [3, 0], [4, 0]], float)
    with pytest.raises(SessionError, match=r"led: frame 3 at 0\.080000 s repeats the time of frame 2"):
        checked_tracking(t, xy, "led")
    tracking, counts = checked_tracking(np.r_[t[:3], t[4]], xy[[0, 1, 2, 4]], "led")
    assert counts["tracking_duplicate_frames"] == 0 and isinstance(tracking, Tracking)
    t = np.arange(400) * 0.04
    xy = np.c_[np.linspace(0, 1, 400), np.zeros(400)]
    xy[100:350] = [0.5, 0.5]  # 10 s constant
    _, counts = checked_tracking(t, xy, "led", checks=TrackingChecks(stuck_s=9.9))
    assert counts["tracking_stuck_frames"] == 250
    _, counts = checked_tracking(t, xy, "led", checks=TrackingChecks(stuck_s=10.5))
    assert counts["tracking_stuck_frames"] == 0
    maze = Maze("line", np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([[0, 1]]))
    tracking, counts = checked_tracking(t, xy, "led", maze, TrackingChecks(stuck_s=0, off_maze_m=0.25))
    assert counts["tracking_off_maze_frames"] == 250 and np.isnan(tracking.xy[100:350]).all()


def test_test_segment_from_times_or_runs_and_a_warning_for_a_resting_one(lab_nwb, tmp_path, capsys):
    """Runs 0-150 s and 200-360 s, a rest between: --test-runs 1 holds out 200-360 s; --test-from / --test-to a
    span; a test segment in the rest is decoded but warned about by name."""
    path, session, _ = lab_nwb
    out = tmp_path / "s.h5"
    assert main(["import-nwb", str(path), "--out", str(out), "--metres-per-unit", str(METRES_PER_PIXEL)]) == 0
    maze = tmp_path / "maze.json"
    maze.write_text(Maze.default().to_json())
    common = ["--maze", str(maze), "--quiet", "--no-continuity"]

    def table(*options: str) -> dict:
        assert main(["decode-bayes", str(out), "--out", str(tmp_path / "d.csv"), *common, *options]) == 0
        return json.loads((tmp_path / "d.table.json").read_text())

    runs = table("--test-runs", "1")
    assert runs["split_s"] == pytest.approx(200.0) and runs["test_to_s"] <= 360.0 + 1e-6
    assert runs["test_from_s"] == pytest.approx(200.0, abs=0.2)
    span = table("--test-from", "100", "--test-to", "140")
    assert span["split_s"] == pytest.approx(100.0) and 139.8 <= span["test_to_s"] <= 140.0
    capsys.readouterr()
    rest = table("--test-from", "150", "--test-to", "200")
    assert rest["test_running_s"] < 60
    assert "the test segment 150.0-" in capsys.readouterr().err
    assert main(["decode-bayes", str(out), "--out", str(tmp_path / "d.csv"), *common, "--test-runs", "2",
                 "--test-from", "5"]) == 2
    assert "not both" in capsys.readouterr().err
    assert main(["decode-bayes", str(out), "--out", str(tmp_path / "d.csv"), *common, "--test-runs", "3"]) == 3
    assert "needs more than 3 run intervals" in capsys.readouterr().err
