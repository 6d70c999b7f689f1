"""SLAM metrics: trajectory alignment, MAE / ATE, map scale and shape, loop-closure precision and recall.

Everything here works on plain arrays (metres, seconds) so it does not depend on how the map was built.
Reports convert to centimetres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .maze import Maze


@dataclass(frozen=True)
class EvalConfig:
    """Thresholds of the metrics (metres, seconds).

    lc_correct_m: a loop closure is correct when the true positions of its two moments are within this.
    lc_min_gap_s: only a match to a moment at least this long before counts as a loop closure (and as a true
        revisit), so that lingering on one template is not a "closure".
    erroneous_link_m: a map link joining places further apart than this in truth is erroneous (paper: 20 cm).
    coverage_m: a skeleton point is covered when a map link passes within this (5 cm).
    sample_step_m: spacing of the points sampled along links and along the skeleton.
    """

    lc_correct_m: float = 0.10
    lc_min_gap_s: float = 10.0
    erroneous_link_m: float = 0.20
    coverage_m: float = 0.05
    sample_step_m: float = 0.01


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


def trajectory_errors(est: np.ndarray, ref: np.ndarray) -> dict[str, float]:
    """Rigidly align est (N, 2) to ref (N, 2); MAE and RMSE (ATE) in cm, and the similarity scale factor.

    scale_factor > 1 means the estimate must be enlarged to fit the truth (the map shrank).
    """
    rigid = align(est, ref)
    err = np.linalg.norm(rigid.apply(est) - ref, axis=1)
    sim = align(est, ref, with_scale=True)
    return {
        "mae_cm": 100 * float(err.mean()),
        "rmse_cm": 100 * float(np.sqrt(np.mean(err**2))),
        "median_cm": 100 * float(np.median(err)),
        "scale_factor": sim.scale,
        "rotation_deg": float(np.degrees(np.arctan2(rigid.rotation[1, 0], rigid.rotation[0, 0]))),
    }


def _sample_segments(a: np.ndarray, b: np.ndarray, step: float) -> np.ndarray:
    """Points every `step` m along segments a[k] -> b[k] ((K, 2) each), ends included."""
    pts = []
    for p, q in zip(a, b):
        n = max(int(np.ceil(np.linalg.norm(q - p) / step)), 1)
        f = np.linspace(0.0, 1.0, n + 1)[:, None]
        pts.append(p + f * (q - p))
    return np.concatenate(pts) if pts else np.zeros((0, 2))


def map_shape(node_xy: np.ndarray, link_src: np.ndarray, link_dst: np.ndarray, maze: Maze, cfg: EvalConfig = EvalConfig()) -> dict[str, float]:
    """How well the (already aligned) map's links lie on the true skeleton.

    link_to_skeleton_cm: mean distance from points along the links to the skeleton.
    skeleton_coverage: fraction of skeleton points with a link point within cfg.coverage_m.
    """
    link_src = np.asarray(link_src, dtype=np.int64)
    link_dst = np.asarray(link_dst, dtype=np.int64)
    if len(link_src) == 0:
        return {"link_to_skeleton_cm": float("nan"), "skeleton_coverage": 0.0}
    link_pts = _sample_segments(node_xy[link_src], node_xy[link_dst], cfg.sample_step_m)
    to_skeleton = maze.project(link_pts).distance
    skel_pts = _sample_segments(maze.nodes[maze.edges[:, 0]], maze.nodes[maze.edges[:, 1]], cfg.sample_step_m)
    near, _ = cKDTree(link_pts).query(skel_pts)
    return {
        "link_to_skeleton_cm": 100 * float(to_skeleton.mean()),
        "skeleton_coverage": float(np.mean(near <= cfg.coverage_m)),
    }


def true_revisits(t: np.ndarray, ref_xy: np.ndarray, cfg: EvalConfig = EvalConfig()) -> np.ndarray:
    """(N,) bool: the true position at step i is within cfg.lc_correct_m of a position at least
    cfg.lc_min_gap_s earlier."""
    t = np.asarray(t, dtype=np.float64)
    tree = cKDTree(ref_xy)
    out = np.zeros(len(t), dtype=bool)
    for i, nbrs in enumerate(tree.query_ball_point(ref_xy, cfg.lc_correct_m)):
        if nbrs:
            out[i] = t[min(nbrs)] <= t[i] - cfg.lc_min_gap_s
    return out


def loop_closure(t: np.ndarray, ref_xy: np.ndarray, matched_step: np.ndarray, cfg: EvalConfig = EvalConfig()) -> dict[str, float]:
    """Precision and recall of loop closures.

    matched_step (N,): for a step whose view cell was re-activated, the step at which that view cell was
    created; -1 otherwise. A loop closure is a match to a step at least cfg.lc_min_gap_s earlier; it is correct
    when the two true positions are within cfg.lc_correct_m. Recall is over true revisits (`true_revisits`).
    """
    t = np.asarray(t, dtype=np.float64)
    matched_step = np.asarray(matched_step, dtype=np.int64)
    ref_xy = np.asarray(ref_xy, dtype=np.float64)
    idx = np.flatnonzero(matched_step >= 0)
    idx = idx[t[matched_step[idx]] <= t[idx] - cfg.lc_min_gap_s]
    gap = np.linalg.norm(ref_xy[idx] - ref_xy[matched_step[idx]], axis=1)
    correct = gap <= cfg.lc_correct_m
    revisit = true_revisits(t, ref_xy, cfg)
    hit = np.zeros(len(t), dtype=bool)
    hit[idx[correct]] = True
    n_rev = int(revisit.sum())
    return {
        "closures": int(len(idx)),
        "correct": int(correct.sum()),
        "precision": float(correct.mean()) if len(idx) else float("nan"),
        "recall": float(np.sum(hit & revisit) / n_rev) if n_rev else float("nan"),
        "true_revisits": n_rev,
    }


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


def position_baseline(decoded_xy: np.ndarray, ref_xy: np.ndarray) -> dict[str, float]:
    """The trivial baseline beside every SLAM figure: error of the decoded positions themselves (cm), no SLAM."""
    err = np.linalg.norm(np.asarray(decoded_xy) - np.asarray(ref_xy), axis=1)
    return {"mae_cm": 100 * float(err.mean()), "rmse_cm": 100 * float(np.sqrt(np.mean(err**2)))}


def slam_metrics(
    t: np.ndarray,
    map_xy: np.ndarray,
    ref_xy: np.ndarray,
    decoded_xy: np.ndarray,
    node_xy: np.ndarray,
    node_step: np.ndarray,
    link_src: np.ndarray,
    link_dst: np.ndarray,
    matched_step: np.ndarray,
    maze: Maze | None,
    cfg: EvalConfig = EvalConfig(),
) -> dict:
    """All SLAM metrics of one run.

    t, map_xy, ref_xy, decoded_xy, matched_step: per SLAM step (N,) / (N, 2); node_xy (K, 2) map positions of
    the experiences and node_step (K,) the step each was created at; link_src / link_dst (L,) node indices.
    The trajectory alignment is also applied to the nodes, so their errors are in the same frame. Steps whose
    reference is NaN (tracking dropouts) are left out of every metric.
    """
    ref_xy = np.asarray(ref_xy, dtype=np.float64)
    node_step = np.asarray(node_step, dtype=np.int64)
    valid = np.all(np.isfinite(ref_xy), axis=1)
    if valid.sum() < 2:
        raise ValueError("fewer than two steps have a reference position: nothing to score")
    # steps without a reference (tracking dropouts) are left out of every metric
    renumber = np.full(len(ref_xy), -1, dtype=np.int64)
    renumber[valid] = np.arange(valid.sum())
    matched = np.asarray(matched_step, dtype=np.int64)[valid]
    matched = np.where(matched >= 0, renumber[np.maximum(matched, 0)], -1)
    t, map_xy, ref, decoded_xy = np.asarray(t)[valid], np.asarray(map_xy)[valid], ref_xy[valid], np.asarray(decoded_xy)[valid]
    out: dict = {"trajectory": trajectory_errors(map_xy, ref), "decoded_positions": position_baseline(decoded_xy, ref),
                 "scored_steps": int(valid.sum())}
    rigid = align(map_xy, ref)
    node_aligned = rigid.apply(node_xy)
    node_ref = ref_xy[node_step]
    node_ok = np.all(np.isfinite(node_ref), axis=1)
    if node_ok.sum() >= 2:
        node_err = np.linalg.norm(node_aligned[node_ok] - node_ref[node_ok], axis=1)
        out["nodes"] = {
            "count": int(len(node_xy)),
            "mae_cm": 100 * float(node_err.mean()),
            "rmse_cm": 100 * float(np.sqrt(np.mean(node_err**2))),
            "scale_factor": align(node_xy[node_ok], node_ref[node_ok], with_scale=True).scale,
        }
    link_src, link_dst = np.asarray(link_src, dtype=np.int64), np.asarray(link_dst, dtype=np.int64)
    scored = node_ok[link_src] & node_ok[link_dst] if len(link_src) else np.zeros(0, bool)
    out["links"] = {"count": int(len(link_src)),
                    "erroneous": erroneous_links(link_src[scored], link_dst[scored], np.nan_to_num(node_ref), node_step, cfg)}
    out["loop_closure"] = loop_closure(t, ref, matched, cfg)
    if maze is not None:
        out["shape"] = map_shape(node_aligned, link_src, link_dst, maze, cfg)
    out["alignment"] = {"rotation": rigid.rotation.tolist(), "translation_m": rigid.translation.tolist()}
    return out
