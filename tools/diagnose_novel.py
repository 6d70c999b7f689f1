"""Where a novel-maze map loses, on one A -> B pair of `tools/bench_novel.py` (use a tuning seed, < 100).

B is decoded once (`novel.novel_inputs`); then, each a full LFP mapping of B scored against its truth:
  match    the view-cell match threshold x sequence length (cnn templates);
  oracle   the decoded odometry replaced by B's true travel direction (plus a constant offset, which the relative
           rotation ignores), true speed, or both: how much each half of the odometry costs;
  control  every template mixed (0.5) with that of a random window from anywhere: the counterpart of the
           place-paired mix of `tools/bench_aliasing.py`.

    python tools/bench_novel.py --seeds 1 --out runs/tune_novel
    python tools/diagnose_novel.py --dir runs/tune_novel/seed1 --seed 1
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from brainslam_ti.decoders.familiarity import unit_rows
from brainslam_ti.pipelines.novel import NovelConfig, NovelInputs, map_inputs, novel_inputs
from brainslam_ti.slam.viewcells import VectorMatch

#: Direction offset (rad) added to the true direction in the oracle rows: any constant works.
OFFSET_RAD = 2.7


def show(name: str, metrics: dict) -> None:
    lfp, odo = metrics["modes"]["lfp"], metrics["modes"]["odometry_only"]
    print(f"  {name:<34} LFP map {lfp['final']['similarity_rmse_cm']:6.1f} cm  odometry only {odo['final']['similarity_rmse_cm']:6.1f} cm  "
          f"erroneous links {lfp['links']['erroneous']:5d}  precision {lfp['loop_closure']['precision']:.2f}  "
          f"recall {lfp['loop_closure']['recall']:.2f}", flush=True)


def with_odometry(inputs: NovelInputs, speed: bool, direction: bool) -> NovelInputs:
    """The inputs with B's true speed and/or direction (+ OFFSET_RAD) as odometry."""
    d = inputs.decodes
    new = replace(d, speed=np.nan_to_num(d.ref_speed) if speed else d.speed,
                  direction=np.mod(np.nan_to_num(d.ref_direction) + OFFSET_RAD, 2 * np.pi) if direction else d.direction)
    return replace(inputs, decodes=new)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dir", type=Path, required=True, help="a seed folder of bench_novel (A{seed}.pt, B{seed}.h5, ...)")
    p.add_argument("--seed", type=int, required=True, help="its seed (names the files)")
    p.add_argument("--thresholds", type=float, nargs="+", default=[0.6, 0.7, 0.8])
    p.add_argument("--lengths", type=int, nargs="+", default=[8, 16], help="sequence lengths (templates)")
    args = p.parse_args(argv)
    missing = [str(f) for f in (args.dir / f"A{args.seed}.pt", args.dir / f"A{args.seed}.odometry.npz", args.dir / f"B{args.seed}.h5")
               if not f.is_file()]
    if missing:
        p.error(f"no such file: {', '.join(missing)} (run tools/bench_novel.py --seeds {args.seed} first)")
    if args.seed >= 1000:
        print("note: seeds >= 1000 are held out for reports; diagnose on a tuning seed", file=sys.stderr)
    base = NovelConfig()
    inputs = novel_inputs(args.dir / f"B{args.seed}.h5", args.dir / f"A{args.seed}.pt", base, progress=False,
                          odometry_path=args.dir / f"A{args.seed}.odometry.npz")
    print("match: threshold x sequence length")
    for thr in args.thresholds:
        for length in args.lengths:
            cfg = replace(base, match=VectorMatch(threshold=thr), familiarity=replace(base.familiarity, sequence_length=length))
            show(f"threshold {thr:g}, {length} templates", map_inputs(inputs, cfg, progress=False)[0])
    print("oracle odometry (default match)")
    for name, speed, direction in (("decoded", False, False), ("true direction", False, True), ("true speed", True, False),
                                   ("true speed and direction", True, True)):
        show(name, map_inputs(with_odometry(inputs, speed, direction), base, progress=False)[0])
    print("control: templates mixed 0.5 with a random window")
    unit = unit_rows(inputs.vectors)
    other = np.random.default_rng(0).permutation(len(unit))
    show("random-window mix 0.5", map_inputs(replace(inputs, vectors=(0.5 * unit + 0.5 * unit[other]).astype(np.float32)),
                                             base, progress=False)[0])
    return 0


if __name__ == "__main__":
    sys.exit(main())
