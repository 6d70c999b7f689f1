"""Online mode (issue 27): incremental wavelet frames, the recursive front end, the per-step back end, and
`brainslam-ti stream` against `map`'s online pose on the same file and model."""

from dataclasses import replace

import numpy as np
import pytest

from brainslam_ti.features.incremental import IncrementalFrames
from brainslam_ti.features.wavelets import band_frequencies, log_power_frames
from brainslam_ti.slam.config import PRESETS
from brainslam_ti.slam.front_end import front_end
from brainslam_ti.slam.online import OnlineFrontEnd
from brainslam_ti.slam.synthetic import figure8_walk, noisy_decodes


def _lfp(n: int, channels: int, fs: float, seed: int = 0) -> np.ndarray:
    """White noise plus an 8 Hz rhythm on channel 0 whose amplitude swings (uV), float32."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / fs
    x = 50.0 * rng.standard_normal((n, channels))
    x[:, 0] += 100.0 * (1.0 + np.sin(2 * np.pi * t / 7.0)) * np.sin(2 * np.pi * 8.0 * t)
    return x.astype(np.float32)


@pytest.mark.parametrize("fs, average, channels, car", [(500.0, 25, 3, False), (2000.0, 250, 4, True)])
def test_incremental_frames_equal_the_offline_transform_whatever_the_chunking(fs, average, channels, car):
    n = int(30 * fs) + 7  # a trailing partial frame, dropped by both
    x = _lfp(n, channels, fs)
    freqs = band_frequencies(fs)
    offline = np.concatenate([b for _, b in log_power_frames(x, fs, freqs, average, car=car)])
    rng = np.random.default_rng(1)
    inc = IncrementalFrames(fs, freqs, channels, average, car=car)
    parts, start, held = [], 0, []
    while start < n:
        size = int(rng.integers(1, 3 * average))  # chunks that do not line up with frames
        parts.append(inc.push(x[start : start + size]))
        start += size
        held.append(inc.buffer_bytes)
    parts.append(inc.finish())
    online = np.concatenate(parts)
    assert online.shape == offline.shape == (n // average, len(freqs), channels)
    # float32 rounding of two FFT lengths: log power agrees to ~1e-5 (natural log units, i.e. 1e-5 relative)
    np.testing.assert_allclose(online, offline, rtol=0, atol=1e-4)
    assert np.mean(online.astype(np.float16) == offline.astype(np.float16)) > 0.999
    assert max(held) == held[len(held) // 4]  # the buffer stops growing once full


def test_incremental_frames_reject_a_chunk_of_the_wrong_width():
    inc = IncrementalFrames(500.0, band_frequencies(500.0), 3, 25)
    with pytest.raises(ValueError, match="3"):
        inc.push(np.zeros((10, 2), dtype=np.float32))


@pytest.mark.parametrize("mode", [*PRESETS, "median_and_calibration"])
def test_online_front_end_equals_the_vectorised_one(mode):
    cfg = PRESETS.get(mode) or replace(PRESETS["full"], match_median=4, speed_calibration_s=2.0)
    t, xy, direction, speed = figure8_walk(2, rate_hz=8.0)
    dec = noisy_decodes(t, xy, direction, speed, position_sd_m=0.2)
    ref = front_end(dec, cfg)
    online = OnlineFrontEnd(cfg, step_s=0.125)
    got = np.array([[s.vtrans, s.heading, s.x, s.y, s.odometry_gain] for s in
                    (online.step(*v) for v in zip(dec.t, dec.x, dec.y, dec.speed, dec.direction))])
    want = np.column_stack([ref.vtrans, ref.heading, ref.x, ref.y, ref.odometry_gain])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
