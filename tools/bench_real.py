"""Real data, issue 23's target: on R042's held-out runs (the last --test-runs run intervals; 4 = runs 15-18, rate
maps from runs 1-14) and on the same recording through NWB, `map --decoder bayes` with both back ends, and each
trajectory's median error while running (`metrics['running']` of the map run: tracked speed >= 5 cm/s inside the
run intervals, world frame, cm) beside the decodes and the baselines given the same decodes.

Steps: `import-neuralynx` the folder (task epoch, good units, --maze); `map --decoder bayes --test-runs K` for
each back end (ratslam, pose-graph, and the pose graph with `--pg-statistics validation`), on every held-out step and with --runs-only (the decodes inside the run
intervals only, without the pedestal rests off the track); `export-nwb` the session (its tracking, units and run /
rest intervals) and `import-nwb` it back; the same maps on that session, and the largest difference between the
two paths. Target: the final map's running median <= the decodes' and <= the best offline smoother's (RTS, grid
HMM, and the skeleton HMM for a back end that uses the skeleton). Writes report.md and report.json into --out.

    PYTHONPATH=. python tools/bench_real.py [--folder data/R042] [--maze data/R042/maze.json] [--test-runs 4]
        [--out runs/bench_real] [--no-nwb] [--first-runs 14]

--first-runs 14 runs the same on the recording cut before run 15 (runs 11-14 held out): the validation part on
which the pose graph's options were chosen; runs 15-18 are the test.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from brainslam_ti.decoders.decodes import Decodes
from brainslam_ti.decoders.spikes.config import BayesConfig
from brainslam_ti.evaluation.config import EvalConfig
from brainslam_ti.outputs.run_folder import strict_json
from brainslam_ti.pipelines.map import MapConfig, run_map, running_steps
from brainslam_ti.recording.maze import Maze
from brainslam_ti.recording.neuralynx import import_neuralynx
from brainslam_ti.recording.session import Session
from brainslam_ti.slam.posegraph import PoseGraphConfig

#: The map runs of each stream: name -> MapConfig overrides (the decoder is bayes). 'pose-graph' keeps the fixed
#: decode statistics (`--pg-statistics fixed`); the last two measure the pose graph's decode s.d. and odometry
#: variance on the runs before the held-out ones (`--pg-statistics validation`, what `auto`, the default, does here);
#: the 0.125 s keyframes are a proposal chosen on R042's runs 1-14 only (statistics from runs 7-10, maps of runs
#: 11-14: final map 3.9 cm against 4.1 cm with 0.25 s keyframes and 4.35 cm for the decodes).
VARIANTS = {"ratslam": {"backend": "ratslam"}, "pose-graph": {"backend": "pose-graph", "pg_statistics": "fixed"},
            "pose-graph validation": {"backend": "pose-graph", "pg_statistics": "validation"},
            "pose-graph validation 0.125 s": {"backend": "pose-graph", "pg_statistics": "validation",
                                              "posegraph": {"keyframe_s": 0.125}}}
#: Rows of the table: label -> (map run, where in its metrics['running'], name).
ROWS = {
    "decodes": ("ratslam", "baselines", "decoded"),
    "Kalman filter (online)": ("ratslam", "baselines", "kalman_filter"),
    "RTS smoother": ("ratslam", "baselines", "rts_smoother"),
    "grid HMM filter (online)": ("ratslam", "baselines", "grid_hmm_filter"),
    "grid HMM smoother": ("ratslam", "baselines", "grid_hmm"),
    "skeleton HMM filter* (online)": ("ratslam", "baselines", "skeleton_hmm_filter"),
    "skeleton HMM smoother*": ("ratslam", "baselines", "skeleton_hmm"),
    "RatSLAM final map": ("ratslam", "full", "final"),
    "RatSLAM online": ("ratslam", "full", "online"),
    **{f"pose graph{skeleton}{extra}, {part}": (run, mode, key)
       for run, extra in (("pose-graph", ""), ("pose-graph validation", ", validation statistics"),
                          ("pose-graph validation 0.125 s", ", validation statistics, 0.125 s keyframes (proposal)"))
       for mode, skeleton in (("pose_graph", " + skeleton*"), ("pg_no_skeleton", ", no skeleton"))
       for key, part in (("final", "final map"), ("online", "online"))},
}
#: The target's comparisons: label -> (map run, its mode, the offline smoothers with the same information).
TARGETS = {f"{run}{skeleton}": (run, mode, smoothers) for run in VARIANTS if run != "ratslam"
           for mode, skeleton, smoothers in (("pose_graph", "", ("rts_smoother", "grid_hmm", "skeleton_hmm")),
                                             ("pg_no_skeleton", ", no skeleton", ("rts_smoother", "grid_hmm")))}
TARGETS = {"ratslam": ("ratslam", "full", ("rts_smoother", "grid_hmm")), **TARGETS}
#: The decode streams: name -> (--runs-only, description).
STREAMS = {"held_out": (False, "every held-out step"), "runs_only": (True, "--runs-only: the held-out run intervals")}


def map_runs(session: Path, out: Path, bayes: BayesConfig) -> dict:
    """metrics.json of `map --decoder bayes` for each stream and VARIANTS run, by stream then run."""
    runs: dict = {}
    for stream, (runs_only, _) in STREAMS.items():
        runs[stream] = {}
        for k, (name, over) in enumerate(VARIANTS.items()):
            cfg = MapConfig(decoder="bayes", bayes=dataclasses.replace(bayes, running_only=runs_only), **over)
            t0 = time.perf_counter()
            metrics = run_map(session, out / f"map_{stream}_{k}", cfg, progress=False)
            metrics["map_s"] = time.perf_counter() - t0
            metrics["gap"] = median_gap(session, out / f"map_{stream}_{k}")
            runs[stream][name] = metrics
    return runs


def median_gap(session: Path, map_dir: Path, block_s: float = 1.0, draws: int = 2000, seed: int = 0) -> dict:
    """The drawn final map's running median error minus the decodes' (cm, from the run's trajectory.csv and
    decodes.csv), with a 95 % interval from a bootstrap of block_s blocks of running steps (the errors are
    correlated in time, so steps are not resampled one by one): {'gap_cm', 'low_cm', 'high_cm', 'blocks'}."""
    decodes = Decodes.from_csv(map_dir / "decodes.csv")
    trajectory = np.genfromtxt(map_dir / "trajectory.csv", delimiter=",", names=True)
    with Session.load(session) as s:
        running = running_steps(s, decodes, EvalConfig())
    ref = np.c_[decodes.ref_x, decodes.ref_y][running]
    slam = np.linalg.norm(np.c_[trajectory["x"], trajectory["y"]][running] - ref, axis=1)
    raw = np.linalg.norm(np.c_[decodes.x, decodes.y][running] - ref, axis=1)
    block = np.floor((decodes.t[running] - decodes.t[running][0]) / block_s).astype(int)
    members = [np.flatnonzero(block == b) for b in np.unique(block)]
    rng = np.random.default_rng(seed)
    gaps = []
    for _ in range(draws):
        idx = np.concatenate([members[i] for i in rng.integers(0, len(members), len(members))])
        gaps.append(np.median(slam[idx]) - np.median(raw[idx]))
    low, high = np.percentile(gaps, [2.5, 97.5])
    return {"gap_cm": 100 * float(np.median(slam) - np.median(raw)), "low_cm": 100 * float(low),
            "high_cm": 100 * float(high), "blocks": len(members)}


def running_table(runs: dict) -> dict:
    """{stream: {row label: median running error (cm) or None}} from `map_runs`, plus 'running steps'."""
    table = {}
    for stream, by_run in runs.items():
        cells = {"running steps": by_run["ratslam"]["running"]["steps"]}
        for label, (run, where, key) in ROWS.items():
            running = by_run[run]["running"]
            cells[label] = running["baselines"].get(key) if where == "baselines" else running["modes"][where][key]
        table[stream] = cells
    return table


def verdicts(runs: dict) -> dict:
    """{stream: {TARGETS label: the final map's running median, the decodes', the best same-information
    smoother's and whether the target (<= both) is met}}."""
    out = {}
    for stream, by_run in runs.items():
        out[stream] = {}
        for name, (run, mode, smoothers) in TARGETS.items():
            running = by_run[run]["running"]
            final = running["modes"][mode]["final"]
            best = min((s for s in smoothers if running["baselines"].get(s) is not None), key=running["baselines"].get)
            decoded, smooth = running["baselines"]["decoded"], running["baselines"][best]
            out[stream][name] = {"final_cm": final, "decodes_cm": decoded, "best_smoother": best, "smoother_cm": smooth,
                                 "met": bool(final <= decoded and final <= smooth),
                                 "gap": by_run[run]["gap"] if mode == by_run[run]["drawn_mode"] else None}
    return out


def _cell(v) -> str:
    return "-" if v is None else f"{v:.1f}" if isinstance(v, float) else str(v)


def markdown(tables: dict[str, dict]) -> str:
    """One column per (path, stream) of `running_table`s keyed by path."""
    columns = [(path, stream) for path, table in tables.items() for stream in table]
    lines = ["| median error while running (cm) | " + " | ".join(f"{p}, {STREAMS[s][1]}" for p, s in columns) + " |",
             "|---|" + "---|" * len(columns)]
    for label in ["running steps", *ROWS]:
        lines.append(f"| {label} | " + " | ".join(_cell(tables[p][s][label]) for p, s in columns) + " |")
    lines.append("* uses the maze skeleton")
    return "\n".join(lines)


def verdict_markdown(checks: dict[str, dict]) -> str:
    """The target per TARGETS row and (path, stream) of `verdicts` keyed by path: final map / decodes / best smoother."""
    columns = [(path, stream) for path, v in checks.items() for stream in v]
    lines = ["| final map vs decodes and the best smoother (running median, cm) | "
             + " | ".join(f"{p}, {STREAMS[s][1]}" for p, s in columns) + " |", "|---|" + "---|" * len(columns)]
    for name in TARGETS:
        cells = [checks[p][s][name] for p, s in columns]
        lines.append(f"| {name} | " + " | ".join(f"{v['final_cm']:.1f} vs {v['decodes_cm']:.1f} / {v['smoother_cm']:.1f} "
                                                  f"({v['best_smoother']}): {'met' if v['met'] else 'missed'}{_gap(v['gap'])}"
                                                  for v in cells) + " |")
    lines.append("[a, b]: 95 % interval of the final map's median minus the decodes' (cm), a bootstrap of 1-s blocks "
                 "of running steps (the drawn run only: the ablations' trajectories are not written)")
    return "\n".join(lines)


def _gap(gap: dict | None) -> str:
    return "" if gap is None else f" [{gap['low_cm']:+.1f}, {gap['high_cm']:+.1f}]"


def largest_difference(a: dict, b: dict) -> float:
    """The largest |a - b| (cm) over the cells both running tables have."""
    diffs = [abs(a[s][k] - b[s][k]) for s in a for k in ROWS if a[s][k] is not None and b[s].get(k) is not None]
    return max(diffs) if diffs else float("nan")


def first_runs(path: Path, out: Path, n_runs: int) -> Path:
    """A copy of the session at `path` ending where its run n_runs + 1 starts (tracking, spikes and intervals cut
    there), written to `out`: the validation protocol (`--first-runs 14 --test-runs 4` maps runs 11-14 with the
    pose graph's statistics from runs 7-10), which never sees the later runs."""
    from brainslam_ti.recording.session import Tracking, Units

    with Session.load(path) as s:
        runs = np.sort(np.asarray(s.attrs["runs_s"], dtype=float).reshape(-1, 2), axis=0)
        if not 0 < n_runs < len(runs):
            raise SystemExit(f"--first-runs must be between 1 and {len(runs) - 1}, got {n_runs}")
        cut = float(runs[n_runs, 0])
        keep_t, keep_spike = s.tracking.t < cut, s.units.times_s < cut
        attrs = {k: v for k, v in s.attrs.items() if k not in ("runs_s", "rest_s", "trials_s", "trial_side")}
        for key in ("runs_s", "rest_s"):
            spans = np.asarray(s.attrs[key], dtype=float).reshape(-1, 2)
            attrs[key] = spans[spans[:, 1] < cut].tolist()
        cut_session = Session(lfp=None, fs=None, tracking=Tracking(s.tracking.t[keep_t], s.tracking.xy[keep_t]),
                              units=Units(s.units.times_s[keep_spike], s.units.unit[keep_spike], s.units.names,
                                          s.units.quality), maze=s.maze, attrs=attrs)
    cut_session.save(out)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--folder", type=Path, default=Path("data/R042"), help="Neuralynx folder (default data/R042)")
    p.add_argument("--maze", type=Path, default=Path("data/R042/maze.json"), help="maze skeleton JSON")
    p.add_argument("--test-runs", type=int, default=4, help="hold out the last K run intervals (default 4: runs 15-18)")
    p.add_argument("--out", type=Path, default=Path("runs/bench_real"), help="output folder")
    p.add_argument("--no-nwb", action="store_true", help="skip the NWB round trip")
    p.add_argument("--first-runs", type=int, metavar="N",
                   help="use only the recording up to run N (the validation protocol: --first-runs 14 holds out runs "
                   "11-14 and never sees runs 15-18)")
    args = p.parse_args(argv)
    if not args.folder.is_dir():
        p.error(f"no such folder: {args.folder} (a Neuralynx / MClust recording folder)")
    if not args.maze.is_file():
        p.error(f"no such file: {args.maze} (the maze skeleton JSON)")
    if args.test_runs < 1:
        p.error(f"--test-runs must be >= 1, got {args.test_runs}")
    args.out.mkdir(parents=True, exist_ok=True)
    bayes = BayesConfig(test_runs=args.test_runs)
    session = args.out / "r042.h5"
    import_neuralynx(args.folder, session, maze=args.maze)
    if args.first_runs is not None:
        session = first_runs(session, args.out / f"r042_runs1-{args.first_runs}.h5", args.first_runs)
    t0 = time.perf_counter()
    runs = {"Neuralynx": map_runs(session, args.out / "neuralynx", bayes)}
    if not args.no_nwb:
        from brainslam_ti.outputs.nwb import export_nwb
        from brainslam_ti.recording.nwb import import_nwb

        nwb_file, back = args.out / "r042.nwb", args.out / "r042_from_nwb.h5"
        with Session.load(session) as s:
            export_nwb(s, args.out / "neuralynx" / "map_held_out_0", nwb_file)
        import_nwb(nwb_file, back, maze=Maze.from_json(args.maze))
        runs["NWB"] = map_runs(back, args.out / "nwb", bayes)
    tables = {path: running_table(r) for path, r in runs.items()}
    checks = {path: verdicts(r) for path, r in runs.items()}
    first = runs["Neuralynx"]["held_out"]["ratslam"]["source"]["table"]
    scope = "" if args.first_runs is None else f", the recording up to run {args.first_runs} (validation)"
    text = [f"# Real data: R042{scope}, map --decoder bayes --test-runs {args.test_runs}", "",
            f"`PYTHONPATH=. python tools/bench_real.py {' '.join(sys.argv[1:] if argv is None else argv)}`", "",
            f"Held out {first['test_from_s']:.1f}-{first['test_to_s']:.1f} s (the last {args.test_runs} runs; rate maps "
            f"from before), {first['n_units']} units; running = tracked speed >= 5 cm/s inside runs_s; world frame. "
            f"Maps {time.perf_counter() - t0:.0f} s in all.", "", markdown(tables), "", "Target: the final map's "
            "running median <= the decodes' and <= the best offline smoother's with the same information:", "",
            verdict_markdown(checks)]
    statistics = {path: r["held_out"]["pose-graph validation"]["posegraph_statistics"] for path, r in runs.items()}
    text += ["", "Validation statistics (pose graph): " + "; ".join(
        f"{path}: decode s.d. {100 * st['decode_sd_m']:.2f} cm, odometry variance {st['odometry_var_m2ps']:.4f} m^2/s "
        f"(fixed: {100 * PoseGraphConfig.decode_sd_m:.0f} cm, {PoseGraphConfig.odometry_var_m2ps:g}), measured on "
        f"{st['measured_on']}" for path, st in statistics.items())]
    report = {"test_runs": args.test_runs, "first_runs": args.first_runs, "running_median_cm": tables, "target": checks, "posegraph_statistics": statistics,
              "comparison_world_mae": {path: {s: {b: m["comparison"] for b, m in by.items()} for s, by in r.items()}
                                       for path, r in runs.items()}}
    if "NWB" in tables:
        report["largest_difference_cm"] = largest_difference(tables["Neuralynx"], tables["NWB"])
        text += ["", f"Largest difference between the Neuralynx and the NWB path: {report['largest_difference_cm']:.3g} cm"]
    (args.out / "report.md").write_text("\n".join(text) + "\n")
    (args.out / "report.json").write_text(json.dumps(strict_json(report), indent=2))
    print("\n".join(text))
    return 0


if __name__ == "__main__":
    sys.exit(main())
