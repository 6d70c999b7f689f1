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
        [--out runs/bench_real] [--no-nwb]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from brainslam_ti.decoders.spikes.config import BayesConfig
from brainslam_ti.outputs.run_folder import strict_json
from brainslam_ti.pipelines.map import MapConfig, run_map
from brainslam_ti.recording.maze import Maze
from brainslam_ti.recording.neuralynx import import_neuralynx
from brainslam_ti.recording.session import Session
from brainslam_ti.slam.posegraph import PoseGraphConfig

#: The map runs of each stream: name -> MapConfig overrides (the decoder is bayes). The last two measure the pose
#: graph's decode s.d. and odometry variance on the runs before the held-out ones (`--pg-statistics validation`);
#: the 0.125 s keyframes are a proposal chosen on R042's runs 1-14 only (statistics from runs 7-10, maps of runs
#: 11-14: final map 3.9 cm against 4.1 cm with 0.25 s keyframes and 4.35 cm for the decodes).
VARIANTS = {"ratslam": {"backend": "ratslam"}, "pose-graph": {"backend": "pose-graph"},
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
    **{f"pose graph{extra}{skeleton}, {part}": (run, mode, key)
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
            runs[stream][name] = metrics
    return runs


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
                                 "met": bool(final <= decoded and final <= smooth)}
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


def verdict_text(path: str, verdict: dict) -> list[str]:
    return [f"- {path}, {STREAMS[stream][1]}, {name}: final map {v['final_cm']:.1f} cm vs decodes {v['decodes_cm']:.1f} "
            f"and {v['best_smoother']} {v['smoother_cm']:.1f} cm: target {'met' if v['met'] else 'missed'}"
            for stream, by_name in verdict.items() for name, v in by_name.items()]


def largest_difference(a: dict, b: dict) -> float:
    """The largest |a - b| (cm) over the cells both running tables have."""
    diffs = [abs(a[s][k] - b[s][k]) for s in a for k in ROWS if a[s][k] is not None and b[s].get(k) is not None]
    return max(diffs) if diffs else float("nan")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--folder", type=Path, default=Path("data/R042"), help="Neuralynx folder (default data/R042)")
    p.add_argument("--maze", type=Path, default=Path("data/R042/maze.json"), help="maze skeleton JSON")
    p.add_argument("--test-runs", type=int, default=4, help="hold out the last K run intervals (default 4: runs 15-18)")
    p.add_argument("--out", type=Path, default=Path("runs/bench_real"), help="output folder")
    p.add_argument("--no-nwb", action="store_true", help="skip the NWB round trip")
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
    text = [f"# Real data: R042, map --decoder bayes --test-runs {args.test_runs}", "",
            f"Held out {first['test_from_s']:.1f}-{first['test_to_s']:.1f} s (the last {args.test_runs} runs; rate maps "
            f"from before), {first['n_units']} units; running = tracked speed >= 5 cm/s inside runs_s; world frame. "
            f"Maps {time.perf_counter() - t0:.0f} s in all.", "", markdown(tables), "", "Target (final map <= decodes "
            "and <= the best smoother with the same information):", *[line for path, v in checks.items()
                                                                        for line in verdict_text(path, v)]]
    statistics = {path: r["held_out"]["pose-graph validation"]["posegraph_statistics"] for path, r in runs.items()}
    text += ["", "Validation statistics (pose graph): " + "; ".join(
        f"{path}: decode s.d. {100 * st['decode_sd_m']:.2f} cm, odometry variance {st['odometry_var_m2ps']:.4f} m^2/s "
        f"(fixed: {100 * PoseGraphConfig.decode_sd_m:.0f} cm, {PoseGraphConfig.odometry_var_m2ps:g}), measured on "
        f"{st['measured_on']}" for path, st in statistics.items())]
    report = {"test_runs": args.test_runs, "running_median_cm": tables, "target": checks, "posegraph_statistics": statistics,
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
