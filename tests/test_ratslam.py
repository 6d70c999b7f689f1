"""RatSLAM end to end on ground truth plus noise (no CNN, no generator): a figure-8 run on the
1.3 x 1.7 m maze skeleton, with drifting odometry and 3 cm position noise."""

from dataclasses import replace

import numpy as np
import pytest

from brainslam_ti.decodes import Decodes
from brainslam_ti.slam import PRESETS, RatSLAM, RatSLAMConfig, SlamResult
from brainslam_ti.slam.ratslam import causal_median

NODES = np.array([(0, 0), (0.65, 0), (1.3, 0), (0, 1.7), (0.65, 1.7), (1.3, 1.7)])
ROUTE = [1, 4, 3, 0, 1, 4, 5, 2]  # up the stem, left loop, up the stem, right loop


def figure8(cycles, speed=0.3, rate=31.25):
    """True path (t (N,), xy (N, 2), direction (N,), speed (N,)) round the figure-8 `cycles` times."""
    corners = np.concatenate([NODES[ROUTE]] * cycles + [NODES[ROUTE[:1]]])
    seg = np.diff(corners, axis=0)
    length = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(length)])
    s = np.arange(0.0, cum[-1], speed / rate)
    k = np.searchsorted(cum, s, side="right") - 1
    xy = corners[k] + seg[k] * ((s - cum[k]) / length[k])[:, None]
    return np.arange(len(s)) / rate, xy, np.arctan2(seg[k, 1], seg[k, 0]), np.full(len(s), speed)


def noisy_decodes(t, xy, direction, speed, position_sd=0.03, seed=0):
    """Ground truth with 3 cm position noise and odometry whose scale and heading bias drift slowly."""
    rng = np.random.default_rng(seed)
    scale = 1 + 0.1 * np.sin(2 * np.pi * t / 37.0)
    bias = np.radians(8) * np.sin(2 * np.pi * t / 23.0)
    return Decodes(
        t=t, x=xy[:, 0] + rng.normal(0, position_sd, len(t)), y=xy[:, 1] + rng.normal(0, position_sd, len(t)),
        speed=speed * scale * (1 + rng.normal(0, 0.05, len(t))),
        direction=direction + bias + rng.normal(0, np.radians(3), len(t)),
        ref_x=xy[:, 0], ref_y=xy[:, 1])


def aligned_mae(estimate, truth):
    """Mean distance (m) after the best rigid (rotation + translation) fit of estimate onto truth."""
    ce, ct = estimate.mean(0), truth.mean(0)
    u, _, vt = np.linalg.svd((estimate - ce).T @ (truth - ct))
    rot = vt.T @ np.diag([1, np.sign(np.linalg.det(vt.T @ u.T))]) @ u.T
    return float(np.linalg.norm((estimate - ce) @ rot.T + ct - truth, axis=1).mean())


@pytest.fixture(scope="module")
def stream():
    t, xy, direction, speed = figure8(cycles=3)
    return xy, noisy_decodes(t, xy, direction, speed)


@pytest.fixture(scope="module")
def runs(stream):
    _, decodes = stream
    return {name: RatSLAM(cfg).run(decodes, progress=False) for name, cfg in PRESETS.items()}


def test_relaxation_and_loop_closure_each_improve_the_map(stream, runs):
    xy, _ = stream
    mae = {name: aligned_mae(r.map_xy, xy) for name, r in runs.items()}
    assert mae["default"] < 0.07
    assert mae["default"] < 0.8 * mae["paper"]
    assert mae["paper"] < 0.6 * mae["no_loop_closure"]
    assert runs["no_loop_closure"].n_loop_links == 0 and runs["default"].n_loop_links > 20


def test_result_arrays_are_consistent(stream, runs):
    _, decodes = stream
    r = runs["default"]
    n = len(decodes)
    for name in ("t", "experience", "map_theta", "view_cell", "vc_created", "vc_injected", "loop_closure_step"):
        assert getattr(r, name).shape == (n,)
    assert r.pc_centre.shape == (n, 3) and r.map_xy.shape == (n, 2)
    assert np.all((r.pc_centre >= 0) & (r.pc_centre < [21, 21, 36]))
    k = len(r.exp_x)
    assert r.exp_pc.shape == (k, 3) and r.node_xy.shape == (k, 2)
    assert np.all(r.link_source < k) and np.all(r.link_target < k) and np.all(r.link_distance >= 0)
    # view cells: one creation per cell, re-activations point back to the creating step
    assert r.vc_created.sum() == len(r.vc_step)
    np.testing.assert_array_equal(np.flatnonzero(r.vc_created), r.vc_step)
    reused = ~r.vc_created
    np.testing.assert_array_equal(r.loop_closure_step[reused], r.vc_step[r.view_cell[reused]])
    assert np.all(r.loop_closure_step[r.vc_created] == -1)
    # at the step an experience was made the rat is exactly on it (final, relaxed map)
    np.testing.assert_allclose(r.map_xy[r.exp_step], r.node_xy, atol=1e-12)
    # the view cells saw the causal median of the decodes
    np.testing.assert_allclose(r.vc_xy[:, 0], causal_median(decodes.x, 5)[r.vc_step])
    assert r.n_reseeds == 0 and r.timings["total_s"] > 0


def test_loop_closure_off_gives_pure_odometry(stream, runs):
    _, decodes = stream
    r = runs["no_loop_closure"]
    assert np.all(r.vc_created) and np.all(r.loop_closure_step == -1) and not r.vc_injected.any()
    # dead reckoning: map displacement per step = speed * dt along the accumulated heading
    step = np.linalg.norm(np.diff(r.map_xy, axis=0), axis=1)
    np.testing.assert_allclose(step, decodes.speed[1:] * np.diff(decodes.t), rtol=1e-9)


def test_taichi_and_numpy_backends_agree(stream):
    _, decodes = stream
    short = decodes.slice(0, 400)
    a = RatSLAM(RatSLAMConfig(backend="taichi")).run(short, progress=False)
    b = RatSLAM(RatSLAMConfig(backend="numpy")).run(short, progress=False)
    np.testing.assert_array_equal(a.experience, b.experience)
    np.testing.assert_allclose(a.pc_centre, b.pc_centre, atol=1e-9)
    np.testing.assert_allclose(a.map_xy, b.map_xy, atol=1e-9)


def test_save_and_load_round_trip(tmp_path, runs):
    r = runs["paper"]
    path = tmp_path / "slam.npz"
    r.save(path)
    back = SlamResult.load(path)
    for name in ("map_xy", "experience", "link_source", "vc_pose", "loop_closure_step"):
        np.testing.assert_array_equal(getattr(back, name), getattr(r, name))
    assert back.n_loop_links == r.n_loop_links and back.config == r.config
    assert back.timings == pytest.approx(r.timings)


def test_bad_input_is_rejected():
    empty = Decodes(t=np.zeros(0), x=np.zeros(0), y=np.zeros(0), speed=np.zeros(0), direction=np.zeros(0))
    with pytest.raises(ValueError, match="at least one decode"):
        RatSLAM().run(empty, progress=False)
    with pytest.raises(ValueError, match="backend"):
        RatSLAMConfig(backend="cuda")
    with pytest.raises(ValueError, match="smaller than a kernel"):
        RatSLAMConfig(nx=5)
    assert replace(RatSLAMConfig.paper(), relax_loops=3).relax_loops == 3
