"""Session file: round trip, the BrainSLAM authors' layout, validation errors, atomic writes."""

import json

import h5py
import numpy as np
import pytest

from brainslam_ti.recording.maze import Maze
from brainslam_ti.recording.session import Session, SessionError, Tracking


def make_session(n=4000, c=4, fs=2000.0, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / fs
    pos = np.c_[np.full(n, 0.65), np.linspace(0, 1.7, n)]
    frames = np.arange(0, n / fs, 0.04)
    xy = np.c_[np.full(len(frames), 0.66), np.linspace(0, 1.7, len(frames))]
    xy[5] = np.nan
    return Session(
        lfp=rng.normal(0, 50, (n, c)).astype(np.float32),
        fs=fs,
        channel_names=[f"tt{i}" for i in range(c)],
        regions=["hpc", "hpc", "pfc", "pc"][:c],
        timestamps=t,
        pos=pos,
        speed=np.full(n, 0.3),
        direction=np.full(n, np.pi / 2),
        direction_delta=np.zeros(n),
        head_direction=np.full(n, np.pi / 2),
        tracking=Tracking(t=frames, xy=xy),
        maze=Maze.default(),
        truth={"pos": pos, "speed": np.full(n, 0.3, np.float32), "epoch": np.ones(n, np.int8), "place_centres": rng.uniform(0, 7.7, 12)},
        attrs={"generator_version": "0.1.0", "seed": 3, "params": {"difficulty": "realistic", "minutes": 0.1}},
    )


def test_round_trip_bit_identical(tmp_path):
    s = make_session()
    path = s.save(tmp_path / "s.h5")
    with Session.load(path) as r:
        assert r.fs == s.fs and r.channel_names == s.channel_names and r.regions == s.regions
        assert np.array_equal(r.lfp[()], s.lfp) and r.lfp.dtype == np.float32
        for name in ("timestamps", "pos", "speed", "direction", "direction_delta", "head_direction"):
            assert np.array_equal(np.asarray(getattr(r, name)), getattr(s, name)), name
        assert np.array_equal(r.tracking.t, s.tracking.t)
        assert np.array_equal(r.tracking.xy, s.tracking.xy, equal_nan=True)
        assert r.tracking.dropout_fraction == pytest.approx(1 / len(s.tracking.t))
        assert r.maze == s.maze
        assert set(r.truth) == set(s.truth)
        for key in s.truth:
            assert np.array_equal(r.truth[key][()], s.truth[key])
        assert r.attrs == s.attrs
        assert r.missing == []
        assert isinstance(r.lfp, h5py.Dataset)  # lazy, not copied


def test_authors_layout_loads(tmp_path):
    path = tmp_path / "authors.h5"
    n = 3000
    with h5py.File(path, "w") as f:
        f["Data/LFP"] = np.zeros((n, 16), np.float32)
        f["Data/Pos"] = np.c_[np.arange(n), np.arange(n)].astype(np.float64)  # camera pixels
        f["Data/Speed"] = np.full(n, 100.0)  # px/s
        f["Data/Timestamps"] = np.arange(n) / 2048.0
    with Session.load(path, metres_per_unit=0.0029) as s:
        assert s.fs == pytest.approx(2048.0)
        assert s.n_channels == 16 and len(s.regions) == 16
        np.testing.assert_allclose(s.pos[10], [0.029, 0.029])
        np.testing.assert_allclose(s.speed[0], 0.29)
        assert set(s.missing) == {"Data/Direction", "Data/DirectionDelta", "Data/Theta"}
        assert s.tracking is None and s.truth is None and s.maze is None


def test_sample_rate_from_option_or_error(tmp_path):
    path = tmp_path / "nofs.h5"
    with h5py.File(path, "w") as f:
        f["Data/LFP"] = np.zeros((100, 2), np.float32)
    with pytest.raises(SessionError, match="no sample rate.*--fs"):
        Session.load(path)
    with Session.load(path, fs=1000.0) as s:
        assert s.duration_s == pytest.approx(0.1)


def write_raw(path, **datasets):
    with h5py.File(path, "w") as f:
        f.attrs["fs"] = 1000.0
        for key, value in datasets.items():
            f[key] = value


@pytest.mark.parametrize(
    "datasets, message",
    [
        ({"Data/Pos": np.zeros((10, 2))}, "missing required key Data/LFP"),
        ({"Data/LFP": np.zeros(10, np.float32)}, r"2-D"),
        ({"Data/LFP": np.zeros((10, 2), np.float32), "Data/Speed": np.zeros(9)}, r"Data/Speed has shape \(9,\)"),
        ({"Data/LFP": np.zeros((10, 2), np.float32), "Data/Pos": np.zeros((10, 3))}, r"Data/Pos has shape \(10, 3\)"),
        ({"Data/LFP": np.zeros((10, 2), np.int16)}, "floating-point"),
        ({"Data/LFP": np.zeros((10, 2), np.float32), "Tracking/t": np.arange(3.0)}, "Tracking/xy is missing"),
        ({"Data/LFP": np.zeros((10, 2), np.float32), "Truth/speed": np.zeros(7)}, "Truth/speed has 7 rows"),
    ],
)
def test_validation_errors_name_the_key(tmp_path, datasets, message):
    path = tmp_path / "bad.h5"
    write_raw(path, **datasets)
    with pytest.raises(SessionError, match=message):
        Session.load(path)


def test_nan_in_lfp_is_rejected(tmp_path):
    lfp = np.zeros((100_000, 3), np.float32)
    lfp[70_001, 2] = np.nan
    path = tmp_path / "nan.h5"
    write_raw(path, **{"Data/LFP": lfp})
    with pytest.raises(SessionError, match="sample 70001, channel 2"):
        Session.load(path)
    with pytest.raises(SessionError, match="NaN"):
        Session(lfp=lfp, fs=1000.0)


def test_unknown_format_version(tmp_path):
    path = make_session().save(tmp_path / "s.h5")
    with h5py.File(path, "a") as f:
        f.attrs["format_version"] = 99
    with pytest.raises(SessionError, match="unknown format_version 99"):
        Session.load(path)


def test_bad_maze_attribute(tmp_path):
    path = make_session().save(tmp_path / "s.h5")
    with h5py.File(path, "a") as f:
        f.attrs["maze"] = json.dumps({"name": "x", "nodes": [[0, 0]], "edges": []})
    with pytest.raises(SessionError, match="'maze' is not a valid maze"):
        Session.load(path)
    plus = Maze("plus", np.array([[0, 0], [1, 0], [-1, 0], [0, 1]]), np.array([[0, 1], [0, 2], [0, 3]]))
    with Session.load(path, maze=plus) as s:  # an override replaces the attribute, broken or not
        assert s.maze == plus


def test_failed_write_leaves_old_file_intact(tmp_path):
    path = tmp_path / "s.h5"
    make_session(seed=1).save(path)
    before = path.read_bytes()

    class Exploding:
        """An LFP source that fails half way through the copy."""

        shape = (200_000, 4)
        dtype = np.dtype(np.float32)
        ndim = 2

        def __getitem__(self, sl):
            if sl.start >= 100_000:
                raise OSError("disk on fire")
            return np.zeros((min(sl.stop, 200_000) - sl.start, 4), np.float32)

    s = make_session()
    s.lfp = Exploding()
    s.timestamps = s.pos = s.speed = s.direction = s.direction_delta = s.head_direction = None
    s.truth = None
    with pytest.raises(OSError, match="disk on fire"):
        s.save(path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["s.h5"]


def test_mismatched_channel_metadata():
    with pytest.raises(SessionError, match="regions has 1 entries"):
        Session(lfp=np.zeros((10, 2), np.float32), fs=100.0, channel_names=["a", "b"], regions=["hpc"])


def test_streamed_writer_equals_save(tmp_path):
    s = make_session(n=10_000)
    s.save(tmp_path / "saved.h5")
    from brainslam_ti.recording.session import SessionWriter

    with SessionWriter(tmp_path / "streamed.h5", s.n_samples, s.fs, s.channel_names, s.regions, s.maze, s.attrs, s.tracking) as w:
        for start in range(0, s.n_samples, 3000):  # blocks in a scrambled order are fine
            stop = min(start + 3000, s.n_samples)
            w.write_rows(start, {"data/pos": s.pos[start:stop], "truth/speed": s.truth["speed"][start:stop]})
        for start in (9000, 0, 3000, 6000):
            w.write_lfp(start, s.lfp[start : start + 3000])
        w.write_rows(0, {"data/timestamps": s.timestamps, "data/speed": s.speed, "data/direction": s.direction,
                         "data/direction_delta": s.direction_delta, "data/head_direction": s.head_direction,
                         "truth/pos": s.truth["pos"], "truth/epoch": s.truth["epoch"]})
        w.finish({"place_centres": s.truth["place_centres"]})
    with Session.load(tmp_path / "saved.h5") as a, Session.load(tmp_path / "streamed.h5") as b:
        assert np.array_equal(a.lfp[()], b.lfp[()]) and a.attrs == b.attrs
        assert all(np.array_equal(a.truth[k][()], b.truth[k][()]) for k in a.truth) and set(a.truth) == set(b.truth)


def test_streamed_writer_refuses_incomplete_or_bad_blocks(tmp_path):
    from brainslam_ti.recording.session import SessionWriter

    target = tmp_path / "s.h5"
    with pytest.raises(SessionError, match="only 100 of 200 LFP rows"):
        with SessionWriter(target, 200, 100.0, ["a"], ["hpc"]) as w:
            w.write_lfp(0, np.zeros((100, 1)))
            w.finish()
    with pytest.raises(SessionError, match="outside"):
        with SessionWriter(target, 200, 100.0, ["a"], ["hpc"]) as w:
            w.write_lfp(150, np.zeros((100, 1)))
    with pytest.raises(SessionError, match="unknown per-sample data field"):
        with SessionWriter(target, 200, 100.0, ["a"], ["hpc"]) as w:
            w.write_rows(0, {"data/colour": np.zeros(200)})
    assert list(tmp_path.iterdir()) == []
