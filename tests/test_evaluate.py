"""SLAM metrics against hand-made cases with known answers."""

import numpy as np
import pytest

from brainslam_ti.evaluate import EvalConfig, align, erroneous_links, loop_closure, map_shape, slam_metrics, trajectory_errors
from brainslam_ti.maze import Maze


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
    errs = trajectory_errors(est, ref)
    assert errs["scale_factor"] == pytest.approx(2.0) and errs["mae_cm"] > 5


def test_alignment_refuses_reflection():
    ref = np.random.default_rng(1).uniform(0, 1, (100, 2))
    mirrored = ref * [-1, 1]
    r = align(mirrored, ref).rotation
    assert np.linalg.det(r) == pytest.approx(1.0)
    assert trajectory_errors(mirrored, ref)["mae_cm"] > 10


def test_rigid_error_of_pure_noise():
    rng = np.random.default_rng(2)
    ref = rng.uniform(0, 1.5, (20000, 2))
    est = ref + rng.normal(0, 0.02, ref.shape)
    e = trajectory_errors(est, ref)
    # |N(0, s^2 I_2)| is Rayleigh: mean s*sqrt(pi/2), rms s*sqrt(2)
    assert e["mae_cm"] == pytest.approx(2 * np.sqrt(np.pi / 2), rel=0.03)
    assert e["rmse_cm"] == pytest.approx(2 * np.sqrt(2), rel=0.03)


def test_loop_closure_precision_recall_hand_made():
    # a 1-D track walked out and back twice: positions x = 0..0.9 at 1 m/s, steps every 0.1 s
    x = np.r_[np.arange(10), np.arange(10)[::-1], np.arange(10)] * 0.1
    t = np.arange(len(x)) * 1.0  # 1 s per step so gaps are easy to count
    ref = np.c_[x, np.zeros_like(x)]
    matched = np.full(len(x), -1)
    matched[25] = 5  # x 0.5 vs 0.5: correct, 20 s gap
    matched[26] = 6  # correct
    matched[27] = 0  # x 0.7 vs 0.0: wrong
    matched[11] = 8  # 3 s gap < 10 s: not a loop closure at all
    cfg = EvalConfig(lc_correct_m=0.05, lc_min_gap_s=10.0)
    m = loop_closure(t, ref, matched, cfg)
    assert m["closures"] == 3 and m["correct"] == 2
    assert m["precision"] == pytest.approx(2 / 3)
    # true revisits: step i has an earlier (>= 10 s) step within 5 cm: steps 10..29 except those whose matching
    # position was visited < 10 s earlier only. Count by brute force:
    rev = [i for i in range(len(x)) if any(abs(x[j] - x[i]) <= 0.05 and t[j] <= t[i] - 10 for j in range(i))]
    assert m["true_revisits"] == len(rev)
    assert m["recall"] == pytest.approx(2 / len(rev))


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


def test_slam_metrics_perfect_map_in_a_rotated_frame():
    maze = Maze.default()
    s = np.linspace(0, 1.7, 300)
    ref = np.c_[np.full_like(s, 0.65), s]
    map_xy = ref @ rot(90).T + [5, 5]
    node_step = np.arange(0, 300, 30)
    m = slam_metrics(
        t=s * 10, map_xy=map_xy, ref_xy=ref, decoded_xy=ref + 0.01, node_xy=map_xy[node_step], node_step=node_step,
        link_src=np.arange(len(node_step) - 1), link_dst=np.arange(1, len(node_step)), matched_step=np.full(300, -1), maze=maze,
    )
    assert m["trajectory"]["mae_cm"] == pytest.approx(0, abs=1e-9)
    assert m["nodes"]["mae_cm"] == pytest.approx(0, abs=1e-9)
    assert m["links"]["erroneous"] == 0
    assert m["decoded_positions"]["mae_cm"] == pytest.approx(np.sqrt(2))
    assert m["shape"]["link_to_skeleton_cm"] == pytest.approx(0, abs=1e-6)


def test_steps_without_reference_are_left_out():
    s = np.linspace(0, 1.7, 400)
    ref = np.c_[np.full_like(s, 0.65), s]
    est = ref + 0.01
    holey = ref.copy()
    holey[100:150] = np.nan
    est_bad = est.copy()
    est_bad[100:150] = 99.0  # whatever SLAM said there is not scored
    matched = np.full(400, -1)
    matched[300] = 120  # matched a step without a reference: not scorable
    node_step = np.array([0, 120, 399])
    m = slam_metrics(t=s * 100, map_xy=est_bad, ref_xy=holey, decoded_xy=est_bad, node_xy=est[node_step],
                     node_step=node_step, link_src=[0, 1], link_dst=[1, 2], matched_step=matched, maze=None)
    assert m["scored_steps"] == 350
    assert m["trajectory"]["mae_cm"] == pytest.approx(0.0, abs=1e-9)
    assert m["decoded_positions"]["mae_cm"] == pytest.approx(np.sqrt(2))
    assert m["loop_closure"]["closures"] == 0
    assert m["links"]["erroneous"] == 0
