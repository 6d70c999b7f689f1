"""tools/decoder_seed_spread.py: pooling bench_decoder25 runs over training seeds."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import decoder_seed_spread as spread  # noqa: E402


def _run(folder: Path, train_seed: int, location: dict, steps: int = 16000) -> Path:
    rows = {s: {k: 1.0 for k in spread.FIGURES} | {"location_mae_cm": v} for s, v in location.items()}
    folder.mkdir()
    (folder / "summary.json").write_text(json.dumps({"steps": steps, "train_minutes": None, "session_minutes": 25.0,
                                                     "preset": "cpu", "train_seed": train_seed, "seeds": rows}))
    return folder


def test_pooled_location_is_the_mean_of_session_means_with_a_t_interval_over_sessions(tmp_path, capsys):
    a = _run(tmp_path / "a", 0, {"1000": 10.0, "1001": 20.0, "1002": 14.0})
    b = _run(tmp_path / "b", 1, {"1000": 14.0, "1001": 16.0, "1002": 18.0})
    p = spread.pool(spread.load_runs([a, b]))["location_mae_cm"]
    assert p["per_session"] == {"1000": 12.0, "1001": 18.0, "1002": 16.0}
    assert p["mean"] == pytest.approx(46.0 / 3)
    # t(0.975, 2 dof) = 4.302653; s.d. of (12, 18, 16) = sqrt(28 / 3)
    assert p["half"] == pytest.approx(4.302653 * np.sqrt(28.0 / 3.0) / np.sqrt(3.0), rel=1e-5)
    assert p["per_train_seed"] == {"0": pytest.approx(44.0 / 3), "1": 16.0}
    # per session s.d. across the two runs |a - b| / sqrt(2): 2.83, 2.83, 2.83
    assert p["rms_spread"] == pytest.approx(np.sqrt(8.0))
    assert spread.main([str(a), str(b), "--json", str(tmp_path / "out.json")]) == 0
    assert "location_mae_cm" in capsys.readouterr().out
    assert json.loads((tmp_path / "out.json").read_text())["figures"]["location_mae_cm"]["mean"] == pytest.approx(46.0 / 3)


def test_a_figure_some_runs_lack_is_pooled_over_the_runs_that_hold_it(tmp_path):
    a = _run(tmp_path / "a", 0, {"1000": 10.0, "1001": 20.0})
    b = _run(tmp_path / "b", 1, {"1000": 14.0, "1001": 16.0})
    summary = json.loads((b / "summary.json").read_text())
    for row in summary["seeds"].values():
        del row["control_location_mae_cm"]  # the control trained for training seed 0 only
        del row["track_location_mae_cm"]
    summary["seeds"]["1000"]["knn_location_mae_cm"] = 3.0
    (b / "summary.json").write_text(json.dumps(summary))
    a_summary = json.loads((a / "summary.json").read_text())
    for row in a_summary["seeds"].values():
        del row["track_location_mae_cm"]
    (a / "summary.json").write_text(json.dumps(a_summary))
    pooled = spread.pool(spread.load_runs([a, b]))
    assert pooled["control_location_mae_cm"]["per_train_seed"] == {"0": 1.0} and pooled["control_location_mae_cm"]["runs"] == 1
    assert "track_location_mae_cm" not in pooled  # no run measured it
    assert pooled["knn_location_mae_cm"]["per_session"] == {"1000": 2.0, "1001": 1.0}


@pytest.mark.parametrize("second, fragment", [
    ({"train_seed": 0}, "distinct training seeds"),
    ({"steps": 8000}, "differ in steps"),
    ({"location": {"1000": 1.0}}, "different held-out seeds"),
])
def test_runs_that_do_not_pool_are_refused_by_name(tmp_path, second, fragment):
    a = _run(tmp_path / "a", 0, {"1000": 10.0, "1001": 20.0})
    kw = {"train_seed": 1, "location": {"1000": 10.0, "1001": 20.0}} | second
    b = _run(tmp_path / "b", kw["train_seed"], kw["location"], steps=kw.get("steps", 16000))
    with pytest.raises(SystemExit, match=fragment):
        spread.load_runs([a, b])
    with pytest.raises(SystemExit, match="no summary.json"):
        spread.load_runs([a, tmp_path / "missing"])


@pytest.mark.parametrize("text", ["{not json", "[]", '{"seeds": {}}', '{"seeds": {"a": {}}}'])
def test_a_file_that_is_not_a_summary_is_refused_by_name(tmp_path, text):
    a = _run(tmp_path / "a", 0, {"1000": 10.0})
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "summary.json").write_text(text)
    with pytest.raises(SystemExit, match="not a bench_decoder25 summary"):
        spread.load_runs([a, bad])


def test_the_output_may_not_overwrite_an_input(tmp_path, capsys):
    a = _run(tmp_path / "a", 0, {"1000": 10.0, "1001": 20.0})
    before = (a / "summary.json").read_text()
    with pytest.raises(SystemExit) as exc:
        spread.main([str(a), "--json", str(a / "summary.json")])
    assert exc.value.code == 2 and "one of the inputs" in capsys.readouterr().err
    assert (a / "summary.json").read_text() == before
