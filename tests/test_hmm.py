"""The HMM baselines against independent references: brute-force enumeration of every path on a tiny grid, a
dense-matrix forward-backward written here from the module's stated model (grid and a T-shaped skeleton),
causality of the forward filter, and recovered ground truth on a stream with planted jumps to other arms."""

import itertools

import numpy as np
import pytest

from brainslam_ti.decoders.decodes import Decodes
from brainslam_ti.decoders.oracle import OracleConfig, oracle_stream
from brainslam_ti.decoders.perturb import Perturbation
from brainslam_ti.evaluation.baselines import kalman_tracks
from brainslam_ti.evaluation.hmm import MIN_SD_CELLS, HmmConfig, grid_hmm, skeleton_hmm, track_states
from brainslam_ti.recording.maze import Maze
from lap_session import lap_session

DT = 0.125
#: A tiny model with every part switched on strongly enough to matter.
TINY = HmmConfig(cell_m=0.1, margin_m=0.0, reach_m=0.25, decode_sd_m=0.08, floor_weight=0.1, motion_sd_mps=0.3,
                 speed_sd_frac=0.5, jump_rate_hz=1.0, jump_duration_s=0.5, jump_spread_m=0.2, restart_prob=0.01)


def random_stream(n, lo, hi, seed):
    rng = np.random.default_rng(seed)
    return Decodes(t=np.cumsum(rng.uniform(0.08, 0.2, n)), x=rng.uniform(lo[0], hi[0], n), y=rng.uniform(lo[1], hi[1], n),
                   speed=rng.uniform(0, 1.0, n), direction=rng.uniform(0, 2 * np.pi, n))


def gauss(d, sd):
    return np.exp(-0.5 * (d / sd) ** 2)


def step_moves(d, cfg):
    """The decoded move (N, 2) m and the diffusion s.d. (N,) m of each step."""
    dt = np.diff(d.t, prepend=d.t[0])
    u = (dt * d.speed)[:, None] * np.c_[np.cos(d.direction), np.sin(d.direction)]
    return u, np.maximum(dt * np.sqrt(cfg.motion_sd_mps**2 + (cfg.speed_sd_frac * d.speed) ** 2), MIN_SD_CELLS * cfg.cell_m)


def dense_model(d, cfg, xy, position_kernel, jump_density, decode_sd=None):
    """Prior (2S,), transitions (N, 2S, 2S) [dest, source] and likelihoods (N, 2S) over (regime, position), the
    state index regime * S + position, from the module doc: the regime chain, a position kernel with restarts
    shared by both regimes, and the two decode likelihoods (the normal one with s.d. decode_sd (N, 2) m per
    step and axis, default cfg.decode_sd_m)."""
    s = len(xy)
    decode_sd = np.full((len(d), 2), cfg.decode_sd_m) if decode_sd is None else decode_sd
    dt = np.diff(d.t, prepend=d.t[0])
    share = cfg.jump_rate_hz * cfg.jump_duration_s / (1 + cfg.jump_rate_hz * cfg.jump_duration_s)
    prior = np.r_[np.full(s, (1 - share) / s), np.full(s, share / s)]
    trans, lik = [], []
    for i in range(len(d)):
        pos = (1 - cfg.restart_prob) * position_kernel(i) + cfg.restart_prob / s
        p_in, p_out = 1 - np.exp(-cfg.jump_rate_hz * dt[i]), 1 - np.exp(-dt[i] / cfg.jump_duration_s)
        regime = np.array([[1 - p_in, p_out], [p_in, 1 - p_out]])  # [to, from]
        trans.append(np.kron(regime, pos))
        sx, sy = decode_sd[i]
        density = gauss(xy[:, 0] - d.x[i], sx) * gauss(xy[:, 1] - d.y[i], sy) / (2 * np.pi * sx * sy)
        normal = (1 - cfg.floor_weight) * density
        lik.append(np.r_[normal + cfg.floor_weight * jump_density, np.full(s, jump_density)])
    return prior, np.array(trans), np.array(lik)


def dense_forward_backward(prior, trans, lik):
    """Filtered and smoothed marginals (N, 2S) by plain normalised matrix recursions."""
    n = len(lik)
    alpha = np.empty_like(lik)
    a = prior * lik[0]
    alpha[0] = a / a.sum()
    for i in range(1, n):
        a = lik[i] * (trans[i] @ alpha[i - 1])
        alpha[i] = a / a.sum()
    post = np.empty_like(lik)
    b = np.ones(lik.shape[1])
    for i in range(n - 1, -1, -1):
        if i < n - 1:
            b = trans[i + 1].T @ (lik[i + 1] * b)
            b /= b.max()
        p = alpha[i] * b
        post[i] = p / p.sum()
    return alpha, post


def summaries(marginals, xy):
    s = len(xy)
    pos = marginals[:, :s] + marginals[:, s:]
    return pos @ xy, marginals[:, s:].sum(axis=1)


def grid_reference(d, cfg, bounds):
    """The grid model: the Gaussian kernel of (displacement - decoded move), normalised per source over the grid."""
    xmin, ymin, xmax, ymax = bounds
    xs = np.arange(xmin, xmax + 1e-9, cfg.cell_m)
    ys = np.arange(ymin, ymax + 1e-9, cfg.cell_m)
    gx, gy = np.meshgrid(xs, ys)  # position index row-major over (y, x), as the module's (H, W) arrays
    xy = np.c_[gx.ravel(), gy.ravel()]
    u, sd = step_moves(d, cfg)

    def kernel(i):
        g = gauss(np.linalg.norm(xy[:, None, :] - xy[None, :, :] - u[i], axis=2), sd[i])
        return g / g.sum(axis=0, keepdims=True)  # normalised over the destinations of each source

    return xy, kernel, 1.0 / (len(xy) * cfg.cell_m**2)


def test_grid_posterior_equals_brute_force_enumeration():
    """3 x 2 cells, 2 regimes, 5 steps: every one of the 12^5 paths summed out by hand."""
    bounds = (0.0, 0.0, 0.2, 0.1)
    d = random_stream(5, (0, 0), (0.2, 0.1), seed=1)
    xy, kernel, jump_density = grid_reference(d, TINY, bounds)
    prior, trans, lik = dense_model(d, TINY, xy, kernel, jump_density)
    states = len(prior)
    paths = np.array(list(itertools.product(range(states), repeat=len(d))))
    weight = prior[paths[:, 0]] * lik[0, paths[:, 0]]
    for i in range(1, len(d)):
        weight = weight * trans[i, paths[:, i], paths[:, i - 1]] * lik[i, paths[:, i]]
    post = np.stack([np.bincount(paths[:, i], weights=weight, minlength=states) for i in range(len(d))]) / weight.sum()
    want_xy, want_jump = summaries(post, xy)
    got = grid_hmm(d, TINY, bounds)
    np.testing.assert_allclose(got.offline_xy, want_xy, atol=1e-10)
    np.testing.assert_allclose(got.jump_probability, want_jump, atol=1e-10)
    # the filter at the last step is the posterior given everything
    np.testing.assert_allclose(got.causal_xy[-1], want_xy[-1], atol=1e-10)
    _, dense = dense_forward_backward(prior, trans, lik)
    np.testing.assert_allclose(dense, post, atol=1e-12)


@pytest.mark.parametrize("memory_mb", [256.0, 0.0])
def test_grid_hmm_equals_dense_forward_backward(memory_mb):
    """A 5 x 4 grid over 60 steps, once with every forward message kept and once recomputed from checkpoints."""
    cfg = HmmConfig(**{**TINY.__dict__, "memory_mb": memory_mb, "checkpoint_steps": 7})
    bounds = (0.0, 0.0, 0.4, 0.3)
    d = random_stream(60, (-0.05, -0.05), (0.45, 0.35), seed=2)
    xy, kernel, jump_density = grid_reference(d, cfg, bounds)
    alpha, post = dense_forward_backward(*dense_model(d, cfg, xy, kernel, jump_density))
    got = grid_hmm(d, cfg, bounds)
    for (want_xy, want_jump), got_xy, got_jump in ((summaries(alpha, xy), got.causal_xy, got.causal_jump_probability),
                                                   (summaries(post, xy), got.offline_xy, got.jump_probability)):
        np.testing.assert_allclose(got_xy, want_xy, atol=1e-9)
        np.testing.assert_allclose(got_jump, want_jump, atol=1e-9)


def with_sd(d, seed):
    """The decodes with random predicted s.d. per step and axis (m) and those s.d. relative to their reference
    (`Decodes.relative_sd`), (N, 2) each: sd / their median over both axes and every step (the smoother's) and
    over both axes and the steps so far (the filter's)."""
    rng = np.random.default_rng(seed)
    sd = rng.uniform(0.02, 0.3, (len(d), 2))
    so_far = np.array([sd[i] / np.median(sd[: i + 1]) for i in range(len(sd))])
    return Decodes(**{**d.__dict__, "x_sd": sd[:, 0], "y_sd": sd[:, 1]}), sd / np.median(sd), so_far


def test_grid_hmm_with_sd_equals_dense_forward_backward():
    """Decodes with an s.d. per step and axis: the normal-regime s.d. is decode_sd_m x the relative s.d., its
    reference the median s.d. over the whole stream for the smoother, over the decodes so far for the filter."""
    bounds = (0.0, 0.0, 0.4, 0.3)
    d, rel, rel_so_far = with_sd(random_stream(60, (-0.05, -0.05), (0.45, 0.35), seed=4), seed=5)
    xy, kernel, jump_density = grid_reference(d, TINY, bounds)
    _, post = dense_forward_backward(*dense_model(d, TINY, xy, kernel, jump_density, TINY.decode_sd_m * rel))
    alpha, _ = dense_forward_backward(*dense_model(d, TINY, xy, kernel, jump_density, TINY.decode_sd_m * rel_so_far))
    got = grid_hmm(d, TINY, bounds)
    np.testing.assert_allclose(got.causal_xy, summaries(alpha, xy)[0], atol=1e-9)
    np.testing.assert_allclose(got.offline_xy, summaries(post, xy)[0], atol=1e-9)
    blind = grid_hmm(d, HmmConfig(**{**TINY.__dict__, "use_sd": False}), bounds)
    plain = grid_hmm(Decodes(**{**d.__dict__, "x_sd": None, "y_sd": None}), TINY, bounds)
    np.testing.assert_array_equal(blind.offline_xy, plain.offline_xy)
    assert np.abs(blind.offline_xy - got.offline_xy).max() > 1e-3


def t_maze():
    """A T: stem 0 -> 1 along x (0.4 m), arms 1 -> 2 (+y, 0.3 m) and 1 -> 3 (-y, 0.2 m)."""
    return Maze("T", np.array([[0.0, 0.0], [0.4, 0.0], [0.4, 0.3], [0.4, -0.2]]), np.array([[0, 1], [1, 2], [1, 3]]))


def test_track_states_and_distances_along_the_track():
    states = track_states(t_maze(), 0.1, 0.25)
    np.testing.assert_allclose(states.xy, [[0.05, 0], [0.15, 0], [0.25, 0], [0.35, 0], [0.4, 0.05], [0.4, 0.15],
                                           [0.4, 0.25], [0.4, -0.05], [0.4, -0.15]], atol=1e-12)
    # distance to the junction: the stem's states count back from node 1, the arms' from their start
    to_junction = np.array([0.35, 0.25, 0.15, 0.05, 0.05, 0.15, 0.25, 0.05, 0.15])
    arm = np.array([0, 0, 0, 0, 1, 1, 1, 2, 2])
    along = np.where(arm[:, None] == arm[None, :], np.abs(to_junction[:, None] - to_junction[None, :]),
                     to_junction[:, None] + to_junction[None, :])
    want = {(a, b): along[a, b] for a, b in zip(*np.nonzero(along <= 0.25 + 1e-9))}
    got = {(int(a), int(b)): float(x) for a, b, x in zip(states.source, states.target, states.along)}
    assert set(got) == set(want)
    for key, value in want.items():
        assert got[key] == pytest.approx(value, abs=1e-12)


def test_skeleton_hmm_equals_dense_forward_backward():
    """The T-maze's 9 states over 50 steps: the kernel is a Gaussian of (displacement - decoded move) over the
    states within reach_m along the track, normalised per source."""
    maze = t_maze()
    cfg = TINY
    states = track_states(maze, cfg.cell_m, cfg.reach_m)
    xy = states.xy
    reach = np.zeros((len(xy), len(xy)), dtype=bool)
    reach[states.target, states.source] = True  # [dest, source]
    d = random_stream(50, (0, -0.25), (0.45, 0.35), seed=3)
    u, sd = step_moves(d, cfg)

    def kernel(i):
        w = np.where(reach, gauss(np.linalg.norm(xy[:, None, :] - xy[None, :, :] - u[i], axis=2), sd[i]), 0.0)
        return w / w.sum(axis=0, keepdims=True)

    alpha, post = dense_forward_backward(*dense_model(d, cfg, xy, kernel, 1.0 / (maze.length * cfg.jump_spread_m)))
    got = skeleton_hmm(d, maze, cfg)
    np.testing.assert_allclose(got.causal_xy, summaries(alpha, xy)[0], atol=1e-9)
    np.testing.assert_allclose(got.offline_xy, summaries(post, xy)[0], atol=1e-9)
    np.testing.assert_allclose(got.jump_probability, summaries(post, xy)[1], atol=1e-9)
    # with an s.d. per step and axis, the normal regime's s.d. is decode_sd_m x the relative s.d. (the filter's: causal)
    weighted, rel, rel_so_far = with_sd(d, seed=6)
    _, post = dense_forward_backward(*dense_model(d, cfg, xy, kernel, 1.0 / (maze.length * cfg.jump_spread_m), cfg.decode_sd_m * rel))
    alpha, _ = dense_forward_backward(*dense_model(d, cfg, xy, kernel, 1.0 / (maze.length * cfg.jump_spread_m), cfg.decode_sd_m * rel_so_far))
    got = skeleton_hmm(weighted, maze, cfg)
    np.testing.assert_allclose(got.causal_xy, summaries(alpha, xy)[0], atol=1e-9)
    np.testing.assert_allclose(got.offline_xy, summaries(post, xy)[0], atol=1e-9)


def planted_jumps_stream(minutes=4.0, seed=5):
    """Figure-8 laps at 0.3 m/s, decoded with AR(1) position noise (4 cm, 0.3 s), speed and direction noise, and
    stretches (mean 4 s, one every 20 s) held at a skeleton point on another arm >= 0.5 m away."""
    noise = Perturbation(pos_noise_m=0.04, pos_tau_s=0.3, jump_rate_hz=0.05, jump_duration_s=4.0, jump_min_m=0.5,
                         speed_noise_mps=0.05, speed_tau_s=0.5, direction_noise_rad=0.3, direction_tau_s=0.5)
    session = lap_session(minutes=minutes, fs=200.0)
    return oracle_stream(session, OracleConfig(noise=noise, seed=seed)), session.maze


def test_hmms_recover_the_truth_through_planted_jumps_better_than_rts():
    d, maze = planted_jumps_stream()
    ref = np.c_[d.ref_x, d.ref_y]
    mae = lambda xy: float(np.mean(np.linalg.norm(xy - ref, axis=1)))  # noqa: E731
    jumped = np.linalg.norm(np.c_[d.x, d.y] - ref, axis=1) > 0.4
    assert 0.1 < jumped.mean() < 0.3  # the planted stretches are there
    kalman = kalman_tracks(d)
    grid = grid_hmm(d)
    skeleton = skeleton_hmm(d, maze, HmmConfig.skeleton())
    rts, kf = mae(kalman.smoothed), mae(kalman.filtered)
    assert mae(grid.offline_xy) < 0.8 * rts and mae(skeleton.offline_xy) < 0.8 * rts
    assert mae(grid.causal_xy) < kf and mae(skeleton.causal_xy) < kf
    # the smoother knows when the decoder jumped
    assert grid.jump_probability[jumped].mean() > 0.5 > grid.jump_probability[~jumped].mean()


def test_causal_filter_does_not_look_ahead():
    """The filter at step i is the same when the stream ends at i (the grid's bounds fixed: by default they
    are the decodes' extent); the smoother's is not."""
    d, maze = planted_jumps_stream(minutes=1.0)
    bounds = (-0.2, -0.2, 1.5, 1.9)
    cfg = HmmConfig(memory_mb=0.0, checkpoint_steps=16)
    full_grid, full_skeleton = grid_hmm(d, cfg, bounds), skeleton_hmm(d, maze, cfg)
    for stop in (3, 100, 301):
        part = d.slice(0, stop)
        np.testing.assert_array_equal(grid_hmm(part, cfg, bounds).causal_xy, full_grid.causal_xy[:stop])
        np.testing.assert_array_equal(skeleton_hmm(part, maze, cfg).causal_xy, full_skeleton.causal_xy[:stop])
    # the smoother does look ahead
    assert not np.allclose(grid_hmm(d.slice(0, 100), cfg, bounds).offline_xy, full_grid.offline_xy[:100])


def test_the_filter_ignores_later_decodes_sd_and_the_smoother_does_not():
    """With s.d. the filter's reference s.d. is the median over the decodes so far, so the later decodes' s.d.
    (here 10x) leave its earlier steps as they are; the smoother's is the stream's median, which they move."""
    d, maze = planted_jumps_stream(minutes=1.0)
    d, _, _ = with_sd(d, seed=1)
    wider = Decodes(**{**d.__dict__, "x_sd": np.r_[d.x_sd[:200], 10 * d.x_sd[200:]], "y_sd": np.r_[d.y_sd[:200], 10 * d.y_sd[200:]]})
    bounds = (-0.2, -0.2, 1.5, 1.9)
    for run in (lambda s: skeleton_hmm(s, maze, HmmConfig.skeleton()), lambda s: grid_hmm(s, HmmConfig(), bounds)):
        base, moved = run(d), run(wider)
        np.testing.assert_array_equal(moved.causal_xy[:200], base.causal_xy[:200])
        np.testing.assert_array_equal(moved.causal_jump_probability[:200], base.causal_jump_probability[:200])
        assert np.abs(moved.offline_xy[:200] - base.offline_xy[:200]).max() > 1e-3
    for stream in (d, Decodes(**{**d.__dict__, "x_sd": None, "y_sd": None})):  # the filter alone: the same filter
        full, alone = skeleton_hmm(stream, maze, HmmConfig.skeleton()), skeleton_hmm(stream, maze, HmmConfig.skeleton(), smooth=False)
        np.testing.assert_array_equal(alone.causal_xy, full.causal_xy)
        np.testing.assert_array_equal(alone.causal_jump_probability, full.causal_jump_probability)
        assert np.isnan(alone.offline_xy).all() and np.isnan(alone.jump_probability).all()


def test_bad_input_is_refused():
    d = random_stream(1, (0, 0), (1, 1), seed=0)
    with pytest.raises(ValueError, match="at least two decodes"):
        grid_hmm(d)
    with pytest.raises(ValueError, match="decode_sd_m"):
        HmmConfig(decode_sd_m=0)
    with pytest.raises(ValueError, match="floor_weight"):
        HmmConfig(floor_weight=1.0)
    far = random_stream(10, (0, 0), (500, 500), seed=0)
    with pytest.raises(ValueError, match="cells"):
        grid_hmm(far)


def test_grid_keeps_the_mass_of_a_rat_moving_out_at_the_edge():
    """A fast move out of the grid from its edge cell: the kernel's in-grid mass is ~1e-16 of it, and the
    step must still put the whole mass back on the grid (at the edge) rather than lose or blow it up."""
    from brainslam_ti.evaluation.hmm import AxisMove

    move = AxisMove(50, -5.2, 0.6, axis=-1)
    a = np.zeros(50)
    a[0] = 1.0
    out = move.apply(a)
    assert np.all(np.isfinite(out)) and out.sum() == pytest.approx(1.0, rel=1e-9) and out[0] > 0.99
