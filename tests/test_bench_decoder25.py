"""tools/bench_decoder25.py --recalibrate: a trained model's s.d. calibrated again by the current rule; the track
filter's row."""

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from test_decoder import FAST, ONE, TINY, tiny_run

from brainslam_ti.decoders.cnn.checkpoint import load_checkpoint, save_checkpoint
from brainslam_ti.decoders.cnn.train import fit
from brainslam_ti.decoders.decodes import Decodes
from brainslam_ti.decoders.table import errors

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import bench_decoder25 as bench  # noqa: E402


def test_recalibrate_replaces_a_stale_calibration_and_refuses_a_model_without_the_sd_head(tmp_path):
    session, model, feats, ckpt = tiny_run(tmp_path, epochs=2)
    fitted = ckpt["best_state"]["sd_scale"].clone()
    stale = load_checkpoint(model)
    stale["best_state"]["sd_scale"].fill_(5.0)  # as if calibrated by another rule
    folder = tmp_path / "seed7"
    folder.mkdir()
    save_checkpoint(folder / "model.pt", stale)
    row = bench.run_seed(session, folder, "cpu", int(stale["step"]), None, 0, recalibrated=True)
    saved = load_checkpoint(folder / "model.pt")
    torch.testing.assert_close(saved["best_state"]["sd_scale"], fitted, rtol=1e-6, atol=0)
    assert saved["step"] == stale["step"]  # not trained again
    # the decodes carry the recalibrated s.d.: fitted / 5 times the stale one
    stale_folder = tmp_path / "stale"
    stale_folder.mkdir()
    save_checkpoint(stale_folder / "model.pt", stale)
    bench.run_seed(session, stale_folder, "cpu", int(stale["step"]), None, 0)
    new, old = (Decodes.from_csv(f / "decodes_all.csv") for f in (folder, stale_folder))
    np.testing.assert_allclose(new.y_sd * 5.0 / fitted[1].item(), old.y_sd, rtol=1e-4)  # y: x errors are rounding
    np.testing.assert_allclose(new.x, old.x, rtol=0, atol=0)
    assert 0.0 <= row["x_within_1sd"] <= 1.0
    tracked = Decodes.from_csv(folder / "decodes_test_track.csv")  # the test part through the causal track filter
    np.testing.assert_array_equal(tracked.t, Decodes.from_csv(folder / "decodes_test.csv").t)
    assert row["track_location_mae_cm"] == pytest.approx(errors(tracked)["location_mae_cm"], abs=1e-3)
    plain = fit(feats, tmp_path / "plain.pt", dataclasses.replace(TINY, sd_head=False), FAST, epochs=1, seed=0,
                progress=False, threads=ONE)
    bare = tmp_path / "bare"
    bare.mkdir()
    save_checkpoint(bare / "model.pt", plain)
    with pytest.raises(SystemExit, match="no s.d. head"):
        bench.run_seed(session, bare, "cpu", int(plain["step"]), None, 0, recalibrated=True)


def test_bad_seeds_and_an_unreadable_model_are_refused_by_name(tmp_path, capsys):
    session, _, _, _ = tiny_run(tmp_path, epochs=1)
    sessions = tmp_path / "sessions"
    sessions.mkdir()
    session.rename(sessions / "seed7_1min.h5")
    with pytest.raises(SystemExit) as exc:
        bench.main(["--seeds", "7,x", "--sessions", str(sessions), "--out", str(tmp_path / "out")])
    assert exc.value.code == 2 and "--seeds must be integers" in capsys.readouterr().err
    (tmp_path / "out" / "seed7").mkdir(parents=True)
    (tmp_path / "out" / "seed7" / "model.pt").write_text("not a checkpoint")
    with pytest.raises(SystemExit, match=r"seed7/model.pt .*(not loaded|not a readable)"):
        bench.main(["--seeds", "7", "--session-minutes", "1", "--sessions", str(sessions), "--out", str(tmp_path / "out"),
                    "--recalibrate"])


def test_a_session_that_fits_no_track_is_refused_by_name(tmp_path, monkeypatch):
    from brainslam_ti.recording.maze_fit import MazeFitError

    def no_track(decodes, features):
        raise MazeFitError("the training positions do not follow a track")

    session, model, _, ckpt = tiny_run(tmp_path, epochs=1)
    folder = tmp_path / "seed7"
    folder.mkdir()
    save_checkpoint(folder / "model.pt", load_checkpoint(model))
    monkeypatch.setattr(bench, "track_filtered", no_track)
    with pytest.raises(SystemExit, match="no track filter: the training positions do not follow a track"):
        bench.run_seed(session, folder, "cpu", int(ckpt["step"]), None, 0)
    assert not (folder / "table.json").exists()

