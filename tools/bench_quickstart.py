"""The README's main job on several generator seeds: what a new user sees (issue 24).

For each seed: `python -m synth.generate --out DIR/s<S>/session.h5 --minutes 5 --seed S`, then `brainslam-ti map
DIR/s<S>/session.h5 --out DIR/s<S>/map --train-minutes 3` (the quick start's commands, the seed added), timed.
Printed per seed from the run's metrics.json: the wall time of both commands and the load average at the end, the
world-frame MAE (cm) of the decodes, of the RTS smoother and of the best offline baseline given the same decodes,
and of RatSLAM's final map; from its decoder_table.json the CNN's location MAE and that of its causal track filter,
beside the causal baselines of the same decodes (Kalman filter, grid HMM filter). The training budget is
wall-clock time, so a busier machine trains fewer steps.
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
#: Causal baselines of a map run, beside the decoder's causal track filter (the decoder table's track row).
CAUSAL = ("kalman_filter", "grid_hmm_filter")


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
    mae = {k: m["baselines"][k]["world_mae_cm"] for k in ("decoded", *OFFLINE, *CAUSAL)}
    best = min(OFFLINE, key=mae.get)
    table = json.loads((folder / "map" / "decoder_table.json").read_text())
    track = table.get("track_filter", {}).get("location_mae_cm", float("nan"))  # absent where no track was fitted
    return {"seed": seed, "wall_s": wall, "load": os.getloadavg()[0], "decoded": mae["decoded"], "rts": mae["rts_smoother"],
            "best": best, "best_cm": mae[best], "final": m["modes"]["full"]["final"]["world_mae_cm"],
            "causal": {k: mae[k] for k in CAUSAL}, "table_cnn": table["cnn"]["location_mae_cm"], "track": track}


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
              f"{r['final']:.1f}; decoder table: CNN {r['table_cnn']:.1f} cm, through the causal track filter "
              f"{r['track']:.1f} (causal baselines: " + ", ".join(f"{k} {v:.1f}" for k, v in r["causal"].items()) + ")",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
