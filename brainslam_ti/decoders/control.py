"""The time-shifted-label control: the decoder's own model and training recipe, fitted to training labels
shifted in time.

The labels of the training windows are rotated circularly within the training part, so the control learns
from the same LFP and the same label statistics (distribution, smoothness, the rat's path) with the link
between the two broken. The shift is at least `shift.MIN_SHIFT_S` both ways round the circle. A rat that runs laps
repeats its labels, and a shift of a whole number of laps would hand the control nearly the true labels, so
by default the shift is the one (of those allowed) at which the shifted labels correlate least with the
originals; the control's record keeps that correlation.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from .decodes import Decodes
from .shift import choose_shift, rotation_correlation, rotation_source
from ..features.compute import Features, Labels
from .cnn.checkpoint import DecoderError, build_model, save_checkpoint
from .cnn.infer import as_decodes, predict
from .cnn.model import ModelConfig
from .cnn.train import TrainConfig, fit


def shifted_label_correlation(features: Features) -> np.ndarray:
    """(n,) for each rotation by 0 .. n - 1 of the n training windows' labels: the largest |correlation|
    between the rotated and the original labels over x, y, speed and the cosine and sine of the direction
    (circular; invalid labels count as the mean; constant labels are left out)."""
    lab = features.labels
    ok = lab.valid[features.train_idx]
    if not ok.any():
        raise DecoderError("no training window has a valid label")
    values = (lab.x, lab.y, lab.speed, np.cos(lab.direction), np.sin(lab.direction))
    return rotation_correlation([v[features.train_idx] for v in values], ok)


def label_shift_windows(features: Features, shift_s: float | None = None) -> int:
    """Windows by which `shift_training_labels` rotates the labels (`choose_shift` over the training windows
    with `shifted_label_correlation`); DecoderError when the training part is too short."""
    return choose_shift(len(features.train_idx), features.config.hop_samples / features.fs,
                        lambda: shifted_label_correlation(features), shift_s, DecoderError)


def shift_training_labels(features: Features, shift: int) -> Features:
    """The features with the training windows' labels rotated by `shift` windows: training window
    train_idx[i] gets the labels of train_idx[(i + shift) % n]; test labels are unchanged."""
    train = features.train_idx
    source = train[rotation_source(len(train), shift)]
    fields = {}
    for f in dataclasses.fields(Labels):
        value = getattr(features.labels, f.name).copy()
        value[train] = value[source]
        fields[f.name] = value
    return dataclasses.replace(features, labels=Labels(**fields))


def train_shifted_control(
    features: Features,
    reference: dict,
    out_path: str | Path,
    steps: int | None = None,
    shift_s: float | None = None,
    seed: int = 0,
    progress: bool = True,
    threads: int | None = None,
) -> dict:
    """Train the time-shifted-label control of a trained decoder into out_path (rewritten from scratch).

    reference: the decoder's checkpoint dict; the control uses its model preset and TrainConfig for `steps`
    optimiser steps (default: the steps the reference took), with no time budget. The labels of `features`'
    training windows are shifted by shift_s (default: the least correlated shift, see `label_shift_windows`).
    Returns the control's checkpoint, whose 'control' entry records the shift (windows and s), the shifted
    labels' `shifted_label_correlation`, the steps and the seed.
    """
    shift = label_shift_windows(features, shift_s)
    steps = int(reference["step"]) if steps is None else int(steps)
    out_path = Path(out_path)
    out_path.unlink(missing_ok=True)
    ckpt = fit(
        shift_training_labels(features, shift),
        out_path,
        ModelConfig(**reference["model_config"]),
        TrainConfig(**reference["train_config"]),
        minutes=None,
        seed=seed,
        progress=progress,
        threads=threads,
        steps=steps,
    )
    ckpt["control"] = {
        "kind": "time-shifted labels",
        "label_shift_windows": shift,
        "label_shift_s": shift * features.config.hop_samples / features.fs,
        "label_correlation": float(shifted_label_correlation(features)[shift]),
        "steps": steps,
        "seed": seed,
    }
    save_checkpoint(out_path, ckpt)
    return ckpt


def control_decodes(control: dict, features: Features, idx: np.ndarray) -> Decodes:
    """Decodes of windows idx by a control checkpoint (its best weights), with the true labels as reference."""
    return as_decodes(features, idx, predict(build_model(control), features, idx))
