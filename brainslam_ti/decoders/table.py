"""The decoder table (paper Table 1): location / direction / speed MAE beside a baseline and a control on the
same windows.

Baseline: a ridge-regression decoder on log band power (each window's normalised log power averaged over
four equal time blocks, one weight per block, band and channel); `knn_decodes`, a k-nearest-neighbour decoder on
the same band power, is a second baseline (not in the table). Control (when run, see
`brainslam_ti.decoders.control`): the CNN trained the same way on time-shifted training labels. Direction
errors count only windows whose reference speed is at least `min_speed` (the direction is undefined at rest).
"""

from __future__ import annotations

import numpy as np

from .ridge import RidgeFit, fit_ridge
from ..features.band_power import band_power, equal_blocks
from ..geometry import angle_error, direction_of
from .decodes import Decodes
from ..features.compute import Features, split_tail
from ..recording.maze import DIRECTION_NAMES, direction_class

#: Location / direction / speed MAE the paper reports for its three rats (cm, deg, cm/s).
PAPER_RESULTS = {"location_mae_cm": (2.188, 1.641, 1.849), "direction_mae_deg": (7.816, 6.997, 12.354), "speed_mae_cm_s": (0.486, 0.316, 1.487)}
RIDGE_BLOCKS = 4
_RIDGE_ALPHAS = np.logspace(-3, 3, 13)
_RIDGE_MAX_TRAIN = 20_000


def moving_classes(direction: np.ndarray, moving: np.ndarray) -> np.ndarray:
    """(N,) int8 cardinal class of each direction where `moving`, -1 elsewhere (see maze.direction_class)."""
    out = np.full(len(direction), -1, dtype=np.int8)
    out[moving] = direction_class(direction[moving])
    return out


def errors(decodes: Decodes, min_speed: float = 0.05) -> dict:
    """MAEs of a decode stream against its reference, over steps whose reference is finite.

    location_mae_cm (mean Euclidean distance), location_median_cm, direction_mae_deg (moving steps only),
    direction_mae_deg_by_class (per reference cardinal class), speed_mae_cm_s, n_scored, n_moving; for decodes
    with a position s.d., sd_coverage (`sd_coverage`).
    """
    if not decodes.has_reference or decodes.ref_speed is None or decodes.ref_direction is None:
        raise ValueError("the decodes carry no reference to score against")
    ok = np.isfinite(decodes.ref_x) & np.isfinite(decodes.ref_y) & np.isfinite(decodes.ref_speed) & np.isfinite(decodes.ref_direction)
    if not ok.any():
        raise ValueError("no decode has a finite reference")
    dist = np.hypot(decodes.x - decodes.ref_x, decodes.y - decodes.ref_y)[ok]
    moving = ok & (np.nan_to_num(decodes.ref_speed) >= min_speed)
    derr = np.degrees(angle_error(decodes.direction, decodes.ref_direction))
    classes = moving_classes(decodes.ref_direction, moving)
    by_class = {name: (float(derr[classes == k].mean()) if np.any(classes == k) else None) for k, name in enumerate(DIRECTION_NAMES)}
    out = {
        "location_mae_cm": float(100 * dist.mean()),
        "location_median_cm": float(100 * np.median(dist)),
        "direction_mae_deg": float(derr[moving].mean()) if moving.any() else None,
        "direction_mae_deg_by_class": by_class,
        "speed_mae_cm_s": float(100 * np.abs(decodes.speed - decodes.ref_speed)[ok].mean()),
        "n_scored": int(ok.sum()),
        "n_moving": int(moving.sum()),
    }
    if decodes.has_sd:
        out["sd_coverage"] = sd_coverage(decodes, ok)
    return out


def sd_coverage(decodes: Decodes, keep: np.ndarray) -> dict:
    """Calibration of the predicted s.d. over the steps `keep`: per axis, the fraction of steps whose error lies
    within 1 and within 2 predicted s.d. (a calibrated Gaussian: 0.683 and 0.954), and the median s.d. (cm)."""
    out = {}
    for axis in ("x", "y"):
        err = np.abs(getattr(decodes, axis) - getattr(decodes, f"ref_{axis}"))[keep]
        sd = getattr(decodes, f"{axis}_sd")[keep]
        out[axis] = {"within_1sd": float(np.mean(err <= sd)), "within_2sd": float(np.mean(err <= 2 * sd)),
                     "median_sd_cm": float(100 * np.median(sd))}
    return out


def band_power_summary(features: Features, idx: np.ndarray, blocks: int = RIDGE_BLOCKS) -> np.ndarray:
    """(len(idx), blocks * F * C) float64: normalised log power of each window averaged over `blocks` time blocks."""
    return band_power(features, idx, equal_blocks(features.config.window_frames, blocks)).astype(np.float64)


def _ridge_targets(features: Features, idx: np.ndarray) -> np.ndarray:
    lab = features.labels
    return np.column_stack([lab.x[idx], lab.y[idx], lab.speed[idx], np.cos(lab.direction[idx]), np.sin(lab.direction[idx])])


def ridge_decoder(features: Features, eval_idx: np.ndarray) -> Decodes:
    """Ridge regression from block-averaged log band power to (x, y, speed, cos, sin) of the direction
    (`fit_ridge_baseline`), decoding windows eval_idx (`ridge_decodes`)."""
    return ridge_decodes(fit_ridge_baseline(features), features, eval_idx)


def fit_ridge_baseline(features: Features, blocks: int = RIDGE_BLOCKS) -> RidgeFit:
    """The ridge baseline fitted on the session's training windows with valid labels (at most 20 000, evenly
    spaced); the regularisation of each output is chosen on the trailing 10 % of them (fitted on the earlier
    windows that share no LFP with those, `split_tail`), then refitted on all."""
    train = features.train_idx[features.labels.valid[features.train_idx]]
    if len(train) > _RIDGE_MAX_TRAIN:
        train = train[np.linspace(0, len(train) - 1, _RIDGE_MAX_TRAIN).round().astype(np.int64)]
    head, tail = split_tail(features, train, 0.1)
    if len(head) == 0 or len(tail) == 0:
        raise ValueError("too few training windows to choose the ridge regularisation")
    fit, val = slice(0, len(head)), slice(len(train) - len(tail), None)  # head is a prefix of train, tail a suffix
    return fit_ridge(band_power_summary(features, train, blocks), _ridge_targets(features, train), fit, val, _RIDGE_ALPHAS)


def ridge_decodes(model: RidgeFit, features: Features, eval_idx: np.ndarray, blocks: int = RIDGE_BLOCKS) -> Decodes:
    """Decodes of windows eval_idx by a fitted ridge baseline, with the session's labels as reference."""
    pred = model.predict(band_power_summary(features, eval_idx, blocks))
    lab = features.labels
    return Decodes(
        t=features.t[eval_idx],
        x=pred[:, 0],
        y=pred[:, 1],
        speed=np.maximum(pred[:, 2], 0.0),
        direction=direction_of(pred[:, 3], pred[:, 4]),
        ref_x=lab.x[eval_idx],
        ref_y=lab.y[eval_idx],
        ref_speed=lab.speed[eval_idx],
        ref_direction=lab.direction[eval_idx],
    )


#: Neighbour counts the kNN baseline chooses from (on the trailing 10 % of its training windows).
KNN_KS = (1, 3, 10, 30, 100)
_KNN_BATCH = 256


def nearest(train: np.ndarray, query: np.ndarray, k: int) -> np.ndarray:
    """(len(query), k) row indices of each query row's k nearest train rows (Euclidean; float64), nearest first."""
    k = min(k, len(train))
    sq = np.sum(train * train, axis=1)
    out = np.empty((len(query), k), dtype=np.int64)
    for start in range(0, len(query), _KNN_BATCH):
        q = query[start : start + _KNN_BATCH]
        d2 = sq[None, :] - 2.0 * (q @ train.T) + np.sum(q * q, axis=1)[:, None]
        part = np.argpartition(d2, k - 1, axis=1)[:, :k]
        order = np.argsort(np.take_along_axis(d2, part, axis=1), axis=1, kind="stable")
        out[start : start + len(q)] = np.take_along_axis(part, order, axis=1)
    return out


def _knn_predict(labels: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """(M, 5) mean of the neighbours' rows of labels (x, y, speed, cos, sin of the direction)."""
    return labels[neighbours].mean(axis=1)


def knn_decodes(features: Features, eval_idx: np.ndarray, blocks: int = RIDGE_BLOCKS, ks: tuple[int, ...] = KNN_KS) -> Decodes:
    """The k-nearest-neighbour baseline on band power: each window of eval_idx is decoded as the mean x, y, speed
    and (circular) direction of the k training windows (valid labels, at most 20 000 evenly spaced) whose
    block-averaged normalised log band power (`band_power_summary`, Euclidean) lies nearest. k: the one of ks
    with the least location MAE on the trailing 10 % of the training windows, their neighbours taken from the
    earlier windows that share no LFP with them (`split_tail`); then neighbours from all training windows."""
    train = features.train_idx[features.labels.valid[features.train_idx]]
    if len(train) > _RIDGE_MAX_TRAIN:
        train = train[np.linspace(0, len(train) - 1, _RIDGE_MAX_TRAIN).round().astype(np.int64)]
    head, tail = split_tail(features, train, 0.1)
    if len(head) == 0 or len(tail) == 0:
        raise ValueError("too few training windows to choose the kNN's neighbour count")
    x = band_power_summary(features, train, blocks)
    y = _ridge_targets(features, train)
    n_head = len(head)  # head is a prefix of train, tail a suffix
    neighbours = nearest(x[:n_head], x[len(train) - len(tail) :], max(ks))
    truth = y[len(train) - len(tail) :, :2]
    loss = [np.mean(np.hypot(*(_knn_predict(y[:n_head], neighbours[:, :k])[:, :2] - truth).T)) for k in ks]
    k = ks[int(np.argmin(loss))]
    pred = _knn_predict(y, nearest(x, band_power_summary(features, eval_idx, blocks), k))
    lab = features.labels
    return Decodes(t=features.t[eval_idx], x=pred[:, 0], y=pred[:, 1], speed=pred[:, 2], direction=direction_of(pred[:, 3], pred[:, 4]),
                   ref_x=lab.x[eval_idx], ref_y=lab.y[eval_idx], ref_speed=lab.speed[eval_idx], ref_direction=lab.direction[eval_idx])


def against_truth(decodes: Decodes, features: Features, idx: np.ndarray) -> Decodes | None:
    """The same decodes with the synthetic ground truth as reference, or None without truth."""
    if not features.truth:
        return None
    tr = features.truth
    return Decodes(
        t=decodes.t, x=decodes.x, y=decodes.y, speed=decodes.speed, direction=decodes.direction,
        ref_x=tr["x"][idx], ref_y=tr["y"][idx], ref_speed=tr["speed"][idx], ref_direction=tr["direction"][idx],
    )


def decoder_table(decodes: Decodes, features: Features | None = None, idx: np.ndarray | None = None, control: Decodes | None = None) -> dict:
    """The decoder table (JSON-able): 'cnn' errors; with the features and window indices of the decodes the
    'ridge' baseline on the same windows and 'cnn_vs_truth' on synthetic sessions; with `control` (decodes of
    the same steps by the time-shifted-label control) a 'time_shifted' row."""
    min_speed = features.config.min_speed_mps if features is not None else 0.05
    table: dict = {"n_windows": len(decodes), "min_speed_for_direction_mps": min_speed, "cnn": errors(decodes, min_speed)}
    if features is not None and idx is not None:
        if len(idx) != len(decodes):
            raise ValueError(f"{len(idx)} window indices for {len(decodes)} decodes")
        table["ridge"] = errors(ridge_decoder(features, idx), min_speed)
        truth = against_truth(decodes, features, idx)
        if truth is not None:
            table["cnn_vs_truth"] = errors(truth, min_speed)
    if control is not None:
        if not np.array_equal(control.t, decodes.t):
            raise ValueError("the control's decodes are not at the times of the decodes")
        table["time_shifted"] = errors(control, min_speed)
    table["paper"] = {k: list(v) for k, v in PAPER_RESULTS.items()}
    return table


def format_table(table: dict) -> str:
    """The table as aligned text (cm, deg, cm/s)."""
    rows = [("CNN", "cnn"), ("CNN + causal track filter", "track_filter"), ("ridge on log band power", "ridge"), ("time-shifted labels", "time_shifted"), ("CNN vs ground truth", "cnn_vs_truth")]

    def cell(v: float | None) -> str:
        return "-" if v is None else f"{v:.2f}"

    lines = [f"{'':<26}{'location MAE cm':>16}{'direction MAE deg':>19}{'speed MAE cm/s':>16}{'windows':>9}"]
    for label, key in rows:
        if key in table:
            r = table[key]
            lines.append(f"{label:<26}{cell(r['location_mae_cm']):>16}{cell(r['direction_mae_deg']):>19}{cell(r['speed_mae_cm_s']):>16}{r['n_scored']:>9}")
    p = table["paper"]
    lines.append(
        f"{'paper (3 rats)':<26}{min(p['location_mae_cm']):>7.2f} - {max(p['location_mae_cm']):<6.2f}"
        f"{min(p['direction_mae_deg']):>10.1f} - {max(p['direction_mae_deg']):<6.1f}{min(p['speed_mae_cm_s']):>7.2f} - {max(p['speed_mae_cm_s']):<6.2f}"
    )
    cov = table.get("cnn", {}).get("sd_coverage")
    if cov:
        lines.append("CNN errors within 1 / 2 predicted s.d. (Gaussian 0.68 / 0.95): "
                     + ", ".join(f"{a} {cov[a]['within_1sd']:.2f} / {cov[a]['within_2sd']:.2f}" for a in ("x", "y")))
    return "\n".join(lines)
