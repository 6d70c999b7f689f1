"""Copy the README's pictures from a held-out run of tools/bench_slam.py (so they come from a script, on a
seed no tuning used).

  python tools/bench_slam.py --seeds 5 --out bench_slam
  python tools/readme_figure.py --bench bench_slam [--seed 1000] [--out tools/figures]

For each decoder run found (oracle, cnn) it writes map_<decoder>.png, report_<decoder>.png and
map_<decoder>_metrics.json into --out, and the bench's whole report as bench_slam_report.md.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bench", type=Path, default=Path("bench_slam"), help="the --out folder of tools/bench_slam.py")
    parser.add_argument("--seed", type=int, default=1000, help="which held-out seed's maps to show (default 1000)")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "figures", help="folder for the PNGs and metrics")
    args = parser.parse_args(argv)
    if not args.bench.is_dir():
        parser.error(f"no such folder: {args.bench} (the --out folder of tools/bench_slam.py)")
    found = 0
    for decoder in ("oracle", "cnn"):
        run = args.bench / decoder / f"seed{args.seed}"
        if not (run / "metrics.json").exists():
            continue
        args.out.mkdir(parents=True, exist_ok=True)
        shutil.copy(run / "map.png", args.out / f"map_{decoder}.png")
        shutil.copy(run / "report.png", args.out / f"report_{decoder}.png")
        shutil.copy(run / "metrics.json", args.out / f"map_{decoder}_metrics.json")
        print(f"wrote {args.out / f'map_{decoder}.png'} and report_{decoder}.png from {run}")
        found += 1
    if not found:
        parser.error(f"no bench_slam run of seed {args.seed} under {args.bench}: run tools/bench_slam.py first")
    if (args.bench / "report.md").exists():
        shutil.copy(args.bench / "report.md", args.out / "bench_slam_report.md")
        print(f"wrote {args.out / 'bench_slam_report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
