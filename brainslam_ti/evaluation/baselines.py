"""Trajectory baselines that get exactly the SLAM's inputs: the decode stream (t, x, y, speed, direction).

A Kalman filter on the decoded positions, with the decoded velocity (speed along direction) as its control
input, is the causal baseline for the online SLAM pose; its Rauch-Tung-Striebel smoother is the offline
baseline for the final map (`baseline_trajectories` adds the HMM smoothers of `hmm`, which model the decoder's
jumps to other places, and with a maze the skeleton HMM). Per axis, independently and with the same parameters:
  predict   x[i] = x[i-1] + dt[i] * v[i] + w,   w ~ N(0, (vel_sd_mps * dt[i])^2)   (v: decoded velocity)
  measure   z[i] = x[i] + e,                    e ~ N(0, pos_sd_m^2)                 (z: decoded position)
with dt[i] = t[i] - t[i-1] and x[0] = z[0]. By default the ratio of the two noise levels is set so that the
filter's steady-state gain per step is 1 - exp(-dt / time_constant_s), the time constant of the SLAM front end's
own position fusion (`RatSLAMConfig.position_fusion_s`, 1 s), so the baselines get the tuning the SLAM got; the
overall scale (reported, not needed for the estimate) is the maximum-likelihood one. With time_constant_s =
None both levels are fitted by maximum likelihood of the innovations (label-free), which on decodes with
time-correlated errors (a CNN's 8-s windows) picks a tiny position noise and so hardly filters at all. Stray
decodes are gated as the SLAM front end gates them (`RatSLAMConfig.outlier_gate_m`, `outlier_window_s`): a
decode further than `gate_m` from the prediction is not used, unless the decodes before it have already been
skipped for half of `gate_window_s`, so a stray run shorter than that is ignored while a filter that has lost
the rat takes the decodes again.
Decodes with a predicted s.d. (x_sd, y_sd) weigh each decode by it: the measurement s.d. of step i on an axis is
pos_sd_m times that axis's s.d. at step i over a reference s.d. (`Decodes.relative_sd`: the median s.d. over the
decodes so far for the filter, over the whole stream for the smoother), so a decode the decoder doubts counts
less and a typical one gets the noise level (and time constant) described above; the gate is unchanged.
Without s.d. (or with `use_sd` off) every decode has pos_sd_m, as before.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..decoders.decodes import Decodes
from ..recording.maze import Maze
from ..recording.maze_fit import MazeFitConfig, MazeFitError, fit_maze
from .hmm import HmmConfig, grid_hmm, skeleton_hmm

#: Candidate noise levels of the maximum-likelihood fit: position s.d. (m) and velocity s.d. (m/s).
POS_SD_GRID_M = np.geomspace(0.003, 0.5, 16)
VEL_SD_GRID_MPS = np.geomspace(0.003, 1.0, 16)


@dataclass(frozen=True)
class KalmanConfig:
    """time_constant_s: fixes the noise ratio by the steady-state gain 1 - exp(-dt / time_constant_s) (s; None:
    fit both levels); pos_sd_m: s.d. of a decoded position per axis (m; with a time constant it sets the scale,
    None: fitted); vel_sd_mps: s.d. of the decoded velocity per axis (m/s), white from step to step (with a time
    constant it follows from the ratio); both given: used as they are. gate_m (m): decodes further than this
    from the prediction are skipped (0: every decode is used), at most half of gate_window_s (s) in a row.
    use_sd: weigh each decode by its predicted s.d. when the decodes carry one (see the module doc)."""

    time_constant_s: float | None = 1.0
    pos_sd_m: float | None = None
    vel_sd_mps: float | None = None
    gate_m: float = 0.25
    gate_window_s: float = 0.5
    use_sd: bool = True

    def __post_init__(self) -> None:
        for name in ("pos_sd_m", "vel_sd_mps"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ValueError(f"KalmanConfig.{name} must be > 0 or None, got {value!r}")
        if self.time_constant_s is not None and not self.time_constant_s > 0:
            raise ValueError(f"KalmanConfig.time_constant_s must be > 0 or None, got {self.time_constant_s!r}")
        if not (self.gate_m >= 0 and self.gate_window_s >= 0):
            raise ValueError(f"KalmanConfig.gate_m and gate_window_s must be >= 0, got {self.gate_m!r} and {self.gate_window_s!r}")


@dataclass
class KalmanTracks:
    """filtered (N, 2) m: the causal estimate at each step; smoothed (N, 2) m: the RTS estimate from the
    whole stream; pos_sd_m, vel_sd_mps: the noise levels used (pos_sd_m: that of a decode of the reference s.d. of
    `Decodes.relative_sd` when the decodes were weighed by their s.d.); rejected: decodes the filter's gate skipped; weighted: whether the decodes
    were weighed by their s.d."""

    filtered: np.ndarray
    smoothed: np.ndarray
    pos_sd_m: float
    vel_sd_mps: float
    rejected: int
    weighted: bool = False


def _inputs(decodes: Decodes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Measurements z (N, 2) m, control displacements u (N, 2) m (dt * decoded velocity; u[0] = 0) and dt (N,) s."""
    dt = np.diff(decodes.t, prepend=decodes.t[0])
    u = (decodes.speed * dt)[:, None] * np.column_stack([np.cos(decodes.direction), np.sin(decodes.direction)])
    return np.column_stack([decodes.x, decodes.y]), u, dt


def variance_weights(decodes: Decodes, use_sd: bool, causal: bool = False) -> np.ndarray:
    """(N, 2) factors of each step's measurement variance per axis: the squared `Decodes.relative_sd` (causal:
    its reference from the decodes so far) when use_sd and the decodes have s.d., else ones."""
    rel = decodes.relative_sd(causal) if use_sd else None
    return np.ones((len(decodes), 2)) if rel is None else rel**2


def innovation_nll(decodes: Decodes, pos_sd_m: np.ndarray, vel_sd_mps: np.ndarray, use_sd: bool = True) -> np.ndarray:
    """Negative log likelihood (up to a constant) of the decoded positions under the filter's model, for each
    pair of noise levels: pos_sd_m and vel_sd_mps are arrays of one shape (G,), the result has that shape.
    use_sd: each step's measurement variance scaled by `variance_weights`."""
    z, u, dt = _inputs(decodes)
    w = variance_weights(decodes, use_sd)
    r = np.asarray(pos_sd_m, dtype=np.float64)[:, None] ** 2  # (G, 1)
    q = np.asarray(vel_sd_mps, dtype=np.float64)[:, None] ** 2
    x = np.repeat(z[:1], len(r), axis=0)  # (G, 2)
    p = r * w[0]
    nll = np.zeros(len(r))
    for i in range(1, len(z)):
        x = x + u[i]
        p = p + q * dt[i] ** 2
        s = p + r * w[i]
        e = z[i] - x
        nll += np.sum(np.log(s) + e * e / s, axis=1)
        k = p / s
        x = x + k * e
        p = (1.0 - k) * p
    return nll


def fit_noise(decodes: Decodes, cfg: KalmanConfig = KalmanConfig()) -> tuple[float, float]:
    """(pos_sd_m, vel_sd_mps): the configured values; unless both are given, either the levels whose ratio gives
    the steady-state gain of cfg.time_constant_s, scaled to maximum likelihood, or (time constant None) each
    None replaced by the maximum-likelihood one on the grids POS_SD_GRID_M x VEL_SD_GRID_MPS."""
    if cfg.pos_sd_m is not None and cfg.vel_sd_mps is not None:
        return cfg.pos_sd_m, cfg.vel_sd_mps
    if cfg.time_constant_s is not None:
        dt = float(np.median(np.diff(decodes.t)))
        gain = -np.expm1(-dt / cfg.time_constant_s)
        ratio = np.sqrt(gain * gain / (1.0 - gain)) / dt  # vel_sd / pos_sd: (vel_sd dt)^2 = gain^2 / (1 - gain) pos_sd^2
        scales = POS_SD_GRID_M if cfg.pos_sd_m is None else np.array([cfg.pos_sd_m])
        best = int(np.argmin(innovation_nll(decodes, scales, ratio * scales, cfg.use_sd)))
        return float(scales[best]), float(ratio * scales[best])
    pos = np.array([cfg.pos_sd_m]) if cfg.pos_sd_m is not None else POS_SD_GRID_M
    vel = np.array([cfg.vel_sd_mps]) if cfg.vel_sd_mps is not None else VEL_SD_GRID_MPS
    pp, vv = np.meshgrid(pos, vel, indexing="ij")
    best = int(np.argmin(innovation_nll(decodes, pp.ravel(), vv.ravel(), cfg.use_sd)))
    return float(pp.ravel()[best]), float(vv.ravel()[best])


def _kalman_filter(z: np.ndarray, u: np.ndarray, r: np.ndarray, q: np.ndarray, cfg: KalmanConfig, max_skip: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """One gated filter pass over z (N, 2) with controls u (N, 2), measurement variances r (N, 2) and process
    variances q (N,): the filtered means (N, 2), their variances and the predicted ones (N, 2), the skipped count."""
    n = len(z)
    filtered = np.empty((n, 2))
    p_filt = np.empty((n, 2))  # per axis: the two differ where the decodes' s.d. do
    p_pred = np.empty((n, 2))
    filtered[0], p_filt[0], p_pred[0] = z[0], r[0], r[0]
    rejected = run = 0
    for i in range(1, n):
        x = filtered[i - 1] + u[i]
        p = p_filt[i - 1] + q[i]
        p_pred[i] = p
        e = z[i] - x
        if cfg.gate_m > 0 and float(e @ e) > cfg.gate_m**2 and run < max_skip:
            filtered[i], p_filt[i] = x, p
            rejected += 1
            run += 1
            continue
        run = 0
        k = p / (p + r[i])
        filtered[i], p_filt[i] = x + k * e, (1.0 - k) * p
    return filtered, p_filt, p_pred, rejected


def kalman_tracks(decodes: Decodes, cfg: KalmanConfig = KalmanConfig()) -> KalmanTracks:
    """The causal filter and its RTS smoother over the whole stream (see the module doc). With s.d., the filter
    weighs the decodes by their s.d. over its median so far (`Decodes.relative_sd(causal=True)`, a pass of its
    own) and the smoother over the whole stream's median."""
    if len(decodes) < 2:
        raise ValueError("the Kalman baselines need at least two decodes")
    pos_sd, vel_sd = fit_noise(decodes, cfg)
    z, u, dt = _inputs(decodes)
    r, q = pos_sd**2 * variance_weights(decodes, cfg.use_sd), vel_sd**2 * dt**2  # (N, 2) and (N,)
    max_skip = max(int(round(cfg.gate_window_s / (2.0 * float(np.median(dt[1:]))))), 1)
    forward, p_filt, p_pred, rejected = _kalman_filter(z, u, r, q, cfg, max_skip)
    weighted = cfg.use_sd and decodes.has_sd
    filtered = forward
    if weighted:
        r_causal = pos_sd**2 * variance_weights(decodes, cfg.use_sd, causal=True)
        filtered, _, _, rejected = _kalman_filter(z, u, r_causal, q, cfg, max_skip)
    smoothed = forward.copy()
    for i in range(len(z) - 2, -1, -1):
        c = p_filt[i] / p_pred[i + 1]
        smoothed[i] = forward[i] + c * (smoothed[i + 1] - forward[i] - u[i + 1])
    return KalmanTracks(filtered, smoothed, pos_sd, vel_sd, rejected, weighted)


#: The baselines that also use the maze skeleton: compared only with an estimator that uses it too.
SKELETON_BASELINES = ("skeleton_hmm_filter", "skeleton_hmm")


def baseline_trajectories(decodes: Decodes, front_xy: np.ndarray, cfg: KalmanConfig = KalmanConfig(), maze: Maze | None = None,
                          grid_cfg: HmmConfig = HmmConfig(), skeleton_cfg: HmmConfig = HmmConfig.skeleton()
                          ) -> tuple[dict[str, np.ndarray], KalmanTracks]:
    """The baseline trajectories (N, 2) m of a decode stream, by name: 'decoded' (the raw decodes),
    'kalman_filter' (causal), 'front_end' (front_xy, the SLAM's own causal front end, as given), 'rts_smoother'
    (offline), the grid HMM's forward filter 'grid_hmm_filter' (causal) and smoother 'grid_hmm' (offline) and,
    with a maze, the skeleton HMM's 'skeleton_hmm_filter' and 'skeleton_hmm' (SKELETON_BASELINES; `hmm`);
    and the Kalman fit they came from."""
    tracks = kalman_tracks(decodes, cfg)
    out = {"decoded": np.column_stack([decodes.x, decodes.y]), "kalman_filter": tracks.filtered,
           "front_end": np.asarray(front_xy, dtype=np.float64), "rts_smoother": tracks.smoothed}
    grid = grid_hmm(decodes, grid_cfg)
    out.update(grid_hmm_filter=grid.causal_xy, grid_hmm=grid.offline_xy)
    if maze is not None:
        skeleton = skeleton_hmm(decodes, maze, skeleton_cfg)
        out.update(skeleton_hmm_filter=skeleton.causal_xy, skeleton_hmm=skeleton.offline_xy)
    return out, tracks


def track_filter(decodes: Decodes, track_xy: np.ndarray, cfg: HmmConfig = HmmConfig.skeleton(),
                 fit_cfg: MazeFitConfig = MazeFitConfig(), max_median_m: float = 0.05) -> tuple[np.ndarray, Maze]:
    """The decodes' causal track filter: the skeleton HMM's forward filter (`hmm.skeleton_hmm`, causal_xy: every
    estimate uses decodes 0..i only, their s.d. included) on a maze fitted (`maze_fit.fit_maze`) to track_xy (M, 2)
    m, places the rat is known to have run (the decoder's training labels while moving: information the decoder
    was trained on, not the maze file). Returns the filtered positions (N, 2) m and the fitted maze. MazeFitError
    when no maze fits track_xy, or when the positions lie a median of more than max_median_m (m) off the fitted
    skeleton (an open field is no track)."""
    fit = fit_maze(track_xy, fit_cfg, name="training track")
    off = float(np.median(fit.distance_m))
    if off > max_median_m:
        raise MazeFitError(f"the training positions lie a median of {100 * off:.1f} cm off the skeleton fitted to them "
                           f"(more than {100 * max_median_m:.0f} cm): they do not follow a track")
    return skeleton_hmm(decodes, fit.maze, cfg, smooth=False).causal_xy, fit.maze
