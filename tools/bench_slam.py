"""Held-out SLAM benchmark: generate -> (train) -> map over seeds no tuning used, every row as mean and 95 % interval.

Seed split: every SLAM, front-end, feature and training default was chosen on sessions of seeds below 100
(mostly 0, 3 and 5); this script reports on seeds from 1000 up, which no tuning has seen. For each seed it
generates a default (`realistic`) session, maps its test segment (the last 20 %) from the oracle's decodes
(the truth plus the default `cnn-like` error model of `brainslam_ti.decoders.perturb`) and from the CNN's (trained on the first 80 % for a fixed number of optimiser steps, so load does not move
the result), and scores every SLAM mode beside the Kalman filter, RTS smoother and front-end baselines given
the same decodes (`brainslam_ti.evaluation`). Runs are kept in --out and reused, so an interrupted bench resumes.
The numbers are on synthetic data, not on rats.

    python tools/bench_slam.py --seeds 5 [--first-seed 1000] [--minutes 25] [--decoders oracle,cnn]
        [--train-epochs 32] [--out bench_slam]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
from scipy import stats

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

from brainslam_ti.evaluation.scoring import CAUSAL_BASELINES, MAP_COLUMNS, OFFLINE_BASELINES, lookup  # noqa: E402
from brainslam_ti.pipelines.map import MODES, MapConfig, run_map  # noqa: E402
from synth.generate import main as generate  # noqa: E402

#: The trajectory columns of the report (cm unless stated).
COLUMNS = ("world_mae_cm", "rigid_mae_cm", "scale_factor", "rpe_m_cm", "rpe_10s_cm")
MAP_ROWS = ("erroneous_links", "precision", "recall", "recall_at_full_precision")


def interval(values: list[float]) -> tuple[float, float, float]:
    """Mean and the half-width of its 95 % t interval (nan for a single value)."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    if len(v) == 0:
        return float("nan"), float("nan"), 0
    half = float(stats.t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else float("nan")
    return float(v.mean()), half, len(v)


def checked(command, argv: list[str]) -> None:
    """Run a command-line entry point (synth.generate or brainslam-ti main) and stop the bench if it fails."""
    code = command(argv)
    if code != 0:
        raise SystemExit(f"'{' '.join(argv[:2])} ...' exited {code}")


def run_seed(seed: int, decoder: str, args, root: Path) -> dict:
    """metrics.json of one (seed, decoder) run, computed unless already there."""
    session = root / "sessions" / f"seed{seed}.h5"
    if not session.exists():
        session.parent.mkdir(parents=True, exist_ok=True)
        checked(generate, ["--out", str(session), "--minutes", str(args.minutes), "--seed", str(seed), "--quiet"])
    out = root / decoder / f"seed{seed}"
    done = out / "metrics.json"
    if done.exists():
        return json.loads(done.read_text())
    cfg = MapConfig(decoder=decoder, epochs=args.train_epochs if decoder == "cnn" else None, segment="test")
    print(f"seed {seed}, {decoder}: mapping ...", file=sys.stderr, flush=True)
    return run_map(session, out, cfg, progress=False)


def rows_of(runs: list[dict]) -> list[tuple[str, dict]]:
    """(label, {column: (mean, half, n)}) for every trajectory, causal ones first, then the offline ones."""
    table = []
    groups = (("online", CAUSAL_BASELINES), ("final", OFFLINE_BASELINES))
    for part, baselines in groups:
        for name in baselines:
            table.append((f"{name}", {c: interval([r["baselines"][name][c] for r in runs]) for c in COLUMNS}))
        for mode in MODES:
            label = f"{mode} ({'online' if part == 'online' else 'final map'})"
            table.append((label, {c: interval([r["modes"][mode][part][c] for r in runs]) for c in COLUMNS}))
    return table


def fmt(cell: tuple[float, float, int], digits: int) -> str:
    mean, half, _ = cell
    if not np.isfinite(mean):
        return "-"
    return f"{mean:.{digits}f} ± {half:.{digits}f}" if np.isfinite(half) else f"{mean:.{digits}f}"


def report(decoder: str, seeds: list[int], runs: list[dict]) -> str:
    """A markdown report of one decoder over the seeds."""
    lines = [f"### {decoder} decodes, seeds {', '.join(map(str, seeds))} (mean ± 95 % interval over {len(runs)} seeds)", "",
             "| trajectory | MAE world (cm) | MAE rigid (cm) | scale | RPE per 1 m (cm) | RPE per 10 s (cm) |",
             "|---|---|---|---|---|---|"]
    for label, cells in rows_of(runs):
        digits = {"scale_factor": 3}
        lines.append(f"| {label} | " + " | ".join(fmt(cells[c], digits.get(c, 1)) for c in COLUMNS) + " |")
    lines += ["", "| map | " + " | ".join(MODES) + " |", "|---|" + "---|" * len(MODES)]
    for key in MAP_ROWS:
        path, label, _ = MAP_COLUMNS[key]
        cells = [fmt(interval([lookup(r["modes"][m], path) for r in runs]), 0 if key == "erroneous_links" else 3) for m in MODES]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    tables = [r["source"]["table"] for r in runs if "table" in r["source"]]
    if tables:
        lines += ["", "| decoder (test segment) | location MAE (cm) | direction MAE (deg) | speed MAE (cm/s) |", "|---|---|---|---|"]
        for row in ("cnn", "ridge", "time_shifted"):
            if all(row in t for t in tables):
                lines.append(f"| {row} | " + " | ".join(fmt(interval([t[row][k] for t in tables]), 1)
                                                       for k in ("location_mae_cm", "direction_mae_deg", "speed_mae_cm_s")) + " |")
    for question in ("online_vs_causal", "final_vs_offline"):
        wins = [r["comparison"][question] for r in runs]
        better = sum(w["slam_better"] for w in wins)
        margin = interval([w["slam"] - w["baseline"] for w in wins])
        lines.append(f"\n{question.replace('_', ' ')}: the full SLAM is better on {better} of {len(wins)} seeds; "
                     f"SLAM - best baseline = {fmt(margin, 2)} cm world MAE (baselines: "
                     f"{', '.join(sorted({w['best_baseline'] for w in wins}))}).")
    return "\n".join(lines)


def compact(summary: dict[str, list[dict]]) -> str:
    """One table over the decoders, for the README: world and rigid MAE of every trajectory, then the maps."""
    names = list(summary)
    head = "| trajectory | " + " | ".join(f"{d}: MAE world (cm) | {d}: MAE rigid (cm)" for d in names) + " |"
    lines = [head, "|---|" + "---|---|" * len(names)]
    tables = {d: dict(rows_of(runs)) for d, runs in summary.items()}
    for label in tables[names[0]]:
        lines.append(f"| {label} | " + " | ".join(f"{fmt(tables[d][label]['world_mae_cm'], 1)} | {fmt(tables[d][label]['rigid_mae_cm'], 1)}"
                                                  for d in names) + " |")
    lines += ["", "| full SLAM map | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for key in MAP_ROWS:
        path, label, _ = MAP_COLUMNS[key]
        digits = 0 if key == "erroneous_links" else 3
        lines.append(f"| {label} | " + " | ".join(fmt(interval([lookup(r["modes"]["full"], path) for r in summary[d]]), digits)
                                                   for d in names) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=5, help="number of held-out seeds (default 5)")
    p.add_argument("--first-seed", type=int, default=1000, help="first seed (default 1000; tuning used seeds < 100)")
    p.add_argument("--minutes", type=float, default=25.0, help="session length in minutes (default 25, the generator's)")
    p.add_argument("--decoders", default="oracle,cnn", help="comma list of oracle and/or cnn (default both)")
    p.add_argument("--train-epochs", type=int, default=32,
                   help="CNN training epochs of the cpu preset, 500 optimiser steps each (default 32: 16,000 steps, "
                   "the preset's default; about 10 min on 2 idle cores)")
    p.add_argument("--out", type=Path, default=Path("bench_slam"), help="folder for sessions and runs (reused)")
    args = p.parse_args(argv)
    if args.first_seed < 100:
        p.error("--first-seed must be >= 100: seeds below 100 are the tuning seeds")
    if args.seeds < 1 or args.train_epochs < 1 or not args.minutes > 0:
        p.error(f"--seeds and --train-epochs must be >= 1 and --minutes > 0, got {args.seeds}, {args.train_epochs}, "
                f"{args.minutes}")
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    decoders = [d.strip() for d in args.decoders.split(",") if d.strip()]
    if not decoders or set(decoders) - {"oracle", "cnn"}:
        p.error("--decoders takes oracle and/or cnn")
    parts = [f"Held-out SLAM benchmark (`python tools/bench_slam.py --seeds {args.seeds} --first-seed {args.first_seed} "
             f"--minutes {args.minutes:g} --decoders {','.join(decoders)} --train-epochs {args.train_epochs}`): default "
             f"realistic sessions of {args.minutes:g} min, test segment (last 20 %), world = no alignment. Synthetic data."]
    summary = {}
    for decoder in decoders:
        runs = [run_seed(seed, decoder, args, args.out) for seed in seeds]
        summary[decoder] = runs
        parts.append(report(decoder, seeds, runs))
    parts.insert(1, compact(summary))
    text = "\n\n".join(parts)
    print(text)
    (args.out / "report.md").write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
