"""Make the map picture shown in the README: a 10-min generated session (seed 3) mapped with the oracle decoder.

Usage: python tools/readme_figure.py [--out tools/figures]   (about a minute on 2 cores)
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

from brainslam_ti.cli import main as brainslam
from synth.generate import main as generate


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "figures", help="folder for map_oracle.png")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        session = Path(tmp) / "session.h5"
        if generate(["--out", str(session), "--minutes", "10", "--seed", "3", "--quiet"]):
            return 1
        if brainslam(["map", str(session), "--out", str(Path(tmp) / "map"), "--decoder", "oracle", "--quiet"]):
            return 1
        args.out.mkdir(parents=True, exist_ok=True)
        shutil.copy(Path(tmp) / "map" / "map.png", args.out / "map_oracle.png")
        shutil.copy(Path(tmp) / "map" / "metrics.json", args.out / "map_oracle_metrics.json")
    print(f"wrote {args.out / 'map_oracle.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
