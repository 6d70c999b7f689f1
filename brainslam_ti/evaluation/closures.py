"""Loop closure as events.

A revisit event is the rat re-entering a place (a square of cfg.place_bin_m) it last left at least
cfg.lc_min_gap_s before; a closure event is a step at which the SLAM re-activated an old view cell
(`SlamResult.revisit`) made at least lc_min_gap_s earlier, correct when the true positions of the two moments are
within cfg.lc_correct_m (the view cells' match radius plus the decode noise radius). Precision is over closure
events, recall over revisit events (recalled: a correct closure event from the onset until the rat leaves the
place, or at least cfg.event_window_s). `place_recognition` sweeps the match threshold over the view cells'
input: the standard place-recognition precision-recall curve and its recall at 100 % precision.
Units: m, s.
"""

from __future__ import annotations

import numpy as np

from .config import EvalConfig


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
