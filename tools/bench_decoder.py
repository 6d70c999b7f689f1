"""Benchmark: decoder training step time (batch 8) and inference windows per second, per model preset.

    .venv/bin/python tools/bench_decoder.py [--steps 40] [--presets cpu,paper] [--threads 1,2]

Every preset and thread count times the same fixed number of steps (--steps, after 3 warm-up steps), never a
time budget, so each row measures the same work. Windows are (64 frames, 18 bands, 16 electrodes), the shape
of both feature presets at 2 kHz. Times are noisy on shared machines, so each result is also printed as a
multiple of a reference workload timed in the same process (a 512 x 512 float32 matrix product, repeated 50
times). --threads lists torch thread counts to compare (default: all usable CPUs only); while other
processes load the cores, one thread can be far faster than two because OpenMP threads then spin at every
barrier.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import torch

from brainslam_ti.decoders.cnn.model import Decoder, ModelConfig, TargetScale
from brainslam_ti.decoders.cnn.train import TrainConfig, losses, make_optimiser, set_threads, total_loss

SHAPE = (64, 18, 16)


def reference_s() -> float:
    a = torch.randn(512, 512)
    t0 = time.perf_counter()
    for _ in range(50):
        a @ a
    return time.perf_counter() - t0


def bench(preset: str, steps: int) -> dict:
    torch.manual_seed(0)
    model = Decoder(ModelConfig.preset(preset), SHAPE, TargetScale((0.65, 0.85), 0.4, 0.1, 0.1))
    cfg = TrainConfig.preset(preset)
    opt = make_optimiser(model, cfg)
    x = torch.randn(cfg.batch_size, *SHAPE)
    target = {"pos": torch.zeros(cfg.batch_size, 2), "speed": torch.zeros(cfg.batch_size), "direction": torch.zeros(cfg.batch_size), "moving": torch.ones(cfg.batch_size, dtype=torch.bool)}
    model.train()
    for i in range(steps + 3):
        if i == 3:
            t0 = time.perf_counter()
        opt.zero_grad()
        total_loss(cfg, losses(model, x, target)).backward()
        opt.step()
    step_s = (time.perf_counter() - t0) / steps
    model.eval()
    batch = torch.randn(256, *SHAPE)
    model.predict(batch[:16])
    t0 = time.perf_counter()
    reps = 3
    for _ in range(reps):
        model.predict(batch)
    infer_wps = reps * len(batch) / (time.perf_counter() - t0)
    return {"params": sum(p.numel() for p in model.parameters()), "step_s": step_s, "infer_wps": infer_wps}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--presets", default="cpu,paper")
    ap.add_argument("--threads", default=None, help="comma-separated torch thread counts (default: default_threads(), the usable CPUs less one)")
    args = ap.parse_args()
    counts = [int(v) for v in args.threads.split(",")] if args.threads else [set_threads()]
    results = {}
    for threads in counts:
        set_threads(threads)
        for preset in args.presets.split(","):
            results[preset, threads] = bench(preset, args.steps)
    set_threads(max(counts))
    ref = reference_s()  # timed last: running it first slowed the next model's steps ~20x on the 2-core VM
    print(f"torch {torch.__version__}; reference workload {ref * 1000:.1f} ms with {max(counts)} threads; load {os.getloadavg()[0]:.1f}")
    print(f"{'preset':<8}{'threads':>8}{'params':>10}{'step ms':>10}{'x ref':>8}{'steps/min':>11}{'infer win/s':>13}{'x ref':>8}")
    for (preset, threads), r in results.items():
        print(
            f"{preset:<8}{threads:>8}{r['params']:>10}{1000 * r['step_s']:>10.1f}{r['step_s'] / ref:>8.2f}{60 / r['step_s']:>11.0f}"
            f"{r['infer_wps']:>13.0f}{r['infer_wps'] * ref:>8.2f}"
        )
    print("(step: one AMSGrad step on a batch of 8 windows; x ref: step time / reference, windows/s x reference)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
