"""Time-shifted-label controls, shared by the CNN's (`control`) and the spike decoder's: how far to rotate the
training labels, and the rotation itself.

A control learns from labels rotated circularly in time within the training part, so it sees the same label
statistics with the link to the neural data broken. The shift is at least `MIN_SHIFT_S` both ways round the
circle; by default it is the allowed shift at which the rotated labels correlate least with the originals.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

#: Smallest shift (s) of the control's labels, each way round the circle of training windows.
MIN_SHIFT_S = 60.0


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


def rotation_source(n: int, shift: int) -> np.ndarray:
    """(n,) int: sample i of a series rotated circularly by `shift` samples takes sample (i + shift) mod n."""
    return (np.arange(n) + shift) % n


def choose_shift(n: int, dt: float, correlation: Callable[[], np.ndarray], shift_s: float | None = None,
                 error: type[Exception] = ValueError) -> int:
    """Samples by which a control rotates n training samples dt (s) apart: shift_s (s) in samples, rounded up,
    or by default the allowed shift with the smallest correlation() ((n,), see `rotation_correlation`). `error`
    unless the shift and its complement round the n samples are both at least MIN_SHIFT_S."""
    least = math.ceil(MIN_SHIFT_S / dt - 1e-9)
    if n - least < least:
        raise error(f"{n * dt:.1f} s of training samples cannot be shifted by {MIN_SHIFT_S:g} s both ways "
                    f"(the control needs a training part of at least {2 * MIN_SHIFT_S:g} s)")
    if shift_s is None:
        return least + int(np.argmin(correlation()[least : n - least + 1]))
    shift = math.ceil(shift_s / dt - 1e-9)
    if min(shift, n - shift) < least:
        raise error(f"a {shift * dt:.1f}-s label shift round {n * dt:.1f} s of training samples is under {MIN_SHIFT_S:g} s one way")
    return shift
