"""The CNN's held-out figures over several training seeds: runs of tools/bench_decoder25.py that differ only in
--train-seed, pooled.

    PYTHONPATH=. .venv/bin/python tools/bench_decoder25.py --train-seed K --out RUN_K     (for K = 0, 1, 2)
    PYTHONPATH=. .venv/bin/python tools/decoder_seed_spread.py RUN_0 RUN_1 RUN_2 [--json out.json]

Each RUN folder holds the summary.json bench_decoder25 writes. Every run must cover the same held-out seeds
with the same steps (or training minutes), session length and preset, each with its own training seed. For
every figure the runs hold (location, direction and speed MAE, the ridge's, the kNN's and the track filter's
location MAE, the time-shifted control's without and with the track filter, the fractions within 1 and 2 s.d.)
printed: the mean over sessions of each session's mean over training seeds, with its 95 % t
interval over the sessions; each training seed's mean over the sessions; and the root mean square over the
sessions of the s.d. across training seeds (one run's spread on one session).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from bench_common import interval  # noqa: E402
from brainslam_ti.outputs.run_folder import write_json  # noqa: E402

#: The figures pooled, in the order printed (keys of a seed's row in summary.json).
FIGURES = ("location_mae_cm", "direction_mae_deg", "speed_mae_cm_s", "ridge_location_mae_cm", "knn_location_mae_cm",
           "track_location_mae_cm", "control_location_mae_cm", "control_track_location_mae_cm",
           "x_within_1sd", "x_within_2sd", "y_within_1sd", "y_within_2sd")
#: What the pooled runs must share.
SHARED = ("steps", "train_minutes", "session_minutes", "preset")


def load_runs(folders: list[Path]) -> list[dict]:
    """The runs' summary.json dicts; SystemExit with a readable message unless they pool."""
    runs = []
    for folder in folders:
        path = folder / "summary.json"
        if not path.is_file():
            raise SystemExit(f"{folder}: no summary.json (run tools/bench_decoder25.py --out {folder} first)")
        try:
            run = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise SystemExit(f"{path}: not a bench_decoder25 summary ({err})") from None
        if (not isinstance(run, dict) or not isinstance(run.get("seeds"), dict) or not run["seeds"]
                or not all(str(k).isdigit() and isinstance(v, dict) for k, v in run["seeds"].items())):
            raise SystemExit(f"{path}: not a bench_decoder25 summary (no per-seed rows)")
        runs.append(run)
    for key in SHARED:
        values = {json.dumps(r.get(key)) for r in runs}
        if len(values) > 1:
            raise SystemExit(f"the runs differ in {key} ({', '.join(sorted(values))}): they do not pool")
    train_seeds = [r.get("train_seed") for r in runs]
    if len(set(train_seeds)) != len(runs):
        raise SystemExit(f"the runs must have distinct training seeds, got {train_seeds}")
    sessions = [sessions_of(r) for r in runs]
    if any(s != sessions[0] for s in sessions):
        raise SystemExit(f"the runs cover different held-out seeds: {sessions}")
    return runs


def sessions_of(run: dict) -> list[str]:
    """A run's held-out seeds (the keys of its per-seed rows), in numeric order."""
    return sorted(run["seeds"], key=int)


def pool(runs: list[dict]) -> dict:
    """{figure: {'mean', 'half', 'runs' (how many runs hold it), 'per_train_seed': {seed: mean over sessions}, 'rms_spread',
    'per_session': {session: mean over training seeds}}} over the runs' common sessions; a figure over the runs
    that hold it for every session (the time-shifted control may be run for one training seed only), left out
    where none does."""
    sessions = sessions_of(runs[0])
    out = {}
    for fig in FIGURES:
        measured = [r for r in runs if all(fig in r["seeds"][s] for s in sessions)]  # e.g. the control: some runs
        if not measured:
            continue
        table = np.array([[float(r["seeds"][s][fig]) for s in sessions] for r in measured])  # (runs, sessions)
        per_session = table.mean(axis=0)
        mean, half = interval(per_session)
        out[fig] = {"mean": mean, "half": half, "runs": len(measured),
                    "per_train_seed": {str(r["train_seed"]): float(row.mean()) for r, row in zip(measured, table)},
                    "rms_spread": float(np.sqrt(np.mean(table.std(axis=0, ddof=1) ** 2))) if len(measured) > 1 else float("nan"),
                    "per_session": dict(zip(sessions, per_session.tolist()))}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="bench_decoder25 --out folders, one per training seed")
    ap.add_argument("--json", help="write the pooled figures here")
    args = ap.parse_args(argv)
    folders = [Path(f) for f in args.runs]
    if args.json and any(Path(args.json).resolve() == (f / "summary.json").resolve() for f in folders):
        ap.error(f"--json {args.json} is one of the inputs")
    runs = load_runs(folders)
    pooled = pool(runs)
    sessions = sessions_of(runs[0])
    print(f"held-out seeds {', '.join(sessions)}; training seeds {', '.join(str(r['train_seed']) for r in runs)}; "
          f"{runs[0].get('steps')} steps, {runs[0].get('session_minutes')}-min sessions")
    for fig, p in pooled.items():
        seeds = ", ".join(f"{k} {v:.2f}" for k, v in p["per_train_seed"].items())
        if p["runs"] < len(runs):
            seeds += f" (only {p['runs']} of the {len(runs)} runs hold it)"
        print(f"  {fig:<30} {p['mean']:7.2f} +- {p['half']:5.2f}   per training seed: {seeds}; one run's s.d. on a "
              f"session {p['rms_spread']:.2f}; per session: {', '.join(f'{v:.2f}' for v in p['per_session'].values())}")
    if args.json:
        try:
            write_json({"runs": [str(f) for f in args.runs], "sessions": sessions, "figures": pooled}, Path(args.json))
        except OSError as err:
            raise SystemExit(f"--json {args.json}: cannot write it ({err.strerror})") from None
    return 0


if __name__ == "__main__":
    sys.exit(main())
