"""Wavelet frames of streamed LFP, computed as the samples arrive: only the new frames each time.

The offline transform (`wavelets.log_power_frames`, PyWavelets' `cwt(method='fft')`) convolves the signal with
the integrated wavelet and differences the result; that is one fixed FIR filter per band (the difference of the
table `int_psi[j][::-1]`, times -sqrt(scale)). `IncrementalFrames` builds the same filters from the same table
and applies them by FFT to only the samples a new frame needs (its own, widened by the band's half-support), so
each new frame costs one short convolution per band (a real FFT of the samples, two real inverse FFTs for the
filter's real and imaginary parts), not a transform of the whole recording. The results equal
the offline frames to float32 rounding (the two use FFTs of different lengths).

Samples are held in a sliding buffer of the last 2 * reach + (a step) samples (reach: `wavelet_pad_samples`),
so the memory does not grow with the session. Like the offline transform, the signal is zero before its first
sample and (after `finish`) after its last, so frame k of a stream equals frame k of `log_power_frames` on the
whole recording. Frame k (samples [k A, (k + 1) A)) is ready once sample (k + 1) A + reach - 1 has arrived: a
decode of the window ending at sample e comes `reach` samples (~2.8 s at f_min 2 Hz) after e.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pywt
import scipy.fft as sfft

from .wavelets import MORLET_NAME, _precision_for, morlet_scales, wavelet_pad_samples


@dataclass(frozen=True)
class BandFilter:
    """One band's FIR filter: coefficient at sample n = sum_j x[j] taps[n + lead - j] (taps: (L + 1,)
    complex64, lead: samples the filter reaches after n; it reaches len(taps) - 1 - lead before)."""

    taps: np.ndarray
    lead: int


def band_filters(freqs: np.ndarray, fs: float) -> list[BandFilter]:
    """The FIR filters PyWavelets' cwt(method='fft') applies at the bands `freqs` (Hz) for sample rate fs (Hz),
    with the wavelet table precision of the offline transform (`wavelets._precision_for`)."""
    scales = morlet_scales(freqs, fs)
    int_psi, x = pywt.integrate_wavelet(pywt.ContinuousWavelet(MORLET_NAME), precision=_precision_for(scales))
    int_psi = np.asarray(np.conj(int_psi), dtype=np.complex64)
    x = np.asarray(x, dtype=np.float32)
    out = []
    for scale in scales:
        step = x[1] - x[0]
        j = (np.arange(scale * (x[-1] - x[0]) + 1) / (scale * step)).astype(int)
        g = int_psi[j[j < int_psi.size]][::-1]
        taps = (-np.sqrt(scale) * np.diff(np.concatenate([[0], g, [0]]))).astype(np.complex64)
        out.append(BandFilter(taps=taps, lead=int(np.floor((g.size - 2) / 2.0)) + 1))
    return out


class IncrementalFrames:
    """Log wavelet power frames (natural log, float32, (k, F, C)) of a stream of (n, C) LFP chunks (uV).

    average_samples (A): samples averaged into a frame; car: subtract the across-channel mean per sample
    first; group_frames: frames computed together (one SLAM step's worth: hop / A), so that the numbers do not
    depend on how the samples were chunked. `push` returns the frames completed by a chunk, `finish` the ones
    that the zero padding after the last sample completes. `next_frame` is the index of the next frame to come.
    """

    def __init__(self, fs: float, freqs: np.ndarray, n_channels: int, average_samples: int, car: bool = False,
                 group_frames: int = 1) -> None:
        self.fs = float(fs)
        self.freqs = np.asarray(freqs, dtype=np.float64)
        self.n_channels = int(n_channels)
        self.average = int(average_samples)
        self.car = bool(car)
        self.group = max(1, int(group_frames))
        self.reach = wavelet_pad_samples(self.freqs, self.fs)
        self.filters = band_filters(self.freqs, self.fs)
        if max(len(f.taps) - 1 - f.lead for f in self.filters) > self.reach or max(f.lead for f in self.filters) > self.reach:
            raise AssertionError("a band filter reaches beyond the offline transform's padding")
        self._spectra: dict[int, list[tuple[int, np.ndarray, np.ndarray]]] = {}
        self._buf = np.zeros((2 * self.reach + 4 * self.group * self.average + 1024, self.n_channels), dtype=np.float32)
        self._base = -self.reach  # global index of _buf[0]; the signal is zero before sample 0
        self._filled = self.reach
        self.next_frame = 0
        self.samples = 0
        self._finished = False

    @property
    def buffer_bytes(self) -> int:
        """Bytes held for samples and filter spectra (bounded: does not grow with the stream)."""
        return self._buf.nbytes + sum(r.nbytes + i.nbytes for v in self._spectra.values() for _, r, i in v)

    def push(self, samples: np.ndarray) -> np.ndarray:
        """Add (n, C) samples; returns the (k, F, C) float32 log power of the k >= 0 frames now complete."""
        if self._finished:
            raise RuntimeError("push after finish")
        x = np.asarray(samples, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.n_channels:
            raise ValueError(f"chunk must be (samples, {self.n_channels}) channels, got shape {x.shape}")
        if self.car:
            x = x - x.mean(axis=1, keepdims=True)
        self._append(x)
        self.samples += len(x)
        return self._ready(self.samples)

    def finish(self) -> np.ndarray:
        """The frames left once the stream has ended (the signal is zero after its last sample); trailing
        samples that fill no whole frame are dropped, as offline."""
        if self._finished:
            return np.zeros((0, len(self.freqs), self.n_channels), dtype=np.float32)
        self._append(np.zeros((self.reach, self.n_channels), dtype=np.float32))
        self._finished = True
        return self._ready(self.samples)

    def _append(self, x: np.ndarray) -> None:
        keep_from = self.next_frame * self.average - self.reach - self._base  # rows still needed
        if self._filled + len(x) > len(self._buf):
            self._buf[: self._filled - keep_from] = self._buf[keep_from : self._filled]
            self._filled -= keep_from
            self._base += keep_from
            if self._filled + len(x) > len(self._buf):
                grown = np.zeros((self._filled + len(x), self.n_channels), dtype=np.float32)
                grown[: self._filled] = self._buf[: self._filled]
                self._buf = grown
        self._buf[self._filled : self._filled + len(x)] = x
        self._filled += len(x)

    def _ready(self, samples: int) -> np.ndarray:
        """Compute, a group at a time, every frame whose samples and reach are in the buffer (frames end at or
        before `samples`); after `finish`, the last group may be shorter."""
        have = self._base + self._filled
        last = min(samples // self.average, (have - self.reach) // self.average)  # exclusive
        out = []
        while self.next_frame < last:
            stop = self.next_frame + self.group
            if stop > last:
                if not self._finished:
                    break
                stop = last
            out.append(self._frames(self.next_frame, stop))
            self.next_frame = stop
        if not out:
            return np.zeros((0, len(self.freqs), self.n_channels), dtype=np.float32)
        return np.concatenate(out)

    def _band_spectra(self, m: int) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """Per band, the FFT length and the real FFTs of the filter's real and imaginary parts, for outputs of
        m consecutive samples (the signal is real: a real FFT of it, two real inverse FFTs per band)."""
        if m not in self._spectra:
            if len(self._spectra) > 4:
                self._spectra.clear()
            entries = []
            for f in self.filters:
                size = sfft.next_fast_len(m + len(f.taps) - 1, real=True)
                entries.append((size, sfft.rfft(f.taps.real, size), sfft.rfft(f.taps.imag, size)))
            self._spectra[m] = entries
        return self._spectra[m]

    def _frames(self, k0: int, k1: int) -> np.ndarray:
        """(k1 - k0, F, C) float32 log power of frames [k0, k1) from the buffer."""
        a = k0 * self.average
        m = (k1 - k0) * self.average
        power = np.empty((len(self.filters), self.n_channels, m), dtype=np.float32)
        for b, (f, (size, real, imag)) in enumerate(zip(self.filters, self._band_spectra(m))):
            span = len(f.taps) - 1
            lo = a + f.lead - span - self._base
            spectrum = sfft.rfft(self._buf[lo : lo + m + span].T, size, axis=-1)  # (C, size // 2 + 1)
            re = sfft.irfft(spectrum * real, size, axis=-1)[:, span : span + m]
            im = sfft.irfft(spectrum * imag, size, axis=-1)[:, span : span + m]
            power[b] = re * re + im * im
        frames = power.reshape(len(self.filters), self.n_channels, k1 - k0, self.average).mean(axis=-1)
        tiny = np.finfo(np.float32).tiny
        return np.log(np.maximum(frames.transpose(2, 0, 1), tiny))
