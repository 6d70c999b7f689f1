"""Configuration of the RatSLAM back end (one frozen dataclass for the whole SLAM stage)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

BACKENDS = ("taichi", "numpy")


@dataclass(frozen=True)
class RatSLAMConfig:
    """Every RatSLAM parameter, with OpenRatSLAM's defaults unless stated (`paper()`: the BrainSLAM paper's
    system). Why each default is what it is, with the measurements: docs/results.md ("Tuning record").

    Pose cells (units: cells unless a name says otherwise)
      nx, ny, ntheta: pose grid size (21, 21, 36); every axis wraps. Layer k codes heading k * 2 pi / ntheta rad.
      cell_size_m: metres per x/y cell (0.1: the 2.1 m period is longer than the maze's 1.7 m side).
      exc_size, exc_sigma: excitatory Gaussian kernel, exc_size^3 cells, sigma in cells (7, 1.0; sum 1).
      inh_size, inh_sigma: inhibitory Gaussian kernel applied to the excited state (5, 2.0).
      global_inhibition: psi (2e-5), subtracted from every cell after local inhibition, then clamped at 0.
      centre_window: half-width (3 cells) of the window around the arg-max used for the circular-mean centre.
    Decode front end (what the view cells, the pose cells and the map see)
      still_speed_mps: a decoded speed below this (m/s, default 0.04) counts as standing still: no
        translation, heading held. 0: off (the paper).
      heading_filter_s: time constant (s, default 0.05) of a causal low-pass of the decoded direction's unit
        vector, advanced only on moving steps, before it drives the odometry. 0: raw directions (the paper).
      outlier_gate_m, outlier_window_s: a decoded position further than outlier_gate_m (m, default 0.25)
        from the median of the decodes of the last outlier_window_s (s, default 0.5), each moved forward by
        the odometry since it, is replaced by that median before the fusion. 0: off.
      speed_calibration_s: window (s) of a causal least-squares gain between odometry and decoded
        displacement that scales the odometry (default 0: off).
      position_fusion_s: time constant (s, default 1.0) of the complementary filter that moves the estimate
        by the odometry each step and then a fraction 1 - exp(-dt / this) of the way to the decode; the view
        cells match on it and the closure offsets are measured on it. 0: off (raw decodes).
      fusion_sd_m: where the stream carries the decoder's own s.d. (Decodes.x_sd, y_sd), the fusion is a Kalman
        filter whose gain follows each decode's s.d. (root mean square over the axes), with the process noise
        at which a constant s.d. of fusion_sd_m gives the complementary filter above (`front_end.FusionGain`;
        default 0.11 m, the cnn-like stream's s.d. outliers aside). 0: the decoder's s.d. is ignored.
    View cells
      match_median: view cells see the per-axis median of the last this-many decoded positions (default 1:
        each raw decode).
      match_distance_m: a decode within this distance (m) of a view cell's decoded position re-activates it
        (default 0.058: the paper's 20 px).
      inject_energy: E0 in OpenRatSLAM's injection E0 * (30 - exp(1.2 * decay)) / 30 (default 0.15).
      active_decay: added to a view cell's decay each step it stays the active cell (default 1.0).
      restore: subtracted from every view cell's decay each step (default 0.05; floor: active_decay).
      exclude_recent: the this-many most recently created view cells (other than the active one) cannot be
        matched, inject no energy and do not count as loop closures (default 10, as OpenRatSLAM).
      recent_max_age_s: a cell stops being recent once older than this (s, default 2.0; inf: count only,
        OpenRatSLAM).
      keep_active_cell: the active cell keeps being re-activated while a decode stays within its match
        distance, even if another cell is nearer (default True; False: always the nearest).
      loop_closure: False is the paper's ablation: a decode never matches an existing view cell.
      inject_current_heading: inject at the view cell's (x, y) pose cell in the current heading layer
        (default True); False injects at the stored (x, y, theta) as OpenRatSLAM's visual templates do.
    Experience map
      position_prior: weight, in link measurements, of one visit's decoded position as a prior on an
        experience's map position in the relaxation (default 0.3; 0: off, the paper and OpenRatSLAM). The
        prior is the mean of the front-end positions seen while the experience was current, each taken back
        by the odometry since it; the map frame becomes the world frame.
      exp_delta_pc: pose-cell distance (cells, x/y/theta together; default 2.0) beyond which the current view
        cell's experiences no longer match and a new experience is made.
      relax_loops: graph-relaxation iterations after each step that changed the graph's loops (default 10;
        0: the paper's uncorrected map).
      decode_offsets: on a loop closure, place the rat at the matched experience plus the offset between this
        decode and the one that experience was made from (default True; False: OpenRatSLAM's exact snap).
      link_averaging: fold every later transition between two linked experiences into the link's running
        mean and weight links in the relaxation by their measurement count (default True; False: the first
        measurement only, as OpenRatSLAM).
      correction: fraction of each link's error removed per iteration (default 0.5, OpenRatSLAM's).
      final_relax_loops: extra iterations once the stream ends, when relax_loops > 0 (default 200).
    backend: 'taichi' (active-region kernels, default) or 'numpy' (dense reference).
    """

    nx: int = 21
    ny: int = 21
    ntheta: int = 36
    cell_size_m: float = 0.1
    exc_size: int = 7
    exc_sigma: float = 1.0
    inh_size: int = 5
    inh_sigma: float = 2.0
    global_inhibition: float = 2e-5
    centre_window: int = 3
    still_speed_mps: float = 0.04
    heading_filter_s: float = 0.05
    outlier_gate_m: float = 0.25
    outlier_window_s: float = 0.5
    speed_calibration_s: float = 0.0
    position_fusion_s: float = 1.0
    fusion_sd_m: float = 0.11
    match_median: int = 1
    match_distance_m: float = 0.058
    inject_energy: float = 0.15
    active_decay: float = 1.0
    restore: float = 0.05
    exclude_recent: int = 10
    recent_max_age_s: float = 2.0
    keep_active_cell: bool = True
    loop_closure: bool = True
    inject_current_heading: bool = True
    exp_delta_pc: float = 2.0
    decode_offsets: bool = True
    link_averaging: bool = True
    position_prior: float = 0.3
    relax_loops: int = 10
    correction: float = 0.5
    final_relax_loops: int = 200
    backend: str = "taichi"

    def __post_init__(self) -> None:
        for name in ("nx", "ny", "ntheta", "exc_size", "inh_size"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"RatSLAMConfig.{name} must be a positive int, got {value!r}")
        for name in ("exc_size", "inh_size"):
            if getattr(self, name) % 2 == 0:
                raise ValueError(f"RatSLAMConfig.{name} must be odd (a centred kernel), got {getattr(self, name)}")
        smallest = min(self.nx, self.ny, self.ntheta)
        largest_kernel = max(self.exc_size, self.inh_size, 2 * self.centre_window + 1)
        if smallest < largest_kernel:
            raise ValueError(
                f"pose grid ({self.nx}, {self.ny}, {self.ntheta}) is smaller than a kernel or the centre window "
                f"({largest_kernel} cells); every axis needs at least that many cells"
            )
        positive = ("cell_size_m", "exc_sigma", "inh_sigma", "match_distance_m", "exp_delta_pc")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"RatSLAMConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if not isinstance(self.match_median, int) or self.match_median < 1:
            raise ValueError(f"RatSLAMConfig.match_median must be an int >= 1, got {self.match_median!r}")
        non_negative = ("global_inhibition", "inject_energy", "active_decay", "restore", "centre_window",
                        "exclude_recent", "relax_loops", "final_relax_loops", "still_speed_mps", "heading_filter_s",
                        "position_fusion_s", "fusion_sd_m", "recent_max_age_s", "outlier_gate_m", "outlier_window_s",
                        "speed_calibration_s", "position_prior")
        for name in non_negative:
            if getattr(self, name) < 0:
                raise ValueError(f"RatSLAMConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0 < self.correction <= 1:
            raise ValueError(f"RatSLAMConfig.correction must be in (0, 1], got {self.correction!r}")
        if self.backend not in BACKENDS:
            raise ValueError(f"RatSLAMConfig.backend must be one of {BACKENDS}, got {self.backend!r}")

    @classmethod
    def paper(cls, **overrides) -> "RatSLAMConfig":
        """The BrainSLAM paper's system as its text describes it (Extended RatSLAM section), line by line:
          odometry: the decoded speed, and the relative rotation decoded direction - pose-cell heading, every
            step (still_speed_mps = heading_filter_s = speed_calibration_s = 0);
          view cells: a decode within 20 px (about 58 mm) of a previously observed decoded position activates
            the view cell of the most similar one (match_distance_m = 0.058, keep_active_cell off), compared
            on the raw decodes (match_median = 1, outlier_gate_m = 0, position_fusion_s = 0);
          injection: at the pose cell linked to the activated view cell, i.e. its stored (x, y, theta)
            (inject_current_heading off);
          experience map: new experiences at the pose-cell centre, no map correction (left as future work:
            relax_loops = final_relax_loops = 0), so a loop closure snaps to the matched experience
            (decode_offsets off), a link keeps its first measurement (link_averaging off), no position priors.
        Not stated in the paper, kept as OpenRatSLAM has it: the 21 x 21 x 36 grid and kernel sizes, the
        experience threshold exp_delta_pc, the injection decay, and the 10 newest view cells excluded by count
        (recent_max_age_s = inf). Differs from the paper's text: the activity centre is OpenRatSLAM's circular
        mean around the peak, since a plain activity-weighted mean is wrong on wrapping axes."""
        base = cls(still_speed_mps=0.0, heading_filter_s=0.0, speed_calibration_s=0.0, match_distance_m=0.058,
                   keep_active_cell=False, match_median=1, outlier_gate_m=0.0, position_fusion_s=0.0,
                   inject_current_heading=False, relax_loops=0, final_relax_loops=0, decode_offsets=False,
                   link_averaging=False, position_prior=0.0, recent_max_age_s=float("inf"))
        return replace(base, **overrides)

    def to_dict(self) -> dict:
        return asdict(self)


#: The SLAM modes every `map` run reports side by side. Each ablation changes one thing of the full system
#: and shares its front end; `paper` is the paper's system (`RatSLAMConfig.paper`).
#:   full             every improvement on: loop closure, position priors, relaxation;
#:   no_loop_closure  decodes never re-activate a view cell (the priors still pull the final map);
#:   no_priors        loop closure and relaxation without the decoded positions as priors;
#:   odometry_only    neither: dead reckoning of the front end's odometry through the pose cells.
PRESETS = {
    "full": RatSLAMConfig(),
    "no_loop_closure": RatSLAMConfig(loop_closure=False),
    "no_priors": RatSLAMConfig(position_prior=0.0),
    "odometry_only": RatSLAMConfig(loop_closure=False, position_prior=0.0),
    "paper": RatSLAMConfig.paper(),
}
