"""The spike decoder on a real rat: R042 (van der Meer lab, dorsal CA1, T-maze), then the SLAM on its decodes.

Steps: import the Neuralynx folder (task epoch, well-isolated units) with the maze skeleton; decode the held-out
part (the last 1 - train_fraction of the task: the runs that start after the split, listed in the report) with
causal windows, the flat prior and the continuity prior, each beside its time-shifted-label control; score
the median position error while running (inside the recording's run intervals, tracked speed >= the decoder's
running threshold) against the projected tracking; then `map --decoder bayes` on the same session (the
configured decoder, default continuity), once on every held-out step and once with --runs-only (the laps
without the rests on the pedestal), and its metrics: map MAE, scale, erroneous links, loop closure and the
smoothers given the same decodes. Writes report.md and report.json into --out.

    python tools/bench_bayes.py --folder data/R042 --maze data/R042/maze.json --out runs/bench_bayes
    python tools/bench_bayes.py --synthetic 1000 [--minutes 20] --out runs/bench_bayes_synth

--synthetic SEED runs the same steps on a generated default session (its simulated hpc cells' spikes; seeds from
1000 up are held out, the decoder's defaults were chosen on seed 1) instead of the folder.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from brainslam_ti.decoders.spikes.bayes import TABLE_ROWS, BayesConfig, decoder_table
from brainslam_ti.evaluation.scoring import format_metrics
from brainslam_ti.outputs.run_folder import strict_json
from brainslam_ti.pipelines.map import MapConfig, run_map
from brainslam_ti.recording.neuralynx import import_neuralynx
from brainslam_ti.recording.session import Session

#: Decoder rows of the report: decoder table key -> label (the last only on a synthetic session).
ROWS = {"flat_prior": "flat prior", "flat_prior_time_shifted": "flat prior, time-shifted labels",
        "continuity": "continuity prior", "continuity_time_shifted": "continuity prior, time-shifted labels",
        "bayes_vs_truth": TABLE_ROWS["bayes_vs_truth"]}


def decoder_rows(session: Session, cfg: BayesConfig) -> tuple[dict, dict]:
    """Scores of every ROWS decoder on the held-out steps (`bayes.decoder_table` with the time-shifted control
    of both priors), and what was held out."""
    _, table = decoder_table(session, cfg, shifted_priors=True)
    if "bayes" not in table:
        raise SystemExit("the session has no positions at the held-out steps: nothing to score the decoder against")
    rows = {label: table[key] for key, label in ROWS.items() if key in table}
    runs = np.asarray(session.attrs.get(cfg.epochs_attr, []), dtype=float).reshape(-1, 2)
    split = table["split_s"]
    held = {"split_s": split, "test_from_s": table["test_from_s"], "test_to_s": table["test_to_s"],
            "held_out_runs": [i for i, (a, _) in enumerate(runs) if a >= split],
            "training_runs": [i for i, (_, b) in enumerate(runs) if b < split],
            "label_shift_s": table["control"].get("label_shift_s"), "control": table["control"],
            "n_units": table["n_units"], "decodable_bins": table["decodable_bins"], "n_bins": table["n_bins"]}
    return rows, held


def _cell(v) -> str:
    return "-" if v is None else f"{v:.1f}"


def control_text(control: dict) -> str:
    """The time-shifted-label control's shift, or why it was skipped."""
    if "label_shift_s" in control:
        return f"control shift {control['label_shift_s']:.1f} s"
    return f"no time-shifted control ({control['skipped']})"


def decoder_markdown(rows: dict) -> str:
    lines = ["| decoder | median running (cm) | MAE running (cm) | direction MAE running (deg) | speed MAE running (cm/s) "
             "| running steps | median all (cm) |", "|---|---|---|---|---|---|---|"]
    for label, r in rows.items():
        lines.append(f"| {label} | {_cell(r['location_median_running_cm'])} | {_cell(r['location_mae_running_cm'])} | "
                     f"{_cell(r['direction_mae_running_deg'])} | {_cell(r['speed_mae_running_cm_s'])} | {r['n_running']} | "
                     f"{_cell(r['location_median_cm'])} |")
    return "\n".join(lines)


def slam_summary(metrics: dict) -> str:
    """The headline SLAM numbers: the full map, its ablations and the smoothers of the same decodes."""
    lines = ["| trajectory | MAE world (cm) | MAE rigid (cm) | scale |", "|---|---|---|---|"]
    for name, m in metrics["modes"].items():
        f = m["final"]
        lines.append(f"| {name} (final map) | {_cell(f['world_mae_cm'])} | {_cell(f['rigid_mae_cm'])} | {f['scale_factor']:.3f} |")
    for name, b in metrics["baselines"].items():
        lines.append(f"| {name} | {_cell(b['world_mae_cm'])} | {_cell(b['rigid_mae_cm'])} | {b['scale_factor']:.3f} |")
    full = metrics["modes"]["full"]
    lines += ["", f"full map: {full['nodes']['count']} experiences, {full['links']['count']} links, "
              f"{full['links']['erroneous']} erroneous, {full['links']['loop_closing']} loop-closing; closure events "
              f"{full['loop_closure']['events']} (precision {full['loop_closure']['precision']:.2f}, recall at revisit "
              f"onsets {full['loop_closure']['recall']:.2f})"]
    for key, c in metrics["comparison"].items():
        lines.append(f"{key}: SLAM {c['slam']:.1f} cm vs {c['best_baseline']} {c['baseline']:.1f} cm "
                     f"({'SLAM better' if c['slam_better'] else 'SLAM not better'})")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--folder", type=Path, default=Path("data/R042"), help="Neuralynx folder (default data/R042)")
    p.add_argument("--maze", type=Path, default=Path("data/R042/maze.json"), help="maze skeleton JSON")
    p.add_argument("--out", type=Path, default=Path("runs/bench_bayes"), help="output folder")
    p.add_argument("--window", type=float, default=BayesConfig.window_s, help="flat prior's causal window (s)")
    p.add_argument("--no-map", action="store_true", help="decoder table only (skip the SLAM run)")
    p.add_argument("--synthetic", type=int, metavar="SEED", help="a generated session of this seed instead of the folder")
    p.add_argument("--minutes", type=float, default=20.0, help="length of the --synthetic session (default 20 min)")
    args = p.parse_args(argv)
    if args.synthetic is not None and args.synthetic < 100:
        p.error("--synthetic takes a held-out seed >= 100: seeds below 100 are the tuning seeds")
    if args.synthetic is None and not args.folder.is_dir():
        p.error(f"no such folder: {args.folder} (a Neuralynx / MClust recording folder)")
    if args.synthetic is None and not args.maze.is_file():
        p.error(f"no such file: {args.maze} (the maze skeleton JSON)")
    if not (args.window > 0 and args.minutes > 0):
        p.error(f"--window and --minutes must be > 0, got {args.window} and {args.minutes}")
    args.out.mkdir(parents=True, exist_ok=True)
    session_path = args.out / "session.h5"
    t0 = time.perf_counter()
    if args.synthetic is None:
        import_neuralynx(args.folder, session_path, maze=args.maze)
        source = args.folder.name
    else:
        from synth.generate import main as generate

        if not session_path.exists() and generate(["--out", str(session_path), "--seed", str(args.synthetic),
                                                   "--minutes", str(args.minutes), "--quiet"]) != 0:
            p.error(f"could not generate the synthetic session of seed {args.synthetic}")
        source = f"synthetic seed {args.synthetic} ({args.minutes:g} min, default realistic)"
    import_s = time.perf_counter() - t0
    cfg = BayesConfig(window_s=args.window)
    with Session.load(session_path) as session:
        t1 = time.perf_counter()
        rows, held = decoder_rows(session, cfg)
        decode_s = time.perf_counter() - t1
    report = {"source": source, "maze": str(args.maze) if args.synthetic is None else "the session's", "config": dataclasses.asdict(cfg), "held_out": held,
              "decoders": rows, "import_s": import_s, "decoder_table_s": decode_s}
    text = [f"# Spike decoder on {source}", "",
            f"{held['n_units']} units; rate maps from the task before {held['split_s']:.1f} s (runs {held['training_runs']}); "
            f"held out: {held['test_from_s']:.1f}-{held['test_to_s']:.1f} s (runs {held['held_out_runs']}, numbered from 0); "
            f"{held['decodable_bins']} of {held['n_bins']} {cfg.bin_m * 100:g} cm bins decodable; "
            f"{control_text(held['control'])}; flat-prior window {cfg.window_s} s, step {cfg.step_s} s; running = inside "
            f"'{cfg.epochs_attr}' and tracked speed >= {cfg.min_speed_mps * 100:g} cm/s. Import {import_s:.1f} s, "
            f"decoder table {decode_s:.1f} s.", "", decoder_markdown(rows)]
    if not args.no_map:
        report["map"] = {}
        variants = [("held_out", False, "every held-out step")]
        if args.synthetic is None:  # a generated session has no run intervals
            variants.append(("held_out_runs", True, f"the held-out steps inside '{cfg.epochs_attr}' only"))
        for name, running_only, what in variants:
            t2 = time.perf_counter()
            metrics = run_map(session_path, args.out / f"map_{name}",
                              MapConfig(decoder="bayes", bayes=dataclasses.replace(cfg, running_only=running_only)), progress=False)
            seconds = time.perf_counter() - t2
            report["map"][name] = {"steps": metrics["steps"], "map_s": seconds, "baselines": metrics["baselines"],
                                   "modes": {k: {kk: v[kk] for kk in ("final", "online", "nodes", "links", "loop_closure")}
                                             for k, v in metrics["modes"].items()}, "comparison": metrics["comparison"]}
            text += ["", f"## SLAM on {what} (map --decoder bayes{' --runs-only' if running_only else ''}, "
                     f"{metrics['steps']} steps, {seconds:.0f} s)", "", slam_summary(metrics), "", "```",
                     format_metrics(metrics), "```"]
    (args.out / "report.md").write_text("\n".join(text) + "\n")
    (args.out / "report.json").write_text(json.dumps(strict_json(report), indent=2))
    print("\n".join(text))
    return 0


if __name__ == "__main__":
    sys.exit(main())
