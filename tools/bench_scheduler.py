"""Stress-bench throughput on Dask (a LocalCluster) against the process pool, on the same machine, back to back.

The stream: the generator's behaviour model (`synth.behaviour`, no LFP) on the default maze, its truth every
0.125 s (the oracle's clean stream, a fixed step count: --minutes x 480 steps), under the default grid (every
sweep; the baseline's cnn-like error model) with --repeats seeds. Each round runs the whole grid into a fresh
folder once per scheduler, alternating which goes first, and times it from the call to the last row (pool
spawn / cluster start-up included: what the engine costs where it is not needed). Prints each time and the
ratio dask / processes (target <= 1.15). The machine's load average is printed too: on a shared machine the
ratio is only as good as the load was steady.

    python tools/bench_scheduler.py [--minutes 2] [--repeats 1] [--rounds 2] [--jobs N]
"""

import argparse
import os
import tempfile
import time

import numpy as np


def clean_stream(minutes: float, seed: int = 0, step_s: float = 0.125):
    from brainslam_ti.decoders.decodes import Decodes
    from brainslam_ti.recording.maze import Maze
    from synth.behaviour import BehaviourConfig, simulate_behaviour

    maze = Maze.default()
    behaviour = simulate_behaviour(maze, 60.0 * minutes, BehaviourConfig(), np.random.default_rng(seed))
    t = np.arange(step_s, 60.0 * minutes, step_s)
    truth = behaviour.state_at(t)
    pos, speed, direction = truth["pos"], truth["speed"], truth["direction"]
    return Decodes(t=t, x=pos[:, 0], y=pos[:, 1], speed=speed, direction=direction, ref_x=pos[:, 0], ref_y=pos[:, 1],
                   ref_speed=speed, ref_direction=direction), maze


def main(argv=None) -> int:
    from brainslam_ti.runtime.cpus import usable_cpus
    from brainslam_ti.benches.stress import DEFAULT_GRID, parse_grid, run_stress

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=2.0, help="stream length (min; 480 steps per minute)")
    ap.add_argument("--repeats", type=int, default=1, help="seeds per cell (the default grid has 3)")
    ap.add_argument("--rounds", type=int, default=2, help="timed runs per scheduler, alternating the order")
    ap.add_argument("--jobs", type=int, default=None, help="workers of both schedulers (default: the usable CPUs)")
    args = ap.parse_args(argv)
    decodes, maze = clean_stream(args.minutes)
    runs = len(parse_grid(DEFAULT_GRID)[0]) * args.repeats
    jobs = args.jobs or usable_cpus()
    print(f"bench_scheduler: {len(decodes)} steps, default grid, {runs} runs per pass, {jobs} workers, "
          f"usable CPUs {usable_cpus()}, load average {os.getloadavg()[0]:.1f}")
    times: dict[str, list[float]] = {"processes": [], "dask": []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for scheduler in (("processes", "dask") if r % 2 == 0 else ("dask", "processes")):
                start = time.perf_counter()
                run_stress(decodes, maze, f"{tmp}/{scheduler}{r}", repeats=args.repeats, jobs=jobs, progress=False,
                           scheduler=scheduler)
                times[scheduler].append(time.perf_counter() - start)
                print(f"  round {r + 1} {scheduler:>9}: {times[scheduler][-1]:.1f} s ({runs / times[scheduler][-1]:.2f} runs/s), "
                      f"load average {os.getloadavg()[0]:.1f}")
    p, d = sum(times["processes"]), sum(times["dask"])
    print(f"dask / processes wall time: {d / p:.3f} (throughput {p / d:.3f} of the process pool's; target: wall <= 1.15)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
