"""Fitting a decode error model to real decodes: `error_statistics` measures a stream's errors against its
reference (position s.d., autocorrelation time, bias-map variance, tail fraction and stretch length, speed and
direction errors) and `fit_cnn_like` fits the cnn-like `Perturbation` to them by simulate-and-correct rounds
(tools/fit_error_model.py prints the comparison).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np

from ..geometry import phase_angle
from .decodes import Decodes
from ..recording.maze import Maze
from .perturb import Perturbation, near_turn, perturb

#: A decode whose position error exceeds this (m) is in the tail (a jump to another place).
TAIL_M = 0.4
#: Tail steps separated by at most this long (s) of smaller errors belong to one tail stretch.
TAIL_GAP_S = 0.25
#: A step whose reference speed is at least this (m/s) is moving (the CNN labels' moving threshold); direction
#: errors are measured on moving steps only: a resting rat has no travel direction, and the SLAM holds its
#: heading then.
MOVING_MPS = 0.05
#: Bin length (m) along the skeleton of the bias map.
BIAS_BIN_M = 0.1
#: A bin enters the bias map when each half of the stream has at least this many non-tail steps in it.
BIAS_BIN_STEPS = 3
#: Longest lag (s) searched for an autocorrelation time.
MAX_LAG_S = 60.0
#: The fit corrects the jump parameters only when the simulations hold at least this many tail stretches
#: (fewer make the correction noise); otherwise they keep their direct estimate.
MIN_TAIL_STRETCHES = 40
#: The statistics of `error_statistics`, with their report units (cm, s, deg, %).
STATISTICS = {
    "pos_sd_rest_m": "position error s.d. per axis, resting, non-tail (cm)",
    "pos_sd_moving_m": "position error s.d. per axis, moving, non-tail (cm)",
    "pos_tau_s": "position error autocorrelation time (s)",
    "bias_var_m2": "bias-map variance (cm^2)",
    "tail_frac": f"tail fraction: position error > {100 * TAIL_M:g} cm (%)",
    "tail_run_s": f"mean tail stretch, gaps <= {TAIL_GAP_S:g} s bridged (s)",
    "speed_gain": "speed gain: mean decoded / mean true - 1 (%)",
    "speed_sd_mps": "speed error s.d. after the gain, moving (cm/s)",
    "speed_rest_sd_mps": "speed error s.d. after the gain, resting (cm/s)",
    "speed_tau_s": "speed error autocorrelation time (s)",
    "dir_sd_rad": "direction error s.d., moving, away from turns (deg)",
    "dir_turn_sd_rad": "direction error s.d., moving, near turns (deg)",
    "dir_tau_s": "direction error autocorrelation time, moving (s)",
}


def _on_grid(t: np.ndarray) -> tuple[np.ndarray, float]:
    """(N,) integer step index of each time on the stream's regular grid, and the grid step (s)."""
    dt = float(np.median(np.diff(t)))
    return np.round((t - t[0]) / dt).astype(np.int64), dt


def correlation_time(t: np.ndarray, values: np.ndarray, valid: np.ndarray) -> float:
    """First lag (s, linearly interpolated) at which the autocorrelation of values (N,) or (N, k) (columns
    pooled, each mean-removed over the valid steps) falls below exp(-1); MAX_LAG_S if it never does, nan for
    values without variance."""
    k, dt = _on_grid(t)
    v = np.asarray(values, dtype=np.float64).reshape(len(t), -1)
    grid = np.full((k[-1] + 1, v.shape[1]), np.nan)
    grid[k[valid]] = v[valid] - v[valid].mean(axis=0)
    ok = np.isfinite(grid)
    g = np.where(ok, grid, 0.0)
    var = (g * g).sum() / ok.sum()
    if not var > 0:
        return float("nan")
    prev = 1.0
    for lag in range(1, min(int(MAX_LAG_S / dt), len(grid) - 1) + 1):
        pairs = (ok[lag:] & ok[:-lag]).sum()
        r = (g[lag:] * g[:-lag]).sum() / pairs / var if pairs else np.nan
        if r < math.exp(-1):
            return float(dt * (lag - 1 + (prev - math.exp(-1)) / (prev - r)))
        prev = r
    return MAX_LAG_S


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x**2))) if len(x) else float("nan")


def _bias_map_variance(d: Decodes, err: np.ndarray, core: np.ndarray, maze: Maze) -> float:
    """Mean over skeleton bins (BIAS_BIN_M, by reference position) and axes of the product of the mean non-tail
    error in the first half of the stream and in the second (nan without a bin seen in both)."""
    k, _ = _on_grid(d.t)
    linear = maze.project(np.c_[d.ref_x, d.ref_y][core]).linear
    flat = 2 * np.floor(linear / BIAS_BIN_M).astype(np.int64) + (k[core] >= k[-1] / 2)
    n_bins = int(flat.max()) // 2 + 1 if len(flat) else 0
    counts = np.bincount(flat, minlength=2 * n_bins).reshape(n_bins, 2)
    both = (counts >= BIAS_BIN_STEPS).all(axis=1)
    if not both.any():
        return float("nan")
    products = []
    for axis in range(2):
        means = np.bincount(flat, weights=err[core, axis], minlength=2 * n_bins).reshape(n_bins, 2)[both] / counts[both]
        products.append(means[:, 0] * means[:, 1])
    return float(np.mean(np.concatenate(products)))


def error_statistics(d: Decodes, maze: Maze, turn_window_s: float = Perturbation.turn_window_s) -> dict[str, float]:
    """The errors of a stream against its reference, as STATISTICS names them (SI units, fractions of 1), and
    tail_stretches (the count behind tail_run_s).

    Steps with every reference finite count. Resting / moving: reference speed below / at least MOVING_MPS.
    Position s.d.: RMS error per axis (about zero, so a mean offset counts) over non-tail steps. Bias-map
    variance: `_bias_map_variance`; time-correlated noise averages out of it, a bias fixed to places does not.
    Speed gain: mean decoded / mean true speed - 1; the speed s.d.s are of decoded - (1 + gain) true speed.
    Near a turn: `near_turn` of the reference direction with turn_window_s.
    """
    if not d.has_reference or d.ref_speed is None or d.ref_direction is None:
        raise ValueError("error statistics need every reference column (ref_x, ref_y, ref_speed, ref_direction)")
    keep = np.isfinite(d.ref_x) & np.isfinite(d.ref_y) & np.isfinite(d.ref_speed) & np.isfinite(d.ref_direction)
    if keep.sum() < 2:
        raise ValueError("error statistics need at least two steps with a finite reference")
    d = Decodes(**{k: (None if v is None else v[keep]) for k, v in d.__dict__.items()})
    _, dt = _on_grid(d.t)
    err = np.c_[d.x - d.ref_x, d.y - d.ref_y]
    tail = np.linalg.norm(err, axis=1) > TAIL_M
    moving = d.ref_speed >= MOVING_MPS
    core = ~tail
    hits = np.flatnonzero(tail)
    breaks = np.flatnonzero(np.diff(d.t[hits]) > TAIL_GAP_S + dt / 2)
    stretches_s = [d.t[b[-1]] - d.t[b[0]] + dt for b in np.split(hits, breaks + 1)] if len(hits) else []
    gain = float(d.speed.mean() / d.ref_speed.mean() - 1.0)
    speed_res = d.speed - (1.0 + gain) * d.ref_speed
    dir_err = phase_angle(d.direction - d.ref_direction)
    turn = near_turn(d.t, d.ref_direction, turn_window_s)
    return {
        "pos_sd_rest_m": _rms(err[core & ~moving]),
        "pos_sd_moving_m": _rms(err[core & moving]),
        "pos_tau_s": correlation_time(d.t, err, core),
        "bias_var_m2": _bias_map_variance(d, err, core, maze),
        "tail_frac": float(tail.mean()),
        "tail_run_s": float(np.mean(stretches_s)) if stretches_s else 0.0,
        "tail_stretches": float(len(stretches_s)),
        "speed_gain": gain,
        "speed_sd_mps": _rms(speed_res[moving] - speed_res[moving].mean()),
        "speed_rest_sd_mps": _rms(speed_res[~moving] - speed_res[~moving].mean()),
        "speed_tau_s": correlation_time(d.t, speed_res, np.ones(len(d), dtype=bool)),
        "dir_sd_rad": _rms(dir_err[moving & ~turn]),
        "dir_turn_sd_rad": _rms(dir_err[moving & turn]),
        "dir_tau_s": correlation_time(d.t, dir_err, moving),
    }


def reference_stream(d: Decodes) -> Decodes:
    """The clean stream of a stream's reference: its steps with every reference finite, decoded as the truth."""
    if not d.has_reference or d.ref_speed is None or d.ref_direction is None:
        raise ValueError("a reference stream needs every reference column (ref_x, ref_y, ref_speed, ref_direction)")
    keep = np.isfinite(d.ref_x) & np.isfinite(d.ref_y) & np.isfinite(d.ref_speed) & np.isfinite(d.ref_direction)
    ref = [v[keep] for v in (d.ref_x, d.ref_y, d.ref_speed, d.ref_direction)]
    return Decodes(d.t[keep], *ref, *(v.copy() for v in ref))


def simulated_statistics(clean: Decodes, p: Perturbation, maze: Maze, seeds: Sequence[int],
                         turn_window_s: float | None = None) -> tuple[dict[str, float], dict[str, float]]:
    """Mean and s.d. over seeds of the `error_statistics` of `perturb(clean, p, maze, seed)`; the mean tail
    stretch pools the stretches of every seed, tail_stretches is their total."""
    window = p.turn_window_s if turn_window_s is None else turn_window_s
    runs = [error_statistics(perturb(clean, p, maze, s), maze, window) for s in seeds]
    mean = {k: float(np.mean([r[k] for r in runs])) for k in runs[0]}
    sd = {k: float(np.std([r[k] for r in runs])) for k in runs[0]}
    total = sum(r["tail_stretches"] for r in runs)
    mean["tail_run_s"] = sum(r["tail_run_s"] * r["tail_stretches"] for r in runs) / total if total else 0.0
    mean["tail_stretches"] = float(total)
    return mean, sd


@dataclass(frozen=True)
class FitConfig:
    """iterations: rounds of simulate-and-correct after the direct estimate; seeds: noise seeds of the
    simulations averaged per round; turn_window_s: half-width of a turn (s); place_scale_m: correlation
    length of the place bias (m), not fitted: a few minutes of decodes visit each place too rarely to fit it
    (on seed 1's CNN decodes the cross-half bias covariance of 10 cm bins fell to 0.8, 0.5 and 0.2 of its
    zero-separation value at 0.3, 0.4 and 0.5 m, about a 0.35 m Gaussian correlation length)."""

    iterations: int = 6
    seeds: tuple[int, ...] = tuple(range(64))
    turn_window_s: float = Perturbation.turn_window_s
    place_scale_m: float = Perturbation.place_scale_m


def _update(p: Perturbation, want: dict, got: dict, moving_v2: float) -> Perturbation:
    """One simulate-and-correct step: each parameter moved so that its statistic would land on `want`.
    Variances add (resting position variance = noise + place bias; moving adds jitter^2 speed^2 / 2 per axis,
    moving_v2 the mean squared moving speed, m^2/s^2), times and rates scale, the gain shifts, and the speed
    knee scales inversely with the resting speed s.d. it sets."""
    def delta(name: str) -> float:
        return want[name] ** 2 - got[name] ** 2

    def add(cur: float, change: float, scale: float = 1.0) -> float:
        return math.sqrt(max(cur**2 + change * scale, 0.0))

    def ratio(cur: float, w: float, g: float) -> float:
        return cur * w / g if g > 0 and w > 0 else cur

    bias = max(want["bias_var_m2"], 0.0) - max(got["bias_var_m2"], 0.0)
    tails = got["tail_stretches"] >= MIN_TAIL_STRETCHES
    return replace(
        p,
        pos_noise_m=add(p.pos_noise_m, delta("pos_sd_rest_m") - bias),
        pos_jitter_s=add(p.pos_jitter_s, delta("pos_sd_moving_m") - delta("pos_sd_rest_m"), 2.0 / moving_v2),
        pos_tau_s=ratio(p.pos_tau_s, want["pos_tau_s"], got["pos_tau_s"]),
        place_bias_m=add(p.place_bias_m, bias),
        jump_rate_hz=ratio(p.jump_rate_hz, want["tail_frac"], got["tail_frac"]) if tails else p.jump_rate_hz,
        jump_duration_s=ratio(p.jump_duration_s, want["tail_run_s"], got["tail_run_s"]) if tails else p.jump_duration_s,
        speed_gain=max(p.speed_gain + want["speed_gain"] - got["speed_gain"], -0.9),
        speed_noise_mps=add(p.speed_noise_mps, delta("speed_sd_mps")),
        speed_knee_mps=ratio(p.speed_knee_mps, got["speed_rest_sd_mps"], want["speed_rest_sd_mps"]),
        speed_tau_s=ratio(p.speed_tau_s, want["speed_tau_s"], got["speed_tau_s"]),
        direction_noise_rad=add(p.direction_noise_rad, delta("dir_sd_rad")),
        direction_tau_s=ratio(p.direction_tau_s, want["dir_tau_s"], got["dir_tau_s"]),
        turn_noise_rad=add(p.turn_noise_rad, delta("dir_turn_sd_rad") - delta("dir_sd_rad")),
    )


def fit_cnn_like(d: Decodes, maze: Maze, cfg: FitConfig = FitConfig()) -> tuple[Perturbation, dict, dict]:
    """Fit the cnn-like model's parameters to a stream's errors against its reference: a direct estimate
    from `error_statistics`, then cfg.iterations rounds that simulate the model on the stream's own reference
    (`reference_stream`) and correct each parameter by its statistic's miss (`_update`). Returns (fitted
    model, measured statistics, statistics of streams simulated from the fit, mean over cfg.seeds)."""
    want = error_statistics(d, maze, cfg.turn_window_s)
    clean = reference_stream(d)
    moving = clean.speed >= MOVING_MPS
    moving_v2 = float(np.mean(clean.speed[moving] ** 2)) if moving.any() else 1.0
    frac, run = want["tail_frac"], max(want["tail_run_s"], 1e-3)
    bias = max(want["bias_var_m2"], 0.0)
    p = Perturbation(
        pos_noise_m=math.sqrt(max(want["pos_sd_rest_m"] ** 2 - bias, 0.0)),
        pos_jitter_s=math.sqrt(max(2 * (want["pos_sd_moving_m"] ** 2 - want["pos_sd_rest_m"] ** 2) / moving_v2, 0.0)),
        pos_tau_s=want["pos_tau_s"],
        place_bias_m=math.sqrt(bias), place_scale_m=cfg.place_scale_m,
        jump_rate_hz=frac / (run * (1.0 - frac)), jump_duration_s=run,
        speed_gain=want["speed_gain"], speed_noise_mps=want["speed_sd_mps"], speed_tau_s=want["speed_tau_s"],
        speed_knee_mps=MOVING_MPS,
        direction_noise_rad=want["dir_sd_rad"], direction_tau_s=want["dir_tau_s"],
        turn_noise_rad=math.sqrt(max(want["dir_turn_sd_rad"] ** 2 - want["dir_sd_rad"] ** 2, 0.0)),
        turn_window_s=cfg.turn_window_s,
    )
    got, _ = simulated_statistics(clean, p, maze, cfg.seeds)
    for _ in range(cfg.iterations):
        p = _update(p, want, got, moving_v2)
        got, _ = simulated_statistics(clean, p, maze, cfg.seeds)
    return p, want, got
