"""The time-shifted-label control: the decoder's own model and training recipe, fitted to training labels
shifted in time.

The labels of the training windows are rotated circularly within the training part, so the control learns
from the same LFP and the same label statistics (distribution, smoothness, the rat's path) with the link
between the two broken. The shift is at least `MIN_SHIFT_S` both ways round the circle. A rat that runs laps
repeats its labels, and a shift of a whole number of laps would hand the control nearly the true labels, so
by default the shift is the one (of those allowed) at which the shifted labels correlate least with the
originals; the control's record keeps that correlation.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from .decodes import Decodes
from ..features.compute import Features, Labels
from .cnn.checkpoint import DecoderError, build_model, save_checkpoint
from .cnn.infer import as_decodes, predict
from .cnn.model import ModelConfig
from .cnn.train import TrainConfig, fit

#: Smallest shift (s) of the control's labels, each way round the circle of training windows.
MIN_SHIFT_S = 60.0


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


def rotation_correlation(values: list[np.ndarray], ok: np.ndarray) -> np.ndarray:
    """(n,) for each circular rotation by 0 .. n - 1 of n regularly spaced label samples: the largest
    |correlation| between the rotated and the original series over `values` ((n,) each), where entries
    outside the (n,) mask `ok` count as the series' mean and constant series are left out."""
    worst = np.zeros(len(ok))
    for value in values:
        v = value[ok]
        if v.std() < 1e-9:
            continue
        z = np.zeros(len(ok))
        z[ok] = (v - v.mean()) / v.std()
        spectrum = np.fft.rfft(z)
        worst = np.maximum(worst, np.abs(np.fft.irfft(spectrum * np.conj(spectrum), len(z))) / ok.sum())
    return worst


def label_shift_windows(features: Features, shift_s: float | None = None) -> int:
    """Windows by which `shift_training_labels` rotates the labels: shift_s (s) in window hops, rounded up,
    or by default the allowed shift with the smallest `shifted_label_correlation`. DecoderError unless the
    shift and its complement round the training windows are both at least MIN_SHIFT_S."""
    hop_s = features.config.hop_samples / features.fs
    n = len(features.train_idx)
    least = math.ceil(MIN_SHIFT_S / hop_s - 1e-9)
    if n - least < least:
        raise DecoderError(f"{n * hop_s:.1f} s of training windows cannot be shifted by {MIN_SHIFT_S:g} s both ways "
                           f"(the control needs a training part of at least {2 * MIN_SHIFT_S:g} s)")
    if shift_s is None:
        return least + int(np.argmin(shifted_label_correlation(features)[least : n - least + 1]))
    shift = math.ceil(shift_s / hop_s - 1e-9)
    if min(shift, n - shift) < least:
        raise DecoderError(f"a {shift * hop_s:.1f}-s label shift round {n * hop_s:.1f} s of training windows is under {MIN_SHIFT_S:g} s one way")
    return shift


def shift_training_labels(features: Features, shift: int) -> Features:
    """The features with the training windows' labels rotated by `shift` windows: training window
    train_idx[i] gets the labels of train_idx[(i + shift) % n]; test labels are unchanged."""
    train = features.train_idx
    source = train[(np.arange(len(train)) + shift) % len(train)]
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
