"""Pose-graph back end on gtsam: keyframes of the decode stream, odometry and decode factors, view-cell loop
closures that a robust optimiser may reject, and the maze skeleton as a soft constraint.

Graph (positions only, gtsam Point2 nodes in the world frame; the decoded direction is a world-frame angle, so
a Pose2 chain would only add heading drift the decodes do not have):
  keyframes   one node per `keyframe_s` of travel; the steps of a pause are merged into one node (up to
              `rest_merge_s`). A keyframe's node is the position at its last step (its anchor).
  odometry    between consecutive nodes: the decoded displacement (speed * dt along the decoded direction,
              0 below `rest_speed_mps`) summed over the steps between their anchors, times `odometry_gain`;
              isotropic noise with variance odometry_var_m2ps * (time between the anchors).
  decodes     a prior on each node: the mean of its steps' decoded positions, each moved to the anchor by the
              odometry after it. The decode errors are correlated over `decode_correlation_s`, so a keyframe
              spanning less counts as that fraction of an independent measurement: s.d. decode_sd_m (or, with
              `use_decode_sd`, the decoder's own s.d. of its steps) * sqrt(decode_correlation_s / span) (no less
              than that s.d.). Whether a decode is an outlier (a stretch on another arm) is judged on that s.d.
              itself: online (iSAM2) by a Cauchy kernel, in
              the batch solution by graduated non-convexity (`gnc`), whose final weight is `decode_weight`.
  closures    view cells propose them: a keyframe whose template (a position, e.g. an independent estimate
              or, with `closures_from_decodes`, the decodes; or a vector such as LFP familiarity, matched by
              cosine similarity) matches one at least `closure_min_gap_s` earlier, over `closure_sequence` consecutive keyframes. The
              offset is the difference of the two template positions (0 for vector templates), s.d.
              `closure_sd_m`. A proposal is kept only if the current iSAM2 estimate agrees with it
              (Mahalanobis distance under the joint marginal covariance of the two nodes plus the closure's,
              gate `closure_gate_chi2`); online it enters under a Cauchy kernel, in the batch solution GNC
              weighs it, and only closures with weight > `inlier_weight` count as kept.
  skeleton    with a maze, a factor on each node whose residual is the distance (m) to the nearest skeleton
              edge, s.d. track_half_width_m / sqrt(3) (the s.d. of a position uniform across the track),
              point-to-line: linearised at the nearest skeleton point of the current estimate. Only in the
              batch solution, after GNC has weighed the decodes and closures without it: a node that stands on
              the wrong arm is held there by it: on tuning seed 1 (test 20 %), with it in the online graph and
              in the GNC rounds, the online pose was 43.7 cm off instead of 29.4, the map 37.7 instead of 20.1.
GNC (`gnc`): graduated non-convexity with the truncated-least-squares or Geman-McClure loss (Yang, Antonante,
Tzoumas & Carlone 2020, IEEE RA-L 5:1127): the decode priors and closures are reweighted between
Levenberg-Marquardt solutions while the loss is made gradually less convex; odometry and skeleton factors are
known inliers. It runs here rather than in gtsam's GncOptimizer so that the decodes' weights are judged on
decode_sd_m while their information uses the correlation-inflated s.d.
Online pose (`PoseGraphOnline`, stepped one decode at a time by `PoseGraph.run` and by `stream`): iSAM2, one
update per keyframe, so the estimate at step i uses steps <= i only; with a skeleton, moved to its nearest
skeleton point (causal too); its s.d. from the newest node's marginal covariance. Final map: the batch
solution started from the last iSAM2 estimate. Units: m, s, rad.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np


class PoseGraphUnavailable(ValueError):
    """gtsam (the `posegraph` extra) is not installed (a usage error: exit 2)."""


try:
    import gtsam
    from gtsam.symbol_shorthand import X
except ImportError as exc:
    raise PoseGraphUnavailable(f"the pose-graph back end needs gtsam: pip install 'brainslam-ti[posegraph]' ({exc})") from None

from ..decoders.decodes import Decodes
from ..decoders.error_fit import correlation_time
from ..recording.maze import Maze
from .experience_map import wrap_angle
from .ratslam import SlamResult

#: chi-square 0.99 quantile with 2 degrees of freedom: the default closure gate.
CHI2_2DOF_99 = 9.21
#: GNC losses.
GNC_LOSSES = ("tls", "gm")
#: GNC's factor on its control parameter per round (Yang et al. 2020).
GNC_MU_STEP = 1.4


@dataclass(frozen=True)
class PoseGraphConfig:
    """Every pose-graph parameter (m, s, rad). Defaults fixed on tuning seed 1 (cnn-like oracle stream at the
    CNN's 0.125 s step, 25-min realistic session).

    keyframe_s: time (s) a moving keyframe spans (0.25 s = 2 CNN steps).
    rest_speed_mps: a decoded speed below this (m/s) counts as rest: no odometry, and rest steps are merged.
    rest_merge_s: longest span (s) of a keyframe of rest steps.
    odometry_gain: factor on the decoded displacements.
    odometry_var_m2ps: variance per axis of the odometry error per second of integration (m^2/s).
    odometry_floor_m: s.d. (m) added in quadrature to every odometry factor.
    decode_sd_m: s.d. per axis of one decoded position (m), outliers aside.
    use_decode_sd: where the stream carries the decoder's own s.d. (Decodes.x_sd, y_sd: a calibrated CNN), a
        keyframe's decode is judged on the root mean square of its steps' s.d. per axis instead of decode_sd_m
        (its information, its online Cauchy kernel and GNC's residuals): an uncertain decode counts less.
    decode_correlation_s: correlation time (s) of the decode errors (see the module doc).
    decode_cauchy_k: width of the online decode priors' Cauchy kernel, in decode_sd_m.
    decode_priors: the decoded positions are measurements. False where they are not (the novel-maze path, whose
        x, y are dead reckoning): the graph is odometry and closures, its frame fixed by a prior on node 0 at
        its first position (s.d. decode_sd_m), and every decode weight is nan.
    closures: propose loop closures at all.
    closures_from_decodes: without templates, let the decoded positions be the templates. Off by default:
        such closures add nothing the decodes lack, and a jumped stretch of decodes that lands on a known place
        makes closures that agree with it and hold the map there (tuning seeds 1, 3 and 7: -0.7, +0.6 and
        -4.4 cm of final-map error with them on).
    closure_radius_m: position-template match distance (m; the paper's 20 px, 58 mm).
    vector_match_cos: vector templates match at cosine similarity >= this.
    closure_min_gap_s: a closure joins keyframes at least this far apart in time (s).
    closure_sequence: that many consecutive keyframes must match, each match within closure_sequence
        keyframes of the previous one (either direction of travel), before a closure is proposed.
    closure_every: at most one proposal per this many keyframes.
    closure_sd_m: s.d. (m, per axis) of a closure's offset.
    closure_gate_chi2: Mahalanobis gate (2 dof) of a proposal against the online estimate.
    closure_cauchy_k: width (in closure_sd_m) of the online closures' Cauchy kernel.
    gnc: weigh decodes and closures by GNC in the batch solution (else plain LM with the Cauchy kernels).
    gnc_loss: 'tls' or 'gm'; gnc_chi2: the inlier threshold (2 dof) on the squared residual in s.d.s
        (decode_sd_m for decodes, closure_sd_m for closures); gnc_rounds: at most that many reweightings.
    inlier_weight: a closure whose final weight exceeds this is kept in the map.
    track_half_width_m: half the track width (m); the skeleton factor's s.d. is this / sqrt(3).
    skeleton: use the maze skeleton when one is given; skeleton_rounds: LM solutions with the skeleton
        factors, each re-linearised at the last, after the weights are fixed.
    isam_relinearize_m: iSAM2's relinearisation threshold (m).
    """

    keyframe_s: float = 0.25
    rest_speed_mps: float = 0.04
    rest_merge_s: float = 2.0
    odometry_gain: float = 1.0
    odometry_var_m2ps: float = 0.01
    odometry_floor_m: float = 0.005
    decode_sd_m: float = 0.11
    use_decode_sd: bool = True
    decode_correlation_s: float = 1.0
    decode_cauchy_k: float = 3.0
    decode_priors: bool = True
    closures: bool = True
    closures_from_decodes: bool = False
    closure_radius_m: float = 0.058
    vector_match_cos: float = 0.9
    closure_min_gap_s: float = 10.0
    closure_sequence: int = 3
    closure_every: int = 2
    closure_sd_m: float = 0.05
    closure_gate_chi2: float = CHI2_2DOF_99
    closure_cauchy_k: float = 1.0
    gnc: bool = True
    gnc_loss: str = "tls"
    gnc_chi2: float = CHI2_2DOF_99
    gnc_rounds: int = 40
    inlier_weight: float = 0.5
    track_half_width_m: float = 0.05
    skeleton: bool = True
    skeleton_rounds: int = 3
    isam_relinearize_m: float = 0.01

    def __post_init__(self) -> None:
        positive = ("keyframe_s", "rest_merge_s", "odometry_gain", "odometry_var_m2ps", "decode_sd_m",
                    "decode_correlation_s", "decode_cauchy_k", "closure_radius_m", "closure_sd_m", "closure_gate_chi2",
                    "closure_cauchy_k", "gnc_chi2", "track_half_width_m", "isam_relinearize_m")
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise ValueError(f"PoseGraphConfig.{name} must be a finite number > 0, got {value!r}")
        for name in ("rest_speed_mps", "odometry_floor_m", "closure_min_gap_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"PoseGraphConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("closure_sequence", "closure_every", "gnc_rounds", "skeleton_rounds"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"PoseGraphConfig.{name} must be an int >= 1, got {value!r}")
        if self.gnc_loss not in GNC_LOSSES:
            raise ValueError(f"PoseGraphConfig.gnc_loss must be one of {', '.join(GNC_LOSSES)}, got {self.gnc_loss!r}")
        for name in ("inlier_weight", "vector_match_cos"):
            if not 0 < getattr(self, name) < 1:
                raise ValueError(f"PoseGraphConfig.{name} must be in (0, 1), got {getattr(self, name)!r}")

    def to_dict(self) -> dict:
        """The config as plain JSON-able values."""
        return asdict(self)


@dataclass(frozen=True)
class Keyframes:
    """K keyframes of an N-step stream: first (K,) and anchor (K,) steps (inclusive), the step -> keyframe
    index (N,), and whether the last one was closed only because the stream ended (open_last; a longer
    stream would have gone on filling it)."""

    first: np.ndarray
    anchor: np.ndarray
    of_step: np.ndarray
    open_last: bool = False

    def __len__(self) -> int:
        return len(self.anchor)


@dataclass(frozen=True)
class Closures:
    """C loop closures the online gate let through: keyframes a (later) and b (earlier), the measured offset
    (C, 2) m (position at a minus position at b), the batch weight (C,) in [0, 1] and kept (C,) bool (weight >
    inlier_weight); proposed: proposals before the gate."""

    a: np.ndarray
    b: np.ndarray
    offset: np.ndarray
    weight: np.ndarray
    kept: np.ndarray
    proposed: int


@dataclass
class PoseGraphResult:
    """A pose-graph run: slam, the run as a `SlamResult` (keyframes as experiences, odometry and kept
    closures as links) so it is scored and exported like RatSLAM's; keyframes; closures; node_xy (K, 2) m the
    batch solution and node_online (K, 2) m each node's iSAM2 estimate right after it was added;
    decode_weight (K,): the batch weight of each keyframe's decode prior (near 0: a decode the graph rejected; nan:
    no decode prior, `decode_priors` off)."""

    slam: SlamResult
    keyframes: Keyframes
    closures: Closures
    node_xy: np.ndarray
    node_online: np.ndarray
    decode_weight: np.ndarray
    timings: dict = field(default_factory=dict)

    def inlier_steps(self, threshold: float = 0.5) -> np.ndarray:
        """(N,) bool: the steps whose keyframe's decode prior kept a batch weight above threshold (GNC did not
        reject it), and every step of a graph without decode priors."""
        w = self.decode_weight[self.keyframes.of_step]
        return np.isnan(w) | (w > threshold)


def displacement(dt, speed, direction, rest_speed_mps: float) -> np.ndarray:
    """Decoded displacement (m) over dt (s) at speed (m/s) along direction (rad), 0 below rest_speed_mps:
    shape (2,) for scalars, (N, 2) for (N,) arrays."""
    speed = np.where(np.asarray(speed) >= rest_speed_mps, speed, 0.0)
    return (speed * dt)[..., None] * np.stack([np.cos(direction), np.sin(direction)], axis=-1)


def odometry_steps(decodes: Decodes, rest_speed_mps: float) -> np.ndarray:
    """(N, 2) decoded displacement into each step (m): speed * dt along the direction, 0 below rest_speed_mps
    and at step 0."""
    return displacement(np.diff(decodes.t, prepend=decodes.t[0]), decodes.speed, decodes.direction, rest_speed_mps)


class _KeyframeCutter:
    """Where causal keyframes close, step by step (steps step_s apart, s): `step(t, moving)` says whether the
    keyframe open at time t (s) closes there: once it spans at least cfg.keyframe_s and the step is moving, or
    once it spans cfg.rest_merge_s (a pause)."""

    def __init__(self, cfg: PoseGraphConfig, step_s: float) -> None:
        self.cfg, self.step_s = cfg, step_s
        self.start_t: float | None = None

    def step(self, t: float, moving: bool) -> bool:
        if self.start_t is None:
            self.start_t = t
        span = t - self.start_t + self.step_s
        closes = bool((span >= self.cfg.keyframe_s - 1e-9 and moving) or span >= self.cfg.rest_merge_s - 1e-9)
        if closes:
            self.start_t = None
        return closes


def make_keyframes(t: np.ndarray, moving: np.ndarray, cfg: PoseGraphConfig) -> Keyframes:
    """Causal keyframes (`_KeyframeCutter`); the steps after the last one form a last, open one."""
    n = len(t)
    first, anchor = [], []
    start = 0
    cutter = _KeyframeCutter(cfg, t[1] - t[0] if n > 1 else 0.0)
    open_last = False
    for i in range(n):
        closes = cutter.step(t[i], moving[i])
        if closes or i == n - 1:
            first.append(start)
            anchor.append(i)
            start, open_last = i + 1, not closes
    first, anchor = np.array(first, dtype=np.int64), np.array(anchor, dtype=np.int64)
    of_step = np.repeat(np.arange(len(anchor)), anchor - first + 1)
    return Keyframes(first, anchor, of_step, open_last)


def keyframe_means(xy: np.ndarray, travelled: np.ndarray, kf: Keyframes) -> np.ndarray:
    """(K, 2): per keyframe the mean of xy (N, 2) over its steps, each moved to the anchor by the odometry
    travelled (N, 2) (cumulative, m) after it."""
    moved = xy + travelled[kf.anchor][kf.of_step] - travelled
    sums = np.zeros((len(kf), 2))
    np.add.at(sums, kf.of_step, moved)
    return sums / (kf.anchor - kf.first + 1)[:, None]


#: s.d. (m) of the skeleton factor along the edge: large, so that it constrains only the distance to the edge.
SKELETON_ALONG_SD_M = 10.0


class SkeletonDistance:
    """The maze's edges as segments, for the skeleton factor."""

    def __init__(self, maze: Maze) -> None:
        self.maze = maze

    def nearest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For (M, 2) points (m): the nearest skeleton points (M, 2) m, distances (M,) m and unit normals
        (M, 2) from the edge towards the point (on an edge, that edge's left normal)."""
        proj = self.maze.project(np.asarray(points, dtype=np.float64).reshape(-1, 2))
        off = points - proj.xy
        units = self.maze.edge_units[proj.edge]
        left = np.column_stack([-units[:, 1], units[:, 0]])
        on = proj.distance <= 1e-12
        normal = np.where(on[:, None], left, off / np.where(on, 1.0, proj.distance)[:, None])
        return proj.xy, proj.distance, normal

    def factors(self, keys, points: np.ndarray, sd_m: float) -> list:
        """One skeleton factor per key, linearised at the matching row of points (M, 2) m (see `skeleton_factor`)."""
        near, _, normal = self.nearest(points)
        return [skeleton_factor(key, near[i], normal[i], sd_m) for i, key in enumerate(keys)]


def skeleton_factor(key: int, near: np.ndarray, normal: np.ndarray, sd_m: float) -> gtsam.PriorFactorPoint2:
    """The skeleton factor on the Point2 `key`, linearised where the nearest skeleton point is `near` (2,) m
    with unit normal `normal` (2,): a prior at `near` with s.d. sd_m along the normal and SKELETON_ALONG_SD_M
    along the edge (point-to-line, as in point-to-plane ICP). At a point whose nearest skeleton point is
    `near`, its whitened residual along the normal is the distance to the skeleton over sd_m; the batch
    solution re-linearises it (`skeleton_rounds`)."""
    tangent = np.array([-normal[1], normal[0]])
    cov = sd_m**2 * np.outer(normal, normal) + SKELETON_ALONG_SD_M**2 * np.outer(tangent, tangent)
    return gtsam.PriorFactorPoint2(key, np.asarray(near, dtype=np.float64), gtsam.noiseModel.Gaussian.Covariance(cov))


def skeleton_sd(cfg: PoseGraphConfig) -> float:
    """s.d. (m) of the skeleton factor: that of a position uniform across the track's full width."""
    return cfg.track_half_width_m / np.sqrt(3.0)


def _isotropic(sd: float):
    return gtsam.noiseModel.Isotropic.Sigma(2, float(sd))


def _cauchy(k: float, sd: float):
    """An isotropic 2-d noise model of s.d. sd (m) under a Cauchy kernel of width k (m)."""
    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(k / sd), _isotropic(sd))


def decode_scale(mean_var: np.ndarray | None, cfg: PoseGraphConfig, n: int | None = None) -> np.ndarray:
    """The s.d. per axis (m) a keyframe's decode is judged on, outliers aside: with cfg.use_decode_sd and the
    mean variance per axis mean_var ((2,) or (K, 2), m^2) of the decoder's s.d. over its steps, its root;
    without (mean_var None), decode_sd_m ((2,), or (n, 2) for n keyframes)."""
    if cfg.use_decode_sd and mean_var is not None:
        return np.sqrt(np.asarray(mean_var, dtype=np.float64))
    return np.full((2,) if n is None else (n, 2), cfg.decode_sd_m)


def decode_prior(key: int, z: np.ndarray, sd: np.ndarray, scale: np.ndarray, cfg: PoseGraphConfig,
                 weight: float | None = None) -> gtsam.PriorFactorPoint2:
    """A keyframe's decode prior on node `key` at z (2,) m: s.d. sd (2,) m per axis, under a Cauchy kernel of
    width decode_cauchy_k times the s.d. it is judged on (scale (2,) m) when weight is None (online), else
    Gaussian with its s.d. divided by sqrt(weight) (a GNC round)."""
    sd = np.asarray(sd, dtype=np.float64)
    if weight is not None:
        return gtsam.PriorFactorPoint2(key, z, gtsam.noiseModel.Diagonal.Sigmas(sd / np.sqrt(weight)))
    kernel = gtsam.noiseModel.mEstimator.Cauchy.Create(cfg.decode_cauchy_k * float(scale[0] / sd[0]))
    return gtsam.PriorFactorPoint2(key, z, gtsam.noiseModel.Robust.Create(kernel, gtsam.noiseModel.Diagonal.Sigmas(sd)))


@dataclass(frozen=True)
class _Stream:
    """What the factors are built from (K keyframes): decode means z (K, 2) m, the s.d. per axis each is judged on
    (outliers aside) z_scale (K, 2) m and its information's s.d. z_sd (K, 2) m (z_scale inflated for the errors'
    correlation), odometry
    deltas into each keyframe (K, 2) m (row 0 zero) and their s.d. (K,) m, the gained cumulative odometry
    (N, 2) m, the decoded positions (N, 2) m and the keyframes (indices) that get a decode prior."""

    decodes: Decodes
    kf: Keyframes
    odo: np.ndarray
    xy: np.ndarray
    z: np.ndarray
    z_scale: np.ndarray
    z_sd: np.ndarray
    delta: np.ndarray
    delta_sd: np.ndarray
    prior_keys: np.ndarray


def decode_prior_sd(span_s, cfg: PoseGraphConfig, scale: np.ndarray) -> np.ndarray:
    """s.d. per axis (m) of the decode prior of a keyframe spanning span_s (s; scalar or (K,)) judged on scale
    ((2,) or (K, 2) m, `decode_scale`): scale inflated for the errors' correlation (see the module doc)."""
    return scale * np.sqrt(np.maximum(cfg.decode_correlation_s / np.asarray(span_s, dtype=np.float64), 1.0))[..., None]


def odometry_sd(gap_s, cfg: PoseGraphConfig):
    """s.d. (m, per axis) of the odometry integrated over gap_s (s; scalar or array)."""
    return np.sqrt(cfg.odometry_var_m2ps * gap_s + cfg.odometry_floor_m**2)


def _stream(decodes: Decodes, cfg: PoseGraphConfig) -> _Stream:
    if len(decodes) < 2:
        raise ValueError(f"the pose graph needs at least two decodes, got {len(decodes)}")
    kf = make_keyframes(decodes.t, decodes.speed >= cfg.rest_speed_mps, cfg)
    odo = np.cumsum(odometry_steps(decodes, cfg.rest_speed_mps), axis=0) * cfg.odometry_gain
    xy = np.column_stack([decodes.x, decodes.y])
    t = decodes.t
    span = t[kf.anchor] - t[kf.first] + float(np.median(np.diff(t)))
    if cfg.use_decode_sd and decodes.has_sd:
        var = np.zeros((len(kf), 2))
        np.add.at(var, kf.of_step, np.column_stack([decodes.x_sd, decodes.y_sd]) ** 2)
        z_scale = decode_scale(var / (kf.anchor - kf.first + 1)[:, None], cfg)
    else:
        z_scale = decode_scale(None, cfg, len(kf))
    z_sd = decode_prior_sd(span, cfg, z_scale)
    delta_sd = odometry_sd(np.diff(t[kf.anchor], prepend=t[kf.anchor[0]]), cfg)
    delta = np.diff(odo[kf.anchor], axis=0, prepend=odo[kf.anchor[:1]])
    priors = np.arange(len(kf)) if cfg.decode_priors else np.empty(0, dtype=np.int64)
    return _Stream(decodes, kf, odo, xy, keyframe_means(xy, odo, kf), z_scale, z_sd, delta, delta_sd, priors)


def _odometry_graph(s: _Stream, cfg: PoseGraphConfig) -> gtsam.NonlinearFactorGraph:
    """The odometry factors between consecutive keyframes, and without decode priors the anchor of node 0."""
    graph = gtsam.NonlinearFactorGraph()
    if not cfg.decode_priors:
        graph.add(_anchor(s.z[0], cfg))
    for k in range(1, len(s.kf)):
        graph.add(gtsam.BetweenFactorPoint2(X(k - 1), X(k), s.delta[k], _isotropic(s.delta_sd[k])))
    return graph


def _anchor(z0: np.ndarray, cfg: PoseGraphConfig) -> gtsam.PriorFactorPoint2:
    """Without decode priors, the one prior that fixes the map's frame: node 0 at its first position z0 (2,) m,
    s.d. decode_sd_m."""
    return gtsam.PriorFactorPoint2(X(0), z0, _isotropic(cfg.decode_sd_m))


def _points(values: gtsam.Values, n: int) -> np.ndarray:
    return np.array([values.atPoint2(X(k)) for k in range(n)])


def _per_step(node_xy: np.ndarray, kf: Keyframes, odo: np.ndarray) -> np.ndarray:
    """(N, 2) per-step positions: each step's keyframe node moved back by the odometry odo (N, 2) cumulative
    (m, gain applied) between the step and the anchor."""
    return node_xy[kf.of_step] - (odo[kf.anchor][kf.of_step] - odo)


class _TemplateMatcher:
    """Causal view cells over keyframes: each keyframe's template is matched against those of keyframes at
    least cfg.closure_min_gap_s older; `propose` returns (b, offset) after a matching sequence, else None.
    Holds every keyframe's template (the map's view cells)."""

    def __init__(self, vector: bool, cfg: PoseGraphConfig) -> None:
        self.vector, self.cfg = vector, cfg
        self.templates: np.ndarray | None = None
        self.anchor_t: list[float] = []
        self.match: list[int] = []
        self.n_old = 0
        self.last = -cfg.closure_every

    def propose(self, k: int, template: np.ndarray, anchor_t: float) -> tuple[int, np.ndarray] | None:
        """Keyframe k (the next one), its template ((2,) m or a (D,) unit vector) and anchor time (s)."""
        cfg = self.cfg
        if self.templates is None or k == len(self.templates):  # room for twice as many
            grown = np.empty((max(2 * k, 64), len(template)))
            if k:
                grown[:k] = self.templates
            self.templates = grown
        self.templates[k] = template
        self.anchor_t.append(anchor_t)
        self.match.append(-1)
        while self.n_old < k and self.anchor_t[self.n_old] <= anchor_t - cfg.closure_min_gap_s:
            self.n_old += 1
        if self.n_old == 0:
            return None
        old = self.templates[: self.n_old]
        if self.vector:
            sims = old @ template
            j = int(np.argmax(sims))
            ok = sims[j] >= cfg.vector_match_cos
        else:
            d2 = np.sum((old - template) ** 2, axis=1)
            j = int(np.argmin(d2))
            ok = d2[j] < cfg.closure_radius_m**2
        if not ok:
            return None
        self.match[k] = j
        seq = np.array(self.match[max(k - cfg.closure_sequence + 1, 0): k + 1])
        if len(seq) < cfg.closure_sequence or np.any(seq < 0) or np.any(np.abs(np.diff(seq)) > cfg.closure_sequence):
            return None
        if k - self.last < cfg.closure_every:
            return None
        self.last = k
        return j, (np.zeros(2) if self.vector else template - self.templates[j])


def _step_templates(n: int, xy: np.ndarray, templates: np.ndarray | None, vectors: np.ndarray | None
                    ) -> tuple[np.ndarray, np.ndarray | None]:
    """Checked per-step templates of an n-step stream whose decoded positions are xy (N, 2) m: the template
    positions (N, 2) m (the decodes unless templates are given) and what the view cells match on: templates
    (N, 2) m, vectors (N, D) or None (the decodes)."""
    if vectors is not None:
        vectors = np.asarray(vectors, dtype=np.float64)
        if vectors.ndim != 2 or len(vectors) != n or not np.all(np.isfinite(vectors)):
            raise ValueError(f"vector templates must be a finite ({n}, D) array like the decodes, got shape {vectors.shape}")
        return xy, vectors
    if templates is None:
        return xy, None
    templates = np.asarray(templates, dtype=np.float64)
    if templates.shape != (n, 2) or not np.all(np.isfinite(templates)):
        raise ValueError(f"position templates must be a finite ({n}, 2) array like the decodes, got shape {templates.shape}")
    return templates, templates


@dataclass(frozen=True)
class OnlinePose:
    """One step of `PoseGraphOnline`: the online position x, y (m), its s.d. per axis x_sd, y_sd (m; nan
    without marginals), the keyframe whose node it is or is predicted from (-1 before the first) and whether
    that keyframe closed at this step (x, y are then its node's estimate)."""

    x: float
    y: float
    x_sd: float
    y_sd: float
    keyframe: int
    closed: bool


class PoseGraphOnline:
    """The pose graph's causal pass, one decode at a time: iSAM2, one update per keyframe (plus one per closure
    the gate lets through), without the skeleton factor (see the module doc).

    `step` takes one decode and returns its online pose: at a step that closes a keyframe, the new node's
    estimate; inside a keyframe, the last node's estimate plus the odometry since its anchor (the prediction);
    before the first keyframe, the decode. With a maze (and cfg.skeleton) the pose is moved to its nearest
    skeleton point. `finish` closes a keyframe left open when the stream ends (a node for the batch solution;
    no step's pose changes). step_s: the decodes' step (s). templates: what the view cells match on, 'position'
    (a (2,) m template per step, the decode when none is given), 'vector' (a (D,) vector per step) or None
    (the decodes, only with cfg.closures_from_decodes). marginals: compute each new node's marginal covariance
    (the pose's s.d.; one more Bayes-tree query per keyframe). lag_s: keep only the nodes of the last lag_s
    seconds in the graph, older ones marginalised out (gtsam's IncrementalFixedLagSmoother); None keeps every
    node, as `PoseGraph.run` needs for its batch solution and closures need for the old nodes they join.

    State: what one keyframe's steps need (at most cfg.rest_merge_s of steps), each node's estimate when added
    (`nodes`), and, growing with the map, the view-cell templates and gated closures. The iSAM2 graph holds a
    node per keyframe: with lag_s None it grows with the time travelled, and so does the cost of an iSAM2 update
    (gtsam's update does work linear in the graph's size; docs/online.md has the measurement); with lag_s both
    stay bounded."""

    def __init__(self, cfg: PoseGraphConfig, step_s: float, maze: Maze | None = None, templates: str | None = None,
                 marginals: bool = False, lag_s: float | None = None) -> None:
        if templates not in (None, "position", "vector"):
            raise ValueError(f"templates must be 'position', 'vector' or None, got {templates!r}")
        self.cfg, self.step_s, self.marginals, self.lag_s = cfg, float(step_s), marginals, lag_s
        self.proposing = cfg.closures and (templates is not None or cfg.closures_from_decodes)
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(cfg.isam_relinearize_m)
        if lag_s is None:
            self.isam = gtsam.ISAM2(params)
        elif not lag_s > 0:
            raise ValueError(f"lag_s must be > 0 (s) or None, got {lag_s!r}")
        elif self.proposing:
            raise ValueError("a fixed lag marginalises the old nodes that loop closures join: propose closures "
                             "(templates, closures_from_decodes) only without a lag")
        else:
            self.isam = gtsam.IncrementalFixedLagSmoother(float(lag_s), params)
        self.skeleton = SkeletonDistance(maze) if (maze is not None and cfg.skeleton) else None
        self.vector = templates == "vector"
        self.matcher = _TemplateMatcher(self.vector, cfg) if self.proposing else None
        self._cutter = _KeyframeCutter(cfg, self.step_s)
        self._closure_model = _cauchy(cfg.closure_cauchy_k * cfg.closure_sd_m, cfg.closure_sd_m)
        self._travelled = np.zeros(2)
        self._t_prev: float | None = None
        self._open: list[tuple[float, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]] = []
        self.nodes: list[np.ndarray] = []
        self._anchor_t = self._anchor_odo = self._node_var = None
        self.gated: list[tuple[int, int, np.ndarray]] = []
        self.proposed = 0

    def step(self, t: float, x: float, y: float, speed: float, direction: float,
             template: np.ndarray | None = None, x_sd: float | None = None, y_sd: float | None = None) -> OnlinePose:
        """One decode at time t (s): position x, y (m), speed (m/s), direction (rad); template: the view cells'
        template of this step (see the class doc); x_sd, y_sd: the decoder's s.d. of x and y (m), or None."""
        cfg = self.cfg
        dt = 0.0 if self._t_prev is None else t - self._t_prev
        self._t_prev = t
        self._travelled = self._travelled + displacement(dt, speed, direction, cfg.rest_speed_mps)
        odo = self._travelled * cfg.odometry_gain
        xy = np.array([x, y], dtype=np.float64)
        self._open.append((t, xy, odo, template, None if x_sd is None else np.array([x_sd, y_sd], dtype=np.float64)))
        closed = self._cutter.step(t, speed >= cfg.rest_speed_mps)
        if closed:
            self._close()
            pos, var = self.nodes[-1], self._node_var
        elif self.nodes:
            pos = self.nodes[-1] + odo - self._anchor_odo
            var = None if self._node_var is None else self._node_var + odometry_sd(t - self._anchor_t, cfg) ** 2
        else:
            pos, var = xy, np.full(2, cfg.decode_sd_m**2) if self.marginals else None
        if self.skeleton is not None:
            pos = self.skeleton.nearest(pos[None])[0][0]
        sd = np.sqrt(var) if var is not None else np.full(2, np.nan)
        return OnlinePose(float(pos[0]), float(pos[1]), float(sd[0]), float(sd[1]), len(self.nodes) - 1, closed)

    def finish(self) -> None:
        """Close the keyframe the stream's end left open (if any) as a node."""
        if self._open:
            self._close()

    def estimate(self) -> gtsam.Values:
        """iSAM2's current estimate of every node (with lag_s, of the nodes in the window)."""
        return self.isam.calculateEstimate()

    def _close(self) -> None:
        """The open keyframe's steps become node k: its decode prior (or, without decode priors, node 0's
        anchor), the odometry from node k - 1, a proposed closure if the gate lets it through."""
        cfg, isam, k = self.cfg, self.isam, len(self.nodes)
        steps, self._open = self._open, []
        t = np.array([s[0] for s in steps])
        xy = np.array([s[1] for s in steps])
        odo = np.array([s[2] for s in steps])
        one = Keyframes(np.zeros(1, dtype=np.int64), np.array([len(steps) - 1]), np.zeros(len(steps), dtype=np.int64))
        z = keyframe_means(xy, odo, one)[0]
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if cfg.decode_priors:
            sds = [st[4] for st in steps]
            mean_var = None if any(v is None for v in sds) else np.mean(np.square(sds), axis=0)
            scale = decode_scale(mean_var, cfg)
            graph.add(decode_prior(X(k), z, decode_prior_sd(t[-1] - t[0] + self.step_s, cfg, scale), scale, cfg))
        elif k == 0:
            graph.add(_anchor(z, cfg))
        if k:
            delta = odo[-1] - self._anchor_odo
            graph.add(gtsam.BetweenFactorPoint2(X(k - 1), X(k), delta, _isotropic(odometry_sd(t[-1] - self._anchor_t, cfg))))
        values.insert(X(k), z if k == 0 else self.nodes[-1] + delta)
        if self.lag_s is None:
            isam.update(graph, values)
        else:
            isam.update(graph, values, {X(k): float(t[-1])})
        if self.matcher is not None:
            self._propose(k, steps, xy, odo, one, t[-1])
        self.nodes.append(isam.calculateEstimatePoint2(X(k)))
        if self.marginals:
            self._node_var = np.diag(isam.marginalCovariance(X(k))).copy()
        self._anchor_t, self._anchor_odo = t[-1], odo[-1]

    def _propose(self, k: int, steps: list, xy: np.ndarray, odo: np.ndarray, one: Keyframes, anchor_t: float) -> None:
        """Keyframe k's template to the view cells; a closure they propose enters if the gate lets it through."""
        cfg, isam = self.cfg, self.isam
        if self.vector:
            vectors = np.array([s[3] for s in steps], dtype=np.float64)
            sums = np.zeros((1, vectors.shape[1]))
            np.add.at(sums, one.of_step, vectors)
            norm = float(np.linalg.norm(sums[0]))
            template = sums[0] / (norm if norm > 0 else 1.0)
        else:
            given = xy if steps[0][3] is None else np.array([s[3] for s in steps], dtype=np.float64)
            template = keyframe_means(given, odo, one)[0]
        proposal = self.matcher.propose(k, template, anchor_t)
        if proposal is None:
            return
        self.proposed += 1
        b, offset = proposal
        cov = isam.jointMarginalCovariance(gtsam.KeyVector([X(b), X(k)])).fullMatrix()
        diff_cov = cov[:2, :2] + cov[2:, 2:] - cov[:2, 2:] - cov[2:, :2] + cfg.closure_sd_m**2 * np.eye(2)
        r = isam.calculateEstimatePoint2(X(k)) - isam.calculateEstimatePoint2(X(b)) - offset
        if float(r @ np.linalg.solve(diff_cov, r)) < cfg.closure_gate_chi2:
            closure = gtsam.NonlinearFactorGraph()
            closure.add(gtsam.BetweenFactorPoint2(X(b), X(k), offset, self._closure_model))
            isam.update(closure, gtsam.Values())
            self.gated.append((k, b, offset))


def gnc_weights(r2: np.ndarray, mu: float, chi2: float, loss: str) -> np.ndarray:
    """GNC weights (M,) in [0, 1] of squared residuals r2 (M,) (in s.d.s) at control parameter mu and
    inlier threshold chi2 (Yang et al. 2020, eqs. for truncated least squares and Geman-McClure)."""
    if loss == "gm":
        return (mu * chi2 / (r2 + mu * chi2)) ** 2
    w = np.sqrt(chi2 * mu * (mu + 1.0) / np.maximum(r2, 1e-300)) - mu
    w = np.where(r2 >= (mu + 1.0) / mu * chi2, 0.0, w)
    return np.clip(np.where(r2 <= mu / (mu + 1.0) * chi2, 1.0, w), 0.0, 1.0)


def _batch(s: _Stream, cfg: PoseGraphConfig, skeleton: SkeletonDistance | None, gated: list,
           initial: gtsam.Values) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """The batch solution from the online estimate: node positions (K, 2) m, the decode priors' weights (K,),
    the closures' weights (C,) and the GNC rounds run (0 without GNC)."""
    n_kf = len(s.kf)
    fixed = _odometry_graph(s, cfg)
    sk_sd = skeleton_sd(cfg)
    a = np.array([g[0] for g in gated], dtype=np.int64)
    b = np.array([g[1] for g in gated], dtype=np.int64)
    offset = np.array([g[2] for g in gated], dtype=np.float64).reshape(-1, 2)
    clo_scale = cfg.closure_sd_m

    dec = s.prior_keys

    def solve(values: gtsam.Values, w_dec: np.ndarray | None, w_clo: np.ndarray | None, with_skeleton: bool = False) -> gtsam.Values:
        graph = gtsam.NonlinearFactorGraph(fixed)
        if skeleton is not None and with_skeleton:
            for factor in skeleton.factors([X(k) for k in range(n_kf)], _points(values, n_kf), sk_sd):
                graph.add(factor)
        for i, k in enumerate(dec):
            if w_dec is None:
                graph.add(decode_prior(X(k), s.z[k], s.z_sd[k], s.z_scale[k], cfg))
            elif w_dec[i] > 0:
                graph.add(decode_prior(X(k), s.z[k], s.z_sd[k], s.z_scale[k], cfg, w_dec[i]))
        for c in range(len(a)):
            if w_clo is None:
                graph.add(gtsam.BetweenFactorPoint2(X(b[c]), X(a[c]), offset[c], _cauchy(cfg.closure_cauchy_k * clo_scale, clo_scale)))
            elif w_clo[c] > 0:
                graph.add(gtsam.BetweenFactorPoint2(X(b[c]), X(a[c]), offset[c], _isotropic(clo_scale / np.sqrt(w_clo[c]))))
        return gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams()).optimize()

    def residuals(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r_dec = np.sum(((xy[dec] - s.z[dec]) / s.z_scale[dec]) ** 2, axis=1)
        r_clo = np.sum((xy[a] - xy[b] - offset) ** 2, axis=1) / clo_scale**2
        return r_dec, r_clo

    if not cfg.gnc:
        values = solve(initial, None, None)
        for _ in range(cfg.skeleton_rounds if skeleton is not None else 0):
            values = solve(values, None, None, True)
        xy = _points(values, n_kf)
        r_dec, r_clo = residuals(xy)
        w_dec, w_clo, rounds = 1.0 / (1.0 + r_dec / cfg.decode_cauchy_k**2), 1.0 / (1.0 + r_clo / cfg.closure_cauchy_k**2), 0
    else:
        values, w, rounds = _gnc(solve, residuals, initial, n_kf, len(dec), len(a), cfg)
        w_dec, w_clo = w[:len(dec)], w[len(dec):]
        for _ in range(cfg.skeleton_rounds if skeleton is not None else 0):
            values = solve(values, w_dec, w_clo, True)
        xy = _points(values, n_kf)
    decode_w = np.full(n_kf, np.nan)
    decode_w[dec] = w_dec
    return xy, decode_w, w_clo, rounds


def _gnc(solve, residuals, initial: gtsam.Values, n_kf: int, n_dec: int, n_closures: int, cfg: PoseGraphConfig
         ) -> tuple[gtsam.Values, np.ndarray, int]:
    """GNC over the n_dec decode priors and the closures of a graph of n_kf nodes: solve(values, w_dec, w_clo)
    is one weighted LM solution, residuals(xy) the squared residuals in s.d.s. Returns the solution, the weights
    (n_dec + C,) and the rounds."""
    values = solve(initial, np.ones(n_dec), np.ones(n_closures))
    r2 = np.concatenate(residuals(_points(values, n_kf)))
    chi2 = cfg.gnc_chi2
    top = float(r2.max()) if len(r2) else 0.0
    if len(r2) == 0 or top <= chi2:
        return values, np.ones(len(r2)), 0
    mu = chi2 / max(2.0 * top - chi2, 1e-12) if cfg.gnc_loss == "tls" else max(2.0 * top / chi2, 1.0)
    w = np.ones(len(r2))
    rounds = 0
    for rounds in range(1, cfg.gnc_rounds + 1):
        w_new = gnc_weights(r2, mu, chi2, cfg.gnc_loss)
        values = solve(values, w_new[:n_dec], w_new[n_dec:])
        r2 = np.concatenate(residuals(_points(values, n_kf)))
        settled = np.max(np.abs(w_new - w)) < 1e-4 and (cfg.gnc_loss == "gm" and mu <= 1.0 or cfg.gnc_loss == "tls"
                                                        and np.all((w_new < 1e-6) | (w_new > 1 - 1e-6)))
        w = w_new
        if settled:
            break
        mu = mu * GNC_MU_STEP if cfg.gnc_loss == "tls" else max(mu / GNC_MU_STEP, 1.0)
    return values, w, rounds


class PoseGraph:
    """The pose-graph back end; `run` is stateless between calls."""

    def __init__(self, config: PoseGraphConfig | None = None) -> None:
        self.config = config or PoseGraphConfig()

    def run(self, decodes: Decodes, maze: Maze | None = None, templates: np.ndarray | None = None,
            vectors: np.ndarray | None = None) -> PoseGraphResult:
        """Map the decode stream (see the module doc). maze: the skeleton of the skeleton factor (used when
        cfg.skeleton); templates (N, 2) m: positions the view cells match on instead of the decodes;
        vectors (N, D): view-cell template vectors matched by cosine similarity instead (closure offset 0)."""
        cfg = self.config
        if templates is not None and vectors is not None:
            raise ValueError("give position templates or vector templates, not both")
        t0 = time.perf_counter()
        s = _stream(decodes, cfg)
        skeleton = SkeletonDistance(maze) if (maze is not None and cfg.skeleton) else None
        template_xy, matched = _step_templates(len(decodes), s.xy, templates, vectors)
        vector = vectors is not None
        online_pass = PoseGraphOnline(cfg, float(np.median(np.diff(decodes.t))), maze,
                                      None if matched is None else "vector" if vector else "position")
        online = np.array([(p.x, p.y) for p in (
            online_pass.step(decodes.t[i], decodes.x[i], decodes.y[i], decodes.speed[i], decodes.direction[i],
                             None if matched is None else matched[i], *((decodes.x_sd[i], decodes.y_sd[i]) if decodes.has_sd else ()))
            for i in range(len(decodes)))])
        online_pass.finish()
        node_online, gated, proposed, proposing = np.array(online_pass.nodes), online_pass.gated, online_pass.proposed, online_pass.proposing
        t1 = time.perf_counter()
        node_xy, decode_w, closure_w, rounds = _batch(s, cfg, skeleton, gated, online_pass.estimate())
        t2 = time.perf_counter()
        closures = Closures(
            a=np.array([g[0] for g in gated], dtype=np.int64), b=np.array([g[1] for g in gated], dtype=np.int64),
            offset=np.array([g[2] for g in gated], dtype=np.float64).reshape(-1, 2),
            weight=closure_w, kept=closure_w > cfg.inlier_weight, proposed=proposed)
        n = len(decodes)
        timings = {"online_s": t1 - t0, "batch_s": t2 - t1, "total_s": t2 - t0, "gnc_rounds": rounds,
                   "ms_per_step": 1e3 * (t2 - t0) / n, "online_ms_per_step": 1e3 * (t1 - t0) / n}
        config = {**cfg.to_dict(), "backend": "pose-graph", "view_templates": "vector" if vector else "position",
                  "loop_closure": proposing, "match_distance_m": cfg.closure_radius_m, "skeleton_used": skeleton is not None}
        slam = _slam_result(decodes, s, _per_step(node_xy, s.kf, s.odo), online, node_xy, template_xy, closures, timings, config)
        return PoseGraphResult(slam, s.kf, closures, node_xy, node_online, decode_w, timings)


def _slam_result(decodes: Decodes, s: _Stream, map_xy: np.ndarray, online: np.ndarray, node_xy: np.ndarray,
                 template_xy: np.ndarray, closures: Closures, timings: dict, config: dict) -> SlamResult:
    """The run in RatSLAM's result format: keyframes are the experiences and the view cells, odometry and
    kept closures the links; headings are the decoded directions (the graph has positions only); a kept
    closure re-activates the earlier keyframe's view cell on every step of the later keyframe, and its first
    step counts as a revisit when the keyframe before had no kept closure."""
    kf, n, n_kf = s.kf, len(decodes), len(s.kf)
    theta = decodes.direction.copy()
    view_cell = kf.of_step.copy()
    closure_step = np.full(n, -1, dtype=np.int64)
    revisit = np.zeros(n, dtype=bool)
    closed = np.full(n_kf, -1, dtype=np.int64)
    for a, b in zip(closures.a[closures.kept], closures.b[closures.kept]):
        closed[a] = b
    for a in np.flatnonzero(closed >= 0):
        steps = slice(kf.first[a], kf.anchor[a] + 1)
        view_cell[steps] = closed[a]
        closure_step[steps] = kf.anchor[closed[a]]
        revisit[kf.first[a]] = a == 0 or closed[a - 1] < 0
    created = np.zeros(n, dtype=bool)
    created[kf.first[closed < 0]] = True
    src = np.concatenate([np.arange(n_kf - 1), closures.b[closures.kept]]).astype(np.int64)
    dst = np.concatenate([np.arange(1, n_kf), closures.a[closures.kept]]).astype(np.int64)
    exp_theta = theta[kf.anchor]
    d = node_xy[dst] - node_xy[src]
    zeros3 = np.zeros((n_kf, 3))
    return SlamResult(
        t=decodes.t.copy(), pc_centre=np.zeros((n, 3)), experience=kf.of_step.copy(), map_xy=map_xy, map_theta=theta,
        map_xy_online=online, map_theta_online=theta.copy(), odometry_gain=np.full(n, config['odometry_gain']),
        front_xy=s.xy, template_xy=template_xy, view_cell=view_cell, vc_created=created,
        vc_injected=np.zeros(n, dtype=bool), loop_closure_step=closure_step, revisit=revisit,
        exp_x=node_xy[:, 0].copy(), exp_y=node_xy[:, 1].copy(), exp_theta=exp_theta, exp_pc=zeros3,
        exp_view_cell=np.arange(n_kf), exp_step=kf.anchor.copy(), link_source=src, link_target=dst,
        link_distance=np.linalg.norm(d, axis=1), link_heading=wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - exp_theta[src]),
        link_facing=wrap_angle(exp_theta[dst] - exp_theta[src]), link_time=decodes.t[kf.anchor[dst]] - decodes.t[kf.anchor[src]],
        link_count=np.ones(len(src), dtype=np.int64), vc_xy=template_xy[kf.anchor], vc_pose=zeros3.copy(),
        vc_step=kf.anchor.copy(), n_reseeds=0, n_loop_links=int(closures.kept.sum()), timings=timings, config=config)


#: Span (s) over which `decode_statistics` measures the odometry's error.
ODOMETRY_SPAN_S = 1.0
#: Median absolute deviation -> s.d. of a normal variable.
MAD_TO_SD = 1.4826
#: The statistics of `decode_statistics` that replace the fixed defaults (`map --pg-statistics validation`).
MEASURED_STATISTICS = ("decode_sd_m", "odometry_var_m2ps")


def decode_statistics(decodes: Decodes, rest_speed_mps: float = PoseGraphConfig.rest_speed_mps) -> dict[str, float]:
    """The decode statistics of the pose graph measured on a stream with a reference: a validation split (e.g.
    the training part of the session), never the stream to be mapped. Returns
      decode_sd_m        per-axis s.d. of the decode errors from their median absolute deviation, so that the
                         decoder's jumps (GNC's business) do not count (m);
      odometry_var_m2ps  per-axis variance of the error of the odometry (`odometry_steps`) summed over
                         ODOMETRY_SPAN_S, per second (m^2/s);
      correlation_s      the correlation time of the decode errors within 3 s.d. (`error_fit.correlation_time`, s):
                         reported, not used: on tuning seeds 1 and 3 the measured 3.1-3.5 s made the map 2.3-2.6 cm
                         worse than the fixed, effective 1.0 s.
    Steps with a non-finite reference are left out."""
    if not decodes.has_reference:
        raise ValueError("decode statistics need a stream with a reference (ref_x, ref_y): a validation split")
    err = np.c_[decodes.x - decodes.ref_x, decodes.y - decodes.ref_y]
    ok = np.all(np.isfinite(err), axis=1)
    if ok.sum() < 10:
        raise ValueError(f"decode statistics need at least 10 steps with a finite reference, got {int(ok.sum())}")
    centred = err - np.median(err[ok], axis=0)
    sd = float(MAD_TO_SD * np.median(np.abs(centred[ok])))
    core = ok & np.all(np.abs(centred) < 3 * sd, axis=1)
    dt = float(np.median(np.diff(decodes.t)))
    lag = max(int(round(ODOMETRY_SPAN_S / dt)), 1)
    odo = np.cumsum(odometry_steps(decodes, rest_speed_mps), axis=0)
    ref = np.c_[decodes.ref_x, decodes.ref_y]
    miss = (odo[lag:] - odo[:-lag]) - (ref[lag:] - ref[:-lag])
    miss = miss[np.all(np.isfinite(miss), axis=1)]
    return {"decode_sd_m": sd, "odometry_var_m2ps": float(np.mean(miss**2) / (lag * dt)),
            "correlation_s": correlation_time(decodes.t, err, core) if sd > 0 else float("nan")}


#: The pose-graph runs `map --backend pose-graph` makes, by name: the main one and its ablations
#: (config overrides). The skeleton ablation is run only when a maze is given.
POSE_GRAPH_MAIN = "pose_graph"
POSE_GRAPH_MODES = {POSE_GRAPH_MAIN: {}, "pg_no_skeleton": {"skeleton": False},
                    "pg_dec_closures": {"closures_from_decodes": True}}


def run_modes(decodes: Decodes, maze: Maze | None, overrides: dict | None = None) -> dict[str, PoseGraphResult]:
    """Every run of POSE_GRAPH_MODES (overrides on top of each mode's config) by name; without a maze, the
    no-skeleton ablation is the main run and is not repeated."""
    results = {}
    for name, mode in POSE_GRAPH_MODES.items():
        if maze is None and mode.get("skeleton") is False:
            continue
        cfg = PoseGraphConfig(**{**PoseGraphConfig().to_dict(), **(overrides or {}), **mode})
        results[name] = PoseGraph(cfg).run(decodes, maze=maze)
    return results
