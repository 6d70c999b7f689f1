"""Experience-map relaxation cost (10k nodes x 10 loops) and the cost of a whole RatSLAM run.

1. Relaxation: a 10,000-node map from a walk round a 3 m loop (one node per 3 cm, 100 laps) whose
   odometry reads 2 % long and turns 0.2 deg/node too far, with a loop-closure link to the first lap's
   node every 10th node from the second lap on. Times `relax(10)` (the vectorised Jacobi update over all
   links; OpenRatSLAM's C++ takes ~3 ms). Target: a few ms.
2. RatSLAM().run on ~19k steps (10 min of decodes at 31.25 Hz): 20 cycles round the figure-8 with 3 cm
   position noise and drifting odometry, for the default (relaxation) and paper (none) presets, with the
   per-phase timings. Target: well under a minute.

    python tools/bench_relax.py [--nodes 10000] [--cycles 20]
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


def bench_run(cycles):
    from brainslam_ti.slam import RatSLAM, RatSLAMConfig
    from brainslam_ti.slam.synthetic import aligned_mae, figure8_walk, noisy_decodes

    t, xy, direction, speed = figure8_walk(cycles)
    decodes = noisy_decodes(t, xy, direction, speed)
    print(f"RatSLAM().run: {len(t)} steps ({t[-1] / 60:.1f} min at 31.25 Hz), figure-8 x {cycles}, "
          f"3 cm position noise")
    for name, cfg in (("default", RatSLAMConfig()), ("paper", RatSLAMConfig.paper())):
        start = time.perf_counter()
        result = RatSLAM(cfg).run(decodes, progress=False)
        total = time.perf_counter() - start
        phases = ", ".join(f"{k[:-2]} {v:.2f} s" for k, v in result.timings.items() if k.endswith("_s") and k != "total_s")
        print(f"  {name:>7}: {total:.2f} s ({1e3 * total / len(t):.3f} ms/step; {phases}); "
              f"{len(result.exp_x)} experiences, {result.n_loop_links} loop links, "
              f"map MAE {100 * aligned_mae(result.map_xy, xy):.1f} cm  [target: well under 60 s]")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nodes", type=int, default=10_000)
    parser.add_argument("--cycles", type=int, default=20, help="figure-8 cycles for the full run (20 = ~19k steps)")
    args = parser.parse_args(argv)
    bench_relax(args.nodes)
    bench_run(args.cycles)


if __name__ == "__main__":
    main()
