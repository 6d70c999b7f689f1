"""The CNN decoder: wavelet windows (T, F, C) -> position (m), speed (m/s) and travel direction (rad).

Shape (paper + DeepInsight): `conv_layers` 2-D convolutions (kernel 3, ELU, strides alternating (2, 1) over
time and (1, 2) over frequency) with weights shared across electrodes; then `mix_layers` convolutions over
(frequency, electrode) with weights shared across time (kernel (1, 3), stride (1, 2)) that merge electrodes
until at most two electrode columns remain, each of which has seen half or more of the electrodes, so every
electrode reaches the output; then two fully connected layers per head. Targets are standardised inside the
model (the statistics are buffers, saved with the weights). With `sd_head`, a fourth head predicts the log
variance of the position error per axis from the trunk's features (trained with a Gaussian negative
log-likelihood, see `brainslam_ti.decoders.cnn.train.losses`; its gradient stops at the trunk, so the
decodes are those of a model without it), so every decode carries a position s.d.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn


def choose_preset(presets: dict, name: str, kind: str):
    """presets[name]() for a dict of preset constructors; a readable error naming `kind` for an unknown name."""
    if name not in presets:
        raise ValueError(f"unknown {kind} preset '{name}' (choose from {sorted(presets)})")
    return presets[name]()


@dataclass(frozen=True)
class ModelConfig:
    """conv_filters: filters of the electrode-shared layers; conv_layers: their number; mix_filters and
    mix_layers: the time-shared layers that merge electrodes; head_units: hidden units of each head; sd_head:
    add the head of the position error's per-axis log variance (standardised units); time_pool: frames averaged
    into one before the first convolution (1 = none; a cheaper trunk: its cost scales with the frames; the
    leading T mod time_pool frames of a window are left out); he_init: initialise every convolution and hidden
    layer with He et al.'s (2015, arXiv:1502.01852) fan-in normal weights and zero biases (torch's default
    init shrinks the signal through the 13 trunk layers until the untrained output does not depend on the
    input, a plateau some runs never leave); the heads' output layers keep torch's default."""

    name: str = "cpu"
    conv_filters: int = 16
    conv_layers: int = 10
    mix_filters: int = 32
    mix_layers: int = 3
    head_units: int = 256
    sd_head: bool = True
    time_pool: int = 2
    he_init: bool = False

    def __post_init__(self) -> None:
        if self.time_pool < 1:
            raise ValueError(f"time_pool must be >= 1, got {self.time_pool}")

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        """The config stored in a checkpoint; one written before issue 24 has no s.d. head and no time pooling."""
        return cls(**{"sd_head": False, "time_pool": 1, **d})

    @classmethod
    def paper(cls) -> "ModelConfig":
        """The paper's sizes: 10 x 64 filters, 3 x 128 filters, 1024-unit heads (DeepInsight's widths)."""
        return cls(name="paper", conv_filters=64, conv_layers=10, mix_filters=128, mix_layers=3, head_units=1024, time_pool=1)

    @classmethod
    def cpu(cls) -> "ModelConfig":
        """Same depth, narrower (16 / 32 filters, 256-unit heads), pairs of frames averaged (time_pool 2: half a
        step's time), He init (docs/results.md, "Tuning record"): trains in minutes on 2 CPU cores."""
        return cls(name="cpu", he_init=True)

    @classmethod
    def preset(cls, name: str) -> "ModelConfig":
        return choose_preset({"paper": cls.paper, "cpu": cls.cpu}, name, "model")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class TargetScale:
    """Standardisation of the targets: position (x, y) mean (m) and one scale (m); speed mean and scale (m/s)."""

    pos_mean: tuple[float, float]
    pos_scale: float
    speed_mean: float
    speed_scale: float

    @classmethod
    def fit(cls, x: np.ndarray, y: np.ndarray, speed: np.ndarray) -> "TargetScale":
        pos = np.column_stack([x, y])
        return cls(
            pos_mean=(float(pos[:, 0].mean()), float(pos[:, 1].mean())),
            pos_scale=float(max(pos.std(axis=0).mean(), 1e-3)),
            speed_mean=float(speed.mean()),
            speed_scale=float(max(speed.std(), 1e-3)),
        )


class Decoder(nn.Module):
    """Input (B, T, F, C) normalised log power; `forward` gives standardised (position (B, 2), speed (B,),
    direction vector (B, 2)); `predict` gives physical x, y (m), speed (m/s, >= 0), direction (rad)."""

    def __init__(self, cfg: ModelConfig, window_shape: tuple[int, int, int], scale: TargetScale) -> None:
        super().__init__()
        self.cfg = cfg
        self.window_shape = tuple(int(v) for v in window_shape)
        self.memory_format = torch.contiguous_format
        layers: list[nn.Module] = []
        channels = 1
        for i in range(cfg.conv_layers):
            stride = (2, 1) if i % 2 == 0 else (1, 2)
            layers += [nn.Conv2d(channels, cfg.conv_filters, 3, stride=stride, padding=1), nn.ELU(inplace=True)]
            channels = cfg.conv_filters
        self.shared = nn.Sequential(*layers)
        mix: list[nn.Module] = []
        for _ in range(cfg.mix_layers):
            mix += [nn.Conv2d(channels, cfg.mix_filters, (1, 3), stride=(1, 2), padding=(0, 1)), nn.ELU(inplace=True)]
            channels = cfg.mix_filters
        self.mix = nn.Sequential(*mix)
        with torch.no_grad():
            flat = self._trunk(torch.zeros(1, *self.window_shape)).shape[1]
        self.flat_features = int(flat)

        def head(out: int) -> nn.Sequential:
            return nn.Sequential(nn.Linear(flat, cfg.head_units), nn.ELU(), nn.Linear(cfg.head_units, out))

        self.position = head(2)
        self.speed = head(1)
        self.direction = head(2)
        self.position_logvar = head(2) if cfg.sd_head else None
        if cfg.he_init:
            self._he_init()
        if cfg.sd_head:  # calibration factors of the predicted s.d. per axis (set after training)
            self.register_buffer("sd_scale", torch.ones(2))
        self.register_buffer("pos_mean", torch.tensor(scale.pos_mean, dtype=torch.float32))
        self.register_buffer("pos_scale", torch.tensor(scale.pos_scale, dtype=torch.float32))
        self.register_buffer("speed_mean", torch.tensor(scale.speed_mean, dtype=torch.float32))
        self.register_buffer("speed_scale", torch.tensor(scale.speed_scale, dtype=torch.float32))

    def _he_init(self) -> None:
        """He-normal weights (fan in, ReLU gain) and zero biases for the convolutions and the heads' hidden layers."""
        heads = [h for h in (self.position, self.speed, self.direction, self.position_logvar) if h is not None]
        for layer in [*self.shared, *self.mix, *(h[0] for h in heads)]:
            if isinstance(layer, (nn.Conv2d, nn.Linear)):
                nn.init.kaiming_normal_(layer.weight, nonlinearity="relu")
                nn.init.zeros_(layer.bias)

    def _trunk(self, x: torch.Tensor) -> torch.Tensor:
        pool = min(self.cfg.time_pool, x.shape[1])  # a window shorter than time_pool is averaged whole
        if pool > 1:  # means of `pool` consecutive frames, the last frame in the last group (leading spare ones dropped)
            b, t, f, c = x.shape
            keep = t - t % pool
            x = x[:, t - keep :].reshape(b, keep // pool, pool, f, c).mean(dim=2)
        b, t, f, c = x.shape
        z = x.permute(0, 3, 1, 2).reshape(b * c, 1, t, f)  # electrodes share the weights
        z = self.shared(z.contiguous(memory_format=self.memory_format))
        k, t2, f2 = z.shape[1:]
        z = z.reshape(b, c, k, t2, f2).permute(0, 3, 2, 4, 1).reshape(b * t2, k, f2, c)  # time shares the weights
        z = self.mix(z.contiguous(memory_format=self.memory_format))
        return z.reshape(b, -1)

    def use_channels_last(self, on: bool = True) -> "Decoder":
        """Run the convolutions on channels-last tensors (the same values; faster with oneDNN on some CPUs)."""
        self.memory_format = torch.channels_last if on else torch.contiguous_format
        return self.to(memory_format=self.memory_format)

    def outputs(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """Standardised heads of a (B, T, F, C) batch: pos (B, 2), speed (B,), vec (B, 2) direction vector and,
        with the s.d. head, logvar (B, 2) log variance of the position error per axis."""
        z = self._trunk(x)
        out = {"pos": self.position(z), "speed": self.speed(z).squeeze(1), "vec": self.direction(z)}
        if self.position_logvar is not None:
            out["logvar"] = self.position_logvar(z.detach())  # reads the trunk's features, never trains them
        return out

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        out = self.outputs(x)
        return out["pos"], out["speed"], out["vec"]

    @torch.no_grad()
    def embed(self, x: torch.Tensor) -> torch.Tensor:
        """(B, head_units) penultimate-layer activations of the position head (after its ELU) of a
        (B, T, F, C) batch: the trained model's learned place code, used as a familiarity template."""
        return self.position[:2](self._trunk(x))

    def standardise(self, x: torch.Tensor, y: torch.Tensor, speed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Physical targets -> the units the heads predict: (B, 2) position and (B,) speed."""
        pos = (torch.stack([x, y], dim=1) - self.pos_mean) / self.pos_scale
        return pos, (speed - self.speed_mean) / self.speed_scale

    @torch.no_grad()
    def predict(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """Physical decodes of a (B, T, F, C) batch: x, y (m), speed (m/s, >= 0), direction (rad in [0, 2 pi))
        and, with the s.d. head, x_sd, y_sd (m): the predicted s.d. times the calibration factors `sd_scale`."""
        out = self.outputs(x)
        pos = out["pos"] * self.pos_scale + self.pos_mean
        vec = out["vec"]
        pred = {
            "x": pos[:, 0],
            "y": pos[:, 1],
            "speed": torch.clamp(out["speed"] * self.speed_scale + self.speed_mean, min=0.0),
            "direction": torch.remainder(torch.atan2(vec[:, 1], vec[:, 0]), 2 * math.pi),
        }
        if "logvar" in out:
            sd = torch.exp(0.5 * out["logvar"]) * self.pos_scale * self.sd_scale
            pred.update(x_sd=sd[:, 0], y_sd=sd[:, 1])
        return pred
