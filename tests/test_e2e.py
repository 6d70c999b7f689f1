"""End to end on generated sessions: python -m synth.generate, then brainslam-ti map (CNN and oracle).

The oracle bounds are the project's targets for the SLAM back end (issue: `brainslam-ti map`).
"""

import csv
import json

import cv2
import numpy as np
import pytest

from brainslam_ti.cli import main as cli
from synth.generate import main as generate


@pytest.fixture(scope="module")
def short_session(tmp_path_factory):
    path = tmp_path_factory.mktemp("e2e") / "short.h5"
    assert generate(["--out", str(path), "--minutes", "4", "--seed", "11", "--quiet"]) == 0
    return path


@pytest.fixture(scope="module")
def oracle_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e_oracle")
    session = root / "ten.h5"
    assert generate(["--out", str(session), "--minutes", "10", "--seed", "5", "--quiet"]) == 0
    out = root / "map"
    assert cli(["map", str(session), "--out", str(out), "--decoder", "oracle", "--quiet"]) == 0
    return out


def test_cnn_map_writes_outputs_and_its_decoder_beats_the_time_shifted_control(short_session, tmp_path):
    out = tmp_path / "cnn"
    assert cli(["map", str(short_session), "--out", str(out), "--epochs", "2", "--quiet"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    cnn = metrics["source"]["table"]["cnn"]
    assert (out / "model.pt").exists()
    with open(out / "decodes.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == metrics["steps"] and float(rows[-1]["t"]) > float(rows[0]["t"])
    for name in ("map.png", "map_raw.png", "report.png"):
        assert cv2.imread(str(out / name)) is not None
    assert set(metrics["baselines"]) == {"decoded", "kalman_filter", "front_end", "rts_smoother", "grid_hmm_filter", "grid_hmm", "skeleton_hmm_filter", "skeleton_hmm"}

    # the model trained by `map` serves `brainslam-ti decode`; --table, --no-plots and --controls as a user
    # passes them: the same model family trained as long on labels shifted >= 60 s decodes far worse
    decoded, table_path = tmp_path / "dec" / "decodes.csv", tmp_path / "dec" / "table.json"
    assert cli(["decode", str(short_session), "--model", str(out / "model.pt"), "--out", str(decoded),
                "--table", str(table_path), "--no-plots", "--controls", "--quiet"]) == 0
    table = json.loads(table_path.read_text())
    assert table["cnn"]["location_mae_cm"] == pytest.approx(cnn["location_mae_cm"], rel=1e-6)
    assert table["cnn"]["location_mae_cm"] < table["time_shifted"]["location_mae_cm"]
    assert sorted(p.name for p in decoded.parent.iterdir()) == ["decodes.control.pt", "decodes.csv", "decodes.track.csv", "table.json"]
    assert table["track_filter"]["n_scored"] == table["cnn"]["n_scored"]  # the test part, through the track filter


def test_oracle_slam_meets_its_bounds(oracle_run):
    """The oracle's default noise is cnn-like (perturb.CNN_LIKE, fitted to a CNN's decodes of a realistic
    session): 13 cm per axis while running, 15 % of decodes more than 40 cm off in stretches of seconds, a 16 %
    speed underestimate, 50-degree direction errors. Under it (as under the CNN's own decodes) loop closure is no
    better than fusing the decodes alone (measured when written: full final map 30.3 cm world MAE, the decodes
    32.2, the RTS smoother 27.0), so these bounds hold the map to the decodes it is built on, to what dead
    reckoning cannot do and to few wrong links, and rank nothing else."""
    metrics = json.loads((oracle_run / "metrics.json").read_text())
    assert metrics["source"]["noise"] == "cnn-like" and metrics["source"]["step_s"] == 0.125
    modes, base = metrics["modes"], metrics["baselines"]
    full = modes["full"]
    for name in modes:
        for part in ("final", "online"):
            assert all(np.isfinite(v) for v in modes[name][part].values()), (name, part)
    # the map is about as good as the decodes it is built on, and its scale no further off than theirs
    assert full["final"]["world_mae_cm"] < 1.2 * base["decoded"]["world_mae_cm"]
    assert full["online"]["world_mae_cm"] < 1.2 * base["decoded"]["world_mae_cm"]
    assert abs(full["final"]["scale_factor"] - 1) < abs(base["decoded"]["scale_factor"] - 1) + 0.05
    # few links join places more than 20 cm apart in truth
    assert full["links"]["erroneous"] <= 0.05 * full["links"]["count"]
    assert full["loop_closure"]["events"] > 0 and 0 <= full["loop_closure"]["precision"] <= 1
    # odometry alone drifts, and without the position priors the map drifts too: the full system holds it
    # (physical facts of dead reckoning, true whatever the decode noise)
    assert full["final"]["world_mae_cm"] < 0.5 * modes["odometry_only"]["final"]["world_mae_cm"]
    assert full["final"]["world_mae_cm"] < 0.6 * modes["no_priors"]["final"]["world_mae_cm"]
    # every baseline is scored the same ways, and the comparison is stated whichever way it falls
    for name in base:
        assert set(base[name]) == set(full["final"])
    assert {"online_vs_causal", "final_vs_offline"} <= set(metrics["comparison"])


def test_oracle_map_pictures(oracle_run):
    image = cv2.imread(str(oracle_run / "map.png"))
    h, w, _ = image.shape
    assert h > 500 and w > 400 and image.std() > 20
    skeleton = np.all(image == (200, 200, 200), axis=2)
    assert skeleton.mean() > 0.01  # the true skeleton is drawn
    nodes = (image[:, :, 2] > 150) & (image[:, :, 0] < 80) & (image[:, :, 1] < 80)
    assert nodes.sum() > 100  # experience nodes are drawn
    report = cv2.imread(str(oracle_run / "report.png"))
    assert report.shape[0] > 500 and report.std() > 10
