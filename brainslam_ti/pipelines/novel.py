"""Mapping a maze the decoder has never seen, from the LFP alone (`brainslam-ti map --view-cells lfp`).

Setting: a CNN trained on session A (another environment, another maze, with tracking) decodes session B.
Place fields remap between environments, so its positions mean nothing in B (scored as a baseline, beside a
time-shifted control); what transfers is odometry: the decoded speed (speed cells keep their tuning) and the
change of the decoded travel direction (direction cells keep their relative tuning, with one offset per
environment). The view cells match LFP familiarity templates (`familiarity`) by cosine similarity
(`VectorViewCells`); the rest of RatSLAM is unchanged, without position priors and without closure offsets
(there are no positions to measure them on).

Inputs used from B: Data/LFP (and its sample rate, channel names). Never read by the mapping: Tracking/,
Data/Pos, Data/Speed, Data/Direction*; Truth/ and the maze are read for scoring only.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from ..decoders.shift import rotation_source
from ..decoders.decodes import Decodes
from ..evaluation.config import EvalConfig
from ..geometry import align, wrap_angle
from ..evaluation.scoring import evaluate_run
from ..evaluation.map_graph import map_topology
from ..evaluation.trajectory import trajectory_scores
from ..decoders.familiarity import (FamiliarityConfig, alias_places, cnn_vectors, draw_places, embedding, mean_cosine, sequence_templates,
                                    travelled)
from ..features.compute import Features
from ..recording.maze import Maze
from ..decoders.odometry import OdometryModel
from ..outputs.run_folder import RunFolder
from ..recording.session import Session, opened
from ..slam.config import RatSLAMConfig
from ..slam.ratslam import RatSLAM, SlamResult
from ..slam.viewcells import VectorMatch

#: RatSLAM for a novel maze: today's defaults without anything that needs decoded positions (no position
#: priors, no closure offsets, no position fusion or outlier gate, which would fuse the odometry with itself).
NOVEL_SLAM = RatSLAMConfig(position_prior=0.0, decode_offsets=False, position_fusion_s=0.0, outlier_gate_m=0.0)
USED = ["Data/LFP", "the model trained on session A"]
WITHHELD = ["Tracking/", "Data/Pos", "Data/Speed", "Data/Direction", "Data/DirectionDelta", "Data/Theta"]
SCORING_ONLY = ["Truth/", "maze"]
#: The least time (s) between two windows that count as a true revisit of a place in the aliasing stress.
REVISIT_GAP_S = 10.0


@dataclass(frozen=True)
class NovelConfig:
    """familiarity: the templates; match: their cosine threshold and recency (default 0.6 and 10 s; how they
    were chosen: docs/results.md, "Tuning record"); slam: the RatSLAM configuration (default NOVEL_SLAM);
    control_shift_s: the position-decoder control's time shift (s; default 300: the decodes of five minutes
    earlier, circularly); junction_radius_m, turn_window_s: a
    junction passage is a visit within this radius (m) of a maze node of degree >= 3, its turn the change of
    the mean travel direction between the turn_window_s (s) before and after it; alias_mix, alias_seed: the
    template-aliasing stress (`familiarity.alias_places`: a mix in [0, 0.5]; 0 measures the pairing without
    changing anything; default None, off: it reads B's true positions, so it is for the stress bench only) and
    the seed of its draws."""

    familiarity: FamiliarityConfig = FamiliarityConfig()
    match: VectorMatch = VectorMatch(threshold=0.6)
    slam: RatSLAMConfig = NOVEL_SLAM
    control_shift_s: float = 300.0
    junction_radius_m: float = 0.08
    turn_window_s: float = 1.0
    evaluation: EvalConfig = field(default_factory=EvalConfig)
    alias_mix: float | None = None
    alias_seed: int = 0


def odometry_decodes(features: Features, pred: dict[str, np.ndarray]) -> Decodes:
    """The odometry stream SLAM gets: decoded speed and direction; x, y are their dead reckoning from (0, 0)
    (m), not decoded positions. The reference is B's synthetic truth (scoring only; None without it)."""
    t = features.t
    dt = np.diff(t, prepend=t[0])
    step = pred["speed"] * dt
    x = np.cumsum(step * np.cos(pred["direction"]))
    y = np.cumsum(step * np.sin(pred["direction"]))
    truth = features.truth
    ref = {f"ref_{k}": (truth[k] if truth is not None else None) for k in ("x", "y", "speed", "direction")}
    return Decodes(t=t, x=x, y=y, speed=pred["speed"], direction=pred["direction"], **ref)


def _circular_mean(a: np.ndarray) -> float:
    return float(np.arctan2(np.mean(np.sin(a)), np.mean(np.cos(a))))


def odometry_scores(decodes: Decodes, maze: Maze | None, cfg: NovelConfig = NovelConfig()) -> dict:
    """Decoded odometry against the truth: speed MAE (cm/s, all steps and moving ones), the direction offset
    (deg, circular mean of decoded - true while moving) and the direction error once it is removed, and per
    junction passage the error of the decoded turn (deg)."""
    moving = decodes.ref_speed >= 0.05
    diff = wrap_angle(decodes.direction - decodes.ref_direction)
    offset = _circular_mean(diff[moving])
    out = {"speed_mae_cm_s": 100 * float(np.mean(np.abs(decodes.speed - decodes.ref_speed))),
           "speed_mae_moving_cm_s": 100 * float(np.mean(np.abs(decodes.speed - decodes.ref_speed)[moving])),
           "direction_offset_deg": float(np.degrees(offset)),
           "direction_error_deg": float(np.degrees(np.mean(np.abs(wrap_angle(diff[moving] - offset)))))}
    if maze is None:
        return out
    ref = np.c_[decodes.ref_x, decodes.ref_y]
    step_s = float(np.median(np.diff(decodes.t)))
    window = max(int(round(cfg.turn_window_s / step_s)), 1)
    errors, turns = [], []
    for node in np.flatnonzero(maze.degree() >= 3):
        inside = np.linalg.norm(ref - maze.nodes[node], axis=1) < cfg.junction_radius_m
        edges = np.diff(inside.astype(np.int8), prepend=0, append=0)
        for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)):
            before = np.arange(max(a - window, 0), a)
            after = np.arange(b, min(b + window, len(ref)))
            before, after = before[moving[before]], after[moving[after]]
            if len(before) == 0 or len(after) == 0:
                continue
            true_turn = wrap_angle(_circular_mean(decodes.ref_direction[after]) - _circular_mean(decodes.ref_direction[before]))
            dec_turn = wrap_angle(_circular_mean(decodes.direction[after]) - _circular_mean(decodes.direction[before]))
            errors.append(abs(float(wrap_angle(dec_turn - true_turn))))
            turns.append(abs(float(true_turn)))
    errors_deg = np.degrees(errors) if errors else np.full(1, np.nan)
    out["junction_passages"] = len(errors)
    out["turn_error_deg_mean"] = float(np.mean(errors_deg))
    out["turn_error_deg_median"] = float(np.median(errors_deg))
    out["true_turn_deg_mean"] = float(np.degrees(np.mean(turns))) if turns else float("nan")
    return out


def position_decoder_scores(t: np.ndarray, decoded_xy: np.ndarray, ref: np.ndarray, shift_s: float,
                            cfg: EvalConfig = EvalConfig()) -> dict:
    """The A-trained position decoder applied to B, and the same decodes shifted circularly by shift_s (s):
    `trajectory_scores` of each (with remapping, the first should be no better than the second)."""
    step_s = float(np.median(np.diff(t)))
    shifted = decoded_xy[rotation_source(len(t), -(int(round(shift_s / step_s)) % len(t)))]
    return {"decoded_positions": trajectory_scores(t, decoded_xy, ref, cfg),
            "time_shifted_control": trajectory_scores(t, shifted, ref, cfg)}


@dataclass
class NovelInputs:
    """What a novel-maze mapping starts from, computed once per session and model: decodes (the odometry stream,
    with B's truth as reference when it has one), vectors (N, D) the standardised per-window familiarity vectors,
    decoded_xy (N, 2) the A-trained CNN's positions (a baseline only, m), maze (scoring only), and provenance."""

    decodes: Decodes
    vectors: np.ndarray
    decoded_xy: np.ndarray
    maze: Maze | None
    info: dict


def novel_inputs(session: Session | str | Path, model_path: str | Path, cfg: NovelConfig = NovelConfig(),
                 progress: bool = True, odometry_path: str | Path | None = None, device: str = "cpu") -> NovelInputs:
    """Decode B's odometry with the A-trained model on `device` and build its familiarity vectors. The odometry
    (speed, direction) comes from the cortical `OdometryModel` at odometry_path when given, else from the CNN's
    heads (whose direction, learned from the place in A, does not transfer). session: an open Session (its
    --fs, --metres-per-unit and --maze as loaded) or a path, opened once."""
    from ..decoders.cnn.infer import load_for_decoding, predict

    t0 = time.perf_counter()
    with opened(session) as b:
        model, ckpt, features = load_for_decoding(b, model_path, progress, device)
        maze, name = b.maze, str(b.path)
    pred = predict(model, features, np.arange(len(features)), progress=progress)
    odometry = pred if odometry_path is None else OdometryModel.load(odometry_path).predict(features)
    fam = cfg.familiarity
    vectors = embedding(features, fam, cnn=cnn_vectors(model, features) if fam.embedding == "cnn" else None)
    info = {"session": name, "model": str(model_path),
            "embedding": fam.embedding, "model_trained_steps": ckpt["step"],
            "odometry_source": "cnn heads" if odometry_path is None else f"cortical odometry model {odometry_path}",
            "decode_and_templates_s": time.perf_counter() - t0}
    return NovelInputs(odometry_decodes(features, odometry), vectors, np.c_[pred["x"], pred["y"]], maze, info)


def aliased(inputs: NovelInputs, mix: float, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """The familiarity vectors with paired places mixed by `mix` (`familiarity.alias_places`, places from B's
    true positions on the maze, lanes from the true direction of travel along the edge), and two draws to measure
    them: for each window another window at its partner place (not the one mixed in; -1: none) and a true revisit
    (the same place and lane at least REVISIT_GAP_S away). stats: the mean cosine of paired places and of true
    revisits (the similarity a correct loop closure sees), before and after the mix."""
    d, maze = inputs.decodes, inputs.maze
    if maze is None or not d.has_reference:
        raise ValueError("template aliasing needs the session's true positions and maze")
    ref = np.c_[d.ref_x, d.ref_y]
    proj = maze.project(np.where(np.isfinite(ref), ref, 0.0))
    edge = np.where(np.all(np.isfinite(ref), axis=1), proj.edge, -1)
    fraction = proj.offset / maze.edge_lengths[np.maximum(edge, 0)]
    heading = maze.edge_headings[np.maximum(edge, 0)]
    outward = (np.cos(np.nan_to_num(d.ref_direction) - heading) >= 0).astype(np.int64)  # along the edge or back
    rng = np.random.default_rng(seed)
    vectors, _ = alias_places(inputs.vectors, edge, fraction, mix, rng, lane=outward)
    _, paired = alias_places(inputs.vectors, edge, fraction, 0.0, rng, lane=outward)
    key = np.where(edge >= 0, 2 * edge + outward, -1)
    revisit = draw_places(key, fraction, key, rng, t=d.t, min_gap_s=REVISIT_GAP_S)
    stats = {"mix": mix, "seed": seed, "aliased_windows": int(np.sum(paired >= 0))}
    for name, drawn in (("paired", paired), ("revisit", revisit)):
        i = np.flatnonzero(drawn >= 0)
        for when, v in (("before", inputs.vectors), ("after", vectors)):
            stats[f"{name}_cosine_{when}"] = mean_cosine(v, i, drawn[i])
    return vectors, paired, revisit, stats


def map_inputs(inputs: NovelInputs, cfg: NovelConfig = NovelConfig(), progress: bool = True) -> tuple[dict, dict[str, SlamResult]]:
    """Run RatSLAM with LFP view cells ('lfp') and without loop closure ('odometry_only') on the inputs, and
    score both with the baselines. The topology is counted on the map after its similarity fit to the truth, so
    the 10 cm merge is 10 cm of maze. With cfg.alias_mix set the view cells see aliased templates (`aliased`)."""
    if cfg.familiarity.embedding != inputs.info["embedding"]:
        raise ValueError(f"the inputs hold {inputs.info['embedding']} templates, the configuration asks for "
                         f"{cfg.familiarity.embedding}: build the inputs with this configuration")
    t0 = time.perf_counter()
    decodes, maze, fam = inputs.decodes, inputs.maze, cfg.familiarity
    vectors, drawn, revisit, alias = ((inputs.vectors, None, None, None) if cfg.alias_mix is None
                                      else aliased(inputs, cfg.alias_mix, cfg.alias_seed))
    moving_speed = np.where(decodes.speed >= cfg.slam.still_speed_mps, decodes.speed, 0.0)
    templates = sequence_templates(vectors, travelled(decodes.t, moving_speed), fam.sequence_length, fam.sequence_spacing_m)
    results = {"lfp": RatSLAM(cfg.slam).run(decodes, progress=progress, templates=templates, vector_match=cfg.match),
               "odometry_only": RatSLAM(replace(cfg.slam, loop_closure=False)).run(decodes, progress=progress)}
    metrics: dict = {**inputs.info, "view_cells": "lfp",
                     "inputs": {"used": USED, "withheld": WITHHELD, "scoring_only": SCORING_ONLY},
                     "steps": len(decodes), "duration_s": float(decodes.t[-1] - decodes.t[0]), "config": asdict(cfg)}
    if alias is not None:
        i, r = np.flatnonzero(drawn >= 0), np.flatnonzero(revisit >= 0)
        alias["paired_sequence_cosine"] = mean_cosine(templates, i, drawn[i])
        alias["revisit_sequence_cosine"] = mean_cosine(templates, r, revisit[r])
        metrics["aliasing"] = alias
    if decodes.has_reference:
        ref = np.c_[decodes.ref_x, decodes.ref_y]
        metrics["odometry"] = odometry_scores(decodes, maze, cfg)
        metrics["modes"] = {}
        for name, result in results.items():
            scores = evaluate_run(result, decodes, maze, cfg.evaluation)
            if maze is not None:
                valid = np.all(np.isfinite(ref), axis=1)
                fit = align(result.map_xy[valid], ref[valid], with_scale=True)
                scores["topology"] = map_topology(fit.apply(result.node_xy), result.link_source, result.link_target, maze)
            metrics["modes"][name] = scores
        metrics["baselines"] = position_decoder_scores(decodes.t, inputs.decoded_xy, ref, cfg.control_shift_s, cfg.evaluation)
        lfp, odo = (metrics["modes"][k]["final"]["similarity_rmse_cm"] for k in ("lfp", "odometry_only"))
        metrics["odometry_only_over_lfp"] = odo / lfp if lfp > 0 else float("nan")
    metrics["total_s"] = inputs.info["decode_and_templates_s"] + time.perf_counter() - t0
    return metrics, results


def map_novel(session: Session | str | Path, model_path: str | Path, cfg: NovelConfig = NovelConfig(),
              progress: bool = True, odometry_path: str | Path | None = None,
              device: str = "cpu") -> tuple[dict, dict[str, SlamResult], NovelInputs]:
    """`novel_inputs` then `map_inputs`: returns the metrics, the runs by name and the inputs (their `decodes`:
    the odometry stream)."""
    inputs = novel_inputs(session, model_path, cfg, progress, odometry_path, device)
    metrics, results = map_inputs(inputs, cfg, progress)
    return metrics, results, inputs


def format_novel(metrics: dict) -> str:
    """The printed report of a novel-maze run: inputs, odometry, each map and the position-decoder baselines."""
    lines = [f"novel maze from LFP: {metrics['steps']} steps over {metrics['duration_s']:.0f} s, view cells {metrics['view_cells']}, "
             f"embedding {metrics['embedding']}, odometry from the {metrics['odometry_source']}",
             f"inputs used: {', '.join(metrics['inputs']['used'])}",
             f"withheld (never read by the mapping): {', '.join(metrics['inputs']['withheld'])}; "
             f"scoring only: {', '.join(metrics['inputs']['scoring_only'])}"]
    if "modes" not in metrics:
        return "\n".join(lines + ["(no ground truth: nothing scored)"])
    o = metrics["odometry"]
    lines.append(f"odometry: speed MAE {o['speed_mae_cm_s']:.1f} cm/s ({o['speed_mae_moving_cm_s']:.1f} moving), direction "
                 f"offset {o['direction_offset_deg']:.0f} deg, error after it {o['direction_error_deg']:.0f} deg, turn error "
                 f"{o.get('turn_error_deg_mean', float('nan')):.0f} deg mean over {o.get('junction_passages', 0)} junction passages")
    lines.append(f"{'':<26}{'ATE sim (cm)':>13}{'scale':>8}{'ATE rigid':>10}{'err links':>10}{'precision':>10}{'recall':>8}"
                 f"{'junctions':>10}{'cycles':>7}")
    for name, m in metrics["modes"].items():
        top, lc = m.get("topology", {}), m["loop_closure"]
        lines.append(f"{name:<26}{m['final']['similarity_rmse_cm']:>13.1f}{m['final']['scale_factor']:>8.3f}"
                     f"{m['final']['rigid_rmse_cm']:>10.1f}{m['links']['erroneous']:>10d}{lc['precision']:>10.3f}{lc['recall']:>8.3f}"
                     f"{top.get('map_junctions', -1):>10d}{top.get('map_cycles', -1):>7d}")
    maze_top = next(iter(metrics["modes"].values())).get("topology")
    if maze_top:
        lines.append(f"{'maze':<26}{'':>51}{maze_top['maze_junctions']:>10d}{maze_top['maze_cycles']:>7d}")
    for name, b in metrics["baselines"].items():
        lines.append(f"{name:<26}{b['similarity_rmse_cm']:>13.1f}{b['scale_factor']:>8.3f}{b['rigid_rmse_cm']:>10.1f}")
    lines.append(f"odometry only / lfp (similarity ATE): {metrics['odometry_only_over_lfp']:.2f}")
    return "\n".join(lines)


def run_novel_map(session: Session | str | Path, model_path: str | Path, out_dir: str | Path, cfg: NovelConfig = NovelConfig(),
                  progress: bool = True, odometry_path: str | Path | None = None, device: str = "cpu") -> dict:
    """`brainslam-ti map SESSION --model A.pt --view-cells lfp`: `map_novel`, then, written as a whole
    (`RunFolder`), metrics.json, map.png (the lfp map after a similarity fit to the truth, when there is one),
    decodes.csv (the odometry stream) and what `map` writes of its drawn mode (`map.write_run_files`:
    experience_map.json, trajectory.csv whose aligned_* columns are that similarity fit, the TUM trajectories and
    experience_map.g2o) for the lfp map."""
    from ..outputs.render import render_map
    from .map import write_run_files

    metrics, results, inputs = map_novel(session, model_path, cfg, progress, odometry_path, device)
    decodes, result = inputs.decodes, results["lfp"]
    node_xy, path_xy, maze, aligned = result.node_xy, result.map_xy, None, None
    if decodes.has_reference:
        fit = align(result.map_xy, np.c_[decodes.ref_x, decodes.ref_y], with_scale=True)
        node_xy, path_xy, maze = fit.apply(node_xy), fit.apply(path_xy), inputs.maze
        aligned = path_xy
    with RunFolder(out_dir) as run:
        render_map(run.stage / "map.png", node_xy, result.link_source, result.link_target, path_xy=path_xy, maze=maze,
                   title=f"novel maze, LFP view cells ({cfg.familiarity.embedding})")
        decodes.to_csv(run.stage / "decodes.csv")
        write_run_files(run, result, decodes, aligned)
        run.json("metrics.json", metrics)
        run.commit()
    return metrics
