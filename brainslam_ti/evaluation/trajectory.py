"""Trajectory scores: every trajectory (SLAM online, SLAM final, each baseline) scored the same ways.

One set of columns for all of them (`trajectory_scores`):
  world_*   error in the world frame as estimated, no alignment (MAE, RMSE, median; cm);
  rigid_*   error after the least-squares rigid fit onto the reference (rigid_rmse_cm is the ATE of evo);
  similarity_*  error after the least-squares similarity fit (rotation, translation, scale): a map whose
            scale comes from odometry alone (a novel maze) is scored on its shape;
  scale_factor  the extra scale a similarity fit would still apply (> 1: the estimate is too small);
  rpe_m_cm, rpe_10s_cm  relative position error: mean |(est[j] - est[i]) - (ref[j] - ref[i])| (cm, world frame,
            translation only) over pairs with 1 m of true travel (cfg.rpe_distance_m) or 10 s
            (cfg.rpe_interval_s) between them: drift per metre travelled and per 10 s.
Steps whose reference is NaN (tracking dropouts) are left out of every metric. Units inside: m, s; reports cm.
"""

from __future__ import annotations

import numpy as np

from ..geometry import align
from .config import EvalConfig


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


def valid_reference(ref: np.ndarray) -> np.ndarray:
    """(N,) bool: the steps whose reference (N, 2) is finite; at least two or ValueError."""
    valid = np.all(np.isfinite(ref), axis=1)
    if valid.sum() < 2:
        raise ValueError("fewer than two steps have a reference position: nothing to score")
    return valid


def score_trajectories(t: np.ndarray, trajectories: dict[str, np.ndarray], ref: np.ndarray,
                       cfg: EvalConfig = EvalConfig()) -> dict[str, dict]:
    """`trajectory_scores` of every (N, 2) trajectory in `trajectories` against ref (N, 2) over the steps
    that have a reference."""
    ref = np.asarray(ref, dtype=np.float64)
    valid = valid_reference(ref)
    return {name: trajectory_scores(t[valid], np.asarray(xy)[valid], ref[valid], cfg) for name, xy in trajectories.items()}
