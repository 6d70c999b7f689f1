"""The novel-maze map and train-odometry take the session options every command takes (--maze, --fs, --device,
--seed) and the novel map writes trajectory.csv and the TUM files like `map` (on test_novel's session pair)."""

import json
import shutil

import h5py
import numpy as np
import pytest
import torch

from brainslam_ti.cli import main as cli
from brainslam_ti.decoders.odometry import OdometryModel
from brainslam_ti.pipelines.map import TRAJECTORY_HEADER
from test_novel import _without_run_details, novel_pair  # noqa: F401 (the module fixture)


def _metrics(folder):
    metrics = json.loads((folder / "metrics.json").read_text())
    for mode in metrics.get("modes", {}).values():
        mode.pop("runtime_s")
    return _without_run_details(metrics)


@pytest.mark.slow
def test_novel_map_takes_the_session_options_and_writes_its_trajectory_like_map(novel_pair, tmp_path, capsys):
    root, _, b, model = novel_pair
    no_maze = tmp_path / "B_no_maze.h5"
    shutil.copy(b, no_maze)
    with h5py.File(no_maze, "a") as f:
        del f.attrs["maze"]
    args = ["--model", str(model), "--odometry", str(root / "A.odometry.npz"), "--view-cells", "lfp", "--quiet"]
    assert cli(["map", str(b), "--out", str(tmp_path / "own"), *args]) == 0
    assert cli(["map", str(no_maze), "--out", str(tmp_path / "given"), "--maze", str(root / "plus.json"), *args]) == 0
    own, given = _metrics(tmp_path / "own"), _metrics(tmp_path / "given")
    assert "topology" in own["modes"]["lfp"]  # scored on the maze: without one there is no topology
    assert given == own  # --maze stands in for the file's maze attribute

    out = tmp_path / "own"
    assert (out / "trajectory.csv").read_text().splitlines()[0] == TRAJECTORY_HEADER
    rows = np.loadtxt(out / "trajectory.csv", delimiter=",", skiprows=1)
    decodes = np.genfromtxt(out / "decodes.csv", delimiter=",", names=True)
    assert len(rows) == own["steps"] == len(decodes)
    np.testing.assert_allclose(rows[:, 1], decodes["t"], atol=1e-6)
    np.testing.assert_allclose(rows[:, 9], decodes["ref_x"], atol=1e-6)  # ref_x: B's truth (scoring only)
    aligned, ref = rows[:, 7:9], rows[:, 9:11]
    # the aligned columns are the similarity fit the metrics score: its RMSE is the lfp map's similarity ATE
    rmse_cm = 100 * np.sqrt(np.mean(np.sum((aligned - ref) ** 2, axis=1)))
    assert abs(rmse_cm - own["modes"]["lfp"]["final"]["similarity_rmse_cm"]) < 0.05
    tum = np.loadtxt(out / "trajectory.tum")
    reference = np.loadtxt(out / "reference.tum")
    assert tum.shape == reference.shape == (len(rows), 8)
    np.testing.assert_allclose(tum[:, 1:3], rows[:, 2:4], atol=1e-5)  # the final map as built (x, y)
    np.testing.assert_allclose(reference[:, 1:3], ref, atol=1e-5)
    assert (out / "trajectory_online.tum").exists() and (out / "experience_map.g2o").exists()
    assert not list(out.glob(".staging-*"))

    # --fs and --device reach the session and the decoder: a rate the file contradicts and an absent device
    capsys.readouterr()
    assert cli(["map", str(b), "--out", str(tmp_path / "fs"), "--fs", "1234", *args]) != 0
    assert "fs" in capsys.readouterr().err
    if not torch.cuda.is_available():
        assert cli(["map", str(b), "--out", str(tmp_path / "cuda"), "--device", "cuda", *args]) != 0
        assert "--device cuda" in capsys.readouterr().err


@pytest.mark.slow
def test_train_odometry_takes_the_maze_and_the_sample_rate(novel_pair, tmp_path, capsys):
    root, a, _, model = novel_pair
    common = ["--model", str(model), "--quiet"]
    assert cli(["train-odometry", str(a), "--out", str(tmp_path / "own.npz"), *common]) == 0
    assert cli(["train-odometry", str(a), "--out", str(tmp_path / "plus.npz"), "--maze", str(root / "plus.json"), *common]) == 0
    own, plus = OdometryModel.load(tmp_path / "own.npz"), OdometryModel.load(tmp_path / "plus.npz")
    # labels projected onto another skeleton are other labels: another fit
    assert not np.allclose(own.weights, plus.weights)
    np.testing.assert_array_equal(own.weights, OdometryModel.load(root / "A.odometry.npz").weights)
    capsys.readouterr()
    assert cli(["train-odometry", str(a), "--out", str(tmp_path / "fs.npz"), "--fs", "1234", *common]) != 0
    assert "fs" in capsys.readouterr().err and not (tmp_path / "fs.npz").exists()
