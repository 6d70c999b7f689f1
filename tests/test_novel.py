"""The novel-maze path: sequence templates, map topology, odometry scoring, and end to end from a model trained
on another environment: B's tracking and position/speed/direction datasets are never read, and the map closes
loops."""

import json
import shutil

import h5py
import numpy as np
import pytest

from brainslam_ti.decoders.decodes import Decodes
from brainslam_ti.evaluation.map_graph import map_topology
from brainslam_ti.decoders.familiarity import (alias_places, draw_places, mean_cosine, partner_edges, sequence_templates, standardise,
                                               travelled)
from brainslam_ti.recording.maze import Maze
from brainslam_ti.pipelines.novel import odometry_scores

PLUS = {"name": "plus", "nodes": [[0.6, 0.6], [0.6, 0], [1.2, 0.6], [0.6, 1.2], [0, 0.6]],
        "edges": [[0, 1], [0, 2], [0, 3], [0, 4]]}


def test_sequence_template_cosine_is_the_mean_of_the_element_cosines():
    rng = np.random.default_rng(0)
    vectors = rng.normal(size=(200, 5))
    distance = np.cumsum(rng.uniform(0.0, 0.02, 200))  # metres travelled, with pauses of zero speed
    length, spacing = 4, 0.05
    seq = sequence_templates(vectors, distance, length, spacing)
    assert seq.shape == (200, 20)
    np.testing.assert_allclose(np.linalg.norm(seq, axis=1), 1.0, rtol=1e-6)
    i, j = 150, 90
    unit = vectors / np.linalg.norm(vectors, axis=1, keepdims=True)

    def back(i, k):  # the latest step at or before distance[i] - k * spacing
        return int(np.flatnonzero(distance <= distance[i] - k * spacing + 1e-12)[-1]) if k else i

    expected = np.mean([unit[back(i, k)] @ unit[back(j, k)] for k in range(length)])
    assert seq[i] @ seq[j] == pytest.approx(expected, abs=1e-6)


def test_travelled_and_standardise():
    np.testing.assert_allclose(travelled(np.array([0.0, 0.5, 1.0, 2.0]), np.array([9.0, 0.2, 0.0, 0.1])), [0, 0.1, 0.1, 0.2])
    z = standardise(np.c_[np.arange(5.0), np.full(5, 3.0)])
    np.testing.assert_allclose(z[:, 0].mean(), 0, atol=1e-7)
    np.testing.assert_allclose(z[:, 0].std(), 1, rtol=1e-6)
    np.testing.assert_array_equal(z[:, 1], 0)


def test_partner_edges_pair_neighbours_and_leave_an_odd_one_alone():
    np.testing.assert_array_equal(partner_edges(4), [1, 0, 3, 2])
    np.testing.assert_array_equal(partner_edges(5), [1, 0, 3, 2, 4])
    np.testing.assert_array_equal(partner_edges(1), [0])


def test_alias_places_mixes_each_window_with_the_same_place_on_the_partner_edge():
    rng = np.random.default_rng(1)
    # edges 0 and 1 (partners) hold one window at each of fractions 0.1, 0.5, 0.9; edge 2 (unpaired of 3) and an
    # unknown place (-1) one window each
    edge = np.array([0, 0, 0, 1, 1, 1, 2, -1])
    fraction = np.array([0.1, 0.5, 0.9, 0.9, 0.1, 0.5, 0.5, 0.0])
    vectors = rng.normal(size=(8, 6)) * rng.uniform(0.5, 3.0, size=(8, 1))
    unit = vectors / np.linalg.norm(vectors, axis=1, keepdims=True)
    out, drawn = alias_places(vectors, edge, fraction, 0.0, rng)
    np.testing.assert_array_equal(drawn, [4, 5, 3, 2, 0, 1, -1, -1])  # the one window at the same fraction
    np.testing.assert_allclose(out, unit, rtol=1e-6)
    out, drawn = alias_places(vectors, edge, fraction, 0.5, rng)
    for i in range(6):  # a place and its partner share one template
        np.testing.assert_allclose(out[i], out[drawn[i]], rtol=1e-6)
        np.testing.assert_allclose(out[i], 0.5 * (unit[i] + unit[drawn[i]]), rtol=1e-6)
    np.testing.assert_allclose(out[6:], unit[6:], rtol=1e-6)
    i = np.arange(6)
    assert mean_cosine(out, i, drawn[i]) == pytest.approx(1.0)
    cos = [mean_cosine(alias_places(vectors, edge, fraction, m, rng)[0], i, drawn[i]) for m in (0.0, 0.2, 0.4)]
    assert cos[0] == pytest.approx(mean_cosine(unit, i, drawn[i])) and cos[0] < cos[1] < cos[2] < 1.0
    with pytest.raises(ValueError):
        alias_places(vectors, edge, fraction, 0.6, rng)


def test_alias_places_pairs_within_a_lane_only():
    rng = np.random.default_rng(3)
    # both edges hold an outbound (lane 1) and an inbound (lane 0) pass at every fraction
    edge = np.repeat([0, 1], 20)
    fraction = np.tile(np.repeat(np.linspace(0, 1, 10), 2), 2)
    lane = np.tile([0, 1], 20)
    _, drawn = alias_places(rng.normal(size=(40, 4)), edge, fraction, 0.5, rng, lane=lane)
    assert np.all(drawn >= 0)
    np.testing.assert_array_equal(lane[drawn], lane)
    np.testing.assert_array_equal(edge[drawn], 1 - edge)
    np.testing.assert_allclose(fraction[drawn], fraction)


def test_draw_places_keeps_revisits_apart_in_time():
    rng = np.random.default_rng(4)
    # one place visited every 3 s for 60 s: a revisit is another visit at least 10 s away
    t = np.arange(0.0, 60.0, 3.0)
    key, fraction = np.zeros(len(t), int), np.full(len(t), 0.5)
    drawn = draw_places(key, fraction, key, rng, t=t, min_gap_s=10.0)
    assert np.all(drawn >= 0) and np.all(np.abs(t[drawn] - t) >= 10.0)
    assert np.all(draw_places(key, fraction, np.full(len(t), -1), rng) == -1)  # no target: nothing drawn
    assert np.all(draw_places(key, fraction, key, rng, t=t, min_gap_s=100.0) == -1)  # no visit far enough


def test_alias_places_draws_among_visits_within_the_tolerance():
    rng = np.random.default_rng(2)
    edge = np.r_[np.zeros(1, int), np.ones(50, int)]
    fraction = np.r_[0.5, np.linspace(0.0, 1.0, 50)]
    draws = {int(alias_places(rng.normal(size=(51, 3)), edge, fraction, 0.3, rng, tolerance=0.05)[1][0]) for _ in range(60)}
    assert draws == {i + 1 for i in range(50) if abs(fraction[i + 1] - 0.5) <= 0.05}


def test_topology_of_a_plus_map_and_a_ring():
    maze = Maze.from_dict(PLUS)
    # a map of the plus maze: nodes every 4 cm along each arm from the centre, with a second lap's nodes 2 cm off
    arms = [np.array(p) - np.array([0.6, 0.6]) for p in ([0.6, 0], [1.2, 0.6], [0.6, 1.2], [0, 0.6])]
    nodes, src, dst = [np.array([0.6, 0.6])], [], []
    for offset in (0.0, 0.02):
        for arm in arms:
            prev = 0
            for f in np.linspace(0.07, 1.0, 14):
                nodes.append(np.array([0.6, 0.6 + offset]) + f * arm)
                src.append(prev)
                dst.append(len(nodes) - 1)
                prev = len(nodes) - 1
    top = map_topology(np.array(nodes), np.array(src), np.array(dst), maze)
    assert (top["maze_junctions"], top["maze_cycles"]) == (1, 0)
    assert (top["map_junctions"], top["map_cycles"]) == (1, 0) and top["right_topology"]
    # a ring of 20 nodes 0.3 m in radius: one cycle, no junction; a chord adds a cycle and two junctions
    angle = np.linspace(0, 2 * np.pi, 20, endpoint=False)
    ring = np.c_[np.cos(angle), np.sin(angle)] * 0.3
    src, dst = np.arange(20), (np.arange(20) + 1) % 20
    top = map_topology(ring, src, dst, maze)
    assert (top["map_junctions"], top["map_cycles"], top["right_topology"]) == (0, 1, False)
    top = map_topology(ring, np.r_[src, 0], np.r_[dst, 10], maze)
    assert (top["map_junctions"], top["map_cycles"]) == (2, 2)


def test_odometry_scores_see_a_direction_offset_but_not_as_turn_error():
    maze = Maze.from_dict(PLUS)
    # the rat runs from the south arm's end through the centre and on to the east arm's end at 0.2 m/s
    t = np.arange(0, 6.0, 0.125)
    along = 0.2 * t
    xy = np.where(along[:, None] < 0.6, np.c_[np.full_like(t, 0.6), along], np.c_[0.6 + (along - 0.6), np.full_like(t, 0.6)])
    direction = np.where(along < 0.6, np.pi / 2, 0.0)
    offset = np.radians(40)
    d = Decodes(t=t, x=np.zeros_like(t), y=np.zeros_like(t), speed=np.full_like(t, 0.22), direction=direction + offset,
                ref_x=xy[:, 0], ref_y=xy[:, 1], ref_speed=np.full_like(t, 0.2), ref_direction=direction)
    scores = odometry_scores(d, maze)
    assert scores["direction_offset_deg"] == pytest.approx(40, abs=1e-6)
    assert scores["direction_error_deg"] == pytest.approx(0, abs=1e-6)
    assert scores["speed_mae_cm_s"] == pytest.approx(2.0)
    assert scores["junction_passages"] == 1
    assert scores["turn_error_deg_mean"] == pytest.approx(0, abs=1e-6)
    assert scores["true_turn_deg_mean"] == pytest.approx(90, abs=1e-6)


WITHHELD_KEYS = ("Tracking", "Data/Pos", "Data/Speed", "Data/Direction", "Data/DirectionDelta", "Data/Theta")


def _strip(src, dst):
    shutil.copy(src, dst)
    with h5py.File(dst, "a") as f:
        for key in WITHHELD_KEYS:
            if key in f:
                del f[key]
        assert "Data/LFP" in f and "Truth/pos" in f


@pytest.fixture(scope="module")
def novel_pair(tmp_path_factory):
    """A 6-min figure-8 session A with a 1000-step CNN and the cortical odometry model trained on it, and an
    8-min session B of the same cells in environment 1 on a plus maze, both stationary (--realism 0): this small
    setting tests the mechanism; with the realistic effects on, its LFP map is no better than odometry alone
    (measured when written: similarity ATE 42.7 vs 41.4 cm, closure recall 0.12, direction error 71 deg after the
    offset), which the README reports."""
    from brainslam_ti.decoders.cnn.train import train_decoder
    from brainslam_ti.decoders.odometry import train_odometry
    from synth.generate import main as generate

    root = tmp_path_factory.mktemp("novel")
    maze = root / "plus.json"
    maze.write_text(json.dumps(PLUS))
    a, b = root / "A.h5", root / "B.h5"
    assert generate(["--out", str(a), "--minutes", "6", "--seed", "3", "--realism", "0", "--quiet"]) == 0
    assert generate(["--out", str(b), "--minutes", "8", "--seed", "3", "--cells-seed", "3", "--environment", "1",
                     "--maze", str(maze), "--realism", "0", "--quiet"]) == 0
    train_decoder(a, root / "A.pt", epochs=2, progress=False)
    train_odometry(a, root / "A.odometry.npz", model_path=root / "A.pt", progress=False)
    return root, a, b, root / "A.pt"


def _without_run_details(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if k not in ("session", "total_s", "decode_and_templates_s")}


def test_novel_maze_maps_from_lfp_alone_and_closes_loops(novel_pair):
    from brainslam_ti.cli import main as cli

    root, _, b, model = novel_pair
    stripped = root / "B_lfp_only.h5"
    _strip(b, stripped)
    out_full, out_stripped = root / "map_full", root / "map_stripped"
    args = ["--model", str(model), "--odometry", str(root / "A.odometry.npz"), "--view-cells", "lfp", "--quiet"]
    assert cli(["map", str(b), "--out", str(out_full), *args]) == 0
    assert cli(["map", str(stripped), "--out", str(out_stripped), *args]) == 0
    full = json.loads((out_full / "metrics.json").read_text())
    lfp_only = json.loads((out_stripped / "metrics.json").read_text())
    for m in (full, lfp_only):
        for mode in m["modes"].values():
            mode.pop("runtime_s")
    assert _without_run_details(full) == _without_run_details(lfp_only)
    assert (out_full / "experience_map.json").read_text() == (out_stripped / "experience_map.json").read_text()
    assert set(full["inputs"]["withheld"]) >= {"Tracking/", "Data/Pos", "Data/Speed", "Data/Direction"}
    lfp, odo = full["modes"]["lfp"], full["modes"]["odometry_only"]
    # the map closes loops from the LFP templates of a 1000-step CNN (measured: 405 loop-closing links, precision
    # 0.63, recall 0.33, similarity ATE 29.6 cm against 47.3 cm for odometry with the cpu preset of 484fe62; with
    # issue 24's preset (time pooling 2, lr 1.4e-3, gain jitter) 305 closure events at precision 0.43 and 44.1 cm).
    # How good the map gets rests on that short training run, which differs between recipes and hosts: that
    # closures make the map better is tested on templates of a known place code (test_lfp_closures_beat_odometry)
    assert lfp["links"]["loop_closing"] >= 50 and odo["links"]["loop_closing"] == 0
    assert lfp["loop_closure"]["events"] >= 50 and lfp["loop_closure"]["precision"] >= 0.3
    assert lfp["loop_closure"]["recall"] >= 0.15
    # odometry transfers (measured: 5.6 cm/s speed MAE while moving, 40 deg direction error after the offset of
    # 165 deg), positions do not: the A-trained position decoder is about as far off as its decodes shifted by
    # 300 s (measured 46.2 and 47.1 cm)
    assert full["odometry"]["speed_mae_moving_cm_s"] < 9 and full["odometry"]["direction_error_deg"] < 65
    base = full["baselines"]
    assert base["decoded_positions"]["similarity_rmse_cm"] > 0.8 * base["time_shifted_control"]["similarity_rmse_cm"]
    for name in ("map.png", "experience_map.json", "decodes.csv"):
        assert (out_full / name).stat().st_size > 0


#: odometry noise of the built inputs: s.d. of the speed gain and of the direction error (rad), AR(1) over 3 s
SPEED_SD, DIRECTION_SD = 0.3, 0.6


def _built_inputs(session_path) -> "NovelInputs":
    """Novel-maze inputs built without a trained model, so the test does not rest on a short training run (whose
    result differs between CPUs): odometry = B's true speed and direction with seeded, time-correlated errors, and
    familiarity vectors = a place code of B's true position (48 Gaussian fields of 8 cm on the skeleton, plus
    noise). True revisits then look alike and the two arms of a pair do not, which the aliasing mix changes."""
    from brainslam_ti.decoders.familiarity import standardise
    from brainslam_ti.pipelines.novel import NovelConfig, NovelInputs
    from brainslam_ti.decoders.oracle import oracle_decodes
    from brainslam_ti.decoders.perturb import ar1, random_skeleton_points
    from brainslam_ti.recording.session import Session

    with Session.load(session_path) as s:
        clean, maze = oracle_decodes(s), s.maze
    rng = np.random.default_rng(7)
    ref = np.c_[clean.ref_x, clean.ref_y]
    centres = random_skeleton_points(maze, 48, rng)
    code = np.exp(-np.sum((ref[:, None, :] - centres[None]) ** 2, axis=2) / (2 * 0.08**2))
    vectors = standardise(code + 0.05 * rng.normal(size=code.shape))
    speed_gain, direction_error = (1 + ar1(clean.t, SPEED_SD, 3.0, rng)[:, 0]).clip(0), ar1(clean.t, DIRECTION_SD, 3.0, rng)[:, 0]
    odometry = Decodes(t=clean.t, x=clean.x, y=clean.y, speed=clean.speed * speed_gain,
                       direction=np.mod(clean.direction + direction_error, 2 * np.pi), ref_x=clean.ref_x,
                       ref_y=clean.ref_y, ref_speed=clean.ref_speed, ref_direction=clean.ref_direction)
    info = {"embedding": NovelConfig().familiarity.embedding, "decode_and_templates_s": 0.0}
    return NovelInputs(odometry, vectors, ref + 0.1 * rng.normal(size=ref.shape), maze, info)


def test_aliased_templates_break_the_novel_map(novel_pair):
    """The template-aliasing stress axis end to end on templates built with a known place code: paired places made
    alike (mix 0.5: each window's template the mean of its own and a partner's at the same place of the paired
    arm) make the LFP view cells link places that are apart; mix 0 measures the pairing and changes nothing."""
    from dataclasses import replace

    from brainslam_ti.pipelines.novel import NovelConfig, map_inputs

    inputs = _built_inputs(novel_pair[2])
    cfg = NovelConfig()
    plain, _ = map_inputs(inputs, cfg, progress=False)
    zero, _ = map_inputs(inputs, replace(cfg, alias_mix=0.0), progress=False)
    half, _ = map_inputs(inputs, replace(cfg, alias_mix=0.5), progress=False)
    assert "aliasing" not in plain and zero["aliasing"]["mix"] == 0.0
    assert zero["modes"]["lfp"]["links"] == plain["modes"]["lfp"]["links"]
    a0, a5 = zero["aliasing"], half["aliasing"]
    assert a0["aliased_windows"] > 0.5 * plain["steps"]  # most windows lie on a paired arm of the plus maze
    for name in ("paired", "revisit"):
        assert a0[f"{name}_cosine_before"] == pytest.approx(a0[f"{name}_cosine_after"], abs=1e-6)
    # the place code: true revisits alike, the two arms of a pair not
    assert a0["revisit_cosine_before"] > 0.5 > a0["paired_cosine_before"]
    # paired places (measured with another window than the one mixed in) come closer to true revisits
    assert a5["paired_cosine_after"] > a0["paired_cosine_after"] + 0.1
    assert a5["paired_sequence_cosine"] > a0["paired_sequence_cosine"]
    lfp0, lfp5 = zero["modes"]["lfp"], half["modes"]["lfp"]
    # measured when written: 12 -> 48 erroneous links, final similarity RMSE 16.4 -> 23.5 cm
    assert lfp5["links"]["erroneous"] > 2 * lfp0["links"]["erroneous"] + 5
    assert lfp5["final"]["similarity_rmse_cm"] > lfp0["final"]["similarity_rmse_cm"]


def test_map_inputs_refuses_templates_of_another_kind():
    from brainslam_ti.pipelines.novel import NovelConfig, NovelInputs, map_inputs

    inputs = NovelInputs(decodes=None, vectors=np.zeros((1, 1)), decoded_xy=np.zeros((1, 2)), maze=None, info={"embedding": "bandpower"})
    with pytest.raises(ValueError, match="bandpower templates"):
        map_inputs(inputs, NovelConfig())


@pytest.mark.parametrize("backend", ["ratslam", "pose-graph"])
def test_lfp_closures_beat_odometry(novel_pair, backend):
    """Either back end on inputs built with a known place code (`_built_inputs`, not a short training run): the
    templates propose closures (the pose graph: of an odometry-only graph, no decode priors, gated and weighed by
    GNC); the closures kept are mostly right and make the map better than odometry alone."""
    if backend == "pose-graph":
        pytest.importorskip("gtsam")
    from dataclasses import replace

    from brainslam_ti.pipelines.novel import NovelConfig, map_inputs

    cfg = replace(NovelConfig(), backend=backend)
    metrics, results = map_inputs(_built_inputs(novel_pair[2]), cfg, progress=False)
    lfp, odo = metrics["modes"]["lfp"], metrics["modes"]["odometry_only"]
    assert metrics["backend"] == backend
    if backend == "pose-graph":
        assert results["lfp"].config["decode_priors"] is False
    # measured when written: pose graph 94 kept closures (GNC weight > 0.5), precision 0.88, recall 0.33,
    # similarity ATE 37.0 cm against 45.6 cm for odometry alone; RatSLAM 118 links, precision 0.86, recall 0.83,
    # 16.4 cm
    assert odo["links"]["loop_closing"] == 0 and lfp["links"]["loop_closing"] >= 30
    assert lfp["loop_closure"]["precision"] >= 0.7 and lfp["loop_closure"]["recall"] >= 0.2
    assert lfp["final"]["similarity_rmse_cm"] < 0.9 * odo["final"]["similarity_rmse_cm"]
