"""The novel-maze experiment A -> B over held-out seeds: mean and 95 % interval of every headline number.

Per seed s: session A = seed s, cells seed s, environment 0, the default figure-8 (with tracking); session B =
seed s, cells seed s, environment 1, a plus maze; both `--minutes` long. The CNN trains on A for exactly
`--epochs` epochs (the cpu preset's 500-step epochs) and the cortical odometry model is fitted on A
(`odometry.train_odometry`); B is mapped from its LFP alone (`pipelines.novel.map_novel`) with
each `--embedding`. Times: generation, training (CNN and odometry model) and mapping per seed (2-core machine); a model already
trained to the asked epochs is reused (training resumes from its last epoch).

    python tools/bench_novel.py --seeds 1000 1001 1002 --out runs/bench_novel
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy import stats

from brainslam_ti.decoders.cnn.train import train_decoder
from brainslam_ti.decoders.familiarity import FamiliarityConfig
from brainslam_ti.outputs.run_folder import strict_json
from brainslam_ti.pipelines.novel import NovelConfig, map_novel
from brainslam_ti.decoders.odometry import train_odometry
from synth.generate import main as generate

PLUS = {"name": "plus", "nodes": [[0.6, 0.6], [0.6, 0.0], [1.2, 0.6], [0.6, 1.2], [0.0, 0.6]],
        "edges": [[0, 1], [0, 2], [0, 3], [0, 4]]}

#: name -> path in the metrics of one embedding run
ROWS = {
    "lfp similarity ATE (cm)": ("modes", "lfp", "final", "similarity_rmse_cm"),
    "lfp scale factor": ("modes", "lfp", "final", "scale_factor"),
    "odometry only similarity ATE (cm)": ("modes", "odometry_only", "final", "similarity_rmse_cm"),
    "odometry only / lfp": ("odometry_only_over_lfp",),
    "lfp erroneous links": ("modes", "lfp", "links", "erroneous"),
    "lfp loop-closing links": ("modes", "lfp", "links", "loop_closing"),
    "lfp closure precision": ("modes", "lfp", "loop_closure", "precision"),
    "lfp closure recall": ("modes", "lfp", "loop_closure", "recall"),
    "lfp map junctions": ("modes", "lfp", "topology", "map_junctions"),
    "lfp map cycles": ("modes", "lfp", "topology", "map_cycles"),
    "lfp right topology": ("modes", "lfp", "topology", "right_topology"),
    "A-decoder positions on B, similarity ATE (cm)": ("baselines", "decoded_positions", "similarity_rmse_cm"),
    "time-shifted control, similarity ATE (cm)": ("baselines", "time_shifted_control", "similarity_rmse_cm"),
    "speed MAE moving (cm/s)": ("odometry", "speed_mae_moving_cm_s"),
    "turn error per junction (deg)": ("odometry", "turn_error_deg_mean"),
    "mapping time (s)": ("total_s",),
}


def _get(d: dict, path: tuple):
    for k in path:
        d = d[k]
    return float(d)


def interval(values: list[float]) -> tuple[float, float]:
    """Mean and half-width of the 95 % t-interval of values (nan half-width for one value)."""
    v = np.asarray(values, dtype=np.float64)
    if len(v) < 2:
        return float(v.mean()), float("nan")
    return float(v.mean()), float(stats.t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / np.sqrt(len(v)))


def run_seed(seed: int, out: Path, minutes: float, epochs: int, embeddings: list[str], base: NovelConfig,
             realism: float | None = None) -> dict:
    """Generate A and B of one seed, train on A, map B with each embedding; metrics by embedding plus times."""
    out.mkdir(parents=True, exist_ok=True)
    maze = out / "plus.json"
    maze.write_text(json.dumps(PLUS))
    a, b, model = out / f"A{seed}.h5", out / f"B{seed}.h5", out / f"A{seed}.pt"
    t0 = time.perf_counter()
    for path, extra in ((a, []), (b, ["--environment", "1", "--maze", str(maze)])):
        if not path.exists():
            level = [] if realism is None else ["--realism", str(realism)]
            generate(["--out", str(path), "--minutes", str(minutes), "--seed", str(seed), "--cells-seed", str(seed),
                      "--quiet", *level, *extra])
    t1 = time.perf_counter()
    ckpt = train_decoder(a, model, preset="cpu", epochs=epochs, progress=False)
    t2 = time.perf_counter()
    train_odometry(a, out / f"A{seed}.odometry.npz", model_path=model, progress=False)
    t3 = time.perf_counter()
    runs = {}
    for name in embeddings:
        cfg = replace(base, familiarity=replace(base.familiarity, embedding=name))
        runs[name], _, _ = map_novel(b, model, cfg, progress=False, odometry_path=out / f"A{seed}.odometry.npz")
    # the CNN's training time as its checkpoint records it (a reused checkpoint costs nothing here)
    return {"runs": runs, "generate_s": t1 - t0, "train_s": float(ckpt["elapsed_s"]) + (t3 - t2)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, nargs="+", default=[1000, 1001, 1002], help="held-out seeds (>= 1000 for reports)")
    p.add_argument("--minutes", type=float, default=25.0, help="length of A and B (default %(default)s)")
    p.add_argument("--epochs", type=int, default=8, help="training epochs of 500 steps on A (default %(default)s: 4000 steps)")
    p.add_argument("--embedding", nargs="+", default=["cnn"], choices=("tc", "cnn", "bandpower"))
    p.add_argument("--realism", type=float, default=None,
                   help="the generator's realism factor (default: the default difficulty's, realistic; 0: stationary)")
    p.add_argument("--out", type=Path, default=Path("runs/bench_novel"), help="sessions and models per seed (reused when there)")
    args = p.parse_args(argv)
    if args.epochs < 1 or not args.minutes > 0 or (args.realism is not None and not (math.isfinite(args.realism)
                                                                                     and args.realism >= 0)):
        p.error(f"--epochs must be >= 1, --minutes > 0 and --realism a finite number >= 0; got {args.epochs}, "
                f"{args.minutes}, {args.realism}")
    results = {}
    for seed in args.seeds:
        results[seed] = run_seed(seed, args.out / f"seed{seed}", args.minutes, args.epochs, args.embedding, NovelConfig(),
                                 args.realism)
        (args.out / "results.json").write_text(json.dumps(strict_json({str(k): v for k, v in results.items()}), indent=1))
        print(f"seed {seed}: generate {results[seed]['generate_s']:.0f} s, train {results[seed]['train_s']:.0f} s, "
              + ", ".join(f"{n} map {r['total_s']:.0f} s" for n, r in results[seed]["runs"].items()), flush=True)
    print(f"\nseeds {args.seeds}, {args.minutes:g}-min sessions, {args.epochs * 500} training steps on A; mean +- 95 % interval")
    for name in args.embedding:
        print(f"\nembedding {name}")
        for label, path in ROWS.items():
            m, h = interval([_get(results[s]["runs"][name], path) for s in args.seeds])
            print(f"  {label:<48}{m:>9.2f} +- {h:.2f}")
        total = [results[s]["train_s"] + results[s]["runs"][name]["total_s"] for s in args.seeds]
        m, h = interval(total)
        print(f"  {'A -> B time: train on A + map B (s)':<48}{m:>9.1f} +- {h:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
