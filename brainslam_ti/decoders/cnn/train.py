"""Training the CNN decoder: random windows, input noise, weighted losses, AMSGrad, plateau or cosine LR,
checkpoints. Training presets: `paper` (the issue's recipe) and `cpu` (see `TrainConfig.cpu`).

The checkpoint (one file, rewritten atomically after every epoch; `brainslam_ti.decoders.cnn.checkpoint` writes,
reads and checks it) holds the best weights (lowest validation loss), the last training state (weights,
optimiser, scheduler, random generators, elapsed time) so that an interrupted run resumes where its last epoch
ended, and everything a later decode must check: feature parameters, normalisation statistics, sample rate,
channel names and bands.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ...runtime.cpus import usable_cpus
from ...features.compute import FeatureConfig, Features, compute_features, split_tail
from ...recording.session import Session
from .checkpoint import DecoderError, build_model, check_resumable, load_checkpoint, new_checkpoint, save_checkpoint
from .device import fused_adam_supported, resolve_device
from .model import Decoder, ModelConfig, TargetScale, choose_preset

log = logging.getLogger(__name__)

#: The feature preset used when none is named (the one that decoded better on `realistic` sessions).
DEFAULT_FEATURES = "mindmap"
#: Epochs of `steps_per_epoch` steps when none are asked for: cpu 16k steps, ~10 min on the 2-core VM at a load
#: average of 1-2 (15.4k steps measured); paper: 250k steps as published.
DEFAULT_EPOCHS = {"cpu": 32, "paper": 1000}


LR_SCHEDULES = ("plateau", "cosine")
#: The per-head losses, in the order `losses` returns them.
LOSS_NAMES = ("position", "direction", "speed")


@dataclass(frozen=True)
class TrainConfig:
    """lr: AMSGrad learning rate; batch_size: windows per step; steps_per_epoch: steps between validations;
    input_noise_sd: s.d. of Gaussian noise added to the normalised input while training; val_fraction:
    trailing fraction of the training windows used for validation; val_max_windows: validation windows
    scored per epoch (evenly spaced); w_position, w_direction, w_speed: loss weights (Euclidean distance
    in position-scale units, cyclic MAE in rad, MAE in speed-scale units); lr_schedule: 'plateau' (reduce
    by plateau_factor after plateau_patience epochs without a better validation loss) or 'cosine' (fall from
    lr to min_lr along a half cosine of the run's progress: the larger of the fraction of steps done and the
    fraction of the time budget used, so a time-limited run ends annealed); min_lr: floor (both schedules)."""

    lr: float = 7e-4
    batch_size: int = 8
    steps_per_epoch: int = 250
    input_noise_sd: float = 1.0
    val_fraction: float = 0.1
    val_max_windows: int = 1024
    w_position: float = 1.0
    w_direction: float = 1.0
    w_speed: float = 1.0
    lr_schedule: str = "plateau"
    plateau_factor: float = 0.2
    plateau_patience: int = 3
    min_lr: float = 1e-6

    def __post_init__(self) -> None:
        if self.steps_per_epoch < 1 or self.batch_size < 1:
            raise ValueError(f"steps_per_epoch and batch_size must be >= 1, got {self.steps_per_epoch} and {self.batch_size}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got '{self.lr_schedule}'")

    @classmethod
    def paper(cls) -> "TrainConfig":
        """The issue's recipe (the defaults): 250-step epochs, up to 1024 validation windows per epoch."""
        return cls()

    @classmethod
    def cpu(cls) -> "TrainConfig":
        """The paper recipe with cheaper validation (at most 512 windows every 500 steps), a cosine learning-rate
        schedule and input noise of s.d. 2.0 (in normalised log-power units). The measurements behind it:
        docs/results.md ("Tuning record")."""
        return cls(steps_per_epoch=500, val_max_windows=512, lr_schedule="cosine", input_noise_sd=2.0)

    @classmethod
    def preset(cls, name: str) -> "TrainConfig":
        return choose_preset({"paper": cls.paper, "cpu": cls.cpu}, name, "training")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def cosine_lr(cfg: TrainConfig, progress: float) -> float:
    """Learning rate of the 'cosine' schedule at run progress in [0, 1]."""
    p = min(max(progress, 0.0), 1.0)
    return cfg.min_lr + (cfg.lr - cfg.min_lr) * 0.5 * (1.0 + math.cos(math.pi * p))


def default_threads() -> int:
    """Torch threads when none are asked for: the CPUs this process may use, less one (at least one).

    One core is left to the rest of the machine because OpenMP threads spin at every barrier: when another
    process holds a core, a thread that waits for a descheduled one burns its time slice. Measured with the
    cpu preset on the 2-core VM under a load average of 4-5: 1 thread 436-642 steps in 30 s of training, 2
    threads 27-60 steps.
    """
    return max(1, usable_cpus() - 1)


def set_threads(threads: int | None = None) -> int:
    """Set torch's thread count (default: `default_threads()`); returns it."""
    n = threads or default_threads()
    torch.set_num_threads(n)
    return n


def split_validation(features: Features, fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Training windows with valid labels split into (fit, validation) by time, validation from the end of the
    training part; no fit window shares LFP with a validation window (`brainslam_ti.features.compute.split_tail`)."""
    train = features.train_idx[features.labels.valid[features.train_idx]]
    if len(train) < 10:
        raise DecoderError(f"only {len(train)} training windows have valid labels; need at least 10")
    fit, val = split_tail(features, train, fraction)
    if len(fit) == 0 or len(val) == 0:
        raise DecoderError("the training part is too short to hold out a validation split")
    return fit, val


#: Largest normalised frame table (bytes as float32) that training holds in memory; a larger one (the paper
#: feature preset: 3.3 GB per 25-min session) is normalised batch by batch from the float16 frames.
IN_MEMORY_MAX_BYTES = 1 << 30


class TrainingData:
    """Normalised windows and standardised targets of a feature set as tensors on `device`, gathered by window
    index.

    The normalised frame table is computed once and held as a float32 tensor when it fits in max_bytes (a
    25-min mindmap session: 14 MB), so a batch is one gather; the values equal `features.windows(idx)`.
    """

    def __init__(self, features: Features, model: Decoder, max_bytes: int = IN_MEMORY_MAX_BYTES,
                 device: torch.device = torch.device("cpu")) -> None:
        self.features = features
        self.device = device
        fits = features.frames.size * 4 <= max_bytes
        self.table = torch.from_numpy(features.normalise(features.frames)).to(device) if fits else None
        lab = features.labels
        pos, speed = model.standardise(*(torch.as_tensor(v, dtype=torch.float32) for v in (lab.x, lab.y, lab.speed)))
        self.targets = {
            "pos": pos,
            "speed": speed,
            "direction": torch.as_tensor(lab.direction, dtype=torch.float32),
            "moving": torch.as_tensor(features.moving),
        }
        self.targets = {k: v.to(device) for k, v in self.targets.items()}

    def windows(self, idx: np.ndarray) -> torch.Tensor:
        """(len(idx), T, F, C) float32 normalised windows."""
        if self.table is None:
            return torch.from_numpy(self.features.windows(idx)).to(self.device)
        return self.table[torch.from_numpy(self.features.window_rows(idx)).to(self.device)]

    def targets_at(self, idx: np.ndarray) -> dict[str, torch.Tensor]:
        """Standardised position (B, 2) and speed (B,), direction (B,) rad, moving (B,) bool."""
        i = torch.from_numpy(np.asarray(idx, dtype=np.int64)).to(self.device)
        return {k: v[i] for k, v in self.targets.items()}


def make_optimiser(model: Decoder, cfg: TrainConfig) -> torch.optim.Adam:
    """AMSGrad at cfg.lr, fused where torch has a fused kernel for the model's device (cpu, cuda: one kernel
    for all parameters, 3.5 ms -> 0.3 ms per cpu-preset step under load)."""
    device = next(model.parameters()).device
    return torch.optim.Adam(model.parameters(), lr=cfg.lr, amsgrad=True, fused=fused_adam_supported(device) or None)


def augment(x: torch.Tensor, cfg: TrainConfig, gen: torch.Generator) -> torch.Tensor:
    """Training input (B, T, F, C) with Gaussian noise of s.d. cfg.input_noise_sd added (drawn on the CPU from
    `gen`, so a seed gives the same noise on every device)."""
    if cfg.input_noise_sd > 0:
        x = x + (cfg.input_noise_sd * torch.randn(x.shape, generator=gen)).to(x.device)
    return x


def losses(model: Decoder, x: torch.Tensor, target: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Per-head mean losses: Euclidean position, cyclic MAE of direction (moving windows only), speed MAE."""
    pos, speed, vec = model(x)
    angle = torch.atan2(vec[:, 1], vec[:, 0])
    err = torch.remainder(angle - target["direction"] + math.pi, 2 * math.pi) - math.pi
    moving = target["moving"].float()
    return {  # in LOSS_NAMES order
        "position": torch.linalg.vector_norm(pos - target["pos"], dim=1).mean(),
        "direction": (err.abs() * moving).sum() / moving.sum().clamp(min=1.0),
        "speed": (speed - target["speed"]).abs().mean(),
    }


def total_loss(cfg: TrainConfig, parts: dict):
    """The weighted sum of the per-head losses (tensors or floats)."""
    return cfg.w_position * parts["position"] + cfg.w_direction * parts["direction"] + cfg.w_speed * parts["speed"]


@torch.inference_mode()
def evaluate_loss(model: Decoder, data: TrainingData, idx: np.ndarray, cfg: TrainConfig, batch: int = 256) -> dict[str, float]:
    """Mean losses over windows idx (no input noise), weighted by batch size."""
    model.eval()
    sums = torch.zeros(3, device=data.device)
    for start in range(0, len(idx), batch):
        part = idx[start : start + batch]
        sums += torch.stack(list(losses(model, data.windows(part), data.targets_at(part)).values())) * len(part)
    out = dict(zip(LOSS_NAMES, (sums / len(idx)).tolist()))
    out["total"] = total_loss(cfg, out)
    return out


def check_length(epochs: int | None, minutes: float | None, steps: int | None) -> None:
    """ValueError unless the given epochs and steps are at least 1 and the given minutes more than 0: a run
    that may not take one step would write no model."""
    for name, value in (("epochs", epochs), ("steps", steps)):
        if value is not None and not value >= 1:
            raise ValueError(f"{name} must be at least 1, got {value}: no model would be written")
    if minutes is not None and not minutes > 0:
        raise ValueError(f"the training time must be more than 0 minutes, got {minutes:g}: no model would be written")


def fit(
    features: Features,
    out_path: str | Path,
    model_cfg: ModelConfig,
    train_cfg: TrainConfig,
    epochs: int | None = None,
    minutes: float | None = None,
    seed: int = 0,
    progress: bool = True,
    threads: int | None = None,
    steps: int | None = None,
    device: str = "cpu",
) -> dict:
    """Train (or resume) a decoder on `features`, writing the checkpoint to out_path after every epoch.

    Stops after `steps` optimiser steps in all (or `epochs` x steps_per_epoch; give exactly one of the two)
    or once `minutes` of training time (steps and validation, not feature computation) in all have passed,
    whichever comes first; without `minutes` the step count is exact. The last epoch is cut short at `steps`.
    Ctrl-C keeps the last epoch's checkpoint. threads: torch threads (default: `default_threads()`; results
    are reproducible for a fixed seed and thread count). device: a name of `device.DEVICES` (default cpu; the
    checkpoint is written with CPU tensors either way). Returns the final checkpoint dict. ValueError for a
    length that allows no step (`check_length`). On Ctrl-C, logs whether out_path holds a resumable state.
    """
    if (epochs is None) == (steps is None):
        raise ValueError("give exactly one of epochs and steps")
    check_length(epochs, minutes, steps)
    target = resolve_device(device)
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    set_threads(threads)
    budget_s = math.inf if minutes is None else 60.0 * float(minutes)
    ckpt, train_cfg, model, rng, noise_gen, fit_idx, val_idx = _start(features, out_path, model_cfg, train_cfg, seed)
    model.to(target)
    data = TrainingData(features, model, device=target)
    optimiser, scheduler = _optimisers(model, train_cfg, ckpt)
    total_steps = int(steps) if steps is not None else int(epochs) * train_cfg.steps_per_epoch
    cosine = train_cfg.lr_schedule == "cosine"
    step, elapsed = int(ckpt["step"]), float(ckpt["elapsed_s"])
    bar = tqdm(total=total_steps, initial=min(step, total_steps), desc=f"train {model_cfg.name}", unit="step", disable=not progress)
    try:
        while step < total_steps and elapsed < budget_s:
            model.train()
            started = time.perf_counter()
            sums = torch.zeros(3, device=target)
            n_steps = 0
            while n_steps < train_cfg.steps_per_epoch and step < total_steps:
                if cosine:
                    lr = cosine_lr(train_cfg, max(step / total_steps, (elapsed + time.perf_counter() - started) / budget_s))
                    for group in optimiser.param_groups:
                        group["lr"] = lr
                idx = np.sort(rng.choice(fit_idx, size=train_cfg.batch_size))
                x = data.windows(idx)
                x = augment(x, train_cfg, noise_gen)
                parts = losses(model, x, data.targets_at(idx))
                optimiser.zero_grad()
                total_loss(train_cfg, parts).backward()
                optimiser.step()
                sums += torch.stack(list(parts.values())).detach()
                step += 1
                n_steps += 1
                bar.update(1)
                if n_steps % 25 == 0:
                    bar.set_postfix(dict(zip(LOSS_NAMES, (f"{v:.3f}" for v in (sums / n_steps).tolist()))))
                if elapsed + time.perf_counter() - started >= budget_s:
                    break
            val = evaluate_loss(model, data, val_idx, train_cfg)
            if not cosine:
                scheduler.step(val["total"])
            elapsed += time.perf_counter() - started
            record = _end_epoch(ckpt, out_path, train_cfg, model, optimiser, scheduler, (rng, noise_gen), step, elapsed,
                                (sums / max(n_steps, 1)).tolist(), val)
            bar.set_postfix({"val": f"{val['total']:.3f}", "best": f"{ckpt['best_val']:.3f}", "lr": f"{record['lr']:.1e}"})
    except KeyboardInterrupt:
        bar.close()
        _log_interrupted(out_path)
        raise
    bar.close()
    return ckpt


def _optimisers(model: Decoder, train_cfg: TrainConfig, ckpt: dict):
    """The optimiser and its plateau scheduler, in the state the checkpoint holds when it holds one."""
    optimiser = make_optimiser(model, train_cfg)
    scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(
        optimiser, factor=train_cfg.plateau_factor, patience=train_cfg.plateau_patience, min_lr=train_cfg.min_lr
    )
    if "optimiser" in ckpt:
        optimiser.load_state_dict(ckpt["optimiser"])
        scheduler.load_state_dict(ckpt["scheduler"])
    return optimiser, scheduler


def _log_interrupted(out_path: Path) -> None:
    """Say, after Ctrl-C, whether out_path holds a state to resume from."""
    if out_path.exists():
        log.warning("training interrupted; %s holds the state after step %d: rerun the same command to resume",
                    out_path, load_checkpoint(out_path)["step"])
    else:
        log.warning("training interrupted before its first epoch ended: no model was written to %s", out_path)


def _start(features: Features, out_path: Path, model_cfg: ModelConfig, train_cfg: TrainConfig, seed: int):
    """What `fit` starts from: the checkpoint at out_path to resume (its TrainConfig, weights and random states)
    or a new one (targets scaled on the fitting windows, weights from `seed`), and the fitting and validation
    windows (at most val_max_windows of the latter, evenly spaced). Returns (checkpoint, train_cfg, model,
    numpy rng, torch noise generator, fit_idx, val_idx)."""
    resume = out_path.exists()
    if resume:
        ckpt = load_checkpoint(out_path)
        check_resumable(ckpt, features, model_cfg, out_path)
        train_cfg = TrainConfig(**ckpt["train_config"])
        ckpt["train_config"] = train_cfg.to_dict()  # an older checkpoint gains the newer fields' defaults
    fit_idx, val_idx = split_validation(features, train_cfg.val_fraction)
    if len(val_idx) > train_cfg.val_max_windows:
        val_idx = val_idx[np.linspace(0, len(val_idx) - 1, train_cfg.val_max_windows).round().astype(np.int64)]
    if resume:
        model = build_model(ckpt, "state")
        rng = np.random.default_rng()
        rng.bit_generator.state = ckpt["numpy_rng"]
        noise_gen = torch.Generator().set_state(ckpt["torch_rng"])
    else:
        lab = features.labels
        scale = TargetScale.fit(lab.x[fit_idx], lab.y[fit_idx], lab.speed[fit_idx])
        torch.manual_seed(seed)
        model = Decoder(model_cfg, features.window_shape, scale)
        ckpt = new_checkpoint(features, model_cfg, train_cfg, scale, seed)
        rng = np.random.default_rng(seed)
        noise_gen = torch.Generator().manual_seed(seed)
    return ckpt, train_cfg, model, rng, noise_gen, fit_idx, val_idx


def _end_epoch(ckpt: dict, out_path: Path, train_cfg: TrainConfig, model: Decoder, optimiser, scheduler, rngs, step: int,
               elapsed: float, train_losses: list[float], val: dict) -> dict:
    """Record an epoch in the checkpoint (history, best weights, the state to resume from: weights, optimiser,
    scheduler and the numpy and torch random states `rngs`), write it to out_path and log it; returns the
    epoch's history record."""
    rng, noise_gen = rngs
    epoch = math.ceil(step / train_cfg.steps_per_epoch)
    record = {"epoch": epoch, "step": step, "elapsed_s": elapsed, "lr": optimiser.param_groups[0]["lr"]}
    record.update({f"train_{k}": v for k, v in zip(LOSS_NAMES, train_losses)})
    record.update({f"val_{k}": v for k, v in val.items()})
    ckpt["history"].append(record)
    if val["total"] < ckpt["best_val"]:
        ckpt.update(best_val=val["total"], best_epoch=epoch, best_state=_cpu(model.state_dict(), copy=True))
    ckpt.update(
        step=step,
        elapsed_s=elapsed,
        state=_cpu(model.state_dict()),
        optimiser=_cpu(optimiser.state_dict()),
        scheduler=scheduler.state_dict(),
        numpy_rng=rng.bit_generator.state,
        torch_rng=noise_gen.get_state(),
    )
    save_checkpoint(out_path, ckpt)
    log.info("epoch %d (step %d, %.0f s): validation loss %.3f (best %.3f, epoch %d), lr %.1e",
             epoch, step, elapsed, val["total"], ckpt["best_val"], ckpt["best_epoch"], record["lr"])
    return record


def _cpu(obj, copy: bool = False):
    """A (nested) state dict with every tensor on the CPU (a copy when `copy`, else moved only if elsewhere)."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().to("cpu", copy=copy)
    if isinstance(obj, dict):
        return {k: _cpu(v, copy) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_cpu(v, copy) for v in obj]
    return obj


def train_decoder(
    session_path: str | Path | Session,
    out_path: str | Path,
    preset: str = "cpu",
    epochs: int | None = None,
    minutes: float | None = None,
    seed: int = 0,
    progress: bool = True,
    features: str | FeatureConfig = DEFAULT_FEATURES,
    train_config: TrainConfig | None = None,
    threads: int | None = None,
    steps: int | None = None,
    device: str = "cpu",
) -> dict:
    """Compute (or reuse cached) features of a session and train a `preset` decoder into out_path.

    Rerunning with the same out_path resumes from its last completed epoch. steps: exact optimiser steps in
    all, instead of epochs; with neither, epochs is DEFAULT_EPOCHS[preset]. `features` is a feature preset
    name ('mindmap' or 'paper') or a FeatureConfig. train_config defaults to TrainConfig.preset(preset).
    threads: torch threads (default: `default_threads()`); device: see `fit`. Returns the checkpoint dict
    (see `fit`). ValueError, before any feature is computed, for a length that allows no step
    (`check_length`) or a device that is not available.
    """
    check_length(epochs, minutes, steps)
    resolve_device(device)
    model_cfg = ModelConfig.preset(preset)
    feature_cfg = features if isinstance(features, FeatureConfig) else FeatureConfig.preset(features)
    feats = compute_features(session_path, feature_cfg, cache=True, progress=progress)
    if not feats.labels.valid[feats.train_idx].any():
        raise DecoderError("the session has no labels (no Tracking/ and no Data/Pos): nothing to train on")
    if epochs is None and steps is None:
        epochs = DEFAULT_EPOCHS[model_cfg.name]
    train_config = train_config or TrainConfig.preset(model_cfg.name)
    return fit(feats, out_path, model_cfg, train_config, epochs, minutes, seed, progress, threads, steps, device)

