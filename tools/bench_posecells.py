"""Pose-cell step cost: active-region Taichi kernels vs the dense NumPy reference, same run, same inputs.

The drive is a rat-like stream: 0.1 cell/step along a slowly turning heading, decoded-heading jitter, and a
view-cell injection near the bump every 5th step. Each backend runs --rounds rounds per grid, the two
backends alternating, and the round with the lowest median counts (other users of the machine only ever
add time). Prints ms/step (median and mean over that round's timed steps), the NumPy / Taichi ratio per
grid, the 61/21 cost ratio, and the start-up of a fresh process: import + ti.init, then construction (which
compiles the kernel or loads it from the offline cache, and builds the launch context) + the first step.

Targets (issue 5): <= 0.5 ms/step at 61x61x36, >= 10x the NumPy reference, 61x61x36 <= 1.5x 21x21x36,
first step < 2 s with a warm cache. OpenRatSLAM's C++: 0.63 / 0.96 / 4.0 ms/step on this kind of machine.

    python tools/bench_posecells.py [--steps 3000] [--numpy-steps 300]
"""

import argparse
import os
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np

FIRST_STEP = """
import time
t0 = time.perf_counter()
from brainslam_ti.slam import _taichi
from brainslam_ti.slam.config import RatSLAMConfig
from brainslam_ti.slam.posecells import TaichiPoseCells
t1 = time.perf_counter()
pc = TaichiPoseCells(RatSLAMConfig(), start=(10, 10, 0))
pc.step(0.1, 0.0)
t2 = time.perf_counter()
print(f"{t1 - t0:.3f} {t2 - t1:.3f}")
"""


def first_step_times():
    """(import + ti.init s, construction + first step s) in a fresh interpreter."""
    out = subprocess.run([sys.executable, "-c", FIRST_STEP], capture_output=True, text=True, check=True,
                         env={**os.environ, "TI_SKIP_VERSION_CHECK": "ON"})
    setup, first = (float(v) for v in out.stdout.split()[-2:])
    return setup, first


def drive(steps, seed=0):
    rng = np.random.default_rng(seed)
    heading_rate = np.cumsum(rng.normal(0, 0.002, steps))
    vrot = np.clip(heading_rate, -0.05, 0.05) + rng.normal(0, 0.02, steps)
    inject = np.arange(steps) % 5 == 0
    offsets = rng.integers(-2, 3, (steps, 3))
    return np.full(steps, 0.1), vrot, inject, offsets


def time_steps(pc, steps, warmup=50):
    vtrans, vrot, inject, offsets = drive(steps + warmup)
    times = np.empty(steps)
    for i in range(steps + warmup):
        cell = tuple(np.add(pc.cell_of(pc.centre), offsets[i])) if inject[i] else None
        start = time.perf_counter()
        pc.step(vtrans[i], vrot[i], cell, 0.1)
        if i >= warmup:
            times[i - warmup] = time.perf_counter() - start
    return times * 1e3


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000, help="timed Taichi steps per grid")
    parser.add_argument("--numpy-steps", type=int, default=300, help="timed NumPy steps per grid")
    parser.add_argument("--rounds", type=int, default=3, help="rounds per backend and grid (best one counts)")
    args = parser.parse_args(argv)

    setup_s, first_s = first_step_times()
    print(f"fresh process: import + ti.init {setup_s:.2f} s, construction (compile / cache load) + first step "
          f"{first_s:.2f} s  [target < 2 s warm]")

    from brainslam_ti.slam.config import RatSLAMConfig
    from brainslam_ti.slam.posecells import NumpyPoseCells, TaichiPoseCells

    print(f"{'grid':>10} {'taichi ms (med/mean)':>21} {'numpy ms (med/mean)':>20} {'ratio':>6} "
          f"{'active':>6} {'box':>9}")
    medians = {}
    for n in (21, 30, 61):
        cfg = replace(RatSLAMConfig(), nx=n, ny=n)
        rounds = {"taichi": [], "numpy": []}
        for _ in range(args.rounds):
            fast = TaichiPoseCells(cfg, start=(n // 2, n // 2, 0))
            rounds["taichi"].append(time_steps(fast, args.steps))
            rounds["numpy"].append(time_steps(NumpyPoseCells(cfg, start=(n // 2, n // 2, 0)), args.numpy_steps))
        t_fast = min(rounds["taichi"], key=np.median)
        t_ref = min(rounds["numpy"], key=np.median)
        medians[n] = np.median(t_fast)
        box = "x".join(str(w) for w in fast.box[:, 1])
        print(f"{n:>4}x{n}x36 {np.median(t_fast):>10.3f} / {t_fast.mean():<8.3f} {np.median(t_ref):>9.3f} / "
              f"{t_ref.mean():<8.3f} {np.median(t_ref) / np.median(t_fast):>6.1f} {fast.n_active:>6} {box:>9}")
    print(f"61x61x36 / 21x21x36 Taichi cost: {medians[61] / medians[21]:.2f}  [target <= 1.5]")
    print(f"61x61x36 Taichi: {medians[61]:.3f} ms/step  [target <= 0.5; OpenRatSLAM C++ 4.0]")


if __name__ == "__main__":
    main()
