"""Maze skeletons fitted to positions (brainslam_ti/recording/maze_fit.py) recover known mazes; the command."""

import json
from dataclasses import replace

import numpy as np
import pytest

from brainslam_ti.cli import main
from brainslam_ti.recording.maze import Maze
from brainslam_ti.recording.maze_fit import (MazeFitError, compare_mazes, corridors, fit_maze, rdp, running_positions,
                                             thin)
from brainslam_ti.recording.session import Session, Tracking, Units

PLUS = Maze("plus", np.array([[0.6, 0.6], [0.6, 0.0], [1.2, 0.6], [0.6, 1.2], [0.0, 0.6]]),
            np.array([[0, 1], [0, 2], [0, 3], [0, 4]]))
TEE = Maze("tee", np.array([[0.5, 0.0], [0.5, 0.9], [0.0, 0.9], [1.1, 0.9]]), np.array([[0, 1], [1, 2], [1, 3]]))


def _positions_on(maze: Maze, n: int, half_width: float, seed: int) -> np.ndarray:
    """(n, 2) positions spread uniformly along the track, uniformly across its width, plus 5 mm jitter."""
    rng = np.random.default_rng(seed)
    linear = rng.uniform(0, maze.length, n)
    edge = np.searchsorted(maze.edge_start_linear, linear, side="right") - 1
    along = maze.edge_units[edge]
    normal = np.c_[-along[:, 1], along[:, 0]]
    points = maze.point_at(edge, linear - maze.edge_start_linear[edge])
    return points + normal * rng.uniform(-half_width, half_width, (n, 1)) + rng.normal(0, 0.005, (n, 2))


def test_corridors_of_the_default_figure_eight():
    """Stem 1.7 m and two loops of 0.65 + 1.7 + 0.65 m between the two junctions."""
    found = sorted((min(a, b), max(a, b), round(length, 9)) for a, b, length in corridors(Maze.default()))
    assert found == [(1, 4, 1.7), (1, 4, 3.0), (1, 4, 3.0)]
    assert sorted(round(c[2], 9) for c in corridors(PLUS)) == [0.6] * 4


def test_thinning_leaves_the_centre_line_of_a_bar():
    mask = np.zeros((21, 60), bool)
    mask[7:14, 5:55] = True  # a 7-pixel bar: centre row 10
    skeleton = thin(mask)
    columns = np.flatnonzero(skeleton.any(axis=0))
    inner = columns[(columns > 10) & (columns < 49)]
    assert len(inner) == 38  # unbroken
    for c in inner:
        rows = np.flatnonzero(skeleton[:, c])
        assert len(rows) == 1 and abs(rows[0] - 10) <= 1
    assert not skeleton[~mask].any()


def test_rdp_keeps_the_corner_of_an_l():
    line = np.r_[np.c_[np.linspace(0, 1, 50), np.zeros(50)], np.c_[np.ones(50), np.linspace(0, 1, 50)][1:]]
    line = line + np.random.default_rng(0).uniform(-0.005, 0.005, line.shape)
    kept = rdp(line, 0.02)
    assert len(kept) == 3 and np.allclose(line[kept[1]], [1, 0], atol=0.01)


@pytest.mark.parametrize("maze", [Maze.default(), PLUS, TEE], ids=lambda m: m.name)
def test_fit_recovers_junctions_corridors_and_position_of_known_mazes(maze):
    """Positions across a 6-cm-wide track: the same junctions and dead ends, corridor lengths within 5 %, and the
    two skeletons within 3 cm of each other at the 90th percentile, both ways."""
    fit = fit_maze(_positions_on(maze, 15000, 0.03, seed=1))
    score = compare_mazes(fit.maze, maze)
    assert (score["junctions"], score["dead_ends"]) == (score["true_junctions"], score["true_dead_ends"])
    assert score["max_corridor_length_error"] < 0.05
    assert score["true_to_fitted_p90_cm"] < 3 and score["fitted_to_true_p90_cm"] < 3
    assert fit.report()["within_5cm"] > 0.95


def test_fit_is_deterministic_and_refuses_too_few_or_bad_positions():
    points = _positions_on(PLUS, 5000, 0.03, seed=2)
    a, b = fit_maze(points), fit_maze(points.copy())
    np.testing.assert_array_equal(a.maze.nodes, b.maze.nodes)
    with pytest.raises(MazeFitError, match="at least 200"):
        fit_maze(points[:150])
    with pytest.raises(MazeFitError, match=r"\(N, 2\)"):
        fit_maze(points[:, :1])
    nan_rows = points.copy()
    nan_rows[::2] = np.nan  # NaN rows are dropped, the rest still fits
    assert compare_mazes(fit_maze(nan_rows).maze, PLUS)["junctions"] == 1


def _session_with_tracking(xy: np.ndarray, fs: float = 25.0, **attrs) -> Session:
    """A spikes-only session (one unit) with tracking `xy` (M, 2) m at `fs` Hz."""
    t = np.arange(len(xy)) / fs
    units = Units.from_trains([np.array([1.0])], ["u1"], ["good"])
    return Session(lfp=None, fs=None, tracking=Tracking(t=t, xy=xy), units=units, attrs=attrs)


def test_running_positions_drop_a_stuck_tracker_and_keep_to_runs():
    """A tracker stuck at one position has no speed; outside the run intervals nothing counts."""
    t = np.arange(3000) / 25.0
    moving = np.c_[0.5 + 0.4 * np.cos(0.5 * t), 0.5 + 0.4 * np.sin(0.5 * t)]  # 0.2 m/s around a circle
    xy = moving.copy()
    xy[1000:2000] = [0.0, 1.3]  # 40 s stuck at the image border
    session = _session_with_tracking(xy)
    kept = running_positions(session)
    stuck = np.all(kept == [0.0, 1.3], axis=1)
    assert len(kept) - stuck.sum() >= 1990  # every moving frame but a few at the ends of the recording
    assert stuck.sum() <= 2 * 15  # of the 1000 stuck frames, only those the 0.2-s smoothing blurs with the jumps
    runs = running_positions(replace(session, attrs={"runs_s": [[0.0, 20.0]]}))
    assert 0 < len(runs) <= 500


def test_fit_maze_command_on_a_synthetic_session(tmp_path, capsys):
    from synth.generate import GeneratorConfig, generate_session

    session = generate_session(GeneratorConfig(minutes=4.0, seed=3, tetrodes={"hpc": 1}), progress=False)
    path = session.save(tmp_path / "s.h5")
    out, plot = tmp_path / "maze.json", tmp_path / "fit.png"
    assert main(["fit-maze", str(path), "--out", str(out), "--plot", str(plot)]) == 0
    fitted = Maze.from_json(out)
    score = compare_mazes(fitted, Maze.default())
    assert score["junctions"] == 2 and score["track_length_error"] < 0.15
    assert json.loads(out.read_text())["fit"]["median_cm"] < 3 and plot.stat().st_size > 0
    assert "junctions" in capsys.readouterr().out
    short = _session_with_tracking(np.full((100, 2), 0.5)).save(tmp_path / "still.h5")
    assert main(["fit-maze", str(short), "--out", str(tmp_path / "no.json")]) == 3
    assert "finite positions" in capsys.readouterr().err and not (tmp_path / "no.json").exists()
