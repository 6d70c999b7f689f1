"""Online-mode benchmark (issue 27): compute latency per step and real-time factor of `brainslam-ti stream`.

Replays a session file as fast as possible through the whole online path (fault checks, incremental wavelet
frames, one cpu-preset CNN forward, one back-end step: RatSLAM, or the pose graph's iSAM2 pass with the session's
maze skeleton and the newest node's marginal s.d.; a CSV row) and reports, per back end and channel count, the compute
latency per 0.125 s step (p50, p99, max), the steps later than one step period, the real-time factor, and the
resident memory at each minute of signal (flat memory: minute 5 against the last minute). On a shared machine
the wall-clock latency includes waiting for a core; the CPU time per step (this thread's, chunk received to row
written) is the latency on an idle core. 64 and 128 channels
are the session's 16 channels repeated (each copy scaled, so no two are equal).

--pose-graph-costs: the pose graph's online pass alone (`PoseGraphOnline`, the session's maze skeleton, the
newest node's marginal) on the oracle's cnn-like stream of the session played --repeats times in a row: the time
of each keyframe's step (its iSAM2 update) per 20 minutes, with every node kept (as `map`) and with the stream's
fixed lag (--lag), and the largest distance between the two online poses.

The latency does not depend on the weights, so by default the model is the cpu preset untrained (seed 0), its
normalisation taken from the first minute of the session's frames; --model uses a trained checkpoint instead (its
channel count must match). Fixed lengths: --minutes of signal for 16 channels, --wide-minutes for 64 and 128.

    nice -n 10 python tools/bench_stream.py --session SESSION.h5 [--minutes 25] [--wide-minutes 2]
        [--backends ratslam,pose-graph] [--lag 60] [--copies 1,4,8] [--model MODEL.pt]
    nice -n 10 python tools/bench_stream.py --session SESSION.h5 --pose-graph-costs [--repeats 4] [--lag 60]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from brainslam_ti.decoders.cnn.checkpoint import load_checkpoint
from brainslam_ti.decoders.cnn.model import Decoder, ModelConfig, TargetScale
from brainslam_ti.features.compute import FeatureConfig
from brainslam_ti.features.incremental import IncrementalFrames
from brainslam_ti.features.wavelets import band_frequencies
from brainslam_ti.outputs.sinks import CsvSink
from brainslam_ti.pipelines.stream import StreamConfig, stream
from brainslam_ti.recording.sources import EndOfStream, ReplaySource


def rss_mb() -> float:
    """Resident memory of this process now (MB)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


class BenchSource:
    """A replay of the first `seconds` of a session, its channels repeated `copies` times (copy k scaled by
    1 + 0.01 k), recording the resident memory at each minute of signal."""

    def __init__(self, path: Path, chunk_samples: int, seconds: float, copies: int) -> None:
        self.replay = ReplaySource(path, chunk_samples)
        self.fs = self.replay.fs
        self.copies = copies
        self.n_channels = self.replay.n_channels * copies
        self.channel_names = [f"ch{i:02d}" for i in range(self.n_channels)]
        self.limit = int(seconds * self.fs)
        self.scale = np.repeat(1.0 + 0.01 * np.arange(copies), self.replay.n_channels).astype(np.float32)
        self.rss: list[float] = []

    def describe(self) -> str:
        return f"{self.replay.describe()} x{self.copies}"

    def read(self, timeout: float):
        if self.replay.position >= self.limit:
            raise EndOfStream
        if self.replay.position >= len(self.rss) * 60 * self.fs:
            self.rss.append(rss_mb())
        chunk = self.replay.read(timeout)
        if self.copies > 1:
            chunk.samples = np.tile(chunk.samples, (1, self.copies)) * self.scale
        return chunk

    def close(self) -> None:
        self.replay.close()


def untrained_checkpoint(path: Path, n_channels: int, copies: int, preset: str = "cpu", seed: int = 0) -> dict:
    """A checkpoint of the `preset` decoder with its initial weights (torch seed), for the mindmap features of
    the session at `path` with its channels repeated `copies` times; median / MAD of the first 60 s of frames."""
    import torch

    cfg = FeatureConfig()
    probe = BenchSource(path, cfg.hop_samples, 60.0, copies)
    freqs = band_frequencies(probe.fs, cfg.f_min_hz, cfg.f_max_hz, cfg.bands_per_octave)
    inc = IncrementalFrames(probe.fs, freqs, probe.n_channels, cfg.average_samples)
    frames = []
    try:
        while True:
            chunk = probe.read(1.0)
            frames.append(inc.push(chunk.samples))
    except EndOfStream:
        probe.close()
    x = np.concatenate(frames).astype(np.float16).astype(np.float32)
    median = np.median(x, axis=0)
    mad = np.median(np.abs(x - median), axis=0)
    torch.manual_seed(seed)
    window = (cfg.window_frames, len(freqs), probe.n_channels)
    scale = TargetScale(pos_mean=(0.65, 0.85), pos_scale=0.5, speed_mean=0.2, speed_scale=0.2)
    model = Decoder(ModelConfig.preset(preset), window, scale)
    return {"fingerprint": {"fs": probe.fs, "channel_names": probe.channel_names, "freqs": [float(f) for f in freqs],
                            "config": cfg.to_dict()},
            "median": torch.from_numpy(median), "mad": torch.from_numpy(np.where(mad > 0, mad, 1.0).astype(np.float32)),
            "window_shape": list(window), "target_scale": dataclasses.asdict(scale),
            "model_config": ModelConfig.preset(preset).to_dict(), "best_state": model.state_dict()}


def bench(path: Path, copies: int, minutes: float, ckpt: dict | None, threads: int, backend: str = "ratslam",
          lag_s: float | None = StreamConfig.lag_s) -> dict:
    """One replay as fast as possible through `backend` (the pose graph with a fixed lag of lag_s s, None: every
    node); the stream's summary plus memory and wall figures."""
    source = BenchSource(path, FeatureConfig().hop_samples, 60.0 * minutes, copies)
    ckpt = ckpt or untrained_checkpoint(path, source.n_channels, copies)
    with tempfile.TemporaryDirectory() as tmp:
        summary = stream(ckpt, source, CsvSink(Path(tmp) / "pose.csv"),
                         StreamConfig(backend=backend, lag_s=lag_s, status_interval_s=30.0, threads=threads),
                         report=lambda line: print(line, file=sys.stderr, flush=True), maze=source.replay.session.maze)
    source.close()
    rss = source.rss
    flat = {"rss_mb_by_minute": [round(v, 1) for v in rss]}
    if len(rss) > 5:
        flat["rss_change_min5_to_last"] = rss[-1] / rss[5] - 1.0
    return {"channels": source.n_channels, "minutes": minutes, **summary, **flat,
            "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3}


def pose_graph_costs(path: Path, repeats: int, lag_s: float) -> dict:
    """ms per keyframe of PoseGraphOnline's keyframe steps (with the newest node's marginal, as the stream) on
    the oracle's cnn-like stream of the session at `path` played `repeats` times in a row (times shifted), with
    every node kept and with a lag of lag_s (s); the time of the marginal alone (its call repeated after the
    step); and the largest distance (m) between the two online poses."""
    from gtsam.symbol_shorthand import X

    from brainslam_ti.decoders.oracle import OracleConfig, oracle_stream
    from brainslam_ti.recording.session import Session
    from brainslam_ti.slam.posegraph import PoseGraphConfig, PoseGraphOnline

    with Session.load(path) as session:
        d, maze = oracle_stream(session, OracleConfig()), session.maze
    step = float(np.median(np.diff(d.t)))
    span = d.t[-1] - d.t[0] + step
    t = np.concatenate([d.t + r * span for r in range(repeats)])
    x, y, speed, direction = (np.tile(v, repeats) for v in (d.x, d.y, d.speed, d.direction))
    out: dict = {"steps": len(t), "minutes": len(t) * step / 60.0, "lag_s": lag_s}
    poses = {}
    for name, lag in (("every_node", None), ("lag", lag_s)):
        online = PoseGraphOnline(PoseGraphConfig(), step, maze, marginals=True, lag_s=lag)
        cost, marginal, at, xy = [], [], [], np.empty((len(t), 2))
        for i in range(len(t)):
            t0 = time.perf_counter()
            pose = online.step(t[i], x[i], y[i], speed[i], direction[i])
            if pose.closed:
                t1 = time.perf_counter()
                online.isam.marginalCovariance(X(pose.keyframe))
                marginal.append(time.perf_counter() - t1)
                cost.append(t1 - t0)
                at.append((t[i] - t[0]) / 60.0)
            xy[i] = pose.x, pose.y
        poses[name] = xy
        cost, marginal, at = 1e3 * np.array(cost), 1e3 * np.array(marginal), np.array(at)
        out[name] = {"keyframes": len(online.nodes), "marginal_ms": {
            "mean": float(marginal.mean()), "p99": float(np.quantile(marginal, 0.99)), "max": float(marginal.max())},
            "per_20_min": [
            {"from_min": lo, "mean": float(cost[sel].mean()), "p99": float(np.quantile(cost[sel], 0.99)),
             "max": float(cost[sel].max())}
            for lo in range(0, int(np.ceil(at[-1])), 20) if (sel := (at >= lo) & (at < lo + 20)).any()]}
    out["max_pose_difference_m"] = float(np.max(np.linalg.norm(poses["lag"] - poses["every_node"], axis=1)))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--session", type=Path, required=True, help="a 16-channel 2 kHz session file")
    p.add_argument("--model", type=Path, default=None, help="a trained checkpoint (default: the untrained cpu preset)")
    p.add_argument("--minutes", type=float, default=25.0, help="minutes of signal at 16 channels (default 25)")
    p.add_argument("--wide-minutes", type=float, default=2.0, help="minutes of signal at 64 and 128 channels (default 2)")
    p.add_argument("--copies", default="1,4,8", help="channel multiples to run (default 1,4,8: 16, 64, 128 channels)")
    p.add_argument("--backends", default="ratslam", help="back ends to run, comma-separated (ratslam, pose-graph; "
                   "default ratslam)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    p.add_argument("--pose-graph-costs", action="store_true", help="time the pose graph's online pass alone instead "
                   "(see the module doc)")
    p.add_argument("--repeats", type=int, default=4, help="--pose-graph-costs: plays of the session (default 4)")
    p.add_argument("--lag", type=float, default=StreamConfig.lag_s, help="the pose graph's fixed lag (s, default the "
                   "stream's; 0: every node, not with --pose-graph-costs)")
    args = p.parse_args(argv)
    if args.pose_graph_costs:
        costs = pose_graph_costs(args.session, args.repeats, args.lag)
        for name in ("every_node", "lag"):
            c = costs[name]
            print(f"{name if name != 'lag' else f'lag {args.lag:g} s'}: {c['keyframes']} keyframes over "
                  f"{costs['minutes']:.0f} min; ms per keyframe step (mean / p99 / max) by 20 min: " + "; ".join(
                      f"{v['from_min']}: {v['mean']:.2f} / {v['p99']:.2f} / {v['max']:.1f}" for v in c["per_20_min"])
                  + "; the marginal alone {mean:.3f} / {p99:.3f} / {max:.2f}".format(**c["marginal_ms"]))
        print(f"online pose, lag vs every node: at most {costs['max_pose_difference_m']:.1e} m apart")
        print(f"load average: {os.getloadavg()[0]:.1f} (1 min) on {os.cpu_count()} cores; {time.strftime('%Y-%m-%d %H:%M')}")
        if args.out:
            args.out.write_text(json.dumps(costs, indent=1))
        return 0
    ckpt = load_checkpoint(args.model) if args.model else None
    results = []
    for backend, copies in ((b, int(c)) for b in args.backends.split(",") for c in args.copies.split(",")):
        minutes = args.minutes if copies == 1 else args.wide_minutes
        r = bench(args.session, copies, minutes, ckpt if copies == 1 else None, args.threads, backend, args.lag or None)
        results.append(r)
        lat, cpu = r["compute_latency_ms"], r["compute_cpu_ms"]
        print(f"{backend}: {r['channels']:4d} channels, {minutes:g} min: compute latency p50 {lat['p50']:.1f} ms, p99 "
              f"{lat['p99']:.1f} ms, max {lat['max']:.1f} ms, {r['steps_late']} of {lat['count']} steps late "
              f"(> {r['deadline_ms']:.0f} ms); {r['real_time_factor']:.1f}x real time; CPU time per step p50 "
              f"{cpu['p50']:.1f} ms, p99 {cpu['p99']:.1f} ms, max {cpu['max']:.1f} ms "
              f"({r['stream_s'] / (1e-3 * cpu['mean'] * cpu['count']):.1f}x real time on one idle core); memory "
              f"{r['rss_mb_by_minute'][min(5, len(r['rss_mb_by_minute']) - 1)]:.0f} MB at minute "
              f"{min(5, len(r['rss_mb_by_minute']) - 1)}, {r['rss_mb_by_minute'][-1]:.0f} MB at the last"
              + (f" ({100 * r['rss_change_min5_to_last']:+.1f} %)" if "rss_change_min5_to_last" in r else "")
              + f"; map {r['state']}", flush=True)
    print(f"load average during the run: {os.getloadavg()[0]:.1f} (1 min) on {os.cpu_count()} cores; "
          f"{time.strftime('%Y-%m-%d %H:%M')}")
    if args.out:
        args.out.write_text(json.dumps(results, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
