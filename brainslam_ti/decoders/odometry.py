"""Odometry that transfers to another environment: speed and travel direction decoded from the cortical
channels only.

Place cells (HPC) remap between environments, and a decoder free to use them learns the direction from the
place (in a maze the direction of travel follows from where the rat is), which means nothing in a new maze.
Speed and direction cells (PFC, PC) keep their tuning (the direction cells rotate together by one angle), so
a model that sees only their channels decodes B's speed, and B's direction up to one constant offset, which
RatSLAM's relative rotation ignores. The model: ridge regression from the normalised log band power of those
channels, averaged over `blocks` consecutive blocks of `block_frames` frames at each window's end, to speed
(m/s) and the direction's (cos, sin); the regularisation is chosen on the trailing 10 % of A's training windows.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .ridge import fit_ridge
from ..features.band_power import band_power, trailing_blocks
from ..geometry import direction_of
from ..runtime.atomic import atomic_path
from ..features.compute import Features, split_tail
from ..recording.session import Session, opened

#: Ridge penalties tried (times the number of rows).
ALPHAS = np.logspace(-4, 2, 13)


@dataclass(frozen=True)
class OdometryConfig:
    """regions: the channel regions used (default pfc and pc: the speed and direction cells); block_frames,
    blocks: the band power averaged over `blocks` blocks of block_frames frames back from the window's end
    (default 2 blocks of 4 frames: the last 1 s at 0.125 s frames)."""

    regions: tuple[str, ...] = ("pfc", "pc")
    block_frames: int = 4
    blocks: int = 2


@dataclass
class OdometryModel:
    """channels: (C',) names of the channels used; mean, sd: (P,) input standardisation; weights (P, 3) and
    offset (3,): speed (m/s), cos and sin of the direction; config: how the inputs were made."""

    channels: list[str]
    mean: np.ndarray
    sd: np.ndarray
    weights: np.ndarray
    offset: np.ndarray
    config: OdometryConfig

    def save(self, path: str | Path) -> Path:
        """Write to an .npz file (atomically); plain arrays and JSON, no pickle."""
        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, mean=self.mean, sd=self.sd, weights=self.weights, offset=self.offset,
                     meta=np.array(json.dumps({"channels": self.channels, "config": asdict(self.config)})))
        return Path(path)

    @classmethod
    def load(cls, path: str | Path) -> "OdometryModel":
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            cfg = meta["config"]
            return cls(meta["channels"], z["mean"], z["sd"], z["weights"], z["offset"],
                       OdometryConfig(tuple(cfg["regions"]), cfg["block_frames"], cfg["blocks"]))

    def predict(self, features: Features) -> dict[str, np.ndarray]:
        """speed (m/s, >= 0) and direction (rad in [0, 2 pi)), (N,) each, for every window of features."""
        x = (odometry_inputs(features, self.channels, self.config) - self.mean) / self.sd
        y = x @ self.weights + self.offset
        return {"speed": np.maximum(y[:, 0], 0.0), "direction": direction_of(y[:, 1], y[:, 2])}


def region_channels(channel_names: list[str], regions: list[str], wanted: tuple[str, ...]) -> list[str]:
    """The channel names whose region is one of `wanted`."""
    return [c for c, r in zip(channel_names, regions) if r in wanted]


def odometry_inputs(features: Features, channels: list[str], cfg: OdometryConfig) -> np.ndarray:
    """(N, blocks * F * C') normalised log power of the named channels averaged over each block back from
    every window's end."""
    cols = [features.channel_names.index(c) for c in channels]
    blocks = trailing_blocks(features.config.window_frames, cfg.blocks, cfg.block_frames)
    return band_power(features, np.arange(len(features)), blocks, cols, dtype=np.float64)


def fit_odometry(features: Features, regions: list[str], cfg: OdometryConfig = OdometryConfig()) -> OdometryModel:
    """Fit on the moving training windows of a session with labels (session A); regions: each channel's region."""
    channels = region_channels(features.channel_names, regions, cfg.regions)
    if not channels:
        raise ValueError(f"no channel of the regions {cfg.regions} in this session")
    lab = features.labels
    train = features.train_idx[features.moving[features.train_idx]]
    head, tail = split_tail(features, train, 0.1)
    if len(head) < 10 or len(tail) < 10:
        raise ValueError("too few moving training windows to fit the odometry model")
    x = odometry_inputs(features, channels, cfg)[train]
    y = np.column_stack([lab.speed[train], np.cos(lab.direction[train]), np.sin(lab.direction[train])])
    ridge = fit_ridge(x, y, np.isin(train, head), np.isin(train, tail), ALPHAS)
    return OdometryModel(channels, ridge.mean, ridge.sd, ridge.weights, ridge.offset, cfg)


def train_odometry(session: Session | str | Path, out_path: str | Path, model_path: str | Path | None = None,
                   cfg: OdometryConfig = OdometryConfig(), progress: bool = True) -> OdometryModel:
    """`brainslam-ti train-odometry`: fit the model on a session with labels (an open Session, e.g. with --fs
    and --maze as loaded, or a path, opened once) and save it. With model_path (a CNN checkpoint), the features
    use that checkpoint's parameters and normalisation, so one normalisation serves both models on a later
    session."""
    from ..features.compute import FeatureConfig, compute_features

    config = None
    if model_path is not None:
        from .cnn.checkpoint import load_checkpoint, normalisation

        ckpt = load_checkpoint(model_path)
        config = FeatureConfig.from_dict(ckpt["fingerprint"]["config"])
    with opened(session) as loaded:
        features = compute_features(loaded, config, cache=True, progress=progress)
        regions = list(loaded.regions)
    if model_path is not None:
        features = features.with_stats(*normalisation(ckpt))
    model = fit_odometry(features, regions, cfg)
    model.save(out_path)
    return model
