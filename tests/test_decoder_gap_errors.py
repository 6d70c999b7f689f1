"""tools/decoder_gap_errors.py: test errors against the time since the place was last seen in the fit windows."""

import json
import math
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from test_decoder import FAST, tiny_run

from brainslam_ti.decoders.cnn.infer import as_decodes, load_for_decoding, predict
from brainslam_ti.decoders.cnn.train import split_validation
from brainslam_ti.decoders.decodes import Decodes

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import decoder_gap_errors as gap  # noqa: E402


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """A bench_decoder25-shaped folder for one tiny session (seed 7, 1 min) and its sessions folder."""
    tmp = tmp_path_factory.mktemp("gap")
    session, model, _, _ = tiny_run(tmp, epochs=2)
    sessions = tmp / "sessions"
    sessions.mkdir()
    shutil.copy(session, sessions / "seed7_1min.h5")
    run = tmp / "run"
    (run / "seed7").mkdir(parents=True)
    shutil.copy(model, run / "seed7" / "model.pt")
    (run / "summary.json").write_text(json.dumps({"session_minutes": 1.0, "seeds": {"7": {}}}))
    net, _, feats = load_for_decoding(sessions / "seed7_1min.h5", run / "seed7" / "model.pt", progress=False)
    every = as_decodes(feats, np.arange(len(feats)), predict(net, feats, np.arange(len(feats))))
    every.to_csv(run / "seed7" / "decodes_all.csv")
    every.slice(int(feats.test_idx[0]), len(every)).to_csv(run / "seed7" / "decodes_test.csv")
    return run, sessions, feats


def test_gap_is_the_time_since_the_last_fit_window_at_that_place():
    t = np.arange(10.0)
    ref = np.array([[0, 0], [1, 0], [0, 0], [1, 0], [2, 0], [2, 0], [0, 0], [1, 0], [3, 0], [0, 0.05]], float)
    g = gap.gaps(t, ref, fit=np.array([0, 1, 2, 3]), first_test=6, radius_m=0.1)  # test windows 6-9
    np.testing.assert_allclose(g[:2], [6 - 2, 7 - 3])
    assert g[2] == math.inf  # place (3, 0) never fitted
    assert g[3] == 9 - 2  # within the radius of (0, 0)
    ref[7] = np.nan
    assert np.isnan(gap.gaps(t, ref, np.arange(4), 6, 0.1)[1])


def test_the_fit_windows_are_the_models_own_and_share_no_lfp_with_validation(bench):
    run, sessions, feats = bench
    fit = gap.fit_rows(sessions / "seed7_1min.h5", run / "seed7" / "model.pt", len(feats))
    _, val = split_validation(feats, FAST.val_fraction)
    assert len(fit) > 0 and np.all(np.isin(fit, feats.train_idx)) and not np.isin(fit, val).any()
    assert feats.lfp_span(fit)[1].max() <= feats.lfp_span(val[:1])[0][0]  # every fit window ends before validation
    assert fit[-1] < val[0] - 1  # the windows whose LFP overlaps the split are left out
    with pytest.raises(SystemExit, match="decodes_all.csv 5"):
        gap.fit_rows(sessions / "seed7_1min.h5", run / "seed7" / "model.pt", 5)


def test_two_folders_pool_and_the_json_matches_the_print(bench, tmp_path, capsys):
    run, sessions, feats = bench
    other = tmp_path / "other"
    shutil.copytree(run, other)
    out = tmp_path / "g.json"
    assert gap.main([str(run), str(other), "--sessions", str(sessions), "--bins", "0,1", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    test = Decodes.from_csv(run / "seed7" / "decodes_test.csv")
    n_test = int(np.sum(np.isfinite(test.ref_x) & np.isfinite(test.ref_y)))  # test windows with a reference
    assert 0 < n_test <= len(feats) - int(feats.test_idx[0])
    assert sorted(report["runs"]) == sorted([f"{run}/seed7", f"{other}/seed7"])
    one = report["runs"][f"{run}/seed7"]
    assert one == report["runs"][f"{other}/seed7"] and sum(r["n"] for r in one) == n_test
    assert [r["n"] for r in report["pooled"]] == [2 * r["n"] for r in one]
    # the test part starts after the validation split and its LFP guard, so every gap exceeds 1 s
    assert one[0]["n"] == 0 and one[1]["from_s"] == 1.0 and one[1]["to_s"] is None
    printed = capsys.readouterr().out
    assert f"pooled: 1- s: {report['pooled'][1]['location_mae_cm']:.1f} cm ({2 * n_test})" in printed


def test_refuses_what_it_cannot_use_by_name(bench, tmp_path):
    run, sessions, _ = bench
    with pytest.raises(SystemExit, match="not a bench_decoder25 output folder"):
        gap.main([str(tmp_path), "--sessions", str(sessions)])
    with pytest.raises(SystemExit, match="no such session"):
        gap.main([str(run), "--sessions", str(tmp_path)])
    bad = tmp_path / "bad"
    shutil.copytree(run, bad)
    (bad / "seed7" / "decodes_test.csv").write_text("t,x,y\n0,0,0\n")
    with pytest.raises(SystemExit, match="decodes_test.csv"):
        gap.main([str(bad), "--sessions", str(sessions)])
    shifted = tmp_path / "shifted"
    shutil.copytree(run, shifted)
    late = Decodes.from_csv(shifted / "seed7" / "decodes_test.csv")
    late.t = late.t + 0.5  # the same rows, half a second later than decodes_all's tail
    late.to_csv(shifted / "seed7" / "decodes_test.csv")
    with pytest.raises(SystemExit, match="not the tail"):
        gap.main([str(shifted), "--sessions", str(sessions)])


@pytest.mark.parametrize("extra, message", [
    (["--bins", "5,10"], "start at 0"), (["--bins", "0,nan"], "finite"), (["--bins", "0,10,10"], "increase"),
    (["--bins", "a,b"], "numbers"), (["--radius-cm", "0"], "radius"), (["--radius-cm", "nan"], "radius"),
])
def test_refuses_bad_options_by_name(bench, capsys, extra, message):
    run, sessions, _ = bench
    with pytest.raises(SystemExit):
        gap.main([str(run), "--sessions", str(sessions), *extra])
    assert message in capsys.readouterr().err


def test_refuses_a_json_over_an_input_or_without_a_folder_and_a_folder_given_twice(bench, tmp_path, capsys):
    run, sessions, _ = bench
    for target, message in ((run / "summary.json", "bench folder"), (tmp_path / "missing" / "g.json", "existing folder"),
                            (tmp_path, "existing folder")):
        with pytest.raises(SystemExit):
            gap.main([str(run), "--sessions", str(sessions), "--json", str(target)])
        assert message in capsys.readouterr().err
    assert not (tmp_path / "missing").exists()
    with pytest.raises(SystemExit):
        gap.main([str(run), str(run), "--sessions", str(sessions)])
    assert "twice" in capsys.readouterr().err
