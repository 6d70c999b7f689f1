"""The README's main job on several generator seeds: what a new user sees (issue 24).

For each seed: `python -m synth.generate --out DIR/s<S>/session.h5 --minutes 5 --seed S`, then `brainslam-ti map
DIR/s<S>/session.h5 --out DIR/s<S>/map --train-minutes 3` (the quick start's commands, the seed added), timed.
Printed per seed from the run's metrics.json: the wall time of both commands and the load average at the end, the
world-frame MAE (cm) of the decodes, of the RTS smoother and of the best offline baseline given the same decodes,
and of RatSLAM's final map. The training budget is wall-clock time, so a busier machine trains fewer steps.
Synthetic data, not rats; the seeds are tuning seeds (< 100).

    python tools/bench_quickstart.py [--seeds 0,1,2] [--out bench_quickstart]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

#: Offline baselines of a map run (metrics.json 'baselines'); the skeleton HMM is compared only with a back end
#: that uses the skeleton, which RatSLAM does not.
OFFLINE = ("rts_smoother", "grid_hmm")


def run_seed(seed: int, out: Path) -> dict:
    """Both quick-start commands for one seed; returns the seed's figures."""
    folder = out / f"s{seed}"
    folder.mkdir(parents=True, exist_ok=True)
    bin_dir = Path(sys.executable).parent
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "synth.generate", "--out", str(folder / "session.h5"), "--minutes", "5",
                    "--seed", str(seed), "--quiet"], check=True)
    subprocess.run([str(bin_dir / "brainslam-ti"), "map", str(folder / "session.h5"), "--out", str(folder / "map"),
                    "--train-minutes", "3", "--quiet"], check=True)
    wall = time.perf_counter() - start
    m = json.loads((folder / "map" / "metrics.json").read_text())
    mae = {k: m["baselines"][k]["world_mae_cm"] for k in ("decoded", *OFFLINE)}
    best = min(OFFLINE, key=mae.get)
    return {"seed": seed, "wall_s": wall, "load": os.getloadavg()[0], "decoded": mae["decoded"], "rts": mae["rts_smoother"],
            "best": best, "best_cm": mae[best], "final": m["modes"]["full"]["final"]["world_mae_cm"]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="0,1,2", help="generator seeds, comma-separated (default 0,1,2)")
    p.add_argument("--out", type=Path, default=Path("bench_quickstart"), help="folder for the sessions and map runs")
    args = p.parse_args(argv)
    try:
        seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        p.error(f"--seeds must be integers separated by commas, got {args.seeds!r}")
    for seed in seeds:
        r = run_seed(seed, args.out)
        print(f"seed {r['seed']}: {r['wall_s']:.0f} s (load {r['load']:.1f}); world-frame MAE: decoded {r['decoded']:.1f} cm, "
              f"RTS smoother {r['rts']:.1f}, best offline baseline {r['best']} {r['best_cm']:.1f}, RatSLAM final map "
              f"{r['final']:.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
