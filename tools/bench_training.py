"""Benchmark: CNN training recipes side by side in one process: location error against steps and wall time.

    .venv/bin/python tools/bench_training.py --session S.h5 [--recipes today:4000,new:1500] [--threads 1]
        [--seed 0] [--json out.json] [--eval-every 1]

Each recipe (`RECIPES`: a model config and a training config) trains its own model on the session's training
part for its fixed number of steps (name:steps), with its own cosine schedule over those steps. The runs take
turns epoch by epoch (`Trainer.epoch`: steps then validation), so a load that comes and goes on a shared
machine falls on all of them alike; only the epochs' own time (steps and validation) is counted as wall time.
After every epoch (with --eval-every K, every K-th and the last) the current weights decode the session's test
part (the last 20 %, never trained or validated on; not counted), giving the location MAE (cm) against steps and
against wall time.

Printed per recipe: each evaluation (steps, s, MAE cm), the mean time per step, the final MAE (and the final
speed and direction MAE), and for every
recipe after the first, the time it first reached the first recipe's final MAE (linear between evaluations;
intermediate points of a cosine run are not annealed, so this is conservative) and the ratio of the first
recipe's time to it, with the ratio of mean step times. With an s.d. head, the fraction of test errors within 1
and 2 predicted s.d. per axis (x, y) of the final model.
Tune on seeds < 100; report held-out seeds >= 1000.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch

from brainslam_ti.decoders.cnn.infer import as_decodes, predict
from brainslam_ti.decoders.cnn.model import ModelConfig
from brainslam_ti.decoders.cnn.train import Trainer, TrainConfig, calibrate_sd, set_threads
from brainslam_ti.decoders.table import errors
from brainslam_ti.features.compute import FeatureConfig, compute_features
from brainslam_ti.runtime.atomic import atomic_path

#: The cpu recipe before issue 24 (TrainConfig.cpu() of 484fe62, no s.d. head): the reference.
TODAY = (dataclasses.replace(ModelConfig.cpu(), sd_head=False, time_pool=1, he_init=False),
         TrainConfig(steps_per_epoch=500, val_max_windows=512, lr_schedule="cosine", input_noise_sd=2.0))


def _new(**kw) -> tuple[ModelConfig, TrainConfig]:
    return ModelConfig.cpu(), dataclasses.replace(TrainConfig.cpu(), **kw)


def _today(**kw) -> tuple[ModelConfig, TrainConfig]:
    return TODAY[0], dataclasses.replace(TODAY[1], **kw)


#: Recipes by name: (model config, training config). 'new' is today's cpu preset (`ModelConfig.cpu`,
#: `TrainConfig.cpu`); 'prev' the preset before the He init (torch's default init, lr 7e-4).
RECIPES = {
    "today": lambda: TODAY,
    "new": _new,
    "prev": lambda: (dataclasses.replace(ModelConfig.cpu(), he_init=False), dataclasses.replace(TrainConfig.cpu(), lr=7e-4)),
    "new_default_init": lambda: (dataclasses.replace(ModelConfig.cpu(), he_init=False), TrainConfig.cpu()),
    "new_lr1": lambda: _new(lr=7e-4),
    "new_lr3": lambda: _new(lr=2.1e-3),
    "ema": lambda: _new(ema_decay=0.999),
    "ema_fast": lambda: _new(ema_decay=0.995),
    "new_aug": lambda: _new(dropout_p=0.1, artefact_p=0.1),
    "new_speed2": lambda: _new(w_speed=2.0),
    "new_noise3": lambda: _new(input_noise_sd=3.0),
    "new_gain3": lambda: _new(gain_jitter_sd=0.3),
    "cl": lambda: _today(channels_last=True),
    "bf16": lambda: _today(bf16=True),
    "cl_b16": lambda: _today(channels_last=True, batch_size=16, lr=7e-4 * math.sqrt(2)),
    "cl_b16_lr2": lambda: _today(channels_last=True, batch_size=16, lr=2e-3),
    "cl_lr2": lambda: _today(channels_last=True, lr=1.4e-3),
    "pool2_lr2": lambda: (dataclasses.replace(TODAY[0], time_pool=2), dataclasses.replace(TODAY[1], channels_last=True, lr=1.4e-3)),
    "pool4_lr2": lambda: (dataclasses.replace(TODAY[0], time_pool=4), dataclasses.replace(TODAY[1], channels_last=True, lr=1.4e-3)),
    "cl_gain": lambda: _today(channels_last=True, gain_jitter_sd=0.2),
    "cl_drop": lambda: _today(channels_last=True, dropout_p=0.1),
    "cl_art": lambda: _today(channels_last=True, artefact_p=0.1),
    "cl_all": lambda: _today(channels_last=True, gain_jitter_sd=0.2, dropout_p=0.1, artefact_p=0.1),
}


def held_out_errors(trainer: Trainer, features, idx: np.ndarray) -> dict:
    """Location MAE (cm, mean Euclidean), speed MAE (cm/s) and direction MAE (deg, moving windows) of the
    trainer's current weights on windows idx with valid labels (`table.errors`)."""
    idx = idx[features.labels.valid[idx]]
    scores = errors(as_decodes(features, idx, predict(trainer.scored, features, idx)), features.config.min_speed_mps)
    return {k: scores[k] for k in ("location_mae_cm", "speed_mae_cm_s", "direction_mae_deg")}


def coverage(trainer: Trainer, features, idx: np.ndarray) -> dict:
    """Fractions of test errors within 1 and 2 calibrated s.d. per axis (calibration on the validation split,
    of the current weights: `calibrate_sd`)."""
    ckpt = {**trainer.ckpt, "best_state": {k: v.clone() for k, v in trainer.scored.state_dict().items()}}
    k = calibrate_sd(ckpt, features, trainer.val_idx)
    idx = idx[features.labels.valid[idx]]
    pred = predict(trainer.scored, features, idx)
    out = {"sd_scale": k}
    for axis, scale in zip(("x", "y"), k):
        z = np.abs(pred[axis] - getattr(features.labels, axis)[idx]) / (pred[f"{axis}_sd"] * scale)
        out[axis] = {"within_1sd": float(np.mean(z <= 1)), "within_2sd": float(np.mean(z <= 2))}
    return out


def time_to_reach(curve: list[dict], target: float) -> float | None:
    """Wall time (s) at which a curve of {'elapsed_s', 'mae_cm'} first reaches target, linear between points."""
    prev_t, prev_e = 0.0, math.inf
    for p in curve:
        if p["mae_cm"] <= target:
            if not math.isfinite(prev_e):
                return p["elapsed_s"]
            return prev_t + (p["elapsed_s"] - prev_t) * (prev_e - target) / (prev_e - p["mae_cm"])
        prev_t, prev_e = p["elapsed_s"], p["mae_cm"]
    return None


def parse_recipes(text: str) -> list[tuple[str, int]] | None:
    """[(name, steps)] of 'name:steps,...', or None if an item is not a known recipe with at least one step."""
    out = []
    for item in text.split(","):
        name, _, steps = item.partition(":")
        if name not in RECIPES or not steps.isdigit() or int(steps) < 1:
            return None
        out.append((name, int(steps)))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--session", required=True, help="session file (.h5)")
    ap.add_argument("--recipes", default="today:4000,new:1500", help="name:steps,... (the first is the reference)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="write the curves here")
    ap.add_argument("--eval-every", type=int, default=1, metavar="K",
                    help="decode the test part after every K-th epoch and the last (default 1; an ablation at fixed steps "
                         "needs only the last)")
    args = ap.parse_args(argv)
    recipes = parse_recipes(args.recipes)
    if recipes is None or len({n for n, _ in recipes}) != len(recipes):
        ap.error(f"--recipes {args.recipes}: give distinct name:steps items (steps >= 1; names {', '.join(RECIPES)})")
    if not Path(args.session).is_file():
        ap.error(f"--session {args.session}: no such file")
    if args.threads < 1 or args.eval_every < 1:
        ap.error(f"--threads and --eval-every must be >= 1, got {args.threads} and {args.eval_every}")
    set_threads(args.threads)
    features = compute_features(args.session, FeatureConfig.preset("mindmap"), progress=False)
    runs = {}
    for name, steps in recipes:
        model_cfg, train_cfg = RECIPES[name]()
        runs[name] = {"trainer": Trainer(features, model_cfg, train_cfg, steps, seed=args.seed), "curve": []}
    while any(not r["trainer"].done for r in runs.values()):
        for name, r in runs.items():
            t = r["trainer"]
            if t.done:
                continue
            t.epoch()
            if not t.done and len(t.ckpt["history"]) % args.eval_every:
                continue
            r["errors"] = held_out_errors(t, features, features.test_idx)
            r["curve"].append({"step": t.step, "elapsed_s": t.elapsed, "mae_cm": r["errors"]["location_mae_cm"]})
            print(f"{name:>12} step {t.step:6d}  {t.elapsed:7.1f} s  test location MAE {r['curve'][-1]['mae_cm']:6.1f} cm", flush=True)
    ref_name = recipes[0][0]
    ref = runs[ref_name]
    ref_final = ref["curve"][-1]
    ref_step_s = ref_final["elapsed_s"] / ref_final["step"]
    report = {"session": args.session, "seed": args.seed, "threads": args.threads, "recipes": {}}
    print(f"\nsession {args.session}, seed {args.seed}, {args.threads} thread(s); reference '{ref_name}'")
    for name, r in runs.items():
        t, final = r["trainer"], r["curve"][-1]
        step_s = final["elapsed_s"] / final["step"]
        row = {"steps": final["step"], "elapsed_s": final["elapsed_s"], "step_ms": 1e3 * step_s,
               "batch_size": t.cfg.batch_size, "final_mae_cm": final["mae_cm"], "curve": r["curve"],
               "step_time_ratio": ref_step_s / step_s}
        line = (f"{name:>12}: {final['step']} steps of batch {t.cfg.batch_size}, {final['elapsed_s']:.0f} s "
                f"({1e3 * step_s:.1f} ms/step, step-time ratio {ref_step_s / step_s:.2f}), final MAE {final['mae_cm']:.1f} cm")
        if name != ref_name:
            reach = time_to_reach(r["curve"], ref_final["mae_cm"])
            row["time_to_reference_mae_s"] = reach
            row["time_ratio_to_equal_mae"] = None if reach is None else ref_final["elapsed_s"] / reach
            line += (f"; reached {ref_final['mae_cm']:.1f} cm after {reach:.0f} s: {ref_final['elapsed_s'] / reach:.2f}x faster"
                     if reach is not None else f"; never reached {ref_final['mae_cm']:.1f} cm")
        row.update(speed_mae_cm_s=r["errors"]["speed_mae_cm_s"], direction_mae_deg=r["errors"]["direction_mae_deg"])
        line += f"; speed {row['speed_mae_cm_s']:.2f} cm/s, direction {row['direction_mae_deg']:.1f} deg"
        if t.model.position_logvar is not None:
            row["coverage"] = cov = coverage(t, features, features.test_idx)
            line += "; within 1 / 2 s.d. " + ", ".join(f"{a} {cov[a]['within_1sd']:.2f} / {cov[a]['within_2sd']:.2f}" for a in ("x", "y"))
        report["recipes"][name] = row
        print(line)
    if args.json:
        with atomic_path(args.json) as tmp:
            tmp.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
