"""Where a decoder's held-out errors come from: test location error against the time since the rat was last at
that place in the windows the decoder was fitted on (issue 24's seed-1004 diagnosis).

    PYTHONPATH=. .venv/bin/python tools/decoder_gap_errors.py DIR [DIR ...] [--radius-cm 15]
        [--bins 0,150,300,600] [--json FILE]

Each DIR is a `tools/bench_decoder25.py` output folder; its DIR/seed<S>/decodes_all.csv (every window: t, x,
y, ref_x, ref_y, ... in s and m) and decodes_test.csv (the test part, the tail) are read. The fit windows are
the first 90 % of the windows before the test part (the cpu preset's split: its validation windows are the
last 10 % of the training part, `TrainConfig.val_fraction`). For every test window the gap is the time (s) since
the last fit window whose true position lies within --radius-cm of the window's true position (the session's
length when there is none). Printed per folder and seed, then pooled over all: the number of test windows and
their location MAE (cm) in each gap bin (left edges --bins, s; the last bin is open). Synthetic data, not rats.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from brainslam_ti.outputs.run_folder import write_json

FIT_SHARE = 0.9  #: share of the pre-test windows the preset fits on (1 - TrainConfig.val_fraction)


def read_decodes(path: Path) -> dict[str, np.ndarray]:
    """Columns of a decodes CSV by name (SystemExit naming the file and the column when one is missing)."""
    try:
        table = np.genfromtxt(path, delimiter=",", names=True, dtype=np.float64)
    except OSError as exc:
        raise SystemExit(f"{path}: cannot be read ({exc})") from None
    table = np.atleast_1d(table)
    for name in ("t", "x", "y", "ref_x", "ref_y"):
        if table.dtype.names is None or name not in table.dtype.names:
            raise SystemExit(f"{path}: no column {name!r}: not a decodes CSV")
    return {name: table[name] for name in table.dtype.names}


def gaps(t: np.ndarray, ref: np.ndarray, n_fit: int, first_test: int, radius_m: float) -> np.ndarray:
    """Gap (s) of each test window (rows first_test..) since the last of the first n_fit windows within
    radius_m of its true position ref (N, 2) m; windows with no such fit window get t[-1] - t[0]."""
    fit_t, fit_ref = t[:n_fit], ref[:n_fit]
    out = np.full(len(t) - first_test, float(t[-1] - t[0]))
    for i, k in enumerate(range(first_test, len(t))):
        if not np.all(np.isfinite(ref[k])):
            out[i] = np.nan
            continue
        near = np.hypot(*(fit_ref - ref[k]).T) <= radius_m
        if near.any():
            out[i] = t[k] - fit_t[near].max()
    return out


def seed_gaps(folder: Path, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(gap s, location error m) of every test window of one seed's folder with a finite reference."""
    every = read_decodes(folder / "decodes_all.csv")
    test = read_decodes(folder / "decodes_test.csv")
    first_test = len(every["t"]) - len(test["t"])
    if first_test <= 0 or not np.allclose(every["t"][first_test:], test["t"]):
        raise SystemExit(f"{folder}: decodes_test.csv is not the tail of decodes_all.csv")
    ref = np.column_stack([every["ref_x"], every["ref_y"]])
    g = gaps(every["t"], ref, int(FIT_SHARE * first_test), first_test, radius_m)
    err = np.hypot(every["x"] - every["ref_x"], every["y"] - every["ref_y"])[first_test:]
    ok = np.isfinite(g) & np.isfinite(err)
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folders", nargs="+", type=Path, help="tools/bench_decoder25.py output folders")
    ap.add_argument("--radius-cm", type=float, default=15.0, help="how near a fit window counts as the same place (cm)")
    ap.add_argument("--bins", default="0,150,300,600", help="left edges of the gap bins (s, increasing)")
    ap.add_argument("--json", type=Path, default=None, help="also write the table here")
    args = ap.parse_args(argv)
    try:
        edges = [float(v) for v in args.bins.split(",")]
    except ValueError:
        ap.error(f"--bins must be numbers separated by commas, not {args.bins!r}")
    if not edges or edges[0] != 0 or np.any(np.diff(edges) <= 0):
        ap.error("--bins must start at 0 and increase")
    if not args.radius_cm > 0:
        ap.error("--radius-cm must be > 0")
    report: dict = {"radius_cm": args.radius_cm, "bins_s": edges, "runs": {}}
    pooled_g, pooled_e = [], []
    for folder in args.folders:
        seeds = sorted(folder.glob("seed*/decodes_all.csv"))
        if not seeds:
            raise SystemExit(f"{folder}: no seed*/decodes_all.csv: not a bench_decoder25 output folder")
        for path in seeds:
            g, err = seed_gaps(path.parent, args.radius_cm / 100)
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
