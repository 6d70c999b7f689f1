"""Decoding a session with a trained checkpoint: one decode per window of the test part (or of all of it)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ...runtime.atomic import atomic_path
from ..decodes import Decodes
from ...features.compute import FeatureConfig, Features, compute_features
from ...recording.session import Session
from .checkpoint import build_model, check_compatible, load_checkpoint, normalisation
from .device import resolve_device
from .model import Decoder
from .train import set_threads

SEGMENTS = ("test", "all")


def window_indices(features: Features, segment: str) -> np.ndarray:
    """Window indices of a segment: 'test' (the last 20 %) or 'all'."""
    if segment not in SEGMENTS:
        raise ValueError(f"segment must be one of {SEGMENTS}, got '{segment}'")
    return features.test_idx if segment == "test" else np.arange(len(features))


@torch.no_grad()
def predict(model: Decoder, features: Features, idx: np.ndarray, batch: int = 256, progress: bool = False) -> dict[str, np.ndarray]:
    """Physical decodes (x, y, speed, direction; (len(idx),) float64 each) of windows idx, on the model's device."""
    model.eval()
    device = next(model.parameters()).device
    parts: dict[str, list[np.ndarray]] = {"x": [], "y": [], "speed": [], "direction": []}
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
    return Decodes(t=features.t[idx], x=pred["x"], y=pred["y"], speed=pred["speed"], direction=pred["direction"], **ref)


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


def write_decodes_csv(decodes: Decodes, path: str | Path) -> Path:
    """Write one row per decode (t, x, y, speed, direction, ref_*; s, m, m/s, rad) atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return decodes.to_csv(path)


def write_json(obj: dict, path: str | Path) -> Path:
    """Write a JSON-able dict atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2))
    return Path(path)


def _session_maze(session: Session | str | Path):
    if isinstance(session, Session):
        return session.maze
    with Session.load(session, validate_values=False) as opened:
        return opened.maze


def decode_and_score(
    session: Session | str | Path,
    model_path: str | Path,
    out_csv: str | Path,
    segment: str = "test",
    table_path: str | Path | None = None,
    plots: bool = True,
    seed: int = 0,
    progress: bool = True,
    controls: bool = False,
    control_steps: int | None = None,
    device: str = "cpu",
) -> tuple[Decodes, dict]:
    """Decode `segment` on `device`, write the decodes CSV, then score the test windows.

    Saves the decoder table as JSON (default: <out_csv stem>.table.json), with the direction histograms
    (<stem>.directions.png) and the position plot (<stem>.positions.png). With `controls`, also trains the
    time-shifted-label control on the session's training windows (`train_shifted_control`: control_steps
    steps, default the model's; `seed` seeds it) into <stem>.control.pt and adds its row. Returns the decodes
    and the table (no 'cnn' row, and nothing written but the CSV, when the session has no labels).
    """
    from ..control import control_decodes, train_shifted_control
    from ..table import decoder_table
    from ...outputs.decode_plots import direction_histograms, position_plot

    out_csv = Path(out_csv)
    model, ckpt, features = load_for_decoding(session, model_path, progress, device)
    idx = window_indices(features, segment)
    decodes = as_decodes(features, idx, predict(model, features, idx, progress=progress))
    write_decodes_csv(decodes, out_csv)
    first_test = int(np.searchsorted(idx, features.test_idx[0]))
    test = decodes.slice(first_test, len(decodes))
    info = {
        "session": str(session if not isinstance(session, Session) else session.path or "<in memory>"),
        "model": str(model_path),
        "model_preset": ckpt["model_config"]["name"],
        "features": features.config.name,
        "trained_steps": ckpt["step"],
        "training_minutes": ckpt["elapsed_s"] / 60.0,
        "best_epoch": ckpt["best_epoch"],
        "segment_scored": "test",
        "step_s": features.config.hop_samples / features.fs,
    }
    if not features.labels.valid[features.test_idx].any():
        return decodes, info
    stem = out_csv.with_suffix("")
    control = None
    if controls:
        ckpt_control = train_shifted_control(features, ckpt, f"{stem}.control.pt", control_steps, seed=seed, progress=progress)
        control = control_decodes(ckpt_control, features, features.test_idx)
        info["control"] = {**ckpt_control["control"], "model": f"{stem}.control.pt"}
    table = {**info, **decoder_table(test, features, features.test_idx, control)}
    write_json(table, table_path or f"{stem}.table.json")
    if plots:
        classes = features.truth["direction_class"][features.test_idx] if features.truth else None
        if classes is not None:
            classes = np.where(features.moving[features.test_idx], classes, -1)
        direction_histograms(test, f"{stem}.directions.png", true_class=classes, min_speed=features.config.min_speed_mps)
        position_plot(test, f"{stem}.positions.png", maze=_session_maze(session))
    return decodes, table
