"""Neurons near each tetrode: place cells (HPC), speed / direction / trajectory cells (PFC, PC), their spikes.

Rates are evaluated only where they are needed: spikes are drawn by thinning (candidate events of a homogeneous
Poisson process at each cell's maximum rate, each kept with probability rate / max rate), so the cost scales
with the number of spikes, not with samples x cells. Spike times are quantised to LFP samples.

Place cells (HPC): one field, or two with probability `place_second_field_prob`; Gaussian in distance from the
field centre, sigma 6-15 cm, peak 5-20 Hz, centres uniform along the route the rat runs, preferred direction
along that route; firing against the preferred direction keeps a fraction 0-25 % of the rate; while paused
(outside ripples) the field rate drops to `place_rest_gain`. Theta phase precession: the preferred theta phase
moves from late to early by 180-360 degrees as the rat crosses the field (+-2 sigma). Out-of-field (baseline)
rate 0.03-0.23 Hz. Only a share `place_active_fraction` = 0.6 of the place cells has fields in an environment;
the others are silent there (baseline only), as many CA1 cells are in any one environment (Thompson & Best 1989,
J Neurosci 9:2382). Both are calibrated to the real rat R042 (synth.calibration: its share of cells with a field,
0.60, and its median out-of-field rate, 0.13 Hz); `with_realism` keeps the values before that calibration (every
cell active, 0.1-0.8 Hz) at realism 0. Which cells are active is drawn per environment from its own stream
(`Setting.rng`), independently in each environment (global remapping: a cell active in one environment is often
silent in another, Leutgeb et al. 2005 Science 309:619) and the same on every day of one environment; the
distant cells of the hum stand for the active ones.
The multi-unit hum of each HPC tetrode stands for the many distant cells (too small to resolve); a share
`mua_place_fraction` of its power follows the summed rate of `mua_fields_per_tetrode` distant place fields
drawn like the resolved ones, so the hum is position-tuned as real CA1 multi-unit activity is.
During sharp-wave ripples each HPC cell joins with probability `ripple_participation` and fires a Poisson
number (mean `ripple_spikes_mean`) of spikes around the ripple peak.

Cortical cells (PFC, PC), kinds in turn on each tetrode: speed cells (rate rises linearly with running speed),
travel-direction cells (von Mises tuning around one of the cardinal directions while running), trajectory cells
(higher rate on runs to their preferred goal, e.g. left vs right), all weakly locked to their region's theta.

Environments and days (`Setting`): environment 0, day 0 is the reference, drawn from the cell stream itself.
Another environment remaps globally, as CA1 does between rooms: every place cell (and every distant cell of
the hum) gets new fields (count, centres, widths, rates, preferred directions drawn afresh), speed and
trajectory cells keep their tuning, and direction cells rotate together by one random angle per environment
(they keep their relative tuning and re-anchor to the new cues). A later day of the same environment remaps
partially. The reference day's fields drift day by day: a random walk of the centre along the field's direction,
`day_drift_m` = 3 cm s.d. per day (small against field sigmas of 6-15 cm), and of the log peak rate,
`day_rate_log_sd` = 0.2 per day (CA1 activity in a repeated session drifts apart over hours to days while its
spatial code holds, Mankin et al. 2012); both sizes are this bench's choice. On the day itself each field is kept
(drifted) with probability `day_keep_fraction` = 0.25 and otherwise replaced by a fresh field of the same cell:
in Ziv et al. 2013 (mouse CA1, calcium imaging) the ~15-25 % of cells that code the track on any two days keep
their fields there, and 0.25 is the stable end of that range (rat tetrode recordings show steadier fields still,
Thompson & Best 1990). Day 0 is the reference: two later days share only the fields kept on both.

Within a session (realism > 0; sizes given at realism 1, `CellConfig.with_realism` scales them, 0 = off):
- representational drift: every field's centre random-walks along its preferred direction, `drift_centre_m` =
  10 cm s.d. after 25 min, and its log peak rate random-walks, `drift_rate_log_sd` = 0.6 after 25 min (mean rate
  kept), on a 10-s grid. CA1 ensembles drift apart over minutes to hours in an unchanged environment (Mankin et
  al. 2012 PNAS, within and across sessions; Ziv et al. 2013 Nat Neurosci over days); the sizes are this bench's
  choice, calibrated so that the noise-free rate maps of the first and last 5 min of a 25-min session have a
  population-vector correlation of about 0.8 (the value the maps measured from spikes reach is lower, because 5
  min of passes are a noisy sample; `session_summary` prints both windows);
- pass-to-pass rate variability: a field's rate is multiplied, per behaviour phase (one run leg from node to
  goal, so one pass through a field), by a gamma gain of mean 1 and coefficient of variation `pass_gain_cv` = 0.5,
  which makes in-field counts over-dispersed (Fenton & Muller 1998 PNAS: CA1 pass counts vary several times more
  than a Poisson process with the time-averaged map allows; the CV is this bench's choice, giving a per-pass Fano
  factor of about 2-3 at typical in-field counts);
- lap-long silences: a field stays silent for a whole leg with probability `pass_silence_prob` = 0.05 (passes
  with no spike where the map predicts several, as in Fenton & Muller 1998; the rate is this bench's choice).
The distant fields of the multi-unit hum get the same drift, pass gains and silences (drawn for them), so the
hum's position code is as unsteady as the resolved cells'. All of it is drawn from its own stream
(`build_population`'s `dynamics_rng`), so realism 0 leaves every other number untouched.

Waveforms: a biphasic extracellular spike (negative trough of width ~0.3-0.5 ms FWHM, slower positive
after-hyperpolarisation, zero net area) whose trough amplitude is the cell's wide-band amplitude (40-500 uV
on HPC, 40-200 uV on cortex at the realistic level), band-limited by the acquisition anti-alias filter and
sampled at fs. Only the part below fs / 2 reaches the LFP; the final 0.5-475 Hz filter keeps less still.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from brainslam_ti.recording.maze import Maze

from .behaviour import Behaviour
from .calibration import calibrated

PLACE, SPEED, DIRECTION, TRAJECTORY = 0, 1, 2, 3
KIND_NAMES = ("place", "speed", "direction", "trajectory")
#: Template window around the trough (s): the trough sits `TEMPLATE_PRE_S` after the first tap.
TEMPLATE_PRE_S = 0.003
TEMPLATE_POST_S = 0.004
_RUN_SPEED = 0.05  # m/s at which "running" gains saturate
_ENVIRONMENT, _DRIFT, _DAY, _ACTIVITY = range(4)  # remapping streams (Setting.rng)
_DRIFT_REFERENCE_S = 1500.0  # within-session drift sizes are given at 25 min


@dataclass(frozen=True)
class CellConfig:
    """Cell populations and tuning. Units: Hz, m, m/s, rad, uV; pairs are (low, high) uniform ranges. The drift_*
    and pass_* knobs are the within-session effects at realism 1 (sources in the module docstring)."""

    place_cells_per_tetrode: int = 10
    place_sigma_m: tuple[float, float] = (0.06, 0.15)
    place_peak_hz: tuple[float, float] = (5.0, 20.0)
    place_baseline_hz: tuple[float, float] = (0.03, 0.23)  #: out-of-field rate (R042-calibrated; (0.1, 0.8) at
    #: realism 0)
    place_active_fraction: float = 0.6  #: share of place cells with fields in an environment (R042-calibrated, 1
    #: at realism 0); the others fire only at their out-of-field rate there
    place_second_field_prob: float = 0.2
    place_off_direction_gain: tuple[float, float] = (0.0, 0.25)
    place_rest_gain: float = 0.3
    place_precession_rad: tuple[float, float] = (np.pi, 2 * np.pi)
    place_theta_depth: float = 0.7
    mua_fields_per_tetrode: int = 40  #: distant place cells per HPC tetrode, summarised in its multi-unit hum
    mua_place_fraction: float = 0.8  #: share of HPC hum power from those place cells at their mean rate
    ripple_participation: float = 0.3
    ripple_spikes_mean: float = 1.5
    cortex_cells_per_tetrode: int = 6
    cortex_base_hz: tuple[float, float] = (0.5, 3.0)
    speed_slope_hz_per_m_s: tuple[float, float] = (10.0, 40.0)
    direction_peak_hz: tuple[float, float] = (4.0, 12.0)
    direction_kappa: tuple[float, float] = (1.5, 4.0)
    trajectory_peak_hz: tuple[float, float] = (4.0, 12.0)
    trajectory_other_gain: tuple[float, float] = (0.1, 0.4)
    cortex_theta_depth: float = 0.3
    hpc_amplitude_uv: tuple[float, float] = (40.0, 500.0)  #: log-uniform wide-band trough amplitude
    cortex_amplitude_uv: tuple[float, float] = (40.0, 200.0)
    trough_sd_ms: tuple[float, float] = (0.12, 0.2)  #: Gaussian s.d. of the trough (FWHM = 2.35 x)
    ahp_delay_ms: tuple[float, float] = (0.35, 0.55)  #: trough-to-after-hyperpolarisation delay
    day_keep_fraction: float = 0.25  #: share of fields kept (drifted) on a later day, the rest remap (Ziv 2013)
    day_drift_m: float = 0.03  #: s.d. of a field centre's daily step along its direction (m)
    day_rate_log_sd: float = 0.2  #: s.d. of a field's daily step in log peak rate
    drift_centre_m: float = 0.10  #: s.d. of a field centre's within-session shift along its direction after 25 min
    drift_rate_log_sd: float = 0.6  #: s.d. of a field's within-session change in log peak rate after 25 min
    pass_gain_cv: float = 0.5  #: coefficient of variation of a field's rate gain per run leg (gamma, mean 1)
    pass_silence_prob: float = 0.05  #: probability that a field stays silent for a whole run leg

    def __post_init__(self) -> None:
        if min(self.place_cells_per_tetrode, self.cortex_cells_per_tetrode, self.mua_fields_per_tetrode) < 0:
            raise ValueError("cells and fields per tetrode must be >= 0")
        for name in ("mua_place_fraction", "day_keep_fraction", "place_active_fraction"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must lie in [0, 1], got {getattr(self, name)}")
        if not 0 <= self.pass_silence_prob <= 1:
            raise ValueError(f"pass_silence_prob must lie in [0, 1], got {self.pass_silence_prob}")
        for name in ("day_drift_m", "day_rate_log_sd", "drift_centre_m", "drift_rate_log_sd", "pass_gain_cv"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name, value in self.__dict__.items():
            if isinstance(value, tuple) and not (len(value) == 2 and 0 <= value[0] <= value[1]):
                raise ValueError(f"CellConfig.{name} must be a (low, high) pair with 0 <= low <= high, got {value}")

    def with_realism(self, k: float) -> "CellConfig":
        """This config with every within-session effect (drift, pass gain variability, silences) scaled by k
        (0 = all off: stationary fields, Poisson passes), the silence probability capped at 1; and the
        R042-calibrated knobs (active fraction, out-of-field rate) blended from their values before the
        calibration (synth.calibration)."""
        if not (np.isfinite(k) and k >= 0):
            raise ValueError(f"realism must be a finite number >= 0, got {k}")
        return replace(calibrated(self, k), drift_centre_m=k * self.drift_centre_m,
                       drift_rate_log_sd=k * self.drift_rate_log_sd,
                       pass_gain_cv=k * self.pass_gain_cv, pass_silence_prob=min(k * self.pass_silence_prob, 1.0))

    @property
    def nonstationary(self) -> bool:
        """Whether any within-session effect is on."""
        return max(self.drift_centre_m, self.drift_rate_log_sd, self.pass_gain_cv, self.pass_silence_prob) > 0


@dataclass(frozen=True)
class Setting:
    """Where and when the cells are recorded: `environment` (0 = the reference), `day` (0 = the reference day)
    and `seed`, the entropy of the remapping streams (environment K, day D draw from
    default_rng([*seed, stream, K, ...]), never from the cell stream, so environment 0, day 0 is untouched)."""

    environment: int = 0
    day: int = 0
    seed: tuple[int, ...] = (0,)

    def __post_init__(self) -> None:
        for name in ("environment", "day"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or value < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {value!r}")

    def rng(self, stream: int, *more: int) -> np.random.Generator:
        return np.random.default_rng([*self.seed, stream, self.environment, *more])


def spike_template(fs: float, trough_sd_s: float, ahp_delay_s: float) -> np.ndarray:
    """Unit-trough biphasic spike sampled at fs after an anti-alias low-pass (smooth roll-off at 0.45 fs).

    Returns (L,) with L = round((TEMPLATE_PRE_S + TEMPLATE_POST_S) * fs) + 1; the trough is at tap
    round(TEMPLATE_PRE_S * fs). Before band-limiting, the trough is -1 and the net area is zero.
    """
    over = 32
    pre = int(round(TEMPLATE_PRE_S * fs))
    length = pre + int(round(TEMPLATE_POST_S * fs)) + 1
    pad = 4 * length * over
    t = (np.arange(pad) - pad // 2) / (fs * over)
    ahp_sd = 2.5 * trough_sd_s
    w = -np.exp(-0.5 * (t / trough_sd_s) ** 2) + (trough_sd_s / ahp_sd) * np.exp(-0.5 * ((t - ahp_delay_s) / ahp_sd) ** 2)
    f = np.fft.rfftfreq(pad, 1.0 / (fs * over))
    spec = np.fft.rfft(np.fft.ifftshift(w)) / np.sqrt(1.0 + (f / (0.45 * fs)) ** 16)
    band = np.fft.fftshift(np.fft.irfft(spec, pad))
    centre = pad // 2
    taps = centre + (np.arange(length) - pre) * over
    return band[taps]


@dataclass
class Fields:
    """Place fields (F,): owner (a cell index, or a channel index for multi-unit fields), centre (F, 2) m,
    sigma m, peak_hz, direction (preferred travel direction, rad), off_gain (rate factor against it),
    precession (phase-precession range, rad)."""

    owner: np.ndarray
    centre: np.ndarray
    sigma: np.ndarray
    peak_hz: np.ndarray
    direction: np.ndarray
    off_gain: np.ndarray
    precession: np.ndarray

    def __len__(self) -> int:
        return len(self.owner)

    def tuning(self, f: np.ndarray, pos: np.ndarray, direction: np.ndarray,
               shift: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Rate factor in [0, 1] (Gaussian in distance x direction gain) and signed progress through the field
        (in sigmas along the preferred direction) for fields f at positions pos (..., 2) and directions; `shift`
        (m, shaped like f) moves each centre along its preferred direction (within-session drift)."""
        d = pos - self.centre[f]
        sigma = self.sigma[f]
        pref = self.direction[f]
        square = d[..., 0] ** 2 + d[..., 1] ** 2
        along = d[..., 0] * np.cos(pref) + d[..., 1] * np.sin(pref)
        if shift is not None:  # |d - shift x ahead|^2, with ahead the unit vector of the preferred direction
            square = square - 2 * shift * along + shift**2
            along = along - shift
        g = np.exp(-0.5 * square / sigma**2)
        off = self.off_gain[f]
        gain = off + (1 - off) * 0.5 * (1 + np.cos(direction - pref))
        return g * gain, along / sigma

    def where(self, keep: np.ndarray, other: "Fields") -> "Fields":
        """Field by field: this field where `keep` (F,) is true, else `other`'s (same length and owners)."""
        pick = {name: np.where(keep.reshape((-1,) + (1,) * (value.ndim - 1)), value, getattr(other, name))
                for name, value in self.__dict__.items()}
        return Fields(**pick)

    def subset(self, keep: np.ndarray) -> "Fields":
        """The fields where `keep` (F,) is true."""
        return Fields(**{name: value[keep] for name, value in self.__dict__.items()})

    def table(self, prefix: str) -> dict[str, np.ndarray]:
        return {
            f"{prefix}_owner": self.owner.astype(np.int32),
            f"{prefix}_centres": self.centre,
            f"{prefix}_sigma_m": self.sigma,
            f"{prefix}_peak_hz": self.peak_hz,
            f"{prefix}_direction": self.direction,
            f"{prefix}_off_gain": self.off_gain,
            f"{prefix}_precession_rad": self.precession,
        }


@dataclass
class FieldDynamics:
    """Within-session changes of F fields. On a grid of `step_s` (K points from t = 0): `shift` (F, K) m, a random
    walk of the centre along its preferred direction, and `log_rate` (F, K), a random walk of the log peak rate
    (less half its variance, so the mean rate stays put); per behaviour phase (a run leg or a pause, starting at
    `leg_start_s` (L,) s): `leg_gain` (F, L), a gamma gain of mean 1, 0 where the field is silent for that leg."""

    step_s: float
    shift: np.ndarray
    log_rate: np.ndarray
    leg_start_s: np.ndarray
    leg_gain: np.ndarray

    def drift(self, f: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(shift m, drift rate factor) of fields f at times t s (broadcast together), linear between grid points."""
        k = np.clip(t / self.step_s, 0.0, self.shift.shape[1] - 1.0)
        k0 = np.minimum(k.astype(np.int64), self.shift.shape[1] - 2)
        w = k - k0
        shift = self.shift[f, k0] * (1 - w) + self.shift[f, k0 + 1] * w
        log_rate = self.log_rate[f, k0] * (1 - w) + self.log_rate[f, k0 + 1] * w
        return shift, np.exp(log_rate)

    def leg(self, t: np.ndarray) -> np.ndarray:
        """Index of the behaviour phase (leg) at times t s."""
        return np.maximum(np.searchsorted(self.leg_start_s, t, side="right") - 1, 0)

    def at(self, f: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(shift m, rate factor: drift x leg gain) of fields f at times t s (broadcast together)."""
        shift, rate = self.drift(f, t)
        return shift, rate * self.leg_gain[f, self.leg(t)]

    def max_factor(self, t0: float, t1: float) -> np.ndarray:
        """(F,) the largest rate factor of each field within [t0, t1] s (a bound for thinning)."""
        k0 = min(int(t0 // self.step_s), self.shift.shape[1] - 1)
        k1 = min(int(np.ceil(t1 / self.step_s)), self.shift.shape[1] - 1)
        l0, l1 = (np.maximum(np.searchsorted(self.leg_start_s, [t0, t1], side="right") - 1, 0))
        return np.exp(self.log_rate[:, k0 : k1 + 1].max(axis=1)) * self.leg_gain[:, l0 : l1 + 1].max(axis=1)


def draw_dynamics(n_fields: int, duration_s: float, leg_start_s: np.ndarray, config: CellConfig,
                  rng: np.random.Generator, step_s: float = 10.0) -> FieldDynamics:
    """Drift walks (sized by `drift_centre_m`, `drift_rate_log_sd` at 25 min) and per-leg gains (`pass_gain_cv`,
    `pass_silence_prob`) of n_fields fields over a session of duration_s."""
    k = int(np.ceil(duration_s / step_s)) + 2
    scale = np.sqrt(step_s / _DRIFT_REFERENCE_S)
    steps = rng.standard_normal((2, n_fields, k - 1)) * scale
    walk = np.concatenate([np.zeros((2, n_fields, 1)), np.cumsum(steps, axis=2)], axis=2)
    variance = config.drift_rate_log_sd**2 * np.arange(k) * step_s / _DRIFT_REFERENCE_S
    cv = config.pass_gain_cv
    legs = (n_fields, len(leg_start_s))
    gain = rng.gamma(1.0 / cv**2, cv**2, legs) if cv > 0 else np.ones(legs)
    gain[rng.random(legs) < config.pass_silence_prob] = 0.0
    return FieldDynamics(step_s, config.drift_centre_m * walk[0], config.drift_rate_log_sd * walk[1] - 0.5 * variance,
                         np.asarray(leg_start_s, dtype=float), gain)


@dataclass
class Population:
    """All simulated cells. Per cell (P,): region index, channel (tetrode) index, kind, amplitude_uv, template
    (P, L) uV at fs, baseline_hz, and cortical tuning (r0_hz, gain, pref, kappa, other_gain; NaN where unused).
    `fields`: the place fields of the place cells (owner = cell). `mua_fields`: fields of the distant HPC cells
    summarised in each tetrode's multi-unit hum (owner = channel), `mua_norm` (C,) their mean summed rate while
    running, `mua_place_fraction` the share of hum power they carry at that mean."""

    region: np.ndarray
    channel: np.ndarray
    kind: np.ndarray
    amplitude_uv: np.ndarray
    template: np.ndarray
    template_pre: int
    baseline_hz: np.ndarray
    r0_hz: np.ndarray
    gain: np.ndarray
    pref: np.ndarray
    kappa: np.ndarray
    other_gain: np.ndarray
    fields: Fields
    mua_fields: Fields
    mua_norm: np.ndarray
    mua_place_fraction: float
    place_theta_depth: float
    place_rest_gain: float
    cortex_theta_depth: float
    dynamics: FieldDynamics | None = None
    mua_dynamics: FieldDynamics | None = None

    @property
    def n_cells(self) -> int:
        return len(self.kind)

    def truth_tables(self) -> dict[str, np.ndarray]:
        """Cell and field tables for Session.truth (free-length keys)."""
        out = {
            "cell_region": self.region.astype(np.int8),
            "cell_channel": self.channel.astype(np.int16),
            "cell_kind": self.kind.astype(np.int8),
            "cell_amplitude_uv": self.amplitude_uv,
            "cell_baseline_hz": self.baseline_hz,
            "cell_tuning_r0_hz": self.r0_hz,
            "cell_tuning_gain": self.gain,
            "cell_tuning_pref": self.pref,
            "cell_tuning_kappa": self.kappa,
            "cell_tuning_other_gain": self.other_gain,
        }
        out.update(self.fields.table("place"))
        out.update(self.mua_fields.table("mua_field"))
        return out

    def _field_rate_scale(self, run: np.ndarray) -> np.ndarray:
        return self.place_rest_gain + (1 - self.place_rest_gain) * run

    def mua_gain(self, state: dict[str, np.ndarray], n_channels: int, step: int, fs: float,
                 t0_s: float) -> np.ndarray:
        """(n, C) relative rate of each channel's multi-unit hum (1 on channels without distant place fields),
        evaluated every `step` samples and held in between; the chunk starts at t0_s s (samples at fs Hz), the
        time at which the distant fields' within-session dynamics are read."""
        n = len(state["speed"])
        out = np.ones((n, n_channels))
        if len(self.mua_fields) == 0:
            return out
        idx = np.arange(0, n, step)
        summed = self._mua_summed(state["pos"][idx], state["direction"][idx], state["speed"][idx], n_channels,
                                  None if self.mua_dynamics is None else t0_s + idx / fs)
        has = self.mua_norm > 0
        rel = np.ones_like(summed)
        rel[:, has] = (1 - self.mua_place_fraction) + self.mua_place_fraction * summed[:, has] / self.mua_norm[has]
        return rel[np.arange(n) // step]

    def _mua_summed(self, pos: np.ndarray, direction: np.ndarray, speed: np.ndarray, n_channels: int,
                    t: np.ndarray | None = None) -> np.ndarray:
        """(n, C) summed rate of each channel's distant fields; at times t (n,) s under their dynamics if given (the
        drift read at the middle of each of its grid steps, the leg gains sample by sample)."""
        if t is not None:
            dyn, f = self.mua_dynamics, np.arange(len(self.mua_fields))
            step = (t // dyn.step_s).astype(np.int64)
            out = np.empty((len(t), n_channels))
            ahead = np.stack([np.cos(self.mua_fields.direction), np.sin(self.mua_fields.direction)], axis=1)
            for k in np.unique(step):
                sel = step == k
                shift, rate = dyn.drift(f, np.full(len(f), (k + 0.5) * dyn.step_s))
                moved = replace(self.mua_fields, centre=self.mua_fields.centre + shift[:, None] * ahead,
                                peak_hz=self.mua_fields.peak_hz * rate)
                out[sel] = self._summed(moved, pos[sel], direction[sel], speed[sel], n_channels,
                                        dyn.leg_gain[:, dyn.leg(t[sel])].T)
            return out
        return self._summed(self.mua_fields, pos, direction, speed, n_channels)

    def _summed(self, fields: Fields, pos: np.ndarray, direction: np.ndarray, speed: np.ndarray, n_channels: int,
                gain: np.ndarray | float = 1.0) -> np.ndarray:
        f = np.arange(len(fields))
        tuning, _ = fields.tuning(f[None, :], pos[:, None, :], direction[:, None])
        rate = tuning * gain * fields.peak_hz[None, :] * self._field_rate_scale(np.minimum(speed / _RUN_SPEED, 1.0))[:, None]
        owner = np.zeros((len(f), n_channels))
        owner[f, fields.owner] = 1.0
        return rate @ owner

    def spikes(self, state: dict[str, np.ndarray], phase: np.ndarray, fs: float, rng: np.random.Generator,
               t0_s: float):
        """Spikes in one chunk of n samples starting at t0_s s. state: truth arrays of the chunk (pos, direction,
        speed, route); phase: (n, R) theta phase per region (rad). Returns (onset (S,) local sample of the
        template's first tap, cell (S,)); the trough is at onset + template_pre."""
        n = len(state["speed"])
        run = np.minimum(state["speed"] / _RUN_SPEED, 1.0)
        onsets, cells = [], []

        def thin(lam_max: np.ndarray, rate, owner: np.ndarray) -> None:
            counts = rng.poisson(lam_max * n / fs)
            comp = np.repeat(np.arange(len(lam_max)), counts)
            onset = rng.integers(0, n, size=len(comp))
            at = np.minimum(onset + self.template_pre, n - 1)
            keep = rng.random(len(comp)) * lam_max[comp] < rate(comp, at)
            onsets.append(onset[keep])
            cells.append(owner[comp[keep]])

        if len(self.fields):
            peak = self.fields.peak_hz * (1 + self.place_theta_depth)
            if self.dynamics is not None:
                peak = peak * self.dynamics.max_factor(t0_s, t0_s + n / fs)
            thin(peak, lambda f, i: self._place_rate(f, i, state, phase, run, t0_s + i / fs), self.fields.owner)
        thin(self.baseline_hz * 1.5, lambda c, i: self.baseline_hz[c] * (1 + 0.5 * np.cos(phase[i, self.region[c]] - np.pi)),
             np.arange(self.n_cells))
        cortex = np.flatnonzero(self.kind != PLACE)
        if len(cortex):
            peak = self.r0_hz[cortex] + self.gain[cortex]  # speed is capped at 1 m/s, tuning curves at 1
            thin(peak * (1 + self.cortex_theta_depth), lambda c, i: self._cortex_rate(cortex[c], i, state, phase, run),
                 cortex)
        onset = np.concatenate(onsets)
        cell = np.concatenate(cells)
        order = np.lexsort((cell, onset))
        return onset[order], cell[order]

    def _place_rate(self, f, i, state, phase, run, t):
        fields = self.fields
        shift, factor = (None, 1.0) if self.dynamics is None else self.dynamics.at(f, t)
        tuning, progress = fields.tuning(f, state["pos"][i], state["direction"][i], shift)
        u = np.clip(progress, -2.0, 2.0)
        prec = fields.precession[f]
        preferred_phase = np.pi + 0.5 * prec - prec * (u + 2.0) / 4.0
        r = run[i]
        mod = 1 + self.place_theta_depth * r * np.cos(phase[i, self.region[fields.owner[f]]] - preferred_phase)
        return fields.peak_hz[f] * factor * tuning * self._field_rate_scale(r) * mod

    def _cortex_rate(self, c, i, state, phase, run):
        kind = self.kind[c]
        speed_term = self.gain[c] * np.minimum(state["speed"][i], 1.0)
        dir_term = self.gain[c] * np.exp(self.kappa[c] * (np.cos(state["direction"][i] - self.pref[c]) - 1)) * run[i]
        route = state["route"][i]
        traj = np.where(route < 0, 0.0, np.where(route == self.pref[c], 1.0, self.other_gain[c]))
        traj_term = self.gain[c] * traj * run[i]
        tuned = np.select([kind == SPEED, kind == DIRECTION], [speed_term, dir_term], traj_term)
        mod = 1 + self.cortex_theta_depth * np.cos(phase[i, self.region[c]] - np.pi)
        return (self.r0_hz[c] + tuned) * mod

    def ripple_spikes(self, ripple_t: np.ndarray, ripple_dur: np.ndarray, ripple_participation: float,
                      spikes_mean: float, fs: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """HPC spikes locked to ripples (times s, durations s). Returns (trough sample (S,), cell (S,))."""
        hpc = np.flatnonzero(self.kind == PLACE)
        if len(hpc) == 0 or len(ripple_t) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        joins = rng.random((len(ripple_t), len(hpc))) < ripple_participation
        counts = rng.poisson(spikes_mean, size=joins.shape) * joins
        ev, cell = np.nonzero(counts)
        reps = counts[ev, cell]
        ev, cell = np.repeat(ev, reps), np.repeat(hpc[cell], reps)
        t = ripple_t[ev] + rng.standard_normal(len(ev)) * ripple_dur[ev] / 4
        sample = np.rint(t * fs).astype(np.int64)
        order = np.lexsort((cell, sample))
        return sample[order], cell[order]


def place_cell_spikes(truth: dict, fs: float) -> tuple[np.ndarray, np.ndarray, int]:
    """The place cells' spikes of a session's truth (`spike_sample`, `spike_cell`, `cell_kind`): (times (S,) s,
    place-cell index (S,) in 0..P-1, P)."""
    kind = np.asarray(truth["cell_kind"])
    cell = np.asarray(truth["spike_cell"])
    place = np.flatnonzero(kind == PLACE)
    index = np.full(len(kind), -1)
    index[place] = np.arange(len(place))
    sel = kind[cell] == PLACE
    return np.asarray(truth["spike_sample"])[sel] / fs, index[cell[sel]], len(place)


def _draw_cells(channel_regions: list[int], region_names: list[str], behaviour: Behaviour, config: CellConfig,
                rng: np.random.Generator, amplitude_scale: float) -> dict[str, np.ndarray]:
    """The cells of every channel, one array per property (region, channel, kind, amp, base, r0, gain, pref,
    kappa, other; NaN where a kind has no such property), drawn from rng channel by channel."""
    cells = {k: [] for k in ("region", "channel", "kind", "amp", "base", "r0", "gain", "pref", "kappa", "other")}
    for ch, reg in enumerate(channel_regions):
        hpc = region_names[reg] == "hpc"
        n = config.place_cells_per_tetrode if hpc else config.cortex_cells_per_tetrode
        if n == 0:
            continue
        cells["region"].append(np.full(n, reg))
        cells["channel"].append(np.full(n, ch))
        lo, hi = config.hpc_amplitude_uv if hpc else config.cortex_amplitude_uv
        cells["amp"].append(amplitude_scale * np.exp(rng.uniform(np.log(max(lo, 1e-3)), np.log(max(hi, 1e-3)), n)))
        if hpc:
            cells["kind"].append(np.full(n, PLACE))
            cells["base"].append(rng.uniform(*config.place_baseline_hz, n))
            for key in ("r0", "gain", "pref", "kappa", "other"):
                cells[key].append(np.full(n, np.nan))
            continue
        kind = np.array([SPEED, DIRECTION, TRAJECTORY])[np.arange(n) % 3]
        cells["kind"].append(kind)
        cells["base"].append(np.zeros(n))
        cells["r0"].append(rng.uniform(*config.cortex_base_hz, n))
        slope = rng.uniform(*config.speed_slope_hz_per_m_s, n)
        dpeak = rng.uniform(*config.direction_peak_hz, n)
        tpeak = rng.uniform(*config.trajectory_peak_hz, n)
        cells["gain"].append(np.select([kind == SPEED, kind == DIRECTION], [slope, dpeak], tpeak))
        cardinal = rng.integers(0, 4, n) * (np.pi / 2)
        goal = rng.integers(0, max(len(behaviour.layout.goals), 1), n).astype(float)
        cells["pref"].append(np.select([kind == DIRECTION, kind == TRAJECTORY], [cardinal, goal], np.nan))
        cells["kappa"].append(np.where(kind == DIRECTION, rng.uniform(*config.direction_kappa, n), np.nan))
        cells["other"].append(np.where(kind == TRAJECTORY, rng.uniform(*config.trajectory_other_gain, n), np.nan))
    cat = {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in cells.items()}
    return cat


def _normalise_mua(population: Population, behaviour: Behaviour, n_channels: int, has_fields: bool) -> None:
    """Set population.mua_norm: each tetrode's summed distant-field rate averaged over the session's running
    samples (10 Hz, in batches so that memory does not grow with the session length); left at 0 without them."""
    total, count = np.zeros(n_channels), 0
    starts = np.arange(0.0, behaviour.duration_s, 600.0) if has_fields else np.zeros(0)
    for start in starts:
        state = behaviour.state_at(np.arange(start, min(start + 600.0, behaviour.duration_s), 0.1))
        running = state["speed"] > _RUN_SPEED
        total += population._mua_summed(state["pos"][running], state["direction"][running],
                                        state["speed"][running], n_channels).sum(axis=0)
        count += int(running.sum())
    if count:
        population.mua_norm = total / count


def build_population(channel_regions: list[int], region_names: list[str], behaviour: Behaviour, config: CellConfig,
                     fs: float, rng: np.random.Generator, amplitude_scale: float = 1.0,
                     setting: Setting = Setting(), dynamics_rng: np.random.Generator | None = None) -> Population:
    """Cells for every channel: place cells on 'hpc' channels, cortical cells on the others, with their fields in
    `setting`'s environment and day (the cells themselves come from `rng` alone); only a share
    `place_active_fraction` of the place cells keeps fields there (drawn per environment from `setting`'s own
    activity stream, so a fraction of 1 draws nothing). If `config.nonstationary`, the fields (resolved and
    distant) get within-session dynamics drawn from `dynamics_rng` (required then)."""
    maze = behaviour.maze
    cat = _draw_cells(channel_regions, region_names, behaviour, config, rng, amplitude_scale)
    n_cells = len(cat["kind"])
    trough = rng.uniform(*config.trough_sd_ms, n_cells) * 1e-3
    delay = rng.uniform(*config.ahp_delay_ms, n_cells) * 1e-3
    pre = int(round(TEMPLATE_PRE_S * fs))
    templates = np.array([spike_template(fs, a, b) for a, b in zip(trough, delay)]).reshape(n_cells, -1)
    hpc_channels = np.array([ch for ch, reg in enumerate(channel_regions) if region_names[reg] == "hpc"], dtype=np.int64)
    owners = ((np.flatnonzero(cat["kind"] == PLACE), config.place_second_field_prob),
              (np.repeat(hpc_channels, config.mua_fields_per_tetrode), 0.0))

    def draw(g: np.random.Generator) -> list[Fields]:  # fields of the resolved cells, then of the hum's distant cells
        return [_place_fields(maze, behaviour, owner, config, second, g) for owner, second in owners]

    layers = draw(rng)
    if setting.environment:
        g = setting.rng(_ENVIRONMENT)
        direction = cat["kind"] == DIRECTION
        cat["pref"][direction] = np.mod(cat["pref"][direction] + g.uniform(0.0, 2 * np.pi), 2 * np.pi)
        layers = draw(g)
    fields, mua_fields = _on_day(layers, maze, behaviour, config, setting)
    if config.place_active_fraction < 1:  # silent place cells of this environment (its own stream)
        place = np.flatnonzero(cat["kind"] == PLACE)
        active = np.zeros(n_cells, dtype=bool)
        active[place] = setting.rng(_ACTIVITY).random(len(place)) < config.place_active_fraction
        fields = fields.subset(active[fields.owner])
    population = Population(
        region=cat["region"].astype(np.int64),
        channel=cat["channel"].astype(np.int64),
        kind=cat["kind"].astype(np.int64),
        amplitude_uv=cat["amp"],
        template=templates * cat["amp"][:, None],
        template_pre=pre,
        baseline_hz=cat["base"],
        r0_hz=cat["r0"],
        gain=cat["gain"],
        pref=cat["pref"],
        kappa=cat["kappa"],
        other_gain=cat["other"],
        fields=fields,
        mua_fields=mua_fields,
        mua_norm=np.zeros(len(channel_regions)),
        mua_place_fraction=config.mua_place_fraction,
        place_theta_depth=config.place_theta_depth,
        place_rest_gain=config.place_rest_gain,
        cortex_theta_depth=config.cortex_theta_depth,
    )
    _normalise_mua(population, behaviour, len(channel_regions), len(mua_fields) > 0)
    if config.nonstationary:
        if dynamics_rng is None:
            raise ValueError("build_population needs dynamics_rng when the config's within-session effects are on")
        legs = behaviour.phase_start_s
        population.dynamics = draw_dynamics(len(fields), behaviour.duration_s, legs, config, dynamics_rng)
        population.mua_dynamics = draw_dynamics(len(mua_fields), behaviour.duration_s, legs, config, dynamics_rng)
    return population


def _on_day(layers: list[Fields], maze: Maze, behaviour: Behaviour, config: CellConfig,
            setting: Setting) -> list[Fields]:
    """The reference day's fields as they are on `setting.day`: drifted once per day since day 0, then each kept
    with probability `day_keep_fraction` or replaced by a fresh field of the same owner drawn for that day."""
    if setting.day == 0:
        return layers
    for day in range(1, setting.day + 1):
        g = setting.rng(_DRIFT, day)
        layers = [_drifted(fields, maze, config, g) for fields in layers]
    g = setting.rng(_DAY, setting.day)
    out = []
    for fields in layers:
        fresh = _place_fields(maze, behaviour, fields.owner, config, 0.0, g)
        out.append(fields.where(g.random(len(fields)) < config.day_keep_fraction, fresh))
    return out


def _drifted(fields: Fields, maze: Maze, config: CellConfig, rng: np.random.Generator) -> Fields:
    """The fields one day later: each centre steps N(0, day_drift_m) along its preferred direction and is projected
    back onto the skeleton; each log peak rate steps N(0, day_rate_log_sd), kept within place_peak_hz."""
    n = len(fields)
    ahead = np.stack([np.cos(fields.direction), np.sin(fields.direction)], axis=1).reshape(n, 2)
    centre = maze.project(fields.centre + rng.normal(0.0, config.day_drift_m, (n, 1)) * ahead).xy
    peak = np.clip(fields.peak_hz * np.exp(rng.normal(0.0, config.day_rate_log_sd, n)), *config.place_peak_hz)
    return replace(fields, centre=centre, peak_hz=peak)


def _place_fields(maze: Maze, behaviour: Behaviour, owner: np.ndarray, config: CellConfig, second_field_prob: float,
                 rng: np.random.Generator) -> Fields:
    """One field per owner (a second with probability `second_field_prob`), centres uniform by length over the
    directed edges the rat runs, preferred direction along the run."""
    owner = np.repeat(owner, 1 + (rng.random(len(owner)) < second_field_prob))
    pairs = np.unique(np.stack([behaviour.seg_edge, behaviour.seg_forward.astype(np.int64)], axis=1), axis=0)
    lengths = maze.edge_lengths[pairs[:, 0]]
    pick = rng.choice(len(pairs), size=len(owner), p=lengths / lengths.sum())
    edge, forward = pairs[pick, 0], pairs[pick, 1].astype(bool)
    offset = rng.random(len(owner)) * maze.edge_lengths[edge]
    centre = maze.point_at(edge, offset).reshape(-1, 2)
    vec = maze.nodes[maze.edges[edge, 1]] - maze.nodes[maze.edges[edge, 0]]
    heading = np.arctan2(vec[:, 1], vec[:, 0]) + np.where(forward, 0.0, np.pi)
    return Fields(
        owner=owner,
        centre=centre,
        sigma=rng.uniform(*config.place_sigma_m, len(owner)),
        peak_hz=rng.uniform(*config.place_peak_hz, len(owner)),
        direction=np.mod(heading, 2 * np.pi),
        off_gain=rng.uniform(*config.place_off_direction_gain, len(owner)),
        precession=rng.uniform(*config.place_precession_rad, len(owner)),
    )
