"""Replay bad inputs against the command line and report how each was met (issue 26's fault cases).

    .venv/bin/python tools/replay_faults.py [--only TEXT] [--keep DIR]

Each case runs one command (`brainslam-ti ...` or `python -m synth.generate ...`) as its own process on files
made in a scratch folder, then checks the three things a user relies on: the exit code is of the expected class
(2 a usage error, 3 bad data), no traceback was printed, and every input file is byte for byte as before. The
table lists each case with what it got; the exit status is 1 when any case failed.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

import numpy as np  # noqa: E402

from brainslam_ti.recording.session import Session, Tracking  # noqa: E402

CLI = [sys.executable, "-m", "brainslam_ti.cli"]
GENERATE = [sys.executable, "-m", "synth.generate"]
R042_VIDEO = Path(__file__).resolve().parents[1] / "data" / "R042" / "R042-2013-08-18-VT1.zip"


def make_inputs(root: Path) -> None:
    """The scratch folder's files: a 40 s session with truth and a square maze, a map run's folder, broken
    files of each kind."""
    n, fs = 8000, 200.0
    t = np.arange(n) / fs
    xy = np.c_[0.5 + 0.4 * np.cos(t / 3), 0.5 + 0.4 * np.sin(t / 3)]
    truth = {"pos": xy, "speed": np.full(n, 0.4 / 3), "direction": t / 3 + np.pi / 2}
    Session(lfp=np.zeros((n, 2), np.float32), fs=fs, tracking=Tracking(t[::8], xy[::8]), truth=truth).save(root / "s.h5")
    os.link(root / "s.h5", root / "link.h5")
    (root / "maze.json").write_text(json.dumps({"name": "square", "nodes": [[0.1, 0.1], [0.9, 0.1], [0.9, 0.9], [0.1, 0.9]],
                                                "edges": [[0, 1], [1, 2], [2, 3], [3, 0]]}))
    (root / "far.json").write_text('{"name": "far", "nodes": [[0, 0], [1e9, 0]], "edges": [[0, 1]]}')
    (root / "m.pt").write_bytes(b"not a checkpoint")
    (root / "x.nwb").write_bytes(b"not an nwb file")
    (root / "empty.npz").write_bytes(b"")
    (root / "file").write_text("")
    (root / "big.toml").write_text('[[sweep]]\nname = "big"\ngrid = [20000]\n')
    steps = np.arange(0.125, 4.0, 0.125)
    (root / "map").mkdir()
    (root / "map" / "decodes.csv").write_text("t,x,y,speed,direction\n" + "".join(f"{v},{v},{v},0.1,0\n" for v in steps))
    rows = [f"{i},{v},{v},{v},0,{v},{v},,,," for i, v in enumerate(steps)]
    rows[3], rows[4] = rows[4], rows[3]
    (root / "map" / "trajectory.csv").write_text("step,t,x,y,theta,online_x,online_y,aligned_x,aligned_y,ref_x,ref_y\n"
                                                 + "\n".join(rows) + "\n")
    rec = root / "R1"
    rec.mkdir()
    if R042_VIDEO.exists():
        with zipfile.ZipFile(R042_VIDEO) as z, z.open("VT1.nvt") as f:
            raw = f.read(16384 + 2000 * 1828)
        with zipfile.ZipFile(rec / "R1-VT1.zip", "w", zipfile.ZIP_DEFLATED) as z:
            z.writestr("VT1.nvt", raw)
    path = root / "path.csv"
    path.write_text("t,x,y\n" + "".join(f"{v:.2f},{0.5 + 0.3 * np.cos(v / 5):.4f},0.5\n" for v in np.arange(0, 60, 0.04))
                    + "100000,0.5,0.5\n")


#: (case, command line with {d} for the scratch folder, expected exit code).
CASES = [
    ("import-nwb over its input", CLI + ["import-nwb", "{d}/x.nwb", "--out", "{d}/x.nwb"], 2),
    ("export-nwb over the session", CLI + ["export-nwb", "{d}/s.h5", "--map", "{d}/map", "--out", "{d}/s.h5"], 2),
    ("export-nwb --into over --out", CLI + ["export-nwb", "{d}/s.h5", "--map", "{d}/map", "--into", "{d}/x.nwb",
                                            "--out", "{d}/x.nwb"], 2),
    ("export-nwb into the map folder's decodes", CLI + ["export-nwb", "{d}/s.h5", "--map", "{d}/map", "--out",
                                                        "{d}/map/decodes.csv"], 2),
    ("import-neuralynx over its video", CLI + ["import-neuralynx", "{d}/R1", "--out", "{d}/R1/R1-VT1.zip"], 2),
    ("train-odometry over a hard link", CLI + ["train-odometry", "{d}/s.h5", "--out", "{d}/link.h5"], 2),
    ("export-trajectory over the session", CLI + ["export-trajectory", "{d}/s.h5", "--out", "{d}/s.h5"], 2),
    ("decode-bayes over the session", CLI + ["decode-bayes", "{d}/s.h5", "--out", "{d}/s.h5"], 2),
    ("decode --table over the model", CLI + ["decode", "{d}/s.h5", "--model", "{d}/m.pt", "--out", "{d}/d.csv",
                                             "--table", "{d}/m.pt"], 2),
    ("--log-file the session", CLI + ["info", "{d}/s.h5", "--log-file", "{d}/s.h5"], 2),
    ("--log-file a folder", CLI + ["info", "{d}/s.h5", "--log-file", "{d}/map"], 2),
    ("--log-file under a file", CLI + ["info", "{d}/s.h5", "--log-file", "{d}/file/run.log"], 2),
    ("--out under a file", CLI + ["export-trajectory", "{d}/s.h5", "--out", "{d}/file/t.csv"], 2),
    ("empty --odometry file", CLI + ["map", "{d}/s.h5", "--view-cells", "lfp", "--model", "{d}/m.pt", "--odometry",
                                     "{d}/empty.npz", "--out", "{d}/novel", "--quiet"], 3),
    ("export-nwb of an unordered trajectory", CLI + ["export-nwb", "{d}/s.h5", "--map", "{d}/map", "--out",
                                                     "{d}/o.nwb", "--no-lfp"], 3),
    ("import-nwb of a file that is not NWB", CLI + ["import-nwb", "{d}/x.nwb", "--out", "{d}/o.h5"], 3),
    ("--bayes-window 1e-9", CLI + ["decode-bayes", "{d}/s.h5", "--out", "{d}/d.csv", "--bayes-window", "1e-9"], 2),
    ("--bayes-window 1e9", CLI + ["decode-bayes", "{d}/s.h5", "--out", "{d}/d.csv", "--bayes-window", "1e9"], 2),
    ("map --maze 1e9 m wide", CLI + ["map", "{d}/s.h5", "--maze", "{d}/far.json", "--out", "{d}/m1", "--decoder",
                                     "oracle", "--quiet"], 3),
    ("stress grid = [20000]", CLI + ["stress", "{d}/s.h5", "--maze", "{d}/maze.json", "--grid", "{d}/big.toml",
                                     "--out", "{d}/st"], 3),
    ("--sequence-length 1e8", CLI + ["map", "{d}/s.h5", "--view-cells", "lfp", "--model", "{d}/m.pt",
                                     "--sequence-length", "100000000", "--out", "{d}/novel"], 2),
    ("generate --mains nan", GENERATE + ["--out", "{d}/g.h5", "--minutes", "0.05", "--mains", "nan", "--quiet"], 2),
    ("generate --chunk-s inf", GENERATE + ["--out", "{d}/g.h5", "--minutes", "0.05", "--chunk-s", "inf", "--quiet"], 2),
    ("generate a 23-digit --seed", GENERATE + ["--out", "{d}/g.h5", "--minutes", "0.05", "--seed",
                                               "12345678901234567890123", "--quiet"], 2),
    ("generate a maze 1e9 m wide", GENERATE + ["--out", "{d}/g.h5", "--minutes", "0.05", "--maze", "{d}/far.json",
                                               "--quiet"], 2),
    ("generate a trajectory with a stray row", GENERATE + ["--out", "{d}/g.h5", "--trajectory", "{d}/path.csv",
                                                           "--quiet"], 2),
    ("generate --tetrodes hpc=100000", GENERATE + ["--out", "{d}/g.h5", "--minutes", "0.05", "--tetrodes",
                                                   "hpc=100000", "--quiet"], 2),
    ("generate over its --trajectory", GENERATE + ["--out", "{d}/path.csv", "--trajectory", "{d}/path.csv",
                                                   "--quiet"], 2),
]


def digests(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*"))
            if p.is_file()}


def replay(root: Path, only: str | None) -> list[dict]:
    results = []
    for name, argv, expected in CASES:
        if only and only not in name:
            continue
        before = digests(root)
        done = subprocess.run([a.replace("{d}", str(root)) for a in argv], capture_output=True, text=True,
                              timeout=600, env=os.environ)
        after = digests(root)
        intact = all(after.get(k) == v for k, v in before.items())
        results.append({"case": name, "expected": expected, "got": done.returncode,
                        "traceback": "Traceback" in done.stderr, "inputs intact": intact,
                        "ok": done.returncode == expected and "Traceback" not in done.stderr and intact,
                        "message": (done.stderr.strip().splitlines() or [""])[-1][:110]})
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", default=None, metavar="TEXT", help="replay only the cases whose name holds TEXT")
    parser.add_argument("--keep", type=Path, default=None, metavar="DIR",
                        help="make the scratch files in DIR (created; must be empty) and keep them")
    args = parser.parse_args(argv)
    if args.keep is not None and args.keep.exists() and any(args.keep.iterdir()):
        parser.error(f"--keep {args.keep} is not empty")
    with tempfile.TemporaryDirectory() as scratch:
        root = args.keep or Path(scratch)
        root.mkdir(parents=True, exist_ok=True)
        make_inputs(root)
        results = replay(root, args.only)
    print("| case | expected | got | traceback | inputs intact | ok | last line |")
    print("|---|---|---|---|---|---|---|")
    for r in results:
        print(f"| {r['case']} | {r['expected']} | {r['got']} | {'yes' if r['traceback'] else 'no'} | "
              f"{'yes' if r['inputs intact'] else 'NO'} | {'ok' if r['ok'] else 'FAIL'} | {r['message']} |")
    failed = sum(not r["ok"] for r in results)
    print(f"\n{len(results) - failed} of {len(results)} cases behaved")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
