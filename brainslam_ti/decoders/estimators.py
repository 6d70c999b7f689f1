"""One interface for every decoder, sklearn-like (as CEBRA's estimators are): `fit(session)` learns from the
session's training part, `predict(session, segment)` returns the Decodes stream SLAM takes, `save(path)` and
`load(path)` keep a fitted decoder. `REGISTRY` maps the names the command line uses to the classes;
`make_decoder(name, **params)` builds one.

The decoders: `cnn` (the wavelet CNN, `decoders.cnn`), `bayes` (the spike decoder, `decoders.spikes.bayes`),
`ridge` (ridge regression on log band power, the decoder table's baseline) and `oracle` (the session's ground
truth plus an error model; nothing to fit). Segments: 'test' (the part after the training fraction) or 'all'.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from abc import ABC, abstractmethod
from pathlib import Path
from typing import ClassVar

import numpy as np

from ..features.compute import FeatureConfig, Features, compute_features, window_indices
from ..recording.session import Session
from ..runtime.atomic import atomic_path
from .decodes import Decodes
from .oracle import OracleConfig, oracle_stream
from .perturb import Perturbation
from .ridge import RidgeFit

#: Decoder classes by the name `map --decoder` and the pipelines use.
REGISTRY: dict[str, type["DecoderEstimator"]] = {}


def register(cls: type["DecoderEstimator"]) -> type["DecoderEstimator"]:
    """Class decorator: enter a decoder class in REGISTRY under its `name`."""
    REGISTRY[cls.name] = cls
    return cls


def make_decoder(name: str, **params) -> "DecoderEstimator":
    """A new decoder of a registered name with its constructor's parameters; ValueError naming the choices."""
    if name not in REGISTRY:
        raise ValueError(f"decoder must be one of {', '.join(sorted(REGISTRY))}, got {name!r}")
    return REGISTRY[name](**params)


class DecoderEstimator(ABC):
    """fit / predict / save / load; a decoder is fitted once and predicts any segment of a session."""

    name: ClassVar[str]

    @abstractmethod
    def fit(self, session: Session, progress: bool = False) -> "DecoderEstimator":
        """Learn from the session's training part; returns self."""

    @abstractmethod
    def predict(self, session: Session, segment: str = "test", progress: bool = False) -> Decodes:
        """The decodes of `segment`, with the session's labels as reference where it has them."""

    @abstractmethod
    def save(self, path: str | Path) -> Path:
        """Write the fitted decoder to path (atomically)."""

    @classmethod
    @abstractmethod
    def load(cls, path: str | Path) -> "DecoderEstimator":
        """A fitted decoder read back from a file written by `save`."""


def _write_json(path: str | Path, obj: dict) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=1))
    return Path(path)


@register
class OracleDecoder(DecoderEstimator):
    """The clean ground-truth stream every config.step_s plus config.noise; 'test' starts at train_fraction of
    the session (s fraction, default 0.8, as the other decoders split)."""

    name = "oracle"

    def __init__(self, config: OracleConfig = OracleConfig(), train_fraction: float = 0.8):
        self.config, self.train_fraction = config, train_fraction

    def fit(self, session: Session, progress: bool = False) -> "OracleDecoder":
        return self

    def predict(self, session: Session, segment: str = "test", progress: bool = False) -> Decodes:
        start = self.train_fraction * session.duration_s if segment == "test" else 0.0
        return oracle_stream(session, self.config, start_s=start)

    def save(self, path: str | Path) -> Path:
        return _write_json(path, {"decoder": self.name, "config": dataclasses.asdict(self.config),
                                  "train_fraction": self.train_fraction})

    @classmethod
    def load(cls, path: str | Path) -> "OracleDecoder":
        doc = json.loads(Path(path).read_text())
        cfg = doc["config"]
        return cls(OracleConfig(Perturbation(**cfg["noise"]), cfg["step_s"], cfg["seed"]), doc["train_fraction"])


@register
class RidgeDecoder(DecoderEstimator):
    """Ridge regression from block-averaged log band power to (x, y, speed, cos, sin) of the direction, on the
    features of `feature_config` (default the mindmap features); see `decoders.table.ridge_decoder`."""

    name = "ridge"

    def __init__(self, feature_config: FeatureConfig | None = None, blocks: int | None = None):
        from .table import RIDGE_BLOCKS

        self.feature_config, self.blocks = feature_config, RIDGE_BLOCKS if blocks is None else blocks
        self.model: RidgeFit | None = None

    def _features(self, session: Session, progress: bool) -> Features:
        return compute_features(session, self.feature_config, cache=True, progress=progress)

    def fit(self, session: Session, progress: bool = False) -> "RidgeDecoder":
        return self.fit_features(self._features(session, progress))

    def fit_features(self, features: Features) -> "RidgeDecoder":
        """Fit on the training windows of computed features."""
        from .table import fit_ridge_baseline

        self.feature_config = features.config
        self.model = fit_ridge_baseline(features, self.blocks)
        return self

    def predict(self, session: Session, segment: str = "test", progress: bool = False) -> Decodes:
        features = self._features(session, progress)
        return self.predict_features(features, window_indices(features, segment))

    def predict_features(self, features: Features, idx: np.ndarray) -> Decodes:
        """Decodes of windows idx of computed features."""
        from .table import ridge_decodes

        if self.model is None:
            raise ValueError("the ridge decoder is not fitted: call fit first")
        return ridge_decodes(self.model, features, idx, self.blocks)

    def save(self, path: str | Path) -> Path:
        if self.model is None:
            raise ValueError("the ridge decoder is not fitted: nothing to save")
        m = self.model
        meta = {"decoder": self.name, "blocks": self.blocks, "features": self.feature_config.to_dict()}
        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, mean=m.mean, sd=m.sd, weights=m.weights, offset=m.offset, alphas=m.alphas, meta=np.array(json.dumps(meta)))
        return Path(path)

    @classmethod
    def load(cls, path: str | Path) -> "RidgeDecoder":
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            out = cls(FeatureConfig.from_dict(meta["features"]), meta["blocks"])
            out.model = RidgeFit(z["mean"], z["sd"], z["weights"], z["offset"], z["alphas"])
        return out


@register
class CnnDecoder(DecoderEstimator):
    """The wavelet CNN: `fit` trains (resumably, `cnn.train.train_decoder`) into `checkpoint`, `predict`
    decodes with its best weights on `device`. preset, epochs, minutes, seed: the training's (see
    `train_decoder`)."""

    name = "cnn"

    def __init__(self, checkpoint: str | Path, preset: str = "cpu", epochs: int | None = None, minutes: float | None = None,
                 seed: int = 0, device: str = "cpu"):
        self.checkpoint, self.preset, self.epochs, self.minutes = Path(checkpoint), preset, epochs, minutes
        self.seed, self.device = seed, device

    def fit(self, session: Session, progress: bool = False) -> "CnnDecoder":
        from .cnn.train import train_decoder

        train_decoder(session, self.checkpoint, preset=self.preset, epochs=self.epochs, minutes=self.minutes,
                      seed=self.seed, progress=progress, device=self.device)
        return self

    def predict(self, session: Session, segment: str = "test", progress: bool = False) -> Decodes:
        from .cnn.infer import decode

        return decode(session, self.checkpoint, segment, progress=progress, device=self.device)

    def save(self, path: str | Path) -> Path:
        if Path(path).resolve() != self.checkpoint.resolve():
            with atomic_path(path) as tmp:
                shutil.copyfile(self.checkpoint, tmp)
        return Path(path)

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu") -> "CnnDecoder":
        if not Path(path).exists():
            raise FileNotFoundError(f"model {path} does not exist")
        return cls(path, device=device)


@register
class SpikeDecoder(DecoderEstimator):
    """The Bayesian decoder of sorted spikes: rate maps along the maze graph from the training part, then the
    flat or continuity prior (`config`, a `BayesConfig`)."""

    name = "bayes"

    def __init__(self, config=None):
        from .spikes.bayes import BayesConfig

        self.config = BayesConfig() if config is None else config
        self.rates_hz: np.ndarray | None = None
        self.occupancy_s: np.ndarray | None = None
        self.decodable: np.ndarray | None = None

    def fit(self, session: Session, progress: bool = False) -> "SpikeDecoder":
        from .spikes import bayes

        maps = bayes.fit(bayes.prepare(session, self.config))
        self.rates_hz, self.occupancy_s, self.decodable = maps.rates_hz, maps.occupancy_s, maps.decodable
        return self

    def predict(self, session: Session, segment: str = "test", progress: bool = False) -> Decodes:
        from .spikes import bayes

        if self.rates_hz is None:
            raise ValueError("the spike decoder is not fitted: call fit first")
        run = bayes.prepare(session, self.config)
        if self.rates_hz.shape != (run.spikes.n_units, len(run.bins)):
            raise ValueError(f"rate maps of shape {self.rates_hz.shape} do not fit this session's "
                             f"{run.spikes.n_units} units and {len(run.bins)} maze bins")
        maps = bayes.RateMaps(run.bins, self.rates_hz, self.occupancy_s, self.decodable)
        t = run.decode_times(segment)
        labels = bayes.position_labels(session, t)
        post = bayes.posterior(run, maps, t, progress)
        return bayes.decodes_from_posterior(run, t, post, labels if labels.valid.any() else None)

    def save(self, path: str | Path) -> Path:
        if self.rates_hz is None:
            raise ValueError("the spike decoder is not fitted: nothing to save")
        meta = {"decoder": self.name, "config": dataclasses.asdict(self.config)}
        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, rates_hz=self.rates_hz, occupancy_s=self.occupancy_s, decodable=self.decodable,
                     meta=np.array(json.dumps(meta)))
        return Path(path)

    @classmethod
    def load(cls, path: str | Path) -> "SpikeDecoder":
        from .spikes.bayes import BayesConfig

        with np.load(path, allow_pickle=False) as z:
            cfg = json.loads(str(z["meta"]))["config"]
            out = cls(BayesConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg.items()}))
            out.rates_hz, out.occupancy_s, out.decodable = z["rates_hz"], z["occupancy_s"], z["decodable"]
        return out
