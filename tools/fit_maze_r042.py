"""Fit the maze skeleton of R042's T-maze (data/R042/maze.json) to the rat's own running positions.

    python tools/fit_maze_r042.py [--folder data/R042] [--out data/R042/maze.json] [--plot fit.png]

1. Start: the lab's linearised left and right paths (metadata.coord.coordL_cm / coordR_cm, camera cm) split
   at their choice point (coord.chp_cm), each arm simplified to a polyline (Ramer-Douglas-Peucker,
   RDP_TOLERANCE_M). The lab's choice point lies a few cm short of the junction, where both arms' first
   simplified vertices are, so the junction node is their mean; one straight stem joins the paths' common
   start to it.
2. Running samples: task tracking frames inside the 18 runs (times.mat run_start / run_end), finite, at a
   speed (positions smoothed over SMOOTH_S) above RUN_SPEED_M_S. The fit's quality is also reported for the
   running samples of the whole trials (metadata trial_iv), which add the rat's wandering around the start.
3. Refine (brainslam_ti.recording.maze_fit.refine, settings REFINE): every node moves to minimise the robust
   (soft-L1) distance of the running samples to the skeleton, so the off-track wandering at the start does not
   pull it; a weak prior per node coordinate holds nodes that few samples pass near.
4. Write the maze JSON (metres, camera axes: x right, y down the image) with the fit's settings and the
   distribution of the running samples' distances to it.

Deterministic: no random numbers (the samples are thinned by a fixed stride).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy.io import loadmat
from scipy.ndimage import gaussian_filter1d

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from brainslam_ti.runtime.atomic import atomic_path  # noqa: E402
from brainslam_ti.recording.maze import Maze, travel_direction_speed  # noqa: E402
from brainslam_ti.recording.maze_fit import MazeFitConfig, rdp, refine  # noqa: E402
from brainslam_ti.recording.neuralynx import read_folder, to_session  # noqa: E402

RDP_TOLERANCE_M = 0.02
RUN_SPEED_M_S = 0.05
SMOOTH_S = 0.2
#: the refinement of brainslam_ti.recording.maze_fit with the settings this maze was fitted with.
REFINE = MazeFitConfig(rdp_tolerance_m=RDP_TOLERANCE_M, robust_scale_m=0.02, prior_scale_m=0.05, tolerance_m=1e-4,
                       max_iterations=100)


def initial_skeleton(metadata: Path) -> tuple[np.ndarray, np.ndarray]:
    """Nodes (V, 2) m and edges (E, 2) from the lab's linearised paths: stem + two simplified arms."""
    coord = loadmat(metadata, squeeze_me=True, struct_as_record=False)["metadata"].coord
    choice = np.asarray(coord.chp_cm, dtype=np.float64) / 100.0
    paths = [np.asarray(getattr(coord, key), dtype=np.float64).T / 100.0 for key in ("coordL_cm", "coordR_cm")]
    arms = []
    for path in paths:
        arm = path[int(np.argmin(np.linalg.norm(path - choice, axis=1))):]
        arm = np.vstack([choice, arm[1:]])
        arms.append(arm[rdp(arm, RDP_TOLERANCE_M)[1:]])
    junction = np.mean([arm[0] for arm in arms], axis=0)
    nodes, edges = [np.mean([p[0] for p in paths], axis=0), junction], [[0, 1]]
    for arm in arms:
        previous = 1
        for point in arm[1:]:
            nodes.append(point)
            edges.append([previous, len(nodes) - 1])
            previous = len(nodes) - 1
    return np.array(nodes), np.array(edges)


def running_samples(folder: Path, intervals: str) -> np.ndarray:
    """(M, 2) m task positions while running inside the session's `intervals` attr ('runs_s' or 'trials_s')."""
    session = to_session(read_folder(folder), epoch="task", quality="all")
    t, xy = session.tracking.t, session.tracking.xy
    ok = np.all(np.isfinite(xy), axis=1)
    filled = np.c_[np.interp(t, t[ok], xy[ok, 0]), np.interp(t, t[ok], xy[ok, 1])]
    smooth = gaussian_filter1d(filled, SMOOTH_S * session.tracking.fs, axis=0)
    _, speed = travel_direction_speed(smooth, t)
    inside = np.zeros(len(t), dtype=bool)
    for a, b in session.attrs[intervals]:
        inside |= (t >= a) & (t < b)
    return xy[ok & inside & (speed > RUN_SPEED_M_S)]


def distance_stats(maze: Maze, points: np.ndarray) -> dict[str, float]:
    d = maze.project(points).distance
    stats = {f"p{q}_cm": round(float(np.percentile(d, q)) * 100, 2) for q in (50, 75, 90, 95, 99)}
    stats.update({f"within_{c}cm": round(float(np.mean(d <= c / 100)), 4) for c in (3, 5, 10)})
    return stats


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--folder", type=Path, default=Path("data/R042"), help="R042 folder (default %(default)s)")
    parser.add_argument("--out", type=Path, default=Path("data/R042/maze.json"), help="maze JSON to write (default %(default)s)")
    parser.add_argument("--plot", type=Path, default=None, help="PNG of the running samples and both skeletons")
    args = parser.parse_args(argv)

    nodes0, edges = initial_skeleton(next(args.folder.glob("*metadata.mat")))
    points, trial_points = running_samples(args.folder, "runs_s"), running_samples(args.folder, "trials_s")
    nodes, iterations = refine(nodes0, edges, points, REFINE)
    maze = Maze("R042_T_maze_139x185cm", nodes, edges)
    before, after = distance_stats(Maze("start", nodes0, edges), points), distance_stats(maze, points)
    doc = {
        "name": maze.name,
        "nodes": np.round(nodes, 4).tolist(),
        "edges": edges.tolist(),
        "description": "R042 T-maze (data/R042): node 0 start of the stem, node 1 choice point, then the left "
        "(metadata coordL) and right (coordR) arms to their reward sites; metres, camera axes (x right, y down "
        "the image). Fitted by tools/fit_maze_r042.py.",
        "fit": {
            "running_samples": int(len(points)), "iterations": iterations, "run_speed_m_s": RUN_SPEED_M_S, "smooth_s": SMOOTH_S,
            "rdp_tolerance_m": RDP_TOLERANCE_M, "robust_scale_m": REFINE.robust_scale_m, "prior_scale_m": REFINE.prior_scale_m,
            "distance_before_refit": before, "distance": after,
            "trial_running_samples": int(len(trial_points)), "trial_distance": distance_stats(maze, trial_points),
        },
    }
    with atomic_path(args.out) as tmp:
        tmp.write_text("{\n" + ",\n".join(f" {json.dumps(k)}: {json.dumps(v)}" for k, v in doc.items()) + "\n}\n")
    print(f"{args.out}: {len(nodes)} nodes, {len(edges)} edges, {maze.length:.2f} m of track; running samples "
          f"{len(points)}; distance to the skeleton before refit {before}, after {after}")
    if args.plot is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 7))
        ax.plot(points[:, 0], points[:, 1], ".", ms=1, alpha=0.3, color="0.5")
        for n, style in ((nodes0, "b--"), (nodes, "r-o")):
            for i, j in edges:
                ax.plot(n[[i, j], 0], n[[i, j], 1], style, ms=3)
        ax.set_aspect("equal")
        ax.invert_yaxis()
        fig.savefig(args.plot, dpi=100)
    return 0


if __name__ == "__main__":
    sys.exit(main())
