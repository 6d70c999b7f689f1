"""LFP of every tetrode, in microvolts, built in consecutive time chunks with carried state.

Per region (parameters in `RegionRhythms`), summed per channel:

* theta: phase integrated from an instantaneous frequency that rises with running speed (plus a slow random
  jitter), amplitude rising with speed; a second harmonic makes the wave asymmetric. With realism > 0 the
  speed map scatters as in real rats: the intercept and slope wander slowly (lap to lap), a cycle-scale jitter
  is added and the running amplitude has a slow log-normal scatter (`LfpConfig.with_realism`). PFC and PC carry
  the same theta, weaker and lagging HPC by `theta_lag_rad`. Each channel has its own gain and a small phase
  offset.
* gamma: slow (30-50 Hz) and fast (60-100 Hz) band-limited noise whose amplitude is nested in the local theta
  phase (peaks at `gamma_*_phase_rad`) and weaker at rest.
* sharp-wave ripples (HPC): events 150-250 Hz, 30-100 ms, Poisson in time but only during pauses (after the
  rat has settled), with a slow sharp-wave deflection and a multi-unit burst; place cells fire in them.
* aperiodic 1/f^chi background: white noise through the fractional leaky integrator (1 - r z^-1)^(-chi/2)
  (flat below `aperiodic_knee_hz`, exactly 1/f^chi well above it), partly shared by the channels of a region,
  larger at rest than while running; plus white amplifier noise.
* spikes: each spike of the cells in `cells.Population` adds its band-limited waveform to its tetrode; a
  multi-unit hum (Gaussian noise shaped by a spike waveform, the many-distant-cells limit of Poisson spiking)
  adds the rest of the local firing, modulated by running, theta phase, ripples and, on HPC, by the summed
  rate of distant place fields.
* optional mains (50 or 60 Hz plus a third harmonic).

Finally a zero-phase Butterworth band-pass (`bandpass_hz`, default 0.5-475 Hz, forward-backward so twice the
order) filters each chunk with `filter_pad_s` of real neighbouring signal on both sides (`ZeroPhaseStream`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.signal import butter, lfilter, oaconvolve, sosfilt, sosfiltfilt

from .cells import Population, spike_template


@dataclass(frozen=True)
class RegionRhythms:
    """Rhythm amplitudes of one region (uV unless stated)."""

    theta_rest_uv: float  #: theta amplitude (peak of the fundamental) when still
    theta_run_uv: float  #: extra theta amplitude, reached smoothly as speed rises (tanh(v / theta_speed_scale))
    theta_lag_rad: float  #: phase lag behind HPC theta
    gamma_slow_uv: float  #: RMS of slow gamma at mean theta modulation while running
    gamma_fast_uv: float  #: RMS of fast gamma
    ripple_uv: float  #: median ripple peak amplitude (0 = no ripples in this region)
    sharp_wave_uv: float  #: sharp-wave deflection accompanying each ripple
    aperiodic_psd_10hz: float  #: one-sided PSD of the 1/f^chi background at 10 Hz (uV^2/Hz)
    common_fraction: float  #: fraction of the background power shared by all channels of the region
    mua_rms_uv: float  #: RMS of the multi-unit hum while running (at mean place-field drive)


DEFAULT_REGIONS = {
    "hpc": RegionRhythms(30.0, 200.0, 0.0, 14.0, 8.0, 80.0, 60.0, 100.0, 0.6, 10.0),
    "pfc": RegionRhythms(8.0, 40.0, 0.7, 10.0, 6.0, 0.0, 0.0, 100.0, 0.6, 3.0),
    "pc": RegionRhythms(10.0, 50.0, 0.4, 10.0, 6.0, 0.0, 0.0, 100.0, 0.6, 3.0),
}


@dataclass(frozen=True)
class LfpConfig:
    """LFP synthesis parameters. Units: Hz, s, m/s, rad, uV."""

    regions: dict = field(default_factory=lambda: dict(DEFAULT_REGIONS))  #: region name -> RegionRhythms
    theta_rest_hz: float = 6.0  #: theta frequency when still
    theta_hz_per_m_s: float = 5.0  #: frequency rise per m/s of running speed
    theta_max_hz: float = 10.0
    theta_jitter_hz: float = 0.25  #: s.d. of the slow random frequency jitter
    theta_jitter_coherence_s: float = 0.3
    theta_speed_scale_m_s: float = 0.3  #: amplitude rises as tanh(speed / this)
    theta_amp_jitter: float = 0.3  #: relative s.d. of the slow amplitude fluctuation
    theta_amp_coherence_s: float = 1.0
    theta_harmonic: float = 0.2  #: second-harmonic amplitude relative to the fundamental
    theta_harmonic_phase_rad: float = -0.6  #: phase of the second harmonic (skews the wave)
    gamma_slow_band_hz: tuple[float, float] = (30.0, 50.0)
    gamma_fast_band_hz: tuple[float, float] = (60.0, 100.0)
    gamma_theta_depth: float = 0.8  #: depth of theta-phase modulation of gamma amplitude
    gamma_slow_phase_rad: float = np.pi  #: theta phase (0 = peak) of maximal slow gamma
    gamma_fast_phase_rad: float = 0.0
    gamma_rest_gain: float = 0.5  #: gamma amplitude at rest relative to running
    ripple_rate_hz: float = 0.8  #: ripple rate during pauses (events / s)
    ripple_band_hz: tuple[float, float] = (150.0, 250.0)
    ripple_duration_s: tuple[float, float] = (0.03, 0.1)
    ripple_settle_s: float = 0.5  #: no ripples in the first part of a pause
    ripple_min_gap_s: float = 0.15
    sharp_wave_sd_s: float = 0.02
    ripple_mua_gain: float = 3.0  #: multi-unit rate increase at the ripple peak (relative)
    aperiodic_exponent: float = 2.0  #: chi of the 1/f^chi background
    aperiodic_knee_hz: float = 0.5
    aperiodic_run_gain: float = 0.5  #: background amplitude while running relative to rest (irregular activity at rest)
    amplifier_noise_uv: float = 2.0  #: white noise of the recording amplifier (uV RMS at fs)
    mua_theta_depth: float = 0.3
    mua_rest_gain: float = 0.6  #: multi-unit power at rest relative to running
    channel_gain_range: tuple[float, float] = (0.8, 1.2)
    channel_phase_sd_rad: float = 0.1
    ripple_channel_gain_range: tuple[float, float] = (0.5, 1.5)
    mains_uv: float = 15.0  #: mains amplitude when enabled
    bandpass_hz: tuple[float, float] = (0.5, 475.0)
    bandpass_order: int = 3
    filter_pad_s: float = 10.0  #: real signal on each side of a chunk for the zero-phase filter (s)
    # Theta-speed scatter (values at realism 1; `with_realism(k)` multiplies the four s.d. by k, 0 = off). Real
    # speed-frequency and speed-power relations are loose: within single trials the frequency-speed correlation
    # can even change sign (Slawinska & Kasicki 1998 Brain Res 796:327), much of the variance follows
    # acceleration rather than speed (Long et al. 2014 PLoS ONE 9:e97987; Kropff et al. 2021 Neuron 109:1029),
    # and the speed slope differs between sessions and animals (Jeewajee et al. 2008 Hippocampus 18:340). The
    # defaults bring r(speed, theta frequency over 1-s running windows) from ~0.9 at realism 0 to ~0.5 (0.25 at
    # realism 2) at the running speeds of realism 0, and r(speed, log theta power) from ~0.6 to ~0.45; at the
    # twice as spread R042-calibrated speeds of realism >= 1 (synth.calibration) the same scatter about the speed
    # relation (s.d. ~0.4 Hz at realism 1) leaves r at ~0.85 (0.7 at realism 2).
    theta_intercept_sd_hz: float = 0.3  #: s.d. of the slow wander of the theta intercept (Hz)
    theta_slope_log_sd: float = 0.3  #: s.d. of the slow log-normal factor on theta_hz_per_m_s
    theta_power_log_sd: float = 0.4  #: s.d. of the slow log-normal factor on the running theta amplitude
    theta_slow_coherence_s: float = 20.0  #: time constant of those three (about one lap or trial)
    theta_cycle_jitter_hz: float = 0.4  #: s.d. of an extra cycle-scale frequency jitter (cycle CV ~5-10 %)
    theta_cycle_coherence_s: float = 0.15  #: its time constant (about one theta cycle)

    def __post_init__(self) -> None:
        for name, r in self.regions.items():
            if not isinstance(r, RegionRhythms):
                raise ValueError(f"LfpConfig.regions['{name}'] must be a RegionRhythms")
        if not 0 < self.aperiodic_exponent <= 4:
            raise ValueError(f"aperiodic_exponent must lie in (0, 4], got {self.aperiodic_exponent}")
        lo, hi = self.bandpass_hz
        if not 0 < lo < hi:
            raise ValueError(f"bandpass_hz must be (low, high) with 0 < low < high, got {self.bandpass_hz}")
        for name in _SCATTER_KNOBS:
            if not getattr(self, name) >= 0:
                raise ValueError(f"LfpConfig.{name} must be >= 0, got {getattr(self, name)}")

    def with_realism(self, k: float) -> "LfpConfig":
        """This config with every theta-scatter s.d. multiplied by k (k = 0: the speed map of realism 0)."""
        return replace(self, **{name: getattr(self, name) * k for name in _SCATTER_KNOBS})

    @property
    def theta_scatter(self) -> bool:
        """Whether any theta-scatter knob is on (then `LfpSynth.theta` needs its own random stream)."""
        return any(getattr(self, name) > 0 for name in _SCATTER_KNOBS)


_SCATTER_KNOBS = ("theta_intercept_sd_hz", "theta_slope_log_sd", "theta_power_log_sd", "theta_cycle_jitter_hz")


@dataclass
class Ripples:
    """Ripple events (R,): peak time t_s, duration_s, freq_hz, relative amplitude amp (log-uniform 0.6-1.6,
    multiplied per channel by its region's ripple_uv / sharp_wave_uv and a channel gain), carrier phase rad."""

    t_s: np.ndarray
    duration_s: np.ndarray
    freq_hz: np.ndarray
    amp: np.ndarray
    phase: np.ndarray

    def truth_tables(self) -> dict[str, np.ndarray]:
        return {"ripple_t_s": self.t_s, "ripple_duration_s": self.duration_s, "ripple_freq_hz": self.freq_hz,
                "ripple_amp_rel": self.amp}


def draw_ripples(pauses: np.ndarray, config: LfpConfig, rng: np.random.Generator) -> Ripples:
    """Poisson ripple events inside pauses ((Q, 2) start/end s), at least `ripple_min_gap_s` apart."""
    a = pauses[:, 0] + config.ripple_settle_s
    b = pauses[:, 1] - config.ripple_duration_s[1]
    span = np.maximum(b - a, 0.0)
    counts = rng.poisson(config.ripple_rate_hz * span)
    which = np.repeat(np.arange(len(pauses)), counts)
    t = np.sort(a[which] + rng.random(len(which)) * span[which])
    keep = np.concatenate([[True], np.diff(t) >= config.ripple_min_gap_s]) if len(t) else np.zeros(0, bool)
    t = t[keep]
    n = len(t)
    return Ripples(
        t_s=t,
        duration_s=rng.uniform(*config.ripple_duration_s, n),
        freq_hz=rng.uniform(*config.ripple_band_hz, n),
        amp=np.exp(rng.uniform(np.log(0.6), np.log(1.6), n)),
        phase=rng.uniform(0, 2 * np.pi, n),
    )


def aperiodic_kernel(exponent: float, knee_hz: float, fs: float) -> np.ndarray:
    """FIR taps of (1 - r z^-1)^(-exponent / 2), r = exp(-2 pi knee / fs), truncated where the tail is negligible."""
    r = np.exp(-2 * np.pi * knee_hz / fs)
    a = exponent / 2
    k = np.arange(1, int(np.ceil(10.0 / (1.0 - r))))
    return np.concatenate([[1.0], np.cumprod((k - 1 + a) / k * r)])


def aperiodic_psd(exponent: float, knee_hz: float, fs: float, f: np.ndarray) -> np.ndarray:
    """One-sided PSD (per unit white-noise variance) of the aperiodic filter at frequencies f (Hz)."""
    r = np.exp(-2 * np.pi * knee_hz / fs)
    w = 2 * np.pi * np.asarray(f) / fs
    return (2.0 / fs) * np.abs(1 - r * np.exp(-1j * w)) ** (-exponent)


def _ou_block(rng: np.random.Generator, n: int, rho: float, zi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """n samples of unit-variance AR(1) processes with coefficient rho, one per entry of zi[0] (shape (1,) or
    (1, m)), continuing from state zi."""
    return lfilter([np.sqrt(1 - rho**2)], [1.0, -rho], rng.standard_normal((n,) + zi.shape[1:]), axis=0, zi=zi)


class ZeroPhaseStream:
    """Forward-backward (zero-phase) SOS filtering of consecutive (n, C) blocks.

    Each block is filtered together with `pad` samples of the real signal before and after it, so the output
    matches filtering the whole session at once up to the decay of the filter's impulse response over `pad`.
    `push` returns the previous block, filtered (None for the first call); `flush` returns the last one.
    """

    def __init__(self, sos: np.ndarray, pad: int):
        self.sos, self.pad = sos, pad
        self._past: np.ndarray | None = None
        self._pending: np.ndarray | None = None

    def push(self, block: np.ndarray) -> np.ndarray | None:
        out = None
        if self._pending is not None:
            out = self._filter(self._pending, block[: self.pad])
            ctx = self._pending if self._past is None else np.concatenate([self._past, self._pending])
            self._past = ctx[-self.pad :]
        self._pending = block
        return out

    def flush(self) -> np.ndarray | None:
        out = None if self._pending is None else self._filter(self._pending, None)
        self._past = self._pending = None
        return out

    def _filter(self, block: np.ndarray, future: np.ndarray | None) -> np.ndarray:
        parts = [p for p in (self._past, block, future) if p is not None]
        y = sosfiltfilt(self.sos, np.concatenate(parts), axis=0)
        start = 0 if self._past is None else len(self._past)
        return y[start : start + len(block)]


class LfpSynth:
    """Renders raw (unfiltered) LFP chunk by chunk; call `theta` then `render` for consecutive chunks."""

    def __init__(self, config: LfpConfig, channel_regions: list[int], region_names: list[str], fs: float,
                 population: Population, ripples: Ripples, mains_hz: float, background_scale: float,
                 spike_scale: float, rng: np.random.Generator):
        """background_scale multiplies the 1/f background and amplifier noise, spike_scale the multi-unit hum
        (resolved spikes come scaled in `population`)."""
        missing = [r for r in region_names if r not in config.regions]
        if missing:
            raise ValueError(f"LfpConfig.regions has no rhythm parameters for region(s) {missing}")
        self.cfg, self.fs = config, fs
        self.region_names = region_names
        self.ch_region = np.asarray(channel_regions, dtype=np.int64)
        self.rhythms = [config.regions[r] for r in region_names]
        n_ch, n_reg = len(self.ch_region), len(region_names)
        self.population, self.ripples, self.mains_hz = population, ripples, mains_hz
        self.gain = rng.uniform(*config.channel_gain_range, n_ch)
        self.phase_offset = config.channel_phase_sd_rad * rng.standard_normal(n_ch)
        ripple_gain = rng.uniform(*config.ripple_channel_gain_range, n_ch)
        self.ripple_gain = ripple_gain * np.array([self.rhythms[r].ripple_uv for r in self.ch_region])
        self.sharp_gain = ripple_gain * np.array([self.rhythms[r].sharp_wave_uv for r in self.ch_region])
        self.mains_gain = rng.uniform(0.5, 1.5, n_ch)
        self.mains_phase = rng.uniform(0, 2 * np.pi)
        self.lag = np.array([r.theta_lag_rad for r in self.rhythms])
        # aperiodic: columns 0..R-1 are the regions' common parts, R.. the channels' own parts
        self.kernel = aperiodic_kernel(config.aperiodic_exponent, config.aperiodic_knee_hz, fs)
        unit10 = np.sqrt(aperiodic_psd(config.aperiodic_exponent, config.aperiodic_knee_hz, fs, 10.0))
        amp = np.array([np.sqrt(r.aperiodic_psd_10hz) * background_scale / unit10 for r in self.rhythms])
        common = np.array([r.common_fraction for r in self.rhythms])
        self.ap_common = amp * np.sqrt(common)
        self.ap_private = (amp * np.sqrt(1 - common))[self.ch_region]
        self._ap_hist = np.zeros((len(self.kernel) - 1, n_reg + n_ch))
        # gamma: per region, slow and fast band-limited noise
        self._gamma_sos, self._gamma_zi, self._gamma_norm = [], [], []
        for band in (config.gamma_slow_band_hz, config.gamma_fast_band_hz):
            sos = butter(4, band, btype="bandpass", fs=fs, output="sos")
            self._gamma_sos.append(sos)
            self._gamma_zi.append(np.zeros((sos.shape[0], 2, n_reg)))
            self._gamma_norm.append(1.0 / np.sqrt(2.0 * (band[1] - band[0]) / fs))
        self.gamma_amp = np.array([[r.gamma_slow_uv, r.gamma_fast_uv] for r in self.rhythms])
        # multi-unit hum: white noise shaped by an average spike waveform (unit energy)
        mua = spike_template(fs, 0.16e-3, 0.45e-3)
        self.mua_kernel = mua / np.linalg.norm(mua)
        self.mua_rms = spike_scale * np.array([r.mua_rms_uv for r in self.rhythms])[self.ch_region]
        self.background_scale = background_scale
        self._mua_zi = np.zeros((len(mua) - 1, n_ch))
        self._spike_carry = np.zeros((population.template.shape[1] - 1, n_ch))
        # theta state
        self._theta_phase = rng.uniform(0, 2 * np.pi)
        self._theta_rho = np.exp(-1.0 / (fs * config.theta_jitter_coherence_s))
        self._amp_rho = np.exp(-1.0 / (fs * config.theta_amp_coherence_s))
        self._jit_zi = np.array([self._theta_rho * rng.standard_normal()])
        self._amp_zi = np.array([self._amp_rho * rng.standard_normal()])
        self._slow_rho = np.exp(-1.0 / (fs * config.theta_slow_coherence_s))
        self._cycle_rho = np.exp(-1.0 / (fs * config.theta_cycle_coherence_s))
        self._slow_zi: np.ndarray | None = None  # scatter states, drawn from the scatter stream on first use
        self._cycle_zi: np.ndarray | None = None

    @property
    def n_channels(self) -> int:
        return len(self.ch_region)

    def theta(self, speed: np.ndarray, rng: np.random.Generator,
              scatter_rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
        """HPC theta phase (n,) rad (0 = peak) and the speed-driven amplitude factor (n,) (in [0, 1) without
        scatter) with its slow fluctuation, for the next chunk given its true speed (n,) m/s. scatter_rng (its own
        stream, one per chunk) is required when `config.theta_scatter` is on and unused otherwise."""
        cfg, n = self.cfg, len(speed)
        jitter, self._jit_zi = _ou_block(rng, n, self._theta_rho, self._jit_zi)
        intercept, slope = cfg.theta_rest_hz, cfg.theta_hz_per_m_s
        if cfg.theta_scatter:
            if scatter_rng is None:
                raise ValueError("LfpSynth.theta needs scatter_rng when the theta-scatter knobs are on")
            slow, cycle = self._scatter(n, scatter_rng)
            intercept = intercept + cfg.theta_intercept_sd_hz * slow[:, 0] + cfg.theta_cycle_jitter_hz * cycle
            slope = slope * np.exp(cfg.theta_slope_log_sd * slow[:, 1] - 0.5 * cfg.theta_slope_log_sd**2)
        freq = np.clip(intercept + slope * speed + cfg.theta_jitter_hz * jitter,
                       0.5 * cfg.theta_rest_hz, cfg.theta_max_hz)
        phase = self._theta_phase + 2 * np.pi * np.cumsum(freq) / self.fs
        self._theta_phase = float(np.mod(phase[-1], 2 * np.pi))
        fluct, self._amp_zi = _ou_block(rng, n, self._amp_rho, self._amp_zi)
        drive = np.tanh(speed / cfg.theta_speed_scale_m_s) * np.maximum(1 + cfg.theta_amp_jitter * fluct, 0.0)
        if cfg.theta_scatter:
            drive = drive * np.exp(cfg.theta_power_log_sd * slow[:, 2] - 0.5 * cfg.theta_power_log_sd**2)
        return phase, drive

    def _scatter(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Unit-variance slow (n, 3: intercept, log slope, log power) and cycle-scale (n,) AR(1) noise."""
        if self._slow_zi is None:
            self._slow_zi = self._slow_rho * rng.standard_normal((1, 3))
            self._cycle_zi = self._cycle_rho * rng.standard_normal(1)
        slow, self._slow_zi = _ou_block(rng, n, self._slow_rho, self._slow_zi)
        cycle, self._cycle_zi = _ou_block(rng, n, self._cycle_rho, self._cycle_zi)
        return slow, cycle

    def region_phase(self, phase: np.ndarray) -> np.ndarray:
        """(n, R) theta phase of each region from the HPC phase (n,)."""
        return phase[:, None] - self.lag[None, :]

    def render(self, start: int, speed: np.ndarray, phase: np.ndarray, drive: np.ndarray, spike_onset: np.ndarray,
               spike_cell: np.ndarray, mua_gain: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Raw LFP (n, C) uV for samples [start, start + n): spikes given by local template onset and cell,
        mua_gain (n, C) the relative rate of each channel's multi-unit hum (see Population.mua_gain)."""
        cfg, fs, n = self.cfg, self.fs, len(speed)
        reg = self.ch_region
        run = np.minimum(speed / 0.05, 1.0)
        ch_phase = self.region_phase(phase)[:, reg] + self.phase_offset[None, :]
        rest_amp = np.array([r.theta_rest_uv for r in self.rhythms])[reg]
        run_amp = np.array([r.theta_run_uv for r in self.rhythms])[reg]
        theta_amp = (rest_amp[None, :] + run_amp[None, :] * drive[:, None]) * self.gain[None, :]
        out = theta_amp * (np.cos(ch_phase) + cfg.theta_harmonic * np.cos(2 * ch_phase + cfg.theta_harmonic_phase_rad))
        out += self._aperiodic(n, rng) * (1 - (1 - cfg.aperiodic_run_gain) * run)[:, None]
        out += cfg.amplifier_noise_uv * self.background_scale * rng.standard_normal((n, self.n_channels))
        out += self._gamma(n, self.region_phase(phase), run, rng)
        ripple, sharp, envelope = self._ripples(start, n)
        out += ripple[:, None] * self.ripple_gain[None, :] + sharp[:, None] * self.sharp_gain[None, :]
        out += self._mua(n, self.region_phase(phase), run, envelope, mua_gain, rng)
        out += self._spikes(n, spike_onset, spike_cell)
        if self.mains_hz > 0:
            t = (start + np.arange(n)) / fs
            wave = np.sin(2 * np.pi * self.mains_hz * t + self.mains_phase) + 0.3 * np.sin(
                2 * np.pi * 3 * self.mains_hz * t + 2 * self.mains_phase)
            drift = 1 + 0.1 * np.sin(2 * np.pi * t / 60.0)
            out += cfg.mains_uv * (wave * drift)[:, None] * self.mains_gain[None, :]
        return out

    def _aperiodic(self, n: int, rng: np.random.Generator) -> np.ndarray:
        n_reg = len(self.region_names)
        white = rng.standard_normal((n, self._ap_hist.shape[1]))
        x = np.concatenate([self._ap_hist, white])
        self._ap_hist = x[-self._ap_hist.shape[0] :]
        y = oaconvolve(x, self.kernel[:, None], mode="valid", axes=0)
        return y[:, :n_reg][:, self.ch_region] * self.ap_common[self.ch_region] + y[:, n_reg:] * self.ap_private

    def _gamma(self, n: int, reg_phase: np.ndarray, run: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        cfg = self.cfg
        state = cfg.gamma_rest_gain + (1 - cfg.gamma_rest_gain) * run
        total = np.zeros((n, len(self.region_names)))
        for b, pref in enumerate((cfg.gamma_slow_phase_rad, cfg.gamma_fast_phase_rad)):
            noise, self._gamma_zi[b] = sosfilt(self._gamma_sos[b], rng.standard_normal((n, len(self.region_names))),
                                               axis=0, zi=self._gamma_zi[b])
            envelope = (1 + cfg.gamma_theta_depth * np.cos(reg_phase - pref)) * state[:, None]
            total += noise * self._gamma_norm[b] * envelope * self.gamma_amp[None, :, b]
        return total[:, self.ch_region] * self.gain[None, :]

    def _ripples(self, start: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Relative ripple waveform, sharp-wave waveform and ripple envelope in [0, 1], each (n,)."""
        cfg, fs, rp = self.cfg, self.fs, self.ripples
        wave, sharp, env = np.zeros(n), np.zeros(n), np.zeros(n)
        half = int(np.ceil(max(cfg.ripple_duration_s[1] / 2, 3 * cfg.sharp_wave_sd_s) * fs))
        centre = np.rint(rp.t_s * fs).astype(np.int64)
        sel = np.flatnonzero((centre + half >= start) & (centre - half < start + n))
        if len(sel) == 0:
            return wave, sharp, env
        off = np.arange(-half, half + 1)
        idx = centre[sel, None] + off[None, :]
        tau = (idx / fs) - rp.t_s[sel, None]
        dur = rp.duration_s[sel, None]
        inside = np.abs(tau) < dur / 2
        e = np.where(inside, np.cos(np.pi * tau / dur) ** 2, 0.0)
        carrier = np.cos(2 * np.pi * rp.freq_hz[sel, None] * tau + rp.phase[sel, None])
        deflection = rp.amp[sel, None] * np.exp(-0.5 * (tau / cfg.sharp_wave_sd_s) ** 2)
        ok = (idx >= start) & (idx < start + n)
        at = idx[ok] - start
        wave += np.bincount(at, weights=(rp.amp[sel, None] * e * carrier)[ok], minlength=n)
        sharp += np.bincount(at, weights=deflection[ok], minlength=n)
        env += np.bincount(at, weights=e[ok], minlength=n)
        return wave, sharp, np.minimum(env, 1.0)

    def _mua(self, n: int, reg_phase: np.ndarray, run: np.ndarray, ripple_env: np.ndarray, gain: np.ndarray,
             rng: np.random.Generator) -> np.ndarray:
        cfg = self.cfg
        reg = self.ch_region
        state = cfg.mua_rest_gain + (1 - cfg.mua_rest_gain) * run
        rate = state[:, None] * (1 + cfg.mua_theta_depth * np.cos(reg_phase[:, reg] - np.pi))
        rate = rate * gain * (1 + cfg.ripple_mua_gain * ripple_env[:, None] * (self.ripple_gain > 0)[None, :])
        x = rng.standard_normal((n, len(reg))) * np.sqrt(rate) * self.mua_rms[None, :]
        y, self._mua_zi = lfilter(self.mua_kernel, [1.0], x, axis=0, zi=self._mua_zi)
        return y

    def _spikes(self, n: int, onset: np.ndarray, cell: np.ndarray) -> np.ndarray:
        tmpl = self.population.template
        n_ch, length = self.n_channels, tmpl.shape[1]
        rows = n + length - 1
        flat = (onset[:, None] + np.arange(length)[None, :]) * n_ch + self.population.channel[cell][:, None]
        buf = np.bincount(flat.ravel(), weights=tmpl[cell].ravel(), minlength=rows * n_ch).reshape(rows, n_ch)
        buf[: length - 1] += self._spike_carry
        self._spike_carry = buf[n:].copy()
        return buf[:n]


def bandpass_sos(config: LfpConfig, fs: float) -> np.ndarray:
    """Butterworth band-pass SOS of `bandpass_order` (applied forward and backward)."""
    lo, hi = config.bandpass_hz
    if hi >= fs / 2:
        raise ValueError(f"band-pass upper edge {hi} Hz must be below the Nyquist frequency {fs / 2} Hz; raise fs")
    return butter(config.bandpass_order, [lo, hi], btype="bandpass", fs=fs, output="sos")
