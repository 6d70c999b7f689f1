"""Theta-speed scatter and electrode faults (synth.lfp, synth.electrode), each measured from the saved file."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.signal import butter, hilbert, sosfiltfilt

from brainslam_ti.recording.session import Session
from synth.electrode import CHEWING, CLIPPED, DROPOUT, MOVEMENT, ElectrodeConfig
from synth.generate import GeneratorConfig, write_session
from synth.lfp import LfpConfig

BASE = GeneratorConfig(minutes=3.0, seed=1, tetrodes={"hpc": 2, "pfc": 1, "pc": 1}, chunk_s=20.0)
RANGE_UV = ElectrodeConfig().input_range_uv


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("realism")
    return {k: write_session(replace(BASE, realism=float(k)), d / f"r{k}.h5", progress=False)
            for k in (0, 1, 2)}


def _load(path):
    with Session.load(path) as s:
        truth = {key: np.asarray(v) for key, v in s.truth.items()}
        return np.asarray(s.lfp, dtype=np.float64), s.fs, truth


def _band(x, lo, hi, fs):
    return sosfiltfilt(butter(3, [lo, hi], btype="bandpass", fs=fs, output="sos"), x, axis=0)


def _runs(mask):
    """(start, stop) of every run of True in a 1-D mask."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)


def test_realism_zero_has_no_faults_and_no_flags(files):
    lfp, fs, truth = _load(files[0])
    assert not any(k.startswith(("electrode_", "impedance_", "artefact_", "dropout_")) for k in truth)
    assert np.abs(lfp).max() < RANGE_UV
    flat = np.diff(lfp, axis=0) == 0
    assert max((b - a).max(initial=0) for a, b in (_runs(flat[:, c]) for c in range(lfp.shape[1]))) < 0.01 * fs


def _theta_speed_r(path):
    """r(speed, theta frequency), the s.d. of log theta power about its linear fit on speed and the s.d. of theta
    frequency (Hz) about its linear fit on speed, over 1-s running windows free of artefacts."""
    lfp, fs, truth = _load(path)
    flags = truth.get("electrode_flags", np.zeros(lfp.shape, np.uint8))[:, 0]
    z = hilbert(_band(lfp[:, 0], 5, 11, fs))
    phase = np.unwrap(np.angle(z))
    w = int(fs)
    m = len(phase) // w
    freq = (phase[w - 1 :: w][:m] - phase[::w][:m]) / (2 * np.pi * (w - 1) / fs)
    power = np.log((np.abs(z[: m * w]) ** 2).reshape(m, w).mean(1))
    v = truth["speed"][: m * w].reshape(m, w)
    ok = (v.min(1) > 0.05) & (flags[: m * w].reshape(m, w).max(1) == 0)
    assert ok.sum() > 40
    speed = v.mean(1)[ok]
    residual = power[ok] - np.polyval(np.polyfit(speed, power[ok], 1), speed)
    scatter = freq[ok] - np.polyval(np.polyfit(speed, freq[ok], 1), speed)
    return np.corrcoef(speed, freq[ok])[0, 1], residual.std(), scatter.std()


def test_theta_speed_relation_scatters_with_realism(files):
    r = {k: _theta_speed_r(p) for k, p in files.items()}
    assert r[0][0] > 0.8  # realism 0: frequency almost a function of speed
    # the frequency scatters about its speed relation (measured 0.17, 0.37, 0.61 Hz); r itself also depends on the
    # spread of running speeds, which is R042's at realism >= 1 (synth.calibration: twice the s.d. of realism 0), so
    # r stays high at realism 1 (measured 0.91, 0.87, 0.68)
    assert r[1][2] > 1.8 * r[0][2] and r[2][2] > 1.4 * r[1][2]
    assert 0.1 < r[2][0] < r[1][0]  # positive, and looser at realism 2
    # power scatters about its speed relation (its slow 20-s wander needs realism 2 to stand out of the
    # amplitude jitter in 3 minutes)
    assert r[2][1] > r[0][1] + 0.2 and r[2][1] > r[1][1]


def _theta_rms_log_ratio(lfp, fs, good, a, b):
    """log(theta-band RMS of channel 0 / channel 1) over samples a:b where `good`."""
    theta = _band(lfp[:, :2], 6, 10, fs)[a:b]
    sel = good[a:b]
    rms = np.sqrt(np.mean(theta[sel] ** 2, axis=0))
    return np.log(rms[0] / rms[1])


def _gain_drift(path):
    """Measured change (last minute vs first) of log(theta RMS ch0 / ch1) while running and clean, and the
    change the Truth gain table predicts (0 without one)."""
    lfp, fs, truth = _load(path)
    flags = truth.get("electrode_flags", np.zeros(lfp.shape, np.uint8))
    good = (flags[:, :2] == 0).all(1) & (truth["speed"] > 0.1)
    minute, n = int(60 * fs), len(lfp)
    measured = _theta_rms_log_ratio(lfp, fs, good, n - minute, n) - _theta_rms_log_ratio(lfp, fs, good, 0, minute)
    if "electrode_gain" not in truth:
        return measured, 0.0
    t, g = truth["electrode_gain_t_s"], truth["electrode_gain"]
    first, last = g[t < 60].mean(0), g[(t >= n / fs - 60) & (t <= n / fs)].mean(0)
    return measured, np.log(last[0] / last[1]) - np.log(first[0] / first[1])


def test_gain_drift_changes_channel_rms_as_the_gain_table_says(files, tmp_path):
    strong = write_session(replace(BASE, realism=1.0, electrode=ElectrodeConfig(gain_drift_sd=0.3)),
                           tmp_path / "drift.h5", progress=False)
    measured, expected = _gain_drift(strong)
    assert abs(expected) > 0.1 and abs(measured - expected) < 0.03 + 0.1 * abs(expected)
    drift = {k: _gain_drift(p) for k, p in files.items()}
    assert abs(drift[0][0]) < 0.02  # fixed gains: the theta ratio of two channels is stable
    assert abs(drift[0][0]) < abs(drift[1][0]) < abs(drift[2][0])  # defaults: realism 2 drifts more than 1
    for k in (1, 2):
        assert abs(drift[k][0] - drift[k][1]) < 0.03 + 0.1 * abs(drift[k][1])


def test_artefacts_are_broadband_shared_and_cover_a_few_percent(files):
    fraction = {}
    for k in (1, 2):
        lfp, fs, truth = _load(files[k])
        flags = truth["electrode_flags"]
        art = (flags & (CHEWING | MOVEMENT)) > 0
        assert (art == art[:, :1]).all()  # shared by every channel
        fraction[k] = art[:, 0].mean()
        high = _band(lfp, 300, 450, fs) ** 2  # above the ripple band: only spikes, hum and noise otherwise
        clean = ~art[:, 0] & ((flags & (CLIPPED | DROPOUT)) == 0).all(1)
        assert (high[art[:, 0]].mean(0) > 20 * high[clean].mean(0)).all()
        speed = truth["speed"]
        assert np.median(speed[(flags[:, 0] & CHEWING) > 0]) < 0.05  # chewing at rest
        assert np.median(speed[(flags[:, 0] & MOVEMENT) > 0]) > 0.05  # movement artefacts while running
    assert 0.005 < fraction[1] < 0.06 and fraction[2] > fraction[1]


def test_clipping_caps_samples_at_the_input_range(files):
    clipped = {}
    for k in (1, 2):
        lfp, _, truth = _load(files[k])
        flags = truth["electrode_flags"]
        assert np.abs(lfp).max() <= RANGE_UV
        hit = (flags & CLIPPED) > 0
        np.testing.assert_array_equal(np.abs(lfp[hit]), RANGE_UV)
        assert np.all(np.abs(lfp[~hit]) < RANGE_UV)
        clipped[k] = hit.mean()
    assert 0 < clipped[1] < clipped[2] < 0.05


def test_dropouts_are_flat_zero_and_tens_to_hundreds_of_ms(files):
    counts = {}
    for k in (1, 2):
        lfp, fs, truth = _load(files[k])
        drop = (truth["electrode_flags"] & DROPOUT) > 0
        clip = (truth["electrode_flags"] & CLIPPED) > 0
        counts[k] = 0
        for c in range(lfp.shape[1]):
            for a, b in zip(*_runs(drop[:, c])):
                assert np.all(lfp[a:b, c] == 0)
                assert 0.02 * fs - 1 <= b - a <= 0.6 * fs  # one dropout, or two that overlap
                counts[k] += 1
            flat = np.concatenate([[False], np.diff(lfp[:, c]) == 0])
            long_flat = np.zeros(len(flat), bool)
            for a, b in zip(*_runs(flat)):
                if b - a >= 0.01 * fs:
                    long_flat[a - 1 : b] = True
            # every flat stretch is a flagged dropout or a run of clipped samples
            np.testing.assert_array_equal(long_flat & ~drop[:, c] & ~clip[:, c], False)
    # Poisson counts of dropout_rate_per_min x realism per channel (overlapping ones merge): within 3 s.d.
    for k, count in counts.items():
        expected = ElectrodeConfig().dropout_rate_per_min * k * BASE.minutes * sum(BASE.tetrodes.values())
        assert 0 < count and abs(count - expected) < 3 * np.sqrt(expected)  # measured 9 of 6 and 8 of 12


def test_realism_scales_the_knobs_and_bad_knobs_are_refused():
    e, lfp = ElectrodeConfig(), LfpConfig()
    assert not e.with_realism(0).active and e.with_realism(2).chewing_fraction == 2 * e.chewing_fraction
    assert e.with_realism(2).input_range_uv == e.input_range_uv
    assert not lfp.with_realism(0).theta_scatter
    assert lfp.with_realism(2).theta_slope_log_sd == 2 * lfp.theta_slope_log_sd
    with pytest.raises(ValueError, match="dropout_rate_per_min"):
        ElectrodeConfig(dropout_rate_per_min=-1.0)
    with pytest.raises(ValueError, match="chewing_duration_s"):
        ElectrodeConfig(chewing_duration_s=(2.0, 1.0))
    with pytest.raises(ValueError, match="theta_power_log_sd"):
        LfpConfig(theta_power_log_sd=-0.1)


def test_faults_do_not_depend_on_the_chunking(tmp_path):
    """Gain, artefact and dropout timing are drawn up front, so chunk boundaries leave no seam in them."""
    out = {}
    for chunk_s in (15.0, 25.0):
        path = write_session(replace(BASE, minutes=1.0, realism=2.0, chunk_s=chunk_s), tmp_path / f"c{chunk_s}.h5",
                             progress=False)
        _, _, truth = _load(path)
        out[chunk_s] = truth
    a, b = out[15.0], out[25.0]
    np.testing.assert_array_equal(a["electrode_gain"], b["electrode_gain"])
    keep = CHEWING | MOVEMENT | DROPOUT
    np.testing.assert_array_equal(a["electrode_flags"] & keep, b["electrode_flags"] & keep)
    assert (a["electrode_flags"] & keep).any()
