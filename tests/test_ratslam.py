"""RatSLAM end to end on ground truth plus noise (no CNN, no generator): a figure-8 run on the
1.3 x 1.7 m maze skeleton, with drifting odometry and 3 cm position noise."""

from dataclasses import replace

import numpy as np
import pytest

from brainslam_ti.evaluation.baselines import kalman_tracks
from brainslam_ti.decoders.decodes import Decodes
from brainslam_ti.slam import PRESETS, RatSLAM, RatSLAMConfig, SlamResult
from brainslam_ti.slam.front_end import front_end
from brainslam_ti.geometry import align
from brainslam_ti.slam.synthetic import figure8_walk, noisy_decodes


def aligned_mae(estimate, truth):
    """Mean distance (m) after the best rigid fit."""
    return float(np.linalg.norm(align(estimate, truth).apply(estimate) - truth, axis=1).mean())


@pytest.fixture(scope="module")
def stream():
    t, xy, direction, speed = figure8_walk(cycles=3)
    return xy, noisy_decodes(t, xy, direction, speed)


@pytest.fixture(scope="module")
def runs(stream):
    _, decodes = stream
    return {name: RatSLAM(cfg).run(decodes, progress=False) for name, cfg in PRESETS.items()}


def test_relaxation_and_loop_closure_each_improve_the_map(stream, runs):
    xy, _ = stream
    mae = {name: aligned_mae(r.map_xy, xy) for name, r in runs.items()}
    assert mae["full"] < 0.07
    assert mae["full"] < 0.8 * mae["paper"]
    assert mae["paper"] < 0.6 * mae["odometry_only"]
    assert mae["full"] < 0.6 * mae["odometry_only"]
    assert runs["odometry_only"].n_loop_links == 0 and runs["no_loop_closure"].n_loop_links == 0
    assert runs["full"].n_loop_links > 10 and runs["no_priors"].n_loop_links > 10


def test_result_arrays_are_consistent(stream, runs):
    _, decodes = stream
    r = runs["full"]
    n = len(decodes)
    for name in ("t", "experience", "map_theta", "view_cell", "vc_created", "vc_injected", "loop_closure_step",
                 "revisit"):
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
    assert r.revisit.sum() > 20 and np.all(r.loop_closure_step[r.revisit] >= 0)
    # at the step an experience was made the rat is exactly on it (final, relaxed map)
    np.testing.assert_allclose(r.map_xy[r.exp_step], r.node_xy, atol=1e-12)
    # the view cells saw the front end's fused positions (kept as front_xy); the paper's saw the raw decodes
    front = front_end(decodes, RatSLAMConfig())
    np.testing.assert_allclose(r.vc_xy[:, 0], front.x[r.vc_step])
    np.testing.assert_allclose(r.front_xy, np.c_[front.x, front.y])
    np.testing.assert_allclose(runs["paper"].vc_xy[:, 0], decodes.x[runs["paper"].vc_step])
    assert r.n_reseeds == 0 and r.timings["total_s"] > 0


def test_loop_closure_off_gives_pure_odometry(stream, runs):
    _, decodes = stream
    r = runs["odometry_only"]
    assert np.all(r.vc_created) and np.all(r.loop_closure_step == -1) and not r.vc_injected.any()
    assert not r.revisit.any()
    # dead reckoning: map displacement per step = the front end's odometry (speed * dt, as the walk never
    # stops, times the calibrated gain) along the accumulated heading
    step = np.linalg.norm(np.diff(r.map_xy, axis=0), axis=1)
    front = front_end(decodes, PRESETS["odometry_only"])
    np.testing.assert_allclose(step, front.vtrans[1:], rtol=1e-9)
    np.testing.assert_allclose(front.vtrans[1:], decodes.speed[1:] * np.diff(decodes.t) * front.odometry_gain[1:])


def reference_front_end(decodes, cfg):
    """The front end written out step by step (the loops that `front_end` vectorises): still test, heading
    filter on unit vectors, outlier test against the odometry-moved median of the recent decodes, running
    least-squares odometry gain over windows, complementary position filter."""
    n = len(decodes)
    dt = np.median(np.diff(decodes.t))
    g_head = 1 - np.exp(-dt / cfg.heading_filter_s)
    g_pos = np.full(n, 1 - np.exp(-dt / cfg.position_fusion_s))
    if decodes.has_sd:  # a scalar Kalman filter: variance p, decode variance r, steady gain g_pos at fusion_sd_m
        r = (decodes.x_sd ** 2 + decodes.y_sd ** 2) / 2
        k = g_pos[0]
        q = k ** 2 * cfg.fusion_sd_m ** 2 / (1 - k)
        p = r[0]
        for i in range(1, n):
            g_pos[i] = (p + q) / (p + q + r[i])
            p = (1 - g_pos[i]) * (p + q)
    w_out = 2 * int(round(cfg.outlier_window_s / (2 * dt))) + 1
    w_cal = int(round(cfg.speed_calibration_s / dt))
    vtrans, heading, odo = np.zeros(n), np.zeros(n), np.zeros((n, 2))
    unit, started = np.array([np.cos(decodes.direction[0]), np.sin(decodes.direction[0])]), False
    for i in range(n):
        if decodes.speed[i] >= cfg.still_speed_mps:
            vtrans[i] = decodes.speed[i] * (decodes.t[i] - decodes.t[i - 1]) if i > 0 else 0.0
            new = np.array([np.cos(decodes.direction[i]), np.sin(decodes.direction[i])])
            unit = unit + g_head * (new - unit) if started else new
            started = True
        heading[i] = np.arctan2(unit[1], unit[0])
        odo[i] = vtrans[i] * np.array([np.cos(heading[i]), np.sin(heading[i])])
    clean = np.zeros((n, 2))
    for i in range(n):
        z = np.array([decodes.x[i], decodes.y[i]])
        moved = [np.array([decodes.x[j], decodes.y[j]]) + odo[j + 1:i + 1].sum(axis=0)
                 for j in range(max(0, i - w_out + 1), i + 1)]
        median = np.median(moved, axis=0)
        clean[i] = median if np.hypot(*(z - median)) > cfg.outlier_gate_m else z
    gain, num, den = np.ones(n), 0.0, 0.0
    for i in range(w_cal, n):
        dz, do = clean[i] - clean[i - w_cal], odo[i - w_cal + 1:i + 1].sum(axis=0)
        num, den = num + dz @ do / w_cal, den + do @ do / w_cal
        gain[i] = np.clip((1.0 + num) / (1.0 + den), 0.5, 2.0)
    fused = np.zeros((n, 2))
    fused[0] = clean[0]
    for i in range(1, n):
        predicted = fused[i - 1] + gain[i] * odo[i]
        fused[i] = predicted + g_pos[i] * (clean[i] - predicted)
    return vtrans * gain, heading, fused, gain


def test_front_end_matches_a_step_by_step_reference(stream):
    _, decodes = stream
    rng = np.random.default_rng(4)
    n = 900
    speed = decodes.speed[:n].copy()
    speed[100:250] = np.abs(rng.normal(0, 0.015, 150))  # a pause: clipped noise, mostly below 0.04 / 1.2 m/s
    direction = decodes.direction[:n] + np.where(speed < 0.04, rng.uniform(-3, 3, n), 0.0)
    x = decodes.x[:n].copy()
    x[300::37] += 0.8  # stray decodes
    d = Decodes(decodes.t[:n], x, decodes.y[:n], 1.2 * speed, direction)  # and speed decoded 20 % high
    cfg = RatSLAMConfig(speed_calibration_s=2.0)
    front = front_end(d, cfg)
    vtrans, heading, fused, gain = reference_front_end(d, cfg)
    np.testing.assert_allclose(front.odometry_gain, gain, atol=1e-12)
    np.testing.assert_allclose(front.vtrans, vtrans, atol=1e-15)
    np.testing.assert_allclose(np.angle(np.exp(1j * (front.heading - heading))), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.c_[front.x, front.y], fused, atol=1e-12)
    still = speed < cfg.still_speed_mps / 1.2
    assert still[100:250].mean() > 0.9 and not still[:100].any()
    assert np.all(front.vtrans[still] == 0)
    held = np.flatnonzero(still[1:] & still[:-1]) + 1
    np.testing.assert_array_equal(front.heading[held], front.heading[held - 1])  # heading held while still
    assert 0.75 < gain[-1] < 0.92  # on its way from 1 to 1 / 1.2 (the walk's own speed error is +-10 %)


def sd_stream(decodes):
    """The stream with 40 cm errors on every third 3-s stretch, and the decoder's honest s.d. (0.4 m there,
    0.03 m elsewhere)."""
    rng = np.random.default_rng(8)
    bad = (np.floor(decodes.t / 3.0) % 3) == 0
    sd = np.where(bad, 0.4, 0.03)
    x, y = decodes.x + rng.normal(0, 1, len(sd)) * np.where(bad, 0.4, 0.0), decodes.y + rng.normal(0, 1, len(sd)) * np.where(bad, 0.4, 0.0)
    return replace(decodes, x=x, y=y, x_sd=sd, y_sd=sd.copy()), bad


def test_the_decoders_sd_weighs_the_fusion(stream):
    """With the decoder's s.d. the fusion's gain follows it (the step-by-step reference above), its online
    recursion gives the same numbers, the fused positions are closer to the truth than without it, and
    fusion_sd_m = 0 ignores it."""
    from brainslam_ti.slam.online import OnlineFrontEnd

    xy, decodes = stream
    d, bad = sd_stream(decodes)
    cfg = RatSLAMConfig(speed_calibration_s=2.0)  # every stage on (the reference needs a calibration window)
    front = front_end(d, cfg)
    _, _, fused, _ = reference_front_end(d, cfg)
    np.testing.assert_allclose(np.c_[front.x, front.y], fused, atol=1e-12)
    online = OnlineFrontEnd(cfg, step_s=float(np.median(np.diff(d.t))))
    got = np.array([[f.x, f.y] for f in (online.step(*v) for v in zip(d.t, d.x, d.y, d.speed, d.direction, d.x_sd, d.y_sd))])
    np.testing.assert_allclose(got, fused, rtol=0, atol=1e-12)
    plain = front_end(replace(d, x_sd=None, y_sd=None), cfg)
    err_sd = np.linalg.norm(np.c_[front.x, front.y] - xy, axis=1).mean()
    err_plain = np.linalg.norm(np.c_[plain.x, plain.y] - xy, axis=1).mean()
    assert err_sd < 0.6 * err_plain, (err_sd, err_plain)
    ignored = front_end(d, replace(cfg, fusion_sd_m=0.0))
    np.testing.assert_array_equal(ignored.x, plain.x)
    full = RatSLAM(PRESETS["full"]).run(d, progress=False)
    full_plain = RatSLAM(PRESETS["full"]).run(replace(d, x_sd=None, y_sd=None), progress=False)
    assert aligned_mae(full.map_xy, xy) < aligned_mae(full_plain.map_xy, xy)


def test_odometry_calibration_recovers_a_speed_gain_error():
    """A straight back-and-forth walk at 0.3 m/s with speed decoded 25 % high and 3 cm position noise:
    after a minute the gain is 1 / 1.25 within 2 %; stray decodes 1 m off do not move it."""
    rng = np.random.default_rng(6)
    t = np.arange(4000) * 0.032
    x = 0.65 + 0.6 * np.sin(0.3 / 0.6 * t)  # 0.3 m/s peak, turning at the ends
    direction = np.where(np.cos(0.5 * t) >= 0, 0.0, np.pi)
    speed = np.abs(0.3 * np.cos(0.5 * t))
    noisy_x = x + rng.normal(0, 0.03, len(t))
    noisy_x[::25] += 1.0
    d = Decodes(t, noisy_x, rng.normal(0, 0.03, len(t)), 1.25 * speed, direction)
    front = front_end(d, RatSLAMConfig(speed_calibration_s=2.0))
    assert front.odometry_gain[-1] == pytest.approx(1 / 1.25, rel=0.02)
    assert np.all(np.abs(front.x - x)[100:] < 0.1)  # every stray decode rejected
    assert np.all(front_end(d, RatSLAMConfig()).odometry_gain == 1.0)  # off by default


def test_position_fusion_removes_noise_without_lag():
    """Straight run at 0.3 m/s, exact odometry, 3 cm decode noise: the fused error has zero mean (no lag)
    and the s.d. of a first-order filter with per-step gain g: 3 cm * sqrt(g / (2 - g))."""
    cfg = RatSLAMConfig()
    rng = np.random.default_rng(5)
    t = np.arange(20000) * 0.032
    x = 0.3 * t
    d = Decodes(t, x + rng.normal(0, 0.03, len(t)), rng.normal(0, 0.03, len(t)), np.full(len(t), 0.3),
                np.zeros(len(t)))
    front = front_end(d, cfg)
    g = 1 - np.exp(-0.032 / cfg.position_fusion_s)
    err = front.x[100:] - x[100:]
    assert abs(err.mean()) < 0.001
    assert np.std(err) == pytest.approx(0.03 * np.sqrt(g / (2 - g)), rel=0.1)
    assert np.std(front.y[100:]) == pytest.approx(0.03 * np.sqrt(g / (2 - g)), rel=0.1)
    raw = front_end(d, RatSLAMConfig.paper())
    np.testing.assert_array_equal(raw.x, d.x)  # the paper: raw decodes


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


def test_templates_independent_of_the_decoder_let_the_map_average_laps():
    """The finding behind the held-out results: view cells that match decoded positions cannot add what the
    decodes lack, but a familiarity signal whose errors are independent of the position decoder's lets the same
    SLAM average its laps. Decoded positions with 8-s correlated errors (AR(1), 6 cm per axis, as a CNN's
    window makes them): a smoother cannot remove them; independent 1 cm templates make the final map far better."""
    rng = np.random.default_rng(0)
    t, xy, direction, speed = figure8_walk(cycles=8, rate_hz=8.0)
    n, a = len(t), np.exp(-0.125 / 8.0)
    err = np.zeros((n, 2))
    err[0] = rng.normal(0, 0.06, 2)
    shocks = rng.normal(0, 0.06 * np.sqrt(1 - a * a), (n, 2))
    for i in range(1, n):
        err[i] = a * err[i - 1] + shocks[i]
    d = Decodes(t=t, x=xy[:, 0] + err[:, 0], y=xy[:, 1] + err[:, 1], speed=speed * (1 + rng.normal(0, 0.05, n)),
                direction=direction + rng.normal(0, np.radians(5), n), ref_x=xy[:, 0], ref_y=xy[:, 1])

    def mae(p):
        return float(np.linalg.norm(p - xy, axis=1).mean())

    rts = mae(kalman_tracks(d).smoothed)
    own = RatSLAM().run(d, progress=False)
    independent = RatSLAM().run(d, progress=False, templates=xy + rng.normal(0, 0.01, xy.shape))
    np.testing.assert_array_equal(own.template_xy, own.front_xy)
    assert mae(independent.map_xy) < 0.5 * rts and mae(independent.map_xy) < 0.5 * mae(own.map_xy)
    assert independent.n_loop_links > 10
    with pytest.raises(ValueError, match="templates"):
        RatSLAM().run(d, progress=False, templates=xy[:-1])
