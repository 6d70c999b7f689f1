"""Decoding a session with a trained checkpoint: one decode per window of the test part (or of all of it).

The `decode` command (CSV, decoder table, controls, plots) is `brainslam_ti.pipelines.decode`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..decodes import Decodes
from ...features.compute import FeatureConfig, Features, compute_features, window_indices
from ...recording.session import Session
from .checkpoint import build_model, check_compatible, load_checkpoint, normalisation
from .device import resolve_device
from .model import Decoder
from .train import set_threads


@torch.no_grad()
def predict(model: Decoder, features: Features, idx: np.ndarray, batch: int = 256, progress: bool = False) -> dict[str, np.ndarray]:
    """Physical decodes (x, y, speed, direction and, from a model with the s.d. head, x_sd, y_sd; (len(idx),)
    float64 each) of windows idx, on the model's device."""
    model.eval()
    device = next(model.parameters()).device
    keys = ["x", "y", "speed", "direction"] + (["x_sd", "y_sd"] if model.cfg.sd_head else [])
    parts: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    for start in tqdm(range(0, len(idx), batch), desc="decode", unit="batch", disable=not progress, leave=False):
        out = model.predict(torch.from_numpy(features.windows(idx[start : start + batch])).to(device))
        for k in parts:
            parts[k].append(out[k].cpu().numpy().astype(np.float64))
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in parts.items()}


def as_decodes(features: Features, idx: np.ndarray, pred: dict[str, np.ndarray]) -> Decodes:
    """A Decodes stream of predictions at windows idx, with the session's labels (NaN if invalid) as reference."""
    lab = features.labels
    has_ref = bool(lab.valid.any())
    ref = {f"ref_{k}": (getattr(lab, k)[idx] if has_ref else None) for k in ("x", "y", "speed", "direction")}
    sd = {k: pred.get(k) for k in ("x_sd", "y_sd")}
    return Decodes(t=features.t[idx], x=pred["x"], y=pred["y"], speed=pred["speed"], direction=pred["direction"], **ref, **sd)


def load_for_decoding(session: Session | str | Path, model_path: str | Path, progress: bool = True,
                      device: str = "cpu") -> tuple[Decoder, dict, Features]:
    """The best model of a checkpoint on `device` (a name of `device.DEVICES`) and the session's features,
    normalised with the model's statistics."""
    target = resolve_device(device)
    ckpt = load_checkpoint(model_path)
    features = compute_features(session, FeatureConfig.from_dict(ckpt["fingerprint"]["config"]), cache=True, progress=progress)
    check_compatible(ckpt, features)
    set_threads()
    return build_model(ckpt).to(target), ckpt, features.with_stats(*normalisation(ckpt))


def decode(session: Session | str | Path, model_path: str | Path, segment: str = "test", progress: bool = True,
           device: str = "cpu") -> Decodes:
    """Decode every window of `segment` ('test' or 'all') of a session with a trained checkpoint on `device`.

    The result carries the session's labels (projected tracking) as ref_* where the session has them.
    """
    model, _, features = load_for_decoding(session, model_path, progress, device)
    idx = window_indices(features, segment)
    return as_decodes(features, idx, predict(model, features, idx, progress=progress))
