"""`brainslam-ti map` on a hand-made figure-8 lap session with the oracle decoder."""

import csv
import json

import cv2
import numpy as np
import pytest

from brainslam_ti.cli import main
from brainslam_ti.recording.session import Session
from lap_session import lap_session


@pytest.fixture(scope="module")
def lap_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("lap") / "lap.h5"
    lap_session(minutes=1.5).save(path)
    return path


def test_map_oracle_writes_every_output(lap_file, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["map", str(lap_file), "--out", str(out), "--decoder", "oracle", "--segment", "all", "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "causal (online) estimates" in printed and "offline estimates" in printed
    assert "rts_smoother" in printed and "full (online)" in printed and "paper (final map)" in printed
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(["decodes.csv", "experience_map.json", "experience_map.g2o", "map.png", "map_raw.png", "metrics.json",
                            "report.png", "trajectory.csv", "trajectory.tum", "trajectory_online.tum", "reference.tum"])
    text = (out / "metrics.json").read_text()
    metrics = json.loads(text, parse_constant=lambda c: pytest.fail(f"metrics.json holds a bare {c}"))
    assert set(metrics["modes"]) == {"full", "no_loop_closure", "no_priors", "odometry_only", "paper"}
    assert set(metrics["baselines"]) == {"decoded", "kalman_filter", "front_end", "rts_smoother", "grid_hmm_filter", "grid_hmm", "skeleton_hmm_filter", "skeleton_hmm"}
    steps = metrics["steps"]
    assert steps == int(90 / 0.125)  # the oracle decodes at the CNN's step
    assert metrics["source"]["noise"] == "cnn-like" and metrics["source"]["step_s"] == 0.125
    with open(out / "trajectory.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == steps and set(rows[0]) >= {"t", "x", "y", "theta", "online_x", "online_y", "aligned_x", "aligned_y", "ref_x", "ref_y"}
    emap = json.loads((out / "experience_map.json").read_text())
    full = metrics["modes"]["full"]
    assert len(emap["nodes"]) == full["nodes"]["count"]
    assert all(0 <= link["source"] < len(emap["nodes"]) for link in emap["links"])
    # the scores in metrics.json are those of the written trajectory: recompute the final map's world MAE
    xy = np.array([[float(r["x"]), float(r["y"])] for r in rows])
    ref = np.array([[float(r["ref_x"]), float(r["ref_y"])] for r in rows])
    assert full["final"]["world_mae_cm"] == pytest.approx(100 * np.linalg.norm(xy - ref, axis=1).mean(), rel=1e-4)
    # the running medians: steps whose tracked speed is at least 5 cm/s (a lap session has no run intervals)
    ref_speed = np.array([float(r["ref_speed"]) for r in csv.DictReader(open(out / "decodes.csv"))])
    running = ref_speed >= 0.05
    assert 0 < metrics["running"]["steps"] == running.sum() <= steps
    assert metrics["running"]["modes"]["full"]["final"] == pytest.approx(100 * np.median(np.linalg.norm(xy - ref, axis=1)[running]), rel=1e-4)
    online = np.array([[float(r["online_x"]), float(r["online_y"])] for r in rows])
    assert full["online"]["world_mae_cm"] == pytest.approx(100 * np.linalg.norm(online - ref, axis=1).mean(), rel=1e-4)
    # the comparison states the full system against the best baseline of each causality
    comp = metrics["comparison"]
    # (the skeleton HMM uses the maze, which the SLAM does not: it is scored and marked, not compared)
    base = metrics["baselines"]
    causal = min(("decoded", "kalman_filter", "front_end", "grid_hmm_filter"), key=lambda n: base[n]["world_mae_cm"])
    offline = min(("rts_smoother", "grid_hmm"), key=lambda n: base[n]["world_mae_cm"])
    assert comp["online_vs_causal"]["best_baseline"] == causal and comp["final_vs_offline"]["best_baseline"] == offline
    assert comp["final_vs_offline"]["slam_better"] == (full["final"]["world_mae_cm"] < base[offline]["world_mae_cm"])
    assert "skeleton_hmm*" in printed and "uses the maze skeleton" in printed
    assert "place_recognition" in full and "place_recognition" not in metrics["modes"]["odometry_only"]
    image = cv2.imread(str(out / "map.png"))
    assert image is not None and image.shape[0] > 400 and image.shape[1] > 300
    skeleton = np.all(image == (200, 200, 200), axis=2).mean()
    assert 0.005 < skeleton < 0.5  # the true skeleton is drawn but does not fill the picture
    report = cv2.imread(str(out / "report.png"))
    assert report is not None and report.std() > 10


def test_map_failure_leaves_nothing(tmp_path, capsys):
    no_truth = tmp_path / "plain.h5"
    Session(lfp=np.zeros((5000, 2), np.float32), fs=1000.0).save(no_truth)
    out = tmp_path / "run"
    assert main(["map", str(no_truth), "--out", str(out), "--decoder", "oracle", "--quiet"]) == 2
    assert "Truth/pos" in capsys.readouterr().err
    assert not out.exists()  # the folder the failed run made is gone too
    out.mkdir()
    (out / "keep.txt").write_text("a user's file")
    assert main(["map", str(no_truth), "--out", str(out), "--decoder", "oracle", "--quiet"]) == 2
    assert [p.name for p in out.iterdir()] == ["keep.txt"]  # a folder that was there stays, untouched


def test_map_oracle_noise_option(lap_file, tmp_path, capsys):
    out = tmp_path / "white"
    assert main(["map", str(lap_file), "--out", str(out), "--decoder", "oracle", "--oracle-noise",
                 "white:pos=0.05,dir=20", "--seed", "4", "--quiet"]) == 0
    source = json.loads((out / "metrics.json").read_text())["source"]
    assert source["noise"] == "white:pos=0.05,dir=20.0" and source["seed"] == 4
    assert source["noise_parameters"]["direction_noise_rad"] == pytest.approx(np.radians(20))
    with open(out / "decodes.csv") as f:
        rows = list(csv.DictReader(f))
    err = np.array([float(r["x"]) - float(r["ref_x"]) for r in rows])
    assert len(rows) == 144 and err.std() == pytest.approx(0.05, rel=0.15)  # the last 18 s: s.d. known to ~6 %
    capsys.readouterr()
    assert main(["map", str(lap_file), "--out", str(tmp_path / "bad"), "--decoder", "oracle", "--oracle-noise",
                 "cnn-like:colour=1", "--quiet"]) == 2
    assert "unknown noise key 'colour'" in capsys.readouterr().err
