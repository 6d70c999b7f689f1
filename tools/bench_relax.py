"""Experience-map relaxation cost (10k nodes x 10 loops) and the cost of a whole RatSLAM run.

1. Relaxation: a 10,000-node map from a walk round a 3 m loop (one node per 3 cm, 100 laps) whose
   odometry reads 2 % long and turns 0.2 deg/node too far, with a loop-closure link to the first lap's
   node every 10th node from the second lap on. Times `relax(10)` (the vectorised Jacobi update over all
   links; OpenRatSLAM's C++ takes ~3 ms). Target: a few ms.
2. RatSLAM().run on ~19k steps (10 min of decodes at 31.25 Hz), for the default (improved) and paper
   presets, with wall and process CPU time and the per-phase timings, on two streams:
   - the figure-8 helper walk: 20 cycles at a constant 0.3 m/s, 3 cm position noise, drifting odometry;
   - generated behaviour (`synth.behaviour`, the generator's own path model: pauses, corner slow-downs,
     alternating loops; no LFP) with the white error model (3 cm, 0.02 m/s, 10 deg) every 32 ms.
   Target: <= 6 s per improved run on an idle core (the stress bench's budget).

    python tools/bench_relax.py [--nodes 10000] [--cycles 20] [--minutes 10]
"""

import argparse
import time

import numpy as np


def build_map(nodes, lap_nodes=100, step_m=0.03):
    from brainslam_ti.slam.config import RatSLAMConfig
    from brainslam_ti.slam.experience_map import ExperienceMap

    cfg = RatSLAMConfig()
    em = ExperienceMap(cfg, (cfg.nx, cfg.ny, cfg.ntheta))
    turn = 2 * np.pi / lap_nodes
    em.update(0, np.zeros(3), 0, 0.0)
    i = 0
    while len(em) < nodes:
        i += 1
        em.on_odometry(1.02 * step_m, turn + np.radians(0.2))
        place = i % lap_nodes
        if i >= lap_nodes and place % 10 == 0:
            em.update(place, np.zeros(3), i, float(i))  # back at the first lap's node: a loop closure
        em.update(lap_nodes + i, np.zeros(3), i, float(i))  # and on to a new node
    return em


def bench_relax(nodes, repeats=20):
    start = time.perf_counter()
    em = build_map(nodes)
    build_s = time.perf_counter() - start
    links = len(em.arrays()["link_source"])
    times = []
    for _ in range(repeats):
        em._dirty = True
        start = time.perf_counter()
        ran = em.relax(10)
        times.append(time.perf_counter() - start)
        assert ran == 10, "the map converged; the benchmark needs 10 full loops"
    times = np.array(times) * 1e3
    print(f"relaxation: {len(em)} nodes, {links} links ({em.loop_links} loop closures), built in {build_s:.2f} s")
    print(f"  relax(10): median {np.median(times):.2f} ms, min {times.min():.2f} ms  "
          f"[target: a few ms; OpenRatSLAM C++ ~3 ms]")


def generated_stream(minutes, seed=0, step_s=0.032):
    """Decodes from the generator's behaviour model plus the white error model (3 cm, 2 cm/s, 10 deg) every
    step_s (s): the stream whose per-step cost this benchmark has always measured."""
    from brainslam_ti.decoders.decodes import Decodes
    from brainslam_ti.recording.maze import Maze
    from brainslam_ti.decoders.perturb import WHITE, perturb
    from synth.behaviour import BehaviourConfig, simulate_behaviour

    maze = Maze.default()
    behaviour = simulate_behaviour(maze, 60.0 * minutes, BehaviourConfig(), np.random.default_rng(seed))
    t = np.arange(step_s, 60.0 * minutes, step_s)
    truth = behaviour.state_at(t)
    pos, speed, direction = truth["pos"], truth["speed"], truth["direction"]
    clean = Decodes(t=t, x=pos[:, 0], y=pos[:, 1], speed=speed, direction=direction,
                    ref_x=pos[:, 0], ref_y=pos[:, 1], ref_speed=speed, ref_direction=direction)
    return pos, perturb(clean, WHITE, maze, seed)


def bench_run(cycles, minutes):
    from brainslam_ti.slam import RatSLAM, RatSLAMConfig
    from brainslam_ti.evaluation.trajectory import trajectory_scores
    from brainslam_ti.slam.synthetic import figure8_walk, noisy_decodes

    t, xy, direction, speed = figure8_walk(cycles)
    streams = [(f"figure-8 helper x {cycles}, constant 0.3 m/s, 3 cm noise, drifting odometry", xy,
                noisy_decodes(t, xy, direction, speed)),
               (f"generated behaviour ({minutes:g} min, pauses), white noise", *generated_stream(minutes))]
    for label, truth, decodes in streams:
        print(f"RatSLAM().run: {len(decodes)} steps ({decodes.t[-1] / 60:.1f} min at 31.25 Hz), {label}")
        walls = {}
        for name, cfg in (("default", RatSLAMConfig()), ("paper", RatSLAMConfig.paper())):
            cpu, start = time.process_time(), time.perf_counter()
            result = RatSLAM(cfg).run(decodes, progress=False)
            walls[name] = time.perf_counter() - start
            cpu = time.process_time() - cpu
            phases = ", ".join(f"{k[:-2]} {v:.2f}" for k, v in result.timings.items()
                               if k.endswith("_s") and k != "total_s")
            print(f"  {name:>7}: {walls[name]:.2f} s wall, {cpu:.2f} s CPU "
                  f"({1e3 * walls[name] / len(decodes):.3f} ms/step; {phases} s); "
                  f"{len(result.exp_x)} experiences, {result.n_loop_links} loop links, "
                  f"final map MAE {trajectory_scores(result.t, result.map_xy, truth)['world_mae_cm']:.1f} cm (world frame)")
        print(f"  default / paper wall time: {walls['default'] / walls['paper']:.2f}  "
              f"[target: default <= 6 s on an idle core]")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nodes", type=int, default=10_000)
    parser.add_argument("--cycles", type=int, default=20, help="figure-8 cycles for the full run (20 = ~19k steps)")
    parser.add_argument("--minutes", type=float, default=10.0, help="length of the generated-behaviour stream")
    args = parser.parse_args(argv)
    bench_relax(args.nodes)
    bench_run(args.cycles, args.minutes)


if __name__ == "__main__":
    main()
