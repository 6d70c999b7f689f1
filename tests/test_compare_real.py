"""tools/compare_real.py and ratemaps.place_fields: each statistic on constructed rats with known answers, and the
tool end to end on R042 against a short synthetic session."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from brainslam_ti.decoders.spikes.bayes import graph_bins
from brainslam_ti.recording.maze import Maze
from brainslam_ti.decoders.spikes.ratemaps import place_fields
from brainslam_ti.recording.session import Units

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
import compare_real as cr  # noqa: E402

LENGTH_M, SPEED = 2.0, 0.3
LINE = Maze(name="line", nodes=np.array([[0.0, 0.0], [1.0, 0.0], [LENGTH_M, 0.0]]), edges=np.array([[0, 1], [1, 2]]))


def shuttle(laps: int = 40, pause_s: float = 2.0, lateral_m: float = 0.03) -> dict:
    """A rat shuttling on a straight 2 m track at 0.3 m/s, pausing pause_s at each end; every one-way run is a lap,
    every pair of laps a trial. The choice point is the middle 0.3 m."""
    run_s = LENGTH_M / SPEED
    period = run_s + pause_s
    t = np.arange(0.0, laps * period, cr.DT_S)
    k, phase = np.divmod(t, period)
    frac = np.clip(phase / run_s, 0, 1)
    linear = np.where(k % 2 == 0, frac, 1 - frac) * LENGTH_M
    speed = np.where(phase < run_s, SPEED, 0.0)
    starts = np.arange(laps) * period
    return dict(t=t, speed=speed, linear=linear, lateral=np.full(len(t), lateral_m),
                at_choice=np.abs(linear - LENGTH_M / 2) < 0.15, laps=np.c_[starts, starts + run_s],
                trials=np.c_[starts[::2], starts[::2] + 2 * period], up=(k % 2 == 0) & (phase < run_s))


def poisson_spikes(t: np.ndarray, rates_hz: list[np.ndarray], seed: int = 0) -> Units:
    """Inhomogeneous Poisson spikes, one train per (N,) rate array on the grid t."""
    rng = np.random.default_rng(seed)
    trains = [t[rng.random(len(t)) < r * cr.DT_S] for r in rates_hz]
    return Units.from_trains(trains, [f"u{i}" for i in range(len(trains))], ["good"] * len(trains))


def rat(track: dict, rates: list[np.ndarray], seed: int = 0) -> cr.RatData:
    return cr.RatData(name="test", t=track["t"], speed=track["speed"], linear=track["linear"], lateral=track["lateral"],
                      at_choice=track["at_choice"], laps=track["laps"], trials=track["trials"],
                      spikes=poisson_spikes(track["t"], rates, seed), length_m=LENGTH_M, bins=graph_bins(LINE, cr.BIN_M))


def gaussian(x, centre, sigma, peak, base=0.0):
    return base + peak * np.exp(-0.5 * ((x - centre) / sigma) ** 2)


# ---- ratemaps.place_fields ------------------------------------------------------------------------------------
def test_place_fields_of_a_gaussian_map_give_its_size_and_peak():
    bin_m = 0.01
    x = (np.arange(200) + 0.5) * bin_m
    fields = place_fields(gaussian(x, 1.0, 0.1, 12.0), bin_m)
    assert len(fields) == 1
    bins, size, peak = fields[0]
    assert size == pytest.approx(2 * 0.1 * np.sqrt(2 * np.log(5)), abs=2 * bin_m)  # 20 % of peak at +-1.79 sigma
    assert x[bins].mean() == pytest.approx(1.0, abs=bin_m)
    assert peak == pytest.approx(12.0, rel=0.01)


def test_place_fields_counts_separate_fields_and_ignores_silent_maps_and_nan_gaps():
    bin_m = 0.05
    x = (np.arange(40) + 0.5) * bin_m
    two = gaussian(x, 0.5, 0.1, 10.0) + gaussian(x, 1.5, 0.1, 6.0)
    assert [p for _, _, p in place_fields(two, bin_m)] == [pytest.approx(10.0, rel=0.05), pytest.approx(6.0, rel=0.05)]
    assert place_fields(two * 0.05, bin_m) == []  # peak 0.5 Hz < 1 Hz
    cut = gaussian(x, 1.0, 0.2, 10.0)
    cut[20] = np.nan  # an unvisited bin splits the field
    assert len(place_fields(cut, bin_m)) == 2
    with pytest.raises(ValueError, match="rate_map_hz"):
        place_fields(np.ones((2, 3)), bin_m)
    with pytest.raises(ValueError, match="neighbours"):
        place_fields(two, bin_m, neighbours=np.ones((3, 3), bool))


def test_place_fields_follow_the_given_neighbours_through_a_junction():
    # bins 0-3 along one arm, bins 4-5 on a side arm leaving bin 1: a field on bins 1, 4 and 5 is one field
    neighbours = np.zeros((6, 6), bool)
    for a, b in ((0, 1), (1, 2), (2, 3), (1, 4), (4, 5)):
        neighbours[a, b] = neighbours[b, a] = True
    rate = np.array([0.5, 8.0, 0.5, 0.5, 6.0, 4.0])
    width = np.array([0.05, 0.05, 0.05, 0.05, 0.03, 0.03])
    (bins, size, peak), = place_fields(rate, width, neighbours=neighbours)
    assert bins.tolist() == [1, 4, 5] and size == pytest.approx(0.11) and peak == 8.0
    # as consecutive bins, 1 and 4-5 do not touch, and bin 1 alone is under min_bins
    assert [f.tolist() for f, _, _ in place_fields(rate, width)] == [[4, 5]]


# ---- behaviour statistics -------------------------------------------------------------------------------------
def test_behaviour_statistics_of_a_shuttling_rat():
    track = shuttle(laps=10, pause_s=2.0)
    d = rat(track, [np.zeros(len(track["t"]))])
    speed = cr.speed_stats(d)
    assert speed["running speed median (cm/s)"] == pytest.approx((100 * SPEED, 0.0), abs=1e-9)
    assert speed["running speed 90 % (cm/s)"][0] == pytest.approx(100 * SPEED)
    run_s = LENGTH_M / SPEED
    assert cr.running_fraction(d)["fraction of trial time running"][0] == pytest.approx(run_s / (run_s + 2.0), abs=0.01)
    pauses = cr.pause_stats(d)["pause duration median (s)"]
    assert pauses[0] == pytest.approx(2.0, abs=cr.DT_S) and pauses[1] == pytest.approx(0.0, abs=cr.DT_S)
    lap = cr.interval_stats(d)
    assert lap["lap time median (s)"] == pytest.approx((run_s, 0.0))
    assert lap["lap distance median (m)"][0] == pytest.approx(LENGTH_M, abs=0.02)
    assert lap["trial time median (s)"][0] == pytest.approx(2 * (run_s + 2.0))
    choice = cr.choice_stats(d)
    assert choice["time at the choice point per lap (s)"][0] == pytest.approx(0.3 / SPEED, abs=2 * cr.DT_S)
    assert choice["lateral head offset at the choice point, RMS (cm)"][0] == pytest.approx(3.0)


def test_pause_durations_keeps_only_stops_of_at_least_the_minimum():
    speed = np.array([0.3, 0, 0, 0.3, 0, 0, 0, 0, 0.3, 0, 0, 0, 0, 0, 0])
    out = cr.pause_durations(speed, 0.25, np.ones(len(speed), bool), min_pause_s=0.5)
    assert out.tolist() == [0.5, 1.0, 1.5]
    mask = np.ones(len(speed), bool)
    mask[11] = False  # the mask cuts the last pause into 0.5 s and 0.75 s
    assert cr.pause_durations(speed, 0.25, mask, min_pause_s=0.5).tolist() == [0.5, 1.0, 0.5, 0.75]


# ---- place-cell statistics ------------------------------------------------------------------------------------
def test_field_statistics_recover_a_known_field():
    track = shuttle(laps=40)
    sigma, peak, base = 0.1, 20.0, 0.5
    running = track["speed"] > 0
    rate = np.where(running, gaussian(track["linear"], 1.0, sigma, peak, base), 0.0)
    fields = cr.field_stats(rat(track, [rate]))
    assert fields["fraction of cells with a field"][0] == 1.0
    assert fields["place fields per active cell (mean)"][0] == 1.0
    smoothed = np.hypot(sigma, cr.SMOOTH_M)  # the map's smoothing widens the field
    assert fields["field size along the track (cm)"][0] == pytest.approx(100 * 3.59 * smoothed, abs=100 * cr.BIN_M)
    assert fields["peak rate (Hz)"][0] == pytest.approx(peak * sigma / smoothed + base, rel=0.15)
    assert fields["out-of-field rate (Hz)"][0] == pytest.approx(base, abs=0.25)


def test_map_correlations_of_identical_and_opposite_maps():
    a = np.array([[0.0, 1, 2, 3, 4, 5], [5, 1, 0, 2, 2, 1]])
    assert cr.map_correlations(a, a) == pytest.approx([1.0, 1.0])
    assert cr.map_correlations(a, -a)[0] == pytest.approx(-1.0)
    assert np.isnan(cr.map_correlations(a[:, :3], a[:, :3])).all()  # fewer than 5 bins


def test_directionality_is_one_for_a_symmetric_cell_and_low_for_a_directional_one():
    track = shuttle(laps=60)
    running = track["speed"] > 0
    same = np.where(running, gaussian(track["linear"], 1.0, 0.15, 30.0), 0.0)
    flips = np.where(running, gaussian(track["linear"], np.where(track["up"], 0.5, 1.5), 0.15, 30.0), 0.0)
    r_same = cr.directionality(rat(track, [same]))["directionality: up vs down map correlation"][0]
    r_flip = cr.directionality(rat(track, [flips]))["directionality: up vs down map correlation"][0]
    assert r_same > 0.95
    assert r_flip < 0.0
    assert cr.directionality(rat(track, [same]))["track covered both ways (cm)"][0] == pytest.approx(100 * LENGTH_M)
    one_way = rat(track, [same])
    one_way.linear = np.where(track["up"] | (track["linear"] < 0.5), track["linear"], np.nan)  # back only on 0.5 m
    row = cr.directionality(one_way)
    assert row["track covered both ways (cm)"][0] == pytest.approx(50, abs=15)  # smoothing spills a bin or two
    assert np.isfinite(row["directionality: up vs down map correlation"][0])
    assert np.isnan(row["directionality: up vs down map correlation"][1])  # too little track to compare


def test_fano_factor_is_about_one_for_poisson_and_larger_with_pass_gains():
    track = shuttle(laps=80)
    running = track["speed"] > 0
    field = np.where(running, gaussian(track["linear"], 1.0, 0.15, 15.0), 0.0)
    lap = np.searchsorted(track["laps"][:, 0], track["t"], side="right") - 1
    gain = np.random.default_rng(3).gamma(4.0, 0.25, size=len(track["laps"]))[lap]  # CV 0.5 per pass
    poisson = cr.fano_stats(rat(track, [field]))["in-field Fano factor per pass"][0]
    dispersed = cr.fano_stats(rat(track, [field * gain]))["in-field Fano factor per pass"][0]
    assert 0.6 < poisson < 1.5
    assert dispersed > 2 * poisson


def test_stability_is_high_for_fixed_fields_and_low_when_they_move():
    track = shuttle(laps=60)
    running = track["speed"] > 0
    centres = [0.3, 0.8, 1.3, 1.7]
    fixed = [np.where(running, gaussian(track["linear"], c, 0.1, 20.0), 0.0) for c in centres]
    late = track["t"] > track["t"][-1] / 2
    moved = [np.where(running, gaussian(track["linear"], np.where(late, 2.0 - c, c), 0.1, 20.0), 0.0) for c in centres]
    s_fixed, s_moved = cr.stability(rat(track, fixed)), cr.stability(rat(track, moved))
    pv = "stability: PV correlation first vs last third"
    assert s_fixed[pv][0] > 0.8
    assert s_moved[pv][0] < 0.3
    assert s_fixed["stability: per-cell map correlation first vs last third"][0] > 0.9


# ---- the tool end to end --------------------------------------------------------------------------------------
def test_compare_real_on_r042_fills_every_row(tmp_path, capsys):
    out = tmp_path / "table.md"
    assert cr.main(["--real", str(ROOT / "data" / "R042"), "--synthetic", str(tmp_path / "s.h5"), "--minutes", "4",
                    "--tetrodes", "hpc=2,pfc=1,pc=1", "--out", str(out)]) == 0
    text = out.read_text()
    assert text == capsys.readouterr().out
    rows = [line.split(" | ") for line in text.splitlines() if line.startswith("| ") and not line.startswith("| statistic")]
    names = [r[0].lstrip("| ") for r in rows]
    assert names == [name for stat in cr.STATISTICS for name in stat(cr.real_data(ROOT / "data" / "R042"))]
    for row in rows:
        assert "n/a" not in row[1:3], row  # every statistic has a value for both rats
    assert set(cr.KNOBS) >= {n for n, r in zip(names, rows) if r[3] != "n/a"}
    assert "Rows that differ, the knobs that move them" in text


def test_compare_real_names_bad_input(tmp_path, capsys):
    assert cr.main(["--real", str(tmp_path), "--synthetic", str(tmp_path / "s.h5")]) == 2
    assert str(tmp_path) in capsys.readouterr().err and not (tmp_path / "s.h5").exists()
    track = shuttle(laps=1)
    with pytest.raises(cr.CompareError, match="test: no cell has a place field"):
        cr.field_stats(rat(track, [np.zeros(len(track["t"]))]))
