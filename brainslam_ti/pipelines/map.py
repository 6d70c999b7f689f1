"""`brainslam-ti map`: session -> decodes -> SLAM (RatSLAM's every mode, or the pose graph and its ablations) ->
metrics, maps and report in one folder.

Nothing is half-written in the output folder: the run is written through `outputs.run_folder.RunFolder`.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from ..decoders.spikes.bayes import BayesConfig, running_epochs
from ..decoders.decodes import Decodes
from ..runtime.atomic import check_interrupted
from ..geometry import Alignment
from ..evaluation.config import EvalConfig
from ..evaluation.scoring import comparison, running_medians, score_run
from ..outputs.export import experience_map_json, write_map_exports
from ..recording.maze import Maze
from ..recording.maze_fit import MazeFit, MazeFitConfig, MazeFitError, compare_mazes, fit_maze
from ..decoders.estimators import CnnDecoder, OracleDecoder
from ..decoders.oracle import OracleConfig, oracle_stream
from ..decoders.perturb import format_noise
from ..outputs.render import RenderConfig, render_map, render_report
from ..outputs.run_folder import RunFolder
from ..recording.session import Session
from ..slam.config import PRESETS as MODES
from ..slam.ratslam import RatSLAM, SlamResult


#: The SLAM back ends of `map`.
BACKENDS = ("ratslam", "pose-graph")
#: Where the pose graph's decode statistics come from (MapConfig.pg_statistics).
PG_STATISTICS = ("auto", "fixed", "validation")


@dataclass(frozen=True)
class MapConfig:
    """decoder: 'cnn', 'oracle' or 'bayes' (spikes); oracle: the oracle's step, error model and seed (default: cnn-like noise at the
    CNN's 0.125 s step); segment: 'test' (the last 1 - train_fraction, for either decoder, so both are
    scored on the same stretch) or 'all' (slow for the no_loop_closure ablation on long sessions: with priors
    on and a node per step, every step relaxes the whole graph); mode: the SLAM mode drawn in map.png (a name of `MODES`); preset: CNN preset;
    model: a trained model to use instead of training one; slam: overrides for every mode's RatSLAMConfig;
    backend: 'ratslam' (every mode of `MODES`) or 'pose-graph' (`slam.posegraph.POSE_GRAPH_MODES`, drawn and
    compared: its main run; `mode` is then unused); posegraph: overrides for every pose-graph run's config;
    skeleton: give the maze skeleton (the session's or --maze) to the back end; False withholds it from the
    back end, which must then map without it (the pose graph also writes `maze_estimate.json`), while the
    scoring still uses it (RatSLAM never uses the skeleton); pg_statistics: the pose graph's decode s.d. and
    odometry variance, 'fixed' (PoseGraphConfig's defaults, tuned on the cnn-like oracle stream), 'validation'
    (`slam.posegraph.decode_statistics` measured before the test segment: the oracle's stream over the training
    split, or the spike decoder's decodes of a validation part, `bayes_validation_config`; test segment only) or
    'auto' (the default: 'validation' for the spike decoder's test segment where the session has room for a
    validation part, else 'fixed'; on R042 with its runs 15-18 withheld, `tools/bench_real.py --first-runs 14`,
    validation statistics gave 4.0-4.1 cm against the decodes' 4.3, the fixed ones were tuned on a synthetic stream
    whose decode s.d. is 11 cm, not the spike decoder's 2 cm);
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
    backend: str = "ratslam"
    posegraph: dict = field(default_factory=dict)
    skeleton: bool = True
    pg_statistics: str = "auto"

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
        if self.decoder not in DECODE_SOURCES:
            raise ValueError(f"decoder must be 'cnn', 'oracle' or 'bayes', got {self.decoder!r}")
        if self.segment not in ("test", "all"):
            raise ValueError(f"segment must be 'test' or 'all', got {self.segment!r}")
        if self.pg_statistics not in PG_STATISTICS:
            raise ValueError(f"pg_statistics must be one of {', '.join(PG_STATISTICS)}, got {self.pg_statistics!r}")
        if self.pg_statistics == "validation" and (self.decoder == "cnn" or self.segment != "test"):
            raise ValueError("pg_statistics 'validation' measures the oracle's or the spike decoder's stream on a "
                             "validation part before the test segment: it needs --decoder oracle or bayes and the test "
                             "segment (the CNN's validation decodes are not kept)")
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


def _run_backend(decodes: Decodes, maze: Maze | None, cfg: MapConfig, progress: bool
                 ) -> tuple[dict[str, SlamResult], str, str, np.ndarray | None]:
    """Every run of the configured back end by name, the run compared with the baselines, the one drawn and,
    for the pose graph, the steps of the drawn run whose decodes it kept (`PoseGraphResult.inlier_steps`; None
    for RatSLAM). maze: the skeleton the back end may use, None when withheld."""
    if cfg.backend == "pose-graph":
        from ..slam.posegraph import POSE_GRAPH_MAIN, run_modes

        runs = run_modes(decodes, maze, cfg.posegraph)
        return ({name: r.slam for name, r in runs.items()}, POSE_GRAPH_MAIN, POSE_GRAPH_MAIN,
                runs[POSE_GRAPH_MAIN].inlier_steps())
    results = {}
    for name, base in MODES.items():
        check_interrupted()
        results[name] = RatSLAM(replace(base, **cfg.slam)).run(decodes, progress=progress)
    return results, "full", cfg.mode, None


#: fit_maze's parameters for a SLAM map's positions rather than a tracker's: the map's errors are some 20 cm, not
#: 1 cm, so a coarser occupancy (2 cm pixels, 7 cm blur, 8 cm closing, track at 15 % of the median count),
#: longer spurs pruned (40 cm), nearer junctions merged (15 cm) and looser polylines and refinement (5 cm).
#: Chosen on the no-skeleton pose graph's maps of tuning seeds 1, 3 (test 20 %) and 7 (a 6-min session), on the
#: steps whose decodes it kept: the junction count right on 3 of 3 (with the map's every moving step and 20 %: 1
#: of 3; the tracker defaults found 6 to 32 junctions); seeds 1 and 3 keep one spurious dead end.
MAP_MAZE_FIT = MazeFitConfig(pixel_m=0.02, blur_m=0.07, min_fraction=0.15, close_m=0.08, spur_m=0.4, merge_m=0.15,
                             rdp_tolerance_m=0.05, robust_scale_m=0.05, prior_scale_m=0.05)


def estimate_maze(result: SlamResult, decodes: Decodes, keep: np.ndarray | None = None,
                  cfg: MazeFitConfig = MAP_MAZE_FIT) -> MazeFit:
    """A maze skeleton fitted (`recording.maze_fit.fit_maze`) to the final map's positions (m) while the decoded
    speed is at least the back end's rest speed (config 'rest_speed_mps', else every step), at the steps of
    keep (N,) bool if given (the pose graph's `inlier_steps`: where the map is not its odometry bridging a
    rejected stretch of decodes). Raises MazeFitError when the map covers too little track."""
    use = decodes.speed >= result.config.get("rest_speed_mps", 0.0)
    if keep is not None:
        use &= keep
    return fit_maze(result.map_xy[use], cfg, name="maze_estimate")


def bayes_validation_config(session: Session, cfg: BayesConfig) -> BayesConfig:
    """The spike decoder's config of a validation part, decoded like the test segment but before it: the
    cfg.test_runs runs before the held-out ones (runs 11-14 for R042's runs 15-18), else a span of the test
    segment's length just before it; rate maps from before the validation part, decodes inside the run intervals
    only when the session has them (a pedestal rest off the track is no position). BayesError when the session
    leaves no room for the rate maps before it."""
    from ..decoders.spikes.bayes import session_span, test_segment
    from ..decoders.spikes.config import BayesError

    start, end = test_segment(session, cfg, session_span(session))
    if cfg.test_runs:
        runs = np.sort(np.asarray(session.attrs[cfg.epochs_attr], dtype=float).reshape(-1, 2)[:, 0])
        before = runs[runs < start]
        if len(before) <= cfg.test_runs:
            raise BayesError(f"pg_statistics 'validation' with --test-runs {cfg.test_runs} needs more than "
                             f"{2 * cfg.test_runs} runs (the validation runs and runs for their rate maps); the session has "
                             f"{len(before) + cfg.test_runs}")
        begin = float(before[-cfg.test_runs])
    else:
        begin = start - (end - start)
    return replace(cfg, test_runs=0, test_from_s=begin, test_to_s=start, running_only=cfg.epochs_attr in session.attrs)


def validation_statistics(session: Session, cfg: MapConfig) -> dict | None:
    """With cfg.pg_statistics 'validation': `decode_statistics` of a stream before the test segment, the oracle's
    (cfg.oracle) over the session's training split (before cfg.train_fraction of its duration) or the spike
    decoder's decodes of `bayes_validation_config`, with 'used' (the ones that replace the fixed values) and
    'measured_on'; else None."""
    auto = cfg.pg_statistics == "auto"
    if not (cfg.pg_statistics == "validation" or auto and cfg.decoder == "bayes" and cfg.segment == "test"):
        return None
    from ..slam.posegraph import MEASURED_STATISTICS, decode_statistics
    from ..decoders.spikes.config import BayesError

    if cfg.decoder == "bayes":
        from ..decoders.spikes.bayes import decoder_table

        try:
            part = bayes_validation_config(session, cfg.bayes)
        except BayesError as err:
            if not auto:
                raise
            logging.getLogger(__name__).warning("the pose graph's statistics stay fixed: %s", err)
            return None
        stream = decoder_table(session, part, controls=False)[0]
        where = (f"the spike decoder's decodes of {part.test_from_s:.1f}-{part.test_to_s:.1f} s"
                 f"{' inside the run intervals' if part.running_only else ''}, rate maps from before it")
    else:
        stream = oracle_stream(session, cfg.oracle, stop_s=cfg.train_fraction * session.duration_s)
        where = "the oracle stream over the training split"
    return {**decode_statistics(stream), "used": list(MEASURED_STATISTICS), "measured_on": where}


def write_maze_estimate(run: RunFolder, result: SlamResult, decodes: Decodes, true_maze: Maze | None,
                        keep: np.ndarray | None = None) -> dict:
    """`estimate_maze` staged in `run` as maze_estimate.json (the maze JSON format with the fit's summary); returns that summary
    plus, with the true maze, 'vs_true': `compare_mazes` against it (junction and dead-end counts, corridor
    lengths and their largest relative error, distances between the skeletons; the map is in the world frame,
    so no alignment). A map that covers too little track gives {'error': why} and no file."""
    try:
        fit = estimate_maze(result, decodes, keep)
    except MazeFitError as err:
        logging.getLogger(__name__).warning("no maze estimate: %s", err)
        return {"error": str(err)}
    summary = fit.report()
    run.json("maze_estimate.json", {**fit.maze.to_dict(), "fit": summary}, indent=1)
    if true_maze is not None:
        summary["vs_true"] = compare_mazes(fit.maze, true_maze)
    return summary


def running_steps(session: Session, decodes: Decodes, cfg: EvalConfig) -> np.ndarray:
    """(N,) bool: the decodes' running steps, tracked speed at least cfg.running_speed_mps (m/s) inside the
    session's cfg.running_epochs intervals (every step when it has none); all False without a reference."""
    if not decodes.has_reference:
        return np.zeros(len(decodes), bool)
    fast = np.nan_to_num(decodes.ref_speed) >= cfg.running_speed_mps
    return fast & np.isfinite(decodes.ref_direction) & running_epochs(session, decodes.t, cfg.running_epochs)


def map_legend(metrics: dict, drawn: str, uses_skeleton: bool, baselines: dict[str, np.ndarray]
               ) -> tuple[str, tuple[np.ndarray, str] | None]:
    """map.png's legend row of the drawn run's final map and, where the best offline baseline with the same
    information (`scoring.comparison` on the drawn run: world-frame MAE over the scored steps, the skeleton HMM
    only for a back end that used the skeleton) beats it, that baseline's trajectory (N, 2) m and legend row, so
    the picture shows the best estimate of the run; else None. Needs scored metrics (a reference)."""
    final = metrics["modes"][drawn]["final"]["world_mae_cm"]
    text = f"{drawn} final map: MAE {final:.1f} cm"
    best = comparison(metrics["baselines"], metrics["modes"][drawn], uses_skeleton=uses_skeleton).get("final_vs_offline")
    if best is None:
        return text, None
    if best["slam_better"]:
        return f"{text}; best baseline {best['best_baseline']} {best['baseline']:.1f} cm", None
    name = best["best_baseline"]
    return text, (baselines[name], f"{name} (better baseline, world frame): MAE {best['baseline']:.1f} cm")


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
            check_interrupted()
            maze = session.maze
            running = running_steps(session, decodes, cfg.evaluation)
            picture = RenderConfig(y_down=bool(session.attrs.get("y_down", False)))
            statistics = validation_statistics(session, cfg) if cfg.backend == "pose-graph" else None
        decode_s = time.perf_counter() - t0
        if statistics is not None:
            cfg = replace(cfg, posegraph={**{k: statistics[k] for k in statistics["used"]}, **cfg.posegraph})
        results, main, drawn, inliers = _run_backend(decodes, maze if cfg.skeleton else None, cfg, progress)
        metrics: dict = {"session": str(session_path), "source": source, "segment": cfg.segment,
                         "steps": len(decodes), "duration_s": float(decodes.t[-1] - decodes.t[0]),
                         "decode_s": decode_s, "backend": cfg.backend, "drawn_mode": drawn,
                         "skeleton_to_backend": bool(cfg.skeleton and maze is not None), "evaluation": asdict(cfg.evaluation)}
        if statistics is not None:
            metrics["posegraph_statistics"] = statistics
        result = results[drawn]
        if cfg.backend == "pose-graph" and not metrics["skeleton_to_backend"]:
            metrics["maze_estimate"] = write_maze_estimate(run, result, decodes, maze, inliers)
        node_xy = result.node_xy
        links = (result.link_source, result.link_target)
        aligned = None
        if decodes.has_reference:
            scores, baselines = score_run(results, decodes, maze, cfg.evaluation, main=main)
            metrics.update(scores)
            ref = np.c_[decodes.ref_x, decodes.ref_y]
            metrics["running"] = running_medians(results, baselines, ref, running)
            fit = metrics["modes"][drawn]["alignment"]  # the drawn mode's rigid fit, as scored
            rigid = Alignment(np.array(fit["rotation"]), np.array(fit["translation_m"]), 1.0)
            aligned = rigid.apply(result.map_xy)
            inverse_maze = None
            if maze is not None:
                # draw the skeleton in the map frame: invert the map -> truth alignment
                back = (maze.nodes - rigid.translation) @ rigid.rotation
                inverse_maze = Maze(maze.name, back, maze.edges)
            legend, overlay = map_legend(metrics, drawn, bool(result.config.get("skeleton_used")), baselines)
            render_map(stage / "map.png", rigid.apply(node_xy), *links, path_xy=aligned, maze=maze,
                       title=f"{drawn} map, aligned to truth", cfg=picture, legend=legend, baseline=overlay)
            render_map(stage / "map_raw.png", node_xy, *links, path_xy=result.map_xy,
                       maze=inverse_maze, title=f"{drawn} map as built (skeleton drawn in the map frame)", cfg=picture)
            errors = {f"{drawn} final map": result.map_xy, "RTS smoother": baselines["rts_smoother"],
                      f"{drawn} online": result.map_xy_online, "Kalman filter": baselines["kalman_filter"],
                      "decoded": baselines["decoded"]}
            render_report(stage / "report.png", result.t, result.map_xy, ref,
                          {name: np.linalg.norm(xy - ref, axis=1) for name, xy in errors.items()},
                          (decodes.speed, decodes.ref_speed), (decodes.direction, decodes.ref_direction),
                          np.flatnonzero(result.revisit),
                          {name: m["place_recognition"] for name, m in metrics["modes"].items() if "place_recognition" in m}, maze=maze,
                          title=f"{session_path.name}: {source['decoder']} decodes, {drawn} SLAM (world frame)",
                          y_down=picture.y_down)
        else:
            metrics["modes"] = {name: {"runtime_s": r.timings["total_s"]} for name, r in results.items()}
            render_map(stage / "map.png", node_xy, *links, path_xy=result.map_xy, title=f"{drawn} map", cfg=picture)
            render_map(stage / "map_raw.png", node_xy, *links, path_xy=result.map_xy, title=f"{drawn} map", cfg=picture)
        write_run_files(run, result, decodes, aligned)
        run.json("metrics.json", metrics)
        run.commit()
        return metrics
