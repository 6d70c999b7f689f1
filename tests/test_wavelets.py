"""Morlet power: band grid, frequency selectivity, agreement with a direct convolution, chunking, CAR."""

import numpy as np
import pytest

from brainslam_ti.features.wavelets import (
    band_frequencies,
    chunk_bounds,
    log_power_frames,
    morlet_power,
    morlet_scales,
    wavelet_pad_samples,
)

FS = 1000.0


def test_half_octave_grid_at_2khz_is_deepinsights_18_bands():
    f = band_frequencies(2000.0)
    assert len(f) == 18
    assert f[-1] == pytest.approx(1000.0)
    assert f[0] == pytest.approx(1000.0 / 2**8.5)
    np.testing.assert_allclose(f[1:] / f[:-1], np.sqrt(2.0))
    g = band_frequencies(2000.0, f_min=4.0, f_max=400.0, bands_per_octave=1)
    np.testing.assert_allclose(g, 400.0 / 2.0 ** np.arange(7)[::-1])  # 6.25 .. 400 Hz


@pytest.mark.parametrize("kwargs", [{"f_min": 0.0}, {"f_max": 2000.0}, {"f_min": 50.0, "f_max": 20.0}, {"bands_per_octave": 0}])
def test_bad_band_grid_is_refused(kwargs):
    with pytest.raises(ValueError, match="band grid"):
        band_frequencies(2000.0, **kwargs)


@pytest.mark.parametrize("f0", [3.9, 7.8, 9.0, 40.0, 62.5, 100.0, 250.0])
def test_sinusoid_power_peaks_in_the_nearest_band(f0):
    freqs = band_frequencies(FS, 2.0)
    t = np.arange(int(8 * FS)) / FS
    x = np.cos(2 * np.pi * f0 * t + 0.4)[:, None]
    p = morlet_power(x, FS, freqs)[2000:-2000, :, 0].mean(axis=0)
    assert np.argmax(p) == np.argmin(np.abs(np.log(freqs / f0)))


def _direct_morlet_power(x: np.ndarray, scale: float) -> np.ndarray:
    """|W|^2 with W(t) = s^-1/2 sum_n x[n] conj(psi((n - t) / s)), psi(u) = exp(-u^2 / 2) exp(6iu) / sqrt(2 pi)."""
    half = int(np.ceil(8 * scale))
    u = -(np.arange(2 * half + 1) - half) / scale
    kernel = np.conj(np.exp(-(u**2) / 2) * np.exp(6j * u) / np.sqrt(2 * np.pi)) / np.sqrt(scale)
    return np.abs(np.convolve(x, kernel)[half : half + len(x)]) ** 2


def test_power_matches_a_direct_omega0_6_morlet_convolution():
    freqs = band_frequencies(FS, 2.0)
    x = np.random.default_rng(1).standard_normal((8000, 1)).astype(np.float32)
    p = morlet_power(x, FS, freqs)
    scales = morlet_scales(freqs, FS)
    mid = slice(3000, 5000)
    checked = 0
    for k in np.flatnonzero(scales >= 20):
        ref = _direct_morlet_power(x[:, 0].astype(np.float64), scales[k])[mid]
        got = p[mid, k, 0]
        assert got.mean() == pytest.approx(ref.mean(), rel=0.01)
        assert np.max(np.abs(got - ref)) < 0.03 * ref.max()
        checked += 1
    assert checked >= 8


def test_chunk_bounds_are_aligned_and_cover_whole_frames():
    b = chunk_bounds(1234, 300, align=50)
    assert b[0] == (0, 300)
    starts = np.array([s for s, _ in b])
    stops = np.array([e for _, e in b])
    assert np.all(starts % 50 == 0) and np.all(stops % 50 == 0)
    np.testing.assert_array_equal(starts[1:], stops[:-1])
    assert stops[-1] == 1200


@pytest.mark.parametrize("average", [1, 50])
def test_chunked_transform_equals_whole_signal_transform(average):
    freqs = band_frequencies(FS, 2.0)
    x = np.random.default_rng(2).standard_normal((30_000, 2)).astype(np.float32)
    power = morlet_power(x, FS, freqs)
    whole = power.reshape(-1, average, *power.shape[1:]).mean(axis=1)
    chunk = 5000
    assert chunk < 2 * wavelet_pad_samples(freqs, FS)
    frames = list(log_power_frames(x, FS, freqs, average_samples=average, chunk_samples=chunk))
    assert [k for k, _ in frames] == [s // average for s, _ in chunk_bounds(len(x), chunk, average)]
    got = np.exp(np.concatenate([f for _, f in frames]).astype(np.float64))
    assert got.shape == whole.shape
    scale = whole.mean(axis=0, keepdims=True)
    assert np.max(np.abs(got - whole) / scale) < 1e-3


def test_common_average_reference_subtracts_the_channel_mean():
    freqs = band_frequencies(FS, 8.0)
    rng = np.random.default_rng(3)
    common = rng.standard_normal((4000, 1))
    x = (rng.standard_normal((4000, 3)) + 5 * common).astype(np.float32)
    with_car = np.concatenate([f for _, f in log_power_frames(x, FS, freqs, 10, car=True)])
    manual = np.concatenate([f for _, f in log_power_frames(x - x.mean(axis=1, keepdims=True), FS, freqs, 10)])
    np.testing.assert_allclose(with_car, manual, atol=1e-4)
    plain = np.concatenate([f for _, f in log_power_frames(x, FS, freqs, 10)])
    assert np.mean(plain) > np.mean(with_car) + 1.0
