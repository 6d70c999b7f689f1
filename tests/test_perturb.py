"""Each error model does what it says, checked against independent expectations; the noise syntax; the fit."""

import math
from dataclasses import replace

import numpy as np
import pytest

from brainslam_ti.decoders.decodes import Decodes
from brainslam_ti.recording.maze import Maze
from brainslam_ti.decoders.error_fit import FitConfig, error_statistics, fit_cnn_like
from brainslam_ti.decoders.perturb import (
    CNN_LIKE, NOISE_MODELS, WHITE, Perturbation, alias_places, aliasing, bias_field, drop_steps,
    format_noise, near_turn, outliers, parse_noise, perturb, slow_bias,
)

MAZE = Maze.default()


def stream(n=5000, dt=0.032, seed=0):
    rng = np.random.default_rng(seed)
    edge = rng.integers(0, len(MAZE.edges), n)
    xy = MAZE.point_at(edge, rng.uniform(0, 1, n) * MAZE.edge_lengths[edge])
    speed = rng.uniform(0.1, 0.4, n)
    direction = rng.uniform(0, 2 * np.pi, n)
    t = dt * (1 + np.arange(n))
    return Decodes(t, xy[:, 0], xy[:, 1], speed, direction, xy[:, 0].copy(), xy[:, 1].copy(), speed.copy(), direction.copy())


def test_zero_perturbation_is_identity():
    d = stream()
    out = perturb(d, Perturbation(), MAZE, seed=1)
    for k in ("t", "x", "y", "speed", "direction"):
        assert np.array_equal(getattr(out, k), getattr(d, k))


def test_outlier_fraction_is_exact_and_on_the_skeleton():
    d = stream()
    out, mask = outliers(d, 0.13, MAZE, np.random.default_rng(2))
    assert mask.mean() == pytest.approx(0.13, abs=1 / len(d))
    moved = (out.x != d.x) | (out.y != d.y)
    assert np.array_equal(moved, mask)
    assert MAZE.project(np.c_[out.x, out.y]).distance.max() < 1e-9


def test_position_noise_size():
    d = stream(20000)
    out = perturb(d, Perturbation(pos_noise_m=0.07), MAZE, seed=3)
    assert np.std(out.x - d.ref_x) == pytest.approx(0.07, rel=0.03)
    assert np.array_equal(out.ref_x, d.ref_x)


def test_slow_bias_is_slow_and_sized():
    d = stream(20000)
    out = slow_bias(d, 0.05, 30.0, np.random.default_rng(4))
    bias = out.x - d.x
    assert bias.std() == pytest.approx(0.05, rel=1e-6)
    assert np.abs(np.diff(bias)).max() < 0.002  # smooth: < 2 mm per 32 ms step


def test_aliasing_sends_place_a_to_place_b():
    d = stream()
    a, b = alias_places(MAZE)
    # the two top corners of the default 1.3 x 1.7 m maze, A the left one
    np.testing.assert_array_equal(a, [0.0, 1.7])
    np.testing.assert_array_equal(b, [1.3, 1.7])
    out, mask = aliasing(d, 0.2, MAZE)
    ref = np.c_[d.ref_x, d.ref_y]
    assert mask.sum() > 0 and np.array_equal(mask, np.linalg.norm(ref - a, axis=1) <= 0.2)
    np.testing.assert_allclose(np.c_[out.x, out.y][mask] - b, ref[mask] - a, atol=1e-12)
    assert np.array_equal(out.x[~mask], d.x[~mask])


def test_speed_gain_and_direction_noise():
    d = stream(20000)
    out = perturb(d, Perturbation(speed_gain=0.2, direction_noise_rad=np.radians(15)), MAZE, seed=5)
    np.testing.assert_allclose(out.speed, 1.2 * d.speed)
    err = np.angle(np.exp(1j * (out.direction - d.direction)))
    assert np.degrees(err.std()) == pytest.approx(15, rel=0.03)


def test_drop_fraction_is_exact():
    d = stream(1001)
    out = drop_steps(d, 0.25, np.random.default_rng(6))
    assert len(out) == 1001 - 250 and out.t[0] == d.t[0]
    assert np.isin(out.t, d.t).all() and (np.diff(out.t) > 0).all()


@pytest.mark.parametrize("kwargs", [{"pos_noise_m": -1}, {"outlier_frac": 1.0}, {"speed_gain": -1.0}, {"drop_frac": float("nan")}])
def test_bad_perturbations_rejected(kwargs):
    with pytest.raises(ValueError):
        Perturbation(**kwargs)


def test_perturb_is_deterministic():
    d = stream()
    p = Perturbation(pos_noise_m=0.05, outlier_frac=0.1, drop_frac=0.1, speed_noise_mps=0.02)
    a, b = perturb(d, p, MAZE, seed=9), perturb(d, p, MAZE, seed=9)
    assert np.array_equal(a.x, b.x) and np.array_equal(a.t, b.t)
    assert not np.array_equal(perturb(d, p, MAZE, seed=10).x[:100], a.x[:100])


def autocorrelation(e, lag):
    return float(np.corrcoef(e[:-lag], e[lag:])[0, 1])


def test_ar1_position_error_has_its_sd_and_time_constant():
    # 200,000 steps of 0.125 s hold N dt / (2 tau) = 1,560 independent stretches of tau = 8 s: the s.d. is
    # known to ~2 %, the autocorrelation to ~0.025
    d = stream(200_000, dt=0.125)
    out = perturb(d, Perturbation(pos_noise_m=0.09, pos_tau_s=8.0), MAZE, seed=2)
    for e in (out.x - d.ref_x, out.y - d.ref_y):
        assert e.std() == pytest.approx(0.09, rel=0.06)
        assert autocorrelation(e, 64) == pytest.approx(math.exp(-1), abs=0.06)  # lag tau = 64 steps
        assert autocorrelation(e, 128) == pytest.approx(math.exp(-2), abs=0.06)
        assert autocorrelation(e, 8) == pytest.approx(math.exp(-1 / 8), abs=0.03)
    assert abs(autocorrelation(out.x - d.ref_x, 1) - autocorrelation(out.y - d.ref_y, 1)) < 0.01
    assert abs(np.corrcoef(out.x - d.ref_x, out.y - d.ref_y)[0, 1]) < 0.06  # independent axes
    white = perturb(d, Perturbation(pos_noise_m=0.09), MAZE, seed=2)
    assert abs(autocorrelation(white.x - d.ref_x, 1)) < 0.01  # tau 0: white


def test_bias_field_is_fixed_per_seed_smooth_and_sized():
    # a grid over the maze's floor; the field is a Gaussian process of s.d. 5 cm and correlation
    # exp(-d^2 / (2 * 0.3^2)): E[b^2] = sd^2 everywhere, E[b(x) b(x + 0.3 m)] = exp(-1/2) sd^2,
    # and a directional derivative of s.d. sd / scale
    gx, gy = np.meshgrid(np.linspace(0, 1.3, 27), np.linspace(0, 1.7, 35))
    pts = np.c_[gx.ravel(), gy.ravel()]
    sq, cross, slope, maxstep = [], [], [], []
    for seed in range(40):
        f = bias_field(0.05, 0.3, np.random.default_rng(seed))
        b, shifted, near = f(pts), f(pts + [0.3, 0.0]), f(pts + [0.0, 0.001])
        sq.append(np.mean(b**2))
        cross.append(np.mean(b * shifted))
        slope.append(np.mean(((near - b) / 0.001) ** 2))
        maxstep.append(np.abs(f(pts + [0.01, 0.0]) - b).max())
    assert math.sqrt(np.mean(sq)) == pytest.approx(0.05, rel=0.1)
    assert np.mean(cross) / np.mean(sq) == pytest.approx(math.exp(-0.5), abs=0.08)
    assert math.sqrt(np.mean(slope)) == pytest.approx(0.05 / 0.3, rel=0.1)
    assert max(maxstep) < 0.01  # no jumps: < 1 cm of bias change over 1 cm of floor
    # through perturb: the same seed puts the same bias at the same place, whatever the stream
    p = Perturbation(place_bias_m=0.05)
    a, b = stream(3000, seed=1), stream(3000, seed=2)
    both = Decodes(*(np.r_[getattr(a, k), getattr(b, k)] if k != "t" else np.r_[a.t, a.t[-1] + b.t]
                     for k in ("t", "x", "y", "speed", "direction", "ref_x", "ref_y", "ref_speed", "ref_direction")))
    pa, pboth = perturb(a, p, MAZE, seed=7), perturb(both, p, MAZE, seed=7)
    np.testing.assert_allclose(pboth.x[:3000] - both.x[:3000], pa.x - a.x, atol=1e-12)
    assert not np.allclose(perturb(a, p, MAZE, seed=8).x, pa.x)
    # and turning other parts on does not change the field
    noisy = perturb(a, replace(p, speed_noise_mps=0.1, direction_noise_rad=0.2), MAZE, seed=7)
    np.testing.assert_array_equal(noisy.x, pa.x)


def test_jump_fraction_duration_and_distance_match_the_setting():
    # 100,000 steps of 0.125 s at 0.05 jumps/s of 1 s: ~600 stretches, so the fraction r d / (1 + r d) =
    # 4.76 % and the mean length are known to ~6 % (1 s.d.)
    d = stream(100_000, dt=0.125)
    p = Perturbation(jump_rate_hz=0.05, jump_duration_s=1.0, jump_min_m=0.4)
    out = perturb(d, p, MAZE, seed=3)
    moved = (out.x != d.x) | (out.y != d.y)
    assert p.jump_fraction == pytest.approx(0.05 / 1.05)
    assert moved.mean() == pytest.approx(p.jump_fraction, rel=0.2)
    edges = np.diff(np.r_[0, moved.astype(int), 0])
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    assert 0.125 * np.mean(ends - starts) == pytest.approx(1.0, rel=0.2)
    assert len(starts) / (0.125 * (~moved).sum()) == pytest.approx(0.05, rel=0.2)  # starts per second outside
    # each stretch sits at one skeleton point at least 0.4 m from where the rat was when it began
    for s0, e0 in zip(starts, ends):
        assert np.ptp(out.x[s0:e0]) == 0 and np.ptp(out.y[s0:e0]) == 0
        assert math.hypot(out.x[s0] - d.x[s0], out.y[s0] - d.y[s0]) >= 0.4
    assert MAZE.project(np.c_[out.x, out.y][moved]).distance.max() < 1e-9


def test_speed_gain_holds_under_noise():
    d = stream(50_000, dt=0.125)  # speeds 0.1-0.4 m/s: 2 cm/s noise is never clipped
    out = perturb(d, Perturbation(speed_gain=-0.15, speed_noise_mps=0.02, speed_tau_s=2.0), MAZE, seed=4)
    assert out.speed.mean() / d.speed.mean() == pytest.approx(0.85, abs=0.005)
    assert np.std(out.speed - 0.85 * d.speed) == pytest.approx(0.02, rel=0.1)


def lap_stream(minutes=30.0, dt=0.125):
    """Constant-speed figure-8 laps (0.3 m/s): straight runs and 90-degree turns at the nodes."""
    route = [1, 4, 3, 0, 1, 4, 5, 2, 1]
    pts = MAZE.nodes[route]
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.r_[0, np.cumsum(seg)]
    t = dt * (1 + np.arange(int(minutes * 60 / dt)))
    s = np.mod(0.3 * t, cum[-1])
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    xy = pts[k] + ((s - cum[k]) / seg[k])[:, None] * (pts[k + 1] - pts[k])
    step = pts[k + 1] - pts[k]
    direction = np.mod(np.arctan2(step[:, 1], step[:, 0]), 2 * np.pi)
    speed = np.full(len(t), 0.3)
    return Decodes(t, xy[:, 0], xy[:, 1], speed, direction, xy[:, 0].copy(), xy[:, 1].copy(), speed.copy(), direction.copy())


def test_direction_errors_concentrate_around_turns():
    d = lap_stream()
    turn = near_turn(d.t, d.ref_direction, 2.0)
    # a 90-degree corner every 0.65-1.7 m at 0.3 m/s; +-2 s around each one is near it
    assert 0.3 < turn.mean() < 0.8
    corner_times = d.t[np.flatnonzero(np.abs(np.angle(np.exp(1j * np.diff(d.ref_direction)))) > 1)]
    gap = np.abs(d.t[:, None] - corner_times[None, :]).min(axis=1)
    assert np.mean(turn == (gap < 2.0)) > 0.97  # all but the step at either edge of each window
    p = Perturbation(direction_noise_rad=math.radians(5), turn_noise_rad=math.radians(40), turn_window_s=2.0)
    out = perturb(d, p, MAZE, seed=5)
    err = np.degrees(np.angle(np.exp(1j * (out.direction - d.ref_direction))))
    assert err[~turn].std() == pytest.approx(5.0, rel=0.05)
    assert err[turn].std() == pytest.approx(math.hypot(5, 40), rel=0.05)


@pytest.mark.parametrize("text, expected", [
    ("white", WHITE),
    ("cnn-like", CNN_LIKE),
    ("none", Perturbation()),
    ("white:pos=0.03,speed=0.02,dir=10", WHITE),
    ("pos=0.03, speed=0.02, dir=10", WHITE),
    ("cnn-like:tau=8,dir=15", replace(CNN_LIKE, pos_tau_s=8.0, direction_noise_rad=math.radians(15))),
    ("cnn-like:pos_noise_m=0.1,turn_noise_deg=90", replace(CNN_LIKE, pos_noise_m=0.1, turn_noise_rad=math.pi / 2)),
    ("none:jump_rate=0.02,jump_s=1.5,gain=-0.1", Perturbation(jump_rate_hz=0.02, jump_duration_s=1.5, speed_gain=-0.1)),
])
def test_noise_syntax_reads_models_and_overrides(text, expected):
    got = parse_noise(text)
    for name in expected.__dataclass_fields__:
        assert getattr(got, name) == pytest.approx(getattr(expected, name), rel=1e-12, abs=1e-15), name


def test_noise_syntax_round_trips():
    assert format_noise(CNN_LIKE) == "cnn-like" and format_noise(WHITE) == "white" and format_noise(Perturbation()) == "none"
    assert format_noise(replace(CNN_LIKE, pos_tau_s=8.0)) == "cnn-like:tau=8.0"
    rng = np.random.default_rng(0)
    for model in NOISE_MODELS.values():
        p = replace(model, pos_noise_m=float(rng.uniform(0, 0.2)), direction_noise_rad=float(rng.uniform(0, 1)),
                    speed_gain=float(rng.uniform(-0.3, 0.3)), jump_duration_s=float(rng.uniform(0.5, 2)))
        back = parse_noise(format_noise(p))
        for name in p.__dataclass_fields__:
            assert getattr(back, name) == pytest.approx(getattr(p, name), rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("text, message", [
    ("pink", "unknown noise model 'pink'"),
    ("cnn-like:colour=3", "unknown noise key 'colour'"),
    ("white:pos", "bad noise item 'pos'"),
    ("white:dir=abc", "bad noise value 'abc' for dir"),
    ("white:pos=-1", "pos_noise_m must be a finite number >= 0"),
    ("white:outliers=1", "outlier_frac must be < 1"),
    ("cnn-like:gain=-1", "speed_gain must be > -1"),
    ("cnn-like:jump_s=0", "jump_duration_s must be > 0"),
])
def test_noise_syntax_rejects_bad_input_readably(text, message):
    with pytest.raises(ValueError, match=message):
        parse_noise(text)


def behaviour_stream(minutes, seed):
    """The clean stream of the generator's behaviour model (pauses, laps, turns) at the CNN's step."""
    from synth.behaviour import BehaviourConfig, simulate_behaviour

    t = np.arange(0.125, 60.0 * minutes, 0.125)
    s = simulate_behaviour(MAZE, 60.0 * minutes, BehaviourConfig(), np.random.default_rng(seed)).state_at(t)
    pos, speed, direction = s["pos"], s["speed"], s["direction"]
    return Decodes(t, pos[:, 0], pos[:, 1], speed, direction, pos[:, 0].copy(), pos[:, 1].copy(), speed.copy(), direction.copy())


#: Known parameters for the recovery test, and the tolerance of each (relative; the gain absolute): about
#: 3 s.d. of the fit over 8 streams simulated with them (25 min each, noise seeds 100-107, FitConfig as in the
#: test), whose fits were unbiased to within 13 % and spread by (s.d.): pos 36 %, tau 20 %, jitter 16 %,
#: place bias 15 %, jump rate 29 %, jump length 28 %, gain 0.004, speed 3 %, speed tau 6 %, knee 15 %,
#: dir 1.2 %, dir tau 12 %, turn 2.3 %. The resting noise under the place bias (pos) is the least determined.
KNOWN = replace(CNN_LIKE, pos_noise_m=0.03, pos_tau_s=2.0, pos_jitter_s=0.25, place_bias_m=0.03, jump_rate_hz=0.01,
                jump_duration_s=1.0, speed_gain=-0.05, speed_noise_mps=0.05, speed_tau_s=0.7, speed_knee_mps=0.07,
                direction_noise_rad=math.radians(8), direction_tau_s=0.3, turn_noise_rad=math.radians(60))
TOLERANCE = {"pos_noise_m": 1.0, "pos_tau_s": 0.6, "pos_jitter_s": 0.5, "place_bias_m": 0.45, "jump_rate_hz": 0.9,
             "jump_duration_s": 0.85, "speed_gain": 0.015, "speed_noise_mps": 0.1, "speed_tau_s": 0.2,
             "speed_knee_mps": 0.45, "direction_noise_rad": 0.05, "direction_tau_s": 0.36, "turn_noise_rad": 0.07}


def test_fit_recovers_known_parameters():
    clean = behaviour_stream(25.0, seed=7)
    noisy = perturb(clean, KNOWN, MAZE, seed=100)
    fit, measured, simulated = fit_cnn_like(noisy, MAZE, FitConfig(iterations=4, seeds=tuple(range(16))))
    for name, tol in TOLERANCE.items():
        want, got = getattr(KNOWN, name), getattr(fit, name)
        assert got == pytest.approx(want, abs=tol) if name == "speed_gain" else got == pytest.approx(want, rel=tol), name
    # what the fit does not fit stays as configured
    assert (fit.place_scale_m, fit.turn_window_s, fit.jump_min_m) == (CNN_LIKE.place_scale_m, 0.5, CNN_LIKE.jump_min_m)
    # and the statistics of streams simulated from the fit land on the measured ones
    for name in ("pos_sd_rest_m", "pos_sd_moving_m", "speed_sd_mps", "dir_sd_rad", "dir_turn_sd_rad"):
        assert simulated[name] == pytest.approx(measured[name], rel=0.05), name


def test_error_statistics_of_a_clean_stream_are_zero():
    clean = behaviour_stream(5.0, seed=1)
    st = error_statistics(clean, MAZE)
    for name in ("pos_sd_rest_m", "pos_sd_moving_m", "bias_var_m2", "tail_frac", "tail_run_s", "speed_gain",
                 "speed_sd_mps", "speed_rest_sd_mps", "dir_sd_rad", "dir_turn_sd_rad"):
        assert st[name] == pytest.approx(0.0, abs=1e-12), name
    assert all(math.isnan(st[name]) for name in ("pos_tau_s", "speed_tau_s", "dir_tau_s"))  # no error, no time
