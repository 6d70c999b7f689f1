"""Held-out pose-graph benchmark: the pose-graph back end (with and without the maze skeleton) beside RatSLAM,
the RTS smoother, the Kalman filter, the grid HMM and the skeleton HMM, all given the same decodes, over seeds
no tuning used.

Seed split: every pose-graph default was chosen on sessions of seeds below 100 (1, 3 and 7); this script
reports seeds from 1000 up. Per seed: a default (`realistic`) session of --minutes (generated if absent, into
--sessions as seed<S>_<M>min.h5, via a temporary file and a rename), its test segment (the last 20 %) decoded
by the oracle with the default `cnn-like` errors at the CNN's 0.125 s step (what `map --decoder oracle` and
tools/bench_slam.py map), then every estimator on that one stream. Each pose graph is compared with the best
baseline given the same information: without the skeleton RTS, the Kalman filter, the decodes and the grid HMM
(smoother offline, forward filter causal; `evaluation.hmm`); with it also the skeleton HMM (map matching) and
the Kalman filter and RTS smoother moved to their nearest skeleton points. World-frame MAE (cm, no alignment) of the
final map (offline) and the online pose (causal). Cost: ms per 0.125-s step of each back end on the same
stream, timed in the same run (RatSLAM full mode with its Taichi pose cells; the pose graph's online iSAM2
pass plus its batch solution), and with --whole also over the whole session. The maze estimate `map --no-skeleton`
writes (`pipelines.map.estimate_maze` on the no-skeleton pose graph's final map) is scored against the true maze
(`recording.maze_fit.compare_mazes`). On the test segment the pose graphs are also run with the decode s.d. and
odometry variance measured on the oracle's stream over the training split (`slam.posegraph.decode_statistics`,
`map --pg-statistics validation`). With --decodes DIR the stream is instead a decoder's own test-segment decodes,
DIR/seed<S>/decodes_test.csv (e.g. the CNN's, written by tools/bench_decoder25.py; with their reference columns);
where they carry the decoder's s.d., the pose graph and the baselines are also run without it (the `no s.d.` rows),
and no statistics are measured (the decoder's training split is not a validation stream). Synthetic data, not rats.

    python tools/bench_posegraph.py [--seeds 5] [--first-seed 1000] [--minutes 25] [--whole]
        [--decodes DIR] [--sessions /work/coord/sessions] [--out bench_posegraph]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

from brainslam_ti.decoders.decodes import Decodes  # noqa: E402
from brainslam_ti.decoders.oracle import OracleConfig, oracle_stream  # noqa: E402
from brainslam_ti.evaluation.baselines import baseline_trajectories  # noqa: E402
from brainslam_ti.pipelines.map import estimate_maze  # noqa: E402
from brainslam_ti.recording.maze_fit import MazeFitError, compare_mazes  # noqa: E402
from brainslam_ti.recording.session import Session  # noqa: E402
from brainslam_ti.runtime.atomic import atomic_path  # noqa: E402
from brainslam_ti.slam.config import PRESETS  # noqa: E402
from brainslam_ti.slam.posegraph import MEASURED_STATISTICS, PoseGraph, PoseGraphConfig, decode_statistics  # noqa: E402
from brainslam_ti.slam.ratslam import RatSLAM  # noqa: E402
from bench_common import cached_session, interval  # noqa: E402

#: Estimators of the report: name -> (label, causal online pose reported too).
ROWS = {"pose_graph": "pose graph + skeleton", "pg_no_skeleton": "pose graph, no skeleton",
        "pg_validation": "pose graph + skeleton, statistics from the training split",
        "pg_no_skeleton_validation": "pose graph, no skeleton, statistics from the training split",
        "ratslam": "RatSLAM (full)", "rts_smoother": "RTS smoother", "rts_on_skeleton": "RTS smoother, projected onto the skeleton",
        "grid_hmm": "grid HMM", "skeleton_hmm": "skeleton HMM (map matching)",
        "pg_no_sd": "pose graph + skeleton, without the decoder's s.d.",
        "pg_no_skeleton_no_sd": "pose graph, no skeleton, without the decoder's s.d.",
        "ratslam_no_sd": "RatSLAM (full), without the decoder's s.d.", "rts_no_sd": "RTS smoother, without the decoder's s.d.",
        "rts_on_skeleton_no_sd": "RTS smoother projected onto the skeleton, without the decoder's s.d.",
        "grid_hmm_no_sd": "grid HMM, without the decoder's s.d.", "skeleton_hmm_no_sd": "skeleton HMM, without the decoder's s.d.",
        "kalman_no_sd": "Kalman filter, without the decoder's s.d.",
        "kalman_on_skeleton_no_sd": "Kalman filter projected onto the skeleton, without the decoder's s.d.",
        "kalman_filter": "Kalman filter", "kalman_on_skeleton": "Kalman filter, projected onto the skeleton",
        "decoded": "decoded"}
#: The baselines each pose graph is compared with: offline for its final map, causal for its online pose, each
#: given the same information (the decodes; and the skeleton for the pose graph that uses it).
BASELINES = {"pose_graph": (("rts_smoother", "rts_on_skeleton", "grid_hmm", "skeleton_hmm"),
                            ("kalman_filter", "kalman_on_skeleton", "decoded", "grid_hmm", "skeleton_hmm")),
             "pg_no_skeleton": (("rts_smoother", "grid_hmm"), ("kalman_filter", "decoded", "grid_hmm"))}
BASELINES["pg_validation"], BASELINES["pg_no_skeleton_validation"] = BASELINES["pose_graph"], BASELINES["pg_no_skeleton"]
#: With a decoder's s.d., each baseline also runs without it, and the better of the two is the one to beat.
NO_SD = {"rts_smoother": "rts_no_sd", "rts_on_skeleton": "rts_on_skeleton_no_sd", "grid_hmm": "grid_hmm_no_sd",
         "skeleton_hmm": "skeleton_hmm_no_sd", "kalman_filter": "kalman_no_sd", "kalman_on_skeleton": "kalman_on_skeleton_no_sd"}


def mae_cm(xy: np.ndarray, ref: np.ndarray) -> float:
    """Mean distance (cm) over the steps with a finite reference (a decoder's labels are NaN where the tracking
    was invalid)."""
    ok = np.all(np.isfinite(ref), axis=1)
    return 100.0 * float(np.mean(np.linalg.norm(xy[ok] - ref[ok], axis=1)))


def timed(run):
    t0 = time.perf_counter()
    out = run()
    return out, time.perf_counter() - t0


def score_stream(decodes, maze, statistics: dict | None = None) -> dict:
    """Every estimator on one decode stream: {name: {'final': cm, 'online': cm}}, ms per step per back end;
    with statistics (`decode_statistics` of a validation stream) also the pose graphs that use them."""
    ref = np.c_[decodes.ref_x, decodes.ref_y]
    n = len(decodes)
    out: dict = {"steps": n}
    pg, pg_s = timed(lambda: PoseGraph(PoseGraphConfig()).run(decodes, maze=maze))
    plain = PoseGraph(PoseGraphConfig(skeleton=False)).run(decodes)
    rat, rat_s = timed(lambda: RatSLAM(PRESETS["full"]).run(decodes, progress=False))
    base, tracks = baseline_trajectories(decodes, np.c_[decodes.x, decodes.y], maze=maze)
    out["pose_graph"] = {"final": mae_cm(pg.slam.map_xy, ref), "online": mae_cm(pg.slam.map_xy_online, ref)}
    out["pg_no_skeleton"] = {"final": mae_cm(plain.slam.map_xy, ref), "online": mae_cm(plain.slam.map_xy_online, ref)}
    out["ratslam"] = {"final": mae_cm(rat.map_xy, ref), "online": mae_cm(rat.map_xy_online, ref)}
    out["rts_smoother"] = {"final": mae_cm(tracks.smoothed, ref)}
    out["rts_on_skeleton"] = {"final": mae_cm(maze.project(tracks.smoothed).xy, ref)}
    for name in ("grid_hmm", "skeleton_hmm"):
        out[name] = {"final": mae_cm(base[name], ref), "online": mae_cm(base[f"{name}_filter"], ref)}
    out["kalman_filter"] = {"online": mae_cm(tracks.filtered, ref)}
    out["kalman_on_skeleton"] = {"online": mae_cm(maze.project(tracks.filtered).xy, ref)}
    out["decoded"] = {"online": mae_cm(np.c_[decodes.x, decodes.y], ref)}
    out["ms_per_step"] = {"pose_graph": 1e3 * pg_s / n, "pose_graph_online": pg.timings["online_ms_per_step"],
                          "ratslam": 1e3 * rat_s / n}
    out["decode_rejected"] = float(np.mean(pg.decode_weight < 0.5))
    if decodes.has_sd:
        bare = replace(decodes, x_sd=None, y_sd=None)
        for name, skeleton in (("pg_no_sd", True), ("pg_no_skeleton_no_sd", False)):
            run = PoseGraph(PoseGraphConfig(skeleton=skeleton)).run(bare, maze=maze).slam
            out[name] = {"final": mae_cm(run.map_xy, ref), "online": mae_cm(run.map_xy_online, ref)}
        rat_bare = RatSLAM(PRESETS["full"]).run(bare, progress=False)
        out["ratslam_no_sd"] = {"final": mae_cm(rat_bare.map_xy, ref), "online": mae_cm(rat_bare.map_xy_online, ref)}
        base_bare, tracks_bare = baseline_trajectories(bare, np.c_[bare.x, bare.y], maze=maze)
        out["rts_no_sd"] = {"final": mae_cm(tracks_bare.smoothed, ref)}
        out["rts_on_skeleton_no_sd"] = {"final": mae_cm(maze.project(tracks_bare.smoothed).xy, ref)}
        out["kalman_no_sd"] = {"online": mae_cm(tracks_bare.filtered, ref)}
        out["kalman_on_skeleton_no_sd"] = {"online": mae_cm(maze.project(tracks_bare.filtered).xy, ref)}
        for name in ("grid_hmm", "skeleton_hmm"):
            out[f"{name}_no_sd"] = {"final": mae_cm(base_bare[name], ref), "online": mae_cm(base_bare[f"{name}_filter"], ref)}
    if statistics is not None:
        measured = {k: statistics[k] for k in MEASURED_STATISTICS}
        for name, skeleton in (("pg_validation", True), ("pg_no_skeleton_validation", False)):
            run = PoseGraph(PoseGraphConfig(skeleton=skeleton, **measured)).run(decodes, maze=maze).slam
            out[name] = {"final": mae_cm(run.map_xy, ref), "online": mae_cm(run.map_xy_online, ref)}
        out["statistics"] = statistics
    try:
        out["maze_estimate"] = compare_mazes(estimate_maze(plain.slam, decodes, plain.inlier_steps()).maze, maze)
    except MazeFitError as err:
        out["maze_estimate"] = {"error": str(err)}
    return out


def run_seed(seed: int, args) -> dict:
    """The scores of one seed, computed unless cached in --out."""
    done = args.out / f"seed{seed}{'_whole' if args.whole else ''}{'_decodes' if args.decodes else ''}.json"
    if done.exists():
        return json.loads(done.read_text())
    print(f"seed {seed} ...", file=sys.stderr, flush=True)
    path = cached_session(args.sessions, seed, args.minutes)
    with Session.load(path) as session:
        if args.decodes:
            test, statistics, whole = Decodes.from_csv(args.decodes / f"seed{seed}" / "decodes_test.csv"), None, None
            if not test.has_reference:
                raise SystemExit(f"{args.decodes}/seed{seed}/decodes_test.csv has no reference columns to score against")
        else:
            test = oracle_stream(session, OracleConfig(), start_s=0.8 * session.duration_s)
            statistics = decode_statistics(oracle_stream(session, OracleConfig(), stop_s=0.8 * session.duration_s))
            whole = oracle_stream(session, OracleConfig()) if args.whole else None
        maze = session.maze
    if maze is None:
        raise SystemExit(f"{path}: the session has no maze skeleton; the bench compares the pose graph with and without it")
    result = {"seed": seed, "test": score_stream(test, maze, statistics)}
    if whole is not None:
        result["whole"] = score_stream(whole, maze)
    args.out.mkdir(parents=True, exist_ok=True)
    with atomic_path(done) as tmp:
        Path(tmp).write_text(json.dumps(result, indent=1))
    return result


def fmt(cell: tuple[float, float], digits: int = 1) -> str:
    mean, half = cell
    return f"{mean:.{digits}f} ± {half:.{digits}f}" if np.isfinite(half) else f"{mean:.{digits}f}"


def report(part: str, runs: list[dict]) -> str:
    seeds = [r["seed"] for r in runs]
    rows = [r[part] for r in runs]
    lines = [f"### {part} ({'last 20 %' if part == 'test' else 'whole session'}), seeds {', '.join(map(str, seeds))}: "
             f"world-frame MAE (cm), mean ± 95 % interval over {len(runs)} seeds; {rows[0]['steps']} steps per seed",
             "", "| estimator | final map (offline) | online pose (causal) | per seed (final; online) |", "|---|---|---|---|"]
    for name, label in ROWS.items():
        if name not in rows[0]:
            continue
        cells = []
        for key in ("final", "online"):
            cells.append(fmt(interval([r[name][key] for r in rows])) if key in rows[0][name] else "-")
        per = "; ".join("/".join(f"{r[name][k]:.1f}" for k in ("final", "online") if k in r[name]) for r in rows)
        lines.append(f"| {label} | {cells[0]} | {cells[1]} | {per} |")
    for name, (offline, causal) in BASELINES.items():
        if name not in rows[0]:
            continue
        offline = tuple(b for base in offline for b in (base, NO_SD.get(base)) if b in rows[0])
        causal = tuple(b for base in causal for b in (base, NO_SD.get(base)) if b in rows[0])
        best_off = [min(r[b]["final"] for b in offline) for r in rows]
        best_causal = [min(r[b]["online"] for b in causal) for r in rows]
        ratio = [r[name]["final"] / b for r, b in zip(rows, best_off)]
        wins = sum(r[name]["final"] < b for r, b in zip(rows, best_off))
        o_ratio = [r[name]["online"] / b for r, b in zip(rows, best_causal)]
        o_wins = sum(r[name]["online"] < b for r, b in zip(rows, best_causal))
        best = [min(offline, key=lambda b: r[b]["final"]) for r in rows]
        lines.append(f"\n{ROWS[name]}: final / best of {', '.join(offline)} (per seed) = {fmt(interval(ratio), 3)} (better on "
                     f"{wins} of {len(rows)} seeds; the best baseline: {', '.join(f'{b} on {best.count(b)}' for b in offline if b in best)}); "
                     f"online / best of {', '.join(causal)} = {fmt(interval(o_ratio), 3)} (better on {o_wins} of {len(rows)})")
    ms = {k: [r["ms_per_step"][k] for r in rows] for k in rows[0]["ms_per_step"]}
    ratio = [p / q for p, q in zip(ms["pose_graph"], ms["ratslam"])]
    lines.append(f"\ncost (ms per 0.125-s step, same stream, same run): pose graph {fmt(interval(ms['pose_graph']), 2)} "
                 f"(its online iSAM2 pass {fmt(interval(ms['pose_graph_online']), 2)}), RatSLAM {fmt(interval(ms['ratslam']), 2)}; "
                 f"pose graph / RatSLAM = {fmt(interval(ratio), 3)}")
    lines.append(f"decode priors the pose graph rejected (GNC weight < 0.5): {fmt(interval([100 * r['decode_rejected'] for r in rows]))} %")
    if "statistics" in rows[0]:
        lines.append("statistics measured on the training split (decode s.d. cm; odometry variance cm^2/s; correlation time s, not "
                     "used) per seed: " + "; ".join(f"{100 * r['statistics']['decode_sd_m']:.1f}, {1e4 * r['statistics']['odometry_var_m2ps']:.0f}, "
                                                   f"{r['statistics']['correlation_s']:.1f}" for r in rows)
                     + f" (fixed: {100 * PoseGraphConfig.decode_sd_m:.1f}, {1e4 * PoseGraphConfig.odometry_var_m2ps:.0f}, "
                     f"{PoseGraphConfig.decode_correlation_s:.1f})")
    lines.append("\nmaze estimate (`map --no-skeleton`'s maze_estimate.json: fit_maze on the no-skeleton pose graph's final "
                 "map while moving, where it kept the decodes) against the true maze, per seed: junctions fitted / true, dead ends fitted / true, "
                 "corridors fitted / true, largest corridor-length error (only when the corridor counts agree), "
                 "track-length error, p90 distance true -> fitted and fitted -> true (cm)")
    for seed, r in zip(seeds, rows):
        m = r["maze_estimate"]
        if "error" in m:
            lines.append(f"- {seed}: no fit ({m['error']})")
            continue
        err = "-" if m["max_corridor_length_error"] is None else f"{100 * m['max_corridor_length_error']:.1f} %"
        lines.append(f"- {seed}: junctions {m['junctions']}/{m['true_junctions']}, dead ends {m['dead_ends']}/{m['true_dead_ends']}, "
                     f"corridors {len(m['corridor_lengths_m'])}/{len(m['true_corridor_lengths_m'])}, corridor length {err}, "
                     f"track length {100 * m['track_length_error']:.1f} %, p90 {m['true_to_fitted_p90_cm']:.1f} / {m['fitted_to_true_p90_cm']:.1f} cm")
    right = sum("error" not in r["maze_estimate"] and r["maze_estimate"]["junctions"] == r["maze_estimate"]["true_junctions"]
                and r["maze_estimate"]["max_corridor_length_error"] is not None and r["maze_estimate"]["max_corridor_length_error"] <= 0.15
                for r in rows)
    lines.append(f"junction count right and every corridor within 15 %: {right} of {len(rows)} seeds")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=5, help="number of held-out seeds (default 5)")
    p.add_argument("--first-seed", type=int, default=1000, help="first seed (default 1000; tuning used seeds < 100)")
    p.add_argument("--minutes", type=float, default=25.0, help="session length in minutes (default 25)")
    p.add_argument("--whole", action="store_true", help="also run every estimator on the whole session (cost target)")
    p.add_argument("--sessions", type=Path, default=Path("bench_posegraph/sessions"),
                   help="folder of cached sessions seed<S>_<M>min.h5 (reused, created when absent)")
    p.add_argument("--out", type=Path, default=Path("bench_posegraph"), help="folder for per-seed results (reused)")
    p.add_argument("--decodes", type=Path, default=None,
                   help="folder of a decoder's test-segment decodes, <DIR>/seed<S>/decodes_test.csv, instead of the oracle stream")
    args = p.parse_args(argv)
    if args.first_seed < 100:
        p.error("--first-seed must be >= 100: seeds below 100 are the tuning seeds")
    if args.whole and args.decodes:
        p.error("--whole needs the oracle stream (a decoder's decodes of its own training split are not a test)")
    if args.seeds < 1 or not args.minutes > 0:
        p.error(f"--seeds must be >= 1 and --minutes > 0, got {args.seeds} and {args.minutes}")
    runs = [run_seed(seed, args) for seed in range(args.first_seed, args.first_seed + args.seeds)]
    parts = [f"Held-out pose-graph benchmark (`python tools/bench_posegraph.py --seeds {args.seeds} --first-seed "
             f"{args.first_seed} --minutes {args.minutes:g}{' --whole' if args.whole else ''}"
             f"{f' --decodes {args.decodes}' if args.decodes else ''}`): realistic sessions, "
             f"{'the decoder' + chr(39) + 's own decodes' if args.decodes else 'oracle decodes with the cnn-like errors'}; synthetic data.",
             report("test", runs)]
    if args.whole:
        parts.append(report("whole", runs))
    text = "\n\n".join(parts)
    print(text)
    with atomic_path(args.out / "report.md") as tmp:
        Path(tmp).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
