"""Environments and days of the synthetic bench, measured from the session files alone.

Rate maps come two ways: from the Truth place-field tables (the expected field rate of every place cell on a
fixed grid: every edge, both directions, every 2 cm) and from the generated spikes binned by true position
(5 cm bins of linear position x travel sense along the edge, running samples only). Maps are compared by the
population-vector (PV) correlation: the Pearson correlation across cells at each spatial bin, averaged over bins.
"""

import json

import numpy as np
import pytest

from brainslam_ti.recording.maze import Maze
from brainslam_ti.decoders.spikes.ratemaps import population_vector_correlation as pv_correlation
from brainslam_ti.recording.session import Session
from synth.cells import DIRECTION, PLACE, SPEED, TRAJECTORY, CellConfig
from synth.generate import main

SMALL = ["--tetrodes", "hpc=8,pfc=1,pc=1", "--quiet"]
#: name -> CLI arguments of the figure-8 sessions (5 min, the same cells: cells seed 1 throughout; 5 rather than 3 min
#: so that the few fields a later day keeps show through the spikes of the 60 % of place cells that are active)
RUNS = {
    "reference": ["--seed", "1"],
    "other_seed": ["--seed", "2", "--cells-seed", "1"],
    "environment_1": ["--seed", "1", "--environment", "1"],
    "day_1": ["--seed", "1", "--day", "1"],
}
PLUS = {"name": "plus", "nodes": [[0.6, 0.6], [0.6, 0], [1.2, 0.6], [0.6, 1.2], [0, 0.6]],
        "edges": [[0, 1], [0, 2], [0, 3], [0, 4]]}
W_MAZE = {"name": "w", "nodes": [[0, 1], [0, 0], [0.6, 0], [0.6, 1], [1.2, 0], [1.2, 1]],
          "edges": [[0, 1], [1, 2], [2, 3], [2, 4], [4, 5]]}
CELL_KEYS = ("cell_region", "cell_channel", "cell_kind", "cell_amplitude_uv", "cell_baseline_hz", "cell_tuning_r0_hz",
             "cell_tuning_gain", "cell_tuning_kappa", "cell_tuning_other_gain")
PLACE_KEYS = ("owner", "centres", "sigma_m", "peak_hz", "direction", "off_gain", "precession_rad")


def _truth(path) -> dict:
    with Session.load(path) as s:
        out = {key: np.asarray(value) for key, value in s.truth.items()}
        out["maze"], out["fs"], out["attrs"] = s.maze, s.fs, dict(s.attrs)
    return out


@pytest.fixture(scope="module")
def figure8(tmp_path_factory):
    d = tmp_path_factory.mktemp("environments")
    out = {}
    for name, argv in RUNS.items():
        assert main(["--out", str(d / f"{name}.h5"), "--minutes", "5", *SMALL, *argv]) == 0
        out[name] = _truth(d / f"{name}.h5")
    return out


def truth_rate_maps(tr: dict, step_m: float = 0.02) -> np.ndarray:
    """(place cells, grid points) expected field rate (Hz) from the Truth place tables: every edge of the maze, both
    directions, a point every `step_m` metres."""
    maze = tr["maze"]
    points, directions = [], []
    for e, (a, b) in enumerate(maze.edges):
        offset = (np.arange(int(maze.edge_lengths[e] / step_m)) + 0.5) * step_m
        p = maze.point_at(np.full(len(offset), e), offset)
        heading = np.arctan2(*(maze.nodes[b] - maze.nodes[a])[::-1])
        points += [p, p]
        directions += [np.full(len(p), heading), np.full(len(p), heading + np.pi)]
    points, directions = np.concatenate(points), np.concatenate(directions)
    sigma, off, pref = tr["place_sigma_m"][:, None], tr["place_off_gain"][:, None], tr["place_direction"][:, None]
    d2 = np.sum((points[None] - tr["place_centres"][:, None]) ** 2, axis=-1)
    gain = off + (1 - off) * 0.5 * (1 + np.cos(directions - pref))
    rate = tr["place_peak_hz"][:, None] * np.exp(-0.5 * d2 / sigma**2) * gain
    maps = np.zeros((len(tr["cell_kind"]), len(points)))
    np.add.at(maps, tr["place_owner"], rate)
    return maps[tr["cell_kind"] == PLACE]


def spike_rate_maps(tr: dict, bin_m: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Spike counts (place cells, bins) and occupancy (bins,) s while running (> 5 cm/s), binned by true linear
    position (`bin_m`) and travel sense along the edge."""
    maze = tr["maze"]
    edge = tr["edge"].astype(np.int64)
    forward = np.cos(tr["direction"] - maze.edge_headings[edge]) > 0
    n_bins = int(np.ceil(maze.length / bin_m))
    key = 2 * np.minimum((tr["linear"] / bin_m).astype(np.int64), n_bins - 1) + forward
    running = tr["speed"] > 0.05
    occupancy = np.bincount(key[running], minlength=2 * n_bins) / tr["fs"]
    place = np.flatnonzero(tr["cell_kind"] == PLACE)
    cell, sample = tr["spike_cell"], tr["spike_sample"]
    sel = running[sample] & (tr["cell_kind"][cell] == PLACE)
    counts = np.zeros((len(place), 2 * n_bins))
    np.add.at(counts, (np.searchsorted(place, cell[sel]), key[sample[sel]]), 1)
    return counts, occupancy


def spike_pv(x: dict, y: dict, min_occupancy_s: float = 0.5) -> float:
    (cx, ox), (cy, oy) = spike_rate_maps(x), spike_rate_maps(y)
    ok = (ox > min_occupancy_s) & (oy > min_occupancy_s)
    return pv_correlation(cx[:, ok] / ox[ok], cy[:, ok] / oy[ok])


def speed_tuning(tr: dict, edges_m_s=(0.0, 0.05, 0.15, 0.3, 2.0)) -> np.ndarray:
    """(speed cells, speed bins) spike rate (Hz) in true-speed bins with the given edges (m/s)."""
    b = np.digitize(tr["speed"], edges_m_s) - 1
    occupancy = np.bincount(b, minlength=len(edges_m_s) - 1) / tr["fs"]
    cells = np.flatnonzero(tr["cell_kind"] == SPEED)
    sel = np.isin(tr["spike_cell"], cells)
    counts = np.zeros((len(cells), len(edges_m_s) - 1))
    np.add.at(counts, (np.searchsorted(cells, tr["spike_cell"][sel]), b[tr["spike_sample"][sel]]), 1)
    return counts / occupancy


def _goals_run(tr: dict) -> set:
    return (set(tr["trial_forced_goal"].tolist()) | set(tr["trial_choice_goal"].tolist())) - {-1}


def test_session_records_environment_day_and_cells_seed(figure8):
    expect = {"reference": (1, 1, 0, 0), "other_seed": (2, 1, 0, 0), "environment_1": (1, 1, 1, 0),
              "day_1": (1, 1, 0, 1)}
    for name, values in expect.items():
        attrs = figure8[name]["attrs"]
        assert tuple(attrs[key] for key in ("seed", "cells_seed", "environment", "day")) == values
        assert (attrs["params"]["environment"], attrs["params"]["day"]) == values[2:]


def test_same_cells_seed_gives_the_same_cells_and_fields(figure8):
    ref, other = figure8["reference"], figure8["other_seed"]
    # fields lie on the directed edges a session runs: both sessions ran every route, so the fields must agree
    assert _goals_run(ref) == _goals_run(other) == {0, 1}
    assert not np.array_equal(ref["pos"], other["pos"])  # another rat's path
    for key in CELL_KEYS + ("cell_tuning_pref",) + tuple(f"place_{k}" for k in PLACE_KEYS):
        np.testing.assert_array_equal(ref[key], other[key], err_msg=key)
    assert pv_correlation(truth_rate_maps(ref), truth_rate_maps(other)) == pytest.approx(1.0)
    assert spike_pv(ref, other) > 0.6  # measured 0.74: the same fields seen through Poisson spikes of 5 min


def test_another_environment_remaps_the_place_fields_globally(figure8):
    ref, env = figure8["reference"], figure8["environment_1"]
    np.testing.assert_array_equal(ref["pos"], env["pos"])  # same rat, same path: only the cells' fields differ
    for key in CELL_KEYS:
        np.testing.assert_array_equal(ref[key], env[key], err_msg=key)
    assert not np.array_equal(ref["place_centres"], env["place_centres"])
    assert not np.array_equal(ref["mua_field_centres"], env["mua_field_centres"])
    assert abs(pv_correlation(truth_rate_maps(ref), truth_rate_maps(env))) < 0.1  # measured 0.02
    assert abs(spike_pv(ref, env)) < 0.15  # measured -0.01


def test_a_later_day_remaps_partially_and_drifts(figure8):
    ref, day = figure8["reference"], figure8["day_1"]
    for key in CELL_KEYS + ("cell_tuning_pref",):
        np.testing.assert_array_equal(ref[key], day[key], err_msg=key)
    # the same fields (owners) day by day: each is either kept near its day-0 place or remapped anywhere
    kept_m, fields = [], 0
    for prefix in ("place", "mua_field"):
        np.testing.assert_array_equal(ref[f"{prefix}_owner"], day[f"{prefix}_owner"])
        shift = np.linalg.norm(day[f"{prefix}_centres"] - ref[f"{prefix}_centres"], axis=1)
        same_way = np.cos(day[f"{prefix}_direction"] - ref[f"{prefix}_direction"]) > 0.99
        kept_m.append(shift[same_way & (shift < 0.12)])
        fields += len(shift)
    kept_m = np.concatenate(kept_m)
    keep = CellConfig().day_keep_fraction
    assert keep - 0.07 < len(kept_m) / fields < keep + 0.07  # measured 0.27: kept, plus chance remaps within 12 cm
    # kept centres took one step of 3 cm s.d. along the track: RMS shift ~3 cm (chance nearby remaps add a bit)
    assert 0.015 < np.sqrt(np.mean(kept_m**2)) < 0.05  # measured 3.8 cm
    r_day = pv_correlation(truth_rate_maps(ref), truth_rate_maps(day))
    assert 0.1 < r_day < 0.5  # measured 0.15
    spike_day = spike_pv(ref, day)  # measured 0.08, between environment 1 (-0.01) and the same fields (0.74)
    assert spike_pv(ref, figure8["environment_1"]) + 0.05 < spike_day < spike_pv(ref, figure8["other_seed"]) - 0.3


def test_each_environment_draws_its_own_active_place_cells(figure8):
    """A share place_active_fraction of the place cells owns fields in an environment, drawn independently for each
    environment and kept on a later day of the same one; a silent cell fires at its out-of-field rate alone."""
    place = np.flatnonzero(figure8["reference"]["cell_kind"] == PLACE)
    active = {name: np.isin(place, tr["place_owner"]) for name, tr in figure8.items()}
    p, n = CellConfig().place_active_fraction, len(place)
    for name in ("reference", "environment_1"):
        assert abs(active[name].mean() - p) < 3 * np.sqrt(p * (1 - p) / n)  # measured 0.64 in both
    for name in ("day_1", "other_seed"):
        np.testing.assert_array_equal(active[name], active["reference"], err_msg=name)
    both = np.mean(active["reference"] & active["environment_1"])
    assert abs(both - p**2) < 3 * np.sqrt(p**2 * (1 - p**2) / n)  # independent draws: measured 0.39 (expected 0.36)
    assert both < active["reference"].mean() - 0.1  # some cells active in the reference are silent in environment 1
    ref = figure8["reference"]
    silent = place[~active["reference"]]
    running = ref["speed"] > 0.05
    sample = ref["spike_sample"][np.isin(ref["spike_cell"], silent)]
    expected = ref["cell_baseline_hz"][silent].sum() * running.sum() / ref["fs"]
    assert np.sum(running[sample]) == pytest.approx(expected, rel=4 / np.sqrt(expected))  # within 4 s.e.: 549 vs 530


def test_speed_cells_keep_their_tuning_and_direction_cells_rotate_together(figure8, tmp_path):
    ref, env, day = figure8["reference"], figure8["environment_1"], figure8["day_1"]
    kind = ref["cell_kind"]
    assert np.sum(kind == SPEED) >= 2 and np.sum(kind == DIRECTION) >= 2
    for key in ("cell_tuning_r0_hz", "cell_tuning_gain"):
        np.testing.assert_array_equal(ref[key][kind == SPEED], env[key][kind == SPEED])
    a, b = speed_tuning(ref), speed_tuning(env)  # and the spikes show it: rates rise with speed alike
    assert np.all(np.diff(a, axis=1) > 0) and np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.95  # measured 0.99
    trajectory = kind == TRAJECTORY
    np.testing.assert_array_equal(ref["cell_tuning_pref"][trajectory], env["cell_tuning_pref"][trajectory])
    shift = np.mod(env["cell_tuning_pref"][kind == DIRECTION] - ref["cell_tuning_pref"][kind == DIRECTION], 2 * np.pi)
    np.testing.assert_allclose(np.angle(np.exp(1j * (shift - shift[0]))), 0.0, atol=1e-12)  # one common offset
    assert abs(np.angle(np.exp(1j * shift[0]))) > 0.05
    np.testing.assert_array_equal(ref["cell_tuning_pref"], day["cell_tuning_pref"])  # same environment, same offset
    # the offset belongs to the environment (and the cells), not to the session's path
    argv = ["--minutes", "0.3", "--seed", "9", "--cells-seed", "1", "--environment", "1"]
    assert main(["--out", str(tmp_path / "s.h5"), *argv, *SMALL]) == 0
    np.testing.assert_array_equal(_truth(tmp_path / "s.h5")["cell_tuning_pref"], env["cell_tuning_pref"])


@pytest.mark.parametrize("maze", [PLUS, W_MAZE], ids=lambda m: m["name"])
def test_environments_and_days_on_other_mazes(tmp_path, maze):
    path = tmp_path / "maze.json"
    path.write_text(json.dumps(maze))
    out = {}
    for name, argv in {"reference": [], "environment_2": ["--environment", "2"], "day_1": ["--day", "1"]}.items():
        assert main(["--out", str(tmp_path / f"{name}.h5"), "--minutes", "2", "--seed", "4", "--maze", str(path),
                     *SMALL, *argv]) == 0
        out[name] = _truth(tmp_path / f"{name}.h5")
    m = Maze.from_dict(maze)
    for tr in out.values():
        assert tr["maze"] == m
        assert m.project(tr["place_centres"]).distance.max() < 1e-9  # every field lies on the track
    maps = {name: truth_rate_maps(tr) for name, tr in out.items()}
    assert abs(pv_correlation(maps["reference"], maps["environment_2"])) < 0.1  # measured -0.01 plus, -0.02 W
    assert 0.1 < pv_correlation(maps["reference"], maps["day_1"]) < 0.6  # measured 0.28 plus, 0.22 W


@pytest.mark.parametrize("argv, message", [(["--environment", "-1"], "environment must be an integer >= 0"),
                                           (["--day", "-2"], "day must be an integer >= 0")])
def test_cli_refuses_negative_environment_or_day(tmp_path, capsys, argv, message):
    assert main(["--out", str(tmp_path / "x.h5"), "--quiet", *argv]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x.h5").exists()
