"""Features: labels from a hand-made track, windows, train/test split, training-only statistics, cache."""

import numpy as np
import pytest
import spans

from brainslam_ti.features.compute import (
    FeatureConfig,
    FeatureError,
    build_features,
    compute_features,
    file_hash,
    label_source_digest,
    tracking_labels,
    window_ends,
)
from brainslam_ti.recording.maze import Maze
from brainslam_ti.recording.session import Session, Tracking
from brainslam_ti.features.wavelets import band_frequencies, morlet_power

FS = 500.0
SMALL_MINDMAP = FeatureConfig.mindmap(average_samples=25, hop_samples=25, window_frames=8)


#: frames are stored as float16: a power that differs in its last float32 bits (other FFT rounding, another CPU's SIMD
#: path) may round to a neighbouring float16, so equality of stored frames holds to two float16 steps.
F16_RTOL = 2 * float(np.finfo(np.float16).eps)

def _stem_track(rng, duration=20.0, fps=25.0, speed=0.08):
    """LED track up the figure-8's central stem (x = 0.65 m) at constant speed, with sideways head sway."""
    t = np.arange(0.0, duration, 1.0 / fps)
    y = 0.1 + speed * t
    xy = np.column_stack([0.65 + 0.03 * np.sin(2 * np.pi * 1.3 * t) + 0.005 * rng.standard_normal(len(t)), y])
    return t, xy


def test_labels_from_a_hand_made_track_with_dropouts():
    rng = np.random.default_rng(0)
    t, xy = _stem_track(rng)
    short = (t >= 5.0) & (t < 5.3)  # 0.3 s dropout: interpolated
    long = (t >= 10.0) & (t < 12.0)  # 2 s dropout: invalid
    xy[short | long] = np.nan
    cfg = FeatureConfig(max_gap_s=0.5, label_smoothing_s=0.1)
    times = np.arange(1.0, 19.0, 0.125)
    lab = tracking_labels(Tracking(t, xy), Maze.default(), times, cfg)
    in_long = (times > 9.95) & (times < 12.05)
    assert not lab.valid[in_long].any()
    assert np.isnan(lab.x[in_long]).all()
    ok = lab.valid
    assert ok[(times > 5.0) & (times < 5.3)].all()
    assert ok[(times > 9.7 - 4.0) & (times < 9.7) | (times > 12.3)].all()  # only the gap's edges are trimmed
    # projection removes the sideways sway: x sits on the stem; y follows the straight run
    np.testing.assert_allclose(lab.x[ok], 0.65, atol=1e-9)
    np.testing.assert_allclose(lab.y[ok], 0.1 + 0.08 * times[ok], atol=0.01)
    np.testing.assert_allclose(lab.speed[ok], 0.08, atol=0.01)
    np.testing.assert_allclose(lab.direction[ok], np.pi / 2, atol=np.radians(3))


def test_labels_follow_a_turn_and_a_pause():
    """Stem base -> choice point (north), then west along the top arm, then a pause at the corner."""
    fps = 25.0
    t = np.arange(0.0, 30.0, 1.0 / fps)
    s = np.clip(0.2 * t, 0.0, 1.7 + 0.65)  # distance travelled, m; stops after 11.75 s
    xy = np.where((s <= 1.7)[:, None], np.column_stack([np.full_like(s, 0.65), s]), np.column_stack([0.65 - (s - 1.7), np.full_like(s, 1.7)]))
    lab = tracking_labels(Tracking(t, xy), Maze.default(), np.array([4.0, 10.0, 20.0]), FeatureConfig())
    np.testing.assert_allclose(lab.direction[:2], [np.pi / 2, np.pi], atol=1e-6)
    np.testing.assert_allclose(lab.speed, [0.2, 0.2, 0.0], atol=1e-6)
    np.testing.assert_allclose(np.column_stack([lab.x, lab.y]), [[0.65, 0.8], [0.35, 1.7], [0.0, 1.7]], atol=1e-6)


def _session(rng, seconds=60.0, channels=3, test_gain=1.0):
    n = int(seconds * FS)
    lfp = rng.standard_normal((n, channels)) * np.array([1.0, 2.0, 5.0])[:channels]
    lfp[int(0.8 * n) :] *= test_gain
    t, xy = _stem_track(np.random.default_rng(7), duration=seconds, speed=1.5 / seconds)
    return Session(lfp=lfp.astype(np.float32), fs=FS, tracking=Tracking(t, xy), maze=Maze.default())


@pytest.mark.parametrize("cfg", [FeatureConfig.paper(), SMALL_MINDMAP], ids=["paper", "mindmap"])
def test_windows_hold_the_power_of_the_samples_before_their_end(cfg):
    session = _session(np.random.default_rng(1))
    feats = build_features(session, cfg, progress=False)
    freqs = band_frequencies(FS, cfg.f_min_hz)
    power = morlet_power(session.lfp, FS, freqs)
    frames = np.log(power[: len(power) // cfg.average_samples * cfg.average_samples].reshape(-1, cfg.average_samples, *power.shape[1:]).mean(axis=1))
    np.testing.assert_array_equal(np.diff(feats.end_sample), cfg.hop_samples)
    for i in (0, len(feats) // 2, len(feats) - 1):
        end_frame = feats.end_sample[i] // cfg.average_samples
        want = frames[end_frame - cfg.window_frames : end_frame]
        got = feats.windows(np.array([i]), normalise=False)[0]
        np.testing.assert_allclose(got, want, atol=0.02)
        assert feats.t[i] == pytest.approx((feats.end_sample[i] - 1) / FS)
    norm = feats.windows(np.array([3]))
    np.testing.assert_allclose(norm, (feats.windows(np.array([3]), normalise=False) - feats.median) / feats.mad, rtol=1e-6)


@pytest.mark.parametrize("cfg", [FeatureConfig.paper(), FeatureConfig.mindmap()], ids=["paper", "mindmap"])
def test_no_test_window_shares_lfp_with_a_training_window(cfg):
    """Spans (window start - reach .. end + reach) of training and test windows are disjoint, the split wastes
    at most a hop on either side, and test features do not change when the LFP before the split does."""
    seconds = 200.0  # 200 s at 500 Hz: room for 32-s mindmap windows in the test part
    a = _session(np.random.default_rng(9), seconds=seconds)
    feats = build_features(a, cfg, progress=False)
    train, test = spans.lfp_spans(feats, feats.train_idx), spans.lfp_spans(feats, feats.test_idx)
    assert spans.overlapping_pairs(train, test) == 0
    split = int(round(cfg.train_fraction * seconds * FS))
    assert feats.split_time == pytest.approx(split / FS)
    reach = spans.wavelet_reach(feats.freqs, FS)
    assert train[1].max() <= split < train[1].max() + cfg.hop_samples + 2
    assert test[0].min() >= split > test[0].min() - cfg.hop_samples - 2
    gap = feats.test_idx[0] - feats.train_idx[-1]
    assert gap <= np.ceil((cfg.window_samples + 2 * reach) / cfg.hop_samples) + 2
    np.testing.assert_array_equal(feats.train_idx, np.arange(len(feats.train_idx)))
    np.testing.assert_array_equal(feats.test_idx, np.arange(feats.test_idx[0], len(feats)))
    b = _session(np.random.default_rng(9), seconds=seconds)
    b.lfp[:split] = np.random.default_rng(10).standard_normal((split, b.n_channels)).astype(np.float32)
    other = build_features(b, cfg, progress=False)
    np.testing.assert_allclose(other.windows(other.test_idx, normalise=False), feats.windows(feats.test_idx, normalise=False),
                               rtol=F16_RTOL, atol=1e-2)


def test_statistics_come_from_training_windows_only():
    """Sessions identical before the split but wildly different after it give the same statistics and training
    windows (up to float32 FFT rounding); the statistics equal NumPy's median / MAD of the training frames."""
    a = build_features(_session(np.random.default_rng(3)), SMALL_MINDMAP, progress=False)
    b = build_features(_session(np.random.default_rng(3), test_gain=50.0), SMALL_MINDMAP, progress=False)
    np.testing.assert_allclose(a.median, b.median, atol=1e-3)
    np.testing.assert_allclose(a.mad, b.mad, atol=1e-3)
    np.testing.assert_allclose(a.windows(a.train_idx), b.windows(b.train_idx), rtol=F16_RTOL, atol=1e-2)
    assert np.mean(b.windows(b.test_idx[-5:])) > np.mean(a.windows(a.test_idx[-5:])) + 2.0
    rows = np.unique(a.window_start[a.train_idx][:, None] + np.arange(SMALL_MINDMAP.window_frames))
    x = a.frames[rows].astype(np.float32)
    med = np.median(x, axis=0)
    np.testing.assert_allclose(a.median, med, rtol=1e-6)
    np.testing.assert_allclose(a.mad, np.median(np.abs(x - med), axis=0), rtol=1e-6)


def test_window_ends_and_bad_configs():
    cfg = FeatureConfig.mindmap()
    ends = window_ends(20_000 + 10, cfg)
    np.testing.assert_array_equal(ends, [16_000 + 250 * k for k in range(17)])
    assert window_ends(1000, FeatureConfig.paper())[0] == 64
    with pytest.raises(FeatureError, match="multiple"):
        FeatureConfig(average_samples=250, hop_samples=300)
    with pytest.raises(FeatureError, match="unknown feature preset"):
        FeatureConfig.preset("nope")
    with pytest.raises(FeatureError, match="too short"):
        build_features(_session(np.random.default_rng(0), seconds=0.5), FeatureConfig.mindmap(), progress=False)


def test_cache_is_reused_and_keyed_by_file_and_config(tmp_path):
    path = tmp_path / "s.h5"
    _session(np.random.default_rng(4), seconds=30.0).save(path)
    first = compute_features(path, SMALL_MINDMAP, progress=False)
    caches = sorted(tmp_path.glob("s.h5.features-*.h5"))
    assert len(caches) == 1 and first.session_hash == file_hash(path)
    stamp = caches[0].stat().st_mtime_ns
    with Session.load(path) as opened:
        again = compute_features(opened, SMALL_MINDMAP, progress=False)
    assert caches[0].stat().st_mtime_ns == stamp
    np.testing.assert_array_equal(again.frames, first.frames)
    np.testing.assert_array_equal(again.labels.y, first.labels.y)
    np.testing.assert_array_equal(again.median, first.median)
    assert again.config == first.config
    compute_features(path, FeatureConfig.mindmap(average_samples=25, hop_samples=50, window_frames=8), progress=False)
    assert len(list(tmp_path.glob("s.h5.features-*.h5"))) == 2
    _session(np.random.default_rng(5), seconds=30.0).save(path)
    fresh = compute_features(path, SMALL_MINDMAP, progress=False)
    assert not np.array_equal(fresh.frames, first.frames)
    assert len(list(tmp_path.glob("s.h5.features-*.h5"))) == 3


def test_cache_key_sees_labels_scaled_on_load():
    base = _session(np.random.default_rng(6), seconds=2.0)
    n = base.n_samples
    pos = np.column_stack([np.full(n, 0.65), np.linspace(0.1, 0.2, n)])
    with_pos = Session(lfp=base.lfp, fs=FS, pos=pos)
    assert label_source_digest(with_pos) == label_source_digest(Session(lfp=base.lfp, fs=FS, pos=pos.copy()))
    assert label_source_digest(with_pos) != label_source_digest(Session(lfp=base.lfp, fs=FS, pos=2 * pos))
    assert label_source_digest(with_pos) != label_source_digest(Session(lfp=base.lfp, fs=2 * FS, pos=pos))


def test_session_path_names_the_loaded_file_and_keys_the_cache(tmp_path):
    built = _session(np.random.default_rng(8), seconds=20.0)
    assert built.path is None
    path = tmp_path / "p.h5"
    built.save(path)
    with Session.load(path) as opened:
        assert opened.path == path
        compute_features(opened, SMALL_MINDMAP, progress=False)
    assert opened.path == path  # still known after close
    assert len(list(tmp_path.glob("p.h5.features-*.h5"))) == 1
    compute_features(built, SMALL_MINDMAP, progress=False)  # in memory: nothing to cache next to
    assert len(list(tmp_path.glob("p.h5.features-*.h5"))) == 1
