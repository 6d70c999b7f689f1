"""Realism ablation: which non-stationary effect of the synthetic generator costs the decoder what.

For one tuning seed it generates sessions with every effect off (realism 0), every effect on (realism 1), each
stage alone on and each stage alone off. The stages are the generator's four stage configs, each with its own
`with_realism`: cells (drift, pass gains, silences), lfp (theta-speed scatter), electrode (gain drift, steps,
artefacts, clipping, dropouts) and behaviour (head offset, scans, reversals, pauses). A stage is switched off by
passing its config pre-scaled with `with_realism(0)` while `GeneratorConfig.realism` is 1: the generator
resolves each stage as `config.with_realism(realism)`, which multiplies, so the stage stays at 0 and the others
at their realism-1 values (with all four pre-scaled to 0 a session equals the realism-0 one sample for sample).
Every effect has its own random stream, so the configurations share the cells, the path and the noise.

Per configuration it computes the default (mindmap) features, cached beside the session, and scores the ridge
baseline on log band power (`brainslam_ti.decoders.table.ridge_decoder`) on the test segment (last 20 %):
location / direction / speed MAE, with the session's place-map PV correlation (first vs last 5 min) and the
share of time under chewing or movement artefacts. With --cnn-steps N it also trains the cpu-preset CNN for N
steps (N / 500 epochs, `brainslam-ti train --epochs`) and decodes the test segment; at 16,000 steps that is about
10 min per configuration on the 2-core VM when it is idle (so ~2 h for the 10 configurations, several times
that under load). Sessions and results stay in --out and are reused, so an interrupted run resumes. Seeds below
100 are tuning seeds: this is a tuning tool, not a held-out result. Synthetic data.

    python tools/bench_realism.py [--seed 1] [--minutes 25] [--cnn-steps 0] [--out bench_realism]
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

from tqdm import tqdm  # noqa: E402

from brainslam_ti.runtime.atomic import atomic_path  # noqa: E402
from brainslam_ti.cli import main as cli  # noqa: E402
from brainslam_ti.outputs.run_folder import write_json  # noqa: E402
from brainslam_ti.decoders.table import errors, ridge_decoder  # noqa: E402
from brainslam_ti.features.compute import FeatureConfig, compute_features  # noqa: E402
from brainslam_ti.decoders.spikes.ratemaps import window_pv_correlation  # noqa: E402
from brainslam_ti.recording.session import Session  # noqa: E402
from synth.cells import place_cell_spikes  # noqa: E402
from synth.electrode import CHEWING, MOVEMENT  # noqa: E402
from synth.generate import GeneratorConfig, write_session  # noqa: E402

from bench_slam import checked  # noqa: E402

#: GeneratorConfig field of each stage config -> what its realism scales.
STAGES = {"cells": "drift, pass gains, silences", "lfp": "theta-speed scatter",
          "electrode": "gain drift, steps, artefacts, clipping, dropouts",
          "behaviour": "head offset, scans, reversals, pauses"}
STEPS_PER_EPOCH = 500  # the cpu preset's
COLUMNS = (("location_mae_cm", "location MAE (cm)", 1), ("direction_mae_deg", "direction MAE (deg)", 1),
           ("speed_mae_cm_s", "speed MAE (cm/s)", 2))


def configurations() -> dict[str, tuple[str, frozenset[str]]]:
    """name -> (table label, the stages whose effects are on)."""
    out = {"all_off": ("all off (realism 0)", frozenset()), "all_on": ("all on (realism 1)", frozenset(STAGES))}
    out.update({f"only_{s}": (f"only {s} on", frozenset({s})) for s in STAGES})
    out.update({f"without_{s}": (f"all but {s} on", frozenset(STAGES) - {s}) for s in STAGES})
    return out


def generator_config(on: frozenset[str], seed: int, minutes: float) -> GeneratorConfig:
    """Realism 1 with the stages not in `on` pre-scaled to 0 (realism 0 when none is on)."""
    base = GeneratorConfig(minutes=minutes, seed=seed)
    if not on:
        return replace(base, realism=0.0)
    return replace(base, realism=1.0, **{s: getattr(base, s).with_realism(0.0) for s in STAGES if s not in on})


def session_facts(path: Path) -> dict:
    """PV correlation of the place maps (first vs last window, `window_pv_correlation`) and the share of time
    under chewing or movement artefacts (0 without electrode faults)."""
    with Session.load(path, validate_values=False) as s:
        tr = s.truth
        times, unit, n_units = place_cell_spikes(tr, s.fs)
        t = np.arange(s.n_samples) / s.fs
        _, pv_last, _ = window_pv_correlation(times, unit, n_units, t, np.asarray(tr["linear"]), s.maze.length,
                                              np.asarray(tr["speed"]))
        artefact = float(np.mean((np.asarray(tr["electrode_flags"][:, 0]) & (CHEWING | MOVEMENT)) > 0)) \
            if "electrode_flags" in tr else 0.0
    return {"pv_correlation_first_last": float(pv_last), "artefact_fraction": artefact}


def ridge_result(session: Path, progress: bool) -> dict:
    """Ridge errors on the test windows and the session facts."""
    features = compute_features(session, FeatureConfig(), progress=progress)
    ridge = errors(ridge_decoder(features, features.test_idx), features.config.min_speed_mps)
    return {"ridge": ridge, **session_facts(session)}


def cnn_result(folder: Path, steps: int) -> dict:
    """The cpu CNN trained for `steps` optimiser steps on the first 80 %, scored on the test 20 %."""
    model, csv = folder / f"cnn{steps}.pt", folder / f"cnn{steps}_decodes.csv"
    if not model.exists():
        checked(cli, ["train", str(folder / "session.h5"), "--out", str(model), "--epochs",
                      str(steps // STEPS_PER_EPOCH), "--quiet"])
    checked(cli, ["decode", str(folder / "session.h5"), "--model", str(model), "--out", str(csv), "--no-plots",
                  "--quiet"])
    return json.loads(csv.with_suffix(".table.json").read_text())["cnn"]


def run(name: str, on: frozenset[str], args) -> dict:
    """Results of one configuration, computed unless already in --out."""
    folder = args.out / name
    session = folder / "session.h5"
    if not session.exists():
        write_session(generator_config(on, args.seed, args.minutes), session, progress=not args.quiet)
    path = folder / "ridge.json"
    if not path.exists():
        write_json(ridge_result(session, not args.quiet), path)
    result = json.loads(path.read_text())
    if args.cnn_steps:
        path = folder / f"cnn{args.cnn_steps}.json"
        if not path.exists():
            write_json(cnn_result(folder, args.cnn_steps), path)
        result["cnn"] = json.loads(path.read_text())
    return result


def report(results: dict[str, dict], args) -> str:
    labels = configurations()
    decoders = [("ridge", "ridge")] + ([("cnn", f"CNN {args.cnn_steps} steps")] if args.cnn_steps else [])
    lines = [f"Realism ablation (`python tools/bench_realism.py --seed {args.seed} --minutes {args.minutes:g}"
             + (f" --cnn-steps {args.cnn_steps}" if args.cnn_steps else "") + f"`): tuning seed {args.seed}, "
             f"{args.minutes:g}-min sessions, test 20 %; ridge = ridge on log band power; PV correlation of the "
             f"place maps between the first and last {min(5.0, args.minutes / 2):g} min; artefact time: chewing or "
             "movement artefacts. Synthetic data.", "",
             "| configuration | decoder | " + " | ".join(c[1] for c in COLUMNS) + " | PV corr. first/last "
             "| artefact time (%) |", "|---|---|" + "---|" * (len(COLUMNS) + 2)]
    for name, r in results.items():
        for key, label in decoders:
            cells = ["-" if r[key][c] is None else f"{r[key][c]:.{d}f}" for c, _, d in COLUMNS]
            lines.append(f"| {labels[name][0]} | {label} | " + " | ".join(cells)
                         + f" | {r['pv_correlation_first_last']:.2f} | {100 * r['artefact_fraction']:.1f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=1, help="tuning seed (default 1; must be < 100)")
    p.add_argument("--minutes", type=float, default=25.0, help="session length in minutes (default 25)")
    p.add_argument("--cnn-steps", type=int, default=0,
                   help=f"also train the cpu CNN this many steps per configuration, a multiple of {STEPS_PER_EPOCH} "
                        "(default 0 = ridge only; 16000 takes ~10 min per configuration on 2 idle cores)")
    p.add_argument("--out", type=Path, default=Path("bench_realism"), help="folder for sessions and results (reused)")
    p.add_argument("--quiet", action="store_true", help="no progress bars of the generator and the features")
    args = p.parse_args(argv)
    if not 0 <= args.seed < 100:
        p.error("--seed must be a tuning seed, 0 to 99 (held-out seeds start at 1000)")
    if not args.minutes > 0:
        p.error("--minutes must be positive")
    if args.cnn_steps < 0 or args.cnn_steps % STEPS_PER_EPOCH:
        p.error(f"--cnn-steps must be 0 or a positive multiple of {STEPS_PER_EPOCH}, got {args.cnn_steps}")
    start = time.monotonic()
    results = {name: run(name, on, args) for name, (_, on) in tqdm(configurations().items(), desc="configurations")}
    text = report(results, args)
    print(text)
    with atomic_path(args.out / "report.md") as tmp:
        tmp.write_text(text + "\n")
    print(f"wall time {time.monotonic() - start:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
