"""tools/decoder_gap_errors.py: test errors against the time since the place was last seen in the fit windows."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import decoder_gap_errors as gap  # noqa: E402

HEADER = "t,x,y,speed,direction,ref_x,ref_y,ref_speed,ref_direction"


def _seed(folder: Path, ref: np.ndarray, err_x: np.ndarray, n_test: int, dt: float = 1.0) -> Path:
    """A bench folder's seed: windows every dt s at true positions ref (N, 2), decoded err_x m off in x."""
    folder.mkdir(parents=True)
    t = dt * np.arange(len(ref))
    rows = np.column_stack([t, ref[:, 0] + err_x, ref[:, 1], np.zeros((len(t), 2)), ref, np.zeros((len(t), 2))])
    np.savetxt(folder / "decodes_all.csv", rows, delimiter=",", header=HEADER, comments="", fmt="%.6f")
    np.savetxt(folder / "decodes_test.csv", rows[-n_test:], delimiter=",", header=HEADER, comments="", fmt="%.6f")
    return folder


def test_gap_is_the_time_since_the_last_fit_window_at_that_place():
    t = np.arange(10.0)
    ref = np.array([[0, 0], [1, 0], [0, 0], [1, 0], [2, 0], [2, 0], [0, 0], [1, 0], [3, 0], [0, 0.05]], float)
    g = gap.gaps(t, ref, n_fit=4, first_test=6, radius_m=0.1)  # fit windows 0-3, test windows 6-9
    np.testing.assert_allclose(g[:2], [6 - 2, 7 - 3])
    assert g[2] == 9.0  # place (3, 0) never fitted: the session's length
    assert g[3] == 9 - 2  # within the radius of (0, 0)


def test_bins_pool_every_seed_and_folder_and_the_json_matches_the_print(tmp_path, capsys):
    # 100 windows: place A in windows 0-9 only, then B; the test part (last 20) visits A (5) then B (15)
    n, n_test = 100, 20
    ref = np.zeros((n, 2))
    ref[10:, 0] = 1.0
    ref[80:85, 0] = 0.0
    err = np.where(np.arange(n) < 85, 0.1, 0.02)
    err[80:85] = 0.5
    run = tmp_path / "run"
    _seed(run / "seed1000", ref, err, n_test)
    _seed(run / "seed1001", ref, err, n_test)
    assert gap.main([str(run), "--bins", "0,30", "--json", str(tmp_path / "g.json")]) == 0
    out = capsys.readouterr().out
    report = json.loads((tmp_path / "g.json").read_text())
    # fit windows: the first 90 % of the 80 before the test part = 0-71; B's last fit window is 71
    b, a = report["pooled"]
    assert a == {"from_s": 30.0, "to_s": None, "n": 10, "location_mae_cm": pytest.approx(50.0)}  # A: gap 71-75 s
    assert b == {"from_s": 0.0, "to_s": 30.0, "n": 30, "location_mae_cm": pytest.approx(2.0)}  # B: gap 14-28 s
    assert "pooled: 0-30 s: 2.0 cm (30), 30- s: 50.0 cm (10)" in out


def test_refuses_folders_and_files_it_cannot_use_by_name(tmp_path):
    with pytest.raises(SystemExit, match="not a bench_decoder25 output folder"):
        gap.main([str(tmp_path)])
    bad = tmp_path / "bad" / "seed1"
    bad.mkdir(parents=True)
    (bad / "decodes_all.csv").write_text("t,x,y\n0,0,0\n")
    (bad / "decodes_test.csv").write_text("t,x,y\n0,0,0\n")
    with pytest.raises(SystemExit, match="no column 'ref_x'"):
        gap.main([str(tmp_path / "bad")])
    ref = np.zeros((20, 2))
    folder = _seed(tmp_path / "shifted" / "seed1", ref, np.zeros(20), 5)
    rows = np.loadtxt(folder / "decodes_test.csv", delimiter=",", skiprows=1)
    rows[:, 0] += 0.5
    np.savetxt(folder / "decodes_test.csv", rows, delimiter=",", header=HEADER, comments="", fmt="%.6f")
    with pytest.raises(SystemExit, match="not the tail"):
        gap.main([str(tmp_path / "shifted")])
    for bins in ("5,10", "0,10,10", "a,b"):
        with pytest.raises(SystemExit):
            gap.main([str(tmp_path / "shifted"), "--bins", bins])
