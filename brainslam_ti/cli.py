"""`brainslam-ti` command line: argument parsing only; every subcommand calls one library function.

Exit codes (`exit_code`): 0 success, 2 a usage error (bad option, missing or misplaced file), 3 bad data (a
session, maze, model or cache file that cannot be used), 130 interrupted (Ctrl-C), 143 terminated (SIGTERM or
SIGHUP), 1 a bug (with its traceback).

Before any work (`check_outputs`): no output (--out, --table, --log-file) may resolve to an input (the same path
or inode, or an existing file inside an input folder), and each output's folder must be writable; map, stress and
batch hold a lock on their --out folder while they run, so a second run on that folder is refused (exit 2).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import traceback
from pathlib import Path
from typing import TYPE_CHECKING

from . import __version__
from .runtime import log
from .runtime.atomic import Terminated, atomic_path, check_interrupted, signals_as_exceptions
from .runtime.lock import folder_lock
from .runtime.paths import check_writable_folder, refuse_output_over_inputs

if TYPE_CHECKING:  # imported where used: the signal handlers are installed before any heavy import
    from .recording.maze import Maze
    from .recording.session import Session


def _checked(convert, kind: str, ok, requirement: str):
    """An argparse type: `convert` the text (`kind` names what it must be), then require `ok(value)`."""

    def parse(text: str):
        try:
            value = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {kind}") from None
        if not ok(value):
            raise argparse.ArgumentTypeError(f"{requirement}, got {text}")
        return value

    return parse


#: argparse types: a finite number > 0; a finite number >= 0; an integer seed in [0, 2**32); a whole number >= 1.
_positive = _checked(float, "a number", lambda v: math.isfinite(v) and v > 0, "must be a positive finite number")
_non_negative = _checked(float, "a number", lambda v: math.isfinite(v) and v >= 0, "must be a finite number >= 0")
_seed = _checked(int, "an integer", lambda v: 0 <= v < 2**32, "a seed must be an integer from 0 to 2**32 - 1")
_count = _checked(int, "a whole number", lambda v: v >= 1, "must be at least 1")


#: The longest --bayes-window (s): a causal window of minutes averages over whole laps, no longer a position.
BAYES_MAX_WINDOW_S = 60.0
_bayes_window = _checked(float, "a number", lambda v: math.isfinite(v) and 0 < v <= BAYES_MAX_WINDOW_S,
                         f"must be a positive number of seconds up to {BAYES_MAX_WINDOW_S:g}")


def _output_file(path: Path, flag: str = "--out") -> Path:
    """`path` unless it is an existing folder (ValueError naming the flag)."""
    if path.is_dir():
        raise ValueError(f"{flag} {path} is a folder; give a file name, e.g. {path / 'decodes.csv'}")
    return path


def _output_folder(path: Path, flag: str = "--out") -> Path:
    """`path` unless it, or a parent, is an existing file (ValueError naming the flag)."""
    for p in (path, *path.parents):
        if p.exists() and not p.is_dir():
            raise ValueError(f"{flag} {path}: {p} is a file, not a folder; give a folder name")
    return path


def _add_device_arg(p: argparse.ArgumentParser, what: str) -> None:
    from .decoders.cnn.device import DEVICES

    p.add_argument("--device", choices=DEVICES, default="cpu",
                   help=f"torch device {what}: auto picks cuda, then mps, then cpu (default cpu, the tested one)")


def _add_cache_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cache-dir", type=Path, default=None, metavar="DIR",
                   help="folder for the feature cache (default: beside the session, or the user cache folder when "
                   "the session's folder is read-only; also $BRAINSLAM_TI_CACHE_DIR)")


def _add_session_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("session", type=Path, help="session file (HDF5, brainslam-ti or BrainSLAM 'Data/*' layout)")
    p.add_argument("--fs", type=_positive, default=None,
                   help="LFP sample rate in Hz, for files with no fs attribute and no Data/Timestamps (a file's own rate "
                   "wins; a different --fs is refused)")
    p.add_argument(
        "--metres-per-unit",
        type=_positive,
        default=1.0,
        help="scale for Data/Pos and Data/Speed of files in camera units, e.g. 0.0029 for 20 px = 58 mm (default 1: metres)",
    )
    _add_maze_arg(p, "maze skeleton JSON used instead of the session's maze attribute (real recordings have none)")


def _add_maze_arg(p: argparse.ArgumentParser, help_text: str) -> None:
    p.add_argument("--maze", type=Path, default=None, metavar="MAZE.json",
                   help=f"{help_text}; format: README 'Maze JSON'")


def _maze(args: argparse.Namespace) -> Maze | None:
    from .recording.maze import Maze

    if args.maze is not None and not args.maze.exists():
        raise FileNotFoundError(f"--maze {args.maze} does not exist")
    return Maze.from_json(args.maze) if args.maze is not None else None


#: `map`'s default training budget (minutes) when no --epochs is given: with decoding and SLAM the whole run
#: stays within 15 min on 2 cores. With --epochs the step count is exact (no time cap unless --train-minutes).
MAP_TRAIN_MINUTES = 10.0


def _add_quiet_arg(p: argparse.ArgumentParser, help_text: str = "no progress bars") -> None:
    p.add_argument("--quiet", action="store_true", help=help_text)


def _add_segment_arg(p: argparse.ArgumentParser, help_text: str) -> None:
    """--segment test|all (default test): what to decode or map."""
    p.add_argument("--segment", choices=("test", "all"), default="test", help=help_text)


def _add_table_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--table", type=Path, default=None, help="decoder table JSON to write (default: OUT's stem + .table.json)")


def _add_mode_arg(p: argparse.ArgumentParser, help_text: str) -> None:
    """--mode: the SLAM mode drawn (a name of the slam presets, default full)."""
    from .slam.config import PRESETS as SLAM_MODES

    p.add_argument("--mode", choices=tuple(SLAM_MODES), default="full", help=help_text)


def _add_run_args(p: argparse.ArgumentParser, seed_help: str) -> None:
    """--seed (what it seeds is `seed_help`) and --quiet."""
    p.add_argument("--seed", type=_seed, default=0, help=f"{seed_help} (default 0)")
    _add_quiet_arg(p)


def _add_training_args(p: argparse.ArgumentParser, minutes_flag: str, minutes: float | None) -> None:
    """--preset, --epochs and the training-time budget (named `minutes_flag`; without --epochs it defaults to
    `minutes`, with --epochs to none, so an asked-for step count is exact)."""
    p.add_argument("--preset", choices=("cpu", "paper"), default="cpu", help="CNN size (default cpu: trains in minutes on 2 cores)")
    p.add_argument("--epochs", type=int, default=None, help="training epochs (default: the preset's)")
    budget = "none: until the epochs are done" if minutes is None else f"{minutes:g}, or none when --epochs is given"
    p.add_argument(minutes_flag, type=float, default=None,
                   help=f"stop training after this many minutes, whichever of epochs and time ends first (default {budget})")
    p.set_defaults(default_minutes=minutes)


def _training_minutes(args: argparse.Namespace, given: float | None) -> float | None:
    """The training-time budget: as given, else none with --epochs (an exact step count), else the default."""
    if given is not None or args.epochs is not None:
        return given
    return args.default_minutes


def _add_backend_arg(p: argparse.ArgumentParser) -> None:
    """--backend: the SLAM back end of `map` and `batch` (brainslam_ti.pipelines.map.BACKENDS)."""
    p.add_argument("--backend", choices=("ratslam", "pose-graph"), default="ratslam",
                   help="SLAM back end: ratslam (pose cells, view cells, experience map; default) or pose-graph (gtsam: "
                   "keyframes, robust decode priors, gated closures weighed by GNC, the maze skeleton as a soft factor; "
                   "runs pose_graph and its ablations, draws pose_graph)")
    p.add_argument("--no-skeleton", dest="skeleton", action="store_false",
                   help="withhold the maze skeleton (the session's or --maze) from the back end and keep it for scoring "
                   "only: the pose graph maps without it and writes maze_estimate.json, a skeleton fitted to its final "
                   "map, scored against the true maze in metrics.json (RatSLAM never uses the skeleton)")
    p.add_argument("--pg-statistics", choices=("auto", "fixed", "validation"), default="auto",
                   help="pose graph: its decode s.d. and odometry variance fixed (defaults tuned on the cnn-like oracle "
                   "stream) or measured before the test segment (--segment test): on the oracle's stream over "
                   "the training split (--decoder oracle), or on the spike decoder's decodes of the --test-runs K runs "
                   "before the held-out ones (else a span as long as the test segment just before it), rate maps from "
                   "before those (--decoder bayes); auto (default): validation for --decoder bayes on the test "
                   "segment where the session has room for it, else fixed")


def _add_noise_arg(p: argparse.ArgumentParser, default: str | None, default_help: str) -> None:
    """--oracle-noise: the error model of an oracle stream, in the syntax of `perturb.parse_noise`."""
    from .decoders.perturb import NOISE_KEYS, NOISE_MODELS

    degrees = [k for k, (_, factor) in NOISE_KEYS.items() if factor != 1.0]
    p.add_argument("--oracle-noise", default=default, metavar="MODEL[:KEY=VALUE,...]",
                   help=f"error model of the oracle decodes, one of {', '.join(NOISE_MODELS)} (cnn-like: fitted to a "
                   "CNN's errors; white: 3 cm, 2 cm/s, 10 deg), with overrides, e.g. cnn-like:tau=8 or "
                   f"white:pos=0.03,speed=0.02,dir=10; keys {', '.join(NOISE_KEYS)} (brainslam_ti.decoders.perturb.NOISE_KEYS); "
                   f"{' and '.join(degrees)} in degrees, the rest in m, s, m/s, 1/s or fractions ({default_help})")


def _add_scheduler_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scheduler", default="processes", metavar="processes|dask|tcp://HOST:PORT",
                   help="where runs execute: processes (a local process pool, default), dask (a local Dask cluster; "
                   "needs the dask extra) or the address of a running Dask scheduler (README 'Sweeps on a cluster')")
    p.add_argument("--jobs", type=_count, default=None,
                   help="worker processes of processes / dask (default: the usable CPUs); a cluster's are its own")


def _open(args: argparse.Namespace) -> Session:
    from .recording.session import Session

    if not args.session.exists():
        raise FileNotFoundError(f"session file {args.session} does not exist")
    return Session.load(args.session, fs=args.fs, metres_per_unit=args.metres_per_unit, maze=_maze(args))


def cmd_fit_maze(args: argparse.Namespace) -> int:
    from .outputs.render import RenderConfig, render_map
    from .recording.maze_fit import MazeFitConfig, fit_maze, running_positions

    with _open(args) as session:
        points = running_positions(session, args.min_speed)
        picture = RenderConfig(y_down=bool(session.attrs.get("y_down", False)))
    fit = fit_maze(points, MazeFitConfig(), name=args.name or args.out.stem)
    report = fit.report()
    doc = {**fit.maze.to_dict(), "fit": {**report, "min_speed_m_s": args.min_speed, "session": str(args.session)}}
    with atomic_path(args.out) as tmp:
        tmp.write_text(json.dumps(doc, indent=1) + "\n")
    if args.plot is not None:
        render_map(args.plot, fit.maze.nodes, fit.maze.edges[:, 0], fit.maze.edges[:, 1], path_xy=points,
                   title=f"{args.out.name}: {report['junctions']} junctions, median {report['median_cm']} cm", cfg=picture)
    print(f"{args.out}: {report['nodes']} nodes, {report['edges']} edges ({report['junctions']} junctions, "
          f"{report['dead_ends']} dead ends), {report['track_length_m']:.2f} m of track; {report['positions']} running "
          f"positions, median distance {report['median_cm']} cm, {100 * report['within_5cm']:.1f} % within 5 cm")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    with _open(args) as session:
        info = session.summary()
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"session      {args.session}")
    minutes = f"{info['duration_s']:.1f} s ({info['duration_s'] / 60:.1f} min)"
    if info["has_lfp"]:
        print(f"duration     {minutes}, {info['n_samples']} samples at {info['fs_hz']:g} Hz")
        regions = ", ".join(f"{k} {v}" for k, v in info["channels_by_region"].items())
        print(f"channels     {info['n_channels']} ({regions})")
    else:
        print(f"duration     {minutes}, no LFP (spikes and tracking only)")
    un = info["units"]
    if un is not None:
        labels = ", ".join(f"{v} {k}" for k, v in un["by_quality"].items())
        print(f"units        {un['n_units']} ({labels}), {un['n_spikes']} spikes, {un['mean_rate_hz']:.2f} Hz mean rate per unit")
    tr = info["tracking"]
    if tr is None:
        print("tracking     none")
    else:
        print(f"tracking     {tr['frames']} frames at {tr['fs_hz']:.2f} Hz, {100 * tr['dropout_fraction']:.1f} % dropouts")
        checks = [f"{info[key]} {label}" for key, label in (("tracking_duplicate_frames", "repeated frames dropped"),
                                                            ("tracking_stuck_frames", "stuck-tracker frames"),
                                                            ("tracking_off_maze_frames", "off-maze frames"))
                  if info.get(key)]
        if checks:
            print(f"checks       {', '.join(checks)} (stuck and off-maze frames are dropouts)")
    for key in ("runs", "rest"):
        if key in info:
            print(f"{key:<12} {info[key]['count']} intervals, {info[key]['total_s']:.1f} s")
    if "intervals" in info:
        print(f"intervals    {', '.join(f'{name} {n}' for name, n in info['intervals'].items())}")
    mz = info["maze"]
    if mz is None:
        print("maze         none")
    else:
        x0, y0, x1, y1 = mz["bbox_m"]
        print(f"maze         {mz['name']}: {mz['length_m']:.2f} m of track, {x1 - x0:.2f} m x {y1 - y0:.2f} m")
    print(f"ground truth {'yes' if info['has_truth'] else 'no'}")
    if info["missing_optional_keys"]:
        print(f"missing      {', '.join(info['missing_optional_keys'])}")
    for key in ("generator_version", "seed", "difficulty"):
        if key in info:
            print(f"{key:<12} {info[key]}")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from .decoders.cnn.train import train_decoder

    _output_file(args.out)
    with _open(args) as session:
        ckpt = train_decoder(session, args.out, preset=args.preset, epochs=args.epochs, minutes=_training_minutes(args, args.minutes),
                             seed=args.seed, progress=not args.quiet, features=args.features, threads=args.threads,
                             device=args.device)
    print(f"model written to {args.out} (best epoch {ckpt['best_epoch']}, {ckpt['elapsed_s'] / 60:.1f} min of training)")
    return 0


def cmd_train_odometry(args: argparse.Namespace) -> int:
    from .decoders.odometry import train_odometry

    with _open(args) as session:
        model = train_odometry(session, args.out, model_path=args.model, progress=not args.quiet)
    print(f"odometry model written to {args.out} (channels {', '.join(model.channels)})")
    return 0


def cmd_decode(args: argparse.Namespace) -> int:
    from .pipelines.decode import decode_and_score
    from .decoders.table import format_table

    if not args.model.exists():
        raise FileNotFoundError(f"model {args.model} does not exist")
    _output_file(args.out)
    if args.table is not None:
        _output_file(args.table, "--table")
    with _open(args) as session:
        _, table = decode_and_score(session, args.model, args.out, segment=args.segment, table_path=args.table,
                                    plots=not args.no_plots, seed=args.seed, progress=not args.quiet,
                                    controls=args.controls, control_steps=args.control_steps, device=args.device)
    track = table.get("track_filter", {}).get("decodes")
    return _report_decodes(args.out, format_table(table) if "cnn" in table else None, "labels",
                           f"the test part through the causal track filter: {track}" if track else None)


def _report_decodes(out, table_text: str | None, reference: str, also: str | None = None) -> int:
    """Print a decoder table (None: the session had no `reference` to score against), where the decodes are and
    `also` (a line on another file written) when given."""
    if table_text is None:
        print(f"decodes written to {out}; the session has no {reference} to score them against")
    else:
        print(table_text)
        print(f"decodes written to {out}")
    if also:
        print(also)
    return 0


def cmd_map(args: argparse.Namespace) -> int:
    from .evaluation.scoring import format_metrics
    from .pipelines.map import MapConfig, run_map
    from .decoders.oracle import OracleConfig
    from .decoders.perturb import parse_noise

    _output_folder(args.out)
    if args.view_cells == "lfp":
        return _map_novel(args)
    cfg = MapConfig(
        backend=args.backend,
        skeleton=args.skeleton,
        pg_statistics=args.pg_statistics,
        decoder=args.decoder,
        oracle=OracleConfig(noise=parse_noise(args.oracle_noise), seed=args.seed),
        segment=args.segment,
        mode=args.mode,
        preset=args.preset,
        epochs=args.epochs,
        train_minutes=_training_minutes(args, args.train_minutes),
        model=args.model,
        device=args.device,
        bayes=_bayes_config(args),
    )
    if args.model is not None and not args.model.exists():
        raise FileNotFoundError(f"model {args.model} does not exist")
    metrics = run_map(args.session, args.out, cfg, fs=args.fs, metres_per_unit=args.metres_per_unit, progress=not args.quiet,
                      maze=_maze(args))
    print(format_metrics(metrics))
    print(f"map written to {args.out / 'map.png'} (metrics: {args.out / 'metrics.json'})")
    return 0


def _add_bayes_args(p: argparse.ArgumentParser) -> None:
    """--bayes-window and --continuity/--no-continuity of the spike decoder (brainslam_ti.decoders.spikes.bayes.BayesConfig)."""
    from .decoders.spikes.config import BayesConfig

    p.add_argument("--units", default=BayesConfig.units, metavar="auto|all|LABEL,...",
                   help="sorted units to decode: auto (the 'good' ones when any unit is labelled good, else all: a file "
                   "without quality labels decodes every unit), all, or quality labels, e.g. good,mua (default "
                   "%(default)s; the choice is logged)")
    p.add_argument("--test-from", type=_non_negative, default=None, metavar="S",
                   help="start of the held-out test segment (s, session clock; rate maps come from before it; default: "
                   "the last 20 %% of the session)")
    p.add_argument("--test-to", type=_positive, default=None, metavar="S", help="end of the test segment (s; default: the end)")
    p.add_argument("--test-runs", type=_count, default=0, metavar="K",
                   help="hold out the last K run intervals (the runs_s attribute: import-neuralynx, or NWB epochs) "
                   "instead, so a long rest at the end is not the test")
    p.add_argument("--bayes-window", type=_bayes_window, default=BayesConfig.window_s, metavar="S",
                   help=f"spike decoder: causal window of the flat-prior decoder in s, at most {BAYES_MAX_WINDOW_S:g} "
                   "(default %(default)s; with the "
                   "continuity prior each 0.125 s step's spikes enter the filter once and the prior carries the past)")
    p.add_argument("--continuity", action=argparse.BooleanOptionalAction, default=BayesConfig.continuity,
                   help="spike decoder: continuity prior along the maze graph (a causal forward filter, random walk "
                   f"{BayesConfig.random_walk_mps} m/s) instead of the flat prior (default on)")
    p.add_argument("--runs-only", action="store_true",
                   help="spike decoder: hand on only the decodes inside the recording's run intervals (the session's "
                   f"'{BayesConfig.epochs_attr}' attribute, from import-neuralynx), e.g. to map the laps without the "
                   "rests on a pedestal off the track")


def _bayes_config(args: argparse.Namespace):
    """The spike decoder's config; a --bayes-window it refuses is a usage error naming the option."""
    from .decoders.spikes.config import BayesConfig, BayesError

    if args.test_runs and (args.test_from is not None or args.test_to is not None):
        raise ValueError("hold out either the last K runs (--test-runs) or a time span (--test-from / --test-to), not both")
    if args.test_from is not None and args.test_to is not None and args.test_to <= args.test_from:
        raise ValueError(f"--test-to ({args.test_to:g} s) must be after --test-from ({args.test_from:g} s)")
    try:
        return BayesConfig(window_s=args.bayes_window, continuity=args.continuity, running_only=args.runs_only,
                           units=args.units, test_from_s=args.test_from, test_to_s=args.test_to, test_runs=args.test_runs)
    except BayesError as exc:
        raise ValueError(f"--bayes-window {args.bayes_window:g}: {exc}") from None


def cmd_decode_bayes(args: argparse.Namespace) -> int:
    from .decoders.spikes.bayes import format_table
    from .pipelines.decode import decode_and_score_spikes

    _output_file(args.out)
    with _open(args) as session:
        _, table = decode_and_score_spikes(session, args.out, _bayes_config(args), segment=args.segment, table_path=args.table,
                                           controls=not args.no_controls, progress=not args.quiet)
    return _report_decodes(args.out, format_table(table) if "bayes" in table else None, "positions")


def _map_novel(args: argparse.Namespace) -> int:
    from .decoders.contrastive import ContrastiveConfig
    from .decoders.familiarity import FamiliarityConfig
    from .pipelines.novel import NovelConfig, format_novel, run_novel_map
    from .slam.viewcells import VectorMatch

    if args.model is None or not args.model.exists():
        raise FileNotFoundError("--view-cells lfp needs --model, a decoder trained on another session (its odometry)")
    familiarity = FamiliarityConfig(embedding=args.embedding, sequence_length=args.sequence_length,
                                    contrastive=ContrastiveConfig(seed=args.seed))
    cfg = NovelConfig(familiarity=familiarity, match=VectorMatch(threshold=args.similarity), alias_seed=args.seed,
                      backend=args.backend)
    with _open(args) as session:
        metrics = run_novel_map(session, args.model, args.out, cfg, progress=not args.quiet, odometry_path=args.odometry,
                                device=args.device)
    print(format_novel(metrics))
    print(f"map written to {args.out / 'map.png'} (metrics: {args.out / 'metrics.json'})")
    return 0


def cmd_stress(args: argparse.Namespace) -> int:
    from .decoders.decodes import Decodes
    from .decoders.oracle import OracleConfig, oracle_decodes
    from .decoders.perturb import Perturbation, parse_noise
    from .runtime.scheduler import check_spec
    from .benches.stress import DEFAULT_GRID, read_grid, run_stress

    if args.decodes is not None and args.oracle_noise is not None:
        raise ValueError("--oracle-noise is the error model of the oracle stream; --decodes are used as they are")
    check_spec(args.scheduler)
    noise = parse_noise(args.oracle_noise) if args.oracle_noise is not None else None
    grid = args.grid.read_text() if args.grid is not None else DEFAULT_GRID
    read_grid(grid, noise)  # a bad grid is refused before the session is read
    _output_folder(args.out)
    with _open(args) as session:
        maze = session.maze
        if maze is None:
            raise ValueError(f"{args.session} has no maze skeleton (no maze attribute): the stress bench needs one for "
                             "its perturbations along the track and its map-shape scores, so nothing was run; pass "
                             "--maze FILE.json")
        if args.decodes is not None:
            decodes, noise = Decodes.from_csv(args.decodes), Perturbation()
        else:
            decodes = oracle_decodes(session, OracleConfig().step_s)
    run = dict(jobs=args.jobs, repeats=args.repeats, noise=noise, progress=not args.quiet, scheduler=args.scheduler)
    if args.search == "bisect":
        from .benches.stress_search import run_search

        found = run_search(decodes, maze, args.out, grid, **run, verdicts=args.verdicts)
        print(f"bisection: {found['runs']} runs (the full grid takes {found['grid_runs']}); results in "
              f"{args.out / 'results.csv'}, break points in {args.out / 'summary.md'} and {args.out / 'search.json'}")
        return 0
    run_stress(decodes, maze, args.out, grid, **run)
    print(f"results in {args.out / 'results.csv'}, break points in {args.out / 'summary.md'}")
    return 0


def cmd_batch(args: argparse.Namespace) -> int:
    from .benches.batch import run_batch
    from .pipelines.map import MapConfig
    from .decoders.oracle import OracleConfig
    from .decoders.perturb import parse_noise
    from .runtime.scheduler import check_spec

    check_spec(args.scheduler)
    _output_folder(args.out)
    cfg = MapConfig(decoder=args.decoder, oracle=OracleConfig(noise=parse_noise(args.oracle_noise), seed=args.seed),
                    segment=args.segment, mode=args.mode, preset=args.preset, epochs=args.epochs,
                    train_minutes=_training_minutes(args, args.train_minutes), model=args.model, backend=args.backend,
                    skeleton=args.skeleton, pg_statistics=args.pg_statistics)
    if args.model is not None and not args.model.exists():
        raise FileNotFoundError(f"model {args.model} does not exist")
    rows = run_batch(args.sessions, args.out, cfg, scheduler=args.scheduler, jobs=args.jobs, progress=not args.quiet,
                     maze=_maze(args))
    print(f"{len({r['session'] for r in rows})} sessions mapped: {args.out / 'summary.csv'}, {args.out / 'errors.png'}, "
          "one folder per session")
    return 0


def cmd_import_nwb(args: argparse.Namespace) -> int:
    from .recording.nwb import import_nwb

    from .recording.tracking_checks import TrackingChecks

    checks = TrackingChecks(stuck_s=args.stuck_s, off_maze_m=args.off_maze_m)
    path = import_nwb(args.nwb, args.out, lfp=args.lfp, position=args.position, electrodes=args.electrodes,
                      maze=_maze(args), metres_per_unit=args.metres_per_unit, checks=checks)
    print(f"session written to {path}")
    return 0


def cmd_import_neuralynx(args: argparse.Namespace) -> int:
    from .recording.neuralynx import import_neuralynx

    if not args.folder.exists():
        raise FileNotFoundError(f"recording folder {args.folder} does not exist")
    if not args.folder.is_dir():
        raise NotADirectoryError(f"recording folder {args.folder} is a file, not a folder")
    path, seconds = import_neuralynx(args.folder, args.out, maze=_maze(args), epoch=args.epoch, quality=args.quality)
    print(f"session written to {path} (read {seconds['read_s']:.1f} s, written {seconds['write_s']:.1f} s)")
    return 0


def cmd_export_nwb(args: argparse.Namespace) -> int:
    from .outputs.nwb import export_nwb

    with _open(args) as session:
        path = export_nwb(session, args.map, args.out, lfp=not args.no_lfp, into=args.into)
    print(f"NWB file written to {path}")
    return 0


def cmd_export_trajectory(args: argparse.Namespace) -> int:
    from .recording.trajectory_csv import export_trajectory

    duration = None if args.minutes is None else 60.0 * args.minutes
    with _open(args) as session:
        path, rows, dropped = export_trajectory(session, args.out, start_s=args.start_s, duration_s=duration)
    print(f"trajectory written to {path} ({rows} rows; {dropped} dropout frames left out, gaps to the reader)")
    return 0


def cmd_stream(args: argparse.Namespace) -> int:
    from .pipelines.stream import StreamConfig, emit_lsl, run_stream

    if args.emit is not None:
        if not args.emit.startswith("lsl:") or len(args.emit) == 4:
            raise ValueError(f"--emit {args.emit!r}: give lsl:STREAM_NAME")
        sent = emit_lsl(args.source, args.emit[4:], speed=args.speed, wait_s=args.wait, fs=args.fs)
        print(f"emitted {sent['seconds']:.1f} s ({sent['samples']} samples) as LSL stream {args.emit[4:]!r}", file=sys.stderr)
        return 0
    if args.model is None:
        raise ValueError("stream needs --model (or --emit lsl:NAME to publish the source instead)")
    cfg = StreamConfig(backend=args.backend, skeleton=args.skeleton, lag_s=args.lag or None, mode=args.mode, speed=args.speed,
                       stop_after_s=args.stop_after, max_seconds=args.max_seconds,
                       status_interval_s=0.0 if args.quiet else args.status_interval, threads=args.threads)
    run_stream(args.model, args.source, args.sink, cfg, summary_path=args.summary, fs=args.fs,
               report=lambda line: print(line, file=sys.stderr, flush=True), maze=_maze(args))
    return 0


def _add_info_command(sub) -> None:
    """The `info` subcommand."""
    p = sub.add_parser("info", help="summarise a session file", description="Print duration, sample rate, channels by region, tracking, maze and ground truth of a session file.")
    _add_session_args(p)
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=cmd_info)


def _add_fit_maze_command(sub) -> None:
    """The `fit-maze` subcommand."""
    p = sub.add_parser("fit-maze", help="fit a maze skeleton to a session's running positions",
                       description="Fit a maze skeleton (nodes and straight edges, the maze JSON format) to the "
                       "tracked positions while the rat runs: occupancy image, thinning, corridors and junctions, "
                       "robust refinement. Prints the fit (median distance, share within 5 cm).")
    _add_session_args(p)
    p.add_argument("--out", type=Path, required=True, help="maze JSON to write (written atomically)")
    p.add_argument("--plot", type=Path, default=None, metavar="PNG", help="also draw the fit over the positions")
    p.add_argument("--min-speed", type=_positive, default=0.05, metavar="M/S",
                   help="positions count while the smoothed speed exceeds this (m/s, default %(default)s)")
    p.add_argument("--name", default=None, help="maze name (default: the output file's stem)")
    p.set_defaults(func=cmd_fit_maze)


def _add_train_command(sub) -> None:
    """The `train` subcommand."""
    p = sub.add_parser(
        "train",
        help="train the CNN decoder on the first 80 %% of a session",
        description="Compute (or reuse cached) wavelet features and train the CNN decoder on the training part of "
        "a session (first 80 %%). Rerunning with the same --out resumes from the last finished epoch.",
    )
    _add_session_args(p)
    p.add_argument("--out", type=Path, required=True, help="checkpoint file to write, e.g. model.pt")
    _add_training_args(p, "--minutes", None)
    p.add_argument("--features", choices=("mindmap", "paper"), default="mindmap",
                   help="window preset: mindmap (64 frames of 250-sample power) or paper (64 raw samples); default mindmap")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: the usable CPUs less one, at least one; OpenMP threads spin when a core is busy)")
    _add_device_arg(p, "to train on")
    _add_cache_arg(p)
    _add_run_args(p, "seed of weights, batches and noise")
    p.set_defaults(func=cmd_train)


def _add_train_odometry_command(sub) -> None:
    """The `train-odometry` subcommand."""
    p = sub.add_parser(
        "train-odometry",
        help="fit the cortical odometry model (speed, direction) that transfers to other environments",
        description="Fit ridge regression from the band power of the PFC and PC channels (speed and direction "
        "cells; no place cells) to speed and travel direction on the training part of a session with labels, "
        "for map --view-cells lfp --odometry on a session of another environment.",
    )
    _add_session_args(p)
    p.add_argument("--out", type=Path, required=True, help="model file to write (.npz)")
    p.add_argument("--model", type=Path, default=None, help="CNN checkpoint whose feature parameters and normalisation to use")
    _add_cache_arg(p)
    _add_quiet_arg(p)
    p.set_defaults(func=cmd_train_odometry)


def _add_decode_command(sub) -> None:
    """The `decode` subcommand."""
    p = sub.add_parser(
        "decode",
        help="decode a session with a trained model and score it",
        description="Decode every window of the test 20 % (or all) of a session, write t, x, y, speed, direction "
        "and the reference values to a CSV, and print and save the decoder table (location / direction / speed MAE "
        "beside a ridge baseline and, with --controls, a time-shifted-label control) with direction histograms and "
        "a position plot. The test part's positions through a causal track filter (the skeleton HMM's forward "
        "filter on a maze fitted to the training labels) go to OUT's stem + .track.csv and the table's track row "
        "(better than the decodes on the 25-min benches, worse on short runs of a weakly trained decoder).",
    )
    _add_session_args(p)
    p.add_argument("--model", type=Path, required=True, help="checkpoint from brainslam-ti train")
    p.add_argument("--out", type=Path, required=True, help="decodes CSV to write")
    _add_segment_arg(p, "windows to decode (default test)")
    _add_table_arg(p)
    p.add_argument("--no-plots", action="store_true", help="skip the direction-histogram and position PNGs")
    p.add_argument("--controls", action="store_true",
                   help="also train the control (the model's preset and training settings on training labels shifted "
                   "circularly in time by >= 60 s, the least correlated such shift) into OUT's stem + .control.pt and "
                   "add its row: a second training run")
    p.add_argument("--control-steps", type=int, default=None,
                   help="optimiser steps of the control (default: the steps the model was trained for)")
    _add_device_arg(p, "to decode (and train the control) on")
    _add_cache_arg(p)
    _add_run_args(p, "seed of the control's training")
    p.set_defaults(func=cmd_decode)


def _add_map_command(sub) -> None:
    """The `map` subcommand."""
    p = sub.add_parser(
        "map",
        help="decode a session and run RatSLAM: map, trajectory, metrics",
        description="Preprocess a session, train the CNN decoder on the first 80 %% (cached in OUT) or use --model, "
        "decode, run RatSLAM in every mode (full, its ablations no_loop_closure, no_priors and odometry_only, and the "
        "paper's system) beside baselines given the same decodes (Kalman filter, its RTS smoother, the SLAM's front "
        "end), score each trajectory in the world frame and after a rigid fit, and write map.png, map_raw.png, "
        "experience_map.json and .g2o, trajectory.csv, trajectory.tum, trajectory_online.tum, reference.tum, "
        "decodes.csv, metrics.json and report.png into OUT.",
    )
    _add_session_args(p)
    p.add_argument("--out", type=Path, required=True, help="output folder (created; files appear only when the run succeeds)")
    p.add_argument("--model", type=Path, default=None, help="trained decoder checkpoint (skips training)")
    p.add_argument("--decoder", choices=("cnn", "oracle", "bayes"), default="cnn",
                   help="cnn: the trained decoder; oracle: the session's ground truth every 0.125 s (the CNN's step) "
                   "with --oracle-noise; bayes: the Bayesian decoder of sorted spikes (Units/, or a synthetic "
                   "session's hpc cells; no LFP needed) with rate maps from the first 80 %% (default cnn)")
    _add_noise_arg(p, "cnn-like", "default cnn-like")
    _add_bayes_args(p)
    _add_segment_arg(p, "map the test 20 %% (default, for either decoder) or the whole session (oracle; slow on long sessions)")
    _add_backend_arg(p)
    _add_mode_arg(p, "RatSLAM mode drawn in map.png and report.png (default full); every mode is in metrics.json")
    _add_training_args(p, "--train-minutes", MAP_TRAIN_MINUTES)
    p.add_argument("--view-cells", choices=("decoded", "lfp"), default="decoded",
                   help="decoded: view cells match decoded positions (default); lfp: a novel maze, mapped from LFP alone: "
                   "odometry from --odometry (else --model's heads; both trained on another session), view cells matching LFP "
                   "familiarity templates, "
                   "no decoded positions; the session's tracking and Data/Pos, Speed, Direction* are never read")
    p.add_argument("--odometry", type=Path, default=None,
                   help="lfp view cells: odometry model from train-odometry on the session --model was trained on "
                   "(default: the CNN's speed and direction heads)")
    p.add_argument("--embedding", choices=("cnn", "tc", "bandpower"), default="cnn",
                   help="lfp view cells' templates: cnn (the model's penultimate layer, default), tc (time-contrastive "
                   "encoder fitted on this session) or bandpower (band-power population vector)")
    p.add_argument("--similarity", type=float, default=0.6, help="lfp view cells: cosine similarity that matches (default %(default)s)")
    p.add_argument("--sequence-length", type=int, default=8,
                   help="lfp view cells: templates matched as a sequence of this many points 5 cm apart (default %(default)s)")
    _add_device_arg(p, "to train and decode the CNN on (--decoder cnn; with --view-cells lfp, to decode the session)")
    _add_cache_arg(p)
    _add_run_args(p, "seed of the oracle noise (with --view-cells lfp: of the tc encoder)")
    p.set_defaults(func=cmd_map)


def _add_decode_bayes_command(sub) -> None:
    """The `decode-bayes` subcommand."""
    p = sub.add_parser(
        "decode-bayes",
        help="decode position, speed and direction from sorted spikes (Bayesian decoder) and score it",
        description="Fit rate maps along the maze graph from the first 80 % of a session's spikes (Units/, or a "
        "synthetic session's hpc cells) and tracking, decode every 0.125 s of the test 20 % (or all) with a "
        "Poisson likelihood (flat prior over a causal window, or a continuity prior along the graph), write t, x, "
        "y, speed, direction and the reference values to a CSV and print and save the decoder table (both priors "
        "and a time-shifted-label control). Needs a maze skeleton (--maze); no LFP needed.",
    )
    _add_session_args(p)
    p.add_argument("--out", type=Path, required=True, help="decodes CSV to write")
    _add_segment_arg(p, "steps to decode (default test; 'all' decodes the training part with its own rate maps too)")
    _add_table_arg(p)
    p.add_argument("--no-controls", action="store_true",
                   help="skip the time-shifted-label control (rate maps from training positions shifted by >= 60 s)")
    _add_bayes_args(p)
    _add_quiet_arg(p)
    p.set_defaults(func=cmd_decode_bayes)


def _add_stress_command(sub) -> None:
    """The `stress` subcommand."""
    p = sub.add_parser(
        "stress",
        help="run SLAM over a grid of perturbed decode streams and find where the map breaks",
        description="Perturb a decode stream (the session's ground truth every 0.125 s with the oracle's error "
        "model, as map --decoder oracle makes it, or --decodes from a map run as they are) along each grid axis, "
        "on top of that stream, run RatSLAM for every cell and repeat, and write results.csv, curve and heat-map "
        "PNGs and summary.md into OUT. Finished runs are kept: rerun the same command to resume.",
    )
    _add_session_args(p)
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--grid", type=Path, default=None, help="grid TOML (default: brainslam_ti.benches.stress.DEFAULT_GRID)")
    p.add_argument("--decodes", type=Path, default=None, help="decodes.csv from a map run instead of the ground truth")
    _add_scheduler_args(p)
    p.add_argument("--repeats", type=_count, default=None, help="seeds per configuration (default: the grid's, 3)")
    p.add_argument("--search", choices=("grid", "bisect"), default="grid",
                   help="grid: every cell of every sweep (default); bisect: per axis, the mildest value at which the map "
                   "breaks, by bisection over the axis's values (to one grid step) with the other axes at the baseline, "
                   "each probe's repeats stopped once its verdict is known (fewer runs; search.json)")
    p.add_argument("--verdicts", choices=("confident", "exact"), default="confident",
                   help="with --search bisect, when a probe stops: confident (default): when its verdict is certain or "
                   "predicted with 99 %% confidence from the pooled run-to-run spread; exact: only when no further "
                   "repeat can change it (a hold then takes every repeat)")
    _add_noise_arg(p, None, "default: the grid's [baseline] noise, cnn-like in the default grid")
    _add_quiet_arg(p, "no progress bar")
    p.set_defaults(func=cmd_stress)


def _add_batch_command(sub) -> None:
    """The `batch` subcommand."""
    p = sub.add_parser(
        "batch",
        help="run map over many sessions and summarise them in one table",
        description="Run brainslam-ti map on every session (into OUT/<session name>/, as map writes it) on one "
        "scheduler, then write OUT/summary.csv (one row per session and SLAM mode, map's metrics) and OUT/errors.png "
        "(each trajectory's MAE across sessions). A session whose folder holds metrics.json is done: rerun the "
        "same command to resume.",
    )
    p.add_argument("sessions", type=Path, nargs="+", metavar="SESSION", help="session files")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--decoder", choices=("cnn", "oracle"), default="cnn",
                   help="cnn: a decoder trained per session (or --model); oracle: ground truth with --oracle-noise (default cnn)")
    p.add_argument("--model", type=Path, default=None, help="one trained decoder checkpoint for every session (skips training)")
    _add_noise_arg(p, "cnn-like", "default cnn-like")
    _add_segment_arg(p, "stretch to map (default test, the last 20 %%)")
    _add_mode_arg(p, "SLAM mode drawn in each map.png (default full)")
    _add_backend_arg(p)
    _add_training_args(p, "--train-minutes", MAP_TRAIN_MINUTES)
    _add_maze_arg(p, "one maze skeleton JSON for every session, instead of each session's maze attribute")
    _add_scheduler_args(p)
    _add_run_args(p, "seed of the oracle noise")
    p.set_defaults(func=cmd_batch)


def _add_import_nwb_command(sub) -> None:
    """The `import-nwb` subcommand."""
    p = sub.add_parser(
        "import-nwb",
        help="convert an NWB file (LFP, electrodes, position, units) into a session file",
        description="Write a session file from an NWB file: an ElectricalSeries (processing/ecephys/LFP preferred, else "
        "acquisition; int16 with conversion/offset becomes float32 microvolts, streamed in blocks), electrode groups "
        "and locations as channel names and regions (CA1/hippocampus -> hpc, prefrontal -> pfc, parietal -> pc), a "
        "Position SpatialSeries (m, cm or mm) as Tracking/, a CompassDirection as Data/Theta and the Units table as "
        "Units/ (a file with units and no LFP gives a spikes-only session), and the epochs, trials and other "
        "TimeIntervals as run and rest intervals (labels or tags naming run / task / maze or rest / sleep). Times start "
        "at the LFP's first sample, or for a spikes-only file at its first frame, spike or interval (the shift is kept "
        "as the nwb_start_time_s attribute). Needs the nwb extra.",
    )
    p.add_argument("nwb", type=Path, help="NWB file to read")
    p.add_argument("--out", type=Path, required=True, help="session file to write (HDF5; written atomically)")
    p.add_argument("--lfp", default=None, metavar="NAME", help="ElectricalSeries name or path, when the file has several")
    p.add_argument("--position", default=None, metavar="NAME", help="SpatialSeries name or path, when the file has several")
    p.add_argument("--electrodes", default=None, metavar="ROWS|REGION",
                   help="channels to keep: electrode-table rows and ranges and/or region or location names, "
                   "comma-separated, e.g. 0-15,32 or hpc,pfc (default all)")
    p.add_argument("--metres-per-unit", type=_positive, default=None, metavar="M",
                   help="metres per unit of a position SpatialSeries in pixels or other camera units, e.g. 0.0029 "
                   "(a series in m, cm or mm needs none)")
    p.add_argument("--stuck-s", type=_non_negative, default=10.0, metavar="S",
                   help="a position exactly constant for this long is a stuck tracker, its frames become dropouts "
                   "(s, default %(default)s; 0 = keep them). Exactly repeated frames are dropped; info shows the counts")
    p.add_argument("--off-maze-m", type=_non_negative, default=0.0, metavar="M",
                   help="positions farther than this from the --maze skeleton become dropouts (m, default 0: no check)")
    _add_maze_arg(p, "maze skeleton JSON to store in the session")
    p.set_defaults(func=cmd_import_nwb)


def _add_import_neuralynx_command(sub) -> None:
    """The `import-neuralynx` subcommand."""
    p = sub.add_parser(
        "import-neuralynx",
        help="convert a Neuralynx / MClust folder (sorted units, video tracking, keys) into a spikes-only session",
        description="Write a session file without LFP from a van der Meer lab style folder (e.g. data/R042): MClust "
        "units (tfiles/*.t 'good', *._t 'poor') as Units/, the Neuralynx video (*.nvt, or a zip holding it, streamed) "
        "as Tracking/ in metres (the keys file's pixel-per-cm factors; lost frames NaN), trial, run and rest "
        "intervals as the attributes trials_s, trial_side, runs_s and rest_s. Times start at 0 s at the epoch's "
        "start (the Cheetah time of that start is the neuralynx_t0_s attribute). Written atomically.",
    )
    p.add_argument("folder", type=Path, metavar="DIR", help="recording folder: tfiles/, *VT1.zip or *.nvt, *keys.m, *metadata.mat")
    p.add_argument("--out", type=Path, required=True, help="session file to write (HDF5; written atomically)")
    _add_maze_arg(p, "maze skeleton JSON to store in the session (default: DIR/maze.json when present)")
    p.add_argument("--epoch", choices=("task", "all"), default="task",
                   help="task: the keys file's task interval (default); all: the whole video")
    p.add_argument("--quality", choices=("good", "all"), default="good",
                   help="good: the well-isolated .t units only (default); all: the ._t ones too")
    p.set_defaults(func=cmd_import_neuralynx)


def _add_export_nwb_command(sub) -> None:
    """The `export-nwb` subcommand."""
    p = sub.add_parser(
        "export-nwb",
        help="write a session and a map run's decodes and SLAM trajectory as a new NWB file",
        description="Write a new NWB file: the session's LFP (processing/ecephys/LFP) and tracking "
        "(processing/behavior), and in the 'brainslam' processing module the decodes (DIR/decodes.csv) and the SLAM "
        "trajectory (DIR/trajectory.csv) as SpatialSeries in metres and radians, on the clock of the NWB file the "
        "session was imported from. Written atomically. Needs the nwb extra.",
    )
    _add_session_args(p)
    p.add_argument("--map", type=Path, required=True, metavar="DIR", help="output folder of brainslam-ti map")
    p.add_argument("--out", type=Path, required=True, help="NWB file to write")
    p.add_argument("--no-lfp", action="store_true", help="leave the LFP out (behaviour only)")
    p.add_argument("--into", type=Path, default=None, metavar="INPUT.nwb",
                   help="write OUT as a copy of this NWB file (e.g. the one the session was imported from) with the "
                   "brainslam module added, instead of a new file (its LFP and tracking are kept as they are)")
    p.set_defaults(func=cmd_export_nwb)


def _add_export_trajectory_command(sub) -> None:
    """The `export-trajectory` subcommand."""
    p = sub.add_parser(
        "export-trajectory",
        help="write a session's tracking as a t,x,y CSV (s, m) for python -m synth.generate --trajectory",
        description="Write the session's head tracking (Tracking/t, Tracking/xy) as a CSV with header t,x,y in "
        "seconds on the session's clock and metres, leaving dropout frames out. Written atomically. The synthetic "
        "generator's --trajectory synthesises cells and LFP along it.",
    )
    _add_session_args(p)
    p.add_argument("--out", type=Path, required=True, help="CSV file to write")
    p.add_argument("--start-s", type=float, default=0.0, metavar="S", help="first time to export, s on the session's "
                   "clock (default %(default)s)")
    p.add_argument("--minutes", type=_positive, default=None, help="minutes to export from --start-s (default: to the end)")
    p.set_defaults(func=cmd_export_trajectory)


def _add_stream_command(sub) -> None:
    """The `stream` subcommand (online mode)."""
    p = sub.add_parser(
        "stream",
        help="online mode: LFP in (a replayed file or an LSL stream), pose out every step",
        description="Decode and map as the LFP arrives: per 0.125 s step only the new wavelet frames, one CNN "
        "forward on the newest window and one back-end step (RatSLAM, or the pose graph: one iSAM2 update per "
        "keyframe); the online pose equals map's (--segment all, same --backend) on the same file and model. "
        "Each pose is written when the window's last sample plus the wavelet's reach (~2.8 s) has arrived. "
        "A summary of compute latency (p50, p99, max, steps late) and faults is printed at exit and written to "
        "--summary (default FILE.summary.json beside a csv sink). Ctrl-C or SIGTERM flush and close (exit 130 / 143); "
        "a source that stops or a gap too long to bridge ends it with a named error (exit 3), what was written intact. "
        "LSL needs the stream extra (pip install 'brainslam-ti[stream]') and reads its scope from LSLAPICFG (README: LSL).",
    )
    p.add_argument("--model", type=Path, default=None, help="decoder checkpoint from brainslam-ti train or map")
    p.add_argument("--source", required=True, metavar="SOURCE",
                   help="replay:SESSION.h5 (the file's LFP in 1-step chunks) or lsl:STREAM_NAME (an LSL inlet)")
    p.add_argument("--sink", default="stdout", metavar="SINK",
                   help="csv:FILE, stdout or lsl:NAME (an outlet of the pose rows) (default stdout)")
    p.add_argument("--speed", type=_positive, default=None, metavar="X",
                   help="replay at X times real time (default: as fast as possible)")
    p.add_argument("--backend", choices=("ratslam", "pose-graph"), default="ratslam",
                   help="SLAM back end, as map's: ratslam (default) or pose-graph (its online pass: iSAM2, the pose's "
                   "s.d. from the newest node's marginal covariance, the pose moved onto the maze skeleton)")
    p.add_argument("--no-skeleton", dest="skeleton", action="store_false",
                   help="pose graph: do not use the maze skeleton (--maze, or a replayed file's maze attribute)")
    _add_maze_arg(p, "pose graph: maze skeleton JSON used instead of a replayed file's maze attribute (an LSL source "
                  "has none)")
    p.add_argument("--lag", type=_non_negative, default=60.0, metavar="S",
                   help="pose graph: keep the nodes of the last S seconds in iSAM2, older ones marginalised, so the cost "
                   "per keyframe and the graph stay bounded (default %(default)s; 0: keep every node, as map, at a cost "
                   "that grows with the time travelled)")
    _add_mode_arg(p, "RatSLAM's SLAM mode (default full)")
    p.add_argument("--summary", type=Path, default=None, metavar="FILE.json", help="where to write the summary JSON")
    p.add_argument("--max-seconds", type=_positive, default=None, metavar="S", help="stop after S s of signal")
    p.add_argument("--stop-after", type=_positive, default=5.0, metavar="S",
                   help="a source silent for S s of wall time has stopped: end with an error (default %(default)s)")
    p.add_argument("--status-interval", type=_positive, default=2.0, metavar="S",
                   help="seconds between live status lines on stderr (default %(default)s)")
    p.add_argument("--threads", type=_count, default=None, help="torch threads (default: usable CPUs less one)")
    p.add_argument("--fs", type=_positive, default=None, help="sample rate (Hz) of a replayed file without one")
    p.add_argument("--emit", default=None, metavar="lsl:NAME",
                   help="test source: publish --source (a replay) as the LSL stream NAME instead of decoding")
    p.add_argument("--wait", type=_positive, default=30.0, metavar="S",
                   help="--emit: seconds to wait for an inlet before giving up (default %(default)s)")
    _add_quiet_arg(p, "no live status lines")
    p.set_defaults(func=cmd_stream)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="brainslam-ti",
        description="SLAM on rat LFP: wavelet CNN decoding of position, speed and direction, and a RatSLAM back end.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for add in (_add_info_command, _add_fit_maze_command, _add_train_command, _add_train_odometry_command, _add_decode_command, _add_map_command,
                _add_decode_bayes_command, _add_stress_command, _add_batch_command, _add_import_nwb_command,
                _add_import_neuralynx_command, _add_export_nwb_command, _add_export_trajectory_command,
                _add_stream_command):
        add(sub)
    for p in sub.choices.values():
        p.add_argument("-v", "--verbose", action="count", default=0, help="log more: -v info, -vv debug (default: warnings)")
        p.add_argument("--log-file", type=Path, default=None, metavar="FILE", help="also log everything (debug up) to FILE, appended")
    return parser


def _bad_data_errors() -> tuple[type[BaseException], ...]:
    from .decoders.spikes.config import BayesError
    from .decoders.cnn.checkpoint import DecoderError
    from .features.compute import FeatureError
    from .recording.neuralynx import NeuralynxError
    from .benches.stress import GridError
    from .decoders.odometry import OdometryError
    from .recording.nwb import NwbDataError
    from .decoders.decodes import DecodesError
    from .recording.maze import MazeError
    from .recording.session import SessionError

    return (SessionError, FeatureError, DecoderError, MazeError, GridError, NeuralynxError, BayesError, OdometryError,
            NwbDataError, DecodesError)


#: Exceptions that are a usage error (exit 2): a bad option value or a missing / misplaced file.
USAGE_ERRORS = (ValueError, FileNotFoundError, IsADirectoryError, NotADirectoryError, FileExistsError, PermissionError)


def exit_code(exc: BaseException) -> int:
    """The exit code of a command that raised `exc` (module docstring): the one place errors map to codes."""
    if isinstance(exc, KeyboardInterrupt):
        return 130
    if isinstance(exc, Terminated):
        return 128 + exc.signum
    if isinstance(exc, _bad_data_errors()):
        return 3
    if isinstance(exc, USAGE_ERRORS):
        return 2
    if isinstance(exc, OSError):  # an unreadable or corrupt file (h5py reports those as OSError)
        return 3
    return 1


#: The options that name something a command writes; every other path option or argument is an input.
OUTPUT_OPTIONS = {"out": "--out", "table": "--table", "plot": "--plot", "log_file": "--log-file"}
#: Names of the positional inputs in messages (options are named by their flag).
INPUT_NAMES = {"session": "session", "sessions": "session", "nwb": "NWB file", "folder": "recording folder"}


def check_outputs(args: argparse.Namespace) -> None:
    """Before any work: no output of the command resolves to one of its inputs, and each output's folder can be
    written (brainslam_ti.runtime.paths). --cache-dir is neither: the cache may live beside the session."""
    inputs = []
    for name, value in vars(args).items():
        if name in OUTPUT_OPTIONS or name == "cache_dir":
            continue
        for path in value if isinstance(value, list) else [value]:
            if isinstance(path, Path):
                inputs.append((INPUT_NAMES.get(name, f"--{name.replace('_', '-')}"), path))
    for name, flag in OUTPUT_OPTIONS.items():
        out = getattr(args, name, None)
        if out is not None:
            refuse_output_over_inputs(out, inputs, flag, replaces=name != "log_file")  # a log is appended to
            check_writable_folder(out if out.is_dir() else out.parent, flag, out)


#: Commands that write many files into an --out folder, and resume there: one run at a time per folder.
LOCKED_COMMANDS = ("map", "stress", "batch")


def _output_lock(args: argparse.Namespace):
    """The lock of the --out folder for the commands of LOCKED_COMMANDS (brainslam_ti.runtime.lock), else none."""
    if args.command in LOCKED_COMMANDS:
        return folder_lock(args.out, args.command)
    return contextlib.nullcontext()


def main(argv: list[str] | None = None) -> int:
    """Run a command; returns its exit code (module docstring). The signal handlers come first, before the
    parser's imports (torch, scipy: a second), so a signal at any point after the start ends the run by code."""
    try:
        with signals_as_exceptions():
            try:
                parser = build_parser()
            except Exception:  # a library that turned the signal's exception into its own (numpy: ImportError)
                check_interrupted()
                raise
            return _run(parser.parse_args(argv))
    except (KeyboardInterrupt, Terminated) as exc:  # while the parser was being built
        code = exit_code(exc)
        print(f"brainslam-ti: {'interrupted' if code == 130 else exc}", file=sys.stderr)
        return code


def _run(args: argparse.Namespace) -> int:
    handlers: list = []
    cache_dir = getattr(args, "cache_dir", None)
    if cache_dir is not None:  # imported only then: the features module costs light commands a second of start-up
        from .features.compute import CACHE_DIR_ENV

        saved_cache_env = os.environ.get(CACHE_DIR_ENV)
    try:
        check_outputs(args)
        handlers = log.configure(args.verbose, args.log_file)
        if cache_dir is not None:
            os.environ[CACHE_DIR_ENV] = str(_output_folder(cache_dir, "--cache-dir"))
        with _output_lock(args):
            code = int(args.func(args) or 0)
            check_interrupted()  # a signal whose exception a library swallowed is no success
            return code
    except (Exception, KeyboardInterrupt, Terminated) as exc:  # every one becomes a message and an exit code
        try:
            check_interrupted()
        except (KeyboardInterrupt, Terminated) as received:  # a signal a library turned into another exception
            exc = received
        code = exit_code(exc)
        if code == 1:
            traceback.print_exc()
            print(f"brainslam-ti {args.command}: internal error (a bug, please report it with the traceback above): "
                  f"{type(exc).__name__}: {exc}", file=sys.stderr)
        elif code >= 128:
            print(f"brainslam-ti {args.command}: {'interrupted' if code == 130 else exc}", file=sys.stderr)
        else:
            print(f"brainslam-ti {args.command}: error: {exc}", file=sys.stderr)
        return code
    finally:
        if cache_dir is not None:
            if saved_cache_env is None:
                os.environ.pop(CACHE_DIR_ENV, None)
            else:
                os.environ[CACHE_DIR_ENV] = saved_cache_env
        log.unconfigure(handlers)


if __name__ == "__main__":
    sys.exit(main())
