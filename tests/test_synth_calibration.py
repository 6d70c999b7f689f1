"""The R042 calibration (synth/calibration.py): realism 0 keeps the values before it (the pinned fingerprints
of test_synth_generate check the realism-0 path), realism >= 1 the calibrated ones; and generated sessions measured
by tools/compare_real.py's statistics, the ones R042 was measured with, land on R042's values where the old
generator did not."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from brainslam_ti.recording.session import Session
from synth.behaviour import BehaviourConfig
from synth.calibration import BEFORE, calibrated
from synth.cells import PLACE, CellConfig
from synth.generate import GeneratorConfig, write_session

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
import compare_real as cr  # noqa: E402

#: 10 min, 80 place cells (8 HPC tetrodes, no cortex), the default seed
SHORT = GeneratorConfig(minutes=10.0, seed=0, fs=1000.0, tetrodes={"hpc": 8})
STATS = (cr.speed_stats, cr.interval_stats, cr.choice_stats, cr.field_stats)


def test_realism_blends_each_calibrated_knob_from_its_old_value():
    for config in (BehaviourConfig(), CellConfig()):
        for name, old in BEFORE[type(config).__name__].items():
            new = getattr(config, name)
            assert new != old, name
            zero, half, one, two = (getattr(config.with_realism(k), name) for k in (0.0, 0.5, 1.0, 2.0))
            assert zero == old and one == two == new, name  # exactly, not approximately
            assert np.allclose(half, 0.5 * (np.asarray(old) + np.asarray(new))), name
    assert GeneratorConfig(realism=0.0).resolved_cells().place_active_fraction == 1.0
    assert GeneratorConfig().resolved_cells().place_baseline_hz == CellConfig().place_baseline_hz
    assert calibrated(replace(CellConfig(), place_active_fraction=0.3), 1.0).place_active_fraction == 0.3
    with pytest.raises(ValueError, match="place_active_fraction"):
        CellConfig(place_active_fraction=1.5)


@pytest.fixture(scope="module")
def measured(tmp_path_factory):
    """compare_real's rows ({row: (value, spread)}) of R042 and of the short session at realism 0 and 1, and each
    session's true share of place cells with fields."""
    real = cr.real_data(ROOT / "data" / "R042")
    out = {"R042": {k: v for stat in STATS for k, v in stat(real).items()}}
    for realism in (0.0, 1.0):
        path = write_session(replace(SHORT, realism=realism), tmp_path_factory.mktemp("calib") / "s.h5", progress=False)
        d = cr.synthetic_data(path)
        rows = {k: v for stat in STATS for k, v in stat(d).items()}
        with Session.load(path) as s:
            kind, owner = np.asarray(s.truth["cell_kind"]), np.asarray(s.truth["place_owner"])
        rows["true active share"] = (float(np.isin(np.flatnonzero(kind == PLACE), owner).mean()), np.nan)
        rows["place cells"] = (int(np.sum(kind == PLACE)), np.nan)
        out[realism] = rows
    return out


def _within_spread(measured, realism, row) -> bool:
    value, spread = measured["R042"][row]
    return abs(measured[realism][row][0] - value) <= spread


def test_calibrated_behaviour_matches_r042_lap_times_and_speeds(measured):
    for row in ("lap time median (s)", "running speed median (cm/s)", "running speed 90 % (cm/s)",
                "time at the choice point per lap (s)"):
        assert _within_spread(measured, 1.0, row), (row, measured[1.0][row], measured["R042"][row])
    lap = "lap time median (s)"
    assert measured[1.0][lap][0] < measured[0.0][lap][0] - 0.7  # measured 7.7 vs 8.9 s (R042 7.8 s)
    fast = "running speed 90 % (cm/s)"
    assert measured[1.0][fast][0] > measured[0.0][fast][0] + 5.0  # measured 47 vs 35 cm/s (R042 44 cm/s)


def test_calibrated_cells_match_r042_active_share_and_out_of_field_rate(measured):
    active = "fraction of cells with a field"
    p, n = CellConfig().place_active_fraction, measured[1.0]["place cells"][0]
    true = measured[1.0]["true active share"][0]
    assert abs(true - p) < 3 * np.sqrt(p * (1 - p) / n)  # the draw: 47 of 80 active (0.59)
    # measured the R042 way (a map peak of >= 1 Hz): every active cell is found, plus a few silent ones whose
    # baseline spikes reach 1 Hz in rarely visited bins (measured 0.66 here; 0.59 over 25 min, R042 0.60)
    assert true - 0.02 <= measured[1.0][active][0] <= true + 0.1
    assert measured[0.0][active][0] > 0.95 and measured[0.0]["true active share"][0] == 1.0
    out = "out-of-field rate (Hz)"
    assert _within_spread(measured, 1.0, out)
    # the baseline range shrank by 0.29: the measured out-of-field rate (baseline plus field tails) follows
    assert 0.2 < measured[1.0][out][0] / measured[0.0][out][0] < 0.45  # measured 0.15 vs 0.45 Hz (R042 0.13 Hz)
