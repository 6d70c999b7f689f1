"""SLAM scoring: every trajectory (SLAM online, SLAM final, each baseline) scored the same ways; map shape,
erroneous links, and loop closure as events.

Trajectories (`trajectory_scores`), one set of columns for all of them:
  world_*   error in the world frame as estimated, no alignment (MAE, RMSE, median; cm);
  rigid_*   error after the least-squares rigid fit onto the reference (rigid_rmse_cm is the ATE of evo);
  similarity_*  error after the least-squares similarity fit (rotation, translation, scale): a map whose
            scale comes from odometry alone (a novel maze) is scored on its shape;
  scale_factor  the extra scale a similarity fit would still apply (> 1: the estimate is too small);
  rpe_m_cm, rpe_10s_cm  relative position error: mean |(est[j] - est[i]) - (ref[j] - ref[i])| (cm, world frame,
            translation only) over pairs with 1 m of true travel (cfg.rpe_distance_m) or 10 s
            (cfg.rpe_interval_s) between them: drift per metre travelled and per 10 s.
Loop closure (`closure_events`, `place_recognition`): a revisit event is the rat re-entering a place (a square of
cfg.place_bin_m) it last left at least cfg.lc_min_gap_s before; a closure event is a step at which the SLAM
re-activated an old view cell (`SlamResult.revisit`) made at least lc_min_gap_s earlier, correct when the true
positions of the two moments are within cfg.lc_correct_m (the view cells' match radius plus the decode noise
radius). Precision is over closure events, recall over revisit events (recalled: a correct closure event from
the onset until the rat leaves the place, or at least cfg.event_window_s). `place_recognition` sweeps the
match threshold over the view cells' input: the standard place-recognition precision-recall curve and its
recall at 100 % precision.
Steps whose reference is NaN (tracking dropouts) are left out of every metric. Units inside: m, s; reports cm.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from .baselines import baseline_trajectories
from ..decoders.decodes import Decodes
from ..recording.maze import Maze


@dataclass(frozen=True)
class EvalConfig:
    """Thresholds of the metrics (metres, seconds).

    match_radius_m: the view cells' match distance (the paper's 20 px, 58 mm).
    noise_radius_m: the decode noise allowed on top of it when judging a closure: 3 cm, the same for every
        decoder so that precisions compare (about the per-axis position error of a good decoder: the white
        oracle's 3 cm, the stationary generator's CNN 2.3 / 5.6 cm resting / running; the realistic CNN's
        9.5 / 12.8 cm would judge its own closures by its errors). lc_correct_m = match_radius_m + noise_radius_m.
    lc_min_gap_s: a closure or a revisit must be to a moment at least this long before.
    place_bin_m: side of the square places whose re-entries are the revisit events.
    event_window_s: a revisit event lasts until the rat leaves the place, and at least this long.
    pr_max_m, pr_points: the match thresholds of the place-recognition sweep (pr_points from 0 to pr_max_m).
    rpe_distance_m, rpe_interval_s: the distance travelled and the time of the relative-error pairs.
    erroneous_link_m: a map link joining places further apart than this in truth is erroneous (paper: 20 cm).
    coverage_m: a skeleton point is covered when a map link passes within this (5 cm).
    sample_step_m: spacing of the points sampled along links and along the skeleton.
    """

    match_radius_m: float = 0.058
    noise_radius_m: float = 0.03
    lc_min_gap_s: float = 10.0
    place_bin_m: float = 0.10
    event_window_s: float = 1.0
    pr_max_m: float = 0.30
    pr_points: int = 61
    rpe_distance_m: float = 1.0
    rpe_interval_s: float = 10.0
    erroneous_link_m: float = 0.20
    coverage_m: float = 0.05
    sample_step_m: float = 0.01

    @property
    def lc_correct_m(self) -> float:
        return self.match_radius_m + self.noise_radius_m


@dataclass(frozen=True)
class Alignment:
    """x_aligned = scale * R @ x + t; R (2, 2) rotation, t (2,) m."""

    rotation: np.ndarray
    translation: np.ndarray
    scale: float

    def apply(self, xy: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(xy) @ self.rotation.T + self.translation


def align(src: np.ndarray, dst: np.ndarray, with_scale: bool = False) -> Alignment:
    """Least-squares rotation + translation (+ scale if asked) taking src (N, 2) onto dst (N, 2) (Umeyama).

    Reflections are not allowed: a mirrored map is a wrong map.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 2 or len(src) < 2:
        raise ValueError(f"align needs two (N >= 2, 2) arrays of equal shape, got {src.shape} and {dst.shape}")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise ValueError("align got NaN or inf positions (a diverged map or a gap in the reference)")
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)
    u, sing, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    fix = np.diag([1.0, d])
    rotation = u @ fix @ vt
    var_s = np.mean(np.sum(a * a, axis=1))
    scale = float(np.sum(sing * np.diag(fix)) / var_s) if with_scale and var_s > 0 else 1.0
    translation = mu_d - scale * rotation @ mu_s
    return Alignment(rotation, translation, scale)


def _errors(err_m: np.ndarray, prefix: str) -> dict[str, float]:
    return {f"{prefix}_mae_cm": 100 * float(err_m.mean()), f"{prefix}_rmse_cm": 100 * float(np.sqrt(np.mean(err_m**2))),
            f"{prefix}_median_cm": 100 * float(np.median(err_m))}


def relative_error(t: np.ndarray, est: np.ndarray, ref: np.ndarray, distance_m: float | None = None,
                   interval_s: float | None = None) -> float:
    """Mean translation error (m) of the displacement between step i and the first step j after it at which
    the true path length has grown by distance_m (or the time by interval_s); NaN when no pair exists."""
    key = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ref, axis=0), axis=1))]) if distance_m else t
    j = np.searchsorted(key, key + (distance_m or interval_s) - 1e-9, side="left")  # 1e-9: rounding of the cumsum
    i = np.flatnonzero(j < len(key))
    if len(i) == 0:
        return float("nan")
    j = j[i]
    return float(np.linalg.norm((est[j] - est[i]) - (ref[j] - ref[i]), axis=1).mean())


def trajectory_scores(t: np.ndarray, est: np.ndarray, ref: np.ndarray, cfg: EvalConfig = EvalConfig()) -> dict[str, float]:
    """The scores of one trajectory est (N, 2) m against ref (N, 2) m at times t (N,) s (see the module doc)."""
    est = np.asarray(est, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    rigid = align(est, ref)
    similarity = align(est, ref, with_scale=True)
    out = {**_errors(np.linalg.norm(est - ref, axis=1), "world"),
           **_errors(np.linalg.norm(rigid.apply(est) - ref, axis=1), "rigid"),
           **_errors(np.linalg.norm(similarity.apply(est) - ref, axis=1), "similarity"),
           "scale_factor": similarity.scale,
           "rotation_deg": float(np.degrees(np.arctan2(rigid.rotation[1, 0], rigid.rotation[0, 0])))}
    out["rpe_m_cm"] = 100 * relative_error(t, est, ref, distance_m=cfg.rpe_distance_m)
    out["rpe_10s_cm"] = 100 * relative_error(t, est, ref, interval_s=cfg.rpe_interval_s)
    return out


def revisit_events(t: np.ndarray, ref: np.ndarray, cfg: EvalConfig = EvalConfig()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Entries into places (squares of cfg.place_bin_m): entry step (E,), whether it is a revisit event (the
    place was last left at least cfg.lc_min_gap_s before; (E,) bool), and the step the stay ends at (E,),
    extended to at least cfg.event_window_s after the entry."""
    cell = np.floor(np.asarray(ref) / cfg.place_bin_m).astype(np.int64)
    key = cell[:, 0] * 1_000_003 + cell[:, 1]
    entry = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    stay_end = np.r_[entry[1:] - 1, len(key) - 1]
    revisit = np.zeros(len(entry), dtype=bool)
    left_at: dict[int, float] = {}
    for k, (i, last) in enumerate(zip(entry, stay_end)):
        before = left_at.get(int(key[i]))
        revisit[k] = before is not None and t[i] - before >= cfg.lc_min_gap_s
        left_at[int(key[i])] = t[last]
    end = np.maximum(stay_end, np.searchsorted(t, t[entry] + cfg.event_window_s, side="right") - 1)
    return entry, revisit, end


def _recalled(entry: np.ndarray, end: np.ndarray, hits: np.ndarray) -> np.ndarray:
    """(E,) bool: some step of `hits` (sorted step indices) lies in [entry, end]."""
    if len(hits) == 0:
        return np.zeros(len(entry), dtype=bool)
    first = np.searchsorted(hits, entry, side="left")
    return (first < len(hits)) & (hits[np.minimum(first, len(hits) - 1)] <= end)


def closure_events(t: np.ndarray, ref: np.ndarray, closure_step: np.ndarray, matched_step: np.ndarray,
                   cfg: EvalConfig = EvalConfig()) -> dict[str, float]:
    """Precision and recall of the SLAM's loop-closure events.

    closure_step (C,): steps at which an old view cell was re-activated; matched_step (C,): the step that cell
    was made at. Only pairs at least cfg.lc_min_gap_s apart count."""
    closure_step = np.asarray(closure_step, dtype=np.int64)
    matched_step = np.asarray(matched_step, dtype=np.int64)
    keep = t[matched_step] <= t[closure_step] - cfg.lc_min_gap_s
    closure_step, matched_step = closure_step[keep], matched_step[keep]
    correct = np.linalg.norm(ref[closure_step] - ref[matched_step], axis=1) <= cfg.lc_correct_m
    entry, revisit, end = revisit_events(t, ref, cfg)
    recalled = _recalled(entry[revisit], end[revisit], np.sort(closure_step[correct]))
    return {"events": int(len(closure_step)), "correct": int(correct.sum()),
            "precision": float(correct.mean()) if len(correct) else float("nan"),
            "revisit_events": int(revisit.sum()),
            "recall": float(recalled.mean()) if revisit.any() else float("nan")}


def _best_earlier_match(t: np.ndarray, xy: np.ndarray, queries: np.ndarray, gap_s: float, chunk: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """For each query step, the nearest (in xy) step at least gap_s earlier: its index (-1: none) and distance (m)."""
    limit = np.searchsorted(t, t[queries] - gap_s, side="right")  # steps [0, limit) are early enough
    best = np.full(len(queries), -1)
    dist = np.full(len(queries), np.inf)
    for a in range(0, len(queries), chunk):
        q = queries[a:a + chunk]
        top = int(limit[a:a + chunk].max())
        if top == 0:
            continue
        d = np.linalg.norm(xy[None, :top] - xy[q][:, None], axis=2)
        d[np.arange(top)[None] >= limit[a:a + chunk][:, None]] = np.inf
        j = np.argmin(d, axis=1)
        dj = d[np.arange(len(q)), j]
        ok = np.isfinite(dj)
        best[a:a + chunk][ok], dist[a:a + chunk][ok] = j[ok], dj[ok]
    return best, dist


def place_recognition(t: np.ndarray, ref: np.ndarray, query_xy: np.ndarray, cfg: EvalConfig = EvalConfig()) -> dict:
    """Precision-recall of matching each place entry to its nearest earlier (>= lc_min_gap_s) moment in the
    view cells' input query_xy (N, 2) m, over match thresholds 0..cfg.pr_max_m. A query is accepted when that
    distance is within the threshold and correct when the two true positions are within cfg.lc_correct_m;
    precision = correct / accepted, recall = correct revisit events / revisit events.
    Returns thresholds_m, precision, recall (lists), recall_at_full_precision and its threshold."""
    entry, revisit, _ = revisit_events(t, ref, cfg)
    match, dist = _best_earlier_match(t, query_xy, entry, cfg.lc_min_gap_s)
    true_gap = np.where(match >= 0, np.linalg.norm(ref[entry] - ref[np.maximum(match, 0)], axis=1), np.inf)
    good = true_gap <= cfg.lc_correct_m
    thresholds = np.linspace(0.0, cfg.pr_max_m, cfg.pr_points)
    accepted = dist[None] <= thresholds[:, None]
    n_acc = accepted.sum(axis=1)
    n_ok = (accepted & good).sum(axis=1)
    precision = np.where(n_acc > 0, n_ok / np.maximum(n_acc, 1), np.nan)
    n_rev = int(revisit.sum())
    recall = (accepted & good & revisit).sum(axis=1) / n_rev if n_rev else np.full(len(thresholds), np.nan)
    perfect = np.flatnonzero((n_acc > 0) & (n_ok == n_acc))
    k = perfect[np.argmax(recall[perfect])] if len(perfect) else -1
    return {"thresholds_m": thresholds.tolist(), "precision": precision.tolist(), "recall": recall.tolist(),
            "revisit_events": n_rev, "queries": int(len(entry)),
            "recall_at_full_precision": float(recall[k]) if k >= 0 else 0.0,
            "full_precision_threshold_m": float(thresholds[k]) if k >= 0 else float("nan")}


def _sample_segments(a: np.ndarray, b: np.ndarray, step: float, max_points: int | None = None) -> np.ndarray:
    """Points every `step` m along segments a[k] -> b[k] ((K, 2) each), ends included; a segment that would
    need more than max_points + 1 points gets max_points + 1 evenly spaced ones (a coarser step)."""
    pts = []
    for p, q in zip(a, b):
        n = max(int(np.ceil(np.linalg.norm(q - p) / step)), 1)
        f = np.linspace(0.0, 1.0, (n if max_points is None else min(n, max_points)) + 1)[:, None]
        pts.append(p + f * (q - p))
    return np.concatenate(pts) if pts else np.zeros((0, 2))


def map_shape(node_xy: np.ndarray, link_src: np.ndarray, link_dst: np.ndarray, maze: Maze, cfg: EvalConfig = EvalConfig()) -> dict[str, float]:
    """How well the (already aligned) map's links lie on the true skeleton.

    link_to_skeleton_cm: mean distance from points along the links to the skeleton.
    skeleton_coverage: fraction of skeleton points with a link point within cfg.coverage_m.
    A link longer than the maze's bounding-box diagonal (a map blown up by huge decode errors) is sampled at
    the points that diagonal needs, spread over its length, so the work is bounded by the maze size.
    """
    link_src = np.asarray(link_src, dtype=np.int64)
    link_dst = np.asarray(link_dst, dtype=np.int64)
    if len(link_src) == 0:
        return {"link_to_skeleton_cm": float("nan"), "skeleton_coverage": 0.0}
    x0, y0, x1, y1 = maze.bbox
    max_points = max(int(np.ceil(np.hypot(x1 - x0, y1 - y0) / cfg.sample_step_m)), 1)
    link_pts = _sample_segments(node_xy[link_src], node_xy[link_dst], cfg.sample_step_m, max_points)
    to_skeleton = maze.project(link_pts).distance
    skel_pts = _sample_segments(maze.nodes[maze.edges[:, 0]], maze.nodes[maze.edges[:, 1]], cfg.sample_step_m)
    near, _ = cKDTree(link_pts).query(skel_pts)
    return {
        "link_to_skeleton_cm": 100 * float(to_skeleton.mean()),
        "skeleton_coverage": float(np.mean(near <= cfg.coverage_m)),
    }


def _graph_counts(n_nodes: int, src: np.ndarray, dst: np.ndarray) -> tuple[int, int]:
    """Junctions (nodes of degree >= 3) and independent cycles (edges - nodes + components) of an undirected
    graph without self-loops or repeated edges."""
    pairs = {(min(a, b), max(a, b)) for a, b in zip(src.tolist(), dst.tolist()) if a != b}
    degree = np.zeros(n_nodes, dtype=np.int64)
    for a, b in pairs:
        degree[a] += 1
        degree[b] += 1
    parent = list(range(n_nodes))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a, b in pairs:
        parent[root(a)] = root(b)
    components = len({root(i) for i in range(n_nodes)})
    return int(np.sum(degree >= 3)), len(pairs) - n_nodes + components


def map_topology(node_xy: np.ndarray, link_src: np.ndarray, link_dst: np.ndarray, maze: Maze, merge_m: float = 0.10) -> dict:
    """Junctions and independent cycles of the map graph against the maze's.

    Nodes are merged greedily in creation order: each node joins the first earlier cluster whose seed node lies
    within merge_m (m; default 10 cm) of it, else seeds a new cluster; links then join clusters."""
    node_xy = np.asarray(node_xy, dtype=np.float64)
    cluster = np.full(len(node_xy), -1, dtype=np.int64)
    seeds: list[int] = []
    for i, p in enumerate(node_xy):
        if seeds:
            d = np.linalg.norm(node_xy[seeds] - p, axis=1)
            near = np.flatnonzero(d <= merge_m)
            if len(near):
                cluster[i] = near[0]
                continue
        cluster[i] = len(seeds)
        seeds.append(i)
    src = cluster[np.asarray(link_src, dtype=np.int64)]
    dst = cluster[np.asarray(link_dst, dtype=np.int64)]
    junctions, cycles = _graph_counts(len(seeds), src, dst)
    maze_junctions, maze_cycles = _graph_counts(len(maze.nodes), maze.edges[:, 0], maze.edges[:, 1])
    return {"merge_m": merge_m, "map_nodes_merged": len(seeds), "map_junctions": junctions, "map_cycles": cycles,
            "maze_junctions": maze_junctions, "maze_cycles": maze_cycles,
            "right_topology": bool(junctions == maze_junctions and cycles == maze_cycles)}


def erroneous_links(link_src: np.ndarray, link_dst: np.ndarray, node_ref_xy: np.ndarray, node_step: np.ndarray | None = None,
                    cfg: EvalConfig = EvalConfig()) -> int:
    """Number of map links joining nodes whose true positions (at creation) are > cfg.erroneous_link_m apart.

    With node_step (K,), the SLAM step each node was made at, a link between nodes made at consecutive steps
    is never counted: it is one step of odometry, however far the rat went in it (a gap in the decodes)."""
    link_src = np.asarray(link_src, dtype=np.int64)
    link_dst = np.asarray(link_dst, dtype=np.int64)
    if len(link_src) == 0:
        return 0
    far = np.linalg.norm(node_ref_xy[link_src] - node_ref_xy[link_dst], axis=1) > cfg.erroneous_link_m
    if node_step is not None:
        far &= np.abs(node_step[link_src] - node_step[link_dst]) != 1
    return int(np.sum(far))


#: The trajectories every run is scored on besides the SLAM's, by causality: the causal ones are compared
#: with the online SLAM pose, the offline ones with the final map (names as `baselines.baseline_trajectories`).
CAUSAL_BASELINES = ("decoded", "kalman_filter", "front_end")
OFFLINE_BASELINES = ("rts_smoother",)


def _valid(ref: np.ndarray) -> np.ndarray:
    valid = np.all(np.isfinite(ref), axis=1)
    if valid.sum() < 2:
        raise ValueError("fewer than two steps have a reference position: nothing to score")
    return valid


def score_trajectories(t: np.ndarray, trajectories: dict[str, np.ndarray], ref: np.ndarray,
                       cfg: EvalConfig = EvalConfig()) -> dict[str, dict]:
    """`trajectory_scores` of every (N, 2) trajectory in `trajectories` against ref (N, 2) over the steps
    that have a reference."""
    ref = np.asarray(ref, dtype=np.float64)
    valid = _valid(ref)
    return {name: trajectory_scores(t[valid], np.asarray(xy)[valid], ref[valid], cfg) for name, xy in trajectories.items()}


def evaluate_run(result, decodes: Decodes, maze: Maze | None, cfg: EvalConfig = EvalConfig()) -> dict:
    """Scores of one SLAM run (a `SlamResult`) against the decodes' reference: the online pose and the final
    map (`trajectory_scores`), the map's nodes (world frame and after the final map's rigid fit), links,
    closure events, the place-recognition curve of its view-cell input (when loop closure is on), and the map's
    shape on the skeleton."""
    ref_all = np.c_[decodes.ref_x, decodes.ref_y]
    valid = _valid(ref_all)
    renumber = np.full(len(ref_all), -1, dtype=np.int64)
    renumber[valid] = np.arange(valid.sum())
    t, ref = result.t[valid], ref_all[valid]
    out: dict = {"online": trajectory_scores(t, result.map_xy_online[valid], ref, cfg),
                 "final": trajectory_scores(t, result.map_xy[valid], ref, cfg), "scored_steps": int(valid.sum())}
    rigid = align(result.map_xy[valid], ref)
    node_xy = result.node_xy
    node_ref = ref_all[result.exp_step]
    node_ok = np.all(np.isfinite(node_ref), axis=1)
    out["nodes"] = {"count": int(len(node_xy))}
    if node_ok.sum() >= 2:
        world = np.linalg.norm(node_xy[node_ok] - node_ref[node_ok], axis=1)
        fitted = np.linalg.norm(rigid.apply(node_xy[node_ok]) - node_ref[node_ok], axis=1)
        out["nodes"].update({"world_mae_cm": 100 * float(world.mean()), "rigid_mae_cm": 100 * float(fitted.mean()),
                             "scale_factor": align(node_xy[node_ok], node_ref[node_ok], with_scale=True).scale})
    src, dst = np.asarray(result.link_source, dtype=np.int64), np.asarray(result.link_target, dtype=np.int64)
    scored = node_ok[src] & node_ok[dst]
    out["links"] = {"count": int(len(src)), "loop_closing": int(result.n_loop_links),
                    "erroneous": erroneous_links(src[scored], dst[scored], np.nan_to_num(node_ref), result.exp_step, cfg)}
    steps = np.flatnonzero(result.revisit & valid)
    matched = renumber[result.loop_closure_step[steps]]
    ok = matched >= 0
    events_cfg = replace(cfg, match_radius_m=result.config.get("match_distance_m", cfg.match_radius_m))
    out["loop_closure"] = closure_events(t, ref, renumber[steps[ok]], matched[ok], events_cfg)
    if result.config.get("loop_closure", True) and result.config.get("view_templates", "position") == "position":
        out["place_recognition"] = place_recognition(t, ref, result.template_xy[valid], events_cfg)
    if maze is not None:
        out["shape"] = map_shape(rigid.apply(node_xy), src, dst, maze, cfg)
    out["alignment"] = {"rotation": rigid.rotation.tolist(), "translation_m": rigid.translation.tolist()}
    out["runtime_s"] = float(result.timings.get("total_s", float("nan")))
    out["reseeds"] = int(result.n_reseeds)
    return out


def comparison(baselines: dict[str, dict], mode: dict, metric: str = "world_mae_cm") -> dict:
    """The two questions the bench exists for, on `metric`: does the online SLAM pose beat the best causal
    baseline, and does the final map beat the best offline one (each given exactly the SLAM's decodes)?"""
    out = {}
    for label, slam_key, names in (("online_vs_causal", "online", CAUSAL_BASELINES), ("final_vs_offline", "final", OFFLINE_BASELINES)):
        present = [n for n in names if n in baselines]
        if not present:
            continue
        best = min(present, key=lambda n: baselines[n][metric])
        slam = mode[slam_key][metric]
        out[label] = {"metric": metric, "slam": slam, "best_baseline": best, "baseline": baselines[best][metric],
                      "slam_better": bool(slam < baselines[best][metric])}
    return out


def score_run(results: dict, decodes: Decodes, maze: Maze | None, cfg: EvalConfig = EvalConfig(),
              main: str = "full") -> tuple[dict, dict[str, np.ndarray]]:
    """Every mode and every baseline of one decode stream, scored the same ways (see `brainslam_ti.evaluation.trajectory`):
    {'baselines': {name: scores}, 'kalman': its fitted noise, 'modes': {name: scores}, 'comparison': the
    `main` mode against the best causal and offline baselines}, and the baseline trajectories. The baselines
    get exactly the decodes the SLAM got; the front-end baseline is the `main` run's own front end."""
    trajectories, tracks = baseline_trajectories(decodes, results[main].front_xy)
    ref = np.c_[decodes.ref_x, decodes.ref_y]
    out = {"baselines": score_trajectories(decodes.t, trajectories, ref, cfg),
           "kalman": {"pos_sd_m": tracks.pos_sd_m, "vel_sd_mps": tracks.vel_sd_mps, "rejected": tracks.rejected},
           "modes": {name: evaluate_run(r, decodes, maze, cfg) for name, r in results.items()}}
    out["comparison"] = comparison(out["baselines"], out["modes"][main])
    return out, trajectories


#: One table of what a run reports, used by the `map` terminal table and the stress results:
#: column name -> (path inside a mode's scores, label, format). Trajectory columns apply to every trajectory.
TRAJECTORY_COLUMNS = {
    "world_mae_cm": ("MAE world", "{:.1f}"), "world_rmse_cm": ("RMSE world", "{:.1f}"),
    "rigid_mae_cm": ("MAE rigid", "{:.1f}"), "rigid_rmse_cm": ("ATE rigid", "{:.1f}"),
    "scale_factor": ("scale", "{:.3f}"), "rpe_m_cm": ("RPE /1 m", "{:.1f}"), "rpe_10s_cm": ("RPE /10 s", "{:.1f}"),
}
MAP_COLUMNS = {
    "experiences": (("nodes", "count"), "experiences", "{:d}"),
    "links": (("links", "count"), "links", "{:d}"),
    "erroneous_links": (("links", "erroneous"), "erroneous links", "{:d}"),
    "closure_events": (("loop_closure", "events"), "closure events", "{:d}"),
    "precision": (("loop_closure", "precision"), "closure precision", "{:.3f}"),
    "recall": (("loop_closure", "recall"), "closure recall", "{:.3f}"),
    "recall_at_full_precision": (("place_recognition", "recall_at_full_precision"), "recall @ 100 % precision", "{:.3f}"),
    "link_to_skeleton_cm": (("shape", "link_to_skeleton_cm"), "link-to-skeleton (cm)", "{:.1f}"),
    "skeleton_coverage": (("shape", "skeleton_coverage"), "skeleton covered", "{:.2f}"),
    "runtime_s": (("runtime_s",), "runtime (s)", "{:.1f}"),
}


def lookup(d: dict, path: tuple):
    """d[path[0]][path[1]]...; None where a key is missing."""
    for key in path:
        d = d.get(key) if isinstance(d, dict) else None
    return d


def flat_row(mode: dict, baselines: dict[str, dict] | None = None) -> dict:
    """One flat row of a mode's scores (`online_*`, `final_*` trajectory columns and MAP_COLUMNS) plus, with
    baselines, `<baseline>_<column>` for each: the stress bench's results.csv row."""
    row = {f"{part}_{c}": mode[part][c] for part in ("online", "final") for c in TRAJECTORY_COLUMNS}
    row.update({name: lookup(mode, path) for name, (path, _, _) in MAP_COLUMNS.items()})
    for name, scores in (baselines or {}).items():
        row.update({f"{name}_{c}": scores[c] for c in TRAJECTORY_COLUMNS})
    return row


def flat_columns(baselines=CAUSAL_BASELINES + OFFLINE_BASELINES) -> list[str]:
    """The keys of `flat_row` with those baselines, in order."""
    return ([f"{part}_{c}" for part in ("online", "final") for c in TRAJECTORY_COLUMNS] + list(MAP_COLUMNS)
            + [f"{name}_{c}" for name in baselines for c in TRAJECTORY_COLUMNS])


def _cell(value, fmt: str) -> str:
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return "-"
    return fmt.format(value)


def format_metrics(metrics: dict) -> str:
    """The terminal tables of a `map` run (cm unless stated): every trajectory with the same columns, causal
    ones beside the online SLAM poses and offline ones beside the final maps; then the maps per mode."""
    modes, base = metrics.get("modes", {}), metrics.get("baselines", {})
    head = f"{'':<28}" + "".join(f"{label:>12}" for label, _ in TRAJECTORY_COLUMNS.values())
    lines = [f"{metrics['source']['decoder']} decodes, {metrics['steps']} steps over {metrics['duration_s']:.0f} s "
             f"({metrics['segment']} segment); world = no alignment, rigid = after a rigid fit"]

    def block(title: str, rows: list[tuple[str, dict]]) -> None:
        lines.extend(["", title, head])
        for name, scores in rows:
            lines.append(f"{name:<28}" + "".join(f"{_cell(scores.get(c), fmt):>12}" for c, (_, fmt) in TRAJECTORY_COLUMNS.items()))

    block("causal (online) estimates", [(n, base[n]) for n in CAUSAL_BASELINES if n in base]
          + [(f"{m} (online)", s["online"]) for m, s in modes.items() if "online" in s])
    block("offline estimates", [(n, base[n]) for n in OFFLINE_BASELINES if n in base]
          + [(f"{m} (final map)", s["final"]) for m, s in modes.items() if "final" in s])
    names = list(modes)
    lines.extend(["", f"{'maps':<28}" + "".join(f"{n:>16}" for n in names)])
    for path, label, fmt in MAP_COLUMNS.values():
        cells = [_cell(lookup(modes[n], path), fmt) for n in names]
        if any(c != "-" for c in cells):
            lines.append(f"{label:<28}" + "".join(f"{c:>16}" for c in cells))
    for label, c in metrics.get("comparison", {}).items():
        verdict = "beats" if c["slam_better"] else "does not beat"
        lines.append(f"{label.replace('_', ' ')}: SLAM {c['slam']:.1f} cm {verdict} {c['best_baseline']} "
                     f"{c['baseline']:.1f} cm ({c['metric']})")
    return "\n".join(lines)
