"""Make the map pictures shown in the README from generated sessions.

  python tools/readme_figure.py [--out tools/figures]         oracle decoder, 10-min session (seed 3): ~1 min
  python tools/readme_figure.py --cnn [--out tools/figures]   CNN (cpu preset, `map`'s default 10-min training
                                                              budget), 25-min session (seed 0): ~15 min on 2 cores

Each writes map_<decoder>.png and map_<decoder>_metrics.json into --out.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

from brainslam_ti.cli import main as brainslam
from synth.generate import main as generate

#: decoder -> (session minutes, seed, extra `brainslam-ti map` arguments)
RUNS = {"oracle": (10, 3, ["--decoder", "oracle"]), "cnn": (25, 0, [])}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "figures", help="folder for the PNG and metrics")
    parser.add_argument("--cnn", action="store_true", help="the CNN map (trains a decoder) instead of the oracle map")
    args = parser.parse_args(argv)
    decoder = "cnn" if args.cnn else "oracle"
    minutes, seed, extra = RUNS[decoder]
    with tempfile.TemporaryDirectory() as tmp:
        session, out = Path(tmp) / "session.h5", Path(tmp) / "map"
        if generate(["--out", str(session), "--minutes", str(minutes), "--seed", str(seed), "--quiet"]):
            return 1
        if brainslam(["map", str(session), "--out", str(out), *extra, "--quiet"]):
            return 1
        args.out.mkdir(parents=True, exist_ok=True)
        shutil.copy(out / "map.png", args.out / f"map_{decoder}.png")
        shutil.copy(out / "metrics.json", args.out / f"map_{decoder}_metrics.json")
    print(f"wrote {args.out / f'map_{decoder}.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
