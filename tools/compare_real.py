"""Real vs synthetic rat: behaviour and place-cell statistics side by side (issue 16, part 2).

    python tools/compare_real.py [--real data/R042] [--synthetic S.h5] [--minutes 25] [--out table.md]

Both sessions are reduced to one `RatData` (positions, speed and distance from the track on a 50 Hz grid by the
decoder's label rules, `bayes.position_labels`; laps and trials; the spikes of the compared cells), and every
statistic is one function applied to both. Real (R042): the good units, the task epoch, laps = its run
intervals (`runs_s`), trials = `trials_s`. Synthetic: the place cells (Truth/cell_kind), laps = the forced and
choice runs (Truth/epoch), trials = Truth/trial_start_s, trial_end_s. Place-cell maps use running samples
(speed > 5 cm/s) inside laps, in 5 cm bins along the maze graph smoothed along it by 5 cm (the spike
decoder's `bayes.fit_rate_maps`); the Fano factor uses `ratemaps.pass_fano_factor` on the linearised track. "Real spread" is
named per row (IQR across laps, trials, pauses, cells or fields); a row differs when |synthetic - real| exceeds
it. For each such row the table names the generator knob that would move it and the value the real data suggest;
this tool changes nothing in the generator.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from brainslam_ti.runtime.atomic import atomic_path  # noqa: E402
from brainslam_ti.decoders.spikes.bayes import BayesConfig, GraphBins, fit_rate_maps, graph_bins, position_labels, session_spikes  # noqa: E402
from brainslam_ti.recording.maze import Maze  # noqa: E402
from brainslam_ti.recording.neuralynx import read_folder, to_session  # noqa: E402
from brainslam_ti.decoders.spikes.ratemaps import pass_fano_factor, place_fields, population_vector_correlation  # noqa: E402
from brainslam_ti.recording.session import Session, Units  # noqa: E402
from synth.behaviour import CHOICE, FORCED, task_layout  # noqa: E402
from synth.cells import KIND_NAMES, CellConfig  # noqa: E402
from synth.generate import GeneratorConfig, _parse_tetrodes, write_session  # noqa: E402

DT_S = 0.02  #: position grid (s)
RUN_SPEED = 0.05  #: running threshold (m/s)
MIN_PAUSE_S = 0.5  #: shortest pause counted (s)
CHOICE_RADIUS_M = 0.15  #: "at the choice point": projected position within this distance of the choice node (m)
BIN_M = 0.05  #: rate-map bin along each maze edge (m; `bayes.graph_bins`)
SMOOTH_M = 0.05  #: Gaussian s.d. of the rate-map smoothing along the maze graph (m)
#: rate maps by the spike decoder's rules (`bayes.fit_rate_maps`): running samples, graph smoothing, bins with
#: 0.1 s of smoothed occupancy, no rate floor
MAPS = BayesConfig(bin_m=BIN_M, smoothing_m=SMOOTH_M, min_speed_mps=RUN_SPEED, min_occupancy_s=0.1, min_rate_hz=1e-9,
                   epochs_attr=None)
MIN_DIRECTION_OCC_S = 0.3  #: occupancy each running direction needs in a bin for the directionality maps (s)
MIN_BOTH_WAYS_M = 1.0  #: track covered both ways that a directionality comparison needs (m)
MIN_PASSES = 5  #: passes a cell needs for its Fano factor (R042 has 18 laps)


class CompareError(ValueError):
    """A session the comparison cannot use (no maze, no laps, no cells)."""


@dataclass
class RatData:
    """One rat on the common grid: t (N,) s; speed (N,) m/s; linear (N,) m along the maze; lateral (N,) m distance
    of the tracked head from the track's centre line; at_choice (N,) bool; all NaN / False where the tracking is
    invalid. laps, trials (K, 2) [start, end] s; spikes: the compared cells; length_m: the maze's track length
    (m); bins: its rate-map bins."""

    name: str
    t: np.ndarray
    speed: np.ndarray
    linear: np.ndarray
    lateral: np.ndarray
    at_choice: np.ndarray
    laps: np.ndarray
    trials: np.ndarray
    spikes: Units
    length_m: float
    bins: GraphBins


def choice_node(maze: Maze) -> int:
    """The maze's choice node: the task layout's (synth.behaviour.task_layout), else its only junction."""
    layout = task_layout(maze)
    if layout.choice >= 0:
        return layout.choice
    junctions = np.flatnonzero(maze.degree() >= 3)
    if len(junctions) != 1:
        raise CompareError(f"maze '{maze.name}' has {len(junctions)} junctions and no task-layout choice node")
    return int(junctions[0])


def rat_data(session: Session, name: str, laps: np.ndarray, trials: np.ndarray, spikes: Units) -> RatData:
    """The common grid of a session (its tracking by the decoder's label rules) with the given laps, trials, cells."""
    if session.maze is None or session.tracking is None:
        raise CompareError(f"{name}: the comparison needs a maze and Tracking/")
    laps, trials = (np.asarray(v, dtype=float).reshape(-1, 2) for v in (laps, trials))
    if len(laps) < 2:
        raise CompareError(f"{name}: fewer than two laps ({len(laps)})")
    tr = session.tracking
    t = np.arange(tr.t[0], tr.t[-1], DT_S)
    labels = position_labels(session, t)
    xy = np.c_[labels.x, labels.y]
    linear = session.maze.project(xy).linear
    raw = np.c_[np.interp(t, tr.t, tr.xy[:, 0]), np.interp(t, tr.t, tr.xy[:, 1])]
    raw[~labels.valid] = np.nan
    lateral = session.maze.project(raw).distance
    node = session.maze.nodes[choice_node(session.maze)]
    at_choice = np.hypot(*(xy - node).T) < CHOICE_RADIUS_M
    return RatData(name=name, t=t, speed=labels.speed, linear=linear, lateral=np.where(labels.valid, lateral, np.nan),
                   at_choice=at_choice & labels.valid, laps=laps, trials=trials, spikes=spikes,
                   length_m=session.maze.length, bins=graph_bins(session.maze, BIN_M))


def real_data(folder: Path) -> RatData:
    """R042-style Neuralynx folder (its maze.json): task epoch, good units, laps = runs_s, trials = trials_s."""
    session = to_session(read_folder(folder), maze=Maze.from_json(folder / "maze.json"))
    return rat_data(session, folder.name, session.attrs["runs_s"], session.attrs["trials_s"],
                    session_spikes(session, "good"))


def synthetic_data(path: Path) -> RatData:
    """A synthetic session: its place cells, laps = forced and choice runs, trials from the truth tables."""
    session = Session.load(path)
    truth = session.truth
    spikes = session_spikes(session)
    cell = np.array([int(n.removeprefix("cell")) for n in spikes.names])
    spikes = spikes.subset(np.asarray(truth["cell_kind"])[cell] == KIND_NAMES.index("place"))
    epoch = np.asarray(truth["epoch"])
    running = np.isin(epoch, (FORCED, CHOICE)).astype(np.int8)
    change = np.flatnonzero(np.diff(np.concatenate([[0], running, [0]])))
    times = session.time()
    bounds = np.minimum(change, len(times) - 1).reshape(-1, 2)
    laps = times[bounds]
    trials = np.c_[np.asarray(truth["trial_start_s"]), np.asarray(truth["trial_end_s"])]
    return rat_data(session, f"synthetic {session.attrs.get('difficulty', '')}".strip(), laps, trials, spikes)


# ---- statistics: each returns {row: (value, spread)} in report units --------------------------------------
def _inside(t: np.ndarray, intervals: np.ndarray) -> np.ndarray:
    """(K, N) bool: sample times t (N,) inside each [start, end) interval."""
    return (t[None, :] >= intervals[:, :1]) & (t[None, :] < intervals[:, 1:])


def _iqr(values) -> float:
    values = np.asarray(values, dtype=float)
    values = values[np.isfinite(values)]
    return float(np.subtract(*np.percentile(values, [75, 25]))) if len(values) else float("nan")


def _median(values) -> float:
    values = np.asarray(values, dtype=float)
    values = values[np.isfinite(values)]
    return float(np.median(values)) if len(values) else float("nan")


def speed_stats(d: RatData) -> dict[str, tuple[float, float]]:
    """Running speed (cm/s) of running samples inside trials: median, 10 and 90 %; spread: IQR across laps of
    each lap's statistic."""
    inside = _inside(d.t, d.trials).any(axis=0)
    run = inside & (d.speed > RUN_SPEED)
    laps = [d.speed[m & (d.speed > RUN_SPEED)] for m in _inside(d.t, d.laps)]
    out = {}
    for q, row in ((50, "running speed median (cm/s)"), (10, "running speed 10 % (cm/s)"), (90, "running speed 90 % (cm/s)")):
        per_lap = [np.percentile(v, q) for v in laps if len(v)]
        out[row] = (100 * float(np.percentile(d.speed[run], q)), 100 * _iqr(per_lap))
    return out


def running_fraction(d: RatData) -> dict[str, tuple[float, float]]:
    """Fraction of valid trial time with speed > 5 cm/s; spread: IQR across trials."""
    valid = np.isfinite(d.speed)
    masks = _inside(d.t, d.trials) & valid
    per_trial = [np.mean(d.speed[m] > RUN_SPEED) for m in masks if m.any()]
    run = masks.any(axis=0)
    return {"fraction of trial time running": (float(np.mean(d.speed[run] > RUN_SPEED)), _iqr(per_trial))}


def pause_durations(speed: np.ndarray, dt_s: float, mask: np.ndarray, min_pause_s: float = MIN_PAUSE_S) -> np.ndarray:
    """Durations (s) of the pauses: maximal runs of samples inside `mask` with speed <= RUN_SPEED, at least
    min_pause_s long (a run cut by the mask or by invalid samples ends there)."""
    still = np.concatenate([[False], mask & (speed <= RUN_SPEED), [False]])
    start = np.flatnonzero(still[1:] & ~still[:-1])
    end = np.flatnonzero(~still[1:] & still[:-1])
    length = (end - start) * dt_s
    return length[length >= min_pause_s - 1e-9]


def pause_stats(d: RatData) -> dict[str, tuple[float, float]]:
    """Pauses inside trials (s): median duration; spread: IQR across pauses."""
    pauses = np.concatenate([pause_durations(d.speed, DT_S, m) for m in _inside(d.t, d.trials)])
    return {"pause duration median (s)": (_median(pauses), _iqr(pauses))}


def interval_stats(d: RatData) -> dict[str, tuple[float, float]]:
    """Lap and trial durations (s) and the distance run per lap (m, the integral of speed): median; spread: IQR
    across laps / trials."""
    lap, trial = np.diff(d.laps, axis=1)[:, 0], np.diff(d.trials, axis=1)[:, 0]
    distance = [np.nansum(d.speed[m]) * DT_S for m in _inside(d.t, d.laps)]
    return {"lap time median (s)": (_median(lap), _iqr(lap)), "lap distance median (m)": (_median(distance), _iqr(distance)),
            "trial time median (s)": (_median(trial), _iqr(trial))}


def choice_stats(d: RatData) -> dict[str, tuple[float, float]]:
    """Per lap through the choice point: time spent within CHOICE_RADIUS_M of the choice node (s) and the RMS
    distance of the tracked head from the track's centre line there (cm, lateral sweeps); median and IQR across
    those laps."""
    time, sweep = [], []
    for m in _inside(d.t, d.laps):
        at = m & d.at_choice & np.isfinite(d.lateral)
        if at.sum() >= 5:
            time.append(at.sum() * DT_S)
            sweep.append(100 * np.sqrt(np.mean(d.lateral[at] ** 2)))
    return {"time at the choice point per lap (s)": (_median(time), _iqr(time)),
            "lateral head offset at the choice point, RMS (cm)": (_median(sweep), _iqr(sweep))}


def smoothed_maps(d: RatData, keep: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(U, B) rate maps (Hz, NaN in bins with too little occupancy) over the maze-graph bins, from running
    samples inside laps (and inside `keep` (N,) if given), by `bayes.fit_rate_maps` with MAPS; and the (B,)
    smoothed occupancy (s)."""
    use = _inside(d.t, d.laps).any(axis=0) & (keep if keep is not None else True)
    maps = fit_rate_maps(d.spikes.times_s, d.spikes.unit, d.spikes.n_units, d.t, np.where(use, d.linear, np.nan),
                         d.speed, d.bins, MAPS)
    return np.where(maps.decodable, maps.rates_hz, np.nan), maps.occupancy_s


def field_stats(d: RatData) -> dict[str, tuple[float, float]]:
    """Per active cell (map peak >= 1 Hz; `ratemaps.place_fields` over the maze graph, so a field runs through
    junctions): the fraction of the compared cells that are active (spread: its binomial s.e.), fields per active cell (mean,
    spread s.d.), field size along the track (cm, median and IQR across fields), peak rate (Hz) and
    out-of-field rate (Hz, occupancy-weighted mean outside the fields; median and IQR across cells)."""
    maps, occ = smoothed_maps(d)
    width = np.diff(d.bins.linear_edges)
    neighbours = d.bins.distance < 1.5 * BIN_M
    n_fields, size, peak, out_rate = [], [], [], []
    for rate in maps:
        fields = place_fields(rate, width, neighbours=neighbours)
        if not fields:
            continue
        n_fields.append(len(fields))
        size += [100 * s for _, s, _ in fields]
        peak.append(np.nanmax(rate))
        outside = np.isfinite(rate)
        outside[np.concatenate([f for f, _, _ in fields])] = False
        out_rate.append(np.sum(rate[outside] * occ[outside]) / occ[outside].sum() if outside.any() else np.nan)
    if not n_fields:
        raise CompareError(f"{d.name}: no cell has a place field (peak >= 1 Hz)")
    active = len(n_fields) / d.spikes.n_units
    return {"fraction of cells with a field": (active, np.sqrt(active * (1 - active) / d.spikes.n_units)),
            "place fields per active cell (mean)": (float(np.mean(n_fields)), float(np.std(n_fields))),
            "field size along the track (cm)": (_median(size), _iqr(size)),
            "peak rate (Hz)": (_median(peak), _iqr(peak)),
            "out-of-field rate (Hz)": (_median(out_rate), _iqr(out_rate))}


def map_correlations(a: np.ndarray, b: np.ndarray, min_bins: int = 5) -> np.ndarray:
    """(U,) Pearson correlation across bins of each unit's rows of two (U, B) maps, over the bins finite in both;
    NaN for units with fewer than min_bins such bins or a constant row."""
    out = np.full(len(a), np.nan)
    for u, (x, y) in enumerate(zip(a, b)):
        ok = np.isfinite(x) & np.isfinite(y)
        if ok.sum() >= min_bins and np.std(x[ok]) > 0 and np.std(y[ok]) > 0:
            out[u] = float(np.corrcoef(x[ok], y[ok])[0, 1])
    return out


def directionality(d: RatData) -> dict[str, tuple[float, float]]:
    """Rate-map correlation between the two running directions along the linear coordinate (1 = the same map
    both ways), over bins with MIN_DIRECTION_OCC_S of running occupancy each way; median and IQR across active
    cells, no spread (not compared) when those bins cover less than MIN_BOTH_WAYS_M of track."""
    step = np.diff(d.linear, prepend=np.nan)
    step[np.abs(step) > BIN_M] = np.nan  # jumps between edges say nothing of the direction
    up_maps, up_occ = smoothed_maps(d, step > 0)
    down_maps, down_occ = smoothed_maps(d, step < 0)
    both = (up_occ >= MIN_DIRECTION_OCC_S) & (down_occ >= MIN_DIRECTION_OCC_S)
    active = np.nanmax(np.fmax(up_maps, down_maps), axis=1, initial=0.0) >= 1.0
    r = map_correlations(np.where(both, up_maps, np.nan)[active], np.where(both, down_maps, np.nan)[active])
    covered = float(np.diff(d.bins.linear_edges)[both].sum())
    return {"directionality: up vs down map correlation": (_median(r), _iqr(r) if covered >= MIN_BOTH_WAYS_M else np.nan),
            "track covered both ways (cm)": (100 * covered, float("nan"))}


def fano_stats(d: RatData) -> dict[str, tuple[float, float]]:
    """In-field over-dispersion per pass (`ratemaps.pass_fano_factor` on running lap samples, cells with at
    least MIN_PASSES passes): median and IQR across cells."""
    linear = np.where(_inside(d.t, d.laps).any(axis=0), d.linear, np.nan)
    fano = pass_fano_factor(d.spikes.times_s, d.spikes.unit, d.spikes.n_units, d.t, linear, d.length_m,
                            np.nan_to_num(d.speed, nan=-1.0), min_passes=MIN_PASSES, min_speed=RUN_SPEED)
    return {"in-field Fano factor per pass": (_median(fano), _iqr(fano))}


def stability(d: RatData) -> dict[str, tuple[float, float]]:
    """Rate maps of the first vs the last third of the laps' span: PV correlation (`population_vector_correlation`,
    spread: IQR across active cells of their own map correlation) and the median of those per-cell correlations."""
    t0, t1 = d.laps[0, 0], d.laps[-1, 1]
    first, _ = smoothed_maps(d, d.t < t0 + (t1 - t0) / 3)
    last, _ = smoothed_maps(d, d.t >= t1 - (t1 - t0) / 3)
    active = np.fmax(np.nanmax(first, axis=1, initial=0.0), np.nanmax(last, axis=1, initial=0.0)) >= 1.0
    per_cell = map_correlations(first[active], last[active])
    return {"stability: PV correlation first vs last third": (population_vector_correlation(first, last), _iqr(per_cell)),
            "stability: per-cell map correlation first vs last third": (_median(per_cell), _iqr(per_cell))}


STATISTICS = (speed_stats, running_fraction, pause_stats, interval_stats, choice_stats, field_stats, directionality,
              fano_stats, stability)

B, C = "synth/behaviour.py BehaviourConfig.", "synth/cells.py CellConfig."


def _scaled(default: tuple[float, float], real: float, synth: float, unit: str) -> str:
    """A default (low, high) range scaled by real / synthetic (moves the range's median to the real one)."""
    k = real / synth
    return f"x{k:.2f}: ({default[0] * k:.3g}, {default[1] * k:.3g}) {unit}"


def _lap_speed(real: float, synth: float, v: dict) -> str:
    speed = v["lap distance median (m)"] / real
    return f"real laps average {speed:.2f} m/s (distance / time): speed_mean_m_s x{synth / real:.2f}"


_c = CellConfig()
#: row -> (generator knob(s), None or f(real, synthetic, real values by row) -> the value the real data suggest)
KNOBS = {
    "running speed median (cm/s)": (B + "speed_mean_m_s", lambda r, s, v: f"{r / 100:.2f} m/s"),
    "running speed 10 % (cm/s)": (B + "speed_log_sd, accel_m_s2", None),
    "running speed 90 % (cm/s)": (B + "speed_log_sd", lambda r, s, v: "log sd of the real 10-90 % range "
                                  f"{np.log(r / v['running speed 10 % (cm/s)']) / (2 * 1.2816):.2f}"),
    "fraction of trial time running": (B + "reward_pause_mean_s, error_pause_mean_s", None),
    "pause duration median (s)": (B + "reward_pause_mean_s, start_pause_mean_s, pause_log_sd",
                                  lambda r, s, v: f"pause means x{r / s:.2f}"),
    "lap time median (s)": (B + "speed_mean_m_s, choice_speed_fraction, scan_duration_mean_s", _lap_speed),
    "lap distance median (m)": ("the maze, not a generator default (python -m synth.generate --maze "
                                "data/R042/maze.json)", None),
    "trial time median (s)": (B + "start_pause_mean_s, reward_pause_mean_s; the trial structures differ (R042: one "
                              "run and its reward per trial; synthetic: a forced and a choice run with their pauses)",
                              None),
    "time at the choice point per lap (s)": (B + "choice_speed_fraction, scan_probability, scan_duration_mean_s",
                                             lambda r, s, v: f"choice-point time x{r / s:.2f}"),
    "lateral head offset at the choice point, RMS (cm)": (B + "scan_reach_m, head_lateral_sd_m", None),
    "fraction of cells with a field": (C + "place_active_fraction", lambda r, s, v: f"{r:.2f} of the cells active"),
    "place fields per active cell (mean)": (C + "place_second_field_prob", lambda r, s, v: f"{min(max(r - 1, 0), 1):.2f}"),
    "field size along the track (cm)": (C + "place_sigma_m (size at 20 % of peak = 3.6 sigma)",
                                        lambda r, s, v: _scaled(_c.place_sigma_m, r, s, "m")),
    "peak rate (Hz)": (C + "place_peak_hz", lambda r, s, v: _scaled(_c.place_peak_hz, r, s, "Hz")),
    "out-of-field rate (Hz)": (C + "place_baseline_hz", lambda r, s, v: _scaled(_c.place_baseline_hz, r, s, "Hz")),
    "directionality: up vs down map correlation": (C + "place_off_direction_gain", None),
    "in-field Fano factor per pass": (C + "pass_gain_cv, pass_silence_prob", None),
    "stability: PV correlation first vs last third": (C + "drift_centre_m, drift_rate_log_sd", None),
    "stability: per-cell map correlation first vs last third": (C + "drift_centre_m, drift_rate_log_sd", None),
}


def compare(real: RatData, synthetic: RatData) -> list[tuple[str, float, float, float, bool | None]]:
    """Rows (statistic, real, synthetic, real spread, differs by more than the spread; None without a spread)."""
    rows = []
    for stat in STATISTICS:
        a, b = stat(real), stat(synthetic)
        for name, (value, spread) in a.items():
            other = b[name][0]
            differs = None if not np.isfinite(spread) else bool(abs(other - value) > spread)
            rows.append((name, value, other, spread, differs))
    return rows


def _fmt(v: float) -> str:
    return "n/a" if not np.isfinite(v) else f"{0.0 if abs(v) < 1e-9 else v:.3g}"


def markdown(rows, real_name: str, synthetic_name: str) -> str:
    """The table and the calibration list (knob and suggested value of every row that differs) as markdown."""
    lines = [f"| statistic | {real_name} | {synthetic_name} | real spread | differs by more than the spread? |",
             "|---|---|---|---|---|"]
    real_values = {name: real for name, real, *_ in rows}
    calibration = []
    for name, real, synth, spread, differs in rows:
        lines.append(f"| {name} | {_fmt(real)} | {_fmt(synth)} | {_fmt(spread)} | "
                     f"{'-' if differs is None else ('yes' if differs else 'no')} |")
        if differs:
            knob, suggest = KNOBS[name]
            calibration.append(f"- {name}: real {_fmt(real)} vs synthetic {_fmt(synth)}; {knob}"
                               + (f"; the real data suggest {suggest(real, synth, real_values)}" if suggest else ""))
    lines += ["", "Rows that differ, the knobs that move them and the values the real data suggest (the calibrated "
              "defaults: synth/calibration.py):", *(calibration or ["- none"])]
    return "\n".join(lines) + "\n"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python tools/compare_real.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--real", type=Path, default=Path("data/R042"), help="Neuralynx folder with maze.json (default %(default)s)")
    p.add_argument("--synthetic", type=Path, help="synthetic session file: read if it exists, else generated there "
                   "(default: generated into a temporary folder)")
    p.add_argument("--minutes", type=float, default=GeneratorConfig().minutes, help="length of a generated session (min, default %(default)s)")
    p.add_argument("--tetrodes", default=None, help="tetrodes of a generated session, e.g. hpc=2,pfc=0,pc=0 (default: the generator's)")
    p.add_argument("--out", type=Path, help="also write the table as markdown (atomic)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not (args.real / "maze.json").exists():
        print(f"error: {args.real} has no maze.json", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        path = args.synthetic or Path(tmp) / "synthetic.h5"
        if not path.exists():
            cfg = GeneratorConfig(minutes=args.minutes)
            if args.tetrodes:
                cfg = GeneratorConfig(minutes=args.minutes, tetrodes=_parse_tetrodes(args.tetrodes))
            write_session(cfg, path)
        rows = compare(real_data(args.real), synthetic := synthetic_data(path))
    text = markdown(rows, args.real.name, synthetic.name)
    print(text, end="")
    if args.out:
        with atomic_path(args.out) as tmp_out:
            Path(tmp_out).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
