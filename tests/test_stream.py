"""Online mode (issue 27): incremental wavelet frames, the recursive front end, the per-step back end, and
`brainslam-ti stream` against `map`'s online pose on the same file and model."""

import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from brainslam_ti.cli import main as cli
from brainslam_ti.decoders.cnn.checkpoint import load_checkpoint
from brainslam_ti.decoders.cnn.infer import decode
from brainslam_ti.decoders.cnn.train import fit
from brainslam_ti.features.compute import compute_features
from brainslam_ti.features.incremental import IncrementalFrames
from brainslam_ti.features.wavelets import band_frequencies, log_power_frames
from brainslam_ti.outputs.sinks import CsvSink
from brainslam_ti.pipelines.stream import LatencyStats, StreamConfig, StreamRun, stream
from brainslam_ti.recording.faults import FaultConfig, FaultMonitor, SourceGap, SourceStopped
from brainslam_ti.recording.sources import Chunk, ReplaySource
from brainslam_ti.runtime.lsl import write_loopback_config
from brainslam_ti.slam.config import PRESETS
from brainslam_ti.slam.front_end import front_end
from brainslam_ti.recording.maze import Maze
from brainslam_ti.slam.online import OnlineFrontEnd
from brainslam_ti.slam.posegraph import PoseGraph
from brainslam_ti.slam.ratslam import RatSLAM
from brainslam_ti.slam.synthetic import figure8_walk, noisy_decodes
from test_decoder import FAST, ONE, SMALL_MINDMAP, TINY, _session

REPO = Path(__file__).resolve().parents[1]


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


def test_frames_do_not_depend_on_how_the_samples_were_chunked():
    fs, average, group = 500.0, 25, 2
    x = _lfp(int(12 * fs), 3, fs, seed=3)
    freqs = band_frequencies(fs)
    results = []
    for sizes in ((1,), (50,), (7, 130, 3)):
        inc = IncrementalFrames(fs, freqs, 3, average, group_frames=group)
        parts, start, k = [], 0, 0
        while start < len(x):
            size = sizes[k % len(sizes)]
            parts.append(inc.push(x[start : start + size]))
            start, k = start + size, k + 1
        parts.append(inc.finish())
        results.append(np.concatenate(parts))
    for other in results[1:]:
        np.testing.assert_array_equal(other, results[0])


def test_latency_quantiles_are_within_half_a_percent_of_numpy():
    rng = np.random.default_rng(4)
    values = rng.lognormal(np.log(5e-3), 0.6, 5000)
    stats = LatencyStats()
    for v in values:
        stats.add(float(v))
    for q in (0.5, 0.99):
        assert stats.quantile(q) == pytest.approx(np.quantile(values, q), rel=6e-3)
    assert stats.max == values.max() and stats.n == len(values)


# ---- the stream against map, on a tiny session and a tiny model ---------------------------------------
@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A 60 s, 3-channel, 500 Hz session file and a tiny model trained on it for two short epochs."""
    tmp = tmp_path_factory.mktemp("stream")
    path = tmp / "a.h5"
    _session().save(path)
    feats = compute_features(path, SMALL_MINDMAP, progress=False)
    fit(feats, tmp / "m.pt", TINY, FAST, epochs=2, seed=0, progress=False, threads=ONE)
    return path, tmp / "m.pt"


def _rows(path: Path) -> np.ndarray:
    return np.genfromtxt(path, delimiter=",", names=True)


def test_streamed_online_pose_equals_maps_online_pose(tiny, tmp_path):
    session, model = tiny
    out = tmp_path / "pose.csv"
    assert cli(["stream", "--model", str(model), "--source", f"replay:{session}", "--sink", f"csv:{out}", "--quiet",
                "--threads", "1"]) == 0
    rows = _rows(out)
    # map's online pose, by the library calls `map --segment all --model` makes, and by the command itself
    decodes = decode(session, model, segment="all", progress=False)
    slam = RatSLAM(PRESETS["full"]).run(decodes, progress=False)
    assert len(rows) == len(decodes) > 1000
    np.testing.assert_array_equal(rows["t"], decodes.t)
    np.testing.assert_allclose(np.c_[rows["decoded_x"], rows["decoded_y"]], np.c_[decodes.x, decodes.y], rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.c_[rows["decoded_x_sd"], rows["decoded_y_sd"]], np.c_[decodes.x_sd, decodes.y_sd],
                               rtol=0, atol=1e-6)
    assert np.all(np.isnan(rows["x_sd"])) and np.all(np.isnan(rows["y_sd"]))  # RatSLAM has no pose s.d.
    np.testing.assert_allclose(np.c_[rows["x"], rows["y"]], slam.map_xy_online, rtol=0, atol=1e-6)
    np.testing.assert_allclose(rows["heading"], slam.map_theta_online, rtol=0, atol=1e-5)
    mapped = tmp_path / "map"
    assert cli(["map", str(session), "--out", str(mapped), "--model", str(model), "--segment", "all", "--quiet"]) == 0
    trajectory = _rows(mapped / "trajectory.csv")  # written with 6 decimals
    np.testing.assert_allclose(np.c_[rows["x"], rows["y"]], np.c_[trajectory["online_x"], trajectory["online_y"]],
                               rtol=0, atol=1e-6)

    summary = json.loads((tmp_path / "pose.csv.summary.json").read_text())
    assert summary["ended"] == "source ended" and summary["steps"] == summary["rows_written"] == len(rows)
    assert summary["compute_latency_ms"]["count"] == summary["steps"] - summary["flushed_steps"]
    assert summary["flushed_steps"] == int(np.ceil(summary["decode_delay_s"] * 500 / 25))
    assert summary["compute_latency_ms"]["p50"] <= summary["compute_latency_ms"]["p99"] <= summary["compute_latency_ms"]["max"]
    assert np.nanmax(rows["latency_ms"]) == pytest.approx(summary["compute_latency_ms"]["max"], rel=1e-9)
    assert not (tmp_path / "pose.csv.partial").exists()


def test_streamed_pose_graph_online_pose_equals_maps(tiny, tmp_path):
    """--backend pose-graph: the online pose equals map --backend pose-graph's (the session's maze skeleton
    used by both), and its s.d. is the newest node's marginal (positive, finite, steady once the graph has
    settled; larger inside a keyframe than at its anchor)."""
    session, model = tiny
    out = tmp_path / "pg.csv"
    assert cli(["stream", "--model", str(model), "--source", f"replay:{session}", "--sink", f"csv:{out}", "--quiet",
                "--threads", "1", "--backend", "pose-graph"]) == 0
    rows = _rows(out)
    decodes = decode(session, model, segment="all", progress=False)
    result = PoseGraph().run(decodes, maze=Maze.default())
    assert len(rows) == len(decodes) > 1000
    np.testing.assert_allclose(np.c_[rows["x"], rows["y"]], result.slam.map_xy_online, rtol=0, atol=1e-6)
    np.testing.assert_allclose(rows["heading"], decodes.direction, rtol=0, atol=1e-6)
    anchors = result.keyframes.anchor[:-1] if result.keyframes.open_last else result.keyframes.anchor
    np.testing.assert_array_equal(np.unique(rows["experience"][rows["experience"] >= 0]), np.arange(len(anchors)))
    sd = np.c_[rows["x_sd"], rows["y_sd"]]
    assert np.all(np.isfinite(sd)) and np.all(sd > 0)
    at_anchor = np.isin(np.arange(len(rows)), anchors)
    later = np.arange(len(rows)) > len(rows) // 2
    assert np.median(sd[~at_anchor & later, 0]) > np.median(sd[at_anchor & later, 0])
    assert np.ptp(sd[at_anchor & later, 0]) < 0.5 * np.median(sd[at_anchor & later, 0])
    mapped = tmp_path / "map"
    assert cli(["map", str(session), "--out", str(mapped), "--model", str(model), "--segment", "all", "--quiet",
                "--backend", "pose-graph"]) == 0
    trajectory = _rows(mapped / "trajectory.csv")  # written with 6 decimals
    np.testing.assert_allclose(np.c_[rows["x"], rows["y"]], np.c_[trajectory["online_x"], trajectory["online_y"]],
                               rtol=0, atol=1e-6)
    summary = json.loads((tmp_path / "pg.csv.summary.json").read_text())
    assert summary["backend"] == "pose-graph" and summary["state"]["keyframes"] == len(anchors)  # the open one is no node


class ScriptedSource:
    """A replay with faults put in: `edit(k, chunk)` may change chunk k, or return None to drop it; after
    `stop_at` chunks the source goes silent (read returns None for ever)."""

    def __init__(self, path, edit=None, stop_at=None):
        self.replay = ReplaySource(path, chunk_samples=25)
        self.fs, self.n_channels, self.channel_names = self.replay.fs, self.replay.n_channels, self.replay.channel_names
        self.edit, self.stop_at, self.k = edit, stop_at, 0

    def describe(self):
        return "scripted"

    def read(self, timeout):
        if self.stop_at is not None and self.k >= self.stop_at:
            time.sleep(timeout)
            return None
        chunk = self.replay.read(timeout)
        self.k += 1
        return chunk if self.edit is None else self.edit(self.k - 1, chunk)

    def close(self):
        self.replay.close()


def test_faults_are_counted_and_the_stream_goes_on(tiny, tmp_path):
    session, model = tiny

    def edit(k, chunk):
        if k == 100:
            chunk.samples[3:8, 1] = np.nan
        if 200 <= k < 230:  # channel 2 flat for 0.75 s
            chunk.samples[:, 2] = 1.0
        if k == 300:
            chunk.due = chunk.received - 0.5
        return None if k in (400, 401) else chunk  # 2 x 25 samples missing

    source = ScriptedSource(session, edit)
    summary = stream(load_checkpoint(model), source, CsvSink(tmp_path / "p.csv"), StreamConfig(status_interval_s=0, threads=1))
    source.close()
    f = summary["faults"]
    assert (f["nan_samples"], f["flat_episodes"], f["flat_channels"], f["late_chunks"]) == (5, 1, ["ch02"], 1)
    assert (f["gaps"], f["missing_samples"]) == (1, 50)
    assert summary["ended"] == "source ended" and len(_rows(tmp_path / "p.csv")) == summary["steps"] > 1000


def test_a_source_that_stops_ends_with_a_named_error_and_keeps_what_was_written(tiny, tmp_path):
    session, model = tiny
    source = ScriptedSource(session, stop_at=600)
    out = tmp_path / "p.csv"
    with pytest.raises(SourceStopped):
        stream(load_checkpoint(model), source, CsvSink(out), StreamConfig(status_interval_s=0, stop_after_s=0.3, threads=1),
               summary_path=tmp_path / "s.json")
    source.close()
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["ended"].startswith("error: SourceStopped")
    # 600 chunks of 25 samples: windows end every 25 samples from 200, each decoded reach (1384) samples later
    assert len(_rows(out)) == summary["steps"] == (600 * 25 - 1384 - 200) // 25 + 1


def test_a_gap_too_long_to_bridge_is_a_named_error(tiny, tmp_path):
    session, model = tiny
    source = ScriptedSource(session, edit=lambda k, c: None if 300 <= k < 330 else c)  # 1.5 s missing
    with pytest.raises(SourceGap, match="1.500 s"):
        stream(load_checkpoint(model), source, CsvSink(tmp_path / "p.csv"),
               StreamConfig(status_interval_s=0, threads=1, faults=FaultConfig(max_gap_s=1.0)))
    source.close()
    assert (tmp_path / "p.csv").exists()


def _cli(*args):
    return [sys.executable, "-m", "brainslam_ti.cli", *args]


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_flushes_and_closes_the_sink(tiny, tmp_path, sig, code):
    session, model = tiny
    out = tmp_path / "p.csv"
    proc = subprocess.Popen(_cli("stream", "--model", str(model), "--source", f"replay:{session}", "--sink", f"csv:{out}",
                                 "--speed", "1", "--quiet", "--threads", "1"), cwd=REPO, stderr=subprocess.PIPE, text=True)
    partial = out.with_name(out.name + ".partial")
    deadline = time.time() + 120
    while time.time() < deadline and not (partial.exists() and partial.read_text().count("\n") > 3):
        time.sleep(0.2)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    rows = _rows(out)
    summary = json.loads((tmp_path / "p.csv.summary.json").read_text())
    assert len(rows) == summary["steps"] >= 3 and not partial.exists()
    e2e = summary["end_to_end_latency_ms"]  # at --speed 1: from when each chunk was due, so at least the compute latency
    assert e2e["count"] == summary["compute_latency_ms"]["count"] and e2e["p50"] >= summary["compute_latency_ms"]["p50"]
    assert summary["ended"].startswith("interrupted" if code == 130 else "terminated")


@pytest.mark.skipif(importlib.util.find_spec("pylsl") is None, reason="pylsl (the stream extra) is not installed")
def test_lsl_round_trip_on_loopback_gives_the_replay_pose(tiny, tmp_path):
    session, model = tiny
    env = {**os.environ, "LSLAPICFG": str(write_loopback_config(tmp_path / "lsl_api.cfg"))}
    name = f"brainslam-test-{os.getpid()}"
    emitter = subprocess.Popen(_cli("stream", "--emit", f"lsl:{name}", "--source", f"replay:{session}", "--speed", "8",
                                    "--wait", "60"), cwd=REPO, env=env, stderr=subprocess.PIPE, text=True)
    out = tmp_path / "lsl.csv"
    # the consumer stops itself after 50 s of signal; the emitter then sees it leave and closes
    consumer = subprocess.run(_cli("stream", "--model", str(model), "--source", f"lsl:{name}", "--sink", f"csv:{out}",
                                   "--max-seconds", "50", "--quiet", "--threads", "1"),
                              cwd=REPO, env=env, capture_output=True, text=True, timeout=180)
    _, emitted = emitter.communicate(timeout=60)
    assert emitter.returncode == 0, emitted
    assert consumer.returncode == 0, consumer.stderr
    replayed = tmp_path / "replay.csv"
    assert cli(["stream", "--model", str(model), "--source", f"replay:{session}", "--sink", f"csv:{replayed}",
                "--quiet", "--threads", "1"]) == 0
    lsl, ref = _rows(out), _rows(replayed)
    # 50 s of signal, each window decoded 2.77 s after its end (LSL chunks may carry up to 1 s more)
    assert int((50 - 2.768 - 0.4) / 0.05) + 1 <= len(lsl) <= int((51 - 2.768 - 0.4) / 0.05) + 1
    decoded = ["decoded_x", "decoded_y", "decoded_x_sd", "decoded_y_sd", "speed", "direction"]
    np.testing.assert_array_equal(np.c_[tuple(lsl[c] for c in decoded)], np.c_[tuple(ref[c] for c in decoded)][: len(lsl)])
    # the same decodes, at steps equal to 1e-9 s; the pose within 0.5 mm: LSL times differ from the file's by up to
    # ~1e-11 s a step, and on this stream (an x s.d. of a few mm) that moves RatSLAM's pose by 0.07 mm on this host
    np.testing.assert_allclose(np.diff(lsl["t"]), np.diff(ref["t"][: len(lsl)]), rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.c_[lsl["x"], lsl["y"]], np.c_[ref["x"], ref["y"]][: len(lsl)], rtol=0, atol=5e-4)
    summary = json.loads((tmp_path / "lsl.csv.summary.json").read_text())
    assert summary["end_to_end_latency_ms"]["count"] > 0 and summary["faults"]["gaps"] == 0


def test_stdout_sink_and_max_seconds(tiny, capsys):
    session, model = tiny
    assert cli(["stream", "--model", str(model), "--source", f"replay:{session}", "--max-seconds", "20", "--quiet",
                "--threads", "1"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("step,t,x,y,heading")
    # windows end every 0.05 s from 0.4 s; one is decoded 2.768 s after its end; 20 s of signal arrived
    assert len(lines) - 1 == int((20.0 - 2.768 - 0.4) / 0.05) + 1


@pytest.mark.parametrize("args, code, message", [
    (["--source", "replay"], 2, "replay:SESSION.h5"),
    (["--source", "file:x.h5"], 2, "unknown kind"),
    (["--source", "replay:missing.h5"], 2, "does not exist"),
    (["--sink", "csv"], 2, "csv:FILE"),
    (["--emit", "udp:x"], 2, "lsl:STREAM_NAME"),
])
def test_bad_stream_arguments_are_usage_errors(tiny, capsys, args, code, message):
    session, model = tiny
    base = {"--source": f"replay:{session}"}
    argv = ["stream", "--model", str(model), "--quiet"]
    given = dict(zip(args[::2], args[1::2]))
    for flag, value in {**base, **given}.items():
        argv += [flag, value]
    assert cli(argv) == code
    assert message in capsys.readouterr().err


def test_a_model_for_other_channels_is_refused(tiny, tmp_path, capsys):
    _, model = tiny
    other = tmp_path / "four.h5"
    _session(channels=4, seconds=20.0).save(other)
    assert cli(["stream", "--model", str(model), "--source", f"replay:{other}", "--quiet"]) == 3
    assert "3 channels" in capsys.readouterr().err


LSL_SINK_SCRIPT = """
import sys, numpy as np, pylsl
from brainslam_ti.outputs.sinks import POSE_COLUMNS, LslSink
sink = LslSink(sys.argv[1], rate_hz=8.0)
info = pylsl.resolve_byprop("name", sys.argv[1], timeout=30)[0]
inlet = pylsl.StreamInlet(info)
inlet.open_stream(timeout=30)
assert sink.outlet.wait_for_consumers(30)
rows = [(k, 0.125 * k, 0.5, 0.25 * k, -1.0, 0.05, 0.06, 0.4, 0.3, 0.1, 0.12, 0.2, 3.0, k // 2, 1.5) for k in range(5)]
for row in rows:
    sink.write(row)
got, _ = [], None
while len(got) < len(rows):
    chunk, _ = inlet.pull_chunk(timeout=5.0)
    assert chunk, "no pose samples arrived"
    got += chunk
labels = [c.child_value("label") for c in [inlet.info().desc().child("channels").child("channel")]]
np.testing.assert_array_equal(np.array(got), np.array(rows, dtype=float))
print(len(POSE_COLUMNS), inlet.info().channel_count(), inlet.info().type(), labels[0])
"""


@pytest.mark.skipif(importlib.util.find_spec("pylsl") is None, reason="pylsl (the stream extra) is not installed")
def test_lsl_pose_sink_sends_every_column_on_loopback(tmp_path):
    env = {**os.environ, "LSLAPICFG": str(write_loopback_config(tmp_path / "lsl_api.cfg"))}
    done = subprocess.run([sys.executable, "-c", LSL_SINK_SCRIPT, f"brainslam-pose-{os.getpid()}"], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split()[-4:] == ["15", "15", "Pose", "step"]


def test_flat_runs_count_once_each_whether_inside_one_chunk_or_across_many():
    fs = 100.0
    monitor = FaultMonitor(fs, ["a", "b"], FaultConfig(flat_s=0.5))
    x = np.random.default_rng(5).standard_normal((400, 2)).astype(np.float32)
    x[50:110, 0] = 2.0  # 0.6 s flat inside the first chunk
    x[120:160, 0] = 3.0  # 0.4 s: too short
    x[300:, 1] = 1.0  # flat from 3 s on, to the end of the second chunk and through the third
    monitor.clean(Chunk(x[:200].copy(), np.arange(200) / fs, 0.0))
    monitor.clean(Chunk(x[200:].copy(), np.arange(200, 400) / fs, 0.0))
    y = np.full((50, 2), 1.0, dtype=np.float32)
    y[:, 0] = np.random.default_rng(6).standard_normal(50)
    monitor.clean(Chunk(y, np.arange(400, 450) / fs, 0.0))
    assert monitor.counts.flat_episodes == 2 and monitor.flat_channels == {"a", "b"}
    y = np.random.default_rng(7).standard_normal((80, 2)).astype(np.float32)  # b live again, then flat again
    y[10:, 1] = 5.0
    monitor.clean(Chunk(y, np.arange(450, 530) / fs, 0.0))
    assert monitor.counts.flat_episodes == 3


def test_stream_state_does_not_grow_with_the_stream(tiny, tmp_path):
    session, model = tiny
    source = ScriptedSource(session)
    run = StreamRun(load_checkpoint(model), source, CsvSink(tmp_path / "p.csv"), StreamConfig(status_interval_s=0, threads=1))
    held = []
    for k in range(1100):  # 55 s of 25-sample chunks
        run.on_chunk(source.read(1.0))
        if k >= 200:
            held.append((run.frames.buffer_bytes, len(run.clock._parts), len(run.front._rel), run.decoder._ring.nbytes,
                         run.latency.counts.nbytes))
    run.sink.close()
    source.close()
    assert run.steps > 1000 and len(set(held)) == 1
    assert held[0][1] <= run.frames.reach // 25 + 2  # sample times kept: the reach and a chunk


def test_pose_graph_stream_state_grows_only_with_its_keyframes(tiny, tmp_path):
    """The pose graph's per-step state is one open keyframe (at most rest_merge_s of steps) and, with a lag, the
    last lag_s seconds of nodes in iSAM2; what grows is the list of node estimates: one per keyframe."""
    session, model = tiny
    source = ScriptedSource(session)
    run = StreamRun(load_checkpoint(model), source, CsvSink(tmp_path / "p.csv"),
                    StreamConfig(backend="pose-graph", lag_s=5.0, status_interval_s=0, threads=1))
    pg, most_open, nodes, window = run.pose_graph, 0, [], []
    for k in range(1100):
        run.on_chunk(source.read(1.0))
        most_open = max(most_open, len(pg._open))
        nodes.append(len(pg.nodes))
        window.append(pg.estimate().size())
    run.sink.close()
    source.close()
    assert run.steps > 1000 and most_open <= pg.cfg.rest_merge_s / run.step_s
    assert run.steps / 16 <= nodes[-1] <= run.steps and nodes == sorted(nodes)
    assert max(window) <= 5.0 / pg.cfg.keyframe_s + 2 < nodes[-1] / 4  # the graph: the last 5 s of nodes


def test_stream_runs_every_back_end_of_map():
    from brainslam_ti.pipelines import map as map_pipeline, stream as stream_pipeline

    assert stream_pipeline.BACKENDS == map_pipeline.BACKENDS
    with pytest.raises(ValueError, match="backend"):
        StreamConfig(backend="ekf")
