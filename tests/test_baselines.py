"""The Kalman baselines against the analytic steady state of their own model, recovered noise levels,
causality and the outlier gate."""

import numpy as np
import pytest

from brainslam_ti.evaluation.baselines import (SKELETON_BASELINES, KalmanConfig, baseline_trajectories, fit_noise, kalman_tracks,
                                               track_filter)
from brainslam_ti.evaluation.hmm import HmmConfig, grid_hmm, skeleton_hmm
from brainslam_ti.recording.maze import Maze
from brainslam_ti.recording.maze_fit import MazeFitError
from brainslam_ti.decoders.decodes import Decodes

DT = 0.125


def model_stream(n=20000, pos_sd=0.04, vel_sd=0.05, seed=0):
    """A rat whose true motion is the filter's model: the decoded velocity is the true one plus white noise
    of vel_sd (m/s), the decoded position the true one plus white noise of pos_sd (m) per axis."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT
    heading = np.cumsum(rng.normal(0, 0.05, n))
    speed = 0.2 + 0.1 * np.sin(t / 7.0)
    vel = speed[:, None] * np.c_[np.cos(heading), np.sin(heading)]
    vel_dec = vel + rng.normal(0, vel_sd, vel.shape)
    truth = np.zeros((n, 2))
    # truth moves by the decoded velocity minus its error, in the filter's convention (step i uses velocity i)
    truth[1:] = np.cumsum(vel[1:] * DT, axis=0)
    z = truth + rng.normal(0, pos_sd, truth.shape)
    d = Decodes(t=t, x=z[:, 0], y=z[:, 1], speed=np.hypot(*vel_dec.T), direction=np.arctan2(vel_dec[:, 1], vel_dec[:, 0]),
                ref_x=truth[:, 0], ref_y=truth[:, 1])
    return d, truth


def steady_state(q, r):
    """Predicted, filtered and smoothed variances of the scalar random walk with process q, measurement r."""
    p = (q + np.sqrt(q * q + 4 * q * r)) / 2  # P = Pf + q, Pf = P r / (P + r)
    pf = p * r / (p + r)
    c = pf / p
    ps = (pf - c * c * p) / (1 - c * c)  # Ps = Pf + c^2 (Ps - P)
    return p, pf, ps


def test_fit_recovers_the_noise_levels():
    d, _ = model_stream(8000, seed=1)
    pos, vel = fit_noise(d, KalmanConfig(time_constant_s=None))
    assert pos == pytest.approx(0.04, rel=0.25) and vel == pytest.approx(0.05, rel=0.35)  # the grid steps ~40 %
    assert fit_noise(d, KalmanConfig(pos_sd_m=0.1, vel_sd_mps=0.2)) == (0.1, 0.2)


@pytest.mark.parametrize("tau", [0.5, 1.0, 4.0])
def test_time_constant_sets_the_steady_state_gain(tau):
    """With the rat still (no control) and the decodes stepping from 0 to 1 m, the filter closes the gap by the
    gain g = 1 - exp(-dt / tau) per step: x[k] = 1 - (1 - g)^(k + 1) after the step; the scale is the
    maximum-likelihood one, so a stream of s.d. 4 cm noise gets pos_sd near 4 cm."""
    n = 400
    t = np.arange(n) * DT
    z = np.r_[np.zeros(200), np.ones(200)]
    d = Decodes(t=t, x=z, y=np.zeros(n), speed=np.zeros(n), direction=np.zeros(n))
    tracks = kalman_tracks(d, KalmanConfig(time_constant_s=tau, pos_sd_m=0.04, gate_m=0.0))
    g = 1 - np.exp(-DT / tau)
    k = np.arange(20)
    np.testing.assert_allclose(tracks.filtered[200 + k, 0], 1 - (1 - g) ** (k + 1), atol=1e-5)  # P near steady state
    noisy, _ = model_stream(4000, seed=6)
    pos, vel = fit_noise(noisy, KalmanConfig(time_constant_s=tau))
    assert pos == pytest.approx(0.04, rel=0.5) and vel / pos == pytest.approx(np.sqrt(g * g / (1 - g)) / DT)


def test_filter_and_smoother_errors_match_the_analytic_steady_state():
    d, truth = model_stream()
    tracks = kalman_tracks(d, KalmanConfig(pos_sd_m=0.04, vel_sd_mps=0.05, gate_m=0.0))
    _, pf, ps = steady_state((0.05 * DT) ** 2, 0.04**2)
    ef = (tracks.filtered - truth)[100:-100]
    es = (tracks.smoothed - truth)[100:-100]
    assert np.var(ef) == pytest.approx(pf, rel=0.05)
    assert np.var(es) == pytest.approx(ps, rel=0.05)
    assert np.var(es) < np.var(ef) < 0.04**2


def test_filter_is_causal_and_smoother_is_not():
    d, _ = model_stream(600, seed=2)
    cfg = KalmanConfig(pos_sd_m=0.04, vel_sd_mps=0.05)
    a = kalman_tracks(d, cfg)
    later = Decodes(**{**d.__dict__, "x": np.r_[d.x[:300], d.x[300:] + 0.5]})
    b = kalman_tracks(later, cfg)
    np.testing.assert_array_equal(a.filtered[:300], b.filtered[:300])
    assert np.abs(a.smoothed[:300] - b.smoothed[:300]).max() > 1e-3


def test_gate_skips_stray_decodes():
    d, truth = model_stream(5000, seed=3)
    rng = np.random.default_rng(4)
    stray = rng.choice(np.arange(10, 5000), 50, replace=False)
    x = d.x.copy()
    x[stray] += 0.8  # a decoder's jump to another arm
    bad = Decodes(**{**d.__dict__, "x": x})
    cfg = KalmanConfig(pos_sd_m=0.04, vel_sd_mps=0.05)
    gated = kalman_tracks(bad, cfg)
    open_ = kalman_tracks(bad, KalmanConfig(pos_sd_m=0.04, vel_sd_mps=0.05, gate_m=0.0))
    clean = kalman_tracks(d, cfg)
    assert 50 <= gated.rejected <= 60
    err = lambda xy: np.linalg.norm(xy - truth, axis=1).mean()  # noqa: E731
    assert err(gated.filtered) < 1.1 * err(clean.filtered) < err(open_.filtered)


def test_baseline_trajectories_names_and_inputs():
    d, _ = model_stream(400, seed=5)
    front = np.c_[d.x, d.y] + 0.01
    trajectories, tracks = baseline_trajectories(d, front)
    assert list(trajectories) == ["decoded", "kalman_filter", "front_end", "rts_smoother", "grid_hmm_filter", "grid_hmm"]
    grid = grid_hmm(d)
    np.testing.assert_array_equal(trajectories["grid_hmm"], grid.offline_xy)
    np.testing.assert_array_equal(trajectories["grid_hmm_filter"], grid.causal_xy)
    with_maze, _ = baseline_trajectories(d, front, maze=Maze.default())
    assert list(with_maze)[-2:] == list(SKELETON_BASELINES) == ["skeleton_hmm_filter", "skeleton_hmm"]
    np.testing.assert_array_equal(with_maze["skeleton_hmm"], skeleton_hmm(d, Maze.default(), HmmConfig.skeleton()).offline_xy)
    np.testing.assert_array_equal(trajectories["decoded"], np.c_[d.x, d.y])
    np.testing.assert_array_equal(trajectories["front_end"], front)
    np.testing.assert_array_equal(trajectories["kalman_filter"], tracks.filtered)
    with pytest.raises(ValueError, match="pos_sd_m"):
        KalmanConfig(pos_sd_m=0.0)


def test_gate_reopens_for_a_filter_that_lost_the_rat():
    """The decoded speed reads 0 for 25 s while the rat runs on: the decodes are right, the filter's prediction
    falls metres behind. After at most half the gate window of skipped decodes the filter takes them again
    (a distance gate without that limit would skip them for ever)."""
    d, truth = model_stream(4000, seed=7)
    speed = d.speed.copy()
    speed[1000:1200] = 0.0
    lost = Decodes(**{**d.__dict__, "speed": speed})
    cfg = KalmanConfig(pos_sd_m=0.04, vel_sd_mps=0.05, gate_m=0.25, gate_window_s=0.5)
    tracks = kalman_tracks(lost, cfg)
    err = np.linalg.norm(tracks.filtered - truth, axis=1)
    assert err[1150] > 0.25  # lost while the control is wrong (with a 25 cm gate it follows only part way)
    assert err[1300:].max() < 0.1 and tracks.rejected < 100


def with_sd(d, x_sd, y_sd=None):
    """The same decodes with predicted s.d. x_sd, y_sd (m; y_sd defaults to x_sd)."""
    return Decodes(**{**d.__dict__, "x_sd": x_sd, "y_sd": x_sd if y_sd is None else y_sd})


def least_squares_track(z, u, r, q):
    """Per axis, the minimiser of sum_i (z_i - x_i)^2 / r_i + sum_{i>=1} (x_i - x_{i-1} - u_i)^2 / q_i: the
    smoothed track of the filter's model (flat prior, x_0 measured by z_0), by a dense normal-equation solve."""
    n = len(z)
    d = np.zeros((n - 1, n))
    d[np.arange(n - 1), np.arange(n - 1)] = -1.0
    d[np.arange(n - 1), np.arange(1, n)] = 1.0
    out = np.empty_like(z)
    for axis in range(z.shape[1]):
        a = np.diag(1 / r[:, axis]) + d.T @ np.diag(1 / q[1:]) @ d
        b = z[:, axis] / r[:, axis] + d.T @ (u[1:, axis] / q[1:])
        out[:, axis] = np.linalg.solve(a, b)
    return out


def test_sd_weighted_smoother_and_filter_equal_least_squares():
    """With per-step s.d. (differing per axis) the RTS smoother is the least-squares track of all decodes with
    measurement s.d. pos_sd_m x s.d. / the median s.d., and the filter at step k that of the decodes up to k with
    the median over the decodes up to each step i instead (causal)."""
    d, _ = model_stream(300, seed=8)
    rng = np.random.default_rng(9)
    x_sd, y_sd = rng.uniform(0.02, 0.3, 300), rng.uniform(0.01, 0.1, 300)
    weighted = with_sd(d, x_sd, y_sd)
    cfg = KalmanConfig(pos_sd_m=0.04, vel_sd_mps=0.05, gate_m=0.0)
    tracks = kalman_tracks(weighted, cfg)
    assert tracks.weighted
    z = np.c_[d.x, d.y]
    u = np.r_[np.zeros((1, 2)), (d.speed * DT)[1:, None] * np.c_[np.cos(d.direction), np.sin(d.direction)][1:]]
    r = (0.04 * np.c_[x_sd, y_sd] / np.median(np.r_[x_sd, y_sd])) ** 2
    q = np.full(300, (0.05 * DT) ** 2)
    np.testing.assert_allclose(tracks.smoothed, least_squares_track(z, u, r, q), atol=1e-9)
    sd = np.c_[x_sd, y_sd]
    r_causal = np.array([(0.04 * sd[i] / np.median(sd[: i + 1])) ** 2 for i in range(300)])
    for k in (1, 57, 200):
        np.testing.assert_allclose(tracks.filtered[k], least_squares_track(z[: k + 1], u[: k + 1], r_causal[: k + 1], q[: k + 1])[-1],
                                   atol=1e-9)
    unweighted = kalman_tracks(d, cfg)
    assert np.abs(unweighted.smoothed - tracks.smoothed).max() > 1e-3


def test_with_sd_the_filter_ignores_later_decodes_sd_and_the_smoother_does_not():
    """Gate on, the noise levels those fitted to the first stream: ten times the s.d. of the later decodes leaves the
    filter's earlier steps as they are, and moves the smoother's (its reference is the whole stream's)."""
    d, _ = model_stream(2000, seed=14)
    rng = np.random.default_rng(15)
    sd = rng.uniform(0.01, 0.2, (2000, 2))
    d.x[rng.random(2000) < 0.02] += 0.5  # strays for the gate
    base = kalman_tracks(with_sd(d, sd[:, 0], sd[:, 1]))
    scale = np.r_[np.ones(1000), np.full(1000, 10.0)]
    wider = kalman_tracks(with_sd(d, sd[:, 0] * scale, sd[:, 1] * scale), KalmanConfig(pos_sd_m=base.pos_sd_m, vel_sd_mps=base.vel_sd_mps))
    np.testing.assert_array_equal(wider.filtered[:1000], base.filtered[:1000])  # the gate's skips there included
    assert base.rejected > 0
    assert np.abs(wider.smoothed[:1000] - base.smoothed[:1000]).max() > 1e-3


def test_without_sd_or_with_a_constant_sd_nothing_changes():
    """A constant s.d. weighs every decode alike, and use_sd=False ignores the s.d.: both give the unweighted
    filter, smoother and fitted noise levels of the decodes without s.d."""
    d, _ = model_stream(2000, seed=10)
    plain = kalman_tracks(d)
    assert not plain.weighted
    rng = np.random.default_rng(11)
    for other in (kalman_tracks(with_sd(d, np.full(2000, 0.3))),
                  kalman_tracks(with_sd(d, rng.uniform(0.01, 1.0, 2000)), KalmanConfig(use_sd=False))):
        assert (other.pos_sd_m, other.vel_sd_mps, other.rejected) == (plain.pos_sd_m, plain.vel_sd_mps, plain.rejected)
        np.testing.assert_allclose(other.filtered, plain.filtered, rtol=0, atol=1e-12)
        np.testing.assert_allclose(other.smoothed, plain.smoothed, rtol=0, atol=1e-12)


def test_sd_weighted_rts_beats_unweighted_on_planted_errors():
    """A third of the decodes (stretches of 2 s) carry errors of s.d. 25 cm and say so with s.d. 25 cm, the rest
    3 cm and s.d. 3 cm: weighing by the s.d. (default config: fitted scale, 1-s time constant, gate) cuts the
    smoother's and the filter's error well below those of the same filter blind to the s.d."""
    d, truth = model_stream(8000, pos_sd=0.03, seed=12)
    rng = np.random.default_rng(13)
    bad = np.repeat(rng.random(8000 // 16) < 1 / 3, 16)
    sd = np.where(bad, 0.25, 0.03)
    z = np.c_[d.ref_x, d.ref_y] + rng.normal(0, 1, (8000, 2)) * sd[:, None]
    noisy = Decodes(**{**d.__dict__, "x": z[:, 0], "y": z[:, 1]})
    err = lambda xy: np.linalg.norm(xy - truth, axis=1).mean()  # noqa: E731
    blind, weighted = kalman_tracks(noisy), kalman_tracks(with_sd(noisy, sd))
    assert err(weighted.smoothed) < 0.7 * err(blind.smoothed)
    assert err(weighted.filtered) < 0.8 * err(blind.filtered)


def rectangle_laps(n=4000, seed=0):
    """A rat running laps of a 1.0 x 0.6 m rectangle at 0.3 m/s: t (n,), the true positions (n, 2) m, and decodes
    with 3-cm white noise per axis plus stretches of 2 s (one in ten seconds) sent to the rectangle's centre."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT
    s = np.mod(0.3 * t, 3.2)  # arc length around the 3.2-m loop
    corners = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.6], [0.0, 0.6], [0.0, 0.0]])
    arc = np.r_[0.0, np.cumsum(np.hypot(*np.diff(corners, axis=0).T))]
    truth = np.c_[np.interp(s, arc, corners[:, 0]), np.interp(s, arc, corners[:, 1])]
    z = truth + rng.normal(0, 0.03, truth.shape)
    jumped = np.mod(t, 10.0) < 2.0
    z[jumped] = [0.5, 0.3]
    vel = np.gradient(truth, t, axis=0)
    d = Decodes(t=t, x=z[:, 0], y=z[:, 1], speed=np.hypot(*vel.T), direction=np.arctan2(vel[:, 1], vel[:, 0]),
                ref_x=truth[:, 0], ref_y=truth[:, 1])
    return d, truth


def test_track_filter_keeps_the_rat_on_a_track_learnt_from_its_positions():
    d, truth = rectangle_laps()
    xy, maze = track_filter(d, truth[::3])  # the track as positions only: no maze given
    assert maze.length == pytest.approx(3.2, rel=0.1)
    assert np.median(maze.project(xy).distance) < 0.005  # on the fitted track (a mean spread over it leaves it)
    raw = np.hypot(d.x - truth[:, 0], d.y - truth[:, 1]).mean()
    filtered = np.hypot(*(xy - truth).T).mean()
    grid = np.hypot(*(grid_hmm(d).causal_xy - truth).T).mean()  # the same filter with no track
    assert filtered < 0.4 * raw and filtered < 0.6 * grid  # the centre decodes (off the track) count for little


def test_track_filter_is_causal_and_refuses_what_is_no_track():
    d, truth = rectangle_laps(n=1200)
    sd = np.random.default_rng(1).uniform(0.02, 0.2, (len(d), 2))
    d = Decodes(**{**d.__dict__, "x_sd": sd[:, 0], "y_sd": sd[:, 1]})
    xy, _ = track_filter(d, truth)
    later = Decodes(**{**d.__dict__, "x": np.r_[d.x[:600], d.x[600:] + 0.4], "x_sd": np.r_[d.x_sd[:600], 5 * d.x_sd[600:]]})
    xy_later, _ = track_filter(later, truth)
    np.testing.assert_array_equal(xy_later[:600], xy[:600])  # estimate i uses decodes (and their s.d.) 0..i only
    assert np.abs(xy_later[600:] - xy[600:]).max() > 0.01
    with pytest.raises(MazeFitError):
        track_filter(d, truth[:5])  # too few positions
    field = np.random.default_rng(2).uniform(0.0, 2.0, (20000, 2))  # an open field
    with pytest.raises(MazeFitError, match="track"):
        track_filter(d, field)
    disc = np.random.default_rng(3).uniform(-1, 1, (40000, 2))
    with pytest.raises(MazeFitError):
        track_filter(d, disc[np.hypot(*disc.T) < 0.4])  # a round arena: no skeleton at all

