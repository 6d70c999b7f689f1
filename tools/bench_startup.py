"""Start-up time of the command line: `brainslam-ti --help`, `info SESSION` and `fit-maze --help`, each beside
`python -c pass` and `python -c "import numpy"` run alternately in the same run (median of --repeats fresh
processes each), printed in seconds and as ratios to `python -c pass`. Target (issue 25): --help within 1 s on a
warm cache.

    .venv/bin/python tools/bench_startup.py [--repeats 7] [--session S.h5]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _seconds(argv: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=7, help="fresh processes per command (default %(default)s)")
    p.add_argument("--session", type=Path, default=None, help="session for `info` (default: a 0.2-min synthetic one)")
    args = p.parse_args(argv)
    if args.repeats < 1:
        p.error("--repeats must be at least 1")
    with tempfile.TemporaryDirectory() as tmp:
        session = args.session
        if session is None:
            session = Path(tmp) / "s.h5"
            subprocess.run([sys.executable, "-m", "synth.generate", "--out", str(session), "--minutes", "0.2",
                            "--tetrodes", "hpc=1", "--quiet"], cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
        elif not session.exists():
            p.error(f"--session {session} does not exist")
        commands = {
            "python -c pass": [sys.executable, "-c", "pass"],
            "python -c 'import numpy'": [sys.executable, "-c", "import numpy"],
            "brainslam-ti --help": [sys.executable, "-m", "brainslam_ti.cli", "--help"],
            "brainslam-ti fit-maze --help": [sys.executable, "-m", "brainslam_ti.cli", "fit-maze", "--help"],
            "brainslam-ti info SESSION": [sys.executable, "-m", "brainslam_ti.cli", "info", str(session)],
        }
        times: dict[str, list[float]] = {name: [] for name in commands}
        for _ in range(args.repeats):  # alternate, so that load changes hit every command alike
            for name, command in commands.items():
                times[name].append(_seconds(command))
    base = statistics.median(times["python -c pass"])
    print(f"{'command':<32}{'median s':>10}{'x python -c pass':>18}")
    for name, values in times.items():
        median = statistics.median(values)
        print(f"{name:<32}{median:>10.3f}{median / base:>18.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
