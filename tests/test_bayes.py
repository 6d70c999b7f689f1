"""The Bayesian spike decoder (brainslam_ti/decoders/spikes/bayes.py): NumPy brute-force references on tiny cases, and on a
synthetic session with place cells the recovered true position, the effect of the continuity prior, the
time-shifted control and causality."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from brainslam_ti.decoders.spikes.bayes import (
    BayesConfig,
    BayesError,
    RateMaps,
    causal_kinematics,
    decoder_table,
    decodes_from_posterior,
    fit,
    flat_posterior,
    format_table,
    forward_filter,
    graph_bins,
    log_likelihood,
    position_labels,
    posterior,
    prepare,
    running_epochs,
    scores,
    shift_samples,
    transition_matrix,
    truth_reference,
    window_counts,
)
from brainslam_ti.cli import main
from brainslam_ti.decoders.decodes import Decodes
from brainslam_ti.recording.maze import Maze
from brainslam_ti.outputs.render import BASELINE_COLOUR
from brainslam_ti.recording.session import Session, Tracking, Units
from synth.generate import GeneratorConfig, generate_session


@pytest.fixture(scope="module")
def session():
    """Six minutes of a rat on the figure-8 with 8 hippocampal tetrodes (their cells are place cells)."""
    return generate_session(GeneratorConfig(minutes=6.0, seed=5, fs=1000.0, tetrodes={"hpc": 8, "pfc": 1, "pc": 1}),
                            progress=False)


@pytest.fixture(scope="module")
def table(session):
    return decoder_table(session, BayesConfig(), shifted_priors=True)[1]


def t_maze() -> Maze:
    """A T: stem 0-1 (1 m), arms 1-2 and 1-3 (0.5 m each)."""
    return Maze("t", np.array([[0.0, 0.0], [0.0, 1.0], [-0.5, 1.0], [0.5, 1.0]]), np.array([[0, 1], [1, 2], [1, 3]]))


def test_graph_bins_measure_distances_along_the_track():
    bins = graph_bins(t_maze(), 0.1)
    assert len(bins) == 10 + 5 + 5
    assert np.allclose(bins.linear_edges, np.linspace(0.0, 2.0, 21))
    # bin 9 is the last stem bin (centre 0.05 m below the junction), bin 14 the far end of the left arm
    # (centre 0.45 m from it), bin 19 the far end of the right arm
    assert bins.distance[9, 14] == pytest.approx(0.05 + 0.45)
    assert bins.distance[14, 19] == pytest.approx(0.9)
    assert bins.distance[0, 19] == pytest.approx(0.95 + 0.45)
    assert np.hypot(*(bins.xy[0] - bins.xy[19])) < bins.distance[0, 19] - 0.1


def test_window_counts_match_a_direct_count():
    rng = np.random.default_rng(0)
    times = np.sort(rng.uniform(0, 10, 300))
    unit = rng.integers(0, 3, 300)
    ends = np.array([0.5, 2.0, 2.0 + 1e-12, 7.3, 10.0])
    counts = window_counts(times, unit, 3, ends, 0.5)
    direct = [[np.sum((unit == u) & (times > e - 0.5) & (times <= e)) for u in range(3)] for e in ends]
    assert np.array_equal(counts, direct)


def tiny_maps(rng) -> RateMaps:
    bins = graph_bins(t_maze(), 0.25)  # 8 bins
    rates = rng.uniform(0.2, 20.0, (3, len(bins)))
    decodable = np.ones(len(bins), bool)
    decodable[5] = False
    return RateMaps(bins=bins, rates_hz=rates, occupancy_s=np.ones(len(bins)), decodable=decodable)


def test_flat_posterior_equals_brute_force_poisson():
    rng = np.random.default_rng(1)
    maps = tiny_maps(rng)
    counts = np.array([[0, 3, 1], [5, 0, 2]])
    tau = 0.5
    post = flat_posterior(log_likelihood(maps, counts, tau))
    for row, n in zip(post, counts):
        like = np.array([
            math.prod(math.exp(-lam * tau) * (lam * tau) ** k / math.factorial(k) for lam, k in zip(maps.rates_hz[:, b], n))
            if maps.decodable[b] else 0.0
            for b in range(len(maps.bins))
        ])
        assert np.allclose(row, like / like.sum(), rtol=1e-10, atol=1e-14)


def test_forward_filter_equals_enumeration_of_paths():
    rng = np.random.default_rng(2)
    maps = tiny_maps(rng)
    counts = np.array([[1, 0, 2], [0, 1, 0], [3, 1, 1]])
    tau = 0.125
    loglik = log_likelihood(maps, counts, tau)
    trans = transition_matrix(maps, 0.2, 0.01)
    assert np.allclose(trans.sum(axis=0), 1.0)
    post = forward_filter(loglik, trans, maps.decodable)
    like = np.exp(loglik)
    states = np.flatnonzero(maps.decodable)
    for k in range(len(counts)):
        marginal = np.zeros(len(maps.bins))
        for path in itertools.product(states, repeat=k + 1):
            p = like[0, path[0]] / len(states)
            for i in range(1, k + 1):
                p *= trans[path[i], path[i - 1]] * like[i, path[i]]
            marginal[path[-1]] += p
        assert np.allclose(post[k], marginal / marginal.sum(), rtol=1e-9)


def test_kinematics_follow_a_steady_run_and_ignore_a_jump():
    t = np.arange(0, 5, 0.125)
    xy = np.c_[0.3 * t, np.zeros_like(t)]  # 0.3 m/s towards +x
    xy[20] = [5.0, 0.0]  # one decode far away
    along = np.tile([-1.0, 0.0], (len(t), 1))  # the edge points the other way
    speed, direction = causal_kinematics(t, xy, along, 1.0, 1.5, 0.05)
    steady = (t >= 1.0) & (np.abs(t - t[20]) > 1.2)
    assert np.allclose(speed[steady], 0.3, atol=1e-9)
    assert np.allclose(direction[steady], 0.0, atol=1e-9)
    assert speed[0] == 0.0


def test_kinematics_carry_the_direction_through_a_stop():
    t = np.arange(0, 6, 0.125)
    x = np.select([t < 1, t < 3], [0.0, 0.3 * (t - 1)], 0.6)  # still, 0.3 m/s towards +y, still again
    xy = np.c_[np.zeros_like(t), x]
    along = np.tile([0.0, 1.0], (len(t), 1))
    speed, direction = causal_kinematics(t, xy, along, 0.5, 1.5, 0.05)
    assert np.all(direction[t < 1] == 0.0) and np.all(speed[t < 1] == 0.0)  # nothing to carry before the run
    assert np.allclose(direction[(t > 1.6) & (t < 3)], np.pi / 2)
    late = t > 3.6  # stopped for longer than the window: speed 0, the run's direction held
    assert np.all(speed[late] < 0.05) and np.allclose(direction[late], np.pi / 2)


def test_recovers_the_true_position_far_below_chance(session, table):
    truth = truth_reference(session, np.arange(0, session.duration_s, 0.125))
    rng = np.random.default_rng(0)
    other = rng.permutation(len(truth.x))
    # chance: the distance between where the rat is and where it is at a random other time
    chance_cm = 100 * np.median(np.hypot(truth.x - truth.x[other], truth.y - truth.y[other]))
    assert chance_cm > 50
    row = table["bayes_vs_truth"]
    assert row["location_median_running_cm"] < 15.0, row
    assert row["location_median_running_cm"] < chance_cm / 5
    assert table["decodable_bins"] > 0.5 * table["n_bins"]


def test_continuity_prior_reduces_the_error(table):
    flat, cont = table["flat_prior"], table["continuity"]
    assert cont["location_mae_cm"] < 0.9 * flat["location_mae_cm"], (flat, cont)
    assert cont["location_median_cm"] <= flat["location_median_cm"] + 1.0


def test_time_shifted_control_is_much_worse(table):
    assert table["control"]["label_shift_s"] >= 60.0
    assert table["time_shifted"]["location_median_running_cm"] > 4 * table["bayes"]["location_median_running_cm"]
    assert table["time_shifted"]["location_median_running_cm"] > 40.0


def test_shifted_priors_rows_equal_the_steps_run_by_hand(session, table):
    cfg = BayesConfig()
    run = prepare(session, cfg)
    t = run.decode_times("test")
    assert table["n_windows"] == len(t) and (table["test_from_s"], table["test_to_s"]) == (t[0] - cfg.window_s, t[-1])
    labels, epochs = position_labels(session, t), running_epochs(session, t, cfg.epochs_attr)
    maps = {False: fit(run), True: fit(run, shift_samples(run))}
    for key, continuity, shifted in (("flat_prior", False, False), ("continuity", True, False),
                                     ("flat_prior_time_shifted", False, True), ("continuity_time_shifted", True, True)):
        r = dataclasses.replace(run, config=dataclasses.replace(cfg, continuity=continuity))
        assert table[key] == scores(decodes_from_posterior(r, t, posterior(r, maps[shifted], t), labels), cfg.min_speed_mps, epochs), key
    assert table["continuity_time_shifted"] == table["time_shifted"] and table["continuity"] == table["bayes"]
    assert table["flat_prior_time_shifted"]["location_median_running_cm"] > 4 * table["flat_prior"]["location_median_running_cm"]
    assert "flat, time-shifted" in format_table(table)


@pytest.mark.parametrize("continuity", [False, True])
def test_decodes_are_causal(session, continuity):
    run = prepare(session, BayesConfig(continuity=continuity))
    maps = fit(run)
    t = run.decode_times("test")
    cut = t[len(t) // 2]
    s = run.spikes
    early = s.times_s <= cut
    truncated = dataclasses.replace(run, spikes=Units(s.times_s[early], s.unit[early], s.names, s.quality))
    full = decodes_from_posterior(run, t, posterior(run, maps, t), None)
    part = decodes_from_posterior(truncated, t, posterior(truncated, maps, t), None)
    before = t <= cut
    for name in ("x", "y", "speed", "direction"):
        assert np.array_equal(getattr(full, name)[before], getattr(part, name)[before]), name
    assert not np.array_equal(full.x[~before], part.x[~before])


def test_test_windows_share_no_spike_with_the_training_part(session):
    run = prepare(session, BayesConfig())
    t = run.decode_times("test")
    assert t[0] - run.config.window_s >= run.split_s - 1e-9
    assert np.allclose(np.diff(t), run.config.step_s)


def test_readable_errors(session):
    with pytest.raises(BayesError, match="maze skeleton"):
        prepare(dataclasses.replace(session, maze=None), BayesConfig())
    with pytest.raises(BayesError, match="nothing to decode"):
        prepare(dataclasses.replace(session, truth={}), BayesConfig())
    with pytest.raises(BayesError, match="is the maze in metres"):
        graph_bins(Maze("cm", np.array([[0.0, 0.0], [185.0, 0.0]]), np.array([[0, 1]])), 0.025)
    with pytest.raises(BayesError, match="window_s"):
        BayesConfig(window_s=0.05)
    with pytest.raises(BayesError, match="random_walk_mps"):
        BayesConfig(random_walk_mps=0.0)


def spikes_only(session, tmp_path):
    """The session as a real recording would come: sorted units (its hpc cells) and tracking, no LFP, no truth."""
    run = prepare(session, BayesConfig())
    s = run.spikes
    bare = Session(lfp=None, fs=None, tracking=session.tracking, units=s, maze=session.maze)
    return bare.save(tmp_path / "spikes_only.h5"), s.n_units


def test_cli_decodes_and_maps_a_session_without_lfp(session, tmp_path, capsys):
    path, n_units = spikes_only(session, tmp_path)
    assert main(["decode-bayes", str(path), "--out", str(tmp_path / "dec.csv"), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "time-shifted labels" in out and "continuity prior" in out
    decodes = Decodes.from_csv(tmp_path / "dec.csv")
    table = json.loads((tmp_path / "dec.table.json").read_text())
    assert table["n_windows"] == len(decodes)
    assert table["n_units"] == n_units and "bayes_vs_truth" not in table
    assert table["bayes"]["location_median_running_cm"] < 15.0
    assert main(["map", str(path), "--decoder", "bayes", "--no-continuity", "--bayes-window", "0.25",
                 "--out", str(tmp_path / "map"), "--quiet"]) == 0
    metrics = json.loads((tmp_path / "map" / "metrics.json").read_text())
    assert metrics["source"]["decoder"] == "bayes"
    assert metrics["source"]["config"]["continuity"] is False and metrics["source"]["config"]["window_s"] == 0.25
    assert metrics["steps"] == len(decodes) + 2  # a window 0.25 s shorter starts two 0.125 s steps earlier
    assert metrics["baselines"]["decoded"]["world_mae_cm"] < 40.0


def test_r042_held_out_laps_are_decoded_within_10_cm(tmp_path):
    """The real rat (data/R042): rate maps from its first 14 runs, the last 4 runs decoded; Brown et al. 1998 report
    about 8 cm from 34 cells in an open arena."""
    from brainslam_ti.recording.neuralynx import import_neuralynx

    folder = Path(__file__).resolve().parents[1] / "data" / "R042"
    path, _ = import_neuralynx(folder, tmp_path / "r042.h5", maze=folder / "maze.json")
    with Session.load(path) as s:
        decodes, table = decoder_table(s, BayesConfig())
        laps, _ = decoder_table(s, BayesConfig(running_only=True), controls=False)
        runs = np.asarray(s.attrs["runs_s"])
    inside = (laps.t[:, None] >= runs[:, 0]) & (laps.t[:, None] <= runs[:, 1])
    assert inside.any(axis=1).all() and len(laps) < len(decodes) / 5
    first_of_run = np.flatnonzero(np.diff(inside.argmax(axis=1), prepend=-1))
    assert len(first_of_run) == 4 and np.all(laps.speed[first_of_run] == 0.0)  # each lap's kinematics start afresh
    assert table["running_epochs"] == "runs_s" and table["n_units"] == 67
    assert np.sum(runs[:, 0] >= table["split_s"]) == 4
    cont, flat, shifted = table["continuity"], table["flat_prior"], table["time_shifted"]
    assert cont["n_running"] > 200
    assert cont["location_median_running_cm"] <= 10.0, cont
    assert flat["location_median_running_cm"] <= 12.0, flat
    assert shifted["location_median_running_cm"] > 4 * cont["location_median_running_cm"]


def test_r042_end_to_end_import_and_map_of_its_held_out_laps(tmp_path):
    """The whole stack on the real rat from the command line: import-neuralynx, then map --decoder bayes on the
    held-out runs (rate maps from the first 14 runs). The findings it pins are the README's: the map is scored
    against the projected tracking, its scale is that of the track, and the T-maze's skeleton is a tree."""
    folder = Path(__file__).resolve().parents[1] / "data" / "R042"
    session = tmp_path / "r042.h5"
    assert main(["import-neuralynx", str(folder), "--out", str(session)]) == 0
    out = tmp_path / "map"
    assert main(["map", str(session), "--decoder", "bayes", "--runs-only", "--out", str(out), "--quiet"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["source"]["decoder"] == "bayes" and metrics["steps"] > 200
    full, base = metrics["modes"]["full"], metrics["baselines"]
    assert base["decoded"]["world_mae_cm"] < 25.0  # the decodes of the laps (README: 14.8 cm)
    assert 0.5 < full["final"]["scale_factor"] < 1.5 and np.isfinite(full["final"]["world_mae_cm"])
    assert full["final"]["world_mae_cm"] < 0.5 * metrics["modes"]["odometry_only"]["final"]["world_mae_cm"]
    for name in ("map.png", "experience_map.json", "trajectory.tum", "decodes.csv"):
        assert (out / name).exists(), name
    # map.png draws the best offline baseline beside the map exactly when it beats the map (RatSLAM does not use
    # the skeleton, so the skeleton HMM is not among them)
    better = min(base[n]["world_mae_cm"] for n in ("rts_smoother", "grid_hmm")) < full["final"]["world_mae_cm"]
    assert better == (not metrics["comparison"]["final_vs_offline"]["slam_better"])
    baseline_pixels = np.all(cv2.imread(str(out / "map.png")) == BASELINE_COLOUR, axis=2).sum()
    assert (baseline_pixels > 500) if better else (baseline_pixels == 0)
    assert metrics["running"]["steps"] > 200  # the running steps of the held-out runs are scored apart


def test_r042_pose_graph_statistics_from_the_runs_before_the_held_out_ones(tmp_path):
    """--pg-statistics validation with the spike decoder: the pose graph's decode s.d. and odometry variance are
    those of the decodes of runs 11-14 (rate maps from runs 1-10), never of the held-out runs 15-18; with them
    the final map beats the RTS smoother of the same decodes while the rat runs (bench_real: 6.4 against 8.0 cm)."""
    pytest.importorskip("gtsam")
    from brainslam_ti.recording.neuralynx import import_neuralynx
    from brainslam_ti.slam.posegraph import decode_statistics

    folder = Path(__file__).resolve().parents[1] / "data" / "R042"
    path, _ = import_neuralynx(folder, tmp_path / "r042.h5", maze=folder / "maze.json")
    out = tmp_path / "map"
    assert main(["map", str(path), "--decoder", "bayes", "--test-runs", "4", "--runs-only", "--backend", "pose-graph",
                 "--pg-statistics", "validation", "--out", str(out), "--quiet"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    with Session.load(path) as s:
        starts = np.sort(np.asarray(s.attrs["runs_s"])[:, 0])
        validation, _ = decoder_table(s, BayesConfig(test_from_s=float(starts[10]), test_to_s=float(starts[14]),
                                                     running_only=True), controls=False)
    expected = decode_statistics(validation)
    stats = metrics["posegraph_statistics"]
    for key in ("decode_sd_m", "odometry_var_m2ps"):
        assert stats[key] == pytest.approx(expected[key], rel=1e-9)
    assert validation.t[-1] < starts[14] and stats["decode_sd_m"] < 0.05  # a few cm on the track, not the fixed 11
    running = metrics["running"]
    assert running["modes"]["pose_graph"]["final"] < running["baselines"]["rts_smoother"]


def test_r042_map_without_tracking_in_the_test_part_draws_no_baseline(tmp_path):
    """R042 with its tracking blanked from the held-out runs on: the rate maps still come from runs 1-14, but the
    decodes have no reference, so nothing is scored and map.png draws the map alone (no baseline, no legend)."""
    from brainslam_ti.recording.neuralynx import import_neuralynx

    folder = Path(__file__).resolve().parents[1] / "data" / "R042"
    path, _ = import_neuralynx(folder, tmp_path / "r042.h5", maze=folder / "maze.json")
    with Session.load(path) as s:
        split = float(np.sort(np.asarray(s.attrs["runs_s"])[:, 0])[-4])
        xy = s.tracking.xy.copy()
        xy[s.tracking.t >= split - 1.0] = np.nan
        blind = Session(lfp=None, fs=None, tracking=Tracking(s.tracking.t, xy), units=s.units, maze=s.maze, attrs=dict(s.attrs))
    blind.save(tmp_path / "blind.h5")
    out = tmp_path / "map"
    assert main(["map", str(tmp_path / "blind.h5"), "--decoder", "bayes", "--test-runs", "4", "--runs-only",
                 "--out", str(out), "--quiet"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert "baselines" not in metrics and "running" not in metrics
    image = cv2.imread(str(out / "map.png"))
    assert image is not None and not np.all(image == BASELINE_COLOUR, axis=2).any()
