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
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn
from tqdm import tqdm

from ...runtime.atomic import check_interrupted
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
#: The per-head losses, in the order `losses` returns them (sd: the s.d. head's negative log-likelihood, 0
#: for a model without one).
LOSS_NAMES = ("position", "direction", "speed", "sd")
#: Frames a dropout augmentation flattens at most (0.3 s of flat line is at most 3 frames of 0.125 s).
DROPOUT_MAX_FRAMES = 3
#: Frames an artefact augmentation covers at most (2-s chewing bouts: 16 frames of 0.125 s).
ARTEFACT_MAX_FRAMES = 16
#: Range (nats) of an injected artefact's power above the band's median power, before channel coupling.
ARTEFACT_LOG_POWER = (0.0, 4.0)
#: Range of a channel's coupling (amplitude factor) to an injected artefact.
ARTEFACT_COUPLING = (0.5, 1.5)


@dataclass(frozen=True)
class TrainConfig:
    """lr: AMSGrad learning rate; batch_size: windows per step; steps_per_epoch: steps between validations;
    input_noise_sd: s.d. of Gaussian noise added to the normalised input while training; val_fraction:
    trailing fraction of the training windows used for validation; val_max_windows: validation windows
    scored per epoch (evenly spaced); w_position, w_direction, w_speed: loss weights (Euclidean distance
    in position-scale units, cyclic MAE in rad, MAE in speed-scale units); w_sd: weight of the s.d. head's
    Gaussian negative log-likelihood (models with `ModelConfig.sd_head`); gain_jitter_sd, dropout_p,
    artefact_p: the realistic-effect augmentations (`augment`; 0 = off); channels_last, bf16: run the
    convolutions channels-last / under bfloat16 autocast (speed only; bf16 rounds activations to 8 bits of
    mantissa); lr_schedule: 'plateau' (reduce
    by plateau_factor after plateau_patience epochs without a better validation loss) or 'cosine' (fall from
    lr to min_lr along a half cosine of the run's progress: the larger of the fraction of steps done and the
    fraction of the time budget used, so a time-limited run ends annealed); min_lr: floor (both schedules);
    ema_decay: per-step decay of an exponential moving average of the weights (`torch.optim.swa_utils`; 0 =
    none): with one, validation, the best weights and so the decodes are the average's."""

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
    w_sd: float = 1.0
    gain_jitter_sd: float = 0.0
    dropout_p: float = 0.0
    artefact_p: float = 0.0
    channels_last: bool = False
    bf16: bool = False
    ema_decay: float = 0.0

    def __post_init__(self) -> None:
        if self.steps_per_epoch < 1 or self.batch_size < 1:
            raise ValueError(f"steps_per_epoch and batch_size must be >= 1, got {self.steps_per_epoch} and {self.batch_size}")
        if self.channels_last and self.bf16:
            raise ValueError("channels_last and bf16 together train non-deterministically on the CPU (oneDNN, torch 2.13): "
                             "choose one")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got '{self.lr_schedule}'")

    @classmethod
    def paper(cls) -> "TrainConfig":
        """The issue's recipe (the defaults): 250-step epochs, up to 1024 validation windows per epoch."""
        return cls()

    @classmethod
    def cpu(cls) -> "TrainConfig":
        """The paper recipe with cheaper validation (at most 512 windows every 500 steps), a cosine learning-rate
        schedule, input noise of s.d. 2.0 (in normalised log-power units), twice the paper's learning rate (1.4e-3:
        with the cpu model's He init; without it that rate left some runs on a plateau), electrode gain jitter of
        s.d. 0.2 (log amplitude) and channels-last convolutions. The measurements behind it: docs/results.md
        ("Tuning record")."""
        return cls(steps_per_epoch=500, val_max_windows=512, lr_schedule="cosine", input_noise_sd=2.0, lr=1.4e-3,
                   gain_jitter_sd=0.2, channels_last=True)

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


def run_windows(features: Features, cfg: TrainConfig) -> tuple[np.ndarray, np.ndarray]:
    """(fit, validation) window indices of a training run: `split_validation`, the validation windows thinned
    evenly to at most cfg.val_max_windows."""
    fit, val = split_validation(features, cfg.val_fraction)
    if len(val) > cfg.val_max_windows:
        val = val[np.linspace(0, len(val) - 1, cfg.val_max_windows).round().astype(np.int64)]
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
        self.mad = torch.as_tensor(features.mad, dtype=torch.float32)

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


def augment(x: torch.Tensor, cfg: TrainConfig, gen: torch.Generator, mad: torch.Tensor | None = None) -> torch.Tensor:
    """Training input (B, T, F, C) of normalised log power with the configured augmentations, each drawn on the
    CPU from `gen` (a seed gives the same draws on every device), in this order:

    - Gaussian noise of s.d. input_noise_sd;
    - gain jitter: each (window, channel) gets an amplitude gain exp(g), g ~ N(0, gain_jitter_sd), i.e. log power
      + 2 g, constant over the window's frames and bands (the electrode gain drift);
    - dropout: each (window, channel) with probability dropout_p has 1 to DROPOUT_MAX_FRAMES consecutive frames
      partly flat-lined: power times (1 - u), u ~ U(0, 1) (at least 1e-3 of it kept);
    - artefact: each window with probability artefact_p gets broadband power on all channels over 1 to
      ARTEFACT_MAX_FRAMES consecutive frames: power + exp(a) times the band's median power, a ~
      U(ARTEFACT_LOG_POWER) plus 2 ln of a per-channel coupling ~ U(ARTEFACT_COUPLING) (chewing, movement).

    mad: (F, C) MAD of the log power (the normalisation's scale: a change of d nats is d / mad normalised
    units); needed for the last three. The draws of an augmentation that is off are skipped, so turning one on
    leaves the earlier ones' draws unchanged.
    """
    if cfg.input_noise_sd > 0:
        x = x + (cfg.input_noise_sd * torch.randn(x.shape, generator=gen)).to(x.device)
    if cfg.gain_jitter_sd <= 0 and cfg.dropout_p <= 0 and cfg.artefact_p <= 0:
        return x
    if mad is None:
        raise ValueError("gain jitter, dropout and artefact augmentations need the MAD of the log power")
    b, t, _, c = x.shape
    mad = mad.to(x.device)
    frames = torch.arange(t)
    if cfg.gain_jitter_sd > 0:
        g = cfg.gain_jitter_sd * torch.randn((b, 1, 1, c), generator=gen)
        x = x + (2.0 * g).to(x.device) / mad
    if cfg.dropout_p > 0:
        hit = torch.rand((b, c), generator=gen) < cfg.dropout_p
        length = torch.randint(1, DROPOUT_MAX_FRAMES + 1, (b, c), generator=gen)
        start = (torch.rand((b, c), generator=gen) * (t - length + 1)).long()
        keep = (1.0 - torch.rand((b, 1, 1, c), generator=gen)).clamp(min=1e-3)
        span = (frames[None, :, None] >= start[:, None, :]) & (frames[None, :, None] < (start + length)[:, None, :]) & hit[:, None, :]
        x = x + torch.where(span[:, :, None, :], torch.log(keep), 0.0).to(x.device) / mad
    if cfg.artefact_p > 0:
        hit = torch.rand(b, generator=gen) < cfg.artefact_p
        length = torch.randint(1, ARTEFACT_MAX_FRAMES + 1, (b,), generator=gen)
        start = (torch.rand(b, generator=gen) * (t - length + 1)).long()
        lo, hi = ARTEFACT_LOG_POWER
        level = lo + (hi - lo) * torch.rand((b, 1, 1, 1), generator=gen)
        lo, hi = ARTEFACT_COUPLING
        coupling = lo + (hi - lo) * torch.rand((b, 1, 1, c), generator=gen)
        a = (level + 2.0 * torch.log(coupling)).to(x.device)
        span = ((frames[None, :] >= start[:, None]) & (frames[None, :] < (start + length)[:, None]) & hit[:, None]).to(x.device)
        x = torch.where(span[:, :, None, None], torch.logaddexp(x * mad, a) / mad, x)
    return x


#: Bounds of the s.d. head's log variance (standardised units) inside the likelihood, for stability.
LOGVAR_RANGE = (-12.0, 8.0)


def gaussian_nll(err: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """Mean over the batch of the negative log-likelihood of (B, D) errors under independent zero-mean Gaussians
    of log variance logvar (B, D): sum over d of 0.5 (ln 2 pi + logvar + err^2 / exp(logvar))."""
    logvar = logvar.clamp(*LOGVAR_RANGE)
    return (0.5 * (math.log(2 * math.pi) + logvar + err.square() * torch.exp(-logvar))).sum(dim=1).mean()


def losses(model: Decoder, x: torch.Tensor, target: dict[str, torch.Tensor], bf16: bool = False) -> dict[str, torch.Tensor]:
    """Per-head mean losses: Euclidean position, cyclic MAE of direction (moving windows only), speed MAE, and the
    s.d. head's Gaussian NLL of the (detached) position error, so the likelihood sets the s.d. and leaves the
    position to its own loss (0 without the head). bf16: run the model under CPU/CUDA bfloat16 autocast (the
    losses in float32)."""
    with torch.autocast(x.device.type, dtype=torch.bfloat16, enabled=bf16):
        out = model.outputs(x)
    out = {k: v.float() for k, v in out.items()}
    pos, speed, vec = out["pos"], out["speed"], out["vec"]
    angle = torch.atan2(vec[:, 1], vec[:, 0])
    err = torch.remainder(angle - target["direction"] + math.pi, 2 * math.pi) - math.pi
    moving = target["moving"].float()
    return {  # in LOSS_NAMES order
        "position": torch.linalg.vector_norm(pos - target["pos"], dim=1).mean(),
        "direction": (err.abs() * moving).sum() / moving.sum().clamp(min=1.0),
        "speed": (speed - target["speed"]).abs().mean(),
        "sd": gaussian_nll((pos - target["pos"]).detach(), out["logvar"]) if "logvar" in out else pos.new_zeros(()),
    }


def total_loss(cfg: TrainConfig, parts: dict, sd: bool = True):
    """The weighted sum of the per-head losses (tensors or floats); without the s.d. head's unless `sd`."""
    decode = cfg.w_position * parts["position"] + cfg.w_direction * parts["direction"] + cfg.w_speed * parts["speed"]
    return decode + cfg.w_sd * parts["sd"] if sd else decode


@torch.inference_mode()
def evaluate_loss(model: Decoder, data: TrainingData, idx: np.ndarray, cfg: TrainConfig, batch: int = 256) -> dict[str, float]:
    """Mean losses over windows idx (no input noise; bf16 as cfg says), weighted by batch size; 'total' leaves
    out the s.d. head's NLL, so the best weights and the plateau schedule follow the decodes alone."""
    model.eval()
    sums = torch.zeros(len(LOSS_NAMES), device=data.device)
    for start in range(0, len(idx), batch):
        part = idx[start : start + batch]
        sums += torch.stack(list(losses(model, data.windows(part), data.targets_at(part), cfg.bf16).values())) * len(part)
    out = dict(zip(LOSS_NAMES, (sums / len(idx)).tolist()))
    out["total"] = total_loss(cfg, out, sd=False)
    return out


def check_length(epochs: int | None, minutes: float | None, steps: int | None) -> None:
    """ValueError unless the given epochs and steps are at least 1 and the given minutes more than 0: a run
    that may not take one step would write no model."""
    for name, value in (("epochs", epochs), ("steps", steps)):
        if value is not None and not value >= 1:
            raise ValueError(f"{name} must be at least 1, got {value}: no model would be written")
    if minutes is not None and not minutes > 0:
        raise ValueError(f"the training time must be more than 0 minutes, got {minutes:g}: no model would be written")


class Trainer:
    """A training run in progress: model, optimiser, schedule, random generators, the data on the device and the
    checkpoint dict (`ckpt`, brought up to date after every epoch; `fit` writes it).

    A new run (ckpt None) seeds everything from `seed`; a resumed one (a loaded checkpoint) takes its training
    config, last weights, optimiser, schedule and generators from it. `epoch()` trains up to steps_per_epoch
    steps (fewer at total_steps or once budget_s of training time is spent) and validates; `done` says when
    the run is over.
    """

    def __init__(self, features: Features, model_cfg: ModelConfig, train_cfg: TrainConfig, total_steps: int,
                 seed: int = 0, budget_s: float = math.inf, device: torch.device = torch.device("cpu"),
                 ckpt: dict | None = None) -> None:
        if ckpt is not None:
            train_cfg = TrainConfig(**ckpt["train_config"])
            ckpt["train_config"] = train_cfg.to_dict()  # an older checkpoint gains the newer fields' defaults
        self.cfg, self.total_steps, self.budget_s, self.device = train_cfg, int(total_steps), budget_s, device
        self.fit_idx, self.val_idx = run_windows(features, train_cfg)
        if ckpt is not None:
            self.model = build_model(ckpt, "state")
            self.rng = np.random.default_rng()
            self.rng.bit_generator.state = ckpt["numpy_rng"]
            self.noise_gen = torch.Generator().set_state(ckpt["torch_rng"])
        else:
            lab = features.labels
            scale = TargetScale.fit(lab.x[self.fit_idx], lab.y[self.fit_idx], lab.speed[self.fit_idx])
            torch.manual_seed(seed)
            self.model = Decoder(model_cfg, features.window_shape, scale)
            ckpt = new_checkpoint(features, model_cfg, train_cfg, scale, seed)
            self.rng = np.random.default_rng(seed)
            self.noise_gen = torch.Generator().manual_seed(seed)
        self.ckpt = ckpt
        self.model.use_channels_last(train_cfg.channels_last).to(device)
        self.data = TrainingData(features, self.model, device=device)
        self.optimiser, self.scheduler = _optimisers(self.model, train_cfg, ckpt)
        self.ema = None
        if train_cfg.ema_decay:
            self.ema = AveragedModel(self.model, multi_avg_fn=get_ema_multi_avg_fn(train_cfg.ema_decay), use_buffers=True)
            if "ema_state" in ckpt:
                self.ema.load_state_dict(ckpt["ema_state"])
        self.step, self.elapsed = int(ckpt["step"]), float(ckpt["elapsed_s"])

    @property
    def scored(self) -> Decoder:
        """The weights validation scores and the best state keeps: the moving average's, else the model's."""
        return self.model if self.ema is None else self.ema.module

    @property
    def done(self) -> bool:
        return self.step >= self.total_steps or self.elapsed >= self.budget_s

    def epoch(self, on_step=None) -> dict:
        """Train one epoch and validate; returns its history record (also appended to ckpt['history']).
        on_step(step, mean training losses so far): called after every step (a progress bar)."""
        cfg, model = self.cfg, self.model
        cosine = cfg.lr_schedule == "cosine"
        model.train()
        started = time.perf_counter()
        sums = torch.zeros(len(LOSS_NAMES), device=self.device)
        n_steps = 0
        while n_steps < cfg.steps_per_epoch and self.step < self.total_steps:
            check_interrupted()
            if cosine:
                progress = max(self.step / self.total_steps, (self.elapsed + time.perf_counter() - started) / self.budget_s)
                for group in self.optimiser.param_groups:
                    group["lr"] = cosine_lr(cfg, progress)
            idx = np.sort(self.rng.choice(self.fit_idx, size=cfg.batch_size))
            x = augment(self.data.windows(idx), cfg, self.noise_gen, self.data.mad)
            parts = losses(model, x, self.data.targets_at(idx), cfg.bf16)
            self.optimiser.zero_grad()
            total_loss(cfg, parts).backward()
            self.optimiser.step()
            if self.ema is not None:
                self.ema.update_parameters(model)
            sums += torch.stack(list(parts.values())).detach()
            self.step += 1
            n_steps += 1
            if on_step is not None:
                on_step(self.step, sums / n_steps)
            if self.elapsed + time.perf_counter() - started >= self.budget_s:
                break
        val = evaluate_loss(self.scored, self.data, self.val_idx, cfg)
        if not cosine:
            self.scheduler.step(val["total"])
        self.elapsed += time.perf_counter() - started
        epoch = math.ceil(self.step / cfg.steps_per_epoch)
        record = {"epoch": epoch, "step": self.step, "elapsed_s": self.elapsed, "lr": self.optimiser.param_groups[0]["lr"]}
        record.update({f"train_{k}": v for k, v in zip(LOSS_NAMES, (sums / max(n_steps, 1)).tolist())})
        record.update({f"val_{k}": v for k, v in val.items()})
        ckpt = self.ckpt
        ckpt["history"].append(record)
        if val["total"] < ckpt["best_val"]:
            ckpt.update(best_val=val["total"], best_epoch=epoch, best_state=_cpu(self.scored.state_dict(), copy=True))
        ckpt.update(
            step=self.step,
            elapsed_s=self.elapsed,
            state=_cpu(model.state_dict()),
            optimiser=_cpu(self.optimiser.state_dict()),
            scheduler=self.scheduler.state_dict(),
            numpy_rng=self.rng.bit_generator.state,
            torch_rng=self.noise_gen.get_state(),
        )
        if self.ema is not None:
            ckpt["ema_state"] = _cpu(self.ema.state_dict())
        return record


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
    checkpoint is written with CPU tensors either way). With the s.d. head, the finished run's s.d. is
    calibrated on the validation windows (`calibrate_sd`). Returns the final checkpoint dict. ValueError for a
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
    ckpt = None
    if out_path.exists():
        ckpt = load_checkpoint(out_path)
        check_resumable(ckpt, features, model_cfg, out_path)
    cfg = train_cfg if ckpt is None else TrainConfig(**ckpt["train_config"])
    total_steps = int(steps) if steps is not None else int(epochs) * cfg.steps_per_epoch
    run = Trainer(features, model_cfg, train_cfg, total_steps, seed, budget_s, target, ckpt)
    bar = tqdm(total=total_steps, initial=min(run.step, total_steps), desc=f"train {model_cfg.name}", unit="step", disable=not progress)

    def on_step(step: int, mean: torch.Tensor) -> None:
        bar.update(1)
        if step % 25 == 0:
            bar.set_postfix(dict(zip(LOSS_NAMES, (f"{v:.3f}" for v in mean.tolist()))))

    try:
        while not run.done:
            record = run.epoch(on_step if progress else None)
            ckpt = run.ckpt
            if run.done and "sd_scale" in ckpt["best_state"]:
                ckpt["best_state"]["sd_scale"] = torch.tensor(calibrate_sd(ckpt, features, run.val_idx))
            save_checkpoint(out_path, ckpt)
            log.info("epoch %d (step %d, %.0f s): validation loss %.3f (best %.3f, epoch %d), lr %.1e", record["epoch"],
                     record["step"], record["elapsed_s"], record["val_total"], ckpt["best_val"], ckpt["best_epoch"], record["lr"])
            bar.set_postfix({"val": f"{record['val_total']:.3f}", "best": f"{ckpt['best_val']:.3f}", "lr": f"{record['lr']:.1e}"})
    except KeyboardInterrupt:
        bar.close()
        _log_interrupted(out_path)
        raise
    bar.close()
    return run.ckpt


#: Fractions of a Gaussian within 1 and 2 s.d.: the coverages the calibrated s.d. is fitted to.
SD_COVERAGE = (math.erf(1 / math.sqrt(2)), math.erf(2 / math.sqrt(2)))
#: How far each coverage of SD_COVERAGE may miss it: the calibration targets of the decoder bench (issue 24:
#: within 1 s.d. 0.68 +- 0.07, within 2 s.d. 0.95 +- 0.04).
SD_COVERAGE_TOLERANCE = (0.07, 0.04)


def coverage_factor(z: np.ndarray) -> float:
    """The factor k for which k times an s.d. keeps the fractions of the errors within 1 and 2 s.d. furthest
    inside their bands SD_COVERAGE +- SD_COVERAGE_TOLERANCE: the k minimising max_j |mean(z <= j k) -
    SD_COVERAGE[j-1]| / SD_COVERAGE_TOLERANCE[j-1] over j = 1, 2, for z (n,) the errors over their uncalibrated
    s.d. (finite, >= 0). Decode errors have heavy tails, so no single factor gives both coverages; this one
    misses each by the same share of its band (the smallest k among equally good ones)."""
    z = np.sort(np.asarray(z, dtype=np.float64))
    if z.size == 0:
        raise ValueError("no errors to calibrate on")
    candidates = np.unique(np.concatenate([z, z / 2]))  # where a coverage steps up
    misfit = np.max([np.abs(np.searchsorted(z, j * candidates, side="right") / z.size - c) / tol
                     for j, c, tol in zip((1, 2), SD_COVERAGE, SD_COVERAGE_TOLERANCE)], axis=0)
    return float(max(candidates[int(np.argmin(misfit))], 1e-12))


def calibrate_sd(ckpt: dict, features: Features, idx: np.ndarray, batch: int = 256) -> list[float]:
    """Per-axis factors [kx, ky] for the s.d. head of a checkpoint's best weights: on windows idx (with valid
    labels), `coverage_factor` of |error| / the head's uncalibrated s.d., so that k times that s.d. covers
    about 68 % and 95 % of the errors within 1 and 2 s.d."""
    model = build_model(ckpt)
    model.sd_scale.fill_(1.0)
    lab = features.labels
    z = {"x": [], "y": []}
    with torch.no_grad():
        for start in range(0, len(idx), batch):
            part = idx[start : start + batch]
            pred = model.predict(torch.from_numpy(features.windows(part)))
            for k in z:
                z[k].append(np.abs(pred[k].numpy() - getattr(lab, k)[part]) / pred[f"{k}_sd"].numpy())
    return [coverage_factor(np.concatenate(v)) for v in z.values()]


def recalibrate(ckpt: dict, features: Features) -> dict:
    """Calibrate a checkpoint's s.d. head again by the current rule (`calibrate_sd` on the run's own validation
    windows, `run_windows`), for a model trained before the rule changed: its best_state's sd_scale is replaced
    in place and ckpt returned. ValueError for a model without the s.d. head."""
    if "sd_scale" not in ckpt["best_state"]:
        raise ValueError("this model has no s.d. head to calibrate")
    _, val = run_windows(features, TrainConfig(**ckpt["train_config"]))
    ckpt["best_state"]["sd_scale"] = torch.tensor(calibrate_sd(ckpt, features, val))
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

