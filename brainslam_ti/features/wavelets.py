"""Morlet wavelet power of multichannel LFP (omega0 = 6), on a half-octave band grid, computed in chunks.

The transform is PyWavelets' complex Morlet `cmor2.0-0.954929658551372` (bandwidth 2, centre 6 / 2 pi, i.e.
psi(t) ~ exp(-t^2 / 2) exp(6 i t)) with `method='fft'`. Band centre frequencies are chosen here and mapped to
scales with scale = 0.9549 * fs / f. Long recordings are cut into chunks padded on both sides by the
wavelet's full half-support (8 sigma of the widest band), so a chunked transform equals the whole-signal
transform (within float32 rounding) and the memory stays bounded.

PyWavelets convolves with the integrated wavelet and differences it, which box-averages the wavelet over one
sample: the top bands are attenuated (mean power x ~sinc^2(f / fs): 0.97 at fs / 12, 0.41 at Nyquist). The
effect is the same in every session and the per-band median / MAD normalisation absorbs it.

The transform is not causal: the power at a sample depends on LFP up to `wavelet_pad_samples` samples after
it (8 sigma; the envelope is ~1e-2 of its peak at 3 sigma, i.e. ~0.24 s at 2 Hz).
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from typing import Iterator

import numpy as np
import pywt

from ..runtime.cpus import usable_cpus

#: PyWavelets name of the omega0 = 6 Morlet (bandwidth 2.0, centre frequency 6 / (2 pi)).
MORLET_NAME = "cmor2.0-0.954929658551372"
#: Centre frequency of the wavelet at scale 1 (cycles per sample): 6 / (2 pi).
MORLET_CENTRE = 6.0 / (2.0 * np.pi)
#: PyWavelets' support of the wavelet, in units of the envelope sigma (the wavelet spans [-8, 8]).
MORLET_HALF_SUPPORT = 8.0
#: Channels transformed together by one worker thread (measured fastest on 2 cores for 16 channels).
_CHANNELS_PER_TASK = 4


def band_frequencies(fs: float, f_min: float = 2.0, f_max: float | None = None, bands_per_octave: float = 2.0) -> np.ndarray:
    """Band centre frequencies (Hz, ascending): f_max * 2^(-k / bands_per_octave) for k = 0, 1, ... while >= f_min.

    f_max defaults to the Nyquist frequency fs / 2. At fs = 2 kHz the default grid is 18 half-octave bands,
    2.76 Hz .. 1 kHz (DeepInsight's grid).
    """
    nyquist = fs / 2.0
    f_max = nyquist if f_max is None else float(f_max)
    if not (fs > 0 and 0 < f_min <= f_max <= nyquist and bands_per_octave > 0):
        raise ValueError(
            f"band grid needs 0 < f_min <= f_max <= Nyquist ({nyquist:g} Hz) and bands_per_octave > 0; got "
            f"f_min={f_min:g}, f_max={f_max:g}, bands_per_octave={bands_per_octave:g}"
        )
    n = int(math.floor(bands_per_octave * math.log2(f_max / f_min) + 1e-9)) + 1
    return np.sort(f_max * 2.0 ** (-np.arange(n) / bands_per_octave))


def morlet_scales(freqs: np.ndarray, fs: float) -> np.ndarray:
    """PyWavelets scales (samples) whose wavelet centre frequency is `freqs` (Hz) at sample rate fs (Hz)."""
    return MORLET_CENTRE * fs / np.asarray(freqs, dtype=np.float64)


def wavelet_pad_samples(freqs: np.ndarray, fs: float) -> int:
    """Samples on each side that the widest band's wavelet reaches (its full half-support, 8 sigma)."""
    return int(math.ceil(MORLET_HALF_SUPPORT * float(np.max(morlet_scales(freqs, fs))))) + 1


def _precision_for(scales: np.ndarray) -> int:
    """PyWavelets wavelet-table length (log2): >= 40 table points per output sample at the widest scale.

    PyWavelets resamples a table of the integrated wavelet by index truncation; with few points per sample
    the effective wavelet becomes a comb (power errors of tens of per cent at the widest scales with the
    default precision 12). 40 points per sample keeps the error near 1 %.
    """
    return max(12, int(math.ceil(math.log2(40.0 * 2.0 * MORLET_HALF_SUPPORT * float(np.max(scales))))))


def _power_block(xt: np.ndarray, scales: np.ndarray, precision: int) -> np.ndarray:
    """|CWT|^2 of (c, n) float32 signals at all scales: (n, F, c) float32."""
    coef, _ = pywt.cwt(xt, scales, MORLET_NAME, method="fft", axis=-1, precision=precision)
    power = coef.real**2 + coef.imag**2  # (F, c, n)
    return power.transpose(2, 0, 1)


def morlet_power(x: np.ndarray, fs: float, freqs: np.ndarray, workers: int | None = None) -> np.ndarray:
    """Wavelet power |W|^2 (uV^2) of (n, C) signals: (n, F, C) float32, F = len(freqs), same length as x.

    The signal is treated as zero outside [0, n). Groups of channels are transformed in parallel threads
    (`workers` defaults to the number of usable CPUs).
    """
    x = np.asarray(x, dtype=np.float32)
    if x.ndim != 2:
        raise ValueError(f"signals must be (samples, channels), got shape {x.shape}")
    scales = morlet_scales(freqs, fs)
    precision = _precision_for(scales)
    xt = np.ascontiguousarray(x.T)
    out = np.empty((x.shape[0], len(scales), x.shape[1]), dtype=np.float32)
    groups = [(a, min(a + _CHANNELS_PER_TASK, x.shape[1])) for a in range(0, x.shape[1], _CHANNELS_PER_TASK)]

    def one(group: tuple[int, int]) -> None:
        out[:, :, group[0] : group[1]] = _power_block(xt[group[0] : group[1]], scales, precision)

    workers = workers or usable_cpus()
    if workers == 1 or len(groups) == 1:
        for group in groups:
            one(group)
    else:
        with ThreadPoolExecutor(min(workers, len(groups))) as pool:
            list(pool.map(one, groups))
    return out


def auto_chunk_samples(freqs: np.ndarray, fs: float) -> int:
    """Output samples per chunk such that a padded chunk plus the widest wavelet fits a power-of-two FFT.

    PyWavelets pads every FFT to the next power of two, so this choice wastes little work; the FFT length
    starts at 2^18 and doubles while padding would take more than half of it.
    """
    pad = wavelet_pad_samples(freqs, fs)
    size = 1 << 18
    while size - 4 * pad - 4 < size // 2:
        size *= 2
    return size - 4 * pad - 4


def chunk_bounds(n: int, chunk: int, align: int = 1) -> list[tuple[int, int]]:
    """[start, stop) sample ranges covering [0, n - n % align) in pieces of `chunk` (rounded down to `align`)."""
    step = max(align, (chunk // align) * align)
    stop = n - n % align
    return [(a, min(a + step, stop)) for a in range(0, stop, step)]


def log_power_frames(
    lfp,
    fs: float,
    freqs: np.ndarray,
    average_samples: int = 1,
    car: bool = False,
    chunk_samples: int | None = None,
    workers: int | None = None,
) -> Iterator[tuple[int, np.ndarray]]:
    """Log wavelet power frames of a long (N, C) recording, chunk by chunk.

    lfp: (N, C) array-like sliceable on the first axis (numpy array or h5py dataset), uV.
    A frame is the mean power over `average_samples` consecutive samples (1 = one frame per sample); frame k
    covers samples [k A, (k + 1) A); a trailing partial frame is dropped. car: subtract the mean across
    channels (common-average reference) before the transform.
    Yields (first frame index, (k, F, C) float32 natural-log power) per chunk, in order. Each chunk reads
    `wavelet_pad_samples` extra samples on both sides, so the result does not depend on `chunk_samples`
    (default: `auto_chunk_samples`).
    """
    n = int(lfp.shape[0])
    a_len = int(average_samples)
    if a_len < 1:
        raise ValueError(f"average_samples must be >= 1, got {average_samples}")
    pad = wavelet_pad_samples(freqs, fs)
    chunk_samples = chunk_samples or auto_chunk_samples(freqs, fs)
    tiny = np.finfo(np.float32).tiny
    for start, stop in chunk_bounds(n, chunk_samples, a_len):
        lo, hi = max(0, start - pad), min(n, stop + pad)
        block = np.asarray(lfp[lo:hi], dtype=np.float32)
        if car:
            block = block - block.mean(axis=1, keepdims=True)
        power = morlet_power(block, fs, freqs, workers)[start - lo : stop - lo]
        if a_len > 1:
            power = power.reshape(-1, a_len, *power.shape[1:]).mean(axis=1)
        yield start // a_len, np.log(np.maximum(power, tiny))
