"""Where a decoder's held-out errors come from: test location error against the time since the rat was last at
that place in the windows the decoder was fitted on (issue 24's seed-1004 diagnosis).

    PYTHONPATH=. .venv/bin/python tools/decoder_gap_errors.py DIR [DIR ...] [--sessions /work/coord/sessions]
        [--radius-cm 15] [--bins 0,150,300,600] [--json FILE]

Each DIR is a `tools/bench_decoder25.py` output folder: its summary.json (the session length), and per seed
DIR/seed<S>/model.pt, decodes_all.csv (every window: t, x, y, ref_x, ref_y, ... in s and m) and decodes_test.csv
(the test part, the tail of decodes_all). The session <sessions>/seed<S>_<minutes>min.h5 must exist. The fit
windows are the model's own: `run_windows` of its training config on the session's features (the training
part's windows with valid labels before the validation split, less those sharing LFP with it). For every test
window the gap is the time (s) since the last fit window whose true position lies within --radius-cm of the
window's true position (inf where no fit window came that near: the last bin). Printed per folder and seed, then
pooled over all: the number of test windows and their location MAE (cm) in each gap bin (left edges --bins, s;
the last bin is open). Synthetic data, not rats.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from brainslam_ti.decoders.cnn.infer import load_for_decoding
from brainslam_ti.decoders.cnn.train import TrainConfig, run_windows
from brainslam_ti.decoders.decodes import Decodes, DecodesError
from brainslam_ti.outputs.run_folder import write_json
from brainslam_ti.runtime.paths import OutputError, check_writable_folder, refuse_output_over_inputs


def read_decodes(path: Path) -> Decodes:
    """A decodes CSV with reference columns (SystemExit naming the file when it is not one)."""
    if not path.is_file():
        raise SystemExit(f"{path}: no such file")
    try:
        decodes = Decodes.from_csv(path)
    except DecodesError as err:
        raise SystemExit(str(err)) from None
    if not decodes.has_reference:
        raise SystemExit(f"{path}: no reference columns (ref_x, ref_y, ...): not a bench_decoder25 decodes file")
    return decodes


def fit_rows(session: Path, model: Path, n_windows: int) -> np.ndarray:
    """Indices of the windows the model at `model` was fitted on (`run_windows` of its training config on the
    features of `session`), checked against the n_windows rows of its decodes_all.csv."""
    _, ckpt, features = load_for_decoding(session, model, progress=False)
    if len(features) != n_windows:
        raise SystemExit(f"{model}: the session {session} has {len(features)} windows, decodes_all.csv {n_windows}")
    return run_windows(features, TrainConfig(**ckpt["train_config"]))[0]


def gaps(t: np.ndarray, ref: np.ndarray, fit: np.ndarray, first_test: int, radius_m: float) -> np.ndarray:
    """Gap (s) of each test window (rows first_test..) since the last fit window (rows `fit`) within radius_m of
    its true position ref (N, 2) m; inf where there is none, NaN where the reference is not finite."""
    fit_t, fit_ref = t[fit], ref[fit]
    out = np.full(len(t) - first_test, math.inf)
    for i, k in enumerate(range(first_test, len(t))):
        if not np.all(np.isfinite(ref[k])):
            out[i] = np.nan
            continue
        near = np.hypot(*(fit_ref - ref[k]).T) <= radius_m
        if near.any():
            out[i] = t[k] - fit_t[near].max()
    return out


def seed_gaps(folder: Path, session: Path, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(gap s, location error m) of every test window of one seed's folder with a finite reference."""
    every = read_decodes(folder / "decodes_all.csv")
    test = read_decodes(folder / "decodes_test.csv")
    first_test = len(every) - len(test)
    if first_test <= 0 or not np.allclose(every.t[first_test:], test.t):
        raise SystemExit(f"{folder}: decodes_test.csv is not the tail of decodes_all.csv")
    if not (folder / "model.pt").is_file():
        raise SystemExit(f"{folder}: no model.pt")
    fit = fit_rows(session, folder / "model.pt", len(every))
    ref = np.column_stack([every.ref_x, every.ref_y])
    g = gaps(every.t, ref, fit, first_test, radius_m)
    err = np.hypot(every.x - every.ref_x, every.y - every.ref_y)[first_test:]
    ok = ~np.isnan(g) & np.isfinite(err)
    return g[ok], err[ok]


def binned(g: np.ndarray, err: np.ndarray, edges: list[float]) -> list[dict]:
    """Per gap bin (left edges, the last open): its edges, count and location MAE (cm; NaN when empty)."""
    idx = np.digitize(g, edges) - 1
    rows = []
    for b, lo in enumerate(edges):
        sel = idx == b
        rows.append({"from_s": lo, "to_s": edges[b + 1] if b + 1 < len(edges) else None, "n": int(sel.sum()),
                     "location_mae_cm": float(100 * err[sel].mean()) if sel.any() else float("nan")})
    return rows


def line(name: str, rows: list[dict]) -> str:
    """One printed row: each non-empty bin as `from-to s: MAE cm (n)`."""
    def edges(r: dict) -> str:
        return f"{r['from_s']:g}-{'' if r['to_s'] is None else format(r['to_s'], 'g')} s"
    return f"{name}: " + ", ".join(f"{edges(r)}: {r['location_mae_cm']:.1f} cm ({r['n']})" for r in rows if r["n"])


def session_minutes(folder: Path) -> float:
    """The session length (min) a bench_decoder25 folder's summary.json names."""
    path = folder / "summary.json"
    try:
        return float(json.loads(path.read_text())["session_minutes"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise SystemExit(f"{path}: not a bench_decoder25 summary ({err})") from None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folders", nargs="+", type=Path, help="tools/bench_decoder25.py output folders")
    ap.add_argument("--sessions", type=Path, default=Path("/work/coord/sessions"),
                    help="folder of the cached sessions seed<S>_<minutes>min.h5 (bench_decoder25's --sessions)")
    ap.add_argument("--radius-cm", type=float, default=15.0, help="how near a fit window counts as the same place (cm)")
    ap.add_argument("--bins", default="0,150,300,600", help="left edges of the gap bins (s, increasing)")
    ap.add_argument("--json", type=Path, default=None, help="also write the table here")
    args = ap.parse_args(argv)
    try:
        edges = [float(v) for v in args.bins.split(",")]
    except ValueError:
        ap.error(f"--bins must be numbers separated by commas, not {args.bins!r}")
    if not all(math.isfinite(e) for e in edges) or edges[0] != 0 or np.any(np.diff(edges) <= 0):
        ap.error(f"--bins must be finite, start at 0 and increase, not {args.bins!r}")
    if not (math.isfinite(args.radius_cm) and args.radius_cm > 0):
        ap.error(f"--radius-cm must be a number > 0, not {args.radius_cm}")
    if len({f.resolve() for f in args.folders}) != len(args.folders):
        ap.error("a folder is given twice")
    if args.json is not None:
        try:
            refuse_output_over_inputs(args.json, [("bench", f) for f in args.folders], "--json")
            if args.json.is_dir() or not args.json.parent.is_dir():
                raise OutputError(f"--json {args.json}: not a file in an existing folder")
            check_writable_folder(args.json.parent, "--json", args.json)
        except OutputError as err:
            ap.error(str(err))
    report: dict = {"radius_cm": args.radius_cm, "bins_s": edges, "runs": {}}
    pooled_g, pooled_e = [], []
    for folder in args.folders:
        seeds = sorted(folder.glob("seed*/decodes_all.csv"))
        if not seeds:
            raise SystemExit(f"{folder}: no seed*/decodes_all.csv: not a bench_decoder25 output folder")
        minutes = session_minutes(folder)
        for path in seeds:
            session = args.sessions / f"{path.parent.name}_{minutes:g}min.h5"
            if not session.is_file():
                raise SystemExit(f"{session}: no such session (give bench_decoder25's --sessions folder)")
            g, err = seed_gaps(path.parent, session, args.radius_cm / 100)
            rows = binned(g, err, edges)
            report["runs"][f"{folder}/{path.parent.name}"] = rows
            print(line(f"{folder}/{path.parent.name}", rows))
            pooled_g.append(g)
            pooled_e.append(err)
    report["pooled"] = binned(np.concatenate(pooled_g), np.concatenate(pooled_e), edges)
    print(line("pooled", report["pooled"]))
    if args.json is not None:
        write_json(report, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
