"""The pose-graph back end on streams with a known answer: a figure-8 with time-correlated decode errors and
planted wrong closures (GNC rejects them, laps average), the skeleton factor against a NumPy point-to-segment
distance, and the online pose's causality."""

import numpy as np
import pytest

gtsam = pytest.importorskip("gtsam")

from brainslam_ti.decoders.decodes import Decodes  # noqa: E402
from brainslam_ti.evaluation.baselines import kalman_tracks  # noqa: E402
from brainslam_ti.geometry import align  # noqa: E402
from brainslam_ti.recording.maze import Maze  # noqa: E402
from brainslam_ti.slam.posegraph import (  # noqa: E402
    PoseGraph, PoseGraphConfig, PoseGraphOnline, SkeletonDistance, gnc_weights, skeleton_factor, skeleton_sd,
)
from brainslam_ti.slam.synthetic import figure8_walk  # noqa: E402

STEP_S = 0.125
#: the stream's decode errors: AR(1) per axis, s.d. (m) and time constant (s), independent between laps.
DECODE_SD_M, DECODE_TAU_S = 0.08, 3.0
#: the planted wrong closures: template stretches (start, length, start of the first lap's stretch they are
#: copied from; s), each copied from a different place at least 0.6 m from where the rat is then.
PLANTED = ((75.0, 3.0, 5.0), (110.0, 3.0, 13.0), (140.0, 3.0, 21.0))
#: the test graph's statistics: the stream's own (decode s.d. and correlation time; odometry nearly exact).
CONFIG = PoseGraphConfig(decode_sd_m=DECODE_SD_M, decode_correlation_s=DECODE_TAU_S, odometry_var_m2ps=0.002,
                         closure_radius_m=0.05)


def ar1(rng, n: int, sd: float, tau_s: float) -> np.ndarray:
    """(n, 2) stationary AR(1) noise of s.d. sd per axis and time constant tau_s at STEP_S steps."""
    a = np.exp(-STEP_S / tau_s)
    e = np.empty((n, 2))
    e[0] = rng.normal(0, sd, 2)
    for i in range(1, n):
        e[i] = a * e[i - 1] + rng.normal(0, sd * np.sqrt(1 - a * a), 2)
    return e


def figure8_stream(cycles: int = 5, seed: int = 0) -> tuple[Decodes, np.ndarray, np.ndarray]:
    """Decodes round the figure-8 (truth as the reference) with correlated position errors and nearly exact
    odometry; position templates (truth + 1 cm) with PLANTED stretches copied from elsewhere; and the truth
    (N, 2) of what each template claims (where the template's copy was taken)."""
    t, xy, direction, speed = figure8_walk(cycles, speed=0.3, rate_hz=1 / STEP_S)
    rng = np.random.default_rng(seed)
    n = len(t)
    err = ar1(rng, n, DECODE_SD_M, DECODE_TAU_S)
    decodes = Decodes(t=t + STEP_S, x=xy[:, 0] + err[:, 0], y=xy[:, 1] + err[:, 1],
                      speed=speed * (1 + rng.normal(0, 0.03, n)), direction=direction + rng.normal(0, np.radians(3), n),
                      ref_x=xy[:, 0], ref_y=xy[:, 1], ref_speed=speed, ref_direction=direction)
    claimed = xy.copy()
    for start_s, length_s, source_s in PLANTED:
        i, j, m = int(start_s / STEP_S), int(source_s / STEP_S), int(length_s / STEP_S)
        claimed[i:i + m] = xy[j:j + m]
        assert np.min(np.linalg.norm(xy[i:i + m] - xy[j:j + m], axis=1)) > 0.6  # the stretches are far apart
    templates = claimed + rng.normal(0, 0.01, (n, 2))
    return decodes, templates, claimed


def world_mae(xy: np.ndarray, decodes: Decodes) -> float:
    return float(np.mean(np.linalg.norm(xy - np.c_[decodes.ref_x, decodes.ref_y], axis=1)))


@pytest.fixture(scope="module")
def stream():
    return figure8_stream()


def closure_truth_error(result, decodes: Decodes) -> np.ndarray:
    """(C,) m: how far each closure's claim (position at a minus at b = offset) is from the truth."""
    ref = np.c_[decodes.ref_x, decodes.ref_y]
    anchor = result.keyframes.anchor
    c = result.closures
    return np.linalg.norm(ref[anchor[c.a]] - ref[anchor[c.b]] - c.offset, axis=1)


def test_gnc_rejects_planted_closures_that_pass_an_open_gate(stream):
    decodes, templates, _ = stream
    cfg = PoseGraphConfig(**{**CONFIG.to_dict(), "closure_gate_chi2": 1e9})  # the gate lets everything through
    result = PoseGraph(cfg).run(decodes, templates=templates)
    wrong = closure_truth_error(result, decodes) > 0.3
    assert wrong.sum() >= len(PLANTED)  # every planted stretch reached the optimiser
    assert np.all(result.closures.weight[wrong] < 0.5)
    assert np.mean(result.closures.weight[~wrong] > 0.5) > 0.9
    assert not np.any(result.closures.kept[wrong])
    assert world_mae(result.slam.map_xy, decodes) < 0.7 * world_mae(kalman_tracks(decodes).smoothed, decodes)


def test_gate_stops_planted_closures_and_laps_average(stream):
    decodes, templates, _ = stream
    result = PoseGraph(CONFIG).run(decodes, templates=templates)
    err = closure_truth_error(result, decodes)
    assert result.closures.proposed > len(result.closures.a)  # the gate turned proposals away
    assert np.all(err[result.closures.kept] < 0.3)
    assert result.closures.kept.sum() >= 20
    no_closures = PoseGraph(PoseGraphConfig(**{**CONFIG.to_dict(), "closures": False})).run(decodes)
    final, alone = world_mae(result.slam.map_xy, decodes), world_mae(no_closures.slam.map_xy, decodes)
    decoded = world_mae(np.c_[decodes.x, decodes.y], decodes)
    rts = world_mae(kalman_tracks(decodes).smoothed, decodes)
    # five laps tied together by correct closures average the decode errors, which are independent between laps
    assert final < 0.7 * alone
    assert final < 0.7 * decoded
    assert final < 0.7 * rts


def segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(M,) m: NumPy reference distance of each point to the nearest of the segments a[k]-b[k]."""
    d = np.full(len(points), np.inf)
    for p, q in zip(a, b):
        u = np.clip(((points - p) @ (q - p)) / ((q - p) @ (q - p)), 0.0, 1.0)
        d = np.minimum(d, np.linalg.norm(points - (p + u[:, None] * (q - p)), axis=1))
    return d


def test_skeleton_factor_residual_is_the_distance_to_the_nearest_edge():
    maze = Maze.default()
    rng = np.random.default_rng(3)
    points = np.vstack([rng.uniform([-0.3, -0.3], [1.6, 2.0], (200, 2)), maze.nodes + 0.04, maze.nodes[:2] - 0.2])
    expected = segment_distance(points, maze.nodes[maze.edges[:, 0]], maze.nodes[maze.edges[:, 1]])
    skeleton = SkeletonDistance(maze)
    sd = skeleton_sd(PoseGraphConfig())
    got = []
    for i, factor in enumerate(skeleton.factors([gtsam.symbol("x", i) for i in range(len(points))], points, sd)):
        values = gtsam.Values()
        values.insert(gtsam.symbol("x", i), points[i])
        got.append(np.sqrt(2.0 * factor.error(values)) * sd)  # error = 0.5 (distance / sd)^2
    np.testing.assert_allclose(got, expected, atol=1e-9)
    # moving along the edge costs (almost) nothing: only the distance to the track is constrained
    near, _, normal = skeleton.nearest(np.array([[0.7, 0.9]]))
    factor = skeleton_factor(gtsam.symbol("x", 0), near[0], normal[0], sd)
    values = gtsam.Values()
    values.insert(gtsam.symbol("x", 0), np.array([0.7, 1.2]))
    assert factor.error(values) == pytest.approx(0.5 * (0.05 / sd) ** 2, rel=1e-3)


def test_skeleton_pulls_the_map_onto_the_track(stream):
    decodes, templates, _ = stream
    maze = Maze(  # the figure-8 walk's own skeleton
        "figure8", np.array([(0, 0), (0.65, 0), (1.3, 0), (0, 1.7), (0.65, 1.7), (1.3, 1.7)], dtype=float),
        np.array([[1, 4], [4, 3], [4, 5], [3, 0], [5, 2], [0, 1], [2, 1]]))
    with_maze = PoseGraph(CONFIG).run(decodes, maze=maze, templates=templates)
    without = PoseGraph(CONFIG).run(decodes, templates=templates)
    off_with = maze.project(with_maze.slam.map_xy).distance
    off_without = maze.project(without.slam.map_xy).distance
    assert np.median(off_with) < 0.5 * np.median(off_without)
    assert world_mae(with_maze.slam.map_xy, decodes) < world_mae(without.slam.map_xy, decodes)


def test_online_pose_is_causal(stream):
    decodes, templates, _ = stream
    maze = Maze.default()
    full = PoseGraph(CONFIG).run(decodes, maze=maze, templates=templates).slam.map_xy_online
    for stop in (37, 400, 801):
        part = PoseGraph(CONFIG).run(decodes.slice(0, stop), maze=maze, templates=templates[:stop]).slam.map_xy_online
        np.testing.assert_allclose(part, full[:stop], atol=1e-9)
    # and the final map is not: it uses later decodes
    stop = 801
    final_part = PoseGraph(CONFIG).run(decodes.slice(0, stop), maze=maze, templates=templates[:stop]).slam.map_xy
    final_full = PoseGraph(CONFIG).run(decodes, maze=maze, templates=templates).slam.map_xy[:stop]
    assert np.max(np.abs(final_part - final_full)) > 1e-3


def test_run_online_pose_is_the_online_pass_stepped_one_decode_at_a_time(stream):
    """PoseGraph.run's online pose and node estimates are those of PoseGraphOnline fed one decode at a time
    (here only the first 900 of 1254 steps, so also causal), its keyframes those of make_keyframes, and its gated
    closures the run's."""
    decodes, templates, _ = stream
    maze = Maze.default()
    result = PoseGraph(CONFIG).run(decodes, maze=maze, templates=templates)
    online = PoseGraphOnline(CONFIG, STEP_S, maze, templates="position")
    stop = 900
    poses = [online.step(decodes.t[i], decodes.x[i], decodes.y[i], decodes.speed[i], decodes.direction[i], templates[i])
             for i in range(stop)]
    np.testing.assert_allclose([(p.x, p.y) for p in poses], result.slam.map_xy_online[:stop], rtol=0, atol=1e-9)
    closed = np.flatnonzero([p.closed for p in poses])
    k = len(closed)
    np.testing.assert_array_equal(closed, result.keyframes.anchor[:k])
    np.testing.assert_array_equal([p.keyframe for p in poses], result.keyframes.of_step[:stop] - (~np.isin(np.arange(stop), closed)))
    np.testing.assert_allclose(np.array(online.nodes), result.node_online[:k], rtol=0, atol=1e-9)
    early = result.closures.a < k
    assert early.sum() > 10 and [(a, b) for a, b, _ in online.gated] == list(zip(result.closures.a[early], result.closures.b[early]))
    assert np.isnan(poses[-1].x_sd)  # no marginals asked for


def test_a_fixed_lag_keeps_the_graph_bounded_and_the_online_pose(stream):
    """lag_s: the graph holds only the last lag_s seconds of nodes, and the online pose and its s.d. stay those
    of the full graph (the marginalised nodes' information is kept as a prior on the window); closures, which
    join old nodes, are refused."""
    decodes, templates, _ = stream
    maze = Maze.default()
    full, lagged = (PoseGraphOnline(CONFIG, STEP_S, maze, marginals=True, lag_s=lag) for lag in (None, 30.0))
    window = []
    for i in range(len(decodes)):
        args = decodes.t[i], decodes.x[i], decodes.y[i], decodes.speed[i], decodes.direction[i]
        a, b = full.step(*args), lagged.step(*args)
        assert (b.x, b.y) == pytest.approx((a.x, a.y), abs=1e-6) and (b.x_sd, b.y_sd) == pytest.approx((a.x_sd, a.y_sd), rel=1e-6)
        window.append(lagged.estimate().size())
    assert full.estimate().size() == len(full.nodes) > 4 * max(window)
    assert max(window) <= 30.0 / CONFIG.keyframe_s + 2
    with pytest.raises(ValueError, match="lag"):
        PoseGraphOnline(CONFIG, STEP_S, templates="position", lag_s=30.0)


def test_online_pose_sd_is_the_kalman_filters_on_a_straight_run():
    """Exact decodes along a line at 0.3 m/s: every 0.25-s keyframe is a prior of s.d. sigma_z and an odometry
    factor of variance q from the last, so the newest node's marginal variance (the iSAM2 answer) converges to the
    steady state of the scalar Kalman filter, P = (-q + sqrt(q^2 + 4 q r)) / 2 with r = sigma_z^2; a step inside a
    keyframe adds the odometry variance since the anchor; before the first keyframe, the decode's own s.d."""
    cfg = PoseGraphConfig()
    n = 400
    t = np.arange(n) * STEP_S
    online = PoseGraphOnline(cfg, STEP_S, marginals=True)
    poses = [online.step(t[i], 0.3 * t[i], 0.0, 0.3, 0.0) for i in range(n)]
    r = (cfg.decode_sd_m * np.sqrt(cfg.decode_correlation_s / 0.25)) ** 2
    q = cfg.odometry_var_m2ps * 0.25 + cfg.odometry_floor_m**2
    steady = (-q + np.sqrt(q * q + 4 * q * r)) / 2
    assert poses[0].x_sd == poses[0].y_sd == cfg.decode_sd_m and not poses[0].closed
    last, inside = poses[-1], poses[-2]  # steps 399 (closes keyframe 199) and 398 (inside it)
    assert last.closed and last.keyframe == 199 and not inside.closed
    assert last.x_sd**2 == pytest.approx(steady, rel=1e-6) and last.y_sd == pytest.approx(last.x_sd, rel=1e-9)
    assert inside.x_sd**2 == pytest.approx(steady + cfg.odometry_var_m2ps * STEP_S + cfg.odometry_floor_m**2, rel=1e-6)
    np.testing.assert_allclose([(p.x, p.y) for p in poses], np.c_[0.3 * t, np.zeros(n)], rtol=0, atol=1e-9)


def test_gnc_weights_follow_the_truncated_least_squares_rule():
    chi2, mu = 9.0, 2.0
    r2 = np.array([0.0, mu / (mu + 1) * chi2 - 1e-9, 7.0, (mu + 1) / mu * chi2 + 1e-9, 100.0])
    w = gnc_weights(r2, mu, chi2, "tls")
    assert w[0] == 1.0 and w[1] == 1.0 and w[3] == 0.0 and w[4] == 0.0
    assert w[2] == pytest.approx(np.sqrt(chi2 * mu * (mu + 1) / 7.0) - mu)
    gm = gnc_weights(r2, 1.0, chi2, "gm")
    np.testing.assert_allclose(gm, (chi2 / (r2 + chi2)) ** 2)


def test_result_is_scored_like_ratslam(stream):
    from brainslam_ti.evaluation.scoring import evaluate_run

    decodes, templates, _ = stream
    result = PoseGraph(CONFIG).run(decodes, templates=templates)
    scores = evaluate_run(result.slam, decodes, None)
    assert scores["final"]["world_mae_cm"] == pytest.approx(100 * world_mae(result.slam.map_xy, decodes))
    assert scores["links"]["count"] == len(result.keyframes) - 1 + int(result.closures.kept.sum())
    assert scores["loop_closure"]["events"] > 0


@pytest.mark.parametrize("bad", [dict(decode_sd_m=0.0), dict(keyframe_s=-1.0), dict(gnc_loss="huber"),
                                 dict(inlier_weight=1.5), dict(closure_sequence=0), dict(odometry_var_m2ps=float("nan"))])
def test_bad_config_is_refused_with_the_field_named(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        PoseGraphConfig(**bad)


def test_bad_templates_are_refused(stream):
    decodes, templates, _ = stream
    with pytest.raises(ValueError, match="templates"):
        PoseGraph(CONFIG).run(decodes, templates=templates[:-1])
    with pytest.raises(ValueError, match="not both"):
        PoseGraph(CONFIG).run(decodes, templates=templates, vectors=np.ones((len(decodes), 4)))


def test_vector_templates_close_loops_at_zero_offset(stream):
    decodes, _, _ = stream
    # a place code: Gaussian tuning (10 cm) to 60 centres along the track, plus noise; independent of the decodes
    rng = np.random.default_rng(5)
    ref = np.c_[decodes.ref_x, decodes.ref_y]
    centres = Maze.default().point_at(rng.integers(0, 7, 60), rng.uniform(0, 0.6, 60))
    code = np.exp(-np.sum((ref[:, None] - centres[None]) ** 2, axis=2) / (2 * 0.1**2)) + rng.normal(0, 0.02, (len(ref), 60))
    cfg = PoseGraphConfig(**{**CONFIG.to_dict(), "vector_match_cos": 0.97})
    result = PoseGraph(cfg).run(decodes, vectors=code)
    c = result.closures
    assert c.kept.sum() >= 10 and np.all(c.offset == 0)
    assert np.median(closure_truth_error(result, decodes)[c.kept]) < 0.05
    assert result.slam.config["view_templates"] == "vector"


def test_decoded_positions_propose_closures_only_when_asked(stream):
    decodes, _, _ = stream
    assert PoseGraph(CONFIG).run(decodes).closures.proposed == 0
    cfg = PoseGraphConfig(**{**CONFIG.to_dict(), "closures_from_decodes": True})
    assert PoseGraph(cfg).run(decodes).closures.proposed > 0


def test_without_decode_priors_the_graph_is_odometry_and_template_closures(stream):
    """decode_priors off (the novel-maze path: no decoded positions): without closures the map is the dead
    reckoning of the odometry from the first position; with place-code closures (right ones) its error after a
    rigid fit is well under that of the dead reckoning (6.1 -> 2.6 cm when written)."""
    decodes, _, _ = stream
    ref = np.c_[decodes.ref_x, decodes.ref_y]
    # odometry whose direction drifts by 0.1 deg/s, and x, y that are no measurement (the truth shifted 5 m)
    drifting = Decodes(t=decodes.t, x=decodes.ref_x + 5.0, y=decodes.ref_y, speed=decodes.speed,
                       direction=decodes.direction + np.radians(0.1) * decodes.t, ref_x=decodes.ref_x, ref_y=decodes.ref_y,
                       ref_speed=decodes.ref_speed, ref_direction=decodes.ref_direction)
    cfg = PoseGraphConfig(**{**CONFIG.to_dict(), "decode_priors": False, "vector_match_cos": 0.97})
    alone = PoseGraph(cfg).run(drifting)
    dt = np.diff(drifting.t, prepend=drifting.t[0])
    step = np.where(drifting.speed >= cfg.rest_speed_mps, drifting.speed, 0.0) * dt
    dead = np.c_[drifting.x[0], drifting.y[0]] + np.cumsum(step[:, None] * np.c_[np.cos(drifting.direction), np.sin(drifting.direction)], axis=0)
    np.testing.assert_allclose(alone.slam.map_xy, dead, atol=1e-3)
    assert np.all(np.isnan(alone.decode_weight))
    rng = np.random.default_rng(5)
    centres = Maze.default().point_at(rng.integers(0, 7, 60), rng.uniform(0, 0.6, 60))
    code = np.exp(-np.sum((ref[:, None] - centres[None]) ** 2, axis=2) / (2 * 0.1**2)) + rng.normal(0, 0.02, (len(ref), 60))
    closed = PoseGraph(cfg).run(drifting, vectors=code)
    assert closed.closures.kept.sum() >= 10
    assert np.median(closure_truth_error(closed, drifting)[closed.closures.kept]) < 0.05

    def rigid_error(xy):  # the map has no world frame: error after its best rigid fit to the truth (m)
        return np.mean(np.linalg.norm(align(xy, ref, with_scale=False).apply(xy) - ref, axis=1))

    assert rigid_error(closed.slam.map_xy) < 0.6 * rigid_error(alone.slam.map_xy)


def test_decode_statistics_recover_the_stream_they_are_measured_on():
    """decode_statistics on a stream of known errors: white decode errors of 5 cm per axis with 5 % of steps
    jumped 1 m away (the jumps must not count) and white speed noise of 5 cm/s along a known direction, whose
    error summed over 1 s has a per-axis variance per second of speed_sd^2 dt / 2 (half along each axis on average)."""
    from brainslam_ti.slam.posegraph import decode_statistics

    t, _, direction, speed = figure8_walk(8, speed=0.3, rate_hz=1 / STEP_S)
    # the true path is the true odometry's integral (the walk's corners are not), so only the speed noise errs
    xy = np.cumsum((speed * STEP_S)[:, None] * np.c_[np.cos(direction), np.sin(direction)], axis=0)
    rng = np.random.default_rng(3)
    n = len(t)
    err = rng.normal(0, 0.05, (n, 2))
    jumped = rng.random(n) < 0.05
    err[jumped] += 1.0
    decodes = Decodes(t=t, x=xy[:, 0] + err[:, 0], y=xy[:, 1] + err[:, 1], speed=speed + rng.normal(0, 0.05, n),
                      direction=direction, ref_x=xy[:, 0], ref_y=xy[:, 1], ref_speed=speed, ref_direction=direction)
    stats = decode_statistics(decodes)
    assert stats["decode_sd_m"] == pytest.approx(0.05, rel=0.1)
    assert stats["odometry_var_m2ps"] == pytest.approx(0.05**2 * STEP_S / 2, rel=0.15)
    assert stats["correlation_s"] < 2 * STEP_S  # white errors
    with pytest.raises(ValueError, match="reference"):
        decode_statistics(Decodes(t=t, x=xy[:, 0], y=xy[:, 1], speed=speed, direction=direction))


def test_decoder_sd_weighs_the_decodes():
    """A stream whose decodes are good (3 cm) in some stretches and bad (30 cm) in others, with the decoder's
    honest s.d. attached: weighing each keyframe by that s.d. beats one s.d. for all, and with use_decode_sd
    off (or no s.d. in the stream) the graph is the plain one."""
    t, xy, direction, speed = figure8_walk(4, speed=0.3, rate_hz=1 / STEP_S)
    rng = np.random.default_rng(3)
    n = len(t)
    bad = (np.floor(t / 4.0) % 3) == 0  # every third 4-s stretch
    sd = np.where(bad, 0.30, 0.03)
    err = rng.normal(0.0, 1.0, (n, 2)) * sd[:, None]
    common = dict(t=t + STEP_S, x=xy[:, 0] + err[:, 0], y=xy[:, 1] + err[:, 1],
                  speed=speed * (1 + rng.normal(0, 0.03, n)), direction=direction + rng.normal(0, np.radians(3), n),
                  ref_x=xy[:, 0], ref_y=xy[:, 1], ref_speed=speed, ref_direction=direction)
    with_sd = Decodes(**common, x_sd=sd.copy(), y_sd=sd.copy())
    without = Decodes(**common)
    cfg = PoseGraphConfig(decode_sd_m=0.12, decode_correlation_s=STEP_S, odometry_var_m2ps=0.002, closures=False)
    weighted = PoseGraph(cfg).run(with_sd)
    plain = PoseGraph(cfg).run(without)
    off = PoseGraph(PoseGraphConfig(**{**cfg.to_dict(), "use_decode_sd": False})).run(with_sd)
    np.testing.assert_allclose(off.slam.map_xy, plain.slam.map_xy, atol=1e-9)
    e_w, e_p = world_mae(weighted.slam.map_xy, with_sd), world_mae(plain.slam.map_xy, without)
    assert e_w < 0.7 * e_p, (e_w, e_p)
    assert world_mae(weighted.slam.map_xy_online, with_sd) < world_mae(plain.slam.map_xy_online, without)


def test_a_missing_gtsam_is_a_usage_error_naming_the_extra():
    """Without gtsam, `map --backend pose-graph` ends with exit 2 and says which extra to install (no traceback)."""
    import os
    import subprocess
    import sys

    code = ("import sys; sys.modules['gtsam'] = None; from brainslam_ti.cli import exit_code\n"
            "try:\n    import brainslam_ti.slam.posegraph\nexcept Exception as exc:\n"
            "    print(exit_code(exc), exc)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "TI_SKIP_VERSION_CHECK": "ON"})
    assert out.stdout.startswith("2 the pose-graph back end needs gtsam: pip install 'brainslam-ti[posegraph]'"), out.stdout + out.stderr
