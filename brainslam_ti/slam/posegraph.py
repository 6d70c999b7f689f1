"""Pose-graph back end on gtsam: keyframes of the decode stream, odometry and decode factors, view-cell loop
closures that a robust optimiser may reject, and the maze skeleton as a soft constraint.

Graph (positions only, gtsam Point2 nodes in the world frame; the decoded direction is a world-frame angle, so
a Pose2 chain would only add heading drift the decodes do not have):
  keyframes   one node per `keyframe_s` of travel; the steps of a pause are merged into one node (up to
              `rest_merge_s`). A keyframe's node is the position at its last step (its anchor).
  odometry    between consecutive nodes: the decoded displacement (speed * dt along the decoded direction,
              0 below `rest_speed_mps`) summed over the steps between their anchors and scaled by the
              odometry gain; isotropic noise with variance odometry_var_m2ps * (time between the anchors).
  decodes     a prior on each node: the mean of its steps' decoded positions, each moved to the anchor by the
              odometry after it; s.d. decode_sd_m shrunk by the pause length over `decode_correlation_s`,
              under a Cauchy kernel so that a stretch of decodes on another arm does not pull.
  closures    view cells propose them: a keyframe whose view-cell position (the decodes, or independent
              templates such as LFP familiarity) lies within `closure_radius_m` of one at least
              `closure_min_gap_s` earlier, over `closure_sequence` consecutive keyframes; the offset
              measured between the two positions, s.d. `closure_sd_m`. A proposal is kept only if the
              current (online) estimate agrees with it (Mahalanobis gate `closure_gate_chi2`); the batch
              solution then weighs every kept one by graduated non-convexity (gtsam's GncLMOptimizer, Yang
              et al. 2020, IEEE RA-L 5:1127), so a wrong one ends with weight near 0 and cannot pull the map.
  skeleton    with a maze, a prior to the nearest skeleton point that constrains only the distance to it
              (s.d. track_half_width_m / sqrt(3), the s.d. of a position uniform across the track), re-linearised
              at the estimate `skeleton_relinearise` times in the batch solution.
Statistics (`estimate_statistics`, label-free): the odometry gain (decoded displacements are short: noisy
directions shorten the sum, and speed decoders under-read) by expectation-maximisation against a smoothing of
the stream, and both noise levels from how the mismatch between decoded and odometry displacement grows with
the window length (intercept: twice the decode variance; slope: the odometry's variance rate), by robust
(MAD) variances so the decoder's jumps do not count.
Online pose: iSAM2, one update per keyframe, so the estimate at step i uses steps <= i only (given the
statistics; pass `stats` estimated on other data for a strictly causal run). Final map: the batch solution.
Units: m, s, rad.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X
from scipy.spatial import cKDTree

from ..decoders.decodes import Decodes
from ..recording.maze import Maze
from .experience_map import wrap_angle
from .ratslam import SlamResult

#: chi-square quantiles (2 degrees of freedom) for the closure gate, by name of the default probability.
CHI2_2DOF_99 = 9.21
#: s.d. (m) along the track of the skeleton prior: large, so that it constrains only the distance to the track.
SKELETON_ALONG_SD_M = 10.0
#: GNC loss names -> gtsam loss types.
GNC_LOSSES = {"tls": gtsam.GncLossType.TLS, "gm": gtsam.GncLossType.GM}


@dataclass(frozen=True)
class PoseGraphConfig:
    """Every pose-graph parameter (m, s, rad). Defaults fixed on tuning seeds < 100.

    keyframe_s: time (s) a moving keyframe spans (0.25 s = 2 CNN steps).
    rest_speed_mps: a decoded speed below this (m/s) counts as rest: no odometry, and rest steps are merged.
    rest_merge_s: longest span (s) of a keyframe of rest steps.
    odometry_gain: factor on the decoded displacements; None: estimated (`estimate_statistics`).
    gain_iterations: expectation-maximisation rounds of the gain estimate.
    gain_window_s: window (s) over which smoothed and odometry displacements are compared for the gain.
    noise_windows_s: window lengths (s) of the noise fit (beyond the decode errors' correlation time).
    decode_correlation_s: decodes closer in time than this (s) are treated as one measurement.
    decode_kernel: 'cauchy' or 'huber', the robust kernel of the decode priors; decode_kernel_k its width in
        decode s.d.s.
    odometry_floor_m: s.d. (m) added in quadrature to every odometry factor.
    closures: propose loop closures at all.
    closure_radius_m: view-cell match distance (m; the paper's 20 px, 58 mm).
    closure_min_gap_s: a closure joins keyframes at least this far apart in time (s).
    closure_sequence: that many consecutive keyframes must match (each within closure_sequence_m of the
        matched keyframe's neighbours, either direction of travel) before a closure is proposed.
    closure_sequence_m: match distance (m) of the sequence check.
    closure_sd_m: s.d. (m, per axis) of a closure's offset.
    closure_gate_chi2: Mahalanobis gate (2 dof) of a proposal against the online estimate.
    closure_every: at most one closure per this many keyframes of one revisit.
    gnc_loss: 'tls' or 'gm', the loss of the GNC batch solution over the closures.
    inlier_weight: a closure whose final GNC weight exceeds this is kept in the map.
    track_half_width_m: half the track width (m); the skeleton prior's s.d. is this / sqrt(3).
    skeleton: use the maze skeleton when one is given.
    skeleton_relinearise: batch solutions, each with the skeleton priors re-linearised at the last one.
    isam_relinearize_m: iSAM2's relinearisation threshold (m).
    """

    keyframe_s: float = 0.25
    rest_speed_mps: float = 0.04
    rest_merge_s: float = 2.0
    odometry_gain: float | None = None
    gain_iterations: int = 4
    gain_window_s: float = 4.0
    noise_windows_s: tuple = (2.0, 3.0, 4.0, 6.0, 8.0)
    decode_correlation_s: float = 1.0
    decode_kernel: str = "cauchy"
    decode_kernel_k: float = 1.0
    odometry_floor_m: float = 0.005
    closures: bool = True
    closure_radius_m: float = 0.058
    closure_min_gap_s: float = 10.0
    closure_sequence: int = 3
    closure_sequence_m: float = 0.10
    closure_sd_m: float = 0.05
    closure_gate_chi2: float = CHI2_2DOF_99
    closure_every: int = 2
    gnc_loss: str = "tls"
    inlier_weight: float = 0.5
    track_half_width_m: float = 0.05
    skeleton: bool = True
    skeleton_relinearise: int = 2
    isam_relinearize_m: float = 0.01

    def __post_init__(self) -> None:
        positive = ("keyframe_s", "rest_merge_s", "gain_window_s", "decode_correlation_s", "decode_kernel_k",
                    "closure_radius_m", "closure_sequence_m", "closure_sd_m", "closure_gate_chi2",
                    "track_half_width_m", "isam_relinearize_m")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"PoseGraphConfig.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("rest_speed_mps", "odometry_floor_m", "closure_min_gap_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"PoseGraphConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("gain_iterations", "closure_sequence", "closure_every", "skeleton_relinearise"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < (0 if name == "gain_iterations" else 1):
                raise ValueError(f"PoseGraphConfig.{name} must be an int >= {0 if name == 'gain_iterations' else 1}, "
                                 f"got {value!r}")
        if self.odometry_gain is not None and not self.odometry_gain > 0:
            raise ValueError(f"PoseGraphConfig.odometry_gain must be > 0 or None, got {self.odometry_gain!r}")
        if not self.noise_windows_s or min(self.noise_windows_s) <= 0:
            raise ValueError(f"PoseGraphConfig.noise_windows_s must be positive lengths, got {self.noise_windows_s!r}")
        if self.decode_kernel not in ("cauchy", "huber"):
            raise ValueError(f"PoseGraphConfig.decode_kernel must be 'cauchy' or 'huber', got {self.decode_kernel!r}")
        if self.gnc_loss not in GNC_LOSSES:
            raise ValueError(f"PoseGraphConfig.gnc_loss must be one of {', '.join(GNC_LOSSES)}, got {self.gnc_loss!r}")
        if not 0 < self.inlier_weight < 1:
            raise ValueError(f"PoseGraphConfig.inlier_weight must be in (0, 1), got {self.inlier_weight!r}")


@dataclass(frozen=True)
class DecodeStatistics:
    """The stream's error statistics the factors use: odometry_gain (factor on the decoded displacement),
    odometry_var_m2ps (variance per axis of the odometry error per second of integration, m^2/s),
    decode_sd_m (s.d. per axis of one decoded position, m)."""

    odometry_gain: float
    odometry_var_m2ps: float
    decode_sd_m: float


@dataclass(frozen=True)
class Keyframes:
    """K keyframes of an N-step stream: first (K,) and anchor (K,) steps (inclusive), the step -> keyframe
    index (N,), and whether each keyframe is a pause (K,) bool."""

    first: np.ndarray
    anchor: np.ndarray
    of_step: np.ndarray
    rest: np.ndarray

    def __len__(self) -> int:
        return len(self.anchor)


@dataclass
class Closures:
    """C loop closures kept by the online gate: keyframes a (later) and b (earlier), their anchor steps, the
    measured offset (C, 2) m (position at a minus position at b) and the final GNC weight (C,) in [0, 1]."""

    a: np.ndarray
    b: np.ndarray
    step_a: np.ndarray
    step_b: np.ndarray
    offset: np.ndarray
    weight: np.ndarray
    proposed: int = 0

    @property
    def kept(self) -> np.ndarray:
        """(C,) bool placeholder filled by `PoseGraph.run` (weight above the config's inlier_weight)."""
        return self._kept

    @kept.setter
    def kept(self, value: np.ndarray) -> None:
        self._kept = value


@dataclass
class PoseGraphResult:
    """A pose-graph run: slam, the run as a `SlamResult` (keyframes as experiences, odometry and kept
    closures as links) so it is scored and exported like RatSLAM's; keyframes; closures; decode_weight (K,):
    the robust kernel's final weight of each keyframe's decode prior (near 0: a decode the graph rejected);
    stats: the statistics used."""

    slam: SlamResult
    keyframes: Keyframes
    closures: Closures
    decode_weight: np.ndarray
    stats: DecodeStatistics
    timings: dict = field(default_factory=dict)


def odometry_steps(decodes: Decodes, rest_speed_mps: float) -> np.ndarray:
    """(N, 2) decoded displacement into each step (m): speed * dt along the direction, 0 below rest_speed_mps
    and at step 0."""
    dt = np.diff(decodes.t, prepend=decodes.t[0])
    speed = np.where(decodes.speed >= rest_speed_mps, decodes.speed, 0.0)
    return (speed * dt)[:, None] * np.column_stack([np.cos(decodes.direction), np.sin(decodes.direction)])


def make_keyframes(t: np.ndarray, moving: np.ndarray, cfg: PoseGraphConfig) -> Keyframes:
    """Causal keyframes: a keyframe closes at step i once it spans at least cfg.keyframe_s and step i is
    moving, or once it spans cfg.rest_merge_s (a pause), or at the last step."""
    n = len(t)
    first, anchor, rest = [], [], []
    start = 0
    any_moving = False
    for i in range(n):
        any_moving |= bool(moving[i])
        span = t[i] - t[start] + (t[1] - t[0] if n > 1 else 0.0)
        if (span >= cfg.keyframe_s - 1e-9 and moving[i]) or span >= cfg.rest_merge_s - 1e-9 or i == n - 1:
            first.append(start)
            anchor.append(i)
            rest.append(not any_moving)
            start, any_moving = i + 1, False
    first, anchor = np.array(first, dtype=np.int64), np.array(anchor, dtype=np.int64)
    of_step = np.repeat(np.arange(len(anchor)), anchor - first + 1)
    return Keyframes(first, anchor, of_step, np.array(rest, dtype=bool))


def keyframe_means(xy: np.ndarray, travelled: np.ndarray, kf: Keyframes) -> np.ndarray:
    """(K, 2): per keyframe the mean of xy (N, 2) over its steps, each moved to the anchor by the odometry
    travelled (N, 2) (cumulative, m) after it."""
    moved = xy + travelled[kf.anchor][kf.of_step] - travelled
    sums = np.zeros((len(kf), 2))
    np.add.at(sums, kf.of_step, moved)
    return sums / (kf.anchor - kf.first + 1)[:, None]


def robust_var(r: np.ndarray) -> float:
    """Mean over the columns of r (M, 2) of (1.4826 MAD)^2: a variance that outliers do not inflate."""
    med = np.median(r, axis=0)
    return float(np.mean((1.4826 * np.median(np.abs(r - med), axis=0)) ** 2))


def window_noise(t: np.ndarray, xy: np.ndarray, travelled: np.ndarray, gain: float, windows_s) -> tuple[float, float]:
    """(decode_sd_m, odometry_var_m2ps) from the robust variance of (xy[i + w] - xy[i]) - gain * odometry over
    windows w of windows_s (s): a line in the window length whose intercept is twice the decode variance and
    whose slope is the odometry's variance rate."""
    step = float(np.median(np.diff(t)))
    lengths, variances = [], []
    for w_s in windows_s:
        w = max(int(round(w_s / step)), 1)
        if w >= len(t):
            continue
        r = (xy[w:] - xy[:-w]) - gain * (travelled[w:] - travelled[:-w])
        lengths.append(w * step)
        variances.append(robust_var(r))
    if len(lengths) < 2:
        raise ValueError(f"the stream ({len(t)} steps) is too short for the noise windows {windows_s} s")
    slope, intercept = np.polyfit(lengths, variances, 1)
    floor = 1e-6
    return float(np.sqrt(max(intercept, floor) / 2.0)), float(max(slope, floor))


def estimate_statistics(decodes: Decodes, cfg: PoseGraphConfig = PoseGraphConfig()) -> DecodeStatistics:
    """The stream's label-free error statistics (see the module doc). Gain: starting from 1, each round
    smooths the stream (decode priors and odometry at the current statistics, no closures, no skeleton) and
    sets the gain to the least-squares factor between the smoothed displacement over cfg.gain_window_s and
    the odometry's over the same windows."""
    steps = odometry_steps(decodes, cfg.rest_speed_mps)
    travelled = np.cumsum(steps, axis=0)
    xy = np.column_stack([decodes.x, decodes.y])
    gain = 1.0 if cfg.odometry_gain is None else cfg.odometry_gain
    sd, var = window_noise(decodes.t, xy, travelled, gain, cfg.noise_windows_s)
    if cfg.odometry_gain is not None:
        return DecodeStatistics(gain, var, sd)
    kf = make_keyframes(decodes.t, decodes.speed >= cfg.rest_speed_mps, cfg)
    step = float(np.median(np.diff(decodes.t)))
    w = max(int(round(cfg.gain_window_s / step)), 1)
    for _ in range(cfg.gain_iterations):
        stats = DecodeStatistics(gain, var, sd)
        graph, values = _base_graph(decodes, kf, travelled, stats, cfg)
        est = _solve_lm(graph, values, len(kf))
        smooth = _per_step(est, kf, travelled * gain)
        dx = smooth[w:] - smooth[:-w]
        du = travelled[w:] - travelled[:-w]
        gain = float(np.sum(dx * du) / max(np.sum(du * du), 1e-12))
        sd, var = window_noise(decodes.t, xy, travelled, gain, cfg.noise_windows_s)
    return DecodeStatistics(gain, var, sd)


def _kernel(cfg: PoseGraphConfig):
    k = cfg.decode_kernel_k
    return gtsam.noiseModel.mEstimator.Cauchy.Create(k) if cfg.decode_kernel == "cauchy" else gtsam.noiseModel.mEstimator.Huber.Create(k)


def _decode_noise(kf: Keyframes, t: np.ndarray, stats: DecodeStatistics, cfg: PoseGraphConfig) -> np.ndarray:
    """(K,) s.d. (m) of each keyframe's decode prior: decode_sd_m over sqrt(span / decode_correlation_s), at
    least one measurement."""
    step = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    span = t[kf.anchor] - t[kf.first] + step
    return stats.decode_sd_m / np.sqrt(np.maximum(span / cfg.decode_correlation_s, 1.0))


def _odometry_noise(kf: Keyframes, t: np.ndarray, stats: DecodeStatistics, cfg: PoseGraphConfig) -> np.ndarray:
    """(K,) s.d. (m) of the odometry factor into each keyframe (entry 0 unused)."""
    gap = np.diff(t[kf.anchor], prepend=t[kf.anchor[0]])
    return np.sqrt(stats.odometry_var_m2ps * gap + cfg.odometry_floor_m**2)


def _decode_factor(k: int, z: np.ndarray, sd: float, kernel) -> gtsam.PriorFactorPoint2:
    return gtsam.PriorFactorPoint2(X(k), z, gtsam.noiseModel.Robust.Create(kernel, gtsam.noiseModel.Isotropic.Sigma(2, sd)))


def _odometry_factor(k: int, delta: np.ndarray, sd: float) -> gtsam.BetweenFactorPoint2:
    return gtsam.BetweenFactorPoint2(X(k - 1), X(k), delta, gtsam.noiseModel.Isotropic.Sigma(2, sd))


def skeleton_prior(key: int, xy: np.ndarray, maze: Maze, sd_m: float) -> gtsam.PriorFactorPoint2:
    """A Point2 prior on node `key` at the skeleton point nearest to xy (2,) m, constraining only the
    direction from it to xy (s.d. sd_m; along it SKELETON_ALONG_SD_M): its error at xy is half the squared
    distance to the skeleton over sd_m^2, and near xy it is the linearisation of that distance."""
    proj = maze.project(np.asarray(xy, dtype=np.float64)[None])
    point = proj.xy[0]
    off = np.asarray(xy, dtype=np.float64) - point
    dist = float(np.hypot(*off))
    if dist > 1e-9:
        normal = off / dist
    else:
        a, b = maze.nodes[maze.edges[proj.edge[0]]]
        along = (b - a) / np.linalg.norm(b - a)
        normal = np.array([-along[1], along[0]])
    tangent = np.array([-normal[1], normal[0]])
    cov = sd_m**2 * np.outer(normal, normal) + SKELETON_ALONG_SD_M**2 * np.outer(tangent, tangent)
    return gtsam.PriorFactorPoint2(key, point, gtsam.noiseModel.Gaussian.Covariance(cov))


def _base_graph(decodes: Decodes, kf: Keyframes, travelled: np.ndarray, stats: DecodeStatistics,
                cfg: PoseGraphConfig) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """Decode priors and odometry factors of every keyframe, and the initial values (the decode means)."""
    xy = np.column_stack([decodes.x, decodes.y])
    odo = travelled * stats.odometry_gain
    z = keyframe_means(xy, odo, kf)
    dsd = _decode_noise(kf, decodes.t, stats, cfg)
    osd = _odometry_noise(kf, decodes.t, stats, cfg)
    delta = np.diff(odo[kf.anchor], axis=0, prepend=odo[kf.anchor[:1]])
    kernel = _kernel(cfg)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for k in range(len(kf)):
        graph.add(_decode_factor(k, z[k], dsd[k], kernel))
        if k:
            graph.add(_odometry_factor(k, delta[k], osd[k]))
        values.insert(X(k), z[k])
    return graph, values


def _solve_lm(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, n: int) -> np.ndarray:
    """(n, 2) Levenberg-Marquardt solution of nodes X(0..n-1), starting from `values` (robust kernels need
    a start near the answer: first a Huber-like convex pass is not done here; callers start from a smoothing)."""
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams()).optimize()
    return _points(result, n)


def _points(values: gtsam.Values, n: int) -> np.ndarray:
    return np.array([values.atPoint2(X(k)) for k in range(n)])


def _per_step(node_xy: np.ndarray, kf: Keyframes, odo: np.ndarray) -> np.ndarray:
    """(N, 2) per-step positions: each step's keyframe node moved back by the odometry odo (N, 2) cumulative
    (m, gain applied) between the step and the anchor."""
    return node_xy[kf.of_step] - (odo[kf.anchor][kf.of_step] - odo)
