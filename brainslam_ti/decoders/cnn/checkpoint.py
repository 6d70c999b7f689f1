"""Decoder checkpoints: the one place that writes, reads and checks them.

A checkpoint is one `torch.save` file of a dict that `torch.load(weights_only=True)` reads: tensors (weights,
optimiser state, normalisation statistics, the noise generator's state) inside plain containers of str, int,
float, bool and None (configs, fingerprint, history, the batch generator's state). Nothing in it needs pickle,
so reading a file runs no code from it; a file that needs pickle is refused.

Keys: format, version; model_config, train_config (dicts of the dataclasses); fingerprint (what the session's
features must agree with: `Features.fingerprint`); median, mad ((F, C) float32 tensors: the training frames'
normalisation statistics); window_shape [T, F, C]; target_scale (dict of `TargetScale`); session_hash; seed;
step, elapsed_s (s of training), best_val, best_epoch, history; and once an epoch has run: best_state, state
(weight tensors), optimiser, scheduler (state dicts), numpy_rng (dict of ints), torch_rng (uint8 tensor) and, with
TrainConfig.ema_decay, ema_state (the moving average of the weights, a state dict).

Version 1 (before this module) held median and mad as numpy arrays, which pickle numpy's own reconstructors
into the file. `load_checkpoint` still reads them: the file goes through the same restricted unpickler with
numpy's three names bound to stand-ins here that accept only the state of a plain numeric array, so no numpy
(or other) code from the file runs.
"""

from __future__ import annotations

import dataclasses
import math
import pickle
from pathlib import Path

import numpy as np
import torch

from ...runtime.atomic import atomic_path
from ...features.compute import Features
from .model import Decoder, ModelConfig, TargetScale

CHECKPOINT_FORMAT = "brainslam-ti-decoder"
CHECKPOINT_VERSION = 2
#: Versions `load_checkpoint` reads (1: statistics as numpy arrays, converted on reading).
READABLE_VERSIONS = (1, 2)


class DecoderError(ValueError):
    """A checkpoint that cannot be used with a session or a training request (with the reason)."""


def new_checkpoint(features: Features, model_cfg: ModelConfig, train_cfg, scale: TargetScale, seed: int) -> dict:
    """The checkpoint of a run that has not trained yet (train_cfg: a `TrainConfig`)."""
    return {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "model_config": model_cfg.to_dict(),
        "train_config": train_cfg.to_dict(),
        "fingerprint": features.fingerprint(),
        "median": torch.tensor(features.median, dtype=torch.float32),
        "mad": torch.tensor(features.mad, dtype=torch.float32),
        "window_shape": list(features.window_shape),
        "target_scale": dataclasses.asdict(scale),
        "session_hash": features.session_hash,
        "seed": int(seed),
        "step": 0,
        "elapsed_s": 0.0,
        "best_val": math.inf,
        "best_epoch": -1,
        "history": [],
    }


def plain(obj, where: str = "checkpoint"):
    """obj with numpy arrays (and arrays read from a version-1 file) as tensors and numpy scalars as Python
    numbers; TypeError naming the entry of anything else that `torch.load(weights_only=True)` would refuse
    (dict keys must be str or int). A container with nothing to convert is returned as it is (a state dict
    keeps its metadata)."""
    if isinstance(obj, dict):
        bad = [k for k in obj if not isinstance(k, (str, int))]
        if bad:
            raise TypeError(f"{where}: key {bad[0]!r} is neither str nor int")
        out = {k: plain(v, f"{where}[{k!r}]") for k, v in obj.items()}
        return obj if all(out[k] is v for k, v in obj.items()) else type(obj)(out)
    if isinstance(obj, (list, tuple)):
        out = [plain(v, f"{where}[{i}]") for i, v in enumerate(obj)]
        return obj if all(a is b for a, b in zip(out, obj)) else type(obj)(out)
    if isinstance(obj, torch.Tensor) or obj is None or isinstance(obj, (str, bool, int, float)):
        return obj
    if isinstance(obj, _LegacyArray):
        obj = obj.value
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in "biuf":
            raise TypeError(f"{where}: a {obj.dtype} array cannot be stored as a tensor")
        return torch.from_numpy(np.ascontiguousarray(obj))
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"{where}: {type(obj).__name__} cannot be stored in a checkpoint")


def save_checkpoint(path: str | Path, ckpt: dict) -> None:
    """Write a checkpoint dict atomically, as `plain` makes it (so that `load_checkpoint` can read it)."""
    safe = plain(ckpt)
    with atomic_path(path) as tmp:
        torch.save(safe, tmp)


class _LegacyDtype:
    """Stands in for numpy.dtype while a version-1 file is read: a numeric type code and its byte order."""

    CODES = frozenset(f"{kind}{size}" for kind, sizes in (("f", "248"), ("i", "1248"), ("u", "1248")) for size in sizes) | {"b1"}

    def __init__(self, code, align=False, copy=True) -> None:
        if code not in self.CODES:
            raise pickle.UnpicklingError(f"array type {code!r} is not a plain numeric type")
        self.code, self.order = code, "="

    def __setstate__(self, state) -> None:
        # numpy's dtype state: (version, byte order, subarray, names, fields, item size, alignment, flags)
        if not (isinstance(state, tuple) and len(state) == 8 and state[1] in "<>=|" and state[2:5] == (None, None, None)):
            raise pickle.UnpicklingError("only plain numeric array types are read")
        self.order = state[1]


class _LegacyArray:
    """Stands in for numpy.ndarray while a version-1 file is read: keeps a plain numeric array's values."""

    def __setstate__(self, state) -> None:
        # numpy's array state: (version, shape, dtype, Fortran order, raw bytes)
        ok = isinstance(state, tuple) and len(state) == 5
        if not (ok and isinstance(state[2], _LegacyDtype) and isinstance(state[4], bytes)
                and isinstance(state[1], tuple) and all(type(n) is int and n >= 0 for n in state[1])):
            raise pickle.UnpicklingError("only plain numeric arrays are read")
        _, shape, dtype, fortran, data = state
        dt = np.dtype(dtype.code).newbyteorder(dtype.order)
        if len(data) != math.prod(shape) * dt.itemsize:
            raise pickle.UnpicklingError(f"array of shape {shape} has {len(data)} bytes")
        self.value = np.frombuffer(data, dtype=dt).reshape(shape, order="F" if fortran else "C").astype(dt.newbyteorder("="))


def _legacy_reconstruct(subtype, shape, code) -> _LegacyArray:
    if subtype is not _LegacyArray:
        raise pickle.UnpicklingError("only numpy arrays are read")
    return _LegacyArray()


_LEGACY_GLOBALS = [
    (_legacy_reconstruct, "numpy.core.multiarray._reconstruct"),
    (_legacy_reconstruct, "numpy._core.multiarray._reconstruct"),
    (_LegacyArray, "numpy.ndarray"),
    (_LegacyDtype, "numpy.dtype"),
]


def load_checkpoint(path: str | Path) -> dict:
    """Read a decoder checkpoint with `torch.load(weights_only=True)` (a version-1 one comes back as version 2);
    DecoderError if it is not one, or if it needs pickle (it is then not loaded: whatever it would run stays
    unrun)."""
    path = Path(path)
    if not path.exists():
        raise DecoderError(f"model file {path} does not exist")
    try:
        with torch.serialization.safe_globals(_LEGACY_GLOBALS):
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        reason = str(exc).split("WeightsUnpickler error: ")[-1].split(" Please use")[0].strip().splitlines()[0]
        raise DecoderError(f"{path} holds Python objects that only pickle can load (an old or foreign checkpoint, or a "
                           f"crafted file); it was not loaded, as unpickling can run code. Retrain the model with "
                           f"`brainslam-ti train` ({reason})") from None
    except Exception as exc:  # torch raises many types for a corrupt or foreign file
        raise DecoderError(f"{path} is not a readable decoder checkpoint ({exc})") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise DecoderError(f"{path} is not a brainslam-ti decoder checkpoint")
    if ckpt.get("version") not in READABLE_VERSIONS:
        raise DecoderError(f"{path}: checkpoint version {ckpt.get('version')} is not one of {READABLE_VERSIONS}")
    try:
        ckpt = plain(ckpt, str(path))
    except TypeError as exc:
        raise DecoderError(f"{exc}: not a brainslam-ti decoder checkpoint") from None
    ckpt["version"] = CHECKPOINT_VERSION
    return ckpt


def normalisation(ckpt: dict) -> tuple[np.ndarray, np.ndarray]:
    """The training frames' median and MAD ((F, C) float32 arrays) stored in a checkpoint."""
    return ckpt["median"].numpy(), ckpt["mad"].numpy()


def build_model(ckpt: dict, weights: str = "best_state") -> Decoder:
    """The decoder stored in a checkpoint, with its best (default) or last ('state') weights, in eval mode."""
    scale = TargetScale(**ckpt["target_scale"])
    model = Decoder(ModelConfig.from_dict(ckpt["model_config"]), tuple(ckpt["window_shape"]), scale)
    model.load_state_dict(ckpt[weights])
    return model.eval()


def check_compatible(ckpt: dict, features: Features) -> None:
    """DecoderError naming the first difference between a model's training features and a session's."""
    want, have = ckpt["fingerprint"], features.fingerprint()
    if len(want["channel_names"]) != len(have["channel_names"]):
        raise DecoderError(f"the model was trained on {len(want['channel_names'])} channels; this session has {len(have['channel_names'])}")
    if want["channel_names"] != have["channel_names"]:
        diff = [f"{a}->{b}" for a, b in zip(want["channel_names"], have["channel_names"]) if a != b]
        raise DecoderError(f"channel names differ from the model's ({', '.join(diff[:4])}{' ...' if len(diff) > 4 else ''})")
    if not np.isclose(want["fs"], have["fs"], rtol=1e-6):
        raise DecoderError(f"the model was trained at {want['fs']:g} Hz; this session is sampled at {have['fs']:g} Hz")
    if len(want["freqs"]) != len(have["freqs"]) or not np.allclose(want["freqs"], have["freqs"], rtol=1e-9):
        raise DecoderError(f"wavelet bands differ: model {len(want['freqs'])} bands, session {len(have['freqs'])} bands")
    if want["config"] != have["config"]:
        raise DecoderError("feature parameters differ from the model's")


def check_resumable(ckpt: dict, features: Features, model_cfg: ModelConfig, path: Path) -> None:
    """DecoderError unless training of `model_cfg` on `features` may go on from the checkpoint at path."""
    why = None
    stored = ModelConfig.from_dict(ckpt["model_config"])
    if stored != model_cfg:
        diff = ", ".join(f"{k} {v} (asked {getattr(model_cfg, k)})" for k, v in stored.to_dict().items() if v != getattr(model_cfg, k))
        why = f"its '{stored.name}' model differs from the '{model_cfg.name}' asked for: {diff}"
    elif ckpt["fingerprint"] != features.fingerprint():
        why = "its feature parameters, channels or sample rate differ"
    elif features.session_hash and ckpt["session_hash"] and ckpt["session_hash"] != features.session_hash:
        why = "it was trained on a different session file"
    if why:
        raise DecoderError(f"cannot resume {path}: {why}; choose another --out or delete it")
