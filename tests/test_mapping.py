"""`brainslam-ti map` on a hand-made figure-8 lap session with the oracle decoder."""

import csv
import json

import cv2
import numpy as np
import pytest

from brainslam_ti.cli import main
from brainslam_ti.session import Session
from lap_session import lap_session


@pytest.fixture(scope="module")
def lap_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("lap") / "lap.h5"
    lap_session(minutes=1.5).save(path)
    return path


def test_map_oracle_writes_every_output(lap_file, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["map", str(lap_file), "--out", str(out), "--decoder", "oracle", "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "SLAM MAE (cm)" in printed and "improved" in printed and "paper" in printed
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(["decodes.csv", "experience_map.json", "map.png", "map_raw.png", "metrics.json", "report.png", "trajectory.csv"])
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["modes"]) == {"improved", "paper", "no_loop_closure"}
    steps = metrics["steps"]
    assert steps == int(90 / 0.032)
    with open(out / "trajectory.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == steps and set(rows[0]) >= {"t", "x", "y", "theta", "aligned_x", "aligned_y", "ref_x", "ref_y"}
    emap = json.loads((out / "experience_map.json").read_text())
    assert len(emap["nodes"]) == metrics["modes"]["improved"]["nodes"]["count"]
    assert all(0 <= link["source"] < len(emap["nodes"]) for link in emap["links"])
    # the decoded-position baseline of 3 cm per-axis noise: Rayleigh mean 3 * sqrt(pi / 2) cm
    assert metrics["modes"]["paper"]["decoded_positions"]["mae_cm"] == pytest.approx(3.76, rel=0.05)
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
    assert list(out.iterdir()) == []
