"""Window geometry computed for the tests from first principles, not from brainslam_ti's own span helpers."""

import numpy as np
import pywt

from brainslam_ti.features.wavelets import MORLET_NAME


def wavelet_reach(freqs, fs):
    """Samples (float) on each side that the lowest band's Morlet reaches: PyWavelets' support bound times the
    scale of that band (scale = centre frequency x fs / f)."""
    wavelet = pywt.ContinuousWavelet(MORLET_NAME)
    return wavelet.upper_bound * wavelet.center_frequency * fs / float(np.min(freqs))


def lfp_spans(features, idx):
    """(lo, hi) float arrays: the LFP samples the windows idx are made of, widened by the wavelet's reach."""
    cfg = features.config
    end = features.end_sample[idx].astype(np.float64)
    reach = wavelet_reach(features.freqs, features.fs)
    return end - cfg.window_frames * cfg.average_samples - reach, end + reach


def overlapping_pairs(a, b):
    """Number of (i, j) pairs whose spans a[i] and b[j] (each a (lo, hi) pair of arrays) overlap."""
    (alo, ahi), (blo, bhi) = a, b
    return int(np.sum((alo[:, None] < bhi[None, :]) & (blo[None, :] < ahi[:, None])))
