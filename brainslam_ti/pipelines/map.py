"""`brainslam-ti map`: session -> decodes -> RatSLAM (every mode) -> metrics, maps and report in one folder.

Nothing is half-written in the output folder: the run is written through `outputs.run_folder.RunFolder`.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from ..decoders.spikes.bayes import BayesConfig
from ..decoders.decodes import Decodes
from ..geometry import Alignment
from ..evaluation.config import EvalConfig
from ..evaluation.scoring import score_run
from ..outputs.export import experience_map_json, write_map_exports
from ..recording.maze import Maze
from ..decoders.estimators import CnnDecoder, OracleDecoder
from ..decoders.oracle import OracleConfig
from ..decoders.perturb import format_noise
from ..outputs.render import render_map, render_report
from ..outputs.run_folder import RunFolder
from ..recording.session import Session
from ..slam.config import PRESETS as MODES
from ..slam.ratslam import RatSLAM, SlamResult


@dataclass(frozen=True)
class MapConfig:
    """decoder: 'cnn', 'oracle' or 'bayes' (spikes); oracle: the oracle's step, error model and seed (default: cnn-like noise at the
    CNN's 0.125 s step); segment: 'test' (the last 1 - train_fraction, for either decoder, so both are
    scored on the same stretch) or 'all' (slow for the no_loop_closure ablation on long sessions: with priors
    on and a node per step, every step relaxes the whole graph); mode: the SLAM mode drawn in map.png (a name of `MODES`); preset: CNN preset;
    model: a trained model to use instead of training one; slam: overrides for every mode's RatSLAMConfig;
    device: torch device of the CNN's training and decoding (`brainslam_ti.decoders.cnn.device.DEVICES`); bayes: the
    spike decoder's parameters (decoder 'bayes': rate maps from the first bayes.train_fraction, no LFP needed)."""

    decoder: str = "cnn"
    oracle: OracleConfig = OracleConfig()
    segment: str = "test"
    mode: str = "full"
    preset: str = "cpu"
    epochs: int | None = None
    train_minutes: float | None = None
    model: Path | None = None
    train_fraction: float = 0.8
    slam: dict = field(default_factory=dict)
    evaluation: EvalConfig = EvalConfig()
    device: str = "cpu"
    bayes: BayesConfig = BayesConfig()

    def __post_init__(self) -> None:
        if self.decoder not in DECODE_SOURCES:
            raise ValueError(f"decoder must be 'cnn', 'oracle' or 'bayes', got {self.decoder!r}")
        if self.segment not in ("test", "all"):
            raise ValueError(f"segment must be 'test' or 'all', got {self.segment!r}")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")


def get_decodes(session_path: Path, session: Session, cfg: MapConfig, out_dir: Path, stage: Path, progress: bool) -> tuple[Decodes, dict]:
    """The decode stream for SLAM and a JSON-able description of where it came from, from the decoder
    `DECODE_SOURCES[cfg.decoder]`. Each writes decodes.csv (and its decoder table) into `stage`; the CNN trains
    into out_dir/model.pt (resumed / reused on later runs) unless cfg.model is given."""
    return DECODE_SOURCES[cfg.decoder](session, cfg, out_dir, stage, progress)


def _oracle_source(session: Session, cfg: MapConfig, out_dir: Path, stage: Path, progress: bool) -> tuple[Decodes, dict]:
    decodes = OracleDecoder(cfg.oracle, cfg.train_fraction).predict(session, cfg.segment)
    decodes.to_csv(stage / "decodes.csv")
    return decodes, {"decoder": "oracle", "noise": format_noise(cfg.oracle.noise), "noise_parameters": asdict(cfg.oracle.noise),
                     "step_s": cfg.oracle.step_s, "seed": cfg.oracle.seed}


def _spike_source(session: Session, cfg: MapConfig, out_dir: Path, stage: Path, progress: bool) -> tuple[Decodes, dict]:
    from .decode import decode_and_score_spikes

    decodes, table = decode_and_score_spikes(session, stage / "decodes.csv", cfg.bayes, segment=cfg.segment,
                                             table_path=stage / "decoder_table.json", progress=progress)
    return decodes, {"decoder": "bayes", "config": asdict(cfg.bayes), "table": table}


def _cnn_source(session: Session, cfg: MapConfig, out_dir: Path, stage: Path, progress: bool) -> tuple[Decodes, dict]:
    from .decode import decode_and_score

    model = cfg.model
    if model is None:
        model = out_dir / "model.pt"
        CnnDecoder(model, preset=cfg.preset, epochs=cfg.epochs, minutes=cfg.train_minutes, device=cfg.device).fit(session, progress)
    decodes, table = decode_and_score(session, model, stage / "decodes.csv", segment=cfg.segment,
                                      table_path=stage / "decoder_table.json", progress=progress, device=cfg.device)
    return decodes, {"decoder": "cnn", "model": str(model), "preset": cfg.preset, "table": table}


#: The decoders `map` takes (MapConfig.decoder): each gives the decodes and their provenance, and writes them.
DECODE_SOURCES = {"cnn": _cnn_source, "oracle": _oracle_source, "bayes": _spike_source}


def write_run_files(run: RunFolder, result: SlamResult, decodes: Decodes, aligned: np.ndarray | None) -> None:
    """Stage what every map run writes beside its metrics: experience_map.json, trajectory.csv (aligned_* NaN
    without `aligned`, ref_* NaN without a reference), the TUM trajectories and the g2o graph."""
    run.json("experience_map.json", experience_map_json(result), indent=1)
    run.csv("trajectory.csv", TRAJECTORY_HEADER, _trajectory_rows(result, decodes, aligned))
    write_map_exports(run.stage, result, decodes)


def _trajectory_rows(result: SlamResult, decodes: Decodes, aligned: np.ndarray | None) -> np.ndarray:
    cols = [np.arange(len(result.t)), result.t, result.map_xy[:, 0], result.map_xy[:, 1], result.map_theta,
            result.map_xy_online[:, 0], result.map_xy_online[:, 1]]
    nan = np.full(len(result.t), np.nan)
    cols += [aligned[:, 0], aligned[:, 1]] if aligned is not None else [nan, nan]
    cols += [decodes.ref_x, decodes.ref_y] if decodes.has_reference else [nan, nan]
    return np.column_stack(cols)


#: Columns of trajectory.csv (step, s, m, m, rad, m ...).
TRAJECTORY_HEADER = "step,t,x,y,theta,online_x,online_y,aligned_x,aligned_y,ref_x,ref_y"

#: What `map` leaves out on a session without a maze skeleton.
NO_MAZE_SKIPS = ("no maze skeleton (no maze attribute; pass --maze FILE.json): labels are the tracked positions, "
                 "not projected onto a skeleton; no map-shape score in metrics.json; no skeleton in map.png and "
                 "report.png; oracle noise with jumps, aliasing or outliers (cnn-like has jumps) is refused")


def run_map(session_path: str | Path, out_dir: str | Path, cfg: MapConfig = MapConfig(), fs: float | None = None,
            metres_per_unit: float = 1.0, progress: bool = True, maze: Maze | None = None) -> dict:
    """Run the whole stack; returns the metrics dict also written to out_dir/metrics.json. maze: skeleton used
    instead of the session's maze attribute; without either, logs what is skipped (NO_MAZE_SKIPS)."""
    session_path = Path(session_path)
    out_dir = Path(out_dir)
    with RunFolder(out_dir) as run:
        stage = run.stage
        with Session.load(session_path, fs=fs, metres_per_unit=metres_per_unit, maze=maze) as session:
            if session.maze is None:
                logging.getLogger(__name__).warning("%s: %s", session_path, NO_MAZE_SKIPS)
            t0 = time.perf_counter()
            decodes, source = get_decodes(session_path, session, cfg, out_dir, stage, progress)
            maze = session.maze
        decode_s = time.perf_counter() - t0
        results = {}
        for name, base in MODES.items():
            slam_cfg = replace(base, **cfg.slam)
            results[name] = RatSLAM(slam_cfg).run(decodes, progress=progress)
        metrics: dict = {"session": str(session_path), "source": source, "segment": cfg.segment,
                         "steps": len(decodes), "duration_s": float(decodes.t[-1] - decodes.t[0]),
                         "decode_s": decode_s, "drawn_mode": cfg.mode, "evaluation": asdict(cfg.evaluation)}
        result = results[cfg.mode]
        node_xy = result.node_xy
        links = (result.link_source, result.link_target)
        aligned = None
        if decodes.has_reference:
            scores, baselines = score_run(results, decodes, maze, cfg.evaluation)
            metrics.update(scores)
            ref = np.c_[decodes.ref_x, decodes.ref_y]
            fit = metrics["modes"][cfg.mode]["alignment"]  # the drawn mode's rigid fit, as scored
            rigid = Alignment(np.array(fit["rotation"]), np.array(fit["translation_m"]), 1.0)
            aligned = rigid.apply(result.map_xy)
            inverse_maze = None
            if maze is not None:
                # draw the skeleton in the map frame: invert the map -> truth alignment
                back = (maze.nodes - rigid.translation) @ rigid.rotation
                inverse_maze = Maze(maze.name, back, maze.edges)
            render_map(stage / "map.png", rigid.apply(node_xy), *links, path_xy=aligned, maze=maze,
                       title=f"{cfg.mode} map, aligned to truth")
            render_map(stage / "map_raw.png", node_xy, *links, path_xy=result.map_xy,
                       maze=inverse_maze, title=f"{cfg.mode} map as built (skeleton drawn in the map frame)")
            errors = {f"{cfg.mode} final map": result.map_xy, "RTS smoother": baselines["rts_smoother"],
                      f"{cfg.mode} online": result.map_xy_online, "Kalman filter": baselines["kalman_filter"],
                      "decoded": baselines["decoded"]}
            render_report(stage / "report.png", result.t, result.map_xy, ref,
                          {name: np.linalg.norm(xy - ref, axis=1) for name, xy in errors.items()},
                          (decodes.speed, decodes.ref_speed), (decodes.direction, decodes.ref_direction),
                          np.flatnonzero(result.revisit),
                          {name: m["place_recognition"] for name, m in metrics["modes"].items() if "place_recognition" in m}, maze=maze,
                          title=f"{session_path.name}: {source['decoder']} decodes, {cfg.mode} SLAM (world frame)")
        else:
            metrics["modes"] = {name: {"runtime_s": r.timings["total_s"]} for name, r in results.items()}
            render_map(stage / "map.png", node_xy, *links, path_xy=result.map_xy, title=f"{cfg.mode} map")
            render_map(stage / "map_raw.png", node_xy, *links, path_xy=result.map_xy, title=f"{cfg.mode} map")
        write_run_files(run, result, decodes, aligned)
        run.json("metrics.json", metrics)
        run.commit()
        return metrics
