"""Behaviour and tracking of the synthetic bench, checked on the outputs (positions, times, directions)."""

import json

import numpy as np
import pytest

from brainslam_ti.recording.maze import Maze
from synth.behaviour import CHOICE, FORCED, PAUSE, BehaviourConfig, simulate_behaviour, task_layout
from synth.tracking import LabLabels, TrackingConfig, dropout_mask, track

MAZE = Maze.default()
SESSION_S = 25 * 60.0


def _behaviour(seed, duration=SESSION_S, maze=MAZE, config=BehaviourConfig().with_realism(0)):
    """The stationary path (realism effects off; tests/test_synth_realism_behaviour.py checks the effects)."""
    return simulate_behaviour(maze, duration, config, np.random.default_rng(seed))


@pytest.fixture(scope="module")
def sessions():
    return [_behaviour(seed) for seed in range(4)]


@pytest.fixture(scope="module")
def states(sessions):
    t = np.arange(0, SESSION_S, 0.01)
    return [b.state_at(t) for b in sessions]


def test_trials_per_25_minutes_match_the_paper(sessions):
    for b in sessions:
        assert 15 <= b.n_completed_trials <= 25
        done = np.isfinite(b.trial_end_s)
        duration = b.trial_end_s[done] - b.trial_start_s[done]
        assert np.all((duration > 30) & (duration < 150))
        assert np.all(np.diff(b.trial_start_s) > 0)


def test_true_positions_lie_on_the_skeleton(states):
    for s in states:
        proj = MAZE.project(s["pos"])
        assert proj.distance.max() < 1e-9
        xmin, ymin, xmax, ymax = MAZE.bbox
        assert s["pos"][:, 0].min() >= xmin - 1e-9 and s["pos"][:, 0].max() <= xmax + 1e-9
        assert s["pos"][:, 1].min() >= ymin - 1e-9 and s["pos"][:, 1].max() <= ymax + 1e-9
        offset = s["linear"] - MAZE.edge_start_linear[s["edge"]]
        np.testing.assert_allclose(MAZE.point_at(s["edge"], offset), s["pos"], atol=1e-9)


def test_four_travel_directions_agree_with_displacement(states):
    for s in states:
        step = np.diff(s["pos"], axis=0)
        moving = np.linalg.norm(step, axis=1) > 1e-4
        cls = s["direction_class"][1:][moving]
        counts = np.bincount(cls, minlength=4)
        assert counts.min() > 0.1 * counts.sum()
        angle = np.mod(np.arctan2(step[moving, 1], step[moving, 0]), 2 * np.pi)
        from_motion = np.rint(angle / (np.pi / 2)).astype(int) % 4
        assert np.mean(from_motion == cls) > 0.99


def test_running_speed_is_rat_like_and_stops_at_pauses(sessions, states):
    for b, s in zip(sessions, states):
        running = s["speed"] > 0.05
        assert 0.2 <= np.median(s["speed"][running]) <= 0.4
        assert np.percentile(s["speed"][running], 99) < 0.7
        pause = s["epoch"] == PAUSE
        assert np.all(s["speed"][pause] < 1e-9)
        assert 0.2 < pause.mean() < 0.8
        # every reward pause sits on the goal of its epoch
        for trial in np.flatnonzero(np.isfinite(b.trial_end_s)):
            at = pause & (s["trial"] == trial) & (s["route"] == b.trial_forced_goal[trial])
            goal = b.layout.goals[b.trial_forced_goal[trial]]
            assert np.linalg.norm(s["pos"][at] - MAZE.nodes[goal], axis=1).max() < 1e-9


def test_slows_at_the_choice_point_and_corners(sessions, states):
    choice_xy, stem_mid = MAZE.nodes[4], np.array([0.65, 0.85])
    corner_xy = MAZE.nodes[[0, 2, 3, 5]]
    for s in states:
        near_choice = (np.linalg.norm(s["pos"] - choice_xy, axis=1) < 0.05) & (s["epoch"] == CHOICE)
        mid = (np.linalg.norm(s["pos"] - stem_mid, axis=1) < 0.3) & (s["epoch"] != PAUSE)
        corner = (np.linalg.norm(s["pos"][:, None] - corner_xy[None], axis=2).min(axis=1) < 0.04) & (s["epoch"] != PAUSE)
        corner &= s["speed"] > 0  # leave out the reward stops at the top corners
        assert s["speed"][near_choice].mean() < 0.5 * s["speed"][mid].mean()
        assert s["speed"][corner].mean() < 0.8 * s["speed"][mid].mean()


def test_speed_coherence_time_is_about_0_7_s():
    track_maze = Maze("long_track", np.array([[0.0, 0.0], [30.0, 0.0]]), np.array([[0, 1]]))
    b = _behaviour(3, duration=1800.0, maze=track_maze)
    t = np.arange(0, 1800.0, 0.02)
    s = b.state_at(t)
    middle = (s["pos"][:, 0] > 3) & (s["pos"][:, 0] < 27) & (s["epoch"] != PAUSE)
    logv = np.log(np.maximum(s["speed"], 1e-6))
    lags = np.arange(1, 150)
    corr = []
    for lag in lags:
        ok = middle[:-lag] & middle[lag:]
        corr.append(np.corrcoef(logv[:-lag][ok], logv[lag:][ok])[0, 1])
    efold = lags[np.argmax(np.array(corr) < np.exp(-1))] * 0.02
    assert 0.4 < efold < 1.2


def test_match_turn_rule_and_forced_sides():
    b = _behaviour(11, duration=4 * 3600.0)
    decided = b.trial_correct >= 0
    assert decided.sum() > 150
    assert 0.72 < np.mean(b.trial_correct[decided] == 1) < 0.88
    assert 0.4 < np.mean(b.trial_forced_goal[decided] == 0) < 0.6
    s = b.state_at(np.arange(0, 3600.0, 0.05))
    for trial in range(10):
        for epoch, goal in ((FORCED, b.trial_forced_goal[trial]), (CHOICE, b.trial_choice_goal[trial])):
            sel = (s["trial"] == trial) & (s["epoch"] == epoch)
            node = MAZE.nodes[b.layout.goals[goal]]
            assert np.linalg.norm(s["pos"][sel] - node, axis=1).min() < 0.02
            other = MAZE.nodes[b.layout.goals[1 - goal]]
            assert np.linalg.norm(s["pos"][sel] - other, axis=1).min() > 0.5


def test_alternation_layout_found_on_a_relabelled_figure8():
    perm = np.array([3, 5, 0, 4, 1, 2])  # new index of each default node
    nodes = np.empty_like(MAZE.nodes)
    nodes[perm] = MAZE.nodes + [2.0, -1.0]
    maze = Maze("moved", nodes, perm[MAZE.edges])
    layout = task_layout(maze)
    assert layout.kind == "alternation"
    assert layout.home == perm[1] and layout.choice == perm[4]
    assert layout.goals == (perm[3], perm[5])


def test_custom_maze_json_runs_out_and_back(tmp_path):
    path = tmp_path / "plus.json"
    path.write_text(json.dumps({"name": "plus", "nodes": [[0, 0], [1, 0], [-1, 0], [0, 1]],
                                "edges": [[0, 1], [0, 2], [0, 3]]}))
    maze = Maze.from_json(path)
    b = _behaviour(5, duration=900.0, maze=maze)
    assert b.layout.kind == "out_and_back"
    assert b.layout.home == 2 and set(b.layout.goals) == {1, 3}
    assert b.n_completed_trials >= 5
    s = b.state_at(np.arange(0, 900.0, 0.02))
    assert maze.project(s["pos"]).distance.max() < 1e-9
    for leaf in (1, 2, 3):
        assert np.linalg.norm(s["pos"] - maze.nodes[leaf], axis=1).min() < 1e-6
    np.testing.assert_array_equal(np.unique(s["direction_class"][s["speed"] > 0.05]), [0, 1, 2, 3])


def test_bad_behaviour_config_is_refused():
    with pytest.raises(ValueError, match="p_correct"):
        BehaviourConfig(p_correct=1.5)
    with pytest.raises(ValueError, match="duration"):
        simulate_behaviour(MAZE, 0.0, BehaviourConfig(), np.random.default_rng(0))


@pytest.fixture(scope="module")
def tracked(sessions):
    b = sessions[0]
    return b, track(b, TrackingConfig(), np.random.default_rng(7))


def test_tracking_is_25_hz_with_short_dropout_bursts(tracked):
    b, led = tracked
    t, xy = led.tracking.t, led.tracking.xy
    np.testing.assert_allclose(np.diff(t), 0.04, atol=1e-9)
    assert abs(len(t) - SESSION_S * 25) <= 1
    lost = ~np.all(np.isfinite(xy), axis=1)
    assert 0.002 < lost.mean() < 0.05
    assert np.array_equal(lost, ~np.isfinite(led.head_direction))
    edges = np.diff(lost.astype(int))
    bursts = np.sum(edges == 1)
    assert 0 < bursts < lost.sum()  # some bursts last more than one frame
    off = np.linalg.norm(xy[~lost] - b.state_at(t[~lost])["pos"], axis=1)
    assert 0.005 < np.median(off) < 0.04
    assert off.max() < 0.2


def test_dropout_mask_rate_and_length():
    mask = dropout_mask(200_000, 0.01, 4.0, np.random.default_rng(0))
    starts = np.sum(np.diff(mask.astype(int)) == 1)
    assert 0.8 * 2000 < starts < 1.2 * 2000
    assert 3.0 < mask.sum() / starts < 5.0


def test_lab_labels_are_noisy_estimates_of_the_truth(tracked):
    b, led = tracked
    labels = LabLabels(led, MAZE, TrackingConfig().label_smoothing_s)
    t = np.arange(0, SESSION_S, 0.01)
    got = labels.at(t, 0.01)
    truth = b.state_at(t)
    err = np.linalg.norm(got["pos"] - truth["pos"], axis=1)
    assert 0 < np.median(err) < 0.01
    assert np.percentile(err, 99) < 0.1
    assert MAZE.project(got["pos"]).distance.max() < 1e-9
    running = truth["speed"] > 0.1
    assert np.median(np.abs(got["speed"] - truth["speed"])[running]) < 0.03
    assert 0 < np.mean(np.abs(got["speed"] - truth["speed"])) < 0.05
    dir_err = np.abs(np.angle(np.exp(1j * (got["direction"] - truth["direction"]))))
    assert np.mean(dir_err[running] < np.deg2rad(10)) > 0.9
    hd_err = np.abs(np.angle(np.exp(1j * (got["head_direction"] - truth["direction"]))))
    assert np.deg2rad(3) < np.median(hd_err[running]) < np.deg2rad(30)
    delta_from_direction = np.diff(got["direction"])
    mismatch = np.angle(np.exp(1j * (got["direction_delta"][1:] - delta_from_direction)))
    # equal except at the instants where the interpolated direction swings through a 180-degree reversal
    assert np.mean(np.abs(mismatch) < 1e-6) > 0.998
