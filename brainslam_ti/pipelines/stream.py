"""`brainslam-ti stream`: LFP in, pose out, one SLAM step per hop (0.125 s with the mindmap features).

Per chunk received: the fault monitor checks and repairs it (`recording.faults`), the new wavelet frames are
computed (`features.incremental`), and for every window end the chunk completes, the CNN decodes the newest
window (`decoders.cnn.online`), the back end takes one step and the sink gets one row: with RatSLAM
(`--backend ratslam`) the online front end and the RatSLAM back end (`slam.online`); with the pose graph
(`--backend pose-graph`) `slam.posegraph.PoseGraphOnline` on the decodes (one iSAM2 update per keyframe; the
maze skeleton, given or the replayed file's, moves the pose onto the track as in `map`). The numbers are those of
`map` on the same file and model: the frames equal the offline ones to float32 rounding (then rounded to float16,
as the feature cache stores them), the front end and back ends are the same computation (the pose graph's fixed
lag, `StreamConfig.lag_s`, aside). A window ending at sample e is decoded once sample e + reach has arrived (the
wavelet transform is not causal, `wavelets.wavelet_pad_samples`): `decode_delay_s` in the summary.

Latency: compute latency is the time from a chunk's reception to the pose row written (per step; a chunk that
completes several windows times each from its reception); end-to-end latency from the newest sample's time: its
timestamp on a live source's clock (LSL), or when a replay at a set speed had it due. A step is late when its compute latency exceeds the step period at the
source's pace (hop / fs / speed; real time for live sources and as-fast-as-possible replay). `compute_cpu_ms` is the
CPU time of the same span (this thread's), the latency on an otherwise idle core. Latencies go into a
fixed log-spaced histogram, so the summary's quantiles (within 0.5 %) take no memory that grows with the stream.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from ..decoders.cnn.checkpoint import DecoderError, load_checkpoint
from ..decoders.cnn.online import WindowDecoder
from ..features.compute import FeatureConfig
from ..features.incremental import IncrementalFrames
from ..outputs.run_folder import write_json
from ..outputs.sinks import open_sink
from ..recording.faults import FaultConfig, FaultMonitor, SourceStopped
from ..recording.maze import Maze
from ..recording.sources import EndOfStream, open_source
from ..runtime.atomic import Terminated
from ..slam.config import PRESETS
from ..slam.online import OnlineFrontEnd, SlamStep
from ..slam.posecells import make_pose_cells
from ..slam.viewcells import ViewCells

log = logging.getLogger(__name__)

#: The back ends the stream runs: `map`'s (`pipelines.map.BACKENDS`, not imported: it would load map's renderers).
BACKENDS = ("ratslam", "pose-graph")


@dataclass(frozen=True)
class StreamConfig:
    """backend: 'ratslam' or 'pose-graph' (as `map --backend`); mode: RatSLAM's SLAM mode (`slam.config.PRESETS`);
    slam: overrides of its RatSLAMConfig; posegraph: overrides of the pose graph's `PoseGraphConfig`; skeleton: let
    the pose graph use the maze skeleton when there is one; lag_s: the pose graph keeps the nodes of the last
    lag_s seconds, older ones marginalised (`PoseGraphOnline`), so its cost per keyframe and its graph stay
    bounded; None keeps every node, as `map` (equal online poses: max 4e-16 m apart at 60 s on tuning seed 1's
    cnn-like oracle stream; 20 s: 1.6e-6 m); needs a pose graph without loop closures; speed: replay pace (x real
    time; None = as fast as possible); stop_after_s: wall seconds without a chunk after which the source counts as
    stopped (SourceStopped); max_seconds: stop cleanly after this much stream time (s; None = until the source
    ends); status_interval_s: seconds between live lines on stderr (0 = none); threads: torch threads (None:
    `train.default_threads`); faults: what counts as a fault (`recording.faults.FaultConfig`)."""

    backend: str = "ratslam"
    mode: str = "full"
    slam: dict = field(default_factory=dict)
    posegraph: dict = field(default_factory=dict)
    skeleton: bool = True
    lag_s: float | None = 60.0
    speed: float | None = None
    stop_after_s: float = 5.0
    max_seconds: float | None = None
    status_interval_s: float = 2.0
    threads: int | None = None
    faults: FaultConfig = FaultConfig()

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
        if self.mode not in PRESETS:
            raise ValueError(f"mode must be one of {', '.join(PRESETS)}, got {self.mode!r}")
        if self.stop_after_s <= 0:
            raise ValueError(f"stop_after_s must be > 0, got {self.stop_after_s}")


class LatencyStats:
    """Count, mean, max and quantiles of latencies (s) from a histogram of 0.5 %-wide log bins, 1 us to 1000 s."""

    EDGES = np.geomspace(1e-6, 1e3, int(math.ceil(math.log(1e9) / math.log(1.005))) + 1)

    def __init__(self) -> None:
        self.counts = np.zeros(len(self.EDGES) + 1, dtype=np.int64)
        self.n = 0
        self.total = 0.0
        self.max = 0.0

    def add(self, seconds: float) -> None:
        self.counts[np.searchsorted(self.EDGES, seconds)] += 1
        self.n += 1
        self.total += seconds
        self.max = max(self.max, seconds)

    def quantile(self, q: float) -> float:
        """The q-quantile (s): the geometric centre of the bin holding it (within the histogram's range)."""
        if self.n == 0:
            return float("nan")
        k = int(np.searchsorted(np.cumsum(self.counts), q * self.n, side="left"))
        lo = self.EDGES[max(k - 1, 0)]
        hi = self.EDGES[min(k, len(self.EDGES) - 1)]
        return float(min(math.sqrt(lo * hi), self.max))

    def summary_ms(self) -> dict:
        if self.n == 0:
            return {"count": 0, "p50": None, "p99": None, "max": None, "mean": None}
        return {"count": self.n, "p50": 1e3 * self.quantile(0.5), "p99": 1e3 * self.quantile(0.99),
                "max": 1e3 * self.max, "mean": 1e3 * self.total / self.n}


class SampleClock:
    """Times of the recent samples (global sample index -> s), kept only while they may still be asked for."""

    def __init__(self) -> None:
        self._parts: list[tuple[int, np.ndarray]] = []
        self.samples = 0

    def add(self, times: np.ndarray) -> None:
        self._parts.append((self.samples, times))
        self.samples += len(times)

    def time_of(self, index: int) -> float:
        """Time (s) of sample `index`; forgets the samples before it (indices are asked in increasing order)."""
        while self._parts and self._parts[0][0] + len(self._parts[0][1]) <= index:
            self._parts.pop(0)
        start, times = self._parts[0]
        return float(times[index - start])


class StreamRun:
    """The state of one stream: model, incremental frames, decoder, SLAM, faults, latencies (see the module doc).

    source: a `recording.sources` source; sink: an `outputs.sinks` sink; ckpt: a loaded checkpoint; maze: the
    skeleton the pose graph may use (default: a replayed file's maze attribute, as `map` uses it)."""

    def __init__(self, ckpt: dict, source, sink, cfg: StreamConfig, maze: Maze | None = None) -> None:
        self.cfg = cfg
        self.source, self.sink = source, sink
        fingerprint = ckpt["fingerprint"]
        self.features = FeatureConfig.from_dict(fingerprint["config"])
        _check_source(fingerprint, source)
        self.fs = float(source.fs)
        freqs = np.asarray(fingerprint["freqs"], dtype=np.float64)
        a, hop = self.features.average_samples, self.features.hop_samples
        self.frames = IncrementalFrames(self.fs, freqs, source.n_channels, a, self.features.common_average_reference,
                                        group_frames=hop // a)
        self.decoder = WindowDecoder(ckpt, cfg.threads)
        self.slam_cfg = replace(PRESETS[cfg.mode], **cfg.slam)
        self.step_s = hop / self.fs
        self.front = OnlineFrontEnd(self.slam_cfg, self.step_s)
        self.vcells = ViewCells(self.slam_cfg)
        self.back: SlamStep | None = None
        self.pose_graph = None
        if cfg.backend == "pose-graph":
            from ..slam.posegraph import PoseGraphConfig, PoseGraphOnline

            if maze is None:
                maze = getattr(getattr(source, "session", None), "maze", None)
            self.skeleton = maze if cfg.skeleton else None
            self.pose_graph_cfg = PoseGraphConfig(**cfg.posegraph)
            self.pose_graph = PoseGraphOnline(self.pose_graph_cfg, self.step_s, self.skeleton, marginals=True,
                                              lag_s=cfg.lag_s)
        self.first_end = -(-self.features.window_samples // hop) * hop
        self.monitor = FaultMonitor(self.fs, source.channel_names, cfg.faults, getattr(source, "clock", None))
        self.clock = SampleClock()
        self.latency, self.e2e, self.cpu = LatencyStats(), LatencyStats(), LatencyStats()
        self._cpu_start = 0.0
        self.deadline_s = self.step_s / (cfg.speed or 1.0)
        self.steps = self.late = self.flushed = 0
        self._warm_up()
        self.started = time.perf_counter()
        self.first_time: float | None = None
        self.last_time: float | None = None
        self._next_status = self.started + cfg.status_interval_s

    def _warm_up(self) -> None:
        """One forward and one back-end step on throwaway state (pose cells; a pose graph's first keyframes), so
        the first real step does not pay for torch's, Taichi's or gtsam's first-call set-up."""
        self.decoder.decode()
        if self.pose_graph is None:
            make_pose_cells(self.slam_cfg).step(0.0, 0.0)
            return
        throwaway = type(self.pose_graph)(self.pose_graph_cfg, self.step_s, self.skeleton, marginals=True,
                                          lag_s=self.cfg.lag_s)
        for k in range(4):
            throwaway.step(k * self.step_s, 0.0, 0.0, 0.2, 0.0)

    # ---- one chunk ------------------------------------------------------------------------------------
    def on_chunk(self, chunk) -> None:
        self._cpu_start = time.thread_time()
        samples, times = self.monitor.clean(chunk)
        if self.first_time is None:
            self.first_time = float(times[0])
        if getattr(self.source, "nominal_times", False):
            times = self.first_time + np.arange(self.clock.samples, self.clock.samples + len(times)) / self.fs
        self.clock.add(times)
        self.last_time = float(times[-1])
        self._on_frames(self.frames.push(samples), chunk.received, self._origin(chunk))

    def _origin(self, chunk):
        """(clock, time) the end-to-end latency counts from: a replay chunk's due time (perf_counter), else a live
        source's newest sample time (its clock), else None."""
        if chunk.due is not None:
            return time.perf_counter, chunk.due
        clock = getattr(self.source, "clock", None)
        return None if clock is None else (clock, float(chunk.times[-1]))

    def finish(self) -> None:
        """The frames the end of the source completes (the signal is zero after it, as offline); their steps
        (`flushed`) answer no chunk, so they enter no latency."""
        self._on_frames(self.frames.finish(), None, None)

    def _on_frames(self, frames: np.ndarray, received: float | None, origin) -> None:
        hop, a = self.features.hop_samples, self.features.average_samples
        first = self.frames.next_frame - len(frames)
        for k, frame in enumerate(frames, start=first):
            self.decoder.add(frame)
            end = (k + 1) * a
            if end % hop == 0 and end >= self.first_end:
                self._step(end, received, origin)

    def _step(self, end: int, received: float | None, origin) -> None:
        t = self.clock.time_of(end - 1)
        d = self.decoder.decode()
        if self.pose_graph is not None:
            p = self.pose_graph.step(t, d["x"], d["y"], d["speed"], d["direction"], None, d.get("x_sd"), d.get("y_sd"))
            pose, experience = (p.x, p.y, d["direction"], p.x_sd, p.y_sd), p.keyframe
        else:
            front = self.front.step(t, d["x"], d["y"], d["speed"], d["direction"], d.get("x_sd"), d.get("y_sd"))
            if self.back is None:
                self.back = SlamStep(self.slam_cfg, front, self.vcells)
            out = self.back.step(self.steps, t, front, front.x, front.y)
            pose, experience = (*out.online, math.nan, math.nan), out.experience
        latency = float("nan") if received is None else time.perf_counter() - received
        self.sink.write((self.steps, t, *pose, d["x"], d["y"], d.get("x_sd", math.nan), d.get("y_sd", math.nan),
                         d["speed"], d["direction"], experience, 1e3 * latency))
        self.steps += 1
        if received is None:
            self.flushed += 1
            return
        self.latency.add(latency)
        self.cpu.add(time.thread_time() - self._cpu_start)
        if origin is not None:
            self.e2e.add(origin[0]() - origin[1])
        if latency > self.deadline_s:
            self.late += 1

    # ---- reporting ------------------------------------------------------------------------------------
    def stream_seconds(self) -> float:
        return 0.0 if self.first_time is None else self.last_time - self.first_time + 1.0 / self.fs

    def status_line(self) -> str:
        wall = time.perf_counter() - self.started
        rtf = self.stream_seconds() / wall if wall > 0 else float("nan")
        p99 = self.latency.quantile(0.99)
        return (f"stream: {self.steps} steps, {rtf:.1f}x real time, compute p99 {1e3 * p99:.1f} ms, {self.late} late, "
                f"{self.monitor.counts.total()} faults")

    def maybe_status(self, report: Callable[[str], None] | None) -> None:
        if report is not None and self.cfg.status_interval_s > 0 and time.perf_counter() >= self._next_status:
            report(self.status_line())
            self._next_status = time.perf_counter() + self.cfg.status_interval_s

    def _map_size(self) -> dict:
        """What grows with the map: RatSLAM's view cells and experiences, or the pose graph's keyframes (its
        nodes) and gated closures."""
        if self.pose_graph is not None:
            return {"keyframes": len(self.pose_graph.nodes), "closures": len(self.pose_graph.gated)}
        return {"view_cells": len(self.vcells), "experiences": 0 if self.back is None else len(self.back.emap)}

    def summary(self, ended: str) -> dict:
        wall = time.perf_counter() - self.started
        return {
            "source": self.source.describe(), "sink": self.sink.describe(), "backend": self.cfg.backend, "mode": self.cfg.mode,
            "ended": ended, "steps": self.steps, "flushed_steps": self.flushed, "rows_written": self.sink.rows, "step_s": self.step_s,
            "stream_s": self.stream_seconds(), "wall_s": wall,
            "real_time_factor": self.stream_seconds() / wall if wall > 0 else None,
            "decode_delay_s": self.frames.reach / self.fs,
            "deadline_ms": 1e3 * self.deadline_s, "steps_late": self.late,
            "compute_latency_ms": self.latency.summary_ms(), "compute_cpu_ms": self.cpu.summary_ms(),
            "end_to_end_latency_ms": self.e2e.summary_ms(),
            "faults": {**self.monitor.counts.to_dict(), "flat_channels": sorted(self.monitor.flat_channels)},
            "state": {**self._map_size(), "buffer_bytes": self.frames.buffer_bytes},
            "config": {**asdict(self.cfg), "faults": asdict(self.cfg.faults)},
        }


def _check_source(fingerprint: dict, source) -> None:
    """DecoderError when the source's rate or channels are not the model's."""
    want = fingerprint["channel_names"]
    if source.n_channels != len(want):
        raise DecoderError(f"the model was trained on {len(want)} channels; the source has {source.n_channels}")
    if not np.isclose(fingerprint["fs"], source.fs, rtol=1e-6):
        raise DecoderError(f"the model was trained at {fingerprint['fs']:g} Hz; the source is sampled at {source.fs:g} Hz")
    if source.channel_names != want and not all(n == f"ch{i:02d}" for i, n in enumerate(source.channel_names)):
        raise DecoderError(f"the source's channel names differ from the model's ({source.channel_names[:3]} ... vs "
                           f"{want[:3]} ...)")


def run_stream(model_path: str | Path, source_spec: str, sink_spec: str, cfg: StreamConfig = StreamConfig(),
               summary_path: str | Path | None = None, report: Callable[[str], None] | None = None,
               fs: float | None = None, maze: Maze | None = None) -> dict:
    """Stream `source_spec` ('replay:FILE' or 'lsl:NAME') through the model into `sink_spec` ('csv:FILE', 'stdout',
    'lsl:NAME'); see `stream`. summary_path defaults to FILE.summary.json beside a csv sink; maze: see `StreamRun`."""
    ckpt = load_checkpoint(model_path)
    hop = FeatureConfig.from_dict(ckpt["fingerprint"]["config"]).hop_samples
    source = open_source(source_spec, hop, speed=cfg.speed, fs=fs)
    try:
        sink = open_sink(sink_spec, rate_hz=float(source.fs) / hop)
        if summary_path is None and sink_spec.startswith("csv:"):
            summary_path = Path(sink_spec[4:] + ".summary.json")
        return stream(ckpt, source, sink, cfg, summary_path, report, maze)
    finally:
        source.close()


def stream(ckpt: dict, source, sink, cfg: StreamConfig = StreamConfig(), summary_path: str | Path | None = None,
           report: Callable[[str], None] | None = None, maze: Maze | None = None) -> dict:
    """Run a source through a loaded checkpoint into a sink until the source ends, cfg.max_seconds, an error or a
    signal. The sink is closed and the summary (returned, handed as text to `report` with the live status lines,
    written atomically to summary_path when given) is produced on every exit path, its 'ended' saying which; the
    exception, if any, is raised after it. report: where status lines go (the CLI prints them on stderr; None:
    nowhere); maze: see `StreamRun`."""
    try:
        run = StreamRun(ckpt, source, sink, cfg, maze)
    except BaseException:
        sink.close()
        raise
    log.info("streaming %s -> %s", source.describe(), sink.describe())
    ended = "error"
    try:
        ended = _loop(run, report)
    except KeyboardInterrupt:
        ended = "interrupted"
        raise
    except Terminated as exc:
        ended = f"terminated ({exc})"
        raise
    except Exception as exc:
        ended = f"error: {type(exc).__name__}: {exc}"
        raise
    finally:
        sink.close()
        summary = run.summary(ended)
        if summary_path is not None:
            write_json(summary, summary_path, interruptible=False)  # how it ended, an interruption included
        if report is not None:
            report(format_summary(summary))
    return summary


def _loop(run: StreamRun, report: Callable[[str], None] | None) -> str:
    cfg = run.cfg
    waited_since = time.perf_counter()
    while True:
        try:
            chunk = run.source.read(timeout=0.05)
        except EndOfStream:
            run.finish()
            return "source ended"
        if chunk is None:
            idle = time.perf_counter() - waited_since
            if idle > cfg.stop_after_s:
                raise SourceStopped(f"the source delivered nothing for {idle:.1f} s (more than {cfg.stop_after_s:g} s)")
            continue
        waited_since = time.perf_counter()
        run.on_chunk(chunk)
        run.maybe_status(report)
        if cfg.max_seconds is not None and run.stream_seconds() >= cfg.max_seconds:
            return f"max_seconds ({cfg.max_seconds:g} s) reached"


def format_summary(s: dict) -> str:
    """The summary as a few lines of text."""
    lat = s["compute_latency_ms"]

    def ms(v):
        return "-" if v is None else f"{v:.1f}"

    lines = [f"stream ended ({s['ended']}): {s['steps']} steps over {s['stream_s']:.1f} s of signal in {s['wall_s']:.1f} s "
             f"({s['real_time_factor'] or 0:.1f}x real time)",
             f"  compute latency p50 {ms(lat['p50'])} ms, p99 {ms(lat['p99'])} ms, max {ms(lat['max'])} ms; "
             f"{s['steps_late']} steps late (deadline {s['deadline_ms']:.0f} ms); decode delay {s['decode_delay_s']:.2f} s"]
    if s["end_to_end_latency_ms"]["count"]:
        e2e = s["end_to_end_latency_ms"]
        lines.append(f"  end-to-end latency p50 {ms(e2e['p50'])} ms, p99 {ms(e2e['p99'])} ms, max {ms(e2e['max'])} ms")
    f = s["faults"]
    lines.append(f"  faults: {f['late_chunks']} late chunks, {f['gaps']} gaps ({f['missing_samples']} samples filled), "
                 f"{f['nan_samples']} NaN samples, {f['flat_episodes']} flat-channel episodes")
    return "\n".join(lines)


def emit_lsl(source_spec: str, name: str, speed: float | None = 1.0, wait_s: float = 30.0, linger_s: float = 30.0,
             fs: float | None = None) -> dict:
    """Publish a replay source's LFP as the LSL stream `name` (the test source of `stream --emit`): waits up to
    wait_s for an inlet, then sends 1/16-s chunks at `speed` x real time (None: as fast as possible), each sample
    stamped with its session time shifted onto LSL's clock; after the last chunk keeps the outlet open while an
    inlet is connected, up to linger_s (an inlet loses what it has not pulled when its outlet closes).
    Returns {'samples', 'seconds'}."""
    from ..outputs.sinks import LfpOutlet
    from ..runtime.lsl import require_pylsl

    pylsl = require_pylsl()
    if not source_spec.startswith("replay:"):
        raise ValueError(f"--emit publishes a replay:SESSION.h5 source, got --source {source_spec!r}")
    probe = open_source(source_spec, 1, speed=None, fs=fs)
    rate = probe.fs
    probe.close()
    source = open_source(source_spec, max(1, int(round(rate / 16))), speed=speed, fs=fs)
    outlet = LfpOutlet(name, source.channel_names, source.fs)
    sent = 0
    try:
        if not outlet.wait_for_consumer(wait_s):
            raise SourceStopped(f"no LSL inlet connected to {name!r} within {wait_s:g} s")
        offset = None
        while True:
            try:
                chunk = source.read(timeout=0.05)
            except EndOfStream:
                break
            if chunk is None:
                continue
            if offset is None:
                offset = pylsl.local_clock() - float(chunk.times[0])
            outlet.push(chunk.samples, chunk.times + offset)
            sent += len(chunk.samples)
        until = time.perf_counter() + linger_s
        while outlet.has_consumer() and time.perf_counter() < until:
            time.sleep(0.1)
    finally:
        outlet.close()
        source.close()
    return {"samples": sent, "seconds": sent / source.fs}
