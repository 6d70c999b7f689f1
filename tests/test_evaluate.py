"""Scoring against hand-made cases with known answers: alignment, the symmetric trajectory scores, relative
errors, revisit and closure events, the place-recognition sweep, links and shape."""

from types import SimpleNamespace

import numpy as np
import pytest

from brainslam_ti.evaluation.config import EvalConfig
from brainslam_ti.geometry import align
from brainslam_ti.evaluation.closures import closure_events, place_recognition, revisit_events
from brainslam_ti.evaluation.map_graph import erroneous_links, map_shape
from brainslam_ti.evaluation.scoring import evaluate_run, flat_columns, flat_row, running_medians
from brainslam_ti.evaluation.trajectory import relative_error, score_trajectories, trajectory_scores
from brainslam_ti.decoders.decodes import Decodes
from brainslam_ti.recording.maze import Maze


def rot(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def test_alignment_recovers_a_known_transform():
    rng = np.random.default_rng(0)
    ref = rng.uniform(0, 1.5, (200, 2))
    est = (ref - [0.3, -0.2]) @ rot(35).T * 0.5  # rotated, shifted and shrunk 2x
    rigid = align(est, ref)
    assert np.degrees(np.arctan2(rigid.rotation[1, 0], rigid.rotation[0, 0])) == pytest.approx(-35, abs=1e-9)
    sim = align(est, ref, with_scale=True)
    assert sim.scale == pytest.approx(2.0)
    np.testing.assert_allclose(sim.apply(est), ref, atol=1e-12)
    s = trajectory_scores(np.arange(200.0), est, ref)
    assert s["scale_factor"] == pytest.approx(2.0) and s["rigid_mae_cm"] > 5 and s["world_mae_cm"] > s["rigid_mae_cm"]


def test_alignment_refuses_reflection():
    ref = np.random.default_rng(1).uniform(0, 1, (100, 2))
    mirrored = ref * [-1, 1]
    assert np.linalg.det(align(mirrored, ref).rotation) == pytest.approx(1.0)
    assert trajectory_scores(np.arange(100.0), mirrored, ref)["rigid_mae_cm"] > 10


def test_world_and_rigid_scores_of_noise_and_of_an_offset():
    rng = np.random.default_rng(2)
    ref = rng.uniform(0, 1.5, (20000, 2))
    t = np.arange(20000.0)
    noisy = trajectory_scores(t, ref + rng.normal(0, 0.02, ref.shape), ref)
    # |N(0, s^2 I_2)| is Rayleigh: mean s*sqrt(pi/2), rms s*sqrt(2); a fit cannot remove white noise
    for frame in ("world", "rigid"):
        assert noisy[f"{frame}_mae_cm"] == pytest.approx(2 * np.sqrt(np.pi / 2), rel=0.03)
        assert noisy[f"{frame}_rmse_cm"] == pytest.approx(2 * np.sqrt(2), rel=0.03)
    shifted = trajectory_scores(t, ref + [0.03, -0.04], ref)  # a 5 cm offset: all of it in the world frame
    assert shifted["world_mae_cm"] == pytest.approx(5.0) and shifted["rigid_mae_cm"] == pytest.approx(0.0, abs=1e-9)
    assert shifted["rpe_m_cm"] == pytest.approx(0.0, abs=1e-9) and shifted["rpe_10s_cm"] == pytest.approx(0.0, abs=1e-9)


def test_every_trajectory_gets_the_same_scoring():
    rng = np.random.default_rng(3)
    ref = np.cumsum(rng.normal(0, 0.01, (500, 2)), axis=0)
    t = np.arange(500) * 0.1
    est = ref + rng.normal(0, 0.02, ref.shape)
    holey = ref.copy()
    holey[100:150] = np.nan
    rows = score_trajectories(t, {"slam": est, "baseline": est.copy(), "other": est + 0.01}, holey)
    assert rows["slam"] == rows["baseline"]
    keep = np.all(np.isfinite(holey), axis=1)
    assert rows["slam"] == trajectory_scores(t[keep], est[keep], ref[keep])  # dropouts are left out
    assert rows["other"]["world_mae_cm"] != rows["slam"]["world_mae_cm"]


def test_relative_error_measures_drift_per_metre_and_per_interval():
    t = np.arange(0, 100, 0.1)
    x = 0.25 * t  # 0.25 m/s along x
    ref = np.c_[x, np.zeros_like(x)]
    drift = 0.02  # m of error gained per metre travelled, sideways
    est = ref + np.c_[np.zeros_like(x), drift * x]
    assert relative_error(t, est, ref, distance_m=1.0) == pytest.approx(drift * 1.0, rel=1e-6)
    assert relative_error(t, est, ref, interval_s=10.0) == pytest.approx(drift * 0.25 * 10.0, rel=1e-6)
    assert np.isnan(relative_error(t, est, ref, distance_m=1000.0))


def out_and_back():
    """A 1-D walk x = 0 -> 0.95 -> 0 -> 0.95 m at 0.05 m per 1 s step (t in s)."""
    x = np.r_[np.arange(20), np.arange(20)[::-1], np.arange(20)] * 0.05
    return np.arange(len(x), dtype=float), np.c_[x, np.zeros_like(x)]


def test_revisit_events_are_re_entries_after_the_gap():
    t, ref = out_and_back()
    cfg = EvalConfig(place_bin_m=0.1, lc_min_gap_s=10.0, event_window_s=0.0)
    entry, revisit, end = revisit_events(t, ref, cfg)
    # brute force: entries into 10 cm bins; a revisit when that bin was last occupied >= 10 s before entry
    b = np.floor(ref[:, 0] / 0.1).astype(int)
    want_entry = [i for i in range(len(b)) if i == 0 or b[i] != b[i - 1]]
    np.testing.assert_array_equal(entry, want_entry)
    for k, i in enumerate(entry):
        earlier = [j for j in range(i) if b[j] == b[i]]
        assert revisit[k] == (bool(earlier) and t[i] - t[max(earlier)] >= 10.0)
        assert b[end[k]] == b[i] and (end[k] + 1 == len(b) or b[end[k] + 1] != b[i])
    assert revisit.sum() > 0 and (~revisit).sum() > 0


def test_closure_events_precision_and_recall():
    t, ref = out_and_back()
    cfg = EvalConfig(place_bin_m=0.1, lc_min_gap_s=10.0, match_radius_m=0.03, noise_radius_m=0.02, event_window_s=0.0)
    assert cfg.lc_correct_m == pytest.approx(0.05)
    entry, revisit, _ = revisit_events(t, ref, cfg)
    onsets = entry[revisit]
    # a closure at every revisit onset to the step of the same position on the way out (correct), one wrong
    # closure, and one too recent to count
    same = [int(np.flatnonzero(np.isclose(ref[:i, 0], ref[i, 0]))[0]) for i in onsets]
    steps = list(onsets) + [50, 21]
    matched = same + [0, 18]  # 50: x 0.5 vs 0.0 (wrong); 21: 3 s gap (not a closure)
    m = closure_events(t, ref, np.array(steps), np.array(matched), cfg)
    assert m["events"] == len(onsets) + 1 and m["correct"] == len(onsets)
    assert m["precision"] == pytest.approx(len(onsets) / (len(onsets) + 1))
    assert m["revisit_events"] == len(onsets) and m["recall"] == pytest.approx(1.0)
    half = closure_events(t, ref, onsets[::2], np.array(same[::2]), cfg)
    assert half["precision"] == 1.0 and half["recall"] == pytest.approx(len(onsets[::2]) / len(onsets))


def test_place_recognition_sweep():
    t, ref = out_and_back()
    cfg = EvalConfig(place_bin_m=0.1, lc_min_gap_s=10.0, match_radius_m=0.03, noise_radius_m=0.02, pr_max_m=0.3, pr_points=31)
    perfect = place_recognition(t, ref, ref, cfg)
    assert perfect["recall_at_full_precision"] == pytest.approx(1.0)
    assert perfect["full_precision_threshold_m"] == pytest.approx(0.0)  # exact revisits match at distance 0
    # aliasing: the decoded position of the far end (x >= 0.8) is drawn onto the near end, 1.2 cm off: on the
    # way out, entries into the far end match the near end's earlier decodes at 1.2 cm (wrong places), while
    # revisits match their own earlier decodes exactly
    aliased = ref.copy()
    far = ref[:, 0] >= 0.8
    aliased[far, 0] -= 0.8 + 0.012
    pr = place_recognition(t, ref, aliased, cfg)
    thresholds = np.array(pr["thresholds_m"])
    precision = np.array(pr["precision"], dtype=float)
    assert np.all(precision[thresholds < 0.012] == 1.0) and np.all(precision[thresholds >= 0.012] < 1.0)
    assert pr["recall_at_full_precision"] == pytest.approx(1.0) and pr["full_precision_threshold_m"] < 0.012
    assert pr["queries"] == len(revisit_events(t, ref, cfg)[0]) and all(0 <= r <= 1 for r in pr["recall"])


def test_erroneous_links():
    node_ref = np.array([[0, 0], [0.1, 0], [0.5, 0]])
    assert erroneous_links([0, 1, 0], [1, 2, 2], node_ref) == 2
    # made at consecutive steps (1 -> 2 over a gap in the decodes): one odometry step, not an error
    assert erroneous_links([0, 1, 0], [1, 2, 2], node_ref, node_step=np.array([10, 39, 40])) == 1
    assert erroneous_links([0, 1, 0], [1, 2, 2], node_ref, node_step=np.array([10, 38, 40])) == 2


def test_map_shape_on_the_skeleton_itself():
    maze = Maze.default()
    s = map_shape(maze.nodes, maze.edges[:, 0], maze.edges[:, 1], maze)
    assert s["link_to_skeleton_cm"] == pytest.approx(0.0, abs=1e-9)
    assert s["skeleton_coverage"] == pytest.approx(1.0)
    half = map_shape(maze.nodes, maze.edges[:3, 0], maze.edges[:3, 1], maze)  # stem + top arms only
    assert half["skeleton_coverage"] == pytest.approx((1.7 + 1.3) / maze.length, abs=0.03)
    shifted = map_shape(maze.nodes + [0.03, 0.0], maze.edges[:1, 0], maze.edges[:1, 1], maze)
    # a stem shifted 3 cm sideways: distance min(3 cm, y, 1.7 - y) (the return arms touch its ends),
    # whose mean over y in [0, 1.7] is (1.7 * 0.03 - 0.03 ** 2) / 1.7
    assert shifted["link_to_skeleton_cm"] == pytest.approx(100 * (1.7 * 0.03 - 0.03**2) / 1.7, abs=0.03)


def fake_run(map_xy, online_xy, front_xy, node_step, revisit, closure_step):
    """The fields of a SlamResult that scoring reads."""
    n = len(map_xy)
    return SimpleNamespace(t=np.arange(n) * 0.5, map_xy=map_xy, map_xy_online=online_xy, front_xy=front_xy, template_xy=front_xy,
                           node_xy=map_xy[node_step], exp_step=node_step,
                           link_source=np.arange(len(node_step) - 1), link_target=np.arange(1, len(node_step)),
                           n_loop_links=0, revisit=revisit, loop_closure_step=closure_step,
                           config={"match_distance_m": 0.058, "loop_closure": True}, timings={"total_s": 1.0}, n_reseeds=0)


def test_evaluate_run_in_a_rotated_frame_and_with_dropouts():
    maze = Maze.default()
    s = np.linspace(0, 1.7, 300)
    ref = np.c_[np.full_like(s, 0.65), s]
    map_xy = (ref - [0.65, 0.85]) @ rot(90).T + [0.65, 0.85]  # a perfect map, turned 90 deg about the centre
    node_step = np.arange(0, 300, 30)
    holey = ref.copy()
    holey[100:150] = np.nan
    revisit = np.zeros(300, bool)
    revisit[200] = True
    closure = np.full(300, -1)
    closure[200] = 120  # matched a step without a reference: not scorable
    run = fake_run(map_xy, ref + 0.01, ref, node_step, revisit, closure)
    d = Decodes(t=run.t, x=ref[:, 0], y=ref[:, 1], speed=np.ones(300), direction=np.zeros(300),
                ref_x=holey[:, 0], ref_y=holey[:, 1])
    m = evaluate_run(run, d, maze)
    assert m["scored_steps"] == 250
    assert m["final"]["rigid_mae_cm"] == pytest.approx(0, abs=1e-9) and m["final"]["world_mae_cm"] > 10
    assert m["online"]["world_mae_cm"] == pytest.approx(100 * np.sqrt(2) * 0.01)
    assert m["nodes"]["rigid_mae_cm"] == pytest.approx(0, abs=1e-9) and m["nodes"]["count"] == 10
    assert m["links"]["erroneous"] == 0 and m["loop_closure"]["events"] == 0
    assert m["shape"]["link_to_skeleton_cm"] == pytest.approx(0, abs=1e-6)
    row = flat_row(m)
    assert row["final_rigid_mae_cm"] == m["final"]["rigid_mae_cm"] and row["erroneous_links"] == 0
    assert set(row) <= set(flat_columns())


def test_running_medians_score_only_the_running_steps_with_a_reference():
    """Steps 0-9 run, 10-19 rest: a baseline 3 cm off while running and 50 cm off at rest has a 3 cm running
    median; a run's final map i cm off at step i has the median of 0..9 minus the dropout at step 4."""
    n = 20
    ref = np.c_[np.linspace(0, 1, n), np.zeros(n)]
    ref[4] = np.nan
    running = np.arange(n) < 10
    offset = np.where(running, 0.03, 0.5)
    baseline = ref + np.c_[np.zeros(n), offset]
    run = SimpleNamespace(map_xy=ref + np.c_[np.arange(n) / 100, np.zeros(n)], map_xy_online=baseline)
    out = running_medians({"full": run}, {"decoded": np.nan_to_num(baseline)}, ref, running)
    assert out["steps"] == 9
    assert out["baselines"]["decoded"] == pytest.approx(3.0)
    assert out["modes"]["full"]["final"] == pytest.approx(np.median([0, 1, 2, 3, 5, 6, 7, 8, 9]))
    assert out["modes"]["full"]["online"] == pytest.approx(3.0)
    none = running_medians({"full": run}, {"decoded": baseline}, ref, np.zeros(n, bool))
    assert none["steps"] == 0 and none["baselines"]["decoded"] is None and none["modes"]["full"]["final"] is None
