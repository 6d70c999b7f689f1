"""Realistic behaviour of the synthetic bench (head off the skeleton, VTE scans, reversals, heavy-tailed pauses),
each measured from the saved session or from the behaviour's outputs alone, at realism 0, 1 and 2."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.special import polygamma

from brainslam_ti.recording.maze import Maze
from brainslam_ti.recording.session import Session
from synth.behaviour import CHOICE, PAUSE, BehaviourConfig, simulate_behaviour, task_layout
from synth.generate import GeneratorConfig, generate_session
from synth.tracking import TrackingConfig, track

MAZE = Maze.default()
CHOICE_XY = MAZE.nodes[task_layout(MAZE).choice]
HALF_WIDTH = BehaviourConfig().track_half_width_m


def _skeleton(maze, truth):
    """(N, 2) the skeleton point of the truth (from its edge and linear position)."""
    edge = np.asarray(truth["edge"])
    return maze.point_at(edge, np.asarray(truth["linear"], dtype=np.float64) - maze.edge_start_linear[edge])


def _flips(truth):
    """Indices where the travel direction turns round (by more than 150 degrees) within one edge."""
    d = np.asarray(truth["direction"], dtype=np.float64)
    edge = np.asarray(truth["edge"])
    turn = np.abs(np.angle(np.exp(1j * np.diff(d))))
    return np.flatnonzero((turn > np.deg2rad(150)) & (edge[1:] == edge[:-1]))


def _scans(truth, dt, min_s=0.5):
    """(start, end) sample indices of stops at the choice node in choice runs lasting at least min_s."""
    still = (np.asarray(truth["speed"]) == 0) & (np.asarray(truth["epoch"]) == CHOICE)
    still &= np.linalg.norm(_skeleton(MAZE, truth) - CHOICE_XY, axis=1) < 1e-3
    edges = np.diff(np.concatenate([[0], still.astype(int), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    keep = (ends - starts) * dt >= min_s
    return list(zip(starts[keep], ends[keep]))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """3-min sessions at realism 0, 1 and 2, and one at realism 1 with every choice run scanned and frequent
    reversals (so that a short file surely holds both), saved and reloaded."""
    d = tmp_path_factory.mktemp("realism_behaviour")
    base = GeneratorConfig(minutes=3.0, seed=4, tetrodes={"hpc": 1}, chunk_s=60.0)
    frequent = replace(BehaviourConfig(), scan_probability=1.0, reversal_rate_per_m=0.5)
    configs = {0: replace(base, realism=0.0), 1: replace(base, realism=1.0), 2: replace(base, realism=2.0),
               "frequent": replace(base, realism=1.0, behaviour=frequent)}
    return {k: generate_session(c, progress=False).save(d / f"{k}.h5") for k, c in configs.items()}


def test_head_is_off_the_skeleton_within_the_half_width_and_the_led_follows_it(files):
    lateral = {}
    for k in (0, 1, 2):
        with Session.load(files[k]) as s:
            head = np.asarray(s.truth["pos"], dtype=np.float64)
            lateral[k] = s.maze.project(head).distance
            skeleton = _skeleton(s.maze, s.truth)
            assert np.linalg.norm(head - skeleton, axis=1).max() <= HALF_WIDTH + 1e-6  # linear / edge: the skeleton
            if k == 1:
                ok = np.all(np.isfinite(s.tracking.xy), axis=1)
                at = np.searchsorted(s.time(), s.tracking.t[ok])
                led = s.tracking.xy[ok]
                assert np.median(np.linalg.norm(led - head[at], axis=1)) < np.median(
                    np.linalg.norm(led - skeleton[at], axis=1))
    assert lateral[0].max() < 1e-6  # float32 on the skeleton line
    assert 0.005 < np.median(lateral[1]) < 0.5 * HALF_WIDTH
    assert lateral[1].max() <= HALF_WIDTH + 1e-6 and lateral[2].max() <= HALF_WIDTH + 1e-6
    assert np.median(lateral[2]) > 1.3 * np.median(lateral[1])


def test_reversals_flip_the_travel_direction_mid_edge_and_agree_with_the_motion(files):
    with Session.load(files[0]) as s:
        assert len(_flips(s.truth)) == 0
    with Session.load(files["frequent"]) as s:
        truth = {key: np.asarray(s.truth[key]) for key in ("direction", "edge", "linear", "speed", "epoch")}
        flips = _flips(truth)
        assert len(flips) >= 6  # out and back again: two flips per reversal
        step = np.diff(_skeleton(s.maze, truth)[::20], axis=0)  # 10 ms steps of the skeleton point
        moving = np.linalg.norm(step, axis=1) > 1e-4
        motion = np.arctan2(step[moving, 1], step[moving, 0])
        err = np.abs(np.angle(np.exp(1j * (motion - truth["direction"][::20][:-1][moving]))))
        assert np.mean(err < np.deg2rad(10)) > 0.99  # direction follows the motion, backwards runs included
        for i in flips:
            d = s.maze.project(_skeleton(s.maze, truth)[[i]]).offset[0]
            length = s.maze.edge_lengths[truth["edge"][i]]
            assert 0.05 <= d <= length - 0.05  # mid-edge, away from both nodes


def test_scans_at_the_choice_node_sweep_the_head_direction(files):
    with Session.load(files[0]) as s:
        assert _scans({key: np.asarray(s.truth[key]) for key in ("speed", "epoch", "edge", "linear")}, 1 / s.fs) == []
    with Session.load(files["frequent"]) as s:
        truth = {key: np.asarray(s.truth[key]) for key in ("speed", "epoch", "edge", "linear", "direction")}
        scans = _scans(truth, 1 / s.fs)
        assert len(scans) >= 1
        hd = np.asarray(s.head_direction, dtype=np.float64)
        for a, b in scans:
            dev = np.angle(np.exp(1j * (hd[a:b] - truth["direction"][a:b])))
            assert dev.max() > 0.4 and dev.min() < -0.4  # toward both arms


def test_scan_sweeps_have_the_configured_amplitude_on_a_noise_free_tracker():
    config = replace(BehaviourConfig(), scan_probability=1.0)
    b = simulate_behaviour(MAZE, 600.0, config, np.random.default_rng(1), np.random.default_rng(2))
    quiet = TrackingConfig(sway_run_sd_m=0, sway_rest_sd_m=0, yaw_run_sd_rad=0, yaw_rest_sd_rad=0, noise_sd_m=0,
                           dropout_rate_hz=0)
    led = track(b, quiet, np.random.default_rng(3))
    t = led.tracking.t
    travel = b.state_at(t)["direction"]
    tracked = b.scan_end_s + 2.0 < t[-1]  # the last run may finish (and scan) after the tracked session's end
    assert tracked.sum() >= 4
    for start, end in zip(b.scan_start_s[tracked], b.scan_end_s[tracked]):
        inside = (t > start) & (t < end)
        dev = np.angle(np.exp(1j * (led.head_direction[inside] - travel[inside])))
        assert 0.6 * config.scan_sweep_rad < np.abs(dev).max() <= config.scan_sweep_rad + 1e-6
        assert np.sum(np.diff(np.sign(dev[np.abs(dev) > 0.1])) != 0) >= 1  # sweeps to both sides
        outside = (t > end + 0.5) & (t < end + 2.0)
        assert np.abs(np.angle(np.exp(1j * (led.head_direction[outside] - travel[outside])))).max() < 0.05


@pytest.fixture(scope="module")
def hour():
    """One hour of behaviour at realism 0, 1 and 2 (same seeds), sampled every 20 ms."""
    t = np.arange(0, 3600.0, 0.02)
    out = {}
    for k in (0, 1, 2):
        b = simulate_behaviour(MAZE, 3600.0, BehaviourConfig().with_realism(k), np.random.default_rng(7),
                               np.random.default_rng(8))
        out[k] = (b, b.state_at(t))
    return out


def test_effects_grow_with_realism(hour):
    lateral, reversals, scans = {}, {}, {}
    for k, (b, s) in hour.items():
        lateral[k] = np.median(MAZE.project(s["pos"]).distance)
        reversals[k] = len(_flips(s)) / 2
        scans[k] = len(_scans(s, 0.02))
    assert lateral[0] == 0 and reversals[0] == 0 and scans[0] == 0
    assert 0 < lateral[1] < lateral[2] and 0 < reversals[1] < reversals[2] and 0 < scans[1] < scans[2]
    choice_runs = np.sum(hour[1][0].trial_choice_goal >= 0)
    assert 0.1 < scans[1] / choice_runs < 0.6  # scan_probability 0.3


def test_pauses_are_heavy_tailed_with_the_same_mean(hour):
    """Start-box pauses: gamma (shape 3) times a mean-one log-normal factor, so the s.d. of log duration is
    sqrt(trigamma(3) + (k pause_log_sd)^2) and the mean stays put."""
    c = BehaviourConfig()
    stats = {}
    for k, (b, _) in hour.items():
        ends = np.append(b.phase_start_s[1:], np.nan)
        start_box = (b.phase_epoch == PAUSE) & (b.phase_route == -1) & np.isfinite(ends)
        dur = (ends - b.phase_start_s)[start_box]
        stats[k] = (dur.mean(), dur.std() / dur.mean(), np.log(dur).std(), np.percentile(dur, 95) / np.median(dur))
        expected = np.sqrt(polygamma(1, c.pause_shape) + (k * c.pause_log_sd) ** 2)
        assert abs(stats[k][2] - expected) < 0.2 * expected
    assert 0.45 < stats[0][1] < 0.7  # gamma shape 3: CV 0.58
    assert stats[1][1] > 1.2 * stats[0][1] and stats[2][1] > stats[1][1]
    assert stats[1][3] > stats[0][3] and stats[2][3] > stats[1][3]  # a longer tail
    assert abs(stats[0][0] - c.start_pause_mean_s) < 0.2 * c.start_pause_mean_s
    assert abs(stats[1][0] - c.start_pause_mean_s) < 0.25 * c.start_pause_mean_s


def test_effects_draw_from_their_own_stream(hour):
    """The task's own draws (forced and chosen goals) are the same with the effects on or off."""
    b0, b1 = hour[0][0], hour[1][0]
    n = min(len(b0.trial_forced_goal), len(b1.trial_forced_goal))
    assert n > 20
    np.testing.assert_array_equal(b0.trial_forced_goal[:n], b1.trial_forced_goal[:n])
    np.testing.assert_array_equal(b0.trial_choice_goal[: n - 1], b1.trial_choice_goal[: n - 1])


def test_with_realism_scales_every_effect_and_refuses_bad_values():
    c = BehaviourConfig()
    off = c.with_realism(0)
    assert (off.head_lateral_sd_m, off.scan_probability, off.reversal_rate_per_m, off.pause_log_sd) == (0, 0, 0, 0)
    two = c.with_realism(2)
    assert two.head_lateral_sd_m == 2 * c.head_lateral_sd_m and two.reversal_rate_per_m == 2 * c.reversal_rate_per_m
    assert two.scan_probability == 2 * c.scan_probability and two.pause_log_sd == 2 * c.pause_log_sd
    assert c.with_realism(10).scan_probability == 1.0
    assert two.track_half_width_m == c.track_half_width_m  # the track does not widen
    with pytest.raises(ValueError, match="realism"):
        c.with_realism(-1)
    with pytest.raises(ValueError, match="scan_probability"):
        BehaviourConfig(scan_probability=1.5)
    with pytest.raises(ValueError, match="reversal_length_m"):
        BehaviourConfig(reversal_length_m=(0.3, 0.1))
