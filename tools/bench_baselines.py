"""Held-out bench of the smoothers a SLAM back end must beat, given only the decodes (and the skeleton where named).

For each seed it generates (or reuses, in --sessions) a default realistic session, builds the oracle stream (the
truth plus the default `cnn-like` errors every 0.125 s, `brainslam_ti.decoders.oracle`, as `map --decoder oracle`
and tools/bench_slam.py do) and runs the Kalman filter and its RTS smoother (`evaluation.baselines`), the grid HMM
and the skeleton HMM (`evaluation.hmm`; offline smoother and causal filter) on
  test: the last 20 % of the session alone (the segment `map --segment test` and tools/bench_slam.py score), and
  whole: the whole session;
and prints each one's world-frame MAE (cm, no alignment) per seed, their mean and 95 % t interval, and the CPU
time per step (process time, ms) on the whole session. With --decodes DIR the streams are a decoder's instead of
the oracle's: DIR/seed<S>/decodes_test.csv and decodes_all.csv (as tools/bench_decoder25.py writes them; the
session still gives the maze); decodes that carry a predicted s.d. are smoothed twice, weighed by it (the
default) and not (use_sd off), and the difference (with - without) is tabled too. Seeds from 1000 up are held
out: the HMM defaults were chosen with --tune on tuning seeds below 100. Synthetic data, not rats.

    python tools/bench_baselines.py [--seeds 1000-1004] [--minutes 25] [--sessions bench_baselines/sessions] [--decodes DIR]
    python tools/bench_baselines.py --tune --seeds 1,3 [--part whole] [--rounds 1] [--models grid,skeleton] [--fields ...]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import fields, replace
from pathlib import Path

import numpy as np

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

from brainslam_ti.decoders.decodes import Decodes  # noqa: E402
from brainslam_ti.decoders.oracle import OracleConfig, oracle_stream  # noqa: E402
from brainslam_ti.evaluation.baselines import KalmanConfig, kalman_tracks  # noqa: E402
from brainslam_ti.evaluation.hmm import HmmConfig, grid_hmm, skeleton_hmm  # noqa: E402
from brainslam_ti.recording.maze import Maze  # noqa: E402
from brainslam_ti.recording.session import Session  # noqa: E402
from bench_common import cached_session, interval  # noqa: E402

#: Report columns: label -> (estimator, which of its two tracks).
ESTIMATORS = {"RTS": ("kalman", "offline"), "Kalman": ("kalman", "causal"),
              "grid HMM": ("grid", "offline"), "grid HMM causal": ("grid", "causal"),
              "skel. HMM": ("skeleton", "offline"), "skel. HMM causal": ("skeleton", "causal")}
#: Share of the session before the test segment (that of `map --segment test`).
TRAIN_FRACTION = 0.8
#: Candidate values of the --tune coordinate search, per HmmConfig field (the default is added to each).
TUNE_GRID = {"decode_sd_m": (0.05, 0.07, 0.1, 0.14, 0.2, 0.3), "floor_weight": (0.005, 0.02, 0.1, 0.3),
             "motion_sd_mps": (0.02, 0.05, 0.1, 0.2), "speed_sd_frac": (0.1, 0.15, 0.2, 0.35, 0.5, 0.8, 1.2),
             "jump_rate_hz": (0.01, 0.03, 0.1),
             "jump_duration_s": (2.0, 4.0, 7.0, 14.0), "jump_spread_m": (0.1, 0.2, 0.3, 0.5, 1.0),
             "restart_prob": (1e-12, 1e-30, 1e-60, 1e-100)}


def streams(path: Path) -> tuple[dict[str, Decodes], Maze]:
    """The oracle streams {'test': last 20 %, 'whole': the session} of a session file, and its maze."""
    with Session.load(path) as session:
        start = TRAIN_FRACTION * session.duration_s
        return {"test": oracle_stream(session, OracleConfig(), start_s=start), "whole": oracle_stream(session, OracleConfig())}, session.maze


def decoder_streams(folder: Path, session: Path) -> tuple[dict[str, Decodes], Maze]:
    """A decoder's streams {'test': folder/decodes_test.csv, 'whole': folder/decodes_all.csv} and the session's maze."""
    with Session.load(session) as loaded:
        maze = loaded.maze
    return {"test": Decodes.from_csv(folder / "decodes_test.csv"), "whole": Decodes.from_csv(folder / "decodes_all.csv")}, maze


def run(decodes: Decodes, maze: Maze, grid_cfg: HmmConfig, skeleton_cfg: HmmConfig,
        only: tuple[str, ...] = ("kalman", "grid", "skeleton"), use_sd: bool = True
        ) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, float]]:
    """{estimator: {'offline': (N, 2), 'causal': (N, 2)}} m and {estimator: process time per step (ms)}; use_sd:
    every estimator weighs the decodes by their s.d. (when they carry one)."""
    out, cost = {}, {}
    grid_cfg, skeleton_cfg = replace(grid_cfg, use_sd=use_sd), replace(skeleton_cfg, use_sd=use_sd)
    for name in only:
        start = time.process_time()
        if name == "kalman":
            tracks = kalman_tracks(decodes, KalmanConfig(use_sd=use_sd))
            out[name] = {"offline": tracks.smoothed, "causal": tracks.filtered}
        else:
            result = grid_hmm(decodes, grid_cfg) if name == "grid" else skeleton_hmm(decodes, maze, skeleton_cfg)
            out[name] = {"offline": result.offline_xy, "causal": result.causal_xy}
        cost[name] = 1e3 * (time.process_time() - start) / len(decodes)
    return out, cost


def mae_cm(xy: np.ndarray, decodes: Decodes) -> float:
    """Mean distance (cm) of xy (N, 2) m to the decodes' reference, over the steps where it is finite (a decoder's
    decodes have no reference where the tracking had none)."""
    err = np.linalg.norm(xy - np.c_[decodes.ref_x, decodes.ref_y], axis=1)
    return 100 * float(np.mean(err[np.isfinite(err)]))


def table(title: str, seeds: list[int], rows: dict[int, dict[str, float]], digits: int = 1) -> str:
    head = f"{title:<20}" + "".join(f"{label:>18}" for label in ESTIMATORS)
    lines = [head]
    for seed in seeds:
        lines.append(f"{'seed ' + str(seed):<20}" + "".join(f"{rows[seed][label]:>18.{digits}f}" for label in ESTIMATORS))
    cells = []
    for label in ESTIMATORS:
        mean, half = interval([rows[s][label] for s in seeds])
        cells.append(f"{mean:.{digits}f} ± {half:.{digits}f}" if np.isfinite(half) else f"{mean:.{digits}f}")
    lines.append(f"{'mean ± 95 %':<20}" + "".join(f"{c:>18}" for c in cells))
    return "\n".join(lines)


def bench(args) -> str:
    grid_cfg, skeleton_cfg = HmmConfig(), HmmConfig.skeleton()
    results = {"test": {}, "whole": {}, "ms per step": {}, "test, no s.d.": {}, "whole, no s.d.": {}}
    for seed in args.seeds:
        session = cached_session(args.sessions, seed, args.minutes)
        decodes, maze = decoder_streams(args.decodes / f"seed{seed}", session) if args.decodes else streams(session)
        for part in ("test", "whole"):
            tracks, cost = run(decodes[part], maze, grid_cfg, skeleton_cfg)
            results[part][seed] = {label: mae_cm(tracks[e][k], decodes[part]) for label, (e, k) in ESTIMATORS.items()}
            if part == "whole":
                results["ms per step"][seed] = {label: cost[e] for label, (e, _) in ESTIMATORS.items()}
            if decodes[part].has_sd:
                blind, _ = run(decodes[part], maze, grid_cfg, skeleton_cfg, use_sd=False)
                results[f"{part}, no s.d."][seed] = {label: mae_cm(blind[e][k], decodes[part]) for label, (e, k) in ESTIMATORS.items()}
        print(f"seed {seed} done", file=sys.stderr, flush=True)
    steps = ", ".join(str(s) for s in args.seeds)
    source = f"the decodes of {args.decodes}" if args.decodes else "the cnn-like oracle stream"
    text = [f"Smoothers of {source}, default realistic {args.minutes:g}-min sessions of seeds {steps}; "
            "world-frame MAE (cm), mean ± 95 % t interval; synthetic data.",
            table("test 20 %", args.seeds, results["test"]), table("whole", args.seeds, results["whole"])]
    for part in ("test", "whole"):
        blind = results[f"{part}, no s.d."]
        if len(blind) == len(args.seeds):
            diff = {s: {label: results[part][s][label] - blind[s][label] for label in ESTIMATORS} for s in args.seeds}
            text += [table(f"{part}, no s.d.", args.seeds, blind), table(f"{part}: s.d. - none", args.seeds, diff)]
    text.append(table("ms per step", args.seeds, results["ms per step"], digits=3) +
                "\n(process CPU time on the whole session, the offline and causal tracks computed together; "
                "skel. = uses the maze skeleton)")
    return "\n\n".join(text)


def tune(args) -> str:
    """Coordinate search over TUNE_GRID (args.rounds rounds, from the current defaults) of each of args.models'
    mean offline MAE on the tuning seeds' args.part ('test' or 'whole') streams; only args.fields if given."""
    data = [streams(cached_session(args.sessions, seed, args.minutes)) for seed in args.seeds]
    lines = []
    for name, cfg in (("grid", HmmConfig()), ("skeleton", HmmConfig.skeleton())):
        if name not in args.models:
            continue

        def score(c: HmmConfig) -> float:
            return float(np.mean([mae_cm(run(d[args.part], maze, c, c, (name,))[0][name]["offline"], d[args.part])
                                  for d, maze in data]))

        best = score(cfg)
        for _ in range(args.rounds):
            for field, values in TUNE_GRID.items():
                if (name == "grid" and field == "jump_spread_m") or (args.fields and field not in args.fields):
                    continue
                for value in sorted(set(values) | {getattr(cfg, field)}):
                    trial = replace(cfg, **{field: value})
                    if trial == cfg:
                        continue
                    err = score(trial)
                    print(f"{name} {field}={value}: {err:.2f} cm (best {best:.2f})", file=sys.stderr, flush=True)
                    if err < best:
                        best, cfg = err, trial
        changed = {f.name: getattr(cfg, f.name) for f in fields(cfg)}
        lines.append(f"{name}: {best:.2f} cm with {changed}")
    return "\n".join(lines)


def seed_list(text: str) -> list[int]:
    """'1000-1004' or '1,3,5' as a list of seeds."""
    seeds = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        seeds.extend(range(int(lo), int(hi or lo) + 1))
    return seeds


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default=None, help="seeds, '1000-1004' or '1,3' (default 1000-1004; --tune: 1)")
    p.add_argument("--minutes", type=float, default=25.0, help="session length in minutes (default 25)")
    p.add_argument("--sessions", type=Path, default=Path("bench_baselines/sessions"),
                   help="folder of the generated sessions, seed<S>_<M>min.h5 (reused when there)")
    p.add_argument("--decodes", type=Path, default=None,
                   help="smooth a decoder's streams, DIR/seed<S>/decodes_test.csv and decodes_all.csv, instead of the oracle's")
    p.add_argument("--tune", action="store_true", help="search the HMM defaults on tuning seeds (< 100) instead")
    p.add_argument("--part", choices=("test", "whole"), default="whole", help="--tune: the streams scored (default whole)")
    p.add_argument("--rounds", type=int, default=1, help="--tune: rounds of the coordinate search (default 1)")
    p.add_argument("--models", default="grid,skeleton", help="--tune: comma list of grid and/or skeleton")
    p.add_argument("--fields", default="", help="--tune: comma list of HmmConfig fields searched (default all of TUNE_GRID)")
    args = p.parse_args(argv)
    try:
        args.seeds = seed_list(args.seeds or ("1" if args.tune else "1000-1004"))
    except ValueError:
        p.error(f"--seeds takes '1000-1004' or '1,3', got {args.seeds!r}")
    if not args.seeds or not args.minutes > 0:
        p.error("--seeds must name at least one seed and --minutes must be > 0")
    args.models = [m for m in args.models.split(",") if m]
    args.fields = [f for f in args.fields.split(",") if f]
    if set(args.models) - {"grid", "skeleton"} or set(args.fields) - set(TUNE_GRID) or args.rounds < 1:
        p.error(f"--models takes grid and/or skeleton, --fields some of {', '.join(TUNE_GRID)}, --rounds >= 1")
    if args.tune and max(args.seeds) >= 100:
        p.error("--tune takes tuning seeds below 100 only")
    if not args.tune and min(args.seeds) < 100:
        p.error("the bench reports held-out seeds >= 100 (tuning used seeds below 100)")
    print(tune(args) if args.tune else bench(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
