"""A recorded path as the generator's behaviour (synth.recorded, brainslam_ti.recording.trajectory_csv, --trajectory)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

from brainslam_ti.cli import main as cli_main
from brainslam_ti.recording.maze import Maze
from brainslam_ti.recording.session import Session
from brainslam_ti.recording.trajectory_csv import Trajectory, TrajectoryError, read_trajectory_csv, write_trajectory_csv
from synth.behaviour import PAUSE
from synth.generate import GeneratorConfig, generate_session
from synth.generate import main as generate_main
from synth.recorded import GAP, RUN, RecordedConfig, recorded_behaviour

FS = 2000.0
DT = 0.025  # 40 Hz rows: every row time is an LFP sample time (50 samples)
V = 0.3  # m/s
T0 = 5.0  # the file's clock starts here; session time 0 is the first row
R042 = Path(__file__).resolve().parents[1] / "data" / "R042"


def stem_then_arm() -> tuple[np.ndarray, np.ndarray, float]:
    """The default maze's stem from the stem base (0.65, 0) north to the choice point (0.65, 1.7), then its left
    top arm west to (0, 1.7), at V m/s, rows every DT s; returns t (from 0), xy and the corner time."""
    corner = 1.7 / V
    t = np.arange(0.0, (1.7 + 0.65) / V + 1e-9, DT)
    north = t <= corner
    xy = np.where(north[:, None], np.stack([np.full(len(t), 0.65), V * t], axis=1),
                  np.stack([0.65 - V * (t - corner), np.full(len(t), 1.7)], axis=1))
    return t, xy, corner


@pytest.fixture(scope="module")
def path_csv(tmp_path_factory) -> Path:
    t, xy, _ = stem_then_arm()
    return write_trajectory_csv(tmp_path_factory.mktemp("traj") / "path.csv", t + T0, xy)


def small(path: Path, seed: int = 0, **kw) -> GeneratorConfig:
    duration = read_trajectory_csv(path).duration_s
    return GeneratorConfig(minutes=duration / 60, seed=seed, fs=FS, tetrodes={"hpc": 1, "pfc": 1}, trajectory=str(path),
                           **kw)


def test_path_along_edges_is_the_truth(path_csv):
    t, xy, corner = stem_then_arm()
    session = generate_session(small(path_csv), progress=False)
    tr = session.truth
    rows = np.rint(t * FS).astype(int)
    rows = rows[rows < session.n_samples]
    np.testing.assert_allclose(tr["pos"][rows], xy[: len(rows)].astype(np.float32), atol=2e-7, rtol=0)
    s = np.arange(session.n_samples) / FS
    straight = np.abs(s - corner) > 4 * RecordedConfig().smoothing_s + DT  # beyond the Gaussian's 4 s.d. support
    stem = straight & (s < corner)
    arm = straight & (s > corner)
    np.testing.assert_allclose(tr["speed"][straight], V, atol=1e-4)
    np.testing.assert_allclose(tr["direction"][stem], np.pi / 2, atol=1e-6)
    np.testing.assert_allclose(tr["direction"][arm], np.pi, atol=1e-6)
    assert np.all(tr["direction_class"][stem] == 1) and np.all(tr["direction_class"][arm] == 2)
    maze = Maze.default()
    assert np.all(tr["edge"][stem] == 0)  # the stem is edge 0 (1 -> 4), so linear = y there
    np.testing.assert_allclose(tr["linear"][stem], V * s[stem], atol=1e-6)
    np.testing.assert_allclose(tr["linear"][arm], maze.edge_start_linear[1] + V * (s[arm] - corner), atol=1e-6)
    assert np.all(tr["epoch"] == RUN) and np.all(tr["trial"] == -1)
    # home is the stem base, goal 0 the left arm's end (node 3): route -1 until within 10 cm of it, then 0
    reached = s >= (1.7 + 0.65 - 0.1) / V + DT
    assert np.all(tr["route"][s < corner] == -1) and np.all(tr["route"][reached] == 0)
    assert session.attrs["trajectory"]["gaps"] == 0 and session.attrs["trajectory"]["off_track_fraction"] == 0.0
    assert session.lfp.shape == (session.n_samples, 2) and np.all(np.isfinite(session.lfp))


def test_gaps_jumps_and_the_rest_in_a_gap():
    t = np.arange(0.0, 8.0, DT)
    xy = np.stack([np.full(len(t), 0.65), 0.05 + 0.1 * t], axis=1)
    teleport = t >= 6.0
    xy[teleport, 1] += 0.5  # one jump: 0.5 m in one row interval
    glitch_t = t[int(np.searchsorted(t, 3.0))]
    xy[t == glitch_t, 0] += 1.0  # a lone glitch row: a jump out and one back; the row is dropped
    holes = ((t > 1.0) & (t < 2.0)) | ((t > 4.0) & (t < 6.0 - 0.2))  # two gaps of 1.0 and 1.8 s of rows
    t, xy = t[~holes], xy[~holes]
    g = int(np.flatnonzero(t == glitch_t)[0])
    b = recorded_behaviour(_trajectory(t, xy), Maze.default())
    before = np.flatnonzero(np.diff(t) > 0.5)
    np.testing.assert_allclose(b.gaps_s, np.stack([t[before], t[before + 1]], axis=1))
    assert len(b.gaps_s) == 2
    assert b.report()["gap_total_s"] == pytest.approx(np.sum(t[before + 1] - t[before]))
    assert len(b.jumps_s) == 3 and b.dropped == 1
    k = int(np.searchsorted(t, 6.0))
    expected_m = sum(np.linalg.norm(xy[i + 1] - xy[i]) for i in (g - 1, g, k - 1))
    assert b.report()["jump_total_m"] == pytest.approx(expected_m)
    mid = 0.5 * (b.gaps_s[:, 0] + b.gaps_s[:, 1])
    state = b.state_at(mid)
    np.testing.assert_allclose(state["pos"], xy[before], atol=1e-12)  # resting at the last row before the gap
    assert np.all(state["speed"] == 0) and np.all(state["epoch"] == GAP)
    jump = b.jumps_s[-1]
    inside = b.state_at(np.array([0.5 * (jump[0] + jump[1])]))
    assert inside["epoch"][0] == GAP and inside["speed"][0] == 0
    assert b.state_at(np.array([t[g]]))["pos"][0, 0] == pytest.approx(0.65)  # the glitch row is not in the path
    on = b.state_at(np.array([0.5, 2.5, 7.0]))
    assert np.all(on["epoch"] == RUN) and np.allclose(on["speed"], 0.1, atol=1e-6)
    first = recorded_behaviour(_trajectory(t, xy), Maze.default(), duration_s=2.5).report()  # the first 2.5 s only
    assert (first["gaps"], first["jumps"], first["dropped_rows"]) == (1, 0, 0)


def _trajectory(t: np.ndarray, xy: np.ndarray) -> Trajectory:
    return Trajectory(t=t, xy=xy, source="constructed")


def test_pauses_by_speed():
    t = np.arange(0.0, 12.0, DT)
    y = 0.05 + np.clip(t - 4.0, 0.0, 4.0) * 0.2  # still 4 s, 20 cm/s for 4 s, still 4 s
    b = recorded_behaviour(_trajectory(t, np.stack([np.full(len(t), 0.65), y], axis=1)), Maze.default())
    state = b.state_at(np.array([1.0, 6.0, 11.0]))
    assert state["epoch"].tolist() == [PAUSE, RUN, PAUSE]
    pauses = b.pauses()
    assert len(pauses) == 2 and pauses[0, 0] == 0.0 and pauses[-1, 1] == pytest.approx(b.duration_s)


@pytest.mark.parametrize("text, culprit", [
    ("t,x\n0,1\n1,2\n", r"lacks column\(s\) \['y'\]"),
    ("t,x,y\n0,0,0\n0.1,nan,0\n0.2,0,0\n", r"line 3: NaN"),
    ("t,x,y\n0,0,0\n0.2,0,0\n0.1,0,0\n", r"line 4: t = 0.1 s does not increase"),
    ("t,x,y\n0,0,0\n0.1,abc,0\n", r"line 3: expected numbers"),
    ("t,x,y\n0,65,0\n0.1,65,170\n", r"cm or pixels"),
    ("t,x,y\n0,0.65,0\n33,0.65,0.01\n66,0.65,0.02\n", r"ms or frame"),
    ("", r"is empty"),
])
def test_bad_csv_named_errors(tmp_path, text, culprit):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(TrajectoryError, match=culprit):
        read_trajectory_csv(path)


def test_bad_csv_and_too_long_session_from_the_command_line(tmp_path, path_csv, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("time,x,y\n0,0,0\n1,0,0\n")
    assert generate_main(["--trajectory", str(bad), "--out", str(tmp_path / "s.h5"), "--quiet"]) == 2
    assert "lacks column(s) ['t']" in capsys.readouterr().err
    assert generate_main(["--trajectory", str(path_csv), "--minutes", "1", "--out", str(tmp_path / "s.h5"),
                          "--quiet"]) == 2
    assert "at most the trajectory's" in capsys.readouterr().err
    assert not (tmp_path / "s.h5").exists()


def test_determinism(path_csv):
    a = generate_session(small(path_csv, seed=3), progress=False)
    b = generate_session(small(path_csv, seed=3), progress=False)
    c = generate_session(small(path_csv, seed=4), progress=False)
    np.testing.assert_array_equal(a.lfp, b.lfp)
    for key in ("pos", "speed", "epoch", "spike_sample"):
        np.testing.assert_array_equal(a.truth[key], b.truth[key])
    np.testing.assert_array_equal(a.truth["pos"], c.truth["pos"])  # the path is the file's, whatever the seed
    assert not np.array_equal(a.lfp, c.lfp)


def test_r042_task_tracking_end_to_end(tmp_path, capsys):
    """Import R042, export 2 min of its task tracking (trial 11 on the maze with 3 tracking gaps, then the pedestal)
    and synthesise along it."""
    session_path = tmp_path / "r042.h5"
    assert cli_main(["import-neuralynx", str(R042), "--out", str(session_path)]) == 0
    csv_path = tmp_path / "r042.csv"
    assert cli_main(["export-trajectory", str(session_path), "--out", str(csv_path), "--start-s", "1300",
                     "--minutes", "2"]) == 0
    rows = read_trajectory_csv(csv_path)
    with Session.load(session_path) as real:
        tracked = (real.tracking.t >= 1300) & (real.tracking.t < 1420) & np.all(np.isfinite(real.tracking.xy), axis=1)
        np.testing.assert_allclose(rows.t, real.tracking.t[tracked], atol=1e-6)
        np.testing.assert_allclose(rows.xy, real.tracking.xy[tracked], atol=1e-6)
    out = tmp_path / "synth.h5"
    capsys.readouterr()
    assert generate_main(["--trajectory", str(csv_path), "--maze", str(R042 / "maze.json"), "--tetrodes",
                          "hpc=2,pfc=1,pc=1", "--out", str(out), "--quiet"]) == 0
    summary = capsys.readouterr().out
    assert "trajectory" in summary and "off the maze" in summary
    with Session.load(out) as s:
        assert s.duration_s == pytest.approx(rows.duration_s, abs=1 / s.fs)  # --minutes defaults to the file's
        tr = {key: np.asarray(s.truth[key]) for key in ("pos", "epoch")}
        time = np.arange(s.n_samples) / s.fs
        t = rows.t - rows.t[0]
        ok = tr["epoch"] != GAP
        path = np.stack([np.interp(time, t, rows.xy[:, k]) for k in range(2)], axis=1)
        error = np.linalg.norm(tr["pos"] - path, axis=1)
        assert error[ok].max() < 1e-5  # the recorded path itself (float32)
        gaps = np.flatnonzero(np.diff(t) > 0.5)
        report = s.attrs["trajectory"]
        assert report["gaps"] == len(gaps) == 3 and report["jumps"] == 0
        assert report["gap_total_s"] == pytest.approx(np.sum(np.diff(t)[gaps]))
        off = Maze.from_json(R042 / "maze.json").project(rows.xy).distance > 0.05
        assert report["off_track_fraction"] == pytest.approx(np.mean(off), abs=0.01)
        last = np.searchsorted(t, time[~ok], side="right") - 1  # in a gap the rat rests at the last row before it
        np.testing.assert_allclose(tr["pos"][~ok], rows.xy[last].astype(np.float32), atol=1e-6)
        lfp = np.asarray(s.lfp)
        assert lfp.shape == (s.n_samples, 4) and np.all(np.isfinite(lfp)) and np.std(lfp) > 0
        assert np.all(np.isin(np.unique(tr["epoch"]), [PAUSE, RUN, GAP]))
