"""Compose behaviour, tracking, cells and LFP into a `Session`: `python -m synth.generate --out session.h5`.

`generate_session(GeneratorConfig(...))` builds the session in memory. Generation runs in chunks of
`chunk_s` seconds (`SessionPlan.blocks`), each carrying its filter and process states into the next, so a
writer that accepts row ranges can stream a session of any length at constant memory.

Random streams: every component draws from its own generator seeded by (seed, stream id[, chunk index]), so
the same seed, version and config give the same session bit for bit. The cells (who they are, their tuning and
their fields in environment 0 on day 0) come from (cells seed, cells stream), so sessions with different seeds
and one cells seed record the same cells, with the same fields once both have run every route of the task (fields
lie on the directed edges a session runs; a few trials suffice). Environment and day (cells.Setting) draw from
separate streams of the cells seed, which leaves environment 0, day 0 exactly as it was before they existed.

Per-sample arrays (Data/* except Timestamps, which is float64, and Truth/*) are float32 or integers.
Truth keys (all from the true path unless stated): per LFP sample `pos` (the head: at realism > 0 off the
skeleton line by up to the track half-width), `linear` and `edge` (the head's skeleton point), `direction`
(travel direction), `direction_class`, `speed`, `epoch`, `trial`, `route` (goal index of the current epoch, -1
outside; along a recorded path, `--trajectory`, these follow synth.recorded: epoch 0 pause, 3 running, 4 tracking
gap, trial -1), `theta_phase` (HPC theta phase, rad, 0 = peak); tables `trial_*` and `goal_nodes`, `home_node`
(behaviour.Behaviour.trial_table), `cell_*` and `place_*` (cells.Population.truth_tables), `spike_sample`
(trough sample) and `spike_cell` of every simulated spike, `ripple_*` (lfp.Ripples.truth_tables). With
electrode faults on (realism > 0): per LFP sample `electrode_flags` (N, C) uint8 bit mask (1 chewing artefact,
2 movement artefact, 4 clipped at the input range, 8 flat-line dropout; synth.electrode), and tables
`electrode_gain` (M, C) with `electrode_gain_t_s` (M,) (each channel's gain at 1 Hz, drift and impedance steps
included), `impedance_step_*` (t_s, channel, gain factor, offset_uv), `artefact_*` (start_s, duration_s, kind
1 / 2) and `dropout_*` (start_s, duration_s, channel).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Iterator

import numpy as np
from tqdm import tqdm

from brainslam_ti.runtime.atomic import Terminated, signals_as_exceptions
from brainslam_ti.recording.maze import Maze, MazeError
from brainslam_ti.decoders.spikes.ratemaps import window_pv_correlation
from brainslam_ti.recording.session import Session, SessionError, SessionWriter
from brainslam_ti.recording.trajectory_csv import read_trajectory_csv

from . import __version__
from .behaviour import BehaviourConfig, simulate_behaviour
from .cells import KIND_NAMES, CellConfig, Setting, build_population, place_cell_spikes
from .electrode import CHEWING, CLIPPED, MOVEMENT, ElectrodeConfig, ElectrodeFaults
from .lfp import LfpConfig, LfpSynth, ZeroPhaseStream, bandpass_sos, draw_ripples
from .recorded import recorded_behaviour
from .tracking import LabLabels, TrackingConfig, track

REGIONS = ("hpc", "pfc", "pc")
_STREAM_BEHAVIOUR, _STREAM_TRACKING, _STREAM_CELLS, _STREAM_RIPPLES, _STREAM_LFP, _STREAM_CHUNK = range(1, 7)
_STREAM_REMAP = 7  # of the cells seed: environments and days (cells.Setting)
_STREAM_THETA_SCATTER, _STREAM_ELECTRODE = 20, 21  # realism > 0 only ([seed, id, chunk] per chunk)
_STREAM_CELL_DYNAMICS = 22  # realism > 0 only: within-session drift and pass gains of the place fields


@dataclass(frozen=True)
class Difficulty:
    """What a difficulty level changes, as multipliers of the stage configs' values.

    cells_scale: resolved place cells per HPC tetrode and cortical cells per PFC/PC tetrode (rounded, at least
    1); spike_amplitude_scale: every resolved cell's spike amplitude and the multi-unit hum amplitude (the hum
    is the distant cells' spikes); background_scale: amplitude of the 1/f background and of the amplifier
    noise; tracking_noise_scale: head sway, LED measurement noise and dropout rate; realism: multiplier of every
    non-stationary effect (drift, rate variability, theta scatter, electrode faults, behavioural noise; each stage
    config documents its effects at 1): 0 = off (stationary and clean, the generator before these effects
    existed), 1 = the published ranges, 2 = doubled.
    """

    name: str
    cells_scale: float
    spike_amplitude_scale: float
    background_scale: float
    tracking_noise_scale: float
    realism: float


#: easy: 15 place cells per HPC tetrode, 9 cortical cells per PFC/PC tetrode, spikes and hum x1.5, background
#: x0.5, tracking noise x0.5. realistic (default, physiological ranges of rat CA1 and cortex, README 'The synthetic bench'): all x1 (10 place
#: cells and 40 distant fields in the hum per HPC tetrode, 6 cortical cells per PFC/PC tetrode, spikes 40-500 uV
#: HPC / 40-200 uV cortex, hum 10 uV RMS HPC, 1/f PSD 100 uV^2/Hz at 10 Hz at rest, sway 1.5 cm, LED noise
#: 4 mm, 0.1 dropout bursts/s). hard: 5 place / 3 cortical cells per tetrode, spikes and hum x0.5, background
#: x2, tracking noise x2. Non-stationary effects (realism): off at easy, x1 at realistic, x2 at hard.
DIFFICULTIES = {
    "easy": Difficulty("easy", 1.5, 1.5, 0.5, 0.5, 0.0),
    "realistic": Difficulty("realistic", 1.0, 1.0, 1.0, 1.0, 1.0),
    "hard": Difficulty("hard", 0.5, 0.5, 2.0, 2.0, 2.0),
}


@dataclass(frozen=True)
class GeneratorConfig:
    """One synthetic session. Defaults reproduce the paper's setting (25 min, 2 kHz, 8 HPC + 4 PFC + 4 PC
    tetrodes, the 1.3 x 1.7 m figure-8 maze).

    minutes: session length (min); seed: random seed; cells_seed: seed of the cells (None = seed); environment:
    environment index (0 = the reference; another one remaps the place fields globally); day: day in that
    environment (0 = the reference day; later days remap partially and drift); fs: LFP sample rate (Hz, >= 1000
    so that 475 Hz is below Nyquist); tetrodes: region -> tetrode count (regions 'hpc', 'pfc', 'pc'; one LFP
    channel each); difficulty: a key of DIFFICULTIES; maze: skeleton (None = Maze.default()); mains_hz: mains
    frequency (0 = none); chunk_s: generation chunk length (s); realism: multiplier of the non-stationary effects
    (None = the difficulty's; 0 reproduces sessions generated before those effects existed, bit for bit) and of
    the R042 calibration (synth.calibration: blended in up to 1);
    behaviour / tracking / cells / lfp / electrode: stage configs (lfp's theta scatter and electrode are given at
    realism 1 and scaled by `realism_value`); trajectory: a t, x, y CSV file (s, m) whose recorded path replaces
    the simulated behaviour (synth.recorded; None = simulate; minutes must not exceed the file's length).
    """

    minutes: float = 25.0
    seed: int = 0
    cells_seed: int | None = None
    environment: int = 0
    day: int = 0
    fs: float = 2000.0
    tetrodes: dict = field(default_factory=lambda: {"hpc": 8, "pfc": 4, "pc": 4})
    difficulty: str = "realistic"
    maze: Maze | None = None
    mains_hz: float = 0.0
    chunk_s: float = 60.0
    realism: float | None = None
    behaviour: BehaviourConfig = field(default_factory=BehaviourConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    cells: CellConfig = field(default_factory=CellConfig)
    lfp: LfpConfig = field(default_factory=LfpConfig)
    electrode: ElectrodeConfig = field(default_factory=ElectrodeConfig)
    trajectory: str | None = None

    def __post_init__(self) -> None:
        if not self.minutes > 0:
            raise ValueError(f"minutes must be positive, got {self.minutes}")
        if not self.fs >= 1000:
            raise ValueError(f"fs must be at least 1000 Hz (the LFP band reaches 475 Hz), got {self.fs}")
        if self.difficulty not in DIFFICULTIES:
            raise ValueError(f"difficulty must be one of {sorted(DIFFICULTIES)}, got '{self.difficulty}'")
        unknown = [r for r in self.tetrodes if r not in REGIONS]
        if unknown:
            raise ValueError(f"unknown region(s) {unknown} in tetrodes; use {list(REGIONS)}")
        counts = list(self.tetrodes.values())
        if any(not isinstance(c, (int, np.integer)) or c < 0 for c in counts) or sum(counts) < 1:
            raise ValueError(f"tetrode counts must be integers >= 0 with at least one tetrode, got {self.tetrodes}")
        if self.mains_hz < 0:
            raise ValueError(f"mains_hz must be >= 0 (0 = off), got {self.mains_hz}")
        if 3 * self.mains_hz >= self.fs / 2:
            raise ValueError(f"mains_hz {self.mains_hz:g}: its 3rd harmonic ({3 * self.mains_hz:g} Hz) must be below the "
                             f"Nyquist frequency fs / 2 = {self.fs / 2:g} Hz")
        if not self.chunk_s >= self.lfp.filter_pad_s:
            raise ValueError(f"chunk_s ({self.chunk_s}) must be at least lfp.filter_pad_s ({self.lfp.filter_pad_s})")
        if self.realism is not None and not (np.isfinite(self.realism) and self.realism >= 0):
            raise ValueError(f"realism must be a finite number >= 0 (0 = no non-stationary effects), got {self.realism}")
        self.setting()  # checks environment and day

    @property
    def preset(self) -> Difficulty:
        return DIFFICULTIES[self.difficulty]

    @property
    def realism_value(self) -> float:
        """The non-stationary effects' multiplier in use: realism, or the difficulty's when that is None."""
        return float(self.preset.realism if self.realism is None else self.realism)

    @property
    def cells_seed_value(self) -> int:
        """The cells seed in use: cells_seed, or seed when that is None."""
        return int(self.seed if self.cells_seed is None else self.cells_seed)

    def setting(self) -> Setting:
        """Environment and day of the cells, with the remapping streams of the cells seed."""
        return Setting(self.environment, self.day, (self.cells_seed_value, _STREAM_REMAP))

    def resolved_cells(self) -> CellConfig:
        """The cell config with the difficulty's cell-count scale and the realism factor applied."""
        s = self.preset.cells_scale
        return replace(
            self.cells.with_realism(self.realism_value),
            place_cells_per_tetrode=max(1, int(round(self.cells.place_cells_per_tetrode * s))),
            cortex_cells_per_tetrode=max(1, int(round(self.cells.cortex_cells_per_tetrode * s))),
        )

    def to_dict(self) -> dict:
        """JSON-able description of the full config (the maze as {"name", "nodes", "edges"})."""
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "maze":
                value = (value or Maze.default()).to_dict()
            elif hasattr(value, "__dataclass_fields__"):
                value = asdict(value)
            out[f.name] = value
        return json.loads(json.dumps(out, default=float))


@dataclass
class Block:
    """One piece of output: `lfp` rows (n, C) float32 starting at `start`, or `rows` (per-sample arrays keyed
    'data/<field>' or 'truth/<key>') starting at `start`."""

    start: int
    lfp: np.ndarray | None = None
    rows: dict[str, np.ndarray] | None = None


class SessionPlan:
    """Everything decided before the samples are drawn: behaviour, tracking, cells, ripples, channel layout."""

    def __init__(self, config: GeneratorConfig):
        self.config = config
        cfg = config
        self.maze = cfg.maze or Maze.default()
        self.fs = float(cfg.fs)
        self.duration_s = cfg.minutes * 60.0
        self.n_samples = int(round(self.duration_s * self.fs))
        preset = cfg.preset
        if cfg.trajectory is None:
            self.behaviour = simulate_behaviour(self.maze, self.duration_s, cfg.behaviour.with_realism(cfg.realism_value),
                                                self._rng(_STREAM_BEHAVIOUR), self._rng(_STREAM_BEHAVIOUR, 1))
        else:
            self.behaviour = recorded_behaviour(read_trajectory_csv(cfg.trajectory), self.maze, self.duration_s,
                                                cfg.behaviour)
        self.led = track(self.behaviour, cfg.tracking.scaled(preset.tracking_noise_scale), self._rng(_STREAM_TRACKING))
        self.labels = LabLabels(self.led, self.maze, cfg.tracking.label_smoothing_s)
        self.region_names = [r for r in REGIONS if cfg.tetrodes.get(r, 0) > 0]
        self.channel_regions = [i for i, r in enumerate(self.region_names) for _ in range(cfg.tetrodes[r])]
        self.channel_names = [f"{r}{k + 1:02d}" for r in self.region_names for k in range(cfg.tetrodes[r])]
        self.population = build_population(self.channel_regions, self.region_names, self.behaviour,
                                           cfg.resolved_cells(), self.fs,
                                           np.random.default_rng([cfg.cells_seed_value, _STREAM_CELLS]),
                                           preset.spike_amplitude_scale, cfg.setting(),
                                           self._rng(_STREAM_CELL_DYNAMICS))
        rng = self._rng(_STREAM_RIPPLES)
        self.ripples = draw_ripples(self.behaviour.pauses(), cfg.lfp, rng)
        c = cfg.resolved_cells()
        trough, cell = self.population.ripple_spikes(self.ripples.t_s, self.ripples.duration_s,
                                                     c.ripple_participation, c.ripple_spikes_mean, self.fs, rng)
        onset = trough - self.population.template_pre
        ok = (onset >= 0) & (trough < self.n_samples)
        self._ripple_onset, self._ripple_cell = onset[ok], cell[ok]
        self.synth = LfpSynth(cfg.lfp.with_realism(cfg.realism_value), self.channel_regions, self.region_names,
                              self.fs, self.population, self.ripples, cfg.mains_hz, preset.background_scale,
                              preset.spike_amplitude_scale, self._rng(_STREAM_LFP))
        electrode = cfg.electrode.with_realism(cfg.realism_value)
        self.faults = None if not electrode.active else ElectrodeFaults(
            electrode, len(self.channel_regions), self.duration_s, self.fs,
            lambda t: self.behaviour.state_at(t)["speed"], self._rng(_STREAM_ELECTRODE))
        self.sos = bandpass_sos(cfg.lfp, self.fs)
        self.chunk = max(int(round(cfg.chunk_s * self.fs)), 1)
        self.spike_sample: np.ndarray | None = None
        self.spike_cell: np.ndarray | None = None

    def _rng(self, *stream: int) -> np.random.Generator:
        return np.random.default_rng([self.config.seed, *stream])

    @property
    def n_channels(self) -> int:
        return len(self.channel_names)

    def blocks(self, progress: bool = True) -> Iterator[Block]:
        """Generate the session chunk by chunk (single use). LFP blocks lag one chunk behind their rows
        because the zero-phase filter needs the next chunk as context. Sets spike_sample / spike_cell."""
        fs, pop, synth = self.fs, self.population, self.synth
        stream = ZeroPhaseStream(self.sos, int(round(self.config.lfp.filter_pad_s * fs)))
        spikes_t, spikes_c = [], []
        starts = range(0, self.n_samples, self.chunk)
        lfp_start = 0
        for k, start in enumerate(tqdm(starts, desc="synth", unit="chunk", disable=not progress)):
            n = min(self.chunk, self.n_samples - start)
            t = (start + np.arange(n)) / fs
            truth = self.behaviour.state_at(t)
            rng = self._rng(_STREAM_CHUNK, k)
            phase, drive = synth.theta(truth["speed"], rng, self._rng(_STREAM_THETA_SCATTER, k))
            onset, cell = pop.spikes(truth, synth.region_phase(phase), fs, rng, start / fs)
            sel = (self._ripple_onset >= start) & (self._ripple_onset < start + n)
            onset = np.concatenate([onset, self._ripple_onset[sel] - start])
            cell = np.concatenate([cell, self._ripple_cell[sel]])
            trough = start + onset + pop.template_pre
            keep = trough < self.n_samples
            spikes_t.append(trough[keep])
            spikes_c.append(cell[keep])
            mua = pop.mua_gain(truth, self.n_channels, max(int(round(fs / 200.0)), 1), fs, start / fs)
            raw = synth.render(start, truth["speed"], phase, drive, onset, cell, mua, rng)
            if self.faults is not None:
                raw = self.faults.wideband(start, raw, self._rng(_STREAM_ELECTRODE, k))
            rows = {f"truth/{key}": _compact(value) for key, value in truth.items()}
            rows["truth/theta_phase"] = np.mod(phase, 2 * np.pi).astype(np.float32)
            rows.update({f"data/{key}": _compact(value) for key, value in self.labels.at(t, 1.0 / fs).items()})
            rows["data/timestamps"] = t
            yield Block(start, rows=rows)
            filtered = stream.push(raw)
            if filtered is not None:
                yield from self._stored(lfp_start, filtered)
                lfp_start += len(filtered)
        last = stream.flush()
        if last is not None:
            yield from self._stored(lfp_start, last)
        sample, cell = np.concatenate(spikes_t), np.concatenate(spikes_c)
        order = np.lexsort((cell, sample))
        self.spike_sample, self.spike_cell = sample[order].astype(np.int64), cell[order].astype(np.int32)

    def _stored(self, start: int, filtered: np.ndarray) -> Iterator[Block]:
        """The band-passed LFP block as stored (electrode clipping and dropouts, with their flag rows)."""
        if self.faults is None:
            yield Block(start, lfp=filtered.astype(np.float32))
            return
        lfp, flags = self.faults.stored(start, filtered)
        yield Block(start, lfp=lfp.astype(np.float32))
        yield Block(start, rows={"truth/electrode_flags": flags})

    def tables(self) -> dict[str, np.ndarray]:
        """Free-length truth tables (call after `blocks` has run)."""
        if self.spike_sample is None:
            raise RuntimeError("SessionPlan.tables() needs the spikes: iterate blocks() first")
        out = dict(self.behaviour.trial_table())
        out.update(self.population.truth_tables())
        out.update(self.ripples.truth_tables())
        if self.faults is not None:
            out.update(self.faults.truth_tables())
        out["spike_sample"] = self.spike_sample
        out["spike_cell"] = self.spike_cell
        return out

    def attrs(self) -> dict:
        recorded = {} if self.config.trajectory is None else {"trajectory": self.behaviour.report()}
        return recorded | {
            "generator": "synth.generate",
            "generator_version": __version__,
            "seed": int(self.config.seed),
            "cells_seed": self.config.cells_seed_value,
            "environment": int(self.config.environment),
            "day": int(self.config.day),
            "difficulty": self.config.difficulty,
            "realism": self.config.realism_value,
            "params": self.config.to_dict(),
            "cell_kinds": list(KIND_NAMES),
            "region_index": list(self.region_names),
        }


def _compact(value: np.ndarray) -> np.ndarray:
    """Per-sample labels are stored as float32 (0.5 um at 8 m, 1e-7 rad); integers keep their type."""
    return value.astype(np.float32) if value.dtype == np.float64 else value


def generate_session(config: GeneratorConfig, progress: bool = True) -> Session:
    """Generate a whole session in memory (LFP (N, C) float32 uV plus labels, tracking and truth)."""
    plan = SessionPlan(config)
    n, c = plan.n_samples, plan.n_channels
    lfp = np.empty((n, c), dtype=np.float32)
    arrays: dict[str, np.ndarray] = {}
    for block in plan.blocks(progress):
        if block.lfp is not None:
            lfp[block.start : block.start + len(block.lfp)] = block.lfp
            continue
        for key, value in block.rows.items():
            if key not in arrays:
                arrays[key] = np.empty((n,) + value.shape[1:], dtype=value.dtype)
            arrays[key][block.start : block.start + len(value)] = value
    data = {key[5:]: v for key, v in arrays.items() if key.startswith("data/")}
    truth = {key[6:]: v for key, v in arrays.items() if key.startswith("truth/")}
    truth.update(plan.tables())
    return Session(
        lfp=lfp,
        fs=plan.fs,
        channel_names=plan.channel_names,
        regions=[plan.region_names[r] for r in plan.channel_regions],
        tracking=plan.led.tracking,
        maze=plan.maze,
        truth=truth,
        attrs=plan.attrs(),
        **data,
    )


def write_session(config: GeneratorConfig, path: str | Path, progress: bool = True) -> Path:
    """Generate a session straight into a file, chunk by chunk (memory does not grow with the length)."""
    plan = SessionPlan(config)
    regions = [plan.region_names[r] for r in plan.channel_regions]
    with SessionWriter(path, plan.n_samples, plan.fs, plan.channel_names, regions, plan.maze, plan.attrs(),
                       plan.led.tracking) as writer:
        for block in plan.blocks(progress):
            if block.lfp is not None:
                writer.write_lfp(block.start, block.lfp)
            else:
                writer.write_rows(block.start, block.rows)
        return writer.finish(plan.tables())


def session_summary(session: Session, path: Path | None = None, wall_s: float | None = None) -> str:
    """One screen of facts about a synthetic session."""
    tr = session.truth
    fs = session.fs
    speed = np.asarray(tr["speed"])
    running = speed > 0.05
    regions: dict[str, int] = {}
    for r in session.regions:
        regions[r] = regions.get(r, 0) + 1
    end = np.asarray(tr["trial_end_s"])
    correct = np.asarray(tr["trial_correct"])
    done = np.isfinite(end)
    kinds = np.asarray(tr["cell_kind"])
    spike_kind = kinds[np.asarray(tr["spike_cell"])]
    track = session.tracking
    lines = [
        f"synthetic session: generator {session.attrs.get('generator_version')}, seed {session.attrs.get('seed')}, "
        f"difficulty {session.attrs.get('difficulty')} (realism {session.attrs.get('realism', 0)})",
        f"  cells        cells seed {session.attrs.get('cells_seed')}, environment "
        f"{session.attrs.get('environment')}, day {session.attrs.get('day')}",
        f"  duration     {session.duration_s / 60:.1f} min at {fs:g} Hz, {session.n_channels} channels "
        f"({', '.join(f'{k} {v}' for k, v in regions.items())})",
        f"  maze         {session.maze.name} ({session.maze.length:.2f} m of track)",
        f"  trials       {int(done.sum())} completed, {int(np.sum(correct[done] == 1))} correct "
        f"({100 * np.mean(correct[done] == 1) if done.any() else 0:.0f} %)",
        f"  distance     {speed.sum() / fs:.1f} m run, mean running speed {100 * speed[running].mean() if running.any() else 0:.1f} cm/s, "
        f"running {100 * running.mean():.0f} % of the time",
        f"  tracking     {len(track.t)} frames at {track.fs:.1f} Hz, {100 * track.dropout_fraction:.1f} % dropouts",
        f"  spikes       {len(spike_kind)} generated: "
        + ", ".join(f"{name} {int(np.sum(spike_kind == k))}" for k, name in enumerate(KIND_NAMES))
        + f" (from {len(kinds)} cells); {len(tr['ripple_t_s'])} ripples",
        _drift_line(session),
    ]
    if "trajectory" in session.attrs:
        r = session.attrs["trajectory"]
        lines.append(f"  trajectory   {r['source']}: {r['rows']} rows at {r['rate_hz']:.1f} Hz, {r['gaps']} gaps "
                     f"({r['gap_total_s']:.1f} s), {r['jumps']} jumps ({r['jump_total_m']:.2f} m), {r['dropped_rows']} "
                     f"rows dropped; off the track by > {100 * r['track_half_width_m']:g} cm in "
                     f"{100 * r['off_track_fraction']:.1f} % of rows, by > {100 * r['off_maze_m']:g} cm (off the maze) in "
                     f"{100 * r['off_maze_fraction']:.1f} % (max {100 * r['off_track_max_m']:.1f} cm)")
    if "electrode_flags" in tr:
        flags = np.asarray(tr["electrode_flags"])
        change = 100 * (np.asarray(tr["electrode_gain"][-1]) / np.asarray(tr["electrode_gain"][0]) - 1)
        lines.append(f"  electrode    artefacts {100 * np.mean((flags[:, 0] & (CHEWING | MOVEMENT)) > 0):.1f} % of the "
                     f"time, {100 * np.mean((flags & CLIPPED) > 0):.2f} % clipped, {len(tr['dropout_start_s'])} "
                     f"dropouts, {len(tr['impedance_step_t_s'])} impedance steps, gain change {change.min():+.0f} "
                     f"to {change.max():+.0f} %")
    if path is not None:
        lines.append(f"  file         {path} ({Path(path).stat().st_size / 2**20:.1f} MiB)")
    if wall_s is not None:
        lines.append(f"  wall time    {wall_s:.1f} s")
    return "\n".join(lines)


def _drift_line(session: Session) -> str:
    """Representational drift: PV correlation of the place cells' rate maps (5 cm bins, running)."""
    times, unit, n_units = place_cell_spikes(session.truth, session.fs)
    t = np.arange(session.n_samples) / session.fs
    w, last, following = window_pv_correlation(times, unit, n_units, t, np.asarray(session.truth["linear"]),
                                               session.maze.length, np.asarray(session.truth["speed"]))
    return (f"  place maps   PV correlation first vs last {w / 60:.1f} min {last:.2f} (first vs next {w / 60:.1f} "
            f"min {following:.2f}: same sampling noise, less drift)")


def _parse_tetrodes(text: str) -> dict:
    out = {}
    for part in text.split(","):
        name, sep, count = part.partition("=")
        if not sep or not count.strip().isdigit():
            raise argparse.ArgumentTypeError(f"expected REGION=COUNT pairs like hpc=8,pfc=4,pc=4, got '{text}'")
        if name.strip() in out:
            raise argparse.ArgumentTypeError(f"region '{name.strip()}' is given twice in '{text}'")
        out[name.strip()] = int(count)
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m synth.generate",
        description="Generate a synthetic session: a rat on the match-turn task with multi-tetrode LFP, LED "
        "tracking and ground truth, written as a brainslam-ti session file (HDF5).",
    )
    d = GeneratorConfig()
    p.add_argument("--out", required=True, help="output session file (.h5); written atomically")
    p.add_argument("--minutes", type=float, default=None,
                   help=f"session length in minutes (default {d.minutes:g}, or the --trajectory file's length)")
    p.add_argument("--seed", type=int, default=d.seed, help="random seed; same seed and version give an identical file (default %(default)s)")
    p.add_argument("--cells-seed", type=int, default=None,
                   help="seed of the cells (who they are, their tuning and reference fields): sessions with "
                   "different --seed and one --cells-seed record the same cells, with the same fields once both "
                   "have run every route of the task (default: the --seed value)")
    p.add_argument("--environment", type=int, default=d.environment, metavar="K",
                   help="environment index: 0 is the reference; any other K remaps the place fields globally (new "
                   "fields for the same cells), keeps speed and trajectory cells and rotates all direction cells "
                   "by one angle drawn for K (default %(default)s)")
    p.add_argument("--day", type=int, default=d.day, metavar="D",
                   help=f"day in that environment: 0 is the reference; by day D >= 1 each place field has drifted "
                   f"D times ({100 * d.cells.day_drift_m:g} cm along the track and {d.cells.day_rate_log_sd:g} log "
                   f"peak rate s.d. per day) and is kept with probability {d.cells.day_keep_fraction:g}, else "
                   "remapped within its cell (default %(default)s)")
    p.add_argument("--maze", help="maze JSON file {name, nodes [[x, y] m], edges [[i, j]]} (default: the 1.3 x 1.7 m figure-8)")
    p.add_argument("--trajectory", metavar="FILE.csv",
                   help="synthesise the cells and the LFP along this recorded path (CSV with header t,x,y in s and m, "
                   "e.g. from brainslam-ti export-trajectory) instead of the simulated task; gaps over 0.5 s and jumps "
                   "over 4 m/s split it (the rat rests at the last position, epoch 4) and are reported")
    p.add_argument("--fs", type=float, default=d.fs, help="LFP sample rate in Hz, >= 1000 (default %(default)s)")
    p.add_argument("--tetrodes", type=_parse_tetrodes, default=dict(d.tetrodes),
                   help="tetrodes per region as REGION=COUNT pairs, regions hpc, pfc, pc; one LFP channel each "
                   "(default hpc=8,pfc=4,pc=4)")
    p.add_argument("--difficulty", choices=sorted(DIFFICULTIES), default=d.difficulty,
                   help="easy: 1.5x cells per tetrode, 1.5x spike amplitude, 0.5x background, 0.5x tracking "
                   "noise; realistic: physiological ranges; hard: 0.5x cells, 0.5x spike amplitude, 2x background, "
                   "2x tracking noise (default %(default)s)")
    p.add_argument("--realism", type=float, default=None, metavar="K",
                   help="multiplier of the non-stationary effects (representational drift, rate variability, theta "
                   "scatter, electrode gain drift and faults, head scanning, reversals, pauses): 0 = off, 1 = "
                   "published ranges, 2 = doubled; also the calibration to the real rat R042 (running speeds, "
                   "active share and out-of-field rate of place cells), blended in up to 1 and kept above "
                   "(default: 0 at easy, 1 at realistic, 2 at hard; 0 reproduces sessions made before these effects)")
    p.add_argument("--mains", type=float, default=d.mains_hz, metavar="HZ",
                   help="add mains interference at HZ (50 or 60) plus its 3rd harmonic; 0 = none (default %(default)s)")
    p.add_argument("--chunk-s", type=float, default=d.chunk_s, help="generation chunk length in seconds (default %(default)s)")
    p.add_argument("--plot", metavar="DIR", help="also write PNG figures (trajectory, LFP, spectra, rate maps, theta vs speed) to DIR")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    started = time.perf_counter()
    try:
        maze = Maze.from_json(args.maze) if args.maze else None
        minutes = args.minutes
        if minutes is None:
            minutes = read_trajectory_csv(args.trajectory).duration_s / 60 if args.trajectory else GeneratorConfig.minutes
        config = GeneratorConfig(minutes=minutes, seed=args.seed, cells_seed=args.cells_seed,
                                 environment=args.environment, day=args.day, fs=args.fs, tetrodes=args.tetrodes,
                                 difficulty=args.difficulty, maze=maze, mains_hz=args.mains, chunk_s=args.chunk_s,
                                 realism=args.realism, trajectory=args.trajectory)
        check_outputs(config, Path(args.out), args.plot)
        with signals_as_exceptions():
            path = write_session(config, args.out, progress=not args.quiet)
        with Session.load(path, validate_values=False) as session:
            if args.plot:
                from .plots import plot_session

                plot_session(session, args.plot)
            print(session_summary(session, path, time.perf_counter() - started))
    except (ValueError, MazeError, SessionError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; no session written", file=sys.stderr)
        return 130
    except Terminated as exc:
        print(f"{exc}; no session written", file=sys.stderr)
        return 128 + exc.signum
    return 0


def check_outputs(config: GeneratorConfig, out: Path, plot: str | None) -> None:
    """ValueError before anything is generated when --plot names a file or the LFP alone (float32, the smallest
    part of the file) would not fit in the free space of the output's folder."""
    if plot and Path(plot).exists() and not Path(plot).is_dir():
        raise ValueError(f"--plot {plot} is a file; give a folder for the figures")
    lfp_bytes = config.minutes * 60 * config.fs * sum(config.tetrodes.values()) * 4
    folder = next(p for p in (out.resolve().parent, *out.resolve().parents) if p.exists())
    free = shutil.disk_usage(folder).free
    if lfp_bytes > free:
        raise ValueError(f"--minutes {config.minutes:g} would write at least {lfp_bytes / 1e9:,.1f} GB (the LFP alone) "
                         f"but {folder} has {free / 1e9:,.1f} GB free")


if __name__ == "__main__":
    raise SystemExit(main())
