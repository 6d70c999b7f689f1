"""brainslam-ti batch: map over two tiny oracle sessions, one summary row per session and mode, resume per session."""

import csv
import json

import pytest

from brainslam_ti.benches.batch import session_folders
from brainslam_ti.cli import main
from brainslam_ti.slam.config import PRESETS
from lap_session import lap_session


def read(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def scores(rows):
    """rows without the run times (a session mapped again has the same scores, not the same times)."""
    return [{k: v for k, v in r.items() if "runtime" not in k} for r in rows]


def test_batch_maps_each_session_once_and_summarises(tmp_path, capsys):
    paths = []
    for name, speed in (("slow", 0.2), ("fast", 0.35)):
        paths.append(tmp_path / f"{name}.h5")
        lap_session(minutes=1.0, speed=speed).save(paths[-1])
    out = tmp_path / "batch"
    args = ["batch", *map(str, paths), "--out", str(out), "--decoder", "oracle", "--jobs", "2", "--quiet"]
    assert main(args) == 0
    rows = read(out / "summary.csv")
    assert [(r["session"], r["mode"]) for r in rows] == [(s, m) for s in ("slow", "fast") for m in PRESETS]
    for r in rows:  # each row is that session's map metrics, as map wrote them into its folder
        metrics = json.loads((out / r["session"] / "metrics.json").read_text())
        assert float(r["final_world_mae_cm"]) == pytest.approx(metrics["modes"][r["mode"]]["final"]["world_mae_cm"])
        assert float(r["rts_smoother_world_mae_cm"]) == pytest.approx(metrics["baselines"]["rts_smoother"]["world_mae_cm"])
        assert int(r["steps"]) == metrics["steps"] and r["decoder"] == "oracle"
    # the sessions differ (speed), and the full map is better than odometry alone on both
    by = {(r["session"], r["mode"]): float(r["final_world_mae_cm"]) for r in rows}
    assert by[("slow", "full")] != by[("fast", "full")]
    assert all(by[(s, "full")] < by[(s, "odometry_only")] for s in ("slow", "fast"))
    assert (out / "errors.png").stat().st_size > 0 and (out / "fast" / "map.png").exists()

    # resume: a finished session is not mapped again, a missing one is
    kept = (out / "slow" / "metrics.json").stat().st_mtime_ns
    (out / "fast" / "metrics.json").unlink()
    assert main(args) == 0
    assert (out / "slow" / "metrics.json").stat().st_mtime_ns == kept
    assert scores(read(out / "summary.csv")) == scores(rows)

    # a session that cannot be read is named; the others stay in the summary
    bad = tmp_path / "broken.h5"
    bad.write_text("not a session")
    assert main([*args[:1], str(bad), *args[1:]]) == 2
    err = capsys.readouterr().err
    assert "1 of 3 sessions failed" in err and "broken.h5" in err
    assert scores(read(out / "summary.csv")) == scores(rows)


def test_two_sessions_with_one_name_are_refused(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    for folder in ("a", "b"):
        (tmp_path / folder / "s.h5").write_text("")
    with pytest.raises(ValueError, match="would both map into"):
        session_folders([tmp_path / "a" / "s.h5", tmp_path / "b" / "s.h5"], tmp_path / "out")
    with pytest.raises(FileNotFoundError, match="none.h5"):
        session_folders([tmp_path / "none.h5"], tmp_path / "out")
