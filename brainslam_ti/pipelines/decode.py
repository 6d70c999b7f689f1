"""The decode pipelines: decode a session with a trained CNN checkpoint (`decode`) or the spike decoder
(`decode-bayes`), write the decodes CSV and score the test windows into the decoder table (with the
time-shifted-label control if asked); the CNN's also draws its figures."""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..decoders.cnn.infer import as_decodes, load_for_decoding, predict
from ..decoders.control import control_decodes, train_shifted_control
from ..decoders.decodes import Decodes
from ..decoders.spikes.bayes import BayesConfig
from ..decoders.spikes.bayes import decoder_table as spike_decoder_table
from ..decoders.spikes.bayes import format_table as format_spike_table
from ..decoders.table import decoder_table, errors
from ..evaluation.baselines import track_filter
from ..features.compute import Features, window_indices
from ..outputs.decode_plots import direction_histograms, position_plot
from ..recording.maze import MazeError
from ..recording.session import Session, opened
from ..outputs.run_folder import write_json

log = logging.getLogger(__name__)


def write_decodes_csv(decodes: Decodes, path: str | Path) -> Path:
    """Write one row per decode (t, x, y, speed, direction, ref_*; s, m, m/s, rad) atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return decodes.to_csv(path)


def track_filtered(decodes: Decodes, features: Features) -> Decodes:
    """`decodes` (of windows of `features`, in time order) with x, y replaced by their causal track filter
    (`baselines.track_filter` on a maze fitted to the training windows' labels while the rat moves) and no s.d.;
    speed and direction are the decoder's. MazeFitError (a MazeError) when the training labels fit no track,
    ValueError for fewer than two decodes."""
    train = features.train_idx[features.moving[features.train_idx]]
    xy, maze = track_filter(decodes, np.column_stack([features.labels.x[train], features.labels.y[train]]))
    log.info("track filter on a maze fitted to %d training labels: %d corridors, %.2f m of track",
             len(train), len(maze.edges), maze.length)
    return replace(decodes, x=xy[:, 0], y=xy[:, 1], x_sd=None, y_sd=None)


def decode_and_score(
    session: Session | str | Path,
    model_path: str | Path,
    out_csv: str | Path,
    segment: str = "test",
    table_path: str | Path | None = None,
    plots: bool = True,
    seed: int = 0,
    progress: bool = True,
    controls: bool = False,
    control_steps: int | None = None,
    device: str = "cpu",
) -> tuple[Decodes, dict]:
    """Decode `segment` on `device`, write the decodes CSV, then score the test windows.

    Saves the decoder table as JSON (default: <out_csv stem>.table.json), with the direction histograms
    (<stem>.directions.png) and the position plot (<stem>.positions.png). The test part's causal track filter
    (`track_filtered`) goes to <stem>.track.csv and the table's 'track_filter' row (skipped, with a warning, when
    no maze fits the training labels). With `controls`, also trains the
    time-shifted-label control on the session's training windows (`train_shifted_control`: control_steps
    steps, default the model's; `seed` seeds it) into <stem>.control.pt and adds its row. Returns the decodes
    and the table (no 'cnn' row, and nothing written but the CSV, when the session has no labels). ValueError,
    before any work, when table_path is one of the files written beside out_csv.
    """
    out_csv = Path(out_csv)
    stem = out_csv.with_suffix("")
    track_csv = Path(f"{stem}.track.csv")
    if table_path is not None:
        beside = [out_csv, track_csv, *(Path(f"{stem}{suffix}") for suffix in (".control.pt", ".directions.png", ".positions.png"))]
        clash = next((p for p in beside if p.resolve() == Path(table_path).resolve()), None)
        if clash is not None:
            raise ValueError(f"the table {table_path} is {clash}, which decode writes beside {out_csv}; give the table another name")
    model, ckpt, features = load_for_decoding(session, model_path, progress, device)
    idx = window_indices(features, segment)
    decodes = as_decodes(features, idx, predict(model, features, idx, progress=progress))
    write_decodes_csv(decodes, out_csv)
    first_test = int(np.searchsorted(idx, features.test_idx[0]))
    test = decodes.slice(first_test, len(decodes))
    info = {
        "session": str(session if not isinstance(session, Session) else session.path or "<in memory>"),
        "model": str(model_path),
        "model_preset": ckpt["model_config"]["name"],
        "features": features.config.name,
        "trained_steps": ckpt["step"],
        "training_minutes": ckpt["elapsed_s"] / 60.0,
        "best_epoch": ckpt["best_epoch"],
        "segment_scored": "test",
        "step_s": features.config.hop_samples / features.fs,
    }
    if not features.labels.valid[features.test_idx].any():
        track_csv.unlink(missing_ok=True)  # not an earlier run's
        return decodes, info
    control = None
    if controls:
        ckpt_control = train_shifted_control(features, ckpt, f"{stem}.control.pt", control_steps, seed=seed, progress=progress)
        control = control_decodes(ckpt_control, features, features.test_idx)
        info["control"] = {**ckpt_control["control"], "model": f"{stem}.control.pt"}
    table = {**info, **decoder_table(test, features, features.test_idx, control)}
    try:
        tracked = track_filtered(test, features)
    except (MazeError, ValueError) as err:  # an open field, too little track, too few decodes: the row is optional
        log.warning("no track filter: %s", err)
        track_csv.unlink(missing_ok=True)  # not an earlier run's
    else:
        tracked.to_csv(track_csv)
        table["track_filter"] = {**errors(tracked, features.config.min_speed_mps), "decodes": str(track_csv)}
    write_json(table, table_path or f"{stem}.table.json")
    if plots:
        classes = features.truth["direction_class"][features.test_idx] if features.truth else None
        if classes is not None:
            classes = np.where(features.moving[features.test_idx], classes, -1)
        direction_histograms(test, f"{stem}.directions.png", true_class=classes, min_speed=features.config.min_speed_mps)
        with opened(session, validate_values=False) as loaded:
            maze = loaded.maze
        position_plot(test, f"{stem}.positions.png", maze=maze)
    return decodes, table


def decode_and_score_spikes(session: Session, out_csv: str | Path, cfg: BayesConfig = BayesConfig(), segment: str = "test",
                            table_path: str | Path | None = None, controls: bool = True, progress: bool = True) -> tuple[Decodes, dict]:
    """`brainslam-ti decode-bayes` and `map --decoder bayes`: write the decodes CSV of `segment` and the decoder
    table JSON (default <out_csv stem>.table.json), log the table; returns the decodes and the table (no scores
    when the session has no positions at the decode times)."""
    out_csv = Path(out_csv)
    decodes, table = spike_decoder_table(session, cfg, segment, controls, progress=progress)
    decodes.to_csv(out_csv)
    write_json(table, table_path or out_csv.with_suffix(".table.json"))
    if "bayes" in table:
        log.info("spike decoder table\n%s", format_spike_table(table))
    return decodes, table
