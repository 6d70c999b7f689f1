"""End to end: `brainslam-ti map --backend pose-graph` on a generated session with the oracle decoder (the
default cnn-like errors) writes what the RatSLAM back end writes, scored the same way, and beats the RTS
smoother and the Kalman filter given the same decodes."""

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
    assert metrics["comparison"]["final_vs_offline"]["slam_better"]
    assert cv2.imread(str(out / "map.png")) is not None and cv2.imread(str(out / "report.png")) is not None


def test_lfp_view_cells_refuse_the_pose_graph(pose_graph_run, tmp_path, capsys):
    session = pose_graph_run.parent / "six.h5"
    assert cli(["map", str(session), "--out", str(tmp_path / "o"), "--view-cells", "lfp", "--backend", "pose-graph",
                "--quiet"]) == 2
    assert "--view-cells lfp runs the RatSLAM back end only" in capsys.readouterr().err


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
