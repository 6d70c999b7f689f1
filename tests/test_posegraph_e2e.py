"""End to end: `brainslam-ti map --backend pose-graph` on a generated session with the oracle decoder (the
default cnn-like errors) writes what the RatSLAM back end writes, scored the same way, and beats the RTS
smoother and the Kalman filter given the same decodes (the HMM baselines are scored beside them)."""

import csv
import json

import cv2
import numpy as np
import pytest

pytest.importorskip("gtsam")

from brainslam_ti.cli import main as cli  # noqa: E402
from synth.generate import main as generate  # noqa: E402

#: What `map` writes with either back end.
OUTPUTS = ["decodes.csv", "experience_map.json", "experience_map.g2o", "map.png", "map_raw.png", "metrics.json",
           "report.png", "trajectory.csv", "trajectory.tum", "trajectory_online.tum", "reference.tum"]


@pytest.fixture(scope="module")
def pose_graph_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("pg_e2e")
    session = root / "six.h5"
    assert generate(["--out", str(session), "--minutes", "6", "--seed", "7", "--quiet"]) == 0
    out = root / "map"
    assert cli(["map", str(session), "--out", str(out), "--decoder", "oracle", "--segment", "all",
                "--backend", "pose-graph", "--quiet"]) == 0
    return out


def test_pose_graph_map_writes_every_output_and_beats_the_smoothers(pose_graph_run):
    out = pose_graph_run
    assert sorted(p.name for p in out.iterdir()) == sorted(OUTPUTS)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["backend"] == "pose-graph" and metrics["drawn_mode"] == "pose_graph"
    assert set(metrics["modes"]) == {"pose_graph", "pg_no_skeleton", "pg_dec_closures"}
    main, base = metrics["modes"]["pose_graph"], metrics["baselines"]
    # the written trajectory is the one scored
    with open(out / "trajectory.csv") as f:
        rows = list(csv.DictReader(f))
    xy = np.array([[float(r["x"]), float(r["y"])] for r in rows])
    ref = np.array([[float(r["ref_x"]), float(r["ref_y"])] for r in rows])
    assert main["final"]["world_mae_cm"] == pytest.approx(100 * np.linalg.norm(xy - ref, axis=1).mean(), rel=1e-4)
    emap = json.loads((out / "experience_map.json").read_text())
    assert len(emap["nodes"]) == main["nodes"]["count"]
    # the point of the back end: better than the smoother and the filter of the same decodes
    assert main["final"]["world_mae_cm"] < 0.9 * base["rts_smoother"]["world_mae_cm"]
    assert main["online"]["world_mae_cm"] < 0.95 * base["kalman_filter"]["world_mae_cm"]
    # it uses the skeleton, so it is compared with the best offline baseline, the skeleton HMM's included (which
    # beats it on held-out seeds: tools/figures/bench_posegraph_report.md)
    best = min(base[n]["world_mae_cm"] for n in ("rts_smoother", "grid_hmm", "skeleton_hmm"))
    assert metrics["comparison"]["final_vs_offline"]["baseline"] == best
    assert cv2.imread(str(out / "map.png")) is not None and cv2.imread(str(out / "report.png")) is not None


def test_batch_runs_the_pose_graph(tmp_path):
    from lap_session import lap_session

    session = tmp_path / "laps.h5"
    lap_session(minutes=1.0).save(session)
    out = tmp_path / "batch"
    assert cli(["batch", str(session), "--out", str(out), "--decoder", "oracle", "--backend", "pose-graph",
                "--jobs", "1", "--quiet"]) == 0
    with open(out / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["mode"] for r in rows] == ["pose_graph", "pg_no_skeleton", "pg_dec_closures"]
    metrics = json.loads((out / "laps" / "metrics.json").read_text())
    assert metrics["backend"] == "pose-graph"
    assert float(rows[0]["final_world_mae_cm"]) == pytest.approx(metrics["modes"]["pose_graph"]["final"]["world_mae_cm"])


def test_no_skeleton_withholds_the_maze_and_estimates_it(pose_graph_run, tmp_path):
    """--no-skeleton: the pose graph maps without the maze, the scoring keeps it, and maze_estimate.json is the
    skeleton fitted to the final map, scored in metrics.json against the true maze."""
    from brainslam_ti.recording.maze import Maze
    from brainslam_ti.recording.maze_fit import compare_mazes
    from brainslam_ti.recording.session import Session

    session = pose_graph_run.parent / "six.h5"
    out = tmp_path / "withheld"
    assert cli(["map", str(session), "--out", str(out), "--decoder", "oracle", "--segment", "all",
                "--backend", "pose-graph", "--no-skeleton", "--quiet"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["skeleton_to_backend"] is False
    assert set(metrics["modes"]) == {"pose_graph", "pg_dec_closures"}  # the main run is the no-skeleton one
    assert "skeleton_hmm" in metrics["baselines"]  # scored with the maze ...
    assert metrics["comparison"]["final_vs_offline"]["best_baseline"] != "skeleton_hmm"  # ... but not compared with it
    # the map without the skeleton is the one the full run made as its no-skeleton ablation
    full = json.loads((pose_graph_run / "metrics.json").read_text())
    assert metrics["modes"]["pose_graph"]["final"]["world_mae_cm"] == pytest.approx(
        full["modes"]["pg_no_skeleton"]["final"]["world_mae_cm"], rel=1e-9)
    with Session.load(session) as s:
        true_maze = s.maze
    fitted = Maze.from_json(out / "maze_estimate.json")
    assert metrics["maze_estimate"]["vs_true"] == compare_mazes(fitted, true_maze)
    with open(out / "trajectory.csv") as f:
        xy = np.array([[float(r["x"]), float(r["y"])] for r in csv.DictReader(f)])
    # the estimate lies on the map: most map positions are within a track width of its skeleton
    assert np.median(fitted.project(xy).distance) < 0.1
    # and it is the maze: its junctions, and its track length within 15 %
    vs = metrics["maze_estimate"]["vs_true"]
    assert vs["junctions"] == vs["true_junctions"] == 2
    assert vs["track_length_error"] < 0.15


def test_map_without_a_maze_estimates_one(tmp_path):
    """A session without a maze (figure-8 laps, small white decode errors): the pose graph still writes
    maze_estimate.json, with nothing to score it against in metrics.json; against the figure-8 it ran on, it
    has the two junctions and the three corridors (1.7, 3.0 and 3.0 m) within 5 %."""
    from lap_session import lap_session

    from brainslam_ti.recording.maze import Maze
    from brainslam_ti.recording.maze_fit import compare_mazes

    session = tmp_path / "laps.h5"
    lap = lap_session(minutes=2.0)
    lap.maze = None
    lap.save(session)
    out = tmp_path / "o"
    assert cli(["map", str(session), "--out", str(out), "--decoder", "oracle", "--oracle-noise", "white:pos=0.03,speed=0.02,dir=10",
                "--segment", "all", "--backend", "pose-graph", "--quiet"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert "vs_true" not in metrics["maze_estimate"] and metrics["skeleton_to_backend"] is False
    vs = compare_mazes(Maze.from_json(out / "maze_estimate.json"), Maze.default())
    assert vs["junctions"] == 2 and vs["dead_ends"] == 0 and metrics["maze_estimate"]["junctions"] == 2
    assert vs["max_corridor_length_error"] is not None and vs["max_corridor_length_error"] < 0.05


def test_pose_graph_statistics_from_the_training_split(pose_graph_run, tmp_path):
    """--pg-statistics validation: the decode s.d. and odometry variance the pose graph uses are measured on
    the oracle's stream over the training split, not the fixed defaults; the CNN is refused (its validation
    decodes are not kept)."""
    from brainslam_ti.decoders.oracle import OracleConfig, oracle_stream
    from brainslam_ti.pipelines.map import MapConfig
    from brainslam_ti.recording.session import Session
    from brainslam_ti.slam.posegraph import decode_statistics

    session = pose_graph_run.parent / "six.h5"
    out = tmp_path / "validation"
    assert cli(["map", str(session), "--out", str(out), "--decoder", "oracle", "--backend", "pose-graph",
                "--pg-statistics", "validation", "--quiet"]) == 0
    stats = json.loads((out / "metrics.json").read_text())["posegraph_statistics"]
    with Session.load(session) as s:
        expected = decode_statistics(oracle_stream(s, OracleConfig(), stop_s=0.8 * s.duration_s))
    assert stats["used"] == ["decode_sd_m", "odometry_var_m2ps"]
    for key in ("decode_sd_m", "odometry_var_m2ps"):
        assert stats[key] == pytest.approx(expected[key], rel=1e-12)
    with pytest.raises(ValueError, match="oracle or bayes"):
        MapConfig(decoder="cnn", backend="pose-graph", pg_statistics="validation")
